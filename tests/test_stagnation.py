"""The stagnation jet (thesis chapter 5): Homann's solution, continuity, no slip, the dataset and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.core.errors import ParameterError
from bench.simulation.flows import StagnationFlow, advect, homann_profile
from bench.core.registry import default_registry

A = 350.0  # strain rate, 1/s (dataset default)


@pytest.fixture(scope="module")
def jet() -> StagnationFlow:
    return StagnationFlow(strain_rate_s=A)


def test_homann_profile_has_the_known_wall_shear_and_solves_the_equation():
    profile = homann_profile()
    assert profile.wall_shear == pytest.approx(1.3120, abs=1e-3)  # Homann (1936)
    assert profile.displacement_thickness == pytest.approx(0.5689, abs=1e-3)
    eta = np.linspace(0.0, 6.0, 601)
    h = 1e-3
    f, df = (a[:, 0] for a in profile.f(eta + 2 * h))  # central differences of the spline itself
    f_m, df_m = (a[:, 0] for a in profile.f(eta + h))
    f_p, df_p = (a[:, 0] for a in profile.f(eta + 3 * h))
    d2f, d3f = (df_p - df_m) / (2 * h), (df_p - 2 * df + df_m) / h**2
    assert np.abs(d3f + 2 * f * d2f - df**2 + 1).max() < 1e-3  # f‴ of a spline with 0.0025 nodes
    value, slope = profile.f(np.array([0.0, 12.0]))
    assert value[0, 0] == pytest.approx(0.0, abs=1e-12) and slope[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert slope[1, 0] == pytest.approx(1.0)


def _box_points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-700, 700, n), rng.uniform(-700, 700, n), rng.uniform(-899, 899, n)])


def test_stagnation_flow_is_divergence_free(jet):
    points = _box_points(400, seed=1)
    grad = np.empty((len(points), 3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-3
        grad[:, :, j] = (jet.velocity_um_s(points + e, 0.0) - jet.velocity_um_s(points - e, 0.0)) / 2e-3
    divergence = np.trace(grad, axis1=1, axis2=2)
    assert np.max(np.abs(divergence) / np.linalg.norm(grad, axis=(1, 2))) < 1e-6
    assert np.median(np.linalg.norm(grad, axis=(1, 2))) > A  # the field really strains


def test_no_slip_at_the_wall_and_inviscid_flow_above_the_boundary_layer(jet):
    wall = np.array([[300.0, -200.0, -900.0], [0.0, 0.0, -900.0], [10.0, 20.0, -950.0]])
    np.testing.assert_array_equal(jet.velocity_um_s(wall, 0.0), 0.0)
    far = np.array([[559.0, 0.0, 0.0], [-300.0, 400.0, 500.0]])  # 900 µm and more above the wall: η > 16
    u = jet.velocity_um_s(far, 0.0)
    delta = jet.boundary_layer_um
    np.testing.assert_allclose(u[:, :2], A * far[:, :2], rtol=1e-9)  # u_r = a·r
    np.testing.assert_allclose(u[:, 2], -2 * A * (far[:, 2] + 900.0 - 0.5689 * delta), rtol=1e-4)
    assert delta == pytest.approx(np.sqrt(1e-6 / A) * 1e6)  # √(ν/a) = 53 µm


def test_displacement_matches_the_thesis_scale(jet):
    """Outer beamlets move 40 µm outwards in Δt = 200 µs; their upper ends 231 µm towards the wall."""
    points = np.array([[500.0, 250.0, 0.0], [500.0, 250.0, 900.0], [500.0, 250.0, -880.0]])
    moved = advect(jet, points, 0.0, 200e-6, max_step_s=50e-6)
    radial = np.hypot(moved[:, 0], moved[:, 1]) - np.hypot(points[:, 0], points[:, 1])
    assert radial[:2] == pytest.approx(40.5, abs=0.1)
    assert radial[2] < 20.0  # inside the boundary layer it lags
    assert moved[1, 2] - 900.0 == pytest.approx(-231.2, abs=0.5)
    np.testing.assert_allclose(advect(jet, moved, 200e-6, 0.0, max_step_s=50e-6), points, atol=1e-6)


def test_stagnation_jet_builds_and_its_truth_moves(tmp_path):
    small = {"grid": 24, "batch_points": 5000, "max_points": 5000}
    path = dataset_store.ensure_dataset("stagnation_jet", root=tmp_path, overrides=small, progress=False)
    meta = json.loads((path / "meta.json").read_text())
    assert meta["times_s"] == [0.0, 200e-6] and meta["flow"]["strain_rate_s"] == A
    assert meta["flow"]["boundary_layer_um"] == pytest.approx(53.45, abs=0.01)
    truth = loading.load_truth(path)
    t0, t1 = truth.volumes.astype(np.float64)
    assert np.abs(t1 - t0).max() > 0.5
    z = np.linspace(-900, 900, 25)[:-1] + 37.5
    # The beamlets' upper ends fall towards the wall: the top slices are empty at t₁.
    assert t0[z > 700].max() > 0.5 and t1[z > 700].max() < 0.01  # voxels 20–26 µm off the axes at 64 µm
    # The true displacement of the engine follows the flow.
    shift = truth.displacement_um(np.array([[500.0, 250.0, 0.0]]))[0]
    assert np.hypot(500 + shift[0], 250 + shift[1]) - np.hypot(500, 250) == pytest.approx(40.5, abs=0.1)


@pytest.mark.parametrize(("overrides", "message"), [
    ({"strain_rate_s": -350.0}, "give strain_rate_s > 0"),
    ({"nu_m2_s": 0.0}, "viscosity"),
])
def test_bad_flow_parameters_raise(overrides, message):
    plugin = default_registry().get("datasets", "stagnation_jet")
    with pytest.raises(ParameterError, match=message):
        plugin().case(plugin.make_params("quick", overrides))
