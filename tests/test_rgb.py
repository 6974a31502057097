"""sac_accel_rgb.py: what images change. Frame windows, the frame-once replay buffer with its final-frame
rows, the encoder trained by the critic loss only, the buffer's memory, and tiny real runs on PullCube-v1 rgb.

The table's generic tests (conftest.SCRIPTS) run the script's ManiSkill cases; the ones written for state vectors
or gymnasium envs are here in their image form.
"""

import contextlib
import copy
import importlib
import io
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
import types

import pytest
import torch

from tests.conftest import (
    REPO,
    RGB_TINY,
    Capture,
    assert_state_equal,
    learner_snapshot,
    load_checkpoint_file,
    run_script,
    scalars,
    soft_update_parameters,
    steps_of,
)

rgb = importlib.import_module("sac_accel_rgb")
Obs = rgb.Obs
H = 32  # frames of the unit tests: 32x32, the CNN's smallest
STATE_DIM, ACT_DIM = 3, 2


def frames_of(values, state_dim=STATE_DIM):
    """Obs whose frame pixels and state entries all hold `values` (one per env): a value names a frame."""
    v = torch.as_tensor(values, dtype=torch.float32)
    return Obs(v.to(torch.uint8)[:, None, None, None].expand(-1, H, H, 3).clone(), v[:, None].expand(-1, state_dim).clone())


def names(obs):
    """The value each frame of an Obs [..., H, W, 3] holds; checks frame and state agree."""
    values = obs.rgb[..., 0, 0, 0].long()
    assert torch.equal(values.float(), obs.state[..., 0]), "frame and state of one observation differ"
    assert torch.equal(obs.rgb.amin((-3, -2, -1)), obs.rgb.amax((-3, -2, -1))), "a frame is not uniform"
    return values.tolist()


# ---------------------------------------------------------------------------------------
# Windows of frames
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("camera_size, flat", [(32, 2 * 2 * 64), (64, 4 * 4 * 64), (128, 4 * 4 * 64)])
def test_the_cnn_is_maniskills_baseline_at_every_camera_size(camera_size, flat):
    """ManiSkill's SAC-RGBD CNN pools first by 2 below 128 pixels and by 4 from 128: 64x64 and 128x128 frames both
    end on a 4x4x64 map (1024 values into the linear layer)."""
    encoder = rgb.Encoder(camera_size, features=8)
    assert encoder.fc[0].in_features == flat
    convs = [m for m in encoder.cnn if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (3, 16, (3, 3)), (16, 32, (3, 3)), (32, 64, (3, 3)), (64, 64, (3, 3)), (64, 64, (1, 1))
    ]  # fmt: skip
    pools = [m.kernel_size for m in encoder.cnn if isinstance(m, torch.nn.MaxPool2d)]
    assert pools == [4 if camera_size == 128 else 2, 2, 2, 2]
    frames = torch.randint(0, 256, (2, camera_size, camera_size, 3), dtype=torch.uint8)
    assert encoder(frames).shape == (2, 8)


def test_a_task_without_a_success_signal_is_evaluated_by_return():
    class NoSuccessEnvs:
        def step(self, actions):
            done = torch.tensor([True])
            obs = {"rgb": torch.zeros(1, H, H, 3, dtype=torch.uint8), "state": torch.zeros(1, STATE_DIM)}
            info = {"final_info": {"episode": {"return": torch.tensor([3.0]), "episode_len": torch.tensor([50])}},
                    "_final_info": done, "final_observation": obs}  # fmt: skip
            return obs, torch.zeros(1), torch.zeros(1, dtype=torch.bool), done, info

    envs = object.__new__(rgb.VecEnv)
    envs.envs, envs.device = NoSuccessEnvs(), torch.device("cpu")
    envs.act_low_t, envs.act_scale_t = torch.zeros(ACT_DIM), torch.ones(ACT_DIM)
    *_, finished = envs.step(torch.zeros(1, ACT_DIM))
    assert finished == [(0, {"return": 3.0, "length": 50})] and rgb.eval_metric(finished[0][1]) == 3.0


def test_window_holds_the_last_c_frames_padded_with_the_first_and_restarts_after_reset():
    window = rgb.ContextWindow(frames_of([1, 50]), 3)
    assert names(window.windows) == [[1, 1, 1], [50, 50, 50]]
    window.advance(frames_of([2, 51]), torch.tensor([False, False]))
    assert names(window.windows) == [[1, 1, 2], [50, 50, 51]]
    window.advance(frames_of([3, 52]), torch.tensor([False, False]))
    window.advance(frames_of([4, 100]), torch.tensor([False, True]))  # env 1 reset: 100 is its new first frame
    assert names(window.windows) == [[2, 3, 4], [100, 100, 100]]
    assert window.windows.rgb.dtype == torch.uint8


def test_trajectory_buffer_keeps_uint8_windows_and_refuses_overflow():
    T = rgb.TrajectoryBuffer(4, 3, (H, H, 3), STATE_DIM, 2 * ACT_DIM, torch.device("cpu"))
    window = rgb.ContextWindow(frames_of([7, 8]), 3)
    T.add(window.windows, torch.ones(2, 2 * ACT_DIM))
    assert T.size == 2 and names(T.windows[:2]) == [[7, 7, 7], [8, 8, 8]] and T.windows.rgb.dtype == torch.uint8
    with pytest.raises(RuntimeError, match="overflow"):
        T.add(rgb.ContextWindow(frames_of([1, 2, 3]), 3).windows, torch.ones(3, 2 * ACT_DIM))


# ---------------------------------------------------------------------------------------
# The replay buffer: each frame once, final frames in rows of their own, windows by index
# ---------------------------------------------------------------------------------------
def fill(rb, episodes_per_env, num_envs, episode_len):
    """Every env runs episodes of episode_len steps; frame value 10 * episode + step (+ 100 for env 1), final
    frames 10 * episode + 9. Returns the frame value of each stored transition's o_{t+1}."""
    expected_next = {}
    for t in range(episodes_per_env * episode_len):
        episode, step = divmod(t, episode_len)
        done = step == episode_len - 1
        values = [10 * episode + step + 100 * j for j in range(num_envs)]
        final = [10 * episode + 9 + 100 * j for j in range(num_envs)]
        for j in range(num_envs):
            expected_next[values[j]] = final[j] if done else values[j] + 1
        rb.add(
            frames_of(values),
            frames_of(final) if done else frames_of([v + 1 for v in values]),  # o_{t+1}, as VecEnv.step gives it
            torch.zeros(num_envs, ACT_DIM),
            torch.tensor(values, dtype=torch.float32),  # reward = frame value: names the transition
            torch.zeros(num_envs),
            torch.full((num_envs,), done),
            torch.arange(num_envs) + num_envs * episode,
            torch.full((num_envs,), step),
        )
    return expected_next


def make_buffer(capacity, num_envs):
    return rgb.ReplayBuffer(capacity, (H, H, 3), STATE_DIM, ACT_DIM, num_envs, torch.device("cpu"))


def test_final_frame_survives_the_reset_and_next_obs_is_the_next_slot():
    rb = make_buffer(capacity=100, num_envs=2)
    expected_next = fill(rb, episodes_per_env=3, num_envs=2, episode_len=4)
    batch = rb.sample(500, 1)
    for reward, next_value in zip(batch.rewards.long().tolist(), names(batch.next_obs)):
        assert next_value == expected_next[reward]
    finals = {9, 19, 29, 109, 119, 129}
    assert finals & set(names(batch.next_obs)), "no episode end sampled"
    assert not finals & set(names(batch.obs))  # final frames are never some slot's o_t
    assert set(batch.rewards.long().tolist()) == set(expected_next)  # every transition, once its o_{t+1} is stored
    assert rb.size == 3 * (4 + 1) * 2 and rb.sampleable.sum() == 3 * 4 * 2  # each episode end adds a final row
    # A new step's transitions wait for their o_{t+1}, the next row.
    rb.add(frames_of([30, 130]), frames_of([31, 131]), torch.zeros(2, ACT_DIM), torch.tensor([30.0, 130.0]), torch.zeros(2),
           torch.tensor([False, False]), torch.tensor([6, 7]), torch.tensor([0, 0]))  # fmt: skip
    assert not {30, 130} & set(rb.sample(500, 1).rewards.long().tolist()) and rb.sampleable.sum() == 3 * 4 * 2


def add_steps(rb, values, episode_id, first_step, final=None):
    """One env: steps with frames `values` of one episode; `final`: the episode ends after the last, with this frame."""
    for k, v in enumerate(values):
        done = final is not None and k == len(values) - 1
        nxt = final if done else (values[k + 1] if k + 1 < len(values) else v + 1)
        rb.add(frames_of([v]), frames_of([nxt]), torch.zeros(1, ACT_DIM), torch.tensor([float(v)]), torch.zeros(1),
               torch.tensor([done]), torch.tensor([episode_id]), torch.tensor([first_step + k]))  # fmt: skip


@pytest.mark.parametrize("through", ["load_buffer", "copy_newest"])
def test_a_resume_mid_episode_never_pairs_a_frame_with_the_next_episodes_first(through):
    """A checkpoint taken mid-episode, then the envs reset (a resume): the newest saved step's o_{t+1} never comes
    (the new episode's reset frame fills the buffer's next slot), so that step is never sampled; every other is,
    with its own next frame."""
    rb = make_buffer(capacity=100, num_envs=1)
    add_steps(rb, [10, 11, 12, 13], episode_id=0, first_step=0, final=19)
    add_steps(rb, [20, 21], episode_id=1, first_step=0)  # checkpoint here: frame 21's o_{t+1} is 22
    saved = rgb.buffer_state(rb)
    resumed = make_buffer(capacity=100, num_envs=1)
    if through == "load_buffer":
        rgb.load_buffer(resumed, saved)
    else:  # stage 2 from a stage-1 checkpoint: its carry is loaded, then copied into the stage-2 buffer
        carry = rgb.load_buffer(make_buffer(capacity=saved["capacity"], num_envs=1), saved)
        resumed.copy_newest(carry, 100)
    add_steps(resumed, [200, 201, 202, 203], episode_id=2, first_step=0, final=209)  # the resumed env's new episode
    add_steps(resumed, [300], episode_id=3, first_step=0)
    expected = {10: 11, 11: 12, 12: 13, 13: 19, 20: 21, 200: 201, 201: 202, 202: 203, 203: 209}
    batch = resumed.sample(2000, 3)
    pairs = dict(zip(batch.rewards.long().tolist(), names(batch.next_obs)))
    assert pairs == expected  # every transition sampled, each with its own next frame
    for reward, window in zip(batch.rewards.long().tolist(), names(batch.next_windows)):
        assert all(v // 100 == reward // 100 and (v >= 100 or v // 10 == reward // 10) for v in window), window


def test_frame_windows_never_cross_episodes_and_next_window_is_shifted():
    rb = make_buffer(capacity=100, num_envs=2)
    fill(rb, episodes_per_env=3, num_envs=2, episode_len=4)
    batch = rb.sample(300, 3)
    for reward, window, next_window in zip(batch.rewards.long().tolist(), names(batch.windows), names(batch.next_windows)):
        episode_base = reward - (reward % 100) % 10
        step = (reward % 100) % 10
        assert window == [episode_base + max(step - k, 0) for k in (2, 1, 0)]  # padded with the episode's first
        assert next_window[:2] == window[1:]
        assert next_window[2] == (episode_base + 9 if step == 3 else reward + 1)


def test_ring_wraparound_keeps_windows_and_final_frames_valid():
    rb = make_buffer(capacity=20, num_envs=2)  # 10 rows: older episodes overwritten
    expected_next = fill(rb, episodes_per_env=5, num_envs=2, episode_len=4)
    batch = rb.sample(400, 3)
    for reward, window, next_value in zip(batch.rewards.long().tolist(), names(batch.windows), names(batch.next_obs)):
        assert next_value == expected_next[reward]
        assert all(v // 10 == reward // 10 for v in window)  # same episode
    # 25 rows written (5 episodes of 4 steps and a final row): the ring holds the last 10, episodes 3 and 4.
    assert {r // 10 % 10 for r in batch.rewards.long().tolist()} == {3, 4}


def test_carried_frames_keep_their_next_frames_final_frames_and_windows():
    source = make_buffer(capacity=100, num_envs=2)
    expected_next = fill(source, episodes_per_env=5, num_envs=2, episode_len=4)
    ids = torch.tensor([10, 11])

    def step(values, episode_step, buffer):
        buffer.add(frames_of(values), frames_of(values), torch.zeros(2, ACT_DIM), torch.tensor(values, dtype=torch.float32),
                   torch.zeros(2), torch.tensor([False, False]), ids, torch.tensor([episode_step] * 2))  # fmt: skip

    step([50, 150], 0, source)
    step([51, 151], 1, source)  # episode 5 goes on across the hand-over
    expected_next.update({50: 51, 150: 151, 51: 52, 151: 152})
    rb = make_buffer(capacity=30, num_envs=2)
    assert rb.copy_newest(source, 19) == 18  # whole rows: the last 9 (episode 3's last step and final row, ...)
    assert rb.size == 18 and rb.open
    step([52, 152], 2, rb)  # stage 2's first step gives the newest carried step its o_{t+1}
    batch = rb.sample(400, 3)
    assert set(batch.rewards.long().tolist()) == {33, 40, 41, 42, 43, 50, 51, 133, 140, 141, 142, 143, 150, 151}
    for reward, window, next_value in zip(batch.rewards.long().tolist(), names(batch.windows), names(batch.next_obs)):
        assert next_value == expected_next[reward]  # 33 -> 39 and 43 -> 49: final frames carried too
        episode_base, episode_step = reward - reward % 10, reward % 10
        first = 3 if episode_base % 100 == 30 else 0  # only episode 3's last step was carried: it pads
        assert window == [episode_base + max(episode_step - k, first) for k in (2, 1, 0)]


def test_buffer_state_round_trips():
    rb = make_buffer(capacity=40, num_envs=2)
    fill(rb, episodes_per_env=3, num_envs=2, episode_len=4)
    copy = rgb.load_buffer(make_buffer(capacity=40, num_envs=2), rgb.buffer_state(rb))
    torch.manual_seed(0)
    a = copy.sample(64, 3)
    torch.manual_seed(0)
    b = rb.sample(64, 3)
    assert torch.equal(a.windows.rgb, b.windows.rgb) and torch.equal(a.next_obs.rgb, b.next_obs.rgb)


def test_bytes_per_transition_is_one_frame_plus_the_state():
    rb = make_buffer(capacity=1000, num_envs=1)
    frame, state = H * H * 3, 4 * STATE_DIM
    per_slot = sum(getattr(rb, k).nbytes for k in rb.KEYS) / rb.capacity
    # o_t's frame and state and the small fields (action, reward, flags, ids: < 64 bytes); with ManiSkill's 50-step
    # episodes one slot in 51 holds a final frame.
    per_transition = per_slot * 51 / 50
    assert frame + state < per_slot < frame + state + 64
    windows = 2 * 5 * 4 * (H * H * 3 + STATE_DIM) + 4 * (ACT_DIM + 2)  # w_t and w_{t+1} as float32 C-5 windows
    assert windows > 35 * per_transition


# ---------------------------------------------------------------------------------------
# The CNN accelerator: the encoder learns from the critic loss only
# ---------------------------------------------------------------------------------------
def small_learner(**overrides):
    args = rgb.Args(camera_size=H, cnn_features=8, hidden_dim=16, d_model=16, d_ff=32, context_len=3, **overrides)
    return args, rgb.Learner(args, STATE_DIM, ACT_DIM, torch.device("cpu"))


def random_batch(n=8, context_len=3):
    torch.manual_seed(0)

    def obs(*lead):
        return Obs(torch.randint(0, 256, (*lead, H, H, 3), dtype=torch.uint8), torch.randn(*lead, STATE_DIM))

    return rgb.Batch(obs(n), obs(n), torch.rand(n, ACT_DIM) * 2 - 1, torch.randn(n), torch.zeros(n),
                     obs(n, context_len), obs(n, context_len))  # fmt: skip


def optimizer_params(optimizer):
    return [p for group in optimizer.param_groups for p in group["params"]]


def test_encoder_sits_once_in_the_critics_optimizer_only():
    _, learner = small_learner()
    encoder = set(map(id, learner.encoder.parameters()))
    q_params = [id(p) for p in optimizer_params(learner.q_optimizer)]
    assert encoder <= set(q_params) and len(q_params) == len(set(q_params))
    for name in ("actor_optimizer", "alpha_optimizer", "transformer_optimizer"):
        assert not encoder & set(map(id, optimizer_params(getattr(learner, name)))), name
    assert not encoder & set(map(id, learner.actor.parameters()))  # the actor reads features, it owns no encoder


def update(learner, actor_name, batch, args):
    """sac_update as the stage loops call it: stage 1's accelerator ("actor") on the encoded o_t; stage 2's
    transformer with w_t's frames embedded once by its CNN."""
    if actor_name == "actor":
        return rgb.sac_update(learner, "actor", batch, args)
    return rgb.sac_update(learner, "transformer", batch, args, learner.transformer.embed_frames(batch.windows.rgb))


@pytest.mark.parametrize("actor_name", ["actor", "transformer"])
def test_encoder_is_moved_by_the_critic_loss_and_not_by_the_actor_loss(actor_name):
    """One sac_update: its critic step (the critics' Adam) moves the encoder; the actor step after it moves the
    actor and no gradient of the actor, temperature or any later loss reaches the encoder: its gradient stays the
    critic loss's, and its weights stay as the critic step left them."""
    args, learner = small_learner()
    monitor = rgb.LossMonitor(rgb.LOSS_NAMES, torch.device("cpu"))
    batch = random_batch()
    before = {k: v.clone() for k, v in learner.encoder.state_dict().items()}
    actor = getattr(learner, actor_name)
    actor_before = [p.clone() for p in actor.parameters()]
    moved, critic_grads, gradients_reaching = [], [], []
    for i, p in enumerate(learner.encoder.parameters()):  # every gradient computed for an encoder weight, of any loss
        p.register_hook(lambda grad, i=i: gradients_reaching.append(i))
    learner.q_optimizer.register_step_pre_hook(
        lambda *_: critic_grads.append([p.grad.clone() for p in learner.encoder.parameters()])
    )
    learner.q_optimizer.register_step_post_hook(
        lambda *_: moved.append({k: v.clone() for k, v in learner.encoder.state_dict().items()})
    )
    stats = update(learner, actor_name, batch, args)
    assert "actor_loss" in stats and len(moved) == len(critic_grads) == 1  # one critic step
    assert any(not torch.equal(before[k], moved[0][k]) for k in before), "the critic loss did not train the encoder"
    assert any(not torch.equal(a, p) for a, p in zip(actor_before, actor.parameters())), "the actor did not learn"
    assert all(torch.equal(moved[0][k], v) for k, v in learner.encoder.state_dict().items()), "the actor loss moved it"
    # the critic loss's gradient only, once per weight: no other reached it at all
    assert sorted(gradients_reaching) == list(range(len(list(learner.encoder.parameters()))))
    assert all(torch.equal(p.grad, g) for p, g in zip(learner.encoder.parameters(), critic_grads[0]))
    monitor.check()


def test_hand_over_keeps_encoder_critics_and_temperature_and_drops_the_actor():
    _, learner = small_learner()
    kept = {name: getattr(learner, name) for name in ("encoder", "qf1", "qf2", "qf1_target", "qf2_target",
                                                        "q_optimizer", "temperature", "alpha_optimizer")}  # fmt: skip
    learner.start_stage2(3e-5)
    assert learner.actor is None and learner.actor_optimizer is None
    for name, obj in kept.items():
        assert getattr(learner, name) is obj, name
    assert learner.transformer_optimizer.param_groups[0]["lr"] == 3e-5
    assert "encoder" in learner.MODULES


def test_transformer_embeds_each_frame_with_one_cnn_and_reads_the_whole_window():
    _, learner = small_learner()
    windows = random_batch(n=4).windows
    out = learner.transformer(windows)[0]
    changed = Obs(windows.rgb.clone(), windows.state.clone())
    changed.rgb[:, 0] = 255 - changed.rgb[:, 0]  # only the oldest frame of each window
    assert not torch.allclose(out, learner.transformer(changed)[0]), "the oldest frame does not reach the action"
    convs = [m for m in learner.transformer.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 5  # one CNN for all C slots


def transformer_grads(learner, loss):
    learner.transformer.zero_grad()
    loss.backward()
    return [p.grad.clone() for p in learner.transformer.parameters()]


def test_frames_embedded_once_give_the_losses_and_gradients_of_embedding_every_slot():
    """The update paths embed each distinct frame once and assemble windows from the embeddings; on a fixed batch
    they compute what embedding every slot of every window computes (float tolerance: reductions may reorder)."""
    args, learner = small_learner()
    transformer, close = learner.transformer, dict(rtol=1e-4, atol=1e-6)
    # BC on consecutive windows of one stream (T's case): slot j of window i holds frame i + j, padded at 0.
    values = (torch.arange(12)[:, None] + torch.arange(3)[None] - 2).clamp(min=0)
    windows, labels = windows_of(values), torch.randn(12, 2 * ACT_DIM)
    transformer.train()
    torch.manual_seed(3)
    old = rgb.bc_loss_of(transformer(windows), labels)
    old_grads = transformer_grads(learner, old)
    torch.manual_seed(3)  # the same dropout draws
    new = rgb.bc_loss_of(transformer(windows, rgb.embed_distinct_frames(transformer, windows.rgb)), labels)
    assert torch.allclose(old, new, **close)
    assert all(torch.allclose(a, b, **close) for a, b in zip(old_grads, transformer_grads(learner, new)))
    # Stage 2: w_t's frames (with gradients) serve the actor step, and with o_{t+1}'s the critic target's w_{t+1}.
    seq = Obs(torch.randint(0, 256, (6, 4, H, H, 3), dtype=torch.uint8), torch.randn(6, 4, STATE_DIM))
    w, next_w, next_obs = seq[:, :3], seq[:, 1:], seq[:, 3]
    frames = transformer.embed_frames(w.rgb)
    with torch.no_grad():
        next_frames = torch.cat([frames[:, 1:], transformer.embed_frames(next_obs.rgb)[:, None]], 1)
        transformer.eval()
        for a, b in zip(transformer(next_w), transformer(next_w, next_frames)):
            assert torch.allclose(a, b, **close)
    transformer.train()
    torch.manual_seed(4)
    old = transformer(w)[0].square().mean()
    old_grads = transformer_grads(learner, old)
    torch.manual_seed(4)
    new = transformer(w, frames)[0].square().mean()
    assert torch.allclose(old, new, **close)
    assert all(torch.allclose(a, b, **close) for a, b in zip(old_grads, transformer_grads(learner, new)))


def test_distinct_frames_go_through_the_cnn_once_however_often_the_windows_hold_them():
    _, learner = small_learner()
    seen = []
    learner.transformer.frame_encoder.register_forward_hook(lambda module, inputs, output: seen.append(len(inputs[0])))
    values = (torch.arange(8)[:, None] + torch.arange(3)[None] - 2).clamp(min=0)  # frames 0-7, each in up to 3 windows
    out = rgb.embed_distinct_frames(learner.transformer, windows_of(values).rgb)
    assert seen == [8] and out.shape == (8, 3, 8)
    assert torch.equal(out[1, 1], out[2, 0]) and torch.equal(out[0, 0], out[0, 2])  # frame 0 pads window 0


def windows_of(values):
    """Obs windows [n, C, H, W, 3]: slot j of window i holds the frame values[i][j] (see frames_of)."""
    slots = [frames_of(column) for column in torch.as_tensor(values).T]
    return Obs(torch.stack([o.rgb for o in slots], 1), torch.stack([o.state for o in slots], 1))


def plain_squashed_gaussian(mean, log_std, eps):
    """a = tanh(u), u = mean + std * eps; log pi(a) = log N(u; mean, std) - sum log(1 - a^2 + 1e-6)."""
    std = log_std.exp()
    u = mean + std * eps
    action = torch.tanh(u)
    log_pi = torch.distributions.Normal(mean, std).log_prob(u).sum(1) - torch.log(1 - action.pow(2) + 1e-6).sum(1)
    return action, log_pi


@pytest.mark.parametrize("actor_name", ["actor", "transformer"])
def test_critic_target_bootstraps_from_o_t1_and_stops_only_at_terminal_states(actor_name, monkeypatch):
    """y = r + gamma (1 - terminated) (min(Q1', Q2')(o_{t+1}, a') - alpha log pi(a')), a' drawn at o_{t+1} by the
    accelerator (stage 1) or at w_{t+1} by the transformer (stage 2), on frames and states built by hand. Rows 0
    and 4 end in a terminal state: their target is the reward alone. Rows 2 and 6 end at the time limit, ManiSkill's
    every episode end (ignore_terminations: truncated, terminated 0): they bootstrap like any other row."""
    args, learner = small_learner(gamma=0.8)
    with torch.no_grad():
        learner.temperature.log_alpha.fill_(-0.7)  # alpha 0.5: neither 1 nor an entropy term that vanishes
        for p in [*learner.qf1_target.parameters(), *learner.qf2_target.parameters()]:
            p.add_(0.05 * torch.randn_like(p))  # targets apart from the online critics, as after soft updates
    values = torch.arange(8) * 25 + 10  # frames 10, 35, ..., 185; o_{t+1} is frame value + 7
    obs, next_obs = frames_of(values), frames_of(values + 7)
    windows = windows_of(torch.stack([values - 2, values - 1, values], 1))
    next_windows = windows_of(torch.stack([values - 1, values, values + 7], 1))
    terminated = torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0])
    g = torch.Generator().manual_seed(3)
    actions, rewards = torch.rand(8, ACT_DIM, generator=g) * 2 - 1, torch.randn(8, generator=g)
    batch = rgb.Batch(obs, next_obs, actions, rewards, terminated, windows, next_windows)
    ref = copy.deepcopy(learner)
    targets, real_mse = [], torch.nn.functional.mse_loss
    monkeypatch.setattr(rgb, "F", types.SimpleNamespace(mse_loss=lambda x, y: targets.append(y) or real_mse(x, y)))
    torch.manual_seed(11)
    loss = update(learner, actor_name, batch, args)["qf_loss"]
    torch.manual_seed(11)
    eps = torch.randn(8, ACT_DIM)  # the update's first draw: a' at o_{t+1} (the actor step's sample comes after)

    @torch.no_grad()
    def plain_target(next_o, next_w):
        encoded = ref.encode(next_o)
        mean, log_std = ref.actor(encoded) if actor_name == "actor" else ref.transformer(next_w)
        next_actions, log_pi = plain_squashed_gaussian(mean, log_std, eps)
        q = torch.min(ref.qf1_target(encoded, next_actions), ref.qf2_target(encoded, next_actions))
        return rewards + 0.8 * (1 - terminated) * (q - ref.temperature.log_alpha.exp() * log_pi)

    y = plain_target(next_obs, next_windows)
    assert len(targets) == 2 and targets[0] is targets[1]  # one target for both critics
    torch.testing.assert_close(targets[0], y, rtol=1e-5, atol=1e-6)
    assert torch.equal(targets[0][terminated == 1], rewards[terminated == 1])  # terminal: the reward alone
    assert (targets[0] - rewards)[terminated == 0].abs().min() > 1e-3  # truncated and mid-episode rows bootstrap
    assert (plain_target(obs, windows) - y)[terminated == 0].abs().min() > 1e-4  # the batch tells o_t from o_{t+1}
    with torch.no_grad():
        encoded = ref.encode(obs)
        expected = real_mse(ref.qf1(encoded, actions), y) + real_mse(ref.qf2(encoded, actions), y)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)


def test_bc_rounds_reduce_the_loss_on_fixed_frame_windows():
    """Three BC rounds on the same T of frame windows: the held-out figure of each round (the loss on T before the
    round trains on it) falls."""
    torch.manual_seed(0)
    args, learner = small_learner(bc_epochs=3, bc_batch_size=16, bc_frequency=64)
    g = torch.Generator().manual_seed(1)
    frame_values = torch.randint(0, 256, (64, 3), generator=g)
    windows = windows_of(frame_values)
    windows = Obs(windows.rgb, torch.randn(64, 3, STATE_DIM, generator=g))
    mean = torch.tanh(windows.state[:, -1, :ACT_DIM] + (frame_values[:, :1] / 255 - 0.5))
    log_std = -1 + 0.5 * torch.tanh(windows.state[:, 0, -1:]).expand(-1, ACT_DIM)
    labels = torch.cat([mean, log_std], 1)
    losses = []
    for _ in range(3):
        T = rgb.TrajectoryBuffer(65, 3, (H, H, 3), STATE_DIM, 2 * ACT_DIM, torch.device("cpu"))
        T.add(windows, labels)
        stats = rgb.bc_round(learner, T, args)
        assert T.size == 0 and stats["bc_steps"] == 3 * 4
        losses.append(stats["bc_loss_fresh"].item())
    assert losses[-1] < 0.5 * losses[0], losses


# ---------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--camera-size", "16"], "at least 32 pixels"),
    (["--env-id", "HalfCheetah-v4"], "not a ManiSkill id"),
    (["--env-id", "CartPole-v1"], "not a ManiSkill id"),
    (["--cnn-features", "0"], "--cnn-features must be > 0"),
])  # fmt: skip
def test_bad_image_settings_are_one_line_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    code, _ = run_script(rgb, argv, tmp_path, monkeypatch)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


# ---------------------------------------------------------------------------------------
# Tiny real runs on PullCube-v1 rgb (ManiSkill's CPU simulation, one env)
# ---------------------------------------------------------------------------------------
def require_vulkan():
    """What maniskill_ok does, for the module-scoped runs (set up before any function-scoped fixture)."""
    from tests.conftest import vulkan_problem

    problem = vulkan_problem()
    if problem is not None:
        if os.environ.get("ACCEL_REQUIRE_MANISKILL") == "1":
            pytest.fail(f"NO VULKAN DEVICE: {problem}")
        pytest.skip(f"NO VULKAN DEVICE: ManiSkill test not run ({problem}); see docs/usage.md, 'ManiSkill without a GPU'")


RUN = ["--env-id", "PullCube-v1", "--stage1-steps", "250", "--stage2-steps", "100", "--buffer-size", "1000",
       "--stage2-buffer-size", "500", "--context-len", "3", *RGB_TINY]  # fmt: skip


@pytest.fixture(scope="module")
def rgb_run(tmp_path_factory):
    """Both stages; records every window pushed into T with the frame the accelerator acted on, the learner
    when stage 2 begins, and every soft update of a target (whether it moved the target by exactly tau)."""
    require_vulkan()
    tmp = tmp_path_factory.mktemp("rgb")
    mp = pytest.MonkeyPatch()
    sessions, pushed, soft_updates, embedded, distinct, in_bc, bc_frames = [], [], [], [], [], [], []
    updates, frames_match, next_frames_match = [], [], []
    try:
        Capture(mp, rgb, "run_stage1", sessions.append)
        stage2_entry = Capture(mp, rgb, "run_stage2", learner_snapshot)
        original_soft_update = rgb.soft_update

        def checked_soft_update(learner, names, tau):
            target, online = soft_update_parameters(learner, names)
            expected = [t + tau * (o - t) for t, o in zip(target, online)]
            original_soft_update(learner, names, tau)
            exact = all(torch.allclose(t, e, rtol=0, atol=1e-6) for t, e in zip(target, expected))
            soft_updates.append((tuple(names), tau, exact))

        mp.setattr(rgb, "soft_update", checked_soft_update)
        original_add = rgb.TrajectoryBuffer.add

        def recording_add(self, windows, labels):
            rollout = sessions[0].rollout
            pushed.append((windows.rgb.clone(), rollout.obs.rgb.clone(), int(rollout.episode_steps[0]),
                           int(rollout.episode_ids[0])))  # fmt: skip
            original_add(self, windows, labels)

        mp.setattr(rgb.TrajectoryBuffer, "add", recording_add)
        original_embed, original_distinct = rgb.TransformerActor.embed_frames, rgb.embed_distinct_frames

        def counting_embed(self, frames):  # outside BC's embed_distinct_frames: acting, evaluating, stage 2
            (bc_frames if in_bc else embedded).append((frames.shape[:-3].numel(), torch.is_grad_enabled()))
            return original_embed(self, frames)

        def counting_distinct(transformer, frames):
            in_bc.append(True)
            out = original_distinct(transformer, frames)
            in_bc.clear()
            distinct.append((frames.shape[:2].numel(), len(frames.flatten(0, 1).flatten(1).unique(dim=0)),
                             sum(n for n, _ in bc_frames)))  # fmt: skip
            bc_frames.clear()
            return out

        mp.setattr(rgb.TransformerActor, "embed_frames", counting_embed)
        original_update = rgb.sac_update

        def checked_update(learner, actor, batch, args, frames=None):
            updates.append((actor, frames is None, batch.windows.rgb.shape[1]))
            if frames is None:
                return original_update(learner, actor, batch, args)
            # Stage 2: the frames given must be w_t's, slot by slot, and those the update assembles for the
            # transformer's target forward on w_{t+1} must be w_{t+1}'s.
            with torch.no_grad():
                frames_match.append(torch.allclose(frames, original_embed(learner.transformer, batch.windows.rgb),
                                                   rtol=1e-4, atol=1e-6))  # fmt: skip

            def check_next_frames(module, inputs, kwargs):
                if inputs[0] is batch.next_windows:
                    given = inputs[1] if len(inputs) > 1 else kwargs.get("frames")
                    with torch.no_grad():
                        expected = original_embed(module, batch.next_windows.rgb)
                    next_frames_match.append(given is not None and torch.allclose(given, expected, rtol=1e-4, atol=1e-6))

            handle = learner.transformer.register_forward_pre_hook(check_next_frames, with_kwargs=True)
            try:
                return original_update(learner, actor, batch, args, frames)
            finally:
                handle.remove()

        mp.setattr(rgb, "sac_update", checked_update)
        mp.setattr(rgb, "embed_distinct_frames", counting_distinct)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            code, run_dir = run_script(rgb, RUN, tmp, mp)
    finally:
        mp.undo()
    assert code == 0
    return dict(run_dir=run_dir, pushed=pushed, stage2_entry=stage2_entry.calls, out=out.getvalue(), soft_updates=soft_updates,
                embedded=embedded, distinct=distinct, updates=updates, frames_match=frames_match,
                next_frames_match=next_frames_match)  # fmt: skip


def test_rolled_out_windows_hold_c_consecutive_frames_padded_at_the_episode_start(maniskill_ok, rgb_run):
    pushed = rgb_run["pushed"]
    assert len(pushed) == 250 - 100  # every step after the random phase
    distinct_last_two = 0
    for (window, current, step, episode), previous in zip(pushed, [None] + pushed[:-1]):
        window = window[0]  # [C, H, W, 3] of the one env
        assert torch.equal(window[-1], current[0])  # ends with the frame the accelerator acted on
        padding = max(3 - 1 - step, 0)
        assert all(torch.equal(window[k], window[padding]) for k in range(padding))  # the episode's first frame
        if previous is not None and previous[3] == episode:  # the step before, same episode: shifted by one
            assert torch.equal(window[:-1], previous[0][0][1:])
        if step >= 1:
            distinct_last_two += not torch.equal(window[-1], window[-2])
    # Not C copies of the current frame: with the shift check above, frames that differ prove real history.
    # (About 80% of consecutive 32x32 frames differ here; a slow arm leaves some pixel-identical.)
    assert distinct_last_two > 0.5 * sum(step >= 1 for _, _, step, _ in pushed)


def test_each_distinct_frame_runs_the_transformers_cnn_once_per_gradient_step(maniskill_ok, rgb_run):
    """BC: a minibatch of T's windows embeds each distinct frame once (they share most frames). Stage 2: an update
    embeds w_t's frames once, with gradients, and o_{t+1}'s without: never w_{t+1}'s C frames a second time."""
    distinct, embedded = rgb_run["distinct"], rgb_run["embedded"]
    assert distinct and all(frames == unique for _, unique, frames in distinct)
    assert sum(unique for _, unique, _ in distinct) < 0.8 * sum(slots for slots, _, _ in distinct)  # 0.61 here
    B, C = 32, 3
    stage2_updates = load_checkpoint_file(rgb_run["run_dir"], "final")["run"]["update_count"] - load_checkpoint_file(
        rgb_run["run_dir"], "stage1")["run"]["update_count"]  # fmt: skip
    assert embedded.count((B * C, True)) == embedded.count((B, False)) == stage2_updates > 0
    assert (B * C, False) not in embedded
    assert len(rgb_run["frames_match"]) == stage2_updates and all(rgb_run["frames_match"])
    assert len(rgb_run["next_frames_match"]) == stage2_updates and all(rgb_run["next_frames_match"])
    # stage 1: the accelerator on windows of one observation; stage 2: the transformer on windows of C, with frames
    assert rgb_run["updates"].count(("actor", True, 1)) == len(rgb_run["updates"]) - stage2_updates > 0
    assert rgb_run["updates"][-stage2_updates:] == [("transformer", False, C)] * stage2_updates


def test_rgb_run_trains_both_stages_and_keeps_the_critics_encoder_at_the_switch(maniskill_ok, rgb_run):
    run_dir = rgb_run["run_dir"]
    stage1, final = load_checkpoint_file(run_dir, "stage1"), load_checkpoint_file(run_dir, "final")
    at_switch = rgb_run["stage2_entry"][0]["learner"]
    for name in ("encoder", "qf1", "qf2", "qf1_target", "qf2_target", "q_optimizer", "temperature", "alpha_optimizer"):
        assert_state_equal(stage1["learner"][name], at_switch[name], name)
    for name in ("encoder", "qf1", "transformer", "temperature"):  # stage 2 trains all of them
        assert any(not torch.equal(stage1["learner"][name][k], final["learner"][name][k]) for k in stage1["learner"][name])
    assert "actor" not in final["learner"]
    tags = scalars(run_dir)
    assert any(s > 250 for s, _ in tags["losses/actor_loss"]) and any(s <= 250 for s, _ in tags["losses/bc_loss"])
    assert final["run"]["global_step"] == 350


def test_start_line_reports_about_one_frame_plus_the_state_per_transition(maniskill_ok, rgb_run):
    out = rgb_run["out"]
    match = re.search(r"replay buffer: (\d+) slots of (\d+) bytes", out)
    assert match, out
    capacity, per_slot = int(match.group(1)), int(match.group(2))
    frame, state = 32 * 32 * 3, 4 * 28  # PullCube-v1: 28 state entries
    assert capacity == 1000 and frame + state < per_slot < frame + state + 64


def test_same_seed_same_rgb_run(maniskill_ok, tmp_path, monkeypatch):
    argv = [*RUN, "--stage1-steps", "130", "--stage2-steps", "30", "--learning-starts", "60", "--bc-frequency", "50"]
    runs = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        code, run_dir = run_script(rgb, argv, tmp_path / name, monkeypatch)
        assert code == 0
        runs.append(scalars(run_dir))
    a, b = runs
    assert a.keys() == b.keys() and "losses/qf_loss" in a and "losses/bc_loss" in a
    for tag in a:
        if tag not in ("charts/SPS", "charts/cpu_time"):  # timing tags
            assert a[tag] == b[tag], tag


def record_buffer_capacities(monkeypatch):
    """The capacity of every replay buffer a run allocates, in order."""
    capacities = []

    class Recording(rgb.ReplayBuffer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            capacities.append(self.capacity)

    monkeypatch.setattr(rgb, "ReplayBuffer", Recording)
    return capacities


def test_stage2_from_the_rgb_stage1_checkpoint_and_evaluate(maniskill_ok, rgb_run, tmp_path, monkeypatch, capsys):
    stage1 = os.path.join(rgb_run["run_dir"], "checkpoints", "stage1.pt")
    assert "stage-2 buffer starts with the newest 250 stage-1 transitions" in rgb_run["out"]  # the in-run carry
    capsys.readouterr()
    capacities = record_buffer_capacities(monkeypatch)
    code, run_dir = run_script(rgb, ["--checkpoint", stage1, "--stage2-steps", "50"], tmp_path, monkeypatch)
    assert code == 0 and "stage-2 buffer starts with the newest 250 stage-1 transitions" in capsys.readouterr().out
    # The saved stage-1 buffer at its size to read the carry from, then the 500-slot stage-2 buffer.
    assert capacities == [1000, 500]
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["global_step"] == 300 and final["run"]["switch_step"] == 250
    # The default carry (half of the 500-slot stage-2 buffer): the newest 250 slots of the saved stage 1, which holds
    # 250 steps and 5 rows of final frames (PullCube's episodes last 50 steps).
    saved_stage1 = load_checkpoint_file(rgb_run["run_dir"], "stage1")["buffer"]
    assert saved_stage1["size"] == 255
    for k in ("rgb", "state", "rewards", "episode_ids", "episode_steps"):
        assert torch.equal(final["buffer"][k][:250], saved_stage1[k][5:255]), k
    saved = load_checkpoint_file(rgb_run["run_dir"], "stage1")["learner"]
    assert any(not torch.equal(saved["encoder"][k], final["learner"]["encoder"][k]) for k in saved["encoder"])
    capsys.readouterr()
    final_path = os.path.join(run_dir, "checkpoints", "final.pt")
    code, _ = run_script(rgb, ["--checkpoint", final_path, "--evaluate"], tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0 and "transformer: return mean" in out and "success_once" in out, out


# ---------------------------------------------------------------------------------------
# The image versions of the generic end-to-end tests (conftest.RGB_COVERED_ELSEWHERE), on short real runs
# ---------------------------------------------------------------------------------------
def test_every_critic_target_moves_by_tau_per_update_in_the_rgb_run(maniskill_ok, rgb_run):
    """SAC has no target actors: the critic targets move by exactly tau after every gradient step, of both stages."""
    updates = rgb_run["soft_updates"]
    stage1 = load_checkpoint_file(rgb_run["run_dir"], "stage1")
    final = load_checkpoint_file(rgb_run["run_dir"], "final")
    assert 0 < stage1["run"]["update_count"] < final["run"]["update_count"]  # updates in both stages
    assert all(exact for *_, exact in updates), "a soft update did not move its target by exactly tau"
    assert {tau for _, tau, _ in updates} == {final["args"]["tau"]} == {0.005}  # ManiSkill's default
    assert [name for name, *_ in updates] == [("qf1", "qf2")] * final["run"]["update_count"]


def test_maniskill_episode_ends_are_time_limits_stored_as_not_terminated(maniskill_ok, rgb_run):
    """ignore_terminations: every PullCube episode ends at its 50-step limit, stored with terminated 0 (the
    critics bootstrap through it; test_critic_target_bootstraps_from_o_t1_and_stops_only_at_terminal_states)."""
    saved = load_checkpoint_file(rgb_run["run_dir"], "final")["buffer"]
    finals = (saved["episode_steps"] == 50).nonzero().squeeze(1)  # the rows of final frames, one step past the last
    assert len(finals) >= 6 and torch.equal(saved["episode_steps"][finals - 1], torch.full_like(finals, 49))
    assert (saved["episode_steps"][: saved["size"]] <= 50).all() and not saved["sampleable"][finals].any()
    assert not saved["terminations"].any()


SHORT = ["--env-id", "PullCube-v1", "--buffer-size", "1000", "--stage2-buffer-size", "500", "--context-len", "3",
         *RGB_TINY, "--learning-starts", "40"]  # fmt: skip


def assert_no_slot_pairs_two_episodes(rb):
    """Every sampleable slot k finds its o_{t+1} in slot k + N: the same episode, one step on (a final frame, at an
    episode end). Returns the sampleable slots."""
    slots = rb.sampleable.nonzero().squeeze(1)
    following = (slots + rb.num_envs) % rb.capacity
    bad = (rb.episode_ids[following] != rb.episode_ids[slots]) | (rb.episode_steps[following] != rb.episode_steps[slots] + 1)
    assert not bad.any(), f"slots {slots[bad].tolist()} pair a frame with another episode's"
    return slots


def read_lines(stream, lines):
    for line in stream:
        lines.put(line)
    lines.put(None)


def test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length(
    maniskill_ok, tmp_path, monkeypatch, capsys
):
    """An accelerator-only run gets SIGTERM after its checkpoint at step 60; the command it
    prints (run here in-process, to look inside) goes on from exactly the saved state to the run's own 120 steps."""
    argv = [*SHORT, "--stage1-steps", "120", "--stage2-steps", "0", "--bc-frequency", "50",
            "--checkpoint-frequency", "60"]  # fmt: skip
    proc = subprocess.Popen([sys.executable, os.path.join(REPO, "sac_accel_rgb.py"), *argv], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    lines, errors = queue.Queue(), queue.Queue()
    threading.Thread(target=read_lines, args=(proc.stdout, lines), daemon=True).start()
    threading.Thread(target=read_lines, args=(proc.stderr, errors), daemon=True).start()
    deadline = time.time() + 300
    try:
        while True:
            line = lines.get(timeout=max(deadline - time.time(), 0.1))  # a silent hang fails here (queue.Empty)
            assert line is not None, "the run ended before its checkpoint at step 60"
            if "checkpoints/latest.pt" in line:
                break
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    finally:
        proc.kill()
    err = "".join(iter(errors.get, None))
    assert proc.returncode == 143, err
    path = err.split("resume with: python ")[1].split(" --checkpoint ")[1].split()[0]
    saved = torch.load(os.path.join(tmp_path, path), weights_only=True)
    step, saved_rb = saved["run"]["global_step"], saved["buffer"]
    assert 60 <= step < 120 and saved["run"]["stage"] == 1 and saved_rb["size"] == step + step // 50  # + final rows
    assert saved["run"]["update_count"] > 0 and saved["run"]["bc_steps"] > 0
    for name in rgb.Learner.OPTIMIZERS:
        assert len(saved["learner"][name]["state"]) > 0, f"{name} saved without its state"

    sessions, added_ids = [], []

    def snapshot(s):
        sessions.append(s)
        return {**learner_snapshot(s), "rb": copy.deepcopy(rgb.buffer_state(s.rb))}

    entry = Capture(monkeypatch, rgb, "run_stage1", snapshot)
    original_add = rgb.ReplayBuffer.add

    def spy_add(self, obs, final_obs, actions, rewards, terminations, done, episode_ids, episode_steps):
        added_ids.extend(episode_ids.tolist())
        return original_add(self, obs, final_obs, actions, rewards, terminations, done, episode_ids, episode_steps)

    monkeypatch.setattr(rgb.ReplayBuffer, "add", spy_add)
    capsys.readouterr()
    code, run_dir = run_script(rgb, ["--checkpoint", path], tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0
    assert f"resumed from {path} at step {step}" in out and "the saved RNG stream continues" in out
    (state,) = entry.calls
    assert_state_equal(state["learner"], saved["learner"], "learner")  # every network and optimizer
    assert torch.equal(state["rng"], saved["rng"]["torch"])
    assert state["rb_size"] == saved_rb["size"]
    loaded = state["rb"]  # the saved buffer, slot for slot
    for k in rgb.ReplayBuffer.KEYS:
        assert torch.equal(loaded[k], saved_rb[k]), k
    # The newest saved step's o_{t+1} never comes (the envs restart): it is never sampled, every older step is.
    rb, newest = sessions[0].rb, saved_rb["size"] - 1
    assert not rb.sampleable[newest] and rb.sampleable[:newest].sum() == step - 1
    assert_no_slot_pairs_two_episodes(rb)
    # Episode ids continue: no new episode can be joined to a saved one in a window.
    saved_ids = saved_rb["episode_ids"][:step]
    assert min(added_ids) > saved_ids.max() >= 1
    # Run length from the checkpoint: the accelerator-only run stays one, to its own budget.
    assert "== stage 2" not in out and "done: 120 steps" in out
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["global_step"] == 120 and final["run"]["stage"] == 1 and final["args"]["stage2_steps"] == 0


SWITCH = [*SHORT, "--stage1-steps", "1000", "--stage2-steps", "10", "--eval-frequency", "60", "--bc-frequency", "60",
          "--switch-threshold", "-1e9"]  # fmt: skip


@pytest.fixture(scope="module")
def switch_run(tmp_path_factory):
    """Stage 1 ended by --switch-threshold at its first evaluation after a
    BC round: step 60, mid-episode (PullCube's episodes last 50 steps); then 10 stage-2 steps. Records every window
    pushed into T with the rollout's own window and the labels of both, T at the BC round, and the stage-2 session."""
    require_vulkan()
    tmp = tmp_path_factory.mktemp("rgb_switch")
    mp = pytest.MonkeyPatch()
    sessions, pushed, bc_rounds = [], [], []
    try:
        Capture(mp, rgb, "run_stage1", sessions.append)
        stage2 = Capture(mp, rgb, "run_stage2", lambda s: s)
        original_add, original_bc_round = rgb.TrajectoryBuffer.add, rgb.bc_round

        def recording_add(self, windows, labels):
            learner, seen = sessions[0].learner, sessions[0].rollout.window.windows
            with torch.no_grad():
                label_of = lambda w: torch.cat(learner.actor(learner.encode(w[:, -1])), 1)
                pushed.append({"windows": Obs(windows.rgb.clone(), windows.state.clone()),
                               "seen": Obs(seen.rgb.clone(), seen.state.clone()), "labels": labels.clone(),
                               "label_of_seen": label_of(seen)})  # fmt: skip
            original_add(self, windows, labels)

        def recording_bc_round(learner, trajectories, args):
            bc_rounds.append(trajectories.windows.rgb[: trajectories.size].clone())
            return original_bc_round(learner, trajectories, args)

        mp.setattr(rgb.TrajectoryBuffer, "add", recording_add)
        mp.setattr(rgb, "bc_round", recording_bc_round)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            code, run_dir = run_script(rgb, SWITCH, tmp, mp)
    finally:
        mp.undo()
    assert code == 0
    return {"run_dir": run_dir, "pushed": pushed, "bc_rounds": bc_rounds, "stage2": stage2.calls, "out": out.getvalue()}


def test_pushed_windows_are_the_rollouts_own_labelled_by_the_accelerator(maniskill_ok, switch_run):
    """Each pushed window is the one the rollout acted on (frames and states as seen: no state noise on images), its
    label the accelerator's on it; BC runs without Alg. 4's ascent (not offered on images)."""
    pushed = switch_run["pushed"]
    assert len(pushed) == 60 - 40  # every step after the random phase, up to the BC round at 60
    for p in pushed:
        assert torch.equal(p["windows"].rgb, p["seen"].rgb) and torch.equal(p["windows"].state, p["seen"].state)
        torch.testing.assert_close(p["labels"], p["label_of_seen"], rtol=0, atol=1e-6)
    (in_T,) = switch_run["bc_rounds"]
    assert torch.equal(in_T, torch.cat([p["seen"].rgb for p in pushed]))  # T keeps the frames, uint8, as seen
    tags = scalars(switch_run["run_dir"])
    assert steps_of(tags, "losses/bc_loss") == [60] and "losses/ascent_loss" not in tags


def test_switch_threshold_ends_stage1_early_in_an_rgb_run(maniskill_ok, switch_run):
    """The threshold is reached by any eval, but counts only from the first BC round on: the eval at step 60."""
    stage1 = load_checkpoint_file(switch_run["run_dir"], "stage1")
    assert stage1["run"]["global_step"] == 60 and stage1["run"]["bc_steps"] == 2
    assert len(stage1["run"]["transformer_evals"]) == 1
    assert "== stage 2 at step 60" in switch_run["out"]
    final = load_checkpoint_file(switch_run["run_dir"], "final")
    assert "threshold" in final["run"]["switch_reason"] and final["run"]["switch_step"] == 60
    assert final["run"]["global_step"] == 70 and final["args"]["stage1_steps"] == 1000
    assert_no_slot_pairs_two_episodes(switch_run["stage2"][0].rb)  # the in-run hand-over: one rollout goes on


def test_stage2_from_a_mid_episode_stage1_checkpoint_pairs_no_frame_with_another_episode(
    maniskill_ok, switch_run, tmp_path, monkeypatch
):
    """stage1.pt at step 60 ends mid-episode (step 9 of the second); stage 2 from it resets the envs, so the newest
    carried step's next slot holds another episode's first frame: that step is never sampled."""
    ck = os.path.join(switch_run["run_dir"], "checkpoints", "stage1.pt")
    carry = torch.load(ck, weights_only=True)["buffer"]
    # 50 steps, the row of final frames, 10 steps of the second episode
    assert carry["size"] == 61 and carry["episode_steps"][60] == 9 and not carry["sampleable"][60]
    capacities = record_buffer_capacities(monkeypatch)
    entry = Capture(monkeypatch, rgb, "run_stage2", lambda s: s)
    code, run_dir = run_script(rgb, ["--checkpoint", ck, "--stage2-steps", "10"], tmp_path, monkeypatch)
    assert code == 0
    assert (
        capacities == [carry["capacity"], 500] and len(carry["actions"]) == 61
    )  # the saved buffer at its size; filled slots saved
    rb = entry.calls[0].rb
    assert len(assert_no_slot_pairs_two_episodes(rb)) == 60 - 1 + 10 - 1  # all but the two newest steps of a rollout
    assert rb.episode_ids[61:71].min() > rb.episode_ids[:61].max()  # the resumed envs' new episode
    assert not rb.sampleable[60]  # the newest carried step
    in_run = switch_run["stage2"][0].rb  # the in-run hand-over stored o_{t+1} of that step in slot 61
    assert not torch.equal(rb.rgb[61], in_run.rgb[61])  # this run's slot 61: the reset frame
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["switch_step"] == 60 and final["run"]["global_step"] == 70


def test_transformer_from_scratch_allocates_only_the_stage2_buffer(maniskill_ok, tmp_path, monkeypatch, capsys):
    """--stage1-steps 0: stage 2 alone, random actions for learning_starts steps, the random transformer at
    learning_rate, no accelerator; no stage-1 loop runs, so no stage-1 buffer is allocated or printed."""
    capacities = record_buffer_capacities(monkeypatch)
    code, run_dir = run_script(rgb, [*SHORT, "--stage1-steps", "0", "--stage2-steps", "60"], tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert code == 0
    assert capacities == [500]
    assert len(re.findall(r"^  replay buffer: ", out, re.MULTILINE)) == 1
    assert "stage 1: none (the transformer learns from scratch)" in out
    tags = scalars(run_dir)
    assert {v for _, v in tags["charts/stage"]} == {2.0}
    assert "eval/accelerator_return" not in tags and "losses/bc_loss" not in tags
    assert min(steps_of(tags, "losses/actor_loss")) > 40  # random warm-up first
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["switch_step"] == 0 and final["run"]["global_step"] == 60 and "actor" not in final["learner"]
    lr = final["learner"]["transformer_optimizer"]["param_groups"][0]["lr"]
    assert lr == final["args"]["learning_rate"] != final["args"]["stage2_actor_lr"]


def test_non_finite_loss_stops_the_rgb_run_without_saving_the_poisoned_state(maniskill_ok, tmp_path, monkeypatch, capsys):
    """Rewards turn NaN from env step 60 on: the first NaN critic loss is the run's last (no training on NaN), exit
    1 with the clear message; a checkpoint every step shows the last one holds the state before the NaN update."""
    sessions, finite = [], []
    Capture(monkeypatch, rgb, "run_stage1", sessions.append)
    original_step, original_watch = rgb.VecEnv.step, rgb.LossMonitor.watch

    def nan_step(self, actions, host_actions=None):
        obs, final_obs, rewards, terminated, done, finished = original_step(self, actions, host_actions)
        if self is sessions[0].envs and sessions[0].run.global_step >= 60:
            rewards = torch.full_like(rewards, float("nan"))
        return obs, final_obs, rewards, terminated, done, finished

    def spy_watch(self, name, loss):
        if name == "qf_loss":
            finite.append(bool(torch.isfinite(loss)))
        return original_watch(self, name, loss)

    monkeypatch.setattr(rgb.VecEnv, "step", nan_step)
    monkeypatch.setattr(rgb.LossMonitor, "watch", spy_watch)
    argv = [*SHORT, "--stage1-steps", "200", "--stage2-steps", "0", "--checkpoint-frequency", "1"]
    code, run_dir = run_script(rgb, argv, tmp_path, monkeypatch)
    assert code == 1
    err = capsys.readouterr().err
    assert "error: non-finite qf_loss" in err and "stopping without saving the poisoned state" in err
    assert finite.count(False) == 1 and finite[-1] is False  # stopped right after the first NaN loss
    step = int(err.split("by step ")[1].split(";")[0])
    assert 61 < step < 200  # a NaN transition is sampled from step 62 on
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == ["latest.pt"]
    saved = load_checkpoint_file(run_dir, "latest")
    assert saved["run"]["global_step"] == step - 1  # the state before the NaN update
    for module in rgb.Learner.MODULES:
        assert all(torch.isfinite(v).all() for v in saved["learner"][module].values()), module


def test_envs_that_end_their_episodes_at_different_steps_are_refused():
    rb = make_buffer(capacity=100, num_envs=2)
    with pytest.raises(RuntimeError, match="1 of 2 envs ended an episode"):
        rb.add(frames_of([1, 2]), frames_of([3, 4]), torch.zeros(2, ACT_DIM), torch.zeros(2), torch.zeros(2),
               torch.tensor([True, False]), torch.tensor([0, 1]), torch.tensor([0, 0]))  # fmt: skip
    assert rb.size == 0


def test_a_carry_smaller_than_one_row_leaves_the_stage2_buffer_empty_and_nothing_sampleable():
    source = make_buffer(capacity=100, num_envs=4)
    source.add(frames_of([1, 2, 3, 4]), frames_of([5, 6, 7, 8]), torch.zeros(4, ACT_DIM), torch.zeros(4), torch.zeros(4),
               torch.tensor([False] * 4), torch.arange(4), torch.zeros(4, dtype=torch.long))  # fmt: skip
    rb = make_buffer(capacity=100, num_envs=4)
    assert rb.copy_newest(source, 3) == 0 and not rb.open
    rb.add(frames_of([5, 6, 7, 8]), frames_of([9, 10, 11, 12]), torch.zeros(4, ACT_DIM), torch.zeros(4), torch.zeros(4),
           torch.tensor([False] * 4), torch.arange(4), torch.ones(4, dtype=torch.long))  # fmt: skip
    assert rb.sampleable.sum() == 0  # no all-zero rows of episode -1 became transitions
