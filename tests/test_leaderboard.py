"""The leaderboard: worst instant per job, best real method, the baselines' floor, declared columns only."""

from __future__ import annotations

import math

import pandas as pd

from bench.core.columns import Column
from bench.report.leaderboard import build, leaderboard_text

COLUMNS = (
    Column("mask_nrmse", "NRMSE in beamlets", "", "lower", headline=True),
    Column("velocity_rms_pct", "velocity error", "% u_max", "lower", "pair", headline=True, nan_ok=True),
    Column("ssim", "SSIM", "", "higher"),  # not a headline column: stays out
)


def _rows(method: str, nrmse: tuple[float, float], velocity: float, baseline: bool = False) -> list[dict]:
    return [{"dataset": "d", "method": method, "job_key": method, "instant": i, "status": "ok", "error": "",
             "baseline": baseline, "mask_nrmse": nrmse[i], "velocity_rms_pct": velocity, "ssim": 0.9,
             "metric_warnings": ""} for i in (0, 1)]


TABLE = pd.DataFrame(_rows("rld", (0.04, 0.05), 1.6) + _rows("sart", (0.05, 0.09), 40.0)
                     + _rows("zsmear", (0.01, 0.08), 30.0, baseline=True))


def test_per_instant_columns_are_taken_at_the_worst_instant():
    board = build(TABLE, COLUMNS)
    assert [c.name for c in board.columns] == ["mask_nrmse", "velocity_rms_pct"]
    frame = board.frame.set_index("method")
    assert frame.loc["zsmear", "mask_nrmse"] == 0.08  # exact at t0, wrong at t1: its worst instant counts
    assert list(board.frame["method"]) == ["rld", "sart", "zsmear"]  # baselines last


def test_best_is_a_real_method_and_the_floor_flags_worse_ones():
    board = build(TABLE, COLUMNS)
    assert board.best("d", COLUMNS[0]) == "rld" and board.best("d", COLUMNS[1]) == "rld"
    assert [c.name for c in board.below_floor("d", "sart")] == ["mask_nrmse", "velocity_rms_pct"]
    assert board.below_floor("d", "rld") == [] and board.below_floor("d", "zsmear") == []


def test_text_marks_best_floor_and_failures():
    failed = pd.DataFrame([{"dataset": "d", "method": "broken", "job_key": "b", "instant": 0, "status": "failed",
                            "error": "RuntimeError: diverged", "baseline": False, "mask_nrmse": math.nan,
                            "velocity_rms_pct": math.nan, "ssim": math.nan, "metric_warnings": ""}])
    text = leaderboard_text(pd.concat([TABLE, failed], ignore_index=True), COLUMNS)
    lines = text.splitlines()
    assert "NRMSE in beamlets" in lines[0] and "velocity error [% u_max]" in lines[0] and "SSIM" not in lines[0]
    assert "0.05*" in next(line for line in lines if line.startswith("d ") and "rld" in line)
    assert "0.09!" in next(line for line in lines if "sart" in line)
    assert "zsmear (baseline)" in text and "failed: broken on d: RuntimeError: diverged" in text
