"""Stereo calibration files in OpenCV FileStorage form (YAML, XML or JSON).

Reading accepts the key names the common tools write (OpenCV's stereo sample: ``M1 D1 M2 D2
R T``; the structured-light samples: ``cam1_intrinsics cam1_distorsion cam2_intrinsics
cam2_distorsion R T``; slscan itself: ``K1 D1 K2 D2 R T``; R as a 3 x 3 matrix or a rotation
vector). Only the cameras and R, T are read: slscan recomputes the rectification
(:mod:`slscan.rectify`) so that it always follows one convention, whatever tool wrote the file.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from .calibrate import camera_size
from .errors import SlscanError

log = logging.getLogger(__name__)

#: accepted spellings, first match wins
KEYS = {
    "K1": ("K1", "M1", "cam1_intrinsics", "cameraMatrix1", "camera_matrix_1"),
    "D1": ("D1", "cam1_distorsion", "cam1_distortion", "distCoeffs1", "dist_coeffs_1"),
    "K2": ("K2", "M2", "cam2_intrinsics", "cameraMatrix2", "camera_matrix_2"),
    "D2": ("D2", "cam2_distorsion", "cam2_distortion", "distCoeffs2", "dist_coeffs_2"),
    "R": ("R",),
    "T": ("T",),
}
_RT_KEYS = ("RT_cam1_2_cam2", "RT")
_SIZE_KEYS = ("image_size", "imageSize", "size", "cam1_size", "img_size")
# the right camera's, where the cameras differ (absent: the same size as the left's)
_RIGHT_SIZE_KEYS = ("image_size_right", "imageSize2", "cam2_size", "image_size2")
_RMS_KEYS = ("rms", "stereo_error", "reprojection_error")
_DIST_LENGTHS = (4, 5, 8, 12, 14)


def read_calibration_file(path, image_size=None, image_size_right=None) -> dict:
    """Read a stereo calibration.

    Parameters
    ----------
    path : str or Path
        OpenCV FileStorage file (``.yml``/``.yaml``/``.xml``/``.json``).
    image_size : (w, h), optional
        Size of the left camera's frames: used when the file records none, and checked
        against the file's when it does.
    image_size_right : (w, h), optional
        Likewise for the right camera (default: ``image_size``). A file that records one
        size only is for two cameras of that size.

    Returns
    -------
    calib : dict
        ``K1 K2`` (3, 3) float64 px, ``D1 D2`` (k,) float64, ``R`` (3, 3), ``T`` (3,) mm
        (x_right = R x_left + T), ``image_size`` (w, h) of the left camera,
        ``image_size_right`` (w, h) of the right one, ``rms`` (float or None).

    Raises
    ------
    SlscanError
        The file cannot be read, or a key is missing or has the wrong shape (the message names
        the file and the key).
    """
    path = Path(path)
    if not path.is_file():
        raise SlscanError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError) as e:      # a parse error surfaces as either
        raise SlscanError(f"{path}: not a readable OpenCV FileStorage file ({_first_line(e)})")
    if not opened:
        raise SlscanError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        calib = {name: _matrix(fs, path, name) for name in ("K1", "D1", "K2", "D2")}
        calib["R"], calib["T"] = _extrinsics(fs, path)
        calib["image_size"] = _image_size(fs, path, image_size)
        calib["image_size_right"] = _right_image_size(fs, path, calib["image_size"],
                                                      image_size_right or image_size)
        rms = _first_node(fs, _RMS_KEYS)
        calib["rms"] = float(rms[1].real()) if rms is not None and rms[1].isReal() else None
    except (cv2.error, SystemError) as e:
        raise SlscanError(f"{path}: unreadable entry ({_first_line(e)})")
    finally:
        fs.release()
    _check(calib, path)
    return calib


def recorded_image_size(path) -> tuple | None:
    """The left camera's (w, h) that the calibration file ``path`` records, or None (also
    where the file cannot be read: :func:`read_calibration_file` says why)."""
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            return None
        try:
            return _recorded_size(fs, Path(path), "", _SIZE_KEYS)
        finally:
            fs.release()
    except (cv2.error, SystemError, SlscanError):
        return None


def write_calibration_file(path, calib: dict) -> Path:
    """Write a calibration as OpenCV FileStorage, atomically (temp file, then rename).

    Parameters
    ----------
    path : str or Path
        Target; the extension picks the format (``.yml``, ``.xml``, ``.json``).
    calib : dict
        ``K1 D1 K2 D2 R T image_size`` and optionally ``image_size_right R1 R2 P1 P2 Q rms``; the
        rectification is computed (:func:`slscan.rectify.rectification`) when absent.

    Returns
    -------
    path : Path
    """
    # rectify imports nothing from here; late to stay light
    from .rectify import _RECT_KEYS, rectification

    path = Path(path)
    if all(k in calib for k in _RECT_KEYS):
        rect = {k: calib[k] for k in (*_RECT_KEYS, "rect_size") if k in calib}
    else:
        rect = rectification(calib)
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}{path.suffix}")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise SlscanError(f"{path}: cannot write the calibration file here")
    try:
        for key in ("K1", "D1", "K2", "D2", "R", "T"):
            value = np.asarray(calib[key], np.float64)
            if key in ("D1", "D2"):
                value = value.reshape(1, -1)
            elif key == "T":
                value = value.reshape(3, 1)
            fs.write(key, value)
        for key in ("R1", "R2", "P1", "P2", "Q"):
            fs.write(key, np.asarray(rect[key], np.float64))
        w, h = (int(v) for v in calib["image_size"])
        fs.write("image_width", w)
        fs.write("image_height", h)
        right = camera_size(calib, "right")
        if right != (w, h):
            fs.write("right_image_width", right[0])
            fs.write("right_image_height", right[1])
        rw, rh = (int(v) for v in rect.get("rect_size") or (w, h))
        if (rw, rh) != (w, h):
            # a vertical rig's rectified grid is turned (slscan.rectify._turn_upright)
            fs.write("rectified_width", rw)
            fs.write("rectified_height", rh)
        if calib.get("rms") is not None:
            fs.write("rms", float(calib["rms"]))
    finally:
        fs.release()
    os.replace(tmp, path)
    return path


# -- helpers ---------------------------------------------------------------------------------

def _first_line(err: Exception) -> str:
    text = getattr(err, "err", None) or str(err)
    return text.strip().splitlines()[0] if text.strip() else type(err).__name__


def _first_node(fs, keys):
    for key in keys:
        node = fs.getNode(key)
        if not node.empty() and not node.isNone():
            return key, node
    return None


def _node_array(node) -> np.ndarray | None:
    """A matrix node (``!!opencv-matrix``) or a plain number sequence as float64."""
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())], np.float64)
    if node.isReal() or node.isInt():
        return np.array([node.real()], np.float64)
    mat = node.mat()
    return None if mat is None else np.asarray(mat, np.float64)


def _matrix(fs, path: Path, name: str) -> np.ndarray:
    found = _first_node(fs, KEYS[name])
    if found is None:
        raise SlscanError(f"{path}: no {name} (looked for {', '.join(KEYS[name])})")
    key, node = found
    value = _node_array(node)
    if value is None:
        raise SlscanError(f"{path}: {key} is not a matrix")
    if name.startswith("K"):
        if value.size != 9:
            raise SlscanError(f"{path}: {key} has shape {value.shape}, expected a 3 x 3 camera matrix")
        return value.reshape(3, 3)
    if value.size not in _DIST_LENGTHS or (value.ndim > 1 and min(value.shape) > 1):
        raise SlscanError(f"{path}: {key} has shape {value.shape}, expected 4, 5, 8, 12 or 14 "
                          "distortion coefficients")
    return value.ravel()


def _extrinsics(fs, path: Path) -> tuple:
    r, t = _first_node(fs, KEYS["R"]), _first_node(fs, KEYS["T"])
    if r is None or t is None:
        rt = _first_node(fs, _RT_KEYS)
        if rt is None:
            missing = "R" if r is None else "T"
            raise SlscanError(f"{path}: no {missing} (left camera -> right camera; "
                              f"nor a 4 x 4 {' / '.join(_RT_KEYS)})")
        m = _node_array(rt[1])
        if m is None or m.size != 16:
            raise SlscanError(f"{path}: {rt[0]} must be a 4 x 4 matrix")
        m = m.reshape(4, 4)
        return m[:3, :3].copy(), m[:3, 3].copy()
    R, T = _node_array(r[1]), _node_array(t[1])
    if R is not None and R.size == 3:       # a rotation vector (OpenCV's Rodrigues form)
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    if R is None or R.size != 9:
        raise SlscanError(f"{path}: R has shape {None if R is None else R.shape}, expected 3 x 3 "
                          "(or a rotation vector of 3)")
    if T is None or T.size != 3:
        raise SlscanError(f"{path}: T has shape {None if T is None else T.shape}, expected 3 values")
    return R.reshape(3, 3), T.ravel()


def _recorded_size(fs, path: Path, prefix: str, keys) -> tuple | None:
    """The (w, h) a file records under ``{prefix}image_width``/``..._height`` or one of ``keys``."""
    w, h = fs.getNode(f"{prefix}image_width"), fs.getNode(f"{prefix}image_height")
    if not w.empty() and not h.empty():
        return int(w.real()), int(h.real())
    found = _first_node(fs, keys)
    if found is None:
        return None
    v = _node_array(found[1])
    if v is None or v.size != 2:
        raise SlscanError(f"{path}: {found[0]} must be [width, height]")
    return int(v[0]), int(v[1])


def _image_size(fs, path: Path, given) -> tuple:
    size = _recorded_size(fs, path, "", _SIZE_KEYS)
    if size is None:
        if given is None:
            raise SlscanError(f"{path}: no image size (image_width/image_height, cam1_size or "
                              "size); give the frames' size")
        return tuple(int(v) for v in given)
    if given is not None and tuple(int(v) for v in given) != size:
        raise SlscanError(f"{path}: the calibration is for {size[0]} x {size[1]} px images but the "
                          f"frames are {int(given[0])} x {int(given[1])}")
    return size


def _right_image_size(fs, path: Path, left: tuple, given) -> tuple:
    """The right camera's (w, h): its own entry, else the frames' (``given``), else the left's.

    Most tools record one size, or none; their K2 is for the right camera's frames as they are.
    """
    size = _recorded_size(fs, path, "right_", _RIGHT_SIZE_KEYS)
    if size is None:
        return left if given is None else tuple(int(v) for v in given)
    if given is not None and tuple(int(v) for v in given) != size:
        raise SlscanError(f"{path}: the calibration is for a {size[0]} x {size[1]} px right camera "
                          f"but its frames are {int(given[0])} x {int(given[1])}")
    return size


def _check(calib: dict, path: Path) -> None:
    for name in ("K1", "K2"):
        K = calib[name]
        if not (K[0, 0] > 0 and K[1, 1] > 0 and abs(K[2, 2] - 1) < 1e-9 and not K[2, :2].any()):
            raise SlscanError(f"{path}: {name} is not a camera matrix (expects fx, fy > 0 and a "
                              "last row 0 0 1)")
    R = calib["R"]
    if abs(np.linalg.det(R) - 1) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        raise SlscanError(f"{path}: R is not a rotation matrix (det {np.linalg.det(R):.4f})")
    for camera, name in (("left", "K1"), ("right", "K2")):
        w, h = camera_size(calib, camera)
        if w <= 0 or h <= 0:
            raise SlscanError(f"{path}: the {camera} camera's image size {w} x {h} must be positive")
        cx, cy = calib[name][0, 2], calib[name][1, 2]
        if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
            # a lens centre beyond the image: the matrix is for frames of another size
            raise SlscanError(f"{path}: {name}'s principal point ({cx:.1f}, {cy:.1f}) px lies outside the "
                              f"{camera} camera's {w} x {h} px frames: the calibration is for another image "
                              "size (binned, cropped or resized frames?)")
    baseline = float(np.linalg.norm(calib["T"]))
    if baseline < 1.0:
        # slscan reads T in mm; a file in metres would shrink every part 1000 times
        log.warning("%s: baseline |T| = %.4g: slscan reads T in millimetres; is the file in metres?",
                    path, baseline)
