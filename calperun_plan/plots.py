"""Planner figures, drawn on a bare matplotlib Figure (nothing global is touched).

This module imports matplotlib; the library imports it only where a figure is asked for
(``SweepResult.figure``, ``calperun plan``), so ``import calperun_plan`` stays cheap.

    plot_plan      one frame: BEV probabilities, detections, candidate corridors by risk, the plan;
                   and the candidates' claimed risks against the budget
    sweep_figure   a risk-budget sweep: realized collision rate (markers coloured by verdict),
                   progress (with the oracle's) and fallback rate per method
"""

from __future__ import annotations

import matplotlib
import numpy as np
import shapely
from matplotlib import cm, colors
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from calperun_plan.plan import Plan, Risk
from calperun_plan.risk import CorridorSet

#: Marker colour of each sweep verdict.
VERDICT_COLOURS = {"held": "tab:green", "not refuted": "tab:orange", "violated": "tab:red",
                   "no plans": "tab:gray"}
#: Line colours and markers of the planning methods: none of them a verdict colour.
METHOD_COLOURS = ("tab:blue", "tab:purple", "tab:brown", "tab:pink", "tab:cyan", "0.35")
METHOD_MARKERS = ("o", "s", "^", "D", "v", "P")


def sweep_figure(sweep):
    """Budget against realized collision rate (all plans; plans that met the budget, markers
    coloured by verdict), mean progress (with the oracle's) and fallback rate, one line per
    planning method.

    Parameters
    ----------
    sweep : calperun_plan.validate.SweepResult

    Returns
    -------
    matplotlib.figure.Figure
    """

    fig = Figure(figsize=(11, 8), layout="constrained")
    (ax_rate, ax_ok), (ax_prog, ax_fb) = fig.subplots(2, 2)
    rows = sweep.summary()
    b = np.asarray(sweep.budgets, dtype=float)
    floor = 1e-4
    names = list(sweep.names)
    n_lines = len(names)
    for i, name in enumerate(names):
        r = [row for row in rows if row["method"] == name]
        colour = METHOD_COLOURS[i % len(METHOD_COLOURS)]
        marker = METHOD_MARKERS[i % len(METHOD_MARKERS)]
        style = {"color": colour, "ms": 4, "lw": 1.2, "label": name}
        # Spread the points of the methods sideways so the intervals stay readable.
        shift = b * 1.08 ** (i - (n_lines - 1) / 2)
        for ax, key in ((ax_rate, "rate"), (ax_ok, "ok_rate")):
            v = np.array([x[key] for x in r], dtype=float)
            lo = np.array([x[key + "_lo"] for x in r], dtype=float)
            hi = np.array([x[key + "_hi"] for x in r], dtype=float)
            shown = np.maximum(v, floor)
            ax.errorbar(shift, shown, yerr=[np.maximum(shown - np.maximum(lo, floor), 0),
                                            np.maximum(hi - shown, 0)],
                        fmt="-", capsize=2, **style)
            if key == "ok_rate":
                # Face colour: the verdict; shape and edge: the method. No ok plan: no rate
                # to draw, the marker sits on the floor.
                ax.scatter(shift, np.where(np.isfinite(shown), shown, floor), marker=marker,
                           c=[VERDICT_COLOURS[x["verdict"]] for x in r], s=34, zorder=3,
                           edgecolors=colour, linewidths=1.2)
            else:
                ax.plot(shift, shown, marker, color=colour, ms=4)
        ax_prog.plot(b, [x["progress"] for x in r], marker=marker, ls="-", **style)
        ax_fb.plot(b, [x["fallback_rate"] for x in r], marker=marker, ls="-", **style)
    oracle = [row for row in rows if row["method"] == "oracle"]
    if oracle:
        ax_prog.plot(b, [x["progress"] for x in oracle], "k--", lw=1.2,
                     label="oracle (sees the logged future)")
    n = rows[0]["n"] if rows else 0
    pct = int(round(100 * sweep.confidence))
    for ax, title in ((ax_rate, f"all {n} plans"), (ax_ok, "plans that met the budget")):
        ax.plot(b, b, "k--", lw=1, label="rate = budget")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(floor / 1.5, 1)
        ax.set_xlabel("risk budget")
        ax.set_ylabel(f"realized collision rate ({pct}% Clopper-Pearson)")
        ax.set_title(f"realized collision rate, {title}", fontsize=9)
        ax.text(0.02, 0.98, f"no collisions drawn at {floor:g}", transform=ax.transAxes,
                fontsize=7, va="top")
    ax_rate.legend(fontsize=7, loc="lower right")
    handles = [Line2D([], [], ls="", marker="o", color=c, label=v)
               for v, c in VERDICT_COLOURS.items()]
    handles += [Line2D([], [], ls="-", marker=METHOD_MARKERS[i % len(METHOD_MARKERS)],
                       mfc="white", color=METHOD_COLOURS[i % len(METHOD_COLOURS)], label=name)
                for i, name in enumerate(names)]
    ax_ok.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                 title="verdict (colour)\nmethod (shape)", title_fontsize=7)
    for ax, label in ((ax_prog, "mean progress [m]"), (ax_fb, "fallback rate")):
        ax.set_xscale("log")
        ax.set_xlabel("risk budget")
        ax.set_ylabel(label)
    ax_prog.set_title("mean forward progress of the plan", fontsize=9)
    ax_fb.set_title("share of frames planned with the braking fallback", fontsize=9)
    ax_fb.set_ylim(-0.02, 1.02)
    ax_prog.legend(fontsize=7, loc="lower right")
    return fig


def plot_plan(perception, plan, corridors, risks, *, title: str = ""):
    """One planned frame: what the planner saw, what it could choose from, what it chose.

    Left: the BEV probabilities at t = 0 (log10, grey; ego frame with x forward drawn upwards
    and y left drawn to the left), the detections' 2-sigma ellipses with their presence
    probability, every candidate's corridor coloured by its claimed risk and the chosen one in
    red. Right: each candidate's claimed risk (bars: green within the budget, red the chosen
    one, grey the others) with its detected part, and the budget.

    Parameters
    ----------
    perception : perception.Perception
        The frame as the planner saw it.
    plan : calperun_plan.Plan
        The planner's decision.
    corridors : calperun_plan.CorridorSet
        The candidates.
    risks : sequence of calperun_plan.Risk
        Claimed risk of each candidate, in the order of ``corridors``
        (:func:`calperun_plan.risk.corridor_risks`).
    title : str, default=""
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not isinstance(plan, Plan):
        raise TypeError(f"plan must be a Plan, got {type(plan).__name__}")
    if not isinstance(corridors, CorridorSet):
        raise TypeError(f"corridors must be a CorridorSet, got {type(corridors).__name__}")
    risks = list(risks)
    if len(risks) != len(corridors.trajectories):
        raise ValueError(f"risks must hold one Risk per candidate ({len(corridors.trajectories)}"
                         f"), got {len(risks)}")
    if not all(isinstance(r, Risk) for r in risks):
        raise TypeError("risks must hold calperun_plan.Risk values")

    fig = Figure(figsize=(12, 5.2), layout="constrained")
    ax, axr = fig.subplots(1, 2, width_ratios=[1.25, 1])
    if perception.grid is not None:
        g = perception.grid
        x_lo, x_hi, y_lo, y_hi = g.extent
        img = np.log10(np.maximum(g.probs[0], 1e-6))  # floor only for the log display
        ax.imshow(img, extent=(y_hi, y_lo, x_lo, x_hi), origin="upper", cmap="Greys",
                  vmin=-6, vmax=0, interpolation="nearest")
    norm = colors.LogNorm(vmin=1e-4, vmax=1.0)
    cmap = matplotlib.colormaps["viridis"]
    for t, r in sorted(zip(corridors.trajectories, risks), key=lambda tr: -tr[1].total):
        xy = shapely.get_coordinates(t.corridor(corridors.footprint).exterior)
        ax.plot(xy[:, 1], xy[:, 0], color=cmap(norm(max(r.total, 1e-4))), lw=0.8, alpha=0.9)
    best = plan.trajectory
    xy = shapely.get_coordinates(best.corridor(corridors.footprint).exterior)
    ax.fill(xy[:, 1], xy[:, 0], color="tab:red", alpha=0.25, lw=0, zorder=4)
    ax.plot(xy[:, 1], xy[:, 0], color="tab:red", lw=2.0, zorder=5)
    ax.plot(best.poses[:, 1], best.poses[:, 0], "o-", color="tab:red", ms=3, lw=1.5, zorder=5,
            label=f"plan ({plan.status}): {best.name}, risk {plan.risk.total:.3g}")
    angle = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    for d in perception.objects(0):
        chol = np.linalg.cholesky(d.cov + 1e-9 * np.eye(2))
        ring = d.mean[:, None] + 2.0 * chol @ circle  # the 2-sigma ellipse, ego metres
        ax.plot(ring[1], ring[0], color="tab:blue", lw=1.0)
        ax.annotate(f"{d.presence_probability:.2f}", (d.mean[1], d.mean[0]), fontsize=6,
                    color="tab:blue", ha="center", va="center")
    ego = corridors.footprint
    half_w, half_l = ego.width / 2, ego.length / 2
    ax.plot([-half_w, half_w, half_w, -half_w, -half_w],
            [-half_l, -half_l, half_l, half_l, -half_l], color="black", lw=1.2)
    ax.set_xlim(22, -22)
    ax.set_ylim(-5, 35)
    ax.set_aspect("equal")
    ax.set_xlabel("y [m] (left)")
    ax.set_ylabel("x [m] (forward)")
    ax.legend(loc="lower left", fontsize=7)
    ax.set_title("BEV probability (log10, grey), detections (2σ, blue, presence), "
                 "corridors by risk", fontsize=8)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="claimed risk",
                 shrink=0.8)

    total = np.array([r.total for r in risks])
    detected = np.array([r.detected for r in risks])
    idx = np.arange(len(total))
    names = [t.name.replace("v=10 ", "") for t in corridors.trajectories]
    bar_colors = ["tab:red" if t is best else ("tab:green" if r <= plan.budget else "tab:gray")
                  for t, r in zip(corridors.trajectories, total)]
    # Log axis: risks below 1e-6 are drawn at 1e-6.
    axr.bar(idx, np.maximum(total, 1e-6), color=bar_colors)
    axr.plot(idx, np.maximum(detected, 1e-6), "k_", ms=8, label="detected part")
    axr.axhline(plan.budget, color="tab:red", ls="--", lw=1, label=f"budget {plan.budget:g}")
    axr.set_yscale("log")
    axr.set_ylim(1e-6, 1.5)
    axr.set_xticks(idx, names, rotation=90, fontsize=6)
    axr.set_ylabel(f"claimed risk ({plan.risk.bound})")
    axr.legend(fontsize=7, loc="lower right")
    axr.set_title("candidates (green: within budget, red: chosen)", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
