"""Tiny end-to-end runs with real gradient updates in both stages, resume and signals, and the CLI's error paths.

Every test runs on every script of conftest.SCRIPTS; each asserts the effect of the mechanism it names.
"""

import glob
import importlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch

from tests.conftest import (
    REPO,
    SCRIPTS,
    Capture,
    assert_state_equal,
    learner_snapshot,
    load_checkpoint_file,
    run_script,
    scalars,
    steps_of,
)


pytestmark = pytest.mark.slow


def params_differ(a, b):
    return any(not torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------------------
# Both stages on the script's MuJoCo env, with the hand-over and every soft update checked
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=list(SCRIPTS))
def mujoco_run(request, tmp_path_factory):
    """One tiny run through both stages; records the session at the hand-over and every soft update."""
    module = importlib.import_module(request.param)
    spec = SCRIPTS[request.param]
    if spec["mujoco_env"] is None:
        pytest.skip(f"{request.param}: no MuJoCo env; tests/test_rgb.py runs its both-stage checks on ManiSkill")
    tmp = tmp_path_factory.mktemp(request.param)
    mp = pytest.MonkeyPatch()
    learners, soft_updates = [], []
    try:
        stage2_entry = Capture(mp, module, "run_stage2", learner_snapshot)
        Capture(mp, module, "run_stage1", lambda s: learners.append(s.learner))
        original = module.soft_update

        def checked_soft_update(target, online, tau):
            expected = [t + tau * (o - t) for t, o in zip(target, online)]
            original(target, online, tau)
            exact = all(torch.allclose(t, e, rtol=0, atol=1e-6) for t, e in zip(target, expected))
            names = [n for n, v in vars(learners[0]).items() if v is target]
            soft_updates.append((names[0] if names else "?", exact))

        mp.setattr(module, "soft_update", checked_soft_update)
        argv = ["--env-id", spec["mujoco_env"], "--stage1-steps", "400", "--stage2-steps", "200", *spec["tiny"]]
        code, run_dir = run_script(module, argv, tmp, mp)
    finally:
        mp.undo()
    assert code == 0
    return dict(module=module, run_dir=run_dir, stage2_entry=stage2_entry.calls, soft_updates=soft_updates)


def test_mujoco_runs_both_stages_with_updates(mujoco_run):
    run_dir = mujoco_run["run_dir"]
    tags = scalars(run_dir)
    qf, actor = steps_of(tags, "losses/qf_loss"), steps_of(tags, "losses/actor_loss")
    assert any(s <= 400 for s in qf) and any(s > 400 for s in qf)
    assert any(s <= 400 for s in actor) and any(s > 400 for s in actor)
    assert len(steps_of(tags, "losses/bc_loss")) == 3  # BC rounds at 200, 300, 400 (T filled from step 100)
    assert steps_of(tags, "losses/bc_loss_fresh") == steps_of(tags, "losses/bc_loss")
    assert steps_of(tags, "eval/accelerator_return") == [400]
    assert steps_of(tags, "eval/transformer_return") == [400, 600]  # at the switch and at the end
    assert {v for _, v in tags["charts/stage"]} == {1.0, 2.0}
    stage1, final = load_checkpoint_file(run_dir, "stage1"), load_checkpoint_file(run_dir, "final")
    assert stage1["run"]["stage"] == 1 and stage1["run"]["bc_steps"] == 3 * 2 * 4
    assert final["run"]["stage"] == 2 and final["run"]["switch_step"] == 400 and final["run"]["global_step"] == 600
    assert params_differ(stage1["learner"]["transformer"], final["learner"]["transformer"])
    assert params_differ(stage1["learner"]["qf1"], final["learner"]["qf1"])
    assert "actor" in stage1["learner"] and "actor" not in final["learner"]


def test_real_switch_keeps_critics_their_targets_and_adam_state(mujoco_run):
    """stage1.pt is written just before the hand-over: stage 2 must start from exactly those critics."""
    (entry,) = mujoco_run["stage2_entry"]
    stage1 = load_checkpoint_file(mujoco_run["run_dir"], "stage1")
    assert len(stage1["learner"]["q_optimizer"]["state"]) > 0
    for part in SCRIPTS[mujoco_run["module"].SCRIPT_NAME]["kept_at_switch"]:
        assert_state_equal(entry["learner"][part], stage1["learner"][part], part)
    assert "actor" not in entry["learner"] and "actor_optimizer" not in entry["learner"]
    assert entry["learner"]["transformer_optimizer"]["state"] == {}  # a fresh Adam for the policy gradient
    assert entry["lrs"]["transformer_optimizer"] == stage1["args"]["stage2_actor_lr"]


def test_every_target_network_moves_by_tau_per_update(mujoco_run):
    updates = mujoco_run["soft_updates"]
    assert all(exact for _, exact in updates), "a soft update did not move its target by exactly tau"
    counts = {}
    for name, _ in updates:
        counts[name] = counts.get(name, 0) + 1
    stage1 = load_checkpoint_file(mujoco_run["run_dir"], "stage1")
    final = load_checkpoint_file(mujoco_run["run_dir"], "final")
    assert 0 < stage1["run"]["update_count"] < final["run"]["update_count"]  # updates in both stages
    # per target list: TD3's delayed updates and BC steps, SAC's every gradient step (conftest.SCRIPTS)
    expected = SCRIPTS[mujoco_run["module"].SCRIPT_NAME]["soft_update_counts"](stage1, final)
    assert all(n > 0 for n in expected.values()), expected
    assert counts == expected


def test_stage2_from_a_stage1_checkpoint_restores_it(mujoco_run, tmp_path, monkeypatch, capsys):
    script = mujoco_run["module"]
    ck = os.path.join(mujoco_run["run_dir"], "checkpoints", "stage1.pt")
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    code, run_dir = run_script(script, ["--checkpoint", ck, "--stage2-steps", "100"], tmp_path, monkeypatch)
    assert code == 0
    assert "stage 2 started from a stage-1 checkpoint" in capsys.readouterr().out
    saved = torch.load(ck, weights_only=True)
    (state,) = entry.calls
    for part in SCRIPTS[script.SCRIPT_NAME]["kept_at_switch"]:
        assert_state_equal(state["learner"][part], saved["learner"][part], part)
    assert torch.equal(state["rng"], saved["rng"]["torch"])  # the random stream continues
    final = load_checkpoint_file(run_dir, "final")
    assert final["args"]["d_model"] == 32 and final["args"]["env_id"] == saved["args"]["env_id"]
    assert final["run"]["switch_step"] == 400 and final["run"]["global_step"] == 500
    tags = scalars(run_dir)
    assert steps_of(tags, "eval/transformer_return") == [400, 500]
    assert any(s > 400 for s in steps_of(tags, "losses/actor_loss"))


def test_checkpoint_with_conflicting_architecture_is_refused(mujoco_run, tmp_path, monkeypatch, capsys):
    script = mujoco_run["module"]
    ck = os.path.join(mujoco_run["run_dir"], "checkpoints", "stage1.pt")
    other = str(torch.load(ck, weights_only=True)["args"]["context_len"] + 1)
    code, _ = run_script(script, ["--checkpoint", ck, "--context-len", other], tmp_path, monkeypatch)
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "conflicts with the checkpoint" in err[0]
    code, _ = run_script(script, ["--checkpoint", ck, "--env-id", "Hopper-v4"], tmp_path, monkeypatch)
    assert code == 2


# ---------------------------------------------------------------------------------------
# Resume continues the same experiment
# ---------------------------------------------------------------------------------------
def stage1_with_buffers(script, spec, tmp_path, monkeypatch):
    """An accelerator-only run that leaves latest.pt (with its buffer) at step 200, mid stage 1."""
    argv = ["--env-id", "tests.envs:ShortPendulum-v0", "--stage1-steps", "400", "--stage2-steps", "0",
            "--checkpoint-frequency", "200", "--save-buffers", "--buffer-size", "1000", *spec["tiny"]]  # fmt: skip
    (tmp_path / "first").mkdir()
    code, run_dir = run_script(script, argv, tmp_path / "first", monkeypatch)
    assert code == 0
    return os.path.join(run_dir, "checkpoints", "latest.pt")


def test_resume_restores_networks_optimizers_rng_buffer_and_run_length(script, spec, tmp_path, monkeypatch):
    ck = stage1_with_buffers(script, spec, tmp_path, monkeypatch)
    saved = torch.load(ck, weights_only=True)
    assert saved["run"]["global_step"] == 200 and saved["buffers"]["replay"]["size"] == 200
    for name in script.Learner.OPTIMIZERS:
        if name != "ascent_optimizer":  # exists only with --ascent
            assert len(saved["learner"][name]["state"]) > 0, f"{name} saved without its state"
    entry = Capture(monkeypatch, script, "run_stage1", learner_snapshot)
    added_ids = []
    original_add = script.ReplayBuffer.add

    def spy_add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps):
        added_ids.extend(episode_ids.tolist())
        return original_add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps)

    monkeypatch.setattr(script.ReplayBuffer, "add", spy_add)
    (tmp_path / "resume").mkdir()
    code, run_dir = run_script(script, ["--checkpoint", ck], tmp_path / "resume", monkeypatch)
    assert code == 0
    (state,) = entry.calls
    assert_state_equal(state["learner"], saved["learner"], "learner")  # every network and optimizer
    assert torch.equal(state["rng"], saved["rng"]["torch"])
    saved_rb = saved["buffers"]["replay"]
    assert state["rb_size"] == 200 and torch.equal(state["rb_obs"], saved_rb["obs"][:200])  # the saved buffer
    assert state["min_fill"] == saved["args"]["batch_size"]  # nothing to refill
    # Episode ids continue: no new episode can be joined to a saved one in a window.
    saved_ids = set(saved_rb["episode_ids"][:200].tolist())
    assert len(saved_ids) > 10 and min(added_ids) > max(saved_ids)
    # Run length from the checkpoint: the accelerator-only run stays one, to its own budget.
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["global_step"] == 400 and final["run"]["stage"] == 1 and final["args"]["stage2_steps"] == 0


def test_resume_flags_win_and_a_refilled_buffer_waits(script, spec, tmp_path, monkeypatch, capsys):
    ck = stage1_with_buffers(script, spec, tmp_path, monkeypatch)
    capsys.readouterr()
    entry = Capture(monkeypatch, script, "run_stage1", learner_snapshot)
    sample_sizes = []
    original_sample = script.ReplayBuffer.sample

    def spy_sample(self, batch_size, context_len):
        sample_sizes.append(self.size)
        return original_sample(self, batch_size, context_len)

    monkeypatch.setattr(script.ReplayBuffer, "sample", spy_sample)
    lr_flags = spec["resume_lr_flags"]
    argv = ["--checkpoint", ck, "--stage1-steps", "800", "--buffer-size", "5000",
            *[token for flag, value, _ in lr_flags for token in (flag, value)]]  # fmt: skip
    (tmp_path / "resume").mkdir()
    code, _ = run_script(script, argv, tmp_path / "resume", monkeypatch)
    assert code == 0
    out = capsys.readouterr().out
    assert "saved buffer holds 1000 slots, this one 5000" in out and "starting a fresh buffer" in out
    (state,) = entry.calls
    assert {name for *_, names in lr_flags for name in names} == set(state["lrs"])  # every optimizer's rate
    for flag, value, names in lr_flags:
        for name in names:
            assert state["lrs"][name] == float(value), f"{flag} {value} did not reach {name}"
    refill = max(100, 10 * 32)  # max(learning_starts, ten batches) of the tiny settings
    assert state["min_fill"] == refill and f"updates resume once it holds {refill}" in out
    assert sample_sizes and min(sample_sizes) >= refill


def test_stage2_resume_takes_a_new_actor_lr(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "400",
            "--checkpoint-frequency", "400", *spec["tiny"]]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    ck = os.path.join(run_dir, "checkpoints", "latest.pt")
    assert torch.load(ck, weights_only=True)["run"]["stage"] == 2
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    for flags in ([], ["--stage2-actor-lr", "1e-5"]):
        (tmp_path / str(len(flags))).mkdir()
        code, _ = run_script(script, ["--checkpoint", ck, *flags], tmp_path / str(len(flags)), monkeypatch)
        assert code == 0
    assert [c["lrs"]["transformer_optimizer"] for c in entry.calls] == [3e-5, 1e-5]


# ---------------------------------------------------------------------------------------
# Signals: handled at a safe point, saved, and resumable with the printed command
# ---------------------------------------------------------------------------------------
def read_lines(stream, lines):
    for line in stream:
        lines.put(line)
    lines.put(None)


def test_sigterm_saves_and_the_printed_command_continues_the_same_run(script, spec, tmp_path):
    cmd = [sys.executable, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"), "--env-id", spec["gym_env"],
           "--stage1-steps", "1200", "--stage2-steps", "0", *spec["tiny"], "--eval-frequency", "200"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    lines = queue.Queue()
    threading.Thread(target=read_lines, args=(proc.stdout, lines), daemon=True).start()
    deadline = time.time() + 240
    try:
        while True:
            line = lines.get(timeout=max(deadline - time.time(), 0.1))  # a silent hang fails here (queue.Empty)
            assert line is not None, "the run ended before step 400"
            if line.startswith("step") and int(line.split()[1]) >= 400:
                break
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
        err = proc.stderr.read()
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    resume = f"resume with: python {script.SCRIPT_NAME}.py --checkpoint "
    assert resume in err
    path = err.split("--checkpoint ")[1].split()[0]
    saved = torch.load(os.path.join(tmp_path, path), weights_only=True)
    step = saved["run"]["global_step"]
    assert 400 <= step < 1200 and saved["run"]["stage"] == 1
    # Exactly the printed command: the accelerator-only run of 1200 steps goes on, nothing else.
    result = subprocess.run([sys.executable, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"), "--checkpoint", path],
                            cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"resumed from {path} at step {step}" in result.stdout
    assert "== stage 2" not in result.stdout and "done: 1200 steps" in result.stdout


def test_a_signal_during_a_bc_round_is_handled_after_it(script, spec, tmp_path, monkeypatch):
    original = script.bc_round

    def signalling_bc_round(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return original(*args, **kwargs)

    monkeypatch.setattr(script, "bc_round", signalling_bc_round)
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "1000", "--stage2-steps", "100", *spec["tiny"]]
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 143
    saved = load_checkpoint_file(run_dir, "latest")
    # The first round (at step 200) completed and counts; nothing after it ran.
    assert saved["run"]["global_step"] == 200 and saved["run"]["bc_steps"] == 2 * 4


def test_a_signal_during_the_hand_over_saves_a_complete_stage2_start(script, spec, tmp_path, monkeypatch):
    original = script.hand_over

    def signalling_hand_over(*args):
        os.kill(os.getpid(), signal.SIGTERM)
        return original(*args)

    monkeypatch.setattr(script, "hand_over", signalling_hand_over)
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "300", *spec["tiny"]]
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 143
    saved = load_checkpoint_file(run_dir, "latest")
    assert saved["run"]["stage"] == 2 and saved["run"]["switch_step"] == 300 and saved["run"]["global_step"] == 300
    assert "actor" not in saved["learner"] and saved["learner"]["transformer_optimizer"]["state"] == {}


# ---------------------------------------------------------------------------------------
# Switch rules through a real run
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("flags, switch_step, word", [
    (["--switch-threshold", "-1e9"], 200, "threshold"),  # any eval reaches it, but only after BC began
    (["--switch-patience", "1", "--switch-min-delta", "1e9"], 300, "plateau"),  # needs two counted evals
])  # fmt: skip
def test_switch_rules_in_a_real_run(flags, switch_step, word, script, spec, tmp_path, monkeypatch, capsys):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "1000", "--stage2-steps", "100", *spec["tiny"],
            "--eval-frequency", "100", *flags]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    stage1 = load_checkpoint_file(run_dir, "stage1")
    assert stage1["run"]["global_step"] == switch_step and stage1["run"]["bc_steps"] > 0
    # evaluations at 100 (before the first BC round at 200) never count
    assert len(stage1["run"]["transformer_evals"]) == (switch_step - 100) // 100
    assert f"== stage 2 at step {switch_step}" in capsys.readouterr().out
    final = load_checkpoint_file(run_dir, "final")
    assert word in final["run"]["switch_reason"] and final["run"]["global_step"] == switch_step + 100


# ---------------------------------------------------------------------------------------
# Baselines
# ---------------------------------------------------------------------------------------
def test_transformer_from_scratch_baseline(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "0", "--stage2-steps", "400", *spec["tiny"]]
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert {v for _, v in tags["charts/stage"]} == {2.0}
    assert "eval/accelerator_return" not in tags and "losses/bc_loss" not in tags
    assert min(steps_of(tags, "losses/actor_loss")) > 100  # random warm-up first
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["switch_step"] == 0 and "actor" not in final["learner"]
    # a random transformer trains at the usual learning_rate, not at the hand-over's stage2_actor_lr
    lr = final["learner"]["transformer_optimizer"]["param_groups"][0]["lr"]
    assert lr == final["args"]["learning_rate"] != final["args"]["stage2_actor_lr"]


def test_accelerator_alone_baseline(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "0", *spec["tiny"],
            "--eval-frequency", "100", "--switch-threshold", "-1e9"]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert {v for _, v in tags["charts/stage"]} == {1.0}
    assert steps_of(tags, "eval/accelerator_return") == [100, 200, 300]  # the whole budget; switch rules off
    assert steps_of(tags, "eval/transformer_return") == [200, 300]  # from the first BC round (200) on
    assert "charts/switch_step" not in tags and max(steps_of(tags, "losses/actor_loss")) == 300
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["final.pt"]  # no stage1.pt
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["stage"] == 1 and final["run"]["stage1_done"] and "actor" in final["learner"]


def test_accelerator_alone_without_bc_never_evaluates_the_untrained_transformer(script, spec, tmp_path, monkeypatch, capsys):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "0", *spec["tiny"],
            "--bc-epochs", "0", "--eval-frequency", "100"]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    tags = scalars(run_dir)
    assert steps_of(tags, "eval/accelerator_return") == [100, 200]
    assert "eval/transformer_return" not in tags and "losses/bc_loss" not in tags
    capsys.readouterr()
    final = os.path.join(run_dir, "checkpoints", "final.pt")
    code, _ = run_script(script, ["--checkpoint", final, "--evaluate"], tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0 and "accelerator: return mean" in out and "transformer:" not in out


# ---------------------------------------------------------------------------------------
# Determinism, non-finite losses
# ---------------------------------------------------------------------------------------
def test_same_seed_same_logged_numbers(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "200", *spec["tiny"]]
    runs = []
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(script, [*argv, "--seed", seed], tmp_path / name, monkeypatch)
        assert code == 0
        runs.append({k: v for k, v in scalars(run_dir).items() if k != "charts/SPS"})
    assert runs[0].keys() == runs[1].keys() and "losses/qf_loss" in runs[0]
    assert runs[0] == runs[1]
    assert runs[2]["losses/qf_loss"] != runs[0]["losses/qf_loss"]  # the comparison above can fail


@pytest.mark.parametrize("seed, checkpoint_frequency", [("1", "1"), ("2", "1"), ("1", "100000")])
def test_non_finite_loss_stops_the_run(seed, checkpoint_frequency, script, spec, tmp_path, monkeypatch, capsys):
    """Rewards turn NaN after env step 300; the first critic loss that is NaN must be the last one
    of the run (no training on NaN), whenever the sampling first hits one, and nothing is saved."""
    finite = []
    original = script.LossMonitor.watch

    def spy(self, name, loss):
        if name == "qf_loss":
            finite.append(bool(torch.isfinite(loss)))
        return original(self, name, loss)

    monkeypatch.setattr(script.LossMonitor, "watch", spy)
    argv = ["--env-id", "tests.envs:NanReward-v0", "--stage1-steps", "1000", "--stage2-steps", "0", "--seed", seed,
            *spec["tiny"], "--checkpoint-frequency", checkpoint_frequency]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 1
    err = capsys.readouterr().err
    assert "non-finite qf_loss" in err
    assert finite.count(False) == 1 and finite[-1] is False  # stopped right after the first NaN loss
    step = int(err.split("by step ")[1].split(";")[0])
    assert 300 < step < 1000
    if checkpoint_frequency == "1":  # a checkpoint every step: the last one holds the state before the NaN update
        saved = load_checkpoint_file(run_dir, "latest")
        assert saved["run"]["global_step"] == step - 1
        assert all(torch.isfinite(v).all() for v in saved["learner"]["qf1"].values())
    else:  # the check at the next env step stopped it
        assert not glob.glob(os.path.join(run_dir, "checkpoints", "*.pt"))


# ---------------------------------------------------------------------------------------
# What the training loop stores: windows, final observations, truncation, state noise
# ---------------------------------------------------------------------------------------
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


def test_windows_and_episode_ends_in_a_real_run(script, spec, tmp_path, monkeypatch):
    """CounterEnv (truncated at step 7, odd episodes terminated at step 5) and a 50-slot stage-2 buffer:
    episode ends, terminations, truncations and the ring wrap all occur in both stages."""
    seen = {"T": 0, "replay": 0}
    ends = {1: set(), 2: set()}  # (kind, stored termination) per stage
    original_bc_round, original_sample, original_add = script.bc_round, script.ReplayBuffer.sample, script.ReplayBuffer.add

    def spy_bc_round(learner, trajectories, args):
        windows = trajectories.windows[: trajectories.size]
        check_counter_windows(windows)
        assert (windows[:, -1, 1] == 0).any() and (windows[:, -1, 1] >= 2).any()
        seen["T"] += len(windows)
        return original_bc_round(learner, trajectories, args)

    def spy_sample(self, batch_size, context_len):
        batch = original_sample(self, batch_size, context_len)
        if context_len > 1:
            check_counter_windows(batch.windows, batch.next_obs)
            assert torch.equal(batch.next_windows[:, -1], batch.next_obs)
            seen["replay"] += batch_size
        return batch

    def spy_add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps):
        stage = 1 if self.capacity > 50 else 2
        for o, term in zip(next_obs.tolist(), terminations.tolist()):
            episode, t = int(o[0]), int(o[1])
            if t == 7:
                ends[stage].add(("truncated", term))
            elif t == 5 and episode % 2 == 1:
                ends[stage].add(("terminated", term))
        return original_add(self, obs, next_obs, actions, rewards, terminations, episode_ids, episode_steps)

    monkeypatch.setattr(script, "bc_round", spy_bc_round)
    monkeypatch.setattr(script.ReplayBuffer, "sample", spy_sample)
    monkeypatch.setattr(script.ReplayBuffer, "add", spy_add)
    argv = ["--env-id", "tests.envs:Counter-v0", "--stage1-steps", "300", "--stage2-steps", "200",
            "--stage2-buffer-size", "50", *spec["tiny"], "--context-len", "4"]  # fmt: skip
    code, _ = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    assert seen["T"] == 200 and seen["replay"] > 0
    # truncation is stored as not terminated (bootstrap through it), termination as terminated
    assert ends[1] == ends[2] == {("truncated", 0.0), ("terminated", 1.0)}


def test_bc_state_noise_and_ascent(script, spec, tmp_path, monkeypatch):
    """CounterEnv's third observation is always 0: in T it must carry exactly the requested noise."""
    noise = []
    original = script.bc_round

    def spy_bc_round(learner, trajectories, args):
        windows = trajectories.windows[: trajectories.size]
        noise.append(windows[:, :, 2].flatten())
        assert (windows[:, :, :2] - windows[:, :, :2].round()).abs().max() < 0.3  # small noise on the counters too
        return original(learner, trajectories, args)

    monkeypatch.setattr(script, "bc_round", spy_bc_round)
    argv = ["--env-id", "tests.envs:Counter-v0", "--stage1-steps", "300", "--stage2-steps", "0", "--ascent",
            "--bc-state-noise", "0.05", *spec["tiny"]]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    noise = torch.cat(noise)
    final = load_checkpoint_file(run_dir, "final")
    assert len(noise) == 200 * final["args"]["context_len"]  # 200 windows of C slots each
    assert abs(noise.std().item() - 0.05) < 0.0075 and abs(noise.mean().item()) < 0.01
    tags = scalars(run_dir)
    assert len(steps_of(tags, "losses/ascent_loss")) == 2 and len(steps_of(tags, "losses/bc_loss")) == 2
    assert len(final["learner"]["ascent_optimizer"]["state"]) > 0


# ---------------------------------------------------------------------------------------
# ManiSkill on CPU
# ---------------------------------------------------------------------------------------
def test_maniskill_state_cpu_both_stages(maniskill_ok, script, spec, tmp_path, monkeypatch, capsys):
    argv = ["--env-id", spec["maniskill_env"], "--stage1-steps", "300", "--stage2-steps", "150",
            "--buffer-size", "1000", "--stage2-buffer-size", "500", *spec["tiny"], "--batch-size", "64"]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    assert "env-family defaults" in capsys.readouterr().out
    final = load_checkpoint_file(run_dir, "final")
    for name, value in spec["maniskill_defaults"].items():
        assert final["args"][name] == value, name
    tags = scalars(run_dir)
    assert steps_of(tags, "eval/accelerator_success") == [300]
    assert steps_of(tags, "eval/transformer_success") == [300, 450]
    assert "eval/transformer_success_at_end" in tags
    assert any(s > 300 for s in steps_of(tags, "losses/actor_loss"))
    assert len(steps_of(tags, "charts/episodic_return")) == 450 // 50  # fixed 50-step episodes
    stage1 = load_checkpoint_file(run_dir, "stage1")
    assert params_differ(stage1["learner"]["transformer"], final["learner"]["transformer"])


# ---------------------------------------------------------------------------------------
# The command line: a quiet start, --help, and bad input as one line on stderr with exit code 2
# ---------------------------------------------------------------------------------------
def test_quiet_start_own_lines_first(script, spec, tmp_path):
    argv = [sys.executable, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"), "--env-id", spec["mujoco_env"],
            "--stage1-steps", "10", "--stage2-steps", "0", *spec["tiny"]]  # fmt: skip
    result = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"{script.SCRIPT_NAME}: {spec['mujoco_env']}")
    assert result.stdout.count("settotalmass") + result.stderr.count("settotalmass") <= 1
    assert not os.path.exists(tmp_path / "MUJOCO_LOG.TXT")


def test_help_describes_the_run(script, capsys):
    with pytest.raises(SystemExit) as e:
        script.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "Examples" in out and "{auto,cpu,cuda}" in out and "default depends on the env family" in out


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


HIDE_SYSTEM_LIBVULKAN = """
import os.path, runpy, sys
real_isfile = os.path.isfile
os.path.isfile = lambda p: False if str(p).endswith("libvulkan.so.1") else real_isfile(p)  # SAPIEN's loader search
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.parametrize("hide_libvulkan", [False, True])
def test_bad_input_from_the_real_command_line(hide_libvulkan, script, tmp_path):
    """One line whatever is installed: also where SAPIEN finds no system libvulkan (it then warns on import)."""
    path = os.path.join(REPO, f"{script.SCRIPT_NAME}.py")
    prefix = [sys.executable, "-c", HIDE_SYSTEM_LIBVULKAN] if hide_libvulkan else [sys.executable]
    result = subprocess.run([*prefix, path, "--env-id", "NoSuchEnv-v9"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: unknown env id 'NoSuchEnv-v9'"]


def test_maniskill_without_vulkan_is_one_line_naming_the_fix(script, spec, tmp_path):
    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json", "VK_DRIVER_FILES": "/nonexistent/icd.json"}
    result = subprocess.run([sys.executable, "-c", HIDE_SYSTEM_LIBVULKAN, os.path.join(REPO, f"{script.SCRIPT_NAME}.py"),
                             "--env-id", spec["maniskill_env"]], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300, env=env)  # fmt: skip
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Vulkan" in lines[0], lines
    assert "mesa-vulkan-drivers" in lines[0]
    assert not glob.glob(os.path.join(tmp_path, "runs", "*"))  # nothing left behind


# ---------------------------------------------------------------------------------------
# Watching what was learned: videos and --evaluate
# ---------------------------------------------------------------------------------------
def video_frames(path):
    import imageio.v2 as imageio

    reader = imageio.get_reader(path)
    frames = [frame for frame in reader]
    reader.close()
    return frames


def record_and_compare(script, spec, env_id, tmp_path, monkeypatch, extra=()):
    """The same tiny run with and without --capture-video: same evaluation, plus a decodable video."""
    argv = ["--env-id", env_id, "--stage1-steps", "0", "--stage2-steps", "10", *spec["tiny"], *extra]
    results = []
    for name, flags in (("plain", []), ("video", ["--capture-video"])):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(script, [*argv, *flags], tmp_path / name, monkeypatch)
        assert code == 0
        results.append((run_dir, scalars(run_dir)["eval/transformer_return"]))
    (plain_dir, plain), (video_dir, recorded) = results
    assert recorded == plain  # recording never changes what is evaluated
    assert not os.path.exists(os.path.join(plain_dir, "videos"))
    assert os.listdir(os.path.join(video_dir, "videos")) == ["transformer_step10.mp4"]
    return video_frames(os.path.join(video_dir, "videos", "transformer_step10.mp4"))


def test_capture_video_mujoco(script, spec, tmp_path, monkeypatch):
    frames = record_and_compare(script, spec, "tests.envs:ShortCheetah-v0", tmp_path, monkeypatch)
    assert len(frames) == 60  # the fixed 60-step episode: the reset frame and 59 after steps
    assert frames[0].ndim == 3 and frames[0].shape[2] == 3 and frames[0].std() > 0


def test_capture_video_maniskill(maniskill_ok, script, spec, tmp_path, monkeypatch):
    frames = record_and_compare(script, spec, spec["maniskill_env"], tmp_path, monkeypatch, ["--buffer-size", "1000"])
    assert len(frames) == 50  # ManiSkill's fixed 50-step episodes
    assert frames[0].std() > 0


def test_evaluate_a_checkpoint_trains_and_writes_nothing(script, spec, tmp_path, monkeypatch, capsys):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "0", *spec["tiny"]]
    (tmp_path / "train").mkdir()
    code, run_dir = run_script(script, [*argv, "--eval-episodes", "2", "--num-eval-envs", "2"], tmp_path / "train",
                               monkeypatch)  # fmt: skip
    assert code == 0
    trained = scalars(run_dir)
    ck = os.path.join(run_dir, "checkpoints", "final.pt")
    before = open(ck, "rb").read()
    capsys.readouterr()
    (tmp_path / "eval").mkdir()
    code, _ = run_script(script, ["--checkpoint", ck, "--evaluate"], tmp_path / "eval", monkeypatch)
    assert code == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if ": return mean" in line]
    assert [line.split(":")[0] for line in lines] == ["transformer", "accelerator"]
    # the same seeded episodes as the run's own final evaluation
    for line, tag in zip(lines, ("eval/transformer_return", "eval/accelerator_return")):
        assert float(line.split("return mean ")[1].split()[0]) == pytest.approx(trained[tag][-1][1], abs=0.01)
        assert "over 2 episodes" in line
    assert open(ck, "rb").read() == before
    assert not glob.glob(os.path.join(tmp_path, "eval", "runs", "*", "checkpoints"))
    assert not glob.glob(os.path.join(tmp_path, "eval", "runs", "*", "events*"))
    # another script's checkpoint, or a damaged file: one line, exit 2
    torch.save({**torch.load(ck, weights_only=True), "script": "other_script"}, tmp_path / "other.pt")
    (tmp_path / "bad.pt").write_bytes(before[: len(before) // 2])
    for path, message in ((tmp_path / "other.pt", "written by other_script.py"), (tmp_path / "bad.pt", "cannot read")):
        code, _ = run_script(script, ["--checkpoint", str(path), "--evaluate"], tmp_path / "eval", monkeypatch)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], err


def test_acting_labels_modes_and_noise(script, spec, tmp_path, monkeypatch):
    """Stage 1 pushes the accelerator's noise-free label of w_t's last observation; stage 2's transformer acts
    in eval mode (dropout off) and explores (its actions differ from its deterministic ones)."""
    learners, pushes, stage2_steps, live = [], [], [], {}
    Capture(monkeypatch, script, "run_stage1", lambda s: (learners.append(s), live.update(s=s)))
    Capture(monkeypatch, script, "run_stage2", lambda s: live.update(s=s))
    original_add, original_env_step = script.TrajectoryBuffer.add, script.env_step

    def spy_add(self, windows, labels):
        with torch.no_grad():
            expected = spec["bc_labels"](learners[0].learner, windows)
        pushes.append(torch.allclose(labels, expected, rtol=0, atol=1e-6))
        return original_add(self, windows, labels)

    def spy_env_step(envs, monitor, actions):
        s = live["s"]  # the loop's objects
        if s.run.stage == 2:
            training = s.learner.transformer.training  # read first: policies() puts it in eval mode
            with torch.no_grad():
                deterministic = s.learner.policies(stage1=False, bc_steps=1)["transformer"](s.rollout.window.windows)
            stage2_steps.append((training, torch.equal(actions, deterministic)))
        return original_env_step(envs, monitor, actions)

    monkeypatch.setattr(script.TrajectoryBuffer, "add", spy_add)
    monkeypatch.setattr(script, "env_step", spy_env_step)
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "100", *spec["tiny"]]
    code, _ = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    assert len(pushes) == 200 and all(pushes)
    assert len(stage2_steps) == 100
    assert not any(training for training, _ in stage2_steps)
    assert not any(same for _, same in stage2_steps)
