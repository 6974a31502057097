"""Learning curves of Accelerator runs from their TensorBoard logs, as in the paper's figures.

One axes per env id. For each configuration it draws the evaluation metric of both policies, the
accelerator (the MLP, stage 1 only) and the transformer, as the mean over seeds with a shaded
min-max band, and marks the stage switch with a vertical dashed line.

    python benchmarks/plot.py runs/*/ --out figures/curves.png
    python benchmarks/plot.py runs/*/ --out figures/wall.png --x wall   # the same curves against wall-clock time
    python benchmarks/plot.py runs/*/ --out figures/cpu.png --x cpu     # against the run's own CPU time

Configurations: a run directory is named `{env_id}__{exp_name}__{seed}__{unix_time}`, and a
configuration is that name without the seed and the time. Runs that differ only in the seed are
the seeds of one configuration, so give each configuration its own --exp-name (for example
`--exp-name scratch --stage1-steps 0` for the transformer trained from scratch, `--exp-name
mlp_only --stage2-steps 0` for the accelerator alone). Runs with the same configuration AND seed
(a resume from a checkpoint, or stage 2 started from a stage-1 checkpoint) are pieces of one run:
they are merged into one curve ordered by step, the later piece's value winning at a step both
logged.

Metric: `--metric auto` plots the success rate (eval/*_success, ManiSkill) for an env whose runs
log it, the return (eval/*_return) otherwise.

Seeds: the mean and the band are computed on the union of the seeds' evaluation points (steps, or
times with --x wall), restricted to the range that every seed covers, so that the mean never
silently drops a seed that has not got that far; a seed lacking a point is linearly interpolated
between its neighbours there. Seeds evaluated at the same steps are averaged exactly.

Untrained transformer: a transformer point logged in stage 1 before the run's first BC round
(`charts/bc_steps`) is not drawn, and neither is the transformer of a run with no BC round and no
switch (`--stage2-steps 0 --bc-epochs 0`): its random init says nothing. The scripts no longer log
such points; older runs did.

Stage switch: one dashed line per distinct switch step of the configuration (seeds can switch at
different steps when a switch rule is on). A switch at step 0 (stage 1 skipped) is not marked.

Wall clock (`--x wall`): time since a run's first logged scalar, from the events' wall_time; for a
run in several pieces the pieces' durations are added up, so the time between a crash and its
resume does not count. Minutes, or hours for runs longer than two hours.

CPU time (`--x cpu`): the process's cumulative CPU seconds (`charts/cpu_time`, carried over a resume), interpolated
at each evaluation's step: unlike wall time it does not stretch when a neighbour loads the machine. Older runs do
not log it: for such a run a warning says so and its wall time is used (the axis label says so too).
"""

import argparse
import glob
import os
import re
import sys
from collections import defaultdict

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

POLICIES = ("accelerator", "transformer")
SWITCH_TAG = "charts/switch_step"
CPU_TAG = "charts/cpu_time"
RUN_NAME = re.compile(r"^(?P<config>.+)__(?P<seed>-?\d+)__(?P<time>\d+)$")


class PlotError(Exception):
    """A problem with the user's input: reported as one `error:` line, no traceback."""


def has_events(path: str) -> bool:
    return bool(glob.glob(os.path.join(path, "events.out.tfevents.*")))


def find_runs(paths: list[str]) -> list[str]:
    """Run directories among `paths`: those holding event files, or (for `runs/`) their subdirectories that do."""
    runs = []
    for path in paths:
        candidates = [path] if has_events(path) else sorted(glob.glob(os.path.join(path, "*")))
        runs += [os.path.normpath(c) for c in candidates if has_events(c)]
    return sorted(set(runs))


def parse_run_name(run_dir: str) -> tuple[str, str, str]:
    """(env id, configuration, seed) of `{env}__{exp_name}__{seed}__{time}`; other names are a configuration of their own."""
    name = os.path.basename(os.path.normpath(run_dir))
    match = RUN_NAME.match(name)
    config, seed = (match["config"], match["seed"]) if match else (name, name)
    return config.split("__")[0], config, seed


def read_scalars(run_dir: str) -> dict[str, list[tuple[int, float, float]]]:
    """{tag: [(step, wall_time, value), ...]} of one run directory, in the order they were logged."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.wall_time, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def merge_pieces(pieces: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One seed's pieces (read_scalars of each run directory) as {tag: (steps, elapsed seconds, values)}.

    Pieces are taken in the order they ran, so a later piece overwrites an earlier one at a step both
    logged. Elapsed time is the sum of the earlier pieces' durations plus the time into this piece.
    """
    pieces = [p for p in pieces if p]
    pieces.sort(key=lambda p: min(w for events in p.values() for _, w, _ in events))
    merged, elapsed = defaultdict(dict), 0.0
    for piece in pieces:
        walls = [w for events in piece.values() for _, w, _ in events]
        start = min(walls)
        for tag, events in piece.items():
            for step, wall, value in events:
                merged[tag][step] = (elapsed + wall - start, value)
        elapsed += max(walls) - start
    result = {}
    for tag, by_step in merged.items():
        steps = np.array(sorted(by_step), dtype=np.int64)
        result[tag] = (steps, np.array([by_step[s][0] for s in steps]), np.array([by_step[s][1] for s in steps]))
    return result


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, mean, min, max) over the seeds' (x, y) curves, on the union of their x within the range all of them cover."""
    ordered = []
    for x, y in curves:
        # Merged curves are ordered by step; on the wall clock a dead branch of a crashed piece may not be.
        order = np.argsort(x, kind="stable")
        ordered.append((x[order], y[order]))
    curves = ordered
    lo, hi = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    ys = np.stack([np.interp(grid, x, y) for x, y in curves])
    return grid, ys.mean(axis=0), ys.min(axis=0), ys.max(axis=0)


def load(run_dirs: list[str]) -> dict[str, dict[str, dict[str, dict]]]:
    """{env: {configuration: {seed: merged scalars}}} of the given directories (see find_runs)."""
    runs = find_runs(run_dirs)
    if not runs:
        raise PlotError(f"no TensorBoard event files in {', '.join(run_dirs)} (give run directories, e.g. runs/*/)")
    pieces = defaultdict(list)
    for run_dir in runs:
        pieces[parse_run_name(run_dir)].append(read_scalars(run_dir))
    data = defaultdict(lambda: defaultdict(dict))
    for (env, config, seed), seed_pieces in sorted(pieces.items()):
        data[env][config][seed] = merge_pieces(seed_pieces)
    return data


def choose_metric(configs: dict[str, dict], metric: str) -> str:
    if metric != "auto":
        return metric
    tags = {tag for seeds in configs.values() for scalars in seeds.values() for tag in scalars}
    return "success" if any(f"eval/{p}_success" in tags for p in POLICIES) else "return"


def trained_points(scalars: dict, policy: str, tag: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The seed's (steps, elapsed, values) of `tag`, less a transformer's points before BC or a switch trained it."""
    steps, elapsed, values = scalars[tag]
    if policy != "transformer":
        return steps, elapsed, values
    bc = scalars.get("charts/bc_steps")
    switch = scalars.get(SWITCH_TAG)
    keep = np.zeros(len(steps), dtype=bool)
    if bc is not None:
        keep |= steps >= bc[0].min()  # an evaluation at a BC round's step comes after the round
    if switch is not None:
        keep |= steps > switch[0].min()
    return steps[keep], elapsed[keep], values[keep]


def cpu_seconds_at(scalars: dict, steps: np.ndarray) -> np.ndarray | None:
    """The run's cumulative CPU seconds (charts/cpu_time) at `steps`, interpolated; None for a run that does not log it."""
    if CPU_TAG not in scalars:
        return None
    at, _, seconds = scalars[CPU_TAG]
    return np.interp(np.asarray(steps, dtype=float), at.astype(float), seconds)


def x_values(scalars: dict, x: str, steps: np.ndarray, elapsed: np.ndarray) -> np.ndarray:
    """The x of points logged at `steps`: env steps, wall seconds, or CPU seconds (wall seconds where there are none)."""
    if x == "step":
        return steps.astype(float)
    cpu = cpu_seconds_at(scalars, steps) if x == "cpu" else None
    return cpu if cpu is not None else elapsed.astype(float)


def switch_marks(seeds: dict[str, dict], x: str = "step") -> list[float]:
    """x of each distinct stage switch of a configuration's seeds; a switch at step 0 (stage 1 skipped) hands nothing over."""
    marks = set()
    for scalars in seeds.values():
        if SWITCH_TAG in scalars:
            steps, elapsed, _ = scalars[SWITCH_TAG]
            marks.update(float(v) for v in x_values(scalars, x, steps, elapsed)[steps > 0])
    return sorted(marks)


def make_figure(run_dirs: list[str], x: str = "step", metric: str = "auto") -> Figure:
    """The figure of the runs in `run_dirs` (see the module docstring); raises PlotError on unusable input."""
    if not run_dirs:
        raise PlotError("no run directories given (e.g. python benchmarks/plot.py runs/*/)")
    data = load(run_dirs)
    without_cpu = 0  # runs drawn on their wall time under --x cpu

    # Collect every curve first: the wall-clock unit depends on the longest run of all.
    panels = []  # (env, metric, [(configuration, {policy: [(x, y) of each seed]}, switch marks)])
    longest = 0.0
    for env, configs in sorted(data.items()):
        env_metric = choose_metric(configs, metric)
        entries = []
        for config, seeds in sorted(configs.items()):
            if x == "cpu":
                for seed in [seed for seed, s in seeds.items() if CPU_TAG not in s]:
                    without_cpu += 1
                    print(f"warning: {config} seed {seed} has no CPU-time scalar ({CPU_TAG}; an older run): its wall time "
                          "is drawn", file=sys.stderr)  # fmt: skip
            policies = {}
            for policy in POLICIES:
                tag = f"eval/{policy}_{env_metric}"
                points = [(s, trained_points(s, policy, tag)) for s in seeds.values() if tag in s]
                curves = [(x_values(s, x, p[0], p[1]), p[2]) for s, p in points if len(p[0])]
                if curves:
                    policies[policy] = curves
                    longest = max([longest] + [cx.max() for cx, _ in curves])
            if policies:
                name = config.split("__", 1)[-1]  # the env id is the title already
                entries.append((name, policies, switch_marks(seeds, x)))
        if entries:
            panels.append((env, env_metric, entries))
    if not panels:
        wanted = "eval/*_return or eval/*_success" if metric == "auto" else f"eval/*_{metric}"
        raise PlotError(f"no {wanted} tags in the event files of {', '.join(run_dirs)}")

    scale, xlabel = 1.0, "environment steps"
    if x != "step":
        scale, unit = (3600.0, "hours") if longest > 2 * 3600 else (60.0, "minutes")
        n_runs = sum(len(seeds) for configs in data.values() for seeds in configs.values())
        if x == "wall" or without_cpu == n_runs:
            xlabel = f"wall-clock time ({unit})" + ("; no CPU-time scalar in these runs" if x == "cpu" else "")
        else:
            xlabel = f"CPU time ({unit})" + ("; wall clock for runs without it" if without_cpu else "")

    # A bare Figure on an Agg canvas, not pyplot: no display needed, and no global figures to close.
    fig = Figure(figsize=(6.4 * len(panels), 5.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)
    for ax, (env, env_metric, entries) in zip(axes[0], panels):
        n_lines = 0
        for name, policies, marks in entries:
            color = None
            for policy, curves in policies.items():
                grid, mean, lo, hi = aggregate([(cx / scale, cy) for cx, cy in curves])
                if len(grid) == 0:
                    print(f"warning: {env} {name} {policy}: the seeds' curves share no x range, not drawn", file=sys.stderr)
                    continue
                color = f"C{n_lines % 10}"
                n_lines += 1
                marker = "." if len(grid) < 30 else None  # sparse evaluations: show where they are
                ax.plot(grid, mean, color=color, marker=marker, label=f"{name}: {policy} (n={len(curves)})")
                if len(curves) > 1:
                    ax.fill_between(grid, lo, hi, color=color, alpha=0.2, linewidth=0)
            # In the colour of the configuration's last line: the transformer, the policy that takes over.
            for j, mark in enumerate(marks if color else []):
                label = f"{name}: switch" if j == 0 else "_switch"  # one legend entry per configuration
                ax.axvline(mark / scale, color=color, linestyle="--", linewidth=1, alpha=0.8, label=label)
        ax.set_title(env)
        ax.set_xlabel(xlabel)
        ax.set_xlim(left=0)
        ax.set_ylabel("eval success rate" if env_metric == "success" else "eval return")
        if env_metric == "success":
            ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        # Below the axes: inside, a legend that grows with the configurations would hide the curves.
        ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=2, frameon=False)
    return fig


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="*", help="run directories (runs/*/), or a folder of them (runs/)")
    parser.add_argument("--out", default="figures/curves.png", help="image to write; the extension picks the format")
    parser.add_argument("--x", choices=["step", "wall", "cpu"], default="step",
                        help="x axis: env steps, wall-clock time, or the run's CPU time (charts/cpu_time)")  # fmt: skip
    parser.add_argument(
        "--metric",
        choices=["auto", "return", "success"],
        default="auto",
        help="auto: success rate where the runs log it (ManiSkill), else return",
    )
    args = parser.parse_args(argv)
    try:
        fig = make_figure(args.run_dirs, x=args.x, metric=args.metric)
    except PlotError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=150)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
