"""Unit tests of the shared mechanisms, run on every script (imported as a module)."""

import copy
import os
import types

import pytest
import torch

from tests.conftest import assert_state_equal, gym_vec_env


def tiny_args(script, **overrides):
    values = dict(
        context_len=3,
        d_model=16,
        n_layers=1,
        n_heads=2,
        d_ff=32,
        hidden_dim=32,
        bc_epochs=2,
        bc_batch_size=4,
        bc_frequency=10,
        tau=0.5,
        stage2_carry_transitions=0,  # resolve_args fills the default; the unit tests of other mechanisms carry nothing
    )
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


@pytest.mark.parametrize("n_layers", [1, 2])
def test_encode_last_token_equals_the_full_encoder_at_the_last_token(script, n_layers):
    torch.manual_seed(0)
    layer = torch.nn.TransformerEncoderLayer(16, 2, 32, 0.0, batch_first=True, norm_first=True)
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


# ---------------------------------------------------------------------------------------
# Trajectory buffer and behaviour cloning
# ---------------------------------------------------------------------------------------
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

    def checked_soft_update(target, online, tau):
        expected = [t + tau * (o - t) for t, o in zip(target, online)]
        original(target, online, tau)
        if target is getattr(learner, "transformer_target_params", None):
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


# ---------------------------------------------------------------------------------------
# Stage hand-over
# ---------------------------------------------------------------------------------------
def test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor(script):
    torch.manual_seed(0)
    args = tiny_args(script, stage2_actor_lr=1.234e-4)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=torch.device("cpu"))
    # give the critic optimizer some state
    # The critics read o_t, or the window w_t where they are sequence models (the LSTM script's).
    shape = (8, args.context_len, 5) if script.SCRIPT_NAME == "td3_accel_lstm_pomdp" else (8, 5)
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
    learner.hand_over(args.stage2_actor_lr)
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


# ---------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------
def checkpoint_parts(script, args):
    """What write_checkpoint reads, for a 5-entry observation and 2 actions."""
    device = torch.device("cpu")
    envs = types.SimpleNamespace(reset=lambda seed: torch.zeros(1, 5), num_envs=1)
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=device)
    rollout = script.Rollout(envs, args.context_len, seed=0, first_episode_id=0)
    return script.RunState(), learner, script.ReplayBuffer(10, 5, 2, 1, device), rollout


def test_write_checkpoint_is_atomic_loads_weights_only_and_refuses_a_non_finite_state(script, tmp_path):
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("frames: tests/test_rgb.py checks the image checkpoints")
    args = tiny_args(script)
    run, learner, rb, rollout = checkpoint_parts(script, args)
    path = script.write_checkpoint(str(tmp_path / "checkpoints" / "ok.pt"), args, run, learner, rb, rollout, [])
    assert os.listdir(tmp_path / "checkpoints") == ["ok.pt"]  # no temp file left behind
    assert script.load_checkpoint(path)["run"]["next_episode_id"] == 1
    learner.monitor.watch("qf_loss", torch.tensor(float("nan")))
    with pytest.raises(script.NonFiniteLoss):
        script.write_checkpoint(str(tmp_path / "checkpoints" / "poisoned.pt"), args, run, learner, rb, rollout, [])
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["ok.pt"]
    state = {"format": script.CHECKPOINT_FORMAT, "script": script.SCRIPT_NAME}
    torch.save({**state, "evil": types.SimpleNamespace()}, tmp_path / "pickled.pt")
    with pytest.raises(script.UsageError, match="cannot read"):  # weights_only refuses arbitrary objects
        script.load_checkpoint(str(tmp_path / "pickled.pt"))


def test_replay_buffer_state_round_trips(script):
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("frames: tests/test_rgb.py round-trips the image buffer")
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
    torch.save({"format": script.CHECKPOINT_FORMAT, "script": "some_other_script"}, tmp_path / "x.pt")
    with pytest.raises(script.UsageError, match="written by"):
        script.load_checkpoint(str(tmp_path / "x.pt"))


def test_the_start_line_names_a_baseline_instead_of_its_unused_settings(script):
    two_stage = script.plan_line(script.Args(stage1_steps=100, stage2_steps=50, stage2_carry_transitions=7))
    assert "stage 1: 100 steps, BC" in two_stage and "stage 2: 50 steps" in two_stage
    assert "carries up to 7 stage-1 transitions" in two_stage
    alone = script.plan_line(script.Args(stage1_steps=100, stage2_steps=0, bc_epochs=0, stage2_carry_transitions=7))
    assert alone == "stage 1: 100 steps, no BC; stage 2: none (the accelerator alone)"
    scratch = script.plan_line(script.Args(stage1_steps=0, stage2_steps=50, stage2_carry_transitions=7))
    assert scratch.startswith("stage 1: none (the transformer learns from scratch); stage 2: 50 steps")
    assert "carries" not in scratch
    # Each says the actor learning rate it trains at: the pretrained transformer's, or learning_rate from scratch.
    args = dict(learning_rate=1e-3, stage2_actor_lr=2e-5, stage2_carry_transitions=7)
    assert "actor lr 2e-05" in script.plan_line(script.Args(stage1_steps=100, stage2_steps=50, **args))
    assert "actor lr 0.001" in script.plan_line(script.Args(stage1_steps=0, stage2_steps=50, **args))


class ScriptedEnvs:
    """Eval envs whose env i ends an episode every period[i] steps; episode k of env i has return 100 * i + k."""

    def __init__(self, periods, obs_dim=3):
        self.num_envs, self.periods, self.obs_dim, self.t = len(periods), periods, obs_dim, 0
        self.episodes = [0] * len(periods)

    def reset(self, seed):
        self.t = 0
        return torch.zeros(self.num_envs, self.obs_dim)

    def step(self, actions, host_actions=None):
        self.t += 1
        done = torch.tensor([self.t % p == 0 for p in self.periods])
        finished = []
        for i in done.nonzero().flatten().tolist():
            finished.append((i, {"return": float(100 * i + self.episodes[i]), "length": self.periods[i]}))
            self.episodes[i] += 1
        obs = torch.zeros(self.num_envs, self.obs_dim)
        return obs, obs, torch.zeros(self.num_envs), torch.zeros(self.num_envs), done, finished


def test_evaluation_runs_each_envs_share_fixed_in_advance_not_the_first_episodes_to_end(script):
    """5 episodes on 3 envs: envs 0 and 1 run 2, env 2 runs 1, however fast env 2's episodes end (keeping the first
    to finish would favour short episodes: early failures on a task that terminates)."""
    if script.SCRIPT_NAME == "sac_accel_rgb":
        pytest.skip("frames: tests/test_rgb.py evaluates on ManiSkill")
    envs = ScriptedEnvs(periods=[5, 3, 1])
    episodes = script.evaluate(lambda windows: torch.zeros(len(windows), 1), envs, 5, 2, seed=0)
    assert sorted(e["return"] for e in episodes) == [0, 1, 100, 101, 200]


def test_a_maniskill_task_without_a_success_signal_is_evaluated_by_return(script):
    """ManiSkill's episode metrics hold success_* only for tasks that define success: the stats then carry the
    return and length alone, and the switch rules compare returns."""
    if not hasattr(script.VecEnv, "_step_maniskill"):
        pytest.skip(f"{script.SCRIPT_NAME} steps no state-vector ManiSkill env (tests/test_rgb.py has its own)")

    class NoSuccessEnvs:
        def step(self, actions):
            done = torch.tensor([True, False])
            info = {"final_info": {"episode": {"return": torch.tensor([3.0, 0.0]), "episode_len": torch.tensor([50, 0])}},
                    "_final_info": done, "final_observation": torch.ones(2, 4)}  # fmt: skip
            return torch.zeros(2, 4), torch.zeros(2), torch.zeros(2, dtype=torch.bool), done, info

    envs = object.__new__(script.VecEnv)
    envs.envs, envs.device, envs.family = NoSuccessEnvs(), torch.device("cpu"), "maniskill"
    *_, finished = envs._step_maniskill(torch.zeros(2, 1))
    assert finished == [(0, {"return": 3.0, "length": 50})]
    assert script.eval_metric(finished[0][1]) == 3.0
    assert script.eval_metric({"return": 3.0, "success_once": 0.5}) == 0.5


def test_stage1_evaluates_the_transformer_only_once_bc_has_trained_it(script):
    args = tiny_args(script)
    learner = script.Learner(args, 5 if script.SCRIPT_NAME != "sac_accel_rgb" else 3, 2, torch.device("cpu"))
    assert list(learner.policies(stage1=True, bc_steps=0)) == ["accelerator"]
    assert list(learner.policies(stage1=True, bc_steps=3)) == ["transformer", "accelerator"]
    learner.hand_over(args.stage2_actor_lr)
    assert list(learner.policies(stage1=False, bc_steps=0)) == ["transformer"]  # from scratch


def test_resolve_args_takes_checkpoint_settings_and_refuses_conflicts(script):
    from dataclasses import asdict

    saved = asdict(script.Args(context_len=5, d_model=64, learning_rate=1e-3, stage1_steps=10))
    args, _, _ = script.resolve_args(script.Args(), set(), saved, cuda=False)
    assert args.context_len == 5 and args.d_model == 64 and args.learning_rate == 1e-3
    assert args.stage1_steps == 10  # run length from the checkpoint too, unless given
    args, _, _ = script.resolve_args(script.Args(stage1_steps=99), {"stage1_steps"}, saved, cuda=False)
    assert args.stage1_steps == 99
    args, _, _ = script.resolve_args(script.Args(device="cpu"), {"device"}, {**saved, "device": "cuda"}, cuda=False)
    assert args.device == "cpu"  # machine settings always from the command line
    args, _, _ = script.resolve_args(script.Args(stage2_actor_lr=1e-5), {"stage2_actor_lr"}, saved, cuda=False)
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
    # A flat plateau switches: an eval that only equals the best is no improvement (Keras EarlyStopping).
    flat = A(stage1_steps=100, switch_patience=2, switch_min_delta=0.0)
    assert "plateau" in script.switch_reason(flat, 50, [0.5, 1.0, 1.0, 1.0])
    assert script.switch_reason(flat, 50, [0.5, 1.0, 1.0, 1.01]) is None
    plateau = A(stage1_steps=100, switch_patience=2, switch_min_delta=0.5)
    assert script.switch_reason(plateau, 50, [1.0, 3.0, 3.2, 3.4]) is not None  # best 3.0, no gain of 0.5 in 2
    assert script.switch_reason(plateau, 50, [1.0, 3.0, 3.2, 3.6]) is None
    assert script.switch_reason(plateau, 50, [1.0, 3.0]) is None  # not enough evaluations yet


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


def test_parse_args_folds_tyro_errors_into_one_line(script):
    with pytest.raises(script.UsageError, match=r"^Error parsing --seed: invalid literal for int\(\)"):
        script.parse_args(["--seed", "abc"])
    with pytest.raises(script.UsageError, match="invalid choice 'gpu' for argument '--device'"):
        script.parse_args(["--device", "gpu"])
    with pytest.raises(script.UsageError, match="Unrecognized options: --no-such-flag"):
        script.parse_args(["--no-such-flag", "1"])
    assert script.parse_args(["--seed", "3"]).seed == 3


def test_replay_wraparound_never_joins_episodes_whose_steps_line_up(script):
    """Short episodes in a small ring: an overwritten slot can hold another episode at the very step a window
    expects, so only the episode id keeps it out."""
    for capacity, lengths, num_envs in ((6, [3], 1), (8, [4, 2], 2)):
        rb = fill_buffer(script, capacity=capacity, episode_lengths=lengths, num_envs=num_envs, steps=33)
        list(check_windows(rb, torch.arange(rb.size), context_len=4))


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
