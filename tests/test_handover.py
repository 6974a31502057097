"""The hand-over: stage 2 keeps the critics, their targets and Adam state and drops the accelerator's actor, at a
real switch too, and every target network moves by tau per update on both sides of it.
"""

import copy

import pytest
import torch

from tests.conftest import SCRIPTS, assert_state_equal, load_checkpoint_file
from tests.helpers import tiny_args


def test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor(script):
    torch.manual_seed(0)
    args = tiny_args(script, stage2_actor_lr=1.234e-4)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    # give the critic optimizer some state
    # The critics read windows w_t: the LSTM script's all of it, the MLP critics its last observation o_t.
    shape = (8, args.context_len, 5)
    loss = (
        (learner.qf1(torch.randn(shape), torch.randn(8, 2)) + learner.qf2(torch.randn(shape), torch.randn(8, 2))).pow(2).mean()
    )
    loss.backward()
    learner.q_optimizer.step()
    critics = {
        n: {k: v.clone() for k, v in getattr(learner, n).state_dict().items()}
        for n in ("qf1", "qf2", "qf1_target", "qf2_target")
    }
    q_optimizer = learner.q_optimizer
    q_opt_state = copy.deepcopy(q_optimizer.state_dict())
    assert len(q_opt_state["state"]) == 2 * len(list(learner.qf1.parameters()))  # Adam state exists to keep
    transformer = {k: v.clone() for k, v in learner.transformer.state_dict().items()}
    learner.start_stage2(args.stage2_actor_lr)
    assert learner.actor is None and learner.actor_optimizer is None
    assert getattr(learner, "actor_target", None) is None  # TD3's target actor goes too
    for n, state in critics.items():
        for k, v in getattr(learner, n).state_dict().items():
            assert torch.equal(v, state[k]), f"{n}.{k} changed at hand-over"
    assert learner.q_optimizer is q_optimizer
    assert_state_equal(learner.q_optimizer.state_dict(), q_opt_state, "q_optimizer")
    for k, v in learner.transformer.state_dict().items():
        assert torch.equal(v, transformer[k])
    assert learner.transformer_optimizer.state_dict()["state"] == {}  # fresh Adam
    assert learner.transformer_optimizer.param_groups[0]["lr"] == pytest.approx(1.234e-4)


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_the_transformer_and_its_target_are_built_in_eval_mode(script):
    """The from-scratch baseline and --bc-epochs 0 act with a transformer no update has touched, and TD3's critic
    target reads the target transformer: they are built without dropout, which only updates switch on."""
    args = tiny_args(script, dropout=0.5)
    learner = script.Learner(args, 5 if script.SCRIPT_NAME != "sac_accel_rgb" else 3, 2, torch.device("cpu"))
    transformers = [n for n in learner.MODULES if n.startswith("transformer")]  # and TD3's transformer_target
    assert transformers and not any(getattr(learner, n).training for n in transformers)
    learner.start_stage2(args.stage2_actor_lr)
    assert not any(getattr(learner, n).training for n in transformers)
