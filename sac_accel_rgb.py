"""SAC Accelerator with a CNN accelerator on camera images (ManiSkill RGB): a reference implementation.

A small CNN actor-critic learns a ManiSkill task from camera frames plus the robot's proprioceptive state by SAC
and, while it learns, trains a transformer actor by behaviour cloning on windows of its own trajectories (stage 1,
"acceleration", Alg. 1 with Alg. 3/4). Then the transformer takes over, keeps the accelerator's critics (their CNN
encoder included) and temperature and is fine-tuned online by SAC (stage 2, Alg. 2). The algorithm numbers refer
to the method's paper; docs/method.md states the method and every choice made here where the paper is silent or
where this script departs from it, with its reason. This script is sac_accel_state.py with images in place of
state vectors: `diff sac_accel_state.py sac_accel_rgb.py` shows only what images change.

    python sac_accel_rgb.py --env-id PullCube-v1
    python sac_accel_rgb.py --env-id PushCube-v1 --camera-size 128
    python sac_accel_rgb.py --stage1-steps 0                  # transformer from scratch
    python sac_accel_rgb.py --stage2-steps 0                  # CNN accelerator alone

Reading order: Args, environments, networks, windows and buffers, updates, then the two stage loops
(`run_stage1`, Alg. 1; `hand_over`, Alg. 2 line 1; `run_stage2`, Alg. 2) and `train`, which joins them. Blocks
marked `# shared: keep identical across scripts` are the same code in every script of the repository (a test
checks it).

What images change (against sac_accel_state.py):
- ManiSkill ids only (obs_mode "rgb"): one camera, --camera-size square (64 by default), set through ManiSkill's
  sensor configuration and flattened by ManiSkill's FlattenRGBDObservationWrapper (rgb and state, no depth). An
  observation is an `Obs`: the frame, uint8 [H, W, 3] as ManiSkill renders it, and the state vector. On a GPU
  50 envs simulate and render on it (physx_cuda); on a CPU-only machine one physx_cpu env renders through
  Vulkan (Mesa's lavapipe), slowly.
- Accelerator: ManiSkill's SAC-RGBD baseline CNN (four 3x3 convolutions, max-pooling by 2 (4 from 128 pixels), 2, 2, 2, a 1x1
  convolution, a linear layer to cnn_features) as one encoder shared by the actor and both critics. Only the
  critic loss trains it: it sits once, in the critics' optimizer, and the actor reads its features detached
  (SAC-AE's and DrQ's rule; ManiSkill's baseline also lets the actor loss move it). The actor and the twin
  critics are the state script's 2x256 MLPs on [features, state]. The critic targets are target MLP heads on
  the online encoder's features of o_{t+1}, as in ManiSkill's baseline and DrQ-v2: no target encoder. Each update
  encodes o_t once, for the critic step and (detached) for the actor step.
- Transformer: each frame of the window is embedded by the transformer's own CNN (the same architecture, one for
  all C slots), joined with that step's state, projected to d_model; causal attention over the C steps and the
  Gaussian head on the last token. Its windows hold the real last C frames of the episode, padded at the start
  with the first one, in T, in the stage-2 buffer, when acting and when evaluating.
- Replay buffers store each frame once, as uint8: slot k holds o_t (frame and state), not o_{t+1}, which is the
  same env's next slot unless the episode ended at t; the final observations (one per episode) go to a small
  side store. Windows are gathered by index at sample time. The start line prints the bytes per transition.
- Defaults: the paper's SAC table for ManiSkill (gamma 0.99, tau 0.005, batch 256, buffers 50k / 30k, learning
  starts 5000 / 5000, C 5, 2 layers), with utd 0.25, the update-to-data ratio of ManiSkill's SAC-RGBD baseline
  (an update of the CNNs costs far more than one of state MLPs); 50 envs on a GPU, one on CPU.
- `--bc-state-noise` noises the state part of the pushed windows only; the frames are cloned as seen.

Unchanged from sac_accel_state.py (docs/method.md has the reasons and measurements): SAC with learned
temperature, stage 2 keeping critics, targets, their Adam state and log_alpha with its Adam state; BC of the
accelerator's pre-tanh mean and log-std; the switch rules; checkpoints, resume, signals, non-finite losses,
determinism on CPU, tags and progress lines; the stage-2 buffer starting with the newest stage-1 transitions
(`stage2_carry_transitions`, half of it by default, measured with TD3 on HalfCheetah-v4 to remove the hand-over
dip; 0 gives the paper's empty buffer).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import signal
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from typing import Callable, Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

CHECKPOINT_FORMAT = "accelerator-checkpoint-v1"
SCRIPT_NAME = "sac_accel_rgb"
MIN_CAMERA_SIZE = 32  # the CNN pools by 16 below 128 pixels: smaller frames would leave it a 1x1 map or none


@dataclass
class Args:
    """SAC Accelerator on camera images: a CNN accelerator trains a transformer actor by behaviour cloning
    (stage 1), then the transformer is fine-tuned online with the accelerator's critics and temperature (stage 2).

    Examples: `python sac_accel_rgb.py --env-id PullCube-v1` (both stages, ManiSkill defaults);
    `python sac_accel_rgb.py --checkpoint runs/RUN/checkpoints/latest.pt` (resume an interrupted run).
    """

    # --- experiment ---
    exp_name: str = SCRIPT_NAME
    """name of the experiment (part of the run directory under runs/)"""
    seed: int = 1
    """seed of torch and of the environments; the same seed on CPU reproduces the run"""
    torch_deterministic: bool = True
    """set torch.backends.cudnn.deterministic (and cudnn.benchmark off); CPU runs are deterministic either way"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """training device; auto takes CUDA when torch sees it"""
    compile: bool = False
    """torch.compile the networks (meant for GPU machines; it made CPU updates slower)"""

    # --- environment ---
    env_id: str = "PullCube-v1"
    """ManiSkill id (PullCube-v1, PushCube-v1, ...), observed through a camera plus the proprioceptive state"""
    num_envs: int = 1
    """parallel training envs (default depends on the env family: ManiSkill 50 on a GPU, 1 on CPU)"""
    control_mode: str = "pd_ee_delta_pos"
    """ManiSkill controller"""
    camera_size: int = 64
    """side of the square camera frame in pixels (at least 32)"""
    eval_episodes: int = 10
    """episodes per evaluation of each policy (default depends on the env family: ManiSkill 16 on a GPU, 10 on CPU)"""
    num_eval_envs: int = 1
    """parallel evaluation envs, each runs its share of eval_episodes (default depends on the env family: ManiSkill
    16 on a GPU, 1 on CPU)"""

    # --- run length and logging ---
    stage1_steps: int = 100_000
    """stage-1 budget in env steps; 0 skips stage 1 (transformer from scratch)"""
    stage2_steps: int = 100_000
    """stage-2 env steps after the switch; 0 runs the accelerator alone, switch rules off"""
    eval_frequency: int = 5_000
    """env steps between evaluations of both policies"""
    dense_eval_steps: int = 10_000
    """for this many env steps after the switch, evaluate every dense_eval_frequency steps"""
    dense_eval_frequency: int = 1_000
    """env steps between evaluations right after the switch (the hand-over dip)"""
    log_frequency: int = 1_000
    """env steps between TensorBoard scalars of losses and SPS"""

    # --- SAC (accelerator, and the transformer in stage 2) ---
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target smoothing coefficient of the critic targets"""
    learning_rate: float = 3e-4
    """Adam learning rate of the accelerator's actor (and of the from-scratch transformer)"""
    q_learning_rate: float = 1e-3
    """Adam learning rate of the critics"""
    alpha_learning_rate: float = 3e-4
    """Adam learning rate of the temperature log_alpha (target entropy -act_dim)"""
    batch_size: int = 256
    """accelerator minibatch"""
    buffer_size: int = 50_000
    """accelerator replay buffer"""
    learning_starts: int = 5_000
    """env steps of uniform random actions before the accelerator learns"""
    utd: float = 0.25
    """gradient steps per env step (ManiSkill's SAC-RGBD baseline)"""
    policy_frequency: int = 1
    """SAC delay d: every d-th gradient step, d actor-and-temperature steps (CleanRL's); 1: one per gradient step"""
    hidden_dim: int = 256
    """width of the two hidden layers of the accelerator actor and of the critics"""
    cnn_features: int = 256
    """output width of each CNN (the accelerator's encoder, the transformer's frame encoder)"""

    # --- transformer actor ---
    context_len: int = 5
    """context length C: observations per window"""
    d_model: int = 256
    """transformer embedding width"""
    n_layers: int = 2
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
    """std of Gaussian noise added to the states (not the frames) of pushed windows, labelled on the noised state"""
    ascent: bool = False
    """after each BC step, also a step on SAC's actor loss with the accelerator's critics (Alg. 4)"""

    # --- stage switch ---
    switch_threshold: Optional[float] = None
    """switch once the transformer's eval reaches this (return; ManiSkill: success rate)"""
    switch_patience: Optional[int] = None
    """switch once the best of the last switch_patience evals does not beat the best before them"""
    switch_min_delta: float = 0.0
    """the improvement over the earlier best that counts for switch_patience (must be exceeded)"""

    # --- stage 2: online fine-tuning ---
    stage2_buffer_size: int = 30_000
    """stage-2 replay buffer"""
    stage2_batch_size: int = 256
    """stage-2 minibatch"""
    stage2_learning_starts: int = 5_000
    """stage-2 env steps during which the pretrained transformer acts (sampling) before any update"""
    stage2_critic_warmup: int = 0
    """stage-2 env steps after learning starts with critic updates only"""
    stage2_actor_lr: float = 3e-5
    """Adam learning rate of the pretrained transformer in stage 2 (fresh optimizer); measured with TD3 and re-checked
    with SAC on HalfCheetah-v4 (docs/results.md). The from-scratch baseline uses learning_rate"""
    stage2_anchor_steps: int = 0
    """stage-2 env steps over which a BC anchor to the frozen accelerator's Gaussian decays linearly to 0 (0: off;
    never for the from-scratch baseline): the transformer's actor loss gains lambda_t * mean|Q| / stage2_anchor_alpha
    * (MSE of the pre-tanh means + MSE of the log-stds, the BC loss), lambda_t = 1 - stage2_step / stage2_anchor_steps.
    Off by default: on HalfCheetah-v4 (TD3) it held the transformer while it acted, and the dip came when it ended (docs/results.md)"""
    stage2_anchor_alpha: float = 2.5
    """TD3+BC's alpha for the anchor: at lambda_t 1 the policy term weighs alpha / mean|Q| against the BC term"""
    stage2_carry_transitions: Optional[int] = None
    """stage-1 transitions, the newest, copied into the stage-2 replay buffer at the hand-over, so the critics
    keep training on the data they were fit to while the transformer's own arrives (default: half of
    stage2_buffer_size; 0: an empty buffer, the paper's stage 2). Measured on HalfCheetah-v4 to remove the
    hand-over dip (docs/results.md). Stage-1 checkpoints hold these transitions, so stage 2 can start from them"""

    # --- checkpoints ---
    checkpoint: Optional[str] = None
    """checkpoint to resume from, or a stage-1 checkpoint to start stage 2 from"""
    checkpoint_frequency: int = 50_000
    """env steps between periodic checkpoints (also written at the switch and the end)"""
    save_buffers: bool = False
    """also save the replay buffer in checkpoints (large; without it a resume refills it)"""

    # --- watching what was learned ---
    capture_video: bool = False
    """record one evaluation episode of each policy every video_frequency evaluations to runs/RUN/videos/"""
    video_frequency: int = 1
    """evaluations between recorded videos (with --capture-video)"""
    evaluate: bool = False
    """with --checkpoint: evaluate its policies on eval_episodes deterministic episodes and print the result;
    trains nothing and writes no checkpoint"""


# With --checkpoint, every field comes from the checkpoint unless given on the command line;
# these define the environment or the networks, so a conflicting flag is refused.
LOCKED_FIELDS = tuple(
    """
    env_id num_envs control_mode camera_size hidden_dim cnn_features context_len d_model n_layers n_heads d_ff dropout
    """.split()
)
# Settings of this command and machine, not of the experiment: always from the command line.
COMMAND_FIELDS = ("checkpoint", "device", "compile", "evaluate", "capture_video", "video_frequency")
# Value checks of validate(), by field.
POSITIVE_FIELDS = tuple(
    """
    num_envs eval_episodes num_eval_envs eval_frequency dense_eval_frequency log_frequency batch_size
    buffer_size policy_frequency hidden_dim context_len d_model n_layers n_heads d_ff bc_frequency
    bc_batch_size stage2_buffer_size stage2_batch_size checkpoint_frequency learning_rate q_learning_rate
    alpha_learning_rate bc_learning_rate stage2_actor_lr utd video_frequency camera_size cnn_features stage2_anchor_alpha
    """.split()
)
NON_NEGATIVE_FIELDS = tuple(
    """
    stage1_steps stage2_steps learning_starts bc_epochs dense_eval_steps stage2_learning_starts
    stage2_critic_warmup bc_state_noise switch_min_delta stage2_anchor_steps
    stage2_carry_transitions
    """.split()
)
LOSS_NAMES = ("qf_loss", "actor_loss", "alpha_loss", "bc_loss", "ascent_loss", "anchor_loss")


# shared: keep identical across scripts
class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


# shared: keep identical across scripts
class NonFiniteLoss(Exception):
    """A loss became NaN or inf: the run stops without saving."""


# shared: keep identical across scripts
class Interrupted(Exception):
    """SIGINT or SIGTERM arrived: at the next safe point the run saves a checkpoint and says how to resume."""


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
def parse_args(argv: list[str]) -> Args:
    """tyro's parser, with its boxed error message folded into one UsageError line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        if e.code in (0, None):
            raise
        lines = []
        for line in captured.getvalue().splitlines()[1:]:
            text = line.strip("│╭╮╰╯─ ")
            if not text or set(text) <= set("─"):
                break
            lines.append(text)
        raise UsageError(" ".join(lines) or "invalid command line (see --help)")


# shared: keep identical across scripts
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


# shared: keep identical across scripts
def import_maniskill():
    """Import ManiSkill (and SAPIEN) only for ids that need it; SAPIEN's fallback to its own Vulkan
    loader is harmless for an id lookup and would otherwise print two warning lines."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill ids)
        from mani_skill import logger as maniskill_logger
        from mani_skill.utils.registration import REGISTERED_ENVS
    if not any(isinstance(f, OnceFilter) for f in maniskill_logger.filters):
        maniskill_logger.addFilter(OnceFilter())
    return REGISTERED_ENVS


# shared: keep identical across scripts
class OnceFilter(logging.Filter):
    """Lets each distinct log message through once: ManiSkill logs its scene warnings (PullCube's "No
    initial pose set for actor builder of goal_region") again for every env it builds."""

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if message in self.seen:
            return False
        self.seen.add(message)
        return True


# shared: keep identical across scripts
def env_family(env_id: str) -> str:
    """'maniskill' for ManiSkill ids, 'gymnasium' for everything gymnasium can make."""
    if ":" in env_id:
        return "gymnasium"
    if "mani_skill" in sys.modules and env_id in import_maniskill():  # ManiSkill also registers with gymnasium
        return "maniskill"
    if env_id in gym.registry:
        return "gymnasium"
    try:
        registered = import_maniskill()
    except ImportError:
        raise UsageError(f"unknown env id '{env_id}' (not a gymnasium id; ManiSkill is not installed)")
    if env_id in registered:
        return "maniskill"
    raise UsageError(f"unknown env id '{env_id}'")


def family_defaults(family: str, cuda: bool) -> dict:
    """The device's defaults, applied to fields the user did not give: the paper's 50 GPU envs, or the one env
    per process of ManiSkill's CPU simulation. utd stays 0.25 on CPU: the same gradient steps per transition,
    whatever collects the transitions."""
    if family != "maniskill":
        return {}
    return dict(num_envs=50 if cuda else 1, num_eval_envs=16 if cuda else 1, eval_episodes=16 if cuda else 10)


def validate_images(args: Args, family: str) -> None:
    """What validate() cannot know: this script needs camera frames, and frames the CNN can take."""
    if family != "maniskill":
        raise UsageError(
            f"{args.env_id} is not a ManiSkill id: sac_accel_rgb.py learns from ManiSkill's cameras "
            "(for state observations use sac_accel_state.py)"
        )
    if args.camera_size < MIN_CAMERA_SIZE:
        raise UsageError(
            f"--camera-size {args.camera_size} is too small: the CNN's four poolings need frames of at least "
            f"{MIN_CAMERA_SIZE} pixels"
        )


# shared: keep identical across scripts
def resolve_args(
    args: Args, given: set[str], checkpoint_args: Optional[dict], cuda: bool, derived_before: tuple = ()
) -> tuple[Args, str, list[str]]:
    """Take the checkpoint's settings (or fill env-family defaults) where no flag was given, then validate.

    A default computed from another flag (the carry from the stage-2 buffer, the gymnasium eval envs from the
    episodes) is computed again at a resume unless it was given, now or when the run began (derived_before: the
    fields the checkpoint's run derived), so `--stage2-buffer-size` at a resume also resizes the carry.
    Returns the resolved args, the env family and the fields derived this time.
    """
    values = asdict(args)
    if checkpoint_args is not None:
        for name in LOCKED_FIELDS:
            if name in given and values[name] != checkpoint_args[name]:
                raise UsageError(
                    f"--{name.replace('_', '-')} {values[name]} conflicts with the checkpoint's "
                    f"{checkpoint_args[name]}; drop the flag to use the checkpoint's value"
                )
        for name, value in checkpoint_args.items():
            if name in values and name not in given and name not in COMMAND_FIELDS:
                values[name] = value
    family = env_family(values["env_id"])
    if checkpoint_args is None:
        for name, value in family_defaults(family, cuda).items():
            if name not in given:
                values[name] = value
    derivable = ("stage2_carry_transitions", "num_eval_envs") if family == "gymnasium" else ("stage2_carry_transitions",)
    derived = [n for n in derivable if n not in given and (checkpoint_args is None or n in derived_before)]
    if "num_eval_envs" in derived:
        values["num_eval_envs"] = values["eval_episodes"]
    if "stage2_carry_transitions" in derived or values["stage2_carry_transitions"] is None:  # None: an older checkpoint
        values["stage2_carry_transitions"] = values["stage2_buffer_size"] // 2
    args = Args(**values)
    validate(args)
    return args, family, derived


# shared: keep identical across scripts
def validate(a: Args) -> None:
    """Nonsense values get one clear line (a UsageError) instead of a failure deep inside the run."""
    for name in POSITIVE_FIELDS:
        if not getattr(a, name) > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be > 0 (got {getattr(a, name)})")
    for name in NON_NEGATIVE_FIELDS:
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
    if a.stage2_carry_transitions > a.stage2_buffer_size:
        raise UsageError(
            f"--stage2-carry-transitions {a.stage2_carry_transitions} is more than --stage2-buffer-size "
            f"{a.stage2_buffer_size} holds"
        )
    if a.bc_epochs > 0 and a.bc_batch_size > a.bc_frequency:
        raise UsageError(
            f"--bc-batch-size {a.bc_batch_size} is larger than the {a.bc_frequency} windows a BC round collects (--bc-frequency)"
        )
    if a.evaluate and a.checkpoint is None:
        raise UsageError("--evaluate needs --checkpoint PATH (the policies to evaluate)")
    if a.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda, but torch sees no CUDA device")


# ---------------------------------------------------------------------------------------
# Environments: ManiSkill with a camera, observations as (frame, state) on the training device
# ---------------------------------------------------------------------------------------
@dataclass
class Obs:
    """Observations of a batch (or windows of them): the camera frames and the proprioceptive states.

    Indexing applies to both over the leading dimensions, so obs[idx], windows[:, -1] and windows[:n] read as
    they do on the state scripts' tensors.
    """

    rgb: torch.Tensor  # uint8 [..., H, W, 3], as ManiSkill renders it
    state: torch.Tensor  # float32 [..., state_dim]

    def __getitem__(self, index) -> Obs:
        return Obs(self.rgb[index], self.state[index])

    @property
    def device(self) -> torch.device:
        return self.state.device

    def to(self, device: torch.device) -> Obs:
        return Obs(self.rgb.to(device), self.state.to(device))


# own version: ManiSkill with a camera, observations as Obs
class VecEnv:
    """ManiSkill vector env with a camera, in [-1, 1] action space, returning Obs on `device`.

    step() returns (next_obs, final_obs, reward, terminated, done, finished) where next_obs is the reset
    observation for envs whose episode ended, final_obs the true last observation o_{t+1}, and finished a
    host-side list of (env index, episode stats). The frames never leave the device: on a GPU no step copies
    an image to the host.
    """

    def __init__(
        self, env_id: str, num_envs: int, control_mode: str, camera_size: int, device: torch.device, render: bool = False
    ):
        self.num_envs, self.device = num_envs, device
        self.envs = make_maniskill_env(env_id, num_envs, control_mode, camera_size, device, render)
        spaces, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not isinstance(act_space, gym.spaces.Box):
            raise UsageError(
                f"{env_id} has a {type(act_space).__name__} action space; this script needs a continuous (Box) one"
            )
        self.frame_shape = tuple(spaces["rgb"].shape)  # (H, W, 3)
        self.state_dim, self.act_dim = int(spaces["state"].shape[0]), int(act_space.shape[0])
        # ignore_terminations: every episode lasts exactly this long, which sizes the buffers' final-frame store.
        from mani_skill.utils import gym_utils

        self.episode_len = int(gym_utils.find_max_episode_steps_value(self.envs) or 1)
        low, high = np.asarray(act_space.low, np.float32), np.asarray(act_space.high, np.float32)
        self.act_low = torch.as_tensor(low, device=device)
        self.act_half_range = torch.as_tensor((high - low) / 2, device=device)

    def observation(self, obs: dict) -> Obs:
        return Obs(obs["rgb"].to(self.device), obs["state"].to(self.device, torch.float32))

    def reset(self, seed: int) -> Obs:
        obs, _ = self.envs.reset(seed=seed)
        return self.observation(obs)

    def step(self, actions: torch.Tensor, host_actions: Optional[np.ndarray] = None):
        """actions in [-1, 1]; host_actions: unused (ManiSkill takes the device tensor), kept for env_step."""
        env_actions = self.act_low + (actions + 1) * self.act_half_range
        obs, reward, terminated, truncated, info = self.envs.step(env_actions)
        done = (terminated | truncated).to(self.device)
        obs = self.observation(obs)
        finished = []
        if "final_info" in info:
            final = self.observation(info["final_observation"])
            final_obs = Obs(
                torch.where(done[:, None, None, None], final.rgb, obs.rgb), torch.where(done[:, None], final.state, obs.state)
            )
            episode = info["final_info"]["episode"]
            mask = info["_final_info"].cpu().numpy()
            # Tasks without a success signal have no success_* entries: they are evaluated by return.
            stats = {k: episode[k].float().cpu().numpy() for k in ("success_once", "success_at_end") if k in episode}
            returns, lengths = episode["return"].float().cpu().numpy(), episode["episode_len"].cpu().numpy()
            for i in np.flatnonzero(mask):
                stats_i = {"return": float(returns[i]), "length": int(lengths[i])}
                finished.append((int(i), {**stats_i, **{k: float(v[i]) for k, v in stats.items()}}))
        else:
            final_obs = obs
        # ignore_terminations=True: ManiSkill episodes always bootstrap (terminated is all False).
        return obs, final_obs, reward.to(self.device, torch.float32), terminated.to(self.device, torch.float32), done, finished

    def render_first(self) -> np.ndarray:
        """The first env's current frame of the render camera, uint8 [H, W, 3] (made with render=True)."""
        return self.envs.render()[0].cpu().numpy()

    def render_fps(self) -> float:
        return float(self.envs.metadata.get("render_fps") or 30)

    def close(self):
        self.envs.close()


# own version: obs_mode rgb with one camera of --camera-size, flattened by ManiSkill
def make_maniskill_env(
    env_id: str, num_envs: int, control_mode: str, camera_size: int, device: torch.device, render: bool = False
):
    from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    sim_backend = "physx_cuda" if device.type == "cuda" else "physx_cpu"
    if sim_backend == "physx_cpu" and num_envs != 1:
        raise UsageError(
            f"ManiSkill on CPU (physx_cpu) simulates one env per instance: use --num-envs 1 "
            f"and --num-eval-envs 1 (got {num_envs})"
        )
    import_maniskill()
    # Without a Vulkan device SAPIEN's renderer logs three lines (from C++, to file descriptor 2) before it
    # fails, and the UsageError below says it in one: hold them back, and replay them if the env is made.
    held = tempfile.TemporaryFile()
    saved_stderr = os.dup(2)
    sys.stderr.flush()
    os.dup2(held.fileno(), 2)
    try:
        # render_backend "cpu" without CUDA: the default asks for a CUDA renderer and warns on every env.
        env = gym.make(
            env_id,
            num_envs=num_envs,
            obs_mode="rgb",
            control_mode=control_mode,
            sim_backend=sim_backend,
            render_backend="gpu" if device.type == "cuda" else "cpu",
            render_mode="rgb_array" if render else None,
            sensor_configs=dict(width=camera_size, height=camera_size),
        )
        if len(env.unwrapped._sensors) != 1:
            env.close()
            raise UsageError(f"{env_id} has {len(env.unwrapped._sensors)} cameras; this script reads exactly one")
        # ManiSkill's own flattening: {"rgb": uint8 [N, H, W, 3], "state": float [N, state_dim]}.
        env = FlattenRGBDObservationWrapper(env, rgb=True, depth=False, state=True)
    except UsageError:
        raise
    except RuntimeError as e:
        if "vk" in str(e).lower() or "vulkan" in str(e).lower():
            raise UsageError(
                f"ManiSkill needs a Vulkan device ({e}); on a machine without a GPU install Mesa's "
                "lavapipe >= 24.3 (Debian 12: apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)"
            )
        raise UsageError(f"cannot make ManiSkill env '{env_id}': {e}")
    except Exception as e:  # ManiSkill raises assorted types for bad controller names etc.
        raise UsageError(f"cannot make ManiSkill env '{env_id}': {e}")
    finally:
        sys.stderr.flush()
        os.dup2(saved_stderr, 2)
        os.close(saved_stderr)
    held.seek(0)
    sys.stderr.write(held.read().decode(errors="replace"))
    held.close()
    return ManiSkillVectorEnv(env, num_envs, ignore_terminations=True, record_metrics=True)


# ---------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


# shared: keep identical across scripts
def gaussian_head(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A head's output [..., 2 * act_dim] -> (pre-tanh mean, log-std), the log-std soft-clamped into
    [LOG_STD_MIN, LOG_STD_MAX] by tanh rescaling (CleanRL's, from SpinUp / Denis Yarats)."""
    mean, log_std = out.chunk(2, -1)
    return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)


# shared: keep identical across scripts
def sample_action(mean: torch.Tensor, log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(u), u = mean + std * eps (reparameterised), and log pi(a) [B] with the tanh correction
    (CleanRL's formula, its 1e-6 included). Written out: torch.distributions.Normal checks its arguments, a
    host sync per call."""
    eps = torch.randn_like(mean)
    action = torch.tanh(mean + log_std.exp() * eps)
    log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi) - torch.log(1 - action.pow(2) + 1e-6)
    return action, log_prob.sum(1)


class Encoder(nn.Module):
    """CNN: frames uint8 [B, H, W, 3] -> features [B, features]. ManiSkill's SAC-RGBD baseline encoder: 3x3
    convolutions of 16, 32, 64, 64 channels, each followed by max-pooling (by 2, 2, 2, 2; the first by 4 from 128
    pixels, as the baseline does, so 64x64 and 128x128 frames both end on a 4x4x64 map), a 1x1 convolution, then
    a linear layer with ReLU on the flattened map (its size computed for the camera size)."""

    def __init__(self, camera_size: int, features: int):
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(4, 4) if camera_size >= 128 else nn.MaxPool2d(2, 2),
            nn.Conv2d(16, 32, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, 2),
            nn.Conv2d(32, 64, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, 2),
            nn.Conv2d(64, 64, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, 2),
            nn.Conv2d(64, 64, 1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, 3, camera_size, camera_size)).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, features), nn.ReLU())

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.fc(self.cnn(rgb.permute(0, 3, 1, 2).float() / 255))


class Actor(nn.Module):
    """Accelerator actor pi_phi: encoded o_t (CNN features, state) -> (pre-tanh mean, log-std) of a tanh-squashed
    Gaussian over [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 2 * act_dim),
        )

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_head(self.net(obs))


# own version: reads the shared CNN encoder's features and the state
class QNetwork(nn.Module):
    """Critic head Q_phi(o_t, a) on the encoded last observation of a window (CNN features, state)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], 1)).squeeze(1)


# shared: keep identical across scripts
def encode_last_token(encoder: nn.TransformerEncoder, x: torch.Tensor, causal_mask: torch.Tensor) -> torch.Tensor:
    """encoder(x, causal mask)[:, -1] of a pre-norm encoder, [B, C, d] -> [B, d], for less: the actor reads only the
    last token, and under the causal mask that token's query sees every key, so the top layer computes attention
    and feed-forward for that one query (forward and backward: 0.66 of the time for a 1-layer actor, 0.55 for a
    2-layer one, benchmarks/last_token_cost.py)."""
    *lower, top = encoder.layers
    for layer in lower:
        x = layer(x, src_mask=causal_mask, is_causal=True)
    h = top.norm1(x)
    y = x[:, -1:] + top.dropout1(top.self_attn(h[:, -1:], h, h, need_weights=False)[0])
    y = y + top.dropout2(top.linear2(top.dropout(top.activation(top.linear1(top.norm2(y))))))
    return y[:, 0]


# own version: each frame embedded by its own CNN, joined with its state
class TransformerActor(nn.Module):
    """Transformer actor pi_theta: window (frames [B, C, H, W, 3], states [B, C, state_dim]) -> (pre-tanh mean,
    log-std) from the last token. Each frame is embedded by the transformer's own CNN, one for all C slots,
    and joined with its step's state before the projection to d_model."""

    def __init__(
        self,
        camera_size: int,
        cnn_features: int,
        state_dim: int,
        out_dim: int,
        context_len: int,
        d_model: int,
        n_layers: int,
        n_heads: int,
        d_ff: int,
        dropout: float,
    ):
        super().__init__()
        self.frame_encoder = Encoder(camera_size, cnn_features)
        self.embed = nn.Linear(cnn_features + state_dim, d_model)
        self.pos_embed = nn.Parameter(torch.randn(1, context_len, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, d_ff, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, out_dim)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(context_len), persistent=False)

    def features(self, windows: Obs) -> torch.Tensor:
        batch, context_len = windows.state.shape[:2]
        frames = self.frame_encoder(windows.rgb.flatten(0, 1)).view(batch, context_len, -1)
        x = self.embed(torch.cat([frames, windows.state], 2)) + self.pos_embed
        return self.norm(encode_last_token(self.encoder, x, self.causal_mask))

    def forward(self, windows: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_head(self.head(self.features(windows)))


# shared: keep identical across scripts
class Temperature(nn.Module):
    """SAC's learned temperature alpha = exp(log_alpha), from log_alpha 0 (alpha 1, as CleanRL and ManiSkill)."""

    def __init__(self):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.zeros(1))

    def forward(self) -> torch.Tensor:
        return self.log_alpha.exp()


# shared: keep identical across scripts
@torch.no_grad()
def soft_update(target: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta' for all tensors in one fused foreach kernel
    (target.lerp_(online, tau) is exactly that), instead of a Python loop over parameters."""
    torch._foreach_lerp_(target, online, tau)


# ---------------------------------------------------------------------------------------
# Windows and buffers
# ---------------------------------------------------------------------------------------
def repeat_step(obs: torch.Tensor, context_len: int) -> torch.Tensor:
    """[N, ...] -> [N, C, ...]: C copies of each entry (a window padded with its first observation)."""
    return obs[:, None].expand(-1, context_len, *obs.shape[1:]).clone()


def append_step(window: torch.Tensor, newest: torch.Tensor) -> torch.Tensor:
    """[N, C, ...], [N, ...] -> the window one step on: oldest dropped, newest last."""
    return torch.cat([window[:, 1:], newest[:, None]], 1)


# own version: windows of Obs (frames and states)
class ContextWindow:
    """Rolling windows of the last C observations (frames and states) of each env's current episode.

    On reset (and after each episode end) all C slots hold the episode's first observation: left padding with
    o_0, never a window across episodes, and never C copies of the current frame later in the episode.
    """

    def __init__(self, first_obs: Obs, context_len: int):
        self.windows = Obs(repeat_step(first_obs.rgb, context_len), repeat_step(first_obs.state, context_len))

    def advance(self, next_obs: Obs, done: torch.Tensor) -> None:
        """next_obs: the observation the env returned (the reset observation where done)."""
        C = self.windows.state.shape[1]
        rgb = torch.where(
            done[:, None, None, None, None], repeat_step(next_obs.rgb, C), append_step(self.windows.rgb, next_obs.rgb)
        )
        state = torch.where(
            done[:, None, None], repeat_step(next_obs.state, C), append_step(self.windows.state, next_obs.state)
        )
        self.windows = Obs(rgb, state)


# own version: uint8 frame windows with their states
class TrajectoryBuffer:
    """T: (window, label) pairs for behaviour cloning, cleared after each BC round; frames as uint8."""

    def __init__(
        self, capacity: int, context_len: int, frame_shape: tuple, state_dim: int, label_dim: int, device: torch.device
    ):
        self.windows = Obs(
            torch.zeros(capacity, context_len, *frame_shape, dtype=torch.uint8, device=device),
            torch.zeros(capacity, context_len, state_dim, device=device),
        )
        self.labels = torch.zeros(capacity, label_dim, device=device)
        self.size = 0

    def add(self, windows: Obs, labels: torch.Tensor) -> None:
        n = windows.state.shape[0]
        if self.size + n > self.labels.shape[0]:
            raise RuntimeError("trajectory buffer overflow: BC rounds must clear T every bc_frequency steps")
        self.windows.rgb[self.size : self.size + n] = windows.rgb
        self.windows.state[self.size : self.size + n] = windows.state
        self.labels[self.size : self.size + n] = labels
        self.size += n

    def clear(self) -> None:
        self.size = 0


# own version: observations are Obs (frame and state)
@dataclass
class Batch:
    obs: Obs  # o_t                     frames [B, H, W, 3], states [B, state_dim]
    next_obs: Obs  # o_{t+1}                 (the same)
    actions: torch.Tensor  # a_t in [-1, 1]          [B, act_dim]
    rewards: torch.Tensor  # r_t                     [B]
    terminations: torch.Tensor  # 1 if o_{t+1} is terminal [B]
    windows: Obs  # w_t                     frames [B, C, H, W, 3], states [B, C, state_dim]
    next_windows: Obs  # w_{t+1}                 (the same)


# own version: each frame stored once, final frames in a side store
class ReplayBuffer:
    """Ring buffer of transitions with each frame stored once, as uint8; windows gathered by index.

    Slot k holds o_t (frame and state), a_t, r_t, terminated, whether the episode ended there, its episode id and
    step in episode; not o_{t+1}. That is the same env's next slot (the N envs write N consecutive slots per
    step), unless the episode ended at t: then the next slot holds the next episode's reset observation, and the
    true final observation goes to a side store, one entry per episode end, which slot k points to. Every
    ManiSkill episode lasts episode_len steps (ignore_terminations), so the side store needs capacity /
    episode_len + 2N entries: it is written in order of episode ends and overwrites an entry only after the
    slot pointing to it is gone. A step's slots are sampled from the next step on, once their o_{t+1} is stored.

    A resume resets the envs, so the next slot of the newest saved step would hold another episode's first frame:
    the buffer keeps that step's o_{t+1} (`pending_*`), and `load_state_dict` ends its episodes there, the true
    o_{t+1} in N side-store entries made for them (`seal`), so no transition ever pairs frames of two episodes.

    Windows as in the state scripts' buffer: a slot k steps back belongs to the window only if it holds the same
    episode id and step s-k; otherwise the window is padded with the earliest slot that does.

    The buffer lives on `storage` (the training device when it has room, see buffer_storage) and samples
    batches onto `device`.
    """

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple,
        state_dim: int,
        act_dim: int,
        num_envs: int,
        episode_len: int,
        device: torch.device,
        storage: Optional[torch.device] = None,
    ):
        self.num_envs, self.episode_len = num_envs, episode_len
        self.capacity = math.ceil(capacity / num_envs) * num_envs
        self.device, self.storage = device, storage or device
        on = self.storage
        self.rgb = torch.zeros(self.capacity, *frame_shape, dtype=torch.uint8, device=on)
        self.state = torch.zeros(self.capacity, state_dim, device=on)
        self.actions = torch.zeros(self.capacity, act_dim, device=on)
        self.rewards = torch.zeros(self.capacity, device=on)
        self.terminations = torch.zeros(self.capacity, device=on)
        self.dones = torch.zeros(self.capacity, dtype=torch.bool, device=on)
        self.episode_ids = torch.full((self.capacity,), -1, dtype=torch.long, device=on)
        self.episode_steps = torch.zeros(self.capacity, dtype=torch.long, device=on)
        # Side store of final observations; its extra last row takes the writes of envs whose episode goes on,
        # so that an add needs no host sync to find the envs that finished.
        self.final_capacity = math.ceil(self.capacity / episode_len) + 2 * num_envs
        self.final_rgb = torch.zeros(self.final_capacity + 1, *frame_shape, dtype=torch.uint8, device=on)
        self.final_state = torch.zeros(self.final_capacity + 1, state_dim, device=on)
        self.final_entry = torch.zeros(self.capacity, dtype=torch.long, device=on)
        self.final_pos = torch.zeros((), dtype=torch.long, device=on)
        self.pending_rgb = torch.zeros(num_envs, *frame_shape, dtype=torch.uint8, device=on)  # o_{t+1} of the newest step
        self.pending_state = torch.zeros(num_envs, state_dim, device=on)
        self.pos, self.stored = 0, 0

    @property
    def size(self) -> int:
        """Transitions that can be sampled: all stored ones but the newest step's."""
        return max(self.stored - self.num_envs, 0)

    def add(self, obs: Obs, final_obs: Obs, actions, rewards, terminations, done, episode_ids, episode_steps) -> None:
        """obs: o_t; final_obs: o_{t+1} where the episode ended (read only there); done: it ended."""
        on = self.storage
        s = slice(self.pos, self.pos + self.num_envs)
        done = done.to(on)
        self.rgb[s], self.state[s] = obs.rgb.to(on), obs.state.to(on)
        self.actions[s], self.rewards[s], self.terminations[s] = actions.to(on), rewards.to(on), terminations.to(on)
        self.dones[s], self.episode_ids[s], self.episode_steps[s] = done, episode_ids.to(on), episode_steps.to(on)
        ends = done.long()
        entry = torch.where(done, (self.final_pos + ends.cumsum(0) - 1) % self.final_capacity, self.final_capacity)
        self.final_rgb[entry], self.final_state[entry] = final_obs.rgb.to(on), final_obs.state.to(on)
        self.final_entry[s] = entry
        self.final_pos += ends.sum()
        self.pending_rgb.copy_(final_obs.rgb), self.pending_state.copy_(final_obs.state)  # o_{t+1} for every env
        self.pos = (self.pos + self.num_envs) % self.capacity
        self.stored = min(self.stored + self.num_envs, self.capacity)

    def window_slots(self, idx: torch.Tensor, context_len: int) -> torch.Tensor:
        """Slot indices [B, C] of the windows ending at slots idx (oldest first)."""
        back = torch.arange(context_len - 1, -1, -1, device=self.storage)  # C-1, ..., 0
        candidates = (idx[:, None] - back * self.num_envs) % self.capacity
        valid = (self.episode_ids[candidates] == self.episode_ids[idx, None]) & (
            self.episode_steps[candidates] == self.episode_steps[idx, None] - back
        )
        # Steps back that are available contiguously: count valid slots from the newest one.
        reach = valid.flip(1).long().cumprod(1).sum(1) - 1
        offsets = torch.minimum(back[None], reach[:, None])
        return (idx[:, None] - offsets * self.num_envs) % self.capacity

    def next_obs_of(self, idx: torch.Tensor) -> Obs:
        """o_{t+1} of the transitions at slots idx: the same env's next slot, or the side store at an episode end."""
        following = (idx + self.num_envs) % self.capacity
        done, entry = self.dones[idx], self.final_entry[idx]
        rgb = torch.where(done[:, None, None, None], self.final_rgb[entry], self.rgb[following])
        state = torch.where(done[:, None], self.final_state[entry], self.state[following])
        return Obs(rgb, state)

    def sample(self, batch_size: int, context_len: int) -> Batch:
        newest = self.pos - self.num_envs - 1  # the newest slot whose o_{t+1} is stored
        idx = (newest - torch.randint(0, self.size, (batch_size,), device=self.storage)) % self.capacity
        obs, next_obs = Obs(self.rgb[idx], self.state[idx]), self.next_obs_of(idx)
        if context_len == 1:  # the CNN accelerator: views, no copies
            windows, next_windows = obs[:, None], next_obs[:, None]
        else:
            slots = self.window_slots(idx, context_len)
            windows = Obs(self.rgb[slots], self.state[slots])
            next_windows = Obs(append_step(windows.rgb, next_obs.rgb), append_step(windows.state, next_obs.state))
        d = self.device
        return Batch(
            obs.to(d),
            next_obs.to(d),
            self.actions[idx].to(d),
            self.rewards[idx].to(d),
            self.terminations[idx].to(d),
            windows.to(d),
            next_windows.to(d),
        )

    KEYS = ("rgb", "state", "actions", "rewards", "terminations", "dones", "episode_ids", "episode_steps")
    FINAL_KEYS = ("final_rgb", "final_state", "final_entry", "final_pos", "pending_rgb", "pending_state")

    def copy_newest(self, source: ReplayBuffer, count: int) -> int:
        """Fill this (empty) buffer with the newest `count` transitions of `source`, oldest first; returns how
        many were copied (whole env steps). Episode ids and steps come along, and the copy keeps each env's
        slots N apart, so windows are gathered as in `source`: within one episode, and continuing into the
        transitions the same episodes add next. The newest step's slots come too: their o_{t+1} is the first
        observation this buffer is given. Their final observations get entries of this side store."""
        count = min(count, source.stored, self.capacity) // self.num_envs * self.num_envs
        slots = (source.pos - count + torch.arange(count, device=source.storage)) % source.capacity
        for k in self.KEYS:
            getattr(self, k)[:count] = getattr(source, k)[slots].to(self.storage)
        ended = self.dones[:count].nonzero().squeeze(1)  # one host sync, once per run
        from_entry = source.final_entry[slots[ended.to(source.storage)]]
        self.final_rgb[: len(ended)] = source.final_rgb[from_entry].to(self.storage)
        self.final_state[: len(ended)] = source.final_state[from_entry].to(self.storage)
        self.final_entry[:count] = self.final_capacity
        self.final_entry[ended] = torch.arange(len(ended), device=self.storage)
        self.final_pos.fill_(len(ended))
        self.pending_rgb.copy_(source.pending_rgb), self.pending_state.copy_(source.pending_state)
        self.pos, self.stored = count % self.capacity, count
        return count

    def newest(self, count: int) -> ReplayBuffer:
        """A buffer of just the newest `count` transitions: what a stage-1 checkpoint keeps for the carry."""
        size = max(min(count, self.stored) // self.num_envs * self.num_envs, self.num_envs)
        shape = (tuple(self.rgb.shape[1:]), self.state.shape[1], self.actions.shape[1], self.num_envs, self.episode_len)
        newest = ReplayBuffer(size, *shape, self.device, storage=self.storage)
        newest.copy_newest(self, count)
        return newest

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in self.KEYS + self.FINAL_KEYS}, "pos": self.pos, "stored": self.stored}

    def load_state_dict(self, state: dict) -> None:
        """Restore a saved buffer for a resume, whose envs start new episodes: the newest step's are sealed."""
        if state["rgb"].shape != self.rgb.shape:
            raise ValueError(f"saved buffer holds {tuple(state['rgb'].shape)} rgb, this one {tuple(self.rgb.shape)}")
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                setattr(self, k, v.to(self.storage).clone())  # the side store keeps its saved size (seal grows it)
        self.final_capacity = self.final_rgb.shape[0] - 1
        self.pos, self.stored = state["pos"], state["stored"]
        if "pending_rgb" in state:  # older checkpoints did not keep o_{t+1} of the newest step
            self.seal()

    def seal(self) -> None:
        """End the newest step's unfinished episodes with their true o_{t+1}: N side-store entries inserted at the
        write position, so the ring keeps its order and the N extra episode ends never overwrite a live entry."""
        if self.stored == 0:
            return
        n, at = self.num_envs, int(self.final_pos) % self.final_capacity
        newest = torch.arange(self.pos - n, self.pos, device=self.storage) % self.capacity
        shift = lambda t, rows: torch.cat([t[:at], rows, t[at:]])  # noqa: E731
        self.final_rgb, self.final_state = shift(self.final_rgb, self.pending_rgb), shift(self.final_state, self.pending_state)
        self.final_entry = torch.where(self.final_entry >= at, self.final_entry + n, self.final_entry)
        open_ = ~self.dones[newest]
        self.final_entry[newest[open_]] = at + torch.arange(n, device=self.storage)[open_]
        self.dones[newest] = True
        self.final_capacity += n
        self.final_pos = torch.tensor(at + n, device=self.storage)

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.state_dict().values() if isinstance(t, torch.Tensor))


def window_buffer_bytes(context_len: int, frame_shape: tuple, state_dim: int, act_dim: int) -> int:
    """Bytes per transition of the layout this buffer avoids (the method's authors' code): w_t and w_{t+1} as
    C-frame float32 windows, with the action, reward and done."""
    return 2 * context_len * (math.prod(frame_shape) + state_dim) * 4 + (act_dim + 2) * 4


def describe_buffer(rb: ReplayBuffer, name: str, context_len: int) -> str:
    frame_shape, state_dim, act_dim = tuple(rb.rgb.shape[1:]), rb.state.shape[1], rb.actions.shape[1]
    return (
        f"  {name}: {rb.nbytes() // rb.capacity} bytes per transition, {rb.nbytes() / 2**20:.1f} MiB for "
        f"{rb.capacity} transitions on {rb.storage.type}; C-frame float32 windows would take "
        f"{window_buffer_bytes(context_len, frame_shape, state_dim, act_dim)} bytes per transition"
    )


def make_replay_buffer(capacity: int, envs: VecEnv, device: torch.device) -> ReplayBuffer:
    """On the training device if the buffer takes at most half of its free memory, else on the host (sized on
    the meta device first, which allocates nothing)."""
    shape = (envs.frame_shape, envs.state_dim, envs.act_dim, envs.num_envs, envs.episode_len)
    storage = device
    if device.type == "cuda":
        nbytes = ReplayBuffer(capacity, *shape, device, storage=torch.device("meta")).nbytes()
        if nbytes > torch.cuda.mem_get_info(device)[0] // 2:
            storage = torch.device("cpu")
    return ReplayBuffer(capacity, *shape, device, storage=storage)


# ---------------------------------------------------------------------------------------
# Learner: all networks and optimizers of both stages
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
def adam(params, lr: float) -> torch.optim.Adam:
    """The fused kernel: about 10% faster than the default per-parameter loop for these nets on CPU."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class Learner:
    def __init__(self, args: Args, state_dim: int, act_dim: int, device: torch.device):
        encoded_dim = args.cnn_features + state_dim

        def critic():
            return QNetwork(encoded_dim, act_dim, args.hidden_dim).to(device)

        def transformer():
            return TransformerActor(
                args.camera_size,
                args.cnn_features,
                state_dim,
                2 * act_dim,
                args.context_len,
                args.d_model,
                args.n_layers,
                args.n_heads,
                args.d_ff,
                args.dropout,
            ).to(device)

        # Alg. 1, lines 1-2: the CNN encoder, accelerator actor, twin critics with targets, transformer; SAC has
        # no target actors, and the critic targets read the online encoder.
        self.encoder = Encoder(args.camera_size, args.cnn_features).to(device)
        self.actor = Actor(encoded_dim, act_dim, args.hidden_dim).to(device)
        self.qf1, self.qf2, self.qf1_target, self.qf2_target = critic(), critic(), critic(), critic()
        self.transformer = transformer()
        self.temperature = Temperature().to(device)
        self.target_entropy = -float(act_dim)
        for target, online in [(self.qf1_target, self.qf1), (self.qf2_target, self.qf2)]:
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)
        # Dropout only inside updates: the transformer acts (and samples the critics' next actions) in eval mode.
        self.transformer.eval()
        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)
        # The encoder is trained by the critic loss only: it sits here, once, and nowhere else.
        self.q_optimizer = adam(
            [*self.encoder.parameters(), *self.qf1.parameters(), *self.qf2.parameters()], args.q_learning_rate
        )
        self.alpha_optimizer = adam(self.temperature.parameters(), args.alpha_learning_rate)
        # Stage 1: the BC optimizer (and Alg. 4's ascent optimizer); stage 2: a fresh Adam.
        self.transformer_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate)
        self.ascent_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate) if args.ascent else None
        # Parameter lists for the foreach soft updates, built once.
        self.critic_params = [*self.qf1.parameters(), *self.qf2.parameters()]
        self.critic_target_params = [*self.qf1_target.parameters(), *self.qf2_target.parameters()]
        if args.compile:
            for net in (self.encoder, self.actor, self.qf1, self.qf2, self.qf1_target, self.qf2_target, self.transformer):
                net.compile()

    def encode(self, obs: Obs) -> torch.Tensor:
        """o_t -> [CNN features, state], what the accelerator's actor and critics read."""
        return torch.cat([self.encoder(obs.rgb), obs.state], 1)

    def hand_over(self, actor_lr: float, keep_accelerator: bool = False) -> None:
        """Alg. 2, line 1: keep the critics (their encoder included), their targets and Adam state, and the
        temperature with its Adam state (never reset); drop pi_phi, or with the
        stage-2 anchor keep it frozen (no optimizer: it only labels).

        The transformer gets a fresh Adam: BC and policy gradients differ in scale.
        """
        if keep_accelerator:
            self.actor.requires_grad_(False)
        else:
            self.actor = None
        self.actor_optimizer = self.ascent_optimizer = None
        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)

    def policies(self, stage1: bool) -> dict[str, Callable]:
        """Deterministic policies on windows (Obs [N, C, ...]), tanh of the Gaussian's mean: the transformer and,
        in stage 1, the accelerator, which reads the window's last observation."""
        self.transformer.eval()
        transformer = self.transformer
        policies = {"transformer": lambda windows: torch.tanh(transformer(windows)[0])}
        if stage1:
            actor = self.actor
            policies["accelerator"] = lambda windows: torch.tanh(actor(self.encode(windows[:, -1]))[0])
        return policies

    def set_learning_rates(self, args: Args, stage: int, from_scratch: bool) -> None:
        """Adam's load_state_dict restores the saved learning rates: the resolved args win (they equal the
        checkpoint's unless a flag was given)."""
        rates = {
            "actor_optimizer": args.learning_rate,
            "q_optimizer": args.q_learning_rate,
            "alpha_optimizer": args.alpha_learning_rate,
            "transformer_optimizer": args.bc_learning_rate if stage == 1 else stage2_actor_lr(args, from_scratch),
            "ascent_optimizer": args.bc_learning_rate,
        }
        for name, lr in rates.items():
            optimizer = getattr(self, name)
            if optimizer is not None:
                for group in optimizer.param_groups:
                    group["lr"] = lr

    MODULES = ("encoder", "actor", "qf1", "qf2", "qf1_target", "qf2_target", "transformer", "temperature")
    OPTIMIZERS = ("actor_optimizer", "q_optimizer", "alpha_optimizer", "transformer_optimizer", "ascent_optimizer")

    def state_dict(self) -> dict:
        items = {n: getattr(self, n) for n in self.MODULES + self.OPTIMIZERS}
        return {n: m.state_dict() for n, m in items.items() if m is not None}

    def load_state_dict(self, state: dict) -> None:
        for name in self.MODULES + self.OPTIMIZERS:
            obj = getattr(self, name)
            if obj is not None and name in state:
                obj.load_state_dict(state[name])


# shared: keep identical across scripts
def stage2_actor_lr(args: Args, from_scratch: bool) -> float:
    """stage2_actor_lr is tuned for a pretrained transformer (the hand-over dip); the
    from-scratch baseline trains its random transformer at the usual learning_rate."""
    return args.learning_rate if from_scratch else args.stage2_actor_lr


# shared: keep identical across scripts
def anchor_weight(args: Args, stage2_step: int, from_scratch: bool) -> float:
    """lambda_t of stage 2's BC anchor to the frozen accelerator: 1 at the switch, linearly down to 0 at
    stage2_anchor_steps; 0 when the anchor is off and for the from-scratch baseline (no accelerator)."""
    if from_scratch or args.stage2_anchor_steps == 0:
        return 0.0
    return max(0.0, 1.0 - stage2_step / args.stage2_anchor_steps)


# shared: keep identical across scripts
def keeps_accelerator(args: Args, from_scratch: bool) -> bool:
    """Whether stage 2 keeps the accelerator's actor, frozen: only to anchor the transformer to it."""
    return args.stage2_anchor_steps > 0 and not from_scratch


# ---------------------------------------------------------------------------------------
# Updates
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
class LossMonitor:
    """Running sum of each loss on the device: one NaN or inf makes its sum non-finite for good.

    One in-place add per loss and no host sync; the sums travel to the host with the actions,
    once per env step (see env_step).
    """

    def __init__(self, names: tuple[str, ...], device: torch.device):
        self.names = names
        self.sums = torch.zeros(len(names), device=device)
        self._slots = {name: self.sums[i] for i, name in enumerate(names)}  # views into sums

    def watch(self, name: str, loss: torch.Tensor) -> None:
        self._slots[name].add_(loss.detach())

    def bad(self, host_sums: Optional[np.ndarray] = None) -> list[str]:
        sums = self.sums.cpu().numpy() if host_sums is None else host_sums
        return [name for name, value in zip(self.names, sums) if not np.isfinite(value)]

    def check(self, host_sums: Optional[np.ndarray] = None) -> None:
        bad = self.bad(host_sums)
        if bad:
            raise NonFiniteLoss(", ".join(bad))


def sac_critic_update(
    learner: Learner, batch: Batch, policy: nn.Module, args: Args, monitor: LossMonitor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Returns the loss, Q1's values and the encoded o_t, detached, for the actor step to reuse."""
    # Alg. 1 lines 10-13 / Alg. 2 lines 5-8, for SAC: clipped double-Q soft target, a' sampled from the policy:
    # the accelerator on the encoded o_{t+1}, or the transformer on w_{t+1}.
    with torch.no_grad():
        next_encoded = learner.encode(batch.next_obs)
        next_input = batch.next_windows if policy is learner.transformer else next_encoded
        next_actions, next_log_pi = sample_action(*policy(next_input))
        next_q = torch.min(learner.qf1_target(next_encoded, next_actions), learner.qf2_target(next_encoded, next_actions))
        next_q = next_q - learner.temperature() * next_log_pi
        # Truncation is not termination: only true terminal states stop the bootstrap.
        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q
    encoded = learner.encode(batch.obs)  # with gradients: the critic loss trains the encoder
    qf1_values = learner.qf1(encoded, batch.actions)
    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(encoded, batch.actions), target_q)
    monitor.watch("qf_loss", qf_loss)
    learner.q_optimizer.zero_grad()
    qf_loss.backward()
    learner.q_optimizer.step()
    return qf_loss.detach(), qf1_values.detach(), encoded.detach()  # reduced only when logged


def sac_actor_loss(
    learner: Learner, actor: nn.Module, encoded: torch.Tensor, actor_input, anchor: float = 0.0, anchor_alpha: float = 2.5
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """SAC's policy loss E[alpha log pi(a|.) - min_i Q_i(o_t, a)], a sampled (reparameterised), alpha fixed;
    log pi for the temperature step; and the anchor's stats. encoded: o_t through the critics' encoder,
    detached, so this loss never moves the encoder."""
    output = actor(actor_input)
    actions, log_pi = sample_action(*output)
    q = torch.min(learner.qf1(encoded, actions), learner.qf2(encoded, actions))
    loss = (learner.temperature().detach() * log_pi - q).mean()
    if anchor == 0:
        return loss, log_pi, {}
    # Stage 2's BC anchor: stay near the frozen accelerator's Gaussian on o_t while lambda_t decays, weighed
    # against Q as TD3+BC does (alpha / mean|Q|), so the same anchor fits any reward scale.
    with torch.no_grad():
        label = torch.cat(learner.actor(encoded), 1)
    anchor_loss = bc_loss_of(output, label)
    loss = loss + anchor * q.abs().mean().detach() / anchor_alpha * anchor_loss
    return loss, log_pi, {"anchor_loss": anchor_loss, "anchor_weight": torch.tensor(anchor)}


def sac_actor_update(
    learner: Learner,
    actor: nn.Module,
    optimizer: torch.optim.Optimizer,
    encoded: torch.Tensor,
    actor_input,
    monitor: LossMonitor,
    anchor: float = 0.0,
    anchor_alpha: float = 2.5,
) -> dict:
    # Alg. 1 lines 17-18 / Alg. 2 lines 10-11, for SAC: the policy step, then the temperature step toward the
    # target entropy on the same sample (Stable-Baselines3's way; CleanRL draws a second one).
    actor_loss, log_pi, anchor_stats = sac_actor_loss(learner, actor, encoded, actor_input, anchor, anchor_alpha)
    monitor.watch("actor_loss", actor_loss)
    if anchor_stats:
        monitor.watch("anchor_loss", anchor_stats["anchor_loss"])
    optimizer.zero_grad()
    actor_loss.backward()
    optimizer.step()
    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()
    monitor.watch("alpha_loss", alpha_loss)
    learner.alpha_optimizer.zero_grad()
    alpha_loss.backward()
    learner.alpha_optimizer.step()
    stats = {"actor_loss": actor_loss.detach(), "alpha_loss": alpha_loss.detach(), "alpha": learner.temperature().detach()}
    return {**stats, **{k: v.detach() for k, v in anchor_stats.items()}}


# shared: keep identical across scripts
def bc_loss_of(output: tuple[torch.Tensor, torch.Tensor], labels: torch.Tensor) -> torch.Tensor:
    """Alg. 3's MSE for a Gaussian policy: the pre-tanh mean and the log-std to the accelerator's (labels
    [B, 2 * act_dim]: mean, then log-std)."""
    mean, log_std = output
    label_mean, label_log_std = labels.chunk(2, 1)
    return F.mse_loss(mean, label_mean) + F.mse_loss(log_std, label_log_std)


def bc_round(learner: Learner, trajectories: TrajectoryBuffer, args: Args, monitor: LossMonitor) -> dict:
    """Alg. 3 (and optionally Alg. 4): bc_epochs shuffled passes over T, then clear T. No target transformer:
    SAC has no target actor, so Alg. 3, line 5 has nothing to update."""
    transformer = learner.transformer
    windows, labels = trajectories.windows[: trajectories.size], trajectories.labels[: trajectories.size]
    with torch.no_grad():  # held-out figure: T is fresh, the transformer has not seen it yet
        transformer.eval()
        # In minibatches: C frames per window through the CNN at once would take gigabytes for a full T.
        fresh_loss = (
            sum(
                bc_loss_of(transformer(windows[i : i + args.bc_batch_size]), labels[i : i + args.bc_batch_size])
                * labels[i : i + args.bc_batch_size].shape[0]
                for i in range(0, trajectories.size, args.bc_batch_size)
            )
            / trajectories.size
        )
    transformer.train()
    losses, ascent_losses = [], []
    for _ in range(args.bc_epochs):
        order = torch.randperm(trajectories.size, device=labels.device)
        for start in range(0, trajectories.size, args.bc_batch_size):
            idx = order[start : start + args.bc_batch_size]
            w, y = windows[idx], labels[idx]
            # Alg. 3, lines 2-4: MSE to the accelerator's noise-free mean and log-std.
            bc_loss = bc_loss_of(transformer(w), y)
            monitor.watch("bc_loss", bc_loss)
            learner.transformer_optimizer.zero_grad()
            bc_loss.backward()
            learner.transformer_optimizer.step()
            losses.append(bc_loss.detach())
            if args.ascent:
                # Alg. 4, lines 2-5, for SAC: a step on SAC's actor loss of pi_theta(w) on the same minibatch.
                with torch.no_grad():
                    encoded = learner.encode(w[:, -1])
                ascent_loss, _, _ = sac_actor_loss(learner, transformer, encoded, w)
                monitor.watch("ascent_loss", ascent_loss)
                learner.ascent_optimizer.zero_grad()
                ascent_loss.backward()
                learner.ascent_optimizer.step()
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
# shared: keep identical across scripts
@torch.no_grad()
def evaluate(
    policy: Callable, envs: VecEnv, num_episodes: int, context_len: int, seed: int, video: Optional[str] = None
) -> list[dict]:
    """Deterministic actions; each eval env runs its share of episodes from a seeded reset. Returns the
    episodes' stats (return, length, and on ManiSkill success_once, success_at_end).

    `policy` maps windows [N, C, obs_dim] to actions, padded and reset exactly as in training. With `video`
    (a path), the first env's first episode is recorded there: rendering reads the simulator, never
    changes it, so the episodes are the same with and without a video.
    """
    obs = envs.reset(seed=seed)
    window = ContextWindow(obs, context_len)
    # Each env's share is fixed before any episode ends (the first num_episodes % N envs run one more), so short
    # episodes, early failures on tasks that terminate, are not favoured over long ones.
    quotas = num_episodes // envs.num_envs + (np.arange(envs.num_envs) < num_episodes % envs.num_envs)
    counts = np.zeros(envs.num_envs, dtype=np.int64)
    episodes = []
    frames = [envs.render_first()] if video else None
    while len(episodes) < num_episodes:
        next_obs, _, _, _, done, finished = envs.step(policy(window.windows))
        if frames is not None:
            if done[0]:  # the env has already reset: its final frame is gone, the episode is complete
                write_video(video, frames, envs.render_fps())
                frames = None
            else:
                frames.append(envs.render_first())
        for i, stats in finished:
            if counts[i] < quotas[i]:
                counts[i] += 1
                episodes.append(stats)
        window.advance(next_obs, done)
    return episodes


# shared: keep identical across scripts
def write_video(path: str, frames: list[np.ndarray], fps: float) -> None:
    import imageio.v2 as imageio  # comes with mani-skill, as does its ffmpeg

    os.makedirs(os.path.dirname(path), exist_ok=True)
    # macro_block_size 1: keep the frame size as rendered (no resizing to multiples of 16)
    imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)


# shared: keep identical across scripts
def mean_stats(episodes: list[dict]) -> dict:
    return {k: float(np.mean([e[k] for e in episodes])) for k in episodes[0]}


# shared: keep identical across scripts
def eval_metric(stats: dict) -> float:
    """What the switch rules compare: the success rate where the task has one (ManiSkill), else the return."""
    return stats["success_once"] if "success_once" in stats else stats["return"]


# ---------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
def save_checkpoint(path: str, state: dict) -> None:
    """Atomic write: a crash mid-write never leaves a truncated checkpoint behind."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(state, tmp)
    os.replace(tmp, path)


# shared: keep identical across scripts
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
# shared: keep identical across scripts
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
        # Keras EarlyStopping's rule: an eval that only equals the best is no improvement.
        best_before = max(transformer_evals[:-p])
        if max(transformer_evals[-p:]) <= best_before + args.switch_min_delta:
            return (
                f"transformer eval plateaued: no gain above {args.switch_min_delta} over {best_before:.3f} in {p} evaluations"
            )
    return None


# shared: keep identical across scripts
def crossed(previous: int, now: int, every: int) -> bool:
    """True if a multiple of `every` lies in (previous, now]."""
    return now // every > previous // every


# ---------------------------------------------------------------------------------------
# Run state and the pieces both stage loops use
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
@dataclass
class RunState:
    """The run's counters: with the networks, optimizers, RNG and (optionally) buffers, all a checkpoint holds."""

    global_step: int = 0
    stage: int = 1
    stage1_done: bool = False
    switch_step: Optional[int] = None
    switch_reason: Optional[str] = None
    update_count: int = 0
    bc_steps: int = 0
    eval_count: int = 0
    transformer_evals: list[float] = field(default_factory=list)  # the switch rules' history, after BC began
    updates_owed: float = 0.0  # fractional gradient steps carried over (utd * num_envs need not be whole)
    next_episode_id: int = 0  # episode ids stay unique across a resume

    @classmethod
    def from_dict(cls, state: dict) -> RunState:
        return cls(**{f.name: state[f.name] for f in fields(cls) if f.name in state})


# shared: keep identical across scripts
class Rollout:
    """The training envs at step t: o_t, the windows w_t, and each env's episode id and step in episode.

    Env j's k-th episode after a start at id b has id b + j + kN: unique over the run, resumes included,
    so a replay buffer never joins an old and a new episode into one window.
    """

    def __init__(self, envs: VecEnv, context_len: int, seed: int, first_episode_id: int):
        self.obs = envs.reset(seed=seed)
        self.window = ContextWindow(self.obs, context_len)
        self.episode_ids = first_episode_id + torch.arange(envs.num_envs, device=self.obs.device)
        self.episode_steps = torch.zeros(envs.num_envs, dtype=torch.long, device=self.obs.device)

    def advance(self, next_obs: torch.Tensor, done: torch.Tensor) -> None:
        self.window.advance(next_obs, done)
        self.episode_steps = torch.where(done, 0, self.episode_steps + 1)
        self.episode_ids = torch.where(done, self.episode_ids + len(self.episode_ids), self.episode_ids)
        self.obs = next_obs

    def next_episode_id(self) -> int:
        return int(self.episode_ids.max()) + 1


# shared: keep identical across scripts
class StopRequest:
    """SIGINT and SIGTERM only set a flag; the stage loops stop at their next safe point (between env
    steps, after a BC round), so a checkpoint never holds a half-done hand-over or an uncounted transition.
    A second signal stops at once, without saving."""

    def __init__(self):
        self.signal_name: Optional[str] = None
        self.previous = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame) -> None:
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        print(
            f"{self.signal_name}: saving at the next safe point (send it again to stop without saving)",
            file=sys.stderr,
            flush=True,
        )

    def check(self) -> None:
        if self.signal_name is not None:
            raise Interrupted(self.signal_name)


# shared: keep identical across scripts
class Speed:
    """Training env steps per second; evaluation time is excluded."""

    def __init__(self, step: int):
        self.time, self.step, self.excluded, self.sps = time.time(), step, 0.0, float("nan")

    def measure(self, step: int) -> float:
        now = time.time()
        self.sps = (step - self.step) / max(now - self.time - self.excluded, 1e-9)
        self.time, self.step, self.excluded = now, step, 0.0
        return self.sps


# shared: keep identical across scripts
@dataclass
class Session:
    """What the stage loops share: settings, envs, networks, buffers and logging."""

    args: Args
    family: str
    device: torch.device
    envs: VecEnv
    eval_envs: VecEnv
    learner: Learner
    monitor: LossMonitor
    run: RunState
    rollout: Rollout
    rb: Optional[ReplayBuffer]  # None until a stage that uses one runs
    trajectories: TrajectoryBuffer
    min_fill: int  # transitions rb must hold before updates (more than one batch after a resume that refills)
    writer: object  # torch.utils.tensorboard.SummaryWriter
    run_dir: str
    stop: StopRequest
    speed: Speed
    latest: dict = field(default_factory=dict)  # the last loss of each kind, logged every log_frequency steps
    derived: list = field(default_factory=list)  # the args derived from others (resolve_args), derived again at resume


# shared: keep identical across scripts
def env_step(s: Session, actions: torch.Tensor):
    """Step the training envs. The step's one device-to-host transfer carries the actions and the loss
    sums together, so the non-finite check costs no extra sync and no update ever runs on a NaN."""
    n = actions.numel()
    host = torch.cat([actions.flatten(), s.monitor.sums]).cpu().numpy()
    s.monitor.check(host[n:])
    return s.envs.step(actions, host[:n].reshape(actions.shape))


# shared: keep identical across scripts
def log_episodes(s: Session, finished: list, step: int) -> None:
    for _, stats in finished:
        s.writer.add_scalar("charts/episodic_return", stats["return"], step)
        s.writer.add_scalar("charts/episodic_length", stats["length"], step)


# shared: keep identical across scripts
def updates_due(run: RunState, updates_per_env_step: float):
    """Yield once per gradient step owed after an env step (utd * num_envs, fractions carried over)."""
    run.updates_owed += updates_per_env_step
    while run.updates_owed >= 1:
        run.updates_owed -= 1
        run.update_count += 1
        yield


# shared: keep identical across scripts
def log_losses(s: Session, step: int) -> None:
    """Every log_frequency steps: SPS, the stage and the latest losses (reduced only here)."""
    if not crossed(step - s.args.num_envs, step, s.args.log_frequency):
        return
    s.writer.add_scalar("charts/SPS", s.speed.measure(step), step)
    s.writer.add_scalar("charts/stage", s.run.stage, step)
    for name, value in s.latest.items():
        value = value.mean().item()
        s.writer.add_scalar(f"losses/{name}", value / 2 if name == "qf_loss" else value, step)  # qf: mean of the twins


# shared: keep identical across scripts
def policies_to_evaluate(learner: Learner, stage1: bool, bc_steps: int) -> dict[str, Callable]:
    """The learner's deterministic policies, less the transformer while stage 1 has not trained it (no BC round
    yet, or none at all with --bc-epochs 0): its random init would only add a meaningless curve and the
    evaluation's slowest part, for the whole of an accelerator-alone baseline."""
    policies = learner.policies(stage1)
    if stage1 and bc_steps == 0:
        del policies["transformer"]
    return policies


# shared: keep identical across scripts
def run_evaluation(s: Session, stage1: bool) -> dict:
    """Evaluate policies_to_evaluate on the same seeded episodes; log, print."""
    start = time.time()
    args, run = s.args, s.run
    seed = args.seed + 1_000_000 + run.eval_count * args.num_eval_envs
    record = args.capture_video and run.eval_count % args.video_frequency == 0
    run.eval_count += 1
    results = {}
    for name, policy in policies_to_evaluate(s.learner, stage1, run.bc_steps).items():
        video = os.path.join(s.run_dir, "videos", f"{name}_step{run.global_step}.mp4") if record else None
        results[name] = mean_stats(evaluate(policy, s.eval_envs, args.eval_episodes, args.context_len, seed, video))
    for policy, stats in results.items():
        s.writer.add_scalar(f"eval/{policy}_return", stats["return"], run.global_step)
        if "success_once" in stats:
            s.writer.add_scalar(f"eval/{policy}_success", stats["success_once"], run.global_step)
            s.writer.add_scalar(f"eval/{policy}_success_at_end", stats["success_at_end"], run.global_step)
    parts = [
        f"step {run.global_step:>8}",
        f"stage {run.stage}",
        f"SPS {s.speed.sps:6.1f}" if s.speed.sps == s.speed.sps else "SPS      -",
    ]  # NaN until the first log
    for policy, stats in results.items():
        text = f"{policy} {stats['return']:9.2f}"
        if "success_once" in stats:
            text += f" (success {stats['success_once']:.2f})"
        parts.append(text)
    print(" | ".join(parts), flush=True)
    s.speed.excluded += time.time() - start
    return results


# shared: keep identical across scripts
def write_checkpoint(s: Session, name: str) -> str:
    s.monitor.check()  # never save a poisoned state
    s.run.next_episode_id = s.rollout.next_episode_id()
    rng = {"torch": torch.get_rng_state()}
    if s.device.type == "cuda":
        rng["cuda"] = torch.cuda.get_rng_state()
    state = {
        "format": CHECKPOINT_FORMAT,
        "script": SCRIPT_NAME,
        "args": asdict(s.args),
        "run": asdict(s.run),
        "learner": s.learner.state_dict(),
        "rng": rng,
        "derived": s.derived,
    }
    # A stage 2 that carried stage-1 transitions saves its (small) buffer always: a resume from an empty one would
    # bring back the hand-over dip that the carry removes.
    keep_stage2 = s.run.stage == 2 and bool(s.run.switch_step) and s.args.stage2_carry_transitions > 0
    if s.rb is not None and (s.args.save_buffers or keep_stage2):  # None: no stage-1 loop ran, no stage 2 yet
        state["buffers"] = {"replay": s.rb.state_dict(), "stage": s.run.stage}
    elif s.rb is not None and s.run.stage == 1 and s.args.stage2_carry_transitions > 0 and s.rb.size > 0:
        # What the hand-over would carry into stage 2, so that stage 2 can start from this checkpoint.
        state["carry"] = s.rb.newest(s.args.stage2_carry_transitions).state_dict()
    path = os.path.join(s.run_dir, "checkpoints", f"{name}.pt")
    save_checkpoint(path, state)
    extra = f" (with replay buffer, {s.rb.nbytes() / 2**20:.1f} MiB)" if "buffers" in state else ""
    if "carry" in state:
        extra = f" (with the newest {int(state['carry']['actions'].shape[0])} stage-1 transitions for the carry)"
    print(f"  checkpoint: {path}{extra}")
    return path


# ---------------------------------------------------------------------------------------
# Stage 1: acceleration (Alg. 1)
# ---------------------------------------------------------------------------------------
def run_stage1(s: Session) -> str:
    """The accelerator learns by SAC and trains the transformer by BC; returns the switch reason.

    Runs until an evaluation ends stage 1: one is forced once the budget is spent.
    """
    args, run, learner, rollout = s.args, s.run, s.learner, s.rollout
    N = args.num_envs
    while True:
        s.stop.check()  # the safe point: the previous step is complete
        step = run.global_step

        # Alg. 1, lines 5-6: uniform random actions first, then a sample of pi_phi(.|o_t).
        random_phase = step < args.learning_starts
        with torch.no_grad():
            if random_phase:
                actions = torch.rand(N, s.envs.act_dim, device=s.device) * 2 - 1
            else:
                mean, log_std = learner.actor(learner.encode(rollout.obs))
                actions, _ = sample_action(mean, log_std)
        next_obs, final_obs, rewards, terminations, done, finished = env_step(s, actions)

        # Alg. 1, line 7: store the transition; o_{t+1} is the true final observation at an episode end.
        s.rb.add(rollout.obs, final_obs, actions, rewards, terminations, done, rollout.episode_ids, rollout.episode_steps)
        # Alg. 1, lines 8-9: push (w_t, noise-free label: pi_phi's pre-tanh mean and log-std) into T, padded
        # windows from step 0.
        if not random_phase and args.bc_epochs > 0:
            if args.bc_state_noise > 0:
                windows = rollout.window.windows
                noised = Obs(windows.rgb, windows.state + torch.randn_like(windows.state) * args.bc_state_noise)
                with torch.no_grad():
                    s.trajectories.add(noised, torch.cat(learner.actor(learner.encode(noised[:, -1])), 1))
            else:
                s.trajectories.add(rollout.window.windows, torch.cat([mean, log_std], 1))
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log_episodes(s, finished, step)

        # Alg. 1, lines 10-13 and 17-20: the accelerator's SAC update.
        if step > args.learning_starts and s.rb.size >= s.min_fill:
            for _ in updates_due(run, args.utd * N):
                batch = s.rb.sample(args.batch_size, 1)
                s.latest["qf_loss"], s.latest["qf1_values"], encoded = sac_critic_update(
                    learner, batch, learner.actor, args, s.monitor
                )
                if run.update_count % args.policy_frequency == 0:
                    for _ in range(args.policy_frequency):  # CleanRL's delay: d steps every d-th update
                        stats = sac_actor_update(learner, learner.actor, learner.actor_optimizer, encoded, encoded, s.monitor)
                    s.latest.update(stats)
                soft_update(learner.critic_target_params, learner.critic_params, args.tau)

        # Alg. 1, lines 14-16: a behaviour-cloning round on T (Alg. 3), then T is cleared.
        if args.bc_epochs > 0 and crossed(step - N, step, args.bc_frequency) and s.trajectories.size > 0:
            stats = bc_round(learner, s.trajectories, args, s.monitor)
            run.bc_steps += stats.pop("bc_steps")
            for k, v in stats.items():
                s.writer.add_scalar(f"losses/{k}", v.item(), step)
            s.writer.add_scalar("charts/bc_steps", run.bc_steps, step)

        log_losses(s, step)

        # Evaluation of both policies; the switch rules read the transformer's.
        if crossed(step - N, step, args.eval_frequency) or step >= args.stage1_steps:
            results = run_evaluation(s, stage1=True)
            if run.bc_steps > 0:  # before the first BC round the transformer is still random
                run.transformer_evals.append(eval_metric(results["transformer"]))
            reason = switch_reason(args, step, run.transformer_evals)
            if reason is not None:
                run.stage1_done = True
                return reason
        if crossed(step - N, step, args.checkpoint_frequency):
            write_checkpoint(s, "latest")


# ---------------------------------------------------------------------------------------
# The hand-over (Alg. 2, line 1)
# ---------------------------------------------------------------------------------------
# own version: keeps the critics' CNN encoder and the temperature
def hand_over(s: Session, reason: str) -> None:
    """The transformer takes over with the accelerator's critics (their encoder, targets and Adam state), its
    temperature (and Adam state) and a new replay buffer that starts with the newest stage-1 transitions; the accelerator's
    actor is dropped."""
    run, args = s.run, s.args
    run.stage, run.stage1_done, run.switch_step, run.switch_reason = 2, True, run.global_step, reason
    from_scratch = run.global_step == 0
    s.learner.hand_over(stage2_actor_lr(args, from_scratch), keeps_accelerator(args, from_scratch))
    # Without a carry, the stage-1 buffer's memory is free before the stage-2 one takes its own.
    stage1_rb = s.rb if args.stage2_carry_transitions else None
    s.rb = None
    s.rb = make_replay_buffer(args.stage2_buffer_size, s.envs, s.device)
    print(describe_buffer(s.rb, "stage-2 replay buffer", args.context_len), flush=True)
    carried = s.rb.copy_newest(stage1_rb, args.stage2_carry_transitions) if stage1_rb is not None else 0
    del stage1_rb
    s.min_fill = args.stage2_batch_size
    s.trajectories.clear()
    s.latest.clear()  # stage-1 losses must not be logged as stage-2 ones
    print(f"== stage 2 at step {run.global_step}: {reason}")
    if carried:
        print(f"  stage-2 buffer starts with the newest {carried} stage-1 transitions (--stage2-carry-transitions)")
    s.writer.add_text("charts/switch_reason", reason, run.global_step)
    s.writer.add_scalar("charts/switch_step", run.global_step, run.global_step)


# ---------------------------------------------------------------------------------------
# Stage 2: online fine-tuning (Alg. 2)
# ---------------------------------------------------------------------------------------
# own version: frame windows; the critics encode o_t once per update
def run_stage2(s: Session) -> None:
    """The transformer acts and is fine-tuned by SAC with the accelerator's critics and temperature, for
    stage2_steps.

    The from-scratch baseline (switch at step 0) is this loop alone, with fresh critics and temperature and
    random actions for learning_starts steps.
    """
    args, run, learner, rollout = s.args, s.run, s.learner, s.rollout
    N, C = args.num_envs, args.context_len
    from_scratch = run.switch_step == 0
    end = run.switch_step + args.stage2_steps
    while run.global_step < end:
        s.stop.check()  # the safe point: the previous step is complete
        step = run.global_step
        stage2_step = step - run.switch_step

        # Alg. 2, line 3: the transformer acts on w_t by sampling (dropout off), from the first stage-2 step on.
        with torch.no_grad():
            if from_scratch and step < args.learning_starts:
                actions = torch.rand(N, s.envs.act_dim, device=s.device) * 2 - 1
            else:
                actions, _ = sample_action(*learner.transformer(rollout.window.windows))
        next_obs, final_obs, rewards, terminations, done, finished = env_step(s, actions)

        # Alg. 2, line 4: store one transition per slot; windows are gathered by index at sample time.
        s.rb.add(rollout.obs, final_obs, actions, rewards, terminations, done, rollout.episode_ids, rollout.episode_steps)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log_episodes(s, finished, step)

        # Alg. 2, lines 5-15: SAC with the transformer actor on windows.
        ready = stage2_step >= args.stage2_learning_starts and (not from_scratch or step > args.learning_starts)
        if ready and s.rb.size >= s.min_fill:
            for _ in updates_due(run, args.utd * N):
                batch = s.rb.sample(args.stage2_batch_size, C)
                s.latest["qf_loss"], s.latest["qf1_values"], encoded = sac_critic_update(
                    learner, batch, learner.transformer, args, s.monitor
                )
                if run.update_count % args.policy_frequency == 0:
                    if stage2_step >= args.stage2_learning_starts + args.stage2_critic_warmup:
                        learner.transformer.train()
                        for _ in range(args.policy_frequency):  # CleanRL's delay: d steps every d-th update
                            stats = sac_actor_update(
                                learner,
                                learner.transformer,
                                learner.transformer_optimizer,
                                encoded,
                                batch.windows,
                                s.monitor,
                                anchor_weight(args, stage2_step, from_scratch),
                                args.stage2_anchor_alpha,
                            )
                        s.latest.pop("anchor_weight", None)  # logged only while the anchor acts
                        s.latest.pop("anchor_loss", None)
                        s.latest.update(stats)
                        learner.transformer.eval()
                soft_update(learner.critic_target_params, learner.critic_params, args.tau)

        log_losses(s, step)

        # Evaluation: dense right after the switch, where the hand-over dip happens.
        dense = stage2_step + N <= args.dense_eval_steps
        if crossed(step - N, step, args.dense_eval_frequency if dense else args.eval_frequency) or step >= end:
            run_evaluation(s, stage1=False)
        if crossed(step - N, step, args.checkpoint_frequency):
            write_checkpoint(s, "latest")


# ---------------------------------------------------------------------------------------
# Main: set up, resume, then stage 1 -> hand-over -> stage 2
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
def show_mujoco_warnings_once() -> None:
    """MuJoCo prints each model-compiler warning for every env it builds (11 copies with 10 eval envs),
    to stdout and into MUJOCO_LOG.TXT in the working directory: print each distinct one once to stderr."""
    try:
        import mujoco
    except ImportError:
        return
    seen = set()

    def warn_once(message: str) -> None:
        if message not in seen:
            seen.add(message)
            print(f"MuJoCo warning (shown once): {message.strip()}", file=sys.stderr)

    mujoco.set_mju_user_warning(warn_once)


# shared: keep identical across scripts
def use_headless_gl() -> None:
    """Videos of MuJoCo envs: render offscreen through EGL on a Linux machine without a display (Mesa's EGL
    renders on the CPU, no GPU needed), unless the user chose MUJOCO_GL."""
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")


# shared: keep identical across scripts
def restore_learner(learner: Learner, checkpoint: dict, path: str) -> None:
    try:
        learner.load_state_dict(checkpoint["learner"])
    except (RuntimeError, KeyError, ValueError) as e:
        raise UsageError(f"{path} does not match this script's networks ({str(e).splitlines()[0]})")


# shared: keep identical across scripts
def resume_rng(checkpoint: dict, seed: int, reseed: bool, cuda: bool) -> None:
    """A resume continues the checkpoint's RNG stream, so it replays the uninterrupted run; a --seed given at the
    resume starts a new stream from that seed instead: runs branched from one checkpoint with different seeds
    differ in every random number after it (exploration, minibatches, smoothing noise, dropout)."""
    if reseed:
        torch.manual_seed(seed)
    else:
        torch.set_rng_state(checkpoint["rng"]["torch"])
        if cuda and "cuda" in checkpoint["rng"]:
            torch.cuda.set_rng_state(checkpoint["rng"]["cuda"])


# own version: ManiSkill camera envs
def evaluate_checkpoint(args: Args, family: str, device: torch.device, checkpoint: dict, run_dir: str) -> None:
    """--evaluate: the checkpoint's policies on eval_episodes deterministic episodes, one line each; trains
    nothing and writes nothing but the videos asked for."""
    run = RunState.from_dict(checkpoint["run"])
    print(f"{SCRIPT_NAME}: evaluating {args.checkpoint} (step {run.global_step}, stage {run.stage}) on {args.env_id}")
    eval_envs = VecEnv(args.env_id, args.num_eval_envs, args.control_mode, args.camera_size, device, render=args.capture_video)
    try:
        learner = Learner(args, eval_envs.state_dim, eval_envs.act_dim, device)
        if run.stage == 2:
            learner.hand_over(args.stage2_actor_lr)
        restore_learner(learner, checkpoint, args.checkpoint)
        for name, policy in policies_to_evaluate(learner, run.stage == 1, run.bc_steps).items():
            video = os.path.join(run_dir, "videos", f"{name}_step{run.global_step}.mp4") if args.capture_video else None
            episodes = evaluate(policy, eval_envs, args.eval_episodes, args.context_len, args.seed + 1_000_000, video)
            returns = np.array([e["return"] for e in episodes])
            line = (
                f"{name}: return mean {returns.mean():.2f} std {returns.std():.2f} min {returns.min():.2f} "
                f"max {returns.max():.2f} over {len(episodes)} episodes"
            )
            if "success_once" in episodes[0]:
                stats = mean_stats(episodes)
                line += f"; success_once {stats['success_once']:.2f}, success_at_end {stats['success_at_end']:.2f}"
            print(line + (f"; video {video}" if video else ""), flush=True)
    finally:
        eval_envs.close()


# shared: keep identical across scripts
def plan_line(args: Args) -> str:
    """The start line's account of both stages. A baseline says which one it is rather than list settings it
    never uses (a stage-2 buffer for the accelerator alone, a carry for a transformer trained from scratch)."""
    if args.stage1_steps == 0:
        stage1 = "stage 1: none (the transformer learns from scratch)"
    elif args.bc_epochs == 0:
        stage1 = f"stage 1: {args.stage1_steps} steps, no BC"
    else:
        stage1 = f"stage 1: {args.stage1_steps} steps, BC {args.bc_epochs} passes every {args.bc_frequency} steps"
    if args.stage2_steps == 0:
        return stage1 + "; stage 2: none (the accelerator alone)"
    stage2 = (
        f"stage 2: {args.stage2_steps} steps, buffer {args.stage2_buffer_size}, "
        f"actor lr {stage2_actor_lr(args, from_scratch=args.stage1_steps == 0)}, "
        f"learning starts {args.stage2_learning_starts}, critic warm-up {args.stage2_critic_warmup}"
    )
    if args.stage2_anchor_steps:
        stage2 += f", BC anchor over {args.stage2_anchor_steps} steps"
    if args.stage2_carry_transitions and args.stage1_steps > 0:
        stage2 += f", carries up to {args.stage2_carry_transitions} stage-1 transitions"
    return f"{stage1}; {stage2}"


# shared: keep identical across scripts
def main(argv: Optional[list[str]] = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    try:
        train(argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


# shared: keep identical across scripts
def stop_non_finite(error: NonFiniteLoss, step: int, run_dir: str) -> None:
    print(
        f"error: non-finite {error} by step {step}; stopping without saving the poisoned state "
        f"(earlier checkpoints under {run_dir}/checkpoints stay valid)",
        file=sys.stderr,
    )
    sys.exit(1)


def train(argv: list[str]) -> None:
    from torch.utils.tensorboard import SummaryWriter

    cli_args = parse_args(argv)
    given = explicit_flags(argv)
    checkpoint = load_checkpoint(cli_args.checkpoint) if cli_args.checkpoint else None
    cuda = torch.cuda.is_available() and cli_args.device != "cpu"
    args, family, derived = resolve_args(
        cli_args,
        given,
        checkpoint["args"] if checkpoint else None,
        cuda,
        tuple(checkpoint.get("derived", ())) if checkpoint else (),
    )
    validate_images(args, family)
    device = torch.device("cuda" if cuda else "cpu")
    run = RunState.from_dict(checkpoint["run"]) if checkpoint else RunState(stage1_done=args.stage1_steps == 0)
    run_name = f"{args.env_id.replace(':', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)

    if args.capture_video:
        use_headless_gl()
    if args.evaluate:
        show_mujoco_warnings_once()
        evaluate_checkpoint(args, family, device, checkpoint, run_dir)
        return

    # The script's own lines come first; third-party start-up notes follow when the envs are made.
    print(f"{SCRIPT_NAME}: {args.env_id} ({family}) on {device}; run dir {run_dir}", flush=True)
    filled = {k: v for k, v in family_defaults(family, cuda).items() if k not in given}
    if filled and checkpoint is None:
        print("  env-family defaults: " + ", ".join(f"{k}={v}" for k, v in filled.items()))
    if checkpoint is not None:
        print(
            f"  resumed from {args.checkpoint} at step {run.global_step} (stage {run.stage}); "
            "settings from the checkpoint unless given as flags; "
            + (f"--seed {args.seed}: a new RNG stream from here" if "seed" in given else "the saved RNG stream continues")
        )
    print("  " + plan_line(args), flush=True)
    show_mujoco_warnings_once()

    # Seeding: one torch RNG drives every random number of the run (noise, sampling, init).
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = not args.torch_deterministic

    envs = VecEnv(args.env_id, args.num_envs, args.control_mode, args.camera_size, device)
    eval_envs = VecEnv(args.env_id, args.num_eval_envs, args.control_mode, args.camera_size, device, render=args.capture_video)
    state_dim, act_dim, N = envs.state_dim, envs.act_dim, args.num_envs
    learner = Learner(args, state_dim, act_dim, device)
    if checkpoint is not None:
        from_scratch = run.switch_step == 0
        if run.stage == 2:
            keep = keeps_accelerator(args, from_scratch)
            if keep and "actor" not in checkpoint["learner"]:
                raise UsageError(
                    f"--stage2-anchor-steps needs the accelerator's actor, and {args.checkpoint} holds none "
                    "(its stage 2 ran without the anchor)"
                )
            learner.hand_over(stage2_actor_lr(args, from_scratch), keep)
        restore_learner(learner, checkpoint, args.checkpoint)
        learner.set_learning_rates(args, run.stage, from_scratch)
        resume_rng(checkpoint, args.seed, reseed="seed" in given, cuda=cuda)

    # Replay buffer of the stage that runs next, saved or refilled before updates resume; none where no stage-1 loop
    # runs (the hand-over makes stage 2's), but at the switch the carry's stage-1 transitions from the checkpoint.
    buffer_size, batch_size, learning_starts = (
        (args.buffer_size, args.batch_size, args.learning_starts)
        if run.stage == 1
        else (args.stage2_buffer_size, args.stage2_batch_size, args.stage2_learning_starts)
    )
    rb, min_fill = None, batch_size
    # A stage-1 checkpoint at (or past) the stage-1 budget goes straight to the hand-over: no stage-1 buffer to refill.
    mid_stage = checkpoint is not None and not (run.stage == 1 and (run.stage1_done or run.global_step >= args.stage1_steps))
    saved = checkpoint.get("buffers") if checkpoint is not None else None
    if mid_stage or (checkpoint is None and not run.stage1_done):
        rb = make_replay_buffer(buffer_size, envs, device)
        print(describe_buffer(rb, "replay buffer", args.context_len), flush=True)
        loaded = False
        if mid_stage and saved is not None and saved["stage"] == run.stage:
            try:
                rb.load_state_dict(saved["replay"])
                loaded = True
            except ValueError as e:
                print(f"  warning: {e} (buffer size changed): starting a fresh buffer")
        if mid_stage and not loaded:
            # The first updates on a few hundred fresh transitions would overfit them.
            min_fill = min(rb.capacity, max(learning_starts, 10 * batch_size))
            print(f"  warning: no saved replay buffer; updates resume once it holds {min_fill} fresh transitions")
    elif checkpoint is not None and run.stage == 1 and args.stage2_carry_transitions > 0:
        # It only reads them, so the buffer takes the size of what the checkpoint holds: its saved stage-1 buffer,
        # or the newest transitions kept for the carry.
        source = saved["replay"] if saved is not None and saved["stage"] == 1 else checkpoint.get("carry")
        if source is None:
            raise UsageError(
                f"--stage2-carry-transitions {args.stage2_carry_transitions}: {args.checkpoint} holds no stage-1 "
                "transitions (written before the carry existed); pass --stage2-carry-transitions 0 to start stage 2 "
                "with an empty buffer"
            )
        rb = make_replay_buffer(len(source["actions"]), envs, device)
        rb.load_state_dict(source)

    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    stop = StopRequest()
    stop.install()
    s = Session(
        args=args,
        family=family,
        device=device,
        envs=envs,
        eval_envs=eval_envs,
        learner=learner,
        monitor=LossMonitor(LOSS_NAMES, device),
        run=run,
        rollout=Rollout(envs, args.context_len, args.seed + run.global_step, run.next_episode_id),
        rb=rb,
        trajectories=TrajectoryBuffer(
            args.bc_frequency + N, args.context_len, envs.frame_shape, state_dim, 2 * act_dim, device
        ),
        min_fill=min_fill,
        writer=writer,
        run_dir=run_dir,
        stop=stop,
        speed=Speed(run.global_step),
        derived=derived,
    )
    del rb  # the session holds the only reference: the hand-over frees the stage-1 buffer
    try:
        if run.stage == 1:
            resumed_at_switch = run.stage1_done or run.global_step >= args.stage1_steps
            if not resumed_at_switch:
                reason = run_stage1(s)
                if args.stage2_steps > 0:
                    write_checkpoint(s, "stage1")
            else:
                run.stage1_done = True
                reason = (
                    "stage 1 skipped (--stage1-steps 0)"
                    if run.global_step == 0
                    else "stage 2 started from a stage-1 checkpoint"
                )
            if args.stage2_steps > 0:
                hand_over(s, reason)
                if resumed_at_switch and run.global_step > 0:
                    run_evaluation(s, stage1=False)  # the transformer at the switch itself
        if run.stage == 2:
            run_stage2(s)
        else:
            print(f"== stage 1 done at step {run.global_step} (--stage2-steps 0: accelerator baseline)")
        path = write_checkpoint(s, "final")
        print(f"done: {run.global_step} steps; final checkpoint {path}")
    except Interrupted as e:
        try:
            path = write_checkpoint(s, "latest")
        except NonFiniteLoss as bad:
            stop_non_finite(bad, run.global_step, run_dir)
        print(f"{e} at step {run.global_step}; resume with: python {SCRIPT_NAME}.py --checkpoint {path}", file=sys.stderr)
        sys.exit(130 if str(e) == "SIGINT" else 143)
    except KeyboardInterrupt:
        print(
            f"stopped at step {run.global_step} without saving (latest checkpoint under {run_dir}/checkpoints)",
            file=sys.stderr,
        )
        sys.exit(130)
    except NonFiniteLoss as e:
        stop_non_finite(e, run.global_step, run_dir)
    finally:
        stop.restore()
        writer.close()
        envs.close()
        eval_envs.close()


if __name__ == "__main__":
    main()
