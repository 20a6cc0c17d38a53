"""The level layout of a multiresolution hash grid and its hashing constants (tiny-cuda-nn's).

Shared by the PyTorch reference (:mod:`bench.neural.hash_encoding`) and the
compiled CPU kernels (:mod:`bench.neural.hash_encoding_fast`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.core.errors import ParameterError

PRIMES = (1, 2654435761, 805459861)
UINT32_MASK = 0xFFFFFFFF


@dataclass(frozen=True)
class HashGridLayout:
    """Resolutions, table sizes and offsets of the levels of a hash grid.

    Parameters
    ----------
    levels : int
        Number of levels L.
    features : int
        Features per level F.
    log2_table_size : int
        log₂ of the largest table per level, T = 2**log2_table_size.
    coarse_resolution, fine_resolution : int
        N_min and N_max, cells per unit length of the coarsest and finest level.
    """

    levels: int
    features: int
    log2_table_size: int
    coarse_resolution: int
    fine_resolution: int

    def __post_init__(self) -> None:
        if self.levels < 1 or self.features < 1:
            raise ParameterError("hash grid needs at least one level and one feature per level")
        if not 1 <= self.coarse_resolution <= self.fine_resolution:
            raise ParameterError(
                f"coarse resolution {self.coarse_resolution} must be ≥ 1 and ≤ fine resolution "
                f"{self.fine_resolution}"
            )
        if not 4 <= self.log2_table_size <= 30:
            raise ParameterError(f"log2 table size {self.log2_table_size} must lie in 4..30")

    @property
    def table_size(self) -> int:
        """T, the largest number of feature vectors one level stores."""
        return 1 << self.log2_table_size

    @property
    def per_level_scale(self) -> float:
        """b = exp((ln N_max − ln N_min)/(L − 1)); 1 for a single level."""
        if self.levels == 1:
            return 1.0
        return math.exp((math.log(self.fine_resolution) - math.log(self.coarse_resolution)) / (self.levels - 1))

    @property
    def resolutions(self) -> tuple[int, ...]:
        """N_l = ⌊N_min·b^l⌋ (a 1e-9 guard keeps N_{L−1} = N_max against rounding)."""
        b = self.per_level_scale
        return tuple(int(math.floor(self.coarse_resolution * b**level * (1 + 1e-9))) for level in range(self.levels))

    @property
    def dense(self) -> tuple[bool, ...]:
        """Whether level l indexes its (N_l + 1)³ vertices densely ((N_l + 1)³ ≤ T)."""
        return tuple((n + 1) ** 3 <= self.table_size for n in self.resolutions)

    @property
    def sizes(self) -> tuple[int, ...]:
        """Rows of each level's table: (N_l + 1)³ when dense, else T."""
        return tuple((n + 1) ** 3 if d else self.table_size for n, d in zip(self.resolutions, self.dense))

    @property
    def offsets(self) -> tuple[int, ...]:
        """First table row of each level."""
        return tuple(int(o) for o in np.cumsum((0,) + self.sizes[:-1]))

    @property
    def n_rows(self) -> int:
        return sum(self.sizes)

    @property
    def n_output_dims(self) -> int:
        return self.levels * self.features
