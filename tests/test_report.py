"""The HTML report of real run folders: sections, embedded figures, escaping, failures, missing truth, sweeps."""

from __future__ import annotations

import base64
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
import pandas as pd
import pytest

from bench import cli
from bench import registry as plugin_registry
from bench.beamlets import BeamletArray
from bench.errors import BenchError
from bench.geometry import FIMicGeometry
from bench.problem import Beamlet, EvalGrid, Problem
from bench.report import cli_report, find_run, list_runs, write_report
from bench.results import ResultStore
from bench.runner import make_plan, run

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

HTML_NAME = 'blur<i>&amp;"'  # a method name full of HTML
ERROR = "diverged <img src=x onerror=alert(1)> at iteration 3"

METHODS = f'''
import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter

from bench.plugins import Method
from bench.problem import Reconstruction


def _history(error_column, problem):
    """Four iterations per instant; the in-run SSIM only where there is a ground truth."""
    iterations = np.arange(4)
    history = pd.DataFrame({{"instant": np.repeat([0, 1], 4), "iteration": np.tile(iterations, 2),
                            "wall_s": np.tile(0.01 * iterations, 2), error_column: np.tile(0.5 ** iterations, 2)}})
    if problem.ground_truth is not None:
        history["ssim"] = np.tile([np.nan, 0.5, 0.7, 0.9], 2)
    return history


class Exact(Method):
    name = "exact"
    description = "3 × the ground truth (test double)"

    def reconstruct(self, problem, *, progress=None):
        return Reconstruction(3.0 * problem.meta["volumes"], _history("residual", problem), iterations=3)


class Blur(Method):
    name = {HTML_NAME!r}
    description = "blurred ground truth (test double)"

    def reconstruct(self, problem, *, progress=None):
        blurred = gaussian_filter(problem.meta["volumes"], (0, 1.0, 1.5, 1.5))
        return Reconstruction(blurred.astype(np.float32), _history("loss", problem), iterations=3)


class Broken(Method):
    name = "broken"
    description = "raises (test double)"

    def reconstruct(self, problem, *, progress=None):
        raise RuntimeError({ERROR!r})
'''

DATASETS = '''
from bench.plugins import Dataset


class Tiny(Dataset):
    name = "tiny"
    description = "two instants of six beamlets, with ground truth (test double)"


class Blind(Dataset):
    name = "blind"
    description = "the same images without ground truth (test double)"
'''

GRID = EvalGrid((16, 32, 32))
BEAMLETS = tuple(Beamlet(x, y) for y in (-250.0, 250.0) for x in (-500.0, 0.0, 500.0))
SHIFT_UM = 40.0


def beamlet_volumes() -> np.ndarray:
    """Two instants of the Gaussian beamlets (FWHM 90 µm); the second shifted by SHIFT_UM along x."""
    points = GRID.points_um()
    array = BeamletArray(BEAMLETS)
    return np.stack([array.intensity(points - (dx, 0.0, 0.0)) for dx in (0.0, SHIFT_UM)]).astype(np.float32)


class FakeStore:
    """``ensure_dataset`` / ``load_problem`` without files; ``blind`` has no ground truth, and the test
    methods find the beamlet volumes in ``problem.meta`` either way."""

    def ensure_dataset(self, name, *, root, overrides, profile, progress):
        path = Path(root) / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def load_problem(self, path, *, views, binning):
        geometry = FIMicGeometry.default().subset(views).binned(binning)
        images = np.zeros((2, len(geometry.view_numbers), geometry.ei_size_px, geometry.ei_size_px), np.float32)
        volumes = beamlet_volumes()  # what the test methods reconstruct from
        truth = volumes if Path(path).name == "tiny" else None
        return Problem(Path(path).name, geometry, images, np.array([0.0, 0.1]), GRID, truth, BEAMLETS,
                       meta={"volumes": volumes},
                       true_displacement_um=lambda p: np.tile([SHIFT_UM, 0.0, 0.0], (len(p), 1)))


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A results folder with a run on ``tiny`` (three methods, one failing) and one on ``blind``."""
    folder = tmp_path_factory.mktemp("plugins")
    for kind in ("methods", "datasets"):
        (folder / kind).mkdir()
    (folder / "methods" / "fakes.py").write_text(textwrap.dedent(METHODS))
    (folder / "datasets" / "tiny.py").write_text(textwrap.dedent(DATASETS))
    shutil.copytree(ROOT / "metrics", folder / "metrics", ignore=shutil.ignore_patterns("__pycache__"))
    registry = plugin_registry.discover([folder], use_entry_points=False)
    assert registry.problems == []
    root = tmp_path_factory.mktemp("results")
    store = FakeStore()
    for methods, dataset in ((f"exact,{HTML_NAME},broken", "tiny"), (f"exact,{HTML_NAME}", "blind")):
        plan = make_plan(registry, methods=methods, datasets=dataset)
        run(plan, out=root, data_root=root.parent / "data", progress=False,
            ensure_dataset=store.ensure_dataset, load_problem=store.load_problem)
    return root


def run_of(results: Path, dataset: str) -> Path:
    return next(d for d in list_runs(results) if set(pd.read_parquet(d / "results.parquet")["dataset"]) == {dataset})


@pytest.fixture(scope="module")
def report(results, tmp_path_factory) -> tuple[Path, str]:
    path = write_report(run_of(results, "tiny"), tmp_path_factory.mktemp("report") / "index.html")
    return path, path.read_text(encoding="utf-8")


def sections(text: str) -> list[str]:
    return re.findall(r'<section class="([a-z]+)"', text)


def images(text: str) -> list[str]:
    return re.findall(r"<img [^>]*src=\"([^\"]*)\"", text)


def decoded_png(src: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix)
    return matplotlib.image.imread(io.BytesIO(base64.b64decode(src[len(prefix):])), format="png")


def row_of(text: str, section: str, label: str) -> str:
    """The table row of job ``label`` (escaped text) in the first section of class ``section``."""
    body = text.split(f'<section class="{section}"', 1)[1].split("</section>", 1)[0]
    return next(r for r in re.findall(r"<tr[^>]*>.*?</tr>", body) if f"</span>{label}</span></td>" in r)


# ------------------------------------------------------------------ a run with ground truth
def test_every_section_is_there_once_per_instant(report):
    _, text = report
    found = sections(text)
    for kind in ("metrics", "slices", "profiles", "isosurfaces"):
        assert found.count(kind) == 2, kind  # two instants
    for kind in ("dataset", "convergence", "velocity", "failed", "metadata"):
        assert found.count(kind) == 1, kind
    assert "study" not in found


def test_the_page_is_self_contained(report):
    _, text = report
    assert not re.search(r"https?://", text)
    assert "<script" not in text.lower() and "<link" not in text.lower()
    sources = images(text)
    # slices and isosurfaces at two instants, profiles at two, convergence, velocity
    assert len(sources) == 8
    for src in sources:
        picture = decoded_png(src)
        assert picture.ndim == 3 and min(picture.shape[:2]) > 100
        assert picture[..., :3].std() > 0.05  # not a blank image


def test_names_and_errors_are_escaped(report):
    _, text = report
    assert HTML_NAME not in text and "<i>" not in text
    assert html_escaped(HTML_NAME) in text
    assert "<img src=x" not in text and html_escaped(ERROR) in text


def html_escaped(value: str) -> str:
    return value.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def test_a_failed_job_shows_its_error_and_traceback(report):
    _, text = report
    failed = text.split('<section class="failed"', 1)[1].split("</section>", 1)[0]
    assert "<strong>broken</strong> on tiny" in failed
    assert html_escaped(f"RuntimeError: {ERROR}") in failed
    assert "<summary>traceback</summary>" in failed and "Traceback (most recent call last)" in failed
    assert 'href="#failed">failed</a>' in row_of(text, "metrics", "broken")


def test_the_best_values_are_marked(report, results):
    _, text = report
    exact = row_of(text, "metrics", "exact")
    blurred = row_of(text, "metrics", html_escaped(HTML_NAME))
    # 3 × the truth is the truth after normalisation: SSIM 1 and the smallest errors.
    assert '<td class="best">1.0000</td>' in exact
    assert exact.count('class="best"') >= 4 and "1.0000" not in blurred
    # The ground-truth row shows the truth's FWHM, and the exact method's equals it.
    table = pd.read_parquet(run_of(results, "tiny") / "results.parquet")
    truth_fwhm = table[table["instant"] == 0]["fwhm_truth_um_z0"].dropna().median()
    assert abs(truth_fwhm - 90.0) < 10.0
    truth_row = text.split('<tr class="truth">', 1)[1].split("</tr>", 1)[0]
    assert f"<td>{truth_fwhm:.1f}</td>" in truth_row
    assert f'<td class="best">{truth_fwhm:.1f}</td>' in exact


def test_velocity_errors_come_from_the_stored_results(report, results):
    _, text = report
    table = pd.read_parquet(run_of(results, "tiny") / "results.parquet")
    exact = table[table["method"] == "exact"].iloc[0]
    row = row_of(text, "velocity", "exact")
    assert f"{exact['velocity_rms_pct']:.2f}" in row
    # The exact reconstruction correlates like the truth: same error as the floor.
    floor = text.split('<section class="velocity"', 1)[1].split('<tr class="truth">', 1)[1].split("</tr>", 1)[0]
    assert f"{exact['truth_velocity_rms_pct']:.2f}" in floor
    assert exact["velocity_rms_pct"] == pytest.approx(exact["truth_velocity_rms_pct"], abs=0.01)


# ------------------------------------------------------------------ a run without ground truth
def test_a_run_without_ground_truth_omits_what_needs_it(results, tmp_path):
    text = write_report(run_of(results, "blind"), tmp_path / "blind.html").read_text()
    notes = re.findall(r'<p class="note">(.*?)</p>', text)
    assert any("No quality metrics" in n for n in notes)
    assert sum("No ground truth in this run" in n for n in notes) == 6  # slices, isosurfaces, profiles × 2 instants
    assert any("No in-run volume SSIM" in n for n in notes)
    assert any("correlation floor" in n for n in notes)
    assert "SSIM</th>" not in text and "ground truth</td>" not in text
    assert sections(text).count("slices") == 2 and len(images(text)) == 8
    assert not re.search(r"https?://", text)


# ------------------------------------------------------------------ sweeps
def write_sweep(root: Path, name: str, study: dict, points: list[tuple[str, dict, float | None]]) -> Path:
    """A sweep folder as bench.sweep writes it, with hand-made rows (``ssim`` None: a failed point)."""
    store = ResultStore.open(root / f"study-{name}", inputs={"study": study, "profile": "quick"})
    for k, (method, labels, ssim) in enumerate(points):
        key = f"{method}-tiny-{k:04d}"
        failed = ssim is None
        rows = [{"run_id": f"study-{name}", "job_key": key, "method": method, "params": "{}", "dataset": "tiny",
                 "dataset_params": "{}", "instant": i, "t_s": 0.1 * i,
                 "ssim": math.nan if failed else ssim - 0.01 * (1 - i), "status": "failed" if failed else "ok",
                 "error": "ValueError: table too large" if failed else "", "wall_s": 10.0 + k,
                 "study": name, "study_title": study["title"], "study_labels": json.dumps(labels)}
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
    assert sections(text)[0] == "study" and "Study: Levels × features" in text
    body = text.split('<section class="study"', 1)[1].split("</section>", 1)[0]
    table = re.findall(r"<tr>(.*?)</tr>", body)
    assert [re.search(r"<td class=\"text\">(.*?)</td>", r).group(1) for r in table[1:]] == ["4", "8", "16"]
    assert "<th>1</th><th>2</th>" in table[0]
    # The best cell is levels 16, features 2 at instant 1.
    assert '<td class="best">0.84</td>' in table[-1]
    assert len(images(body)) == 2  # heat map and time bars
    assert "table too large" in text and "hash[levels=20,features=8]" in text
    assert any("No stored reconstruction volumes" in n for n in re.findall(r'<p class="note">(.*?)</p>', text))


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
    assert len(images(body)) == 2  # line plot and time bars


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
    monkeypatch.setattr("bench.report.REPORTS_ROOT", tmp_path / "reports")
    study = {"name": "views", "title": "Views", "rows": "views", "columns": None, "metric": "ssim", "instant": 0}
    run_dir = write_sweep(tmp_path / "results", "views", study, [("mart", {"views": "10"}, 0.7)])
    assert cli_report("latest", results_root=tmp_path / "results", out=None, progress=False) == 0
    path = tmp_path / "reports" / run_dir.name / "index.html"
    size_kib = path.stat().st_size / 1024
    assert capsys.readouterr().out == f"report: {path} ({size_kib:.0f} KiB)\n"
    out = tmp_path / "elsewhere" / "x.html"
    assert cli.main(["report", run_dir.name, "--results", str(tmp_path / "results"), "--out", str(out)]) == 0
    assert out.read_text() == path.read_text()
    assert cli.main(["report", "nope", "--results", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert "no run 'nope'" in err and run_dir.name in err and err.count("\n") == 1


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


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium) to load the page")
def test_chromium_loads_the_page_without_errors_or_network(report, tmp_path):
    control = tmp_path / "control.html"
    control.write_text('<!DOCTYPE html><html><body><img src="http://127.0.0.1:9/x.png"></body></html>')
    _, requested, _ = chromium(control, tmp_path)
    assert requested == ["http://127.0.0.1:9/x.png"]  # the check sees a page's request
    path, _ = report
    log, requested, screenshot = chromium(path, tmp_path)
    assert requested == []
    for marker in CONSOLE_MARKERS:
        assert marker not in log, [line for line in log.splitlines() if marker in line]
    picture = matplotlib.image.imread(screenshot)
    assert picture.shape[:2] == (2400, 1280) and picture[..., :3].std() > 0.05
