"""Pipeline bench at paper resolution: per-stage times, per-pose cost, scaling, peak memory.

A simulated vessel pose at 3856 x 2764 (30 frames per camera) is rendered once and copied
to make archives of 1, 2, 4 and 8 poses (the per-pose work does not depend on the content).
The archive carries the true calibration as calib/calibration.yml, so the bench times the
per-pose stages, not board detection. Each archive runs in a fresh process, every stage
function called in DAG order (ingest, decode, calibrate, rectify, match_coarse, match_fine,
fill, triangulate) with the threaded dask scheduler over the poses, config.yaml's
parameters and precise mode. Figures:

* from ingested zarr to the per-pose PLY, seconds per pose (target <= 3 s on 2 cores);
* from the archive's PNG files (ingest included), seconds per pose (target <= 8 s);
* peak memory (the worker process's own high-water mark, VmHWM; target <= 6 GB);
* time per pose for 1, 2, 4, 8 poses (target: within 15 % of each other);
* CPU seconds per stage (all threads), since on a shared machine the wall clock also counts
  other people's work;
* the same DAG through snakemake as ``slscan run`` runs it, up to the PLYs, once per pose
  count: every stage a job in its own process, seconds per job from the rules'
  ``benchmark:`` files. This is what a user waits for: each job also pays its process start
  and imports (~0.4-0.7 s, most of it zarr, dask and numpy) and its stores' opening, about
  a second a job in all, once per archive, so a lone pose pays it in full.

What the profiles of each stage showed (cProfile at paper resolution), and what was done:
store writes/reads were zstd-3 + bitshuffle (now lz4 through blosc, byte shuffle for
multi-byte values); every numpy temporary was a fresh kernel mapping (a third of the CPU time
was the kernel's: glibc now reuses freed memory, slscan.parallel); rectify gathered with
np.take (now cv2.remap fetches the four neighbours exactly, and one lookup per camera serves
every pose); triangulate computed normals in float64 with np.delete/np.concatenate tangents
(now float32 component planes) and reprojected through an (H, W, 3) float64 matmul (now one
4 x 4 matrix, row + column terms); one pose ran one task (ingest, decode and rectify now run
a task per pose and camera); every stage imported dask.distributed (~0.6 s) to look for a
client (a named local scheduler is now passed as its function). Then: fill and triangulate
ran one task per pose, so one pose used one core; they now run a small graph per pose
(slscan.parallel.map_graphs: read, row bands with a halo, the writes side by side), and the
match stages read both cameras side by side. fill computed the gap bounds of every pixel
with image-sized accumulate and gather passes (now per run of hole pixels, 0.61 -> 0.11 s);
triangulate's normals streamed a dozen image-sized temporaries through memory (now a few
rows at a time, in cache: 0.61 -> 0.35 s) and its NaN masking ran on the whole (H, W, 3)
grid in one task (now per band); the match stages decompressed the white frame they never
use (and match_coarse the row coordinate). Then: rectify carried the contrast and the row
code's reasons, which no later stage reads, and blended the white frame with the exact
float weights that only coordinates need (now cv2.remap's bilinear mode: it is a gray
level); its lookup kept every pixel's four bilinear corners and weights (a third of a GB a
camera, built even for calibrate's check, which remaps labels only: now built per band of
32 rows as the blend goes, in the CPU cache, the same bytes), and calibrate built a lookup
per checked pose (now one per camera); the epipolar check sorted 64-bit labels three times
a pose (now a 16-bit key sorted once per camera, the groups summed from it, same results);
zarr compared every chunk
with the fill value before writing it (now every chunk is written); triangulate's normals
ran over the empty columns beside the part (now over the span that has points, same
bytes); decode ran two threads inside each of the stage's two tasks a pose (now one). Then:
rectify re-read every pose's labels in a task of its own for the epipolar check (now each
camera task summarises its labels as it writes them, and the pose's check compares the two
summaries; calibrate's check likewise); blosc's bit shuffle of 1-byte values runs without
SIMD (codes and flags are now stored unshuffled, as small and ~6-12x faster; gray levels
shuffled as pixel pairs); decode stored its integer contrast as float32 (now in the frames'
dtype); triangulate reprojected the whole grid in one task and joined its bands into
whole-pose arrays before writing (now each band reprojects its rows, the arrays are written
a chunk of rows at a time and the PLY from the bands' vertices: 0.25 GB less memory a pose);
match_fine threaded each pose's row bands inside its task while the poses already filled the
cores (now one thread when several poses run). Then: the kernel's time was mostly zeroing
huge pages (clear_page under folio_zero_user: 39 % of a lone decode stage's CPU samples):
numpy asks for transparent huge pages for large arrays, and on the bench's virtual machine
those come from the free 2 MB blocks the host has taken back (now not asked for; the decode
stage of one pose, run alone: system CPU ~1.2 -> ~0.65 s, wall ~2.1 -> ~1.6 s). Then:
calibrate wrote the rect -> raw lookup maps (170 MB raw, once per archive, most of a lone
pose's calibrate stage after its check; now rectify rebuilds them from the matrices, ~45-90 ms
a camera, the same bytes); every array's attributes were a second write of its zarr.json
(~5 ms an array, in each stage's serial start; now set at creation); a lone pose's decode
ran its two cameras side by side, each first touching its own ~0.5 GB (now one after the
other on both cores: peak ~1.08 -> ~0.8 GB). Then: triangulate stored every pose's points
and normals twice, as (H, W, 3) grids in its store and in the PLY (now in the PLY only; the
grids were 54 of the store's 59 MB a pose, and merge reads the PLYs); it gathered whole points
with fancy indexing and filled the PLY's vertices a column at a time (now np.take and two
(n, 3) copies: 42 -> 19 ms a band); the epipolar check's code summary sorted every valid
pixel (now the codes' runs along the rows, ~5x fewer, with the same integer sums: about half
the time). Then: OpenCV split every call of a task again over its own pool of threads, on
cores the tasks already filled (rectify's remaps, 32 rows at a time: ~40 % more CPU for no
shorter wall time; now one OpenCV thread in a stage's process); the rect -> raw lookup kept a
masked copy of both maps beside them and rounded its nearest-pixel map in numpy (now the
maps as given, masked per band, and cv2.convertMaps), and calibrate's check, which remaps
labels only, built bilinear weights for no float map (~0.05 s a camera; calibrate with one
pose ~0.6 -> ~0.4 s); rectify read all of a camera's maps and then remapped them, holding
both (now a group at a time: a lone pose's peak ~1.13 -> ~0.85 GB). What is left of a lone
pose's extra time is not the first touch of memory (a second pass in the same process, its
heap already grown, is no faster) but the work two poses or more share or overlap: a lone
pose's serial parts (decode's frames read and maps written, triangulate's PLY written, ~0.27 s
for 98 MB into fresh page cache) leave a core idle, and each camera's lookup, calibrate's check
and each stage's setting-up are paid by one pose. Then: decode's per-pixel pass and its
coordinates, and match_fine, worked over the whole width of every band, though the vessel
leaves ~60 % of a 256-row band dark (now over the columns from a band's first to its last
pixel with data, slscan.spans, the same bytes: one paper-size camera's decode ~1.15-1.44 ->
~1.0 CPU s). Then: a lone pose decoded its cameras one after the other, so each camera's frame
read and map write left a core idle (now side by side, a task each: the decode stage of one
pose 2.75 -> 2.45 s, 8 paired runs; peak ~0.86 -> ~1.1 GB). Then: the calibrate stage built its
two cameras' rect -> raw maps one after the other, on the one OpenCV thread of a stage's
process, in its serial start (now side by side: ~0.08 -> ~0.045 s, the same bytes).

Usage: python bench/pipeline.py [--poses 1 2 4 8] [--width 3856 --height 2764] [--repeat 3]
Writes bench/out/pipeline.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path


from common import WORK, peak_rss_gb, simulated, table, with_true_calibration, write_json

STAGES = ["ingest", "decode", "calibrate", "rectify", "match_coarse", "match_fine", "fill", "triangulate"]


def make_archive(base: Path, n: int) -> Path:
    """``n`` copies of the base archive's pose, with the true calibration as a file."""
    def copy_poses(tmp):
        for i in range(n):
            shutil.copytree(base / "poses" / "pose00", tmp / "poses" / f"pose{i:02d}")
    return with_true_calibration(base, base.parent / f"{base.name}-x{n}", copy_poses)


def worker(archive: Path, results: Path) -> dict:
    """Run every stage function in order in this process; seconds per stage and peak RSS."""
    import importlib
    from slscan.config import load_config
    cfg = load_config(Path(__file__).resolve().parents[1] / "config.yaml")
    work = results / "work"
    shutil.rmtree(results, ignore_errors=True)
    work.mkdir(parents=True)
    s = {k: work / f"{k}.zarr" for k in STAGES}
    io = {
        "ingest": ({"archive": archive}, {"store": s["ingest"]}, {}),
        "decode": ({"ingest": s["ingest"]}, {"store": s["decode"]}, cfg["decode"]),
        "calibrate": ({"ingest": s["ingest"], "decode": s["decode"]},
                      {"store": s["calibrate"], "yml": results / "calibration.yml"}, cfg["calibrate"]),
        "rectify": ({"decode": s["decode"], "calibrate": s["calibrate"], "ingest": s["ingest"]},
                    {"store": s["rectify"]}, {"mode": "precise"}),
        "match_coarse": ({"rectify": s["rectify"], "calibrate": s["calibrate"]}, {"store": s["match_coarse"]},
                         cfg["match"]),
        "match_fine": ({"rectify": s["rectify"], "coarse": s["match_coarse"]}, {"store": s["match_fine"]},
                       {**cfg["match"], "mode": "precise"}),
        "fill": ({"fine": s["match_fine"], "rectify": s["rectify"]}, {"store": s["fill"]}, cfg["fill"]),
        "triangulate": ({"fill": s["fill"], "fine": s["match_fine"], "rectify": s["rectify"],
                         "calibrate": s["calibrate"]}, {"store": s["triangulate"], "clouds": results / "clouds"},
                        cfg["triangulate"]),
    }
    from slscan.parallel import stage_process_settings
    stage_process_settings()         # as stage_main does in each stage's own process
    times, cpu = {}, {}
    for stage in STAGES:
        mod = importlib.import_module(f"slscan.steps.{stage}")
        t, c = time.perf_counter(), time.process_time()
        mod.run(*io[stage])
        times[stage] = time.perf_counter() - t
        cpu[stage] = time.process_time() - c
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return {"seconds": times, "cpu_seconds": cpu, "cpu_system_s": usage.ru_stime,
            "peak_rss_gb": peak_rss_gb()}


def through_snakemake(archive: Path, results: Path) -> dict:
    """The DAG as ``slscan run`` runs it, up to the per-pose PLYs: every stage a snakemake job
    in its own process (its start, imports and input digests included). Seconds per job, from
    the rules' ``benchmark:`` files."""
    from argparse import Namespace
    from slscan.archive import archive_name
    from slscan.cli import _snakemake_cmd
    shutil.rmtree(results, ignore_errors=True)
    work = results / archive_name(archive)
    a = Namespace(archives=[str(archive)], results=str(results), config=None, cores=2,
                  mode="precise", scheduler=None, dry_run=False, forceall=True)
    r = subprocess.run(_snakemake_cmd(a, [str(work / "work" / "triangulate.zarr")]),
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    return {st: float((work / "benchmarks" / f"{st}.tsv").read_text().splitlines()[1].split("\t")[0])
            for st in STAGES}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--width", type=int, default=3856)
    ap.add_argument("--height", type=int, default=2764)
    ap.add_argument("--repeat", type=int, default=3, help="runs per pose count; the fastest is kept")
    ap.add_argument("--worker", nargs=2, metavar=("ARCHIVE", "RESULTS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(Path(a.worker[0]), Path(a.worker[1]))))
        return
    base = simulated("vessel", width=a.width, height=a.height, poses=1, board_views=0)
    archives = {n: make_archive(base, n) for n in a.poses}
    runs, totals = {}, {n: [] for n in a.poses}
    # Each pose count runs --repeat times, the counts interleaved; the run with the least
    # total time is kept (as timeit does). On a virtual machine the first touch of memory
    # a process gets back from the host sometimes costs seconds of system time, whichever
    # run meets it; every total is printed and written.
    for rep in range(a.repeat):
        for n in a.poses:
            r = subprocess.run([sys.executable, __file__, "--worker", str(archives[n]), str(WORK / f"pipeline-x{n}")],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(r.stderr[-3000:])
            run = json.loads(r.stdout.strip().splitlines()[-1])
            total = sum(run["seconds"].values())
            totals[n].append(total)
            if n not in runs or total < sum(runs[n]["seconds"].values()):
                runs[n] = run
            print(f"{n} pose(s), run {rep + 1}: {total:.1f} s in all ({run['cpu_system_s']:.1f} s of it "
                  f"system CPU), peak {run['peak_rss_gb']:.2f} GB", flush=True)
    # once per pose count: what a user waits for, each stage in a process of its own
    jobs = {n: through_snakemake(archives[n], WORK / f"pipeline-x{n}-snakemake") for n in a.poses}
    rows = [[st] + [runs[n]["seconds"][st] / n for n in a.poses] for st in STAGES]
    per_pose_png = {n: sum(runs[n]["seconds"].values()) / n for n in a.poses}
    per_pose_zarr = {n: sum(v for k, v in runs[n]["seconds"].items() if k != "ingest") / n for n in a.poses}
    rows.append(["from zarr (per pose)"] + [per_pose_zarr[n] for n in a.poses])
    rows.append(["from PNG (per pose)"] + [per_pose_png[n] for n in a.poses])
    rows.append(["peak memory (GB)"] + [runs[n]["peak_rss_gb"] for n in a.poses])
    print(f"\n{a.width} x {a.height}, seconds per pose by stage (threaded dask over poses, 2 cores)")
    print(table(rows, ["stage"] + [f"{n} pose(s)" for n in a.poses]))
    spread = (max(per_pose_zarr.values()) - min(per_pose_zarr.values())) / min(per_pose_zarr.values())
    # CPU seconds (user + system, all threads): on a shared machine the wall clock also
    # counts other people's work; CPU time says what this code costs
    print("\nCPU seconds per pose by stage (all threads; wall / CPU near 0.5 = both cores busy)")
    print(table([[st] + [runs[n]["cpu_seconds"][st] / n for n in a.poses] for st in STAGES],
                ["stage"] + [f"{n} pose(s)" for n in a.poses]))
    smk_zarr = {n: sum(v for k, v in jobs[n].items() if k != "ingest") / n for n in a.poses}
    smk_png = {n: sum(jobs[n].values()) / n for n in a.poses}
    print("\nThrough snakemake (slscan run's DAG up to the PLYs, one run): seconds per pose by job, "
          "each stage's process start, imports and input digests included")
    print(table([[st] + [jobs[n][st] / n for n in a.poses] for st in STAGES]
                + [["from zarr (per pose)"] + [smk_zarr[n] for n in a.poses],
                   ["from PNG (per pose)"] + [smk_png[n] for n in a.poses]],
                ["job"] + [f"{n} pose(s)" for n in a.poses]))
    print(f"load average during the runs: {os.getloadavg()[0]:.1f} (1 min, {os.cpu_count()} cores)")
    print(f"scaling: per-pose time from zarr varies by {100 * spread:.0f} % over {a.poses} poses")
    write_json("pipeline", {"size": [a.width, a.height], "runs": runs, "per_pose_from_zarr_s": per_pose_zarr,
                            "per_pose_from_png_s": per_pose_png, "scaling_spread": spread,
                            "total_s_every_run": totals,
                            "snakemake_job_s": jobs, "snakemake_per_pose_from_zarr_s": smk_zarr,
                            "snakemake_per_pose_from_png_s": smk_png,
                            "load_average_1min": os.getloadavg()[0]})


if __name__ == "__main__":
    main()
