"""fill: Lanczos interpolation of the holes occlusion leaves; filled pixels are marked."""

from __future__ import annotations

from functools import partial

import numpy as np
import zarr

from .. import reasons
from ..fill import lanczos_fill
from ..parallel import map_tasks, working_poses
from ..store import open_store, output_store

STAGE = "fill"


def _fill_pose(index, fine, rectify, tmp_store, params):
    fi = zarr.open_group(fine, mode="r")
    rect = zarr.open_group(rectify, mode="r")
    out = zarr.open_group(tmp_store, mode="r+")
    disp = fi["disparity"][index]
    if not params.get("enabled", True):
        out["disparity"][index] = disp
        out["filled"][index] = np.zeros(disp.shape, bool)
        return 0
    # only where the projector lights the left view may a hole be part of the workpiece
    reason = rect["left/reason"][index]
    region = (reason != reasons.SHADOW) & (reason != reasons.OUTSIDE_VIEW)
    filled, mask = lanczos_fill(disp, max_hole_px=params.get("max_hole_px", 16),
                                a=params.get("lanczos_a", 2), region=region)
    out["disparity"][index] = filled
    out["filled"][index] = mask
    return int(mask.sum())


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
        counts = map_tasks(partial(_fill_pose, fine=inputs["fine"], rectify=inputs["rectify"],
                                   tmp_store=str(w.root.store.root), params=params), todo)
        w.set_attrs(filled_pixels={poses[i]: c for i, c in zip(todo, counts)})
