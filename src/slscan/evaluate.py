"""Accuracy against ground truth (simulated archives): the figures benches and the report quote."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import zarr

from .merge_register import point_spacing

#: a true surface point is covered by a measured point within this distance (mm) ...
COVERAGE_MM = 0.5
#: ... or within this many point spacings where the scan samples coarser: the true points
#: (raw pixel centres) and the measured ones (rectified pixel centres) lie up to ~0.7 of a
#: spacing apart on an exact scan (a 640-px camera at 1 m: 0.84 mm spacing, and an exact
#: scan "covered" 70 % at 0.5 mm)
COVERAGE_SPACINGS = 0.75


def truth_path(archive) -> Path | None:
    """The ground-truth folder beside a simulated archive (``<archive>.truth``), if any."""
    p = Path(str(archive).rstrip("/") + ".truth")
    return p if (p / "truth.zarr").is_dir() else None


def open_truth(archive):
    """(truth.zarr group, folder) of an archive, or (None, None)."""
    p = truth_path(archive)
    if p is None:
        return None, None
    return zarr.open_group(str(p / "truth.zarr"), mode="r"), p


def read_mesh(path) -> tuple:
    """(vertices (V, 3) float64 mm, triangles (T, 3) int32) of a PLY mesh.

    Raises
    ------
    ValueError
        The file is missing or holds no triangles (open3d would give an empty mesh, and
        every distance to it would be infinite or garbage).
    """
    if not Path(path).is_file():
        raise ValueError(f"{path}: ground-truth mesh missing")
    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        raise ValueError(f"{path}: not a triangle mesh (no triangles read)")
    return np.asarray(m.vertices), np.asarray(m.triangles)


def distances_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned distance (mm) of every point to a triangle mesh.

    Parameters
    ----------
    points : (N, 3) float, mm
    vertices : (V, 3) float, mm
    triangles : (T, 3) int

    Returns
    -------
    distance : (N,) float32, mm
    """
    if len(points) == 0:
        return np.zeros(0, np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_distance(q).numpy()


def nearest_distances(queries: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance (mm) from every query point to its nearest neighbour in ``points``."""
    if len(points) == 0:
        return np.full(len(queries), np.inf, np.float32)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(points, np.float32)))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(np.asarray(queries, np.float32)), 1)
    return np.sqrt(d2.numpy()[:, 0])


def truth_surface_points(truth, pose_index: int, step: int = 1) -> np.ndarray:
    """GT surface points (left camera frame, mm) that both cameras and the projector see.

    Taken at the raw left pixel centres (every ``step``-th pixel each way): depth times the
    pixel's undistorted ray, where ``left/lit`` and ``left/seen_by_right`` hold.
    """
    depth, mask = _seen_surface(truth, pose_index)
    depth, mask = depth[::step, ::step], mask[::step, ::step]
    ys, xs = np.nonzero(mask)
    pix = np.stack([xs * step, ys * step], axis=1).astype(np.float64).reshape(-1, 1, 2)
    K = np.asarray(truth.attrs["K1"], float)
    D = np.asarray(truth.attrs["D1"], float)
    ray = cv2.undistortPoints(pix, K, D).reshape(-1, 2)
    z = depth[ys, xs].astype(np.float64)
    return np.column_stack([ray[:, 0] * z, ray[:, 1] * z, z])


def truth_completeness(points: np.ndarray, truth, pose_index: int) -> float | None:
    """Share of the left camera's pixels on the true surface seen by both cameras and the
    projector that a point of ``points`` projects to, within 1 px.

    Unlike the coverage, it does not depend on how far the points are off: a point is
    projected into the left camera along its own ray (the true K1, D1), and a depth error
    moves it along that ray. The 1 px tolerance takes the rectified grid's sampling of the
    raw one, a little finer or coarser, which leaves raw pixels with no point on an exact
    scan.

    Parameters
    ----------
    points : (N, 3) float, mm, left camera frame
    truth : zarr group
        The archive's truth.zarr (``depth``, ``left/lit``, ``left/seen_by_right`` (P, H, W),
        attributes ``K1``, ``D1``).
    pose_index : int

    Returns
    -------
    completeness : float in [0, 1], or None where the truth has no such pixel
        Each point marks the pixel it projects to and the 8 around it (a 3 x 3 dilation), so
        a gap of up to 2 pixels between points counts as complete.
    """
    _, seen = _seen_surface(truth, pose_index)
    if not seen.any():
        return None
    h, w = seen.shape
    hit = np.zeros((h, w), np.uint8)
    pts = np.asarray(points, np.float64)
    pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)]
    if len(pts):
        K = np.asarray(truth.attrs["K1"], float)
        D = np.asarray(truth.attrs["D1"], float)
        uv = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
        col, row = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        hit[row[inside], col[inside]] = 1
        hit = cv2.dilate(hit, np.ones((3, 3), np.uint8))
    return float(np.mean(hit[seen] > 0))


def _seen_surface(truth, pose_index: int) -> tuple:
    """(depth (H, W) mm, mask (H, W) bool) of a pose's left camera: the pixels on the true
    surface that both cameras and the projector see."""
    depth = truth["depth"][pose_index]
    mask = truth["left/lit"][pose_index] & truth["left/seen_by_right"][pose_index]
    mask &= np.isfinite(depth)
    return depth, mask


def summary(d: np.ndarray) -> dict:
    """RMS, mean, median, 99th percentile and count of distances (mm)."""
    d = np.asarray(d, np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0, "rms_mm": None, "mean_mm": None, "median_mm": None, "p99_mm": None}
    return {"n": int(d.size), "rms_mm": float(np.sqrt(np.mean(d ** 2))), "mean_mm": float(d.mean()),
            "median_mm": float(np.median(d)), "p99_mm": float(np.percentile(d, 99))}


def pose_accuracy(points: np.ndarray, filled: np.ndarray, truth, truth_dir: Path, pose: str,
                  pose_index: int, mesh: tuple | None = None) -> dict:
    """Accuracy of one pose's cloud against its GT mesh.

    Parameters
    ----------
    points : (N, 3) float32, mm, left camera frame
    filled : (N,) bool, True for filled (interpolated) points
    mesh : (vertices, triangles), optional
        The pose's GT mesh if already read (:func:`read_mesh`); else read from ``truth_dir``.

    Returns
    -------
    dict with ``measured`` and ``filled`` distance summaries, ``filled_share`` (of all points),
    ``coverage`` (share of the GT surface seen by both cameras and the projector that has
    a measured point within ``coverage_mm``: :data:`COVERAGE_MM`, or
    :data:`COVERAGE_SPACINGS` median point spacings where that is more: a point farther
    off than that leaves its surface uncovered), and ``completeness``
    (:func:`truth_completeness` of the measured points: how much of that surface has a
    point at all, however far off).
    """
    verts, tris = mesh if mesh is not None else read_mesh(truth_dir / "meshes" / f"{pose}.ply")
    d = distances_to_mesh(points, verts, tris)
    gt = truth_surface_points(truth, pose_index)
    measured = points[~filled]
    near = nearest_distances(gt, measured)
    radius = coverage_radius(measured)
    return {"measured": summary(d[~filled]), "filled": summary(d[filled]),
            "filled_share": float(filled.mean()) if len(filled) else 0.0,
            "coverage": float(np.mean(near <= radius)) if len(gt) else None,
            "coverage_mm": float(radius), "gt_points": int(len(gt)),
            "completeness": truth_completeness(measured, truth, pose_index)}


def coverage_radius(points: np.ndarray) -> float:
    """The coverage radius (mm) for a cloud: :data:`COVERAGE_MM`, or
    :data:`COVERAGE_SPACINGS` times its median nearest-neighbour distance where that is more.

    Parameters
    ----------
    points : (N, 3) float, mm
    """
    spacing = point_spacing(points)
    return max(COVERAGE_MM, COVERAGE_SPACINGS * spacing) if np.isfinite(spacing) else COVERAGE_MM
