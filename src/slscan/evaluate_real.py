"""Measures of a real scan without ground truth: how smooth its surface is locally."""

from __future__ import annotations

import numpy as np


def plane_noise(points, window: int = 9, min_valid: float = 0.9) -> dict:
    """Local plane noise: RMS residual of a plane fitted to each small window of points.

    The grid is cut into non-overlapping ``window`` x ``window`` tiles; tiles with at least
    ``min_valid`` of their pixels valid get a least-squares plane (through the centroid, the
    normal being the smallest principal axis), and the RMS of the point-to-plane distances.
    On smooth surfaces this is the measurement noise (curvature adds a little).

    Parameters
    ----------
    points : (H, W, 3) float array
        mm, NaN where none (e.g. the left rectified grid of a triangulated pose).
    window : int
        Tile side in pixels.
    min_valid : float
        Least fraction of valid pixels for a tile to count.

    Returns
    -------
    dict with ``median_mm``, ``p90_mm`` (over tiles), ``n_windows`` and ``rms_mm`` ((n,)
    float64, per tile).
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must be (H, W, 3), got {p.shape}")
    if window < 3:
        raise ValueError(f"window {window} must be at least 3 px")
    h, w = (p.shape[0] // window) * window, (p.shape[1] // window) * window
    tiles = (p[:h, :w].reshape(h // window, window, w // window, window, 3)
             .transpose(0, 2, 1, 3, 4).reshape(-1, window * window, 3))
    ok = np.isfinite(tiles).all(-1)
    keep = ok.mean(1) >= min_valid
    tiles, ok = tiles[keep], ok[keep]
    empty = {"median_mm": float("nan"), "p90_mm": float("nan"), "n_windows": 0,
             "rms_mm": np.empty(0)}
    if not len(tiles):
        return empty
    n = ok.sum(1, keepdims=True)
    t = np.where(ok[..., None], tiles, 0.0)
    centred = np.where(ok[..., None], t - t.sum(1, keepdims=True) / n[..., None], 0.0)
    cov = np.einsum("nki,nkj->nij", centred, centred) / n[..., None]
    # smallest eigenvalue of the scatter = mean squared distance to the best plane
    rms = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, 0], 0.0))
    return {"median_mm": float(np.median(rms)), "p90_mm": float(np.percentile(rms, 90)),
            "n_windows": int(len(rms)), "rms_mm": rms}
