"""The ``calperun`` parser: one name per thing, choices from their one home, deprecated names
that still work, progress bars only on a terminal, a fast ``--help``; the plan command and its
figure. (Bad input of every command: tests/fuzz/test_cli.py.)"""

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgba

from calperun_plan import cli
from calperun_plan.commands._common import progress_enabled

REPO = Path(__file__).resolve().parents[2]
#: Modules ``calperun --help`` must not import (solvers, plotting, parallelism, the store, and
#: scipy.stats: the validation stack that made ``--help`` take twice the package import).
HEAVY = ("cvxpy", "casadi", "matplotlib", "dask", "distributed", "torch", "zarr", "sklearn",
         "scipy.stats")


def subparsers(parser=None):
    parser = parser or cli.build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return action.choices


def option(command: str, flag: str, parser=None):
    return next(a for a in subparsers(parser)[command]._actions if flag in a.option_strings)


def test_help_imports_no_heavy_module():
    code = ("import json, sys\nfrom calperun_plan.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)), "
            "file=sys.stderr)")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # cwd: "python -c" puts the working folder first on sys.path.
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stderr.strip().splitlines()[-1]) == []
    for command in cli.command_modules():
        assert command in proc.stdout


def test_every_command_module_is_listed_once():
    # The listing of `calperun --help` is a table, so that it imports no command module: a
    # command module missing from it could never run, an entry without a module would crash.
    import pkgutil

    from calperun_plan import commands

    found = {m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")}
    assert set(commands.SUMMARIES) == found
    for name in found:
        assert not hasattr(cli.command_module(name), "HELP"), name  # one home for the summary


def test_only_the_command_run_gets_its_arguments():
    parser = cli.build_parser(only=("plan",))
    commands = subparsers(parser)
    assert set(commands) == set(cli.command_modules())
    assert any("--budget" in a.option_strings for a in commands["plan"]._actions)
    assert not any("--budgets" in a.option_strings for a in commands["sweep"]._actions)


# ------------------------------------------------------------------------------------------------
def test_choices_come_from_their_one_home(monkeypatch):
    from calperun_plan import plan as registry
    from calperun_plan.demo import BUDGETS
    from calperun_plan.risk import BOUNDS
    from calperun_plan.validate import DEFAULT_BUDGETS
    from perception.calibration import METHODS, PAPER_METHODS
    from perception.scenes.simulator import SOURCES

    monkeypatch.setitem(registry._PLANNERS, "my-planner", lambda *a, **k: None)
    parser = cli.build_parser()
    for command in ("demo", "plan", "validate", "sweep"):
        assert list(option(command, "--planner", parser).choices) == registry.planner_names()
        assert "my-planner" in option(command, "--planner", parser).choices
        assert tuple(option(command, "--bound", parser).choices) == BOUNDS
    for command in ("validate", "sweep"):
        assert tuple(option(command, "--methods", parser).choices) == METHODS
        assert tuple(option(command, "--methods", parser).default) == PAPER_METHODS
        assert tuple(option(command, "--budgets", parser).default) == DEFAULT_BUDGETS
        assert tuple(option(command, "--source", parser).choices) == SOURCES
    assert tuple(option("plan", "--method", parser).choices) == METHODS
    assert tuple(option("simulate", "--source", parser).choices) == SOURCES
    assert BUDGETS == DEFAULT_BUDGETS


@pytest.mark.parametrize(("argv", "dest", "value", "new"), [
    (["evaluate", "--data", "d.zarr", "--out", "o"], "dataset", "d.zarr", "--dataset"),
    (["simulate", "--out", "o.zarr", "--quiet"], "progress", False, "--no-progress"),
    (["validate", "--dataset", "d", "--calibration-fraction", "0.4"], "validation_fraction",
     0.4, "--validation-fraction"),
    (["sweep", "--dataset", "d", "--calibration-fraction", "0.4"], "validation_fraction",
     0.4, "--validation-fraction"),
])
def test_deprecated_names_still_work_and_say_so(argv, dest, value, new, capsys):
    args = cli.build_parser().parse_args(argv)
    assert getattr(args, dest) == value
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "deprecated" in err and new in err
    old = next(a for a in argv if a.startswith("--") and a not in (
        "--out", "--dataset"))
    help_text = subparsers()[argv[0]].format_help()
    assert not re.search(re.escape(old) + r"(?![\w-])", help_text)  # hidden from --help


def test_one_dataset_option_name():
    parser = cli.build_parser()
    for command in ("evaluate", "plan", "validate", "sweep"):
        assert option(command, "--dataset", parser).dest == "dataset"
    for command in ("evaluate", "validate", "sweep"):
        assert option(command, "--validation-fraction", parser).dest == "validation_fraction"


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


@pytest.mark.parametrize("command", ["demo", "simulate", "evaluate", "validate", "sweep"])
def test_progress_bars_only_on_a_terminal_unless_asked(command, monkeypatch):
    required = {"simulate": ["--out", "x"], "evaluate": ["--dataset", "d", "--out", "x"]}
    parser = cli.build_parser()
    base = [command, *required.get(command, [])]
    for tty in (True, False):
        monkeypatch.setattr(sys, "stderr", _Stream(tty))
        assert progress_enabled(parser.parse_args(base)) is tty
        assert progress_enabled(parser.parse_args([*base, "--no-progress"])) is False
        assert progress_enabled(parser.parse_args([*base, "--progress"])) is True


def test_readme_quick_start_demo_options_parse():
    args = cli.build_parser().parse_args(["demo", "--no-progress"])
    assert args.out == "demo-output" and args.func.__module__ == "calperun_plan.commands.demo"


# ------------------------------------------------------------------------------------------------
def _generated_plan(seed: int, budget: float):
    import perception
    from calperun_plan.commands.plan import plan_frame
    from perception.scenes.generators import walking_frame

    perc = perception.perceive(walking_frame(np.random.default_rng(seed), 8))
    return plan_frame(perc, budget=budget)


def test_plan_command_prints_the_plan_it_draws(tmp_path, capsys):
    budget = 0.1
    path = tmp_path / "sub" / "p.png"
    assert cli.main(["plan", "--seed", "3", "--budget", str(budget), "--plot", str(path)]) == 0
    out = capsys.readouterr().out
    report = _generated_plan(3, budget)
    plan = report.plan
    assert f"plan: {plan.trajectory.name} status={plan.status} risk={plan.risk.total:.4g}" in out
    rows = {line.strip().split("  ")[0]: line for line in out.splitlines()
            if line.strip().startswith(("v=", "braking"))}
    assert len(rows) == 26
    for t, r in zip(report.corridors.trajectories, report.risks):
        mark = rows[t.name].rstrip()
        if t is plan.trajectory:
            assert mark.endswith("<-")
        else:
            assert mark.endswith("ok") == (r.total <= budget), t.name
    if plan.status == "ok":  # the rule of selection: most progress within the budget
        within = [t.progress for t, r in zip(report.corridors.trajectories, report.risks)
                  if r.total <= budget]
        assert plan.progress == pytest.approx(max(within))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_plan_draws_every_candidate_and_its_risk():
    from calperun_plan.plots import plot_plan

    report = _generated_plan(5, 0.05)
    fig = plot_plan(report.perception, report.plan, report.corridors, report.risks,
                    title="frame")
    bev, bars = fig.axes[:2]
    n_det = len(report.perception.objects(0))
    # Candidates, the plan's outline and poses, one ellipse per detection, the ego box.
    assert len(bev.lines) == 26 + 2 + n_det + 1
    heights = np.array([p.get_height() for p in bars.patches])
    risks = np.array([r.total for r in report.risks])
    np.testing.assert_allclose(heights, np.maximum(risks, 1e-6))
    chosen = report.corridors.trajectories.index(report.plan.trajectory)
    red = [i for i, p in enumerate(bars.patches) if p.get_facecolor() == to_rgba("tab:red")]
    assert red == [chosen]
    assert fig.get_suptitle() == "frame"


def test_plot_plan_rejects_mismatched_input():
    from calperun_plan.plots import plot_plan

    report = _generated_plan(5, 0.05)
    with pytest.raises(ValueError, match="risks"):
        plot_plan(report.perception, report.plan, report.corridors, report.risks[:-1])
    with pytest.raises(TypeError, match="plan"):
        plot_plan(report.perception, "plan", report.corridors, report.risks)
    with pytest.raises(TypeError, match="corridors"):
        plot_plan(report.perception, report.plan, list(report.corridors.trajectories),
                  report.risks)


@pytest.mark.parametrize("command", ["demo", "evaluate", "validate", "sweep"])
def test_cluster_options_are_exclusive_and_checked(command, capsys):
    parser = cli.build_parser(only=(command,))
    with pytest.raises(SystemExit):
        parser.parse_args([command, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_sweep_on_a_local_cluster_writes_what_the_serial_run_writes(tmp_path, capsys):
    """``--workers`` changes where frames are computed, never what is written."""
    pytest.importorskip("distributed")
    from perception.scenes import SimulatorSettings, simulate_dataset

    store = tmp_path / "ds.zarr"
    simulate_dataset(store, 12, seed=5, settings=SimulatorSettings(sequence_length=3))
    common = ["sweep", "--dataset", str(store), "--methods", "uncal", "--budgets", "0.01", "0.1",
              "--no-progress"]
    assert cli.main([*common, "--out", str(tmp_path / "serial")]) == 0
    assert cli.main([*common, "--out", str(tmp_path / "cluster"), "--workers", "1"]) == 0
    capsys.readouterr()
    serial, cluster = (json.loads((tmp_path / name / "sweep.json").read_text())
                       for name in ("serial", "cluster"))
    assert serial == cluster and serial["sweep"]
    assert cli.main([*common, "--out", str(tmp_path / "bad"), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_evaluate_on_a_store_of_two_classes_evaluates_each_class_on_its_layer(tmp_path):
    # Each class is fitted and judged on its own layer: its calibration records the class and
    # its metrics count the detections of that layer only (vehicles are far fewer).
    from perception.calibration import PerceptionCalibrator
    from perception.scenes import SimulatorSettings, VehicleSettings, simulate_dataset

    settings = SimulatorSettings(sequence_length=4, vehicles=VehicleSettings())
    store = simulate_dataset(tmp_path / "mixed.zarr", 24, seed=1, settings=settings)
    out = tmp_path / "ev"
    assert cli.main(["evaluate", "--dataset", str(store), "--out", str(out), "--no-roq",
                     "--validation-fraction", "0.5", "--no-progress"]) == 0
    detections = {}
    for name in ("pedestrian", "vehicle"):
        cal = PerceptionCalibrator.load(out / name / "calibration.json")
        assert cal.object_class.name == name
        metrics = json.loads((out / name / "metrics.json").read_text())
        detections[name] = metrics["split"]["test_frames"], cal.fit_summary_["timesteps"][0][
            "detections"]
    assert detections["vehicle"][1] < detections["pedestrian"][1]
    with pytest.raises(SystemExit):
        cli.main(["evaluate", "--dataset", str(store), "--out", str(out), "--object-class",
                  "bicycle"])
