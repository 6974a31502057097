"""benchmarks/experiments.py: every run's flags are flags of its script, and each run starts, resumes, waits or is done."""

import importlib

import pytest

from benchmarks import experiments

RUNS = [(name, run) for name, runs in experiments.experiments().items() for run in runs]


@pytest.mark.parametrize("script", sorted({run.script for _, run in RUNS}))
def test_every_run_parses_with_its_script(script):
    module = importlib.import_module(script.removesuffix(".py"))
    for name, run in RUNS:
        if run.script == script:
            args, _ = module.parse_args(
                ["--env-id", run.env_id, "--exp-name", run.exp_name, "--seed", str(run.seed), *run.flags]
            )
            assert (args.env_id, args.exp_name, args.seed) == (run.env_id, run.exp_name, run.seed), name


def test_no_two_runs_share_a_run_directory_pattern():
    # A run is found by env id, exp name and seed: two experiments sharing them would resume or skip each other's runs.
    patterns = [run.pattern for _, run in RUNS]
    assert len(patterns) == len(set(patterns)), sorted(p for p in patterns if patterns.count(p) > 1)


def test_a_run_starts_resumes_waits_and_ends(tmp_path):
    runs = experiments.experiments()["halfcheetah_td3_paper_stage2"]
    accel = next(r for r in experiments.experiments()["halfcheetah_td3"] if r.exp_name == "accel" and r.seed == 1)
    paper = next(r for r in runs if r.seed == 1)
    assert experiments.command(paper, str(tmp_path)) is None  # waits for the accelerated run's stage-1 checkpoint
    start = experiments.command(accel, str(tmp_path))
    assert start[2:] == ["--env-id", "HalfCheetah-v4", "--exp-name", "accel", "--seed", "1", *accel.flags]

    def touch(run_dir, name):
        (tmp_path / "runs" / run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (tmp_path / "runs" / run_dir / "checkpoints" / name).write_bytes(b"")
        return str(tmp_path / "runs" / run_dir / "checkpoints" / name)

    latest = touch("HalfCheetah-v4__accel__1__1700000000", "latest.pt")
    assert experiments.command(accel, str(tmp_path))[2:] == ["--checkpoint", latest]  # the saved settings continue
    stage1 = touch("HalfCheetah-v4__accel__1__1700000000", "stage1.pt")
    assert experiments.command(paper, str(tmp_path))[2:] == ["--checkpoint", stage1, "--exp-name", "paper_stage2", "--seed", "1", *paper.flags]  # fmt: skip
    touch("HalfCheetah-v4__accel__1__1700000000", "final.pt")
    assert experiments.command(accel, str(tmp_path)) is None  # done
