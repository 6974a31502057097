"""--stage2-carry-transitions: the stage-2 buffer starts with the newest stage-1 transitions (by default half of
it). The copy keeps them in order, never joins episodes, and lets the episodes that go on across the hand-over keep
their windows; a real run carries exactly the newest stage-1 transitions, stage-1 checkpoints hold them, and a
checkpoint that holds none is refused with one line.
Run on every script of conftest.SCRIPTS (the RGB script's buffer is in tests/test_rgb.py)."""

import os

import pytest
import torch

from tests.conftest import Capture, load_checkpoint_file, run_script
from tests.helpers import check_windows, fill_buffer

FIELDS = ("obs", "next_obs", "actions", "rewards", "terminations", "episode_ids", "episode_steps")


def test_copy_newest_takes_the_newest_whole_steps_in_order(script):
    source = fill_buffer(script, capacity=1000, episode_lengths=[5, 7], steps=40)  # 80 transitions
    newest = (source.pos - 24 + torch.arange(24)) % source.capacity
    rb = script.ReplayBuffer(30, 3, 1, num_envs=2, device=torch.device("cpu"))
    assert rb.copy_newest(source, 25) == 24  # whole env steps only: env j stays in slots j mod N
    assert rb.size == 24 and rb.pos == 24
    for k in FIELDS:
        assert torch.equal(getattr(rb, k)[:24], getattr(source, k)[newest]), k
    assert torch.equal(rb.obs[:24:2, 0], torch.zeros(12)) and torch.equal(rb.obs[1:24:2, 0], torch.ones(12))
    assert script.ReplayBuffer(30, 3, 1, 2, torch.device("cpu")).copy_newest(source, 0) == 0
    small = script.ReplayBuffer(10, 3, 1, 2, torch.device("cpu"))
    assert small.copy_newest(source, 1000) == 10 and small.size == 10 and small.pos == 0  # full: the ring goes on
    assert script.ReplayBuffer(300, 3, 1, 2, torch.device("cpu")).copy_newest(source, 1000) == 80  # all it has


def test_carried_windows_never_cross_episodes_and_continue_into_stage2(script):
    source = fill_buffer(script, capacity=1000, episode_lengths=[5, 7], steps=40)
    rb = script.ReplayBuffer(60, 3, 1, num_envs=2, device=torch.device("cpu"))
    rb.copy_newest(source, 20)  # the last 10 steps of each env
    oldest = {env: rb.obs[env::2, 2][rb.obs[env::2, 1] == rb.obs[env, 1]].min().item() for env in (0, 1)}
    for b, steps in enumerate(check_windows(rb, torch.arange(rb.size), context_len=4)):
        s, env, episode = int(steps[-1]), b % 2, rb.obs[b, 1].item()
        # the earliest surviving observation of the episode pads a window whose start was not carried
        floor = oldest[env] if episode == rb.obs[env, 1].item() else 0
        assert steps == [max(s - k, floor) for k in (3, 2, 1, 0)]
    assert oldest == {0: 0, 1: 2}  # env 1's oldest carried episode lost its first two steps
    # The same episodes go on in stage 2 (one more step each): their windows reach back into the carried steps.
    last_ids, last_steps = source.episode_ids[source.pos - 2 : source.pos], source.episode_steps[source.pos - 2 : source.pos]
    assert last_steps.tolist() == [4, 4]
    obs = torch.stack([torch.arange(2).float(), last_ids.float(), (last_steps + 1).float()], 1)
    rb.add(
        obs, obs + torch.tensor([0.0, 0.0, 1.0]), torch.zeros(2, 1), torch.zeros(2), torch.zeros(2), last_ids, last_steps + 1
    )
    assert list(check_windows(rb, torch.tensor([20, 21]), context_len=4)) == [[2, 3, 4, 5], [2, 3, 4, 5]]


def test_a_real_hand_over_carries_the_newest_stage1_transitions(script, spec, tmp_path, monkeypatch, capsys):
    if spec["gym_env"] is None:
        pytest.skip("needs a gymnasium env (the RGB script's runs are in tests/test_rgb.py)")
    argv = ["--env-id", spec["gym_env"], "--stage1-steps", "300", "--stage2-steps", "100",
            "--buffer-size", "1000", "--stage2-buffer-size", "1000", "--stage2-carry-transitions", "120", *spec["tiny"]]  # fmt: skip
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0 and "stage-2 buffer starts with the newest 120 stage-1 transitions" in out, out
    stage1 = load_checkpoint_file(run_dir, "stage1")["buffer"]
    final = load_checkpoint_file(run_dir, "final")["buffer"]
    assert stage1["size"] == 300 and final["size"] == 120 + 100
    newest = torch.arange(180, 300)
    for k in FIELDS:
        assert torch.equal(final[k][:120], stage1[k][newest]), k
    # stage 2's own transitions follow, and the episode running at the switch keeps its id across it
    ids, steps = final["episode_ids"], final["episode_steps"]
    assert (ids[120] == ids[119] and steps[120] == steps[119] + 1) or steps[120] == 0

    # Stage 2 from the stage-1 checkpoint carries the same transitions from its saved buffer.
    path = os.path.join(run_dir, "checkpoints", "stage1.pt")
    code, resumed = run_script(script, ["--checkpoint", path, "--stage2-steps", "20"], tmp_path, monkeypatch)
    assert code == 0 and "newest 120 stage-1 transitions" in capsys.readouterr().out
    carried = load_checkpoint_file(resumed, "final")["buffer"]
    for k in FIELDS:
        assert torch.equal(carried[k][:120], stage1[k][newest]), k


def test_the_default_carries_half_the_stage2_buffer_and_zero_turns_it_off(script, spec):
    env = spec["gym_env"] or spec["maniskill_env"]
    for argv, carried in [([], 50), (["--stage2-carry-transitions", "0"], 0), (["--stage2-carry-transitions", "7"], 7)]:
        argv = ["--env-id", env, "--stage2-buffer-size", "100", "--stage2-batch-size", "32", *argv]
        args, _, _ = script.resolve_args(*script.parse_args(argv), None, False)
        assert args.carry == carried


def test_carrying_more_than_the_stage2_buffer_holds_is_refused(script, spec, tmp_path, monkeypatch, capsys):
    env = spec["gym_env"] or spec["maniskill_env"]
    code, _ = run_script(script, ["--env-id", env, "--stage2-buffer-size", "500", "--stage2-carry-transitions", "501"],
                         tmp_path, monkeypatch)  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        code == 2 and len(err) == 1 and "--stage2-carry-transitions 501 is more than --stage2-buffer-size holds" in err[0]
    ), err


def test_a_run_allocates_only_the_buffers_of_the_stages_it_runs(script, spec, tmp_path, monkeypatch):
    """From scratch: only the stage-2 buffer. Stage 2 from a stage-1 checkpoint: the saved stage-1 buffer (the carry's
    source), then the stage-2 buffer. The hand-over frees the stage-1 buffer (nothing else holds it), and with no carry
    before the stage-2 buffer exists."""
    if spec["gym_env"] is None:
        pytest.skip(f"{script.SCRIPT_NAME}: no gymnasium env (tests/test_rgb.py checks its buffers)")
    import gc
    import weakref

    sizes, buffers, alive_before = [], [], []  # alive_before: did the first buffer live when the next one was made?
    original = script.ReplayBuffer.__init__

    def recording_init(self, capacity, *args, **kwargs):
        gc.collect()
        alive_before.append(bool(buffers) and buffers[0]() is not None)
        original(self, capacity, *args, **kwargs)
        sizes.append(capacity)
        buffers.append(weakref.ref(self))

    monkeypatch.setattr(script.ReplayBuffer, "__init__", recording_init)
    base = ["--env-id", spec["gym_env"], "--buffer-size", "3000", "--stage2-buffer-size", "500", *spec["tiny"]]
    (tmp_path / "scratch").mkdir()
    code, _ = run_script(script, [*base, "--stage1-steps", "0", "--stage2-steps", "100"], tmp_path / "scratch", monkeypatch)
    assert code == 0 and sizes == [500]
    sizes.clear(), buffers.clear(), alive_before.clear()
    freed = Capture(monkeypatch, script, "run_stage2", lambda s: (gc.collect(), buffers[0]() is None)[1])
    (tmp_path / "two").mkdir()
    code, run_dir = run_script(
        script, [*base, "--stage1-steps", "200", "--stage2-steps", "100"], tmp_path / "two", monkeypatch
    )
    assert code == 0 and sizes[0] == 3000 and sizes[-1] == 500
    assert freed.calls[-1], "the stage-1 buffer outlived the hand-over"
    assert alive_before[-1], "the default carry copies from the stage-1 buffer into the stage-2 one"
    sizes.clear(), buffers.clear(), alive_before.clear()
    (tmp_path / "no_carry").mkdir()
    code, _ = run_script(script, [*base, "--stage1-steps", "200", "--stage2-steps", "100", "--stage2-carry-transitions", "0"],
                         tmp_path / "no_carry", monkeypatch)  # fmt: skip
    assert code == 0 and sizes == [3000, 500]
    assert not alive_before[-1], "with no carry the stage-1 buffer still lived when the stage-2 one was made"
    sizes.clear()
    (tmp_path / "from_stage1").mkdir()
    ck = os.path.join(run_dir, "checkpoints", "stage1.pt")
    code, _ = run_script(script, ["--checkpoint", ck], tmp_path / "from_stage1", monkeypatch)
    assert code == 0 and sizes == [3000, 500]  # the stage-1 buffer the checkpoint holds (for the carry), then stage 2's
