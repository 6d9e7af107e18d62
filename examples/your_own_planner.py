"""Write your own chance-constrained planner: a lane change on a logged frame.

The planner below is a point-mass model in cvxpy (longitudinal and lateral double integrator)
that may stay in its lane or change to the next one to get past pedestrians. The chance
constraint P(collision with any pedestrian, detected or not, in steps 1..N) <= budget comes
from :class:`calperun_plan.constraints.ChanceConstraints`: ``cc.cvxpy`` puts it into the
problem (risk allocated over objects and steps by the solver, DPP so the problem is built once
and re-solved for every frame), ``cc.update`` linearises at the last solution, and
``cc.risk`` re-checks the solution exactly and gives the claim (a ``Risk``, as the built-in
planners return). Registered as ``"lane-change"``, it is then validated against the logged
ground truth like the built-in planners (:func:`calperun_plan.validate.evaluate_logs`), also
from the command line, which imports this file first::

    calperun validate --plugin examples/your_own_planner.py --planner lane-change --simulate 20

Run::

    python examples/your_own_planner.py            # 60 frames
    python examples/your_own_planner.py --quick    # 6 frames, one budget
    python examples/your_own_planner.py --out summary.json   # also write the numbers
"""

from __future__ import annotations

import argparse
import json
import sys

import cvxpy as cp
import numpy as np

import perception
from calperun_plan.constraints import ChanceConstraints
from calperun_plan.plan import Plan, register_planner
from calperun_plan.trajectories import Footprint, Trajectory, braking_poses

NAME = "lane-change"
_PROBLEMS: dict = {}  # (N, dt, footprint, lane) -> (cc, problem, positions), built once


# --- the user's planner (under 60 lines) ------------------------------------------------------
def _problem(perc, budget, n, fp, lane, v0):
    key = (n, perc.dt, fp, lane)
    brake = braking_poses(v0, 6.0, n, perc.dt)  # linearise first where the ego surely gets
    if key in _PROBLEMS:
        cc, prob, p = _PROBLEMS[key]
        cc.update(perc, risk_budget=budget, headings=np.zeros(n), guess=brake)
        return cc, prob, p
    dt = perc.dt
    cc = ChanceConstraints(perc, budget, footprint=fp)
    p, v, a = cp.Variable((n + 1, 2)), cp.Variable((n + 1, 2)), cp.Variable((n, 2))
    cons = [p[0] == 0, v[0] == np.array([v0, 0.0]), v[1:] == v[:-1] + dt * a,
            p[1:] == p[:-1] + dt * v[:-1] + 0.5 * dt**2 * a,
            a[:, 0] >= -6.0, a[:, 0] <= 2.5, cp.abs(a[:, 1]) <= 3.0,
            v[:, 0] >= 0, v[:, 0] <= 12.0, cp.abs(v[:, 1]) <= 3.0]
    cons += cc.cvxpy(p[1:, 0], p[1:, 1], np.zeros(n), start=(0.0, 0.0, 0.0), guess=brake,
                     slots=32)
    cost = p[n, 0] - 2.0 * cp.abs(p[n, 1] - lane) - 0.01 * cp.sum_squares(a)
    prob = cp.Problem(cp.Maximize(cost), cons)
    _PROBLEMS[key] = (cc, prob, p)
    return cc, prob, p


def lane_change_planner(perception, risk_budget, *, candidates=None, bound="union",
                        lanes=(0.0, 3.5), speed=10.0, passes=2, **unused) -> Plan:
    n = 4 if candidates is None else candidates.n_steps
    fp = Footprint() if candidates is None else candidates.footprint
    best = None
    for lane in lanes:
        cc, prob, p = _problem(perception, risk_budget, n, fp, lane, speed)
        for _ in range(passes):  # sequential convex programming: re-linearise, re-solve
            prob.solve(solver=cp.CLARABEL)
            if prob.status != cp.OPTIMAL:
                break
            xy = p.value
            step = np.diff(xy, axis=0)
            heading = np.arctan2(step[:, 1], np.maximum(step[:, 0], 1e-6))
            poses = np.column_stack([xy, np.r_[0.0, heading]])
            risk = cc.risk(poses)  # the exact claim
            if risk.total <= risk_budget and (best is None or xy[-1, 0] > best[0][-1, 0]):
                best = (poses, risk)
            cc.update(headings=heading, guess=poses)
    if best is None:  # brake, claiming the risk the braking trajectory carries
        poses = braking_poses(speed, 6.0, n, perception.dt)
        risk = ChanceConstraints(perception, risk_budget, footprint=fp).risk(poses)
        return Plan(Trajectory(poses, perception.dt, name="braking", braking=True), risk,
                    "fallback", risk_budget, {"planner": NAME})
    return Plan(Trajectory(best[0], perception.dt, name=NAME), best[1], "ok", risk_budget,
                {"planner": NAME})


register_planner(NAME, lane_change_planner)


# --- plan one logged frame, then validate on many ---------------------------------------------
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="6 frames, one budget")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the summary to this JSON file")
    args = parser.parse_args(argv)
    from calperun_plan.validate import evaluate_logs
    from perception.scenes import simulate_frames

    n_frames = args.frames or (6 if args.quick else 60)
    frames = list(simulate_frames(n_frames, seed=args.seed))
    frame = frames[0]
    perc = perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
    plan = lane_change_planner(perc, 0.05)
    print(f"One frame: {plan.status}, progress {plan.progress:.1f} m, lateral "
          f"{plan.trajectory.poses[-1, 1]:.2f} m, claimed risk {plan.risk.total:.4f} "
          f"(undetected {plan.risk.undetected:.4f})")
    budgets = (0.05,) if args.quick else (0.01, 0.05, 0.1, 0.2)
    report = evaluate_logs(frames, methods=("uncal",), budgets=budgets, planner=NAME,
                           cost_maps=False, progress=False)
    sweep, name = report.sweep, "uncal ROQ"
    rows = []
    for b, budget in enumerate(sweep.budgets):
        ok = ~sweep.fallback[name][b]
        rows.append({"budget": float(budget), "collision_rate": sweep.collided[name][b].mean(),
                     "fallback_rate": float(1 - ok.mean()),
                     "max_claimed_ok": float(sweep.claimed[name][b][ok].max(initial=0.0)),
                     "mean_progress": float(sweep.progress[name][b].mean())})
        print("budget {budget:5.3f}: collision rate {collision_rate:.3f}, fallback rate "
              "{fallback_rate:.2f}, largest claim of an ok plan {max_claimed_ok:.4f}, mean "
              "progress {mean_progress:.1f} m".format(**rows[-1]))
    if args.out:
        summary = {"frame": {"status": plan.status, "risk": plan.risk.total,
                             "progress": plan.progress}, "frames": n_frames, "sweep": rows}
        with open(args.out, "w") as fh:
            json.dump(summary, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
