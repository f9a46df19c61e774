"""Accuracy bench: every point of every pose against the true surface, precise vs paper mode.

On simulated archives with noise (the paper's rig geometry, 1280 x 960 by default; vessel,
bracket and welded T-joint), the pipeline runs end to end in each mode and every per-pose PLY point is
measured against the ground-truth mesh of its pose (left camera frame):

* measured points (not filled): RMS (target <= 0.10 mm precise) and 99th percentile;
* coverage: share of the true surface that both cameras and the projector see with a
  measured point within 0.5 mm, or 0.75 point spacings where the scan samples coarser
  (``slscan.evaluate.COVERAGE_SPACINGS``; at this size 0.5 mm holds) (target >= 95 %);
* completeness: share of that surface (left camera pixels) that a measured point projects
  to within 1 px, however far off the point is (``slscan.evaluate.truth_completeness``):
  the coverage counts a biased point as a hole, this does not;
* filled points, reported separately: RMS and share of all points.

Usage: python bench/accuracy.py [--width W --height H --poses N] [--scenes ...]
[--set KEY=VALUE ...] [--modes precise paper] [--results NAME] [--reuse] [--true-calibration]
(``--set`` changes the scenes' specs, e.g. ``--set specular=1.0`` for a shinier part, or
``--set interreflection=1`` for the light the part casts onto itself, one bounce, or
``--set right_scale=0.5`` for a right camera of half the left's pixels along each axis.)
(``--true-calibration`` gives the pipeline each archive's true calibration as its calibration
file instead of the board views: what the rest of the pipeline measures when the calibration
is exact.)
(``--results results-x --reuse`` reads the board-calibration runs ``bench/match.py --results
results-x`` just made: the same archives.)
Writes bench/out/accuracy.json.
"""

from __future__ import annotations

import argparse

import numpy as np
import yaml
import zarr

from common import WORK, given_calibration_copy, run_pipeline, simulated, table, write_json
from slscan.evaluate import pose_accuracy
from slscan.ply import read_ply


def cloud_figures(results, archive) -> dict:
    truth = zarr.open_group(str(archive) + ".truth/truth.zarr", mode="r")
    truth_dir = archive.parent / (archive.name + ".truth")
    per_pose, all_meas, all_fill, cov, n_gt, n_pts, n_filled = {}, [], [], 0.0, 0, 0, 0
    complete, n_seen = 0.0, 0
    for i, pose in enumerate(zarr.open_group(str(results / "work" / "ingest.zarr"), mode="r").attrs["poses"]):
        c = read_ply(results / "clouds" / f"{pose}.ply")
        pts = np.column_stack([c["x"], c["y"], c["z"]])
        filled = c["filled"].astype(bool)
        acc = pose_accuracy(pts, filled, truth, truth_dir, pose, i)
        per_pose[pose] = acc
        cov += acc["coverage"] * acc["gt_points"]
        n_gt += acc["gt_points"]
        if acc["completeness"] is not None:     # weighed by the pose's true surface pixels
            complete += acc["completeness"] * acc["gt_points"]
            n_seen += acc["gt_points"]
        n_pts += len(pts)
        n_filled += int(filled.sum())
        all_meas.append(acc["measured"]["rms_mm"] ** 2 * acc["measured"]["n"])
        if acc["filled"]["n"]:
            all_fill.append(acc["filled"]["rms_mm"] ** 2 * acc["filled"]["n"])
    n_meas = sum(a["measured"]["n"] for a in per_pose.values())
    n_fill = sum(a["filled"]["n"] for a in per_pose.values())
    return {"measured_rms_mm": float(np.sqrt(sum(all_meas) / max(n_meas, 1))),
            "measured_p99_mm": float(max(a["measured"]["p99_mm"] for a in per_pose.values())),
            "coverage": cov / max(n_gt, 1),
            "completeness": complete / n_seen if n_seen else None,
            "filled_rms_mm": float(np.sqrt(sum(all_fill) / n_fill)) if n_fill else None,
            "filled_share": n_filled / max(n_pts, 1), "points": n_pts, "per_pose": per_pose}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--scenes", nargs="+", default=["vessel", "bracket", "tjoint"])
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="scene spec overrides (YAML values), e.g. specular=1.0")
    ap.add_argument("--modes", nargs="+", default=["precise", "paper"], choices=["precise", "paper"])
    ap.add_argument("--results", default="results",
                    help="runs go to WORK/NAME-<mode>")
    ap.add_argument("--reuse", action="store_true", help="read the runs already there (no rerun)")
    ap.add_argument("--true-calibration", action="store_true",
                    help="give the pipeline the true calibration instead of the board views")
    a = ap.parse_args()
    overrides = {}
    for kv in a.set:
        key, sep, value = kv.partition("=")
        if not sep:
            raise SystemExit(f"--set {kv}: expected KEY=VALUE")
        overrides[key] = yaml.safe_load(value)
    rows, out = [], {"size": [a.width, a.height], "scene_overrides": overrides,
                     "calibration": "true" if a.true_calibration else "board views", "results": {}}
    for scene in a.scenes:
        archive = simulated(scene, **{"width": a.width, "height": a.height, "poses": a.poses,
                                      "board_views": 40, **overrides})
        if a.true_calibration:
            archive = given_calibration_copy(archive)
        for mode in a.modes:
            res = run_pipeline(archive, WORK / f"{a.results}-{mode}", mode, fresh=not a.reuse)
            f = cloud_figures(res, archive)
            out["results"][f"{scene}/{mode}"] = f
            rows.append([scene, mode, f["measured_rms_mm"], f["measured_p99_mm"], f["coverage"],
                         f["completeness"] if f["completeness"] is not None else "-",
                         f["filled_rms_mm"] if f["filled_rms_mm"] is not None else "-", f["filled_share"], f["points"]])
    print(f"{a.width} x {a.height}, {a.poses} poses per scene"
          f"{' (' + ', '.join(a.set) + ')' if a.set else ''}, calibrated from "
          f"{'the true calibration' if a.true_calibration else '40 board views'}: distance of every point "
          "to the true surface")
    print(table(rows, ["scene", "mode", "measured RMS (mm)", "p99 (mm)", "coverage", "completeness",
                       "filled RMS (mm)", "filled share", "points"]))
    write_json("accuracy", out)


if __name__ == "__main__":
    main()
