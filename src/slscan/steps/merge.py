"""merge: register the rotated poses and merge them into one cloud and mesh (pose 0's frame)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import yaml

from ..errors import SlscanError
from ..merge import merge_clouds, mesh_from_cloud, register_poses, write_cloud_ply, write_mesh_ply
from ..store import jsonable, open_store, output_store

log = logging.getLogger("slscan")
STAGE = "merge"


def pose_clouds(tri, include_filled: bool) -> tuple:
    """Per-pose (points, normals) of the measured (and optionally filled) pixels."""
    clouds, normals = [], []
    for i in range(tri["points"].shape[0]):
        p, n = tri["points"][i].reshape(-1, 3), tri["normals"][i].reshape(-1, 3)
        keep = np.isfinite(p).all(axis=1) & np.isfinite(n).all(axis=1)
        if not include_filled:
            keep &= ~tri["filled"][i].reshape(-1)
        clouds.append(p[keep].astype(np.float64))
        normals.append(n[keep].astype(np.float64))
    return clouds, normals


def single_pose(points: np.ndarray, voxel_mm) -> dict:
    """What register_poses returns, for a scan of one pose (identity, nothing to check)."""
    from ..merge import voxel_levels
    levels, spacing = voxel_levels([points], voxel_mm)
    return {"transforms": np.eye(4)[None], "registered": [True], "fitness": [1.0],
            "inlier_rmse_mm": [0.0], "reasons": ["the only pose"], "edges": [],
            "voxel_mm": float(levels[0]), "spacing_mm": float(spacing)}


def _write_yaml(path: Path, data) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(yaml.safe_dump(jsonable(data), sort_keys=False))
    os.replace(tmp, path)


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``triangulate``, ``ingest``; outputs: ``store``, ``cloud``, ``mesh``, ``poses``."""
    tri = open_store(inputs["triangulate"], "triangulate")
    ing = open_store(inputs["ingest"], "ingest")
    poses = tri.attrs["poses"]
    failed = tri.attrs.get("failed_poses", {})
    clouds, normals = pose_clouds(tri, params.get("include_filled", False))
    usable = [i for i, p in enumerate(poses) if p not in failed and len(clouds[i]) > 0]
    if not usable:
        raise SlscanError(f"archive {ing.attrs['archive']}: no pose has any point to merge")
    hint = ing.attrs["rig"].get("turntable") if params.get("use_turntable_hint", True) else None
    if len(usable) == 1:   # one pose: nothing to register, its own frame is the model's
        reg = single_pose(clouds[usable[0]], params.get("voxel_mm"))
    else:
        # motion: "turntable" (one axis, an angle per pose) or "free" (a part moved by hand)
        reg = register_poses([clouds[i] for i in usable], [normals[i] for i in usable],
                             voxel_mm=params.get("voxel_mm"), hint=hint,
                             motion=params.get("motion", "turntable"))
    if not any(reg["registered"]):
        # the first usable pose is the model's frame by definition, whatever its neighbours do
        reg["transforms"][0] = np.eye(4)
        reg["registered"][0] = True
        reg["reasons"][0] = f"reference pose; no other pose registered ({reg['reasons'][0]})"
    n = len(poses)
    transforms = np.full((n, 4, 4), np.nan)
    registered = np.zeros(n, bool)
    per_pose = []
    k = 0
    for i, pose in enumerate(poses):
        rec = {"pose": pose, "registered": False, "fitness": None, "rmse_mm": None, "reason": None}
        if i in usable:
            transforms[i] = reg["transforms"][k]
            registered[i] = bool(reg["registered"][k])
            rec.update(registered=bool(registered[i]), fitness=float(reg["fitness"][k]),
                       rmse_mm=float(reg["inlier_rmse_mm"][k]), reason=reg["reasons"][k])
            k += 1
        else:
            rec["reason"] = failed.get(pose, "no points")
        if not rec["registered"]:
            log.warning("pose %s left out of the merged model: %s", pose, rec["reason"])
        per_pose.append(rec)
    idx = [i for i in range(n) if registered[i]]
    # the model keeps the scan's detail: a voxel of about two point spacings
    cloud_voxel = params.get("cloud_voxel_mm") or 2.0 * float(reg["spacing_mm"])
    pts, nrm = merge_clouds([clouds[i] for i in idx], transforms[idx], cloud_voxel,
                            normals=[normals[i] for i in idx])
    verts, tris = mesh_from_cloud(pts, nrm)
    turntable = reg.get("turntable")
    if turntable is not None:  # angles keyed by pose id (register_poses counts usable poses)
        turntable = {**turntable, "angles_deg": {
            poses[usable[k]]: a for k, a in (turntable.get("angles_deg") or {}).items()}}
    attrs = {"poses": poses, "per_pose": per_pose, "voxel_mm": reg["voxel_mm"], "cloud_voxel_mm": cloud_voxel,
             "turntable": turntable,
             "edges": reg.get("edges", []), "frame": "left camera of the first registered pose, mm"}
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        w.write("poses", transforms, ("pose", "row", "col"), "mm",
                description="pose -> reference pose's left camera frame (4x4; NaN: not registered)")
        write_cloud_ply(outputs["cloud"], pts, nrm)
        write_mesh_ply(outputs["mesh"], verts, tris)
        _write_yaml(Path(outputs["poses"]), {
            "frame": attrs["frame"], "voxel_mm": float(reg["voxel_mm"]), "turntable": turntable,
            "poses": [{**r, "transform": None if not r["registered"] else
                       np.round(transforms[i], 6).tolist()} for i, r in enumerate(per_pose)]})
    log.info("merged %d of %d poses: %d points, %d triangles", len(idx), n, len(pts), len(tris))
