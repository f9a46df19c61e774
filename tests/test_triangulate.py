"""Disparity -> points in the original left frame; normals; PLY round trip."""

import cv2
import numpy as np
import open3d as o3d
import pytest

from slscan.ply import read_ply, write_ply
from slscan.triangulate import _normals, depth, disparity_to_points, point_normals

SIZE = (320, 240)
N_PLANE = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])  # faces the camera
C_PLANE = -450.0  # n . p = c


@pytest.fixture(scope="module", params=[cv2.CALIB_ZERO_DISPARITY, 0], ids=["zero disp", "free cx"])
def rig(request):
    K1 = np.array([[400.0, 0, 161], [0, 402, 118], [0, 0, 1]])
    K2 = np.array([[398.0, 0, 158], [0, 399, 122], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, -0.08, 0.01]))[0]
    T = np.array([[-80.0], [1.5], [-2.0]])
    R1, R2, P1, P2, Q, *_ = cv2.stereoRectify(K1, np.zeros(5), K2, np.zeros(5), SIZE, R, T,
                                              flags=request.param, alpha=0)
    return dict(R1=R1, P1=P1, P2=P2, Q=Q)


def _plane_disparity(rig):
    """True disparity of the plane on the rectified grid, and the true points (original frame)."""
    w, h = SIZE
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    P1, P2, R1 = rig["P1"], rig["P2"], rig["R1"]
    ray_rect = np.stack([(x - P1[0, 2]) / P1[0, 0], (y - P1[1, 2]) / P1[1, 1], np.ones_like(x)], -1)
    ray = ray_rect @ R1  # R1^T applied to row vectors
    t = C_PLANE / (ray @ N_PLANE)
    p = ray * t[..., None]
    pr = p @ R1.T
    xr = (P2[0, 0] * pr[..., 0] + P2[0, 2] * pr[..., 2] + P2[0, 3]) / pr[..., 2]
    return (x - xr).astype(np.float32), p


def test_points_lie_on_the_plane_in_the_original_left_frame(rig):
    d, truth = _plane_disparity(rig)
    d[100:110, 50:60] = np.nan
    pts = disparity_to_points(d, rig["Q"], rig["R1"])
    assert pts.shape == (SIZE[1], SIZE[0], 3) and pts.dtype == np.float32
    ok = np.isfinite(d)
    assert np.isnan(pts[~ok]).all() and np.isfinite(pts[ok]).all()
    assert np.abs(pts[ok] @ N_PLANE - C_PLANE).max() < 0.01
    assert np.abs(pts[ok] - truth[ok]).max() < 0.02
    assert np.array_equal(depth(pts), pts[..., 2], equal_nan=True)


def test_normals_are_the_plane_normal_towards_the_camera(rig):
    d, _ = _plane_disparity(rig)
    d[100:110, 50:60] = np.nan
    pts = disparity_to_points(d, rig["Q"], rig["R1"])
    n = point_normals(pts)
    ok = np.isfinite(pts).all(-1)
    assert np.isfinite(n[ok]).all() and np.isnan(n[~ok]).all()
    assert np.abs(n[ok] @ N_PLANE - 1.0).max() < 1e-3  # N_PLANE points to the camera
    assert (np.einsum("ij,ij->i", n[ok], pts[ok]) < 0).all()


def test_normals_of_a_lone_point_are_nan():
    pts = np.full((5, 5, 3), np.nan, np.float32)
    pts[2, 2] = (0, 0, 100)
    assert np.isnan(point_normals(pts)).all()


def test_normals_skip_empty_columns_without_changing_a_byte():
    """Empty margins (and points with only some components NaN) give the bytes that the
    central differences over the whole width give."""
    rng = np.random.default_rng(3)
    h, w = 120, 300
    z = 500.0 + 0.05 * np.arange(w)[None, :] + rng.normal(0, 0.01, (h, w))
    pts = np.dstack([np.tile(np.arange(w, dtype=float), (h, 1)) * 0.1,
                     np.tile(np.arange(h, dtype=float)[:, None], (1, w)) * 0.1, z]).astype(np.float32)
    pts[:, :40] = np.nan
    pts[:, 250:] = np.nan
    pts[60:80] = np.nan
    pts[rng.random((h, w)) < 0.2] = np.nan
    pts[rng.random((h, w, 3)) < 0.02] = np.nan
    pts[5, 41, 1:] = np.nan                      # a point missing its y and z only
    whole = np.empty_like(pts)
    for r0 in range(0, h, 8):                    # the kernel on every column, block by block
        r1 = min(r0 + 8, h)
        lo, hi = max(r0 - 1, 0), min(r1 + 1, h)
        whole[r0:r1] = _normals(pts[lo:hi])[r0 - lo:r1 - lo]
    n = point_normals(pts)
    assert np.isfinite(n).any(axis=-1).sum() > 0.5 * np.isfinite(pts).all(-1).sum()
    assert np.array_equal(n, whole, equal_nan=True)


def test_bad_input():
    with pytest.raises(ValueError, match="2-D"):
        disparity_to_points(np.zeros((2, 3, 4)), np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="4 x 4"):
        disparity_to_points(np.zeros((2, 3)), np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        point_normals(np.zeros((4, 4)))


def _cloud(n=500, seed=1):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 100, (n, 3)).astype(np.float32)
    nrm = rng.normal(0, 1, (n, 3))
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    return (pts, nrm, rng.integers(0, 256, n).astype(np.uint8), rng.random(n) < 0.3,
            rng.random(n).astype(np.float32))


def test_ply_round_trip(tmp_path):
    pts, nrm, gray, filled, conf = _cloud()
    path = write_ply(tmp_path / "pose.ply", pts, nrm, gray, filled, conf)
    assert [p.name for p in tmp_path.iterdir()] == ["pose.ply"]  # no temporary left
    got = read_ply(path)
    assert list(got) == ["x", "y", "z", "nx", "ny", "nz", "gray", "filled", "confidence"]
    assert np.array_equal(np.stack([got["x"], got["y"], got["z"]], 1), pts)
    assert np.array_equal(np.stack([got["nx"], got["ny"], got["nz"]], 1), nrm)
    assert np.array_equal(got["gray"], gray) and got["gray"].dtype == np.uint8
    assert np.array_equal(got["filled"].astype(bool), filled)
    assert np.array_equal(got["confidence"], conf)
    pc = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(pc.points), pts)
    assert pc.has_normals() and np.allclose(np.asarray(pc.normals), nrm)


def test_ply_empty_and_bad_shapes(tmp_path):
    pts, nrm, gray, filled, conf = _cloud(0)
    got = read_ply(write_ply(tmp_path / "empty.ply", pts, nrm, gray, filled, conf))
    assert got["x"].size == 0
    pts, nrm, gray, filled, conf = _cloud(10)
    with pytest.raises(ValueError, match="normals"):
        write_ply(tmp_path / "bad.ply", pts, nrm[:5], gray, filled, conf)
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(ValueError, match="binary_little_endian"):
        read_ply(tmp_path / "ascii.ply")
