"""Unit tests of the shared mechanisms, run on every script (imported as a module)."""

import glob
import os

import numpy as np
import pytest
import torch


def tiny_args(script, **overrides):
    values = dict(context_len=3, d_model=16, n_layers=1, n_heads=2, d_ff=32, hidden_dim=32, bc_epochs=2,
                  bc_batch_size=4, bc_frequency=10, tau=0.5)
    values.update(overrides)
    return script.Args(**values)


# ---------------------------------------------------------------------------------------
# Acting windows
# ---------------------------------------------------------------------------------------
def test_context_window_pads_with_first_obs_and_restarts_after_reset(script):
    first = torch.tensor([[1.0], [10.0]])
    window = script.ContextWindow(first, context_len=3)
    assert window.windows[:, :, 0].tolist() == [[1, 1, 1], [10, 10, 10]]
    window.advance(torch.tensor([[2.0], [11.0]]), torch.tensor([False, False]))
    assert window.windows[:, :, 0].tolist() == [[1, 1, 2], [10, 10, 11]]
    # env 1 ends its episode: the env returned its reset observation 50
    window.advance(torch.tensor([[3.0], [50.0]]), torch.tensor([False, True]))
    assert window.windows[:, :, 0].tolist() == [[1, 2, 3], [50, 50, 50]]
    window.advance(torch.tensor([[4.0], [51.0]]), torch.tensor([False, False]))
    assert window.windows[:, :, 0].tolist() == [[2, 3, 4], [50, 50, 51]]


# ---------------------------------------------------------------------------------------
# Replay buffer: windows by index, episode boundaries, wrap-around
# ---------------------------------------------------------------------------------------
def fill_buffer(script, capacity, episode_lengths, num_envs=2, steps=40, context_len=4):
    """Each env runs episodes of its own length; obs encodes (env, episode, step)."""
    rb = script.ReplayBuffer(capacity, obs_dim=3, act_dim=1, num_envs=num_envs, device=torch.device("cpu"))
    ep_ids = torch.arange(num_envs)
    ep_steps = torch.zeros(num_envs, dtype=torch.long)
    for _ in range(steps):
        obs = torch.stack([torch.arange(num_envs).float(), ep_ids.float(), ep_steps.float()], 1)
        next_obs = obs + torch.tensor([0.0, 0.0, 1.0])
        done = ep_steps + 1 == torch.tensor(episode_lengths)
        rb.add(obs, next_obs, torch.zeros(num_envs, 1), torch.zeros(num_envs), torch.zeros(num_envs), ep_ids, ep_steps)
        ep_steps = torch.where(done, 0, ep_steps + 1)
        ep_ids = torch.where(done, ep_ids + num_envs, ep_ids)
    return rb


def check_windows(rb, idx, context_len):
    slots = rb.window_slots(idx, context_len)
    windows = rb.obs[slots]
    for b, i in enumerate(idx.tolist()):
        env, episode, step = rb.obs[i].tolist()
        w = windows[b]
        # never another env's or another episode's observation
        assert (w[:, 0] == env).all() and (w[:, 1] == episode).all()
        steps = w[:, 2].tolist()
        assert steps[-1] == step
        assert steps == sorted(steps)  # oldest first
        yield steps


def test_replay_windows_never_cross_episodes_and_pad_at_start(script):
    rb = fill_buffer(script, capacity=1000, episode_lengths=[5, 7])
    idx = torch.arange(rb.size)
    for steps in check_windows(rb, idx, context_len=4):
        s = int(steps[-1])
        expected = [max(s - k, 0) for k in (3, 2, 1, 0)]  # left padding with o_0
        assert steps == expected


def test_replay_wraparound_pads_with_earliest_surviving_obs(script):
    # One env, one long episode, capacity 6: only the 6 newest steps survive.
    rb = fill_buffer(script, capacity=6, episode_lengths=[1000], num_envs=1, steps=20)
    assert rb.size == 6
    idx = torch.arange(6)
    oldest = min(rb.obs[:, 2].tolist())
    for steps in check_windows(rb, idx, context_len=4):
        s = int(steps[-1])
        assert steps == [max(s - k, oldest) for k in (3, 2, 1, 0)]
    assert oldest == 14


def test_replay_wraparound_with_several_envs_keeps_episode_ids(script):
    rb = fill_buffer(script, capacity=10, episode_lengths=[3, 4], num_envs=2, steps=33)
    assert rb.capacity == 10 and rb.size == 10
    list(check_windows(rb, torch.arange(10), context_len=4))


def test_replay_capacity_rounds_up_to_a_multiple_of_num_envs(script):
    rb = script.ReplayBuffer(10, 3, 1, num_envs=3, device=torch.device("cpu"))
    assert rb.capacity == 12


def test_replay_sample_next_window_is_shifted_window(script):
    torch.manual_seed(0)
    rb = fill_buffer(script, capacity=1000, episode_lengths=[5, 7])
    batch = rb.sample(64, context_len=4)
    assert torch.equal(batch.next_windows[:, :-1], batch.windows[:, 1:])
    assert torch.equal(batch.next_windows[:, -1], batch.next_obs)
    assert torch.equal(batch.windows[:, -1], batch.obs)


def test_episode_end_stores_true_final_obs_not_reset_obs(script, tmp_path):
    # Real gymnasium env with 7-step episodes: the final transition's o_{t+1} must be the
    # terminal observation, and the returned next obs the reset one.
    import tests.envs  # noqa: F401

    envs = script.VecEnv("tests.envs:ShortPendulum-v0", "gymnasium", 1, "", torch.device("cpu"))
    obs = envs.reset(seed=0)
    for t in range(7):
        next_obs, final_obs, _, terminated, done, finished = envs.step(torch.zeros(1, 1))
        if t < 6:
            assert not done.any() and torch.equal(next_obs, final_obs)
    assert done.all() and finished and finished[0][1]["length"] == 7
    assert not torch.allclose(next_obs, final_obs)
    assert terminated.item() == 0  # truncation, not termination: bootstrap through it
    envs.close()


# ---------------------------------------------------------------------------------------
# Trajectory buffer and behaviour cloning
# ---------------------------------------------------------------------------------------
def test_bc_round_trains_transformer_updates_target_per_step_and_clears_T(script):
    torch.manual_seed(0)
    args = tiny_args(script, bc_epochs=3, bc_batch_size=4)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    T = script.TrajectoryBuffer(args.bc_frequency + 1, args.context_len, 5, 2, torch.device("cpu"))
    T.add(torch.randn(10, 3, 5), torch.rand(10, 2) * 2 - 1)
    before = [p.clone() for p in learner.transformer.parameters()]
    target_before = [p.clone() for p in learner.transformer_target.parameters()]
    stats = script.bc_round(learner, T, args, script.LossMonitor(torch.device("cpu")))
    assert stats["bc_steps"] == 3 * 3  # 3 passes of ceil(10 / 4) minibatches
    assert T.size == 0
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.transformer.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(target_before, learner.transformer_target.parameters()))
    assert torch.isfinite(stats["bc_loss_fresh"]) and torch.isfinite(stats["bc_loss"])
    assert not learner.transformer.training  # back in eval mode for acting


def test_bc_reduces_loss_on_fixed_data(script):
    torch.manual_seed(0)
    args = tiny_args(script, bc_epochs=50, bc_batch_size=16, bc_frequency=64)
    learner = script.Learner(args, obs_dim=4, act_dim=2, device=torch.device("cpu"))
    windows = torch.randn(64, 3, 4)
    labels = torch.tanh(windows[:, -1, :2] + 0.5 * windows[:, 0, 2:])
    losses = []
    for _ in range(3):
        T = script.TrajectoryBuffer(65, 3, 4, 2, torch.device("cpu"))
        T.add(windows, labels)
        losses.append(script.bc_round(learner, T, args, script.LossMonitor(torch.device("cpu")))["bc_loss_fresh"].item())
    assert losses[-1] < 0.5 * losses[0]


def test_trajectory_buffer_overflow_is_an_error(script):
    T = script.TrajectoryBuffer(4, 2, 3, 1, torch.device("cpu"))
    T.add(torch.zeros(4, 2, 3), torch.zeros(4, 1))
    with pytest.raises(RuntimeError):
        T.add(torch.zeros(1, 2, 3), torch.zeros(1, 1))


# ---------------------------------------------------------------------------------------
# Stage hand-over
# ---------------------------------------------------------------------------------------
def test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor(script):
    torch.manual_seed(0)
    args = tiny_args(script, stage2_actor_lr=1.234e-4)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    # give the critic optimizer some state
    loss = learner.qf1(torch.randn(8, 5), torch.randn(8, 2)).pow(2).mean()
    loss.backward()
    learner.q_optimizer.step()
    critics = {n: {k: v.clone() for k, v in getattr(learner, n).state_dict().items()}
               for n in ("qf1", "qf2", "qf1_target", "qf2_target")}
    q_opt_state = {k: v["exp_avg"].clone() for k, v in learner.q_optimizer.state_dict()["state"].items()}
    transformer = {k: v.clone() for k, v in learner.transformer.state_dict().items()}
    learner.hand_over(args.stage2_actor_lr)
    assert learner.actor is None and learner.actor_target is None and learner.actor_optimizer is None
    for n, state in critics.items():
        for k, v in getattr(learner, n).state_dict().items():
            assert torch.equal(v, state[k]), f"{n}.{k} changed at hand-over"
    for k, v in learner.q_optimizer.state_dict()["state"].items():
        assert torch.equal(v["exp_avg"], q_opt_state[k])
    for k, v in learner.transformer.state_dict().items():
        assert torch.equal(v, transformer[k])
    assert learner.transformer_optimizer.state_dict()["state"] == {}  # fresh Adam
    assert learner.transformer_optimizer.param_groups[0]["lr"] == pytest.approx(1.234e-4)


# ---------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------
def test_checkpoint_round_trip_restores_everything(script, tmp_path):
    torch.manual_seed(0)
    args = tiny_args(script)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    loss = learner.qf1(torch.randn(8, 5), torch.randn(8, 2)).pow(2).mean()
    loss.backward()
    learner.q_optimizer.step()
    rb = fill_buffer(script, capacity=30, episode_lengths=[5, 7])
    path = str(tmp_path / "ck" / "a.pt")
    from dataclasses import asdict

    state = {"format": script.CHECKPOINT_FORMAT, "script": script.SCRIPT_NAME, "args": asdict(args),
             "run": {"global_step": 7}, "learner": learner.state_dict(), "rng": {"torch": torch.get_rng_state()},
             "buffers": {"replay": rb.state_dict(), "stage": 1}}
    script.save_checkpoint(path, state)
    assert os.listdir(tmp_path / "ck") == ["a.pt"]  # no temp file left behind
    loaded = script.load_checkpoint(path)  # weights_only=True inside
    other = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    other.load_state_dict(loaded["learner"])
    for name in script.Learner.MODULES:
        for (k, v), (_, w) in zip(getattr(learner, name).state_dict().items(), getattr(other, name).state_dict().items()):
            assert torch.equal(v, w), f"{name}.{k}"
    assert other.q_optimizer.state_dict()["state"].keys() == learner.q_optimizer.state_dict()["state"].keys()
    rb2 = script.ReplayBuffer(30, 3, 1, 2, torch.device("cpu"))
    rb2.load_state_dict(loaded["buffers"]["replay"])
    assert rb2.pos == rb.pos and rb2.size == rb.size and torch.equal(rb2.obs, rb.obs)
    assert loaded["run"]["global_step"] == 7


def test_load_checkpoint_rejects_missing_and_foreign_files(script, tmp_path):
    with pytest.raises(script.UsageError, match="not found"):
        script.load_checkpoint(str(tmp_path / "missing.pt"))
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(script.UsageError, match="not a checkpoint"):
        script.load_checkpoint(str(tmp_path / "other.pt"))
    (tmp_path / "garbage.pt").write_text("not a checkpoint")
    with pytest.raises(script.UsageError, match="cannot read"):
        script.load_checkpoint(str(tmp_path / "garbage.pt"))
    torch.save({"format": script.CHECKPOINT_FORMAT, "script": "some_other_script"}, tmp_path / "x.pt")
    with pytest.raises(script.UsageError, match="written by"):
        script.load_checkpoint(str(tmp_path / "x.pt"))


def test_resolve_args_takes_checkpoint_settings_and_refuses_conflicts(script):
    from dataclasses import asdict

    saved = asdict(script.Args(context_len=5, d_model=64, learning_rate=1e-3, stage1_steps=10))
    args = script.resolve_args(script.Args(), set(), saved, cuda=False)
    assert args.context_len == 5 and args.d_model == 64 and args.learning_rate == 1e-3
    assert args.stage1_steps == script.Args().stage1_steps  # run length from the command line
    args = script.resolve_args(script.Args(stage2_actor_lr=1e-5), {"stage2_actor_lr"}, saved, cuda=False)
    assert args.stage2_actor_lr == 1e-5
    with pytest.raises(script.UsageError, match="context-len 3 conflicts"):
        script.resolve_args(script.Args(context_len=3), {"context_len"}, saved, cuda=False)
    with pytest.raises(script.UsageError, match="env-id"):
        script.resolve_args(script.Args(env_id="Hopper-v4"), {"env_id"}, saved, cuda=False)


def test_explicit_flags_parses_the_command_line(script):
    given = script.explicit_flags(["--env-id", "X", "--context_len=4", "--no-ascent", "--seed", "3", "pos"])
    assert given == {"env_id", "context_len", "ascent", "seed"}


# ---------------------------------------------------------------------------------------
# Stage switch rules
# ---------------------------------------------------------------------------------------
def test_switch_rules(script):
    A = script.Args
    assert "budget" in script.switch_reason(A(stage1_steps=100), 100, [])
    assert script.switch_reason(A(stage1_steps=100), 50, [1.0]) is None
    assert "threshold" in script.switch_reason(A(stage1_steps=100, switch_threshold=5.0), 50, [1.0, 5.0])
    # no switch rule fires while stage 2 is off: stage 1 runs its whole budget
    assert script.switch_reason(A(stage1_steps=100, stage2_steps=0, switch_threshold=5.0), 50, [9.0]) is None
    plateau = A(stage1_steps=100, switch_patience=2, switch_min_delta=0.5)
    assert script.switch_reason(plateau, 50, [1.0, 3.0, 3.2, 3.4]) is not None  # best 3.0, no gain of 0.5 in 2
    assert script.switch_reason(plateau, 50, [1.0, 3.0, 3.2, 3.6]) is None
    assert script.switch_reason(plateau, 50, [1.0, 3.0]) is None  # not enough evaluations yet


# ---------------------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------------------
def test_same_seed_same_networks_and_samples(script):
    def build():
        torch.manual_seed(123)
        learner = script.Learner(tiny_args(script), obs_dim=5, act_dim=2, device=torch.device("cpu"))
        rb = fill_buffer(script, capacity=100, episode_lengths=[5, 7])
        return learner, rb.sample(16, 3)

    (l1, b1), (l2, b2) = build(), build()
    for name in script.Learner.MODULES:
        for v, w in zip(getattr(l1, name).state_dict().values(), getattr(l2, name).state_dict().values()):
            assert torch.equal(v, w)
    assert torch.equal(b1.windows, b2.windows) and torch.equal(b1.actions, b2.actions)


def test_loss_monitor_flags_non_finite_losses(script):
    monitor = script.LossMonitor(torch.device("cpu"))
    monitor.watch("qf_loss", torch.tensor(1.0))
    monitor.watch("actor_loss", torch.tensor(-3.0))
    assert script.LossMonitor.bad(monitor.sums.numpy()) == []
    monitor.watch("bc_loss", torch.tensor(float("nan")))
    monitor.watch("bc_loss", torch.tensor(2.0))  # a later finite loss does not hide it
    assert script.LossMonitor.bad(monitor.sums.numpy()) == ["bc_loss"]
    monitor.watch("qf_loss", torch.tensor(float("inf")))
    assert script.LossMonitor.bad(monitor.sums.numpy()) == ["qf_loss", "bc_loss"]
