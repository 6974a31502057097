"""Resume rules a user relies on: which RNG stream a resume takes, defaults derived from other flags, and the
stage-2 buffer that a carry filled. Tiny real runs on the script's gymnasium env (the RGB script: tests/test_rgb.py).
"""

import os

import pytest
import torch

from tests.conftest import Capture, learner_snapshot, load_checkpoint_file, run_script


pytestmark = pytest.mark.slow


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


def test_a_derived_default_is_derived_again_at_resume_unless_it_was_given(script, gym_spec, tmp_path, monkeypatch):
    """The paper's buffer-size study from one stage-1 checkpoint: --stage2-buffer-size at the resume resizes the
    carry it derives (half the buffer); a carry the first run gave explicitly stays."""
    ck = stage1_checkpoint(script, gym_spec, tmp_path, monkeypatch)
    assert torch.load(ck, weights_only=True)["derived"] == ["stage2_carry_transitions"]
    (tmp_path / "small").mkdir()
    code, run_dir = run_script(script, ["--checkpoint", ck, "--stage2-buffer-size", "64"], tmp_path / "small", monkeypatch)
    assert code == 0
    final = load_checkpoint_file(run_dir, "final")
    assert final["args"]["stage2_buffer_size"] == 64 and final["args"]["stage2_carry_transitions"] == 32
    (tmp_path / "given").mkdir()
    given = stage1_checkpoint(script, gym_spec, tmp_path / "given", monkeypatch, "--stage2-carry-transitions", "40")
    assert torch.load(given, weights_only=True)["derived"] == []
    (tmp_path / "given" / "resume").mkdir()
    code, run_dir = run_script(script, ["--checkpoint", given, "--stage2-buffer-size", "64"], tmp_path / "given" / "resume", monkeypatch)  # fmt: skip
    assert code == 0 and load_checkpoint_file(run_dir, "final")["args"]["stage2_carry_transitions"] == 40


def test_resolve_args_derives_again_only_what_the_run_derived(script):
    saved = {**vars(script.Args(env_id="Pendulum-v1", eval_episodes=10, stage2_buffer_size=1000)), "num_eval_envs": 10}
    saved["stage2_carry_transitions"] = 500
    derived = ("stage2_carry_transitions", "num_eval_envs")
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("ManiSkill ids only: tests/test_rgb.py")
    args, _, now = script.resolve_args(
        script.Args(eval_episodes=4, stage2_buffer_size=600), {"eval_episodes", "stage2_buffer_size"}, saved, False, derived
    )
    assert (args.num_eval_envs, args.stage2_carry_transitions, now) == (4, 300, list(derived))
    args, _, now = script.resolve_args(script.Args(stage2_buffer_size=600), {"stage2_buffer_size"}, saved, False, ())
    assert (args.num_eval_envs, args.stage2_carry_transitions, now) == (10, 500, [])  # given when the run began


def test_a_stage2_resume_keeps_the_carried_transitions(script, gym_spec, tmp_path, monkeypatch, capsys):
    """Without --save-buffers, a stage-2 checkpoint of a run that carried stage-1 transitions still holds its
    stage-2 buffer, so the resume keeps them (an empty buffer would bring back the hand-over dip); without a carry
    it holds none and the buffer refills."""
    entry = Capture(monkeypatch, script, "run_stage2", learner_snapshot)
    for carry in ("100", "0"):
        argv = ["--env-id", gym_spec["gym_env"], "--stage1-steps", "200", "--stage2-steps", "400",
                "--checkpoint-frequency", "400", "--stage2-carry-transitions", carry, *gym_spec["tiny"]]  # fmt: skip
        (tmp_path / carry).mkdir()
        code, run_dir = run_script(script, argv, tmp_path / carry, monkeypatch)
        assert code == 0
        ck = os.path.join(run_dir, "checkpoints", "latest.pt")
        saved = torch.load(ck, weights_only=True)
        assert saved["run"]["stage"] == 2 and ("buffers" in saved) == (carry != "0")
        (tmp_path / carry / "resume").mkdir()
        capsys.readouterr()
        code, _ = run_script(script, ["--checkpoint", ck], tmp_path / carry / "resume", monkeypatch)
        assert code == 0
        resumed = entry.calls[-1]
        if carry != "0":
            assert resumed["rb_size"] == saved["buffers"]["replay"]["size"] == 300  # 100 carried + 200 of stage 2
            assert resumed["min_fill"] == 32 and "no saved replay buffer" not in capsys.readouterr().out
        else:
            assert resumed["rb_size"] == 0 and "no saved replay buffer" in capsys.readouterr().out
