"""Compile the methods' numba kernels before the first job, so no method's time holds compilation.

numba compiles a kernel at its first call and caches the machine code beside
the module (``__pycache__/*.nbi``, ``*.nbc``; ``cache=True``), so only the
first run of a fresh clone or wheel pays for it. :func:`warm_up` calls every
kernel a method uses (the projector's, RLD's update, the hash encoding's) on a
tiny problem before any job starts, like benchopt's ``warm_up``: compiled code
is then loaded, not built, inside a method's measured time. Where a kernel
has no cache entry yet it says so first, since that takes a minute on 2 cores.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from bench.core.geometry import FIMicGeometry
from bench.core.progress import note
from bench.recon import classical, projector
from bench.recon.projector import ShiftAddProjector

WARM_UP_BINNING = 8  # the coarsest binning: small elemental images
WARM_UP_SLICES = 4


def kernels() -> list:
    """The numba dispatchers a method's run calls (those with a cache; compiled helpers are inlined)."""
    from bench.neural import hash_encoding_fast

    found = [projector._forward_kernel, projector._adjoint_kernel, projector._adjoint_step_kernel,
             classical.multiplicative_update]
    if hash_encoding_fast.numba is not None:
        found += [hash_encoding_fast._forward, hash_encoding_fast._backward_table, hash_encoding_fast._backward_points]
    return found


def uncached(dispatchers: list) -> list[str]:
    """Names of the ``dispatchers`` without a cache index on disk (to be compiled at their first call)."""
    missing = []
    for dispatcher in dispatchers:
        try:
            index = Path(dispatcher._cache._cache_file._index_path)
        except AttributeError:  # a numba without this cache layout: assume compiled on first call
            index = None
        if index is None or not index.is_file():
            missing.append(dispatcher.py_func.__name__)
    return missing


def _exercise() -> None:
    """One call of every kernel of :func:`kernels` with the argument types of a real run (float32 volumes)."""
    geometry = FIMicGeometry.default().binned(WARM_UP_BINNING)
    for psf in (0.0, 0.5):  # without and with the PSF: the blur changes no kernel's types, but is warmed too
        shift_add = ShiftAddProjector(geometry, WARM_UP_SLICES, psf_sigma_px=psf)
        volume = np.ones(shift_add.shape, dtype=np.float32)
        images = shift_add.forward(volume)
        back = shift_add.adjoint(images)
        rows, cols = shift_add.view_sensitivity(0)
        shift_add.adjoint_view_step(images[0], 0, volume, classical.reciprocal(rows), classical.reciprocal(cols),
                                    np.float32(1))
        classical.multiplicative_update(volume.reshape(-1), back.reshape(-1), np.ones(volume.size, np.float32),
                                        np.float32(1))
    from bench.neural.hash_encoding_fast import fast_available

    fast_available()  # compiles and checks the hash encoding's kernels on a tiny grid


def warm_up(*, announce: Callable[[str], None] = note) -> float:
    """Compile (or load from the cache) every kernel of :func:`kernels`; returns the seconds it took."""
    missing = uncached(kernels())
    if missing:
        announce(f"compiling {len(missing)} numba kernels for this installation ({', '.join(missing)}): about "
                 f"a minute on 2 cores, once; later runs load them from the cache, and no method's time holds it")
    tic = time.perf_counter()
    _exercise()
    seconds = time.perf_counter() - tic
    if missing:
        announce(f"compiled in {seconds:.0f} s")
    return seconds
