"""Disparity -> 3D points in the left camera's original frame, and their normals."""

from __future__ import annotations

import cv2
import numpy as np


def disparity_to_points(disparity, Q, R1) -> np.ndarray:
    """Reproject a rectified disparity map to 3D points.

    Parameters
    ----------
    disparity : (H, W) float array
        Disparity ``x_left - x_right`` (px) on the rectified grid, NaN where none.
    Q : (4, 4) array_like
        Reprojection matrix from ``cv2.stereoRectify``.
    R1 : (3, 3) array_like
        Rotation of the left camera's rectification (original -> rectified frame).

    Returns
    -------
    points : (H, W, 3) float32
        mm, in the LEFT camera's ORIGINAL (unrectified) frame; NaN where no disparity.
    """
    d = np.asarray(disparity, dtype=np.float32)
    Q = np.asarray(Q, dtype=np.float64)
    R1 = np.asarray(R1, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if Q.shape != (4, 4) or R1.shape != (3, 3):
        raise ValueError(f"Q must be 4 x 4 and R1 3 x 3, got {Q.shape} and {R1.shape}")
    missing = ~np.isfinite(d)
    rect = cv2.reprojectImageTo3D(np.where(missing, 0, d).astype(np.float32), Q)
    bad = missing | ~np.isfinite(rect).all(axis=-1)  # d = 0 can reproject to infinity
    rect[bad] = 0
    # p_rect = R1 p_orig, so p_orig = R1^T p_rect; row vectors: p_orig^T = p_rect^T R1
    pts = (rect.reshape(-1, 3).astype(np.float64) @ R1).reshape(rect.shape).astype(np.float32)
    pts[bad] = np.nan
    return pts


def depth(points) -> np.ndarray:
    """Z of (H, W, 3) points: (H, W) float32 mm (NaN where no point)."""
    return np.asarray(points, dtype=np.float32)[..., 2].copy()


def point_normals(points) -> np.ndarray:
    """Unit normals of a grid of points, from its neighbours.

    The tangents are central differences along x and y, falling back to a one-sided
    difference where a neighbour is missing; the normal is their cross product, oriented
    towards the camera (``dot(n, p) < 0``).

    Parameters
    ----------
    points : (H, W, 3) float array
        mm, NaN where none.

    Returns
    -------
    normals : (H, W, 3) float32
        NaN where the point or both neighbours along x or along y are missing.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"points must be (H, W, 3), got shape {p.shape}")
    tx = _tangent(p, axis=1)
    ty = _tangent(p, axis=0)
    n = np.cross(tx, ty)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        flip = np.einsum("ijk,ijk->ij", n, p) > 0
    n[flip] *= -1
    n[~np.isfinite(p).all(axis=-1)] = np.nan
    return n.astype(np.float32)


def _tangent(p, axis):
    """Central difference along ``axis``, one-sided where one neighbour is NaN."""
    nan = np.full_like(np.take(p, [0], axis=axis), np.nan)
    nxt = np.concatenate([np.delete(p, 0, axis=axis), nan], axis=axis)
    prv = np.concatenate([nan, np.delete(p, -1, axis=axis)], axis=axis)
    central = 0.5 * (nxt - prv)
    forward = nxt - p
    backward = p - prv
    t = np.where(np.isfinite(central), central, np.where(np.isfinite(forward), forward, backward))
    return t
