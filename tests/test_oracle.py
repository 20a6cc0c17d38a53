"""The oracle: the best scored iterate by the truth, its iteration, and how far the returned volumes lie behind."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from bench.scoring.oracle import COLUMNS, oracle, worst_by_iteration
from bench.scoring.time_to_quality import time_to_quality


def _history(velocity: list[float], nrmse: list[tuple[float, float]]) -> pd.DataFrame:
    rows = []
    for k, (v, pair) in enumerate(zip(velocity, nrmse)):
        for instant in (0, 1):
            rows.append({"iteration": 2 * k, "instant": instant, "wall_s": 1.0 + k, "cpu_s": 2.0 + k,
                         "mask_nrmse": pair[instant], "velocity_rms_pct": v if instant == 0 else math.nan})
    return pd.DataFrame(rows)


def test_the_oracle_is_the_best_worst_instant_and_the_gap_is_relative_to_it():
    history = _history([9.0, 3.0, 2.0, 4.0], [(0.2, 0.3), (0.1, 0.12), (0.08, 0.15), (0.09, 0.1)])
    out = oracle(history)
    assert out["oracle_velocity_rms_pct"] == 2.0 and out["oracle_velocity_rms_pct_iteration"] == 4
    assert out["stop_gap_velocity_pct"] == pytest.approx(100.0)  # returned 4 % against the oracle's 2 %
    # NRMSE: worst instants 0.3, 0.12, 0.15, 0.10: the last iterate is the oracle's, no gap
    assert out["oracle_mask_nrmse"] == 0.1 and out["oracle_mask_nrmse_iteration"] == 6
    assert out["stop_gap_mask_nrmse_pct"] == 0.0
    assert set(out) == {c.name for c in COLUMNS}


def test_no_scored_value_gives_empty_columns_not_a_figure():
    history = _history([9.0], [(0.2, 0.3)]).drop(columns=["velocity_rms_pct"])  # e.g. a recording without truth
    out = oracle(history)
    assert math.isnan(out["oracle_velocity_rms_pct"]) and math.isnan(out["stop_gap_velocity_pct"])
    assert out["oracle_mask_nrmse"] == 0.3 and out["stop_gap_mask_nrmse_pct"] == 0.0
    assert all(math.isnan(v) for v in oracle(pd.DataFrame()).values())


def test_time_to_quality_and_the_oracle_read_the_same_worst_instants():
    history = _history([9.0, 3.0, 2.0, 4.0], [(0.2, 0.3), (0.1, 0.05), (0.08, 0.15), (0.09, 0.1)])
    worst = worst_by_iteration(history, "mask_nrmse")
    assert list(worst.index) == [0, 2, 4, 6] and list(worst["value"]) == [0.3, 0.1, 0.15, 0.1]
    times = time_to_quality(history)
    assert times["time_to_velocity_5pct_wall"] == 2.0 and times["time_to_velocity_2pct_cpu"] == 4.0
    assert math.isinf(times["time_to_mask_nrmse_006_wall"])  # no iterate's worst instant reaches 0.06


def test_the_gap_is_that_of_the_iterate_the_method_returned():
    history = _history([9.0, 3.0, 2.0, 4.0], [(0.2, 0.3), (0.1, 0.12), (0.08, 0.15), (0.09, 0.1)])
    out = oracle(history, returned_iteration=2)  # returned iterate 2 (velocity 3 %), not the last
    assert out["stop_gap_velocity_pct"] == pytest.approx(50.0)
    assert out["stop_gap_mask_nrmse_pct"] == pytest.approx(20.0)  # 0.12 against 0.10


def test_the_monitor_knows_which_scored_iterate_was_returned():
    from bench.scoring.evaluation import Monitor

    class Evaluator:  # scores a stack by its mean: enough to tell iterates apart
        problem = None

        def score(self, stack):
            from bench.scoring.evaluation import Scores
            return Scores([{"mean": float(stack.mean())}], {})

    monitor = Monitor(Evaluator())
    stacks = [np.full((1, 2, 2, 2), k, dtype=np.float32) for k in range(3)]
    for k, stack in enumerate(stacks):
        monitor._record(k, 0.0, 0.0, stack)
    assert monitor.final(3, stacks[1].copy()).per_instant[0]["mean"] == 1.0
    assert monitor.returned_iteration == 1 and len(monitor.rows) == 3  # scored before: no new row
    monitor.final(3, stacks[2] + 1)
    assert monitor.returned_iteration == 3 and len(monitor.rows) == 4
