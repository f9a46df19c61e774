"""How wide a camera sees the finest stripes, and how many of the finest code bits to leave out.

Decode places a stripe boundary from the share of light of the pixel it cuts, read between
the levels of the whole pixels either side (:mod:`slscan._decode_edges`). A stripe ``w``
camera px wide holds a whole pixel between the two its boundaries cut in a share ``w - 1``
of its phases (``1 <= w <= 2``; always from two px on), and below one px it is under the
pixels' Nyquist limit (bit 0 is a square wave of period two stripes): the pixels alias it.
Where few of the finest stripes hold a whole pixel, their boundaries are far noisier. This
is what a 1-px-stripe set (OpenCV's GrayCodePattern) gives a camera with fewer pixels
across the part than the projector has. The coarser bits alone code stripes of ``2**m``
projector px that the camera does resolve.

Measured (true calibration, 2 poses, T-joint / bracket, OpenCV's set from a 1280 x 800
projector): at 640 x 480 the finest stripes are 0.53 camera px, and the RMS to the true
surface was 0.21 / 0.20 mm with every bit, 0.068 / 0.061 mm without one (1.06 px stripes)
and 0.040 / 0.039 mm without two (2.1 px); the tiny scene at 320 x 240 (0.28 px) 0.24 mm
without two (1.12 px), 0.044 mm without three. At 1280 x 960 (1.1 px, sharp edges spread
by the projector's blur over about a camera px) every bit measured 0.011 mm, one fewer
0.014. The real statue's finest stripes are 1.5 px: with them it measures more points
(1.17 M against 1.10 M without its finest bits) and its epipolar check passes (0.46 px
against 0.50-0.53), its local plane noise a little higher (0.091 against 0.081 mm).
:data:`MIN_STRIPE_PX` lies between: stripes that hold a whole pixel in a quarter of their
phases. Nothing narrower was seen to measure better with its finest bit than without, and
the real capture, at 1.5 px, sits 20 % above it.

The width is measured on the frames: a Gray bit ``k`` (below the most significant) is lit in
runs of ``2**(k + 1)`` stripes, so the typical length of its whole runs along the coded
direction, over a bit whose runs are long enough to be sure of, is ``2**(k + 1)`` times the
finest stripe's width in camera px.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import Callable

import numpy as np

from .decode import decode
from .patterns import PatternSet, coarsened

#: narrowest finest stripe (camera px) kept: a quarter of its phases hold a whole pixel
MIN_STRIPE_PX = 1.25
#: a bit's runs must be at least this long (camera px, typical_run) to tell the width by
RELIABLE_RUN_PX = 8.0
#: ... over at least this many whole runs
MIN_RUNS = 30
#: every this many lines are read, or fewer where that leaves under MIN_LINES lines
LINE_STEP = 32
MIN_LINES = 64
#: two decided pixels more than this many px apart (a shadow between them) are no edge
MAX_GAP_PX = 16
#: a pixel is decided where |pattern - reference| is at least this share of its 99th percentile
DECIDED_SHARE = 0.25


def run_lengths(pattern: np.ndarray, reference: np.ndarray, axis: str) -> np.ndarray:
    """Lengths of the whole runs of one bit along the coded direction (camera px).

    Parameters
    ----------
    pattern, reference : (H, W) array
        A bit's frame and what it is read against (its inverse, or the mid level between
        white and black), gray levels of any dtype.
    axis : {"x", "y"}
        ``x``: a column code, runs along image rows; ``y``: a row code, along columns.

    Returns
    -------
    runs : (n,) float64
        Distances (in steps of half a px) between consecutive changes of the bit along a
        line (each at the middle of its ramp: the undecided pixels between two decided ones
        of either value, closer to the reference than :data:`DECIDED_SHARE` of the bit's
        signal) with no longer gap (:data:`MAX_GAP_PX`) between them; every
        :data:`LINE_STEP`-th line (at least :data:`MIN_LINES` lines where the image has them).
    """
    pattern, reference = np.asarray(pattern), np.asarray(reference)
    if axis == "y":
        pattern, reference = pattern.T, reference.T
    step = max(1, min(LINE_STEP, pattern.shape[0] // MIN_LINES))
    # the lines first: a whole frame in float would cost more than the runs
    d = pattern[::step].astype(np.float32) - reference[::step].astype(np.float32)
    mag = np.abs(d)
    top = float(np.percentile(mag, 99)) if mag.size else 0.0
    if top <= 0:
        return np.zeros(0)
    line, pos = np.nonzero(mag >= DECIDED_SHARE * top)     # decided pixels, line by line
    if pos.size < 3:
        return np.zeros(0)
    bit = d[line, pos] > 0
    same = line[1:] == line[:-1]
    gap = pos[1:] - pos[:-1]
    # between two decided pixels of a line: a change of the bit over a short undecided gap
    # (the edge's own ramp) is a boundary, at their middle; a long gap (a shadow, the part's
    # edge) cuts the runs either side of it
    cut = ~same | (gap > MAX_GAP_PX)
    change = ~cut & (bit[1:] != bit[:-1])
    at = 0.5 * (pos[1:] + pos[:-1])
    cuts = np.cumsum(cut)
    k = np.flatnonzero(change)
    whole = cuts[k[1:]] == cuts[k[:-1]]
    return (at[k[1:]] - at[k[:-1]])[whole]


def typical_run(runs: np.ndarray) -> float | None:
    """Mean of the middle half of ``runs`` (camera px), None under :data:`MIN_RUNS` of them.

    Robust to the few runs a shadow or a depth edge cuts short, as a median is, but not
    held to the half-pixel steps in which each run is measured: over many runs at many
    phases it resolves their length to a small fraction of a pixel.
    """
    runs = np.sort(np.asarray(runs, np.float64))
    if runs.size < MIN_RUNS:
        return None
    q = runs.size // 4
    return float(np.mean(runs[q:runs.size - q]))


def stripe_width_px(bit_frames: Callable[[int], tuple | None], bits: int, axis: str) -> float | None:
    """Width (camera px) of the finest stripes of one code, or None where no bit tells.

    Parameters
    ----------
    bit_frames : callable ``k -> (pattern, reference)`` or None
        Bit ``k``'s frame and its reference (:func:`run_lengths`), None where it has none.
    bits : int
        The code's bits.
    axis : {"x", "y"}
        The direction the runs are measured along (:func:`run_lengths`).

    The finest bit whose whole runs are at least :data:`RELIABLE_RUN_PX` long
    (:func:`typical_run`) tells it, where the next bit's runs are about twice as long (a bit
    aliased by the pixels could read long runs that the next does not double).
    """
    typical = {}

    def run_of(k):
        if k not in typical:
            pair = bit_frames(k) if 0 <= k < bits - 1 else None
            typical[k] = typical_run(run_lengths(*pair, axis)) if pair is not None else None
        return typical[k]

    for k in range(bits - 1):               # the most significant bit has one run a side
        r = run_of(k)
        if r is None or r < RELIABLE_RUN_PX:
            continue
        nxt = run_of(k + 1)
        if nxt is not None and not 1.5 <= nxt / r <= 2.5:
            continue
        return r / 2 ** (k + 1)
    return None


def bits_to_drop(width_px: float | None, bits: int, min_stripe_px: float = MIN_STRIPE_PX) -> int:
    """How many of the finest bits to leave out so that the finest stripe kept is at least
    ``min_stripe_px`` camera px wide (0 where the width is unknown; one bit always kept)."""
    if width_px is None or not width_px > 0 or bits <= 1:
        return 0
    m = 0
    while width_px * 2 ** m < min_stripe_px and m < bits - 1:
        m += 1
    return m


def bit_pair_reader(read_frame: Callable[[int], np.ndarray], sequence) -> Callable:
    """``k -> (pattern, reference)`` per axis for :func:`stripe_width_px`, reading frames of
    one camera on demand.

    Parameters
    ----------
    read_frame : callable ``i -> (H, W) array``
        Frame ``i`` of ``sequence`` (DN).
    sequence : sequence of str
        The pattern set's frame names.

    Returns
    -------
    pairs : callable ``(axis, k) -> (pattern, reference) or None``
        The reference is bit ``k``'s inverse where the set has it, else the mid level of the
        white and black frames, else None (nothing to read the bit against).
    """
    where = {name: i for i, name in enumerate(sequence)}

    @lru_cache(maxsize=1)       # serves every bit (stripe_width_px reads each bit once)
    def mid():
        return 0.5 * (read_frame(where["white"]).astype(np.float32)
                      + read_frame(where["black"]).astype(np.float32))

    def pairs(axis, k):
        i = where.get(f"{axis}{k}")
        if i is None:
            return None
        j = where.get(f"{axis}{k}i")
        if j is not None:
            return read_frame(i), read_frame(j)
        if "white" in where and "black" in where:
            return read_frame(i), mid()
        return None

    return pairs


def code_levels(cameras_pairs, bits: dict, min_stripe_px: float = MIN_STRIPE_PX) -> dict:
    """Per code, the narrowest finest stripe the cameras see and the bits to leave out.

    Parameters
    ----------
    cameras_pairs : iterable of callables
        One :func:`bit_pair_reader` per camera (of the same pose).
    bits : dict
        ``{"x": bits_x, "y": bits_y}``: the codes' bits (0: no such code).
    min_stripe_px : float
        Narrowest finest stripe kept (camera px); 0 keeps every bit.

    Returns
    -------
    levels : dict
        ``{axis: {"stripe_px": float or None, "dropped_bits": int}}``: the narrowest width
        of any camera (None where none tells), measured along the image axis it is the
        narrower along (a camera may be turned by 90 deg), and the bits to drop so that the
        finest kept is at least ``min_stripe_px`` wide. Both cameras drop the same bits, so
        that their stripe indices stay the same code.
    """
    cameras_pairs = list(cameras_pairs)
    # the cameras side by side: the run lengths' numpy passes free the GIL
    with ThreadPoolExecutor(max(1, len(cameras_pairs))) as pool:
        per_camera = list(pool.map(lambda pairs: camera_widths(pairs, bits), cameras_pairs))
    return levels_of(per_camera, bits, min_stripe_px)


def camera_widths(pairs: Callable, bits: dict, turned: bool | None = None) -> dict:
    """``{axis: width or None}`` of one camera's frames (:func:`stripe_width_px`).

    Parameters
    ----------
    pairs : callable
        A :func:`bit_pair_reader`.
    bits : dict
        As :func:`code_levels` takes them.
    turned : bool or None
        Whether the column code runs down the image (a camera turned by 90 deg), as decode
        found it (its quality's ``turned``): each code is measured along the one image axis
        it changes along. None: along both, the narrower kept (along the stripes the runs
        are long, few, or not doubled, and tell nothing).
    """
    widths = {}
    for axis, n in bits.items():
        if n <= 0:
            continue
        pair = lru_cache(maxsize=None)(lambda k, axis=axis: pairs(axis, k))
        alongs = ("x", "y") if turned is None else (("y" if axis == "x" else "x") if turned else axis,)
        found = [w for along in alongs for w in [stripe_width_px(pair, n, along)] if w is not None]
        widths[axis] = min(found) if found else None
    return widths


def levels_of(per_camera, bits: dict, min_stripe_px: float = MIN_STRIPE_PX) -> dict:
    """:func:`code_levels` from each camera's :func:`camera_widths`: the narrowest, and the
    bits to leave out for it."""
    levels = {}
    for axis, n in bits.items():
        if n <= 0:
            continue
        widths = [w[axis] for w in per_camera if w.get(axis) is not None]
        width = min(widths) if widths else None
        drop = bits_to_drop(width, n, min_stripe_px) if min_stripe_px > 0 else 0
        levels[axis] = {"stripe_px": width, "dropped_bits": drop}
    return levels


def coded_bits(pset: PatternSet) -> dict:
    """``{axis: bits}`` of the codes ``pset`` projects whole: a code that lacks bits is not
    decoded (decode's notes say so), so nothing is left out of it."""
    return {ax: n for ax, n in (("x", pset.bits_x), ("y", pset.bits_y)) if pset.coded(ax)}


def pattern_set_levels(pset: PatternSet, readers, min_stripe_px: float = MIN_STRIPE_PX) -> dict:
    """:func:`code_levels` of the codes ``pset`` projects whole.

    Parameters
    ----------
    pset : PatternSet
    readers : iterable of callables ``i -> (H, W) array``
        Frame ``i`` of ``pset.sequence`` of one pose, one reader per camera.
    min_stripe_px : float
    """
    return code_levels([bit_pair_reader(r, pset.sequence) for r in readers], coded_bits(pset),
                       min_stripe_px)


def decoded_set(pset: PatternSet, levels: dict) -> tuple:
    """(coarser set, frames of ``pset.sequence`` it is made of, or None where that is all of
    them): ``pset`` without the bits ``levels`` (:func:`code_levels`) leave out
    (:func:`~slscan.patterns.coarsened`)."""
    coarse, keep = coarsened(pset, *(levels.get(ax, {}).get("dropped_bits", 0) for ax in "xy"))
    return coarse, (None if len(keep) == len(pset.sequence) else keep)


def decode_stacks(stacks: dict, pset: PatternSet, min_stripe_px: float = MIN_STRIPE_PX,
                  keys=None) -> tuple:
    """Each camera's frames of one pose decoded without the bits finer than its stripes
    resolve, as the decode stage does (aliased stripes decode to noise).

    Parameters
    ----------
    stacks : dict of camera -> (F, H, W) uint8 or uint16 ndarray
        One pose's frames of ``pset.sequence`` (F of them) per camera. Emptied as it goes:
        each camera's frames are dropped once decoded, so that one camera's frames and
        maps are held at a time, not all of them.
    pset : PatternSet
    min_stripe_px : float
        The narrowest stripe kept (:func:`code_levels`); 0 keeps every bit.
    keys : iterable of str, optional
        The names of decode's maps to keep (all when None).

    Returns
    -------
    maps : dict of camera -> dict
        :func:`slscan.decode.decode`'s maps of each camera.
    levels : dict
        :func:`code_levels` of the pose.
    coarse : PatternSet
        The set decoded (``pset`` less the bits left out).
    """
    levels = pattern_set_levels(pset, [st.__getitem__ for st in stacks.values()], min_stripe_px)
    coarse, keep = decoded_set(pset, levels)
    maps = {}
    for cam in list(stacks):
        frames = stacks.pop(cam)
        d = decode(frames if keep is None else frames[keep], coarse)
        del frames
        maps[cam] = d if keys is None else {k: d[k] for k in keys}
    return maps, levels, coarse
