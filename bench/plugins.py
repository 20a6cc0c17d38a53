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
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

from bench.params import make_params
from bench.problem import Problem, Reconstruction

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
    """A reconstruction method: ``reconstruct(problem)`` → volumes on the eval grid."""

    def __init__(self, params: Any | None = None) -> None:
        self.params = params if params is not None else self.make_params()

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None) -> Reconstruction:
        raise NotImplementedError


class Dataset(Plugin):
    """A synthetic (or loaded) dataset: writes its files into a folder."""

    def build(self, params: Any, out_dir: Path, *, progress: bool = True) -> None:
        """Write images, ground truth and ``meta.json`` into ``out_dir``."""
        raise NotImplementedError


class Metric(Plugin):
    """A figure of merit comparing a reconstructed volume with the ground truth.

    ``scope = "instant"`` metrics implement :meth:`compute` (one instant);
    ``scope = "pair"`` metrics implement :meth:`compute_pair` on the first two
    instants (e.g. velocity), run once per job.
    """

    needs_ground_truth: ClassVar[bool] = True
    scope: ClassVar[str] = "instant"

    def __init__(self, params: Any | None = None) -> None:
        self.params = params if params is not None else self.make_params()

    def compute(
        self, volume: np.ndarray, truth: np.ndarray, problem: Problem, instant: int
    ) -> dict[str, float]:
        """Metric values for one instant; keys become result columns."""
        raise NotImplementedError

    def compute_pair(self, volumes: np.ndarray, problem: Problem) -> tuple[dict[str, float], Any]:
        """Values for the job (keys become result columns) and a table stored as an artifact."""
        raise NotImplementedError
