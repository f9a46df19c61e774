"""Geometry of the virtual rig: two converging cameras, a projector between them, a turntable.

Frames (all in millimetres):

* **left** - the left camera frame, x right, y down, z forward. It is the world frame of
  everything the simulator writes.
* **right** - the right camera frame; ``x_right = R @ x_left + T`` (OpenCV's convention).
* **projector** - pinhole frame of the projector, same axes convention as a camera.
* **part** - the workpiece's own frame; ``part_to_left`` of a pose maps it into the left frame.

The rig is the paper's: 12 mm lenses, the sensor scaled so that the field of view at any
resolution is the paper's (3856 px x 1.67 um wide), a ~120 mm baseline converging at ~500 mm,
and an 854 x 480 projector between the cameras aimed at the same point.
"""

from __future__ import annotations

import cv2
import numpy as np

# The paper's camera: 3856 x 2764 px, 1.67 um pixels (6.44 mm wide sensor), 12 mm lens.
PAPER_WIDTH_PX = 3856
PAPER_HEIGHT_PX = 2764
PAPER_PITCH_MM = 1.67e-3
FOCAL_MM = 12.0
SENSOR_WIDTH_MM = PAPER_WIDTH_PX * PAPER_PITCH_MM

# Known lens distortion (OpenCV k1 k2 p1 p2 k3 on normalised coordinates): about 1 % at the
# image corners, monotonic well beyond the field, different for the two lenses.
DIST_LEFT = (-0.09, 0.15, 4e-4, -3e-4, -0.05)
DIST_RIGHT = (-0.07, 0.11, -2e-4, 5e-4, 0.02)

# Normalised-coordinate undistortion must be far more exact than the 5 fixed iterations
# OpenCV runs by default: ground truth is checked to 0.01 px.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT, 12, 0.0)


def rotate(Rm, points) -> np.ndarray:
    """``points @ Rm.T`` for many points (N, 3): rotate each by ``Rm`` (3, 3).

    einsum, because a BLAS (N, 3) x (3, 3) product is an order of magnitude slower here.
    """
    return np.einsum("ij,kj->ik", np.asarray(points, np.float64), np.asarray(Rm, np.float64))


def transform(M, points) -> np.ndarray:
    """Apply the 4 x 4 rigid transform ``M`` to points (N, 3)."""
    return rotate(M[:3, :3], points) + M[:3, 3]


def look_at(centre, target, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Rotation (3, 3) from rig coordinates into a camera at ``centre`` looking at ``target``.

    Rows are the camera's x (right), y (down), z (forward) axes in rig coordinates.
    """
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def rotation(axis, angle_deg: float) -> np.ndarray:
    """Right-handed rotation (3, 3) by ``angle_deg`` about unit vector ``axis``."""
    axis = np.asarray(axis, float)
    rvec = axis / np.linalg.norm(axis) * np.deg2rad(angle_deg)
    return cv2.Rodrigues(rvec)[0]


def rigid(Rm, t) -> np.ndarray:
    """4 x 4 homogeneous transform from rotation ``Rm`` (3, 3) and translation ``t`` (3,)."""
    M = np.eye(4)
    M[:3, :3] = Rm
    M[:3, 3] = t
    return M


def camera_matrix(width: int, height: int, focal_scale: float = 1.0, aspect: float = 1.0,
                  centre_offset=(0.0, 0.0)) -> np.ndarray:
    """K (3, 3) of the paper's 12 mm camera at ``width`` x ``height`` px.

    The pixel pitch is scaled with ``width`` so the horizontal field stays the paper's;
    ``centre_offset`` shifts the principal point by a fraction of the image size.
    """
    fx = FOCAL_MM / (SENSOR_WIDTH_MM / width) * focal_scale
    cx = (width - 1) / 2 + centre_offset[0] * width
    cy = (height - 1) / 2 + centre_offset[1] * height
    return np.array([[fx, 0.0, cx], [0.0, fx * aspect, cy], [0.0, 0.0, 1.0]])


def make_rig_geometry(width: int, height: int, working_distance: float = 500.0,
                      baseline: float = 120.0, projector_size=(854, 480),
                      projector_field_mm: float = 300.0, right_size=None) -> dict:
    """The virtual rig's ground-truth geometry, expressed in the left camera frame.

    Parameters
    ----------
    width, height : int
        Camera image size in pixels.
    working_distance : float
        Distance (mm) from the baseline's midpoint to the point both cameras converge on.
    baseline : float
        Distance (mm) between the camera centres.
    projector_size : (int, int)
        Projector width, height in pixels.
    projector_field_mm : float
        Width (mm) of the projected image at the working distance.
    right_size : (int, int), optional
        The right camera's image size in pixels, where it differs from the left's; its
        pixel pitch follows, so both cameras keep the paper's field of view.

    Returns
    -------
    geom : dict
        ``K1 D1 K2 D2`` (3, 3) / (5,) float64; ``R`` (3, 3), ``T`` (3,) mm with
        ``x_right = R x_left + T``; ``image_size`` (w, h) of the left camera and
        ``image_size_right`` of the right one; ``proj_K`` (3, 3) mapping a point
        in the projector frame to the *continuous* projector coordinate (pixel ``i`` covers
        ``[i, i + 1)``, see :mod:`slscan.patterns`); ``proj_size`` (w, h);
        ``left_to_proj`` (4, 4); ``right_centre``, ``proj_centre`` (3,) mm in the left frame;
        ``axis_point`` (3,) mm and ``axis_dir`` (3,) - the turntable axis in the left frame;
        ``rig_to_left`` (3, 3) - rotation from rig axes into left camera axes.
    """
    # Rig frame: origin mid-baseline, x along the baseline, y down, z towards the part.
    target = np.array([0.0, 0.0, working_distance])
    c_left = np.array([-baseline / 2, 0.0, 0.0])
    c_right = np.array([baseline / 2, 0.0, 0.0])
    # The projector sits between the cameras, a little above the baseline, so that its
    # shadows are not all horizontal.
    c_proj = np.array([0.0, -30.0, 0.0])
    r_left = look_at(c_left, target)
    # A real right camera is never mounted perfectly: a small roll and pitch on top of the
    # convergence keep R from being a pure yaw (rectification has something to do).
    r_right = rotation((0, 0, 1), 0.3) @ rotation((1, 0, 0), -0.2) @ look_at(c_right, target)
    r_proj = look_at(c_proj, target)

    def to_left(p):  # rig point -> left camera coordinates
        return r_left @ (np.asarray(p, float) - c_left)

    R = r_right @ r_left.T
    T = -R @ to_left(c_right)
    left_to_proj = rigid(r_proj @ r_left.T, -(r_proj @ r_left.T) @ to_left(c_proj))

    pw, ph = projector_size
    dist_p = np.linalg.norm(target - c_proj)
    fp = pw * dist_p / projector_field_mm
    proj_K = np.array([[fp, 0.0, pw / 2], [0.0, fp, ph / 2], [0.0, 0.0, 1.0]])
    rw, rh = (int(v) for v in (right_size or (width, height)))
    return {
        "K1": camera_matrix(width, height, 1.0, 1.0, (0.004, -0.003)),
        "D1": np.array(DIST_LEFT, float),
        "K2": camera_matrix(rw, rh, 1.004, 0.9995, (-0.003, 0.002)),
        "D2": np.array(DIST_RIGHT, float),
        "R": R,
        "T": T,
        "image_size": (int(width), int(height)),
        "image_size_right": (rw, rh),
        "proj_K": proj_K,
        "proj_size": (int(pw), int(ph)),
        "left_to_proj": left_to_proj,
        "right_centre": to_left(c_right),
        "proj_centre": to_left(c_proj),
        "axis_point": to_left(target),
        "axis_dir": r_left @ np.array([0.0, 1.0, 0.0]),
        "rig_to_left": r_left,
    }


def left_to_right(geom: dict) -> np.ndarray:
    """4 x 4 transform from the left camera frame into the right one."""
    return rigid(geom["R"], geom["T"])


def turntable_pose(geom: dict, angle_deg: float) -> np.ndarray:
    """part_to_left (4, 4) for the turntable at ``angle_deg``.

    The part frame's origin sits on the turntable axis at the working distance; at angle 0
    the part axes are the rig's (x along the baseline, y down, z away from the cameras).
    The turntable turns right-handedly about ``axis_dir`` (down).
    """
    spin = rotation(geom["axis_dir"], angle_deg)
    return rigid(spin @ geom["rig_to_left"], geom["axis_point"])


def pixel_rays(K, D, xy) -> np.ndarray:
    """Ray direction through distorted pixel positions, in that camera's frame.

    Parameters
    ----------
    K : (3, 3) array_like
    D : (5,) array_like
        OpenCV distortion k1 k2 p1 p2 k3.
    xy : (N, 2) float array
        Pixel positions on the raw (distorted) image, centres at integers.

    Returns
    -------
    rays : (N, 3) float64
        ``(x_n, y_n, 1)``: a point at depth Z along the ray is ``Z * rays``.
    """
    xy = np.ascontiguousarray(np.asarray(xy, np.float64).reshape(-1, 1, 2))
    n = cv2.undistortPoints(xy, np.asarray(K, float), np.asarray(D, float),
                            criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    return np.column_stack([n, np.ones(len(n))])


def project(K, D, points_cam) -> np.ndarray:
    """Pixel positions (N, 2) of points (N, 3) given in that camera's frame (mm)."""
    pts = np.ascontiguousarray(np.asarray(points_cam, np.float64).reshape(-1, 3))
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.asarray(K, float),
                              np.asarray(D, float))
    return px.reshape(-1, 2)


def field_radius(K, D, size) -> float:
    """Largest normalised radius of the image corners' rays (for 'inside the image' tests).

    Polynomial distortion folds back far outside the field; a point whose normalised radius
    exceeds this (plus a margin) cannot be in the image even if projectPoints says so.
    """
    w, h = size
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    r = pixel_rays(K, D, corners)[:, :2]
    return float(np.hypot(r[:, 0], r[:, 1]).max())


def in_image(K, D, size, points_cam) -> tuple:
    """Which camera-frame points (N, 3) project inside the image, and where.

    Returns
    -------
    inside : (N,) bool
    px : (N, 2) float64
        Pixel positions (centres at integers); meaningless where ``inside`` is False.
    """
    pts = np.asarray(points_cam, np.float64).reshape(-1, 3)
    w, h = size
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        rn = np.hypot(pts[:, 0], pts[:, 1]) / z
    ok = (z > 1e-6) & (rn < field_radius(K, D, size) * 1.05)
    px = np.full((len(pts), 2), np.nan)
    if ok.any():
        px[ok] = project(K, D, pts[ok])
    inside = ok & (px[:, 0] >= -0.5) & (px[:, 0] < w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] < h - 0.5)
    return inside, px
