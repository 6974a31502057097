"""The numbers of a seeded comparison, from the runs' TensorBoard logs (the same reader and merging as plot.py).

For each configuration (run directory name without seed and time): the policy that acts at the end (the
transformer where a stage 2 ran, else the accelerator), its final evaluation per seed with mean and std; the env
steps and wall time (pieces of a resumed run added up, as plot.py --x wall) at which each seed's curve first
reaches a threshold; and, for two-stage runs, the hand-over dip: the lowest transformer eval within the first
`--dip-window` stage-2 steps as a share of the eval at the switch (the last transformer eval at or before the
switch step: stage 1's last, or the run's own first one where it started from a stage-1 checkpoint), or, where
that eval is not positive (Pendulum's returns), as the difference from it. The threshold reached is the delivered
policy's: the transformer's curve where a stage 2 ran (its stage-1 evals count).

    python benchmarks/summarize.py runs/*/ --reference mlp_only --share 0.9
    python benchmarks/summarize.py runs/*/ --threshold -400    # a fixed level, for returns that can be negative
    python benchmarks/summarize.py runs/*/ --metric success --threshold 0.8   # ManiSkill: success_once (or success_at_end)

Returns print as whole numbers, success rates with two decimals.
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot import SWITCH_TAG, load, trained_points  # noqa: E402


def final_policy(scalars: dict) -> str:
    accelerator = any(tag.startswith("eval/accelerator_") for tag in scalars)
    return "transformer" if SWITCH_TAG in scalars or not accelerator else "accelerator"


def curve(scalars: dict, policy: str, metric: str):
    return trained_points(scalars, policy, f"eval/{policy}_{metric}")


def first_reach(steps, elapsed, values, threshold):
    hit = np.flatnonzero(values >= threshold)
    return (int(steps[hit[0]]), float(elapsed[hit[0]])) if len(hit) else (None, None)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--metric", default="return", choices=["return", "success", "success_at_end"])
    parser.add_argument("--reference", help="configuration whose final mean sets the threshold (e.g. mlp_only)")
    parser.add_argument("--share", type=float, default=0.9, help="threshold as a share of the reference's final mean")
    parser.add_argument("--threshold", type=float, help="a fixed threshold instead of --reference and --share")
    parser.add_argument("--dip-window", type=int, default=10_000)
    options = parser.parse_args()
    fmt = ".0f" if options.metric == "return" else ".2f"
    for env, configs in load(options.runs).items():
        print(f"== {env}")
        finals = {}
        for config, seeds in configs.items():
            policy = final_policy(next(iter(seeds.values())))
            values = {seed: curve(s, policy, options.metric) for seed, s in seeds.items()}
            last = {seed: (int(v[0][-1]), float(v[2][-1]), float(v[1][-1])) for seed, v in values.items()}
            finals[config] = np.array([x[1] for x in last.values()])
            per_seed = ", ".join(f"seed {seed}: {v:{fmt}} at {step} ({t / 3600:.2f} h)" for seed, (step, v, t) in last.items())
            mean, std = finals[config].mean(), finals[config].std()
            print(f"{config} ({policy}, {len(seeds)} seeds): final {mean:{fmt}} +- {std:{fmt}} (std over seeds); {per_seed}")
            for seed, s in seeds.items():
                if SWITCH_TAG not in s or s[SWITCH_TAG][2][-1] <= 0:
                    continue
                switch = int(s[SWITCH_TAG][2][-1])
                # Every eval counts here: a run started from a stage-1 checkpoint evaluates at the switch step itself.
                steps, _, vals = s[f"eval/transformer_{options.metric}"]
                before, after = vals[steps <= switch], vals[(steps > switch) & (steps <= switch + options.dip_window)]
                if len(before) and len(after):
                    low = after.min()
                    at = int(steps[(steps > switch) & (steps <= switch + options.dip_window)][after.argmin()])
                    dip = f"{low / before[-1]:.0%} of" if before[-1] > 0 else f"{low - before[-1]:+{fmt}} from"
                    print(f"  seed {seed}: switch at {switch}, eval {before[-1]:{fmt}}; lowest in the next "
                          f"{options.dip_window} steps {low:{fmt}} at {at} ({dip} the switch eval)")  # fmt: skip
        reference = next((c for c in finals if c.split("__")[-1] == options.reference), None)
        if reference is not None or options.threshold is not None:
            if options.threshold is not None:
                threshold = options.threshold
                print(f"threshold: {threshold:{fmt}} (--threshold)")
            else:
                threshold = options.share * finals[reference].mean()
                print(f"threshold: {options.share:.0%} of {reference}'s final mean = {threshold:{fmt}}")
            for config, seeds in configs.items():
                for seed, s in seeds.items():
                    policy = final_policy(s)  # the policy the run delivers: the transformer where a stage 2 ran
                    steps, elapsed, vals = curve(s, policy, options.metric)
                    step, t = first_reach(steps, elapsed, vals, threshold)
                    text = f"step {step}, {t / 3600:.2f} h" if step is not None else "never"
                    print(f"  {config} seed {seed}: first {policy} eval at or above it: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
