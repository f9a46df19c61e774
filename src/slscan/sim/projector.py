"""What the projector puts on a surface point: blurred pattern values at projector coordinates.

Every Gray-code frame of the format is a function of the projector column u alone (x codes)
or the row v alone (y codes), times the projector's image rectangle; white is the rectangle.
A Gaussian blur of such a frame is therefore separable: the blurred stripe profile along one
axis times the blurred rectangle edge along the other. So each frame is built once as a 1-D
profile, finely sampled from :func:`slscan.patterns.pattern_value` (each projector pixel a box),
blurred, and looked up linearly at each surface point's (u, v): exact for any blur and far
cheaper than blurring and resampling 2-D frames.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..patterns import PatternSet, parse_name, pattern_value

OVERSAMPLE = 8   # profile samples per projector pixel when blurred


def pattern_profiles(pset: PatternSet, blur_px: float) -> dict:
    """1-D profiles of every frame of ``pset`` with projector blur ``blur_px`` (sigma, px).

    Returns
    -------
    profiles : dict
        ``x``/``y``: dicts name -> (N,) float32 profile along u / v (the frame's own axis);
        ``table_x``/``table_y``: (N - 1, 2 * frames) values then steps ``p[j + 1] - p[j]`` of
        those profiles, in the order of ``names_x``/``names_y``;
        ``box_x``/``box_y``: the blurred image rectangle along u / v; ``os``, ``pad_x``,
        ``pad_y``: the sampling (sample ``j`` sits at ``(j + 0.5) / os - pad``), ``blur``.
        With no blur, ``os`` is 1 and lookups are exact per projector pixel (nearest).
    """
    os_ = OVERSAMPLE if blur_px > 0 else 1
    pad = int(np.ceil(5 * blur_px)) + 2
    out = {"os": os_, "pad": pad, "blur": float(blur_px), "x": {}, "y": {}}
    for axis, size, other in (("x", pset.width, pset.height), ("y", pset.height, pset.width)):
        t = (np.arange((size + 2 * pad) * os_) + 0.5) / os_ - pad
        mid = np.full_like(t, other / 2.0)
        uv = (t, mid) if axis == "x" else (mid, t)
        names = [n for n in pset.sequence if parse_name(n).kind == axis]
        for name in names + ["white"]:
            p = pattern_value(pset, name, *uv).astype(np.float32)
            if blur_px > 0:
                p = cv2.GaussianBlur(p[None, :], (0, 0), sigmaX=blur_px * os_, sigmaY=0,
                                     borderType=cv2.BORDER_REPLICATE)[0]
            if name == "white":
                out[f"box_{axis}"] = p
            else:
                out[axis][name] = p
        # The same profiles as one (N - 1, 2 * frames) table of values and forward steps:
        # one row gather then serves the linear lookup of every frame of this axis.
        out[f"names_{axis}"] = names
        stack = (np.stack([out[axis][n] for n in names], axis=1) if names
                 else np.zeros((len(out[f"box_{axis}"]), 0), np.float32))
        out[f"table_{axis}"] = np.ascontiguousarray(np.concatenate([stack[:-1], np.diff(stack, axis=0)], axis=1))
    return out


def lookup_weights(profiles: dict, coord, axis: str) -> tuple:
    """Interpolation indices and weights of continuous projector coordinates on a profile.

    Parameters
    ----------
    coord : ndarray of float
        u (axis 'x') or v (axis 'y'), projector px; NaN for "no point" (gives 0 light).

    Returns
    -------
    i : ndarray of intp
    w : ndarray of float32
        ``value = p[i] * (1 - w) + p[i + 1] * w``.
    """
    os_, pad = profiles["os"], profiles["pad"]
    n = len(profiles[f"box_{axis}"])
    c = np.nan_to_num(np.asarray(coord, np.float32), nan=-pad)
    if profiles["blur"] > 0:
        f = (c + pad) * os_ - 0.5
        i = np.floor(f)
        w = (f - i).astype(np.float32)
    else:
        i = np.floor(c + pad)
        w = np.zeros(c.shape, np.float32)
    i = np.clip(i, 0, n - 2).astype(np.intp)
    return i, w


def sample(profile: np.ndarray, i: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Profile value at lookup ``(i, w)`` from :func:`lookup_weights` (float32)."""
    a = profile[i]
    return a + (profile[i + 1] - a) * w
