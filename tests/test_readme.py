"""README's commands as a newcomer meets them: every `python ...` line of its shell blocks names real flags.

Each training-script command is parsed by the script's own tyro parser (so flags, choices and values are checked
without running anything heavy); every other tool is asked for `--help`. The weights download command of the
README and of the offline error is checked against the installed huggingface_hub's command line.
"""
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import tyro

from conftest import ROOT, load_script, run_python

README = (ROOT / "README.md").read_text()
TRAINING = ("sac_baseline.py", "sac_furl.py", "sac_fudrl.py", "ablations/")


def shell_commands() -> list:
    """The `python ...` command lines of README's bash blocks, continuation lines joined, comments dropped."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", README, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            for part in line.split(";"):
                part = part.strip()
                m = re.search(r"\bpython (\S+\.py)(.*)$", part)
                if m and "$" not in m.group(1):
                    out.append((m.group(1), shlex.split(m.group(2).replace("$seed", "0"))))
    return out


COMMANDS = shell_commands()


def test_readme_has_the_commands_a_newcomer_needs():
    scripts = {script for script, _ in COMMANDS}
    assert {"sac_fudrl.py", "sac_furl.py", "sac_baseline.py", "tools/evaluate.py", "tools/expert_positives.py"} <= scripts
    assert "source .venv/bin/activate" in README and "make setup" in README


@pytest.mark.parametrize("script,argv", [c for c in COMMANDS if c[0].startswith(TRAINING)],
                         ids=lambda c: c if isinstance(c, str) else " ".join(c)[:60])  # fmt: skip
def test_training_commands_parse(script, argv):
    argv = [a for a in argv if a not in ("--help",)]
    if any(a in ("RUN_DIR", "PATH") for a in argv):
        pytest.skip("placeholder argument")
    module = load_script(script)
    args = tyro.cli(module.Args, args=argv)  # exits 2 on an unknown flag or a bad choice
    assert isinstance(args, module.Args)


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted({c[0] for c in COMMANDS if not c[0].startswith(TRAINING)}))
def test_other_tools_answer_help(script):
    proc = run_python(ROOT / script, "--help", timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage" in proc.stdout.lower()


@pytest.mark.slow
def test_weights_download_command_exists_in_the_installed_hub():
    """`hf download jasonyma/LIV model.pt --local-dir .` (README and the offline error) is a real command here."""
    from fudrl_utils import weights

    assert f"`{weights.LIV_DOWNLOAD}`" in README or weights.LIV_DOWNLOAD in README
    hf = Path(sys.executable).parent / "hf"
    assert hf.exists(), "huggingface_hub's `hf` command is not installed next to this Python"
    words = shlex.split(weights.LIV_DOWNLOAD)
    proc = subprocess.run([str(hf), *words[1:2], "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "--local-dir" in proc.stdout, proc.stdout[-1000:] + proc.stderr[-1000:]
    assert "huggingface-cli" not in README


LISTED_TAGS = set(re.findall(r"`((?:charts|rewards|losses)/[A-Za-z0-9_]+)`", README))


@pytest.mark.runs("base", "furl_scratch", "furl_preload", "fudrl_scratch", "fudrl_preload", "no_positional_preload")
def test_every_logged_tag_is_listed(runs):
    """Each scalar tag the runs of each script write is in README as the full tag, and README lists no tag that no
    run writes (Stage 1 tags from the runs from scratch, Stage 2 tags from the preloading runs; no run succeeds, so
    charts/ttfs, written from the first success on, is left out of that check)."""
    written = set()
    for name in ("base", "furl_scratch", "furl_preload", "fudrl_scratch", "fudrl_preload", "no_positional_preload"):
        tags = set(runs.get(name).tags())
        assert not tags - LISTED_TAGS, f"{name} writes tags README does not list: {sorted(tags - LISTED_TAGS)}"
        written |= tags
    # charts/ttfs is written from the first successful episode on: no run here has one
    assert LISTED_TAGS - {"charts/ttfs"} == written, f"README lists tags no run writes: {sorted(LISTED_TAGS - written)}"
    assert len(LISTED_TAGS) == 22  # 10 of every script, 6 more of the VLM scripts', 6 more of sac_fudrl.py's
