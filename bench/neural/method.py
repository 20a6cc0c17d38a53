"""The shared plug-in machinery of the neural-field methods (``hash``, ``fourier``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import nn

from bench.core.errors import ParameterError
from bench.neural.field import seeded_field
from bench.neural.train import TrainingParams, train_field
from bench.core.plugins import Method, MonitorCallback
from bench.core.problem import Problem, Reconstruction


@dataclass(frozen=True)
class FieldParams(TrainingParams):
    """Training settings plus the MLP size: ``depth`` hidden ReLU layers of ``width`` neurons."""

    depth: int = 3  # hidden layers, Table 4.3 (hash)
    width: int = 64  # neurons per hidden layer, Table 4.3 (hash)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.depth < 1 or self.width < 1:
            raise ParameterError(f"depth and width must be ≥ 1, not {self.depth} and {self.width}")


class NeuralMethod(Method):
    """A FluidNeRF method: subclasses say how to build the encoding."""

    def encoding(self) -> tuple[Callable[[], nn.Module], str]:
        """A factory of the encoding module and the name of its implementation."""
        raise NotImplementedError

    def reconstruct(self, problem: Problem, *, progress: Callable[[int, int], None] | None = None,
                    monitor: MonitorCallback | None = None, stop_after: int | None = None) -> Reconstruction:
        """Train one field on every instant of ``problem`` (see :func:`bench.neural.train.train_field`)."""
        p = self.params
        make_encoding, implementation = self.encoding()
        field = seeded_field(make_encoding, p.depth, p.width, problem.eval_grid.bounds_um, p.seed)
        return train_field(problem, field, p, method=self.name, implementation=implementation,
                           stop_after=stop_after, progress=progress, monitor=monitor,
                           show_progress=progress is None)
