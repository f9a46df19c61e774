"""Match bench: disparity against the ground truth, precise and paper mode side by side.

On simulated archives with noise (vessel and bracket, 1280 x 960 by default) the pipeline
runs to the fine match in both modes; the ground-truth disparity comes from the true depth
through the pipeline's own rectification. Figures per mode:

* RMS disparity error (px) over matched pixels that the truth has;
* coverage: share of the pixels that both cameras and the projector see (truth masks on
  the rectified grid) that get a disparity (target >= 97 % precise);
* share of matches off by more than 1 px (target <= 0.5 % precise).

Speed: one paper-resolution pose (3856 x 2764) matched (coarse + fine, from its rectified
decoded maps in memory) in precise mode (target <= 1 s on 2 cores) and in paper mode.

Usage: python bench/match.py [--width 1280 --height 960] [--no-speed] [--no-paper-speed]
Writes bench/out/match.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import zarr

from common import run_pipeline, simulated, table, write_json, WORK
from slscan.rectify import remap_decoded, truth_disparity
from slscan.steps.calibrate import load_calibration


def truth_on_rect(results, archive):
    """Per pose: GT disparity, and the 'both cameras and the projector see it' mask, on the rectified grid."""
    calib = load_calibration(results / "work" / "calibrate.zarr")
    cal = zarr.open_group(str(results / "work" / "calibrate.zarr"), mode="r")
    mx, my = cal["left/map_x"][...], cal["left/map_y"][...]
    truth = zarr.open_group(str(archive) + ".truth/truth.zarr", mode="r")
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
    a = ap.parse_args()
    rows, out = [], {"accuracy": {}, "speed_s": {}}
    for scene in ("vessel", "bracket"):
        archive = simulated(scene, width=a.width, height=a.height, poses=a.poses, board_views=40)
        for mode in ("precise", "paper"):
            res = run_pipeline(archive, WORK / f"results-{mode}", mode, fresh=not a.reuse)
            f = disparity_figures(res, archive)
            out["accuracy"][f"{scene}/{mode}"] = f
            rows.append([scene, mode, f["rms_px"], f["coverage"], f["off_by_1px"], f["matches"]])
    print(table(rows, ["scene", "mode", "RMS (px)", "coverage", "> 1 px", "matches"]))
    if not a.no_speed:
        for mode in ("precise",) + (() if a.no_paper_speed else ("paper",)):
            out["speed_s"][mode] = speed(mode)
            print(f"one 3856 x 2764 pose matched ({mode}): {out['speed_s'][mode]:.2f} s")
    out["size"] = [a.width, a.height]
    write_json("match", out)


if __name__ == "__main__":
    main()
