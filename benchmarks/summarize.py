"""The numbers of a seeded comparison, from the runs' TensorBoard logs (the same reader and merging as plot.py).

For each configuration (run directory name without seed and time): the policy that acts at the end (the
transformer where a stage 2 ran, else the accelerator), its final evaluation per seed, their mean, the sample std
over seeds (ddof 1) and a 95% bootstrap confidence interval of the mean; the env steps, wall hours (pieces of a
resumed run added up, as plot.py --x wall) and CPU hours (`charts/cpu_time`; older runs do not log it, and the
line says so) at which each seed's curve first reaches a threshold; and, for two-stage runs, the hand-over dip: the
lowest transformer eval within the first `--dip-window` stage-2 steps against (a) the transformer's eval at the
switch (the last transformer eval at or before the switch step: stage 1's last, or the run's own first one where it
started from a stage-1 checkpoint) and (b) the accelerator's last eval at or before the switch (a run started from
another run's stage1.pt has none of its own: it is taken from the `--source` configuration's run of the same env
and seed; `--source` defaults to the `--paired` BASE), as a share of it, or, where it is not positive (Pendulum's returns), as the difference from it. The
stage-2 rule is met on a seed where that lowest eval is at least 90% of the transformer's switch eval (returns
that can be negative: not decided); the configuration's line says whether every seed meets it. The threshold
reached is the delivered policy's: the transformer's curve where a stage 2 ran (its stage-1 evals count).

`--last K`: a seed's final value is the mean of its last K evals instead of its last one (a check of how much the
verdicts rest on one noisy evaluation, as on Hopper). `--paired BASE`: for every other configuration of the same
env, the per-seed differences of the final eval (configuration minus BASE) over the seeds both have, their mean and
its bootstrap interval: for arms started from the same seed's stage-1 checkpoint. `--unpaired BASE`: the difference
of the final means with a two-sample bootstrap interval (each configuration's seeds resampled on their own): for
independent arms. Verdict: "ends above" or "ends below" only where the interval excludes zero, else "level
(difference within noise)". `--ratio BASE`: every configuration's final evals divided by BASE's mean final, seed by
seed, and their mean (a stage-2 rule against the paper's stage 2, comparable across settings of different scales).

Intervals: percentile bootstrap, 10,000 resamples with replacement of the seeds' values (a numpy Generator with a
fixed seed, so the output is reproducible), the 2.5th and 97.5th percentiles of the resampled means. With 3 seeds
it is coarse: 3 values have only 10 distinct resamples, and the interval comes out as the range of the values
(min to max), so a paired difference "excludes zero" exactly where every seed's difference has the same sign.

    python benchmarks/summarize.py runs/*/ --reference mlp_only --share 0.9
    python benchmarks/summarize.py runs/*accel*/ runs/*paper_stage2*/ --paired accel   # seed by seed, dip vs accel
    python benchmarks/summarize.py runs/*/ --threshold -400    # a fixed level, for returns that can be negative
    python benchmarks/summarize.py runs/*/ --metric success --threshold 0.8   # ManiSkill: success_once (or success_at_end)

Returns print as whole numbers, success rates with two decimals.
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot import SWITCH_TAG, cpu_seconds_at, load, trained_points  # noqa: E402

RESAMPLES, BOOTSTRAP_SEED, RULE_SHARE = 10_000, 0, 0.9
NOISE = "level (difference within noise)"


def bootstrap_ci(values, other=None, resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """95% percentile-bootstrap interval of mean(values), or of mean(values) - mean(other) with each resampled alone."""
    rng = np.random.default_rng(seed)

    def means(x):
        x = np.asarray(x, dtype=float)
        return x[rng.integers(0, len(x), size=(resamples, len(x)))].mean(axis=1)

    stats = means(values) if other is None else means(values) - means(other)
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def verdict(lo: float, hi: float) -> str:
    return "ends above" if lo > 0 else "ends below" if hi < 0 else NOISE


def sample_std(values) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")


def final_policy(scalars: dict) -> str:
    accelerator = any(tag.startswith("eval/accelerator_") for tag in scalars)
    return "transformer" if SWITCH_TAG in scalars or not accelerator else "accelerator"


def curve(scalars: dict, policy: str, metric: str):
    return trained_points(scalars, policy, f"eval/{policy}_{metric}")


def first_reach(steps, elapsed, values, threshold):
    hit = np.flatnonzero(values >= threshold)
    return (int(steps[hit[0]]), float(elapsed[hit[0]])) if len(hit) else (None, None)


def find_config(configs: dict, name: str | None) -> str | None:
    """The configuration named `name`: its full name or its exp_name (the part after the env id)."""
    return next((c for c in configs if name in (c, c.split("__")[-1])), None) if name else None


def hours(scalars: dict, step: int, wall: float) -> str:
    """Wall hours, and CPU hours where the run logs charts/cpu_time (at that step, interpolated)."""
    cpu = cpu_seconds_at(scalars, np.array([step]))
    return f"{wall / 3600:.2f} h wall, " + (f"{cpu[0] / 3600:.2f} h CPU" if cpu is not None else "no CPU-time scalar")


def share(value: float, reference: float, fmt: str) -> str:
    return f"{value / reference:.0%} of" if reference > 0 else f"{value - reference:+{fmt}} from"


def interval(lo_hi: tuple[float, float] | None, fmt: str) -> str:
    return f"95% CI [{lo_hi[0]:{fmt}}, {lo_hi[1]:{fmt}}]" if lo_hi else "no interval (1 seed)"


def handover(seed: str, s: dict, source: tuple[str, dict | None], options, fmt: str) -> bool | None:
    """Print one seed's hand-over dip; return whether it meets the stage-2 rule (None: no switch, or not decided)."""
    if SWITCH_TAG not in s or s[SWITCH_TAG][2][-1] <= 0:
        return None
    switch, metric = int(s[SWITCH_TAG][2][-1]), options.metric
    # Every eval counts here: a run started from a stage-1 checkpoint evaluates at the switch step itself.
    steps, _, vals = s[f"eval/transformer_{metric}"]
    window = (steps > switch) & (steps <= switch + options.dip_window)
    before, after = vals[steps <= switch], vals[window]
    if not (len(before) and len(after)):
        return None
    low, at, ref = after.min(), int(steps[window][after.argmin()]), before[-1]
    accel, origin = None, ""
    for scalars, name in ((s, ""), (source[1], f" (from {source[0]} seed {seed})")):
        tag = f"eval/accelerator_{metric}"
        if scalars is not None and tag in scalars and np.any(scalars[tag][0] <= switch):
            a_steps, _, a_vals = scalars[tag]
            accel, origin = (int(a_steps[a_steps <= switch][-1]), float(a_vals[a_steps <= switch][-1])), name
            break
    met = bool(low >= RULE_SHARE * ref) if ref > 0 else None
    if accel:
        accel_text = f", accelerator's last eval {accel[1]:{fmt}} at {accel[0]}{origin}"
        against_accel = f", {share(low, accel[1], fmt)} the accelerator's"
    else:
        accel_text, against_accel = ", no accelerator eval (none in this run; see --source)", ""
    rule = "met" if met else "not met" if met is not None else "not decided (switch eval not positive)"
    print(f"  seed {seed}: switch at {switch}, transformer eval {ref:{fmt}}{accel_text}; lowest transformer eval in the "
          f"next {options.dip_window} steps {low:{fmt}} at {at} ({share(low, ref, fmt)} the transformer's switch eval"
          f"{against_accel}); rule: {rule}")  # fmt: skip
    return met


def compare(finals: dict, base: str | None, paired: bool, fmt: str) -> None:
    """Each other configuration's final evals against `base`'s: per-seed differences (paired) or the means' difference."""
    if base is None:
        return
    kind = "paired, seed by seed" if paired else "unpaired, each configuration's seeds resampled on their own"
    print(f"against {base} ({kind}; final eval minus {base.split('__')[-1]}'s):")
    for config, per_seed in finals.items():
        if config == base:
            continue
        if paired:
            seeds = [seed for seed in per_seed if seed in finals[base]]
            if not seeds:
                print(f"  {config}: no seed in common")
                continue
            diffs = np.array([per_seed[seed] - finals[base][seed] for seed in seeds])
            lo_hi = bootstrap_ci(diffs) if len(diffs) > 1 else None
            listed = ", ".join(f"seed {seed}: {d:+{fmt}}" for seed, d in zip(seeds, diffs))
            text = f"{listed}; mean {diffs.mean():+{fmt}}"
        else:
            a, b = np.array(list(per_seed.values())), np.array(list(finals[base].values()))
            lo_hi = bootstrap_ci(a, b) if len(a) > 1 and len(b) > 1 else None
            text = f"{a.mean() - b.mean():+{fmt}} ({len(a)} against {len(b)} seeds)"
        print(f"  {config}: {text}, {interval(lo_hi, '+' + fmt)}: {verdict(*lo_hi) if lo_hi else 'no verdict (1 seed)'}")


def ratios(finals: dict, base: str | None) -> None:
    """Each configuration's per-seed finals as shares of `base`'s mean final, and their mean."""
    if base is None:
        return
    reference = float(np.mean(list(finals[base].values())))
    print(f"as a share of {base.split('__')[-1]}'s mean final ({reference:.4g}), seed by seed:")
    for config, per_seed in finals.items():
        shares = np.array(list(per_seed.values())) / reference
        print(
            f"  {config}: "
            + ", ".join(f"seed {seed}: {v:.3f}" for seed, v in zip(per_seed, shares))
            + f"; mean {shares.mean():.3f}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--metric", default="return", choices=["return", "success", "success_at_end"])
    parser.add_argument("--reference", help="configuration whose final mean sets the threshold (e.g. mlp_only)")
    parser.add_argument("--share", type=float, default=0.9, help="threshold as a share of the reference's final mean")
    parser.add_argument("--threshold", type=float, help="a fixed threshold instead of --reference and --share")
    parser.add_argument("--dip-window", type=int, default=10_000)
    parser.add_argument("--last", type=int, default=1, help="final: the mean of each seed's last LAST evals (default 1)")
    parser.add_argument("--paired", metavar="BASE", help="per-seed differences of every other configuration against BASE")
    parser.add_argument("--unpaired", metavar="BASE", help="difference of the final means against BASE (independent arms)")
    parser.add_argument("--ratio", metavar="BASE", help="every configuration's finals as shares of BASE's mean final")
    parser.add_argument("--source", help="configuration holding the accelerator evals of runs started from its stage1.pt "
                        "(default: the --paired BASE)")  # fmt: skip
    options = parser.parse_args()
    if options.last < 1:
        parser.error(f"--last must be at least 1 (got {options.last})")
    fmt = ".0f" if options.metric == "return" else ".2f"
    for env, configs in load(options.runs).items():
        print(f"== {env}")
        finals = {}
        source = find_config(configs, options.source or options.paired)
        for config, seeds in configs.items():
            policy = final_policy(next(iter(seeds.values())))
            values = {seed: curve(s, policy, options.metric) for seed, s in seeds.items()}
            last = {
                seed: (int(v[0][-1]), float(np.mean(v[2][-options.last :])), float(v[1][-1])) for seed, v in values.items()
            }
            finals[config] = {seed: x[1] for seed, x in last.items()}
            per_seed = ", ".join(f"seed {seed}: {v:{fmt}} at {step} ({hours(seeds[seed], step, t)})"
                                 for seed, (step, v, t) in last.items())  # fmt: skip
            x = np.array(list(finals[config].values()))
            spread = f" +- {sample_std(x):{fmt}} (sample std over seeds, ddof 1), {interval(bootstrap_ci(x), fmt)} of the mean"
            final = "final" if options.last == 1 else f"final (mean of the last {options.last} evals)"
            print(f"{config} ({policy}, {len(seeds)} seeds): {final} {x.mean():{fmt}}"
                  f"{spread if len(x) > 1 else ' (1 seed: no std, no interval)'}; {per_seed}")  # fmt: skip
            sources = configs.get(source, {}) if source != config else {}
            rule = [handover(seed, s, (source, sources.get(seed)), options, fmt) for seed, s in seeds.items()]
            decided = [r for r in rule if r is not None]
            if decided:
                every = "every seed" if sum(decided) == len(rule) else "not every seed"
                rule_text = f"lowest transformer eval in the first {options.dip_window} stage-2 steps at least"
                print(f"  stage-2 rule ({rule_text} {RULE_SHARE:.0%} of its switch eval): met on {sum(decided)} of "
                      f"{len(rule)} seeds, {every}")  # fmt: skip
        compare(finals, find_config(configs, options.paired), True, fmt)
        compare(finals, find_config(configs, options.unpaired), False, fmt)
        ratios(finals, find_config(configs, options.ratio))
        reference = find_config(configs, options.reference)
        if reference is not None or options.threshold is not None:
            if options.threshold is not None:
                threshold = options.threshold
                print(f"threshold: {threshold:{fmt}} (--threshold)")
            else:
                threshold = options.share * np.mean(list(finals[reference].values()))
                print(f"threshold: {options.share:.0%} of {reference}'s final mean = {threshold:{fmt}}")
            for config, seeds in configs.items():
                for seed, s in seeds.items():
                    policy = final_policy(s)  # the policy the run delivers: the transformer where a stage 2 ran
                    steps, elapsed, vals = curve(s, policy, options.metric)
                    step, t = first_reach(steps, elapsed, vals, threshold)
                    text = f"step {step}, {hours(s, step, t)}" if step is not None else "never"
                    print(f"  {config} seed {seed}: first {policy} eval at or above it: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
