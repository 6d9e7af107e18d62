"""Quickstart: one frame from BEV probabilities to a plan under a risk budget.

This example walks through the whole pipeline on a single frame:

1. **A frame.** Simulated from real pedestrian tracks (or read from a logged dataset given with
   ``--dataset``): segmentation probabilities for now and four predicted timesteps, with the
   ground truth the simulator knows.
2. **Uncalibrated perception.** :func:`perception.perceive` finds the objects (location
   Gaussian, raw presence, 99 % mask) and keeps the probability mass outside every mask as the
   undetected-object probability.
3. **Calibration from a saved file.** A :class:`perception.calibration.PerceptionCalibrator`
   is loaded from JSON (``--calibration PATH``). Without one, a small calibration is fitted on
   other frames of the same model (simulated frames of another seed, or other sequences of
   ``--dataset``), saved into the output folder and loaded back, to show the round trip.
4. **Region occupancy queries.** The ROQ of each of the method paper's 25 trajectory
   corridors: the probability that a detected or an undetected pedestrian occupies it.
5. **A plan.** :func:`calperun_plan.select_trajectory` picks the candidate with the most
   forward progress whose claimed collision risk meets the budget (braking if none does).

It prints the detections with raw and calibrated presence, the ROQ of every candidate and the
chosen plan with its claimed risk split into detected and undetected objects, and writes
``quickstart.json`` (the same numbers), ``quickstart.png`` (the frame, the corridors and the
plan) and, when it fitted one, ``calibration.json``.

Run::

    python examples/quickstart.py                 # about 40 s (fits a calibration first)
    python examples/quickstart.py --quick         # about 10 s
    python examples/quickstart.py --calibration my_calibration.json --budget 0.01
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

import perception
from calperun_plan import CorridorSet, paper_trajectories, select_trajectory
from calperun_plan.validate import planning_calibrator
from perception.atomic import save_figure, write_json
from perception.calibration import PerceptionCalibrator
from perception.io import open_dataset
from perception.scenes import SimulatorSettings, simulate_frames
from perception.tables import format_table

NAME = "quickstart"


# ------------------------------------------------------------------------------------------------
# Command line
def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", help="logged dataset to take the frame from (default: simulate)")
    p.add_argument("--frame", type=int, default=8,
                   help="frame index (in the dataset, or in the simulated drive); default 8")
    p.add_argument("--seed", type=int, default=2,
                   help="seed of the simulated drive (default 2; the calibration frames use "
                        "seed + 1)")
    p.add_argument("--calibration", help="saved calibration (JSON) to load instead of fitting one")
    p.add_argument("--calibration-frames", type=int, default=None,
                   help="frames to fit the calibration on when none is given (default 240, "
                        "--quick 40)")
    p.add_argument("--budget", type=float, default=0.05,
                   help="risk budget: allowed collision probability, in (0, 1); default 0.05")
    p.add_argument("--quick", action="store_true", help="tiny calibration (for CI)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"output folder (default ./{NAME}-output)")
    args = p.parse_args(argv)
    if not 0.0 < args.budget < 1.0:
        p.error(f"--budget must lie strictly between 0 and 1, got {args.budget}")
    if args.frame < 0:
        p.error(f"--frame must be >= 0, got {args.frame}")
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    if args.calibration_frames is None:
        args.calibration_frames = 40 if args.quick else 240
    if args.calibration_frames < 2:
        p.error(f"--calibration-frames must be >= 2, got {args.calibration_frames}")
    if args.calibration is not None and not Path(args.calibration).is_file():
        p.error(f"--calibration {args.calibration!r} is not a file")
    if args.dataset is not None:
        try:
            n_frames = len(open_dataset(args.dataset))  # lazy: reads only the index arrays
        except ValueError as exc:
            p.error(f"--dataset: {exc}")
        if args.frame >= n_frames:
            p.error(f"--frame {args.frame} is out of range: the dataset has {n_frames} frames")
    args.out = default_out() if args.out is None else args.out
    return args


def default_out() -> Path:
    """``./quickstart-output``, unless the current directory lies inside this repository (then a
    folder under the system's temporary directory, so a run never writes into the source tree)."""
    out = Path.cwd() / f"{NAME}-output"
    repo = Path(__file__).resolve().parents[1]
    if (repo / "pyproject.toml").is_file() and Path.cwd().resolve().is_relative_to(repo):
        out = Path(tempfile.gettempdir()) / "calperun-examples" / f"{NAME}-output"
    return out


# ------------------------------------------------------------------------------------------------
# Step 1: the frame
def load_frame(args):
    """The frame to plan on, and the dataset it came from (None when simulated)."""
    if args.dataset is not None:
        ds = open_dataset(args.dataset)
        return ds[args.frame], ds
    # Frames of one simulated drive come one after another; keep the one asked for. (A drive
    # has 40 frames by default; a larger index runs into the next drive.)
    for k, frame in enumerate(simulate_frames(args.frame + 1, seed=args.seed)):
        if k == args.frame:
            return frame, None
    raise AssertionError("simulate_frames yielded too few frames")


# ------------------------------------------------------------------------------------------------
# Step 3: the calibration
def get_calibration(args, frame, dataset, corridors: CorridorSet) -> tuple:
    """A fitted PerceptionCalibrator (loaded from JSON) and a line saying where it came from."""
    if args.calibration is not None:
        return PerceptionCalibrator.load(args.calibration), f"loaded {args.calibration}"

    # Calibration frames must come from the same model, but never include the frame we plan
    # on: other sequences of the dataset, or simulated drives of another seed.
    if dataset is not None:
        others = [i for i, s in enumerate(dataset.sequences) if s != frame.sequence]
        if len(others) < 2:
            raise SystemExit("--dataset has no other sequence to fit a calibration on; "
                             "pass --calibration")
        step = max(1, len(others) // args.calibration_frames)
        fit_frames = dataset[np.asarray(others[::step][: args.calibration_frames])]
        source = f"{len(fit_frames)} frames of the other sequences of {args.dataset}"
    else:
        settings = SimulatorSettings(sequence_length=10) if args.quick else None
        fit_frames = list(simulate_frames(args.calibration_frames, seed=args.seed + 1,
                                          settings=settings))
        source = f"{len(fit_frames)} simulated frames (seed {args.seed + 1})"

    # The planner's calibration: its undetected-object map is fitted on the corridors the
    # planner asks about and on 10x20 m tiles over the grid (missed pedestrians inside the
    # corridors alone are too rare to fit a map on); see planning_calibrator.
    calibrator = planning_calibrator(corridors, frame.grid().extent)
    with warnings.catch_warnings():
        # With few frames some per-timestep maps fall back to the pooled map; it is reported
        # below instead of as a warning.
        warnings.filterwarnings("ignore", message="too little validation data")
        calibrator.fit(fit_frames)

    # Save (versioned JSON, written atomically) and load it back: the same calibration a
    # deployed planner would read from disk.
    path = calibrator.save(args.out / "calibration.json")
    loaded = PerceptionCalibrator.load(path)
    same = same_maps(calibrator, loaded)
    pooled = calibrator.fit_summary_["pooled_fallbacks"]
    note = (f"fitted on {source}, saved to {path} and loaded back "
            f"({'identical maps' if same else 'THE LOADED MAPS DIFFER'})")
    if pooled:
        note += f"\n  pooled over timesteps (too little data per timestep): {', '.join(pooled)}"
    return loaded, note


def same_maps(a: PerceptionCalibrator, b: PerceptionCalibrator) -> bool:
    """Whether two calibrations map probe values identically (pixel, presence and undetected
    maps at every timestep)."""
    probe = np.linspace(0.0, 1.0, 201)
    if a.n_timesteps_ != b.n_timesteps_:
        return False
    checks = [(a.calibrate_probs(probe), b.calibrate_probs(probe))]
    for t in range(a.n_timesteps_):
        checks.append((a.calibrate_presence(probe, t), b.calibrate_presence(probe, t)))
        checks.append((a.calibrate_undetected(probe, t), b.calibrate_undetected(probe, t)))
    return all(np.array_equal(x, y) for x, y in checks)


# ------------------------------------------------------------------------------------------------
# A picture of the frame
def draw(frame, raw, perc, corridors, roq, plan, out_path: Path):
    """BEV probabilities (log scale) with the detections' 99 % ellipses, the corridors coloured
    by their calibrated ROQ and the chosen plan; x forward (up), y left (left)."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure

    grid = frame.grid()
    x_min, x_max, y_min, y_max = grid.extent
    fig = Figure(figsize=(12, 6.2), layout="constrained")
    ax_map, ax_roq = fig.subplots(1, 2, width_ratios=[1.5, 1])
    # Row 0 is the largest x and column 0 the largest y, so the image's top is forward and its
    # left side is the ego's left.
    # (Cells below 1e-3, the simulated background, are drawn white.)
    im = ax_map.imshow(np.maximum(frame.probs[0], 1e-3), norm=LogNorm(1e-3, 1.0), cmap="Greys",
                       extent=(y_max, y_min, x_min, x_max), interpolation="nearest")
    cmap, norm = colormaps["plasma"], Normalize(0.0, 1.0)
    fig.colorbar(im, ax=ax_map, shrink=0.5, pad=0.01, label="cell probability, t = 0")
    fig.colorbar(ScalarMappable(norm, cmap), ax=ax_map, shrink=0.5, pad=0.01,
                 label="ROQ of the corridor (obj-cal)")
    for i, region in enumerate(corridors.union.geometries):
        xs, ys = region.exterior.xy
        ax_map.plot(ys, xs, color=cmap(norm(roq[i])), lw=0.8, alpha=0.8)
    xs, ys = plan.trajectory.corridor(corridors.footprint).exterior.xy
    ax_map.plot(ys, xs, color="tab:green", lw=2.5, label=f"plan: {plan.trajectory.name}")
    angle = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(angle), np.sin(angle)]) * np.sqrt(9.21)  # 99 % of a 2-D Gaussian
    for d in perc.objects(0):
        pts = d.mean[:, None] + np.linalg.cholesky(d.cov + 1e-9 * np.eye(2)) @ circle
        ax_map.plot(pts[1], pts[0], color="tab:blue", lw=1)
        if -8 < d.mean[0] < 38 and -18 < d.mean[1] < 18:
            ax_map.annotate(f"{d.presence_probability:.2f}", (d.mean[1], d.mean[0]),
                            xytext=(4, 4), textcoords="offset points", fontsize=7,
                            color="tab:blue")
    gt = frame.gt_objects[0]
    ax_map.plot(gt[:, 1], gt[:, 0], "x", color="tab:red", ms=4, label="ground truth (t = 0)")
    ax_map.plot([], [], color="tab:blue", lw=1, label="99 % ellipse, calibrated presence")
    ax_map.set_xlim(18, -18)
    ax_map.set_ylim(-8, 38)
    ax_map.set_xlabel("y [m] (left)")
    ax_map.set_ylabel("x [m] (forward)")
    ax_map.set_title("frame t = 0, corridors coloured by calibrated ROQ", fontsize=9)
    ax_map.legend(fontsize=7, loc="lower left")

    turn = [t.name.split("w=")[-1] for t in corridors.trajectories[:-1]]
    k = np.arange(len(turn))
    roq_raw = raw.query(corridors.union, 0).occupancy[:-1]
    ax_roq.semilogy(k, np.maximum(roq_raw, 1e-5), "o-", ms=3, label="uncalibrated")
    ax_roq.semilogy(k, np.maximum(roq[:-1], 1e-5), "s-", ms=3, label="object-calibrated")
    ax_roq.axhline(plan.budget, color="k", ls="--", lw=1, label=f"budget {plan.budget:g}")
    ax_roq.set_xticks(k[::2], turn[::2], rotation=60, fontsize=7)
    ax_roq.set_xlabel("turn rate of the candidate [rad per step]")
    ax_roq.set_ylabel("ROQ of the corridor (collision probability)")
    ax_roq.set_title("region occupancy of the 25 corridors", fontsize=9)
    ax_roq.legend(fontsize=7)
    return save_figure(fig, out_path, dpi=110)


# ------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    # The paper's 25 trajectories (4 steps of 0.5 s at 10 m/s, turn rates -0.3..0.3 rad per
    # step) plus a braking one, the fallback. A CorridorSet sweeps their corridors once and
    # can be reused for every frame.
    corridors = CorridorSet(paper_trajectories())

    # 1. One frame.
    frame, dataset = load_frame(args)
    print(f"Frame: {frame}")

    # 2. Uncalibrated perception: detections per timestep and the undetected-object mass.
    raw = perception.perceive(frame.grid(), frame.centres, dt=frame.dt)
    print(f"Uncalibrated perception: {raw}")

    # 3. Calibration: load a saved one (or fit, save and load one), then calibrate the raw
    #    perception object-wise ("obj-cal"): presence, location and undetected maps.
    calibrator, note = get_calibration(args, frame, dataset, corridors)
    print(f"Calibration: {note}")
    perc = calibrator.calibrate_perception(raw)
    # (calibrator.perceive(frame, "obj-cal") does steps 2 and 3 in one call.)

    print("\nDetected objects at t = 0 (nearest first)")
    dets = sorted(zip(raw.objects(0), perc.objects(0)), key=lambda d: np.hypot(*d[0].mean))
    rows = [[i, f"{r.mean[0]:.1f}", f"{r.mean[1]:.1f}", f"{np.hypot(*r.mean):.1f}",
             f"{r.presence:.3f}", float(r.presence_probability), float(c.presence_probability),
             f"{np.sqrt(np.linalg.eigvalsh(c.cov).max()):.2f}"]
            for i, (r, c) in enumerate(dets)]
    print(format_table(["#", "x [m]", "y [m]", "dist [m]", "raw score", "presence uncal",
                        "presence obj-cal", "largest sd obj-cal [m]"], rows, floatfmt=".4f"))

    # 4. The ROQ of every candidate's corridor (everything the ego footprint sweeps in 2 s),
    #    against the objects as perceived now; query() also returns the two parts.
    q_raw = raw.query(corridors.union, 0)
    q_cal = perc.query(corridors.union, 0)
    print(f"\nROQ of the {len(corridors) - 1} candidate corridors and the braking fallback "
          "(collision probability)")
    rows = [[t.name, float(q_raw.occupancy[i]), float(q_cal.detected[i]),
             float(q_cal.undetected[i]), float(q_cal.occupancy[i])]
            for i, t in enumerate(corridors.trajectories)]
    print(format_table(["candidate", "ROQ uncal", "obj-cal detected", "obj-cal undetected",
                        "ROQ obj-cal"], rows, floatfmt=".4f"))

    # 5. Plan: the most progress among candidates whose claimed risk meets the budget.
    plan = select_trajectory(perc, corridors, args.budget)
    plan_raw = select_trajectory(raw, corridors, args.budget)
    r = plan.risk
    print(f"\nPlan under budget {args.budget:g} (object-calibrated perception)")
    print(f"  trajectory    {plan.trajectory.name} ({plan.status}), "
          f"progress {plan.progress:.2f} m")
    print(f"  claimed risk  {r.total:.4f} = 1 - (1 - {r.detected:.4f} detected)"
          f"(1 - {r.undetected:.4f} undetected)")
    print(f"  per step      {' '.join(f'{v:.4f}' for v in r.per_step)} "
          "(probability that the first contact is in step k = 1..4)")
    print(f"  uncalibrated perception would pick {plan_raw.trajectory.name} "
          f"({plan_raw.status}, claimed risk {plan_raw.risk.total:.4f})")
    feasible = int(plan.info["feasible"].sum())
    print(f"  {feasible} of {len(corridors)} candidates meet the budget")

    # Everything printed above, for scripts (and the tests) to read back.
    summary = {
        "frame": {"sequence": frame.sequence, "ego_speed": frame.ego_speed},
        "calibration": note,
        "detections": [{"mean": c.mean.tolist(), "presence_uncal": r_.presence_probability,
                        "presence_obj_cal": c.presence_probability} for r_, c in dets],
        "candidates": [{"name": t.name, "progress": t.progress,
                        "roq_uncal": float(q_raw.occupancy[i]),
                        "roq_obj_cal": float(q_cal.occupancy[i]),
                        "detected": float(q_cal.detected[i]),
                        "undetected": float(q_cal.undetected[i])}
                       for i, t in enumerate(corridors.trajectories)],
        "plan": {"trajectory": plan.trajectory.name, "status": plan.status,
                 "budget": plan.budget, "progress": plan.progress, "risk": r.total,
                 "detected": r.detected, "undetected": r.undetected,
                 "per_step": r.per_step.tolist()},
        "plan_uncal": {"trajectory": plan_raw.trajectory.name, "status": plan_raw.status,
                       "risk": plan_raw.risk.total},
    }
    # (write_json and save_figure write atomically: a temporary file, then a rename.)
    write_json(args.out / "quickstart.json", summary)
    fig_path = draw(frame, raw, perc, corridors, q_cal.occupancy, plan,
                    args.out / "quickstart.png")
    print(f"\nwrote {args.out / 'quickstart.json'} and {fig_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
