"""sac_fudrl.py's directional stream and its ablations on small hand-built tensors: x_t, Eq. 4, Eq. 7, the reward.

Every expected value is worked out by hand in the comment next to it, from the paper's equations. The fake
directional reward `first_of_change` returns the first component of norm(Delta s), the part of x_t right after
norm(s_t), so the losses can be worked out on paper.
"""
import inspect
import math

import pytest
import torch

import sac_fudrl as sd
from conftest import load_script

D = 2  # embedding size of the hand-built examples



dir_only = load_script("ablations/sac_fudrl_dir_only.py")
no_positional = load_script("ablations/sac_fudrl_no_positional.py")
generic_baseline = load_script("ablations/sac_fudrl_generic_baseline.py")


def one_line(source: str) -> str:
    return " ".join(source.split())


def assert_close(actual: torch.Tensor, expected: list):
    torch.testing.assert_close(actual, torch.tensor(expected), atol=1e-6, rtol=0)


def first_of_change(x, d):
    """A fake r_D(x, d): the first component of norm(Delta s) in x = norm(s) (+) norm(Delta s)."""
    return x[:, D]


# ---------------------------------------------------------------------------------------------------------------
# x_t = norm(s_t) (+) norm(Delta s_t)


def test_directional_input_by_hand():
    s = torch.tensor([[3.0, 4.0]])
    delta = torch.tensor([[0.0, 2.0]])
    # norm(3, 4) = (0.6, 0.8); norm(0, 2) = (0, 1)
    assert_close(sd.directional_input(s, delta), [[0.6, 0.8, 0.0, 1.0]])


def test_directional_input_zero_change_is_zeros_not_nan():
    x = sd.directional_input(torch.tensor([[3.0, 4.0]]), torch.zeros(1, 2))
    assert_close(x, [[0.6, 0.8, 0.0, 0.0]])
    assert not torch.isnan(x).any()


def test_dir_only_input_is_the_change_alone():
    s = torch.tensor([[3.0, 4.0], [1.0, 1.0]])
    delta = torch.tensor([[0.0, 2.0], [-5.0, 0.0]])
    x = dir_only.directional_input(s, delta)
    assert x.shape == (2, D)  # width d, not 2d
    assert_close(x, [[0.0, 1.0], [-1.0, 0.0]])  # norm(0, 2), norm(-5, 0)


# ---------------------------------------------------------------------------------------------------------------
# Eq. 4: mean(r_D(s (+) norm(s - s_{t-k})) - r_D(s (+) norm(s_g - s)))

S = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
S_K = torch.tensor([[0.0, 0.0], [0.0, 2.0]])
S_G = torch.tensor([[0.0, 3.0]])  # (1, d): broadcast over the batch, as in main
TEXT_D = torch.tensor([[2.0, -1.0]])
# Sample 0: observed change s - s_k = (1, 0) -> first component 1;
#           goal-ward proxy s_g - s = (-1, 3) -> norm (-1, 3) / sqrt(10) -> first component -1/sqrt(10).
#           term: 1 - (-1/sqrt(10)) = 1 + 1/sqrt(10)
# Sample 1: observed (0, -1) -> 0; proxy (0, 2) -> 0; term 0.
# Eq. 4 = (1 + 1/sqrt(10)) / 2 = 0.658114
EQ4 = (1 + 1 / math.sqrt(10)) / 2


def test_eq4_by_hand():
    loss = sd.directional_loss_negative(first_of_change, S, S_K, S_G, TEXT_D)
    assert loss.item() == pytest.approx(EQ4, abs=1e-6)


def test_eq4_calls_r_D_at_the_same_state_with_d():
    calls = []

    def recording(x, d):
        calls.append((x.clone(), d))
        return x[:, D]

    sd.directional_loss_negative(recording, S, S_K, S_G, TEXT_D)
    # both terms go through the heads in one batched call: rows [observed; goal-ward proxy]
    assert len(calls) == 1
    x, d = calls[0]
    assert d is TEXT_D  # the text side is d = g - b, passed through untouched
    assert x.shape == (4, 2 * D)
    assert_close(x[:, :D], [[1.0, 0.0], [0.0, 1.0]] * 2)  # norm(s) in both terms: the same state
    observed, proxy = x[:2, D:], x[2:, D:]
    assert_close(observed, [[1.0, 0.0], [0.0, -1.0]])
    r10 = 1 / math.sqrt(10)
    assert_close(proxy, [[-r10, 3 * r10], [0.0, 1.0]])


def test_eq4_in_dir_only_ablation():
    # The same numbers: the change part is now all of x, so its first component is x[:, 0].
    loss = dir_only.directional_loss_negative(lambda x, d: x[:, 0], S, S_K, S_G, TEXT_D)
    assert loss.item() == pytest.approx(EQ4, abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# Eq. 7: mean(r_D(s (+) norm(s_{t-k} - s)) - r_D(s (+) norm(s - s_{t-k})))


def test_eq7_by_hand():
    s = torch.tensor([[1.0, 0.0], [3.0, 4.0]])
    s_k = torch.zeros(2, 2)
    # Sample 0: reverse (-1, 0) -> -1; observed (1, 0) -> 1; term -2.
    # Sample 1: reverse norm(-3, -4) = (-0.6, -0.8) -> -0.6; observed 0.6; term -1.2.
    # Eq. 7 = (-2 - 1.2) / 2 = -1.6
    loss = sd.directional_loss_positive(first_of_change, s, s_k, TEXT_D)
    assert loss.item() == pytest.approx(-1.6, abs=1e-6)


def test_eq7_zero_change_is_zero_not_nan():
    s = torch.tensor([[1.0, 2.0]])
    loss = sd.directional_loss_positive(first_of_change, s, s.clone(), TEXT_D)
    assert loss.item() == 0.0


def test_eq4_and_eq7_are_raw_differences_not_hinges():
    # A change the loss already prefers (negative value) still contributes, with no clipping at 0.
    s, s_k = torch.tensor([[1.0, 0.0]]), torch.tensor([[2.0, 0.0]])
    # Eq. 7: reverse (1, 0) -> 1; observed (-1, 0) -> -1; term +2 (and -2 for the mirrored change)
    assert sd.directional_loss_positive(first_of_change, s, s_k, TEXT_D).item() == pytest.approx(2.0)
    assert sd.directional_loss_positive(first_of_change, s_k, s, TEXT_D).item() == pytest.approx(-2.0)
    # Eq. 4, observed change (-1, 0) -> -1. Proxy s_g - s = (0, 0) - (1, 0) = (-1, 0), the same way: -1 - (-1) = 0;
    # proxy (5, 0) - (1, 0) = (4, 0), the opposite way: -1 - 1 = -2, not clipped to 0.
    loss_same = sd.directional_loss_negative(first_of_change, s, s_k, torch.tensor([[0.0, 0.0]]), TEXT_D)
    loss_opposite = sd.directional_loss_negative(first_of_change, s, s_k, torch.tensor([[5.0, 0.0]]), TEXT_D)
    assert (loss_same.item(), loss_opposite.item()) == pytest.approx((0.0, -2.0))


# ---------------------------------------------------------------------------------------------------------------
# Heads: the directional image head reads x_t (2d wide, d for dir-only), the text head reads d = g - b.


def hand_set_heads(module, d_image: int, d_text: int, image_start: int):
    """RewardHeads with f_I(x) = relu(x[image_start : image_start + 2]) and f_L(t) = relu(t[0:2]), zero-padded."""
    heads = module.RewardHeads(d_image, d_text)
    with torch.no_grad():
        for head, start in ((heads.f_I, image_start), (heads.f_L, 0)):
            first, second = head.net[0], head.net[2]
            for layer in (first, second):
                layer.weight.zero_()
                layer.bias.zero_()
            first.weight[0, start] = first.weight[1, start + 1] = 1.0
            second.weight[0, 0] = second.weight[1, 1] = 1.0
    return heads


def test_head_widths_in_main():
    assert "dir_heads = RewardHeads(2 * vlm.dim, vlm.dim)" in one_line(inspect.getsource(sd.main))
    assert "dir_heads = RewardHeads(vlm.dim, vlm.dim)" in one_line(inspect.getsource(dir_only.main))
    assert "d = g - vlm.encode_texts([baseline_text])" in one_line(inspect.getsource(sd.main))  # Eq. 1


def test_generic_baseline_text():
    for module in (generic_baseline, no_positional):
        assert 'baseline_text = "robot arm beside table"' in inspect.getsource(module.main)
    assert 'baseline_text = "robot arm beside table"' not in inspect.getsource(sd.main)


# ---------------------------------------------------------------------------------------------------------------
# The shaped reward: r = r_task + rho * (r_P + lam * r_D); no_positional: r = r_task + rho * lam * r_D.

G = torch.tensor([[4.0, 3.0]])
TEXT_CHANGE = torch.tensor([[3.0, 4.0]])  # d
EMB = torch.tensor([[3.0, 4.0]])
EMB_K = torch.tensor([[3.0, 0.0]])
R_TASK = torch.tensor([-1.0])
RHO, LAM = 0.05, 80.0
# r_P = cos(relu(3, 4), (4, 3)) = 24 / 25 = 0.96
# Delta s = (0, 4), norm (0, 1): r_D = cos((0, 1), (3, 4)) = 4 / 5 = 0.8
# FuD-RL:        r = -1 + 0.05 * (0.96 + 80 * 0.8) = -1 + 0.05 * 64.96 = 2.248
# no positional: r = -1 + 0.05 * 80 * 0.8 = -1 + 3.2 = 2.2


def test_shaped_reward_lines_in_main():
    src = one_line(inspect.getsource(sd.main))
    assert "rewards = rb.r_task[idx] + args.rho * (r_P + args.lam * r_D)" in src
    assert "r_D = dir_heads(directional_input(emb, emb - emb_k), d)" in src
    assert "emb_k = rb.emb_k(idx).float()" in src
    src = one_line(inspect.getsource(no_positional.main))
    assert "rewards = rb.r_task[idx] + args.rho * (args.lam * r_D)" in src
    assert "args.rho * (r_P + args.lam * r_D)" not in src


def test_shaped_reward_by_hand():
    pos_heads = hand_set_heads(sd, D, D, image_start=0)
    dir_heads = hand_set_heads(sd, 2 * D, D, image_start=D)  # reads the norm(Delta s) half of x_t
    with torch.no_grad():
        r_P = pos_heads(EMB, G)
        r_D = dir_heads(sd.directional_input(EMB, EMB - EMB_K), TEXT_CHANGE)
        assert (r_P.item(), r_D.item()) == pytest.approx((0.96, 0.8), abs=1e-6)
        rewards = R_TASK + RHO * (r_P + LAM * r_D)
    assert rewards.item() == pytest.approx(2.248, abs=1e-5)


def test_no_positional_reward_by_hand():
    dir_heads = hand_set_heads(no_positional, 2 * D, D, image_start=D)
    with torch.no_grad():
        r_D = dir_heads(no_positional.directional_input(EMB, EMB - EMB_K), TEXT_CHANGE)
        rewards = R_TASK + RHO * (LAM * r_D)
    assert rewards.item() == pytest.approx(2.2, abs=1e-5)


def test_dir_only_reward_by_hand():
    dir_heads = hand_set_heads(dir_only, D, D, image_start=0)  # x_t is norm(Delta s) = (0, 1) alone
    with torch.no_grad():
        r_D = dir_heads(dir_only.directional_input(EMB, EMB - EMB_K), TEXT_CHANGE)
    assert r_D.item() == pytest.approx(0.8, abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# Argument checks of the directional stream (in process; the command line is covered by test_vlm_smoke.py).


@pytest.mark.parametrize(
    "flag, value, message", [("k", 0, "--k must be >= 1"), ("lam", -1.0, "--lam must be >= 0")], ids=["k=0", "lam=-1"]
)
def test_bad_directional_args_fail_before_any_work(flag, value, message, tmp_path):
    args = sd.Args(vlm="random:tiny", output_dir=str(tmp_path / "runs"), **{flag: value})
    with pytest.raises(SystemExit, match=message) as exc:
        sd.main(args)
    assert "\n" not in str(exc.value.code)
    assert not (tmp_path / "runs").exists()  # nothing written
