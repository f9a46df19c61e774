"""Bench of the merge kernel: pose errors, merged-cloud accuracy and coverage, mesh error.

From the pipeline (default):  python bench/merge.py vessel bracket [--size 1280x960] [--poses 6]
  simulates a full turn of each workpiece (data/scenes/NAME.yaml with board views, cached
  under bench/out/work), runs ``slscan run --mode precise`` on it (reused when already
  there; --fresh reruns every stage) and merges results/NAME/clouds/*.ply (measured points:
  filled == 0, with their normals, as the merge stage does). --true-calibration: the same
  archive with its true calibration as a file instead of the board views, so that the
  measured camera frame is the true one and pose errors are registration's alone.
From the ground truth:  python bench/merge.py --from-truth vessel bracket
  takes the per-pose clouds from the GT depth (+ 0.05 mm noise), as tests/test_merge.py does.
Each case runs three ways: with the turntable hint, without it, and with one pose made
unusable (random points). Translation error = displacement of the pose's cloud centroid,
|(T_est - T_gt) c|. ``floor rms``: RMS distance to the GT mesh of the poses' clouds placed
by the GT poses (what the clouds themselves allow). Rows "frame": the same in the true camera
frame (see frame_alignment). Prints a table, writes bench/out/merge.json (pipeline),
bench/out/merge_true_calibration.json (--true-calibration) or
bench/out/merge_truth.json (--from-truth).
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import zarr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))

from common import WORK, given_calibration_copy, run_pipeline, simulated, table, write_json  # noqa: E402
from slscan.evaluate import distances_to_mesh, nearest_distances  # noqa: E402
from slscan.merge import merge_clouds, mesh_from_cloud, register_poses  # noqa: E402
from slscan.rigid import kabsch, transform_points  # noqa: E402
from slscan.steps.merge import pose_clouds  # noqa: E402
from test_merge import pose_errors, render_truth, spoil, truth_clouds  # noqa: E402

COVER_MM = 0.5


def rms(d):
    return float(np.sqrt(np.mean(np.asarray(d, np.float64) ** 2)))


def evaluate(clouds, normals, p2l, meshes, truth_pts, frame, hint, bad_pose=None):
    """Register, merge and mesh one case; errors against the truth."""
    if bad_pose is not None:
        clouds = spoil(clouds, bad_pose)
        normals = None if normals is None else [None if k == bad_pose else n for k, n in enumerate(normals)]
    t0 = time.perf_counter()
    res = register_poses(clouds, normals, hint=hint)
    t_reg = time.perf_counter() - t0
    ok = res["registered"]
    err = pose_errors(np.where(ok[:, None, None], res["transforms"], np.eye(4)), p2l, clouds)
    err[~ok] = np.nan
    good = [k for k in range(len(ok)) if k != bad_pose]
    out = dict(registered=ok.tolist(), reasons=res["reasons"], rot_err_deg=err[:, 0].tolist(),
               centroid_err_mm=err[:, 1].tolist(), fitness=res["fitness"].tolist(),
               inlier_rmse_mm=res["inlier_rmse_mm"].tolist(), turntable=res["turntable"],
               voxel_mm=res["voxel_mm"], register_s=t_reg,
               all_good_registered=bool(ok[good].all() and (bad_pose is None or not ok[bad_pose])))
    if not ok.any():   # nothing to merge: the row says so
        nan = float("nan")
        out.update({k: [nan] * len(ok) for k in ("rot_err_frame_deg", "centroid_err_frame_mm")})
        out.update({k: nan for k in ("cloud_rms_mm", "cloud_rms_frame_mm", "cloud_p95_mm", "coverage",
                                     "coverage_frame", "mesh_rms_mm", "mesh_rms_frame_mm", "mesh_p95_mm")},
                   merged_points=0, mesh_vertices=0, mesh_s=0.0)
        return out
    ref = res["reference"]
    verts0, tris0 = meshes[ref]
    pts, nrm = merge_clouds(clouds, res["transforms"], voxel_mm=res["spacing_mm"], normals=normals)
    d = distances_to_mesh(pts, verts0, tris0)
    # coverage: of the GT surface the usable poses saw (their GT points, by the GT poses)
    seen = np.vstack([truth_pts[k] @ g[:3, :3].T + g[:3, 3] for k in good
                      for g in [p2l[ref] @ np.linalg.inv(p2l[k])]])
    near = nearest_distances(seen, pts)
    # the same in the true camera frame (see frame_alignment): what registration alone costs
    a = frame if ref == 0 else np.eye(4)
    fixed = np.where(ok[:, None, None], a @ res["transforms"] @ np.linalg.inv(a), np.eye(4))
    err_f = pose_errors(fixed, p2l, [moved(a, c) for c in clouds])
    err_f[~ok] = np.nan
    out.update(rot_err_frame_deg=err_f[:, 0].tolist(), centroid_err_frame_mm=err_f[:, 1].tolist(),
               cloud_rms_frame_mm=rms(distances_to_mesh(moved(a, pts), verts0, tris0)),
               coverage_frame=float(np.mean(nearest_distances(seen, moved(a, pts)) < COVER_MM)))
    t0 = time.perf_counter()
    verts, tris = mesh_from_cloud(pts, nrm)
    dv = distances_to_mesh(verts, verts0, tris0)
    out.update(merged_points=len(pts), cloud_rms_mm=rms(d), cloud_p95_mm=float(np.percentile(d, 95)),
               coverage=float(np.mean(near < COVER_MM)), mesh_vertices=len(verts),
               mesh_rms_mm=rms(dv), mesh_p95_mm=float(np.percentile(dv, 95)),
               mesh_rms_frame_mm=rms(distances_to_mesh(moved(a, verts), verts0, tris0)),
               mesh_s=time.perf_counter() - t0)
    return out


def _worst(errors):
    """The largest of the registered poses' errors; NaN when none registered."""
    e = np.asarray(errors, np.float64)
    return float(np.nanmax(e)) if np.isfinite(e).any() else float("nan")


def floor_rms(clouds, meshes, frame=np.eye(4)):
    """RMS distance to the GT mesh of every pose's cloud placed by its GT pose (mm)."""
    d = [distances_to_mesh(moved(frame, c), *meshes[k]) for k, c in enumerate(clouds)]
    return rms(np.concatenate(d))


def moved(t, points):
    return points @ t[:3, :3].T + t[:3, 3]


def frame_alignment(cloud, calibration, truth_dir):
    """Rigid transform (4x4) from the calibrated left camera frame to the true one.

    Why: a calibration error (e.g. the principal point off by a pixel) turns the whole
    measured frame by ~1 mrad; every turntable motion seen in it is that rotation's
    conjugate, which tilts the estimated axis: pose error that no registration can remove.
    How: pose 0's measured points, projected into the left image with the calibrated K1, D1,
    are paired with the GT surface point seen at the same pixel (GT depth along the true
    ray) and Kabsch-fitted, with pairs farther apart than 3 robust sigmas dropped. Pairs by
    pixel, not by nearest point, so a flat part cannot slide. One transform for all poses:
    it hides no registration error. Identity when there is no calibration (truth clouds).
    """
    if calibration is None:
        return np.eye(4)
    fs = cv2.FileStorage(str(calibration), cv2.FILE_STORAGE_READ)
    k_est, d_est = fs.getNode("K1").mat(), fs.getNode("D1").mat()
    fs.release()
    t = zarr.open_group(str(Path(truth_dir) / "truth.zarr"), mode="r")
    k_true, d_true = np.asarray(t.attrs["K1"], float), np.asarray(t.attrs["D1"], float)
    depth = t["depth"][0].astype(np.float32)
    h, w = depth.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray = cv2.undistortPoints(np.stack([xs, ys], -1).reshape(-1, 1, 2), k_true, d_true).reshape(h, w, 2)
    xyz = np.dstack([ray * depth[..., None], depth]).astype(np.float32)
    px = cv2.projectPoints(cloud.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k_est, d_est)[0].reshape(-1, 2)
    # remap's maps must be under 32767 px a side: sample in rows of 1024
    grid = np.pad(px.astype(np.float32), ((0, -len(px) % 1024), (0, 0)), constant_values=-1e4)
    grid = grid.reshape(-1, 1024, 2)
    true = cv2.remap(xyz, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(np.nan,) * 3).reshape(-1, 3)[:len(px)].astype(np.float64)
    ok = np.isfinite(true).all(axis=1)
    a, b = cloud[ok], true[ok]
    for _ in range(3):
        d = np.linalg.norm(a - b, axis=1)
        keep = d <= np.median(d) + 3 * 1.4826 * np.median(np.abs(d - np.median(d)))
        frame = kabsch(a[keep][None], b[keep][None])[0]
        a = transform_points(frame, cloud[ok])
    return frame


def case(name, args, tmp):
    """(clouds, normals or None, part_to_left, meshes, GT points per pose, step_deg, source,
    frame alignment)."""
    size = tuple(int(v) for v in args.size.lower().split("x"))
    step = 360.0 / args.poses
    if args.from_truth:
        truth = render_truth(tmp, name, args.poses, size)
        clouds, p2l, meshes = truth_clouds(truth)
        normals, source, calibration = None, "truth depth (+0.05 mm noise)", None
    else:
        archive = simulated(name, width=size[0], height=size[1], poses=args.poses,
                            step_deg=step, start_deg=0.0)
        if args.true_calibration:
            archive = given_calibration_copy(archive)
        t = time.perf_counter()
        results = run_pipeline(archive, WORK / "results-merge", "precise", fresh=args.fresh)
        print(f"{name}: pipeline {time.perf_counter() - t:.0f} s ({results})", flush=True)
        truth = archive.with_name(archive.name + ".truth")
        _, p2l, meshes = truth_clouds(truth)
        poses = sorted(p.stem for p in (results / "clouds").glob("*.ply"))
        clouds, normals = pose_clouds(Path(results) / "clouds", poses, {}, include_filled=False)
        source = f"pipeline (precise, {args.size}, {archive.name})"
        calibration = results / "calibration.yml"
    truth_pts = truth_clouds(truth, noise_mm=0.0)[0]
    frame = frame_alignment(clouds[0], calibration, truth)
    return clouds, normals, p2l, meshes, truth_pts, step, source, frame


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+", help="workpieces (vessel, bracket)")
    ap.add_argument("--from-truth", action="store_true", help="clouds from the GT depth maps")
    ap.add_argument("--size", default="1280x960", help="image size WxH (the scenes' own; 640x480 is quicker)")
    ap.add_argument("--poses", type=int, default=6, help="poses in a full turn")
    ap.add_argument("--fresh", action="store_true", help="pipeline: rerun every stage")
    ap.add_argument("--true-calibration", action="store_true",
                    help="pipeline: the archive with its true calibration instead of board views "
                         "(what registration costs when the measured frame is the true one)")
    ap.add_argument("--runs", default="hint,no_hint,bad_pose", help="which of hint,no_hint,bad_pose")
    args = ap.parse_args(argv)
    report, rows, per_pose = {}, [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.names:
            clouds, normals, p2l, meshes, truth_pts, step, source, frame = case(name, args, tmp)
            hint = {"axis": "y", "step_deg": step}
            settings = {"hint": (hint, None), "no_hint": (None, None), "bad_pose": (None, len(clouds) // 2)}
            runs = {run: evaluate(clouds, normals, p2l, meshes, truth_pts, frame, *settings[run])
                    for run in args.runs.split(",")}
            report[name] = {"source": source, "poses": len(clouds), "frame_alignment": frame.tolist(),
                            "frame_rotation_deg": float(np.degrees(np.arccos(np.clip(
                                (np.trace(frame[:3, :3]) - 1) / 2, -1, 1)))),
                            "floor_rms_mm": floor_rms(clouds, meshes),
                            "floor_rms_frame_mm": floor_rms(clouds, meshes, frame), "runs": runs}
            for run, r in runs.items():
                for tag, sfx in (("", ""), ("frame", "_frame")):
                    rows.append([name, run, tag, f"{sum(r['registered'])}/{len(r['registered'])}",
                                 "yes" if r["all_good_registered"] else "NO",
                                 _worst(r[f"rot_err{sfx}_deg"]), _worst(r[f"centroid_err{sfx}_mm"]),
                                 r[f"cloud_rms{sfx}_mm"], report[name][f"floor_rms{sfx}_mm"],
                                 r[f"coverage{sfx}"], r[f"mesh_rms{sfx}_mm"], r["mesh_p95_mm"],
                                 round(r["register_s"], 1)])
                    per_pose.append(f"{name:8s} {run:9s} {tag:5s} rot deg " + " ".join(
                        f"{v:6.3f}" for v in r[f"rot_err{sfx}_deg"]) + " | cen mm " + " ".join(
                        f"{v:6.3f}" for v in r[f"centroid_err{sfx}_mm"]))
            print("\n".join(per_pose[-2 * len(runs):]), flush=True)
    print("translation error = displacement of each pose's cloud centroid |(T_est - T_gt) c|")
    print("frame: errors in the true camera frame (pose 0's points paired with the GT by pixel: "
          "removes the calibration's frame rotation, not registration error)")
    print(table(rows, ["case", "run", "frame", "reg", "ok", "max rot deg", "max cen mm", "cloud rms",
                       "floor rms", "cover", "mesh rms", "mesh p95", "reg s"]))
    print("\n".join(per_pose))
    write_json("merge_truth" if args.from_truth else
               "merge_true_calibration" if args.true_calibration else "merge", report)


if __name__ == "__main__":
    main()
