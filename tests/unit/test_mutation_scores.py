"""tests/mutation_scores.py's reading of tests/mutants_left_out.txt (the score itself needs mutmut, a development
dependency, and runs in `make mutants`)."""
import pytest

import mutation_scores


def test_a_line_names_a_functions_mutants_by_mutmuts_names(tmp_path):
    path = tmp_path / "left_out.txt"
    path.write_text("# a comment\n\n"
                    "fudrl_utils.records write_trace 9 12  # equivalent: newline\n"
                    "benchmark.report RunRecord.ras 3-5 7  # styling: widths\n")
    assert mutation_scores.left_out_mutants(path) == {
        "fudrl_utils.records.x_write_trace__mutmut_9": "equivalent",
        "fudrl_utils.records.x_write_trace__mutmut_12": "equivalent",
        "benchmark.report.xǁRunRecordǁras__mutmut_3": "styling",
        "benchmark.report.xǁRunRecordǁras__mutmut_4": "styling",
        "benchmark.report.xǁRunRecordǁras__mutmut_5": "styling",
        "benchmark.report.xǁRunRecordǁras__mutmut_7": "styling",
    }


def test_a_line_without_its_kind_is_refused(tmp_path):
    path = tmp_path / "left_out.txt"
    path.write_text("fudrl_utils.records write_trace 9  # it looks the same\n")
    with pytest.raises(ValueError, match="KIND one of"):
        mutation_scores.left_out_mutants(path)


def test_the_projects_list_gives_each_mutant_a_kind_and_a_reason():
    kinds = mutation_scores.left_out_mutants()
    assert set(kinds.values()) == {"equivalent", "styling"}
    for line in mutation_scores.LEFT_OUT.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            assert line.partition("#")[2].partition(":")[2].strip(), line  # a reason after the kind
