"""Fine matching kernels behind :func:`slscan.match.match_fine`.

Precise mode, per rectified row: the right row's continuous projector column ``u_R(x)`` is
cut into *segments*, runs of valid pixels where it rises steadily (a jump of more than
``max_step`` projector px between neighbours is a depth edge, not a surface). Within a segment
``u_R`` is monotonic, so the right position where it equals a left pixel's ``u_L`` is one
binary search and a linear interpolation between the two straddling pixels. All segments of
a band of rows are laid end to end in one rising key array (``segment * span + u``), so a
single ``np.interp`` of the pixel index over it (a C search that starts from the previous
query's place) serves every pixel of every row; the coarse disparity picks the segment
(the pixel's coarse match lies inside it, or beside it across a hole). A crossing may
lie up to a quarter pixel past a segment's end pixel (first order, with the segment's end
slope; ``_PAST_END_PX``): within that pixel's own footprint. The same is done right to left, and a left pixel
is kept only when the right disparity at its match agrees (``lr_tol_px``), which rejects pixels
that only the left camera sees. Last, a disparity must continue its row: it must agree with the
straight-line continuation of two matched neighbours on one side or the other
(``continuity_tol_px``); a mixed pixel at a depth edge, whose decoded column blends two
surfaces, breaks from both sides (or has no such neighbours) and is dropped.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from . import reasons, spans
from .match import _Runs, labels, projector_stripe_px, stripe_size, valid_mask

# How far (px) a crossing may lie past a segment's first or last pixel. A valid pixel's
# footprint reaches half a pixel beyond its centre, but rectify already carries a decoded
# region's edge half a pixel on (first order), and decode's coordinates are biased near
# bends: on the simulated bracket half a pixel here put 2 % of the matches it added > 1 px
# off, a quarter 0.1 % (of half as many).
_PAST_END_PX = 0.25


# -- precise ---------------------------------------------------------------------------------
def match_precise(left: dict, right: dict, coarse_disp, coarse_reason, min_disp=None,
                  max_disp=None, lr_tol_px: float = 0.5, row_tol=None, max_step=None,
                  rows_per_band: int = 32, threads: int = 2, row_err_px: float = 1.0,
                  continuity_tol_px=None) -> tuple:
    """Sub-pixel disparity where the continuous projector columns are equal.

    Parameters
    ----------
    left, right : dict
        Rectified decoded maps, (H, W) each.
    coarse_disp : (H, W) float32
        Coarse block disparity (px), NaN where none.
    coarse_reason : (H, W) uint8
        Its reasons (carried where the coarse match failed).
    min_disp, max_disp : float, optional
        Allowed disparity (px). Default: the coarse disparities' range widened by one
        stripe width.
    lr_tol_px : float
        Largest disagreement (px) between the left match and the right-to-left match.
    row_tol : float, optional
        Largest ``|v_L - v_R|`` (projector px) between matched pixels. Default: half a row
        stripe, or ``row_err_px`` rectified rows' worth of v if that is more (both measured
        from the maps); no row check without row codes.
    max_step : float, optional
        Largest change of ``u`` (projector px) between neighbouring pixels of one surface.
        Default half a column stripe, measured from the maps.
    rows_per_band : int
        Rows matched at once (rows are independent; bands keep the work in cache).
    threads : int
        Bands matched in parallel (numpy releases the GIL in the heavy operations).
    row_err_px : float
        How far (camera px) the two cameras' rectified rows may disagree (calibration);
        sets the default ``row_tol`` where row stripes are narrow.
    continuity_tol_px : float, optional
        Largest gap (px) between a pixel's disparity and the linear continuation of its two
        nearest matched neighbours along the row, on at least one side. Default
        ``lr_tol_px``: the continuation is one more estimate of the same disparity, held to
        the same agreement as the right-to-left one. ``np.inf``: no such check.

    Returns
    -------
    disparity : (H, W) float32 px, cost : (H, W) float32 projector px, reason : (H, W) uint8
    """
    h, w = coarse_disp.shape
    if min_disp is None or max_disp is None:
        bw, _ = stripe_size(left)
        finite = coarse_disp[np.isfinite(coarse_disp)]
        if finite.size == 0:
            raise ValueError("the coarse match found nothing: no disparity to refine")
        min_disp = float(finite.min()) - bw if min_disp is None else min_disp
        max_disp = float(finite.max()) + bw if max_disp is None else max_disp
    stripe_u = projector_stripe_px(left["col_index"], left["col_coord"])
    if max_step is None:
        # a surface moves u by a steady amount per pixel; a depth edge jumps. Half a stripe
        # is a jump for wide stripes; for stripes near one projector px, one camera px
        # already moves u further, so the data's own step sets the scale there.
        step = max(_median_step(left["col_coord"]), _median_step(right["col_coord"]))
        max_step = max(0.5 * stripe_u, 4.0 * step)
    max_step = float(max_step)
    continuity_tol_px = float(lr_tol_px if continuity_tol_px is None else continuity_tol_px)
    has_rows = bool((np.asarray(left["row_index"]) >= 0).any()
                    and (np.asarray(right["row_index"]) >= 0).any())
    if row_tol is None and has_rows:
        # half a row stripe; for stripes of ~1 projector px the rectified rows' own
        # disagreement (row_err_px camera px, times v's change per camera row) sets it
        row_tol = max(0.5 * projector_stripe_px(left["row_index"], left["row_coord"]),
                      row_err_px * _median_step(left["row_coord"], axis=0))

    # u must rise along the row for the segments; a mirrored projector makes it fall
    sign = _u_direction(left["col_coord"])
    disparity = np.full((h, w), np.nan, dtype=np.float32)
    cost = np.full((h, w), np.nan, dtype=np.float32)
    reason = np.asarray(coarse_reason, dtype=np.uint8).copy()
    keys = ("col_index", "row_index", "col_coord", "row_coord", "reason")

    def band(r0):
        rs = slice(r0, min(h, r0 + rows_per_band))
        disparity[rs], cost[rs], reason[rs] = _precise_rows(
            {k: left[k][rs] for k in keys}, {k: right[k][rs] for k in keys}, coarse_disp[rs],
            reason[rs], sign, min_disp, max_disp, lr_tol_px, row_tol if has_rows else None,
            max_step, continuity_tol_px)

    starts = range(0, h, rows_per_band)
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(band, starts))
    else:
        for r0 in starts:
            band(r0)
    return disparity, cost, reason


def _precise_rows(left, right, coarse_disp, coarse_reason, *settings):
    """:func:`match_precise` on a band of rows, its parameters settled (``settings``: those
    of :func:`_precise_span`).

    Only the columns where either camera has a valid pixel are matched: the segments, the
    searches and the checks read nothing else, and pixel indices enter only as differences
    along a row. A seed beyond the span still lands on an invalid pixel (the margin), in the
    same gap between segments as on the whole row.
    """
    h, w = coarse_disp.shape
    okL, okR = valid_mask(left), valid_mask(right)
    if not (okL.any() and okR.any()):
        return (np.full((h, w), np.nan, np.float32), np.full((h, w), np.nan, np.float32),
                np.where(coarse_reason == reasons.VALID, reasons.NO_CODE, coarse_reason))
    c0, c1 = spans.column_span((okL | okR).any(axis=0), 2)
    cols = slice(c0, c1)
    disparity = np.full((h, w), np.nan, np.float32)
    cost = np.full((h, w), np.nan, np.float32)
    reason = np.array(coarse_reason, dtype=np.uint8)
    disparity[:, cols], cost[:, cols], reason[:, cols] = _precise_span(
        {k: v[:, cols] for k, v in left.items()}, {k: v[:, cols] for k, v in right.items()},
        okL[:, cols], okR[:, cols], coarse_disp[:, cols], coarse_reason[:, cols], *settings)
    return disparity, cost, reason


def _precise_span(left, right, okL, okR, coarse_disp, coarse_reason, sign, min_disp, max_disp,
                  lr_tol_px, row_tol, max_step, continuity_tol_px):
    """:func:`_precise_rows` on its columns (``okL``, ``okR``: the cameras' valid pixels)."""
    h, w = coarse_disp.shape
    has_rows = row_tol is not None
    uL = sign * np.asarray(left["col_coord"], dtype=np.float64).ravel()
    uR = sign * np.asarray(right["col_coord"], dtype=np.float64).ravel()
    okL, okR = okL.ravel(), okR.ravel()
    # one key span for both cameras: segment * span + (u - umin) sorts by segment, then u
    umin = min(np.fmin.reduce(uL), np.fmin.reduce(uR))
    span = max(np.fmax.reduce(uL), np.fmax.reduce(uR)) - umin + 1.0
    segL = _Segments(uL, okL, w, max_step, umin, span)
    segR = _Segments(uR, okR, w, max_step, umin, span)

    # left -> right, seeded by the coarse block centre
    reason = np.asarray(coarse_reason, dtype=np.uint8).ravel().copy()
    cd = coarse_disp.ravel()
    q = np.flatnonzero((reason == reasons.VALID) & np.isfinite(cd) & okL)
    x_q = q % w
    seed = q - x_q + np.clip(np.rint(x_q - cd[q]), 0, w - 1).astype(np.int64)
    found, a, t = segR.lookup(uL[q], q, seed)
    reason[q[~found]] = reasons.NO_CODE
    q, a, t = q[found], a[found], t[found]
    b = a + 1

    # right -> left, for the consistency check: the two right pixels around each match are
    # searched in the left segment of the pixel that matched between them
    seedR = np.full(h * w, -1, dtype=np.int64)
    seedR[a] = q
    seedR[b] = q
    r = np.flatnonzero(seedR >= 0)
    back, a_l, t_l = segL.lookup(uR[r], r, seedR[r])
    dR = np.full(h * w, np.nan)
    # disparity x_L - x_R of each right pixel (flat indices: the crossing is on its row)
    dR[r] = np.where(back, (a_l - r) + t_l, np.nan)

    d = (q - a) - t
    d_back = (1 - t) * dR[a] + t * dR[b]
    # a segment's end pixel may have no match back (its u lies just past the other
    # camera's segment): then the neighbour alone checks the match
    d_back = np.where(np.isnan(dR[a]), dR[b], np.where(np.isnan(dR[b]), dR[a], d_back))
    lr = np.abs(d_back - d)
    cost_q = lr * np.abs(uR[b] - uR[a])  # the disagreement in projector px
    why = np.full(q.size, reasons.VALID, dtype=np.uint8)
    why[~(lr <= lr_tol_px)] = reasons.OCCLUDED
    # after the left-right check: out of range on the right means no match back either
    why[(d < min_disp) | (d > max_disp)] = reasons.DISPARITY_RANGE
    if has_rows:
        vL = np.asarray(left["row_coord"], dtype=np.float64).ravel()[q]
        vRow = np.asarray(right["row_coord"], dtype=np.float64).ravel()
        vR = (1 - t) * vRow[a] + t * vRow[b]
        why[np.abs(vL - vR) > row_tol] = reasons.ROW_MISMATCH  # NaN (no row code) passes
    reason[q] = why

    disparity = np.full(h * w, np.nan, dtype=np.float32)
    cost = np.full(h * w, np.nan, dtype=np.float32)
    keep = why == reasons.VALID
    disparity[q[keep]] = d[keep]
    cost[q[keep]] = cost_q[keep]
    disparity, cost, reason = disparity.reshape(h, w), cost.reshape(h, w), reason.reshape(h, w)
    if not np.isfinite(continuity_tol_px):   # the check is off
        return disparity, cost, reason
    broken = ~(_continuity_gap(disparity) <= continuity_tol_px) & (disparity == disparity)
    # a mixed pixel at a depth edge: its code blends two surfaces, so it finds a crossing
    # that none of them has
    reason[broken] = reasons.BREAKS_ROW
    disparity[broken] = np.nan
    cost[broken] = np.nan
    return disparity, cost, reason


def _continuity_gap(disparity):
    """Per pixel, the smaller over the two sides along the row of ``|d - (2 d1 - d2)|``, the gap
    to the straight line through its two nearest neighbours on that side (px); NaN where
    neither side has two matched neighbours within the disparity gradient limit. (H, W) float32.

    On a surface, smooth or creased, the disparity continues at least one side's line to
    within its noise; a pixel whose decoded column blends two surfaces at a depth edge lands
    between them and continues neither. A blend spread over several pixels is a steep but
    straight ramp of disparity: the gradient limit (the classical one of stereo vision,
    ``|step| <= 1`` times the mean step of the two cameras, i.e. neither view foreshortens
    the surface more than 3 times the other: a step from -2 to 2/3 px per px) keeps such
    ramps from vouching for each other.
    """
    h, w = disparity.shape
    pad = np.full((h, w + 4), np.nan, dtype=np.float32)
    pad[:, 2:-2] = disparity
    step = np.diff(pad, axis=1)           # step[:, i] = pad[:, i + 1] - pad[:, i]
    ok = (step >= -2.0) & (step <= 2.0 / 3.0)
    # left side: steps d2->d1 (pad cols 0->1) and d1->d (1->2); right side: d->d1, d1->d2
    left_ok = ok[:, :-3] & ok[:, 1:-2]
    right_ok = ok[:, 2:-1] & ok[:, 3:]
    gap_left = np.where(left_ok, np.abs(disparity - 2 * pad[:, 1:-3] + pad[:, :-4]), np.nan)
    gap_right = np.where(right_ok, np.abs(disparity - 2 * pad[:, 3:-1] + pad[:, 4:]), np.nan)
    return np.fmin(gap_left, gap_right)


def _median_step(coord, axis: int = 1) -> float:
    """Median |change of a coordinate| between neighbours along ``axis`` (projector px per
    camera px), from every 4th line."""
    coord = np.asarray(coord)
    step = max(4, coord.shape[1 - axis] // 256)   # 256 lines are plenty
    sample = coord[::step] if axis == 1 else coord[:, ::step]
    du = np.abs(np.diff(sample.astype(np.float64), axis=axis))
    du = du[np.isfinite(du)]
    return float(np.median(du)) if du.size else 0.0


def _u_direction(col_coord) -> float:
    """+1 when the projector column rises left to right along rectified rows, else -1."""
    col_coord = np.asarray(col_coord)
    du = np.diff(col_coord[:: max(4, col_coord.shape[0] // 256)], axis=1)
    du = du[np.isfinite(du)]
    if du.size == 0:
        return 1.0
    return 1.0 if np.median(du) >= 0 else -1.0


class _Segments:
    """The monotonic segments of ``u`` along the rows of one camera, as one sorted key array.

    ``seg`` (per pixel, -1 invalid) names each pixel's segment; the key ``seg * span + u``
    rises through the valid pixels in raster order (segments are numbered in raster order
    and u rises within one), and an invalid pixel repeats the key before it, so that the
    per-pixel key never falls and one search finds a crossing in any segment.
    """

    def __init__(self, u, ok, w, max_step, umin, span):
        n = u.size
        cont = np.zeros(n, dtype=bool)
        du = u[1:] - u[:-1]
        np.logical_and(ok[1:], ok[:-1], out=cont[1:])
        cont[1:] &= du > 0
        cont[1:] &= du <= max_step
        cont[::w] = False  # segments never wrap to the next row
        start = ok & ~cont
        seg = np.cumsum(start, dtype=np.int32)
        seg -= 1
        np.copyto(seg, np.int32(-1), where=~ok)
        # first and last pixel of each segment (a segment is a run of valid pixels)
        self.first = np.flatnonzero(start)
        end = ok.copy()
        end[:-1] &= ~cont[1:]
        self.last = np.flatnonzero(end)
        self.seg_before = np.maximum.accumulate(seg)   # the pixel's segment, or the last before it
        self.seg, self.w, self.u = seg, w, u
        self.umin, self.span = umin, span
        key = seg * span
        key += u
        key -= umin
        np.copyto(key, -1.0, where=~ok)  # below every valid key (those are >= 0)
        self.key = np.maximum.accumulate(key)
        self.pos_f = np.arange(n, dtype=np.float64)

    def lookup(self, uq, q, seed):
        """Sub-pixel place where ``u`` equals ``uq`` on the segment at ``seed`` (or one beside it).

        Parameters
        ----------
        uq : (n,) float64
            Wanted ``u`` values; ``q`` their flat pixel indices (for the row); ``seed`` the
            flat index of a pixel of the segment to search, on the row of ``q`` (or of a
            hole beside it: then the segments on either side are searched).

        Returns
        -------
        found : (n,) bool
        a : (n,) int64
            Flat index of the pixel before the crossing, on the row of ``q`` (where found).
        t : (n,) float64
            Fraction from ``a`` to ``a + 1`` (where found): the crossing is at flat ``a + t``;
            in [-0.5, 0) or (1, 1.5] where it lies past a segment's first or last pixel.
        """
        n = q.size
        if self.key.size < 2 or n == 0:
            return np.zeros(n, bool), np.zeros(n, np.int64), np.zeros(n)
        # the seed's segment (for a seed without a coordinate, the last one before its hole,
        # if that is on the row)
        seg0 = self.seg_before[seed]
        found, a, t = self._crossing(uq, seg0)
        found &= seg0 >= 0
        found[found] = self.first[seg0[found]] // self.w == q[found] // self.w
        # then, for the few left, the segments beside it (a noisy dip can split one stripe's
        # segment in two; the seed can lie in a hole beside the segment of the crossing, when
        # the right block is narrower than the left one): exact crossings first, then the half
        # pixel past a segment's end
        pending = np.flatnonzero(~found)
        candidates = [seg0 - 1, seg0 + 1]
        tries = [(self._crossing, s) for s in candidates]
        tries += [(self._past_end, s) for s in [seg0] + candidates]
        for find, s in tries:
            if pending.size == 0:
                break
            s_p = s[pending]
            ok = (s_p >= 0) & (s_p < self.first.size)
            # a segment beside may lie on the next row
            ok[ok] = self.first[s_p[ok]] // self.w == q[pending[ok]] // self.w
            try_ = pending[ok]
            hit_ok, a_t, t_t = find(uq[try_], s_p[ok])
            hit = try_[hit_ok]
            found[hit], a[hit], t[hit] = True, a_t[hit_ok], t_t[hit_ok]
            pending = pending[~found[pending]]
        return found, a, t

    def _past_end(self, uq, s):
        """Crossings within ``_PAST_END_PX`` before the first or past the last pixel of segment
        ``s``, to first order (the end pair's slope): ``ok``, ``a``, ``t`` as :meth:`_crossing`."""
        first, last = self.first[s], self.last[s]
        ok = last > first  # a slope needs two pixels
        lo, hi = np.where(ok, first, 0), np.where(ok, last, 1)
        u = self.u
        with np.errstate(divide="ignore", invalid="ignore"):
            t_before = (uq - u[lo]) / (u[lo + 1] - u[lo])      # < 0 before the first pixel
            t_after = (uq - u[hi - 1]) / (u[hi] - u[hi - 1])   # > 1 past the last pixel
        before = ok & (t_before >= -_PAST_END_PX) & (t_before < 0)
        after = ok & (t_after > 1) & (t_after <= 1 + _PAST_END_PX)
        a = np.where(before, lo, hi - 1)
        t = np.where(before, t_before, t_after)
        return before | after, a, t

    def _crossing(self, uq, s):
        """Pixel ``a`` before ``uq`` and fraction ``t`` to ``a + 1``, both on segment ``s``."""
        n_px = self.seg.size
        # interpolating the pixel index over the sorted keys finds the pixel before the
        # crossing in one pass (np.interp searches from the previous query's place, and the
        # queries come nearly sorted); whether it and the next pixel lie on the segment, i.e.
        # straddle uq, is checked after
        p = np.interp(s * self.span + (uq - self.umin), self.key, self.pos_f, left=-1.0, right=-1.0)
        a = p.astype(np.int64)
        np.clip(a, 0, n_px - 2, out=a)
        u0 = self.u[a]
        back = u0 > uq  # p rounded up onto the next pixel: the crossing is a hair before it
        if back.any():
            a[back] -= 1
            u0[back] = self.u[a[back]]
        ok = p >= 0
        ok &= self.seg[a] == s
        ok &= self.seg[a + 1] == s
        with np.errstate(divide="ignore", invalid="ignore"):  # off the segment: discarded
            t = (uq - u0) / (self.u[a + 1] - u0)
        ok &= t < 1.0  # uq at or past the band's last key
        return ok, a, t


# -- paper -----------------------------------------------------------------------------------
def _candidate_span(left, right, coarse_disp, todo, k_max):
    """First and last right x (int32, (H, W); lo > hi: none) of each left pixel's candidates.

    The matched block: the right run of the left pixel's column stripe found at its coarse
    match (or at its left run's centre minus the coarse disparity: the right run's centre),
    within ``k_max`` px of the pixel's own coarse match.
    """
    h, w = coarse_disp.shape
    lab_l = labels(left, use_rows=False)
    lab_r = labels(right, use_rows=False)
    runs_l, runs_r = _Runs(lab_l), _Runs(lab_r)
    centre_l = runs_l.paint(runs_l.centre(), np.nan)
    start_r = runs_r.paint(runs_r.x0, -1)
    end_r = runs_r.paint(runs_r.x0 + runs_r.length - 1, -1)
    d = np.nan_to_num(coarse_disp)
    rows = np.arange(h)[:, None]
    x_match = np.arange(w)[None, :] - d
    # the pixel's own coarse match, else the run centre's (the block's centre)
    xc = np.clip(np.rint(x_match), 0, w - 1).astype(np.intp)
    found = todo & (lab_r[rows, xc] == lab_l)
    xc2 = np.clip(np.rint(np.nan_to_num(centre_l) - d), 0, w - 1).astype(np.intp)
    use2 = todo & ~found & (lab_r[rows, xc2] == lab_l)
    xc[use2] = xc2[use2]
    found |= use2
    lo = np.maximum(start_r[rows, xc], np.ceil(x_match - k_max)).astype(np.int32)
    hi = np.minimum(end_r[rows, xc], np.floor(x_match + k_max)).astype(np.int32)
    lo[~found], hi[~found] = 1, 0
    return lo, hi


def _pack4(frames) -> list:
    """(F, H, W) frames as ceil(F / 4) (H, W, 4) images (zero frames pad the last)."""
    f = np.asarray(frames)
    if f.dtype not in (np.uint8, np.uint16):
        f = f.astype(np.float32)
    pad = -f.shape[0] % 4
    if pad:
        f = np.concatenate([f, np.zeros((pad,) + f.shape[1:], f.dtype)])
    return [cv2.merge(list(f[i:i + 4])) for i in range(0, f.shape[0], 4)]


def match_paper(left: dict, right: dict, coarse_disp, coarse_reason, min_disp=None,
                max_disp=None, half_window=None, rows_per_chunk: int = 64) -> tuple:
    """The paper's fine match: least SSD of the frame stacks, pixel by pixel in the block.

    For each left pixel the candidates are the right pixels of the matched block -- the
    run of the pixel's column stripe at its coarse match -- within ``half_window`` px of the
    coarse match; the winner has the smallest sum over the frames of squared intensity
    differences. Ties (a uniform stripe looks the same everywhere) go to the candidate
    nearest the coarse match.

    Vectorised over pixels, looped over the candidate's place in the block (about one
    stripe width of passes): each pass moves the right frames, four to an image, with one
    nearest-neighbour ``cv2.remap`` per four frames and sums the squared differences with
    ``cv2.accumulateSquare`` (exact: integer sums below 2**24 for uint8 frames).

    Parameters
    ----------
    left, right : dict
        Rectified decoded maps with ``frames`` (F, H, W) uint8/uint16/float.
    coarse_disp, coarse_reason : (H, W)
        From :func:`slscan.match.match_coarse`.
    min_disp, max_disp : float, optional
        Allowed disparity (px); default the coarse range widened by one stripe.
    half_window : int, optional
        Candidates ``coarse - k`` for ``|k| <= half_window``; default one stripe width
        (:func:`slscan.match.stripe_size`), which covers blocks up to twice the typical width.
    rows_per_chunk : int
        Rows processed at once (memory: about 40 x rows x W bytes).

    Returns
    -------
    disparity : (H, W) float32 integer px, cost : (H, W) float32 SSD (DN²),
    reason : (H, W) uint8
    """
    fl = np.asarray(left["frames"])
    fr = np.asarray(right["frames"])
    if fl.ndim != 3 or fl.shape != fr.shape:
        raise ValueError(f"frames must be (F, H, W) and equal for both cameras, got {fl.shape} "
                         f"and {fr.shape}")
    _, h, w = fl.shape
    bw, _ = stripe_size(left)
    k_max = int(math.ceil(bw)) if half_window is None else int(half_window)
    if min_disp is None or max_disp is None:
        finite = coarse_disp[np.isfinite(coarse_disp)]
        if finite.size == 0:
            raise ValueError("the coarse match found nothing: no disparity to refine")
        min_disp = float(finite.min()) - bw if min_disp is None else min_disp
        max_disp = float(finite.max()) + bw if max_disp is None else max_disp
    reason = np.asarray(coarse_reason, dtype=np.uint8).copy()
    todo = (reason == reasons.VALID) & np.isfinite(coarse_disp)
    lo, hi = _candidate_span(left, right, coarse_disp, todo, k_max)
    reason[todo & (lo > hi)] = reasons.NO_CODE     # the stripe is not beside the match
    todo &= lo <= hi
    target = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(coarse_disp)  # coarse match
    best = np.full((h, w), np.inf, dtype=np.float32)
    best_x = np.zeros((h, w), dtype=np.int32)
    # frames four to a pixel (4-channel images): one remap moves four frames
    packed_l, packed_r = _pack4(fl), _pack4(fr)
    exact = np.float32 if fl.dtype == np.uint8 else np.float64  # sums of squares stay exact
    for r0 in range(0, h, rows_per_chunk):
        r1 = min(h, r0 + rows_per_chunk)
        rs = slice(r0, r1)
        if not todo[rs].any():
            continue
        # nearest-neighbour lookup map (x, y) of the candidate right pixel, int16 pairs
        grid = np.empty((r1 - r0, w, 2), np.int16)
        grid[..., 1] = np.arange(r0, r1, dtype=np.int16)[:, None]
        n_cand = int((hi[rs] - lo[rs])[todo[rs]].max()) + 1
        for j in range(n_cand):
            xr = lo[rs] + j
            use = todo[rs] & (xr <= hi[rs])
            grid[..., 0] = np.where(use, xr, -1)      # -1: outside, the border's 0 DN
            acc = np.zeros((r1 - r0, w, 4), exact)
            for pl, pr in zip(packed_l, packed_r):
                moved = cv2.remap(pr, grid, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
                cv2.accumulateSquare(cv2.absdiff(pl[rs], moved), acc)
            ssd = acc.sum(axis=2, dtype=exact).astype(np.float32)
            # ties (a uniform stripe looks the same everywhere): the nearer to the coarse match
            nearer = np.abs(xr - target[rs]) < np.abs(best_x[rs] - target[rs])
            better = use & ((ssd < best[rs]) | ((ssd == best[rs]) & nearer))
            np.copyto(best[rs], ssd, where=better)
            np.copyto(best_x[rs], xr, where=better)
    best_d = np.arange(w, dtype=np.int32)[None, :] - best_x
    found = np.isfinite(best)
    reason[todo & ~found] = reasons.NO_CODE
    out_range = found & ((best_d < min_disp) | (best_d > max_disp))
    reason[out_range] = reasons.DISPARITY_RANGE
    keep = found & ~out_range
    disparity = np.where(keep, best_d, np.nan).astype(np.float32)
    cost = np.where(keep, best, np.nan).astype(np.float32)
    return disparity, cost, reason
