"""``calperun demo``: the pipeline on one generated frame (detection, presence, p_uo, ROQ)."""

from __future__ import annotations

import numpy as np

from calperun_plan.commands._table import format_table
from calperun_plan.trajectories import Footprint, paper_trajectories


def generated_frame(seed: int = 0, n_objects: int = 8) -> np.ndarray:
    """A 200×200 BEV frame: Gaussian pedestrian blobs of varied confidence on a faint background."""
    from perception.scenes.render import render_gaussian_blobs

    rng = np.random.default_rng(seed)
    means = np.column_stack([rng.uniform(2, 30, n_objects), rng.uniform(-10, 10, n_objects)])
    sds = rng.uniform(0.3, 0.8, (n_objects, 2))
    covs = np.array([np.diag(s**2) for s in sds])
    masses = rng.uniform(0.5, 5.0, n_objects)
    probs = render_gaussian_blobs(means, covs, masses)
    return np.clip(probs + rng.uniform(1e-6, 1e-3, probs.shape), 0.0, 1.0)


def run(args) -> int:
    import perception

    probs = generated_frame(args.seed)
    perc = perception.perceive(probs)
    rows = [
        (i, f"{d.mean[0]:.2f}", f"{d.mean[1]:.2f}", f"{np.sqrt(d.cov[0, 0]):.2f}",
         f"{np.sqrt(d.cov[1, 1]):.2f}", d.presence, int(d.mask.sum()))
        for i, d in enumerate(perc.objects(0))
    ]
    print(f"Detected objects (seed {args.seed})")
    print(format_table(["#", "x [m]", "y [m]", "sd x", "sd y", "presence", "mask cells"], rows))

    trajectories = paper_trajectories(include_braking=False)
    footprint = Footprint()
    regions = perception.RegionSet([t.corridor(footprint) for t in trajectories])
    query = perc.query(regions)
    rows = [
        (t.name, float(query.undetected[i]), float(query.detected[i]), float(query.occupancy[i]))
        for i, t in enumerate(trajectories)
    ]
    print("\nRegion occupancy of the 25 trajectory corridors (uncalibrated)")
    print(format_table(["trajectory", "p_undetected", "p_detected", "ROQ"], rows))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the pipeline on generated data and print tables")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.set_defaults(func=run)
