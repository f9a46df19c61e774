"""triangulate: disparity → 3D points in the left camera's original frame, depth, per-pose PLY."""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import numpy as np
import zarr

from ..parallel import map_tasks, working_poses
from ..ply import write_ply
from ..store import open_store, output_folder, output_store
from ..triangulate import disparity_to_points, point_normals

log = logging.getLogger("slscan")
STAGE = "triangulate"


def confidence_of(cost: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Per-pixel confidence in [0, 1]: 1 / (1 + cost / median cost); 0 for filled pixels."""
    ok = np.isfinite(cost) & ~filled
    scale = float(np.median(cost[ok])) if ok.any() else 1.0
    conf = 1.0 / (1.0 + np.where(ok, cost, np.inf) / max(scale, 1e-6))
    return np.where(ok, conf, 0.0).astype(np.float32)


def _triangulate_pose(index, fill, fine, rectify, Q, R1, tmp_store, clouds_dir, poses, include_filled):
    fl = zarr.open_group(fill, mode="r")
    fi = zarr.open_group(fine, mode="r")
    rect = zarr.open_group(rectify, mode="r")
    out = zarr.open_group(tmp_store, mode="r+")
    disp, filled = fl["disparity"][index], fl["filled"][index]
    points = disparity_to_points(disp, Q, R1)
    normals = point_normals(points)
    out["points"][index] = points
    out["normals"][index] = normals
    out["depth"][index] = points[..., 2]
    out["filled"][index] = filled
    # a normal is NaN wherever its point is; a component sum is finite only where all are
    keep = np.isfinite(normals[..., 0] + normals[..., 1] + normals[..., 2])
    if not include_filled:
        keep &= ~filled
    white = rect["left/white"][index]
    gray = white if white.dtype == np.uint8 else (white >> 8).astype(np.uint8)
    conf = confidence_of(fi["cost"][index], filled)
    write_ply(Path(clouds_dir) / f"{poses[index]}.ply", points[keep], normals[keep], gray[keep],
              filled[keep], conf[keep])
    return {"pose": poses[index], "points": int(keep.sum()), "filled": int((keep & filled).sum())}


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``fill``, ``fine``, ``rectify``, ``calibrate``; outputs: ``store``, ``clouds``."""
    fl = open_store(inputs["fill"], "fill")
    cal = open_store(inputs["calibrate"], "calibrate")
    poses = fl.attrs["poses"]
    failed = fl.attrs.get("failed_poses", {})
    shape = fl["disparity"].shape
    attrs = {"poses": poses, "failed_poses": failed, "frame": "left camera, original (unrectified), mm"}
    # the clouds go into place before the store does: a finished store means both are
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w, \
            output_folder(outputs["clouds"]) as tmp_clouds:
        w.create("points", shape + (3,), "float32", ("pose", "y", "x", "xyz"), "mm",
                 description="3D point of each rectified left pixel, left camera frame")
        w.create("normals", shape + (3,), "float32", ("pose", "y", "x", "xyz"), "1",
                 description="unit normal, oriented towards the left camera")
        w.create("depth", shape, "float32", ("pose", "y", "x"), "mm",
                 description="Z of the point in the left camera frame (rectified left grid)")
        w.create("filled", shape, "bool", ("pose", "y", "x"), "1",
                 description="true: the point comes from a filled (interpolated) disparity")
        summary = map_tasks(partial(_triangulate_pose, fill=inputs["fill"], fine=inputs["fine"],
                                    rectify=inputs["rectify"], Q=cal["Q"][...], R1=cal["R1"][...],
                                    tmp_store=str(w.root.store.root), clouds_dir=str(tmp_clouds),
                                    poses=poses, include_filled=params.get("include_filled", True)),
                            working_poses(poses, failed))
        w.set_attrs(clouds=summary)
    for pose, why in failed.items():
        log.warning("pose %s has no cloud: %s", pose, why)
