"""Time to quality from a scored history: the first iterate whose worst instant meets each target."""

import math

import pandas as pd

from bench.scoring.time_to_quality import COLUMNS, time_to_quality


def test_first_iterate_whose_worst_instant_meets_the_target():
    history = pd.DataFrame({
        "iteration": [1, 1, 2, 2, 3, 3],
        "instant": [0, 1] * 3,
        "wall_s": [1.0, 1.0, 2.0, 2.0, 3.0, 3.0],
        "cpu_s": [1.5, 1.5, 3.0, 3.0, 4.5, 4.5],
        "velocity_rms_pct": [9.0, 9.0, 4.0, 4.0, 1.5, 1.5],
        "mask_nrmse": [0.05, 0.20, 0.05, 0.07, 0.04, 0.05],  # instant 1 decides
    })
    times = time_to_quality(history)
    assert set(times) == {c.name for c in COLUMNS}
    assert times["time_to_velocity_5pct_wall"] == 2.0 and times["time_to_velocity_5pct_cpu"] == 3.0
    assert times["time_to_velocity_2pct_wall"] == 3.0
    assert times["time_to_mask_nrmse_006_wall"] == 3.0


def test_never_reached_is_infinite_and_unscored_is_empty():
    history = pd.DataFrame({"iteration": [1], "instant": [0], "wall_s": [1.0], "cpu_s": [1.0],
                            "velocity_rms_pct": [30.0], "mask_nrmse": [math.nan]})
    times = time_to_quality(history)
    assert math.isinf(times["time_to_velocity_5pct_wall"])  # scored, never reached
    assert math.isnan(times["time_to_mask_nrmse_006_cpu"])  # never scored: no truth to reach
    assert all(math.isnan(v) for v in time_to_quality(pd.DataFrame()).values())
