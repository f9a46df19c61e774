"""Match bench: disparity against the ground truth, precise and paper mode side by side.

On simulated archives with noise (vessel and bracket, 1280 x 960 by default) the pipeline
runs to the fine match in both modes; the ground-truth disparity comes from the true depth
through the pipeline's own rectification. Figures per mode:

* RMS disparity error (px) over matched pixels that the truth has;
* coverage: share of the pixels that both cameras and the projector see (truth masks on
  the rectified grid) that get a disparity (target >= 97 % precise);
* share of matches off by more than 1 px (target <= 0.5 % precise).

Each scene runs twice: with the calibration estimated from its 40 board views (end to end:
the truth goes through that estimated calibration, so calibration error shows as disparity
error) and with the true calibration given as calib/calibration.yml (matching alone).
A second table decomposes the coverage: of the pixels that both cameras and the projector
see, how many are lost first at which step (left / right decode: no stripe index or no
continuous coordinate; rectify: the bilinear remap loses the coordinate; coarse; fine: no
crossing on the right segment, left-right check (OCCLUDED), row-continuity check (BREAKS_ROW),
row check, disparity range).

Speed: one paper-resolution pose (3856 x 2764) matched (coarse + fine, from its rectified
decoded maps in memory) in precise mode (target <= 1 s on 2 cores) and in paper mode.

Usage: python bench/match.py [--width 1280 --height 960] [--no-speed] [--no-paper-speed] [--reuse]
                             [--results NAME] [--modes precise paper]
Writes bench/out/match.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import zarr

import common
from common import run_pipeline, simulated, table, write_json, WORK
from slscan import reasons
from slscan.rectify import remap_decoded, truth_disparity
from slscan.steps.calibrate import load_calibration


def truth_path(archive: Path) -> str:
    return str(archive) + ".truth/truth.zarr"


def truth_on_rect(results, archive):
    """Per pose: GT disparity, and the 'both cameras and the projector see it' mask, on the rectified grid."""
    calib = load_calibration(results / "work" / "calibrate.zarr")
    cal = zarr.open_group(str(results / "work" / "calibrate.zarr"), mode="r")
    mx, my = cal["left/map_x"][...], cal["left/map_y"][...]
    truth = zarr.open_group(truth_path(archive), mode="r")
    out = []
    for i in range(truth["depth"].shape[0]):
        seen = np.asarray(truth["left/lit"][i] & truth["left/seen_by_right"][i], bool)
        out.append((truth_disparity(truth["depth"][i], calib), remap_decoded({"m": seen}, mx, my)["m"]))
    return out


def disparity_figures(results, archive) -> dict:
    fine = zarr.open_group(str(results / "work" / "match_fine.zarr"), mode="r")
    errs, cover, n_seen = [], 0, 0
    for i, (gt, seen) in enumerate(truth_on_rect(results, archive)):
        d = fine["disparity"][i]
        both = np.isfinite(d) & np.isfinite(gt)
        errs.append((d - gt)[both])
        cover += int((np.isfinite(d) & seen).sum())
        n_seen += int(seen.sum())
    e = np.concatenate(errs)
    return {"rms_px": float(np.sqrt(np.mean(e ** 2))), "p99_abs_px": float(np.percentile(np.abs(e), 99)),
            "coverage": cover / max(n_seen, 1), "off_by_1px": float(np.mean(np.abs(e) > 1.0)),
            "matches": int(e.size)}


LOSS_STEPS = ["decode L: no index", "decode L: no coord", "rectify L", "decode R: no index",
              "decode R: no coord", "rectify R", "coarse", "fine: no crossing",
              "fine: L-R check", "fine: continuity", "fine: row check", "fine: range", "fine: other", "matched",
              "matched > 1 px"]


def _camera_losses(dec_raw, rect, mx, my, y, x):
    """Per step, bool over the (y, x) pixels of one camera's rectified grid: lost there."""
    raw_coord = remap_decoded({"m": np.isfinite(dec_raw["col_coord"])}, mx, my)["m"][y, x]
    index = (rect["reason"][y, x] == reasons.VALID) & (rect["col_index"][y, x] >= 0)
    return [~index, index & ~raw_coord, index & raw_coord & ~np.isfinite(rect["col_coord"][y, x])]


def coverage_losses(results, archive) -> dict:
    """Of the pixels both cameras and the projector see: how many are lost first at each step.

    The right camera's step is judged at the truth's partner pixel (nearest to
    ``x - d_true`` on the same rectified row).
    """
    work = results / "work"
    dec = zarr.open_group(str(work / "decode.zarr"), mode="r")
    rect = zarr.open_group(str(work / "rectify.zarr"), mode="r")
    cal = zarr.open_group(str(work / "calibrate.zarr"), mode="r")
    co = zarr.open_group(str(work / "match_coarse.zarr"), mode="r")
    fine = zarr.open_group(str(work / "match_fine.zarr"), mode="r")
    keys = ("reason", "col_index", "col_coord")
    count = dict.fromkeys(LOSS_STEPS, 0)
    total = 0
    for i, (gt, seen) in enumerate(truth_on_rect(results, archive)):
        y, x = np.nonzero(seen & np.isfinite(gt))
        w = gt.shape[1]
        xr = np.rint(x - gt[y, x]).astype(np.int64)
        inside = (xr >= 0) & (xr < w)
        y, x, xr = y[inside], x[inside], xr[inside]
        total += y.size
        steps = []
        for cam, xs in (("left", x), ("right", xr)):
            steps += _camera_losses({k: dec[f"{cam}/{k}"][i] for k in keys},
                                    {k: rect[f"{cam}/{k}"][i] for k in keys},
                                    cal[f"{cam}/map_x"][...], cal[f"{cam}/map_y"][...], y, xs)
        why = fine["reason"][i][y, x]
        d = fine["disparity"][i][y, x]
        off = np.abs(d - gt[y, x]) > 1.0
        steps += [co["reason"][i][y, x] != reasons.VALID, why == reasons.NO_CODE,
                  why == reasons.OCCLUDED, why == reasons.BREAKS_ROW, why == reasons.ROW_MISMATCH,
                  why == reasons.DISPARITY_RANGE, why != reasons.VALID,
                  (why == reasons.VALID) & ~off, (why == reasons.VALID) & off]
        left = np.ones(y.size, bool)
        for name, lost in zip(LOSS_STEPS, steps):
            first = left & lost
            count[name] += int(first.sum())
            left &= ~first
    return {"pixels": total, **{k: v / max(total, 1) for k, v in count.items()}}


def speed(mode: str) -> float:
    """Seconds to match one paper-resolution pose from its rectified decoded maps."""
    from slscan.match import match_coarse, match_fine
    from pipeline import make_archive      # the paper-size pose with the true calibration as a file
    archive = make_archive(simulated("vessel", width=3856, height=2764, poses=1, board_views=0), 1)
    res = run_pipeline(archive, WORK / "results-paperres", "precise")
    rect = zarr.open_group(str(res / "work" / "rectify.zarr"), mode="r")
    co = zarr.open_group(str(res / "work" / "match_coarse.zarr"), mode="r")
    maps = {c: {k: rect[f"{c}/{k}"][0] for k in ("col_index", "row_index", "col_coord", "row_coord", "reason", "white")}
            for c in ("left", "right")}
    lo, hi = co.attrs["disparity_range_px"]
    if mode == "paper":
        from slscan.rectify import remap_stack
        ing = zarr.open_group(str(res / "work" / "ingest.zarr"), mode="r")
        cal = zarr.open_group(str(res / "work" / "calibrate.zarr"), mode="r")
        for c in ("left", "right"):
            maps[c]["frames"] = remap_stack(ing[f"{c}/frames"][0], cal[f"{c}/map_x"][...], cal[f"{c}/map_y"][...])
    t = time.perf_counter()
    coarse = match_coarse(maps["left"], maps["right"], min_disp=lo, max_disp=hi)
    match_fine(maps["left"], maps["right"], coarse, mode=mode, min_disp=lo, max_disp=hi)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--no-paper-speed", action="store_true")
    ap.add_argument("--reuse", action="store_true", help="use the pipeline runs bench/accuracy.py just made")
    ap.add_argument("--modes", nargs="+", choices=("precise", "paper"), default=("precise", "paper"),
                    help="matching modes to run (precise alone: half the time)")
    ap.add_argument("--results", default="results",
                    help="runs go to WORK/NAME-<mode> (another name keeps them apart from other benches')")
    a = ap.parse_args()
    rows, loss_rows, out = [], [], {"accuracy": {}, "coverage_losses": {}, "speed_s": {}}
    for scene in ("vessel", "bracket"):
        board = simulated(scene, width=a.width, height=a.height, poses=a.poses, board_views=40)
        for label, archive in (("end to end (board calibration)", board),
                               ("matching alone (true calibration)", common.given_calibration_copy(board))):
            tag = "board" if archive is board else "truecal"
            for mode in a.modes:
                res = run_pipeline(archive, WORK / f"{a.results}-{mode}", mode, fresh=not a.reuse)
                f = disparity_figures(res, archive)
                out["accuracy"][f"{scene}/{tag}/{mode}"] = f
                rows.append([scene, label, mode, f["rms_px"], f["p99_abs_px"], f["coverage"],
                             f["off_by_1px"], f["matches"]])
                if mode == "precise":
                    loss = coverage_losses(res, archive)
                    out["coverage_losses"][f"{scene}/{tag}"] = loss
                    loss_rows.append([f"{scene}/{tag}"] + [100 * loss[k] for k in LOSS_STEPS])
    print(table(rows, ["scene", "error measured", "mode", "RMS (px)", "p99 |e| (px)", "coverage",
                       "> 1 px", "matches"]))
    print("\nwhere the pixels both cameras and the projector see are lost (precise, % of them, "
          "first step that loses them):")
    print(table([[step] + [r[1 + k] for r in loss_rows] for k, step in enumerate(LOSS_STEPS)],
                ["lost at (%)"] + [r[0] for r in loss_rows]))
    if not a.no_speed:
        for mode in ("precise",) + (() if a.no_paper_speed else ("paper",)):
            out["speed_s"][mode] = speed(mode)
            print(f"one 3856 x 2764 pose matched ({mode}): {out['speed_s'][mode]:.2f} s")
    out["size"] = [a.width, a.height]
    write_json("match", out)


if __name__ == "__main__":
    main()
