"""Repetitions (``--repeat N``): redrawn seeds, the median with its bootstrap interval, P(improvement), ties."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from bench import cli
from bench.core import registry as plugin_registry
from bench.core.columns import Column
from bench.core.errors import BenchError
from bench.report.leaderboard import TIE_MARK, build, leaderboard_text
from bench.report.summary import SUMMARY_COLUMNS, SUMMARY_FILE
from bench.run import repetition
from bench.run.plan import make_plan
from bench.scoring.intervals import (CONFIDENCE, MEANINGFUL, Interval, median_interval,
                                     probability_of_improvement, tied)
from bench.store import datasets as dataset_store
from bench.store import loading
from bench.store.recording import import_recording
from test_runner import FakeStore, plugins  # noqa: F401  (fixture: the test plug-ins)

NRMSE = Column("mask_nrmse", "NRMSE in beamlets", "", "lower", headline=True, short="mask NRMSE")
SSIM = Column("mask_ssim", "SSIM in beamlets", "", "higher", headline=True, short="mask SSIM")


# ------------------------------------------------------------------ the statistics
def test_the_interval_is_scipys_percentile_bootstrap_of_the_median():
    sample = np.array([1.2, 1.9, 1.4, 2.6, 1.7, 2.2, 1.5])
    interval = median_interval(sample)
    expected = stats.bootstrap((sample,), np.median, confidence_level=CONFIDENCE, method="percentile",
                               rng=np.random.default_rng(0)).confidence_interval
    assert interval.median == 1.7 and interval.n == 7
    assert interval.low == pytest.approx(expected.low) and interval.high == pytest.approx(expected.high)
    assert sample.min() <= interval.low < interval.median < interval.high <= sample.max()


def test_degenerate_and_short_samples_give_no_warning_and_no_nan_crash():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = median_interval([2.0, 2.0, 2.0])
        two = median_interval([1.0, 3.0])
        none = median_interval([float("nan"), float("nan")])
        with_nan = median_interval([1.0, float("nan"), 2.0, 3.0])
    assert (same.median, same.low, same.high, same.n) == (2.0, 2.0, 2.0, 3)
    assert two.median == 2.0 and not two.known and two.n == 2  # below 3 repetitions: no interval
    assert none.n == 0 and np.isnan(none.median)
    assert with_nan.n == 3 and with_nan.known and with_nan.median == 2.0


def test_probability_of_improvement_on_hand_computed_cases():
    assert probability_of_improvement([1, 2, 3], [4, 5, 6], "lower") == 1.0
    assert probability_of_improvement([1, 2, 3], [4, 5, 6], "higher") == 0.0
    assert probability_of_improvement([2, 2, 2], [2, 2, 2], "lower") == 0.5  # ties count one half
    # 1 < 2, 1 < 4, 3 > 2, 3 < 4: three of four pairs
    assert probability_of_improvement([1, 3], [2, 4], "lower") == 0.75
    # 1 < 2, 1 < 3, 2 = 2 (½), 2 < 3: 3.5 of four pairs
    assert probability_of_improvement([1, 2], [2, 3], "lower") == 0.875
    assert np.isnan(probability_of_improvement([1.0], [float("nan")], "lower"))


def test_a_rank_is_a_tie_unless_meaningful_and_apart():
    best, apart, overlapping = Interval(1.0, 0.9, 1.1, 3), Interval(2.0, 1.9, 2.1, 3), Interval(1.2, 1.05, 1.3, 3)
    assert not tied(best, apart, 1.0)
    assert tied(best, overlapping, 1.0)  # P says better, but the intervals share values
    assert tied(best, apart, MEANINGFUL - 0.01)
    assert not tied(best, apart, MEANINGFUL)
    assert tied(best, apart, float("nan"))


# ------------------------------------------------------------------ the leaderboard and its summary
def _table(values: dict[str, list[float]], column: Column = NRMSE) -> pd.DataFrame:
    rows = [{"dataset": "d", "method": method, "job_key": f"{method}{r}", "instant": i, "status": "ok",
             "error": "", "baseline": method == "zsmear", "repeat": r, column.name: value, "metric_warnings": ""}
            for method, series in values.items() for r, value in enumerate(series) for i in (0, 1)]
    return pd.DataFrame(rows)


def test_the_summary_ranks_by_median_and_ties_what_is_not_significant():
    table = _table({"rld": [1.0, 1.1, 1.2], "sart": [1.15, 1.3, 1.05], "mart": [2.0, 2.1, 2.2],
                    "zsmear": [3.0, 3.0, 3.0]})
    summary = build(table, (NRMSE,)).summary.set_index("method")
    assert list(summary.columns) == [c for c in SUMMARY_COLUMNS if c != "method"]
    assert summary.loc["rld", "rank"] == 1 and summary.loc["sart", "rank"] == 2 and summary.loc["mart", "rank"] == 3
    assert summary.loc["rld", "median"] == 1.1 and summary.loc["sart", "median"] == 1.15
    assert summary.loc["sart", "p_best"] == pytest.approx(probability_of_improvement([1.0, 1.1, 1.2],
                                                                                     [1.15, 1.3, 1.05], "lower"))
    assert summary.loc["sart", "tie"] and not summary.loc["mart", "tie"]
    assert summary.loc["mart", "p_best"] == 1.0
    assert summary.loc["zsmear", "low"] == summary.loc["zsmear", "high"] == 3.0  # degenerate: [v, v]
    assert np.isnan(summary.loc["zsmear", "rank"])  # a baseline is the floor, never ranked

    text = leaderboard_text(table, (NRMSE,))
    lines = {line.split()[0]: line for line in text.splitlines() if line.startswith("  ") and line.split()}
    assert "1.1 [1,1.2]*" in lines["rld"] and lines["sart"].rstrip().endswith(TIE_MARK)
    assert not lines["mart"].rstrip().endswith(TIE_MARK)
    assert "d: P(best beats second): mask NRMSE rld>sart 0.67" in text
    assert max(len(line) for line in text.splitlines()) <= 100


def test_a_single_repetition_reads_as_before():
    table = _table({"rld": [1.0], "sart": [2.0]}).drop(columns="repeat")
    text = leaderboard_text(table, (NRMSE,))
    assert "[" not in text.split("* best")[0] and "repetitions" not in text
    assert build(table, (NRMSE,)).summary is None  # nothing to summarise: no summary.csv either


# ------------------------------------------------------------------ planning
def test_repetition_zero_is_the_plain_run_and_the_others_redraw_every_seed():
    registry = plugin_registry.default_registry()
    options = {"methods": "sart,hash,zsmear", "datasets": "poiseuille,turbulent", "imaging": "lab"}
    plain = make_plan(registry, **options)
    once, thrice = (make_plan(registry, **options, repeat=n) for n in (1, 3))
    assert plain.run_id == once.run_id != thrice.run_id
    jobs = thrice.jobs()
    assert [j.key for j in plain.jobs()] == [j.key for j in jobs if j.repeat == 0]
    assert [j.repeat for j in jobs] == [0] * 6 + [1] * 6 + [2] * 6 and len({j.key for j in jobs}) == 18
    second = {(j.method.name, j.dataset.name): j for j in jobs if j.repeat == 2}
    sart = second["sart", "turbulent"]
    assert sart.dataset.params.seed == 2 * repetition.SEED_STRIDE
    assert sart.dataset.params.calibration_seed == 2 * repetition.SEED_STRIDE
    assert sart.dataset.params.flow_seed == plain.datasets[1].params.flow_seed  # the flow is the case, kept
    assert sart.method.params.holdout_seed == 2 * repetition.SEED_STRIDE
    assert second["hash", "poiseuille"].method.params.seed == 2 * repetition.SEED_STRIDE
    assert sart.seeds == "turbulent.seed=2000 turbulent.calibration_seed=2000 sart.holdout_seed=2000"
    # a worker re-creates a repetition's job from its --set lines alone
    from bench.run.jobs import Pending
    lines = Pending(thrice, sart).assignments()
    again = make_plan(registry, methods="sart", datasets="turbulent", assignments=list(lines))
    assert again.jobs()[0].key == sart.key


@pytest.mark.parametrize("value", ["0", "-2"])
def test_a_repeat_below_one_is_one_error_line(value, capsys):
    assert cli.main(["run", "--methods", "zsmear", "--datasets", "poiseuille", "--repeat", value,
                     "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: --repeat must be a whole number ≥ 1 of repetitions (1: a single run), not {value}"]


def test_a_study_takes_a_repeat_key(tmp_path):
    from bench.run.study import StudyError, load_study
    from bench.run.sweep import plan_sweep

    path = tmp_path / "s.toml"
    path.write_text('methods = ["zsmear"]\ndatasets = ["poiseuille"]\nmetric = "mask_nrmse"\nrepeat = 2\n'
                    '[grid]\n"problem.binning" = [4, 8]\n')
    planned = plan_sweep(load_study(path), profile="quick", device="cpu",
                         registry=plugin_registry.default_registry())
    assert [(p.labels["problem.binning"], p.job.repeat) for p in planned] == [(4, 0), (4, 1), (8, 0), (8, 1)]
    path.write_text(path.read_text().replace("repeat = 2", "repeat = 0"))
    with pytest.raises(StudyError, match="repeat = 0 must be a whole number ≥ 1"):
        load_study(path)


# ------------------------------------------------------------------ a run with repetitions
class SeededStore(FakeStore):
    """The fake store of test_runner, one entry per dataset seed, whose volumes depend on the seed."""

    def ensure_dataset(self, name, *, root, overrides, profile, progress, calibration=None):
        super().ensure_dataset(name, root=root, overrides=overrides, profile=profile, progress=progress)
        path = Path(root) / f"{name}-{overrides.get('seed', 'base')}"
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load_case(self, path, *, views, binning):
        problem, truth = super().load_case(path, views=views, binning=binning)
        seed = path.name.rpartition("-")[2]
        noise = np.random.default_rng(0 if seed == "base" else int(seed)).standard_normal(truth.volumes.shape)
        problem.meta["volumes"] = (truth.volumes + 0.05 * noise).astype(np.float32)
        return problem, truth


def test_run_repeat_3_stores_interval_columns_and_prints_them(plugins, monkeypatch, tmp_path, capsys):
    store = SeededStore()
    monkeypatch.setattr(dataset_store, "ensure_dataset", store.ensure_dataset)
    monkeypatch.setattr(loading, "load_case", store.load_case)
    monkeypatch.setattr(plugin_registry, "default_registry", lambda: plugins)
    assert cli.main(["run", "--out", str(tmp_path / "results"), "--data", str(tmp_path / "data"), "--quiet",
                     "--datasets", "tiny_b", "--methods", "exact,noisy", "--repeat", "3"]) == 0
    out = capsys.readouterr().out
    assert "3 job(s) computed" not in out and "6 job(s) computed" in out
    run_dir = next(p for p in (tmp_path / "results").iterdir() if (p / "run.json").exists())
    results = pd.read_parquet(run_dir / "results.parquet")
    assert sorted(set(zip(results["method"], results["repeat"]))) == [(m, r) for m in ("exact", "noisy")
                                                                      for r in range(3)]
    assert set(results.loc[results["repeat"] == 1, "seeds"]) == {"tiny_b.seed=1000"}
    at_t1 = results[results["instant"] == 1]
    assert at_t1.groupby("method")["mask_nrmse"].nunique().eq(3).all()  # each repetition its own images
    summary = pd.read_csv(run_dir / SUMMARY_FILE)
    nrmse = summary[(summary["column"] == "mask_nrmse")].set_index("method")
    assert (nrmse["n"] == 3).all() and (nrmse["low"] <= nrmse["median"]).all()
    assert (nrmse["median"] <= nrmse["high"]).all() and (nrmse["low"] < nrmse["high"]).all()
    exact = nrmse.loc["exact"]
    assert f"{exact['median']:.4g} [" in out and "median of up to 3 repetitions" in out
    assert json.loads((run_dir / "run.json").read_text())["inputs"]["repeat"] == 3


def test_a_recording_cannot_be_repeated(tmp_path, capsys):
    entry = dataset_store.ensure_dataset("poiseuille", root=tmp_path / "data", overrides={"grid": 16,
                                                                                          "preset": "lab"},
                                         progress=False)
    imports = tmp_path / "imports"
    import_recording("labrec", [entry / "sensor_t0.tif", entry / "sensor_t1.tif"], entry / "calibration.csv",
                     root=imports, dt_s=0.1, reference=entry / "reference_views.tif", contrast="bleached",
                     dark_offset_counts=100.0, grid=16)
    with pytest.raises(BenchError, match="dataset labrec has no seed to redraw"):
        make_plan(plugin_registry.default_registry(), methods="zsmear", datasets="labrec", data_root=imports,
                  repeat=2)
    assert make_plan(plugin_registry.default_registry(), methods="zsmear", datasets="labrec", data_root=imports,
                     repeat=1).jobs()
    assert cli.main(["run", "--methods", "zsmear", "--datasets", "labrec", "--data", str(imports), "--repeat", "3",
                     "--out", str(tmp_path / "results"), "--quiet"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.slow  # three dataset builds and numba's warm-up: 110 s at a load of 8 on 2 cores
def test_real_repetitions_build_their_own_entries_and_redraw_the_noise(tmp_path, capsys):
    """zsmear and constant on a 16³ lab Poiseuille, 3 repetitions: three entries, repetition 0 the plain one."""
    common = ["run", "--profile", "quick", "--datasets", "poiseuille", "--methods", "zsmear,constant",
              "--set", "poiseuille.grid=16", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "results"),
              "--quiet"]
    assert cli.main([*common, "--repeat", "3"]) == 0
    out = capsys.readouterr().out
    entries = sorted(p.name for p in (tmp_path / "data").iterdir() if p.name.startswith("poiseuille-"))
    assert len(entries) == 3
    assert cli.main(common) == 0 and "0 job(s) computed, 2 reused" in capsys.readouterr().out
    plain = next(p.parent for p in (tmp_path / "results").glob("*/run.json")
                 if "repeat" not in json.loads(p.read_text())["inputs"])
    assert not (plain / SUMMARY_FILE).exists()
    assert sorted(p.name for p in (tmp_path / "data").iterdir() if p.name.startswith("poiseuille-")) == entries
    run_dir = next(p.parent for p in (tmp_path / "results").glob("*/run.json")
                   if json.loads(p.read_text())["inputs"].get("repeat") == 3)
    results = pd.read_parquet(run_dir / "results.parquet")
    zsmear = results[(results["method"] == "zsmear") & (results["instant"] == 1)].set_index("repeat")
    assert zsmear["mask_nrmse"].nunique() == 3  # the camera noise and the calibration error were redrawn
    summary = pd.read_csv(run_dir / SUMMARY_FILE).set_index(["method", "column"])
    row = summary.loc[("zsmear", "mask_nrmse")]
    assert row["n"] == 3 and row["low"] < row["median"] < row["high"]
    assert f"{row['median']:.4g} [" in out


def _job(method: str, budget: float, value: float, baseline: bool = False):
    import types

    return types.SimpleNamespace(method=method, ok=True, baseline=baseline, labels={"time_budget_s": budget},
                                 value=lambda name, instant, v=value: v)


def test_the_study_verdict_names_the_best_real_method_per_swept_value_with_its_interval():
    from bench.report.study_section import StudySection

    column = Column("velocity_rms_pct", "velocity RMS error", "% u_max", "lower", "pair", digits=".3g")
    jobs = [_job("sart", 10.0, v) for v in (2.0, 2.1, 2.2)] + [_job("hash", 10.0, v) for v in (8.0, 8.5, 9.0)]
    jobs += [_job("sart", 30.0, v) for v in (2.0, 2.1, 2.9)] + [_job("hash", 30.0, v) for v in (1.9, 2.5, 3.0)]
    jobs += [_job("zsmear", b, 0.1, baseline=True) for b in (10.0, 30.0)]  # a baseline is never the verdict
    text = StudySection._verdict(jobs, {"rows": "time_budget_s"}, column, 1)
    first, second = text.split("<li>")[1:]
    assert first.startswith("time_budget_s = 10.0: sart beats hash (P = 1.00), with velocity RMS error 2.1 [2, 2.2]")
    assert second.startswith("time_budget_s = 30.0: sart and hash tie")
    assert "zsmear" not in text
