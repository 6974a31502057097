"""Tiny end-to-end runs with real gradient updates in both stages, resume and signals, and the CLI's error paths.

Every test runs on every script of conftest.SCRIPTS; each asserts the effect of the mechanism it names.
"""

import glob
import os

import pytest
import torch

from tests.conftest import load_checkpoint_file, run_script, scalars, steps_of
from tests.helpers import params_differ, record_and_compare

pytestmark = pytest.mark.slow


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
    # BC trained the transformer: stage1.pt is saved, so a stage 2 can start from it later
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["final.pt", "stage1.pt"]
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
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["final.pt"]  # no transformer to start stage 2 from
    capsys.readouterr()
    final = os.path.join(run_dir, "checkpoints", "final.pt")
    code, _ = run_script(script, ["--checkpoint", final, "--evaluate"], tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0 and "accelerator: return mean" in out and "transformer:" not in out


def test_same_seed_same_logged_numbers(script, spec, tmp_path, monkeypatch):
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "200", *spec["tiny"]]
    runs = []
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(script, [*argv, "--seed", seed], tmp_path / name, monkeypatch)
        assert code == 0
        runs.append({k: v for k, v in scalars(run_dir).items() if k not in ("charts/SPS", "charts/cpu_time")})  # timing tags
    assert runs[0].keys() == runs[1].keys() and "losses/qf_loss" in runs[0]
    assert runs[0] == runs[1]
    assert runs[2]["losses/qf_loss"] != runs[0]["losses/qf_loss"]  # the comparison above can fail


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
