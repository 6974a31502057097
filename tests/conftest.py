"""Shared fixtures: the scripts imported as modules, tiny-run helpers, TensorBoard readers."""

import glob
import importlib
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

# Every script of the project; the shared-mechanism tests run on each.
SCRIPTS = ["td3_accel_mlp"]


@pytest.fixture(params=SCRIPTS)
def script(request):
    return importlib.import_module(request.param)


def vulkan_problem():
    """None if SAPIEN can create a render system here, else the reason."""
    probe = "import sapien; sapien.render.RenderSystem()"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    if result.returncode == 0:
        return None
    lines = [line for line in (result.stderr or "").splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {result.returncode}"


_VULKAN = {}


@pytest.fixture
def maniskill_ok():
    """Skip ManiSkill tests loudly without Vulkan; CI sets ACCEL_REQUIRE_MANISKILL=1 to fail instead."""
    if "problem" not in _VULKAN:
        _VULKAN["problem"] = vulkan_problem()
    problem = _VULKAN["problem"]
    if problem is not None:
        message = (f"NO VULKAN DEVICE: ManiSkill test not run ({problem}). Install Mesa lavapipe >= 24.3 "
                   "(see README, 'ManiSkill without a GPU').")
        if os.environ.get("ACCEL_REQUIRE_MANISKILL") == "1":
            pytest.fail(message)
        pytest.skip(message)


def run_script(module, argv, tmp_path, monkeypatch):
    """Run a script's main() in-process inside tmp_path; returns (exit code, run dir or None)."""
    monkeypatch.chdir(tmp_path)
    before = set(glob.glob(os.path.join(tmp_path, "runs", "*")))
    code = 0
    try:
        module.main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    new = sorted(set(glob.glob(os.path.join(tmp_path, "runs", "*"))) - before)
    return code, (new[-1] if new else None)


def scalars(run_dir):
    """{tag: [(step, value), ...]} from a run directory's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
