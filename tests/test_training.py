"""Training of the neural fields on a tiny analytic problem: convergence, resume, failures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.core.errors import BenchError, DatasetError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.neural.render import render
from bench.neural.train import TrainingData, TrainingDiverged
from bench.core.problem import EvalGrid, Problem
from bench.core.registry import discover, ROOT

SIGMA_UM = 90.0 / (2 * math.sqrt(2 * math.log(2)))
BEAMLETS_UM = ((-250.0, 100.0), (250.0, -150.0))
SHIFT_UM = 60.0  # x displacement of both beamlets at the second instant

TINY = dict(levels=4, features=2, log2_table_size=14, coarse_resolution=8, fine_resolution=64, depth=2, width=64,
            rays=384, samples=24, learning_rate=1e-2, eval_every=50)


def beamlets_field(shift_um: float):
    """Two straight Gaussian beamlets along z (peak 1), displaced by ``shift_um`` along x."""
    def field(points: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return sum(torch.exp(-((points[:, 0] - x - shift_um) ** 2 + (points[:, 1] - y) ** 2) / (2 * SIGMA_UM**2))
                   for x, y in BEAMLETS_UM)
    return field


def tiny_case(views=(2, 8, 12), bounds=None) -> tuple[Problem, np.ndarray]:
    """Views 2, 8, 12 (a triangle around the centre), binning 8, 2 instants, images by ray integration."""
    geometry = FIMicGeometry.default().binned(8).subset(views)
    grid = EvalGrid((32, 32, 32)) if bounds is None else EvalGrid((32, 32, 32), bounds)
    n = geometry.ei_size_px
    times = np.array([0.0, 0.1])
    shell = Problem("tiny", geometry, np.ones((2, len(views), n, n), np.float32), times, grid)
    data = TrainingData.from_problem(shell, torch.device("cpu"))
    pixels = torch.arange(data.rays.n_rays)
    images, truth = [], []
    points = torch.from_numpy(grid.points_um().reshape(-1, 3))
    for instant, shift in enumerate((0.0, SHIFT_UM)):
        field = beamlets_field(shift)
        image = render(field, data.rays.x0_um[pixels].double(), data.rays.y0_um[pixels].double(),
                       data.rays.a_x[data.view_of(pixels)].double(), data.rays.a_y[data.view_of(pixels)].double(),
                       data.rays.z_near_um[pixels].double(), data.rays.z_far_um[pixels].double(),
                       torch.zeros(len(pixels), dtype=torch.float64), samples=256)
        images.append(image.reshape(len(views), n, n).numpy())
        truth.append(field(points, None).reshape(grid.shape).numpy())
    return (Problem("tiny", geometry, np.stack(images).astype(np.float32), times, grid),
            np.stack(truth).astype(np.float32))


@pytest.fixture(scope="module")
def case() -> tuple[Problem, np.ndarray]:
    return tiny_case()


@pytest.fixture(scope="module")
def problem(case) -> Problem:
    return case[0]


@pytest.fixture(scope="module")
def methods():
    registry = discover([ROOT], use_entry_points=False)
    return {name: registry.get("methods", name) for name in ("hash", "fourier")}


def _fit_error(volume: np.ndarray, truth: np.ndarray) -> float:
    """RMS error after the least-squares gain (reconstructions are in image units, truth peaks at 1)."""
    gain = float((volume * truth).sum() / (volume * volume).sum())
    return float(np.sqrt(np.mean((gain * volume - truth) ** 2)))


@pytest.mark.slow
def test_hash_training_cuts_loss_and_beats_a_constant(case, methods):
    problem, truth = case
    # A constant learning rate: the field uses the time input to tell the instants apart after about
    # 150–300 iterations, until then it fits their average (measured on this problem).
    params = methods["hash"].make_params("paper", {**TINY, "iterations": 300, "lr_decay": 1.0})
    method = methods["hash"](params)
    iterates = []
    recon = method.reconstruct(problem, progress=lambda i, n: None,
                               monitor=lambda i, volumes: iterates.append((i, volumes())))
    history = recon.history
    assert recon.volumes.shape == (2, 32, 32, 32) and recon.volumes.dtype == np.float32
    assert recon.iterations == 300 and recon.info["failed"] is False and recon.info["stopped"] == "completed"
    assert set(history["instant"]) == {0, 1} and len(history) == 600
    # The first loss is already that of a uniform field at the mean image level (set_output_level).
    first = history[history.iteration == 1]["loss"].mean()
    last = history[history.iteration > 280]["loss"].mean()
    assert last < first / 30
    for instant in (0, 1):
        constant = float(np.sqrt(np.mean((truth[instant] - truth[instant].mean()) ** 2)))
        assert _fit_error(recon.volumes[instant], truth[instant]) < 0.5 * constant
    evaluated = history.dropna(subset=["proj_ssim"])
    assert sorted(set(evaluated.iteration)) == [50, 100, 150, 200, 250, 300]
    assert evaluated[evaluated.iteration == 300]["proj_ssim"].min() > 0.9
    # The same iterates went to the engine's monitor, the last one being the returned volumes.
    assert [i for i, _ in iterates] == [50, 100, 150, 200, 250, 300]
    np.testing.assert_array_equal(iterates[-1][1], recon.volumes)
    # The two instants differ as the truth does: the beamlets moved by +60 µm along x.
    x = problem.eval_grid.axis_um("x")
    window = (x > -400) & (x < -50)  # around the left beamlet, at −250 then −190 µm
    profiles = [p - np.median(p) for p in recon.volumes.sum(axis=(1, 2))]
    centroid = [(p * x)[window].sum() / p[window].sum() for p in profiles]
    assert centroid[1] - centroid[0] == pytest.approx(SHIFT_UM, abs=15)


@pytest.mark.slow
def test_resume_continues_the_same_loss_curve(problem, methods, tmp_path):
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 40, "eval_every": 10})
    straight = cls(params).reconstruct(problem, progress=lambda i, n: None)
    resumable = cls.make_params("paper", {**TINY, "iterations": 40, "eval_every": 10,
                                          "checkpoint_dir": str(tmp_path)})
    first = cls(resumable).reconstruct(problem, progress=lambda i, n: None, stop_after=20)
    assert first.iterations == 20 and first.info["stopped"] == "stop_after"
    assert list(tmp_path.glob("hash-*.pt"))
    second = cls(resumable).reconstruct(problem, progress=lambda i, n: None)
    assert second.info["resumed_from"] == 20 and second.iterations == 40
    np.testing.assert_allclose(second.history["loss"], straight.history["loss"], rtol=1e-5)
    np.testing.assert_allclose(second.volumes, straight.volumes, rtol=1e-4, atol=1e-6 * straight.volumes.max())


def test_nan_loss_stops_and_keeps_last_good_checkpoint(problem, methods, tmp_path):
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 50, "eval_every": 5, "checkpoint_dir": str(tmp_path)})
    method = cls(params)
    calls = {"n": 0}
    original = cls.encoding

    def poisoned_encoding(self):
        make, implementation = original(self)

        def make_poisoned():
            module = make()

            def hook(module, _inputs, output):
                calls["n"] += module.training  # count training iterations, not evaluations
                return output * float("nan") if calls["n"] > 12 else output
            module.register_forward_hook(hook)
            return module
        return make_poisoned, implementation

    method.encoding = poisoned_encoding.__get__(method)
    with pytest.raises(TrainingDiverged) as caught:
        method.reconstruct(problem, progress=lambda i, n: None)
    error = caught.value
    assert isinstance(error, BenchError)
    info = error.reconstruction.info
    assert info["failed"] is True and "nan" in info["reason"].lower()
    assert "iteration 13" in info["reason"]
    assert error.checkpoint is not None and error.checkpoint.exists()
    state = torch.load(error.checkpoint, weights_only=True)
    assert state["iteration"] == 10
    assert all(bool(torch.isfinite(v).all()) for v in state["model"].values())
    assert error.reconstruction.history["loss"].notna().all()


def test_fourier_training_reduces_loss(problem, methods):
    cls = methods["fourier"]
    params = cls.make_params("paper", dict(rays=256, samples=16, depth=2, width=64, frequencies=6,
                                           learning_rate=5e-3, lr_decay=1.0, iterations=100, eval_every=100))
    recon = cls(params).reconstruct(problem, progress=lambda i, n: None)
    history = recon.history
    assert recon.info["implementation"] == "fourier"
    assert history[history.iteration > 90]["loss"].mean() < history[history.iteration <= 3]["loss"].mean() / 3
    assert history.dropna(subset=["proj_ssim"])["proj_ssim"].min() > 0.8


def test_the_total_variation_term_smooths_the_field(problem, methods):
    cls = methods["hash"]

    def roughness(tv_weight: float) -> float:
        params = cls.make_params("paper", {**TINY, "iterations": 120, "eval_every": 120, "lr_decay": 1.0,
                                           "holdout_patience": 0, "tv_weight": tv_weight})
        volume = cls(params).reconstruct(problem, progress=lambda i, n: None).volumes[0]
        return float(sum(np.abs(np.diff(volume, axis=a)).mean() for a in range(3)) / np.abs(volume).mean())

    assert roughness(100.0) < 0.85 * roughness(0.0)  # 1.64 against 2.08 when written


def test_time_budget_stops_training(problem, methods):
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 100_000, "time_budget_s": 1.0, "eval_every": 1000})
    recon = cls(params).reconstruct(problem, progress=lambda i, n: None)
    assert recon.info["stopped"] == "time_budget"
    assert 1 <= recon.iterations < 100_000 and recon.info["train_s"] >= 1.0
    assert recon.history.dropna(subset=["proj_ssim"]).iteration.max() == recon.iterations


def test_time_budget_below_one_iteration_is_a_parameter_error(problem, methods):
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 10, "time_budget_s": 1e-9})
    with pytest.raises(ParameterError, match="too small"):
        cls(params).reconstruct(problem, progress=lambda i, n: None)


def test_rays_outside_the_box_are_skipped_and_a_box_no_ray_crosses_fails(methods):
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 2})
    narrow = ((-300.0, 300.0), (-300.0, 300.0), (-900.0, 900.0))
    recon = cls(params).reconstruct(tiny_case(bounds=narrow)[0], progress=lambda i, n: None)
    assert recon.info["rays_outside_box"] > 0
    far_away = ((5000.0, 6000.0), (5000.0, 6000.0), (-900.0, 900.0))
    with pytest.raises(DatasetError, match="no pixel ray"):
        cls(params).reconstruct(tiny_case(bounds=far_away)[0], progress=lambda i, n: None)


def test_cuda_without_cuda_is_a_parameter_error(methods):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    for cls in methods.values():
        with pytest.raises(ParameterError, match="cuda"):
            cls.make_params("paper", {"device": "cuda"})


@pytest.mark.parametrize("override", [
    {"levels": 0}, {"coarse_resolution": 1024}, {"learning_rate": -1}, {"lr_decay": 0}, {"rays": 0},
    {"device": "tpu"}, {"implementation": "magic"}, {"implementation": "tcnn"}, {"time_budget_s": 0},
    {"depth": 0},
])
def test_bad_hash_parameters_raise(methods, override):
    with pytest.raises(ParameterError):
        methods["hash"].make_params("paper", override)


def test_profiles_and_paper_defaults(methods):
    hash_paper = methods["hash"].make_params("paper")
    assert (hash_paper.levels, hash_paper.features, hash_paper.log2_table_size) == (12, 2, 19)
    assert (hash_paper.coarse_resolution, hash_paper.fine_resolution) == (64, 512)
    assert (hash_paper.depth, hash_paper.width, hash_paper.iterations) == (3, 64, 4000)
    assert (hash_paper.rays, hash_paper.samples) == (2048, 64)
    fourier_paper = methods["fourier"].make_params("paper")
    assert (fourier_paper.depth, fourier_paper.width, fourier_paper.frequencies) == (12, 400, 12)
    for cls in methods.values():
        quick = cls.make_params("quick")
        assert quick.iterations < 4000
        with pytest.raises(BaseException):
            quick.iterations = 1  # frozen


def test_medium_profiles_lie_between_quick_and_paper(methods):
    """``reproduce thesis --profile medium`` trains each field with more samples than quick and fewer than paper."""
    for cls in methods.values():
        quick, medium, paper = (cls.make_params(profile) for profile in ("quick", "medium", "paper"))

        def work(p) -> int:
            return p.iterations * p.rays * p.samples

        assert work(quick) < work(medium) < work(paper)


def test_the_held_out_lattice_stops_training_and_the_best_field_is_returned(problem, methods, monkeypatch):
    """Scripted held-out NRMSEs falling to a minimum at the 3rd evaluation, then rising: training stops two
    evaluations later and returns the field of the 3rd, the very volumes the monitor scored there."""
    import bench.neural.train as train

    script = iter([0.5, 0.3, 0.2, 0.25, 0.3, 0.35, 0.4])
    real = train.holdout_metrics

    def scripted(field, data, samples):
        nrmse = next(script)
        return [{**m, "proj_nrmse": nrmse} for m in real(field, data, samples)]

    scored = {}
    cls = methods["hash"]
    params = cls.make_params("paper", {**TINY, "iterations": 70, "eval_every": 10, "holdout_patience": 2})
    monkeypatch.setattr(train, "holdout_metrics", scripted)
    recon = cls(params).reconstruct(problem, progress=lambda i, n: None,
                                    monitor=lambda it, v: scored.__setitem__(it, v() if callable(v) else v))
    assert recon.info["stopped"] == "holdout" and recon.iterations == 50
    assert recon.info["best_iteration"] == 30
    np.testing.assert_array_equal(recon.volumes, scored[30])
