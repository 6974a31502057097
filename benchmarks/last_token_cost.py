"""What encode_last_token saves: a forward and backward pass of the transformer actor's encoder (batch 256,
d_model 256, 2 heads, ff 512, dropout 0.05, train mode) computing every token, as nn.TransformerEncoder does,
against the scripts' top layer computing only the last token, which is all the actor reads. Interleaved
blocks, one torch thread.

    OMP_NUM_THREADS=1 python benchmarks/last_token_cost.py --repeats 3
"""

import argparse
import os
import sys
import time

import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from td3_accel_mlp import encode_last_token  # noqa: E402  (the same shared function in every script)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iters", type=int, default=30, help="forward and backward passes per block")
    a = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    for n_layers, context_len, name in [(1, 3, "TD3 (1 layer, C 3)"), (2, 5, "SAC (2 layers, C 5)")]:
        layer = nn.TransformerEncoderLayer(256, 2, 512, 0.05, batch_first=True, norm_first=True)
        encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        mask = nn.Transformer.generate_square_subsequent_mask(context_len)
        x = torch.randn(256, context_len, 256)
        variants = {
            "every token": lambda: encoder(x, mask=mask, is_causal=True)[:, -1],
            "last token only": lambda: encode_last_token(encoder, x, mask),
        }
        times = {k: [] for k in variants}
        for _ in range(a.repeats):
            for label, forward in variants.items():
                start = time.perf_counter()
                for _ in range(a.iters):
                    forward().sum().backward()
                times[label].append((time.perf_counter() - start) / a.iters * 1e3)
        med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
        runs = {k: ", ".join(f"{t:.1f}" for t in v) for k, v in times.items()}
        print(f"{name}: every token {med['every token']:.1f} ms ({runs['every token']}), last token only "
              f"{med['last token only']:.1f} ms ({runs['last token only']}), ratio {med['last token only'] / med['every token']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
