"""Exact clean images: the pixel-averaged line integrals of the beamlets by deterministic quadrature.

Each beamlet is cut along its axis into slabs of thickness h ≤ ``slab_um``;
a slab is the Gaussian with the slab's mass 2πσ²h and second moments,
covariance σ²(e₁e₁ᵀ + e₂e₂ᵀ) + (h²/12)·ddᵀ (d the axis, e₁, e₂ normal to
it). With ``cross_nodes`` = m ≥ 7 the cross-section is further split into
Gaussians of variance σ'² ≈ σ²/(1 + (m − 1)²/64) on an m × m lattice of
pitch σ' over ±4τ, τ² = σ² − σ'², weighted by N(0, τ²): the lattice sum of
the pieces reproduces the profile to about exp(−2π²) (Poisson summation),
and each smaller piece sees less of a curved flow map.
Each piece's centre c is carried by the flow map T to the instant and its
covariance by the map's Jacobian J = ∂T/∂c (central differences of T,
step ``JACOBIAN_STEP_UM``): Σ₁ = J Σ Jᵀ, exact to first order in the
piece's size. A view (u = k(x + a_x z) + b_x, v = k(y + a_y z) + b_y)
maps it to the 2-D Gaussian of mean P·T(c) and covariance P Σ₁ Pᵀ, to which
the view's PSF at the piece's depth (:mod:`bench.core.optics`), the legacy
``blur_sigma_px`` and the pixel's own area (a box of variance 1/12 px² per
axis) are added; a pixel holds mass/s² times that density at its centre
(s the object-space pixel), i.e. the line integral ∫E dz through the pixel's
footprint, averaged over it, in µm: the units of :func:`bench.simulation.synthesis.render_instant`.

There is no sampling noise: the error is deterministic, O(h²) at the
beamlets' ends and of the flow map's curvature over a piece (tests:
``tests/test_render_exact.py``). Gaussians are cut at ``CUTOFF_SIGMA`` σ.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from numba import njit, prange

from bench.simulation.beamlets import BeamletArray, ends_um, normals, sigma_um
from bench.core.errors import BenchError
from bench.core.geometry import FIMicGeometry
from bench.core.optics import FIMicOptics
from bench.simulation.presets import check_cross_nodes
from bench.simulation.synthesis import Rendering

CUTOFF_SIGMA = 6.0
JACOBIAN_STEP_UM = 1.0
PIXEL_VARIANCE_PX2 = 1.0 / 12.0  # a uniform pixel of width 1 px


def cross_section(cross_nodes: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Lattice offsets (m², 2) and weights (m²,) in units of σ, and the pieces' variance over σ².

    The pitch equals the pieces' σ' and the lattice spans ±4τ; σ'² is σ² less
    the lattice's own variance, so the mixture keeps the profile's covariance exactly.
    """
    if cross_nodes == 1:
        return np.zeros((1, 2)), np.ones(1), 1.0
    part = 1.0 / (1.0 + (cross_nodes - 1) ** 2 / 64.0)
    spread = math.sqrt(1.0 - part)
    axis = np.linspace(-4 * spread, 4 * spread, cross_nodes)
    offsets = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    weights = np.exp(-0.5 * (offsets**2).sum(axis=1) / spread**2)
    weights /= weights.sum()
    return offsets, weights, 1.0 - float(weights @ offsets[:, 0] ** 2)


def quadrature(beamlets: BeamletArray, *, slab_um: float, cross_nodes: int = 1,
               amplitude: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian pieces of the beamlets at t = 0: centres (M, 3) µm, covariances (M, 3, 3) µm², masses (M,) µm³."""
    check_cross_nodes(cross_nodes)
    unit_offsets, weights, part = cross_section(cross_nodes)
    centres, covariances, masses = [], [], []
    for b in beamlets.beamlets:
        sigma = sigma_um(b)
        start, _ = ends_um(b)
        d = b.direction
        e1, e2 = normals(b)
        n = max(1, math.ceil(b.length_um / slab_um - 1e-9))
        h = b.length_um / n
        along = start + np.outer((np.arange(n) + 0.5) * h, d)  # (n, 3)
        offsets = sigma * (unit_offsets[:, :1] * e1 + unit_offsets[:, 1:] * e2)  # (m², 3)
        cov = part * sigma**2 * (np.outer(e1, e1) + np.outer(e2, e2)) + (h * h / 12) * np.outer(d, d)
        centres.append((along[:, None, :] + offsets[None]).reshape(-1, 3))
        covariances.append(np.broadcast_to(cov, (n * len(weights), 3, 3)))
        masses.append(np.tile(amplitude * 2 * math.pi * sigma**2 * h * weights, n))
    return np.concatenate(centres), np.concatenate(covariances), np.concatenate(masses)


def carry(centres: np.ndarray, covariances: np.ndarray,
          transport: Callable[[np.ndarray], np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """Centres T(c) and covariances J Σ Jᵀ after the flow map ``transport`` (None: unchanged)."""
    if transport is None:
        return centres, covariances
    steps = JACOBIAN_STEP_UM * np.concatenate([np.eye(3), -np.eye(3)])  # (6, 3)
    probes = np.concatenate([centres[None], centres[None] + steps[:, None, :]]).reshape(-1, 3)
    moved = transport(probes).reshape(7, len(centres), 3)
    jacobian = np.stack([(moved[1 + i] - moved[4 + i]) / (2 * JACOBIAN_STEP_UM) for i in range(3)], axis=-1)
    return moved[0], jacobian @ covariances @ np.swapaxes(jacobian, 1, 2)


@njit(parallel=True, fastmath=False, cache=True)
def _stamp(images, mean, precision, weight, half):  # pragma: no cover - compiled
    """images[v] += weight·exp(−½ qᵀ·precision·q) around each mean, within ``half`` px (parallel over views).

    Along a row the cross term exp(−b·du·dv) is a geometric progression, so
    a pixel costs two products instead of an exponential.
    """
    n_views, h, w = images.shape
    along = np.empty((n_views, w))
    for v in prange(n_views):
        image = images[v]
        for m in range(mean.shape[1]):
            u0, v0 = mean[v, m, 0], mean[v, m, 1]
            a, b, c = precision[v, m, 0], precision[v, m, 1], precision[v, m, 2]
            j0, j1 = max(0, int(math.ceil(v0 - half[v, m, 1]))), min(h - 1, int(math.floor(v0 + half[v, m, 1])))
            i0, i1 = max(0, int(math.ceil(u0 - half[v, m, 0]))), min(w - 1, int(math.floor(u0 + half[v, m, 0])))
            for i in range(i0, i1 + 1):
                along[v, i] = math.exp(-0.5 * a * (i - u0) ** 2)
            direct = abs(b) * half[v, m, 0] * half[v, m, 1] > 300.0  # the progression could overflow
            for j in range(j0, j1 + 1):
                dv = j - v0
                row = image[j]
                scale = weight[v, m] * math.exp(-0.5 * c * dv * dv)
                if direct:
                    for i in range(i0, i1 + 1):
                        row[i] += scale * along[v, i] * math.exp(-b * dv * (i - u0))
                    continue
                cross = math.exp(-b * dv * (i0 - u0))
                step = math.exp(-b * dv)
                for i in range(i0, i1 + 1):
                    row[i] += scale * along[v, i] * cross
                    cross *= step


def render_exact(
    beamlets: BeamletArray,
    geometry: FIMicGeometry,
    *,
    slab_um: float = 10.0,
    cross_nodes: int = 1,
    amplitude: float = 1.0,
    transport: Callable[[np.ndarray], np.ndarray] | None = None,
    optics: FIMicOptics | None = None,
    blur_sigma_px: float = 0.0,
) -> Rendering:
    """Images of the beamlets carried to one instant by ``transport`` (None: t = 0), without sampling noise.

    ``views`` is the EI stack of ``geometry.used_views``; ``sensor`` holds the
    same EIs pasted at their origins (light outside its own EI is stopped by
    the field stop). ``amplitude`` scales the beamlets' intensity. The
    geometry is the full-resolution one (binning 1), as the datasets store it.
    """
    if geometry.binning != 1:
        raise BenchError(f"render at full resolution (binning 1), then bin; got binning {geometry.binning}")
    start = time.perf_counter()
    centres, covariances, masses = quadrature(beamlets, slab_um=slab_um, cross_nodes=cross_nodes, amplitude=amplitude)
    centres, covariances = carry(centres, covariances, transport)
    views = geometry.used_views
    k = geometry.px_per_um
    mean = np.empty((len(views), len(centres), 2))
    cov = np.empty((len(views), len(centres), 2, 2))
    for i, view in enumerate(views):
        mean[i, :, 0], mean[i, :, 1] = geometry.project_ei(centres, view)
        p = k * np.array([[1.0, 0.0, view.a_x], [0.0, 1.0, view.a_y]])
        cov[i] = p @ covariances @ p.T + (PIXEL_VARIANCE_PX2 + blur_sigma_px**2) * np.eye(2)
        if optics is not None:
            cov[i] += k * k * optics.covariance_um2(view, centres[:, 2])
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] ** 2
    precision = np.stack([cov[..., 1, 1], -cov[..., 0, 1], cov[..., 0, 0]], axis=-1) / det[..., None]
    weight = masses * k * k / (2 * math.pi * np.sqrt(det))
    half = CUTOFF_SIGMA * np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1]], axis=-1))
    n = geometry.ei_size_px
    stack = np.zeros((len(views), n, n))
    _stamp(stack, mean, precision, weight, half)
    return Rendering(paste(stack, geometry), stack, points_per_beamlet=0, converged=True,
                     seconds=time.perf_counter() - start)


def paste(views: np.ndarray, geometry: FIMicGeometry) -> np.ndarray:
    """The full sensor (H, W) holding the EI stack ``views`` at their origins (overlapping corners add)."""
    n = geometry.ei_size_px
    sensor = np.zeros(geometry.sensor_shape)
    for image, view in zip(views, geometry.used_views):
        ou, ov = (int(c) for c in geometry.ei_origin(view))
        sensor[ov : ov + n, ou : ou + n] += image
    return sensor
