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


def lanczos_fill(disparity, max_hole_px: int, a: int = 2, region=None, band_rows=None) -> tuple:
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
    band_rows : int, optional
        Work in bands of this many rows (see :func:`hole_bounds`); the result does not
        depend on it. Default: the whole image at once.

    Returns
    -------
    filled_disparity : (H, W) float32
        The input with the filled holes' values.
    filled : (H, W) bool
        True where a value was interpolated.
    """
    d, hole = fill_inputs(disparity, max_hole_px, a, region)
    h = d.shape[0]
    step = int(band_rows or max(h, 1))
    bands = [(r0, min(r0 + step, h)) for r0 in range(0, h, step)]
    bounds = [hole_bounds(d, hole, max_hole_px, b) for b in bands]
    todo = fillable(hole, [b["bounded"] for b in bounds])
    return assemble_fill(d, [fill_band(d, todo, b) for b in bounds])


def fill_inputs(disparity, max_hole_px: int, a: int = 2, region=None) -> tuple:
    """Checked inputs of :func:`lanczos_fill`: ``d`` (H, W) float32 and ``hole`` (H, W) bool
    (not finite, and inside ``region``)."""
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if max_hole_px < 1:
        raise ValueError(f"max_hole_px must be at least 1, got {max_hole_px}")
    if a != 2:
        raise ValueError("only a = 2 (four samples per direction) is implemented")
    hole = ~np.isfinite(d)
    if region is not None:
        region = np.asarray(region, dtype=bool)
        if region.shape != d.shape:
            raise ValueError(f"region has shape {region.shape}, expected {d.shape}")
        hole &= region
    return d, hole


def hole_bounds(d, hole, max_hole_px: int, band) -> dict:
    """The gap around every hole pixel of rows ``band`` = (r0, r1), along its row and column.

    A hole pixel's gap along a row is the run of hole pixels it lies in: the bounds are the
    pixels just before and after the run, so the work is one pass to find the runs and then
    per run (holes are a few percent of the pixels), not per pixel. Rows are independent
    along x; along y the band is looked at with ``max_hole_px + 1`` rows above and below: a
    run cut off there is longer than ``max_hole_px`` on the whole image too, so both say "not
    bounded" and the bounded pixels' bounds are the same. Hence any split into bands gives
    the whole image's result.

    Parameters
    ----------
    d : (H, W) float32
        Disparity, NaN where none (the whole image).
    hole : (H, W) bool
        The pixels to fill (:func:`fill_inputs`).
    max_hole_px : int
    band : (r0, r1)

    Returns
    -------
    dict
        ``band``; ``bounded``: (r1 - r0, W) bool, the hole pixels bounded by valid disparity
        within ``max_hole_px`` along their row or their column. Per hole pixel of the band,
        in raster order (k,): ``ys``, ``xs`` (int64, image row and column); ``xl``, ``xr``,
        ``yu``, ``yd`` (int64): the nearest non-hole pixel left, right, above, below (-1 / W
        / -1 / H: none in reach); ``along_row``, ``along_col`` (bool).
    """
    r0, r1 = band
    h, w = d.shape
    halo = max_hole_px + 1
    lo, hi = max(r0 - halo, 0), min(r1 + halo, h)
    valid = np.isfinite(d[lo:hi])
    hol = hole[lo:hi]
    inner = slice(r0 - lo, r1 - lo)
    # along rows: the band's own rows
    ys, xs, xl, xr, along_row = _run_bounds(hol[inner], valid[inner], max_hole_px)
    # along columns: the same on the transposed band (halo included), then each hole pixel
    # of the band's rows picks its column run's bounds from a (rows, W) map
    cx, cy, yu_c, yd_c, col_c = _run_bounds(np.ascontiguousarray(hol.T), np.ascontiguousarray(valid.T),
                                            max_hole_px)
    n = hi - lo
    # a bound cut off by the band's edge is no bound: -1 above, H below, as on the whole image
    yu_c = np.where(yu_c >= 0, yu_c + lo, -1)
    yd_c = np.where(yd_c < n, yd_c + lo, h)
    ymap = np.empty((3, n, w), dtype=np.int64)
    ymap[0, cy, cx], ymap[1, cy, cx], ymap[2, cy, cx] = yu_c, yd_c, col_c
    at = (ys + (r0 - lo), xs)
    yu, yd, along_col = ymap[0][at], ymap[1][at], ymap[2][at] > 0
    bounded = np.zeros((r1 - r0, w), dtype=bool)
    bounded[ys, xs] = along_row | along_col
    return {"band": band, "bounded": bounded, "ys": ys + r0, "xs": xs, "xl": xl, "xr": xr,
            "yu": yu, "yd": yd, "along_row": along_row, "along_col": along_col}


def _run_bounds(hole, valid, max_hole_px):
    """Along the rows of ``hole`` (n, m) bool: for each hole pixel (raster order) its row,
    column, the column just before and just after its run (-1 / m at the edge), and whether
    the run is bounded (both exist, are valid, the run is at most ``max_hole_px`` long)."""
    n, m = hole.shape
    edge = np.zeros((n, m + 1), dtype=bool)
    # a run starts where hole goes on and ends where it goes off (edge columns: off outside)
    np.not_equal(hole[:, 1:], hole[:, :-1], out=edge[:, 1:-1])
    edge[:, 0], edge[:, -1] = hole[:, 0], hole[:, -1]
    ry, rx = np.nonzero(edge)          # per row: start, end, start, end, ...
    y, start, end = ry[0::2], rx[0::2], rx[1::2]
    before, after = start - 1, end
    ok = (before >= 0) & (after < m) & (end - start <= max_hole_px)
    ok[ok] = valid[y[ok], before[ok]] & valid[y[ok], after[ok]]
    length = end - start
    ys = np.repeat(y, length)
    # the hole pixels' columns: run start plus the offset inside the run
    offset = np.arange(ys.size) - np.repeat(np.cumsum(length) - length, length)
    xs = np.repeat(start, length) + offset
    return ys, xs, np.repeat(before, length), np.repeat(after, length), np.repeat(ok, length)


def fillable(hole, bounded) -> np.ndarray:
    """The hole pixels that are filled: (H, W) bool.

    A connected hole (8-neighbour) is filled only when each of its pixels is bounded
    (``bounded``: (H, W) bool, or the list of the bands' (rows, W) parts, in order) and it
    does not touch the image border. The one step that sees the whole image at once.
    """
    bounded = np.concatenate(bounded) if isinstance(bounded, (list, tuple)) else bounded
    if not hole.any() or not bounded.any():   # nothing to fill: no labelling needed
        return np.zeros(hole.shape, dtype=bool)
    n, comp = cv2.connectedComponents(hole.astype(np.uint8), connectivity=8)
    reject = np.zeros(n, dtype=bool)
    reject[0] = True  # label 0: not a hole
    reject[comp[hole & ~bounded]] = True
    for edge in (comp[0], comp[-1], comp[:, 0], comp[:, -1]):
        reject[edge] = True
    return hole & ~reject[comp]


def fill_band(d, todo, bounds: dict) -> tuple:
    """Interpolated values of the ``todo`` pixels of one band (its :func:`hole_bounds`).

    Returns
    -------
    ys, xs : (k,) int64
        Image row and column of each filled pixel (raster order).
    values : (k,) float64
        Their values (finite).
    """
    h, w = d.shape
    pick = todo[bounds["ys"], bounds["xs"]]
    ys, xs = bounds["ys"][pick], bounds["xs"][pick]
    r_ok, c_ok = bounds["along_row"][pick], bounds["along_col"][pick]
    cols, wx = _samples(xs, bounds["xl"][pick], bounds["xr"][pick], w)
    rows, wy = _samples(ys, bounds["yu"][pick], bounds["yd"][pick], h)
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
    return ys[ok], xs[ok], val[ok]


def assemble_fill(d, parts) -> tuple:
    """:func:`lanczos_fill`'s result from the bands' :func:`fill_band` parts."""
    out = d.copy()
    filled = np.zeros(d.shape, dtype=bool)
    for ys, xs, val in parts:
        out[ys, xs] = val
        filled[ys, xs] = True
    return out, filled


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
