"""The score of `make mutants` per module: killed over the mutants that are not equivalent.

    python tests/mutation_scores.py            # after `make mutants`, from the project root

mutmut keeps each mutant's result in mutants/PATH.meta. A mutant is killed when a test failed on it (or it timed out);
it survives when every test that covers its function passed, and has no tests when no fast test calls that function.
`tests/mutants_left_out.txt` names the mutants left out of the score, with the reason: equivalent ones (no input can
tell them from the code) and a figure's styling. A listed mutant that a test kills counts as killed; a listed name
that mutmut no longer makes (its function changed since) is printed, so that the list is kept true.
"""
import json
import re
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LEFT_OUT = Path(__file__).with_name("mutants_left_out.txt")

KINDS = ("equivalent", "styling")
DETECTED = ("killed", "timeout")  # a test failed on the mutant, or it ran past mutmut's time limit


def mangled(module: str, function: str) -> str:
    """mutmut's name of a function's mutants: module.x_function, module.xǁClassǁmethod."""
    if "." in function:
        cls, method = function.split(".")
        return f"{module}.xǁ{cls}ǁ{method}"
    return f"{module}.x_{function}"


def numbers(tokens: list) -> list:
    """[3, 5, 6, 7] from ["3", "5-7"]."""
    out = []
    for token in tokens:
        first, _, last = token.partition("-")
        out.extend(range(int(first), int(last or first) + 1))
    return out


def left_out_mutants(path: Path = LEFT_OUT) -> dict:
    """{mutant name: kind} of the file's lines `MODULE FUNCTION NUMBERS  # KIND: why`."""
    kinds = {}
    for line in path.read_text().splitlines():
        listed, _, why = line.partition("#")
        if not listed.strip():
            continue
        module, function, *tokens = listed.split()
        kind = why.split(":", 1)[0].strip()
        for n in numbers(tokens):
            kinds[f"{mangled(module, function)}__mutmut_{n}"] = kind
        if kind not in KINDS:
            raise ValueError(f"{path.name}: {line!r} is not `MODULE FUNCTION NUMBERS  # KIND: why`, "
                             f"KIND one of {KINDS}")
    return kinds


def module_results(mutants_dir: Path) -> dict:
    """{module: {mutant name: mutmut's exit code}} of every .meta file under `mutants_dir`."""
    results = {}
    for meta in sorted(mutants_dir.rglob("*.py.meta")):
        module = ".".join(meta.relative_to(mutants_dir).with_suffix("").with_suffix("").parts)
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        if codes:
            results[module] = codes
    return results


def score(codes: dict, left_out: dict) -> Counter:
    """How many mutants of `codes` ({name: mutmut's exit code}) are killed, survived, have no tests, not checked, or
    are left out as `left_out` says, read as mutmut reads its exit codes."""
    from mutmut.stats import status_by_exit_code  # a development dependency: requirements-dev.txt

    counts = Counter()
    for name, code in codes.items():
        status = status_by_exit_code[code]
        if status in DETECTED:
            status = "killed"
        elif name in left_out and status in ("survived", "no tests"):
            status = left_out[name]
        counts[status] += 1
    return counts


def main() -> None:
    left_out = left_out_mutants()
    results = module_results(ROOT / "mutants")
    made = {name for codes in results.values() for name in codes}
    print(f"{'module':28s} {'killed':>6s} {'of':>5s} {'score':>6s}  survived  no tests  equivalent  styling")
    for module, codes in results.items():
        counts = score(codes, left_out)
        judged = len(codes) - counts["equivalent"] - counts["styling"]
        share = counts["killed"] / judged if judged else 1.0
        print(f"{module:28s} {counts['killed']:6d} {judged:5d} {share:6.1%}  {counts['survived']:8d}  "
              f"{counts['no tests']:8d}  {counts['equivalent']:10d}  {counts['styling']:7d}"
              + (f"  ({counts['not checked']} not run yet)" if counts["not checked"] else ""))
    stale = sorted(set(left_out) - made)
    if stale:
        print(f"\n{len(stale)} mutants in {LEFT_OUT.name} that mutmut no longer makes: {', '.join(stale)}")


if __name__ == "__main__":
    main()
