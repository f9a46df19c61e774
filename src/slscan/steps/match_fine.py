"""match_fine: sub-pixel disparity (precise) or SSD inside the block (paper)."""

from __future__ import annotations

from functools import partial

import zarr

from .. import reasons
from ..match import match_fine
from ..parallel import map_tasks, working_poses
from ..store import open_store, output_store
from .match_coarse import read_maps

STAGE = "match_fine"
# config.yaml's match keys -> match_fine's keyword arguments
_FINE_PARAMS = {"lr_tolerance_px": "lr_tol_px", "continuity_tolerance_px": "continuity_tol_px"}


def _match_pose(index, rectify, coarse, tmp_store, mode, kw):
    rect = zarr.open_group(rectify, mode="r")
    co = zarr.open_group(coarse, mode="r")
    out = zarr.open_group(tmp_store, mode="r+")
    left, right = read_maps(rect, "left", index), read_maps(rect, "right", index)
    if mode == "paper":
        left["frames"], right["frames"] = rect["left/frames"][index], rect["right/frames"][index]
    disp, cost, reason = match_fine(left, right, (co["disparity"][index], co["reason"][index]),
                                    mode=mode, **kw)
    out["disparity"][index] = disp
    out["cost"][index] = cost
    out["reason"][index] = reason
    return index


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``rectify``, ``coarse``; outputs: ``store`` (match_fine.zarr)."""
    rect = open_store(inputs["rectify"], "rectify")
    co = open_store(inputs["coarse"], "match_coarse")
    mode = params.get("mode", "precise")
    kw = {arg: params[k] for k, arg in _FINE_PARAMS.items() if params.get(k) is not None} \
        if mode == "precise" else {}
    kw["min_disp"], kw["max_disp"] = co.attrs["disparity_range_px"]
    poses = rect.attrs["poses"]
    shape = rect["left/col_coord"].shape
    attrs = {"poses": poses, "mode": mode, "failed_poses": rect.attrs.get("failed_poses", {}),
             "disparity_range_px": co.attrs["disparity_range_px"]}
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        w.create("disparity", shape, "float32", ("pose", "y", "x"), "px",
                 description=f"sub-pixel disparity x_left - x_right ({mode} mode), NaN none")
        w.create("cost", shape, "float32", ("pose", "y", "x"),
                 "projector px" if mode == "precise" else "DN^2",
                 description="match residual (lower is better)")
        # a failed pose is never written: its pixels read as POSE_FAILED
        w.create("reason", shape, "uint8", ("pose", "y", "x"), "code", fill_value=reasons.POSE_FAILED,
                 attrs={"legend": reasons.legend()})
        map_tasks(partial(_match_pose, rectify=inputs["rectify"], coarse=inputs["coarse"],
                          tmp_store=str(w.root.store.root), mode=mode, kw=kw),
                  working_poses(poses, attrs["failed_poses"]))
