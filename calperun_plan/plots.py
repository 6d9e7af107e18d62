"""Figures of planning results (matplotlib, drawn on a bare Figure: nothing global is touched)."""

from __future__ import annotations

import numpy as np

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
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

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
