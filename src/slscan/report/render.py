"""Pictures of point clouds for the report.

open3d's offscreen renderer is tried first; it needs a GPU context (EGL or Vulkan) that a
headless machine often lacks, and then a plain z-buffered point splat (numpy) with
headlight shading is drawn instead.
"""

from __future__ import annotations

import numpy as np

from ..images import write_png


def _look_rotation(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def splat(points: np.ndarray, normals: np.ndarray | None, eye, target, up=(0.0, -1.0, 0.0),
          size=(640, 480), fov_deg: float = 35.0) -> np.ndarray:
    """Render points as a shaded depth-tested splat seen from ``eye`` looking at ``target``.

    Parameters
    ----------
    points : (N, 3) float, mm
    normals : (N, 3) float or None
    eye, target, up : 3-vectors in the points' frame (mm)
    size : (w, h) px

    Returns
    -------
    image : (h, w) uint8, background 255
    """
    w, h = size
    img = np.full((h, w), 255, np.uint8)
    ok = np.isfinite(points).all(axis=1)
    if normals is not None:
        ok &= np.isfinite(normals).all(axis=1)
    if not ok.any():
        return img
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    Rm = _look_rotation(eye, target, np.asarray(up, float))
    pc = (points[ok] - eye) @ Rm.T
    front = pc[:, 2] > 1e-3
    pc = pc[front]
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    u = np.round(f * pc[:, 0] / pc[:, 2] + w / 2).astype(np.int64)
    v = np.round(f * pc[:, 1] / pc[:, 2] + h / 2).astype(np.int64)
    if normals is not None:
        nc = normals[ok][front] @ Rm.T
        shade = np.abs(nc[:, 2])                 # headlight
    else:
        z = pc[:, 2]
        shade = 1.0 - (z - z.min()) / max(np.ptp(z), 1e-9)
    gray = (40 + 200 * shade).astype(np.uint8)
    # splat 2 x 2 so that sparse clouds still read as surfaces
    zbuf = np.full(h * w, np.inf)
    val = np.zeros(h * w, np.uint8)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u + du, v + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            idx = vv[inside] * w + uu[inside]
            z = pc[inside, 2]
            order = np.lexsort((z, idx))          # nearest first per pixel
            idx_s, first = np.unique(idx[order], return_index=True)
            zs = z[order][first]
            closer = zs < zbuf[idx_s]
            zbuf[idx_s[closer]] = zs[closer]
            val[idx_s[closer]] = gray[inside][order][first][closer]
    hit = np.isfinite(zbuf)
    img.reshape(-1)[hit] = val[hit]
    return img


def views_around(points: np.ndarray, n: int = 3, elevation_deg: float = 20.0) -> list:
    """``n`` (eye, target) pairs around the cloud's centre, starting from the camera side."""
    ok = points[np.isfinite(points).all(axis=1)]
    centre = np.median(ok, axis=0)
    radius = float(np.percentile(np.linalg.norm(ok - centre, axis=1), 98))
    dist = 4.5 * max(radius, 1.0)   # the cloud fills ~70 % of a 35 degree view
    # the left camera looks along +z from the origin: start behind the centre on -z
    out = []
    for k in range(n):
        az = np.radians(360.0 * k / n)
        el = np.radians(elevation_deg)
        d = np.array([np.sin(az) * np.cos(el), -np.sin(el), -np.cos(az) * np.cos(el)])
        out.append((centre + dist * d, centre))
    return out


_OPEN3D_OK = None   # None: not tried yet; False: no GPU context on this machine


def _open3d_render(points, normals, eye, target, size) -> np.ndarray | None:
    """open3d's offscreen renderer, or None where it cannot start (no EGL/Vulkan)."""
    global _OPEN3D_OK
    if _OPEN3D_OK is False:
        return None
    try:
        import open3d as o3d
        r = o3d.visualization.rendering.OffscreenRenderer(*size)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        if normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
        mat = o3d.visualization.rendering.MaterialRecord()
        mat.shader = "defaultLit" if normals is not None else "defaultUnlit"
        mat.point_size = 2.0
        r.scene.set_background([1.0, 1.0, 1.0, 1.0])
        r.scene.add_geometry("cloud", pcd, mat)
        r.setup_camera(35.0, np.asarray(target, float), np.asarray(eye, float), [0.0, -1.0, 0.0])
        img = np.asarray(r.render_to_image())
        _OPEN3D_OK = True
        return img[..., :3].mean(axis=2).astype(np.uint8)
    except Exception:   # headless machines without a GPU context: use the plain splat
        _OPEN3D_OK = False
        return None


def render_cloud_png(path, points, normals=None, n_views: int = 1, size=(640, 480)) -> list:
    """Write ``n_views`` renders of a cloud (PNG files ``path`` with _k suffixes); return names."""
    from pathlib import Path
    path = Path(path)
    names = []
    if len(points) > 600_000:   # enough for a 640 x 480 picture
        idx = np.linspace(0, len(points) - 1, 600_000).astype(np.int64)
        points = points[idx]
        normals = normals[idx] if normals is not None else None
    for k, (eye, target) in enumerate(views_around(points, n_views)):
        img = _open3d_render(points, normals, eye, target, size)
        if img is None:
            img = splat(points, normals, eye, target, size=size)
        p = path.with_name(f"{path.stem}_{k}.png") if n_views > 1 else path
        write_png(p, img)
        names.append(p.name)
    return names
