"""Fill the disparity holes that occlusion leaves, with Lanczos interpolation (the paper's step 6).

Kernel ``L(x) = sinc(x) sinc(x / a)`` for ``|x| < a`` (else 0), ``a = 2``: four samples along
x give four intermediate values, then four along y (separable, 4 x 4).

Where the samples sit (the paper leaves it open; this is the project's choice): a hole is a
gap, not a missing grid point, so the kernel is stretched to the gap. Along a row, let ``xl``
and ``xr`` be the valid pixels that bound the gap around the hole pixel ``x``, and
``D = xr - xl``. The four samples are the pixels ``xl - D, xl, xr, xr + D`` (true pixels, at
the hole's own spacing ``D``), and ``x`` sits at ``t = (x - xl) / D`` between them, so the
kernel is evaluated at ``t + 1, t, 1 - t, 2 - t``. Columns likewise. On a regular grid with
``D = 1`` this is ordinary Lanczos-2 resampling, and a plane is reproduced to within a few
hundredths of ``D`` times its slope. A pixel bounded along both its row and its column uses
the 4 x 4 product of both sample sets; one bounded along only one of them (a long thin
occlusion strip) uses that direction's four. Samples that are invalid or outside the image
drop out and the weights are renormalised over the rest.

What is filled: a connected hole (8-neighbour) only when every one of its pixels is bounded
by valid disparity on both sides along its row or along its column, within ``max_hole_px``,
and the hole does not touch the image border. Background around the part is never bounded
that way, so filling never grows the part past its silhouette.
"""

from __future__ import annotations

import cv2
import numpy as np


def lanczos(x, a: int = 2) -> np.ndarray:
    """Lanczos kernel ``sinc(x) sinc(x / a)`` for ``|x| < a``, else 0 (float64, shape of x)."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    return np.where(x < a, np.sinc(x) * np.sinc(x / a), 0.0)


def lanczos_fill(disparity, max_hole_px: int, a: int = 2, region=None) -> tuple:
    """Fill enclosed holes of a disparity map by Lanczos interpolation.

    Parameters
    ----------
    disparity : (H, W) float array
        Disparity (px), NaN where not measured.
    max_hole_px : int
        Widest gap (px, along a row or a column) that is filled.
    a : int
        Lanczos order (the paper: 2). The sample layout above is for ``a = 2``.
    region : (H, W) bool, optional
        Where filling is allowed (e.g. the pixels the projector lights in the left view);
        pixels outside it are neither filled nor bridged. Default: everywhere.

    Returns
    -------
    filled_disparity : (H, W) float32
        The input with the filled holes' values.
    filled : (H, W) bool
        True where a value was interpolated.
    """
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if max_hole_px < 1:
        raise ValueError(f"max_hole_px must be at least 1, got {max_hole_px}")
    if a != 2:
        raise ValueError("only a = 2 (four samples per direction) is implemented")
    valid = np.isfinite(d)
    hole = ~valid
    if region is not None:
        region = np.asarray(region, dtype=bool)
        if region.shape != d.shape:
            raise ValueError(f"region has shape {region.shape}, expected {d.shape}")
        hole &= region
    h, w = d.shape
    out = d.copy()
    filled = np.zeros((h, w), dtype=bool)
    if not hole.any() or not valid.any():
        return out, filled

    xl, xr = _bounds(hole)
    yu, yd = (b.T for b in _bounds(np.ascontiguousarray(hole.T)))
    along_row = _bounded(valid, xl, xr, max_hole_px, axis=1)
    along_col = _bounded(valid, yu, yd, max_hole_px, axis=0)

    n, comp = cv2.connectedComponents(hole.astype(np.uint8), connectivity=8)
    reject = np.zeros(n, dtype=bool)
    reject[0] = True  # label 0: not a hole
    reject[comp[hole & ~(along_row | along_col)]] = True
    for edge in (comp[0], comp[-1], comp[:, 0], comp[:, -1]):
        reject[edge] = True
    todo = hole & ~reject[comp]

    ys, xs = np.nonzero(todo)
    r_ok, c_ok = along_row[ys, xs], along_col[ys, xs]
    cols, wx = _samples(xs, xl[ys, xs], xr[ys, xs], w)
    rows, wy = _samples(ys, yu[ys, xs], yd[ys, xs], h)
    wx[~r_ok] = 0
    wy[~c_ok] = 0
    both = r_ok & c_ok
    val = np.full(ys.size, np.nan)
    # 4 x 4 where bounded both ways; else the one direction's 4 samples
    val[both] = _weighted(d[rows[both, :, None], cols[both, None, :]],
                          wy[both, :, None] * wx[both, None, :])
    row_only = r_ok & ~c_ok | both & ~np.isfinite(val)
    val[row_only] = _weighted(d[ys[row_only, None], cols[row_only]], wx[row_only])
    col_only = ~r_ok & c_ok | both & ~np.isfinite(val)
    val[col_only] = _weighted(d[rows[col_only], xs[col_only, None]], wy[col_only])
    ok = np.isfinite(val)
    out[ys[ok], xs[ok]] = val[ok]
    filled[ys[ok], xs[ok]] = True
    return out, filled


def _bounds(hole):
    """Along rows: index of the nearest non-hole pixel left and right of each pixel (-1 / W: none)."""
    h, w = hole.shape
    x = np.arange(w)
    left = np.maximum.accumulate(np.where(hole, -1, x), axis=1)
    right = np.minimum.accumulate(np.where(hole, w, x)[:, ::-1], axis=1)[:, ::-1]
    return left, right


def _bounded(valid, lo, hi, max_hole_px, axis):
    """True where both bounds exist, are valid disparity and the gap is at most max_hole_px."""
    n = valid.shape[axis]
    ok = (lo >= 0) & (hi < n) & (hi - lo - 1 <= max_hole_px)
    lo_c, hi_c = np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1)
    if axis == 1:
        return ok & np.take_along_axis(valid, lo_c, 1) & np.take_along_axis(valid, hi_c, 1)
    return ok & np.take_along_axis(valid, lo_c, 0) & np.take_along_axis(valid, hi_c, 0)


def _samples(p, lo, hi, n):
    """Sample positions (k, 4) clipped into [0, n) and their Lanczos weights (0 outside)."""
    lo = lo.astype(np.float64)
    gap = np.maximum(hi - lo, 1.0)
    t = (p - lo) / gap
    pos = lo[:, None] + gap[:, None] * np.array([-1.0, 0.0, 1.0, 2.0])
    wts = lanczos(t[:, None] - np.array([-1.0, 0.0, 1.0, 2.0]))
    inside = (pos >= 0) & (pos < n)
    wts[~inside] = 0
    return np.clip(pos, 0, n - 1).astype(np.int64), wts


def _weighted(values, weights):
    """Sum of weights x values over the finite values, renormalised; NaN if the weights vanish."""
    axes = tuple(range(1, values.ndim))
    fin = np.isfinite(values)
    wts = np.where(fin, weights, 0.0)
    total = wts.sum(axis=axes)
    s = (wts * np.where(fin, values, 0.0)).sum(axis=axes)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0.5, s / total, np.nan)
