"""Every TD3 update of td3_accel_mlp.py and td3_accel_lstm_pomdp.py against a plain computation written here.

Each test builds a Learner from the script's own Args with small networks, and a batch made by hand: per sample
a window w_t of C observations, o_t = w_t[:, -1], the next observation o_{t+1}, and w_{t+1} = w_t shifted by one
with o_{t+1} appended. The expected values are computed here, on deep copies of the networks, with torch only
(F.mse_loss, torch.minimum, torch.clamp, a fresh torch.optim.Adam), never with the script's helper under test.
The target networks are perturbed away from the online ones, so a helper that reads the wrong one is seen.

Both scripts do a TD3 update in one call, td3_update(learner, actor, batch, update_count, args): the critic step
every time, the actor step and the soft target updates when update_count is a multiple of policy_frequency (2
here). The critic tests call it with update_count 1 (the critic step alone), the actor test with update_count 2,
and build the actor step's expected values from the actor as it was before the call and Q1 as the critic step
left it.

The scripts' networks are given windows. The MLP script's critics and accelerator read o_t, the window's last
observation: the expected values here give them o_t alone, as a window of one, and the script the whole window.
Its transformer, and all of the LSTM script's networks, read whole windows (the LSTM script's critic and actor
steps also clip the gradient norm at args.max_grad_norm, set low here so it acts).
"""

import copy
import importlib
import types

import pytest
import torch
import torch.nn.functional as F

from tests.conftest import LSTM_TINY, TINY, load_checkpoint_file, run_script

TD3_SCRIPTS = ["td3_accel_mlp", "td3_accel_lstm_pomdp"]
CPU = torch.device("cpu")
OBS_DIM, ACT_DIM, C, B = 4, 2, 3, 16
SEED = 1234  # the seed of every update call (the smoothing noise, BC's shuffles and dropout)
ATOL = 1e-6


@pytest.fixture(params=TD3_SCRIPTS)
def m(request):
    return importlib.import_module(request.param)


def is_lstm(m):
    return m.SCRIPT_NAME == "td3_accel_lstm_pomdp"


def make_args(m, **overrides):
    # policy_noise 1 with noise_clip 0.8: some draws are clipped, some smoothed actions leave [-1, 1], and some of
    # the clipped ones stay inside (there the clip shows in the target).
    values = {
        "context_len": C,
        "d_model": 32,
        "n_layers": 1,
        "n_heads": 2,
        "d_ff": 64,
        "dropout": 0.0,
        "hidden_dim": 16 if is_lstm(m) else 32,
        "gamma": 0.9,
        "tau": 0.3,
        "policy_noise": 1.0,
        "noise_clip": 0.8,
        "learning_rate": 1e-3,
        "bc_learning_rate": 1e-3,
        "stage2_actor_lr": 2e-3,
        "bc_epochs": 2,
        "bc_batch_size": 4,
        "stage2_carry_transitions": 0,
    }
    if is_lstm(m):
        values.update(lstm_dropout=0.0, max_grad_norm=0.01)
    values.update(overrides)
    return m.Args(**values)


def make_learner(m, args, stage=1):
    """A fresh Learner whose target networks differ from the online ones; stage 2: after the hand-over."""
    torch.manual_seed(0)
    learner = m.Learner(args, OBS_DIM, ACT_DIM, CPU)
    with torch.no_grad():
        for name in ("actor_target", "qf1_target", "qf2_target", "transformer_target"):
            for p in getattr(learner, name).parameters():
                p.add_(0.3 * torch.randn_like(p))
    if stage == 2:
        learner.start_stage2(args.stage2_actor_lr)
    return learner


def make_batch(m, seed=5):
    """w_t and w_{t+1} by hand: w_{t+1} is w_t without its oldest slot, with o_{t+1} appended."""
    g = torch.Generator().manual_seed(seed)
    windows = torch.randn(B, C, OBS_DIM, generator=g)
    next_obs = torch.randn(B, OBS_DIM, generator=g)
    next_windows = torch.stack([torch.cat([w[1:], o[None]], 0) for w, o in zip(windows, next_obs)])
    assert torch.equal(next_windows[:, :-1], windows[:, 1:]) and torch.equal(next_windows[:, -1], next_obs)
    return m.Batch(
        obs=windows[:, -1].clone(),
        next_obs=next_obs,
        actions=torch.rand(B, ACT_DIM, generator=g) * 2 - 1,
        rewards=torch.randn(B, generator=g),
        terminations=(torch.arange(B) % 3 == 0).float(),  # both kinds
        windows=windows,
        next_windows=next_windows,
    )


def critic_input(m, batch):
    """What the critics read for (s_t, a_t): o_t alone (a window of one) for the MLP critics, w_t for the LSTM ones."""
    return batch.windows if is_lstm(m) else batch.obs[:, None]


def critic_next_input(m, batch):
    return batch.next_windows if is_lstm(m) else batch.next_obs[:, None]


def actor_name(stage):
    """The name td3_update takes: the accelerator's actor in stage 1, the transformer in stage 2."""
    return "actor" if stage == 1 else "transformer"


def critic_step(m, learner, batch, stage, args):
    """td3_update with an update_count that is no multiple of policy_frequency: the critic step alone."""
    assert args.policy_frequency == 2
    stats = m.td3_update(learner, actor_name(stage), batch, 1, args)
    assert set(stats) == {"qf_loss", "qf1_values"}  # no actor step
    return stats


def stage_target_actor(m, learner, batch, stage):
    """Stage 1: the accelerator's target on o_{t+1} (MLP) or w_{t+1} (LSTM); stage 2: the target transformer on
    w_{t+1}."""
    if stage == 1:
        return learner.actor_target, critic_next_input(m, batch)
    return learner.transformer_target, batch.next_windows


def stage_actor(m, learner, batch, stage):
    if stage == 1:
        return learner.actor, learner.actor_optimizer, critic_input(m, batch)
    return learner.transformer, learner.transformer_optimizer, batch.windows


def hand_target(
    learner, target_actor, next_actor_input, next_critic_input, batch, args, seed=SEED, clip_noise=True, clamp_action=True
):
    """y = r + gamma (1 - term) min(Q1'(s', a'), Q2'(s', a')), a' = clip(pi'(s') + clip(eps * sigma, -c, c), -1, 1),
    eps the first normal draw after seeding (what the update draws first). clip_noise / clamp_action False: the
    wrong targets without either clip, to show that the batch tells them apart."""
    with torch.no_grad():
        torch.manual_seed(seed)
        raw_noise = torch.randn(batch.actions.shape) * args.policy_noise
        noise = torch.maximum(torch.minimum(raw_noise, torch.tensor(args.noise_clip)), torch.tensor(-args.noise_clip))
        smoothed = target_actor(next_actor_input) + (noise if clip_noise else raw_noise)
        next_actions = torch.maximum(torch.minimum(smoothed, torch.tensor(1.0)), torch.tensor(-1.0))
        if not clamp_action:
            next_actions = smoothed
        q1 = learner.qf1_target(next_critic_input, next_actions)
        q2 = learner.qf2_target(next_critic_input, next_actions)
        y = batch.rewards + args.gamma * (1.0 - batch.terminations) * torch.minimum(q1, q2)
    return y, {"raw_noise": raw_noise, "smoothed": smoothed, "q1": q1, "q2": q2}


def clip_by_hand(params, max_norm):
    """torch's clip_grad_norm_: scale all gradients by max_norm / (total norm + 1e-6) when that is below 1."""
    total = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in params if p.grad is not None)).float()
    scale = min(1.0, max_norm / (total.item() + 1e-6))
    for p in params:
        if p.grad is not None:
            p.grad.mul_(scale)
    return total.item()


def grads_at_step(optimizer):
    """The gradients the optimizer steps with (after any clipping), recorded by a step pre-hook."""
    seen = []

    def hook(opt, args, kwargs):
        seen.append([None if p.grad is None else p.grad.clone() for g in opt.param_groups for p in g["params"]])

    return seen, optimizer.register_step_pre_hook(hook)


def spy_mse_targets(m, monkeypatch):
    """The second argument of every F.mse_loss the script calls (the critic target y)."""
    targets = []

    def mse_loss(x, y, *args, **kwargs):
        targets.append(y.detach().clone())
        return F.mse_loss(x, y, *args, **kwargs)

    names = {k: getattr(F, k) for k in dir(F) if not k.startswith("_")}
    monkeypatch.setattr(m, "F", types.SimpleNamespace(**{**names, "mse_loss": mse_loss}))
    return targets


def snapshot(learner, names):
    return {
        n: {k: v.clone() for k, v in getattr(learner, n).state_dict().items()}
        for n in names
        if getattr(learner, n) is not None
    }


def assert_unchanged(learner, before):
    for n, state in before.items():
        for k, v in getattr(learner, n).state_dict().items():
            assert torch.equal(v, state[k]), f"{n}.{k} changed"


def assert_params_close(actual, expected, what):
    for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=ATOL, msg=lambda s, i=i: f"{what} tensor {i}: {s}")


def fresh_adam(params, lr):
    """torch's Adam as the scripts make it (fused, default betas and eps): the same kernel step for step, so the
    parameters whose gradient is zero in exact arithmetic (the attention's key bias: rounding noise, which Adam
    scales up to a step of lr) stay equal too."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def monitor(m):
    return m.LossMonitor(m.LOSS_NAMES, CPU)


# ---------------------------------------------------------------------------------------
# 1. The critic update: clipped double-Q target with target policy smoothing, loss, one Adam step
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2])
def test_critic_update_matches_clipped_double_q_by_hand(m, stage, monkeypatch):
    args = make_args(m)
    learner = make_learner(m, args, stage)
    batch = make_batch(m)
    target_actor, next_actor_input = stage_target_actor(m, learner, batch, stage)
    next_critic = critic_next_input(m, batch)
    y, parts = hand_target(learner, target_actor, next_actor_input, next_critic, batch, args)
    # The batch exercises every part of the target: the noise clip and the action clamp each change y (a noise
    # clipped to c that the clamp to [-1, 1] cuts anyway would not), the min takes either twin, some transitions
    # are terminal and some not.
    for off in ({"clip_noise": False}, {"clamp_action": False}):
        wrong, _ = hand_target(learner, target_actor, next_actor_input, next_critic, batch, args, **off)
        assert (wrong - y).abs().max() > 1e-4, off
    assert (parts["q1"] < parts["q2"]).any() and (parts["q2"] < parts["q1"]).any()
    assert batch.terminations.min() == 0 and batch.terminations.max() == 1

    # The update by hand on copies of the critics: MSE(Q1, y) + MSE(Q2, y), then one step of a fresh Adam.
    qf1, qf2 = copy.deepcopy(learner.qf1), copy.deepcopy(learner.qf2)
    q1_values = qf1(critic_input(m, batch), batch.actions)
    loss = F.mse_loss(q1_values, y) + F.mse_loss(qf2(critic_input(m, batch), batch.actions), y)
    loss.backward()
    params = [*qf1.parameters(), *qf2.parameters()]
    if is_lstm(m):
        assert clip_by_hand(params, args.max_grad_norm) > args.max_grad_norm  # the clip acts
    grads = [p.grad.clone() for p in params]
    fresh_adam(params, args.learning_rate).step()

    others = snapshot(learner, [n for n in learner.MODULES if n not in ("qf1", "qf2")])
    targets = spy_mse_targets(m, monkeypatch)
    seen, hook = grads_at_step(learner.q_optimizer)
    torch.manual_seed(SEED)
    stats = critic_step(m, learner, batch, stage, args)
    hook.remove()
    qf_loss, qf1_values = stats["qf_loss"], stats["qf1_values"]

    assert len(targets) == 2
    for target in targets:
        torch.testing.assert_close(target, y, rtol=1e-6, atol=ATOL)
    torch.testing.assert_close(qf_loss, loss.detach(), rtol=1e-6, atol=ATOL)
    torch.testing.assert_close(qf1_values, q1_values.detach(), rtol=1e-6, atol=ATOL)
    assert len(seen) == 1
    assert_params_close(seen[0], grads, "critic gradient")
    assert_params_close([*learner.qf1.parameters(), *learner.qf2.parameters()], params, "critic after the step")
    assert_unchanged(learner, others)  # targets, actors, transformer: not touched by a critic-only update


@pytest.mark.parametrize("stage", [1, 2])
def test_critic_target_discounts_by_gamma_and_stops_at_terminations(m, stage, monkeypatch):
    """y = r + gamma (1 - term) next_q, term for term: with gamma 0, y is r; a terminal transition's y is r for any
    gamma; elsewhere y - r scales with gamma (the same bootstrap value divided by 0.5 and by 0.9), never 0."""
    batch = make_batch(m)
    ys = {}
    for gamma in (0.0, 0.5, 0.9):
        args = make_args(m, gamma=gamma)
        learner = make_learner(m, args, stage)
        targets = spy_mse_targets(m, monkeypatch)
        torch.manual_seed(SEED)
        critic_step(m, learner, batch, stage, args)
        ys[gamma] = targets[0]
    torch.testing.assert_close(ys[0.0], batch.rewards, rtol=0, atol=ATOL)
    alive = batch.terminations == 0
    bootstrap = (ys[0.9] - batch.rewards)[alive] / 0.9
    torch.testing.assert_close((ys[0.5] - batch.rewards)[alive] / 0.5, bootstrap, rtol=1e-4, atol=1e-5)
    assert bootstrap.abs().min() > 1e-4
    torch.testing.assert_close(ys[0.9][~alive], batch.rewards[~alive], rtol=0, atol=ATOL)


# ---------------------------------------------------------------------------------------
# 2. The actor update: -Q1(s, pi(s)).mean(), only the actor steps; then the soft target updates
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2])
def test_actor_update_ascends_q1_and_changes_only_the_actor(m, stage):
    """td3_update at an update_count that is a multiple of policy_frequency: after the critic step, the actor step on
    -Q1(s, pi(s)).mean() with Q1 as the critic step left it (dropout on: the actor in train mode) moves the actor
    alone, neither the critics nor their Adam; then qf1, qf2 and that actor's target move by tau toward the online
    networks, and the actor is back in eval mode."""
    args = make_args(m)
    learner = make_learner(m, args, stage)
    batch = make_batch(m)
    actor, optimizer, actor_input = stage_actor(m, learner, batch, stage)
    name = actor_name(stage)
    targets = ("qf1_target", "qf2_target", f"{name}_target")
    start_actor = copy.deepcopy(actor)  # the actor step starts from the actor as it is before the call
    before = snapshot(learner, learner.MODULES)
    targets_before = {t: [p.detach().clone() for p in getattr(learner, t).parameters()] for t in targets}

    after_critic_step, actor_modes = [], []
    post_hook = learner.q_optimizer.register_step_post_hook(
        lambda *_: after_critic_step.append(snapshot(learner, learner.MODULES))
    )
    mode_hook = optimizer.register_step_pre_hook(lambda *_: actor_modes.append(actor.training))
    seen, hook = grads_at_step(optimizer)
    torch.manual_seed(SEED)
    stats = m.td3_update(learner, name, batch, args.policy_frequency, args)
    for h in (post_hook, mode_hook, hook):
        h.remove()
    assert set(stats) == {"qf_loss", "qf1_values", "actor_loss"}
    assert actor_modes == [True] and not actor.training  # dropout in the actor step only

    # The critic step came first and moved the critics alone; the actor step then moved neither them nor the
    # critics' Adam (one step of it in the whole call).
    assert len(after_critic_step) == 1
    critic_step_state = after_critic_step[0]
    assert any(not torch.equal(v, before["qf1"][k]) for k, v in critic_step_state["qf1"].items())
    for n in before:
        if n not in ("qf1", "qf2"):
            for k, v in critic_step_state[n].items():
                assert torch.equal(v, before[n][k]), f"{n}.{k} moved in the critic step"
    assert_unchanged(learner, {n: critic_step_state[n] for n in ("qf1", "qf2")})  # not by the actor step
    assert all(state["step"].item() == 1 for state in learner.q_optimizer.state_dict()["state"].values())

    # The actor step by hand: from the actor before the call, through Q1 after the critic step (= Q1 now).
    own_actor, own_qf1 = copy.deepcopy(start_actor).train(), copy.deepcopy(learner.qf1)
    q = own_qf1(critic_input(m, batch), own_actor(actor_input))
    loss = -q.mean()
    loss.backward()
    params = list(own_actor.parameters())
    if is_lstm(m):
        assert clip_by_hand(params, args.max_grad_norm) > args.max_grad_norm
    grads = [p.grad.clone() for p in params]
    fresh_adam(params, optimizer.param_groups[0]["lr"]).step()
    # The same loss with Q2, on o_{t+1} / w_{t+1}, or through Q1 before the critic step would differ: the value
    # check below tells them apart.
    with torch.no_grad():
        start_actions = start_actor(actor_input)
        assert (learner.qf2(critic_input(m, batch), start_actions).mean() + loss).abs() > 1e-5
        assert (learner.qf1(critic_next_input(m, batch), start_actions).mean() + loss).abs() > 1e-5
        old_qf1 = copy.deepcopy(learner.qf1)
        old_qf1.load_state_dict(before["qf1"])
        assert (old_qf1(critic_input(m, batch), start_actions).mean() + loss).abs() > 1e-5

    torch.testing.assert_close(stats["actor_loss"], loss.detach(), rtol=1e-6, atol=ATOL)
    assert len(seen) == 1
    assert_params_close(seen[0], grads, f"{name} gradient")
    assert_params_close(list(actor.parameters()), params, f"{name} after the step")

    # The soft updates: theta' <- theta' + tau (theta - theta') for qf1, qf2 and the actor's target, theta the
    # online networks after both steps.
    for t in targets:
        online = getattr(learner, t.removesuffix("_target")).parameters()
        expected = [old + args.tau * (o.detach() - old) for old, o in zip(targets_before[t], online, strict=True)]
        assert_params_close(list(getattr(learner, t).parameters()), expected, t)
    assert_unchanged(learner, {n: s for n, s in before.items() if n not in ("qf1", "qf2", name, *targets)})


# ---------------------------------------------------------------------------------------
# 3. Behaviour cloning (Alg. 3) and the ascent step (Alg. 4)
# ---------------------------------------------------------------------------------------
def bc_data(n=10, seed=7):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, C, OBS_DIM, generator=g), torch.rand(n, ACT_DIM, generator=g) * 2 - 1


def lerp_by_hand(target, online, tau):
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.copy_(tau * o + (1 - tau) * t)


@pytest.mark.parametrize("ascent", [False, True], ids=["bc", "bc+ascent"])
def test_bc_round_matches_plain_bc_steps(m, ascent):
    """bc_epochs shuffled passes (torch.randperm after seeding) of minibatch steps on MSE(pi_theta(w), label), the
    target transformer lerped by tau after each; with --ascent each BC step is followed by a step of its own Adam on
    -Q1(o_t or w, pi_theta(w)).mean() and another lerp. Dropout 0.1: BC trains in train mode, the same draws here."""
    args = make_args(m, dropout=0.1, ascent=ascent, bc_epochs=2, bc_batch_size=4)
    learner = make_learner(m, args)
    windows, labels = bc_data()
    n = windows.shape[0]
    T = m.TrajectoryBuffer(n, C, OBS_DIM, ACT_DIM, CPU)
    T.add(windows, labels)

    net, target, qf1 = (copy.deepcopy(getattr(learner, k)) for k in ("transformer", "transformer_target", "qf1"))
    bc_opt = fresh_adam(net.parameters(), args.bc_learning_rate)
    ascent_opt = fresh_adam(net.parameters(), args.bc_learning_rate)
    torch.manual_seed(SEED)
    net.eval()
    with torch.no_grad():
        fresh = F.mse_loss(net(windows), labels)
    net.train()
    bc_losses, ascent_losses = [], []
    for _ in range(args.bc_epochs):
        order = torch.randperm(n)
        for start in range(0, n, args.bc_batch_size):
            idx = order[start : start + args.bc_batch_size]
            w, y = windows[idx], labels[idx]
            loss = ((net(w) - y) ** 2).mean()
            bc_opt.zero_grad()
            loss.backward()
            bc_opt.step()
            lerp_by_hand(target, net, args.tau)
            bc_losses.append(loss.item())
            if ascent:
                critic_in = w if is_lstm(m) else w[:, -1:]  # the MLP critic on o_t alone
                a_loss = -qf1(critic_in, net(w)).mean()
                ascent_opt.zero_grad()
                a_loss.backward()
                ascent_opt.step()
                lerp_by_hand(target, net, args.tau)
                ascent_losses.append(a_loss.item())
    assert len(bc_losses) == 6  # 2 passes of ceil(10 / 4) minibatches
    critics = snapshot(learner, ("qf1", "qf2", "qf1_target", "qf2_target", "actor", "actor_target"))

    torch.manual_seed(SEED)
    stats = m.bc_round(learner, T, args)

    assert stats["bc_steps"] == len(bc_losses) and T.size == 0
    torch.testing.assert_close(stats["bc_loss_fresh"], fresh, rtol=1e-6, atol=ATOL)
    torch.testing.assert_close(stats["bc_loss"].item(), sum(bc_losses) / len(bc_losses), rtol=1e-5, atol=ATOL)
    if ascent:
        torch.testing.assert_close(stats["ascent_loss"].item(), sum(ascent_losses) / len(ascent_losses), rtol=1e-5, atol=ATOL)
    else:
        assert "ascent_loss" not in stats
    assert_params_close(list(learner.transformer.parameters()), list(net.parameters()), "transformer")
    assert_params_close(list(learner.transformer_target.parameters()), list(target.parameters()), "target transformer")
    assert_unchanged(learner, critics)
    assert not learner.transformer.training


@pytest.mark.parametrize("ascent", [False, True], ids=["bc", "bc+ascent"])
def test_bc_step_moves_the_target_transformer_by_tau(m, ascent):
    """One minibatch, one pass: theta' <- tau theta + (1 - tau) theta' after the BC step (and after the ascent step)."""
    args = make_args(m, ascent=ascent, bc_epochs=1, bc_batch_size=8)
    learner = make_learner(m, args)
    windows, labels = bc_data(n=8)
    T = m.TrajectoryBuffer(8, C, OBS_DIM, ACT_DIM, CPU)
    T.add(windows, labels)
    target_before = [p.clone() for p in learner.transformer_target.parameters()]
    online_after_bc = []
    if ascent:  # the online weights between the two steps: record them when the ascent step starts
        hook = learner.ascent_optimizer.register_step_pre_hook(
            lambda *_: online_after_bc.append([p.clone() for p in learner.transformer.parameters()])
        )
    torch.manual_seed(SEED)
    stats = m.bc_round(learner, T, args)
    assert stats["bc_steps"] == 1
    online = [p.detach() for p in learner.transformer.parameters()]
    if ascent:
        hook.remove()
        assert len(online_after_bc) == 1
        # hook ran before the ascent step: the BC-updated weights are the ascent optimizer's starting point
        middle = [args.tau * o + (1 - args.tau) * t for o, t in zip(online_after_bc[0], target_before)]
        expected = [args.tau * o + (1 - args.tau) * t for o, t in zip(online, middle)]
    else:
        expected = [args.tau * o + (1 - args.tau) * t for o, t in zip(online, target_before)]
    assert_params_close(list(learner.transformer_target.parameters()), expected, "target transformer")
    assert any(not torch.equal(a, b) for a, b in zip(target_before, learner.transformer_target.parameters()))


def test_ascent_loss_is_minus_q1_of_the_transformer_action(m, monkeypatch):
    """Alg. 4: the ascent loss on a minibatch is -Q1(o_t, pi_theta(w)).mean() (the LSTM critic reads the window w)."""
    args = make_args(m, ascent=True, bc_epochs=1, bc_batch_size=8, bc_learning_rate=1e-12)
    learner = make_learner(m, args)
    windows, labels = bc_data(n=8)
    T = m.TrajectoryBuffer(8, C, OBS_DIM, ACT_DIM, CPU)
    T.add(windows, labels)
    net, qf1 = copy.deepcopy(learner.transformer), copy.deepcopy(learner.qf1)
    with torch.no_grad():
        # a step of lr 1e-12 leaves the weights as they were to float precision: the loss on the start weights
        critic_in = windows if is_lstm(m) else windows[:, -1:]  # the MLP critic on o_t alone (a window of one)
        expected = -qf1(critic_in, net(windows)).mean()
        wrong_critic = -learner.qf2(critic_in, net(windows)).mean()
        assert (expected - wrong_critic).abs() > 1e-3
    stats = m.bc_round(learner, T, args)
    torch.testing.assert_close(stats["ascent_loss"], expected, rtol=1e-5, atol=ATOL)


# ---------------------------------------------------------------------------------------
# 4. The sequence networks read the whole window: its newest and its oldest slot
# ---------------------------------------------------------------------------------------
def test_sequence_networks_read_the_newest_and_the_oldest_slot(m):
    args = make_args(m)
    learner = make_learner(m, args)
    g = torch.Generator().manual_seed(3)
    windows, actions = torch.randn(8, C, OBS_DIM, generator=g), torch.rand(8, ACT_DIM, generator=g) * 2 - 1
    nets = {"transformer": learner.transformer, "transformer_target": learner.transformer_target}
    if is_lstm(m):
        nets.update(actor=learner.actor, actor_target=learner.actor_target)
        for name in ("qf1", "qf2", "qf1_target", "qf2_target"):
            critic = getattr(learner, name)
            nets[name] = lambda w, critic=critic: critic(w, actions)[:, None]
    with torch.no_grad():
        for name, net in nets.items():
            out = net(windows)
            for slot, what in ((C - 1, "newest"), (0, "oldest")):
                perturbed = windows.clone()
                perturbed[:, slot] += 1.0
                change = (net(perturbed) - out).abs().amax(1)
                assert (change > 1e-6).all(), f"{name} ignores the {what} slot of the window: {change}"


# ---------------------------------------------------------------------------------------
# 5. The critic target reads w_{t+1} (o_{t+1}), never w_t (o_t)
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2])
def test_critic_target_reads_the_next_window_built_by_hand(m, stage, monkeypatch):
    """y depends on w_{t+1} = (o_{t-C+2}, ..., o_t, o_{t+1}) built here, never on w_t's oldest slot (not in w_{t+1});
    always on o_{t+1}; on o_t and on w_{t+1}'s oldest slot only where a window network computes the target (the
    LSTM critics and actor, the stage-2 transformer): the MLP stage 1 target reads o_{t+1} alone."""

    def target_of(batch):
        # small smoothing noise: a target action clamped at +-1 in every entry would hide the target actor's input
        args = make_args(m, policy_noise=0.1, noise_clip=0.2)
        learner = make_learner(m, args, stage)
        target_actor, next_actor_input = stage_target_actor(m, learner, batch, stage)
        targets = spy_mse_targets(m, monkeypatch)
        torch.manual_seed(SEED)
        critic_step(m, learner, batch, stage, args)
        y, _ = hand_target(learner, target_actor, next_actor_input, critic_next_input(m, batch), batch, args)
        torch.testing.assert_close(targets[0], y, rtol=1e-6, atol=ATOL)
        return targets[0]

    def rebuilt(windows, next_obs):
        batch = make_batch(m)
        next_windows = torch.cat([windows[:, 1:], next_obs[:, None]], 1)
        return m.Batch(
            windows[:, -1].clone(), next_obs, batch.actions, batch.rewards, batch.terminations, windows, next_windows
        )

    base = make_batch(m)
    y = target_of(base)
    g = torch.Generator().manual_seed(11)
    # w_t's oldest slot is not in w_{t+1}: y stays
    older = base.windows.clone()
    older[:, 0] += torch.randn(B, OBS_DIM, generator=g)
    torch.testing.assert_close(target_of(rebuilt(older, base.next_obs)), y, rtol=0, atol=ATOL)
    # o_{t+1}: always
    y_next = target_of(rebuilt(base.windows, base.next_obs + torch.randn(B, OBS_DIM, generator=g)))
    assert ((y_next - y).abs() > 1e-6)[base.terminations == 0].all()
    # o_t (w_{t+1}'s second-newest slot) and the oldest slot of w_{t+1} (w_t's slot 1)
    for slot in (C - 1, 1):
        changed = base.windows.clone()
        changed[:, slot] += torch.randn(B, OBS_DIM, generator=g)
        y_changed = target_of(rebuilt(changed, base.next_obs))
        if is_lstm(m) or stage == 2:
            assert ((y_changed - y).abs() > 1e-6)[base.terminations == 0].all(), f"w_t slot {slot}"
        else:
            torch.testing.assert_close(y_changed, y, rtol=0, atol=ATOL, msg=f"w_t slot {slot}")
    # a batch whose next inputs are the current ones has another target: the two are told apart
    same = m.Batch(base.obs, base.obs, base.actions, base.rewards, base.terminations, base.windows, base.windows)
    assert ((target_of(same) - y).abs() > 1e-6)[base.terminations == 0].all()


# ---------------------------------------------------------------------------------------
# 6. The training loop calls the updates with the next inputs: both stages, in a tiny real run
# ---------------------------------------------------------------------------------------
def test_both_stages_call_the_updates_on_the_right_networks_and_inputs(m, tmp_path, monkeypatch):
    """Every td3_update of a tiny real run, by what it ran: the actor name it was given, the context length of its
    batch (stage 1 of the MLP script samples windows of one observation, the LSTM script's and stage 2 windows of C),
    which network read which of the batch's tensors, and which optimizers stepped: the actor's Adam exactly when
    update_count is a multiple of policy_frequency, the run's count, one more at each call."""
    calls, counts = {}, []
    original = m.td3_update
    nets = ("actor", "actor_target", "transformer", "transformer_target", "qf1", "qf2", "qf1_target", "qf2_target")
    inputs = ("obs", "next_obs", "windows", "next_windows")

    def name_of(obj, owner, names):
        return next((n for n in names if getattr(owner, n, None) is obj), "other")

    def spy(learner, actor, batch, update_count, args):
        reads, stepped, handles = set(), set(), []
        for net in nets:
            if getattr(learner, net, None) is not None:
                hook = lambda module, a, net=net: reads.add((net, name_of(a[0], batch, inputs)))
                handles.append(getattr(learner, net).register_forward_pre_hook(hook))
        for opt in learner.OPTIMIZERS:
            if getattr(learner, opt, None) is not None:
                hook = lambda *_, opt=opt: stepped.add(opt)
                handles.append(getattr(learner, opt).register_step_pre_hook(hook))
        try:
            stats = original(learner, actor, batch, update_count, args)
        finally:
            for handle in handles:
                handle.remove()
        assert ("actor_loss" in stats) == (update_count % args.policy_frequency == 0) == (len(stepped) == 2)
        counts.append(update_count)
        key = (actor, batch.windows.shape[1], tuple(sorted(reads)), tuple(sorted(stepped)))
        calls[key] = calls.get(key, 0) + 1
        return stats

    monkeypatch.setattr(m, "td3_update", spy)
    tiny = LSTM_TINY if is_lstm(m) else TINY
    argv = ["--env-id", "Pendulum-v1", "--stage1-steps", "140", "--stage2-steps", "20", *tiny,
            "--stage2-carry-transitions", "64"]  # fmt: skip
    code, run_dir = run_script(m, argv, tmp_path, monkeypatch)
    assert code == 0
    final = load_checkpoint_file(run_dir, "final")["run"]["update_count"]
    assert counts == list(range(1, final + 1))  # the run's count, each update once

    def expected(actor, context_len):
        critic = {(f"{actor}_target", "next_windows"), ("qf1_target", "next_windows"), ("qf2_target", "next_windows"),
                  ("qf1", "windows"), ("qf2", "windows")}  # fmt: skip
        # the actor step: the actor on w_t (Q1 on w_t too; the LSTM script reads it by qf1.features, not a forward)
        actor_step = critic | {(actor, "windows")}
        return {
            (actor, context_len, tuple(sorted(critic)), ("q_optimizer",)),
            (actor, context_len, tuple(sorted(actor_step)), tuple(sorted((f"{actor}_optimizer", "q_optimizer")))),
        }

    C = load_checkpoint_file(run_dir, "final")["args"]["context_len"]
    assert set(calls) == expected("actor", C if is_lstm(m) else 1) | expected("transformer", C), calls
