"""The shared plug-in machinery of the neural-field methods (``hash``, ``fourier``, ``flowfield``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torch import nn

from bench.core.errors import ParameterError
from bench.neural.field import seeded_field
from bench.neural.hash_encoding import check_implementation
from bench.neural.hash_grid import HashGridLayout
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


# The hash field's quick-profile budget and sampling (methods/hash.py gives the measurements behind it); the
# flowfield's scalar field takes the same.
HASH_QUICK_PROFILE: dict[str, object] = {
    "rays": 768, "samples": 24, "log2_table_size": 17, "eval_every": 100,
    "ray_sampling": "intensity", "depth_sampling": "occupancy",  # docs/neural.md: sampling
}


@dataclass(frozen=True)
class HashParams(FieldParams):
    """Hash-encoded FluidNeRF; every hyperparameter of thesis Table 4.1 is settable."""

    learning_rate: float = 1e-2  # instant-NGP's rate for hash tables (methods/hash.py: why not 1e-4)
    levels: int = 12  # L, Table 4.3
    features: int = 2  # F, Table 4.3
    log2_table_size: int = 19  # log2 T, Table 4.3
    coarse_resolution: int = 64  # N_min, Table 4.3
    fine_resolution: int = 512  # N_max, Table 4.3
    implementation: str = "auto"  # auto, reference (PyTorch), fast (compiled CPU), tcnn (tiny-cuda-nn, CUDA)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.layout()
        check_implementation(self.implementation, self.device)

    def layout(self) -> HashGridLayout:
        return HashGridLayout(self.levels, self.features, self.log2_table_size,
                              self.coarse_resolution, self.fine_resolution)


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
