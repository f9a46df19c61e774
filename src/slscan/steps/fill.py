"""fill: Lanczos interpolation of the holes occlusion leaves; filled pixels are marked."""

from __future__ import annotations

from functools import partial

import numpy as np
import zarr

from .. import reasons
from ..fill import assemble_fill, fill_band, fill_inputs, fillable, hole_bounds
from ..parallel import last_step, map_graphs, map_tasks, row_bands, step, working_poses
from ..store import open_store, output_store, task_output

STAGE = "fill"


def _read_pose(index, fine, rectify, params) -> tuple:
    """The pose's disparity and the holes that may be filled (whole pose)."""
    fi = zarr.open_group(fine, mode="r")
    rect = zarr.open_group(rectify, mode="r")
    disp = fi["disparity"][index]
    # only where the projector lights the left view may a hole be part of the workpiece
    reason = rect["left/reason"][index]
    region = (reason != reasons.SHADOW) & (reason != reasons.OUTSIDE_VIEW)
    return fill_inputs(disp, params.get("max_hole_px", 16), params.get("lanczos_a", 2), region)


def _bounds(pose, band, max_hole_px):
    return hole_bounds(*pose, max_hole_px, band)


def _todo(pose, bounds):
    return fillable(pose[1], [b["bounded"] for b in bounds])


def _values(pose, todo, bounds):
    return fill_band(pose[0], todo, bounds)


def _write_pose(index, pose, parts, tmp_store) -> int:
    out = task_output(tmp_store)
    filled, mask = assemble_fill(pose[0], parts)
    out["disparity"][index] = filled
    out["filled"][index] = mask
    return int(mask.sum())


def _copy_pose(index, fine, tmp_store) -> int:
    """fill.enabled false: the measured disparity as it is, nothing filled."""
    fi = zarr.open_group(fine, mode="r")
    out = task_output(tmp_store)
    disp = fi["disparity"][index]
    out["disparity"][index] = disp
    out["filled"][index] = np.zeros(disp.shape, bool)
    return 0


def _pose_graph(index, fine, rectify, tmp_store, params, height):
    """read (whole pose) -> gap bounds per row band -> the fillable holes (whole pose: a hole
    is filled only when all of it is bounded) -> values per row band -> write."""
    pose = step(_read_pose, index, fine, rectify, params)
    bands = row_bands(height)
    bounds = [step(_bounds, pose, b, params.get("max_hole_px", 16)) for b in bands]
    todo = step(_todo, pose, bounds)
    parts = [step(_values, pose, todo, b) for b in bounds]
    return last_step(_write_pose, index, pose, parts, tmp_store)


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``fine``, ``rectify``; outputs: ``store`` (fill.zarr)."""
    fi = open_store(inputs["fine"], "match_fine")
    poses = fi.attrs["poses"]
    shape = fi["disparity"].shape
    attrs = {"poses": poses, "mode": fi.attrs["mode"], "failed_poses": fi.attrs.get("failed_poses", {})}
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        w.create("disparity", shape, "float32", ("pose", "y", "x"), "px",
                 description="measured + filled disparity, NaN none")
        w.create("filled", shape, "bool", ("pose", "y", "x"), "1",
                 description="true: interpolated by the fill stage, not measured")
        todo = working_poses(poses, attrs["failed_poses"])
        tmp = str(w.root.store.root)
        if params.get("enabled", True):
            counts = map_graphs(partial(_pose_graph, fine=inputs["fine"], rectify=inputs["rectify"],
                                        tmp_store=tmp, params=params, height=shape[1]), todo)
        else:
            counts = map_tasks(partial(_copy_pose, fine=inputs["fine"], tmp_store=tmp), todo)
        w.set_attrs(filled_pixels={poses[i]: c for i, c in zip(todo, counts)})
