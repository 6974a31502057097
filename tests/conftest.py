"""Shared fixtures: the scripts imported as modules, the per-script table of tiny runs, TensorBoard readers."""

import glob
import importlib
import inspect
import os
import subprocess
import sys
import types

import pytest
import torch

# Tiny networks gain nothing from a second thread, and lose much when the other core is busy (the scripts that tests
# start as subprocesses too: with two threads beside a busy core a tiny run took 18 times as long).
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

SMALL_NETS = ["--d-model", "32", "--d-ff", "64", "--hidden-dim", "64"]
TINY = SMALL_NETS + [
    "--learning-starts", "100", "--batch-size", "32", "--stage2-batch-size", "32", "--bc-frequency", "100",
    "--bc-batch-size", "32", "--bc-epochs", "2", "--eval-frequency", "100000", "--eval-episodes", "1",
    "--num-eval-envs", "1", "--log-frequency", "50", "--dense-eval-steps", "0",
]  # fmt: skip

# SAC's stage 2 waits 1000 steps by default (the paper's SAC table): tiny runs update from the first batch.
SAC_TINY = TINY + ["--stage2-learning-starts", "0"]

# The LSTM script masks observations by an index table per env id: the test envs (Pendulum, tests.envs) have no
# entry, so its tiny runs keep entries 0-2 of every env (all of the 3-entry test envs, HalfCheetah's first three
# positions), which runs the mask everywhere. Small LSTMs, and a gradient step every 4 env steps: on CPU an LSTM
# update costs about 10 times an MLP one, mostly per call (LSTM width and depth barely matter).
LSTM_TINY = TINY + ["--obs-indices", "0,1,2", "--hidden-dim", "16", "--utd", "0.25"]


# The RGB script on ManiSkill's CPU simulation, one env rendering through lavapipe: 32x32 frames (the CNN's
# smallest), small CNNs. Even so it steps at about 15 per second, so it runs the table's ManiSkill runs and
# tests/test_rgb.py, not every generic run (see RGB_COVERED_ELSEWHERE).
RGB_TINY = SAC_TINY + ["--camera-size", "32", "--cnn-features", "32"]

# Tests of the table that the RGB script does not run, each with the reason; tests/test_rgb.py holds the image
# versions of the mechanisms they check. A key "name[part]" skips only the parametrisations whose id has `part`.
FLAT = "state-vector observations; tests/test_rgb.py checks the frame-and-state version"
NO_GYM = "needs a gymnasium env; ManiSkill RGB steps ~15/s on CPU: tests/test_rgb.py covers it in a few shared runs"
COVERED = {  # the generic test -> its image version in tests/test_rgb.py
    "test_critic_target_stops_bootstrapping_only_at_terminal_states": "test_critic_target_bootstraps_from_o_t1_and_stops_only_at_terminal_states",
    "test_bc_reduces_loss_on_fixed_data": "test_bc_rounds_reduce_the_loss_on_fixed_frame_windows",
    "test_every_target_network_moves_by_tau_per_update": "test_every_critic_target_moves_by_tau_per_update_in_the_rgb_run",
    "test_resume_restores_networks_optimizers_rng_buffer_and_run_length": "test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length",
    "test_sigterm_saves_and_the_printed_command_continues_the_same_run": "test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length",
    "test_rollout_episode_ids_stay_unique_across_a_restart": "test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length",
    "test_transformer_from_scratch_baseline": "test_transformer_from_scratch_allocates_only_the_stage2_buffer",
    "test_bc_state_noise_and_ascent": "test_pushed_windows_are_the_rollouts_own_labelled_by_the_accelerator",
    "test_non_finite_loss_stops_the_run": "test_non_finite_loss_stops_the_rgb_run_without_saving_the_poisoned_state",
    "test_write_checkpoint_is_atomic_loads_weights_only_and_refuses_a_non_finite_state": "test_non_finite_loss_stops_the_rgb_run_without_saving_the_poisoned_state",
    "test_switch_rules_in_a_real_run": "test_switch_threshold_ends_stage1_early_in_an_rgb_run",
    "test_stage2_from_a_stage1_checkpoint_restores_it": "test_stage2_from_a_mid_episode_stage1_checkpoint_pairs_no_frame_with_another_episode",
    "test_episode_end_stores_true_final_obs_not_reset_obs": "test_final_frame_survives_the_reset_and_next_obs_is_the_next_slot",
    "test_replay_windows_never_cross_episodes_and_pad_at_start": "test_frame_windows_never_cross_episodes_and_next_window_is_shifted",
    "test_replay_sample_next_window_is_shifted_window": "test_frame_windows_never_cross_episodes_and_next_window_is_shifted",
    "test_replay_wraparound_pads_with_earliest_surviving_obs": "test_ring_wraparound_keeps_windows_and_final_frames_valid",
    "test_context_window_pads_with_first_obs_and_restarts_after_reset": "test_window_holds_the_last_c_frames_padded_with_the_first_and_restarts_after_reset",
    "test_trajectory_buffer_overflow_is_an_error": "test_trajectory_buffer_keeps_uint8_windows_and_refuses_overflow",
    "test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor": "test_hand_over_keeps_encoder_critics_and_temperature_and_drops_the_actor",
    "test_replay_buffer_state_round_trips": "test_buffer_state_round_trips",
    "test_copy_newest_takes_the_newest_whole_steps_in_order": "test_carried_frames_keep_their_next_frames_final_frames_and_windows",
    "test_carried_windows_never_cross_episodes_and_continue_into_stage2": "test_carried_frames_keep_their_next_frames_final_frames_and_windows",
    "test_windows_and_episode_ends_in_a_real_run": "test_rolled_out_windows_hold_c_consecutive_frames_padded_at_the_episode_start",
    "test_real_switch_keeps_critics_their_targets_and_adam_state": "test_rgb_run_trains_both_stages_and_keeps_the_critics_encoder_at_the_switch",
    "test_mujoco_runs_both_stages_with_updates": "test_rgb_run_trains_both_stages_and_keeps_the_critics_encoder_at_the_switch",
    "test_same_seed_same_logged_numbers": "test_same_seed_same_rgb_run",
    "test_evaluate_a_checkpoint_trains_and_writes_nothing": "test_stage2_from_the_rgb_stage1_checkpoint_and_evaluate",
}  # fmt: skip
# Generic tests that have no image version, each with the reason.
NOT_FOR_IMAGES = "state-vector buffers or a gymnasium env; the RGB script's own code for this has no separate test"
RGB_COVERED_ELSEWHERE = {
    **{name: f"covered by tests/test_rgb.py::{image}" for name, image in COVERED.items()},
    **dict.fromkeys(
        """test_replay_wraparound_with_several_envs_keeps_episode_ids test_replay_capacity_rounds_up_to_a_multiple_of_num_envs
        test_bc_round_trains_transformer_updates_target_per_step_and_clears_T test_replay_wraparound_never_joins_episodes_whose_steps_line_up
        test_a_signal_during_a_bc_round_is_handled_after_it test_a_signal_during_the_hand_over_saves_a_complete_stage2_start
        test_accelerator_alone_baseline test_accelerator_alone_without_bc_never_evaluates_the_untrained_transformer
        test_acting_labels_modes_and_noise test_capture_video_mujoco test_checkpoint_with_conflicting_architecture_is_refused
        test_quiet_start_own_lines_first test_resume_flags_win_and_a_resized_buffer_is_refused test_stage2_resume_takes_a_new_actor_lr
        """.split(),
        NOT_FOR_IMAGES + " (ManiSkill RGB steps about 15 per second on CPU)",
    ),
    "test_bad_input_one_line_exit_2[continuous]": "CartPole is refused earlier, as not a ManiSkill id (tests/test_rgb.py)",
}

CRITIC_PARTS = ("qf1", "qf2", "qf1_target", "qf2_target", "q_optimizer")


def soft_update_parameters(learner, names):
    """The target and online parameters that soft_update(learner, names, tau) must move, listed here independently."""
    target = [p for n in names for p in getattr(learner, f"{n}_target").parameters()]
    return target, [p for n in names for p in getattr(learner, n).parameters()]


def td3_soft_updates(stage1, final):
    """TD3: critics and accelerator actor together with every delayed actor update of stage 1; in stage 2 the
    critics with every delayed update; the target transformer after every BC step and every delayed stage-2
    actor update."""
    d = stage1["args"]["policy_frequency"]
    stage1_delayed = stage1["run"]["update_count"] // d
    stage2_delayed = final["run"]["update_count"] // d - stage1_delayed
    return {
        ("qf1", "qf2", "actor"): stage1_delayed,
        ("transformer",): stage1["run"]["bc_steps"],
        ("qf1", "qf2", "transformer"): stage2_delayed,
    }


def sac_soft_updates(stage1, final):
    """SAC: no target actors; the critic targets after every gradient step of both stages."""
    return {("qf1", "qf2"): final["run"]["update_count"]}


def td3_critic_step(module, learner, batch, args):
    """td3_update in critic-only mode: an update_count that is no multiple of policy_frequency, so the delayed actor
    step and the soft updates wait."""
    assert args.policy_frequency > 1, "a critic-only TD3 update needs policy_frequency > 1"
    stats = module.td3_update(learner, "actor", batch, 1, args)
    assert "actor_loss" not in stats
    return stats


# Every script of the project, with what its tiny end-to-end runs need: `gym_env` is a fast gymnasium env
# (the generic runs), `mujoco_env` and `maniskill_env` the families it supports (None: not supported),
# `tiny` the flags that make a run take seconds. The shared-mechanism and end-to-end tests run on each; the
# ManiSkill ones (a "maniskill" in the test's name) skip for a script without one.
# Where the algorithms differ, the entries say what to expect:
#   label_dim(act_dim)     width of T's labels (TD3: the action; SAC: pre-tanh mean and log-std)
#   bc_target_updates      whether each BC step soft-updates a target transformer (SAC has no target actor)
#   kept_at_switch         learner parts that carry into stage 2 bit for bit
#   soft_update_counts     (stage1.pt, final.pt) -> soft updates expected per tuple of networks updated together
#   resume_lr_flags        (flag, value, optimizers it sets): every stage-1 optimizer, each rate a flag
#   maniskill_defaults     args a ManiSkill run on CPU gets from the env-family defaults
#   bc_labels(learner, w)  the noise-free label that stage 1 pushes into T for windows w [N, C, obs_dim]
#   critic_update(module, learner, batch, args)   one stage-1 update whose critic step is the first thing it does:
#                          TD3's update in critic-only mode; SAC's whole update (critic step, then actor and temperature)
SCRIPTS = {
    "td3_accel_mlp": dict(
        gym_env="Pendulum-v1",
        mujoco_env="HalfCheetah-v4",
        maniskill_env="PushCube-v1",
        tiny=TINY,
        label_dim=lambda act_dim: act_dim,
        bc_target_updates=True,
        kept_at_switch=CRITIC_PARTS + ("transformer", "transformer_target"),
        soft_update_counts=td3_soft_updates,
        resume_lr_flags=[
            ("--learning-rate", "1e-3", ("actor_optimizer", "q_optimizer")),
            ("--bc-learning-rate", "2e-4", ("transformer_optimizer",)),
        ],
        maniskill_defaults=dict(gamma=0.8, tau=0.01, num_envs=1),
        bc_labels=lambda learner, windows: learner.actor(windows[:, -1:]),  # o_t alone: a window of one
        critic_update=td3_critic_step,
    ),
    "sac_accel_state": dict(
        gym_env="Pendulum-v1",
        mujoco_env="HalfCheetah-v4",
        maniskill_env="PullCube-v1",
        tiny=SAC_TINY,
        label_dim=lambda act_dim: 2 * act_dim,
        bc_target_updates=False,
        kept_at_switch=CRITIC_PARTS + ("transformer", "temperature", "alpha_optimizer"),
        soft_update_counts=sac_soft_updates,
        resume_lr_flags=[
            ("--learning-rate", "1e-3", ("actor_optimizer",)),
            ("--q-learning-rate", "2e-3", ("q_optimizer",)),
            ("--alpha-learning-rate", "5e-4", ("alpha_optimizer",)),
            ("--bc-learning-rate", "2e-4", ("transformer_optimizer",)),
        ],
        maniskill_defaults=dict(gamma=0.99, tau=0.005, num_envs=1, utd=0.5),
        bc_labels=lambda learner, windows: torch.cat(learner.actor(windows[:, -1:]), 1),  # o_t alone: a window of one
        critic_update=lambda m, learner, batch, args: m.sac_update(learner, "actor", batch, args),
    ),
    "td3_accel_lstm_pomdp": dict(
        gym_env="Pendulum-v1",
        mujoco_env="HalfCheetah-v4",
        maniskill_env=None,  # gymnasium (MuJoCo) only
        tiny=LSTM_TINY,
        label_dim=lambda act_dim: act_dim,
        bc_target_updates=True,
        kept_at_switch=CRITIC_PARTS + ("transformer", "transformer_target"),
        soft_update_counts=td3_soft_updates,
        resume_lr_flags=[
            ("--learning-rate", "1e-3", ("actor_optimizer", "q_optimizer")),
            ("--bc-learning-rate", "2e-4", ("transformer_optimizer",)),
        ],
        maniskill_defaults=None,
        bc_labels=lambda learner, windows: learner.actor(windows),  # the LSTM labels the whole window
        critic_update=td3_critic_step,
    ),
    "sac_accel_rgb": dict(
        gym_env=None,  # ManiSkill camera tasks only
        mujoco_env=None,
        maniskill_env="PullCube-v1",
        tiny=RGB_TINY,
        covered_elsewhere=RGB_COVERED_ELSEWHERE,
        label_dim=lambda act_dim: 2 * act_dim,
        bc_target_updates=False,
        kept_at_switch=CRITIC_PARTS + ("encoder", "transformer", "temperature", "alpha_optimizer"),
        soft_update_counts=sac_soft_updates,
        resume_lr_flags=[
            ("--learning-rate", "1e-3", ("actor_optimizer",)),
            ("--q-learning-rate", "2e-3", ("q_optimizer",)),
            ("--alpha-learning-rate", "5e-4", ("alpha_optimizer",)),
            ("--bc-learning-rate", "2e-4", ("transformer_optimizer",)),
        ],
        maniskill_defaults=dict(gamma=0.99, tau=0.005, num_envs=1, utd=0.25),
        bc_labels=lambda learner, windows: torch.cat(learner.actor(learner.encode(windows[:, -1])), 1),
        critic_update=lambda m, learner, batch, args: m.sac_update(learner, "actor", batch, args),
    ),
}


@pytest.fixture(params=list(SCRIPTS))
def script(request):
    for key, reason in SCRIPTS[request.param].get("covered_elsewhere", {}).items():
        name, _, part = key.partition("[")
        if request.node.originalname == name and part.rstrip("]") in request.node.name:
            pytest.skip(f"{request.param}: {reason}")
    return importlib.import_module(request.param)


@pytest.fixture
def spec(request, script):
    entry = SCRIPTS[script.SCRIPT_NAME]
    if entry["maniskill_env"] is None and "maniskill" in request.node.originalname:
        pytest.skip(f"{script.SCRIPT_NAME} runs no ManiSkill env (maniskill_env None in conftest.SCRIPTS)")
    return entry


def vulkan_problem():
    """None if SAPIEN can create a render system here, else the reason."""
    probe = "import sapien; sapien.render.RenderSystem()"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    if result.returncode == 0:
        return None
    lines = [line for line in (result.stderr or "").splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {result.returncode}"


_VULKAN = {}


@pytest.fixture
def maniskill_ok(request):
    """Skip ManiSkill tests loudly without Vulkan; CI sets ACCEL_REQUIRE_MANISKILL=1 to fail instead."""
    if "spec" in request.fixturenames:
        request.getfixturevalue("spec")  # a script without a ManiSkill env skips first, for that reason
    if "problem" not in _VULKAN:
        _VULKAN["problem"] = vulkan_problem()
    problem = _VULKAN["problem"]
    if problem is not None:
        message = (
            f"NO VULKAN DEVICE: ManiSkill test not run ({problem}). Install Mesa lavapipe >= 24.3 "
            "(see docs/usage.md, 'ManiSkill without a GPU')."
        )
        if os.environ.get("ACCEL_REQUIRE_MANISKILL") == "1":
            pytest.fail(message)
        pytest.skip(message)


# The two tiers. A test is `slow` when it runs a script end to end: its module says so (test_end_to_end.py,
# test_checkpoints_and_resume.py), or it takes tmp_path and monkeypatch (what run_script needs), a shared run fixture (mujoco_run,
# rgb_run) or ManiSkill. The fast tier
# (`-m "not slow"`) is every unit test of the mechanisms and updates plus tests/test_smoke.py: the smallest real run
# of each script, marked `smoke` so that the rule leaves it in the fast tier.
SLOW_FIXTURES = ({"tmp_path", "monkeypatch"}, {"mujoco_run"}, {"rgb_run"}, {"maniskill_ok"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("smoke") or item.get_closest_marker("slow"):
            continue
        names = set(getattr(item, "fixturenames", ()))
        if any(needed <= names for needed in SLOW_FIXTURES):
            item.add_marker(pytest.mark.slow)


def pytest_terminal_summary(terminalreporter):
    """The skip reason in the default output too (pytest shows it only with -rs)."""
    skipped = [r for r in terminalreporter.stats.get("skipped", []) if "NO VULKAN DEVICE" in str(r.longrepr)]
    if skipped:
        terminalreporter.write_line(
            f"NO VULKAN DEVICE: {len(skipped)} ManiSkill test(s) skipped; see docs/usage.md, 'ManiSkill without a GPU'.",
            yellow=True,
            bold=True,
        )


def gym_vec_env(module, env_id, num_envs):
    """A script's gymnasium VecEnv on the CPU."""
    return module.VecEnv(module.make_gymnasium_env(env_id, num_envs), env_id, torch.device("cpu"))


def run_script(module, argv, tmp_path, monkeypatch):
    """Run a script's main() in-process inside tmp_path; returns (exit code, run dir or None)."""
    monkeypatch.chdir(tmp_path)
    before = set(glob.glob(os.path.join(tmp_path, "runs", "*")))
    code = 0
    try:
        module.main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    new = sorted(set(glob.glob(os.path.join(tmp_path, "runs", "*"))) - before)
    return code, (new[-1] if new else None)


def scalars(run_dir):
    """{tag: [(step, value), ...]} from a run directory's TensorBoard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def steps_of(tags, tag):
    return [s for s, _ in tags.get(tag, [])]


def load_checkpoint_file(run_dir, name):
    return torch.load(os.path.join(run_dir, "checkpoints", f"{name}.pt"), weights_only=True)


def assert_state_equal(a, b, where=""):
    """Nested state dicts (networks, optimizers, RNG) equal bit for bit."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_state_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_state_equal(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a} != {b}"


class Capture:
    """Record a snapshot of the objects a script's function is given when it is entered (run_stage1, run_stage2,
    hand_over ...): snapshot(ns) reads them by their parameter names (ns.learner, ns.run, ns.rb, ...)."""

    def __init__(self, monkeypatch, module, name, snapshot):
        self.calls = []
        original = getattr(module, name)
        signature = inspect.signature(original)

        def wrapper(*args, **kwargs):
            self.calls.append(snapshot(types.SimpleNamespace(**signature.bind(*args, **kwargs).arguments)))
            return original(*args, **kwargs)

        monkeypatch.setattr(module, name, wrapper)


def learner_state(learner):
    """{name: state dict} of every network and optimizer a learner holds (what its checkpoints save)."""
    parts = learner.MODULES + learner.OPTIMIZERS
    return {n: getattr(learner, n).state_dict() for n in parts if getattr(learner, n) is not None}


def learner_snapshot(s):
    """Deep copies of everything a resume must restore, taken from a live run's loop arguments."""
    import copy

    return {
        "learner": copy.deepcopy(learner_state(s.learner)),
        "rng": torch.get_rng_state().clone(),
        "run": copy.deepcopy(vars(s.run)),
        "rb_size": s.rb.size,
        "rb_obs": (s.rb.obs if hasattr(s.rb, "obs") else s.rb.state)[: s.rb.size].clone(),  # the RGB buffer: states
        "lrs": {
            name: getattr(s.learner, name).param_groups[0]["lr"]
            for name in s.learner.OPTIMIZERS
            if getattr(s.learner, name) is not None
        },
    }


@pytest.fixture(scope="session", params=list(SCRIPTS))
def mujoco_run(request, tmp_path_factory):
    """One tiny run through both stages; records the session at the hand-over and every soft update."""
    module = importlib.import_module(request.param)
    spec = SCRIPTS[request.param]
    if spec["mujoco_env"] is None:
        pytest.skip(f"{request.param}: no MuJoCo env; tests/test_rgb.py runs its both-stage checks on ManiSkill")
    tmp = tmp_path_factory.mktemp(request.param)
    mp = pytest.MonkeyPatch()
    learners, soft_updates = [], []
    try:
        stage2_entry = Capture(mp, module, "run_stage2", learner_snapshot)
        Capture(mp, module, "run_stage1", lambda s: learners.append(s.learner))
        original = module.soft_update

        def checked_soft_update(learner, names, tau):
            target, online = soft_update_parameters(learner, names)
            expected = [t + tau * (o - t) for t, o in zip(target, online)]
            original(learner, names, tau)
            exact = all(torch.allclose(t, e, rtol=0, atol=1e-6) for t, e in zip(target, expected))
            soft_updates.append((tuple(names), exact))

        mp.setattr(module, "soft_update", checked_soft_update)
        argv = ["--env-id", spec["mujoco_env"], "--stage1-steps", "400", "--stage2-steps", "200", *spec["tiny"]]
        code, run_dir = run_script(module, argv, tmp, mp)
    finally:
        mp.undo()
    assert code == 0
    return dict(module=module, run_dir=run_dir, stage2_entry=stage2_entry.calls, soft_updates=soft_updates)
