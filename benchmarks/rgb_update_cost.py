"""Seconds per gradient step of sac_accel_rgb.py at its default sizes (64x64 frames, C 5, batch 256), on random
frames: a stage-1 SAC step (critic with the CNN encoder, then actor and temperature), a stage-2 SAC step (the
transformer actor reading C frames per sample) and a BC step (stage 1, Alg. 3). With the env's own step rate,
SPS = 1 / (1 / env_sps + utd * seconds per step), plus a BC round (bc_epochs * 1000 / 256 BC steps) every 1000
steps in stage 1.

    OMP_NUM_THREADS=1 python benchmarks/rgb_update_cost.py --repeats 5
"""

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sac_accel_rgb as rgb  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--camera-size", type=int, default=64)
    a = p.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args = rgb.Args(camera_size=a.camera_size)
    state_dim, act_dim, B, C, H = 28, 4, args.batch_size, args.context_len, a.camera_size  # PullCube-v1
    learner = rgb.Learner(args, state_dim, act_dim, device)

    def obs(*lead):
        return rgb.Obs(torch.randint(0, 256, (*lead, H, H, 3), dtype=torch.uint8, device=device),
                       torch.randn(*lead, state_dim, device=device))  # fmt: skip

    batch = rgb.Batch(obs(B), obs(B), torch.rand(B, act_dim, device=device) * 2 - 1, torch.randn(B, device=device),
                      torch.zeros(B, device=device), obs(B, C), obs(B, C))  # fmt: skip
    labels = torch.randn(B, 2 * act_dim, device=device)

    def stage1_step():
        _, _, encoded = rgb.sac_critic_update(learner, batch, learner.actor, args)
        rgb.sac_actor_update(learner, learner.actor, learner.actor_optimizer, encoded, encoded)

    def stage2_step():
        _, _, encoded = rgb.sac_critic_update(learner, batch, learner.transformer, args)
        learner.transformer.train()
        rgb.sac_actor_update(learner, learner.transformer, learner.transformer_optimizer, encoded, batch.windows)
        learner.transformer.eval()

    def bc_step():
        learner.transformer.train()
        loss = rgb.bc_loss_of(learner.transformer(batch.windows), labels)
        learner.transformer_optimizer.zero_grad()
        loss.backward()
        learner.transformer_optimizer.step()
        learner.transformer.eval()

    for name, step in (("stage-1 SAC step", stage1_step), ("stage-2 SAC step", stage2_step), ("BC step", bc_step)):
        step()  # warm-up
        times = []
        for _ in range(a.repeats):
            start = time.perf_counter()
            step()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
        times.sort()
        print(f"{name:18s} median {times[len(times) // 2]:.3f} s (min {times[0]:.3f}, max {times[-1]:.3f}) on {device}")
    learner.monitor.check()


if __name__ == "__main__":
    main()
