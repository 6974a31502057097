"""What only sac_accel_state.py has: the learned temperature carried into stage 2, Gaussian behaviour cloning
(mean and log-std), labels taken at push time, and deterministic evaluation (tanh of the mean)."""

import pytest
import torch

import sac_accel_state as sac
from tests.conftest import (
    SCRIPTS,
    Capture,
    assert_state_equal,
    learner_snapshot,
    load_checkpoint_file,
    run_script,
    scalars,
    steps_of,
)

CPU = torch.device("cpu")


def tiny_args(**overrides):
    values = dict(context_len=3, d_model=16, n_layers=1, n_heads=2, d_ff=32, hidden_dim=32, bc_frequency=64)
    values.update(overrides)
    return sac.Args(**values)


# ---------------------------------------------------------------------------------------
# One tiny Pendulum run through both stages, recording the hand-over and every push into T
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    learners, pushes = [], {"checked": 0, "max_error": 0.0}
    try:
        stage2_entry = Capture(mp, sac, "run_stage2", learner_snapshot)
        Capture(mp, sac, "run_stage1", lambda s: learners.append(s.learner))
        original_add = sac.TrajectoryBuffer.add

        def checked_add(self, windows, labels):
            # the label is the accelerator's mean and log-std on the window's last observation (a window of one), right now
            with torch.no_grad():
                expected = torch.cat(learners[0].actor(windows[:, -1:]), 1)
            pushes["max_error"] = max(pushes["max_error"], (labels - expected).abs().max().item())
            pushes["checked"] += 1
            return original_add(self, windows, labels)

        mp.setattr(sac.TrajectoryBuffer, "add", checked_add)
        argv = [
            "--env-id",
            "Pendulum-v1",
            "--stage1-steps",
            "300",
            "--stage2-steps",
            "200",
            *SCRIPTS["sac_accel_state"]["tiny"],
        ]
        code, run_dir = run_script(sac, argv, tmp_path_factory.mktemp("sac"), mp)
    finally:
        mp.undo()
    assert code == 0
    return dict(run_dir=run_dir, stage2_entry=stage2_entry.calls, pushes=pushes)


def test_temperature_and_its_adam_state_carry_into_stage2_and_keep_learning(pendulum_run):
    (entry,) = pendulum_run["stage2_entry"]
    stage1 = load_checkpoint_file(pendulum_run["run_dir"], "stage1")
    final = load_checkpoint_file(pendulum_run["run_dir"], "final")
    assert len(stage1["learner"]["alpha_optimizer"]["state"]) > 0
    for part in ("temperature", "alpha_optimizer"):  # bit for bit at the real switch
        assert_state_equal(entry["learner"][part], stage1["learner"][part], part)
    assert stage1["learner"]["temperature"]["log_alpha"].item() != 0.0  # learned in stage 1, from alpha 1
    # Never reset: Adam's step count goes on from stage 1 (one temperature step per gradient step here).
    steps = [ck["learner"]["alpha_optimizer"]["state"][0]["step"].item() for ck in (stage1, final)]
    assert steps == [stage1["run"]["update_count"], final["run"]["update_count"]] and steps[1] > steps[0]
    assert not torch.equal(final["learner"]["temperature"]["log_alpha"], stage1["learner"]["temperature"]["log_alpha"])


def test_alpha_tags_in_both_stages(pendulum_run):
    tags = scalars(pendulum_run["run_dir"])
    for tag in ("losses/alpha", "losses/alpha_loss", "losses/actor_loss"):
        assert any(s <= 300 for s in steps_of(tags, tag)) and any(s > 300 for s in steps_of(tags, tag)), tag
    assert all(v > 0 for _, v in tags["losses/alpha"])


def test_bc_labels_are_the_accelerators_mean_and_log_std_at_push_time(pendulum_run):
    pushes = pendulum_run["pushes"]
    assert pushes["checked"] == 200  # one push per step from learning_starts (100) to the switch (300)
    assert pushes["max_error"] == 0.0  # noise-free, from the actor of that very step


# ---------------------------------------------------------------------------------------
# Units: the temperature, Gaussian BC, deterministic evaluation
# ---------------------------------------------------------------------------------------
def fixed_batch(obs_dim=3, act_dim=2, n=64):
    torch.manual_seed(0)
    obs, next_obs = torch.randn(n, obs_dim), torch.randn(n, obs_dim)
    return sac.Batch(
        obs, next_obs, torch.rand(n, act_dim) * 2 - 1, torch.randn(n), torch.zeros(n), obs[:, None], next_obs[:, None]
    )


@pytest.mark.parametrize("log_std_bias, direction", [(0.0, -1), (-30.0, +1)])
def test_temperature_moves_toward_the_target_entropy(log_std_bias, direction):
    """A wide policy (log-std mid-range, entropy above -|A|) lowers alpha; a collapsed one (log-std at its
    minimum, entropy far below -|A|) raises it."""
    args = tiny_args()
    learner = sac.Learner(args, obs_dim=3, act_dim=2, device=CPU)
    with torch.no_grad():
        learner.actor.net[-1].bias[2:] = log_std_bias  # the log-std half of the head
    batch, monitor = fixed_batch(), sac.LossMonitor(sac.LOSS_NAMES, CPU)
    alphas = [learner.temperature().item()]
    for _ in range(5):  # whole stage-1 updates: the critic step, then the actor and the temperature step
        stats = sac.sac_update(learner, "actor", batch, args)
        alphas.append(stats["alpha"].item())
        assert stats["alpha"].item() == learner.temperature().item()
    assert alphas[0] == 1.0
    steps = [b - a for a, b in zip(alphas, alphas[1:])]
    assert all(direction * d > 0 for d in steps), alphas
    monitor.check()


def test_bc_trains_mean_and_log_std():
    """On fixed data the transformer's pre-tanh mean and its log-std both move to the accelerator's."""
    torch.manual_seed(0)
    args = tiny_args(bc_epochs=40, bc_batch_size=16)
    learner = sac.Learner(args, obs_dim=4, act_dim=2, device=CPU)
    windows = torch.randn(64, 3, 4)
    label_mean = windows[:, -1, :2] + 0.5 * windows[:, 0, 2:]
    label_log_std = -3.0 + 0.5 * torch.tanh(windows[:, -1, 2:])  # far from the initial mid-range -1.5
    labels = torch.cat([label_mean, label_log_std], 1)

    def errors():
        with torch.no_grad():
            mean, log_std = learner.transformer(windows)
        return (mean - label_mean).pow(2).mean().item(), (log_std - label_log_std).pow(2).mean().item()

    before = errors()
    for _ in range(2):
        T = sac.TrajectoryBuffer(64, 3, 4, 4, CPU)
        T.add(windows, labels)
        sac.bc_round(learner, T, args)
    after = errors()
    assert after[0] < 0.5 * before[0] and after[1] < 0.1 * before[1], (before, after)


def test_evaluation_is_deterministic_tanh_of_the_mean():
    torch.manual_seed(0)
    learner = sac.Learner(tiny_args(), obs_dim=3, act_dim=1, device=CPU)
    policies = learner.policies(stage1=True, bc_steps=1)
    windows = torch.randn(8, 3, 3)
    with torch.no_grad():
        assert torch.equal(policies["transformer"](windows), torch.tanh(learner.transformer(windows)[0]))
        assert torch.equal(policies["accelerator"](windows), torch.tanh(learner.actor(windows[:, -1:])[0]))  # on o_t
    envs = sac.VecEnv(sac.make_gymnasium_env("Pendulum-v1", 1), "Pendulum-v1", CPU)
    try:
        for policy in policies.values():
            rng = torch.get_rng_state()
            first = sac.play_episodes(policy, envs, 1, 3, seed=5)
            assert torch.equal(rng, torch.get_rng_state())  # no sampling: evaluation draws no random numbers
            assert sac.play_episodes(policy, envs, 1, 3, seed=5) == first
    finally:
        envs.close()
