"""Checkpoints and resume: atomic writes, what a checkpoint holds, stage 2 from a stage-1 checkpoint, a resume that
continues the same experiment (flags given at the resume win), and SIGINT/SIGTERM handled at a safe point.
"""

import os
import queue
import shutil
import shlex
import signal
import subprocess
import sys
import threading
import time
import types

import pytest
import torch

from tests.conftest import (
    REPO,
    SCRIPTS,
    Capture,
    assert_state_equal,
    gym_vec_env,
    learner_snapshot,
    load_checkpoint_file,
    run_script,
    scalars,
    steps_of,
)
from tests.helpers import checkpoint_parts, fill_buffer, read_lines, stage1_with_buffers, stopping_at, tiny_args


def test_write_checkpoint_is_atomic_loads_weights_only_and_refuses_a_non_finite_state(script, tmp_path):
    args = tiny_args(script)
    run, learner, rb, rollout = checkpoint_parts(script, args)
    path = script.write_checkpoint(str(tmp_path / "checkpoints" / "ok.pt"), args, run, learner, rb, rollout)
    assert os.listdir(tmp_path / "checkpoints") == ["ok.pt"]  # no temp file left behind
    assert script.load_checkpoint(path)["run"]["next_episode_id"] == 1
    learner.monitor.watch("qf_loss", torch.tensor(float("nan")))
    with pytest.raises(script.NonFiniteLoss):
        script.write_checkpoint(str(tmp_path / "checkpoints" / "poisoned.pt"), args, run, learner, rb, rollout)
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["ok.pt"]
    state = {"format": script.CHECKPOINT_FORMAT, "script": script.SCRIPT_NAME}
    torch.save({**state, "evil": types.SimpleNamespace()}, tmp_path / "pickled.pt")
    with pytest.raises(script.UsageError, match="cannot read"):  # weights_only refuses arbitrary objects
        script.load_checkpoint(str(tmp_path / "pickled.pt"))


def test_replay_buffer_state_round_trips(script):
    small = fill_buffer(script, capacity=10, episode_lengths=[5, 7])
    same = script.load_buffer(script.ReplayBuffer(10, 3, 1, 2, torch.device("cpu")), script.buffer_state(small))
    assert same.size == small.size and same.pos == small.pos and torch.equal(same.obs, small.obs)
    assert torch.equal(same.episode_ids, small.episode_ids)


def test_rollout_episode_ids_stay_unique_across_a_restart(script):
    import tests.envs  # noqa: F401

    envs = gym_vec_env(script, "tests.envs:ShortPendulum-v0", 2)
    seen = set()
    rollout = script.Rollout(envs, 3, seed=0, first_episode_id=0)
    for restart in range(2):
        for _ in range(20):
            seen_now = set(rollout.episode_ids.tolist())
            _, _, _, _, done, _ = envs.step(torch.zeros(2, 1))
            rollout.advance(torch.zeros(2, 3), done)
            seen |= seen_now
        first = int(rollout.episode_ids.max()) + 1  # what write_checkpoint saves as next_episode_id
        assert first > max(seen)
        rollout = script.Rollout(envs, 3, seed=1, first_episode_id=first)  # what a resume does
        assert not set(rollout.episode_ids.tolist()) & seen
    envs.close()


def test_run_state_round_trips_and_reads_older_checkpoints(script):
    from dataclasses import asdict

    run = script.RunState(global_step=7, stage=2, transformer_evals=[1.0], next_episode_id=12)
    assert script.RunState(**asdict(run)) == run
    older = {k: v for k, v in asdict(run).items() if k != "next_episode_id"}
    assert script.RunState(**older).next_episode_id == 0


def test_load_checkpoint_rejects_missing_and_foreign_files(script, tmp_path):
    with pytest.raises(script.UsageError, match="not found"):
        script.load_checkpoint(str(tmp_path / "missing.pt"))
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(script.UsageError, match="not a checkpoint"):
        script.load_checkpoint(str(tmp_path / "other.pt"))
    (tmp_path / "garbage.pt").write_text("not a checkpoint")
    with pytest.raises(script.UsageError, match="cannot read"):
        script.load_checkpoint(str(tmp_path / "garbage.pt"))
    torch.save({"format": "accelerator-checkpoint-v1", "script": script.SCRIPT_NAME}, tmp_path / "v1.pt")  # no buffer
    with pytest.raises(script.UsageError, match="not a checkpoint of these scripts in their format"):
        script.load_checkpoint(str(tmp_path / "v1.pt"))
    torch.save({"format": script.CHECKPOINT_FORMAT, "script": "some_other_script"}, tmp_path / "x.pt")
    with pytest.raises(script.UsageError, match="written by"):
        script.load_checkpoint(str(tmp_path / "x.pt"))


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_resume_restores_networks_optimizers_rng_buffer_and_run_length(script, spec, tmp_path, monkeypatch):
    ck = stage1_with_buffers(script, spec, tmp_path, monkeypatch)
    saved = torch.load(ck, weights_only=True)
    assert saved["run"]["global_step"] == 200 and saved["buffer"]["size"] == 200
    assert len(saved["buffer"]["actions"]) == 200 and saved["buffer"]["capacity"] == 1000  # the filled slots only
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
    saved_rb = saved["buffer"]
    assert state["rb_size"] == 200 and torch.equal(state["rb_obs"], saved_rb["obs"][:200])  # the saved buffer
    # Episode ids continue: no new episode can be joined to a saved one in a window.
    saved_ids = set(saved_rb["episode_ids"][:200].tolist())
    assert len(saved_ids) > 10 and min(added_ids) > max(saved_ids)
    # Run length from the checkpoint: the accelerator-only run stays one, to its own budget.
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["global_step"] == 400 and final["run"]["stage"] == 1 and final["args"]["stage2_steps"] == 0


@pytest.mark.slow
def test_resume_flags_win_and_a_resized_buffer_is_refused(script, spec, tmp_path, monkeypatch, capsys):
    ck = stage1_with_buffers(script, spec, tmp_path, monkeypatch)
    entry = Capture(monkeypatch, script, "run_stage1", learner_snapshot)
    lr_flags = spec["resume_lr_flags"]
    argv = ["--checkpoint", ck, "--stage1-steps", "800", *[token for flag, value, _ in lr_flags for token in (flag, value)]]
    (tmp_path / "resume").mkdir()
    code, _ = run_script(script, argv, tmp_path / "resume", monkeypatch)
    assert code == 0
    (state,) = entry.calls
    assert {name for *_, names in lr_flags for name in names} == set(state["lrs"])  # every optimizer's rate
    for flag, value, names in lr_flags:
        for name in names:
            assert state["lrs"][name] == float(value), f"{flag} {value} did not reach {name}"
    capsys.readouterr()
    (tmp_path / "resized").mkdir()
    code, _ = run_script(script, ["--checkpoint", ck, "--buffer-size", "5000"], tmp_path / "resized", monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "holds a replay buffer of 1000 slots, this run's has 5000" in err[0], err


@pytest.mark.slow
def test_stage2_resume_takes_a_new_actor_lr(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "400", *spec["tiny"]]
    with monkeypatch.context() as m:
        stopping_at(script, m, 400)
        code, run_dir = run_script(script, argv, tmp_path, m)
    assert code == 143
    ck = os.path.join(run_dir, "checkpoints", "latest.pt")
    assert torch.load(ck, weights_only=True)["run"]["stage"] == 2
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    for flags in ([], ["--stage2-actor-lr", "1e-5"]):
        (tmp_path / str(len(flags))).mkdir()
        code, _ = run_script(script, ["--checkpoint", ck, *flags], tmp_path / str(len(flags)), monkeypatch)
        assert code == 0
    assert [c["lrs"]["transformer_optimizer"] for c in entry.calls] == [3e-5, 1e-5]


@pytest.mark.slow
def test_sigterm_saves_and_the_printed_command_continues_the_same_run(script, spec, tmp_path):
    # Started by a relative path from another folder: the printed command must name the script as it was started.
    cmd = [sys.executable, os.path.relpath(os.path.join(REPO, f"{script.SCRIPT_NAME}.py"), tmp_path), "--env-id", spec["gym_env"],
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
    printed = shlex.split(err.split("resume with: ")[1].splitlines()[0])
    assert printed[:2] == ["python", cmd[1]] and printed[2] == "--checkpoint", printed
    path = printed[3]
    saved = torch.load(os.path.join(tmp_path, path), weights_only=True)
    step = saved["run"]["global_step"]
    assert 400 <= step < 1200 and saved["run"]["stage"] == 1
    # Exactly the printed command: the accelerator-only run of 1200 steps goes on, nothing else.
    result = subprocess.run([sys.executable, *printed[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"resumed from {path} at step {step}" in result.stdout
    assert "== stage 2" not in result.stdout and "done: 1200 steps" in result.stdout


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.fixture
def gym_spec(spec, script):
    if spec["gym_env"] is None:
        pytest.skip(f"{script.SCRIPT_NAME}: no gymnasium env (tests/test_rgb.py has its resume tests)")
    return spec


def stage1_checkpoint(script, spec, tmp_path, monkeypatch, *flags):
    """stage1.pt of a tiny two-stage run that switches at step 200."""
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "100", *spec["tiny"], *flags]
    (tmp_path / "first").mkdir()
    code, run_dir = run_script(script, argv, tmp_path / "first", monkeypatch)
    assert code == 0
    return os.path.join(run_dir, "checkpoints", "stage1.pt")


@pytest.mark.slow
def test_a_seed_given_at_resume_starts_a_new_rng_stream_and_none_continues_the_saved_one(
    script, gym_spec, tmp_path, monkeypatch, capsys
):
    ck = stage1_checkpoint(script, gym_spec, tmp_path, monkeypatch)
    saved = torch.load(ck, weights_only=True)["rng"]["torch"]
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    outs = []
    for flags in ([], ["--seed", "7"], ["--seed", "8"]):
        capsys.readouterr()
        (tmp_path / f"resume{len(outs)}").mkdir()
        code, _ = run_script(script, ["--checkpoint", ck, *flags], tmp_path / f"resume{len(outs)}", monkeypatch)
        assert code == 0
        outs.append(capsys.readouterr().out)
    same, seven, eight = (call["rng"] for call in entry.calls)
    assert torch.equal(same, saved) and "the saved RNG stream continues" in outs[0]
    assert torch.equal(seven, torch.manual_seed(7).get_state()) and "--seed 7: a new RNG stream from here" in outs[1]
    assert not torch.equal(seven, saved) and not torch.equal(seven, eight)


@pytest.mark.slow
def test_a_derived_default_is_derived_again_at_resume_unless_it_was_given(script, gym_spec, tmp_path, monkeypatch, capsys):
    """The paper's buffer-size study from one stage-1 checkpoint: --stage2-buffer-size at the resume resizes the
    carry it derives (half the buffer); a carry the first run gave explicitly stays."""
    ck = stage1_checkpoint(script, gym_spec, tmp_path, monkeypatch)
    assert torch.load(ck, weights_only=True)["args"]["stage2_carry_transitions"] is None  # derived, so saved as None
    (tmp_path / "small").mkdir()
    capsys.readouterr()
    code, run_dir = run_script(script, ["--checkpoint", ck, "--stage2-buffer-size", "64"], tmp_path / "small", monkeypatch)
    assert code == 0 and "starts with the newest 32 stage-1 transitions" in capsys.readouterr().out
    final = script.Args(**load_checkpoint_file(run_dir, "final")["args"])
    assert (final.stage2_buffer_size, final.carry) == (64, 32)
    (tmp_path / "given").mkdir()
    given = stage1_checkpoint(script, gym_spec, tmp_path / "given", monkeypatch, "--stage2-carry-transitions", "40")
    assert torch.load(given, weights_only=True)["args"]["stage2_carry_transitions"] == 40
    (tmp_path / "given" / "resume").mkdir()
    capsys.readouterr()
    code, run_dir = run_script(script, ["--checkpoint", given, "--stage2-buffer-size", "64"], tmp_path / "given" / "resume", monkeypatch)  # fmt: skip
    assert code == 0 and "starts with the newest 40 stage-1 transitions" in capsys.readouterr().out


def test_the_carry_default_follows_the_resolved_stage2_buffer(script):
    saved = {**vars(script.Args(env_id="Pendulum-v1", stage2_buffer_size=1000)), "num_eval_envs": 3}
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("ManiSkill ids only: tests/test_rgb.py")
    args, _, _ = script.resolve_args(
        script.Args(eval_episodes=4, stage2_buffer_size=600), {"eval_episodes", "stage2_buffer_size"}, saved, False
    )
    assert (args.num_eval_envs, args.stage2_carry_transitions, args.carry) == (3, None, 300)  # no field but the carry
    args, _, _ = script.resolve_args(script.Args(stage2_buffer_size=600), {"stage2_buffer_size"}, {**saved, "stage2_carry_transitions": 500}, False)  # fmt: skip
    assert (args.num_eval_envs, args.carry) == (3, 500)  # given when the run began


@pytest.mark.slow
def test_a_stage2_resume_keeps_the_carried_transitions(script, gym_spec, tmp_path, monkeypatch, capsys):
    """A stage-2 checkpoint holds the stage-2 buffer, its carried stage-1 transitions included, so the resume keeps
    them (an empty buffer would bring back the hand-over dip)."""
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    for carry, size in (("100", 300), ("0", 200)):  # carried + 200 stage-2 transitions
        argv = ["--env-id", gym_spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "400",
                "--stage2-carry-transitions", carry, *gym_spec["tiny"]]  # fmt: skip
        (tmp_path / carry).mkdir()
        with monkeypatch.context() as m:
            stopping_at(script, m, 400)
            code, run_dir = run_script(script, argv, tmp_path / carry, m)
        assert code == 143
        ck = os.path.join(run_dir, "checkpoints", "latest.pt")
        saved = torch.load(ck, weights_only=True)
        assert saved["run"]["stage"] == 2 and saved["buffer"]["size"] == size
        (tmp_path / carry / "resume").mkdir()
        code, _ = run_script(script, ["--checkpoint", ck], tmp_path / carry / "resume", monkeypatch)
        assert code == 0
        resumed = entry.calls[-1]
        assert resumed["rb_size"] == size and torch.equal(resumed["rb_obs"], saved["buffer"]["obs"][:size])


def eval_scalars(run_dirs):
    """{(tag, step): value} of every eval/ scalar and every training episode's return and length over a run's pieces."""
    logged = ("eval/", "charts/episodic_")
    return {(tag, s): v for d in run_dirs for tag, events in scalars(d).items() if tag.startswith(logged) for s, v in events}


@pytest.mark.slow
@pytest.mark.parametrize("family", ["gym_env", "mujoco_env"])
def test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit(
    script, gym_spec, family, tmp_path, monkeypatch
):
    if family == "mujoco_env" and script.SCRIPT_NAME != "td3_accel_mlp":
        pytest.skip("the MuJoCo state path is shared code: one script runs it")
    # Pendulum's episodes are 200 steps, HalfCheetah's 1000: both stops fall inside an episode, the first one between
    # two BC rounds (T holds 50 windows), the second in stage 2.
    argv = ["--env-id", gym_spec[family], "--stage1-steps", "400", "--stage2-steps", "300", *gym_spec["tiny"],
            "--eval-frequency", "150", "--checkpoint-frequency", "200"]  # fmt: skip
    (tmp_path / "alone").mkdir()
    code, alone = run_script(script, argv, tmp_path / "alone", monkeypatch)
    assert code == 0
    pieces, command, started = [], argv, 0
    for stop in (250, 550, None):
        with monkeypatch.context() as m:
            if stop is not None:
                stopping_at(script, m, stop - started)
            (tmp_path / str(stop)).mkdir()
            code, run_dir = run_script(script, command, tmp_path / str(stop), m)
        pieces.append(run_dir)
        if stop is None:
            break
        assert code == 143
        saved = load_checkpoint_file(run_dir, "latest")
        assert saved["run"]["global_step"] == stop and saved["episodes"] is not None
        command, started = ["--checkpoint", os.path.join(run_dir, "checkpoints", "latest.pt")], stop
    assert code == 0
    a, b = load_checkpoint_file(alone, "final"), load_checkpoint_file(pieces[-1], "final")
    assert_state_equal(b["learner"], a["learner"], "learner")
    assert_state_equal(b["rng"], a["rng"], "rng")
    assert_state_equal(b["buffer"], a["buffer"], "buffer")
    assert {**b["run"], "cpu_seconds": 0} == {**a["run"], "cpu_seconds": 0}
    assert eval_scalars(pieces) == eval_scalars([alone]) and len(eval_scalars([alone])) >= 8
    assert sorted(os.listdir(os.path.join(alone, "checkpoints"))) == ["final.pt", "stage1.pt"]  # final.pt replaced latest.pt


@pytest.mark.slow
def test_stage2_started_from_stage1_pt_repeats_the_run_left_alone(script, gym_spec, tmp_path, monkeypatch):
    """The switch evaluation a stage1.pt start adds reuses stage 1's last episodes: no later evaluation seed shifts."""
    argv = ["--env-id", gym_spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "300", *gym_spec["tiny"],
            "--eval-frequency", "150"]  # fmt: skip
    (tmp_path / "alone").mkdir()
    code, alone = run_script(script, argv, tmp_path / "alone", monkeypatch)
    assert code == 0
    (tmp_path / "stage2").mkdir()
    ck = os.path.join(alone, "checkpoints", "stage1.pt")
    code, stage2 = run_script(script, ["--checkpoint", ck], tmp_path / "stage2", monkeypatch)
    assert code == 0
    first, again = eval_scalars([alone]), eval_scalars([stage2])
    after = {k: v for k, v in first.items() if k[1] > 300 or k == ("eval/transformer_return", 300)}  # the switch eval too
    assert again == after and len(again) >= 4
    assert_state_equal(load_checkpoint_file(stage2, "final")["learner"], load_checkpoint_file(alone, "final")["learner"])


@pytest.mark.slow
def test_a_damaged_empty_or_truncated_checkpoint_is_refused_in_one_line(script, gym_spec, tmp_path, monkeypatch, capsys):
    import zipfile

    argv = ["--env-id", gym_spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "0", *gym_spec["tiny"]]
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    final = os.path.join(run_dir, "checkpoints", "final.pt")
    data = open(final, "rb").read()
    with zipfile.ZipFile(final) as archive:  # 16 bytes inside the largest stored tensor, the zip structure intact
        entry = max(archive.infolist(), key=lambda i: i.file_size)
    start = entry.header_offset + 30 + len(entry.filename.encode()) + len(entry.extra) + entry.file_size // 2
    local_extra = int.from_bytes(data[entry.header_offset + 28 : entry.header_offset + 30], "little")
    start += local_extra - len(entry.extra)  # the local header's extra field may differ from the central one's
    damaged = data[:start] + bytes(b ^ 0xFF for b in data[start : start + 16]) + data[start + 16 :]
    for name, content, says in [("damaged", damaged, f"its entry {entry.filename} fails its CRC-32 check"),
                                ("empty", b"", "cannot read checkpoint"), ("truncated", data[: len(data) // 2], "cannot read")]:  # fmt: skip
        path = tmp_path / f"{name}.pt"
        path.write_bytes(content)
        capsys.readouterr()
        code, _ = run_script(script, ["--checkpoint", str(path)], tmp_path, monkeypatch)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and says in err[0], (name, err)


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("mounting a small tmpfs needs root")
    yield disk
    subprocess.run(["umount", str(disk)], check=True)


@pytest.mark.slow
@pytest.mark.parametrize("when", ["final", "sigterm"])
def test_a_full_disk_gives_one_line_leaves_no_tmp_and_keeps_the_earlier_checkpoint(
    script, gym_spec, small_disk, when, monkeypatch, capsys
):
    original, writes = script.write_checkpoint, []

    def filling_the_disk(path, *args):  # from the second checkpoint on, the disk has no space left
        writes.append(path)
        if len(writes) == 2:
            with open(small_disk / "filler", "wb") as f:
                os.posix_fallocate(f.fileno(), 0, shutil.disk_usage(small_disk).free)
        return original(path, *args)

    monkeypatch.setattr(script, "write_checkpoint", filling_the_disk)
    argv = ["--env-id", gym_spec["gym_env"], "--stage1-steps", "400", "--stage2-steps", "0", "--checkpoint-frequency", "200",
            *gym_spec["tiny"]]  # fmt: skip
    with monkeypatch.context() as m:
        if when == "sigterm":
            stopping_at(script, m, 300)
        code, run_dir = run_script(script, argv, small_disk, m)
    err = capsys.readouterr().err.strip().splitlines()
    if when == "sigterm":
        assert err[0].startswith("SIGTERM: saving at the next safe point"), err
        err = err[1:]
    latest = os.path.join(run_dir, "checkpoints", "latest.pt")
    assert len(writes) == 2, (code, writes, err)
    assert code == 1 and len(err) == 1 and err[0].startswith(f"error: cannot write {writes[1]}"), err
    assert "MiB are free on its disk" in err[0] and "is intact, resume with: python " in err[0]
    assert err[0].endswith(f" --checkpoint {os.path.relpath(latest, small_disk)}")
    assert sorted(os.listdir(os.path.dirname(latest))) == ["latest.pt"]  # no .tmp left, the earlier checkpoint kept
    assert script.load_checkpoint(latest)["run"]["global_step"] == 200


@pytest.mark.slow
def test_a_resume_frees_the_loaded_checkpoint_once_restored(script, gym_spec, tmp_path, monkeypatch):
    import gc
    import weakref

    ck = stage1_with_buffers(script, gym_spec, tmp_path, monkeypatch)
    original, loaded = script.load_checkpoint, []

    def loading(path):
        state = original(path)
        loaded.append(weakref.ref(state["buffer"]["actions"]))  # a copy held for the run would double the buffer's memory
        return state

    monkeypatch.setattr(script, "load_checkpoint", loading)
    entry = Capture(monkeypatch, script, "run_stage1", lambda s: gc.collect() >= 0 and loaded[0]() is None)
    (tmp_path / "resume").mkdir()
    code, _ = run_script(script, ["--checkpoint", ck], tmp_path / "resume", monkeypatch)
    assert code == 0 and entry.calls == [True]


def test_episodes_in_flight_are_saved_only_where_the_whole_env_state_can_be_read(script, gym_spec):
    """gymnasium's own envs behind stateless wrappers are read back (MuJoCo's integration state, classic control's
    numpy state); a custom env (its own counters, even a subclass of gymnasium's) or a custom wrapper is not: the
    checkpoint then holds no episodes, and a resume restarts them."""
    import tests.envs  # noqa: F401

    for env_id, readable in [("Pendulum-v1", True), ("HalfCheetah-v4", True), ("tests.envs:Counter-v0", False),
                             ("tests.envs:CountingPendulum-v0", False), ("tests.envs:ShortPendulum-v0", False)]:  # fmt: skip
        envs = gym_vec_env(script, env_id, 1)
        trajectories = script.TrajectoryBuffer(4, 2, envs.obs_dim, gym_spec["label_dim"](envs.act_dim), torch.device("cpu"))
        rollout = script.Rollout(envs, 2, seed=0, first_episode_id=0)
        saved = script.episodes_in_flight(envs, rollout, trajectories)
        assert (saved is not None) == readable, env_id
        if readable:
            assert saved["envs"][0]["sim"].numel() > 0 and saved["envs"][0]["elapsed"] == [0]
        envs.close()
