"""tools/check_texts.py: the pre-flight of a task's texts and VLM on the scripted expert's frames. Every measure on
hand-made embeddings whose answer is worked out by hand; the bad inputs the scripts refuse, in one line; one short
run end to end on random:tiny (its numbers mean nothing: the structure and the relations that hold for any VLM)."""
import json
import math

import numpy as np
import pytest
import scipy.stats

import sac_fudrl
from conftest import load_script, run_script
from fudrl_utils import checks, weights
from test_any_task import GOAL_STEPS

tool = load_script("tools/check_texts.py")


def on_unit_circle(p, scale=None) -> np.ndarray:
    """Frames (n, 3) whose cosine with the axis (1, 0, 0) is p_t, each at its own length (cosines ignore it)."""
    p = np.asarray(p, float)
    scale = np.ones(len(p)) if scale is None else np.asarray(scale, float)
    return scale[:, None] * np.stack([p, np.sqrt(1 - p**2), np.zeros(len(p))], axis=1)


# The measures on hand-made embeddings
def test_spearman_on_hand_worked_rankings():
    # ranks [0, 2, 1, 3] against [0, 1, 2, 3]: 1 - 6 * 2 / (4 * 15) = 0.8
    assert tool.spearman([0.1, 0.3, 0.2, 0.4], np.arange(4)) == pytest.approx(0.8)
    # a tie shares its ranks: [0.5, 0.5, 2] against [0, 1, 2] is 1.5 / sqrt(1.5 * 2) = sqrt(3) / 2
    assert tool.spearman([1.0, 1.0, 2.0], np.arange(3)) == pytest.approx(math.sqrt(3) / 2)
    assert tool.spearman([0.3, 0.3, 0.3], np.arange(3)) == 0.0  # a constant score ranks nothing
    assert tool.spearman(np.arange(5.0)[::-1], np.arange(5)) == pytest.approx(-1.0)


def test_positional_measures_of_a_known_curve():
    # cos(s_t, g) = p_t by construction, whatever the frames' lengths
    p = [0.1, 0.5, 0.2, 0.6, 0.3, 0.7]
    s = on_unit_circle(p, scale=[1, 3, 0.5, 2, 7, 1.5])
    m, curve = tool.positional(s, np.array([2.0, 0, 0]), lag_gap=2)
    np.testing.assert_allclose(curve, p)
    # ranks of p [0, 3, 1, 4, 2, 5] against 0..5: sum of d^2 = 10, 1 - 6 * 10 / (6 * 35) = 5/7
    assert m["rank"] == pytest.approx(5 / 7)
    assert m["gap"] == pytest.approx(0.7 - 0.1)  # 6 frames: the ends are one frame each
    assert m["lag"] == 1.0  # every frame above the one 2 steps earlier: 0.2 > 0.1, 0.6 > 0.5, 0.3 > 0.2, 0.7 > 0.6
    m1, _ = tool.positional(s, np.array([2.0, 0, 0]), lag_gap=1)
    assert m1["lag"] == pytest.approx(3 / 5)  # up, down, up, down, up

    # 20 frames rising linearly: the ends are 2 frames, (18.5 - 0.5) / 19 apart; played backwards, all of it mirrored
    p = np.arange(20) / 19
    m, _ = tool.positional(on_unit_circle(p), np.array([1.0, 0, 0]), lag_gap=10)
    assert (m["rank"], m["lag"]) == (pytest.approx(1.0), 1.0) and m["gap"] == pytest.approx(18 / 19)
    m, _ = tool.positional(on_unit_circle(p[::-1]), np.array([1.0, 0, 0]), lag_gap=10)
    assert (m["rank"], m["lag"]) == (pytest.approx(-1.0), 0.0) and m["gap"] == pytest.approx(-18 / 19)


def test_directional_measures_follow_d_over_k_steps():
    t = np.arange(12.0)
    d = np.array([1.0, 0, 0])
    zigzag = np.stack([t, (-1.0) ** t, np.zeros_like(t)], axis=1)  # forward along d, zig-zagging across it
    m, curve = tool.directional(zigzag, d, k=1)  # changes (1, +-2, 0): cosine 1 / sqrt(5) each
    assert len(curve) == 11 and m["mean"] == pytest.approx(1 / math.sqrt(5)) and m["above0"] == 1.0
    m, curve = tool.directional(zigzag, d, k=2)  # changes (2, 0, 0): the zig-zag cancels over 2 steps
    assert len(curve) == 10 and m["mean"] == pytest.approx(1.0)
    m, _ = tool.directional(zigzag[::-1], d, k=2)  # played backwards: against d
    assert m["mean"] == pytest.approx(-1.0) and m["above0"] == 0.0
    m, _ = tool.directional(zigzag, np.array([0, 0, 1.0]), k=2)  # d across every change
    assert m["mean"] == pytest.approx(0.0) and m["above0"] == 0.0

    # along d at 45 degrees: s_t = t (d + e), e orthogonal to d and as long
    diagonal = np.stack([t, t, np.zeros_like(t)], axis=1)
    assert tool.directional(diagonal, d, k=5)[0]["mean"] == pytest.approx(1 / math.sqrt(2))

    # out and back: 0, 1, ..., 5, 4, ..., 0 along d. Over 2 steps: +2 four times, 0 at the turn (a zero change has
    # cosine 0, not above zero), -2 four times
    tri = np.minimum(t[:11], 10 - t[:11])
    m, curve = tool.directional(np.stack([tri, np.zeros(11), np.zeros(11)], axis=1), d, k=2)
    np.testing.assert_allclose(curve, [1, 1, 1, 1, 0, -1, -1, -1, -1])
    assert m["mean"] == pytest.approx(0.0) and m["above0"] == pytest.approx(4 / 9)


def handmade_seed(T: int = 19, k: int = 5):
    """An expert that moves in a straight line from b to g (so along d = g - b), ending on the goal image s_g = g;
    a random policy that jitters across everything (e3 is orthogonal to g, b and s_g)."""
    g, b, e3 = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    t = np.arange(T + 1)[:, None] / T
    expert = b + t * (g - b)
    random_frames = b + ((-1.0) ** np.arange(T + 1))[:, None] * e3
    return expert, random_frames, g, b, expert[-1]


def test_every_measure_of_the_three_kinds_on_handmade_trajectories():
    expert, random_frames, g, b, s_g = handmade_seed()
    per_kind = {kind: tool.trajectory_measures(s, g, g - b, s_g, k=5, lag_gap=10)
                for kind, s in tool.controls(expert, random_frames).items()}
    assert set(per_kind["expert"][0]) == set(tool.MEASURES)
    # the expert: cos(s_t, g) = (t/T) / sqrt((t/T)^2 + (1 - t/T)^2) rises from 0 to 1; its ends (2 of 20 frames):
    # (18 / sqrt(325) + 1) / 2 - (0 + 1 / sqrt(325)) / 2; every change is along d
    gap = (17 / math.sqrt(325) + 1) / 2
    expected = {"positional_rank": 1.0, "positional_gap": gap, "positional_lag": 1.0, "directional_mean": 1.0,
                "directional_above0": 1.0, "goal_image_rank": 1.0, "goal_image_gap": gap, "goal_image_lag": 1.0}
    assert per_kind["expert"][0] == pytest.approx(expected)
    # played backwards: the opposite sign everywhere, no pair in order
    mirrored = {m: -v if m.endswith(("rank", "gap", "mean")) else 0.0 for m, v in expected.items()}
    assert per_kind["reversed"][0] == pytest.approx(mirrored)
    # the jitter: the same cosine with g and s_g at every frame, changes (+-2 e3) across d
    assert per_kind["random"][0] == pytest.approx(dict.fromkeys(tool.MEASURES, 0.0))
    curves = per_kind["expert"][1]
    assert len(curves["positional"]) == 20 and len(curves["directional"]) == 15
    assert curves["goal_image"][-1] == pytest.approx(1.0)
    np.testing.assert_allclose(per_kind["reversed"][1]["positional"], curves["positional"][::-1])


def test_verdicts_compare_the_expert_with_both_controls():
    expert, random_frames, g, b, s_g = handmade_seed()
    good = {kind: tool.trajectory_measures(s, g, g - b, s_g, 5, 10)[0]
            for kind, s in tool.controls(expert, random_frames).items()}
    v = tool.verdicts({0: good})
    assert v["positional"]["above_both"] and v["positional"]["margin"] == pytest.approx(1.0)  # 1 vs 0 and -1
    assert v["directional"]["margin"] == pytest.approx(1.0) and v["directional"]["seeds_above_both"] == 1

    # two seeds by hand (binary fractions: exact sums): the expert's directional mean 0.25 and -0.125 (mean 0.0625),
    # random 0 and 0.125 (mean 0.0625), reversed -0.25 and 0.125: tied with random on the mean, so not above; above
    # both in seed 0 only
    def seed(expert_value, random_value):
        values = {"expert": expert_value, "random": random_value, "reversed": -expert_value}
        return {kind: {**dict.fromkeys(tool.MEASURES, 0.0), "directional_mean": x} for kind, x in values.items()}

    v = tool.verdicts({0: seed(0.25, 0.0), 1: seed(-0.125, 0.125)})["directional"]
    assert (v["expert"], v["random"], v["reversed"]) == (0.0625, 0.0625, -0.0625)
    assert v["margin"] == 0.0 and not v["above_both"]
    assert (v["seeds_above_both"], v["seeds"]) == (1, 2)
    assert "NOT above both controls" in tool.verdict_line("directional", v)
    means = tool.mean_over_seeds({0: seed(0.25, 0.0), 1: seed(-0.125, 0.125)})
    rows = tool.table(means).splitlines()
    assert [r.split()[0] for r in rows] == ["kind", "expert", "random", "reversed"]
    assert rows[1].split()[4] == "+0.0625" and rows[3].split()[4] == "-0.0625"  # the dir mean column


# Bad input: one line, before the VLM loads or a frame is rendered, nothing written
def test_bad_input_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    broken = tmp_path / "model.pt"
    broken.write_bytes(b"not a checkpoint")
    cases = [
        ({"task": "door-opne"}, "unknown task 'door-opne'"),
        ({"vlm": "foo"}, "unknown --vlm 'foo'"),
        ({"vlm": "liv", "vlm_checkpoint": str(tmp_path / "missing.pt")}, "--vlm-checkpoint: no such file"),
        ({"goal_text": "open the door " * 30}, "--goal-text: .* tokens long, over the VLM's context of 77"),
        ({"baseline_text": " "}, "--baseline-text must not be empty"),
        ({"task": "door-close", "goal_text": "close a door"}, "task 'door-close' has no default baseline text"),
        ({"k": 0}, r"--k must lie in \[1, 499\], got 0"),
        ({"lag_gap": 500}, r"--lag-gap must lie in \[1, 499\]"),
        ({"seeds": ()}, "--seeds needs at least one seed"),
        ({"seeds": (0, -1)}, r"--seeds must lie in \[0, 4294967295\], got -1"),
        ({"seeds": (1, 0, 1)}, "--seeds repeats a seed: 1 0 1"),
        ({"output_dir": str(a_file)}, "--output-dir .* is a file"),
        # box-close's expert does not succeed with seed 2 (tests/test_any_task.py): the scripts' own line
        ({"task": "box-close", "seeds": (0, 2), "goal_text": "close a box", "baseline_text": "open box"},
         "the scripted expert of box-close does not succeed within 500 steps"),
        ({"task": "reach", "baseline_text": "arm far from goal", "k": 60},
         rf"reach succeeds at step {GOAL_STEPS['reach']} with seed 0: --k \(60\) and --lag-gap \(10\) must be below"),
        ({"vlm": "liv", "vlm_checkpoint": str(broken)}, "--vlm-checkpoint: cannot read .* as a torch checkpoint"),
    ]
    made = []
    monkeypatch.setattr(tool.fudrl, "FrameRenderer", lambda *a, **k: made.append(a))  # none may be made
    for changes, message in cases:
        args = tool.Args(**{"vlm": "random:tiny", "seeds": (0,), "output_dir": str(out), "cuda": False, **changes})
        with pytest.raises(SystemExit, match=message) as exc:
            tool.main(args)
        assert exc.value.code == 2 and isinstance(exc.value, checks.UsageError)
        assert capsys.readouterr().err.splitlines() == [f"error: {exc.value}"], changes
    assert not out.exists() and not made


@pytest.mark.slow
def test_bad_input_in_a_process_of_its_own(tmp_path):
    proc = run_script("tools/check_texts.py", "--task", "push", "--baseline-text", "", "--vlm", "random:tiny",
                      "--output-dir", tmp_path / "out", check=False, timeout=120)
    assert proc.returncode == 2 and proc.stderr.splitlines() == ["error: --baseline-text must not be empty"]
    assert not (tmp_path / "out").exists()


# End to end: reach, two seeds, random:tiny, fast rendering
@pytest.mark.slow
def test_end_to_end_on_random_tiny(tmp_path):
    out = tmp_path / "checks"
    proc = run_script("tools/check_texts.py", "--task", "reach-v3", "--seeds", "0", "1", "--baseline-text",
                      "arm far from the goal", "--vlm", "random:tiny", "--render-quality", "fast", "--k", "3",
                      "--no-cuda", "--output-dir", out, timeout=300)
    result = json.loads((out / "reach.json").read_text())
    # the texts: reach's default l_g (FuRL's), the l_b given
    assert (result["task"], result["goal_text"], result["baseline_text"]) == (
        "reach", "reach a goal position", "arm far from the goal")
    assert result["image"] == sac_fudrl.image_pipeline(sac_fudrl.Args(render_quality="fast"))
    assert result["vlm_fingerprint"] == weights.fingerprint(weights.load_clip("random:tiny", None, 0)[0])
    assert result["random_weights"] and (result["k"], result["lag_gap"]) == (3, 10)
    # the expert's way to its first success: seed 0's from an independent rollout, seed 1's as the scripts count it
    env = sac_fudrl.make_env("reach", 1)
    sac_fudrl.run_expert(env, "reach")
    steps = {"0": GOAL_STEPS["reach"], "1": env.unwrapped.curr_path_length}
    assert result["expert_steps"] == steps

    for seed, T in steps.items():
        curves = result["curves"][seed]
        for kind in tool.KINDS:
            assert len(curves[kind]["positional"]) == len(curves[kind]["goal_image"]) == T + 1
            assert len(curves[kind]["directional"]) == T + 1 - 3
        # the expert ends on the goal image (the frame where run_expert leaves the env), played backwards starts there:
        # the same embedding, cosine 1 to float64 rounding (random:tiny's other frames are within 1e-7 of it)
        assert curves["expert"]["goal_image"][-1] == pytest.approx(1.0, abs=1e-12)
        assert curves["reversed"]["goal_image"][0] == pytest.approx(1.0, abs=1e-12)
        assert max(curves["expert"]["goal_image"][:-1]) < 1.0 - 1e-12
        assert curves["random"]["positional"] != curves["expert"]["positional"]
        np.testing.assert_allclose(curves["reversed"]["positional"], curves["expert"]["positional"][::-1])
        # every measure of the file, recomputed from its curves
        for kind in tool.KINDS:
            c, m = curves[kind], result["per_seed"][seed][kind]
            for stream in ("positional", "goal_image"):
                y = np.array(c[stream])
                assert m[f"{stream}_rank"] == pytest.approx(scipy.stats.spearmanr(y, np.arange(T + 1))[0])
                n = max(1, (T + 1) // 10)
                assert m[f"{stream}_gap"] == pytest.approx(y[-n:].mean() - y[:n].mean(), abs=1e-12)
                assert m[f"{stream}_lag"] == np.mean(y[10:] > y[:-10])
            y = np.array(c["directional"])
            assert m["directional_mean"] == pytest.approx(y.mean()) and m["directional_above0"] == np.mean(y > 0)
    for kind in tool.KINDS:
        for m in tool.MEASURES:
            mean = np.mean([result["per_seed"][s][kind][m] for s in steps])
            assert result["means"][kind][m] == pytest.approx(mean)
    assert result["per_seed"]["0"]["reversed"]["directional_mean"] == pytest.approx(
        -result["per_seed"]["0"]["expert"]["directional_mean"])

    # the console: the table (a row per kind, a column per measure), a verdict per stream, the warning
    lines = proc.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("kind "))
    assert lines[header].split("  ")[0] == "kind" and all(h in lines[header] for h in tool.MEASURES.values())
    assert [line.split()[0] for line in lines[header + 1:header + 4]] == list(tool.KINDS)
    assert all(len(line.split()) == 1 + len(tool.MEASURES) for line in lines[header + 1:header + 4])
    for stream in ("positional", "directional", "goal image"):
        assert sum(line.startswith(f"{stream}: expert ") for line in lines) == 1
    assert "WARNING: --vlm random:tiny has RANDOM WEIGHTS: these numbers say nothing about the texts" in lines
    png = (out / "reach.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
