"""Fine matching kernels behind :func:`slscan.match.match_fine`.

Precise mode, per rectified row: the right row's continuous projector column ``u_R(x)`` is
cut into *segments*, runs of valid pixels where it rises steadily (a jump of more than
``max_step`` projector px between neighbours is a depth edge, not a surface). Within a segment
``u_R`` is monotonic, so the right position where it equals a left pixel's ``u_L`` is one
binary search and a linear interpolation between the two straddling pixels. All segments of
the image are laid end to end in one sorted key array (``segment * span + u``), so a single
``np.searchsorted`` serves every pixel of every row; the coarse disparity picks the segment
(the coarse block centre lies inside it). The same is done right to left, and a left pixel is
kept only when the right disparity at its match agrees (``lr_tol_px``), which rejects pixels
that only the left camera sees.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import reasons
from .match import labels, projector_stripe_px, stripe_size, valid_mask


# -- precise ---------------------------------------------------------------------------------
def match_precise(left: dict, right: dict, coarse_disp, coarse_reason, min_disp=None,
                  max_disp=None, lr_tol_px: float = 0.5, row_tol=None, max_step=None,
                  rows_per_band: int = 32, threads: int = 1) -> tuple:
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
        Largest ``|v_L - v_R|`` (projector px) between matched pixels. Default half a row
        stripe, measured from the maps; no row check without row codes.
    max_step : float, optional
        Largest change of ``u`` (projector px) between neighbouring pixels of one surface.
        Default half a column stripe, measured from the maps.
    rows_per_band : int
        Rows matched at once (rows are independent; bands keep the work in cache).
    threads : int
        Bands matched in parallel (numpy releases the GIL in the heavy operations).

    Returns
    -------
    disparity : (H, W) float32 px, cost : (H, W) float32 projector px, reason : (H, W) uint8
    """
    h, w = coarse_disp.shape
    bw, _ = stripe_size(left)
    if min_disp is None or max_disp is None:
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
    has_rows = bool((np.asarray(left["row_index"]) >= 0).any()
                    and (np.asarray(right["row_index"]) >= 0).any())
    if row_tol is None and has_rows:
        row_tol = 0.5 * projector_stripe_px(left["row_index"], left["row_coord"])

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
            max_step)

    starts = range(0, h, rows_per_band)
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(band, starts))
    else:
        for r0 in starts:
            band(r0)
    return disparity, cost, reason


def _precise_rows(left, right, coarse_disp, coarse_reason, sign, min_disp, max_disp, lr_tol_px,
                  row_tol, max_step):
    """:func:`match_precise` on a band of rows, its parameters settled."""
    h, w = coarse_disp.shape
    has_rows = row_tol is not None
    uL = sign * np.asarray(left["col_coord"], dtype=np.float64).ravel()
    uR = sign * np.asarray(right["col_coord"], dtype=np.float64).ravel()
    okL = valid_mask(left).ravel()
    okR = valid_mask(right).ravel()
    if not (okL.any() and okR.any()):
        return (np.full((h, w), np.nan, np.float32), np.full((h, w), np.nan, np.float32),
                np.where(coarse_reason == reasons.VALID, reasons.NO_CODE, coarse_reason))
    umin = min(uL[okL].min(), uR[okR].min())
    span = max(uL[okL].max(), uR[okR].max()) - umin + 1.0
    segL = _Segments(uL, okL, w, max_step, umin, span)
    segR = _Segments(uR, okR, w, max_step, umin, span)

    # left -> right, seeded by the coarse block centre
    reason = np.asarray(coarse_reason, dtype=np.uint8).ravel().copy()
    cd = coarse_disp.ravel()
    q = np.flatnonzero((reason == reasons.VALID) & np.isfinite(cd) & okL)
    x_q = q % w
    seed = q - x_q + np.clip(np.rint(x_q - cd[q]), 0, w - 1).astype(np.int64)
    xr, a, t = segR.lookup(uL[q], q, seed)

    # right -> left, for the consistency check: each right pixel is searched in the left
    # segment of the nearest left pixel that matched beside it
    seedR = _seeds_back(h, w, q[np.isfinite(xr)], a[np.isfinite(xr)])
    r = np.flatnonzero(okR & (seedR >= 0))
    xl_of_r, _, _ = segL.lookup(uR[r], r, seedR[r])
    dR = np.full(h * w, np.nan)
    dR[r] = xl_of_r - r % w  # disparity x_L - x_R of each right pixel

    found = np.isfinite(xr)
    reason[q[~found]] = reasons.NO_CODE
    q, xr, a, t, x_q = q[found], xr[found], a[found], t[found], x_q[found]
    d = x_q - xr
    b = a + 1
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
    return disparity.reshape(h, w), cost.reshape(h, w), reason.reshape(h, w)


def _seeds_back(h, w, q, a):
    """Per right pixel (flat, (h * w,) int64): a left pixel to seed its reverse search, -1 none.

    ``q`` left pixels matched between right pixels ``a`` and ``a + 1``; right pixels between
    those take the nearest one to their left on the row (else to their right).
    """
    seed = np.full(h * w, -1, dtype=np.int64)
    seed[a] = q
    seed[a + 1] = q
    seed = seed.reshape(h, w)
    x = np.arange(w)
    has = seed >= 0
    prev = np.maximum.accumulate(np.where(has, x, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(has, x, w)[:, ::-1], axis=1)[:, ::-1]
    src = np.where(prev >= 0, prev, np.where(nxt < w, nxt, -1))
    out = np.take_along_axis(seed, np.maximum(src, 0), axis=1)
    out[src < 0] = -1
    return out.ravel()


def _median_step(col_coord) -> float:
    """Median |change of u| between row neighbours (projector px per camera px)."""
    du = np.abs(np.diff(np.asarray(col_coord, dtype=np.float64)[::4], axis=1))
    du = du[np.isfinite(du)]
    return float(np.median(du)) if du.size else 0.0


def _u_direction(col_coord) -> float:
    """+1 when the projector column rises left to right along rectified rows, else -1."""
    du = np.diff(np.asarray(col_coord)[::4], axis=1)
    du = du[np.isfinite(du)]
    if du.size == 0:
        return 1.0
    return 1.0 if np.median(du) >= 0 else -1.0


class _Segments:
    """The monotonic segments of ``u`` along the rows of one camera, as one sorted key array."""

    def __init__(self, u, ok, w, max_step, umin, span):
        n = u.size
        cont = np.zeros(n, dtype=bool)
        du = u[1:] - u[:-1]
        cont[1:] = ok[1:] & ok[:-1] & (du > 0) & (du <= max_step)
        cont[::w] = False  # segments never wrap to the next row
        start = ok & ~cont
        seg = np.cumsum(start) - 1
        seg[~ok] = -1
        self.seg, self.u, self.w = seg, u, w
        self.pos = np.flatnonzero(ok)
        self.umin, self.span = umin, span
        self.key = seg[self.pos] * span + (u[self.pos] - umin)  # sorted: segment, then u

    def lookup(self, uq, q, seed):
        """Sub-pixel x where ``u`` equals ``uq`` on the segment at ``seed`` (or one beside it).

        Parameters
        ----------
        uq : (n,) float64
            Wanted ``u`` values; ``q`` their flat pixel indices (for the row); ``seed`` the
            flat index of a pixel of the segment to search.

        Returns
        -------
        x : (n,) float64 (NaN not found), a : (n,) int64 flat index of the pixel before the
        crossing, t : (n,) float64 fraction from ``a`` to ``a + 1``.
        """
        x = np.full(q.size, np.nan)
        a_out = np.zeros(q.size, dtype=np.int64)
        t_out = np.zeros(q.size)
        if self.key.size < 2 or q.size == 0:
            return x, a_out, t_out
        seg0 = self.seg[seed]
        pending = np.flatnonzero(seg0 >= 0)
        # a noisy dip can split one stripe's segment in two: try the neighbours too
        for delta in (0, -1, 1):
            if pending.size == 0:
                break
            s = seg0[pending] + delta
            j = np.searchsorted(self.key, s * self.span + (uq[pending] - self.umin), "right")
            inside = (j >= 1) & (j < self.key.size)  # below the first / past the last key
            np.clip(j, 1, self.key.size - 1, out=j)
            a, b = self.pos[j - 1], self.pos[j]
            ok = inside & (self.seg[a] == s) & (self.seg[b] == s)
            if delta:  # a neighbour segment may start on the next row
                ok &= a // self.w == q[pending] // self.w
            hit = pending[ok]
            a, b = a[ok], b[ok]
            t = (uq[hit] - self.u[a]) / (self.u[b] - self.u[a])
            x[hit] = a % self.w + t
            a_out[hit], t_out[hit] = a, t
            pending = pending[~ok]
        return x, a_out, t_out


# -- paper -----------------------------------------------------------------------------------
def match_paper(left: dict, right: dict, coarse_disp, coarse_reason, min_disp=None,
                max_disp=None, half_window=None, rows_per_chunk: int = 32) -> tuple:
    """The paper's fine match: least SSD of the frame stacks, pixel by pixel in the block.

    For each left pixel the candidates are the right pixels on the same row within
    ``half_window`` px of the coarse match that carry the same column stripe (the matched
    block); the winner has the smallest sum over the frames of squared intensity
    differences. Ties (a uniform stripe looks the same everywhere) go to the candidate
    nearest the coarse match.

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
        Rows processed at once (memory: about 3 x F x rows x W x 4 bytes).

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
    lab_l = labels(left, use_rows=False)
    lab_r = labels(right, use_rows=False)
    reason = np.asarray(coarse_reason, dtype=np.uint8).copy()
    todo = (reason == reasons.VALID) & np.isfinite(coarse_disp)
    centre = np.where(todo, np.rint(np.nan_to_num(coarse_disp)), 0).astype(np.int64)
    best = np.full((h, w), np.inf, dtype=np.float32)
    best_d = np.zeros((h, w), dtype=np.int64)
    xs = np.arange(w)
    offsets = sorted(range(-k_max, k_max + 1), key=abs)  # nearest first wins ties
    for r0 in range(0, h, rows_per_chunk):
        rs = slice(r0, min(h, r0 + rows_per_chunk))
        a = fl[:, rs].astype(np.float32)
        b = fr[:, rs].astype(np.float32)
        for k in offsets:
            d = centre[rs] + k
            xr = xs - d
            inside = (xr >= 0) & (xr < w)
            xr = np.clip(xr, 0, w - 1)
            same = todo[rs] & inside & (np.take_along_axis(lab_r[rs], xr, axis=1) == lab_l[rs])
            diff = a - np.take_along_axis(b, xr[None], axis=2)
            ssd = np.einsum("fij,fij->ij", diff, diff)
            better = same & (ssd < best[rs])
            best[rs][better] = ssd[better]
            best_d[rs][better] = d[better]
    found = np.isfinite(best)
    reason[todo & ~found] = reasons.NO_CODE
    out_range = found & ((best_d < min_disp) | (best_d > max_disp))
    reason[out_range] = reasons.DISPARITY_RANGE
    keep = found & ~out_range
    disparity = np.where(keep, best_d, np.nan).astype(np.float32)
    cost = np.where(keep, best, np.nan).astype(np.float32)
    return disparity, cost, reason
