"""tools/check_texts.py's main end to end in a second: the task's checks, the VLM, the renderer, the rollouts, the
goal image of a configuration no seed gives and the figure replaced by small stand-ins whose embeddings are chosen
by hand, the measures, verdicts and text rows the tool's own. What main writes (the JSON file, key by key) and what
it prints (the table, the verdicts, the warnings, the lines of --paraphrases and --confusion), each value worked out
by hand from the stand-ins' vectors."""
import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import sac_fudrl
from conftest import load_script
from fudrl_utils import PROJECT_VERSION

tool = load_script("tools/check_texts.py")

G, B, E3 = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])  # g, b and a third axis
HALF = 0.5 * (G + B)  # where the near-success rollouts sit: cos 1/sqrt(2) with g, 0 with d = g - b
GOAL, BASELINE = sac_fudrl.TASK_TEXTS["door-open"]  # door-open's texts, as check_args fills them in
HOLD = 2


def strict_json(text: str):
    """json.loads that refuses NaN and the infinities (Python's json reads them by default)."""
    def refuse(name):
        raise AssertionError(f"bare {name} in the JSON")

    return json.loads(text, parse_constant=refuse)


def close(actual, expected, tol=1e-9) -> bool:
    """actual == expected, nested dicts (the same keys) and lists (the same lengths) down, floats within tol."""
    if isinstance(expected, dict):
        return isinstance(actual, dict) and set(actual) == set(expected) and all(
            close(actual[k], v, tol) for k, v in expected.items())
    if isinstance(expected, list):
        return isinstance(actual, list) and len(actual) == len(expected) and all(
            close(a, e, tol) for a, e in zip(actual, expected))
    if isinstance(expected, float) and not isinstance(actual, bool):
        return isinstance(actual, (int, float)) and abs(actual - expected) <= tol
    return type(actual) is type(expected) and actual == expected


class VLM:
    """A VLM whose text tower maps each text to a fixed vector (a text it does not know: e3); the image tower is never
    called (the rollouts come embedded)."""
    fingerprint = "feedbeef"
    dtype_name = "float16"

    def __init__(self, vectors: dict):
        self.vectors = vectors
        self.texts = []

    def encode_texts(self, texts):
        self.texts.extend(texts)
        return torch.tensor(np.array([self.vectors.get(t, E3) for t in texts]))


class Env:
    def __init__(self, name):
        self.name, self.closed = name, False

    def close(self):
        self.closed = True


def rollout(s, reward, success=None, policy=""):
    s = np.asarray(s, float)
    success = np.zeros(len(s), bool) if success is None else np.asarray(success, bool)
    return tool.Rollout(s, np.asarray(reward, float), success, policy)


def seed_rollouts(T, way_reward, held_success, near_success=((False,) * HOLD,) * 2):
    """One seed as the tool renders it with --hold 2 and --controls 2: the expert on a straight line from b (o_0) to g
    (o_T), then holding at g; its success flags: none on the way, `held_success` on o_T and the two held frames.
    Control "uniform" sits at b, control "held" at e3, T + 1 frames each (MetaWorld's reward 0 and 1); the stopped
    and perturbed near-success rollouts sit halfway between b and g (rewards 5, 6 and 7, 8)."""
    way = B + (np.arange(T + 1)[:, None] / T) * (G - B)
    expert = rollout(np.concatenate([way, [G] * HOLD]), [*way_reward, 10.0, 10.0],
                     [False] * T + list(held_success), "expert")
    controls = [rollout([B] * (T + 1), np.zeros(T + 1), policy="uniform"),
                rollout([E3] * (T + 1), np.ones(T + 1), policy="held")]
    near = {"stopped": rollout([HALF] * HOLD, [5.0, 6.0], near_success[0], "stopped"),
            "perturbed": rollout([HALF] * HOLD, [7.0, 8.0], near_success[1], "perturbed")}
    return tool.SeedRollouts(expert, T, controls, near)


def two_seeds():
    """Seed 0: T = 4, MetaWorld's reward (0, 2, 1, 3, 4) on the way (ranks (0, 2, 1, 3, 4): Spearman 1 - 6 * 2 / 120
    = 0.9), success on o_T and the first held frame (2 of 3), 1 stopped and 2 perturbed near-success frames counted
    as successes. Seed 1: T = 5, reward 0..5 (Spearman 1), success on all 3, no near-success frame a success."""
    return {0: seed_rollouts(4, [0.0, 2.0, 1.0, 3.0, 4.0], [True, True, False], ((False, True), (True, True))),
            1: seed_rollouts(5, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0], [True, True, True])}


def new_log():
    return SimpleNamespace(devices=[], loads=[], renderers=[], rollouts=[], goal_embeddings=[], figures=[])


def run_main(monkeypatch, args, rendered, vectors, checked=None, goal_image=G, log=None):
    """main(args) with the stand-ins: check gives a stand-in env per seed and the steps `checked` (the rollouts'
    own by default), rollouts gives `rendered[seed]`, goal_embedding gives `goal_image`, the figure only records.
    Returns (the result, the log of the stand-ins' calls; `log` when given, filled as main goes)."""
    log = new_log() if log is None else log
    envs = {seed: Env(f"env {seed}") for seed in rendered}
    checked = checked or {seed: r.steps for seed, r in rendered.items()}
    vlm = VLM(vectors)
    device = object()
    log.envs, log.vlm = envs, vlm

    class Renderer:
        size, crop = sac_fudrl.FrameRenderer.size, sac_fudrl.FrameRenderer.crop  # image_pipeline reads them

        def __init__(self, env, quality):
            self.env, self.quality, self.closed = env, quality, False
            log.renderers.append(self)

        def close(self):
            self.closed = True

    def load_vlm(name, checkpoint, seed, on, dtype):
        log.loads.append((name, checkpoint, seed, on is device, dtype))
        return vlm

    def rollouts(env, task, render, model, run_args, seed):
        log.rollouts.append((env.name, task, render.env is env, model is vlm, run_args is args, seed))
        return rendered[seed]

    def goal_embedding(task, seed, run_args, model):
        log.goal_embeddings.append((task, seed, run_args is args, model is vlm))
        return goal_image

    def figure(result, path):
        log.figures.append((result, path))
        return path

    monkeypatch.setattr(tool, "check", lambda a: {seed: (envs[seed], checked[seed]) for seed in a.seeds})
    monkeypatch.setattr(tool.hardware, "pick_device", lambda cuda: log.devices.append(cuda) or device)
    monkeypatch.setattr(tool.fudrl, "load_vlm", load_vlm)
    monkeypatch.setattr(tool.fudrl, "FrameRenderer", Renderer)
    monkeypatch.setattr(tool, "rollouts", rollouts)
    monkeypatch.setattr(tool, "goal_embedding", goal_embedding)
    monkeypatch.setattr(tool, "figure", figure)
    return tool.main(args), log


def args_of(tmp_path, **changes):
    return tool.Args(**{"task": "door-open", "seeds": (0, 1), "goal_text": GOAL, "baseline_text": BASELINE,
                        "controls": 2, "hold": HOLD, "near_at": 0.5, "k": 1, "lag_gap": 1, "vlm": "liv",
                        "vlm_checkpoint": "model.pt", "vlm_dtype": "float16", "render_quality": "fast", "cuda": False,
                        "output_dir": str(tmp_path / "checks" / "texts"), **changes})


# Every measure of the two seeds, by hand. The expert's way s_t = (x, 1 - x, 0), x = t / T: cos(s_t, g) =
# x / |s_t| rises from 0 to 1, cos(s_t - s_{t-1}, d) = 1 (every change along d = g - b), and the goal image of
# either seed is the other's o_T = g: the goal-image stream is the positional one. Rank 1, gap (last frame minus
# first: fewer than 20 frames) 1, lag 1. Played backwards: rank -1, gap -1, lag 0, directional -1, above0 0. The
# controls sit still (at b or e3): every cosine with g is 0 and every change is zero, so every measure is 0.
EXPERT = dict.fromkeys(tool.MEASURES, 1.0)
RANDOM = dict.fromkeys(tool.MEASURES, 0.0)
REVERSED = {"positional_rank": -1.0, "positional_gap": -1.0, "positional_lag": 0.0, "directional_mean": -1.0,
            "directional_above0": 0.0, "goal_image_rank": -1.0, "goal_image_gap": -1.0, "goal_image_lag": 0.0}


def test_main_writes_every_key_of_the_json_from_the_args_the_vlm_and_the_rollouts(tmp_path, monkeypatch):
    """Two seeds (0: T = 4, 1: T = 5), --hold 2, --controls 2, k = lag gap = 1, --vlm liv (trained weights). The
    JSON, read back strictly (no NaN), names the run as the args give it; the VLM's fingerprint and dtype are the
    loaded model's; the image pipeline is the scripts' at --render-quality fast; the goal images come from the other
    seed (0 <- 1, 1 <- 0: no goal image rendered apart); the expert's steps are the rollouts'; the controls' policies
    those of the first seed's rollouts in turn. The folder is made with its parents; the file is indented one space
    a level."""
    rendered = two_seeds()
    expected_image = sac_fudrl.image_pipeline(sac_fudrl.Args(render_quality="fast"))
    args = args_of(tmp_path)
    result, log = run_main(monkeypatch, args, rendered, {GOAL: G, BASELINE: B})
    path = tmp_path / "checks" / "texts" / "door-open.json"
    text = path.read_text()
    assert text.startswith('{\n "task": "door-open",\n "seeds": [\n  0,\n  1\n ],\n')  # indent=1
    written = strict_json(text)
    assert written == json.loads(json.dumps(result))  # the file is what main returns
    assert set(written) == {
        "task", "seeds", "goal_text", "baseline_text", "vlm", "vlm_checkpoint", "vlm_fingerprint", "vlm_dtype",
        "random_weights", "image", "k", "lag_gap", "end_fraction", "project_version", "controls", "hold", "near_at",
        "bootstrap_draws", "bootstrap_seed", "goal_image_seeds", "expert_steps", "control_policies", "means",
        "verdicts", "success_vs_failure", "true_reward", "per_seed", "curves"}  # no --paraphrases, no --confusion
    assert {key: written[key] for key in list(written)[:22]} == {
        "task": "door-open", "seeds": [0, 1], "goal_text": GOAL, "baseline_text": BASELINE, "vlm": "liv",
        "vlm_checkpoint": "model.pt", "vlm_fingerprint": "feedbeef", "vlm_dtype": "float16", "random_weights": False,
        "image": expected_image, "k": 1, "lag_gap": 1, "end_fraction": 0.1, "project_version": PROJECT_VERSION,
        "controls": 2, "hold": 2, "near_at": 0.5, "bootstrap_draws": 2000, "bootstrap_seed": 0,
        "goal_image_seeds": {"0": 1, "1": 0}, "expert_steps": {"0": 4, "1": 5},
        "control_policies": ["uniform", "held"]}
    assert expected_image["render_quality"] == "fast"

    # the stand-ins were called as a run calls them: the device from --cuda, the VLM with its args, one renderer a
    # seed at --render-quality, closed with its env after the seed's rollouts; no goal image rendered apart
    assert log.devices == [False]
    assert log.loads == [("liv", "model.pt", 0, True, "float16")]
    assert log.vlm.texts == [GOAL, BASELINE]
    assert [(r.env.name, r.quality, r.closed) for r in log.renderers] == [("env 0", "fast", True),
                                                                          ("env 1", "fast", True)]
    assert all(env.closed for env in log.envs.values())
    assert log.rollouts == [("env 0", "door-open", True, True, True, 0), ("env 1", "door-open", True, True, True, 1)]
    assert log.goal_embeddings == []
    assert len(log.figures) == 1 and log.figures[0][0] is result
    assert log.figures[0][1] == tmp_path / "checks" / "texts" / "door-open.png"


def test_main_writes_the_measures_verdicts_categories_and_curves_of_its_rollouts(tmp_path, monkeypatch):
    """The measures of two_seeds by hand (see EXPERT, RANDOM, REVERSED); the verdicts: the expert at 1 on every
    stream's measure in both seeds ([1, 1] interval), the controls at 0 ([0, 0]): clear, above every control in 2 of
    2 seeds. d = g - b: with g + b every change of the way (along g - b) would be at cosine 0, not 1.
    Success against failure: the failure frames (the controls' last 2: b, b, e3, e3) score cos(s, g) 0 and cos(s, d)
    (-1/sqrt(2) - 1/sqrt(2) + 0 + 0) / 4 = -sqrt(2)/4; near-success (b + g)/2: 1/sqrt(2) and 0; success (o_T and the
    held frames, g): 1 and 1/sqrt(2): ordered in both seeds. MetaWorld's success flags: 3 near-success frames of seed
    0 (1 stopped, 2 perturbed), none of seed 1; of o_T and the held frames, 2 and 3. The curves per seed: the expert's
    positional cos(s_t, g) on seed 0's way x = 0, 1/4, 1/2, 3/4, 1: x / sqrt(x^2 + (1 - x)^2) = 0, 1/sqrt(10),
    1/sqrt(2), 3/sqrt(10), 1; its directional curve 1 on t = 1..4."""
    result, _ = run_main(monkeypatch, args_of(tmp_path), two_seeds(), {GOAL: G, BASELINE: B})
    written = strict_json((tmp_path / "checks" / "texts" / "door-open.json").read_text())
    assert close(written["means"], {"expert": EXPERT, "random": RANDOM, "reversed": REVERSED})
    assert list(written["verdicts"]) == ["positional", "directional", "goal_image"]
    for stream, measure in (("positional", "positional_rank"), ("directional", "directional_mean"),
                            ("goal_image", "goal_image_rank")):
        v = written["verdicts"][stream]
        assert {key: v[key] for key in ("measure", "verdict", "seeds_above_every_control", "seeds",
                                        "controls_per_seed")} == {
            "measure": measure, "verdict": "clear", "seeds_above_every_control": 2, "seeds": 2, "controls_per_seed": 2}
        assert close([v["expert"], v["expert_interval"], v["controls"], v["controls_interval"]],
                     [1.0, [1.0, 1.0], 0.0, [0.0, 0.0]])

    r2 = math.sqrt(2)
    per_seed_categories = {"failure": {"positional": 0.0, "directional": -r2 / 4, "goal_image": 0.0},
                           "near_success": {"positional": 1 / r2, "directional": 0.0, "goal_image": 1 / r2},
                           "success": {"positional": 1.0, "directional": 1 / r2, "goal_image": 1.0}}
    sf = written["success_vs_failure"]
    assert list(sf) == ["positional", "directional", "goal_image", "near_success_frames_flagged_success",
                        "success_frames_flagged_success", "per_seed"]
    for stream in tool.STREAMS:
        assert close(sf[stream], {**{c: per_seed_categories[c][stream] for c in tool.CATEGORIES}, "ordered": True,
                                  "seeds_ordered": 2, "seeds": 2})
    assert sf["near_success_frames_flagged_success"] == {"0": 3, "1": 0}
    assert sf["success_frames_flagged_success"] == {"0": 2, "1": 3}
    assert close(sf["per_seed"], {"0": per_seed_categories, "1": per_seed_categories})

    assert list(written["per_seed"]) == ["0", "1"]
    for seed in ("0", "1"):
        assert close(written["per_seed"][seed], {"random": [RANDOM, RANDOM], "expert": EXPERT, "reversed": REVERSED})
    curves = written["curves"]
    assert list(curves) == ["0", "1"] and len(curves["1"]["expert"]["positional"]) == 6
    r10 = math.sqrt(10)
    assert curves["0"]["expert"]["positional"] == pytest.approx([0, 1 / r10, 1 / r2, 3 / r10, 1], abs=1e-12)
    assert curves["0"]["expert"]["goal_image"] == pytest.approx([0, 1 / r10, 1 / r2, 3 / r10, 1], abs=1e-12)
    assert curves["0"]["expert"]["directional"] == pytest.approx([1.0] * 4)
    assert curves["0"]["random"] == [{"positional": [0.0] * 5, "directional": [0.0] * 4, "goal_image": [0.0] * 5}] * 2


def test_main_writes_metaworlds_reward_along_every_rollout_and_its_rank_with_the_step(tmp_path, monkeypatch):
    """true_reward: what it is (MetaWorld's dense reward on arriving at each frame, o_0's from evaluate_state with a
    zero action); step_rank, the reward's own Spearman with the step on the expert's way o_0..o_T (the held frames
    left out): seed 0's (0, 2, 1, 3, 4) 0.9, seed 1's 0..5 1, mean 0.95; per stream, the score's Spearman with the
    reward on the way: every stream's score rises along it (cos(s_t, d) = (2x - 1) / (sqrt(2) |s_t|) too), so the
    same 0.95, and with the step 1; the curves: every rollout's reward as rendered, the expert's with its hold."""
    result, _ = run_main(monkeypatch, args_of(tmp_path), two_seeds(), {GOAL: G, BASELINE: B})
    reward = strict_json((tmp_path / "checks" / "texts" / "door-open.json").read_text())["true_reward"]
    assert list(reward) == ["what", "step_rank", "streams", "curves"]
    assert "MetaWorld's dense reward on arriving at each frame" in reward["what"]
    assert "o_0: evaluate_state with a zero action" in reward["what"]
    assert reward["step_rank"] == pytest.approx(0.95)
    assert list(reward["streams"]) == ["positional", "directional", "goal_image"]
    for stream in tool.STREAMS:
        r = reward["streams"][stream]
        assert (r["reward_rank"], r["step_rank"]) == pytest.approx((0.95, 1.0))
    assert reward["curves"] == {
        "0": {"expert": [0.0, 2.0, 1.0, 3.0, 4.0, 10.0, 10.0], "random": [[0.0] * 5, [1.0] * 5],
              "stopped": [5.0, 6.0], "perturbed": [7.0, 8.0]},
        "1": {"expert": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 10.0, 10.0], "random": [[0.0] * 6, [1.0] * 6],
              "stopped": [5.0, 6.0], "perturbed": [7.0, 8.0]}}


def test_main_prints_the_run_the_seeds_the_table_the_verdicts_and_the_warning_for_near_success(
        tmp_path, monkeypatch, capsys):
    """The console of two_seeds: the run's line (texts, k, lag gap, controls, device); per seed its T and the frames
    encoded (seed 0: 7 of the expert, 2 x 5 of the controls, 2 x 2 near-success, 21; seed 1: 8 + 12 + 4 = 24); the
    table's header (T from 4 to 5) and rows (EXPERT, RANDOM, REVERSED at 4 decimals); the legend; the verdicts, all
    clear at [1, 1] against [0, 0]; success against failure, ordered; the WARNING for seed 0's 3 near-success frames
    that MetaWorld counts as successes; MetaWorld's reward (its own Spearman with the step 0.95); no random-weights
    warning for liv; the files written and the time taken."""
    run_main(monkeypatch, args_of(tmp_path), two_seeds(), {GOAL: G, BASELINE: B})
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == (f"checking door-open with --vlm liv: l_g {GOAL!r}, l_b {BASELINE!r}, k 1, lag gap 1, "
                        f"2 controls a seed, device {lines[0].rsplit('device ', 1)[1]}")
    assert lines[1:4] == ["seed 0: expert's first success at step 4; 21 frames encoded",
                          "seed 1: expert's first success at step 5; 24 frames encoded", ""]
    assert lines[4] == ("door-open, mean over 2 seeds (expert's way to success: 4-5 steps; random: the mean of 2 "
                        "control rollouts a seed)")
    table = lines[5:9]
    assert table[0].split() == ["kind", "pos", "rank", "pos", "gap", "pos", "lag", "dir", "mean", "dir", "above0",
                                "img", "rank", "img", "gap", "img", "lag"]
    assert table[1].split() == ["expert"] + ["+1.0000"] * 8
    assert table[2].split() == ["random"] + ["+0.0000"] * 8
    assert table[3].split() == ["reversed", "-1.0000", "-1.0000", "+0.0000", "-1.0000", "+0.0000", "-1.0000",
                                "-1.0000", "+0.0000"]
    legend = lines[9]
    assert legend.startswith("pos: cos(s_t, g); dir: cos(s_t - s_{t-k}, d), d = g - b; img: cos(s_t, s_g), another "
                             "configuration's goal image. rank: Spearman with the step; gap: last 10% of the frames")
    assert legend.endswith("lag: share above the frame --lag-gap earlier; above0: share above zero")
    assert lines[10] == ""
    assert lines[11].startswith("verdicts (clear: the expert's interval above the controls' and zero; against: below")
    assert lines[11].endswith("a comparison, not a threshold):")
    tail = " [+1.0000, +1.0000], controls +0.0000 [+0.0000, +0.0000] (95% bootstrap intervals, 2 rollouts a seed); " \
           "expert above every control in 2 of 2 seeds"
    assert lines[12:15] == [
        "positional: CLEAR on the Spearman of cos(s_t, g) with the step: expert +1.0000" + tail,
        "directional: CLEAR on the mean cos(s_t - s_{t-k}, d): expert +1.0000" + tail,
        "goal image: CLEAR on the Spearman of cos(s_t, s_g) with the step: expert +1.0000" + tail]
    assert lines[15:21] == [
        "", "success against failure (controls' last frames < near-success < the expert holding at the goal):",
        "positional: cos(s, g) failure +0.0000, near-success +0.7071, success +1.0000: ordered (in 2 of 2 seeds)",
        "directional: cos(s, d) failure -0.3536, near-success +0.0000, success +0.7071: ordered (in 2 of 2 seeds)",
        "goal image: cos(s, s_g) failure +0.0000, near-success +0.7071, success +1.0000: ordered (in 2 of 2 seeds)",
        "WARNING: MetaWorld counts some near-success frames as successes ({'0': 3, '1': 0}): lower --near-at"]
    assert lines[21:23] == ["", "MetaWorld's reward (its own Spearman with the step on the expert's way: +0.9500):"]
    for line, stream, score in zip(lines[23:26], ("positional", "directional", "goal image"), tool.SCORES.values()):
        assert line.startswith(f"{stream}: {score} against MetaWorld's reward: Spearman +0.9500 on the expert's way")
        assert "with the step +1.0000; EPIC distance" in line
    assert "RANDOM WEIGHTS" not in out and "spread of" not in out and "the goal text places" not in out
    json_path, png_path = (tmp_path / "checks" / "texts" / f"door-open.{ext}" for ext in ("json", "png"))
    wrote = re.fullmatch(rf"wrote {re.escape(str(json_path))} and {re.escape(str(png_path))} \((\d+\.\d) s\)",
                         lines[26])
    assert wrote and float(wrote[1]) < 60  # the seconds since main began
    assert len(lines) == 27


def test_main_with_paraphrases_and_confusion_writes_and_prints_each_texts_row(tmp_path, monkeypatch, capsys):
    """--paraphrases "shut the door" "swing the door open" and --confusion, on two_seeds. The stand-in text tower:
    l_g and "swing the door open" -> g, l_b -> b, "shut the door" -> b, drawer-open's "open a drawer" -> g - b, every
    other text e3. Each row scores its text as l_g (d = its vector - b):
    - g: as the goal text, positional rank 1 (clear), directional mean 1 (clear), success minus failure 1 - 0 = 1;
    - b: cos(s_t, b) falls along the way: rank -1 against the controls' 0 (a constant score ranks nothing): against;
      d = b - b = 0: every directional cosine 0: unclear; success g 0, failure b, b, e3, e3 1/2: -1/2;
    - g - b: cos(s_t, g - b) rises: rank 1 (clear); changes along g - b against d = g - 2b: 3 / sqrt(10) (clear);
      success 1/sqrt(2), failure (-1/sqrt(2) * 2 + 0) / 4: 1/sqrt(2) + sqrt(2)/4 = 3 sqrt(2) / 4;
    - e3: cos(s_t, e3) = 0: rank 0 against the controls' 0: unclear; d = e3 - b against the changes along g - b:
      1/2 (clear); success 0, failure 1/2: -1/2.
    The wordings' spread of the positional rank (1, -1, 1): -1 to 1, std sqrt(8/9) = 0.9428. Confusion: the goal text
    and the 9 other tasks' texts (door-open's own is the goal text); the goal text places 1 by positional rank (g -
    b ties it: only rows strictly above count) and 2 by success minus failure (g - b's 1.0607 above its 1)."""
    vectors = {GOAL: G, BASELINE: B, "shut the door": B, "swing the door open": G, "open a drawer": G - B}
    args = args_of(tmp_path, paraphrases=("shut the door", "swing the door open"), confusion=True)
    result, log = run_main(monkeypatch, args, two_seeds(), vectors)
    written = strict_json((tmp_path / "checks" / "texts" / "door-open.json").read_text())
    assert list(written)[-2:] == ["paraphrases", "confusion"]

    def row(text, pos, pos_verdict, dir_, dir_verdict, separation):
        return {"text": text, "positional_expert": pos, "positional_verdict": pos_verdict, "directional_expert": dir_,
                "directional_verdict": dir_verdict, "positional_separation": separation}

    goal_row = row(GOAL, 1.0, "clear", 1.0, "clear", 1.0)
    paraphrases = written["paraphrases"]
    assert list(paraphrases) == ["rows", "spread"]
    assert list(paraphrases["rows"]) == ["goal_text", "paraphrase 1", "paraphrase 2"]
    assert close(paraphrases["rows"], {"goal_text": goal_row,
                                   "paraphrase 1": row("shut the door", -1.0, "against", 0.0, "unclear", -0.5),
                                   "paraphrase 2": row("swing the door open", 1.0, "clear", 1.0, "clear", 1.0)})
    assert close(paraphrases["spread"], {
        "positional_expert": {"min": -1.0, "max": 1.0, "std": math.sqrt(8 / 9)},
        "directional_expert": {"min": 0.0, "max": 1.0, "std": math.sqrt(2) / 3},  # (1, 0, 1)
        "positional_separation": {"min": -0.5, "max": 1.0, "std": math.sqrt(0.5)}})  # (1, -0.5, 1)

    others = [task for task in sac_fudrl.TASK_TEXTS if task != "door-open"]
    confusion = written["confusion"]
    assert list(confusion) == ["rows", "goal_text_place"]
    assert list(confusion["rows"]) == ["goal_text", *others] and len(others) == 9
    assert close(confusion["rows"]["goal_text"], goal_row)
    assert close(confusion["rows"]["drawer-open"], row("open a drawer", 1.0, "clear", 3 / math.sqrt(10), "clear",
                                                       3 * math.sqrt(2) / 4))
    for task in others[1:]:
        assert close(confusion["rows"][task], row(sac_fudrl.TASK_TEXTS[task][0], 0.0, "unclear", 0.5, "clear", -0.5))
    assert confusion["goal_text_place"] == {"positional_expert": 1, "positional_separation": 2}
    assert log.vlm.texts == [GOAL, BASELINE, GOAL, "shut the door", "swing the door open", GOAL,
                             *(sac_fudrl.TASK_TEXTS[task][0] for task in others)]

    lines = capsys.readouterr().out.splitlines()
    start = lines.index("wordings of the goal text on these frames (positional rank, directional mean, success minus "
                        "failure):")
    assert lines[start - 1] == ""
    assert lines[start + 1:start + 4] == [
        f"goal_text: {GOAL!r}: +1.0000 (clear), +1.0000 (clear), +1.0000",
        "paraphrase 1: 'shut the door': -1.0000 (against), +0.0000 (unclear), -0.5000",
        "paraphrase 2: 'swing the door open': +1.0000 (clear), +1.0000 (clear), +1.0000"]
    assert lines[start + 4:start + 6] == ["", "every task's goal text on these frames (positional rank, directional "
                                          "mean, success minus failure):"]
    assert lines[start + 6:start + 8] == [f"goal_text: {GOAL!r}: +1.0000 (clear), +1.0000 (clear), +1.0000",
                                          "drawer-open: 'open a drawer': +1.0000 (clear), +0.9487 (clear), +1.0607"]
    assert lines[start + 8] == f"{others[1]}: {sac_fudrl.TASK_TEXTS[others[1]][0]!r}: +0.0000 (unclear), " \
                               "+0.5000 (clear), -0.5000"
    assert lines[start + 16:start + 18] == [
        "spread of the positional rank: -1.0000 to +1.0000 (std +0.9428)",
        "the goal text places 1 of 10 by positional rank, 2 by success minus failure"]
    assert lines[start + 18].startswith("wrote ")


def test_a_lone_seed_takes_the_goal_image_of_the_next_configuration_and_random_weights_warn(
        tmp_path, monkeypatch, capsys):
    """--seeds 7 alone: its goal image is that of configuration 8, rendered apart (goal_embedding(task, 8, args,
    vlm)); here b, so the goal-image stream scores cos(s_t, b), which falls along the way: rank -1 against the
    controls' 0: against, while the positional stream stays clear. --vlm random:tiny: random_weights true and the
    closing WARNING that the numbers say nothing about the texts; no near-success frame counted as a success: no
    near-success warning. The output folder exists already (with an older file): it is reused and the file replaced."""
    out = tmp_path / "checks" / "texts"
    out.mkdir(parents=True)
    (out / "door-open.json").write_text("{}")
    args = args_of(tmp_path, seeds=(7,), vlm="random:tiny", vlm_checkpoint=None)
    result, log = run_main(monkeypatch, args, {7: seed_rollouts(4, [0.0, 1.0, 2.0, 3.0, 4.0], [True] * 3)},
                           {GOAL: G, BASELINE: B}, goal_image=B)
    assert log.goal_embeddings == [("door-open", 8, True, True)]
    assert log.loads == [("random:tiny", None, 7, True, "float16")]
    written = strict_json((out / "door-open.json").read_text())
    assert (written["seeds"], written["goal_image_seeds"], written["expert_steps"]) == ([7], {"7": 8}, {"7": 4})
    assert written["random_weights"] is True and written["vlm_checkpoint"] is None
    assert written["verdicts"]["positional"]["verdict"] == "clear"
    assert written["verdicts"]["goal_image"]["verdict"] == "against"
    assert written["means"]["expert"]["goal_image_rank"] == pytest.approx(-1.0)
    assert written["success_vs_failure"]["near_success_frames_flagged_success"] == {"7": 0}
    assert written["success_vs_failure"]["success_frames_flagged_success"] == {"7": 3}
    assert written["true_reward"]["step_rank"] == pytest.approx(1.0)

    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == "seed 7: expert's first success at step 4; 21 frames encoded"
    assert "(expert's way to success: 4-4 steps; random: the mean of 2 control rollouts a seed)" in lines[3]
    assert not any(line.startswith("WARNING: MetaWorld counts") for line in lines)
    assert lines[-2] == "WARNING: --vlm random:tiny has RANDOM WEIGHTS: these numbers say nothing about the texts"
    assert lines[-1].startswith(f"wrote {out / 'door-open.json'} and {out / 'door-open.png'} (")


def test_an_expert_that_takes_other_steps_than_checked_stops_the_check_after_closing_its_env(tmp_path, monkeypatch):
    """The seed's expert is rolled twice, unrendered by check and rendered by rollouts: the same seed and the same
    deterministic expert give the same episode, so 4 rendered steps against 5 checked is an error that names both
    counts and the seed. The renderer and the env are closed first; nothing is written."""
    log = new_log()
    with pytest.raises(RuntimeError, match="the expert took 4 steps with seed 0, 5 unrendered") as exc:
        run_main(monkeypatch, args_of(tmp_path, seeds=(0,)), {0: two_seeds()[0]}, {GOAL: G, BASELINE: B},
                 checked={0: 5}, log=log)
    assert str(exc.value) == "the expert took 4 steps with seed 0, 5 unrendered"
    assert [(r.env.name, r.closed) for r in log.renderers] == [("env 0", True)] and log.envs[0].closed
    assert not (tmp_path / "checks").exists()


def test_a_non_finite_baseline_embedding_stops_the_check_before_any_frame(tmp_path, monkeypatch, capsys):
    """l_b's embedding overflowing (NaN): one `error:` line that names --baseline-text, before a renderer is made or
    anything is written."""
    log = new_log()
    with pytest.raises(SystemExit, match=r"^the VLM's embedding of --baseline-text is not finite \(NaN or inf\)"):
        run_main(monkeypatch, args_of(tmp_path, seeds=(0,)), {0: two_seeds()[0]},
                 {GOAL: G, BASELINE: np.array([np.nan, 0.0, 0.0])}, log=log)
    assert log.renderers == [] and log.rollouts == [] and log.vlm.texts == [GOAL, BASELINE]
    assert capsys.readouterr().err.startswith("error: the VLM's embedding of --baseline-text is not finite")
    assert not (tmp_path / "checks").exists()


def test_a_nan_in_the_result_is_refused_not_written_as_bare_nan(tmp_path, monkeypatch):
    """The JSON is strict: json.dumps with allow_nan=False refuses a NaN rather than writing the bare `NaN` that
    strict readers reject. check refuses --near-at nan; with check stood in, the NaN reaches the result and the
    write stops with ValueError, leaving no file."""
    with pytest.raises(ValueError, match="not JSON compliant"):
        run_main(monkeypatch, args_of(tmp_path, seeds=(0,), near_at=float("nan")), {0: two_seeds()[0]},
                 {GOAL: G, BASELINE: B})
    assert not (tmp_path / "checks" / "texts" / "door-open.json").exists()
