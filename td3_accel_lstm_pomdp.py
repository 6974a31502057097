"""TD3 Accelerator with an LSTM accelerator on partially observable MuJoCo (Alg. 1-4 of the method's paper; docs/method.md).

An LSTM actor-critic learns the task by TD3 and, while it learns, trains a transformer actor by behaviour
cloning on windows of its own trajectories (stage 1). Then the transformer takes over, keeps the accelerator's
critics and is fine-tuned online by TD3 with a small replay buffer (stage 2).

The LSTM reads the same windows of the last C observations, which hide the positions by default (the paper's POMDP
tasks): it is td3_accel_mlp.py with an LSTM accelerator and an observation mask (`diff` the two).

    python td3_accel_lstm_pomdp.py --env-id HalfCheetah-v4                   # velocities only
    python td3_accel_lstm_pomdp.py --env-id Hopper-v5 --pomdp-keep positions
    python td3_accel_lstm_pomdp.py --env-id Pendulum-v1 --obs-indices 0,1    # any gymnasium env: the kept entries

Top to bottom: Args, environments, networks, windows and buffers, the update (one per algorithm, both stages),
evaluation, stage 1, the hand-over, stage 2, `train`; the machinery follows `# === Beyond the algorithm ===`.
Blocks marked `# shared` are the same code in every script (a test checks it).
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

SCRIPT_NAME = "td3_accel_lstm_pomdp"


@dataclass
class Args:
    """TD3 Accelerator: an LSTM accelerator trains a transformer actor by behaviour cloning (stage 1), then the
    transformer is fine-tuned online with the accelerator's critics (stage 2). Examples: `--env-id HalfCheetah-v4`;
    resume: `--checkpoint runs/RUN/checkpoints/latest.pt`. The values are the paper's TD3 + LSTM table for partially
    observable MuJoCo (the policies see the velocities by default); gymnasium envs only."""

    exp_name: str = SCRIPT_NAME  # name of the experiment (part of the run directory under runs/)
    seed: int = 1  # seed of torch and of the environments; the same seed on CPU reproduces the run
    env_id: str = "HalfCheetah-v4"  # gymnasium id (MuJoCo, 'module:Env-v0', ...); not ManiSkill (no POMDP mask for it)
    pomdp_keep: Literal["velocities", "positions", "all"] = "velocities"
    """which observation entries the policies see, from POMDP_LAYOUTS (HalfCheetah, Hopper, Walker2d, Ant); all: no mask"""
    obs_indices: str | None = None  # observation indices to keep, e.g. 3,4,5 (any gymnasium env; wins over --pomdp-keep)
    stage1_steps: int = 300_000  # stage-1 budget in env steps; 0: the transformer from scratch
    stage2_steps: int = 200_000  # stage-2 env steps after the switch; 0: the accelerator alone
    # TD3 (the accelerator in stage 1, the transformer in stage 2)
    gamma: float = 0.99  # discount factor
    tau: float = 0.007  # target smoothing coefficient of every target network
    learning_rate: float = 3e-4  # Adam learning rate of the accelerator's actor and of the critics
    batch_size: int = 256  # stage-1 minibatch
    buffer_size: int = 1_000_000  # stage-1 replay buffer
    learning_starts: int = 0  # env steps of uniform random actions before the accelerator learns
    utd: float = 1.0  # gradient steps per env step
    policy_noise: float = 0.2  # std of the target policy smoothing noise
    noise_clip: float = 0.2  # clip of the target policy smoothing noise
    exploration_noise: float = 0.1  # std of the Gaussian exploration noise
    policy_frequency: int = 2  # TD3's delay d: actor and target updates every d critic updates
    hidden_dim: int = 256  # units of each LSTM layer (actor and each critic) and width of the critics' two MLP layers
    lstm_layers: int = 2  # stacked LSTM layers of the accelerator's actor and of each critic
    lstm_dropout: float = 0.05  # dropout between the LSTM layers, only inside updates
    max_grad_norm: float = 1e5  # gradient-norm clip of each TD3 critic and actor step (the paper's; a no-op below it)
    # the transformer actor
    context_len: int = 5  # context length C: observations per window, of the LSTM accelerator and of the transformer
    d_model: int = 256  # transformer embedding width
    n_layers: int = 1  # transformer encoder layers
    n_heads: int = 2  # attention heads
    d_ff: int = 512  # feed-forward width
    dropout: float = 0.05  # dropout inside the transformer (off when acting and evaluating)
    # stage 1: behaviour cloning
    bc_frequency: int = 1_000  # env steps between BC rounds; T holds the windows of one round
    bc_epochs: int = 20  # passes over T per BC round (0: no BC)
    bc_batch_size: int = 256  # BC minibatch
    bc_learning_rate: float = 3e-4  # Adam learning rate of the transformer during BC
    bc_state_noise: float = 0.0  # std of Gaussian noise added to pushed windows, labelled on the noised window
    ascent: bool = False  # after each BC step, also ascend the accelerator's critic Q1 (Alg. 4)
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
    stage2_learning_starts: int = 0  # stage-2 env steps the pretrained transformer acts before updates
    # evaluation and logging
    eval_frequency: int = 5_000  # env steps between evaluations of both policies
    eval_episodes: int = 10  # deterministic episodes per evaluation of each policy
    num_eval_envs: int = 10  # parallel evaluation envs sharing eval_episodes
    dense_eval_steps: int = 10_000  # env steps after the switch evaluated every dense_eval_frequency steps (the hand-over dip)
    dense_eval_frequency: int = 1_000  # env steps between evaluations right after the switch
    log_frequency: int = 1_000  # env steps between TensorBoard scalars of losses and SPS
    # this machine
    num_envs: int = 1  # parallel training envs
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
# rescales them): envs.reset(seed) -> o_0 [N, obs_dim]; envs.step(a) -> (next_obs, final_obs, reward, terminated,
# done, finished): next_obs is the reset observation where an episode ended (done), final_obs the true o_{t+1}, and
# finished the (env, stats) of each episode that ended. Truncation is not termination: only `terminated` stops a bootstrap.
# Here gymnasium envs only, each masked before it is vectorized (the POMDP mask, after the divider).


# ---- Networks --------------------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """The accelerator's actor pi_phi: window w_t [B, C, obs_dim] -> a in [-1, 1], from the top LSTM layer's last step.
    Each call starts from zero state (nothing carried between windows); nn.LSTM's dropout acts between layers only."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int, dropout: float):
        super().__init__()
        self.lstm = nn.LSTM(obs_dim, hidden_dim, num_layers, batch_first=True, dropout=dropout if num_layers > 1 else 0.0)
        self.head = nn.Linear(hidden_dim, act_dim)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.lstm(windows)[0][:, -1]))


# own version: an LSTM encodes the window w_t
class QNetwork(nn.Module):
    """Critic Q_phi(w_t, a): its own LSTM encodes the window [B, C, obs_dim]; an MLP reads the last step and a."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, num_layers: int, dropout: float):
        super().__init__()
        self.lstm = nn.LSTM(obs_dim, hidden_dim, num_layers, batch_first=True, dropout=dropout if num_layers > 1 else 0.0)
        self.net = nn.Sequential(nn.Linear(hidden_dim + act_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim),
                                 nn.ReLU(), nn.Linear(hidden_dim, 1))  # fmt: skip

    def features(self, windows: torch.Tensor) -> torch.Tensor:
        return self.lstm(windows)[0][:, -1]

    def value(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([features, actions], 1)).squeeze(1)

    def forward(self, windows: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.value(self.features(windows), actions)


class TransformerActor(nn.Module):  # shared
    """Transformer actor pi_theta: window [B, C, obs_dim] -> a in [-1, 1] from the last token."""

    def __init__(self, obs_dim, out_dim, context_len, d_model, n_layers, n_heads, d_ff, dropout):
        super().__init__()
        self.embed = nn.Linear(obs_dim, d_model)
        self.pos_embed = nn.Parameter(torch.randn(1, context_len, d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(d_model, n_heads, d_ff, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, out_dim)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(context_len), persistent=False)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        x = self.embed(windows) + self.pos_embed
        return torch.tanh(self.head(self.norm(encode_last_token(self.encoder, x, self.causal_mask))))


class Learner:
    """Every network and optimizer of both stages."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, device: torch.device):
        sizes = (obs_dim, act_dim, args.hidden_dim, args.lstm_layers, args.lstm_dropout)
        transformer = (obs_dim, act_dim, args.context_len, args.d_model, args.n_layers, args.n_heads, args.d_ff, args.dropout)
        # Alg. 1, lines 1-2: the accelerator's actor and twin critics, the transformer, all with targets. Dropout only in
        # updates: the actors act in eval mode.
        # The online critics stay in train mode: cuDNN's LSTM backward needs it, and Q1 then scores the actor's action
        # with the dropout its own loss is fit with (as dropout critics do in DroQ).
        self.actor, self.actor_target = (Actor(*sizes).to(device).eval() for _ in range(2))
        self.qf1, self.qf2, self.qf1_target, self.qf2_target = (QNetwork(*sizes).to(device) for _ in range(4))
        self.transformer, self.transformer_target = (TransformerActor(*transformer).to(device).eval() for _ in range(2))
        for name in ("actor", "qf1", "qf2", "transformer"):  # theta' <- theta; targets move by soft updates only
            getattr(self, f"{name}_target").load_state_dict(getattr(self, name).state_dict())
            getattr(self, f"{name}_target").requires_grad_(False).eval()
        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)
        self.q_optimizer = adam([*self.qf1.parameters(), *self.qf2.parameters()], args.learning_rate)
        self.transformer_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate)  # stage 1: BC
        self.ascent_optimizer = adam(self.transformer.parameters(), args.bc_learning_rate) if args.ascent else None
        self.monitor = LossMonitor(LOSS_NAMES, device)

    def start_stage2(self, actor_lr: float) -> None:
        """Alg. 2, line 1: keep the critics, their targets and Adam state; drop pi_phi. The transformer gets a fresh
        Adam: BC and policy gradients differ in scale."""
        self.actor = self.actor_target = self.actor_optimizer = self.ascent_optimizer = None
        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)

    def policies(self, stage1: bool, bc_steps: int) -> dict[str, Callable]:
        """Deterministic policies on windows: the transformer once BC has trained it (or in stage 2), in stage 1 pi_phi."""
        self.transformer.eval()
        policies = {"transformer": self.transformer} if bc_steps > 0 or not stage1 else {}
        return {**policies, "accelerator": self.actor} if stage1 else policies


# ---- Windows and buffers ---------------------------------------------------------------------------------------------
class ContextWindow:  # shared
    """Rolling windows of each env's last C observations; after a reset all C slots hold o_0 (never two episodes)."""

    def __init__(self, first_obs: torch.Tensor, context_len: int):
        self.windows = first_obs[:, None].repeat(1, context_len, 1)

    def advance(self, next_obs: torch.Tensor, done: torch.Tensor) -> None:
        """next_obs: the observation the env returned (the reset observation where done)."""
        shifted = torch.cat([self.windows[:, 1:], next_obs[:, None]], 1)
        self.windows = torch.where(done[:, None, None], next_obs[:, None].expand_as(self.windows), shifted)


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


class TrajectoryBuffer:  # shared
    """T: (window, label) pairs for behaviour cloning, cleared after each BC round."""

    def __init__(self, capacity: int, context_len: int, obs_dim: int, label_dim: int, device: torch.device):
        self.windows = torch.zeros(capacity, context_len, obs_dim, device=device)
        self.labels = torch.zeros(capacity, label_dim, device=device)
        self.size = 0

    def add(self, windows: torch.Tensor, labels: torch.Tensor) -> None:
        n = windows.shape[0]
        if self.size + n > self.windows.shape[0]:
            raise RuntimeError("trajectory buffer overflow: BC rounds must clear T every bc_frequency steps")
        self.windows[self.size : self.size + n], self.labels[self.size : self.size + n] = windows, labels
        self.size += n


@dataclass
class Batch:  # shared
    obs: torch.Tensor  # o_t                       [B, obs_dim]
    next_obs: torch.Tensor  # o_{t+1}              [B, obs_dim]
    actions: torch.Tensor  # a_t in [-1, 1]        [B, act_dim]
    rewards: torch.Tensor  # r_t                   [B]
    terminations: torch.Tensor  # 1 if o_{t+1} is terminal [B]
    windows: torch.Tensor  # w_t                   [B, C, obs_dim]
    next_windows: torch.Tensor  # w_{t+1}          [B, C, obs_dim]


class ReplayBuffer:  # shared
    """Ring buffer of transitions preallocated on the device, one per slot (o_t, a_t, r_t, o_{t+1}, terminated, episode
    id, step in episode), never a C-fold window: windows are gathered by index. The N envs write N consecutive slots
    per step, so env j's previous step sits N slots back; a slot k steps back belongs to the window only if it holds
    the same episode and step s-k, else the earliest slot that does (o_0, or the ring's earliest) pads the window."""

    KEYS = ("obs", "next_obs", "actions", "rewards", "terminations", "episode_ids", "episode_steps")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, num_envs: int, device: torch.device):
        self.num_envs, self.device = num_envs, device
        self.capacity = math.ceil(capacity / num_envs) * num_envs
        self.obs, self.next_obs = (torch.zeros(self.capacity, obs_dim, device=device) for _ in range(2))
        self.actions = torch.zeros(self.capacity, act_dim, device=device)
        self.rewards, self.terminations = torch.zeros(self.capacity, device=device), torch.zeros(self.capacity, device=device)
        self.episode_ids = torch.full((self.capacity,), -1, dtype=torch.long, device=device)
        self.episode_steps = torch.zeros(self.capacity, dtype=torch.long, device=device)
        self.pos, self.size = 0, 0

    def add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps) -> None:
        s = slice(self.pos, self.pos + self.num_envs)
        for key, value in zip(self.KEYS, (obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps)):
            getattr(self, key)[s] = value
        self.pos = (self.pos + self.num_envs) % self.capacity
        self.size = min(self.size + self.num_envs, self.capacity)

    def window_slots(self, idx: torch.Tensor, context_len: int) -> torch.Tensor:
        """Slot indices [B, C] of the windows ending at slots idx (oldest first)."""
        back = torch.arange(context_len - 1, -1, -1, device=self.device)  # C-1, ..., 0
        candidates = (idx[:, None] - back * self.num_envs) % self.capacity
        same_episode = self.episode_ids[candidates] == self.episode_ids[idx, None]
        valid = same_episode & (self.episode_steps[candidates] == self.episode_steps[idx, None] - back)
        reach = valid.flip(1).long().cumprod(1).sum(1) - 1  # steps back available contiguously from the newest
        return (idx[:, None] - torch.minimum(back[None], reach[:, None]) * self.num_envs) % self.capacity

    def sample(self, batch_size: int, context_len: int) -> Batch:
        idx = torch.randint(0, self.size, (batch_size,), device=self.device)
        obs, next_obs = self.obs[idx], self.next_obs[idx]
        if context_len == 1:  # the MLP accelerator: views, no copies
            windows, next_windows = obs[:, None], next_obs[:, None]
        else:
            windows = self.obs[self.window_slots(idx, context_len)]
            next_windows = torch.cat([windows[:, 1:], next_obs[:, None]], 1)
        return Batch(obs, next_obs, self.actions[idx], self.rewards[idx], self.terminations[idx], windows, next_windows)

    def copy_newest(self, source: ReplayBuffer, count: int) -> int:
        """Fill this (empty) buffer with the newest `count` slots of `source`, oldest first; returns how many. Episode
        ids and steps come along, each env's slots stay N apart: windows continue into what the same episodes add next."""
        count = min(count, source.size, self.capacity) // self.num_envs * self.num_envs
        slots = (source.pos - count + torch.arange(count, device=self.device)) % source.capacity
        for k in self.KEYS:
            getattr(self, k)[:count] = getattr(source, k)[slots]
        self.pos, self.size = count % self.capacity, count
        return count


# ---- Updates ---------------------------------------------------------------------------------------------------------
# gradient_step: zero_grad, backward, norm clip, step, the loss watched for NaN and inf. soft_update(learner, names, tau):
# theta' <- tau * theta + (1 - tau) * theta' for the named networks' targets. Both follow the divider.
# own version: the critics encode w_t by LSTM (Q1's encoding for the actor step without a graph); steps clip the gradient
def td3_update(learner: Learner, actor: str, batch: Batch, update_count: int, args: Args) -> dict:
    """One TD3 update, for the actor named `actor` with its target and Adam: "actor" (pi_phi, stage 1) or "transformer"
    (pi_theta, stage 2). The critics every time, the actor and the targets every policy_frequency-th time."""
    policy, policy_target, optimizer = (getattr(learner, actor + part) for part in ("", "_target", "_optimizer"))
    # Alg. 1, lines 10-13 / Alg. 2, lines 5-8: the clipped double-Q target with target policy smoothing.
    with torch.no_grad():
        noise = (torch.randn_like(batch.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        next_actions = (policy_target(batch.next_windows) + noise).clamp(-1, 1)
        next_windows = batch.next_windows
        next_q = torch.min(learner.qf1_target(next_windows, next_actions), learner.qf2_target(next_windows, next_actions))
        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q  # truncated episodes bootstrap
    qf1_values = learner.qf1(batch.windows, batch.actions)
    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(batch.windows, batch.actions), target_q)
    qf_loss = gradient_step(learner, "qf_loss", qf_loss, learner.q_optimizer, args.max_grad_norm)
    stats = {"qf_loss": qf_loss, "qf1_values": qf1_values.detach()}
    if update_count % args.policy_frequency == 0:
        # Alg. 1, lines 17-20 / Alg. 2, lines 10-13: the deterministic policy gradient through Q1 (dropout on), then
        # the soft target updates.
        policy.train()
        actions = policy(batch.windows)
        with torch.no_grad():  # Q1's encoding of w_t does not depend on the actor: the same gradient, no LSTM backward
            critic_features = learner.qf1.features(batch.windows)
        actor_loss = -learner.qf1.value(critic_features, actions).mean()
        stats["actor_loss"] = gradient_step(learner, "actor_loss", actor_loss, optimizer, args.max_grad_norm)
        policy.eval()
        soft_update(learner, ("qf1", "qf2", actor), args.tau)
    return stats  # tensors, reduced only when logged


def bc_round(learner: Learner, trajectories: TrajectoryBuffer, args: Args) -> dict:
    """Alg. 3 (and with --ascent Alg. 4): bc_epochs shuffled passes over T, then clear T."""
    transformer = learner.transformer
    windows, labels = trajectories.windows[: trajectories.size], trajectories.labels[: trajectories.size]
    with torch.no_grad():  # held-out figure: T is fresh, the transformer has not seen it yet
        transformer.eval()
        fresh_loss = F.mse_loss(transformer(windows), labels)
    transformer.train()
    losses, ascent_losses = [], []
    for _ in range(args.bc_epochs):
        order = torch.randperm(trajectories.size, device=labels.device)
        for first in range(0, trajectories.size, args.bc_batch_size):
            idx = order[first : first + args.bc_batch_size]
            w, y = windows[idx], labels[idx]
            # Alg. 3, lines 2-4: MSE to the accelerator's noise-free action.
            bc_loss = F.mse_loss(transformer(w), y)
            losses.append(gradient_step(learner, "bc_loss", bc_loss, learner.transformer_optimizer))
            soft_update(learner, ("transformer",), args.tau)  # Alg. 3, line 5
            if args.ascent:  # Alg. 4, lines 2-5: ascend Q1(w, pi_theta(w)) on the same minibatch
                with torch.no_grad():  # as in the actor update: the critic's window encoding needs no graph
                    critic_features = learner.qf1.features(w)
                ascent_loss = -learner.qf1.value(critic_features, transformer(w)).mean()
                ascent_losses.append(gradient_step(learner, "ascent_loss", ascent_loss, learner.ascent_optimizer))
                soft_update(learner, ("transformer",), args.tau)
    transformer.eval()
    trajectories.size = 0  # Alg. 1, line 15: cleared, T holds only fresh data
    stats = {"bc_loss_fresh": fresh_loss, "bc_loss": torch.stack(losses).mean(), "bc_steps": len(losses)}
    return stats | ({"ascent_loss": torch.stack(ascent_losses).mean()} if ascent_losses else {})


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
    """The accelerator learns by TD3 and trains the transformer by BC until an evaluation ends stage 1; returns why."""
    N, latest = args.num_envs, {}
    while True:
        safe_point()  # SIGINT/SIGTERM stop the run here, between env steps (after the divider)
        step = run.global_step
        # Alg. 1, lines 5-6: uniform random actions first (none by default), then pi_phi(w_t) + exploration noise.
        random_phase = step < args.learning_starts
        with torch.no_grad():
            if random_phase:
                actions = torch.rand(N, envs.act_dim, device=envs.device) * 2 - 1
            else:
                clean_actions = learner.actor(rollout.window.windows)
                actions = (clean_actions + torch.randn_like(clean_actions) * args.exploration_noise).clamp(-1, 1)
        next_obs, final_obs, rewards, terminations, done, finished = env_step(envs, learner.monitor, actions)
        # Alg. 1, line 7: store the transition; o_{t+1} is the true final observation at an episode end.
        rb.add(rollout.obs, final_obs, actions, rewards, terminations, rollout.episode_ids, rollout.episode_steps)
        # Alg. 1, lines 8-9: push (w_t, noise-free label) into T, padded windows from step 0.
        if not random_phase and args.bc_epochs > 0:
            if args.bc_state_noise > 0:
                noised = rollout.window.windows + torch.randn_like(rollout.window.windows) * args.bc_state_noise
                with torch.no_grad():
                    trajectories.add(noised, learner.actor(noised))
            else:
                trajectories.add(rollout.window.windows, clean_actions)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log.episodes(finished, step)

        # Alg. 1, lines 10-13 and 17-20: the accelerator's TD3 update.
        if step > args.learning_starts and rb.size >= args.batch_size:
            for _ in updates_due(run, args.utd * N):
                batch = rb.sample(args.batch_size, args.context_len)
                latest.update(td3_update(learner, "actor", batch, run.update_count, args))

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
def run_stage2(args, envs, eval_envs, learner, rb, rollout, run, log, save) -> None:  # shared
    """The transformer acts and is fine-tuned by TD3 with the accelerator's critics, for stage2_steps. The
    from-scratch baseline (switch at step 0) is this loop alone: fresh critics, random actions for learning_starts."""
    N, C, latest = args.num_envs, args.context_len, {}
    from_scratch, end = run.switch_step == 0, run.switch_step + args.stage2_steps
    while run.global_step < end:
        safe_point()
        step = run.global_step
        stage2_step = step - run.switch_step
        # Alg. 2, line 3: the transformer acts on w_t with exploration noise (dropout off).
        with torch.no_grad():
            if from_scratch and step < args.learning_starts:
                actions = torch.rand(N, envs.act_dim, device=envs.device) * 2 - 1
            else:
                actions = learner.transformer(rollout.window.windows)
                actions = (actions + torch.randn_like(actions) * args.exploration_noise).clamp(-1, 1)
        next_obs, final_obs, rewards, terminations, done, finished = env_step(envs, learner.monitor, actions)
        # Alg. 2, line 4: store one transition per slot; windows are gathered by index at sample time.
        rb.add(rollout.obs, final_obs, actions, rewards, terminations, rollout.episode_ids, rollout.episode_steps)
        rollout.advance(next_obs, done)
        run.global_step = step = step + N
        log.episodes(finished, step)

        # Alg. 2, lines 5-15: TD3 with the transformer actor on windows.
        ready = stage2_step >= args.stage2_learning_starts and (not from_scratch or step > args.learning_starts)
        if ready and rb.size >= args.stage2_batch_size:
            for _ in updates_due(run, args.utd * N):
                batch = rb.sample(args.stage2_batch_size, C)
                latest.update(td3_update(learner, "transformer", batch, run.update_count, args))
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
    T = TrajectoryBuffer(args.bc_frequency + args.num_envs, args.context_len, envs.obs_dim, envs.act_dim, device)
    return T, lambda capacity: ReplayBuffer(capacity, envs.obs_dim, envs.act_dim, args.num_envs, device)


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


LOSS_NAMES = ("qf_loss", "actor_loss", "bc_loss", "ascent_loss")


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


# own version: the TD3 steps clip the gradient norm (--max-grad-norm)
def gradient_step(learner: Learner, name: str, loss: torch.Tensor, optimizer: torch.optim.Optimizer, max_norm=math.inf):
    """One optimizer step on the loss, watched for NaN and inf (LossMonitor), its gradient norm clipped; returns the loss."""
    learner.monitor.watch(name, loss)
    optimizer.zero_grad()
    loss.backward()
    if max_norm < math.inf:
        nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], max_norm, foreach=True)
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


FAMILY_DEFAULTS = {"gymnasium": {}}  # the Args values are the paper's TD3 + LSTM table; ManiSkill ids are refused


# With --checkpoint, fields come from the checkpoint unless given; a flag that conflicts with LOCKED_FIELDS (envs, networks)
# is refused, COMMAND_FIELDS are this command's alone; POSITIVE_FIELDS must be > 0.
LOCKED_FIELDS = """env_id num_envs pomdp_keep obs_indices hidden_dim lstm_layers lstm_dropout context_len d_model
    n_layers n_heads d_ff dropout""".split()
COMMAND_FIELDS = ("checkpoint", "device", "compile", "evaluate", "capture_video", "video_frequency")
POSITIVE_FIELDS = """num_envs eval_episodes num_eval_envs eval_frequency dense_eval_frequency log_frequency batch_size
    buffer_size policy_frequency hidden_dim context_len d_model n_layers n_heads d_ff bc_frequency
    bc_batch_size stage2_buffer_size stage2_batch_size checkpoint_frequency learning_rate
    switch_patience bc_learning_rate stage2_actor_lr utd tau video_frequency lstm_layers max_grad_norm""".split()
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


# own version: gymnasium envs only, the POMDP mask of a table id checked before any env is made
def own_checks(a: Args) -> list[tuple[bool, str]]:
    """This script's checks beyond validate's: (condition that must hold, the line that says why not)."""
    if a.env_id in POMDP_LAYOUTS:  # raises its own UsageError
        pomdp_indices(a.env_id, a.pomdp_keep, a.obs_indices, POMDP_LAYOUTS[a.env_id][0])
    maniskill = f"{a.env_id} is a ManiSkill id: {SCRIPT_NAME}.py runs gymnasium (MuJoCo) envs only"
    return [(env_family(a.env_id) == "gymnasium", maniskill)]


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


def show_mujoco_warnings_once(seen: set[str] = set()) -> None:  # shared
    """MuJoCo prints each model warning for every env it builds, to stdout and MUJOCO_LOG.TXT: once (`seen`: the process's)."""
    with contextlib.suppress(ImportError):
        import mujoco

        mujoco.set_mju_user_warning(lambda m: m in seen or seen.add(m) or print(f"MuJoCo warning (shown once): {m.strip()}", file=sys.stderr))  # fmt: skip


# The POMDP mask's table, env id: (observation size, position entries, velocity entries) of gymnasium's MuJoCo envs with
# default arguments (checked against qpos and qvel in tests/test_lstm.py); neither mask keeps Ant-v5's contact forces (27-104).
POMDP_LAYOUTS = {
    "HalfCheetah-v4": (17, range(8), range(8, 17)), "HalfCheetah-v5": (17, range(8), range(8, 17)),
    "Hopper-v4": (11, range(5), range(5, 11)), "Hopper-v5": (11, range(5), range(5, 11)),
    "Walker2d-v4": (17, range(8), range(8, 17)), "Walker2d-v5": (17, range(8), range(8, 17)),
    "Ant-v4": (27, range(13), range(13, 27)), "Ant-v5": (105, range(13), range(13, 27)),
}  # fmt: skip


def pomdp_indices(env_id: str, keep: str, obs_indices: str | None, n: int) -> tuple[int, ...]:
    """The entries of an n-entry observation the policies see: --obs-indices, else POMDP_LAYOUTS' (or all) entries."""
    if obs_indices is not None:
        try:
            kept = tuple(int(part) for part in obs_indices.split(","))
        except ValueError:
            raise UsageError(f"--obs-indices takes comma-separated integers such as 3,4,5 (got '{obs_indices}')")
    elif keep == "all":
        kept = tuple(range(n))
    elif env_id not in POMDP_LAYOUTS:
        raise UsageError(f"no POMDP index table entry for {env_id} (the table has {', '.join(POMDP_LAYOUTS)}): choose "
                         "the kept entries with --obs-indices (such as 3,4,5) or pass --pomdp-keep all")  # fmt: skip
    else:
        kept = tuple(POMDP_LAYOUTS[env_id][2 if keep == "velocities" else 1])
    if outside := [i for i in kept if not 0 <= i < n]:
        raise UsageError(f"--obs-indices {outside[0]} is out of range: {env_id} has {n} entries (0-{n - 1})")
    return kept


def mask_observations(env: gym.Env, indices: tuple[int, ...]) -> gym.Env:
    """The env with only the observation entries `indices`, in that order, and the reduced Box space."""
    space, kept = env.observation_space, np.asarray(indices, dtype=np.int64)
    box = gym.spaces.Box(space.low[kept], space.high[kept], dtype=space.dtype)
    return gym.wrappers.TransformObservation(env, lambda observation: observation[kept], box)


def check_spaces(env_id: str, obs_space: gym.Space, act_space: gym.Space) -> tuple[np.ndarray, np.ndarray]:  # shared
    """The spaces these scripts handle, else one UsageError line; returns the action bounds."""
    if not isinstance(act_space, gym.spaces.Box):
        raise UsageError(f"{env_id} has a {type(act_space).__name__} action space; this script needs a continuous (Box) one")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise UsageError(f"{env_id} must have a flat Box observation space (got {obs_space})")
    low, high = np.asarray(act_space.low, np.float32), np.asarray(act_space.high, np.float32)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise UsageError(f"{env_id} has unbounded actions; they cannot be rescaled to [-1, 1]")
    return low, high


# own version: gymnasium envs only, each env masked as it is made (the POMDP mask)
def make_vec_env(args: Args, family: str, device: torch.device, num_envs: int, render: bool = False) -> VecEnv:
    """The run's training or evaluation envs: gymnasium's SyncVectorEnv of masked envs, adapted; envs.note: what they keep."""
    kept = []

    def mask(env: gym.Env) -> gym.Env:  # without Box spaces the env stays as it is, for check_spaces' refusal
        if all(isinstance(space, gym.spaces.Box) for space in (env.observation_space, env.action_space)):
            kept[:] = pomdp_indices(args.env_id, args.pomdp_keep, args.obs_indices, env.observation_space.shape[0])
            env = mask_observations(env, kept)
        return env

    envs = VecEnv(make_gymnasium_env(args.env_id, num_envs, render, mask), args.env_id, device)
    n = envs.envs.envs[0].env.observation_space.shape[0]
    source = "--obs-indices" if args.obs_indices is not None else f"--pomdp-keep {args.pomdp_keep}"
    envs.note = f"  observation ({source}): entries {','.join(map(str, kept))} of {n}, size {n} -> {len(kept)}"
    return envs


class VecEnv:  # shared
    """A gymnasium vector env as the algorithm sees it (the Environments section above says how)."""

    family = "gymnasium"

    def __init__(self, envs, env_id: str, device: torch.device):
        self.envs, self.num_envs, self.device = envs, envs.num_envs, device
        low, high = check_spaces(env_id, envs.single_observation_space, envs.single_action_space)
        self.obs_dim, self.act_dim = envs.single_observation_space.shape[0], len(low)
        self.act_low, self.act_scale = low, (high - low) / 2
        self.returns, self.lengths = np.zeros(self.num_envs), np.zeros(self.num_envs, dtype=np.int64)

    def tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, np.float32), device=self.device)

    def reset(self, seed: int) -> torch.Tensor:
        self.returns[:], self.lengths[:] = 0, 0
        return self.tensor(self.envs.reset(seed=seed)[0])

    def step(self, actions: torch.Tensor, host_actions: Optional[np.ndarray] = None):
        """actions in [-1, 1]; host_actions: the same actions already on the host (saves a transfer)."""
        host_actions = actions.cpu().numpy() if host_actions is None else host_actions
        obs, reward, terminated, truncated, info = self.envs.step(self.act_low + (host_actions + 1) * self.act_scale)
        done, final_obs = terminated | truncated, np.array(obs, dtype=np.float32)
        for i in np.flatnonzero(done):
            final_obs[i] = info["final_obs"][i]
        self.returns, self.lengths = self.returns + reward, self.lengths + 1
        finished = [(int(i), {"return": float(self.returns[i]), "length": int(self.lengths[i])}) for i in np.flatnonzero(done)]
        self.returns[done], self.lengths[done] = 0, 0
        return (*map(self.tensor, (obs, final_obs, reward, terminated)), torch.as_tensor(done, device=self.device), finished)

    def close(self):
        self.envs.close()


def make_gymnasium_env(env_id: str, num_envs: int, render: bool = False, wrap: Callable = lambda env: env):  # shared
    def thunk():  # render_mode only when recording: many custom envs do not take the keyword at all
        return wrap(gym.make(env_id, render_mode="rgb_array") if render else gym.make(env_id))

    show_mujoco_warnings_once()  # after the divider
    try:  # SAME_STEP autoreset: the step that ends an episode returns the reset observation, o_{t+1} in info
        return gym.vector.SyncVectorEnv([thunk] * num_envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    except (gym.error.Error, ImportError, AttributeError) as e:  # unknown id, missing module, bad entry point
        raise UsageError(f"cannot make env '{env_id}': {e}")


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


adam = functools.partial(torch.optim.Adam, fused=True)  # the fused kernel: about 10% faster than Adam's loop here on CPU


# What a checkpoint holds of the Learner, by attribute (an attribute that is None at the time is left out).
Learner.MODULES = ("actor", "actor_target", "qf1", "qf2", "qf1_target", "qf2_target", "transformer", "transformer_target")
Learner.OPTIMIZERS = ("actor_optimizer", "q_optimizer", "transformer_optimizer", "ascent_optimizer")


def simulator(env: gym.Env):  # shared
    """(the unwrapped env, its TimeLimit wrappers, MuJoCo or None) where the env's whole state can be read back: gymnasium's
    MuJoCo envs (mj_getState) and classic-control ones (numpy `state`) behind stateless wrappers; else None."""
    stateless = (gym.Wrapper, gym.wrappers.OrderEnforcing, gym.wrappers.PassiveEnvChecker, gym.wrappers.TransformObservation)
    limits = []
    while isinstance(env, gym.Wrapper):
        if not isinstance(env, gym.wrappers.TimeLimit) and type(env) not in stateless:
            return None
        limits, env = limits + [env] * isinstance(env, gym.wrappers.TimeLimit), env.env
    mj = sys.modules.get("mujoco")
    mujoco_env = mj is not None and isinstance(getattr(env, "data", None), mj.MjData)
    readable = mujoco_env or isinstance(getattr(env, "state", None), np.ndarray)
    gymnasium_own = type(env).__module__.startswith("gymnasium.envs.")
    return (env, limits, mj if mujoco_env else None) if readable and gymnasium_own else None


def episodes_in_flight(envs: VecEnv, rollout: Rollout, trajectories) -> Optional[dict]:  # shared
    """What continues the training episodes exactly: each env's simulator state, RNG and time-limit counts, the
    episode returns, o_t and w_t, and T's windows since the last BC round; None where an env's state is unreadable."""
    parts = [simulator(env) for env in envs.envs.envs] if envs.family == "gymnasium" else [None]
    if None in parts:
        return None
    sims = []
    for env, limits, mj in parts:
        if mj is None:
            sim = np.array(env.state)
        else:
            spec = mj.mjtState.mjSTATE_INTEGRATION
            mj.mj_getState(env.model, env.data, sim := np.empty(mj.mj_stateSize(env.model, spec)), spec)
        rng, elapsed = env.np_random.bit_generator.state, [t._elapsed_steps for t in limits]
        sims.append(dict(sim=torch.as_tensor(sim), rng=rng, elapsed=elapsed))
    return dict(envs=sims, returns=torch.as_tensor(envs.returns), lengths=torch.as_tensor(envs.lengths), obs=rollout.obs,
                windows=rollout.window.windows, episode_ids=rollout.episode_ids, episode_steps=rollout.episode_steps,
                bc_windows=trajectories.windows[: trajectories.size].clone(), bc_labels=trajectories.labels[: trajectories.size].clone())  # fmt: skip


def continue_episodes(checkpoint: dict, envs: VecEnv, rollout: Rollout, trajectories, reseed: bool) -> None:  # shared
    """Put the saved episodes back in flight (the envs were reset only to be overwritten); where the checkpoint has none
    or --seed starts a new stream, the episodes restart from fresh resets, as the start line says."""
    saved = checkpoint.get("episodes")
    if saved is None or reseed:
        why = "--seed starts a new stream" if reseed else "this env's state cannot be saved"
        return print(f"  episodes in flight restart ({why}): fresh resets with seed {checkpoint['args']['seed']} + step")
    for (env, limits, mj), state in zip((simulator(env) for env in envs.envs.envs), saved["envs"]):
        if mj is not None:
            mj.mj_setState(env.model, env.data, state["sim"].numpy(), mj.mjtState.mjSTATE_INTEGRATION)
        else:
            env.state = state["sim"].numpy().copy()
        env.np_random.bit_generator.state = state["rng"]
        for limit, elapsed in zip(limits, state["elapsed"]):
            limit._elapsed_steps = elapsed
    envs.returns, envs.lengths = saved["returns"].numpy().copy(), saved["lengths"].numpy().copy()
    to = functools.partial(torch.Tensor.to, device=rollout.obs.device)
    rollout.obs, rollout.window.windows = to(saved["obs"]), to(saved["windows"])
    rollout.episode_ids, rollout.episode_steps = to(saved["episode_ids"]), to(saved["episode_steps"])
    trajectories.size = n = len(saved["bc_labels"])
    trajectories.windows[:n], trajectories.labels[:n] = saved["bc_windows"], saved["bc_labels"]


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
