"""Sub-pixel stripe boundaries and the continuous projector coordinate along image lines.

Private kernel of :mod:`slscan.decode`. It works on "lines": rows of the image for the
column code (u along x), columns for the row code (v along y, the caller passes transposed
arrays). Lines are independent, so any band of lines can be computed on its own (no halo).

Per line: find adjacent pixels whose stripes differ by one (or a few, see ``max_jump``);
locate the zero of each changing bit's signal between them; give every pixel of a stripe
bounded by two located crossings ``u = A + B x`` through them (one map per line and stripe: a
stripe seen twice in one line, at a fold or an occlusion, is ambiguous and gets none).

Stripes narrower than a camera pixel (1-px projector stripes seen at ~1 projector px per
camera px, or a surface seen obliquely) make neighbours differ by two stripes or more. The
boundaries in between are still there: between stripe ``m`` and ``m + 1`` only Gray bit
``transition_bits[m]`` changes, and it keeps its new value over the stripes beyond, so each
of the ``k`` bits that change between the two pixels crosses zero between them, at its own
boundary. Without this, both stripes beside such a jump lose a boundary and their
coordinate (on a real 1-px capture, bands of an oblique surface lost ~half their pixels).
"""

from __future__ import annotations

import numpy as np


def transition_bits(n_stripes: int) -> np.ndarray:
    """Gray-code bit that changes between stripe ``m`` and ``m + 1``, for each ``m``.

    ``gray(m) ^ gray(m + 1)`` has exactly one bit set: the lowest set bit of ``m + 1``.

    Returns
    -------
    bits : (max(n_stripes - 1, 1),) int64
    """
    m1 = np.arange(1, max(n_stripes, 2), dtype=np.int64)
    low = m1 & -m1                                  # lowest set bit of m + 1, as a power of two
    return np.frexp(low.astype(np.float64))[1].astype(np.int64) - 1


def line_coords(s: np.ndarray, edges: np.ndarray, trans_bit: np.ndarray, signal, *,
                extrapolate: bool = False, linearize: bool = True, amplitude=None,
                max_amplitude_change: float | None = 0.5, max_jump: int = 2):
    """Continuous projector coordinate of every pixel of a band of lines.

    Parameters
    ----------
    s : (L, N) int16
        Stripe index per pixel, -1 where the pixel is not valid. Lines along axis 0, the
        coded direction along axis 1.
    edges : (n_stripes + 1,) float64
        Projector coordinate of each stripe boundary (:func:`slscan.patterns.stripe_edges`).
    trans_bit : (n_stripes - 1,) int
        :func:`transition_bits` of the axis.
    signal : callable ``(line, pos, bit) -> float32``
        The pixel's normalised pattern-minus-inverse signal of Gray bit ``bit`` (positive
        where the bit reads 1, about +-1 on plateaus), for 1-D index arrays.
    amplitude : callable ``(line, pos) -> float``, optional
        The pixel's white - black (DN), to reject crossings where it changes by more than
        ``max_amplitude_change`` (relative) over the four pixels around the crossing.
    max_amplitude_change : float or None
        See ``amplitude``; None keeps every crossing.
    linearize : bool
        Interpolate atanh of the signal rather than the signal itself: a blurred step is
        close to an erf (~ tanh), and atanh makes it nearly straight between the two pixels.
    max_jump : int
        Largest stripe difference between neighbours whose boundaries are located (1: only
        adjacent stripes; 2 also locates both boundaries of a stripe that falls between two
        pixels).
    extrapolate : bool
        Give pixels of a stripe with only one located boundary a coordinate from that
        boundary and the slope (projector px per camera px) of the adjacent stripe, clipped
        to the pixel's own stripe. Otherwise they get NaN.

    Returns
    -------
    coord : (L, N) float32
        Projector px, NaN where the pixel is invalid or its stripe's boundaries were not
        located.
    counts : dict
        ``crossings`` located, ``crossings_rejected`` (amplitude test), ``interpolated`` and
        ``extrapolated`` pixel counts.
    """
    n_lines, n = s.shape
    coord = np.full_like(s, np.nan, dtype=np.float32)   # full_like: keeps a transposed layout
    if int(max_jump) < 1:
        raise ValueError(f"max_jump must be at least 1, got {max_jump}")
    a, b = s[:, :-1], s[:, 1:]
    # int16 wrap-around cannot fake a small step: stripes are < 32767 and invalid is -1
    step = np.abs(np.subtract(b, a, dtype=np.int32))
    gap = (step >= 1) & (step <= int(max_jump)) & (np.minimum(a, b) >= 0)
    li, pi = np.nonzero(gap)                         # sorted by line, then position
    k_count = li.size
    counts = {"crossings": int(k_count), "crossings_rejected": 0, "interpolated": 0,
              "extrapolated": 0}
    if k_count == 0:
        return coord, counts
    if amplitude is not None and max_amplitude_change is not None:
        # white - black must be nearly constant around the crossing: where a shadow or depth
        # edge is blurred across it, (P - I) / (W - B) is no longer the blurred stripe and
        # its zero moves
        lo_p, hi_p = np.maximum(pi - 1, 0), np.minimum(pi + 2, n - 1)
        amps = np.stack([amplitude(li, q) for q in (lo_p, pi, pi + 1, hi_p)]).astype(np.float32)
        steady = amps.min(axis=0) >= (1.0 - max_amplitude_change) * amps.max(axis=0)
        li, pi = li[steady], pi[steady]
        k_count = li.size
        counts["crossings"] = int(k_count)
        counts["crossings_rejected"] = int(np.count_nonzero(~steady))
        if k_count == 0:
            return coord, counts
    li, pi, sl, sr, first = _boundaries(li, pi, a[li, pi].astype(np.int32),
                                        b[li, pi].astype(np.int32))
    k_count = li.size
    counts["crossings"] = int(k_count)
    lo = np.minimum(sl, sr)
    bit = trans_bit[lo]
    f0 = signal(li, pi, bit).astype(np.float64)
    f1 = signal(li, pi + 1, bit).astype(np.float64)
    # f0 and f1 have opposite signs by construction (bit ``bit`` is the only one that differs
    # between stripes lo and lo + 1, and it keeps its value over the stripes beyond): the zero
    # crossing of the linear interpolant.
    if linearize:
        # A blurred step is close to an erf (~ tanh); atanh makes it close to a straight
        # line, so that the linear interpolation's bias towards the midpoint of the two
        # pixels drops (by ~3.5x for blur sigma 0.5-3 px).
        f0 = np.arctanh(np.clip(f0, -0.999, 0.999))
        f1 = np.arctanh(np.clip(f1, -0.999, 0.999))
    frac = np.clip(f0 / np.where(f0 == f1, -1.0, f0 - f1), 0.0, 1.0)
    if k_count and not first.all():
        # the boundaries between one pair of pixels lie in the order of the stripes: noise may
        # swap the located ones, so give them their positions in order
        pair = np.cumsum(first) - 1
        frac = frac[np.lexsort((frac, pair))]
    xc = pi + frac
    ec = lo + 1                                      # edge index: boundary of stripes lo, lo+1
    uc = edges[ec]

    # Segment k -> k+1 along a line bounds one stripe when both crossings face it and are
    # its two different edges; then u is linear in x between them.
    same_next = np.zeros(k_count, bool)
    same_next[:-1] = li[1:] == li[:-1]
    nxt = np.minimum(np.arange(k_count) + 1, k_count - 1)
    seg_ok = same_next & (sr == sl[nxt]) & (ec != ec[nxt]) & (xc[nxt] > xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(seg_ok, (uc[nxt] - uc) / (xc[nxt] - xc), np.nan)
    prev_ok = np.zeros(k_count, bool)              # segment k-1 -> k is a whole stripe
    prev_ok[1:] = seg_ok[:-1]
    prev_slope = np.concatenate([[np.nan], slope[:-1]])

    # One linear map u = A + B x per (line, stripe): from the stripe's two crossings, or
    # (extrapolate) from its one located crossing and the slope of the stripe beyond it.
    # The same stripe twice in a line (fold, occlusion) is ambiguous: no map.
    width = edges.size                             # table columns: stripe s at s + 1, 0 = none
    interp_key = li[seg_ok] * width + sr[seg_ok] + 1
    cands = [(interp_key, uc[seg_ok] - xc[seg_ok] * slope[seg_ok], slope[seg_ok])]
    if extrapolate:
        right = ~seg_ok & prev_ok                  # stripe right of crossing k, slope of k-1 -> k
        left = ~prev_ok & seg_ok                   # stripe left of crossing k, slope of k -> k+1
        cands.append((li[right] * width + sr[right] + 1,
                      uc[right] - xc[right] * prev_slope[right], prev_slope[right]))
        cands.append((li[left] * width + sl[left] + 1,
                      uc[left] - xc[left] * slope[left], slope[left]))
    size = n_lines * width
    n_interp = np.bincount(interp_key, minlength=size)
    tab_a = np.full(size, np.nan, np.float32)
    tab_b = np.zeros(size, np.float32)
    # the u range a map may give: its stripe (+- float slack), or for an extrapolated map up
    # to one stripe beyond, to reach the stripe's far end (clipped back to the stripe below)
    tab_lo = np.full(size, np.nan, np.float32)
    tab_hi = np.full(size, np.nan, np.float32)
    stripe_lo, stripe_hi = edges[:-1], edges[1:]

    def put(key, a_, b_, beyond):
        st = key % width - 1
        tab_a[key], tab_b[key] = a_, b_
        slack = _ROUNDING + beyond * (stripe_hi[st] - stripe_lo[st])
        tab_lo[key], tab_hi[key] = stripe_lo[st] - slack, stripe_hi[st] + slack

    ok = n_interp[interp_key] == 1
    put(interp_key[ok], cands[0][1][ok], cands[0][2][ok], 0.0)
    extrap_key = np.zeros(0, np.int64)
    if extrapolate:
        ekey = np.concatenate([c[0] for c in cands[1:]])
        n_ext = np.bincount(ekey, minlength=size)
        ok = (n_ext[ekey] == 1) & (n_interp[ekey] == 0)
        extrap_key = ekey[ok]
        put(extrap_key, np.concatenate([c[1] for c in cands[1:]])[ok],
            np.concatenate([c[2] for c in cands[1:]])[ok], 1.0)

    idx = np.add(s, (np.arange(n_lines, dtype=np.int32) * width + 1)[:, None], dtype=np.int32)
    x = np.arange(n, dtype=np.float32)
    u = np.take(tab_a, idx) + x * np.take(tab_b, idx)
    inside = (u >= np.take(tab_lo, idx)) & (u <= np.take(tab_hi, idx))   # NaN: outside
    np.copyto(coord, u, where=inside)
    n_done = int(np.count_nonzero(inside))
    n_ext_px = 0
    if extrap_key.size:
        is_ext = np.zeros(size, bool)
        is_ext[extrap_key] = True
        ext = inside & np.take(is_ext, idx)
        st = s[ext]
        coord[ext] = np.clip(coord[ext], stripe_lo[st], stripe_hi[st])
        n_ext_px = int(np.count_nonzero(ext))
    counts.update(interpolated=n_done - n_ext_px, extrapolated=n_ext_px)
    return coord, counts


def _boundaries(li, pi, sa, sb):
    """One entry per stripe boundary between neighbours (li, pi) and (li, pi + 1).

    Stripes ``sa`` at ``pi`` and ``sb`` at ``pi + 1`` (``1 <= |sb - sa|``) have ``|sb - sa|``
    boundaries between them, listed in the order met along the line.

    Returns
    -------
    li, pi : (n,) int64
        The pair of every boundary.
    sl, sr : (n,) int32
        The stripes on its two sides (``|sl - sr| == 1``).
    first : (n,) bool
        The first boundary of its pair.
    """
    k = np.abs(sb - sa)
    if (k == 1).all():
        return li, pi, sa, sb, np.ones(li.size, bool)
    pair = np.repeat(np.arange(li.size), k)
    starts = np.cumsum(k) - k
    j = np.arange(pair.size) - starts[pair]        # 0, 1, ... within a pair
    rising = sb[pair] > sa[pair]
    sl = np.where(rising, sa[pair] + j, sa[pair] - j).astype(np.int32)
    sr = np.where(rising, sl + 1, sl - 1).astype(np.int32)
    return li[pair], pi[pair], sl, sr, j == 0


_ROUNDING = 1e-3   # projector px: float32 slack at a stripe's own boundaries
