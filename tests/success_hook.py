"""Successful episodes on a schedule, inside the real training loop: MetaWorld's `info["success"]` of the training
episodes is what a schedule says, so that tests reach Stage 2, relay-off, --save-positives and
--stop-after-successes in a few hundred steps, the same way every time. Test-only: nothing in the scripts changes.

A schedule is a comma-separated list of `[SEED/]EPISODE:FROM[-TO]`: in training episode EPISODE (0 = the first
episode of the process's training loop) the steps t = FROM .. TO - 1 (t = 0 is the episode's first step; TO
defaults to 500, the episode's end) succeed, in the env of seed SEED (every seed without one). Every other step
of a training episode fails. "1:100-131,3:499" makes steps 100-130 of episode 1 and the last step of episode 3
successful.

The scripted expert's rollout (run_expert: the first reset after one of MetaWorld's expert policies is made) keeps
MetaWorld's own success, so o_g is still the frame of the expert's first real success. The counters are attributes
of the env (`hook_episode`, `hook_expert`).

`install(text)` puts the schedule in this process now, `install(text, monkeypatch)` for one test (undone after
it); `install_on_import(text)` once the script imports MetaWorld (tests/stand_in/sitecustomize.py, in a fresh
interpreter: nothing heavy at start-up, and MetaWorld comes after the script has set MUJOCO_GL).
"""
import importlib.abc
import importlib.util
import sys

MAX_EPISODE_STEPS = 500  # MetaWorld's max_path_length


class Schedule:
    def __init__(self, text: str):
        self.text, self.items = text, []
        for item in filter(None, (part.strip() for part in text.split(","))):
            seed, _, rest = item.rpartition("/")
            episode, sep, steps = rest.partition(":")
            lo, _, hi = steps.partition("-")
            try:
                entry = (int(seed) if seed else None, int(episode), int(lo), int(hi) if hi else MAX_EPISODE_STEPS)
            except ValueError:
                entry = None
            if not sep or entry is None or not 0 <= entry[2] < entry[3] <= MAX_EPISODE_STEPS or entry[1] < 0:
                raise ValueError(f"success schedule {text!r}: {item!r} is not [SEED/]EPISODE:FROM[-TO] with "
                                 f"0 <= FROM < TO <= {MAX_EPISODE_STEPS}")
            self.items.append(entry)

    def succeeds(self, seed, episode: int, t: int) -> bool:
        return any((s is None or s == seed) and e == episode and lo <= t < hi for s, e, lo, hi in self.items)

    def successes(self, episode: int, seed=None) -> list:
        """The schedule of one training episode as 500 booleans (what the test expects the run to see)."""
        return [self.succeeds(seed, episode, t) for t in range(MAX_EPISODE_STEPS)]


_EXPERT_NEXT = [False]  # set when an expert policy is made: the next reset is the expert's rollout


def scheduled(env, schedule: Schedule, seed):
    """`env` with its reset counted and the success of its training steps taken from `schedule`."""
    reset, step = env.reset, env.step
    env.hook_seed, env.hook_episode, env.hook_expert = seed, -1, False

    def counted_reset(*args, **kwargs):
        out = reset(*args, **kwargs)
        env.hook_expert, _EXPERT_NEXT[0] = _EXPERT_NEXT[0], False
        if not env.hook_expert:
            env.hook_episode += 1
        return out

    def scheduled_step(action):
        obs, reward, terminated, truncated, info = step(action)
        if not env.hook_expert:
            t = env.curr_path_length - 1  # MetaWorld counts the step just taken
            info = {**info, "success": float(schedule.succeeds(env.hook_seed, env.hook_episode, t))}
        return obs, reward, terminated, truncated, info

    env.reset, env.step = counted_reset, scheduled_step
    return env


def schedule_envs(envs: dict, schedule: Schedule, setitem=None) -> None:
    """Each env class of MetaWorld's dict `envs` (ALL_V3_ENVIRONMENTS_GOAL_HIDDEN) replaced by a factory of scheduled
    envs; `setitem(envs, name, value)` (monkeypatch's) does the replacing where given."""
    def factory(env_class):
        return lambda seed=None: scheduled(env_class(seed=seed), schedule, seed)

    for name, cls in list(envs.items()):
        if setitem is None:
            envs[name] = factory(cls)
        else:
            setitem(envs, name, factory(cls))


def mark_experts(policies, setattr_=setattr) -> None:
    """metaworld.policies' ENV_POLICY_MAP: making an expert policy marks the next reset as the expert's rollout."""
    def factory(policy_class):
        def make(*args, **kwargs):
            _EXPERT_NEXT[0] = True
            return policy_class(*args, **kwargs)
        return make

    _EXPERT_NEXT[0] = False
    setattr_(policies, "ENV_POLICY_MAP", {name: factory(cls) for name, cls in policies.ENV_POLICY_MAP.items()})


def install(text: str, monkeypatch=None) -> Schedule:
    """Every MetaWorld goal-hidden env made from now on follows the schedule `text` (for one test: `monkeypatch`)."""
    import metaworld.env_dict
    import metaworld.policies

    schedule = Schedule(text)
    schedule_envs(metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_HIDDEN, schedule, monkeypatch and monkeypatch.setitem)
    mark_experts(metaworld.policies, monkeypatch.setattr if monkeypatch else setattr)
    return schedule


class _AfterImport(importlib.abc.MetaPathFinder):
    """Runs `then(module)` right after the module `name` is first executed."""

    def __init__(self, name: str, then):
        self.name, self.then = name, then  # then(module)

    def find_spec(self, fullname, path, target=None):
        if fullname != self.name:
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(fullname)
        exec_module = spec.loader.exec_module

        def exec_then(module):
            exec_module(module)
            self.then(module)

        spec.loader.exec_module = exec_then
        return spec


def after_import(name: str, then) -> None:
    """`then(module)` once the module `name` is first imported, by whatever imports it; nothing if it never is."""
    sys.meta_path.insert(0, _AfterImport(name, then))


def install_on_import(text: str) -> None:
    """As install, each part once its MetaWorld module is imported (by the script)."""
    schedule = Schedule(text)  # a bad schedule fails here, at start-up
    envs = lambda module: schedule_envs(module.ALL_V3_ENVIRONMENTS_GOAL_HIDDEN, schedule)  # noqa: E731
    sys.meta_path[:0] = [_AfterImport("metaworld.env_dict", envs), _AfterImport("metaworld.policies", mark_experts)]
