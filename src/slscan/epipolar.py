"""Does the calibration fit the images? A check on the rectified decoded maps.

After a correct rectification a surface patch covers the same rows in both images. Every
(column stripe, row stripe) code is such a patch, lit by one block of projector pixels:
its centroid row must agree between left and right, and its centroid column must be
further right in the left image (x_left - x_right > 0 for a point in front of the rig).

How sure the centroid comparison is depends on the size of the blocks. Neighbouring codes
are grouped until a block is at least :data:`MIN_BLOCK_PX` rectified px tall and wide. The
labels reach the rectified grid by nearest pixel, so each border of a block is rounded by up
to half a pixel in each camera, and along a row boundary, which runs nearly along the
rectified rows, the rounding is much the same all across the block: averaging over its width
does not shrink it. Two rounded borders per camera and two cameras make ~0.3 px RMS (the
simulated rigs with their true calibration score 0.3-0.6 px). The rows are said to differ
when their RMS difference exceeds ``max(ROW_TOL_PX, ROW_TOL_FRACTION * row stripe height)``:
one pixel, or a tenth of one row stripe as the camera sees it, whichever is larger. One pixel
is the fine match's own allowance for rows that disagree (``row_err_px``) and ~3x that floor,
so a good rig passes and a calibration from another set-up (rows off by pixels) does not; a
tenth of a stripe is where the match starts to lose pixels at every stripe border to
row-code mismatches. How well the rows agree to a fraction of that, self-calibration
measures from sub-pixel correspondences (:mod:`slscan.selfcal`).
"""

from __future__ import annotations

import numpy as np

#: group codes until a block spans at least this many rectified pixels each way
MIN_BLOCK_PX = 8
#: rows differ when their RMS difference exceeds max(ROW_TOL_PX, ROW_TOL_FRACTION * block height)
ROW_TOL_PX = 1.0
ROW_TOL_FRACTION = 0.1
#: fewest blocks seen by both cameras for a verdict
MIN_CODES = 20
#: the decoded maps the check reads (what a caller remaps for it)
CHECKED_MAPS = ("col_index", "row_index", "reason")


def epipolar_check(left: dict, right: dict, rect: dict | None = None) -> dict:
    """Compare where the same projector code lands in the two rectified images.

    Parameters
    ----------
    left, right : dict
        Rectified decoded maps of each camera: ``col_index`` and ``row_index`` (H, W) int,
        -1 invalid; ``reason`` (H, W) uint8 (optional, non-zero pixels are left out).
    rect : dict, optional
        The rectification (``P1``, ``P2``). Its principal-point offset cx1 - cx2 is taken
        off the disparity, and the sign of ``P2[0, 3]`` gives the sign a point in front of
        the rig must have; without it a zero-disparity rectification with the right camera
        on the right is assumed.

    Returns
    -------
    check : dict
        ``ok`` bool; ``verdict`` str ('ok' or what is wrong); ``n_codes`` (blocks seen by
        both); ``rms_row_px`` and ``median_row_px`` (row_left - row_right over blocks, px);
        ``n_outliers`` (blocks more than a block height off the median row difference,
        left out of the RMS); ``median_disparity_px`` (x_left - x_right - (cx1 - cx2)); ``disparity_sign`` (+1, -1
        or 0, the sign of that median); ``positive_fraction`` (share of blocks with the
        expected sign); ``block_px`` (median height, width of a block); ``stripe_px`` (median height, width
        of one code's patch); ``group``
        (row stripes, column stripes per block); ``threshold_px``.
    """
    return compare_codes(code_summary(left), code_summary(right), rect)


def code_summary(maps: dict) -> dict:
    """One camera's part of :func:`epipolar_check`: every code's pixel count, coordinate
    sums and extent (the one pass over its pixels).

    A stage that remaps each camera in its own task summarises it there;
    :func:`compare_codes` of the two summaries is the check.

    Parameters
    ----------
    maps : dict
        As ``left`` or ``right`` of :func:`epipolar_check`.

    Returns
    -------
    dict: ``codes`` (dict of (n,) arrays, None where no pixel has both codes) and
    ``has_rows`` (some pixel has a row code).
    """
    mask = _valid(maps)
    if not mask.any():
        return {"codes": None, "has_rows": bool((np.asarray(maps["row_index"]) >= 0).any())}
    return {"codes": _code_blocks(maps, mask), "has_rows": True}


def compare_codes(left: dict, right: dict, rect: dict | None = None) -> dict:
    """:func:`epipolar_check` from the two cameras' :func:`code_summary`."""
    result = {"ok": False, "n_codes": 0, "rms_row_px": float("nan"), "median_row_px": float("nan"),
              "median_disparity_px": float("nan"), "disparity_sign": 0,
              "positive_fraction": float("nan"), "block_px": (float("nan"), float("nan")),
              "stripe_px": (float("nan"), float("nan")), "group": (1, 1),
              "threshold_px": float("nan")}
    if left["codes"] is None or right["codes"] is None:
        has_rows = left["has_rows"] or right["has_rows"]
        why = ("no row code decoded (row_index is all -1): the check needs projected row codes"
               if not has_rows else "no pixel with both a column and a row code in one of the images")
        result["verdict"] = f"cannot check: {why}"
        return result

    # block size of single codes, then codes grouped to blocks of MIN_BLOCK_PX or more
    codes_l, codes_r = left["codes"], right["codes"]
    h1 = float(np.median(codes_l["y1"] - codes_l["y0"] + 1))
    w1 = float(np.median(codes_l["x1"] - codes_l["x0"] + 1))
    group = (max(1, int(np.ceil(MIN_BLOCK_PX / h1))), max(1, int(np.ceil(MIN_BLOCK_PX / w1))))
    bl, br = _blocks(codes_l, group), _blocks(codes_r, group)
    common, il, ir = np.intersect1d(bl["label"], br["label"], return_indices=True)
    # a block cut by an occlusion or the image border in one view only has a different
    # height there; its centroid says nothing about the calibration
    same = np.abs(bl["height"][il] - br["height"][ir]) <= 1
    il, ir = il[same], ir[same]
    result["group"] = group
    result["n_codes"] = int(len(il))
    if len(il) < MIN_CODES:
        result["verdict"] = (f"cannot check: only {len(il)} code blocks are seen whole by both "
                             f"cameras (need {MIN_CODES})")
        return result

    dy = bl["cy"][il] - br["cy"][ir]
    block_h = float(np.median(bl["height"][il]))
    # A block whose centroid rows differ by more than a block from the others' is a
    # mislabel or a surface seen differently (occlusion edge), not the calibration: a
    # calibration error shifts neighbouring blocks alike.
    med = float(np.median(dy))
    keep = np.abs(dy - med) <= max(block_h, 3.0)
    result["n_outliers"] = int((~keep).sum())
    il, ir, dy = il[keep], ir[keep], dy[keep]
    offset, sign = 0.0, 1.0
    if rect is not None:
        P1, P2 = np.asarray(rect["P1"]), np.asarray(rect["P2"])
        offset = float(P1[0, 2] - P2[0, 2])
        sign = 1.0 if P2[0, 3] <= 0 else -1.0
    dx = (bl["cx"][il] - br["cx"][ir] - offset) * sign
    block_w = float(np.median(bl["width"][il]))
    threshold = max(ROW_TOL_PX, ROW_TOL_FRACTION * h1)
    rms = float(np.sqrt(np.mean(dy ** 2)))
    med_dx = float(np.median(dx))
    result.update(
        rms_row_px=rms, median_row_px=float(np.median(dy)),
        median_disparity_px=med_dx * sign, disparity_sign=int(np.sign(med_dx)),
        positive_fraction=float(np.mean(dx > 0)), block_px=(block_h, block_w), stripe_px=(h1, w1),
        threshold_px=threshold)
    problems = []
    if rms > threshold:
        problems.append(f"rows differ by {rms:.2f} px RMS (median {result['median_row_px']:+.2f} px, "
                        f"tolerance {threshold:.2f} px): the calibration does not fit these images")
    if med_dx < 0:
        problems.append(f"disparities are negative ({100 * (1 - result['positive_fraction']):.0f}% "
                        "of blocks): left and right cameras look swapped")
    result["ok"] = not problems
    result["verdict"] = "; ".join(problems) if problems else "ok"
    return result


def _valid(maps: dict) -> np.ndarray:
    valid = (np.asarray(maps["col_index"]) >= 0) & (np.asarray(maps["row_index"]) >= 0)
    if "reason" in maps:
        valid &= np.asarray(maps["reason"]) == 0
    return valid


def _code_blocks(maps: dict, mask: np.ndarray) -> dict:
    """Pixel count, coordinate sums and extent of every (column stripe, row stripe) code.

    The one pass over the pixels; :func:`_blocks` groups these small arrays. A code's
    pixels are its runs along the image rows (a stripe is several pixels wide), so the runs
    are found and sorted, not the pixels: ~5x fewer to sort at paper size, half the time.
    The sums are of integers (exact in float64 in any order): the same values as the pixels'.
    """
    mask = np.asarray(mask)
    w = mask.shape[1]
    col, row = np.asarray(maps["col_index"]), np.asarray(maps["row_index"])
    n_rows = int(row.max(where=mask, initial=0)) + 1
    key = col.astype(np.int32) * np.int32(n_rows)
    key += row                                  # < 2**30: stripe indices are int16
    key[~mask] = -1
    step = key[:, 1:] != key[:, :-1]
    first = np.empty(mask.shape, bool)      # a run starts here ...
    first[:, 0], first[:, 1:] = True, step
    last = np.empty(mask.shape, bool)       # ... and ends here
    last[:, -1], last[:, :-1] = True, step
    first &= mask
    last &= mask
    start_px = np.flatnonzero(first)
    n = np.flatnonzero(last) - start_px + 1      # runs end in the order they start
    y, x0 = np.divmod(start_px, w)
    key = key.ravel()[start_px]
    # the codes are few (stripes x stripes): a dense key, 16 bits where it fits, sorts by
    # radix (~2x faster than a 64-bit key)
    order = np.argsort(key.astype(np.uint16) if key.size and key.max() < 1 << 16 else key, kind="stable")
    key, n, y, x0 = key[order], n[order], y[order], x0[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    return {"col": key[start] // n_rows, "row": key[start] % n_rows,
            "n": np.add.reduceat(n, start),
            "sx": np.add.reduceat(n * x0 + n * (n - 1) // 2, start).astype(np.float64),
            "sy": np.add.reduceat(n * y, start).astype(np.float64),
            "x0": np.minimum.reduceat(x0, start), "x1": np.maximum.reduceat(x0 + n - 1, start),
            "y0": np.minimum.reduceat(y, start), "y1": np.maximum.reduceat(y, start)}


def _blocks(codes: dict, group) -> dict:
    """Centroid and extent of every (row group, column group) block of :func:`_code_blocks`.

    Returns
    -------
    blocks : dict of (n,) arrays
        ``label`` (sorted int64), ``cx cy`` (px), ``height width`` (px, extent + 1).
    """
    label = (codes["col"] // group[1]).astype(np.int64) * (1 << 20) + codes["row"] // group[0]
    order = np.argsort(label, kind="stable")
    label = label[order]
    start = np.flatnonzero(np.r_[True, label[1:] != label[:-1]])
    n = np.add.reduceat(codes["n"][order], start)

    def agg(ufunc, k):
        return ufunc.reduceat(codes[k][order], start)

    return {
        "label": label[start],
        "cx": agg(np.add, "sx") / n, "cy": agg(np.add, "sy") / n,
        "height": agg(np.maximum, "y1") - agg(np.minimum, "y0") + 1,
        "width": agg(np.maximum, "x1") - agg(np.minimum, "x0") + 1,
    }
