"""fudrl_utils/resume.py beyond tests/unit/test_pinned_resume.py: the command line read when none is passed, `=` in a
flag's value, the v3 suffix only for the task, and the words of the refusals; on a checkpoint stood in for
(checkpoint.load's answer). Expected values by hand from the rule "a flag given must equal the run's value, except
the budget and what is written; a flag not given takes the run's value"."""
import sys
from dataclasses import dataclass

import pytest

from fudrl_utils import checkpoint, resume
from fudrl_utils.errors import UsageError


@dataclass
class Args:
    task: str = "door-open"
    reward_text: str = "open the door"
    output_dir: str = "runs"
    total_timesteps: int = 1000
    checkpoint_every: int = 0
    resume: str = ""


@dataclass
class Loop:
    global_step: int = 0
    episode: int = 0
    best_return: float = 0.0


RUN = {"task": "push", "reward_text": "push the puck", "output_dir": "runs", "total_timesteps": 1000,
       "checkpoint_every": 5}


def merged(monkeypatch, argv, saved=RUN, loop=None, **typed):
    monkeypatch.setattr(checkpoint, "load", lambda run_dir, script: {"args": saved, "loop": loop or {
        "global_step": 500, "episode": 1, "best_return": 0.0}})
    args = Args(resume="runs/r", **typed)
    return resume.resume_args(args, Args(), "sac_fudrl", Loop, argv=argv)[0]


def test_without_argv_the_command_line_after_the_script_name_is_read(monkeypatch):
    """argv not passed: sys.argv[1:] is the command line, its first word after the script included. The flag right
    after the script, `--checkpoint-every 0`, is given (the default 0, yet typed) and replaces the run's 5."""
    monkeypatch.setattr(sys, "argv", ["sac_fudrl.py", "--checkpoint-every", "0", "--resume", "runs/r"])
    got = merged(monkeypatch, None)
    assert got.checkpoint_every == 0 and got.task == "push"
    monkeypatch.setattr(sys, "argv", ["sac_fudrl.py", "--resume", "runs/r"])
    assert merged(monkeypatch, None).checkpoint_every == 5  # not typed: the run's value


def test_a_flags_name_ends_at_the_first_equals_sign():
    """`--output-dir=runs/a=b` names output_dir (the value may hold "=" itself); `--reward_text=x=y` names
    reward_text."""
    argv = ["--output-dir=runs/a=b", "--reward_text=x=y", "--resume", "runs/r"]
    assert resume.typed_flags(argv, Args()) == {"output_dir", "reward_text", "resume"}


def test_only_the_task_loses_a_v3_suffix(monkeypatch, capsys):
    """The v3 name is the task's own: `--output-dir runs-v3` is a new folder, not the run's "runs" (a change that
    may be made), and `--reward-text "push the puck-v3"` is another text than the run's, refused."""
    got = merged(monkeypatch, ["--resume", "runs/r", "--output-dir", "runs-v3"], output_dir="runs-v3")
    assert got.output_dir == "runs-v3"
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r", "--reward-text", "push the puck-v3"],
               reward_text="push the puck-v3")
    assert "--reward-text 'push the puck-v3' differs from the run's 'push the puck'" in capsys.readouterr().err


def test_a_refused_flag_is_named_as_typed_with_dashes(monkeypatch, capsys):
    """The refusal names the field reward_text as the flag a user types, "--reward-text": "error: --resume:
    --reward-text 'lift the cup' differs from the run's 'push the puck'; ..."."""
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r", "--reward-text", "lift the cup"], reward_text="lift the cup")
    err = capsys.readouterr().err
    assert err.startswith("error: --resume: --reward-text 'lift the cup' differs from the run's 'push the puck'; ")


def test_a_checkpoint_lacking_several_loop_fields_lists_them_with_commas(monkeypatch, capsys):
    """Two of the loop's fields missing, episode and best_return, are listed in the loop's order, comma-separated:
    "holds no episode, best_return of the loop's state"."""
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r"], loop={"global_step": 500})
    assert "checkpoint.pt holds no episode, best_return of the loop's state (an older sac_fudrl.py wrote it)" in \
        capsys.readouterr().err
