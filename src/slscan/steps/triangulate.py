"""triangulate: disparity → 3D points in the left camera's original frame, depth, per-pose PLY.

The points and their normals are stored once, in the pose's PLY. The store keeps the depth
and the filled mask on the rectified left grid; the organised (H, W, 3) grid of points is
:func:`slscan.triangulate.disparity_to_points` of fill's disparity with calibrate's ``Q`` and
``R1`` (the same bytes as the PLY's points), and its normals
:func:`slscan.triangulate.point_normals` of that grid. A paper-size pose's two grids were
54 MB of the store's 59 MB, written, compressed and hashed for every pose, and a copy of what
the PLY holds.
"""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import numpy as np
import zarr

from ..parallel import last_step, map_graphs, row_bands, step, working_poses
from ..ply import ply_vertices, write_ply_parts
from ..store import open_store, output_folder, output_store, task_output
from ..triangulate import mask_points, point_normals, reproject

log = logging.getLogger("slscan")
STAGE = "triangulate"
# rows above and below a band that its normals need (central differences along y)
NORMALS_HALO = 1
# rows per chunk of the store's arrays: fixed (the store's bytes do not depend on the band
# size), and a divisor of parallel.BAND_ROWS, so that a band writes whole chunks of its own
CHUNK_ROWS = 256


def clouds_hold_filled(params: dict) -> bool:
    """Whether the clouds of a triangulate run with ``params`` hold the filled points (the
    one place of this parameter's default: the stage and merge, which needs to know, ask here)."""
    return bool(params.get("include_filled", True))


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


def _disparity(index, fill) -> np.ndarray:
    return zarr.open_group(fill, mode="r")["disparity"][index]


def _pixels(index, fill, fine, rectify) -> dict:
    """The pose's other per-pixel inputs and its confidence scale."""
    fl = zarr.open_group(fill, mode="r")
    fi = zarr.open_group(fine, mode="r")
    rect = zarr.open_group(rectify, mode="r")
    filled, cost = fl["filled"][index], fi["cost"][index]
    white = rect["left/white"][index]
    return {"filled": filled, "cost": cost, "scale": confidence_scale(cost, filled),
            "gray": white if white.dtype == np.uint8 else (white >> 8).astype(np.uint8)}


def _band(disp, pix: dict, band, Q, R1, include_filled) -> dict:
    """Depth and the PLY's vertices (points, normals, ...) of rows ``band`` = (r0, r1) of one pose."""
    r0, r1 = band
    lo, hi = max(r0 - NORMALS_HALO, 0), min(r1 + NORMALS_HALO, disp.shape[0])
    # the band's own rows and their halo, reprojected here (the same bytes as the whole grid's)
    near = mask_points(reproject(disp, Q, R1, rows=(lo, hi)), disp[lo:hi])
    normals = point_normals(near)[r0 - lo:r1 - lo]
    points, filled = near[r0 - lo:r1 - lo], pix["filled"][r0:r1]
    # a normal is NaN wherever its point is; a component sum is finite only where all are
    keep = np.isfinite(normals[..., 0] + normals[..., 1] + normals[..., 2])
    if not include_filled:
        keep &= ~filled
    conf = confidence_of(pix["cost"][r0:r1], filled, pix["scale"])
    # raster order within the band, bands in order: the pose's raster order (flat indices
    # and np.take: numpy's boolean gather, and its fancy indexing, of whole (x, y, z) points
    # take slow paths, ~7x and ~4x slower)
    idx = np.flatnonzero(keep)

    def kept(a):
        return np.take(a.reshape((-1,) + a.shape[2:]), idx, axis=0)

    return {"rows": band, "depth": np.ascontiguousarray(points[..., 2]),
            "n_filled": int((keep & filled).sum()),
            "ply": ply_vertices(kept(points), kept(normals), kept(pix["gray"][r0:r1]), kept(filled),
                                kept(conf))}


def _rows_of(bands, name, c0, c1) -> np.ndarray:
    """Rows [c0, c1) of the bands' ``name`` (a view when one band holds them all)."""
    parts = [b[name][max(c0, b["rows"][0]) - b["rows"][0]:min(c1, b["rows"][1]) - b["rows"][0]]
             for b in bands if b["rows"][0] < c1 and c0 < b["rows"][1]]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _write_chunks(index, rows, bands, pix, tmp_store) -> None:
    """One chunk of rows of every array: whole chunks, so the writes of a pose run side by
    side and no band waits for the whole pose."""
    c0, c1 = rows
    out = task_output(tmp_store)
    out["depth"][index, c0:c1] = _rows_of(bands, "depth", c0, c1)
    out["filled"][index, c0:c1] = pix["filled"][c0:c1]


def _write_cloud(index, bands, clouds_dir, poses) -> dict:
    parts = [b["ply"] for b in bands]
    write_ply_parts(Path(clouds_dir) / f"{poses[index]}.ply", parts)
    return {"pose": poses[index], "points": sum(len(p) for p in parts),
            "filled": sum(b["n_filled"] for b in bands)}


def _summary(cloud, *_chunks_written) -> dict:
    return cloud


def _pose_graph(index, fill, fine, rectify, Q, R1, tmp_store, clouds_dir, poses, include_filled, height):
    """Reads -> one task per row band (reprojection, normals, the PLY's vertices) -> the
    writes, a task per chunk of rows and one for the PLY, side by side on the workers."""
    disp = step(_disparity, index, fill)
    pix = step(_pixels, index, fill, fine, rectify)
    ranges = row_bands(height)
    bands = [step(_band, disp, pix, b, Q, R1, include_filled) for b in ranges]
    writes = []
    for c0, c1 in row_bands(height, CHUNK_ROWS):
        near = [band for band, (r0, r1) in zip(bands, ranges) if r0 < c1 and c0 < r1]
        writes.append(step(_write_chunks, index, (c0, c1), near, pix, tmp_store))
    return last_step(_summary, step(_write_cloud, index, bands, clouds_dir, poses), *writes)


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
        chunks = (1, min(CHUNK_ROWS, shape[1]), shape[2])
        w.create("depth", shape, "float32", ("pose", "y", "x"), "mm", chunks=chunks,
                 description="Z of the point in the left camera frame (rectified left grid)")
        w.create("filled", shape, "bool", ("pose", "y", "x"), "1", chunks=chunks,
                 description="true: the point comes from a filled (interpolated) disparity")
        summary = map_graphs(partial(_pose_graph, fill=inputs["fill"], fine=inputs["fine"],
                                     rectify=inputs["rectify"], Q=cal["Q"][...], R1=cal["R1"][...],
                                     tmp_store=str(w.root.store.root), clouds_dir=str(tmp_clouds),
                                     poses=poses, include_filled=clouds_hold_filled(params),
                                     height=shape[1]),
                             working_poses(poses, failed))
        w.set_attrs(clouds=summary)
    for pose, why in failed.items():
        log.warning("pose %s has no cloud: %s", pose, why)
