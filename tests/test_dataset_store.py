"""The dataset cache: CLI build/reuse/list, atomic entries, loading a Problem, bad input."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import tifffile

from bench import dataset_store
from bench.beamlets import BeamletArray
from bench.cli import main
from bench.errors import DatasetError
from bench.geometry import FIMicGeometry
from bench.params import params_dict
from bench.problem import EvalGrid
from bench.registry import default_registry
from bench.synthesis import ground_truth

SMALL = ["--set", "grid=32", "--set", "max_points=20000", "--quiet"]
SMALL_OVERRIDES = {"grid": "32", "max_points": "20000"}


def _build(root: Path, *extra: str) -> int:
    return main(["datasets", "build", "poiseuille", "--out", str(root), *SMALL, *extra])


def _entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir()) if root.exists() else []


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    assert _build(root) == 0
    (entry,) = root.iterdir()
    return entry


def test_build_writes_a_complete_entry(built):
    names = {p.name for p in built.iterdir()}
    for i in (0, 1):
        assert {f"sensor_t{i}.tif", f"views_t{i}.tif", f"gt_t{i}.mat"} <= names
    assert {"convergence.csv", "convergence.png", "calibration.csv", "meta.json"} <= names
    meta = json.loads((built / "meta.json").read_text())
    assert built == dataset_store.dataset_path("poiseuille", root=built.parent, overrides=SMALL_OVERRIDES)
    assert meta["times_s"] == [0.0, 0.1] and meta["seed"] == 0 and meta["params"]["grid"] == 32
    assert meta["points_per_beamlet"] == [20000, 20000] and len(meta["generation_s"]) == 2
    assert meta["intensity_scale"] > 0 and meta["code_version"] and len(meta["beamlets"]) == 6
    assert tifffile.imread(built / "sensor_t0.tif").dtype == np.uint16
    views = tifffile.imread(built / "views_t1.tif")
    assert views.shape == (19, 454, 454) and views.dtype == np.uint16
    assert max(tifffile.imread(built / f"sensor_t{i}.tif").max() for i in (0, 1)) == 65535  # one shared scale
    mat = scipy.io.loadmat(built / "gt_t0.mat")
    assert mat["volume"].shape == (32, 32, 32) and mat["volume"].dtype == np.float32
    np.testing.assert_allclose(mat["x_um"].ravel(), EvalGrid((32,) * 3).axis_um("x"))
    calibration = FIMicGeometry.from_csv(built / "calibration.csv")
    assert calibration.views == FIMicGeometry.default().views
    umask = os.umask(0)
    os.umask(umask)
    assert built.stat().st_mode & 0o777 == 0o777 & ~umask  # not left private by mkdtemp


def test_second_build_reuses_and_changed_set_builds_anew(built, capsys):
    root = built.parent
    mtimes = {p.name: p.stat().st_mtime_ns for p in built.iterdir()}
    capsys.readouterr()
    assert _build(root) == 0
    assert capsys.readouterr().out.startswith(f"reused {built}")
    assert {p.name: p.stat().st_mtime_ns for p in built.iterdir()} == mtimes
    assert _build(root, "--set", "seed=1") == 0
    out = capsys.readouterr().out
    assert out.startswith("built ") and str(built) not in out
    assert len(_entries(root)) == 2


def test_same_parameters_give_the_same_bytes(built, tmp_path):
    assert _build(tmp_path) == 0
    (other,) = tmp_path.iterdir()
    assert other.name == built.name
    for name in ("sensor_t0.tif", "views_t0.tif", "sensor_t1.tif", "views_t1.tif", "convergence.csv"):
        assert (other / name).read_bytes() == (built / name).read_bytes(), name
    a, b = (scipy.io.loadmat(p / "gt_t1.mat")["volume"] for p in (built, other))
    assert a.tobytes() == b.tobytes()


def test_load_problem_and_truth(built):
    problem, truth = dataset_store.load_case(built)
    meta = problem.meta
    assert problem.images.shape == (2, 19, 454, 454) and problem.images.dtype == np.float32
    assert truth.volumes.shape == (2, 32, 32, 32) and problem.dt_s == pytest.approx(0.1)
    assert problem.geometry.view_numbers == tuple(range(1, 20)) and len(truth.beamlets) == 6
    stack = tifffile.imread(built / "views_t0.tif")
    np.testing.assert_allclose(problem.images[0], stack / meta["intensity_scale"], rtol=1e-6)
    # Scale-free units: Σ pixels × s² of the central view is Σ_b ∫E₀ dV, up to 16-bit rounding.
    beamlets = BeamletArray(truth.beamlets, truth.z_range_um)
    total = sum(beamlets.volume_um3(b) for b in truth.beamlets)
    central = problem.images[0, problem.geometry.view_numbers.index(10)].sum()
    assert central * problem.geometry.um_per_px**2 == pytest.approx(total, rel=2e-3)
    np.testing.assert_array_equal(truth.volumes[0], ground_truth(beamlets, problem.eval_grid))
    # Poiseuille moves the centre line by u(z)·Δt.
    moved = truth.displacement_um(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 450.0]]))
    np.testing.assert_allclose(moved[:, 0], [40.0, 30.0], rtol=1e-9)


def test_a_method_cannot_reach_the_truth(built):
    """Nothing a method receives holds the truth volumes, the beamlets, the flow or its parameters."""
    problem, truth = dataset_store.load_case(built)
    assert not hasattr(problem, "ground_truth") and not hasattr(problem, "beamlets")
    assert set(problem.meta) <= set(dataset_store.IMAGING_META)
    assert not {"beamlets", "params", "flow", "beamlet_z_range_um", "seed"} & set(problem.meta)

    def arrays(value, depth=0):
        if isinstance(value, np.ndarray):
            yield value
        elif depth < 4 and isinstance(value, dict):
            for item in value.values():
                yield from arrays(item, depth + 1)
        elif depth < 4 and isinstance(value, (list, tuple)):
            for item in value:
                yield from arrays(item, depth + 1)
        elif depth < 4 and hasattr(value, "__dict__") and not callable(value):
            for item in vars(value).values():
                yield from arrays(item, depth + 1)

    for array in arrays(problem):
        assert array.shape[-3:] != truth.volumes.shape[-3:] or not np.array_equal(array, truth.volumes[..., :, :, :])
    assert not any(callable(v) for v in vars(problem).values())

    binned = dataset_store.load_problem(built, views=(9, 10, 11), binning=2)
    assert binned.images.shape == (2, 3, 227, 227) and binned.geometry.binning == 2
    assert binned.geometry.view_numbers == (9, 10, 11)
    np.testing.assert_allclose(binned.images[1], FIMicGeometry.bin_image(problem.images[1, 8:11], 2), rtol=1e-6)


def test_unknown_and_bad_parameters_exit_2_with_one_line(tmp_path, capsys):
    cases = [
        (["datasets", "build", "nope", "--out", str(tmp_path)], "unknown dataset 'nope'"),
        (["datasets", "build", "poiseuille", "--out", str(tmp_path), "--set", "gird=32"], "unknown parameter 'gird'"),
        (["datasets", "build", "poiseuille", "--out", str(tmp_path), "--set", "grid=abc"], "must be int"),
        (["datasets", "build", "poiseuille", "--out", str(tmp_path), "--set", "grid"], "key=value"),
        (["datasets", "build", "poiseuille", "--out", str(tmp_path), "--set", "tolerance=2"], "tolerance"),
    ]
    for argv, message in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and message in err, err
    assert _entries(tmp_path) == []


def test_unwritable_out_exits_2_and_writes_nothing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert _build(blocker / "data") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(blocker / "data") in err and "--out" in err
    if os.geteuid() == 0:
        return  # root writes through permission bits; the path under a file covers this case
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        assert _build(locked) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(locked) in err
        assert _entries(locked) == []
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize("bad", [np.zeros((19, 100, 100), np.uint16), np.zeros((19, 454, 454), np.float32)])
def test_tiff_of_wrong_shape_or_dtype_exits_2(built, tmp_path, capsys, bad):
    root = tmp_path / "data"
    entry = root / built.name
    shutil.copytree(built, entry)
    tifffile.imwrite(entry / "views_t0.tif", bad)
    before = _entries(root)
    capsys.readouterr()
    assert _build(root) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "views_t0.tif" in err and "expected (19, 454, 454) uint16" in err
    assert f"{bad.shape}" in err and str(bad.dtype) in err
    assert _entries(root) == before  # nothing half-written added
    with pytest.raises(DatasetError, match="views_t0.tif"):
        dataset_store.load_problem(entry)


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_interrupted_build_leaves_no_folder(tmp_path, monkeypatch, error):
    def fail(*args, **kwargs):
        raise error("stop")

    monkeypatch.setattr(dataset_store, "plot_convergence", fail)
    with pytest.raises(error):
        dataset_store.ensure_dataset("poiseuille", root=tmp_path, overrides=SMALL_OVERRIDES, progress=False)
    assert _entries(tmp_path) == []


def test_list_shows_plugins_and_entries(built, capsys):
    assert main(["datasets", "list", "--root", str(built.parent)]) == 0
    out = capsys.readouterr().out
    assert "poiseuille: 6 Gaussian beamlets" in out and "turbulent: " in out
    (line,) = [line for line in out.splitlines() if built.name in line]
    assert f"{built.name}: times [0.0, 0.1] s, grid 32" in line and "; set max_points=20000, grid=32" in line


def test_profiles_and_flow_rebuild_from_params():
    plugin = default_registry().get("datasets", "turbulent")
    assert plugin.make_params("quick").grid == 64 and plugin.make_params("paper").grid == 256
    params = plugin.make_params("paper", {"flow_seed": 2})
    again = plugin.make_params("paper", params_dict(params))  # as stored in meta.json
    assert again == params
    points = np.array([[0.0, 0.0, 0.0], [10.0, -20.0, -850.0]])
    a = plugin().flow(params).velocity_um_s(points, 1e-5)
    np.testing.assert_array_equal(a, plugin().flow(again).velocity_um_s(points, 1e-5))
    assert not np.array_equal(a, plugin().flow(plugin.make_params()).velocity_um_s(points, 1e-5))


def test_turbulent_builds_with_synthetic_field_and_with_a_cutout(tmp_path):
    small = {"grid": 16, "batch_points": 5000, "max_points": 5000, "map_stride": 1}
    path = dataset_store.ensure_dataset("turbulent", root=tmp_path, overrides=small, progress=False)
    meta = json.loads((path / "meta.json").read_text())
    unit = meta["flow"]["convective_time_s"]
    assert meta["times_s"][1] == pytest.approx(0.026 * unit) and meta["flow"]["kind"] == "synthetic channel"
    problem, truth = dataset_store.load_case(path, binning=4)
    assert problem.images.shape == (2, 19, 113, 113)
    assert not np.array_equal(truth.volumes[0], truth.volumes[1])

    # A uniform-flow cutout: the ground truth at t1 is the t0 field shifted by u·t1 along x.
    u0 = 2.0e6  # µm/s, so u·t1 ≈ 34 µm
    x = np.linspace(-2000.0, 2000.0, 5)
    z = np.linspace(-1000.0, 1000.0, 3)
    cutout = tmp_path / "cutout.npz"
    shape = (3, 5, 5)
    np.savez(cutout, x=x, y=x, z=z, u=np.full(shape, u0), v=np.zeros(shape), w=np.zeros(shape))
    overrides = {**small, "grid": 32, "velocity_file": str(cutout)}
    path = dataset_store.ensure_dataset("turbulent", root=tmp_path, overrides=overrides, progress=False)
    problem, case_truth = dataset_store.load_case(path, views=(10,), binning=8)
    grid, truth = problem.eval_grid, case_truth.volumes
    params = default_registry().get("datasets", "turbulent").make_params("paper", overrides)
    beamlets = params.beamlet_array()
    points = grid.points_um() - np.array([u0 * problem.times_s[1], 0.0, 0.0])
    np.testing.assert_allclose(truth[1], beamlets.intensity(points), atol=1e-6)
    key = dataset_store.cache_key("turbulent", params)
    np.savez(cutout, x=x, y=x, z=z, u=np.full(shape, 2 * u0), v=np.zeros(shape), w=np.zeros(shape))
    assert dataset_store.cache_key("turbulent", params) != key  # an edited cutout is a new entry
