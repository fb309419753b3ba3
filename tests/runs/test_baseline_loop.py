"""sac_baseline.py's training loop in process, against values worked out without the script: what each replay row
holds (obs, action, r_task, done, next_obs), the episode counter, the first-success step and the return of each row
of episodes.csv, the preloaded transitions, and what a resume puts back.

The expected values come from elsewhere than the code under test:
  - obs and next_obs: MetaWorld's own env of the same task and seed, made here from MetaWorld's dict (not through the
    script's make_env), reset and stepped with the run's actions;
  - the actions before --learning-starts: the uniform samples of that env's action space seeded with the seed, as a
    CleanRL loop draws them (after it, the agent's actions are read back from the buffer and only replayed);
  - the success of each step: the schedule (tests/success_hook.py), by hand; r_task = success - 1 (FuRL's sparse
    reward); done = terminated only: MetaWorld's 500-step limit truncates (the replayed env says so at steps 499 and
    999) and is never stored as terminal, not even on a successful last step;
  - the rows of episodes.csv: by hand from the schedule.

SCHEDULE: episode 0 (global steps 0-499) succeeds at t = 100..130 (first success at its step 101, 31 successes:
return 31 - 500 = -469); episode 1 (500-999) succeeds at its last step t = 499 only (first success 500, return
-499), the step MetaWorld's time limit ends. 1,000 steps, updates from step 950 (batch 32).
"""
import numpy as np
import pytest
import torch

import sac_baseline as sb
import success_hook
from conftest import metaworld_env, read_episodes, replay, uniform_actions, write_positives

pytestmark = pytest.mark.slow  # the script's main end to end, in process

SCHEDULE = "0:100-131,1:499"
SUCCESS_STEPS = [*range(100, 131), 500 + 499]  # global steps whose success is 1, by hand from SCHEDULE
TOTAL, LEARNING_STARTS = 1000, 950
ROWS = [  # episodes.csv by hand: (global_step, episode, success, first_success_step, episodic_return)
    ("500", "1", "1", "101", -469.0),
    ("1000", "2", "1", "500", -499.0),
]


def scheduled_r_task(n: int) -> np.ndarray:
    success = np.zeros(n, np.float32)
    success[[s for s in SUCCESS_STEPS if s < n]] = 1.0
    return success - 1.0


class Buffers:
    """The replay buffers the script makes, in the order it makes them (one per main call)."""

    def __init__(self, module, monkeypatch):
        self.made = []
        cls = module.ReplayBuffer
        outer = self

        class Recorded(cls):
            def __init__(self, *a, **kw):
                super().__init__(*a, **kw)
                outer.made.append(self)

        monkeypatch.setattr(module, "ReplayBuffer", Recorded)


def args(tmp_path, **changes) -> sb.Args:
    return sb.Args(**{**dict(output_dir=str(tmp_path / "runs"), total_timesteps=TOTAL, learning_starts=LEARNING_STARTS,
                             batch_size=32, buffer_size=2000, log_every=500, checkpoint_every=0, save_model=False,
                             cuda=False), **changes})


@pytest.fixture(scope="module")
def baseline_run(tmp_path_factory):
    """The 1,000-step run, stopped by its budget at step 960 (inside episode 1, after the first updates) and resumed
    to 1,000: its run folder, the replay buffer of its resumed process, and MetaWorld's replay of its actions. The
    loop's decisions show in both processes' rows (0-959 restored from the checkpoint, 960-999 stored after it)."""
    with pytest.MonkeyPatch.context() as mp:
        truth_env = metaworld_env()  # before the schedule: MetaWorld's own env
        success_hook.install(SCHEDULE, mp)
        buffers = Buffers(sb, mp)
        tmp = tmp_path_factory.mktemp("baseline_loop")
        sb.main(args(tmp, total_timesteps=960, keep_checkpoint=True))
        (run_dir,) = (tmp / "runs").iterdir()
        sb.main(sb.Args(resume=str(run_dir), total_timesteps=TOTAL))
        rb = buffers.made[-1]
        return {"run_dir": run_dir, "rb": rb, "truth": replay(truth_env, rb.actions[:TOTAL].numpy())}


def test_replay_rows_are_metaworlds_transitions_with_the_scheduled_reward_and_no_terminal_at_the_time_limit(
        baseline_run):
    rb, truth = baseline_run["rb"], baseline_run["truth"]
    assert len(rb) == TOTAL and rb.ptr == TOTAL  # one row per step, in order
    # the uniform actions before --learning-starts, drawn from the seeded action space (the resumed process goes on
    # drawing where the checkpoint left the sampler); the agent's after it
    actions = rb.actions[:TOTAL].numpy()
    np.testing.assert_array_equal(actions[:LEARNING_STARTS], uniform_actions(LEARNING_STARTS))
    assert np.abs(actions[LEARNING_STARTS:]).max() <= 1.0
    # o_t and o_{t+1} of each transition as MetaWorld's env gives them for those actions; the row after an episode
    # end starts from the reset observation
    np.testing.assert_array_equal(rb.obs[:TOTAL].numpy(), truth["obs"])
    np.testing.assert_array_equal(rb.next_obs[:TOTAL].numpy(), truth["next_obs"])
    assert not np.array_equal(truth["obs"][500], truth["next_obs"][499])  # the reset is a real change
    # r_task = success - 1 of the schedule; done = terminated only: MetaWorld truncates at 499 and 999 (the step 999
    # successful too) and never terminates
    np.testing.assert_array_equal(rb.r_task[:TOTAL].numpy(), scheduled_r_task(TOTAL))
    assert truth["truncated"].nonzero()[0].tolist() == [499, 999] and not truth["terminated"].any()
    assert rb.dones[:TOTAL].tolist() == [0.0] * TOTAL


def test_episode_rows_count_episodes_first_success_and_return_by_hand(baseline_run):
    rows = read_episodes(baseline_run["run_dir"])[1]
    got = [(r["global_step"], r["episode"], r["success"], r["first_success_step"], float(r["episodic_return"]))
           for r in rows]
    assert got == ROWS


def test_preloaded_transitions_are_the_files_with_r_task_and_no_terminal(tmp_path, monkeypatch):
    """--preload-positives: the file's episodes, in its order (its failed episode left out), become the first replay
    rows: obs, actions, next_obs as the file holds them, r_task = the file's success - 1, done = 0 on every step
    (the file's episodes end by MetaWorld's time limit, a truncation)."""
    path = write_positives(tmp_path / "pos.npz", successes=(True, False, True), success_steps=(80, 500))
    with np.load(path) as f:
        raw = {k: f[k] for k in f.files}
    keep = np.r_[0:500, 1000:1500]  # episodes 0 and 2
    buffers = Buffers(sb, monkeypatch)
    sb.main(args(tmp_path, preload_positives=str(path), total_timesteps=3, learning_starts=1))
    rb = buffers.made[-1]
    assert len(rb) == 1000 + 3
    np.testing.assert_array_equal(rb.obs[:1000].numpy(), raw["obs"][keep])
    np.testing.assert_array_equal(rb.actions[:1000].numpy(), raw["actions"][keep])
    np.testing.assert_array_equal(rb.next_obs[:1000].numpy(), raw["next_obs"][keep])
    want_r = np.tile(np.r_[np.full(80, -1.0), np.zeros(420)], 2)  # successes at t = 80..499 of each episode
    np.testing.assert_array_equal(rb.r_task[:1000].numpy(), want_r)
    assert rb.dones[:1000].sum().item() == 0
    # the run's own first transition follows, from the env's reset observation
    np.testing.assert_array_equal(rb.obs[1000].numpy(), metaworld_env().reset()[0].astype(np.float32))



def test_a_resume_before_learning_starts_goes_on_drawing_the_seeded_uniform_actions(tmp_path, monkeypatch):
    """Stopped by a SIGTERM at step 20, before --learning-starts 100, and resumed: rows 20-119 hold the uniform
    samples 20-119 of the action space seeded with the seed, as the straight run draws them (a resume that did not
    put the sampler back would draw samples 0-79 again)."""
    import os
    import signal

    make_env = sb.make_env

    def terminated_at_step_20(task, seed):
        env = make_env(task, seed)
        step, steps = env.step, []

        def counted_step(action):
            steps.append(action)
            if len(steps) == 20:
                os.kill(os.getpid(), signal.SIGTERM)  # handled at the next step boundary: step 20's checkpoint
            return step(action)

        env.step = counted_step
        return env

    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    buffers = Buffers(sb, monkeypatch)
    try:
        with monkeypatch.context() as mp:
            mp.setattr(sb, "make_env", terminated_at_step_20)
            with pytest.raises(SystemExit) as stopped:
                sb.main(args(tmp_path, total_timesteps=120, learning_starts=100, batch_size=8))
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
    assert stopped.value.code == 143 and len(buffers.made[-1]) == 20
    (run_dir,) = (tmp_path / "runs").iterdir()
    sb.main(sb.Args(resume=str(run_dir)))
    rb = buffers.made[-1]
    assert len(rb) == 120
    np.testing.assert_array_equal(rb.actions[:100].numpy(), uniform_actions(100))
