"""MART, SART and RLD on a small beamlet phantom with exact projections."""

from __future__ import annotations

import numpy as np
import pytest

from bench.recon.classical import ClassicalParams, resample, uniform_level
from bench.recon.holdout import holdout_mask
from bench.core.errors import DatasetError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import EvalGrid, Problem
from bench.recon.projector import ShiftAddProjector
from bench.core.registry import default_registry

GEOMETRY = FIMicGeometry.default().binned(8).subset([1, 3, 6, 8, 10, 12, 14, 17, 19])
NZ = 11
# The eval grid differs from the reconstruction grid (57 × 57 × 11), so resampling is exercised.
EVAL_GRID = EvalGrid(shape=(13, 41, 43))
METHODS = ["mart", "sart", "rld"]


def _beamlets(points_um: np.ndarray, shift_x_um: float = 0.0) -> np.ndarray:
    """3 × 2 Gaussian beamlets along z (docs/architecture.md §3: 500 µm apart, FWHM 90 µm), cut below 1e-3."""
    sigma = 90.0 / 2.3548
    field = np.zeros(points_um.shape[:-1])
    for cx in (-500.0, 0.0, 500.0):
        for cy in (-250.0, 250.0):
            d2 = (points_um[..., 0] - cx - shift_x_um) ** 2 + (points_um[..., 1] - cy) ** 2
            field += np.exp(-d2 / (2 * sigma**2))
    field[field < 1e-3] = 0
    return field.astype(np.float32)


def _truth(shifts_um=(0.0,)) -> np.ndarray:
    """The phantom on the eval grid, (instants, nz, ny, nx): what the test (never the method) compares with."""
    return np.stack([_beamlets(EVAL_GRID.points_um(), s) for s in shifts_um])


def _problem(shifts_um=(0.0,), psf_sigma_px: float = 0.0) -> tuple[Problem, ShiftAddProjector, np.ndarray]:
    projector = ShiftAddProjector(GEOMETRY, NZ, psf_sigma_px=psf_sigma_px)
    phantoms = np.stack([_beamlets(projector.grid.points_um(), s) for s in shifts_um])
    images = np.stack([projector.forward(p) for p in phantoms])
    problem = Problem("beamlets", GEOMETRY, images, np.arange(len(shifts_um)) * 0.1, EVAL_GRID)
    return problem, projector, phantoms


class Recorder:
    """A monitor that keeps every iterate handed to it (volumes or a function returning them)."""

    def __init__(self) -> None:
        self.iterates: list[tuple[int, np.ndarray]] = []

    def __call__(self, iteration, volumes) -> None:
        self.iterates.append((iteration, volumes() if callable(volumes) else np.array(volumes)))


def _method(name: str, **overrides):
    """The quick method on the phantom's grid; every pixel fitted unless ``holdout_fraction`` says otherwise."""
    cls = default_registry().get("methods", name)
    return cls(cls.make_params("quick", {"nz": NZ, "holdout_fraction": 0.0, **overrides}))


def _nrmse(volume: np.ndarray, truth: np.ndarray) -> float:
    """RMSE / range of the truth, in the truth's own intensity scale."""
    return float(np.sqrt(np.mean((volume - truth) ** 2)) / (truth.max() - truth.min()))


@pytest.fixture(scope="module")
def problem():
    return _problem()


@pytest.fixture(scope="module")
def monitored(problem):
    out = {}
    for name in METHODS:
        recorder = Recorder()
        out[name] = (_method(name, iterations=12, eval_every=4).reconstruct(problem[0], monitor=recorder), recorder)
    return out


@pytest.fixture(scope="module")
def results(monitored):
    return {name: recon for name, (recon, _) in monitored.items()}


@pytest.mark.parametrize("name", METHODS)
def test_recovers_the_phantom_better_than_the_uniform_start(problem, monitored, name):
    prob, projector, _ = problem
    reconstruction, recorder = monitored[name]
    assert reconstruction.volumes.shape == (1, *EVAL_GRID.shape)
    truth = _truth()[0]
    uniform = resample(np.full(projector.shape, uniform_level(projector, prob.images[0]), np.float32),
                       projector.grid, EVAL_GRID)
    assert _nrmse(reconstruction.volumes[0], truth) < 0.25 * _nrmse(uniform, truth)
    # Iterates go to the monitor at the cadence, the last one being the returned volumes.
    assert [i for i, _ in recorder.iterates] == [0, 4, 8, 12]
    errors = [_nrmse(v[0] * truth.max() / v[0].max(), truth) for _, v in recorder.iterates]
    assert errors[-1] < 0.5 * errors[0]
    np.testing.assert_array_equal(recorder.iterates[-1][1], reconstruction.volumes)


@pytest.mark.parametrize("name", ["sart", "rld"])
def test_residual_decreases_monotonically_on_consistent_data(results, name):
    residual = results[name].history.residual.to_numpy()
    assert np.all(np.diff(residual) <= 0)
    assert residual[-1] < 0.05 * residual[0]


def test_history_is_tidy(results):
    for name, reconstruction in results.items():
        history = reconstruction.history
        assert list(history.columns) == ["instant", "iteration", "wall_s", "residual", "heldout_error"]
        assert history.heldout_error.isna().all()  # no pixel held out
        assert history.iteration.tolist() == list(range(13))
        assert np.all(np.diff(history.wall_s) >= 0)
        assert reconstruction.iterations == 12
        assert reconstruction.info["recon_shape"] == [NZ, 57, 57]


@pytest.mark.parametrize("name", METHODS)
def test_outputs_are_non_negative_on_noisy_data(problem, name):
    prob, _, _ = problem
    rng = np.random.default_rng(2)
    noisy = np.clip(prob.images + rng.normal(0, 0.05 * prob.images.max(), prob.images.shape), 0, None)
    noisy_problem = Problem("noisy", GEOMETRY, noisy.astype(np.float32), prob.times_s, EVAL_GRID)
    reconstruction = _method(name, iterations=4).reconstruct(noisy_problem)
    assert reconstruction.volumes.min() >= 0
    assert np.isfinite(reconstruction.volumes).all()


def test_instants_are_reconstructed_independently_in_lockstep():
    prob, _, _ = _problem(shifts_um=(0.0, 40.0))
    calls = []
    recorder = Recorder()
    reconstruction = _method("sart", iterations=3, eval_every=1).reconstruct(prob, progress=lambda d, t: calls.append((d, t)),
                                                               monitor=recorder)
    assert calls == [(d, 3) for d in range(1, 4)]
    assert reconstruction.history.groupby("instant").size().tolist() == [4, 4]
    assert [i for i, _ in recorder.iterates] == [0, 1, 2, 3]
    assert all(v.shape == (2, *EVAL_GRID.shape) for _, v in recorder.iterates)
    truths = _truth((0.0, 40.0))
    for instant in range(2):
        truth = truths[instant]
        other = truths[1 - instant]
        volume = reconstruction.volumes[instant]
        assert _nrmse(volume, truth) < _nrmse(volume, other)


def test_rld_with_the_psf_of_the_data_deblurs():
    """Blurred EIs: modelling the PSF restores the beamlet peak; ignoring it leaves the blur."""
    prob, _, _ = _problem(psf_sigma_px=1.0)
    with_psf = _method("rld", iterations=15, psf_sigma_px=1.0).reconstruct(prob)
    without = _method("rld", iterations=15).reconstruct(prob)
    assert with_psf.info["psf_sigma_px"] == 1.0
    truth = _truth()[0]
    assert _nrmse(with_psf.volumes[0], truth) < 0.5 * _nrmse(without.volumes[0], truth)
    assert abs(with_psf.volumes.max() - truth.max()) < 0.5 * abs(without.volumes.max() - truth.max())


def test_time_budget_stops_early(problem):
    recorder = Recorder()
    reconstruction = _method("rld", iterations=50, time_budget_s=1e-9, eval_every=10).reconstruct(
        problem[0], monitor=recorder)
    assert reconstruction.iterations == 1
    assert reconstruction.info["stopped_by_time_budget"] is True
    assert reconstruction.history.iteration.tolist() == [0, 1]
    assert [i for i, _ in recorder.iterates] == [0, 1]  # the last state is always handed to the monitor


def test_mart_start_zeroes_voxels_behind_dark_pixels(problem):
    prob, projector, phantoms = problem
    mart = _method("mart")
    start, _ = mart.start(projector, prob.images[0], None)
    dark = projector.adjoint((prob.images[0] <= 0).astype(np.float32)) > 0
    assert np.all(start[dark] == 0) and np.all(start[~dark & (projector.ones_adjoint > 0)] > 0)
    assert np.all(phantoms[0][dark] == 0)  # MLOS removes only voxels that must be empty


def test_images_that_do_not_match_the_geometry_are_refused(problem):
    prob, _, _ = problem
    wrong = Problem("wrong", FIMicGeometry.default().binned(4).subset(GEOMETRY.view_numbers),
                    prob.images, prob.times_s, EVAL_GRID)
    with pytest.raises(DatasetError, match="bin"):
        _method("sart").reconstruct(wrong)


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("mart", {"iterations": 0}),
        ("mart", {"relaxation": -0.5}),
        ("mart", {"relaxation": 1.5}),
        ("sart", {"relaxation": 2.0}),
        ("sart", {"eval_every": 0}),
        ("sart", {"nz": 0}),
        ("rld", {"time_budget_s": 0}),
        ("rld", {"psf_sigma_px": -1}),
        ("rld", {"relaxation": float("nan")}),
        ("rld", {"iterations": "many"}),
        ("rld", {"unknown": 1}),
    ],
)
def test_bad_parameters_raise(name, overrides):
    cls = default_registry().get("methods", name)
    with pytest.raises(ParameterError):
        cls.make_params("paper", overrides)


def test_params_profiles_and_registration():
    registry = default_registry()
    for name in METHODS:
        cls = registry.get("methods", name)
        assert cls.name == name and cls.description
        assert issubclass(cls.Params, ClassicalParams)
        for profile in ("quick", "paper"):
            params = cls.make_params(profile)
            assert params.iterations >= 1 and params.nz is None
        assert cls.make_params("quick").iterations <= cls.make_params("paper").iterations  # maxima: a stop ends it


def test_resample_is_exact_for_a_linear_field():
    source = EvalGrid(shape=(9, 12, 10), bounds_um=((-100.0, 100.0), (-60.0, 60.0), (-90.0, 90.0)))
    target = EvalGrid(shape=(5, 7, 6), bounds_um=((-70.0, 70.0), (-40.0, 40.0), (-60.0, 60.0)))

    def field(points):
        return 2.0 + 0.01 * points[..., 0] - 0.02 * points[..., 1] + 0.03 * points[..., 2]

    resampled = resample(field(source.points_um()), source, target)
    np.testing.assert_allclose(resampled, field(target.points_um()), rtol=1e-5)
    np.testing.assert_array_equal(resample(field(source.points_um()), source, source),
                                  field(source.points_um()).astype(np.float32))
    far = EvalGrid(shape=(2, 2, 2), bounds_um=((500.0, 600.0), (500.0, 600.0), (500.0, 600.0)))
    assert np.all(resample(field(source.points_um()), source, far) == 0)


@pytest.mark.parametrize("name", METHODS)
def test_held_out_pixels_do_not_enter_the_fit(problem, name):
    """Whatever a held-out pixel holds, the iterates are the same: only the kept pixels are fitted."""
    prob, projector, _ = problem
    images = prob.images[0]
    keep = (~holdout_mask(images, 0.1, seed=1)).astype(np.float32)
    spoilt = np.where(keep > 0, images, 10 * images.max()).astype(np.float32)
    method = _method(name)
    runs = []
    for b in (images, spoilt):
        volume, state = method.start(projector, b, keep)
        for _ in range(3):
            volume = method.iterate(projector, volume, b, state)
        runs.append(volume)
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-5, atol=1e-6 * float(runs[0].max()))


@pytest.mark.parametrize("name", ["sart", "rld"])
def test_the_held_out_pixels_choose_the_returned_iterate_and_stop_the_run(problem, name):
    """On noisy images the held-out error turns up (the fit follows the noise); the method stops `patience`
    iterations after its minimum and returns that iterate, scored by the monitor at its own iteration."""
    prob, _, _ = _problem(shifts_um=(0.0, 40.0))
    rng = np.random.default_rng(5)
    noisy = np.clip(prob.images + rng.normal(0, 0.1 * prob.images.max(), prob.images.shape), 0, None)
    noisy_problem = Problem("noisy", GEOMETRY, noisy.astype(np.float32), prob.times_s, EVAL_GRID)
    recorder = Recorder()
    recon = _method(name, iterations=200, holdout_fraction=0.07, patience=3, eval_every=50,
                    holdout_tolerance=0.0).reconstruct(
        noisy_problem, monitor=recorder)
    mean_error = recon.history.groupby("iteration").heldout_error.mean()
    best = int(mean_error.idxmin())
    assert recon.info["best_iteration"] == best and recon.info["stopped_by_heldout_pixels"]
    assert recon.iterations == best + 3 < 200
    scored = dict(recorder.iterates)
    np.testing.assert_array_equal(scored[best], recon.volumes)


@pytest.mark.slow
def test_sart_stops_on_quick_lab_images_within_a_fifth_of_its_oracle_velocity_error(tmp_path):
    """The truth-free stop lands within 20 % of the best velocity error of the scored iterates (the engine's
    oracle), on the quick Poiseuille case under lab imaging (docs/decisions.md: all methods and presets)."""
    import pandas as pd
    from bench import cli

    out = tmp_path / "results"
    assert cli.main(["run", "--profile", "quick", "--methods", "sart", "--datasets", "poiseuille",
                     "--set", "sart.eval_every=1", "--data", str(tmp_path / "data"), "--out", str(out),
                     "--quiet"]) == 0
    row = pd.read_parquet(next(out.glob("quick-*/results.parquet"))).iloc[0]
    assert row["iterations"] < 40  # stopped by the held-out pixels, not by the most iterations
    assert 0 <= row["stop_gap_velocity_pct"] <= 20


# ------------------------------------------------------------------ Tomo-PIV image preparation (MART)
def test_image_preparation_takes_off_the_background_and_keeps_the_peak():
    from bench.recon.image_preparation import tomo_piv_prepared

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:64, :64]
    peak = 1000.0 * np.exp(-((xx - 32) ** 2 + (yy - 32) ** 2) / (2 * 3.0**2))
    images = (50.0 + peak + rng.normal(0, 10, (3, 64, 64))).astype(np.float32)
    prepared = tomo_piv_prepared(images, None, 1.0, 2.0)
    far = np.hypot(xx - 32, yy - 32) > 15
    assert (prepared[:, far] == 0).mean() > 0.99  # the background is empty
    assert prepared[:, 32, 32] == pytest.approx(peak[32, 32] - 50.0, rel=0.1)  # the peak stands on it
    as_recorded = tomo_piv_prepared(images - 60.0, None, 0.0, None)
    assert np.array_equal(as_recorded, np.maximum(images - 60.0, 0))


def test_image_preparation_keeps_held_out_pixels_out_of_the_fitted_ones():
    from bench.recon.image_preparation import tomo_piv_prepared

    rng = np.random.default_rng(1)
    images = rng.uniform(0, 100, (2, 32, 32)).astype(np.float32)
    held_out = rng.random(images.shape) < 0.1
    changed = images.copy()
    changed[held_out] += 1000.0
    a, b = (tomo_piv_prepared(x, held_out, 1.5, 2.0) for x in (images, changed))
    assert np.array_equal(a[~held_out], b[~held_out])  # nothing of a held-out pixel reaches the fit
    above = held_out & (a > 0)  # a held-out pixel keeps its own value, less the fitted pixels' level
    assert above.sum() > 10 and np.allclose((b - a)[above], 1000.0, atol=1e-3)


def test_mart_refuses_a_negative_smoothing_or_threshold():
    cls = default_registry().get("methods", "mart")
    with pytest.raises(ParameterError, match="smoothing_px"):
        cls.make_params(overrides={"smoothing_px": -1})
    with pytest.raises(ParameterError, match="threshold_sigma"):
        cls.make_params(overrides={"threshold_sigma": -0.5})
