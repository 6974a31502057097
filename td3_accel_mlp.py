"""TD3 Accelerator with an MLP accelerator: a reference implementation.

A small MLP actor-critic learns the task by TD3 and, while it learns, trains a transformer
actor by behaviour cloning on windows of its own trajectories (stage 1, "acceleration",
paper Alg. 1 with Alg. 3/4). Then the transformer takes over, keeps the accelerator's
critics and is fine-tuned online by TD3 with a small replay buffer (stage 2, Alg. 2).

    python td3_accel_mlp.py --env-id HalfCheetah-v4
    python td3_accel_mlp.py --env-id PushCube-v1              # ManiSkill, state observations
    python td3_accel_mlp.py --stage1-steps 0                   # transformer from scratch
    python td3_accel_mlp.py --stage2-steps 0                   # MLP accelerator alone

Specification: ALGORITHM.md (shared with the team) and the paper's Algorithms 1-4.
Choices where the paper is silent, written down here so that a reader can find them:

- Windows w_t = (o_{t-C+1}, ..., o_t) never cross an episode; before step C-1 they are
  left-padded with the episode's first observation. The same rule holds in T, in the
  stage-2 replay buffer, when acting and when evaluating. The transformer is trained on
  padded windows from step 0 (the paper's Alg. 1 line 8 drops the first C steps).
- T holds (window, noise-free accelerator action) pairs from training interaction, from
  `learning_starts` on; labels never carry exploration noise.
- Default BC budget: 20 passes over T every 1000 env steps (about 0.08 BC gradient steps
  per env step); the paper's single pass leaves the transformer far behind. The target
  transformer is soft-updated after every BC step (Alg. 3, line 5).
- Stage 1 ends automatically at an evaluation on the first of: budget spent, transformer
  eval >= `switch_threshold`, or no improvement by `switch_min_delta` in the last
  `switch_patience` evaluations (only evaluations after the first BC round count). The
  metric is the eval return (gymnasium) or the success rate (ManiSkill).
- Transformer: learned positional embedding, pre-LayerNorm causal encoder, last token ->
  tanh action head. Critics: Q(o_t, a) MLPs 2x256 on the last observation.
- Stage 2 keeps the critics, their targets and their Adam state; the transformer gets a
  fresh Adam (`stage2_actor_lr`). The stage-2 replay buffer holds one transition per slot
  (o_t, a_t, r_t, o_{t+1}, terminated, episode id, step in episode) and gathers windows by
  index at sample time, so its memory does not grow with the context length.
- Actions live in [-1, 1]: the env adapter rescales them to the env's bounds.
- Time-limit truncation is bootstrapped through. ManiSkill: ignore_terminations=True
  (fixed-length episodes), always bootstrap, success_once is the success metric.
- Steps are env steps summed over parallel envs; `utd` is gradient steps per env step.
- Checkpoints hold state dicts only (loaded with weights_only=True), are written
  atomically, and on resume the environments start fresh episodes (the simulator state is
  not saved), so a resumed run continues the learning, not the exact trajectory.
- Non-finite losses: every loss is summed into a device tensor (a NaN or inf poisons its
  sum for good) that travels to the host with the actions, once per env step, so the check
  adds no sync; the run then stops without saving the poisoned state (the last periodic
  checkpoint stays valid).
- Stage-2 defaults for the hand-over dip (`stage2_actor_lr` ...) were measured on
  HalfCheetah-v4: see the README, "The hand-over dip".
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, fields
from typing import Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

CHECKPOINT_FORMAT = "accelerator-checkpoint-v1"
SCRIPT_NAME = "td3_accel_mlp"


@dataclass
class Args:
    # --- experiment ---
    exp_name: str = SCRIPT_NAME
    """name of the experiment (part of the run directory under runs/)"""
    seed: int = 1
    """seed of torch and of the environments; the same seed on CPU reproduces the run"""
    torch_deterministic: bool = True
    """use deterministic torch kernels (cudnn included)"""
    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda'"""
    compile: bool = False
    """torch.compile the networks (meant for GPU machines; it made CPU updates slower)"""

    # --- environment ---
    env_id: str = "HalfCheetah-v4"
    """gymnasium id (MuJoCo, 'module:Env-v0', ...) or ManiSkill id (PushCube-v1, PullCube-v1)"""
    num_envs: int = 1
    """parallel training envs (ManiSkill default: 50 on a GPU, 1 on CPU)"""
    control_mode: str = "pd_ee_delta_pos"
    """ManiSkill controller (ignored by gymnasium envs)"""
    eval_episodes: int = 10
    """episodes per evaluation of each policy (ManiSkill default: 16 on a GPU, 10 on CPU)"""
    num_eval_envs: int = 10
    """parallel evaluation envs, each runs its share of eval_episodes (ManiSkill CPU: 1)"""

    # --- run length and logging ---
    stage1_steps: int = 300_000
    """stage-1 budget in env steps; 0 skips stage 1 (transformer trained from scratch)"""
    stage2_steps: int = 200_000
    """stage-2 env steps after the switch; 0 runs the accelerator alone (switch rules off)"""
    eval_frequency: int = 5_000
    """env steps between evaluations of both policies"""
    dense_eval_steps: int = 10_000
    """for this many env steps after the switch, evaluate every dense_eval_frequency steps"""
    dense_eval_frequency: int = 1_000
    """env steps between evaluations right after the switch (the hand-over dip)"""
    log_frequency: int = 1_000
    """env steps between TensorBoard scalars of losses and SPS"""

    # --- TD3 (accelerator, and the transformer in stage 2) ---
    gamma: float = 0.99
    """discount factor (ManiSkill: 0.8)"""
    tau: float = 0.005
    """target smoothing coefficient for all target networks (ManiSkill: 0.01)"""
    learning_rate: float = 3e-4
    """Adam learning rate of the accelerator's actor and of the critics"""
    batch_size: int = 256
    """accelerator minibatch (ManiSkill: 600)"""
    buffer_size: int = 500_000
    """accelerator replay buffer (ManiSkill: 50_000)"""
    learning_starts: int = 25_000
    """env steps of uniform random actions before the accelerator learns (ManiSkill: 600)"""
    utd: float = 1.0
    """gradient steps per env step (ManiSkill: 0.5)"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """clip of the target policy smoothing noise"""
    exploration_noise: float = 0.1
    """std of the Gaussian exploration noise of the acting policy"""
    policy_frequency: int = 2
    """TD3 delay d: actor and target updates every d critic updates"""
    hidden_dim: int = 256
    """width of the two hidden layers of the accelerator actor and of the critics"""

    # --- transformer actor ---
    context_len: int = 3
    """context length C: observations per window"""
    d_model: int = 256
    """transformer embedding width"""
    n_layers: int = 1
    """transformer encoder layers"""
    n_heads: int = 2
    """attention heads"""
    d_ff: int = 512
    """feed-forward width"""
    dropout: float = 0.05
    """dropout inside the transformer (off when acting and evaluating)"""

    # --- stage 1: behaviour cloning ---
    bc_frequency: int = 1_000
    """env steps between BC rounds; T holds the windows of one round"""
    bc_epochs: int = 20
    """passes over T per BC round (0 turns BC off)"""
    bc_batch_size: int = 256
    """BC minibatch"""
    bc_learning_rate: float = 3e-4
    """Adam learning rate of the transformer during BC"""
    bc_state_noise: float = 0.0
    """std of Gaussian noise added to pushed windows, labelled on the noised state (paper, Sec. 4.1)"""
    ascent: bool = False
    """after each BC step, also ascend the accelerator's critic Q1 (Alg. 4)"""

    # --- stage switch ---
    switch_threshold: Optional[float] = None
    """switch once the transformer's eval reaches this (return; ManiSkill: success rate)"""
    switch_patience: Optional[int] = None
    """switch once the transformer's best eval has not improved for this many evaluations"""
    switch_min_delta: float = 0.0
    """the improvement that counts for switch_patience"""

    # --- stage 2: online fine-tuning ---
    stage2_buffer_size: int = 100_000
    """stage-2 replay buffer (ManiSkill: 10_000)"""
    stage2_batch_size: int = 256
    """stage-2 minibatch"""
    stage2_learning_starts: int = 0
    """stage-2 env steps during which the pretrained transformer acts before any update"""
    stage2_critic_warmup: int = 0
    """stage-2 env steps after learning starts with critic updates only"""
    stage2_actor_lr: float = 3e-5
    """Adam learning rate of the pretrained transformer in stage 2 (fresh optimizer); measured to
    shrink the hand-over dip against 3e-4 on HalfCheetah-v4 with no loss of later gain (README).
    The from-scratch baseline (--stage1-steps 0) uses learning_rate instead"""

    # --- checkpoints ---
    checkpoint: Optional[str] = None
    """checkpoint to resume from, or a stage-1 checkpoint to start stage 2 from"""
    checkpoint_frequency: int = 50_000
    """env steps between periodic checkpoints (also written at the switch and the end)"""
    save_buffers: bool = False
    """also save the replay buffers in checkpoints (large; without them a resume refills)"""


# Fields that define the environment or the networks: a checkpoint fixes them.
LOCKED_FIELDS = (
    "env_id", "num_envs", "control_mode", "hidden_dim",
    "context_len", "d_model", "n_layers", "n_heads", "d_ff", "dropout",
)
# Fields always taken from the command line, never from a checkpoint.
COMMAND_LINE_FIELDS = ("stage1_steps", "stage2_steps", "checkpoint", "checkpoint_frequency", "save_buffers", "device", "compile")


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


class NonFiniteLoss(Exception):
    """A loss became NaN or inf: the run stops without saving."""


class Interrupted(Exception):
    """SIGTERM arrived: the run saves a checkpoint and says how to resume."""


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
def explicit_flags(argv: list[str]) -> set[str]:
    """Names of the Args fields the user typed (so defaults never override a checkpoint)."""
    names = {f.name for f in fields(Args)}
    given = set()
    for token in argv:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        if name.startswith("no_") and name[3:] in names:
            name = name[3:]
        if name in names:
            given.add(name)
    return given


def env_family(env_id: str) -> str:
    """'maniskill' for ManiSkill ids, 'gymnasium' for everything gymnasium can make."""
    if ":" in env_id:
        return "gymnasium"
    if "mani_skill" in sys.modules:  # ManiSkill also registers its ids with gymnasium
        from mani_skill.utils.registration import REGISTERED_ENVS

        if env_id in REGISTERED_ENVS:
            return "maniskill"
    if env_id in gym.registry:
        return "gymnasium"
    try:
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill ids)
        from mani_skill.utils.registration import REGISTERED_ENVS
    except ImportError:
        raise UsageError(f"unknown env id '{env_id}' (not a gymnasium id; ManiSkill is not installed)")
    if env_id in REGISTERED_ENVS:
        return "maniskill"
    raise UsageError(f"unknown env id '{env_id}'")


def family_defaults(family: str, cuda: bool) -> dict:
    """Per-family defaults (paper appendix tables); applied to fields the user did not give."""
    if family != "maniskill":
        return {}
    return dict(
        gamma=0.8, tau=0.01, batch_size=600, buffer_size=50_000, learning_starts=600,
        stage2_buffer_size=10_000, utd=0.5, stage1_steps=100_000, stage2_steps=100_000,
        num_envs=50 if cuda else 1, num_eval_envs=16 if cuda else 1, eval_episodes=16 if cuda else 10,
    )


def resolve_args(args: Args, given: set[str], checkpoint_args: Optional[dict], cuda: bool) -> Args:
    """Fill env-family defaults, or take the checkpoint's settings, then validate."""
    values = asdict(args)
    if checkpoint_args is not None:
        for name in LOCKED_FIELDS:
            if name in given and values[name] != checkpoint_args[name]:
                raise UsageError(
                    f"--{name.replace('_', '-')} {values[name]} conflicts with the checkpoint's "
                    f"{checkpoint_args[name]}; drop the flag to use the checkpoint's value"
                )
        for name, value in checkpoint_args.items():
            if name in values and name not in given and name not in COMMAND_LINE_FIELDS:
                values[name] = value
    family = env_family(values["env_id"])
    for name, value in family_defaults(family, cuda).items():
        if name not in given and (checkpoint_args is None or name in COMMAND_LINE_FIELDS):
            values[name] = value
    if "num_eval_envs" not in given and checkpoint_args is None and family == "gymnasium":
        values["num_eval_envs"] = values["eval_episodes"]
    args = Args(**values)
    validate(args)
    return args


def validate(a: Args) -> None:
    positive = [
        "num_envs", "eval_episodes", "num_eval_envs", "eval_frequency", "dense_eval_frequency",
        "log_frequency", "batch_size", "buffer_size", "policy_frequency", "hidden_dim",
        "context_len", "d_model", "n_layers", "n_heads", "d_ff", "bc_frequency", "bc_batch_size",
        "stage2_buffer_size", "stage2_batch_size", "checkpoint_frequency",
    ]
    for name in positive:
        if getattr(a, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0 (got {getattr(a, name)})")
    for name in ["stage1_steps", "stage2_steps", "learning_starts", "bc_epochs", "dense_eval_steps",
                 "stage2_learning_starts", "stage2_critic_warmup"]:
        if getattr(a, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0 (got {getattr(a, name)})")
    for name in ["learning_rate", "bc_learning_rate", "stage2_actor_lr", "utd"]:
        if not getattr(a, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0 (got {getattr(a, name)})")
    for name in ["policy_noise", "noise_clip", "exploration_noise", "bc_state_noise", "switch_min_delta"]:
        if not getattr(a, name) >= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0 (got {getattr(a, name)})")
    if not 0 <= a.gamma <= 1:
        raise UsageError(f"--gamma must be in [0, 1] (got {a.gamma})")
    if not 0 < a.tau <= 1:
        raise UsageError(f"--tau must be in (0, 1] (got {a.tau})")
    if not 0 <= a.dropout < 1:
        raise UsageError(f"--dropout must be in [0, 1) (got {a.dropout})")
    if a.d_model % a.n_heads:
        raise UsageError(f"--d-model {a.d_model} must be divisible by --n-heads {a.n_heads}")
    if a.switch_patience is not None and a.switch_patience <= 0:
        raise UsageError(f"--switch-patience must be > 0 (got {a.switch_patience})")
    if a.stage1_steps == 0 and a.stage2_steps == 0:
        raise UsageError("--stage1-steps 0 and --stage2-steps 0 leave nothing to run")
    if a.batch_size > a.buffer_size:
        raise UsageError(f"--batch-size {a.batch_size} is larger than --buffer-size {a.buffer_size} can ever hold")
    if a.stage2_batch_size > a.stage2_buffer_size:
        raise UsageError(
            f"--stage2-batch-size {a.stage2_batch_size} is larger than --stage2-buffer-size {a.stage2_buffer_size} can ever hold"
        )
    if a.bc_epochs > 0 and a.bc_batch_size > a.bc_frequency:
        raise UsageError(
            f"--bc-batch-size {a.bc_batch_size} is larger than the {a.bc_frequency} windows a BC round collects (--bc-frequency)"
        )
    if a.device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device must be auto, cpu or cuda (got {a.device})")
    if a.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda, but torch sees no CUDA device")


# ---------------------------------------------------------------------------------------
# Environments: one adapter gives torch tensors on the training device for both families
# ---------------------------------------------------------------------------------------
class VecEnv:
    """Vector env in [-1, 1] action space returning tensors on `device`.

    step() returns (next_obs, final_obs, reward, terminated, done, finished) where
    next_obs is the reset observation for envs whose episode ended, final_obs the true
    last observation o_{t+1}, and finished a host-side list of (env index, episode stats).
    """

    def __init__(self, env_id: str, family: str, num_envs: int, control_mode: str, device: torch.device):
        self.family, self.num_envs, self.device = family, num_envs, device
        if family == "maniskill":
            self.envs = make_maniskill_env(env_id, num_envs, control_mode, device)
        else:
            self.envs = make_gymnasium_env(env_id, num_envs)
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not isinstance(act_space, gym.spaces.Box):
            raise UsageError(f"{env_id} has a {type(act_space).__name__} action space; this script needs a continuous (Box) one")
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise UsageError(f"{env_id} must have a flat Box observation space (got {obs_space})")
        low, high = np.asarray(act_space.low, np.float32), np.asarray(act_space.high, np.float32)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise UsageError(f"{env_id} has unbounded actions; they cannot be rescaled to [-1, 1]")
        self.obs_dim, self.act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
        self.act_low_host, self.act_half_range_host = low, (high - low) / 2
        self.act_low = torch.as_tensor(low, device=device)
        self.act_half_range = torch.as_tensor(self.act_half_range_host, device=device)
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def reset(self, seed: int) -> torch.Tensor:
        obs, _ = self.envs.reset(seed=seed)
        self.returns[:] = 0
        self.lengths[:] = 0
        if self.family == "maniskill":
            return obs.to(self.device, torch.float32)
        return torch.as_tensor(np.asarray(obs, np.float32), device=self.device)

    def step(self, actions: torch.Tensor, host_actions: Optional[np.ndarray] = None):
        """actions in [-1, 1]; host_actions: the same actions already on the host (saves a transfer)."""
        if self.family == "maniskill":
            return self._step_maniskill(self.act_low + (actions + 1) * self.act_half_range)
        if host_actions is None:
            host_actions = actions.cpu().numpy()
        return self._step_gymnasium(self.act_low_host + (host_actions + 1) * self.act_half_range_host)

    def _step_gymnasium(self, env_actions: np.ndarray):
        obs, reward, terminated, truncated, info = self.envs.step(env_actions)
        done = terminated | truncated
        final_obs = np.array(obs, dtype=np.float32)
        if done.any():
            for i in np.flatnonzero(done):
                final_obs[i] = info["final_obs"][i]
        self.returns += reward
        self.lengths += 1
        finished = [(int(i), {"return": float(self.returns[i]), "length": int(self.lengths[i])}) for i in np.flatnonzero(done)]
        self.returns[done] = 0
        self.lengths[done] = 0
        # One host-to-device transfer per step: everything packed into one array.
        packed = np.concatenate(
            [np.asarray(obs, np.float32), final_obs, np.stack([reward, terminated, done], 1).astype(np.float32)], 1
        )
        packed = torch.from_numpy(packed).to(self.device)
        d = self.obs_dim
        return (packed[:, :d], packed[:, d:2 * d], packed[:, 2 * d], packed[:, 2 * d + 1],
                packed[:, 2 * d + 2].bool(), finished)

    def _step_maniskill(self, env_actions: torch.Tensor):
        obs, reward, terminated, truncated, info = self.envs.step(env_actions)
        done = (terminated | truncated).to(self.device)
        obs = obs.to(self.device, torch.float32)
        finished = []
        if "final_info" in info:
            final_obs = torch.where(done[:, None], info["final_observation"].to(self.device, torch.float32), obs)
            episode = info["final_info"]["episode"]
            mask = info["_final_info"].cpu().numpy()
            stats = {k: episode[k].float().cpu().numpy() for k in ("return", "episode_len", "success_once", "success_at_end") if k in episode}
            for i in np.flatnonzero(mask):
                finished.append((int(i), {"return": float(stats["return"][i]), "length": int(stats["episode_len"][i]),
                                          "success_once": float(stats["success_once"][i]),
                                          "success_at_end": float(stats["success_at_end"][i])}))
        else:
            final_obs = obs
        # ignore_terminations=True: ManiSkill episodes always bootstrap (terminated is all False).
        return obs, final_obs, reward.to(self.device, torch.float32), terminated.to(self.device, torch.float32), done, finished

    def close(self):
        self.envs.close()


def make_gymnasium_env(env_id: str, num_envs: int):
    def thunk():
        return gym.make(env_id)

    try:
        # SAME_STEP autoreset: the step that ends an episode returns the reset observation and
        # puts o_{t+1} in info["final_obs"], so no step is wasted on a reset.
        return gym.vector.SyncVectorEnv([thunk] * num_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except (gym.error.Error, ImportError, AttributeError) as e:  # unknown id, missing module, bad entry point
        raise UsageError(f"cannot make env '{env_id}': {e}")


def make_maniskill_env(env_id: str, num_envs: int, control_mode: str, device: torch.device):
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    sim_backend = "physx_cuda" if device.type == "cuda" else "physx_cpu"
    if sim_backend == "physx_cpu" and num_envs != 1:
        raise UsageError(f"ManiSkill on CPU (physx_cpu) simulates one env per instance: use --num-envs 1 "
                         f"and --num-eval-envs 1 (got {num_envs})")
    try:
        env = gym.make(env_id, num_envs=num_envs, obs_mode="state", control_mode=control_mode,
                       sim_backend=sim_backend, render_mode=None)
    except RuntimeError as e:
        if "vk" in str(e).lower() or "vulkan" in str(e).lower():
            raise UsageError(
                f"ManiSkill needs a Vulkan device ({e}); on a machine without a GPU install Mesa's "
                "lavapipe >= 24.3 (Debian 12: apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)"
            )
        raise UsageError(f"cannot make ManiSkill env '{env_id}': {e}")
    except Exception as e:  # ManiSkill raises assorted types for bad controller names etc.
        raise UsageError(f"cannot make ManiSkill env '{env_id}': {e}")
    return ManiSkillVectorEnv(env, num_envs, ignore_terminations=True, record_metrics=True)


# ---------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------
class Actor(nn.Module):
    """Accelerator actor pi_phi: o_t -> a in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, act_dim), nn.Tanh(),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class QNetwork(nn.Module):
    """Critic Q_phi(o_t, a) on the last observation of a window."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], 1)).squeeze(1)


class TransformerActor(nn.Module):
    """Transformer actor pi_theta: window [B, C, obs_dim] -> a in [-1, 1] from the last token."""

    def __init__(self, obs_dim: int, out_dim: int, context_len: int, d_model: int, n_layers: int,
                 n_heads: int, d_ff: int, dropout: float):
        super().__init__()
        self.embed = nn.Linear(obs_dim, d_model)
        self.pos_embed = nn.Parameter(torch.randn(1, context_len, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, d_ff, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, out_dim)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(context_len), persistent=False)

    def features(self, windows: torch.Tensor) -> torch.Tensor:
        x = self.embed(windows) + self.pos_embed
        x = self.encoder(x, mask=self.causal_mask, is_causal=True)
        return self.norm(x[:, -1])

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.features(windows)))


@torch.no_grad()
def soft_update(target: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    torch._foreach_lerp_(target, online, tau)


# ---------------------------------------------------------------------------------------
# Windows and buffers
# ---------------------------------------------------------------------------------------
class ContextWindow:
    """Rolling windows of the last C observations of each env's current episode.

    On reset (and after each episode end) all C slots hold the episode's first
    observation: left padding with o_0, never a window across episodes.
    """

    def __init__(self, first_obs: torch.Tensor, context_len: int):
        self.windows = first_obs[:, None].repeat(1, context_len, 1)

    def advance(self, next_obs: torch.Tensor, done: torch.Tensor) -> None:
        """next_obs: the observation the env returned (the reset observation where done)."""
        shifted = torch.cat([self.windows[:, 1:], next_obs[:, None]], 1)
        restarted = next_obs[:, None].expand_as(self.windows)
        self.windows = torch.where(done[:, None, None], restarted, shifted)


class TrajectoryBuffer:
    """T: (window, label) pairs for behaviour cloning, cleared after each BC round."""

    def __init__(self, capacity: int, context_len: int, obs_dim: int, label_dim: int, device: torch.device):
        self.windows = torch.zeros(capacity, context_len, obs_dim, device=device)
        self.labels = torch.zeros(capacity, label_dim, device=device)
        self.size = 0

    def add(self, windows: torch.Tensor, labels: torch.Tensor) -> None:
        n = windows.shape[0]
        if self.size + n > self.windows.shape[0]:
            raise RuntimeError("trajectory buffer overflow: BC rounds must clear T every bc_frequency steps")
        self.windows[self.size:self.size + n] = windows
        self.labels[self.size:self.size + n] = labels
        self.size += n

    def clear(self) -> None:
        self.size = 0


@dataclass
class Batch:
    obs: torch.Tensor           # o_t                     [B, obs_dim]
    next_obs: torch.Tensor      # o_{t+1}                 [B, obs_dim]
    actions: torch.Tensor       # a_t in [-1, 1]          [B, act_dim]
    rewards: torch.Tensor       # r_t                     [B]
    terminations: torch.Tensor  # 1 if o_{t+1} is terminal [B]
    windows: torch.Tensor       # w_t                     [B, C, obs_dim]
    next_windows: torch.Tensor  # w_{t+1}                 [B, C, obs_dim]


class ReplayBuffer:
    """Ring buffer of transitions, preallocated on the device; windows gathered by index.

    Each slot holds one transition (o_t, a_t, r_t, o_{t+1}, terminated, episode id, step in
    episode), never a C-fold window, so memory does not grow with the context length.

    The N envs write N consecutive slots per step, so env j's previous step sits N slots
    back. A slot k steps back belongs to the window only if it holds the same episode id
    and step s-k; otherwise (episode start, or overwritten by the ring) the window is padded
    with the earliest slot that does, i.e. o_0 or the earliest surviving observation.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, num_envs: int, device: torch.device):
        self.num_envs = num_envs
        self.capacity = math.ceil(capacity / num_envs) * num_envs
        self.device = device
        self.obs = torch.zeros(self.capacity, obs_dim, device=device)
        self.next_obs = torch.zeros(self.capacity, obs_dim, device=device)
        self.actions = torch.zeros(self.capacity, act_dim, device=device)
        self.rewards = torch.zeros(self.capacity, device=device)
        self.terminations = torch.zeros(self.capacity, device=device)
        self.episode_ids = torch.full((self.capacity,), -1, dtype=torch.long, device=device)
        self.episode_steps = torch.zeros(self.capacity, dtype=torch.long, device=device)
        self.pos, self.size = 0, 0

    def add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps) -> None:
        s = slice(self.pos, self.pos + self.num_envs)
        self.obs[s], self.next_obs[s], self.actions[s] = obs, next_obs, actions
        self.rewards[s], self.terminations[s] = rewards, terminations
        self.episode_ids[s], self.episode_steps[s] = episode_ids, episode_steps
        self.pos = (self.pos + self.num_envs) % self.capacity
        self.size = min(self.size + self.num_envs, self.capacity)

    def window_slots(self, idx: torch.Tensor, context_len: int) -> torch.Tensor:
        """Slot indices [B, C] of the windows ending at slots idx (oldest first)."""
        back = torch.arange(context_len - 1, -1, -1, device=self.device)  # C-1, ..., 0
        candidates = (idx[:, None] - back * self.num_envs) % self.capacity
        valid = (self.episode_ids[candidates] == self.episode_ids[idx, None]) & (
            self.episode_steps[candidates] == self.episode_steps[idx, None] - back
        )
        # Steps back that are available contiguously: count valid slots from the newest one.
        reach = valid.flip(1).long().cumprod(1).sum(1) - 1
        offsets = torch.minimum(back[None], reach[:, None])
        return (idx[:, None] - offsets * self.num_envs) % self.capacity

    def sample(self, batch_size: int, context_len: int) -> Batch:
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        obs, next_obs = self.obs[idx], self.next_obs[idx]
        if context_len == 1:  # the MLP accelerator: views, no copies
            windows, next_windows = obs[:, None], next_obs[:, None]
        else:
            windows = self.obs[self.window_slots(idx, context_len)]
            next_windows = torch.cat([windows[:, 1:], next_obs[:, None]], 1)
        return Batch(obs, next_obs, self.actions[idx], self.rewards[idx], self.terminations[idx], windows, next_windows)

    def state_dict(self) -> dict:
        keys = ("obs", "next_obs", "actions", "rewards", "terminations", "episode_ids", "episode_steps")
        return {**{k: getattr(self, k) for k in keys}, "pos": self.pos, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                getattr(self, k).copy_(v)
        self.pos, self.size = state["pos"], state["size"]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.state_dict().values() if isinstance(t, torch.Tensor))


# ---------------------------------------------------------------------------------------
# Learner: all networks and optimizers of both stages
# ---------------------------------------------------------------------------------------
def adam(params, lr: float) -> torch.optim.Adam:
    # The fused kernel: about 10% faster than the default per-parameter loop for these nets on CPU.
    return torch.optim.Adam(params, lr=lr, fused=True)


class Learner:
    def __init__(self, args: Args, obs_dim: int, act_dim: int, device: torch.device):
        def critic():
            return QNetwork(obs_dim, act_dim, args.hidden_dim).to(device)

        def transformer():
            return TransformerActor(obs_dim, act_dim, args.context_len, args.d_model, args.n_layers,
                                    args.n_heads, args.d_ff, args.dropout).to(device)

        # Alg. 1, lines 1-2: accelerator actor and twin critics, transformer, all with targets.
        self.actor, self.actor_target = Actor(obs_dim, act_dim, args.hidden_dim).to(device), Actor(obs_dim, act_dim, args.hidden_dim).to(device)
        self.qf1, self.qf2, self.qf1_target, self.qf2_target = critic(), critic(), critic(), critic()
        self.transformer, self.transformer_target = transformer(), transformer()
        for target, online in [(self.actor_target, self.actor), (self.qf1_target, self.qf1),
                               (self.qf2_target, self.qf2), (self.transformer_target, self.transformer)]:
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)
        # Dropout only inside updates: the transformer acts in eval mode, its target always is.
        self.transformer.eval()
        self.transformer_target.eval()
        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)
        self.q_optimizer = adam([*self.qf1.parameters(), *self.qf2.parameters()], args.learning_rate)
        # Stage 1: the BC optimizer (and Alg. 4's ascent optimizer); stage 2: a fresh Adam.
        self.transformer_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate)
        self.ascent_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate) if args.ascent else None
        # Parameter lists for the foreach soft updates, built once.
        self.critic_params = [*self.qf1.parameters(), *self.qf2.parameters()]
        self.critic_target_params = [*self.qf1_target.parameters(), *self.qf2_target.parameters()]
        # Stage 1 soft-updates the critics and the accelerator actor in one foreach call.
        self.stage1_params = self.critic_params + list(self.actor.parameters())
        self.stage1_target_params = self.critic_target_params + list(self.actor_target.parameters())
        self.transformer_params = list(self.transformer.parameters())
        self.transformer_target_params = list(self.transformer_target.parameters())
        if args.compile:
            for net in (self.actor, self.actor_target, self.qf1, self.qf2, self.qf1_target, self.qf2_target,
                        self.transformer, self.transformer_target):
                net.compile()

    def hand_over(self, actor_lr: float) -> None:
        """Alg. 2, line 1: keep the critics, their targets and Adam state; drop pi_phi.

        The transformer gets a fresh Adam: BC and policy gradients differ in scale.
        """
        self.actor = self.actor_target = self.actor_optimizer = self.ascent_optimizer = None
        self.stage1_params = self.stage1_target_params = None
        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)

    MODULES = ("actor", "actor_target", "qf1", "qf2", "qf1_target", "qf2_target", "transformer", "transformer_target")
    OPTIMIZERS = ("actor_optimizer", "q_optimizer", "transformer_optimizer", "ascent_optimizer")

    def state_dict(self) -> dict:
        items = {n: getattr(self, n) for n in self.MODULES + self.OPTIMIZERS}
        return {n: m.state_dict() for n, m in items.items() if m is not None}

    def load_state_dict(self, state: dict) -> None:
        for name in self.MODULES + self.OPTIMIZERS:
            obj = getattr(self, name)
            if obj is not None and name in state:
                obj.load_state_dict(state[name])


# ---------------------------------------------------------------------------------------
# Updates (shared by both stages: the actor input is o_t in stage 1, w_t in stage 2)
# ---------------------------------------------------------------------------------------
class LossMonitor:
    """Running sum of each loss on the device: one NaN or inf makes its sum non-finite for good.

    One in-place add per loss and no host sync; the sums travel to the host with the actions,
    once per env step.
    """

    NAMES = ("qf_loss", "actor_loss", "bc_loss", "ascent_loss")

    def __init__(self, device: torch.device):
        self.sums = torch.zeros(len(self.NAMES), device=device)
        self._slots = {name: self.sums[i] for i, name in enumerate(self.NAMES)}  # views into sums

    def watch(self, name: str, loss: torch.Tensor) -> None:
        self._slots[name].add_(loss.detach())

    @classmethod
    def bad(cls, host_sums: np.ndarray) -> list[str]:
        return [name for name, value in zip(cls.NAMES, host_sums) if not np.isfinite(value)]


def td3_critic_update(learner: Learner, batch: Batch, target_actor: nn.Module, next_actor_input: torch.Tensor,
                      args: Args, monitor: LossMonitor) -> tuple[torch.Tensor, torch.Tensor]:
    # Alg. 1 lines 10-13 / Alg. 2 lines 5-8: clipped double-Q target with policy smoothing.
    with torch.no_grad():
        noise = (torch.randn_like(batch.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        next_actions = (target_actor(next_actor_input) + noise).clamp(-1, 1)
        next_q = torch.min(learner.qf1_target(batch.next_obs, next_actions), learner.qf2_target(batch.next_obs, next_actions))
        # Truncation is not termination: only true terminal states stop the bootstrap.
        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q
    qf1_values = learner.qf1(batch.obs, batch.actions)
    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(batch.obs, batch.actions), target_q)
    monitor.watch("qf_loss", qf_loss)
    learner.q_optimizer.zero_grad()
    qf_loss.backward()
    learner.q_optimizer.step()
    return qf_loss.detach(), qf1_values.detach()  # reduced only when logged


def td3_actor_update(learner: Learner, actor: nn.Module, optimizer: torch.optim.Optimizer, batch: Batch,
                     actor_input: torch.Tensor, monitor: LossMonitor) -> torch.Tensor:
    # Alg. 1 lines 17-18 / Alg. 2 lines 10-11: deterministic policy gradient through Q1.
    actor_loss = -learner.qf1(batch.obs, actor(actor_input)).mean()
    monitor.watch("actor_loss", actor_loss)
    optimizer.zero_grad()
    actor_loss.backward()
    optimizer.step()
    return actor_loss.detach()


def bc_round(learner: Learner, trajectories: TrajectoryBuffer, args: Args, monitor: LossMonitor) -> dict:
    """Alg. 3 (and optionally Alg. 4): bc_epochs shuffled passes over T, then clear T."""
    transformer = learner.transformer
    windows, labels = trajectories.windows[:trajectories.size], trajectories.labels[:trajectories.size]
    transformer_params, target_params = learner.transformer_params, learner.transformer_target_params
    with torch.no_grad():  # held-out figure: T is fresh, the transformer has not seen it yet
        transformer.eval()
        fresh_loss = F.mse_loss(transformer(windows), labels)
    transformer.train()
    losses, ascent_losses = [], []
    for _ in range(args.bc_epochs):
        order = torch.randperm(trajectories.size, device=windows.device)
        for start in range(0, trajectories.size, args.bc_batch_size):
            idx = order[start:start + args.bc_batch_size]
            w, y = windows[idx], labels[idx]
            # Alg. 3, lines 2-4: MSE to the accelerator's noise-free action.
            bc_loss = F.mse_loss(transformer(w), y)
            monitor.watch("bc_loss", bc_loss)
            learner.transformer_optimizer.zero_grad()
            bc_loss.backward()
            learner.transformer_optimizer.step()
            soft_update(target_params, transformer_params, args.tau)  # Alg. 3, line 5: per step
            losses.append(bc_loss.detach())
            if args.ascent:
                # Alg. 4, lines 2-5: ascend Q1(o_t, pi_theta(w)) on the same minibatch.
                ascent_loss = -learner.qf1(w[:, -1], transformer(w)).mean()
                monitor.watch("ascent_loss", ascent_loss)
                learner.ascent_optimizer.zero_grad()
                ascent_loss.backward()
                learner.ascent_optimizer.step()
                soft_update(target_params, transformer_params, args.tau)
                ascent_losses.append(ascent_loss.detach())
    transformer.eval()
    trajectories.clear()  # Alg. 1, line 15: T holds only fresh data
    stats = {"bc_loss_fresh": fresh_loss, "bc_loss": torch.stack(losses).mean(), "bc_steps": len(losses)}
    if ascent_losses:
        stats["ascent_loss"] = torch.stack(ascent_losses).mean()
    return stats


# ---------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(policy, envs: VecEnv, num_episodes: int, context_len: int, seed: int) -> dict:
    """Deterministic actions; each eval env runs its share of episodes from a seeded reset.

    `policy` maps windows [N, C, obs_dim] to actions; the accelerator reads the last slot.
    """
    obs = envs.reset(seed=seed)
    window = ContextWindow(obs, context_len)
    quota = math.ceil(num_episodes / envs.num_envs)
    counts = np.zeros(envs.num_envs, dtype=np.int64)
    episodes = []
    while len(episodes) < num_episodes:
        next_obs, _, _, _, done, finished = envs.step(policy(window.windows))
        for i, stats in finished:
            if counts[i] < quota:
                counts[i] += 1
                episodes.append(stats)
        window.advance(next_obs, done)
    episodes = episodes[:num_episodes]
    return {k: float(np.mean([e[k] for e in episodes])) for k in episodes[0]}


# ---------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------
def save_checkpoint(path: str, state: dict) -> None:
    """Atomic write: a crash mid-write never leaves a truncated checkpoint behind."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UsageError(f"cannot read checkpoint {path}: {str(e).splitlines()[0]}")
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{path} is not a checkpoint of these scripts")
    if state.get("script") != SCRIPT_NAME:
        raise UsageError(f"{path} was written by {state.get('script')}.py, not {SCRIPT_NAME}.py")
    return state


# ---------------------------------------------------------------------------------------
# Stage switch
# ---------------------------------------------------------------------------------------
def switch_reason(args: Args, global_step: int, transformer_evals: list[float]) -> Optional[str]:
    """Why stage 1 ends at this evaluation, or None. transformer_evals: evals after BC began."""
    if global_step >= args.stage1_steps:
        return f"stage1_steps budget of {args.stage1_steps} spent"
    if args.stage2_steps == 0 or not transformer_evals:
        return None
    if args.switch_threshold is not None and transformer_evals[-1] >= args.switch_threshold:
        return f"transformer eval {transformer_evals[-1]:.3f} reached switch_threshold {args.switch_threshold}"
    p = args.switch_patience
    if p is not None and len(transformer_evals) > p:
        best_before = max(transformer_evals[:-p])
        if max(transformer_evals[-p:]) < best_before + args.switch_min_delta:
            return f"transformer eval plateaued: no gain of {args.switch_min_delta} over {best_before:.3f} in {p} evaluations"
    return None


def stage2_actor_lr(args: Args, from_scratch: bool) -> float:
    """stage2_actor_lr is tuned for a pretrained transformer (the hand-over dip); the
    from-scratch baseline trains its random transformer at the usual TD3 learning_rate."""
    return args.learning_rate if from_scratch else args.stage2_actor_lr


def crossed(previous: int, now: int, every: int) -> bool:
    """True if a multiple of `every` lies in (previous, now]."""
    return now // every > previous // every


# ---------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------
def main(argv: Optional[list[str]] = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    try:
        train(argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def train(argv: list[str]) -> None:
    from torch.utils.tensorboard import SummaryWriter

    cli_args = tyro.cli(Args, args=argv)
    given = explicit_flags(argv)
    checkpoint = load_checkpoint(cli_args.checkpoint) if cli_args.checkpoint else None
    cuda = torch.cuda.is_available() and cli_args.device != "cpu"
    args = resolve_args(cli_args, given, checkpoint["args"] if checkpoint else None, cuda)
    family = env_family(args.env_id)
    device = torch.device("cuda" if cuda else "cpu")

    # Seeding: one torch RNG drives every random number of the run (noise, sampling, init).
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = not args.torch_deterministic

    envs = VecEnv(args.env_id, family, args.num_envs, args.control_mode, device)
    eval_envs = VecEnv(args.env_id, family, args.num_eval_envs, args.control_mode, device)
    obs_dim, act_dim, N, C = envs.obs_dim, envs.act_dim, args.num_envs, args.context_len
    learner = Learner(args, obs_dim, act_dim, device)
    monitor = LossMonitor(device)

    # Run state (everything a checkpoint needs besides networks and buffers).
    run = dict(global_step=0, stage=1, stage1_done=args.stage1_steps == 0, switch_step=None, switch_reason=None,
               update_count=0, bc_steps=0, eval_count=0, transformer_evals=[], updates_owed=0.0)
    buffer_state = None
    if checkpoint is not None:
        learner_state = checkpoint["learner"]
        run.update(checkpoint["run"])
        if run["stage"] == 2:
            learner.hand_over(stage2_actor_lr(args, from_scratch=run["switch_step"] == 0))
        learner.load_state_dict(learner_state)
        torch.set_rng_state(checkpoint["rng"]["torch"])
        if cuda and "cuda" in checkpoint["rng"]:
            torch.cuda.set_rng_state(checkpoint["rng"]["cuda"])
        buffer_state = checkpoint.get("buffers")
    start_step = run["global_step"]

    run_name = f"{args.env_id.replace(':', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    filled = {k: v for k, v in family_defaults(family, cuda).items() if k not in given}
    print(f"{SCRIPT_NAME}: {args.env_id} ({family}) on {device}; run dir {run_dir}")
    if filled and checkpoint is None:
        print("  env-family defaults: " + ", ".join(f"{k}={v}" for k, v in filled.items()))
    if checkpoint is not None:
        print(f"  resumed from {args.checkpoint} at step {start_step} (stage {run['stage']}); env and model settings from it")
    print(f"  stage 1: {args.stage1_steps} steps, BC {args.bc_epochs} passes every {args.bc_frequency} steps; "
          f"stage 2: {args.stage2_steps} steps, buffer {args.stage2_buffer_size}, actor lr {args.stage2_actor_lr}, "
          f"learning starts {args.stage2_learning_starts}, critic warm-up {args.stage2_critic_warmup}")

    def make_buffer(stage: int) -> ReplayBuffer:
        size = args.buffer_size if stage == 1 else args.stage2_buffer_size
        return ReplayBuffer(size, obs_dim, act_dim, N, device)

    def checkpoint_state() -> dict:
        rng = {"torch": torch.get_rng_state()}
        if cuda:
            rng["cuda"] = torch.cuda.get_rng_state()
        state = {"format": CHECKPOINT_FORMAT, "script": SCRIPT_NAME, "args": asdict(args),
                 "run": {**run, "transformer_evals": list(run["transformer_evals"])},
                 "learner": learner.state_dict(), "rng": rng}
        if args.save_buffers:
            state["buffers"] = {"replay": rb.state_dict(), "stage": run["stage"]}
        return state

    def check_finite(host_sums: Optional[np.ndarray] = None) -> None:
        bad = LossMonitor.bad(monitor.sums.cpu().numpy() if host_sums is None else host_sums)
        if bad:
            raise NonFiniteLoss(", ".join(bad))

    def write_checkpoint(name: str) -> str:
        check_finite()  # never save a poisoned state
        path = os.path.join(run_dir, "checkpoints", f"{name}.pt")
        save_checkpoint(path, checkpoint_state())
        extra = f" (with replay buffer, {rb.nbytes() / 2**20:.1f} MiB)" if args.save_buffers else ""
        print(f"  checkpoint: {path}{extra}")
        return path

    rb = make_buffer(run["stage"])
    if buffer_state is not None and buffer_state["stage"] == run["stage"]:
        rb.load_state_dict(buffer_state["replay"])
    elif checkpoint is not None and not (run["stage"] == 1 and run["stage1_done"]):
        print("  warning: checkpoint has no replay buffer; it refills from fresh interaction before updates resume")
    trajectories = TrajectoryBuffer(args.bc_frequency + N, C, obs_dim, act_dim, device)

    def start_stage2(reason: str) -> None:
        nonlocal rb
        run.update(stage=2, stage1_done=True, switch_step=run["global_step"], switch_reason=reason)
        learner.hand_over(stage2_actor_lr(args, from_scratch=run["global_step"] == 0))
        rb = make_buffer(2)  # Alg. 2, line 1: a new, small replay buffer
        latest.clear()  # stage-1 losses must not be logged as stage-2 ones
        print(f"== stage 2 at step {run['global_step']}: {reason}")
        writer.add_text("charts/switch_reason", reason, run["global_step"])
        writer.add_scalar("charts/switch_step", run["global_step"], run["global_step"])

    latest = {}  # the last loss of each kind, logged every log_frequency steps

    def run_evaluation(stage1: bool) -> dict:
        seed = args.seed + 1_000_000 + run["eval_count"] * args.num_eval_envs
        run["eval_count"] += 1
        results = {}
        learner.transformer.eval()
        results["transformer"] = evaluate(learner.transformer, eval_envs, args.eval_episodes, C, seed)
        if stage1:
            actor = learner.actor
            results["accelerator"] = evaluate(lambda w: actor(w[:, -1]), eval_envs, args.eval_episodes, C, seed)
        step = run["global_step"]
        for policy, stats in results.items():
            writer.add_scalar(f"eval/{policy}_return", stats["return"], step)
            if "success_once" in stats:
                writer.add_scalar(f"eval/{policy}_success", stats["success_once"], step)
                writer.add_scalar(f"eval/{policy}_success_at_end", stats["success_at_end"], step)
        return results

    def metric(stats: dict) -> float:
        return stats["success_once"] if family == "maniskill" else stats["return"]

    def progress_line(results: dict) -> None:
        parts = [f"step {run['global_step']:>8}", f"stage {run['stage']}",
                 f"SPS {sps:6.1f}" if sps == sps else "SPS      -"]  # NaN until the first log_frequency
        for policy, stats in results.items():
            text = f"{policy} {stats['return']:9.2f}"
            if "success_once" in stats:
                text += f" (success {stats['success_once']:.2f})"
            parts.append(text)
        print(" | ".join(parts), flush=True)

    def handle_signal(signum, frame):
        raise Interrupted(signal.Signals(signum).name)

    previous_handler = signal.signal(signal.SIGTERM, handle_signal)

    sps, sps_time, sps_step, eval_time = float("nan"), time.time(), run["global_step"], 0.0

    # ---- start the game ----
    obs = envs.reset(seed=args.seed + start_step)
    window = ContextWindow(obs, C)
    episode_ids = torch.arange(N, device=device)
    episode_steps = torch.zeros(N, dtype=torch.long, device=device)
    try:
        if run["stage"] == 1 and run["global_step"] >= args.stage1_steps:
            run["stage1_done"] = True  # resumed with a budget already spent
        if run["stage1_done"] and run["stage"] == 1 and args.stage2_steps > 0:
            # Stage 1 finished earlier (or is skipped): this run is stage 2.
            start_stage2("stage 1 skipped (--stage1-steps 0)" if args.stage1_steps == 0 and start_step == 0
                         else "stage 2 started from a stage-1 checkpoint")
            if args.stage1_steps > 0 or start_step > 0:
                progress_line(run_evaluation(stage1=False))  # the transformer at the switch itself
        from_scratch = run["stage"] == 2 and run["switch_step"] == 0
        while True:
            step = run["global_step"]
            stage = run["stage"]
            if stage == 1 and step >= args.stage1_steps:
                break
            if stage == 2 and step >= run["switch_step"] + args.stage2_steps:
                break
            stage2_step = step - run["switch_step"] if stage == 2 else 0

            # ---- act: Alg. 1 lines 5-6 / Alg. 2 line 3 ----
            with torch.no_grad():
                if stage == 1:
                    random_phase = step < args.learning_starts
                    if random_phase:
                        actions = torch.rand(N, act_dim, device=device) * 2 - 1
                    else:
                        clean_actions = learner.actor(obs)
                        actions = (clean_actions + torch.randn_like(clean_actions) * args.exploration_noise).clamp(-1, 1)
                else:
                    if from_scratch and step < args.learning_starts:
                        actions = torch.rand(N, act_dim, device=device) * 2 - 1
                    else:
                        actions = learner.transformer(window.windows)
                        actions = (actions + torch.randn_like(actions) * args.exploration_noise).clamp(-1, 1)
            # The one device-to-host transfer of the step: actions plus the loss sums.
            host = torch.cat([actions.flatten(), monitor.sums]).cpu().numpy()
            check_finite(host[N * act_dim:])
            next_obs, final_obs, rewards, terminations, done, finished = envs.step(
                actions, host[:N * act_dim].reshape(N, act_dim))

            # ---- store: Alg. 1 line 7 / Alg. 2 line 4 (o_{t+1} is the true final obs) ----
            rb.add(obs, final_obs, actions, rewards, terminations, episode_ids, episode_steps)
            if stage == 1 and not random_phase and args.bc_epochs > 0:
                # Alg. 1 lines 8-9, with noise-free labels and padded windows from step 0.
                if args.bc_state_noise > 0:
                    noised = window.windows + torch.randn_like(window.windows) * args.bc_state_noise
                    with torch.no_grad():
                        trajectories.add(noised, learner.actor(noised[:, -1]))
                else:
                    trajectories.add(window.windows, clean_actions)
            window.advance(next_obs, done)
            episode_steps = torch.where(done, 0, episode_steps + 1)
            episode_ids = torch.where(done, episode_ids + N, episode_ids)
            obs = next_obs
            run["global_step"] = step = step + N
            for _, stats in finished:
                writer.add_scalar("charts/episodic_return", stats["return"], step)
                writer.add_scalar("charts/episodic_length", stats["length"], step)

            # ---- update ----
            if stage == 1:
                can_update = step > args.learning_starts and rb.size >= args.batch_size
            else:
                ready = stage2_step >= args.stage2_learning_starts and (not from_scratch or step > args.learning_starts)
                can_update = ready and rb.size >= args.stage2_batch_size
            if can_update:
                run["updates_owed"] += args.utd * N
                while run["updates_owed"] >= 1:
                    run["updates_owed"] -= 1
                    run["update_count"] += 1
                    if stage == 1:
                        # Alg. 1, lines 10-20: the accelerator's TD3 update.
                        batch = rb.sample(args.batch_size, 1)
                        latest["qf_loss"], latest["qf1_values"] = td3_critic_update(
                            learner, batch, learner.actor_target, batch.next_obs, args, monitor)
                        if run["update_count"] % args.policy_frequency == 0:
                            latest["actor_loss"] = td3_actor_update(
                                learner, learner.actor, learner.actor_optimizer, batch, batch.obs, monitor)
                            soft_update(learner.stage1_target_params, learner.stage1_params, args.tau)
                    else:
                        # Alg. 2, lines 5-15: TD3 with the transformer actor on windows.
                        batch = rb.sample(args.stage2_batch_size, C)
                        latest["qf_loss"], latest["qf1_values"] = td3_critic_update(
                            learner, batch, learner.transformer_target, batch.next_windows, args, monitor)
                        if run["update_count"] % args.policy_frequency == 0:
                            if stage2_step >= args.stage2_learning_starts + args.stage2_critic_warmup:
                                learner.transformer.train()
                                latest["actor_loss"] = td3_actor_update(
                                    learner, learner.transformer, learner.transformer_optimizer, batch, batch.windows, monitor)
                                learner.transformer.eval()
                                soft_update(learner.transformer_target_params, learner.transformer_params, args.tau)
                            soft_update(learner.critic_target_params, learner.critic_params, args.tau)

            # ---- stage 1: behaviour cloning round (Alg. 1, lines 14-16) ----
            if stage == 1 and args.bc_epochs > 0 and crossed(step - N, step, args.bc_frequency) and trajectories.size > 0:
                stats = bc_round(learner, trajectories, args, monitor)
                run["bc_steps"] += stats.pop("bc_steps")
                for k, v in stats.items():
                    writer.add_scalar(f"losses/{k}", v.item(), step)
                writer.add_scalar("charts/bc_steps", run["bc_steps"], step)

            # ---- logging ----
            if crossed(step - N, step, args.log_frequency):
                now = time.time()
                sps = (step - sps_step) / max(now - sps_time - eval_time, 1e-9)
                sps_time, sps_step, eval_time = now, step, 0.0
                writer.add_scalar("charts/SPS", sps, step)
                writer.add_scalar("charts/stage", stage, step)
                if "qf_loss" in latest:
                    writer.add_scalar("losses/qf_loss", latest["qf_loss"].item() / 2, step)  # mean of the twins
                    writer.add_scalar("losses/qf1_values", latest["qf1_values"].mean().item(), step)
                if "actor_loss" in latest:
                    writer.add_scalar("losses/actor_loss", latest["actor_loss"].item(), step)

            # ---- evaluation, and the stage switch (Alg. 1 -> Alg. 2) ----
            if stage == 1:
                due = crossed(step - N, step, args.eval_frequency) or step >= args.stage1_steps
            else:
                dense = stage2_step + N <= args.dense_eval_steps
                due = (crossed(step - N, step, args.dense_eval_frequency if dense else args.eval_frequency)
                       or step >= run["switch_step"] + args.stage2_steps)
            if due:
                t0 = time.time()
                results = run_evaluation(stage1=stage == 1)
                eval_time += time.time() - t0
                progress_line(results)
                if stage == 1:
                    if run["bc_steps"] > 0:
                        run["transformer_evals"].append(metric(results["transformer"]))
                    reason = switch_reason(args, step, run["transformer_evals"])
                    if reason is not None:
                        run["stage1_done"] = True
                        if args.stage2_steps > 0:
                            write_checkpoint("stage1")
                            start_stage2(reason)
                            trajectories.clear()
            if crossed(step - N, step, args.checkpoint_frequency):
                write_checkpoint("latest")

        # ---- end of run ----
        if run["stage"] == 1:
            print(f"== stage 1 done at step {run['global_step']} (--stage2-steps 0: accelerator baseline)")
        path = write_checkpoint("final")
        print(f"done: {run['global_step']} steps; final checkpoint {path}")
    except (KeyboardInterrupt, Interrupted) as e:
        why, code = ("interrupted", 130) if isinstance(e, KeyboardInterrupt) else (f"{e} received", 143)
        try:
            path = write_checkpoint("latest")
        except NonFiniteLoss as bad:
            stop_non_finite(bad, run["global_step"], run_dir)
        print(f"{why} at step {run['global_step']}; resume with: python {SCRIPT_NAME}.py --checkpoint {path}", file=sys.stderr)
        sys.exit(code)
    except NonFiniteLoss as e:
        stop_non_finite(e, run["global_step"], run_dir)
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
        writer.close()
        envs.close()
        eval_envs.close()


def stop_non_finite(error: NonFiniteLoss, step: int, run_dir: str) -> None:
    print(f"error: non-finite {error} by step {step}; stopping without saving the poisoned state "
          f"(earlier checkpoints under {run_dir}/checkpoints stay valid)", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
    main()
