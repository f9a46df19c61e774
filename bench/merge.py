"""Bench of the merge kernel: pose errors, merged-cloud accuracy and coverage, mesh error.

From the pipeline:  python bench/merge.py vessel bracket
  reads results/NAME/clouds/*.ply (measured points: filled == 0) and the truth beside the
  archive, data/NAME.truth (or --truth DIR).
From the ground truth:  python bench/merge.py --from-truth vessel bracket [--size 640x480]
  renders a full turn (--poses, default 6) with the simulator and takes the per-pose clouds
  from the GT depth (+ 0.05 mm noise), as tests/test_merge.py does.
Each case runs three ways: with the rig.yaml hint, without it, and with one pose made
unusable (random points). Translation error = displacement of the pose's cloud centroid,
|(T_est - T_gt) c|. Prints a table, writes bench/out/merge.json.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import zarr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from slscan.evaluate import distances_to_mesh, nearest_distances  # noqa: E402
from slscan.merge import merge_clouds, mesh_from_cloud, register_poses  # noqa: E402
from test_merge import pose_errors, render_truth, spoil, truth_clouds  # noqa: E402

COVER_MM = 0.5


def pipeline_case(name, truth_dir):
    """Measured clouds of results/NAME and the GT of its archive."""
    _, p2l, meshes = truth_clouds(truth_dir)
    t = zarr.open_group(str(Path(truth_dir) / "truth.zarr"), mode="r")
    clouds = []
    for pose in t.attrs["poses"]:
        pcd = o3d.t.io.read_point_cloud(str(ROOT / "results" / name / "clouds" / f"{pose}.ply"))
        pts = pcd.point.positions.numpy().astype(np.float64)
        if "filled" in pcd.point:
            pts = pts[pcd.point["filled"].numpy().ravel() == 0]
        clouds.append(pts)
    return clouds, p2l, meshes, float(t.attrs["turntable"]["step_deg"])


def evaluate(clouds, p2l, meshes, truth_pts, hint, bad_pose=None):
    """Register, merge and mesh one case; errors against the truth."""
    if bad_pose is not None:
        clouds = spoil(clouds, bad_pose)
    t0 = time.perf_counter()
    res = register_poses(clouds, hint=hint)
    t_reg = time.perf_counter() - t0
    ok = res["registered"]
    err = pose_errors(np.where(ok[:, None, None], res["transforms"], np.eye(4)), p2l, clouds)
    err[~ok] = np.nan
    check = ok.copy()
    if bad_pose is not None:
        check[bad_pose] = False
    out = dict(registered=ok.tolist(), reasons=res["reasons"], rot_err_deg=err[:, 0].tolist(),
               centroid_err_mm=err[:, 1].tolist(), fitness=res["fitness"].tolist(),
               inlier_rmse_mm=res["inlier_rmse_mm"].tolist(), turntable=res["turntable"],
               voxel_mm=res["voxel_mm"], register_s=t_reg,
               all_good_registered=bool(ok[[k for k in range(len(ok)) if k != bad_pose]].all()
                                        and (bad_pose is None or not ok[bad_pose])))
    ref = res["reference"]
    verts0, tris0 = meshes[ref]
    pts, nrm = merge_clouds(clouds, res["transforms"], voxel_mm=res["spacing_mm"])
    d = distances_to_mesh(pts, verts0, tris0).astype(np.float64)
    # coverage: of the GT surface the usable poses saw (their GT points, by the GT poses)
    seen = np.vstack([truth_pts[k] @ g[:3, :3].T + g[:3, 3] for k in range(len(clouds))
                      if k != bad_pose for g in [p2l[ref] @ np.linalg.inv(p2l[k])]])
    near = nearest_distances(seen, pts)
    t0 = time.perf_counter()
    verts, tris = mesh_from_cloud(pts, nrm)
    dv = distances_to_mesh(verts, verts0, tris0).astype(np.float64)
    out.update(merged_points=len(pts), cloud_rms_mm=float(np.sqrt(np.mean(d ** 2))),
               coverage=float(np.mean(near < COVER_MM)), mesh_vertices=len(verts),
               mesh_rms_mm=float(np.sqrt(np.mean(dv ** 2))), mesh_p95_mm=float(np.percentile(dv, 95)),
               mesh_s=time.perf_counter() - t0)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+", help="workpieces / archive names (vessel, bracket)")
    ap.add_argument("--from-truth", action="store_true", help="clouds from the GT depth maps")
    ap.add_argument("--size", default="640x480", help="--from-truth: image size WxH")
    ap.add_argument("--poses", type=int, default=6, help="--from-truth: poses in a full turn")
    ap.add_argument("--truth", help="pipeline: truth folder (default data/NAME.truth)")
    args = ap.parse_args(argv)
    report, rows = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.names:
            if args.from_truth:
                size = tuple(int(v) for v in args.size.lower().split("x"))
                truth = render_truth(tmp, name, args.poses, size)
                clouds, p2l, meshes = truth_clouds(truth)
                step = 360.0 / args.poses
            else:
                truth = Path(args.truth or ROOT / "data" / f"{name}.truth")
                clouds, p2l, meshes, step = pipeline_case(name, truth)
            # GT points of every pose (no noise) in that pose's frame, for the coverage
            truth_pts = truth_clouds(truth, noise_mm=0.0)[0]
            hint = {"axis": "y", "step_deg": step}
            runs = {"hint": evaluate(clouds, p2l, meshes, truth_pts, hint),
                    "no_hint": evaluate(clouds, p2l, meshes, truth_pts, None),
                    "bad_pose": evaluate(clouds, p2l, meshes, truth_pts, None,
                                         bad_pose=len(clouds) // 2)}
            report[name] = {"source": "truth depth" if args.from_truth else "pipeline",
                            "poses": len(clouds), "runs": runs}
            for run, r in runs.items():
                rows.append((name, run, r))
    print("translation error = displacement of each pose's cloud centroid |(T_est - T_gt) c|")
    print(f"{'case':8s} {'run':9s} {'reg':>5s} {'ok':>3s} {'max rot deg':>11s} {'max cen mm':>10s} "
          f"{'cloud rms':>9s} {'cover':>6s} {'mesh rms':>8s} {'mesh p95':>8s} {'reg s':>6s}")
    for name, run, r in rows:
        print(f"{name:8s} {run:9s} {sum(r['registered']):>2d}/{len(r['registered']):<2d} "
              f"{'yes' if r['all_good_registered'] else 'NO':>3s} "
              f"{np.nanmax(r['rot_err_deg']):11.4f} {np.nanmax(r['centroid_err_mm']):10.3f} "
              f"{r['cloud_rms_mm']:9.4f} {r['coverage']:6.3f} {r['mesh_rms_mm']:8.4f} "
              f"{r['mesh_p95_mm']:8.3f} {r['register_s']:6.1f}")
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "merge.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {out / 'merge.json'}")


if __name__ == "__main__":
    main()
