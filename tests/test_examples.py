"""The runnable examples in examples/: each runs end to end in its quick mode and writes what
its docstring promises, with numbers that are probabilities where they should be."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def load(name: str):
    """Import ``examples/<name>.py`` as a module (examples are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_png(path: Path):
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 10_000, path


def is_probability(v) -> bool:
    return v is not None and math.isfinite(v) and 0.0 <= v <= 1.0


# ------------------------------------------------------------------------------------------------
def test_quickstart(tmp_path, capsys, monkeypatch):
    from perception.calibration import PerceptionCalibrator

    # As on a machine without the full track files: the simulator uses the packaged sample.
    monkeypatch.setattr("perception.scenes.eth_ucy._SHARED", tmp_path / "no-track-files")
    example = load("quickstart")
    assert example.main(["--quick", "--out", str(tmp_path / "fit")]) == 0
    printed = capsys.readouterr().out
    assert "Detected objects at t = 0" in printed and "Plan under budget 0.05" in printed
    assert "loaded back (identical maps)" in printed

    # The calibration was saved and loads back.
    saved = tmp_path / "fit" / "calibration.json"
    assert PerceptionCalibrator.load(saved).n_timesteps_ == 5
    assert_png(tmp_path / "fit" / "quickstart.png")

    summary = json.loads((tmp_path / "fit" / "quickstart.json").read_text())
    assert len(summary["candidates"]) == 26  # the paper's 25 plus braking
    assert summary["detections"]
    for d in summary["detections"]:
        assert is_probability(d["presence_uncal"]) and is_probability(d["presence_obj_cal"])
    for c in summary["candidates"]:
        for key in ("roq_uncal", "roq_obj_cal", "detected", "undetected"):
            assert is_probability(c[key]), (c["name"], key)
        # The ROQ combines the two parts as independent events.
        expected = 1 - (1 - c["detected"]) * (1 - c["undetected"])
        assert c["roq_obj_cal"] == pytest.approx(expected, abs=1e-9)
    plan = summary["plan"]
    assert plan["status"] in ("ok", "fallback")
    assert all(is_probability(plan[k]) for k in ("risk", "detected", "undetected"))
    assert max(plan["detected"], plan["undetected"]) <= plan["risk"] + 1e-12
    assert sum(plan["per_step"]) == pytest.approx(plan["risk"], abs=1e-9)
    if plan["status"] == "ok":
        assert plan["risk"] <= plan["budget"]
        # The plan is the candidate of most progress among those that meet the budget.
        feasible = [c for c in summary["candidates"] if c["roq_obj_cal"] <= plan["budget"]]
        assert plan["trajectory"] in {c["name"] for c in feasible}
        assert plan["progress"] == pytest.approx(max(c["progress"] for c in feasible))

    # Again with the saved calibration: nothing is fitted, the numbers are the same.
    assert example.main(["--quick", "--calibration", str(saved),
                         "--out", str(tmp_path / "load")]) == 0
    assert f"loaded {saved}" in capsys.readouterr().out
    again = json.loads((tmp_path / "load" / "quickstart.json").read_text())
    assert again["plan"] == summary["plan"]
    assert again["candidates"] == summary["candidates"]
    assert not (tmp_path / "load" / "calibration.json").exists()


def test_calibrate_your_model(tmp_path, capsys):
    from perception.calibration import PerceptionCalibrator
    from perception.io import open_dataset

    assert load("calibrate_your_model").main(["--quick", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "presence ECE" in printed

    ds = open_dataset(tmp_path / "my_model.zarr")
    assert len(ds) == 60 and ds.n_timesteps == 5 and len(set(ds.sequences)) == 6
    cal = PerceptionCalibrator.load(tmp_path / "calibration.json")
    report = json.loads((tmp_path / "calibration_report.json").read_text())
    # Fitted on the validation part only.
    assert cal.fit_summary_["n_frames"] == report["validation_frames"]
    assert report["validation_frames"] + report["test_frames"] == 60
    for name, row in report["presence"].items():
        for key in ("ece", "ece_equal_size", "brier", "mean_presence", "precision"):
            assert is_probability(row[key]), (name, key)
        assert row["nll"] >= 0 and row["detections"] > 0
    # The simulated model is overconfident; object-wise calibration removes most of it.
    assert report["presence"]["obj-cal t=0"]["ece"] < report["presence"]["uncal t=0"]["ece"]
    assert_png(tmp_path / "presence_reliability.png")


@pytest.mark.parametrize("planner", ["select", pytest.param("speed", marks=pytest.mark.slow)])
def test_risk_budget_sweep(tmp_path, capsys, planner):
    args = ["--quick", "--out", str(tmp_path), "--planner", planner]
    if planner != "select":  # the optimiser is slower: fewer frames, one method
        args += ["--frames", "30", "--methods", "obj-cal"]
    assert load("risk_budget_sweep").main(args) == 0
    assert "Risk sweep over" in capsys.readouterr().out

    doc = json.loads((tmp_path / "sweep.json").read_text())
    rows = doc["sweep"]
    methods = {r["method"] for r in rows}
    assert len(rows) == len(methods) * 5  # five budgets per method
    for r in rows:
        assert is_probability(r["rate"]) and is_probability(r["fallback_rate"])
        assert r["rate_lo"] <= r["rate"] <= r["rate_hi"]
        assert is_probability(r["mean_claimed"]) and r["mean_progress"] >= 0
        assert r["n"] == doc["settings"]["test_frames"]
    if planner == "select":
        # A larger budget only adds candidates: the fallback rate never grows.
        for m in methods:
            fb = [r["fallback_rate"] for r in rows if r["method"] == m]
            assert np.all(np.diff(fb) <= 1e-12), (m, fb)
    assert_png(tmp_path / "sweep.png")
    assert (tmp_path / "dataset.zarr").is_dir() and (tmp_path / "calibration.json").is_file()


def test_validate_against_logs(tmp_path, capsys):
    assert load("validate_against_logs").main(["--quick", "--out", str(tmp_path)]) == 0
    assert "Predicted collision probability vs logged collisions" in capsys.readouterr().out

    doc = json.loads((tmp_path / "validation_table.json").read_text())
    assert is_probability(doc["collision_rate"]) and doc["candidates"] == 26
    names = [r["predictor"] for r in doc["table"]]
    assert names == ["uncal cost map", "pw-cal cost map",
                     *(f"{m} ROQ {b}" for b in ("union", "boole")
                       for m in ("uncal", "pw-cal", "obj-cal"))]
    for r in doc["table"]:
        assert r["nll"] >= 0 and is_probability(r["brier"]) and is_probability(r["mean_prediction"])
        assert r["collision_rate"] == pytest.approx(doc["collision_rate"])
        for key in ("auc_pooled", "auc_mixed"):
            assert r[key] is None or is_probability(r[key])
    assert_png(tmp_path / "reliability.png")
    assert_png(tmp_path / "reliability_boole.png")


def test_your_own_planner(tmp_path, capsys):
    example = load("your_own_planner")
    out = tmp_path / "summary.json"
    assert example.main(["--quick", "--out", str(out)]) == 0
    assert "collision rate" in capsys.readouterr().out
    from calperun_plan.plan import planner_names

    assert example.NAME in planner_names()
    doc = json.loads(out.read_text())
    assert doc["frame"]["status"] == "ok" and doc["frame"]["risk"] <= 0.05
    for row in doc["sweep"]:
        assert is_probability(row["collision_rate"]) and is_probability(row["fallback_rate"])
        # Every plan the user's planner calls ok meets its budget by its exact claim.
        assert row["max_claimed_ok"] <= row["budget"] + 1e-9
        assert row["mean_progress"] > 0


def test_your_own_planner_validated_with_the_cli(tmp_path, capsys):
    """The example's planner, loaded by ``--plugin``, validated by ``calperun validate``."""
    from calperun_plan import cli

    out = tmp_path / "validation"
    argv = ["validate", "--planner", "lane-change", "--plugin",
            str(EXAMPLES / "your_own_planner.py"), "--simulate", "4", "--methods", "uncal",
            "--budgets", "0.05", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    assert "lane-change planner" in capsys.readouterr().out
    doc = json.loads((out / "validation.json").read_text())
    assert doc["settings"]["planner"] == "lane-change" and doc["settings"]["n_frames"] == 4
    row = next(r for r in doc["sweep"] if r["method"] == "uncal ROQ")
    assert row["n"] == 4 and is_probability(row["rate"])
    # Its ok plans meet the budget by their exact claim (ChanceConstraints.risk).
    assert row["n_ok"] > 0 and row["ok_mean_claimed"] <= 0.05 + 1e-9


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "argv"), [
    ("quickstart", ["--budget", "1.5"]),
    ("quickstart", ["--calibration", "no-such-file.json"]),
    ("calibrate_your_model", ["--validation-fraction", "0"]),
    ("risk_budget_sweep", ["--budgets", "0.01", "0"]),
    ("risk_budget_sweep", ["--planner", "no-such-planner"]),
    ("validate_against_logs", ["--frames", "1"]),
])
def test_bad_arguments_are_usage_errors(name, argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        load(name).main([*argv, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_default_output_folder_stays_out_of_the_repository(monkeypatch):
    repo = EXAMPLES.parent
    monkeypatch.chdir(repo)
    for name in ("quickstart", "calibrate_your_model", "risk_budget_sweep",
                 "validate_against_logs"):
        out = load(name).default_out()
        assert name in out.name
        assert not out.resolve().is_relative_to(repo.resolve())
