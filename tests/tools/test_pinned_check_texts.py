"""tools/check_texts.py: behaviours that tests/tools/test_check_texts.py leaves unpinned, each worked out by hand: the
statistics at their edges (float16 embeddings, rounding past 1, ties, missing values), the console's numbers and
lines, the text rows of --paraphrases and --confusion, the goal image of another configuration, the JSON curves and
the figure (what it draws, not its colours or sizes)."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import load_script

tool = load_script("tools/check_texts.py")

G, B, E3 = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])  # g, b and a third axis


# The statistics
def test_cosine_and_pearson_compute_in_float64_even_on_float16_embeddings():
    """A VLM run with --vlm-dtype float16 hands over float16 embeddings. cos((300, 400), (3, 4)) is 1: both point the
    same way; in float16 the squared norm 300^2 + 400^2 = 90000 would overflow (its largest value is 65504) and
    turn the cosine into 0. The same for Pearson's: (0, 300, 600) against (0, 1, 2) is exactly linear, 1, while the
    centred squares 300^2 overflow float16 (the lines a, b = np.asarray(..., np.float64) and x, y = ...)."""
    big = np.array([[300.0, 400.0]], np.float16)
    small = np.array([3.0, 4.0], np.float16)
    assert tool.cosine(big, np.array([3.0, 4.0])) == pytest.approx([1.0])
    assert tool.cosine(np.array([[3.0, 4.0]]), big[0]) == pytest.approx([1.0])
    assert tool.cosine(big, small) == pytest.approx([1.0])
    ramp16 = np.array([0.0, 300.0, 600.0], np.float16)
    assert tool.pearson(ramp16, np.arange(3.0)) == pytest.approx(1.0)
    assert tool.pearson(np.arange(3.0), ramp16) == pytest.approx(1.0)


def test_cosine_is_row_wise_against_one_vector_or_row_by_row():
    """cosine(a, b): a (N, D) against b (D,) gives one cosine per row of a; against b (N, D), row i against row i.
    Rows (1, 0), (0, 2), (3, 3) against (1, 0): 1, 0, 1/sqrt(2); row by row against (1, 0), (0, 1), (-1, -1): 1, 1,
    -1. A (D, D)-shaped a tells the row norms (axis -1) from the column norms: rows (3, 4) and (0, 1) against
    (3, 4): 25 / (5 * 5) = 1 and 4 / (1 * 5) = 0.8; and b (D,) is one vector, whose norm is a single number."""
    a = np.array([[1.0, 0], [0, 2.0], [3.0, 3.0]])
    np.testing.assert_allclose(tool.cosine(a, np.array([1.0, 0])), [1, 0, 1 / math.sqrt(2)], atol=1e-15)
    np.testing.assert_allclose(tool.cosine(a, np.array([[1.0, 0], [0, 1.0], [-1.0, -1.0]])), [1, 1, -1])
    square = np.array([[3.0, 4.0], [0.0, 1.0]])
    np.testing.assert_allclose(tool.cosine(square, np.array([3.0, 4.0])), [1.0, 0.8])
    np.testing.assert_allclose(tool.cosine(square, square), [1.0, 1.0])  # each row against itself
    # a single frame (D,) against (D,): its one cosine, (3, 4) against (6, 8) and against (-4, 3)
    assert tool.cosine(np.array([3.0, 4.0]), np.array([6.0, 8.0])) == pytest.approx(1.0)
    assert tool.cosine(np.array([3.0, 4.0]), np.array([-4.0, 3.0])) == pytest.approx(0.0, abs=1e-15)


def test_a_perfect_linear_relation_correlates_exactly_one_even_where_rounding_overshoots():
    """x = (0.1, 0.2, 0.3) against 7x: exactly linear, so Pearson's is 1 (and -1 against -7x); in floating point the
    ratio comes out 1.0000000000000002, which the clip to [-1, 1] brings back. Without it the EPIC distance
    sqrt((1 - rho) / 2) of the opposite rewards would be the square root of a negative number: NaN."""
    x = np.array([0.1, 0.2, 0.3])
    assert tool.pearson(x, 7 * x) == 1.0
    assert tool.pearson(x, -7 * x) == -1.0
    assert tool.epic_distance(x, 7 * x) == 0.0
    assert tool.epic_distance(x, -7 * x) == 1.0


def test_pearson_of_series_with_a_small_spread_is_a_number():
    """Only a constant series has no correlation: (0, 0.5, 1) against itself has sum of squares 0.5 each (a
    denominator of 0.5, below 1) and is 1; (0, 0.1) against (0, -0.1) is -1."""
    assert tool.pearson([0.0, 0.5, 1.0], [0.0, 0.5, 1.0]) == pytest.approx(1.0)
    assert tool.pearson([0.0, 0.1], [0.0, -0.1]) == pytest.approx(-1.0)


def test_a_missing_value_is_refused_as_non_finite_with_the_message():
    """A score list with a None in it (a missing value) reads as NaN: the correlations refuse it with their own
    ValueError, never a TypeError from deep inside numpy, and the messages say what is wrong."""
    for x, y in (([0.1, None, 0.3], [0.0, 1.0, 2.0]), ([0.0, 1.0, 2.0], [0.1, None, 0.3])):
        with pytest.raises(ValueError, match=r"^a correlation of non-finite values$"):
            tool.pearson(x, y)
        with pytest.raises(ValueError, match=r"^a rank correlation of non-finite values$"):
            tool.spearman(x, y)


# The noise floor and the verdicts
def test_the_count_of_seeds_above_every_control_is_strict():
    """seeds_above_every_control counts the seeds whose expert is above every control rollout: an expert equal to
    its seed's best control (0.5 against 0.5 and 0.1) is not above it; seed 1's 0.9 against 0.2, 0.3 is."""
    v = tool.stream_verdict([0.5, 0.9], [[0.5, 0.1], [0.2, 0.3]])
    assert v["seeds_above_every_control"] == 1


def test_the_bootstrap_uses_its_fixed_generator():
    """The verdict's intervals come from the generator seeded BOOTSTRAP_SEED = 0 (written to the JSON as
    bootstrap_seed): the expert's interval is expert_interval's with default_rng(0), the controls' the next draws of
    that same generator. Six distinct seeds' values make a percentile that depends on the draws themselves."""
    expert = [0.1, 0.35, 0.2, 0.8, 0.55, 0.05]
    controls = [[0.0, 0.3], [0.2, -0.1], [0.4, 0.1], [-0.3, 0.0], [0.25, 0.05], [0.1, 0.6]]
    rng = np.random.default_rng(0)
    e_int, c_int = tool.expert_interval(expert, rng), tool.control_interval(controls, rng)
    v = tool.stream_verdict(expert, controls)
    assert v["expert_interval"] == e_int and v["controls_interval"] == c_int
    assert tool.stream_verdict(expert, controls) == v  # the same inputs, the same verdict


def test_the_bootstrap_averages_in_float64_even_for_float16_values():
    """Six seeds, three at 0.1 and three at 0.3 (here float16, as a float16 VLM's numbers would be): a draw of six
    seeds all at 0.1 has odds 1/64 (1.6%, below the interval's 2.5%), five at 0.1 and one at 0.3 odds 6/64 (9.4%): the
    interval's lower end is that draw's mean (5 * 0.1 + 0.3) / 6, its upper end (0.1 + 5 * 0.3) / 6 by symmetry, both
    of the float16 values v1, v3 averaged in float64 (a float16 mean would round them off by about 1e-5). The
    controls the same with one rollout at 0.1 and one at 0.3 a seed: every draw picks either, as often."""
    v1, v3 = float(np.float16(0.1)), float(np.float16(0.3))
    expected = [(5 * v1 + v3) / 6, (v1 + 5 * v3) / 6]
    seeds = np.array([0.1, 0.3] * 3, np.float16)
    assert tool.expert_interval(seeds, np.random.default_rng(0)) == pytest.approx(expected, rel=1e-12)
    rollouts = np.array([[0.1, 0.3]] * 6, np.float16)
    assert tool.control_interval(rollouts, np.random.default_rng(0)) == pytest.approx(expected, rel=1e-12)


def test_an_expert_interval_ending_on_the_controls_start_is_not_against():
    """against needs the expert's interval to end below the controls' (or zero); ending exactly where the controls'
    starts, (0.1, 0.4) against (0.4, 0.6), is touching, not below: unclear."""
    assert tool.verdict_word([0.1, 0.4], [0.4, 0.6]) == "unclear"


def test_success_against_failure_needs_strict_order():
    """failure < near-success < success is strict: equal means are not in order, in a seed or over the seeds. Seed
    0: 0.25, 0.25, 0.5 (failure equals near-success); seed 1: 0.25, 0.5, 0.5 (near-success equals success); the
    means 0.25, 0.375, 0.5 are in order, but no seed is. Over the seeds, means 0.25, 0.25, 0.5 and 0.25, 0.5, 0.5
    are not in order."""
    def means(f, n, s):
        return {"failure": dict.fromkeys(tool.STREAMS, f), "near_success": dict.fromkeys(tool.STREAMS, n),
                "success": dict.fromkeys(tool.STREAMS, s)}

    o = tool.ordering({0: means(0.25, 0.25, 0.5), 1: means(0.25, 0.5, 0.5)})["positional"]
    assert o["ordered"] and o["seeds_ordered"] == 0
    assert not tool.ordering({0: means(0.25, 0.25, 0.5)})["directional"]["ordered"]
    assert not tool.ordering({0: means(0.25, 0.5, 0.5)})["goal_image"]["ordered"]


# The measures of every stream on hand-made rollouts
def seed_rollouts(way: np.ndarray, hold: int = 2):
    """A seed as the tool renders it, T = len(way) - 1: the expert's way, then `hold` frames holding at g; control A
    sits at b and jumps to g for its last two frames, control B sits at b and ends on e3; both near-success rollouts
    sit halfway between b and g. MetaWorld's reward: the positional score."""
    T = len(way) - 1

    def rollout(s):
        s = np.asarray(s, float)
        return tool.Rollout(s, tool.cosine(s, G), np.zeros(len(s), bool))

    control_a = [B] * (T - 1) + [G, G]
    control_b = [B] * T + [E3]
    half = [0.5 * (B + G)] * hold
    return tool.SeedRollouts(rollout(np.concatenate([way, [G] * hold])), T, [rollout(control_a), rollout(control_b)],
                             {"stopped": rollout(half), "perturbed": rollout(half)})


def on_circle(p) -> np.ndarray:
    """Frames (p, sqrt(1 - p^2), 0): cos with g is p; p = 0 is b itself, p = 1 is g."""
    p = np.asarray(p, float)
    return np.stack([p, np.sqrt(1 - p**2), np.zeros(len(p))], axis=1)


def straight_way(T: int = 4) -> np.ndarray:
    """From b to g in a straight line, along d = g - b."""
    return B + (np.arange(T + 1)[:, None] / T) * (G - B)


def test_evidence_reports_the_reversed_way_the_categories_and_the_curves():
    """One seed whose expert's positional score is p = (0, 0.6, 0.4, 0.8, 1) (T = 4, k = lag gap = 1, hold 2):
    - its rank: ranks (0, 2, 1, 3, 4) against the step, sum of d^2 = 2: 1 - 6 * 2 / (5 * 24) = 0.9; played backwards
      (1, 0.8, 0.4, 0.6, 0): ranks (4, 3, 1, 2, 0), sum of d^2 = 38: 1 - 6 * 38 / 120 = -0.9. Its lag: up 3 of 4
      steps (0.75); backwards only 0.4 -> 0.6, 0.25;
    - the failure frames are the controls' last 2: A's g, g (positional 1, 1) and B's b, e3 (0, 0): 0.5; the
      frames from the 2nd on would give (0 + 1 + 1 + 0 + 0 + 0) / 6 = 1/3. Directional cos(s, d) (d = g - b, at 45
      degrees from both): g +1/sqrt(2), b -1/sqrt(2), e3 0: (2 - 1) / sqrt(2) / 4 = sqrt(2) / 8;
    - near-success: halfway, 1/sqrt(2) and 0; success: g, 1 and 1/sqrt(2);
    - success minus failure: positional 1 - 0.5, directional 1/sqrt(2) - sqrt(2)/8 = 3 sqrt(2) / 8;
    - the curves kept for the JSON and the figure: control A's positional curve is (0, 0, 0, 1, 1)."""
    seed = seed_rollouts(on_circle([0, 0.6, 0.4, 0.8, 1]))
    found = tool.evidence({0: seed}, G, G - B, {0: E3}, tool.Args(k=1, lag_gap=1, hold=2))
    expert, reversed_ = found["per_seed"][0]["expert"], found["per_seed"][0]["reversed"]
    assert expert["positional_rank"] == pytest.approx(0.9) and expert["positional_lag"] == 0.75
    assert reversed_["positional_rank"] == pytest.approx(-0.9) and reversed_["positional_lag"] == 0.25
    assert found["means"]["expert"]["positional_rank"] == pytest.approx(0.9)
    assert found["means"]["reversed"]["positional_lag"] == 0.25
    categories = found["categories_per_seed"][0]
    assert categories["failure"]["positional"] == pytest.approx(0.5)
    assert categories["failure"]["directional"] == pytest.approx(math.sqrt(2) / 8)
    assert categories["near_success"]["positional"] == pytest.approx(1 / math.sqrt(2))
    assert categories["near_success"]["directional"] == pytest.approx(0.0, abs=1e-12)
    assert categories["success"]["positional"] == pytest.approx(1.0)
    assert found["separation"]["positional"] == pytest.approx(0.5)
    assert found["separation"]["directional"] == pytest.approx(3 * math.sqrt(2) / 8)
    np.testing.assert_allclose(found["curves"][0]["random"][0]["positional"], [0, 0, 0, 1, 1], atol=1e-15)
    np.testing.assert_allclose(found["curves"][0]["random"][1]["goal_image"], [0, 0, 0, 0, 1], atol=1e-15)


class TextVLM:
    """A VLM whose text tower maps each text to a fixed vector, one text per call as the tool calls it."""

    def __init__(self, vectors: dict):
        self.vectors = vectors
        self.calls = []

    def encode_texts(self, texts):
        self.calls.append(list(texts))
        return torch.tensor(np.array([self.vectors[t] for t in texts]))


def test_text_rows_score_each_wording_as_the_goal_text():
    """Each text scored as l_g on the same frames, d = its g - b. The straight expert from b to g (T = 4), the
    controls of seed_rollouts:
    - "close the door" -> g: positional rank 1 (rising), above the controls' 0 and sqrt(3)/2 (A's (0, 0, 0, 1, 1):
      average ranks (1, 1, 1, 3.5, 3.5), centred (-1, -1, -1, 1.5, 1.5) against (-2, -1, 0, 1, 2): 7.5 / sqrt(7.5 *
      10)): clear. Directional mean 1 (every change along d), the controls' 1/4 (A: one change g - b of 4) and 1/8
      (B: one change e3 - b, at cos 1/2, of 4): clear. Success minus failure 1 - 0.5;
    - "open the door" -> b: d = b - b = 0. Positional: cos(s_t, b) falls, rank -1: against; directional 0 throughout
      (a zero d has cosine 0), and so are the controls: unclear. Failure: A's g, g (0, 0), B's b, e3 (1, 0): 1/4;
      success g: 0; success minus failure -1/4."""
    seed = seed_rollouts(straight_way())
    vlm = TextVLM({"close the door": G, "open the door": B})
    rows = tool.text_rows({"goal_text": "close the door", "paraphrase 1": "open the door"}, {0: seed}, vlm, B,
                          {0: E3}, tool.Args(k=1, lag_gap=1, hold=2))
    assert vlm.calls == [["close the door"], ["open the door"]]
    assert list(rows) == ["goal_text", "paraphrase 1"]
    assert rows["goal_text"] == pytest.approx({
        "text": "close the door", "positional_expert": 1.0, "positional_verdict": "clear",
        "directional_expert": 1.0, "directional_verdict": "clear", "positional_separation": 0.5})
    assert rows["paraphrase 1"] == pytest.approx({
        "text": "open the door", "positional_expert": -1.0, "positional_verdict": "against",
        "directional_expert": 0.0, "directional_verdict": "unclear", "positional_separation": -0.25})


def test_a_text_with_a_non_finite_embedding_is_named_in_the_error(capsys):
    """A wording whose embedding overflows stops the check in one line that names it."""
    seed = seed_rollouts(straight_way())
    vlm = TextVLM({"close the door": np.array([np.nan, 0.0, 0.0])})
    with pytest.raises(SystemExit, match="the VLM's embedding of the text 'close the door' is not finite"):
        tool.text_rows({"goal_text": "close the door"}, {0: seed}, vlm, B, {0: E3}, tool.Args(k=1, lag_gap=1, hold=2))


def test_spread_of_the_wordings_is_min_max_and_population_std():
    """Two wordings at positional 1 and -1 (min -1, max 1, std 1), directional 1 and 0 (std 1/2), success minus
    failure 0.5 and -0.25 (mean 0.125, std 0.375): numpy's population standard deviation."""
    rows = {"goal_text": {"positional_expert": 1.0, "directional_expert": 1.0, "positional_separation": 0.5},
            "paraphrase 1": {"positional_expert": -1.0, "directional_expert": 0.0, "positional_separation": -0.25}}
    assert tool.spread(rows) == {  # every value exact in binary
        "positional_expert": {"min": -1.0, "max": 1.0, "std": 1.0},
        "directional_expert": {"min": 0.0, "max": 1.0, "std": 0.5},
        "positional_separation": {"min": -0.25, "max": 0.5, "std": 0.375}}


def test_the_goal_texts_place_counts_only_the_rows_strictly_above():
    """place: 1 + the number of rows strictly above. Scores a 0.5, b 0.5, c 0.7: a and b both place 2 (a tie shares
    the place, and a row is not above itself), c places 1; the lowest of three distinct scores places 3."""
    rows = {"a": {"x": 0.5}, "b": {"x": 0.5}, "c": {"x": 0.7}}
    assert [tool.place(rows, name, "x") for name in rows] == [2, 2, 1]
    assert tool.place({"a": {"x": 0.1}, "b": {"x": 0.2}, "c": {"x": 0.3}}, "a", "x") == 3


# The goal image of another configuration
def test_goal_embedding_is_the_other_configurations_goal_frame_and_closes_its_env(monkeypatch):
    """goal_embedding(task, seed): the env of that configuration, rendered at --render-quality, rolled by the
    scripted expert to its first success, one frame (the goal frame) encoded: its embedding, one vector. The
    renderer and the env are closed after, also when the expert fails."""
    log = []

    class Env:
        def close(self):
            log.append("env closed")

    class Renderer:
        def __init__(self, env, quality):
            log.append(("renderer", type(env).__name__, quality))

        def close(self):
            log.append("renderer closed")

    frame = np.full((2, 2, 3), 3, np.uint8)
    monkeypatch.setattr(tool.fudrl, "make_env", lambda task, seed: log.append(("make_env", task, seed)) or Env())
    monkeypatch.setattr(tool.fudrl, "FrameRenderer", Renderer)
    monkeypatch.setattr(tool.fudrl, "run_expert", lambda env, task: log.append(("expert", type(env).__name__, task)))
    monkeypatch.setattr(tool.fudrl, "goal_frame",
                        lambda render: log.append(("goal frame", type(render).__name__)) or frame)
    vlm = SimpleNamespace(encode_images=lambda x: torch.tensor([[float(x.sum()), float(len(x)), 2.0]]))
    s_g = tool.goal_embedding("door-open", 5, tool.Args(render_quality="fast"), vlm)
    assert s_g.tolist() == [36.0, 1.0, 2.0]  # 12 values of 3; one frame a call
    assert log == [("make_env", "door-open", 5), ("renderer", "Env", "fast"), ("expert", "Env", "door-open"),
                   ("goal frame", "Renderer"), "renderer closed", "env closed"]

    log.clear()
    nan_vlm = SimpleNamespace(encode_images=lambda x: torch.tensor([[np.nan, 0.0, 0.0]]))
    with pytest.raises(SystemExit, match="embedding of frame 0 of the goal image of seed 5 is not finite"):
        tool.goal_embedding("door-open", 5, tool.Args(), nan_vlm)
    assert log[-2:] == ["renderer closed", "env closed"]

    def fails(env, task):
        raise RuntimeError("no success")

    log.clear()
    monkeypatch.setattr(tool.fudrl, "run_expert", fails)
    with pytest.raises(RuntimeError, match="no success"):
        tool.goal_embedding("door-open", 5, tool.Args(), vlm)
    assert log[-2:] == ["renderer closed", "env closed"]


# The console and the JSON
def test_number_four_decimals_down_to_a_thousandth_then_scientific():
    """number: None is `none`; zero and |x| >= 1e-3 with four decimals and a sign (1e-3 itself is +0.0010); below,
    scientific with one decimal."""
    assert tool.number(None) == "none"
    assert tool.number(0.0) == "+0.0000"
    assert tool.number(1e-3) == "+0.0010" and tool.number(-1e-3) == "-0.0010"
    assert tool.number(2.5e-5) == "+2.5e-05" and tool.number(-4e-7) == "-4.0e-07"
    assert tool.number(0.12345) == "+0.1235" and tool.number(1.0) == "+1.0000"


def test_interval_prints_both_bounds_in_order():
    assert tool.interval([-0.25, 0.5]) == "[-0.2500, +0.5000]"


def test_table_columns_are_right_aligned_under_their_headers():
    """Kinds left-aligned in 10 characters, then one column per measure 12 wide (the longest header, `dir above0`,
    plus 2), each header and value right-aligned: 10 + 8 * 12 = 106 characters a row."""
    means = {kind: dict.fromkeys(tool.MEASURES, 0.0) for kind in tool.KINDS}
    means["expert"]["positional_rank"] = 0.5
    means["random"]["goal_image_lag"] = -0.25
    rows = tool.table(means).splitlines()
    assert rows[0] == ("kind      " + "    pos rank" + "     pos gap" + "     pos lag" + "    dir mean" + "  dir above0"
                       + "    img rank" + "     img gap" + "     img lag")
    assert rows[1] == "expert    " + "     +0.5000" + "     +0.0000" * 7
    assert rows[2] == "random    " + "     +0.0000" * 7 + "     -0.2500"
    assert rows[3] == "reversed  " + "     +0.0000" * 8


def verdict(**changes) -> dict:
    return {"verdict": "clear", "what": "Spearman of cos(s_t, s_g) with the step", "expert": 0.5,
            "expert_interval": [0.4, 0.6], "controls": -0.125, "controls_interval": [-0.25, 0.0],
            "controls_per_seed": 6, "seeds_above_every_control": 3, "seeds": 4, **changes}


def test_verdict_line_names_the_stream_and_its_numbers():
    line = tool.verdict_line("goal_image", verdict())
    assert line.startswith("goal image: CLEAR on the Spearman of cos(s_t, s_g) with the step: ")
    assert "expert +0.5000 [+0.4000, +0.6000], controls -0.1250 [-0.2500, +0.0000]" in line
    assert "6 rollouts a seed" in line and line.endswith("in 3 of 4 seeds")


def test_ordering_line_names_the_stream_its_three_means_and_whether_they_order():
    o = {"failure": 0.1, "near_success": 0.2, "success": 0.3, "ordered": True, "seeds_ordered": 2, "seeds": 3}
    line = tool.ordering_line("goal_image", o)
    assert line == ("goal image: cos(s, s_g) failure +0.1000, near-success +0.2000, success +0.3000: ordered "
                    "(in 2 of 3 seeds)")
    assert ": NOT ordered (in 2 of 3 seeds)" in tool.ordering_line("goal_image", {**o, "ordered": False})


def test_reward_line_names_the_stream_its_three_ranks_and_the_epic_distance():
    r = {"reward_rank": 0.5, "reward_rank_all_frames": -0.25, "step_rank": 0.75, "epic": 0.123456}
    assert tool.reward_line("goal_image", r) == (
        "goal image: cos(s, s_g) against MetaWorld's reward: Spearman +0.5000 on the expert's way, -0.2500 on every "
        "frame; with the step +0.7500; EPIC distance 0.1235")
    assert tool.reward_line("positional", {**r, "epic": None}).endswith("EPIC distance none (a constant score)")


def test_the_json_curves_are_lists_at_full_precision_keyed_by_the_seed_as_text():
    """as_lists: {str(seed): {"expert": {stream: list}, "random": [{stream: list}, ...]}}, every float kept (random
    weights' cosines move in the 7th decimal)."""
    fine = 0.1 + 1e-9
    curves = {3: {"expert": {"positional": np.array([fine, 0.5])},
                  "random": [{"positional": np.array([0.25])}, {"positional": np.array([-fine])}]}}
    assert tool.as_lists(curves) == {"3": {"expert": {"positional": [fine, 0.5]},
                                           "random": [{"positional": [0.25]}, {"positional": [-fine]}]}}


def test_the_figure_uses_benchmark_reports_module():
    """The figure is saved by benchmark/report.py's own save (the project's style of figures)."""
    report = tool.report_module()
    assert report.__file__.replace("\\", "/").endswith("benchmark/report.py") and callable(report.save)


# The figure
def figure_result(seeds: int = 11, random_weights: bool = True) -> dict:
    """A result as main() writes it (curves as JSON lists, keyed by the seed as text), k = 2, T = 4: each seed's
    expert positional curve 0.2 + seed/100 + (0, 0.1, 0.3, 0.2, 0.5), two controls, MetaWorld's reward over the way
    and 2 hold frames (7 values)."""
    curves, rewards = {}, {}
    for s in range(seeds):
        up = 0.2 + s / 100 + np.array([0, 0.1, 0.3, 0.2, 0.5])
        trajectory = {"positional": up.tolist(), "directional": [0.1, -0.2, 0.3 + s / 100],
                      "goal_image": (1 - up).tolist()}
        controls = [{"positional": [0.5, 0.4, 0.45, 0.5, 0.3], "directional": [0.0, 0.1, -0.1],
                     "goal_image": [0.1, 0.2, 0.3, 0.2, 0.1]},
                    {"positional": [0.3, 0.3, 0.35, 0.3, 0.3], "directional": [0.05, 0.0, 0.0],
                     "goal_image": [0.6, 0.5, 0.4, 0.5, 0.6]}]
        curves[str(s)] = {"expert": trajectory, "random": controls}
        rewards[str(s)] = {"expert": [0.0, 1.0, 2.5, 3.0, 8.0 + s, 9.0, 9.0]}
    verdicts = {"positional": {"verdict": "clear", "expert": 0.5, "expert_interval": [0.4, 0.6],
                               "controls_interval": [-0.25, 0.0]},
                "directional": {"verdict": "unclear", "expert": 0.0625, "expert_interval": [-0.125, 0.25],
                                "controls_interval": [-0.5, 0.125]},
                "goal_image": {"verdict": "against", "expert": -0.5, "expert_interval": [-0.75, -0.25],
                               "controls_interval": [0.0, 0.5]}}
    return {"task": "door-open", "vlm": "random:tiny", "goal_text": "open a door", "baseline_text": "closed door",
            "random_weights": random_weights, "seeds": list(range(seeds)), "k": 2, "curves": curves,
            "true_reward": {"curves": rewards}, "verdicts": verdicts,
            "success_vs_failure": {"positional": {"ordered": True}, "directional": {"ordered": False},
                                   "goal_image": {"ordered": True}}}


def draw(result, tmp_path, monkeypatch):
    """figure(result): the matplotlib figure it saved and the path it returned."""
    report, saved = tool.report_module(), []

    def save(fig, path):
        saved.append(fig)
        return report.save(fig, path)

    monkeypatch.setattr(tool, "report_module", lambda: SimpleNamespace(save=save))
    path = tool.figure(result, tmp_path / "door-open.png")
    assert len(saved) == 1
    return saved[0], path


def test_the_figure_draws_every_seeds_curves_as_changes_from_the_reset_frame(tmp_path, monkeypatch):
    """Three panels (positional, directional, goal image), each with MetaWorld's reward on a right axis, one shared
    step axis. Per seed, in its panel: the controls' curves, then the expert's, positional and goal image as
    changes from o_0 (curve - curve[0]) at steps 0..4, directional as they are (already a change) from step k = 2;
    the expert's line thicker than the controls'; a dotted zero line. On the right axis the expert's reward
    over its way only (5 of the 7 values, the hold left out), dashed. Each seed's lines in one colour, the legend's
    for that seed; the first ten seeds' colours all differ (the 11th takes the first's again)."""
    result = figure_result()
    fig, path = draw(result, tmp_path, monkeypatch)
    assert path == tmp_path / "door-open.png" and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    axes, twins = fig.axes[:3], fig.axes[3:]
    assert len(fig.axes) == 6
    assert all(axes[0].get_shared_x_axes().joined(axes[0], ax) for ax in axes[1:])
    legend = axes[0].get_legend()
    handle_colors = [h.get_color() for h in legend.legend_handles]
    seed_colors = []
    for ax, twin, stream in zip(axes, twins, ("positional", "directional", "goal_image")):
        lines = ax.get_lines()
        assert len(lines) == 11 * 3 + 1
        zero = lines[-1]
        assert list(zero.get_ydata()) == [0, 0] and zero.get_linestyle() == ":"
        colors = []
        for s in range(11):
            by_kind = result["curves"][str(s)]
            drawn = lines[3 * s:3 * s + 3]
            for line, curve in zip(drawn, [c[stream] for c in by_kind["random"]] + [by_kind["expert"][stream]]):
                expected = np.array(curve) - (0 if stream == "directional" else curve[0])
                np.testing.assert_allclose(line.get_ydata(), expected, atol=1e-12)
                first = 2 if stream == "directional" else 0
                assert list(line.get_xdata()) == list(range(first, first + len(curve)))
            assert drawn[2].get_linewidth() > drawn[0].get_linewidth() == drawn[1].get_linewidth()
            reward = twin.get_lines()[s]
            assert list(reward.get_xdata()) == [0, 1, 2, 3, 4]
            assert list(reward.get_ydata()) == [0.0, 1.0, 2.5, 3.0, 8.0 + s]
            assert reward.get_linestyle() == "--"
            color = drawn[0].get_color()
            assert all(x.get_color() == color for x in (*drawn, reward)) and color == handle_colors[s]
            colors.append(tuple(np.round(np.asarray(matplotlib_rgba(color)), 6)))
        assert len(twin.get_lines()) == 11
        seed_colors.append(colors)
    assert seed_colors[0] == seed_colors[1] == seed_colors[2]
    assert len(set(seed_colors[0][:10])) == 10 and seed_colors[0][10] == seed_colors[0][0]


def matplotlib_rgba(color):
    from matplotlib.colors import to_rgba

    return to_rgba(color)


def test_the_figure_names_the_streams_the_verdicts_and_the_texts(tmp_path, monkeypatch):
    """The panels' titles: the stream, its verdict, the expert's mean and interval, the controls' interval and
    whether failure < near-success < success; the left axes name the score, the right one the reward (dashed);
    the step axis is labelled under the last panel only. The legend (top panel): one key per seed, then the styles
    in black: the expert thick, the controls thin, the reward dashed. The suptitle names the task, the VLM and both
    texts, and with random weights says the curves mean nothing; with real weights it does not."""
    fig, _ = draw(figure_result(seeds=3), tmp_path, monkeypatch)
    axes, twins = fig.axes[:3], fig.axes[3:]
    assert [ax.get_title() for ax in axes] == [
        "positional: clear (expert +0.5000 [+0.4000, +0.6000], controls [-0.2500, +0.0000]); "
        "failure < near < success: yes",
        "directional: unclear (expert +0.0625 [-0.1250, +0.2500], controls [-0.5000, +0.1250]); "
        "failure < near < success: no",
        "goal image: against (expert -0.5000 [-0.7500, -0.2500], controls [+0.0000, +0.5000]); "
        "failure < near < success: yes"]
    assert [ax.get_ylabel() for ax in axes] == list(tool.PANELS.values())
    assert [ax.get_ylabel() for ax in twins] == ["MetaWorld's reward (dashed)"] * 3
    assert [ax.get_xlabel() for ax in axes] == [
        "", "", "step t (the expert: from o_0 to its first success; the controls: as many steps)"]
    legend = axes[0].get_legend()
    assert axes[1].get_legend() is None and axes[2].get_legend() is None
    assert [t.get_text() for t in legend.get_texts()] == [f"seed {s}" for s in range(3)] + [
        "expert", "controls", "reward"]
    expert, controls, reward = legend.legend_handles[-3:]
    assert all(matplotlib_rgba(h.get_color()) == (0, 0, 0, 1) for h in (expert, controls, reward))
    assert expert.get_linewidth() > controls.get_linewidth() and reward.get_linestyle() == "--"
    assert expert.get_linestyle() == controls.get_linestyle() == "-"
    assert fig._suptitle.get_text() == ("door-open, --vlm random:tiny: l_g 'open a door', l_b 'closed door'\n"
                                        "RANDOM WEIGHTS: these curves say nothing about the texts")

    fig, _ = draw(figure_result(seeds=1, random_weights=False), tmp_path, monkeypatch)
    assert fig._suptitle.get_text() == "door-open, --vlm random:tiny: l_g 'open a door', l_b 'closed door'"


# The trajectories: the recorder, the expert's action, the encoded rollout
class StepEnv:
    """A gymnasium env by hand: reset gives observation (0.5, 0.5, 0.5); each step returns reward 0.25 + the step
    count, never terminated, info["success"] 1.0 from the second step on; evaluate_state(obs, action) gives 7.5 and
    success 1.0 (a reset state already counted a success), logging what it was given."""

    def __new__(cls):
        import gymnasium as gym

        class Env(gym.Env):
            observation_space = gym.spaces.Box(-10, 10, (3,))
            action_space = gym.spaces.Box(-1, 1, (4,))

            def __init__(self):
                self.evaluated, self.steps, self.actions = [], 0, []

            def _get_pos_goal(self):
                return np.zeros(3)

            def reset(self, **kwargs):
                self.steps = 0
                return np.full(3, 0.5), {}

            def step(self, action):
                self.actions.append(np.array(action, float))
                self.steps += 1
                return np.full(3, float(self.steps)), 0.25 + self.steps, False, False, {
                    "success": 1.0 if self.steps >= 2 else 0.0}

            def evaluate_state(self, obs, action):
                self.evaluated.append((obs, action))
                return 7.5, {"success": 1.0}

        return Env()


def test_the_recorder_keeps_each_frame_its_reward_and_success():
    """FrameRecorder: no observation before the first reset; after it o_0's frame with MetaWorld's reward of the
    reset state under a zero action (float32, of the action space's shape), then per step the frame, the step's
    reward (not its `terminated`) and info["success"] as a bool; with record=False it only steps."""
    env = StepEnv()
    frames = iter(range(100))

    class Renderer:  # frame i is the number i
        def after_reset(self):
            pass

        def __call__(self):
            return next(frames)

    recorder = tool.FrameRecorder(env, Renderer())
    assert recorder.obs is None
    recorder.reset()
    (obs, action), = env.evaluated
    assert obs.tolist() == [0.5, 0.5, 0.5] and action.dtype == np.float32 and action.tolist() == [0.0] * 4
    recorder.step(np.zeros(4))
    recorder.step(np.zeros(4))
    assert recorder.frames == [0, 1, 2] and recorder.rewards == [7.5, 1.25, 2.25]
    assert recorder.success == [True, False, True] and all(type(s) is bool for s in recorder.success)
    assert recorder.obs.tolist() == [2.0, 2.0, 2.0]
    recorder.record = False
    recorder.step(np.zeros(4))
    assert len(recorder.frames) == 3 and recorder.obs.tolist() == [3.0, 3.0, 3.0]

    vlm = SimpleNamespace(encode_images=lambda x: torch.tensor([[float(x[0]), 1.0]]))
    recorder.frames = [np.array(3.0), np.array(4.0)]
    recorder.rewards, recorder.success = [0.5, 1.5], [False, True]
    r = tool.recorded(recorder, vlm, "seed 0's control 1", "held")
    assert r.s.tolist() == [[3.0, 1.0], [4.0, 1.0]] and r.policy == "held"
    assert r.reward.tolist() == [0.5, 1.5] and r.success.tolist() == [False, True]


def test_the_expert_acts_on_the_observation_with_its_goal_put_back_clipped_to_the_action_box():
    """expert_action: the observation's last 3 entries replaced by the env's goal (MetaWorld hides it), the
    caller's observation untouched, the expert's action clipped to [-1, 1]: (2, -3, 0.5, -0.25) -> (1, -1, 0.5,
    -0.25)."""
    seen = []
    env = SimpleNamespace(unwrapped=SimpleNamespace(_get_pos_goal=lambda: np.array([7.0, 8.0, 9.0])))
    policy = SimpleNamespace(get_action=lambda o: seen.append(o.copy()) or np.array([2.0, -3.0, 0.5, -0.25]))
    obs = np.zeros(5)
    assert tool.expert_action(env, policy, obs).tolist() == [1.0, -1.0, 0.5, -0.25]
    assert seen[0].tolist() == [0.0, 0.0, 7.0, 8.0, 9.0] and obs.tolist() == [0.0] * 5


def test_rollouts_of_one_seed_the_expert_its_hold_the_controls_and_the_near_success(monkeypatch):
    """rollouts: an expert that succeeds after 3 steps (T = 3: o_0..o_3) then holds 2 steps (6 frames); 2 controls of
    T = 3 steps from the reset (4 frames each), `uniform` then `held` (one action throughout); the near-success
    rollouts follow the expert unrecorded for round(0.5 * 3) = 2 steps, then 2 recorded steps each, `stopped` with
    zero actions."""
    env = StepEnv()

    def run_expert(recorder, task):
        recorder.reset()
        for _ in range(3):
            recorder.step(np.zeros(4))

    monkeypatch.setattr(tool.fudrl, "expert_policy", lambda task: SimpleNamespace(get_action=lambda o: np.zeros(4)))
    monkeypatch.setattr(tool.fudrl, "run_expert", run_expert)
    frames = iter(range(1000))

    class Renderer:
        def after_reset(self):
            pass

        def __call__(self):
            return np.array([float(next(frames))])

    vlm = SimpleNamespace(encode_images=lambda x: torch.tensor([[float(x[0][0]), 1.0]]))
    out = tool.rollouts(env, "door-open", Renderer(), vlm, tool.Args(hold=2, controls=2, near_at=0.5), seed=0)
    assert out.steps == 3 and len(out.expert.s) == 6 and out.expert.policy == "expert"
    assert [len(c.s) for c in out.controls] == [4, 4] and [c.policy for c in out.controls] == ["uniform", "held"]
    held = env.actions[-(2 + 2 + 2 + 2 + 3):-(2 + 2 + 2 + 2)]  # the held control's 3 steps, before the near-success
    assert all((a == held[0]).all() for a in held)
    assert {k: len(n.s) for k, n in out.near_success.items()} == {"stopped": 2, "perturbed": 2}
    assert all((a == 0).all() for a in env.actions[-6:-4])  # stopped: zero actions after its 2 expert steps


def test_rollouts_take_the_seeded_samples_in_turn_uniform_held_and_perturbed(monkeypatch):
    """One seed's rollouts on door-open (seed 0), each step's action logged: the expert's own actions to its first
    success T and through --hold 3 steps; then --controls 3, in turn uniform, held, uniform, each T steps from the
    reset; then the stopped near-success rollout holding a zero action and the perturbed one taking samples. The
    action space, seeded by make_env, is drawn only by the controls and the perturbed rollout, in that order: control 0
    takes samples 0..T-1, control 1 repeats sample T, control 2 takes T+1..2T, `perturbed` the next 3. Each rollout is
    recorded under its name and policy."""
    from conftest import metaworld_env

    env = tool.fudrl.make_env("door-open", 0)
    actions = []
    step = env.step

    def logged_step(action):
        actions.append(np.array(action, copy=True))
        return step(action)

    env.step = logged_step
    class Render:  # a frame of zeros: what is drawn does not matter here
        def __call__(self):
            return np.zeros((4, 4, 3), np.uint8)

        def after_reset(self):
            pass

    recorded = []

    def record(recorder, vlm, what, policy):
        recorded.append((what, policy, len(actions)))
        return tool.Rollout(np.zeros((len(recorder.frames), 2)), np.zeros(0), np.zeros(0), policy)

    monkeypatch.setattr(tool, "recorded", record)
    seed = tool.rollouts(env, "door-open", Render(), None, tool.Args(controls=3, hold=3), 0)
    T = seed.steps
    samples = metaworld_env(seed=0).action_space
    want = [samples.sample() for _ in range(2 * T + 1 + 3)]
    near = tool.near_steps(T, 0.8)
    assert [(what, policy) for what, policy, _ in recorded] == [
        ("seed 0's expert", "expert"), ("seed 0's control 0", "uniform"), ("seed 0's control 1", "held"),
        ("seed 0's control 2", "uniform"), ("seed 0's stopped expert", "stopped"),
        ("seed 0's perturbed expert", "perturbed")]
    ends = [n for _, _, n in recorded]
    assert ends[0] == T + 3 and all(a is not None and np.abs(a).max() <= 1.0 for a in actions[:ends[0]])
    np.testing.assert_array_equal(actions[ends[0]:ends[1]], want[:T])  # control 0: uniform
    np.testing.assert_array_equal(actions[ends[1]:ends[2]], [want[T]] * T)  # control 1: one sample held
    np.testing.assert_array_equal(actions[ends[2]:ends[3]], want[T + 1:2 * T + 1])  # control 2: uniform
    stopped = actions[ends[3]:ends[4]]
    assert len(stopped) == near + 3 and not np.any(stopped[near:])  # the expert's way, then a zero action
    perturbed = actions[ends[4]:ends[5]]
    assert len(perturbed) == near + 3
    np.testing.assert_array_equal(perturbed[near:], want[2 * T + 1:])  # the next samples
    np.testing.assert_array_equal(perturbed[:near], stopped[:near])  # the same expert way


def test_a_non_finite_embedding_says_to_try_float32():
    """finite: the message names the embedding and the way out for a half-precision overflow."""
    with pytest.raises(tool.errors.UsageError) as refused:
        tool.finite(np.array([1.0, np.inf]), "frame 3 of seed 0's expert")
    assert str(refused.value) == ("the VLM's embedding of frame 3 of seed 0's expert is not finite (NaN or inf): no "
                                  "measure can be trusted; with --vlm-dtype float16 or bfloat16 try --vlm-dtype float32")
    np.testing.assert_array_equal(tool.finite([1.0, 2.0], "x"), [1.0, 2.0])
