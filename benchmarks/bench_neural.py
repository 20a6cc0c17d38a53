"""Neural fields: hash-encoding forward and backward per implementation, one training iteration per encoding."""

from __future__ import annotations

import torch

from bench.neural.field import seeded_field
from bench.neural.hash_encoding import make_hash_encoding, tcnn_available
from bench.neural.train import ADAM_BETAS, ADAM_EPS, TrainingData, render_pixels
from bench.core.registry import default_registry

from benchmarks import poiseuille_problem

POINTS = 1 << 16  # encoded points per call: 2048 rays × 32 samples
IMPLEMENTATIONS = ["reference", "fast"] + (["tcnn"] if torch.cuda.is_available() and tcnn_available() else [])


class HashEncodingPass:
    """The hash plug-in's paper grid (L = 12, F = 2, T = 2¹⁹; thesis Table 4.3) on 65 536 random points."""

    params = IMPLEMENTATIONS
    param_names = ["implementation"]

    def setup(self, implementation: str) -> None:
        device = "cuda" if implementation == "tcnn" else "cpu"
        layout = default_registry().get("methods", "hash").make_params("paper").layout()
        torch.manual_seed(0)
        self.encoding = make_hash_encoding(layout, implementation).to(device)
        self.points = torch.rand(POINTS, 3, device=device)
        self.weights = torch.randn(POINTS, layout.n_output_dims, device=device)
        self.time_forward_backward(implementation)  # compiles the kernels

    def time_forward(self, implementation: str) -> None:
        with torch.no_grad():
            self.encoding(self.points)

    def time_forward_backward(self, implementation: str) -> None:
        self.encoding.zero_grad(set_to_none=True)
        (self.encoding(self.points) * self.weights).sum().backward()


class TrainingIteration:
    """One Adam step of a method's paper network (``hash``: Table 4.3, ``fourier``: 12 × 400 MLP) on the
    in-memory problem: 256 random rays × 32 samples, squared error to the pixels.

    The step of :func:`bench.neural.train.train_field` without its periodic
    evaluation: draw rays over all views and instants, render them
    (:func:`bench.neural.train.render_pixels`), back-propagate, step.
    """

    params = ["hash", "fourier"]
    param_names = ["method"]
    rays = 256
    samples = 32

    def setup(self, name: str) -> None:
        problem = poiseuille_problem(binning=8, grid=32)
        cls = default_registry().get("methods", name)
        method = cls(cls.make_params("paper"))
        p = method.params
        make_encoding, _ = method.encoding()
        self.data = TrainingData.from_problem(problem, torch.device("cpu"))
        self.field = seeded_field(make_encoding, p.depth, p.width, problem.eval_grid.bounds_um, p.seed)
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=p.learning_rate, betas=ADAM_BETAS,
                                          eps=ADAM_EPS)
        self.generator = torch.Generator().manual_seed(p.seed)
        self.time_iteration(name)

    def time_iteration(self, name: str) -> None:
        data, generator = self.data, self.generator
        instants = torch.randint(data.n_instants, (self.rays,), generator=generator)
        pixels = data.train_pixels[torch.randint(len(data.train_pixels), (self.rays,), generator=generator)]
        predicted = render_pixels(self.field, data, pixels, instants, self.samples, generator)
        loss = ((predicted - data.targets[instants, pixels]) ** 2).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
