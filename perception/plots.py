"""Figures for calibration: reliability diagrams and regression calibration plots.

Computing lives in :mod:`perception.metrics`; these functions only draw what it returns and hand
back a matplotlib :class:`~matplotlib.figure.Figure` (nothing is shown, nothing is saved).

Reliability diagrams use tilted-roof bars (Kängsepp et al. 2022): each bar's top is the slope-1
segment through (mean predicted probability, observed frequency) of its bin, so the vertical gap
between the roof and the diagonal is the same along the whole bar and equals the bin's
calibration gap; a marker shows the bin's mean. On log axes the roof is the line of slope 1 in
log-log coordinates, ``frequency * x / mean``, so the gap read along the bar is the bin's ratio
of frequency to prediction. A log-scaled histogram of the bin counts sits below.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator

from perception.metrics import (
    ReliabilityBins,
    max_calibration_deviation,
    miscalibration_area,
    quantile_calibration_curve,
    reliability_bins,
)

_BAR = "#4c72b0"
_MARK = "#c44e52"


def _bar_edges(bins: ReliabilityBins, log: bool) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x of each non-empty bin's bar.

    Equal-width bars span their bin. Equal-size bins cover the data range of their members;
    neighbouring bars meet halfway (geometric mean on log axes) between one bin's largest and the
    next bin's smallest value, so bins of tied values still get a visible bar.
    """
    keep = bins.nonempty
    lo, hi = bins.lower[keep], bins.upper[keep]
    if bins.strategy == "width":
        return lo.copy(), hi.copy()
    if log:
        mids = np.sqrt(np.maximum(hi[:-1], 1e-300) * np.maximum(lo[1:], 1e-300))
    else:
        mids = 0.5 * (hi[:-1] + lo[1:])
    left = np.r_[lo[0], mids]
    right = np.r_[mids, hi[-1]]
    # A single bin of identical values (or a tie at the ends) still needs a width.
    pad = np.where(right > left, 0.0, 0.01)
    if log:
        left, right = np.where(pad > 0, left / 1.5, left), np.where(pad > 0, right * 1.5, right)
    else:
        left, right = left - pad, right + pad
    return left, right


def _axis_limits(bins: ReliabilityBins, log: bool) -> tuple[float, float]:
    if not log:
        return 0.0, 1.0
    keep = bins.nonempty
    values = np.r_[bins.mean_predicted[keep], bins.frequency[keep]]
    positive = values[values > 0]
    low = positive.min() / 3 if positive.size else 1e-6
    return float(10 ** np.floor(np.log10(low))), 1.0


def plot_reliability(bins: ReliabilityBins, ax_diagram, ax_hist, *, log: bool = False,
                     title: str | None = None, label_ece: bool = True) -> None:
    """Draw one reliability diagram (tilted-roof bars) and its count histogram on two axes.

    Parameters
    ----------
    bins : ReliabilityBins
        From :func:`perception.metrics.reliability_bins`.
    ax_diagram, ax_hist : matplotlib Axes
        Upper (diagram) and lower (histogram) axes, sharing x.
    log : bool, default=False
        Log-scale both axes of the diagram (for small probabilities).
    title : str, optional
    label_ece : bool, default=True
        Put the bins' ECE in the legend.
    """
    if not isinstance(bins, ReliabilityBins):
        raise ValueError(f"bins must be ReliabilityBins, got {type(bins).__name__}")
    keep = bins.nonempty
    mean_p, freq, weight = bins.mean_predicted[keep], bins.frequency[keep], bins.weight[keep]
    left, right = _bar_edges(bins, log)
    lo, hi = _axis_limits(bins, log)
    left, right = np.clip(left, lo, hi), np.clip(right, lo, hi)

    ax_diagram.plot([lo, hi], [lo, hi], ls="--", color="0.3", lw=1, label="perfect calibration")
    for k in range(mean_p.size):
        if log:
            # Slope 1 in log-log axes: the roof keeps the bin's ratio frequency / mean p.
            xs = np.geomspace(left[k], right[k], 40)
            roof = np.clip(freq[k] * xs / mean_p[k], lo, hi) if mean_p[k] > 0 else xs * 0 + lo
        else:
            xs = np.linspace(left[k], right[k], 40)
            roof = np.clip(freq[k] + (xs - mean_p[k]), lo, hi)
        poly_x = np.r_[xs, right[k], left[k]]
        poly_y = np.r_[roof, lo, lo]
        ax_diagram.fill(poly_x, poly_y, facecolor=_BAR, alpha=0.55, edgecolor=_BAR, lw=0.8,
                        label="bins (tilted roof)" if k == 0 else None)
    shown = freq > 0 if log else np.ones(freq.size, dtype=bool)
    ax_diagram.plot(mean_p[shown], freq[shown], "o", color=_MARK, ms=4, zorder=6,
                    label="bin mean (p, frequency)")
    if label_ece:
        ax_diagram.plot([], [], " ", label=f"ECE = {bins.ece:.3g} ({bins.strategy}, "
                                           f"{len(bins.weight)} bins)")
    ax_diagram.set_ylabel("observed frequency")
    ax_diagram.set_ylim(lo, hi)
    ax_diagram.legend(loc="upper left", fontsize=7, framealpha=0.85, edgecolor="none")
    if title:
        ax_diagram.set_title(title, fontsize=9)

    ax_hist.bar(left, weight, width=right - left, align="edge", color=_BAR, alpha=0.55,
                edgecolor=_BAR)
    ax_hist.set_yscale("log")
    # Whole decades, major labels only: readable even when counts vary little.
    ax_hist.set_ylim(10 ** np.floor(np.log10(weight.min() / 2)), 10 ** np.ceil(np.log10(
        weight.max() * 1.01)))
    ax_hist.set_ylabel("count")
    ax_hist.set_xlabel("predicted probability")
    for ax in (ax_diagram, ax_hist):
        if log:
            ax.set_xscale("log")
        ax.set_xlim(lo, hi)
    if log:
        ax_diagram.set_yscale("log")
        ax_diagram.set_ylim(lo, hi)
    # Decades only: unlabelled minor ticks cost most of the drawing time on log axes.
    for axis in (ax_hist.yaxis, *((ax_diagram.xaxis, ax_diagram.yaxis, ax_hist.xaxis)
                                  if log else ())):
        axis.set_minor_locator(NullLocator())
    ax_diagram.tick_params(labelbottom=False)


def reliability_diagrams(panels: Mapping[str, tuple], *, n_bins: int = 10,
                         strategy: str = "width", log: bool = False,
                         suptitle: str | None = None) -> Figure:
    """Side-by-side reliability diagrams, one per entry of ``panels``.

    Parameters
    ----------
    panels : mapping of str to tuple
        Panel title -> ``(p, y)`` or ``(p, y, sample_weight)`` (see
        :func:`perception.metrics.reliability_bins`), or -> a ready :class:`ReliabilityBins`.
    n_bins : int, default=10
    strategy : {"width", "size"}, default="width"
    log : bool, default=False
        Log-scaled probability axes.
    suptitle : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    if not isinstance(panels, Mapping) or len(panels) == 0:
        raise ValueError("panels must be a non-empty mapping of title -> (p, y)")
    n = len(panels)
    # Fixed margins instead of a layout engine: constrained layout dominated the drawing time.
    fig = Figure(figsize=(3.6 * n, 4.6))
    grid = fig.add_gridspec(2, n, height_ratios=[3, 1], left=0.09 / n ** 0.5 + 0.03,
                            right=0.98, bottom=0.1, top=0.88 if suptitle else 0.93,
                            wspace=0.32, hspace=0.08)
    for i, (title, data) in enumerate(panels.items()):
        if isinstance(data, ReliabilityBins):
            bins = data
        else:
            if not isinstance(data, tuple) or len(data) not in (2, 3):
                raise ValueError(f"panels[{title!r}] must be (p, y), (p, y, weight) or "
                                 "ReliabilityBins")
            bins = reliability_bins(data[0], data[1], n_bins, strategy,
                                    data[2] if len(data) == 3 else None)
        ax_d = fig.add_subplot(grid[0, i])
        ax_h = fig.add_subplot(grid[1, i], sharex=ax_d)
        plot_reliability(bins, ax_d, ax_h, log=log, title=title)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig


def reliability_diagram(p, y, *, n_bins: int = 10, strategy: str = "width",
                        sample_weight=None, log: bool = False, title: str | None = None) -> Figure:
    """One reliability diagram with its count histogram (see :func:`reliability_diagrams`)."""
    data = (p, y) if sample_weight is None else (p, y, sample_weight)
    return reliability_diagrams({title or "": data}, n_bins=n_bins, strategy=strategy, log=log)


def plot_quantile_calibration(curves: Mapping[str, np.ndarray], ax, *,
                              title: str | None = None) -> None:
    """Regression calibration curves (expected vs observed level) of CDF values on one axes.

    Parameters
    ----------
    curves : mapping of str to array_like
        Label -> predicted CDF values at the truth (see
        :func:`perception.metrics.quantile_calibration_curve`).
    ax : matplotlib Axes
    title : str, optional
    """
    if not isinstance(curves, Mapping) or len(curves) == 0:
        raise ValueError("curves must be a non-empty mapping of label -> CDF values")
    ax.plot([0, 1], [0, 1], ls="--", color="k", lw=1, label="perfect calibration")
    levels = np.linspace(0.0, 1.0, 201)
    for label, q in curves.items():
        expected, observed = quantile_calibration_curve(q, levels)
        ax.plot(expected, observed, lw=1.6,
                label=f"{label} (area {miscalibration_area(q):.3f}, "
                      f"max gap {max_calibration_deviation(q):.3f})")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("expected confidence level")
    ax.set_ylabel("observed confidence level")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85, edgecolor="none")
    if title:
        ax.set_title(title, fontsize=9)


def location_calibration_plot(distance: Mapping[str, np.ndarray],
                              direction: Mapping[str, np.ndarray], *,
                              suptitle: str | None = None) -> Figure:
    """Regression calibration plots of the two location axes side by side.

    Parameters
    ----------
    distance, direction : mapping of str to array_like
        Method label -> CDF values of the true centre on the radial (distance from the ego) and
        tangential (direction) axis.
    suptitle : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig = Figure(figsize=(9.0, 4.8))
    ax_dir, ax_dist = fig.subplots(1, 2, gridspec_kw={"left": 0.07, "right": 0.98,
                                                      "bottom": 0.1, "top": 0.88,
                                                      "wspace": 0.2})
    plot_quantile_calibration(direction, ax_dir, title="direction (tangential) error")
    plot_quantile_calibration(distance, ax_dist, title="distance (radial) error")
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    return fig
