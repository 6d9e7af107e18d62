"""The demo pipeline: settings validation, a small end-to-end run whose report is checked
against the arrays it wrote, and (slow) reproducibility."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import stats

from calperun_plan.demo import QUICK, DemoSettings, _markdown, check_settings, run_demo
from calperun_plan.sweep import ORACLE

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(n_frames=10), "n_frames"),
        (dict(validation_fraction=1.0), "validation_fraction"),
        (dict(validation_fraction=math.nan), "validation_fraction"),
        (dict(n_frames=30, sequence_length=10), "at least 6 drives"),
        (dict(n_frames=30, sequence_length=10, conformal_delta=None), "at least 4 drives"),
        (dict(conformal_delta=1.0), "conformal_delta"),
        (dict(conformal_fraction=0.0), "conformal_fraction"),
        (dict(conformal_methods=("cost map",)), "conformal_methods"),
        (dict(presets=("rush-hour",)), "presets"),
        (dict(presets=()), "presets"),
        (dict(budgets=(0.1, 1.0)), "budgets"),
        (dict(budgets=()), "budgets"),
        (dict(seed=-1), "seed"),
        (dict(planner="no-such-planner"), "planner"),
        (dict(bound="max"), "bound"),
    ],
)
def test_bad_settings_are_rejected_before_anything_is_written(tmp_path, changes, match):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=match):
        run_demo(out, dataclasses.replace(QUICK, **changes), progress=False,
                 echo=lambda m: None)
    assert not out.exists()


@pytest.mark.parametrize("changes, match", [(dict(n_frames=100.0), "n_frames"),
                                            (dict(seed="0"), "seed")])
def test_settings_of_the_wrong_type_are_type_errors(changes, match):
    with pytest.raises(TypeError, match=match):
        check_settings(dataclasses.replace(QUICK, **changes))


def test_settings_must_be_demo_settings(tmp_path):
    with pytest.raises(TypeError, match="settings must be a DemoSettings"):
        run_demo(tmp_path, {"n_frames": 100}, progress=False, echo=lambda m: None)


def test_planner_choices_come_from_the_registry(monkeypatch):
    from calperun_plan import plan as registry

    monkeypatch.setitem(registry._PLANNERS, "my-planner", lambda *a, **k: None)
    assert check_settings(dataclasses.replace(QUICK, planner="my-planner")).planner == \
        "my-planner"


def test_markdown_table_formats_missing_values():
    text = _markdown(["a", "b"], [["x", 0.5], ["y", math.nan]])
    assert text.splitlines() == ["| a | b |", "|---|---|", "| x | 0.5 |", "| y | – |"]


def _clopper_pearson(k: int, n: int, confidence: float) -> tuple[float, float]:
    """The exact interval from the beta quantiles, written out here independently."""
    alpha = 1 - confidence
    lo = 0.0 if k == 0 else stats.beta(k, n - k + 1).ppf(alpha / 2)
    hi = 1.0 if k == n else stats.beta(k + 1, n - k).ppf(1 - alpha / 2)
    return lo, hi


def test_small_demo_run_reports_what_it_wrote(tmp_path):
    """The whole pipeline on 24 frames (about 15 s): every file it names exists and is valid,
    and every number of the report agrees with the dataset and arrays it wrote."""
    from calperun_plan.select import paper_candidates
    from perception.calibration import MultiClassCalibrator
    from perception.io import open_dataset

    settings = DemoSettings(n_frames=24, sequence_length=4, validation_fraction=0.5,
                            budgets=(0.05, 0.2))
    echoed = []
    result = run_demo(tmp_path / "demo", settings, progress=False, echo=echoed.append)
    out = result.out_dir
    for stage in ("[1/4]", "[2/4]", "[3/4]", "[4/4]"):
        assert any(line.startswith(stage) for line in echoed), stage

    # Files: present, non-empty, of their kind.
    assert set(result.timings) == {"simulate", "calibrate", "plan", "conformal", "report"}
    for name, path in result.files.items():
        assert path.is_file() and path.stat().st_size > 0, name
        if path.suffix == ".png":
            assert path.read_bytes()[:8] == PNG_SIGNATURE, name
        elif path.suffix == ".json":
            json.loads(path.read_text())

    # The dataset: 24 frames in 6 drives, split by drive; mixed traffic (drive 3) among the
    # pedestrian-only presets, so every frame holds both classes.
    ds = open_dataset(out / "dataset")
    assert len(ds) == 24 and len(set(ds.sequences)) == 6
    assert ds.classes == ("pedestrian", "vehicle")
    cars = [sum(len(c) for c in ds[i].for_class("vehicle").gt_objects) for i in range(24)]
    mixed = [i for i in range(24) if ds.sequences[i].startswith("mixed-traffic/")]
    assert mixed == [12, 13, 14, 15] and all(cars[i] > 0 for i in mixed)
    assert not any(cars[i] for i in range(24) if i not in mixed)  # a road without cars
    cal = result.calibration
    val, test = cal.validation_frames, cal.test_frames
    assert len(val) + len(test) == 24 and not set(val) & set(test)
    assert not {ds.sequences[i] for i in val} & {ds.sequences[i] for i in test}
    split = json.loads((out / "calibration" / "metrics.json").read_text())["split"]
    assert (split["validation_frames"], split["test_frames"]) == (len(val), len(test))
    saved = MultiClassCalibrator.load(result.files["calibration_calibration"])
    assert saved.classes == ds.classes
    for c in saved.calibrators:  # every class fitted on the validation drives only
        assert c.fit_summary_["n_frames"] == len(val)
    for name in ds.classes:
        per_class = json.loads((out / "calibration" / name / "metrics.json").read_text())
        assert per_class["split"] == split

    # The guarantee: fitted on test drives of the calibration comparison split off by drive;
    # the planning sweep runs on the other test drives.
    from calperun_plan.conformal_sweep import guarantees_from_dict

    gdoc = json.loads(result.files["planning_guarantee"].read_text())
    assert gdoc == json.loads(result.files["calibration_guarantee"].read_text())
    assert result.files["calibration_guarantee"].name == "calibration.guarantee.json"
    guarantees = guarantees_from_dict(gdoc)
    assert list(guarantees) == list(settings.conformal_methods)
    g_frames, plan_frames = gdoc["guarantee_frames"], gdoc["test_frames"]
    assert sorted(g_frames + plan_frames) == sorted(test.tolist())
    assert not {ds.sequences[i] for i in g_frames} & {ds.sequences[i] for i in plan_frames}

    # The planning arrays: the planning test frames, 26 candidates, and a sweep summary that
    # follows from the per-frame outcomes.
    doc = json.loads(result.files["planning_json"].read_text())
    arrays = np.load(result.files["planning_npz"])
    assert arrays["frames"].tolist() == plan_frames
    labels = arrays["labels"]
    braking = paper_candidates().braking_index
    assert labels.shape == (len(plan_frames), 26)
    assert doc["settings"]["budgets"] == list(settings.budgets)
    rows = doc["sweep"]
    # 3 ROQ methods + 2 cost maps + 2 conformal rows, then the oracle, per budget
    assert len(rows) == 8 * len(settings.budgets)
    assert [r["method"] for r in rows[-len(settings.budgets):]] == [ORACLE] * len(
        settings.budgets)
    confidence = doc["settings"]["confidence"]
    for r in rows:
        b = settings.budgets.index(r["budget"])
        # the oracle's choice does not depend on the budget: one row per frame
        hit, fb = (arrays[f"sweep/{kind}/{r['method']}"] for kind in ("collided", "fallback"))
        if r["method"] != ORACLE:
            hit, fb = hit[b], fb[b]
        assert r["n"] == len(plan_frames) and r["collisions"] == int(hit.sum())
        assert r["n_ok"] == int((~fb).sum())
        assert r["fallback_rate"] == pytest.approx(fb.mean())
        # A fallback plan is the braking trajectory: it collides when braking does.
        assert np.array_equal(hit[fb], labels[fb, braking].astype(bool))
        if r["method"].endswith("ROQ"):  # ok plans claim what the budget allows
            claimed = arrays[f"sweep/claimed/{r['method']}"][b]
            assert np.all(claimed[~fb] <= r["budget"] + 1e-12)
        if r["method"].endswith("conformal"):  # ... or what the guarantee certifies
            internal, _ = guarantees[r["method"].split()[0]].internal_budget(r["budget"])
            claimed = arrays[f"sweep/claimed/{r['method']}"][b]
            assert fb.all() if internal is None else np.all(claimed[~fb] <= internal + 1e-12)
        if r["method"] == ORACLE:  # it never picks a colliding candidate it could avoid
            assert np.array_equal(hit, labels.all(axis=1) & labels[:, braking])
        lo, hi = _clopper_pearson(r["collisions"], r["n"], confidence)
        assert (r["rate_lo"], r["rate_hi"]) == pytest.approx((lo, hi), abs=1e-9)
        if r["n_ok"]:
            lo, hi = _clopper_pearson(r["ok_collisions"], r["n_ok"], confidence)
            assert (r["ok_rate_lo"], r["ok_rate_hi"]) == pytest.approx((lo, hi), abs=1e-9)
            expected = ("held" if hi <= r["budget"] else "violated" if lo > r["budget"]
                        else "not refuted")
            assert r["verdict"] == expected
        else:
            assert r["verdict"] == "no plans"
        for key in ("rate", "fallback_rate") + (() if r["method"] == ORACLE else
                                                 ("mean_claimed",)):
            assert 0.0 <= r[key] <= 1.0

    # The report states those numbers.
    report = result.files["report"].read_text()
    assert ("24 simulated frames in 6 drives of 4 frames" in report
            and f"{len(val)} validation frames" in report
            and f"{len(test)} test frames" in report)
    assert f"rate {labels.mean():.4f}" in report
    for r in rows:
        assert f"| {r['method']} | {r['budget']:g} | {r['n_ok']} |" in report, r
    # The per-class table states each class's presence ECE, uncal and obj-cal.
    metrics = json.loads((out / "calibration" / "metrics.json").read_text())["classes"]
    for name in ds.classes:
        for t in metrics[name]["timesteps"]:
            pres = metrics[name]["presence"]
            cells = [f"{pres[m][str(t)]['ece_width']:.4g}" for m in ("uncal", "obj-cal")]
            assert f"| {name} | {t} | {cells[0]} | {cells[1]} |" in report, (name, t)
    for heading in ("## 1. Calibration", "### Per class", "### vehicle: Object presence",
                    "## 2. Trajectory collision probability",
                    "## 3. Risk-budget sweep", "## 4. Distribution-free budget"):
        assert heading in report


@pytest.mark.slow
def test_demo_is_reproducible(tmp_path):
    settings = DemoSettings(n_frames=80, sequence_length=5, budgets=(0.01, 0.1))
    runs = [run_demo(tmp_path / name, settings, progress=False, echo=lambda m: None)
            for name in ("a", "b")]
    a, b = (json.loads((r.out_dir / "planning" / "validation.json").read_text()) for r in runs)
    assert a == b
    metrics = [json.loads((r.out_dir / "calibration" / "metrics.json").read_text())
               for r in runs]
    assert metrics[0] == metrics[1]
