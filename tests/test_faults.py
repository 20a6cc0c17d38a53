"""The fault table of issue 22: each row's input, reproduced, gets its expected behaviour.

A usage error is one line on stderr and exit status 2, before any work (no dataset built, no run folder).
Recordings are imported from small synthetic elemental-image stacks (no dataset is rendered); runs use the
quick profile's binning 4 on a 16³ eval grid, or the test plug-ins and fake dataset store of test_runner.
"""

from __future__ import annotations

import shlex
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from bench import cli
from bench.core import registry as plugin_registry
from bench.core.errors import DatasetError, ParameterError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import EvalGrid, Problem
from bench.core.truth import Truth
from bench.store import datasets as dataset_store
from bench.store import entries, loading
from bench.store.recording import import_recording
from bench.store.reader import StoredRun
from bench.store.results import RESULTS_FILE, VOLUMES_FILE, ResultStore
from test_runner import BEAMLETS, GRID, FakeStore, command_line, plugins  # noqa: F401  (fixtures)


def _real_run(tmp_path: Path, *args: str) -> int:
    """``python -m bench run`` with the repository's plug-ins, results and data under ``tmp_path``."""
    return cli.main(["run", "--out", str(tmp_path / "results"), "--data", str(tmp_path / "data"), "--quiet", *args])


def _one_line(capsys, *words: str) -> str:
    """The single error line on stderr, checked to hold every one of ``words``."""
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert all(word in err for word in words), err
    return err


def _nothing_in(*folders: Path) -> bool:
    return all(not folder.exists() or not any(folder.iterdir()) for folder in folders)


# ------------------------------------------------------------------ small recordings
@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    """A calibration and two EI stacks (t0, t1) of three bright lines moving 3 px in x, over a dark offset."""
    folder = tmp_path_factory.mktemp("frames")
    geometry = FIMicGeometry.default()
    geometry.to_csv(folder / "calibration.csv")
    n, views = geometry.ei_size_px, len(geometry.used_views)
    x = np.arange(n, dtype=np.float64)
    rng = np.random.default_rng(0)
    for i in (0, 1):
        row = 200.0 + sum(3000.0 * np.exp(-((x - c - 3 * i) ** 2) / (2 * 5.0**2)) for c in (150, 227, 300))
        stack = np.broadcast_to(row, (views, n, n)) + rng.normal(0.0, 10.0, (views, n, n))
        tifffile.imwrite(folder / f"t{i}.tif", np.clip(stack, 0, 65535).astype(np.uint16))
    return folder


def _import(frames: Path, root: Path, name: str = "rec", *, images=("t0.tif", "t1.tif"), **options) -> Path:
    settings = {"dt_s": 0.1 if len(images) > 1 else None, "grid": 16, "dark_offset_counts": 200.0,
                "background": "none", **options}  # no per-view background fit: loads in a blink
    return import_recording(name, [frames / f for f in images], frames / "calibration.csv", root=root, **settings)


@pytest.fixture(scope="module")
def recording(frames, tmp_path_factory) -> Path:
    """The data root that holds the recording ``rec`` (two instants, 16³ grid)."""
    root = tmp_path_factory.mktemp("data")
    _import(frames, root)
    return root


# ------------------------------------------------------------------ instants that are not finite
@pytest.mark.parametrize("times", ["0,nan", "0,inf"])
def test_instants_that_are_not_finite_are_one_line(tmp_path, capsys, times, frames):
    assert _real_run(tmp_path, "--methods", "zsmear", "--datasets", "poiseuille",
                     "--set", f"poiseuille.times_s={times}") == 2
    _one_line(capsys, "instants", "finite")
    assert cli.main(["datasets", "build", "poiseuille", "--out", str(tmp_path / "data"), "--quiet",
                     "--set", f"times_s={times}"]) == 2
    _one_line(capsys, "instants", "finite")
    assert cli.main(["datasets", "import", "rec", "--images", str(frames / "t0.tif"), str(frames / "t1.tif"),
                     "--calibration", str(frames / "calibration.csv"), "--times", times, "--grid", "16",
                     "--out", str(tmp_path / "data")]) == 2
    _one_line(capsys, "--times", "instants must be finite")
    assert _nothing_in(tmp_path / "results", tmp_path / "data")


# ------------------------------------------------------------------ a grid larger than the machine's memory
def test_a_grid_too_large_for_memory_is_refused_before_any_work(tmp_path, capsys, frames):
    assert _real_run(tmp_path, "--methods", "zsmear", "--datasets", "poiseuille",
                     "--set", "poiseuille.grid=100000") == 2
    _one_line(capsys, "100000³ grid", "GiB of memory", "smaller grid")
    assert cli.main(["datasets", "build", "poiseuille", "--out", str(tmp_path / "data"), "--quiet",
                     "--set", "grid=100000"]) == 2
    _one_line(capsys, "100000³ grid", "GiB of memory")
    assert cli.main(["datasets", "import", "big", "--images", str(frames / "t0.tif"), str(frames / "t1.tif"),
                     "--calibration", str(frames / "calibration.csv"), "--dt", "0.1", "--grid", "100000",
                     "--out", str(tmp_path / "data")]) == 2
    _one_line(capsys, "100000³ grid", "GiB of memory")
    assert _nothing_in(tmp_path / "results", tmp_path / "data")


# ------------------------------------------------------------------ damaged result tables
def _run_dir(results: Path) -> Path:
    (run_dir,) = [p for p in results.iterdir() if (p / "run.json").is_file()]
    return run_dir


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_a_truncated_results_file_names_itself_and_its_repair(command_line, capsys, tmp_path):
    assert command_line("--methods", "exact,noisy") == 0
    run_dir = _run_dir(tmp_path / "results")
    rows = ResultStore(run_dir).read()
    _truncate(run_dir / RESULTS_FILE)
    capsys.readouterr()
    report = ["report", "latest", "--results", str(tmp_path / "results"), "--out", str(tmp_path / "index.html")]
    assert cli.main(report) == 2
    _one_line(capsys, f"results file {run_dir / RESULTS_FILE} is damaged", f"rm {run_dir / RESULTS_FILE}")
    (run_dir / RESULTS_FILE).unlink()  # the repair the line names: the rows come from the run's parts again
    pd.testing.assert_frame_equal(ResultStore(run_dir).read().sort_values("job_key", ignore_index=True),
                                  rows.sort_values("job_key", ignore_index=True))
    # a truncated part of the run: the repair is to delete it and run the command again
    part = sorted((run_dir / "parts").glob("*.parquet"))[0]
    _truncate(part)
    assert cli.main(report) == 2
    _one_line(capsys, f"job part {part} is damaged", f"rm {part}", "run the same command again")
    part.unlink()
    assert command_line("--methods", "exact,noisy") == 0
    assert "0 job(s) computed, 1 reused from earlier runs, 1 already stored" in capsys.readouterr().out
    assert len(ResultStore(run_dir).read()) == len(rows)


def test_a_truncated_part_in_the_job_cache_is_one_line(command_line, capsys, tmp_path):
    assert command_line("--methods", "exact") == 0
    (part,) = (tmp_path / "results" / "jobs" / "parts").glob("*.parquet")
    _truncate(part)
    shutil.rmtree(_run_dir(tmp_path / "results"))  # the job is linked from the cache again
    capsys.readouterr()
    assert command_line("--methods", "exact") == 2
    _one_line(capsys, str(part), "damaged", f"rm {part}")
    part.unlink()
    assert command_line("--methods", "exact") == 0


# ------------------------------------------------------------------ a deleted artifact
def test_a_deleted_artifact_is_reported_and_restored_by_running_again(command_line, capsys, tmp_path, monkeypatch):
    monkeypatch.setattr("bench.report.figures.png", lambda fig: b"PNG")  # the figures are built, not encoded
    assert command_line("--methods", "exact,noisy") == 0
    run_dir = _run_dir(tmp_path / "results")
    table = pd.read_parquet(run_dir / RESULTS_FILE)
    key = table.loc[table["method"] == "noisy", "job_key"].iloc[0]
    volumes = run_dir / "artifacts" / key / VOLUMES_FILE
    volumes.unlink()
    capsys.readouterr()
    assert cli.main(["report", "latest", "--results", str(tmp_path / "results"),
                     "--out", str(tmp_path / "index.html")]) == 0
    err = capsys.readouterr().err
    (line,) = [line for line in err.splitlines() if line.startswith("warning: ")]
    assert f"noisy on tiny_a (job {key}): {VOLUMES_FILE} missing in " in line and "run the run's command" in line
    assert command_line("--methods", "exact,noisy") == 0  # restored from results/jobs/, nothing computed
    out = capsys.readouterr().out
    assert "0 job(s) computed, 1 reused from earlier runs, 1 already stored" in out
    assert volumes.is_file() and StoredRun.open(run_dir).missing_artifacts() == []


# ------------------------------------------------------------------ frames without an image
@pytest.mark.parametrize("value, state", [(0, "all zero"), (65535, "saturated")])
def test_a_uniform_frame_is_refused_by_name(frames, tmp_path, capsys, value, state):
    bad = tmp_path / "bad.tif"
    tifffile.imwrite(bad, np.full(tifffile.imread(frames / "t1.tif").shape, value, np.uint16))
    root = tmp_path / "data"
    assert cli.main(["datasets", "import", "rec", "--images", str(frames / "t0.tif"), str(bad),
                     "--calibration", str(frames / "calibration.csv"), "--dt", "0.1", "--grid", "16",
                     "--out", str(root)]) == 2
    _one_line(capsys, f"frame t1 {bad}", state, "holds no image")
    assert _nothing_in(root)


def test_a_partly_saturated_frame_is_imported_with_a_warning_naming_it(frames, tmp_path, capsys):
    stack = tifffile.imread(frames / "t1.tif")
    stack[:, :100] = 65535  # a fifth of every view clipped
    clipped = tmp_path / "clipped.tif"
    tifffile.imwrite(clipped, stack)
    entry = _import(frames, tmp_path / "data", images=("t0.tif", str(clipped)))
    err = capsys.readouterr().err
    assert f"warning: frame t1 {clipped}: 22.0 % of the used views' pixels are saturated" in err
    assert entries.check_entry(entry) is None


# ------------------------------------------------------------------ camera parameters with the camera off
@pytest.mark.parametrize("args", [
    ["--set", "poiseuille.preset=ideal", "--set", "poiseuille.photons_peak=1"],
    ["--imaging", "ideal", "--set", "poiseuille.read_noise_e=3"],
])
def test_camera_parameters_with_the_camera_off_are_refused(tmp_path, capsys, args):
    assert _real_run(tmp_path, "--methods", "zsmear", "--datasets", "poiseuille", *args) == 2
    _one_line(capsys, "camera off", "set camera=true")
    assert cli.main(["datasets", "build", "poiseuille", "--out", str(tmp_path / "data"), "--quiet",
                     "--imaging", "ideal", "--set", "photons_peak=1"]) == 2
    _one_line(capsys, "photons_peak", "camera off")
    assert _nothing_in(tmp_path / "results", tmp_path / "data")


def test_the_camera_preset_values_are_not_camera_parameters_changed():
    """Presets with the camera on take camera parameters; the camera off with its own defaults builds."""
    plugin = plugin_registry.default_registry().get("datasets", "poiseuille")
    assert plugin.make_params("quick", {"preset": "lab", "photons_peak": 1}).photons_peak == 1
    assert plugin.make_params("quick", {"preset": "ideal"}).camera is False


# ------------------------------------------------------------------ time to quality that cannot be measured
class OneInstantStore(FakeStore):
    """The fake store of test_runner with a single instant: no pair of instants, so no velocity."""

    def load_case(self, path, *, views, binning):
        problem, truth = super().load_case(path, views=views, binning=binning)
        one = Problem(problem.dataset, problem.geometry, problem.images[:1], problem.times_s[:1], GRID,
                      {"volumes": problem.meta["volumes"][:1]})
        return one, Truth(truth.volumes[:1], BEAMLETS)


def test_time_to_quality_without_truth_or_a_pair_of_instants_is_empty(plugins, monkeypatch, tmp_path, capsys,
                                                                       recording):
    from bench.scoring.time_to_quality import COLUMNS

    store = OneInstantStore()
    monkeypatch.setattr(dataset_store, "ensure_dataset", store.ensure_dataset)
    monkeypatch.setattr(loading, "load_case", store.load_case)
    monkeypatch.setattr(plugin_registry, "default_registry", lambda: plugins)
    assert cli.main(["run", "--out", str(tmp_path / "one"), "--data", str(tmp_path / "data"), "--quiet",
                     "--datasets", "tiny_a", "--methods", "converging"]) == 0
    out = capsys.readouterr().out
    table = pd.read_parquet(_run_dir(tmp_path / "one") / RESULTS_FILE)
    assert table["time_to_velocity_5pct_wall"].isna().all() and table["time_to_velocity_2pct_cpu"].isna().all()
    assert table["time_to_mask_nrmse_006_wall"].notna().all()  # scored against the truth: a time or inf
    assert "inf" not in out and "to vel." not in out  # an empty column is left out of the leaderboard
    monkeypatch.undo()
    # a recording: no truth, nothing to reach
    assert _real_run(tmp_path, "--methods", "sart", "--datasets", "rec", "--data", str(recording),
                     "--set", "sart.iterations=2") == 0
    out = capsys.readouterr().out
    table = pd.read_parquet(_run_dir(tmp_path / "results") / RESULTS_FILE)
    assert all(table[c.name].isna().all() for c in COLUMNS if c.name in table)
    assert "inf" not in out and "to vel." not in out and "to NRMSE" not in out


# ------------------------------------------------------------------ the constant baseline on a recording
def test_the_constant_baseline_finds_no_beamlet_and_no_velocity(recording, tmp_path, capsys):
    from bench.scoring.agreement import VELOCITY_FILE
    from bench.core.beamlet_detection import detect_beamlets
    from bench.scoring.recovered_velocity import recovered_velocity

    grid = EvalGrid((16, 16, 16))
    assert detect_beamlets(np.full(grid.shape, 7.5, np.float32), grid) == []
    flat = Problem("flat", FIMicGeometry.default().binned(8), np.zeros((2, 19, 56, 56), np.float32),
                   np.array([0.0, 0.1]), grid)
    assert recovered_velocity(np.full((2, *grid.shape), 7.5, np.float32), flat).empty
    assert _real_run(tmp_path, "--methods", "constant,zsmear", "--datasets", "rec", "--data", str(recording)) == 0
    capsys.readouterr()
    velocity = pd.read_csv(_run_dir(tmp_path / "results") / VELOCITY_FILE)
    assert not (velocity["method"] == "constant").any()  # no beamlet found: no velocity
    assert (velocity["method"] == "zsmear").any()  # the lines of the recording are found by a real guess


# ------------------------------------------------------------------ recordings named like a plug-in
@pytest.mark.parametrize("name, owner", [("rld", "a method"), ("ssim", "a metric"), ("problem", "runner's settings"),
                                         ("poiseuille", "a synthetic dataset")])
def test_a_recording_may_not_take_the_name_of_a_plugin_or_problem(frames, tmp_path, capsys, name, owner):
    assert cli.main(["datasets", "import", name, "--images", str(frames / "t0.tif"), "--calibration",
                     str(frames / "calibration.csv"), "--grid", "16", "--out", str(tmp_path / "data")]) == 2
    _one_line(capsys, f"recording name {name!r}", owner, "choose another")
    assert _nothing_in(tmp_path / "data")


# ------------------------------------------------------------------ a method's views outside the run's views
def test_a_method_view_outside_the_runs_views_is_refused_before_anything_runs(tmp_path, capsys):
    assert _real_run(tmp_path, "--views", "1,2,3", "--methods", "zsmear", "--datasets", "poiseuille") == 2
    err = _one_line(capsys, "zsmear.views=10", "[10]", "views [1, 2, 3]")
    assert _nothing_in(tmp_path / "results", tmp_path / "data")
    # the hint names a view the run has, and following it gives a valid plan
    hint = err.rsplit("--set ", 1)[1].strip()
    assert hint == "zsmear.views=2"
    from bench.run.plan import make_plan

    plan = make_plan(plugin_registry.default_registry(), methods="zsmear", datasets="poiseuille", views=(1, 2, 3),
                     assignments=[hint])
    assert plan.methods[0].params.views == "2"


# ------------------------------------------------------------------ hints that work
def test_zsmears_hint_at_run_time_names_a_view_of_the_problem():
    from bench.recon.baselines import BackProjectionParams

    geometry = FIMicGeometry.default().binned(8).subset([4, 5, 6])
    problem = Problem("p", geometry, np.zeros((1, 3, 56, 56), np.float32), np.zeros(1), EvalGrid((8, 8, 8)))
    with pytest.raises(ParameterError) as error:
        BackProjectionParams(views="10").indices(problem, "zsmear")
    assert str(error.value).endswith(f"--set zsmear.views={geometry.central_view}") and geometry.central_view == 5


def test_a_tampered_recording_names_the_import_that_repairs_it(frames, tmp_path, capsys):
    entry = _import(frames, tmp_path / "data")
    stack = tifffile.imread(entry / "views_t1.tif")
    stack[:, 10:20, 10:20] = 7
    tifffile.imwrite(entry / "views_t1.tif", stack)
    with pytest.raises(DatasetError) as error:
        loading.load_case(entry)
    text = str(error.value)
    assert "views_t1.tif" in text and "datasets build" not in text and "\n" not in text
    command = text.split("rebuild it with: ", 1)[1] if "rebuild it with: " in text else text.split("with: ", 1)[1]
    words = shlex.split(command)
    assert words[:5] == ["python", "-m", "bench", "datasets", "import"]
    assert cli.main(["datasets", "verify", "--root", str(tmp_path / "data")]) == 1
    out = capsys.readouterr().out
    assert f"FAILED        {entry}: " in out and f"with: {command}\n" in out  # the same hint from verify
    assert cli.main(words[3:]) == 0  # the hint, run as it is, imports the same entry again
    assert capsys.readouterr().out == f"imported {entry}\n"
    assert entries.check_entry(entry) is None and loading.load_case(entry, binning=4)[0].n_instants == 2


# ------------------------------------------------------------------ arguments silently accepted before
@pytest.mark.parametrize("args, words", [
    (["--workers", "0"], ["--workers", "≥ 1", "not 0"]),
    (["--workers", "-2"], ["--workers", "not -2"]),
    (["--views", ""], ["--views is empty"]),
    (["--views", " , "], ["--views is empty"]),
])
def test_workers_below_one_and_empty_views_are_one_line(command_line, capsys, tmp_path, args, words):
    assert command_line("--methods", "exact", *args) == 2
    _one_line(capsys, *words)
    assert not (tmp_path / "results").exists()


def test_a_sweep_with_workers_below_one_is_one_line(tmp_path, capsys):
    study = tmp_path / "s.toml"
    study.write_text('methods = ["zsmear"]\ndatasets = ["poiseuille"]\nmetric = "ssim"\nrows = "views"\n'
                     '[grid]\nviews = ["10", "9,10,11"]\n')
    assert cli.main(["sweep", str(study), "--workers", "0", "--out", str(tmp_path / "results"),
                     "--data", str(tmp_path / "data"), "--quiet"]) == 2
    _one_line(capsys, "--workers")
    assert _nothing_in(tmp_path / "results", tmp_path / "data")


def test_a_plugin_path_that_is_no_folder_is_a_warning(monkeypatch, tmp_path, capsys):
    missing = tmp_path / "no-such-plugins"
    monkeypatch.setenv(plugin_registry.EXTRA_PATH_VAR, str(missing))
    monkeypatch.setattr(plugin_registry, "_cached", None)
    registry = plugin_registry.default_registry()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("warning: ")
    assert f"${plugin_registry.EXTRA_PATH_VAR} names {missing}, which is not a folder" in err
    assert "zsmear" in registry.names("methods")  # the built-in plug-ins still load


# ------------------------------------------------------------------ sweep and timeit on a recording
def test_a_sweep_runs_on_a_recording(recording, tmp_path, capsys):
    study = tmp_path / "rec.toml"
    study.write_text(textwrap.dedent("""
        title = "views on a recording"
        methods = ["zsmear"]
        datasets = ["rec"]
        metric = "wall_s"
        rows = "zsmear.views"

        [grid]
        "zsmear.views" = ["9", "10"]
    """))
    assert cli.main(["sweep", str(study), "--out", str(tmp_path / "results"), "--data", str(recording),
                     "--quiet"]) == 0
    table = pd.read_parquet(_run_dir(tmp_path / "results") / RESULTS_FILE)
    assert set(table["dataset"]) == {"rec"} and (table["status"] == "ok").all() and len(table) == 4


def test_timeit_runs_on_a_recording(recording, capsys):
    assert cli.main(["timeit", "sart", "--dataset", "rec", "--data", str(recording), "--repeat", "1",
                     "--iterations", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "rec (quick profile, recorded imaging, binning 4, 2 instants, 19 views)" in out


# ------------------------------------------------------------------ datasets list on a recording
def test_datasets_list_shows_a_recordings_grid_and_source(recording, capsys):
    assert cli.main(["datasets", "list", "--root", str(recording)]) == 0
    out = capsys.readouterr().out
    (line,) = [line for line in out.splitlines() if line.strip().startswith("rec-")]
    assert "recording, times [0.0, 0.1] s, grid 16" in line and "imported from calibration.csv, t0.tif, t1.tif" in line
    assert "None" not in line and "paper defaults" not in line


def test_a_truncated_artifact_is_reported_and_computed_again(command_line, capsys, tmp_path, monkeypatch):
    """A damaged artifact (the run folder's file is a hard link of the job cache's: both are damaged) is named
    by the report, which leaves it out; running again computes its job anew."""
    monkeypatch.setattr("bench.report.figures.png", lambda fig: b"PNG")
    assert command_line("--methods", "exact,noisy,converging") == 0
    run_dir = _run_dir(tmp_path / "results")
    table = pd.read_parquet(run_dir / RESULTS_FILE).drop_duplicates("method").set_index("method")["job_key"]
    damaged = {"noisy": VOLUMES_FILE, "converging": "history.parquet"}
    for method, artifact in damaged.items():
        _truncate(run_dir / "artifacts" / table[method] / artifact)
    capsys.readouterr()
    assert cli.main(["report", "latest", "--results", str(tmp_path / "results"),
                     "--out", str(tmp_path / "index.html")]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(lines) == 2 and all(any(f"{method} on tiny_a (job {table[method]}): {artifact} damaged in " in line
                                       for line in lines) for method, artifact in damaged.items())
    assert command_line("--methods", "exact,noisy,converging") == 0
    assert "2 job(s) computed, 0 reused from earlier runs, 1 already stored" in capsys.readouterr().out
    assert StoredRun.open(run_dir).missing_artifacts() == []


@pytest.mark.parametrize("setting", ["poiseuille.u_max_um_s=nan", "poiseuille.rk4_step_s=inf",
                                     "poiseuille.photons_peak=inf"])
def test_a_parameter_that_is_not_finite_is_one_line(tmp_path, capsys, setting):
    assert _real_run(tmp_path, "--methods", "zsmear", "--datasets", "poiseuille", "--set", setting) == 2
    _one_line(capsys, setting.split(".")[1].split("=")[0], "finite")
