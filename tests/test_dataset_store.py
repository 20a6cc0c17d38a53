"""The dataset cache: CLI build/reuse/list, atomic entries, loading a Problem, bad input."""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.io
import tifffile

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.store import entries
from bench.simulation.beamlets import BeamletArray
from bench.cli import main
from bench.core.errors import DatasetError
from bench.core.files import file_hash
from bench.core.geometry import FIMicGeometry
from bench.core.params import params_dict
from bench.core.problem import EvalGrid
from bench.core.registry import default_registry
from bench.simulation.synthesis import ground_truth

ROOT = Path(__file__).resolve().parent.parent
SMALL = ["--set", "grid=32", "--set", "max_points=20000", "--imaging", "ideal", "--quiet"]  # the plug-in default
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
    meta = json.loads((built / "meta.json").read_text())
    assert names == {*meta["files"], "meta.json"} and "calibration.csv" in names  # every listed file, no other
    assert set(meta["checksums"]) == set(meta["files"]) and entries.check_entry(built) is None
    assert built == dataset_store.dataset_path("poiseuille", root=built.parent, overrides=SMALL_OVERRIDES)
    assert meta["times_s"] == [0.0, 0.1] and meta["seed"] == 0 and meta["params"]["grid"] == 32
    assert len(meta["points_per_beamlet"]) == 2 and len(meta["generation_s"]) == 2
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
    files = json.loads((built / "meta.json").read_text())["files"]
    for name in (f for f in files if f.endswith((".tif", ".csv"))):
        assert (other / name).read_bytes() == (built / name).read_bytes(), name
    a, b = (scipy.io.loadmat(p / "gt_t1.mat")["volume"] for p in (built, other))
    assert a.tobytes() == b.tobytes()


def test_load_problem_and_truth(built):
    problem, truth = loading.load_case(built)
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
    problem, truth = loading.load_case(built)
    assert not hasattr(problem, "ground_truth") and not hasattr(problem, "beamlets")
    assert set(problem.meta) <= set(loading.IMAGING_META)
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

    binned = loading.load_problem(built, views=(9, 10, 11), binning=2)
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


def _copy(built: Path, root: Path) -> Path:
    entry = root / built.name
    shutil.copytree(built, entry)
    return entry


def _overwrite_pixels(entry: Path) -> None:
    stack = tifffile.imread(entry / "views_t0.tif")
    stack[:, 200:260, 200:260] = 1000  # same shape, dtype and size: the header stays intact
    tifffile.imwrite(entry / "views_t0.tif", stack)


def _truncate(entry: Path) -> None:
    data = (entry / "views_t1.tif").read_bytes()
    (entry / "views_t1.tif").write_bytes(data[: len(data) // 2])


def _edit_calibration(entry: Path) -> None:
    table = pd.read_csv(entry / "calibration.csv")
    table["a_x"] *= 1.5  # still a valid calibration
    table.to_csv(entry / "calibration.csv", index=False, float_format="%.17g")


def _edit_meta(entry: Path) -> None:
    meta = json.loads((entry / "meta.json").read_text())
    meta["times_s"] = [0.0, 0.2]
    (entry / "meta.json").write_text(json.dumps(meta, indent=2))


def _strip_hashes(entry: Path) -> None:
    """An entry as built before content hashes were recorded."""
    meta = json.loads((entry / "meta.json").read_text())
    for key in ("checksums", "meta_hash", "calibration_file", "calibration_hash"):
        meta.pop(key)
    (entry / "meta.json").write_text(json.dumps(meta, indent=2))


DAMAGE = {
    "wrong shape": (lambda e: tifffile.imwrite(e / "views_t0.tif", np.zeros((19, 100, 100), np.uint16)),
                    "views_t0.tif: found shape (19, 100, 100) uint16, expected (19, 454, 454) uint16"),
    "wrong dtype": (lambda e: tifffile.imwrite(e / "views_t0.tif", np.zeros((19, 454, 454), np.float32)),
                    "views_t0.tif: found shape (19, 454, 454) float32, expected (19, 454, 454) uint16"),
    "pixels overwritten": (_overwrite_pixels, "views_t0.tif differs from its content when built"),
    "truncated": (_truncate, "views_t1.tif"),
    "calibration edited": (_edit_calibration, "calibration.csv"),
    "meta edited": (_edit_meta, "meta.json was edited after the build"),
    "built before hashes": (_strip_hashes, "has no content hashes (built before they were recorded)"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_changed_entry_is_refused_by_name_with_the_command_that_rebuilds_it(built, tmp_path, damage):
    change, message = DAMAGE[damage]
    entry = _copy(built, tmp_path)
    assert entries.check_entry(entry) is None
    change(entry)
    with pytest.raises(DatasetError, match="rebuild it with: ") as error:
        loading.load_case(entry)
    text = str(error.value)
    assert message in text and "\n" not in text
    assert text.endswith(f"rebuild it with: {entries.rebuild_command(entry)}")
    assert entries.rebuild_command(entry) == (f"python -m bench datasets build poiseuille --profile quick "
                                                    f"--out {tmp_path} --imaging ideal --set max_points=20000 "
                                                    f"--set grid=32")


@pytest.mark.parametrize("damage", ["pixels overwritten", "truncated", "built before hashes"])
def test_build_rebuilds_an_entry_that_fails_verification(built, tmp_path, capsys, damage):
    entry = _copy(built, tmp_path)
    DAMAGE[damage][0](entry)
    text = str(entries.check_entry(entry))
    command = shlex.split(entries.rebuild_command(entry))
    capsys.readouterr()
    assert main([*command[3:], "--quiet"]) == 0  # the command the error message gives
    out, err = capsys.readouterr()
    assert out.startswith(f"rebuilt {entry}") and f"rebuilding {entry}: {text}" in err
    assert entries.check_entry(entry) is None
    assert (entry / "views_t0.tif").read_bytes() == (built / "views_t0.tif").read_bytes()
    assert _entries(tmp_path) == [built.name]  # no temporary or old folder left


def test_verify_reports_every_entry(built, tmp_path, capsys):
    for name in ("good", "bad", "old"):
        _copy(built, tmp_path / name)
    _overwrite_pixels(tmp_path / "bad" / built.name)
    _strip_hashes(tmp_path / "old" / built.name)
    assert main(["datasets", "verify", "--root", str(tmp_path / "good")]) == 0
    assert capsys.readouterr().out.startswith(f"ok            {tmp_path / 'good' / built.name}\n")
    assert main(["datasets", "verify", "poiseuille", "--root", str(tmp_path / "bad")]) == 1
    out = capsys.readouterr().out
    assert out.startswith("FAILED") and "views_t0.tif differs" in out and "rebuild it with: python -m bench" in out
    assert main(["datasets", "verify", str(tmp_path / "old" / built.name)]) == 1
    out = capsys.readouterr().out
    assert out.startswith("unverifiable") and "no content hashes" in out and "datasets build poiseuille" in out
    assert main(["datasets", "verify", "nope", "--root", str(tmp_path / "good")]) == 2
    err = capsys.readouterr().err
    assert "no dataset entry 'nope'" in err and built.name in err and err.count("\n") == 1


def test_a_killed_build_leaves_a_folder_the_next_build_removes(tmp_path, capsys):
    code = ("from bench.store import datasets; datasets.ensure_dataset('poiseuille', root=%r, "
            "overrides={'grid': '32', 'max_points': '20000000'}, progress=False)" % str(tmp_path))
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".*.tmp")) and time.monotonic() < deadline and child.poll() is None:
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    (left,) = tmp_path.glob(".*.tmp")
    assert f".build-{child.pid}@" in left.name
    assert entries.remove_stale_builds(tmp_path) == [left]
    assert f"removed {left}: left by an interrupted build (its build process {child.pid} is gone)" in \
        capsys.readouterr().err
    assert not left.exists()


def test_only_abandoned_temporary_folders_are_removed(tmp_path, capsys):
    host = socket.gethostname()
    gone = subprocess.Popen(["true"])
    gone.wait()
    folders = {name: tmp_path / name for name in (
        f".a-1.build-{gone.pid}@{host}.x1.tmp",      # this host, process gone: removed
        f".a-1.build-{os.getpid()}@{host}.x2.tmp",   # this host, process alive: kept, however old
        ".a-1.build-7@elsewhere.x3.tmp",             # another host, written to just now: kept
        ".a-1.build-8@elsewhere.x4.tmp",             # another host, idle for 2 h: removed
        ".a-1.oldstyle.tmp",                         # an older version's name, idle for 2 h: removed
    )}
    for folder in folders.values():
        (folder / "part").mkdir(parents=True)
    for name in list(folders)[3:] + [list(folders)[1]]:
        for path in (folders[name] / "part", folders[name]):
            os.utime(path, (time.time() - 7200, time.time() - 7200))
    removed = entries.remove_stale_builds(tmp_path)
    assert sorted(p.name for p in removed) == sorted(list(folders)[i] for i in (0, 3, 4))
    err = capsys.readouterr().err
    assert f"its build process {gone.pid} is gone" in err and "nothing was written in it for 2.0 h" in err


def test_a_concurrent_build_waits_and_reuses(built, tmp_path, monkeypatch):
    """The second of two builds of one entry waits for the first's lock and builds nothing."""
    entry = tmp_path / built.name
    builds = []
    real = dataset_store.exclusive

    @contextlib.contextmanager
    def first_finishes_meanwhile(path, **kwargs):
        shutil.copytree(built, entry)  # what the process holding the lock wrote
        with real(path, **kwargs) as held:
            yield held

    monkeypatch.setattr(dataset_store, "exclusive", first_finishes_meanwhile)
    monkeypatch.setattr(entries, "_work_folder", lambda *a: builds.append(a))
    path = dataset_store.ensure_dataset("poiseuille", root=tmp_path, overrides=SMALL_OVERRIDES, progress=False)
    assert path == entry and builds == []


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_interrupted_build_leaves_no_folder(tmp_path, monkeypatch, error):
    def fail(*args, **kwargs):
        raise error("stop")

    monkeypatch.setattr(scipy.io, "savemat", fail)  # the ground truth of instant 0
    with pytest.raises(error):
        dataset_store.ensure_dataset("poiseuille", root=tmp_path, overrides=SMALL_OVERRIDES, progress=False)
    assert _entries(tmp_path) == []


def test_set_may_name_the_dataset_being_built(built, capsys):
    root = built.parent
    capsys.readouterr()
    assert main(["datasets", "build", "poiseuille", "--out", str(root), "--set", "poiseuille.grid=32",
                 "--set", "max_points=20000", "--set", "preset=ideal", "--quiet"]) == 0
    assert capsys.readouterr().out.startswith(f"reused {built}")
    assert main(["datasets", "build", "poiseuille", "--out", str(root), "--set", "turbulent.seed=3"]) == 2
    err = capsys.readouterr().err
    assert err == "error: --set turbulent.seed=3: this builds poiseuille; write seed=3 or poiseuille.seed=3\n"


def test_a_calibration_file_renders_its_own_entry(built, tmp_path, capsys):
    path = tmp_path / "shifted.csv"
    FIMicGeometry.default().to_csv(path)
    table = pd.read_csv(path)
    table["a_x"] *= 1.02  # tilts 2 % steeper
    table.to_csv(path, index=False, float_format="%.17g")
    assert _build(tmp_path / "data", "--calibration", str(path)) == 0
    (entry,) = (tmp_path / "data").iterdir()
    assert entry.name != built.name and entry == dataset_store.dataset_path(
        "poiseuille", root=tmp_path / "data", overrides=SMALL_OVERRIDES, calibration=path)
    meta = json.loads((entry / "meta.json").read_text())
    assert meta["calibration_hash"] == file_hash(path) and meta["calibration_file"] == str(path.resolve())
    assert loading.load_problem(entry).geometry.views == FIMicGeometry.from_csv(path).views
    assert (entry / "views_t0.tif").read_bytes() != (built / "views_t0.tif").read_bytes()
    assert f"--calibration {path.resolve()}" in entries.rebuild_command(entry)
    table.loc[table["view"] == 7, "b_y"] = -400.0
    table.to_csv(path, index=False)
    capsys.readouterr()
    assert _build(tmp_path / "other", "--calibration", str(path)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "view 7: lens centre" in err and _entries(tmp_path / "other") == []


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
    t1 = default_registry().get("datasets", "turbulent").make_params("paper", small).times_convective[1]
    assert meta["times_s"][1] == pytest.approx(t1 * unit) and meta["flow"]["kind"] == "synthetic channel"
    problem, truth = loading.load_case(path, binning=4)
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
    problem, case_truth = loading.load_case(path, views=(10,), binning=8)
    grid, truth = problem.eval_grid, case_truth.volumes
    params = default_registry().get("datasets", "turbulent").make_params("paper", overrides)
    beamlets = params.beamlet_array()
    points = grid.points_um() - np.array([u0 * problem.times_s[1], 0.0, 0.0])
    np.testing.assert_allclose(truth[1], beamlets.intensity(points), atol=1e-6)
    key = dataset_store.cache_key("turbulent", params)
    np.savez(cutout, x=x, y=x, z=z, u=np.full(shape, 2 * u0), v=np.zeros(shape), w=np.zeros(shape))
    assert dataset_store.cache_key("turbulent", params) != key  # an edited cutout is a new entry
