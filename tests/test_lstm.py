"""What only td3_accel_lstm_pomdp.py has: the POMDP observation mask and its index table, the LSTM actor and
critics on windows (stage 1 samples its replay windows by index too), dropout and train/eval modes, gradient
clipping, and the mask's bad input."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import td3_accel_lstm_pomdp as lstm
from tests.conftest import REPO, SCRIPTS, Capture, load_checkpoint_file, run_script, scalars

CPU = torch.device("cpu")
TINY = [flag for flag in SCRIPTS["td3_accel_lstm_pomdp"]["tiny"]]
TINY_UNMASKED = TINY[: TINY.index("--obs-indices")] + TINY[TINY.index("--obs-indices") + 2 :]  # the table's mask


@pytest.fixture(autouse=True)
def in_tmp_path(tmp_path, monkeypatch):
    """MuJoCo writes its model warnings to MUJOCO_LOG.TXT in the working directory: keep them out of the repo."""
    monkeypatch.chdir(tmp_path)


def tiny_args(**overrides):
    values = dict(context_len=4, d_model=16, n_layers=1, n_heads=2, d_ff=32, hidden_dim=16, lstm_dropout=0.0)
    values.update(overrides)
    return lstm.Args(**values)


# ---------------------------------------------------------------------------------------
# The index table, checked against the unmasked observation and the simulator state
# ---------------------------------------------------------------------------------------
def state_parts(env_id, env):
    """What gymnasium puts in the observation, from the simulator: qpos without the root's x (Ant: x and y),
    then qvel (Hopper and Walker2d clip it to +-10)."""
    data = env.unwrapped.data
    positions = data.qpos.flatten()[2 if env_id.startswith("Ant") else 1 :]
    velocities = data.qvel.flatten()
    if env_id.startswith(("Hopper", "Walker2d")):
        velocities = np.clip(velocities, -10, 10)
    return positions, velocities


def masked_env(env_id, keep, obs_indices=None):
    """An env wrapped as the script wraps each of its envs, and the entries it keeps."""
    env = gym.make(env_id)
    kept = lstm.pomdp_indices(env_id, keep, obs_indices, env.observation_space.shape[0])
    return lstm.mask_observations(env, kept), kept


@pytest.mark.parametrize("keep", ["velocities", "positions"])
@pytest.mark.parametrize("env_id", list(lstm.POMDP_LAYOUTS))
def test_mask_keeps_exactly_the_table_entries(env_id, keep):
    size, positions, velocities = lstm.POMDP_LAYOUTS[env_id]
    kept = list(velocities if keep == "velocities" else positions)
    raw, (masked, mask_kept) = gym.make(env_id), masked_env(env_id, keep)
    assert raw.observation_space.shape == (size,)
    assert masked.observation_space.shape == (len(kept),)
    assert np.array_equal(masked.observation_space.low, raw.observation_space.low[kept])
    assert mask_kept == tuple(kept)
    obs, _ = raw.reset(seed=3)
    masked_obs, _ = masked.reset(seed=3)
    rng = np.random.default_rng(0)
    for t in range(6):
        # the table's parts are the simulator's positions and velocities ...
        qpos, qvel = state_parts(env_id, raw)
        np.testing.assert_allclose(obs[list(positions)], qpos)
        np.testing.assert_allclose(obs[list(velocities)], qvel)
        if env_id == "Ant-v5":  # ... and what neither holds is Ant-v5's contact forces, which both masks drop
            np.testing.assert_allclose(obs[27:], raw.unwrapped.contact_forces[1:].flatten())
            assert size == 27 + 78
        else:
            assert sorted([*positions, *velocities]) == list(range(size))
        # ... and the masked env returns exactly those entries of the unmasked observation, in order
        assert masked_obs.shape == (len(kept),) and masked_obs.dtype == obs.dtype
        np.testing.assert_array_equal(masked_obs, obs[kept])
        action = rng.uniform(-1, 1, raw.action_space.shape)
        obs, *_ = raw.step(action)
        masked_obs, *_ = masked.step(action)
    raw.close()
    masked.close()


def test_velocities_are_the_paper_default_and_all_turns_the_mask_off():
    assert lstm.Args().pomdp_keep == "velocities"
    envs = lstm.make_vec_env(lstm.Args(env_id="HalfCheetah-v4", pomdp_keep="all"), "gymnasium", CPU, 1)
    assert (
        envs.obs_dim == 17
        and envs.note
        == "  observation (--pomdp-keep all): entries 0,1,2,3,4,5,6,7,8,9,10,11,12,13,14,15,16 of 17, size 17 -> 17"
    )
    envs.close()
    args = lstm.Args(env_id="Walker2d-v5", obs_indices="0,2,3,4,16")  # --obs-indices wins over the table
    envs = lstm.make_vec_env(args, "gymnasium", CPU, 1)
    assert envs.obs_dim == 5 and envs.note == "  observation (--obs-indices): entries 0,2,3,4,16 of 17, size 17 -> 5"
    envs.close()


@pytest.mark.filterwarnings("ignore::UserWarning")  # check_env's advice to check the raw env, not the masked one
@pytest.mark.parametrize("env_id", list(lstm.POMDP_LAYOUTS))
def test_every_masked_table_env_passes_gymnasiums_env_checker(env_id):
    """check_env, whose spec check rebuilds the masked env from env.spec (the wrapper records its arguments)."""
    from gymnasium.utils.env_checker import check_env

    env, _ = masked_env(env_id, "velocities")
    try:
        check_env(env, skip_render_check=True)
        rebuilt = gym.make(env.spec)
        assert rebuilt.observation_space == env.observation_space
        rebuilt.close()
    finally:
        env.close()


def test_masked_vector_env_has_the_reduced_shape_everywhere():
    """Resets, steps and the true final observation of an episode end: all masked (each env is wrapped before
    it is vectorized)."""
    envs = lstm.make_vec_env(lstm.Args(env_id="Hopper-v4"), "gymnasium", CPU, 2)
    assert envs.obs_dim == 6 and envs.envs.single_observation_space.shape == (6,)
    assert envs.reset(seed=0).shape == (2, 6)
    ended = False
    for _ in range(200):  # Hopper falls within a few dozen steps of full-force actions
        next_obs, final_obs, _, terminated, done, _ = envs.step(torch.ones(2, 3))
        assert next_obs.shape == final_obs.shape == (2, 6)
        if done.any():
            i = int(torch.nonzero(done)[0])
            assert terminated[i] == 1 and not torch.equal(next_obs[i], final_obs[i])
            ended = True
            break
    assert ended
    envs.close()


# ---------------------------------------------------------------------------------------
# The LSTM networks read whole windows, with no state carried between calls
# ---------------------------------------------------------------------------------------
def test_critic_and_actor_read_the_whole_window():
    torch.manual_seed(0)
    learner = lstm.Learner(tiny_args(), obs_dim=5, act_dim=2, device=CPU)
    windows, actions = torch.randn(8, 4, 5), torch.rand(8, 2) * 2 - 1
    earlier = windows.clone()
    earlier[:, 0] += 1.0  # the oldest observation of each window only
    for critic in (learner.qf1, learner.qf2, learner.qf1_target, learner.qf2_target):
        q = critic(windows, actions)
        assert q.shape == (8,)
        assert ((critic(earlier, actions) - q).abs() > 1e-6).all(), "Q ignores the start of the window"
    a = learner.actor(windows)
    assert ((learner.actor(earlier) - a).abs().amax(1) > 1e-6).all(), "the actor ignores the start of the window"
    # no hidden state between calls: the same window gives the same action, alone or in any batch
    torch.testing.assert_close(learner.actor(windows[3:4]), a[3:4], rtol=0, atol=1e-6)
    torch.testing.assert_close(learner.actor(windows.flip(0)).flip(0), a, rtol=0, atol=1e-6)
    assert (learner.qf1.lstm.weight_ih_l0.shape, learner.qf1.lstm.num_layers) == ((4 * 16, 5), 2)
    assert learner.qf1.lstm is not learner.qf2.lstm  # each twin its own LSTM


def test_the_ascent_step_does_not_backpropagate_through_the_critics_lstm():
    """Alg. 4's ascent, like the actor update, encodes the critic's window without a graph (it does not depend on
    the transformer): the critic LSTM gets no gradient, the transformer still ascends."""
    torch.manual_seed(0)
    args = tiny_args(ascent=True, bc_epochs=1, bc_batch_size=8)
    learner = lstm.Learner(args, obs_dim=5, act_dim=2, device=CPU)
    T = lstm.TrajectoryBuffer(8, args.context_len, 5, 2, CPU)
    T.add(torch.randn(8, args.context_len, 5), torch.rand(8, 2) * 2 - 1)
    before = [p.clone() for p in learner.transformer.parameters()]
    stats = lstm.bc_round(learner, T, args)
    assert "ascent_loss" in stats and any(not torch.equal(a, b) for a, b in zip(before, learner.transformer.parameters()))
    assert all(p.grad is None for p in learner.qf1.lstm.parameters()), "the ascent backpropagated into the critic LSTM"


def test_accelerator_buffer_windows_never_cross_episodes(tmp_path, monkeypatch):
    """Stage 1 samples windows of C by index from the accelerator's buffer (one slot per transition): on
    CounterEnv (episodes of 5 and 7 steps) and a 60-slot ring, every window is one episode's consecutive
    observations, left-padded, and the critics and the actor train on exactly those windows."""
    seen = {"windows": 0, "critic": 0, "actor": 0}
    original_sample, original_update = lstm.ReplayBuffer.sample, lstm.td3_update
    batches = []

    def spy_sample(self, batch_size, context_len):
        assert context_len == 4 and self.obs.shape == (60, 3)  # one observation per slot, not a window
        batch = original_sample(self, batch_size, context_len)
        for w, next_obs in zip(batch.windows, batch.next_obs):
            episode, steps = w[:, 0], w[:, 1]
            assert (episode == episode[-1]).all(), f"window crosses episodes: {w.tolist()}"
            diffs = (steps[1:] - steps[:-1]).tolist()
            assert diffs == sorted(diffs) and set(diffs) <= {0.0, 1.0}, f"not consecutive or padded on the right: {w}"
            assert next_obs[0] == episode[-1] and next_obs[1] == steps[-1] + 1
        seen["windows"] += batch_size
        batches.append(batch)
        return batch

    def spy_update(learner, actor, batch, update_count, args):
        # the accelerator's update on the batch just sampled: the critics read its windows, the target actor its
        # next windows, and the actor (in the actor step) its windows
        assert actor == "actor" and batch is batches[-1]
        reads, handles = set(), []
        for name in ("actor", "actor_target", "qf1", "qf2"):
            record = lambda module, a, name=name: reads.add((name, a[0] is batch.windows, a[0] is batch.next_windows))
            handles.append(getattr(learner, name).register_forward_pre_hook(record))
        try:
            stats = original_update(learner, actor, batch, update_count, args)
        finally:
            for handle in handles:
                handle.remove()
        stepped = "actor_loss" in stats
        assert reads == {("actor_target", False, True), ("qf1", True, False), ("qf2", True, False)} | (
            {("actor", True, False)} if stepped else set()
        )
        seen["critic"] += 1
        seen["actor"] += stepped
        return stats

    monkeypatch.setattr(lstm.ReplayBuffer, "sample", spy_sample)
    monkeypatch.setattr(lstm, "td3_update", spy_update)
    argv = ["--env-id", "tests.envs:Counter-v0", "--stage1-steps", "200", "--stage2-steps", "0", *TINY,
            "--buffer-size", "60", "--context-len", "4"]  # fmt: skip
    code, run_dir = run_script(lstm, argv, tmp_path, monkeypatch)
    assert code == 0
    updates = load_checkpoint_file(run_dir, "final")["run"]["update_count"]
    assert updates == 25  # steps 101-200 at the tiny runs' utd 0.25
    assert seen["critic"] == updates and seen["actor"] == updates // 2 and seen["windows"] == updates * 32


# ---------------------------------------------------------------------------------------
# Train and eval modes (cuDNN's LSTM backward needs train mode), gradient clipping
# ---------------------------------------------------------------------------------------
def test_dropout_only_inside_updates_and_critics_always_train(tmp_path, monkeypatch):
    modes = {"acting": set(), "actor_update": set(), "critic_update": set()}
    original_env_step, original_update = lstm.env_step, lstm.td3_update

    live = {}
    Capture(monkeypatch, lstm, "run_stage1", lambda s: live.update(s=s))
    Capture(monkeypatch, lstm, "run_stage2", lambda s: live.update(s=s))

    def spy_env_step(envs, monitor, actions):
        s = live["s"]  # the loop's objects
        if s.run.stage == 1:
            modes["acting"].add((s.learner.actor.training, s.learner.actor_target.training, s.learner.qf1.training))
        return original_env_step(envs, monitor, actions)

    def spy_update(learner, actor, *args):
        # The modes while each step runs: the actor's forward happens in the actor step only (its target computes
        # the critic target); qf1's forward in the critic step only (the actor step reads Q1 by features and value).
        policy = getattr(learner, actor)
        record_actor = lambda *_: modes["actor_update"].add((policy.training, learner.qf1.training))
        record_critic = lambda *_: modes["critic_update"].add(
            (learner.qf1.training, learner.qf2.training, learner.qf1_target.training)
        )
        handles = [policy.register_forward_pre_hook(record_actor), learner.qf1.register_forward_pre_hook(record_critic)]
        try:
            return original_update(learner, actor, *args)
        finally:
            for handle in handles:
                handle.remove()

    monkeypatch.setattr(lstm, "env_step", spy_env_step)
    monkeypatch.setattr(lstm, "td3_update", spy_update)
    argv = ["--env-id", "Pendulum-v1", "--stage1-steps", "200", "--stage2-steps", "100", *TINY]
    code, run_dir = run_script(lstm, argv, tmp_path, monkeypatch)
    assert code == 0
    assert modes["acting"] == {(False, False, True)}  # noise-free labels: the actor acts without dropout
    assert modes["actor_update"] == {(True, True)}  # the LSTM actor (stage 1) and the transformer (stage 2)
    assert modes["critic_update"] == {(True, True, False)}
    assert load_checkpoint_file(run_dir, "final")["args"]["lstm_dropout"] == 0.05  # the table's, between layers


def test_max_grad_norm_clips_every_td3_step():
    torch.manual_seed(0)
    args = tiny_args(max_grad_norm=1e-3)
    learner = lstm.Learner(args, obs_dim=3, act_dim=1, device=CPU)
    rb = lstm.ReplayBuffer(100, 3, 1, 1, CPU)
    for t in range(50):
        rb.add(torch.randn(1, 3), torch.randn(1, 3), torch.rand(1, 1), torch.randn(1) * 100, torch.zeros(1),
               torch.zeros(1, dtype=torch.long), torch.tensor([t]))  # fmt: skip
    norms = []
    for optimizer in (learner.q_optimizer, learner.actor_optimizer):
        step = optimizer.step

        def checked_step(step=step, optimizer=optimizer):
            grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
            norms.append(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])).item())
            return step()

        optimizer.step = checked_step

    batch = rb.sample(16, 4)
    stats = lstm.td3_update(learner, "actor", batch, args.policy_frequency, args)  # the critic and the actor step
    assert "actor_loss" in stats
    assert len(norms) == 2 and all(0 < n <= args.max_grad_norm * (1 + 1e-4) for n in norms), norms


# ---------------------------------------------------------------------------------------
# A real run on the table's mask: the start line, the reduced networks, --evaluate with the same mask
# ---------------------------------------------------------------------------------------
def test_pomdp_halfcheetah_run_prints_the_mask_and_evaluates_masked(tmp_path, monkeypatch, capsys):
    argv = ["--env-id", "HalfCheetah-v4", "--stage1-steps", "200", "--stage2-steps", "50", *TINY_UNMASKED]
    (tmp_path / "train").mkdir()
    code, run_dir = run_script(lstm, argv, tmp_path / "train", monkeypatch)
    assert code == 0
    out = capsys.readouterr().out
    assert "  observation (--pomdp-keep velocities): entries 8,9,10,11,12,13,14,15,16 of 17, size 17 -> 9\n" in out
    final = load_checkpoint_file(run_dir, "final")
    assert final["args"]["pomdp_keep"] == "velocities" and final["args"]["obs_indices"] is None
    assert final["learner"]["qf1"]["lstm.weight_ih_l0"].shape == (4 * 16, 9)
    assert final["learner"]["transformer"]["embed.weight"].shape[1] == 9
    ck = os.path.join(run_dir, "checkpoints", "stage1.pt")
    (tmp_path / "eval").mkdir()
    code, _ = run_script(lstm, ["--checkpoint", ck, "--evaluate"], tmp_path / "eval", monkeypatch)
    assert code == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if ": return mean" in line]
    evaluated = dict(zip(("transformer", "accelerator"), (float(line.split("return mean ")[1].split()[0]) for line in lines)))
    tags = scalars(run_dir)
    assert evaluated["accelerator"] == pytest.approx(tags["eval/accelerator_return"][-1][1], abs=0.01)
    # a resume cannot change the mask: it defines the networks' input
    code, _ = run_script(lstm, ["--checkpoint", ck, "--pomdp-keep", "positions"], tmp_path / "eval", monkeypatch)
    assert code == 2 and "conflicts with the checkpoint" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------
# Bad input: one line, exit code 2, nothing left behind
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--env-id", "Swimmer-v5"], "no POMDP index table entry for Swimmer-v5"),
    (["--env-id", "tests.envs:Counter-v0", "--pomdp-keep", "positions"], "no POMDP index table entry"),
    (["--obs-indices", "3,17"], "--obs-indices 17 is out of range: HalfCheetah-v4 has 17 entries (0-16)"),
    (["--obs-indices=-1"], "--obs-indices -1 is out of range"),
    (["--env-id", "Swimmer-v5", "--obs-indices", "2,8"], "--obs-indices 8 is out of range: Swimmer-v5 has 8"),
    (["--obs-indices", ""], "comma-separated integers"),
    (["--obs-indices", " , "], "comma-separated integers"),
    (["--obs-indices", "3,a"], "comma-separated integers"),
    (["--pomdp-keep", "angles"], "invalid choice"),
    (["--lstm-dropout", "1"], "--lstm-dropout must be in [0, 1)"),
    (["--max-grad-norm", "0"], "--max-grad-norm must be > 0"),
    (["--lstm-layers", "0"], "--lstm-layers must be > 0"),
])  # fmt: skip
def test_bad_mask_input_one_line_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    import tests.envs  # noqa: F401

    code, run_dir = run_script(lstm, argv, tmp_path, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert run_dir is None


def test_bad_obs_indices_from_the_real_command_line(tmp_path):
    """A table id's mask is checked before any env is made: no gymnasium warning comes before the line."""
    result = subprocess.run([sys.executable, os.path.join(REPO, "td3_accel_lstm_pomdp.py"), "--env-id", "Hopper-v4",
                             "--obs-indices", "3,11"], cwd=tmp_path, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: --obs-indices 11 is out of range: Hopper-v4 has 11 entries (0-10)"]


def test_maniskill_ids_are_refused():
    with pytest.raises(lstm.UsageError, match="PushCube-v1 is a ManiSkill id: td3_accel_lstm_pomdp.py runs gymnasium"):
        lstm.validate(lstm.Args(env_id="PushCube-v1", stage2_carry_transitions=0))
