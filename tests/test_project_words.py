"""The repository speaks of the project, to a user on their own machine: no path, variable or convention of the
machine it was written on, and no issue numbers (their history is in git). Every tracked text file is read."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

THIS = Path(__file__).relative_to(ROOT).as_posix()
TEXT = (".py", ".md", ".sh", ".txt", ".toml", ".cfg", ".ini", ".yml", ".yaml", "Makefile", ".gitignore", "run")

# (pattern, why it does not belong); matched case-insensitively, line by line
FORBIDDEN = [
    (r"\$\{?OUT\b", "an output variable no user's machine sets"),
    (r"(?<![\w.])/(work|root|home|opt|mnt/data)/", "an absolute path of one machine"),
    (r"/tmp/site\b", "the build machine's install folder"),
    (r"\bissues? ?#?\d+|(?<![\w&/#])#\d+\b|\bPR ?#?\d+", "an issue or pull-request number"),
    (r"\bdevice tool\b|\bto carry\b|`carry`|\bKINDS\.md\b|\.library\b", "a tool of the build machine"),
    (r"\b(a|this|short|next|earlier|later) session\b", "a working session, not the user's"),
    (r"\bsub-?agents?\b|\bhelper (agent|session)s?\b|\bcoding agent\b", "the authors' tooling"),
    (r"\blent\b|\bbare GPU machine\b", "a borrowed machine, not the user's"),
]
# pytest's own session ("the session's runs") is what the tests' pages and helpers mean by "session"
SESSION_OK = re.compile(r"\bpytest session\b|\bsession's\b|scope=\"session\"|request\.session|session_runs|SessionRuns")


def tracked_text_files() -> list:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    return [n for n in names if n.endswith(TEXT) and n != THIS and not n.startswith("tests/data/")
            and (ROOT / n).is_file()]  # a file deleted and not yet committed is gone


def offending_lines(path: str) -> list:
    out = []
    for number, line in enumerate((ROOT / path).read_text(errors="replace").splitlines(), 1):
        for pattern, why in FORBIDDEN:
            if re.search(pattern, line, re.IGNORECASE) and not SESSION_OK.search(line):
                out.append(f"{path}:{number}: {why}: {line.strip()[:120]}")
    return out


def test_no_file_names_the_machine_it_was_written_on():
    files = tracked_text_files()
    assert "README.md" in files and "benchmark/device_check.sh" in files and "tests/conftest.py" in files
    found = [line for path in files for line in offending_lines(path)]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("line", [
    'OUTPUT_DIR="${OUT:-device_check_out}"', "results in $OUT", "pip install --target /tmp/site x.whl",
    "# FuRL's goal texts (issue 17)", "see #35", "fixed in (#12)", "name both in the device tool's `carry`",
    "with the checkout that is about 55 MiB to carry", "sized for a short session on a bare GPU machine",
    "cd /work/main && make", "a path under /root/.cache", "written by a subagent",
])
def test_each_kind_of_word_is_caught(tmp_path, line, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "f.md").write_text(f"fine text\n{line}\n")
    assert [found.split(":")[1] for found in offending_lines("f.md")][:1] == ["2"]


@pytest.mark.parametrize("line", [
    "the session's runs start with the first test", "an RL agent and the relay agent", "the relay agent's session",
    "checkpoint_every episodes", "tmp_path / 'work'", "a pytest session", "python sac_fudrl.py --output-dir runs",
])
def test_the_legitimate_uses_are_not(tmp_path, line, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "f.md").write_text(line + "\n")
    assert offending_lines("f.md") == []
