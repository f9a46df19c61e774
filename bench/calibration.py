"""Calibration bench: a simulated rig's board views -> calibration, compared with the truth.

Renders (or reuses) a simulated archive with board views at 1280 x 960, calibrates it, and
checks against the simulator's truth:

* RMS reprojection error (stereo) <= 0.15 px;
* fx, fy, cx, cy of both cameras within 0.2 % of the truth;
* |T| within 0.2 %, rotation within 0.05 deg;
* after rectification with the estimated calibration, true correspondences (surface points
  of pose 0 projected through the TRUE cameras) differ in row by <= 0.1 px RMS;
* the calibrate stage's jackknife (``slscan.calib_uncertainty``) against the true error of
  the calibration at the same test points (the board corners' pixel pairs, triangulated
  with the estimate and with the truth): position (3D), depth and shape (after the best
  rigid fit), and their ratios true / estimated. ``--sweep`` does this for 6, 12 and 40
  views at 800 x 600 and 1280 x 960 (one seed each), the figures docs/METHOD.md quotes;
* the true error over the whole field (``field_error``): points on a grid of left pixels
  that spans the image, at three depths about the boards' distance, triangulated from their
  true pixel pairs with the estimate. The boards reach part of the field only; beyond it the
  lens model extrapolates, and this is where a free k3 that the views do not call for shows
  (``--k3 free`` against the default ``--k3 auto``, see ``slscan.calibrate.K3_F_CRITICAL``).

Usage: python bench/calibration.py [--views N] [--work DIR] [--keep] [--sweep] [--k3 auto|free]
       [--width W --height H]
Writes bench/out/calibration.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import zarr

from slscan.calib_uncertainty import board_pixel_pairs, calibration_uncertainty, triangulate
from slscan.calibrate import calibrate_stereo
from slscan.rectify import rectification
from slscan.rigid import rigid_fit

OUT = Path(__file__).parent / "out"
LIMITS = {"rms_px": 0.15, "intrinsics_rel": 0.002, "baseline_rel": 0.002, "rotation_deg": 0.05,
          "row_rms_px": 0.1}


def _views(folder: Path) -> dict:
    return {p.stem: cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted(folder.glob("*.png"))}


def _true_correspondences(truth: zarr.Group, geom: dict, n_max: int = 20000, seed: int = 0):
    """Raw pixel pairs (left, right) of true surface points of pose 0 seen by both cameras."""
    depth = np.asarray(truth["depth"][0], np.float64)
    both = np.isfinite(depth) & np.asarray(truth["left/seen_by_right"][0], bool)
    y, x = np.nonzero(both)
    pick = np.random.default_rng(seed).choice(len(x), min(n_max, len(x)), replace=False)
    px = np.column_stack([x[pick], y[pick]]).astype(np.float64)
    z = depth[y[pick], x[pick]]
    norm = cv2.undistortPoints(px[:, None], geom["K1"], geom["D1"],
                               criteria=(cv2.TERM_CRITERIA_COUNT, 50, 0)).reshape(-1, 2)
    pts = np.column_stack([norm * z[:, None], z])
    right = cv2.projectPoints(pts, cv2.Rodrigues(geom["R"])[0], geom["T"], geom["K2"],
                              geom["D2"])[0].reshape(-1, 2)
    return px, right


def _row_rms(calib: dict, rect: dict, left_px, right_px) -> float:
    crit = (cv2.TERM_CRITERIA_COUNT, 50, 0)
    yl = cv2.undistortPoints(left_px[:, None], calib["K1"], calib["D1"], R=rect["R1"], P=rect["P1"],
                             criteria=crit).reshape(-1, 2)[:, 1]
    yr = cv2.undistortPoints(right_px[:, None], calib["K2"], calib["D2"], R=rect["R2"], P=rect["P2"],
                             criteria=crit).reshape(-1, 2)[:, 1]
    return float(np.sqrt(np.mean((yl - yr) ** 2)))


def uncertainty_vs_truth(calib: dict, corners: dict, board: dict, geom: dict) -> dict:
    """The jackknife's figures and the calibration's true error at the same test points."""
    size = calib["image_size"]
    u = calibration_uncertainty(corners["left"], corners["right"], board["inner_corners"],
                                board["square_mm"], size, calib, threads=2)
    pl, pr, _ = board_pixel_pairs(corners["left"], calib, board["inner_corners"], board["square_mm"], size)
    est, true = triangulate(calib, pl, pr), triangulate(geom, pl, pr)
    err = est - true
    truth = {"position_mm": float(np.sqrt((err ** 2).sum(axis=1).mean())),
             "depth_mm": float(np.sqrt((err[:, 2] ** 2).mean())),
             "shape_mm": float(np.sqrt(((true - rigid_fit(true, est)) ** 2).sum(axis=1).mean()))}
    ratio = {k: truth[k] / u[k] for k in truth} if u["status"] == "estimated" else {}
    return {"estimate": u, "true": truth, "true_over_estimate": ratio}


def field_error(calib: dict, geom: dict, size, size_right, depths=(450.0, 550.0, 650.0)) -> dict:
    """The calibration's true error over the whole field.

    Points on a 40 x 30 grid of left pixels spanning the image, at each of ``depths`` (mm)
    in the left frame, those inside both images (``size``, ``size_right`` (w, h)); their
    true pixel pairs triangulated with ``calib``. Returns ``points``, ``position_rms_mm``,
    ``position_p99_mm`` and ``shape_rms_mm`` (after the best rigid fit).
    """
    w, h = size
    xs, ys = np.meshgrid(np.linspace(0, w - 1, 40), np.linspace(0, h - 1, 30))
    px = np.column_stack([xs.ravel(), ys.ravel()])[:, None].astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT, 50, 0)
    ray = np.column_stack([cv2.undistortPoints(px, geom["K1"], geom["D1"], criteria=crit).reshape(-1, 2),
                           np.ones(len(px))])
    X = np.concatenate([ray * z for z in depths])
    pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), geom["K1"], geom["D1"])[0].reshape(-1, 2)
    pr = cv2.projectPoints(X, cv2.Rodrigues(geom["R"])[0], geom["T"], geom["K2"], geom["D2"])[0].reshape(-1, 2)
    wr, hr = size_right
    inside = (X @ geom["R"].T + geom["T"])[:, 2] > 0
    inside &= (pr[:, 0] >= 0) & (pr[:, 0] <= wr - 1) & (pr[:, 1] >= 0) & (pr[:, 1] <= hr - 1)
    X, est = X[inside], triangulate(calib, pl[inside], pr[inside])
    d = np.linalg.norm(est - X, axis=1)
    return {"points": int(inside.sum()), "depths_mm": list(depths),
            "position_rms_mm": float(np.sqrt((d ** 2).mean())),
            "position_p99_mm": float(np.percentile(d, 99)),
            "shape_rms_mm": float(np.sqrt(((X - rigid_fit(X, est)) ** 2).sum(axis=1).mean()))}


def _field_line(f: dict) -> str:
    return (f"whole field ({f['points']} points, 40 x 30 left pixels at "
            f"{'/'.join(f'{z:.0f}' for z in f['depths_mm'])} mm): position {f['position_rms_mm']:.3f} mm RMS, "
            f"p99 {f['position_p99_mm']:.3f}; shape {f['shape_rms_mm']:.3f} mm RMS")


def _sweep(work: Path, fix_k3) -> list:
    """Jackknife against the truth over view counts and image sizes."""
    from slscan.sim import simulate
    rows, out = [], []
    for (w, h) in ((800, 600), (1280, 960)):
        for views in (6, 12, 40):
            archive = work / f"sweep-{w}x{h}-{views}"
            simulate(archive, {"width": w, "height": h, "poses": 1, "board_views": views,
                               "noise": 1.0, "seed": 5})
            truth = zarr.open_group(str(archive.with_name(archive.name + ".truth") / "truth.zarr"), mode="r")
            geom = {k: np.asarray(truth.attrs[k], np.float64) for k in ("K1", "D1", "K2", "D2", "R", "T")}
            board = truth.attrs["board"]
            calib = calibrate_stereo(_views(archive / "calib" / "left"), _views(archive / "calib" / "right"),
                                     board["inner_corners"], board["square_mm"], fix_k3=fix_k3)
            r = uncertainty_vs_truth(calib, calib.pop("corners"), board, geom)
            r["field"] = field_error(calib, geom, (w, h), (w, h))
            e, t, q = r["estimate"], r["true"], r["true_over_estimate"]
            if e["status"] != "estimated":
                rows.append(f"{w}x{h} {views:3d} views  not estimated: {e['why']}")
            else:
                rows.append(f"{w}x{h} {views:3d} views  estimate: position {e['position_mm']:.3f} depth "
                            f"{e['depth_mm']:.3f} shape {e['shape_mm']:.4f}   true: {t['position_mm']:.3f} "
                            f"{t['depth_mm']:.3f} {t['shape_mm']:.4f}   true/estimate: position "
                            f"{q['position_mm']:.2f} shape {q['shape_mm']:.2f}")
            rows[-1] += f"\n    {_field_line(r['field'])}; k3 held: {calib['k3_fixed']}"
            print(rows[-1], flush=True)
            out.append({"size": [w, h], "views": views, **r})
            shutil.rmtree(archive, ignore_errors=True)
            shutil.rmtree(archive.with_name(archive.name + ".truth"), ignore_errors=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=20, help="board views (default 20)")
    ap.add_argument("--work", type=Path, default=OUT / "calibration_work", help="archive folder")
    ap.add_argument("--keep", action="store_true", help="reuse an existing archive")
    ap.add_argument("--sweep", action="store_true",
                    help="also the jackknife against the truth for 6, 12, 40 views at two sizes")
    ap.add_argument("--k3", choices=["auto", "free"], default="auto",
                    help="k3 decided from the views (default) or always free")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    args = ap.parse_args()
    fix_k3 = None if args.k3 == "auto" else False

    from slscan.sim import simulate

    archive = args.work / "archive"
    t0 = time.perf_counter()
    if not (args.keep and archive.exists()):
        simulate(archive, {"width": args.width, "height": args.height, "poses": 1,
                           "board_views": args.views, "noise": 1.0, "seed": 11})
    t_sim = time.perf_counter() - t0
    truth = zarr.open_group(str(archive.with_name(archive.name + ".truth") / "truth.zarr"), mode="r")
    geom = {k: np.asarray(truth.attrs[k], np.float64) for k in ("K1", "D1", "K2", "D2", "R", "T")}
    board = truth.attrs["board"]

    t0 = time.perf_counter()
    calib = calibrate_stereo(_views(archive / "calib" / "left"), _views(archive / "calib" / "right"),
                             board["inner_corners"], board["square_mm"], fix_k3=fix_k3)
    t_cal = time.perf_counter() - t0
    corners = calib.pop("corners")
    rect = rectification(calib)
    left_px, right_px = _true_correspondences(truth, geom)

    rel = {}
    for cam in ("1", "2"):
        K, Kt = calib["K" + cam], geom["K" + cam]
        for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
            rel[f"{name}{cam}"] = float(K[i, j] / Kt[i, j] - 1)
    rot = float(np.degrees(np.linalg.norm(cv2.Rodrigues(calib["R"] @ geom["R"].T)[0])))
    base = float(np.linalg.norm(calib["T"]) / np.linalg.norm(geom["T"]) - 1)
    rows = _row_rms(calib, rect, left_px, right_px)
    rows_truth = _row_rms(geom | {"image_size": calib["image_size"]},
                          rectification({**geom, "image_size": calib["image_size"]}), left_px, right_px)

    checks = [
        ("stereo RMS reprojection", calib["rms"], "px", LIMITS["rms_px"]),
        ("max |K rel. error|", max(abs(v) for v in rel.values()), "", LIMITS["intrinsics_rel"]),
        ("|T| rel. error", abs(base), "", LIMITS["baseline_rel"]),
        ("rotation error", rot, "deg", LIMITS["rotation_deg"]),
        ("rectified row RMS (true corr.)", rows, "px", LIMITS["row_rms_px"]),
    ]
    print(f"calibration bench: {args.views} board views, {args.width} x {args.height}, noise 1.0, k3 {args.k3} "
          f"(simulate {t_sim:.1f} s, calibrate {t_cal:.1f} s)")
    print(f"{'quantity':34s} {'value':>12s} {'limit':>10s}  pass")
    for name, value, unit, limit in checks:
        print(f"{name:34s} {value:12.5f} {limit:10.4f}  {'yes' if value <= limit else 'NO'} {unit}")
    print("relative intrinsics errors: " + ", ".join(f"{k} {v:+.5f}" for k, v in rel.items()))
    print(f"rms left {calib['rms_left']:.4f} px, right {calib['rms_right']:.4f} px; "
          f"rows with the TRUE calibration {rows_truth:.4f} px; left out: {calib['left_out']}; "
          f"joint refinement: {calib['refined']}; k3 held: {calib['k3_fixed']} (F {calib['k3_f']})")
    field = field_error(calib, geom, calib["image_size"], calib["image_size_right"])
    print(_field_line(field))

    unc = uncertainty_vs_truth(calib, corners, board, geom)
    e, t = unc["estimate"], unc["true"]
    if e["status"] != "estimated":
        print(f"jackknife not estimated: {e['why']}")
    else:
        print(f"jackknife ({e['views']} views, at ~{e['distance_mm']:.0f} mm): position {e['position_mm']:.3f} mm, "
              f"depth {e['depth_mm']:.3f} mm, shape {e['shape_mm']:.4f} mm; true error: position "
              f"{t['position_mm']:.3f}, depth {t['depth_mm']:.3f}, shape {t['shape_mm']:.4f} mm")
    sweep = _sweep(args.work, fix_k3) if args.sweep else None
    OUT.mkdir(parents=True, exist_ok=True)
    result = {
        "views": args.views, "image_size": list(calib["image_size"]),
        "seconds": {"simulate": t_sim, "calibrate": t_cal},
        "rms_px": calib["rms"], "rms_left_px": calib["rms_left"], "rms_right_px": calib["rms_right"],
        "intrinsics_rel_error": rel, "baseline_rel_error": base, "rotation_error_deg": rot,
        "row_rms_px": rows, "row_rms_true_calibration_px": rows_truth,
        "left_out": calib["left_out"], "refined": calib["refined"], "limits": LIMITS,
        "uncertainty": unc, "uncertainty_sweep": sweep, "k3": args.k3,
        "k3_fixed": calib["k3_fixed"], "k3_f": calib["k3_f"], "field": field,
        "pass": all(v <= lim for _, v, _, lim in checks),
    }
    (OUT / "calibration.json").write_text(json.dumps(result, indent=2))
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)
    return 0 if result["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
