"""Check a task's texts and VLM before a long run: on the scripted expert's own frames, do the raw embeddings move
toward the goal text (positional) and change along d = g - b (directional, the paper's Fig. 1), more than along a
random policy's frames and the expert's played backwards?

    python tools/check_texts.py --task door-close --goal-text "close a door" --baseline-text "open door"
    python tools/check_texts.py --task door-open --vlm liv --vlm-checkpoint model.pt --seeds 0 1 2 3

No head is trained: these are the frozen VLM's embeddings, which the reward heads start from. A goal text no closer
to the frames near success than to the first frame, or a d that the frames' changes do not follow, leaves the heads
little to rank. Per seed (each a fixed object and goal configuration, as in the runs) three trajectories of the same
length:
- expert: MetaWorld's scripted expert, rolled by sac_fudrl.py's own run_expert from the reset frame o_0 to its first
  successful step T (info["success"]); its last frame is the runs' goal image o_g. The frames after that, the
  expert holding at the goal, show no progress to rank and are left out;
- random: T uniform random actions from the same reset, as the runs' random phase;
- reversed: the expert's frames in reverse order. It mirrors the expert exactly (its rank correlations, gaps and
  directional mean are the expert's with the other sign): the expert is above it where its score is above zero.
The frames go through the scripts' environment, renderer, image pipeline and VLM (same --vlm-dtype), one frame per
call as in a run; the texts, k and the lag gap are checked by sac_fudrl.py's own check_args, so that a text the
runs would refuse (no default for the task, empty, over the 77 tokens) is refused here.

Measures per trajectory, then their mean over the seeds:
- positional, cos(s_t, g): `rank`, Spearman's rank correlation with the step index t (1: the frames get closer to
  the goal text step after step); `gap`, the mean over the last 10% of the frames minus that over the first 10%;
  `lag`, the share of frames scored above the frame `--lag-gap` steps earlier (Eq. 5's pairs on a positive);
- directional, cos(s_t - s_{t-k}, d) for t >= k: its `mean` and the share `above0` of changes above zero;
- goal image, cos(s_t, s_g), the positional stream's image-side target: `rank`, `gap` and `lag` as above.
The verdict of a stream compares the expert with both controls on its first measure (positional and goal image:
`rank`; directional: `mean`): the margin is the expert's value minus the higher control's, and the count says in
how many seeds the expert is above both.

Writes OUTPUT_DIR/TASK.json (the texts, the VLM and its weights' fingerprint, the image pipeline, every measure per
seed and kind, the means, the verdicts and the curves) and OUTPUT_DIR/TASK.png (the curves along the trajectory, in
benchmark/report.py's style); prints the table and one verdict line per stream. Exit status 0 whatever the verdict;
2 with one `error:` line for a bad input, before anything is rendered: an unknown task, a VLM that cannot load, a
text refused, --k or --lag-gap out of range or not shorter than the expert's way to success, an expert that does
not succeed within the episode with one of the seeds.

With random weights (`--vlm random:tiny`, `random:RN50`) the numbers say nothing about the texts: they test the
tool, not the task.
"""
import importlib.util
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import sac_fudrl as fudrl  # noqa: E402  (sets MUJOCO_GL before mujoco is imported)
from fudrl_utils import PROJECT_VERSION, checks, hardware, weights  # noqa: E402


@dataclass
class Args:
    task: str = "door-open"
    """MetaWorld v3 task (short name, or the full `-v3` one)"""
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    """seeds, each a fixed object and goal configuration of the task (as --seed of the runs): one expert episode each"""
    goal_text: Optional[str] = None
    """goal text l_g (default: the task's in sac_fudrl.py's TASK_TEXTS; a task without one needs this flag)"""
    baseline_text: Optional[str] = None
    """baseline text l_b of d = g - b (default: the task's own; only the paper's six have one)"""
    k: int = fudrl.Args.k
    """offset of the change s_t - s_{t-k}, as sac_fudrl.py's --k"""
    lag_gap: int = fudrl.Args.lag_gap
    """Eq. 5's lag: a frame against the frame this many steps earlier, as sac_fudrl.py's --lag-gap"""
    vlm: str = "liv"
    """VLM, as the scripts' --vlm: `liv`, `openclip:MODEL:PRETRAINED`, `random:tiny` or `random:RN50` (random)"""
    vlm_checkpoint: Optional[str] = None
    """local VLM weights (LIV's model.pt or an open_clip state dict), as the scripts' --vlm-checkpoint"""
    vlm_dtype: Literal["auto", "float32", "float16", "bfloat16"] = "auto"
    """the image tower's autocast dtype, as the scripts' --vlm-dtype"""
    render_quality: Literal["default", "fast"] = "default"
    """`default` or `fast`, as the runs the texts are meant for"""
    output_dir: str = "text_checks"
    """folder that receives TASK.json and TASK.png (replaced when they exist)"""
    cuda: bool = True
    """use the GPU for the VLM when there is one"""


KINDS = ("expert", "random", "reversed")
# measure key -> column header of the table
MEASURES = {
    "positional_rank": "pos rank", "positional_gap": "pos gap", "positional_lag": "pos lag",
    "directional_mean": "dir mean", "directional_above0": "dir above0",
    "goal_image_rank": "img rank", "goal_image_gap": "img gap", "goal_image_lag": "img lag",
}
# stream -> (the measure its verdict compares, what it is)
STREAMS = {
    "positional": ("positional_rank", "Spearman of cos(s_t, g) with the step"),
    "directional": ("directional_mean", "mean cos(s_t - s_{t-k}, d)"),
    "goal_image": ("goal_image_rank", "Spearman of cos(s_t, s_g) with the step"),
}
END_FRACTION = 0.1  # the gap: the last 10% of the frames against the first 10%


# The measures, on raw embeddings (numpy arrays: frames in rows)
def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine of a (N, D) against b (D,) or (N, D); a zero vector has cosine 0 (as F.normalize keeps it)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    norms = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1)
    return np.sum(a * b, axis=-1) / np.maximum(norms, 1e-12)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of x, equal values sharing the mean of their ranks."""
    x = np.asarray(x)
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    _, group, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(group, weights=ranks) / counts)[group]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation: Pearson's on the average ranks. A constant series ranks nothing: 0."""
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = np.sqrt(np.sum(rx**2) * np.sum(ry**2))
    return float(np.sum(rx * ry) / denom) if denom > 0 else 0.0


def positional(s: np.ndarray, target: np.ndarray, lag_gap: int) -> tuple:
    """({rank, gap, lag}, curve) of cos(s_t, target) along a trajectory s (n, D)."""
    curve = cosine(s, target)
    n = len(curve)
    ends = max(1, int(n * END_FRACTION))
    measures = {"rank": spearman(curve, np.arange(n)),
                "gap": float(curve[-ends:].mean() - curve[:ends].mean()),
                "lag": float(np.mean(curve[lag_gap:] > curve[:-lag_gap]))}
    return measures, curve


def directional(s: np.ndarray, d: np.ndarray, k: int) -> tuple:
    """({mean, above0}, curve) of cos(s_t - s_{t-k}, d) for t = k..n-1: changes over k steps inside the trajectory."""
    curve = cosine(s[k:] - s[:-k], d)
    return {"mean": float(curve.mean()), "above0": float(np.mean(curve > 0))}, curve


def trajectory_measures(s: np.ndarray, g: np.ndarray, d: np.ndarray, s_g: np.ndarray, k: int, lag_gap: int) -> tuple:
    """(measures, curves) of one trajectory: every measure of MEASURES, and the three streams' curves."""
    out, curves = {}, {}
    for stream, (m, curve) in (("positional", positional(s, g, lag_gap)), ("directional", directional(s, d, k)),
                               ("goal_image", positional(s, s_g, lag_gap))):
        out.update({f"{stream}_{name}": value for name, value in m.items()})
        curves[stream] = curve
    return out, curves


def controls(expert: np.ndarray, random_frames: np.ndarray) -> dict:
    """The three kinds of trajectory of a seed: the expert's, the random policy's, the expert's played backwards."""
    return {"expert": expert, "random": random_frames, "reversed": expert[::-1]}


def mean_over_seeds(per_seed: dict) -> dict:
    """{kind: {measure: mean over the seeds}} from {seed: {kind: {measure: value}}}."""
    seeds = list(per_seed)
    return {kind: {m: float(np.mean([per_seed[s][kind][m] for s in seeds])) for m in MEASURES} for kind in KINDS}


def verdicts(per_seed: dict) -> dict:
    """Per stream: the expert's mean against both controls' on the stream's measure, the margin (expert minus the
    higher control) and in how many seeds the expert is above both."""
    means = mean_over_seeds(per_seed)
    out = {}
    for stream, (m, what) in STREAMS.items():
        values = {kind: means[kind][m] for kind in KINDS}
        margin = values["expert"] - max(values["random"], values["reversed"])
        seeds_above = sum(v["expert"][m] > max(v["random"][m], v["reversed"][m]) for v in per_seed.values())
        out[stream] = {"measure": m, "what": what, **values, "margin": margin, "above_both": bool(margin > 0),
                       "seeds_above_both": int(seeds_above), "seeds": len(per_seed)}
    return out


# The console
def table(means: dict) -> str:
    """One row per kind of trajectory, one column per measure."""
    width = max(len(h) for h in MEASURES.values()) + 2
    lines = ["kind".ljust(10) + "".join(h.rjust(width) for h in MEASURES.values())]
    for kind in KINDS:
        lines.append(kind.ljust(10) + "".join(number(means[kind][m]).rjust(width) for m in MEASURES))
    return "\n".join(lines)


def number(x: float) -> str:
    """4 decimals; a value too small for them (random weights' cosines barely move) in scientific notation."""
    return f"{x:+.4f}" if x == 0 or abs(x) >= 1e-3 else f"{x:+.1e}"


def verdict_line(stream: str, v: dict) -> str:
    says = "above both controls" if v["above_both"] else "NOT above both controls"
    return (f"{stream.replace('_', ' ')}: expert {says} on the {v['what']}: expert {number(v['expert'])}, random "
            f"{number(v['random'])}, reversed {number(v['reversed'])}; margin {number(v['margin'])}; above both in "
            f"{v['seeds_above_both']} of {v['seeds']} seeds")


# The trajectories, through the scripts' own env, expert, renderer and VLM
class FrameRecorder(gym.Wrapper):
    """The env as run_expert or the random policy drives it, keeping the frames a run would encode: o_0 after the
    reset, then the frame after each step."""

    def __init__(self, env, render):
        super().__init__(env)
        self.render, self.frames = render, []

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.render.after_reset()
        self.frames = [self.render()]
        return out

    def step(self, action):
        out = self.env.step(action)
        self.frames.append(self.render())
        return out


def encode(vlm, frames: list) -> np.ndarray:
    """One frame per call of the image tower, as in a run."""
    return np.stack([vlm.encode_images(frame[None])[0].cpu().numpy() for frame in frames])


def trajectories(env, task: str, render, vlm) -> tuple:
    """(expert's embeddings o_0..o_T, the random policy's over T steps, s_g) of one seed's env."""
    recorder = FrameRecorder(env, render)
    fudrl.run_expert(recorder, task)
    expert = encode(vlm, recorder.frames)
    s_g = encode(vlm, [fudrl.goal_frame(render)])[0]  # o_g as the runs take it: where run_expert left the env
    recorder.reset()
    for _ in range(len(expert) - 1):
        recorder.step(env.action_space.sample())  # the runs' random phase (the action space is seeded by make_env)
    return expert, encode(vlm, recorder.frames), s_g


def check(args: Args) -> dict:
    """Every bad input in one line before the VLM loads or a frame is rendered: sac_fudrl.py's own checks of the task,
    texts, VLM, k, lag gap and output folder, then each seed's expert (no rendering). Returns {seed: (env, T)}."""
    if not args.seeds:
        checks.fail("--seeds needs at least one seed")
    for seed in args.seeds:
        if not checks.in_interval(seed, checks.RUN_RANGES["seed"]):
            checks.fail(f"--seeds must lie in {checks.RUN_RANGES['seed']}, got {seed}")
    if len(set(args.seeds)) < len(args.seeds):
        checks.fail(f"--seeds repeats a seed: {' '.join(map(str, args.seeds))}")
    run_args = fudrl.Args(task=args.task, seed=args.seeds[0], goal_text=args.goal_text,
                          baseline_text=args.baseline_text, vlm=args.vlm, vlm_checkpoint=args.vlm_checkpoint,
                          vlm_dtype=args.vlm_dtype, render_quality=args.render_quality, k=args.k, lag_gap=args.lag_gap,
                          output_dir=args.output_dir, cuda=args.cuda,  # no buffer is made: the smallest a run takes
                          buffer_size=fudrl.MAX_EPISODE_STEPS + args.k, batch_size=1)
    fudrl.check_args(run_args)  # the scripts' own checks and messages; fills in the task's default texts
    args.task, args.goal_text, args.baseline_text = run_args.task, run_args.goal_text, run_args.baseline_text
    envs = {}
    for seed in args.seeds:
        print(f"seed {seed}: the scripted expert of {args.task}")
        env = fudrl.make_env(args.task, seed)
        fudrl.run_expert(env, args.task)  # none within the episode: one line
        envs[seed] = env, env.unwrapped.curr_path_length  # MetaWorld's count of the steps since the reset
        if envs[seed][1] <= max(args.k, args.lag_gap):
            checks.fail(f"the scripted expert of {args.task} succeeds at step {envs[seed][1]} with seed {seed}: --k "
                        f"({args.k}) and --lag-gap ({args.lag_gap}) must be below it")
    return envs


# The figure, in benchmark/report.py's style
def report_module():
    spec = importlib.util.spec_from_file_location("fudrl_benchmark_report", ROOT / "benchmark" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


COLORS = {"expert": "tab:blue", "random": "tab:orange", "reversed": "tab:grey"}
PANELS = {"positional": "s_t to g", "directional": "s_t - s_{t-k} to d", "goal_image": "s_t to s_g"}


def figure(curves: dict, result: dict, path: Path) -> Path:
    """The three streams' curves along the trajectory, one line per seed and kind; the verdicts in the panel titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    report = report_module()
    fig, axes = plt.subplots(3, 1, figsize=(8, 8.5), sharex=True)
    for ax, (stream, name) in zip(axes, PANELS.items()):
        series = []
        for seed_curves in curves.values():
            for kind in KINDS:
                y = seed_curves[kind][stream]
                x = np.arange(len(y)) + (result["k"] if stream == "directional" else 0)
                ax.plot(x, y, color=COLORS[kind], lw=1, alpha=0.8)
                series.append((x, y, COLORS[kind]))
        if stream == "directional":
            ax.axhline(0, color="grey", lw=0.8, ls="--")
        report.cosine_axis(ax, series, name)
        v = result["verdicts"][stream]
        says = "above both controls" if v["above_both"] else "NOT above both controls"
        ax.set_title(f"{stream.replace('_', ' ')}: expert {says} ({v['what']}: margin {number(v['margin'])})",
                     fontsize=9)
    axes[-1].set_xlabel("step t of the trajectory (the expert's: from o_0 to its first success)")
    seeds = len(curves)
    axes[0].legend([Line2D([], [], color=COLORS[k]) for k in KINDS], [f"{k} ({seeds} seeds)" for k in KINDS],
                   fontsize=8, loc="upper left")
    title = f"{result['task']}, --vlm {result['vlm']}: l_g {result['goal_text']!r}, l_b {result['baseline_text']!r}"
    if result["random_weights"]:
        title += "\nRANDOM WEIGHTS: these curves say nothing about the texts"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return report.save(fig, path)


def main(args: Args) -> dict:
    start = time.time()
    envs = check(args)
    device = hardware.pick_device(args.cuda)
    vlm = fudrl.load_vlm(args.vlm, args.vlm_checkpoint, args.seeds[0], device, args.vlm_dtype)
    g = vlm.encode_texts([args.goal_text])[0].cpu().numpy()  # g = phi_L(l_g)
    d = g - vlm.encode_texts([args.baseline_text])[0].cpu().numpy()  # Eq. 1: d = g - b
    print(f"checking {args.task} with --vlm {args.vlm}: l_g {args.goal_text!r}, l_b {args.baseline_text!r}, "
          f"k {args.k}, lag gap {args.lag_gap}, device {device}")
    per_seed, curves, steps = {}, {}, {}
    for seed, (env, checked_steps) in envs.items():
        render = fudrl.FrameRenderer(env, args.render_quality)  # one at a time: one GL context per process
        try:
            expert, random_frames, s_g = trajectories(env, args.task, render, vlm)
        finally:
            render.close()
            env.close()
        steps[seed] = len(expert) - 1
        if steps[seed] != checked_steps:  # the same seed and the same deterministic expert: the same episode
            raise RuntimeError(f"the expert took {steps[seed]} steps with seed {seed}, {checked_steps} unrendered")
        per_seed[seed], curves[seed] = {}, {}
        for kind, s in controls(expert, random_frames).items():
            per_seed[seed][kind], curves[seed][kind] = trajectory_measures(s, g, d, s_g, args.k, args.lag_gap)
        print(f"seed {seed}: expert's first success at step {steps[seed]}; {2 * (steps[seed] + 1)} frames encoded")
    means, verdict = mean_over_seeds(per_seed), verdicts(per_seed)
    random_weights = args.vlm in weights.RANDOM_VLMS
    result = {
        "task": args.task, "seeds": list(args.seeds), "goal_text": args.goal_text, "baseline_text": args.baseline_text,
        "vlm": args.vlm, "vlm_checkpoint": args.vlm_checkpoint, "vlm_fingerprint": vlm.fingerprint,
        "vlm_dtype": vlm.dtype_name, "random_weights": random_weights, "image": fudrl.image_pipeline(args),
        "k": args.k, "lag_gap": args.lag_gap, "end_fraction": END_FRACTION, "project_version": PROJECT_VERSION,
        "expert_steps": {str(s): n for s, n in steps.items()}, "means": means, "verdicts": verdict,
        "per_seed": {str(s): v for s, v in per_seed.items()},
        "curves": {str(s): {kind: {stream: c.tolist() for stream, c in by_kind.items()} for kind, by_kind in
                            by_seed.items()} for s, by_seed in curves.items()},  # full precision: see --vlm random
    }
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / f"{args.task}.json"
    json_path.write_text(json.dumps(result, indent=1))
    png_path = figure(curves, result, out / f"{args.task}.png")
    print(f"\n{args.task}, mean over {len(args.seeds)} seeds (expert's way to success: "
          f"{min(steps.values())}-{max(steps.values())} steps)")
    print(table(means))
    print("pos: cos(s_t, g); dir: cos(s_t - s_{t-k}, d), d = g - b; img: cos(s_t, s_g). rank: Spearman with the step; "
          f"gap: last {END_FRACTION:.0%} of the frames minus first; lag: share above the frame --lag-gap earlier; "
          "above0: share above zero\n")
    for stream, v in verdict.items():
        print(verdict_line(stream, v))
    if random_weights:
        print(f"WARNING: --vlm {args.vlm} has RANDOM WEIGHTS: these numbers say nothing about the texts")
    print(f"wrote {json_path} and {png_path} ({time.time() - start:.1f} s)")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
