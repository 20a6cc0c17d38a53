"""Repetitions of a run (``--repeat N``): repetition r redraws the camera noise, the calibration error and the
method's own seed.

Repetition r adds ``r × SEED_STRIDE`` to each seed a plug-in has: a synthetic dataset's ``seed`` (camera
noise, and the Monte Carlo renderer's points) and ``calibration_seed`` (the calibration error the methods
are handed), a method's ``seed`` (neural fields: initial weights, rays) or ``holdout_seed`` (classical: the
held-out pixels). Repetition 0 changes nothing, so ``--repeat 1`` is the plain run, and repetition r of
``--repeat 5`` is repetition r of ``--repeat 3`` (its jobs are reused). The stride keeps the seeds of two
repetitions apart from the ``seed + instant`` and ``seed + 1`` streams the plug-ins derive from one seed.
A flow's own realisation (``turbulent.flow_seed``) is the case, not noise, and stays.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from bench.core.errors import BenchError

SEED_STRIDE = 1000
DATASET_SEEDS = ("seed", "calibration_seed")
METHOD_SEEDS = ("seed", "holdout_seed")


def check_repeat(value: Any) -> int:
    """``value`` if it is a whole number ≥ 1 of repetitions, else a :class:`BenchError`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise BenchError(f"--repeat must be a whole number ≥ 1 of repetitions (1: a single run), not {value}")
    return value


def seed_fields(params: Any, names: tuple[str, ...]) -> tuple[str, ...]:
    """The fields of ``names`` that the parameter dataclass ``params`` has."""
    present = {f.name for f in dataclasses.fields(params)}
    return tuple(name for name in names if name in present)


def reseeded(params: Any, names: tuple[str, ...], repeat: int) -> dict[str, int]:
    """The seed values of repetition ``repeat`` for each of ``names`` that ``params`` has ({} for repetition 0)."""
    if repeat == 0:
        return {}
    return {name: int(getattr(params, name)) + repeat * SEED_STRIDE for name in seed_fields(params, names)}


def check_repeatable(dataset: str, params: Any, repeat: int) -> None:
    """A :class:`BenchError` when ``repeat`` > 1 repetitions are asked of a dataset without a noise ``seed``
    (a recording: one realisation of its noise and calibration)."""
    if repeat > 1 and not seed_fields(params, ("seed",)):
        raise BenchError(f"--repeat {repeat}: dataset {dataset} has no seed to redraw (a recording is one "
                         "realisation of its noise and calibration); run it without --repeat, or repeat its "
                         "synthetic twin")


def seed_assignments(name: str, params: Any, names: tuple[str, ...]) -> list[str]:
    """``name.key=value`` of each seed of ``names`` that ``params`` has: the ``--set`` lines that pin them."""
    return [f"{name}.{key}={getattr(params, key)}" for key in seed_fields(params, names)]
