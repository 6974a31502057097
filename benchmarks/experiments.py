"""The experiments of docs/results.md as runnable commands: seeds in parallel on one machine, or a SLURM job array.

Each experiment is a list of runs (one command per configuration and seed). A run is resumable: if its run
directory under --runs-dir holds a final.pt it is done; else the newest latest.pt (or stage1.pt) of that
configuration and seed is resumed with `--checkpoint` and nothing else, which continues the same experiment (the
saved settings and RNG stream); else it starts. Runs that start from another run's stage-1 checkpoint wait until
that checkpoint exists.

    python benchmarks/experiments.py --list                                   # the experiments and their runs
    python benchmarks/experiments.py halfcheetah_td3 --dry-run                # print the commands
    python benchmarks/experiments.py halfcheetah_td3 --cores 0,1              # one run per core, pinned, 1 thread
    python benchmarks/experiments.py rgb_pullcube_paper --slurm > job.sh      # a SLURM array, one run per task
    sbatch job.sh

CPU-scale experiments (the names without `_paper`) fit the 2-core machine of docs/results.md; the `_paper`
ones are the paper's full protocol, meant for GPU machines (--slurm).
"""

from __future__ import annotations

import argparse
import glob
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Optional

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Run:
    script: str
    env_id: str
    exp_name: str
    seed: int
    flags: list[str]
    after: Optional[tuple[str, int]] = None  # (exp_name, seed) whose stage1.pt this run starts stage 2 from
    tags: list[str] = field(default_factory=list)

    @property
    def pattern(self) -> str:
        return f"{self.env_id.replace(':', '_')}__{self.exp_name}__{self.seed}__*"


def seeds(n: int) -> range:
    return range(1, n + 1)


HALFCHEETAH_TD3 = ["--eval-frequency", "5000", "--checkpoint-frequency", "10000"]


def experiments() -> dict[str, list[Run]]:
    td3, sac, lstm, rgb = "td3_accel_mlp.py", "sac_accel_state.py", "td3_accel_lstm_pomdp.py", "sac_accel_rgb.py"
    hc = "HalfCheetah-v4"
    stage1 = lambda s: ("accel", s)  # noqa: E731  the accelerated runs' stage-1 checkpoints
    return {
        # 1. RQ1 and the time claim: accelerated transformer, the MLP alone, the transformer from scratch.
        "halfcheetah_td3": [
            *[Run(td3, hc, "accel", s, ["--stage1-steps", "100000", "--stage2-steps", "50000", *HALFCHEETAH_TD3]) for s in seeds(3)],
            *[Run(td3, hc, "mlp_only", s, ["--stage1-steps", "150000", "--stage2-steps", "0", "--bc-epochs", "0", *HALFCHEETAH_TD3]) for s in seeds(3)],
            *[Run(td3, hc, "scratch", s, ["--stage1-steps", "0", "--stage2-steps", "150000", *HALFCHEETAH_TD3]) for s in seeds(3)],
        ],
        # 2. The paper's stage 2 (lr 3e-4, empty buffer) from the same stage-1 checkpoints; --seed starts a new stream.
        "halfcheetah_td3_paper_stage2": [
            Run(td3, hc, "paper_stage2", s, ["--stage2-actor-lr", "3e-4", "--stage2-carry-transitions", "0"], after=stage1(s))
            for s in seeds(3)
        ],
        # 2b. Which of the two settings of experiment 2 costs the late return: each one alone, same checkpoints.
        "halfcheetah_td3_stage2_factors": [
            *[Run(td3, hc, "carry_lr3e-4", s, ["--stage2-actor-lr", "3e-4"], after=stage1(s)) for s in seeds(3)],
            *[Run(td3, hc, "empty_lr3e-5", s, ["--stage2-carry-transitions", "0"], after=stage1(s)) for s in seeds(3)],
        ],
        # 3. RQ5, small replay buffers: the carry is derived again (half the buffer) at the resume.
        "halfcheetah_td3_small_buffers": [
            *[Run(td3, hc, f"buffer{k}k", s, ["--stage2-buffer-size", str(k * 1000)], after=stage1(s)) for k in (20, 10) for s in seeds(3)],
            *[Run(td3, hc, "scratch_buffer20k", s, ["--stage1-steps", "0", "--stage2-steps", "150000", "--stage2-buffer-size", "20000", *HALFCHEETAH_TD3]) for s in seeds(2)],
        ],
        # 7. Which stage-2 rule to make the default (seed-paired from each seed's stage1.pt): today's default (the
        # accelerated run's own stage 2: 100k buffer, carry 50k, lr 3e-5), the paper's (empty, lr 3e-4) and the 20k
        # buffer with its 10k carry. HalfCheetah adds seeds 4 and 5 to experiments 1-3; Hopper-v4 is the second task.
        # Listed seed by seed, so one core finishes a seed's arms before it starts the next seed's stage 1.
        **{f"stage2_rule_{name}": [
            run for s in seed_list for run in (
                Run(td3, env, "accel", s, ["--stage1-steps", "100000", "--stage2-steps", "50000", *HALFCHEETAH_TD3]),
                Run(td3, env, "paper_stage2", s, ["--stage2-actor-lr", "3e-4", "--stage2-carry-transitions", "0"], after=stage1(s)),
                Run(td3, env, "buffer20k", s, ["--stage2-buffer-size", "20000"], after=stage1(s)),
            )] for name, env, seed_list in (("halfcheetah_td3", hc, (4, 5)),)},
        # Hopper-v4: one stage-1-only run per seed (its stage1.pt), then every arm from it, today's default last (the
        # issue's "if time allows"); the arms' order runs both of a seed's rules before the next seed's. Stage 2 is 30k
        # steps (the rule's first 10k inside): a 50k-step Hopper arm ran at about 27 SPS here, too long for 9 arms.
        "stage2_rule_hopper_td3": [
            *[Run(td3, "Hopper-v4", "stage1", s, ["--stage1-steps", "100000", "--stage2-steps", "0", *HALFCHEETAH_TD3]) for s in seeds(3)],
            *[Run(td3, "Hopper-v4", name, s, ["--stage2-steps", "30000", *flags], after=("stage1", s)) for s in seeds(3)
              for name, flags in (("paper_stage2", ["--stage2-actor-lr", "3e-4", "--stage2-carry-transitions", "0"]),
                                  ("buffer20k", ["--stage2-buffer-size", "20000"]))],
            *[Run(td3, "Hopper-v4", "default", s, ["--stage2-steps", "30000"], after=("stage1", s)) for s in seeds(3)],
        ],
        # The same three rules for SAC on HalfCheetah at a CPU scale: the paper's SAC transformer (C 5, 2 layers) runs
        # stage 2 at about 4 SPS on one core (speed.md), 3.5 h per 50k-step arm, so here the transformer is TD3's size
        # (C 3, 1 layer) and stage 2 is 20k steps (the rule's first 10k densely evaluated). Today's SAC default is the
        # paper's 1M buffer carrying all 100k stage-1 transitions; the paper's stage 2 is that buffer empty at lr 3e-4.
        "stage2_rule_halfcheetah_sac": [
            run for s in seeds(3) for run in (
                Run(sac, hc, "sac_accel", s, ["--stage1-steps", "100000", "--stage2-steps", "20000", "--context-len", "3",
                                              "--n-layers", "1", *HALFCHEETAH_TD3]),
                Run(sac, hc, "sac_paper_stage2", s, ["--stage2-actor-lr", "3e-4", "--stage2-carry-transitions", "0"], after=("sac_accel", s)),
                Run(sac, hc, "sac_buffer20k", s, ["--stage2-buffer-size", "20000"], after=("sac_accel", s)),
            )],
        # 4. RQ4, SAC on ManiSkill PullCube-v1 state, one physx_cpu env: the MLP SAC alone and the accelerated run. Stage 2
        # is 10k steps (the dense evaluations of the hand-over), what fitted one session beside the other runs; with
        # updates it ran at about 14 env steps per second on one core, so the paper's 100k would add some 2 h per seed.
        "pullcube_sac_cpu": [
            *[Run(sac, "PullCube-v1", "sac_only", s, ["--stage1-steps", "200000", "--stage2-steps", "0", "--bc-epochs", "0", "--eval-frequency", "10000", "--checkpoint-frequency", "10000"]) for s in seeds(2)],
            *[Run(sac, "PullCube-v1", "accel", s, ["--stage1-steps", "100000", "--stage2-steps", "10000", "--eval-frequency", "10000", "--checkpoint-frequency", "10000"]) for s in seeds(2)],
        ],
        # 5. RQ2 at a CPU scale: Pendulum-v1 without its angular velocity (cos, sin of the angle only) needs memory.
        "pendulum_pomdp_cpu": [
            *[Run(lstm, "Pendulum-v1", name, s, ["--obs-indices", "0,1", "--hidden-dim", "64", "--lstm-layers", "1", "--learning-starts", "1000", "--eval-frequency", "1000", "--checkpoint-frequency", "5000", *extra])
              for name, extra in (
                  ("lstm_only", ["--stage1-steps", "20000", "--stage2-steps", "0", "--bc-epochs", "0"]),
                  ("accel", ["--stage1-steps", "12000", "--stage2-steps", "8000"]),
                  ("memoryless_lstm", ["--stage1-steps", "20000", "--stage2-steps", "0", "--bc-epochs", "0", "--context-len", "1"]),
              ) for s in seeds(2)],
        ],
        # 5b. The same with a stage 1 long enough for every seed's LSTM to learn first (it took 11-18k steps above).
        "pendulum_pomdp_cpu_30k": [
            *[Run(lstm, "Pendulum-v1", name, s, ["--obs-indices", "0,1", "--hidden-dim", "64", "--lstm-layers", "1", "--learning-starts", "1000", "--eval-frequency", "1000", "--checkpoint-frequency", "5000", *extra])
              for name, extra in (
                  ("lstm_only_30k", ["--stage1-steps", "30000", "--stage2-steps", "0", "--bc-epochs", "0"]),
                  ("accel_20k", ["--stage1-steps", "20000", "--stage2-steps", "10000"]),
                  ("memoryless_lstm_30k", ["--stage1-steps", "30000", "--stage2-steps", "0", "--bc-epochs", "0", "--context-len", "1"]),
              ) for s in seeds(3)],
        ],
        # The paper's full protocols of experiments 1 and 4 (the scripts' defaults), for GPU machines; the baselines get the
        # same total steps. PullCube on CUDA takes the ManiSkill defaults of 50 GPU envs. Names of their own: a run is
        # found by env id, name and seed, so a shared name would resume or skip another experiment's run.
        "halfcheetah_td3_paper": [
            *[Run(td3, hc, "td3_accel_paper", s, []) for s in seeds(3)],
            *[Run(td3, hc, "td3_mlp_only_paper", s, ["--stage1-steps", "500000", "--stage2-steps", "0", "--bc-epochs", "0"]) for s in seeds(3)],
            *[Run(td3, hc, "td3_scratch_paper", s, ["--stage1-steps", "0", "--stage2-steps", "500000"]) for s in seeds(3)],
        ],
        "halfcheetah_sac_paper": [
            *[Run(sac, hc, "sac_accel_paper", s, []) for s in seeds(3)],
            *[Run(sac, hc, "sac_only_paper", s, ["--stage1-steps", "150000", "--stage2-steps", "0", "--bc-epochs", "0"]) for s in seeds(3)],
        ],
        "pullcube_sac_paper": [
            *[Run(sac, "PullCube-v1", "accel_paper", s, []) for s in seeds(3)],
            *[Run(sac, "PullCube-v1", "sac_only_paper", s, ["--stage1-steps", "200000", "--stage2-steps", "0", "--bc-epochs", "0"]) for s in seeds(3)],
        ],
        # The paper's own LSTM setting (TD3 + LSTM table: 2 layers of 256, C 5), for a GPU machine.
        "halfcheetah_pomdp_paper": [
            *[Run(lstm, hc, "lstm_accel_paper", s, ["--stage1-steps", "300000", "--stage2-steps", "200000"]) for s in seeds(3)],
            *[Run(lstm, hc, "lstm_only_paper", s, ["--stage1-steps", "500000", "--stage2-steps", "0", "--bc-epochs", "0"]) for s in seeds(3)],
        ],
        # 6. RQ4/RQ5 on camera images, the paper's protocol (50 GPU envs); its headline comparison used context 3.
        "rgb_pullcube_paper": [
            *[Run(rgb, "PullCube-v1", "accel_c3", s, ["--context-len", "3"]) for s in seeds(3)],
            *[Run(rgb, "PullCube-v1", "scratch_c3", s, ["--context-len", "3", "--stage1-steps", "0", "--stage2-steps", "200000"]) for s in seeds(3)],
        ],
    }  # fmt: skip


def newest(runs_dir: str, pattern: str, names: tuple[str, ...]) -> Optional[str]:
    found = [p for name in names for p in glob.glob(os.path.join(runs_dir, "runs", pattern, "checkpoints", name))]
    return max(found, key=os.path.getmtime) if found else None


def command(run: Run, runs_dir: str) -> Optional[list[str]]:
    """The command that starts or resumes the run; None when it is done or waits for its stage-1 checkpoint."""
    script = [sys.executable, os.path.join(REPO, run.script)]
    if newest(runs_dir, run.pattern, ("final.pt",)):
        return None
    resume = newest(runs_dir, run.pattern, ("latest.pt",))
    if resume:
        return [*script, "--checkpoint", resume]
    start = ["--env-id", run.env_id, "--exp-name", run.exp_name, "--seed", str(run.seed), *run.flags]
    if run.after is not None:
        exp, seed = run.after
        source = newest(runs_dir, f"{run.env_id}__{exp}__{seed}__*", ("stage1.pt",))
        if source is None:
            return None
        return [*script, "--checkpoint", source, "--exp-name", run.exp_name, "--seed", str(run.seed), *run.flags]
    return [*script, *start]


def slurm(name: str, runs: list[Run], runs_dir: str) -> str:
    """A job array with one task per run; each task computes its own (resumable) command when it starts."""
    here = os.path.abspath(__file__)
    return "\n".join(
        [
            "#!/bin/bash",
            f"#SBATCH --job-name=accel-{name}",
            f"#SBATCH --array=0-{len(runs) - 1}",
            "#SBATCH --gres=gpu:1",
            "#SBATCH --cpus-per-task=4",
            "#SBATCH --time=48:00:00",
            f"#SBATCH --output={runs_dir}/slurm-%A_%a.out",
            f"cd {shlex.quote(runs_dir)}",
            f"python {shlex.quote(here)} {name} --runs-dir {shlex.quote(runs_dir)} --task $SLURM_ARRAY_TASK_ID",
            "",
        ]
    )


def main(argv: list[str]) -> int:
    table = experiments()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment", nargs="?", choices=list(table))
    parser.add_argument("--list", action="store_true", help="list the experiments and their runs")
    parser.add_argument("--runs-dir", default=os.getcwd(), help="where runs/ lives (default: the current directory)")
    parser.add_argument("--cores", default="0", help="comma-separated cores: one run at a time on each, pinned (default 0)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands the runs would start now")
    parser.add_argument("--slurm", action="store_true", help="print a SLURM job array for the experiment")
    parser.add_argument("--task", type=int, help="run only the run with this index (a SLURM array task)")
    options = parser.parse_args(argv)
    if options.list or options.experiment is None:
        for name, runs in table.items():
            print(f"{name}: {len(runs)} runs")
            for run in runs:
                print(
                    f"  {run.script} --env-id {run.env_id} --exp-name {run.exp_name} --seed {run.seed} {' '.join(run.flags)}"
                )
        return 0
    runs_dir = os.path.abspath(options.runs_dir)
    runs = table[options.experiment]
    if options.slurm:
        print(slurm(options.experiment, runs, runs_dir))
        return 0
    if options.task is not None:
        if not 0 <= options.task < len(runs):
            print(f"error: --task {options.task} is not a run of {options.experiment} (0-{len(runs) - 1})", file=sys.stderr)
            return 2
        runs = [runs[options.task]]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cores = [int(c) for c in options.cores.split(",") if c.strip()]
    running: dict[int, subprocess.Popen] = {}  # core -> process
    pending = list(runs)
    failed = 0
    while pending or running:
        for core, proc in list(running.items()):
            if proc.poll() is not None:
                failed += proc.returncode != 0
                del running[core]
        for core in cores:
            if core in running or not pending:
                continue
            for i, run in enumerate(pending):
                cmd = command(run, runs_dir)
                waiting = cmd is None and run.after is not None and not newest(runs_dir, run.pattern, ("final.pt",))
                if cmd is None and not waiting:
                    pending.pop(i)  # done
                    break
                if cmd is None:
                    continue  # its stage-1 checkpoint does not exist yet
                pending.pop(i)
                print(" ".join(shlex.quote(c) for c in cmd), flush=True)
                if not options.dry_run:
                    pinned = ["taskset", "-c", str(core)] if sys.platform.startswith("linux") else []
                    running[core] = subprocess.Popen([*pinned, *cmd], cwd=runs_dir, env=env)
                break
        if options.dry_run:
            if pending and not any(command(r, runs_dir) for r in pending):
                print(f"# {len(pending)} run(s) wait for a stage-1 checkpoint", flush=True)
                break
            continue
        if pending and not running and all(command(r, runs_dir) is None for r in pending):
            print(
                f"error: {len(pending)} run(s) wait for stage-1 checkpoints that no run of this experiment writes",
                file=sys.stderr,
            )
            return 1
        time.sleep(5)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
