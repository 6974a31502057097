"""Milliseconds per stage-2 gradient step of td3_accel_mlp.py (HalfCheetah-v4 sizes, batch 256, C 3; one td3_update
with its critic and its actor step, and the soft target updates that follow the actor step) sampling from a stage-2
buffer of 1.5k transitions (an empty start after 1.5k steps) and of 51.5k (the default carry of 50k, plus the same
1.5k): what the carry costs per update. Interleaved repeats, in one process, on random observations; windows
gathered by index from 1000-step episodes.

    OMP_NUM_THREADS=1 python benchmarks/carry_update_cost.py --repeats 6
"""

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import td3_accel_mlp as td3  # noqa: E402

OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah-v4


def filled_buffer(capacity: int, size: int) -> td3.ReplayBuffer:
    rb = td3.ReplayBuffer(capacity, OBS_DIM, ACT_DIM, 1, torch.device("cpu"))
    steps = torch.arange(size)
    rb.obs[:size], rb.next_obs[:size] = torch.randn(size, OBS_DIM), torch.randn(size, OBS_DIM)
    rb.actions[:size] = torch.rand(size, ACT_DIM) * 2 - 1
    rb.rewards[:size] = torch.randn(size)
    rb.episode_ids[:size], rb.episode_steps[:size] = steps // 1000, steps % 1000
    rb.pos = rb.size = size
    return rb


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=6)
    p.add_argument("--updates", type=int, default=40, help="gradient steps per timed block")
    a = p.parse_args()
    args = td3.Args()
    learner = td3.Learner(args, OBS_DIM, ACT_DIM, torch.device("cpu"))
    learner.start_stage2(args.stage2_actor_lr)
    buffers = {"1.5k transitions": filled_buffer(args.stage2_buffer_size, 1500),
               "51.5k (50k carried)": filled_buffer(args.stage2_buffer_size, 51500)}  # fmt: skip
    times = {name: [] for name in buffers}
    for _ in range(a.repeats):
        for name, rb in buffers.items():
            start = time.perf_counter()
            for _ in range(a.updates):
                batch = rb.sample(args.stage2_batch_size, args.context_len)
                td3.td3_update(learner, "transformer", batch, args.policy_frequency, args)  # critic and actor step
            times[name].append((time.perf_counter() - start) / a.updates * 1e3)
    learner.monitor.check()
    for name, ms in times.items():
        print(f"{name:20s} {statistics.median(ms):6.1f} ms per update (median; blocks: {', '.join(f'{x:.1f}' for x in ms)})")
    small, carried = (statistics.median(v) for v in times.values())
    print(f"carried / 1.5k = {carried / small:.3f}")


if __name__ == "__main__":
    main()
