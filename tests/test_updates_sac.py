"""Every SAC update of sac_accel_state.py and sac_accel_rgb.py against a plain computation written here.

Each test builds the script's Learner from its own Args at small sizes, a fixed batch of its own making, and
recomputes what the update must do with torch.distributions, F.mse_loss and torch.min, never by calling the
function under test: the tanh-squashed Gaussian and its log-std clamp, the critics' soft target
y = r + gamma (1 - term) (min(Q1', Q2')(o_{t+1}, a') - alpha log pi(a'|.)), a' from the current actor at o_{t+1}
(stage 1) or the transformer at w_{t+1} (stage 2), SAC's actor and temperature losses, Gaussian behaviour
cloning (with Alg. 4's ascent step), and the transformer's reading of its whole window. The random draws are
replayed: the same seed before the script's update and before the plain computation gives the same eps.

Both scripts do a SAC update in one call, sac_update(learner, actor, batch, args[, frames]): the critic step, then
the actor step, the temperature step on the actor's sample and the soft updates of the critic targets. Within it the
target's draw of a' comes first, the actor's sample second; the actor step reads the critics as the critic step
left them. The state script's accelerator and critics take windows and read their last observation o_t: the plain
computations give them o_t alone, as a window of one.

The networks run without dropout (dropout 0) so that train-mode forwards draw no random numbers; the one real
run (state script, Pendulum) keeps the default dropout and replays the generator state instead.
"""

import copy
import importlib
import inspect

import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Normal

from tests.conftest import SAC_TINY, run_script

SAC_SCRIPTS = ("sac_accel_state", "sac_accel_rgb")
CPU = torch.device("cpu")
B, C, A = 16, 3, 2  # batch, context length, action dim
OBS_DIM = 5  # state script: observation width
STATE_DIM = 4  # RGB script: proprioceptive state width
H = 32  # RGB frames: 32x32, the CNN's smallest (or the script's MIN_CAMERA_SIZE, should its CNN pool more)
LOG_ALPHA = -0.7  # alpha 0.497: neither 1 (alpha and alpha^2 alike) nor log_alpha 0 (entropy term gone)
TOL = dict(rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------
# Plain computations
# ---------------------------------------------------------------------------------------
def squashed_gaussian(mean, log_std, eps):
    """a = tanh(u), u = mean + std * eps, log pi(a) = log N(u; mean, std) - sum log(1 - tanh(u)^2 + 1e-6)."""
    std = log_std.exp()
    u = mean + std * eps
    action = torch.tanh(u)
    log_pi = Normal(mean, std).log_prob(u).sum(1) - torch.log(1 - torch.tanh(u).pow(2) + 1e-6).sum(1)
    return action, log_pi


def gaussian_bc_loss(output, labels):
    """MSE of the pre-tanh means plus MSE of the log-stds; labels [B, 2A]: mean, then log-std."""
    mean, log_std = output
    return F.mse_loss(mean, labels[:, :A]) + F.mse_loss(log_std, labels[:, A:])


def adam_first_step(before, grad, lr, eps=1e-8):
    """Adam's first step from fresh state: m_hat = g, v_hat = g^2, so p - lr * g / (|g| + eps)."""
    return before - lr * grad / (grad.abs() + eps)


def params_of(learner, names):
    return [p for name in names if getattr(learner, name) is not None for p in getattr(learner, name).parameters()]


def snapshot(learner, names):
    return {name: copy.deepcopy(getattr(learner, name).state_dict()) for name in names if getattr(learner, name) is not None}


def assert_unchanged(learner, before):
    for name, state in before.items():
        for key, value in getattr(learner, name).state_dict().items():
            assert torch.equal(value, state[key]), f"{name}.{key} moved"


# ---------------------------------------------------------------------------------------
# One script: its Learner at small sizes, batches and windows, and its update functions' signatures
# ---------------------------------------------------------------------------------------
class Setup:
    def __init__(self, name, **overrides):
        self.m = importlib.import_module(name)
        self.rgb = name == "sac_accel_rgb"
        values = dict(context_len=C, d_model=32, d_ff=64, hidden_dim=64, n_layers=2, n_heads=2, dropout=0.0, gamma=0.9)
        self.h = max(H, getattr(self.m, "MIN_CAMERA_SIZE", H))
        if self.rgb:
            values.update(camera_size=self.h, cnn_features=32)
        values.update(overrides)
        self.args = self.m.Args(**values)
        torch.manual_seed(0)
        self.learner = self.m.Learner(self.args, STATE_DIM if self.rgb else OBS_DIM, A, CPU)
        with torch.no_grad():
            self.learner.temperature.log_alpha.fill_(LOG_ALPHA)
            # Targets apart from the online critics (as after some soft updates): Q' is not Q.
            for p in [*self.learner.qf1_target.parameters(), *self.learner.qf2_target.parameters()]:
                p.add_(0.05 * torch.randn_like(p))
        self.balance_critics(self.batch())
        self.monitor = self.m.LossMonitor(self.m.LOSS_NAMES, CPU)
        # What the critic step moves: the encoder (RGB) and the twin critics; everything else is held.
        self.critic_modules = ("encoder", "qf1", "qf2") if self.rgb else ("qf1", "qf2")
        self.all_modules = (("encoder",) if self.rgb else ()) + (
            "actor",
            "qf1",
            "qf2",
            "qf1_target",
            "qf2_target",
            "transformer",
            "temperature",
        )

    @torch.no_grad()
    def balance_critics(self, batch):
        """Shift Q2's (and Q2''s) output bias so that on average it equals Q1 (Q1'): fresh critics are all but
        constant, and one of a pair may lie below the other everywhere, where min(Q1, Q2) cannot be told from it."""
        learner = self.learner
        for q1, q2, obs in [(learner.qf1, learner.qf2, batch.obs), (learner.qf1_target, learner.qf2_target, batch.next_obs)]:
            encoded = self.encode(learner, obs)
            *_, bias = q2.parameters()  # the output layer's bias [1]
            assert bias.shape == (1,)
            bias.add_((q1(encoded, batch.actions) - q2(encoded, batch.actions)).mean())

    # --- observations ---
    def sequences(self, n, seed):
        """n runs of C + 1 consecutive observations: w_t = [:, :C], w_{t+1} = [:, 1:]."""
        g = torch.Generator().manual_seed(seed)
        if self.rgb:
            rgb = torch.randint(0, 256, (n, C + 1, self.h, self.h, 3), generator=g, dtype=torch.uint8)
            return self.m.Obs(rgb, torch.randn(n, C + 1, STATE_DIM, generator=g))
        return torch.randn(n, C + 1, OBS_DIM, generator=g)

    def batch(self, seed=1):
        g = torch.Generator().manual_seed(seed + 1000)
        seq = self.sequences(B, seed)
        terminations = torch.zeros(B)
        terminations[::3] = 1.0  # a third of the transitions end in a terminal state
        return self.m.Batch(
            obs=seq[:, C - 1],
            next_obs=seq[:, C],
            actions=torch.rand(B, A, generator=g) * 2 - 1,
            rewards=0.1 * torch.randn(B, generator=g),  # small: the bootstrap term counts
            terminations=terminations,
            windows=seq[:, :C],
            next_windows=seq[:, 1:],
        )

    def encode(self, learner, obs):
        """What the accelerator's actor and critics read: o_t alone as a window of one (state), or [CNN features of the
        frame, state]."""
        return torch.cat([learner.encoder(obs.rgb), obs.state], 1) if self.rgb else obs[:, None]

    # --- the script's functions under test ---
    def update(self, batch, stage):
        """The script's whole SAC update, called as its stage loop calls it: stage 1 for the accelerator ("actor"),
        stage 2 for the transformer (the RGB script's with w_t's frames embedded once by the transformer's CNN)."""
        learner, args = self.learner, self.args
        if stage == 1:
            return self.m.sac_update(learner, "actor", batch, args)
        if self.rgb:
            return self.m.sac_update(learner, "transformer", batch, args, learner.transformer.embed_frames(batch.windows.rgb))
        return self.m.sac_update(learner, "transformer", batch, args)

    def actor_and_input(self, learner, batch, stage):
        """The actor of the stage and what it reads: the accelerator o_t (encoded), the transformer w_t."""
        if stage == 2:
            return learner.transformer, batch.windows
        return learner.actor, self.encode(learner, batch.obs).detach()

    def actor_loss(self, batch, stage):
        learner = self.learner
        if not self.rgb:  # the state script's actors read windows (the accelerator their last observation)
            return self.m.sac_actor_loss(learner, learner.transformer if stage == 2 else learner.actor, batch.windows)
        actor, actor_input = self.actor_and_input(learner, batch, stage)
        with torch.no_grad():
            encoded = self.encode(learner, batch.obs)
        return self.m.sac_actor_loss(learner, actor(actor_input), encoded)

    def trajectories(self, n, seed):
        m = self.m
        if self.rgb:
            T = m.TrajectoryBuffer(n, C, (self.h, self.h, 3), STATE_DIM, 2 * A, CPU)
        else:
            T = m.TrajectoryBuffer(n, C, OBS_DIM, 2 * A, CPU)
        windows = self.sequences(n, seed)[:, :C]
        g = torch.Generator().manual_seed(seed + 1)
        labels = torch.cat([torch.randn(n, A, generator=g), -3 + torch.rand(n, A, generator=g) * 3], 1)
        T.add(windows, labels)
        return T, windows, labels

    def to_stage2(self):
        """Alg. 2, line 1 on the learner: the transformer takes over with a fresh Adam at stage2_actor_lr."""
        self.learner.start_stage2(self.args.stage2_actor_lr)


def critic_target(s, ref, batch, stage, eps, variant=None):
    """y of the plain SAC target on a copy `ref` of the learner; variant: one wrong form of it (to show the
    batch tells it apart)."""
    with torch.no_grad():
        next_obs = batch.obs if variant == "o_t" else batch.next_obs
        next_encoded = s.encode(ref, next_obs)
        if stage == 2:
            policy, policy_input = ref.transformer, batch.windows if variant == "w_t" else batch.next_windows
        else:
            policy, policy_input = ref.actor, next_encoded
        mean, log_std = policy(policy_input)
        next_actions, next_log_pi = squashed_gaussian(mean, log_std, eps)
        q1, q2 = ref.qf1_target(next_encoded, next_actions), ref.qf2_target(next_encoded, next_actions)
        q = q1 if variant == "q1" else torch.min(q1, q2)
        alpha = ref.temperature.log_alpha.exp()
        if variant == "log_alpha":
            alpha = ref.temperature.log_alpha
        entropy = {"no_entropy": 0.0, "entropy_sign": -1.0}.get(variant, 1.0)
        not_done = 1.0 if variant == "no_done" else 1 - batch.terminations
        return batch.rewards + s.args.gamma * not_done * (q - entropy * alpha * next_log_pi)


def critic_loss(s, ref, batch, y):
    encoded = s.encode(ref, batch.obs)
    return F.mse_loss(ref.qf1(encoded, batch.actions), y) + F.mse_loss(ref.qf2(encoded, batch.actions), y)


# ---------------------------------------------------------------------------------------
# 1. The tanh-squashed Gaussian
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_sample_action_is_tanh_of_a_reparameterised_normal_with_the_tanh_correction(name):
    m = importlib.import_module(name)
    g = torch.Generator().manual_seed(3)
    mean = (torch.randn(64, A, generator=g) * 2).requires_grad_()
    log_std = (torch.rand(64, A, generator=g) * 6 - 5).requires_grad_()  # std from e^-5 to e^1
    torch.manual_seed(11)
    action, log_pi = m.sample_action(mean, log_std)
    torch.manual_seed(11)
    expected_action, expected_log_pi = squashed_gaussian(mean, log_std, torch.randn(64, A))
    torch.testing.assert_close(action, expected_action, **TOL)
    torch.testing.assert_close(log_pi, expected_log_pi, rtol=1e-5, atol=1e-4)
    assert log_pi.shape == (64,)
    # Reparameterised: the same gradients through the sample, for the actor loss.
    weights = torch.randn(64, A, generator=g)
    got = torch.autograd.grad((action * weights).sum() + log_pi.sum(), (mean, log_std), allow_unused=True)
    wanted = torch.autograd.grad((expected_action * weights).sum() + expected_log_pi.sum(), (mean, log_std))
    for a, b, what in zip(got, wanted, ("mean", "log_std")):
        assert a is not None, f"no gradient reaches the {what} through the sample"
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_gaussian_head_soft_clamps_the_log_std_into_its_bounds(name):
    m = importlib.import_module(name)
    defaults = inspect.signature(m.gaussian_head).parameters
    assert (defaults["log_std_min"].default, defaults["log_std_max"].default) == (-5.0, 2.0)  # CleanRL's bounds
    raw = torch.cat([torch.randn(32, 2 * A) * 3, torch.tensor([[0.0, 0.0, -1e4, 1e4], [5.0, -5.0, 1e4, -1e4]])])
    mean, log_std = m.gaussian_head(raw)
    assert torch.equal(mean, raw[:, :A])
    expected = -5.0 + 0.5 * (2.0 - -5.0) * (torch.tanh(raw[:, A:]) + 1)
    torch.testing.assert_close(log_std, expected, **TOL)
    assert log_std.min() >= -5.0 and log_std.max() <= 2.0
    assert log_std[-2].tolist() == [-5.0, 2.0] and log_std[-1].tolist() == [2.0, -5.0]  # reached at the extremes
    # Soft, not a hard clamp: inside the range the raw value is still rescaled, and so has a gradient everywhere.
    assert not torch.allclose(log_std[:32], raw[:32, A:].clamp(-5, 2))


def record_critic_step(s):
    """Hooks on the critics' Adam: the gradients its step applies ({id(parameter): gradient}) and every module's
    state right after the step, before the actor step of the same sac_update starts. Returns (grads, states,
    handles)."""
    grads, states = [], []

    def before_step(opt, args, kwargs):
        grads.append({id(p): p.grad.clone() for group in opt.param_groups for p in group["params"] if p.grad is not None})

    def after_step(opt, args, kwargs):
        states.append(snapshot(s.learner, s.all_modules))

    optimizer = s.learner.q_optimizer
    return grads, states, [optimizer.register_step_pre_hook(before_step), optimizer.register_step_post_hook(after_step)]


# ---------------------------------------------------------------------------------------
# 2 and 6. The critic step: y on o_{t+1} (stage 1: a' from the accelerator; stage 2: the transformer on w_{t+1})
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step(name, stage):
    s = Setup(name)
    if stage == 2:
        s.to_stage2()
    learner, batch = s.learner, s.batch()
    ref = copy.deepcopy(learner)
    held = snapshot(learner, [n for n in s.all_modules if n not in s.critic_modules])
    before = [p.detach().clone() for p in params_of(learner, s.critic_modules)]

    step_grads, after_critic_step, handles = record_critic_step(s)
    torch.manual_seed(7)
    stats = s.update(batch, stage)  # the critic step first: its checks here, the rest of the update's below
    for handle in handles:
        handle.remove()
    loss, q1_values = stats["qf_loss"], stats["qf1_values"]
    torch.manual_seed(7)
    eps = torch.randn(B, A)  # the update's first draw: a' for the target

    y = critic_target(s, ref, batch, stage, eps)
    expected = critic_loss(s, ref, batch, y)
    torch.testing.assert_close(loss, expected.detach(), **TOL)
    torch.testing.assert_close(q1_values, ref.qf1(s.encode(ref, batch.obs), batch.actions).detach(), **TOL)
    # The batch tells every wrong target apart from the right one (else the comparison above proves little).
    variants = ["no_entropy", "entropy_sign", "q1", "no_done", "log_alpha", "o_t"] + (["w_t"] if stage == 2 else [])
    for variant in variants:
        wrong = critic_loss(s, ref, batch, critic_target(s, ref, batch, stage, eps, variant)).item()
        assert abs(wrong - expected.item()) > 1e-3 * abs(expected.item()), variant

    # The gradients of MSE(Q1, y) + MSE(Q2, y), and one Adam step of the critics (and the RGB encoder) alone. The
    # actor step after it moves none of them (so they are checked after the call; their .grad is the critic
    # step's plus what the actor loss sends through the critics: the step's own gradients are recorded).
    assert len(step_grads) == len(after_critic_step) == 1  # one step of the critics' Adam in the update
    ref_params = params_of(ref, s.critic_modules)
    grads = torch.autograd.grad(expected, ref_params)
    params = params_of(learner, s.critic_modules)
    assert set(step_grads[0]) == set(map(id, params))  # it steps the critics (and the encoder) with gradients
    for p, g, p0 in zip(params, grads, before):
        step_grad = step_grads[0][id(p)]
        torch.testing.assert_close(step_grad, g, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(p.detach(), adam_first_step(p0, step_grad, s.args.q_learning_rate), **TOL)
    assert any(not torch.equal(p, p0) for p, p0 in zip(params, before))
    assert_unchanged(learner, {n: after_critic_step[0][n] for n in s.critic_modules})  # not moved after the step
    # The critic step moves no actor, target, transformer or temperature: all as before, right after it.
    for n, state in held.items():
        for k, v in after_critic_step[0][n].items():
            assert torch.equal(v, state[k]), f"{n}.{k} moved in the critic step"


# ---------------------------------------------------------------------------------------
# 3. The actor and temperature step, after the critic step of the same update; the critic targets' soft update
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_actor_update_matches_the_plain_actor_and_temperature_losses(name, stage):
    """The rest of sac_update after its critic step: the actor step from the actor as it was before the call, in
    train mode (dropout on), on a fresh sample (the update's second draw, after the target's a'), through the critics
    as the critic step left them, on o_t as the critic step encoded it (the RGB encoder before its step, detached);
    the temperature step on the same sample; neither moves the critics or the encoder; then the critic targets move by
    tau toward the critics, and the actor is back in eval mode."""
    s = Setup(name)
    if stage == 2:
        s.to_stage2()
    learner, batch = s.learner, s.batch()
    ref = copy.deepcopy(learner)  # before the call: the actor, the temperature, the encoder the critic step read
    actor_name = "transformer" if stage == 2 else "actor"
    actor_lr = s.args.stage2_actor_lr if stage == 2 else s.args.learning_rate
    targets = ("qf1_target", "qf2_target")
    held = snapshot(learner, [n for n in s.all_modules if n not in (actor_name, "temperature", *s.critic_modules, *targets)])
    targets_before = {t: [p.detach().clone() for p in getattr(learner, t).parameters()] for t in targets}
    actor_before = [p.detach().clone() for p in getattr(learner, actor_name).parameters()]
    log_alpha_before = learner.temperature.log_alpha.detach().clone()
    assert learner.target_entropy == -A  # the documented target entropy -|A|

    _, after_critic_step, handles = record_critic_step(s)
    actor_modes = []
    handles.append(
        getattr(learner, f"{actor_name}_optimizer").register_step_pre_hook(
            lambda *_: actor_modes.append(getattr(learner, actor_name).training)
        )
    )
    torch.manual_seed(13)
    stats = s.update(batch, stage)
    for handle in handles:
        handle.remove()
    assert actor_modes == [True] and not getattr(learner, actor_name).training  # dropout in the actor step only
    assert len(after_critic_step) == 1
    torch.manual_seed(13)
    torch.randn(B, A)  # the critic target's a', drawn first
    actor, actor_input = s.actor_and_input(ref, batch, stage)
    mean, log_std = actor.train()(actor_input)
    actions, log_pi = squashed_gaussian(mean, log_std, torch.randn(B, A))

    # Actor: E[alpha log pi - min(Q1, Q2)(o_t, a)], a fresh reparameterised sample, alpha a constant, the critics
    # after the critic step (the update's own, copied after the call: nothing after the critic step moves them,
    # checked below).
    critics = copy.deepcopy(learner)
    with torch.no_grad():
        encoded = s.encode(ref, batch.obs)
    log_alpha = ref.temperature.log_alpha
    q1, q2 = critics.qf1(encoded, actions), critics.qf2(encoded, actions)
    assert (q1 < q2).any() and (q2 < q1).any()  # min(Q1, Q2) is neither critic alone
    q = torch.min(q1, q2)
    actor_loss = (log_alpha.exp().detach() * log_pi - q).mean()
    actor_grads = torch.autograd.grad(actor_loss, list(actor.parameters()))
    with torch.no_grad():  # the critics before the critic step would give another loss: the batch tells them apart
        stale_q = torch.min(ref.qf1(encoded, actions), ref.qf2(encoded, actions))
        assert ((log_alpha.exp() * log_pi - stale_q).mean() - actor_loss).abs() > 1e-3
    # Temperature: E[-alpha (log pi + target entropy)] on the same sample, log pi a constant (the scripts' form,
    # CleanRL's: the gradient in log_alpha is -alpha * (E log pi - |A|)).
    alpha_loss = (-log_alpha.exp() * (log_pi.detach() - A)).mean()
    (alpha_grad,) = torch.autograd.grad(alpha_loss, [log_alpha])

    torch.testing.assert_close(stats["actor_loss"], actor_loss.detach(), **TOL)
    torch.testing.assert_close(stats["alpha_loss"], alpha_loss.detach(), **TOL)
    for p, g, p0 in zip(getattr(learner, actor_name).parameters(), actor_grads, actor_before):
        torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(p.detach(), adam_first_step(p0, p.grad, actor_lr), **TOL)
    assert any(not torch.equal(p, p0) for p, p0 in zip(getattr(learner, actor_name).parameters(), actor_before))
    torch.testing.assert_close(learner.temperature.log_alpha.grad, alpha_grad, **TOL)
    expected_log_alpha = adam_first_step(log_alpha_before, alpha_grad, s.args.alpha_learning_rate)
    torch.testing.assert_close(learner.temperature.log_alpha.detach(), expected_log_alpha, **TOL)
    torch.testing.assert_close(stats["alpha"], expected_log_alpha.exp(), **TOL)
    # Neither loss moves the critics or the encoder (as the critic step left them), nor the other actor.
    assert_unchanged(learner, {n: after_critic_step[0][n] for n in s.critic_modules})
    assert_unchanged(learner, held)
    # The soft update: Q' <- Q' + tau (Q - Q'), Q the critics after their step.
    for t in targets:
        online = getattr(learner, t.removesuffix("_target")).parameters()
        expected = [old + s.args.tau * (o.detach() - old) for old, o in zip(targets_before[t], online, strict=True)]
        for i, (p, e) in enumerate(zip(getattr(learner, t).parameters(), expected, strict=True)):
            torch.testing.assert_close(p.detach(), e, **TOL, msg=lambda m, t=t, i=i: f"{t} tensor {i}: {m}")


@pytest.mark.parametrize("stage", [1, 2])
@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_actor_loss_holds_alpha_fixed_and_returns_log_pi_of_its_sample(name, stage):
    s = Setup(name)
    if stage == 2:
        s.to_stage2()
    learner, batch = s.learner, s.batch()
    torch.manual_seed(17)
    loss, log_pi = s.actor_loss(batch, stage)
    torch.manual_seed(17)
    actor, actor_input = s.actor_and_input(learner, batch, stage)
    _, expected_log_pi = squashed_gaussian(*actor(actor_input), torch.randn(B, A))
    torch.testing.assert_close(log_pi, expected_log_pi, **TOL)
    loss.backward()
    alpha_grad = learner.temperature.log_alpha.grad
    assert alpha_grad is None or torch.all(alpha_grad == 0), "the actor loss reaches log_alpha"
    assert all(p.grad is not None for p in actor.parameters())


# ---------------------------------------------------------------------------------------
# 4. Behaviour cloning (Alg. 3) and the ascent step (Alg. 4)
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_bc_loss_is_mse_of_the_pre_tanh_mean_plus_mse_of_the_log_std(name):
    m = importlib.import_module(name)
    g = torch.Generator().manual_seed(5)
    output = (torch.randn(20, A, generator=g), torch.randn(20, A, generator=g) - 2)
    labels = torch.randn(20, 2 * A, generator=g)
    torch.testing.assert_close(m.bc_loss_of(output, labels), gaussian_bc_loss(output, labels), **TOL)


def record_steps(optimizer):
    """The gradients each step of `optimizer` applies, recorded by a step pre-hook (the optimizer is untouched)."""
    steps = []

    def hook(opt, args, kwargs):
        steps.append([None if p.grad is None else p.grad.clone() for group in opt.param_groups for p in group["params"]])

    optimizer.register_step_pre_hook(hook)
    return steps


def replay_step(optimizer, loss, script_grads, where):
    """One step of the plain computation: its gradients must equal those of the script's step; it then applies
    the script's (equal up to rounding), so that Adam's normalisation of near-zero gradients (an attention key
    bias has none) cannot blow rounding up into a difference of the parameters."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    for i, (p, g, sg) in enumerate(zip(params, grads, script_grads)):
        g = torch.zeros_like(p) if g is None else g
        sg = torch.zeros_like(p) if sg is None else sg
        torch.testing.assert_close(sg, g, rtol=1e-4, atol=1e-6, msg=lambda m, i=i: f"{where}, parameter {i}: {m}")
        p.grad = sg.clone()
    optimizer.step()


def assert_same_params(module, ref_module):
    for (key, p), q in zip(module.named_parameters(), ref_module.parameters()):
        torch.testing.assert_close(p, q, **TOL, msg=lambda m, key=key: f"{key}: {m}")


@pytest.mark.parametrize("name", SAC_SCRIPTS)
def test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order(name):
    s = Setup(name, bc_epochs=2, bc_batch_size=16)
    learner = s.learner
    n = 24  # a full minibatch and a partial one per pass
    T, windows, labels = s.trajectories(n, seed=21)
    ref = copy.deepcopy(learner)
    held = snapshot(learner, [x for x in s.all_modules if x != "transformer"])  # the RGB accelerator's encoder too
    script_steps = record_steps(learner.transformer_optimizer)

    torch.manual_seed(23)
    stats = s.m.bc_round(learner, T, s.args)
    torch.manual_seed(23)
    transformer = ref.transformer
    with torch.no_grad():
        fresh = gaussian_bc_loss(transformer.eval()(windows), labels)
    transformer.train()
    optimizer = torch.optim.Adam(transformer.parameters(), lr=s.args.bc_learning_rate, fused=True)
    losses = []
    for _ in range(s.args.bc_epochs):
        order = torch.randperm(n)
        for start in range(0, n, s.args.bc_batch_size):
            idx = order[start : start + s.args.bc_batch_size]
            loss = gaussian_bc_loss(transformer(windows[idx]), labels[idx])
            assert len(script_steps) > len(losses), "bc_round took fewer steps"
            replay_step(optimizer, loss, script_steps[len(losses)], f"BC step {len(losses)}")
            losses.append(loss.detach())

    assert stats["bc_steps"] == len(losses) == len(script_steps) == 4
    torch.testing.assert_close(stats["bc_loss_fresh"], fresh, **TOL)
    torch.testing.assert_close(stats["bc_loss"], torch.stack(losses).mean(), **TOL)
    assert_same_params(learner.transformer, transformer)
    assert not learner.transformer.training and T.size == 0
    assert_unchanged(learner, held)  # BC moves the transformer alone: no accelerator, encoder, critic or alpha


@pytest.mark.parametrize("name", ["sac_accel_state"])  # the RGB script has no ascent step (docs/method.md)
def test_bc_round_ascent_step_is_the_plain_sac_actor_loss_on_the_windows_last_observation(name):
    s = Setup(name, bc_epochs=1, bc_batch_size=16, ascent=True)
    learner = s.learner
    T, windows, labels = s.trajectories(16, seed=31)
    ref = copy.deepcopy(learner)
    held = snapshot(learner, [x for x in s.all_modules if x != "transformer"])
    bc_steps, ascent_steps = record_steps(learner.transformer_optimizer), record_steps(learner.ascent_optimizer)

    torch.manual_seed(29)
    stats = s.m.bc_round(learner, T, s.args)
    assert len(bc_steps) == len(ascent_steps) == 1
    torch.manual_seed(29)
    transformer = ref.transformer.train()
    bc_optimizer = torch.optim.Adam(transformer.parameters(), lr=s.args.bc_learning_rate, fused=True)
    ascent_optimizer = torch.optim.Adam(transformer.parameters(), lr=s.args.bc_learning_rate, fused=True)
    idx = torch.randperm(16)
    w, y = windows[idx], labels[idx]
    replay_step(bc_optimizer, gaussian_bc_loss(transformer(w), y), bc_steps[0], "BC step")
    # Alg. 4: SAC's actor loss of pi_theta(w), alpha fixed, with the critics on o_t, the window's last observation.
    actions, log_pi = squashed_gaussian(*transformer(w), torch.randn(16, A))
    with torch.no_grad():
        encoded = s.encode(ref, w[:, -1])
    q = torch.min(ref.qf1(encoded, actions), ref.qf2(encoded, actions))
    ascent_loss = (ref.temperature.log_alpha.exp().detach() * log_pi - q).mean()
    replay_step(ascent_optimizer, ascent_loss, ascent_steps[0], "ascent step")

    torch.testing.assert_close(stats["ascent_loss"], ascent_loss.detach(), **TOL)
    assert_same_params(learner.transformer, transformer)
    assert_unchanged(learner, held)


# ---------------------------------------------------------------------------------------
# 5. The transformer reads its whole window
# ---------------------------------------------------------------------------------------
def perturbed(s, windows, slot, part):
    g = torch.Generator().manual_seed(41 + slot)
    if not s.rgb:
        out = windows.clone()
        out[:, slot] += torch.randn(out[:, slot].shape, generator=g)
        return out
    rgb, state = windows.rgb.clone(), windows.state.clone()
    if part == "frame":
        rgb[:, slot] = torch.randint(0, 256, rgb[:, slot].shape, generator=g, dtype=torch.uint8)
    else:
        state[:, slot] += torch.randn(state[:, slot].shape, generator=g)
    return s.m.Obs(rgb, state)


@pytest.mark.parametrize("name, part", [("sac_accel_state", "state"), ("sac_accel_rgb", "frame"), ("sac_accel_rgb", "state")])
def test_transformer_output_depends_on_the_newest_and_the_oldest_slot(name, part):
    s = Setup(name)
    transformer = s.learner.transformer.eval()
    windows = s.sequences(8, seed=43)[:, :C]
    with torch.no_grad():
        base = torch.cat(transformer(windows), 1)
        assert torch.equal(base, torch.cat(transformer(windows), 1))
        for slot in (C - 1, 0):
            changed = torch.cat(transformer(perturbed(s, windows, slot, part)), 1)
            assert (changed - base).abs().amax(1).min() > 1e-5, f"slot {slot} ({part}) does not reach the output"


# ---------------------------------------------------------------------------------------
# 2, 3 and 6 in a real run: the state script's stage loops give the update the batches whose o_{t+1} / w_{t+1} the
# target reads and whose o_t / w_t the actor step reads (the RGB script picks them inside sac_update, checked above)
# ---------------------------------------------------------------------------------------
def test_state_script_stage_loops_give_the_updates_o_t1_and_w_t1(tmp_path, monkeypatch):
    """Every sac_update of a tiny real run (default dropout), against the plain losses on its batch: stage 1 updates
    the accelerator ("actor") on windows of one observation, stage 2 the transformer on windows of C; the target's a'
    is drawn (without dropout) at o_{t+1} or w_{t+1}, the actor step's sample at o_t or w_t after the critic step,
    with its dropout masks replayed from the generator state."""
    m = importlib.import_module("sac_accel_state")
    original = m.sac_update
    calls = {1: 0, 2: 0}

    def checked(learner, actor, batch, args):
        stage = 1 if learner.actor is not None else 2
        assert actor == ("actor" if stage == 1 else "transformer")
        assert batch.windows.shape[1] == batch.next_windows.shape[1] == (1 if stage == 1 else args.context_len)
        policy = getattr(learner, actor)
        assert stage == 1 or not policy.training  # the transformer draws a' without dropout (the accelerator has none)
        rng = torch.get_rng_state()
        n = batch.rewards.shape[0]
        o_t, o_t1 = batch.obs[:, None], batch.next_obs[:, None]  # o_t and o_{t+1} alone, windows of one
        with torch.no_grad():
            # The plain target on this batch, with its own w_{t+1} / o_{t+1}.
            mean, log_std = policy(batch.next_windows if stage == 2 else o_t1)
            next_actions, next_log_pi = squashed_gaussian(mean, log_std, torch.randn(n, mean.shape[1]))
            q = torch.min(learner.qf1_target(o_t1, next_actions), learner.qf2_target(o_t1, next_actions))
            y = batch.rewards + args.gamma * (1 - batch.terminations) * (q - learner.temperature.log_alpha.exp() * next_log_pi)
            expected_critic = F.mse_loss(learner.qf1(o_t, batch.actions), y) + F.mse_loss(learner.qf2(o_t, batch.actions), y)
        after_target_draw = torch.get_rng_state()
        start_policy, alpha = copy.deepcopy(policy), learner.temperature.log_alpha.exp().detach()
        torch.set_rng_state(rng)
        stats = original(learner, actor, batch, args)
        after_update = torch.get_rng_state()
        torch.set_rng_state(after_target_draw)
        with torch.no_grad():  # the policy as it was, in train mode: its dropout masks, then its sample, replayed
            mean, log_std = start_policy.train()(batch.windows if stage == 2 else o_t)
            actions, log_pi = squashed_gaussian(mean, log_std, torch.randn_like(mean))
            q = torch.min(learner.qf1(o_t, actions), learner.qf2(o_t, actions))  # the critics after the critic step
            expected_actor = (alpha * log_pi - q).mean()
        torch.set_rng_state(after_update)  # the run goes on from the update's own generator state
        torch.testing.assert_close(stats["qf_loss"], expected_critic, **TOL)
        torch.testing.assert_close(stats["actor_loss"], expected_actor, **TOL)
        calls[stage] += 1
        return stats

    monkeypatch.setattr(m, "sac_update", checked)
    argv = ["--env-id", "Pendulum-v1", "--stage1-steps", "60", "--stage2-steps", "40", *SAC_TINY]
    argv += ["--learning-starts", "30", "--batch-size", "8", "--stage2-batch-size", "8", "--bc-frequency", "20"]
    argv += ["--bc-batch-size", "8", "--bc-epochs", "1", "--context-len", "3", "--stage2-carry-transitions", "50"]
    code, _ = run_script(m, argv, tmp_path, monkeypatch)
    assert code == 0
    assert all(count >= 10 for count in calls.values()), calls
