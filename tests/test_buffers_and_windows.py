"""Buffers, windows and behaviour cloning: acting windows, replay windows gathered by index across episode ends
and the ring's wrap, the true final observation, T and the BC round, and what a real run stores and labels.
"""

import pytest
import torch

from tests.conftest import Capture, gym_vec_env, load_checkpoint_file, run_script, scalars, soft_update_parameters, steps_of
from tests.helpers import check_counter_windows, check_windows, fill_buffer, tiny_args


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


@pytest.mark.parametrize("n_layers", [1, 2])
@pytest.mark.parametrize("norm_first", [True, False])  # post-LN: a layer it does not repeat, the full encoder runs
def test_encode_last_token_equals_the_full_encoder_at_the_last_token(script, n_layers, norm_first):
    torch.manual_seed(0)
    layer = torch.nn.TransformerEncoderLayer(16, 2, 32, 0.0, batch_first=True, norm_first=norm_first)
    encoder = torch.nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
    mask = torch.nn.Transformer.generate_square_subsequent_mask(4)
    x = torch.randn(8, 4, 16)
    grads = []
    for encode in (lambda: encoder(x, mask=mask, is_causal=True)[:, -1], lambda: script.encode_last_token(encoder, x, mask)):
        encoder.zero_grad()
        out = encode()
        (out * torch.arange(16.0)).sum().backward()
        grads.append((out.detach(), [p.grad.clone() for p in encoder.parameters()]))
    (full, full_grads), (last, last_grads) = grads
    assert torch.allclose(full, last, atol=1e-5)
    for g_full, g_last in zip(full_grads, last_grads):
        assert torch.allclose(g_full, g_last, atol=1e-5)
    # the last token still reads every earlier one
    x2 = x.clone()
    x2[:, 0] += torch.randn(16)  # not a constant: LayerNorm would hide it
    assert not torch.allclose(script.encode_last_token(encoder, x2, mask), last, atol=1e-4)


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

    envs = gym_vec_env(script, "tests.envs:ShortPendulum-v0", 1)
    envs.reset(seed=0)
    for t in range(7):
        next_obs, final_obs, _, terminated, done, finished = envs.step(torch.zeros(1, 1))
        if t < 6:
            assert not done.any() and torch.equal(next_obs, final_obs)
    assert done.all() and finished and finished[0][1]["length"] == 7
    assert not torch.allclose(next_obs, final_obs)
    assert terminated.item() == 0  # truncation, not termination: bootstrap through it
    envs.close()


def test_bc_round_trains_transformer_updates_target_per_step_and_clears_T(script, spec, monkeypatch):
    torch.manual_seed(0)
    args = tiny_args(script, bc_epochs=3, bc_batch_size=4)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    label_dim = spec["label_dim"](2)
    T = script.TrajectoryBuffer(args.bc_frequency + 1, args.context_len, 5, label_dim, torch.device("cpu"))
    T.add(torch.randn(10, 3, 5), torch.rand(10, label_dim) * 2 - 1)
    before = [p.clone() for p in learner.transformer.parameters()]
    # Every soft update of the target transformer moves it by exactly tau toward the online one.
    target_updates = []
    original = script.soft_update

    def checked_soft_update(learner, names, tau):
        target, online = soft_update_parameters(learner, names)
        expected = [t + tau * (o - t) for t, o in zip(target, online)]
        original(learner, names, tau)
        if tuple(names) == ("transformer",):
            assert tau == args.tau
            for t, e in zip(target, expected):
                torch.testing.assert_close(t, e, rtol=0, atol=1e-6)
            target_updates.append(1)

    monkeypatch.setattr(script, "soft_update", checked_soft_update)
    stats = script.bc_round(learner, T, args)
    assert stats["bc_steps"] == 3 * 3  # 3 passes of ceil(10 / 4) minibatches
    # Alg. 3, line 5: after every BC step (SAC has no target actor: nothing to update)
    assert len(target_updates) == (stats["bc_steps"] if spec["bc_target_updates"] else 0)
    assert T.size == 0
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.transformer.parameters()))
    assert torch.isfinite(stats["bc_loss_fresh"]) and torch.isfinite(stats["bc_loss"])
    assert not learner.transformer.training  # back in eval mode for acting


def test_bc_reduces_loss_on_fixed_data(script, spec):
    torch.manual_seed(0)
    args = tiny_args(script, bc_epochs=50, bc_batch_size=16, bc_frequency=64)
    learner = script.Learner(args, obs_dim=4, act_dim=2, device=torch.device("cpu"))
    windows = torch.randn(64, 3, 4)
    labels = torch.tanh(windows[:, -1, :2] + 0.5 * windows[:, 0, 2:])
    labels = labels.repeat(1, spec["label_dim"](2) // 2)  # SAC: the same targets for mean and log-std
    losses = []
    for _ in range(3):
        T = script.TrajectoryBuffer(65, 3, 4, labels.shape[1], torch.device("cpu"))
        T.add(windows, labels)
        losses.append(script.bc_round(learner, T, args)["bc_loss_fresh"].item())
    assert losses[-1] < 0.5 * losses[0]


def test_trajectory_buffer_overflow_is_an_error(script):
    T = script.TrajectoryBuffer(4, 2, 3, 1, torch.device("cpu"))
    T.add(torch.zeros(4, 2, 3), torch.zeros(4, 1))
    with pytest.raises(RuntimeError):
        T.add(torch.zeros(1, 2, 3), torch.zeros(1, 1))


def test_replay_wraparound_never_joins_episodes_whose_steps_line_up(script):
    """Short episodes in a small ring: an overwritten slot can hold another episode at the very step a window
    expects, so only the episode id keeps it out."""
    for capacity, lengths, num_envs in ((6, [3], 1), (8, [4, 2], 2)):
        rb = fill_buffer(script, capacity=capacity, episode_lengths=lengths, num_envs=num_envs, steps=33)
        list(check_windows(rb, torch.arange(rb.size), context_len=4))


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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
