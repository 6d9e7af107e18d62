"""The batched paths of the log validation against the one-at-a-time code they replace:
risk_tables against per-query ROQs, select_indices against select_index, and collision labels
(per-step object counts, boxes) against brute-force shapely geometry."""

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point

from calperun_plan.risk import BOUNDS, CorridorSet, candidate_risks, risk_tables
from calperun_plan.select import paper_candidates, select_index, select_indices
from calperun_plan.trajectories import Footprint, paper_trajectories
from calperun_plan.validate import collision_labels
from perception import BEVGrid, Detection, Extent, Perception, perceive
from perception.boxes import box_corners_many
from perception.scenes.render import render_gaussian_blobs


def _perceptions():
    rng = np.random.default_rng(5)
    out = []
    for seed in range(2):
        r = np.random.default_rng(seed)
        means = np.column_stack([r.uniform(2, 25, 8), r.uniform(-8, 8, 8)])
        covs = np.array([np.diag(r.uniform(0.2, 0.6, 2)) for _ in range(8)])
        probs = np.stack([render_gaussian_blobs(means + [0.5 * t, 0.0], covs, np.full(8, 2.0))
                          for t in range(5)]) + 1e-4
        out.append(perceive(BEVGrid(np.clip(probs, 0, 1))))
    c = np.array([[0.4, 0.1], [0.1, 0.3]])
    per_t = [[Detection(rng.uniform([3, -4], [20, 4]), c, 0.7, t=t,
                        extent=Extent((0.2, 0.5), (0.3, 0.7))) for _ in range(3)]
             for t in range(5)]
    out.append(Perception(per_t, lambda region, t: 0.002 * t))
    return out


def test_risk_tables_equal_each_query():
    cs = paper_candidates()
    pers = _perceptions()
    tables = risk_tables(pers, cs)
    for per, by_bound in zip(pers, tables):
        assert list(by_bound) == list(BOUNDS)
        q = per.query(cs.union, 0)
        union = by_bound["union"]
        np.testing.assert_array_equal(union.detected, q.detected)
        np.testing.assert_array_equal(union.undetected, q.undetected)
        np.testing.assert_array_equal(union.total, 1 - (1 - q.undetected) * (1 - q.detected))
        steps = [per.query(r, k) for k, r in enumerate(cs.steps, 1)]
        per_step = np.stack([1 - (1 - s.undetected) * (1 - s.detected) for s in steps], 1)
        boole = by_bound["boole"]
        np.testing.assert_array_equal(boole.per_step, per_step)
        np.testing.assert_array_equal(boole.total, np.minimum(per_step.sum(1), 1.0))
        for b in BOUNDS:  # candidate_risks is the one-perception case
            np.testing.assert_array_equal(candidate_risks(per, cs, b).total, by_bound[b].total)


def test_risk_tables_bad_input_names_the_argument():
    cs = paper_candidates()
    per = _perceptions()[0]
    with pytest.raises(ValueError, match="bound"):
        risk_tables([per], cs, ("union", "both"))
    with pytest.raises(TypeError, match="corridors"):
        risk_tables([per], list(cs.trajectories))
    with pytest.raises(TypeError, match="perception"):
        risk_tables([per, "not a perception"], cs)
    short = Perception([[]] * 2)
    with pytest.raises(ValueError, match="n_timesteps"):
        risk_tables([short], cs, ("boole",))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.001, 0.01, 0.05, 0.1, 0.3, 1.0]), min_size=2,
                max_size=8),
       st.lists(st.integers(-3, 3), min_size=8, max_size=8),
       st.lists(st.sampled_from([0.001, 0.01, 0.05, 0.2, 0.9]), min_size=1, max_size=5),
       st.data())
def test_select_indices_equal_select_index_per_budget(risks, costs, budgets, data):
    risks = np.array(risks)
    costs = np.array(costs[:risks.size], dtype=float)  # ties in cost and risk are common
    fallback = data.draw(st.integers(0, risks.size - 1))
    idx, fell = select_indices(risks, costs, budgets, fallback)
    for b, budget in enumerate(budgets):
        j, status = select_index(risks, costs, budget, fallback)
        assert idx[b] == j and fell[b] == (status == "fallback")


def test_select_indices_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="budgets"):
        select_indices([0.1, 0.2], [0.0, 1.0], [0.1, 1.5], 0)
    with pytest.raises(TypeError, match="budgets"):
        select_indices([0.1, 0.2], [0.0, 1.0], ["0.1"], 0)
    with pytest.raises(ValueError, match="risks"):
        select_indices([0.1, 1.2], [0.0, 1.0], [0.1], 0)
    with pytest.raises(ValueError, match="fallback"):
        select_indices([0.1, 0.2], [0.0, 1.0], [0.1], 2)


def _footprint(pose):
    return Footprint().polygon(pose)


def test_labels_with_uneven_object_counts_match_brute_force():
    rng = np.random.default_rng(1)
    trajs = paper_trajectories()
    counts = [3, 0, 25, 1, 12]  # an empty step and very different counts
    gt = [rng.uniform((-3, -10), (25, 10), (n, 2)) for n in counts]
    radii = [rng.uniform(0.2, 0.6, n) for n in counts]
    labels = collision_labels(paper_candidates(), gt, radii)
    expected = np.zeros_like(labels)
    for m, t in enumerate(trajs):
        for k in range(1, 5):
            fp = _footprint(t.poses[k])
            expected[m, k - 1] = any(fp.distance(Point(c)) <= r for c, r in zip(gt[k], radii[k]))
    np.testing.assert_array_equal(labels, expected)
    assert not labels[:, 0].any() and 0 < labels.sum() < labels.size
    # A CorridorSet (its footprints kept) and a plain list give the same labels.
    np.testing.assert_array_equal(collision_labels(trajs, gt, radii), labels)
    wide = Footprint(5.0, 2.4)
    np.testing.assert_array_equal(
        collision_labels(CorridorSet(trajs), gt, radii, wide),
        collision_labels(CorridorSet(trajs, wide), gt, radii))


def test_box_labels_match_brute_force_polygons():
    rng = np.random.default_rng(2)
    trajs = paper_trajectories()
    counts = [2, 6, 0, 9, 4]
    gt = [rng.uniform((0, -8), (22, 8), (n, 2)) for n in counts]
    boxes = [np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(3.5, 5.0, n),
                              rng.uniform(1.6, 2.1, n)]) for n in counts]
    radii = [np.ones(n) for n in counts]
    labels = collision_labels(trajs, gt, radii, gt_boxes=boxes)
    expected = np.zeros_like(labels)
    for m, t in enumerate(trajs):
        for k in range(1, 5):
            if counts[k] == 0:
                continue
            heading, length, width = boxes[k].T
            corners = box_corners_many(length, width, heading) + gt[k][:, None]
            expected[m, k - 1] = shapely.intersects(_footprint(t.poses[k]),
                                                    shapely.polygons(corners)).any()
    np.testing.assert_array_equal(labels, expected)
    assert 0 < labels.sum() < labels.size
