"""triangulate: disparity → 3D points in the left camera's original frame, depth, per-pose PLY."""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import numpy as np
import zarr

from ..parallel import last_step, map_graphs, row_bands, step, working_poses
from ..ply import write_ply
from ..store import open_store, output_folder, output_store, task_output
from ..triangulate import mask_points, point_normals, reproject

log = logging.getLogger("slscan")
STAGE = "triangulate"
# rows above and below a band that its normals need (central differences along y)
NORMALS_HALO = 1


def confidence_scale(cost: np.ndarray, filled: np.ndarray) -> float:
    """The median cost of the measured pixels: the scale of :func:`confidence_of`."""
    ok = np.isfinite(cost) & ~filled
    return float(np.median(cost[ok])) if ok.any() else 1.0


def confidence_of(cost: np.ndarray, filled: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Per-pixel confidence in [0, 1]: 1 / (1 + cost / median cost); 0 for filled pixels.

    Parameters
    ----------
    cost : (H, W) float32
        Match residual (lower is better), NaN where none.
    filled : (H, W) bool
        Interpolated pixels.
    scale : float, optional
        The median cost; default :func:`confidence_scale` of these pixels. A row band of a
        pose passes the whole pose's, so that the bands give the pose's values exactly.

    Returns
    -------
    (H, W) float32
    """
    ok = np.isfinite(cost) & ~filled
    if scale is None:
        scale = confidence_scale(cost, filled)
    conf = 1.0 / (1.0 + np.where(ok, cost, np.inf) / max(scale, 1e-6))
    return np.where(ok, conf, 0.0).astype(np.float32)


def _points(index, fill, Q, R1) -> tuple:
    """The pose's disparity and its reprojection, not yet masked (see :func:`reproject`)."""
    disp = zarr.open_group(fill, mode="r")["disparity"][index]
    return disp, reproject(disp, Q, R1)


def _pixels(index, fill, fine, rectify) -> dict:
    """The pose's other per-pixel inputs and its confidence scale."""
    fl = zarr.open_group(fill, mode="r")
    fi = zarr.open_group(fine, mode="r")
    rect = zarr.open_group(rectify, mode="r")
    filled, cost = fl["filled"][index], fi["cost"][index]
    white = rect["left/white"][index]
    return {"filled": filled, "cost": cost, "scale": confidence_scale(cost, filled),
            "gray": white if white.dtype == np.uint8 else (white >> 8).astype(np.uint8)}


def _band(raw, pix: dict, band, include_filled) -> dict:
    """Points, normals and the PLY's points of rows ``band`` = (r0, r1) of one pose."""
    r0, r1 = band
    disp, pts = raw
    lo, hi = max(r0 - NORMALS_HALO, 0), min(r1 + NORMALS_HALO, pts.shape[0])
    # masked on a copy: the neighbour bands read these rows as their halo
    near = mask_points(pts[lo:hi].copy(), disp[lo:hi])
    normals = point_normals(near)[r0 - lo:r1 - lo]
    points, filled = near[r0 - lo:r1 - lo], pix["filled"][r0:r1]
    # a normal is NaN wherever its point is; a component sum is finite only where all are
    keep = np.isfinite(normals[..., 0] + normals[..., 1] + normals[..., 2])
    if not include_filled:
        keep &= ~filled
    conf = confidence_of(pix["cost"][r0:r1], filled, pix["scale"])
    # raster order within the band, bands in order: the pose's raster order (flat indices:
    # numpy's boolean gather of whole (x, y, z) points takes a slow path)
    idx = np.flatnonzero(keep)

    def kept(a):
        return a.reshape((-1,) + a.shape[2:])[idx]

    return {"points": points, "normals": normals, "n_filled": int((keep & filled).sum()),
            "ply": (kept(points), kept(normals), kept(pix["gray"][r0:r1]), kept(filled), kept(conf))}


def _write_points(index, bands, pix, tmp_store) -> None:
    out = task_output(tmp_store)
    pts = np.concatenate([b["points"] for b in bands])
    out["points"][index] = pts
    out["depth"][index] = pts[..., 2]
    out["filled"][index] = pix["filled"]


def _write_normals(index, bands, tmp_store) -> None:
    task_output(tmp_store)["normals"][index] = np.concatenate([b["normals"] for b in bands])


def _write_cloud(index, bands, clouds_dir, poses) -> dict:
    cols = [np.concatenate([b["ply"][k] for b in bands]) for k in range(5)]
    write_ply(Path(clouds_dir) / f"{poses[index]}.ply", *cols)
    return {"pose": poses[index], "points": len(cols[0]), "filled": sum(b["n_filled"] for b in bands)}


def _summary(_points_written, _normals_written, cloud) -> dict:
    return cloud


def _pose_graph(index, fill, fine, rectify, Q, R1, tmp_store, clouds_dir, poses, include_filled, height):
    """Reads (points; the other inputs) -> one task per row band -> three writes (points,
    depth and filled; normals; the PLY): each stage's tasks side by side on the workers."""
    raw = step(_points, index, fill, Q, R1)
    pix = step(_pixels, index, fill, fine, rectify)
    bands = [step(_band, raw, pix, b, include_filled) for b in row_bands(height)]
    return last_step(_summary, step(_write_points, index, bands, pix, tmp_store),
                     step(_write_normals, index, bands, tmp_store),
                     step(_write_cloud, index, bands, clouds_dir, poses))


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
        summary = map_graphs(partial(_pose_graph, fill=inputs["fill"], fine=inputs["fine"],
                                     rectify=inputs["rectify"], Q=cal["Q"][...], R1=cal["R1"][...],
                                     tmp_store=str(w.root.store.root), clouds_dir=str(tmp_clouds),
                                     poses=poses, include_filled=params.get("include_filled", True),
                                     height=shape[1]),
                             working_poses(poses, failed))
        w.set_attrs(clouds=summary)
    for pose, why in failed.items():
        log.warning("pose %s has no cloud: %s", pose, why)
