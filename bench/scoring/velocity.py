"""Velocity errors against the true displacement, of a correlation estimate or of a method's own field.

The correlation estimate (:func:`bench.core.correlation.beamlet_displacements`)
gives (dx, dy) per beamlet and z-slice; a joint method's field
(``Reconstruction.displacement_um``) is sampled at the same points
(:func:`field_displacements`), so both are scored on the same slices, and the
field adds the out-of-plane component w.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import pandas as pd

from bench.core.errors import ParameterError
from bench.core.motion import sample_displacement
from bench.core.problem import EvalGrid


def field_displacements(table: pd.DataFrame, field: np.ndarray, grid: EvalGrid, dt_s: float,
                        at_instant: Callable[[np.ndarray], np.ndarray],
                        true_displacement_um: Callable[[np.ndarray], np.ndarray]) -> pd.DataFrame:
    """The rows of a correlation ``table`` (one pair) with the field's displacement in place of the estimate.

    ``field`` (nz, ny, nx, 3) µm spans ``grid``'s box; ``at_instant(points (N, 3)) -> (N, 3)`` moves the
    table's t₀ points (``x0_um``, ``y0_um``, ``z_um``) to the pair's first instant, where both the field and
    ``true_displacement_um`` are sampled. Every row is valid; ``has_beamlet`` is the table's. Columns: those
    :func:`velocity_errors` reads, plus ``dz_um``, ``w_um_s``, ``true_dz_um``, ``true_w_um_s``.
    """
    points = at_instant(table[["x0_um", "y0_um", "z_um"]].to_numpy(dtype=np.float64))
    measured = sample_displacement(field, grid, points)
    truth = np.asarray(true_displacement_um(points))
    out = table[["beamlet", "x0_um", "y0_um", "z_um", "has_beamlet"]].reset_index(drop=True)
    for c, (d, v) in enumerate((("dx", "u"), ("dy", "v"), ("dz", "w"))):
        out[f"{d}_um"], out[f"{v}_um_s"] = measured[:, c], measured[:, c] / dt_s
        out[f"true_{d}_um"], out[f"true_{v}_um_s"] = truth[:, c], truth[:, c] / dt_s
    out["valid"] = True
    return out


def velocity_errors(table: pd.DataFrame) -> dict[str, float | int]:
    """Velocity errors over the slices that have the beamlet (``has_beamlet``), % of the maximum true |u| there.

    ``velocity_rms_pct``/``velocity_bias_pct``: streamwise u; ``velocity_v_rms_pct``:
    cross-stream v; ``velocity_w_rms_pct``: out-of-plane w, only when the table
    has ``w_um_s`` (a method's field); ``velocity_rejected_frac``: invalid among
    the scored slices; ``velocity_scored_slices``: how many slices are scored.
    Errors are NaN when no scored slice is valid.
    """
    if "true_u_um_s" not in table:
        raise ParameterError("velocity errors need the true displacement (true_displacement_um)")
    scored = table[table["has_beamlet"]]
    u_max = float(np.nanmax(np.abs(scored["true_u_um_s"]))) if len(scored) else 0.0
    valid = scored[scored["valid"]]
    components = [("velocity_rms_pct", "u"), ("velocity_v_rms_pct", "v")]
    components += [("velocity_w_rms_pct", "w")] if "w_um_s" in table else []
    out: dict[str, float | int] = {
        "velocity_bias_pct": float("nan"), **{name: float("nan") for name, _ in components},
        "velocity_rejected_frac": float(1.0 - len(valid) / len(scored)) if len(scored) else 1.0,
        "velocity_scored_slices": int(len(scored)),
    }
    if len(valid) and u_max > 0:
        for name, c in components:
            error = valid[f"{c}_um_s"] - valid[f"true_{c}_um_s"]
            out[name] = float(100 * np.sqrt(np.mean(error**2)) / u_max)
        out["velocity_bias_pct"] = float(100 * np.mean(valid["u_um_s"] - valid["true_u_um_s"]) / u_max)
    return out
