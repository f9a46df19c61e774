"""Sub-pixel stripe boundaries and the continuous projector coordinate along image lines.

Private kernel of :mod:`slscan.decode`. It works on "lines": rows of the image for the
column code (u along x), columns for the row code (v along y, the caller passes transposed
arrays). Lines are independent, so any band of lines can be computed on its own (no halo).

Per line: find adjacent pixels whose stripes differ by one (or a few, see ``max_jump``);
locate the zero of each changing bit's signal between them; give every pixel of a stripe
bounded by two located crossings ``u = A + B x`` through them (one map per line and stripe: a
stripe seen twice in one line, at a fold or an occlusion, is ambiguous and gets none). A
stripe with one located crossing (cut by a silhouette, a shadow, a mixed pixel) gets, over
its own run of pixels and within about the width of the whole stripe next to it, the
parabola through that crossing and the two beyond (``extrapolate``).
A crossing whose signal is NaN (the caller's: e.g. clipped) is not located.

Stripes narrower than a camera pixel (1-px projector stripes seen at ~1 projector px per
camera px, or a surface seen obliquely) make neighbours differ by two stripes or more. The
boundaries in between are still there: between stripe ``m`` and ``m + 1`` only Gray bit
``transition_bits[m]`` changes, and it keeps its new value over the stripes beyond, so each
of the ``k`` bits that change between the two pixels crosses zero between them, at its own
boundary. Without this, both stripes beside such a jump lose a boundary and their
coordinate (on a real 1-px capture, bands of an oblique surface lost ~half their pixels).
"""

from __future__ import annotations

import cv2
import numpy as np

from . import spans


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
                signal_noise=None, plateau_sigmas: float = 3.0,
                max_amplitude_change: float | None = 0.5, max_jump: int = 2,
                max_extrapolation_px: float | None = 2.0, max_extrapolation_curvature: float = 0.1,
                max_extrapolation_reach: float | None = None,
                min_extrapolation_stripe_px: float = 0.0, max_bend: float = 0.0):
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
        With ``signal_noise``, a step sharper than a pixel (one of the two pixels already
        on its plateau) is instead placed from the other pixel's area coverage
        (:func:`_sharp_steps`), and a wide one is fitted to the pixels beside the two as
        well (:func:`_wide_steps`).
    signal_noise : callable ``(line, pos) -> float32``, optional
        Noise sigma of ``signal`` at the pixels: tells a plateau from a slope, and a
        stripe's bend from what the crossings' noise alone would make (``max_bend``).
    plateau_sigmas : float
        A pixel is on its plateau where the next pixel out reads no more than it by this
        many sigmas of the pair's difference.
    max_jump : int
        Largest stripe difference between neighbours whose boundaries are located (1: only
        adjacent stripes; 2 also locates both boundaries of a stripe that falls between two
        pixels).
    extrapolate : bool
        Give pixels of a stripe with only one located boundary (cut by a silhouette, a
        shadow or a rejected crossing) a coordinate from the parabola through that boundary
        and the two beyond it, over the stripe's own run of pixels, within
        ``max_extrapolation_px`` camera px of the boundary and ``max_extrapolation_reach``
        widths of the whole stripe beyond it, where the parabola's curvature term is at most
        ``max_extrapolation_curvature`` projector px, and where both whole stripes are at
        least ``min_extrapolation_stripe_px`` wide (see :func:`_extrapolate`). Otherwise
        they get NaN.
    max_extrapolation_px : float or None
        See ``extrapolate``; None: no cap in camera px (``max_extrapolation_reach`` bounds).
    max_extrapolation_curvature : float
        See ``extrapolate``.
    max_extrapolation_reach : float or None
        Also extrapolate no farther from the crossing than this many times the camera-px
        width of the whole stripe just beyond it (the stripe's own width is unknown, its
        neighbour's is measured: where stripes narrow fast, towards a silhouette, the reach
        shrinks with them). None: no such limit.
    min_extrapolation_stripe_px : float
        Extrapolate only where both whole stripes beyond the crossing are at least this many
        camera px wide: narrower, their crossings lie too close together to fix the slope and
        the bend, and the whole cut stripe lies within the blur of the pixel that cuts it.
    max_bend : float
        Between a stripe's two crossings, follow the bend of ``u(x)`` up to this many
        projector px (the largest difference from the straight line, at the stripe's
        middle); 0: straight lines. The bend is the parabola's through the stripe's crossings
        and the next one beyond, on the side where it bends less (:func:`_stripe_bends`).

    Returns
    -------
    coord : (L, N) float32
        Projector px, NaN where the pixel is invalid or its stripe's boundaries were not
        located.
    counts : dict
        ``crossings`` located, ``crossings_rejected`` (amplitude test), ``interpolated`` and
        ``extrapolated`` pixel counts, ``unmixed`` crossings (both pixels' signals at least
        :data:`UNMIXED_LEVEL`) and ``phase_hist``, the crossings' :func:`phase_histogram`.
    """
    coord = np.full_like(s, np.nan, dtype=np.float32)   # full_like: keeps a transposed layout
    if int(max_jump) < 1:
        raise ValueError(f"max_jump must be at least 1, got {max_jump}")
    # Only the span of positions where some line has a valid pixel is worked on (on a part
    # before a dark background, ~40 % of a band): every step reads at most 2 pixels beyond a
    # crossing's pair, so a margin of invalid pixels gives the same result as the whole lines.
    span = spans.column_span((s >= 0).any(axis=0), _SPAN_MARGIN)
    if span is None:
        return coord, _no_counts()
    c0, c1 = span
    at = (lambda f: None if f is None else (lambda li, pi, *a: f(li, pi + c0, *a)))
    part, counts = _span_coords(
        np.ascontiguousarray(s[:, c0:c1]), c0, edges, trans_bit, at(signal),
        extrapolate=extrapolate, linearize=linearize, amplitude=at(amplitude),
        signal_noise=at(signal_noise), plateau_sigmas=plateau_sigmas,
        max_amplitude_change=max_amplitude_change, max_jump=int(max_jump),
        max_extrapolation_px=max_extrapolation_px,
        max_extrapolation_curvature=max_extrapolation_curvature,
        max_extrapolation_reach=max_extrapolation_reach,
        min_extrapolation_stripe_px=min_extrapolation_stripe_px, max_bend=max_bend)
    coord[:, c0:c1] = part
    return coord, counts


_SPAN_MARGIN = 3   # pixels: a crossing's tests read pi - 1 .. pi + 2

PHASE_BINS = 50    # bins of a crossing's position between its two pixels (0.02 px each)


# A boundary between two pixels whose signals (1 on a plateau) both read at least this has
# no mixed pixel: neither is graded by where the boundary cuts it. Where a camera integrates
# over its pixels, one of the two is mixed, reading 2 d for a boundary d px from its centre:
# so ~20 % of boundaries pass at the sharpest, fewer where the edge is blurred (both pixels
# on its slope); an image rendered with one ray a pixel passes all.
UNMIXED_LEVEL = 0.8


def _no_counts() -> dict:
    return {"crossings": 0, "crossings_rejected": 0, "interpolated": 0, "extrapolated": 0,
            "unmixed": 0, "phase_hist": np.zeros(PHASE_BINS, np.int64)}


def phase_histogram(frac: np.ndarray) -> np.ndarray:
    """Counts of the crossings' positions between their two pixels, 0..1 in
    :data:`PHASE_BINS` bins (1 in the last; NaN, a crossing not located, in none), for
    :func:`boundary_locking`.

    Returns
    -------
    hist : (PHASE_BINS,) int64
    """
    frac = np.asarray(frac, np.float64)
    b = np.clip(frac[np.isfinite(frac)] * PHASE_BINS, 0, PHASE_BINS - 1).astype(np.intp)
    return np.bincount(b, minlength=PHASE_BINS).astype(np.int64)


def boundary_locking(hist: np.ndarray) -> float:
    """RMS (camera px) by which located boundaries lock to the pixel grid, from their
    :func:`phase_histogram`.

    Over many boundaries of a real scene, where a boundary falls between two pixels is
    evenly spread (its sub-pixel phase has nothing to do with the pixel grid), so the
    located positions should be too. Where they bunch (peak locking, as particle image
    velocimetry calls it), each is off by at least about the difference between its
    position and where the evenly spread ones of its rank lie (the histogram's cumulative
    share), and a bunch of share ``m`` at one position holds boundaries spread over ``m``
    px: ``m / sqrt(12)`` px RMS about it. (This is the distance between the positions'
    spread and an even one; it is the error itself where the located position grows with
    the true one, and less than it where noise shuffles them.) An image with no mixed
    pixel at a boundary (rendered with one ray a pixel and a sharp projector) puts every
    boundary midway between its pixels: 1 / sqrt(12) = 0.29 px. Evenly spread positions
    give ~0.006 px from the bins (their width / sqrt(12)) and 1 / sqrt(6 n) from the
    chance of n boundaries, more where neighbouring lines repeat each other's phases.

    Returns
    -------
    rms : float
        Camera px; NaN without crossings.
    """
    h = np.asarray(hist, np.float64)
    if h.sum() <= 0:
        return float("nan")
    m = h / h.sum()
    even = (np.arange(m.size) + 0.5) / m.size     # where evenly spread positions lie
    rank = np.cumsum(m) - 0.5 * m                 # the bin's cumulative share at its middle
    return float(np.sqrt(np.sum(m * (m ** 2 / 12.0 + (rank - even) ** 2))))


def _span_coords(s, offset: int, edges, trans_bit, signal, *, extrapolate, linearize,
                 amplitude, signal_noise, plateau_sigmas, max_amplitude_change, max_jump,
                 max_extrapolation_px, max_extrapolation_curvature, max_extrapolation_reach,
                 min_extrapolation_stripe_px, max_bend):
    """:func:`line_coords` on positions ``offset`` .. ``offset + N - 1`` of the lines, ``s``
    (L, N) holding them; the callables take positions within ``s``. Geometry (crossings,
    maps) is in the lines' own positions, so the result does not depend on ``offset``."""
    n_lines, n = s.shape
    coord = np.full(s.shape, np.nan, np.float32)
    li, pi = _steps(s, max_jump)                     # sorted by line, then position
    k_count = li.size
    counts = {**_no_counts(), "crossings": int(k_count)}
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
    li, pi, sl, sr, first = _boundaries(li, pi, _gather(s, li, pi).astype(np.int32),
                                        _gather(s, li, pi + 1).astype(np.int32))
    k_count = li.size
    counts["crossings"] = int(k_count)
    lo = np.minimum(sl, sr)
    bit = trans_bit[lo]
    f0 = signal(li, pi, bit).astype(np.float64)
    f1 = signal(li, pi + 1, bit).astype(np.float64)
    a0, a1 = np.abs(f0), np.abs(f1)
    # (a NaN signal, a crossing not located, is not counted)
    counts["unmixed"] = int(np.count_nonzero(np.minimum(a0, a1) >= UNMIXED_LEVEL))
    # f0 and f1 have opposite signs by construction (bit ``bit`` is the only one that differs
    # between stripes lo and lo + 1, and it keeps its value over the stripes beyond): the zero
    # crossing of the linear interpolant.
    sharp = x_noise = pair_noise = None
    if signal_noise is not None and (linearize or max_bend > 0 or extrapolate):
        pair_noise = signal_noise(li, pi).astype(np.float64)
    if pair_noise is not None and (max_bend > 0 or extrapolate):
        # the crossing's own noise (camera px): the signal's, over its step between the pixels
        x_noise = pair_noise / np.maximum(np.abs(f0 - f1), 1e-6)
    if linearize and signal_noise is not None:
        single = first & np.append(first[1:], True)     # the only boundary of its pair
        sharp, frac_sharp = _sharp_steps(s, li, pi, bit, a0, a1, np.where(single, sl, -1), sr,
                                         signal, pair_noise, plateau_sigmas)
        # A blurred step is close to an erf (~ tanh); atanh makes it close to a straight
        # line, so that the linear interpolation's bias towards the midpoint of the two
        # pixels drops (by ~3.5x for blur sigma 0.5-3 px). A step wide enough to reach the
        # pixels beside the pair is fitted to them too (below).
        f0 = np.arctanh(np.clip(f0, -0.999, 0.999))
        f1 = np.arctanh(np.clip(f1, -0.999, 0.999))
    frac = np.clip(f0 / np.where(f0 == f1, -1.0, f0 - f1), 0.0, 1.0)
    if sharp is not None:
        # x_noise stays the pair's: a wide step's fitted crossing is less noisy, so the
        # bend, depth-edge and extrapolation tests that read it err on the cautious side
        wide = _wide_steps(s, li, pi, bit, f0, f1, frac, single, sl, sr, signal)
        frac = np.where(np.isnan(wide), frac, wide)
        frac[sharp] = frac_sharp[sharp]
    if k_count and not first.all():
        # the boundaries between one pair of pixels lie in the order of the stripes: noise may
        # swap the located ones, so give them their positions in order
        pair = np.cumsum(first) - 1
        order = np.lexsort((frac, pair))
        frac = frac[order]
        if x_noise is not None:
            x_noise = x_noise[order]
    counts["phase_hist"] = phase_histogram(frac)
    xc = (pi + offset) + frac
    ec = lo + 1                                      # edge index: boundary of stripes lo, lo+1
    uc = edges[ec]

    # Segment k -> k+1 along a line bounds one stripe when both crossings face it and are
    # its two different edges; then u is linear in x between them.
    same_next = np.zeros(k_count, bool)
    same_next[:-1] = li[1:] == li[:-1]
    nxt = np.minimum(np.arange(k_count) + 1, k_count - 1)
    seg_ok = same_next & (sr == sl[nxt]) & (ec != ec[nxt]) & (xc[nxt] > xc)
    seg_ok &= ~_spans_a_depth_edge(seg_ok, xc, uc, min_extrapolation_stripe_px, x_noise)
    seg_ok &= ~_broken_runs(s, li, pi, seg_ok, nxt)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(seg_ok, (uc[nxt] - uc) / (xc[nxt] - xc), np.nan)

    # One linear map u = A + B x per (line, stripe), from the stripe's two crossings. The
    # same stripe twice in a line (fold, occlusion) is ambiguous: no map.
    width = edges.size                             # table columns: stripe s at s + 1, 0 = none
    size = n_lines * width
    interp_key = li[seg_ok] * width + sr[seg_ok] + 1
    n_interp = np.bincount(interp_key, minlength=size)
    ok = n_interp[interp_key] == 1
    key = interp_key[ok]
    tab_a = np.full(size, np.nan, np.float32)
    tab_b = np.zeros(size, np.float32)
    tab_a[key] = (uc[seg_ok] - xc[seg_ok] * slope[seg_ok])[ok]
    tab_b[key] = slope[seg_ok][ok]
    bend = None
    if max_bend > 0:
        c = _stripe_bends(li, xc, uc, seg_ok, slope, float(max_bend), x_noise)[seg_ok][ok]
        if c.any():
            # u = A + B x + c (x - x0)(x - x1) = (A - c h**2) + B x + c (x - m)**2, m the
            # stripe's middle and h its half width: two more lookups a pixel, not three
            x0, x1 = xc[seg_ok][ok], xc[nxt][seg_ok][ok]
            mid, half = 0.5 * (x0 + x1), 0.5 * (x1 - x0)
            tab_a[key] -= c * half ** 2
            bend = (np.zeros(size, np.float32), np.zeros(size, np.float32))
            bend[0][key], bend[1][key] = c, mid
    # the u range a map may give: its stripe, +- float slack
    stripe_lo, stripe_hi = edges[:-1], edges[1:]
    tab_lo = np.full(size, np.nan, np.float32)
    tab_hi = np.full(size, np.nan, np.float32)
    st = key % width - 1
    tab_lo[key], tab_hi[key] = stripe_lo[st] - _ROUNDING, stripe_hi[st] + _ROUNDING

    # intp indices: np.take converts any other index dtype to it on every call
    idx = np.add(s, (np.arange(n_lines, dtype=np.intp) * width + 1)[:, None], dtype=np.intp)
    x = np.arange(offset, offset + n, dtype=np.float32)
    u = np.take(tab_a, idx) + x * np.take(tab_b, idx)
    if bend is not None:
        dx = x - np.take(bend[1], idx)
        u += np.take(bend[0], idx) * dx * dx
    inside = (u >= np.take(tab_lo, idx)) & (u <= np.take(tab_hi, idx))   # NaN: outside
    np.copyto(coord, u, where=inside)
    counts["interpolated"] = int(np.count_nonzero(inside))
    if extrapolate:
        counts["extrapolated"] = _extrapolate(coord, s, idx, n_interp, edges, li, xc, uc, sl, sr,
                                              seg_ok, width, max_extrapolation_px,
                                              max_extrapolation_curvature,
                                              max_extrapolation_reach,
                                              min_extrapolation_stripe_px, x_noise, offset)
    return coord, counts


# A step whose atanh slope between its two pixels is below this (per px) spans more than
# ~3.7 px from 10 to 90 % (tanh: 2 atanh(0.8) / slope): the pixels beyond the pair lie on
# its slope too, and the crossing is fitted to four (see :func:`_wide_steps`). Steeper,
# they lie on the plateaus, where atanh carries no position and only noise.
WIDE_STEP_SLOPE = 0.6


def _wide_steps(s, li, pi, bit, g0, g1, x_pair, single, sl, sr, signal) -> np.ndarray:
    """Position (0..1 from pixel ``pi``) of the crossings of wide steps, from four pixels.

    ``g0``, ``g1`` are atanh of the pair's signals, ``x_pair`` the zeros of the lines
    through them (the two-pixel positions).

    Two pixels fix a straight line on atanh of the signal exactly, and pass all their noise
    on; on a step wider than :data:`WIDE_STEP_SLOPE` implies (a defocused projector, a
    camera that resolves projector pixels into several of its own), the pixels ``pi - 1``
    and ``pi + 2`` beside the pair lie on the same slope and add to it. They are used where
    they carry the pair's stripes (``sl``, ``sr``; ``single``: the pair's only boundary).
    Weighted least squares on atanh, each pixel weighed by ``(1 - t**2)**2`` for ``t`` the
    two-pixel step's value there (atanh stretches a pixel's noise by ``1 / (1 - t**2)``):
    the outer pixels' weights come from the two-pixel step, not from their own noisy
    samples, so that a noisy plateau pixel is not taken for a slope. Up to four pixels (three
    at a line's end or where a neighbour carries another stripe), not more: farther out, the
    finest bits' signal turns towards the next boundary (on a blurred simulated view, six
    moved the row code's mean error from +0.003 to +0.012 projector px).

    Returns
    -------
    frac : (k,) float64
        NaN where the step is not wide, the pair holds more than this boundary, no pixel
        beside the pair qualifies, or the fit is not finite or turns the slope's sign (the
        caller keeps its two-pixel position).
    """
    frac = np.full(li.size, np.nan)
    slope = g1 - g0
    k = np.flatnonzero(single & (np.abs(slope) < WIDE_STEP_SLOPE))
    if k.size == 0:
        return frac
    n = s.shape[1]
    li, pi, bit, slope, x_pair = li[k], pi[k], bit[k], slope[k], x_pair[k]
    samples = [(0.0, g0[k], True), (1.0, g1[k], True)]
    beside = np.zeros(k.size, bool)
    for x, q, stripe in ((-1.0, pi - 1, sl[k]), (2.0, pi + 2, sr[k])):
        inside = (q >= 0) & (q <= n - 1)
        q = np.clip(q, 0, n - 1)
        on = np.flatnonzero(inside & (_gather(s, li, q) == stripe))
        f = np.full(k.size, np.nan)
        f[on] = signal(li[on], q[on], bit[on])
        use = np.isfinite(f)
        beside |= use
        samples.append((x, np.arctanh(np.clip(np.where(use, f, 0.0), -0.999, 0.999)), use))
    sw = swx = swg = swxx = swxg = 0.0
    for x, g, use in samples:
        t = np.tanh(slope * (x - x_pair))
        w = np.where(use, (1.0 - t * t) ** 2, 0.0)
        sw, swx, swg = sw + w, swx + w * x, swg + w * g
        swxx, swxg = swxx + w * x * x, swxg + w * x * g
    with np.errstate(divide="ignore", invalid="ignore"):
        b = (sw * swxg - swx * swg) / (sw * swxx - swx * swx)
        x_fit = (b * swx - swg) / (b * sw)                 # the zero of g = a + b x
    ok = beside & np.isfinite(x_fit) & (np.sign(b) == np.sign(slope))
    frac[k[ok]] = np.clip(x_fit[ok], 0.0, 1.0)
    return frac


def _broken_runs(s, li, pi, seg_ok, nxt) -> np.ndarray:
    """Stripes (by first crossing) whose run between their two crossings has a pixel without
    an index in it (a mixed pixel at a shading edge, a rejected one): the run may span two
    faces or two surfaces, and the line between its crossings belongs to neither."""
    bad = np.cumsum(s < 0, axis=1, dtype=np.int32)   # invalid pixels up to and including x
    # the stripe's pixels run from pi[k] + 1 to pi[k + 1], both valid: count pi[k] + 2 .. pi[k + 1]
    lo, hi = pi + 1, pi[nxt]
    inside = np.where(seg_ok, bad[li, hi] - bad[li, np.minimum(lo, hi)], 0)
    return inside > 0


def _spans_a_depth_edge(seg_ok, xc, uc, min_width: float, x_noise=None) -> np.ndarray:
    """Stripes (by first crossing) whose run is narrower than both whole stripes beside it,
    for their projector width.

    A depth edge inside a stripe hides part of it: the camera sees the near surface's
    crossing on one side and the far surface's on the other, and the line between them
    belongs to neither (on the simulated bracket these runs held nearly every coordinate off
    by more than 0.5 projector px). What a stripe's run shows is its camera px per projector
    px (its width over its stripe's projector width: a projector draws stripes a whole number
    of its pixels wide, so neighbours' widths alternate where its stripes are not). That
    changes gradually over a surface, and at a fold between two faces the stripe across it
    lies between the two faces' values. A run under ``_HIDDEN_SHARE`` of both neighbours'
    (each at least ``min_width`` camera px wide, and the camera px it lacks beyond 2 sigmas
    of the crossings' noise) has lost part of itself. With wide stripes a step may hide only
    a tenth of one (the simulated bracket with 5-bit codes, ~20 camera px a stripe: its runs
    over a step held 0.8-0.9 of their neighbours' widths); on the simulated vessel, at
    1280 x 960 and with 5-bit codes, no run falls under 0.9 of both neighbours'.
    """
    k, prev, nxt, nxt2 = _around(xc.size)
    w = np.where(seg_ok, xc[nxt] - xc, np.nan)                  # NaN: no whole stripe
    du = np.abs(uc[nxt] - uc)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = w / du                                            # camera px per projector px

    def beside(a):                          # the smaller of both neighbours'; NaN unless both are whole
        return np.minimum(np.where(k > 0, a[prev], np.nan), np.where(k < xc.size - 1, a[nxt], np.nan))
    rho_beside = beside(rho)
    with np.errstate(invalid="ignore"):
        short = (rho < _HIDDEN_SHARE * rho_beside) & (beside(w) >= max(min_width, 1.0))
        if x_noise is not None:
            noise = np.hypot(x_noise, x_noise[nxt]) + np.hypot(x_noise[prev], x_noise[nxt2])
            short &= (rho_beside - rho) * du > _BEND_SIGMAS * noise    # the camera px it lacks
    return short


_HIDDEN_SHARE = 0.9  # see _spans_a_depth_edge
_BEND_SIGMAS = 2.0   # a stripe's bend is followed where it exceeds this many of its noise sigmas


def _around(k_count: int) -> tuple:
    """Crossing indices ``k`` and their neighbours ``k - 1``, ``k + 1``, ``k + 2``, clipped to
    the crossings (callers test that a neighbour lies on the same line)."""
    k = np.arange(k_count)
    return k, np.maximum(k - 1, 0), np.minimum(k + 1, k_count - 1), np.minimum(k + 2, k_count - 1)


def _curvature(xc, uc, a, b, c) -> np.ndarray:
    """Second divided difference of ``u`` over crossings ``a``, ``b``, ``c``: the ``c`` of the
    parabola ``u = linear + c (x - x_a)(x - x_b)`` through them (projector px / camera px^2)."""
    d_ab = (uc[b] - uc[a]) / (xc[b] - xc[a])
    return ((uc[c] - uc[b]) / (xc[c] - xc[b]) - d_ab) / (xc[c] - xc[a])


def _stripe_bends(li, xc, uc, seg_ok, slope, max_bend: float, x_noise=None,
                  n_sigma: float = _BEND_SIGMAS) -> np.ndarray:
    """Curvature ``c`` (projector px per camera px squared) of the stripe that starts at each
    crossing (0 where none): ``u = linear + c (x - x0)(x - x1)`` between its crossings.

    Where stripes are several camera px wide, the straight line between two crossings misses
    the bend of ``u(x)`` (perspective, a curved surface): on the simulated vessel the error
    in the middle of a stripe was twice that at its crossings, on 26-px stripes 4x. Each
    whole stripe beside this one (sharing a crossing) gives the parabola through the three
    crossings; of the two, the one that bends less counts, and none where they bend opposite
    ways (a limiter, as in TVD schemes: at a kink or a depth edge, or where the crossings'
    noise is all the difference, it keeps the straight line). The bend, ``|c| w**2 / 4`` for
    a stripe ``w`` camera px wide, is kept under ``max_bend`` and under a quarter of the
    stripe's projector width, which keeps ``u`` monotonic and within the stripe.
    """
    k_count = li.size
    k, prev, nxt, nxt2 = _around(k_count)
    # the stripe before shares crossing k (seg_ok[k - 1] bounds it on the same line), the
    # one after crossing k + 1
    has_l = seg_ok & seg_ok[prev] & (k > 0)
    has_r = seg_ok & seg_ok[nxt] & (k < k_count - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_l = np.where(has_l, (slope - slope[prev]) / (xc[nxt] - xc[prev]), np.nan)
        c_r = np.where(has_r, (slope[nxt] - slope) / (xc[nxt2] - xc), np.nan)
    # the side that bends less (a missing side, NaN, never: |NaN| < x is False)
    c = np.where(np.isnan(c_l) | (np.abs(c_r) < np.abs(c_l)), c_r, c_l)
    c[np.sign(c_l) * np.sign(c_r) < 0] = 0.0
    c[~np.isfinite(c)] = 0.0
    bend = np.abs(c) * (xc[nxt] - xc) ** 2 / 4.0
    drop = bend > np.minimum(max_bend, 0.25 * np.abs(uc[nxt] - uc))
    if x_noise is not None and n_sigma > 0:
        # the three crossings' noise makes the bend differ by ~sqrt(6) / 8 of their u noise
        # where the stripe does not bend at all: keep only a bend the noise cannot make
        worst = np.maximum.reduce([x_noise[prev], x_noise, x_noise[nxt], x_noise[nxt2]])
        drop |= bend < n_sigma * np.sqrt(6.0) / 8.0 * np.abs(slope) * worst
    c[drop] = 0.0
    return c


def _extrapolate(coord, s, idx, n_interp, edges, li, xc, uc, sl, sr, seg_ok, width,
                 max_px, max_curvature, max_reach=None, min_width=0.0, x_noise=None,
                 offset: int = 0) -> int:
    """Fill (in place) pixels of stripes with one located crossing; returns their count.

    The map is the parabola through that crossing and the two crossings beyond it (two
    whole stripes, each at least ``min_width`` camera px wide), evaluated over the cut
    stripe's own run of pixels (up to its first other pixel), within ``max_px`` camera px
    of the crossing (None: no such cap) and ``max_reach`` times the width of the whole
    stripe next to it (None: no such limit), and only where its curvature term
    ``|c (x - x0) (x - x1)|`` stays within ``max_curvature`` projector px (where the
    straight and the curved extrapolations disagree by more, neither can be trusted), where
    the bend does not grow towards the cut faster than that either (:func:`_bend_grows`,
    with the crossings' ``x_noise``, camera px, when given) and the result within the
    pixel's own stripe.
    """
    k_count = li.size
    prev_ok = np.zeros(k_count, bool)
    prev_ok[1:] = seg_ok[:-1]
    # stripe right of crossing k unbounded, the two stripes left of it whole; or mirrored
    right = ~seg_ok & prev_ok & np.concatenate([[False], prev_ok[:-1]])
    left = ~prev_ok & seg_ok & np.concatenate([seg_ok[1:], [False]])
    cut = np.where(right, sr, sl)                  # the stripe with one located crossing
    ekey = li * width + cut + 1
    use = right | left
    n_ext = np.bincount(ekey[use], minlength=n_interp.size)
    use &= (n_ext[ekey] == 1) & (n_interp[ekey] == 0)
    e = np.flatnonzero(use)
    step = np.where(right[e], -1, 1)
    p1, p2 = e + step, e + 2 * step
    # both whole stripes wide enough (camera px) that their crossings fix slope and bend
    wide = (np.abs(xc[p1] - xc[e]) >= min_width) & (np.abs(xc[p2] - xc[p1]) >= min_width)
    e, step, p1, p2 = e[wide], step[wide], p1[wide], p2[wide]
    if e.size == 0:
        return 0
    x0, u0, x1 = xc[e], uc[e], xc[p1]
    d01 = (uc[p1] - u0) / (x1 - x0)
    c = _curvature(xc, uc, e, p1, p2)
    c_far = _far_curvature(e, step, p1, p2, li, xc, uc, seg_ok, min_width)
    n = s.shape[1]
    limit = np.full(e.size, np.inf if max_px is None else float(max_px))
    if max_reach is not None:
        # the neighbour's width |x1 - x0|: how far the cut stripe would reach were it as wide
        np.minimum(limit, float(max_reach) * np.abs(x1 - x0), out=limit)
    # per crossing, floor(limit) + 2 candidate pixels from its nearer pixel on (the first may
    # be the other stripe's; the stripe test below drops it); sparse: no pass over the band
    count = np.floor(np.minimum(limit, n)).astype(np.intp) + 2
    which = np.repeat(np.arange(e.size), count)
    ahead = np.arange(which.size) - np.repeat(np.cumsum(count) - count, count)
    first = np.where(right[e], np.floor(x0), np.ceil(x0)).astype(np.intp)
    xx = first[which] - step[which] * ahead
    dx = xx - x0[which]
    near = (np.abs(dx) <= limit[which]) & (xx >= offset) & (xx < offset + n)
    which, xx, dx, ahead = which[near], xx[near], dx[near], ahead[near]
    yy, xs = li[e][which], xx - offset               # xs: the position within s
    inside = _gather(s, yy, xs) == cut[e][which]
    # the stripe's run ends at its first other pixel from ahead 1 on (ahead 0 may be the
    # other side's pixel): beyond a gap (an invalid pixel) the same stripe may be another
    # surface's, so only the run itself
    end = np.full(e.size, n + 2)
    stop = ~inside & (ahead >= 1)
    np.minimum.at(end, which[stop], ahead[stop])
    near = inside & (ahead < end[which]) & np.isnan(coord[yy, xs])
    which, yy, xx, xs, dx = which[near], yy[near], xx[near], xs[near], dx[near]
    bend = c[which] * dx * (xx - x1[which])
    u = u0[which] + dx * d01[which] + bend
    st = _gather(s, yy, xs)
    ok = ((np.abs(bend) <= max_curvature) & (u >= edges[st] - _ROUNDING)
          & (u <= edges[st + 1] + _ROUNDING))
    ok &= ~_bend_grows(xx, which, e, step, p1, p2, c, c_far, d01, xc, x_noise, max_curvature)
    coord[yy[ok], xs[ok]] = np.clip(u[ok], edges[st[ok]], edges[st[ok] + 1])
    return int(np.count_nonzero(ok))


def _bend_grows(xx, which, e, step, p1, p2, c, c_far, slope, xc, x_noise, tol) -> np.ndarray:
    """True at the extrapolated pixels ``xx`` (of crossing ``e[which]``) where the bend grows
    towards the cut stripe faster than the extrapolating parabola can follow.

    ``c`` is the bend of the parabola through crossings e, p1, p2 (the extrapolation's),
    ``c_far`` that through p1, p2 and the next crossing beyond, p3 (NaN where there is none).
    Where the bend next to the cut is the larger, as towards a silhouette where the surface
    turns away, it grows by ``|c / c_far|`` a stripe; grown once more over the cut stripe, the
    parabola misses by ``|c| (|c / c_far| - 1) |(x - x0)(x - x1)|``: nothing at the crossing,
    most at the far end. Where that exceeds ``tol`` projector px the pixel is left without a
    coordinate. With the crossings' noise (``x_noise``, camera px, times the slope: their u
    noise, through the divided differences), only a growth ``c - c_far`` beyond 2 sigmas
    counts, and ``|c_far|`` is taken at its upper bound (+ 2 sigmas): noise alone never cuts
    a stripe. A bend that is smaller next to the cut (a kink further on) changes nothing; a
    curved region beside a flatter one looks like growth and loses its far pixels too.
    """
    grows = np.zeros(xx.size, bool)
    far = np.abs(c_far)
    growing = np.abs(c) > far                         # NaN (no third stripe): False
    sure = c * c_far > 0                              # the same sign ...
    if x_noise is not None:
        p3 = np.clip(p2 + step, 0, xc.size - 1)      # off the line: c_far is NaN there
        nodes = np.stack([xc[e], xc[p1], xc[p2], xc[p3]])
        sigma_u = np.abs(slope) * np.stack([x_noise[e], x_noise[p1], x_noise[p2], x_noise[p3]])

        def weights(members):
            w = np.zeros_like(nodes)
            with np.errstate(divide="ignore", invalid="ignore"):   # where p3 is off the line
                for i in members:
                    w[i] = 1.0
                    for j in members:
                        if j != i:
                            w[i] /= nodes[i] - nodes[j]
            return w
        w_near, w_far = weights((0, 1, 2)), weights((1, 2, 3))
        sd_far = np.sqrt(((w_far * sigma_u) ** 2).sum(axis=0))
        sd_growth = np.sqrt((((w_near - w_far) * sigma_u) ** 2).sum(axis=0))
        sure |= far <= _BEND_SIGMAS * sd_far          # ... or c_far within its noise of 0
        sure &= np.abs(c - c_far) > _BEND_SIGMAS * sd_growth
        far = far + _BEND_SIGMAS * sd_far
    at = np.flatnonzero((growing & sure)[which])
    if at.size == 0:
        return grows
    k = which[at]
    x = xx[at].astype(np.float64)
    growth = np.maximum(np.abs(c[k]) / far[k] - 1.0, 0.0)
    grows[at] = np.abs(c[k]) * growth * np.abs((x - xc[e[k]]) * (x - xc[p1[k]])) > tol
    return grows


def _far_curvature(e, step, p1, p2, li, xc, uc, seg_ok, min_width) -> np.ndarray:
    """Curvature of the parabola through crossings ``p1``, ``p2`` and the next one beyond
    (``p2 + step``), where that third whole stripe exists on the same line; else NaN."""
    k_count = li.size
    p3 = p2 + step
    inside = (p3 >= 0) & (p3 < k_count)
    p3c = np.clip(p3, 0, k_count - 1)
    # the stripe between p2 and p3 is whole: seg_ok of its lower crossing
    whole = inside & seg_ok[np.minimum(p2, p3c)] & (li[p3c] == li[e])
    whole &= np.abs(xc[p3c] - xc[p2]) >= min_width
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(whole, _curvature(xc, uc, p1, p2, p3c), np.nan)


def _steps(s, max_jump: int):
    """(line, pos) of the valid neighbours ``pos``, ``pos + 1`` whose stripes differ by 1 to
    ``max_jump``, sorted by line, then position.

    OpenCV kernels (4x faster than numpy here: this runs over every pixel twice); |b - a|
    saturates at 32767 in int16, which only -1 (invalid, excluded) could reach.
    """
    gap = cv2.inRange(cv2.absdiff(s[:, 1:], s[:, :-1]), 1, max_jump)
    valid = cv2.compare(s, 0, cv2.CMP_GE)
    cv2.bitwise_and(gap, valid[:, :-1], dst=gap)
    cv2.bitwise_and(gap, valid[:, 1:], dst=gap)
    pts = cv2.findNonZero(gap)                   # (x, y) points in row-major order
    if pts is None:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    pts = pts.reshape(-1, 2)
    return pts[:, 1].astype(np.intp), pts[:, 0].astype(np.intp)


_MAX_PLATEAU_TOL = 0.25   # normalised signal (plateau ~1)


def _sharp_steps(s, li, pi, bit, a0, a1, sa, sb, signal, pair_noise, n_sigma):
    """Crossings whose step is sharper than a pixel, and their position on the pixel ramp.

    A step narrower than a pixel leaves one of the two pixels beside it at the plateau: the
    next pixel out (same stripe) reads no more than it, to within the noise. Then only the
    other pixel is mixed, and its signal is linear in where the step cuts it (area
    coverage): ``|f_mixed| = 2 d |f_plateau|`` for a step ``d`` px from its centre. The
    two-sample fit on atanh, which needs both pixels on the slope, would put such a step
    by up to ~0.2 px off (towards the pixel grid).

    ``a0``, ``a1`` are the magnitudes of the signal at ``pi`` and ``pi + 1``; ``sa``, ``sb``
    the stripes there, ``sa`` -1 where the pixels hold more than this one boundary between
    them (not a single ramp); ``pair_noise`` the signal's noise sigma at ``pi``.

    Returns
    -------
    sharp : (k,) bool
    frac : (k,) float64
        Position of the step from pixel ``pi`` (0..1), meaningful where ``sharp``.
    """
    n = s.shape[1]
    # the plateau candidate is the pixel that reads more; the other is the mixed one
    right = a1 >= a0
    out = np.where(right, pi + 2, pi - 1)
    inside = (out >= 0) & (out <= n - 1)
    out = np.clip(out, 0, n - 1)
    # each comparison is of two pixels' signals: sqrt(2) noise sigmas of the pair
    tol = n_sigma * np.sqrt(2.0) * pair_noise
    # Where the noise allows more than a step blurred by ~0.8 px shows at least (its next
    # pixel out reads >= 0.22 more: box pixel * Gaussian), the test cannot tell a plateau
    # from a slope: keep the blurred-step fit there (dim light).
    tol[tol > _MAX_PLATEAU_TOL] = -np.inf
    with np.errstate(invalid="ignore"):
        sharp = (inside & (sa >= 0) & (_gather(s, li, out) == np.where(right, sb, sa))
                 & (np.maximum(a0, a1) >= np.abs(signal(li, out, bit)) - tol))
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(right, np.clip(a0 / (2.0 * a1), 0.0, 0.5),     # pixel pi mixed
                        1.0 - np.clip(a1 / (2.0 * a0), 0.0, 0.5))      # pixel pi + 1 mixed
    return sharp & np.isfinite(frac), frac


def flat_index(shape, y, x) -> np.ndarray:
    """Flat indices (intp) of pixels (y, x) of a C-contiguous array of ``shape`` (..., H, W)."""
    return np.add(np.multiply(y, shape[-1], dtype=np.intp), x, dtype=np.intp)


def take_at(image: np.ndarray, pix) -> np.ndarray:
    """``image`` (C-contiguous) at flat pixel indices ``pix`` (:func:`flat_index`): np.take
    on the flat view, ~5x faster than fancy indexing with (y, x) arrays, which the crossings'
    lookups (millions per camera) spend their time in."""
    return np.take(image.reshape(-1), pix)


def _gather(s: np.ndarray, li, pi) -> np.ndarray:
    """``s[li, pi]``, through :func:`take_at` where ``s`` is C-contiguous."""
    if not s.flags.c_contiguous:
        return s[li, pi]
    return take_at(s, flat_index(s.shape, li, pi))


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
