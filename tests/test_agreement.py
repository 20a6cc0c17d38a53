"""Agreement between methods: identical volumes agree exactly, a shifted beamlet does not, velocities compare."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bench.scoring.agreement import TRUTH, agreement_tables, default_reference, write_agreement
from bench.core.problem import EvalGrid
from bench.store.results import ResultStore

GRID = EvalGrid((16, 24, 24), ((-768.0, 768.0), (-768.0, 768.0), (-900.0, 900.0)))


def _beamlet(x_vox: float) -> np.ndarray:
    z, y, x = np.mgrid[0:16, 0:24, 0:24]
    return np.exp(-((x - x_vox) ** 2 + (y - 12) ** 2) / 4.0).astype(np.float32)


def _store(tmp_path, volumes: dict[str, np.ndarray], truth: np.ndarray | None) -> tuple[ResultStore, pd.DataFrame]:
    store = ResultStore.open(tmp_path / "run", inputs={})
    rows = []
    for method, stack in volumes.items():
        key = f"{method}-case"
        store.write_artifacts(key, volumes=stack, truth=truth, grid=GRID, times_s=np.array([0.0, 0.1]))
        rows += [{"job_key": key, "method": method, "dataset": "case", "instant": i, "status": "ok"} for i in (0, 1)]
    return store, pd.DataFrame(rows)


def test_identical_volumes_agree_exactly_and_a_shifted_one_does_not(tmp_path):
    a = np.stack([_beamlet(10), _beamlet(11)])
    store, table = _store(tmp_path, {"rld": a, "sart": a * 3.0, "zsmear": np.stack([_beamlet(14)] * 2)}, a)
    agreement, _ = agreement_tables(store.run_dir, table)
    pairs = agreement.set_index(["instant", "method", "reference"])
    assert pairs.loc[(0, "sart", "rld"), "ssim"] == pytest.approx(1.0, abs=1e-3)  # a gain does not matter
    assert pairs.loc[(0, "sart", "rld"), "nrmse"] == pytest.approx(0.0, abs=1e-3)
    assert pairs.loc[(0, "zsmear", "rld"), "ssim"] < 0.5 < pairs.loc[(0, "rld", TRUTH), "ssim"]
    assert not (agreement["method"] == TRUTH).any()  # the truth is a reference, never compared itself
    assert set(agreement["reference"]) == {"rld", "sart", "zsmear", TRUTH}


def test_velocity_difference_matches_beamlets_by_position(tmp_path):
    a = np.stack([_beamlet(10), _beamlet(11)])
    store, table = _store(tmp_path, {"rld": a, "sart": a}, None)
    z = GRID.axis_um("z")
    for method, u in (("rld", 400.0), ("sart", 440.0)):
        speeds = pd.DataFrame({"beamlet": 0, "x0_um": -100.0, "y0_um": 0.0, "z_um": z, "u_um_s": u, "v_um_s": 0.0,
                               "valid": True, "has_beamlet": True, "pair": 0})
        speeds.to_parquet(store.artifact_dir(f"{method}-case") / "recovered_velocity.parquet", index=False)
    agreement_path, velocity_path = write_agreement(store.run_dir, table)
    agreement = pd.read_csv(agreement_path).set_index(["instant", "method", "reference"])
    assert agreement.loc[(0, "sart", "rld"), "velocity_diff_pct"] == pytest.approx(10.0)
    assert np.isnan(agreement.loc[(1, "sart", "rld"), "velocity_diff_pct"])  # no pair starts at the last instant
    assert set(pd.read_csv(velocity_path)["method"]) == {"rld", "sart"}
    assert default_reference(["sart", "rld"]) == "rld" and default_reference(["sart"]) == "sart"
