"""Repetitions summarised: the median with a 95 % bootstrap interval, the probability of improvement, ties.

* :func:`median_interval`: the median of a column's repetitions and its 95 % percentile bootstrap interval
  (``scipy.stats.bootstrap``), none below :data:`MIN_INTERVAL` finite values; identical values give the
  interval [v, v] without resampling.
* :func:`probability_of_improvement`: P(A better than B) over every pair of A's and B's repetitions, ties
  counted ½ (the Mann–Whitney U over n·m, as rliable's probability of improvement, Agarwal et al. 2021).
* :func:`tied`: a rank is significant only when P(improvement) ≥ :data:`MEANINGFUL` (Bouthillier et al. 2021's
  threshold of a meaningful improvement) and the two 95 % intervals are disjoint; otherwise the two methods
  tie. docs/decisions.md ("Repetitions and intervals") says why percentile and this rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
MIN_INTERVAL = 3  # finite repetitions below which no interval is given
MEANINGFUL = 0.75  # P(improvement) of a significant rank
RESAMPLES = 9999
SEED = 0  # of the resampling: the same repetitions give the same interval


@dataclass(frozen=True)
class Interval:
    """The median of ``n`` finite repetitions and its 95 % bootstrap interval (NaN bounds below
    :data:`MIN_INTERVAL`; everything NaN without a finite value)."""

    median: float
    low: float
    high: float
    n: int

    @property
    def known(self) -> bool:
        return math.isfinite(self.low) and math.isfinite(self.high)

    def overlaps(self, other: "Interval") -> bool:
        """Whether the two intervals share a value (True when either is unknown: nothing tells them apart)."""
        if not (self.known and other.known):
            return True
        return self.low <= other.high and other.low <= self.high


def _finite(values: Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    return array[np.isfinite(array)]


def median_interval(values: Sequence[float]) -> Interval:
    """The median of the finite ``values`` and its :data:`CONFIDENCE` percentile bootstrap interval."""
    sample = _finite(values)
    if not len(sample):
        return Interval(math.nan, math.nan, math.nan, 0)
    median = float(np.median(sample))
    if len(sample) < MIN_INTERVAL:
        return Interval(median, math.nan, math.nan, len(sample))
    if np.ptp(sample) == 0:  # every resample is the same value
        return Interval(median, median, median, len(sample))
    result = stats.bootstrap((sample,), np.median, n_resamples=RESAMPLES, confidence_level=CONFIDENCE,
                             method="percentile", vectorized=True, rng=np.random.default_rng(SEED))
    bounds = result.confidence_interval
    return Interval(median, float(bounds.low), float(bounds.high), len(sample))


def probability_of_improvement(a: Sequence[float], b: Sequence[float], better: str) -> float:
    """P(a repetition of A is better than one of B), ties ½, over the finite values; ``better`` is ``"lower"``
    or ``"higher"``. NaN when either has no finite value."""
    x, y = _finite(a), _finite(b)
    if not len(x) or not len(y) or better not in ("lower", "higher"):
        return math.nan
    first, second = (x, y) if better == "higher" else (-x, -y)
    return float(stats.mannwhitneyu(first, second).statistic) / (len(x) * len(y))


def tied(first: Interval, second: Interval, p_improvement: float) -> bool:
    """Whether the better-ranked ``first`` does not beat ``second`` significantly (module docstring); NaN
    P(improvement) is a tie."""
    return not (p_improvement >= MEANINGFUL) or first.overlaps(second)
