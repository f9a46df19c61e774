"""Benchmark the simulator: wall time and peak memory of rendering scan archives.

Cases (each run in its own process, so that peak memory is its own):
  * medium: the vessel, 4 poses + 12 board views at 1280 x 960 (target <= 60 s on 2 cores)
  * paper:  the vessel, 1 pose at the paper's 3856 x 2764, no board views

Usage: python bench/simulate.py [--case NAME] [--keep DIR]
Prints a table and writes bench/out/simulate.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = {
    "medium": {"workpiece": "vessel", "width": 1280, "height": 960, "poses": 4,
               "board_views": 12, "seed": 1},
    "paper": {"workpiece": "vessel", "width": 3856, "height": 2764, "poses": 1,
              "board_views": 0, "seed": 1},
}


def run_case(name: str, keep: str | None) -> dict:
    from slscan.sim import simulate

    spec = CASES[name]
    root = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="slscan-bench-"))
    t0, c0 = time.perf_counter(), time.process_time()
    out = simulate(root / name, spec)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    truth = sum(f.stat().st_size for f in out.with_name(out.name + ".truth").rglob("*") if f.is_file())
    if not keep:
        shutil.rmtree(root)
    return {"case": name, "spec": spec, "seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2),
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "archive_mb": round(size / 2 ** 20, 1), "truth_mb": round(truth / 2 ** 20, 1),
            "cpus": os.cpu_count()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=sorted(CASES), help="run one case in this process")
    ap.add_argument("--keep", help="write the archives under this folder and keep them")
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, args.keep)))
        return
    results = []
    for name in CASES:
        cmd = [sys.executable, __file__, "--case", name] + (["--keep", args.keep] if args.keep else [])
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.exit(f"case {name} failed:\n{proc.stderr}")
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"{'case':8} {'size':>12} {'poses':>5} {'boards':>6} {'seconds':>8} {'cpu s':>7} {'load':>5} {'peak MB':>8} {'archive MB':>10}")
    for r in results:
        s = r["spec"]
        print(f"{r['case']:8} {s['width']:>5} x {s['height']:<4} {s['poses']:>5} {s['board_views']:>6} "
              f"{r['seconds']:>8.1f} {r['cpu_seconds']:>7.1f} {r['load_avg_1min']:>5.1f} {r['peak_rss_mb']:>8.0f} {r['archive_mb']:>10.1f}")
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    (out / "simulate.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
