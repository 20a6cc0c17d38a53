"""The matplotlib figures of the run report, each returned as PNG bytes.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg
canvas (no pyplot state, no display needed). Volumes are indexed [z, y, x]
on an :class:`bench.core.problem.EvalGrid` and already normalised to [0, 1], so
every figure of volumes shares one colour scale. Each series is named by a
job label and drawn in its method's colour (:func:`method_colour`), the same
in every figure and every report; the jobs of one method that differ in their
parameters (a sweep) get shades of that colour (:func:`variant_colour`).
"""

from __future__ import annotations

import hashlib
import io
import math
import textwrap
from dataclasses import dataclass, field
from typing import Callable, Collection, Mapping, Sequence

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LightSource, hsv_to_rgb, to_hex, to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from skimage.measure import marching_cubes

from bench.core.columns import Column
from bench.core.problem import EvalGrid

DPI = 90
TRUTH_COLOUR = "black"
TRUTH_PANEL_COLOUR = "#808080"
ISO_LEVELS = (0.5, 0.65, 0.8)  # fractions of the normalised intensity
# The built-in methods' colours (tab10 without its grey, kept for the truth); others: method_colour.
METHOD_COLOURS = {
    "rld": "#1f77b4", "sart": "#ff7f0e", "mart": "#2ca02c", "hash": "#d62728", "fourier": "#9467bd",
    "backprojection": "#8c564b", "zsmear": "#e377c2", "constant": "#bcbd22",
}
DATASET_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
LABELLED_POINTS = 16  # the time-against-quality figure names its points up to this many


def method_colour(method: str) -> str:
    """The colour of ``method`` in every figure and report: fixed for the built-in methods, else a hue,
    saturation and value derived from a hash of the name (``#rrggbb``)."""
    if method in METHOD_COLOURS:
        return METHOD_COLOURS[method]
    h, s, v = hashlib.sha256(method.encode("utf-8")).digest()[:3]
    return to_hex(hsv_to_rgb((h / 256, 0.55 + 0.35 * s / 255, 0.55 + 0.3 * v / 255)))


def variant_colour(colour: str, k: int, n: int) -> str:
    """Shade ``k`` of ``n`` of ``colour``: from 40 % towards black (k = 0) to 40 % towards white; the colour
    itself when n = 1."""
    if n <= 1:
        return to_hex(colour)
    t = 0.8 * k / (n - 1) - 0.4
    rgb = np.asarray(to_rgb(colour))
    return to_hex(rgb + t * (1.0 - rgb) if t > 0 else rgb * (1.0 + t))


@dataclass(frozen=True)
class Panel:
    """A normalised volume (values in [0, 1], indexed [z, y, x]) with its label and colour."""

    label: str
    volume: np.ndarray
    colour: str


def _log_axis(axis) -> None:
    """Ticks of a log-scaled axis (call after plotting) written as plain numbers, without minor labels: at 1,
    2 and 5 × 10ⁿ over at most two decades of data, else at most eight powers of ten."""
    lo, hi = axis.get_data_interval()
    narrow = lo > 0 and math.isfinite(hi / lo) and hi / lo <= 100
    axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)) if narrow else LogLocator(numticks=8))
    axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(NullFormatter())


def wrap_label(label: str, width: int = 22) -> str:
    """A job label broken into lines of at most ``width`` characters, at its parameters' commas and before
    the ``[`` of its swept values, so that titles of neighbouring panels do not overlap."""
    return textwrap.fill(label.replace("[", " [", 1).replace(",", ", "), width, break_long_words=True)


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes."""
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    return buffer.getvalue()


def _index(grid: EvalGrid, axis: str, value_um: float) -> int:
    """Index of the voxel centre along ``axis`` nearest ``value_um``."""
    return int(np.argmin(np.abs(grid.axis_um(axis) - value_um)))


SLICE_COLUMNS = 5  # panels per row of the slice figure: about 230 px each on a 1400 px page


def slices(panels: Sequence[Panel], grid: EvalGrid, *, z_um: float, y_um: float) -> bytes:
    """XY slice at ``z_um`` above the XZ slice at ``y_um`` of each panel's volume, at most
    :data:`SLICE_COLUMNS` panels a row (more wrap onto further pairs of rows), titles wrapped.

    Every panel uses the colour scale [0, 1] of one shared colour bar.
    """
    (x0, x1), (y0, y1), (z0, z1) = grid.bounds_um
    iz, iy = _index(grid, "z", z_um), _index(grid, "y", y_um)
    columns = min(len(panels), SLICE_COLUMNS)
    groups = math.ceil(len(panels) / columns)
    fig = Figure(figsize=(2.6 * columns + 1.0, 6.2 * groups))
    axes = fig.subplots(2 * groups, columns, squeeze=False)
    image = None
    for k, panel in enumerate(panels):
        group, column = divmod(k, columns)
        top, bottom, volume = axes[2 * group, column], axes[2 * group + 1, column], panel.volume
        image = top.imshow(volume[iz], origin="lower", extent=(x0, x1, y0, y1), vmin=0, vmax=1, cmap="magma")
        bottom.imshow(volume[:, iy, :], origin="lower", extent=(x0, x1, z0, z1), vmin=0, vmax=1, cmap="magma")
        top.set_title(wrap_label(panel.label), fontsize=8, color=panel.colour)
        top.set_xlabel("x (µm)", fontsize=8)
        bottom.set_xlabel("x (µm)", fontsize=8)
        for ax in (top, bottom):
            ax.tick_params(labelsize=7)
    for group in range(groups):
        axes[2 * group, 0].set_ylabel(f"y (µm), XY at z = {grid.axis_um('z')[iz]:.0f} µm", fontsize=8)
        axes[2 * group + 1, 0].set_ylabel(f"z (µm), XZ at y = {grid.axis_um('y')[iy]:.0f} µm", fontsize=8)
    for ax in axes.ravel()[2 * columns * (groups - 1):]:
        if not ax.has_data():
            ax.set_visible(False)
    fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8 / groups, label="normalised intensity")
    return png(fig)


@dataclass(frozen=True)
class Series:
    """One job's tidy table for a line figure, its label and colour."""

    label: str
    colour: str
    table: pd.DataFrame


@dataclass(frozen=True)
class ProfileCurve(Series):
    """One job's x-profiles (columns ``z_um``, ``x_um``, ``recon``) and its FWHM per depth (µm)."""

    fwhm_um: Mapping[float, float]


def profiles(curves: Sequence[ProfileCurve], truth: pd.DataFrame | None, truth_fwhm_um: Mapping[float, float],
             depths_um: Sequence[float]) -> bytes:
    """x-profiles through the central beamlet at each depth, the truth dashed; one legend below the panels,
    outside the plotted data, names each curve with its FWHM at every depth."""
    fig = Figure(figsize=(4.2 * len(depths_um), 3.0))
    axes = fig.subplots(1, len(depths_um), squeeze=False)[0]
    handles = []
    for k, (ax, z) in enumerate(zip(axes, depths_um)):
        if truth is not None:
            rows = truth[truth["z_um"] == z]
            line, = ax.plot(rows["x_um"], rows["truth"], "--", color=TRUTH_COLOUR)
            if not k:
                handles.append((line, f"truth: {_fwhm_list(truth_fwhm_um, depths_um)}"))
        for curve in curves:
            rows = curve.table[curve.table["z_um"] == z]
            line, = ax.plot(rows["x_um"], rows["recon"], "-", color=curve.colour)
            if not k:
                handles.append((line, f"{curve.label}: {_fwhm_list(curve.fwhm_um, depths_um)}"))
        ax.set_title(f"z = {z:g} µm", fontsize=9)
        ax.set_xlabel("x (µm)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised intensity", fontsize=8)
    depths = ", ".join(f"{z:g}" for z in depths_um)
    fig.legend([h for h, _ in handles], [t for _, t in handles], loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=min(len(handles), 3), fontsize=7, title=f"FWHM at z = {depths} µm", title_fontsize=7)
    fig.tight_layout()
    return png(fig)


def _fwhm_list(fwhm_um: Mapping[float, float], depths_um: Sequence[float]) -> str:
    """``92 / 91 / 92 µm``: the FWHM (µm) at each depth, ``—`` where undefined."""
    return " / ".join(_fwhm_text(fwhm_um.get(z)).removesuffix(" µm") for z in depths_um) + " µm"


def _fwhm_text(value: float | None) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.0f} µm"


def isosurfaces(panels: Sequence[Panel], grid: EvalGrid, levels: Sequence[float] = ISO_LEVELS) -> bytes:
    """Isosurfaces (marching cubes) of each normalised volume: one row per volume, one column per level, each
    panel about 400 px wide with its x, y and z axes labelled in µm.

    Each surface is opaque, in its panel's colour, shaded by a light from the
    upper left, so that nested levels do not blend into one another.
    """
    (x0, x1), (y0, y1), (z0, z1) = grid.bounds_um
    origin = np.array([grid.axis_um(a)[0] for a in "zyx"])
    spacing = tuple(grid.spacing_um[::-1])  # (dz, dy, dx)
    light = LightSource(azdeg=315, altdeg=45)
    fig = Figure(figsize=(4.4 * len(levels), 4.0 * len(panels)))
    for row, panel in enumerate(panels):
        for col, level in enumerate(levels):
            ax = fig.add_subplot(len(panels), len(levels), row * len(levels) + col + 1, projection="3d")
            volume = panel.volume
            if volume.min() < level < volume.max():
                vertices, faces, _, _ = marching_cubes(volume, level, spacing=spacing)
                xyz = (vertices + origin)[:, ::-1]
                ax.add_collection3d(Poly3DCollection(xyz[faces], facecolors=panel.colour, edgecolor="none",
                                                     shade=True, lightsource=light))
            else:
                ax.text2D(0.5, 0.5, f"no voxel crosses level {level:g}", transform=ax.transAxes, ha="center",
                          fontsize=8, color="#a00")
            ax.set_xlim(x0, x1)
            ax.set_ylim(y0, y1)
            ax.set_zlim(z0, z1)
            ax.set_box_aspect((x1 - x0, y1 - y0, z1 - z0), zoom=0.85)
            ax.set_title(f"{wrap_label(panel.label, 40)}: level {level:g}", fontsize=9, color=panel.colour)
            for axis, name in zip((ax.xaxis, ax.yaxis, ax.zaxis), "xyz"):
                axis.set_major_locator(MaxNLocator(4))
                axis.set_label_text(f"{name} (µm)", fontsize=8)
                axis.labelpad = 2
            ax.tick_params(labelsize=7, pad=0)
    fig.subplots_adjust(left=0.02, right=0.96, bottom=0.02, top=0.97, wspace=0.05, hspace=0.12)
    return png(fig)


INSTANT_STYLES = ("-", "--", ":", "-.")


DIAGNOSTICS = {"residual": "relative residual ‖b − Ax‖/‖b‖", "loss": "training loss"}
"""The methods' own diagnostics (history columns) and their axis labels: classical methods report the relative
projection residual, neural fields their training loss; each gets its own row of the convergence figure."""


def convergence(series: Sequence[Series], columns: Sequence[Column]) -> bytes:
    """The methods' own diagnostics (top rows, log axes: the residual and the training loss each on its own
    axis) and each of ``columns`` (the engine's scores of the reported iterates) against iteration (left)
    and wall time (s, right).

    Each table holds ``instant``, ``iteration``, ``wall_s``, ``residual`` or
    ``loss`` where the method reports one, and the scored columns; instants
    differ by line style, a per-pair column is drawn once (instant 0).
    Iterations use a symmetric-log axis (iteration 0, the start volume, is
    kept), wall time a log axis.
    """
    used = {diagnostic_column(s.table) for s in series}
    rows: list[Column | str] = [name for name in DIAGNOSTICS if name in used] + list(columns)
    fig = Figure(figsize=(10.5, 0.6 + 2.6 * len(rows)))
    axes = fig.subplots(len(rows), 2, squeeze=False)
    instants: set[int] = set()
    for row, column in enumerate(rows):
        name = column if isinstance(column, str) else column.name
        per_instant = isinstance(column, str) or column.scope == "instant"
        for col, x_name in enumerate(("iteration", "wall_s")):
            ax = axes[row, col]
            for s in series:
                if name not in s.table or (isinstance(column, str) and diagnostic_column(s.table) != name):
                    continue
                groups = s.table.groupby("instant")
                for instant, points in groups:
                    if not per_instant and instant != min(groups.groups):
                        continue
                    points = points[["iteration", "wall_s", name]].dropna()
                    if x_name == "wall_s":
                        points = points[points["wall_s"] > 0]
                    if not len(points):
                        continue
                    instants.add(int(instant))
                    style = INSTANT_STYLES[int(instant) % len(INSTANT_STYLES)]
                    ax.plot(points[x_name], points[name], style, color=s.colour,
                            marker="." if len(points) < 30 else None)
            if x_name == "iteration":
                ax.set_xscale("symlog", linthresh=1)
                ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
            else:
                ax.set_xscale("log")
                _log_axis(ax.xaxis)
            if isinstance(column, str):
                ax.set_yscale("log")
                _log_axis(ax.yaxis)
            ax.set_ylabel(DIAGNOSTICS[column] if isinstance(column, str) else _axis_label(column), fontsize=8)
            ax.set_xlabel("iteration" if x_name == "iteration" else "wall time (s)", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3, which="both")
    handles = [Line2D([], [], color=s.colour, label=s.label) for s in series]
    handles += [Line2D([], [], color="black", ls=INSTANT_STYLES[i % len(INSTANT_STYLES)], label=f"t{i}")
                for i in sorted(instants)]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=7)
    fig.tight_layout()
    return png(fig)


def _axis_label(column: Column) -> str:
    """``label [unit]`` and which way is better."""
    better = {"higher": " (higher is better)", "lower": " (lower is better)"}.get(column.better, "")
    return column.heading + better


def diagnostic_column(table: pd.DataFrame) -> str | None:
    """The :data:`DIAGNOSTICS` column the history has (``residual`` or ``loss``), None without one."""
    return next((c for c in DIAGNOSTICS if c in table and table[c].notna().any()), None)


@dataclass(frozen=True)
class Point:
    """One job of the time-against-quality figure: wall time (s) and its values by column name."""

    label: str
    dataset: str
    colour: str
    baseline: bool
    wall_s: float
    values: Mapping[str, float]
    intervals: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    """(low, high) of a value's 95 % interval over repetitions by column name (time included), drawn as an
    error bar where finite."""


def _error_bar(value: float, interval: tuple[float, float] | None) -> np.ndarray | None:
    """The (2, 1) distances below and above ``value`` of a finite ``interval`` around it, else None."""
    if interval is None or not all(math.isfinite(v) for v in interval):
        return None
    low, high = interval
    return np.array([[max(value - low, 0.0)], [max(high - value, 0.0)]])


def time_quality(points: Sequence[Point], time_column: Column, columns: Sequence[Column]) -> bytes:
    """Wall time (log axis) against each of ``columns``, one panel each: colour per method, marker per
    dataset, baselines hollow, each point labelled when there are at most :data:`LABELLED_POINTS`. A point
    without a finite value is left out of that panel; a y axis spanning more than a factor 10 of positive
    values is logarithmic."""
    datasets = list(dict.fromkeys(p.dataset for p in points))
    markers = {d: DATASET_MARKERS[i % len(DATASET_MARKERS)] for i, d in enumerate(datasets)}
    fig = Figure(figsize=(5.6 * len(columns) + 2.0, 4.2))
    axes = fig.subplots(1, len(columns), squeeze=False)[0]
    for ax, column in zip(axes, columns):
        shown = [p for p in points if math.isfinite(p.values.get(column.name, math.nan))
                 and math.isfinite(p.wall_s) and p.wall_s > 0]
        for p in shown:
            ax.scatter(p.wall_s, p.values[column.name], s=60, marker=markers[p.dataset], linewidths=1.6,
                       facecolors="none" if p.baseline else p.colour, edgecolors=p.colour, zorder=3)
            xerr = _error_bar(p.wall_s, p.intervals.get(time_column.name))
            yerr = _error_bar(p.values[column.name], p.intervals.get(column.name))
            if xerr is not None or yerr is not None:
                ax.errorbar(p.wall_s, p.values[column.name], xerr=xerr, yerr=yerr, fmt="none", ecolor=p.colour,
                            elinewidth=1.0, capsize=2.5, zorder=2)
            if len(points) <= LABELLED_POINTS:
                ax.annotate(p.label, (p.wall_s, p.values[column.name]), xytext=(5, 4), textcoords="offset points",
                            fontsize=7, color=p.colour)
        values = np.array([p.values[column.name] for p in shown])
        if len(values) and values.min() > 0 and values.max() / values.min() > 10:
            ax.set_yscale("log")
            _log_axis(ax.yaxis)
        ax.set_xscale("log")
        _log_axis(ax.xaxis)
        ax.margins(0.12)
        ax.set_xlabel(_axis_label(time_column), fontsize=8)
        ax.set_ylabel(_axis_label(column), fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3, which="both")
    handles = []
    for label, colour, baseline in dict.fromkeys((p.label, p.colour, p.baseline) for p in points):
        handles.append(Line2D([], [], ls="", marker="o", ms=7, mew=1.6, color=colour,
                              markerfacecolor="none" if baseline else colour,
                              label=f"{label} (baseline)" if baseline else label))
    handles += [Line2D([], [], ls="", marker=markers[d], ms=7, color="grey", label=f"dataset {d}") for d in datasets]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7,
               title="hollow: baseline (the floor)", title_fontsize=7)
    fig.tight_layout()
    return png(fig)


VELOCITY_UNITS = ((1e6, "m/s"), (1e3, "mm/s"), (1.0, "µm/s"))  # (µm/s per unit, name), largest first


def velocity_unit(max_abs_um_s: float) -> tuple[float, str]:
    """The unit of a velocity axis whose largest magnitude is ``max_abs_um_s`` (µm/s): the largest of
    :data:`VELOCITY_UNITS` that is at most that magnitude (µm/s for zero or non-finite), as (µm/s per unit,
    name)."""
    return next(((f, n) for f, n in VELOCITY_UNITS if math.isfinite(max_abs_um_s) and max_abs_um_s >= f),
                VELOCITY_UNITS[-1])


def _valid(table: pd.DataFrame) -> pd.Series:
    """The table's ``valid`` flags as booleans (all valid without the column)."""
    return table["valid"].astype(bool) if "valid" in table else pd.Series(True, index=table.index)


def velocity(series: Sequence[Series], truth_volume: pd.DataFrame | None, analytic: pd.DataFrame | None,
             coordinate: Callable[[np.ndarray], np.ndarray], coordinate_label: str) -> bytes:
    """Streamwise velocity u against depth per beamlet: each method, the truth volume's estimate, the flow.

    Tables hold ``beamlet``, ``z_um``, ``u_um_s`` (µm/s), ``valid`` (rejected
    slices are not drawn) and, when known, the beamlet's ``x0_um`` and
    ``y0_um``; ``analytic`` holds ``true_u_um_s``. ``coordinate`` maps z (µm)
    onto the abscissa. The velocity axis is in µm/s, mm/s or m/s
    (:func:`velocity_unit`) with plain tick labels; a panel names the series
    whose every slice there was rejected.
    """
    tables = [s.table for s in series] + [t for t in (truth_volume, analytic) if t is not None]
    beamlets = sorted(set().union(*(set(t["beamlet"]) for t in tables)))
    drawn = [t.loc[_valid(t), "u_um_s"] for t in [s.table for s in series] + [truth_volume] if t is not None]
    if analytic is not None:
        drawn.append(analytic["true_u_um_s"])
    magnitudes = np.abs(np.concatenate([np.asarray(d, dtype=float) for d in drawn])) if drawn else np.array([])
    finite = magnitudes[np.isfinite(magnitudes)]
    factor, unit = velocity_unit(float(finite.max()) if finite.size else 0.0)
    columns = min(3, len(beamlets))
    rows = math.ceil(len(beamlets) / columns)
    fig = Figure(figsize=(4.0 * columns, 3.2 * rows))
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    handles: dict[str, Line2D] = {}
    for ax, beamlet in zip(axes, beamlets):
        lines = []
        if analytic is not None:
            line = analytic[analytic["beamlet"] == beamlet].sort_values("z_um")
            lines += ax.plot(coordinate(line["z_um"].to_numpy()), line["true_u_um_s"] / factor, "-",
                             color=TRUTH_COLOUR, lw=1.5, label="flow (advected centre line)")
        if truth_volume is not None:
            points = truth_volume[(truth_volume["beamlet"] == beamlet) & _valid(truth_volume)]
            lines += ax.plot(coordinate(points["z_um"].to_numpy()), points["u_um_s"] / factor, "x", color="grey",
                             ms=4, label="ground-truth volumes")
        rejected = []
        for s in series:
            here = s.table[s.table["beamlet"] == beamlet]
            points = here[_valid(here)].sort_values("z_um")
            if len(here) and not len(points):
                rejected.append(s.label)
            lines += ax.plot(coordinate(points["z_um"].to_numpy()), points["u_um_s"] / factor, ".-",
                             color=s.colour, ms=3, lw=0.8, label=s.label)
        handles.update({line.get_label(): line for line in lines})
        if rejected:
            empty = not any(len(line.get_xdata()) for line in lines)
            ax.text(0.5 if empty else 0.02, 0.5 if empty else 0.03,
                    "every slice rejected:\n" + "\n".join(wrap_label(r, 40) for r in rejected), fontsize=7,
                    ha="center" if empty else "left", va="center" if empty else "bottom", transform=ax.transAxes,
                    color="#a00", bbox={"facecolor": "white", "edgecolor": "#a00", "alpha": 0.85})
            if empty:  # no scale to read
                ax.set_xticks([])
                ax.set_yticks([])
        first = next(t for t in tables if beamlet in set(t["beamlet"]))
        centre = first[first["beamlet"] == beamlet].iloc[0]
        where = (f" at ({centre['x0_um']:.0f}, {centre['y0_um']:.0f}) µm" if {"x0_um", "y0_um"} <= set(first)
                 else "")
        ax.set_title(f"beamlet {beamlet}{where}", fontsize=8)
        ax.set_xlabel(coordinate_label, fontsize=8)
        ax.set_ylabel(f"u ({unit})", fontsize=8)
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[len(beamlets):]:
        ax.set_visible(False)
    fig.legend(list(handles.values()), list(handles), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4,
               fontsize=7)
    fig.tight_layout()
    return png(fig)


DECADES = 100.0
"""A study axis whose positive values span at least this factor (two decades) is logarithmic, base 10."""


def _swept_x(values: Sequence, positions: Sequence[float] | None) -> tuple[np.ndarray, bool]:
    """The abscissa of a swept key's values (or their ``positions``) and whether it is numeric: numbers as
    they are, anything else as evenly spaced categories."""
    values = list(values) if positions is None else list(positions)
    numeric = all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values)
    return (np.asarray(values, dtype=float) if numeric else np.arange(len(values), dtype=float)), numeric


def _swept_axis(ax, x: np.ndarray, numeric: bool, labels: Sequence, positions: Sequence[float] | None) -> None:
    """Scale and ticks of a study's x axis (call after plotting): log₁₀ with plain tick labels over
    :data:`DECADES`, log₂ over a factor 16, else linear; ``positions`` ticked at each value, categories by
    ``labels``."""
    span = x.max() / x.min() if numeric and len(x) and x.min() > 0 else 1.0
    if span >= DECADES:
        ax.set_xscale("log")
        _log_axis(ax.xaxis)
    elif span > 16:
        ax.set_xscale("log", base=2)
    if numeric and positions is not None:
        ax.set_xticks(sorted(set(x)), [f"{v:g}" for v in sorted(set(x))])
        ax.xaxis.set_minor_formatter(NullFormatter())
    if not numeric:
        ax.set_xticks(x, [str(v) for v in labels], rotation=30, ha="right", fontsize=7)


def _interval_bars(ax, x: np.ndarray, y: np.ndarray, low: np.ndarray, high: np.ndarray, colour: str | None) -> None:
    """Error bars from ``low`` to ``high`` around ``y`` at ``x``, where all three are finite."""
    known = np.isfinite(low) & np.isfinite(high) & np.isfinite(y)
    if known.any():
        ax.errorbar(x[known], y[known], yerr=[np.maximum(y[known] - low[known], 0), np.maximum(high[known] - y[known], 0)],
                    fmt="none", ecolor=colour, capsize=3, lw=1)


def study_lines(table: pd.DataFrame, colours: Mapping[str, str], *, key: str, metric: str,
                positions: Sequence[float] | None = None, x_label: str | None = None,
                interval: tuple[pd.DataFrame, pd.DataFrame] | None = None) -> bytes:
    """``metric`` against the swept ``key``: one line per column of ``table`` (index: the key's values).

    ``positions`` (one number per index value, e.g. the number of views of a
    view subset) and ``x_label`` replace the index and the key on the x axis,
    scaled by :func:`_swept_axis`. ``interval`` (low, high tables shaped like
    ``table``) adds error bars where both bounds are finite.
    """
    fig = Figure(figsize=(6.0, 3.6))
    ax = fig.subplots()
    x, numeric = _swept_x(table.index, positions)
    for name in table.columns:
        y = table[name].to_numpy(dtype=float)
        ax.plot(x, y, "o-", color=colours.get(name), label=str(name))
        if interval is not None:
            low, high = (bound[name].to_numpy(dtype=float) for bound in interval)
            _interval_bars(ax, np.asarray(x, dtype=float), y, low, high, colours.get(name))
    _swept_axis(ax, x, numeric, list(table.index), positions)
    ax.set_xlabel(x_label or key, fontsize=8)
    ax.set_ylabel(metric, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return png(fig)


@dataclass(frozen=True)
class Line:
    """One method's line of :func:`verdict_lines`: x values (e.g. s or photons), the medians of the metric and
    the bounds of their 95 % intervals (NaN: none), in x order."""

    label: str
    colour: str
    baseline: bool
    x: Sequence[float]
    y: Sequence[float]
    low: Sequence[float]
    high: Sequence[float]


def verdict_lines(lines: Sequence[Line], *, x_label: str, metric: str, log_x: bool = True) -> bytes:
    """``metric`` against a measured x (wall time, photon budget), one line per method with its intervals as
    error bars, baselines dashed and hollow; a y axis spanning more than a factor 10 is logarithmic."""
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.subplots()
    values = []
    for line in lines:
        x, y = np.asarray(line.x, dtype=float), np.asarray(line.y, dtype=float)
        low, high = np.asarray(line.low, dtype=float), np.asarray(line.high, dtype=float)
        shown = np.isfinite(x) & np.isfinite(y) & (x > 0 if log_x else True)
        if not shown.any():
            continue
        values += list(y[shown])
        ax.plot(x[shown], y[shown], "--" if line.baseline else "-", marker="o", color=line.colour,
                markerfacecolor="none" if line.baseline else line.colour, label=line.label)
        _interval_bars(ax, x[shown], y[shown], low[shown], high[shown], line.colour)
    if log_x:
        ax.set_xscale("log")
        _log_axis(ax.xaxis)
    if values and min(values) > 0 and max(values) / min(values) > 10:
        ax.set_yscale("log")
        _log_axis(ax.yaxis)
    ax.set_xlabel(x_label, fontsize=8)
    ax.set_ylabel(metric, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return png(fig)


STUDY_PANEL_COLUMNS = 5  # panels a row of the headline study figure: about 260 px each on a 1400 px page


def study_panels(panels: Sequence[tuple[Column, pd.DataFrame]], baselines: Collection[str], *, key: str,
                 positions: Sequence[float] | None = None, x_label: str | None = None) -> bytes:
    """Small multiples: each (column, table) against the swept ``key``, one panel each, one line per column of
    the table (a method, in :func:`method_colour`, dashed when in ``baselines``); every table indexed by the
    same swept values. The x axis is scaled by :func:`_swept_axis`, a y axis whose positive values span
    :data:`DECADES` is logarithmic; non-finite values (a target never reached) are left out."""
    columns = min(len(panels), STUDY_PANEL_COLUMNS)
    rows = math.ceil(len(panels) / columns)
    fig = Figure(figsize=(2.8 * columns, 2.6 * rows + 0.4))
    axes = fig.subplots(rows, columns, squeeze=False).ravel()
    methods: dict[str, None] = {}
    for ax, (column, table) in zip(axes, panels):
        x, numeric = _swept_x(table.index, positions)
        values = np.where(np.isfinite(table.to_numpy(dtype=float)), table.to_numpy(dtype=float), np.nan)
        for k, method in enumerate(table.columns):
            methods[str(method)] = None
            ax.plot(x, values[:, k], "--" if method in baselines else "-", marker="o", ms=3, lw=1.2,
                    color=method_colour(str(method)))
        finite = values[np.isfinite(values)]
        if finite.size and finite.min() > 0 and finite.max() / finite.min() >= DECADES:
            ax.set_yscale("log")
            _log_axis(ax.yaxis)
        ax.dataLim.update_from_data_x(x, ignore=False)  # every panel spans every swept value
        ax.autoscale_view()
        _swept_axis(ax, x, numeric, list(table.index), positions)
        ax.set_title(textwrap.fill(column.heading, 30), fontsize=8)
        ax.set_ylabel({"higher": "higher is better", "lower": "lower is better"}.get(column.better, ""), fontsize=7)
        ax.set_xlabel(x_label or key, fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.grid(alpha=0.1, which="minor")
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=method_colour(m), ls="--" if m in baselines else "-", marker="o", ms=3,
                      label=f"{m} (baseline)" if m in baselines else m) for m in methods]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(len(handles), 6),
               fontsize=7)
    fig.tight_layout()
    return png(fig)


def study_heatmap(table: pd.DataFrame, *, rows: str, columns: str, metric: str) -> bytes:
    """A 2-D grid of ``metric`` (index: ``rows`` values, columns: ``columns`` values), values written in."""
    data = table.to_numpy(dtype=float)
    fig = Figure(figsize=(1.0 + 0.9 * data.shape[1], 1.0 + 0.5 * data.shape[0]))
    ax = fig.subplots()
    image = ax.imshow(data, cmap="viridis", aspect="auto")
    ax.set_xticks(range(data.shape[1]), [str(c) for c in table.columns], fontsize=7)
    ax.set_yticks(range(data.shape[0]), [str(r) for r in table.index], fontsize=7)
    ax.set_xlabel(columns, fontsize=8)
    ax.set_ylabel(rows, fontsize=8)
    finite = data[np.isfinite(data)]
    middle = (finite.min() + finite.max()) / 2 if finite.size else 0.0
    for (i, j), value in np.ndenumerate(data):
        if math.isfinite(value):
            ax.text(j, i, f"{value:.3g}", ha="center", va="center", fontsize=7,
                    color="black" if value > middle else "white")
    fig.colorbar(image, ax=ax, label=metric)
    fig.tight_layout()
    return png(fig)


def time_bars(labels: Sequence[str], seconds: Sequence[float], colours: Sequence[str]) -> bytes:
    """Horizontal bars of each job's wall time (s)."""
    fig = Figure(figsize=(6.5, 0.8 + 0.28 * len(labels)))
    ax = fig.subplots()
    y = np.arange(len(labels))
    ax.barh(y, seconds, color=colours)
    ax.set_yticks(y, labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("wall time per job (s)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return png(fig)
