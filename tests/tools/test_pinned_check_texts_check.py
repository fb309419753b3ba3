"""tools/check_texts.py's check, the refusals of bad input before the VLM loads or a frame is rendered: each message
with the flag and the value it names, each boundary of the tool's own flags (one side accepted, the other refused),
the run args it hands to sac_fudrl.py's own check_args, and each seed's scripted expert (its first success against
k, the lag gap and --hold; the printed lines; the extra expert of a goal image's configuration). MetaWorld's episodes
are replaced by stand-in envs whose step count is set by hand, so no episode runs; check_args is the scripts' own."""
import dataclasses
from types import SimpleNamespace

import pytest

from conftest import load_script
from fudrl_utils import errors

tool = load_script("tools/check_texts.py")
MAX = tool.fudrl.MAX_EPISODE_STEPS  # MetaWorld's 500 steps an episode


class Env:
    """A stand-in for a seed's MetaWorld env: the expert's step count goes in unwrapped.curr_path_length."""

    def __init__(self, task, seed, log):
        self.task, self.seed, self.log, self.closed = task, seed, log, False
        self.unwrapped = SimpleNamespace(curr_path_length=0)

    def close(self):
        self.closed = True
        self.log.calls.append(("close", self.seed))


@pytest.fixture
def experts(monkeypatch):
    """make_env and run_expert replaced: run_expert sets the step of the expert's first success to log.steps[seed]
    (60 unless set). check_args is the scripts' own, its argument copied into log.run_args as check hands it over."""
    log = SimpleNamespace(calls=[], run_args=[], steps={}, envs=[])
    real_check_args = tool.fudrl.check_args

    def make_env(task, seed):
        log.calls.append(("make_env", task, seed))
        env = Env(task, seed, log)
        log.envs.append(env)
        return env

    def run_expert(env, task):
        log.calls.append(("run_expert", task, env.seed))
        env.unwrapped.curr_path_length = log.steps.get(env.seed, 60)

    def check_args(run_args):
        log.run_args.append(dataclasses.replace(run_args))
        real_check_args(run_args)

    monkeypatch.setattr(tool.fudrl, "make_env", make_env)
    monkeypatch.setattr(tool.fudrl, "run_expert", run_expert)
    monkeypatch.setattr(tool.fudrl, "check_args", check_args)
    return log


def args_of(tmp_path, **changes):
    return tool.Args(**{"task": "door-open", "seeds": (0,), "vlm": "random:tiny", "k": 4, "lag_gap": 10,
                        "controls": 2, "hold": 10, "output_dir": str(tmp_path / "out"), "cuda": False, **changes})


def refused(args, capsys) -> str:
    """check(args) fails in one `error:` line (exit status 2); the message."""
    with pytest.raises(errors.UsageError) as exc:
        tool.check(args)
    assert exc.value.code == 2
    assert capsys.readouterr().err.splitlines() == [f"error: {exc.value}"]
    return str(exc.value)


@pytest.mark.parametrize("changes, message", [
    ({"seeds": ()}, "--seeds needs at least one seed"),
    ({"controls": 1}, "--controls must be at least 2 (a spread needs two rollouts a seed), got 1"),
    ({"hold": 0}, "--hold must lie in [1, 499], got 0"),
    ({"hold": 500}, "--hold must lie in [1, 499], got 500"),  # MAX_EPISODE_STEPS itself is out
    ({"near_at": 0.0}, "--near-at must lie in (0, 1), got 0.0"),  # an open interval: 0 is out
    ({"near_at": 1.0}, "--near-at must lie in (0, 1), got 1.0"),
])
def test_the_tools_own_flags_are_refused_with_the_flag_and_the_value(tmp_path, capsys, experts, changes, message):
    """The tool's own ranges, checked before the scripts' checks and before any expert: --seeds at least one,
    --controls at least 2, --hold in [1, MAX_EPISODE_STEPS - 1] = [1, 499], --near-at in the open (0, 1); the whole
    line as written in check's messages."""
    assert refused(args_of(tmp_path, **changes), capsys) == message
    assert experts.run_args == [] and experts.calls == []


def test_the_scripts_checks_refuse_an_unknown_vlm_before_any_expert_runs(tmp_path, capsys, experts):
    """The --vlm of the run args is the tool's: an unknown one is refused by the scripts' check of the VLM's name,
    before any seed's expert episode (not later, when the VLM loads)."""
    message = refused(args_of(tmp_path, vlm="foo"), capsys)
    assert message.startswith("unknown --vlm 'foo'")
    assert experts.calls == []


def test_the_lowest_controls_hold_and_near_at_are_accepted(tmp_path, capsys, experts):
    """--controls 2 (the fewest that have a spread), --hold 1 and --near-at just above 0 pass the tool's checks:
    check returns the seed's env with the expert's first success at step 60 (60 + 1 <= 500)."""
    envs = tool.check(args_of(tmp_path, controls=2, hold=1, near_at=1e-6))
    assert list(envs) == [0] and envs[0] == (experts.envs[0], 60)
    assert capsys.readouterr().err == ""


def test_the_highest_hold_passes_the_flags_range_and_meets_the_episodes_end(tmp_path, capsys, experts):
    """--hold 499 = MAX_EPISODE_STEPS - 1 lies in the flag's range; with the expert's first success at step 60 it
    overruns the episode (60 + 499 > 500): the refusal is the expert's, not the flag's."""
    assert refused(args_of(tmp_path, hold=MAX - 1), capsys) == (
        "the scripted expert of door-open succeeds at step 60 with seed 0: --hold (499) more steps overrun the "
        "episode's 500")
    assert experts.calls == [("make_env", "door-open", 0), ("run_expert", "door-open", 0)]


@pytest.mark.parametrize("k, lag_gap", [(3, 5), (7, 2)])
def test_the_experts_success_must_come_after_k_and_the_lag_gap(tmp_path, capsys, experts, k, lag_gap):
    """The first success T must lie above both k and the lag gap (a change s_t - s_{t-k} and a lagged pair need
    T > max(k, lag gap)): T = max(k, lag gap) is refused with both named, T = max + 1 accepted."""
    top = max(k, lag_gap)
    experts.steps[0] = top
    assert refused(args_of(tmp_path, k=k, lag_gap=lag_gap), capsys) == (
        f"the scripted expert of door-open succeeds at step {top} with seed 0: --k ({k}) and --lag-gap ({lag_gap}) "
        "must be below it")
    experts.steps[0] = top + 1
    envs = tool.check(args_of(tmp_path, k=k, lag_gap=lag_gap))
    assert envs[0][1] == top + 1


def test_the_expert_may_hold_up_to_the_episodes_last_step(tmp_path, capsys, experts):
    """T + --hold == MAX_EPISODE_STEPS is accepted (the hold ends on the episode's 500th step); one more step is
    refused, naming the seed whose expert overruns (seed 3, T = 490, the first seed fine at T = 60)."""
    experts.steps[3] = 490
    envs = tool.check(args_of(tmp_path, seeds=(0, 3), hold=10))
    assert {seed: steps for seed, (_, steps) in envs.items()} == {0: 60, 3: 490}
    capsys.readouterr()
    assert refused(args_of(tmp_path, seeds=(0, 3), hold=11), capsys) == (
        "the scripted expert of door-open succeeds at step 490 with seed 3: --hold (11) more steps overrun the "
        "episode's 500")


def test_the_run_args_are_the_tools_with_the_first_seed_and_the_smallest_buffer(tmp_path, experts):
    """sac_fudrl.py's check_args gets the run a run with these flags would make: the task, texts, VLM, its weights
    and dtype, the render quality, k, the lag gap, the output folder and --cuda as given; --seed the first of
    --seeds (7 of 7 3: the VLM loads with it); no buffer is made, so the smallest a run takes, an episode plus k rows
    (500 + 4) and a batch of 1. Its filled-in texts (door-open's defaults) come back into the tool's args."""
    args = args_of(tmp_path, seeds=(7, 3), vlm_dtype="bfloat16", render_quality="fast", cuda=True)
    tool.check(args)
    [run] = experts.run_args
    assert (run.task, run.seed, run.goal_text, run.baseline_text) == ("door-open", 7, None, None)
    assert (run.vlm, run.vlm_checkpoint, run.vlm_dtype, run.render_quality) == ("random:tiny", None, "bfloat16", "fast")
    assert (run.k, run.lag_gap, run.output_dir, run.cuda) == (4, 10, str(tmp_path / "out"), True)
    assert (run.buffer_size, run.batch_size) == (MAX + 4, 1)
    assert (args.goal_text, args.baseline_text) == tool.fudrl.TASK_TEXTS["door-open"]

    experts.run_args.clear()
    tool.check(args_of(tmp_path, seeds=(2,), vlm_dtype="float16", cuda=False))
    assert (experts.run_args[0].seed, experts.run_args[0].vlm_dtype, experts.run_args[0].cuda) == (2, "float16", False)


def test_each_seeds_expert_runs_in_turn_and_the_goal_images_seeds_are_all_given(tmp_path, capsys, experts):
    """--seeds 0 1: one line and one expert episode per seed, in order; each seed's goal image is the other's
    (goal_image_seeds), both already run: no extra expert, no env closed (main renders them)."""
    envs = tool.check(args_of(tmp_path, seeds=(0, 1)))
    assert capsys.readouterr().out.splitlines() == ["seed 0: the scripted expert of door-open",
                                                    "seed 1: the scripted expert of door-open"]
    assert experts.calls == [("make_env", "door-open", 0), ("run_expert", "door-open", 0),
                             ("make_env", "door-open", 1), ("run_expert", "door-open", 1)]
    assert [env for env, _ in envs.values()] == experts.envs and not any(e.closed for e in experts.envs)


def test_a_lone_seeds_goal_image_configuration_runs_its_expert_and_closes_it(tmp_path, capsys, experts):
    """--seeds 5 alone: its goal image is configuration 5 + 1 = 6's, whose expert must succeed too. The line
    names both seeds; 6's env is run and closed, and is not among the returned envs (only seed 5's)."""
    envs = tool.check(args_of(tmp_path, seeds=(5,)))
    assert capsys.readouterr().out.splitlines() == [
        "seed 5: the scripted expert of door-open",
        "seed 6: the scripted expert of door-open, for seed 5's goal image"]
    assert experts.calls == [("make_env", "door-open", 5), ("run_expert", "door-open", 5),
                             ("make_env", "door-open", 6), ("run_expert", "door-open", 6), ("close", 6)]
    assert list(envs) == [5] and envs[5] == (experts.envs[0], 60) and not experts.envs[0].closed


def test_the_json_says_what_metaworlds_reward_is(tmp_path, monkeypatch):
    """true_reward.what in the JSON names what the curves hold: MetaWorld's dense reward on arriving at each frame,
    o_0's from evaluate_state with a zero action (the tool's documented reward), and nothing around it."""
    from test_pinned_check_texts_main import BASELINE, GOAL, args_of as main_args_of, run_main, strict_json, two_seeds
    from test_pinned_check_texts_main import B, G

    run_main(monkeypatch, main_args_of(tmp_path), two_seeds(), {GOAL: G, BASELINE: B})
    what = strict_json((tmp_path / "checks" / "texts" / "door-open.json").read_text())["true_reward"]["what"]
    assert what.startswith("MetaWorld's dense reward on arriving at each frame")
    assert what.endswith("(o_0: evaluate_state with a zero action)")
