"""One MPC frame: the reference path, the detected object-steps and their halfspace events,
the reachable set and the undetected-object tube (:func:`calperun_plan.mpc.plan_mpc`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calperun_plan.braking import straight_braking_poses
from calperun_plan.cache import BoundedCache
from calperun_plan.chance import object_steps, reaches, tail, z_directions
from calperun_plan.constraints import ChanceConstraints
from calperun_plan.constraints_casadi import smooth_support
from calperun_plan.mpc_settings import MPCSettings
from calperun_plan.plan import Plan
from calperun_plan.reference import reference_path, speed_bounds
from calperun_plan.trajectories import Trajectory
from calperun_plan.tube import undetected_tube

#: The MPC's own corridor cache: its stopping points start at the ego's position, which moves
#: every frame, so its entries would only push out the speed planner's.
_CORRIDORS = BoundedCache(4)


@dataclass
class MPCEvent:
    """One detected object-step: constrained by a halfspace, or a constant (clear) event."""

    obj: object  # ObjectStep
    mode: str = "constrained"  # or "clear"
    direction: np.ndarray | None = None  # from the object towards the ego
    clear_c: float = np.inf


def static_units(objs) -> set:
    """Objects whose every detection is identical over their steps: a standing tracked
    object, or a detection held beyond the perception's horizon."""
    if not objs:
        return set()
    first: dict = {}
    f = np.array([first.setdefault(o.unit, i) for i, o in enumerate(objs)])
    # np.allclose(x, x_first, atol) per object-step, all at once (its rtol of 1e-5 kept).
    same = np.ones(len(objs), dtype=bool)
    for values, atol in ((np.stack([o.mean for o in objs]), 1e-9),
                         (np.stack([o.cov for o in objs]).reshape(len(objs), -1), 1e-12)):
        same &= np.all(np.abs(values - values[f]) <= atol + 1e-5 * np.abs(values[f]), axis=1)
    return set(first) - {objs[i].unit for i in np.flatnonzero(~same)}


class MPCFrame:
    """One frame: reference path, objects, reachable set, undetected tube."""

    def __init__(self, perception, state, reference: Trajectory, n, dt, budget,
                 settings: MPCSettings):
        self.perception, self.state, self.n, self.dt = perception, state, n, dt
        self.budget, self.settings = budget, settings
        self.internal_budget = budget  # what the NLP plans under (lowered after a miss)
        self.guide: Plan | None = None  # the convex speed profile of a cold start
        lim, fp = settings.limits, settings.vehicle.footprint
        v0 = state[3]
        # Upper speed bound at each pose: the limit, or braking from above it.
        self.vmax = speed_bounds(v0, lim.speed, lim.deceleration, np.arange(n + 1) * dt)
        # Reachable distance per step (speed and acceleration limits only).
        v, d, reach = v0, 0.0, np.zeros(n)
        for k in range(n):
            v = min(self.vmax[k + 1], v + lim.acceleration * dt)
            d += max(v, self.vmax[k]) * dt
            reach[k] = d
        self.reach = reach
        start = reference.poses[0]
        offset = float(np.hypot(*(state[:2] - start[:2])))
        self.path = reference_path(reference.poses, reach[-1] + offset + 2 * fp.length + 5.0,
                                  0.2, back=fp.length + 10.0)
        xi0, _, _, _ = self.path.project(state[None, :2])
        self.s_start = float(xi0[0])
        # Reference speed at each step (the reference's step speeds, the last one held).
        speeds = reference.step_lengths / reference.dt
        times = (np.arange(1, n + 1) - 0.5) * dt
        idx = np.minimum((times / reference.dt).astype(int), len(speeds) - 1)
        self.v_ref = speeds[idx]
        self.objects, self.held = object_steps(perception, n)
        # The chance-constraint layer fills the NLP's constraints and claims the plans, over
        # the same object-steps (in the pairs' order).
        self.layer = ChanceConstraints(perception, budget, footprint=fp,
                                       undetected=settings.undetected)
        self.layer._steps[n] = self.objects
        self.static = static_units(self.objects)
        self.tube = self._tube(perception)

    # -- undetected --------------------------------------------------------------------------
    def _tube(self, perception):
        # The ego's own footprint along the path: inside the NLP the tube only steers, the
        # final claim is the plan's exact corridor.
        st = self.settings
        self.und_timesteps = [0] if st.undetected == "static" else [
            min(k, perception.n_timesteps - 1) for k in range(1, self.n + 1)]
        return undetected_tube(perception, self.path, self.s_start, self.reach[-1] + 1.0,
                               st.vehicle.footprint, self.und_timesteps,
                               st.undetected_spacing, st.undetected_points, margin=0.5,
                               cache=_CORRIDORS)

    def undetected_majorant(self, anchor):
        """(value, left, right, anchor) of the static charge, or zeros."""
        if self.tube is None:
            return 0.0, 0.0, 0.0, 0.0
        if self.settings.undetected == "static":
            m = self.tube.majorant(anchor, 0)
            return m.value, m.left, m.right, m.anchor
        # per step: a constant, the tube's charge of every step at its reach
        total = sum(float(self.tube.bound(self.s_start + self.reach[k], t))
                    for k, t in enumerate(self.und_timesteps))
        return total, 0.0, 0.0, 0.0

    # -- objects -----------------------------------------------------------------------------
    def pairs(self, guess):
        """Object-steps with their halfspace directions for the linearisation ``guess``
        (poses (N+1, 3)) or, when None, the cold-start heuristic along the path."""
        st = self.settings
        fp = st.vehicle.footprint
        out = []
        if not self.objects:
            return out
        objs = self.objects
        means = np.stack([o.mean for o in objs])
        chol = np.stack([o.chol for o in objs])
        cov = np.stack([o.cov for o in objs])
        steps = np.array([o.step for o in objs])
        _, _, tangent, normal = self.path.project(means)
        # Constant "clear" event: the footprint stays within reach + circumradius of the
        # start, so {n'(p0 - x) <= R + r} with n from the object to the start holds.
        d0 = self.state[:2] - means
        dist = np.hypot(d0[:, 0], d0[:, 1])
        away = dist > 1e-9
        towards = d0 / np.where(away, dist, 1.0)[:, None]
        sig0, _ = z_directions(chol, towards)
        radii = reaches(objs, towards)  # the object's footprint towards the start
        radius = self.reach[steps - 1] + fp.circumradius
        if st.terminal_braking:
            radius = radius + np.where(steps == self.n,
                                       st.limits.speed**2 / (2 * st.limits.deceleration), 0.0)
        clear_c = np.where(away, (dist - radius - radii) / np.where(away, sig0, 1.0), np.inf)
        out = [MPCEvent(o, clear_c=float(c)) for o, c in zip(objs, clear_c)]
        # Directions: the candidate with the largest standardised margin at the guess (both
        # poses of the step); one direction for all steps of a static track (the one whose
        # worst margin over the steps is largest), so that its events stay nested.
        # Candidates: -t, t, n, -n, the unit vectors to the step's two poses and their mean
        # (where not at the object), and rotations of the last of those by up to 45°.
        eps = st.support_smoothing
        poses = np.stack([guess[steps - 1], guess[steps]], axis=1)  # (K, 2, 3)
        points = np.stack([poses[:, 0, :2], poses[:, 1, :2], poses[:, :, :2].mean(axis=1)],
                          axis=1)  # (K, 3, 2)
        diff = points - means[:, None, :]
        dd = np.hypot(diff[..., 0], diff[..., 1])
        valid = dd > 1e-6
        unit = diff / np.where(valid, dd, 1.0)[..., None]
        mid = -normal.copy()
        for j in range(3):  # the last valid one
            mid = np.where(valid[:, j, None], unit[:, j], mid)
        angles = np.deg2rad([15, -15, 30, -30, 45, -45])
        c, s_ = np.cos(angles), np.sin(angles)
        rot = np.stack([c * mid[:, None, 0] - s_ * mid[:, None, 1],
                        s_ * mid[:, None, 0] + c * mid[:, None, 1]], axis=-1)  # (K, 6, 2)
        cands = np.concatenate([np.stack([-tangent, tangent, normal, -normal], axis=1), unit,
                                rot], axis=1)  # (K, 13, 2)
        usable = np.concatenate([np.ones((len(objs), 4), bool), valid,
                                 np.ones((len(objs), 6), bool)], axis=1)
        margin = np.where(usable, _margins_many(cands, poses, means, cov, reaches(objs, cands),
                                                fp, eps), -np.inf)
        best = cands[np.arange(len(objs)), np.argmax(margin, axis=1)]
        static_items: dict = {}
        for i, o in enumerate(objs):
            if o.unit in self.static:
                static_items.setdefault(o.unit, []).append(i)
        for items in static_items.values():
            pool = cands[items][usable[items]]  # in item order, unusable ones left out
            worst = np.full(len(pool), np.inf)
            for i in items:
                worst = np.minimum(worst, margins(pool, poses[i], objs[i], fp, eps))
            best[items] = pool[int(np.argmax(worst))]
        for i, pair in enumerate(out):
            pair.direction = best[i]
        self._admit_clear(out)
        return out

    def _admit_clear(self, pairs):
        cap = self.settings.clear_fraction * self.budget
        if not pairs:
            return
        c = np.array([p.clear_c for p in pairs])
        presence = np.array([p.obj.presence for p in pairs])
        q = tail(c)
        order = np.argsort(presence * q, kind="stable")
        keys = event_keys(pairs)
        # Identical events (a static object's steps) count once: per event, the largest
        # presence times the tail of the smallest threshold (as clear_cost computes).
        # (Python floats in the loop: the same double arithmetic without numpy's scalars.)
        c, presence, q = c.tolist(), presence.tolist(), q.tolist()
        events: dict = {}
        spent = 0.0
        for i in order.tolist():
            if not math.isfinite(c[i]):
                continue
            pmax, cmin, qmin = events.get(keys[i], (0.0, math.inf, 0.0))
            old = pmax * qmin if pmax > 0 else 0.0
            if c[i] < cmin:
                cmin, qmin = c[i], q[i]
            pmax = max(pmax, presence[i])
            new = pmax * qmin
            if spent + new - old <= cap:
                spent += new - old
                events[keys[i]] = (pmax, cmin, qmin)
                pairs[i].mode = "clear"

    def fallback_poses(self):
        """Straight braking from the state at the deceleration limit."""
        return straight_braking_poses(self.state[:3], self.state[3],
                                      self.settings.limits.deceleration, self.n, self.dt)


def margins(cands, poses, o, footprint, eps) -> np.ndarray:
    """Standardised margin ``min_j (d'(p_j - m) - supp(d, theta_j) - r) / sigma_d`` of each
    candidate direction (C, 2) at the poses (2, 3) of a step."""
    sig = np.sqrt(np.maximum(np.einsum("ci,ij,cj->c", cands, o.cov, cands), 0.0) + 1e-12)
    out = np.full(len(cands), np.inf)
    for pose in poses:
        supp = smooth_support(cands.T, pose[2], footprint, eps)
        out = np.minimum(out, cands @ (pose[:2] - o.mean) - supp - o.reach(cands))
    return out / sig


def _margins_many(cands, poses, means, cov, radii, footprint, eps) -> np.ndarray:
    """:func:`margins` of K object-steps at once: candidates (K, C, 2), poses (K, 2, 3),
    ``radii`` (K, C) the objects' reach along each candidate."""
    # (d' cov d can round below zero for a singular covariance of a large scale)
    sig = np.sqrt(np.maximum(np.einsum("kci,kij,kcj->kc", cands, cov, cands), 0.0) + 1e-12)
    out = np.full(cands.shape[:2], np.inf)
    for j in range(2):
        th = poses[:, j, 2][:, None]
        c, s = np.cos(th), np.sin(th)
        along = cands[..., 0] * c + cands[..., 1] * s
        across = -cands[..., 0] * s + cands[..., 1] * c
        supp = (footprint.length / 2 * np.sqrt(along**2 + eps**2)
                + footprint.width / 2 * np.sqrt(across**2 + eps**2))
        gap = np.einsum("kcd,kd->kc", cands, poses[:, j, :2] - means)
        out = np.minimum(out, gap - supp - radii)
    return out / sig


def _value_keys(means, covs) -> list:
    """Detection values as bytes, equal exactly when the rounded values are (``+ 0.0`` makes
    ``-0.0`` and ``0.0`` one key)."""
    means = np.round(np.asarray(means, dtype=float), 9) + 0.0
    covs = np.round(np.asarray(covs, dtype=float), 12) + 0.0
    return [m.tobytes() + v.tobytes() for m, v in zip(means, covs)]


def event_key(p) -> tuple:
    """Clear events of one object that are the same event: same detection values."""
    return (p.obj.unit, _value_keys(p.obj.mean[None], p.obj.cov.reshape(1, -1))[0])


def event_keys(pairs) -> list:
    """:func:`event_key` of each event, at once."""
    values = _value_keys(np.stack([p.obj.mean for p in pairs]),
                         np.stack([p.obj.cov for p in pairs]).reshape(len(pairs), -1))
    return [(p.obj.unit, v) for p, v in zip(pairs, values)]


def clear_cost(members) -> float:
    """Nested clear events of one object: the direction differs per step unless the object
    is static, so they are added (Boole) except for identical ones."""
    if not members:
        return 0.0
    by_event: dict = {}
    for p, key in zip(members, event_keys(members)):  # the keys of all members at once
        by_event.setdefault(key, []).append(p)
    total = 0.0
    for group in by_event.values():
        total += max(p.obj.presence for p in group) * float(tail(min(p.clear_c for p in group)))
    return min(total, 1.0)
