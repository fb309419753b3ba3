"""What a user would trip over: a text cut silently, a commit recorded too late, an expert rolled out twice."""
import json

import pytest
import torch

import sac_fudrl as sd
import sac_furl as sf
from conftest import FakeRenderer
from test_any_task import GOAL_STEPS
from fudrl_utils import checks, records


# Texts over CLIP's context (77 tokens with the start and end tokens) are refused, not cut
def test_a_text_of_77_tokens_passes_and_one_of_78_is_refused(capsys):
    checks.check_text_length(" ".join(["a"] * 75), "--goal-text")  # "a" is one BPE token: 75 + start + end = 77
    with pytest.raises(checks.UsageError):
        checks.check_text_length(" ".join(["a"] * 76), "--goal-text")  # 78
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("error: --goal-text: 'a a a") and "78 tokens" in line and "context of 77" in line


@pytest.mark.parametrize("module, flag", [(sf, "goal_text"), (sd, "goal_text"), (sd, "baseline_text")])
def test_the_scripts_refuse_a_long_text_before_anything_heavy(module, flag, tmp_path, capsys):
    long = "open the door " * 30  # 90 words, 90 tokens
    args = module.Args(task="door-open", vlm="random:tiny", output_dir=str(tmp_path / "runs"), **{flag: long})
    with pytest.raises(checks.UsageError):
        module.check_args(args)  # before the VLM, the env or the run folder exist
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"error: --{flag.replace('_', '-')}: ") and "92 tokens" in line
    assert not (tmp_path / "runs").exists()


# The commit a run starts with, recorded at its start
def test_the_commit_is_recorded_when_the_run_folder_is_made(tmp_path):
    args = sf.Args(output_dir=str(tmp_path), vlm="random:tiny")
    run_dir, writer, _ = records.open_run(args, torch.device("cpu"), None)
    writer.close()
    start = json.loads((run_dir / "start.json").read_text())
    assert start == {**records.git_state(), "started": start["started"], "args": start["args"]}
    assert start["args"]["vlm"] == "random:tiny"


def test_the_summary_keeps_the_start_commit_and_says_when_the_tree_changed(tmp_path, monkeypatch):
    args = sf.Args(output_dir=str(tmp_path), total_timesteps=1000, learning_starts=0)
    states = iter([{"git_commit": "a" * 40, "git_dirty": False}, {"git_commit": "b" * 40, "git_dirty": True}])
    monkeypatch.setattr(records, "git_state", lambda: next(states))
    run_dir, writer, _ = records.open_run(args, torch.device("cpu"), None)
    writer.close()
    log = records.EpisodeLog(run_dir / "episodes.csv", ["global_step", "success"])
    summary = records.write_summary(run_dir, args, log, 1.0, 1.0, {})
    assert (summary["git_commit"], summary["git_dirty"]) == ("a" * 40, False)  # the code the run started with
    assert summary["git_at_end"] == {"git_commit": "b" * 40, "git_dirty": True}
    monkeypatch.setattr(records, "git_state", lambda: {"git_commit": "a" * 40, "git_dirty": False})
    assert "git_at_end" not in records.write_summary(run_dir, args, log, 1.0, 1.0, {})  # unchanged: no second key


# The scripted expert: one rollout per start, in the training env itself
@pytest.mark.parametrize("module", [sf, sd], ids=["furl", "fudrl"])
def test_the_expert_runs_once_and_the_goal_frame_is_where_it_succeeded(module, tmp_path, monkeypatch):
    rollouts, frames_at = [], []
    real_policy = module.expert_policy

    def counted_policy(task):
        rollouts.append(task)
        return real_policy(task)

    class Renderer(FakeRenderer):  # records the env's step count at each frame
        def __init__(self, env, quality="default"):
            super().__init__(env, quality)
            self.env = env

        def __call__(self):
            frames_at.append(self.env.unwrapped.curr_path_length)
            return super().__call__()

    monkeypatch.setattr(module, "expert_policy", counted_policy)
    monkeypatch.setattr(module, "FrameRenderer", Renderer)
    module.main(module.Args(task="door-open", vlm="random:tiny", total_timesteps=3, learning_starts=1, batch_size=2,
                            output_dir=str(tmp_path), save_model=False, checkpoint_every=0))
    assert rollouts == ["door-open"]
    assert frames_at[0] == GOAL_STEPS["door-open"]  # o_g: the frame of the expert's first successful step
