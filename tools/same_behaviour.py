"""Same behaviour: a fixed short seeded run of each script, its TensorBoard scalars written to a JSON file,
and two such files compared. A change that should not change what a script computes (a restructure) keeps
every scalar but the timing ones (SPS) identical.

Each script runs both stages; td3_accel_mlp.py and sac_accel_state.py also start stage 2 a second time from
the first run's stage-1 checkpoint (a resume at the switch), which must repeat the first run's stage 2.

    python tools/same_behaviour.py record before.json          # run every case (about 3 minutes)
    python tools/same_behaviour.py record after.json --cases mlp lstm
    python tools/same_behaviour.py compare before.json after.json
    python tools/same_behaviour.py compare before.json after.json --rtol 1e-3   # the same up to float rounding
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_TRANSFORMER = "--d-model 32 --d-ff 64 --hidden-dim 32 --context-len 3"
SHORT = (
    "--learning-starts 200 --bc-frequency 200 --bc-epochs 2 --bc-batch-size 64 --batch-size 64 --stage2-batch-size 64 "
    "--eval-frequency 200 --eval-episodes 2 --dense-eval-steps 0 --log-frequency 100 --seed 7"
)
CASES = {
    "mlp": (
        "td3_accel_mlp.py",
        f"--env-id Pendulum-v1 --stage1-steps 600 --stage2-steps 400 --num-eval-envs 2 "
        f"--buffer-size 1000 --stage2-buffer-size 500 {TINY_TRANSFORMER} {SHORT}",
        True,
    ),
    "lstm": (
        "td3_accel_lstm_pomdp.py",
        f"--env-id Pendulum-v1 --obs-indices 0,1 --stage1-steps 600 --stage2-steps 400 "
        f"--num-eval-envs 2 --buffer-size 1000 --stage2-buffer-size 500 --lstm-layers 1 {TINY_TRANSFORMER} {SHORT}",
        False,
    ),
    "sac_state": (
        "sac_accel_state.py",
        f"--env-id Pendulum-v1 --stage1-steps 600 --stage2-steps 400 --num-eval-envs 2 "
        f"--buffer-size 1000 --stage2-buffer-size 500 {TINY_TRANSFORMER} {SHORT}",
        True,
    ),
    "rgb": (
        "sac_accel_rgb.py",
        "--env-id PullCube-v1 --stage1-steps 120 --stage2-steps 60 --learning-starts 40 "
        "--bc-frequency 40 --bc-epochs 1 --bc-batch-size 16 --batch-size 16 --stage2-batch-size 16 "
        "--eval-frequency 60 --eval-episodes 1 --dense-eval-steps 0 --log-frequency 20 --buffer-size 200 "
        "--stage2-buffer-size 100 --camera-size 32 --d-model 32 --d-ff 64 --seed 7",
        False,
    ),
}
TIMING_TAGS = ("charts/SPS", "charts/cpu_time")


def scalars(run_dir: str) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"] if t not in TIMING_TAGS}


def run(script: str, flags: str, cwd: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(
        [sys.executable, os.path.join(REPO, script), *flags.split()], cwd=cwd, env=env, check=True, stdout=subprocess.DEVNULL
    )
    newest = max(glob.glob(os.path.join(cwd, "runs", "*")), key=os.path.getmtime)
    return newest


def record(path: str, cases: list[str]) -> None:
    out = {}
    for name in cases:
        script, flags, resume = CASES[name]
        with tempfile.TemporaryDirectory() as cwd:
            first = run(script, flags, cwd)
            out[name] = scalars(first)
            if resume:
                stage1 = os.path.join(first, "checkpoints", "stage1.pt")
                out[f"{name}_from_stage1"] = scalars(run(script, f"--checkpoint {stage1}", cwd))
        print(f"{name}: {sum(len(v) for v in out[name].values())} scalars", flush=True)
    with open(path, "w") as f:
        json.dump(out, f)


def compare(a_path: str, b_path: str, rtol: float | None = None) -> int:
    a, b = json.load(open(a_path)), json.load(open(b_path))
    bad = 0
    for case in sorted(set(a) | set(b)):
        if case not in a or case not in b:
            print(f"{case}: only in {'the first' if case in a else 'the second'} file")
            bad += 1
            continue
        tags = set(a[case]) | set(b[case])
        differ = sorted(t for t in tags if a[case].get(t) != b[case].get(t))
        n = sum(len(v) for v in a[case].values())
        print(f"{case}: {n} scalars in {len(tags)} tags, " + (f"DIFFER in {differ}" if differ else "identical"))
        if differ and rtol is not None:  # a change meant to compute the same up to float rounding
            worst = max(relative_gap(a[case].get(t), b[case].get(t)) for t in differ)
            print(f"  largest relative difference {worst:.2e} (rtol {rtol:g}): " + ("close" if worst <= rtol else "NOT close"))
            differ = [] if worst <= rtol else differ
        bad += bool(differ)
    return 1 if bad else 0


def relative_gap(a: list | None, b: list | None) -> float:
    """max |x - y| / max(|x|, |y|, 1e-8) over two tags' (step, value) lists; inf if their steps differ."""
    if a is None or b is None or [s for s, _ in a] != [s for s, _ in b]:
        return float("inf")
    return max((abs(x - y) / max(abs(x), abs(y), 1e-8) for (_, x), (_, y) in zip(a, b)), default=0.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("path")
    rec.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    cmp = sub.add_parser("compare")
    cmp.add_argument("a")
    cmp.add_argument("b")
    cmp.add_argument("--rtol", type=float, help="accept scalars that differ by at most this relative amount")
    options = parser.parse_args()
    if options.command == "record":
        record(options.path, options.cases)
        return 0
    return compare(options.a, options.b, options.rtol)


if __name__ == "__main__":
    sys.exit(main())
