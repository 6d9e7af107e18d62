"""The events of the speed profile: each detected object-step and how it is charged.

For :func:`calperun_plan.speed.optimize_speed`: the reachable arc range per step, the path
geometry (the footprint's corners along the path), and for every object-step either a
constant event (``out_of_reach``, ``lateral``, ``behind``, ``ignored``), admitted cheapest
first within ``clear_fraction`` of the budget, or an ``ahead`` halfspace whose threshold is a
function ``G(s)`` of the arc position (see the module docstring of :mod:`calperun_plan.speed`).
The undetected-object tube (:mod:`calperun_plan.tube`) is built here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from calperun_plan.chance import direction_key, inverse_tail, object_steps, tail, z_direction
from calperun_plan.reference import ReferencePath, speed_bounds
from calperun_plan.tube import undetected_tube

if TYPE_CHECKING:
    from calperun_plan.speed import SpeedLimits, SpeedSettings

#: Constant events, in the order they are preferred at equal cost.
CONSTANT_MODES = ("out_of_reach", "lateral", "behind", "ignored")

# ---------------------------------------------------------------------------------------------
@dataclass
class ObjectEvent:
    """One object at one step, with the functions its events need."""

    unit: object
    step: int
    presence: float
    mode: str = "ahead"
    candidate: str = "ahead"  # cheapest constant event, before admission
    terms: list = field(default_factory=list)  # constant mode: [(key, c)], risk Q(c) each
    const_cost: float = np.inf
    obj: object = None  # the ObjectStep
    tangent: np.ndarray | None = None  # path tangent at the object's projection
    direction: np.ndarray | None = None  # ahead mode: the halfspace's direction d
    # ahead mode: collision ⊆ {u'z >= c(s)}, c(s) = (offset - G(s)) / sigma
    sigma: float = 1.0
    offset: float = 0.0
    ahead_key: tuple = ()
    g_grid: np.ndarray | None = None  # G on the profile grid (running max, margin included)


class SpeedFrame:
    """Everything about one planning problem that does not depend on the speed profile."""

    def __init__(self, perception, path_poses, n_steps, dt, v0, limits: SpeedLimits,
                 settings: SpeedSettings, budget):
        self.n, self.dt, self.v0 = n_steps, dt, v0
        self.limits, self.settings, self.budget = limits, settings, budget
        fp = settings.footprint
        h = settings.path_spacing
        # Reachable arc range per step (speed limit only, then with the curvature limit).
        smin, smax = self._reach(np.full(n_steps, limits.speed))
        braking = limits.speed**2 / (2 * limits.deceleration)
        self.path = ReferencePath(path_poses, smax[-1] + braking + 2 * fp.length + 2 * h, h,
                                  back=fp.length + 10.0)
        start = np.concatenate([[0.0], smin[:-1]])
        kappa = self.path.max_curvature(start, smax)
        with np.errstate(divide="ignore"):
            vlat = np.sqrt(limits.lateral_acceleration / kappa)
        # An ego above the limit brakes at full deceleration until it is under it: the plans
        # that start from its state (step k's mean speed is half a step behind its end).
        times = (np.arange(1, n_steps + 1) - 0.5) * dt
        self.vlim = speed_bounds(v0, np.minimum(limits.speed, vlat), limits.deceleration, times)
        self.smin, self.smax = self._reach(self.vlim)
        self.reach = float(self.smax[-1])
        # Profile grid [0, reach + braking distance] and the footprint's corners along it.
        top = self.reach + float(self.vlim.max()) ** 2 / (2 * limits.deceleration) + 1.0
        m = max(int(np.ceil(top / h)), 1)
        self.grid = np.linspace(0.0, top, m + 1)
        self.grid_poses = self.path.pose(self.grid)
        self.corners = fp.corners(self.grid_poses)  # (M, 4, 2)
        kmax = float(self.path.curvature.max()) if len(self.path.curvature) else 0.0
        step = self.grid[1] - self.grid[0]
        # Linear interpolation between grid points of a corner's projection errs by at most
        # step² / 8 times its second derivative, below kappa (1 + kappa rho) for a corner at
        # distance rho from the pose.
        self.margin = step**2 / 8 * kmax * (1 + kmax * fp.circumradius) + 1e-9
        self.kmax = kmax
        self.objects, self.held = object_steps(perception, n_steps)
        self.ignorable: set = set()
        self.pairs = self._pairs()
        if settings.undetected == "static":
            self.und_timesteps = [0]
        else:
            self.und_timesteps = [min(k, perception.n_timesteps - 1) for k in range(1, n_steps + 1)]
        self.tube = undetected_tube(perception, self.path, 0.0, self.reach, fp, self.und_timesteps,
                                    settings.undetected_spacing, settings.undetected_points)

    # -- kinematics ------------------------------------------------------------------------
    def _reach(self, vlim):
        dt, lim = self.dt, self.limits
        vmin, vmax = self.v0, self.v0
        smin, smax = np.zeros(self.n), np.zeros(self.n)
        a, b = 0.0, 0.0
        for k in range(self.n):
            h = dt / 2 if k == 0 else dt  # mean speeds: the first is half a step away
            vmax = min(vlim[k], vmax + lim.acceleration * h)
            vmin = max(0.0, vmin - lim.deceleration * h)
            a, b = a + vmin * dt, b + max(vmax, vmin) * dt
            smin[k], smax[k] = a, b
        return smin, smax

    # -- detected objects ------------------------------------------------------------------
    def _pairs(self) -> list[ObjectEvent]:
        objs = self.objects
        if not objs:
            return []
        means = np.stack([o.mean for o in objs])
        _, q, tangent, normal = self.path.project(means)
        eta_all = np.einsum("ij,ij->i", normal, means - q)
        normal = normal * np.where(eta_all < 0, -1.0, 1.0)[:, None]  # towards the object
        slab = self.settings.slab_sigmas
        radii = np.array([o.radius for o in objs])
        # Footprint corners along each object's tangent and normal, for every grid pose:
        # (K, M, 4), relative to the object's projection q.
        along = (np.einsum("mcd,kd->kmc", self.corners, tangent)
                 - np.einsum("kd,kd->k", q, tangent)[:, None, None])
        across = (np.einsum("mcd,kd->kmc", self.corners, normal)
                  - np.einsum("kd,kd->k", q, normal)[:, None, None])
        hi_all = along.max(axis=2) + (radii + self.margin)[:, None]
        lo_all = along.min(axis=2) - (radii + self.margin)[:, None]
        across_max = across.max(axis=2) + (radii + self.margin)[:, None]
        g_all = np.maximum.accumulate(hi_all, axis=1)
        pairs = []
        for i, o in enumerate(objs):
            t, n = tangent[i], normal[i]
            eta = abs(float(eta_all[i]))
            sig_t, u_t = z_direction(o.chol, t)
            sig_n, u_n = z_direction(o.chol, n)
            off_t = float(t @ (o.mean - q[i]))
            hi, lo, g = hi_all[i], lo_all[i], g_all[i]
            kk = o.step - 1
            reach = self.smax[kk]
            if kk == self.n - 1 and self.settings.terminal_braking:
                # The last step's constraints extend to the stop after the horizon.
                reach += self.vlim[kk] ** 2 / (2 * self.limits.deceleration)
            reach_idx = int(np.searchsorted(self.grid, reach - 1e-12))
            reach_idx = min(reach_idx, len(self.grid) - 1)
            p = o.presence
            pair = ObjectEvent(o.unit, o.step, p, obj=o, tangent=t)
            # Constant events; c is the standardised threshold of {u'z >= c}.
            options = {
                "out_of_reach": [(("ahead",) + direction_key(-u_t),
                                  (off_t - g[reach_idx]) / sig_t)],
                "behind": [(("behind",) + direction_key(u_t),
                            (lo[: reach_idx + 1].min() - off_t) / sig_t)],
            }
            a_slab = slab * sig_t
            reachable = slice(0, reach_idx + 1)
            window = (lo[reachable] <= off_t + a_slab) & (hi[reachable] >= off_t - a_slab)
            # Grow the window by one grid point each side: the footprint moves continuously.
            window = np.convolve(window, np.ones(3), mode="same") > 0
            lat_terms = [(("slab-",) + direction_key(-u_t), slab), (("slab+",) + direction_key(u_t),
                                                                    slab)]
            if window.any():
                lmax = across_max[i, : reach_idx + 1][window].max()
                lat_terms.append((("lateral",) + direction_key(-u_n), (eta - lmax) / sig_n))
            options["lateral"] = lat_terms
            best, best_cost = None, np.inf
            for mode in CONSTANT_MODES[:-1]:
                cost = p * float(sum(tail(c) for _, c in options[mode]))
                if cost < best_cost - 1e-300:
                    best, best_cost = mode, cost
            if p <= best_cost:
                best, best_cost = "ignored", p
            options["ignored"] = []
            pair.mode = best
            pair.terms = options[best]
            pair.const_cost = best_cost
            pairs.append(pair)
        self._assign_constant_modes(pairs)
        # An object's out-of-reach events are the ahead events at the step's reach: for an
        # object that has ahead constraints anyway they are usually nested with them (same
        # direction), so they join them rather than being charged on their own.
        constrained = {p.unit for p in pairs if p.mode == "ahead"}
        for p in pairs:
            if p.mode == "out_of_reach" and p.unit in constrained:
                p.mode = "ahead"
        self._ahead_directions(pairs)
        # Objects that may be ignored instead (tried by optimize_speed): constrained ones of
        # low presence, cheapest first, together within ignore_fraction of the budget.
        cap = self.settings.ignore_fraction * self.budget
        pmax: dict = {}
        for p in pairs:
            if p.mode == "ahead":
                pmax[p.unit] = max(pmax.get(p.unit, 0.0), p.presence)
        spent = 0.0
        for unit, pu in sorted(pmax.items(), key=lambda kv: kv[1]):
            if spent + pu <= cap:
                spent += pu
                self.ignorable.add(unit)
        return pairs

    def _ahead_directions(self, pairs):
        """The halfspace direction of each ahead constraint.

        Candidates are the path tangent at the projection of the object's first ahead
        detection rotated by up to ±75°; each object-step keeps the candidate that lets the ego
        get farthest at that step (with the tightening for the whole budget), the unrotated
        tangent on ties. Object-steps of one tracked object that keep the same candidate share
        a direction, so their events stay nested (one risk for all of them when the
        covariances are proportional). Every candidate gives a valid bound.
        """
        units: dict = {}
        for i, p in enumerate(pairs):
            if p.mode == "ahead":
                units.setdefault(p.unit, []).append(i)
        angles = np.deg2rad([0, 15, -15, 30, -30, 45, -45, 60, -60, 75, -75])
        tb = self.settings.tail
        flat = self.corners.reshape(-1, 2)
        for members in units.values():
            t = pairs[members[0]].tangent
            c, s_ = np.cos(angles), np.sin(angles)
            dirs = np.stack([c * t[0] - s_ * t[1], s_ * t[0] + c * t[1]], axis=1)  # (C, 2)
            # Farthest corner along each direction, per grid point, then its running max.
            reach = np.maximum.accumulate((flat @ dirs.T).reshape(len(self.grid), 4, -1)
                                          .max(axis=1), axis=0)  # (M, C)
            for i in members:
                p = pairs[i]
                o = p.obj
                x = min(0.5, self.budget / max(o.presence, 1e-300))
                y = min(float(inverse_tail(x)), tb.y_max)
                best, best_cap = 0, -np.inf
                for j, d in enumerate(dirs):
                    sig, _ = z_direction(o.chol, d)
                    limit = float(d @ o.mean) - o.radius - self.margin - sig * y
                    idx = int(np.searchsorted(reach[:, j], limit, side="right")) - 1
                    cap = min(self.grid[idx] if idx >= 0 else -1.0, self.smax[o.step - 1])
                    if cap > best_cap + 1e-9:
                        best, best_cap = j, cap
                d = dirs[best]
                sig, u = z_direction(o.chol, d)
                # collision ⊆ {d'(x - m) <= G(s)}, G = farthest grown footprint along d.
                p.g_grid = reach[:, best] - float(d @ o.mean) + o.radius + self.margin
                p.sigma, p.offset, p.ahead_key = sig, 0.0, direction_key(-u)
                p.direction = d

    def _assign_constant_modes(self, pairs):
        """Admit constant events, cheapest object-step first, while all admitted events
        together cost at most ``clear_fraction`` of the budget; the rest become ahead
        constraints. Nested events of a group cost what its most expensive member costs, so a
        member adds only the increase of its group's cost."""
        cap = self.settings.clear_fraction * self.budget
        order = sorted((i for i, p in enumerate(pairs) if p.mode != "ahead"),
                       key=lambda i: pairs[i].const_cost)
        for p in pairs:
            p.candidate, p.mode = p.mode, "ahead"
        spent = 0.0
        groups: dict = {}
        for i in order:
            p = pairs[i]
            key = (p.unit, p.candidate, tuple(k for k, _ in p.terms))
            members = groups.get(key, [])
            old = group_cost([pairs[j] for j in members], p.candidate)
            new = group_cost([pairs[j] for j in members] + [p], p.candidate)
            if spent + new - old <= cap:
                spent += new - old
                groups[key] = members + [i]
                p.mode = p.candidate


def group_cost(members, mode) -> float:
    """Risk of the union of nested constant events: p_max times, per term direction, the tail
    of the smallest threshold."""
    if not members:
        return 0.0
    pmax = max(p.presence for p in members)
    if mode == "ignored":
        return pmax
    n_terms = len(members[0].terms)
    cost = pmax * sum(float(tail(min(p.terms[j][1] for p in members))) for j in range(n_terms))
    return min(cost, 1.0)


_CORRIDORS: dict = {}



def constant_groups(pairs):
    """Groups of nested constant events: (cost, member indices)."""
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "ahead":
            continue
        key = (p.unit, p.mode, tuple(k for k, _ in p.terms))
        buckets.setdefault(key, []).append(i)
    return [(group_cost([pairs[i] for i in members], key[1]), members)
            for key, members in buckets.items()]


def ahead_groups(pairs):
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "ahead":
            buckets.setdefault((p.unit, p.ahead_key), []).append(i)
    return list(buckets.values())

