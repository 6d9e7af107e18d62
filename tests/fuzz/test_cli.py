"""Every ``calperun`` command, given bad arguments or an output it cannot write, fails with a
non-zero exit and one line on stderr that names the argument or path, and never a traceback.

Commands run in-process (``cli.main``); a few run as real processes to see exactly what a shell
sees. Every case fails before any real work, so the suite stays fast.
"""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from calperun_plan import cli

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Paths the cases refer to: a small dataset, files that are no store, no JSON, etc."""
    from perception.scenes import simulate_dataset

    root = tmp_path_factory.mktemp("cli-fuzz")
    ds = simulate_dataset(root / "ds.zarr", 6, source="synthetic", seed=0)
    (root / "file.txt").write_text("not a folder\n")
    (root / "binary.json").write_bytes(bytes(range(128, 256)) * 3)
    (root / "list.json").write_text("[1, 2, 3]")
    (root / "other.json").write_text(json.dumps({"format": "something else"}))
    (root / "empty").mkdir()
    return {"ds": str(ds), "file": str(root / "file.txt"), "bin": str(root / "binary.json"),
            "list": str(root / "list.json"), "other": str(root / "other.json"),
            "empty": str(root / "empty"), "missing": str(root / "missing"),
            "root": str(root)}


def run_cli(argv, capsys):
    """(exit status, stderr, stdout) of ``calperun argv`` run in-process."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse usage errors
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.err, captured.out


def assert_one_line_error(argv, code, err, out, *names):
    command = argv[0]
    assert code not in (0, None), (argv, out)
    assert "Traceback" not in err + out
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"calperun {command}: error: "), lines[0]
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def fill(argv, files):
    return [a.format(**files) for a in argv]


# ------------------------------------------------------------------------------------------------
# (argv, what the message must name). "{x}" is a path of the ``files`` fixture.
WRITES = {"demo": ["--quick"], "evaluate": ["--dataset", "{ds}"], "validate": ["--dataset", "{ds}"],
          "sweep": ["--dataset", "{ds}"]}

CASES = [
    # demo
    (["demo", "--frames", "5"], ["--frames"]),
    (["demo", "--frames", "-3"], ["--frames"]),
    (["demo", "--frames", "abc"], ["--frames"]),
    (["demo", "--quick", "--frames", "22"], ["--frames"]),  # 5 drives of 4: too few
    (["demo", "--seed", "-1"], ["--seed"]),
    (["demo", "--planner", "no-such"], ["--planner"]),
    (["demo", "--bound", "max"], ["--bound"]),
    (["demo", "--no-such-option"], ["--no-such-option"]),
    (["demo", "--progress", "--no-progress"], ["--progress"]),
    # simulate
    (["simulate", "--frames", "0", "--out", "{root}/x.zarr"], ["--frames"]),
    (["simulate", "--frames", "nan", "--out", "{root}/x.zarr"], ["--frames"]),
    (["simulate", "--seed", "-1", "--out", "{root}/x.zarr"], ["--seed"]),
    (["simulate", "--source", "nuscenes", "--out", "{root}/x.zarr"], ["--source"]),
    (["simulate", "--frames", "2"], ["--out"]),
    (["simulate", "--frames", "2", "--out", "{ds}"], ["--out", "{ds}", "--overwrite"]),
    (["simulate", "--frames", "2", "--out", "{file}/x.zarr"], ["--out", "{file}"]),
    (["simulate", "--frames", "2", "--out", ""], ["--out", "must name"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{bin}"],
     ["--settings", "{bin}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{file}"],
     ["--settings", "{file}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{list}"],
     ["--settings"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{other}"],
     ["--settings", "{other}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{missing}"],
     ["--settings", "{missing}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--settings", "{empty}"],
     ["--settings", "{empty}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--data-dir", "{file}"],
     ["--data-dir", "{file}"]),
    (["simulate", "--frames", "2", "--out", "{root}/x.zarr", "--data-dir", "{missing}"],
     ["--data-dir", "{missing}"]),
    # evaluate
    (["evaluate", "--out", "{root}/ev"], ["--dataset"]),
    (["evaluate", "--dataset", "{missing}", "--out", "{root}/ev"], ["--dataset", "{missing}"]),
    (["evaluate", "--dataset", "{file}", "--out", "{root}/ev"], ["--dataset", "{file}"]),
    (["evaluate", "--dataset", "{empty}", "--out", "{root}/ev"], ["--dataset", "{empty}"]),
    (["evaluate", "--dataset", "{bin}", "--out", "{root}/ev"], ["--dataset", "{bin}"]),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev", "--validation-fraction", "nan"],
     ["--validation-fraction"]),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev", "--validation-fraction", "1"],
     ["--validation-fraction"]),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev", "--bins", "0"], ["--bins"]),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev", "--seed", "-2"], ["--seed"]),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev", "--undetected-fit", "some"],
     ["--undetected-fit"]),
    (["evaluate", "--dataset", "{ds}", "--data", "{ds}", "--out", "{root}/ev"], ["--data"]),
    # ingest
    (["ingest"], ["source"]),  # its nuscenes options: tests/calperun_plan/test_ingest_cli.py
    # plan
    (["plan", "--budget", "nan", "--plot", ""], ["--budget"]),
    (["plan", "--budget", "0", "--plot", ""], ["--budget"]),
    (["plan", "--budget", "1.5", "--plot", ""], ["--budget"]),
    (["plan", "--budget", "0.1.2", "--plot", ""], ["--budget"]),
    (["plan", "--objects", "-1", "--plot", ""], ["--objects"]),
    (["plan", "--seed", "-1", "--plot", ""], ["--seed"]),
    (["plan", "--frame", "-1", "--plot", ""], ["--frame"]),
    (["plan", "--planner", "astar", "--plot", ""], ["--planner"]),
    (["plan", "--method", "calibrated", "--plot", ""], ["--method"]),
    (["plan", "--method", "obj-cal", "--plot", ""], ["--dataset"]),
    (["plan", "--dataset", "{ds}", "--frame", "999", "--plot", ""], ["--frame"]),
    (["plan", "--dataset", "{missing}", "--plot", ""], ["--dataset", "{missing}"]),
    (["plan", "--dataset", "{file}", "--plot", ""], ["--dataset", "{file}"]),
    (["plan", "--dataset", "{ds}", "--method", "obj-cal", "--plot", ""], ["--calibration"]),
    (["plan", "--dataset", "{ds}", "--method", "obj-cal", "--calibration", "{bin}",
      "--plot", ""], ["--calibration", "{bin}"]),
    (["plan", "--dataset", "{ds}", "--method", "obj-cal", "--calibration", "{other}",
      "--plot", ""], ["--calibration", "{other}"]),
    (["plan", "--dataset", "{ds}", "--method", "obj-cal", "--calibration", "{missing}",
      "--plot", ""], ["--calibration", "{missing}"]),
    (["plan", "--plot", "{file}/plan.png"], ["--plot", "{file}"]),
    (["plan", "--plot", "{empty}"], ["--plot", "{empty}"]),
]
for _command in ("validate", "sweep"):
    CASES += [
        ([_command, "--out", "{root}/v"], ["--dataset", "--simulate"]),
        ([_command, "--dataset", "{ds}", "--simulate", "5"], ["--dataset", "--simulate"]),
        ([_command, "--simulate", "0"], ["--simulate"]),
        ([_command, "--simulate", "-5"], ["--simulate"]),
        ([_command, "--simulate", "many"], ["--simulate"]),
        ([_command, "--dataset", "{ds}", "--confidence", "nan"], ["--confidence"]),
        ([_command, "--dataset", "{ds}", "--confidence", "1"], ["--confidence"]),
        ([_command, "--dataset", "{ds}", "--validation-fraction", "inf"],
         ["--validation-fraction"]),
        ([_command, "--dataset", "{ds}", "--budgets", "0.1", "0"], ["--budgets"]),
        ([_command, "--dataset", "{ds}", "--budgets", "nan"], ["--budgets"]),
        ([_command, "--dataset", "{ds}", "--budgets"], ["--budgets"]),
        ([_command, "--dataset", "{ds}", "--seed", "-1"], ["--seed"]),
        ([_command, "--dataset", "{ds}", "--methods", "obj-cal", "magic"], ["--methods"]),
        ([_command, "--dataset", "{missing}"], ["--dataset", "{missing}"]),
        ([_command, "--dataset", "{empty}"], ["--dataset", "{empty}"]),
        ([_command, "--dataset", "{ds}", "--calibration", "{bin}"], ["--calibration", "{bin}"]),
        ([_command, "--dataset", "{ds}", "--calibration", "{list}"],
         ["--calibration", "{list}"]),
        ([_command, "--dataset", "{ds}", "--planner", "rrt"], ["--planner"]),
        ([_command, "--dataset", "{ds}", "--conformal", "0"], ["--conformal", "(0, 1)"]),
        ([_command, "--dataset", "{ds}", "--conformal", "1"], ["--conformal", "(0, 1)"]),
        ([_command, "--dataset", "{ds}", "--conformal", "nan"], ["--conformal"]),
        ([_command, "--dataset", "{ds}", "--conformal", "x"], ["--conformal"]),
        ([_command, "--dataset", "{ds}", "--conformal", "0.1", "--conformal-fraction", "1"],
         ["--conformal-fraction"]),
        ([_command, "--dataset", "{ds}", "--conformal", "0.1", "--planner", "speed"],
         ["--conformal", "select"]),
        ([_command, "--dataset", "{ds}", "--presets", "dense-crowd"], ["--presets"]),
        ([_command, "--simulate", "4", "--presets", "rush-hour"], ["--presets"]),
        ([_command, "--simulate", "4", "--sequence-length", "0"], ["--sequence-length"]),
    ]
# Outputs that cannot be written: a file where the folder should be, a folder under a file.
for _command, _args in WRITES.items():
    CASES += [([_command, *_args, "--out", ""], ["--out", "must name"]),
              ([_command, *_args, "--out", "{file}"], ["--out", "{file}"]),
              ([_command, *_args, "--out", "{file}/below"], ["--out", "{file}"])]


@pytest.mark.parametrize(("argv", "names"), CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_input_is_one_line_naming_it(argv, names, files, capsys):
    argv, names = fill(argv, files), fill(names, files)
    code, err, out = run_cli(argv, capsys)
    assert_one_line_error(argv, code, err, out, *names)


def test_every_command_is_covered():
    covered = {argv[0] for argv, _ in CASES}
    assert covered == set(cli.command_modules())


@pytest.mark.parametrize("command", sorted(WRITES))
def test_unwritable_output_folder(command, files, capsys, monkeypatch, tmp_path):
    """A folder the process may not write into (imitated, since root may write anywhere)."""
    from calperun_plan.commands import _common

    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(_common, "_is_writable", lambda p: Path(p) != locked)
    for out in (locked, locked / "new"):
        argv = fill([command, *WRITES[command], "--out", str(out)], files)
        code, err, stdout = run_cli(argv, capsys)
        assert_one_line_error(argv, code, err, stdout, "--out", str(locked), "not writable")
    assert not any(locked.iterdir())


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs a user that file permissions apply to")
def test_read_only_folder(files, capsys, tmp_path):
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        argv = ["plan", "--plot", str(locked / "p.png")]
        code, err, out = run_cli(argv, capsys)
        assert_one_line_error(argv, code, err, out, "--plot", str(locked))
    finally:
        locked.chmod(0o755)


def test_truncated_store_names_store_and_array(files, capsys, tmp_path):
    """A store with a chunk missing: the message names the store's path and the array."""
    broken = tmp_path / "broken.zarr"
    shutil.copytree(files["ds"], broken)
    chunk = next(p for p in sorted((broken / "probs").rglob("*")) if p.is_file()
                 and p.name != "zarr.json")
    chunk.unlink()
    argv = ["plan", "--dataset", str(broken), "--plot", ""]
    code, err, out = run_cli(argv, capsys)
    assert_one_line_error(argv, code, err, out, "--dataset", str(broken), "probs")


def test_corrupted_chunk_names_the_store(files, capsys, tmp_path):
    """A chunk whose bytes were overwritten fails its checksum when the frame is read."""
    broken = tmp_path / "corrupt.zarr"
    shutil.copytree(files["ds"], broken)
    chunk = next(p for p in sorted((broken / "probs").rglob("*")) if p.is_file()
                 and p.name != "zarr.json")
    chunk.write_bytes(bytes(range(100)))
    argv = ["plan", "--dataset", str(broken), "--frame", "0", "--plot", ""]
    code, err, out = run_cli(argv, capsys)
    assert_one_line_error(argv, code, err, out, str(broken))


# ------------------------------------------------------------------------------------------------
# How main reports what the library raises while running.
@pytest.mark.parametrize(("error", "status", "names"), [
    (ValueError("frames must lie in [0, 3], got\nvalues in [0, 9]"), 2, ["frames", "[0, 9]"]),
    (TypeError("calibrator must be a PerceptionCalibrator"), 2, ["calibrator"]),
    (PermissionError(13, "Permission denied", "/data/run/report.md"), 1,
     ["Permission denied", "/data/run/report.md"]),
    (OSError(28, "No space left on device", "sim.zarr/probs/c/0"), 1,
     ["No space left", "sim.zarr/probs"]),
    (RuntimeError("solver exploded"), 1, ["RuntimeError", "solver exploded"]),
    (KeyboardInterrupt(), 130, ["interrupted"]),
])
def test_errors_while_running_are_one_line(error, status, names, capsys, monkeypatch):
    from calperun_plan.commands import plan

    def fail(args):
        raise error

    monkeypatch.delenv("CALPERUN_TRACEBACK", raising=False)
    monkeypatch.setattr(plan, "run", fail)
    argv = ["plan", "--plot", ""]
    code, err, out = run_cli(argv, capsys)
    assert code == status
    assert_one_line_error(argv, code, err, out, *names)


# ------------------------------------------------------------------------------------------------
# Properties: any value outside an option's range, or no number at all, is refused by name.
def _number(text):
    try:
        return float(text)
    except ValueError:
        return None


def _integer(text):
    try:
        return int(text)
    except ValueError:
        return None


def _at_least(minimum):
    def accepted(text):
        i = _integer(text)
        return i is not None and i >= minimum
    return accepted


def _in_open_unit(text):
    x = _number(text)
    return x is not None and math.isfinite(x) and 0 < x < 1


# (argv before the value, option, whether a value would be accepted): the acceptance rules
# are written here from the documented ranges, independently of the CLI's checks.
OPTIONS = [
    (["plan", "--plot", ""], "--budget", _in_open_unit),
    (["plan", "--plot", ""], "--objects", _at_least(0)),
    (["plan", "--plot", ""], "--seed", _at_least(0)),
    (["validate", "--dataset", "{ds}"], "--confidence", _in_open_unit),
    (["sweep", "--dataset", "{ds}"], "--validation-fraction", _in_open_unit),
    (["sweep", "--dataset", "{ds}"], "--budgets", _in_open_unit),
    (["sweep"], "--simulate", _at_least(1)),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev"], "--bins", _at_least(1)),
    (["evaluate", "--dataset", "{ds}", "--out", "{root}/ev"], "--validation-fraction",
     _in_open_unit),
    (["demo"], "--frames", _at_least(40)),
    (["simulate", "--out", "{root}/never.zarr"], "--frames", _at_least(1)),
]

VALUES = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-0", "0", "1", "-1", "1e308", "1e-320", "0x10",
                     "", " ", "1,5", "½", "0.5.5", "True"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**12, max_value=10**3).map(str),
    st.text(max_size=12),
)


@pytest.mark.parametrize(("before", "option", "accepted"), OPTIONS,
                         ids=[f"{o[0][0]} {o[1]}" for o in OPTIONS])
@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=VALUES)
def test_out_of_range_values_are_refused_by_name(before, option, accepted, value, files,
                                                 capsys):
    assume(not accepted(value))
    argv = [*fill(before, files), f"{option}={value}"]  # "=": values may start with "-"
    code, err, out = run_cli(argv, capsys)
    assert_one_line_error(argv, code, err, out, option)


# ------------------------------------------------------------------------------------------------
# As a shell sees it: the real process, its exit status and its whole stderr.
@pytest.mark.parametrize(("argv", "status", "names"), [
    (["plan", "--budget", "nan", "--plot", ""], 2, ["--budget"]),
    (["simulate", "--frames", "-3", "--out", "x.zarr"], 2, ["--frames"]),
    (["validate", "--dataset", "no-such.zarr"], 2, ["--dataset", "no-such.zarr"]),
])
def test_real_process_prints_one_line(argv, status, names, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    env.pop("CALPERUN_TRACEBACK", None)
    proc = subprocess.run([sys.executable, "-m", "calperun_plan.cli", *argv], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == status, proc.stderr
    assert_one_line_error(argv, proc.returncode, proc.stderr, proc.stdout, *names)
    assert not any(tmp_path.iterdir())  # nothing written
