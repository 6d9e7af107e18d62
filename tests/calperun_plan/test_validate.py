"""Validation against logged ground truth: labels, cost maps, metrics, sweeps, reports, CLI."""

import json

import numpy as np
import pytest
import shapely
from scipy.stats import binomtest
from shapely.geometry import Point, Polygon
from sklearn.metrics import brier_score_loss, roc_auc_score

import perception
from calperun_plan.cli import main
from calperun_plan.risk import CorridorSet, candidate_risks
from calperun_plan.select import paper_candidates, select_trajectory
from calperun_plan.trajectories import paper_trajectories, trajectory_set
from calperun_plan.validate import (
    NLL_EPS,
    PlanningEvaluation,
    SweepResult,
    clopper_pearson,
    collision_labels,
    cost_map_risk,
    cost_map_sums,
    evaluate_logs,
    oracle_choice,
    verdict,
)
from perception.io import open_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from perception.scenes.settings import SimulatorSettings
    from perception.scenes.simulator import simulate_dataset

    path = simulate_dataset(tmp_path_factory.mktemp("logs") / "ds", 12, seed=3,
                            settings=SimulatorSettings(sequence_length=6))
    return open_dataset(path)


def rectangle(pose, length=4.5, width=2.0):
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    pts = [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2),
           (length / 2, -width / 2)]
    return Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in pts])


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("k", "n"), [(0, 10), (3, 10), (10, 10), (1, 1000), (57, 400)])
@pytest.mark.parametrize("confidence", [0.95, 0.99])
def test_clopper_pearson_matches_scipy_exact_interval(k, n, confidence):
    lo, hi = clopper_pearson(k, n, confidence)
    ref = binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact")
    assert lo == pytest.approx(ref.low, abs=1e-12)
    assert hi == pytest.approx(ref.high, abs=1e-12)
    assert 0 <= lo <= k / n <= hi <= 1


@pytest.mark.parametrize(("k", "n", "confidence", "name"), [
    (-1, 5, 0.9, "k"), (6, 5, 0.9, "k"), (1, 0, 0.9, "n"), (1.5, 5, 0.9, "k"),
    (1, 5, 1.0, "confidence"), (np.nan, 5, 0.9, "k"), (1, np.nan, 0.9, "n"),
    (np.inf, 5, 0.9, "k"), (1, np.inf, 0.9, "n"), (1, 5.5, 0.9, "n"), (1, -3, 0.9, "n"),
    ([1, 2], [3, 4, 5], 0.9, "broadcast"), (1, 5, np.nan, "confidence")])
def test_clopper_pearson_bad_input(k, n, confidence, name):
    with pytest.raises(ValueError, match=name):
        clopper_pearson(k, n, confidence)


@pytest.mark.parametrize(("k", "n", "name"), [("3", 5, "k"), (None, 5, "k"), (1, "x", "n"),
                                              (1, None, "n")])
def test_clopper_pearson_wrong_types(k, n, name):
    with pytest.raises(TypeError, match=name):
        clopper_pearson(k, n)


# ---------------------------------------------------------------------------------------------
def test_collision_labels_hand_case():
    straight, brake = trajectory_set((10.0,), (0.0,), steps=4, dt=0.5)
    # A pedestrian standing at (9.5, 0) from t = 0 on; the straight ego's front bumper reaches
    # it at pose 2 (x = 10: [7.75, 12.25]) and its rear has passed it at pose 3 ([12.75, 17.25],
    # 3.25 m away); the braking ego's poses 2, 3, 4 (x = 7, 8.25, 8.33) reach 9.25, 10.5,
    # 10.58: 0.25 m short (it just touches the disc at pose 2), then on it.
    gt = [np.array([[9.5, 0.0]])] * 5
    radii = [np.array([0.25])] * 5
    labels = collision_labels([straight, brake], gt, radii)
    np.testing.assert_array_equal(labels, [[False, True, False, False],
                                           [False, True, True, True]])
    # Pose 0 is not a step: a pedestrian touching the ego now only collides at steps it meets.
    gt0 = [np.array([[2.3, 0.0]])] + [np.zeros((0, 2))] * 4
    assert not collision_labels([straight], gt0, [np.array([0.25])] + [np.zeros(0)] * 4).any()


def test_collision_labels_match_brute_force_geometry():
    rng = np.random.default_rng(0)
    trajs = paper_trajectories()
    gt = [rng.uniform((-5, -15), (30, 15), (40, 2)) for _ in range(5)]
    radii = [rng.uniform(0.2, 0.5, 40) for _ in range(5)]
    labels = collision_labels(trajs, gt, radii)
    expected = np.zeros_like(labels)
    for m, t in enumerate(trajs):
        for k in range(1, 5):
            box = rectangle(t.poses[k])
            expected[m, k - 1] = any(box.distance(Point(c)) <= r
                                     for c, r in zip(gt[k], radii[k]))
    np.testing.assert_array_equal(labels, expected)
    assert 0 < labels.sum() < labels.size  # a mixed case


def test_collision_labels_bad_input():
    trajs = paper_trajectories()
    gt = [np.zeros((1, 2))] * 4
    with pytest.raises(ValueError, match="timestep"):
        collision_labels(trajs, gt, [np.ones(1)] * 4)
    with pytest.raises(ValueError, match="gt_radii"):
        collision_labels(trajs, [np.zeros((2, 2))] * 5, [np.ones(1)] * 5)
    with pytest.raises(ValueError, match="radii"):
        collision_labels(trajs, [np.zeros((1, 2))] * 5, [np.zeros(1)] * 5)


def test_cost_map_is_the_cell_sum_over_each_corridor():
    rng = np.random.default_rng(1)
    probs = rng.uniform(0, 0.02, (200, 200))
    grid = perception.BEVGrid(probs)
    cs = paper_candidates()
    xs, ys = np.meshgrid(grid.row_x(), grid.col_y(), indexing="ij")
    expected = np.array([probs[shapely.contains_xy(g, xs, ys)].sum()
                         for g in cs.union.geometries])
    np.testing.assert_allclose(cost_map_sums(grid, cs), expected, rtol=1e-10)
    assert expected.max() > 1  # sums are no probabilities...
    risk = cost_map_risk(grid, cs)
    np.testing.assert_allclose(risk, np.minimum(expected, 1.0), rtol=1e-10)  # ...clipped ones


# ---------------------------------------------------------------------------------------------
def test_planning_metrics_match_scikit_learn():
    rng = np.random.default_rng(2)
    labels = rng.random((30, 26)) < 0.1
    labels[0] = False  # one frame without collisions, one with only collisions
    labels[1] = True
    p = np.clip(labels * 0.3 + rng.random((30, 26)) * 0.5, 0, 1)
    p[2, 0] = 0.0  # exact zeros are scored through the clip
    ev = PlanningEvaluation({"a": p}, labels, np.arange(30))
    (row,) = ev.metrics()
    y = labels.astype(float)
    q = np.clip(p, NLL_EPS, 1 - NLL_EPS)
    nll = -np.mean(y * np.log(q) + (1 - y) * np.log(1 - q))
    assert row["nll"] == pytest.approx(nll, rel=1e-12)
    assert row["brier"] == pytest.approx(brier_score_loss(y.ravel(), p.ravel()), rel=1e-12)
    mixed = [i for i in range(30) if 0 < labels[i].sum() < 26]
    assert row["n_mixed_frames"] == len(mixed) and 0 not in mixed and 1 not in mixed
    aucs = [roc_auc_score(labels[i], p[i]) for i in mixed]
    assert row["auc_mixed"] == pytest.approx(np.mean(aucs), rel=1e-12)
    ym, pm = y[mixed].ravel(), p[mixed].ravel()
    assert row["brier_mixed"] == pytest.approx(brier_score_loss(ym, pm), rel=1e-12)
    assert "NLL" in ev.table()
    with pytest.raises(ValueError, match="probabilities"):
        PlanningEvaluation({"bad": p + 1}, labels, np.arange(30)).metrics()


def test_sweep_summary_counts_and_intervals():
    budgets = np.array([0.01, 0.1])
    collided = np.array([[1, 0, 0, 1, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0, 0]], dtype=bool)
    fallback = np.array([[1, 1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 0]], dtype=bool)
    claimed = np.array([[0.2, 0.3, 0.0, 0.01, 0.005, 0, 0, 0], [0.05] * 8])
    progress = np.array([[8.0, 8.0, 20, 20, 20, 20, 20, 20], [20.0] * 8])
    sweep = SweepResult(budgets, {"m": collided}, {"m": fallback}, {"m": claimed},
                        {"m": progress}, confidence=0.95)
    r0, r1 = sweep.summary()
    assert (r0["n"], r0["collisions"], r0["n_ok"], r0["ok_collisions"]) == (8, 2, 6, 1)
    ref = binomtest(2, 8).proportion_ci(0.95, "exact")
    assert (r0["rate_lo"], r0["rate_hi"]) == pytest.approx((ref.low, ref.high))
    assert r0["ok_rate"] == pytest.approx(1 / 6)
    assert r0["fallback_rate"] == pytest.approx(0.25)
    assert r0["mean_progress"] == pytest.approx(17.0)
    # 1 in 6 ok plans: the 95% interval [0.004, 0.64] neither shows nor refutes 0.01...
    assert r0["verdict"] == "not refuted" and r0["ok_within_budget"]
    # ...but 40 collisions in 100 ok plans refute a budget of 0.1.
    many = SweepResult(np.array([0.1]), {"m": (np.arange(100) < 40)[None]},
                       {"m": np.zeros((1, 100), bool)}, {"m": np.zeros((1, 100))},
                       {"m": np.zeros((1, 100))})
    assert many.summary()[0]["verdict"] == "violated"
    assert not many.summary()[0]["ok_within_budget"]
    assert "violated" in many.table()
    assert r1["collisions"] == 1 and r1["fallback_rate"] == 0
    assert "progress_share" in r1 and np.isnan(r1["progress_share"])  # no oracle given


@pytest.mark.parametrize(("collisions", "plans", "budget", "expected"), [
    (0, 0, 0.1, "no plans"),
    # One ok plan: the 99% interval is [0, 0.995] (no collision) or [0.005, 1] (one).
    (0, 1, 0.1, "not refuted"), (1, 1, 0.001, "violated"), (1, 1, 0.01, "not refuted"),
    # No collision in n plans: upper end 1 - 0.005^(1/n); 0.05 is reached from n = 104 on.
    (0, 103, 0.05, "not refuted"), (0, 104, 0.05, "held"),
    # 40 in 100: [0.2763, 0.5335].
    (40, 100, 0.27, "violated"), (40, 100, 0.28, "not refuted"), (40, 100, 0.54, "held"),
])
def test_verdict_on_hand_counts(collisions, plans, budget, expected):
    assert verdict(collisions, plans, budget, 0.99) == expected
    if plans:  # the same cut from the exact interval of scipy
        ref = binomtest(collisions, plans).proportion_ci(0.99, "exact")
        want = ("held" if ref.high <= budget else "violated" if ref.low > budget
                else "not refuted")
        assert want == expected


@pytest.mark.parametrize(("args", "error", "name"), [
    ((3, 2, 0.1), ValueError, "collisions"), ((1, 0, 0.1), ValueError, "collisions"),
    ((-1, 5, 0.1), ValueError, "collisions"), ((0.5, 5, 0.1), ValueError, "collisions"),
    ((0, np.nan, 0.1), ValueError, "plans"), ((0, 5, 1.5), ValueError, "budget"),
    (("0", 5, 0.1), TypeError, "collisions")])
def test_verdict_bad_input(args, error, name):
    with pytest.raises(error, match=name):
        verdict(*args)


def test_sweep_rows_carry_verdicts_and_the_oracle():
    budgets = np.array([0.01, 0.5])
    # Budget 0.01: every plan is the fallback. Budget 0.5: one ok plan, which collides.
    collided = np.array([[0, 0, 0], [1, 0, 0]], dtype=bool)
    fallback = np.array([[1, 1, 1], [0, 1, 1]], dtype=bool)
    sweep = SweepResult(budgets, {"m": collided}, {"m": fallback}, {"m": np.full((2, 3), 0.3)},
                        {"m": np.array([[2.0, 2, 2], [10, 2, 2]])},
                        oracle_collided=np.array([False, False, True]),
                        oracle_fallback=np.array([False, False, True]),
                        oracle_progress=np.array([20.0, 10.0, 2.0]))
    rows = sweep.rows()
    assert [(r["method"], r["budget"], r["verdict"]) for r in rows] == [
        ("m", 0.01, "no plans"), ("m", 0.5, "not refuted"),
        ("oracle", 0.01, "not refuted"), ("oracle", 0.5, "not refuted")]
    for r in rows:
        assert {"method", "budget", "verdict", "ok_plans", "collisions", "progress"} <= set(r)
    assert rows[0]["ok_plans"] == 0 and rows[0]["ok_rate"] is None  # JSON has no NaN
    assert rows[1]["ok_plans"] == 1 and rows[1]["collisions"] == 1
    assert rows[1]["progress"] == pytest.approx(14 / 3)
    assert rows[1]["progress_share"] == pytest.approx(14 / 32)
    oracle = rows[2]
    # The oracle's braking fallback in frame 3 is hit: 1 collision in 3 frames, 2 ok plans.
    assert (oracle["collisions"], oracle["ok_plans"], oracle["ok_collisions"]) == (1, 2, 0)
    assert oracle["progress_share"] == pytest.approx(1.0)
    assert oracle["mean_claimed"] is None
    assert json.loads(json.dumps(sweep.to_dict()))["rows"] == rows
    assert "no plans" in sweep.table() and "oracle" in sweep.table()
    # The figure colours the ok-plan markers by verdict and draws the oracle's progress.
    from matplotlib.colors import to_rgba

    from calperun_plan.plots import VERDICT_COLOURS

    fig = sweep.figure()
    ax_ok, ax_prog = fig.axes[1], fig.axes[2]
    (markers,) = ax_ok.collections[-1:]
    want = [to_rgba(VERDICT_COLOURS[r["verdict"]]) for r in rows if r["method"] == "m"]
    np.testing.assert_allclose(markers.get_facecolors(), want)
    oracle_line = [ln for ln in ax_prog.get_lines() if ln.get_label().startswith("oracle")]
    np.testing.assert_allclose(oracle_line[0].get_ydata(), [32 / 3] * 2)


def test_oracle_choice_hand_cases():
    progress = np.array([5.0, 20.0, 20.0, 12.0, 1.0])
    # The fastest free candidate; of two equal, the first.
    assert oracle_choice([False, True, False, False, False], progress, 4) == (2, False)
    assert oracle_choice([False, False, False, False, False], progress, 4) == (1, False)
    assert oracle_choice([True, True, True, False, True], progress, 4) == (3, False)
    assert oracle_choice([True] * 5, progress, 4) == (4, True)
    with pytest.raises(ValueError, match="collides"):
        oracle_choice([0, 1, 0, 0, 0], progress, 4)
    with pytest.raises(ValueError, match="progress"):
        oracle_choice([False] * 5, progress[:3], 4)
    with pytest.raises(ValueError, match="braking_index"):
        oracle_choice([False] * 5, progress, 5)


def test_oracle_on_a_hand_made_frame():
    """A pedestrian stands on the ego's path 9 m ahead: every candidate whose footprint meets
    its disc at some step k (checked here with plain shapely rectangles) collides; the oracle
    takes the fastest of the others."""
    from perception.io import Frame

    cs = paper_candidates()
    centre, radius = np.array([9.0, 0.0]), 0.3
    n_t = cs.n_steps + 1
    frame = Frame(probs=np.zeros((n_t, 200, 200), dtype=np.float32),
                  gt_occupancy=np.zeros((n_t, 200, 200), dtype=bool),
                  gt_objects=[centre[None]] * n_t, sequence="hand", ego_speed=5.0,
                  gt_radii=[np.array([radius])] * n_t)
    hits = np.array([any(rectangle(pose).distance(Point(*centre)) <= radius
                         for pose in t.poses[1:]) for t in cs.trajectories])
    assert hits.any() and not hits.all()  # the case is informative
    progress = np.array([t.progress for t in cs.trajectories])
    free = np.flatnonzero(~hits)
    want = free[np.argmax(progress[free])]
    rep = evaluate_logs([frame], None, None, methods=("uncal",), budgets=(0.1,),
                        progress=False)
    np.testing.assert_array_equal(rep.evaluation.labels[0], hits)
    assert rep.sweep.oracle_progress[0] == progress[want]
    assert not rep.sweep.oracle_collided[0] and not rep.sweep.oracle_fallback[0]
    oracle = [r for r in rep.sweep.summary() if r["method"] == "oracle"]
    assert len(oracle) == 1 and oracle[0]["collisions"] == 0
    # An empty grid claims no risk: the ROQ plan is the fastest candidate, which collides.
    roq = next(r for r in rep.sweep.summary() if r["method"] == "uncal ROQ")
    assert roq["collisions"] == int(hits[np.argmax(progress)])
    assert roq["progress_share"] == pytest.approx(progress.max() / progress[want])


# ---------------------------------------------------------------------------------------------
class ScaledCalibrator:
    """A test double for a fitted PerceptionCalibrator: "pw-cal" squares the probabilities
    (a monotone pixel map), "obj-cal" halves every presence; routes like the real one."""

    def perceive(self, frame, method):
        if method == "uncal":
            return perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
        if method == "pw-cal":
            return perception.perceive(frame.probs.astype(float) ** 2, frame.centres,
                                       dt=frame.dt)
        return self.calibrate_perception(
            perception.perceive(frame.grid(), frame.centres, dt=frame.dt))

    def calibrate_perception(self, raw):
        per_t = [[perception.Detection(d.mean, d.cov, d.presence / 2, d.mask, d.t)
                  for d in raw.objects(t)] for t in range(raw.n_timesteps)]
        return perception.Perception(per_t, raw._undetected, dt=raw.dt, grid=raw.grid)


def test_evaluate_logs_end_to_end(dataset, tmp_path):
    cs = paper_candidates()
    budgets = (0.01, 0.1, 0.5)
    frames = np.arange(0, len(dataset), 2)
    rep = evaluate_logs(dataset, frames, ScaledCalibrator(), budgets=budgets, progress=False)
    ev, sweep = rep.evaluation, rep.sweep
    assert list(ev.predictions) == [
        "uncal cost map", "pw-cal cost map", "uncal ROQ union", "pw-cal ROQ union",
        "obj-cal ROQ union", "uncal ROQ boole", "pw-cal ROQ boole", "obj-cal ROQ boole"]
    cal = ScaledCalibrator()
    for f, i in enumerate(frames):
        frame = dataset[int(i)]
        labels = collision_labels(cs, frame.gt_objects, frame.gt_radii).any(axis=1)
        np.testing.assert_array_equal(ev.labels[f], labels)
        for method in ("uncal", "obj-cal"):
            perc = cal.perceive(frame, method)
            for bound in ("union", "boole"):
                np.testing.assert_allclose(ev.predictions[f"{method} ROQ {bound}"][f],
                                           candidate_risks(perc, cs, bound).total, atol=1e-12)
        np.testing.assert_allclose(ev.predictions["uncal cost map"][f],
                                   cost_map_risk(frame.grid(), cs), atol=1e-9)
    for p in ev.predictions.values():
        assert np.all((p >= 0) & (p <= 1))
    # Halving presences lowers every detected-object risk.
    assert np.all(ev.predictions["obj-cal ROQ union"] <= ev.predictions["uncal ROQ union"]
                  + 1e-12)
    assert set(sweep.names) == {"uncal cost map", "pw-cal cost map", "uncal ROQ",
                                "pw-cal ROQ", "obj-cal ROQ"}
    for name in sweep.names:
        ok = ~sweep.fallback[name]
        limit = np.broadcast_to(np.array(budgets)[:, None], ok.shape)
        assert np.all(sweep.claimed[name][ok] <= limit[ok] + 1e-12)
        assert np.all(sweep.claimed[name][~ok] > limit[~ok])
        # A larger budget never lowers a frame's progress (the paper's set).
        assert np.all(np.diff(sweep.progress[name], axis=0) >= -1e-12)
    rows = sweep.summary()
    assert len(rows) == 6 * len(budgets)  # five planning methods and the oracle
    for r in rows:
        assert 0 <= r["rate_lo"] <= r["rate"] <= r["rate_hi"] <= 1
        assert r["verdict"] in ("held", "not refuted", "violated", "no plans")
    # The plans equal those of the select planner itself, run frame by frame.
    for f, i in enumerate(frames):
        frame = dataset[int(i)]
        for method in ("uncal", "obj-cal"):
            perc = cal.perceive(frame, method)
            for b, budget in enumerate(budgets):
                plan = select_trajectory(perc, cs, budget)
                name = f"{method} ROQ"
                assert sweep.claimed[name][b, f] == plan.risk.total
                assert sweep.progress[name][b, f] == plan.progress
                assert sweep.fallback[name][b, f] == (plan.status == "fallback")
        # The oracle: the fastest candidate free of logged pedestrians.
        progress_m = np.array([t.progress for t in cs.trajectories])
        free = ~ev.labels[f]
        want = progress_m[free].max() if free.any() else progress_m[cs.braking_index]
        assert sweep.oracle_progress[f] == want
    paths = rep.save(tmp_path / "out")
    doc = json.loads(paths["json"].read_text())
    assert doc["format"] == "calperun-plan-validation" and doc["format_version"] == 2
    assert len(doc["table"]) == 8 and len(doc["sweep"]) == 18
    assert {r["method"] for r in doc["sweep"]} == {*sweep.names, "oracle"}
    with np.load(paths["npz"], allow_pickle=False) as z:
        np.testing.assert_array_equal(z["labels"], ev.labels)
        np.testing.assert_array_equal(z["sweep/collided/obj-cal ROQ"],
                                      sweep.collided["obj-cal ROQ"])
    for key in ("reliability", "reliability_boole", "sweep"):
        assert paths[key].stat().st_size > 10_000
    assert not list((tmp_path / "out").glob(".*tmp"))  # atomic writes leave no temp files


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"dataset": None}, "dataset"), ({"dataset": [1, 2, 3]}, "dataset"),
    ({"dataset": "logs"}, "dataset"), ({"calibrator": [1, 2]}, "calibrator"),
    ({"calibrator": "cal.json"}, "calibrator"), ({"frames": [0.5]}, "frames"),
    ({"frames": [True]}, "frames")])
def test_evaluate_logs_wrong_types(dataset, kwargs, name):
    args = {"dataset": dataset, "frames": [0], "calibrator": None, **kwargs}
    with pytest.raises(TypeError, match=name):
        evaluate_logs(args["dataset"], args["frames"], args["calibrator"], methods=("uncal",),
                      progress=False)


def test_evaluate_logs_bad_input(dataset):
    with pytest.raises(ValueError, match="frames"):
        evaluate_logs(dataset, [], None, methods=("uncal",), progress=False)
    with pytest.raises(ValueError, match="confidence"):
        evaluate_logs(dataset, [0], None, methods=("uncal",), confidence=1.5, progress=False)
    with pytest.raises(ValueError, match="calibrator"):
        evaluate_logs(dataset, [0], None, methods=("obj-cal",), progress=False)
    with pytest.raises(ValueError, match="methods"):
        evaluate_logs(dataset, [0], None, methods=("magic",), progress=False)
    with pytest.raises(ValueError, match="risk_budget"):
        evaluate_logs(dataset, [0], None, methods=("uncal",), budgets=(0.0,), progress=False)
    with pytest.raises(ValueError, match="frames"):
        evaluate_logs(dataset, [len(dataset)], None, methods=("uncal",), progress=False)
    with pytest.raises(ValueError, match="planner"):
        evaluate_logs(dataset, [0], None, methods=("uncal",), planner="x", progress=False)
    with pytest.raises(ValueError, match="braking"):
        evaluate_logs(dataset, [0], None, methods=("uncal",), progress=False,
                      candidates=CorridorSet(paper_trajectories(False)))


# ---------------------------------------------------------------------------------------------
def test_cli_plan_generated_frame(tmp_path, capsys):
    assert main(["plan", "--seed", "2", "--budget", "0.1", "--plot",
                 str(tmp_path / "p.png")]) == 0
    out = capsys.readouterr().out
    assert "braking" in out and "plan:" in out and "v=10 w=+0.000" in out
    assert (tmp_path / "p.png").stat().st_size > 10_000
    assert main(["plan", "--budget", "1.5", "--plot", ""]) == 2
    assert "risk_budget" in capsys.readouterr().err


def test_cli_plan_logged_frame(dataset, tmp_path, capsys):
    assert main(["plan", "--dataset", str(dataset.path), "--frame", "3", "--bound", "boole",
                 "--plot", ""]) == 0
    assert "frame 3" in capsys.readouterr().out
    assert main(["plan", "--dataset", str(dataset.path), "--frame", "99", "--plot", ""]) == 2
    assert main(["plan", "--dataset", str(dataset.path), "--method", "obj-cal",
                 "--plot", ""]) == 2
    assert "--calibration" in capsys.readouterr().err


def test_cli_sweep_and_validate(dataset, tmp_path, capsys):
    args = ["--dataset", str(dataset.path), "--methods", "uncal", "--budgets", "0.05", "0.2",
            "--calibration-fraction", "0.5"]
    assert main(["sweep", *args, "--out", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "uncal ROQ" in out and "uncal cost map" in out
    doc = json.loads((tmp_path / "s" / "sweep.json").read_text())
    assert len(doc["sweep"]) == 6  # uncal ROQ, uncal cost map and the oracle, two budgets
    assert all(r["verdict"] in ("held", "not refuted", "violated", "no plans")
               for r in doc["sweep"])
    assert main(["validate", *args, "--out", str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    assert "AUC" in out and "realized rate" in out
    assert (tmp_path / "v" / "validation.json").is_file()
    assert main(["validate", "--methods", "uncal", "--out", str(tmp_path / "x")]) == 2
    assert "--dataset" in capsys.readouterr().err
    # A simulated log in a folder that does not exist yet.
    assert main(["sweep", "--simulate", "6", "--methods", "uncal", "--budgets", "0.1",
                 "--out", str(tmp_path / "new" / "sim")]) == 0
    assert "test frames: 6 of 6" in capsys.readouterr().out
    assert (tmp_path / "new" / "sim" / "sweep.png").is_file()


@pytest.mark.slow
def test_full_pipeline_on_simulated_logs(tmp_path):
    """Simulate, split by sequence, fit the real calibration on one part, validate on the other
    (several minutes). The paper's Table-1 shape that holds by a wide margin here: the ROQ
    predicts collisions far better (NLL) than the cost maps of the same probabilities."""
    from calperun_plan.commands.validate import calibrator_class
    from perception.io import split_by_sequence
    from perception.scenes.simulator import simulate_dataset

    ds = open_dataset(simulate_dataset(tmp_path / "ds", 480, seed=7))
    fit_part, test = split_by_sequence(ds, (0.4, 0.6), seed=0)
    cs = paper_candidates()
    cal = calibrator_class()(list(cs.union.geometries), progress=False).fit(ds, fit_part)
    rep = evaluate_logs(ds, test, cal, progress=False)
    rows = {r["predictor"]: r for r in rep.evaluation.metrics()}
    for method in ("uncal", "pw-cal"):
        assert rows[f"{method} ROQ union"]["nll"] < rows[f"{method} cost map"]["nll"] / 2
    for r in rep.sweep.summary():
        assert 0 <= r["rate_lo"] <= r["rate"] <= r["rate_hi"] <= 1
    for name in rep.sweep.names:
        ok = ~rep.sweep.fallback[name]
        limit = np.broadcast_to(rep.sweep.budgets[:, None], ok.shape)
        assert np.all(rep.sweep.claimed[name][ok] <= limit[ok] + 1e-12)
