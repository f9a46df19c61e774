"""ingest: a scan archive's frames (and board views) into ``ingest.zarr``."""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

from ..archive import CAMERAS, archive_problems, open_archive
from ..errors import SlscanError
from ..images import read_gray
from ..parallel import map_tasks
from ..store import output_store, task_output

log = logging.getLogger("slscan")
STAGE = "ingest"


def _load_camera(item, tmp_store, paths, poses):
    """Read one camera's frames of one pose into the (temporary) store; one task.

    A task per (pose, camera) keeps both cores busy on a one-pose archive: PNG decoding
    (cv2.imdecode, which releases the GIL) is most of the stage.
    """
    index, cam = item
    arr = task_output(tmp_store)[f"{cam}/frames"]
    where = f"pose {poses[index]}, {cam} camera"
    for i, p in enumerate(paths[index][cam]):
        try:
            img = read_gray(p)
        except SlscanError as e:
            raise SlscanError(f"{e}; {where}") from None
        if img.shape != arr.shape[2:]:
            raise SlscanError(f"{p}: size {img.shape[1]} x {img.shape[0]} differs from the archive's "
                              f"{arr.shape[3]} x {arr.shape[2]}; {where}")
        if img.dtype != arr.dtype:
            raise SlscanError(f"{p}: {img.dtype.itemsize * 8}-bit frame in a {arr.dtype.itemsize * 8}-bit "
                              f"archive; {where}")
        arr[index, i] = img
    return index


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """Validate the archive's structure, then copy every frame into the store.

    inputs: ``archive`` (folder or .zip/.tar). outputs: ``store`` (ingest.zarr).
    """
    out = Path(outputs["store"])
    arch = open_archive(inputs["archive"], extract_to=out.parent / "archive")
    problems = archive_problems(arch.root, read_images=False)
    if problems:
        raise SlscanError(f"archive {arch.name}: {len(problems)} problem(s): " + " | ".join(problems))
    paths = [{cam: arch.frame_paths(pose, cam) for cam in CAMERAS} for pose in arch.poses]
    # each camera's first frame sets its size: the two cameras may differ
    first = {cam: read_gray(paths[0][cam][0]) for cam in CAMERAS}
    n_frames = len(arch.pset.sequence)
    calib_text = arch.calibration_file.read_text() if arch.calibration_file else None
    attrs = {"archive": arch.name, "rig": arch.rig, "sequence": list(arch.pset.sequence),
             "poses": arch.poses, "calibration_file": calib_text,
             "bit_depth": int(first["left"].dtype.itemsize * 8),
             "calib_views": {c: list(arch.calib_views[c]) for c in CAMERAS}}
    with output_store(out, STAGE, params={}, inputs={"archive": arch.root}, attrs=attrs) as w:
        for cam in CAMERAS:
            h, wd = first[cam].shape
            w.create(f"{cam}/frames", (len(arch.poses), n_frames, h, wd), first[cam].dtype,
                     ("pose", "frame", "y", "x"), "DN", chunks=(1, 1, h, wd),
                     description=f"{cam} camera frames; frame i shows pattern sequence[i]")
            for name, p in arch.calib_views[cam].items():
                try:
                    view = read_gray(p)
                except SlscanError as e:
                    raise SlscanError(f"{e}; calibration view {name}, {cam} camera") from None
                w.write(f"calib/{cam}/{name}", view, ("y", "x"), "DN",
                        description=f"{cam} checkerboard view {name}")
        map_tasks(partial(_load_camera, tmp_store=str(w.root.store.root), paths=paths, poses=arch.poses),
                  [(i, cam) for i in range(len(arch.poses)) for cam in CAMERAS], what="pose cameras")
    log.info("archive %s: %d poses x %d frames x 2 cameras, %d + %d board views", arch.name,
             len(arch.poses), n_frames, len(arch.calib_views["left"]), len(arch.calib_views["right"]))
