"""Iterates scored on block means at large sizes; the result and the oracle's iterates on the eval grid."""

from __future__ import annotations

import numpy as np
import pytest

from bench.core.problem import EvalGrid
from bench.scoring.evaluation import Evaluator, Monitor
from bench.scoring.iterate_grid import block_mean, coarse_grid, iterate_blocks
from test_displacement_field import _case
from test_metrics import load_metric


def test_blocks_halve_only_the_long_axes_they_divide():
    assert iterate_blocks((256, 256, 256)) == (2, 2, 2)
    assert iterate_blocks((128, 256, 512)) == (1, 2, 4)
    assert iterate_blocks((64, 64, 64)) == (1, 1, 1)
    assert iterate_blocks((257, 130, 270)) == (1, 2, 2)  # 257 odd: stays; 270 → 135, odd: no further


def test_the_coarse_grid_has_the_block_centres_over_the_same_box():
    grid = EvalGrid((16, 64, 64))
    coarse = coarse_grid(grid, (1, 2, 4))
    assert coarse.shape == (16, 32, 16) and coarse.bounds_um == grid.bounds_um
    for axis, block in zip("zyx", (1, 2, 4)):
        centres = grid.axis_um(axis).reshape(-1, block).mean(axis=1)
        assert np.allclose(coarse.axis_um(axis), centres)
    stack = np.arange(2 * 16 * 64 * 64, dtype=np.float32).reshape(2, 16, 64, 64)
    assert np.allclose(block_mean(stack, (1, 2, 4))[1, 3, 5, 7], stack[1, 3, 10:12, 28:32].mean())


def _metrics():
    return [load_metric("beamlet_mask")(), load_metric("velocity")()]


def test_iterates_are_scored_coarse_and_the_result_and_the_oracle_on_the_eval_grid():
    problem, truth = _case()
    stacks = [problem.meta["volumes"] + np.float32(noise) for noise in (0.3, 0.0, 0.1)]
    monitor = Monitor.for_job(_metrics(), problem, truth, max_side=32)
    assert monitor.blocks == (1, 2, 2) and monitor.coarse.problem.eval_grid.shape == (16, 32, 32)
    for k, stack in enumerate(stacks):
        monitor(k, stack)
    coarse_nrmse = Evaluator(_metrics(), *_coarse(problem, truth)).score(block_mean(stacks[0], (1, 2, 2)))
    assert monitor.rows[0]["mask_nrmse"] == pytest.approx(coarse_nrmse.per_instant[0]["mask_nrmse"])
    full = Evaluator(_metrics(), problem, truth)
    returned = monitor.final(2, stacks[2].copy())
    assert monitor.returned_iteration == 2
    assert returned.per_instant[1] == pytest.approx(full.score(stacks[2]).per_instant[1], nan_ok=True)
    rows = monitor.oracle_rows(None)
    assert sorted(set(rows["iteration"])) == [1, 2]  # the returned iterate and the best one (the truth itself)
    best = rows[rows["iteration"] == 1].iloc[0]
    assert best["mask_nrmse"] == pytest.approx(full.score(stacks[1]).per_instant[0]["mask_nrmse"])


def _coarse(problem, truth):
    from bench.scoring.iterate_grid import coarse_problem_truth

    return coarse_problem_truth(problem, truth, (1, 2, 2))


def test_small_grids_score_every_iterate_on_the_eval_grid():
    problem, truth = _case()
    monitor = Monitor.for_job(_metrics(), problem, truth)
    assert monitor.coarse is None and monitor.blocks == (1, 1, 1)
    history = object()
    assert monitor.oracle_rows(history) is history


def test_a_field_is_asked_for_its_iterates_on_the_coarse_grid_and_its_returned_iterate_found():
    problem, truth = _case()
    stacks = [problem.meta["volumes"] + np.float32(noise) for noise in (0.3, 0.0, 0.1)]
    asked = []

    def field(stack):
        def volumes(grid=None):
            asked.append(grid)
            return stack if grid is None else block_mean(stack, (1, 2, 2))
        return volumes

    monitor = Monitor.for_job(_metrics(), problem, truth, max_side=32)
    for k, stack in enumerate(stacks):
        monitor(k, field(stack))
    assert [g.shape for g in asked] == [(16, 32, 32)] * 3 and not monitor._best  # no full stack kept
    full = Evaluator(_metrics(), problem, truth)
    returned = monitor.final(3, stacks[1].copy())
    assert monitor.returned_iteration == 1 and len(monitor.rows) == 9  # 3 instants; found among the iterates: no new row
    assert returned.per_instant[0]["mask_nrmse"] == pytest.approx(full.score(stacks[1]).per_instant[0]["mask_nrmse"])
    history = object()
    assert monitor.oracle_rows(history) is history  # oracle and returned iterate: both coarse figures
    monitor.final(3, stacks[1] + np.float32(1.0))  # volumes no iterate had: a new, coarse-scored row
    assert monitor.returned_iteration == 3 and len(monitor.rows) == 12
