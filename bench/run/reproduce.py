"""``python -m bench reproduce thesis``: the cases behind thesis Tables 4.4-4.6, run and set beside the thesis.

The target ``thesis`` is three jobs of the normal run machinery
(:func:`bench.run.plan.make_plan`, :func:`bench.run.runner.run`): the hash field on
Poiseuille (Table 4.4) and on the turbulent channel (Table 4.5), both
instants from one network, and the Fourier field on Poiseuille (Table 4.6,
against the hash). The normal report of the run gets one more section that
puts the thesis' SSIM, PSNR, MSE, FWHM and training time beside ours, with
the difference, and says where the conditions differ.

Profiles:

* ``medium`` (default): 2 × 2 binned images, 128³ evaluation grids (12 µm
  voxels) and the ``medium`` profiles of the two methods (shorter training,
  signal-weighted sampling, a small Fourier network; see ``methods/hash.py``,
  ``methods/fourier.py`` and docs/thesis.md); about 30 min on 2 CPU cores.
* ``paper``: the thesis' settings (binning 1, 256³, 4000 iterations of
  2048 rays × 64 samples, the 12 × 400 Fourier network): hours on a CPU, for
  ``--device cuda`` or a cluster.
"""

from __future__ import annotations

import argparse
import html
import json
import math
from dataclasses import dataclass, fields
from typing import Any

import pandas as pd

from bench.core import registry as plugin_registry
from bench.core.errors import BenchError
from bench.neural.train import check_device
from bench.run.plan import Job, Plan, make_plan
from bench.run.runner import run

TARGETS = ("thesis",)
PROFILES = ("medium", "paper")
# What the medium profile sets outside the two methods (their own "medium" profiles hold the rest).
MEDIUM_ASSIGNMENTS = ("problem.binning=2", "poiseuille.grid=128", "turbulent.grid=128")
# (method, dataset) pairs of the thesis' synthetic results: Tables 4.4, 4.5 (hash) and 4.6 (hash vs Fourier).
THESIS_CASES = (("hash", "poiseuille"), ("hash", "turbulent"), ("fourier", "poiseuille"))
THESIS_HARDWARE = "one NVIDIA RTX 5040 GPU (§4.4)"
SECTION_TITLE = "Thesis Tables 4.4-4.6 beside this run"


@dataclass(frozen=True)
class ThesisFigure:
    """One number of the thesis: ``quantity`` (a result column) of ``method`` on ``dataset`` at ``instant``.

    ``instant`` is None for per-job quantities (training time). ``truth`` is
    the thesis' reference value where it gives one (FWHM of its ground truth).
    ``value`` is in the unit of the result column: SSIM 1, MSE of the
    [0, 1]-normalised volumes, PSNR dB, FWHM µm, training time s.
    """

    method: str
    dataset: str
    instant: int | None
    quantity: str
    value: float
    source: str
    truth: float | None = None


def _figures() -> tuple[ThesisFigure, ...]:
    """The thesis' figures for the synthetic cases (seed document, chapter 4)."""
    out: list[ThesisFigure] = []
    tables = {
        # Table 4.4 (Poiseuille, hash) = the hash columns of Table 4.6
        ("hash", "poiseuille"): ("Table 4.4", {"ssim": (0.9795, 0.9672), "mse": (0.000411, 0.000698),
                                               "psnr_db": (33.87, 31.56)}),
        ("hash", "turbulent"): ("Table 4.5", {"ssim": (0.9606, 0.9416), "mse": (0.003074, 0.003373),
                                              "psnr_db": (25.12, 24.72)}),
        ("fourier", "poiseuille"): ("Table 4.6", {"ssim": (0.9603, 0.9571), "mse": (0.003127, 0.002742),
                                                  "psnr_db": (25.05, 25.62)}),
    }
    for (method, dataset), (source, values) in tables.items():
        for quantity, per_instant in values.items():
            for instant, value in enumerate(per_instant):
                out.append(ThesisFigure(method, dataset, instant, quantity, value, source))
    # FWHM of the reconstruction (and of the thesis' own reference), µm: §4.2.3 / Fig. 4.9 at z = −700, 0, 700 µm;
    # §4.3.2 / Fig. 4.12 at z = 0 (its z = 453 µm has no column here).
    poiseuille = {0: ((91, 90), (90, 90), (91, 90)), 1: ((96, 97), (103, 95), (95, 97))}
    for instant, widths in poiseuille.items():
        for z, (value, truth) in zip((-700, 0, 700), widths):
            out.append(ThesisFigure("hash", "poiseuille", instant, f"fwhm_um_z{z}", value, "§4.2.3, Fig. 4.9", truth))
    for instant, (value, truth) in {0: (91, 91), 1: (95, 96)}.items():
        out.append(ThesisFigure("hash", "turbulent", instant, "fwhm_um_z0", value, "§4.3.2, Fig. 4.12", truth))
    # Training time of 4000 iterations, s (§4.4.3, Fig. 4.14d); none is given for the turbulent case.
    out.append(ThesisFigure("hash", "poiseuille", None, "wall_s", 696.0, "§4.4.3, Fig. 4.14(d)"))
    out.append(ThesisFigure("fourier", "poiseuille", None, "wall_s", 13481.0, "§4.4.3, Fig. 4.14(d)"))
    return tuple(out)


THESIS_FIGURES = _figures()
LABELS = {"ssim": "SSIM", "mse": "MSE", "psnr_db": "PSNR (dB)", "wall_s": "training time (s)",
          "fwhm_um_z-700": "FWHM at z = −700 µm (µm)", "fwhm_um_z0": "FWHM at z = 0 µm (µm)",
          "fwhm_um_z700": "FWHM at z = 700 µm (µm)"}


@dataclass(frozen=True)
class CasePlan(Plan):
    """A :class:`Plan` whose jobs are the listed (method, dataset) ``cases``, not every combination."""

    cases: tuple[tuple[str, str], ...] = ()

    def jobs(self) -> list[Job]:
        return [job for job in super().jobs() if (job.method.name, job.dataset.name) in self.cases]

    def inputs(self) -> dict[str, Any]:
        return {**super().inputs(), "cases": [list(c) for c in self.cases]}


def check_request(target: str, profile: str, device: str) -> None:
    """Raise :class:`BenchError` for an unknown target or profile, or a device this machine lacks."""
    if target not in TARGETS:
        raise BenchError(f"unknown reproduce target {target!r}; available: {', '.join(TARGETS)}")
    if profile not in PROFILES:
        raise BenchError(f"reproduce has no profile {profile!r}; available: {', '.join(PROFILES)}")
    check_device(device)


def thesis_plan(profile: str = "medium", device: str = "cpu", assignments: list[str] | None = None,
                registry: plugin_registry.Registry | None = None) -> CasePlan:
    """The plan of :data:`THESIS_CASES` for ``profile`` (medium or paper) on ``device``, plus ``--set`` lines."""
    check_request("thesis", profile, device)
    lines = [*(MEDIUM_ASSIGNMENTS if profile == "medium" else ()), *(assignments or [])]
    plan = make_plan(registry or plugin_registry.default_registry(),
                     methods=",".join(dict.fromkeys(m for m, _ in THESIS_CASES)),
                     datasets=",".join(dict.fromkeys(d for _, d in THESIS_CASES)),
                     profile=profile, assignments=lines, device=device)
    return CasePlan(**{f.name: getattr(plan, f.name) for f in fields(plan)}, cases=THESIS_CASES)


# ------------------------------------------------------------------ comparison
def _ours(table: pd.DataFrame, figure: ThesisFigure) -> tuple[float, float]:
    """(our value, our truth value) of ``figure`` in a result table (NaN where absent)."""
    rows = table[(table["method"] == figure.method) & (table["dataset"] == figure.dataset)]
    if "status" in rows:
        rows = rows[rows["status"] == "ok"]
    if figure.instant is not None:
        rows = rows[rows["instant"] == figure.instant]
    if not len(rows) or figure.quantity not in rows:
        return math.nan, math.nan
    truth_column = figure.quantity.replace("fwhm_um", "fwhm_truth_um")
    truth = float(rows[truth_column].iloc[0]) if figure.quantity.startswith("fwhm") and truth_column in rows \
        else math.nan
    return float(rows[figure.quantity].iloc[0]), truth


def comparison(table: pd.DataFrame) -> pd.DataFrame:
    """The thesis' figures beside a result table's: one row per :data:`THESIS_FIGURES` entry.

    Columns: method, dataset, instant, quantity, source, thesis, ours,
    difference (ours − thesis), ratio (ours / thesis), thesis_truth and
    our_truth (the ground truth's FWHM, µm, where the thesis gives it).
    Values missing from ``table`` are NaN.
    """
    rows = []
    for figure in THESIS_FIGURES:
        ours, truth = _ours(table, figure)
        rows.append({"method": figure.method, "dataset": figure.dataset, "instant": figure.instant,
                     "quantity": figure.quantity, "source": figure.source, "thesis": figure.value,
                     "ours": ours, "difference": ours - figure.value, "ratio": ours / figure.value,
                     "thesis_truth": math.nan if figure.truth is None else float(figure.truth),
                     "our_truth": truth})
    return pd.DataFrame(rows)


def conditions(table: pd.DataFrame, profile: str) -> list[str]:
    """Where this run's conditions differ from the thesis', one sentence each."""
    notes = []
    devices = sorted({str(d) for d in table.get("device", pd.Series(dtype=str)).dropna()})
    threads = sorted({int(t) for t in table.get("threads", pd.Series(dtype=float)).dropna()})
    where = ", ".join(devices) or "unknown device"
    if threads:
        where += f" ({', '.join(map(str, threads))} threads)"
    notes.append(f"Hardware: this run on {where}; the thesis on {THESIS_HARDWARE}. Training times compare "
                 "machines as well as methods.")
    if profile == "medium":
        notes.append("Profile medium: images binned 2 × 2 and 128³ evaluation grids (12 µm voxels; thesis: full "
                     "resolution, 256³, 6 µm), shorter training with signal-weighted ray and depth sampling, and "
                     "a small Fourier network instead of the thesis' 12 × 400 (docs/thesis.md). Its training "
                     "times are not the thesis' 4000 iterations.")
    images = {(str(params.get("preset", "?")), str(params.get("renderer", "?")), params.get("blur_sigma_px"))
              for params in map(json.loads, table.get("dataset_params", pd.Series(dtype=str)).dropna().unique())}
    if any(renderer != "montecarlo" for _, renderer, _ in images):
        shown = ", ".join(f"preset {p} ({r} renderer)" for p, r, _ in sorted(images, key=str))
        notes.append(f"Images: {shown}; the thesis rendered them by Monte Carlo splatting, with its sampling "
                     "noise (--set poiseuille.preset=thesis --set turbulent.preset=thesis reproduces that).")
    smoothing = sorted({float(s) for _, renderer, s in images if renderer == "montecarlo" and s is not None})
    if smoothing:
        notes.append(f"Monte Carlo images smoothed by a Gaussian of σ = {', '.join(f'{s:g}' for s in smoothing)} "
                     "px: the thesis' generator smooths its images (Appendix 1) but gives no σ (docs/imaging.md).")
    if (table.get("dataset", pd.Series(dtype=str)) == "turbulent").any():
        notes.append("Turbulence: a synthetic divergence-free channel field fitted to the Lee & Moser profiles "
                     "(docs/decisions.md), not the JHTDB channel5200 cutout of the thesis; the thesis' turbulent "
                     "Δt is 0.026 convective units, ours the dataset's times_s.")
    notes.append("FWHM: the thesis reads it from its Figs. 4.9 and 4.12; ours is the fwhm metric at z = −700, 0 "
                 "and 700 µm (the thesis' turbulent z = 453 µm has no column).")
    return notes


def _number(value: float, quantity: str) -> str:
    if not math.isfinite(value):
        return "–"
    if quantity == "mse":
        return f"{value:.3g}"
    if quantity == "ssim":
        return f"{value:.4f}"
    return f"{value:.4g}" if abs(value) < 100 else f"{value:.0f}"


def comparison_html(frame: pd.DataFrame, notes: list[str]) -> str:
    """HTML body of the report section: the side-by-side table (from :func:`comparison`) and the notes."""
    head = ("case", "instant", "quantity", "thesis", "ours", "ours − thesis", "ours / thesis",
            "truth (thesis / ours)", "source")
    lines = ["<table><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr></thead><tbody>"]
    for r in frame.itertuples(index=False):
        q = str(r.quantity)
        instant = "–" if r.instant is None or (isinstance(r.instant, float) and math.isnan(r.instant)) \
            else f"t{int(r.instant)}"
        truth = (f"{_number(r.thesis_truth, q)} / {_number(r.our_truth, q)}"
                 if math.isfinite(r.thesis_truth) else "")
        ratio = f"{r.ratio:.3f}" if math.isfinite(r.ratio) else "–"
        difference = _number(r.difference, q) if math.isfinite(r.difference) else "–"
        cells = (f"{r.method} on {r.dataset}", instant, LABELS.get(q, q), _number(r.thesis, q), _number(r.ours, q),
                 difference, ratio, truth, str(r.source))
        lines.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    lines.append("</tbody></table>")
    lines.append("<h3>Conditions</h3><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    return "".join(lines)


def comparison_text(frame: pd.DataFrame) -> str:
    """The side-by-side table as plain text (printed by the command)."""
    shown = frame.assign(instant=[("–" if i is None or (isinstance(i, float) and math.isnan(i)) else f"t{int(i)}")
                                  for i in frame["instant"]])
    shown = shown[["method", "dataset", "instant", "quantity", "thesis", "ours", "difference", "source"]]
    return shown.to_string(index=False, float_format=lambda v: f"{v:.4g}")


# ----------------------------------------------------------------------- CLI
def cli_reproduce(args: argparse.Namespace) -> int:
    """``python -m bench reproduce thesis [--profile medium|paper] [--device cpu|cuda]``: 0, or 1 if a job failed."""
    from bench.report.page import write_report

    check_request(args.target, args.profile, args.device)
    plan = thesis_plan(args.profile, args.device, args.set)
    outcome = run(plan, out=args.out, data_root=args.data, progress=not args.quiet)
    frame = comparison(outcome.table)
    print(f"run {plan.run_id}: {len(outcome.computed)} job(s) computed, {len(outcome.reused)} reused, "
          f"{len(outcome.skipped)} already stored")
    print(comparison_text(frame))
    section = (SECTION_TITLE, comparison_html(frame, conditions(outcome.table, args.profile)))
    path = write_report(outcome.run_dir, progress=not args.quiet, extra_sections=[section])
    print(f"report: {path}")
    return 1 if outcome.failed else 0
