"""Write a positives file from MetaWorld's scripted expert: a quick, offline way to try the Stage-2 path.

This is not the paper's protocol: the paper's positives are the first 50 successful episodes of a FuRL Stage-1
run (`benchmark/stage1.sh`, or `sac_furl.py --save-positives ... --stop-after-successes 50`). Expert episodes are
cleaner than an agent's, so results that start from them are not comparable with the paper's tables.

    python tools/expert_positives.py --task door-open --seed 0 --vlm random:tiny --render-quality fast \
        --episodes 6 --out positives/door-open__0__expert.npz
    python sac_fudrl.py --task door-open --seed 0 --vlm random:tiny --render-quality fast \
        --preload-positives positives/door-open__0__expert.npz --num-preload 6

The file is written by sac_furl.py's own code (same pipeline, same format, same metadata), so it loads into any
script run with the same task, seed, VLM and render quality.
"""
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sac_furl as furl  # noqa: E402  (sets MUJOCO_GL before mujoco is imported)


@dataclass
class Args:
    task: str = "door-open"
    """MetaWorld v3 task (short name)"""
    seed: int = 0
    """seed: fixes the task's object and goal positions, as in the training scripts"""
    vlm: str = "liv"
    """VLM whose embeddings go into the file: the runs that preload it must use the same one"""
    vlm_checkpoint: Optional[str] = None
    """local VLM weights (see sac_furl.py --help)"""
    render_quality: str = "default"
    """`default` or `fast`, as the runs that preload the file"""
    episodes: int = 6
    """successful expert episodes to write"""
    noise: float = 0.1
    """std of Gaussian noise on the expert's actions, so that the episodes differ"""
    out: str = "positives/expert.npz"
    """the positives file to write"""
    cuda: bool = True
    """use the GPU for the VLM when there is one"""


def main(args: Args) -> Path:
    args.task = furl.resolve_task(args.task)
    furl.check_vlm_args(furl.Args(vlm=args.vlm, vlm_checkpoint=args.vlm_checkpoint, render_quality=args.render_quality))
    if args.episodes <= 0 or args.noise < 0:
        furl.fail("--episodes must be positive and --noise >= 0")
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    furl.seed_everything(args.seed, True)
    vlm = furl.load_vlm(args.vlm, args.vlm_checkpoint, args.seed, device)
    env = furl.make_env(args.task, args.seed)
    render = furl.FrameRenderer(env, args.render_quality)
    policy = furl.expert_policy(args.task)
    meta = {"format": furl.POSITIVES_FORMAT, "task": args.task, "seed": args.seed, "vlm": args.vlm, "emb_dim": vlm.dim,
            "image": furl.image_pipeline(args), "project_version": furl.PROJECT_VERSION, "source": "scripted expert"}  # fmt: skip
    writer = furl.PositivesWriter(args.out, meta)
    ep = furl.EpisodeFrames(vlm.dim, device)
    rng = np.random.default_rng(args.seed)
    written, tried = 0, 0
    while written < args.episodes:
        if tried >= 3 * args.episodes:
            furl.fail(f"the expert succeeded in only {written} of {tried} episodes with --noise {args.noise}")
        obs, _ = env.reset()
        render.after_reset()
        ep.reset(vlm.encode_images(render()[None])[0])
        for _ in range(furl.MAX_EPISODE_STEPS):
            obs_with_goal = obs.copy()
            obs_with_goal[-3:] = env.unwrapped._get_pos_goal()  # the expert reads the goal; the file keeps obs
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                action = policy.get_action(obs_with_goal)
            action = np.clip(action + args.noise * rng.standard_normal(action.shape), -1, 1).astype(np.float32)
            next_obs, _, _, truncated, info = env.step(action)
            success = float(info["success"])
            ep.add(len(ep.rows), vlm.encode_images(render()[None])[0], bool(success), 0.0, (obs, action, next_obs, success))
            obs = next_obs
        tried += 1
        if any(ep.success):
            writer.add(ep)
            written += 1
            print(f"episode {tried}: success at step {ep.success.index(True) + 1}, written ({written}/{args.episodes})")
        else:
            print(f"episode {tried}: no success, skipped")
    print(f"wrote {args.out}: {written} successful expert episodes of {args.task}, seed {args.seed}, --vlm {args.vlm}")
    return Path(args.out)


if __name__ == "__main__":
    main(tyro.cli(Args))
