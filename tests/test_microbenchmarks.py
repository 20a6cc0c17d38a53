"""pytest-benchmark micro-benchmarks of the hot kernels, each checking what it timed.

Skipped in the normal test run (``--benchmark-skip`` in pyproject); run them with
``pytest --benchmark-only tests/test_microbenchmarks.py`` (see docs/benchmarking.md).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.simulation.beamlets import BeamletArray
from bench.core.geometry import FIMicGeometry
from bench.neural.hash_encoding import HashEncoding
from bench.neural.hash_grid import HashGridLayout
from bench.core.problem import EvalGrid
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry
from bench.simulation.synthesis import SynthesisParams, render_instant
from bench.core.correlation import beamlet_displacements

BEAMLETS = BeamletArray.grid()  # thesis Table 3.2: 3 × 2 beamlets, FWHM 90 µm


@pytest.fixture(scope="module")
def projector() -> ShiftAddProjector:
    """19 views binned 8× (56 px EIs), isotropic voxels (27 µm)."""
    geometry = FIMicGeometry.default().binned(8)
    return ShiftAddProjector(geometry, round(1800.0 / geometry.um_per_px))


def test_projector_forward_and_adjoint(benchmark, projector):
    volume = BEAMLETS.intensity(projector.grid.points_um()).astype(np.float32)
    images = np.random.default_rng(0).random(projector.image_shape).astype(np.float32)

    def forward_and_adjoint():
        return projector.forward(volume), projector.adjoint(images)

    projected, back = benchmark(forward_and_adjoint)
    # ⟨A x, y⟩ = ⟨x, Aᵀ y⟩: the adjoint is the transpose of the forward map.
    lhs = float(np.dot(projected.ravel().astype(np.float64), images.ravel()))
    rhs = float(np.dot(volume.ravel().astype(np.float64), back.ravel()))
    assert lhs == pytest.approx(rhs, rel=1e-5)


def test_mart_iteration(benchmark, projector):
    truth = BEAMLETS.intensity(projector.grid.points_um()).astype(np.float32)
    images = projector.forward(truth)
    cls = default_registry().get("methods", "mart")
    mart = cls(cls.make_params("quick"))
    volume, state = mart.start(projector, images)

    def residual(x: np.ndarray) -> float:
        return float(np.linalg.norm(projector.forward(x) - images) / np.linalg.norm(images))

    start = residual(volume)
    volume = benchmark(mart.iterate, projector, volume, images, state)
    assert residual(volume) < 0.5 * start


@pytest.mark.parametrize("implementation", ["reference", "fast"])
def test_hash_encoding_forward_backward(benchmark, implementation):
    layout = HashGridLayout(levels=8, features=2, log2_table_size=14, coarse_resolution=16, fine_resolution=256)
    torch.manual_seed(0)
    encodings = {name: HashEncoding(layout, name) for name in ("reference", "fast")}
    encodings["fast"].load_state_dict(encodings["reference"].state_dict())
    points = torch.rand(8192, 3, generator=torch.Generator().manual_seed(1))
    weights = torch.randn(8192, layout.n_output_dims, generator=torch.Generator().manual_seed(2))

    def table_gradient(encoding: HashEncoding) -> torch.Tensor:
        encoding.zero_grad(set_to_none=True)
        (encoding(points) * weights).sum().backward()
        return encoding.table.grad

    other = "fast" if implementation == "reference" else "reference"
    expected = table_gradient(encodings[other]).clone()
    gradient = benchmark(table_gradient, encodings[implementation])
    assert torch.allclose(gradient, expected, rtol=1e-4, atol=1e-6)


def test_velocity_of_a_known_shift(benchmark):
    grid = EvalGrid((64, 64, 64))
    shift_um = 30.0
    points = grid.points_um()
    t0 = BEAMLETS.intensity(points).astype(np.float32)
    t1 = BEAMLETS.intensity(points - np.array([shift_um, 0.0, 0.0])).astype(np.float32)
    table = benchmark(beamlet_displacements, t0, t1, grid, BEAMLETS.beamlets, 0.1)
    valid = table[table["valid"]]
    assert len(valid) > 0.9 * len(table)
    assert np.allclose(valid["dx_um"], shift_um, atol=0.1 * grid.spacing_um[0])
    assert np.allclose(valid["u_um_s"], shift_um / 0.1, atol=grid.spacing_um[0])


def test_synthesis_conserves_the_beamlet_intensity(benchmark):
    params = SynthesisParams(batch_points=5000, max_points=5000)
    geometry = FIMicGeometry.default()
    rendering = benchmark(render_instant, BEAMLETS, geometry, params=params)
    # Each view records every point: Σ pixels × s² = Σ_b ∫E dV, once per view.
    recorded_um3 = rendering.sensor.sum() * geometry.um_per_px**2
    expected_um3 = len(geometry.used_views) * sum(BEAMLETS.volume_um3(b) for b in BEAMLETS.beamlets)
    assert recorded_um3 == pytest.approx(expected_um3, rel=1e-9)
