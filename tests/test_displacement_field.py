"""A method's own displacement field (``Reconstruction.displacement_um``): checked, interpolated, scored, stored."""

from __future__ import annotations

import types

import numpy as np
import pytest

from bench.core.geometry import FIMicGeometry
from bench.core.motion import DisplacementError, check_displacement, sample_displacement
from bench.core.plugins import Method
from bench.core.problem import EvalGrid, Problem, Reconstruction
from bench.core.truth import Truth
from bench.run.jobs import run_job
from bench.run.plan import Choice
from bench.store.reader import StoredRun
from bench.store.results import ResultStore
from test_metrics import BEAMLETS, beamlet_volume, load_metric

GRID = EvalGrid((16, 64, 64))  # 24 µm lateral voxels, like the quick grid
U_MAX, W_UM_S, HEIGHT, DT = 400.0, 60.0, 1800.0, 0.1


def _u(z: np.ndarray) -> np.ndarray:
    return U_MAX * (1 - (2 * z / HEIGHT) ** 2)


def flow_map(points: np.ndarray, i: int, j: int) -> np.ndarray:
    """Poiseuille u(z) in x and a uniform w: x += u(z)·Δt, z += w·Δt (z of the start point)."""
    moved = np.array(points, dtype=float)
    moved[:, 0] += _u(moved[:, 2]) * (j - i) * DT
    moved[:, 2] += W_UM_S * (j - i) * DT
    return moved


def _case(n_instants: int = 3) -> tuple[Problem, Truth]:
    """Beamlets through the whole depth (a uniform w leaves them in every slice), moved by u(z) per instant."""
    z = GRID.axis_um("z")
    stack = np.stack([np.stack([beamlet_volume(EvalGrid((1, 64, 64)), BEAMLETS, s)[0] for s in _u(z) * k * DT])
                      for k in range(n_instants)])
    geometry = FIMicGeometry.default().binned(8)
    n, size = len(geometry.view_numbers), geometry.ei_size_px
    images = np.zeros((n_instants, n, size, size), np.float32)
    problem = Problem("test", geometry, images, np.arange(n_instants) * DT, GRID, {"volumes": stack})
    return problem, Truth(stack, BEAMLETS, flow_map)


def _true_field(grid: EvalGrid, n_instants: int = 3) -> np.ndarray:
    """The flow map's displacement at ``grid``'s voxel centres, every pair: (pairs, nz, ny, nx, 3) float32."""
    points = grid.points_um().reshape(-1, 3)
    return np.stack([(flow_map(points, i, i + 1) - points).reshape(*grid.shape, 3)
                     for i in range(n_instants - 1)]).astype(np.float32)


def _score(field: np.ndarray | None) -> dict[str, float]:
    problem, truth = _case()
    from bench.scoring.evaluation import Scoring

    volumes = problem.meta["volumes"]
    values, _ = load_metric("velocity")().compute_pair(volumes, Scoring(problem, truth, volumes, field))
    return values


def test_the_true_field_on_a_laterally_coarse_grid_scores_zero_error():
    values = _score(_true_field(EvalGrid((16, 4, 4))))  # u depends on z alone: 4 × 4 laterally is exact
    assert values["velocity_rms_pct"] == pytest.approx(0, abs=1e-4)
    assert values["velocity_w_rms_pct"] == pytest.approx(0, abs=1e-4)
    assert values["velocity_v_rms_pct"] == pytest.approx(0, abs=1e-4)
    assert values["velocity_rejected_frac"] == 0
    assert values["velocity_scored_slices"] == 2 * len(BEAMLETS) * GRID.shape[0]  # the correlation's slices
    assert values["velocity_corr_scored_slices"] == values["velocity_scored_slices"]
    assert values["velocity_corr_rms_pct"] < 1.0 and values["velocity_corr_rms_pct"] > 0  # the volumes' own


def test_a_field_scaled_by_09_gives_the_predicted_error():
    """Every scored slice's u and w are 10 % short: RMS = 10·rms(u(z))/max u(z), w error = 10·w/max u(z)."""
    values = _score(0.9 * _true_field(GRID))
    u = _u(GRID.axis_um("z"))
    assert values["velocity_rms_pct"] == pytest.approx(10 * np.sqrt(np.mean(u**2)) / u.max(), rel=1e-3)
    assert values["velocity_bias_pct"] == pytest.approx(-10 * np.mean(u) / u.max(), rel=1e-3)
    assert values["velocity_w_rms_pct"] == pytest.approx(10 * W_UM_S / u.max(), rel=1e-3)


def test_without_a_field_the_correlation_columns_repeat_the_main_ones_and_w_is_not_measured():
    values = _score(None)
    for stem in ("rms_pct", "bias_pct", "v_rms_pct", "rejected_frac", "scored_slices"):
        assert values[f"velocity_corr_{stem}"] == values[f"velocity_{stem}"]
    assert np.isnan(values["velocity_w_rms_pct"])


def test_a_coarse_field_is_trilinear_between_voxel_centres_and_nearest_beyond():
    grid = EvalGrid((5, 6, 7))
    coefficients = np.array([[0.01, -0.02, 0.03], [0.5, 0.0, -0.1], [0.0, 0.2, 0.04]])  # affine: exact trilinear
    field = (grid.points_um() @ coefficients.T + np.array([1.0, -2.0, 3.0])).astype(np.float32)
    rng = np.random.default_rng(0)
    lo = np.array([grid.axis_um(a)[0] for a in "xyz"])
    hi = np.array([grid.axis_um(a)[-1] for a in "xyz"])
    inside = lo + rng.random((50, 3)) * (hi - lo)
    expected = inside @ coefficients.T + np.array([1.0, -2.0, 3.0])
    assert np.allclose(sample_displacement(field, GRID, inside), expected, atol=1e-3)
    beyond = np.array([[760.0, 0.0, 0.0]])  # past the last x centre: the value there
    clamped = np.array([[hi[0], 0.0, 0.0]]) @ coefficients.T + np.array([1.0, -2.0, 3.0])
    assert np.allclose(sample_displacement(field, GRID, beyond), clamped, atol=1e-3)


@pytest.mark.parametrize("field, message", [
    ([[0.0]], "as list"),
    (np.zeros((2, 16, 64, 64, 3), np.float32), "of shape (2, 16, 64, 64, 3)"),  # two instants: one pair
    (np.zeros((1, 16, 64, 64, 2), np.float32), "of shape"),
    (np.zeros((1, 17, 8, 8, 3), np.float32), "of shape"),  # finer than the eval grid
    (np.zeros((1, 4, 4, 4, 3), np.float64), "as float64"),
    (np.full((1, 4, 4, 4, 3), np.nan, np.float32), "192 NaN or infinite"),
])
def test_a_bad_field_is_refused_naming_the_method(field, message):
    with pytest.raises(DisplacementError, match="method joint") as refused:
        check_displacement(field, 2, GRID, "joint")
    assert message in str(refused.value)


class _Joint(Method):
    """Returns the truth's volumes (leaked by the test's problem) and the field it is handed."""

    name = "joint"
    field: np.ndarray | None = None

    def reconstruct(self, problem, *, progress=None, monitor=None):
        monitor(1, problem.meta["volumes"])
        return Reconstruction(volumes=problem.meta["volumes"], iterations=1, displacement_um=type(self).field)


def _job():
    return types.SimpleNamespace(method=Choice(_Joint, _Joint.make_params()),
                                 dataset=types.SimpleNamespace(name="test"), device="cpu")


def test_the_engine_scores_and_stores_a_reported_field(tmp_path):
    problem, truth = _case()
    _Joint.field = 0.9 * _true_field(EvalGrid((16, 8, 8)))
    result = run_job(_job(), problem, truth, [load_metric("velocity")()], progress=False)
    assert result.columns["status"] == "ok", result.columns["error"]
    assert result.values[0]["velocity_w_rms_pct"] == pytest.approx(_score(_Joint.field)["velocity_w_rms_pct"])
    history = result.tables["history"]
    assert np.isnan(history["velocity_w_rms_pct"]).all()  # iterates carry no field: correlation only
    store = ResultStore(tmp_path / "run")
    store.write_artifacts("job", volumes=result.recon.volumes, truth=truth.volumes, grid=GRID,
                          times_s=problem.times_s, tables=result.tables, columns=result.declared,
                          displacement_um=result.recon.displacement_um)
    stored, grid = StoredRun(tmp_path / "run").job("job").displacement
    assert grid == EvalGrid((16, 8, 8), GRID.bounds_um) and stored.dtype == np.float32
    assert np.allclose(stored, _Joint.field, rtol=1e-3, atol=1e-3)
    assert set(result.tables["velocity"]["source"]) == {"recon", "truth", "field"}


def test_the_engine_fails_a_job_whose_field_is_bad():
    problem, truth = _case()
    _Joint.field = np.full((2, 4, 4, 4, 3), np.nan, np.float32)
    result = run_job(_job(), problem, truth, [load_metric("velocity")()], progress=False)
    assert result.columns["status"] == "failed"
    assert "method joint reported displacement_um with 384 NaN" in result.columns["error"]
