"""What only the engine sees: the ground truth of a dataset (docs/architecture.md §1, evaluation principles).

A method receives a :class:`bench.core.problem.Problem` (images, calibration, eval
grid, times); the runner keeps the :class:`Truth` apart and hands it to the
metrics alone, so no method can score itself or fit the answer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage

from bench.core.problem import Beamlet, EvalGrid

# Beamlet mask: truth above this fraction of its maximum, dilated by half a FWHM.
MASK_LEVEL = 0.10


@dataclass
class Truth:
    """Ground truth of one dataset on its eval grid.

    ``volumes`` is (n_instants, nz, ny, nx) or None (a real recording);
    ``beamlets`` are the tagged lines at t₀; ``flow_map(points (N, 3) µm, i,
    j) -> (N, 3) µm`` carries points at instant i to instant j through the
    dataset's own flow, when known.
    """

    volumes: np.ndarray | None
    beamlets: tuple[Beamlet, ...] = ()
    flow_map: Callable[[np.ndarray, int, int], np.ndarray] | None = None
    z_range_um: tuple[float, float] | None = None
    """z extent of the beamlets at t₀, µm (None: through the whole volume)."""
    crossings_um: np.ndarray | None = None
    """(N, 3) µm: points where two beamlet families cross at t₀ (crossing layouts), point-like features."""
    _masks: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    def displacement_um(self, points_um: np.ndarray, i: int = 0, j: int = 1) -> np.ndarray:
        """Displacement (N, 3) µm from instant ``i`` to ``j`` of points (N, 3) µm at instant ``i``."""
        if self.flow_map is None:
            raise ValueError("this truth has no flow map (a real recording): no true displacement")
        points = np.asarray(points_um, dtype=np.float64)
        return self.flow_map(points, i, j) - points

    @property
    def fwhm_um(self) -> float:
        """Mean nominal beamlet FWHM, µm (NaN without beamlets)."""
        return float(np.mean([b.fwhm_um for b in self.beamlets])) if self.beamlets else float("nan")

    def point_features_um(self, grid: EvalGrid) -> np.ndarray:
        """Point-like features at t₀, (N, 3) µm: the crossings and the beamlet ends lying inside the box by
        more than two FWHMs (an end within that of a face, or a beamlet through the volume, has none)."""
        points = [] if self.crossings_um is None else [np.asarray(self.crossings_um, dtype=float).reshape(-1, 3)]
        (_, _), (_, _), (z_lo, z_hi) = grid.bounds_um
        margin = 2 * self.fwhm_um
        for b in self.beamlets:
            extent = b.z_range_um if b.z_range_um is not None else self.z_range_um
            for z in extent if extent is not None else ():
                if z_lo + margin < z < z_hi - margin:
                    x, y = b.centre_um(z)
                    points.append(np.array([[float(x), float(y), float(z)]]))
        return np.concatenate(points) if points else np.zeros((0, 3))

    def beamlet_mask(self, instant: int, grid: EvalGrid) -> np.ndarray:
        """Voxels where the truth exceeds 10 % of its maximum, dilated by half a FWHM (bool, [z, y, x])."""
        if instant not in self._masks:
            if self.volumes is None:
                raise ValueError("a beamlet mask needs ground-truth volumes")
            volume = self.volumes[instant]
            core = volume > MASK_LEVEL * float(volume.max())
            radius = 0.5 * self.fwhm_um if self.beamlets else 0.0
            if radius > 0 and core.any():
                distance = ndimage.distance_transform_edt(~core, sampling=grid.spacing_um[::-1])
                core = distance <= radius
            self._masks[instant] = core
        return self._masks[instant]
