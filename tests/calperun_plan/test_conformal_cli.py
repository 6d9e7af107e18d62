"""The distribution-free budget in the commands: the calibration split, the conformal rows
(checked against plain rows planned at the certified internal budget), the saved guarantee
and its use by ``calperun plan``, and the scene-mix simulation."""

import json

import numpy as np
import pytest

from calperun_plan.cli import main
from calperun_plan.conformal import RiskGuarantee
from calperun_plan.conformal_sweep import (
    add_conformal_rows,
    conformal_name,
    guarantee_path,
    guarantees_from_dict,
    guarantees_to_dict,
    save_guarantees,
    split_calibration,
)
from calperun_plan.demo import simulate_scene_mix
from perception.io import open_dataset

PRESETS = ("dense-crowd", "crossing-traffic")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = simulate_scene_mix(tmp_path_factory.mktemp("mix") / "ds", 24, PRESETS, seed=2,
                              sequence_length=2)
    return open_dataset(path)


def _guarantee(budgets, internal, bound="union", frames=()):
    """A hand-made guarantee: ``internal[i]`` certified for ``budgets[i]`` (NaN: none)."""
    b = np.asarray(budgets, dtype=float)
    n = b.size
    return RiskGuarantee(0.1, b, np.asarray(internal, dtype=float), np.full(n, 30),
                         np.zeros(n, dtype=np.int64), np.full(n, 0.05), np.zeros(n, np.int64),
                         30, np.geomspace(1e-4, b.max(), 12), 0.1 * b,
                         {"bound": bound, "frames": list(frames), "unit": "group",
                          "n_units": 15})


# ---------------------------------------------------------------------------------------------
def test_scene_mix_cycles_presets_by_drive(dataset):
    from perception.scenes import SimulatorSettings
    from perception.scenes.simulator import simulate_sequence
    from perception.store.encoding import relative_error_bound

    seqs = list(dict.fromkeys(dataset.sequences))
    assert len(dataset) == 24 and len(seqs) == 12
    assert [s.split("/")[0] for s in seqs] == [PRESETS[k % 2] for k in range(12)]
    # Drive 3 is drive 3 of the simulator under the second preset, frame for frame.
    ref = list(simulate_sequence(3, 2, "eth-ucy", 2,
                                 SimulatorSettings.preset(PRESETS[1], sequence_length=2)))
    rows = [i for i, s in enumerate(dataset.sequences) if s == seqs[3]]
    for frame, i in zip(ref, rows):
        # stored as float16 logits by default: within the encoding's documented bound
        rel = relative_error_bound(frame.probs)  # infinite at 0 and 1, stored exactly
        bound = np.where(np.isfinite(rel), rel, 0.0) * np.minimum(frame.probs, 1 - frame.probs)
        assert np.all(np.abs(dataset[i].probs - frame.probs) <= bound + 1e-7)
        assert dataset[i].sequence == f"{PRESETS[1]}/{frame.sequence}"
    assert dataset.metadata["presets"] == list(PRESETS)


def test_scene_mix_bad_input(tmp_path):
    with pytest.raises(ValueError, match="presets"):
        simulate_scene_mix(tmp_path / "a", 4, ())
    with pytest.raises(ValueError, match="name"):
        simulate_scene_mix(tmp_path / "b", 4, ("no-such-preset",))
    with pytest.raises(TypeError, match="n_frames"):
        simulate_scene_mix(tmp_path / "c", 4.0)


def test_calibration_split_is_disjoint_by_drive():
    sequences = [f"d{i // 3}" for i in range(60)]  # 20 drives of 3 frames
    frames = np.arange(0, 45)  # the first 15 drives calibrate
    perc, conf = split_calibration(sequences, frames, 0.4, seed=1)
    assert sorted([*perc, *conf]) == list(frames)
    assert not {sequences[i] for i in perc} & {sequences[i] for i in conf}
    assert len(conf) == 18  # 6 of 15 drives (40 %), whole
    again = split_calibration(sequences, frames, 0.4, seed=1)
    assert all(np.array_equal(a, b) for a, b in zip((perc, conf), again))
    with pytest.raises(ValueError, match="fraction"):
        split_calibration(sequences, frames, 1.0)
    with pytest.raises(ValueError, match="frames"):
        split_calibration(sequences, [0, 1, 2], 0.5)


def test_conformal_rows_are_plain_rows_at_the_certified_budget(dataset):
    """A budget certified at λ plans exactly as the plain planner asked for λ; an uncertified
    one brakes on every frame."""
    from calperun_plan.select import paper_candidates
    from calperun_plan.validate import evaluate_logs

    cs = paper_candidates()
    braking = cs.braking_index
    test = np.arange(12, 24)
    g = _guarantee([0.01, 0.2], [np.nan, 0.05], frames=range(12))
    report = evaluate_logs(dataset, test, methods=("uncal",), budgets=(0.01, 0.2),
                           cost_maps=False, progress=False)
    add_conformal_rows(report, dataset, None, {"uncal": g})
    plain = evaluate_logs(dataset, test, methods=("uncal",), budgets=(0.05,),
                          cost_maps=False, progress=False).sweep
    sweep = report.sweep
    assert sweep.names == ["uncal ROQ", conformal_name("uncal")]
    name = conformal_name("uncal")
    for kind in ("collided", "fallback", "progress", "claimed"):
        np.testing.assert_allclose(getattr(sweep, kind)[name][1],
                                   getattr(plain, kind)["uncal ROQ"][0], err_msg=kind)
    assert sweep.fallback[name][0].all()
    labels = report.evaluation.labels
    assert np.array_equal(sweep.collided[name][0], labels[:, braking])
    rows = {(r["method"], r["budget"]): r for r in sweep.summary()}
    assert rows[(name, 0.01)]["verdict"] == "no plans"
    assert report.settings["conformal"]["methods"] == ["uncal"]


def test_conformal_rows_refuse_overlapping_frames_and_another_bound(dataset):
    from calperun_plan.validate import evaluate_logs

    report = evaluate_logs(dataset, np.arange(12, 16), methods=("uncal",), budgets=(0.2,),
                           cost_maps=False, progress=False)
    with pytest.raises(ValueError, match="overlap"):
        add_conformal_rows(report, dataset, None,
                           {"uncal": _guarantee([0.2], [0.1], frames=[13])})
    with pytest.raises(ValueError, match="bound"):
        add_conformal_rows(report, dataset, None,
                           {"uncal": _guarantee([0.2], [0.1], bound="boole")})


def test_guarantees_document_round_trips(tmp_path):
    gs = {"uncal": _guarantee([0.05, 0.2], [np.nan, 0.1]),
          "obj-cal": _guarantee([0.05, 0.2], [0.02, 0.2])}
    doc = json.loads(json.dumps(guarantees_to_dict(gs, split="by drive")))
    back = guarantees_from_dict(doc)
    assert doc["split"] == "by drive" and list(back) == ["uncal", "obj-cal"]
    for m in gs:
        np.testing.assert_array_equal(back[m].internal, gs[m].internal)
        assert back[m].metadata == gs[m].metadata
    with pytest.raises(ValueError, match="format"):
        guarantees_from_dict({**doc, "format": "other"})
    with pytest.raises(ValueError, match="format_version"):
        guarantees_from_dict({**doc, "format_version": 99})
    with pytest.raises(TypeError, match="data"):
        guarantees_from_dict([doc])
    with pytest.raises(TypeError, match=r"guarantees\['uncal'\]"):
        guarantees_to_dict({"uncal": 0.1})
    assert guarantee_path(tmp_path / "cal.json") == tmp_path / "cal.guarantee.json"


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("value, says", [("0", "(0, 1)"), ("1", "(0, 1)"), ("1.5", "(0, 1)"),
                                         ("-0.1", "(0, 1)"), ("nan", "finite")])
def test_conformal_delta_outside_the_open_unit_interval(dataset, tmp_path, capsys, value,
                                                        says):
    argv = ["sweep", "--dataset", str(dataset.path), "--methods", "uncal", "--conformal",
            value, "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("calperun sweep: error: --conformal") and says in err
    assert not (tmp_path / "o").exists()


def test_presets_need_a_simulation(dataset, tmp_path, capsys):
    assert main(["sweep", "--dataset", str(dataset.path), "--presets", "dense-crowd",
                 "--out", str(tmp_path / "o")]) == 2
    assert "--presets" in capsys.readouterr().err


def test_sweep_with_conformal_rows_end_to_end(dataset, tmp_path, capsys):
    """uncal and obj-cal: three disjoint parts by drive, conformal rows beside the plain ones,
    each uncertified budget braking on every frame with a line saying why, and the guarantee
    saved beside the results and the calibration, which ``calperun plan`` then uses."""
    from perception.calibration import PerceptionCalibrator

    out = tmp_path / "s"
    assert main(["sweep", "--dataset", str(dataset.path), "--methods", "uncal", "obj-cal",
                 "--budgets", "0.01", "0.2", "--validation-fraction", "0.5", "--conformal",
                 "0.1", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    doc = json.loads((out / "sweep.json").read_text())
    methods = list(dict.fromkeys(r["method"] for r in doc["sweep"]))
    assert methods == ["uncal cost map", "uncal ROQ", "uncal ROQ conformal", "obj-cal ROQ",
                       "obj-cal ROQ conformal", "oracle"]
    saved = json.loads((out / "guarantee.json").read_text())
    beside = json.loads((out / "calibration.guarantee.json").read_text())
    assert saved == beside
    gs = guarantees_from_dict(saved)
    assert set(gs) == {"uncal", "obj-cal"}
    # Disjoint by drive: the guarantee's frames, the calibration's and the test frames.
    seq = dataset.sequences
    g_frames, test = saved["guarantee_frames"], saved["test_frames"]
    cal = PerceptionCalibrator.load(out / "calibration.json")
    n_cal = cal.fit_summary_["n_frames"]
    assert len(g_frames) + n_cal + len(test) == len(dataset)
    drives = [{seq[i] for i in part} for part in (g_frames, test)]
    assert not drives[0] & drives[1]
    for m, g in gs.items():
        assert g.metadata["frames"] == g_frames and g.metadata["method"] == m
    # An uncertified budget: every frame brakes, and the output says why (3 guarantee drives
    # certify nothing: 22 drives ok throughout are needed for 0.2 at delta 0.1).
    uncertified = 0
    for r in doc["sweep"]:
        if not r["method"].endswith("conformal"):
            continue
        g = gs[r["method"].split()[0]]
        internal, reason = g.internal_budget(r["budget"])
        if internal is None:
            assert r["fallback_rate"] == 1.0 and r["verdict"] == "no plans"
            assert reason in text
            uncertified += 1
    assert uncertified == 4
    # calperun plan finds the guarantee beside the calibration.
    assert main(["plan", "--dataset", str(dataset.path), "--frame", str(test[0]),
                 "--calibration", str(out / "calibration.json"), "--method", "obj-cal",
                 "--budget", "0.2", "--plot", ""]) == 0
    text = capsys.readouterr().out
    assert f"loaded guarantee {out / 'calibration.guarantee.json'}" in text
    assert f"guarantee: {gs['obj-cal'].internal_budget(0.2)[1]}" in text
    # ... but not one fitted with another bound.
    assert main(["plan", "--dataset", str(dataset.path), "--calibration",
                 str(out / "calibration.json"), "--method", "obj-cal", "--bound", "boole",
                 "--plot", ""]) == 0
    assert "not 'boole'; planning without it" in capsys.readouterr().out


def test_plan_rejects_a_broken_guarantee_file(dataset, tmp_path, capsys):
    from calperun_plan.commands._common import guarantee_beside

    cal = tmp_path / "cal.json"
    save_guarantees(guarantee_path(cal), {"uncal": _guarantee([0.2], [0.1])})
    g, note = guarantee_beside(cal, "uncal", "union")
    assert g.internal_budget(0.2)[0] == 0.1 and "loaded guarantee" in note
    assert guarantee_beside(cal, "obj-cal", "union")[0] is None
    assert guarantee_beside(tmp_path / "other.json", "uncal", "union") == (None, None)
    guarantee_path(cal).write_text('{"format": "nope"}')
    with pytest.raises(ValueError, match="--calibration"):
        guarantee_beside(cal, "uncal", "union")
