"""Mutation check: does the test suite catch the semantic breaks it exists to catch?

Each mutation below is one small, deliberate break of a mechanism (the critics get a fresh Adam at the
hand-over, a resume forgets the RNG, ...), written as an exact text replacement in a script, with the
tests that should catch it. For every script of tests.conftest.SCRIPTS and every mutation, the check
copies the repository's files (tracked and untracked-but-not-ignored, as `git ls-files` lists them) into
a fresh temporary directory, applies the mutation to the copy of the script, runs the mutation's tests
there and prints one line:

    caught    the tests failed (pytest exit code 1): the suite guards this mechanism; the failing test is named
    survived  the tests passed (exit code 0): the suite would let this bug through
    error     anything else: the mutation's text is not found exactly once in the script (the code changed:
              update the mutation), the mutated script does not compile, pytest could not run the tests
              (exit code 2-5: a test id that no longer exists, a collection error) or ran past --timeout

and a total. The exit code is 0 only if every mutation was caught. Before the mutations, a baseline run
of all their tests on the unmutated copy must pass (a test that fails anyway "catches" every mutation);
--no-baseline skips it.

    python tools/mutations.py --jobs 2        # everything (about 45 min on 2 cores, the baseline's 10 included)
    python tools/mutations.py --only M3 M12   # some mutations
    python tools/mutations.py --list          # the mutations, and whether each one's text still matches
    python tools/mutations.py --scripts sac_accel_rgb   # one script's runs

Measured on the 2-core CI machine (2026-12-23, --jobs 2, all scripts in one run): caught 305/305, survived 0,
errors 0 in 1918 s after a 513 s baseline (td3_accel_mlp 80, sac_accel_state 82, td3_accel_lstm_pomdp 85,
sac_accel_rgb 58). On 2026-12-24 the
one-update restructure rewrote 34 mutations' texts, merged M89, M128 and M177 into M87, M127 and M96, and added
M197: those and the ones whose code moved (M141, M142, M187, M191, M23, M35) ran again, one core, --no-baseline
after the fast tier passed, and M171 (its text moved): caught 64/64 runs. On 2026-12-25 the one-read restructure
(definitions moved, the LSTM and RGB scripts worded and laid out as their family's other script) left every text
matching (--list); M61, M143, M168 (their code or tests changed) and the new M198-M199 ran, one core, --no-baseline:
caught 12/12 runs (M198-M199 on the three state-vector scripts; the RGB script's e2e runs skip). Later that day
`resume_or_start` (start_or_resume and resume in one) rewrote M8, M57, M62, M64, M73, M162, M163, M165 and M191:
caught 21/21 runs (--no-baseline, one core beside two training runs, 339 s). Then every mutation of two scripts,
with the baseline, one job beside one or two training runs: td3_accel_mlp caught 96/97 in 813 s, and the survivor,
M66, showed that its test had skipped on every script since `VecEnv._step_maniskill` became `maniskill_step` (the
test fixed, M66 caught on both scripts it applies to); sac_accel_state caught 98/98 in 1227 s, td3_accel_lstm_pomdp
103/103 in 898 s, sac_accel_rgb 58/58 in 737 s: the whole set, 356 runs, all caught. Splitting the buffer choice out
of `resume_or_start` (`restored_buffer`) gave M8, M57, M62, M73, M163, M165 and M191 their earlier texts back: with
M64 and M162, caught 21/21. On 2026-12-25 (a later session) the shorter shared machinery (one replay-buffer
maker, the video written in play_episodes, the ManiSkill errors in make_vec_env) rewrote M30, M57, M73, M99, M163,
M165 and M170 and added M200; then the whole set ran with the baseline, --jobs 2: caught 359/359, survived 0,
errors 0 in 2112 s (td3_accel_mlp 98, sac_accel_state 99, td3_accel_lstm_pomdp 103, sac_accel_rgb 59). A review
then added M201 (the fused Adam line drifts in one script), M202 and M203 (exact resume trusts a custom env or wrapper):
with M200 and M170 re-run after the review's edits, caught 11/11 (--no-baseline). On 2026-12-25 (a third session)
VecEnv became gymnasium's alone with ManiSkill's adapter its subclass (M66's test rewritten) and restore_learner took
the stage branch (M204 new); then the whole set ran at 4551e85 with the baseline (585 s; 3 x --timeout since), --jobs
2: caught 369/369, survived 0, errors 0 in 2712 s (td3_accel_mlp 101, sac_accel_state 102, td3_accel_lstm_pomdp 107,
sac_accel_rgb 59). Each
mutation costs pytest's start (torch, gymnasium, tensorboard) plus its tests, so the tests of
a mutation are the one or two that should catch it, not the suite. ManiSkill tests skip where there is no
Vulkan device, so no mutation relies on them.

The replacements match code, not comments, with enough context to match exactly once; when a change to a
script moves or rewrites the matched code, the mutation reports an error instead of silently testing
nothing. A mutation of several edits gives tuples for `old` and `new` (each `old` must match once). A
mutation applies to every state-vector script of SCRIPTS unless it names its scripts (code only TD3 has:
TD3_ONLY; code only SAC has: SAC_ONLY; the RGB script: RGB_ONLY); with several scripts, each run leaves out the
other scripts' runs of its tests (-k "not OTHER"), so a test of one script's own file (tests/test_sac.py, not
parametrized) still runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUNNING: set[subprocess.Popen] = set()  # the pytest runs in progress, to stop on Ctrl-C
# The test files, one constant each (a mutation names its tests as FILE + "test_name").
BUFFERS = "tests/test_buffers_and_windows.py::"
UPDATES = "tests/test_updates.py::"
HANDOVER = "tests/test_handover.py::"
CARRY = "tests/test_handover_carry.py::"
RESUME = "tests/test_checkpoints_and_resume.py::"
CLI = "tests/test_cli.py::"
EVALUATION = "tests/test_evaluation_and_switch.py::"
E2E = "tests/test_end_to_end.py::"
SHARED = "tests/test_shared_blocks.py::"
# Mutations of code only TD3 has (delayed target updates, a deterministic actor with exploration noise, a target
# transformer): another algorithm's script needs its own variant of each, with its own text.
TD3_ONLY = ("td3_accel_mlp", "td3_accel_lstm_pomdp")
# SAC's variants of those, and code only SAC has (the learned temperature, Gaussian BC labels and loss, sampling).
SAC_ONLY = ("sac_accel_state",)
SAC = "tests/test_sac.py::"
# Code only the RGB script has (frames, the CNN encoder, the final-frame store); the mutations without `scripts`
# apply to the state-vector scripts: the RGB script's versions of those mechanisms are its own code, or shared code
# whose generic tests it skips (tests.conftest.RGB_COVERED_ELSEWHERE), broken again for it with its tests/test_rgb.py.
RGB_ONLY = ("sac_accel_rgb",)
RGB = "tests/test_rgb.py::"
LSTM = "tests/test_lstm.py::"
TD3_UPDATES = "tests/test_updates_td3.py::"
SAC_UPDATES = "tests/test_updates_sac.py::"

Text = str | tuple[str, ...]


@dataclass
class Mutation:
    id: str
    description: str
    old: Text  # exact text in the script (or several), each must occur exactly once
    new: Text  # its replacement
    tests: tuple[str, ...]  # pytest node ids (fast ones first: pytest -x stops at the first failure), or "-k EXPR"
    scripts: tuple[str, ...] | None = None  # the scripts it applies to; None: every state-vector script of SCRIPTS

    def edits(self) -> list[tuple[str, str]]:
        old = (self.old,) if isinstance(self.old, str) else self.old
        new = (self.new,) if isinstance(self.new, str) else self.new
        if len(old) != len(new):
            raise ValueError(f"{self.id}: {len(old)} old texts, {len(new)} new ones")
        return list(zip(old, new))


# ---------------------------------------------------------------------------------------
# The breaks. M1-M12 survived the suite before it asserted each mechanism's effect; M13-M16 it always caught.
# ---------------------------------------------------------------------------------------
MUTATIONS = [
    Mutation(
        "M1",
        "hand_over gives the critics a fresh Adam",
        old="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)",
        new="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)\n"
        '        self.q_optimizer = adam([*self.qf1.parameters(), *self.qf2.parameters()], self.q_optimizer.param_groups[0]["lr"])',
        tests=(
            HANDOVER + "test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor",
            HANDOVER + "test_real_switch_keeps_critics_their_targets_and_adam_state",
        ),
    ),
    Mutation(
        "M2",
        "critics re-initialised at the real switch",
        old="    learner.start_stage2(lr := actor_lr_in_stage2(args, from_scratch=run.global_step == 0))\n",
        new="    learner.start_stage2(lr := actor_lr_in_stage2(args, from_scratch=run.global_step == 0))\n"
        "    for layer in (*learner.qf1.net, *learner.qf2.net):\n"
        "        if isinstance(layer, nn.Linear):\n"
        "            layer.reset_parameters()\n",
        tests=(HANDOVER + "test_real_switch_keeps_critics_their_targets_and_adam_state",),
    ),
    Mutation(
        # Broken where every load goes through (a resume's and --evaluate's restore_learner): the stable code.
        "M3",
        "resume skips loading the learner (its networks and optimizers)",
        old='                part.load_state_dict(checkpoint["learner"][name])\n',
        new="                pass\n",
        tests=(RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
    ),
    Mutation(
        "M4",
        "BC target soft-updated once per round instead of per step",
        old='            soft_update(learner, ("transformer",), args.tau)  # Alg. 3, line 5\n',
        new="            if _ == args.bc_epochs - 1 and start + args.bc_batch_size >= trajectories.size:  # the last step\n"
        '                soft_update(learner, ("transformer",), args.tau)\n',
        tests=(
            BUFFERS + "test_bc_round_trains_transformer_updates_target_per_step_and_clears_T",
            HANDOVER + "test_every_target_network_moves_by_tau_per_update",
        ),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M5",
        "checkpoint omits the critic and actor optimizers",
        old="if (p := getattr(learner, n)) is not None}\n",
        new='if (p := getattr(learner, n)) is not None and n not in ("q_optimizer", "actor_optimizer")}\n',
        tests=(RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
    ),
    Mutation(
        "M6",
        "truncation stored as termination",
        old="(obs, final_obs, reward, terminated)), torch.as_tensor(done, device=self.device)",
        new="(obs, final_obs, reward, done)), torch.as_tensor(done, device=self.device)",
        tests=(
            BUFFERS + "test_episode_end_stores_true_final_obs_not_reset_obs",
            BUFFERS + "test_windows_and_episode_ends_in_a_real_run",
        ),
    ),
    Mutation(
        "M7",
        "TD3 target networks never soft-updated in either stage",
        old='        soft_update(learner, ("qf1", "qf2", actor), args.tau)\n',
        new="",
        tests=(HANDOVER + "test_every_target_network_moves_by_tau_per_update",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M8",
        "a resume ignores the saved replay buffer",
        old="    return load_buffer(rb, saved)\n",
        new="    return rb\n",
        tests=(RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
    ),
    Mutation(
        "M9",
        "--bc-state-noise ignored (the noised window equals the clean one)",
        old="noised = rollout.window.windows + torch.randn_like(rollout.window.windows) * args.bc_state_noise",
        new="noised = rollout.window.windows.clone()",
        tests=(BUFFERS + "test_bc_state_noise_and_ascent",),
    ),
    Mutation(
        "M10",
        "write_checkpoint skips its finite-loss check",
        old="    learner.monitor.check()  # never save a poisoned state\n",
        new="    pass  # never save a poisoned state\n",
        tests=(
            RESUME + "test_write_checkpoint_is_atomic_loads_weights_only_and_refuses_a_non_finite_state",
            UPDATES + "test_non_finite_loss_stops_the_run",
        ),
    ),
    Mutation(
        "M11",
        "evaluations before the first BC round count toward the switch",
        old="            if run.bc_steps > 0:",
        new="            if True:",
        tests=(EVALUATION + "test_switch_rules_in_a_real_run",),
    ),
    Mutation(
        "M12",
        "torch RNG not restored on resume",
        old='        torch.set_rng_state(checkpoint["rng"]["torch"])',
        new="        pass",
        tests=(
            RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",
            RESUME + "test_stage2_from_a_stage1_checkpoint_restores_it",
        ),
    ),
    Mutation(
        "M13",
        "windows cross episodes (window_slots drops its episode check)",
        old="        valid = same_episode & (self.episode_steps[candidates] == self.episode_steps[idx, None] - back)",
        new="        valid = torch.ones_like(candidates, dtype=torch.bool)",
        tests=(
            BUFFERS + "test_replay_windows_never_cross_episodes_and_pad_at_start",
            BUFFERS + "test_windows_and_episode_ends_in_a_real_run",
        ),
    ),
    Mutation(
        "M14",
        "T not cleared after a BC round",
        old="\n    trajectories.size = 0",
        new="\n    pass",
        tests=(BUFFERS + "test_bc_round_trains_transformer_updates_target_per_step_and_clears_T",),
    ),
    Mutation(
        "M15",
        "stage 2 never updates the transformer (its loss is computed, a dummy optimizer steps)",
        old='"actor_loss", actor_loss, optimizer',
        new='"actor_loss", actor_loss, optimizer if actor == "actor" else torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.0)',
        tests=(E2E + "test_mujoco_runs_both_stages_with_updates",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M16",
        "BC target never soft-updated",
        old='            soft_update(learner, ("transformer",), args.tau)  # Alg. 3, line 5\n',
        new="",
        tests=(
            BUFFERS + "test_bc_round_trains_transformer_updates_target_per_step_and_clears_T",
            HANDOVER + "test_every_target_network_moves_by_tau_per_update",
        ),
        scripts=TD3_ONLY,
    ),
    # --- further breaks worth guarding ---
    Mutation(
        "M17",
        "episode ids restart at 0 after a resume (Rollout ignores first_episode_id)",
        old="self.episode_ids = first_episode_id + torch.arange(envs.num_envs, device=envs.device)",
        new="self.episode_ids = torch.arange(envs.num_envs, device=envs.device)",
        tests=(
            RESUME + "test_rollout_episode_ids_stay_unique_across_a_restart",
            RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",
        ),
    ),
    Mutation(
        "M18",
        "resume ignores learning-rate flags (Adam keeps the saved rates)",
        old='                for group, lr in zip(getattr(part, "param_groups", []), rates):\n'
        '                    group["lr"] = lr\n',
        new="",
        tests=(
            RESUME + "test_resume_flags_win_and_a_resized_buffer_is_refused",
            RESUME + "test_stage2_resume_takes_a_new_actor_lr",
        ),
    ),
    Mutation(
        "M19",
        "a resume with another buffer size is not refused",
        old='    if saved["capacity"] != rb.capacity:\n',
        new="    if False:\n",
        tests=(RESUME + "test_resume_flags_win_and_a_resized_buffer_is_refused",),
    ),
    Mutation(
        "M20",
        "plateau rule with < instead of <= (an equal eval counts as a gain)",
        old="if max(transformer_evals[-p:]) <= best_before + args.switch_min_delta:",
        new="if max(transformer_evals[-p:]) < best_before + args.switch_min_delta:",
        tests=(EVALUATION + "test_switch_rules",),
    ),
    Mutation(
        "M21",
        "final observation replaced by the reset observation at an episode end",
        old='            final_obs[i] = info["final_obs"][i]\n',
        new="            pass\n",
        tests=(
            BUFFERS + "test_episode_end_stores_true_final_obs_not_reset_obs",
            BUFFERS + "test_windows_and_episode_ends_in_a_real_run",
        ),
    ),
    Mutation(
        "M22",
        "BC labels carry the exploration noise (actions pushed, not clean_actions)",
        old="trajectories.add(rollout.window.windows, clean_actions)",
        new="trajectories.add(rollout.window.windows, actions)",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M23",
        "the actors act in train mode (dropout on) after their first update: the transformer in stage 2",
        old="        policy.eval()\n",
        new="",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M24",
        "stage 2 acts without exploration noise",
        old="actions = (actions + torch.randn_like(actions) * args.exploration_noise).clamp(-1, 1)",
        new="actions = actions.clamp(-1, 1)",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M25",
        "stage2_actor_lr not applied at the hand-over (fresh Adam at the BC rate)",
        old="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)",
        new="        self.transformer_optimizer = adam(\n"
        '            self.transformer.parameters(), self.transformer_optimizer.param_groups[0]["lr"]\n'
        "        )",
        tests=(
            HANDOVER + "test_hand_over_keeps_critics_and_their_optimizer_and_drops_accelerator_actor",
            HANDOVER + "test_real_switch_keeps_critics_their_targets_and_adam_state",
        ),
    ),
    Mutation(
        "M26",
        "a signal is handled at once in the handler, not at the next safe point",
        old="        SIGNALLED.append(signal.Signals(signum).name)\n",
        new="        SIGNALLED.append(signal.Signals(signum).name)\n        raise Interrupted(SIGNALLED[0])\n",
        tests=(
            RESUME + "test_a_signal_during_a_bc_round_is_handled_after_it",
            RESUME + "test_a_signal_during_the_hand_over_saves_a_complete_stage2_start",
        ),
    ),
    Mutation(
        "M27",
        "acting windows padded with zeros instead of the episode's first observation",
        old=(
            "self.windows = first_obs[:, None].repeat(1, context_len, 1)",
            "next_obs[:, None].expand_as(self.windows), shifted)",
        ),
        new=(
            (
                "self.windows = torch.cat([torch.zeros_like(first_obs[:, None]).repeat(1, context_len - 1, 1), "
                "first_obs[:, None]], 1)"
            ),
            "torch.cat([torch.zeros_like(self.windows[:, 1:]), next_obs[:, None]], 1), shifted)",
        ),
        tests=(BUFFERS + "test_context_window_pads_with_first_obs_and_restarts_after_reset",),
    ),
    Mutation(
        "M28",
        "env_step skips the non-finite loss check (training goes on on NaN)",
        old="    monitor.check(host[actions.numel() :])\n",
        new="    pass\n",
        tests=(UPDATES + "test_non_finite_loss_stops_the_run",),
    ),
    Mutation(
        "M29",
        "the critic target bootstraps through terminal states",
        old="target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q",
        new="target_q = batch.rewards + args.gamma * next_q",
        tests=(UPDATES + "test_critic_target_stops_bootstrapping_only_at_terminal_states",),
    ),
    Mutation(
        "M30",
        "stage 2 keeps the stage-1 replay buffer instead of a new small one",
        old="    rb = replay_buffer(args.stage2_buffer_size)\n    carried = rb.copy_newest(stage1_rb, args.carry) if stage1_rb is not None else 0\n",
        new="    rb = stage1_rb if stage1_rb is not None else replay_buffer(args.stage2_buffer_size)\n    carried = 0\n",
        tests=(BUFFERS + "test_windows_and_episode_ends_in_a_real_run",),
    ),
    Mutation(
        "M31",
        "window_slots checks the step in the episode but not the episode id",
        old="same_episode = self.episode_ids[candidates] == self.episode_ids[idx, None]",
        new="same_episode = torch.ones_like(candidates, dtype=torch.bool)",
        tests=(
            BUFFERS + "test_replay_wraparound_never_joins_episodes_whose_steps_line_up",
            BUFFERS + "test_replay_wraparound_with_several_envs_keeps_episode_ids",
        ),
    ),
    # --- SAC's variants of the TD3_ONLY breaks (M7, M15, M22, M23, M24), then breaks of what only SAC has ---
    Mutation(
        "M32",
        "SAC critic targets never soft-updated in either stage",
        old='    soft_update(learner, ("qf1", "qf2"), args.tau)\n    return stats',
        new="    return stats",
        tests=(HANDOVER + "test_every_target_network_moves_by_tau_per_update",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M33",
        "SAC stage 2 never steps the transformer (its loss is computed, a dummy optimizer steps)",
        old='gradient_step(learner, "actor_loss", actor_loss, optimizer)',
        new='gradient_step(learner, "actor_loss", actor_loss, optimizer if actor == "actor" else torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.0))',
        tests=(E2E + "test_mujoco_runs_both_stages_with_updates",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M34",
        "SAC BC labels carry the sampling noise (pre-tanh sampled action, not the mean)",
        old="trajectories.add(rollout.window.windows, torch.cat([mean, log_std], 1))",
        new="trajectories.add(rollout.window.windows, torch.cat([torch.atanh(actions.clamp(-0.999999, 0.999999)), "
        "log_std], 1))",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M35",
        "SAC transformer acts in train mode (dropout on) in stage 2",
        old="    policy.eval()\n",
        new="",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M36",
        "SAC stage 2 acts deterministically (tanh of the mean) instead of sampling",
        old="                actions, _ = sample_action(*learner.transformer(rollout.window.windows))",
        new="                actions = torch.tanh(learner.transformer(rollout.window.windows)[0])",
        tests=(BUFFERS + "test_acting_labels_modes_and_noise",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M37",
        "hand_over gives the temperature a fresh Adam",
        old="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)",
        new="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)\n"
        '        self.alpha_optimizer = adam(self.temperature.parameters(), self.alpha_optimizer.param_groups[0]["lr"])',
        tests=(
            HANDOVER + "test_real_switch_keeps_critics_their_targets_and_adam_state",
            SAC + "test_temperature_and_its_adam_state_carry_into_stage2_and_keep_learning",
        ),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M38",
        "hand_over resets log_alpha to 0 (alpha 1)",
        old="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)",
        new="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)\n"
        "        self.temperature.log_alpha.data.zero_()",
        tests=(
            HANDOVER + "test_real_switch_keeps_critics_their_targets_and_adam_state",
            SAC + "test_temperature_and_its_adam_state_carry_into_stage2_and_keep_learning",
        ),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M39",
        "SAC BC loss trains the mean only (the log-std term dropped)",
        old="    return F.mse_loss(output[0], label_mean) + F.mse_loss(output[1], label_log_std)\n",
        new="    return F.mse_loss(output[0], label_mean)\n",
        tests=(SAC + "test_bc_trains_mean_and_log_std",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M40",
        "SAC evaluation samples actions instead of tanh of the mean",
        old=('{"transformer": lambda w: torch.tanh(transformer(w)[0])}', '"accelerator": lambda w: torch.tanh(actor(w)[0])}'),
        new=(
            '{"transformer": lambda w: sample_action(*transformer(w))[0]}',
            '"accelerator": lambda w: sample_action(*actor(w))[0]}',
        ),
        tests=(SAC + "test_evaluation_is_deterministic_tanh_of_the_mean",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M41",
        "the temperature is never stepped (alpha optimizer step skipped)",
        old='gradient_step(learner, "alpha_loss", alpha_loss, learner.alpha_optimizer)',
        new='gradient_step(learner, "alpha_loss", alpha_loss, torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.0))',
        tests=(SAC + "test_temperature_moves_toward_the_target_entropy",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M42",
        "the temperature's target entropy has the wrong sign (+|A|)",
        old="self.temperature, self.target_entropy = Temperature().to(device), -float(act_dim)\n",
        new="self.temperature, self.target_entropy = Temperature().to(device), float(act_dim)\n",
        tests=(SAC + "test_temperature_moves_toward_the_target_entropy",),
        scripts=SAC_ONLY,
    ),
    Mutation(
        "M47",
        "the CNN encoder is also in the accelerator actor's optimizer",
        old="        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)",
        new="        self.actor_optimizer = adam([*self.actor.parameters(), *self.encoder.parameters()], args.learning_rate)",
        tests=(RGB + "test_encoder_sits_once_in_the_critics_optimizer_only",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M48",
        "the actor loss reaches the CNN encoder (its features not detached)",
        old="    encoded = encoded.detach()\n",
        new="",
        tests=(RGB + "test_encoder_is_moved_by_the_critic_loss_and_not_by_the_actor_loss",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M49",
        "o_{t+1} of an episode's last step is read from the next slot (the reset frame): no row of final frames",
        old="[(final_obs, episode_steps + 1, False)] * bool(ended)",
        new="[(final_obs, episode_steps + 1, False)] * 0",
        tests=(RGB + "test_final_frame_survives_the_reset_and_next_obs_is_the_next_slot",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M50",
        "acting windows hold C copies of the current frame (the authors' act-time defect)",
        old="        self.windows = next_obs.repeat_step(self.windows.state.shape[1]).where(done, self.windows.append_step(next_obs))",
        new="        C = self.windows.state.shape[1]\n"
        "        self.windows = next_obs.repeat_step(C).where(done, Obs(next_obs.repeat_step(C).rgb, self.windows.append_step(next_obs).state))",
        tests=(
            RGB + "test_window_holds_the_last_c_frames_padded_with_the_first_and_restarts_after_reset",
            RGB + "test_rolled_out_windows_hold_c_consecutive_frames_padded_at_the_episode_start",
        ),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M51",
        "frame windows cross episodes (window_slots drops its episode check)",
        old="        valid = same_episode & (self.episode_steps[candidates] == self.episode_steps[idx, None] - back)",
        new="        valid = torch.ones_like(candidates, dtype=torch.bool)",
        tests=(RGB + "test_frame_windows_never_cross_episodes_and_next_window_is_shifted",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M52",
        "a row of final frames is sampled as a transition (its o_{t+1}: the next episode's first frame)",
        old="            self.sampleable[previous : previous + N] = self.open",
        new="            self.sampleable[previous : previous + N] = True",
        tests=(RGB + "test_final_frame_survives_the_reset_and_next_obs_is_the_next_slot",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M53",
        "the carry copies the oldest stage-1 transitions instead of the newest",
        old="        slots = (source.pos - count + torch.arange(count, device=self.device)) % source.capacity",
        new="        slots = torch.arange(count, device=self.device)",
        tests=(
            CARRY + "test_copy_newest_takes_the_newest_whole_steps_in_order",
            CARRY + "test_a_real_hand_over_carries_the_newest_stage1_transitions",
        ),
    ),
    Mutation(
        "M54",
        "the carry drops the episode ids, so carried windows join episodes",
        old="        for k in self.KEYS:\n            getattr(self, k)[:count] = getattr(source, k)[slots]\n",
        new="        for k in self.KEYS:\n            getattr(self, k)[:count] = getattr(source, k)[slots]\n"
        "        self.episode_ids[:count] = 0\n",
        tests=(CARRY + "test_carried_windows_never_cross_episodes_and_continue_into_stage2",),
    ),
    Mutation(
        "M55",
        "the hand-over ignores --stage2-carry-transitions and starts an empty buffer",
        old="    carried = rb.copy_newest(stage1_rb, args.carry) if stage1_rb is not None else 0\n",
        new="    carried = 0\n",
        tests=(CARRY + "test_a_real_hand_over_carries_the_newest_stage1_transitions",),
    ),
    Mutation(
        "M57",
        "stage 2 from a stage-1 checkpoint ignores the transitions its buffer holds for the carry",
        old='        return load_buffer(replay_buffer(saved["capacity"]), saved) if args.carry else None\n',
        new="        return None\n",
        tests=(CARRY + "test_a_real_hand_over_carries_the_newest_stage1_transitions",),
    ),
    Mutation(
        "M58",
        "the default carries nothing",
        old="        return self.stage2_buffer_size // 2 if self.stage2_carry_transitions is None else self.stage2_carry_transitions\n",
        new="        return 0 if self.stage2_carry_transitions is None else self.stage2_carry_transitions\n",
        tests=(CARRY + "test_the_default_carries_half_the_stage2_buffer_and_zero_turns_it_off",),
    ),
    Mutation(
        "M56",
        "the RGB carry closes the newest stage-1 step: its o_{t+1}, stage 2's first row, is never paired with it",
        old="        self.pos, self.size, self.open = count % self.capacity, count, source.open",
        new="        self.pos, self.size, self.open = count % self.capacity, count, False",
        tests=(RGB + "test_carried_frames_keep_their_next_frames_final_frames_and_windows",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M59",
        "the actor's top layer attends with the first token's query, not the last's",
        old="    y = x[:, -1:] + top.dropout1(top.self_attn(h[:, -1:], h, h, need_weights=False)[0])\n",
        new="    y = x[:, -1:] + top.dropout1(top.self_attn(h[:, :1], h, h, need_weights=False)[0])\n",
        tests=(BUFFERS + "test_encode_last_token_equals_the_full_encoder_at_the_last_token",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp", "sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M60",
        "the start line claims a carry for the transformer trained from scratch",
        old="args.stage1_steps and args.carry\n",
        new="args.carry\n",
        tests=(CLI + "test_the_start_line_names_a_baseline_instead_of_its_unused_settings",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp", "sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M61",
        "stage 1 evaluates the transformer before BC has trained it",
        old=" if bc_steps > 0 or not stage1 else {}\n",
        new="\n",
        tests=(
            EVALUATION + "test_stage1_evaluates_the_transformer_only_once_bc_has_trained_it",
            E2E + "test_accelerator_alone_without_bc_never_evaluates_the_untrained_transformer",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp", "sac_accel_state", "sac_accel_rgb"),
    ),
    # The review findings (issue 19): each break restores the defect a fix removed.
    Mutation(
        "M62",
        "a --seed given at resume is ignored: the saved RNG stream always continues",
        old="        if setup.reseed:  # a --seed given at the resume",
        new="        if False:  # a --seed given at the resume",
        tests=(RESUME + "test_a_seed_given_at_resume_starts_a_new_rng_stream_and_none_continues_the_saved_one",),
    ),
    Mutation(
        "M63",
        "a derived default is frozen into the checkpoint (the carry keeps the first run's value)",
        old="    validate(args := Args(**values))\n",
        new='    values["stage2_carry_transitions"] = Args(**values).carry\n    validate(args := Args(**values))\n',
        tests=(
            RESUME + "test_the_carry_default_follows_the_resolved_stage2_buffer",
            RESUME + "test_a_derived_default_is_derived_again_at_resume_unless_it_was_given",
        ),
    ),
    Mutation(
        "M64",
        "a stage-2 checkpoint saves no buffer (a resume restarts it empty)",
        old="buffer=buffer_state(rb) if rb is not None else None,",
        new="buffer=buffer_state(rb) if rb is not None and run.stage == 1 else None,",
        tests=(RESUME + "test_a_stage2_resume_keeps_the_carried_transitions",),
    ),
    Mutation(
        "M65",
        "evaluation keeps the first episodes to end (each env's share not fixed in advance)",
        old="    quotas = num_episodes // envs.num_envs + (np.arange(envs.num_envs) < num_episodes % envs.num_envs)\n",
        new="    quotas = np.full(envs.num_envs, math.ceil(num_episodes / envs.num_envs))\n",
        tests=(EVALUATION + "test_evaluation_runs_each_envs_share_fixed_in_advance_not_the_first_episodes_to_end",),
    ),
    Mutation(
        "M66",
        "a ManiSkill task without a success signal raises a KeyError",
        old='for k in ("success_once", "success_at_end") if k in episode}',
        new='for k in ("success_once", "success_at_end")}',
        tests=(EVALUATION + "test_a_maniskill_task_without_a_success_signal_is_evaluated_by_return",),
        scripts=("td3_accel_mlp", "sac_accel_state"),
    ),
    Mutation(
        "M67",
        "the start line gives the from-scratch baseline the pretrained transformer's actor lr",
        old="lr, carry = actor_lr_in_stage2(args, from_scratch=not args.stage1_steps), ",
        new="lr, carry = args.stage2_actor_lr, ",
        tests=(CLI + "test_the_start_line_names_a_baseline_instead_of_its_unused_settings",),
        scripts=("td3_accel_mlp", "sac_accel_state", "td3_accel_lstm_pomdp", "sac_accel_rgb"),
    ),
    Mutation(
        "M68",
        "a resumed RGB buffer pairs the newest saved frame with the next episode's reset frame",
        old='    rb.pos, rb.size = state["pos"], state["size"]',
        new='    rb.pos, rb.size, rb.open = state["pos"], state["size"], True',
        tests=(RGB + "test_a_resume_mid_episode_never_pairs_a_frame_with_the_next_episodes_first",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M69",
        "the RGB CNN pools by 4 first at every camera size (a 2x2 map at 64x64)",
        old="nn.MaxPool2d(4 if camera_size >= 128 else 2)",
        new="nn.MaxPool2d(4)",
        tests=(RGB + "test_the_cnn_is_maniskills_baseline_at_every_camera_size",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M70",
        "the LSTM ascent step backpropagates through the critic's LSTM",
        old="                ascent_loss = -learner.qf1.value(critic_features, transformer(w)).mean()\n",
        new="                ascent_loss = -learner.qf1(w, transformer(w)).mean()\n",
        tests=(LSTM + "test_the_ascent_step_does_not_backpropagate_through_the_critics_lstm",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M72",
        "the masked env keeps the full observation space",
        old="    return gym.wrappers.TransformObservation(env, lambda observation: observation[kept], box)\n",
        new="    return gym.wrappers.TransformObservation(env, lambda observation: observation[kept], space)\n",
        tests=(LSTM + "test_every_masked_table_env_passes_gymnasiums_env_checker",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M73",
        "a run whose stage 1 never runs still allocates the stage-1 buffer",
        old="        rb = None if run.stage1_done else replay_buffer(args.buffer_size)\n",
        new="        rb = replay_buffer(args.buffer_size)\n",
        tests=(CARRY + "test_a_run_allocates_only_the_buffers_of_the_stages_it_runs",),
    ),
    # Each TD3 update against a plain computation (tests/test_updates_td3.py).
    Mutation(
        "M74",
        "critic target bootstraps through terminal states (the (1 - terminations) factor dropped)",
        old="target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q",
        new="target_q = batch.rewards + args.gamma * next_q",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_discounts_by_gamma_and_stops_at_terminations",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M75",
        "critic target takes Q1' alone instead of min(Q1', Q2')",
        old="next_q = torch.min(",
        new="next_q = (lambda q1, q2: q1)(",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M76",
        "critic target takes max(Q1', Q2')",
        old="next_q = torch.min(",
        new="next_q = torch.max(",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M77",
        "target policy smoothing noise not clipped",
        old="noise = (torch.randn_like(batch.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)",
        new="noise = torch.randn_like(batch.actions) * args.policy_noise",
        tests=(TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M78",
        "smoothed target action not clamped to [-1, 1]",
        old="next_actions = (policy_target(batch.next_windows) + noise).clamp(-1, 1)",
        new="next_actions = policy_target(batch.next_windows) + noise",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M79",
        "no target policy smoothing noise",
        old="next_actions = (policy_target(batch.next_windows) + noise).clamp(-1, 1)",
        new="next_actions = policy_target(batch.next_windows).clamp(-1, 1)",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M80",
        "gamma dropped from the critic target",
        old="batch.rewards + args.gamma * (1 - batch.terminations) * next_q",
        new="batch.rewards + (1 - batch.terminations) * next_q",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_discounts_by_gamma_and_stops_at_terminations",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M81",
        "gamma applied to the reward too",
        old="target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q",
        new="target_q = args.gamma * (batch.rewards + (1 - batch.terminations) * next_q)",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_discounts_by_gamma_and_stops_at_terminations",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M82",
        "target critics read w_t (o_t) instead of w_{t+1}",
        old="        next_windows = batch.next_windows\n",
        new="        next_windows = batch.windows\n",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M83",
        "LSTM: target critics read w_t instead of w_{t+1}",
        old="next_windows = batch.next_windows\n",
        new="next_windows = batch.windows\n",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M84",
        "target uses the online critics instead of the target critics",
        old=("learner.qf1_target(", "learner.qf2_target("),
        new=("learner.qf1(", "learner.qf2("),
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M85",
        "critic loss trains Q1 only",
        old="qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(",
        new="qf_loss = F.mse_loss(qf1_values, target_q) + 0 * F.mse_loss(",
        tests=(TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M86",
        "smoothing noise scaled by noise_clip instead of policy_noise",
        old="torch.randn_like(batch.actions) * args.policy_noise",
        new="torch.randn_like(batch.actions) * args.noise_clip",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M87",
        "the target actor reads w_t instead of w_{t+1} (both stages: the accelerator's and the transformer's)",
        old="next_actions = (policy_target(batch.next_windows) + noise)",
        new="next_actions = (policy_target(batch.windows) + noise)",
        tests=(
            TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M88",
        "LSTM: the actor reads w_{t+1} in its update",
        old="        actions = policy(batch.windows)\n",
        new="        actions = policy(batch.next_windows)\n",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M90",
        "the online actor computes the target action (both stages)",
        old='for part in ("", "_target", "_optimizer"))',
        new='for part in ("", "", "_optimizer"))',
        tests=(TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M91",
        "actor loss descends Q1 (sign flipped)",
        old="    actor_loss = -learner.qf1",
        new="    actor_loss = +learner.qf1",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M92",
        "MLP: actor loss through Q2",
        old="actor_loss = -learner.qf1(batch.windows, policy(batch.windows)).mean()",
        new="actor_loss = -learner.qf2(batch.windows, policy(batch.windows)).mean()",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M93",
        "LSTM: actor loss through Q2",
        old="critic_features = learner.qf1.features(batch.windows)\n"
        "        actor_loss = -learner.qf1.value(critic_features, actions).mean()",
        new="critic_features = learner.qf2.features(batch.windows)\n"
        "        actor_loss = -learner.qf2.value(critic_features, actions).mean()",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M94",
        "MLP: the actor loss's critic reads o_{t+1}",
        old="actor_loss = -learner.qf1(batch.windows, policy(batch.windows)).mean()",
        new="actor_loss = -learner.qf1(batch.next_windows, policy(batch.windows)).mean()",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M95",
        "LSTM: actor loss's critic reads w_{t+1}",
        old="critic_features = learner.qf1.features(batch.windows)",
        new="critic_features = learner.qf1.features(batch.next_windows)",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M96",
        "actor update also steps the critics",
        old="        policy.eval()\n",
        new="        learner.q_optimizer.step()\n        policy.eval()\n",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M97",
        "MLP: the actor reads o_{t+1} in its update",
        old="actor_loss = -learner.qf1(batch.windows, policy(batch.windows)).mean()",
        new="actor_loss = -learner.qf1(batch.windows, policy(batch.next_windows)).mean()",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M98",
        "BC loss is L1 instead of MSE",
        old="bc_loss = F.mse_loss(transformer(w), y)",
        new="bc_loss = (transformer(w) - y).abs().mean()",
        tests=(TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M99",
        "BC minibatches in buffer order, not shuffled",
        old="order = torch.randperm(trajectories.size, device=labels.device)",
        new="order = torch.arange(trajectories.size, device=labels.device)",
        tests=(TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M100",
        "BC target transformer moved by 1 - tau",
        old='soft_update(learner, ("transformer",), args.tau)  # Alg. 3, line 5\n',
        new="soft_update(learner.transformer_target_params, learner.transformer_params, 1 - args.tau)  # Alg. 3, line 5\n",
        tests=(
            TD3_UPDATES + "test_bc_step_moves_the_target_transformer_by_tau",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M101",
        "BC step does not update the target transformer",
        old='soft_update(learner, ("transformer",), args.tau)  # Alg. 3, line 5\n',
        new="pass  # Alg. 3, line 5\n",
        tests=(
            TD3_UPDATES + "test_bc_step_moves_the_target_transformer_by_tau",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M102",
        "BC trains in eval mode (no dropout)",
        old="    transformer.train()\n    losses, ascent_losses = [], []",
        new="    losses, ascent_losses = [], []",
        tests=(TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M103",
        "ascent through Q2",
        old="ascent_loss = -learner.qf1",
        new="ascent_loss = -learner.qf2",
        tests=(
            TD3_UPDATES + "test_ascent_loss_is_minus_q1_of_the_transformer_action",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M104",
        "ascent descends Q1 (sign flipped)",
        old="ascent_loss = -learner.qf1",
        new="ascent_loss = +learner.qf1",
        tests=(
            TD3_UPDATES + "test_ascent_loss_is_minus_q1_of_the_transformer_action",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M105",
        "no soft update of the target transformer after the ascent step",
        old='learner.ascent_optimizer))\n                soft_update(learner, ("transformer",), args.tau)\n',
        new="learner.ascent_optimizer))\n",
        tests=(
            TD3_UPDATES + "test_bc_step_moves_the_target_transformer_by_tau",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M106",
        "transformer ignores the newest slots (embeds the oldest observation only)",
        old="self.embed(windows) + self.pos_embed",
        new="self.embed(windows[:, :1]) + self.pos_embed",
        tests=(
            TD3_UPDATES + "test_sequence_networks_read_the_newest_and_the_oldest_slot",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M107",
        "transformer ignores the oldest slots (embeds the newest observation only)",
        old="self.embed(windows) + self.pos_embed",
        new="self.embed(windows[:, -1:]) + self.pos_embed",
        tests=(
            TD3_UPDATES + "test_sequence_networks_read_the_newest_and_the_oldest_slot",
            TD3_UPDATES + "test_critic_target_reads_the_next_window_built_by_hand",
        ),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M108",
        "LSTM actor reads the output at the oldest step",
        old="return torch.tanh(self.head(self.lstm(windows)[0][:, -1]))",
        new="return torch.tanh(self.head(self.lstm(windows)[0][:, 0]))",
        tests=(TD3_UPDATES + "test_sequence_networks_read_the_newest_and_the_oldest_slot",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M109",
        "LSTM critic encodes the newest observation only",
        old="return self.lstm(windows)[0][:, -1]",
        new="return self.lstm(windows[:, -1:])[0][:, -1]",
        tests=(TD3_UPDATES + "test_sequence_networks_read_the_newest_and_the_oldest_slot",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M110",
        "LSTM critic step not clipped",
        old='    qf_loss = gradient_step(learner, "qf_loss", qf_loss, learner.q_optimizer, args.max_grad_norm)\n',
        new='    qf_loss = gradient_step(learner, "qf_loss", qf_loss, learner.q_optimizer)\n',
        tests=(TD3_UPDATES + "test_critic_update_matches_clipped_double_q_by_hand",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M111",
        "LSTM actor step not clipped",
        old='gradient_step(learner, "actor_loss", actor_loss, optimizer, args.max_grad_norm)',
        new='gradient_step(learner, "actor_loss", actor_loss, optimizer)',
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M112",
        "ascent critic reads the window's oldest observation (MLP)",
        old="ascent_loss = -learner.qf1(w, transformer(w)).mean()",
        new="ascent_loss = -learner.qf1(w[:, :1], transformer(w)).mean()",
        tests=(
            TD3_UPDATES + "test_ascent_loss_is_minus_q1_of_the_transformer_action",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M113",
        "BC pairs each window with another sample's label (the minibatch's labels reversed)",
        old="w, y = windows[idx], labels[idx]",
        new="w, y = windows[idx], labels[idx.flip(0)]",
        tests=(TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp"),
    ),
    Mutation(
        "M114",
        "LSTM ascent: the critic encodes only the newest observation of w",
        old="critic_features = learner.qf1.features(w)",
        new="critic_features = learner.qf1.features(w[:, -1:])",
        tests=(
            TD3_UPDATES + "test_ascent_loss_is_minus_q1_of_the_transformer_action",
            TD3_UPDATES + "test_bc_round_matches_plain_bc_steps",
        ),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M115",
        "LSTM actor update: the critic encodes only o_t of w_t",
        old="critic_features = learner.qf1.features(batch.windows)",
        new="critic_features = learner.qf1.features(batch.windows[:, -1:])",
        tests=(TD3_UPDATES + "test_actor_update_ascends_q1_and_changes_only_the_actor",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    # Each SAC update against a plain computation (tests/test_updates_sac.py).
    Mutation(
        "M116",
        "log pi without the tanh correction",
        old="    log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi) - torch.log(1 - action.pow(2) + 1e-6)\n",
        new="    log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)\n",
        tests=(
            SAC_UPDATES + "test_sample_action_is_tanh_of_a_reparameterised_normal_with_the_tanh_correction",
            SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",
        ),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M117",
        "log-std hard-clamped instead of tanh rescaling",
        old="    return mean, log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(log_std) + 1)\n",
        new="    return mean, log_std.clamp(log_std_min, log_std_max)\n",
        tests=(SAC_UPDATES + "test_gaussian_head_soft_clamps_the_log_std_into_its_bounds",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M118",
        "critic target without the entropy term",
        old="        next_q = next_q - learner.temperature() * next_log_pi\n",
        new="",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M119",
        "critic target adds the entropy term with the wrong sign",
        old="        next_q = next_q - learner.temperature() * next_log_pi\n",
        new="        next_q = next_q + learner.temperature() * next_log_pi\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M120",
        "critic target weighs log pi by log_alpha, not alpha",
        old="        next_q = next_q - learner.temperature() * next_log_pi\n",
        new="        next_q = next_q - learner.temperature.log_alpha * next_log_pi\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M121",
        "critic target takes Q1' instead of min(Q1', Q2')",
        old="        next_q = torch.min(learner.qf1_target(next_windows, next_actions), learner.qf2_target(next_windows, next_actions))\n",
        new="        next_q = learner.qf1_target(next_windows, next_actions)\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M122",
        "critic target takes Q1' instead of min(Q1', Q2')",
        old="        next_q = torch.min(learner.qf1_target(next_encoded, next_actions), learner.qf2_target(next_encoded, next_actions))\n",
        new="        next_q = learner.qf1_target(next_encoded, next_actions)\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M123",
        "critic target bootstraps through terminal states",
        old="        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q  # truncated episodes bootstrap\n",
        new="        target_q = batch.rewards + args.gamma * next_q\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M124",
        "critic target with the online critics",
        old="        next_q = torch.min(learner.qf1_target(next_windows, next_actions), learner.qf2_target(next_windows, next_actions))\n",
        new="        next_q = torch.min(learner.qf1(next_windows, next_actions), learner.qf2(next_windows, next_actions))\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M125",
        "critic target's Q' at o_t instead of o_{t+1}",
        old="        next_windows = batch.next_windows\n",
        new="        next_windows = batch.windows\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M126",
        "critic target encodes o_t instead of o_{t+1}",
        old="        next_encoded = learner.encode(batch.next_obs)\n",
        new="        next_encoded = learner.encode(batch.obs)\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M127",
        "the target's a' sampled at w_t instead of w_{t+1} (both stages)",
        old="next_actions, next_log_pi = sample_action(*policy(batch.next_windows))",
        new="next_actions, next_log_pi = sample_action(*policy(batch.windows))",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M129",
        "stage 2 critic target samples a' on w_t",
        old="next_output = policy(batch.next_windows, next_frames)",
        new="next_output = policy(batch.windows, next_frames)",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M130",
        "critic loss MSE(Q1, y) only",
        old="    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(batch.windows, batch.actions), target_q)\n",
        new="    qf_loss = F.mse_loss(qf1_values, target_q)\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M131",
        "critic loss MSE(Q1, y) only",
        old="    qf_loss = F.mse_loss(qf1_values, target_q) + F.mse_loss(learner.qf2(encoded, batch.actions), target_q)\n",
        new="    qf_loss = F.mse_loss(qf1_values, target_q)\n",
        tests=(SAC_UPDATES + "test_critic_update_matches_the_plain_soft_target_loss_gradients_and_step",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M132",
        "actor loss does not detach alpha",
        old="    return (learner.temperature().detach() * log_pi - q).mean(), log_pi\n",
        new="    return (learner.temperature() * log_pi - q).mean(), log_pi\n",
        tests=(SAC_UPDATES + "test_actor_loss_holds_alpha_fixed_and_returns_log_pi_of_its_sample",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M133",
        "actor loss with -alpha log pi",
        old="    return (learner.temperature().detach() * log_pi - q).mean(), log_pi\n",
        new="    return (-learner.temperature().detach() * log_pi - q).mean(), log_pi\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M134",
        "actor loss with Q1 instead of min(Q1, Q2)",
        old="    q = torch.min(learner.qf1(windows, actions), learner.qf2(windows, actions))\n",
        new="    q = learner.qf1(windows, actions)\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M135",
        "actor loss with Q1 instead of min(Q1, Q2)",
        old="    q = torch.min(learner.qf1(encoded, actions), learner.qf2(encoded, actions))\n",
        new="    q = learner.qf1(encoded, actions)\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M136",
        "temperature loss with the wrong sign",
        old="    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()\n",
        new="    alpha_loss = (learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M137",
        "temperature loss on log_alpha instead of alpha (gradient off by alpha)",
        old="    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()\n",
        new="    alpha_loss = (-learner.temperature.log_alpha * (log_pi.detach() + learner.target_entropy)).mean()\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M138",
        "temperature step draws a second sample",
        old="    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()\n",
        new="    log_pi = sample_action(*actor(actor_input))[1]\n    alpha_loss = (-learner.temperature() * (log_pi.detach() + learner.target_entropy)).mean()\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M139",
        "BC loss drops the log-std term",
        old="    return F.mse_loss(output[0], label_mean) + F.mse_loss(output[1], label_log_std)\n",
        new="    return F.mse_loss(output[0], label_mean)\n",
        tests=(SAC_UPDATES + "test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M140",
        "BC loss on tanh of the mean",
        old="    return F.mse_loss(output[0], label_mean) + F.mse_loss(output[1], label_log_std)\n",
        new="    return F.mse_loss(torch.tanh(output[0]), label_mean) + F.mse_loss(output[1], label_log_std)\n",
        tests=(SAC_UPDATES + "test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M141",
        "BC minibatches in T's order, not the randperm's",
        old="            idx = order[first : first + args.bc_batch_size]\n",
        new="            idx = torch.arange(first, min(first + args.bc_batch_size, trajectories.size))\n",
        tests=(SAC_UPDATES + "test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M142",
        "BC skips the partial last minibatch",
        old="        for first in range(0, trajectories.size, args.bc_batch_size):\n",
        new="        for first in range(0, trajectories.size - args.bc_batch_size + 1, args.bc_batch_size):\n",
        tests=(SAC_UPDATES + "test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M143",
        "the transformer shares the accelerator's CNN encoder, so BC moves it",
        old="        self.transformer = TransformerActor(obs_dim, 2 * act_dim, *config, args.camera_size, args.cnn_features).to(device)\n",
        new="        self.transformer = TransformerActor(obs_dim, 2 * act_dim, *config, args.camera_size, args.cnn_features).to(device)\n"
        "        self.transformer.frame_encoder = self.encoder\n",
        tests=(SAC_UPDATES + "test_bc_round_takes_the_plain_gaussian_bc_steps_in_randperm_order",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M144",
        "the actor loss's critics read the window's oldest observation (the update and the ascent)",
        old="    q = torch.min(learner.qf1(windows, actions), learner.qf2(windows, actions))\n",
        new="    q = torch.min(learner.qf1(windows[:, :1], actions), learner.qf2(windows[:, :1], actions))\n",
        tests=(SAC_UPDATES + "test_bc_round_ascent_step_is_the_plain_sac_actor_loss_on_the_windows_last_observation",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M146",
        "transformer reads only the newest observation",
        old="self.embed(windows) + self.pos_embed",
        new="self.embed(windows[:, -1:].expand_as(windows)) + self.pos_embed",
        tests=(SAC_UPDATES + "test_transformer_output_depends_on_the_newest_and_the_oldest_slot",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M147",
        "transformer drops the newest observation (window shifted)",
        old="self.embed(windows) + self.pos_embed",
        new="self.embed(torch.cat([windows[:, :1], windows[:, :-1]], 1)) + self.pos_embed",
        tests=(SAC_UPDATES + "test_transformer_output_depends_on_the_newest_and_the_oldest_slot",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M148",
        "transformer embeds only the newest frame",
        old="        frames = self.embed_frames(windows.rgb) if frames is None else frames",
        new="        frames = self.embed_frames(windows.rgb[:, -1:].expand_as(windows.rgb)) if frames is None else frames",
        tests=(SAC_UPDATES + "test_transformer_output_depends_on_the_newest_and_the_oldest_slot",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M149",
        "transformer reads only the newest state",
        old="        x = self.embed(torch.cat([frames, windows.state], 2)) + self.pos_embed\n",
        new="        x = self.embed(torch.cat([frames, windows.state[:, -1:].expand_as(windows.state)], 2)) + self.pos_embed\n",
        tests=(SAC_UPDATES + "test_transformer_output_depends_on_the_newest_and_the_oldest_slot",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M150",
        "transformer drops the newest frame (frames shifted)",
        old="        x = self.embed(torch.cat([frames, windows.state], 2)) + self.pos_embed\n",
        new="        frames = torch.cat([frames[:, :1], frames[:, :-1]], 1)\n        x = self.embed(torch.cat([frames, windows.state], 2)) + self.pos_embed\n",
        tests=(SAC_UPDATES + "test_transformer_output_depends_on_the_newest_and_the_oldest_slot",),
        scripts=("sac_accel_rgb",),
    ),
    Mutation(
        "M151",
        "the actor step on w_{t+1} instead of w_t",
        old="actor_loss, log_pi = sac_actor_loss(learner, policy, batch.windows)",
        new="actor_loss, log_pi = sac_actor_loss(learner, policy, batch.next_windows)",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M152",
        "target entropy +|A|",
        old="        self.temperature, self.target_entropy = Temperature().to(device), -float(act_dim)\n",
        new="        self.temperature, self.target_entropy = Temperature().to(device), float(act_dim)\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M153",
        "the accelerator actor's optimizer also steps the critics",
        old="        self.actor_optimizer = adam(self.actor.parameters(), args.learning_rate)\n",
        new="        self.actor_optimizer = adam([*self.actor.parameters(), *self.qf1.parameters(), *self.qf2.parameters()], args.learning_rate)\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M154",
        "stage 2's transformer optimizer also steps the critics",
        old="        self.transformer_optimizer = adam(self.transformer.parameters(), actor_lr)\n",
        new="        self.transformer_optimizer = adam([*self.transformer.parameters(), *self.qf1.parameters(), *self.qf2.parameters()], actor_lr)\n",
        tests=(SAC_UPDATES + "test_actor_update_matches_the_plain_actor_and_temperature_losses",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M155",
        "the sampled action is not reparameterised (no gradient through it)",
        old="    action = torch.tanh(mean + log_std.exp() * eps)\n",
        new="    action = torch.tanh(mean + log_std.exp() * eps).detach()\n",
        tests=(SAC_UPDATES + "test_sample_action_is_tanh_of_a_reparameterised_normal_with_the_tanh_correction",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    # The RGB script's own versions of the generic end-to-end checks (tests/test_rgb.py).
    Mutation(
        "M156",
        "the RGB critic target bootstraps through terminal states",
        old="        target_q = batch.rewards + args.gamma * (1 - batch.terminations) * next_q",
        new="        target_q = batch.rewards + args.gamma * next_q",
        tests=(RGB + "test_critic_target_bootstraps_from_o_t1_and_stops_only_at_terminal_states",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M157",
        "the RGB critic target reads o_t instead of o_{t+1}",
        old="        next_encoded = learner.encode(batch.next_obs)",
        new="        next_encoded = learner.encode(batch.obs)",
        tests=(RGB + "test_critic_target_bootstraps_from_o_t1_and_stops_only_at_terminal_states",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M158",
        "RGB BC rounds never step the transformer",
        old="bc_loss_of(output(w), y), learner.transformer_optimizer))",
        new="bc_loss_of(output(w), y), torch.optim.SGD(transformer.parameters(), lr=0.0)))",
        tests=(RGB + "test_bc_rounds_reduce_the_loss_on_fixed_frame_windows",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M159",
        "RGB soft updates move the critic targets by 2 tau",
        old="online, tau)\n",
        new="online, 2 * tau)\n",
        tests=(RGB + "test_every_critic_target_moves_by_tau_per_update_in_the_rgb_run",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M160",
        "RGB: the critic targets never soft-updated",
        old='    soft_update(learner, ("qf1", "qf2"), args.tau)\n    return stats',
        new="    return stats",
        tests=(RGB + "test_every_critic_target_moves_by_tau_per_update_in_the_rgb_run",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M161",
        "an RGB resume does not restore the torch RNG",
        old='        torch.set_rng_state(checkpoint["rng"]["torch"])',
        new="        pass",
        tests=(RGB + "test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M162",
        "an RGB resume ignores the saved replay buffer",
        old="    return load_buffer(rb, saved)\n",
        new="    return rb\n",
        tests=(RGB + "test_sigterm_saves_and_the_printed_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M163",
        "the RGB from-scratch baseline allocates a stage-1 buffer",
        old="        rb = None if run.stage1_done else replay_buffer(args.buffer_size)\n",
        new="        rb = replay_buffer(args.buffer_size)\n",
        tests=(RGB + "test_transformer_from_scratch_allocates_only_the_stage2_buffer",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M164",
        "the RGB from-scratch transformer trains at stage2_actor_lr",
        old="    learner.start_stage2(lr := actor_lr_in_stage2(args, from_scratch=run.global_step == 0))\n",
        new="    learner.start_stage2(lr := actor_lr_in_stage2(args, from_scratch=False))\n",
        tests=(RGB + "test_transformer_from_scratch_allocates_only_the_stage2_buffer",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M165",
        "RGB stage 2 from a stage-1 checkpoint allocates an empty stage-1-size buffer instead of reading the carry",
        old='        return load_buffer(replay_buffer(saved["capacity"]), saved) if args.carry else None\n',
        new='        return replay_buffer(saved["capacity"]) if args.carry else None\n',
        tests=(RGB + "test_stage2_from_a_mid_episode_stage1_checkpoint_pairs_no_frame_with_another_episode",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M166",
        "RGB T is labelled with the executed (sampled) action, not the accelerator's pre-tanh mean",
        old="trajectories.add(rollout.window.windows, torch.cat([mean, log_std], 1))",
        new="trajectories.add(rollout.window.windows, torch.cat([actions, log_std], 1))",
        tests=(RGB + "test_pushed_windows_are_the_rollouts_own_labelled_by_the_accelerator",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M167",
        "RGB write_checkpoint saves a poisoned state",
        old="    learner.monitor.check()  # never save a poisoned state\n",
        new="    pass  # never save a poisoned state\n",
        tests=(RGB + "test_non_finite_loss_stops_the_rgb_run_without_saving_the_poisoned_state",),
        scripts=RGB_ONLY,
    ),
    # The shared-blocks check (tests/test_shared_blocks.py).
    Mutation(
        "M168",
        "a copy of a shared block neither marked shared nor marked as the script's own",
        old="# own version: observations as Obs (frames never visit the host), ManiSkill only\n",
        new="",
        tests=(SHARED + "test_a_copy_of_a_shared_block_is_marked_shared_or_says_why_it_is_its_own",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M169",
        "a block marked shared in the two SAC scripts drifts in one of them",
        old="    return mean, log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(log_std) + 1)\n",
        new="    return mean, log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(log_std) + 1.0)\n",
        tests=(SHARED + "test_shared_blocks_are_identical_in_every_script",),
        scripts=("sac_accel_state",),
    ),
    Mutation(
        "M172",
        "RGB stage 2: the critic target's w_{t+1} frames are w_t's (the shared embedding shifted the wrong way)",
        old="next_frames = torch.cat([frames[:, 1:], policy.embed_frames(batch.next_obs.rgb)[:, None]], 1)",
        new="next_frames = torch.cat([frames[:, :-1], policy.embed_frames(batch.next_obs.rgb)[:, None]], 1)",
        tests=(RGB + "test_each_distinct_frame_runs_the_transformers_cnn_once_per_gradient_step",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M173",
        "RGB BC embeds every slot of every window (no frame shared between windows)",
        old="    return transformer.embed_frames(unique.view(-1, *frames.shape[1:]))[inverse].view(*rgb.shape[:2], -1)",
        new="    return transformer.embed_frames(rgb)",
        tests=(RGB + "test_distinct_frames_go_through_the_cnn_once_however_often_the_windows_hold_them",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M175",
        "TD3: the transformer and its target are built in train mode (the from-scratch baseline acts with dropout)",
        old="(TransformerActor(*transformer).to(device).eval() for _ in range(2))",
        new="(TransformerActor(*transformer).to(device) for _ in range(2))",
        tests=(HANDOVER + "test_the_transformer_and_its_target_are_built_in_eval_mode",),
        scripts=TD3_ONLY,
    ),
    Mutation(
        "M176",
        "SAC: the transformer is built in train mode (the from-scratch baseline acts and samples with dropout)",
        old="        self.transformer.eval()  # dropout only inside updates: it acts (and samples the next actions) in eval mode\n",
        new="",
        tests=(HANDOVER + "test_the_transformer_and_its_target_are_built_in_eval_mode",),
        scripts=("sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M170",
        "a shared definition loses its marker in one script (an unmarked copy that could drift unseen)",
        old="def hand_over(args, learner, stage1_rb, run, log, replay_buffer, reason):  # shared\n",
        new="def hand_over(args, learner, stage1_rb, run, log, replay_buffer, reason):\n",
        tests=(SHARED + "test_a_copy_of_a_shared_block_is_marked_shared_or_says_why_it_is_its_own",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M171",
        "a shared marker on a method, where the shared-blocks check never looks",
        old="    def advance(self, next_obs, done: torch.Tensor) -> None:  # next_obs: o_{t+1} as the envs return it\n",
        new="    def advance(self, next_obs, done: torch.Tensor) -> None:  # next_obs: o_{t+1} as the envs return it  # shared\n",
        tests=(SHARED + "test_every_marker_ends_the_line_of_a_top_level_definition",),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M180",
        "a resume resets the MuJoCo simulator instead of restoring its saved state",
        old='            mj.mj_setState(env.model, env.data, state["sim"].numpy(), mj.mjtState.mjSTATE_INTEGRATION)\n',
        new="            pass\n",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
        scripts=("td3_accel_mlp",),
    ),
    Mutation(
        "M181",
        "a resume keeps a classic-control env's reset state instead of the saved one",
        old='            env.state = state["sim"].numpy().copy()\n',
        new="            pass\n",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M182",
        "a resume does not restore the envs' RNG (the next resets differ)",
        old='        env.np_random.bit_generator.state = state["rng"]\n',
        new="",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M183",
        "a resume restarts the time limit's step count (episodes run longer)",
        old="            limit._elapsed_steps = elapsed\n",
        new="            pass\n",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M184",
        "a resume loses T's windows since the last BC round",
        old='    trajectories.windows[:n], trajectories.labels[:n] = saved["bc_windows"], saved["bc_labels"]\n',
        new="    trajectories.size = 0\n",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M185",
        "a resume forgets the returns of the episodes in flight",
        old='    envs.returns, envs.lengths = saved["returns"].numpy().copy(), saved["lengths"].numpy().copy()\n',
        new="",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M186",
        "a resume keeps the reset window instead of the saved w_t",
        old='    rollout.obs, rollout.window.windows = to(saved["obs"]), to(saved["windows"])\n',
        new='    rollout.obs = to(saved["obs"])\n',
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M187",
        "the switch evaluation of a stage1.pt start advances the evaluation seeds",
        old="                run_evaluation(args, learner, eval_envs, run, log, stage1=False, again=run.eval_count - 1)\n",
        new="                run_evaluation(args, learner, eval_envs, run, log, stage1=False)\n",
        tests=(RESUME + "test_stage2_started_from_stage1_pt_repeats_the_run_left_alone",),
    ),
    Mutation(
        "M188",
        "a checkpoint is loaded without its CRC-32 check",
        old="            damaged = archive.testzip()\n",
        new="            damaged = None\n",
        tests=(RESUME + "test_a_damaged_empty_or_truncated_checkpoint_is_refused_in_one_line",),
    ),
    Mutation(
        "M189",
        "a failed checkpoint write leaves its .tmp behind",
        old="            os.remove(tmp)\n",
        new="            pass\n",
        tests=(RESUME + "test_a_full_disk_gives_one_line_leaves_no_tmp_and_keeps_the_earlier_checkpoint",),
    ),
    Mutation(
        "M190",
        "a failed checkpoint write ends in a traceback",
        old='    except CheckpointError as e:\n        stop(f"error: {e}", 1)\n',
        new="",
        tests=(RESUME + "test_a_full_disk_gives_one_line_leaves_no_tmp_and_keeps_the_earlier_checkpoint",),
    ),
    Mutation(
        "M191",
        "a resumed run keeps the loaded checkpoint (a second copy of the buffer) for the whole run",
        old="        setup.checkpoint = None  # restored: its buffer copy is freed\n",
        new="",
        tests=(RESUME + "test_a_resume_frees_the_loaded_checkpoint_once_restored",),
    ),
    Mutation(
        "M192",
        "a checkpoint saves the whole preallocated buffer, not its filled slots",
        old="    filled = {k: v[: rb.size].clone() if rb.size < len(v := getattr(rb, k)) else v for k in rb.KEYS}\n",
        new="    filled = {k: getattr(rb, k) for k in rb.KEYS}\n",
        tests=(RESUME + "test_resume_restores_networks_optimizers_rng_buffer_and_run_length",),
    ),
    Mutation(
        "M193",
        "the printed resume command names the script without the path it was started by",
        old='    return f"python {shlex.quote(os.path.relpath(__file__))} --checkpoint {shlex.quote(path)}"\n',
        new='    return f"python {SCRIPT_NAME}.py --checkpoint {shlex.quote(path)}"\n',
        tests=(RESUME + "test_sigterm_saves_and_the_printed_command_continues_the_same_run",),
    ),
    Mutation(
        "M194",
        "final.pt is written beside latest.pt (two full buffers on disk)",
        old='        if os.path.basename(path) == "final.pt":',
        new="        if False:",
        tests=(RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",),
    ),
    Mutation(
        "M195",
        "the RGB buffer takes staggered episode ends (a final row for envs that did not end)",
        old='            raise RuntimeError(f"{ended} of {self.num_envs} envs ended an episode: the RGB buffer needs them to end together")\n',
        new="            pass\n",
        tests=(RGB + "test_envs_that_end_their_episodes_at_different_steps_are_refused",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M196",
        "a carry of less than one row leaves the RGB stage-2 buffer open (zero rows become transitions)",
        old="source.open and count > 0  # none: no step awaits",
        new="source.open  # none: no step awaits",
        tests=(RGB + "test_a_carry_smaller_than_one_row_leaves_the_stage2_buffer_empty_and_nothing_sampleable",),
        scripts=RGB_ONLY,
    ),
    Mutation(
        "M197",
        "the last-token encoder repeats a post-LN layer as if it were pre-LN (no fallback to the full encoder)",
        old="    if not (top.norm_first and type(top) is nn.TransformerEncoderLayer):\n",
        new="    if False:\n",
        tests=(BUFFERS + "test_encode_last_token_equals_the_full_encoder_at_the_last_token",),
    ),
    Mutation(
        "M198",
        "an accelerator-alone run (--stage2-steps 0) that trained the transformer writes no stage1.pt to start stage 2 from",
        old="            if args.stage2_steps > 0 or args.bc_epochs > 0:  # with --stage2-steps 0",
        new="            if args.stage2_steps > 0:  # with --stage2-steps 0",
        tests=(E2E + "test_accelerator_alone_baseline",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp", "sac_accel_state"),  # the RGB copy of train is the same code
    ),
    Mutation(
        "M199",
        "a run without BC writes a stage1.pt whose transformer never trained",
        old="            if args.stage2_steps > 0 or args.bc_epochs > 0:  # with --stage2-steps 0",
        new="            if True:  # with --stage2-steps 0",
        tests=(E2E + "test_accelerator_alone_without_bc_never_evaluates_the_untrained_transformer",),
        scripts=("td3_accel_mlp", "td3_accel_lstm_pomdp", "sac_accel_state"),  # the RGB copy of train is the same code
    ),
    Mutation(
        "M200",
        "--help no longer says which defaults ManiSkill ids get (the generated FAMILY_DEFAULTS sentence dropped)",
        old='Args.__doc__ += " Where the default depends on the env family and the device: " + " ".join(',
        new='Args.__doc__ += "" and " ".join(',
        tests=(CLI + "test_help_describes_the_run",),
        scripts=("td3_accel_mlp", "sac_accel_state", "sac_accel_rgb"),
    ),
    Mutation(
        "M201",
        "the fused Adam drifts in one script (a module-level shared statement no definition marks)",
        old="adam = functools.partial(torch.optim.Adam, fused=True)",
        new="adam = functools.partial(torch.optim.Adam, fused=False)",
        tests=(SHARED + "test_shared_lines_outside_shared_definitions_are_the_same_words",),
        scripts=("td3_accel_lstm_pomdp",),
    ),
    Mutation(
        "M202",
        "exact resume trusts any env with a numpy `state` (a custom env's own counters would be lost)",
        old="    return (env, limits, mj if mujoco_env else None) if readable and gymnasium_own else None",
        new="    return (env, limits, mj if mujoco_env else None) if readable else None",
        tests=(RESUME + "test_episodes_in_flight_are_saved_only_where_the_whole_env_state_can_be_read",),
    ),
    Mutation(
        "M203",
        "exact resume reads through any wrapper (a custom wrapper's own state would be lost)",
        old="        if not isinstance(env, gym.wrappers.TimeLimit) and type(env) not in stateless:",
        new="        if False:",
        tests=(RESUME + "test_episodes_in_flight_are_saved_only_where_the_whole_env_state_can_be_read",),
    ),
    Mutation(
        "M204",
        "a stage-2 checkpoint is restored into a stage-1 learner (the transformer keeps BC's Adam and learning rate)",
        old="    if run.stage == 2:\n        learner.start_stage2(actor_lr_in_stage2(args, from_scratch=run.switch_step == 0))\n",
        new="",
        tests=(
            RESUME + "test_stage2_resume_takes_a_new_actor_lr",
            RESUME + "test_a_run_stopped_twice_mid_episode_and_resumed_is_the_same_run_bit_for_bit",
        ),
    ),
]


# ---------------------------------------------------------------------------------------
# Copies, edits and pytest runs
# ---------------------------------------------------------------------------------------
def project_files() -> list[str]:
    """The repository's files as the tests see them: tracked ones and untracked ones git does not ignore."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO, capture_output=True, check=True
        ).stdout.decode()
        paths = sorted({p for p in out.split("\0") if p})
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: the parts the tests need
        paths = [
            os.path.relpath(os.path.join(root, name), REPO)
            for top in ("tests", "benchmarks")
            for root, _, names in os.walk(os.path.join(REPO, top))
            for name in names
            if "__pycache__" not in root
        ]
        paths += [n for n in os.listdir(REPO) if n.endswith(".py") or n in ("pyproject.toml", "pytest.ini")]
    return [p for p in paths if os.path.isfile(os.path.join(REPO, p))]  # a tracked file may be deleted in the tree


def snapshot(dest: str) -> None:
    """One copy of the working tree at the start: every mutation (and the baseline) sees the same code, even if
    someone edits the scripts while the check runs."""
    for path in project_files():
        target = os.path.join(dest, path)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        shutil.copy2(os.path.join(REPO, path), target)


def apply(mutation: Mutation, source: str) -> tuple[str | None, str | None]:
    """(mutated source, None), or (None, why the mutation cannot be applied)."""
    for old, new in mutation.edits():
        count = source.count(old)
        if count != 1:
            first = old.strip().splitlines()[0]
            return None, f"ERROR pattern found {count} times, must be once: {first[:70]!r}"
        source = source.replace(old, new)
    try:
        compile(source, "<mutated>", "exec")
    except SyntaxError as e:
        return None, f"ERROR the mutated script does not compile: {e}"
    return source, None


def pytest_args(tests: tuple[str, ...], other_scripts: tuple[str, ...] = ()) -> list[str]:
    """Node ids, or -k expressions run on the whole suite; without the runs on `other_scripts` (the shared
    tests take the script as a parameter, so its name is in their ids). A test of one script's own file
    (tests/test_sac.py) names no script in its id and stays selected."""
    node_ids = [t for t in tests if not t.startswith("-k ")]
    expressions = [t[3:] for t in tests if t.startswith("-k ")]
    if node_ids and expressions:
        raise ValueError(f"mix of node ids and -k expressions: {tests} (a -k would filter the node ids)")
    keyword = " or ".join(f"({e})" for e in expressions)
    if other_scripts:
        others = "not (" + " or ".join(other_scripts) + ")"
        keyword = f"({keyword}) and {others}" if keyword else others
    return (node_ids or ["tests"]) + (["-k", keyword] if keyword else [])


@dataclass
class PytestResult:
    code: int | None  # None: timed out
    seconds: float
    output: str


def run_pytest(
    workdir: str,
    tests: tuple[str, ...],
    timeout: float,
    other_scripts: tuple[str, ...] = (),
    stop_at_first_failure: bool = True,
) -> PytestResult:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("ACCEL_REQUIRE_MANISKILL", None)  # ManiSkill tests may skip here; none is relied on
    # The copy's modules first, whatever else PYTHONPATH holds (conftest also puts its repo first).
    env["PYTHONPATH"] = os.pathsep.join(p for p in (workdir, os.environ.get("PYTHONPATH")) if p)
    first_failure = ["-x"] if stop_at_first_failure else []
    cmd = [sys.executable, "-m", "pytest", *first_failure, "-q", "-p", "no:cacheprovider", *pytest_args(tests, other_scripts)]
    start = time.time()
    # A session of its own: on a timeout the whole group goes, with the runs some tests start as subprocesses.
    proc = subprocess.Popen(
        cmd, cwd=workdir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    RUNNING.add(proc)
    try:
        output, _ = proc.communicate(timeout=timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        output, _ = proc.communicate()
        code = None
    finally:
        RUNNING.discard(proc)
    return PytestResult(code, time.time() - start, output)


def stop_running() -> None:
    """Ctrl-C reaches only this process: the pytest runs sit in sessions of their own."""
    for proc in list(RUNNING):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def short(node_id: str) -> str:
    return node_id.split("::")[-1]


def failed_tests(output: str) -> list[str]:
    """The tests pytest's short summary names as FAILED or ERROR, without their parameters."""
    names = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, re.MULTILINE)
    return list(dict.fromkeys(short(n).split("[")[0] for n in names))


def summary_line(output: str) -> str:
    """pytest's last line ("3 passed in 9.1s"), without the '=' rule."""
    lines = [line.strip("= ") for line in output.strip().splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def tail(output: str, n: int | None) -> str:
    """The last n lines of pytest's output (all with None), indented under the mutation's line."""
    lines = output.rstrip().splitlines()
    return "\n".join("        " + line for line in (lines if n is None else lines[-n:]))


@dataclass
class Outcome:
    verdict: str  # caught, survived, error
    detail: str
    seconds: float = 0.0
    output: str = ""


def check(mutation: Mutation, script: str, template: str, timeout: float, scripts: list[str]) -> Outcome:
    path = os.path.join(template, f"{script}.py")
    with open(path) as f:
        mutated, problem = apply(mutation, f.read())
    if problem:
        return Outcome("error", problem)
    with tempfile.TemporaryDirectory(prefix=f"mutation-{mutation.id}-") as workdir:
        shutil.copytree(template, workdir, dirs_exist_ok=True)
        with open(os.path.join(workdir, f"{script}.py"), "w") as f:
            f.write(mutated)
        # The other scripts are unmutated: their runs of the same tests would only pass, and cost time.
        result = run_pytest(workdir, mutation.tests, timeout, tuple(s for s in ALL_SCRIPTS if s != script))
    if result.code == 1:
        return Outcome("caught", "failed " + ", ".join(failed_tests(result.output)), result.seconds, result.output)
    if result.code == 0:
        return Outcome("survived", "passed " + ", ".join(map(short, mutation.tests)), result.seconds, result.output)
    why = f"timed out after {timeout:.0f} s" if result.code is None else f"pytest exit code {result.code}"
    # pytest's own complaint ("ERROR: not found: ..." for a test id that is gone) says most.
    complaints = re.findall(r"^ERROR: (.*)$", result.output, re.MULTILINE)
    detail = complaints[-1] if complaints else summary_line(result.output)
    return Outcome("error", f"ERROR {why}: {detail}", result.seconds, result.output)


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
STATE: list[str] = []  # the state-vector scripts of SCRIPTS (filled by main)
ALL_SCRIPTS: list[str] = []  # every script of SCRIPTS, mutated or not (filled by main)


def applies(m: Mutation, script: str) -> bool:
    return script in (m.scripts or STATE)


def selected(only: list[str] | None) -> list[Mutation]:
    if not only:
        return MUTATIONS
    by_id = {m.id.lower(): m for m in MUTATIONS}
    unknown = [name for name in only if name.lower() not in by_id]
    if unknown:
        sys.exit(f"error: unknown mutation(s) {', '.join(unknown)}; --list shows them")
    return [by_id[name.lower()] for name in dict.fromkeys(only)]


def list_mutations(mutations: list[Mutation], scripts: list[str]) -> int:
    stale = 0
    width = max(len(m.description) for m in mutations)
    for script in scripts:
        with open(os.path.join(REPO, f"{script}.py")) as f:
            source = f.read()
        print(f"{script}.py:")
        for m in mutations:
            if not applies(m, script):
                print(f"  {m.id:<4} {m.description:<{width}}  not applied here (only {', '.join(m.scripts or STATE)})")
                continue
            _, problem = apply(m, source)
            stale += problem is not None
            print(f"  {m.id:<4} {m.description:<{width}}  {problem or 'pattern ok'}")
            print(f"       tests: {', '.join(map(short, m.tests))}")
    return 1 if stale else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutations (M1 M12 ...)")
    parser.add_argument("--scripts", nargs="+", metavar="SCRIPT", help="mutate only these scripts (default: all of SCRIPTS)")
    parser.add_argument("--list", action="store_true", help="list the mutations and whether their text matches")
    parser.add_argument("--jobs", type=int, default=1, help="mutations run in parallel (default 1)")
    parser.add_argument("--timeout", type=float, default=600, help="seconds per mutation's pytest run, 3x for the baseline")
    parser.add_argument(
        "--baseline",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="first run all selected tests on the unmutated copy, abort if they fail (default on)",
    )
    parser.add_argument("--show-output", action="store_true", help="print pytest's whole output for every mutation")
    options = parser.parse_args()

    sys.path.insert(0, REPO)
    from tests.conftest import SCRIPTS

    STATE[:] = [s for s in SCRIPTS if SCRIPTS[s]["gym_env"] is not None]
    ALL_SCRIPTS[:] = list(SCRIPTS)
    unknown = set(options.scripts or ()) - set(SCRIPTS)
    if unknown:
        sys.exit(f"error: --scripts {', '.join(sorted(unknown))}: not in tests.conftest.SCRIPTS")
    scripts = [s for s in SCRIPTS if s in (options.scripts or SCRIPTS)]
    mutations = selected(options.only)
    for m in mutations:  # a malformed mutation fails here, before anything runs
        m.edits()
        pytest_args(m.tests)
        missing = set(m.scripts or ()) - set(SCRIPTS)
        if missing:  # else the mutation would silently run nowhere
            sys.exit(f"error: {m.id} names {', '.join(sorted(missing))}, not in tests.conftest.SCRIPTS")
    if len({m.id for m in MUTATIONS}) != len(MUTATIONS):
        sys.exit("error: two mutations share an id")
    mutations = [m for m in mutations if any(applies(m, s) for s in scripts)]
    if options.list:
        return list_mutations(mutations, scripts)

    try:
        return run_check(mutations, scripts, options)
    except KeyboardInterrupt:
        stop_running()
        print("interrupted", file=sys.stderr)
        return 130


def run_check(mutations: list[Mutation], scripts: list[str], options: argparse.Namespace) -> int:
    start = time.time()
    counts = {"caught": 0, "survived": 0, "error": 0}
    with tempfile.TemporaryDirectory(prefix="mutation-template-") as template:
        snapshot(template)
        jobs = [(m, script) for script in scripts for m in mutations if applies(m, script)]
        several = len(scripts) > 1
        names = ", ".join(s + ".py" for s in scripts)
        runs = f" ({len(jobs)} runs)" if several else ""
        print(f"mutation check: {len(mutations)} mutations of {names}{runs}", flush=True)
        if options.baseline:
            union = tuple(dict.fromkeys(t for m in mutations for t in m.tests))
            with tempfile.TemporaryDirectory(prefix="mutation-baseline-") as workdir:
                shutil.copytree(template, workdir, dirs_exist_ok=True)
                # The union of every mutation's tests, so a longer limit than one mutation's one or two tests get.
                base = run_pytest(workdir, union, 3 * options.timeout, stop_at_first_failure=False)  # on every script
            print(
                f"baseline: {summary_line(base.output)} ({len(union)} test ids, unmutated, {base.seconds:.1f} s)", flush=True
            )
            if base.code is None:
                print(f"error: the baseline ran past {3 * options.timeout:.0f} s (3 x --timeout): give a longer --timeout")
                return 1
            if base.code != 0:
                print(tail(base.output, 40))
                print("error: the tests fail without any mutation: fix them first (a mutation 'caught' now means nothing)")
                return 1
            if "skipped" in summary_line(base.output):
                print("warning: some tests skipped in the baseline; a mutation only they would catch survives here")
        width, script_width = max(len(m.description) for m in mutations), max(len(s) for s in scripts) + 1
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(options.jobs, 1))
        try:
            outcomes = pool.map(lambda job: check(job[0], job[1], template, options.timeout, scripts), jobs)
            for (m, script), outcome in zip(jobs, outcomes):  # in list order, each as soon as it is known
                counts[outcome.verdict] += 1
                where = f"{script + ':':<{script_width}} " if several else ""
                seconds = f", {outcome.seconds:.1f} s" if outcome.seconds else ""
                print(f"{outcome.verdict:<9}{m.id:<5}{where}{m.description:<{width}}  ({outcome.detail}{seconds})", flush=True)
                if outcome.output and (options.show_output or outcome.verdict == "error"):
                    print(tail(outcome.output, None if options.show_output else 15))
        finally:
            stop_running()  # nothing left after Ctrl-C: the queued mutations never start, the running ones stop
            pool.shutdown(cancel_futures=True)
    total = len(jobs)
    print(
        f"caught {counts['caught']}/{total}, survived {counts['survived']}, errors {counts['error']} "
        f"in {time.time() - start:.0f} s"
    )
    return 0 if counts["caught"] == total else 1


if __name__ == "__main__":
    sys.exit(main())
