"""FuD-RL: FuRL's positional VLM reward r_P plus the directional reward r_D that scores what just changed.

"Rewarding Change Beyond State: Directional VLM Rewards for Sample-Efficient Robot RL", Table III; the
parent of ablations/. `diff sac_furl.py sac_fudrl.py` is the directional stream (Algorithm 1's blue lines).
Run:   python sac_fudrl.py --task door-open --lam 80 --seed 0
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

    # VLM reward arguments
    vlm: str = "liv"
    """VLM: `liv` (the paper's), `openclip:MODEL:PRETRAINED`, `random:tiny` or `random:RN50` (random weights)"""
    vlm_checkpoint: Optional[str] = None
    """local weights file (LIV's model.pt or an open_clip state dict), for machines without internet"""
    render_quality: str = "default"
    """`default` (MetaWorld's MSAA, shadows, reflections: faithful) or `fast` (none of them: for CPUs)"""
    rho: float = 0.05
    """weight of the VLM reward: r = r_task + rho * (r_P + lam * r_D) (paper: 0.05)"""
    lam: float = 80.0
    """lambda, weight of the directional reward r_D against r_P (paper: 30, 80, 150; best 80)"""
    k: int = 5
    """offset of the change Delta s_t = s_t - s_{t-k}, kept inside the episode (paper: 5)"""
    rd_high_threshold: float = 0.5
    """directional diagnostic (Sec. V-F): steps with r_D above this count as high"""
    head_lr: float = 1e-4
    """learning rate of the reward heads (FuRL code)"""
    l2_margin: float = 0.2
    """Eq. 3: pair (i, j) is ranked when ||s_i - s_g|| < ||s_j - s_g|| - l2_margin (authors' code)"""
    rank_margin: float = 0.1
    """delta of the ranking hinge in Eqs. 3 and 5 (FuRL code)"""
    lag_gap: int = 10
    """Eq. 5: a positive is ranked above the same episode's frame `lag_gap` steps earlier (FuRL code)"""
    ranking_buffer_size: int = 20_000
    """frames in each of the positive and negative ring buffers (FuRL code)"""
    relay: bool = True
    """relay exploration (FuRL) until `relay_off_positives` positive frames are stored"""
    relay_off_positives: int = 2_500
    """positive frames stored at which relay exploration is switched off for good"""
    relay_noise: float = 0.2
    """std of the Gaussian noise on the relay agent's actions"""
    save_positives: Optional[str] = None
    """write every successful episode of this run to this positives file (rewritten after each one)"""
    stop_after_successes: Optional[int] = None
    """end the run after this many successful episodes (the paper's Stage 1 runs: 50)"""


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


def check_vlm_args(args) -> None:
    kind, _, rest = args.vlm.partition(":")
    if not (args.vlm == "liv" or args.vlm in RANDOM_VLMS or (kind == "openclip" and rest)):
        fail(f"unknown --vlm {args.vlm!r}; use liv, openclip:MODEL:PRETRAINED, random:tiny or random:RN50")
    if args.vlm_checkpoint is not None and not Path(args.vlm_checkpoint).is_file():
        fail(f"--vlm-checkpoint: no such file {args.vlm_checkpoint!r}")
    if args.vlm_checkpoint is not None and kind == "random":
        fail("--vlm random:* builds random weights and takes no --vlm-checkpoint")
    if args.render_quality not in ("default", "fast"):
        fail(f"--render-quality must be default or fast, got {args.render_quality!r}")
    if args.rho < 0:
        fail(f"--rho must be >= 0, got {args.rho}")
    if args.lam < 0:
        fail(f"--lam must be >= 0, got {args.lam}")
    if args.k < 1:
        fail(f"--k must be >= 1, got {args.k}")
    if min(args.lag_gap, args.ranking_buffer_size, args.relay_off_positives) <= 0:
        fail("--lag-gap, --ranking-buffer-size and --relay-off-positives must be positive")
    if args.stop_after_successes is not None and args.stop_after_successes <= 0:
        fail(f"--stop-after-successes must be positive, got {args.stop_after_successes}")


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


# TRY NOT TO MODIFY: the VLM (frozen image and text encoders), loaded into open_clip
RANDOM_VLMS = ("random:tiny", "random:RN50")
LIV_REPO, LIV_FILE = "jasonyma/LIV", "model.pt"


class VLM:
    """s = phi_I(o) and g = phi_L(l): raw (unnormalised) embeddings as FuRL uses them, under no_grad."""

    def __init__(self, model, tokenizer, vlm_id: str, device):
        cfg = model.visual.preprocess_cfg if hasattr(model.visual, "preprocess_cfg") else {}
        self.image_size = tuple(cfg.get("size", (224, 224)))
        self.mean = torch.tensor(cfg.get("mean", (0.48145466, 0.4578275, 0.40821073)), device=device).view(1, 3, 1, 1)
        self.std = torch.tensor(cfg.get("std", (0.26862954, 0.26130258, 0.27577711)), device=device).view(1, 3, 1, 1)
        self.dtype = torch.float16 if device.type == "cuda" else torch.float32  # half precision on GPU
        self.model = model.to(device=device, dtype=self.dtype).eval().requires_grad_(False)
        self.tokenizer, self.id, self.device = tokenizer, vlm_id, device
        self.dim = int(self.encode_texts(["a robot arm"]).shape[-1])

    @torch.no_grad()
    def encode_images(self, frames: np.ndarray) -> torch.Tensor:
        """(N, 192, 192, 3) uint8 RGB frames -> (N, d) float32: CLIP's resize to 224 (bicubic), crop, mean/std."""
        x = torch.as_tensor(frames, device=self.device).permute(0, 3, 1, 2).float() / 255
        x = F.interpolate(x, size=self.image_size, mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
        return self.model.encode_image(((x - self.mean) / self.std).to(self.dtype)).float()

    @torch.no_grad()
    def encode_texts(self, texts: list) -> torch.Tensor:
        return self.model.encode_text(self.tokenizer(texts).to(self.device)).float()


def tiny_clip():
    """A small CLIP (ResNet image tower, 1-layer text transformer, 64-d embeddings) for tests and smoke runs."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    vision = CLIPVisionCfg(layers=(1, 1, 1, 1), width=8, image_size=224)
    text = CLIPTextCfg(context_length=77, vocab_size=49408, width=64, heads=1, layers=1)
    return CLIP(embed_dim=64, vision_cfg=vision, text_cfg=text, quick_gelu=True)


def clip_state_dict(checkpoint: dict) -> dict:
    """The CLIP weights of LIV's model.pt ({"liv": DataParallel state dict, CLIP under `module.model.`}) or of a
    plain OpenAI-layout / open_clip state dict, with the wrapper prefixes and non-CLIP keys removed."""
    sd = checkpoint.get("liv", checkpoint.get("state_dict", checkpoint))
    sd = {k[len("module.") :] if k.startswith("module.") else k: v for k, v in sd.items()}
    if any(k.startswith("model.") for k in sd):  # LIV wraps CLIP as `.model`; its other keys are not CLIP's
        sd = {k[len("model.") :]: v for k, v in sd.items() if k.startswith("model.")}
    for key in ("input_resolution", "context_length", "vocab_size"):  # metadata in OpenAI's JIT archives
        sd.pop(key, None)
    return sd


def clip_from_openai_state_dict(sd: dict):
    """Build open_clip's CLIP (QuickGELU, as OpenAI's) with the architecture read off an OpenAI-layout state dict,
    and load the weights strictly. For LIV this is RN50: the same 489 keys as `RN50-quickgelu`."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

    if "visual.proj" in sd:  # ViT image tower
        width = sd["visual.conv1.weight"].shape[0]
        layers = len({k.split(".")[3] for k in sd if k.startswith("visual.transformer.resblocks.")})
        patch = sd["visual.conv1.weight"].shape[-1]
        grid = round((sd["visual.positional_embedding"].shape[0] - 1) ** 0.5)
        vision = CLIPVisionCfg(layers=layers, width=width, patch_size=patch, image_size=patch * grid)
    else:  # ModifiedResNet image tower (RN50 and friends)
        layers = tuple(len({k.split(".")[2] for k in sd if k.startswith(f"visual.layer{b}.")}) for b in (1, 2, 3, 4))
        width = sd["visual.layer1.0.conv1.weight"].shape[0]
        grid = round((sd["visual.attnpool.positional_embedding"].shape[0] - 1) ** 0.5)
        vision = CLIPVisionCfg(layers=layers, width=width, image_size=grid * 32)
    text_width = sd["ln_final.weight"].shape[0]
    text = CLIPTextCfg(
        context_length=sd["positional_embedding"].shape[0],
        vocab_size=sd["token_embedding.weight"].shape[0],
        width=text_width,
        heads=text_width // 64,
        layers=len({k.split(".")[2] for k in sd if k.startswith("transformer.resblocks.")}),
    )
    model = CLIP(embed_dim=sd["text_projection"].shape[1], vision_cfg=vision, text_cfg=text, quick_gelu=True)
    model.load_state_dict(sd, strict=True)
    return model


def read_checkpoint(path: str) -> dict:
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"--vlm-checkpoint: cannot read {path!r} as a torch checkpoint ({type(e).__name__})")
    if not isinstance(checkpoint, dict):
        fail(f"--vlm-checkpoint: {path!r} holds a {type(checkpoint).__name__}, not a state dict")
    return checkpoint


def load_clip_weights(path: str, build):
    """`build(state_dict)` -> model with the weights loaded strictly; any mismatch is one clear error."""
    sd = clip_state_dict(read_checkpoint(path))
    try:
        return build(sd)
    except (KeyError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        fail(f"--vlm-checkpoint: {path!r} does not hold the CLIP weights this --vlm needs ({type(e).__name__}: {first[:200]})")


def hub_reachable(timeout: float = 3.0) -> bool:
    """One quick TCP connect, so that an offline machine gets our message in seconds, not the hub's retries."""
    import socket
    from urllib.parse import urlparse

    if os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false", "False"):
        return False
    url = urlparse(os.environ.get("HF_ENDPOINT", "https://huggingface.co"))
    try:
        socket.create_connection((url.hostname, url.port or 443), timeout=timeout).close()
        return True
    except OSError:
        return False


def download_liv() -> str:
    """LIV's model.pt through huggingface_hub's cache (downloaded once)."""
    from huggingface_hub import hf_hub_download

    try:
        return hf_hub_download(LIV_REPO, LIV_FILE, local_files_only=True)
    except Exception:
        pass
    no_weights = (
        f"cannot get the LIV weights ({LIV_REPO}, {LIV_FILE}) from Hugging Face{{}}. Either download them on a machine "
        f"with internet (`huggingface-cli download {LIV_REPO} {LIV_FILE}`), copy the file here and pass "
        "--vlm-checkpoint PATH, or run an offline demo with --vlm random:tiny (random weights: meaningless reward)"
    )
    if not hub_reachable():
        fail(no_weights.format(": the hub is not reachable from this machine"))
    try:
        return hf_hub_download(LIV_REPO, LIV_FILE)
    except Exception as e:
        fail(no_weights.format(f" ({type(e).__name__})"))


def load_vlm(name: str, checkpoint: Optional[str], seed: int, device) -> VLM:
    """`liv`, `openclip:MODEL:PRETRAINED`, `random:tiny` or `random:RN50`; `checkpoint` replaces any download."""
    import open_clip

    kind, _, rest = name.partition(":")
    tokenizer = open_clip.tokenize  # CLIP's BPE tokenizer, as LIV's
    if kind == "random":
        with torch.random.fork_rng(devices=[]):  # the same seed gives the same random VLM in every run
            torch.manual_seed(seed)
            model = tiny_clip() if rest == "tiny" else open_clip.create_model("RN50-quickgelu", pretrained=None)
        print("=" * 100)
        print(f"WARNING: --vlm {name} has RANDOM WEIGHTS: the VLM reward is meaningless (tests, timing, demos only).")
        print("=" * 100)
    elif kind == "liv":
        model = load_clip_weights(checkpoint or download_liv(), clip_from_openai_state_dict)
    else:
        model_name, _, pretrained = rest.partition(":")
        if checkpoint is not None:
            model = open_clip.create_model(model_name, pretrained=None)
            load_clip_weights(checkpoint, lambda sd: model.load_state_dict(sd, strict=True))
        else:
            if not hub_reachable():
                fail(
                    f"cannot download open_clip weights {model_name}:{pretrained}: no network. Pass "
                    "--vlm-checkpoint PATH (an open_clip state dict), or --vlm random:tiny for an offline demo"
                )
            model = open_clip.create_model(model_name, pretrained=pretrained or None)
        tokenizer = open_clip.get_tokenizer(model_name)
    return VLM(model, tokenizer, name, device)


def expert_policy(task: str):
    import metaworld.policies

    return getattr(metaworld.policies, "Sawyer" + task.title().replace("-", "") + "V3Policy")()


def goal_frame(env, render: "FrameRenderer", task: str) -> np.ndarray:
    """o_g: the first successful frame of MetaWorld's scripted expert in the training env itself (same seed).

    The expert reads the goal from the observation, so it gets the goal-visible observation; the agent never does.
    """
    import warnings

    policy = expert_policy(task)
    obs, _ = env.reset()
    render.after_reset()
    for _ in range(MAX_EPISODE_STEPS):
        obs_with_goal = obs.copy()
        obs_with_goal[-3:] = env.unwrapped._get_pos_goal()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the experts warn about their own gains
            action = np.clip(policy.get_action(obs_with_goal), -1.0, 1.0)
        obs, _, _, _, info = env.step(action)
        if info["success"]:
            return render()
    fail(f"the scripted expert of {task} did not succeed within {MAX_EPISODE_STEPS} steps: no goal image o_g")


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


# ALGO LOGIC: reward heads, their ranking losses and buffers
class Head(nn.Module):
    """FuRL's projection head: Linear(d_in, 256) -> ReLU -> Linear(256, 64), no normalisation layers."""

    def __init__(self, d_in: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, 256), nn.ReLU(), nn.Linear(256, 64))

    def forward(self, x):
        return self.net(x)


class RewardHeads(nn.Module):
    """One stream: image head f_I and text head f_L; reward = cos(f_I(image side), f_L(text side))."""

    def __init__(self, d_image: int, d_text: int):
        super().__init__()
        self.f_I, self.f_L = Head(d_image), Head(d_text)

    def forward(self, x, text):
        return F.cosine_similarity(self.f_I(x), self.f_L(text), dim=-1)


def positional_loss_stage1(r_P, dist_to_goal, l2_margin: float, delta: float):
    """Eq. 3 on a replay batch: every ordered pair (i, j) with ||s_i - s_g|| - ||s_j - s_g|| < -l2_margin is ranked,
    relu(delta - (r_P(s_i) - r_P(s_j))), summed over j and averaged over i."""
    mask = (dist_to_goal[:, None] - dist_to_goal[None, :]) < -l2_margin
    hinge = F.relu(delta - (r_P[:, None] - r_P[None, :]))
    return (mask * hinge).sum(1).mean()


def positional_loss_stage2(r_pos, r_lag, has_lag, r_neg, delta: float):
    """Eq. 5: positives above negatives, and above their own episode's frame `lag_gap` steps earlier.

    l_delta(s^p, s^n) = max(0, r_P(s^n) - r_P(s^p) + delta), averaged over the triples (p, p - gap, n); the lag term
    over the positives that have a lag frame, the negative term left out while no negative is stored."""
    lag_term = (F.relu(r_lag - r_pos + delta) * has_lag).sum() / has_lag.sum().clamp(min=1)
    neg_term = F.relu(r_neg - r_pos + delta).mean() if r_neg is not None else torch.zeros_like(lag_term)
    return neg_term + lag_term


def directional_input(s, delta):
    """x_t = norm(s_t) (+) norm(Delta s_t) (Sec. IV-A); F.normalize keeps a zero change at zero, never NaN."""
    return torch.cat([F.normalize(s, dim=-1), F.normalize(delta, dim=-1)], dim=-1)


def directional_loss_negative(r_D, s, s_k, s_g, d):
    """Eq. 4: mean(r_D(s (+) norm(s - s_{t-k})) - r_D(s (+) norm(s_g - s))): at the same s, the goal-ward proxy must
    outscore the observed (unsuccessful) change. Raw differences, no hinge (paper and authors' code)."""
    observed, goalward = r_D(torch.cat([directional_input(s, s - s_k), directional_input(s, s_g - s)]), d).chunk(2)
    return (observed - goalward).mean()  # (one batched call of the heads for both terms)


def directional_loss_positive(r_D, s, s_k, d):
    """Eq. 7: mean(r_D(s (+) norm(s_{t-k} - s)) - r_D(s (+) norm(s - s_{t-k}))): on a positive, the reverse of the
    observed change must score lower than the change itself. Raw differences, no hinge."""
    reverse, observed = r_D(torch.cat([directional_input(s, s_k - s), directional_input(s, s - s_k)]), d).chunk(2)
    return (reverse - observed).mean()


def episode_positive_end(success: np.ndarray) -> Optional[int]:
    """FuRL's episode-end rule. None: no successful step, every frame is a negative. Otherwise `end`: the frames of
    transitions [0, end) (start, up to and through the run of successes that begins at the first success) are
    positives and the rest of the episode is dropped."""
    if not success.any():
        return None
    end = int(np.argmax(success))
    while end < len(success) and success[end]:
        end += 1
    return end


class RankingBuffer:
    """A ring of frames for the Stage-2 ranking (FuRL: 20,000 positives and 20,000 negatives), on the device."""

    def __init__(self, size: int, fields: dict, device):
        self.size, self.ptr, self.count, self.device = size, 0, 0, device
        self.data = {name: torch.zeros((size, *shape), dtype=dtype, device=device) for name, (shape, dtype) in fields.items()}

    def __len__(self) -> int:
        return min(self.count, self.size)

    def add(self, **batch) -> None:
        n = len(next(iter(batch.values())))
        keep = min(n, self.size)  # of a batch longer than the ring, only its last `size` frames survive
        idx = (self.ptr + n - keep + torch.arange(keep, device=self.device)) % self.size
        for name, value in batch.items():
            self.data[name][idx] = value[n - keep :].to(self.data[name].dtype)
        self.ptr, self.count = (self.ptr + n) % self.size, self.count + n

    def sample(self, batch_size: int) -> dict:
        idx = torch.randint(0, len(self), (batch_size,), device=self.device)
        return {name: value[idx] for name, value in self.data.items()}


class EmbeddingReplayBuffer(ReplayBuffer):
    """The replay buffer plus, per transition, e(o_{t+1}) in float16 and ||e(o_{t+1}) - s_g|| taken at collection."""

    def __init__(self, size: int, obs_dim: int, act_dim: int, emb_dim: int, device, k: int):
        super().__init__(size, obs_dim, act_dim, device)
        self.emb = torch.zeros(size, emb_dim, dtype=torch.float16, device=device)
        self.dist_to_goal = torch.zeros(size, device=device)
        # s_{t-k} is found, not copied: a row of `emb`, or (-1 - j) for row j of the reset frames o_0
        self.k, self.emb_k_row = k, torch.zeros(size, dtype=torch.int32, device=device)
        self.reset_emb = torch.zeros(size // MAX_EPISODE_STEPS + 2, emb_dim, dtype=torch.float16, device=device)
        self.reset_ptr = 0

    def add_frame(self, i: int, emb, dist_to_goal) -> None:
        self.emb[i] = emb
        self.dist_to_goal[i] = dist_to_goal

    def add_reset(self, emb) -> int:
        j, self.reset_ptr = self.reset_ptr, (self.reset_ptr + 1) % len(self.reset_emb)
        self.reset_emb[j] = emb
        return -1 - j

    def emb_k(self, idx):
        """s_{t-k} of the sampled transitions, from the replay rows or the reset frames."""
        row = self.emb_k_row[idx]
        from_reset = (row < 0)[:, None]
        return torch.where(from_reset, self.reset_emb[(-1 - row).clamp(min=0)], self.emb[row.clamp(min=0)])

    def sample_idx(self, batch_size: int) -> torch.Tensor:
        if not self.full:
            return super().sample_idx(batch_size)
        # once the ring wraps, the k oldest rows may point at overwritten frames: they are not sampled
        return (self.ptr + self.k + torch.randint(0, self.size - self.k, (batch_size,), device=self.device)) % self.size


class EpisodeFrames:
    """Everything of the running episode that its end needs: frame embeddings (row 0 = reset frame o_0, row t+1 =
    frame after step t), replay rows, successes, per-step rewards for the log, and the raw transitions."""

    def __init__(self, emb_dim: int, device):
        self.emb = torch.zeros(MAX_EPISODE_STEPS + 1, emb_dim, device=device)
        self.r_P = torch.zeros(MAX_EPISODE_STEPS, device=device)
        self.r_D = torch.zeros(MAX_EPISODE_STEPS, device=device)
        self.reset(None)

    def reset(self, reset_emb, reset_row: Optional[int] = None) -> None:
        self.t, self.rows, self.success, self.transitions = 0, [], [], []
        self.reset_row = reset_row
        if reset_emb is not None:
            self.emb[0] = reset_emb

    def add(self, row: int, emb, success: bool, r_P, transition=None) -> None:
        self.emb[self.t + 1] = emb
        self.r_P[self.t] = r_P
        self.rows.append(row)
        self.success.append(success)
        if transition is not None:
            self.transitions.append(transition)
        self.t += 1

    def frame_row(self, j: int) -> int:
        """Where frame j of this episode (0 = o_0) sits in the replay buffer."""
        return self.reset_row if j == 0 else self.rows[j - 1]


def add_episode_to_ranking_buffers(
    ep: EpisodeFrames, positives: RankingBuffer, negatives: RankingBuffer, lag_gap: int, k: int
):
    """Fill the ranking buffers at episode end (FuRL's rule); lag pairs come from the episode itself, not from
    an index modulo the buffer size."""
    T = ep.t
    end = episode_positive_end(np.asarray(ep.success, dtype=bool))
    frames = ep.emb[1 : T + 1]  # frame of transition t sits in row t + 1
    frames_k = ep.emb[(torch.arange(T, device=frames.device) + 1 - k).clamp(min=0)]  # s_{t-k}, inside the episode
    if end is None:
        negatives.add(emb=frames, emb_k=frames_k)
        return
    t = torch.arange(end, device=frames.device)
    has_lag = t >= lag_gap
    lag = frames[(t - lag_gap).clamp(min=0)]
    positives.add(emb=frames[:end], lag=lag, has_lag=has_lag, emb_k=frames_k[:end])


def ranking_buffers(args, emb_dim: int, device):
    f16 = torch.float16
    positives = RankingBuffer(
        args.ranking_buffer_size,
        {"emb": ((emb_dim,), f16), "lag": ((emb_dim,), f16), "has_lag": ((), torch.bool), "emb_k": ((emb_dim,), f16)},
        device,
    )
    negatives = RankingBuffer(args.ranking_buffer_size, {"emb": ((emb_dim,), f16), "emb_k": ((emb_dim,), f16)}, device)
    return positives, negatives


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


def check_positives_pipeline(meta: dict, args) -> None:
    """The embeddings of a positives file are only comparable when its frames went through the same pipeline."""
    image = meta.get("image", {})
    for key, want in image_pipeline(args).items():
        if key == "render_quality" and image.get(key) != want:
            print(f"warning: positives file rendered with quality {image.get(key)!r}, this run uses {want!r}")
        elif image.get(key) != want:
            fail(f"--preload-positives: file made with image {key} {image.get(key)!r}, this run has {want!r}")


def image_pipeline(args) -> dict:
    return {
        "camera": "corner2",
        "render_size": FrameRenderer.size,
        "crop": list(FrameRenderer.crop),
        "flip": "vertical",
        "render_quality": args.render_quality,
    }


class PositivesWriter:
    """`--save-positives`: every successful episode of the run, the file rewritten atomically after each one."""

    def __init__(self, path: str, meta: dict):
        self.path, self.meta, self.episodes = Path(path), meta, []
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def add(self, ep: EpisodeFrames) -> None:
        obs, actions, next_obs, success = (np.asarray(x) for x in zip(*ep.transitions))
        frames = ep.emb[: ep.t + 1].to(torch.float16).cpu().numpy()
        self.episodes.append((obs, actions, next_obs, success.astype(bool), frames[1:], frames[0]))
        cat = lambda k: np.concatenate([e[k] for e in self.episodes])  # noqa: E731
        meta = dict(self.meta, num_episodes=len(self.episodes))
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(
                f,
                meta=np.array(json.dumps(meta)),
                obs=cat(0).astype(np.float32),
                actions=cat(1).astype(np.float32),
                next_obs=cat(2).astype(np.float32),
                success=cat(3),
                emb=cat(4),
                reset_emb=np.stack([e[5] for e in self.episodes]),
                episode_ends=np.cumsum([len(e[3]) for e in self.episodes]).astype(np.int64),
            )
        os.replace(tmp, self.path)


def write_trace(path: Path, columns: dict) -> None:
    """Per-step rewards of one episode (Fig. 6), as a small CSV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", *columns])
        for t, values in enumerate(zip(*columns.values())):
            w.writerow([t + 1, *(round(float(v), 6) for v in values)])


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


EPISODE_FIELDS = [
    "global_step", "episode", "success", "first_success_step", "episodic_return",
    "r_P_mean", "r_D_mean", "r_D_high_count", "r_D_high_frac", "stage", "relay", "wall_time",
]  # fmt: skip
RELAY_FREQS = (50, 100, 150, 200)  # FuRL: relay block length drawn per episode


def relay_acts(t: int, relay_freq: int, episode: int) -> bool:
    """Relay exploration: control alternates between the two agents in blocks of relay_freq steps, the VLM agent
    starting even episodes and the relay agent odd ones."""
    return (t // relay_freq + episode) % 2 == 1


def main(args: Args) -> dict:
    check_common_args(args)
    check_vlm_args(args)
    preload = None
    if args.preload_positives:  # read and check before any heavy work
        preload = load_positives(args.preload_positives, args.task, args.seed, args.num_preload, vlm=args.vlm)
        check_positives_pipeline(preload["meta"], args)
        check_preload_fits(preload, args.buffer_size)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    vlm = load_vlm(args.vlm, args.vlm_checkpoint, args.seed, device)  # no weights: one clear error, in seconds
    if preload is not None and preload["meta"].get("emb_dim") != vlm.dim:
        fail(f"--preload-positives: embeddings of dim {preload['meta'].get('emb_dim')}, --vlm {args.vlm} gives {vlm.dim}")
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

    env = make_env(args.task, args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    # ALGO LOGIC: Algorithm 1's Init: the heads, the agents, s_g = phi_I(o_g), g = phi_L(l_g)
    pos_heads = RewardHeads(vlm.dim, vlm.dim).to(device)  # f^P_I, f^P_L
    dir_heads = RewardHeads(2 * vlm.dim, vlm.dim).to(device)  # f^D_I on x_t = norm(s_t) (+) norm(Delta s_t), f^D_L on d
    head_params = [*pos_heads.parameters(), *dir_heads.parameters()]
    head_optimizer = torch.optim.Adam(head_params, lr=args.head_lr, fused=True)
    agent = SAC(obs_dim, act_dim, args, device)  # the VLM agent: evaluated and logged
    relay_agent = SAC(obs_dim, act_dim, args, device) if args.relay else None  # learns from r_task only
    render = FrameRenderer(env, args.render_quality)  # after the optimizers: see FrameRenderer
    goal_text, baseline_text = TASK_TEXTS[args.task]
    s_g = vlm.encode_images(goal_frame(env, render, args.task)[None])  # (1, d)
    g = vlm.encode_texts([goal_text])  # (1, d)
    d = g - vlm.encode_texts([baseline_text])  # Eq. 1: d = g - b, the desired change on the text side
    rb = EmbeddingReplayBuffer(args.buffer_size, obs_dim, act_dim, vlm.dim, device, args.k)
    positives, negatives = ranking_buffers(args, vlm.dim, device)
    ep = EpisodeFrames(vlm.dim, device)
    saver = None
    if args.save_positives:
        meta = {"format": POSITIVES_FORMAT, "task": args.task, "seed": args.seed, "vlm": args.vlm,
                "emb_dim": vlm.dim, "image": image_pipeline(args), "project_version": PROJECT_VERSION}  # fmt: skip
        saver = PositivesWriter(args.save_positives, meta)
    if preload is not None:
        for e in preload["episodes"]:
            emb = torch.as_tensor(e["emb"], device=device).float()
            reset_emb = torch.as_tensor(e["reset_emb"], device=device).float()
            ep.reset(reset_emb, rb.add_reset(reset_emb))
            for t in range(len(e["success"])):
                i = rb.add(e["obs"][t], e["actions"][t], float(e["success"][t]) - 1.0, e["next_obs"][t], False)
                rb.add_frame(i, emb[t], torch.linalg.vector_norm(emb[t] - s_g[0]))
                rb.emb_k_row[i] = ep.frame_row(max(0, t + 1 - args.k))
                ep.add(i, emb[t], bool(e["success"][t]), 0.0)
            add_episode_to_ranking_buffers(ep, positives, negatives, args.lag_gap, args.k)
        print(f"preloaded {len(preload['episodes'])} successful episodes ({len(rb)} transitions, "
              f"{len(positives)} positive frames) into the replay and positive buffers")  # fmt: skip
    stage = 2 if len(positives) > 0 else 1  # Stage 2 from the first stored positive on, for good
    relay_on = args.relay and len(positives) < args.relay_off_positives
    print(f"stage {stage}, relay {'on' if relay_on else 'off'}")

    log = EpisodeLog(run_dir / "episodes.csv", EPISODE_FIELDS)
    start_time = time.time()
    episode, ep_return, ep_first_success, frames, run_successes = 0, 0.0, None, [], 0
    relay_freq = random.choice(RELAY_FREQS)

    # TRY NOT TO MODIFY: start the game
    obs, _ = env.reset()
    render.after_reset()
    s_0 = vlm.encode_images(render()[None])[0]  # e(o_0)
    ep.reset(s_0, rb.add_reset(s_0))
    for global_step in range(args.total_timesteps):
        # ALGO LOGIC: put action logic here; relay exploration alternates the agents in blocks of relay_freq steps
        use_relay = relay_on and relay_acts(ep.t, relay_freq, episode)
        if global_step < args.learning_starts:
            action = env.action_space.sample()
        elif use_relay:
            a = relay_agent.act(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0]
            action = (a + args.relay_noise * torch.randn_like(a)).clamp(-1, 1).cpu().numpy()
        else:
            action = agent.act(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0].cpu().numpy()

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs, _, terminated, truncated, info = env.step(action)
        success = float(info["success"])
        r_task = success - 1.0  # FuRL: sparse reward in {-1, 0}; MetaWorld's dense reward is never used
        i = rb.add(obs, action, r_task, next_obs, terminated)  # done = terminated only: truncation bootstraps
        frame = render()
        s_next = vlm.encode_images(frame[None])[0]  # transition t carries s_{t+1} = e(o_{t+1})
        rb.add_frame(i, s_next, torch.linalg.vector_norm(s_next - s_g[0]))
        j_k = max(0, ep.t + 1 - args.k)  # frame index of s_{t-k}, kept inside the episode (o_0 for the first steps)
        rb.emb_k_row[i] = ep.frame_row(j_k)
        with torch.no_grad():
            r_P_now = pos_heads(s_next[None], g)[0]  # for the log only: SAC recomputes its rewards
            ep.r_D[ep.t] = dir_heads(directional_input(s_next, s_next - ep.emb[j_k])[None], d)[0]
        ep.add(i, s_next, bool(success), r_P_now, (obs, action, next_obs, success) if saver else None)
        ep_return += r_task
        if success and ep_first_success is None:
            ep_first_success = ep.t
        if args.capture_video and episode % args.video_interval == 0:
            frames.append(frame)
        obs = next_obs

        if terminated or truncated:
            r_P = ep.r_P[: ep.t].cpu().numpy()  # one host sync per episode
            r_D = ep.r_D[: ep.t].cpu().numpy()
            r_D_high = int((r_D > args.rd_high_threshold).sum())  # the directional diagnostic (Sec. V-F)
            row = {
                "global_step": global_step + 1,
                "episode": episode + 1,
                "success": int(ep_first_success is not None),  # success at any step (authors' code)
                "first_success_step": ep_first_success if ep_first_success is not None else "",
                "episodic_return": round(ep_return + args.rho * float(r_P.sum() + args.lam * r_D.sum()), 4),
                "r_P_mean": round(float(r_P.mean()), 6),
                "r_D_mean": round(float(r_D.mean()), 6),
                "r_D_high_count": r_D_high,
                "r_D_high_frac": round(r_D_high / len(r_D), 4),
                "stage": stage,
                "relay": int(relay_on),
                "wall_time": round(time.time() - start_time, 2),
            }
            log.write(row)
            write_trace(run_dir / "traces" / f"last_{'success' if row['success'] else 'failure'}.csv",
                        {"r_P": r_P, "r_D": r_D, "success": ep.success})  # fmt: skip
            # ALGO LOGIC: the episode's frames go to the positive or negative buffer
            add_episode_to_ranking_buffers(ep, positives, negatives, args.lag_gap, args.k)
            if row["success"] and saver is not None:
                saver.add(ep)
            stage = 2 if len(positives) > 0 else 1
            if relay_on and len(positives) >= args.relay_off_positives:
                relay_on = False
                print(f"relay exploration off for good: {len(positives)} positive frames stored")

            ras = running_average_success(log.successes, args.ras_window)[-1]
            ttfs = time_to_first_success(log.successes)
            print(f"global_step={global_step + 1}, episode={episode + 1}, success={row['success']}, ras={ras:.3f}, "
                  f"r_P={row['r_P_mean']:.3f}, r_D={row['r_D_mean']:.3f}, high r_D={r_D_high}, "
                  f"stage={row['stage']}, relay={row['relay']}")  # fmt: skip
            writer.add_scalar("charts/episodic_success", row["success"], global_step + 1)
            writer.add_scalar("charts/episodic_return", row["episodic_return"], global_step + 1)
            writer.add_scalar("charts/ras", ras, global_step + 1)
            if ttfs is not None:
                writer.add_scalar("charts/ttfs", ttfs, global_step + 1)
            writer.add_scalar("charts/stage", row["stage"], global_step + 1)
            writer.add_scalar("charts/relay", row["relay"], global_step + 1)
            writer.add_scalar("rewards/r_P_mean", row["r_P_mean"], global_step + 1)
            writer.add_scalar("rewards/r_D_mean", row["r_D_mean"], global_step + 1)
            writer.add_scalar("rewards/r_D_high_count", r_D_high, global_step + 1)
            writer.add_scalar("rewards/r_D_high_frac", row["r_D_high_frac"], global_step + 1)
            if frames:
                save_gif(frames, run_dir / "videos" / f"episode_{episode + 1}.gif")
            run_successes += row["success"]
            if args.stop_after_successes is not None and run_successes >= args.stop_after_successes:
                print(f"stopping: {run_successes} successful episodes (--stop-after-successes)")
                break
            episode, ep_return, ep_first_success, frames = episode + 1, 0.0, None, []
            relay_freq = random.choice(RELAY_FREQS)
            obs, _ = env.reset()
            render.after_reset()
            s_0 = vlm.encode_images(render()[None])[0]
            ep.reset(s_0, rb.add_reset(s_0))

        # ALGO LOGIC: training.
        if global_step >= args.learning_starts:
            idx = rb.sample_idx(args.batch_size)
            emb = rb.emb[idx].float()
            emb_k = rb.emb_k(idx).float()  # s_{t-k}
            # one head update per env step: the losses of the current stage
            if stage == 1:  # Eq. 3 on the replay batch
                head_loss_P = positional_loss_stage1(pos_heads(emb, g), rb.dist_to_goal[idx], args.l2_margin, args.rank_margin)
                head_loss_D = directional_loss_negative(dir_heads, emb, emb_k, s_g, d)  # Eq. 4 on the same batch
            else:  # Eq. 5 on (positive, its lag frame, negative) triples
                p = positives.sample(args.batch_size)
                n = negatives.sample(args.batch_size) if len(negatives) > 0 else None
                r_neg = pos_heads(n["emb"].float(), g) if n is not None else None
                head_loss_P = positional_loss_stage2(
                    pos_heads(p["emb"].float(), g), pos_heads(p["lag"].float(), g), p["has_lag"], r_neg, args.rank_margin
                )
                head_loss_D = directional_loss_positive(dir_heads, p["emb"].float(), p["emb_k"].float(), d)  # Eq. 7
                if n is not None:  # Eq. 4 on the negatives
                    head_loss_D = head_loss_D + directional_loss_negative(dir_heads, n["emb"].float(), n["emb_k"].float(), s_g, d)
            head_loss = head_loss_P + head_loss_D  # L = L^P + L^D
            head_optimizer.zero_grad()
            head_loss.backward()
            head_optimizer.step()

            # the SAC reward, recomputed from the stored embeddings with the current heads
            with torch.no_grad():
                r_P = pos_heads(emb, g)
                r_D = dir_heads(directional_input(emb, emb - emb_k), d)  # Eqs. 2 and 8
                rewards = rb.r_task[idx] + args.rho * (r_P + args.lam * r_D)
            losses = agent.update(rb.obs[idx], rb.actions[idx], rewards, rb.next_obs[idx], rb.dones[idx])
            if relay_on:  # the relay agent: same batch, task reward only
                relay_agent.update(rb.obs[idx], rb.actions[idx], rb.r_task[idx], rb.next_obs[idx], rb.dones[idx])

            if (global_step + 1) % args.log_every == 0:  # the only host syncs of the training loop
                losses.update({f"head_positional_stage{stage}": head_loss_P.detach(), "r_P_batch_mean": r_P.mean()})
                losses.update({f"head_directional_stage{stage}": head_loss_D.detach(), "r_D_batch_mean": r_D.mean()})
                for name, value in losses.items():
                    writer.add_scalar(f"losses/{name}", value.item(), global_step + 1)
        if (global_step + 1) % args.log_every == 0:
            sps = int((global_step + 1) / (time.time() - start_time))
            print("SPS:", sps)
            writer.add_scalar("charts/SPS", sps, global_step + 1)

    sps = (global_step + 1) / (time.time() - start_time)
    summary = write_summary(run_dir, args, log, sps, {"run_dir": str(run_dir), "vlm_dim": vlm.dim,
                            "positive_frames": len(positives), "negative_frames": len(negatives)})  # fmt: skip
    log.close()
    writer.close()
    print(f"done: {run_dir} ras_at_budget={summary['ras_at_budget']} ttfs={summary['ttfs']} sps={sps:.1f}")
    return summary


if __name__ == "__main__":
    main(tyro.cli(Args))
