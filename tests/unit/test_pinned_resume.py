"""fudrl_utils/resume.py's merging of a run's arguments with the flags typed beside --resume, on a checkpoint stood in
for (checkpoint.load's answer): every expected value by hand from the rule "a flag given must equal the run's value,
except the budget and what is written; a flag not given takes the run's value"."""
from dataclasses import dataclass

import pytest

from fudrl_utils import checkpoint, resume
from fudrl_utils.errors import UsageError


@dataclass
class Args:
    task: str = "door-open"
    seed: int = 0
    lam: float = 80.0
    total_timesteps: int = 1000
    checkpoint_every: int = 0
    resume: str = ""
    new_flag: int = 7  # a flag the run's code did not have yet


@dataclass
class Loop:
    global_step: int = 0
    episode: int = 0


def merged(monkeypatch, argv: list, saved: dict, loop: dict = None, **typed):
    monkeypatch.setattr(checkpoint, "load", lambda run_dir, script: {"args": saved, "loop": loop or {
        "global_step": 500, "episode": 1}})
    args = Args(resume="runs/r", **typed)
    return resume.resume_args(args, Args(), "sac_fudrl", Loop, argv=argv)[0]


RUN = {"task": "push", "seed": 3, "lam": 30.0, "total_timesteps": 1000, "checkpoint_every": 5}


def test_a_flag_not_given_takes_the_runs_value_and_one_the_run_lacks_its_default(monkeypatch):
    got = merged(monkeypatch, ["--resume", "runs/r"], RUN)
    assert got == Args(task="push", seed=3, lam=30.0, total_timesteps=1000, checkpoint_every=5, resume="runs/r",
                       new_flag=7)


def test_the_full_v3_name_of_the_runs_task_is_the_same_task(monkeypatch):
    got = merged(monkeypatch, ["--resume", "runs/r", "--task", "push-v3"], RUN, task="push-v3")
    assert got.task == "push"


def test_the_budget_and_what_is_written_may_change(monkeypatch):
    got = merged(monkeypatch, ["--resume", "runs/r", "--total-timesteps", "2000", "--checkpoint-every", "0"], RUN,
                 total_timesteps=2000, checkpoint_every=0)
    assert (got.total_timesteps, got.checkpoint_every) == (2000, 0)  # typed, even where it is the default


def test_another_flag_that_differs_is_refused_naming_what_may_change(monkeypatch, capsys):
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r", "--lam", "80"], RUN, lam=80.0)
    assert capsys.readouterr().err == (
        "error: --resume: --lam 80.0 differs from the run's 30.0; only the budget (--total-timesteps) and what is "
        "written (--checkpoint-every, --keep-checkpoint, --save-model, --log-every, --output-dir, --overwrite) may "
        "change on resume\n")


def test_a_budget_below_the_steps_done_is_refused(monkeypatch, capsys):
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r", "--total-timesteps", "400"], RUN, total_timesteps=400)
    assert capsys.readouterr().err == ("error: --resume: --total-timesteps 400 is below the 500 steps the run has "
                                       "done\n")


def test_a_checkpoint_without_the_loops_state_names_what_it_lacks(monkeypatch, capsys):
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r"], RUN, loop={"global_step": 500})
    assert capsys.readouterr().err == (
        "error: --resume 'runs/r': checkpoint.pt holds no episode of the loop's state (an older sac_fudrl.py wrote "
        "it); resume it with that version of the code, or start the run again\n")
    with pytest.raises(UsageError):
        merged(monkeypatch, ["--resume", "runs/r"], RUN, loop={"global_step": 0, "other": 1})


def test_typed_flags_are_the_fields_a_command_line_names(monkeypatch):
    argv = ["--lam", "80", "--seed=2", "--no-checkpoint_every", "--unknown", "3", "-v", "--total-timesteps"]
    assert resume.typed_flags(argv, Args()) == {"lam", "seed", "checkpoint_every", "total_timesteps"}
