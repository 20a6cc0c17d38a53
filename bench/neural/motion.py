"""One scalar field and one smooth displacement per instant: E(x, t_k) = s_k · E₀(x − d_k(x)) (issue 20).

The tags at t_k are the tags of t₀ carried by the flow. :class:`MotionGrid`
holds the backward displacements d_k (µm, Eulerian at t_k: the material at
x at t_k was at x − d_k(x) at t₀), trilinear between the nodes of a coarse
control grid whose corner nodes sit on the box corners: low capacity on
purpose, so that the scalar field cannot be re-explained by the motion.
:class:`WarpedField` composes it with a :class:`bench.neural.field.NeuralField`
E₀ (evaluated at t = 0) and a learned signal ratio s_k per instant (bleaching
decay; s₀ = 1, d₀ = 0). Diffusion is not modelled: a tag that widens between
instants is explained by E₀ only as well as one E₀ serves every instant.

:func:`slab_shifts` gives a starting motion from two reconstructed volumes
(the cross-correlation of z-slab means, weak peaks and outliers replaced), :func:`forward_displacements` turns
the backward maps into the forward pair displacements a
:class:`bench.core.problem.Reconstruction` reports.
"""

from __future__ import annotations

import numpy as np
import torch
from skimage.registration import phase_cross_correlation
from torch import nn
from torch.nn import functional as F

from bench.core.errors import ParameterError
from bench.core.problem import EvalGrid
from bench.neural.field import NeuralField

SUBPIXEL = 20  # upsampling of the cross-correlation peak: 1/20 px


class MotionGrid(nn.Module):
    """Backward displacements d_k (µm) of ``n_moving`` instants, trilinear on a (gz, gy, gx) control grid.

    The control values are stored in units of ``unit_um``: Adam moves a
    parameter by about its learning rate per step, so the motion moves by
    about ``learning_rate · unit_um`` µm per step. With ``bending`` > 0 the
    gradient of λ·R is added to the control values' gradient in every
    backward pass (a hook: the same as adding λ·R to the loss), R the mean
    squared second difference of the control values along each axis, in
    ``unit_um``² (zero for any displacement linear in x, y, z).
    """

    def __init__(self, n_moving: int, shape: tuple[int, int, int], bounds_um: tuple[tuple[float, float], ...],
                 unit_um: float, bending: float = 0.0) -> None:
        super().__init__()
        if n_moving < 1:
            raise ParameterError("a motion needs at least two instants")
        if min(shape) < 2:
            raise ParameterError(f"the motion grid needs ≥ 2 nodes per axis, not {shape}")
        if not unit_um > 0 or bending < 0:
            raise ParameterError(f"motion unit must be > 0 µm and bending ≥ 0, not {unit_um} and {bending}")
        self.control = nn.Parameter(torch.zeros(n_moving, 3, *shape))
        self.unit_um = float(unit_um)
        self.bending = float(bending)
        lo = torch.tensor([b[0] for b in bounds_um], dtype=torch.float32)
        hi = torch.tensor([b[1] for b in bounds_um], dtype=torch.float32)
        self.register_buffer("lo_um", lo, persistent=False)
        self.register_buffer("size_um", hi - lo, persistent=False)
        if bending > 0:
            self.control.register_hook(self._add_bending_gradient)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.control.shape[2:])

    def bending_energy(self) -> torch.Tensor:
        """R: mean squared second difference of the control values along z, y and x (unit_um²)."""
        return bending_energy(self.control)

    def _add_bending_gradient(self, grad: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            control = self.control.detach().requires_grad_(True)
            (penalty,) = torch.autograd.grad(self.bending * bending_energy(control), control)
        return grad + penalty

    def set_um(self, values_um: np.ndarray) -> None:
        """Set the control values from (n_moving, 3, gz, gy, gx) displacements in µm."""
        values = torch.as_tensor(np.asarray(values_um, dtype=np.float32) / self.unit_um)
        if values.shape != self.control.shape:
            raise ParameterError(f"motion of shape {tuple(values.shape)}, expected {tuple(self.control.shape)}")
        with torch.no_grad():
            self.control.copy_(values.to(self.control.device))

    def forward(self, points_um: torch.Tensor, moving: int) -> torch.Tensor:
        """d (N, 3) µm of instant ``moving + 1`` at points (N, 3) µm (clamped to the box's faces)."""
        where = ((points_um - self.lo_um) / self.size_um * 2 - 1).clamp(-1, 1)
        grid = where[None, :, None, None, :]  # (1, N, 1, 1, 3) in grid_sample's (x, y, z) order
        values = F.grid_sample(self.control[moving : moving + 1], grid, mode="bilinear", padding_mode="border",
                               align_corners=True)
        return values[0, :, :, 0, 0].T * self.unit_um


def bending_energy(control: torch.Tensor) -> torch.Tensor:
    """Mean squared second difference of ``control`` (n, 3, gz, gy, gx) along each axis with ≥ 3 nodes, summed."""
    terms = [torch.diff(control, n=2, dim=axis).pow(2).mean() for axis in (2, 3, 4) if control.shape[axis] > 2]
    return torch.stack(terms).sum() if terms else control.new_zeros(())


class WarpedField(nn.Module):
    """E(x, t_k) = s_k · E₀(x − d_k(x)) per µm of depth, for the instants of normalised times ``times``.

    ``field(points_um (N, 3), t (N,))`` has the interface of
    :class:`bench.neural.field.NeuralField`; each t must be one of ``times``
    (the instants' normalised times, the first 0). E₀ is ``scalar`` at t = 0
    times the constant ``level`` (the ratio of the image scales E₀ was fitted
    at and the joint fit runs at).
    """

    def __init__(self, scalar: NeuralField, motion: MotionGrid, times: torch.Tensor, level: float = 1.0) -> None:
        super().__init__()
        if motion.control.shape[0] != len(times) - 1:
            raise ParameterError(f"{motion.control.shape[0]} motions for {len(times)} instants")
        self.scalar = scalar
        self.motion = motion
        self.log_ratio = nn.Parameter(torch.zeros(len(times) - 1))
        self.register_buffer("times", times.detach().clone().float(), persistent=False)
        self.level = float(level)

    @torch.no_grad()
    def set_output_level(self, level: float) -> None:
        """Nothing: E₀ arrives trained (instant 0's own fit, which also starts the motion), its level kept."""

    @property
    def ratios(self) -> torch.Tensor:
        """s_k (n_instants,), s₀ = 1."""
        return torch.cat([self.log_ratio.new_ones(1), self.log_ratio.exp()])

    def instants(self, t: torch.Tensor) -> torch.Tensor:
        """Instant index (N,) of each normalised time (the nearest of ``times``)."""
        return torch.argmin((t[:, None].float() - self.times[None, :]).abs(), dim=1)

    def forward(self, points_um: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        instant = self.instants(t)
        shift = torch.zeros_like(points_um)
        for k in range(1, len(self.times)):
            at_k = instant == k
            if bool(at_k.any()):
                shift[at_k] = self.motion(points_um[at_k], k - 1)
        return self.scalar(points_um - shift, torch.zeros_like(t)) * (self.level * self.ratios[instant])


def _correlation_peak(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Shift (rows, cols) in px, sub-pixel (1/20 px), with b(r) ≈ a(r − shift), and the normalised correlation
    at the peak (0-1).

    Both images, less their means, are zero-padded to twice their size, so the correlation is linear, not
    circular: a regular grid of beamlets that spans the box (the datasets' 3 × 2 grid, 500 µm apart in a
    1536 µm box) otherwise matches itself shifted by one spacing, wrapped around, better than a radially
    spreading copy of itself unshifted. ``skimage.registration.phase_cross_correlation`` without
    normalisation returns −shift and the translation-invariant error √(1 − r²).
    """
    padded = [np.pad(image - image.mean(), [(0, n) for n in image.shape]) for image in (a, b)]
    shift, error, _ = phase_cross_correlation(*padded, upsample_factor=SUBPIXEL, normalization=None)
    return -float(shift[0]), -float(shift[1]), float(np.sqrt(max(0.0, 1.0 - float(error) ** 2)))


def median_outliers(shifts_px: np.ndarray, valid: np.ndarray, *, threshold: float = 2.0, noise_px: float = 0.1,
                    reach: int = 2) -> np.ndarray:
    """Nodes (bool, n) whose shift fails the normalised median test along the node axis among the ``valid``
    nodes of ``shifts_px`` (n, 2) px, neighbours within ``reach`` nodes: the residual from the neighbours'
    median over their median absolute deviation + ``noise_px`` above ``threshold`` (Westerweel & Scarano 2005,
    *Exp. Fluids* 39). A node with neighbours on one side only (an end of the axis) is compared with the
    linear extrapolation of its two nearest ones, over their difference + ``noise_px``, so that a linear
    profile passes."""
    index = np.flatnonzero(valid)
    out = np.zeros(len(shifts_px), dtype=bool)
    for n in index:
        left = [m for m in index[::-1] if n - reach <= m < n]
        right = [m for m in index if n < m <= n + reach]
        if left and right:
            neighbours = shifts_px[left + right]
            median = np.median(neighbours, axis=0)
            spread = np.median(np.abs(neighbours - median), axis=0)
            residual = np.abs(shifts_px[n] - median) / (spread + noise_px)
        elif len(side := left or right) >= 2:
            a, b = side[0], side[1]  # the nearest, then the next
            step = shifts_px[a] - shifts_px[b]
            residual = np.abs(shifts_px[n] - (shifts_px[a] + step * (n - a) / (a - b))) / (np.abs(step) + noise_px)
        else:
            continue
        out[n] = bool(np.any(residual > threshold))
    return out


def slab_shifts(volume_0: np.ndarray, volume_k: np.ndarray, grid: EvalGrid, nodes_z: int, *,
                min_correlation: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(dx, dy) µm (nodes_z, 2) that carry ``volume_0`` onto ``volume_k`` ([z, y, x] on ``grid``), per z-node,
    and which nodes were replaced (bool, nodes_z).

    The volumes are averaged over z with the node's trilinear hat (the nodes
    span the box, the first and last on its faces), and the two means are
    cross-correlated (FFT, the peak upsampled to 1/20 px). A node is replaced
    when its peak's normalised correlation is below ``min_correlation`` (its
    slab lost its tags, e.g. beamlet ends carried out of it by the flow, so
    the peak is anywhere) or it fails the normalised median test against its
    neighbours; replaced nodes take the linear interpolation of the kept
    ones along z (0 if none is kept). Lateral variation within a slab is left
    to the joint fit.
    """
    if volume_0.shape != grid.shape or volume_k.shape != grid.shape:
        raise ParameterError(f"volumes {volume_0.shape} and {volume_k.shape} are not on the grid {grid.shape}")
    z_lo, z_hi = grid.bounds_um[2]
    nodes = np.linspace(z_lo, z_hi, nodes_z)
    step = (z_hi - z_lo) / (nodes_z - 1)
    z = grid.axis_um("z")
    dx_um, dy_um = grid.spacing_um[:2]
    shifts_px, correlation = np.zeros((nodes_z, 2)), np.zeros(nodes_z)
    for n, node in enumerate(nodes):
        hat = np.clip(1 - np.abs(z - node) / step, 0, None)[:, None, None]
        rows, cols, correlation[n] = _correlation_peak((hat * volume_0).sum(0), (hat * volume_k).sum(0))
        shifts_px[n] = cols, rows
    kept = correlation >= min_correlation
    kept &= ~median_outliers(shifts_px, kept)
    out = np.zeros((nodes_z, 2))
    if kept.any():
        for axis in range(2):
            out[:, axis] = np.interp(nodes, nodes[kept], shifts_px[kept, axis])
    return out * np.array([dx_um, dy_um]), ~kept


@torch.no_grad()
def forward_displacements(motion: MotionGrid, grid: EvalGrid, iterations: int = 30
                          ) -> tuple[np.ndarray, float]:
    """Forward pair displacements (n_instants − 1, nz, ny, nx, 3) µm on ``grid`` and the largest residual (µm).

    For pair i → i + 1 and a voxel centre X at t_i: its t₀ position is
    x₀ = X − d_i(X) (d₀ = 0); its t_{i+1} position y solves
    y − d_{i+1}(y) = x₀, found by the fixed-point iteration y ← x₀ + d_{i+1}(y)
    from y = x₀ + d_{i+1}(x₀) (a contraction while |∇d| < 1); the
    displacement is y − X. The residual is max |y − d_{i+1}(y) − x₀|, µm.
    """
    if iterations < 1:
        raise ParameterError(f"the inversion needs ≥ 1 iteration, not {iterations}")
    device = motion.control.device
    points = torch.from_numpy(grid.points_um().reshape(-1, 3)).float().to(device)
    out = np.zeros((motion.control.shape[0], *grid.shape, 3), dtype=np.float32)
    residual = 0.0
    for pair in range(motion.control.shape[0]):
        start = points - motion(points, pair - 1) if pair > 0 else points
        y = start + motion(start, pair)
        for _ in range(iterations):
            y = start + motion(y, pair)
        residual = max(residual, float((y - motion(y, pair) - start).abs().max()))
        out[pair] = (y - points).reshape(*grid.shape, 3).cpu().numpy()
    return out, residual
