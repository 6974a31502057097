"""The prepared GPU check: a short run of each script on CUDA, both stages, with and without --compile.

For each case it prints the SPS of each stage (the mean of the run's charts/SPS points in that stage, evaluation
excluded, as the scripts measure it), the peak GPU memory (torch.cuda.max_memory_allocated) and the wall time.
ManiSkill cases use the paper's 50 GPU envs (physx_cuda), MuJoCo cases one env. All cases together are sized to
finish in under 8 minutes on one H100; each has its own timeout, and a case that fails prints its last lines and
the check goes on.

    bash benchmarks/gpu_check.sh                     # on a machine with a GPU (what a lent device runs)
    python benchmarks/gpu_check.py --only mlp_mujoco  # one case
    python benchmarks/gpu_check.py --cpu-smoke        # the check itself, on this CPU, tiny runs (no GPU numbers)
"""

import argparse
import glob
import os
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name: (script, env flags, run length flags); every case also runs once with --compile.
CASES = {
    "mlp_mujoco": ("td3_accel_mlp.py", ["--env-id", "HalfCheetah-v4"],
                   ["--stage1-steps", "4000", "--stage2-steps", "1500", "--learning-starts", "1000"]),
    "mlp_maniskill": ("td3_accel_mlp.py", ["--env-id", "PushCube-v1", "--num-envs", "50", "--num-eval-envs", "16"],
                      ["--stage1-steps", "10000", "--stage2-steps", "5000", "--learning-starts", "2000"]),
    "lstm_pomdp": ("td3_accel_lstm_pomdp.py", ["--env-id", "HalfCheetah-v4"],
                   ["--stage1-steps", "2500", "--stage2-steps", "1000", "--learning-starts", "500"]),
    "sac_mujoco": ("sac_accel_state.py", ["--env-id", "HalfCheetah-v4"],
                   ["--stage1-steps", "3000", "--stage2-steps", "1500", "--learning-starts", "1000", "--stage2-learning-starts", "0"]),
    "sac_maniskill": ("sac_accel_state.py", ["--env-id", "PullCube-v1", "--num-envs", "50", "--num-eval-envs", "16"],
                      ["--stage1-steps", "10000", "--stage2-steps", "5000", "--learning-starts", "2000", "--stage2-learning-starts", "0"]),
    "rgb_maniskill": ("sac_accel_rgb.py", ["--env-id", "PullCube-v1", "--num-envs", "50", "--num-eval-envs", "16"],
                      ["--stage1-steps", "7500", "--stage2-steps", "2500", "--learning-starts", "2500", "--stage2-learning-starts", "0"]),
}  # fmt: skip
COMMON = [
    "--eval-frequency",
    "1000000",
    "--eval-episodes",
    "16",
    "--log-frequency",
    "500",
    "--checkpoint-frequency",
    "1000000",
]
CPU_SMOKE = {  # --cpu-smoke: the same cases, tiny, on the CPU (ManiSkill: one physx_cpu env)
    "--num-envs": "1", "--num-eval-envs": "1", "--eval-episodes": "1", "--stage1-steps": "300", "--stage2-steps": "100",
    "--learning-starts": "100", "--log-frequency": "50", "--bc-frequency": "100", "--bc-batch-size": "32",
    "--buffer-size": "1000", "--stage2-buffer-size": "500",
}  # fmt: skip
CPU_SMOKE_RGB = {"--camera-size": "32", "--cnn-features": "32"}  # lavapipe renders 64x64 frames slowly


def child(argv: list[str]) -> int:
    """Run one script's main() in this process, then print the peak GPU memory (a line the parent reads)."""
    import importlib.util

    import torch

    script, *script_argv = argv
    spec = importlib.util.spec_from_file_location(os.path.basename(script)[:-3], os.path.join(REPO, script))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    code = 0
    try:
        module.main(script_argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    peak = torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else float("nan")
    print(f"GPU_CHECK peak_mib {peak:.0f}", flush=True)
    return code


def sps_by_stage(run_dir: str) -> dict[int, float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    if "charts/SPS" not in tags or "charts/stage" not in tags:
        return {}
    stage_at = {e.step: int(e.value) for e in acc.Scalars("charts/stage")}
    by_stage: dict[int, list[float]] = {}
    for e in acc.Scalars("charts/SPS")[1:]:  # the first point includes start-up (and compilation)
        by_stage.setdefault(stage_at.get(e.step, 0), []).append(e.value)
    return {stage: sum(v) / len(v) for stage, v in by_stage.items()}


def with_overrides(flags: list[str], overrides: dict[str, str]) -> list[str]:
    flags = list(flags)
    for flag, value in overrides.items():
        if flag in flags:
            flags[flags.index(flag) + 1] = value
        else:
            flags += [flag, value]
    return flags


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", choices=list(CASES), help="run only these cases")
    parser.add_argument("--no-compile", action="store_true", help="skip the --compile runs")
    parser.add_argument("--cpu-smoke", action="store_true", help="tiny runs on the CPU: checks the check, measures nothing")
    parser.add_argument("--timeout", type=float, default=150, help="seconds per run (default 150)")
    parser.add_argument("--child", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    options = parser.parse_args(argv)
    if options.child:
        return child(options.child)

    import torch

    if not options.cpu_smoke and not torch.cuda.is_available():
        print("error: torch sees no CUDA device (use --cpu-smoke to check the check on a CPU)", file=sys.stderr)
        return 2
    device = "cpu" if options.cpu_smoke else "cuda"
    if not options.cpu_smoke:
        print(f"gpu_check: {torch.cuda.get_device_name(0)}, torch {torch.__version__}", flush=True)
    rows, failed, start = [], 0, time.time()
    for name in options.only or list(CASES):
        script, env_flags, length = CASES[name]
        for compiled in (False,) if options.no_compile else (False, True):
            flags = [*env_flags, *length, *COMMON, "--device", device, *(["--compile"] if compiled else [])]
            if options.cpu_smoke:
                flags = with_overrides(flags, {**CPU_SMOKE, **(CPU_SMOKE_RGB if script == "sac_accel_rgb.py" else {})})
            with tempfile.TemporaryDirectory(prefix="gpu-check-") as workdir:
                cmd = [sys.executable, os.path.abspath(__file__), "--child", script, *flags]
                began = time.time()
                try:
                    timeout = max(options.timeout, 600) if options.cpu_smoke else options.timeout
                    result = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True, timeout=timeout)
                    code, out = result.returncode, result.stdout + result.stderr
                except subprocess.TimeoutExpired as e:
                    code, out = (
                        "timeout",
                        (e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace"),
                    )
                wall = time.time() - began
                runs = glob.glob(os.path.join(workdir, "runs", "*"))
                sps = sps_by_stage(runs[0]) if runs else {}
            peak = next((line.split()[-1] for line in out.splitlines() if line.startswith("GPU_CHECK peak_mib")), "-")
            label = f"{name}{' --compile' if compiled else ''}"
            rows.append((label, code, sps.get(1, float("nan")), sps.get(2, float("nan")), peak, wall))
            print(f"{label:<28} exit {code!s:<7} stage-1 SPS {rows[-1][2]:8.1f}  stage-2 SPS {rows[-1][3]:8.1f}  "
                  f"peak {peak:>6} MiB  {wall:6.1f} s", flush=True)  # fmt: skip
            if code != 0:
                failed += 1
                print("\n".join("    " + line for line in out.strip().splitlines()[-12:]), flush=True)
    print(f"gpu_check: {len(rows) - failed}/{len(rows)} runs passed in {time.time() - start:.0f} s", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
