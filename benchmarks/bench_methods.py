"""One iteration (a sweep over all views) of each classical method, MART, SART and RLD."""

from __future__ import annotations

import numpy as np

from bench.core.registry import default_registry

from benchmarks import poiseuille_problem


class ClassicalIteration:
    """The t = 0 images of the in-memory Poiseuille problem, EIs binned 4× (113 px), isotropic voxels."""

    params = ["mart", "sart", "rld"]
    param_names = ["method"]

    def setup(self, name: str) -> None:
        problem = poiseuille_problem(binning=4, grid=32)
        cls = default_registry().get("methods", name)
        self.method = cls(cls.make_params("quick"))
        self.projector = self.method.projector(problem)
        self.images = np.ascontiguousarray(problem.images[0])
        self.volume, self.state = self.method.start(self.projector, self.images)
        self.volume = self.method.iterate(self.projector, self.volume, self.images, self.state)  # compiles

    def time_iteration(self, name: str) -> None:
        self.volume = self.method.iterate(self.projector, self.volume, self.images, self.state)
