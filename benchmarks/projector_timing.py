"""Timings of the shift-and-add projector and of one MART / SART / RLD iteration.

A plain script for figures and docs (not part of the test suite)::

    .venv/bin/python benchmarks/projector_timing.py [--repeats 5] [--skip-paper]

Rows ``128³`` and ``256³`` use the 19 default views with EIs resampled to
128² / 256² px (a geometry whose pixels are 454/128 = 3.55, resp. 1.77,
sensor pixels wide, so the lateral grid is 128² / 256² voxels over the
1536 µm box) and 128 / 256 slices. ``paper`` is binning 1: 454² EIs, a
454² lateral grid of 3.385 µm and isotropic 532 slices. The scipy.sparse
system matrix is built from the same bilinear weights. The bandwidth bound
is the time to read the input once and write the output once at the
bandwidth of a large numpy copy.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numba
import numpy as np
import pandas as pd

from bench.classical import isotropic_nz
from bench.geometry import EI_SIZE_PX, FIMicGeometry
from bench.projector import ShiftAddProjector
from bench.registry import default_registry


def resampled_geometry(ei_px: int) -> FIMicGeometry:
    """The default 19 views with EIs of ``ei_px`` px (non-integer binning 454 / ei_px)."""
    geometry = FIMicGeometry.default()
    factor = EI_SIZE_PX / ei_px
    shift = (factor - 1) / 2
    views = tuple(replace(v, b_x=(v.b_x - shift) / factor, b_y=(v.b_y - shift) / factor) for v in geometry.views)
    return replace(geometry, views=views, px_per_um=geometry.px_per_um / factor, ei_size_px=ei_px, binning=factor)


def best_of(fn, repeats: int) -> float:
    """Shortest wall time of ``repeats`` calls after one warm-up call, s."""
    fn()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return min(times)


def copy_bandwidth(n_bytes: int = 1 << 29, repeats: int = 5) -> float:
    """Bytes per second moved (read + write) by a large numpy copy."""
    src = np.ones(n_bytes // 4, dtype=np.float32)
    dst = np.empty_like(src)
    return 2 * n_bytes / best_of(lambda: np.copyto(dst, src), repeats)


def projector_rows(label: str, projector: ShiftAddProjector, bandwidth: float, repeats: int,
                   sparse: bool) -> list[dict]:
    rng = np.random.default_rng(0)
    volume = rng.random(projector.shape, dtype=np.float32)
    images = projector.forward(volume)
    out = np.empty(projector.shape, dtype=np.float32)
    bound = (volume.nbytes + images.nbytes) / bandwidth
    shape = "×".join(map(str, projector.shape))
    rows = [{
        "case": label, "volume (z×y×x)": shape, "EI px": projector.image_shape[1], "operator": "numba",
        "forward ms": 1e3 * best_of(lambda: projector.forward(volume), repeats),
        "adjoint ms": 1e3 * best_of(lambda: projector.adjoint(images, out=out), repeats),
        "bound ms": 1e3 * bound, "memory MiB": 0.0,
    }]
    if sparse:
        tic = time.perf_counter()
        matrix = projector.system_matrix()
        build_s = time.perf_counter() - tic
        x, y = volume.ravel(), images.ravel()
        rows.append({
            "case": label, "volume (z×y×x)": shape, "EI px": projector.image_shape[1],
            "operator": f"scipy.sparse (built in {build_s:.1f} s)",
            "forward ms": 1e3 * best_of(lambda: matrix @ x, repeats),
            "adjoint ms": 1e3 * best_of(lambda: matrix.T @ y, repeats),
            "bound ms": 1e3 * bound,
            "memory MiB": (matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes) / 2**20,
        })
        del matrix
    for row in rows:
        row["ratio to bound"] = (row["forward ms"] + row["adjoint ms"]) / (2 * row["bound ms"])
    return rows


def beamlet_volume(projector: ShiftAddProjector) -> np.ndarray:
    """3 × 2 Gaussian beamlets along z (FWHM 90 µm, 500 µm apart) on the projector's grid."""
    x, y = projector.grid.axis_um("x"), projector.grid.axis_um("y")
    sigma = 90.0 / 2.3548
    section = sum(
        np.exp(-((y[:, None] - cy) ** 2 + (x[None, :] - cx) ** 2) / (2 * sigma**2))
        for cx in (-500.0, 0.0, 500.0) for cy in (-250.0, 250.0)
    ).astype(np.float32)
    return np.ascontiguousarray(np.broadcast_to(section, projector.shape))


def iteration_rows(geometry: FIMicGeometry, iterations: int) -> list[dict]:
    """Start time and seconds per iteration of each classical method (paper parameters, isotropic nz)."""
    projector = ShiftAddProjector(geometry, isotropic_nz(geometry))
    images = projector.forward(beamlet_volume(projector))
    registry = default_registry()
    rows = []
    for name in ("mart", "sart", "rld"):
        cls = registry.get("methods", name)
        method = cls(cls.make_params("paper"))
        tic = time.perf_counter()
        volume, state = method.start(projector, images)
        start_s = time.perf_counter() - tic
        tic = time.perf_counter()
        for _ in range(iterations):
            volume = method.iterate(projector, volume, images, state)
        rows.append({
            "method": name, "volume (z×y×x)": "×".join(map(str, projector.shape)), "views": projector.n_views,
            "EI px": projector.image_shape[1], "start s": start_s,
            "s / iteration": (time.perf_counter() - tic) / iterations,
        })
        del volume, state
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure (best is reported)")
    parser.add_argument("--iterations", type=int, default=2, help="timed iterations per classical method")
    parser.add_argument("--skip-paper", action="store_true", help="skip the 454² × 532 paper-size rows")
    args = parser.parse_args()

    bandwidth = copy_bandwidth()
    rows = []
    for n, sparse in ((64, True), (128, True), (256, False)):
        projector = ShiftAddProjector(resampled_geometry(n), n)
        rows += projector_rows(f"{n}³", projector, bandwidth, args.repeats, sparse)
    if not args.skip_paper:
        geometry = FIMicGeometry.default()
        rows += projector_rows("paper", ShiftAddProjector(geometry, isotropic_nz(geometry)), bandwidth,
                               max(1, args.repeats // 2), sparse=False)
    pd.set_option("display.width", 200)
    print(f"numba {numba.__version__}, threading layer {numba.threading_layer()}, {numba.get_num_threads()} threads; "
          f"numpy copy bandwidth {bandwidth / 1e9:.1f} GB/s")
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.1f}"))

    geometry = FIMicGeometry.default() if not args.skip_paper else FIMicGeometry.default().binned(2)
    print()
    print(pd.DataFrame(iteration_rows(geometry, args.iterations)).to_string(index=False, float_format=lambda v: f"{v:.2f}"))


if __name__ == "__main__":
    main()
