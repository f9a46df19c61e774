"""The ``slscan`` command: patterns, simulate, validate, run, report, import-opencv."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from . import __version__
from .errors import SlscanError

REPO = Path(__file__).resolve().parents[2]


def _formatter(prog):
    return argparse.ArgumentDefaultsHelpFormatter(prog, max_help_position=32)


# -- patterns ---------------------------------------------------------------------------

def cmd_patterns(a) -> int:
    """Write the projector frames of a pattern set as PNG plus the matching rig.yaml block."""
    from .images import write_png
    from .patterns import make_pattern_set, render_frames
    from .rig import dump_rig, make_rig

    pset = make_pattern_set(a.width, a.height, a.bits_x, a.bits_y, a.stripe_px_x, a.stripe_px_y,
                            inverses=not a.no_inverses)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, (name, img) in enumerate(render_frames(pset).items()):
        write_png(out / f"{i:03d}_{name}.png", img)
    (out / "rig.yaml").write_text(dump_rig(make_rig(pset)))
    print(f"{len(pset.sequence)} frames ({pset.width} x {pset.height}) and rig.yaml written to {out}")
    return 0


# -- simulate ---------------------------------------------------------------------------

def cmd_simulate(a) -> int:
    """Render a scan archive and its ground truth with the virtual rig."""
    from .sim import load_scene, simulate

    spec = load_scene(a.scene)
    for key in ("width", "height", "poses", "seed", "board_views"):
        val = getattr(a, key)
        if val is not None:
            spec[key] = val
    out = simulate(Path(a.out), spec)
    print(f"archive written to {out} (ground truth in {out}.truth)")
    return 0


# -- validate ---------------------------------------------------------------------------

def cmd_validate(a) -> int:
    """Check archives against the format; one line per problem."""
    from .archive import archive_problems

    bad = 0
    for path in a.archives:
        problems = archive_problems(path, read_images=not a.quick)
        if problems:
            bad += 1
            print(f"{path}: {len(problems)} problem(s)")
            for p in problems:
                print(f"  {p}")
        else:
            print(f"{path}: valid")
    return 1 if bad else 0


# -- run / report -----------------------------------------------------------------------

def _snakemake_cmd(a, targets=None) -> list:
    snakefile = REPO / "Snakefile"
    if not snakefile.is_file():
        raise SlscanError(f"{snakefile}: the workflow is missing (slscan run needs the source checkout)")
    archives = [str(Path(p).resolve()) for p in a.archives]
    for p in archives:
        if not Path(p).exists():
            raise SlscanError(f"{p}: no such archive")
    configfile = Path(a.config) if a.config else REPO / "config.yaml"
    from .config import load_config
    overrides = {"archives": archives, "results": str(Path(a.results).resolve())}
    if getattr(a, "mode", None):
        overrides["mode"] = a.mode
    if getattr(a, "scheduler", None):
        overrides["dask"] = {"scheduler": a.scheduler}
    load_config(configfile, overrides)   # a config mistake is reported here, in one line
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(snakefile),
           "--directory", str(Path(a.results).resolve().parent),
           "--configfile", str(configfile), "--cores", str(a.cores),
           "--config", f"archives={json.dumps(archives)}",
           f"results={json.dumps(str(Path(a.results).resolve()))}"]
    if getattr(a, "mode", None):
        cmd.append(f"mode={a.mode}")
    if getattr(a, "scheduler", None):
        cmd.append(f"dask={json.dumps({'scheduler': a.scheduler})}")
    if getattr(a, "dry_run", False):
        cmd.append("--dry-run")
    if getattr(a, "forceall", False):
        cmd.append("--forceall")
    cmd += ["--rerun-incomplete", "--printshellcmds"] + (targets or [])
    return cmd


def _exclusive(results: Path):
    """Hold a lock on the results folder for this run, and clear a dead run's snakemake lock.

    The lock (flock) dies with its process, even under SIGKILL, so holding it proves that no
    other ``slscan run`` works on these results; a snakemake lock left there then belongs to
    a killed run and is removed, so that the next run simply finishes the work.
    """
    import fcntl
    results.mkdir(parents=True, exist_ok=True)
    fh = open(results / ".slscan-run.lock", "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SlscanError(f"{results}: another slscan run is working on these results; wait for it") from None
    locks = results.resolve().parent / ".snakemake" / "locks"
    return fh, locks.is_dir() and any(locks.iterdir())


def _run_locked(a, cmd) -> int:
    from .progress import run_snakemake
    import subprocess
    fh, stale = _exclusive(Path(a.results))
    try:
        if stale:
            subprocess.run(cmd + ["--unlock"], capture_output=True, text=True)
        return run_snakemake(cmd, a.archives, Path(a.results), verbose=a.verbose)
    finally:
        fh.close()


def cmd_run(a) -> int:
    """Run the pipeline DAG (snakemake) on archives."""
    return _run_locked(a, _snakemake_cmd(a))


def cmd_report(a) -> int:
    """Rebuild just the report of archives already run."""
    from .archive import archive_name
    targets = [str(Path(a.results).resolve() / archive_name(p) / "report" / "index.html") for p in a.archives]
    return _run_locked(a, _snakemake_cmd(a, targets) + ["--forcerun", "report"])


def cmd_import_opencv(a) -> int:
    """Convert a capture in OpenCV structured_light's layout into a scan archive."""
    from .importers.opencv import import_opencv
    try:
        w, h = (int(v) for v in a.projector.lower().split("x"))
    except ValueError:
        raise SlscanError(f"--projector {a.projector!r}: expected WIDTHxHEIGHT, e.g. 1280x800") from None
    res = import_opencv(a.images, a.calibration, (w, h), a.out)
    for pairing, c in res["checks"].items():
        print(f"  {pairing}: epipolar check {c['verdict']} (RMS row difference {c['rms_row_px']:.3f} px)")
    print(f"chose {res['left']} as the left camera and {res['right']} as the right; archive written to {a.out}")
    return 0


def _add_run_options(sp):
    sp.add_argument("archives", nargs="+", metavar="ARCHIVE", help="scan archive folder, .zip or .tar")
    sp.add_argument("--results", default="results", help="results folder (results/NAME/... per archive)")
    sp.add_argument("--cores", type=int, default=2, help="cores for snakemake's jobs")
    sp.add_argument("--config", default=None, help="config.yaml to use; None: the repository's")
    sp.add_argument("--verbose", action="store_true", help="show snakemake's own output")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="slscan", formatter_class=_formatter,
                                 description="Gray-code structured-light stereo scanning of workpieces.")
    ap.add_argument("--version", action="version", version=f"slscan {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sp = sub.add_parser("patterns", help=cmd_patterns.__doc__, description=cmd_patterns.__doc__,
                        formatter_class=_formatter)
    sp.add_argument("--out", required=True, help="folder for the PNG frames and rig.yaml")
    sp.add_argument("--width", type=int, default=854, help="projector width (px)")
    sp.add_argument("--height", type=int, default=480, help="projector height (px)")
    sp.add_argument("--bits-x", type=int, default=7, help="column code bits")
    sp.add_argument("--bits-y", type=int, default=7, help="row code bits (0: no row code)")
    sp.add_argument("--stripe-px-x", type=float, default=None, help="projector px per column stripe; None: width / 2**bits")
    sp.add_argument("--stripe-px-y", type=float, default=None, help="projector px per row stripe; None: height / 2**bits")
    sp.add_argument("--no-inverses", action="store_true", help="leave out the inverse patterns")
    sp.set_defaults(func=cmd_patterns)

    sp = sub.add_parser("simulate", help=cmd_simulate.__doc__, description=cmd_simulate.__doc__,
                        formatter_class=_formatter)
    sp.add_argument("--scene", default=str(REPO / "data" / "scenes" / "vessel.yaml"), help="scene spec (YAML)")
    sp.add_argument("--out", required=True, help="archive folder to write (ground truth goes to OUT.truth)")
    sp.add_argument("--width", type=int, default=None, help="camera width (px); None: the scene's")
    sp.add_argument("--height", type=int, default=None, help="camera height (px); None: the scene's")
    sp.add_argument("--poses", type=int, default=None, help="turntable poses; None: the scene's")
    sp.add_argument("--board-views", type=int, default=None, help="checkerboard views; None: the scene's")
    sp.add_argument("--seed", type=int, default=None, help="random seed; None: the scene's")
    sp.set_defaults(func=cmd_simulate)

    sp = sub.add_parser("validate", help=cmd_validate.__doc__, description=cmd_validate.__doc__,
                        formatter_class=_formatter)
    sp.add_argument("archives", nargs="+", metavar="ARCHIVE")
    sp.add_argument("--quick", action="store_true", help="check the layout only, do not decode every image")
    sp.set_defaults(func=cmd_validate)

    sp = sub.add_parser("run", help=cmd_run.__doc__, description=cmd_run.__doc__, formatter_class=_formatter)
    _add_run_options(sp)
    sp.add_argument("--mode", choices=["precise", "paper"], default=None, help="matching mode; None: config.yaml's")
    sp.add_argument("--scheduler", default=None, help="dask scheduler: threads, synchronous or tcp://host:port; None: config.yaml's")
    sp.add_argument("--dry-run", action="store_true", help="show what would run")
    sp.add_argument("--forceall", action="store_true", help="rerun every stage")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("import-opencv", help=cmd_import_opencv.__doc__, description=cmd_import_opencv.__doc__,
                        formatter_class=_formatter)
    sp.add_argument("images", metavar="IMAGES.yaml", help="OpenCV image list (sequences cam1, cam2)")
    sp.add_argument("calibration", metavar="CALIB.yml", help="OpenCV stereo calibration (T in mm)")
    sp.add_argument("--projector", required=True, help="projector size WIDTHxHEIGHT, e.g. 1280x800")
    sp.add_argument("--out", required=True, help="archive folder to write")
    sp.set_defaults(func=cmd_import_opencv)

    sp = sub.add_parser("report", help=cmd_report.__doc__, description=cmd_report.__doc__,
                        formatter_class=_formatter)
    _add_run_options(sp)
    sp.set_defaults(func=cmd_report)
    return ap


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SlscanError as e:
        print(f"slscan {args.command}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:   # e.g. an output folder that cannot be written
        print(f"slscan {args.command}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("slscan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
