"""The demo pipeline: settings validation, and (slow) a reproducible end-to-end run."""

import json
import math

import pytest

from calperun_plan.demo import QUICK, DemoSettings, _markdown, run_demo


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(n_frames=10), "n_frames"),
        (dict(validation_fraction=1.0), "validation_fraction"),
        (dict(n_frames=30, sequence_length=10), "at least 4 drives"),
        (dict(budgets=(0.1, 1.0)), "budgets"),
    ],
)
def test_bad_settings_are_rejected(tmp_path, changes, match):
    import dataclasses

    with pytest.raises(ValueError, match=match):
        run_demo(tmp_path, dataclasses.replace(QUICK, **changes), progress=False,
                 echo=lambda m: None)


def test_settings_must_be_demo_settings(tmp_path):
    with pytest.raises(ValueError, match="settings must be a DemoSettings"):
        run_demo(tmp_path, {"n_frames": 100}, progress=False, echo=lambda m: None)


def test_markdown_table_formats_missing_values():
    text = _markdown(["a", "b"], [["x", 0.5], ["y", math.nan]])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| x | 0.5 |", "| y | – |"]


@pytest.mark.slow
def test_demo_is_reproducible_and_writes_its_report(tmp_path):
    settings = DemoSettings(n_frames=80, sequence_length=5, budgets=(0.01, 0.1))
    runs = [run_demo(tmp_path / name, settings, progress=False, echo=lambda m: None)
            for name in ("a", "b")]
    a, b = (json.loads((r.out_dir / "planning" / "validation.json").read_text()) for r in runs)
    assert a == b
    metrics = [json.loads((r.out_dir / "calibration" / "metrics.json").read_text())
               for r in runs]
    assert metrics[0] == metrics[1]
    report = (runs[0].out_dir / "report.md").read_text()
    for heading in ("## 1. Calibration", "## 2. Trajectory collision probability",
                    "## 3. Risk-budget sweep"):
        assert heading in report
    for path in runs[0].files.values():
        assert path.exists() and path.stat().st_size > 0
    # Every probability the sweep reports is one.
    for row in a["sweep"]:
        for key in ("rate", "mean_claimed", "fallback_rate"):
            assert 0.0 <= row[key] <= 1.0
