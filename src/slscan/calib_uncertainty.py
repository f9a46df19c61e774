"""What a board calibration's own scatter means in millimetres: a leave-one-view-out jackknife.

The reprojection RMS and OpenCV's parameter deviations say how well the model fits the
corners, not how far a measured point may lie from where it is. That depends on how the
views pin the parameters together (a principal point off by a pixel and a yaw that makes up
for it move a point by tenths of a millimetre at 0.6 m while the fit stays as good). The
jackknife measures it from the views themselves: the rig is calibrated again without each
view in turn, and the same pixel pairs are triangulated with every such calibration. The
scatter of those points, scaled by (n - 1) / n, estimates the variance of the points the
full calibration gives (Efron's jackknife; on seven simulated rigs, 800 x 600 and 1280 x 960
px with 6 to 40 views, the true position error was 0.35-0.9 times its figure and the true
shape error 0.3-1.3 times: ``bench/calibration.py --sweep``).

Two figures, at the board's own distances (where the user held it, i.e. the working volume):

* ``shape_mm``: what stays after the best rigid motion of the test points onto the full
  calibration's: errors of size (scale), and of form. This is what a part's dimensions carry.
* ``position_mm``: the whole error, including where the left camera frame itself lies (a
  principal point error turns the whole scene about the camera). A robot cell that registers
  the scanner to its own frame by measuring with it absorbs the rigid part; one that takes the
  camera frame from the calibration does not.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import cv2
import numpy as np

from .calibrate import MIN_VIEWS, board_points, calibrate_from_corners, camera_size
from .errors import SlscanError
from .rigid import kabsch, transform_points

#: the jackknife needs a calibration without each view: MIN_VIEWS views must remain
MIN_JACKKNIFE_VIEWS = MIN_VIEWS + 1
#: a board calibration whose own scatter alone moves a part's shape by more than this (mm)
#: is warned about: half the 0.1 mm a measured point may be off, so that the calibration
#: takes at most a quarter of that error budget
MAX_SHAPE_UNCERTAINTY_MM = 0.05


def calibration_uncertainty(left_corners: dict, right_corners: dict, inner_corners,
                            square_mm: float, image_size, calib: dict, fix_k3=None,
                            threads: int = 1) -> dict:
    """Leave-one-view-out jackknife of the 3D points a board calibration gives.

    Parameters
    ----------
    left_corners, right_corners : dict of name -> (cols * rows, 2) float32
        Detected corners per view (px), as :func:`slscan.calibrate.calibrate_from_corners`
        takes them.
    inner_corners, square_mm
        As :func:`slscan.calibrate.calibrate_stereo`.
    fix_k3 : bool, dict or None
        As :func:`slscan.calibrate.calibrate_stereo`; None (default): as ``calib`` decided
        (its ``k3_fixed``), so that every calibration without a view has the full one's model.
    image_size : (w, h)
        The left camera's image size (the right camera's is the calibration's,
        :func:`slscan.calibrate.camera_size`).
    calib : dict
        The full calibration of these corners (``K1 D1 K2 D2 R T``, ``per_view``): the views
        it left out stay out.
    threads : int
        Calibrations run side by side (OpenCV releases the GIL).

    Returns
    -------
    dict
        ``status`` "estimated" or "not estimated" (then ``why``); ``views`` (int, the
        calibrations without one view that succeeded), ``points`` (int, test points: the
        corners of the used left views, in the left frame), ``distance_mm`` (their median
        depth), and, in mm, the RMS over the points of the jackknife standard deviation of
        ``position_mm`` (3D), ``depth_mm`` (along the left optical axis) and ``shape_mm``
        (after a rigid fit, see the module docstring); ``rigid_mm``, the part of
        ``position_mm`` a rigid motion of the whole scene makes (the root of the difference
        of the squares). "not estimated" where the calibration fails without some view.
    """
    left, right = used_views(left_corners, calib, "left"), used_views(right_corners, calib, "right")
    if fix_k3 is None:
        fix_k3 = calib.get("k3_fixed")
    names = sorted(set(left) | set(right), key=str)
    if len(names) < MIN_JACKKNIFE_VIEWS:
        return {"status": "not estimated",
                "why": f"{len(names)} board views used; the jackknife needs {MIN_JACKKNIFE_VIEWS}"}
    pl, pr, depth = board_pixel_pairs(left, calib, inner_corners, square_mm, image_size)
    if len(depth) < 3:
        return {"status": "not estimated", "why": "no board corner lies in both images"}
    ref = triangulate(calib, pl, pr)

    def without(name):
        try:
            cal = calibrate_from_corners({n: c for n, c in left.items() if n != name},
                                         {n: c for n, c in right.items() if n != name},
                                         inner_corners, square_mm, image_size, fix_k3=fix_k3,
                                         image_size_right=camera_size(calib, "right"))
            pts = triangulate(cal, pl, pr)
        except (SlscanError, cv2.error):    # e.g. the view was a camera's last but MIN_VIEWS
            return None
        return pts if np.isfinite(pts).all() else None

    with _quiet():
        if threads > 1:
            with ThreadPoolExecutor(threads) as pool:
                runs = list(pool.map(without, names))
        else:
            runs = [without(n) for n in names]
    failed = [str(n) for n, r in zip(names, runs) if r is None]
    if failed:
        # the views a calibration cannot do without are the ones that pin it most: leaving
        # their runs out would understate the scatter
        return {"status": "not estimated",
                "why": f"the calibration fails without view(s) {', '.join(failed)}: too few views "
                       "to tell how well they pin it down"}
    m = len(runs)
    pts = np.stack(runs)                                  # (m, n, 3)
    fits = kabsch(pts, np.broadcast_to(ref, pts.shape))
    shape = np.stack([ref - transform_points(t, p) for t, p in zip(fits, pts)])

    def jackknife_var(a):                                 # (m, n, 3) -> (n, 3), per point and axis
        return (m - 1) / m * ((a - a.mean(axis=0)) ** 2).sum(axis=0)

    var, var_shape = jackknife_var(pts), jackknife_var(shape)
    position = float(np.sqrt(var.sum(axis=1).mean()))
    shape_mm = float(np.sqrt(var_shape.sum(axis=1).mean()))
    return {"status": "estimated", "views": m, "points": int(len(depth)),
            "distance_mm": float(np.median(depth)),
            "position_mm": position, "depth_mm": float(np.sqrt(var[:, 2].mean())), "shape_mm": shape_mm,
            "rigid_mm": float(np.sqrt(max(position ** 2 - shape_mm ** 2, 0.0)))}


def used_views(corners: dict, calib: dict, camera: str) -> dict:
    """The entries of ``corners`` (name -> corners) of the views ``calib`` used for ``camera``
    (its ``per_view`` records; a view it left out stays out)."""
    used = {r["name"] for r in calib.get("per_view") or [] if r.get("used") and r["camera"] == camera}
    return {n: c for n, c in corners.items() if str(n) in used}


def board_pixel_pairs(left_corners: dict, calib: dict, inner_corners, square_mm: float,
                      image_size) -> tuple:
    """The jackknife's test points: the board corners of the left views ``calib`` used, placed
    in the left frame with it and projected into both cameras, those inside both images (the
    left's ``image_size`` (w, h), the right's :func:`slscan.calibrate.camera_size` of ``calib``).

    Returns
    -------
    pl, pr : (n, 2) float64 px
        Raw pixel positions in the left and right camera.
    depth : (n,) float64 mm
        Their depth in the left camera frame.
    """
    left = used_views(left_corners, calib, "left")
    obj = board_points(inner_corners, square_mm).astype(np.float64)
    K1, D1, K2, D2 = (np.asarray(calib[k], np.float64) for k in ("K1", "D1", "K2", "D2"))
    R, T = np.asarray(calib["R"], np.float64), np.asarray(calib["T"], np.float64).reshape(3)
    points = []
    for corners in left.values():
        ok, rvec, tvec = cv2.solvePnP(obj, np.asarray(corners, np.float64).reshape(-1, 1, 2), K1, D1)
        if ok:
            points.append(obj @ cv2.Rodrigues(rvec)[0].T + tvec.reshape(1, 3))
    if not points:
        return np.empty((0, 2)), np.empty((0, 2)), np.empty(0)
    X = np.concatenate(points)
    pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K1, D1)[0].reshape(-1, 2)
    pr = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K2, D2)[0].reshape(-1, 2)
    w, h = (float(v) for v in image_size)
    wr, hr = (float(v) for v in camera_size(calib, "right"))
    inside = ((X[:, 2] > 0) & ((X @ R.T + T)[:, 2] > 0)
              & (pl[:, 0] >= 0) & (pl[:, 0] <= w - 1) & (pl[:, 1] >= 0) & (pl[:, 1] <= h - 1)
              & (pr[:, 0] >= 0) & (pr[:, 0] <= wr - 1) & (pr[:, 1] >= 0) & (pr[:, 1] <= hr - 1))
    return pl[inside], pr[inside], X[inside, 2]


def triangulate(calib: dict, pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
    """(n, 3) float64 left-frame points (mm) of raw pixel pairs ``pl``, ``pr`` (n, 2) under
    ``calib`` (``K1 D1 K2 D2 R T``): undistorted, then linear triangulation (OpenCV)."""
    ul = cv2.undistortPoints(np.asarray(pl, np.float64).reshape(-1, 1, 2), np.asarray(calib["K1"], np.float64),
                             np.asarray(calib["D1"], np.float64)).reshape(-1, 2)
    ur = cv2.undistortPoints(np.asarray(pr, np.float64).reshape(-1, 1, 2), np.asarray(calib["K2"], np.float64),
                             np.asarray(calib["D2"], np.float64)).reshape(-1, 2)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([np.asarray(calib["R"], np.float64), np.asarray(calib["T"], np.float64).reshape(3, 1)])
    Xh = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
    return (Xh[:3] / Xh[3]).T


@contextmanager
def _quiet():
    """The calibrations without one view repeat the full one's warnings: keep them silent."""
    logger = logging.getLogger("slscan.calibrate")
    was = logger.disabled
    logger.disabled = True
    try:
        yield
    finally:
        logger.disabled = was
