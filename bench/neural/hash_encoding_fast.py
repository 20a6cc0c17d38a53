"""Compiled CPU kernels (numba) of the multiresolution hash encoding.

Same arithmetic as :func:`bench.neural.hash_encoding.encode_reference`
(float32 cell coordinates, uint32 hash emulated in int64), wrapped in a
:class:`torch.autograd.Function`. The forward pass and the table gradient run
in parallel over levels: each level owns its own output columns and table
rows, so the scatter-add is race-free and deterministic (same gradients run
after run, which exact checkpoint resume needs), and a thread works on one
level's table at a time, which stays in cache (interleaving all levels per
point was 2× slower). The point gradient runs level by level, in parallel
over points. numba caches the compiled kernels in ``__pycache__`` (ignored by
git); the first call on a fresh machine compiles them (seconds).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from bench.neural.hash_grid import PRIMES, UINT32_MASK, HashGridLayout

try:
    import numba
    from numba import njit, prange
except ImportError:  # numba is a dependency; without it the reference is used
    numba = None


if numba is not None:

    @njit(inline="always")
    def _cell(x, n):
        """Cell index (clamped to 0..n − 1) and fractional position of one coordinate."""
        s = np.float32(x) * np.float32(n)
        c = np.floor(s)
        if c < 0:
            c = np.float32(0)
        elif c > n - 1:
            c = np.float32(n - 1)
        return np.int64(c), np.float32(s - c)

    @njit(inline="always")
    def _axis_keys(i, dense, prime, stride):
        """Per-axis index terms of the cell's two vertex planes i and i + 1.

        Dense levels sum ``i·stride`` over the axes; hashed levels XOR
        ``(i·π) mod 2³²`` and keep the low bits (T is a power of two).
        """
        if dense:
            return i * stride, (i + 1) * stride
        return (i * prime) & UINT32_MASK, ((i + 1) * prime) & UINT32_MASK

    @njit(inline="always")
    def _row(kx, ky, kz, dense, offset, mask):
        """Table row of one vertex from its per-axis terms: sum (dense) or XOR mod T (hashed)."""
        if dense:
            return offset + kx + ky + kz
        return offset + ((kx ^ ky ^ kz) & mask)

    @njit
    def _cell_corners(points, p, n, dense, offset, mask):
        """Table rows and trilinear weights of the 8 corners of point p's cell (bit 0: x, 1: y, 2: z).

        Also returns the fractional position (fx, fy, fz). Written out corner
        by corner: as tuples the rows and weights stay in registers and the 8
        loads issue together (2× faster than a loop over corners, measured).
        """
        ix, fx = _cell(points[p, 0], n)
        iy, fy = _cell(points[p, 1], n)
        iz, fz = _cell(points[p, 2], n)
        side = n + 1
        x0, x1 = _axis_keys(ix, dense, PRIMES[0], 1)
        y0, y1 = _axis_keys(iy, dense, PRIMES[1], side)
        z0, z1 = _axis_keys(iz, dense, PRIMES[2], side * side)
        rows = (_row(x0, y0, z0, dense, offset, mask), _row(x1, y0, z0, dense, offset, mask),
                _row(x0, y1, z0, dense, offset, mask), _row(x1, y1, z0, dense, offset, mask),
                _row(x0, y0, z1, dense, offset, mask), _row(x1, y0, z1, dense, offset, mask),
                _row(x0, y1, z1, dense, offset, mask), _row(x1, y1, z1, dense, offset, mask))
        one = np.float32(1)
        gx, gy, gz = one - fx, one - fy, one - fz
        w00, w10, w01, w11 = gx * gy, fx * gy, gx * fy, fx * fy
        weights = (w00 * gz, w10 * gz, w01 * gz, w11 * gz, w00 * fz, w10 * fz, w01 * fz, w11 * fz)
        return rows, weights, fx, fy, fz

    # Reassociation lets LLVM overlap the 8 gathers; no finite-math assumption, so NaN still propagates.
    FAST_MATH = {"reassoc", "contract", "nsz", "arcp"}

    @njit(parallel=True, fastmath=FAST_MATH, cache=True)
    def _forward(points, table, resolutions, dense, offsets, table_size, out):
        n_features = table.shape[1]
        mask = table_size - 1
        for level in prange(resolutions.shape[0]):
            n, d, offset, base = resolutions[level], dense[level], offsets[level], level * n_features
            for p in range(points.shape[0]):
                r, w, _, _, _ = _cell_corners(points, p, n, d, offset, mask)
                for f in range(n_features):
                    out[p, base + f] = (w[0] * table[r[0], f] + w[1] * table[r[1], f] + w[2] * table[r[2], f]
                                        + w[3] * table[r[3], f] + w[4] * table[r[4], f] + w[5] * table[r[5], f]
                                        + w[6] * table[r[6], f] + w[7] * table[r[7], f])

    @njit(parallel=True, fastmath=FAST_MATH, cache=True)
    def _backward_table(points, grad_out, resolutions, dense, offsets, table_size, grad_table):
        n_features = grad_table.shape[1]
        mask = table_size - 1
        for level in prange(resolutions.shape[0]):
            n, d, offset, base = resolutions[level], dense[level], offsets[level], level * n_features
            for p in range(points.shape[0]):
                r, w, _, _, _ = _cell_corners(points, p, n, d, offset, mask)
                for f in range(n_features):
                    g = grad_out[p, base + f]
                    grad_table[r[0], f] += w[0] * g
                    grad_table[r[1], f] += w[1] * g
                    grad_table[r[2], f] += w[2] * g
                    grad_table[r[3], f] += w[3] * g
                    grad_table[r[4], f] += w[4] * g
                    grad_table[r[5], f] += w[5] * g
                    grad_table[r[6], f] += w[6] * g
                    grad_table[r[7], f] += w[7] * g

    @njit(parallel=True, fastmath=FAST_MATH, cache=True)
    def _backward_points(points, table, grad_out, resolutions, dense, offsets, table_size, grad_points):
        n_features = table.shape[1]
        mask = table_size - 1
        one = np.float32(1)
        grad_points[:] = 0
        for level in range(resolutions.shape[0]):
            n, d, offset, base = resolutions[level], dense[level], offsets[level], level * n_features
            scale = np.float32(n)
            for p in prange(points.shape[0]):
                r, _, fx, fy, fz = _cell_corners(points, p, n, d, offset, mask)
                # ∂w/∂x = ±N·w_y·w_z (+ for the upper x plane, corner bit 0 set), likewise for y and z.
                for c in range(8):
                    dot = np.float32(0)
                    for f in range(n_features):
                        dot += grad_out[p, base + f] * table[r[c], f]
                    wx = fx if c & 1 else one - fx
                    wy = fy if c & 2 else one - fy
                    wz = fz if c & 4 else one - fz
                    sx = scale if c & 1 else -scale
                    sy = scale if c & 2 else -scale
                    sz = scale if c & 4 else -scale
                    grad_points[p, 0] += dot * sx * wy * wz
                    grad_points[p, 1] += dot * wx * sy * wz
                    grad_points[p, 2] += dot * wx * wy * sz


def _layout_arrays(layout: HashGridLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    return (
        np.asarray(layout.resolutions, dtype=np.int64),
        np.asarray(layout.dense, dtype=np.bool_),
        np.asarray(layout.offsets, dtype=np.int64),
        layout.table_size,
    )


class _HashEncodeFast(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points: torch.Tensor, table: torch.Tensor, layout: HashGridLayout) -> torch.Tensor:
        points_c = points.detach().contiguous()
        table_c = table.detach().contiguous()
        out = torch.empty(points.shape[0], layout.n_output_dims, dtype=torch.float32)
        _forward(points_c.numpy(), table_c.numpy(), *_layout_arrays(layout), out.numpy())
        ctx.save_for_backward(points_c, table_c)
        ctx.layout = layout
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        points, table = ctx.saved_tensors
        layout = ctx.layout
        arrays = _layout_arrays(layout)
        grad = grad_out.detach().contiguous().to(torch.float32).numpy()
        grad_points = grad_table = None
        if ctx.needs_input_grad[1]:
            grad_table = torch.zeros_like(table)
            _backward_table(points.numpy(), grad, *arrays, grad_table.numpy())
        if ctx.needs_input_grad[0]:
            grad_points = torch.empty_like(points)
            _backward_points(points.numpy(), table.numpy(), grad, *arrays, grad_points.numpy())
        return grad_points, grad_table, None


def encode_fast(points: torch.Tensor, table: torch.Tensor, layout: HashGridLayout) -> torch.Tensor:
    """Hash-grid features (N, L·F) of CPU float32 ``points`` (N, 3) in [0, 1]³."""
    if points.device.type != "cpu" or table.device.type != "cpu":
        raise RuntimeError("the fast hash encoding runs on the CPU; use the reference or tcnn on cuda")
    return _HashEncodeFast.apply(points.to(torch.float32), table, layout)


@functools.cache
def fast_available() -> bool:
    """Whether the kernels compile and run here (compiles them once per process)."""
    if numba is None:
        return False
    try:
        layout = HashGridLayout(levels=2, features=2, log2_table_size=4, coarse_resolution=1, fine_resolution=4)
        points = np.full((1, 3), 0.5, dtype=np.float32)
        table = np.zeros((layout.n_rows, 2), dtype=np.float32)
        out = np.zeros((1, 4), dtype=np.float32)
        arrays = _layout_arrays(layout)
        _forward(points, table, *arrays, out)
        _backward_table(points, out, *arrays, table)
        _backward_points(points, table, out, *arrays, np.zeros_like(points))
    except Exception:  # any compilation or runtime failure: fall back to the reference
        return False
    return True
