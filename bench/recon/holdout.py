"""Choices without the truth: held-out pixels pick the iteration count and the weights of a method.

The rule (cross-validation on pixels; Morozov's discrepancy
principle needs the noise level, this does not):

1. :func:`holdout_mask` holds out a random ``fraction`` of every view's
   pixels (the same fraction per view, so no view loses more than another).
2. The method fits the kept pixels only: weight 0 on the held-out pixels in
   its data term (``~mask`` as the weights of
   :class:`bench.recon.operator.FIMicOperator`).
3. After every iteration it predicts the held-out pixels from its iterate,
   A·x, and :func:`heldout_error` compares them with the measured ones:
   ‖(b − A·x)_held‖ / ‖b_held‖, dimensionless (1 for x = 0).
4. :class:`EarlyStopping` keeps the iteration with the lowest error; the
   method returns that iterate, and stops once ``patience`` iterations
   brought no improvement. A weight (TV's λ) is chosen the same way: the
   value whose best iterate has the lowest held-out error.

Noise in the held-out pixels is independent of the fit, so the error falls
while the iterates gain structure and rises once they fit the noise of the
kept pixels. Nothing here sees the truth; the same mask and rule serve any
method that can predict pixels (SART, MART, RLD, a neural field).

The held-out error holds the noise of the held-out pixels, which no
prediction removes: E² ≈ ν² + R², R the error against the noise-free image.
:func:`heldout_noise_floor` estimates ν from the images alone, so that a
method may apply its tolerance to R = :func:`above_noise` (E, ν): strict
where noise dominates E (few photons), lenient where it does not. An
option, off by default: measured on CGLS, no tolerance served both `lab`
and 30 photons with a margin (docs/decisions.md, "Nor does a tolerance on
the error above the noise floor").
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import convolve, uniform_filter
from scipy.optimize import nnls

from bench.core.errors import ParameterError

# A 3 × 3 filter that cancels a locally linear image and passes white noise with gain ‖·‖ = 6 (Immerkær 1996,
# *Comput. Vis. Image Underst.* 64 300).
PIXEL_DIFFERENCE = np.array([[[1, -2, 1], [-2, 4, -2], [1, -2, 1]]], dtype=np.float64)
NOISE_LEVELS = 16  # brightness classes of the noise fit


def holdout_mask(images: np.ndarray, fraction: float = 0.07, seed: int = 0) -> np.ndarray:
    """Boolean mask, True on held-out pixels, of the shape of ``images``.

    ``images`` is the (views, h, w) stack of one instant or (instants, views,
    h, w); exactly round(``fraction``·h·w) pixels of every view (and instant)
    are held out, drawn with ``seed``.
    """
    if images.ndim not in (3, 4):
        raise ParameterError(f"images must be (views, h, w) or (instants, views, h, w), not {images.shape}")
    if not (math.isfinite(fraction) and 0 <= fraction < 1):
        raise ParameterError(f"the held-out fraction must lie in [0, 1), not {fraction}")
    *stacks, h, w = images.shape
    count = round(fraction * h * w)
    rng = np.random.default_rng(seed)
    mask = np.zeros((math.prod(stacks), h * w), dtype=bool)
    for row in mask:
        row[rng.choice(h * w, size=count, replace=False)] = True
    return mask.reshape(images.shape)


def heldout_error(prediction: np.ndarray, images: np.ndarray, mask: np.ndarray) -> float:
    """‖(b − A·x)[mask]‖ / ‖b[mask]‖: the relative error of the predicted held-out pixels (NaN if none)."""
    measured = images[mask].astype(np.float64)
    norm = math.sqrt(np.square(measured).sum())
    if measured.size == 0:
        return math.nan
    diff = math.sqrt(np.square(measured - prediction[mask]).sum())
    return diff / norm if norm > 0 else diff


def noise_variance_model(images: np.ndarray) -> tuple[float, float]:
    """(α, β) of the pixel noise variance α·mean + β (images' units²) of one instant's (views, h, w) stack.

    A Poisson-Gaussian camera model fitted to the images alone (after Foi et al. 2008, *IEEE Trans. Image
    Process.* 17 1737): the pixels are sorted by their local 3 × 3 mean into :data:`NOISE_LEVELS` classes of
    equal count; in each, the noise σ is the median |response| of :data:`PIXEL_DIFFERENCE` / (0.6745 · 6);
    α, β ≥ 0 are the non-negative least-squares line through the classes' (mean, σ²).
    """
    if images.ndim != 3:
        raise ParameterError(f"images must be one instant's (views, h, w) stack, not {images.shape}")
    stack = images.astype(np.float64)
    return _fitted_model(stack, _local_mean(stack))


def _local_mean(stack: np.ndarray) -> np.ndarray:
    """Each pixel's 3 × 3 mean within its view."""
    return uniform_filter(stack, (1, 3, 3), mode="reflect")


def _fitted_model(stack: np.ndarray, local_mean: np.ndarray) -> tuple[float, float]:
    response = convolve(stack, PIXEL_DIFFERENCE, mode="reflect")[:, 1:-1, 1:-1].ravel()
    mean = local_mean[:, 1:-1, 1:-1].ravel()
    classes = np.array_split(np.argsort(mean, kind="stable"), NOISE_LEVELS)
    level = np.array([mean[c].mean() for c in classes])
    variance = np.array([(np.median(np.abs(response[c])) / (0.6745 * 6.0)) ** 2 for c in classes])
    (alpha, beta), _ = nnls(np.stack([np.maximum(level, 0.0), np.ones_like(level)], axis=1), variance)
    return float(alpha), float(beta)


def heldout_noise_floor(images: np.ndarray, mask: np.ndarray) -> float:
    """ν = √(Σ σ²[mask]) / ‖b[mask]‖: the held-out error (:func:`heldout_error`) that the held-out pixels'
    noise alone gives, dimensionless, with σ² from :func:`noise_variance_model` at each pixel's local mean.
    ``images`` and ``mask`` are one instant's (views, h, w); NaN without held-out pixels."""
    if mask.shape != images.shape:
        raise ParameterError(f"mask {mask.shape} and images {images.shape} differ in shape")
    if images.ndim != 3:
        raise ParameterError(f"images must be one instant's (views, h, w) stack, not {images.shape}")
    stack = images.astype(np.float64)
    measured = stack[mask]
    norm = math.sqrt(np.square(measured).sum())
    if measured.size == 0 or norm == 0:
        return math.nan
    local_mean = _local_mean(stack)
    alpha, beta = _fitted_model(stack, local_mean)
    return math.sqrt(float(np.sum(alpha * np.maximum(local_mean[mask], 0.0) + beta))) / norm


def above_noise(error: float, noise_floor: float) -> float:
    """R = √(max(E² − ν², 0)): the part of a held-out error ``error`` above the noise floor ν."""
    return math.sqrt(max(error * error - noise_floor * noise_floor, 0.0))


class EarlyStopping:
    """Keeps the iteration of the lowest held-out error; stops after ``patience`` iterations without a new one.

    Feed it ``update(iteration, error)`` after every iteration; it returns
    True when that iteration is the new best (the caller then keeps a copy
    of the volume). NaN errors never improve. With a ``tolerance`` > 0 the
    best is the latest iteration whose error lies within ``tolerance``
    (relative) of the lowest: iterates the held-out pixels cannot tell apart
    from the best, of which the later one is the sharper (``best_error``
    stays the lowest error).
    """

    def __init__(self, patience: int = 5, min_delta: float = 0.0, tolerance: float = 0.0) -> None:
        if patience < 1:
            raise ParameterError(f"patience must be ≥ 1 iterations, not {patience}")
        if not (math.isfinite(min_delta) and min_delta >= 0):
            raise ParameterError(f"min_delta must be a finite number ≥ 0, not {min_delta}")
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ParameterError(f"tolerance must be a finite fraction ≥ 0, not {tolerance}")
        self.patience = patience
        self.min_delta = min_delta
        self.tolerance = tolerance
        self.best_iteration: int | None = None
        self.best_error = math.inf
        self.last_iteration: int | None = None

    def update(self, iteration: int, error: float) -> bool:
        """Record the held-out error of ``iteration``; True if it is the best so far."""
        self.last_iteration = iteration
        if error < self.best_error - self.min_delta:
            self.best_iteration, self.best_error = iteration, float(error)
            return True
        if self.tolerance > 0 and error <= self.best_error * (1 + self.tolerance):
            self.best_iteration = iteration
            return True
        return False

    @property
    def should_stop(self) -> bool:
        """True once ``patience`` iterations have passed since the best one."""
        if self.last_iteration is None:
            return False
        since = self.last_iteration - (self.best_iteration if self.best_iteration is not None else -1)
        return since >= self.patience
