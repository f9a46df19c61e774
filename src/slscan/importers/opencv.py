"""Import a capture in the layout of OpenCV's structured_light sample into a scan archive.

The sample's capture is a list of images per camera (an OpenCV FileStorage YAML with
sequences ``cam1`` and ``cam2``) in ``GrayCodePattern`` order — column bits MSB first, each
followed by its inverse, then the row bits likewise, then white and black — and a stereo
calibration with OpenCV's key names. Which image list belongs to which camera of the
calibration is not written down anywhere (OpenCV's own sample pairs them crosswise), so the
importer decodes a pose under both pairings and keeps the one the epipolar check prefers
(:func:`choose_pairing`), and says which and why.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..calibfile import read_calibration_file, recorded_image_size, write_calibration_file
from ..calibrate import camera_size
from ..epipolar import CHECKED_MAPS, epipolar_check
from ..errors import SlscanError
from ..images import read_gray
from ..patterns import opencv_pattern_set
from ..rectify import rectification, rectify_maps, remap_decoded
from ..rig import dump_rig, make_rig
from ..stripe_width import decode_stacks

log = logging.getLogger("slscan")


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


#: the better pairing must fit at least this many times better than the other
PAIRING_MARGIN = 2.0


def choose_pairing(lists: dict, pset, calib: dict, calib_swapped: dict | None = None) -> tuple:
    """Which list is the calibration's first (left) camera: ('cam1', 'cam2') or swapped.

    ``calib_swapped``, where given, judges the swapped pairing instead of ``calib``: the same
    calibration with the image sizes taken the other way round, for a file that records no
    sizes and lists of two sizes.

    Each list is read once and decoded once (without the finest bits its stripes are too
    narrow for: :func:`slscan.stripe_width.pattern_set_levels`, measured on the frames read);
    both pairings are rectified with the calibration and judged
    by the epipolar check (rows of the same projector code must agree, disparities must be
    positive). A pairing whose check passes while the other's fails wins. A calibration
    that fits these images poorly may fail both: then the pairing with positive disparities
    and rows at least :data:`PAIRING_MARGIN` times closer wins, and the result says that the
    calibration needs refining (see :mod:`slscan.selfcal`).

    Returns
    -------
    (left, right, checks, why) : the list names, each pairing's epipolar check (keyed by
        (left, right)), and a sentence saying why this pairing was chosen.

    Raises
    ------
    SlscanError
        When neither pairing is clearly better.
    """
    # without the bits finer than the cameras resolve, as the decode stage does: aliased
    # stripes would judge the pairings by noise
    stacks = {cam: np.stack([read_gray(f) for f in files]) for cam, files in lists.items()}
    decoded = decode_stacks(stacks, pset, keys=CHECKED_MAPS)[0]
    sizes = {cam: decoded[cam]["reason"].shape[::-1] for cam in decoded}
    by_pairing = {("cam1", "cam2"): calib, ("cam2", "cam1"): calib_swapped or calib}
    fits = [(left, right) for (left, right), c in by_pairing.items()
            if (sizes[left], sizes[right]) == (camera_size(c, "left"), camera_size(c, "right"))]
    checks, rects = {}, {}
    for left, right in fits:
        c = by_pairing[left, right]
        if id(c) not in rects:
            rect = {**c, **rectification(c)}
            rects[id(c)] = (rect, rectify_maps(rect))
        rect, (lx, ly, rx, ry) = rects[id(c)]
        checks[left, right] = epipolar_check(remap_decoded(decoded[left], lx, ly),
                                             remap_decoded(decoded[right], rx, ry), rect)
    if not fits:
        said = ", ".join(f"{c} {w} x {h} px" for c, (w, h) in sizes.items())
        raise SlscanError(f"the image lists' sizes ({said}) do not fit the calibration's (left "
                          f"{camera_size(calib, 'left')}, right {camera_size(calib, 'right')})")
    if len(fits) == 1:          # cameras of two sizes: the sizes pair them; the check must agree
        (left, right), = fits
        c = checks[left, right]
        said = (f"{left} as left, the only pairing whose image sizes fit the calibration: rows "
                f"{c['rms_row_px']:.2f} px RMS, disparity {'positive' if c['disparity_sign'] > 0 else 'negative'}")
        if c["ok"]:
            return left, right, checks, f"{said}; it passes the epipolar check"
        if c["disparity_sign"] > 0:
            return left, right, checks, (f"{said}; it fails the epipolar check: the calibration does not "
                                         "fit these images well and needs refining (calibrate.refine_extrinsics)")
        raise SlscanError(f"{said}: the cameras' images do not fit the calibration (its right camera "
                          "would stand on the left)")
    a, b = sorted(checks, key=lambda k: (not checks[k]["ok"], _row_score(checks[k])))
    ca, cb = checks[a], checks[b]

    def said(k):
        c = checks[k]
        return (f"{k[0]} as left: rows {c['rms_row_px']:.2f} px RMS, disparity "
                f"{'positive' if c['disparity_sign'] > 0 else 'negative'} "
                f"({100 * c['positive_fraction']:.0f}% of blocks)")

    detail = f"{said(a)}; {said(b)}"
    if ca["ok"] and not cb["ok"]:
        return a[0], a[1], checks, f"only this pairing passes the epipolar check ({detail})"
    if ca["ok"] and cb["ok"]:
        raise SlscanError(f"both pairings of the image lists pass the epipolar check ({detail}): "
                          "cannot tell the cameras apart")
    # a swapped pair shows negative disparities on a near-parallel rig; on a converging one
    # both pairings may be positive, and the rows decide
    right_sign = ca["disparity_sign"] > 0
    clearly = _row_score(cb) >= PAIRING_MARGIN * _row_score(ca)
    if right_sign and clearly:
        return a[0], a[1], checks, (
            f"neither pairing passes the epipolar check, but this one has positive disparities "
            f"and rows {_row_score(cb) / _row_score(ca):.1f}x closer ({detail}); the calibration "
            "does not fit these images well and needs refining (calibrate.refine_extrinsics)")
    raise SlscanError(f"neither pairing of the image lists fits the calibration clearly better "
                      f"({detail}; need positive disparities and rows {PAIRING_MARGIN:g}x closer)")


def _row_score(check: dict) -> float:
    """RMS row difference, infinite where the check could not be made."""
    v = check["rms_row_px"]
    return float(v) if np.isfinite(v) else float("inf")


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
    size = {cam: read_gray(files[0]).shape[::-1] for cam, files in lists.items()}
    left_size = recorded_image_size(calib_yml)
    swapped = None
    if left_size is None:       # none recorded: the first camera's size is whichever list it is
        calib = read_calibration_file(calib_yml, image_size=size["cam1"], image_size_right=size["cam2"])
        if size["cam1"] != size["cam2"]:
            swapped = read_calibration_file(calib_yml, image_size=size["cam2"], image_size_right=size["cam1"])
    else:                       # the pairing may swap the lists; the other list is the right camera
        other = size["cam2"] if tuple(size["cam1"]) == left_size else size["cam1"]
        calib = read_calibration_file(calib_yml, image_size=left_size, image_size_right=other)
    left, right, checks, why = choose_pairing(lists, pset, calib, swapped)
    if swapped is not None and left == "cam2":
        calib = swapped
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
    log.info("the list %s is the calibration's left camera, %s the right: %s", left, right, why)
    return {"left": left, "right": right, "why": why, "calibration_fits": bool(c["ok"]),
            "checks": {f"{l} as left": v for (l, _), v in checks.items()}}
