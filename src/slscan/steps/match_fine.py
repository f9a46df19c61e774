"""match_fine: sub-pixel disparity (precise) or SSD inside the block (paper)."""

from __future__ import annotations

from functools import partial

import zarr

from .. import reasons
from ..match import match_fine
from ..parallel import last_step, map_graphs, step, threads_per_task, working_poses
from ..store import open_store, output_store, task_output
from .match_coarse import FINE_MAPS, read_maps

STAGE = "match_fine"
# config.yaml's match keys -> match_fine's keyword arguments
_FINE_PARAMS = {"lr_tolerance_px": "lr_tol_px", "continuity_tolerance_px": "continuity_tol_px"}


def _read_frames(rectify, cam, index):
    return zarr.open_group(rectify, mode="r")[f"{cam}/frames"][index]


def _read_coarse(coarse, index):
    co = zarr.open_group(coarse, mode="r")
    return co["disparity"][index], co["reason"][index]


def _match(left, right, coarse, frames, mode, kw):
    if mode == "paper":
        left, right = {**left, "frames": frames[0]}, {**right, "frames": frames[1]}
    return match_fine(left, right, coarse, mode=mode, **kw)


def _write_pose(index, result, tmp_store):
    out = task_output(tmp_store)
    out["disparity"][index], out["cost"][index], out["reason"][index] = result
    return index


def _pose_graph(index, rectify, coarse, tmp_store, mode, kw):
    """The inputs read side by side -> the match (match_fine threads its row bands itself)
    -> write."""
    left = step(read_maps, rectify, "left", index, FINE_MAPS)
    right = step(read_maps, rectify, "right", index, FINE_MAPS)
    frames = [step(_read_frames, rectify, cam, index) for cam in ("left", "right")] \
        if mode == "paper" else None
    matched = step(_match, left, right, step(_read_coarse, coarse, index), frames, mode, kw)
    return last_step(_write_pose, index, matched, tmp_store)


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
        todo = working_poses(poses, attrs["failed_poses"])
        if mode == "precise":
            # several poses fill the cores by themselves (the stage alone at 4 poses on 2
            # cores, paired runs: ~10 % less time with one thread each); a lone pose matches
            # its row bands on the idle cores (the bands are independent: the same bytes)
            kw["threads"] = threads_per_task(len(todo))
        map_graphs(partial(_pose_graph, rectify=inputs["rectify"], coarse=inputs["coarse"],
                           tmp_store=str(w.root.store.root), mode=mode, kw=kw), todo)
