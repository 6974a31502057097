"""Tiny end-to-end runs with real gradient updates in both stages, and the CLI's error paths."""

import glob
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from tests.conftest import REPO, run_script, scalars

SMALL_NETS = ["--d-model", "32", "--d-ff", "64", "--hidden-dim", "64"]
TINY = SMALL_NETS + [
    "--learning-starts", "100", "--batch-size", "32", "--stage2-batch-size", "32", "--bc-frequency", "100",
    "--bc-batch-size", "32", "--bc-epochs", "2", "--eval-frequency", "100000", "--eval-episodes", "1",
    "--num-eval-envs", "1", "--log-frequency", "50", "--dense-eval-steps", "0",
]


def steps_of(tags, tag):
    return [s for s, _ in tags.get(tag, [])]


def checkpoint(run_dir, name):
    return torch.load(os.path.join(run_dir, "checkpoints", f"{name}.pt"), weights_only=True)


def params_differ(a, b):
    return any(not torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def cheetah(tmp_path_factory):
    """One tiny HalfCheetah-v4 run through both stages, shared by several tests."""
    import td3_accel_mlp

    tmp = tmp_path_factory.mktemp("cheetah")
    mp = pytest.MonkeyPatch()
    try:
        code, run_dir = run_script(td3_accel_mlp, ["--env-id", "HalfCheetah-v4", "--stage1-steps", "400",
                                                   "--stage2-steps", "200", *TINY], tmp, mp)
    finally:
        mp.undo()
    assert code == 0
    return run_dir


def test_halfcheetah_runs_both_stages_with_updates(cheetah):
    tags = scalars(cheetah)
    qf = steps_of(tags, "losses/qf_loss")
    actor = steps_of(tags, "losses/actor_loss")
    assert any(s <= 400 for s in qf) and any(s > 400 for s in qf)
    assert any(s <= 400 for s in actor) and any(s > 400 for s in actor)
    assert len(steps_of(tags, "losses/bc_loss")) == 3  # BC rounds at 200, 300, 400 (T filled from step 100)
    assert steps_of(tags, "losses/bc_loss_fresh") == steps_of(tags, "losses/bc_loss")
    assert steps_of(tags, "eval/accelerator_return") == [400]
    assert steps_of(tags, "eval/transformer_return") == [400, 600]  # at the switch and at the end
    assert {v for _, v in tags["charts/stage"]} == {1.0, 2.0}
    assert all(s <= 400 for s in steps_of(tags, "losses/bc_loss"))
    stage1, final = checkpoint(cheetah, "stage1"), checkpoint(cheetah, "final")
    assert stage1["run"]["stage"] == 1 and stage1["run"]["bc_steps"] == 3 * 2 * 4
    assert final["run"]["stage"] == 2 and final["run"]["switch_step"] == 400 and final["run"]["global_step"] == 600
    # stage 2 moved the transformer and the inherited critics
    assert params_differ(stage1["learner"]["transformer"], final["learner"]["transformer"])
    assert params_differ(stage1["learner"]["qf1"], final["learner"]["qf1"])
    assert "actor" in stage1["learner"] and "actor" not in final["learner"]


def test_stage2_from_a_stage1_checkpoint(cheetah, tmp_path, monkeypatch, capsys):
    import td3_accel_mlp

    ck = os.path.join(cheetah, "checkpoints", "stage1.pt")
    code, run_dir = run_script(td3_accel_mlp, ["--checkpoint", ck, "--stage2-steps", "100"], tmp_path, monkeypatch)
    assert code == 0
    out = capsys.readouterr().out
    assert "stage 2 started from a stage-1 checkpoint" in out
    final = checkpoint(run_dir, "final")
    assert final["args"]["d_model"] == 32 and final["args"]["env_id"] == "HalfCheetah-v4"  # from the checkpoint
    assert final["run"]["switch_step"] == 400 and final["run"]["global_step"] == 500
    tags = scalars(run_dir)
    assert steps_of(tags, "eval/transformer_return") == [400, 500]
    assert any(s > 400 for s in steps_of(tags, "losses/actor_loss"))
    stage1 = checkpoint(cheetah, "stage1")
    assert params_differ(stage1["learner"]["transformer"], final["learner"]["transformer"])


def test_checkpoint_with_conflicting_architecture_is_refused(cheetah, tmp_path, monkeypatch, capsys):
    import td3_accel_mlp

    ck = os.path.join(cheetah, "checkpoints", "stage1.pt")
    code, _ = run_script(td3_accel_mlp, ["--checkpoint", ck, "--context-len", "5"], tmp_path, monkeypatch)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "conflicts with the checkpoint" in err[0]
    code, _ = run_script(td3_accel_mlp, ["--checkpoint", ck, "--env-id", "Hopper-v4"], tmp_path, monkeypatch)
    assert code == 2


def test_pushcube_state_cpu_both_stages(maniskill_ok, tmp_path, monkeypatch, capsys):
    import td3_accel_mlp

    code, run_dir = run_script(td3_accel_mlp, [
        "--env-id", "PushCube-v1", "--stage1-steps", "300", "--stage2-steps", "150", "--buffer-size", "1000",
        "--stage2-buffer-size", "500", *TINY, "--batch-size", "64"], tmp_path, monkeypatch)
    assert code == 0
    assert "env-family defaults" in capsys.readouterr().out
    final = checkpoint(run_dir, "final")
    assert final["args"]["gamma"] == 0.8 and final["args"]["tau"] == 0.01 and final["args"]["num_envs"] == 1
    tags = scalars(run_dir)
    assert steps_of(tags, "eval/accelerator_success") == [300]
    assert steps_of(tags, "eval/transformer_success") == [300, 450]
    assert "eval/transformer_success_at_end" in tags
    assert any(s > 300 for s in steps_of(tags, "losses/actor_loss"))
    assert len(steps_of(tags, "charts/episodic_return")) == 450 // 50  # fixed 50-step episodes
    stage1 = checkpoint(run_dir, "stage1")
    assert params_differ(stage1["learner"]["transformer"], final["learner"]["transformer"])


def test_transformer_from_scratch_baseline(tmp_path, monkeypatch):
    import td3_accel_mlp

    code, run_dir = run_script(td3_accel_mlp, ["--env-id", "Pendulum-v1", "--stage1-steps", "0",
                                               "--stage2-steps", "400", *TINY], tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert {v for _, v in tags["charts/stage"]} == {2.0}
    assert "eval/accelerator_return" not in tags and "losses/bc_loss" not in tags
    assert min(steps_of(tags, "losses/actor_loss")) > 100  # random warm-up first
    final = checkpoint(run_dir, "final")
    assert final["run"]["switch_step"] == 0 and "actor" not in final["learner"]
    # a random transformer trains at the TD3 learning_rate, not at the hand-over's stage2_actor_lr
    lr = final["learner"]["transformer_optimizer"]["param_groups"][0]["lr"]
    assert lr == final["args"]["learning_rate"] != final["args"]["stage2_actor_lr"]


def test_stage2_actor_lr_applies_after_a_hand_over(cheetah):
    final = checkpoint(cheetah, "final")
    assert final["learner"]["transformer_optimizer"]["param_groups"][0]["lr"] == final["args"]["stage2_actor_lr"]


def test_accelerator_alone_baseline(tmp_path, monkeypatch):
    import td3_accel_mlp

    code, run_dir = run_script(td3_accel_mlp, ["--env-id", "Pendulum-v1", "--stage1-steps", "300",
                                               "--stage2-steps", "0", *TINY], tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert {v for _, v in tags["charts/stage"]} == {1.0}
    final = checkpoint(run_dir, "final")
    assert final["run"]["stage"] == 1 and final["run"]["stage1_done"]


def test_same_seed_same_logged_numbers(tmp_path, monkeypatch):
    import td3_accel_mlp

    argv = ["--env-id", "Pendulum-v1", "--stage1-steps", "300", "--stage2-steps", "200", "--seed", "7", *TINY]
    runs = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(td3_accel_mlp, argv, tmp_path / name, monkeypatch)
        assert code == 0
        runs.append({k: v for k, v in scalars(run_dir).items() if k != "charts/SPS"})
    assert runs[0].keys() == runs[1].keys() and "losses/qf_loss" in runs[0]
    assert runs[0] == runs[1]
    # a different seed gives different numbers (the comparison above can fail)
    (tmp_path / "c").mkdir()
    _, run_dir = run_script(td3_accel_mlp, argv[:-len(TINY) - 1] + ["8", *TINY], tmp_path / "c", monkeypatch)
    assert scalars(run_dir)["losses/qf_loss"] != runs[0]["losses/qf_loss"]


@pytest.mark.parametrize("seed", ["1", "2"])
def test_non_finite_loss_stops_the_run(seed, tmp_path, monkeypatch, capsys):
    """Rewards turn NaN after env step 300; the first update whose critic loss is NaN must
    be the last update of the run (no training on NaN), whenever the sampling first hits one."""
    import td3_accel_mlp

    finite = []
    original = td3_accel_mlp.td3_critic_update

    def spy(*args, **kwargs):
        qf_loss, qf1_values = original(*args, **kwargs)
        finite.append(bool(torch.isfinite(qf_loss)))
        return qf_loss, qf1_values

    monkeypatch.setattr(td3_accel_mlp, "td3_critic_update", spy)
    code, run_dir = run_script(td3_accel_mlp, ["--env-id", "tests.envs:NanReward-v0", "--stage1-steps", "1000",
                                               "--stage2-steps", "0", "--seed", seed, *TINY], tmp_path, monkeypatch)
    assert code == 1
    err = capsys.readouterr().err
    assert "non-finite qf_loss" in err
    assert finite.count(False) == 1 and finite[-1] is False  # stopped right after the first NaN loss
    step = int(err.split("by step ")[1].split(";")[0])
    assert 300 < step < 1000
    assert not glob.glob(os.path.join(run_dir, "checkpoints", "*.pt"))


def test_sigterm_saves_checkpoint_and_resume_continues(tmp_path):
    cmd = [sys.executable, os.path.join(REPO, "td3_accel_mlp.py"), "--env-id", "Pendulum-v1",
           "--stage1-steps", "100000", "--stage2-steps", "0", *TINY, "--eval-frequency", "200"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 240
    for line in proc.stdout:
        if line.startswith("step") and "stage 1" in line and int(line.split()[1]) >= 400:
            break
        assert time.time() < deadline, "run never reached step 400"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "resume with: python td3_accel_mlp.py --checkpoint" in err
    path = err.split("--checkpoint ")[1].split()[0]
    saved = torch.load(os.path.join(tmp_path, path), weights_only=True)
    step = saved["run"]["global_step"]
    assert step >= 400 and saved["run"]["stage"] == 1
    # resume: the run continues from the saved step into stage 2
    resume = subprocess.run([sys.executable, os.path.join(REPO, "td3_accel_mlp.py"), "--checkpoint", path,
                             "--stage1-steps", str(step + 100), "--stage2-steps", "100"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert resume.returncode == 0, resume.stderr
    assert f"resumed from {path} at step {step}" in resume.stdout
    assert "checkpoint has no replay buffer" in resume.stdout
    assert f"== stage 2 at step {step + 100}" in resume.stdout


def test_save_buffers_round_trip(tmp_path, monkeypatch, capsys):
    import td3_accel_mlp

    code, run_dir = run_script(td3_accel_mlp, ["--env-id", "Pendulum-v1", "--stage1-steps", "300",
                                               "--stage2-steps", "0", "--save-buffers", *TINY], tmp_path, monkeypatch)
    assert code == 0
    assert "with replay buffer" in capsys.readouterr().out
    final = checkpoint(run_dir, "final")
    assert final["buffers"]["replay"]["size"] == 300


# ---------------------------------------------------------------------------------------
# Bad input: one line on stderr, exit code 2, no traceback
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--env-id", "NoSuchEnv-v9"], "unknown env id"),
    (["--env-id", "CartPole-v1"], "continuous"),
    (["--context-len", "0"], "--context-len must be > 0"),
    (["--batch-size", "1000", "--buffer-size", "100"], "can ever hold"),
    (["--stage2-batch-size", "512", "--stage2-buffer-size", "100"], "can ever hold"),
    (["--bc-frequency", "-5"], "--bc-frequency must be > 0"),
    (["--stage1-steps", "-1"], "--stage1-steps must be >= 0"),
    (["--d-model", "33"], "divisible"),
    (["--checkpoint", "nowhere.pt"], "checkpoint not found"),
    (["--stage1-steps", "0", "--stage2-steps", "0"], "nothing to run"),
])
def test_bad_input_one_line_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    import td3_accel_mlp

    code, _ = run_script(td3_accel_mlp, argv, tmp_path, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_bad_input_from_the_real_command_line(tmp_path):
    result = subprocess.run([sys.executable, os.path.join(REPO, "td3_accel_mlp.py"), "--env-id", "NoSuchEnv-v9"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == ["error: unknown env id 'NoSuchEnv-v9'"]


def test_maniskill_without_vulkan_names_the_fix(tmp_path):
    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json", "VK_DRIVER_FILES": "/nonexistent/icd.json"}
    result = subprocess.run([sys.executable, os.path.join(REPO, "td3_accel_mlp.py"), "--env-id", "PushCube-v1"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "Vulkan" in errors[0] and "mesa-vulkan-drivers" in errors[0]


def check_counter_windows(windows, next_obs=None):
    """Windows of CounterEnv observations: one episode, consecutive steps, left padding only."""
    for b, w in enumerate(windows):
        episodes, steps = w[:, 0], w[:, 1]
        assert (episodes == episodes[-1]).all(), f"window crosses episodes: {w.tolist()}"
        diffs = steps[1:] - steps[:-1]
        assert ((diffs == 0) | (diffs == 1)).all(), w.tolist()
        padded = int((diffs == 0).sum())
        assert (diffs[:padded] == 0).all() and (diffs[padded:] == 1).all(), f"padding not on the left: {w.tolist()}"
        if next_obs is not None:  # o_{t+1} is the same episode's next (or final) obs, never the reset obs
            assert next_obs[b, 0] == episodes[-1] and next_obs[b, 1] == steps[-1] + 1


def test_windows_in_a_real_run_never_cross_episodes(tmp_path, monkeypatch):
    """Spy on T (stage 1) and on stage-2 minibatches of a run with 5/7-step episodes and a
    50-slot stage-2 buffer, so that episode ends, terminations and the ring wrap all occur."""
    import td3_accel_mlp

    seen = {"T": 0, "replay": 0}
    original_bc_round, original_sample = td3_accel_mlp.bc_round, td3_accel_mlp.ReplayBuffer.sample

    def spy_bc_round(learner, trajectories, args, monitor):
        windows = trajectories.windows[:trajectories.size]
        check_counter_windows(windows)
        assert (windows[:, -1, 1] == 0).any() and (windows[:, -1, 1] >= 2).any()
        seen["T"] += len(windows)
        return original_bc_round(learner, trajectories, args, monitor)

    def spy_sample(self, batch_size, context_len):
        batch = original_sample(self, batch_size, context_len)
        if context_len > 1:
            check_counter_windows(batch.windows, batch.next_obs)
            assert torch.equal(batch.next_windows[:, -1], batch.next_obs)
            seen["replay"] += batch_size
        return batch

    monkeypatch.setattr(td3_accel_mlp, "bc_round", spy_bc_round)
    monkeypatch.setattr(td3_accel_mlp.ReplayBuffer, "sample", spy_sample)
    code, _ = run_script(td3_accel_mlp, ["--env-id", "tests.envs:Counter-v0", "--stage1-steps", "300",
                                         "--stage2-steps", "200", "--stage2-buffer-size", "50", *TINY,
                                         "--context-len", "4"], tmp_path, monkeypatch)
    assert code == 0
    assert seen["T"] == 200 and seen["replay"] > 0


def test_ascent_and_bc_state_noise(tmp_path, monkeypatch):
    import td3_accel_mlp

    code, run_dir = run_script(td3_accel_mlp, ["--env-id", "Pendulum-v1", "--stage1-steps", "300", "--stage2-steps",
                                               "0", "--ascent", "--bc-state-noise", "0.05", *TINY], tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert len(steps_of(tags, "losses/ascent_loss")) == 2 and len(steps_of(tags, "losses/bc_loss")) == 2
    final = checkpoint(run_dir, "final")
    assert "ascent_optimizer" in final["learner"]
