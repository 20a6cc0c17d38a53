"""The HTML report of real run folders: leaderboard, time-quality figure, sections, embedded figures, escaping,
failures and metric warnings, missing truth, a plug-in's declared column, sweeps."""

from __future__ import annotations

import argparse
import ast
import base64
import inspect
import io
import json
import math
import os
import re
import shutil
import subprocess
import textwrap
from pathlib import Path

import matplotlib.image
import numpy as np
from matplotlib.colors import to_hex
import pandas as pd
import pytest

from bench import cli
from bench.report import figures as report_figures
from bench.report import html as kit
from bench.report import page as report
from bench.core import registry as plugin_registry
from bench.simulation.beamlets import BeamletArray
from bench.core.columns import ENGINE_COLUMNS, Column
from bench.core.errors import BenchError
from bench.core.geometry import FIMicGeometry
from bench.core.problem import Beamlet, EvalGrid, Problem
from bench.report.page import cli_report, write_report
from bench.store.reader import find_run, list_runs
from bench.store.results import ResultStore
from bench.run.plan import make_plan
from bench.run.runner import run
from bench.core.truth import Truth

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

HTML_NAME = 'blur<i>&amp;"'  # a method name full of HTML
ERROR = "diverged <img src=x onerror=alert(1)> at iteration 3"
PLUGIN_LABEL = "sparkle peak of the test double"  # the label a plug-in metric declares

METHODS = f"""
import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter

from bench.core.plugins import Method
from bench.core.problem import Reconstruction


def _reconstruct(problem, monitor, final_sigma, error_column):
    \"\"\"Iterates blurred less and less down to ``final_sigma`` voxels, each reported to the monitor, and the
    method's own diagnostic falling by half an iteration.\"\"\"
    truth = problem.meta["volumes"]
    iterates = [gaussian_filter(3.0 * truth, (0, s, s, s)) for s in (final_sigma + 2.0, final_sigma + 1.0, final_sigma)]
    for iteration, volumes in enumerate(iterates):
        if monitor is not None:
            monitor(iteration, volumes)
    iterations = np.arange(len(iterates))
    history = pd.DataFrame({{"instant": np.repeat([0, 1], len(iterates)), "iteration": np.tile(iterations, 2),
                            "wall_s": np.tile(0.01 * (iterations + 1), 2),
                            error_column: np.tile(0.5 ** iterations, 2)}})
    return Reconstruction(iterates[-1].astype(np.float32), history, iterations=len(iterates) - 1)


class Exact(Method):
    name = "exact"
    description = "3 × the ground truth in the end (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        recon = _reconstruct(problem, monitor, 0.0, "residual")
        recon.info.update(best_iteration=2, stopped="held-out pixels", n_parameters=7)
        return recon


class Blur(Method):
    name = {HTML_NAME!r}
    description = "blurred ground truth: worse than the baseline (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        return _reconstruct(problem, monitor, 1.5, "loss")


class Floor(Method):
    name = "floor"
    description = "slightly blurred ground truth, a baseline (test double)"
    baseline = True

    def reconstruct(self, problem, *, progress=None, monitor=None):
        return _reconstruct(problem, monitor, 0.5, "residual")


class Broken(Method):
    name = "broken"
    description = "raises (test double)"

    def reconstruct(self, problem, *, progress=None, monitor=None):
        raise RuntimeError({ERROR!r})
"""

DATASETS = """
from bench.core.plugins import Dataset


class Tiny(Dataset):
    name = "tiny"
    description = "two instants of six beamlets, with ground truth (test double)"


class Blind(Dataset):
    name = "blind"
    description = "the same images without ground truth (test double)"
"""

PLUGIN_METRICS = f"""
from bench.core.columns import Column
from bench.core.plugins import Metric


class Sparkle(Metric):
    name = "sparkle"
    description = "peak of the reconstruction (test double)"
    outputs = (Column("sparkle_peak", {PLUGIN_LABEL!r}, "", "higher", headline=True, digits=".3f"),)

    def compute(self, volume, scoring, instant):
        return {{"sparkle_peak": float(volume.max())}}


class Faulty(Metric):
    name = "faulty"
    description = "raises (test double)"
    outputs = (Column("faulty_value", "faulty value"),)

    def compute(self, volume, scoring, instant):
        raise ZeroDivisionError("the faulty metric divides by zero")
"""

GRID = EvalGrid((16, 32, 32))
BEAMLETS = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))
SHIFT_UM = 40.0


def beamlet_volumes() -> np.ndarray:
    """Two instants of the Gaussian beamlets (FWHM 90 µm); the second shifted by SHIFT_UM along x."""
    points = GRID.points_um()
    array = BeamletArray(BEAMLETS)
    return np.stack([array.intensity(points - (dx, 0.0, 0.0)) for dx in (0.0, SHIFT_UM)]).astype(np.float32)


class FakeStore:
    """``ensure_dataset`` / ``load_case`` without files; ``blind`` has no ground-truth volumes, and the test
    methods find the beamlet volumes in ``problem.meta`` either way."""

    def ensure_dataset(self, name, *, root, overrides, profile, progress):
        path = Path(root) / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load_case(self, path, *, views, binning):
        geometry = FIMicGeometry.default().subset(views).binned(binning)
        images = np.zeros((2, len(geometry.view_numbers), geometry.ei_size_px, geometry.ei_size_px), np.float32)
        volumes = beamlet_volumes()  # what the test methods reconstruct from
        problem = Problem(Path(path).name, geometry, images, np.array([0.0, 0.1]), GRID, meta={"volumes": volumes})
        truth = Truth(volumes if Path(path).name == "tiny" else None, BEAMLETS,
                      lambda p, i, j: p + (j - i) * np.array([SHIFT_UM, 0.0, 0.0]))
        return problem, truth


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A results folder with a run on ``tiny`` (three methods, one failing, and a baseline) and one on
    ``blind``; the metrics are the repository's and those of a second plug-in folder."""
    folder, extra = tmp_path_factory.mktemp("plugins"), tmp_path_factory.mktemp("extra")
    for kind in ("methods", "datasets"):
        (folder / kind).mkdir()
    (folder / "methods" / "fakes.py").write_text(textwrap.dedent(METHODS))
    (folder / "datasets" / "tiny.py").write_text(textwrap.dedent(DATASETS))
    shutil.copytree(ROOT / "metrics", folder / "metrics", ignore=shutil.ignore_patterns("__pycache__"))
    (extra / "metrics").mkdir()
    (extra / "metrics" / "sparkle.py").write_text(textwrap.dedent(PLUGIN_METRICS))
    registry = plugin_registry.discover([folder, extra], use_entry_points=False)
    assert registry.problems == []
    root = tmp_path_factory.mktemp("results")
    store = FakeStore()
    for methods, dataset in ((f"exact,{HTML_NAME},floor,broken", "tiny"), (f"exact,{HTML_NAME}", "blind")):
        plan = make_plan(registry, methods=methods, datasets=dataset)
        run(plan, out=root, data_root=root.parent / "data", progress=False,
            ensure_dataset=store.ensure_dataset, load_case=store.load_case)
    return root


def run_of(results: Path, dataset: str) -> Path:
    return next(d for d in list_runs(results) if set(pd.read_parquet(d / "results.parquet")["dataset"]) == {dataset})


@pytest.fixture(scope="module")
def report_page(results, tmp_path_factory) -> tuple[Path, str]:
    path = write_report(run_of(results, "tiny"), tmp_path_factory.mktemp("report") / "index.html")
    return path, path.read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def blind_page(results, tmp_path_factory) -> str:
    return write_report(run_of(results, "blind"), tmp_path_factory.mktemp("blind") / "blind.html").read_text()


@pytest.fixture(scope="module")
def declared(results) -> dict[str, Column]:
    """The columns the ``tiny`` run declared, by name."""
    return {c.name: c for c in ResultStore(run_of(results, "tiny")).read_columns()}


def sections(text: str) -> list[str]:
    return re.findall(r'<section class="([a-z]+)"', text)


def section(text: str, kind: str) -> str:
    """The body of the first section of class ``kind`` (up to the next section)."""
    return re.split(r"<section ", text.split(f'<section class="{kind}"', 1)[1], maxsplit=1)[0]


def images(text: str) -> list[str]:
    return re.findall(r"<img [^>]*src=\"([^\"]*)\"", text)


def decoded_png(src: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix)
    return matplotlib.image.imread(io.BytesIO(base64.b64decode(src[len(prefix):])), format="png")


def row_of(text: str, kind: str, label: str) -> str:
    """The table row of job ``label`` (escaped text) in the first section of class ``kind``."""
    return next(r for r in re.findall(r"<tr[^>]*>.*?</tr>", section(text, kind)) if f"</span>{label}</span>" in r)


def cells_of(text: str, kind: str, label: str) -> dict[str, str]:
    """The cells (class and content) of job ``label``'s row in section ``kind``, by column heading."""
    body = section(text, kind)
    headings = [h.replace("&amp;", "&") for h in re.findall(r"<th>(.*?)</th>", body.split("</thead>", 1)[0])]
    cells = re.findall(r"<td([^>]*)>(.*?)</td>", row_of(text, kind, label))
    return {h: f"{attributes}|{content}" for h, (attributes, content) in zip(headings, cells)}


def html_escaped(value: str) -> str:
    return value.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


# ------------------------------------------------------------------ a run with ground truth
def test_the_report_opens_with_the_leaderboard_then_every_section(report_page):
    _, text = report_page
    found = sections(text)
    assert found[:2] == ["leaderboard", "timequality"]
    assert text.index('<section class="leaderboard"') < text.index("<nav>")  # before the contents, too
    for kind in ("metrics", "slices", "profiles", "isosurfaces"):
        assert found.count(kind) == 2, kind  # two instants
    for kind in ("leaderboard", "timequality", "dataset", "cost", "convergence", "velocity", "failed", "warnings",
                 "metadata"):
        assert found.count(kind) == 1, kind
    assert "study" not in found


def test_the_leaderboard_has_the_headline_columns_best_and_floor(report_page, declared, results):
    _, text = report_page
    board = section(text, "leaderboard")
    table = pd.read_parquet(run_of(results, "tiny") / "results.parquet")
    headline = [c for c in declared.values() if c.headline and table[c.name].notna().any()]
    assert len(headline) >= 6
    for column in headline:
        assert f"<th>{html_escaped(column.heading)}</th>" in board, column.name
    assert "broken" not in re.sub(r"<p>.*?</p>", "", board.split("</table>", 1)[0])  # failed jobs are not ranked
    assert "1 job(s) failed" in board and 'href="#failed"' in board
    exact, blur, floor = (cells_of(text, "leaderboard", label) for label in ("exact", html_escaped(HTML_NAME), "floor"))
    mask_ssim, mask_nrmse = declared["mask_ssim"].heading, declared["mask_nrmse"].heading
    # 3 × the truth is the truth after normalisation: the best real method, SSIM 1.
    assert exact[mask_ssim].startswith(' class="best"|1') and exact[mask_nrmse].startswith(' class="best"|')
    # The baseline is marked as the floor and never the best; the blurred method does not beat it.
    assert 'class="baseline"' in row_of(text, "leaderboard", "floor") and "(baseline)" in floor["method"]
    assert all("best" not in cell.split("|")[0] for cell in floor.values())
    for heading in (mask_ssim, mask_nrmse):
        assert "floor" in blur[heading] and 'class="flag"' in blur[heading], heading
        assert "floor" not in exact[heading], heading
    assert "worse than the best baseline" in board  # the legend sentence


def test_the_time_quality_figure_stands_beside_the_leaderboard(report_page, declared):
    _, text = report_page
    figure = section(text, "timequality")
    alt = re.search(r'<img alt="(Time against quality[^"]*)"', figure).group(1)
    assert declared["wall_s"].label in alt and declared["velocity_rms_pct"].label in alt
    assert declared["mask_nrmse"].label in alt
    picture = decoded_png(images(figure)[0])
    assert picture.shape[1] > 2 * picture.shape[0] and picture[..., :3].std() > 0.05  # two panels, drawn


def test_the_cost_section_says_what_each_method_chose_without_the_truth(report_page):
    _, text = report_page
    body = section(text, "cost")
    choices = body.split("What each method chose", 1)[0].rsplit("<table>", 1)[1]  # the table before its caption
    headings = re.findall(r"<th>(.*?)</th>", choices)
    row = next(r for r in re.findall(r"<tr[^>]*>.*?</tr>", choices) if "</span>exact</span>" in r)
    cells = dict(zip(headings, re.findall(r"<td[^>]*>(.*?)</td>", row)))
    assert cells["returned iteration"] == "2" and cells["stopped by"] == "held-out pixels"
    assert "n_parameters" not in body  # only the choices
    assert "</span>floor</span>" not in choices  # a job whose method said nothing has no row


def test_a_plugin_metric_column_appears_by_its_declaration(report_page):
    _, text = report_page
    heading = f"<th>{PLUGIN_LABEL}</th>"
    assert heading in section(text, "leaderboard") and heading in section(text, "metrics")
    assert "sparkle" not in inspect.getsource(report)


def test_the_report_names_no_metric_outside_its_figure_names(declared):
    """Tables render the declarations: the only result names in bench/report/ are FIGURE_NAMES'."""
    folder = Path(inspect.getsourcefile(report)).parent
    trees = [ast.parse(path.read_text(encoding="utf-8")) for path in sorted(folder.glob("*.py"))]
    figure_names = [n for tree in trees for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "FigureNames"]
    assert len(figure_names) == 1
    inside = {id(n) for n in ast.walk(figure_names[0])}
    literals = {n.value for tree in trees for n in ast.walk(tree) if isinstance(n, ast.Constant)
                and isinstance(n.value, str) and id(n) not in inside}
    names = set(declared) - {c.name for c in ENGINE_COLUMNS}
    assert not {name for name in names if any(re.search(rf"\b{re.escape(name)}\b", s) for s in literals)}


def test_every_method_keeps_one_colour(report_page, blind_page):
    assert report_figures.method_colour("rld") == report_figures.METHOD_COLOURS["rld"]
    assert len(set(report_figures.METHOD_COLOURS.values())) == len(report_figures.METHOD_COLOURS)
    colour = report_figures.method_colour("exact")
    assert re.fullmatch(r"#[0-9a-f]{6}", colour) and colour == report_figures.method_colour("exact")
    assert report_figures.method_colour("exact") != report_figures.method_colour("floor")
    _, text = report_page
    for page in (text, blind_page):
        swatches = set(re.findall(r'background:(#[0-9a-f]{6})"></span>exact<', page))
        assert swatches == {colour}


def test_the_page_is_self_contained(report_page):
    _, text = report_page
    assert not re.search(r"https?://", text)
    assert "<script" not in text.lower() and "<link" not in text.lower()
    sources = images(text)
    # time-quality; the velocity each method recovers (agreement); slices, profiles and isosurfaces at two
    # instants; convergence; velocity
    assert len(sources) == 10
    for src in sources:
        picture = decoded_png(src)
        assert picture.ndim == 3 and min(picture.shape[:2]) > 100
        assert picture[..., :3].std() > 0.05  # not a blank image


def test_names_and_errors_are_escaped(report_page):
    _, text = report_page
    assert HTML_NAME not in text and "<i>" not in text
    assert html_escaped(HTML_NAME) in text
    assert "<img src=x" not in text and html_escaped(ERROR) in text


def test_failed_jobs_and_metric_warnings_are_listed(report_page):
    _, text = report_page
    failed = section(text, "failed")
    assert "<strong>broken</strong> on tiny" in failed
    assert html_escaped(f"RuntimeError: {ERROR}") in failed
    assert "<summary>traceback</summary>" in failed and "Traceback (most recent call last)" in failed
    assert 'href="#failed">failed</a>' in row_of(text, "metrics", "broken")
    warnings = section(text, "warnings")
    for label in ("exact", html_escaped(HTML_NAME), "floor"):
        assert f"<strong>{label}</strong> on tiny: <code>metric faulty (" in warnings
    assert "ZeroDivisionError: the faulty metric divides by zero" in warnings and "sparkle.py" in warnings
    assert "3 metric warning(s)" in section(text, "leaderboard")


def test_the_tables_take_columns_formats_and_best_from_the_declarations(report_page, declared, results):
    _, text = report_page
    table = pd.read_parquet(run_of(results, "tiny") / "results.parquet")
    exact = table[(table["method"] == "exact") & (table["instant"] == 0)].iloc[0]
    metrics, cost = cells_of(text, "metrics", "exact"), cells_of(text, "cost", "exact")
    for name, cells in (("mask_ssim", metrics), ("psnr_db", metrics), ("ghost_fraction", metrics),
                        ("iterations", cost), ("peak_mem_mb", cost)):
        column = declared[name]
        assert cells[column.heading].endswith("|" + column.text(exact[name])), name
    assert "best" in metrics[declared["mask_ssim"].heading]
    assert "best" not in cost[declared["iterations"].heading]  # a column without a better direction
    for name in ("velocity_rms_pct", "wall_s"):
        assert declared[name].heading not in re.findall(r"<th>(.*?)</th>", section(text, "metrics")), name


def test_velocity_errors_come_from_the_stored_results(report_page, declared, results):
    _, text = report_page
    table = pd.read_parquet(run_of(results, "tiny") / "results.parquet")
    exact = table[table["method"] == "exact"].iloc[0]
    column = declared["velocity_rms_pct"]
    assert cells_of(text, "velocity", "exact")[column.heading].endswith("|" + column.text(exact[column.name]))
    # The ground-truth row holds the truth_ columns: the exact reconstruction correlates like the truth.
    floor = section(text, "velocity").split('<tr class="truth">', 1)[1].split("</tr>", 1)[0]
    assert f"<td>{column.text(exact['truth_velocity_rms_pct'])}</td>" in floor
    assert exact["velocity_rms_pct"] == pytest.approx(exact["truth_velocity_rms_pct"], abs=0.01)
    assert "truth_velocity" not in section(text, "velocity") and "of the truth" not in section(text, "velocity")


def test_the_convergence_plots_the_engine_scores(report_page, results):
    _, text = report_page
    body = section(text, "convergence")
    assert "min-max" not in body and "same normalisation" in body and len(images(body)) == 1
    history = pd.read_parquet(next((run_of(results, "tiny") / "artifacts").glob("exact-*")) / "history.parquet")
    assert {"mask_ssim", "residual", "wall_s"} <= set(history)  # what the figure draws


# ------------------------------------------------------------------ a run without ground truth
def test_a_run_without_ground_truth_omits_what_needs_it(blind_page):
    text = blind_page
    notes = re.findall(r'<p class="note">(.*?)</p>', text)
    assert sum("No per-instant metrics" in n for n in notes) == 2
    assert sum("No ground truth in this run" in n for n in notes) == 6  # slices, isosurfaces, profiles × 2 instants
    assert len(images(section(text, "convergence"))) == 1  # the velocity metric needs no truth volumes
    assert any("correlation floor" in n for n in notes)
    assert "ground truth</td>" not in text and PLUGIN_LABEL not in text
    assert sections(text)[:2] == ["leaderboard", "timequality"] and len(images(section(text, "timequality"))) == 1
    assert sections(text).count("slices") == 2 and len(images(text)) == 10
    assert not re.search(r"https?://", text)


# ------------------------------------------------------------------ sweeps
SWEEP_COLUMNS = [*ENGINE_COLUMNS, Column("ssim", "SSIM (volume)", better="higher")]


def write_sweep(root: Path, name: str, study: dict, points: list[tuple[str, dict, float | None]],
                columns: list[Column] = SWEEP_COLUMNS, extra=None) -> Path:
    """A sweep folder as bench.run.sweep writes it, with hand-made rows and declared ``columns`` (``ssim`` None: a
    failed point); ``extra(method, labels, instant)`` gives further values of a row."""
    store = ResultStore.open(root / f"study-{name}", inputs={"study": study, "profile": "quick"})
    for k, (method, labels, ssim) in enumerate(points):
        key = f"{method}-tiny-{k:04d}"
        failed = ssim is None
        store.write_artifacts(key, volumes=None, truth=None, grid=GRID, times_s=np.array([0.0, 0.1]),
                              columns=[c.to_dict() for c in columns])
        rows = [{"run_id": f"study-{name}", "job_key": key, "method": method, "params": "{}", "dataset": "tiny",
                 "dataset_params": "{}", "instant": i, "t_s": 0.1 * i,
                 "ssim": math.nan if failed else ssim - 0.01 * (1 - i), "status": "failed" if failed else "ok",
                 "error": "ValueError: table too large" if failed else "", "wall_s": 10.0 + k,
                 "study": name, "study_title": study["title"], "study_labels": json.dumps(labels),
                 **(extra(method, labels, i) if extra else {})}
                for i in (0, 1)]
        store.write_job(key, rows)
    return store.run_dir



def test_a_grid_sweep_has_its_table_heat_map_and_times(tmp_path):
    study = {"name": "levels_features", "title": "Levels × features", "rows": "hash.levels",
             "columns": "hash.features", "metric": "ssim", "instant": 1}
    points = [("hash", {"hash.levels": levels, "hash.features": features}, 0.5 + 0.02 * levels + 0.01 * features)
              for levels in (16, 4, 8) for features in (2, 1)]
    points.append(("hash", {"hash.levels": 20, "hash.features": 8}, None))
    text = write_report(write_sweep(tmp_path, "levels_features", study, points), tmp_path / "s.html").read_text()
    assert sections(text)[:3] == ["leaderboard", "timequality", "study"] and "Study: Levels × features" in text
    ranked = re.findall(r"</span>(hash\[[^<]*)</span>", section(text, "leaderboard"))
    assert ranked == [f"hash[levels={n},features={f}]" for n in (4, 8, 16) for f in (1, 2)]  # by swept value
    body = text.split('<section class="study"', 1)[1].split("</section>", 1)[0]
    table = re.findall(r"<tr>(.*?)</tr>", body)
    assert [re.search(r"<td class=\"text\">(.*?)</td>", r).group(1) for r in table[1:]] == ["4", "8", "16"]
    assert "<th>1</th><th>2</th>" in table[0]
    # The best cell is levels 16, features 2 at instant 1.
    assert '<td class="best">0.84</td>' in table[-1]
    assert len(images(body)) == 2  # heat map and time bars
    assert "table too large" in text and "hash[levels=20,features=8]" in text
    assert any("No stored reconstruction volumes" in n for n in re.findall(r'<p class="note">(.*?)</p>', text))


def test_a_repeated_study_gives_intervals_error_bars_and_a_verdict(tmp_path, drawn):
    study = {"name": "budget", "title": "Budgets", "rows": "time_budget_s", "columns": None, "metric": "ssim",
             "instant": 1}
    points = [(method, {"time_budget_s": budget}, base + 0.01 * r)
              for budget in (10.0, 30.0) for method, base in (("sart", 0.9), ("hash", 0.5 + budget / 100))
              for r in range(3)]
    text = write_report(write_sweep(tmp_path, "budget", study, points), tmp_path / "b.html").read_text()
    body = text.split('<section class="study"', 1)[1].split("</section>", 1)[0]
    assert "time_budget_s = 10.0: sart beats hash (P = 1.00), with SSIM (volume) 0.91 [0.9, 0.92]" in body
    assert "0.91 [0.9, 0.92]" in re.findall(r"<tr>(.*?)</tr>", body)[1]  # the table: median [interval]
    (lines,) = [f.axes[0] for f in drawn if f.axes[0].get_xlabel() == "time_budget_s" and f.axes[0].get_legend()]
    assert len(lines.containers) == 2  # one error-bar set per method


def test_a_verdict_study_opens_with_error_against_wall_time_and_against_photons(tmp_path, drawn):
    study = {"name": "verdict", "title": "Verdict", "rows": "time_budget_s", "columns": None, "metric": "ssim",
             "instant": 1}
    labels = [{"time_budget_s": 10.0}, {"time_budget_s": 30.0}, {"poiseuille.photons_peak": 100.0}]
    points = [(method, point, base - (0.2 if "poiseuille.photons_peak" in point else 0.0) + 0.01 * r)
              for point in labels for method, base in (("sart", 0.9), ("hash", 0.6)) for r in range(3)]

    def extra(method, point, instant):
        photons = point.get("poiseuille.photons_peak", 1.0e4)
        return {"params": json.dumps({"time_budget_s": point.get("time_budget_s", 10.0)}),
                "dataset_params": json.dumps({"camera": True, "photons_peak": photons})}

    text = write_report(write_sweep(tmp_path, "verdict", study, points, extra=extra), tmp_path / "v.html").read_text()
    body = text.split('<section class="study"', 1)[1].split("</section>", 1)[0]
    assert body.index("against wall time") < body.index("against the photon budget") < body.index("against time_budget_s")
    timed = [f.axes[0] for f in drawn if f.axes[0].get_xlabel().startswith("wall time per job (s; median")][-1]
    photons = [f.axes[0] for f in drawn if f.axes[0].get_xlabel().startswith("photons per pixel")][-1]
    assert len(timed.containers) == 2 and len(photons.containers) == 2  # error bars per method
    # the photon figure: the 10 s operating point (10⁴ photons) and the 10² photon point, not the 30 s budget
    lines = {line.get_label(): line for line in photons.get_lines() if line.get_label() in ("sart", "hash")}
    assert [list(lines[m].get_xdata()) for m in ("sart", "hash")] == [[100.0, 1.0e4]] * 2
    assert [round(y, 2) for y in lines["sart"].get_ydata()] == [0.71, 0.91]  # sart's medians


def test_a_view_sweep_orders_the_subsets_by_their_number_of_views(tmp_path):
    study = {"name": "views", "title": "Views", "rows": "views", "columns": None, "metric": "ssim", "instant": 0}
    subsets = ["1-19", "10", "9,10,11"]
    points = [(method, {"views": views}, 0.6 + 0.01 * len(views) + (0.05 if method == "sart" else 0.0))
              for method in ("mart", "sart") for views in subsets]
    text = write_report(write_sweep(tmp_path, "views", study, points), tmp_path / "v.html").read_text()
    body = text.split('<section class="study"', 1)[1].split("</section>", 1)[0]
    rows = re.findall(r"<tr>(.*?)</tr>", body)
    assert "<th>views</th><th>mart</th><th>sart</th>" in rows[0]
    assert [re.search(r"<td class=\"text\">(.*?)</td>", r).group(1) for r in rows[1:]] == ["10", "9,10,11", "1-19"]
    assert len(images(body)) == 3  # line plot, headline columns and time bars
    assert "busy machine" not in text and "≈" not in text  # results without load columns


def test_the_view_study_plots_against_the_number_of_views_and_bars_keep_the_method_colours(tmp_path, drawn):
    study = {"name": "views", "title": "Views", "rows": "views", "columns": None, "metric": "ssim", "instant": 0}
    points = [(method, {"views": views}, 0.7) for method in ("mart", "sart") for views in ("1-19", "10", "9,10,11")]
    text = write_report(write_sweep(tmp_path, "views", study, points), tmp_path / "v.html").read_text()
    line_plot, headlines = [f.axes[0] for f in drawn if f.axes[0].get_xlabel() == "number of views"]
    assert headlines.get_title() == "wall time [s]"
    for ax in (line_plot, headlines):
        assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "3", "19"]
        assert [list(line.get_xdata()) for line in ax.get_lines()] == [[1.0, 3.0, 19.0]] * 2
    (bars,) = [f.axes[0] for f in drawn if f.axes[0].get_xlabel() == "wall time per job (s)"]
    swatch = r'background:(#[0-9a-f]{6})"></span>((?:mart|sart)\[[^<]*)<'
    swatches = dict(re.findall(swatch, section(text, "leaderboard")))
    labels = [t.get_text() for t in bars.get_yticklabels()]
    colours = [to_hex(patch.get_facecolor()) for patch in bars.patches]
    assert {label: colour for label, colour in zip(labels, colours)} == {v: k for k, v in swatches.items()}
    assert not {c for lab, c in zip(labels, colours) if lab.startswith("mart")} & \
        {c for lab, c in zip(labels, colours) if lab.startswith("sart")}


PHOTONS = (10.0, 100.0, 1000.0, 10000.0, 100000.0)
HEADLINE_COLUMNS = [*SWEEP_COLUMNS,
                    Column("mask_ssim", "SSIM in beamlets", "", "higher", headline=True, nan_ok=True),
                    Column("mask_nrmse", "NRMSE in beamlets", "", "lower", headline=True, nan_ok=True),
                    Column("ghost_fraction", "ghost fraction", "", "lower", headline=True, nan_ok=True),
                    Column("velocity_rms_pct", "velocity RMS error", "% u_max", "lower", "pair", headline=True,
                           nan_ok=True)]


def photon_values(method: str, labels: dict, instant: int) -> dict:
    """Rows of a photon sweep: quality improving with the photons, worse at instant 1; the constant baseline
    scores no velocity; the velocity error spans two decades."""
    photons = labels["poiseuille.photons_peak"]
    noise = 1.0 / math.sqrt(photons)
    return {"baseline": method == "constant", "mask_ssim": (0.9 - 0.1 * instant) * (1.0 - noise),
            "mask_nrmse": 0.3 * noise + 0.01 * instant, "ghost_fraction": 0.5 * noise,
            "velocity_rms_pct": math.nan if method == "constant" else 1000.0 * noise * (1.0 + (method == "sart"))}


def test_a_photon_sweep_draws_every_headline_column_per_method_on_log_axes(tmp_path, drawn):
    study = {"name": "photons", "title": "Photons", "rows": "poiseuille.photons_peak", "columns": None,
             "metric": "mask_ssim", "instant": 1}
    points = [(method, {"poiseuille.photons_peak": p}, 0.7) for method in ("rld", "sart", "constant") for p in PHOTONS]
    run_dir = write_sweep(tmp_path, "photons", study, points, HEADLINE_COLUMNS, photon_values)
    text = write_report(run_dir, tmp_path / "p.html").read_text()
    body = section(text, "study")
    assert "<h4>Headline columns against poiseuille.photons_peak</h4>" in body
    assert len(images(body)) == 3 and "<th>poiseuille.photons_peak</th>" in body  # the study table stays
    (fig,) = [f for f in drawn if any(ax.get_title() == "SSIM in beamlets" for ax in f.axes)]
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert set(panels) == {"SSIM in beamlets", "NRMSE in beamlets", "ghost fraction", "velocity RMS error [% u_max]",
                           "wall time [s]"}
    methods = ("constant", "rld", "sart")
    for title, ax in panels.items():
        lines = ax.get_lines()
        assert [to_hex(line.get_color()) for line in lines] == [report_figures.method_colour(m) for m in methods]
        assert [line.get_linestyle() for line in lines] == ["--", "-", "-"], title  # the baseline dashed
        assert all(list(line.get_xdata()) == list(PHOTONS) for line in lines)
        assert ax.get_xscale() == "log" and ax.xaxis.get_transform().base == 10, title  # five decades
    # Per-instant columns at the worst instant (instant 1 for both), as the leaderboard takes them.
    rld_ssim, rld_nrmse = (panels[t].get_lines()[1].get_ydata() for t in ("SSIM in beamlets", "NRMSE in beamlets"))
    assert rld_ssim == pytest.approx([0.8 * (1.0 - 1.0 / math.sqrt(p)) for p in PHOTONS])
    assert rld_nrmse == pytest.approx([0.3 / math.sqrt(p) + 0.01 for p in PHOTONS])
    assert panels["velocity RMS error [% u_max]"].get_yscale() == "log"  # 316 … 3.2: two decades
    assert panels["wall time [s]"].get_yscale() == "linear" and panels["SSIM in beamlets"].get_yscale() == "linear"
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["constant (baseline)", "rld", "sart"]


BUSY_COLUMNS = [*SWEEP_COLUMNS, Column("time_to_target_wall", "wall time to the target", "s", "lower", "job",
                                       headline=True, digits=".3g")]
LOADS = {0.5: ("vm | Xeon | 2 CPUs | Linux", 1.0, 5.0), 1.0: ("vm | Xeon | 2 CPUs | Linux", 1.5, 1.9),
         1.5: ("a box", 4.5, 3.0), 2.0: (None, math.nan, math.nan)}
"""Per relaxation: machine, load before and after: busy on 2 cores; idle; busy on this machine's 4; not recorded."""


def busy_values(method: str, labels: dict, instant: int) -> dict:
    machine, before, after = LOADS[labels["sart.relaxation"]]
    return {"machine": machine, "load_before": before, "load_after": after, "cpu_s": 20.0, "scoring_s": 1.0,
            "peak_mem_mb": 500.0, "time_to_target_wall": 3.0}


def test_timings_of_jobs_on_a_busy_machine_are_marked_doubtful(tmp_path, monkeypatch):
    monkeypatch.setattr(report.os, "cpu_count", lambda: 4)  # the machine writing the report
    study = {"name": "relax", "title": "Relaxation", "rows": "sart.relaxation", "columns": None, "metric": "ssim",
             "instant": 0}
    points = [("sart", {"sart.relaxation": r}, 0.7) for r in LOADS]
    text = write_report(write_sweep(tmp_path, "relax", study, points, BUSY_COLUMNS, busy_values),
                        tmp_path / "b.html").read_text()
    headings = {c.name: c.heading for c in BUSY_COLUMNS}
    timings, others = ("wall_s", "time_to_target_wall"), ("peak_mem_mb",)
    board = {r: cells_of(text, "leaderboard", f"sart[relaxation={r}]") for r in LOADS}
    cost = {r: cells_of(text, "cost", f"sart[relaxation={r}]") for r in LOADS}
    for relaxation, load in ((0.5, "load 5.0 on 2 cores"), (1.5, "load 4.5 on 4 cores")):
        for cells, names in ((board[relaxation], timings), (cost[relaxation], ("wall_s", "cpu_s"))):
            for name in names:
                attributes, content = cells[headings[name]].split("|", 1)
                assert "busy" in attributes and content.startswith(f'<span title="machine busy: {load}">≈ '), name
        for cells, names in ((board[relaxation], others), (cost[relaxation], ("scoring_s", "peak_mem_mb"))):
            assert all("busy" not in cells[headings[n]] and "≈" not in cells[headings[n]] for n in names)
    for relaxation in (1.0, 2.0):  # idle, or no load recorded
        cells = [*board[relaxation].values(), *cost[relaxation].values()]
        assert not any("busy" in c or "≈" in c for c in cells)
    notes = re.findall(r'<p class="note">(.*?)</p>', section(text, "leaderboard"))
    (warning,) = [n for n in notes if "busy machine" in n]
    assert warning.startswith("2 of 4 job(s) ran on a busy machine") and "up to 5.0" in warning


# ------------------------------------------------------------------ the figures, as drawn
@pytest.fixture
def drawn(monkeypatch) -> list:
    """Every matplotlib figure the report draws during the test, in order, after it was rendered."""
    figures_drawn = []
    render = report_figures.png

    def keep(fig):
        data = render(fig)
        figures_drawn.append(fig)
        return data

    monkeypatch.setattr(report_figures, "png", keep)
    return figures_drawn


def extents(fig, artists) -> list:
    renderer = fig.canvas.get_renderer()
    return [a.get_window_extent(renderer) for a in artists]


def no_overlap(boxes) -> bool:
    return not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


SWEEP_LABELS = [f"rld[iterations={n},relaxation={r}]" for n in (6, 8, 10) for r in (0.75, 1.25, 1.5)]


def gaussian_profiles(depths=(-700.0, 0.0, 700.0)) -> pd.DataFrame:
    x = np.linspace(-750.0, 750.0, 61)
    peak = np.exp(-0.5 * (x / 38.0) ** 2)
    return pd.DataFrame({"z_um": np.repeat(depths, len(x)), "x_um": np.tile(x, len(depths)),
                         "recon": np.tile(peak, len(depths)), "truth": np.tile(peak, len(depths))})


def test_the_profile_legend_lies_below_the_panels_not_on_the_peak(drawn):
    table = gaussian_profiles()
    curves = [report_figures.ProfileCurve(label, "#1f77b4", table, {-700.0: 92.0, 0.0: 91.0, 700.0: 92.0})
              for label in SWEEP_LABELS]
    report_figures.profiles(curves, table, {-700.0: 91.0, 0.0: 91.0, 700.0: 91.0}, [-700.0, 0.0, 700.0])
    (fig,) = drawn
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    (legend,) = extents(fig, fig.legends)
    assert not any(legend.overlaps(ax) for ax in extents(fig, fig.axes))
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts[0] == "truth: 91 / 91 / 91 µm" and f"{SWEEP_LABELS[0]}: 92 / 91 / 92 µm" in texts


def test_slice_titles_of_a_sweep_do_not_overlap(drawn):
    volume = beamlet_volumes()[0] / beamlet_volumes().max()
    panels = [report_figures.Panel(label, volume, "#1f77b4") for label in ["ground truth", *SWEEP_LABELS]]
    report_figures.slices(panels, GRID, z_um=0.0, y_um=250.0)
    (fig,) = drawn
    titled = [ax for ax in fig.axes if ax.get_title()]
    assert len(titled) == 10
    assert no_overlap(extents(fig, [ax.title for ax in titled]))
    per_row = {}
    for ax in titled:
        per_row.setdefault(round(ax.get_position().y0, 3), []).append(ax)
    assert max(len(row) for row in per_row.values()) <= report_figures.SLICE_COLUMNS


def test_isosurfaces_are_wide_with_axes_in_micrometres(drawn):
    volume = beamlet_volumes()[0] / beamlet_volumes().max()
    report_figures.isosurfaces([report_figures.Panel(n, volume, "#1f77b4") for n in ("ground truth", "rld")], GRID)
    (fig,) = drawn
    assert len(fig.axes) == 2 * len(report_figures.ISO_LEVELS)
    for ax in fig.axes:
        assert ax.get_position().width * fig.get_figwidth() * report_figures.DPI > 300  # px in the page
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("x (µm)", "y (µm)", "z (µm)")
        assert len(ax.collections) == 1  # the surface


def test_the_residual_and_the_training_loss_have_their_own_axes(drawn):
    history = pd.DataFrame({"instant": [0, 0, 0], "iteration": [0, 1, 2], "wall_s": [0.1, 0.2, 0.3]})
    series = [report_figures.Series("sart", "#ff7f0e", history.assign(residual=[1.0, 0.1, 0.01])),
              report_figures.Series("hash", "#d62728", history.assign(loss=[50.0, 5.0, 4.0]))]
    report_figures.convergence(series, [])
    (fig,) = drawn
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == [report_figures.DIAGNOSTICS["residual"]] * 2 + [report_figures.DIAGNOSTICS["loss"]] * 2
    colours = [{to_hex(line.get_color()) for line in ax.get_lines()} for ax in fig.axes]
    assert colours == [{"#ff7f0e"}] * 2 + [{"#d62728"}] * 2


def velocity_table(u_um_s: float, beamlets=(0, 1)) -> pd.DataFrame:
    z = np.linspace(-800.0, 800.0, 9)
    return pd.DataFrame({"beamlet": np.repeat(beamlets, len(z)), "z_um": np.tile(z, len(beamlets)),
                         "u_um_s": u_um_s * (1.0 + 0.1 * np.tile(np.cos(z / 500.0), len(beamlets))),
                         "valid": True})


def test_velocity_axes_take_a_sensible_unit_and_name_the_series_whose_slices_are_all_rejected(drawn):
    fast = velocity_table(1.2e7)  # turbulent channel: about 12 m/s
    rejected = fast.assign(valid=fast["beamlet"] == 0)  # every slice of beamlet 1 rejected
    report_figures.velocity([report_figures.Series("rld", "#1f77b4", fast),
                             report_figures.Series("sart", "#ff7f0e", rejected)], None, None, lambda z: z, "z (µm)")
    fig = drawn[-1]
    first, second = fig.axes[:2]
    for ax in (first, second):
        assert ax.get_ylabel() == "u (m/s)" and ax.yaxis.get_offset_text().get_text() == ""
        assert all(10.0 <= float(t.get_text().replace("−", "-")) <= 15.0 for t in ax.get_yticklabels()
                   if t.get_text() and ax.get_ylim()[0] <= t.get_position()[1] <= ax.get_ylim()[1])
    notes = [t.get_text() for t in second.texts]
    assert notes == ["every slice rejected:\nsart"] and not first.texts
    report_figures.velocity([report_figures.Series("rld", "#1f77b4", velocity_table(400.0))], None, None,
                            lambda z: z, "z (µm)")
    assert drawn[-1].axes[0].get_ylabel() == "u (µm/s)"
    assert report_figures.velocity_unit(2500.0) == (1e3, "mm/s") and report_figures.velocity_unit(0.0)[1] == "µm/s"


# ------------------------------------------------------------------ sections from other modules
def agreement_rows() -> pd.DataFrame:
    """mart and sart against each other and the truth, at two instants: mart's worst SSIM against sart at t1,
    its worst NRMSE at t0."""
    rows = []
    for method, reference, ssim, nrmse in (("mart", "sart", (0.95, 0.91), (0.20, 0.10)),
                                           ("sart", "mart", (0.93, 0.94), (0.05, 0.06)),
                                           ("mart", "truth", (0.97, 0.96), (0.03, 0.04)),
                                           ("sart", "truth", (0.99, 0.98), (0.02, 0.01))):
        rows += [{"dataset": "tiny", "instant": i, "method": method, "reference": reference, "ssim": ssim[i],
                  "nrmse": nrmse[i]} for i in (0, 1)]
    return pd.DataFrame(rows)


def recovered_rows() -> pd.DataFrame:
    """u(z) of mart, sart and the truth on two beamlets; two of mart's slices rejected with a wild u that must
    not be drawn, and every slice of sart's beamlet 1 rejected."""
    frames = []
    for method, u in (("mart", 390.0), ("sart", 410.0), ("truth", 400.0)):
        table = velocity_table(u).assign(dataset="tiny", method=method, pair=0, v_um_s=0.0)
        if method == "mart":
            table.loc[[2, 3], ["u_um_s", "valid"]] = [1e9, False]
        if method == "sart":
            table["valid"] = table["beamlet"] == 0
        frames.append(table)
    return pd.concat(frames, ignore_index=True)


def one_point_sweep(root: Path) -> Path:
    study = {"name": "views", "title": "Views", "rows": "views", "columns": None, "metric": "ssim", "instant": 0}
    return write_sweep(root, "views", study, [("mart", {"views": "10"}, 0.7), ("sart", {"views": "10"}, 0.8)])


def test_extra_sections_follow_the_leaderboard_in_order(tmp_path):
    run_dir = one_point_sweep(tmp_path)
    extra = [("Robustness <to noise>", "<p>photon counts <em>swept</em></p>"), ("Second", "<p>two</p>")]
    text = write_report(run_dir, tmp_path / "x.html", extra_sections=extra).read_text()
    assert sections(text)[:5] == ["leaderboard", "timequality", "extra", "extra", "study"]
    first, second = re.findall(r'<section class="extra" id="([^"]+)"><h2>(.*?)</h2>(.*?)</section>', text)
    assert first[1:] == ("Robustness &lt;to noise&gt;", "<p>photon counts <em>swept</em></p>")
    assert second[1:] == ("Second", "<p>two</p>")
    nav = text.split("<nav>", 1)[1].split("</nav>", 1)[0]
    assert f'href="#{first[0]}">Robustness &lt;to noise&gt;</a>' in nav and f'href="#{second[0]}">Second</a>' in nav
    assert "agreement" not in sections(text)  # no agreement.csv, no section


def test_agreement_between_methods_comes_from_the_run_folder_files(tmp_path, drawn):
    run_dir = one_point_sweep(tmp_path)
    agreement_rows().to_csv(run_dir / "agreement.csv", index=False)
    recovered_rows().to_csv(run_dir / "recovered_velocity.csv", index=False)
    text = write_report(run_dir, tmp_path / "a.html").read_text()
    assert sections(text)[:3] == ["leaderboard", "timequality", "agreement"]
    body = section(text, "agreement")
    ssim_table, nrmse_table = re.findall(r"<table>.*?</table>", body)
    assert "<th>method \\ reference</th><th>truth</th><th>mart</th><th>sart</th>" in ssim_table
    mart = next(r for r in re.findall(r"<tr>.*?</tr>", ssim_table) if "</span>mart</span>" in r)
    assert re.findall(r"<td>(.*?)</td>", mart) == ['0.9600 <span class="tag">(t1)</span>', "–",
                                                  '0.9100 <span class="tag">(t1)</span>']  # the worst instant
    assert '0.2 <span class="tag">(t0)</span>' in nrmse_table and '0.04 <span class="tag">(t1)</span>' in nrmse_table
    assert len(images(body)) == 1
    (fig,) = [f for f in drawn if f.axes[0].get_ylabel().startswith("u (")]
    colours = {to_hex(line.get_color()) for ax in fig.axes for line in ax.get_lines() if len(line.get_xdata())}
    assert colours == {report_figures.method_colour("mart"), report_figures.method_colour("sart"),
                       to_hex(report_figures.TRUTH_COLOUR)}
    drawn_u = np.concatenate([line.get_ydata() for ax in fig.axes for line in ax.get_lines()])
    assert drawn_u.max() < 500.0 and fig.axes[0].get_ylabel() == "u (µm/s)"  # rejected slices not drawn
    assert [t.get_text() for t in fig.axes[1].texts] == ["every slice rejected:\nsart"]


def test_an_agreement_file_without_its_columns_gets_a_note(tmp_path):
    run_dir = one_point_sweep(tmp_path)
    agreement_rows()[["dataset", "method"]].to_csv(run_dir / "agreement.csv", index=False)
    text = write_report(run_dir, tmp_path / "b.html").read_text()
    notes = re.findall(r'<p class="note">(.*?)</p>', section(text, "agreement"))
    assert notes == ["agreement.csv has no column instant, reference, ssim, nrmse: it is left out."]


# ------------------------------------------------------------------ finding runs, the command line
def test_an_unknown_run_lists_the_runs_and_latest_is_the_newest(results):
    runs = list_runs(results)
    assert len(runs) == 2
    with pytest.raises(BenchError, match="no run 'nope'") as error:
        find_run("nope", results)
    assert all(r.name in str(error.value) for r in runs)
    old, new = runs
    for path in old.rglob("*"):
        os.utime(path, (2e9, 2e9))
    os.utime(old, (2e9, 2e9))
    assert find_run("latest", results) == old
    assert find_run(new.name, results) == new and find_run(str(new), results / "elsewhere") == new
    with pytest.raises(BenchError, match="no runs in"):
        find_run("latest", results / "empty")


def test_the_command_line_writes_the_report(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", None)
    study = {"name": "views", "title": "Views", "rows": "views", "columns": None, "metric": "ssim", "instant": 0}
    run_dir = write_sweep(tmp_path / "results", "views", study, [("mart", {"views": "10"}, 0.7)])
    assert cli_report("latest", results_root=tmp_path / "results", out=None, progress=False) == 0
    path = tmp_path / "results" / "reports" / run_dir.name / "index.html"
    size_kib = path.stat().st_size / 1024
    assert capsys.readouterr().out == f"report: {path} ({size_kib:.0f} KiB)\n"
    out = tmp_path / "elsewhere" / "x.html"
    assert cli.main(["report", run_dir.name, "--results", str(tmp_path / "results"), "--out", str(out)]) == 0
    assert out.read_text() == path.read_text()
    assert cli.main(["report", "nope", "--results", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert "no run 'nope'" in err and run_dir.name in err and err.count("\n") == 1


def test_reports_go_into_the_results_folder_that_holds_the_run(tmp_path, capsys, monkeypatch):
    """``run --out DIR --report`` and ``report --results DIR`` write DIR/reports/<run-id>/index.html, never
    ./reports; $FIMIC_BENCH_REPORTS (REPORTS_ROOT) replaces DIR/reports; a blocked path is one line, exit 2."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", None)
    results = tmp_path / "elsewhere" / "results"
    run_dir = one_point_sweep(results)
    assert cli._then_report(0, run_dir, argparse.Namespace(report=True, out=results, quiet=True)) == 0
    expected = results / "reports" / run_dir.name / "index.html"
    assert capsys.readouterr().out.startswith(f"report: {expected} (") and expected.is_file()
    assert not (tmp_path / "reports").exists()
    expected.unlink()
    assert cli.main(["report", "latest", "--results", str(results)]) == 0 and expected.is_file()
    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", tmp_path / "fixed")
    assert report.default_report_path(run_dir) == tmp_path / "fixed" / run_dir.name / "index.html"
    monkeypatch.setattr("bench.report.page.REPORTS_ROOT", None)
    shutil.rmtree(results / "reports")
    (results / "reports").write_text("")  # a file where the reports folder goes
    capsys.readouterr()
    assert cli.main(["report", "latest", "--results", str(results)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "report file" in err and "a file is in the way" in err
    commands = cli.build_parser()._subparsers._group_actions[0].choices
    for command, option, path in (("report", "--out", "RESULTS/reports/<run-id>/index.html"),
                                  ("run", "--report", "OUT/reports/<run-id>/index.html"),
                                  ("sweep", "--report", "OUT/reports/<run-id>/index.html")):
        (action,) = [a for a in commands[command]._actions if option in a.option_strings]
        assert path in action.help, command


# ------------------------------------------------------------------ a real browser
def chromium(page: Path, folder: Path) -> tuple[str, list[str], Path]:
    """Load ``page`` in headless Chromium: its log, the URLs the page requested, and a screenshot.

    Chromium's own background requests (time, updates, accounts) have no
    initiating origin; a request of the page has its (file) origin.
    """
    screenshot, netlog = folder / f"{page.stem}.png", folder / f"{page.stem}.netlog.json"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run",
               f"--user-data-dir={folder / (page.stem + '-profile')}", "--enable-logging=stderr", "--v=0",
               f"--log-net-log={netlog}", "--window-size=1280,2400", f"--screenshot={screenshot}", page.as_uri()]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    log = json.loads(netlog.read_text())
    start_job = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    starts = [e["params"] for e in log["events"] if e["type"] == start_job and "url" in e.get("params", {})]
    requested = [p["url"] for p in starts if p.get("initiator") != "not an origin"]
    return done.stderr, requested, screenshot


CONSOLE_MARKERS = ("CONSOLE", "Uncaught", "Refused to", "net::ERR", "Failed to load")


def rendered_dom(page: Path, folder: Path) -> str:
    """The page's DOM after Chromium loaded it."""
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
               f"--user-data-dir={folder / (page.stem + '-dom-profile')}", "--dump-dom", page.as_uri()]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def has_colour(picture: np.ndarray, colour: str) -> bool:
    """Whether a screenshot (floats in [0, 1]) holds pixels of ``colour`` (``#rrggbb``)."""
    rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)]) / 255
    return bool((np.abs(picture[..., :3] - rgb).max(axis=-1) < 1.5 / 255).sum() > 50)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium) to load the page")
def test_chromium_loads_the_page_without_errors_or_network(report_page, tmp_path):
    control = tmp_path / "control.html"
    control.write_text('<!DOCTYPE html><html><body><img src="http://127.0.0.1:9/x.png"></body></html>')
    _, requested, _ = chromium(control, tmp_path)
    assert requested == ["http://127.0.0.1:9/x.png"]  # the check sees a page's request
    path, _ = report_page
    log, requested, screenshot = chromium(path, tmp_path)
    assert requested == []
    for marker in CONSOLE_MARKERS:
        assert marker not in log, [line for line in log.splitlines() if marker in line]
    picture = matplotlib.image.imread(screenshot)
    assert picture.shape[:2] == (2400, 1280) and picture[..., :3].std() > 0.05
    # The leaderboard opens the rendered page: its best (green) and floor (red) cells are on the first screen.
    dom = rendered_dom(path, tmp_path)
    assert re.findall(r'<section class="([a-z]+)"', dom)[:2] == ["leaderboard", "timequality"]
    assert re.search(r'<img alt="Time against quality[^"]*" src="data:image/png;base64,', dom)
    first_screen = picture[:1200]
    assert has_colour(first_screen, "#e3f5e1") and has_colour(first_screen, "#fde0dc")


@pytest.mark.parametrize("t_s, label", [(0.0, "0 s"), (0.1, "0.1 s"), (0.00325, "3.25 ms"),
                                        (8.40116e-06, "8.4 µs")])
def test_instants_are_labelled_in_readable_units(t_s, label):
    """The turbulent case's t1 (0.013 δ/U_b) reads 8.4 µs, not 8.40116e-06 s."""
    assert kit.time_label(t_s) == label
