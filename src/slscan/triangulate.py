"""Disparity -> 3D points in the left camera's original frame, and their normals."""

from __future__ import annotations

import cv2
import numpy as np

from . import spans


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
    return mask_points(reproject(d, Q, R1), d)


#: rows reprojected at once. OpenCV sums each row's terms from the row's number in the array
#: it is given, so rows are always reprojected in these fixed blocks (counted from row 0, each
#: with its own row offset folded into the matrix): a band of any size, or the whole grid,
#: gives the same bytes.
REPROJECT_ROWS = 64


def reproject(disparity, Q, R1, rows=None) -> np.ndarray:
    """:func:`disparity_to_points` before :func:`mask_points`: (H, W, 3) float32, any value
    where the disparity is missing.

    Parameters
    ----------
    disparity : (H, W) float array
        As for :func:`disparity_to_points` (the whole grid).
    Q, R1 : array_like
        As for :func:`disparity_to_points`.
    rows : (r0, r1), optional
        Reproject only these rows (default all): (r1 - r0, W, 3), the same bytes as those
        rows of the whole grid's reprojection.
    """
    d = np.asarray(disparity, dtype=np.float32)
    Q = np.asarray(Q, dtype=np.float64)
    R1 = np.asarray(R1, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if Q.shape != (4, 4) or R1.shape != (3, 3):
        raise ValueError(f"Q must be 4 x 4 and R1 3 x 3, got {Q.shape} and {R1.shape}")
    r0, r1 = (0, d.shape[0]) if rows is None else (int(rows[0]), int(rows[1]))
    # Q [x y d 1] is the homogeneous point in the rectified frame and p_orig = R1^T p_rect,
    # so one 4 x 4 matrix takes (x, y, d, 1) straight to the original frame: OpenCV's
    # reprojection with it needs no (H, W, 3) rotation afterwards
    to_original = np.vstack([R1.T @ Q[:3], Q[3:]])
    out = np.empty((max(r1 - r0, 0), d.shape[1], 3), np.float32)
    for b0 in range(r0 - r0 % REPROJECT_ROWS, r1, REPROJECT_ROWS):
        b1 = min(b0 + REPROJECT_ROWS, d.shape[0])
        # the block's row y is the grid's row b0 + y: the offset moves into the matrix
        shifted = to_original.copy()
        shifted[:, 3] += b0 * to_original[:, 1]
        block = d[b0:b1]
        pts = cv2.reprojectImageTo3D(np.where(np.isfinite(block), block, np.float32(0)), shifted)
        lo, hi = max(r0, b0), min(r1, b1)
        out[lo - r0:hi - r0] = pts[lo - b0:hi - b0]
    return out


def mask_points(pts, disparity) -> np.ndarray:
    """NaN, in place, the points of :func:`reproject` that have no disparity or are not finite.

    Parameters
    ----------
    pts : (H, W, 3) float32
        Reprojected points (any rows of them).
    disparity : (H, W) float
        The disparity of the same rows.

    Returns
    -------
    pts : the same array
    """
    missing = ~np.isfinite(np.asarray(disparity))
    # d = 0 can reproject to infinity. The sum of the components is finite exactly where all
    # three are (a reduction over the short last axis would cost more than the reprojection).
    with np.errstate(invalid="ignore"):   # inf - inf is the NaN this is looking for
        total = pts[..., 0] + pts[..., 1] + pts[..., 2]
    _set_nan(pts, missing | ~np.isfinite(total))
    return pts


def _set_nan(pts, mask) -> None:
    """``pts[mask] = nan`` for (H, W, 3) points and an (H, W) mask, a component at a time
    (numpy's boolean assignment of whole points takes a slow path, ~6x slower)."""
    for k in range(pts.shape[-1]):
        np.copyto(pts[..., k], np.nan, where=mask)


def depth(points) -> np.ndarray:
    """Z of (H, W, 3) points: (H, W) float32 mm (NaN where no point)."""
    return np.asarray(points, dtype=np.float32)[..., 2].copy()


def point_normals(points) -> np.ndarray:
    """Unit normals of a grid of points, from its neighbours.

    The tangents are central differences along x and y, falling back to a one-sided
    difference where a neighbour is missing; the normal is their cross product, oriented
    towards the camera (``dot(n, p) < 0``). Computed in float32: neighbouring points are
    ~0.1 mm apart at ~500 mm, so a difference keeps ~1e-3 relative precision, a normal
    direction error of ~1e-3 rad at worst.

    Parameters
    ----------
    points : (H, W, 3) float array
        mm, NaN where none.

    Returns
    -------
    normals : (H, W, 3) float32
        NaN where the point or both neighbours along x or along y are missing.
    """
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"points must be (H, W, 3), got shape {p.shape}")
    out = np.empty_like(p)
    h = p.shape[0]
    # A few rows at a time, each with its neighbour rows: the dozen temporary planes of a
    # block stay in the CPU cache instead of streaming the whole image through memory a
    # dozen times (the same float32 operations on every pixel, so the same bytes).
    rows = max(_MIN_BLOCK_ROWS, _BLOCK_VALUES // max(1, p.shape[1]))
    for r0 in range(0, h, rows):
        r1 = min(r0 + rows, h)
        lo, hi = max(r0 - 1, 0), min(r1 + 1, h)
        block = p[lo:hi]
        # Only the columns from the first to the last with a point (in the block or its
        # neighbour rows): beyond them every normal is NaN, and a tangent at the span's edge
        # falls back to its one-sided difference whether or not the NaN columns are there,
        # so the span gives the same bytes as the whole width, for a fraction of the work
        # where the part does not fill the view.
        empty = np.isnan(block[..., 0]) & np.isnan(block[..., 1]) & np.isnan(block[..., 2])
        span = spans.column_span(~empty.all(axis=0))
        out[r0:r1] = np.nan
        if span is not None:
            c0, c1 = span
            out[r0:r1, c0:c1] = _normals(block[:, c0:c1])[r0 - lo:r1 - lo]
    return out


# values per plane of a block of point_normals: its dozen float32 planes of 64k values
# (~3 MB) stay in cache; 0.35 s instead of 0.61 s at paper resolution (17 rows a block).
# At least 8 rows a block, so that the two neighbour rows add at most a quarter.
_BLOCK_VALUES = 1 << 16
_MIN_BLOCK_ROWS = 8


def _normals(p):
    """:func:`point_normals` of one block (its first and last rows have no outer neighbour)."""
    # component planes: contiguous (H, W) arrays, so every step is a plain 2-D ufunc
    c = [np.ascontiguousarray(p[..., k]) for k in range(3)]
    tx = [_tangent(ck, axis=1) for ck in c]
    ty = [_tangent(ck, axis=0) for ck in c]
    n = [tx[(k + 1) % 3] * ty[(k + 2) % 3] - tx[(k + 2) % 3] * ty[(k + 1) % 3] for k in range(3)]
    del tx, ty
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_norm = 1.0 / np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        # towards the camera: dot(n, p) < 0; the sign and the scale in one factor
        dot = n[0] * c[0] + n[1] * c[1] + n[2] * c[2]
        scale = np.where(dot > 0, -inv_norm, inv_norm)
    out = np.empty_like(p)
    for k in range(3):
        np.multiply(n[k], scale, out=out[..., k])
    # a missing point has no normal, even where its two neighbours give tangents
    _set_nan(out, np.isnan(c[0] + c[1] + c[2]))
    return out


def _tangent(c, axis):
    """Central difference of an (H, W) plane along ``axis`` (0: y, 1: x), one-sided where
    one neighbour is NaN; NaN where both are."""
    def part(a, b):   # slice a:b along axis
        return (slice(a, b), slice(None)) if axis == 0 else (slice(None), slice(a, b))

    step = c[part(1, None)] - c[part(None, -1)]      # c[i + 1] - c[i], one shorter
    t = np.empty_like(c)
    t[part(None, 1)] = np.nan
    t[part(-1, None)] = np.nan
    np.subtract(c[part(2, None)], c[part(None, -2)], out=t[part(1, -1)])
    t[part(1, -1)] *= np.float32(0.5)
    # where the central difference is missing: forward (step at i), else backward (step at i - 1)
    for dst in (part(None, -1), part(1, None)):
        view = t[dst]
        np.copyto(view, step, where=np.isnan(view))
    return t
