"""SAC on the sparse MetaWorld task reward only: the "SAC" rows of the FuD-RL paper's tables.

Paper: "Rewarding Change Beyond State: Directional VLM Rewards for Sample-Efficient Robot RL" (FuD-RL).
Run:   python sac_baseline.py --task door-open --seed 0
Docs:  README.md (settings, implementation details, outputs).
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering: must be set before mujoco is imported

import csv
import json
import math
import platform
import random
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

PROJECT_VERSION = "0.1.0"

# The six paper tasks: goal text l_g (FuRL code) and task-specific baseline text l_b (authors' code).
TASK_TEXTS = {
    "drawer-open": ("open a drawer", "closed drawer"),
    "door-open": ("open a door with a revolving joint", "closed door with a revolving joint"),
    "window-open": ("push and open a window", "closed window"),
    "window-close": ("push and close a window", "open window"),
    "push": ("push the puck to a goal", "puck on table not at goal"),
    "button-press-topdown": ("press a button from the top", "unpressed button"),
}
MAX_EPISODE_STEPS = 500  # MetaWorld's max_path_length: truncation, never termination


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 0
    """seed of the experiment: it also fixes the task's object and goal positions"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be enabled when available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "fudrl"
    """the wandb's project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to save the corner2 view of every `video_interval`-th episode as a GIF (under `videos/`)"""
    video_interval: int = 100
    """episodes between two captured videos"""
    output_dir: str = "runs"
    """folder that receives one sub-folder per run"""

    # Algorithm specific arguments
    task: str = "door-open"
    """MetaWorld v3 task: drawer-open, door-open, window-open, window-close, push, button-press-topdown"""
    total_timesteps: int = 500_000
    """total environment steps of the run (the paper's budget: 500k = 1,000 episodes)"""
    buffer_size: int = 500_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.01
    """target smoothing coefficient (FuRL: 0.01, every step)"""
    batch_size: int = 256
    """the batch size of sample from the replay memory"""
    learning_starts: int = 10_000
    """steps of uniform random actions before the first update"""
    policy_lr: float = 1e-4
    """the learning rate of the policy network optimizer"""
    q_lr: float = 1e-4
    """the learning rate of the Q network optimizer"""
    alpha_lr: float = 1e-4
    """the learning rate of the entropy temperature"""
    target_entropy_scale: float = 0.5
    """target entropy = -scale * act_dim (FuRL: -act_dim / 2)"""
    preload_positives: Optional[str] = None
    """a positives file (written by `sac_furl.py --save-positives`) whose episodes go into the replay buffer first"""
    num_preload: int = 50
    """how many successful episodes of the positives file to preload"""
    log_every: int = 1000
    """steps between two loss / SPS log lines (each one syncs with the device)"""
    ras_window: int = 150
    """window w (episodes) of the running average success RAS(e; w)"""


# TRY NOT TO MODIFY: argument checks, so that bad input fails in one line before any heavy work
def fail(message: str):
    sys.exit(f"error: {message}")


def resolve_task(task: str) -> str:
    """Short name of a paper task; the full v3 name (`door-open-v3`) is accepted too."""
    short = task[: -len("-v3")] if task.endswith("-v3") else task
    if short not in TASK_TEXTS:
        fail(f"unknown task {task!r}; choose one of: {', '.join(TASK_TEXTS)}")
    return short


def check_common_args(args) -> None:
    args.task = resolve_task(args.task)
    if args.total_timesteps <= 0:
        fail(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if args.learning_starts < 0:
        fail(f"--learning-starts must be >= 0, got {args.learning_starts}")
    if args.total_timesteps <= args.learning_starts:
        fail(
            f"--total-timesteps ({args.total_timesteps}) must exceed --learning-starts ({args.learning_starts}): "
            "no update would ever run"
        )
    if args.batch_size <= 0 or args.buffer_size < args.batch_size:
        fail(f"need 0 < --batch-size <= --buffer-size, got {args.batch_size} and {args.buffer_size}")
    if args.num_preload <= 0:
        fail(f"--num-preload must be positive, got {args.num_preload}")
    if args.preload_positives is not None and not Path(args.preload_positives).is_file():
        fail(f"--preload-positives: no such file {args.preload_positives!r}")
    if args.ras_window <= 0 or args.log_every <= 0 or args.video_interval <= 0:
        fail("--ras-window, --log-every and --video-interval must be positive")


# TRY NOT TO MODIFY: the environment
def make_env(task: str, seed: int):
    """MetaWorld v3 task with a fixed goal, as FuRL's `-goal-hidden` envs.

    Object and goal positions are drawn once from `seed` and stay the same on every reset (MetaWorld ignores
    `reset(seed=...)`); the 3 goal dimensions of the 39-d observation are zeros. Episodes are truncated at
    500 steps and never terminate.
    """
    import metaworld  # noqa: F401  (registers nothing we need; imported here so `--help` stays fast)
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_HIDDEN

    env = ALL_V3_ENVIRONMENTS_GOAL_HIDDEN[f"{task}-v3-goal-hidden"](seed=seed)
    env.action_space.seed(seed)
    return env


class FrameRenderer:
    """The corner2 camera at 256x256, turned upright and centre-cropped to 192x192 RGB (FuRL's view).

    `fast` turns off MSAA, shadows and reflections (about 8x faster on a CPU, nearly the same picture);
    `default` keeps MetaWorld's XML settings. One renderer per process: two MuJoCo GL contexts in one
    process corrupt each other's frames. Make it after the networks and their optimizers: importing triton (which
    torch's optimizers do on first use) once a Mesa EGL context exists crashes the process.
    """

    size, crop = 256, (32, 224)

    def __init__(self, env, quality: str = "default", camera: str = "corner2"):
        import mujoco

        self.mujoco, self.env, self.camera = mujoco, env.unwrapped, camera
        if quality == "fast":
            self.env.model.vis.quality.offsamples = 0  # read when the GL context is made
        self.renderer = mujoco.Renderer(self.env.model, self.size, self.size)
        if quality == "fast":
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def __call__(self) -> np.ndarray:
        self.renderer.update_scene(self.env.data, camera=self.camera)
        img = self.renderer.render()[::-1]  # corner2 renders upside down; FuRL's flip makes it upright
        lo, hi = self.crop
        return np.ascontiguousarray(img[lo:hi, lo:hi])  # (192, 192, 3) uint8 RGB

    def after_reset(self) -> None:
        self.mujoco.mj_forward(self.env.model, self.env.data)  # else window-close shows a stale frame


def save_gif(frames: list, path: Path) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)


# ALGO LOGIC: SAC networks (CleanRL's, with the twin critics in one batched module as LeanRL)
LOG_STD_MAX = 2
LOG_STD_MIN = -5


class Actor(nn.Module):
    """Tanh-Gaussian policy, 256-256 ReLU; MetaWorld actions already lie in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc_mean = nn.Linear(hidden, act_dim)
        self.fc_logstd = nn.Linear(hidden, act_dim)

    def forward(self, x):
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)  # CleanRL's squashing
        return mean, log_std

    def get_action(self, x):
        mean, log_std = self(x)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = normal.rsample()
        action = torch.tanh(x_t)
        log_prob = normal.log_prob(x_t) - torch.log(1 - action.pow(2) + 1e-6)
        return action, log_prob.sum(-1), torch.tanh(mean)


class TwinQ(nn.Module):
    """The two critics of SAC as one module: weights stacked on a leading axis of 2, one `baddbmm` a layer."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, n: int = 2):
        super().__init__()
        dims = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            bound = 1 / math.sqrt(d_in)  # nn.Linear's default init, per critic
            self.weights.append(nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound)))

    def forward(self, obs, actions):
        x = torch.cat([obs, actions], -1).expand(len(self.weights[0]), -1, -1)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = F.relu(x)
        return x.squeeze(-1)  # (2, batch): Q1 and Q2


class SAC:
    """Soft actor-critic with FuRL's settings: twin critics, learned temperature, one step of each per call."""

    def __init__(self, obs_dim: int, act_dim: int, args, device):
        self.actor = Actor(obs_dim, act_dim).to(device)
        self.qf = TwinQ(obs_dim, act_dim).to(device)
        self.qf_target = TwinQ(obs_dim, act_dim).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        fused = True  # one fused kernel per optimizer step: several times faster than the default, on CPU and GPU
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.q_lr, fused=fused)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.policy_lr, fused=fused)
        self.target_entropy = -args.target_entropy_scale * act_dim
        self.log_alpha = torch.zeros(1, requires_grad=True, device=device)  # alpha starts at 1
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=args.alpha_lr, fused=fused)
        self.gamma, self.tau = args.gamma, args.tau

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.get_action(obs)[0]

    def update(self, obs, actions, rewards, next_obs, dones) -> dict:
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_actions, next_log_pi, _ = self.actor.get_action(next_obs)
            min_q_next = self.qf_target(next_obs, next_actions).min(0).values - alpha * next_log_pi
            target_q = rewards + (1 - dones) * self.gamma * min_q_next  # done = terminated only
        q = self.qf(obs, actions)
        qf_loss = (q - target_q).pow(2).mean(1).sum()  # qf1_loss + qf2_loss
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()

        pi, log_pi, _ = self.actor.get_action(obs)
        actor_loss = (alpha * log_pi - self.qf(obs, pi).min(0).values).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        alpha_loss = (-self.log_alpha.exp() * (log_pi.detach() + self.target_entropy)).mean()
        self.a_optimizer.zero_grad()
        alpha_loss.backward()
        self.a_optimizer.step()

        with torch.no_grad():  # Polyak averaging of both target critics in one fused op
            torch._foreach_lerp_(list(self.qf_target.parameters()), list(self.qf.parameters()), self.tau)
        return {
            "qf_loss": qf_loss.detach(),
            "qf_values": q.detach().mean(),
            "actor_loss": actor_loss.detach(),
            "alpha_loss": alpha_loss.detach(),
            "alpha": alpha,
        }


class ReplayBuffer:
    """Transitions on the training device; `r_task` is stored, never a shaped reward."""

    def __init__(self, size: int, obs_dim: int, act_dim: int, device):
        self.size, self.ptr, self.full, self.device = size, 0, False, device
        self.obs = torch.zeros(size, obs_dim, device=device)
        self.next_obs = torch.zeros(size, obs_dim, device=device)
        self.actions = torch.zeros(size, act_dim, device=device)
        self.r_task = torch.zeros(size, device=device)
        self.dones = torch.zeros(size, device=device)

    def __len__(self) -> int:
        return self.size if self.full else self.ptr

    def add(self, obs, action, r_task, next_obs, done) -> int:
        i = self.ptr
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.r_task[i] = float(r_task)
        self.dones[i] = float(done)
        self.ptr = (i + 1) % self.size
        self.full = self.full or self.ptr == 0
        return i

    def sample_idx(self, batch_size: int) -> torch.Tensor:
        return torch.randint(0, len(self), (batch_size,), device=self.device)


# TRY NOT TO MODIFY: positives files (format in README.md, "Outputs")
POSITIVES_FORMAT = "fudrl-positives/1"


def load_positives(path: str, task: str, seed: int, num_episodes: int, vlm: Optional[str] = None) -> dict:
    """Read the first `num_episodes` successful episodes of a positives file, after checking what it was made for.

    A file made for another task, seed or VLM (when `vlm` is given) is an error, never a silent mix.
    """
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}  # each read of an npz member decompresses it again: read once
        meta = json.loads(str(data["meta"]))
    except Exception as e:  # a truncated or foreign file
        fail(f"--preload-positives: {path!r} is not a positives file ({type(e).__name__}: {e})")
    missing = {"obs", "actions", "next_obs", "success", "episode_ends"} - set(data)
    if missing:
        fail(f"--preload-positives: {path!r} lacks {sorted(missing)}")
    if meta.get("format") != POSITIVES_FORMAT:
        fail(f"--preload-positives: {path!r} has format {meta.get('format')!r}, expected {POSITIVES_FORMAT!r}")
    for key, want in (("task", task), ("seed", seed)) + ((("vlm", vlm),) if vlm is not None else ()):
        if meta.get(key) != want:
            fail(f"--preload-positives: {path!r} was made for {key} {meta.get(key)!r}, this run has {key} {want!r}")
    ends = data["episode_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    if np.any(ends - starts != MAX_EPISODE_STEPS):  # MetaWorld episodes always run 500 steps
        fail(f"--preload-positives: {path!r} holds episodes that are not {MAX_EPISODE_STEPS} steps long")
    success = data["success"]
    chosen = [e for e in range(len(ends)) if success[starts[e] : ends[e]].any()][:num_episodes]
    if len(chosen) < num_episodes:
        fail(f"--preload-positives: {path!r} holds {len(chosen)} successful episodes, --num-preload asks for {num_episodes}")
    episodes = []
    for e in chosen:
        sl = slice(starts[e], ends[e])
        ep = {k: data[k][sl] for k in ("obs", "actions", "next_obs", "success")}
        if "emb" in data and vlm is not None:
            ep["emb"], ep["reset_emb"] = data["emb"][sl], data["reset_emb"][e]
        episodes.append(ep)
    return {"meta": meta, "episodes": episodes}


def check_preload_fits(preload: dict, buffer_size: int) -> None:
    n = sum(len(ep["success"]) for ep in preload["episodes"])
    if n > buffer_size:
        fail(f"--preload-positives: {n} transitions do not fit in --buffer-size {buffer_size}")


# TRY NOT TO MODIFY: metrics (paper Section V-C) and run records
def running_average_success(successes: list, w: int) -> list:
    """RAS(e; w) for every episode e: mean of z_i over the last w episodes, clipped at the first episode."""
    z = np.asarray(successes, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(z)])
    e = np.arange(1, len(z) + 1)
    lo = np.maximum(e - w, 0)
    return list((c[e] - c[lo]) / (e - lo))


def ras_at_budget(end_steps: list, successes: list, budget: int, w: int) -> Optional[float]:
    """RAS at the episode whose end step is closest to the budget (the earlier one on a tie)."""
    if not successes:
        return None
    e = int(np.argmin(np.abs(np.asarray(end_steps) - budget)))
    return running_average_success(successes, w)[e]


def time_to_first_success(successes: list) -> Optional[int]:
    """TTFS: 1-based index of the first successful episode, or None."""
    return next((i + 1 for i, z in enumerate(successes) if z), None)


class EpisodeLog:
    """`episodes.csv`, one row per finished episode, appended and flushed as it ends (a crash keeps every row)."""

    def __init__(self, path: Path, fields: list):
        self.fields = fields
        self.file = open(path, "w", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=fields)
        self.writer.writeheader()
        self.end_steps, self.successes = [], []

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()
        self.end_steps.append(row["global_step"])
        self.successes.append(int(row["success"]))

    def close(self) -> None:
        self.file.close()


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "project": PROJECT_VERSION}
    for pkg in ("metaworld", "mujoco", "gymnasium", "open_clip_torch", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    out.update(torch=torch.__version__, cuda=torch.version.cuda)  # "+cu130" tells a CUDA build from a CPU one
    return out


def git_commit() -> Optional[str]:
    """HEAD of the checkout the script lives in, with "-dirty" when it has uncommitted changes."""
    try:
        here = Path(__file__).resolve().parent
        git = lambda *cmd: subprocess.run(["git", *cmd], cwd=here, capture_output=True, text=True, timeout=5).stdout  # noqa: E731
        commit = git("rev-parse", "HEAD").strip()
        return (commit + ("-dirty" if git("status", "--porcelain", "--untracked-files=no").strip() else "")) or None
    except Exception:
        return None


def write_summary(run_dir: Path, args, log: EpisodeLog, sps: float, extra: dict) -> dict:
    summary = {
        "args": asdict(args),
        "episodes": len(log.successes),
        "ras_at_budget": ras_at_budget(log.end_steps, log.successes, args.total_timesteps, args.ras_window),
        "ras_window": args.ras_window,
        "ttfs": time_to_first_success(log.successes),
        "sps": sps,
        "versions": package_versions(),
        "git_commit": git_commit(),
        **extra,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def seed_everything(seed: int, torch_deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = torch_deterministic


EPISODE_FIELDS = ["global_step", "episode", "success", "first_success_step", "episodic_return", "wall_time"]


def main(args: Args) -> dict:
    check_common_args(args)
    preload = None
    if args.preload_positives:  # read and check before any heavy work
        preload = load_positives(args.preload_positives, args.task, args.seed, args.num_preload)
        check_preload_fits(preload, args.buffer_size)
    run_name = f"{args.task}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = Path(args.output_dir) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)

    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            save_code=True,
        )
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir))
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
    )

    # TRY NOT TO MODIFY: seeding
    seed_everything(args.seed, args.torch_deterministic)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    env = make_env(args.task, args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = SAC(obs_dim, act_dim, args, device)  # before any renderer: see FrameRenderer
    render = FrameRenderer(env, "fast") if args.capture_video else None
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)
    if preload is not None:
        for ep in preload["episodes"]:
            for t in range(len(ep["success"])):
                rb.add(ep["obs"][t], ep["actions"][t], float(ep["success"][t]) - 1.0, ep["next_obs"][t], False)
        print(f"preloaded {len(preload['episodes'])} successful episodes ({len(rb)} transitions) into the replay buffer")

    log = EpisodeLog(run_dir / "episodes.csv", EPISODE_FIELDS)
    start_time = time.time()
    episode, ep_return, ep_first_success, frames = 0, 0.0, None, []

    # TRY NOT TO MODIFY: start the game
    obs, _ = env.reset()
    if render is not None:
        render.after_reset()
    for global_step in range(args.total_timesteps):
        # ALGO LOGIC: put action logic here
        if global_step < args.learning_starts:
            action = env.action_space.sample()
        else:
            action = agent.act(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0].cpu().numpy()

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, _, terminated, truncated, info = env.step(action)
        success = float(info["success"])
        r_task = success - 1.0  # FuRL: sparse reward in {-1, 0}; MetaWorld's dense reward is never used
        rb.add(obs, action, r_task, next_obs, terminated)  # done = terminated only: truncation bootstraps
        ep_return += r_task
        ep_len = env.unwrapped.curr_path_length
        if success and ep_first_success is None:
            ep_first_success = ep_len
        if render is not None and episode % args.video_interval == 0:
            frames.append(render())
        obs = next_obs

        if terminated or truncated:
            row = {
                "global_step": global_step + 1,
                "episode": episode + 1,
                "success": int(ep_first_success is not None),  # success at any step (authors' code)
                "first_success_step": ep_first_success if ep_first_success is not None else "",
                "episodic_return": round(ep_return, 4),
                "wall_time": round(time.time() - start_time, 2),
            }
            log.write(row)
            ras = running_average_success(log.successes, args.ras_window)[-1]
            ttfs = time_to_first_success(log.successes)
            print(f"global_step={global_step + 1}, episode={episode + 1}, success={row['success']}, ras={ras:.3f}")
            writer.add_scalar("charts/episodic_success", row["success"], global_step + 1)
            writer.add_scalar("charts/episodic_return", ep_return, global_step + 1)
            writer.add_scalar("charts/ras", ras, global_step + 1)
            if ttfs is not None:
                writer.add_scalar("charts/ttfs", ttfs, global_step + 1)
            if frames:
                save_gif(frames, run_dir / "videos" / f"episode_{episode + 1}.gif")
            episode, ep_return, ep_first_success, frames = episode + 1, 0.0, None, []
            obs, _ = env.reset()
            if render is not None:
                render.after_reset()

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            idx = rb.sample_idx(args.batch_size)
            losses = agent.update(rb.obs[idx], rb.actions[idx], rb.r_task[idx], rb.next_obs[idx], rb.dones[idx])

            if (global_step + 1) % args.log_every == 0:  # the only host syncs of the training loop
                for name, value in losses.items():
                    writer.add_scalar(f"losses/{name}", value.item(), global_step + 1)
        if (global_step + 1) % args.log_every == 0:
            sps = int((global_step + 1) / (time.time() - start_time))
            print("SPS:", sps)
            writer.add_scalar("charts/SPS", sps, global_step + 1)

    sps = args.total_timesteps / (time.time() - start_time)
    summary = write_summary(run_dir, args, log, sps, {"run_dir": str(run_dir)})
    log.close()
    writer.close()
    print(f"done: {run_dir} ras_at_budget={summary['ras_at_budget']} ttfs={summary['ttfs']} sps={sps:.1f}")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
