"""Base classes of the three plug-in kinds: methods, datasets and metrics.

A plug-in is one class in one file of ``methods/``, ``datasets/`` or
``metrics/`` (or an entry point of the groups ``bench.methods``,
``bench.datasets``, ``bench.metrics``). It declares a ``name``, a one-line
``description``, a frozen ``Params`` dataclass whose defaults are the paper
settings, and ``profiles``: overrides of those defaults for ``quick`` and
``paper`` runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping, Protocol

import numpy as np

from bench.core.columns import Column
from bench.core.params import make_params
from bench.core.problem import EvalGrid, Problem, Reconstruction
from bench.core.truth import Truth

Volumes = np.ndarray | Callable[[], np.ndarray]
"""An iterate: volumes (instants, nz, ny, nx) on the eval grid, or a function returning them. A function
that takes a ``grid`` keyword (an :class:`EvalGrid`) may be asked for the iterate on a coarser grid over the
same box (a neural field, whose evaluation costs the number of points; :mod:`bench.scoring.iterate_grid`)."""

MonitorCallback = Callable[[int, Volumes], None]
"""``monitor(iteration, volumes)``: how a method reports an iterate for the engine to score. It returns
nothing and holds nothing of the engine's (:mod:`bench.run.sealed`)."""


class Scoring(Protocol):
    """What a metric sees while scoring one stack of volumes (:class:`bench.scoring.evaluation.Scoring`)."""

    problem: Problem
    truth: Truth
    volumes: np.ndarray
    displacement_um: np.ndarray | None  # the method's own field (Reconstruction.displacement_um), if any

    @property
    def grid(self) -> EvalGrid: ...

    def normalised(self, instant: int, method: str) -> tuple[np.ndarray, np.ndarray]: ...

    def ssim_map(self, instant: int, method: str, sigma: float = ...) -> np.ndarray | None: ...

    def mask(self, instant: int) -> np.ndarray: ...

    def background(self, instant: int) -> tuple[float, float]: ...

PROFILES = ("quick", "paper")


@dataclass(frozen=True)
class NoParams:
    """A plug-in without parameters."""


class Plugin:
    """Shared declaration of every plug-in kind."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Params: ClassVar[type] = NoParams
    profiles: ClassVar[Mapping[str, Mapping[str, Any]]] = {"quick": {}, "paper": {}}

    @classmethod
    def make_params(cls, profile: str = "paper", overrides: Mapping[str, Any] | None = None) -> Any:
        """Parameters of ``profile`` with ``overrides`` (CLI text or values) applied."""
        values = {**cls.profiles.get(profile, {}), **(overrides or {})}
        return make_params(cls.Params, values, owner=cls.name)


class Method(Plugin):
    """A reconstruction method: ``reconstruct(problem)`` → volumes on the eval grid.

    The problem holds no ground truth. A method calls ``progress(done, total)``
    as it runs and ``monitor(iteration, volumes)`` at its evaluation cadence
    (at least for its final iterate); the engine scores what it is handed.
    ``baseline = True`` marks a trivial reference method (the floor in reports).
    """

    baseline: ClassVar[bool] = False

    def __init__(self, params: Any | None = None) -> None:
        self.params = params if params is not None else self.make_params()

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None) -> Reconstruction:
        raise NotImplementedError


class Dataset(Plugin):
    """A synthetic (or loaded) dataset: writes its files into a folder."""

    def build(self, params: Any, out_dir: Path, *, progress: bool = True) -> None:
        """Write images, ground truth and ``meta.json`` into ``out_dir``."""
        raise NotImplementedError


class Metric(Plugin):
    """A figure of merit of reconstructed volumes against the truth, computed by the engine.

    ``scope = "instant"`` metrics implement :meth:`compute` (one instant);
    ``scope = "pair"`` metrics implement :meth:`compute_pair` on the first two
    instants (e.g. velocity). Every value returned must be declared by
    :meth:`columns` (default: the class's ``outputs``); ``scoring`` gives the
    problem, the :class:`bench.core.truth.Truth` and shared normalised volumes.
    """

    needs_ground_truth: ClassVar[bool] = True
    scope: ClassVar[str] = "instant"
    outputs: ClassVar[tuple[Column, ...]] = ()

    def __init__(self, params: Any | None = None) -> None:
        self.params = params if params is not None else self.make_params()

    def columns(self) -> tuple[Column, ...]:
        """The columns this metric writes, with its parameters applied."""
        return self.outputs

    def compute(self, volume: np.ndarray, scoring: Scoring, instant: int) -> dict[str, float]:
        """Values of one instant's ``volume`` (nz, ny, nx); keys are declared column names."""
        raise NotImplementedError

    def compute_pair(self, volumes: np.ndarray, scoring: Scoring) -> tuple[dict[str, float], Any]:
        """Values for the pair of instants (declared column names) and a table stored as an artifact."""
        raise NotImplementedError
