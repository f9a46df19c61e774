"""The columns a band of an image has data in: per-pixel work skips the background.

A part before a dark background often leaves most of a view without a code (on the
simulated paper-size vessel ~60 % of a 256-row band). The per-pixel steps of decode, match
and triangulation work on the columns from a band's first to its last pixel with data,
widened by what a step reads beside a pixel, and give the same bytes as over the whole width.
"""

from __future__ import annotations

import numpy as np


def column_span(hit: np.ndarray, margin: int = 0):
    """The columns from the first to the last hit, widened within the image.

    Parameters
    ----------
    hit : (N,) bool
        Per column: whether it holds data (e.g. ``mask.any(axis=0)`` over a band's rows).
    margin : int
        Columns added on each side (clipped to ``0 .. N``).

    Returns
    -------
    (c0, c1) : tuple of int, or None
        The columns ``c0 .. c1 - 1``; None where ``hit`` has none.
    """
    at = np.flatnonzero(hit)
    if at.size == 0:
        return None
    return max(int(at[0]) - margin, 0), min(int(at[-1]) + 1 + margin, hit.size)
