"""benchmarks/plot.py on event files written here with known values, and on two tiny real runs."""

import numpy as np
import pytest
import torch
from torch.utils.tensorboard import SummaryWriter

from benchmarks import plot
from tests.conftest import run_script, scalars

BASE = 1_700_000_000.0  # wall_time of a run's first scalar; events below give seconds after it
ACC, TR, CPU = "eval/accelerator_return", "eval/transformer_return", "charts/cpu_time"


def write_run(root, name, events):
    """A run directory `root/name` whose scalars are {tag: [(step, value, seconds after BASE), ...]}."""
    writer = SummaryWriter(str(root / name))
    for tag, points in events.items():
        for step, value, seconds in points:
            writer.add_scalar(tag, value, step, walltime=BASE + seconds)
    writer.close()
    return str(root / name)


def evals(values, steps=(100, 200, 300, 400, 500), seconds=(60, 120, 180, 240, 300)):
    return list(zip(steps, values, seconds))


@pytest.fixture
def pendulum(tmp_path):
    """Configuration td3_accel_mlp: seed 1 in two pieces (a resume after 90000 s), seed 2 whole; configuration scratch."""
    runs = tmp_path / "runs"
    common = {"charts/SPS": [(50, 100.0, 0)], "charts/bc_steps": [(100, 8.0, 60)], "charts/switch_step": [(300, 300.0, 180)]}
    write_run(
        runs,
        "Pendulum-v1__td3_accel_mlp__1__1700000000",
        {**common, ACC: evals([-900, -700, -500]), TR: evals([-1500, -1100, -999])},
    )
    # The resumed piece logs the transformer at the switch again: its value replaces the -999 above.
    write_run(
        runs,
        "Pendulum-v1__td3_accel_mlp__1__1700090000",
        {"charts/SPS": [(350, 90.0, 90000)], TR: evals([-600, -400, -200], (300, 400, 500), (90000, 90060, 90120))},
    )
    write_run(
        runs,
        "Pendulum-v1__td3_accel_mlp__2__1700000001",
        {**common, ACC: evals([-1000, -800, -300]), TR: evals([-1300, -1200, -800, -500, -300])},
    )
    write_run(
        runs,
        "Pendulum-v1__scratch__1__1700000002",
        {"charts/switch_step": [(0, 0.0, 0)], TR: evals([-1400, -1300, -1200, -1100, -1000])},
    )
    return runs


def by_label(ax):
    return {line.get_label(): line for line in ax.lines}


def band(ax, index):
    """(x, lower edge, upper edge) of the index-th min-max band of an axes."""
    vertices = ax.collections[index].get_paths()[0].vertices
    xs = np.unique(vertices[:, 0])
    lower = [vertices[vertices[:, 0] == x, 1].min() for x in xs]
    upper = [vertices[vertices[:, 0] == x, 1].max() for x in xs]
    return xs.tolist(), lower, upper


def test_step_curves_mean_band_merge_and_switch(pendulum):
    fig = plot.make_figure([str(p) for p in sorted(pendulum.iterdir())])
    (ax,) = fig.axes
    assert ax.get_title() == "Pendulum-v1" and ax.get_xlabel() == "environment steps" and ax.get_ylabel() == "eval return"
    lines = by_label(ax)
    # accelerator + transformer + one switch marker (both seeds at 300); scratch: transformer, its switch at 0 unmarked
    assert len(ax.lines) == 4
    assert sorted(lines) == [
        "scratch: transformer (n=1)",
        "td3_accel_mlp: accelerator (n=2)",
        "td3_accel_mlp: switch",
        "td3_accel_mlp: transformer (n=2)",
    ]
    accel, transformer = lines["td3_accel_mlp: accelerator (n=2)"], lines["td3_accel_mlp: transformer (n=2)"]
    assert accel.get_xdata().tolist() == [100, 200, 300]
    assert accel.get_ydata().tolist() == [-950, -750, -400]
    # seed 1's two pieces are one curve over the union of their steps (n=2, not 3), the resume's value at 300
    assert transformer.get_xdata().tolist() == [100, 200, 300, 400, 500]
    assert transformer.get_ydata().tolist() == [-1400, -1150, -700, -450, -250]
    assert lines["scratch: transformer (n=1)"].get_ydata().tolist() == [-1400, -1300, -1200, -1100, -1000]
    assert list(lines["td3_accel_mlp: switch"].get_xdata()) == [300, 300]
    assert lines["td3_accel_mlp: switch"].get_linestyle() == "--"
    assert len(ax.collections) == 2  # bands of the two-seed configuration only
    assert band(ax, 0) == ([100, 200, 300], [-1000, -800, -500], [-900, -700, -300])
    xs, lower, upper = band(ax, 1)
    assert xs == [100, 200, 300, 400, 500]
    assert lower == [-1500, -1200, -800, -500, -300] and upper == [-1300, -1100, -600, -400, -200]


def test_wall_clock_adds_up_the_pieces_not_the_gap(pendulum):
    fig = plot.make_figure([str(pendulum)], x="wall")  # the parent folder works too
    (ax,) = fig.axes
    assert ax.get_xlabel() == "wall-clock time (minutes)"
    lines = by_label(ax)
    assert len(ax.lines) == 4
    # seed 1: 180 s in the first piece, then 0, 60, 120 s into the resumed one (not 90000 s later)
    assert lines["td3_accel_mlp: transformer (n=2)"].get_xdata().tolist() == [1, 2, 3, 4, 5]
    assert lines["td3_accel_mlp: transformer (n=2)"].get_ydata().tolist() == [-1400, -1150, -700, -450, -250]
    assert lines["td3_accel_mlp: accelerator (n=2)"].get_xdata().tolist() == [1, 2, 3]
    assert list(lines["td3_accel_mlp: switch"].get_xdata()) == [3, 3]


def test_cpu_axis_interpolates_cpu_time_at_the_eval_steps(tmp_path, capsys):
    """--x cpu: charts/cpu_time (logged between the evals here) at each eval's step; a run without it keeps wall time."""
    cpu = [(0, 0.0, 0), (250, 300.0, 150), (500, 600.0, 300)]  # 1.2 CPU s per step: 2 min at step 100, 6 at the switch
    write_run(tmp_path, "Pendulum-v1__new__1__1700000000",
              {CPU: cpu, "charts/bc_steps": [(100, 8.0, 60)], "charts/switch_step": [(300, 300.0, 180)],
               ACC: evals([-900, -700, -500]), TR: evals([-1500, -1100, -999, -600, -400])})  # fmt: skip
    (ax,) = plot.make_figure([str(tmp_path)], x="cpu").axes
    assert ax.get_xlabel() == "CPU time (minutes)"
    lines = by_label(ax)
    assert lines["new: transformer (n=1)"].get_xdata().tolist() == pytest.approx([2, 4, 6, 8, 10])
    assert lines["new: accelerator (n=1)"].get_xdata().tolist() == pytest.approx([2, 4, 6])
    assert list(lines["new: switch"].get_xdata()) == pytest.approx([6, 6])
    assert capsys.readouterr().err == ""
    # An older run with no charts/cpu_time: said on stderr, drawn on its wall time (0-4 minutes), and the label says so.
    write_run(tmp_path, "Pendulum-v1__old__1__1700000000", {ACC: evals([1.0, 2, 3, 4, 5])})
    (ax,) = plot.make_figure([str(tmp_path)], x="cpu").axes
    assert ax.get_xlabel() == "CPU time (minutes); wall clock for runs without it"
    assert by_label(ax)["old: accelerator (n=1)"].get_xdata().tolist() == [0, 1, 2, 3, 4]
    assert by_label(ax)["new: transformer (n=1)"].get_xdata().tolist() == pytest.approx([2, 4, 6, 8, 10])
    err = capsys.readouterr().err
    assert "Pendulum-v1__old seed 1 has no CPU-time scalar" in err and err.count("\n") == 1
    (ax,) = plot.make_figure([str(tmp_path / "Pendulum-v1__old__1__1700000000")], x="cpu").axes
    assert ax.get_xlabel() == "wall-clock time (minutes); no CPU-time scalar in these runs"


def test_merge_pieces_later_piece_wins():
    early = {TR: [(100, 1.0, 10.0), (200, 2.0, 20.0)], "charts/SPS": [(50, 0.0, 1.0)]}  # (step, wall_time, value)
    late = {TR: [(200, 50.0, 21.0), (300, 53.0, 30.0)]}
    merged = plot.merge_pieces([late, early])  # given in any order: sorted by when they ran
    steps, elapsed, values = merged[TR]
    assert steps.tolist() == [100, 200, 300] and values.tolist() == [10, 21, 30]
    assert elapsed.tolist() == [1, 2, 5]  # the first piece lasted 2 s; the late one is 0 and 3 s in


def test_seeds_at_different_steps_align_on_the_common_range():
    a = (np.array([0.0, 100, 200]), np.array([0.0, 10, 20]))
    b = (np.array([50.0, 150, 250]), np.array([1.0, 3, 5]))
    grid, mean, lo, hi = plot.aggregate([a, b])
    assert grid.tolist() == [50, 100, 150, 200]  # outside [50, 200] one seed has no data
    assert mean.tolist() == [3, 6, 9, 12]  # a at 50 and 150 (5, 15), b at 100 and 200 (2, 4): interpolated
    assert lo.tolist() == [1, 2, 3, 4] and hi.tolist() == [5, 10, 15, 20]


def test_each_distinct_switch_step_is_marked(tmp_path):
    runs = tmp_path / "runs"
    for seed, switch in [(1, 300), (2, 400), (3, 400)]:
        write_run(
            runs,
            f"Hopper-v4__adaptive__{seed}__1700000000",
            {"charts/switch_step": [(switch, float(switch), 0)], TR: evals([1.0, 2, 3, 4, 5])},
        )
    (ax,) = plot.make_figure([str(runs)]).axes
    marks = [line for line in ax.lines if "transformer" not in line.get_label()]
    assert [line.get_xdata()[0] for line in marks] == [300, 400]
    assert [line.get_label() for line in marks] == ["adaptive: switch", "_switch"]  # one legend entry


def test_an_untrained_transformer_is_not_drawn(tmp_path):
    """Older logs: stage-1 transformer points before the first BC round, and an accelerator-alone run's."""
    write_run(
        tmp_path,
        "Pendulum-v1__bc__1__1700000000",
        {ACC: evals([1.0, 2, 3, 4, 5]), TR: evals([-9.0, 2, 3, 4, 5]), "charts/bc_steps": [(200, 8.0, 120)]},
    )
    write_run(tmp_path, "Pendulum-v1__alone__1__1700000000", {ACC: evals([1.0, 2, 3, 4, 5]), TR: evals([-9.0] * 5)})
    write_run(
        tmp_path,
        "Pendulum-v1__nobc__1__1700000000",
        {"charts/switch_step": [(300, 300.0, 180)], ACC: evals([1.0, 2, 3]), TR: evals([-9.0, -9, -9, 4, 5])},
    )
    lines = by_label(plot.make_figure([str(p) for p in tmp_path.iterdir()]).axes[0])
    assert lines["bc: transformer (n=1)"].get_xdata().tolist() == [200, 300, 400, 500]
    assert "alone: transformer (n=1)" not in lines and "alone: accelerator (n=1)" in lines
    assert lines["nobc: transformer (n=1)"].get_xdata().tolist() == [400, 500]


def test_maniskill_success_in_auto_mode_one_axes_per_env(pendulum):
    name = "PushCube-v1__td3_accel_mlp__1__1700000000"
    write_run(
        pendulum,
        name,
        {
            ACC: evals([5.0, 6, 7], (100, 200, 300)),
            "eval/accelerator_success": evals([0.1, 0.5, 0.9], (100, 200, 300)),
            "eval/accelerator_success_at_end": evals([0.0, 0.4, 0.8], (100, 200, 300)),
            TR: evals([1.0, 2, 3], (100, 200, 300)),
            "eval/transformer_success": evals([0.0, 0.25, 0.75], (100, 200, 300)),
            "eval/transformer_success_at_end": evals([0.0, 0.0, 0.5], (100, 200, 300)),
            "charts/bc_steps": evals([8.0], (100,)),
        },
    )
    fig = plot.make_figure([str(p) for p in pendulum.iterdir()])
    pendulum_ax, cube = fig.axes  # envs side by side, sorted by id
    assert cube.get_title() == "PushCube-v1" and pendulum_ax.get_title() == "Pendulum-v1"
    assert cube.get_ylabel() == "eval success rate" and pendulum_ax.get_ylabel() == "eval return"
    lines = by_label(cube)
    assert lines["td3_accel_mlp: accelerator (n=1)"].get_ydata().tolist() == pytest.approx([0.1, 0.5, 0.9])
    assert lines["td3_accel_mlp: transformer (n=1)"].get_ydata().tolist() == [0, 0.25, 0.75]
    ret = by_label(plot.make_figure([str(pendulum / name)], metric="return").axes[0])
    assert ret["td3_accel_mlp: accelerator (n=1)"].get_ydata().tolist() == [5, 6, 7]


def test_cli_writes_a_png(pendulum, tmp_path, capsys):
    out = tmp_path / "figures" / "curves.png"
    plot.main([str(p) for p in pendulum.iterdir()] + ["--out", str(out)])
    data = out.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 20_000
    assert capsys.readouterr().out.strip() == f"wrote {out}"


@pytest.mark.parametrize(
    "case, message",
    [
        ("none", "error: no run directories given"),
        ("empty", "error: no TensorBoard event files in"),
        ("no_eval", "error: no eval/*_return or eval/*_success tags"),
        ("no_success", "error: no eval/*_success tags"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, case, message):
    (tmp_path / "empty").mkdir()
    write_run(tmp_path, "Pendulum-v1__td3_accel_mlp__1__1700000000", {"charts/SPS": [(50, 100.0, 0)]})
    write_run(tmp_path, "Pendulum-v1__other__1__1700000000", {TR: evals([1.0])})
    argv = {
        "none": [],
        "empty": [str(tmp_path / "empty")],
        "no_eval": [str(tmp_path / "Pendulum-v1__td3_accel_mlp__1__1700000000")],
        "no_success": [str(tmp_path / "Pendulum-v1__other__1__1700000000"), "--metric", "success"],
    }[case]
    with pytest.raises(SystemExit) as e:
        plot.main(argv + ["--out", str(tmp_path / "never.png")])
    assert e.value.code == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(message) and captured.err.count("\n") == 1 and captured.out == ""
    assert not (tmp_path / "never.png").exists()


# Every stage runs; evaluations at 100, 200, 300 (the switch), 400 and 500 (Pendulum episodes are 200 steps).
TINY = [
    "--d-model", "32", "--d-ff", "64", "--hidden-dim", "64", "--learning-starts", "100", "--batch-size", "32",
    "--stage2-batch-size", "32", "--bc-frequency", "100", "--bc-batch-size", "32", "--bc-epochs", "2",
    "--eval-frequency", "100", "--eval-episodes", "1", "--num-eval-envs", "1", "--log-frequency", "50",
    "--dense-eval-steps", "0",
]  # fmt: skip


def test_plots_two_real_tiny_runs(tmp_path, monkeypatch):
    import td3_accel_mlp

    run_dirs, logged = [], []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # nets this small run faster on one thread, and never stall on a core shared with another job
    try:
        for seed in ["1", "2"]:
            argv = ["--env-id", "Pendulum-v1", "--stage1-steps", "300", "--stage2-steps", "200", "--seed", seed, *TINY]
            code, run_dir = run_script(td3_accel_mlp, argv, tmp_path, monkeypatch)
            assert code == 0
            run_dirs.append(run_dir)
            logged.append(scalars(run_dir))
    finally:
        torch.set_num_threads(threads)
    for tags in logged:
        assert [s for s, _ in tags[ACC]] == [100, 200, 300]  # the accelerator is evaluated in stage 1 only
        assert [s for s, _ in tags[TR]] == [200, 300, 400, 500]  # from the first BC round (200) on
        assert tags["charts/switch_step"] == [(300, 300.0)]

    out = tmp_path / "curves.png"
    plot.main([str(tmp_path / "runs"), "--out", str(out)])
    assert out.read_bytes().startswith(b"\x89PNG")
    (ax,) = plot.make_figure(run_dirs).axes
    lines = by_label(ax)
    assert len(ax.lines) == 3 and len(ax.collections) == 2
    for tag, label in [(ACC, "td3_accel_mlp: accelerator (n=2)"), (TR, "td3_accel_mlp: transformer (n=2)")]:
        values = np.array([[v for _, v in tags[tag]] for tags in logged])
        assert lines[label].get_xdata().tolist() == [s for s, _ in logged[0][tag]]
        assert lines[label].get_ydata().tolist() == pytest.approx(values.mean(axis=0).tolist())
    assert list(lines["td3_accel_mlp: switch"].get_xdata()) == [300, 300]
    # The scripts log charts/cpu_time at every evaluation: --x cpu draws those values, no wall-time fallback.
    (ax,) = plot.make_figure(run_dirs, x="cpu").axes
    assert ax.get_xlabel() == "CPU time (minutes)"
    for tags, run_dir in zip(logged, run_dirs):
        cpu = dict(tags[CPU])
        merged = plot.load([run_dir])["Pendulum-v1"]["Pendulum-v1__td3_accel_mlp"]
        (seed,) = merged.values()
        steps = np.array([s for s, _ in tags[TR]])
        assert plot.cpu_seconds_at(seed, steps).tolist() == pytest.approx([cpu[s] for s in steps])
        assert all(b >= a for a, b in zip(sorted(cpu.values()), list(cpu.values())[1:]))


def test_summarize_reports_finals_dips_and_first_reach(pendulum, monkeypatch, capsys):
    from benchmarks import summarize

    monkeypatch.setattr("sys.argv", ["summarize.py", str(pendulum), "--threshold", "-500"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    # Seed 1's resumed piece replaces the switch eval (-999 -> -600); finals -200 and -300.
    # -200 and -300: the sample std (ddof 1) is 71 (ddof 0, numpy's default, says 50); 2 values: the interval is their range
    assert (
        "Pendulum-v1__td3_accel_mlp (transformer, 2 seeds): final -250 +- 71 (sample std over seeds, ddof 1), "
        "95% CI [-300, -200] of the mean; seed 1: -200 at 500 (0.08 h wall, no CPU-time scalar)" in out
    )
    assert (
        "seed 1: switch at 300, transformer eval -600, accelerator's last eval -500 at 300; lowest transformer eval in the "
        "next 10000 steps -400 at 400 (+200 from the transformer's switch eval, +100 from the accelerator's); "
        "rule: not decided (switch eval not positive)" in out
    )
    assert "seed 2: switch at 300, transformer eval -800, accelerator's last eval -300 at 300; lowest transformer eval" in out
    assert "(+300 from the transformer's switch eval, -200 from the accelerator's)" in out
    assert "stage-2 rule" not in out  # negative returns: not decided
    assert "td3_accel_mlp seed 2: first transformer eval at or above it: step 400, 0.07 h wall, no CPU-time scalar" in out
    assert "scratch seed 1: first transformer eval at or above it: never" in out
    assert "Pendulum-v1__scratch (transformer, 1 seeds): final -1000 (1 seed: no std, no interval); seed 1: -1000" in out
    positive = pendulum.parent / "positive"
    write_run(positive, "Hopper-v4__accel__1__1700000000",
              {"charts/bc_steps": [(100, 8.0, 60)], "charts/switch_step": [(300, 300.0, 180)], TR: evals([100, 200, 400, 300, 500])})  # fmt: skip
    monkeypatch.setattr("sys.argv", ["summarize.py", str(positive)])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    assert (
        "transformer eval 400, no accelerator eval (none in this run; see --source); lowest transformer eval in the next "
        "10000 steps 300 at 400 (75% of the transformer's switch eval); rule: not met" in out
    )
    assert "stage-2 rule (lowest transformer eval in the first 10000 stage-2 steps at least 90% of its switch eval): " in out
    assert "met on 0 of 1 seeds, not every seed" in out
    # Stage 2 started from a stage-1 checkpoint: no BC in this run; its own eval at the switch step is the switch eval.
    from_stage1 = pendulum.parent / "from_stage1"
    write_run(from_stage1, "Hopper-v4__buffer20k__1__1700000000",
              {"charts/switch_step": [(300, 300.0, 0)], TR: evals([400, 200, 500], (300, 400, 500), (0, 60, 120))})  # fmt: skip
    monkeypatch.setattr("sys.argv", ["summarize.py", str(from_stage1)])
    assert summarize.main() == 0
    assert (
        "switch at 300, transformer eval 400, no accelerator eval (none in this run; see --source); lowest transformer "
        "eval in the next 10000 steps 200 at 400 (50% of the transformer's switch eval); rule: not met"
        in capsys.readouterr().out
    )


def test_summarize_prints_success_rates_with_two_decimals(tmp_path, monkeypatch, capsys):
    from benchmarks import summarize

    for seed, (once, at_end) in {1: ([0.0, 0.5, 0.9], [0.0, 0.2, 0.7]), 2: ([0.1, 0.6, 0.8], [0.0, 0.4, 0.5])}.items():
        write_run(tmp_path, f"PullCube-v1__sac_only__{seed}__1700000000",
                  {"eval/accelerator_success": evals(once), "eval/accelerator_success_at_end": evals(at_end)})  # fmt: skip
    monkeypatch.setattr("sys.argv", ["summarize.py", str(tmp_path), "--metric", "success", "--threshold", "0.8"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    assert "sac_only (accelerator, 2 seeds): final 0.85 +- 0.07 (sample std over seeds, ddof 1), 95% CI [0.80, 0.90]" in out
    assert "seed 1: 0.90 at 300 (0.03 h wall, no CPU-time scalar)" in out
    assert "threshold: 0.80 (--threshold)" in out and "sac_only seed 1: first accelerator eval at or above it: step 300" in out
    monkeypatch.setattr("sys.argv", ["summarize.py", str(tmp_path), "--metric", "success_at_end"])
    assert summarize.main() == 0
    assert "final 0.60 +- 0.14" in capsys.readouterr().out
    # --last 2: each seed's mean of its last two evals, (0.5 + 0.9) / 2 and (0.6 + 0.8) / 2
    monkeypatch.setattr("sys.argv", ["summarize.py", str(tmp_path), "--metric", "success", "--last", "2"])
    assert summarize.main() == 0
    assert "sac_only (accelerator, 2 seeds): final (mean of the last 2 evals) 0.70 +- 0.00" in capsys.readouterr().out


def test_bootstrap_interval_of_the_mean_and_of_a_difference():
    from benchmarks import summarize

    # 3 values have 10 distinct resamples; each extreme one (all three the same value) has probability 1/27 > 2.5%,
    # so the 95% percentile interval is the range of the values, and the same on every call (a fixed seed).
    assert summarize.bootstrap_ci([5668, 5777, 6323]) == (5668, 6323)
    values = np.arange(40.0)  # many values: close to mean +- 1.96 standard errors (ddof 0, the bootstrap's)
    lo, hi = summarize.bootstrap_ci(values)
    half = 1.96 * values.std() / np.sqrt(len(values))
    assert lo == pytest.approx(values.mean() - half, abs=0.4) and hi == pytest.approx(values.mean() + half, abs=0.4)
    assert summarize.bootstrap_ci(values) == (lo, hi) and summarize.bootstrap_ci(values, seed=1) != (lo, hi)
    # Two samples, each resampled on its own: constant groups give their difference; spread in either widens it.
    assert summarize.bootstrap_ci([7.0, 7, 7], [2.0, 2]) == (5, 5)
    lo, hi = summarize.bootstrap_ci([10.0, 20, 30], [0.0, 0, 0])
    assert (lo, hi) == (10, 30)
    assert summarize.verdict(1, 2) == "ends above" and summarize.verdict(-2, -1) == "ends below"
    assert summarize.verdict(-1, 2) == summarize.verdict(0, 2) == "level (difference within noise)"
    assert summarize.sample_std([-200, -300]) == pytest.approx(70.71, abs=0.01)


@pytest.fixture
def paired(tmp_path):
    """Hopper-v4: `accel` (both stages, seeds 1-3) and `arm`, stage 2 from each seed's stage1.pt (seeds 1-4)."""
    for seed, (accel_final, arm_final) in {1: (1000, 1010), 2: (1400, 1420), 3: (1800, 1830)}.items():
        write_run(tmp_path, f"Hopper-v4__accel__{seed}__1700000000",
                  {"charts/bc_steps": [(100, 8.0, 60)], "charts/switch_step": [(300, 300.0, 180)],
                   ACC: evals([100, 300, 500]), TR: evals([50, 200, 400, 380, accel_final])})  # fmt: skip
        # The arm's own eval at the switch (the run's first) is 400; its lowest in the next steps 360, then 340 on seed 3.
        write_run(tmp_path, f"Hopper-v4__arm__{seed}__1700000100",
                  {"charts/switch_step": [(300, 300.0, 0)], CPU: [(300, 900.0, 0), (500, 1620.0, 120)],
                   TR: evals([400, 360 if seed < 3 else 340, arm_final], (300, 400, 500), (0, 60, 120))})  # fmt: skip
    write_run(
        tmp_path,
        "Hopper-v4__arm__4__1700000100",
        {"charts/switch_step": [(300, 300.0, 0)], TR: evals([400, 400, 1400], (300, 400, 500))},
    )
    return tmp_path


def test_summarize_paired_differences_use_the_seeds_both_have(paired, monkeypatch, capsys):
    from benchmarks import summarize

    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--paired", "accel"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    # +10, +20, +30 on seeds 1-3 (seed 4 has no accel run): every seed above, so the interval excludes zero
    assert (
        "against Hopper-v4__accel (paired, seed by seed; final eval minus accel's):\n"
        "  Hopper-v4__arm: seed 1: +10, seed 2: +20, seed 3: +30; mean +20, 95% CI [+10, +30]: ends above\n" in out
    )
    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--paired", "arm"])  # the base has a seed (4) accel lacks
    assert summarize.main() == 0
    assert "  Hopper-v4__accel: seed 1: -10, seed 2: -20, seed 3: -30; mean -20, 95% CI [-30, -10]: ends below\n" in (
        capsys.readouterr().out
    )
    # --ratio: finals over accel's mean final (1400): 1010 / 1400, 1420 / 1400, 1830 / 1400, 1400 / 1400
    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--ratio", "accel"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    assert "as a share of accel's mean final (1400), seed by seed:\n" in out
    assert "  Hopper-v4__arm: seed 1: 0.721, seed 2: 1.014, seed 3: 1.307, seed 4: 1.000; mean 1.011\n" in out
    assert "  Hopper-v4__accel: seed 1: 0.714, seed 2: 1.000, seed 3: 1.286; mean 1.000\n" in out
    # Unpaired, the seeds' spread (1000 to 1800) swamps the same +20: within noise.
    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--unpaired", "accel"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    assert "  Hopper-v4__arm: +15 (4 against 3 seeds), 95% CI [" in out and out.endswith(": level (difference within noise)\n")


def test_summarize_dip_against_the_source_accelerator_and_the_stage2_rule(paired, monkeypatch, capsys):
    from benchmarks import summarize

    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--paired", "accel", "--threshold", "300"])
    assert summarize.main() == 0
    out = capsys.readouterr().out
    # accel: its own accelerator's last eval at or before the switch (500 at 300); the transformer's switch eval 400
    assert (
        "  seed 1: switch at 300, transformer eval 400, accelerator's last eval 500 at 300; lowest transformer eval in the "
        "next 10000 steps 380 at 400 (95% of the transformer's switch eval, 76% of the accelerator's); rule: met\n" in out
    )
    # arm: no accelerator evals of its own; the accel run of the same seed (--source defaults to the --paired base)
    assert (
        "  seed 3: switch at 300, transformer eval 400, accelerator's last eval 500 at 300 (from Hopper-v4__accel seed 3); "
        "lowest transformer eval in the next 10000 steps 340 at 400 (85% of the transformer's switch eval, 68% of the "
        "accelerator's); rule: not met\n" in out
    )
    assert "seed 4: switch at 300, transformer eval 400, no accelerator eval (none in this run; see --source)" in out
    rule = "stage-2 rule (lowest transformer eval in the first 10000 stage-2 steps at least 90% of its switch eval): "
    assert out.count(rule + "met on 3 of 3 seeds, every seed") == 1  # accel
    assert out.count(rule + "met on 3 of 4 seeds, not every seed") == 1  # arm: seed 3 falls to 85%
    # Time to the threshold: CPU hours where the run logs charts/cpu_time (interpolated at the eval's step), else said.
    assert "Hopper-v4__arm seed 1: first transformer eval at or above it: step 400, 0.02 h wall, 0.35 h CPU" in out
    assert "Hopper-v4__accel seed 1: first transformer eval at or above it: step 300, 0.03 h wall, no CPU-time scalar" in out
    assert "seed 1: 1010 at 500 (0.03 h wall, 0.45 h CPU)" in out
    monkeypatch.setattr("sys.argv", ["summarize.py", str(paired), "--source", "nonexistent"])
    assert summarize.main() == 0
    assert "(from Hopper-v4__accel" not in capsys.readouterr().out
