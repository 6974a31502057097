"""SAC Accelerator with a CNN accelerator on ManiSkill camera frames (Alg. 1-3 of the method's paper; docs/method.md).

A small CNN actor-critic learns the task by SAC and, while it learns, trains a transformer actor by behaviour cloning
on windows of its own trajectories (stage 1). Then the transformer takes over, keeps the accelerator's critics and
temperature, and is fine-tuned online by SAC (stage 2). It is sac_accel_state.py with a camera frame (`diff` them).

    python sac_accel_rgb.py --env-id PullCube-v1          # both stages (one camera and the robot's state)
    python sac_accel_rgb.py --stage1-steps 0              # the transformer from scratch
    python sac_accel_rgb.py --stage2-steps 0              # the CNN accelerator alone

Read it top to bottom as td3_accel_mlp.py; machinery follows the divider `# === Beyond the algorithm ===`.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import io
import itertools
import math
import os
import shlex
import shutil
import signal
import sys
import time
import warnings
import zipfile
from dataclasses import asdict, dataclass, field, fields
from typing import Callable, Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

SCRIPT_NAME = "sac_accel_rgb"


@dataclass
class Args:
    """SAC Accelerator: a CNN accelerator trains a transformer by behaviour cloning (stage 1), then the transformer is
    fine-tuned with the accelerator's critics and temperature (stage 2). Examples: `--env-id PullCube-v1`. The values
    are ManiSkill's on a CPU."""

    exp_name: str = SCRIPT_NAME  # name of the experiment (part of the run directory under runs/)
    seed: int = 1  # seed of torch and of the environments; the same seed on CPU reproduces the run
    env_id: str = "PullCube-v1"  # ManiSkill id (PullCube-v1, PushCube-v1, ...), seen through one camera plus the robot's state
    camera_size: int = 64  # side of the square camera frame in pixels (at least 32)
    stage1_steps: int = 100_000  # stage-1 budget in env steps; 0: the transformer from scratch
    stage2_steps: int = 100_000  # stage-2 env steps after the switch; 0: the accelerator alone
    # SAC (the accelerator in stage 1, the transformer in stage 2)
    gamma: float = 0.99  # discount factor
    tau: float = 0.005  # target smoothing coefficient of the critics' targets
    learning_rate: float = 3e-4  # Adam learning rate of the accelerator's actor
    q_learning_rate: float = 1e-3  # Adam learning rate of the critics
    alpha_learning_rate: float = 3e-4  # Adam learning rate of the temperature
    batch_size: int = 256  # stage-1 minibatch
    buffer_size: int = 50_000  # stage-1 replay buffer
    learning_starts: int = 5_000  # env steps of uniform random actions before the accelerator learns
    utd: float = 0.25  # gradient steps per env step (ManiSkill's SAC-RGBD baseline)
    hidden_dim: int = 256  # width of the two hidden layers of the accelerator's actor and of the critics
    cnn_features: int = 256  # output width of each CNN (the accelerator's encoder, the transformer's frame encoder)
    # the transformer actor
    context_len: int = 5  # context length C: observations per window
    d_model: int = 256  # transformer embedding width
    n_layers: int = 2  # transformer encoder layers
    n_heads: int = 2  # attention heads
    d_ff: int = 512  # feed-forward width
    dropout: float = 0.05  # dropout inside the transformer (off when acting and evaluating)
    # stage 1: behaviour cloning
    bc_frequency: int = 1_000  # env steps between BC rounds; T holds the windows of one round
    bc_epochs: int = 20  # passes over T per BC round (0: no BC)
    bc_batch_size: int = 256  # BC minibatch
    bc_learning_rate: float = 3e-4  # Adam learning rate of the transformer during BC
    # the switch: stage 1 ends at the first evaluation where a rule holds, or when its budget is spent
    switch_threshold: Optional[float] = None  # switch once the transformer's eval (success rate, else return) reaches this
    switch_patience: Optional[int] = None  # switch once the last switch_patience evals bring no gain over the best before them
    switch_min_delta: float = 0.0  # gain over the earlier best that switch_patience counts as improvement (must be exceeded)
    # stage 2: online fine-tuning
    stage2_buffer_size: int = 30_000  # stage-2 replay buffer
    stage2_batch_size: int = 256  # stage-2 minibatch
    stage2_actor_lr: float = 3e-5  # Adam learning rate of the pretrained transformer in stage 2 (scratch: learning_rate)
    stage2_carry_transitions: Optional[int] = None
    """newest stage-1 slots carried into the stage-2 buffer at the hand-over, so the critics keep the data they were fit
    to (default: half of stage2_buffer_size; 0: an empty buffer, the paper's stage 2; docs/results.md)"""
    stage2_learning_starts: int = 5_000  # stage-2 env steps the pretrained transformer acts before updates
    # evaluation and logging
    eval_frequency: int = 5_000  # env steps between evaluations of both policies
    eval_episodes: int = 10  # deterministic episodes per evaluation of each policy
    num_eval_envs: int = 1  # parallel evaluation envs sharing eval_episodes
    dense_eval_steps: int = 10_000  # env steps after the switch evaluated every dense_eval_frequency steps (the hand-over dip)
    dense_eval_frequency: int = 1_000  # env steps between evaluations right after the switch
    log_frequency: int = 1_000  # env steps between TensorBoard scalars of losses and SPS
    # this machine
    num_envs: int = 1  # parallel training envs
    control_mode: str = "pd_ee_delta_pos"  # ManiSkill controller
    device: Literal["auto", "cpu", "cuda"] = "auto"  # training device; auto takes CUDA when torch sees it
    torch_deterministic: bool = True  # cudnn.deterministic on (and cudnn.benchmark off); CPU runs are deterministic either way
    compile: bool = False  # torch.compile the networks (for GPUs; it made CPU updates slower)
    # checkpoints and watching (after the divider)
    checkpoint: Optional[str] = None  # checkpoint to resume from, or a stage-1 checkpoint to start stage 2 from
    checkpoint_frequency: int = 50_000  # env steps between checkpoints (also written at the switch and the end)
    capture_video: bool = False  # record one eval episode of each policy every video_frequency evaluations (runs/RUN/videos/)
    video_frequency: int = 1  # evaluations between recorded videos
    evaluate: bool = False  # with --checkpoint: evaluate its policies on eval_episodes deterministic episodes; trains nothing

    @property
    def carry(self) -> int:
        """stage2_carry_transitions, where None is half of stage2_buffer_size (also after a resume that resizes it)."""
        return self.stage2_buffer_size // 2 if self.stage2_carry_transitions is None else self.stage2_carry_transitions


# ---- Environments ----------------------------------------------------------------------------------------------------
# The algorithm sees N envs as torch tensors on the training device, actions in [-1, 1] (VecEnv, after the divider,
# rescales them), each observation an Obs (after the divider): uint8 camera frames [..., H, W, 3] and robot states
# [..., state_dim], indexed and windowed as one tensor. envs.reset(seed) -> o_0 [N]; envs.step(a) -> (next_obs, final_obs,
# reward, terminated, done, finished): next_obs is the reset observation where an episode ended (done), final_obs the
# true o_{t+1}, and finished the (env, stats) of each episode that ended. Only `terminated` stops a bootstrap.


# ---- Networks --------------------------------------------------------------------------------------------------------
class Encoder(nn.Module):
    """The layers of ManiSkill's SAC-RGBD baseline CNN (with PyTorch's default init: the baseline zeroes its biases),
    uint8 [B, H, W, 3] -> [B, features]; 64x64 and 128x128 end on a 4x4x64 map."""

    def __init__(self, camera_size: int, features: int):
        super().__init__()
        self.cnn = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(4 if camera_size >= 128 else 2),
                                 nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                                 nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                                 nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                                 nn.Conv2d(64, 64, 1), nn.ReLU(), nn.Flatten())  # fmt: skip
        flat = self.cnn(torch.zeros(1, 3, camera_size, camera_size)).shape[1]
        self.fc = nn.Sequential(nn.Linear(flat, features), nn.ReLU())

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.fc(self.cnn(rgb.permute(0, 3, 1, 2).float() / 255))


def gaussian_head(out: torch.Tensor, log_std_min: float = -5.0, log_std_max: float = 2.0):  # shared
    """A head's output -> (pre-tanh mean, log-std), the log-std soft-clamped by tanh rescaling (CleanRL's bounds)."""
    mean, log_std = out.chunk(2, -1)
    return mean, log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(log_std) + 1)


def sample_action(mean: torch.Tensor, log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # shared
    """a = tanh(u), u = mean + std * eps (reparameterised), and log pi(a) [B] = log N(u) - sum log(1 - a^2 + 1e-6): the
    tanh correction for actions in [-1, 1] (VecEnv rescales them), equal to CleanRL's log(scale * (1 - a^2) + 1e-6)
    for bounds of +-1. Written out: torch.distributions.Normal checks its arguments, a host sync per call."""
    eps = torch.randn_like(mean)
    action = torch.tanh(mean + log_std.exp() * eps)
    log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi) - torch.log(1 - action.pow(2) + 1e-6)
    return action, log_prob.sum(1)


class Actor(nn.Module):
    """The accelerator's actor pi_phi: o_t encoded, [CNN features, state] -> (pre-tanh mean, log-std)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
                                 nn.Linear(hidden_dim, 2 * act_dim))  # fmt: skip

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_head(self.net(obs))


# own version: the critics read o_t encoded by the CNN, not windows
class QNetwork(nn.Module):
    """Critic Q_phi(o_t, a) on the encoded o_t: [CNN features, state]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim),
                                 nn.ReLU(), nn.Linear(hidden_dim, 1))  # fmt: skip

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], 1)).squeeze(1)


# own version: each frame embedded by its own CNN, joined with its state
class TransformerActor(nn.Module):
    """Transformer actor pi_theta: window [B, C] of Obs -> (pre-tanh mean, log-std) from the last token; own frame CNN."""

    def __init__(self, obs_dim, out_dim, context_len, d_model, n_layers, n_heads, d_ff, dropout, camera_size, cnn_features):
        super().__init__()
        self.frame_encoder = Encoder(camera_size, cnn_features)
        self.embed = nn.Linear(cnn_features + obs_dim, d_model)
        self.pos_embed = nn.Parameter(torch.randn(1, context_len, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, d_ff, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, out_dim)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(context_len), persistent=False)

    def forward(self, windows: Obs, frames: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """frames: the windows' frames already embedded [B, C, cnn_features] (the updates), else embedded here."""
        frames = self.embed_frames(windows.rgb) if frames is None else frames
        x = self.embed(torch.cat([frames, windows.state], 2)) + self.pos_embed
        return gaussian_head(self.head(self.norm(encode_last_token(self.encoder, x, self.causal_mask))))

    def embed_frames(self, rgb: torch.Tensor) -> torch.Tensor:
        """The transformer's CNN on frames [..., H, W, 3] -> [..., cnn_features]."""
        return self.frame_encoder(rgb.flatten(0, -4)).view(*rgb.shape[:-3], -1)


class Temperature(nn.Module):  # shared
    """SAC's learned temperature alpha = exp(log_alpha), from log_alpha 0 (alpha 1, as CleanRL and ManiSkill)."""

    def __init__(self):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.zeros(1))

    def forward(self) -> torch.Tensor:
        return self.log_alpha.exp()


class Learner:
    """Every network and optimizer of both stages."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, device: torch.device):
        sizes = (args.cnn_features + obs_dim, act_dim, args.hidden_dim)  # the actor and critics read o_t encoded
        config = (args.context_len, args.d_model, args.n_layers, args.n_heads, args.d_ff, args.dropout)
        # Alg. 1, lines 1-2: the accelerator's actor, twin critics with targets, the transformer (SAC: no target actors).
        self.encoder = Encoder(args.camera_size, args.cnn_features).to(device)  # the critics' CNN; their targets read it too
        self.actor = Actor(*sizes).to(device)
        self.qf1, self.qf2, self.qf1_target, self.qf2_target = (QNetwork(*sizes).to(device) for _ in range(4))
        self.transformer = TransformerActor(obs_dim, 2 * act_dim, *config, args.camera_size, args.cnn_features).to(device)
        self.temperature, self.target_entropy = Temperature().to(device), -float(act_dim)
        for target, online in [(self.qf1_target, self.qf1), (self.qf2_target, self.qf2)]:
            target.requires_grad_(False).load_state_dict(online.state_dict())
        self.transformer.eval()  # dropout only inside updates: it acts (and samples the next actions) in eval mode
        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)
        # The encoder is trained by the critic loss only: it sits here, once, and nowhere else.
        self.q_optimizer = adam([p for m in (self.encoder, self.qf1, self.qf2) for p in m.parameters()], args.q_learning_rate)
        self.alpha_optimizer = adam(self.temperature.parameters(), args.alpha_learning_rate)
        self.transformer_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate)  # stage 1: BC
        self.monitor = LossMonitor(LOSS_NAMES, device)

    def encode(self, obs: Obs) -> torch.Tensor:
        """o_t -> [CNN features, state], what the accelerator's actor and critics read."""
        return torch.cat([self.encoder(obs.rgb), obs.state], 1)

    def start_stage2(self, actor_lr: float) -> None:
        """Alg. 2, line 1: keep the critics (CNN, targets, Adam state) and the temperature (never reset); drop pi_phi. The
        transformer gets a fresh Adam: BC and policy gradients differ in scale."""
        self.actor = self.actor_optimizer = None
        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)

    def policies(self, stage1: bool, bc_steps: int) -> dict[str, Callable]:
        """Deterministic policies on windows (tanh of the mean): the transformer once BC has trained it, in stage 1 pi_phi."""
        self.transformer.eval()
        transformer, actor = self.transformer, self.actor
        policies = {"transformer": lambda w: torch.tanh(transformer(w)[0])} if bc_steps > 0 or not stage1 else {}
        return {**policies, "accelerator": lambda w: torch.tanh(actor(self.encode(w[:, -1]))[0])} if stage1 else policies


# ---- Windows and buffers ---------------------------------------------------------------------------------------------
# own version: windows of Obs (frames and states)
class ContextWindow:
    """Rolling windows of each env's last C observations; after a reset all C slots hold o_0 (never two episodes)."""

    def __init__(self, first_obs: Obs, context_len: int):
        self.windows = first_obs.repeat_step(context_len)

    def advance(self, next_obs: Obs, done: torch.Tensor) -> None:
        """next_obs: the observation the env returned (the reset observation where done)."""
        self.windows = next_obs.repeat_step(self.windows.state.shape[1]).where(done, self.windows.append_step(next_obs))


class Rollout:  # shared
    """The training envs at step t: o_t, w_t, episode ids (b + j + kN: unique across resumes) and steps in episode."""

    def __init__(self, envs: VecEnv, context_len: int, seed: int, first_episode_id: int):
        self.obs = envs.reset(seed=seed)
        self.window = ContextWindow(self.obs, context_len)
        self.episode_ids = first_episode_id + torch.arange(envs.num_envs, device=envs.device)
        self.episode_steps = torch.zeros(envs.num_envs, dtype=torch.long, device=envs.device)

    def advance(self, next_obs, done: torch.Tensor) -> None:  # next_obs: o_{t+1} as the envs return it
        self.window.advance(next_obs, done)
        self.episode_steps = torch.where(done, 0, self.episode_steps + 1)
        self.episode_ids = torch.where(done, self.episode_ids + len(self.episode_ids), self.episode_ids)
        self.obs = next_obs


# own version: uint8 frame windows with their states
class TrajectoryBuffer:
    """T: (window, label) pairs for behaviour cloning, cleared after each BC round."""

    def __init__(self, capacity, context_len, frame_shape, state_dim, label_dim, device):
        frames = torch.zeros(capacity, context_len, *frame_shape, dtype=torch.uint8, device=device)  # uint8, as rendered
        self.windows = Obs(frames, torch.zeros(capacity, context_len, state_dim, device=device))
        self.labels = torch.zeros(capacity, label_dim, device=device)
        self.size = 0

    def add(self, windows: Obs, labels: torch.Tensor) -> None:
        n = windows.shape[0]
        if self.size + n > self.windows.shape[0]:
            raise RuntimeError("trajectory buffer overflow: BC rounds must clear T every bc_frequency steps")
        self.windows[self.size : self.size + n], self.labels[self.size : self.size + n] = windows, labels
        self.size += n


# own version: observations are Obs (frame and state)
@dataclass
class Batch:
    obs: Obs  # o_t                     frames [B, H, W, 3], states [B, state_dim]
    next_obs: Obs  # o_{t+1}                 (the same)
    actions: torch.Tensor  # a_t in [-1, 1]        [B, act_dim]
    rewards: torch.Tensor  # r_t                   [B]
    terminations: torch.Tensor  # 1 if o_{t+1} is terminal [B]
    windows: Obs  # w_t                     frames [B, C, H, W, 3], states [B, C, state_dim]
    next_windows: Obs  # w_{t+1}                 (the same)


# own version: each frame stored once, final frames in rows of their own
class ReplayBuffer:
    """Each frame stored once: slot k holds o_t, a_t, r_t, terminated, episode id and step; o_{t+1} is the same env's next
    slot (N envs write a row of N a step). ManiSkill's envs here end episodes together; their final observations get a
    row of their own. `sampleable`: o_{t+1} stored (not final rows, not the newest step: after a resume, never)."""

    KEYS = ("rgb", "state", "actions", "rewards", "terminations", "episode_ids", "episode_steps", "sampleable")

    def __init__(self, capacity, frame_shape, state_dim, act_dim, num_envs, device):
        self.num_envs, self.device = num_envs, device
        self.capacity = math.ceil(capacity / num_envs) * num_envs
        self.rgb = torch.zeros(self.capacity, *frame_shape, dtype=torch.uint8, device=device)
        self.state = torch.zeros(self.capacity, state_dim, device=device)
        self.actions = torch.zeros(self.capacity, act_dim, device=device)
        self.rewards, self.terminations = torch.zeros(self.capacity, device=device), torch.zeros(self.capacity, device=device)
        self.episode_ids = torch.full((self.capacity,), -1, dtype=torch.long, device=device)
        self.episode_steps = torch.zeros(self.capacity, dtype=torch.long, device=device)
        self.sampleable = torch.zeros(self.capacity, dtype=torch.bool, device=device)
        self.open = False  # the newest row is a step awaiting its o_{t+1}
        self.pos, self.size = 0, 0

    def add(self, obs: Obs, final_obs: Obs, actions, rewards, terminations, done, episode_ids, episode_steps) -> None:
        """A row of o_t; at an episode end also a row of final_obs (a host sync, as in ManiSkill's auto-reset)."""
        if 0 < (ended := int(done.sum())) < self.num_envs:  # a final row for all N envs holds only where all N ended
            raise RuntimeError(f"{ended} of {self.num_envs} envs ended an episode: the RGB buffer needs them to end together")
        rows = [(obs, episode_steps, True)] + [(final_obs, episode_steps + 1, False)] * bool(ended)
        for row, steps, opens in rows:
            N, previous = self.num_envs, (self.pos - self.num_envs) % self.capacity
            self.sampleable[previous : previous + N] = self.open  # an open step's o_{t+1} is this row
            for key, value in zip(self.KEYS, (row.rgb, row.state, actions, rewards, terminations, episode_ids, steps, False)):
                getattr(self, key)[self.pos : self.pos + N] = value
            self.pos, self.size, self.open = (self.pos + N) % self.capacity, min(self.size + N, self.capacity), opens

    def window_slots(self, idx: torch.Tensor, context_len: int) -> torch.Tensor:
        """Slot indices [B, C] of the windows ending at slots idx (oldest first)."""
        back = torch.arange(context_len - 1, -1, -1, device=self.device)  # C-1, ..., 0
        candidates = (idx[:, None] - back * self.num_envs) % self.capacity
        same_episode = self.episode_ids[candidates] == self.episode_ids[idx, None]
        valid = same_episode & (self.episode_steps[candidates] == self.episode_steps[idx, None] - back)
        reach = valid.flip(1).long().cumprod(1).sum(1) - 1  # steps back available contiguously from the newest
        return (idx[:, None] - torch.minimum(back[None], reach[:, None]) * self.num_envs) % self.capacity

    def sample(self, batch_size: int, context_len: int) -> Batch:
        idx = torch.multinomial(self.sampleable.float(), batch_size, replacement=True)  # uniform over the sampleable
        slots, following = self.window_slots(idx, context_len), (idx + self.num_envs) % self.capacity
        windows, next_obs = Obs(self.rgb[slots], self.state[slots]), Obs(self.rgb[following], self.state[following])
        rest = (self.actions[idx], self.rewards[idx], self.terminations[idx], windows, windows.append_step(next_obs))
        return Batch(windows[:, -1], next_obs, *rest)  # o_t: the window's last slot

    def copy_newest(self, source: ReplayBuffer, count: int) -> int:
        """Fill this (empty) buffer with the newest `count` slots of `source`, oldest first; returns how many. Episode
        ids and steps come along, each env's slots stay N apart: windows continue into what the same episodes add next."""
        count = min(count, source.size, self.capacity) // self.num_envs * self.num_envs
        slots = (source.pos - count + torch.arange(count, device=self.device)) % source.capacity
        for k in self.KEYS:
            getattr(self, k)[:count] = getattr(source, k)[slots]
        self.pos, self.size, self.open = count % self.capacity, count, source.open and count > 0  # none: no step awaits
        return count


# ---- Updates ---------------------------------------------------------------------------------------------------------
# gradient_step: zero_grad, backward, step, the loss watched for NaN and inf. soft_update(learner, names, tau):
# theta' <- tau * theta + (1 - tau) * theta' for the named networks' targets. Both follow the divider.
def sac_actor_loss(learner: Learner, output: tuple[torch.Tensor, torch.Tensor], encoded: torch.Tensor):
    """SAC's policy loss E[alpha log pi(a|.) - min_i Q_i(o_t, a)] (alpha fixed) from the actor's output, and log pi."""
    actions, log_pi = sample_action(*output)
    q = torch.min(learner.qf1(encoded, actions), learner.qf2(encoded, actions))
    return (learner.temperature().detach() * log_pi - q).mean(), log_pi


# own version: images: the critics and pi_phi read o_t through the critic CNN, pi_theta its windows through its own
def sac_update(learner: Learner, actor: str, batch: Batch, args: Args, frames: Optional[torch.Tensor] = None) -> dict:
    """One SAC update for the actor named `actor` with its Adam: "actor" (pi_phi, stage 1) or "transformer" (pi_theta,
    stage 2, `frames`: w_t's frames embedded once by its own CNN, without dropout): the critics, the actor, the
    temperature and the critic targets, each once. The critic CNN learns by the critic loss alone (pi_phi: detached)."""
    policy, optimizer = getattr(learner, actor), getattr(learner, f"{actor}_optimizer")
    # Alg. 1, lines 10-13 / Alg. 2, lines 5-8, for SAC: the clipped double-Q soft target, a' sampled from the policy.
    with torch.no_grad():
        next_encoded = learner.encode(batch.next_obs)
        if frames is None:
            next_output = policy(next_encoded)
        else:  # w_{t+1}'s frames: w_t's shifted by one, then o_{t+1}'s
            next_frames = torch.cat([frames[:, 1:], policy.embed_frames(batch.next_obs.rgb)[:, None]], 1)
            next_output = policy(batch.next_windows, next_frames)
        next_actions, next_log_pi = sample_action(*next_output)
        next_q = torch.min(learner.qf1_target(next_encoded, next_actions), learner.qf2_target(next_encoded, next_actions))
        next_q = next_q - learner.temperature() * next_log_pi
        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q  # truncated episodes bootstrap
    encoded = learner.encode(batch.obs)  # with gradients: the critic loss trains the encoder
    qf1_values = learner.qf1(encoded, batch.actions)
    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(encoded, batch.actions), target_q)
    stats = {"qf_loss": gradient_step(learner, "qf_loss", qf_loss, learner.q_optimizer), "qf1_values": qf1_values.detach()}
    # Alg. 1, lines 17-20 / Alg. 2, lines 10-13, for SAC: the policy step (dropout on), the temperature step toward
    # the target entropy on the same sample (Stable-Baselines3's way; CleanRL draws a second one), the critic targets.
    policy.train()
    encoded = encoded.detach()
    output = policy(encoded) if frames is None else policy(batch.windows, frames)
    actor_loss, log_pi = sac_actor_loss(learner, output, encoded)
    stats["actor_loss"] = gradient_step(learner, "actor_loss", actor_loss, optimizer)
    policy.eval()
    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()
    stats["alpha_loss"] = gradient_step(learner, "alpha_loss", alpha_loss, learner.alpha_optimizer)
    stats["alpha"] = learner.temperature().detach()
    soft_update(learner, ("qf1", "qf2"), args.tau)
    return stats  # tensors, reduced only when logged


def bc_loss_of(output: tuple[torch.Tensor, torch.Tensor], labels: torch.Tensor) -> torch.Tensor:  # shared
    """Alg. 3's MSE for a Gaussian policy: pre-tanh mean and log-std to the accelerator's (labels: mean, then log-std)."""
    label_mean, label_log_std = labels.chunk(2, 1)
    return F.mse_loss(output[0], label_mean) + F.mse_loss(output[1], label_log_std)


def bc_round(learner: Learner, trajectories: TrajectoryBuffer, args: Args) -> dict:
    """Alg. 3: bc_epochs shuffled passes over T, then clear T (SAC: no target transformer; no Alg. 4 on images)."""
    transformer = learner.transformer
    windows, labels = trajectories.windows[: trajectories.size], trajectories.labels[: trajectories.size]

    def output(w: Obs):  # pi_theta(w), each distinct frame of the minibatch through the CNN once
        return transformer(w, embed_distinct_frames(transformer, w.rgb))

    with torch.no_grad():  # held-out figure (T is fresh), in minibatches: a full T's frames at once take gigabytes
        transformer.eval()
        n, B = trajectories.size, args.bc_batch_size
        chunks = [(windows[i : i + B], labels[i : i + B]) for i in range(0, n, B)]
        fresh_loss = sum(bc_loss_of(output(w), y) * len(y) for w, y in chunks) / n
    transformer.train()
    losses = []
    for _ in range(args.bc_epochs):
        order = torch.randperm(trajectories.size, device=labels.device)
        for first in range(0, trajectories.size, args.bc_batch_size):
            idx = order[first : first + args.bc_batch_size]
            w, y = windows[idx], labels[idx]
            # Alg. 3, lines 2-4: MSE to the accelerator's noise-free mean and log-std.
            losses.append(gradient_step(learner, "bc_loss", bc_loss_of(output(w), y), learner.transformer_optimizer))
    transformer.eval()
    trajectories.size = 0  # Alg. 1, line 15: cleared, T holds only fresh data
    return {"bc_loss_fresh": fresh_loss, "bc_loss": torch.stack(losses).mean(), "bc_steps": len(losses)}


# ---- Evaluation and logging ------------------------------------------------------------------------------------------
def run_evaluation(args: Args, learner: Learner, eval_envs, run: RunState, log, stage1: bool, again=None):  # shared
    """Evaluate the learner's policies by deterministic episodes (play_episodes, after the divider), seeded alike for
    both, new ones at each evaluation (`again`: the episodes of the earlier evaluation of that index); log them."""
    began, results, index = time.time(), {}, run.eval_count if again is None else again
    seed = args.seed + 1_000_000 + index * args.num_eval_envs
    record = args.capture_video and index % args.video_frequency == 0
    run.eval_count += again is None
    for name, policy in learner.policies(stage1, run.bc_steps).items():
        video = os.path.join(log.run_dir, "videos", f"{name}_step{run.global_step}.mp4") if record else None
        episodes = play_episodes(policy, eval_envs, args.eval_episodes, args.context_len, seed, video)
        results[name] = {k: float(np.mean([e[k] for e in episodes])) for k in episodes[0]}
    log.evaluation(results, run, time.time() - began)
    return results


# ---- Stage 1: acceleration (Alg. 1) ----------------------------------------------------------------------------------
def run_stage1(args, envs, eval_envs, learner, rb, trajectories, rollout, run, log, save) -> str:
    """The accelerator learns by SAC and trains the transformer by BC until an evaluation ends stage 1; returns why."""
    N, latest = args.num_envs, {}
    while True:
        safe_point()  # SIGINT/SIGTERM stop the run here, between env steps (after the divider)
        step = run.global_step
        # Alg. 1, lines 5-6: uniform random actions first, then a sample of pi_phi(.|o_t).
        with torch.no_grad():
            mean, log_std = learner.actor(learner.encode(rollout.obs))
            actions = sample_action(mean, log_std)[0] if step >= args.learning_starts else torch.rand_like(mean) * 2 - 1
        next_obs, final_obs, rewards, terminations, done, finished = env_step(envs, learner.monitor, actions)
        # Alg. 1, line 7: store the transition; o_{t+1} is the true final observation at an episode end.
        rb.add(rollout.obs, final_obs, actions, rewards, terminations, done, rollout.episode_ids, rollout.episode_steps)
        # Alg. 1, lines 8-9: push (w_t, noise-free label: pi_phi's pre-tanh mean and log-std) into T.
        if step >= args.learning_starts and args.bc_epochs > 0:  # (no state noise on images: docs/method.md)
            trajectories.add(rollout.window.windows, torch.cat([mean, log_std], 1))
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log.episodes(finished, step)

        # Alg. 1, lines 10-13 and 17-20: the accelerator's SAC update.
        if step > args.learning_starts and rb.size >= args.batch_size:
            for _ in updates_due(run, args.utd * N):
                batch = rb.sample(args.batch_size, context_len=1)  # pi_phi and the critics read o_t alone
                latest.update(sac_update(learner, "actor", batch, args))

        # Alg. 1, lines 14-16: a behaviour-cloning round on T (Alg. 3), then T is cleared.
        if args.bc_epochs > 0 and crossed(step - N, step, args.bc_frequency) and trajectories.size > 0:
            stats = bc_round(learner, trajectories, args)
            run.bc_steps += stats.pop("bc_steps")
            log.scalars(stats, step, "losses/")
            log.scalars({"bc_steps": run.bc_steps}, step, "charts/")
        log.losses(latest, step, run.stage)

        # Evaluation of both policies; the switch rules read the transformer's.
        if crossed(step - N, step, args.eval_frequency) or step >= args.stage1_steps:
            results = run_evaluation(args, learner, eval_envs, run, log, stage1=True)
            if run.bc_steps > 0:  # before the first BC round the transformer is still random
                run.transformer_evals.append(eval_metric(results["transformer"]))
            if (reason := why_stage1_ends(args, step, run.transformer_evals)) is not None:
                run.stage1_done = True
                return reason
        if crossed(step - N, step, args.checkpoint_frequency):
            save("latest")


# ---- The switch and the hand-over (Alg. 2, line 1) -------------------------------------------------------------------
def eval_metric(stats: dict) -> float:  # shared
    """What the switch rules compare: the success rate where the task has one (ManiSkill), else the return."""
    return stats["success_once"] if "success_once" in stats else stats["return"]


def why_stage1_ends(args: Args, global_step: int, transformer_evals: list[float]) -> Optional[str]:  # shared
    """Why stage 1 ends at this evaluation, or None. transformer_evals: the evals since BC began."""
    if global_step >= args.stage1_steps:
        return f"stage1_steps budget of {args.stage1_steps} spent"
    if args.stage2_steps == 0 or not transformer_evals:
        return None
    if args.switch_threshold is not None and transformer_evals[-1] >= args.switch_threshold:
        return f"transformer eval {transformer_evals[-1]:.3f} reached switch_threshold {args.switch_threshold}"
    p = args.switch_patience
    if p is not None and len(transformer_evals) > p:  # Keras EarlyStopping's rule: equal to the best is no gain
        best_before = max(transformer_evals[:-p])
        if max(transformer_evals[-p:]) <= best_before + args.switch_min_delta:
            return f"transformer eval plateaued: no gain above {args.switch_min_delta} over {best_before:.3f} in {p} evaluations"  # fmt: skip
    return None


def actor_lr_in_stage2(args: Args, from_scratch: bool) -> float:  # shared
    """stage2_actor_lr is tuned for a pretrained transformer; the from-scratch baseline uses learning_rate."""
    return args.learning_rate if from_scratch else args.stage2_actor_lr


def hand_over(args, learner, stage1_rb, run, log, replay_buffer, reason):  # shared
    """The transformer takes over the critics (targets, Adam state); returns a new buffer with the newest stage-1 data."""
    run.stage, run.stage1_done, run.switch_step, run.switch_reason = 2, True, run.global_step, reason
    learner.start_stage2(lr := actor_lr_in_stage2(args, from_scratch=run.global_step == 0))
    rb = replay_buffer(args.stage2_buffer_size)
    carried = rb.copy_newest(stage1_rb, args.carry) if stage1_rb is not None else 0
    print(f"== stage 2 at step {run.global_step}: {reason}")
    if carried:
        print(f"  stage-2 buffer starts with the newest {carried} stage-1 transitions (--stage2-carry-transitions)")
    log.writer.add_text("charts/switch_reason", reason, run.global_step)
    log.scalars({"switch_step": run.global_step, "stage2_actor_lr": lr}, run.global_step, "charts/")  # the lr in use
    return rb


# ---- Stage 2: online fine-tuning (Alg. 2) ----------------------------------------------------------------------------
# own version: frame windows, each frame through the transformer's CNN once per update
def run_stage2(args, envs, eval_envs, learner, rb, rollout, run, log, save) -> None:
    """The transformer acts and is fine-tuned by SAC with the critics and temperature; from scratch, this loop alone."""
    N, C, latest = args.num_envs, args.context_len, {}
    from_scratch, end = run.switch_step == 0, run.switch_step + args.stage2_steps
    while run.global_step < end:
        safe_point()
        step = run.global_step
        stage2_step = step - run.switch_step
        # Alg. 2, line 3: the transformer acts on w_t by sampling (dropout off), from the first stage-2 step on.
        with torch.no_grad():
            if from_scratch and step < args.learning_starts:
                actions = torch.rand(N, envs.act_dim, device=envs.device) * 2 - 1
            else:
                actions, _ = sample_action(*learner.transformer(rollout.window.windows))
        next_obs, final_obs, rewards, terminations, done, finished = env_step(envs, learner.monitor, actions)
        # Alg. 2, line 4: store the transition (an episode end also writes its final frame's row); windows by index.
        rb.add(rollout.obs, final_obs, actions, rewards, terminations, done, rollout.episode_ids, rollout.episode_steps)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log.episodes(finished, step)

        # Alg. 2, lines 5-15: SAC with the transformer actor on windows.
        ready = stage2_step >= args.stage2_learning_starts and (not from_scratch or step > args.learning_starts)
        if ready and rb.size >= args.stage2_batch_size:
            for _ in updates_due(run, args.utd * N):
                batch = rb.sample(args.stage2_batch_size, C)
                frames = learner.transformer.embed_frames(batch.windows.rgb)  # each frame once; w_{t+1} shares C - 1
                latest.update(sac_update(learner, "transformer", batch, args, frames))
        log.losses(latest, step, run.stage)

        # Evaluation: dense right after the switch, where the hand-over dip happens.
        dense = stage2_step + N <= args.dense_eval_steps
        if crossed(step - N, step, args.dense_eval_frequency if dense else args.eval_frequency) or step >= end:
            run_evaluation(args, learner, eval_envs, run, log, stage1=False)
        if crossed(step - N, step, args.checkpoint_frequency):
            save("latest")


# ---- train: stage 1 -> hand-over -> stage 2 --------------------------------------------------------------------------
def make_buffers(args: Args, envs: VecEnv, device: torch.device) -> tuple[TrajectoryBuffer, Callable]:
    """T, for one BC round of (window, label) pairs, and the maker of both stages' replay buffers (by capacity)."""

    def replay_buffer(capacity: int) -> ReplayBuffer:
        rb = ReplayBuffer(capacity, envs.frame_shape, envs.obs_dim, envs.act_dim, args.num_envs, device)
        print(f"  replay buffer: {rb.capacity} slots of {sum(getattr(rb, k)[0].nbytes for k in rb.KEYS)} bytes")
        return rb

    labels = 2 * envs.act_dim  # the accelerator's pre-tanh mean and log-std
    T = TrajectoryBuffer(args.bc_frequency + args.num_envs, args.context_len, envs.frame_shape, envs.obs_dim, labels, device)
    return T, replay_buffer


def train(argv: list[str]) -> None:  # shared
    setup = start_run(argv)  # the flags, a checkpoint to resume, the run directory (after the divider)
    args, run = setup.args, setup.run
    if args.evaluate:
        return evaluate_checkpoint(setup)
    torch.manual_seed(args.seed)  # one torch RNG drives every random number of the run (init, noise, sampling)
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = args.torch_deterministic, not args.torch_deterministic
    envs = make_vec_env(args, setup.family, setup.device, args.num_envs)
    eval_envs = make_vec_env(args, setup.family, setup.device, args.num_eval_envs, render=args.capture_video)
    if note := getattr(envs, "note", None):  # a start line that an env maker may set (the LSTM script's mask)
        print(note, flush=True)
    learner = Learner(args, envs.obs_dim, envs.act_dim, setup.device)
    trajectories, replay_buffer = make_buffers(args, envs, setup.device)
    rb, rollout = resume_or_start(setup, envs, learner, trajectories, replay_buffer)  # Alg. 1, line 3
    log = Logger(setup.run_dir, args, run)

    def save(name: str) -> str:
        run.cpu_seconds, path = log.cpu_seconds(), os.path.join(setup.run_dir, "checkpoints", f"{name}.pt")
        return write_checkpoint(path, args, run, learner, rb, rollout, episodes_in_flight(envs, rollout, trajectories))

    with stopping_safely(save, run, setup.run_dir, [log.writer, envs, eval_envs]):
        at_switch = run.stage == 1 and run.stage1_done  # already: --stage1-steps 0, or a stage-1 checkpoint
        reason = "stage 2 started from a stage-1 checkpoint" if run.global_step else "stage 1 skipped (--stage1-steps 0)"
        if not run.stage1_done:
            reason = run_stage1(args, envs, eval_envs, learner, rb, trajectories, rollout, run, log, save)
            if args.stage2_steps > 0 or args.bc_epochs > 0:  # with --stage2-steps 0, stage 2 can start from it later
                save("stage1")
        if run.stage == 1 and args.stage2_steps > 0:
            if not args.carry:  # nothing to carry: stage 1's buffer is freed before stage 2's is made
                rb = None
            rb = hand_over(args, learner, rb, run, log, replay_buffer, reason)
            if at_switch and run.global_step > 0:  # the transformer at the switch, on stage 1's last evaluation's episodes
                run_evaluation(args, learner, eval_envs, run, log, stage1=False, again=run.eval_count - 1)
        if run.stage == 2:
            run_stage2(args, envs, eval_envs, learner, rb, rollout, run, log, save)
        else:
            print(f"== stage 1 done at step {run.global_step} (--stage2-steps 0: accelerator baseline)")
        print(f"done: {run.global_step} steps; final checkpoint {save('final')}")


# === Beyond the algorithm ===
# The machinery: non-finite checks, logging, the command line, env adapters, checkpoints and resume, speed-ups (the
# last-token encoder, fused Adam), signals, the evaluation episodes and videos, --evaluate.


@dataclass
class RunState:  # shared
    """The run's counters: with the networks, optimizers, RNG, buffer and episodes in flight, all a checkpoint holds."""

    global_step: int = 0
    stage: int = 1
    stage1_done: bool = False
    switch_step: Optional[int] = None
    switch_reason: Optional[str] = None
    update_count: int = 0
    bc_steps: int = 0
    eval_count: int = 0
    transformer_evals: list[float] = field(default_factory=list)  # the switch rules' history, since BC began
    updates_owed: float = 0.0  # fractional gradient steps carried over (utd * num_envs need not be whole)
    next_episode_id: int = 0  # episode ids stay unique across a resume
    cpu_seconds: float = 0.0  # the process CPU time of the run so far, at the last save


def updates_due(run: RunState, updates_per_env_step: float):  # shared
    """Yield once per gradient step owed after an env step (utd * num_envs, fractions carried over)."""
    run.updates_owed += updates_per_env_step
    while run.updates_owed >= 1:
        run.updates_owed -= 1
        run.update_count += 1
        yield


def crossed(previous: int, now: int, every: int) -> bool:  # shared
    """True if a multiple of `every` lies in (previous, now]."""
    return now // every > previous // every


LOSS_NAMES = ("qf_loss", "actor_loss", "alpha_loss", "bc_loss")


class LossMonitor:  # shared
    """Running sums of the losses on the device: one NaN or inf makes its sum non-finite for good, with no host sync."""

    def __init__(self, names: tuple[str, ...], device: torch.device):
        self.names, self.sums = names, torch.zeros(len(names), device=device)

    def watch(self, name: str, loss: torch.Tensor) -> None:
        self.sums[self.names.index(name)].add_(loss.detach())

    def check(self, host_sums: Optional[np.ndarray] = None) -> None:
        sums = self.sums.cpu().numpy() if host_sums is None else host_sums
        if not np.isfinite(sums).all():
            raise NonFiniteLoss(", ".join(n for n, v in zip(self.names, sums) if not np.isfinite(v)))


@torch.no_grad()
def soft_update(learner: Learner, names: tuple[str, ...], tau: float) -> None:  # shared
    """theta' <- tau * theta + (1 - tau) * theta' for the named networks' targets, in one fused foreach kernel."""
    online = [p for name in names for p in getattr(learner, name).parameters()]
    torch._foreach_lerp_([p for name in names for p in getattr(learner, f"{name}_target").parameters()], online, tau)


def gradient_step(learner: Learner, name: str, loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> torch.Tensor:  # shared
    """One optimizer step on the loss, watched for NaN and inf (LossMonitor); returns it detached."""
    learner.monitor.watch(name, loss)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.detach()


def env_step(envs: VecEnv, monitor: LossMonitor, actions: torch.Tensor):  # shared
    """Step the training envs; the same transfer carries the loss sums: a non-finite loss stops the run at the next step."""
    host = torch.cat([actions.flatten(), monitor.sums]).cpu().numpy()
    monitor.check(host[actions.numel() :])
    return envs.step(actions, host[: actions.numel()].reshape(actions.shape))


class Logger:  # shared
    """TensorBoard scalars and the progress lines. SPS counts training env steps per second, evaluations excluded."""

    EVAL_TAGS = {"return": "_return", "success_once": "_success", "success_at_end": "_success_at_end"}  # eval/<policy><tag>

    def __init__(self, run_dir: str, args: Args, run: RunState):
        from torch.utils.tensorboard import SummaryWriter  # here: --help and bad input need no tensorboard

        self.run_dir, self.args, self.writer = run_dir, args, SummaryWriter(run_dir)
        table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
        self.writer.add_text("hyperparameters", table)
        self.time, self.step, self.excluded, self.sps = time.time(), run.global_step, 0.0, float("nan")
        self.cpu_origin = time.process_time() - run.cpu_seconds  # charts/cpu_time adds up the CPU seconds of all pieces

    def cpu_seconds(self) -> float:  # a time axis that a busy neighbour on a shared machine does not stretch
        return time.process_time() - self.cpu_origin

    def scalars(self, values: dict, step: int, prefix: str = "") -> None:
        for name, value in values.items():
            self.writer.add_scalar(prefix + name, value.item() if isinstance(value, torch.Tensor) else value, step)

    def episodes(self, finished: list, step: int) -> None:
        for _, stats in finished:
            self.scalars({"episodic_return": stats["return"], "episodic_length": stats["length"]}, step, "charts/")

    def losses(self, latest: dict, step: int, stage: int) -> None:
        """Every log_frequency steps: SPS, the stage and the latest losses (reduced only here; qf: the twins' mean)."""
        if not crossed(step - self.args.num_envs, step, self.args.log_frequency):
            return
        now = time.time()
        self.sps = (step - self.step) / max(now - self.time - self.excluded, 1e-9)
        self.time, self.step, self.excluded = now, step, 0.0
        self.scalars({"SPS": self.sps, "stage": stage, "cpu_time": self.cpu_seconds()}, step, "charts/")
        self.scalars({k: v.mean() / 2 if k == "qf_loss" else v.mean() for k, v in latest.items()}, step, "losses/")

    def evaluation(self, results: dict, run: RunState, seconds: float) -> None:
        parts = [f"step {run.global_step:>8}", f"stage {run.stage}", f"SPS {self.sps:6.1f}".replace("   nan", "     -")]
        for name, s in results.items():
            self.scalars({f"{name}{tag}": s[k] for k, tag in self.EVAL_TAGS.items() if k in s}, run.global_step, "eval/")
            parts.append(f"{name} {s['return']:9.2f}" + (f" (success {s['success_once']:.2f})" if "success_once" in s else ""))
        self.scalars({"cpu_time": self.cpu_seconds()}, run.global_step, "charts/")
        print(" | ".join(parts), flush=True)
        self.excluded += seconds


class UsageError(Exception):  # shared
    """Bad input: reported as one line on stderr with exit code 2."""


class NonFiniteLoss(Exception):  # shared
    """A loss became NaN or inf: the run stops without saving."""


class CheckpointError(Exception):  # shared
    """A checkpoint could not be written (a full disk): one line with what it needs and where to resume from."""


class Interrupted(Exception):  # shared
    """SIGINT or SIGTERM arrived: at the next safe point the run saves a checkpoint and says how to resume."""


def main(argv: Optional[list[str]] = None) -> None:  # shared
    try:
        train(sys.argv[1:] if argv is None else argv)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


# What an env family changes in Args where no flag is given (the paper's ManiSkill tables; a CPU simulates one env).
FAMILY_DEFAULTS = {
    "maniskill": dict(num_envs=50, num_eval_envs=16, eval_episodes=16),
    "maniskill on a CPU": dict(num_envs=1, num_eval_envs=1, eval_episodes=10),
}  # fmt: skip
# --help's description (Args' docstring) ends with the table, so the help and the run cannot disagree.
Args.__doc__ += " Where the default depends on the env family and the device: " + " ".join(
    f"{family}: " + ", ".join(f"{k}={v}" for k, v in defaults.items()) + "." for family, defaults in FAMILY_DEFAULTS.items()
)


# With --checkpoint, fields come from the checkpoint unless given; a flag that conflicts with LOCKED_FIELDS (envs, networks)
# is refused, COMMAND_FIELDS are this command's alone; POSITIVE_FIELDS must be > 0.
LOCKED_FIELDS = """env_id num_envs control_mode camera_size hidden_dim cnn_features context_len d_model n_layers
    n_heads d_ff dropout""".split()
COMMAND_FIELDS = ("checkpoint", "device", "compile", "evaluate", "capture_video", "video_frequency")
POSITIVE_FIELDS = """num_envs eval_episodes num_eval_envs eval_frequency dense_eval_frequency log_frequency batch_size
    buffer_size hidden_dim context_len d_model n_layers n_heads d_ff bc_frequency bc_batch_size camera_size cnn_features
    stage2_buffer_size stage2_batch_size checkpoint_frequency learning_rate q_learning_rate
    alpha_learning_rate switch_patience bc_learning_rate stage2_actor_lr utd tau video_frequency""".split()
CHECKPOINT_FORMAT = "accelerator-checkpoint-v4"  # v4: the buffer's filled slots only, and the episodes in flight


def parse_args(argv: list[str]) -> tuple[Args, set[str]]:  # shared
    """tyro's parser, its boxed error folded into one UsageError line; and the typed fields (which override a checkpoint)."""
    captured, names = io.StringIO(), {f.name for f in fields(Args)}
    typed = {t[2:].split("=", 1)[0].replace("-", "_") for t in argv if t.startswith("--")}
    given = {n for n in typed if n in names} | {n[3:] for n in typed if n.startswith("no_") and n[3:] in names}
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv), given
    except SystemExit as e:
        if e.code in (0, None):
            raise
        box = [line.strip("│╭╮╰╯─ ") for line in captured.getvalue().splitlines()[1:]]
        raise UsageError(" ".join(itertools.takewhile(bool, box)) or "invalid command line (see --help)")


def env_family(env_id: str) -> str:  # shared
    """'maniskill' for ManiSkill ids, 'gymnasium' for everything gymnasium can make."""
    if ":" in env_id or (env_id in gym.registry and "mani_skill" not in sys.modules):
        return "gymnasium"
    with contextlib.suppress(ImportError), warnings.catch_warnings():  # SAPIEN's own Vulkan loader is a fine fallback
        warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill ids)
    registered = getattr(sys.modules.get("mani_skill.utils.registration"), "REGISTERED_ENVS", {})
    if env_id in registered or env_id in gym.registry:
        return "maniskill" if env_id in registered else "gymnasium"
    raise UsageError(f"unknown env id '{env_id}'" + ("" if registered else " (ManiSkill is not installed)"))


def resolve_args(args: Args, given: set[str], checkpoint_args: Optional[dict], cuda: bool):  # shared
    """The checkpoint's settings (or the env family's defaults) where no flag was given, validated."""
    values = asdict(args)
    for name in LOCKED_FIELDS if checkpoint_args is not None else ():
        if name in values and name in given and values[name] != checkpoint_args[name]:
            raise UsageError(f"--{name.replace('_', '-')} {values[name]} conflicts with the checkpoint's "
                             f"{checkpoint_args[name]}; drop the flag to use the checkpoint's value")  # fmt: skip
    values.update({k: v for k, v in (checkpoint_args or {}).items() if k in values and k not in given | set(COMMAND_FIELDS)})
    family = env_family(values["env_id"])
    defaults = {**FAMILY_DEFAULTS.get(family, {}), **({} if cuda else FAMILY_DEFAULTS.get(f"{family} on a CPU", {}))}
    values.update(filled := {k: v for k, v in defaults.items() if k not in given and checkpoint_args is None})
    validate(args := Args(**values))
    return args, family, filled


def validate(a: Args) -> None:  # shared
    """Nonsense values get one clear line (a UsageError) instead of a failure deep inside the run."""
    for f in fields(a):
        value, flag = getattr(a, f.name), "--" + f.name.replace("_", "-")
        if f.name in POSITIVE_FIELDS and value is not None and not value > 0:
            raise UsageError(f"{flag} must be > 0 (got {value})")
        if type(value) in (int, float) and f.name != "switch_threshold" and not value >= 0:
            raise UsageError(f"{flag} must be >= 0 (got {value})")
        if f.name.endswith("dropout") and not value < 1:
            raise UsageError(f"{flag} must be in [0, 1) (got {value})")
    for ok, message in [
        (a.gamma <= 1, f"--gamma must be in [0, 1] (got {a.gamma})"),
        (a.tau <= 1, f"--tau must be in (0, 1] (got {a.tau})"),
        (a.d_model % a.n_heads == 0, f"--d-model {a.d_model} must be divisible by --n-heads {a.n_heads}"),
        (a.stage1_steps + a.stage2_steps > 0, "--stage1-steps 0 and --stage2-steps 0 leave nothing to run"),
        (a.batch_size <= a.buffer_size, "--batch-size is more than --buffer-size can ever hold"),
        (a.stage2_batch_size <= a.stage2_buffer_size, "--stage2-batch-size is more than --stage2-buffer-size can ever hold"),
        (a.carry <= a.stage2_buffer_size, f"--stage2-carry-transitions {a.carry} is more than --stage2-buffer-size holds"),
        (not a.bc_epochs or a.bc_batch_size <= a.bc_frequency, "--bc-batch-size is more than a BC round's windows (--bc-frequency)"),
        (not a.evaluate or a.checkpoint is not None, "--evaluate needs --checkpoint PATH (the policies to evaluate)"),
        (a.device != "cuda" or torch.cuda.is_available(), "--device cuda, but torch sees no CUDA device"),
        *own_checks(a),
    ]:  # fmt: skip
        if not ok:
            raise UsageError(message)


# own version: camera tasks of ManiSkill only, frames the CNN can take
def own_checks(a: Args) -> list[tuple[bool, str]]:
    """This script's checks beyond validate's: (condition that must hold, the line that says why not)."""
    maniskill, on_cpu = env_family(a.env_id) == "maniskill", a.device == "cpu" or not torch.cuda.is_available()
    return [
        (maniskill, f"{a.env_id} is not a ManiSkill id: this script reads its cameras (for states: sac_accel_state.py)"),
        (a.camera_size >= 32, f"--camera-size {a.camera_size} is too small: the CNN pools by 16 (at least 32 pixels)"),
        (not on_cpu or a.num_envs == a.num_eval_envs == 1,
         "ManiSkill on CPU (physx_cpu) simulates one env per instance: use --num-envs 1 and --num-eval-envs 1"),
    ]  # fmt: skip


@dataclass
class Setup:  # shared
    """What a run starts from: its settings, counters and run directory, and the checkpoint it resumes (if any)."""

    args: Args
    family: str  # 'gymnasium' or 'maniskill'
    device: torch.device
    run: RunState
    run_dir: str
    checkpoint: Optional[dict]  # freed once restored
    reseed: bool  # --seed given at a resume: a new RNG stream


def start_run(argv: list[str]) -> Setup:  # shared
    """Parse and resolve the flags, read a checkpoint, print the start lines."""
    cli_args, given = parse_args(argv)
    checkpoint = load_checkpoint(cli_args.checkpoint) if cli_args.checkpoint else None
    cuda = torch.cuda.is_available() and cli_args.device != "cpu"
    args, family, filled = resolve_args(cli_args, given, checkpoint["args"] if checkpoint else None, cuda)
    device = torch.device("cuda" if cuda else "cpu")
    run = RunState(**checkpoint["run"]) if checkpoint else RunState(stage1_done=args.stage1_steps == 0)
    base = os.path.join("runs", f"{args.env_id.replace(':', '_')}__{args.exp_name}__{args.seed}__")
    # A run started in the same second as an earlier one gets the next free second.
    run_dir = next(d for s in itertools.count(int(time.time())) if not os.path.exists(d := f"{base}{s}"))
    if args.capture_video and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo videos without a display: Mesa's EGL renders on the CPU
    if not args.evaluate:
        print(f"{SCRIPT_NAME}: {args.env_id} ({family}) on {device}; run dir {run_dir}", flush=True)
        if filled:
            print("  env-family defaults: " + ", ".join(f"{k}={v}" for k, v in filled.items()))
        if checkpoint is not None:
            stream = f"--seed {args.seed}: a new RNG stream from here" if "seed" in given else "the saved RNG stream continues"
            print(f"  resumed from {args.checkpoint} at step {run.global_step} (stage {run.stage}); settings from the "
                  f"checkpoint unless given as flags; {stream}")  # fmt: skip
        print("  " + plan_line(args), flush=True)
    return Setup(args, family, device, run, run_dir, checkpoint, reseed="seed" in given)


def resume_or_start(setup: Setup, envs: VecEnv, learner: Learner, trajectories, replay_buffer: Callable):  # shared
    """(replay buffer, rollout): fresh (Alg. 1, line 3: the stage-1 buffer, none where no stage-1 loop runs), or the
    checkpoint's learner as the stage it was in, RNG stream, buffer of the stage that continues, episodes in flight."""
    args, run, checkpoint = setup.args, setup.run, setup.checkpoint
    for name in Learner.MODULES if args.compile else ():
        getattr(learner, name).compile()
    if checkpoint:
        run.stage1_done = run.stage1_done or run.global_step >= args.stage1_steps  # a budget spent: the hand-over is next
        restore_learner(learner, checkpoint, args, run)
        if setup.reseed:  # a --seed given at the resume starts a new RNG stream: branched runs differ in every random number
            torch.manual_seed(args.seed)
        else:  # the saved stream continues: the resumed run replays the uninterrupted one
            torch.set_rng_state(checkpoint["rng"]["torch"])
            if torch.cuda.is_available() and args.device != "cpu" and "cuda" in checkpoint["rng"]:
                torch.cuda.set_rng_state(checkpoint["rng"]["cuda"])
        rb = restored_buffer(args, checkpoint, run, replay_buffer)
    else:
        rb = None if run.stage1_done else replay_buffer(args.buffer_size)
    rollout = Rollout(envs, args.context_len, args.seed + run.global_step, run.next_episode_id)
    if checkpoint:
        continue_episodes(checkpoint, envs, rollout, trajectories, setup.reseed)
        setup.checkpoint = None  # restored: its buffer copy is freed
    return rb, rollout


def restored_buffer(args: Args, checkpoint: dict, run: RunState, replay_buffer: Callable):  # shared
    """The saved buffer of the stage that continues; straight to the hand-over, the stage-1 buffer at its saved size
    for the carry (None without one)."""
    saved = checkpoint["buffer"]
    if run.stage == 1 and run.stage1_done:
        return load_buffer(replay_buffer(saved["capacity"]), saved) if args.carry else None
    rb = replay_buffer(args.buffer_size if run.stage == 1 else args.stage2_buffer_size)
    if saved["capacity"] != rb.capacity:
        raise UsageError(f"{args.checkpoint} holds a replay buffer of {saved['capacity']} slots, this run's has "
                         f"{rb.capacity}: a resume keeps the buffer size of its stage")  # fmt: skip
    return load_buffer(rb, saved)


def plan_line(args: Args) -> str:  # shared
    """The start line's account of both stages; a baseline says which one it is instead of settings it never uses."""
    bc = f"BC {args.bc_epochs} passes every {args.bc_frequency} steps" if args.bc_epochs else "no BC"
    stage1 = f"{args.stage1_steps} steps, {bc}" if args.stage1_steps else "none (the transformer learns from scratch)"
    lr, carry = actor_lr_in_stage2(args, from_scratch=not args.stage1_steps), args.stage1_steps and args.carry
    stage2 = f"{args.stage2_steps} steps, buffer {args.stage2_buffer_size}, actor lr {lr}, learning starts {args.stage2_learning_starts}"
    stage2 += f", carries up to {carry} stage-1 transitions" if carry else ""
    return f"stage 1: {stage1}; stage 2: {stage2 if args.stage2_steps else 'none (the accelerator alone)'}"


@contextlib.contextmanager
def maniskill_errors(env_id: str):  # shared
    """ManiSkill's failures (a bad controller name, no Vulkan device, ...) as one UsageError line at the end."""
    try:
        yield
    except Exception as e:  # ManiSkill raises assorted types
        if isinstance(e, UsageError):
            raise
        if "vk" in str(e).lower() or "vulkan" in str(e).lower():
            raise UsageError(f"ManiSkill needs a Vulkan device ({e}); on a machine without a GPU install Mesa's lavapipe "
                             ">= 24.3 (Debian 12: apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)")  # fmt: skip
        raise UsageError(f"cannot make ManiSkill env '{env_id}': {e}")


# own version: ManiSkill only, obs_mode rgb with one camera of camera_size pixels, flattened to {"rgb", "state"}
def make_vec_env(args: Args, family: str, device: torch.device, num_envs: int, render: bool = False) -> VecEnv:
    """The run's training or evaluation envs: ManiSkill's vector env with one camera, adapted."""
    from mani_skill.utils.wrappers.flatten import FlattenRGBDObservationWrapper
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    with maniskill_errors(args.env_id):
        cuda = device.type == "cuda"  # render_backend: the default asks for a CUDA renderer
        env = gym.make(args.env_id, num_envs=num_envs, obs_mode="rgb", control_mode=args.control_mode, render_backend="gpu" if cuda else "cpu",
                       sensor_configs=dict(width=args.camera_size, height=args.camera_size),
                       sim_backend="physx_cuda" if cuda else "physx_cpu", render_mode="rgb_array" if render else None)  # fmt: skip
        if len(env.unwrapped._sensors) != 1:  # the CNN reads one 3-channel frame
            raise UsageError(f"{args.env_id} has {len(env.unwrapped._sensors)} cameras; this script reads exactly one")
        env = FlattenRGBDObservationWrapper(env, rgb=True, depth=False, state=True)
    envs = ManiSkillVectorEnv(env, num_envs, ignore_terminations=True, record_metrics=True)
    return VecEnv(envs, device)


@dataclass
class Obs:
    """Camera frames and robot states of a batch (or of windows), indexed together: obs[idx], windows[:, -1]."""

    rgb: torch.Tensor  # uint8 [..., H, W, 3], as ManiSkill renders it
    state: torch.Tensor  # float32 [..., state_dim]

    @property
    def shape(self) -> torch.Size:  # the batch (and window) dimensions, as a tensor's leading ones
        return self.state.shape[:-1]

    def map(self, fn: Callable, *others: Obs) -> Obs:  # fn on the frames, then on the states (of this and the others)
        return Obs(fn(self.rgb, *(o.rgb for o in others)), fn(self.state, *(o.state for o in others)))

    def __getitem__(self, index) -> Obs:
        return self.map(lambda x: x[index])

    def __setitem__(self, index, other: Obs) -> None:
        self.rgb[index], self.state[index] = other.rgb, other.state

    def where(self, done: torch.Tensor, other: Obs) -> Obs:  # this Obs where done [N], else other
        return self.map(lambda x, y: torch.where(done.reshape(-1, *[1] * (x.dim() - 1)), x, y), other)

    def repeat_step(self, context_len: int) -> Obs:  # [N, ...] -> [N, C, ...]: C copies (a window padded with o_0)
        return self.map(lambda x: x[:, None].expand(-1, context_len, *x.shape[1:]).clone())

    def append_step(self, newest: Obs) -> Obs:  # [N, C, ...], [N, ...] -> the window one step on
        return self.map(lambda w, x: torch.cat([w[:, 1:], x[:, None]], 1), newest)


# own version: observations as Obs (frames never visit the host), ManiSkill only
class VecEnv:
    """A ManiSkill vector env with one camera as the algorithm sees it (the Environments section above says how)."""

    family = "maniskill"

    def __init__(self, envs, device: torch.device):
        self.envs, self.num_envs, self.device = envs, envs.num_envs, device
        spaces, act_space = envs.single_observation_space, envs.single_action_space
        low, high = np.asarray(act_space.low, np.float32), np.asarray(act_space.high, np.float32)
        self.obs_dim, self.act_dim = int(spaces["state"].shape[0]), int(act_space.shape[0])  # obs_dim: the state's
        self.frame_shape = tuple(spaces["rgb"].shape)  # (H, W, 3)
        self.act_low_t, self.act_scale_t = (torch.as_tensor(x, device=device) for x in (low, (high - low) / 2))

    def tensor(self, x) -> torch.Tensor:  # ManiSkill returns tensors
        return x.to(self.device, torch.float32)

    def observation(self, obs: dict) -> Obs:  # {"rgb": uint8 [N, H, W, 3], "state"}: frames stay uint8
        return Obs(obs["rgb"].to(self.device), self.tensor(obs["state"]))

    def reset(self, seed: int) -> Obs:
        return self.observation(self.envs.reset(seed=seed)[0])

    def step(self, actions: torch.Tensor, host_actions: Optional[np.ndarray] = None):
        """actions in [-1, 1]; host_actions: unused (ManiSkill takes the device tensor). Episode stats from final_info."""
        obs, reward, terminated, truncated, info = self.envs.step(self.act_low_t + (actions + 1) * self.act_scale_t)
        obs, done, finished = self.observation(obs), (terminated | truncated).to(self.device), []
        final_obs = obs
        if "final_info" in info:
            final_obs = self.observation(info["final_observation"]).where(done, obs)
            episode, mask = info["final_info"]["episode"], info["_final_info"].cpu().numpy()
            # Tasks without a success signal have no success_* entries: they are evaluated by return.
            stats = {k: episode[k].float().cpu().numpy() for k in ("success_once", "success_at_end") if k in episode}
            stats.update({"return": episode["return"].float().cpu().numpy(), "length": episode["episode_len"].cpu().numpy()})
            finished = [(int(i), {k: float(v[i]) for k, v in stats.items()}) for i in np.flatnonzero(mask)]
        # ignore_terminations=True: ManiSkill episodes always bootstrap (terminated is all False).
        return obs, final_obs, self.tensor(reward), self.tensor(terminated), done, finished

    def close(self):
        self.envs.close()


@torch.no_grad()
def play_episodes(policy: Callable, envs: VecEnv, num_episodes: int, context_len: int, seed: int, video=None):  # shared
    """Deterministic episodes on windows as in training, a quota per eval env fixed in advance; video: env 0's first."""
    window = ContextWindow(envs.reset(seed=seed), context_len)
    quotas = num_episodes // envs.num_envs + (np.arange(envs.num_envs) < num_episodes % envs.num_envs)
    counts, episodes, frames, recording = np.zeros(envs.num_envs, dtype=np.int64), [], [], video is not None
    while len(episodes) < num_episodes:
        if recording:  # env 0's frame, uint8 [H, W, 3]: ManiSkill renders every env at once
            frames.append(envs.envs.render()[0].cpu().numpy() if envs.family == "maniskill" else envs.envs.envs[0].render())
        next_obs, _, _, _, done, finished = envs.step(policy(window.windows))
        recording = recording and not done[0]  # at done[0] the env has reset: its final frame is gone, the episode whole
        for i, stats in finished:
            if counts[i] < quotas[i]:
                counts[i] += 1
                episodes.append(stats)
        window.advance(next_obs, done)
    if video is not None:
        import imageio.v2 as imageio  # comes with mani-skill, as does its ffmpeg

        fps = (envs.envs.metadata if envs.family == "maniskill" else envs.envs.envs[0].metadata).get("render_fps") or 30
        os.makedirs(os.path.dirname(video), exist_ok=True)
        imageio.mimwrite(video, frames, fps=float(fps), macro_block_size=1)  # macro_block_size 1: the size as rendered
    return episodes


def first_line(e: Exception) -> str:  # shared
    """An exception's message in one line: its first, or its type's name where it has none (an empty EOFError)."""
    return (str(e).splitlines() or [type(e).__name__])[0]


def load_checkpoint(path: str) -> dict:  # shared
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint not found: {path}")
    try:  # every entry against its CRC-32 first: torch.load reads a damaged tensor without a word
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
        state = None if damaged else torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UsageError(f"cannot read checkpoint {path}: {first_line(e)}")
    if damaged:
        raise UsageError(f"checkpoint {path} is damaged: its entry {damaged} fails its CRC-32 check")
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{path} is not a checkpoint of these scripts in their format {CHECKPOINT_FORMAT}")
    if state.get("script") != SCRIPT_NAME:
        raise UsageError(f"{path} was written by {state.get('script')}.py, not {SCRIPT_NAME}.py")
    return state


def write_checkpoint(path: str, args: Args, run: RunState, learner: Learner, rb, rollout: Rollout, episodes=None):  # shared
    """Networks, optimizers, counters, RNG, the buffer's filled slots and the episodes in flight, written atomically."""
    learner.monitor.check()  # never save a poisoned state
    run.next_episode_id = int(rollout.episode_ids.max()) + 1
    cuda = rollout.episode_ids.device.type == "cuda"
    rng = {"torch": torch.get_rng_state(), **({"cuda": torch.cuda.get_rng_state()} if cuda else {})}
    learner_state = {n: p.state_dict() for n in learner.MODULES + learner.OPTIMIZERS if (p := getattr(learner, n)) is not None}
    state = dict(format=CHECKPOINT_FORMAT, script=SCRIPT_NAME, args=asdict(args), run=asdict(run), learner=learner_state,
                 rng=rng, buffer=buffer_state(rb) if rb is not None else None, episodes=episodes)  # fmt: skip
    folder, tmp = os.path.dirname(path), f"{path}.tmp"
    os.makedirs(folder, exist_ok=True)
    try:  # atomic and durable: a crash or power loss never leaves a truncated or empty checkpoint under its name
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        if os.path.basename(path) == "final.pt":  # it holds all that latest.pt held, later: one full buffer on disk
            with contextlib.suppress(FileNotFoundError):
                os.remove(os.path.join(folder, "latest.pt"))
    except (OSError, RuntimeError) as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        kept = max(glob.glob(os.path.join(folder, "*.pt")), key=os.path.getmtime, default=None)
        raise CheckpointError(f"cannot write {path} ({first_line(e)}): {shutil.disk_usage(folder).free / 2**20:.1f} MiB "
                              "are free on its disk; " + (f"{kept} is intact, resume with: {resume_command(kept)}" if kept
                              else "no earlier checkpoint of this run exists"))  # fmt: skip
    print(f"  checkpoint: {path} ({os.path.getsize(path) / 2**20:.1f} MiB with the replay buffer)")
    return path


def resume_command(path: str) -> str:  # shared
    """The command that resumes from `path`, runnable where it is printed (the script by the path it was started with)."""
    return f"python {shlex.quote(os.path.relpath(__file__))} --checkpoint {shlex.quote(path)}"


def restore_learner(learner: Learner, checkpoint: dict, args: Args, run: RunState) -> None:  # shared
    """Put the learner in the saved stage, load its networks and optimizers; learning rates stay the resolved args'."""
    if run.stage == 2:
        learner.start_stage2(actor_lr_in_stage2(args, from_scratch=run.switch_step == 0))
    try:
        for name in learner.MODULES + learner.OPTIMIZERS:
            if (part := getattr(learner, name)) is not None and name in checkpoint["learner"]:
                rates = [g["lr"] for g in getattr(part, "param_groups", [])]
                part.load_state_dict(checkpoint["learner"][name])
                for group, lr in zip(getattr(part, "param_groups", []), rates):
                    group["lr"] = lr
    except (RuntimeError, KeyError, ValueError) as e:
        raise UsageError(f"{args.checkpoint} does not match this script's networks ({first_line(e)})")


def buffer_state(rb: ReplayBuffer) -> dict:  # shared
    """The filled slots only (the first `size` until the ring wraps), copied out: torch.save writes a view's whole storage."""
    filled = {k: v[: rb.size].clone() if rb.size < len(v := getattr(rb, k)) else v for k in rb.KEYS}
    return {**filled, "pos": rb.pos, "size": rb.size, "capacity": rb.capacity}


def load_buffer(rb: ReplayBuffer, state: dict) -> ReplayBuffer:  # shared
    for k in rb.KEYS:
        getattr(rb, k)[: state["size"]].copy_(state[k])
    rb.pos, rb.size = state["pos"], state["size"]
    return rb


def encode_last_token(encoder: nn.TransformerEncoder, x: torch.Tensor, causal_mask: torch.Tensor) -> torch.Tensor:  # shared
    """encoder(x, causal mask)[:, -1], its top layer for the last query only (0.55-0.66 of the time: last_token_cost.py).
    It repeats nn.TransformerEncoderLayer's pre-LN forward: any other layer runs the whole encoder instead."""
    *lower, top = encoder.layers
    if not (top.norm_first and type(top) is nn.TransformerEncoderLayer):
        return encoder(x, mask=causal_mask, is_causal=True)[:, -1]
    for layer in lower:
        x = layer(x, src_mask=causal_mask, is_causal=True)
    h = top.norm1(x)
    y = x[:, -1:] + top.dropout1(top.self_attn(h[:, -1:], h, h, need_weights=False)[0])
    y = y + top.dropout2(top.linear2(top.dropout(top.activation(top.linear1(top.norm2(y))))))
    return y[:, 0]


def embed_distinct_frames(transformer: TransformerActor, rgb: torch.Tensor) -> torch.Tensor:
    """Frames [B, C, H, W, 3] through the CNN once per distinct frame (T's windows share most) -> [B, C, cnn_features]."""
    frames = rgb.flatten(0, 1)
    unique, inverse = torch.unique(frames.flatten(1), dim=0, return_inverse=True)  # pixel-equal frames count once
    return transformer.embed_frames(unique.view(-1, *frames.shape[1:]))[inverse].view(*rgb.shape[:2], -1)


adam = functools.partial(torch.optim.Adam, fused=True)  # the fused kernel: about 10% faster than Adam's loop here on CPU


# What a checkpoint holds of the Learner, by attribute (an attribute that is None at the time is left out).
Learner.MODULES = ("encoder", "actor", "qf1", "qf2", "qf1_target", "qf2_target", "transformer", "temperature")
Learner.OPTIMIZERS = ("actor_optimizer", "q_optimizer", "alpha_optimizer", "transformer_optimizer")


# own version: ManiSkill's state is not saved, so a resume restarts the episodes in flight, as the start line says
def episodes_in_flight(envs: VecEnv, rollout: Rollout, trajectories) -> None:
    return None


# own version: as episodes_in_flight
def continue_episodes(checkpoint: dict, envs: VecEnv, rollout: Rollout, trajectories, reseed: bool) -> None:
    print(
        f"  episodes in flight restart (ManiSkill's state is not saved): fresh resets with seed {checkpoint['args']['seed']} + step"
    )


SIGNALLED: list[str] = []  # the signal that asked the run to stop, once one arrived


def safe_point() -> None:  # shared
    """Where the loops stop on a signal: a checkpoint never holds a half-done hand-over or an uncounted transition."""
    if SIGNALLED:
        raise Interrupted(SIGNALLED[0])


@contextlib.contextmanager
def stopping_safely(save: Callable[[str], str], run: RunState, run_dir: str, closing: list):  # shared
    """SIGINT and SIGTERM only note the signal; at the next safe point the run saves latest.pt and prints the resume
    command. A second signal stops at once without saving; so does a non-finite loss (earlier checkpoints stay)."""

    def handle(signum, frame):
        if SIGNALLED:
            raise KeyboardInterrupt
        SIGNALLED.append(signal.Signals(signum).name)
        print(f"{SIGNALLED[0]}: saving at the next safe point (send it again to stop without saving)", file=sys.stderr)

    def stop(message: str, code: int):
        print(message, file=sys.stderr)
        sys.exit(code)

    SIGNALLED.clear()
    previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGINT, signal.SIGTERM)}
    kept = f"(earlier checkpoints under {run_dir}/checkpoints stay valid)"
    try:
        try:
            yield
        except Interrupted as e:
            path = save("latest")
            stop(f"{e} at step {run.global_step}; resume with: {resume_command(path)}", 130 if str(e) == "SIGINT" else 143)
    except KeyboardInterrupt:
        stop(f"stopped at step {run.global_step} without saving {kept}", 130)
    except NonFiniteLoss as e:
        stop(f"error: non-finite {e} by step {run.global_step}; stopping without saving the poisoned state {kept}", 1)
    except CheckpointError as e:
        stop(f"error: {e}", 1)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for thing in closing:
            thing.close()


def evaluate_checkpoint(setup: Setup) -> None:  # shared
    """--evaluate: each policy of the checkpoint on eval_episodes deterministic episodes; writes only videos asked for."""
    args, run, device = setup.args, setup.run, setup.device
    print(f"{SCRIPT_NAME}: evaluating {args.checkpoint} (step {run.global_step}, stage {run.stage}) on {args.env_id}")
    eval_envs = make_vec_env(args, setup.family, device, args.num_eval_envs, render=args.capture_video)
    with contextlib.closing(eval_envs):
        learner = Learner(args, eval_envs.obs_dim, eval_envs.act_dim, device)
        restore_learner(learner, setup.checkpoint, args, run)
        for name, policy in learner.policies(run.stage == 1, run.bc_steps).items():
            video = os.path.join(setup.run_dir, "videos", f"{name}_step{run.global_step}.mp4") if args.capture_video else None
            episodes = play_episodes(policy, eval_envs, args.eval_episodes, args.context_len, args.seed + 1_000_000, video)
            r = np.array([e["return"] for e in episodes])
            line = f"{name}: return mean {r.mean():.2f} std {r.std():.2f} min {r.min():.2f} max {r.max():.2f} over {len(r)} episodes"
            line += "".join(f"; {k} {np.mean([e[k] for e in episodes]):.2f}" for k in ("success_once", "success_at_end") if k in episodes[0])  # fmt: skip
            print(line + (f"; video {video}" if video else ""), flush=True)


if __name__ == "__main__":
    main()
