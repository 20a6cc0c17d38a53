"""Shift-and-add projector: forward A·x and adjoint Aᵀ·y of all 19 views (docs/architecture.md §4)."""

from __future__ import annotations

import numpy as np

from bench.simulation.beamlets import BeamletArray
from bench.core.geometry import FIMicGeometry
from bench.recon.projector import ShiftAddProjector


class ShiftAddProjection:
    """A volume of the six beamlets on the projector's isotropic grid, EIs binned 8× or 4×."""

    params = [8, 4]
    param_names = ["binning"]

    def setup(self, binning: int) -> None:
        geometry = FIMicGeometry.default().binned(binning)
        nz = round(1800.0 / geometry.um_per_px)  # isotropic voxels over the 1800 µm depth
        self.projector = ShiftAddProjector(geometry, nz)
        points = self.projector.grid.points_um()
        self.volume = BeamletArray.grid().intensity(points).astype(np.float32)
        self.images = self.projector.forward(self.volume)  # also loads the compiled kernels
        self.projector.adjoint(self.images)

    def time_forward(self, binning: int) -> None:
        self.projector.forward(self.volume)

    def time_adjoint(self, binning: int) -> None:
        self.projector.adjoint(self.images)


class CubeProjection:
    """A random volume of n³ voxels into 19 EIs of n² px (``projector_timing.py``'s 128³ and 256³ rows)."""

    params = [128, 256]
    param_names = ["n"]

    def setup(self, n: int) -> None:
        from benchmarks.projector_timing import resampled_geometry

        self.projector = ShiftAddProjector(resampled_geometry(n), n)
        rng = np.random.default_rng(0)
        self.volume = rng.random(self.projector.shape, dtype=np.float32)
        self.images = self.projector.forward(self.volume)
        self.out = np.empty(self.projector.shape, dtype=np.float32)
        self.time_forward_adjoint(n)  # loads the compiled kernels

    def time_forward_adjoint(self, n: int) -> None:
        self.projector.forward(self.volume)
        self.projector.adjoint(self.images, out=self.out)
