"""Steady-state SPS of td3_accel_mlp.py (or, with --algo sac, sac_accel_state.py; with --algo lstm,
td3_accel_lstm_pomdp.py) against bare TD3 (SAC) loops, on HalfCheetah-v4 (lstm: its POMDP, velocities only).

Each SPS is the difference of two run lengths, (L2 - L1) / (t2 - t1), so that start-up,
the warm-up phase and the final evaluation cancel. Configurations are interleaved inside
each repetition, so that the noise of shared cores hits all of them alike.

    python benchmarks/sps.py --repeats 3
    python benchmarks/sps.py --algo sac --repeats 3                   # sac_accel_state.py against bare SAC
    python benchmarks/sps.py --algo lstm --repeats 2 --stage1-lengths 1150 1400 --stage2-lengths 1100 1250 --no-default-bc
                                  # td3_accel_lstm_pomdp.py against bare LSTM TD3 (LSTMs are slow on CPU)
    ACCEL_SCRIPT=/path/to/td3_accel_mlp.py python benchmarks/sps.py   # measure another copy
    python benchmarks/sps.py --stage2-from runs/RUN/checkpoints/final.pt  # stage 2 from a stage-1 checkpoint:
                                  # plain, and (with --carry N) with N carried stage-1 transitions

Measured (docs/speed.md) with OMP_NUM_THREADS=1 taskset -c 1 on the 2-core CI machine.
"""

import argparse
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPTS = {"td3": "td3_accel_mlp.py", "sac": "sac_accel_state.py", "lstm": "td3_accel_lstm_pomdp.py"}
WARMUP = 1000  # random steps before updates start, the same in every configuration


def script_of(algo: str) -> str:
    return os.environ.get("ACCEL_SCRIPT", os.path.join(os.path.dirname(HERE), SCRIPTS[algo]))


def bench_transformer(obs_dim: int, out_dim: int, context_len: int, n_layers: int, head):
    """The transformer actor of the bare loops, the scripts' architecture at the paper's size: d_model 256, 2
    heads, ff 512, dropout 0.05, pre-norm, causal, learned positions, output from the last token through
    `head` (tanh for TD3; the Gaussian (mean, log-std) split for SAC)."""
    import torch
    import torch.nn as nn

    class Transformer(nn.Module):
        def __init__(self):
            super().__init__()
            self.embed = nn.Linear(obs_dim, 256)
            self.pos = nn.Parameter(torch.zeros(1, context_len, 256))
            layer = nn.TransformerEncoderLayer(256, 2, 512, 0.05, batch_first=True, norm_first=True)
            self.enc = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
            self.head = nn.Linear(256, out_dim)
            self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(context_len))

        def forward(self, w):
            return head(self.head(self.enc(self.embed(w) + self.pos, mask=self.mask, is_causal=True)[:, -1]))

    return Transformer()


def bare_td3(steps: int, actor_kind: str, seed: int = 0) -> None:
    """A plain TD3 loop: no evaluation, no logging, no BC; batch 256, 2x256 critics.

    actor_kind 'mlp': 2x256 MLP actor. 'transformer': the paper's transformer actor
    (d_model 256, 1 layer, 2 heads, ff 512, context 3) acting on windows stored whole.
    """
    import gymnasium as gym
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.manual_seed(seed)
    C = 3 if actor_kind == "transformer" else 1
    env = gym.make("HalfCheetah-v4")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    def mlp(i, o, out=None):
        layers = [nn.Linear(i, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, o)]
        return nn.Sequential(*layers, *([out] if out else []))

    def make_actor():
        if actor_kind == "transformer":
            return bench_transformer(obs_dim, act_dim, C, n_layers=1, head=torch.tanh)
        return mlp(obs_dim, act_dim, nn.Tanh())

    actor, actor_t = make_actor(), make_actor()
    actor_t.load_state_dict(actor.state_dict())
    q1, q2, q1_t, q2_t = (mlp(obs_dim + act_dim, 1) for _ in range(4))
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4)
    cap = steps
    W = torch.zeros(cap, C, obs_dim)
    W2 = torch.zeros(cap, C, obs_dim)
    A = torch.zeros(cap, act_dim)
    R = torch.zeros(cap)
    D = torch.zeros(cap)
    o, _ = env.reset(seed=seed)
    w = torch.as_tensor(o, dtype=torch.float32)[None].repeat(C, 1)
    online = [*q1.parameters(), *q2.parameters(), *actor.parameters()]
    target = [*q1_t.parameters(), *q2_t.parameters(), *actor_t.parameters()]
    actor.eval()
    for t in range(steps):
        if t < WARMUP:
            a = torch.rand(act_dim) * 2 - 1
        else:
            with torch.no_grad():
                a = (actor(w[None] if C > 1 else w[-1][None])[0] + 0.1 * torch.randn(act_dim)).clamp(-1, 1)
        o2, r, term, trunc, _ = env.step(a.numpy())
        w2 = torch.cat([w[1:], torch.as_tensor(o2, dtype=torch.float32)[None]])
        W[t], W2[t], A[t], R[t], D[t] = w, w2, a, float(r), float(term)
        if term or trunc:
            o2, _ = env.reset()
            w2 = torch.as_tensor(o2, dtype=torch.float32)[None].repeat(C, 1)
        w = w2
        if t >= WARMUP:
            i = torch.randint(0, t + 1, (256,))
            bw, bw2, ba, br, bd = W[i], W2[i], A[i], R[i], D[i]
            with torch.no_grad():
                noise = (torch.randn_like(ba) * 0.2).clamp(-0.5, 0.5)
                a2 = (actor_t(bw2 if C > 1 else bw2[:, -1]) + noise).clamp(-1, 1)
                x2 = torch.cat([bw2[:, -1], a2], 1)
                y = br + 0.99 * (1 - bd) * torch.min(q1_t(x2), q2_t(x2)).squeeze(1)
            x = torch.cat([bw[:, -1], ba], 1)
            q_loss = F.mse_loss(q1(x).squeeze(1), y) + F.mse_loss(q2(x).squeeze(1), y)
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            if t % 2 == 0:
                actor.train()
                a_loss = -q1(torch.cat([bw[:, -1], actor(bw if C > 1 else bw[:, -1])], 1)).mean()
                a_opt.zero_grad()
                a_loss.backward()
                a_opt.step()
                actor.eval()
                with torch.no_grad():
                    torch._foreach_lerp_(target, online, 0.005)


def bare_sac(steps: int, actor_kind: str, seed: int = 0) -> None:
    """A plain SAC loop: no evaluation, no logging, no BC; batch 256, 2x256 critics, per env step one critic
    step and one actor-and-temperature step (the temperature step on the actor step's sample), critic targets
    soft-updated every step.

    actor_kind 'mlp': 2x256 tanh-Gaussian MLP actor. 'transformer': the paper's SAC-size transformer actor
    (d_model 256, 2 layers, 2 heads, ff 512, context 5) with a Gaussian head, acting on windows stored whole.
    """
    import math

    import gymnasium as gym
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.manual_seed(seed)
    C = 5 if actor_kind == "transformer" else 1
    env = gym.make("HalfCheetah-v4")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    def mlp(i, o):
        return nn.Sequential(nn.Linear(i, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, o))

    def gaussian(out):
        mean, log_std = out.chunk(2, -1)
        return mean, -5.0 + 3.5 * (torch.tanh(log_std) + 1)

    def sample(mean, log_std):
        eps = torch.randn_like(mean)
        a = torch.tanh(mean + log_std.exp() * eps)
        logp = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi) - torch.log(1 - a.pow(2) + 1e-6)
        return a, logp.sum(1)

    class MLPActor(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = mlp(obs_dim, 2 * act_dim)

        def forward(self, o):
            return gaussian(self.net(o))

    actor = (
        bench_transformer(obs_dim, 2 * act_dim, C, n_layers=2, head=gaussian) if actor_kind == "transformer" else MLPActor()
    )
    q1, q2, q1_t, q2_t = (mlp(obs_dim + act_dim, 1) for _ in range(4))
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=1e-3)
    alpha_opt = torch.optim.Adam([log_alpha], lr=3e-4)
    cap = steps
    W = torch.zeros(cap, C, obs_dim)
    W2 = torch.zeros(cap, C, obs_dim)
    A = torch.zeros(cap, act_dim)
    R = torch.zeros(cap)
    D = torch.zeros(cap)
    o, _ = env.reset(seed=seed)
    w = torch.as_tensor(o, dtype=torch.float32)[None].repeat(C, 1)
    online = [*q1.parameters(), *q2.parameters()]
    target = [*q1_t.parameters(), *q2_t.parameters()]
    actor.eval()
    for t in range(steps):
        if t < WARMUP:
            a = torch.rand(act_dim) * 2 - 1
        else:
            with torch.no_grad():
                a = sample(*actor(w[None] if C > 1 else w[-1][None]))[0][0]
        o2, r, term, trunc, _ = env.step(a.numpy())
        w2 = torch.cat([w[1:], torch.as_tensor(o2, dtype=torch.float32)[None]])
        W[t], W2[t], A[t], R[t], D[t] = w, w2, a, float(r), float(term)
        if term or trunc:
            o2, _ = env.reset()
            w2 = torch.as_tensor(o2, dtype=torch.float32)[None].repeat(C, 1)
        w = w2
        if t >= WARMUP:
            i = torch.randint(0, t + 1, (256,))
            bw, bw2, ba, br, bd = W[i], W2[i], A[i], R[i], D[i]
            alpha = log_alpha.exp().detach()
            with torch.no_grad():
                a2, logp2 = sample(*actor(bw2 if C > 1 else bw2[:, -1]))
                x2 = torch.cat([bw2[:, -1], a2], 1)
                y = br + 0.99 * (1 - bd) * (torch.min(q1_t(x2), q2_t(x2)).squeeze(1) - alpha * logp2)
            x = torch.cat([bw[:, -1], ba], 1)
            q_loss = F.mse_loss(q1(x).squeeze(1), y) + F.mse_loss(q2(x).squeeze(1), y)
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            actor.train()
            pi, logp = sample(*actor(bw if C > 1 else bw[:, -1]))
            x = torch.cat([bw[:, -1], pi], 1)
            a_loss = (alpha * logp - torch.min(q1(x), q2(x)).squeeze(1)).mean()
            a_opt.zero_grad()
            a_loss.backward()
            a_opt.step()
            actor.eval()
            alpha_loss = (-log_alpha.exp() * (logp.detach() - act_dim)).mean()
            alpha_opt.zero_grad()
            alpha_loss.backward()
            alpha_opt.step()
            with torch.no_grad():
                torch._foreach_lerp_(target, online, 0.007)


def bare_td3_lstm(steps: int, actor_kind: str, seed: int = 0) -> None:
    """A plain TD3 loop with the LSTM script's networks on POMDP HalfCheetah-v4 (velocities, entries 8-16): no
    evaluation, no logging, no BC, no gradient clipping; batch 256, context 5, each transition stored once and
    its windows gathered by index (left-padded with the episode's first observation), the LSTM table's tau
    0.007 and noise clip 0.2. Critics: twin 2-layer LSTMs of 256 (dropout 0.05 between the layers, train mode)
    with a 2x256 MLP on the last step's output and the action.

    actor_kind 'lstm': the LSTM accelerator (2 layers of 256, tanh(Linear) on the last step's output).
    'transformer': the paper's transformer actor (d_model 256, 1 layer, 2 heads, ff 512, context 5).
    """
    import gymnasium as gym
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    torch.manual_seed(seed)
    C, kept = 5, list(range(8, 17))
    env = gym.make("HalfCheetah-v4")
    obs_dim, act_dim = len(kept), env.action_space.shape[0]

    class LSTMActor(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(obs_dim, 256, 2, batch_first=True, dropout=0.05)
            self.head = nn.Linear(256, act_dim)

        def forward(self, w):
            return torch.tanh(self.head(self.lstm(w)[0][:, -1]))

    class LSTMCritic(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(obs_dim, 256, 2, batch_first=True, dropout=0.05)
            self.net = nn.Sequential(
                nn.Linear(256 + act_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1)
            )

        def forward(self, w, a):
            return self.net(torch.cat([self.lstm(w)[0][:, -1], a], 1)).squeeze(1)

    def make_actor():
        return (
            bench_transformer(obs_dim, act_dim, C, n_layers=1, head=torch.tanh) if actor_kind == "transformer" else LSTMActor()
        )

    actor, actor_t = make_actor(), make_actor()
    actor_t.load_state_dict(actor.state_dict())
    q1, q2, q1_t, q2_t = (LSTMCritic() for _ in range(4))
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    for net in (actor, actor_t, q1_t, q2_t):
        net.eval()
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    q_opt = torch.optim.Adam([*q1.parameters(), *q2.parameters()], lr=3e-4)
    O = torch.zeros(steps, obs_dim)  # o_t, one per transition
    O2 = torch.zeros(steps, obs_dim)  # o_{t+1}
    A = torch.zeros(steps, act_dim)
    R = torch.zeros(steps)
    D = torch.zeros(steps)
    start = torch.zeros(steps, dtype=torch.long)  # slot of the episode's first transition
    back = torch.arange(C - 1, -1, -1)
    o, _ = env.reset(seed=seed)
    o = torch.as_tensor(o[kept], dtype=torch.float32)
    w = o[None].repeat(C, 1)
    episode_start = 0
    online = [*q1.parameters(), *q2.parameters(), *actor.parameters()]
    target = [*q1_t.parameters(), *q2_t.parameters(), *actor_t.parameters()]
    for t in range(steps):
        if t < WARMUP:
            a = torch.rand(act_dim) * 2 - 1
        else:
            with torch.no_grad():
                a = (actor(w[None])[0] + 0.1 * torch.randn(act_dim)).clamp(-1, 1)
        o2, r, term, trunc, _ = env.step(a.numpy())
        o2 = torch.as_tensor(o2[kept], dtype=torch.float32)
        O[t], O2[t], A[t], R[t], D[t], start[t] = o, o2, a, float(r), float(term), episode_start
        if term or trunc:
            o2, _ = env.reset()
            o2 = torch.as_tensor(o2[kept], dtype=torch.float32)
            w, episode_start = o2[None].repeat(C, 1), t + 1
        else:
            w = torch.cat([w[1:], o2[None]])
        o = o2
        if t >= WARMUP:
            i = torch.randint(0, t + 1, (256,))
            bw = O[torch.maximum(i[:, None] - back, start[i][:, None])]
            bw2 = torch.cat([bw[:, 1:], O2[i][:, None]], 1)
            ba, br, bd = A[i], R[i], D[i]
            with torch.no_grad():
                noise = (torch.randn_like(ba) * 0.2).clamp(-0.2, 0.2)
                a2 = (actor_t(bw2) + noise).clamp(-1, 1)
                y = br + 0.99 * (1 - bd) * torch.min(q1_t(bw2, a2), q2_t(bw2, a2))
            q_loss = F.mse_loss(q1(bw, ba), y) + F.mse_loss(q2(bw, ba), y)
            q_opt.zero_grad()
            q_loss.backward()
            q_opt.step()
            if t % 2 == 0:
                actor.train()
                a_loss = -q1(bw, actor(bw)).mean()
                a_opt.zero_grad()
                a_loss.backward()
                a_opt.step()
                actor.eval()
                with torch.no_grad():
                    torch._foreach_lerp_(target, online, 0.007)


def timed(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd="/tmp")
    return time.perf_counter() - start


def accel_cmd(steps: int, stage: int, bc_epochs: int, algo: str = "td3") -> list[str]:
    script = script_of(algo)
    common = [
        "--env-id",
        "HalfCheetah-v4",
        "--learning-starts",
        str(WARMUP),
        "--eval-frequency",
        "1000000000",
        "--checkpoint-frequency",
        "1000000000",
        "--dense-eval-steps",
        "0",
        "--eval-episodes",
        "1",
        "--exp-name",
        "bench",
    ]
    if algo == "sac":  # SAC's stage 2 waits stage2_learning_starts (1000) too: updates after the same warm-up
        common += ["--stage2-learning-starts", "0"]
    if stage == 1:
        return [
            sys.executable,
            script,
            *common,
            "--stage1-steps",
            str(steps),
            "--stage2-steps",
            "0",
            "--bc-epochs",
            str(bc_epochs),
        ]
    # The stage-2 loop (transformer acting and updated by TD3), entered after the same warm-up.
    return [sys.executable, script, *common, "--stage1-steps", "0", "--stage2-steps", str(steps)]


def resumed_stage2_cmd(steps: int, checkpoint: str, flags: list[str], algo: str = "td3") -> list[str]:
    """Stage 2 after a real hand-over, from a stage-1 checkpoint (the carry needs the checkpoint's buffer), with the
    variant's flags. No warm-up: the pretrained transformer updates from its
    first batch."""
    cmd = [sys.executable, script_of(algo), "--checkpoint", os.path.abspath(checkpoint), "--stage2-steps", str(steps),
           "--eval-frequency", "1000000000", "--dense-eval-steps", "0", "--checkpoint-frequency", "1000000000",
           "--eval-episodes", "1", "--num-eval-envs", "1", "--exp-name", "bench"]  # fmt: skip
    return cmd + flags


def bare_cmd(steps: int, kind: str, algo: str = "td3") -> list[str]:
    return [sys.executable, __file__, "--algo", algo, "--bare", kind, "--steps", str(steps)]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--algo", choices=["td3", "sac", "lstm"], default="td3", help="td3_accel_mlp.py, sac_accel_state.py "
                   "or td3_accel_lstm_pomdp.py")  # fmt: skip
    p.add_argument("--bare", choices=["mlp", "lstm", "transformer"])
    p.add_argument("--steps", type=int)
    # Run lengths count every env step, the 1000 random warm-up steps included.
    p.add_argument("--stage1-lengths", type=int, nargs=2, default=[2000, 5000])
    p.add_argument("--stage2-lengths", type=int, nargs=2, default=[1500, 3000])
    p.add_argument("--no-default-bc", action="store_true", help="skip stage 1 with the default BC budget: its rounds "
                   "come every 1000 steps, so lengths less than 1000 apart cannot measure them (the LSTM's)")  # fmt: skip
    p.add_argument("--stage2-from", metavar="CHECKPOINT", help="only: stage 2 from this stage-1 checkpoint with an "
                   "empty buffer")  # fmt: skip
    p.add_argument("--carry", type=int, default=0, metavar="N", help="with --stage2-from: also stage 2 "
                   "with --stage2-carry-transitions N")  # fmt: skip
    a = p.parse_args()
    if not (a.bare or a.stage2_from) and min(a.stage1_lengths + a.stage2_lengths) <= WARMUP:
        p.error(f"run lengths count the {WARMUP} warm-up steps: each must be above {WARMUP}")
    if a.bare:
        {"td3": bare_td3, "sac": bare_sac, "lstm": bare_td3_lstm}[a.algo](a.steps, a.bare)
        return
    algo, name = a.algo, "SAC" if a.algo == "sac" else "TD3"
    accelerator = "lstm" if algo == "lstm" else "mlp"  # the bare loop of the script's accelerator
    bare = f"bare {accelerator.upper()} {name}"
    configs = {
        bare: (lambda n: bare_cmd(n, accelerator, algo), a.stage1_lengths),
        "stage 1, --bc-epochs 1": (lambda n: accel_cmd(n, 1, 1, algo), a.stage1_lengths),
        "stage 1, default BC (20)": (lambda n: accel_cmd(n, 1, 20, algo), a.stage1_lengths),
        f"bare transformer {name}": (lambda n: bare_cmd(n, "transformer", algo), a.stage2_lengths),
        "stage 2": (lambda n: accel_cmd(n, 2, 0, algo), a.stage2_lengths),
    }
    if a.no_default_bc:
        del configs["stage 1, default BC (20)"]
    if a.stage2_from:
        empty = ["--stage2-carry-transitions", "0"]
        variants = {"stage 2 after the switch": empty}
        if a.carry:
            variants[f"stage 2, {a.carry} carried"] = ["--stage2-carry-transitions", str(a.carry)]
        configs = {
            label: (lambda n, flags=flags: resumed_stage2_cmd(n, a.stage2_from, flags, algo), a.stage2_lengths)
            for label, flags in variants.items()
        }
    results = {label: [] for label in configs}
    for rep in range(a.repeats):
        for label, (cmd, (l1, l2)) in configs.items():
            sps = (l2 - l1) / (timed(cmd(l2)) - timed(cmd(l1)))
            results[label].append(sps)
            print(f"repeat {rep + 1}: {label:28s} {sps:7.1f} SPS", flush=True)
    print("\nmedian SPS over", a.repeats, "repeats (difference of run lengths)")
    med = {k: float(np.median(v)) for k, v in results.items()}
    for k, v in med.items():
        print(f"  {k:28s} {v:7.1f}   (runs: {', '.join(f'{x:.1f}' for x in results[k])})")
    if a.stage2_from:
        plain = med.pop("stage 2 after the switch")
        for label, value in med.items():
            print(f"  {label[8:]:>28s} / plain = {value / plain:.3f}")
        return
    print(f"  stage 1 (bc 1) / {bare:15s} = {med['stage 1, --bc-epochs 1'] / med[bare]:.3f}")
    if not a.no_default_bc:
        print(f"  stage 1 (bc 20) / {bare:14s} = {med['stage 1, default BC (20)'] / med[bare]:.3f}")
    print(f"  stage 2 / bare transformer       = {med['stage 2'] / med[f'bare transformer {name}']:.3f}")


if __name__ == "__main__":
    main()
