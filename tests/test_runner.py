"""The run loop with hand-made plug-ins and problems: storage, resume, failures, CLI exit codes."""

from __future__ import annotations

import errno
import inspect
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from skimage.metrics import structural_similarity

from bench import cli
from bench.core import files
from bench.core import registry as plugin_registry
from bench.core.errors import BenchError
from bench.core.files import atomic_write, file_hash
from bench.core.geometry import FIMicGeometry
from bench.scoring.normalise import normalise_pair
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.core.truth import Truth
from bench.core import resources
from bench.core.resources import ResourceMeter
from bench.store.reader import StoredJob, list_runs
from bench.store import datasets as dataset_store
from bench.store import loading
from bench.store.reader import read_results
from bench.store.results import ARTIFACT_SIZE, SCHEMA_VERSION, ResultStore, downsample, has_jobs
from bench.run.plan import make_plan
from bench.run.runner import run

ROOT = Path(__file__).resolve().parent.parent

METHODS = '''
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.core.plugins import Method
from bench.core.problem import Reconstruction

CALLS = []  # (method, dataset) of every reconstruct call


def _result(volumes, iterations=1, device="cpu"):
    history = pd.DataFrame({"iteration": [1, 2], "wall_s": [0.0, 0.1], "instant": [0, 0], "loss": [1.0, 0.5]})
    info = {"best_iteration": np.int64(2), "errors": np.array([0.5, 0.25]), "weight": None, "path": Path("x")}
    return Reconstruction(volumes=volumes.astype(np.float32), history=history, iterations=iterations, device=device,
                          info=info)


@dataclass(frozen=True)
class ExactParams:
    gain: float = 2.0
    iterations: int = 3

    def __post_init__(self):
        if self.gain <= 0:
            raise ValueError(f"gain must be positive, not {self.gain}")


class Exact(Method):
    name = "exact"
    description = "gain × the ground truth (test double)"
    Params = ExactParams
    profiles = {"quick": {"iterations": 2}, "paper": {}}

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        for i in range(self.params.iterations):
            progress(i + 1, self.params.iterations)
        return _result(self.params.gain * problem.meta["volumes"], self.params.iterations)


class Noisy(Method):
    name = "noisy"
    description = "ground truth plus seeded noise (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        rng = np.random.default_rng(0)
        return _result(problem.meta["volumes"] + 0.1 * rng.standard_normal(problem.meta["volumes"].shape))


@dataclass(frozen=True)
class DeviceParams:
    device: str = "cpu"


class OnDevice(Method):
    name = "ondevice"
    description = "reports its device parameter (test double)"
    Params = DeviceParams

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        return _result(problem.meta["volumes"], device=self.params.device)


class Broken(Method):
    name = "broken"
    description = "raises (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        raise RuntimeError("diverged at iteration 3")


class NaNs(Method):
    name = "nans"
    description = "returns a NaN voxel (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        volumes = problem.meta["volumes"].copy()
        volumes[0, 1, 2, 3] = np.nan
        return _result(volumes)


class WrongShape(Method):
    name = "wrongshape"
    description = "returns one z-slice too few (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        return _result(problem.meta["volumes"][:, 1:])


class Interrupted(Method):
    name = "interrupted"
    description = "Ctrl-C during its second job (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        CALLS.append((self.name, problem.dataset))
        if sum(1 for c in CALLS if c[0] == self.name) == 2:
            raise KeyboardInterrupt
        return _result(problem.meta["volumes"])


class Cheat(Method):
    name = "cheat"
    description = "tries to read the ground truth from the problem (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        return _result(problem.ground_truth)


class Converging(Method):
    name = "converging"
    description = "reports three iterates approaching the truth, returns the last (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        truth = problem.meta["volumes"]
        rng = np.random.default_rng(1)
        noise = rng.standard_normal(truth.shape).astype(np.float32)
        for iteration in (1, 2, 3):
            volumes = (truth + 0.3 / iteration * noise).astype(np.float32)
            monitor(iteration, volumes if iteration < 3 else (lambda v=volumes: v))
        return _result(volumes, iterations=3)


@dataclass(frozen=True)
class SlowParams:
    delay_s: float = 0.4


class Slow(Method):
    name = "slow"
    description = "the truth after a delay, each call logged to $FIMIC_TEST_LOG (test double)"
    Params = SlowParams

    def reconstruct(self, problem, *, progress=None, monitor=None):
        import os
        import time

        time.sleep(self.params.delay_s)
        with open(os.environ["FIMIC_TEST_LOG"], "a") as log:
            log.write(f"{self.name} {problem.dataset} {os.getpid()}\\n")
        return _result(problem.meta["volumes"])


class Sluggish(Slow):
    name = "sluggish"
    description = "a second slow method (test double)"


class BadIterate(Method):
    name = "baditerate"
    description = "reports an iterate of the wrong shape (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        monitor(1, problem.meta["volumes"][:1])
        return _result(problem.meta["volumes"])
'''

DATASETS = '''
from dataclasses import dataclass

from bench.core.plugins import Dataset


@dataclass(frozen=True)
class TinyParams:
    seed: int = 0
    shift_um: float = 20.0


class TinyA(Dataset):
    name = "tiny_a"
    description = "test dataset"
    Params = TinyParams
    profiles = {"quick": {"seed": 1}, "paper": {}}


class TinyB(Dataset):
    name = "tiny_b"
    description = "test dataset"
    Params = TinyParams
'''

GRID = EvalGrid((12, 16, 64))
BEAMLETS = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))
ALL_METRICS = ("ssim", "psnr_db", "nrmse", "mse", "fwhm_um_z-700", "fwhm_um_z0", "fwhm_um_z700",
               "fwhm_truth_um_z-700", "fwhm_truth_um_z0", "fwhm_truth_um_z700", "mask_ssim", "mask_nrmse",
               "ghost_fraction", "elongation_um")


def beamlet_truth(shift_um: float) -> np.ndarray:
    """Two instants of Gaussian beamlets (FWHM 90 µm), the second shifted along x by ``shift_um``."""
    points = GRID.points_um()
    x, y = points[..., 0], points[..., 1]
    sigma = 90.0 / 2.3548
    volumes = [sum(np.exp(-((x - b.x_um - dx) ** 2 + (y - b.y_um) ** 2) / (2 * sigma**2)) for b in BEAMLETS)
               for dx in (0.0, shift_um)]
    return np.stack(volumes).astype(np.float32)


class FakeStore:
    """``ensure_dataset`` and ``load_problem`` of bench.store.datasets, counting their calls."""

    def __init__(self) -> None:
        self.ensured: list[tuple[str, dict, str]] = []
        self.loaded: list[tuple[str, tuple | None, int]] = []

    def ensure_dataset(self, name, *, root, overrides, profile, progress, calibration=None):
        self.ensured.append((name, dict(overrides or {}), profile) + ((calibration,) if calibration else ()))
        path = Path(root) / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load_case(self, path, *, views, binning):
        """A problem whose ``meta["volumes"]`` leaks the truth to the test doubles (never in real datasets)."""
        self.loaded.append((Path(path).name, views, binning))
        geometry = FIMicGeometry.default().subset(views).binned(binning)
        n_views, size = len(geometry.view_numbers), geometry.ei_size_px
        truth = beamlet_truth(20.0)
        images = np.zeros((2, n_views, size, size), np.float32)
        problem = Problem(Path(path).name, geometry, images, np.array([0.0, 0.1]), GRID, {"volumes": truth})
        return problem, Truth(truth, BEAMLETS)


@pytest.fixture()
def plugins(tmp_path_factory) -> plugin_registry.Registry:
    """The test methods and datasets, and the repository's metrics."""
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "methods").mkdir()
    (folder / "datasets").mkdir()
    (folder / "methods" / "fakes.py").write_text(textwrap.dedent(METHODS))
    (folder / "datasets" / "tiny.py").write_text(textwrap.dedent(DATASETS))
    shutil.copytree(ROOT / "metrics", folder / "metrics", ignore=shutil.ignore_patterns("__pycache__"))
    registry = plugin_registry.discover([folder], use_entry_points=False)
    assert registry.problems == []
    return registry


def calls(registry: plugin_registry.Registry) -> list[tuple[str, str]]:
    return sys.modules[registry.get("methods", "exact").__module__].CALLS


def do_run(registry, tmp_path, store, *, methods="exact", datasets="tiny_a,tiny_b", assignments=None,
           profile="quick", views=None, device="cpu", calibration=None):
    plan = make_plan(registry, methods=methods, datasets=datasets, profile=profile, assignments=assignments,
                     views=views, device=device, calibration=calibration)
    outcome = run(plan, out=tmp_path / "results", data_root=tmp_path / "data", progress=False,
                  ensure_dataset=store.ensure_dataset, load_case=store.load_case)
    return plan, outcome


def test_a_run_stores_one_row_per_method_dataset_and_instant(plugins, tmp_path):
    store = FakeStore()
    plan, outcome = do_run(plugins, tmp_path, store, methods="exact,noisy")
    table = read_results(outcome.run_dir)
    assert len(table) == 2 * 2 * 2 and set(table["status"]) == {"ok"}
    assert outcome.run_dir == tmp_path / "results" / plan.run_id
    assert sorted(outcome.computed) == sorted(job.key for job in plan.jobs()) and outcome.skipped == []
    for column in ("run_id", "job_key", "method", "params", "dataset", "dataset_params", "dataset_key", "instant",
                   "t_s", *ALL_METRICS, "normalisation", "status", "error", "wall_s", "cpu_s", "peak_mem_mb",
                   "iterations", "threads", "device", "git_commit", "machine", "schema_version", "timestamp"):
        assert column in table.columns, column
    exact = table[table["method"] == "exact"]
    assert json.loads(exact["params"].iloc[0]) == {"gain": 2.0, "iterations": 2}  # quick profile
    assert json.loads(table[table["dataset"] == "tiny_a"]["dataset_params"].iloc[0]) == {"seed": 1, "shift_um": 20.0}
    assert (exact["iterations"] == 2).all() and (table["schema_version"] == SCHEMA_VERSION).all()
    assert (table["peak_mem_mb"] > 0).all() and (table["wall_s"] >= 0).all() and (table["threads"] >= 1).all()
    assert (table["normalisation"] == "percentile").all() and (table["git_commit"] != "").all()
    assert sorted(table["t_s"].unique()) == [0.0, 0.1]
    # A gain changes nothing after normalisation: the exact method scores perfectly.
    assert np.allclose(exact["ssim"], 1.0) and (exact["psnr_db"] > 60).all()
    assert np.allclose(exact["fwhm_um_z0"], exact["fwhm_truth_um_z0"])
    assert np.allclose(exact["fwhm_truth_um_z0"], 90.0, atol=0.1 * GRID.spacing_um[0])
    # The stored SSIM of the noisy method is scikit-image's on the same arrays.
    noisy = table[(table["method"] == "noisy") & (table["dataset"] == "tiny_b") & (table["instant"] == 1)]
    truth = beamlet_truth(20.0)[1]
    recon = (truth + 0.1 * np.random.default_rng(0).standard_normal((2, *GRID.shape))[1]).astype(np.float32)
    v, t = normalise_pair(recon, truth, "percentile")
    expected = structural_similarity(t, v, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False)
    assert noisy["ssim"].iloc[0] == pytest.approx(expected, rel=1e-9) and expected < 0.99
    # Each dataset was built once and loaded once, with the quick binning.
    assert [e[0] for e in store.ensured] == ["tiny_a", "tiny_b"] and {e[2] for e in store.ensured} == {"quick"}
    assert [(name, b) for name, _, b in store.loaded] == [("tiny_a", 4), ("tiny_b", 4)]


def test_artifacts_are_small_and_complete(plugins, tmp_path):
    _, outcome = do_run(plugins, tmp_path, FakeStore(), datasets="tiny_a")
    key = outcome.computed[0]
    folder = outcome.run_dir / "artifacts" / key
    with np.load(folder / "volumes.npz") as saved:
        assert saved["recon"].dtype == np.float16 and saved["truth"].dtype == np.float16
        assert saved["recon"].shape == (2, 12, 16, min(64, ARTIFACT_SIZE))
        assert max(saved["recon"].shape[1:]) <= ARTIFACT_SIZE
        restored = saved["recon"].astype(np.float32) * saved["recon_scale"]
        assert np.allclose(restored, 2.0 * beamlet_truth(20.0), atol=2e-3 * restored.max())
        assert np.allclose(saved["bounds_um"], GRID.bounds_um)
    history = pd.read_parquet(folder / "history.parquet")
    # The method's own diagnostics (loss at iterations 1, 2 of instant 0) joined with the engine's scores of
    # its final volumes (it reported no iterate), both instants at its last iteration.
    assert history[["iteration", "instant"]].values.tolist() == [[1, 0], [2, 0], [2, 1]]
    assert history["loss"].tolist()[:2] == [1.0, 0.5] and history["ssim"].notna().tolist() == [False, True, True]
    assert json.loads((folder / "columns.json").read_text())[0]["name"] == "wall_s"
    # The method's info, numpy values as numbers and lists, the rest as text.
    assert StoredJob(key, folder).info == {"best_iteration": 2, "errors": [0.5, 0.25], "weight": None, "path": "x"}
    profiles = pd.read_parquet(folder / "profiles.parquet")
    assert set(profiles["z_um"]) == {-700.0, 0.0, 700.0} and set(profiles["instant"]) == {0, 1}
    assert (outcome.run_dir / "parts" / f"{key}.parquet").exists()
    assert not list(outcome.run_dir.rglob("*.tmp"))


def test_a_repeated_run_computes_nothing(plugins, tmp_path):
    store = FakeStore()
    plan, first = do_run(plugins, tmp_path, store)
    n_calls, n_ensured = len(calls(plugins)), len(store.ensured)
    before = read_results(first.run_dir)
    _, second = do_run(plugins, tmp_path, store)
    assert second.computed == [] and sorted(second.skipped) == sorted(first.computed)
    assert len(calls(plugins)) == n_calls and len(store.ensured) == n_ensured and len(store.loaded) == 2
    pd.testing.assert_frame_equal(read_results(second.run_dir), before)


def test_run_and_job_keys_follow_the_inputs(plugins, tmp_path):
    base = make_plan(plugins, methods="exact,noisy", datasets="tiny_a")
    assert make_plan(plugins, methods="noisy,exact", datasets="tiny_a").run_id == base.run_id
    changed = make_plan(plugins, methods="exact,noisy", datasets="tiny_a", assignments=["exact.gain=3"])
    assert changed.run_id != base.run_id
    keys = {j.method.name: j.key for j in base.jobs()}
    new_keys = {j.method.name: j.key for j in changed.jobs()}
    assert new_keys["noisy"] == keys["noisy"] and new_keys["exact"] != keys["exact"]
    assert make_plan(plugins, methods="exact", datasets="tiny_a", views=(9, 10, 11)).jobs()[0].key != keys["exact"]
    assert make_plan(plugins, methods="exact", datasets="tiny_a", profile="paper").binning == 1
    assert make_plan(plugins, methods="exact", datasets="tiny_a", assignments=["problem.binning=2"]).binning == 2
    # What scores a job, and the code that computes it, are part of its key.
    scored = make_plan(plugins, methods="exact", datasets="tiny_a", assignments=["ssim.normalisation=minmax"])
    assert scored.jobs()[0].key != keys["exact"]
    edited = tmp_path / "edited"
    shutil.copytree(Path(inspect.getsourcefile(plugins.get("methods", "exact"))).parent.parent, edited)
    (edited / "methods" / "fakes.py").write_text((edited / "methods" / "fakes.py").read_text() + "# edited\n")
    registry = plugin_registry.discover([edited], use_entry_points=False)
    again = make_plan(registry, methods="exact,noisy", datasets="tiny_a")
    assert {j.method.name: j.key for j in again.jobs()} != keys and again.run_id != base.run_id


def test_an_interrupted_run_resumes_where_it_stopped(plugins, tmp_path):
    store = FakeStore()
    with pytest.raises(KeyboardInterrupt):
        do_run(plugins, tmp_path, store, methods="interrupted")
    assert calls(plugins) == [("interrupted", "tiny_a"), ("interrupted", "tiny_b")]
    plan = make_plan(plugins, methods="interrupted", datasets="tiny_a,tiny_b")
    stored = read_results(tmp_path / "results" / plan.run_id)
    assert list(stored["dataset"].unique()) == ["tiny_a"] and len(stored) == 2  # whole jobs only
    _, outcome = do_run(plugins, tmp_path, store, methods="interrupted")
    assert calls(plugins)[2:] == [("interrupted", "tiny_b")]  # tiny_a is not recomputed
    assert len(outcome.skipped) == 1 and len(outcome.computed) == 1
    assert len(outcome.table) == 4 and set(outcome.table["status"]) == {"ok"}


def test_a_failing_method_is_recorded_and_the_others_still_run(plugins, tmp_path):
    store = FakeStore()
    _, outcome = do_run(plugins, tmp_path, store, methods="broken,exact")
    table = outcome.table
    broken, exact = table[table["method"] == "broken"], table[table["method"] == "exact"]
    assert len(broken) == 4 and set(broken["status"]) == {"failed"} and set(exact["status"]) == {"ok"}
    assert broken["error"].str.contains("RuntimeError: diverged at iteration 3").all()
    assert broken["ssim"].isna().all() and outcome.failed
    trace = (outcome.run_dir / "artifacts" / broken["job_key"].iloc[0] / "error.txt").read_text()
    assert "Traceback" in trace and "diverged" in trace
    # A repeated run tries the failed jobs again and keeps the good ones.
    n_exact = calls(plugins).count(("exact", "tiny_a"))
    _, again = do_run(plugins, tmp_path, store, methods="broken,exact")
    assert calls(plugins).count(("broken", "tiny_a")) == 2 and calls(plugins).count(("exact", "tiny_a")) == n_exact
    assert len(again.computed) == 2 and len(again.skipped) == 2


@pytest.mark.parametrize(("method", "message"), [("nans", "1 NaN or infinite voxels"),
                                                 ("wrongshape", "expected (2, 12, 16, 64)"),
                                                 ("cheat", "AttributeError: 'Problem' object has no attribute "
                                                           "'ground_truth'"),
                                                 ("baditerate", "the iterate of iteration 1 have shape (1, 12, 16, 64)")])
def test_invalid_volumes_are_recorded_as_failed(plugins, tmp_path, method, message):
    _, outcome = do_run(plugins, tmp_path, FakeStore(), methods=method, datasets="tiny_a")
    assert set(outcome.table["status"]) == {"failed"} and outcome.failed
    assert outcome.table["error"].str.contains(message, regex=False).all()


def test_a_bad_iterate_fails_its_job_and_leaves_stored_results_alone(plugins, tmp_path):
    store = FakeStore()
    plan, first = do_run(plugins, tmp_path, store, methods="exact,baditerate", datasets="tiny_a")
    exact = next(job.key for job in plan.jobs() if job.method.name == "exact")
    part = first.run_dir / "parts" / f"{exact}.parquet"
    before = part.read_bytes()
    _, outcome = do_run(plugins, tmp_path, store, methods="exact,baditerate", datasets="tiny_a")
    assert outcome.skipped == [exact] and part.read_bytes() == before
    bad = outcome.table[outcome.table["method"] == "baditerate"]
    assert set(bad["status"]) == {"failed"} and bad["error"].str.contains("expected (2, 12, 16, 64)", regex=False).all()


def test_history_at_the_last_iterate_equals_the_result_rows(plugins, tmp_path):
    _, outcome = do_run(plugins, tmp_path, FakeStore(), methods="converging", datasets="tiny_a")
    rows = outcome.table.sort_values("instant")
    history = pd.read_parquet(outcome.run_dir / "artifacts" / rows["job_key"].iloc[0] / "history.parquet")
    assert sorted(set(history["iteration"])) == [1, 2, 3]  # the reported iterates, nothing added
    last = history[history["iteration"] == 3].sort_values("instant")
    declared = [c["name"] for c in json.loads((outcome.run_dir / "artifacts" / rows["job_key"].iloc[0]
                                               / "columns.json").read_text())]
    scored = [c for c in declared if c in last and c not in ("wall_s", "cpu_s", "iterations")]
    assert {"ssim", "mask_nrmse", "ghost_fraction", "fwhm_um_z0"} <= set(scored)
    for column in scored:
        np.testing.assert_allclose(last[column].to_numpy(float), rows[column].to_numpy(float), equal_nan=True,
                                   err_msg=column)
    # The scores improve as the iterates approach the truth.
    first = history[history["iteration"] == 1]
    assert (first["mask_nrmse"].to_numpy() > last["mask_nrmse"].to_numpy()).all()
    assert np.all(np.diff(history.groupby("iteration")["wall_s"].first().to_numpy()) >= 0)


METRIC_FILES = {
    "extra.py": '''
from bench.core.columns import Column
from bench.core.plugins import Metric


class PeakRatio(Metric):
    name = "peak_ratio"
    description = "reconstructed over true maximum (a plug-in metric of the test)"
    outputs = (Column("peak_ratio", "peak ratio", "", "none", headline=True),)

    def compute(self, volume, scoring, instant):
        return {"peak_ratio": float(volume.max() / scoring.truth.volumes[instant].max())}
''',
    "undeclared.py": '''
from bench.core.columns import Column
from bench.core.plugins import Metric


class Undeclared(Metric):
    name = "undeclared"
    description = "returns a column it did not declare"
    outputs = (Column("declared_one", "declared", "", "none"),)

    def compute(self, volume, scoring, instant):
        return {"declared_one": 1.0, "surprise": 2.0}
''',
    "nan_metric.py": '''
from bench.core.columns import Column
from bench.core.plugins import Metric


class NaNMetric(Metric):
    name = "nan_metric"
    description = "returns NaN for a column declared a number"
    outputs = (Column("always_nan", "never defined", "", "lower"),)

    def compute(self, volume, scoring, instant):
        return {"always_nan": float("nan")}
''',
    "malformed.py": '''
from bench.core.columns import Column
from bench.core.plugins import Metric


class Malformed(Metric):
    name = "malformed"
    description = "declares its columns as a dict"

    def columns(self):
        return {"name": "oops"}

    def compute(self, volume, scoring, instant):
        return {"oops": 1.0}
''',
}


def test_metrics_declare_their_columns_and_misbehaving_ones_are_skipped(plugins, tmp_path):
    folder = tmp_path / "extra_plugins"
    (folder / "metrics").mkdir(parents=True)
    for name, text in METRIC_FILES.items():
        (folder / "metrics" / name).write_text(textwrap.dedent(text))
    registry = plugin_registry.discover([tmp_path / "extra_plugins"], use_entry_points=False)
    for kind in ("methods", "datasets", "metrics"):
        registry.plugins[kind] = {**plugins.plugins[kind], **registry.plugins[kind]}
    _, outcome = do_run(registry, tmp_path, FakeStore(), methods="exact", datasets="tiny_a")
    table = outcome.table
    assert set(table["status"]) == {"ok"}
    assert np.allclose(table["peak_ratio"], 2.0) and "ssim" in table  # the new column, the others still run
    assert "peak_ratio" in {c.name for c in outcome.columns if c.headline}
    warnings = table["metric_warnings"].iloc[0]
    assert "metric undeclared (" in warnings and "undeclared column(s) surprise" in warnings
    assert "nan_metric.py): ParameterError: column always_nan is NaN but was declared a number" in warnings
    assert "malformed.py): malformed column declaration" in warnings
    assert not {"surprise", "declared_one", "always_nan", "oops"} & set(table.columns)


def test_the_device_reaches_methods_with_a_device_parameter(plugins, tmp_path):
    plan, outcome = do_run(plugins, tmp_path, FakeStore(), methods="ondevice,exact", datasets="tiny_a",
                           device="cuda:1")
    devices = dict(zip(outcome.table["method"], outcome.table["device"]))
    assert devices == {"ondevice": "cuda:1", "exact": "cpu"}
    assert {j.method.name: j.device for j in plan.jobs()} == {"ondevice": "cuda:1", "exact": "cpu"}
    explicit = make_plan(plugins, methods="ondevice", datasets="tiny_a", device="cuda", assignments=["ondevice.device=cpu"])
    assert explicit.methods[0].params.device == "cpu"


def test_views_and_overrides_reach_the_dataset_store(plugins, tmp_path):
    store = FakeStore()
    _, outcome = do_run(plugins, tmp_path, store, datasets="tiny_a", views=(9, 10, 11),
                        assignments=["tiny_a.seed=5", "problem.binning=8"])
    assert store.ensured == [("tiny_a", {"seed": "5"}, "quick")]
    assert store.loaded == [("tiny_a", (9, 10, 11), 8)]
    assert set(outcome.table["views"]) == {"9,10,11"} and set(outcome.table["binning"]) == {8}


def test_a_run_reuses_every_job_an_earlier_run_computed(plugins, tmp_path):
    store = FakeStore()
    _, first = do_run(plugins, tmp_path, store, methods="exact")
    n_calls = len(calls(plugins))
    plan, second = do_run(plugins, tmp_path, store, methods="noisy,exact")
    assert sorted(second.reused) == sorted(first.computed) and second.skipped == []
    assert calls(plugins)[n_calls:] == [("noisy", "tiny_a"), ("noisy", "tiny_b")]  # exact is not recomputed
    assert second.run_dir != first.run_dir and set(second.table["run_id"]) == {plan.run_id}
    assert len(second.table) == 8 and set(second.table["status"]) == {"ok"}
    for key in first.computed:  # the run folder holds the reused jobs' files, not a reference
        assert (second.run_dir / "artifacts" / key / "volumes.npz").is_file()
    assert pd.read_parquet(second.run_dir / "parts" / f"{first.computed[0]}.parquet")["run_id"].iloc[0] == \
        plan.run_id
    assert [p.name for p in list_runs(tmp_path / "results")] == [first.run_dir.name, second.run_dir.name]
    assert has_jobs(second.run_dir)  # the job cache "jobs/" holds jobs but is no run (no run.json)


def test_a_failed_job_is_cached_but_retried(plugins, tmp_path):
    store = FakeStore()
    do_run(plugins, tmp_path, store, methods="broken", datasets="tiny_a")
    _, outcome = do_run(plugins, tmp_path, store, methods="broken,exact", datasets="tiny_a")
    assert calls(plugins).count(("broken", "tiny_a")) == 2 and outcome.reused == []


TWO_RUNS = """
import os, sys, time
from pathlib import Path

sys.path.insert(0, {tests!r})
from bench.core import registry
from bench.run.plan import make_plan
from bench.run.runner import run
from test_runner import FakeStore

plugins = registry.discover([Path({plugins!r})], use_entry_points=False)
plan = make_plan(plugins, methods="slow,sluggish", datasets="tiny_a,tiny_b")
ready = Path({out!r}) / f"ready-{{os.getpid()}}"
ready.write_text("")
while len(list(ready.parent.glob("ready-*"))) < 2:
    time.sleep(0.01)
store = FakeStore()
outcome = run(plan, out=Path({out!r}) / "results", data_root=Path({out!r}) / "data", progress=False,
              ensure_dataset=store.ensure_dataset, load_case=store.load_case)
print(len(outcome.computed), len(outcome.reused), len(outcome.table), set(outcome.table["status"]))
"""


@pytest.mark.slow
def test_two_runs_at_once_compute_each_job_once(plugins, tmp_path):
    folder = Path(inspect.getsourcefile(plugins.get("methods", "slow"))).parent.parent
    script = tmp_path / "one_run.py"
    script.write_text(TWO_RUNS.format(tests=str(ROOT / "tests"), plugins=str(folder), out=str(tmp_path)))
    env = {**os.environ, "FIMIC_TEST_LOG": str(tmp_path / "calls.log")}
    runs = [subprocess.Popen([sys.executable, str(script)], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
            for _ in range(2)]
    outputs = [r.communicate(timeout=120)[0].split() for r in runs]
    assert [r.returncode for r in runs] == [0, 0]
    lines = (tmp_path / "calls.log").read_text().splitlines()
    jobs = [tuple(line.split()[:2]) for line in lines]
    assert sorted(jobs) == sorted((m, d) for m in ("slow", "sluggish") for d in ("tiny_a", "tiny_b"))
    assert len({line.split()[2] for line in lines}) == 2  # each process computed some: they split the work
    computed, reused = (sorted(int(out[i]) for out in outputs) for i in (0, 1))
    assert sum(computed) == 4 and [c + r for c, r in zip(computed, reversed(reused))] == [4, 4]
    assert all(out[2] == "8" and out[3] == "{'ok'}" for out in outputs)
    assert not list((tmp_path / "results" / "jobs" / "locks").glob("*"))


def test_a_calibration_file_renders_the_datasets_and_is_recorded(plugins, tmp_path):
    path = tmp_path / "shifted.csv"
    FIMicGeometry.default().to_csv(path)
    table = pd.read_csv(path)
    table["b_x"] += 1.5
    table.to_csv(path, index=False)
    store = FakeStore()
    _, default = do_run(plugins, tmp_path, store, datasets="tiny_a")
    plan, outcome = do_run(plugins, tmp_path, store, datasets="tiny_a", calibration=path)
    assert store.ensured[-1] == ("tiny_a", {}, "quick", path)
    assert outcome.computed and outcome.computed != default.computed and outcome.run_dir != default.run_dir
    assert set(outcome.table["calibration"]) == {str(path.resolve())}
    assert set(outcome.table["calibration_hash"]) == {file_hash(path)} and set(default.table["calibration"]) == {""}


def test_a_run_folder_is_made_by_its_first_write(tmp_path):
    store = ResultStore.open(tmp_path / "run", inputs={"profile": "quick"})
    assert not (tmp_path / "run").exists() and not has_jobs(tmp_path / "run")
    store.write_job("a-job", [{"status": "ok"}])
    assert json.loads((tmp_path / "run" / "run.json").read_text())["inputs"] == {"profile": "quick"}
    assert has_jobs(tmp_path / "run")


def test_a_run_folder_of_another_schema_is_refused(plugins, tmp_path):
    plan = make_plan(plugins, methods="exact", datasets="tiny_a")
    folder = tmp_path / "results" / plan.run_id
    folder.mkdir(parents=True)
    (folder / "run.json").write_text(json.dumps({"schema_version": SCHEMA_VERSION + 1}))
    with pytest.raises(BenchError, match="schema version .* use another --out"):
        do_run(plugins, tmp_path, FakeStore(), datasets="tiny_a")
    with pytest.raises(BenchError, match="use another --out"):
        read_results(folder)


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    path = tmp_path / "part.parquet"
    pd.DataFrame({"a": [1, 2]}).to_parquet(path)

    def half_written(temporary: Path) -> None:
        temporary.write_bytes(b"PAR1 partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(path, half_written)
    assert list(pd.read_parquet(path)["a"]) == [1, 2] and list(tmp_path.iterdir()) == [path]


def test_results_without_a_manifest_are_refused(tmp_path):
    (tmp_path / "parts").mkdir()
    pd.DataFrame({"a": [1]}).to_parquet(tmp_path / "parts" / "x.parquet")
    with pytest.raises(BenchError, match="no run.json"):
        ResultStore.open(tmp_path)


# ------------------------------------------------------------------ the command line
@pytest.fixture()
def command_line(plugins, monkeypatch, tmp_path):
    """``bench.cli.main`` with the test plug-ins and a fake dataset store."""
    store = FakeStore()
    monkeypatch.setattr(dataset_store, "ensure_dataset", store.ensure_dataset)
    monkeypatch.setattr(loading, "load_case", store.load_case)
    monkeypatch.setattr(plugin_registry, "default_registry", lambda: plugins)

    def main(*args: str) -> int:
        return cli.main(["run", "--out", str(tmp_path / "results"), "--data", str(tmp_path / "data"), "--quiet",
                         "--datasets", "tiny_a", *args])

    return main


@pytest.mark.parametrize(("args", "message"), [
    (["--set", "exact.nope=1"], "unknown parameter 'nope' of exact; known: gain, iterations"),
    (["--set", "exact.gain=abc"], "parameter 'exact.gain' must be float, not 'abc'"),
    (["--set", "exact.gain=-1"], "exact: gain must be positive"),
    (["--set", "exact.iterations=2.5"], "must be int"),
    (["--set", "nosuch.x=1"], "no plug-in named 'nosuch'; known: background, baditerate, beamlet_mask"),
    (["--set", "exact=1"], "--set takes plugin.key=value"),
    (["--set", "exact.gain"], "--set takes key=value"),
    (["--set", "noisy.x=1"], "method 'noisy' is not in this run"),
    (["--set", "problem.binning=3"], "problem.binning must be 1, 2, 4 or 8"),
    (["--set", "problem.views=1"], "unknown parameter 'views' of problem"),
    (["--set", "ssim.normalisation=zscore"], "unknown normalisation 'zscore'"),
    (["--methods", "nosuch"], "unknown method 'nosuch'; available: baditerate, broken, cheat,"),
    (["--views", "9,x"], "cannot read view list"),
    (["--views", "0,25"], "view subset [0, 25] is empty or names views that are not used lenses ([0, 25])"),
    (["--views", "9,9,10"], "view list '9,9,10' names view(s) [9] more than once"),
    (["--calibration", "no/such.csv"], "calibration file no/such.csv does not exist"),
])
def test_bad_arguments_exit_2_with_one_line(command_line, capsys, tmp_path, args, message):
    argv = ["--methods", "exact", *args] if "--methods" not in args else args
    assert command_line(*argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "results").exists()  # no run folder for a plan that is not valid


def test_a_calibration_with_a_lens_off_the_sensor_is_refused(command_line, capsys, tmp_path):
    path = tmp_path / "far.csv"
    FIMicGeometry.default().to_csv(path)
    table = pd.read_csv(path)
    table.loc[table["view"] == 4, "b_x"] = 9000.0
    table.to_csv(path, index=False)
    assert command_line("--methods", "exact", "--calibration", str(path)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"calibration file {path}: view 4: lens centre (b_x, b_y) = (9000.0, " in err
    assert "lies outside the 2400 × 2048 px sensor" in err and not (tmp_path / "results").exists()
    assert cli.main(["geometry", "--calibration", str(path)]) == 2


def test_unwritable_outputs_exit_2_with_one_line(command_line, capsys, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert cli.main(["run", "--methods", "exact", "--datasets", "tiny_a", "--quiet",
                     "--out", str(blocker / "results")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: results folder {blocker / 'results'} cannot be created: a file is in the way; " \
                  "choose another with --out DIR\n"
    assert command_line("--methods", "exact") == 0
    capsys.readouterr()
    assert cli.main(["report", "latest", "--results", str(tmp_path / "results"),
                     "--out", str(blocker / "index.html")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "report file" in err and "a file is in the way" in err and "--out FILE" in err
    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", blocker / "reports")
    assert command_line("--methods", "exact", "--report") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(blocker / "reports") in err

    def read_only(folder):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(files, "_probe", read_only)
    assert cli.main(["run", "--methods", "exact", "--datasets", "tiny_a", "--quiet",
                     "--out", str(tmp_path / "elsewhere")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not writable (Read-only file system); choose another with --out" in err


def test_exit_status_is_1_when_a_job_failed_else_0(command_line, capsys, tmp_path):
    assert command_line("--methods", "exact") == 0
    out = capsys.readouterr().out
    assert "results:" in out and "exact" in out and "1 job(s) computed" in out
    assert command_line("--methods", "exact,broken") == 1
    out = capsys.readouterr().out
    assert "failed: broken on tiny_a: RuntimeError: diverged" in out
    assert command_line("--methods", "exact") == 0
    assert "0 job(s) computed, 0 reused from earlier runs, 1 already stored" in capsys.readouterr().out


# ------------------------------------------------------------------ store and meter details
def test_downsampled_artifacts_keep_the_box():
    grid = EvalGrid((40, 96, 200))
    x = grid.points_um()[..., 0]
    volume = np.exp(-((x - 100.0) ** 2) / (2 * 40.0**2)).astype(np.float32)
    small = downsample(volume)
    assert small.shape == (40, 64, 64)
    small_x = EvalGrid(small.shape, grid.bounds_um).axis_um("x")
    profile = small[20, 32]
    assert small_x[np.argmax(profile)] == pytest.approx(100.0, abs=grid.spacing_um[0] * 200 / 64)
    assert profile.max() == pytest.approx(1.0, abs=0.05)


def test_the_meter_sees_memory_and_cpu_of_its_block():
    if not resources._reset_peak_rss():
        pytest.skip("this kernel cannot reset the peak RSS: the meter reports the process's lifetime peak")
    with ResourceMeter() as idle:
        pass
    with ResourceMeter() as busy:
        block = np.ones(40_000_000)  # 305 MiB
        start = time.process_time()
        while time.process_time() - start < 0.2:
            block[:1000] += 1.0
    assert busy.peak_mem_mb - idle.peak_mem_mb > 250
    assert busy.cpu_s >= 0.2 and busy.wall_s >= 0.2 and busy.threads >= 1
    assert math.isnan(busy.peak_gpu_mem_mb)


def test_the_command_line_images_every_dataset_under_lab_unless_told_otherwise():
    from bench.core.errors import ParameterError
    from bench.report.leaderboard import imaging_conditions
    from bench.run.plan import make_plan

    registry = plugin_registry.default_registry()
    for command in (["run"], ["sweep", "study.toml"], ["datasets", "build", "poiseuille"]):
        assert cli.build_parser().parse_args(command).imaging == "lab"
    plan = make_plan(registry, methods="rld", datasets="poiseuille,turbulent", imaging="lab",
                     assignments=["turbulent.preset=ideal"])
    presets = {d.name: d.params.preset for d in plan.datasets}
    assert presets == {"poiseuille": "lab", "turbulent": "ideal"}  # a dataset's own choice wins
    assert plan.datasets[0].params.calibration_error_px == pytest.approx(0.35)  # the preset's values applied
    assert make_plan(registry, methods="rld", datasets="poiseuille").datasets[0].params.preset == "ideal"
    with pytest.raises(ParameterError, match="unknown imaging preset 'lob'; choose one of ideal, thesis, lab"):
        make_plan(registry, methods="rld", datasets="poiseuille", imaging="lob")
    rows = pd.DataFrame({"dataset": ["poiseuille", "turbulent"],
                         "dataset_params": [json.dumps({"preset": p}) for p in ("lab", "ideal")]})
    assert imaging_conditions(rows) == {"poiseuille": "lab", "turbulent": "ideal"}
