"""Shift-and-add projector of the FIMic: the system matrix of the classical methods.

With a lateral voxel pitch equal to the object-space pixel size s = 1/k
(``geometry.um_per_px``), the affine orthographic model of every view
(thesis Eq. 2.1, :mod:`bench.core.geometry`)::

    u = k·(x + a_x·z) + b_x − o_u,    v = k·(y + a_y·z) + b_y − o_v

maps voxel (i, j) of slice z to the elemental-image (EI) position
(i + c_u(z), j + c_v(z)): each slice is only translated, by k·a·z plus a
constant offset. A voxel spreads over the 4 pixels around that position with
bilinear weights (1 − f)·(1 − g), f·(1 − g), (1 − f)·g, f·g ≥ 0, which sum
to 1 per voxel and view (less where the footprint leaves the EI). An image
pixel is the sum of its weighted voxels over all slices (no Δz factor: the
intensity scale of the reconstruction is the one of the images).

The forward and adjoint are gathers compiled with numba, so no two threads
write the same element: a forward task owns a block of image rows of every
view and reads each slice once for all views; an adjoint task owns a tile of
slices × volume rows, whose image rows stay in cache. Each output row takes
its 4 taps in one pass (4 multiply-adds per pixel, the bound of this
operator on a CPU; 2 × 318 M at 256³ and 19 views). The adjoint uses the same
weights, so it is the exact transpose. An optional Gaussian point-spread function (σ in EI px) blurs the
projections; it is symmetric (zero padding), so its adjoint is itself. A
depth-dependent PSF, σ per view and slice (:func:`bench.core.optics.psf_sigma_px`),
is applied in bands of slices whose σ varies by less than ``PSF_BAND_PX``:
each band is projected, blurred with each view's mean σ over the band (one
σ for all views when theirs differ by less than ``PSF_BAND_PX``) and summed
(the adjoint blurs, then back-projects each band).

References
----------
docs/architecture.md §4; thesis Eq. 2.1.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np
import scipy.sparse
import torch
from numba import njit, prange, uint64
from scipy.ndimage import gaussian_filter, gaussian_filter1d

from bench.core.errors import BenchError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import DEFAULT_BOUNDS_UM, EvalGrid
from bench.core.resources import choose_threading_layer

choose_threading_layer()  # before the first parallel kernel of the process

# A shift this close to an integer (px) is that integer: exact shifts stay 1-tap.
_SNAP_PX = 1e-9
# Image rows of every view per forward task: 19 views × 16 rows of a 256 px EI is 311 KiB, held in L2
# while every slice adds to it.
_ROW_BLOCK = 16
# Volume slices per adjoint task (× _ROW_BLOCK rows): the image rows they read overlap, so stay in cache.
_SLICE_BLOCK = 8
# Largest spread of a depth-dependent PSF's σ (px) within one band of slices blurred alike.
PSF_BAND_PX = 0.2
# Multiply-adds may fuse (one rounding): the forward and the adjoint use the same weights either way.
_FASTMATH = {"contract"}


@njit(inline="always", fastmath=_FASTMATH, cache=True)
def _bilinear_row(dst, d0, count, src, a0, b0, s, n, pa0, pa1, pb0, pb1):  # pragma: no cover - compiled
    """dst[d0 + u] += pa0·A[u+s] + pa1·A[u+s+1] + pb0·B[u+s] + pb1·B[u+s+1] for 0 ≤ u < count.

    A = src[a0 : a0 + n] and B = src[b0 : b0 + n] are two rows (zero outside
    0 … n − 1). The interior runs on unsigned indices, which spares numba's
    negative-index wraparound and lets LLVM vectorise the loop; the two edge
    pixels, where one tap falls off the row, follow.
    """
    lo = max(0, -s)
    hi = min(count, n - 1 - s)
    if hi > lo:
        d = uint64(d0 + lo)
        ia = uint64(a0 + lo + s)
        ib = uint64(b0 + lo + s)
        ia1 = ia + uint64(1)
        ib1 = ib + uint64(1)
        for t in range(uint64(hi - lo)):
            dst[d + t] += pa0 * src[ia + t] + pa1 * src[ia1 + t] + pb0 * src[ib + t] + pb1 * src[ib1 + t]
    u = -s - 1
    if 0 <= u < count:
        dst[d0 + u] += pa1 * src[a0] + pb1 * src[b0]
    u = n - 1 - s
    if 0 <= u < count:
        dst[d0 + u] += pa0 * src[a0 + n - 1] + pb0 * src[b0 + n - 1]


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _forward_kernel(volume, iu, wu0, wu1, iv, wv0, wv1, out):  # pragma: no cover - compiled
    """out[n, v, u] = Σ_k Σ_taps w · volume[k, v − iv − ty, u − iu − tx].

    Parallel over blocks of ``_ROW_BLOCK`` image rows of all views (each task
    owns its rows of every view). A task reads slice k once for all views:
    the views' windows of that slice overlap and stay in cache, while the
    block's rows of every view stay in L2 over all slices.
    """
    n_views, h, w = out.shape
    nz, ny, nx = volume.shape
    vol = volume.reshape(-1)
    img = out.reshape(-1)
    zero = out.dtype.type(0)
    n_blocks = (h + _ROW_BLOCK - 1) // _ROW_BLOCK
    for p in prange(n_blocks):
        v0 = p * _ROW_BLOCK
        v1 = min(h, v0 + _ROW_BLOCK)
        for n in range(n_views):
            img[(n * h + v0) * w : (n * h + v1) * w] = 0
        for k in range(nz):
            for n in range(n_views):
                ju, jv = iu[n, k], iv[n, k]
                for v in range(max(v0, jv), min(v1, ny + jv + 1)):
                    j = k * ny + v - jv  # tap ty = 0 reads row j, ty = 1 row j − 1
                    if v - jv == ny:
                        ra, rb, wa, wb = j - 1, j - 1, wv1[n, k], zero
                    elif v == jv:
                        ra, rb, wa, wb = j, j, zero, wv0[n, k]
                    else:
                        ra, rb, wa, wb = j - 1, j, wv1[n, k], wv0[n, k]
                    _bilinear_row(img, (n * h + v) * w, w, vol, ra * nx, rb * nx, -ju - 1, nx,
                                  wa * wu1[n, k], wa * wu0[n, k], wb * wu1[n, k], wb * wu0[n, k])


@njit(inline="always", fastmath=_FASTMATH, cache=True)
def _back_project_row(dst, d0, img, h, w, nx, j, k, iu, wu0, wu1, iv, wv0, wv1):  # pragma: no cover - compiled
    """dst[d0 : d0 + nx] += row j of slice k of Aᵀy, over every view of ``img`` (the flat images, h × w each)."""
    zero = dst.dtype.type(0)
    for n in range(iu.shape[0]):
        v = j + iv[n, k]  # tap ty = 0 reads image row v, ty = 1 row v + 1
        if v < -1 or v >= h:
            continue
        r = n * h + v
        if v == -1:  # a tap that falls off the image gets weight 0 on a row that exists
            ra, rb, wa, wb = r + 1, r + 1, zero, wv1[n, k]
        elif v == h - 1:
            ra, rb, wa, wb = r, r, wv0[n, k], zero
        else:
            ra, rb, wa, wb = r, r + 1, wv0[n, k], wv1[n, k]
        _bilinear_row(dst, d0, nx, img, ra * w, rb * w, iu[n, k], w,
                      wa * wu0[n, k], wa * wu1[n, k], wb * wu0[n, k], wb * wu1[n, k])


@njit(inline="always", cache=True)
def _tile(p, nz, ny):  # pragma: no cover - compiled
    """Slices k0 … k1 − 1 and rows j0 … j1 − 1 of adjoint tile p (``_SLICE_BLOCK`` × ``_ROW_BLOCK``)."""
    j_blocks = (ny + _ROW_BLOCK - 1) // _ROW_BLOCK
    kb = p // j_blocks
    k0, j0 = kb * _SLICE_BLOCK, (p - kb * j_blocks) * _ROW_BLOCK
    return k0, min(nz, k0 + _SLICE_BLOCK), j0, min(ny, j0 + _ROW_BLOCK)


@njit(inline="always", cache=True)
def _tile_count(nz, ny):  # pragma: no cover - compiled
    return ((nz + _SLICE_BLOCK - 1) // _SLICE_BLOCK) * ((ny + _ROW_BLOCK - 1) // _ROW_BLOCK)


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _adjoint_kernel(images, iu, wu0, wu1, iv, wv0, wv1, out):  # pragma: no cover - compiled
    """out[k, j, i] = Σ_n Σ_taps w · images[n, j + iv + ty, i + iu + tx].

    Parallel over tiles of ``_SLICE_BLOCK`` slices × ``_ROW_BLOCK`` rows (each
    task owns its rows); the image rows a tile reads shift by a fraction of a
    pixel per slice, so they stay in cache for all its rows.
    """
    _, h, w = images.shape
    nz, ny, nx = out.shape
    img = images.reshape(-1)
    vol = out.reshape(-1)
    for p in prange(_tile_count(nz, ny)):
        k0, k1, j0, j1 = _tile(p, nz, ny)
        for k in range(k0, k1):
            for j in range(j0, j1):
                d0 = (k * ny + j) * nx
                vol[d0 : d0 + nx] = 0
                _back_project_row(vol, d0, img, h, w, nx, j, k, iu, wu0, wu1, iv, wv0, wv1)


@njit(parallel=True, fastmath=_FASTMATH, cache=True)
def _adjoint_step_kernel(images, iu, wu0, wu1, iv, wv0, wv1, volume, row_scale, col_scale, step):
    """volume[k, j, i] ← max(0, volume + step·row_scale[k, j]·col_scale[k, i]·(Aᵀy)[k, j, i]).

    The tiles of :func:`_adjoint_kernel`; each back-projected row is built in
    a row buffer of the task and applied at once, so the back-projection
    never goes to memory (two passes over the volume fewer than Aᵀy then the
    step).
    """
    _, h, w = images.shape
    nz, ny, nx = volume.shape
    img = images.reshape(-1)
    vol = volume.reshape(-1)
    zero = volume.dtype.type(0)
    for p in prange(_tile_count(nz, ny)):
        k0, k1, j0, j1 = _tile(p, nz, ny)
        row = np.empty(nx, dtype=volume.dtype)
        for k in range(k0, k1):
            for j in range(j0, j1):
                g = step * row_scale[k, j]
                if g == 0:
                    continue
                row[:] = 0
                _back_project_row(row, 0, img, h, w, nx, j, k, iu, wu0, wu1, iv, wv0, wv1)
                d0 = (k * ny + j) * nx
                for i in range(nx):
                    vol[d0 + i] = max(zero, vol[d0 + i] + g * row[i] * col_scale[k, i])


def _float_array(a: np.ndarray) -> np.ndarray:
    """C-contiguous float32 (float64 kept, for gradient checks)."""
    a = np.asarray(a)
    return np.ascontiguousarray(a, dtype=np.float64 if a.dtype == np.float64 else np.float32)


def _split_shift(shift_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer part and fractional part f ∈ [0, 1) of shifts (px)."""
    snapped = np.where(np.abs(shift_px - np.round(shift_px)) < _SNAP_PX, np.round(shift_px), shift_px)
    whole = np.floor(snapped)
    return whole.astype(np.int64), snapped - whole


def recon_grid(geometry: FIMicGeometry, nz: int, bounds_um=DEFAULT_BOUNDS_UM) -> EvalGrid:
    """Voxel grid of the projector: lateral pitch ``geometry.um_per_px``, ``nz`` slices.

    Laterally the grid holds the fewest voxels of that pitch that cover
    ``bounds_um`` (centred on the box); along z it spans the box in ``nz``
    slices of pitch (z1 − z0)/nz.
    """
    if isinstance(nz, bool) or not isinstance(nz, (int, np.integer)) or nz < 1:
        raise ParameterError(f"the reconstruction needs nz ≥ 1 slices (an integer), not {nz!r}")
    s = geometry.um_per_px
    lateral = []
    for lo, hi in bounds_um[:2]:
        n = max(1, math.ceil((hi - lo) / s - 1e-6))
        centre = (lo + hi) / 2
        lateral.append(((centre - n * s / 2, centre + n * s / 2), n))
    (bx, nx), (by, ny) = lateral
    return EvalGrid(shape=(int(nz), ny, nx), bounds_um=(bx, by, tuple(bounds_um[2])))


class ShiftAddProjector:
    """Linear map A from a volume (nz, ny, nx) to the EIs (n_views, h, w) of a FIMic.

    Parameters
    ----------
    geometry
        Calibration (binned or not); ``geometry.used_views`` gives the views
        and their order, ``geometry.ei_size_px`` the EI size h = w.
    nz
        Number of reconstruction slices along z.
    bounds_um
        Measurement box ((x0, x1), (y0, y1), (z0, z1)) in µm.
    psf_sigma_px
        Standard deviation of an optional Gaussian blur of the projections,
        in EI pixels (0: none): one number, or an array (n_views, nz) of σ
        per view and slice (a depth-dependent PSF).
    """

    def __init__(
        self,
        geometry: FIMicGeometry,
        nz: int,
        *,
        bounds_um=DEFAULT_BOUNDS_UM,
        psf_sigma_px: float | np.ndarray = 0.0,
    ) -> None:
        self.geometry = geometry
        self.grid = recon_grid(geometry, nz, bounds_um)
        self.psf_sigma_px = psf_sigma_px if np.ndim(psf_sigma_px) else float(psf_sigma_px)
        self._bands = _psf_bands(psf_sigma_px, len(geometry.used_views), self.grid.shape[0])
        self.views = geometry.used_views
        h = w = geometry.ei_size_px
        self.image_shape = (len(self.views), h, w)
        self.shape = self.grid.shape
        x0, y0 = self.grid.axis_um("x")[0], self.grid.axis_um("y")[0]
        z = self.grid.axis_um("z")
        corner = np.stack([np.full_like(z, x0), np.full_like(z, y0), z], axis=-1)
        cu, cv = zip(*(geometry.project_ei(corner, view) for view in self.views))
        # EI position (px) of voxel (i, j) of slice k in view n: (i + cu[n, k], j + cv[n, k]).
        self.shift_u_px = np.array(cu)
        self.shift_v_px = np.array(cv)
        self._iu, self._fu = _split_shift(self.shift_u_px)
        self._iv, self._fv = _split_shift(self.shift_v_px)
        self._weights: dict[np.dtype, tuple[np.ndarray, ...]] = {}

    # ------------------------------------------------------------ plumbing
    @property
    def n_views(self) -> int:
        return self.image_shape[0]

    def _taps(self, dtype: np.dtype, index: int | None) -> tuple[np.ndarray, ...]:
        """Kernel arguments (iu, wu0, wu1, iv, wv0, wv1) in ``dtype``, all views or one."""
        dtype = np.dtype(dtype)
        if dtype not in self._weights:
            fu, fv = self._fu.astype(dtype), self._fv.astype(dtype)
            self._weights[dtype] = (self._iu, 1 - fu, fu, self._iv, 1 - fv, fv)
        taps = self._weights[dtype]
        if index is None:
            return taps
        if not 0 <= index < self.n_views:
            raise BenchError(f"view index {index} is out of range 0..{self.n_views - 1}")
        return tuple(np.ascontiguousarray(t[index : index + 1]) for t in taps)

    def _check(self, array: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
        array = _float_array(array)
        if array.shape != shape:
            raise BenchError(f"{what} has shape {array.shape}; this projector expects {shape}")
        return array

    def _blur(self, images: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """One band's PSF: view n of ``images`` (n, h, w) blurred by a Gaussian of σ ``sigma[n]`` (zero padded)."""
        if not sigma.any():
            return images
        if np.all(sigma == sigma[0]):
            return gaussian_filter(images, sigma=(0, sigma[0], sigma[0]), mode="constant", cval=0.0)
        return np.stack([gaussian_filter(image, sigma=s, mode="constant", cval=0.0) for image, s in zip(images, sigma)])

    def _band_taps(self, dtype: np.dtype, index: int | None, k0: int, k1: int) -> tuple[np.ndarray, ...]:
        """Kernel arguments of slices k0 … k1 − 1 (C-contiguous)."""
        return tuple(np.ascontiguousarray(t[:, k0:k1]) for t in self._taps(dtype, index))

    def _project(self, volume: np.ndarray, index: int | None) -> np.ndarray:
        """A·x of all views (index None) or of view ``index`` (1, h, w), band by band."""
        n = self.n_views if index is None else 1
        total = None
        for k0, k1, sigma in self._bands:
            out = np.empty((n, *self.image_shape[1:]), dtype=volume.dtype)
            _forward_kernel(volume[k0:k1], *self._band_taps(volume.dtype, index, k0, k1), out)
            out = self._blur(out, sigma if index is None else sigma[index : index + 1])
            total = out if total is None else total + out
        return total

    def _back_project(self, images: np.ndarray, index: int | None, out: np.ndarray) -> np.ndarray:
        """Aᵀ·y of all views (index None) or of view ``index`` (images (1, h, w)) into ``out``, band by band."""
        for k0, k1, sigma in self._bands:
            blurred = self._blur(images, sigma if index is None else sigma[index : index + 1])
            _adjoint_kernel(blurred, *self._band_taps(images.dtype, index, k0, k1), out[k0:k1])
        return out

    # ------------------------------------------------------------ operator
    def forward(self, volume: np.ndarray) -> np.ndarray:
        """A·x: EIs (n_views, h, w) of a volume (nz, ny, nx), float32."""
        return self._project(self._check(volume, self.shape, "volume"), None)

    def adjoint(self, images: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
        """Aᵀ·y: back-projection of EIs (n_views, h, w) into a volume (nz, ny, nx).

        ``out``, a C-contiguous array of the volume's shape and the images'
        dtype, is overwritten and returned (saves an allocation per call).
        """
        images = self._check(images, self.image_shape, "images")
        return self._back_project(images, None, self._out(out, images.dtype))

    def forward_view(self, volume: np.ndarray, index: int) -> np.ndarray:
        """A_n·x: the EI (h, w) of view ``index`` (position in ``geometry.used_views``)."""
        return self._project(self._check(volume, self.shape, "volume"), index)[0]

    def adjoint_view(self, image: np.ndarray, index: int, *, out: np.ndarray | None = None) -> np.ndarray:
        """A_nᵀ·y: back-projection of the EI (h, w) of view ``index`` into a volume."""
        image = self._check(image, self.image_shape[1:], "image")
        return self._back_project(image[None], index, self._out(out, image.dtype))

    def adjoint_view_step(self, image: np.ndarray, index: int, volume: np.ndarray, row_scale: np.ndarray,
                          col_scale: np.ndarray, step: float) -> np.ndarray:
        """volume ← max(0, volume + step·r·c·A_nᵀ·y) in place and returned, with per-slice factors
        r = ``row_scale`` (nz, ny) and c = ``col_scale`` (nz, nx): SART's step, fused with the
        back-projection of view ``index`` (a zero factor leaves a non-negative voxel as it is)."""
        image = self._check(image, self.image_shape[1:], "image")
        volume = self._out(volume, image.dtype)  # updated in place: C-contiguous, the image's dtype
        nz, ny, nx = self.shape
        if row_scale.shape != (nz, ny) or col_scale.shape != (nz, nx):
            raise BenchError(f"row_scale and col_scale must have shapes {(nz, ny)} and {(nz, nx)}, "
                             f"not {row_scale.shape} and {col_scale.shape}")
        rows, cols = row_scale.astype(image.dtype, copy=False), col_scale.astype(image.dtype, copy=False)
        for k0, k1, sigma in self._bands:
            blurred = self._blur(image[None], sigma[index : index + 1])
            _adjoint_step_kernel(blurred, *self._band_taps(image.dtype, index, k0, k1), volume[k0:k1],
                                 rows[k0:k1], cols[k0:k1], image.dtype.type(step))
        return volume

    def _out(self, out: np.ndarray | None, dtype: np.dtype) -> np.ndarray:
        if out is None:
            return np.empty(self.shape, dtype=dtype)
        if out.shape != self.shape or out.dtype != dtype or not out.flags.c_contiguous:
            raise BenchError(f"out must be a C-contiguous {np.dtype(dtype)} array of shape {self.shape}")
        return out

    # ------------------------------------------------------------ sensitivities
    @cached_property
    def ones_forward(self) -> np.ndarray:
        """A·1 (n_views, h, w): how much unit volume each pixel sees (read-only)."""
        images = self.forward(np.ones(self.shape, dtype=np.float32))
        images.flags.writeable = False
        return images

    @cached_property
    def ones_adjoint(self) -> np.ndarray:
        """Aᵀ·1 (nz, ny, nx): total weight of every voxel over all views (read-only)."""
        volume = self.adjoint(np.ones(self.image_shape, dtype=np.float32))
        volume.flags.writeable = False
        return volume

    def view_ones_forward(self, index: int) -> np.ndarray:
        """A_n·1 (h, w) of view ``index`` (read-only)."""
        return self.ones_forward[index]

    def view_sensitivity(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Factors (r (nz, ny), c (nz, nx)) with A_nᵀ·1 = r[:, :, None]·c[:, None, :].

        The unit image of a view (blurred by the PSF: a separable Gaussian of
        a separable image) is an outer product of two profiles, and so is its
        back-projection in every slice: the per-view sensitivity needs
        O(nz·(nx + ny)) memory instead of a volume.
        """
        iu, wu0, wu1, iv, wv0, wv1 = self._taps(np.float64, index)
        h, w = self.image_shape[1:]
        nz, ny, nx = self.shape
        rows, cols = [], []
        for k0, k1, sigma in self._bands:
            band = slice(k0, k1)
            rows.append(_back_project_profile(_blur_profile(h, sigma[index]), iv[0, band], wv0[0, band],
                                              wv1[0, band], ny))
            cols.append(_back_project_profile(_blur_profile(w, sigma[index]), iu[0, band], wu0[0, band],
                                              wu1[0, band], nx))
        return np.concatenate(rows).astype(np.float32), np.concatenate(cols).astype(np.float32)

    def view_ones_adjoint(self, index: int) -> np.ndarray:
        """A_nᵀ·1 (nz, ny, nx) of view ``index``."""
        r, c = self.view_sensitivity(index)
        return r[:, :, None] * c[:, None, :]

    # ------------------------------------------------------------ other forms
    def system_matrix(self, dtype: np.dtype = np.float32) -> scipy.sparse.csr_matrix:
        """A as a sparse matrix (n_views·h·w, nz·ny·nx) from the same bilinear weights (no PSF)."""
        if any(sigma.any() for *_, sigma in self._bands):
            raise BenchError("system_matrix holds the geometric weights only; build it with psf_sigma_px=0")
        n_views, h, w = self.image_shape
        nz, ny, nx = self.shape
        k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        columns = ((k * ny + j) * nx + i).ravel()
        blocks = []
        iu, wu0, wu1, iv, wv0, wv1 = self._taps(dtype, None)
        for n in range(n_views):
            rows, cols, data = [], [], []
            for ty, wv in enumerate((wv0[n], wv1[n])):
                for tx, wu in enumerate((wu0[n], wu1[n])):
                    v = (j + iv[n][k] + ty).ravel()
                    u = (i + iu[n][k] + tx).ravel()
                    weight = (wv[k] * wu[k]).ravel()
                    keep = (v >= 0) & (v < h) & (u >= 0) & (u < w) & (weight != 0)
                    rows.append(v[keep] * w + u[keep])
                    cols.append(columns[keep])
                    data.append(weight[keep])
            blocks.append(
                scipy.sparse.csr_matrix(
                    (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                    shape=(h * w, nz * ny * nx),
                )
            )
        return scipy.sparse.vstack(blocks, format="csr")

    def project_torch(self, volume: torch.Tensor) -> torch.Tensor:
        """A·x for a torch tensor (nz, ny, nx); gradients flow back through Aᵀ."""
        return _Projection.apply(volume, self)


def _blur_profile(n: int, sigma: float) -> np.ndarray:
    """A unit profile of length n blurred by a Gaussian of σ px (zero padded)."""
    ones = np.ones(n)
    return gaussian_filter1d(ones, sigma, mode="constant", cval=0.0) if sigma > 0 else ones


def _psf_bands(psf_sigma_px: float | np.ndarray, n_views: int, nz: int) -> list[tuple[int, int, np.ndarray]]:
    """Bands (k0, k1, σ per view) of slices whose σ spreads by at most ``PSF_BAND_PX`` in every view.

    A band's σ is each view's mean over its slices, or their common mean when
    the views differ by at most ``PSF_BAND_PX``.
    """
    sigma = np.asarray(psf_sigma_px, dtype=np.float64)
    if sigma.ndim == 0:
        sigma = np.full((n_views, nz), float(sigma))
    if sigma.shape != (n_views, nz) or not (np.isfinite(sigma).all() and (sigma >= 0).all()):
        raise ParameterError(f"psf_sigma_px must be a finite number ≥ 0 px or such an array of shape "
                             f"({n_views} views, {nz} slices), not {psf_sigma_px!r}")
    bands, k0 = [], 0
    for k in range(1, nz + 1):
        if k == nz or np.ptp(sigma[:, k0 : k + 1], axis=1).max() > PSF_BAND_PX:
            band = sigma[:, k0:k].mean(axis=1)
            if np.ptp(band) <= PSF_BAND_PX:  # views alike within the tolerance: one σ, one blur call
                band = np.full(n_views, band.mean())
            bands.append((k0, k, band))
            k0 = k
    return bands


def _back_project_profile(profile: np.ndarray, shift: np.ndarray, w0: np.ndarray, w1: np.ndarray, n: int) -> np.ndarray:
    """out[k, j] = w0[k]·profile[j + shift[k]] + w1[k]·profile[j + shift[k] + 1] (zero outside)."""
    padded = np.concatenate([profile, [0.0]])
    out = np.zeros((len(shift), n))
    for tap, weight in enumerate((w0, w1)):
        index = np.arange(n)[None, :] + shift[:, None] + tap
        inside = (index >= 0) & (index < len(profile))
        out += weight[:, None] * padded[np.where(inside, index, -1)]
    return out


class _Projection(torch.autograd.Function):
    """Autograd wrapper: forward A·x, backward Aᵀ·grad (CPU numpy kernels, any torch device)."""

    @staticmethod
    def forward(ctx, volume: torch.Tensor, projector: ShiftAddProjector) -> torch.Tensor:
        ctx.projector = projector
        images = projector.forward(volume.detach().cpu().numpy())
        return torch.from_numpy(images).to(volume.device)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        volume = ctx.projector.adjoint(grad.detach().cpu().numpy())
        return torch.from_numpy(volume).to(grad.device), None
