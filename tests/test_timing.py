"""``python -m bench timeit`` and the conditions every timing records (threading layer, load average)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from bench.cli import main
from bench.core.errors import BenchError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import EvalGrid, Problem
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.core.resources import THREADING_LAYER, ResourceMeter
from bench.run.timing import method_params, time_method

GEOMETRY = FIMicGeometry.default().binned(8).subset([4, 10, 16])


def _problem() -> Problem:
    """Exact projections of a random non-negative volume: 3 views of 56 px, 5 slices, one instant."""
    projector = ShiftAddProjector(GEOMETRY, 5)
    volume = np.random.default_rng(0).random(projector.shape, dtype=np.float32)
    return Problem("random", GEOMETRY, projector.forward(volume)[None], np.zeros(1), EvalGrid(shape=(5, 16, 16)))


@pytest.mark.parametrize("argv", [
    ["timeit", "rld", "--repeat", "0"],
    ["timeit", "rld", "--iterations", "-1"],
    ["timeit", "no_such_method"],
    ["timeit", "rld", "--dataset", "no_such_dataset"],
    ["timeit", "rld", "--imaging", "no_such_preset"],
])
def test_bad_requests_print_one_line_and_exit_2(argv, capsys, tmp_path):
    assert main([*argv, "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert not any(tmp_path.iterdir())  # refused before any dataset is built


def test_a_tiny_real_timing():
    """Three timed RLD reconstructions of 2 iterations: one positive figure per repeat, and their conditions."""
    cls = default_registry().get("methods", "rld")
    params, iterations, per = method_params(cls, "quick", 2)
    assert (params.iterations, params.eval_every, iterations, per) == (2, 2, 2, "iteration")
    timing = time_method(cls, params, _problem(), repeat=3, iterations=iterations)
    assert len(timing.wall_s) == len(timing.cpu_s) == 3
    assert all(t > 0 for t in timing.wall_s) and all(t > 0 for t in timing.cpu_s)
    s = timing.summary()
    assert s["min_s"] <= s["q1_s"] <= s["median_s"] <= s["q3_s"] <= s["max_s"]
    assert timing.threading_layer in ("workqueue", "omp", "tbb") and timing.threads >= 1
    assert timing.load_before >= 0 and timing.load_after >= 0
    text = timing.text("three views")
    assert "per iteration: median" in text and "load average" in text and "threading layer" in text


def test_a_method_without_iterations_is_timed_per_reconstruction():
    cls = default_registry().get("methods", "backprojection")
    _, iterations, per = method_params(cls, "quick", 7)
    assert (iterations, per) == (1, "reconstruction")


def test_counts_below_one_are_refused():
    cls = default_registry().get("methods", "rld")
    params, _, _ = method_params(cls, "quick", 1)
    for repeat, iterations in ((0, 1), (1, 0), (True, 1)):
        with pytest.raises(BenchError, match="≥ 1"):
            time_method(cls, params, _problem(), repeat=repeat, iterations=iterations)


def test_the_meter_records_layer_and_load():
    projector = ShiftAddProjector(GEOMETRY, 3)
    with ResourceMeter() as meter:
        projector.forward(np.ones(projector.shape, np.float32))  # a parallel kernel has run
    assert meter.threading_layer == (os.environ.get("NUMBA_THREADING_LAYER") or THREADING_LAYER)
    assert meter.load_before >= 0 and meter.load_after >= 0
