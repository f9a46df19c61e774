"""rectify: the decoded maps (and, in paper mode, the frames) onto the rectified grid."""

from __future__ import annotations

import logging
import threading
from functools import partial

import zarr

from .. import reasons
from ..archive import CAMERAS
from ..epipolar import CHECKED_MAPS, code_summary, compare_codes
from ..errors import SlscanError
from ..parallel import map_tasks
from ..rectify import camera_maps, rect_lookup, remap_decoded, remap_stack
from ..store import open_store, output_store, task_output
from .calibrate import load_calibration

log = logging.getLogger("slscan")
STAGE = "rectify"
# what the later stages read on the rectified grid: the labels and coordinates the matchers
# need, the reasons, and the white frame (the points' gray level). The contrast and the row
# code's own reasons are read by no later stage: they stay on the raw grid (decode.zarr).
CARRIED = ("col_index", "row_index", "col_coord", "row_coord", "reason", "white")
# Cameras above each other with an upright projector: the row code runs along the baseline
# (calibrate's matching_code) and the matchers follow it, so it is carried as the column code.
SWAPPED = {"col_index": "row_index", "row_index": "col_index", "col_coord": "row_coord",
           "row_coord": "col_coord"}
# A task remaps them a group at a time: the coordinates first and together (one set of
# bilinear weights, and the largest group: the labels the check keeps are not yet at hand).
REMAP_GROUPS = (("col_coord", "row_coord"), ("col_index",), ("row_index",), ("reason",), ("white",))


# (calibrate store, its digest, camera) -> (map_x, map_y, rect_lookup): built once per camera
# and process from calibrate's matrices, shared by the pose tasks of a run (threads). Only one
# calibration's entries are kept (a distributed worker serving many archives holds at most
# two), and run() drops them.
_LOOKUPS: dict = {}
_LOOKUPS_LOCK = threading.Lock()


def _lookup(cal, calibrate: str, cam: str, raw_shape) -> tuple:
    key = (calibrate, cal.attrs["content_digest"], cam)
    with _LOOKUPS_LOCK:
        if any(k[:2] != key[:2] for k in _LOOKUPS):
            _LOOKUPS.clear()
        entry = _LOOKUPS.setdefault(key, {"lock": threading.Lock()})
    with entry["lock"]:   # one build per camera; the other camera builds beside it
        if "value" not in entry:
            mx, my = camera_maps(load_calibration(calibrate), cam)
            entry["value"] = (mx, my, rect_lookup(mx, my, raw_shape))
        return entry["value"]


def _rectify_camera(item, decode, calibrate, ingest, tmp_store, with_frames, source):
    """Remap one camera of one pose; one task (two per pose keep both cores busy)."""
    index, cam = item
    dec = zarr.open_group(decode, mode="r")
    cal = zarr.open_group(calibrate, mode="r")
    out = task_output(tmp_store)
    mx, my, lookup = _lookup(cal, calibrate, cam, dec[f"{cam}/reason"].shape[1:])
    # a group of maps at a time, read, remapped, written and dropped (the task's peak: one
    # group's maps, not all of them twice); the coordinates go together, their bilinear
    # weights built once for both. The labels stay for the check.
    labels = {}
    for group in REMAP_GROUPS:
        rect = remap_decoded({name: dec[f"{cam}/{source.get(name, name)}"][index] for name in group},
                             mx, my, lookup=lookup, add_reason=False)
        for name in group:
            out[f"{cam}/{name}"][index] = rect[name]
            if name in CHECKED_MAPS:
                labels[name] = rect[name]
        del rect
    if with_frames:
        ing = zarr.open_group(ingest, mode="r")
        out[f"{cam}/frames"][index] = remap_stack(ing[f"{cam}/frames"][index], mx, my)
    # this camera's half of the pose's epipolar check, while its labels are at hand
    return code_summary(labels)


def _check_pose(left, right, rect) -> dict:
    """The epipolar check of one rectified pose from its cameras' code summaries."""
    check = compare_codes(left, right, rect)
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
             "grid": "rectified (P1/P2 of calibrate.zarr)",
             "matching_code": cal.attrs.get("matching_code", "column")}
    with output_store(outputs["store"], STAGE, params, used, attrs) as w:
        wd, h = (int(v) for v in cal.attrs.get("rect_size") or cal.attrs["image_size"])
        source = SWAPPED if attrs["matching_code"] == "row" else {}
        for cam in CAMERAS:
            for name in CARRIED:
                src = dec[f"{cam}/{source.get(name, name)}"]
                note = f" (rectified grid; decode's {source[name]})" if name in source else " (rectified grid)"
                w.create(f"{cam}/{name}", (len(poses), h, wd), src.dtype, ("pose", "y", "x"),
                         src.attrs["units"], fill_value=-1 if name.endswith("index") else None,
                         description=src.attrs.get("description", "") + note,
                         attrs={"legend": reasons.legend()} if name.endswith("reason") else None)
            if with_frames:
                ing = open_store(inputs["ingest"], "ingest")
                f = ing[f"{cam}/frames"]
                w.create(f"{cam}/frames", (len(poses), f.shape[1], h, wd), f.dtype,
                         ("pose", "frame", "y", "x"), "DN", chunks=(1, 1, h, wd),
                         description="frames on the rectified grid (paper mode's SSD)")
        tmp = str(w.root.store.root)
        items = [(i, cam) for i in range(len(poses)) for cam in CAMERAS]
        try:
            codes = map_tasks(partial(_rectify_camera, decode=inputs["decode"], calibrate=inputs["calibrate"],
                                      ingest=inputs["ingest"], tmp_store=tmp, with_frames=with_frames,
                                      source=source),
                              items, what="pose cameras")
        finally:
            with _LOOKUPS_LOCK:
                _LOOKUPS.clear()
        by_camera = dict(zip(items, codes))
        P = {"P1": cal["P1"][...], "P2": cal["P2"][...]}
        checks = [_check_pose(by_camera[i, "left"], by_camera[i, "right"], P) for i in range(len(poses))]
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
