"""Timings of the shift-and-add projector and of one MART / SART / RLD iteration.

A plain script for figures and docs (not part of the test suite)::

    .venv/bin/python benchmarks/projector_timing.py [--repeats 5] [--skip-paper] [--skip-iterations]
        [--baseline REV] [--layers workqueue,omp]

Rows ``128³`` and ``256³`` use the 19 default views with EIs resampled to
128² / 256² px (a geometry whose pixels are 454/128 = 3.55, resp. 1.77,
sensor pixels wide, so the lateral grid is 128² / 256² voxels over the
1536 µm box) and 128 / 256 slices. ``paper`` is binning 1: 454² EIs, a
454² lateral grid of 3.385 µm and isotropic 532 slices. The scipy.sparse
system matrix is built from the same bilinear weights. The bandwidth bound
is the time to read the input once and write the output once at the
bandwidth of a large numpy copy.

``--baseline REV`` also times the kernels of ``bench/recon/projector.py`` at git
revision REV in the same process (rows ``numba REV``), so old and new are
measured under the same load. ``--layers`` runs the whole table once per
numba threading layer, each in its own process (a process has one layer),
one after the other. Every figure is the best and the median of
``--repeats`` calls; the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import numba
import numpy as np
import pandas as pd

from bench.recon.classical import isotropic_nz
from bench.core.geometry import EI_SIZE_PX, FIMicGeometry
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.core.resources import load_average, threading_layer

ROOT = Path(__file__).resolve().parent.parent


def resampled_geometry(ei_px: int) -> FIMicGeometry:
    """The default 19 views with EIs of ``ei_px`` px (non-integer binning 454 / ei_px)."""
    geometry = FIMicGeometry.default()
    factor = EI_SIZE_PX / ei_px
    shift = (factor - 1) / 2
    views = tuple(replace(v, b_x=(v.b_x - shift) / factor, b_y=(v.b_y - shift) / factor) for v in geometry.views)
    return replace(geometry, views=views, px_per_um=geometry.px_per_um / factor, ei_size_px=ei_px, binning=factor)


def timings(fn, repeats: int) -> tuple[float, float]:
    """Shortest and median wall time of ``repeats`` calls after one warm-up call, s."""
    fn()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        times.append(time.perf_counter() - tic)
    return min(times), float(np.median(times))


def copy_bandwidth(n_bytes: int = 1 << 29, repeats: int = 5) -> float:
    """Bytes per second moved (read + write) by a large numpy copy."""
    src = np.ones(n_bytes // 4, dtype=np.float32)
    dst = np.empty_like(src)
    return 2 * n_bytes / timings(lambda: np.copyto(dst, src), repeats)[0]


def baseline_module(revision: str) -> ModuleType:
    """``bench/recon/projector.py`` as it was at git ``revision``, imported as a module of its own."""
    source = subprocess.run(["git", "show", f"{revision}:bench/recon/projector.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    folder = Path(tempfile.mkdtemp(prefix="projector-baseline-"))
    path = folder / "projector_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("projector_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(label: str, projector: ShiftAddProjector, operator: str, forward, adjoint, bound_s: float,
         repeats: int, memory_mib: float = 0.0) -> dict:
    (fwd, fwd_med), (adj, adj_med) = timings(forward, repeats), timings(adjoint, repeats)
    return {
        "case": label, "volume (z×y×x)": "×".join(map(str, projector.shape)), "EI px": projector.image_shape[1],
        "operator": operator, "forward ms": 1e3 * fwd, "adjoint ms": 1e3 * adj,
        "fwd+adj ms": 1e3 * (fwd + adj), "median fwd+adj ms": 1e3 * (fwd_med + adj_med),
        "ratio to bound": (fwd + adj) / (2 * bound_s), "memory MiB": memory_mib,
    }


def projector_rows(label: str, projector: ShiftAddProjector, bandwidth: float, repeats: int, sparse: bool,
                   baselines: dict[str, ModuleType]) -> list[dict]:
    """This projector, the baselines' kernels on the same inputs, and optionally scipy.sparse."""
    rng = np.random.default_rng(0)
    volume = rng.random(projector.shape, dtype=np.float32)
    images = projector.forward(volume)
    out = np.empty(projector.shape, dtype=np.float32)
    bound = (volume.nbytes + images.nbytes) / bandwidth
    rows = [_row(label, projector, "numba", lambda: projector.forward(volume),
                 lambda: projector.adjoint(images, out=out), bound, repeats)]
    for revision, module in baselines.items():
        old = module.ShiftAddProjector(projector.geometry, projector.shape[0], bounds_um=projector.grid.bounds_um)
        np.testing.assert_allclose(old.forward(volume), images, rtol=1e-4, atol=1e-4 * float(images.max()))
        rows.append(_row(label, projector, f"numba {revision}", lambda: old.forward(volume),
                         lambda: old.adjoint(images, out=out), bound, repeats))
    if sparse:
        tic = time.perf_counter()
        matrix = projector.system_matrix()
        build_s = time.perf_counter() - tic
        x, y = volume.ravel(), images.ravel()
        memory = (matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes) / 2**20
        rows.append(_row(label, projector, f"scipy.sparse (built in {build_s:.1f} s)", lambda: matrix @ x,
                         lambda: matrix.T @ y, bound, repeats, memory))
        del matrix
    for row in rows[1:]:
        row["× numba"] = row["fwd+adj ms"] / rows[0]["fwd+adj ms"]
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


def tables(args: argparse.Namespace) -> dict:
    """Every figure of this process: its threading layer, the load before and after, the rows."""
    load_before = load_average()
    baselines = {revision: baseline_module(revision) for revision in args.baseline}
    bandwidth = copy_bandwidth()
    rows = []
    for n, sparse in ((64, True), (128, True), (256, False)):
        rows += projector_rows(f"{n}³", ShiftAddProjector(resampled_geometry(n), n), bandwidth, args.repeats,
                               sparse, baselines)
    if not args.skip_paper:
        geometry = FIMicGeometry.default()
        rows += projector_rows("paper", ShiftAddProjector(geometry, isotropic_nz(geometry)), bandwidth,
                               max(1, args.repeats // 2), False, baselines)
    iterations = []
    if not args.skip_iterations:
        geometry = FIMicGeometry.default() if not args.skip_paper else FIMicGeometry.default().binned(2)
        iterations = iteration_rows(geometry, args.iterations)
    return {"header": f"numba {numba.__version__}, threading layer {threading_layer()}, {numba.get_num_threads()} "
                      f"threads; numpy copy bandwidth {bandwidth / 1e9:.1f} GB/s; load average "
                      f"{load_before:.2f} before, {load_average():.2f} after",
            "projector": rows, "iterations": iterations}


def print_tables(result: dict) -> None:
    pd.set_option("display.width", 250)
    print(result["header"])
    print(pd.DataFrame(result["projector"]).to_string(index=False, float_format=lambda v: f"{v:.1f}", na_rep=""))
    if result["iterations"]:
        print()
        print(pd.DataFrame(result["iterations"]).to_string(index=False, float_format=lambda v: f"{v:.2f}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure (best and median reported)")
    parser.add_argument("--iterations", type=int, default=2, help="timed iterations per classical method")
    parser.add_argument("--skip-paper", action="store_true", help="skip the 454² × 532 paper-size rows")
    parser.add_argument("--skip-iterations", action="store_true", help="skip the classical iteration table")
    parser.add_argument("--baseline", action="append", default=[], metavar="REV",
                        help="also time bench/recon/projector.py of this git revision (repeatable)")
    parser.add_argument("--layers", default="", help="comma-separated numba threading layers, one process each")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # a child of --layers
    args = parser.parse_args()
    if not args.layers:
        result = tables(args)
        print(json.dumps(result)) if args.json else print_tables(result)
        return
    child, skip = [], False
    for arg in sys.argv[1:]:  # the same arguments without --layers
        if not skip and not arg.startswith("--layers"):
            child.append(arg)
        skip = arg == "--layers"
    for layer in args.layers.split(","):
        done = subprocess.run([sys.executable, __file__, *child, "--json"], capture_output=True, text=True,
                              env={**os.environ, "NUMBA_THREADING_LAYER": layer}, check=True)
        print_tables(json.loads(done.stdout.splitlines()[-1]))
        print()


if __name__ == "__main__":
    main()
