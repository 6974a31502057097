"""Evaluation and the stage switch: each eval env's share fixed in advance, success rate or return, the policies
evaluated in each stage, and the switch rules (unit and in a real run).
"""

import pytest
import torch

from tests.conftest import load_checkpoint_file, run_script
from tests.helpers import ScriptedEnvs, tiny_args


def test_evaluation_runs_each_envs_share_fixed_in_advance_not_the_first_episodes_to_end(script):
    """5 episodes on 3 envs: envs 0 and 1 run 2, env 2 runs 1, however fast env 2's episodes end (keeping the first
    to finish would favour short episodes: early failures on a task that terminates)."""
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("frames: tests/test_rgb.py evaluates on ManiSkill")
    envs = ScriptedEnvs(periods=[5, 3, 1])
    episodes = script.play_episodes(lambda windows: torch.zeros(len(windows), 1), envs, 5, 2, seed=0)
    assert sorted(e["return"] for e in episodes) == [0, 1, 100, 101, 200]


def test_a_maniskill_task_without_a_success_signal_is_evaluated_by_return(script):
    """ManiSkill's episode metrics hold success_* only for tasks that define success: the stats then carry the
    return and length alone, and the switch rules compare returns."""
    if not hasattr(script, "ManiSkillVecEnv"):
        pytest.skip(f"{script.SCRIPT_NAME} has no ManiSkillVecEnv (the RGB script's own VecEnv: tests/test_rgb.py)")

    class NoSuccessEnvs:
        def step(self, actions):
            done = torch.tensor([True, False])
            info = {"final_info": {"episode": {"return": torch.tensor([3.0, 0.0]), "episode_len": torch.tensor([50, 0])}},
                    "_final_info": done, "final_observation": torch.ones(2, 4)}  # fmt: skip
            return torch.zeros(2, 4), torch.zeros(2), torch.zeros(2, dtype=torch.bool), done, info

    envs = object.__new__(script.ManiSkillVecEnv)
    envs.envs, envs.device, envs.act_low_t, envs.act_scale_t = NoSuccessEnvs(), torch.device("cpu"), -1, 1
    *_, finished = envs.step(torch.zeros(2, 1))
    assert finished == [(0, {"return": 3.0, "length": 50})]
    assert script.eval_metric(finished[0][1]) == 3.0
    assert script.eval_metric({"return": 3.0, "success_once": 0.5}) == 0.5


def test_stage1_evaluates_the_transformer_only_once_bc_has_trained_it(script):
    args = tiny_args(script)
    learner = script.Learner(args, 5 if script.SCRIPT_NAME != "sac_accel_rgb" else 3, 2, torch.device("cpu"))
    assert list(learner.policies(stage1=True, bc_steps=0)) == ["accelerator"]
    assert list(learner.policies(stage1=True, bc_steps=3)) == ["transformer", "accelerator"]
    learner.start_stage2(args.stage2_actor_lr)
    assert list(learner.policies(stage1=False, bc_steps=0)) == ["transformer"]  # from scratch


def test_switch_rules(script):
    A = script.Args
    assert "budget" in script.why_stage1_ends(A(stage1_steps=100), 100, [])
    assert script.why_stage1_ends(A(stage1_steps=100), 50, [1.0]) is None
    assert "threshold" in script.why_stage1_ends(A(stage1_steps=100, switch_threshold=5.0), 50, [1.0, 5.0])
    # no switch rule fires while stage 2 is off: stage 1 runs its whole budget
    assert script.why_stage1_ends(A(stage1_steps=100, stage2_steps=0, switch_threshold=5.0), 50, [9.0]) is None
    # A flat plateau switches: an eval that only equals the best is no improvement (Keras EarlyStopping).
    flat = A(stage1_steps=100, switch_patience=2, switch_min_delta=0.0)
    assert "plateau" in script.why_stage1_ends(flat, 50, [0.5, 1.0, 1.0, 1.0])
    assert script.why_stage1_ends(flat, 50, [0.5, 1.0, 1.0, 1.01]) is None
    plateau = A(stage1_steps=100, switch_patience=2, switch_min_delta=0.5)
    assert script.why_stage1_ends(plateau, 50, [1.0, 3.0, 3.2, 3.4]) is not None  # best 3.0, no gain of 0.5 in 2
    assert script.why_stage1_ends(plateau, 50, [1.0, 3.0, 3.2, 3.6]) is None
    assert script.why_stage1_ends(plateau, 50, [1.0, 3.0]) is None  # not enough evaluations yet


@pytest.mark.slow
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
