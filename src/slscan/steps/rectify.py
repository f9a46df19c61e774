"""rectify: the decoded maps (and, in paper mode, the frames) onto the rectified grid."""

from __future__ import annotations

import logging
from functools import partial

import zarr

from .. import reasons
from ..archive import CAMERAS
from ..epipolar import epipolar_check
from ..errors import SlscanError
from ..parallel import map_tasks
from ..rectify import remap_decoded, remap_stack
from ..store import open_store, output_store
from .decode import MAPS

log = logging.getLogger("slscan")
STAGE = "rectify"
CARRIED = tuple(MAPS) + ("white",)


def _rectify_pose(index, decode, calibrate, ingest, tmp_store, with_frames):
    dec = zarr.open_group(decode, mode="r")
    cal = zarr.open_group(calibrate, mode="r")
    out = zarr.open_group(tmp_store, mode="r+")
    rectified = {}
    for cam in CAMERAS:
        mx, my = cal[f"{cam}/map_x"][...], cal[f"{cam}/map_y"][...]
        maps = {name: dec[f"{cam}/{name}"][index] for name in CARRIED}
        rect = rectified[cam] = remap_decoded(maps, mx, my)
        for name in CARRIED:
            out[f"{cam}/{name}"][index] = rect[name]
        if with_frames:
            ing = zarr.open_group(ingest, mode="r")
            out[f"{cam}/frames"][index] = remap_stack(ing[f"{cam}/frames"][index], mx, my)
    check = epipolar_check(rectified["left"], rectified["right"],
                           {"P1": cal["P1"][...], "P2": cal["P2"][...]})
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in check.items()}


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``decode``, ``calibrate``, ``ingest``; outputs: ``store`` (rectify.zarr)."""
    dec = open_store(inputs["decode"], "decode")
    cal = open_store(inputs["calibrate"], "calibrate")
    with_frames = params.get("mode", "precise") == "paper"
    poses = dec.attrs["poses"]
    used = {"decode": inputs["decode"], "calibrate": inputs["calibrate"]}
    if with_frames:
        used["ingest"] = inputs["ingest"]
    attrs = {"poses": poses, "failed_poses": dec.attrs.get("failed_poses", {}),
             "grid": "rectified (P1/P2 of calibrate.zarr)"}
    with output_store(outputs["store"], STAGE, params, used, attrs) as w:
        h, wd = cal["left/map_x"].shape
        for cam in CAMERAS:
            for name in CARRIED:
                src = dec[f"{cam}/{name}"]
                a = w.create(f"{cam}/{name}", (len(poses), h, wd), src.dtype, ("pose", "y", "x"),
                             src.attrs["units"], fill_value=-1 if name.endswith("index") else None,
                             description=src.attrs.get("description", "") + " (rectified grid)")
                if name.endswith("reason"):
                    a.attrs["legend"] = reasons.legend()
            if with_frames:
                ing = open_store(inputs["ingest"], "ingest")
                f = ing[f"{cam}/frames"]
                w.create(f"{cam}/frames", (len(poses), f.shape[1], h, wd), f.dtype,
                         ("pose", "frame", "y", "x"), "DN", chunks=(1, 1, h, wd),
                         description="frames on the rectified grid (paper mode's SSD)")
        checks = map_tasks(partial(_rectify_pose, decode=inputs["decode"], calibrate=inputs["calibrate"],
                          ingest=inputs["ingest"], tmp_store=str(w.root.store.root),
                          with_frames=with_frames), range(len(poses)))
        w.set_attrs(epipolar=dict(zip(poses, checks)))
        _judge_epipolar(poses, checks, attrs["failed_poses"])


def _judge_epipolar(poses, checks, failed) -> None:
    """Log every pose's check; fail the stage (before its store is finished) when all fail."""
    judged = {}
    for pose, c in zip(poses, checks):
        if pose in failed:
            continue
        log.info("pose %s epipolar check: %s (RMS row difference %.3f px over %d code blocks)",
                 pose, c["verdict"], c["rms_row_px"], c["n_codes"])
        if not c["verdict"].startswith("cannot"):
            judged[pose] = c
    bad = {p: c for p, c in judged.items() if not c["ok"]}
    if judged and len(bad) == len(judged):
        pose, c = next(iter(bad.items()))
        raise SlscanError(f"epipolar check failed on every pose (pose {pose}: {c['verdict']})")
    for pose, c in bad.items():
        log.warning("pose %s: epipolar check: %s", pose, c["verdict"])
