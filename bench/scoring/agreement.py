"""How far the methods of a run agree with each other: the comparison that remains without ground truth.

On a real recording nothing says which reconstruction is right, so, as
thesis chapter 5 does, the methods are compared with each other: every
method's volumes against every other method's (and against the truth where a
dataset has one, which shows whether agreement with, say, RLD predicts
agreement with the truth), and the velocity each recovers against the
reference's. Written once per run, after its jobs, into the run folder:

- ``agreement.csv``: dataset, instant, method, reference, ``ssim`` and
  ``nrmse`` of the method's volume against the reference's (each normalised
  by its own percentiles, :mod:`bench.scoring.normalise`) over the voxels where
  either shows a beamlet (:func:`support`), computed on the stored
  ≤ 64³ artifact volumes (:func:`bench.store.results.downsample`, the same for
  every method); ``velocity_diff_pct``: RMS difference of u between the
  method's and the reference's beamlet velocities over the slices valid in
  both, % of the reference's largest |u|, for the pair instant → instant + 1
  (NaN on the last instant).
- ``recovered_velocity.csv``: dataset, method, pair, beamlet, z_um, u_um_s,
  v_um_s, valid: the velocity each method recovers (the velocity metric's
  slices where the truth is known, :mod:`bench.scoring.recovered_velocity` where it
  is not), and the exact velocity as method ``truth``.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.ndimage import binary_dilation

from bench.scoring.normalise import normalise_pair
from bench.scoring.quality import nrmse, volume_ssim
from bench.store.reader import StoredJob, StoredRun
from bench.store.results import ResultStore

AGREEMENT_FILE = "agreement.csv"
SUPPORT_LEVEL = 0.1  # of the normalised intensity: the beamlet-mask metric's level
VELOCITY_FILE = "recovered_velocity.csv"
TRUTH = "truth"
AGREEMENT_COLUMNS = ["dataset", "instant", "method", "reference", "ssim", "nrmse", "velocity_diff_pct"]
VELOCITY_COLUMNS = ["dataset", "method", "pair", "beamlet", "z_um", "u_um_s", "v_um_s", "valid"]


def support(a: np.ndarray, b: np.ndarray, level: float = SUPPORT_LEVEL) -> np.ndarray:
    """Voxels where either normalised volume exceeds ``level``, grown by one voxel: the beamlets either shows.

    Agreement is scored there, as the beamlet-mask metric is: over the whole volume the empty background
    dominates, and a z-smear would agree with every method."""
    return binary_dilation((a > level) | (b > level), iterations=1)


def _velocities(job: StoredJob, dataset: str, method: str) -> pd.DataFrame:
    """The beamlet velocities a job recovered (and, from the velocity metric, the exact ones as ``truth``)."""
    measured, recovered = job.table("velocity"), job.table("recovered_velocity")
    if measured is not None:
        table = measured[(measured["source"] == "recon") & measured["has_beamlet"]]
        exact = table.assign(method=TRUTH, u_um_s=table["true_u_um_s"], v_um_s=table["true_v_um_s"], valid=True)
        table = pd.concat([table.assign(method=method), exact], ignore_index=True)
    elif recovered is not None:
        table = recovered.assign(method=method)
    else:
        return pd.DataFrame(columns=VELOCITY_COLUMNS)
    return table.assign(dataset=dataset)[VELOCITY_COLUMNS + (["x0_um", "y0_um"] if "x0_um" in table else [])]


def _velocity_difference(method: pd.DataFrame, reference: pd.DataFrame, pair: int) -> float:
    """RMS of u(method) − u(reference) over slices both measured validly in ``pair``, % of the reference's max |u|.

    Beamlets are matched by their axis positions (the nearest reference beamlet in x, y at each slice)."""
    if not len(method) or not len(reference):
        return float("nan")
    ours = method[(method["pair"] == pair) & method["valid"]]
    theirs = reference[(reference["pair"] == pair) & reference["valid"]]
    if not len(ours) or not len(theirs):
        return float("nan")
    differences = []
    for z, slab in ours.groupby("z_um"):
        other = theirs[np.isclose(theirs["z_um"], z)]
        if not len(other):
            continue
        if "x0_um" in slab and "x0_um" in other:
            distance = np.hypot(slab["x0_um"].to_numpy()[:, None] - other["x0_um"].to_numpy()[None, :],
                                slab["y0_um"].to_numpy()[:, None] - other["y0_um"].to_numpy()[None, :])
            nearest = distance.argmin(axis=1)
            close = distance[np.arange(len(slab)), nearest] <= 100.0  # µm: about a beamlet width
            matched = other["u_um_s"].to_numpy()[nearest][close]
            differences.append(slab["u_um_s"].to_numpy()[close] - matched)
        else:
            merged = slab.merge(other, on="beamlet", suffixes=("", "_ref"))
            differences.append((merged["u_um_s"] - merged["u_um_s_ref"]).to_numpy())
    differences = np.concatenate(differences) if differences else np.array([])
    scale = float(np.abs(theirs["u_um_s"]).max())
    if not differences.size or scale <= 0:
        return float("nan")
    return float(100 * np.sqrt(np.mean(differences**2)) / scale)


def agreement_tables(run_dir: Path, table: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(agreement, recovered velocity) of every dataset of a run's result ``table`` (ok jobs only)."""
    run = StoredRun(Path(run_dir))
    rows, velocities = [], []
    ok = table[table["status"] == "ok"] if len(table) else table
    for dataset, jobs in ok.groupby("dataset", sort=True):
        first = jobs.drop_duplicates("method").set_index("method")["job_key"]
        volumes, speeds = {}, {}
        for method, key in first.items():
            job = run.job(str(key))
            volumes[method] = job.intensities("recon")
            truth = job.intensities(TRUTH)
            if truth is not None:
                volumes.setdefault(TRUTH, truth)
            found = _velocities(job, str(dataset), str(method))
            speeds[method] = found[found["method"] == method]
            if (found["method"] == TRUTH).any():
                speeds.setdefault(TRUTH, found[found["method"] == TRUTH])
        velocities += list(speeds.values())
        names = [n for n in volumes if volumes[n] is not None]
        n_instants = min(len(volumes[n]) for n in names) if names else 0
        for instant in range(n_instants):
            last = instant == n_instants - 1
            for a, b in combinations(names, 2):  # one normalisation and support per pair, both directions
                va, vb = normalise_pair(volumes[a][instant], volumes[b][instant], "percentile")
                mask = support(va, vb)
                ssim = volume_ssim(va, vb, mask=mask)
                for (method, v), (reference, r) in (((a, va), (b, vb)), ((b, vb), (a, va))):
                    if method == TRUTH:  # the truth is a reference, never compared itself
                        continue
                    rows.append({"dataset": dataset, "instant": instant, "method": method, "reference": reference,
                                 "ssim": ssim, "nrmse": nrmse(v, r, mask),
                                 "velocity_diff_pct": float("nan") if last else _velocity_difference(
                                     speeds.get(method, pd.DataFrame()), speeds.get(reference, pd.DataFrame()),
                                     instant)})
    velocity = [v for v in velocities if len(v)]
    return (pd.DataFrame(rows, columns=AGREEMENT_COLUMNS), pd.concat(velocity, ignore_index=True) if velocity else
            pd.DataFrame(columns=VELOCITY_COLUMNS))


def write_agreement(run_dir: Path, table: pd.DataFrame) -> tuple[Path, Path]:
    """Write ``agreement.csv`` and ``recovered_velocity.csv`` of a run into ``run_dir`` (atomically)."""
    agreement, velocity = agreement_tables(run_dir, table)
    store = ResultStore(Path(run_dir))
    return store.write_run_table(AGREEMENT_FILE, agreement), store.write_run_table(VELOCITY_FILE, velocity)


def default_reference(methods: list[str]) -> str | None:
    """The reference a comparison without truth uses: RLD (thesis chapter 5) when it ran, else the first method."""
    return "rld" if "rld" in methods else (methods[0] if methods else None)


def agreement_text(agreement: pd.DataFrame, reference: str | None = None) -> str:
    """Per dataset, each method against ``reference`` (default :func:`default_reference`) at its worst instant."""
    if not len(agreement):
        return ""
    lines = []
    for dataset, rows in agreement.groupby("dataset", sort=True):
        chosen = reference or default_reference(sorted(set(rows["reference"]) - {TRUTH}))
        against = rows[rows["reference"] == chosen]
        if not len(against):
            continue
        lines.append(f"{dataset}: agreement with {chosen} (worst instant; velocity: RMS difference, % of its max |u|)")
        for method, m in against.groupby("method", sort=True):
            lines.append(f"  {method:<16} SSIM {m['ssim'].min():.4f}  NRMSE {m['nrmse'].max():.4f}  "
                         f"velocity {m['velocity_diff_pct'].max():.2f} %")
    return "\n".join(lines)
