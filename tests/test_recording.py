"""Importing real recordings: a lab-preset dataset stripped of its truth runs end to end; bad input is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from bench.store import datasets as dataset_store
from bench.store import loading
from bench.store import entries
from bench.core.errors import DatasetError, ParameterError
from bench.store.recording import KIND, import_recording
from bench.core.registry import default_registry


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    return dataset_store.ensure_dataset("poiseuille", root=root, overrides={"grid": 16, "preset": "lab"},
                                        progress=False)


def _import(lab: Path, root: Path, **kwargs) -> Path:
    frames = [lab / "sensor_t0.tif", lab / "sensor_t1.tif"]
    options = {"dt_s": 0.1, "reference": lab / "reference_views.tif", "contrast": "bleached",
               "dark_offset_counts": 100.0, "grid": 16, **kwargs}
    return import_recording("labrec", frames, lab / "calibration.csv", root=root, **options)


def test_a_recording_without_truth_loads_and_reconstructs(lab, tmp_path):
    entry = _import(lab, tmp_path)
    meta = json.loads((entry / "meta.json").read_text())
    assert meta["kind"] == KIND and not any(name.startswith("gt_") for name in meta["files"])
    assert meta["times_s"] == [0.0, 0.1] and meta["psf"]["model"] == "fimic-gaussian"
    assert entries.check_entry(entry) is None
    recorded = loading.load_problem(entry, binning=4)
    synthetic = loading.load_problem(lab, binning=4)
    assert recorded.images.shape == synthetic.images.shape == (2, 19, 113, 113)
    # The same preprocessing: the recording's relative dips are the dataset's tags over its µm scale.
    scale = json.loads((lab / "meta.json").read_text())["bleached_scale_um"]
    np.testing.assert_allclose(recorded.images * scale, synthetic.images, rtol=1e-5, atol=1e-3)
    sart = default_registry().get("methods", "sart")
    result = sart(sart.make_params("quick", {"iterations": 2})).reconstruct(recorded)
    assert result.volumes.shape == (2, 16, 16, 16) and np.isfinite(result.volumes).all()
    assert _import(lab, tmp_path) == entry  # the same inputs reuse the entry


def test_ei_stacks_import_like_sensor_frames(lab, tmp_path):
    stacks = [lab / "views_t0.tif", lab / "views_t1.tif"]
    entry = import_recording("stacks", stacks, lab / "calibration.csv", root=tmp_path, times_s=[0.0, 0.1],
                             contrast="bleached", dark_offset_counts=100.0, grid=16)
    np.testing.assert_array_equal(tifffile.imread(entry / "views_t1.tif"), tifffile.imread(lab / "views_t1.tif"))
    assert loading.load_problem(entry, binning=4).images.max() > 0  # background fitted per view


def _nothing_written(root: Path) -> bool:
    return not root.exists() or not any(root.iterdir())


@pytest.mark.parametrize("bad, error, words", [
    ({"dt_s": None}, ParameterError, "--dt"),
    ({"dt_s": -0.1}, ParameterError, "--dt"),
    ({"times_s": [0.0, 0.2]}, ParameterError, "not 0.1 s apart"),
    ({"times_s": [0.0]}, ParameterError, "one time per frame"),
    ({"contrast": "dark"}, ParameterError, "bright or bleached"),
    ({"background": "fit"}, ParameterError, "--reference"),
    ({"dark_offset_counts": float("nan")}, ParameterError, "dark offset"),
])
def test_inconsistent_settings_are_one_clear_error_and_write_nothing(lab, tmp_path, bad, error, words):
    root = tmp_path / "data"
    with pytest.raises(error, match=words) as info:
        _import(lab, root, **bad)
    assert "\n" not in str(info.value) and _nothing_written(root)


def test_frames_of_another_sensor_or_a_broken_calibration_are_refused(lab, tmp_path):
    root = tmp_path / "data"
    small = tmp_path / "small.tif"
    tifffile.imwrite(small, np.zeros((100, 120), dtype=np.uint16))
    with pytest.raises(DatasetError, match="2400 × 2048"):
        import_recording("x", [small], lab / "calibration.csv", root=root)
    floats = tmp_path / "floats.tif"
    tifffile.imwrite(floats, np.zeros((2048, 2400), dtype=np.float32))
    with pytest.raises(DatasetError, match="counts"):
        import_recording("x", [floats], lab / "calibration.csv", root=root)
    broken = tmp_path / "broken.csv"
    broken.write_text((lab / "calibration.csv").read_text().replace("True", "maybe", 1))
    with pytest.raises(DatasetError, match="fix the calibration"):
        import_recording("x", [lab / "sensor_t0.tif"], broken, root=root)
    assert _nothing_written(root)


@pytest.fixture(scope="module")
def lab32(tmp_path_factory) -> tuple[Path, Path]:
    """A lab-preset Poiseuille entry on a 32³ grid and the folder its truth-stripped import is in."""
    root = tmp_path_factory.mktemp("data32")
    entry = dataset_store.ensure_dataset("poiseuille", root=root, overrides={"grid": 32, "preset": "lab"},
                                         progress=False)
    imports = tmp_path_factory.mktemp("imports")
    import_recording("labrec", [entry / "sensor_t0.tif", entry / "sensor_t1.tif"], entry / "calibration.csv",
                     root=imports, dt_s=0.1, reference=entry / "reference_views.tif", contrast="bleached",
                     dark_offset_counts=100.0, grid=32)
    return entry, imports


def test_bench_run_takes_an_imported_recording_and_compares_the_methods_without_truth(lab32, tmp_path):
    from bench.scoring.agreement import AGREEMENT_FILE, VELOCITY_FILE
    from bench.run.plan import make_plan
    from bench.run.runner import run

    synthetic, imports = lab32
    plan = make_plan(default_registry(), methods="rld,zsmear", datasets="labrec", data_root=imports,
                     assignments=["rld.iterations=10"])
    outcome = run(plan, out=tmp_path / "results", data_root=imports, progress=False)
    assert not outcome.failed and set(outcome.table["dataset"]) == {"labrec"}
    assert "mask_nrmse" not in outcome.table and "ssim" not in outcome.table  # nothing to score against
    agreement = pd.read_csv(outcome.run_dir / AGREEMENT_FILE)
    assert set(zip(agreement["method"], agreement["reference"])) == {("rld", "zsmear"), ("zsmear", "rld")}
    assert agreement["ssim"].between(-1, 1).all() and (agreement["nrmse"] > 0).all()
    # RLD's recovered velocity follows the parabola the stripped truth had; the z-smear's cannot (one u for all z).
    velocity = pd.read_csv(outcome.run_dir / VELOCITY_FILE)
    truth = loading.load_truth(synthetic)

    def error_pct(method: str) -> float:
        rows = velocity[(velocity["method"] == method) & velocity["valid"]]
        points = rows[["z_um"]].assign(x=0.0, y=0.0)[["x", "y", "z_um"]].to_numpy()
        exact = truth.displacement_um(points, 0, 1)[:, 0] / 0.1
        return float(100 * np.sqrt(np.mean((rows["u_um_s"].to_numpy() - exact) ** 2)) / np.abs(exact).max())

    assert error_pct("rld") < 12.0 < error_pct("zsmear")
    assert agreement.loc[agreement["method"] == "zsmear", "velocity_diff_pct"].dropna().iloc[0] > 10.0


def test_an_unknown_dataset_names_the_imported_recordings(lab32):
    from bench.core.errors import BenchError
    from bench.run.plan import make_plan

    with pytest.raises(BenchError, match="recordings imported in .*: labrec"):
        make_plan(default_registry(), methods="rld", datasets="labrc", data_root=lab32[1])
    with pytest.raises(ParameterError, match="name of a synthetic dataset"):
        import_recording("poiseuille", [lab32[0] / "sensor_t0.tif"], lab32[0] / "calibration.csv", root=lab32[1])
