"""Iterates scored on a coarser grid at large sizes, so that the engine's scoring of a method's history stays a
fraction of the method's own time (issue 18, part 6).

Along every axis longer than :data:`MAX_ITERATE_SIDE` voxels (the paper profile's 256³ eval grid) the engine
scores the iterates a method reports on a grid of block means of 2 (or 4, ...) voxels, over the same box (the
voxel centres of the coarse grid are the centres of the blocks). The truth is reduced the same way, so both
sides of every metric see the same box filter, and its beamlet mask is recomputed there. Scoring costs
about the number of voxels, so 2× coarser is 8× cheaper.

What stays on the full grid: the returned volumes (every result column), and the iterates the oracle picks
(:mod:`bench.scoring.oracle`): the best iterate of each target column on the coarse history is kept and scored
again on the full grid, so the oracle columns compare full-grid scores only. The convergence history and the
time-to-quality columns come from the coarse scores; the job's ``iterate_block`` column says the block side.

A field (an iterate function with a ``grid`` keyword, :data:`bench.core.plugins.Volumes`) is asked for its
iterate on the coarse grid itself: evaluating a neural field on 256³ points cost 9 s an instant, on 128³
1.3 s. Its old iterates cannot be evaluated again on the full grid, so for such a job the oracle and the
returned iterate are both read from the coarse history: the returned volumes are matched to the iterate whose
fingerprint (block means of 4³ coarse voxels) lies within 2 % relative RMS of theirs.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from skimage.measure import block_reduce

from bench.core.problem import EvalGrid, Problem
from bench.core.truth import Truth

MAX_ITERATE_SIDE = 128
"""Voxels along an axis above which iterates are scored on block means (the medium profile's 128³ is not)."""


def iterate_blocks(shape: tuple[int, int, int], max_side: int = MAX_ITERATE_SIDE) -> tuple[int, int, int]:
    """Block side per axis (z, y, x): halved while the axis is longer than ``max_side`` and the block divides it."""
    blocks = []
    for n in shape:
        block = 1
        while n // block > max_side and (n // block) % 2 == 0:
            block *= 2
        blocks.append(block)
    return tuple(blocks)


def coarse_grid(grid: EvalGrid, blocks: tuple[int, int, int]) -> EvalGrid:
    """The grid of block centres over the same box."""
    return EvalGrid(tuple(n // b for n, b in zip(grid.shape, blocks)), grid.bounds_um)


def block_mean(volumes: np.ndarray, blocks: tuple[int, int, int]) -> np.ndarray:
    """Block means of a stack (instants, nz, ny, nx) over blocks (bz, by, bx) that divide its sides, float32."""
    return block_reduce(volumes, (1, *blocks), np.mean).astype(np.float32, copy=False)


def coarse_problem_truth(problem: Problem, truth: Truth, blocks: tuple[int, int, int]) -> tuple[Problem, Truth]:
    """The problem on the coarse grid (same images) and the truth's block means, with masks recomputed there."""
    grid = coarse_grid(problem.eval_grid, blocks)
    volumes = None if truth.volumes is None else block_mean(truth.volumes, blocks)
    return dataclasses.replace(problem, eval_grid=grid), dataclasses.replace(truth, volumes=volumes, _masks={})
