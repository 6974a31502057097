"""Updates every script shares in form: the critic target's termination mask, and the non-finite check of every
loss (unit and in a real run).
"""

import glob
import os
import types

import pytest
import torch

from tests.conftest import load_checkpoint_file, run_script
from tests.helpers import fill_buffer, tiny_args


def test_loss_monitor_flags_non_finite_losses(script):
    monitor = script.LossMonitor(script.LOSS_NAMES, torch.device("cpu"))
    monitor.watch("qf_loss", torch.tensor(1.0))
    monitor.watch("actor_loss", torch.tensor(-3.0))
    monitor.check()
    monitor.watch("bc_loss", torch.tensor(float("nan")))
    monitor.watch("bc_loss", torch.tensor(2.0))  # a later finite loss does not hide it
    with pytest.raises(script.NonFiniteLoss, match="^bc_loss$"):
        monitor.check(monitor.sums.numpy())
    monitor.watch("qf_loss", torch.tensor(float("inf")))
    with pytest.raises(script.NonFiniteLoss, match="qf_loss, bc_loss"):
        monitor.check()


def test_critic_target_stops_bootstrapping_only_at_terminal_states(script, spec, monkeypatch):
    """y = r + gamma (1 - terminated) * next value: a terminal transition's target is its reward alone."""
    torch.manual_seed(0)
    args = tiny_args(script)
    learner = script.Learner(args, obs_dim=3, act_dim=1, device=torch.device("cpu"))
    rb = fill_buffer(script, capacity=100, episode_lengths=[5, 7])
    rb.rewards[:] = torch.rand(rb.capacity)
    targets = []
    real_mse = torch.nn.functional.mse_loss
    monkeypatch.setattr(script, "F", types.SimpleNamespace(mse_loss=lambda x, y: targets.append(y) or real_mse(x, y)))
    for terminated in (1.0, 0.0):
        rb.terminations[:] = terminated
        torch.manual_seed(1)
        batch = rb.sample(16, 1)
        spec["critic_update"](script, learner, batch, args)
        if terminated:
            torch.testing.assert_close(targets[-1], batch.rewards, rtol=0, atol=0)
        else:
            assert (targets[-1] - batch.rewards).abs().min() > 1e-4  # the bootstrap term is there


@pytest.mark.slow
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
