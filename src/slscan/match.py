"""Stereo matching on the rectified grid.

Both cameras' decoded maps (see :mod:`slscan.decode`, remapped by :mod:`slscan.rectify`) are
dicts of (H, W) arrays: ``col_index``, ``row_index`` (int16, -1 invalid or no row code),
``col_coord``, ``row_coord`` (float32 projector px, NaN invalid), ``reason`` (uint8, 0 valid)
and, in paper mode, ``frames`` (F, H, W), the rectified intensity stack.

Disparity is ``x_left - x_right`` in rectified px, for every LEFT pixel, NaN where none.

* :func:`match_coarse` -- the paper's "fast region block search": a left block (a run of
  equal (column, row) stripe labels along a rectified row) matches the right run with the
  same label on the same row; block-level disparity, centre to centre. Then the column
  stripe alone, then the stripes beside it (where the right camera skips the stripe).
* :func:`match_fine` -- ``'precise'``: sub-pixel, where the right row's continuous projector
  column equals the left pixel's, with a left-right check and a check that the disparity
  continues its row (mixed pixels at depth edges fail it); ``'paper'``: the paper's SSD of
  intensities over the frame stack, pixel by pixel inside the matched block.
"""

from __future__ import annotations

import numpy as np

from . import reasons

_ROW_BITS = 15               # label = col_index << _ROW_BITS | (row_index + 1), int32
_MAX_CANDIDATES = 8          # same-label right runs considered per left run


# -- parameters from the calibration and the data ----------------------------------------
def disparity_range(P1, P2_or_Q, z_min_mm: float, z_max_mm: float) -> tuple:
    """Disparity range that a working distance ``[z_min_mm, z_max_mm]`` maps to.

    Parameters
    ----------
    P1 : (3, 4) array_like
        Left rectified projection matrix (px).
    P2_or_Q : (3, 4) or (4, 4) array_like
        Right rectified projection matrix ``P2`` or the reprojection matrix ``Q``
        (both from ``cv2.stereoRectify``; horizontal rigs only).
    z_min_mm, z_max_mm : float
        Nearest and farthest depth (rectified left frame, mm).

    Returns
    -------
    (min_disp, max_disp) : tuple of float
        Disparity ``x_left - x_right`` in px; ``min_disp`` belongs to ``z_max_mm``.
    """
    P1 = np.asarray(P1, dtype=np.float64)
    M = np.asarray(P2_or_Q, dtype=np.float64)
    if P1.shape != (3, 4):
        raise ValueError(f"P1 must be 3 x 4, got shape {P1.shape}")
    if not 0 < z_min_mm < z_max_mm:
        raise ValueError(f"need 0 < z_min_mm < z_max_mm, got {z_min_mm}, {z_max_mm}")
    z = np.array([z_min_mm, z_max_mm], dtype=np.float64)
    if M.shape == (3, 4):
        if abs(M[1, 3]) > 1e-6 * abs(M[0, 3]):
            raise ValueError("P2 describes a vertical rig (P2[1, 3] != 0); matching runs along rows")
        # x_r = f (X + Tx) / Z + cx2 and x_l = f X / Z + cx1, with P2[0, 3] = f Tx
        d = -M[0, 3] / z + (P1[0, 2] - M[0, 2])
    elif M.shape == (4, 4):
        if M[3, 2] == 0:
            raise ValueError("Q[3, 2] is 0: not a stereo reprojection matrix")
        # W = Q[3,2] d + Q[3,3] and Z = Q[2,3] / W
        d = (M[2, 3] / z - M[3, 3]) / M[3, 2]
    else:
        raise ValueError(f"second matrix must be P2 (3 x 4) or Q (4 x 4), got shape {M.shape}")
    return float(d.min()), float(d.max())


def valid_mask(dec: dict) -> np.ndarray:
    """Pixels whose column code and coordinate are usable: (H, W) bool."""
    ok = np.asarray(dec["reason"]) == reasons.VALID
    ok &= np.asarray(dec["col_index"]) >= 0
    # u == u is False only for NaN (cheaper than isfinite; a decoded u is never infinite)
    coord = np.asarray(dec["col_coord"])
    ok &= coord == coord
    return ok


def stripe_size(dec: dict) -> tuple:
    """Typical stripe size on this camera's grid, from its decoded maps.

    Returns
    -------
    (bw, bh) : tuple of float
        Median length in camera px of the runs of equal ``col_index`` along rows (``bw``)
        and of equal ``row_index`` along columns (``bh``; ``bw`` when there is no row code).
    """
    h, w = np.shape(dec["col_index"])
    # a sample of about 256 rows and 256 columns is plenty
    rows, cols = slice(None, None, max(1, h // 256)), slice(None, None, max(1, w // 256))
    sub = {k: np.asarray(dec[k])[rows] for k in ("reason", "col_index", "col_coord")}
    col = np.where(valid_mask(sub), sub["col_index"], -1).astype(np.int32)
    bw = _median_run(col)
    sub = {k: np.asarray(dec[k])[:, cols] for k in ("reason", "col_index", "col_coord", "row_index")}
    row = np.where(valid_mask(sub) & (sub["row_index"] >= 0), sub["row_index"], -1)
    bh = _median_run(np.ascontiguousarray(row.astype(np.int32).T)) if (row >= 0).any() else bw
    return bw, bh


def projector_stripe_px(index, coord) -> float:
    """Projector px per stripe, from a decoded index map and its continuous coordinate.

    Stripe ``s`` covers about ``[s * px, (s + 1) * px)``, so ``coord / (s + 0.5)`` is close to
    ``px``; the median over pixels from stripe 2 on is robust to the rounding of the edges.
    """
    step = max(1, np.size(index) // 1_000_000)  # a sample is plenty
    index = np.asarray(index).ravel()[::step]
    coord = np.asarray(coord).ravel()[::step]
    ok = (index >= 2) & np.isfinite(coord)
    if ok.sum() < 100:  # few stripes: the low ones must do
        ok = (index >= 0) & np.isfinite(coord)
    if not ok.any():
        raise ValueError("no decoded pixel: cannot tell the stripe width")
    return float(np.median(coord[ok] / (index[ok] + 0.5)))


def _median_run(lab: np.ndarray) -> float:
    runs = _Runs(np.ascontiguousarray(lab))
    n = runs.length[runs.label >= 0]
    if n.size == 0:
        raise ValueError("no valid decoded pixel: cannot tell the stripe size")
    return float(np.median(n))


# -- labels and runs -------------------------------------------------------------------------
def labels(dec: dict, use_rows: bool = True, valid=None) -> np.ndarray:
    """Block label per pixel: (H, W) int32, -1 where the column code is not valid.

    With ``use_rows`` the label is the (column stripe, row stripe) pair
    ``col * 2**15 + row + 1``, else the column stripe only. ``valid``: (H, W) bool, the
    pixels to label (default :func:`valid_mask`).
    """
    valid = valid_mask(dec) if valid is None else valid
    lab = np.asarray(dec["col_index"]).astype(np.int32)
    if use_rows:
        np.multiply(lab, 1 << _ROW_BITS, out=lab)
        np.add(lab, np.asarray(dec["row_index"]), out=lab, casting="unsafe")
        np.add(lab, 1, out=lab)
    np.copyto(lab, -1, where=~valid)
    return lab


class _Runs:
    """Runs of equal labels along the rows of an (H, W) int32 label map (-1 runs included).

    ``y``, ``x0`` (first px), ``length``, ``label`` per run, in raster order; ``paint``
    spreads one value per run back onto the pixels (one ``np.repeat``, no per-pixel index).
    """

    def __init__(self, lab: np.ndarray):
        self.shape = lab.shape
        h, w = lab.shape
        flat = lab.ravel()
        start = np.empty(flat.size, dtype=bool)
        start[0] = True
        np.not_equal(flat[1:], flat[:-1], out=start[1:])
        start[::w] = True
        s = np.flatnonzero(start)
        self.length = np.diff(np.append(s, flat.size))
        self.y = s // w
        self.x0 = s - self.y * w
        self.label = flat[s]

    def centre(self) -> np.ndarray:
        return self.x0 + 0.5 * (self.length - 1)

    def paint(self, values, fill) -> np.ndarray:
        """(H, W) array of each pixel's run value; ``fill`` on runs labelled -1."""
        v = np.where(self.label >= 0, values, fill)
        return np.repeat(v, self.length).reshape(self.shape)


def _run_keys(runs: _Runs) -> np.ndarray:
    return runs.y.astype(np.int64) << 32 | (runs.label.astype(np.int64) & 0xFFFFFFFF)


class _RunIndex:
    """The labelled runs of the right (destination) rows, sorted for lookup by (row, label)."""

    def __init__(self, runs: _Runs, dx: int):
        keep = runs.label >= 0
        key = _run_keys(runs)[keep]
        order = np.argsort(key, kind="stable")
        self.key = key[order]
        self.centre = (runs.centre()[keep] * dx)[order]   # the window steps dx px along the row

    def match(self, ys, ls, c_src, min_disp, max_disp):
        """Block disparity (NaN none) and reason of src runs (row ``ys``, label ``ls``)."""
        ks = ys.astype(np.int64) << 32 | (ls.astype(np.int64) & 0xFFFFFFFF)
        lo = np.searchsorted(self.key, ks, "left")
        count = np.searchsorted(self.key, ks, "right") - lo
        disp = np.full(ks.size, np.nan)
        why = np.full(ks.size, reasons.NO_CODE, dtype=np.uint8)
        why[count > 0] = reasons.DISPARITY_RANGE
        # most labels are once on the right row: no candidate table for those
        one = np.flatnonzero(count == 1)
        d = c_src[one] - self.centre[lo[one]]
        disp[one] = np.where((d >= min_disp) & (d <= max_disp), d, np.nan)
        multi = np.flatnonzero(count > 1)
        if multi.size:
            n = min(int(count[multi].max()), _MAX_CANDIDATES)
            cand = np.full((n, multi.size), np.nan)
            for k in range(n):
                has = np.flatnonzero(count[multi] > k)
                d = c_src[multi[has]] - self.centre[lo[multi[has]] + k]
                cand[k, has] = np.where((d >= min_disp) & (d <= max_disp), d, np.nan)
            n_ok = np.isfinite(cand).sum(axis=0)
            unique = n_ok == 1
            disp[multi[unique]] = np.nanmax(cand[:, unique], axis=0)
            ambiguous = n_ok > 1
            if ambiguous.any():
                # the same label more than once on a row (a step in the part): keep the
                # candidate nearest to the row's unambiguous disparities
                ref = _row_reference(ys, disp, np.isfinite(disp))[multi[ambiguous]]
                pick = np.nanargmin(np.abs(cand[:, ambiguous] - ref), axis=0)
                disp[multi[ambiguous]] = cand[pick, np.flatnonzero(ambiguous)]
        why[np.isfinite(disp)] = reasons.VALID
        return disp, why


def _row_reference(ys, disp, unique):
    """Per run: median disparity of its row's unique matches (image median where none)."""
    y, d = ys[unique], disp[unique]
    ref_all = np.median(d) if d.size else 0.5 * (np.nanmin(disp, initial=0) + np.nanmax(disp, initial=0))
    ref_row = np.full(int(ys.max(initial=0)) + 1, ref_all)
    if d.size:
        order = np.lexsort((d, y))
        rows, first, cnt = np.unique(y[order], return_index=True, return_counts=True)
        ref_row[rows] = d[order][first + cnt // 2]
    return ref_row[ys]


def _match_label_runs(lab_src, lab_dst, min_disp, max_disp, dx, neighbours=False):
    """Block disparity and reason per src run; the src runs.

    With ``neighbours``, src runs whose label is not on the right row try the stripes
    beside theirs (labels are column stripes then): where the right camera sees a surface
    more obliquely its stripes can be narrower than a pixel, so one is skipped between two
    neighbours, and a left pixel near a boundary may carry the stripe on the other side of
    it. The crossing is then beside the run of stripe ``s - 1`` or ``s + 1``: their centres
    (averaged when both are found) seed the fine match.
    """
    src = _Runs(lab_src)
    dst = _RunIndex(_Runs(np.ascontiguousarray(lab_dst[:, ::dx])), dx)
    has = np.flatnonzero(src.label >= 0)
    ys, ls, c = src.y[has], src.label[has], src.centre()[has]
    d, why = dst.match(ys, ls, c, min_disp, max_disp)
    if neighbours:
        miss = np.flatnonzero(why == reasons.NO_CODE)
        found = np.stack([dst.match(ys[miss], ls[miss] + shift, c[miss], min_disp, max_disp)[0]
                          for shift in (-1, 1)])
        n = np.isfinite(found).sum(axis=0)
        got = n > 0
        d[miss[got]] = np.nansum(found[:, got], axis=0) / n[got]
        why[miss[got]] = reasons.VALID
    disp = np.full(src.label.size, np.nan)
    reason = np.full(src.label.size, reasons.NO_CODE, dtype=np.uint8)
    disp[has], reason[has] = d, why
    return src, disp, reason


def _coarse_one_way(src, dst, min_disp, max_disp, step=(1, 1)):
    """Block disparity for every src pixel, (H, W) float32, and reason (H, W) uint8."""
    dx, dy = (int(s) for s in step)
    if dx < 1 or dy < 1:
        raise ValueError(f"step must be positive integers, got {step}")
    valid = valid_mask(src)
    valid_dst = valid_mask(dst)
    # a decoded stripe without a coordinate has nothing to match: its boundaries were not
    # located (NO_COORD); the matchable pixels are NO_CODE until matched, and so are those
    # with no stripe (on a rig that matches the row code, rectify carries it as col_*, and
    # the reason is the column code's)
    reason = np.asarray(src["reason"]).astype(np.uint8)
    ok = reason == reasons.VALID
    np.copyto(reason, np.uint8(reasons.NO_CODE), where=ok)
    np.copyto(reason, np.uint8(reasons.NO_COORD), where=ok & (np.asarray(src["col_index"]) >= 0) & ~valid)
    disp = np.full(valid.shape, np.nan, dtype=np.float32)
    todo = valid.copy()
    if dy > 1:
        todo[np.arange(valid.shape[0]) % dy != 0] = False
    has_rows = bool((np.asarray(src["row_index"]) >= 0).any())
    passes = [(True, False)] if has_rows else []
    # full (column, row) labels first; column labels alone where a row-stripe edge flips
    # the row code between the cameras (the fine match checks the rows), then the stripes
    # beside the column label
    for use_rows, neighbours in passes + [(False, True)]:
        runs, run_disp, run_why = _match_label_runs(
            labels(src, use_rows, todo), labels(dst, use_rows, valid_dst), min_disp, max_disp,
            dx, neighbours)
        why = runs.paint(run_why, np.uint8(reasons.NO_CODE))
        got = todo & (why != reasons.NO_CODE)
        np.copyto(disp, runs.paint(run_disp.astype(np.float32), np.float32(np.nan)), where=got)
        np.copyto(reason, why, where=got)
        todo &= ~got
    if dy > 1:
        # rows between searched ones inherit the searched row's block disparity where the
        # column stripe is the same at the same x (a row-stripe edge may lie between them;
        # the fine match checks the rows)
        searched = np.zeros(valid.shape, dtype=bool)
        searched[::dy] = True
        y0 = (np.arange(valid.shape[0]) // dy) * dy
        lab = labels(src, use_rows=False, valid=valid)
        same = (lab == lab[y0]) & valid & ~searched
        disp[same] = disp[y0][same]
        reason[same] = reason[y0][same]
        reason[valid & ~searched & ~same] = reasons.NO_CODE
    return disp, reason


def _check_pair(left: dict, right: dict, keys=("col_index", "row_index", "col_coord", "reason")):
    for name, dec in (("left", left), ("right", right)):
        missing = [k for k in keys if k not in dec]
        if missing:
            raise ValueError(f"{name} decoded maps lack {missing}")
    shape = np.shape(left["col_index"])
    for name, dec in (("left", left), ("right", right)):
        for k in keys:
            if np.shape(dec[k])[-2:] != shape:
                raise ValueError(f"{name} {k} has shape {np.shape(dec[k])}, expected {shape} "
                                 "(both cameras on one rectified grid)")


# -- public matchers -------------------------------------------------------------------------
def match_coarse(left: dict, right: dict, min_disp: float, max_disp: float,
                 block=None, step=(1, 1)) -> tuple:
    """Coarse block match: the paper's fast region block search, vectorised.

    A left block is a run of equal (column stripe, row stripe) labels along a rectified row
    (one stripe wide and, over consecutive rows, one stripe high); it matches the run of
    the same label on the same row of the right image. Scanning a window along the row
    until the labels agree finds the same run; looking the label up (a sort and a binary
    search over all runs) finds it without the scan. Where a row-stripe edge makes the row
    codes differ between the cameras, the column label alone is tried; where that is not
    on the right row either (the right camera sees the surface more obliquely and skips
    the stripe between two pixels), the runs of the stripes beside it give the block.
    Runs are found and painted back with whole-array operations (int32 labels), so the
    cost is a few passes over the image.

    Parameters
    ----------
    left, right : dict
        Rectified decoded maps (see module doc), each (H, W).
    min_disp, max_disp : float
        Allowed disparity ``x_left - x_right`` in px (see :func:`disparity_range`).
    block : (bw, bh) or None
        Block size in camera px; the blocks are the label runs themselves, so it only bounds
        ``step``. Default :func:`stripe_size` of the left maps.
    step : (dx, dy)
        The window's step along the right row (px), and the row step: only every ``dy``-th
        row is searched, the others take its block disparity where the label is the same.
        ``dy`` must not exceed the block height.

    Returns
    -------
    disparity : (H, W) float32
        Block-level disparity in px (the same on a whole run), NaN where none.
    reason : (H, W) uint8
        0 matched; the left decode reason where the left pixel is invalid; ``NO_COORD``
        where its stripe decoded but has no coordinate; ``NO_CODE`` where the label is not on
        the right row (or the pixel has no stripe); ``DISPARITY_RANGE`` where it is only
        outside the range.
    """
    _check_pair(left, right)
    if not min_disp < max_disp:
        raise ValueError(f"min_disp {min_disp} must be below max_disp {max_disp}")
    _, bh = (stripe_size(left) if step[1] > 1 else (1.0, 1.0)) if block is None else block
    if step[1] > max(1.0, bh):
        raise ValueError(f"row step {step[1]} exceeds the block height {bh:g} px: "
                         "whole blocks would be skipped")
    return _coarse_one_way(left, right, min_disp, max_disp, step)


def match_fine(left: dict, right: dict, coarse, mode: str = "precise", **params) -> tuple:
    """Fine match around a coarse disparity.

    Parameters
    ----------
    left, right : dict
        Rectified decoded maps (``frames`` (F, H, W) too in paper mode).
    coarse : tuple (disparity, reason) or (H, W) float array
        Output of :func:`match_coarse`.
    mode : {'precise', 'paper'}
        ``'precise'``: sub-pixel disparity from the continuous projector column with a
        left-right and a row-continuity check (:func:`slscan.match_fine.match_precise`, whose keyword
        parameters ``params`` passes on). ``'paper'``: integer disparity of least SSD of the
        frame stacks inside the block (:func:`slscan.match_fine.match_paper`).

    Returns
    -------
    disparity : (H, W) float32
        px, NaN where none.
    cost : (H, W) float32
        precise: left-right residual in projector px; paper: SSD over the frames (DN²).
    reason : (H, W) uint8
        0 valid, else the coarse/decode reason or ``NO_CODE``, ``ROW_MISMATCH``,
        ``OCCLUDED`` (left-right check), ``BREAKS_ROW`` (continuity check), ``DISPARITY_RANGE``.
    """
    from . import match_fine as fine

    if isinstance(coarse, tuple):
        coarse_disp, coarse_reason = coarse
    else:
        coarse_disp = np.asarray(coarse)
        coarse_reason = np.where(np.isfinite(coarse_disp), reasons.VALID, reasons.NO_CODE)
    coarse_disp = np.asarray(coarse_disp, dtype=np.float32)
    if coarse_disp.shape != np.shape(left["col_index"]):
        raise ValueError(f"coarse disparity has shape {coarse_disp.shape}, "
                         f"expected {np.shape(left['col_index'])}")
    if mode == "precise":
        _check_pair(left, right)
        return fine.match_precise(left, right, coarse_disp, np.asarray(coarse_reason), **params)
    if mode == "paper":
        _check_pair(left, right, ("col_index", "row_index", "col_coord", "reason", "frames"))
        return fine.match_paper(left, right, coarse_disp, np.asarray(coarse_reason), **params)
    raise ValueError(f"mode must be 'precise' or 'paper', got {mode!r}")
