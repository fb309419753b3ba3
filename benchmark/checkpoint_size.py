"""Size of checkpoint.pt and the time to write it, measured on a filled buffer and scaled to a 500k-step run.

    python benchmark/checkpoint_size.py                      # 50,000 LIV-sized transitions, scaled to 500,000
    python benchmark/checkpoint_size.py --transitions 500000 # the real size (needs ~3 GB of memory and disk)

Builds sac_fudrl.py's own buffers (replay with 1024-d float16 embeddings, both 20,000-frame ranking rings, the
agents, the relay agent, the heads and their optimizers), fills them with random data and writes them through
the same `fudrl_utils.resume` code a run uses. The replay buffer dominates and grows linearly with its filled
rows; the rest is fixed, so the figure at 500,000 is fixed + per-row cost x 500,000.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import sac_fudrl as fd  # noqa: E402
from fudrl_utils import resume  # noqa: E402


def build(n: int, emb_dim: int):
    args = fd.Args(buffer_size=max(n, 1000), vlm="random:tiny")
    cpu = torch.device("cpu")
    rb = fd.DirectionalReplayBuffer(args.buffer_size, 39, 4, emb_dim, cpu, args.k)
    rb.obs.uniform_(), rb.next_obs.uniform_(), rb.actions.uniform_(), rb.emb.normal_()
    rb.ptr, rb.full = n % rb.size, n >= rb.size
    positives, negatives = fd.ranking_buffers(args, emb_dim, cpu)
    for ring in (positives, negatives):
        for v in ring.data.values():
            v.random_(0, 2) if v.dtype == torch.bool else v.normal_()
        ring.count = ring.size
    pos_heads, dir_heads = fd.PositionalHeads(emb_dim, emb_dim), fd.DirectionalHeads(emb_dim, emb_dim)
    head_opt = torch.optim.Adam([*pos_heads.parameters(), *dir_heads.parameters()], fused=True)
    agents = [fd.SAC(39, 4, args, cpu) for _ in range(2)]
    trained = [(pos_heads, head_opt)] + [(a.actor, a.actor_optimizer) for a in agents]
    for net, opt in trained + [(a.qf, a.q_optimizer) for a in agents]:
        loss = sum(p.sum() for p in net.parameters())
        opt.zero_grad(), loss.backward(), opt.step()  # so that Adam's moments exist, as in a real checkpoint
    return {"agent": agents[0], "relay_agent": agents[1], "pos_heads": pos_heads, "dir_heads": dir_heads,
            "head_optimizer": head_opt, "rb": rb, "positives": positives, "negatives": negatives,
            "ep": fd.EpisodeFrames(emb_dim, cpu, ("r_P", "r_D"))}  # fmt: skip


def measure(n: int, emb_dim: int, folder: Path) -> tuple:
    nets = build(n, emb_dim)
    path = folder / resume.CHECKPOINT
    t0 = time.time()
    state = {"nets": resume.capture(nets), "loop": {}, "rng": resume.rng_state()}
    seconds = resume.atomic_save(resume.encode(state, resume.CHECKPOINT), path)  # as save_checkpoint writes it
    return path.stat().st_size, time.time() - t0, seconds


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--transitions", type=int, default=50_000, help="filled replay rows to measure")
    parser.add_argument("--target", type=int, default=500_000, help="replay rows to scale to (the paper's budget)")
    parser.add_argument("--emb-dim", type=int, default=1024, help="embedding size (LIV: 1024)")
    parser.add_argument("--dir", default=None, help="folder to write into (default: a temporary one)")
    opts = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(dir=opts.dir) as tmp:
        small = measure(1000, opts.emb_dim, Path(tmp))
        big = measure(opts.transitions, opts.emb_dim, Path(tmp))
    per_row = (big[0] - small[0]) / (opts.transitions - 1000)
    per_row_s = (big[1] - small[1]) / (opts.transitions - 1000)
    size = small[0] + per_row * (opts.target - 1000)
    secs = small[1] + per_row_s * (opts.target - 1000)
    print(f"measured: {opts.transitions:,} rows -> {big[0] / 1e9:.3f} GB in {big[1]:.2f} s "
          f"(write alone {big[2]:.2f} s); "
          f"1,000 rows -> {small[0] / 1e9:.3f} GB in {small[1]:.2f} s")
    print(f"per replay row: {per_row:.0f} B, {1e6 * per_row_s:.1f} us")
    print(f"scaled to {opts.target:,} rows ({opts.emb_dim}-d): checkpoint.pt {size / 1e9:.2f} GB "
          f"({size / 2**30:.2f} GiB), "
          f"capture + write {secs:.1f} s on this machine's disk")


if __name__ == "__main__":
    main()
