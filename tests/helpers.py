"""Helpers of the test modules: tiny settings, filled buffers, window checks, scripted envs, tiny runs."""

import os
import signal
import types

import torch

from tests.conftest import run_script, scalars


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
        stage2_carry_transitions=0,  # None would carry half the stage-2 buffer; the unit tests of other mechanisms carry nothing
    )
    values.update(overrides)
    return script.Args(**values)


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


def checkpoint_parts(script, args):
    """What write_checkpoint reads, for a 5-entry observation and 2 actions."""
    device = torch.device("cpu")
    envs = types.SimpleNamespace(reset=lambda seed: torch.zeros(1, 5), num_envs=1, device=torch.device("cpu"))
    learner = script.Learner(args, obs_dim=5, act_dim=2, device=device)
    rollout = script.Rollout(envs, args.context_len, seed=0, first_episode_id=0)
    return script.RunState(), learner, script.ReplayBuffer(10, 5, 2, 1, device), rollout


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


def params_differ(a, b):
    return any(not torch.equal(a[k], b[k]) for k in a)


def stage1_with_buffers(script, spec, tmp_path, monkeypatch):
    """An accelerator-only run of 400 steps stopped by SIGTERM at step 200: its latest.pt (with the buffer), mid stage 1."""
    argv = ["--env-id", "tests.envs:ShortPendulum-v0", "--stage1-steps", "400", "--stage2-steps", "0",
            "--buffer-size", "1000", *spec["tiny"]]  # fmt: skip
    (tmp_path / "first").mkdir()
    with monkeypatch.context() as m:
        stopping_at(script, m, 200)
        code, run_dir = run_script(script, argv, tmp_path / "first", m)
    assert code == 143
    return os.path.join(run_dir, "checkpoints", "latest.pt")


def stopping_at(script, monkeypatch, step):
    """SIGTERM the in-process run at the safe point where its env step count reaches `step` (mid-episode)."""
    original, calls = script.safe_point, []

    def signalling_safe_point():
        calls.append(None)
        if len(calls) == step + 1:
            os.kill(os.getpid(), signal.SIGTERM)
        original()

    monkeypatch.setattr(script, "safe_point", signalling_safe_point)


def read_lines(stream, lines):
    for line in stream:
        lines.put(line)
    lines.put(None)


def check_counter_windows(windows, next_obs=None):
    """Windows of CounterEnv observations: one episode, consecutive steps, left padding only."""
    for b, w in enumerate(windows):
        episodes, steps = w[:, 0], w[:, 1]
        assert (episodes == episodes[-1]).all(), f"window crosses episodes: {w.tolist()}"
        diffs = steps[1:] - steps[:-1]
        assert ((diffs == 0) | (diffs == 1)).all(), w.tolist()
        padded = int((diffs == 0).sum())
        assert (diffs[:padded] == 0).all() and (diffs[padded:] == 1).all(), f"padding not on the left: {w.tolist()}"
        if next_obs is not None:  # o_{t+1} is the same episode's next (or final) obs, never the reset obs
            assert next_obs[b, 0] == episodes[-1] and next_obs[b, 1] == steps[-1] + 1


HIDE_SYSTEM_LIBVULKAN = """
import os.path, runpy, sys
real_isfile = os.path.isfile
os.path.isfile = lambda p: False if str(p).endswith("libvulkan.so.1") else real_isfile(p)  # SAPIEN's loader search
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def video_frames(path):
    import imageio.v2 as imageio

    reader = imageio.get_reader(path)
    frames = [frame for frame in reader]
    reader.close()
    return frames


def record_and_compare(script, spec, env_id, tmp_path, monkeypatch, extra=()):
    """The same tiny run with and without --capture-video: same evaluation, plus a decodable video."""
    argv = ["--env-id", env_id, "--stage1-steps", "0", "--stage2-steps", "10", *spec["tiny"], *extra]
    results = []
    for name, flags in (("plain", []), ("video", ["--capture-video"])):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(script, [*argv, *flags], tmp_path / name, monkeypatch)
        assert code == 0
        results.append((run_dir, scalars(run_dir)["eval/transformer_return"]))
    (plain_dir, plain), (video_dir, recorded) = results
    assert recorded == plain  # recording never changes what is evaluated
    assert not os.path.exists(os.path.join(plain_dir, "videos"))
    assert os.listdir(os.path.join(video_dir, "videos")) == ["transformer_step10.mp4"]
    return video_frames(os.path.join(video_dir, "videos", "transformer_step10.mp4"))
