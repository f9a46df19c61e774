"""Real capture: the GSoC 2015 statue (OpenCV structured_light sample data), end to end.

Reads ../shared/real/statue_front/ beside the checkout (or $SLSCAN_REAL_DATA; never copied into the repo): imports it into a scan
archive, decodes both cameras, checks and self-calibrates the calibration
(:func:`slscan.selfcal.refine_if_needed`), rectifies, matches in precise mode and
triangulates (library calls in pipeline order), then reports:

* measured points: left rectified pixels with a measured (not filled) 3D point, against the
  892,922 points of OpenCV's sample output (target >= 1.3x);
* local plane noise: median over 9 x 9 tiles (>= 90% valid) of the plane-fit RMS (target
  <= 0.15 mm; OpenCV's sample output: 0.40 mm);
* the epipolar check's RMS row difference before and after refinement (target <= 0.5 px);
* outliers: the share of measured points more than 1 / 5 mm off the least-squares plane of
  their measured 9 x 9 neighbours (themselves left out; pixels with >= 30 neighbours), and
  of points with fewer than two of their 8 neighbours within 5 mm in 3D (isolated).

Decode leaves out the finest bits whose stripes the cameras see narrower than
:data:`slscan.stripe_width.MIN_STRIPE_PX`, as the decode stage does; ``--all-bits`` keeps them.

Usage: .venv/bin/python bench/real.py [--all-bits]  (writes bench/out/real.json)
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from slscan.calibfile import read_calibration_file
from slscan.evaluate_real import plane_noise
from slscan.images import read_gray
from slscan.importers.opencv import import_opencv
from slscan.patterns import opencv_pattern_set
from slscan.stripe_width import MIN_STRIPE_PX, decode_stacks
from slscan.match import disparity_range, match_coarse, match_fine
from slscan.rectify import rectification, rectify_maps, remap_decoded
from slscan.selfcal import refine_if_needed
from slscan.triangulate import disparity_to_points

REAL = Path(os.environ.get("SLSCAN_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "real")) / "statue_front"
OPENCV_POINTS = 892_922
OPENCV_PLANE_NOISE_MM = 0.40
Z_RANGE_MM = (500.0, 6000.0)     # generous working distance of the 1.4 m-baseline rig


def off_plane_shares(points, window: int = 9, min_neighbours: int = 30) -> dict:
    """Share of points far off the plane z = a + b x + c y of their measured neighbours."""
    z = points[..., 2].astype(np.float64)
    f = np.isfinite(z)
    h, w = z.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    k = (window, window)

    def box(a):   # window sums over the neighbours, the pixel itself left out
        a = np.where(f, a, 0.0)
        return cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT) - a

    zz = np.where(f, z, 0.0)
    n, sx, sy, sz = box(np.ones_like(z)), box(xx), box(yy), box(zz)
    sxx, syy, sxy, sxz, syz = box(xx * xx), box(yy * yy), box(xx * yy), box(xx * zz), box(yy * zz)
    q = f & (n >= min_neighbours)
    a = np.stack([np.stack([n, sx, sy], -1), np.stack([sx, sxx, sxy], -1),
                  np.stack([sy, sxy, syy], -1)], -2)[q]
    coef = np.linalg.solve(a, np.stack([sz, sxz, syz], -1)[q][..., None])[..., 0]
    res = np.abs(z[q] - (coef[:, 0] + coef[:, 1] * xx[q] + coef[:, 2] * yy[q]))
    p = np.asarray(points, np.float64)
    pad = np.pad(p, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan)
    support = np.zeros((h, w), np.int8)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                support += np.linalg.norm(pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] - p, axis=-1) <= 5.0
    return {"evaluated": int(q.sum()), "off_plane_gt_1mm": float(np.mean(res > 1.0)),
            "off_plane_gt_5mm": float(np.mean(res > 5.0)),
            "isolated": float(np.mean(support[f] < 2)), "isolated_n": int((f & (support < 2)).sum())}


def main() -> int:
    t = {}
    with tempfile.TemporaryDirectory() as td:
        arc = Path(td) / "statue_front"
        t0 = time.perf_counter()
        imp = import_opencv(REAL / "images_statue_front_side.yaml",
                            REAL / "calibrationParameters.yml", (1280, 800), arc)
        t["import_s"] = time.perf_counter() - t0
        full = opencv_pattern_set(1280, 800)
        t0 = time.perf_counter()
        stacks = {cam: np.stack([read_gray(f) for f in sorted((arc / "poses/pose00" / cam).iterdir())])
                  for cam in ("left", "right")}
        maps, levels, pset = decode_stacks(stacks, full, 0.0 if "--all-bits" in sys.argv else MIN_STRIPE_PX)
        t["decode_s"] = time.perf_counter() - t0
        calib = read_calibration_file(arc / "calib/calibration.yml")
    t0 = time.perf_counter()
    calib, rep = refine_if_needed(calib, [(maps["left"], maps["right"])], pset, mode="auto")
    t["refine_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    calib.update(rectification(calib))
    lx, ly, rx, ry = rectify_maps(calib)
    keys = ("col_index", "row_index", "col_coord", "row_coord", "reason")
    left = remap_decoded({k: maps["left"][k] for k in keys}, lx, ly)
    right = remap_decoded({k: maps["right"][k] for k in keys}, rx, ry)
    lo, hi = disparity_range(calib["P1"], calib["P2"], *Z_RANGE_MM)
    coarse = match_coarse(left, right, lo, hi)
    disp, _, fine_reason = match_fine(left, right, coarse, mode="precise")
    points = disparity_to_points(disp, calib["Q"], calib["R1"])
    t["match_triangulate_s"] = time.perf_counter() - t0

    measured = int(np.isfinite(points).all(-1).sum())
    noise = plane_noise(points, window=9, min_valid=0.9)
    outliers = off_plane_shares(points)
    before = rep["check_before"][0]["rms_row_px"]
    after = (rep["check_after"] or rep["check_before"])[0]["rms_row_px"]
    out = {
        "code_levels": levels, "left_list": imp["left"], "pairing_why": imp["why"],
        "measured_points": measured, "opencv_points": OPENCV_POINTS,
        "points_ratio": measured / OPENCV_POINTS,
        "plane_noise_median_mm": noise["median_mm"], "plane_noise_p90_mm": noise["p90_mm"],
        "plane_noise_windows": noise["n_windows"], "opencv_plane_noise_mm": OPENCV_PLANE_NOISE_MM,
        "epipolar_rms_before_px": before, "epipolar_rms_after_px": after,
        "refinement": {k: v for k, v in (rep["refinement"] or {}).items()},
        "refine_status": rep["status"], "timings_s": t, "outliers": outliers,
        "coarse_matched_px": int(np.isfinite(coarse[0]).sum()),
        "fine_reasons": {int(k): int(v) for k, v in zip(*np.unique(fine_reason, return_counts=True))},
    }
    Path(__file__).with_name("out").mkdir(exist_ok=True)
    Path(__file__).with_name("out").joinpath("real.json").write_text(json.dumps(out, indent=1, default=float))
    rows = [("measured points", f"{measured:,}", f">= {1.3 * OPENCV_POINTS:,.0f} (1.3x OpenCV {OPENCV_POINTS:,})",
             f"{measured / OPENCV_POINTS:.3f}x"),
            ("plane noise, median 9x9 (mm)", f"{noise['median_mm']:.3f}", "<= 0.15 (OpenCV 0.40)",
             f"{noise['n_windows']} tiles"),
            ("epipolar RMS row diff (px)", f"{after:.3f}", "<= 0.5", f"before refining {before:.2f}"),
            ("points > 1 / > 5 mm off local plane", f"{outliers['off_plane_gt_1mm']:.4f}",
             "small (depth edges count too)", f"{outliers['off_plane_gt_5mm']:.4f} > 5 mm"),
            ("isolated points (< 2 nbrs in 5 mm)", f"{outliers['isolated_n']:,}", "few",
             f"{outliers['isolated']:.5f} of measured")]
    print(f"{'measure':32} {'value':>12}  {'target':38} note")
    for r in rows:
        print(f"{r[0]:32} {r[1]:>12}  {r[2]:38} {r[3]}")
    print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    print(f"refinement: {rep['reason']}")
    print("finest stripes seen (camera px), bits left out: " + ", ".join(
        f"{ax} {lv['stripe_px']:.2f}, {lv['dropped_bits']}" if lv["stripe_px"] else f"{ax} ?, 0"
        for ax, lv in levels.items()))
    print(f"coarse match: {out['coarse_matched_px']:,} px; fine-match reasons: {out['fine_reasons']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
