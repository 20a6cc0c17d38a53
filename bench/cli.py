"""Command line: ``python -m bench {geometry,datasets,list,run,sweep,report,reproduce,timeit}``.

Usage errors (:class:`bench.core.errors.BenchError`), unwritable outputs included, print one line and exit 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from bench.core.errors import BenchError
from bench.simulation.presets import COMMAND_LINE_PRESET

DATA_ROOT = Path(os.environ.get("FIMIC_BENCH_DATA", "data"))
RESULTS_ROOT = Path(os.environ.get("FIMIC_BENCH_RESULTS", "results"))
IMAGING_HELP = ("imaging preset of every dataset that does not set its own (NAME.preset): ideal, thesis, lab "
                "or low_light, docs/imaging.md (default lab: photobleached tags, sCMOS noise, the FIMic PSF, "
                "0.35 px calibration error)")
CALIBRATION_HELP = ("calibration CSV (python -m bench geometry --write FILE makes one) that renders the datasets "
                    "and is handed to the methods (default: thesis Table 2.1)")


def _geometry(args: argparse.Namespace) -> int:
    from bench.core.files import writable_file
    from bench.core.geometry import FIMicGeometry

    if args.write:
        writable_file(args.write, "calibration file", "choose another path with --write FILE")
    geometry = FIMicGeometry.from_csv(args.calibration) if args.calibration else FIMicGeometry.default()
    geometry = geometry.binned(args.binning)
    table = geometry.table()
    print(f"px_per_um = {geometry.px_per_um:.6f} ({geometry.um_per_px:.4f} µm per px), "
          f"sensor {geometry.sensor_shape[1]} × {geometry.sensor_shape[0]} px (W × H), "
          f"EI {geometry.ei_size_px} px, binning {geometry.binning}")
    print(table.to_string(index=False, float_format=lambda v: f"{v:9.4f}"))
    if args.write:
        geometry.to_csv(args.write)
        print(f"wrote {args.write}")
    return 0


def _datasets(args: argparse.Namespace) -> int:
    from bench.store import datasets as dataset_store

    if args.datasets_command == "list":
        return dataset_store.cli_list(root=args.root)
    if args.datasets_command == "verify":
        return dataset_store.cli_verify(args.name, root=args.root)
    if args.datasets_command == "import":
        from bench.store.recording import cli_import

        return cli_import(args)
    return dataset_store.cli_build(args.name, root=args.out, assignments=args.set or [], profile=args.profile,
                                   calibration=args.calibration, imaging=args.imaging, progress=not args.quiet)


def _list(args: argparse.Namespace) -> int:
    from bench.core import registry

    return registry.cli_list()


def _then_report(code: int, run_dir: Path, args: argparse.Namespace) -> int:
    if args.report:
        from bench.report import page as report

        _writable_report(report.default_report_path(run_dir))
        report.cli_report(str(run_dir), results_root=Path(args.out), out=None, progress=not args.quiet)
    return code


def _writable_report(path: Path) -> None:
    from bench.core.files import writable_file

    writable_file(path, "report file", "choose another with 'report --out FILE' (or set $FIMIC_BENCH_REPORTS)")


def _run(args: argparse.Namespace) -> int:
    from bench.run import runner

    return _then_report(*runner.cli_run(args), args)


def _sweep(args: argparse.Namespace) -> int:
    from bench.run import sweep

    return _then_report(*sweep.cli_sweep(args), args)


def _report(args: argparse.Namespace) -> int:
    from bench.report import page as report
    from bench.store.reader import find_run

    _writable_report(args.out if args.out is not None else report.default_report_path(
        find_run(args.run, args.results)))
    return report.cli_report(args.run, results_root=args.results, out=args.out)


def _reproduce(args: argparse.Namespace) -> int:
    from bench.run import reproduce

    return reproduce.cli_reproduce(args)


def _timeit(args: argparse.Namespace) -> int:
    from bench.run import timing

    return timing.cli_timeit(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m bench",
        description="FIMic-Bench: classical tomography vs neural fields for volumetric MTV.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("geometry", help="print the FIMic view table (tilts, a, b)")
    p.add_argument("--calibration", type=Path, help="calibration CSV (default: thesis Table 2.1)")
    p.add_argument("--binning", type=int, default=1, help="pixel binning 1, 2, 4 or 8")
    p.add_argument("--write", type=Path, help="also write the calibration CSV here")
    p.set_defaults(func=_geometry)

    p = sub.add_parser("datasets", help="build or list synthetic datasets")
    dsub = p.add_subparsers(dest="datasets_command", required=True)
    b = dsub.add_parser("build", help="build (or reuse, after verifying it) a dataset")
    b.add_argument("name", help="dataset plug-in name, e.g. poiseuille or turbulent")
    b.add_argument("--profile", choices=("quick", "paper"), default="quick",
                   help="quick: the 64³ grid 'run --profile quick' uses (default); paper: the thesis' 256³")
    b.add_argument("--out", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    b.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a dataset parameter, e.g. seed=3 (or turbulent.seed=3)")
    b.add_argument("--calibration", type=Path, help=CALIBRATION_HELP)
    b.add_argument("--imaging", default=COMMAND_LINE_PRESET, help=IMAGING_HELP)
    b.add_argument("--quiet", action="store_true", help="no progress display")
    ls = dsub.add_parser("list", help="list available dataset plug-ins and built entries")
    ls.add_argument("--root", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    v = dsub.add_parser("verify", help="check every file of built entries against its recorded content hash")
    v.add_argument("name", nargs="?", help="an entry (folder name or path) or a dataset plug-in (default: all)")
    v.add_argument("--root", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    from bench.store.recording import add_import_parser

    add_import_parser(dsub, DATA_ROOT)
    p.set_defaults(func=_datasets)

    p = sub.add_parser("list", help="list every method, dataset and metric plug-in with its parameters")
    p.set_defaults(func=_list)

    p = sub.add_parser("run", help="run methods on datasets and store metrics")
    p.add_argument("--methods", default=None,
                   help="comma-separated method names (default: all, the baselines backprojection, zsmear and "
                        "constant included)")
    p.add_argument("--datasets", default="poiseuille,turbulent,stagnation_jet,tilted",
                   help="comma-separated dataset names (default: the four default cases)")
    p.add_argument("--profile", choices=("quick", "paper"), default="quick")
    p.add_argument("--set", action="append", metavar="PLUGIN.KEY=VALUE",
                   help="override a parameter, e.g. sart.iterations=20 or poiseuille.seed=3")
    p.add_argument("--out", type=Path, default=RESULTS_ROOT, help=f"results folder (default {RESULTS_ROOT})")
    p.add_argument("--data", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    p.add_argument("--views", default=None, help="view subset, e.g. '9,10,11' or '1-6,9' (default: all 19)")
    p.add_argument("--device", default="cpu", help="torch device for neural methods: cpu or cuda")
    p.add_argument("--calibration", type=Path, help=CALIBRATION_HELP)
    p.add_argument("--imaging", default=COMMAND_LINE_PRESET, help=IMAGING_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--workers", type=int, default=1, help="parallel jobs in a local process pool (default 1)")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="run every job N times, each repetition redrawing the camera noise, the calibration error "
                        "and the method's seed; the leaderboard then gives medians, 95%% bootstrap intervals and "
                        "ties (default 1)")
    p.add_argument("--wide", action="store_true",
                   help="print every result column in the leaderboard with its full heading (default: the "
                        "headline columns with short labels, within 100 columns)")
    p.add_argument("--report", action="store_true",
                   help="write the HTML report of the run at the end, to OUT/reports/<run-id>/index.html")
    p.set_defaults(func=_run)

    p = sub.add_parser("sweep", help="run a study file (studies/*.toml) as independent jobs")
    p.add_argument("study", type=Path, help="study file, e.g. studies/views.toml")
    p.add_argument("--profile", choices=("quick", "paper"), default="quick")
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=int, default=1, help="parallel jobs (local processes or Ray tasks)")
    p.add_argument("--address", default=None, help="Ray cluster address host:port (default: start a local one)")
    p.add_argument("--cpus-per-job", type=float, default=1.0, help="CPUs each Ray task declares")
    p.add_argument("--device", default="cpu", help="torch device for neural methods: cpu or cuda")
    p.add_argument("--calibration", type=Path, help=CALIBRATION_HELP)
    p.add_argument("--imaging", default=COMMAND_LINE_PRESET, help=IMAGING_HELP)
    p.add_argument("--out", type=Path, default=RESULTS_ROOT, help=f"results folder (default {RESULTS_ROOT})")
    p.add_argument("--data", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument("--report", action="store_true",
                   help="write the HTML report of the sweep at the end, to OUT/reports/<run-id>/index.html")
    p.set_defaults(func=_sweep)

    p = sub.add_parser("report", help="write the self-contained HTML report of a run or sweep")
    p.add_argument("run", nargs="?", default="latest", help="run id (a folder of --results) or 'latest'")
    p.add_argument("--results", type=Path, default=RESULTS_ROOT, help=f"results folder (default {RESULTS_ROOT})")
    p.add_argument("--out", type=Path, default=None,
                   help="HTML file to write (default RESULTS/reports/<run-id>/index.html, RESULTS the folder that "
                        "holds the run; $FIMIC_BENCH_REPORTS/<run-id>/index.html when that is set)")
    p.set_defaults(func=_report)

    p = sub.add_parser("reproduce", help="run the cases of thesis Tables 4.4-4.6 and report them beside the thesis")
    p.add_argument("target", help="what to reproduce: thesis")
    p.add_argument("--profile", default="medium",
                   help="medium (binning 2, 128³, about 30 min on 2 cores; default) or paper (the thesis' settings)")
    p.add_argument("--device", default="cpu", help="torch device for the neural fields: cpu or cuda")
    p.add_argument("--set", action="append", metavar="PLUGIN.KEY=VALUE",
                   help="override a parameter, e.g. poiseuille.preset=thesis")
    p.add_argument("--out", type=Path, default=RESULTS_ROOT, help=f"results folder (default {RESULTS_ROOT})")
    p.add_argument("--data", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=_reproduce)

    p = sub.add_parser("timeit", help="time a method's iterations N times on a quick dataset: median, spread, load")
    p.add_argument("method", help="method plug-in name, e.g. rld or hash")
    p.add_argument("--dataset", default="poiseuille", help="dataset plug-in name (default poiseuille)")
    p.add_argument("--repeat", type=int, default=5, help="timed reconstructions, after one warm-up (default 5)")
    p.add_argument("--iterations", type=int, default=3, help="iterations per reconstruction (default 3)")
    p.add_argument("--imaging", default=COMMAND_LINE_PRESET, help=IMAGING_HELP)
    p.add_argument("--profile", choices=("quick", "paper"), default="quick")
    p.add_argument("--data", type=Path, default=DATA_ROOT, help=f"dataset cache folder (default {DATA_ROOT})")
    p.add_argument("--quiet", action="store_true", help="no progress display while the dataset is built")
    p.set_defaults(func=_timeit)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished work is stored; run the same command again to resume", file=sys.stderr)
        return 130
