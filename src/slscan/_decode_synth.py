"""Synthetic camera views of a pattern set with a known camera -> projector mapping.

Private helper for the decode tests and bench (``tests/test_decode.py``,
``bench/decode.py``): no geometry, just a smooth map from camera pixel to projector
coordinate, rendered the way a camera sees it (area-sampled, blurred, albedo, ambient,
noise, a shadow and a saturated patch), so that the decoder can be checked against truth.
"""

from __future__ import annotations

import cv2
import numpy as np

from .patterns import PatternSet, pattern_value, render_frames


def projector_map(h: int, w: int, u_range=(40.0, 800.0), v_range=(30.0, 450.0),
                  shear: float = 0.04, curve: float = 0.03):
    """A smooth camera -> projector mapping, as two functions of camera (x, y) in px.

    ``u`` spans ``u_range`` across the image width (plus a shear with y and a quadratic
    bow), ``v`` spans ``v_range`` down the image (plus shear with x and a bow).
    """
    du = (u_range[1] - u_range[0]) / w
    dv = (v_range[1] - v_range[0]) / h

    def u_of(x, y):
        xn, yn = x / w - 0.5, y / h - 0.5
        return u_range[0] + du * (x + shear * y + curve * w * (xn * xn + 0.5 * yn * yn))

    def v_of(x, y):
        xn, yn = x / w - 0.5, y / h - 0.5
        return v_range[0] + dv * (y - shear * x + curve * h * (0.5 * xn * xn + yn * yn))

    return u_of, v_of


def render_views(pset: PatternSet, h: int = 240, w: int = 320, *, supersample: int = 4,
                 blur_px: float = 0.8, gain: float = 180.0, ambient: float = 12.0,
                 noise_dn: float = 1.5, shadow_box=None, bright_box=None,
                 bright_albedo: float = 2.5, u_range=(40.0, 800.0), v_range=(30.0, 450.0), dtype=np.uint8,
                 seed: int = 0) -> dict:
    """Render every frame of ``pset.sequence`` as a camera would see it.

    Parameters
    ----------
    pset : PatternSet
    h, w : int
        Camera image size in px.
    supersample : int
        ``supersample**2`` samples per camera pixel (anti-aliasing: pixel area average).
    blur_px : float
        Gaussian blur sigma in camera px applied to the projected light (the "fog").
    gain, ambient, noise_dn : float
        Lit white level (DN, before albedo), ambient light (DN) and noise sigma (DN).
    shadow_box, bright_box : (y0, y1, x0, x1) or None
        A region the projector does not light, and one whose albedo saturates the sensor.
    bright_albedo : float
        The albedo of ``bright_box`` (elsewhere ~0.75; 1 is lit at ``ambient + gain``).
    dtype : numpy dtype
        uint8 or uint16 (uint16 images are scaled by 16: a 12-bit sensor).

    Returns
    -------
    dict with ``frames`` (F, h, w) dtype, ``u``, ``v`` (h, w) float64 true projector
    coordinates at pixel centres, ``lit`` (h, w) bool, ``saturated`` (h, w) bool.
    """
    rng = np.random.default_rng(seed)
    u_of, v_of = projector_map(h, w, u_range, v_range)
    # n-rooks sampling: supersample**2 samples per pixel with distinct x and distinct y
    # offsets, so that an edge's area coverage is resolved to 1/n along both axes
    n = supersample * supersample
    ox = (np.arange(n) + 0.5) / n - 0.5
    oy = (((np.arange(n) * (2 * supersample + 1)) % n) + 0.5) / n - 0.5
    # render with a margin and crop, so that the blur sees real light beyond the borders
    m = int(np.ceil(4 * blur_px)) if blur_px > 0 else 0
    ygrid = np.arange(-m, h + m)[:, None, None] + oy[None, None, :] + np.zeros((1, w + 2 * m, 1))
    xgrid = np.arange(-m, w + m)[None, :, None] + ox[None, None, :] + np.zeros((h + 2 * m, 1, 1))
    us, vs = u_of(xgrid, ygrid), v_of(xgrid, ygrid)
    yc, xc = np.mgrid[0:h, 0:w].astype(np.float64)
    lit = np.ones((h + 2 * m, w + 2 * m), bool)
    if shadow_box is not None:
        y0, y1, x0, x1 = shadow_box
        lit[m + y0:m + y1, m + x0:m + x1] = False
    # albedo: smooth variation plus fine texture, so that crossings see albedo changes
    albedo = 0.75 + 0.2 * np.sin(xc / 23.0) * np.cos(yc / 31.0) + 0.04 * rng.standard_normal((h, w))
    albedo = cv2.GaussianBlur(albedo, (0, 0), 0.7)
    if bright_box is not None:
        y0, y1, x0, x1 = bright_box
        albedo[y0:y1, x0:x1] = bright_albedo
    scale = 16.0 if np.dtype(dtype) == np.uint16 else 1.0
    top = 4095.0 if np.dtype(dtype) == np.uint16 else 255.0
    frames = []
    for name in pset.sequence:
        light = pattern_value(pset, name, us, vs).mean(axis=2)
        light = cv2.GaussianBlur(light * lit, (0, 0), blur_px) if blur_px > 0 else light * lit
        light = light[m:m + h, m:m + w]
        img = (ambient + gain * albedo * light) * scale
        img = img + noise_dn * scale * rng.standard_normal((h, w))
        frames.append(np.clip(np.rint(img), 0, top).astype(dtype))
    frames = np.stack(frames)
    saturated = (ambient + gain * albedo) * scale >= top
    return {"frames": frames, "u": u_of(xc, yc), "v": v_of(xc, yc), "lit": lit[m:m + h, m:m + w],
            "saturated": saturated}


def remap_views(pset: PatternSet, h: int, w: int, *, blur_px: float = 2.0, gain: float = 180.0,
                ambient: float = 12.0, noise_dn: float = 1.5, seed: int = 0,
                u_range=(20.0, 834.0), v_range=(15.0, 465.0)) -> np.ndarray:
    """Fast, approximate views for speed tests at full camera resolution.

    Each projector image is looked up through the mapping (cv2.remap, bilinear), blurred
    and noised; accurate enough for timing, not for accuracy figures.

    Returns
    -------
    frames : (F, h, w) uint8
    """
    rng = np.random.default_rng(seed)
    u_of, v_of = projector_map(h, w, u_range, v_range)
    yc, xc = np.mgrid[0:h, 0:w].astype(np.float32)
    map_u = (u_of(xc, yc) - 0.5).astype(np.float32)      # projector pixel i has centre i + 0.5
    map_v = (v_of(xc, yc) - 0.5).astype(np.float32)
    del yc, xc
    albedo = (0.8 + 0.15 * np.sin(np.arange(w, dtype=np.float32) / 37.0))[None, :]
    images = render_frames(pset)
    frames = np.empty((len(pset.sequence), h, w), np.uint8)
    noise = np.empty((h, w), np.float32)
    for i, name in enumerate(pset.sequence):
        light = cv2.remap(images[name].astype(np.float32) / 255.0, map_u, map_v, cv2.INTER_LINEAR)
        light = cv2.GaussianBlur(light, (0, 0), blur_px)
        noise[:] = rng.standard_normal((h, w), dtype=np.float32)
        img = ambient + gain * albedo * light + noise_dn * noise
        frames[i] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return frames
