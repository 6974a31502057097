"""TD3 Accelerator with an LSTM accelerator on partially observable MuJoCo: a reference implementation.

A small LSTM actor-critic learns the task by TD3 from windows of the last C observations and,
while it learns, trains a transformer actor by behaviour cloning on the same windows (stage 1,
"acceleration", Alg. 1 with Alg. 3/4). Then the transformer takes over, keeps the accelerator's
LSTM critics and is fine-tuned online by TD3 with a small replay buffer (stage 2, Alg. 2). The
observations hide the positions by default (the paper's POMDP MuJoCo tasks, its RQ2), so no
single observation is enough to act well. The algorithm numbers refer to the method's paper;
docs/method.md states the method and every choice made here where the paper is silent or where
this script departs from it, with its reason. This script is td3_accel_mlp.py with an LSTM
accelerator and a POMDP observation mask: `diff td3_accel_mlp.py td3_accel_lstm_pomdp.py` shows
only what they change.

    python td3_accel_lstm_pomdp.py --env-id HalfCheetah-v4            # velocities only
    python td3_accel_lstm_pomdp.py --env-id Hopper-v5 --pomdp-keep positions
    python td3_accel_lstm_pomdp.py --env-id Swimmer-v5 --obs-indices 3,4,5,6,7
    python td3_accel_lstm_pomdp.py --stage1-steps 0                    # transformer from scratch
    python td3_accel_lstm_pomdp.py --stage2-steps 0                    # LSTM accelerator alone

Reading order: Args, environments, networks, windows and buffers, updates, then the two
stage loops (`run_stage1`, Alg. 1; `hand_over`, Alg. 2 line 1; `run_stage2`, Alg. 2) and
`train`, which joins them. Blocks marked `# shared: keep identical across scripts` are the
same code in every script of the repository (a test checks it).

What the LSTM and partial observability change (against td3_accel_mlp.py):
- Observations: `PomdpObservation`, a gymnasium ObservationWrapper with the reduced Box space,
  keeps only some entries of each observation. `--pomdp-keep velocities` (default; the paper's
  "masked position information"), `positions` (the other common variant) or `all` (no mask);
  the indices come from `POMDP_LAYOUTS`, one entry per env id, read off gymnasium's MuJoCo
  sources (observation = qpos without the root's x (Ant: x and y), then qvel): HalfCheetah and
  Walker2d v4/v5 (17) keep 8-16, Hopper v4/v5 (11) keep 5-10, Ant v4 (27) and v5 keep 13-26.
  Ant-v5 appends 78 contact forces (27-104) by default: they are neither, so "velocities" and
  "positions" both drop them and the two Ant ids see the same POMDP. `--obs-indices 3,4,5` keeps
  the given entries of any gymnasium env (it wins over the table). A missing table entry, an
  index out of range, a repeated index, an empty selection or a table size that does not match
  the env (gymnasium changed its layout) is refused with one line and exit code 2. The start
  lines print the kept indices and the original and reduced sizes, once the envs are made.
  Each env is wrapped before it is vectorized, so resets, final observations, evaluation and
  videos all see the mask: make_gymnasium_env, VecEnv and evaluate_checkpoint take it, the
  only shared blocks this script changes (their markers are dropped). gymnasium envs only:
  ManiSkill ids are refused.
- Accelerator actor: an LSTM (`lstm_layers` 2 of `hidden_dim` 256, nn.LSTM, cuDNN's fused
  kernel on a GPU) reads the window w_t of the last C observations (C 5), left-padded with the
  episode's first observation as everywhere; the action is tanh(Linear(top layer's output at
  the last step)). Each twin critic has its own LSTM of the same size on w_t; an MLP of 2x256
  reads its last-step output and the action: Q(w_t, a). These critics and their targets carry
  into stage 2, so the transformer is fine-tuned against critics that read the windows it
  acts on. No hidden state is carried between env steps: every step re-reads the whole window
  from zero state, so acting, the replay windows, the BC labels and the transformer all see
  the same input (no stale hidden states in replay), at the cost of C LSTM steps per action.
- Stage 1's replay buffer is the shared one, which stores each transition once and gathers
  windows by index (memory independent of C; windows never cross an episode), sampled with C.
- BC label: the LSTM actor's noise-free action on w_t (with `--bc-state-noise`, on the noised
  window); `--ascent` ascends Q1(w, pi_theta(w)).
- Dropout `lstm_dropout` 0.05 between the LSTM layers (the table's). The critics are only
  ever used inside updates, so they stay in train mode; the accelerator actor acts and labels
  in eval mode and is in train mode only in its update (cuDNN's LSTM backward needs train
  mode); target networks are always in eval mode.
- `--max-grad-norm` (1e5, the table's, effectively off) clips the gradient norm of every TD3
  critic and actor step of both stages (not BC).
- Defaults from the paper's TD3 + LSTM table: tau 0.007, noise clip 0.2, buffers 1M / 30k,
  learning starts 0 / 0 (the LSTM acts with exploration noise from step 0; the from-scratch
  baseline has no random warm-up either), batch 256 / 256, C 5 for the LSTM and the
  transformer (1 layer, d_model 256, 2 heads, ff 512, dropout 0.05). `stage2_actor_lr` 3e-5 is
  carried over from the MDP measurement (docs/results.md, "The hand-over dip"); a short POMDP check from one
  stage-1 checkpoint agreed (docs/results.md; one training stream, not two seeds).
- Tags and progress lines: the TD3 script's.

Unchanged from td3_accel_mlp.py, in short (docs/method.md has the reasons and measurements):
- Windows w_t = (o_{t-C+1}, ..., o_t) never cross an episode and are left-padded with the
  episode's first observation, in T, in both replay buffers, when acting and evaluating.
- T holds (window, noise-free accelerator action) pairs from training interaction; default
  BC budget 20 passes over T every 1000 env steps; the target transformer is soft-updated
  after every BC step (Alg. 3, line 5).
- Stage 1 ends automatically at an evaluation (budget, `switch_threshold`, or a plateau of
  `switch_patience` evaluations, Keras EarlyStopping's rule).
- Stage 2 keeps the critics, their targets and Adam state; the transformer gets a fresh Adam
  at `stage2_actor_lr`.
- The stage-2 buffer starts with the newest stage-1 transitions (`stage2_carry_transitions`, half of
  it by default), so the critics keep the data they were fit to: measured on HalfCheetah-v4 (TD3) to
  remove the hand-over dip; 0 gives the paper's empty buffer.
- Actions live in [-1, 1]; time-limit truncation is bootstrapped through.
- Checkpoints hold state dicts only and are written atomically. SIGINT and SIGTERM are
  handled at the next safe point (between env steps, after a BC round): the run saves
  `latest.pt` and prints the resume command. A resume continues the same experiment (run
  length and every hyperparameter from the checkpoint unless given), but starts fresh
  episodes, and the windows collected in T since the last BC round (at most bc_frequency)
  are not saved. Without --save-buffers the replay buffer refills before updates resume.
- A non-finite loss stops the run before anything trains on it or is saved.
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
SCRIPT_NAME = "td3_accel_lstm_pomdp"


@dataclass
class Args:
    """TD3 Accelerator on partially observable MuJoCo: an LSTM accelerator trains a transformer actor by
    behaviour cloning (stage 1), then the transformer is fine-tuned online with the accelerator's LSTM critics
    (stage 2).

    Examples: `python td3_accel_lstm_pomdp.py --env-id HalfCheetah-v4` (both stages, velocities only);
    `python td3_accel_lstm_pomdp.py --checkpoint runs/RUN/checkpoints/latest.pt` (resume an interrupted run).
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
    env_id: str = "HalfCheetah-v4"
    """gymnasium id (MuJoCo, 'module:Env-v0', ...); ManiSkill ids are refused (no POMDP mask for them)"""
    pomdp_keep: Literal["velocities", "positions", "all"] = "velocities"
    """which part of the observation the policies see, from the index table of the env id (HalfCheetah,
    Hopper, Walker2d, Ant; v4 and v5); all: no mask"""
    obs_indices: Optional[str] = None
    """comma-separated observation indices to keep, e.g. 3,4,5 (any gymnasium env; wins over --pomdp-keep)"""
    num_envs: int = 1
    """parallel training envs"""
    eval_episodes: int = 10
    """episodes per evaluation of each policy"""
    num_eval_envs: int = 10
    """parallel evaluation envs, each runs its share of eval_episodes (default depends on the env family:
    eval_episodes for gymnasium, the one family this script runs)"""

    # --- run length and logging ---
    stage1_steps: int = 300_000
    """stage-1 budget in env steps; 0 skips stage 1 (transformer from scratch)"""
    stage2_steps: int = 200_000
    """stage-2 env steps after the switch; 0 runs the accelerator alone, switch rules off"""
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
    """discount factor"""
    tau: float = 0.007
    """target smoothing coefficient for all target networks"""
    learning_rate: float = 3e-4
    """Adam learning rate of the accelerator's actor and of the critics"""
    batch_size: int = 256
    """accelerator minibatch"""
    buffer_size: int = 1_000_000
    """accelerator replay buffer (transitions stored once, windows gathered by index)"""
    learning_starts: int = 0
    """env steps of uniform random actions before the accelerator learns (the table's 0: none)"""
    utd: float = 1.0
    """gradient steps per env step"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.2
    """clip of the target policy smoothing noise"""
    exploration_noise: float = 0.1
    """std of the Gaussian exploration noise of the acting policy"""
    policy_frequency: int = 2
    """TD3 delay d: actor and target updates every d critic updates"""
    hidden_dim: int = 256
    """units of each LSTM layer (actor and each critic) and width of the critics' two MLP layers"""
    lstm_layers: int = 2
    """stacked LSTM layers of the accelerator actor and of each critic"""
    lstm_dropout: float = 0.05
    """dropout between the LSTM layers, only inside updates (the actor acts and labels without it)"""
    max_grad_norm: float = 1e5
    """clip of the gradient norm of every TD3 critic and actor step, both stages (the table's 1e5: effectively off)"""

    # --- transformer actor ---
    context_len: int = 5
    """context length C: observations per window, of the LSTM accelerator and of the transformer"""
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
    """std of Gaussian noise added to pushed windows, labelled on the noised state"""
    ascent: bool = False
    """after each BC step, also ascend the accelerator's critic Q1 (Alg. 4)"""

    # --- stage switch ---
    switch_threshold: Optional[float] = None
    """switch once the transformer's eval return reaches this"""
    switch_patience: Optional[int] = None
    """switch once the best of the last switch_patience evals does not beat the best before them"""
    switch_min_delta: float = 0.0
    """the improvement over the earlier best that counts for switch_patience (must be exceeded)"""

    # --- stage 2: online fine-tuning ---
    stage2_buffer_size: int = 30_000
    """stage-2 replay buffer"""
    stage2_batch_size: int = 256
    """stage-2 minibatch"""
    stage2_learning_starts: int = 0
    """stage-2 env steps during which the pretrained transformer acts before any update"""
    stage2_critic_warmup: int = 0
    """stage-2 env steps after learning starts with critic updates only"""
    stage2_actor_lr: float = 3e-5
    """Adam learning rate of the pretrained transformer in stage 2 (fresh optimizer); measured to shrink the
    hand-over dip against 3e-4 on (fully observed) HalfCheetah-v4 with td3_accel_mlp.py (docs/results.md). The from-scratch
    baseline uses learning_rate"""
    stage2_anchor_steps: int = 0
    """stage-2 env steps over which a BC anchor to the frozen accelerator actor decays linearly to 0 (0: off;
    never for the from-scratch baseline): the transformer's actor loss gains lambda_t * mean|Q| / stage2_anchor_alpha
    * MSE(pi_theta(w_t), pi_phi(o_t)), lambda_t = 1 - stage2_step / stage2_anchor_steps. Off by default:
    on HalfCheetah-v4 it held the transformer while it acted, and the dip came when it ended (docs/results.md)"""
    stage2_anchor_alpha: float = 2.5
    """TD3+BC's alpha for the anchor: at lambda_t 1 the loss is TD3+BC's, alpha / mean|Q| * Q against the MSE"""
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
    env_id pomdp_keep obs_indices num_envs hidden_dim lstm_layers lstm_dropout context_len d_model
    n_layers n_heads d_ff dropout
    """.split()
)
# Settings of this command and machine, not of the experiment: always from the command line.
COMMAND_FIELDS = ("checkpoint", "device", "compile", "evaluate", "capture_video", "video_frequency")
# Value checks of validate(), by field.
POSITIVE_FIELDS = tuple(
    """
    num_envs eval_episodes num_eval_envs eval_frequency dense_eval_frequency log_frequency batch_size
    buffer_size policy_frequency hidden_dim context_len d_model n_layers n_heads d_ff bc_frequency
    bc_batch_size stage2_buffer_size stage2_batch_size checkpoint_frequency learning_rate
    bc_learning_rate stage2_actor_lr utd video_frequency lstm_layers max_grad_norm stage2_anchor_alpha
    """.split()
)
NON_NEGATIVE_FIELDS = tuple(
    """
    stage1_steps stage2_steps learning_starts bc_epochs dense_eval_steps stage2_learning_starts
    stage2_critic_warmup policy_noise noise_clip exploration_noise bc_state_noise switch_min_delta lstm_dropout stage2_anchor_steps
    stage2_carry_transitions
    """.split()
)
LOSS_NAMES = ("qf_loss", "actor_loss", "bc_loss", "ascent_loss", "anchor_loss")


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
    """Per-family defaults: none, the Args defaults are the paper's TD3 + LSTM table for the one family this
    script runs (train refuses ManiSkill ids)."""
    return {}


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
# Environments: gymnasium vector envs as torch tensors on the training device
# ---------------------------------------------------------------------------------------
# own version: gymnasium envs only, each wrapped by the POMDP mask before vectorization
class VecEnv:
    """Vector env in [-1, 1] action space returning tensors on `device` (td3_accel_mlp.py's, gymnasium only).

    step() returns (next_obs, final_obs, reward, terminated, done, finished) where
    next_obs is the reset observation for envs whose episode ended, final_obs the true
    last observation o_{t+1}, and finished a host-side list of (env index, episode stats).
    """

    def __init__(
        self, env_id: str, num_envs: int, device: torch.device, render: bool = False, mask: Optional[Callable] = None
    ):
        self.num_envs, self.device = num_envs, device
        self.envs = make_gymnasium_env(env_id, num_envs, render, mask)
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        if not isinstance(act_space, gym.spaces.Box):
            raise UsageError(
                f"{env_id} has a {type(act_space).__name__} action space; this script needs a continuous (Box) one"
            )
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise UsageError(f"{env_id} must have a flat Box observation space (got {obs_space})")
        low, high = np.asarray(act_space.low, np.float32), np.asarray(act_space.high, np.float32)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise UsageError(f"{env_id} has unbounded actions; they cannot be rescaled to [-1, 1]")
        self.obs_dim, self.act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
        self.act_low_host, self.act_half_range_host = low, (high - low) / 2
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def reset(self, seed: int) -> torch.Tensor:
        obs, _ = self.envs.reset(seed=seed)
        self.returns[:] = 0
        self.lengths[:] = 0
        return torch.as_tensor(np.asarray(obs, np.float32), device=self.device)

    def step(self, actions: torch.Tensor, host_actions: Optional[np.ndarray] = None):
        """actions in [-1, 1]; host_actions: the same actions already on the host (saves a transfer)."""
        if host_actions is None:
            host_actions = actions.cpu().numpy()
        obs, reward, terminated, truncated, info = self.envs.step(
            self.act_low_host + (host_actions + 1) * self.act_half_range_host
        )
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
        return (
            packed[:, :d],
            packed[:, d : 2 * d],
            packed[:, 2 * d],
            packed[:, 2 * d + 1],
            packed[:, 2 * d + 2].bool(),
            finished,
        )

    def render_first(self) -> np.ndarray:
        """The first env's current frame, uint8 [H, W, 3] (the envs were made with render=True)."""
        return self.envs.envs[0].render()

    def render_fps(self) -> float:
        return float(self.envs.envs[0].metadata.get("render_fps") or 30)

    def close(self):
        self.envs.close()


# own version: applies the POMDP mask to each env
def make_gymnasium_env(env_id: str, num_envs: int, render: bool = False, mask: Optional[Callable] = None):
    def thunk():
        # render_mode only when recording: many custom envs do not take the keyword at all
        env = gym.make(env_id, render_mode="rgb_array") if render else gym.make(env_id)
        return env if mask is None else mask(env)  # the POMDP mask, on each env before vectorization

    try:
        # SAME_STEP autoreset: the step that ends an episode returns the reset observation and
        # puts o_{t+1} in info["final_obs"], so no step is wasted on a reset.
        return gym.vector.SyncVectorEnv([thunk] * num_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except (gym.error.Error, ImportError, AttributeError) as e:  # unknown id, missing module, bad entry point
        raise UsageError(f"cannot make env '{env_id}': {e}")


# ---------------------------------------------------------------------------------------
# Partial observability: which entries of the observation the policies see
# ---------------------------------------------------------------------------------------
# env id: (observation size, position entries, velocity entries) of gymnasium's MuJoCo envs with their default
# arguments, read off their sources (gymnasium/envs/mujoco/*_v4.py, *_v5.py; tests/test_lstm.py checks each
# entry against qpos and qvel): the observation is qpos without the root's x coordinate (Ant: x and y), then
# qvel (Hopper and Walker2d clip it to +-10). Ant-v5 then appends 78 contact forces (entries 27-104): they are
# neither positions nor velocities, so both masks drop them and Ant-v4 and Ant-v5 give the same POMDP.
POMDP_LAYOUTS = {
    "HalfCheetah-v4": (17, range(0, 8), range(8, 17)),
    "HalfCheetah-v5": (17, range(0, 8), range(8, 17)),
    "Hopper-v4": (11, range(0, 5), range(5, 11)),
    "Hopper-v5": (11, range(0, 5), range(5, 11)),
    "Walker2d-v4": (17, range(0, 8), range(8, 17)),
    "Walker2d-v5": (17, range(0, 8), range(8, 17)),
    "Ant-v4": (27, range(0, 13), range(13, 27)),
    "Ant-v5": (105, range(0, 13), range(13, 27)),
}


class PomdpObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Keeps the observation entries `indices`, in that order, with the reduced Box space. Records its arguments,
    as gymnasium's own wrappers do, so env.spec rebuilds the masked env."""

    def __init__(self, env: gym.Env, indices: tuple[int, ...]):
        gym.utils.RecordConstructorArgs.__init__(self, indices=tuple(int(i) for i in indices))
        gym.ObservationWrapper.__init__(self, env)
        self.indices = np.asarray(indices, dtype=np.int64)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(space.low[self.indices], space.high[self.indices], dtype=space.dtype)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return observation[self.indices]


def parse_obs_indices(text: str) -> tuple[int, ...]:
    try:
        indices = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise UsageError(f"--obs-indices takes comma-separated integers such as 3,4,5 (got '{text}')")
    if not indices:
        raise UsageError("--obs-indices selects no observation entry (give some, such as 3,4,5)")
    repeated = sorted({i for i in indices if indices.count(i) > 1})
    if repeated:
        raise UsageError(f"--obs-indices names entry {repeated[0]} more than once")
    return indices


def index_ranges(indices: tuple[int, ...]) -> str:
    """(8, 9, 10, 12) -> '8-10,12'"""
    runs = []
    for i in indices:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ",".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs)


class ObsMask:
    """The run's observation mask: wraps each env as it is made (make_gymnasium_env) and records what it kept.

    A table id's selection is checked at once; any other needs the env's observation space, so its table entry
    (--obs-indices) and index range are checked when the first env is made.
    """

    def __init__(self, env_id: str, keep: str, obs_indices: Optional[str]):
        self.env_id, self.keep = env_id, keep
        self.given = None if obs_indices is None else parse_obs_indices(obs_indices)
        self.layout = POMDP_LAYOUTS.get(env_id)
        self.kept: Optional[tuple[int, ...]] = None
        self.original_dim: Optional[int] = None
        if self.layout is not None:
            self.selection(self.layout[0])

    def selection(self, n: int) -> tuple[int, ...]:
        """The kept entries of an observation of n entries."""
        if self.given is not None:
            kept = self.given
        elif self.keep == "all":
            kept = tuple(range(n))
        elif self.layout is None:
            raise UsageError(
                f"no POMDP index table entry for {self.env_id} (the table has {', '.join(POMDP_LAYOUTS)}): "
                "choose the kept entries with --obs-indices (such as 3,4,5) or pass --pomdp-keep all"
            )
        else:
            _, positions, velocities = self.layout
            kept = tuple(velocities if self.keep == "velocities" else positions)
        outside = [i for i in kept if not 0 <= i < n]
        if outside:
            raise UsageError(f"--obs-indices {outside[0]} is out of range: {self.env_id} has {n} entries (0-{n - 1})")
        return kept

    def __call__(self, env: gym.Env) -> gym.Env:
        space = env.observation_space
        if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and isinstance(env.action_space, gym.spaces.Box)):
            return env  # VecEnv refuses it, with the message every script gives
        n = space.shape[0]
        if self.layout is not None and n != self.layout[0]:
            raise UsageError(
                f"{self.env_id} has {n} observation entries, the POMDP table expects {self.layout[0]} (not "
                "gymnasium's default layout): choose the kept entries with --obs-indices"
            )
        self.kept, self.original_dim = self.selection(n), n
        return env if self.given is None and self.keep == "all" else PomdpObservation(env, self.kept)

    def describe(self) -> str:
        source = "--obs-indices" if self.given is not None else f"--pomdp-keep {self.keep}"
        return (
            f"observation ({source}): entries {index_ranges(self.kept)} of {self.original_dim}, "
            f"size {self.original_dim} -> {len(self.kept)}"
        )


def observation_mask(args: Args, family: str) -> ObsMask:
    """This script's own input checks (validate is shared), and the run's observation mask."""
    if family != "gymnasium":
        raise UsageError(f"{args.env_id} is a ManiSkill id: {SCRIPT_NAME}.py runs gymnasium (MuJoCo) envs only")
    if not args.lstm_dropout < 1:
        raise UsageError(f"--lstm-dropout must be in [0, 1) (got {args.lstm_dropout})")
    return ObsMask(args.env_id, args.pomdp_keep, args.obs_indices)


# ---------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------
def window_lstm(obs_dim: int, hidden_dim: int, num_layers: int, dropout: float) -> nn.LSTM:
    """nn.LSTM (cuDNN's fused kernel on a GPU) over a window [B, C, obs_dim], from zero state every call;
    dropout acts between layers, so one layer has none."""
    return nn.LSTM(obs_dim, hidden_dim, num_layers, batch_first=True, dropout=dropout if num_layers > 1 else 0.0)


class Actor(nn.Module):
    """Accelerator actor pi_phi: window w_t [B, C, obs_dim] -> a in [-1, 1], from the top LSTM layer's output
    at the last step."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int, dropout: float):
        super().__init__()
        self.lstm = window_lstm(obs_dim, hidden_dim, num_layers, dropout)
        self.head = nn.Linear(hidden_dim, act_dim)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.lstm(windows)[0][:, -1]))


# own version: an LSTM encodes the window w_t
class QNetwork(nn.Module):
    """Critic Q_phi(w_t, a): its own LSTM encodes the window [B, C, obs_dim], an MLP reads the last step's output and
    the action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int, dropout: float):
        super().__init__()
        self.lstm = window_lstm(obs_dim, hidden_dim, num_layers, dropout)
        self.net = nn.Sequential(
            nn.Linear(hidden_dim + act_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def features(self, windows: torch.Tensor) -> torch.Tensor:
        if windows.dim() != 3:  # a batch of observations would pass as one window: a critic of o_t alone
            raise ValueError(f"the LSTM critic reads windows [B, C, obs_dim], got shape {tuple(windows.shape)}")
        return self.lstm(windows)[0][:, -1]

    def value(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([features, actions], 1)).squeeze(1)

    def forward(self, windows: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.value(self.features(windows), actions)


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


# shared: keep identical across scripts
class TransformerActor(nn.Module):
    """Transformer actor pi_theta: window [B, C, obs_dim] -> a in [-1, 1] from the last token."""

    def __init__(
        self,
        obs_dim: int,
        out_dim: int,
        context_len: int,
        d_model: int,
        n_layers: int,
        n_heads: int,
        d_ff: int,
        dropout: float,
    ):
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
        return self.norm(encode_last_token(self.encoder, x, self.causal_mask))

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.features(windows)))


# shared: keep identical across scripts
@torch.no_grad()
def soft_update(target: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta' for all tensors in one fused foreach kernel
    (target.lerp_(online, tau) is exactly that), instead of a Python loop over parameters."""
    torch._foreach_lerp_(target, online, tau)


# ---------------------------------------------------------------------------------------
# Windows and buffers
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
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


# shared: keep identical across scripts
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
        self.windows[self.size : self.size + n] = windows
        self.labels[self.size : self.size + n] = labels
        self.size += n

    def clear(self) -> None:
        self.size = 0


# shared: keep identical across scripts
@dataclass
class Batch:
    obs: torch.Tensor  # o_t                     [B, obs_dim]
    next_obs: torch.Tensor  # o_{t+1}                 [B, obs_dim]
    actions: torch.Tensor  # a_t in [-1, 1]          [B, act_dim]
    rewards: torch.Tensor  # r_t                     [B]
    terminations: torch.Tensor  # 1 if o_{t+1} is terminal [B]
    windows: torch.Tensor  # w_t                     [B, C, obs_dim]
    next_windows: torch.Tensor  # w_{t+1}                 [B, C, obs_dim]


# shared: keep identical across scripts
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

    KEYS = ("obs", "next_obs", "actions", "rewards", "terminations", "episode_ids", "episode_steps")

    def copy_newest(self, source: ReplayBuffer, count: int) -> int:
        """Fill this (empty) buffer with the newest `count` transitions of `source`, oldest first; returns how
        many were copied (whole env steps). Episode ids and steps come along, and the copy keeps each env's
        slots N apart, so windows are gathered as in `source`: within one episode, and continuing into the
        transitions the same episodes add next."""
        count = min(count, source.size, self.capacity) // self.num_envs * self.num_envs
        slots = (source.pos - count + torch.arange(count, device=self.device)) % source.capacity
        for k in self.KEYS:
            getattr(self, k)[:count] = getattr(source, k)[slots]
        self.pos, self.size = count % self.capacity, count
        return count

    def newest(self, count: int) -> ReplayBuffer:
        """A buffer of just the newest `count` transitions: what a stage-1 checkpoint keeps for the carry."""
        size = max(min(count, self.size) // self.num_envs * self.num_envs, self.num_envs)
        newest = ReplayBuffer(size, self.obs.shape[1], self.actions.shape[1], self.num_envs, self.device)
        newest.copy_newest(self, count)
        return newest

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in self.KEYS}, "pos": self.pos, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        if state["obs"].shape != self.obs.shape:
            raise ValueError(f"saved buffer holds {state['obs'].shape[0]} slots, this one {self.capacity}")
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                getattr(self, k).copy_(v)
        self.pos, self.size = state["pos"], state["size"]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.state_dict().values() if isinstance(t, torch.Tensor))


# ---------------------------------------------------------------------------------------
# Learner: all networks and optimizers of both stages
# ---------------------------------------------------------------------------------------
# shared: keep identical across scripts
def adam(params, lr: float) -> torch.optim.Adam:
    """The fused kernel: about 10% faster than the default per-parameter loop for these nets on CPU."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class Learner:
    def __init__(self, args: Args, obs_dim: int, act_dim: int, device: torch.device):
        def critic():
            return QNetwork(obs_dim, act_dim, args.hidden_dim, args.lstm_layers, args.lstm_dropout).to(device)

        def actor():
            return Actor(obs_dim, act_dim, args.hidden_dim, args.lstm_layers, args.lstm_dropout).to(device)

        def transformer():
            return TransformerActor(
                obs_dim, act_dim, args.context_len, args.d_model, args.n_layers, args.n_heads, args.d_ff, args.dropout
            ).to(device)

        # Alg. 1, lines 1-2: accelerator actor and twin critics, transformer, all with targets.
        self.actor, self.actor_target = actor(), actor()
        self.qf1, self.qf2, self.qf1_target, self.qf2_target = critic(), critic(), critic(), critic()
        self.transformer, self.transformer_target = transformer(), transformer()
        for target, online in [
            (self.actor_target, self.actor),
            (self.qf1_target, self.qf1),
            (self.qf2_target, self.qf2),
            (self.transformer_target, self.transformer),
        ]:
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)
            target.eval()
        # Dropout only inside updates: the actors act in eval mode, the targets always are. The critics are used
        # only inside updates and stay in train mode (cuDNN's LSTM backward needs it, also through Q1).
        self.actor.eval()
        self.transformer.eval()
        self.max_grad_norm = args.max_grad_norm  # of every TD3 critic and actor step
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
            for net in (
                self.actor,
                self.actor_target,
                self.qf1,
                self.qf2,
                self.qf1_target,
                self.qf2_target,
                self.transformer,
                self.transformer_target,
            ):
                net.compile()

    def hand_over(self, actor_lr: float, keep_accelerator: bool = False) -> None:
        """Alg. 2, line 1: keep the critics, their targets and Adam state; drop pi_phi, or with the
        stage-2 anchor keep it frozen (no optimizer: it only labels).

        The transformer gets a fresh Adam: BC and policy gradients differ in scale.
        """
        if keep_accelerator:
            self.actor.requires_grad_(False)
        else:
            self.actor = None
        self.actor_target = self.actor_optimizer = self.ascent_optimizer = None
        self.stage1_params = self.stage1_target_params = None
        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)

    def policies(self, stage1: bool) -> dict[str, Callable]:
        """Deterministic policies on windows [N, C, obs_dim]: the transformer and, in stage 1, the LSTM
        accelerator."""
        self.transformer.eval()
        policies = {"transformer": self.transformer}
        if stage1:
            policies["accelerator"] = self.actor
        return policies

    def set_learning_rates(self, args: Args, stage: int, from_scratch: bool) -> None:
        """Adam's load_state_dict restores the saved learning rates: the resolved args win (they equal the
        checkpoint's unless a flag was given)."""
        rates = {
            "actor_optimizer": args.learning_rate,
            "q_optimizer": args.learning_rate,
            "transformer_optimizer": args.bc_learning_rate if stage == 1 else stage2_actor_lr(args, from_scratch),
            "ascent_optimizer": args.bc_learning_rate,
        }
        for name, lr in rates.items():
            optimizer = getattr(self, name)
            if optimizer is not None:
                for group in optimizer.param_groups:
                    group["lr"] = lr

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


def td3_critic_update(
    learner: Learner, batch: Batch, target_actor: nn.Module, next_actor_input: torch.Tensor, args: Args, monitor: LossMonitor
) -> tuple[torch.Tensor, torch.Tensor]:
    # Alg. 1 lines 10-13 / Alg. 2 lines 5-8: clipped double-Q target with policy smoothing.
    with torch.no_grad():
        noise = (torch.randn_like(batch.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        next_actions = (target_actor(next_actor_input) + noise).clamp(-1, 1)
        next_windows = batch.next_windows
        next_q = torch.min(learner.qf1_target(next_windows, next_actions), learner.qf2_target(next_windows, next_actions))
        # Truncation is not termination: only true terminal states stop the bootstrap.
        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q
    qf1_values = learner.qf1(batch.windows, batch.actions)
    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(batch.windows, batch.actions), target_q)
    monitor.watch("qf_loss", qf_loss)
    learner.q_optimizer.zero_grad()
    qf_loss.backward()
    nn.utils.clip_grad_norm_(learner.critic_params, learner.max_grad_norm, foreach=True)
    learner.q_optimizer.step()
    return qf_loss.detach(), qf1_values.detach()  # reduced only when logged


def td3_actor_update(
    learner: Learner,
    actor: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    actor_input: torch.Tensor,
    monitor: LossMonitor,
    anchor: float = 0.0,
    anchor_alpha: float = 2.5,
) -> dict:
    # Alg. 1 lines 17-18 / Alg. 2 lines 10-11: deterministic policy gradient through Q1.
    actions = actor(actor_input)
    # The critic's window encoding does not depend on the actor: encoded without a graph, the backward pass skips
    # the critic LSTM (whose parameter gradients the critic update would discard anyway); the actor's gradient is
    # the same.
    with torch.no_grad():
        critic_features = learner.qf1.features(batch.windows)
    q = learner.qf1.value(critic_features, actions)
    actor_loss = -q.mean()
    stats = {}
    if anchor > 0:
        # Stage 2's BC anchor: stay near the frozen LSTM's action on w_t while lambda_t decays, weighed against Q
        # as TD3+BC does (alpha / mean|Q|), so the same anchor fits any reward scale.
        with torch.no_grad():
            label = learner.actor(batch.windows)
        anchor_loss = F.mse_loss(actions, label)
        monitor.watch("anchor_loss", anchor_loss)
        actor_loss = actor_loss + anchor * q.abs().mean().detach() / anchor_alpha * anchor_loss
        stats = {"anchor_loss": anchor_loss.detach(), "anchor_weight": torch.tensor(anchor)}
    monitor.watch("actor_loss", actor_loss)
    optimizer.zero_grad()
    actor_loss.backward()
    nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], learner.max_grad_norm, foreach=True)
    optimizer.step()
    return {"actor_loss": actor_loss.detach(), **stats}


def bc_round(learner: Learner, trajectories: TrajectoryBuffer, args: Args, monitor: LossMonitor) -> dict:
    """Alg. 3 (and optionally Alg. 4): bc_epochs shuffled passes over T, then clear T."""
    transformer = learner.transformer
    windows, labels = trajectories.windows[: trajectories.size], trajectories.labels[: trajectories.size]
    transformer_params, target_params = learner.transformer_params, learner.transformer_target_params
    with torch.no_grad():  # held-out figure: T is fresh, the transformer has not seen it yet
        transformer.eval()
        fresh_loss = F.mse_loss(transformer(windows), labels)
    transformer.train()
    losses, ascent_losses = [], []
    for _ in range(args.bc_epochs):
        order = torch.randperm(trajectories.size, device=windows.device)
        for start in range(0, trajectories.size, args.bc_batch_size):
            idx = order[start : start + args.bc_batch_size]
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
                # Alg. 4, lines 2-5: ascend Q1(w, pi_theta(w)) on the same minibatch.
                # As in the actor update: the critic's window encoding needs no graph (the LSTM's backward skipped).
                with torch.no_grad():
                    critic_features = learner.qf1.features(w)
                ascent_loss = -learner.qf1.value(critic_features, transformer(w)).mean()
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
    """The accelerator learns by TD3 and trains the transformer by BC; returns the switch reason.

    Runs until an evaluation ends stage 1: one is forced once the budget is spent.
    """
    args, run, learner, rollout = s.args, s.run, s.learner, s.rollout
    N = args.num_envs
    while True:
        s.stop.check()  # the safe point: the previous step is complete
        step = run.global_step

        # Alg. 1, lines 5-6: uniform random actions first (none by default), then pi_phi(w_t) + exploration noise.
        random_phase = step < args.learning_starts
        with torch.no_grad():
            if random_phase:
                actions = torch.rand(N, s.envs.act_dim, device=s.device) * 2 - 1
            else:
                clean_actions = learner.actor(rollout.window.windows)
                actions = (clean_actions + torch.randn_like(clean_actions) * args.exploration_noise).clamp(-1, 1)
        next_obs, final_obs, rewards, terminations, done, finished = env_step(s, actions)

        # Alg. 1, line 7: store the transition; o_{t+1} is the true final observation at an episode end.
        s.rb.add(rollout.obs, final_obs, actions, rewards, terminations, rollout.episode_ids, rollout.episode_steps)
        # Alg. 1, lines 8-9: push (w_t, noise-free label) into T, padded windows from step 0.
        if not random_phase and args.bc_epochs > 0:
            if args.bc_state_noise > 0:
                noised = rollout.window.windows + torch.randn_like(rollout.window.windows) * args.bc_state_noise
                with torch.no_grad():
                    s.trajectories.add(noised, learner.actor(noised))
            else:
                s.trajectories.add(rollout.window.windows, clean_actions)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log_episodes(s, finished, step)

        # Alg. 1, lines 10-13 and 17-20: the accelerator's TD3 update.
        if step > args.learning_starts and s.rb.size >= s.min_fill:
            for _ in updates_due(run, args.utd * N):
                batch = s.rb.sample(args.batch_size, args.context_len)
                s.latest["qf_loss"], s.latest["qf1_values"] = td3_critic_update(
                    learner, batch, learner.actor_target, batch.next_windows, args, s.monitor
                )
                if run.update_count % args.policy_frequency == 0:
                    learner.actor.train()
                    s.latest.update(
                        td3_actor_update(learner, learner.actor, learner.actor_optimizer, batch, batch.windows, s.monitor)
                    )
                    learner.actor.eval()
                    soft_update(learner.stage1_target_params, learner.stage1_params, args.tau)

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
# shared: keep identical across scripts
def hand_over(s: Session, reason: str) -> None:
    """The transformer takes over with the accelerator's critics (their targets and Adam state) and a new
    replay buffer that starts with the newest stage-1 transitions; the accelerator's actor is dropped."""
    run, args = s.run, s.args
    run.stage, run.stage1_done, run.switch_step, run.switch_reason = 2, True, run.global_step, reason
    from_scratch = run.global_step == 0
    s.learner.hand_over(stage2_actor_lr(args, from_scratch), keeps_accelerator(args, from_scratch))
    # Without a carry, the stage-1 buffer's memory is free before the stage-2 one takes its own.
    stage1_rb = s.rb if args.stage2_carry_transitions else None
    s.rb = None
    s.rb = ReplayBuffer(args.stage2_buffer_size, s.envs.obs_dim, s.envs.act_dim, args.num_envs, s.device)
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
# shared: keep identical across scripts
def run_stage2(s: Session) -> None:
    """The transformer acts and is fine-tuned by TD3 with the accelerator's critics, for stage2_steps.

    The from-scratch baseline (switch at step 0) is this loop alone, with fresh critics and random
    actions for learning_starts steps.
    """
    args, run, learner, rollout = s.args, s.run, s.learner, s.rollout
    N, C = args.num_envs, args.context_len
    from_scratch = run.switch_step == 0
    end = run.switch_step + args.stage2_steps
    while run.global_step < end:
        s.stop.check()  # the safe point: the previous step is complete
        step = run.global_step
        stage2_step = step - run.switch_step

        # Alg. 2, line 3: the transformer acts on w_t with exploration noise (dropout off).
        with torch.no_grad():
            if from_scratch and step < args.learning_starts:
                actions = torch.rand(N, s.envs.act_dim, device=s.device) * 2 - 1
            else:
                actions = learner.transformer(rollout.window.windows)
                actions = (actions + torch.randn_like(actions) * args.exploration_noise).clamp(-1, 1)
        next_obs, final_obs, rewards, terminations, done, finished = env_step(s, actions)

        # Alg. 2, line 4: store one transition per slot; windows are gathered by index at sample time.
        s.rb.add(rollout.obs, final_obs, actions, rewards, terminations, rollout.episode_ids, rollout.episode_steps)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log_episodes(s, finished, step)

        # Alg. 2, lines 5-15: TD3 with the transformer actor on windows.
        ready = stage2_step >= args.stage2_learning_starts and (not from_scratch or step > args.learning_starts)
        if ready and s.rb.size >= s.min_fill:
            for _ in updates_due(run, args.utd * N):
                batch = s.rb.sample(args.stage2_batch_size, C)
                s.latest["qf_loss"], s.latest["qf1_values"] = td3_critic_update(
                    learner, batch, learner.transformer_target, batch.next_windows, args, s.monitor
                )
                if run.update_count % args.policy_frequency == 0:
                    if stage2_step >= args.stage2_learning_starts + args.stage2_critic_warmup:
                        learner.transformer.train()
                        stats = td3_actor_update(
                            learner,
                            learner.transformer,
                            learner.transformer_optimizer,
                            batch,
                            batch.windows,
                            s.monitor,
                            anchor_weight(args, stage2_step, from_scratch),
                            args.stage2_anchor_alpha,
                        )
                        s.latest.pop("anchor_weight", None)  # logged only while the anchor acts
                        s.latest.pop("anchor_loss", None)
                        s.latest.update(stats)
                        learner.transformer.eval()
                        soft_update(learner.transformer_target_params, learner.transformer_params, args.tau)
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


# own version: evaluates on the masked envs
def evaluate_checkpoint(args: Args, family: str, device: torch.device, checkpoint: dict, run_dir: str) -> None:
    """--evaluate: the checkpoint's policies on eval_episodes deterministic episodes, one line each; trains
    nothing and writes nothing but the videos asked for."""
    run = RunState.from_dict(checkpoint["run"])
    print(f"{SCRIPT_NAME}: evaluating {args.checkpoint} (step {run.global_step}, stage {run.stage}) on {args.env_id}")
    mask = observation_mask(args, family)
    eval_envs = VecEnv(args.env_id, args.num_eval_envs, device, args.capture_video, mask)
    try:
        learner = Learner(args, eval_envs.obs_dim, eval_envs.act_dim, device)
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
    mask = observation_mask(args, family)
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

    envs = VecEnv(args.env_id, args.num_envs, device, mask=mask)
    eval_envs = VecEnv(args.env_id, args.num_eval_envs, device, args.capture_video, mask)
    print(f"  {mask.describe()}", flush=True)
    obs_dim, act_dim, N = envs.obs_dim, envs.act_dim, args.num_envs
    learner = Learner(args, obs_dim, act_dim, device)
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
        rb = ReplayBuffer(buffer_size, obs_dim, act_dim, N, device)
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
        rb = ReplayBuffer(len(source["actions"]), obs_dim, act_dim, N, device)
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
        trajectories=TrajectoryBuffer(args.bc_frequency + N, args.context_len, obs_dim, act_dim, device),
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
