"""Studies and sweeps: parsing, bad study files, local and Ray executors, resume."""

from __future__ import annotations

import argparse
import json
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from bench import cli
from bench.run import jobs, sweep
from bench.run.study import StudyError, load_study

ROOT = Path(__file__).resolve().parent.parent

TINY = """
title = "tiny 2 x 2"
methods = ["sart"]
datasets = ["poiseuille"]
metric = "ssim"
instant = 1
rows = "sart.iterations"
columns = "sart.relaxation"

[fixed]
"poiseuille.grid" = 24
"poiseuille.max_points" = 10000
"problem.binning" = 8
views = "9,10,11,14,15"

[grid]
"sart.iterations" = [1, 2]
"sart.relaxation" = [0.5, 1.0]
"""


def _study(tmp_path: Path, text: str = TINY) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _args(study: Path, tmp_path: Path, **kw) -> argparse.Namespace:
    base = dict(study=study, profile="quick", executor="local", workers=1, address=None, cpus_per_job=1.0,
                device="cpu", out=tmp_path / "results", data=tmp_path / "data", quiet=True, report=False,
                calibration=None, imaging="ideal")
    return argparse.Namespace(**{**base, **kw})


def _rows(tmp_path: Path) -> pd.DataFrame:
    (run,) = [p for p in (tmp_path / "results").iterdir() if (p / "run.json").is_file()]
    table = pd.read_parquet(run / "results.parquet")
    return table.sort_values(["study_labels", "instant"]).reset_index(drop=True)


def test_every_shipped_study_expands():
    for path in sorted((ROOT / "studies").glob("*.toml")):
        study = load_study(path)
        assert study.points(), path


def test_views_study_matches_table_4_2():
    study = load_study(ROOT / "studies" / "views.toml")
    counts = [len(p.views) if p.views else 19 for p in study.points()]
    assert counts == [1, 3, 5, 7, 9, 11, 16, 19]


def test_one_at_a_time_varies_a_single_key():
    study = load_study(ROOT / "studies" / "encoding_one_at_a_time.toml")
    points = study.points()
    assert all(len(p.labels) == 1 for p in points)
    assert len(points) == sum(len(v) for v in study.grid.values())
    assert all(p.overrides["hash.levels"] == 16 for p in points if "hash.levels" not in p.labels)


def test_a_profile_replaces_the_values_of_its_keys():
    study = load_study(ROOT / "studies" / "verdict.toml")
    quick, paper = study.for_profile("quick"), study.for_profile("paper")
    assert quick.grid["time_budget_s"] == [10.0, 30.0] and paper.grid["time_budget_s"] == [60.0, 300.0]
    assert quick.fixed["hash.rays"] == 768 and paper.fixed["hash.rays"] == 1024
    assert "poiseuille.photons_peak" not in quick.grid and paper.grid["poiseuille.photons_peak"] == [100.0]


def test_a_shared_budget_reaches_every_method_that_declares_it(tmp_path):
    from bench.core import registry

    path = _study(tmp_path, """
        methods = ["sart", "hash", "zsmear"]
        datasets = ["poiseuille"]
        [grid]
        time_budget_s = [60, 300]
        """)
    planned = sweep.plan_sweep(load_study(path), profile="quick", device="cpu", registry=registry.default_registry())
    budgets = {(p.job.method.name, p.labels["time_budget_s"]): p.job.method.params for p in planned}
    assert budgets[("sart", 300)].time_budget_s == 300 and budgets[("hash", 60)].time_budget_s == 60
    zsmear = [p.job.key for p in planned if p.job.method.name == "zsmear"]
    assert len(zsmear) == 2 and len(set(zsmear)) == 1  # a baseline has no budget: one job for both points


def test_seeds_go_to_the_operating_point_and_one_to_each_varied_point(tmp_path):
    from bench.core import registry

    path = _study(tmp_path, """
        methods = ["sart"]
        datasets = ["poiseuille"]
        mode = "one_at_a_time"
        repeat = 3
        repeat_varied = 1
        [fixed]
        time_budget_s = 60
        "poiseuille.preset" = "lab"
        [grid]
        time_budget_s = [60, 300]
        "poiseuille.photons_peak" = [100.0]
        """)
    planned = sweep.plan_sweep(load_study(path), profile="quick", device="cpu", registry=registry.default_registry())
    runs = {}
    for p in planned:
        runs.setdefault(json.dumps(p.labels, sort_keys=True), []).append(p.job.repeat)
    assert runs == {'{"time_budget_s": 60}': [0, 1, 2], '{"time_budget_s": 300}': [0],
                    '{"poiseuille.photons_peak": 100.0}': [0]}
    assert load_study(path).for_profile("quick").repeat_varied == 1


def test_a_profile_stops_sweeping_a_key_with_an_empty_list(tmp_path):
    quick = load_study(ROOT / "studies" / "verdict.toml").for_profile("quick")
    assert "poiseuille.photons_peak" not in quick.grid and quick.grid["poiseuille.preset"] == ["low_light"]
    path = _study(tmp_path, TINY + "\n[profiles.quick.grid]\n'sart.relaxation' = []\n")
    with pytest.raises(StudyError, match="removes columns = 'sart.relaxation'"):
        load_study(path)


@pytest.mark.parametrize(
    "text, message",
    [
        ("methods=['sart']\ndatasets=['poiseuille']\ncolour='red'\n[grid]\n'sart.iterations'=[1]", "unknown key"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]", "empty"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]\n'sart.iterations'=[]", "empty"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]\nviews=['9,10,42']", "do not exist"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]\niterations=[1]", "<plugin>.<param>"),
        ("methods=['sart'\n", "not valid TOML"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]\n'sart.iterations'=[1]\n[profiles.quick.grid]\n"
         "'sart.relaxation'=[1.0]", "adds no keys"),
        ("methods=['sart']\ndatasets=['poiseuille']\n[grid]\n'sart.iterations'=[1]\n[profiles.quick]\nrepeat=0",
         "repeat = 0"),
        ("methods=['sart']\ndatasets=['poiseuille']\nrepeat_varied=1.5\n[grid]\n'sart.iterations'=[1]",
         "repeat_varied = 1.5"),
    ],
)
def test_bad_study_files(tmp_path, text, message, capsys):
    path = _study(tmp_path, text)
    with pytest.raises(StudyError, match=message):
        load_study(path).points()
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "r"), "--data", str(tmp_path / "d")]) == 2
    assert message.split()[0] in capsys.readouterr().err


STUDY_MISTAKES = [
    ("sart.iterations", "srt.iterations",  # in [grid] and rows
     "key 'srt.iterations': no plug-in named 'srt'; this study's keys start with one of background, beamlet_mask, "),
    ("sart.iterations", "mart.iterations",
     "key 'mart.iterations': method 'mart' is not in this study (methods: sart; datasets: poiseuille)"),
    ('rows = "sart.iterations"', 'rows = "sart.iters"',
     "rows = 'sart.iters' is not a key of [grid]; choose one of 'sart.iterations', 'sart.relaxation'"),
    ('columns = "sart.relaxation"', 'columns = "poiseuille.seed"', "columns = 'poiseuille.seed' is not a key"),
    ('columns = "sart.relaxation"', 'columns = "sart.iterations"', "rows and columns are both 'sart.iterations'"),
    ("instant = 1", "instant = 5", "instant = 5, but dataset poiseuille has 2 instant(s): choose 0-1"),
    ("instant = 1", "instant = -1", "instant = -1 must be an instant number"),
    ('metric = "ssim"', 'metric = "ssimm"', "metric 'ssimm' is not a result column; choose one of "),
    ('views = "9,10,11,14,15"', 'views = "9,9,10"', "view list '9,9,10' names view(s) [9] more than once"),
    ('views = "9,10,11,14,15"', 'views = "0,25"', "names views [0, 25] that do not exist; views are 1-19"),
    ('methods = ["sart"]', 'methods = "sart"', "'methods' must be a non-empty list of names"),
    ('"poiseuille.grid" = 24', '"poiseuille.gird" = 24', "unknown parameter 'gird' of poiseuille"),
]


@pytest.mark.parametrize(("old", "new", "message"), STUDY_MISTAKES)
def test_a_mistake_in_a_study_is_one_line_before_any_job(tmp_path, capsys, monkeypatch, old, new, message):
    assert old in TINY
    path = _study(tmp_path, TINY.replace(old, new))
    monkeypatch.setattr(jobs, "execute_jobs", lambda *a, **k: pytest.fail("a job ran"))
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "r"), "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: study file {path}: ") and message in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists() and not (tmp_path / "d").exists()


def test_study_metrics_and_engine_columns_are_accepted(tmp_path):
    registry = sweep.plugin_registry.default_registry()
    for metric in ("mask_nrmse", "velocity_rms_pct", "wall_s"):
        study = load_study(_study(tmp_path, TINY.replace('metric = "ssim"', f'metric = "{metric}"')))
        assert len(sweep.plan_sweep(study, profile="quick", device="cpu", registry=registry)) == 4


def test_an_unwritable_sweep_out_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert cli.main(["sweep", str(_study(tmp_path)), "--out", str(blocker / "r"), "--data", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "results folder" in err and "a file is in the way; choose another with --out" in err


def test_unknown_parameter_in_study_is_a_usage_error(tmp_path, capsys):
    path = _study(tmp_path, TINY.replace('"sart.relaxation" = [0.5, 1.0]', '"sart.relax" = [0.5]')
                  .replace('columns = "sart.relaxation"', 'columns = "sart.relax"'))
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "r"), "--data", str(tmp_path / "d")]) == 2
    assert "unknown parameter 'relax'" in capsys.readouterr().err


def test_local_sweep_runs_resumes_and_prints_the_table(tmp_path, capsys, monkeypatch):
    path = _study(tmp_path)
    assert sweep.cli_sweep(_args(path, tmp_path))[0] == 0
    out = capsys.readouterr().out
    assert "4 job(s) computed" in out and "tiny 2 x 2" in out
    rows = _rows(tmp_path)
    assert len(rows) == 8 and (rows["status"] == "ok").all()
    labels = {json.dumps(json.loads(t), sort_keys=True) for t in rows["study_labels"]}
    assert len(labels) == 4
    assert set(rows["views"]) == {"9,10,11,14,15"} and set(rows["binning"]) == {8}

    calls = []
    monkeypatch.setattr(jobs, "store_job", lambda *args, **kwargs: calls.append(args))
    assert sweep.cli_sweep(_args(path, tmp_path))[0] == 0
    assert calls == [] and "0 job(s) computed, 0 reused from earlier runs, 4 already stored" in capsys.readouterr().out


@pytest.mark.slow
def test_interrupted_sweep_recomputes_nothing_stored(tmp_path, monkeypatch):
    path = _study(tmp_path)
    real = jobs.store_job
    done = []

    def flaky(cache, plan, job, *args, **kwargs):
        if len(done) == 2:
            raise KeyboardInterrupt
        real(cache, plan, job, *args, **kwargs)
        done.append(job.key)

    monkeypatch.setattr(jobs, "store_job", flaky)
    with pytest.raises(KeyboardInterrupt):
        sweep.cli_sweep(_args(path, tmp_path))
    again = []
    monkeypatch.setattr(jobs, "store_job", lambda cache, plan, job, *a, **k: again.append(job.key) or real(
        cache, plan, job, *a, **k))
    assert sweep.cli_sweep(_args(path, tmp_path))[0] == 0
    assert len(again) == 2 and not set(again) & set(done)


ROW_COLUMNS = ["method", "study_labels", "instant", "ssim", "psnr_db", "nrmse", "iterations", "job_key"]


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory) -> tuple[Path, pd.DataFrame]:
    """The tiny study run locally, one job at a time: its data folder and rows."""
    tmp_path = tmp_path_factory.mktemp("local")
    assert sweep.cli_sweep(_args(_study(tmp_path), tmp_path))[0] == 0
    return tmp_path / "data", _rows(tmp_path)[ROW_COLUMNS]


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["local", "ray"])
def test_a_pool_or_ray_gives_the_same_rows_as_one_process(local_sweep, tmp_path, executor):
    if executor == "ray":
        pytest.importorskip("ray", reason="Ray is an optional extra: pip install '.[ray]'")
    data, local = local_sweep
    assert sweep.cli_sweep(_args(_study(tmp_path), tmp_path, data=data, executor=executor, workers=2))[0] == 0
    pd.testing.assert_frame_equal(local, _rows(tmp_path)[ROW_COLUMNS], check_exact=False, rtol=1e-6)


@pytest.mark.slow
def test_unreachable_ray_address_is_a_clear_error(tmp_path, capsys):
    pytest.importorskip("ray", reason="Ray is an optional extra: pip install '.[ray]'")
    path = _study(tmp_path)
    code = cli.main(["sweep", str(path), "--executor", "ray", "--address", "127.0.0.1:1",
                     "--out", str(tmp_path / "r"), "--data", str(tmp_path / "d"), "--quiet"])
    assert code == 2
    assert "cannot reach a Ray cluster" in capsys.readouterr().err
    parts = list((tmp_path / "r").glob("*/parts/*.parquet"))
    assert parts == []


def test_the_study_table_orders_swept_numbers_numerically(tmp_path):
    path = tmp_path / "photons.toml"
    path.write_text(textwrap.dedent('''
        methods = ["rld"]
        datasets = ["poiseuille"]
        metric = "velocity_rms_pct"
        rows = "poiseuille.photons_peak"
        [grid]
        "poiseuille.photons_peak" = [10.0, 100.0, 1000.0]
    '''))
    finished = [1000.0, 10.0, 100.0]  # the order jobs happened to finish in
    table = pd.DataFrame({"status": "ok", "instant": 0, "method": "rld", "velocity_rms_pct": [1.0, 30.0, 9.0],
                          "wall_s": 1.0,
                          "study_labels": [json.dumps({"poiseuille.photons_peak": p}) for p in finished]})
    result = sweep.study_table(load_study(path), table)
    assert list(result.index) == [10.0, 100.0, 1000.0]
    assert list(result[("velocity_rms_pct", "rld")]) == [30.0, 9.0, 1.0]


def test_a_one_at_a_time_table_names_each_point_by_the_key_it_moves(tmp_path):
    path = tmp_path / "verdict.toml"
    path.write_text(textwrap.dedent('''
        methods = ["rld"]
        datasets = ["poiseuille"]
        metric = "velocity_rms_pct"
        mode = "one_at_a_time"
        rows = "time_budget_s"
        [fixed]
        time_budget_s = 10.0
        [grid]
        time_budget_s = [10.0, 30.0]
        "poiseuille.preset" = ["low_light"]
    '''))
    # A baseline's job (no budget) is stored once, with the labels of one budget's point.
    labels = [{"poiseuille.preset": "low_light"}, {"time_budget_s": 30.0}, {"time_budget_s": 10.0},
              {"time_budget_s": 30.0}, {"poiseuille.preset": "low_light"}]
    table = pd.DataFrame({"status": "ok", "instant": 0, "method": ["rld"] * 3 + ["zsmear"] * 2,
                          "baseline": [False] * 3 + [True] * 2, "velocity_rms_pct": [5.0, 2.5, 2.0, 30.0, 31.0],
                          "wall_s": 1.0, "study_labels": [json.dumps(item) for item in labels]})
    result = sweep.study_table(load_study(path), table)
    assert list(result.index) == ["time_budget_s = 10.0", "time_budget_s = 30.0", "poiseuille.preset = low_light"]
    assert list(result[("velocity_rms_pct", "rld")]) == [2.0, 2.5, 5.0]
    assert list(result[("velocity_rms_pct", "zsmear")]) == [30.0, 30.0, 31.0]
