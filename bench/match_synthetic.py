"""Matching speed and accuracy on ray-cast synthetic rectified poses (tests/match_scene.py).

Runs the coarse match, the precise fine match (1 thread for the CPU time, then 2 threads) and
the paper's SSD fine match on a small test pose and on one paper-resolution pose
(3856 x 2764), and prints a table (coarse and precise: best of 3 runs); writes
bench/out/match_synthetic.json. Usage: ``python bench/match_synthetic.py [--no-paper-full]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from match_scene import matchable, scene  # noqa: E402

from slscan import match, reasons  # noqa: E402


def _timed(fn, *args, repeat=1, **kw):
    """Result, wall seconds and CPU seconds, best of ``repeat`` runs (the CPU time shows the
    cost on a busy machine)."""
    walls, cpus = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn(*args, **kw)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return out, min(walls), min(cpus)


def _stats(s, disp, why, rng):
    m = matchable(s, *rng)
    ok = m & (why == reasons.VALID)
    err = (disp - s["disparity"])[ok]
    occ = s["lit"] & ~s["seen_by_right"] & (s["left"]["reason"] == reasons.VALID)
    return {"coverage": float(ok.sum() / m.sum()), "rms_px": float(np.sqrt(np.mean(err ** 2))),
            "frac_err_gt_1px": float(np.mean(np.abs(err) > 1)),
            "occluded_rejected": float(np.mean(why[occ] != reasons.VALID)) if occ.any() else None}


def run_case(name, w, h, noise, paper=True):
    k = w / 480.0  # scale the test rig's focal length with the image
    s = scene(w=w, h=h, f=600.0 * k, noise=noise, frames=paper)
    rng = (60.0 * k, 160.0 * k)
    row = {"case": name, "size": [w, h], "coord_noise_projector_px": noise}
    (cd, cr), row["coarse_s"], row["coarse_cpu_s"] = _timed(
        match.match_coarse, s["left"], s["right"], *rng, repeat=3)
    row["coarse"] = _stats(s, cd, cr, rng)
    (d, _, why), row["precise_s"], row["precise_cpu_s"] = _timed(
        match.match_fine, s["left"], s["right"], (cd, cr), threads=1, repeat=3)
    row["precise"] = _stats(s, d, why, rng)
    (d2, _, _), row["precise_2threads_s"], _ = _timed(
        match.match_fine, s["left"], s["right"], (cd, cr), threads=2, repeat=3)
    assert np.array_equal(d, d2, equal_nan=True)
    row["load_avg_1min"] = os.getloadavg()[0]
    if paper:
        (d, _, why), row["paper_s"], row["paper_cpu_s"] = _timed(
            match.match_fine, s["left"], s["right"], (cd, cr), mode="paper")
        row["paper"] = _stats(s, d, why, rng)
    row["stripe_camera_px"] = match.stripe_size(s["left"])[0]
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-paper-full", action="store_true",
                    help="skip the (slow) SSD match at 3856 x 2764")
    args = ap.parse_args(argv)
    rows = [run_case("test size", 480, 360, 0.05),
            run_case("paper size", 3856, 2764, 0.01, paper=not args.no_paper_full)]
    print(f"{'case':<11} {'size':>11} {'stage':<8} {'wall s':>7} {'cpu s':>7} {'cover':>6} "
          f"{'rms px':>7} {'>1px':>7} {'occ rej':>7}")
    for r in rows:
        for stage in ("coarse", "precise", "paper"):
            if stage not in r:
                continue
            st = r[stage]
            occ = "-" if st["occluded_rejected"] is None else f"{st['occluded_rejected']:.4f}"
            print(f"{r['case']:<11} {r['size'][0]:>5}x{r['size'][1]:<5} {stage:<8} "
                  f"{r[stage + '_s']:7.2f} {r[stage + '_cpu_s']:7.2f} {st['coverage']:6.4f} "
                  f"{st['rms_px']:7.3f} "
                  f"{st['frac_err_gt_1px']:7.4f} {occ:>7}")
        print(f"{r['case']:<11} precise with 2 threads: {r['precise_2threads_s']:.2f} s wall; "
              f"coarse + precise (2 threads) {r['coarse_s'] + r['precise_2threads_s']:.2f} s wall "
              f"(best of 3; load average {r['load_avg_1min']:.1f} on {os.cpu_count()} cores)")
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "match_synthetic.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
