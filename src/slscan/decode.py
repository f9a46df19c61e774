"""Decode one camera's Gray-code frames into projector stripe indices and coordinates.

The method (../METHOD.md, stage 3): every pattern is also projected inverted, and a pixel's
bit is "pattern brighter than its inverse". Where a set has no inverses the bit is "pattern
brighter than (white + black) / 2", which blur and albedo bias, so the result says so
(``quality[axis]['mode']``).

Beyond the paper, the continuous projector coordinate (``col_coord`` u, ``row_coord`` v;
:mod:`slscan._decode_edges`): along each image row, between two adjacent pixels whose
stripes differ by one, the Gray bit that changes there is the lowest set bit of the upper
stripe index; its signal ``(P - I) / (W - B)`` (albedo and ambient free) crosses zero at the
boundary, located by linear interpolation of ``atanh`` of the signal between the two pixels
(a blurred step is close to an erf ~ tanh, so this removes most of the interpolation bias,
and a step wide enough to reach the pixels beside the pair is fitted to those as well:
weighted least squares on atanh, :func:`slscan._decode_edges._wide_steps`;
``linearize_edges=False`` gives the plain linear crossing of the two). A step sharper than
a pixel (a focused projector: the pixel beyond one of the two already reads as much, within
``n_sigma`` of the noise) leaves only the other pixel mixed, and is placed from that pixel's
area coverage instead (on synthetic views without blur 0.11 -> 0.026 projector px RMS;
blurred ones do not change). The crossing's coordinate is the
boundary edge ``stripe_edges(pset, axis)[s + 1]``. A pixel's u is then interpolated in x
between the two crossings of its own stripe along its row: the straight line, plus the
stripe's bend up to ``max_interpolation_bend`` projector px (the parabola through the next
crossing beyond, on the side that bends less; none where the sides disagree or the
crossings' noise could make it; :func:`slscan._decode_edges._stripe_bends`). Rows likewise
along image columns.
Crossings where ``W - B`` changes by more than ``max_amplitude_change`` over the 4 pixels
around them (shadow or depth edges) are not used, and pixels whose ``W - B`` differs by
more than ``max_amplitude_step`` from a neighbour along the axis, and by more than the
noise makes it differ (``n_sigma`` times 2 sigma), (mixed pixels at depth and shading
edges) get no coordinate (their index stays), nor do the stripes whose run between their
two crossings holds such a pixel (it may span two faces) or has under 0.9 of the camera
px per projector px of both whole stripes beside it (a depth edge hides part of it: its
crossings lie on two surfaces). A stripe with only one located boundary
(cut by a silhouette, a shadow, a mixed pixel or a rejected crossing) gets, with
``extrapolate`` (the default), the parabola through that boundary and the two beyond it:
over the stripe's own run of pixels (up to its first other pixel), within
``max_extrapolation_reach`` times the camera-px width of the whole stripe next to the
boundary (the cut stripe's own width is unknown, its neighbour's measured) and
``max_extrapolation_px`` (None: no cap), where the parabola's bend (its difference from the
straight extrapolation) is under ``max_extrapolation_curvature`` projector px, and where
the bend, if it grows towards the cut (a silhouette, where the surface turns away), would not
move it by more than that either, grown once more by its growth from the stripe beyond; and only
from two whole stripes each at least ``min_extrapolation_stripe_px`` camera px wide. These
are the stripes that end at a shadow's terminator or a silhouette: on the simulated vessel
and bracket (1280 x 960, stripes ~9 camera px) 3.2 / 4.5 % of the pixels both cameras and
the projector see had an index but no coordinate, nearly all for this; the extrapolation
gives 2.1 / 3.3 % of those pixels one, at 0.16 / 0.05 projector px RMS (p99 0.51 / 0.17;
the interpolated ones: p99 0.11 / 0.08), and bench/match.py coverage rose from 95.1 / 93.3 %
to 97.2 / 97.4 % (RMS disparity 0.070 -> 0.081 px on the vessel, board calibration). The
minimum width: on the real statue capture (1-px stripes, 1-3 camera px) the same
extrapolation without it added 16 000 points of which 14 % lay more than 1 mm off their
local plane (every pixel of so narrow a stripe is within the blur of the pixel that cuts
it); with it, it adds almost none there (66 points).

Validity, per pixel (codes of :mod:`slscan.reasons`):

* SHADOW: ``W - B < shadow_snr * noise * sqrt(2)`` (the projector adds nothing the noise
  could not; plus ``sqrt(2 ln n) * noise`` for each of W and B that has to be estimated as
  the max / min of the n code frames); or, within 2 px of such a pixel, ``W - B`` below
  ``penumbra`` times the maximum of its 5 x 5 neighbourhood (the edge of a shadow, lit by
  light blurred in from its neighbours, whose code it would read).
* SATURATED: some bit is undecidable by clipping: its pattern and its inverse both at the
  sensor's maximum, or (a bit without inverse, read against (W + B) / 2) the white. A
  saturated white alone is not: the lit one of P / I clips, the other does not, and
  ``P > I`` still holds (on the simulated shiny bracket all 30 801 such pixels far from a
  boundary had the right stripe; before, they were all rejected). Their crossings use
  ``P + I - 2 B`` (= W - B) to normalise the signal. Where the lit one of P / I is clipped
  too, it is rebuilt as ``S - other``, ``S`` the unclipped ``P + I`` of the pixels beside it
  along the code (:func:`_clipped_signal`): on the simulated shiny bracket (640 x 480) the
  share of its first pose's decoded pixels with a column coordinate rose from 0.89 / 0.91
  to 0.99 / 0.97 (left / right camera), at 0.021 / 0.031 projector px RMS (0.020 / 0.033
  before); none where both are clipped.
* LOW_CONTRAST: a bit is *unsure* where ``|P - reference| < max(n_sigma * noise_d,
  min_modulation * amplitude)``, the amplitude being the pixel's own ``W - B`` (half of it
  against the (W + B) / 2 reference). A pixel next to a stripe boundary always has one
  unsure bit (pattern and inverse cross there), and by the Gray code that bit is the one that
  separates its stripe from the adjacent one; so the pixel is trusted when its only unsure
  bit is one of its stripe's two boundary bits. Where stripes are under 2 camera px (from
  the data; ``both_edges_unsure``) a pixel can be near both boundaries of its stripe, and
  both boundary bits may be unsure. Any other unsure bit: LOW_CONTRAST.
* INDIRECT: most of the coarser half of the bits that have an inverse (at least two) keep
  less than ``min_coarse_modulation`` (0.5) of ``W - B`` between pattern and inverse. With
  the projector's light alone a bit's ``|P - I|`` is ``W - B`` on its plateaus, and a
  coarse bit's plateaus are wide, so at most one coarse bit (the one whose boundary is near)
  loses it; blur and a sensor's own spread of light eat into the fine bits only. What
  makes the coarse ones lose it is light that reaches the pixel after a bounce off the part
  (a concave corner, a shiny face across it): it carries the patterns displaced, and where
  it is more than the direct light it moves the stripe boundaries (simulated shiny T-joint,
  one bounce at twice its physical strength: its points with a coarse-bit median below 0.5
  were 0.37 mm RMS off, 13 % of them more than 0.5 mm; the rest ~0.08 mm. The real statue
  capture's lit pixels: 1st percentile 0.77).
* OUT_OF_RANGE: the code decodes to a stripe the projector does not have.
* INCONSISTENT: the stripe differs by more than ``neighbour_tol`` from the 3 x 3 median of
  the valid codes, or the pixel has fewer than two valid 8-neighbours.

``reason`` holds the shared reason (SHADOW) and the column code's; the row code's own
failures only invalidate ``row_index`` / ``row_coord`` (matching needs the columns; rows are
a check), and are in the extra output ``row_reason``.

The noise (DN, one frame) is estimated from the data: pattern + inverse = W + B whatever
the blur, so ``(P_a + I_a) - (P_b + I_b)`` over a subsample of rows is pure noise (robust
sigma; without inverses, the residual of pattern frames against the nearer of W and B).
It is fitted as a function of the level, ``sigma**2 = a + b (W + B) / 2`` (:class:`NoiseModel`),
and every noise threshold above uses the pixel's own sigma: sensors (and JPEG) are far less
noisy in the dark than in the light (real 8-bit JPEG capture: 0.45 DN at level 5, 1.1 DN at
level 100), and one sigma for all hid the dark parts' codes. ``noise`` given: one sigma.

Neighbours whose stripes differ by up to ``max_jump`` (2) get all the boundaries between
them located (:mod:`slscan._decode_edges`): 1-px stripes seen at about one projector px per
camera px skip a stripe between neighbours all the time.

Chunking: the per-pixel pass and the column coordinate run in bands of ``band_rows`` rows
with a halo of 3 rows (:data:`HALO`: the 5 x 5 penumbra test and the 3 x 3 neighbour test);
u needs no halo (rows are independent). v needs whole columns: it runs afterwards on the
assembled row-index map in bands of 256 columns. Results do not depend on the band size.
Bands run on ``threads`` threads (numpy and OpenCV release the GIL).
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from . import reasons, spans
from ._decode_edges import boundary_locking, flat_index, line_coords, take_at, transition_bits
from .patterns import PatternSet, gray_decode, stripe_edges

DEFAULTS = {
    "band_rows": 256,         # rows per band of the per-pixel pass (memory, threads)
    "threads": 2,             # bands decoded in parallel
    "n_sigma": 3.0,           # unsure bit: |P - I| below this many noise sigmas ...
    "min_modulation": 0.2,    # ... or below this fraction of the pixel's own amplitude
    "shadow_snr": 4.0,        # shadow: white - black below this many noise sigmas
    "penumbra": 0.3,          # shadow: W - B below this fraction of its 5 x 5 max, near shadow
    "saturation": None,       # DN; None: 255 (uint8), else the smallest 2**n - 1 >= data max
    "noise": None,            # DN per frame; None: estimated from the frames
    "neighbour_tol": None,    # stripes; None: from the data (1 unless stripes < 2 px)
    "extrapolate": True,      # coordinate also for stripes with one located boundary ...
    "max_extrapolation_px": None,  # ... within this many camera px of it (None: no cap) ...
    "max_extrapolation_reach": 1.0,  # ... and this many widths of the whole stripe beyond it
    "max_extrapolation_curvature": 0.3,  # ... where the parabola bends less (projector px)
    "min_extrapolation_stripe_px": 3.0,  # ... from stripes at least this wide (camera px)
    "linearize_edges": True,  # locate crossings on atanh of the signal (blurred-step model)
    "max_interpolation_bend": 1.0,  # between two crossings, follow u's bend up to this (projector px; 0: straight)
    "max_amplitude_change": 0.5,  # skip crossings where W - B changes more (relative)
    "max_amplitude_step": 0.3,    # no coordinate where W - B steps more to a neighbour (and beyond its noise)
    "max_jump": 2,            # locate the boundaries between neighbours up to this many stripes apart
    "both_edges_unsure": None,  # both boundary bits of a stripe may be unsure; None: stripes < 2 px
    "min_coarse_modulation": 0.5,  # INDIRECT: most coarse bits' |P - I| below this share of W - B (None: off)
}

MODE_INVERSE = "inverse"
MODE_THRESHOLD = "threshold (no inverses: lower quality)"
MODE_MIXED = "mixed (some bits without inverse: lower quality)"
MODE_NONE = "none (no row code)"


def decode(frames: np.ndarray, pset: PatternSet, **params) -> dict:
    """Decode the Gray-code frames of one camera and one pose.

    Parameters
    ----------
    frames : (F, H, W) uint8 or uint16
        Camera frames in the order of ``pset.sequence`` (DN).
    pset : PatternSet
        The projected pattern set (:func:`slscan.patterns.make_pattern_set`).
    **params
        Overrides of :data:`DEFAULTS` (each commented there; see the module docstring).

    Returns
    -------
    dict with, all (H, W):

    col_index, row_index : int16
        Stripe index, -1 where invalid (row_index -1 everywhere without a row code).
    col_coord, row_coord : float32
        Continuous projector column u / row v in projector px (pixel i covers [i, i+1)),
        NaN where invalid or where the boundaries of the pixel's stripe along its row
        (column) were not located (one is enough near it, see ``extrapolate``).
    contrast : frames' dtype
        ``white - black`` in DN (an integer difference of integer frames, so stored exactly
        in their dtype, a quarter of float32's bytes at 8 bits).
    reason : uint8
        0 valid, else SHADOW, SATURATED, LOW_CONTRAST, OUT_OF_RANGE, INCONSISTENT (the column
        code's; see the module docstring).
    row_reason : uint8
        The same for the row code (SHADOW shared; SATURATED per code, see above).
    white : frames' dtype
        The white frame, or the per-pixel maximum of the pattern frames without one.

    and ``quality``: dict with ``x`` and ``y`` (each: ``mode`` -- "inverse",
    "threshold (no inverses: lower quality)", "mixed (...)" or "none (no row code)" -- and
    statistics, among them ``boundary_locking_px``: how far the located stripe boundaries
    lock to the pixel grid, :func:`slscan._decode_edges.boundary_locking`, None below
    :data:`LOCKING_MIN_BOUNDARIES` located boundaries, and ``unmixed_boundary_share``: the
    share of located boundaries neither of whose pixels is graded by it, both reading at
    least :data:`slscan._decode_edges.UNMIXED_LEVEL`), ``noise_dn`` and
    ``shadow_threshold_dn`` (one frame's noise and the shadow threshold at
    ``noise_level_dn``, the median (W + B) / 2 of the pixels not in shadow, so that they
    compare between pattern sets), ``saturation_dn``, ``white``,
    ``black`` (where they came from), ``notes`` (what was missing and what was done),
    ``overexposed_fraction_of_lit`` (:func:`_overexposed_share`), ``response`` (the
    frames' response exponent, :func:`_response`) and ``turned`` (True where the column
    code ran down the image, a camera turned by 90 deg, and the frames were decoded
    transposed). Where the frames were linearised, the
    noise, thresholds and saturation level in ``quality`` are in the 16-bit linear levels
    decode worked in; ``white`` and ``contrast`` stay in the frames' own.

    Raises
    ------
    ValueError
        Wrong dims or dtype, frame count not the sequence length, incomplete column code,
        an unknown parameter.
    """
    p = _params(params)
    frames = _check_frames(frames, pset)
    plan = _Plan(pset)
    if _codes_run_down_the_image(frames, plan):
        return _decode_turned(frames, pset, params)
    h, w = frames.shape[1:]
    sat = _saturation_level(frames, p["saturation"])
    encoded = frames
    response = _response(frames, plan, sat, p)
    if response["linearised"]:
        frames, sat = _linearise(frames, response["gamma"], sat)
        plan.notes.append(NONLINEAR_NOTE)
        if np.ptp(response["residual_by_level"]) > POWER_LAW_SPREAD:
            plan.notes.append(NOT_POWER_LAW_NOTE)
    elif response["plateau_residual"] is not None and abs(response["plateau_residual"]) > PLATEAU_TOLERANCE:
        plan.notes.append(UNSTEADY_NOTE)
    elif response["gamma"] is None and p["noise"] is None:
        plan.notes.append(UNCHECKED_RESPONSE_NOTE)
    if p["noise"] is not None:
        model = NoiseModel(float(p["noise"]) ** 2, 0.0, 0.0)
    else:
        model = _estimate_noise(frames, plan, sat)
    ctx = _Context(frames, plan, p, model, sat)
    ctx.tol, ctx.both_edges = _neighbour_tols(ctx)

    out = {"white": np.empty((h, w), frames.dtype), "contrast": np.empty((h, w), frames.dtype),
           "coord_x": np.empty((h, w), np.float32)}
    if "y" in plan.axes and p["max_amplitude_step"] is not None:
        out["step_y"] = np.empty((h, w), np.uint8)   # pixels that get no v (see below)
    for ax in plan.axes:
        out["s" + ax] = np.empty((h, w), np.int16)
        out["r" + ax] = np.empty((h, w), np.uint8)
    bands = [(r0, min(r0 + p["band_rows"], h)) for r0 in range(0, h, p["band_rows"])]
    counts = {"x": _run(lambda b: _decode_band(ctx, b, out), bands, p["threads"])}
    if "y" in plan.axes:
        out["coord_y"], counts["y"] = _coords_y(ctx, out)

    result = {"white": out["white"], "contrast": out["contrast"]}
    level = _lit_level(out, model.level)
    quality = {"noise_dn": model.sigma(level), "noise_level_dn": level, "noise_model": model.as_dict(),
               "shadow_threshold_dn": ctx.shadow_threshold(level), "saturation_dn": sat,
               "white": plan.white_source, "black": plan.black_source, "notes": list(plan.notes)}
    for ax, name, key in (("x", "col", "reason"), ("y", "row", "row_reason")):
        if ax not in plan.axes:       # only the row code can be missing
            result["row_index"] = np.full((h, w), -1, np.int16)
            result["row_coord"] = np.full((h, w), np.nan, np.float32)
            shared = (out["rx"] == reasons.SHADOW) | (out["rx"] == reasons.SATURATED)
            result["row_reason"] = np.where(shared, out["rx"], 0).astype(np.uint8)
            quality[ax] = {"mode": MODE_NONE}
            continue
        result[name + "_index"] = out["s" + ax]
        result[name + "_coord"] = out["coord_" + ax]
        result[key] = out["r" + ax]
        total = {k: sum(c[k] for c in counts[ax]) for k in counts[ax][0]}
        quality[ax] = _axis_quality(plan, ax, out["r" + ax], total, ctx.tol[ax])
    quality["overexposed_fraction_of_lit"] = _overexposed_share(out, sat, quality["x"])
    quality["response"] = response
    quality["turned"] = False
    if response["linearised"]:
        # what is stored is in the frames' own levels (the points' gray, the archive's DN)
        result["white"], result["contrast"] = _encoded_white_contrast(encoded, plan)
    result["quality"] = quality
    return result


def _overexposed_share(out, sat: float, x_quality: dict) -> float:
    """Share of the lit pixels that clipping leaves without depth: SATURATED (a bit
    undecidable), or decoded with a clipped white and no column coordinate (the lit pattern
    clips beside every boundary of the stripe). What a shorter exposure would measure.

    On the column code, which side-by-side rigs match (the row code is their check); a rig
    that matches the row code loses at least as much. Where the black clips too, W - B is
    0 and the pixel counts as shadow, not as lit.
    """
    counts = x_quality["reason_counts"]
    lit = sum(counts.values()) - counts.get(reasons.NAMES[reasons.SHADOW], 0)
    lost = counts.get(reasons.NAMES[reasons.SATURATED], 0)
    clipped = cv2.compare(out["white"], sat, cv2.CMP_GE)
    if cv2.countNonZero(clipped):
        no_coord = np.isnan(out["coord_x"]) & (out["rx"] == reasons.VALID)
        lost += int(np.count_nonzero(no_coord & (clipped > 0)))
    return lost / max(lit, 1)


class _Context:
    """What every band needs: frames, plan, parameters and the derived thresholds."""

    def __init__(self, frames, plan, p, model, sat):
        self.frames, self.plan, self.p, self.model, self.sat = frames, plan, p, model, sat
        # shadow: W - B (noise of two frames) below shadow_snr sigmas; a white (black)
        # estimated as the max (min) of n noisy frames sits ~sqrt(2 ln n) sigmas above
        # (below) the truth even in the dark
        n_est = (plan.i_white is None) + (plan.i_black is None)
        self.shadow_k = (p["shadow_snr"] * math.sqrt(2.0)
                         + n_est * math.sqrt(2.0 * math.log(max(len(plan.code_frames), 2))))
        self.tol = {}
        self.both_edges = {}

    def shadow_threshold(self, level: float) -> float:
        """The shadow threshold on W - B (DN) at a mean level ``(W + B) / 2`` (DN)."""
        return self.shadow_k * self.model.sigma(level)


# -- set-up ----------------------------------------------------------------------------

def _params(params: dict) -> dict:
    unknown = sorted(set(params) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"unknown decode parameter(s) {unknown}; known: {sorted(DEFAULTS)}")
    p = {**DEFAULTS, **params}
    if int(p["band_rows"]) < 1 or int(p["threads"]) < 1:
        raise ValueError("band_rows and threads must be at least 1")
    p["band_rows"], p["threads"] = int(p["band_rows"]), int(p["threads"])
    return p


def decodes_row_code(pset: PatternSet) -> bool:
    """Whether :func:`decode` decodes a row code from ``pset`` (a complete one: an
    incomplete row code is noted and not decoded)."""
    return "y" in _Plan(pset).axes


TURNED_NOTE = ("the column code runs down the image (a camera turned by 90 deg): "
               "decoded on the transposed frames")


def _codes_run_down_the_image(frames: np.ndarray, plan: "_Plan") -> bool:
    """True where the column code's stripes change mostly down the image's columns.

    The coordinates are located along image rows for u and along columns for v; a camera
    mounted turned by 90 deg (portrait) sees u change down the columns, and along its rows
    would find almost no boundaries. Told from the pattern frames' intensity steps along
    both axes (a few mid-weight bits, every 4th pixel: ~ms at paper size); with a row code,
    it must change mostly along the rows too, else the frames stay as they are.
    """
    def steps(ax):
        bits = plan.pos[ax]
        picks = [bits[k] for k in range(min(2, len(bits) - 1), min(5, len(bits)))] or list(bits[:1])
        along_rows = along_cols = 0.0
        for i in picks:
            f = frames[i, ::4, ::4]
            along_rows += float(cv2.sumElems(cv2.absdiff(f[:, 1:], f[:, :-1]))[0])
            along_cols += float(cv2.sumElems(cv2.absdiff(f[1:], f[:-1]))[0])
        return along_rows, along_cols

    rows_x, cols_x = steps("x")
    if cols_x <= rows_x:
        return False
    if "y" not in plan.axes:
        return True
    rows_y, cols_y = steps("y")
    return rows_y > cols_y


def _decode_turned(frames: np.ndarray, pset: PatternSet, params: dict) -> dict:
    """:func:`decode` of the transposed frames (the codes then run along rows), transposed
    back: the same maps, on the camera's own grid."""
    turned = np.empty((frames.shape[0], frames.shape[2], frames.shape[1]), frames.dtype)
    for i in range(frames.shape[0]):
        cv2.transpose(frames[i], dst=turned[i])
    res = decode(turned, pset, **params)
    del turned
    out = {k: (cv2.transpose(v) if isinstance(v, np.ndarray) else v) for k, v in res.items()}
    out["quality"]["notes"] = [*out["quality"].get("notes", []), TURNED_NOTE]
    out["quality"]["turned"] = True
    return out


def _check_frames(frames, pset: PatternSet) -> np.ndarray:
    if not isinstance(pset, PatternSet):
        raise ValueError(f"pset must be a slscan.patterns.PatternSet, got {type(pset).__name__}")
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (F, H, W), got an array of {frames.ndim} dims {frames.shape}")
    if frames.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frames must be uint8 or uint16, got {frames.dtype}")
    if frames.shape[0] != len(pset.sequence):
        raise ValueError(f"got {frames.shape[0]} frames but the pattern sequence has "
                         f"{len(pset.sequence)} entries: one frame per sequence entry, in order")
    if frames.shape[1] < 2 or frames.shape[2] < 2:
        raise ValueError(f"frames of {frames.shape[1]} x {frames.shape[2]} px are too small")
    return np.ascontiguousarray(frames)          # OpenCV kernels need contiguous rows


class _Plan:
    """Which frame holds what, per axis and bit, and what is missing."""

    def __init__(self, pset: PatternSet):
        self.pset = pset
        self.notes = []
        self.i_white, self.i_black = pset.index("white"), pset.index("black")
        self.axes = []
        self.pos, self.inv, self.n, self.lut, self.edges, self.trans = {}, {}, {}, {}, {}, {}
        self.edge_bits = {}
        self.mode = {}
        for ax in ("x", "y"):
            bits = pset.bits_x if ax == "x" else pset.bits_y
            present = [k for k in range(bits) if pset.index(f"{ax}{k}") is not None]
            if bits == 0 or not present:
                if ax == "x":
                    raise ValueError("the pattern set has no column code (x0 ...): nothing to decode")
                self.notes.append("no row code: row_index is -1 and row_coord NaN everywhere")
                continue
            if len(present) < bits:
                missing = [f"{ax}{k}" for k in range(bits) if k not in present]
                if ax == "x":
                    raise ValueError(f"column code incomplete: sequence lacks {missing}")
                self.notes.append(f"row code incomplete (lacks {missing}): row code not decoded")
                continue
            n = pset.n_stripes(ax)
            if n > 32767:
                raise ValueError(f"{n} stripes along {ax} do not fit the int16 stripe index")
            self.axes.append(ax)
            self.pos[ax] = np.array([pset.index(f"{ax}{k}") for k in range(bits)])
            self.inv[ax] = np.array([-1 if pset.index(f"{ax}{k}i") is None else pset.index(f"{ax}{k}i")
                                     for k in range(bits)])
            self.n[ax] = n
            code = gray_decode(np.arange(2 ** bits, dtype=np.int64))
            lut_dtype = np.uint8 if n <= 255 and bits <= 8 else np.uint16
            sentinel = np.iinfo(lut_dtype).max
            # padded to the size cv2.LUT takes (256 for uint8, 65536 for uint16 codes)
            lut = np.full(256 if lut_dtype == np.uint8 else 65536, sentinel, lut_dtype)
            lut[:code.size] = np.where(code < n, code, sentinel)
            self.lut[ax] = lut
            self.edges[ax] = stripe_edges(pset, ax)
            self.trans[ax] = transition_bits(n)
            # per stripe (indexed by the LUT's output, sentinel included): the bits of its two
            # boundaries, as a mask on the code word
            edge_bits = np.zeros(lut.size, lut_dtype)
            bit_of = (1 << self.trans[ax][: n - 1]).astype(lut_dtype)
            edge_bits[1:n] |= bit_of              # boundary with the stripe below
            edge_bits[: n - 1] |= bit_of          # boundary with the stripe above
            self.edge_bits[ax] = edge_bits
            n_inv = int(np.count_nonzero(self.inv[ax] >= 0))
            self.mode[ax] = MODE_INVERSE if n_inv == bits else MODE_THRESHOLD if n_inv == 0 else MODE_MIXED
            px = pset.stripe_px(ax)
            if px < 1.0 - 1e-9:
                self.notes.append(
                    f"{ax}: stripes of {px:.3g} projector px are narrower than a projector pixel: "
                    f"no projector shows the finest pattern faithfully, so most of its pixels "
                    f"will not decode (OpenCV's layout codes 2**bits_{ax} >= the "
                    f"{'width' if ax == 'x' else 'height'} with stripe_px_{ax}: 1)")
            if self.mode[ax] != MODE_INVERSE:
                self.notes.append(f"{ax}: {self.mode[ax]}: bits without inverse are read against "
                                  f"(white + black) / 2")
        self.white_source = "white frame" if self.i_white is not None else "max of pattern frames"
        self.black_source = "black frame" if self.i_black is not None else "min of pattern frames"
        if self.i_white is None:
            self.notes.append("no white frame: white is the per-pixel max of the pattern frames")
        if self.i_black is None:
            self.notes.append("no black frame: black is the per-pixel min of the pattern frames")
        self.code_frames = [i for ax in self.axes for i in (*self.pos[ax], *self.inv[ax]) if i >= 0]


NONLINEAR_NOTE = ("the frames are not linear in light (pattern + inverse differs from white + "
                  "black at the stripe edges: a gamma-encoded camera or renderer?): decoded "
                  "after linearising them to 16-bit levels with the response exponent "
                  "estimated from the data (quality: response; its noise and thresholds are "
                  "in those levels)")
#: the frames are linearised where the exponent that makes pattern + inverse = white + black
#: differs from 1 by more than this: a linear sensor's comes out within ~0.01 of 1 on the
#: simulator's and within 0.05 on the real statue's JPEGs, sRGB and gamma-2.2 encodings at
#: ~2.2: far from either, the decision does not flip from pose to pose
RESPONSE_TOLERANCE = 0.3
#: a power law fits the response where pattern + inverse - white - black, linearised, stays
#: within this (of W - B) from the darkest to the brightest quarter of the white levels:
#: sRGB and power laws leave ~0.002, an S-shaped tone curve ~0.1, a log curve ~0.04
POWER_LAW_SPREAD = 0.02
#: ... and where the plateaus' pattern + inverse agrees with white + black to this share of
#: W - B (any curve of the levels keeps them; a change of the light between frames does
#: not: the simulator's and the statue's are within 0.01)
PLATEAU_TOLERANCE = 0.03
UNSTEADY_NOTE = ("the light changed between the frames (pattern + inverse differs from white + "
                 "black even on the stripes' plateaus: an exposure that follows the scene, a "
                 "projector warming up, room light?): thresholds and stripe edges may be off; "
                 "fix the exposure and let the projector warm up")
UNCHECKED_RESPONSE_NOTE = ("the frames' response could not be checked (that needs patterns with "
                           "their inverses, a white and a black frame, and stripe edges in "
                           "view): decoded as they are, taken as linear in light; frames "
                           "encoded through a tone curve (sRGB, gamma) would bias the bits' "
                           "thresholds and the stripe edges: write linear frames")
NOT_POWER_LAW_NOTE = ("the frames' response is not a power law (after linearising, pattern + "
                      "inverse still differs from white + black by level: an S-shaped or "
                      "film-like tone curve?): the linearisation is approximate and the "
                      "stripe edges may be biased; write linear or sRGB frames")


def _response(frames: np.ndarray, plan: "_Plan", sat: float, p: dict) -> dict:
    """The frames' response exponent, from pattern + inverse = white + black.

    Light adds: a pattern and its inverse light a pixel with the white's light between them
    (and the black's leak twice), whatever the blur, the albedo or the bounce, so in a
    linear sensor's levels ``P + I = W + B`` at every pixel. In levels encoded as
    ``v = L ** (1 / gamma)`` (an sRGB camera or renderer: gamma ~2.2) the mid-grey pixels at
    the stripe edges break it (lit half by pattern and half by inverse:
    ``2 (L / 2) ** (1 / gamma) > L ** (1 / gamma)``), while on the stripes' plateaus
    (``P = W``, ``I = B``) any encoding keeps it. The exponent is the one whose
    linearisation ``L = (v / sat) ** gamma`` makes the sums agree at the edges (pixels where
    both P and I lie within the middle 60 % between B and W, on a subsample of rows, 1000 to
    2000 from each of six bits). A linear response measures within ~0.01 of 1 (the
    simulator's, with noise and blur), the real statue's 0.95 and 0.98; the frames are
    linearised where it differs by more than :data:`RESPONSE_TOLERANCE` and the plateaus'
    sums agree to :data:`PLATEAU_TOLERANCE`. Where they do not, the light changed between
    the frames (an exposure that follows the scene, a projector warming up, room light): no
    curve of the levels explains that, and nothing is linearised. Checked only where some
    bit has its inverse and there are white and black frames, and not where the noise is
    given (it would be in the frames' levels).

    Returns
    -------
    dict : ``gamma`` (None where it cannot be checked), ``linear_residual`` (mean
    ``(P + I - W - B) / (W - B)`` of the edge pixels in the frames' own levels),
    ``plateau_residual`` (the same on the plateaus), ``pixels`` (edge pixels used),
    ``residual_by_level`` (the edges' residual after linearising, in each quarter of the
    white levels: how well a power law fits, :data:`POWER_LAW_SPREAD`) and ``linearised``
    (bool). All plain Python numbers (they go into the stores' attributes).
    """
    none = {"gamma": None, "linear_residual": None, "plateau_residual": None, "pixels": 0,
            "residual_by_level": None, "linearised": False}
    pairs = [(plan.pos[ax][k], plan.inv[ax][k])
             for ax in plan.axes for k in range(len(plan.pos[ax])) if plan.inv[ax][k] >= 0]
    if not pairs or plan.i_white is None or plan.i_black is None or p["noise"] is not None:
        return none
    # six bits from the finest to the coarsest, each with the same say: the finest have the
    # most edge pixels, but the sums of 1-px stripes also carry what is not the camera's
    # response (a JPEG's ringing, the projector's pixel crosstalk: on the real statue the
    # finest bits' sums are 4-7 % above white + black, the coarsest' within 0.5 %)
    pairs = [pairs[k] for k in sorted(set(np.linspace(0, len(pairs) - 1, 6).round().astype(int)))]
    rows = _sample_rows(frames.shape[1])

    def raw(i):
        return frames[i][rows]
    white, black = (raw(i).astype(np.int32) for i in (plan.i_white, plan.i_black))
    amp = white - black
    # lit: a tenth of the scene's own brightest W - B (not of the sensor's range: a dim
    # scene, or a saturation level above the data's, is still checked)
    lit = (white < sat) & (amp > max(0.1 * float(np.percentile(amp[:, ::4], 99)), 2.0))
    lo_edge, hi_edge = black + 0.2 * amp, white - 0.2 * amp
    split = 0.7 * amp     # plateaus: pattern and inverse this far apart (any exposure drift)
    edges, flats = [], []
    for i, j in pairs:
        a, b = raw(i), raw(j)
        lo_ab, hi_ab = np.minimum(a, b), np.maximum(a, b)
        for out, sel in ((edges, lit & (lo_ab > lo_edge) & (hi_ab < hi_edge)),
                         (flats, lit & (hi_ab.astype(np.int32) - lo_ab > split))):
            got = np.stack([a[sel], b[sel], white[sel], black[sel]])
            out.append(got[:, :: max(1, got.shape[1] // 1000)])     # ~1000 a bit fix it well
    vals, flat = (np.concatenate(v, axis=1) for v in (edges, flats))
    if vals.shape[1] < 1000 or flat.shape[1] < 1000:
        return {**none, "pixels": int(vals.shape[1])}
    vp, vi, vw, vb = vals.astype(np.float64) / sat
    fp, fi, fw, fb = flat.astype(np.float64)
    plateau = float(np.sum(fp + fi - fw - fb) / np.sum(fw - fb))

    def sums(g):
        """Per pixel: P + I - W - B and W - B, linearised with exponent ``g``."""
        lp, li, lw, lb = (v ** g for v in (vp, vi, vw, vb))
        return lp + li - lw - lb, lw - lb

    def residual(g):
        num, den = sums(g)
        return float(np.sum(num) / np.sum(den))

    found = {**none, "linear_residual": residual(1.0), "plateau_residual": plateau,
             "pixels": int(vals.shape[1])}
    lo, hi = 0.25, 4.0
    if residual(lo) * residual(hi) > 0:          # no exponent fits: not a power law
        return found
    for _ in range(20):                          # the residual falls as gamma grows
        g = 0.5 * (lo + hi)
        lo, hi = (g, hi) if residual(g) > 0 else (lo, g)
    gamma = 0.5 * (lo + hi)
    # how well a power law fits: the residual left in each quarter of the white levels
    # (a power law leaves ~0.002; an S-shaped tone curve, as some renderers' film-like views
    # write, +-0.05)
    num, den = sums(gamma)
    r = num / np.maximum(den, 1e-9)
    quarter = np.minimum((np.argsort(np.argsort(vw)) * 4) // vw.size, 3)
    by_level = [float(r[quarter == q].mean()) for q in range(4)]
    return {**found, "gamma": gamma, "residual_by_level": by_level,
            "linearised": abs(gamma - 1.0) > RESPONSE_TOLERANCE and abs(plateau) <= PLATEAU_TOLERANCE}


def _linearise(frames: np.ndarray, gamma: float, sat: float) -> tuple:
    """(frames, saturation) in linear levels: ``65535 (v / sat) ** gamma`` as uint16, by table."""
    top = 255 if frames.dtype == np.uint8 else 65535
    v = np.arange(top + 1, dtype=np.float64)
    lut = np.rint(65535.0 * np.minimum(v / sat, 1.0) ** gamma).astype(np.uint16)
    out = np.empty(frames.shape, np.uint16)
    for k in range(frames.shape[0]):     # per frame: np.take copies its indices as intp
        if frames.dtype == np.uint8:
            cv2.LUT(frames[k], lut, dst=out[k])
        else:
            np.take(lut, frames[k], out=out[k])
    return out, 65535.0


def _encoded_white_contrast(frames: np.ndarray, plan: "_Plan") -> tuple:
    """White and white - black in the frames' own levels (of frames that were linearised,
    which have both: see :func:`_response`)."""
    white = np.ascontiguousarray(frames[plan.i_white])
    return white, cv2.subtract(white, frames[plan.i_black])


def _saturation_level(frames: np.ndarray, given) -> float:
    if given is not None:
        return float(given)
    if frames.dtype == np.uint8:
        return 255.0
    top = int(frames.max())
    for n in (8, 10, 12, 14, 16):
        if top <= 2 ** n - 1:
            return float(2 ** n - 1)
    return 65535.0


def _sample_rows(h: int) -> np.ndarray:
    return np.arange(0, h, max(1, h // 128))


def _mad_sigma(r: np.ndarray) -> float:
    """Robust sigma: the MAD (coarse, integer data quantise it), then the RMS within 3.5 of it."""
    r = r[np.isfinite(r)]
    if r.size == 0:
        return 0.0
    r = r - np.median(r)
    coarse = 1.4826 * float(np.median(np.abs(r)))
    cut = max(3.5 * coarse, 1.0)
    core = r[np.abs(r) <= cut]
    # 0.997: the std of a normal cut at +-3.5 sigma
    return float(np.sqrt(np.mean(core * core))) / 0.997 if core.size else coarse


def _sort_key(level: np.ndarray) -> np.ndarray:
    """``level`` itself, or (same order, ties included) ``4 level`` as uint16 where that is
    exact: the levels are means of 2 or 4 integer frames, and numpy's stable sort of 16-bit
    integers is a radix sort, ~10x faster than sorting the floats."""
    q = level * np.float32(4.0)
    if q.size and float(q.max()) < 65536 and float(q.min()) >= 0 and np.array_equal(q, np.rint(q)):
        return q.astype(np.uint16)
    return level


class NoiseModel:
    """Noise of one frame as a function of its level: ``sigma(m)**2 = a + b m`` (DN).

    ``b m`` is the shot noise (and, in compressed images, the detail the codec keeps in
    bright areas); ``a`` the read noise. Floor: quantisation, ``sigma**2 >= 1 / 12``.
    ``level`` is the median level (DN) of the pixels the model was fitted on.
    """

    def __init__(self, a: float, b: float, level: float):
        self.a, self.b, self.level = float(a), max(float(b), 0.0), float(level)

    def sigma(self, level):
        """sigma (DN) at mean level(s) ``level`` (DN); float or float32 array."""
        level = np.asarray(level, np.float32)
        if level.ndim == 0:
            return float(np.sqrt(max(np.float32(self.a + self.b * level), np.float32(_QUANT_VAR))))
        # in place: one temporary for a band instead of four (same float32 operations)
        var = np.multiply(level, np.float32(self.b))
        var += np.float32(self.a)
        np.maximum(var, np.float32(_QUANT_VAR), out=var)
        return np.sqrt(var, out=var)

    def as_dict(self) -> dict:
        return {"a_dn2": self.a, "b_dn": self.b, "level_dn": self.level}


_QUANT_VAR = 1.0 / 12.0    # variance of rounding to integer DN


def _lit_level(out: dict, fallback: float) -> float:
    """Median (W + B) / 2 (DN) of the pixels not in shadow, on every 8th row; ``fallback``
    where every pixel of those rows is in shadow.

    The noise model's own level is the median of the pixels its estimator sampled: all
    pixels with inverses, lit ones without, so the noise quoted there did not compare
    between pattern sets (0.33 DN against 1.87 for the same camera).
    """
    lit = out["rx"][::8] != reasons.SHADOW
    if not lit.any():
        return float(fallback)
    white = out["white"][::8][lit].astype(np.float64)
    return float(np.median(white - out["contrast"][::8][lit] / 2.0))


def _estimate_noise(frames: np.ndarray, plan: _Plan, sat: float) -> NoiseModel:
    """Noise model of one frame (DN), from replicate sums on a subsample of rows.

    Pattern + inverse = white + black whatever the blur, so differences of such sums (or of
    one sum and white + black) are noise. Without inverses, patterns off their edges equal
    white or black: the residual against the nearer one. The residual's robust sigma in
    bins of the pixels' mean level gives ``sigma**2 = a + b level`` (a weighted straight-line
    fit): real sensors (and JPEG) are far less noisy in the dark than in the light, and one
    sigma for all would hide the dark parts' codes.
    """
    rows = _sample_rows(frames.shape[1])
    raw = frames[:, rows]
    ok = np.all(raw < sat, axis=0)           # on the integers: no float copy of every frame

    def sub(i):
        return raw[i].astype(np.float32)

    pairs = [(plan.pos[ax][k], plan.inv[ax][k])
             for ax in plan.axes for k in range(len(plan.pos[ax])) if plan.inv[ax][k] >= 0]
    if len(pairs) >= 2:
        # the two coarsest pairs: their sums are least affected by sensor nonlinearity;
        # each sum holds two frames of mean level (sum / 2)
        s1, s2 = (sub(i) + sub(j) for i, j in pairs[-2:])
        res, level, scale = (s2 - s1)[ok], ((s2 + s1) / 4.0)[ok], 2.0
    elif len(pairs) == 1 and plan.i_white is not None and plan.i_black is not None:
        s0 = sub(pairs[0][0]) + sub(pairs[0][1])
        wb = sub(plan.i_white) + sub(plan.i_black)
        res, level, scale = (s0 - wb)[ok], ((s0 + wb) / 4.0)[ok], 2.0
    else:
        sub = raw.astype(np.float32)
        white = sub[plan.i_white] if plan.i_white is not None else sub[plan.code_frames].max(axis=0)
        black = sub[plan.i_black] if plan.i_black is not None else sub[plan.code_frames].min(axis=0)
        lit = ok & (white - black > 0.25 * np.percentile(white - black, 90))
        p = sub[plan.code_frames[-1]]
        near = np.where(np.abs(p - white) < np.abs(p - black), white, black)
        res, level, scale = (p - near)[lit], ((p + near) / 2.0)[lit], math.sqrt(2.0)
    return _fit_noise(res, level, scale)


def _fit_noise(res, level, scale, n_bins: int = 12) -> NoiseModel:
    """``sigma**2 = a + b level`` from residuals ``res`` (= ``scale`` x one frame's noise)."""
    if res.size == 0:
        return NoiseModel(_QUANT_VAR, 0.0, 0.0)
    # bins of level: one stable sort makes each bin a slice, its members in their original
    # order (so the sums below are the same as over a boolean selection)
    order = np.argsort(_sort_key(level), kind="stable")
    level, res = level[order], res[order]
    edges = np.unique(np.percentile(level, np.linspace(0, 100, n_bins + 1)))
    n_k = max(edges.size - 1, 1)
    # bin k: edges[k] <= level < edges[k + 1]; the last bin also takes level >= edges[-1]
    bounds = np.searchsorted(level, edges[1:n_k], "left")
    starts, ends = np.concatenate([[0], bounds]), np.concatenate([bounds, [level.size]])
    m, var, cnt = [], [], []
    for a, b in zip(starts, ends):
        if b - a < 50:
            continue
        m.append(float(np.median(level[a:b])))
        var.append((_mad_sigma(res[a:b]) / scale) ** 2)
        cnt.append(float(b - a))
    median_level = float(np.median(level))
    if len(m) < 2:
        return NoiseModel(max((_mad_sigma(res) / scale) ** 2, _QUANT_VAR), 0.0, median_level)
    m, var, cnt = np.array(m), np.array(var), np.array(cnt)
    b, a = np.polyfit(m, var, 1, w=np.sqrt(cnt))
    if b < 0:                       # no level dependence: one sigma
        a, b = float(np.average(var, weights=cnt)), 0.0
    return NoiseModel(a, b, median_level)


# -- the per-pixel pass, one band of rows ------------------------------------------------

def _run(fn, items, threads):
    if threads <= 1 or len(items) <= 1:
        return [fn(it) for it in items]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, items))


HALO = 3   # rows: 2 for the 5 x 5 penumbra test, 1 more for the 3 x 3 neighbour test


def _decode_band(ctx: _Context, band, out) -> dict:
    """Rows ``band`` of every output but the row coordinate; returns the u-coordinate counts.

    Decodes the band with a halo of :data:`HALO` rows, so that the neighbourhood tests see
    the same pixels as on the whole image: the result does not depend on ``band_rows``.
    """
    r0, r1 = band
    h, w = ctx.frames.shape[1:]
    a0, a1 = max(r0 - HALO, 0), min(r1 + HALO, h)
    s, r, white, amp, step_floor = _decode_rows(ctx, a0, a1)
    keep = slice(r0 - a0, r1 - a0)
    out["white"][r0:r1] = white[keep]
    out["contrast"][r0:r1] = amp[keep]
    for ax in ctx.plan.axes:
        out["s" + ax][r0:r1] = s[ax][keep]
        out["r" + ax][r0:r1] = r[ax][keep]
    s_x = out["sx"][r0:r1]
    if ctx.p["max_amplitude_step"] is not None:
        s_x = s_x.copy()
        s_x[_amplitude_steps(amp, ctx.p["max_amplitude_step"], 1, step_floor)[keep] > 0] = -1
        if "y" in ctx.plan.axes:
            out["step_y"][r0:r1] = _amplitude_steps(amp, ctx.p["max_amplitude_step"], 0, step_floor)[keep]
    coord, counts = line_coords(
        s_x, ctx.plan.edges["x"], ctx.plan.trans["x"],
        lambda li, pi, bit: _signal(ctx, out, "x", li + r0, pi, bit),
        amplitude=lambda li, pi: take_at(out["contrast"], flat_index((h, w), li + r0, pi)),
        signal_noise=lambda li, pi: _signal_noise(ctx, out, "x", li + r0, pi),
        **_edge_params(ctx.p))
    out["coord_x"][r0:r1] = coord
    return counts


def _amplitude_steps(amp, step, axis, floor) -> np.ndarray:
    """255 where W - B changes by more than ``step`` (relative) to a neighbour along ``axis``,
    and by more than ``floor`` (DN, per pixel: what the noise alone makes it change by).

    Such a pixel straddles a depth, shading or albedo edge: its light mixes two surfaces, so
    the coordinate interpolated through its stripe is not its own (on the simulated shiny
    bracket these pixels had ~0.9 projector px RMS error, the others 0.04). Where the light
    is weak the noise alone changes W - B by a third between neighbours; without the floor a
    dim scene lost the coordinates of ~40 % of its decoded pixels to noise, not edges.
    """
    a, b = (amp[:, 1:], amp[:, :-1]) if axis == 1 else (amp[1:], amp[:-1])
    d = cv2.absdiff(a, b)
    most = np.zeros_like(amp)
    if axis == 1:
        most[:, 1:] = d
        np.maximum(most[:, :-1], d, out=most[:, :-1])
    else:
        most[1:] = d
        np.maximum(most[:-1], d, out=most[:-1])
    return cv2.compare(most, cv2.max(_scale(amp, step), floor), cv2.CMP_GT)


def _edge_params(p) -> dict:
    return {"extrapolate": p["extrapolate"], "linearize": p["linearize_edges"],
            "plateau_sigmas": float(p["n_sigma"]),
            "max_extrapolation_px": (None if p["max_extrapolation_px"] is None
                                     else float(p["max_extrapolation_px"])),
            "max_extrapolation_curvature": float(p["max_extrapolation_curvature"]),
            "max_extrapolation_reach": (None if p["max_extrapolation_reach"] is None
                                        else float(p["max_extrapolation_reach"])),
            "min_extrapolation_stripe_px": float(p["min_extrapolation_stripe_px"]),
            "max_amplitude_change": p["max_amplitude_change"], "max_jump": int(p["max_jump"]),
            "max_bend": float(p["max_interpolation_bend"])}


def _decode_rows(ctx: _Context, a0, a1):
    """Stripe indices (int16, -1 invalid) and reasons of rows [a0, a1), per axis; the white
    frame, W - B, and the noise floor of W - B's step to a neighbour (DN; None without
    ``max_amplitude_step``).

    The 5 x 5 and 3 x 3 neighbourhood tests are exact from 3 rows inside the band on.
    """
    plan, p = ctx.plan, ctx.p
    f = ctx.frames[:, a0:a1]
    code = [f[i] for i in plan.code_frames]
    white = f[plan.i_white] if plan.i_white is not None else _reduce(cv2.max, code)
    black = f[plan.i_black] if plan.i_black is not None else _reduce(cv2.min, code)
    amp = cv2.subtract(white, black)
    # one frame's noise at this pixel's level (W + B) / 2, and thresholds in DN rounded up
    # (the data are integers: d < t  <=>  d < ceil(t))
    sigma = ctx.model.sigma(cv2.addWeighted(white, 0.5, black, 0.5, 0.0, dtype=cv2.CV_32F))

    def dn(x):                                   # x: a float32 temporary, used in place
        np.minimum(x, np.iinfo(amp.dtype).max, out=x)
        return np.ceil(x, out=x).astype(amp.dtype)

    shared = np.zeros(amp.shape, np.uint8)      # SHADOW; saturation is per bit (below)
    dark = cv2.compare(amp, dn(ctx.shadow_k * sigma), cv2.CMP_LT)
    if p["penumbra"]:
        # penumbra: much darker than the brightest pixel within 2 px AND within 2 px of a
        # shadow (a dark but lit surface, e.g. at grazing incidence, is not a penumbra)
        k5 = np.ones((5, 5), np.uint8)
        local_max = cv2.dilate(amp, k5, borderType=cv2.BORDER_REPLICATE)
        penumbra = cv2.compare(amp, _scale(local_max, p["penumbra"]), cv2.CMP_LT)
        cv2.bitwise_and(penumbra, cv2.dilate(dark, k5, borderType=cv2.BORDER_REPLICATE), dst=penumbra)
        cv2.bitwise_or(dark, penumbra, dst=dark)
    np.copyto(shared, reasons.SHADOW, where=dark > 0)
    # W - B, a difference of two frames, has noise sqrt(2) sigma, and two neighbours' differ
    # by sqrt(2) times that: a step within n_sigma of 2 sigma is no edge (over the whole band)
    step_floor = dn(2.0 * p["n_sigma"] * sigma) if p["max_amplitude_step"] is not None else None
    # A shadow pixel keeps SHADOW whatever its bits read, so the codes are worked out over
    # the columns from the band's first to its last lit pixel only (on a part before a dark
    # background, ~40 % of a band); the margin holds what the 3 x 3 neighbour test reads.
    span = spans.column_span(cv2.reduce(dark, 0, cv2.REDUCE_MIN).ravel() == 0, 2)
    if span is None:
        none = {ax: np.full(amp.shape, -1, np.int16) for ax in plan.axes}
        return none, {ax: shared.copy() for ax in plan.axes}, white, amp, step_floor
    c0, c1 = span
    full_shape, f, shared = amp.shape, f[:, :, c0:c1], shared[:, c0:c1]
    white_s, black_s, amp_s, sigma = (a[:, c0:c1] for a in (white, black, amp, sigma))
    mid = None
    # unsure-bit thresholds: against the inverse the amplitude is white - black and the
    # difference has the noise of two frames; against the mid-level, half and sqrt(1.5)
    noise_inv = dn(p["n_sigma"] * math.sqrt(2.0) * sigma)
    thr_inv = cv2.max(_scale(amp_s, p["min_modulation"]), noise_inv)
    # Saturation, per bit: against its inverse a bit is still decided where one of P / I is
    # clipped and the other not (a saturated white only means the lit one is clipped); it
    # is undecidable where both are. Against (W + B) / 2, a clipped white moves the
    # reference: undecidable. Frames with no clipped pixel in the band are skipped.
    clipped_frame = [cv2.minMaxLoc(f[i])[1] >= ctx.sat for i in range(f.shape[0])]
    white_clipped = cv2.compare(white_s, ctx.sat, cv2.CMP_GE)
    s_out, r_out = {}, {}
    for ax in plan.axes:
        wide = plan.lut[ax].dtype != np.uint8
        g = [np.zeros(amp_s.shape, np.uint8), np.zeros(amp_s.shape, np.uint8)]   # low, high byte
        weak = [np.zeros(amp_s.shape, np.uint8), np.zeros(amp_s.shape, np.uint8)]
        clip = np.zeros(amp_s.shape, np.uint8)      # 255: some bit undecidable by saturation
        coarse = _coarse_bits(plan.inv[ax]) if p["min_coarse_modulation"] is not None else []
        if coarse:
            kept = np.zeros(amp_s.shape, np.uint8)  # coarse bits that keep their modulation
            half = _scale(amp_s, p["min_coarse_modulation"])
            # only where that share of W - B stands out of the noise: below, noise alone
            # takes the bits' contrast (LOW_CONTRAST tells those)
            measurable = cv2.compare(half, noise_inv, cv2.CMP_GE)
        for k, (ip, ii) in enumerate(zip(plan.pos[ax], plan.inv[ax])):
            if ii >= 0:
                ref, thr = f[ii], thr_inv
            else:
                if mid is None:               # only for bits without an inverse
                    mid = cv2.addWeighted(white_s, 0.5, black_s, 0.5, 0.0)
                    thr_mid = cv2.max(_scale(amp_s, 0.5 * p["min_modulation"]),
                                      dn(p["n_sigma"] * math.sqrt(1.5) * sigma))
                ref, thr = mid, thr_mid
            bit = 1 << (k % 8)
            cv2.bitwise_or(g[k // 8], cv2.bitwise_and(cv2.compare(f[ip], ref, cv2.CMP_GT), bit),
                           dst=g[k // 8])
            diff = cv2.absdiff(f[ip], ref)
            unsure = cv2.compare(diff, thr, cv2.CMP_LT)
            if k in coarse:
                cv2.add(kept, 1, dst=kept, mask=cv2.compare(diff, half, cv2.CMP_GE))
            both = None
            if ii < 0:
                both = white_clipped
            elif clipped_frame[ip] and clipped_frame[ii]:
                both = cv2.bitwise_and(cv2.compare(f[ip], ctx.sat, cv2.CMP_GE),
                                       cv2.compare(f[ii], ctx.sat, cv2.CMP_GE))
            if both is not None:
                cv2.bitwise_or(clip, both, dst=clip)
            cv2.bitwise_or(weak[k // 8], cv2.bitwise_and(unsure, bit), dst=weak[k // 8])
        lut = plan.lut[ax]
        if wide:
            gc = g[0].astype(np.uint16) | (g[1].astype(np.uint16) << 8)
            wk = weak[0].astype(np.uint16) | (weak[1].astype(np.uint16) << 8)
            s = cv2.LUT(gc, lut)
        else:
            wk = weak[0]
            s = cv2.LUT(g[0], lut)
        r = shared.copy()
        # a clipped bit is not "near the boundary": the pixel may lie anywhere its light
        # clips both, so even a boundary bit clipped is SATURATED
        np.copyto(r, reasons.SATURATED, where=(r == 0) & (clip > 0))
        if coarse:
            np.copyto(r, reasons.INDIRECT, where=(r == 0) & (measurable > 0)
                      & (2 * kept.astype(np.int16) < len(coarse)))
        np.copyto(r, reasons.LOW_CONTRAST, where=(r == 0) & _unsure_beyond_edges(
            s, wk, plan.edge_bits[ax], ctx.both_edges.get(ax, False)))
        np.copyto(r, reasons.OUT_OF_RANGE, where=(r == 0) & (s == np.iinfo(lut.dtype).max))
        _mark_inconsistent(s, r, ctx.tol.get(ax, 1))
        s_out[ax] = np.full(full_shape, -1, np.int16)
        r_out[ax] = np.full(full_shape, reasons.SHADOW, np.uint8)   # off the columns: shadow
        np.copyto(s_out[ax][:, c0:c1], s, where=r == 0, casting="unsafe")
        r_out[ax][:, c0:c1] = r
    return s_out, r_out, white, amp, step_floor


def _coarse_bits(inv) -> list:
    """Bit indices (0: the finest) of the coarser half of the bits that have an inverse; none
    where fewer than two bits have one (no majority to tell bounced light by)."""
    with_inverse = [k for k, i in enumerate(inv) if i >= 0]
    coarse = with_inverse[len(with_inverse) // 2:]
    return coarse if len(coarse) >= 2 else []


def _unsure_beyond_edges(s, weak, edge_bits, both: bool) -> np.ndarray:
    """True where the unsure bits are more than the boundary bits of the decoded stripe.

    Next to a boundary of stripe ``s`` the one Gray bit that changes there is unsure
    (pattern and inverse cross): flipping it gives the neighbour stripe, so the pixel is
    still within one stripe. Where stripes are narrower than the blur (``both``), a pixel
    can be near both boundaries of its stripe and both their bits unsure; any other unsure
    bit means the code cannot be trusted.
    """
    # s may be the sentinel: then no bit allowed
    allowed = cv2.LUT(s, edge_bits) if s.dtype == np.uint8 else edge_bits[s]
    extra = (weak & ~allowed) != 0
    if not both:
        extra |= (weak & (weak - 1)) != 0        # more than one unsure bit
    return extra


def _scale(a, k: float) -> np.ndarray:
    """``cv2.multiply(a, k)``: ``a * k`` rounded and saturated to ``a``'s dtype.

    For uint8, a 256-entry table of exactly that, applied with cv2.LUT: the scalar product
    takes OpenCV's slow path (~2 ms per megapixel, against 0.3 for the table).
    """
    if a.dtype == np.uint8:
        return cv2.LUT(a, _scale_table(float(k)))
    return cv2.multiply(a, float(k))


@functools.lru_cache(maxsize=16)
def _scale_table(k: float) -> np.ndarray:
    return cv2.multiply(np.arange(256, dtype=np.uint8), k).reshape(256)


def _reduce(op, arrays):
    acc = arrays[0].copy()
    for a in arrays[1:]:
        op(acc, a, dst=acc)
    return acc


def _signal(ctx: _Context, out, ax, y, x, bit):
    """Normalised pattern-minus-reference signal of Gray bit ``bit`` at pixels (y, x).

    (P - I) / (W - B) with the inverse, (P - (W + B) / 2) / ((W - B) / 2) without: about
    +-1 on the plateaus, 0 at the boundary, free of the albedo and the ambient light.
    """
    plan, frames = ctx.plan, ctx.frames                # contiguous (_check_frames)
    plane = frames.shape[1] * frames.shape[2]
    pix = flat_index(frames.shape, y, x)
    pos, inv = plan.pos[ax][bit], plan.inv[ax][bit]
    fp = take_at(frames, pos * plane + pix).astype(np.float32)
    a = take_at(out["contrast"], pix).astype(np.float32)
    has = inv >= 0
    if has.all():
        fi = take_at(frames, inv * plane + pix)
        sig = (fp - fi) / a
        white = take_at(out["white"], pix)
        hot = white >= ctx.sat
        if hot.any():
            sig[hot] = _clipped_signal(ctx, ax, y[hot], x[hot], pos[hot], inv[hot], fp[hot],
                                       fi[hot].astype(np.float32),
                                       white[hot].astype(np.float32) - a[hot])
        return sig
    ref = np.where(has, take_at(frames, np.where(has, inv, pos) * plane + pix).astype(np.float32),
                   take_at(out["white"], pix).astype(np.float32) - 0.5 * a)
    return (fp - ref) / np.where(has, a, 0.5 * a)


def _clipped_signal(ctx: _Context, ax, y, x, pos, inv, p, i, black) -> np.ndarray:
    """:func:`_signal` at pixels whose white is clipped (float32, NaN where unknown).

    A clipped white understates W - B, so the signal is normalised by ``P + I - 2 B``: P + I
    = W + B holds whatever the blur. Where one of P / I is clipped as well (the lit side of
    a boundary on a highlight), its value is ``S - other``, ``S`` the unclipped P + I of the
    pixels beside it along the code (their mean): W + B does not change over a pixel where
    the surface does not. The reconstruction must itself read at or above the clipping
    level, within the pair's noise (else the light does change there: NaN, as where both
    are clipped or neither neighbour is unclipped).
    """
    frames, sat = ctx.frames, np.float32(ctx.sat)
    plane = frames.shape[1] * frames.shape[2]
    total = p + i
    clip_p, clip_i = p >= sat, i >= sat
    one = clip_p ^ clip_i
    if one.any():
        yy, xx = y[one], x[one]
        po, io = pos[one], inv[one]
        n = frames.shape[2] if ax == "x" else frames.shape[1]
        acc = np.zeros(yy.size, np.float32)
        cnt = np.zeros(yy.size, np.float32)
        for step in (-1, 1):
            if ax == "x":
                ny, nx = yy, np.clip(xx + step, 0, n - 1)
            else:
                ny, nx = np.clip(yy + step, 0, n - 1), xx
            pix = flat_index(frames.shape, ny, nx)
            nb_p, nb_i = take_at(frames, po * plane + pix), take_at(frames, io * plane + pix)
            ok = (nb_p < sat) & (nb_i < sat)    # at a border, the pixel itself: clipped, not ok
            acc += np.where(ok, nb_p.astype(np.float32) + nb_i, 0)
            cnt += ok
        with np.errstate(invalid="ignore", divide="ignore"):
            s_nb = acc / cnt                                  # NaN: no unclipped neighbour
        seen = np.where(clip_p[one], i[one], p[one])          # the unclipped one
        rebuilt = s_nb - seen
        tol = np.float32(ctx.p["n_sigma"] * np.sqrt(2.0)) * ctx.model.sigma(0.5 * s_nb)
        total[one] = np.where(rebuilt >= sat - tol, s_nb, np.nan)
        p = np.where(clip_p & ~clip_i, total - i, p)
        i = np.where(clip_i & ~clip_p, total - p, i)
    total[clip_p & clip_i] = np.nan
    return (p - i) / (total - 2.0 * black)


def _signal_noise(ctx: _Context, out, ax, y, x):
    """Noise sigma of :func:`_signal` at pixels (y, x), from the frames' noise model.

    P - I (or P - (W + B) / 2) holds two frames' noise, about ``sqrt(2) sigma((W + B) / 2)``
    (the variance is linear in the level), over (W - B) or its half.
    """
    pix = flat_index(out["contrast"].shape, y, x)
    a = take_at(out["contrast"], pix).astype(np.float32)
    level = take_at(out["white"], pix).astype(np.float32) - 0.5 * a
    scale = 1.0 if (ctx.plan.inv[ax] >= 0).all() else 2.0
    return np.float32(np.sqrt(2.0) * scale) * ctx.model.sigma(level) / np.maximum(a, 1.0)


# -- neighbour consistency ---------------------------------------------------------------

def _neighbour_tols(ctx: _Context) -> tuple:
    """Per axis: the allowed stripe difference to the 3 x 3 median (1, more where stripes
    are under 2 px), and whether both boundary bits of a stripe may be unsure (stripes under
    2 px: see :func:`_unsure_beyond_edges`).

    From the mean stripe step between neighbours in a 64-row band in the middle of the
    image, decoded without the neighbour test and with one unsure bit at most.
    """
    given, both = ctx.p["neighbour_tol"], ctx.p["both_edges_unsure"]
    if given is not None and both is not None:
        return {ax: int(given) for ax in ctx.plan.axes}, {ax: bool(both) for ax in ctx.plan.axes}
    h = ctx.frames.shape[1]
    a0 = max(h // 2 - 32, 0)
    ctx.tol = {ax: 1 << 15 for ax in ctx.plan.axes}     # i.e. no neighbour test
    ctx.both_edges = {ax: False for ax in ctx.plan.axes}
    s = _decode_rows(ctx, a0, min(a0 + 64, h))[0]
    tols, both_edges = {}, {}
    for ax in ctx.plan.axes:
        sa = s[ax].astype(np.int32)
        if ax == "y":
            sa = sa.T
        pair = (sa[:, 1:] >= 0) & (sa[:, :-1] >= 0)
        step = np.abs(np.diff(sa, axis=1))[pair]
        mean_step = float(np.minimum(step, 8).mean()) if step.size else 0.0
        tols[ax] = int(given) if given is not None else max(1, int(math.ceil(2.0 * mean_step)))
        both_edges[ax] = bool(both) if both is not None else mean_step > 0.5
    return tols, both_edges


def _mark_inconsistent(s, r, tol: int) -> None:
    """Flag isolated outliers INCONSISTENT in ``r`` (in place); ``s``: uint8/uint16 codes.

    Outlier: differs by more than ``tol`` from the 3 x 3 median of the valid codes, or has
    fewer than two valid 8-neighbours. (The median of an uint8/uint16 map is a fast cv2
    kernel; invalid pixels enter it as 0, and a median of 0 tests nothing.)
    """
    valid = (r == 0).view(np.uint8)
    code = cv2.add(s, 1, mask=valid)            # s < sentinel here: s + 1 does not saturate
    med = cv2.medianBlur(code, 3)
    n_valid = cv2.boxFilter(valid, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    bad = cv2.bitwise_and(cv2.compare(cv2.absdiff(code, med), tol, cv2.CMP_GT),
                          cv2.compare(med, 0, cv2.CMP_GT))
    cv2.bitwise_or(bad, cv2.compare(n_valid, 3, cv2.CMP_LT), dst=bad)
    np.copyto(r, reasons.INCONSISTENT, where=(bad > 0) & (r == 0))


# -- continuous row coordinate: along image columns ------------------------------------------

def _coords_y(ctx: _Context, out):
    """Row coordinate v along columns, in bands of 256 columns (transposed: lines are columns)."""
    h, w = out["sy"].shape
    coord = np.empty((h, w), np.float32)
    chunks = [(c0, min(c0 + 256, w)) for c0 in range(0, w, 256)]

    def one(chunk):
        c0, c1 = chunk
        # cv2.transpose: a blocked transpose, several times faster than numpy's copy of .T
        s_t = cv2.transpose(out["sy"][:, c0:c1])
        if "step_y" in out:
            np.copyto(s_t, -1, where=cv2.transpose(out["step_y"][:, c0:c1]) > 0)
        c_t, counts = line_coords(
            s_t, ctx.plan.edges["y"], ctx.plan.trans["y"],
            lambda li, pi, bit: _signal(ctx, out, "y", pi, li + c0, bit),
            amplitude=lambda li, pi: take_at(out["contrast"], flat_index((h, w), pi, li + c0)),
            signal_noise=lambda li, pi: _signal_noise(ctx, out, "y", pi, li + c0),
            **_edge_params(ctx.p))
        coord[:, c0:c1] = cv2.transpose(c_t)
        return counts

    return coord, _run(one, chunks, ctx.p["threads"])


# fewer located boundaries than this tell locking from chance too poorly (evenly spread
# positions read ~0.01 px at 2000, from the histogram's own noise: 1 / sqrt(6 n))
LOCKING_MIN_BOUNDARIES = 2000


def _axis_quality(plan: _Plan, ax, r, counts, tol) -> dict:
    hist = cv2.calcHist([r], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    lit = r.size - hist[reasons.SHADOW] - hist[reasons.SATURATED]
    n_valid = int(hist[reasons.VALID])
    located = int(counts["phase_hist"].sum())   # crossings with a position (NaN signals have none)
    return {
        "mode": plan.mode[ax],
        "stripes": plan.n[ax],
        "valid_fraction_of_lit": n_valid / max(int(lit), 1),
        "coord_fraction_of_valid": (counts["interpolated"] + counts["extrapolated"]) / max(n_valid, 1),
        "extrapolated_fraction_of_valid": counts["extrapolated"] / max(n_valid, 1),
        "boundaries_located": counts["crossings"],
        "boundaries_rejected": counts["crossings_rejected"],
        "boundary_locking_px": (boundary_locking(counts["phase_hist"])
                                if located >= LOCKING_MIN_BOUNDARIES else None),
        "unmixed_boundary_share": counts["unmixed"] / max(located, 1),
        "neighbour_tol": int(tol),
        "reason_counts": {reasons.NAMES[int(c)]: int(hist[c]) for c in np.flatnonzero(hist)},
    }
