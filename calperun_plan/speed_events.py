"""The events of the along-path chance constraints: each detected object-step and its charge.

For :mod:`calperun_plan.constraints_path` (and so :func:`calperun_plan.speed.optimize_speed`):
the path geometry (the footprint's corners along the path, on a fine grid), and for every
object-step either a constant event (``out_of_reach``, ``lateral``, ``behind``, ``ignored``),
admitted cheapest first within ``clear_fraction`` of the budget, or an ``ahead`` halfspace
whose threshold is a function ``G(s)`` of the arc position (see the module docstring of
:mod:`calperun_plan.constraints_path`). The undetected-object tube (:mod:`calperun_plan.tube`)
is built here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calperun_plan.chance import (
    direction_keys,
    inverse_tail,
    object_steps,
    reaches,
    tail,
    z_directions,
)
from calperun_plan.tube import undetected_tube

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
    normal: np.ndarray | None = None  # path normal there, towards the object
    direction: np.ndarray | None = None  # ahead mode: the halfspace's direction d
    # ahead mode: collision ⊆ {u'z >= c(s)}, c(s) = (offset - G(s)) / sigma
    sigma: float = 1.0
    offset: float = 0.0
    ahead_key: tuple = ()
    g_grid: np.ndarray | None = None  # G on the profile grid (running max, margin included)


class PathEvents:
    """Every detected object-step along a path and how it is charged, for one perception.

    What does not depend on the arc positions: the path geometry on a fine grid (the
    footprint's corners along it), each object-step's event (constant, or an ``ahead``
    halfspace with its threshold ``G`` on the grid), the objects that may be ignored, and the
    undetected-object tube. Built by :class:`calperun_plan.constraints_path.PathConstraints`.

    Parameters
    ----------
    perception : Perception
    path : ReferencePath
    n : int
        Number of steps.
    smax : ndarray (N,)
        Largest arc position the ego can reach at each step (the program keeps ``s <= smax``).
    budget : float
    footprint : Footprint
    tail : TailBound
    options : PathOptions
    braking_reach : float or None
        Largest stopping distance beyond ``s_N`` (terminal braking), None without it.
    extent : float
        Arc length the grid covers (at least ``smax[-1] + braking_reach``).
    undetected : {"static", "per_step"} or shapely geometry
    objects : tuple (object-steps, held steps), optional
        :func:`calperun_plan.chance.object_steps` of the perception, if already known.
    """

    def __init__(self, perception, path, n, smax, budget, *, footprint, tail, options,
                 braking_reach, extent, undetected, objects=None):
        self.n, self.budget, self.path = n, budget, path
        self.footprint, self.tail, self.options = footprint, tail, options
        self.braking_reach = braking_reach
        fp = footprint
        h = options.spacing
        self.smax = np.asarray(smax, dtype=float)
        self.reach = float(self.smax[-1])
        # Profile grid [0, extent] and the footprint's corners along it.
        m = max(int(np.ceil(extent / h)), 1)
        self.grid = np.linspace(0.0, extent, m + 1)
        self.grid_poses = self.path.pose(self.grid)
        th = self.grid_poses[:, 2]
        self._heading_vectors = np.stack([np.cos(th), np.sin(th)], axis=1)
        kmax = float(self.path.curvature.max()) if len(self.path.curvature) else 0.0
        step = self.grid[1] - self.grid[0]
        # Linear interpolation between grid points of a corner's projection errs by at most
        # step² / 8 times its second derivative, below kappa (1 + kappa rho) for a corner at
        # distance rho from the pose.
        self.margin = step**2 / 8 * kmax * (1 + kmax * fp.circumradius) + 1e-9
        self.kmax = kmax
        self.objects, self.held = object_steps(perception, n) if objects is None else objects
        self.ignorable: set = set()
        self.pairs = self._pairs()
        if not isinstance(undetected, str):
            self.und_timesteps = []  # a fixed region: charged as a constant
        elif undetected == "static":
            self.und_timesteps = [0]
        else:
            self.und_timesteps = [min(k, perception.n_timesteps - 1) for k in range(1, n + 1)]
        self.tube = (None if not self.und_timesteps else
                     undetected_tube(perception, self.path, 0.0, self.reach, fp,
                                     self.und_timesteps, options.undetected_spacing,
                                     options.undetected_points))

    def _extent(self, dirs):
        """For unit directions (K, 2): the footprint centre's coordinate along each at every
        grid pose and how far the footprint reaches beyond it, ``L/2 |d'h| + W/2 |d'h_perp|``
        (its farthest corner), both (M, K)."""
        fp = self.footprint
        centre = self.grid_poses[:, :2] @ dirs.T
        h = self._heading_vectors
        reach = (fp.length / 2 * np.abs(h @ dirs.T)
                 + fp.width / 2 * np.abs(np.stack([-h[:, 1], h[:, 0]], axis=1) @ dirs.T))
        return centre, reach

    # -- detected objects ------------------------------------------------------------------
    def _pairs(self) -> list[ObjectEvent]:
        objs = self.objects
        if not objs:
            return []
        means = np.stack([o.mean for o in objs])
        _, q, tangent, normal = self.path.project(means)
        eta_all = np.einsum("ij,ij->i", normal, means - q)
        normal = normal * np.where(eta_all < 0, -1.0, 1.0)[:, None]  # towards the object
        slab = self.options.slab_sigmas
        # Footprint corners along each object's tangent and normal, for every grid pose:
        # (K, M, 4), relative to the object's projection q.
        m = len(self.grid)
        centre_t, reach_t = self._extent(tangent)  # (M, K) each
        centre_n, reach_n = self._extent(normal)
        # The object's reach along the tangent and the normal: its radius, or a box's support.
        grow = reaches(objs, tangent) + self.margin
        grow_n = reaches(objs, normal) + self.margin
        hi_all = (centre_t + reach_t - np.einsum("kd,kd->k", q, tangent) + grow).T  # (K, M)
        lo_all = (centre_t - reach_t - np.einsum("kd,kd->k", q, tangent) - grow).T
        across_max = (centre_n + reach_n - np.einsum("kd,kd->k", q, normal) + grow_n).T
        g_all = np.maximum.accumulate(hi_all, axis=1)
        # Every object-step at once: standard deviations and z-space directions along the
        # tangent and the normal, reach, and the thresholds of the constant events.
        chol = np.stack([o.chol for o in objs])
        sig_t, u_t = z_directions(chol, tangent)
        sig_n, u_n = z_directions(chol, normal)
        off_t = np.einsum("kd,kd->k", tangent, means - q)
        eta = np.abs(eta_all)
        steps = np.array([o.step for o in objs])
        reach = self.smax[steps - 1].copy()
        if self.braking_reach is not None:
            # The last step's constraints extend to the stop after the horizon.
            reach[steps == self.n] += self.braking_reach
        reach_idx = np.minimum(np.searchsorted(self.grid, reach - 1e-12), m - 1)
        rows = np.arange(len(objs))
        reachable = np.arange(m)[None, :] <= reach_idx[:, None]  # (K, M)
        c_oor = (off_t - g_all[rows, reach_idx]) / sig_t
        c_beh = (np.where(reachable, lo_all, np.inf).min(axis=1) - off_t) / sig_t
        a_slab = slab * sig_t
        window = (reachable & (lo_all <= (off_t + a_slab)[:, None])
                  & (hi_all >= (off_t - a_slab)[:, None]))
        # Grow the window by one grid point each side: the footprint moves continuously.
        grown = window.copy()
        grown[:, 1:] |= window[:, :-1]
        grown[:, :-1] |= window[:, 1:]
        grown &= reachable
        has_window = grown.any(axis=1)
        lmax = np.where(grown, across_max, -np.inf).max(axis=1)
        c_lat = np.where(has_window, (eta - lmax) / sig_n, np.inf)
        presence = np.array([o.presence for o in objs])
        q_slab = float(tail(slab))
        costs = np.stack([presence * tail(c_oor),
                          presence * np.where(has_window, q_slab + q_slab + tail(c_lat),
                                              q_slab + q_slab),
                          presence * tail(c_beh)], axis=1)  # CONSTANT_MODES order
        best = np.argmin(costs, axis=1)
        best_cost = costs[rows, best]
        key_t, key_mt, key_mn = (direction_keys(u) for u in (u_t, -u_t, -u_n))
        # The loop reads Python floats and ints (numpy scalars cost more to index and compare).
        p_l, cost_l, best_l = presence.tolist(), best_cost.tolist(), best.tolist()
        oor_l, beh_l, lat_l = c_oor.tolist(), c_beh.tolist(), c_lat.tolist()
        window_l = has_window.tolist()
        pairs = []
        for i, o in enumerate(objs):
            pair = ObjectEvent(o.unit, o.step, p_l[i], obj=o, tangent=tangent[i],
                               normal=normal[i])
            # Constant events; c is the standardised threshold of {u'z >= c}.
            mode = CONSTANT_MODES[best_l[i]]
            if p_l[i] <= cost_l[i]:
                pair.mode, pair.terms, pair.const_cost = "ignored", [], p_l[i]
            else:
                if mode == "out_of_reach":
                    terms = [(("ahead",) + key_mt[i], oor_l[i])]
                elif mode == "behind":
                    terms = [(("behind",) + key_t[i], beh_l[i])]
                else:
                    terms = [(("slab-",) + key_mt[i], slab), (("slab+",) + key_t[i], slab)]
                    if window_l[i]:
                        terms.append((("lateral",) + key_mn[i], lat_l[i]))
                pair.mode, pair.terms, pair.const_cost = mode, terms, cost_l[i]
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
        cap = self.options.ignore_fraction * self.budget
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
        tb = self.tail
        if not units:
            return
        c, s_ = np.cos(angles), np.sin(angles)
        n_c = len(angles)
        # Every unit's candidates at once: (U, C, 2), and per grid point the farthest corner
        # along each, then its running max: (M, U, C).
        t = np.stack([pairs[members[0]].tangent for members in units.values()])
        dirs = np.stack([c * t[:, :1] - s_ * t[:, 1:], s_ * t[:, :1] + c * t[:, 1:]], axis=2)
        centre, extent = self._extent(dirs.reshape(-1, 2))
        reach = np.maximum.accumulate(centre + extent, axis=0).reshape(len(self.grid), -1, n_c)
        members = [i for ms in units.values() for i in ms]
        unit_of = np.repeat(np.arange(len(units)), [len(ms) for ms in units.values()])
        objs = [pairs[i].obj for i in members]
        chol = np.stack([o.chol for o in objs])
        mean = np.stack([o.mean for o in objs])
        x = np.minimum(0.5, self.budget / np.maximum([o.presence for o in objs], 1e-300))
        y = np.minimum(inverse_tail(x), tb.y_max)
        cand = dirs[unit_of]  # (P, C, 2)
        radius = reaches(objs, cand)  # (P, C): the objects' reach along each candidate
        g = np.einsum("pji,pcj->pci", chol, cand)
        sig = np.hypot(g[..., 0], g[..., 1])  # (P, C)
        limit = (np.einsum("pcd,pd->pc", cand, mean) - (radius + self.margin)
                 - sig * y[:, None])
        smax = self.smax[[o.step - 1 for o in objs]]
        # Grid index of the last point each candidate lets the ego reach (the reach is
        # nondecreasing along the grid, so it is a count), capped by the step's reach.
        idx = np.empty(limit.shape, dtype=np.int64)  # (P, C)
        for u in range(len(units)):
            at = np.flatnonzero(unit_of == u)
            for j in range(n_c):  # a count of a nondecreasing column: a binary search
                idx[at, j] = np.searchsorted(reach[:, u, j], limit[at, j], side="right") - 1
        cap = np.minimum(np.where(idx >= 0, self.grid[np.maximum(idx, 0)], -1.0),
                         smax[:, None])
        best = np.zeros(len(objs), dtype=int)
        best_cap = np.full(len(objs), -np.inf)
        for j in range(n_c):  # first candidate that gets more than 1 nm farther
            better = cap[:, j] > best_cap + 1e-9
            best[better], best_cap[better] = j, cap[better, j]
        rows = np.arange(len(objs))
        d = cand[rows, best]
        sig_d, u = z_directions(chol, d)
        keys = direction_keys(-u)
        # collision ⊆ {d'(x - m) <= G(s)}, G = farthest grown footprint along d.
        g_grid = (reach[:, unit_of, best].T - np.einsum("pd,pd->p", d, mean)[:, None]
                  + (radius[rows, best] + self.margin)[:, None])
        for n_, i in enumerate(members):
            p = pairs[i]
            p.g_grid = g_grid[n_]
            p.sigma, p.offset, p.ahead_key = float(sig_d[n_]), 0.0, keys[n_]
            p.direction = d[n_]

    def _assign_constant_modes(self, pairs):
        """Admit constant events, cheapest object-step first, while all admitted events
        together cost at most ``clear_fraction`` of the budget; the rest become ahead
        constraints. Nested events of a group cost what its most expensive member costs, so a
        member adds only the increase of its group's cost."""
        cap = self.options.clear_fraction * self.budget
        order = sorted((i for i, p in enumerate(pairs) if p.mode != "ahead"),
                       key=lambda i: pairs[i].const_cost)
        for p in pairs:
            p.candidate, p.mode = p.mode, "ahead"
        # Every term's tail in one call; a group keeps each term's smallest threshold with
        # its tail (the tail of the smaller of two thresholds is the tail of that one).
        flat = [c for i in order for _, c in pairs[i].terms]
        q_all = iter(tail(np.array(flat, dtype=float)).tolist())
        spent = 0.0
        groups: dict = {}  # key -> (p_max, [(threshold, tail)] per term) of admitted members
        for i in order:
            p = pairs[i]
            key = (p.unit, p.candidate, tuple(k for k, _ in p.terms))
            terms = [(c, next(q_all)) for _, c in p.terms]
            if key in groups:
                pmax, cmin = groups[key]
                old = _union_cost_of_tails(pmax, [q for _, q in cmin], p.candidate)
                pmax = max(pmax, p.presence)
                cmin = [b if b[0] < a[0] else a for a, b in zip(cmin, terms)]
            else:
                old, pmax, cmin = 0.0, p.presence, terms
            new = _union_cost_of_tails(pmax, [q for _, q in cmin], p.candidate)
            if spent + new - old <= cap:
                spent += new - old
                groups[key] = (pmax, cmin)
                p.mode = p.candidate


def group_cost(members, mode) -> float:
    """Risk of the union of nested constant events: p_max times, per term direction, the tail
    of the smallest threshold."""
    if not members:
        return 0.0
    pmax = max(p.presence for p in members)
    n_terms = len(members[0].terms)
    return _union_cost(pmax, [min(p.terms[j][1] for p in members) for j in range(n_terms)],
                       mode)


def _union_cost(pmax: float, thresholds, mode: str) -> float:
    """The union bound of an event group from its terms' thresholds (in term order)."""
    return _union_cost_of_tails(pmax, [float(tail(c)) for c in thresholds], mode)


def _union_cost_of_tails(pmax: float, tails, mode: str) -> float:
    """:func:`_union_cost` from the thresholds' tails (floats, in term order)."""
    if mode == "ignored":
        return pmax
    return min(pmax * sum(tails), 1.0)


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


def claim_direction(p: ObjectEvent):
    """The halfspace direction (from the ego towards the object) an object-step's event used,
    for the exact claim (:meth:`calperun_plan.constraints.ChanceConstraints.risk`); None for
    an ignored one."""
    if p.mode == "ahead":
        return p.direction
    if p.mode == "out_of_reach":
        return p.tangent
    if p.mode == "behind":
        return -p.tangent
    if p.mode == "lateral":
        return p.normal
    return None


def ahead_groups(pairs):
    buckets: dict = {}
    for i, p in enumerate(pairs):
        if p.mode == "ahead":
            buckets.setdefault((p.unit, p.ahead_key), []).append(i)
    return list(buckets.values())

