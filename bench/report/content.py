"""What the report's sections share: the few result names particular figures plot, the truth's name, the
column order and how a best value and a method's colour are chosen."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from bench.core.columns import Column
from bench.report import figures
from bench.report.jobs import finite

TRUTH_METHOD = "truth"  # the method (and reference) name of the ground truth in the agreement files
SCOPE_ORDER = ("instant", "pair", "job")  # leaderboard columns: quality per instant, per pair, then cost


@dataclass(frozen=True)
class FigureNames:
    """The only result names this module knows: what particular figures plot. Every table renders the
    declared columns instead; a name the run does not declare (or store) drops that part with a note."""

    wall_time: str = "wall_s"
    """x axis of the time-against-quality figure and the study's time bars (an engine column)."""
    quality: tuple[str, ...] = ("velocity_rms_pct", "mask_nrmse")
    """Its panels: the velocity error and the NRMSE inside the beamlet mask (metrics/velocity.py,
    metrics/beamlet_mask.py)."""
    fwhm: str = "fwhm_um_z{z:g}"
    fwhm_truth: str = "fwhm_truth_um_z{z:g}"
    """The FWHM per profile depth z (µm) of the reconstruction and of the truth (metrics/fwhm.py), shown in
    the profile legend."""
    velocity_table: str = "velocity"
    """The artifact table of the velocity metric (``<metric name>.parquet``): the velocity profiles."""
    agreement: str = "agreement.csv"
    agreement_columns: tuple[str, ...] = ("dataset", "instant", "method", "reference", "ssim", "nrmse")
    agreement_scores: tuple[Column, ...] = (
        Column("ssim", "SSIM against the reference", better="higher", digits=".4f"),
        Column("nrmse", "NRMSE against the reference", better="lower", digits=".4g"),
        Column("velocity_diff_pct", "velocity difference from the reference", "% of its max |u|", "lower",
               digits=".3g"))
    """``<run_dir>/agreement.csv`` (bench/scoring/agreement.py): each method's volume scored against a reference
    method's volume (or the truth, reference ``truth``) per instant, what a recording without ground truth
    allows; the scores and how to read them (a score the file lacks is left out)."""
    recovered_velocity: str = "recovered_velocity.csv"
    recovered_velocity_columns: tuple[str, ...] = ("dataset", "method", "pair", "beamlet", "z_um", "u_um_s",
                                                   "v_um_s", "valid")
    """``<run_dir>/recovered_velocity.csv`` (bench/scoring/recovered_velocity.py): the velocity (µm/s) each method's
    own volumes show along the beamlets it found, per pair of instants and depth z (µm)."""


FIGURE_NAMES = FigureNames()


def method_colour(method: str) -> str:
    """A method's colour (:func:`bench.report.figures.method_colour`); the truth's for ``truth``, the name
    the agreement files give the exact volumes and velocity."""
    return figures.TRUTH_COLOUR if method == TRUTH_METHOD else figures.method_colour(method)


def best_index(values: Sequence[Any], column: Column, eligible: Sequence[bool] | None = None) -> set[int]:
    """Positions of the best finite value(s) of ``column`` (its ``better`` direction) among the eligible
    ones (default: all); none when fewer than two compete or the column has no direction."""
    scores = [(float(v), i) for i, v in enumerate(values)
              if finite(v) and (eligible is None or eligible[i])]
    if column.better == "none" or len(scores) < 2:
        return set()
    top = max(scores)[0] if column.better == "higher" else min(scores)[0]
    return {i for v, i in scores if v == top}
