"""sac_furl.py's positional stream on small hand-built tensors: Eq. 3, Eq. 5, the heads and the shaped reward.

Every expected value is worked out by hand in the comment next to it, from the paper's equations.
"""
import inspect

import pytest
import torch

import sac_furl as sf


def one_line(source: str) -> str:
    """Source with all runs of whitespace collapsed, so a check does not depend on line breaks."""
    return " ".join(source.split())


# ---------------------------------------------------------------------------------------------------------------
# Eq. 3 (Stage 1): pairs (i, j) with ||s_i - s_g|| - ||s_j - s_g|| < -l2_margin, hinge relu(delta - (r_i - r_j)),
# summed over j, averaged over i.


def test_stage1_pair_mask_and_value():
    dist = torch.tensor([0.1, 0.5, 0.35])
    r_P = torch.tensor([0.2, 0.0, 0.4], requires_grad=True)
    # dist_i - dist_j for the ordered pairs; ranked when < -0.2:
    #   (0,1): 0.1 - 0.5  = -0.40 yes    (0,2): 0.1 - 0.35 = -0.25 yes
    #   (1,0): +0.40 no   (1,2): +0.15 no   (2,0): +0.25 no   (2,1): 0.35 - 0.5 = -0.15 no   (i,i): 0 no
    # hinges of the ranked pairs, delta = 0.1:
    #   (0,1): relu(0.1 - (0.2 - 0.0)) = relu(-0.1) = 0
    #   (0,2): relu(0.1 - (0.2 - 0.4)) = relu(0.3)  = 0.3
    # sums over j: row 0 = 0.3, rows 1 and 2 = 0; mean over the 3 rows = 0.1
    loss = sf.positional_loss_stage1(r_P, dist, l2_margin=0.2, delta=0.1)
    assert loss.item() == pytest.approx(0.1, abs=1e-6)

    # Only pair (0,2) is active: loss = (0.1 - r_0 + r_2) / 3, so d/dr = (-1/3, 0, +1/3).
    loss.backward()
    assert r_P.grad.tolist() == pytest.approx([-1 / 3, 0.0, 1 / 3], abs=1e-6)


def test_stage1_margin_is_strict_and_needs_a_gap():
    # dist_0 - dist_1 = 0.0 - 0.25 = -0.25, exactly -l2_margin (both exact in binary): not ranked.
    dist = torch.tensor([0.0, 0.25])
    r_P = torch.tensor([0.0, 0.5])  # would give relu(0.1 - (0.0 - 0.5)) = 0.6 if it were ranked
    assert sf.positional_loss_stage1(r_P, dist, l2_margin=0.25, delta=0.1).item() == 0.0
    # With a smaller margin the pair is ranked: (0.6 + 0) / 2 rows = 0.3.
    assert sf.positional_loss_stage1(r_P, dist, l2_margin=0.2, delta=0.1).item() == pytest.approx(0.3, abs=1e-6)


def test_stage1_sums_over_j_and_averages_over_i():
    # Sample 0 is closest to the goal and ranked above both others (0 - 1 = -1 and 0 - 2 = -2 < -0.5);
    # sample 1 is ranked above sample 2 (1 - 2 = -1 < -0.5). All rewards are equal, so every hinge is delta = 0.1.
    # Row sums: row 0 = 0.2, row 1 = 0.1, row 2 = 0; mean = 0.3 / 3 = 0.1. (A mean over j would give 0.1/3 = 0.0333.)
    dist = torch.tensor([0.0, 1.0, 2.0])
    r_P = torch.zeros(3)
    assert sf.positional_loss_stage1(r_P, dist, l2_margin=0.5, delta=0.1).item() == pytest.approx(0.1, abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# Eq. 5 (Stage 2): mean(relu(r_P(n) - r_P(p) + delta)) + mean over positives with a lag frame of
# relu(r_P(lag) - r_P(p) + delta).


def test_stage2_with_negatives_and_lag_mask():
    r_pos = torch.tensor([0.5, 0.2])
    r_lag = torch.tensor([0.45, 0.3])
    has_lag = torch.tensor([True, False])
    r_neg = torch.tensor([0.6, 0.0])
    # negatives: relu(0.6 - 0.5 + 0.1) = 0.2, relu(0.0 - 0.2 + 0.1) = 0          -> mean 0.1
    # lag:       relu(0.45 - 0.5 + 0.1) = 0.05 (has a lag frame),
    #            relu(0.3 - 0.2 + 0.1) = 0.2 but positive 1 has no lag frame    -> 0.05 / 1 = 0.05
    # total 0.15
    loss = sf.positional_loss_stage2(r_pos, r_lag, has_lag, r_neg, delta=0.1)
    assert loss.item() == pytest.approx(0.15, abs=1e-6)


def test_stage2_without_negatives_is_the_lag_term_alone():
    r_pos = torch.tensor([0.5, 0.2])
    r_lag = torch.tensor([0.45, 0.3])
    # Both positives have a lag frame: (relu(0.05) + relu(0.2)) / 2 = 0.125; no negative stored yet: no other term.
    loss = sf.positional_loss_stage2(r_pos, r_lag, torch.tensor([True, True]), None, delta=0.1)
    assert loss.item() == pytest.approx(0.125, abs=1e-6)


def test_stage2_no_lag_frame_at_all_gives_no_lag_term():
    r_pos = torch.tensor([0.5, 0.2])
    r_lag = torch.tensor([0.9, 0.9])  # would be penalised if it counted
    r_neg = torch.tensor([0.6, 0.0])
    # The lag term is empty (0, not a 0/0 NaN), the negative term is 0.1 as above.
    loss = sf.positional_loss_stage2(r_pos, r_lag, torch.tensor([False, False]), r_neg, delta=0.1)
    assert loss.item() == pytest.approx(0.1, abs=1e-6)
    assert sf.positional_loss_stage2(r_pos, r_lag, torch.tensor([False, False]), None, delta=0.1).item() == 0.0


def test_stage2_gradient_raises_positives_and_lowers_negatives():
    r_pos = torch.tensor([0.5], requires_grad=True)
    r_lag = torch.tensor([0.45], requires_grad=True)
    r_neg = torch.tensor([0.6], requires_grad=True)
    # Both hinges active: loss = (r_neg - r_pos + 0.1) + (r_lag - r_pos + 0.1): d/dr_pos = -2, d/dr_lag = d/dr_neg = 1.
    sf.positional_loss_stage2(r_pos, r_lag, torch.tensor([True]), r_neg, delta=0.1).backward()
    assert (r_pos.grad.item(), r_lag.grad.item(), r_neg.grad.item()) == pytest.approx((-2.0, 1.0, 1.0))


# ---------------------------------------------------------------------------------------------------------------
# The heads: r = cos(f_I(s), f_L(text)), f = Linear(d, 256) -> ReLU -> Linear(256, 64).


def pick_first_two(head: sf.Head, start: int = 0) -> sf.Head:
    """Hand-set weights: f(x) = (relu(x[start]), relu(x[start + 1]), 0, ..., 0)."""
    first, second = head.net[0], head.net[2]
    with torch.no_grad():
        for layer in (first, second):
            layer.weight.zero_()
            layer.bias.zero_()
        first.weight[0, start] = 1.0
        first.weight[1, start + 1] = 1.0
        second.weight[0, 0] = 1.0
        second.weight[1, 1] = 1.0
    return head


def hand_set_heads(d_image: int, d_text: int, image_start: int = 0) -> sf.RewardHeads:
    heads = sf.RewardHeads(d_image, d_text)
    pick_first_two(heads.f_I, image_start)
    pick_first_two(heads.f_L)
    return heads


def test_head_architecture():
    head = sf.Head(10)
    layers = list(head.net)
    assert [type(m) for m in layers] == [torch.nn.Linear, torch.nn.ReLU, torch.nn.Linear]
    assert (layers[0].in_features, layers[0].out_features, layers[2].out_features) == (10, 256, 64)


def test_reward_heads_give_a_cosine_in_minus_one_one():
    torch.manual_seed(0)
    heads = sf.RewardHeads(8, 8)
    r = heads(torch.randn(100, 8) * 10, torch.randn(1, 8))
    assert r.shape == (100,)
    assert bool(((r >= -1 - 1e-6) & (r <= 1 + 1e-6)).all())
    assert r.std() > 0  # depends on the image side


def test_reward_heads_with_hand_set_weights():
    heads = hand_set_heads(2, 2)
    g = torch.tensor([[4.0, 3.0]])
    s = torch.tensor([[3.0, 4.0], [1.0, 0.0], [-1.0, 2.0]])
    # f_I(s) = relu(s) padded with zeros, f_L(g) = (4, 3):
    #   (3, 4):  (12 + 12) / (5 * 5) = 0.96
    #   (1, 0):  4 / 5 = 0.8
    #   (-1, 2): relu -> (0, 2): 6 / (2 * 5) = 0.6
    assert heads(s, g).tolist() == pytest.approx([0.96, 0.8, 0.6], abs=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# The shaped reward r = r_task + rho * r_P, recomputed from the stored embeddings when a batch is sampled.


def test_shaped_reward_line_in_main():
    src = one_line(inspect.getsource(sf.main))
    assert "rewards = rb.r_task[idx] + args.rho * r_P" in src
    assert "r_P = pos_heads(emb, g)" in src  # r_P from the current heads on the batch's stored embeddings
    assert "agent.update(rb.obs[idx], rb.actions[idx], rewards," in src
    assert "relay_agent.update(rb.obs[idx], rb.actions[idx], rb.r_task[idx]," in src  # relay: task reward only


def test_shaped_reward_by_hand():
    heads = hand_set_heads(2, 2)
    g = torch.tensor([[4.0, 3.0]])
    emb = torch.tensor([[3.0, 4.0], [1.0, 0.0]])
    r_task = torch.tensor([-1.0, 0.0])
    rho = 0.5
    # r_P = (0.96, 0.8) as above; r = (-1 + 0.5 * 0.96, 0 + 0.5 * 0.8) = (-0.52, 0.4)
    with torch.no_grad():
        rewards = r_task + rho * heads(emb, g)
    assert rewards.tolist() == pytest.approx([-0.52, 0.4], abs=1e-6)
