"""The regularised solvers on PyLops/PyProximal: the adapted operator, the held-out rule, TV, CGLS, OSEM, SIRT.

The small problems use the eval grid of the projector itself, so a returned
volume is the method's iterate and the test can project it again.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pylops.utils import dottest

from bench.core.errors import ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import EvalGrid, Problem
from bench.core.registry import default_registry
from bench.recon.holdout import (EarlyStopping, above_noise, heldout_error, heldout_noise_floor, holdout_mask,
                                 noise_variance_model)
from bench.recon.operator import FIMicOperator, sirt_scaled
from bench.recon.projector import ShiftAddProjector

GEOMETRY = FIMicGeometry.default().binned(8)  # all 19 views: OSEM scores a quarter of them
NZ = 15
PROJECTOR = ShiftAddProjector(GEOMETRY, NZ)
GRID = EvalGrid(PROJECTOR.shape, PROJECTOR.grid.bounds_um)  # the reconstruction grid: no resampling
METHODS = ["tv", "cgls", "osem", "sirt"]
NON_NEGATIVE = ["tv", "osem", "sirt"]  # CGLS is unconstrained
PHOTONS_PEAK = 30.0


def _beamlets(shift_x_um: float) -> np.ndarray:
    """3 × 2 Gaussian beamlets along z (FWHM 90 µm, 500 µm apart), moved along x by ``shift_x_um``."""
    points = GRID.points_um()
    sigma = 90.0 / 2.3548
    field = np.zeros(GRID.shape)
    for cx in (-500.0, 0.0, 500.0):
        for cy in (-250.0, 250.0):
            field += np.exp(-((points[..., 0] - cx - shift_x_um) ** 2 + (points[..., 1] - cy) ** 2) / (2 * sigma**2))
    return field.astype(np.float32)


def _noisy_problem(shifts_um=(0.0, 30.0), seed: int = 4) -> tuple[Problem, np.ndarray]:
    """Poisson EIs of about ``PHOTONS_PEAK`` photons at the brightest pixel; returns the problem and the truth."""
    truth = np.stack([_beamlets(s) for s in shifts_um])
    clean = np.stack([PROJECTOR.forward(v) for v in truth])
    rng = np.random.default_rng(seed)
    images = rng.poisson(clean * (PHOTONS_PEAK / clean.max())).astype(np.float32)
    return Problem("noisy", GEOMETRY, images, np.arange(len(shifts_um)) * 0.1, GRID), truth


def _method(name: str, **overrides):
    cls = default_registry().get("methods", name)
    return cls(cls.make_params("quick", {"nz": NZ, **overrides} if name not in ("backprojection", "zsmear")
                               else overrides))


class Recorder:
    """A monitor keeping every (iteration, volumes) handed to it."""

    def __init__(self) -> None:
        self.iterates: list[tuple[int, np.ndarray]] = []

    def __call__(self, iteration, volumes) -> None:
        self.iterates.append((iteration, volumes() if callable(volumes) else np.array(volumes)))


def _masks(problem: Problem, params) -> list[np.ndarray]:
    """The held-out pixels the frame draws for every instant (seed + instant)."""
    return [holdout_mask(b, params.holdout_fraction, params.holdout_seed + i) for i, b in enumerate(problem.images)]


def _best_scaled_heldout_error(volume: np.ndarray, images: np.ndarray, mask: np.ndarray) -> float:
    """Held-out error of α·A·x with the α that fits the held-out pixels best (a fair chance for an unscaled x)."""
    prediction = PROJECTOR.forward(volume).astype(np.float64)
    p, b = prediction[mask], images[mask].astype(np.float64)
    alpha = float(p @ b / (p @ p)) if p @ p > 0 else 0.0
    return heldout_error(alpha * prediction, images, mask)


def _scaled_nrmse(volume: np.ndarray, truth: np.ndarray) -> float:
    """min over α of ‖α·x − t‖ / ‖t‖: volume error independent of the intensity scale."""
    v, t = volume.astype(np.float64).ravel(), truth.astype(np.float64).ravel()
    alpha = float(v @ t / (v @ v)) if v @ v > 0 else 0.0
    return float(np.linalg.norm(alpha * v - t) / np.linalg.norm(t))


@pytest.fixture(scope="module")
def noisy():
    return _noisy_problem()


@pytest.fixture(scope="module")
def runs(noisy):
    problem, _ = noisy
    out = {}
    for name in METHODS:
        recorder = Recorder()
        method = _method(name)
        out[name] = (method, method.reconstruct(problem, monitor=recorder), recorder)
    return out


# ------------------------------------------------------------------ the operator

@pytest.mark.parametrize("psf", ["none", "fixed", "per view and slice"])
@pytest.mark.parametrize("weighted", [False, True])
def test_the_adapted_operator_passes_pylops_dot_test(psf, weighted):
    sigma = {"none": 0.0, "fixed": 1.0,
             "per view and slice": np.linspace(0.3, 1.5, len(GEOMETRY.used_views) * NZ).reshape(-1, NZ)}[psf]
    projector = ShiftAddProjector(GEOMETRY, NZ, psf_sigma_px=sigma)
    weights = (~holdout_mask(np.zeros(projector.image_shape), 0.2, 1)).astype(np.float32) if weighted else None
    op = FIMicOperator(projector, weights)
    assert op.shape == (math.prod(projector.image_shape), math.prod(projector.shape))
    np.random.seed(3)  # dottest draws its vectors from numpy's global generator
    # float32 sums over ~10⁴ terms: agreement to 1e-4, not double precision's 1e-6.
    assert dottest(op, rtol=1e-4)
    x = np.random.rand(op.shape[1]).astype(np.float32)
    expected = projector.forward(x.reshape(projector.shape)) * (1 if weights is None else weights)
    np.testing.assert_allclose(op.matvec(x).reshape(op.dimsd), expected, rtol=1e-6)
    np.testing.assert_array_equal(op.last_projection, projector.forward(x.reshape(projector.shape)))


def test_the_sirt_scaled_operator_has_norm_at_most_one():
    weights = (~holdout_mask(np.zeros(PROJECTOR.image_shape), 0.1, 2)).astype(np.float32)
    for w in (None, weights):
        scaled, col, row = sirt_scaled(FIMicOperator(PROJECTOR, w))
        np.random.seed(5)
        assert dottest(scaled, rtol=1e-4)
        x = np.random.rand(scaled.shape[1]).astype(np.float32)
        for _ in range(40):  # power iteration on BᵀB
            x = scaled.rmatvec(scaled.matvec(x))
            x /= np.linalg.norm(x)
        assert np.linalg.norm(scaled.matvec(x)) <= 1 + 1e-3
        assert col.shape == PROJECTOR.shape and row.shape == PROJECTOR.image_shape
        assert (col >= 0).all() and (row >= 0).all()


def test_bad_pixel_weights_are_refused():
    for weights in (np.ones((2, 3, 3)), -np.ones(PROJECTOR.image_shape), np.full(PROJECTOR.image_shape, np.nan)):
        with pytest.raises(ParameterError, match="pixel weights"):
            FIMicOperator(PROJECTOR, weights)


def test_reuse_last_returns_the_kept_projection_for_an_unchanged_volume():
    op = FIMicOperator(PROJECTOR, reuse_last=True)
    x = np.random.default_rng(0).random(op.shape[1]).astype(np.float32)
    first = op.matvec(x)
    kept = op.last_projection
    np.testing.assert_array_equal(op.matvec(x.copy()), first)
    assert op.last_projection is kept
    y = x.copy()
    y[0] += 1
    op.matvec(y)
    assert op.last_projection is not kept


# ------------------------------------------------------------------ the held-out rule

def test_holdout_mask_holds_out_the_same_count_in_every_view_and_is_seeded():
    images = np.zeros((2, 5, 12, 10))
    mask = holdout_mask(images, 0.07, seed=3)
    assert mask.shape == images.shape and mask.dtype == bool
    assert (mask.sum(axis=(2, 3)) == round(0.07 * 120)).all()
    np.testing.assert_array_equal(mask, holdout_mask(images, 0.07, seed=3))
    assert not np.array_equal(mask, holdout_mask(images, 0.07, seed=4))
    assert not np.array_equal(mask[0, 0], mask[0, 1])  # each view draws its own pixels
    assert (holdout_mask(images[0], 0.25, seed=0).sum(axis=(1, 2)) == 30).all()
    assert not holdout_mask(images[0], 0.0).any()


@pytest.mark.parametrize(("shape", "fraction"), [((12, 10), 0.1), ((3, 12, 10), 1.0), ((3, 12, 10), -0.1),
                                                 ((3, 12, 10), float("nan"))])
def test_holdout_mask_refuses_bad_input(shape, fraction):
    with pytest.raises(ParameterError):
        holdout_mask(np.zeros(shape), fraction)


def test_heldout_error_is_one_for_zero_and_zero_for_the_measured_pixels():
    rng = np.random.default_rng(1)
    images = rng.random((3, 8, 8)).astype(np.float32) + 0.1
    mask = holdout_mask(images, 0.2, seed=0)
    assert heldout_error(np.zeros_like(images), images, mask) == pytest.approx(1.0)
    assert heldout_error(images.copy(), images, mask) == 0.0
    wrong_elsewhere = np.where(mask, images, 0)  # only the held-out pixels count
    assert heldout_error(wrong_elsewhere, images, mask) == 0.0
    assert heldout_error(2 * images, images, mask) == pytest.approx(1.0)
    assert math.isnan(heldout_error(images, images, np.zeros_like(mask)))


def test_early_stopping_keeps_the_minimum_and_stops_after_patience():
    stopping = EarlyStopping(patience=3)
    errors = [0.9, 0.6, 0.5, 0.55, float("nan"), 0.52, 0.7, 0.4]
    news, stops = [], []
    for iteration, error in enumerate(errors):
        news.append(stopping.update(iteration, error))
        stops.append(stopping.should_stop)
    assert news == [True, True, True, False, False, False, False, True]
    assert stops == [False, False, False, False, False, True, True, False]
    assert stopping.best_iteration == 7 and stopping.best_error == 0.4
    assert not EarlyStopping().should_stop
    lenient = EarlyStopping(patience=2, min_delta=0.1)
    assert [lenient.update(i, e) for i, e in enumerate([1.0, 0.95, 0.85])] == [True, False, True]
    for bad in ({"patience": 0}, {"min_delta": -1.0}, {"min_delta": float("inf")}):
        with pytest.raises(ParameterError):
            EarlyStopping(**bad)


# ------------------------------------------------------------------ the methods

@pytest.mark.parametrize("name", METHODS)
def test_beats_the_start_and_back_projection_on_held_out_pixels_and_the_truth(noisy, runs, name):
    problem, truth = noisy
    method, recon, _ = runs[name]
    assert recon.volumes.shape == (2, *GRID.shape) and np.isfinite(recon.volumes).all()
    if name in NON_NEGATIVE:
        assert recon.volumes.min() >= 0
    backprojection = _method("backprojection").reconstruct(problem).volumes
    history = recon.history
    for instant, mask in enumerate(_masks(problem, method.params)):
        images = problem.images[instant]
        volume = recon.volumes[instant]
        error = heldout_error(PROJECTOR.forward(volume), images, mask)
        start = history[(history.instant == instant)].heldout_error.iloc[0]
        assert error < 0.9 * start, (instant, error, start)
        assert error < _best_scaled_heldout_error(backprojection[instant], images, mask)
        assert _scaled_nrmse(volume, truth[instant]) < 0.8 * _scaled_nrmse(backprojection[instant], truth[instant])


@pytest.mark.parametrize("name", METHODS)
def test_the_returned_iterate_is_the_argmin_of_the_held_out_error(noisy, runs, name):
    problem, _ = noisy
    method, recon, recorder = runs[name]
    history, info = recon.history, recon.info
    assert list(history.columns) == ["instant", "iteration", "wall_s", "residual", "heldout_error", "weight",
                                     "heldout_above_noise"]
    assert history.heldout_above_noise.isna().all() and info["heldout_noise_floor"] is None  # off by default
    chosen = info["weight"]
    rows = history[history.weight.isna()] if chosen is None else history[history.weight == chosen]
    mean = rows.groupby("iteration").heldout_error.mean()  # one iteration for all instants
    rule = EarlyStopping(method.params.patience, tolerance=method.params.holdout_tolerance)
    for iteration, error in mean.items():  # the rule replayed: the latest iterate within 1 % of the lowest
        rule.update(iteration - rows.iteration.min(), error)
    assert rule.best_iteration == info["best_iteration"]
    if name != "tv":  # TV's chosen weight creeps down within 1 % to the cap here; the others stop by the rule
        assert rule.should_stop and info["best_iteration"] < method.params.iterations
    assert info["heldout_error"] == pytest.approx(mean.min())
    returned = rows.iteration.min() + info["best_iteration"]
    for instant, mask in enumerate(_masks(problem, method.params)):
        # OSEM scores the views of its first subset, the ones its own work projects exactly (osem.py).
        views = np.arange(0, len(GEOMETRY.used_views), method.params.subsets) if name == "osem" else slice(None)
        exact = heldout_error(PROJECTOR.forward(recon.volumes[instant])[views], problem.images[instant][views],
                              mask[views])
        own = rows[(rows.instant == instant) & (rows.iteration == returned)]
        assert exact == pytest.approx(own.heldout_error.item(), rel=1e-3)
    if name == "tv":  # the weakest weight whose best held-out error lies within the tolerance of the lowest
        mean_best = history.groupby(["weight", "iteration"]).heldout_error.mean().groupby("weight").min()
        within = mean_best[mean_best <= mean_best.min() * (1 + method.params.weight_tolerance)]
        assert len(info["weights_tried"]) == 4 and chosen == within.index.min()
    # The monitor's iterations increase; the last iterate handed over is the returned volume.
    iterations = [i for i, _ in recorder.iterates]
    assert iterations == sorted(set(iterations)) and iterations[-1] == recon.iterations
    np.testing.assert_array_equal(recorder.iterates[-1][1], recon.volumes)
    assert recon.iterations == history.iteration.max()


@pytest.mark.parametrize("name", METHODS)
def test_the_solvers_projection_is_the_projection_of_its_iterate(noisy, name):
    """The held-out score reuses the solver's own projections; they must equal A·x of the iterate."""
    problem, _ = noisy
    method = _method(name)
    images = problem.images[0]
    weights = (~holdout_mask(images, 0.07, 0)).astype(np.float32)
    candidate = method.candidates()[1] if name == "tv" else None
    solver = method.solver(PROJECTOR, images, weights, candidate)
    for _ in range(4):
        solver.step()
        expected = PROJECTOR.forward(solver.volume)[getattr(solver, "scored_views", slice(None))]
        np.testing.assert_allclose(solver.projection(), expected, rtol=1e-3, atol=1e-4 * expected.max())


def test_every_method_costs_two_projector_calls_per_iteration(noisy, monkeypatch):
    problem, _ = noisy
    images = problem.images[0]
    weights = (~holdout_mask(images, 0.07, 0)).astype(np.float32)
    counts = {"forward": 0, "adjoint": 0}
    for kind in counts:
        original = getattr(ShiftAddProjector, kind)

        def counted(self, *args, _original=original, _kind=kind, **kwargs):
            counts[_kind] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(ShiftAddProjector, kind, counted)
    for name in METHODS:
        method = _method(name)
        solver = method.solver(PROJECTOR, images, weights, method.candidates()[0])
        solver.projection()
        steps = 3
        for kind in counts:
            counts[kind] = 0
        for _ in range(steps):
            solver.step()
            solver.projection()
        # OSEM's subsets are projectors of their own views: one forward and one adjoint per subset.
        per_call = method.params.subsets if name == "osem" else 1
        assert counts == {"forward": steps * per_call, "adjoint": steps * per_call}, name


def test_the_time_budget_stops_after_one_iteration(noisy):
    problem, _ = noisy
    for name in METHODS:
        recorder = Recorder()
        recon = _method(name, time_budget_s=1e-9, iterations=50).reconstruct(problem, monitor=recorder)
        assert recon.info["stopped_by_time_budget"] is True, name
        assert recon.iterations == 1 and recon.history.iteration.tolist() == [0, 0, 1, 1], name
        assert len(recon.info["weights_tried"]) == 1
        np.testing.assert_array_equal(recorder.iterates[-1][1], recon.volumes)


def test_without_held_out_pixels_every_iteration_runs_and_the_last_is_returned(noisy):
    problem, _ = noisy
    recon = _method("cgls", holdout_fraction=0.0, iterations=6).reconstruct(problem)
    assert recon.iterations == 6 and recon.info["best_iteration"] == 6
    assert recon.history.heldout_error.isna().all()
    residual = recon.history[recon.history.instant == 0].residual.to_numpy()
    assert np.all(np.diff(residual) <= 1e-6)  # CGLS's residual falls monotonically


def test_osem_with_one_subset_is_ml_em(noisy):
    problem, _ = noisy
    osem = _method("osem", subsets=1, holdout_fraction=0.0, iterations=3).reconstruct(problem)
    for instant, images in enumerate(problem.images):
        x = np.where(PROJECTOR.ones_adjoint > 0, images.sum() / PROJECTOR.ones_forward.sum(), 0).astype(np.float32)
        for _ in range(3):  # x ← x·Aᵀ(b / A·x) / Aᵀ·1
            estimate = PROJECTOR.forward(x)
            ratio = np.divide(images, estimate, out=np.zeros_like(estimate), where=estimate > 0)
            x = x * np.divide(PROJECTOR.adjoint(ratio), PROJECTOR.ones_adjoint,
                              out=np.zeros_like(x), where=PROJECTOR.ones_adjoint > 0)
        np.testing.assert_allclose(osem.volumes[instant], x, rtol=1e-4, atol=1e-6 * x.max())


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("tv", {"weights": "a,b"}),
        ("tv", {"weights": "0.1,-1"}),
        ("tv", {"weights": ""}),
        ("tv", {"holdout_fraction": 0.5}),
        ("tv", {"weight_tolerance": -0.1}),
        ("tv", {"weight_tolerance": 1.0}),
        ("cgls", {"holdout_fraction": -0.1}),
        ("cgls", {"patience": 0}),
        ("cgls", {"iterations": 0}),
        ("osem", {"subsets": 0}),
        ("osem", {"time_budget_s": 0}),
        ("sirt", {"relaxation": 2.0}),
        ("sirt", {"eval_every": 0}),
        ("sirt", {"unknown": 1}),
    ],
)
def test_bad_parameters_are_refused(name, overrides):
    with pytest.raises(ParameterError):
        _method(name, **overrides)


def test_osem_takes_one_subset_per_view_when_the_views_are_fewer_than_its_subsets(noisy):
    problem = noisy[0]
    few = Problem("three views", GEOMETRY.subset([9, 10, 11]), problem.images[:, 8:11], problem.times_s, GRID)
    assert few.geometry.view_numbers == (9, 10, 11)
    more = _method("osem", subsets=4, iterations=3, holdout_fraction=0.0).reconstruct(few)
    three = _method("osem", subsets=3, iterations=3, holdout_fraction=0.0).reconstruct(few)
    np.testing.assert_array_equal(more.volumes, three.volumes)


def test_each_method_declares_quick_and_paper_profiles():
    for name in METHODS:
        cls = default_registry().get("methods", name)
        assert set(cls.profiles) == {"quick", "paper"}
        quick, paper = cls.make_params("quick", {}), cls.make_params("paper", {})
        assert quick.iterations <= paper.iterations and paper.time_budget_s is None
        assert not cls.baseline


def test_on_a_sheared_noisy_pair_they_beat_the_z_smear_and_back_projection():
    """The engine's mask and velocity metrics on the moved instant of tilted beamlets at 100 photons (fast)."""
    from bench.core.problem import Beamlet
    from bench.core.truth import Truth
    from bench.scoring.evaluation import Evaluator

    beamlets = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))
    points, sigma, shear = GRID.points_um(), 90.0 / 2.3548, 0.2  # beamlet x moves by shear·z at t₁
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    truth = np.stack([sum(np.exp(-((x - b.x_um - s * z) ** 2 + (y - b.y_um) ** 2) / (2 * sigma**2)) for b in beamlets)
                      for s in (0.0, shear)]).astype(np.float32)
    clean = np.stack([PROJECTOR.forward(v) for v in truth])
    images = np.random.default_rng(4).poisson(clean * (100.0 / clean.max())).astype(np.float32)
    problem = Problem("sheared", GEOMETRY, images, np.array([0.0, 0.1]), GRID)
    flow = Truth(truth, beamlets, lambda p, i, j: p + (j - i) * np.stack([shear * p[:, 2], 0 * p[:, 2], 0 * p[:, 2]],
                                                                         axis=1))
    metrics = [default_registry().get("metrics", m)() for m in ("beamlet_mask", "velocity")]
    scores = {name: Evaluator(metrics, problem, flow).score(_method(name).reconstruct(problem).volumes).per_instant[1]
              for name in METHODS + ["zsmear", "backprojection"]}
    for name in METHODS:
        for baseline in ("zsmear", "backprojection"):
            assert scores[name]["mask_nrmse"] < 0.6 * scores[baseline]["mask_nrmse"], (name, baseline)
            # The z-smear of a tilted beamlet is one wide blur: its velocity is rejected, or worse.
            base = scores[baseline]
            assert base["velocity_rejected_frac"] > 0.5 or scores[name]["velocity_rms_pct"] < base["velocity_rms_pct"]
        assert scores[name]["velocity_rejected_frac"] == 0 and scores[name]["velocity_rms_pct"] < 5, name


# ------------------------------------------------------------------ end to end, through the engine

@pytest.mark.slow
def test_quick_lab_poiseuille_new_methods_beat_back_projection_and_the_z_smear(tmp_path):
    """`bench run --profile quick --imaging lab` on poiseuille: velocity and mask NRMSE of the moved instant."""
    from bench.run.plan import make_plan
    from bench.run.runner import run
    from bench.store.reader import read_results

    baselines = ["backprojection", "zsmear"]
    plan = make_plan(default_registry(), methods=",".join(METHODS + baselines), datasets="poiseuille",
                     profile="quick", imaging="lab")
    outcome = run(plan, out=tmp_path / "results", data_root=tmp_path / "data", progress=False)
    table = read_results(outcome.run_dir)
    rows = table[table.instant == 1].set_index("method")
    for name in METHODS:
        for baseline in baselines:
            assert rows.loc[name, "mask_nrmse"] < rows.loc[baseline, "mask_nrmse"], (name, baseline)
            base = rows.loc[baseline, "velocity_rms_pct"]
            assert not math.isnan(rows.loc[name, "velocity_rms_pct"]), name
            assert math.isnan(base) or rows.loc[name, "velocity_rms_pct"] < base, (name, baseline)


def test_a_tolerance_prefers_the_latest_iterate_as_good_as_the_best():
    stopping = EarlyStopping(patience=2, tolerance=0.01)
    for iteration, error in enumerate([1.0, 0.50, 0.498, 0.502, 0.5035]):
        stopping.update(iteration, error)
    assert stopping.best_error == 0.498 and stopping.best_iteration == 3  # 0.502 ≤ 1.01 · 0.498 < 0.5035
    assert not stopping.should_stop
    stopping.update(5, 0.51)
    assert stopping.should_stop  # two iterations beyond it
    with pytest.raises(ParameterError):
        EarlyStopping(tolerance=-0.1)


def test_tv_prefers_the_weakest_weight_within_its_tolerance_of_the_lowest_held_out_error(noisy):
    problem, _ = noisy
    chosen = {}
    for tolerance in (0.0, 0.05):
        method = _method("tv", weights="1,0.3,0.1,0.03", weight_tolerance=tolerance)  # any order: weakest first
        info = method.reconstruct(problem).info
        assert info["weights_tried"] == [0.03, 0.1, 0.3, 1.0]
        chosen[tolerance] = info["weight"]
    # Best held-out errors here (test problem, 30 photons): 0.3709, 0.3693, 0.3666, 0.3725 for 0.03 … 1.
    assert chosen == {0.0: 0.3, 0.05: 0.03}


# ------------------------------------------------------------------ the noise floor of the held-out pixels

def _exact_floor(variance: np.ndarray, images: np.ndarray, mask: np.ndarray) -> float:
    return math.sqrt(variance[mask].sum() / np.square(images[mask].astype(np.float64)).sum())


def test_the_noise_floor_of_gaussian_noise_on_a_smooth_image_is_its_sigma():
    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:64, 0:64]
    clean = np.broadcast_to(100 + 20 * np.sin(x / 9) * np.cos(y / 11), (19, 64, 64))
    images = (clean + rng.normal(0, 3.0, clean.shape)).astype(np.float32)
    alpha, beta = noise_variance_model(images)
    assert math.sqrt(alpha * 100 + beta) == pytest.approx(3.0, rel=0.05)
    mask = holdout_mask(images, 0.07, 0)
    assert heldout_noise_floor(images, mask) == pytest.approx(_exact_floor(np.full(clean.shape, 9.0), images, mask),
                                                              rel=0.05)


def test_the_noise_floor_of_the_30_photon_problem_is_its_poisson_variance(noisy):
    """Poisson counts: variance = the clean mean, which the problem's own projections give exactly."""
    problem, truth = noisy
    clean = np.stack([PROJECTOR.forward(v) for v in truth])
    clean = clean * (PHOTONS_PEAK / clean.max())
    for instant in range(2):
        images = problem.images[instant]
        mask = holdout_mask(images, 0.07, instant)
        # ±7 %: the fit sees the few bright pixels of sparse beamlets (measured 0.986 and 1.051 of the exact ν)
        assert heldout_noise_floor(images, mask) == pytest.approx(_exact_floor(clean[instant], images, mask),
                                                                  rel=0.07)


def test_the_noise_floor_refuses_bad_input():
    images = np.ones((3, 8, 8), dtype=np.float32)
    with pytest.raises(ParameterError, match="shape"):
        heldout_noise_floor(images, np.ones((3, 8, 7), dtype=bool))
    with pytest.raises(ParameterError, match="one instant"):
        noise_variance_model(images[0])
    assert math.isnan(heldout_noise_floor(images, np.zeros(images.shape, dtype=bool)))
    assert above_noise(0.5, 0.3) == pytest.approx(0.4) and above_noise(0.2, 0.3) == 0.0


def test_above_the_noise_the_rule_reads_the_error_less_the_floor(noisy):
    problem, _ = noisy
    method = _method("cgls", holdout_above_noise=True, holdout_tolerance=0.2)
    recon = method.reconstruct(problem)
    history, info = recon.history, recon.info
    floors = info["heldout_noise_floor"]
    assert info["heldout_criterion"] == "heldout_above_noise" and len(floors) == 2
    for instant, mask in enumerate(_masks(problem, method.params)):
        assert floors[instant] == pytest.approx(heldout_noise_floor(problem.images[instant], mask))
        rows = history[history.instant == instant]
        expected = np.sqrt(np.maximum(rows.heldout_error ** 2 - floors[instant] ** 2, 0))
        np.testing.assert_allclose(rows.heldout_above_noise, expected, rtol=1e-9)
    rule = EarlyStopping(method.params.patience, tolerance=0.2)
    for iteration, error in history.groupby("iteration").heldout_above_noise.mean().items():
        rule.update(iteration, error)
    assert rule.best_iteration == info["best_iteration"]
