"""benchmark/report.py, function by function, on small runs whose every number is worked out by hand: the run records'
budgets and metrics, reading episodes.csv and summary.json back, the folder names, the duplicate and broken folders,
the cells and marks of the RAS and TTFS tables, the report's texts, the console's lines and --help. Episodes are 500
steps unless said otherwise; RAS(e; w) is the mean success of episodes e-w+1..e (clipped at the first)."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, load_script, write_run_folder

report = load_script("benchmark/report.py")


def rec(exp_name: str, task: str, seed: int, successes: list, steps: list = None, summary: dict = None,
        path: Path = None) -> "report.RunRecord":
    """A run record in memory: episodes of 500 steps unless `steps` gives their end steps."""
    steps = [500 * (i + 1) for i in range(len(successes))] if steps is None else steps
    path = path if path is not None else Path("/nonexistent") / f"{task}__{exp_name}__{seed}__1"
    return report.RunRecord(path, exp_name, task, seed, 1, list(steps), list(successes), summary)


def settings_of(*records) -> dict:
    return report.by_setting({(r.exp_name, r.task, r.seed): r for r in records})


def cells_of(text: str, label: str) -> list:
    """The cells after the first of the Markdown row that starts with `label`."""
    line = next(line for line in text.splitlines() if line.startswith(f"| {label}"))
    return [c.strip() for c in line.strip("|").split("|")][1:]


# ---------------------------------------------------------------------------------------------------------------
# RunRecord


def test_budget_is_the_papers_a_number_or_the_runs_own():
    """budget("paper"): the task's budget (door-open 200k), 500k for a task outside the paper; a number (also as
    text) is itself; "run" and None: the summary's --total-timesteps, 500k without a summary or without the key."""
    door, reach = rec("sac", "door-open", 0, [0]), rec("sac", "reach", 0, [0])
    assert door.budget("paper") == 200_000 and reach.budget("paper") == 500_000
    assert door.budget(3000) == 3000 and door.budget("3000") == 3000 and type(door.budget("3000")) is int
    assert door.budget("run") == 500_000 and door.budget(None) == 500_000
    run = rec("sac", "door-open", 0, [0], summary={"args": {"total_timesteps": 4000}})
    assert run.budget("run") == 4000 and run.budget(None) == 4000 and run.budget("paper") == 200_000
    assert rec("sac", "door-open", 0, [0], summary={"args": {}}).budget("run") == 500_000


def test_ras_takes_the_summarys_number_only_for_the_same_window_and_budget():
    """The summary's ras_at_budget (0.25 here, where the episodes [1, 1, 1, 1] give 1.0) is used when its window is
    w and its --total-timesteps the budget; any other window or budget is computed from the episodes."""
    summary = {"args": {"total_timesteps": 2000}, "ras_at_budget": 0.25, "ras_window": 2}
    run = rec("sac", "door-open", 0, [1, 1, 1, 1], summary=summary)
    assert run.ras(2000, 2) == 0.25
    assert run.ras("run", 2) == 0.25  # the run's own budget, 2000
    assert run.ras(2000, 3) == 1.0  # another window
    assert run.ras(1500, 2) == 1.0  # another budget: episode 3, episodes 2-3
    assert run.ras("paper", 2) == 1.0  # door-open's 200k: the last episode
    no_number = rec("sac", "door-open", 0, [0, 0, 1, 0], summary={"args": {"total_timesteps": 2000}, "ras_window": 2})
    assert no_number.ras(2000, 2) == 0.5  # episodes 3-4: (1 + 0) / 2
    assert rec("sac", "door-open", 0, [0, 1, 1, 0]).ras(1400, 2) == 1.0  # no summary: episode 3, (1 + 1) / 2


def test_scored_step_and_short():
    """The RAS is taken at the episode ending closest to the budget (a tie: the earlier); a run is short when its
    last episode ends before the budget (at the budget it is not)."""
    run = rec("sac", "door-open", 0, [0, 0, 0, 0])  # ends at 500, 1000, 1500, 2000
    assert run.scored_step(1200) == 1000 and run.scored_step(1250) == 1000 and run.scored_step(1300) == 1500
    assert run.scored_step(10**6) == 2000 and run.scored_step("paper") == 2000
    assert rec("sac", "door-open", 0, []).scored_step(2000) is None
    assert run.is_short(2000) is False and run.is_short(2001) is True and run.is_short("paper") is True
    assert run.is_short(1999) is False
    assert rec("sac", "door-open", 0, []).is_short(2000) is False


def test_ttfs_and_its_step():
    """TTFS: the summary's where it has one, else the 1-based first success; its step: the end step of that episode,
    None where the TTFS is beyond the episodes read or there is none."""
    assert rec("sac", "door-open", 0, [0, 0, 1, 0]).ttfs() == 3
    assert rec("sac", "door-open", 0, [0, 0, 1, 0]).ttfs_step() == 1500
    assert rec("sac", "door-open", 0, [0, 0, 0, 1]).ttfs_step() == 2000  # the last episode
    assert rec("sac", "door-open", 0, [0, 0]).ttfs() is None and rec("sac", "door-open", 0, [0, 0]).ttfs_step() is None
    from_summary = rec("sac", "door-open", 0, [1, 0], summary={"args": {}, "ttfs": 2})
    assert from_summary.ttfs() == 2 and from_summary.ttfs_step() == 1000
    beyond = rec("sac", "door-open", 0, [1, 0], summary={"args": {}, "ttfs": 3})
    assert beyond.ttfs() == 3 and beyond.ttfs_step() is None
    assert rec("sac", "door-open", 0, [1, 0], summary={"args": {}}).ttfs() == 1  # a summary without ttfs


# ---------------------------------------------------------------------------------------------------------------
# episodes.csv and summary.json


def test_read_episodes_by_column_name_skipping_blank_lines(tmp_path):
    """The columns are found by name (here success first, global_step last), 0/1 successes may be written 0.0/1.0,
    blank lines are skipped; a header alone is a run of no episodes."""
    path = tmp_path / "episodes.csv"
    path.write_text("success,episode,global_step\n1,1,500\n\n0.0,2,1000\n1.0,3,1500\n")
    steps, z = report.read_episodes(path, finished=True)
    assert steps == [500, 1000, 1500] and z == [1, 0, 1]
    assert all(type(v) is int for v in steps + z)
    path.write_text("global_step,success\n")
    assert report.read_episodes(path, finished=True) == ([], [])


def test_read_episodes_errors_name_the_file_and_row(tmp_path):
    path = tmp_path / "episodes.csv"
    with pytest.raises(report.NotARun) as e:
        report.read_episodes(path, finished=False)
    assert str(e.value) == "no episodes.csv"
    with pytest.raises(report.NotARun) as e:
        report.read_episodes(path, finished=True)
    assert str(e.value) == "no episodes.csv beside its summary.json"
    for text in ("", "episode,reward\n1,3.0\n", "global_step,episode\n500,1\n"):
        path.write_text(text)
        with pytest.raises(report.NotARun) as e:
            report.read_episodes(path, finished=False)
        assert str(e.value) == "episodes.csv has no global_step and success columns", text
    # a success that is neither 0 nor 1, in row 3 (the header is row 1)
    path.write_text("global_step,success\n500,0\n1000,0.5\n1500,1\n")
    with pytest.raises(report.NotARun) as e:
        report.read_episodes(path, finished=False)
    assert str(e.value) == "episodes.csv row 3 is cut short or not numbers ('1000,0.5')"
    # the row is quoted to its first 60 characters
    path.write_text("global_step,success\n500," + "7" * 100 + "\n")
    with pytest.raises(report.NotARun) as e:
        report.read_episodes(path, finished=True)
    assert str(e.value) == "episodes.csv row 2 is cut short or not numbers ('500," + "7" * 56 + "')"
    path.write_bytes(b"global_step,success\n500,\xff\n")
    with pytest.raises(report.NotARun) as e:
        report.read_episodes(path, finished=True)
    assert str(e.value).startswith("cannot read episodes.csv (UnicodeDecodeError: 'utf-8' codec can't decode byte 0xff")


def test_read_episodes_drops_only_an_unfinished_runs_last_row(tmp_path):
    """An unfinished run's last row, not whole (a step without its success, a success 2), is dropped; the same row
    in a finished run, or a bad row before the last, is an error."""
    path = tmp_path / "episodes.csv"
    for last in ("1500", "1500,2", "1500,x"):
        path.write_text(f"global_step,success\n500,0\n1000,1\n{last}\n")
        assert report.read_episodes(path, finished=False) == ([500, 1000], [0, 1]), last
        with pytest.raises(report.NotARun, match="row 4 is cut short"):
            report.read_episodes(path, finished=True)
    path.write_text("global_step,success\n500,0\n1000\n1500,1\n")
    with pytest.raises(report.NotARun, match=r"row 3 is cut short or not numbers \('1000'\)"):
        report.read_episodes(path, finished=False)


def summary_file(tmp_path, summary) -> Path:
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(summary))
    return path


def test_read_summary_checks_the_args_and_the_numbers(tmp_path):
    """args must name the task and exp name (strings) and the seed (an int, not a bool or a float); the counts are
    ints where they are given (ras_at_budget may be a float); total_timesteps is read from args, the others from the
    summary's top level."""
    args = {"task": "door-open", "exp_name": "sac", "seed": 0, "total_timesteps": 2000}
    good = {"args": args, "episodes": 4, "ras_window": 2, "ras_at_budget": 1, "ttfs": None,
            "total_timesteps": "not read here"}
    assert report.read_summary(summary_file(tmp_path, good)) == good
    assert report.read_summary(summary_file(tmp_path, {**good, "ras_at_budget": 0.5}))["ras_at_budget"] == 0.5
    assert report.read_summary(summary_file(tmp_path, {"args": {**args, "episodes": "x"}}))["args"]["episodes"] == "x"
    not_a_run = "summary.json is not a run summary (no args with task, exp_name and seed)"
    for bad in ([1, 2], {"loss": 1}, {"args": [1]}, {"args": {**args, "task": 1}}, {"args": {**args, "exp_name": None}},
                {"args": {**args, "seed": "0"}}, {"args": {**args, "seed": True}}, {"args": {**args, "seed": 0.0}},
                {"args": {"exp_name": "sac", "seed": 0}}, {"args": {"task": "push", "seed": 0}},
                {"args": {"task": "push", "exp_name": "sac"}}):
        with pytest.raises(report.NotARun) as e:
            report.read_summary(summary_file(tmp_path, bad))
        assert str(e.value) == not_a_run, bad
    for key, value in (("episodes", "4"), ("ras_window", 2.0), ("ras_at_budget", "0.5"), ("ttfs", 2.0),
                       ("total_timesteps", 2000.0)):
        bad = {"args": {**args, key: value}} if key == "total_timesteps" else {**good, key: value}
        with pytest.raises(report.NotARun) as e:
            report.read_summary(summary_file(tmp_path, bad))
        assert str(e.value) == f"summary.json: {key} is {value!r}, not a number", key
    path = tmp_path / "summary.json"
    path.write_text("")
    with pytest.raises(report.NotARun) as e:
        report.read_summary(path)
    assert str(e.value) == "summary.json is not valid JSON (JSONDecodeError: Expecting value: line 1 column 1 (char 0))"


def test_read_run_from_the_folder_name(tmp_path):
    """Without summary.json: task (its -v3 dropped), exp name (which may hold "__"), seed (may be negative) and start
    time from `{task}__{exp_name}__{seed}__{unix time}`; a last part that is no number: the folder's mtime."""
    folder = tmp_path / "door-open-v3__my__exp__-1__123"
    folder.mkdir()
    (folder / "episodes.csv").write_text("global_step,success\n500,0\n1000,1\n")
    run = report.read_run(folder)
    assert (run.task, run.exp_name, run.seed, run.start_time) == ("door-open", "my__exp", -1, 123)
    assert (run.end_steps, run.successes, run.summary, run.named_as) == ([500, 1000], [0, 1], None, None)
    folder = tmp_path / "push__sac__2__later"
    folder.mkdir()
    (folder / "episodes.csv").write_text("global_step,success\n500,1\n")
    os.utime(folder, (1234, 1234))
    run = report.read_run(folder)
    assert (run.task, run.exp_name, run.seed, run.start_time) == ("push", "sac", 2, 1234)
    for name in ("push__sac__2", "push__sac__x__5", "push__2__5", "push__sac__X1__5"):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "episodes.csv").write_text("global_step,success\n500,1\n")
        with pytest.raises(report.NotARun) as e:
            report.read_run(folder)
        assert str(e.value) == "neither summary.json nor a run-folder name", name


def test_read_run_from_the_summary(tmp_path):
    """summary.json names the run whatever the folder's name (start time then from the mtime); a script's default exp
    name in a kit row's flags is renamed to the row and remembered as named_as; an unfinished run keeps its name."""
    folder = tmp_path / "anything"
    folder.mkdir()
    (folder / "episodes.csv").write_text("global_step,success\n500,0\n1000,1\n")
    summary_file(folder, {"args": {"task": "push-v3", "exp_name": "sac_baseline", "seed": 3,
                                   "preload_positives": "p.npz"}, "episodes": 2})
    os.utime(folder, (99, 99))
    run = report.read_run(folder)
    assert (run.task, run.exp_name, run.seed, run.start_time, run.named_as) == ("push", "sac", 3, 99, "sac_baseline")
    assert run.summary["episodes"] == 2
    summary_file(folder, {"args": {"task": "push", "exp_name": "sac", "seed": 3}, "episodes": 3})
    with pytest.raises(report.NotARun) as e:
        report.read_run(folder)
    assert str(e.value) == "episodes.csv holds 2 episodes, summary.json says 3"
    unfinished = write_run_folder(tmp_path / "runs", "push", "sac_baseline", 0, [0, 1], finished=False)
    run = report.read_run(unfinished)
    assert (run.exp_name, run.named_as, run.summary) == ("sac_baseline", None, None)


def test_load_runs_keeps_the_latest_run_of_a_key_and_counts_the_skipped(tmp_path, capsys):
    """The newer run of a key wins, also when it is read first (folder a/ sorts before b/); each unreadable folder
    is one warning and one count, and the folders after it are still read."""
    root = tmp_path / "runs"
    newer = write_run_folder(root / "a", "door-open", "sac", 0, [1, 1], unix_time=1_700_000_000)
    older = write_run_folder(root / "b", "door-open", "sac", 0, [0, 0], unix_time=1_600_000_000)
    (root / "0bad").mkdir()
    (root / "0bad" / "summary.json").write_text("{")
    (root / "0only_summary").mkdir()
    summary_file(root / "0only_summary", {"args": {"task": "push", "exp_name": "sac", "seed": 1}})
    write_run_folder(root / "c", "push", "sac", 0, [0, 1], finished=False)  # episodes.csv alone
    runs, skipped = report.load_runs(root)
    assert skipped == 2
    assert sorted(runs) == [("sac", "door-open", 0), ("sac", "push", 0)]
    assert runs[("sac", "door-open", 0)].path == newer and runs[("sac", "door-open", 0)].successes == [1, 1]
    assert runs[("sac", "push", 0)].successes == [0, 1]
    err = capsys.readouterr().err.splitlines()
    assert f"duplicate run ('sac', 'door-open', 0): using {newer}, ignoring {older}" in err
    assert any(line.startswith(f"warning: skipped {root / '0bad'}: summary.json is not valid JSON (") for line in err)
    assert f"warning: skipped {root / '0only_summary'}: no episodes.csv beside its summary.json" in err


# ---------------------------------------------------------------------------------------------------------------
# Table pieces


def test_paper_entry_markdown_and_steps_text():
    """paper_entry: a row's column, a table of averages only (Table II) gives its number for "avg" alone, a table
    without rows (Table I) by column; markdown: header, separator, rows; steps in thousands, a range as low-high."""
    paper = {"t3": {"SAC": {"push": 28.0, "avg": 40.9}}, "t2": {"0.05": 44.5}, "t1": {"push": [349, 172]}}
    assert report.paper_entry(paper, "t3", "SAC", "push") == 28.0
    assert report.paper_entry(paper, "t3", "SAC", "door-open") is None
    assert report.paper_entry(paper, "t2", "0.05", "avg") == 44.5
    assert report.paper_entry(paper, "t2", "0.05", "push") is None
    assert report.paper_entry(paper, "t2", "9.9", "avg") is None
    assert report.paper_entry(paper, "t1", "FuRL rho=0.05", "push") == [349, 172]
    assert report.markdown(["a", "b"], [["1", "2"], ["3", ""]]) == "| a | b |\n|---|---|\n| 1 | 2 |\n| 3 |  |"
    assert report.markdown(["a"], []) == "| a |\n|---|"
    assert report.steps_text([2000]) == "2k" and report.steps_text([497_500, 497_500]) == "497.5k"
    assert report.steps_text([100_000, 2000, 50_000]) == "2k-100k"


def test_ras_cells_mean_over_seeds_and_where_they_are_scored():
    """Seeds [0,0,1,1] and [0,0,0,1] at 2,000 steps, w=2: RAS 1.0 and 0.5, mean 75%; a seed without episodes is left
    out; at a budget of 3,000 both 2,000-step runs are short."""
    runs = [rec("sac", "door-open", 0, [0, 0, 1, 1]), rec("sac", "door-open", 1, [0, 0, 0, 1]),
            rec("sac", "door-open", 2, [])]
    cells = report.ras_cells(settings_of(*runs), "sac", 2000, 2)
    assert list(cells) == ["door-open"]
    c = cells["door-open"]
    assert (c.value, c.seeds, c.steps, c.budgets, c.short) == (75.0, 2, (2000,), (2000,), 0)
    c = report.ras_cells(settings_of(*runs), "sac", 3000, 2)["door-open"]
    assert (c.value, c.steps, c.budgets, c.short) == (75.0, (2000,), (3000,), 2)
    assert report.ras_cells(settings_of(*runs), "furl_rho1.0", 2000, 2) == {}


def test_ras_table_columns_bold_labels_and_tasks_outside_the_paper():
    """w=2 at 2,000 steps. a: door-open seeds [0,0,1,1], [0,0,0,1], [0,0,0,0] -> 1.0, 0.5, 0 = 50.0; assembly
    [0,0,1,1] -> 100.0; reach [0,0,1,0] -> 50.0; Avg (50 + 100 + 50) / 3 = 66.7 over 3 tasks, 2 not the paper's.
    b (its label its exp name): door-open [0,0,1,1] -> 100.0, reach [0,0,0,0] -> 0.0, Avg 50.0. The paper's task
    first, then the others sorted; each column's best in bold; Avg not, the rows having other tasks."""
    settings = settings_of(
        rec("a", "door-open", 0, [0, 0, 1, 1]), rec("a", "door-open", 1, [0, 0, 0, 1]),
        rec("a", "door-open", 2, [0, 0, 0, 0]), rec("a", "assembly", 0, [0, 0, 1, 1]), rec("a", "reach", 0, [0, 0, 1, 0]),
        rec("b", "door-open", 0, [0, 0, 1, 1]), rec("b", "reach", 0, [0, 0, 0, 0]))
    text = report.ras_table("T", {"a": "A", "b": "b", "c": "C"}, settings, 2000, 2)
    lines = text.splitlines()
    assert lines[:4] == ["### T", "", "| Setting | door-open | assembly | reach | Avg | seeds |", "|---|---|---|---|---|---|"]
    assert lines[4:] == ["| A (`a`) | 50.0 | **100.0** | **50.0** | 66.7 (3 tasks, 2 not in the paper) | 1-3 |",
                         "| `b` | **100.0** |  | 0.0 | 50.0 (2 tasks, 1 not in the paper) | 1 |"]
    assert report.ras_table("T", {"c": "C"}, settings, 2000, 2) == ""


def test_ras_table_best_is_compared_at_one_decimal():
    """a: 2 of 3 seeds at 100% -> 66.667, b: a summary's RAS 0.6674 -> 66.74: both print 66.7, both are the best,
    in the column and in Avg (both rows have door-open alone, at 2,000 steps), though 66.74 > 66.667."""
    summary = {"args": {"total_timesteps": 2000}, "ras_at_budget": 0.6674, "ras_window": 2}
    settings = settings_of(rec("a", "door-open", 0, [0, 0, 1, 1]), rec("a", "door-open", 1, [0, 0, 1, 1]),
                           rec("a", "door-open", 2, [0, 0, 0, 0]), rec("b", "door-open", 0, [0, 0, 0, 0], summary=summary),
                           rec("c", "door-open", 0, [0, 0, 0, 1]))
    text = report.ras_table("T", {"a": "A", "b": "B", "c": "C"}, settings, 2000, 2)
    assert cells_of(text, "A (`a`)") == ["**66.7**", "**66.7** (1/6 tasks)", "3"]
    assert cells_of(text, "B (`b`)") == ["**66.7**", "**66.7** (1/6 tasks)", "1"]
    assert cells_of(text, "C (`c`)") == ["50.0", "50.0 (1/6 tasks)", "1"]


def test_ras_table_a_single_row_has_no_bold():
    settings = settings_of(rec("a", "door-open", 0, [0, 0, 1, 1]), rec("a", "push", 0, [0, 0, 0, 1]))
    assert cells_of(report.ras_table("T", {"a": "A"}, settings, 2000, 2), "A") == ["100.0", "50.0", "75.0 (2/6 tasks)",
                                                                                   "1"]
    # two rows: the best cell and the best Avg in bold
    settings = settings_of(rec("a", "door-open", 0, [0, 0, 1, 1]), rec("b", "door-open", 0, [0, 0, 0, 1]))
    text = report.ras_table("T", {"a": "A", "b": "B"}, settings, 2000, 2)
    assert cells_of(text, "A") == ["**100.0**", "**100.0** (1/6 tasks)", "1"]
    assert cells_of(text, "B") == ["50.0", "50.0 (1/6 tasks)", "1"]


def test_ras_table_budget_run_marks_a_row_of_runs_of_different_lengths():
    """--budget run, one row: door-open's run of 2,000 steps (w=2: [0,0,1,1] -> 100.0) and push's of 4,000
    ([0]*7 + [1]: episodes 7-8 -> 50.0) are scored at different steps: each cell says its step and Avg says so. A row
    whose runs have one length gets no mark."""
    def run(task, z):
        return rec("a", task, 0, z, summary={"args": {"total_timesteps": 500 * len(z)}})

    settings = settings_of(run("door-open", [0, 0, 1, 1]), run("push", [0] * 7 + [1]))
    assert cells_of(report.ras_table("T", {"a": "A"}, settings, "run", 2), "A") == [
        "100.0 (at 2k)", "50.0 (at 4k)", "75.0 (2/6 tasks) (runs of different lengths)", "1"]
    settings = settings_of(run("door-open", [0, 0, 1, 1]), run("push", [0, 0, 0, 1]))
    assert cells_of(report.ras_table("T", {"a": "A"}, settings, "run", 2), "A") == [
        "100.0", "50.0", "75.0 (2/6 tasks)", "1"]


def test_ras_table_marks_short_cells_and_cells_scored_at_several_steps():
    """Budget 3,000. a: seed 0 [0,0,1,1] ends at 2,000 (short, episodes 3-4: 1.0), seed 1 of 8 episodes is scored at
    episode 6 (3,000; episodes 5-6: [1, 0] -> 0.5): 75.0, 1 of 2 seeds short. b: both seeds short at 2,000
    ([0,0,0,1] -> 0.5 and [0,0,1,1] -> 1.0): 75.0, no seed count. c: seeds of 500- and 400-step episodes, at a
    budget of 1,700 scored at 1,500 (episode 3) and 1,600 (episode 4 of 400 steps), none short: marked `at`."""
    settings = settings_of(
        rec("a", "door-open", 0, [0, 0, 1, 1]), rec("a", "door-open", 1, [0, 0, 0, 0, 1, 0, 0, 0]),
        rec("b", "door-open", 0, [0, 0, 0, 1]), rec("b", "door-open", 1, [0, 0, 1, 1]))
    text = report.ras_table("T", {"a": "A", "b": "B"}, settings, 3000, 2)
    assert cells_of(text, "A") == ["75.0 (short: 2k-3k of 3k, 1/2 seeds)", "75.0 (1/6 tasks) (short runs)", "2"]
    assert cells_of(text, "B") == ["75.0 (short: 2k of 3k)", "75.0 (1/6 tasks) (short runs)", "2"]
    settings = settings_of(rec("c", "door-open", 0, [0, 1, 1, 0]),  # episodes 2-3: 1.0
                           rec("c", "door-open", 1, [0, 0, 0, 1, 0], steps=[400, 800, 1200, 1600, 2000]))  # 3-4: 0.5
    text = report.ras_table("T", {"c": "C"}, settings, 1700, 2)
    assert cells_of(text, "C") == ["75.0 (at 1.5k-1.6k)", "75.0 (1/6 tasks)", "2"]


def test_ras_table_with_the_papers_numbers():
    """budget "paper", w=2. SAC: door-open ends 100k, 200k with [0, 1] -> 50.0 at door-open's 200k, the paper's
    metric: `vs 35.2 (+14.8)`; push's run stops at 100k of 497.5k: short, `(paper 28.0)` without a difference; Avg
    over 2 of 6 tasks `(paper 40.9, 6 tasks)`. A row the paper has no number for (`x`) and a task outside the paper
    (reach) get none; nor does the Avg of a row with such a task. A column's one cell is its best (two rows)."""
    paper = {"t3": {"SAC": {"door-open": 35.2, "push": 28.0, "avg": 40.9}}}
    settings = settings_of(rec("sac", "door-open", 0, [0, 1], steps=[100_000, 200_000]),
                           rec("sac", "push", 0, [1, 1], steps=[50_000, 100_000]),
                           rec("x", "door-open", 0, [0, 0], steps=[100_000, 200_000]),
                           rec("x", "reach", 0, [1], steps=[500_000]))
    text = report.ras_table("T", {"sac": "SAC", "x": "X"}, settings, "paper", 2, (paper, "t3"))
    assert cells_of(text, "SAC") == ["**50.0** vs 35.2 (+14.8)", "**100.0** (short: 100k of 497.5k) (paper 28.0)", "",
                                     "75.0 (2/6 tasks) (short runs) (paper 40.9, 6 tasks)", "1"]
    assert cells_of(text, "X") == ["0.0", "", "**100.0**", "50.0 (2 tasks, 1 not in the paper)", "1"]
    # an Avg of fewer than the six tasks, all at the paper's budgets: still the paper's number without a difference
    text = report.ras_table("T", {"sac": "SAC"}, settings_of(rec("sac", "door-open", 0, [0, 1], steps=[100_000, 200_000])),
                            "paper", 2, (paper, "t3"))
    assert cells_of(text, "SAC") == ["50.0 vs 35.2 (+14.8)", "50.0 (1/6 tasks) (paper 40.9, 6 tasks)", "1"]
    # at another step than the paper's budget: the paper's number, no difference
    text = report.ras_table("T", {"sac": "SAC"}, settings, 100_000, 2, (paper, "t3"))
    assert cells_of(text, "SAC")[:2] == ["0.0 (paper 35.2)", "100.0 (paper 28.0)"]


def test_ttfs_table_never_counts_the_papers_horizon_and_the_papers_numbers():
    """f on door-open: TTFS 2 and 6 (mean 4, std |6 - 2| / 2 = 2), and two seeds that never succeeded in 8 and 5
    episodes; on push: TTFS 3 and a seed that never did in 1,000 episodes (the paper's whole horizon, so no "of the
    paper's"); on reach (not the paper's): one seed never in 999 episodes. With the paper's numbers: 4 - 420 = -416,
    3 - 349 = -346; a cell without a success gets none."""
    settings = settings_of(
        rec("f", "door-open", 0, [0, 1, 0, 0]), rec("f", "door-open", 1, [0] * 5 + [1]), rec("f", "door-open", 2, [0] * 8),
        rec("f", "door-open", 3, [0] * 5), rec("f", "push", 0, [0, 0, 1]), rec("f", "push", 1, [0] * 1000),
        rec("f", "reach", 0, [0] * 999))
    rows = {"f": "F", "g": "G"}  # g has no runs: no row
    text = report.ttfs_table("Table I", rows, settings)
    assert text.splitlines()[:4] == ["### Table I", "", "| Setting | door-open | push | reach |", "|---|---|---|---|"]
    assert cells_of(text, "F (`f`)") == ["4 ± 2 (2/4 never, 5-8 of the paper's 1,000 episodes)", "3 ± 0 (1/2 never)",
                                         "none (1/1 never, 999 of the paper's 1,000 episodes)"]
    assert "| G" not in text
    paper = {"t1": {"door-open": [420, 335], "push": [349, 172]}}
    text = report.ttfs_table("Table I", rows, settings, (paper, "t1"))
    assert cells_of(text, "F (`f`)") == [
        "4 ± 2 (2/4 never, 5-8 of the paper's 1,000 episodes) vs 420 ± 335 (-416)", "3 ± 0 (1/2 never) vs 349 ± 172 (-346)",
        "none (1/1 never, 999 of the paper's 1,000 episodes)"]
    one = settings_of(rec("f", "door-open", 0, [0, 1]), rec("f", "door-open", 1, [0] * 7))
    assert cells_of(report.ttfs_table("T", rows, one), "F") == ["2 ± 0 (1/2 never, 7 of the paper's 1,000 episodes)"]
    assert report.ttfs_table("T", {"g": "G"}, settings) == ""


def test_short_runs_lists_the_ras_tables_short_runs(tmp_path):
    """Budget 3,000: a sac run ending at 2,000 is short; one ending at 3,000 is not; Table I's runs (TTFS only) are
    not listed."""
    runs = {("sac", "door-open", 0): rec("sac", "door-open", 0, [0, 0, 0, 1]),
            ("sac", "door-open", 1): rec("sac", "door-open", 1, [0] * 6),
            ("furl_scratch_rho0.05", "push", 0): rec("furl_scratch_rho0.05", "push", 0, [0]),
            ("furl_stage1_rho0.05", "push", 0): rec("furl_stage1_rho0.05", "push", 0, [0])}
    assert report.short_runs(runs, 3000) == ["door-open `sac` seed 0: 2k of 3k steps (door-open__sac__0__1)"]
    assert report.short_runs(runs, 2000) == []


# ---------------------------------------------------------------------------------------------------------------
# Figures' data


def test_mean_curve_over_seeds_of_different_lengths():
    """w=2. Seed 0 [1, 0, 1] ending at 500, 1000, 1500: RAS 1, 0.5, 0.5; seed 1 [0, 0] ending at 400, 800: 0, 0.
    x = mean end step 450, 900, 1500; mean 0.5, 0.25, 0.5; min 0, 0, 0.5; max 1, 0.5, 0.5; seeds 2, 2, 1."""
    x, mean, low, high, count = report.mean_curve([rec("a", "push", 0, [1, 0, 1]),
                                                   rec("a", "push", 1, [0, 0], steps=[400, 800])], 2)
    np.testing.assert_allclose(x, [450, 900, 1500])
    np.testing.assert_allclose(mean, [0.5, 0.25, 0.5])
    np.testing.assert_allclose(low, [0, 0, 0.5])
    np.testing.assert_allclose(high, [1, 0.5, 0.5])
    assert list(count) == [2, 2, 1]


def test_seeds_text_and_family():
    assert report.seeds_text([1]) == "1 seed" and report.seeds_text([1, 1]) == "1 seed"
    assert report.seeds_text([2, 2]) == "2 seeds" and report.seeds_text([3, 1]) == "1-3 seeds"
    assert [report.family(e) for e in ("fudrl_rho0.05_lam80", "furl_rho1.0", "sac", "sac_baseline", "furl", "x_y")] == [
        "fudrl", "furl", "sac", None, "furl", None]


def write_trace(folder: Path, name: str, header: str = "step,r_P,r_D,success", rows=("1,0.1,0.9,0", "2,0.2,0.5,1")):
    (folder / "traces").mkdir(parents=True, exist_ok=True)
    (folder / "traces" / f"{name}.csv").write_text("\n".join([header, *rows]) + "\n")


def test_traces_their_paths_counts_and_the_run_of_fig6(tmp_path):
    """A trace counts only with an r_D column. Fig. 6's run: of the runs with both traces, the asked setting (its
    lowest seed, or the seed asked), else the first of them; where no run has both, the same among runs with one."""
    a, b, c = (rec(e, "door-open", s, [0], path=tmp_path / f"{e}{s}") for e, s in (("want", 1), ("aaa", 0), ("want", 0)))
    write_trace(a.path, "last_success")
    write_trace(a.path, "last_failure")
    write_trace(b.path, "last_success")
    write_trace(b.path, "last_failure")
    write_trace(c.path, "last_failure")
    write_trace(c.path, "last_success", header="step,r_P,success", rows=("1,0.1,0",))  # FuRL: no r_D
    assert report.trace_paths(a) == {"positive": a.path / "traces" / "last_success.csv",
                                     "negative": a.path / "traces" / "last_failure.csv"}
    assert report.trace_paths(c) == {"negative": c.path / "traces" / "last_failure.csv"}
    assert report.has_traces(a) and not report.has_traces(c)
    runs = {(r.exp_name, r.task, r.seed): r for r in (a, b, c)}
    assert report.find_trace_run(runs, "want", "door-open", None) is a
    assert report.find_trace_run(runs, "want", "door-open", 1) is a
    assert report.find_trace_run(runs, "want", "door-open", 0) is b  # seed 0 has one trace: the first run with both
    assert report.find_trace_run(runs, "want", "push", None) is b
    only_one = {k: r for k, r in runs.items() if r is not a and r is not b}
    d = rec("aaa", "door-open", 5, [0], path=tmp_path / "d")
    write_trace(d.path, "last_failure")
    only_one[("aaa", "door-open", 5)] = d
    assert report.find_trace_run(only_one, "want", "door-open", None) is c
    assert report.find_trace_run(only_one, "zzz", "door-open", None) is d
    assert report.find_trace_run({("x", "door-open", 0): rec("x", "door-open", 0, [0], path=tmp_path / "x")},
                                 "x", "door-open", None) is None
    traces = report.read_traces(a)
    np.testing.assert_array_equal(traces["positive"]["step"], [1, 2])
    np.testing.assert_array_equal(traces["positive"]["r_P"], [0.1, 0.2])
    np.testing.assert_array_equal(traces["negative"]["r_D"], [0.9, 0.5])
    assert report.high_rd_counts(traces, 0.5) == {"positive": 1, "negative": 1}  # 0.5 itself is not high
    assert report.high_rd_counts(traces, 0.4) == {"positive": 2, "negative": 2}
    assert type(report.high_rd_counts(traces, 0.4)["positive"]) is int


# ---------------------------------------------------------------------------------------------------------------
# The report and the command line


def test_build_report_texts(tmp_path):
    """The opening says the budget, w and the number of runs, and one skipped folder in the singular; a script's
    default exp name outside the kit's rows goes to Other settings with its note; a renamed run is listed with its
    folder; an unfinished run without episodes is listed with last step 0."""
    renamed = rec("sac", "door-open", 0, [0, 0, 1, 1], path=tmp_path / "door-open__sac_baseline__0__1",
                  summary={"args": {"total_timesteps": 2000}})
    renamed.named_as = "sac_baseline"
    other = rec("sac_furl", "push", 0, [0, 0, 0, 1], summary={"args": {}})
    empty = rec("furl_rho1.0", "push", 0, [], path=tmp_path / "push__furl_rho1.0__0__5")
    runs = {(r.exp_name, r.task, r.seed): r for r in (renamed, other, empty)}
    text = report.build_report(runs, tmp_path / "out", "paper", 2, 0.5, False, {}, ("x", "door-open", None),
                               figures=False, skipped=1)
    assert text == (tmp_path / "out" / "report.md").read_text()
    assert text.startswith(
        "# FuD-RL reproduction: Section V\n\nRuns: 3. RAS at the episode ending closest to the task's budget of the "
        "paper (drawer-open 150k, door-open 200k, window-open 100k, window-close 100k, push 497.5k, "
        "button-press-topdown 200k steps; 500k for other tasks), w = 2 episodes; mean over seeds. Best entry of each "
        "column in **bold**, where the column's runs are scored at one step. `(short: 2k of 200k)`: the runs ended "
        "before the budget (at 2k steps, the budget 200k) and are scored at their last episode; `(at 2k)`: the step "
        "the runs are scored at, where the column's cells, the cell's seeds or the row's runs differ. Skipped: 1 "
        "folder that could not be read as runs (the report's warnings name them).\n\n### ")
    assert "Skipped: 1 folder that could not be read as runs (the report's warnings name them)." in text
    assert "ours vs paper" not in text
    others = text.split("### Other settings, RAS (%)\n\n")[1]
    assert cells_of(others, "`sac_furl`") == ["50.0 (short: 2k of 497.5k)", "50.0 (1/6 tasks) (short runs)", "1"]
    assert "`sac_furl`: runs under a script's default exp name that are no row of the kit" in others
    assert ("### Runs under a script's default exp name\n\nEach is in the row its script and flags make:\n\n"
            "- `sac_baseline` as `sac`: door-open seed 0 (`door-open__sac_baseline__0__1`)") in text
    assert text.endswith("### Unfinished runs (no summary.json; read from episodes.csv)\n\n"
                         "- `push__furl_rho1.0__0__5`: 0 episodes, last step 0\n")
    assert "### Fig. 6" not in text
    paper = json.loads((ROOT / "benchmark" / "paper_tables.json").read_text())
    for budget, said in ((None, "closest to each run's --total-timesteps, w"), ("run", "closest to each run's "
                         "--total-timesteps, w"), (3000, "closest to 3000 steps, w")):
        text = report.build_report(runs, tmp_path / "out", budget, 2, 0.5, True, paper, ("x", "door-open", None),
                                   figures=False, skipped=2)
        assert said in text, budget
        assert "Skipped: 2 folders that could not" in text
        assert ("differ. Cells read `ours vs paper (ours - paper)` where ours is the paper's metric (RAS at the paper's "
                "budget for the task, and Avg over its six tasks), else `(paper P)`, without a difference. Skipped: 2 "
                "folders") in text
    text = report.build_report(runs, tmp_path / "out", 3000, 2, 0.5, False, {}, ("x", "door-open", None),
                               figures=False)
    assert "Skipped" not in text


def fig6_runs(root: Path) -> Path:
    """Fig. 6's run (seed 0): r_D of the positive episode 0.9 x 3 and 0.2 x 2, of the negative 0.7 and 0.1; a short sac run
    of 2 episodes and one of 3 at a budget of 4,000 steps."""
    write_run_folder(root, "door-open", "fudrl_rho0.05_lam80", 0, [0, 1, 1, 1, 1, 1, 1, 1], budget=4000,
                     traces={"last_success": [0.9, 0.9, 0.9, 0.2, 0.2], "last_failure": [0.7, 0.1]})
    write_run_folder(root, "door-open", "fudrl_rho0.05_lam80", 1, [0, 1, 1, 1, 1, 1, 1, 1], budget=4000,
                     traces={"last_success": [0.9, 0.1], "last_failure": [0.1]})  # seed 1: 1 and 0 high steps
    write_run_folder(root, "push", "sac", 0, [0, 1], budget=4000)
    write_run_folder(root, "push", "sac", 1, [0, 1, 1], budget=4000)
    return root


def test_main_compare_fig6_and_the_console(tmp_path, capsys):
    """In-process run with --compare at --budget 4000, w=1 (the last episode's success): the Fig. 6 counts beside
    the paper's (443 and 58), the short runs named on the console in the plural, the report's path, the skipped
    folder counted against all."""
    root = fig6_runs(tmp_path / "runs")
    (root / "broken").mkdir()
    (root / "broken" / "summary.json").write_text("[")
    text = report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--window", "1", "--budget", "4000",
                        "--compare", "--no-figures"])
    assert ("### Fig. 6. High-r_D steps (r_D > 0.5), door-open `fudrl_rho0.05_lam80` seed 0\n\n"
            "positive episode: 3 (paper: 443), negative episode: 1 (paper: 58); the paper's counts are of door-open, "
            "rho=0.05, lam=80, 500-step episodes") in text
    # Table III at 4,000 steps, not the paper's budget: the paper's numbers without a difference
    assert cells_of(text, "FuD-RL lam=80 (`fudrl_rho0.05_lam80`)")[0] == "**100.0** (paper 96.2)"
    assert cells_of(text, "SAC (`sac`)")[1] == "100.0 (short: 1k-1.5k of 4k) (paper 28.0)"  # two steps: not bold
    captured = capsys.readouterr()
    assert text in captured.out
    err = captured.err.splitlines()
    i = err.index("warning: 2 runs ended before the budget and are scored at the last episode (cells marked `short`):")
    assert err[i + 1:i + 3] == [f"  push `sac` seed 0: 1k of 4k steps (push__sac__0__1700000000)",
                                f"  push `sac` seed 1: 1.5k of 4k steps (push__sac__1__1700000000)"]
    assert err[i + 3] == f"wrote {tmp_path / 'out' / 'report.md'}"
    assert err[-1] == "skipped 1 of 5 folders: not readable runs (see the warnings above)"
    assert "Skipped: 1 folder that could not be read as runs" in text
    # the threshold and Fig. 6's task and seed are the ones asked for
    text = report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--threshold", "0.15", "--no-figures",
                        "--fig6-task", "door-open", "--fig6-seed", "0", "--fig6-exp", "fudrl_rho0.05_lam80"])
    assert "(r_D > 0.15), door-open `fudrl_rho0.05_lam80` seed 0\n\npositive episode: 5, negative episode: 1\n" in text
    text = report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--no-figures", "--fig6-seed", "1"])
    assert "(r_D > 0.5), door-open `fudrl_rho0.05_lam80` seed 1\n\npositive episode: 1, negative episode: 0\n" in text
    # --paper: another file of the paper's numbers (SAC's push made 11.1)
    paper = json.loads((ROOT / "benchmark" / "paper_tables.json").read_text())
    paper["table3_ras"]["SAC"]["push"] = 11.1
    (tmp_path / "paper.json").write_text(json.dumps(paper))
    text = report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--no-figures", "--compare", "--paper",
                        str(tmp_path / "paper.json")])
    assert cells_of(text, "SAC (`sac`)")[1].endswith(" (paper 11.1)")


def test_main_one_short_run_is_said_in_the_singular(tmp_path, capsys):
    root = tmp_path / "runs"
    write_run_folder(root, "push", "sac", 0, [0, 1], budget=4000)
    report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--window", "1", "--budget", "4000",
                 "--no-figures"])
    err = capsys.readouterr().err
    assert "warning: 1 run ended before the budget and is scored at the last episode (cells marked `short`):\n" \
           "  push `sac` seed 0: 1k of 4k steps" in err
    assert "skipped" not in err


def test_main_defaults_window_150_and_the_papers_budget_and_file(tmp_path, monkeypatch, capsys):
    """Without options: runs/ of the current folder, w = 150, each task's paper budget, the project's
    paper_tables.json for --compare (SAC door-open 35.2). A 1-episode window is allowed."""
    fig6_runs(tmp_path / "runs")
    monkeypatch.chdir(tmp_path)
    text = report.main(["--out", str(tmp_path / "out"), "--no-figures", "--compare"])
    assert "w = 150 episodes" in text and "closest to the task's budget of the paper (" in text
    assert "door-open `fudrl_rho0.05_lam80` seed 0\n\npositive episode: 3 (paper: 443)" in text  # threshold 0.5
    # push's sac runs: w=150 over all their episodes, [0, 1] -> 0.5 and [0, 1, 1] -> 2/3: 58.3; the paper's 28.0
    assert cells_of(text, "SAC (`sac`)")[1] == "58.3 (short: 1k-1.5k of 497.5k) (paper 28.0)"
    err = capsys.readouterr().err.splitlines()  # every run is short of its task's budget, each listed
    i = err.index("warning: 4 runs ended before the budget and are scored at the last episode (cells marked `short`):")
    assert err[i + 1:i + 5] == [
        "  door-open `fudrl_rho0.05_lam80` seed 0: 4k of 200k steps (door-open__fudrl_rho0.05_lam80__0__1700000000)",
        "  door-open `fudrl_rho0.05_lam80` seed 1: 4k of 200k steps (door-open__fudrl_rho0.05_lam80__1__1700000000)",
        "  push `sac` seed 0: 1k of 497.5k steps (push__sac__0__1700000000)",
        "  push `sac` seed 1: 1.5k of 497.5k steps (push__sac__1__1700000000)"]
    text = report.main(["--out", str(tmp_path / "out"), "--no-figures", "--window", "1"])
    assert "w = 1 episodes" in text


def test_main_refuses_bad_numbers_and_no_runs(tmp_path, capsys):
    root = fig6_runs(tmp_path / "runs")
    for argv, message in ((["--window", "0"], "--window must be positive"),
                          (["--window", "-3"], "--window must be positive"),
                          (["--budget", "0"], "argument --budget: the budget must be positive, got 0"),
                          (["--budget", "-1"], "argument --budget: the budget must be positive, got -1"),
                          (["--budget", "2k"], "argument --budget: expected paper, run or a number of steps, got '2k'")):
        with pytest.raises(SystemExit) as e:
            report.main(["--runs", str(root), "--out", str(tmp_path / "out"), "--no-figures", *argv])
        assert e.value.code == 2
        assert capsys.readouterr().err.rstrip("\n").endswith(f": error: {message}"), argv
    assert report.budget_arg("paper") == "paper" and report.budget_arg("run") == "run"
    assert report.budget_arg("1") == 1
    (tmp_path / "bad" / "x").mkdir(parents=True)
    (tmp_path / "bad" / "x" / "summary.json").write_text("{")
    with pytest.raises(SystemExit) as e:
        report.main(["--runs", str(tmp_path / "bad"), "--out", str(tmp_path / "out")])
    assert e.value.code == (f"error: no run folders (episodes.csv or summary.json) under {tmp_path / 'bad'} that "
                            "can be read (1 skipped)")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as e:
        report.main(["--runs", str(tmp_path / "empty"), "--out", str(tmp_path / "out")])
    assert e.value.code == f"error: no run folders (episodes.csv or summary.json) under {tmp_path / 'empty'}"


def test_help_shows_each_default_once(capsys):
    """--help: the defaults of the options that have one, the budget's said in its help (not again), none for the
    options without one (--fig6-seed, the flags)."""
    with pytest.raises(SystemExit) as e:
        report.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.split("\n\n")[1] == "Tables and figures of the FuD-RL paper's Section V from run folders."
    flat = "".join(out.split("options:", 1)[1].split())  # without the spaces, which the wrapping adds
    options = ["--runs RUNS", "--out OUT", "--budget BUDGET", "--window WINDOW", "--threshold THRESHOLD", "--compare",
               "--no-figures", "--paper PAPER", "--fig6-exp FIG6_EXP", "--fig6-task FIG6_TASK", "--fig6-seed FIG6_SEED"]
    helps = {}
    for option, after in zip(options, options[1:] + [None]):
        rest = flat.split(option.replace(" ", ""), 1)[1]
        helps[option] = rest.split(after.replace(" ", ""), 1)[0] if after else rest
    want = {
        "--runs RUNS": "folder searched for run folders (default: runs)",
        "--out OUT": f"folder for report.md and the figures (default: {ROOT / 'benchmark' / 'out'})",
        "--budget BUDGET": "step budget of RAS: `paper` (default: each task's budget of the paper's Sec. V-C, as the "
                           "authors' analysis code: drawer-open 150,000, door-open 200,000, window-open 100,000, "
                           "window-close 100,000, push 497,500, button-press-topdown 200,000), `run` (each run's "
                           "--total-timesteps; 500,000 without summary.json) or a number of steps",
        "--window WINDOW": "RAS window w in episodes (default: 150)",
        "--threshold THRESHOLD": "r_D above this counts as high (Fig. 6) (default: 0.5)",
        "--compare": "put the paper's numbers and the differences next to ours",
        "--no-figures": "write the tables only",
        "--paper PAPER": f"the paper's numbers (default: {ROOT / 'benchmark' / 'paper_tables.json'})",
        "--fig6-exp FIG6_EXP": "setting of the Fig. 6 traces (default: fudrl_rho0.05_lam80)",
        "--fig6-task FIG6_TASK": "task of the Fig. 6 traces (default: door-open)",
        "--fig6-seed FIG6_SEED": "seed of the Fig. 6 traces (default: lowest)",
    }
    assert helps == {option: "".join(text.split()) for option, text in want.items()}


# ---------------------------------------------------------------------------------------------------------------
# Fig. 6's zoomed inset


def zoomed(values: list, tmp_path):
    """The r_P axis of Fig. 6 for one positive trace with these r_P values (r_D spans [-0.9, 0.9]: never zoomed)."""
    run = report.RunRecord(tmp_path, "fudrl_rho0.05_lam80", "door-open", 0, 0, [], [], None)
    steps = np.arange(1, len(values) + 1, dtype=float)
    traces = {"positive": {"step": steps, "r_P": np.array(values), "r_D": np.linspace(-0.9, 0.9, len(values))}}
    import matplotlib.pyplot as plt

    fig = report.traces_figure(run, traces, 0.5)
    plt.close(fig)  # read, not shown
    return fig.axes[0]


def test_fig6_zooms_only_below_a_range_of_0_2(tmp_path):
    """r_P from 0.0 to 0.2 spans exactly ZOOM_BELOW = 0.2: no inset; from 0.0 to 0.19: an inset. The r_P and r_D
    panels share their step axis."""
    assert report.ZOOM_BELOW == 0.2
    ax_p = zoomed([0.0, 0.5], tmp_path)
    ax_d = ax_p.figure.axes[1]
    assert ax_p.get_shared_x_axes().joined(ax_p, ax_d) and ax_d.get_xlabel() == "step in episode"
    assert zoomed([0.0, 0.1, 0.2], tmp_path).child_axes == []
    assert len(zoomed([0.0, 0.1, 0.19], tmp_path).child_axes) == 1


def test_fig6_inset_shows_the_trace_on_its_range_in_plain_numbers(tmp_path):
    """The inset draws the trace (steps 1-3 against r_P 0.3, 0.3005, 0.301) in the trace's colour, on its range with
    a tenth of the range either side (0.001 -> 0.0001: 0.2999 to 0.3011), its tick labels without an offset; a flat
    trace gets 1e-6 either side. It sits in the lower half of the axis where the trace is above 0 (drawn in the
    upper half of [-1, 1]), in the upper half where it reaches 0 or below, so that it does not hide the trace."""
    ax = zoomed([0.3, 0.3005, 0.301], tmp_path)
    (inset,) = ax.child_axes
    (line,) = inset.get_lines()
    np.testing.assert_array_equal(line.get_xdata(), [1, 2, 3])
    np.testing.assert_array_equal(line.get_ydata(), [0.3, 0.3005, 0.301])
    from matplotlib.colors import to_rgba

    assert to_rgba(line.get_color()) == to_rgba(ax.get_lines()[0].get_color())
    np.testing.assert_allclose(inset.get_ylim(), (0.2999, 0.3011))
    assert inset.yaxis.get_major_formatter().get_useOffset() is False
    np.testing.assert_allclose(zoomed([0.5, 0.5], tmp_path).child_axes[0].get_ylim(), (0.5 - 1e-6, 0.5 + 1e-6))

    def vertical(values):  # (bottom, top) of the inset in the axis's fractions
        bounds = zoomed(values, tmp_path).child_axes[0].get_axes_locator()._bounds
        return bounds[1], bounds[1] + bounds[3]

    bottom, top = vertical([0.3, 0.31])
    assert 0 <= bottom and top <= 0.5
    bottom, top = vertical([0.0, 0.05])  # reaching 0
    assert 0.5 <= bottom and top <= 1


def test_ras_table_avg_is_the_papers_metric_only_with_all_six_tasks_at_their_budgets():
    """w=1, budget "paper": each of the six tasks has one run whose first episode ends at the task's budget and
    succeeds (100.0), its second a failure at 500k. Avg 100.0 vs the paper's SAC 40.9: +59.1. With door-open's run
    ending at 150k and 250k instead (closest to 200k: a tie, the earlier, 150k; not short), door-open and Avg get
    the paper's numbers without a difference."""
    from benchmark.experiments import PAPER_TASKS

    paper = {"t3": {"SAC": {"drawer-open": 53.5, "door-open": 35.2, "window-open": 39.7, "window-close": 32.8,
                            "push": 28.0, "button-press-topdown": 56.2, "avg": 40.9}}}
    budgets = {"drawer-open": 150_000, "door-open": 200_000, "window-open": 100_000, "window-close": 100_000,
               "push": 497_500, "button-press-topdown": 200_000}
    assert list(budgets) == list(PAPER_TASKS)
    runs = {t: rec("sac", t, 0, [1, 0], steps=[b, 500_000]) for t, b in budgets.items()}
    text = report.ras_table("T", {"sac": "SAC"}, settings_of(*runs.values()), "paper", 1, (paper, "t3"))
    assert cells_of(text, "SAC") == ["100.0 vs 53.5 (+46.5)", "100.0 vs 35.2 (+64.8)", "100.0 vs 39.7 (+60.3)",
                                     "100.0 vs 32.8 (+67.2)", "100.0 vs 28.0 (+72.0)", "100.0 vs 56.2 (+43.8)",
                                     "100.0 vs 40.9 (+59.1)", "1"]
    runs["door-open"] = rec("sac", "door-open", 0, [1, 0], steps=[150_000, 250_000])
    text = report.ras_table("T", {"sac": "SAC"}, settings_of(*runs.values()), "paper", 1, (paper, "t3"))
    assert cells_of(text, "SAC")[1] == "100.0 (paper 35.2)"
    assert cells_of(text, "SAC")[6] == "100.0 (paper 40.9, 6 tasks)"


def test_build_report_lists_renamed_and_unfinished_runs_in_order_and_makes_its_folder(tmp_path):
    """Renamed runs by (exp name, task, seed), unfinished runs by folder name, whatever the order of the runs given;
    the output folder is made with its parents. With figures, a run of an exp name of no table is drawn in
    curves_other.png, the one figure here, and the report shows it."""
    stage2 = {"preload_positives": "p.npz"}
    late = rec("sac", "push", 1, [0, 1], path=tmp_path / "b1", summary={"args": stage2})
    early = rec("sac", "door-open", 0, [0, 1], path=tmp_path / "b0", summary={"args": stage2})
    late.named_as = early.named_as = "sac_baseline"
    unfinished_z = rec("mine", "push", 0, [0, 1], path=tmp_path / "z__mine__0__1")
    unfinished_a = rec("mine", "push", 1, [1], path=tmp_path / "a__mine__1__1")
    runs = {("sac", "push", 1): late, ("sac", "door-open", 0): early, ("mine", "push", 0): unfinished_z,
            ("mine", "push", 1): unfinished_a}
    out = tmp_path / "deep" / "er" / "out"
    text = report.build_report(runs, out, 2000, 2, 0.5, False, {}, ("x", "door-open", None), figures=False)
    assert ("make:\n\n- `sac_baseline` as `sac`: door-open seed 0 (`b0`)\n- `sac_baseline` as `sac`: push seed 1 (`b1`)"
            "\n\n") in text
    assert ("### Unfinished runs (no summary.json; read from episodes.csv)\n\n- `a__mine__1__1`: 1 episodes, last step 500"
            "\n- `z__mine__0__1`: 2 episodes, last step 1000\n") in text
    assert [p.name for p in out.iterdir()] == ["report.md"]
    del runs[("sac", "push", 1)], runs[("sac", "door-open", 0)]
    text = report.build_report(runs, out, 2000, 2, 0.5, False, {}, ("x", "door-open", None))  # figures by default
    assert "### Figures\n\n![curves_other](curves_other.png)\n\n### Unfinished" in text
    assert (out / "curves_other.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == ["curves_other.png", "report.md"]


def test_ttfs_table_rows_of_other_tasks_and_cells_the_paper_lacks():
    """Rows in the given order, a setting without runs (g, first) left out. f: door-open TTFS 2 and three seeds
    never in 5, 7 and 8 episodes; reach (no paper number) TTFS 1. h: push TTFS 4 only. With the paper's Table I:
    2 - 420 = -418, 4 - 349 = -345; reach gets none, nor do the cells without runs ("none")."""
    settings = settings_of(
        rec("f", "door-open", 0, [0, 1]), rec("f", "door-open", 1, [0] * 7), rec("f", "door-open", 2, [0] * 5),
        rec("f", "door-open", 3, [0] * 8), rec("f", "reach", 0, [1]), rec("h", "push", 0, [0, 0, 0, 1]))
    rows = {"g": "G", "h": "H", "f": "F"}
    paper = {"t1": {"door-open": [420, 335], "push": [349, 172]}}
    text = report.ttfs_table("T", rows, settings, (paper, "t1"))
    assert text.splitlines()[2:] == [
        "| Setting | door-open | push | reach |", "|---|---|---|---|",
        "| H (`h`) | none | 4 ± 0 vs 349 ± 172 (-345) | none |",
        "| F (`f`) | 2 ± 0 (3/4 never, 5-8 of the paper's 1,000 episodes) vs 420 ± 335 (-418) | none | 1 ± 0 |"]


def test_build_report_tables_notes_and_fig6_without_a_negative_episode(tmp_path):
    """With --compare: Table I's cell against the paper's 420 ± 335 (TTFS 2: -418), Table III under its title; two
    script default names outside the rows named in one note; Fig. 6 of a run whose negative trace is missing (r_D
    0.9, 0.6, 0.2 of the positive: 2 above 0.5). No skipped folder: the opening ends with its marks."""
    fud = rec("fudrl_rho0.05_lam80", "door-open", 0, [0, 1], path=tmp_path / "fud")
    write_trace(fud.path, "last_success", rows=("1,0.1,0.9,0", "2,0.2,0.6,0", "3,0.3,0.2,1"))
    runs = {(r.exp_name, r.task, r.seed): r for r in (
        rec("furl_scratch_rho0.05", "door-open", 0, [0, 1]), rec("sac", "door-open", 0, [0, 1]),
        rec("sac_furl", "push", 0, [1]), rec("sac_fudrl", "push", 0, [1]), fud)}
    paper = json.loads((ROOT / "benchmark" / "paper_tables.json").read_text())
    text = report.build_report(runs, tmp_path / "out", 1000, 2, 0.5, True, paper, ("fudrl_rho0.05_lam80", "door-open",
                               None), figures=False)
    assert ("without a difference.\n\n### Table I. TTFS (episodes), FuRL rho=0.05 from scratch\n\n| Setting | door-open "
            "|\n|---|---|\n| FuRL rho=0.05 (`furl_scratch_rho0.05`) | 2 ± 0 vs 420 ± 335 (-418) |\n\n### Table III. FuD-RL "
            "lambda sweep at rho=0.05, SAC and FuRL rho=1.0, RAS (%)\n\n| Setting | door-open | Avg | seeds |") in text
    assert ("\n\n`sac_fudrl`, `sac_furl`: runs under a script's default exp name that are no row of the kit (without "
            "--preload-positives, with other flag values, or unfinished): the paper's rows of those scripts are Stage-2 "
            "runs (50 preloaded positive trajectories).") in text
    assert ("### Fig. 6. High-r_D steps (r_D > 0.5), door-open `fudrl_rho0.05_lam80` seed 0\n\npositive episode: 2 "
            "(paper: 443), negative episode: none (paper: 58); the paper's counts are of door-open, rho=0.05, lam=80, "
            "500-step episodes") in text
    # the same run with its negative trace alone: no positive episode, as the run had no success
    (fud.path / "traces" / "last_success.csv").rename(fud.path / "traces" / "last_failure.csv")
    text = report.build_report(runs, tmp_path / "out", 1000, 2, 0.5, False, paper, ("fudrl_rho0.05_lam80", "door-open",
                               None), figures=False)
    assert "\n\npositive episode: none (the run had no success), negative episode: 2\n" in text


def test_read_summary_quotes_the_first_100_characters_of_the_error(tmp_path):
    """A summary.json that cannot be read (here a folder of that name under a long path): the OS's message,
    "[Errno 21] Is a directory: '<path>'", cut at its 100th character."""
    path = tmp_path / ("d" * 120) / "summary.json"
    path.mkdir(parents=True)
    with pytest.raises(report.NotARun) as e:
        report.read_summary(path)
    message = f"[Errno 21] Is a directory: '{path}'"
    assert len(message) > 100
    assert str(e.value) == f"summary.json is not valid JSON (IsADirectoryError: {message[:100]})"


def test_fig6_panels_plot_each_trace_with_its_label_and_the_threshold_line(tmp_path):
    """Positive episode: r_P 0.1, 0.5, 0.9 and r_D 0.9, 0.6, -0.2 at steps 1-3; negative: r_P -0.5, 0.2 and r_D 0.7,
    0.1 at steps 1-2; threshold 0.5: 2 and 1 high-r_D steps. Each panel plots both traces against the step, each
    episode in one colour on both panels (the two episodes apart), labelled; r_D's panel has a line at the
    threshold; the title names the run and the counts."""
    import matplotlib.pyplot as plt

    run = report.RunRecord(tmp_path, "fudrl_rho0.05_lam80", "door-open", 0, 0, [], [], None)
    traces = {"positive": {"step": np.array([1.0, 2, 3]), "r_P": np.array([0.1, 0.5, 0.9]),
                           "r_D": np.array([0.9, 0.6, -0.2])},
              "negative": {"step": np.array([1.0, 2]), "r_P": np.array([-0.5, 0.2]), "r_D": np.array([0.7, 0.1])}}
    fig = report.traces_figure(run, traces, 0.5)
    plt.close(fig)
    ax_p, ax_d = fig.axes[:2]
    assert [t.get_text() for t in ax_p.get_legend().get_texts()] == ["positive episode", "negative episode"]
    assert [t.get_text() for t in ax_d.get_legend().get_texts()] == [
        "positive episode: 2 steps with r_D > 0.5", "negative episode: 1 steps with r_D > 0.5"]
    p_lines, d_lines = ax_p.get_lines(), ax_d.get_lines()
    for lines, name in ((p_lines, "r_P"), (d_lines, "r_D")):
        for line, kind in zip(lines, ("positive", "negative")):
            np.testing.assert_array_equal(line.get_xdata(), traces[kind]["step"])
            np.testing.assert_array_equal(line.get_ydata(), traces[kind][name])
    from matplotlib.colors import to_rgba

    assert [to_rgba(line.get_color()) for line in p_lines] == [to_rgba(line.get_color()) for line in d_lines[:2]]
    assert to_rgba(p_lines[0].get_color()) != to_rgba(p_lines[1].get_color())
    (threshold,) = d_lines[2:]
    np.testing.assert_array_equal(threshold.get_ydata(), [0.5, 0.5])
    assert ax_p.get_title() == ("Fig. 6: door-open, fudrl_rho0.05_lam80, seed 0\n"
                                "high-r_D steps: positive episode 2, negative episode 1")


def test_fig6_title_says_a_missing_negative_episode(tmp_path):
    """A run with its positive trace alone: the title counts it and says there is no negative episode, without the
    "no success" of a missing positive one."""
    import matplotlib.pyplot as plt

    run = report.RunRecord(tmp_path, "fudrl_rho0.05_lam80", "door-open", 0, 0, [], [], None)
    fig = report.traces_figure(run, {"positive": {"step": np.array([1.0, 2]), "r_P": np.array([0.1, 0.9]),
                                                  "r_D": np.array([0.9, 0.1])}}, 0.5)
    plt.close(fig)
    assert fig.axes[0].get_title().endswith("high-r_D steps: positive episode 1; no negative episode")


def test_fig3_plots_each_seeds_running_average_in_percent_and_its_ttfs(tmp_path):
    """Fig. 3, w=2: seed 0 [0, 1, 0, 0] ends at 500-2,000 with RAS 0, 50, 50, 0 %, first success at episode 2 (step
    1,000); seed 1 [0, 0, 1]: 0, 0, 50 %, first success at step 1,500. A grey vertical line at each TTFS step."""
    import matplotlib.pyplot as plt

    root = tmp_path / "runs"
    write_run_folder(root, "door-open", "furl_scratch_rho0.05", 0, [0, 1, 0, 0])
    write_run_folder(root, "door-open", "furl_scratch_rho0.05", 1, [0, 0, 1])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, report.FIG3_EXPS, ["door-open"], 2, "Fig. 3", per_seed=True)
    plt.close(fig)
    lines = fig.axes[0].get_lines()
    curves = [line for line in lines if line.get_marker() not in ("None", "", None)]
    assert len(curves) == 2
    np.testing.assert_array_equal(curves[0].get_xdata(), [500, 1000, 1500, 2000])
    np.testing.assert_allclose(curves[0].get_ydata(), [0, 50, 50, 0])
    np.testing.assert_array_equal(curves[1].get_xdata(), [500, 1000, 1500])
    np.testing.assert_allclose(curves[1].get_ydata(), [0, 0, 50])
    verticals = sorted(line.get_xdata()[0] for line in lines if line not in curves)
    assert verticals == [1000, 1500]


def test_fig3_per_seed_names_every_seed_without_a_success_and_plots_every_setting(tmp_path):
    """per_seed: seeds 1 and 2 of furl_scratch_rho0.05 never succeed: "no success: seed 1, seed 2"; a second
    setting asked for in the same panel gets its seeds' lines too (2 + 1 curves)."""
    import matplotlib.pyplot as plt

    root = tmp_path / "runs"
    write_run_folder(root, "door-open", "furl_scratch_rho0.05", 0, [0, 1])
    write_run_folder(root, "door-open", "furl_scratch_rho0.05", 1, [0, 0])
    write_run_folder(root, "door-open", "furl_scratch_rho0.05", 2, [0, 0])
    write_run_folder(root, "door-open", "furl_stage1_rho0.05", 0, [1, 1])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, ["furl_scratch_rho0.05", "furl_stage1_rho0.05"], ["door-open"], 2, "Fig. 3",
                               per_seed=True)
    plt.close(fig)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.texts] == ["no success: seed 1, seed 2"]
    assert " ".join(fig._suptitle.get_text().split()) == \
        "Fig. 3: running-average success (w = 2), one line per seed, 1-3 seeds"
    assert len([line for line in ax.get_lines() if line.get_marker() not in ("None", "", None)]) == 4


def test_fig4_colours_follow_the_title_reds_blues_and_green(tmp_path):
    """Fig. 4's title says "FuD-RL in reds, FuRL in blues, SAC in green": the FuD-RL curve is red-dominant, the FuRL
    curve blue-dominant, SAC's tab:green."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    root = tmp_path / "runs"
    for exp_name in ("fudrl_rho0.05_lam80", "furl_rho1.0", "sac"):
        write_run_folder(root, "door-open", exp_name, 0, [0, 1, 1])
    settings = report.by_setting(report.load_runs(root)[0])
    fig = report.curves_figure(settings, report.FIG4_EXPS, ["door-open"], 2, "Fig. 4", max_cols=1)
    plt.close(fig)
    assert "FuD-RL in reds, FuRL in blues, SAC in green" in " ".join(fig._suptitle.get_text().split())
    curves = [line for line in fig.axes[0].get_lines() if line.get_marker() not in ("None", "", None)]
    (r1, g1, b1, _), (r2, g2, b2, _), sac = (to_rgba(line.get_color()) for line in curves)
    assert r1 > max(g1, b1) and b2 > max(r2, g2) and sac == to_rgba("tab:green")


def test_fig4_mean_curve_band_and_ttfs_line(tmp_path):
    """Fig. 4, w=2, sac: seed 0 [0, 1, 1] (RAS 0, 50, 100 %), seed 1 [0, 0] (0, 0 %): the mean curve at steps 500,
    1,000, 1,500 is 0, 25, 100 %; the band from the lowest to the highest seed only where both seeds have the
    episode (steps 500-1,000, up to 50 %); the dashed mean-TTFS line at step 1,000 (seed 0's episode 2; seed 1 has
    none) in the setting's colour. Three settings with the same curve are named pair by pair."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgba

    root = tmp_path / "runs"
    write_run_folder(root, "door-open", "sac", 0, [0, 1, 1])
    write_run_folder(root, "door-open", "sac", 1, [0, 0])
    fig = report.curves_figure(report.by_setting(report.load_runs(root)[0]), ["sac"], ["door-open"], 2, "Fig. 4")
    plt.close(fig)
    ax = fig.axes[0]
    (curve,) = [line for line in ax.get_lines() if line.get_marker() not in ("None", "", None)]
    np.testing.assert_allclose(curve.get_xdata(), [500, 1000, 1500])
    np.testing.assert_allclose(curve.get_ydata(), [0, 25, 100])
    (band,) = [c for c in ax.collections if len(c.get_paths())]
    xy = np.concatenate([p.vertices for p in band.get_paths()])
    assert (xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()) == (500, 1000, 0, 50)
    (ttfs,) = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert list(ttfs.get_xdata()) == [1000, 1000] and to_rgba(ttfs.get_color()) == to_rgba(curve.get_color())

    root = tmp_path / "same"
    for exp_name in ("fudrl_rho0.05_lam30", "fudrl_rho0.05_lam80", "furl_rho1.0"):
        write_run_folder(root, "door-open", exp_name, 0, [0, 1])
    fig = report.curves_figure(report.by_setting(report.load_runs(root)[0]), report.FIG4_EXPS, ["door-open"], 2, "F")
    plt.close(fig)
    assert [t.get_text() for t in fig.axes[0].texts] == [
        "same curve: fudrl_rho0.05_lam30 = fudrl_rho0.05_lam80; fudrl_rho0.05_lam30 = furl_rho1.0; "
        "fudrl_rho0.05_lam80 = furl_rho1.0"]
    # one seed each: no band, so the title says none; then the seeds (the title wrapped to the figure's width)
    assert " ".join(fig._suptitle.get_text().split()) == (
        "F: running-average success (w = 2), mean over seeds, FuD-RL in reds, FuRL in blues "
        "fudrl_rho0.05_lam30: 1 seed; fudrl_rho0.05_lam80: 1 seed; furl_rho1.0: 1 seed")


def sac_and_furl_settings(root: Path, tasks: list) -> dict:
    """The settings of one seed of `sac` and of `furl_scratch_rho0.05` on each task, two episodes each (0 then 1)."""
    for task in tasks:
        write_run_folder(root, task, "sac", 0, [0, 1])
        write_run_folder(root, task, "furl_scratch_rho0.05", 0, [0, 1])
    return report.by_setting(report.load_runs(root)[0])


def test_curves_panels_are_titled_and_labelled_and_the_spare_ones_hidden(tmp_path):
    """Four tasks on three columns: two rows, each panel titled with its task, its axes "env steps" and "RAS (%),
    w=2"; the two spare panels are switched off. The legend's TTFS line is dashed in Fig. 4 (the mean-TTFS lines are
    dashed), solid in Fig. 3 (one solid line per seed)."""
    import matplotlib.pyplot as plt

    tasks = ["door-open", "drawer-open", "push", "window-open"]
    settings = sac_and_furl_settings(tmp_path / "runs", tasks)
    fig = report.curves_figure(settings, ["sac"], tasks, 2, "F")
    plt.close(fig)
    assert len(fig.axes) == 6
    assert [ax.get_title() for ax in fig.axes[:4]] == tasks
    assert all(ax.get_xlabel() == "env steps" and ax.get_ylabel() == "RAS (%), w=2" for ax in fig.axes[:4])
    assert [ax.axison for ax in fig.axes] == [True] * 4 + [False] * 2

    def ttfs_handle(fig, label):
        legend = fig.axes[0].get_legend()
        texts = [t.get_text() for t in legend.get_texts()]
        return legend.legend_handles[texts.index(label)]

    assert ttfs_handle(fig, "mean TTFS step").get_linestyle() == "--"
    fig = report.curves_figure(settings, report.FIG3_EXPS, ["door-open"], 2, "Fig. 3", per_seed=True)
    plt.close(fig)
    assert ttfs_handle(fig, "TTFS (first success)").get_linestyle() == "-"


def test_write_figures_lays_out_each_figure_and_saves_it_at_120_dpi(tmp_path, monkeypatch):
    """Runs of `sac` and `furl_scratch_rho0.05` on four tasks (door-open and button-press-topdown among them, Fig. 4's
    tasks): Fig. 3 is one line per seed on three columns (two rows for four tasks), Fig. 4 one column of its two
    tasks with mean curves, a table's curves mean curves on three columns; each figure is titled with its name, and
    each PNG is its size in inches times 120 dots."""
    import struct

    made = []
    curves_figure = report.curves_figure

    def recorded(settings, exp_names, tasks, w, name, per_seed=False, max_cols=3):
        fig = curves_figure(settings, exp_names, tasks, w, name, per_seed, max_cols)
        if fig is None:  # a table none of whose settings ran
            return fig
        made.append({"name": name, "per_seed": per_seed, "fig": fig, "size": tuple(fig.get_size_inches()),
                     "shape": fig.axes[0].get_subplotspec().get_gridspec().get_geometry()})
        return fig

    monkeypatch.setattr(report, "curves_figure", recorded)
    tasks = ["door-open", "button-press-topdown", "push", "window-open"]
    settings = sac_and_furl_settings(tmp_path / "runs", tasks)
    out = tmp_path / "report"
    out.mkdir()
    report.write_figures(settings, {}, None, out, 2, 0.5)
    by_name = {m["name"]: m for m in made}
    fig3 = by_name["Fig. 3: FuRL rho=0.05 from scratch"]
    assert fig3["per_seed"] is True and fig3["shape"] == (2, 3)
    fig4 = by_name["Fig. 4"]
    assert fig4["per_seed"] is False and fig4["shape"] == (2, 1)
    tables = [m for name, m in by_name.items() if not name.startswith("Fig.")]
    assert tables and all(m["per_seed"] is False and m["shape"] == (2, 3) for m in tables)
    for m in made:
        assert m["name"] in m["fig"]._suptitle.get_text()
    for png, m in ((out / "fig3.png", fig3), (out / "fig4.png", fig4)):
        width, height = struct.unpack(">II", png.read_bytes()[16:24])  # the PNG's IHDR
        assert (width, height) == (round(m["size"][0] * 120), round(m["size"][1] * 120))
