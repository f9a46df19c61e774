"""Bench of the merge kernel: pose errors, merged-cloud accuracy and coverage, mesh error.

Real pipeline output:  python bench/merge.py vessel bracket
  reads results/NAME/clouds/*.ply (measured points only: filled == 0) and the truth
  data/NAME.truth/truth.zarr (attrs part_to_left, poses; meshes/<pose>.ply).
Synthetic scene (tests/test_merge.py's turntable): python bench/merge.py --synthetic
Each case runs three ways: with the rig.yaml hint, without it, and with one pose made
unusable (replaced by random points). Prints a table, writes bench/out/merge.json.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from slscan.merge import merge_clouds, mesh_from_cloud, register_poses  # noqa: E402
from test_merge import distance_to_mesh, pose_errors, turntable_views  # noqa: E402

COVER_MM = 0.5


def load_case(name):
    import zarr
    truth = ROOT / "data" / f"{name}.truth"
    attrs = dict(zarr.open_group(str(truth / "truth.zarr"), mode="r").attrs)
    poses = [str(p) for p in attrs["poses"]]
    clouds = []
    for pose in poses:
        pcd = o3d.t.io.read_point_cloud(str(ROOT / "results" / name / "clouds" / f"{pose}.ply"))
        pts = pcd.point.positions.numpy().astype(np.float64)
        if "filled" in pcd.point:
            pts = pts[pcd.point["filled"].numpy().ravel() == 0]
        clouds.append(pts)
    mesh = o3d.io.read_triangle_mesh(str(truth / "meshes" / f"{poses[0]}.ply"))
    hint = attrs.get("turntable")
    return clouds, np.array(attrs["part_to_left"], np.float64), mesh, hint


def evaluate(clouds, part_to_left, gt_mesh0, hint, bad_pose=None):
    clouds = list(clouds)
    if bad_pose is not None:
        rng = np.random.default_rng(1)
        c = clouds[bad_pose]
        clouds[bad_pose] = rng.uniform(c.min(axis=0), c.max(axis=0), c.shape)
    t0 = time.perf_counter()
    res = register_poses(clouds, hint=hint)
    t_reg = time.perf_counter() - t0
    ok = res["registered"]
    err = pose_errors(np.where(ok[:, None, None], res["transforms"], np.eye(4)), part_to_left)
    err[~ok] = np.nan
    out = dict(registered=ok.tolist(), reasons=res["reasons"], rot_err_deg=err[:, 0].tolist(),
               trans_err_mm=err[:, 1].tolist(), fitness=res["fitness"].tolist(),
               inlier_rmse_mm=res["inlier_rmse_mm"].tolist(), voxel_mm=res["voxel_mm"],
               register_s=t_reg)
    if ok.sum() < 2:
        return out
    voxel = res["spacing_mm"]
    pts, nrm = merge_clouds(clouds, res["transforms"], voxel_mm=voxel)
    d = distance_to_mesh(gt_mesh0, pts)
    o3d.utility.random.seed(0)
    gt_samples = np.asarray(gt_mesh0.sample_points_uniformly(50000).points)
    tree = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    near = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt_samples))
                      .compute_point_cloud_distance(tree))
    t0 = time.perf_counter()
    verts, tris = mesh_from_cloud(pts, nrm)
    dv = distance_to_mesh(gt_mesh0, verts)
    out.update(merged_points=len(pts), cloud_rms_mm=float(np.sqrt(np.mean(d ** 2))),
               coverage=float(np.mean(near < COVER_MM)), mesh_vertices=len(verts),
               mesh_rms_mm=float(np.sqrt(np.mean(dv ** 2))), mesh_p95_mm=float(np.percentile(dv, 95)),
               mesh_s=time.perf_counter() - t0)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="archive names (results/NAME, data/NAME.truth)")
    ap.add_argument("--synthetic", action="store_true", help="run on the synthetic turntable")
    ap.add_argument("--poses", type=int, default=8, help="synthetic: number of poses")
    args = ap.parse_args(argv)
    cases = {}
    if args.synthetic:
        step = 360.0 / args.poses
        mesh, clouds, p2l = turntable_views(n_poses=args.poses, step_deg=step, size=(480, 360),
                                            focal_px=1050.0)
        cases["synthetic"] = (clouds, p2l, o3d.geometry.TriangleMesh(mesh).transform(p2l[0]),
                              {"axis": "y", "step_deg": step})
    for name in args.names:
        cases[name] = load_case(name)
    report = {}
    for name, (clouds, p2l, gt0, hint) in cases.items():
        runs = {"hint": evaluate(clouds, p2l, gt0, hint) if hint else None,
                "no_hint": evaluate(clouds, p2l, gt0, None),
                "bad_pose": evaluate(clouds, p2l, gt0, hint, bad_pose=len(clouds) // 2)}
        report[name] = runs
        print(f"\n{name}: {len(clouds)} poses")
        print(f"{'run':9s} {'reg':>5s} {'max rot deg':>11s} {'max tr mm':>9s} {'cloud rms':>9s} "
              f"{'cover':>6s} {'mesh rms':>8s} {'reg s':>6s}")
        for run, r in runs.items():
            if r is None:
                continue
            print(f"{run:9s} {sum(r['registered']):>2d}/{len(r['registered']):<2d} "
                  f"{np.nanmax(r['rot_err_deg']):11.4f} {np.nanmax(r['trans_err_mm']):9.3f} "
                  f"{r.get('cloud_rms_mm', np.nan):9.4f} {r.get('coverage', np.nan):6.3f} "
                  f"{r.get('mesh_rms_mm', np.nan):8.4f} {r['register_s']:6.1f}")
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "merge.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"\nwrote {out / 'merge.json'}")


if __name__ == "__main__":
    main()
