"""Intensity normalisation of a reconstruction and its ground truth before comparison.

A reconstruction's intensity scale is arbitrary (MART, SART, RLD and neural
fields all converge to different gains and offsets), so every metric first
maps both volumes onto a common scale. The step is selectable per metric
(its ``normalisation`` parameter) and recorded in each result row:

``"percentile"`` (default)
    Each volume clipped to its own 10th–99.99th percentile and scaled to
    [0, 1], as for the thesis figures (§4.3, Fig. 4.13).
``"minmax"``
    Each volume scaled from its own minimum and maximum to [0, 1].
``"lsq_gain"``
    The reconstruction multiplied by the least-squares gain
    g = ⟨v, t⟩ / ⟨v, v⟩ onto the truth, then both mapped with the truth's
    minimum and maximum (no clipping: errors outside [0, 1] stay visible).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from bench.core.errors import ParameterError
from bench.core.plugins import Metric

# Thesis §4.3: "normalized by percentile clipping between the 10th and 99.99th intensity percentiles".
PERCENTILES = (10.0, 99.99)


def _scale(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(values − lo) / (hi − lo) in float32; all zeros when the range is empty."""
    span = hi - lo
    if not np.isfinite(span) or span <= 0:
        return np.zeros(values.shape, dtype=np.float32)
    return ((values - lo) / span).astype(np.float32)


def _percentile(volume: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(volume, PERCENTILES)
    return _scale(np.clip(volume, lo, hi), float(lo), float(hi))


def _minmax(volume: np.ndarray) -> np.ndarray:
    return _scale(volume, float(volume.min()), float(volume.max()))


def least_squares_gain(volume: np.ndarray, truth: np.ndarray) -> float:
    """Gain g minimising ‖g·volume − truth‖²: ⟨v, t⟩ / ⟨v, v⟩ (0 for an all-zero volume)."""
    v = volume.astype(np.float64).ravel()
    t = truth.astype(np.float64).ravel()
    power = float(v @ v)
    return float(v @ t) / power if power > 0 else 0.0


def _independent(method: Callable[[np.ndarray], np.ndarray]) -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    return lambda volume, truth: (method(volume), method(truth))


def _lsq_gain(volume: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = float(truth.min()), float(truth.max())
    gain = least_squares_gain(volume, truth)
    return _scale(gain * volume.astype(np.float64), lo, hi), _scale(truth, lo, hi)


NORMALISATIONS: dict[str, Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]] = {
    "percentile": _independent(_percentile),
    "minmax": _independent(_minmax),
    "lsq_gain": _lsq_gain,
}


def check_normalisation(method: str) -> str:
    """``method`` if it names a normalisation, else a :class:`ParameterError` listing them."""
    if method not in NORMALISATIONS:
        raise ParameterError(
            f"unknown normalisation {method!r}; choose one of {', '.join(NORMALISATIONS)}"
        )
    return method


def normalise_pair(volume: np.ndarray, truth: np.ndarray, method: str = "percentile") -> tuple[np.ndarray, np.ndarray]:
    """Map a reconstructed ``volume`` and its ``truth`` onto a common [0, 1] scale.

    Parameters
    ----------
    volume, truth : ndarray
        Arrays of the same shape (volumes are [z, y, x]); any intensity unit.
    method : {"percentile", "minmax", "lsq_gain"}
        See the module docstring.

    Returns
    -------
    v, t : ndarray of float32
        The normalised reconstruction and truth, same shape as the inputs.
    """
    check_normalisation(method)
    if volume.shape != truth.shape:
        raise ParameterError(f"cannot compare a volume of shape {volume.shape} with a truth of shape {truth.shape}")
    return NORMALISATIONS[method](np.asarray(volume), np.asarray(truth))


@dataclass(frozen=True)
class NormalisationParams:
    """Parameters shared by the metrics of normalised volumes; metric ``Params`` extend it."""

    normalisation: str = "percentile"
    """Intensity normalisation before comparison: percentile, minmax or lsq_gain (bench.scoring.normalise)."""

    def __post_init__(self) -> None:
        check_normalisation(self.normalisation)


class NormalisedMetric(Metric):
    """Base of the metrics that compare ``normalise_pair(volume, truth, params.normalisation)``.

    Subclasses declare a ``Params`` dataclass extending
    :class:`NormalisationParams` and implement :meth:`compare` on the
    normalised pair (computed once per scoring and shared between metrics).
    """

    Params = NormalisationParams

    def compute(self, volume: np.ndarray, scoring: Any, instant: int) -> dict[str, float]:
        v, t = scoring.normalised(instant, self.params.normalisation)
        return self.compare(v, t, scoring, instant)

    def compare(self, v: np.ndarray, t: np.ndarray, scoring: Any, instant: int) -> dict[str, float]:
        """Metric values of the normalised reconstruction ``v`` against the normalised truth ``t``."""
        raise NotImplementedError
