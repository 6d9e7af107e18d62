"""``calperun plan``: plan one frame (logged or generated), print every candidate's risk, plot.

The frame is either frame ``--frame`` of a logged dataset (``--dataset``; calibrated with a saved
``--calibration`` for ``--method pw-cal`` / ``obj-cal``) or a generated scene of walking
pedestrians (``--seed``). The planner (``--planner``, from :mod:`calperun_plan.plan`'s
registry) plans under ``--budget``; the candidates' corridors are drawn over the BEV
probabilities, coloured by their claimed risk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calperun_plan.plan import Plan, get_planner, planner_names
from calperun_plan.risk import BOUNDS, CorridorSet, corridor_risks
from calperun_plan.select import paper_candidates
from calperun_plan.validate import METHODS
from perception.tables import format_table


def walking_frame(rng: np.random.Generator, n_objects: int, n_timesteps: int = 5,
                  dt: float = 0.5) -> np.ndarray:
    """A (T, 200, 200) BEV frame of pedestrian blobs walking at 0-1.7 m/s, in the 6-32 m fan
    ahead of the ego (beyond its front bumper), spreading with t, plus faint false positives
    and background noise."""
    from perception.scenes.render import render_gaussian_blobs

    means = np.column_stack([rng.uniform(6, 32, n_objects), rng.uniform(-10, 10, n_objects)])
    heading = rng.uniform(0, 2 * np.pi, n_objects)
    speed = rng.uniform(0, 1.7, n_objects)
    velocity = speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    # Peaks of about 0.1 or more at every t, so every pedestrian gets a detection centre
    # (orphan cells without a centre of their own would be absorbed into some other mixture
    # component and blow it up).
    sds = rng.uniform(0.5, 0.7, (n_objects, 2))
    masses = rng.uniform(2.5, 4.5, n_objects)
    frames = []
    for t in range(n_timesteps):
        grow = 1 + 0.1 * t
        covs = np.array([np.diag((s * grow) ** 2) for s in sds])
        p = (render_gaussian_blobs(means + velocity * t * dt, covs, masses)
             if n_objects else np.zeros((200, 200)))
        # Compact false positives, bright enough to become low-presence detections.
        specks = rng.uniform(-45, 45, (3, 2))
        p = p + render_gaussian_blobs(specks, np.array([np.eye(2) * 0.08] * 3),
                                      rng.uniform(0.5, 0.9, 3))
        frames.append(p + rng.uniform(1e-6, 1e-3, p.shape))
    return np.clip(np.array(frames), 0.0, 1.0)


@dataclass
class PlanReport:
    """A plan with what it was chosen from: the candidates and their full risks."""

    plan: Plan
    corridors: CorridorSet
    risks: list
    perception: object


def plan_frame(perception, *, planner: str = "select", budget: float = 0.05,
               bound: str = "union", candidates: CorridorSet | None = None,
               **settings) -> PlanReport:
    """Plan one perceived frame and evaluate every candidate's risk for display.

    Parameters
    ----------
    perception : Perception
    planner : str, default="select"
        A name from :func:`calperun_plan.plan.planner_names`.
    budget : float, default=0.05
    bound : {"union", "boole"}, default="union"
    candidates : CorridorSet, optional
        Default: the paper's 25 trajectories plus braking.
    **settings
        Passed to the planner.
    """
    corridors = paper_candidates() if candidates is None else candidates
    plan = get_planner(planner)(perception, budget, candidates=corridors, bound=bound,
                                **settings)
    return PlanReport(plan, corridors, corridor_risks(perception, corridors, bound), perception)


def report_table(report: PlanReport) -> str:
    """Every candidate's progress and risks, the chosen one marked."""
    chosen = report.plan.trajectory
    rows = []
    for t, r in zip(report.corridors.trajectories, report.risks):
        mark = "<-" if t is chosen else ("ok" if r.total <= report.plan.budget else "")
        rows.append((t.name, f"{t.progress:.2f}", r.total, r.detected, r.undetected,
                     " ".join(f"{v:.3g}" for v in r.per_step), mark))
    return format_table(["trajectory", "progress [m]", "risk", "detected", "undetected",
                         "per step", ""], rows, floatfmt=".4g")


def plot_report(report: PlanReport, title: str = ""):
    """BEV probabilities at t = 0, detections, candidate corridors coloured by risk, the plan;
    and the candidates' risks against the budget.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import shapely
    from matplotlib import cm, colors
    from matplotlib.figure import Figure

    perc, plan = report.perception, report.plan
    fig = Figure(figsize=(12, 5.2), layout="constrained")
    ax, axr = fig.subplots(1, 2, width_ratios=[1.25, 1])
    # Ego frame: x forward drawn upwards, y left drawn to the left.
    if perc.grid is not None:
        g = perc.grid
        x_lo, x_hi, y_lo, y_hi = g.extent
        img = np.log10(np.maximum(g.probs[0], 1e-6))
        ax.imshow(img, extent=(y_hi, y_lo, x_lo, x_hi), origin="upper", cmap="Greys",
                  vmin=-6, vmax=0, interpolation="nearest")
    norm = colors.LogNorm(vmin=1e-4, vmax=1.0)
    cmap = cm.get_cmap("viridis") if hasattr(cm, "get_cmap") else cm.viridis
    for t, r in sorted(zip(report.corridors.trajectories, report.risks),
                       key=lambda tr: -tr[1].total):
        xy = shapely.get_coordinates(t.corridor(report.corridors.footprint).exterior)
        ax.plot(xy[:, 1], xy[:, 0], color=cmap(norm(max(r.total, 1e-4))), lw=0.8, alpha=0.9)
    best = plan.trajectory
    xy = shapely.get_coordinates(best.corridor(report.corridors.footprint).exterior)
    ax.fill(xy[:, 1], xy[:, 0], color="tab:red", alpha=0.25, lw=0, zorder=4)
    ax.plot(xy[:, 1], xy[:, 0], color="tab:red", lw=2.0, zorder=5)
    ax.plot(best.poses[:, 1], best.poses[:, 0], "o-", color="tab:red", ms=3, lw=1.5, zorder=5,
            label=f"plan ({plan.status}): {best.name}, risk {plan.risk.total:.3g}")
    circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 60)),
                       np.sin(np.linspace(0, 2 * np.pi, 60))])
    for d in perc.objects(0):
        chol = np.linalg.cholesky(d.cov + 1e-9 * np.eye(2))
        ring = d.mean[:, None] + 2.0 * chol @ circle  # the 2-sigma ellipse, ego metres
        ax.plot(ring[1], ring[0], color="tab:blue", lw=1.0)
        ax.annotate(f"{d.presence_probability:.2f}", (d.mean[1], d.mean[0]), fontsize=6,
                    color="tab:blue", ha="center", va="center")
    ego = report.corridors.footprint
    ax.plot([-ego.width / 2, ego.width / 2, ego.width / 2, -ego.width / 2, -ego.width / 2],
            [-ego.length / 2, -ego.length / 2, ego.length / 2, ego.length / 2, -ego.length / 2],
            color="black", lw=1.2)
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
    risks = np.array([r.total for r in report.risks])
    det = np.array([r.detected for r in report.risks])
    idx = np.arange(len(risks))
    names = [t.name.replace("v=10 ", "") for t in report.corridors.trajectories]
    bar_colors = ["tab:red" if t is best else ("tab:green" if r <= plan.budget else "tab:gray")
                  for t, r in zip(report.corridors.trajectories, risks)]
    axr.bar(idx, np.maximum(risks, 1e-6), color=bar_colors)
    axr.plot(idx, np.maximum(det, 1e-6), "k_", ms=8, label="detected part")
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


def load_perception(args):
    """The Perception of the frame the arguments name, and a title for it."""
    import perception

    if args.dataset is None:
        if args.method != "uncal" or args.calibration:
            raise ValueError("--method and --calibration need a --dataset frame")
        rng = np.random.default_rng(args.seed)
        probs = walking_frame(rng, args.objects)
        return perception.perceive(probs), f"generated frame (seed {args.seed}, uncal)"
    from perception.io import open_dataset

    ds = open_dataset(args.dataset)
    if not 0 <= args.frame < len(ds):
        raise ValueError(f"--frame must lie in 0..{len(ds) - 1}, got {args.frame}")
    frame = ds[args.frame]
    title = f"{args.dataset} frame {args.frame} ({frame.sequence}, {args.method})"
    if args.method == "uncal" and not args.calibration:
        return perception.perceive(frame.grid(), frame.centre_grid(), dt=frame.dt), title
    if not args.calibration:
        raise ValueError(f"--method {args.method} needs --calibration (a saved calibration)")
    from perception.calibration import PerceptionCalibrator

    return PerceptionCalibrator.load(args.calibration).perceive(frame, args.method), title


def run(args) -> int:
    from perception.atomic import save_figure

    perc, title = load_perception(args)
    report = plan_frame(perc, planner=args.planner, budget=args.budget, bound=args.bound)
    plan = report.plan
    print(f"{title}: {len(perc.objects(0))} detections at t = 0")
    print(report_table(report))
    print(f"\nplan: {plan.trajectory.name} status={plan.status} risk={plan.risk.total:.4g} "
          f"(detected {plan.risk.detected:.4g}, undetected {plan.risk.undetected:.4g}, "
          f"{plan.risk.bound}) budget={plan.budget:g} progress={plan.progress:.2f} m")
    if args.plot:
        fig = plot_report(report, title)
        print(f"plot: {save_figure(fig, args.plot)}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("plan", help="plan one frame and show every candidate's risk")
    p.add_argument("--dataset", help="logged dataset (default: a generated frame)")
    p.add_argument("--frame", type=int, default=0, help="frame index in the dataset")
    p.add_argument("--calibration", help="saved calibration (JSON) for pw-cal / obj-cal")
    p.add_argument("--method", choices=METHODS, default="uncal",
                   help="perception method (default uncal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated frame")
    p.add_argument("--objects", type=int, default=8, help="pedestrians in a generated frame")
    p.add_argument("--budget", type=float, default=0.05, help="risk budget (default 0.05)")
    p.add_argument("--bound", choices=BOUNDS, default="union", help="risk bound")
    p.add_argument("--planner", choices=planner_names(), default="select", help="planner")
    p.add_argument("--plot", default="plan.png", help="figure path ('' for none)")
    p.set_defaults(func=run)
