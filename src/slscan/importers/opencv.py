"""Import a capture in the layout of OpenCV's structured_light sample into a scan archive.

The sample's capture is a list of images per camera (an OpenCV FileStorage YAML with
sequences ``cam1`` and ``cam2``) in ``GrayCodePattern`` order — column bits MSB first, each
followed by its inverse, then the row bits likewise, then white and black — and a stereo
calibration with OpenCV's key names. Which image list belongs to which camera of the
calibration is not written down anywhere (OpenCV's own sample pairs them crosswise), so the
importer decodes a pose under both pairings and keeps the one whose epipolar check passes.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..calibfile import read_calibration_file, write_calibration_file
from ..decode import decode
from ..epipolar import epipolar_check
from ..errors import SlscanError
from ..images import read_gray
from ..patterns import make_pattern_set
from ..rectify import rectification, rectify_maps, remap_decoded
from ..rig import dump_rig, make_rig

log = logging.getLogger("slscan")


def opencv_pattern_set(width: int, height: int):
    """OpenCV GrayCodePattern's frames for a ``width`` x ``height`` projector."""
    bx, by = math.ceil(math.log2(width)), math.ceil(math.log2(height))
    seq = []
    for axis, bits in (("x", bx), ("y", by)):
        for k in reversed(range(bits)):
            seq += [f"{axis}{k}", f"{axis}{k}i"]
    seq += ["white", "black"]
    return make_pattern_set(width, height, bx, by, 1, 1, sequence=seq)


def _resolve(listed: str, base: Path) -> Path:
    """A listed image path: as written, else relative to the list's folder (by its tail)."""
    p = Path(listed)
    if p.is_file():
        return p
    parts = Path(listed.replace("\\", "/")).parts
    for k in range(min(3, len(parts)), 0, -1):
        cand = base.joinpath(*parts[-k:])
        if cand.is_file():
            return cand
    raise SlscanError(f"{base}: listed image {listed!r} not found (looked for it beside the list too)")


def read_image_list(path) -> dict:
    """``{"cam1": [Path, ...], "cam2": [...]}`` from an OpenCV image-list YAML."""
    path = Path(path)
    if not path.is_file():
        raise SlscanError(f"{path}: image list not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise SlscanError(f"{path}: not an OpenCV FileStorage file: {str(e).splitlines()[-1]}") from None
    try:
        out = {}
        for cam in ("cam1", "cam2"):
            node = fs.getNode(cam)
            if node.empty() or not node.isSeq():
                raise SlscanError(f"{path}: no sequence {cam!r} of image paths")
            out[cam] = [_resolve(node.at(i).string(), path.parent) for i in range(node.size())]
    finally:
        fs.release()
    return out


def choose_pairing(lists: dict, pset, calib: dict) -> tuple:
    """Which list is the calibration's first (left) camera: ('cam1', 'cam2') or swapped.

    Each list is decoded once; both pairings are rectified with the calibration and judged
    by the epipolar check (rows of the same projector code must agree).

    Returns
    -------
    (left, right, checks) : the list names and each pairing's epipolar check.
    """
    decoded = {}
    for cam, files in lists.items():
        d = decode(np.stack([read_gray(p) for p in files]), pset)
        decoded[cam] = {k: d[k] for k in ("col_index", "row_index", "reason")}
    rect = {**calib, **rectification(calib)}
    lx, ly, rx, ry = rectify_maps(rect)
    checks = {}
    for left, right in (("cam1", "cam2"), ("cam2", "cam1")):
        checks[left, right] = epipolar_check(remap_decoded(decoded[left], lx, ly),
                                             remap_decoded(decoded[right], rx, ry), rect)
    ok = [k for k, c in checks.items() if c["ok"]]
    if not ok:
        detail = "; ".join(f"{l} as left: {c['verdict']}" for (l, _), c in checks.items())
        raise SlscanError(f"neither pairing of the image lists fits the calibration ({detail})")
    best = min(ok, key=lambda k: checks[k]["rms_row_px"])
    return best[0], best[1], checks


def import_opencv(images_yaml, calib_yml, projector: tuple, out) -> dict:
    """Convert the capture into a scan archive at ``out`` (one pose, ``pose00``).

    Parameters
    ----------
    images_yaml : path
        OpenCV image list (sequences cam1, cam2).
    calib_yml : path
        OpenCV stereo calibration (M1/D1/M2/D2/R/T or cam1_intrinsics/... keys), T in mm.
    projector : (width, height)
        Projector size in px (the patterns are OpenCV GrayCodePattern's for it).
    out : path
        Archive folder to write (must not exist); written under a temporary name first.

    Returns
    -------
    dict with ``left`` and ``right`` (which list became which camera) and the checks.
    """
    out = Path(out)
    if out.exists():
        raise SlscanError(f"{out}: already exists; choose a new archive folder")
    pset = opencv_pattern_set(*projector)
    lists = read_image_list(images_yaml)
    n = len(pset.sequence)
    for cam, files in lists.items():
        if len(files) != n:
            raise SlscanError(f"{images_yaml}: {cam} lists {len(files)} images; a {projector[0]} x "
                              f"{projector[1]} projector's GrayCodePattern has {n} (with white and black)")
    size = read_gray(lists["cam1"][0]).shape[::-1]
    calib = read_calibration_file(calib_yml, image_size=size)
    left, right, checks = choose_pairing(lists, pset, calib)
    tmp = out.with_name(out.name + ".tmp-import")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        (tmp / "calib").mkdir(parents=True)
        (tmp / "rig.yaml").write_text(dump_rig(make_rig(pset)))
        write_calibration_file(tmp / "calib" / "calibration.yml", calib)
        for cam, name in (("left", left), ("right", right)):
            d = tmp / "poses" / "pose00" / cam
            d.mkdir(parents=True)
            for i, src in enumerate(lists[name]):
                shutil.copyfile(src, d / f"{i:03d}{src.suffix.lower()}")
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    c = checks[left, right]
    log.info("the list %s is the calibration's left camera (epipolar check: %s, RMS row "
             "difference %.3f px); %s is the right", left, c["verdict"], c["rms_row_px"], right)
    return {"left": left, "right": right,
            "checks": {f"{l} as left": v for (l, _), v in checks.items()}}
