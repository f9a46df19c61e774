"""Rigid transforms of point sets: the least-squares fit (Kabsch) and applying a 4 x 4 transform.

Kept apart from the registration (``merge_register``, which needs open3d) so that stages
without open3d, such as calibrate's jackknife, use the same fit.
"""

from __future__ import annotations

import numpy as np


def kabsch(a, b):
    """Batched least-squares rigid transforms b ~ R a + t; a, b (K, n, 3) -> (K, 4, 4)."""
    ca, cb = a.mean(axis=1, keepdims=True), b.mean(axis=1, keepdims=True)
    h = np.einsum("kni,knj->kij", a - ca, b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("kji,klj->kil", vt, u)))
    fix = np.ones((len(a), 3))
    fix[:, 2] = d
    r = np.einsum("kji,kj,klj->kil", vt, fix, u)
    t = np.zeros((len(a), 4, 4))
    t[:, :3, :3] = r
    t[:, :3, 3] = cb[:, 0] - np.einsum("kij,kj->ki", r, ca[:, 0])
    t[:, 3, 3] = 1.0
    return t


def transform_points(transform, points):
    """Points (N, 3) moved by a 4x4 transform. einsum, not BLAS: a fixed order of sums."""
    return np.einsum("ij,nj->ni", transform[:3, :3], points) + transform[:3, 3]


def rigid_fit(target, points):
    """``points`` (n, 3) moved by the rotation and translation that bring them closest to
    ``target`` (n, 3) in the least-squares sense (:func:`kabsch`), no scaling."""
    return transform_points(kabsch(points[None], target[None])[0], points)
