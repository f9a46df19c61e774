"""Merging registered poses into one cloud, meshing it, and writing PLY files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import open3d as o3d


def _pcd(points, normals=None, colors=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    return pcd


def merge_clouds(clouds, transforms, voxel_mm, normals=None, colors=None):
    """All registered poses in the reference frame, voxel-merged, with outward normals.

    Parameters
    ----------
    clouds : list of (N_i, 3) float arrays, mm, each in its pose's left camera frame.
    transforms : (P, 4, 4) float array, pose -> reference frame (mm); poses whose
        transform holds NaN (not registered) are left out.
    voxel_mm : float
        Merge voxel (mm): points (and normals, colours) inside one voxel are averaged.
    normals : list of (N_i, 3) float arrays, optional; estimated when absent.
    colors : list of (N_i,) or (N_i, 3) float arrays in [0, 1], optional.

    Returns
    -------
    points : (M, 3) float64, mm.
    normals : (M, 3) float64, unit, pointing out of the part (towards the cameras that
        saw the point).
    colors : (M, 3) float64, only returned when ``colors`` is given.
    """
    transforms = np.asarray(transforms, np.float64)
    if transforms.shape != (len(clouds), 4, 4):
        raise ValueError(f"transforms shape {transforms.shape} != ({len(clouds)}, 4, 4)")
    if not voxel_mm > 0:
        raise ValueError(f"voxel_mm must be > 0 mm, got {voxel_mm}")
    merged = o3d.geometry.PointCloud()
    for k, pts in enumerate(clouds):
        if not np.isfinite(transforms[k]).all():
            continue
        pts = np.asarray(pts, np.float64)
        ok = np.isfinite(pts).all(axis=1)
        n = None if normals is None or normals[k] is None else np.asarray(normals[k])[ok]
        c = None
        if colors is not None:
            c = np.asarray(colors[k], np.float64)[ok]
            c = np.repeat(c[:, None], 3, axis=1) if c.ndim == 1 else c
        pcd = _pcd(pts[ok], n, c)
        if n is None:
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_mm, max_nn=30))
        # Orient in the pose's own frame, where its camera sits at the origin: a measured
        # surface faced the camera, so this is outward. Then the averages agree in sign.
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        merged += pcd.transform(transforms[k])
    if len(merged.points) == 0:
        raise ValueError("no registered pose to merge (every transform is NaN)")
    merged = merged.voxel_down_sample(voxel_mm)
    merged.normalize_normals()
    pts, nrm = np.asarray(merged.points), np.asarray(merged.normals)
    if colors is not None:
        return pts, nrm, np.asarray(merged.colors)
    return pts, nrm


def mesh_from_cloud(points, normals, depth=9, trim_quantile=0.05, n_threads=1):
    """Screened Poisson surface of an oriented cloud, trimmed where support is thin.

    Parameters
    ----------
    points, normals : (N, 3) float arrays, mm and unit outward normals.
    depth : int
        Octree depth (grid of at most 2**depth cells across the cloud's bounding cube).
    trim_quantile : float in [0, 1)
        Vertices whose Poisson density (number of samples supporting them) is below this
        quantile are removed: Poisson closes unseen regions (the part's base) with
        surface that no point supports.
    n_threads : int
        Poisson threads; 1 keeps the result bit-for-bit reproducible.

    Returns
    -------
    vertices : (V, 3) float64, mm.
    triangles : (T, 3) int32 vertex indices.
    """
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 10:
        raise ValueError(f"mesh_from_cloud needs (N >= 10, 3) points, got {points.shape}")
    if not 0 <= trim_quantile < 1:
        raise ValueError(f"trim_quantile must be in [0, 1), got {trim_quantile}")
    pcd = _pcd(points, normals)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=int(depth), n_threads=int(n_threads))
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, trim_quantile))
    # Poisson also extrapolates beyond the data; the cloud's box (plus a little) bounds it.
    box = pcd.get_axis_aligned_bounding_box()
    margin = 0.01 * np.linalg.norm(box.get_extent())
    box = o3d.geometry.AxisAlignedBoundingBox(box.min_bound - margin, box.max_bound + margin)
    mesh = mesh.crop(box)
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int32)


def _atomic_write(path, write):
    """Write via ``write(tmp_path)`` then rename; the temp name keeps the .ply suffix
    because open3d picks the format from the extension."""
    path = Path(path)
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.ply")
    try:
        if not write(str(tmp)):
            raise OSError(f"open3d could not write {tmp}")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_mesh_ply(path, vertices, triangles):
    """Write a triangle mesh (mm) as binary PLY, atomically."""
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    mesh.compute_vertex_normals()
    _atomic_write(path, lambda p: o3d.io.write_triangle_mesh(p, mesh, write_ascii=False))


def write_cloud_ply(path, points, normals=None):
    """Write a point cloud (mm, optional normals) as binary PLY, atomically."""
    pcd = _pcd(points, normals)
    _atomic_write(path, lambda p: o3d.io.write_point_cloud(p, pcd, write_ascii=False))
