"""match_coarse: the paper's block search on the rectified grid."""

from __future__ import annotations

from functools import partial

import numpy as np
import zarr

from .. import reasons
from ..match import disparity_range, match_coarse
from ..parallel import last_step, map_graphs, step, working_poses
from ..store import open_store, output_store, task_output

STAGE = "match_coarse"
# what each matcher reads of a camera's rectified maps (the white frame neither; the row
# coordinate only the fine match): a third less to decompress than all of them
COARSE_MAPS = ("col_index", "row_index", "col_coord", "reason")
FINE_MAPS = COARSE_MAPS + ("row_coord",)


def convergence_distance(R, T) -> float | None:
    """Distance (mm, along the left optical axis) where the two optical axes pass closest.

    None when the axes are (nearly) parallel or meet behind the rig.
    """
    R, T = np.asarray(R, float), np.asarray(T, float).ravel()
    c2 = -R.T @ T                      # right camera centre in the left frame
    d1, d2 = np.array([0.0, 0.0, 1.0]), R.T @ np.array([0.0, 0.0, 1.0])
    n = np.cross(d1, d2)
    if np.linalg.norm(n) < 1e-6:
        return None
    # closest point on axis 1: solve s d1 - t d2 = c2 in least squares
    s, t = np.linalg.lstsq(np.stack([d1, -d2], axis=1), c2, rcond=None)[0]
    return float(s) if s > 0 and t > 0 else None


def working_range(calib_group, params: dict) -> tuple:
    """(z_min, z_max) in mm: from config, else around the rig's convergence distance."""
    z_c = convergence_distance(calib_group["R"][...], calib_group["T"][...])
    baseline = float(np.linalg.norm(calib_group["T"][...]))
    if z_c is None:
        z_c = 4.0 * baseline           # a parallel rig: the usual baseline/depth ratio
    z_min = params.get("z_min_mm") or 0.5 * z_c
    z_max = params.get("z_max_mm") or 2.0 * z_c
    return float(z_min), float(z_max)


def read_maps(rectify: str, cam: str, index: int, names) -> dict:
    """Maps ``names`` of camera ``cam`` of pose ``index`` of the rectify store at ``rectify``."""
    group = zarr.open_group(rectify, mode="r")
    return {name: group[f"{cam}/{name}"][index] for name in names}


def _match(left, right, d_range):
    return match_coarse(left, right, min_disp=d_range[0], max_disp=d_range[1])


def _write_pose(index, result, tmp_store):
    out = task_output(tmp_store)
    out["disparity"][index], out["reason"][index] = result
    return index


def _pose_graph(index, rectify, tmp_store, d_range):
    """Both cameras' maps read side by side -> the match (rows depend on each other through
    the ambiguous-label fallback of match.py, so one task) -> write."""
    left = step(read_maps, rectify, "left", index, COARSE_MAPS)
    right = step(read_maps, rectify, "right", index, COARSE_MAPS)
    return last_step(_write_pose, index, step(_match, left, right, d_range), tmp_store)


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``rectify``, ``calibrate``; outputs: ``store`` (match_coarse.zarr)."""
    rect = open_store(inputs["rectify"], "rectify")
    cal = open_store(inputs["calibrate"], "calibrate")
    z_min, z_max = working_range(cal, params)
    d_range = disparity_range(cal["P1"][...], cal["P2"][...], z_min, z_max)
    poses = rect.attrs["poses"]
    shape = rect["left/col_coord"].shape
    attrs = {"poses": poses, "z_range_mm": [z_min, z_max], "disparity_range_px": list(d_range),
             "failed_poses": rect.attrs.get("failed_poses", {})}
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        w.create("disparity", shape, "float32", ("pose", "y", "x"), "px",
                 description="block-level disparity x_left - x_right, NaN none")
        # a failed pose is never written: its pixels read as POSE_FAILED
        w.create("reason", shape, "uint8", ("pose", "y", "x"), "code", fill_value=reasons.POSE_FAILED,
                 attrs={"legend": reasons.legend()})
        map_graphs(partial(_pose_graph, rectify=inputs["rectify"], tmp_store=str(w.root.store.root),
                           d_range=tuple(float(d) for d in d_range)),
                   working_poses(poses, attrs["failed_poses"]))
