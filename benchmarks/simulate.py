"""Speed of the scene simulator and the dataset writer.

1. End to end: ``simulate_dataset`` of N frames (default 1000, ETH/UCY source, 5×200×200
   timesteps, centre heatmap) into a temporary store, and the same frames simulated without
   writing, so the writing share shows. The target is 1000 frames in under a minute.
2. Side by side, on the same inputs, each vectorised part against the straightforward way:

   * blob rendering: local patches with one ``bincount`` (``render_gaussian_intensity``) vs
     evaluating every blob on the whole grid (``render_gaussian_blobs``);
   * correlated noise fields (5 timesteps): bilinear upsampling of coarse nodes, as the
     simulator does, vs a full-resolution Gaussian filter of white noise and vs FFT filtering;
   * writing 5×200×200 float32 frames: Blosc-lz4 + checksum (the format's codec) vs no
     compression, time and bytes on disk.

Usage::

    python benchmarks/simulate.py            # full run (about two minutes)
    python benchmarks/simulate.py --quick    # a smoke run
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and would shadow the packages.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

from perception.scenes import simulate_dataset, simulate_frames  # noqa: E402
from perception.scenes.render import (  # noqa: E402
    render_gaussian_blobs,
    render_gaussian_intensity,
)
from perception.scenes.simulator import _Interp  # noqa: E402


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def end_to_end(n_frames: int, workdir: Path) -> None:
    print(f"== end to end: {n_frames} frames, ETH/UCY source, seed 0")
    list(simulate_frames(2, seed=99))  # load and cache the scenes outside the timing
    start = time.perf_counter()
    for _ in simulate_frames(n_frames, seed=0):
        pass
    sim = time.perf_counter() - start
    path = workdir / "bench.zarr"
    start = time.perf_counter()
    simulate_dataset(path, n_frames, seed=0)
    total = time.perf_counter() - start
    size = _du(path)
    shutil.rmtree(path)
    print(f"  simulate only        {sim:7.1f} s   {1e3 * sim / n_frames:6.1f} ms/frame")
    print(f"  simulate + write     {total:7.1f} s   {1e3 * total / n_frames:6.1f} ms/frame  "
          f"({n_frames / total:.0f} frames/s)")
    print(f"  store on disk        {size / 1e6:7.0f} MB  ({size / n_frames / 1e6:.2f} MB/frame, "
          f"raw probs+centres {2 * 5 * 200 * 200 * 4 / 1e6:.2f} MB/frame)")


def _blob_set(rng, k):
    means = rng.uniform(-48, 48, size=(k, 2))
    sds = rng.uniform(0.3, 2.5, size=(k, 2))
    theta = rng.uniform(0, np.pi, size=k)
    rot = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1),
                    np.stack([np.sin(theta), np.cos(theta)], -1)], -2)
    covs = rot @ (sds[:, :, None] ** 2 * np.eye(2)) @ rot.transpose(0, 2, 1)
    return means, covs, rng.uniform(0.05, 1.0, size=k)


def rendering(n_sets: int) -> None:
    # A frame holds about 30 objects × 5 timesteps × (core + halo) = 300 blobs.
    print(f"== blob rendering: {n_sets} sets of 300 blobs on 200×200")
    rng = np.random.default_rng(0)
    sets = [_blob_set(rng, 300) for _ in range(n_sets)]
    start = time.perf_counter()
    local = [render_gaussian_intensity(*s) for s in sets]
    t_local = time.perf_counter() - start
    start = time.perf_counter()
    full = [render_gaussian_blobs(*s) for s in sets]
    t_full = time.perf_counter() - start
    err = max(np.abs(a - b).max() for a, b in zip(local, full))
    print(f"  full grid per blob   {1e3 * t_full / n_sets:7.1f} ms/set (baseline)")
    print(f"  local patches        {1e3 * t_local / n_sets:7.1f} ms/set   "
          f"x{t_full / t_local:.1f} faster, max |difference| {err:.1e}")


def noise_fields(n_frames: int) -> None:
    print(f"== correlated fields: {n_frames} frames × 5 timesteps, 2 m correlation, 200×200")
    rng = np.random.default_rng(1)
    spacing = 4.0  # cells: 2 m at 0.5 m
    rows, cols = _Interp(200, spacing), _Interp(200, spacing)

    def upsample():
        nodes = rng.standard_normal((5, rows.n_nodes, cols.n_nodes))
        return cols(rows(nodes, axis=1), axis=2)

    def gaussian_filter():
        white = rng.standard_normal((5, 200, 200))
        return ndimage.gaussian_filter(white, sigma=(0, spacing, spacing))

    kx = np.fft.fftfreq(200)
    kernel = np.exp(-2 * (np.pi * spacing) ** 2 * (kx[:, None] ** 2 + kx[None, :] ** 2))

    def fft_filter():
        white = rng.standard_normal((5, 200, 200))
        return np.fft.ifft2(np.fft.fft2(white) * kernel).real

    timings = {}
    for name, fn in (("gaussian filter", gaussian_filter), ("2-D FFT", fft_filter),
                     ("node upsampling", upsample)):
        start = time.perf_counter()
        for _ in range(n_frames):
            fn()
        timings[name] = time.perf_counter() - start
    base = timings["gaussian filter"]
    for name, t in timings.items():
        note = "(baseline)" if name == "gaussian filter" else f"x{base / t:.1f} vs filter"
        print(f"  {name:20s} {1e3 * t / n_frames:7.2f} ms/frame  {note}")


def writing(n_frames: int, workdir: Path) -> None:
    import zarr
    from zarr.codecs import BloscCodec, Crc32cCodec

    print(f"== writing {n_frames} simulated probability frames (5×200×200 float32)")
    data = np.stack([f.probs for f in simulate_frames(n_frames, seed=2)])
    results = {}
    for name, comp in (("uncompressed", None),
                       ("blosc-lz4 + crc32c", [BloscCodec(cname="lz4", clevel=5,
                                                          shuffle="shuffle"), Crc32cCodec()])):
        path = workdir / f"w-{name[:5]}.zarr"
        start = time.perf_counter()
        arr = zarr.create_array(path, shape=data.shape, chunks=(1, 5, 200, 200),
                                dtype="float32", compressors=comp)
        for i in range(0, n_frames, 16):
            arr[i:i + 16] = data[i:i + 16]
        results[name] = (time.perf_counter() - start, _du(path))
        shutil.rmtree(path)
    raw_t, raw_b = results["uncompressed"]
    for name, (t, b) in results.items():
        print(f"  {name:20s} {1e3 * t / n_frames:7.2f} ms/frame  {b / n_frames / 1e6:.2f} "
              f"MB/frame  ({b / raw_b:.0%} of uncompressed, time x{t / raw_t:.2f})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a smoke run")
    parser.add_argument("--frames", type=int, default=None, help="end-to-end frames")
    args = parser.parse_args(argv)
    n = args.frames or (60 if args.quick else 1000)
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        work = Path(tmp)
        end_to_end(n, work)
        rendering(5 if args.quick else 30)
        noise_fields(20 if args.quick else 200)
        writing(16 if args.quick else 100, work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
