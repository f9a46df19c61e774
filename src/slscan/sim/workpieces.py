"""Workpiece meshes in their own part frame (mm): a pressure vessel, a machined bracket and a
welded T-joint.

Part frame: origin at the centre of the part's bounding box, x along the baseline, y down,
z away from the cameras (at turntable angle 0). All three fit the ~270 x 190 mm field at
500 mm. Meshes are compositions of closed, outward-facing pieces (no booleans): where pieces
overlap, their hidden inner faces are never hit by a ray from outside.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from ..errors import SlscanError
from .rig import rotation

# Fine tessellation: the chord error of a 45 mm radius over 192 segments is 6 um, far below
# what the scanner resolves, so facets never show in the accuracy figures.
ROUND_SEGMENTS = 192


def _cylinder(radius: float, length: float, axis: str) -> o3d.geometry.TriangleMesh:
    """Closed cylinder centred at the origin along ``axis`` ('x', 'y' or 'z')."""
    m = o3d.geometry.TriangleMesh.create_cylinder(radius, length, ROUND_SEGMENTS, 1)
    turn = {"x": rotation((0, 1, 0), 90), "y": rotation((1, 0, 0), 90), "z": np.eye(3)}[axis]
    return m.rotate(turn, center=(0, 0, 0))


def _head(radius: float, depth: float, side: int) -> o3d.geometry.TriangleMesh:
    """Ellipsoidal vessel head (half-spheroid) closing the +x (side=1) or -x end at x = 0."""
    m = o3d.geometry.TriangleMesh.create_sphere(radius, ROUND_SEGMENTS // 2)
    m = m.rotate(rotation((0, 1, 0), 90), center=(0, 0, 0))   # poles on the x axis
    v = np.asarray(m.vertices)
    v[:, 0] *= depth / radius
    # Drop the half inside the shell; the shell's end cap closes the head from inside.
    tri = np.asarray(m.triangles)
    inner = (v[tri, 0] * side <= 1e-9).all(axis=1)
    m.remove_triangles_by_mask(inner)
    m.remove_unreferenced_vertices()
    return m


def vessel() -> o3d.geometry.TriangleMesh:
    """A horizontal pressure vessel: cylindrical shell, 2:1 ellipsoidal heads, a flanged nozzle.

    Shell 90 mm diameter x 130 mm, heads 22.5 mm deep (175 mm overall), nozzle 28 mm
    diameter standing 30 mm above the shell with a 48 mm x 6 mm flange.
    """
    r, length, head = 45.0, 130.0, 22.5
    parts = [_cylinder(r, length, "x")]
    for side in (1, -1):
        parts.append(_head(r, head, side).translate((side * length / 2, 0, 0)))
    # Nozzle on top (-y is up): its foot starts inside the shell so no gap shows.
    top = -(r + 30.0)
    foot = -np.sqrt(r ** 2 - 14.0 ** 2) + 2.0
    parts.append(_cylinder(14.0, foot - top, "y").translate((20.0, (foot + top) / 2, 0)))
    parts.append(_cylinder(24.0, 6.0, "y").translate((20.0, top + 3.0, 0)))
    return _centred(_join(parts))


def bracket() -> o3d.geometry.TriangleMesh:
    """A machined bracket: 170 x 120 x 12 mm plate with four 12 mm holes and a 14 mm step.

    The plate stands facing the cameras (its face in the part's x-y plane). A raised pad
    (65 x 120 mm, 14 mm proud, towards the cameras) makes the step; a 16 mm hole runs
    through pad and plate.
    """
    holes = [(5.0, -40.0, 6.0), (62.0, -40.0, 6.0), (62.0, 40.0, 6.0), (5.0, 40.0, 6.0),
             (-52.0, 0.0, 8.0)]
    plate = extrude_plate((-85.0, 85.0, -60.0, 60.0), holes, 0.0, 12.0)
    pad = extrude_plate((-85.0, -20.0, -60.0, 60.0), [holes[-1]], -14.0, 0.0)
    return _centred(_join([plate, pad]))


def tjoint() -> o3d.geometry.TriangleMesh:
    """A welded T-joint: a 10 mm web standing 60 mm out of a 200 x 150 x 10 mm base plate,
    with an 8 mm fillet weld along each side of its foot.

    The base plate faces the cameras; the web stands towards them, upright (along y), so
    that the turntable shows one side of it and then the other, and the concave corners
    where the welds meet the plate and the web are seen at steep angles, half hidden.
    """
    plate = _box((-100.0, 100.0), (-75.0, 75.0), (0.0, 10.0))
    web = _box((-5.0, 5.0), (-75.0, 75.0), (-60.0, 0.0))
    welds = [_prism([(side * 5.0, 0.0), (side * 13.0, 0.0), (side * 5.0, -8.0)], (-75.0, 75.0))
             for side in (1, -1)]
    return _centred(_join([plate, web] + welds))


def _box(xs, ys, zs) -> o3d.geometry.TriangleMesh:
    """Closed box between the given (min, max) bounds along x, y and z (mm)."""
    (x0, x1), (y0, y1), (z0, z1) = xs, ys, zs
    return o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0).translate((x0, y0, z0))


def _prism(profile_xz, ys) -> o3d.geometry.TriangleMesh:
    """Closed prism: a convex polygon in the x-z plane (mm) extruded from y = ys[0] to ys[1]."""
    pts = np.array([(x, y, z) for y in ys for x, z in profile_xz], np.float64)
    hull, _ = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).compute_convex_hull()
    return hull


WORKPIECES = {"vessel": vessel, "bracket": bracket, "tjoint": tjoint}


def make_workpiece(name: str) -> o3d.geometry.TriangleMesh:
    """The named workpiece mesh (legacy open3d TriangleMesh, part frame, mm)."""
    if name not in WORKPIECES:
        raise SlscanError(f"unknown workpiece {name!r}; choose one of {sorted(WORKPIECES)}")
    mesh = WORKPIECES[name]()
    mesh.compute_triangle_normals()
    return mesh


def extrude_plate(rect, holes, z0: float, z1: float, spacing: float = 5.0,
                  hole_segments: int = 96) -> o3d.geometry.TriangleMesh:
    """Closed mesh of a rectangular plate with round through-holes, between z0 < z1.

    Parameters
    ----------
    rect : (xmin, xmax, ymin, ymax)
        Outline in mm.
    holes : list of (cx, cy, r)
        Round holes in mm; each must lie at least 2 mm inside the outline and apart.
    z0, z1 : float
        Faces of the plate (mm); the z0 face faces -z (the cameras at angle 0).

    Returns
    -------
    mesh : open3d.geometry.TriangleMesh
        Watertight, outward normals.
    """
    tri2d, pts = _triangulate_with_holes(rect, holes, spacing, hole_segments)
    n = len(pts)
    verts = np.vstack([np.column_stack([pts, np.full(n, z0)]),
                       np.column_stack([pts, np.full(n, z1)])])
    # 2-D triangles are counter-clockwise (normal +z): the z1 face keeps them, the z0 face
    # is flipped so that its normal points to -z.
    faces = [tri2d[:, ::-1], tri2d + n]
    # Walls on the boundary edges (edges used by one triangle only), oriented outwards.
    edges = np.concatenate([tri2d[:, [0, 1]], tri2d[:, [1, 2]], tri2d[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    a, b = edges[counts[inverse.ravel()] == 1].T
    faces += [np.column_stack([a, b, b + n]), np.column_stack([a, b + n, a + n])]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts),
                                     o3d.utility.Vector3iVector(np.vstack(faces).astype(np.int32)))
    return mesh


def _triangulate_with_holes(rect, holes, spacing: float, hole_segments: int):
    """Delaunay triangulation of a rectangle minus round holes (counter-clockwise triangles).

    Points: the outline sampled every ``spacing`` mm, each hole's circle, and a grid inside
    kept a clear margin away from the holes and the outline, so that every outline and
    circle segment is a Delaunay edge; triangles whose centroid falls in a hole are dropped.
    """
    xmin, xmax, ymin, ymax = rect
    nx = max(2, int(np.ceil((xmax - xmin) / spacing)))
    ny = max(2, int(np.ceil((ymax - ymin) / spacing)))
    xs, ys = np.linspace(xmin, xmax, nx + 1), np.linspace(ymin, ymax, ny + 1)
    outline = np.vstack([np.column_stack([xs, np.full_like(xs, ymin)]),
                         np.column_stack([xs, np.full_like(xs, ymax)]),
                         np.column_stack([np.full(ny - 1, xmin), ys[1:-1]]),
                         np.column_stack([np.full(ny - 1, xmax), ys[1:-1]])])
    gx, gy = np.meshgrid(xs[1:-1], ys[1:-1])
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    rings = []
    for cx, cy, r in holes:
        if cx - r < xmin + 2 or cx + r > xmax - 2 or cy - r < ymin + 2 or cy + r > ymax - 2:
            raise ValueError(f"hole at ({cx}, {cy}) r {r} is not 2 mm inside the outline {rect}")
        ang = np.arange(hole_segments) * 2 * np.pi / hole_segments
        rings.append(np.column_stack([cx + r * np.cos(ang), cy + r * np.sin(ang)]))
        grid = grid[np.hypot(grid[:, 0] - cx, grid[:, 1] - cy) > r + 0.6 * spacing]
    pts = np.vstack([outline, grid] + rings)

    subdiv = cv2.Subdiv2D((int(np.floor(xmin)) - 10, int(np.floor(ymin)) - 10,
                           int(np.ceil(xmax - xmin)) + 20, int(np.ceil(ymax - ymin)) + 20))
    subdiv.insert([(float(x), float(y)) for x, y in pts])
    tri = subdiv.getTriangleList().reshape(-1, 3, 2).astype(np.float64)
    inside = ((tri[..., 0] >= xmin - 1e-3) & (tri[..., 0] <= xmax + 1e-3)
              & (tri[..., 1] >= ymin - 1e-3) & (tri[..., 1] <= ymax + 1e-3)).all(axis=1)
    tri = tri[inside]
    centroid = tri.mean(axis=1)
    for cx, cy, r in holes:
        tri = tri[np.hypot(centroid[:, 0] - cx, centroid[:, 1] - cy) > r]
        centroid = tri.mean(axis=1)
    # Back from (float32) coordinates to point indices.
    pts32 = pts.astype(np.float32)
    lookup = {(x, y): i for i, (x, y) in enumerate(map(tuple, pts32))}
    idx = np.array([[lookup[(np.float32(x), np.float32(y))] for x, y in t] for t in tri])
    # Counter-clockwise order.
    p = pts[idx]
    cross = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
             - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    idx[cross < 0] = idx[cross < 0][:, [0, 2, 1]]
    return idx, pts


def _join(parts) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh()
    for p in parts:
        out += p
    return out


def _centred(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """Move the mesh so that its bounding box is centred on the origin."""
    return mesh.translate(-mesh.get_axis_aligned_bounding_box().get_center())
