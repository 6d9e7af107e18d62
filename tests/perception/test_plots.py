"""Figures: tilted-roof geometry, histogram counts, log axes; rendered with Agg to PNG."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.patches import Polygon, Rectangle
from scipy.stats import norm

from perception.metrics import reliability_bins
from perception.plots import (
    location_calibration_plot,
    reliability_diagram,
    reliability_diagrams,
)


def _data(seed=0, n=4000):
    rng = np.random.default_rng(seed)
    p = rng.beta(2.0, 1.5, n)
    return p, rng.uniform(size=n) < p**2


def _roofs(ax):
    return [patch for patch in ax.patches if isinstance(patch, Polygon)]


def test_tilted_roofs_have_slope_one_through_the_bin_means(tmp_path):
    p, y = _data()
    fig = reliability_diagram(p, y, n_bins=10, title="presence")
    ax_diagram, ax_hist = fig.axes
    bins = reliability_bins(p, y, 10)
    roofs = _roofs(ax_diagram)
    keep = np.flatnonzero(bins.nonempty)
    assert len(roofs) == keep.size
    for patch, b in zip(roofs, keep):
        xy = patch.get_xy()
        top = xy[(xy[:, 1] > 1e-9) & (xy[:, 1] < 1 - 1e-9)]  # the unclipped roof
        assert top.size
        np.testing.assert_allclose(top[:, 1] - top[:, 0],
                                   bins.frequency[b] - bins.mean_predicted[b], atol=1e-12)
        assert xy[:, 0].min() == pytest.approx(bins.lower[b])
        assert xy[:, 0].max() == pytest.approx(bins.upper[b])
    # the mean markers sit at (mean p, frequency)
    markers = [line for line in ax_diagram.lines if line.get_marker() == "o"][0]
    np.testing.assert_allclose(markers.get_xdata(), bins.mean_predicted[keep])
    np.testing.assert_allclose(markers.get_ydata(), bins.frequency[keep])
    # histogram below: one bar per non-empty bin, height = count, log scale
    heights = [r.get_height() for r in ax_hist.patches if isinstance(r, Rectangle)]
    np.testing.assert_array_equal(heights, bins.weight[keep])
    assert ax_hist.get_yscale() == "log"
    out = tmp_path / "reliability.png"
    fig.savefig(out)
    assert out.stat().st_size > 5000


def test_log_axes_and_equal_size_bins(tmp_path):
    rng = np.random.default_rng(1)
    p = rng.beta(0.5, 40, 20_000)
    y = rng.uniform(size=p.size) < 0.5 * p
    fig = reliability_diagrams({"uncal": (p, y), "cal": (0.5 * p, y)}, strategy="size",
                               log=True, suptitle="undetected")
    assert len(fig.axes) == 4
    ax_diagram = fig.axes[0]
    assert ax_diagram.get_xscale() == "log" and ax_diagram.get_yscale() == "log"
    bins = reliability_bins(p, y, 10, "size")
    low = ax_diagram.get_ylim()[0]
    for patch, b in zip(_roofs(ax_diagram), np.flatnonzero(bins.nonempty)):
        xy = patch.get_xy()
        top = xy[(xy[:, 1] > low * (1 + 1e-9)) & (xy[:, 1] < 1 - 1e-9)]
        # slope 1 in log-log axes: the roof keeps frequency / mean p
        np.testing.assert_allclose(top[:, 1] / top[:, 0],
                                   bins.frequency[b] / bins.mean_predicted[b], rtol=1e-9)
    fig.savefig(tmp_path / "log.png")


def test_location_plot_has_both_axes_and_every_method(tmp_path):
    rng = np.random.default_rng(2)
    curves = {"uncal": norm.cdf(rng.normal(0, 2, 500)), "obj-cal": rng.uniform(size=500)}
    fig = location_calibration_plot(curves, curves, suptitle="location")
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["direction (tangential) error", "distance (radial) error"]
    for ax in fig.axes:
        labels = [line.get_label() for line in ax.lines]
        assert any(label.startswith("uncal") for label in labels)
        assert any(label.startswith("obj-cal") for label in labels)
    fig.savefig(tmp_path / "location.png")


def test_bad_panels():
    with pytest.raises(ValueError, match="panels"):
        reliability_diagrams({})
    with pytest.raises(ValueError, match="panels"):
        reliability_diagrams({"a": [0.1, 0.2]})
