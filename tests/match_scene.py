"""A synthetic rectified rig and scene for the matching, fill and triangulation tests.

Two pinhole cameras on one rectified grid (focal ``f`` px, principal point ``(cx, cy)``,
right camera at ``(baseline, 0, 0)`` mm), a pinhole projector half-way between them, and a
scene of a tilted plane ``Z = z0 + a X + b Y`` with a rectangular plate floating in front of
it (a depth step that occludes part of the plane from the right camera and shadows part of it
from the projector). Everything is ray-cast per pixel, so the truth is exact: the left
disparity ``f * baseline / Z``, which left pixels the projector lights, which the right
camera sees. Decoded maps get Gaussian noise on the continuous coordinates, and stripe
indices follow from the noisy coordinates as a decoder would give them.
"""

from __future__ import annotations

import numpy as np

from slscan import reasons
from slscan.patterns import make_pattern_set, pattern_value, stripe_index


def _cast(ox, xs, ys, cx, cy, f, sc):
    """Ray from (ox, 0, 0) through pixel (xs, ys) into the scene: X, Y, Z (mm)."""
    dx, dy = (xs - cx) / f, (ys - cy) / f
    a, b = sc["tilt"]
    z = (sc["z0"] + a * ox) / (1 - a * dx - b * dy)
    x0, x1, y0, y1, zb = sc["plate"]
    xp, yp = ox + zb * dx, zb * dy
    on_plate = (xp >= x0) & (xp <= x1) & (yp >= y0) & (yp <= y1) & (zb < z)
    z = np.where(on_plate, zb, z)
    return ox + z * dx, z * dy, z


def scene(w=480, h=360, f=600.0, baseline=80.0, z0=500.0, tilt=(0.25, 0.1),
          plate=(-60.0, 40.0, -50.0, 40.0, 400.0), proj=(854, 480), proj_f=850.0,
          bits=(7, 7), noise=0.05, frames=False, seed=0):
    """Rectified decoded maps of both cameras and the truth.

    Returns
    -------
    dict with ``left``, ``right`` (decoded-map dicts, plus ``frames`` when asked),
    ``disparity`` (H, W) true left disparity px (NaN where no lit surface), ``lit``,
    ``seen_by_right`` (H, W) bool, ``depth`` (H, W) mm, ``points`` (H, W, 3) mm (rectified
    left frame), ``f``, ``cx``, ``cy``, ``baseline``, ``pset``, ``scene``.
    """
    rng = np.random.default_rng(seed)
    sc = {"tilt": tilt, "z0": z0, "plate": plate}
    pset = make_pattern_set(proj[0], proj[1], bits[0], bits[1])
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    pcx, pcy, pox = proj[0] / 2.0, proj[1] / 2.0, baseline / 2.0
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)

    def view(ox):
        X, Y, Z = _cast(ox, xs, ys, cx, cy, f, sc)
        u = proj_f * (X - pox) / Z + pcx
        v = proj_f * Y / Z + pcy
        _, _, zp = _cast(pox, u, v, pcx, pcy, proj_f, sc)  # what the projector lights there
        inside = (u >= 0) & (u < proj[0]) & (v >= 0) & (v < proj[1])
        lit = inside & (np.abs(zp - Z) < 1e-6 * Z)
        return X, Y, Z, u, v, lit, inside

    out = {"pset": pset, "f": f, "cx": cx, "cy": cy, "baseline": baseline, "scene": sc}
    X, Y, Z, uL, vL, litL, insideL = view(0.0)
    xr = f * (X - baseline) / Z + cx
    _, _, zr = _cast(baseline, xr, ys, cx, cy, f, sc)
    seen = (np.abs(zr - Z) < 1e-6 * Z) & (xr >= 0) & (xr <= w - 1)
    out["disparity"] = np.where(litL, f * baseline / Z, np.nan)
    out["lit"], out["seen_by_right"] = litL, seen & litL
    out["depth"] = Z
    out["points"] = np.stack([X, Y, Z], axis=-1)
    maps = []
    for ox, u, v, lit, inside in ((0.0, uL, vL, litL, insideL), (baseline,) + view(baseline)[3:]):
        u_n = u + rng.normal(0, noise, u.shape)
        v_n = v + rng.normal(0, noise, v.shape)
        ok = lit & (u_n >= 0) & (u_n < proj[0]) & (v_n >= 0) & (v_n < proj[1])
        reason = np.where(ok, reasons.VALID,
                          np.where(inside, reasons.SHADOW, reasons.OUT_OF_RANGE)).astype(np.uint8)
        col = np.where(ok, stripe_index(np.floor(np.where(ok, u_n, 0)), pset.stripe_px_x), -1)
        row = np.where(ok, stripe_index(np.floor(np.where(ok, v_n, 0)), pset.stripe_px_y), -1)
        if not pset.bits_y:  # no row code: the decoder reports no row
            row[:] = -1
            v_n[:] = np.nan
        dec = {"col_index": col.astype(np.int16), "row_index": row.astype(np.int16),
               "col_coord": np.where(ok, u_n, np.nan).astype(np.float32),
               "row_coord": np.where(ok, v_n, np.nan).astype(np.float32),
               "reason": reason, "white": np.where(lit, 220, 10).astype(np.uint8)}
        if frames:  # ideal patterns, 20-220 DN, sensor noise 2 DN
            stack = np.empty((len(pset.sequence),) + u.shape, dtype=np.uint8)
            for i, name in enumerate(pset.sequence):
                img = 20 + 200 * pattern_value(pset, name, u, v) * lit
                img += rng.normal(0, 2.0, u.shape).astype(np.float32)
                stack[i] = np.clip(img, 0, 255)
            dec["frames"] = stack
        maps.append(dec)
    out["left"], out["right"] = maps
    return out


def matchable(sc, min_disp, max_disp):
    """Left pixels a perfect matcher should match: lit, seen by the right camera, in range."""
    d = sc["disparity"]
    return sc["seen_by_right"] & (sc["left"]["reason"] == 0) & (d >= min_disp) & (d <= max_disp)
