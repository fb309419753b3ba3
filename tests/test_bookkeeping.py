"""Episode bookkeeping of sac_furl.py and sac_fudrl.py: positives and negatives, lag pairs, the k-step offset at the
start of an episode and across episode boundaries, and the ring buffers' wrap-around.

Frames carry their own index: frame j of an episode (0 = the reset frame o_0, j = t + 1 = the frame after step t)
is embedded as `base + j` in every component, so each stored value says which frame it is. `base` is 100 or more,
so no frame looks like the buffers' zero fill.
"""
import inspect
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import sac_fudrl as sd
import sac_furl as sf

CPU = torch.device("cpu")
DIM = 3


def frame(value: float) -> torch.Tensor:
    return torch.full((DIM,), float(value))


def values(emb: torch.Tensor) -> list:
    """The frame values stored in rows of embeddings (all components are equal)."""
    assert bool((emb == emb[:, :1]).all()), "rows of a stored frame must be constant"
    return emb[:, 0].float().tolist()


def one_line(source: str) -> str:
    return " ".join(source.split())


# ---------------------------------------------------------------------------------------------------------------
# FuRL's episode-end rule


@pytest.mark.parametrize(
    "success, end",
    [
        ([0, 0, 0, 0], None),  # no success: every frame is a negative
        ([0, 0, 1, 1, 0, 1], 4),  # start .. first success .. the run of successes: transitions 0-3
        ([1, 0, 0], 1),
        ([0, 1, 1, 1], 4),  # successful to the end
        ([1, 1, 1], 3),
    ],
)
def test_episode_positive_end(success, end):
    assert sf.episode_positive_end(np.array(success, dtype=bool)) == end


# ---------------------------------------------------------------------------------------------------------------
# Ranking buffers at episode end


def hand_episode(module, successes: list, base: int = 100):
    """An EpisodeFrames of len(successes) transitions whose frame j is `base + j`, replay rows 0, 1, ..."""
    ep = module.EpisodeFrames(DIM, CPU)
    ep.reset(frame(base))
    for t, ok in enumerate(successes):
        ep.add(t, frame(base + t + 1), bool(ok), 0.0)
    return ep


def buffers(module, size: int = 1000):
    return module.ranking_buffers(SimpleNamespace(ranking_buffer_size=size), DIM, CPU)


# 30 transitions, successful at steps 20-24 and again at 27: positives are transitions 0-24 (end = 25).
SUCCESSES = [t in (20, 21, 22, 23, 24, 27) for t in range(30)]


@pytest.mark.parametrize("module", [sf, sd], ids=["furl", "fudrl"])
def test_successful_episode_goes_to_positives_with_lag_pairs(module):
    positives, negatives = buffers(module)
    ep = hand_episode(module, SUCCESSES)
    if module is sd:
        sd.add_episode_to_ranking_buffers(ep, positives, negatives, 10, 5)
    else:
        sf.add_episode_to_ranking_buffers(ep, positives, negatives, 10)
    assert (len(positives), len(negatives)) == (25, 0)  # the rest of the episode gives no negatives
    p = positives.data
    # transition t carries frame t + 1: values 101 .. 125
    assert values(p["emb"][:25]) == [100 + t + 1 for t in range(25)]
    # a lag pair where t >= 10, with the frame of transition t - 10: value 100 + (t - 10) + 1
    assert p["has_lag"][:25].tolist() == [t >= 10 for t in range(25)]
    assert values(p["lag"][10:25]) == [100 + t - 9 for t in range(10, 25)]


@pytest.mark.parametrize("module", [sf, sd], ids=["furl", "fudrl"])
def test_failed_episode_goes_to_negatives_whole(module):
    positives, negatives = buffers(module)
    ep = hand_episode(module, [False] * 30)
    if module is sd:
        sd.add_episode_to_ranking_buffers(ep, positives, negatives, 10, 5)
    else:
        sf.add_episode_to_ranking_buffers(ep, positives, negatives, 10)
    assert (len(positives), len(negatives)) == (0, 30)
    assert values(negatives.data["emb"][:30]) == [101 + t for t in range(30)]


def test_lag_pairs_stay_inside_their_episode():
    positives, negatives = buffers(sf)
    sf.add_episode_to_ranking_buffers(hand_episode(sf, SUCCESSES, base=100), positives, negatives, 10)
    sf.add_episode_to_ranking_buffers(hand_episode(sf, SUCCESSES, base=1000), positives, negatives, 10)
    p = positives.data
    assert len(positives) == 50
    # The second episode's first 10 positives have no lag frame (not the previous episode's last frames).
    assert p["has_lag"][25:50].tolist() == [t >= 10 for t in range(25)]
    assert values(p["emb"][25:50]) == [1000 + t + 1 for t in range(25)]
    assert values(p["lag"][35:50]) == [1000 + t - 9 for t in range(10, 25)]


@pytest.mark.parametrize("k", [1, 5])
def test_fudrl_emb_k_is_the_frame_k_steps_back_or_the_reset_frame(k):
    positives, negatives = buffers(sd)
    sd.add_episode_to_ranking_buffers(hand_episode(sd, SUCCESSES), positives, negatives, 10, k)
    sd.add_episode_to_ranking_buffers(hand_episode(sd, [False] * 30, base=200), positives, negatives, 10, k)
    # Transition t carries frame t + 1; its s_{t-k} is frame max(0, t + 1 - k), the reset frame o_0 while t + 1 <= k.
    # k = 5: transitions 0-4 -> 100 (o_0), transition 5 -> 101, ...; k = 1: transition t -> frame t.
    assert values(positives.data["emb_k"][:25]) == [100 + max(0, t + 1 - k) for t in range(25)]
    assert values(negatives.data["emb_k"][:30]) == [200 + max(0, t + 1 - k) for t in range(30)]


# ---------------------------------------------------------------------------------------------------------------
# The ranking ring buffer


def scalar_ring(size: int):
    return sf.RankingBuffer(size, {"emb": ((1,), torch.float32)}, CPU)


def column(*vals):
    return torch.tensor(vals, dtype=torch.float32)[:, None]


def test_ranking_buffer_wraps_and_overwrites_the_oldest():
    ring = scalar_ring(4)
    ring.add(emb=column(0, 1, 2))
    assert len(ring) == 3
    ring.add(emb=column(3, 4, 5))  # rows 3, 0, 1: 0 and 1, the oldest, are overwritten
    assert len(ring) == 4
    assert ring.data["emb"][:, 0].tolist() == [4, 5, 2, 3]
    ring.add(emb=column(6))  # row 2: value 2 is now the oldest and goes
    assert ring.data["emb"][:, 0].tolist() == [4, 5, 6, 3]
    assert len(ring) == 4


def test_ranking_buffer_batch_larger_than_the_ring_keeps_its_last_frames():
    ring = scalar_ring(4)
    ring.add(emb=column(0, 1))
    ring.add(emb=column(10, 11, 12, 13, 14, 15))  # rows 2, 3, 0, 1, 2, 3: the last four frames remain
    assert sorted(ring.data["emb"][:, 0].tolist()) == [12, 13, 14, 15]
    assert len(ring) == 4


def test_ranking_buffer_samples_only_stored_frames():
    torch.manual_seed(0)
    ring = scalar_ring(10)
    ring.add(emb=column(7, 8, 9))  # 7 rows still empty (zeros): never sampled
    sample = ring.sample(500)["emb"][:, 0]
    assert set(sample.tolist()) == {7.0, 8.0, 9.0}


# ---------------------------------------------------------------------------------------------------------------
# sac_fudrl's replay buffer: s_{t-k} found through `emb_k_row`, across episodes and the ring's wrap-around


def test_main_fills_emb_k_row_as_this_file_does():
    """`collect` below repeats main's per-step bookkeeping; these are the lines it repeats."""
    src = one_line(inspect.getsource(sd.main))
    assert "ep.reset(s_0, rb.add_reset(s_0))" in src
    assert "j_k = max(0, ep.t + 1 - args.k)" in src
    assert "rb.emb_k_row[i] = ep.frame_row(j_k)" in src
    assert "ep.reset(reset_emb, rb.add_reset(reset_emb))" in src  # preloaded episodes
    assert "rb.emb_k_row[i] = ep.frame_row(max(0, t + 1 - args.k))" in src


def collect(rb, ep, k: int, base: int, steps: int) -> list:
    """One episode into the replay buffer as main collects it; frame j is `base + j`. Returns the replay rows."""
    ep.reset(frame(base), rb.add_reset(frame(base)))
    rows = []
    for t in range(steps):
        i = rb.add(np.zeros(3), np.zeros(1), -1.0, np.zeros(3), False)
        rb.add_frame(i, frame(base + t + 1), 0.0)
        rb.emb_k_row[i] = ep.frame_row(max(0, ep.t + 1 - k))
        ep.add(i, frame(base + t + 1), False, 0.0)
        rows.append(i)
    return rows


def replay(size: int, k: int):
    return sd.EmbeddingReplayBuffer(size, 3, 1, DIM, CPU, k), sd.EpisodeFrames(DIM, CPU)


@pytest.mark.parametrize("k, expected", [(2, [100, 100, 101, 102, 200, 200, 201, 202]), (1, [100, 101, 102, 103, 200, 201, 202, 203])])
def test_replay_emb_k_across_an_episode_boundary(k, expected):
    rb, ep = replay(20, k)
    rows = collect(rb, ep, k, base=100, steps=4) + collect(rb, ep, k, base=200, steps=4)
    assert rows == list(range(8))
    # Transition t of an episode: frame max(0, t + 1 - k). The second episode's first steps point at its own
    # reset frame 200, never at the first episode's last frames 103 and 104.
    assert values(rb.emb_k(torch.arange(8))) == expected


def test_replay_emb_k_after_the_ring_wraps_and_the_k_oldest_rows_are_not_sampled():
    k = 2
    rb, ep = replay(6, k)
    a = collect(rb, ep, k, base=100, steps=4)
    b = collect(rb, ep, k, base=200, steps=4)
    c = collect(rb, ep, k, base=300, steps=3)
    assert (a, b, c) == ([0, 1, 2, 3], [4, 5, 0, 1], [2, 3, 4])
    assert rb.full and rb.ptr == 5  # 11 transitions in a ring of 6: rows 5 and 0 are the two oldest
    # What each row holds now: row 5 = B step 1 (202), row 0 = B step 2 (203), row 1 = B step 3 (204),
    # rows 2-4 = C steps 0-2 (301-303).
    assert values(rb.emb[[5, 0, 1, 2, 3, 4]]) == [202, 203, 204, 301, 302, 303]
    # s_{t-k} of the rows that may be sampled: B step 3 -> B frame 2 = 202 (row 5, not yet overwritten),
    # C steps 0 and 1 -> C's reset frame 300, C step 2 -> C frame 1 = 301.
    assert values(rb.emb_k(torch.tensor([1, 2, 3, 4]))) == [202, 300, 300, 301]
    # Why the oldest rows are left out: B step 2 (row 0) wants B frame 1 (201), whose row 4 now holds C's 303.
    assert values(rb.emb_k(torch.tensor([0]))) == [303]
    torch.manual_seed(0)
    assert set(rb.sample_idx(5000).tolist()) == {1, 2, 3, 4}


def test_replay_samples_only_filled_rows_before_it_wraps():
    rb, ep = replay(20, 2)
    collect(rb, ep, 2, base=100, steps=7)
    torch.manual_seed(0)
    assert set(rb.sample_idx(2000).tolist()) == set(range(7))


@pytest.mark.parametrize("module", [sf, sd], ids=["furl", "fudrl"])
def test_relay_blocks_alternate_and_the_starting_agent_alternates_per_episode(module):
    # relay_freq 50: episode 0 gives steps 0-49 to the VLM agent, 50-99 to the relay agent, 100-149 to the VLM
    # agent again; episode 1 starts with the relay agent.
    acts = lambda t, episode: module.relay_acts(t, 50, episode)  # noqa: E731
    assert [acts(t, 0) for t in (0, 49, 50, 99, 100, 149, 150)] == [False, False, True, True, False, False, True]
    assert [acts(t, 1) for t in (0, 49, 50, 99, 100)] == [True, True, False, False, True]
    assert [acts(t, 2) for t in (0, 50)] == [False, True]
    # relay_freq 200 over a 500-step episode: blocks [0, 200), [200, 400), [400, 500)
    assert [module.relay_acts(t, 200, 0) for t in (199, 200, 399, 400, 499)] == [False, True, True, False, False]
