"""The command line: settings resolved from the flags, the checkpoint and the env family; the start lines; --help;
bad input as one line on stderr with exit code 2.
"""

import glob
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO, run_script
from tests.helpers import HIDE_SYSTEM_LIBVULKAN


def test_the_start_line_names_a_baseline_instead_of_its_unused_settings(script):
    two_stage = script.plan_line(script.Args(stage1_steps=100, stage2_steps=50, stage2_carry_transitions=7))
    assert "stage 1: 100 steps, BC" in two_stage and "stage 2: 50 steps" in two_stage
    assert "carries up to 7 stage-1 transitions" in two_stage
    alone = script.plan_line(script.Args(stage1_steps=100, stage2_steps=0, bc_epochs=0, stage2_carry_transitions=7))
    assert alone == "stage 1: 100 steps, no BC; stage 2: none (the accelerator alone)"
    scratch = script.plan_line(script.Args(stage1_steps=0, stage2_steps=50, stage2_carry_transitions=7))
    assert scratch.startswith("stage 1: none (the transformer learns from scratch); stage 2: 50 steps")
    assert "carries" not in scratch
    # Each says the actor learning rate it trains at: the pretrained transformer's, or learning_rate from scratch.
    args = dict(learning_rate=1e-3, stage2_actor_lr=2e-5, stage2_carry_transitions=7)
    assert "actor lr 2e-05" in script.plan_line(script.Args(stage1_steps=100, stage2_steps=50, **args))
    assert "actor lr 0.001" in script.plan_line(script.Args(stage1_steps=0, stage2_steps=50, **args))


def test_resolve_args_takes_checkpoint_settings_and_refuses_conflicts(script):
    from dataclasses import asdict

    saved = asdict(script.Args(context_len=5, d_model=64, learning_rate=1e-3, stage1_steps=10))
    args, _, _ = script.resolve_args(script.Args(), set(), saved, cuda=False)
    assert args.context_len == 5 and args.d_model == 64 and args.learning_rate == 1e-3
    assert args.stage1_steps == 10  # run length from the checkpoint too, unless given
    args, _, _ = script.resolve_args(script.Args(stage1_steps=99), {"stage1_steps"}, saved, cuda=False)
    assert args.stage1_steps == 99
    args, _, _ = script.resolve_args(script.Args(device="cpu"), {"device"}, {**saved, "device": "cuda"}, cuda=False)
    assert args.device == "cpu"  # machine settings always from the command line
    args, _, _ = script.resolve_args(script.Args(stage2_actor_lr=1e-5), {"stage2_actor_lr"}, saved, cuda=False)
    assert args.stage2_actor_lr == 1e-5
    with pytest.raises(script.UsageError, match="context-len 3 conflicts"):
        script.resolve_args(script.Args(context_len=3), {"context_len"}, saved, cuda=False)
    with pytest.raises(script.UsageError, match="env-id"):
        script.resolve_args(script.Args(env_id="Hopper-v4"), {"env_id"}, saved, cuda=False)


def test_parse_args_names_the_fields_the_command_line_gives(script):
    args, given = script.parse_args(["--env-id", "X", "--context_len=4", "--no-capture-video", "--seed", "3"])
    assert given == {"env_id", "context_len", "capture_video", "seed"} and (args.context_len, args.capture_video) == (4, False)


def test_parse_args_folds_tyro_errors_into_one_line(script):
    with pytest.raises(script.UsageError, match=r"^Error parsing --seed: invalid literal for int\(\)"):
        script.parse_args(["--seed", "abc"])
    with pytest.raises(script.UsageError, match="invalid choice 'gpu' for argument '--device'"):
        script.parse_args(["--device", "gpu"])
    with pytest.raises(script.UsageError, match="Unrecognized options: --no-such-flag"):
        script.parse_args(["--no-such-flag", "1"])
    assert script.parse_args(["--seed", "3"])[0].seed == 3


@pytest.mark.slow
def test_quiet_start_own_lines_first(script, spec, tmp_path):
    argv = [sys.executable, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"), "--env-id", spec["mujoco_env"],
            "--stage1-steps", "10", "--stage2-steps", "0", *spec["tiny"]]  # fmt: skip
    result = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"{script.SCRIPT_NAME}: {spec['mujoco_env']}")
    assert result.stdout.count("settotalmass") + result.stderr.count("settotalmass") <= 1
    assert not os.path.exists(tmp_path / "MUJOCO_LOG.TXT")


@pytest.mark.slow
def test_help_describes_the_run(script, capsys):
    with pytest.raises(SystemExit) as e:
        script.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "Examples" in out and "{auto,cpu,cuda}" in out
    if any(script.FAMILY_DEFAULTS.values()):  # the LSTM script runs one family: its defaults do not depend on it
        assert "default depends on the env family" in out
        for family, defaults in script.FAMILY_DEFAULTS.items():  # generated from the table the run applies
            assert f"{family}: " + ", ".join(f"{k}={v}" for k, v in defaults.items()) + "." in out


@pytest.mark.slow
@pytest.mark.parametrize("argv, message", [
    (["--env-id", "NoSuchEnv-v9"], "unknown env id"),
    (["--env-id", "CartPole-v1"], "continuous"),
    (["--context-len", "0"], "--context-len must be > 0"),
    (["--batch-size", "1000", "--buffer-size", "100"], "can ever hold"),
    (["--stage2-batch-size", "512", "--stage2-buffer-size", "100"], "can ever hold"),
    (["--bc-frequency", "-5"], "--bc-frequency must be > 0"),
    (["--stage1-steps", "-1"], "--stage1-steps must be >= 0"),
    (["--learning-rate", "0"], "--learning-rate must be > 0"),
    (["--d-model", "33"], "divisible"),
    (["--checkpoint", "nowhere.pt"], "checkpoint not found"),
    (["--stage1-steps", "0", "--stage2-steps", "0"], "nothing to run"),
    (["--seed", "abc"], "Error parsing --seed"),
    (["--device", "gpu"], "invalid choice"),
])  # fmt: skip
def test_bad_input_one_line_exit_2(argv, message, script, tmp_path, monkeypatch, capsys):
    code, _ = run_script(script, argv, tmp_path, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


@pytest.mark.slow
@pytest.mark.parametrize("hide_libvulkan", [False, True])
def test_bad_input_from_the_real_command_line(hide_libvulkan, script, tmp_path):
    """One line whatever is installed: also where SAPIEN finds no system libvulkan (it then warns on import)."""
    path = os.path.join(REPO, f"{script.SCRIPT_NAME}.py")
    prefix = [sys.executable, "-c", HIDE_SYSTEM_LIBVULKAN] if hide_libvulkan else [sys.executable]
    result = subprocess.run([*prefix, path, "--env-id", "NoSuchEnv-v9"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: unknown env id 'NoSuchEnv-v9'"]


@pytest.mark.slow
def test_maniskill_without_vulkan_ends_with_one_line_naming_the_fix(script, spec, tmp_path):
    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json", "VK_DRIVER_FILES": "/nonexistent/icd.json"}
    result = subprocess.run([sys.executable, "-c", HIDE_SYSTEM_LIBVULKAN, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"),
                             "--env-id", spec["maniskill_env"]], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300, env=env)  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr  # SAPIEN's own log lines may come first
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ManiSkill needs a Vulkan device") and "mesa-vulkan-drivers" in last, result.stderr
    assert not glob.glob(os.path.join(tmp_path, "runs", "*"))  # nothing left behind
