"""Stage 2's BC anchor to the frozen accelerator (--stage2-anchor-steps): its schedule, that its gradient reaches
the transformer only and pulls it toward the accelerator, the accelerator kept frozen and saved once, and a tiny
real run. Run on every script of conftest.SCRIPTS (the RGB script's update is in tests/test_rgb.py)."""

import os

import pytest
import torch

from tests.conftest import SCRIPTS, load_checkpoint_file, run_script, scalars
from tests.test_mechanisms import tiny_args


def test_anchor_weight_decays_linearly_to_zero_and_is_off_without_an_accelerator(script):
    args = tiny_args(script, stage2_anchor_steps=1000)
    weights = [script.anchor_weight(args, t, from_scratch=False) for t in (0, 250, 500, 999, 1000, 5000)]
    assert weights == pytest.approx([1.0, 0.75, 0.5, 0.001, 0.0, 0.0])
    assert script.anchor_weight(args, 0, from_scratch=True) == 0.0  # the from-scratch baseline has no accelerator
    assert script.keeps_accelerator(args, from_scratch=False) and not script.keeps_accelerator(args, from_scratch=True)
    off = tiny_args(script)
    assert off.stage2_anchor_steps == 0 and script.anchor_weight(off, 0, from_scratch=False) == 0.0
    assert not script.keeps_accelerator(off, from_scratch=False)


def flat_learner(script, **overrides):
    torch.manual_seed(0)
    args = tiny_args(script, **overrides)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    return args, learner


def optimizer_param_ids(learner):
    return {id(p) for name in learner.OPTIMIZERS if getattr(learner, name) is not None
            for group in getattr(learner, name).param_groups for p in group["params"]}  # fmt: skip


def test_hand_over_with_the_anchor_keeps_the_accelerator_frozen_and_saves_it_once(script, spec):
    if SCRIPTS[script.SCRIPT_NAME]["gym_env"] is None:
        pytest.skip("frame observations: tests/test_rgb.py")
    _, learner = flat_learner(script)
    accelerator = learner.actor
    before = {k: v.clone() for k, v in accelerator.state_dict().items()}
    learner.hand_over(3e-5, keep_accelerator=True)
    assert learner.actor is accelerator and learner.actor_optimizer is None
    assert getattr(learner, "actor_target", None) is None  # TD3's target actor still goes
    assert not any(p.requires_grad for p in accelerator.parameters())
    assert not {id(p) for p in accelerator.parameters()} & optimizer_param_ids(learner)
    state = learner.state_dict()
    assert "actor" in state and "actor_target" not in state and "actor_optimizer" not in state
    assert all(torch.equal(state["actor"][k], v) for k, v in before.items())
    _, plain = flat_learner(script)
    plain.hand_over(3e-5)
    assert plain.actor is None and "actor" not in plain.state_dict()


def anchored_updates(script, spec, anchor, steps=40):
    """`steps` stage-2 actor updates of the transformer on one batch; returns (learner, distance to the
    accelerator's labels before, after)."""
    args, learner = flat_learner(script, stage2_actor_lr=1e-3, stage2_anchor_alpha=0.01)
    learner.hand_over(args.stage2_actor_lr, keep_accelerator=True)
    torch.manual_seed(1)
    windows = torch.randn(64, args.context_len, 5)
    batch = script.Batch(windows[:, -1], windows[:, -1], torch.zeros(64, 2), torch.zeros(64), torch.zeros(64),
                         windows, windows)  # fmt: skip
    labels = spec["bc_labels"](learner, windows).detach()

    def distance():
        with torch.no_grad():
            output = learner.transformer(windows)
            output = torch.cat(output, 1) if isinstance(output, tuple) else output
            return torch.nn.functional.mse_loss(output, labels).item()

    update = getattr(script, "td3_actor_update", None) or script.sac_actor_update
    monitor = script.LossMonitor(script.LOSS_NAMES, torch.device("cpu"))
    start = distance()
    for _ in range(steps):
        stats = update(learner, learner.transformer, learner.transformer_optimizer, batch, windows, monitor, anchor,
                       args.stage2_anchor_alpha)  # fmt: skip
    monitor.check()
    assert ("anchor_loss" in stats) == (anchor > 0)
    return learner, start, distance()


def test_the_anchor_pulls_only_the_transformer_toward_the_accelerator(script, spec):
    if SCRIPTS[script.SCRIPT_NAME]["gym_env"] is None:
        pytest.skip("frame observations: tests/test_rgb.py")
    learner, start, anchored = anchored_updates(script, spec, anchor=1.0)
    frozen = flat_learner(script)[1].actor
    for (name, p), q in zip(learner.actor.named_parameters(), frozen.parameters()):
        assert torch.equal(p, q) and p.grad is None, name  # no gradient reaches the accelerator
    _, start_free, free = anchored_updates(script, spec, anchor=0.0)
    assert start_free == start
    assert anchored < 0.5 * start and anchored < 0.5 * free, (start, anchored, free)


def test_anchored_run_keeps_the_accelerator_bit_for_bit_and_logs_the_decay(script, spec, tmp_path, monkeypatch, capsys):
    if spec["gym_env"] is None:
        pytest.skip("needs a gymnasium env (the RGB script's runs are in tests/test_rgb.py)")
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "200", "--stage2-anchor-steps", "100",
            *spec["tiny"]]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0 and "BC anchor over 100 steps" in capsys.readouterr().out
    stage1, final = load_checkpoint_file(run_dir, "stage1"), load_checkpoint_file(run_dir, "final")
    for k, v in stage1["learner"]["actor"].items():
        assert torch.equal(final["learner"]["actor"][k], v), k
    weights = scalars(run_dir)["losses/anchor_weight"]
    assert weights and all(300 < s <= 400 for s, _ in weights)  # logged only while it acts
    assert [w for _, w in weights] == sorted((w for _, w in weights), reverse=True) and 0 < weights[-1][1] < 0.6
    assert "losses/anchor_loss" in scalars(run_dir)

    # A stage-2 checkpoint without the accelerator cannot be resumed with the anchor.
    final["learner"].pop("actor")
    stripped = os.path.join(run_dir, "checkpoints", "no_actor.pt")
    torch.save(final, stripped)
    code, _ = run_script(script, ["--checkpoint", stripped, "--stage2-steps", "300"], tmp_path, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--stage2-anchor-steps needs the accelerator's actor" in err[0], err
