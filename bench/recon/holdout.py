"""Choices without the truth: held-out pixels pick the iteration count and the weights of a method.

The rule (cross-validation on pixels; e.g. Bakushinskii's discrepancy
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
"""

from __future__ import annotations

import math

import numpy as np

from bench.core.errors import ParameterError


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
