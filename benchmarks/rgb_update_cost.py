"""Seconds per gradient step of sac_accel_rgb.py at its default sizes (64x64 frames, C 5, batch 256), on random
frames, for the path the script runs and the path it ran before (each window slot through the transformer's CNN
on its own; kept here only), timed in the same process: a stage-1 SAC step (critic with the CNN encoder, then actor
and temperature, then the critic targets' soft update; the same in both), a stage-2 SAC step (the transformer actor
on w_t, the critic target on w_{t+1}) and a BC step (Alg. 3, on a minibatch of T's overlapping windows). Then what the costs mean for the stage-1 loop
against the same loop without BC (a bare CNN SAC loop of ManiSkill's sac_rgbd.py shape), with the env's step rate
measured here: seconds per env step = 1 / env_sps + utd * SAC step + bc_epochs * ceil(T / 256) BC steps / T.

    OMP_NUM_THREADS=1 python benchmarks/rgb_update_cost.py --repeats 5
    OMP_NUM_THREADS=1 python benchmarks/rgb_update_cost.py --repeats 5 --env-steps 100   # with PullCube-v1's step rate
"""

import argparse
import math
import os
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sac_accel_rgb as rgb  # noqa: E402


def timed(steps: tuple, repeats: int, device: torch.device) -> list[float]:
    """Median seconds of each of `steps` over `repeats` rounds, after one warm-up call each; the steps alternate within
    a round, so a change in the machine's load reaches all of them alike."""
    times = [[] for _ in steps]
    for step in steps:
        step()
    for _ in range(repeats):
        for step, t in zip(steps, times):
            start = time.perf_counter()
            step()
            if device.type == "cuda":
                torch.cuda.synchronize()
            t.append(time.perf_counter() - start)
    return [sorted(t)[len(t) // 2] for t in times]


def t_keys(num_envs: int, windows: int, context_len: int, episode_len: int) -> torch.Tensor:
    """Frame keys of T's windows as stage 1 pushes them: step-major, num_envs streams of episode_len-step episodes."""
    step = torch.arange(windows) // num_envs
    env = torch.arange(windows) % num_envs
    episode, in_episode = env * 10_000 + step // episode_len, step % episode_len
    back = torch.arange(context_len - 1, -1, -1)
    return episode[:, None] * 2**32 + (in_episode[:, None] - back).clamp(min=0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--camera-size", type=int, default=64)
    p.add_argument("--num-envs", type=int, default=1, help="envs that fill T (1: ManiSkill on a CPU; 50 on a GPU)")
    p.add_argument("--env-steps", type=int, default=0, help="also time this many PullCube-v1 steps (0: skip)")
    a = p.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args = rgb.Args(camera_size=a.camera_size)
    state_dim, act_dim, B, C, H = 28, 4, args.batch_size, args.context_len, a.camera_size  # PullCube-v1
    torch.manual_seed(0)
    learner = rgb.Learner(args, state_dim, act_dim, device)
    transformer = learner.transformer
    seq = rgb.Obs(torch.randint(0, 256, (B, C + 1, H, H, 3), dtype=torch.uint8, device=device),
                  torch.randn(B, C + 1, state_dim, device=device))  # fmt: skip
    batch = rgb.Batch(seq[:, C - 1], seq[:, C], torch.rand(B, act_dim, device=device) * 2 - 1,
                      torch.randn(B, device=device), torch.zeros(B, device=device), seq[:, :C], seq[:, 1:])  # fmt: skip
    # A BC minibatch: bc_batch_size of T's windows, drawn as bc_round draws them: equal keys, equal frames.
    T = args.bc_frequency + a.num_envs
    keys = t_keys(a.num_envs, T, C, 50)[torch.randperm(T)[: args.bc_batch_size]].to(device)
    _, inverse = torch.unique(keys, return_inverse=True)
    frame_pool = torch.randint(0, 256, (int(inverse.max()) + 1, H, H, 3), dtype=torch.uint8, device=device)
    bc_windows = rgb.Obs(frame_pool[inverse], torch.randn(args.bc_batch_size, C, state_dim, device=device))
    labels = torch.randn(args.bc_batch_size, 2 * act_dim, device=device)

    def stage1_step():  # the stage-1 update of the script's run_stage1 (its batch's windows go unread)
        rgb.sac_update(learner, "actor", batch, args)

    def stage2_before():  # the stage-2 update before encode-once (a copy kept here only): every slot of w_{t+1}, then
        # of w_t, through the transformer's CNN; otherwise sac_update's steps, in its order
        with torch.no_grad():
            next_encoded = learner.encode(batch.next_obs)
            next_actions, next_log_pi = rgb.sample_action(*transformer(batch.next_windows))
            next_q = torch.min(learner.qf1_target(next_encoded, next_actions), learner.qf2_target(next_encoded, next_actions))
            next_q = next_q - learner.temperature() * next_log_pi
            target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q
        encoded = learner.encode(batch.obs)
        qf_loss = F.mse_loss(learner.qf1(encoded, batch.actions), target_q) + F.mse_loss(
            learner.qf2(encoded, batch.actions), target_q
        )
        rgb.gradient_step(learner, "qf_loss", qf_loss, learner.q_optimizer)
        transformer.train()
        actor_loss, log_pi = rgb.sac_actor_loss(learner, transformer(batch.windows), encoded.detach())
        rgb.gradient_step(learner, "actor_loss", actor_loss, learner.transformer_optimizer)
        transformer.eval()
        alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()
        rgb.gradient_step(learner, "alpha_loss", alpha_loss, learner.alpha_optimizer)
        rgb.soft_update(learner, ("qf1", "qf2"), args.tau)

    def stage2_now():  # the stage-2 update of the script's run_stage2 (a copy: keep it in step)
        frames = transformer.embed_frames(batch.windows.rgb)
        rgb.sac_update(learner, "transformer", batch, args, frames)

    def bc_step(frames_of):
        def step():
            transformer.train()
            loss = rgb.bc_loss_of(transformer(bc_windows, frames_of()), labels)
            learner.transformer_optimizer.zero_grad()
            loss.backward()
            learner.transformer_optimizer.step()
            transformer.eval()

        return step

    def bc_now():
        return rgb.embed_distinct_frames(transformer, bc_windows.rgb)

    print(f"{device}, {torch.get_num_threads()} thread(s); {a.camera_size}x{a.camera_size} frames, C {C}, batch {B}; "
          f"a BC minibatch of {args.bc_batch_size} windows holds {len(keys.unique())} distinct frames in "
          f"{keys.numel()} slots (T of {T} windows from {a.num_envs} env(s))")  # fmt: skip
    results = {}
    for name, before, now in (
        ("stage-1 SAC step", stage1_step, stage1_step),
        ("stage-2 SAC step", stage2_before, stage2_now),
        ("BC step", bc_step(lambda: None), bc_step(bc_now)),
    ):
        results[name] = timed((before, now), a.repeats, device)
        old, new = results[name]
        print(f"{name:18s} before {old:7.3f} s  now {new:7.3f} s  ratio {old / new:5.2f}x  (medians of {a.repeats})")
    learner.monitor.check()
    if a.env_steps:
        env_step = env_seconds(args, device, a.env_steps)
        bc_per_env_step = args.bc_epochs * math.ceil(T / args.bc_batch_size) / args.bc_frequency
        for label, k in (("before", 0), ("now", 1)):
            sac = args.utd * results["stage-1 SAC step"][k]
            accel = env_step + sac + bc_per_env_step * results["BC step"][k]
            bare = env_step + sac
            print(f"stage-1 loop ({label}): {1 / accel:.3f} SPS against {1 / bare:.3f} for the bare CNN SAC loop: "
                  f"ratio {bare / accel:.2f}")  # fmt: skip
        stage2 = env_step + args.utd * results["stage-2 SAC step"][1]
        print(f"env step {env_step:.3f} s; stage-2 loop now {1 / stage2:.3f} SPS")


def env_seconds(args: rgb.Args, device: torch.device, steps: int) -> float:
    """Seconds per step of PullCube-v1 with the script's camera set-up and one env, random actions."""
    envs = rgb.make_vec_env(args, "maniskill", device, 1)
    envs.reset(seed=0)
    envs.step(torch.rand(1, envs.act_dim, device=device) * 2 - 1)
    start = time.perf_counter()
    for _ in range(steps):
        envs.step(torch.rand(1, envs.act_dim, device=device) * 2 - 1)
    seconds = (time.perf_counter() - start) / steps
    envs.close()
    return seconds


if __name__ == "__main__":
    main()
