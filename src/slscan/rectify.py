"""Rectification: make epipolar lines image rows, and carry decoded maps onto that grid.

The rectified grid ("rect") has the left camera's raw size; ``P1``/``P2`` share one focal length and,
for a near-parallel rig, one principal point (``CALIB_ZERO_DISPARITY``), so disparity =
x_left - x_right and depth Z = -P2[0, 3] / disparity. A converging rig gets principal
points cx1 != cx2 instead (see :func:`rectification`): then Z = -P2[0, 3] / (disparity -
(cx1 - cx2)), which ``Q`` encodes. The maps are rect -> raw lookups (for every rectified pixel, where
to read the raw image), as ``cv2.remap`` wants them.

Decoded maps are remapped with exact float32 bilinear weights rather than ``cv2.remap``'s
bilinear mode, whose fixed-point weights (1/32 px) would add a few thousandths of a pixel to
the disparity, and so that an interpolated coordinate never blends a valid pixel with an
invalid one; ``cv2.remap`` only fetches the four neighbours (nearest mode at integer
positions, which is exact and multithreaded).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from . import reasons, spans
from .calibrate import camera_size

_RECT_KEYS = ("R1", "R2", "P1", "P2", "Q")


def rectification(calib: dict, alpha: float = -1.0, zero_disparity: bool | None = None) -> dict:
    """Rectifying rotations and projections of a stereo calibration (``cv2.stereoRectify``).

    Parameters
    ----------
    calib : dict
        ``K1 D1 K2 D2 R T image_size`` and, for a right camera of another size,
        ``image_size_right`` (see :mod:`slscan.calibrate`).
    alpha : float
        OpenCV's free scaling. -1 (default) keeps the cameras' focal length, so a rectified
        pixel is about a raw pixel; 0 zooms until no rectified pixel lies outside either
        raw image (strong distortion makes that a large zoom), 1 shrinks until every raw
        pixel is kept.
    zero_disparity : bool or None
        True: one principal point for both views (``CALIB_ZERO_DISPARITY``), so disparity
        is f * b / Z. False: OpenCV shifts the principal points apart (cx1 != cx2) to keep
        both views on the grid; disparity then carries the constant offset cx1 - cx2 (``Q``
        accounts for it). None (default): zero disparity only for a nearly parallel rig, where
        it puts the two raw image centres within 5 % of the width of each other on the
        rectified grid. A converging rig's views would otherwise slide off the grid by half
        that gap each: the simulated paper rig (14 deg) puts them ~600 px apart on a 1280 px
        grid, cutting off the ends of a centred part; the GSoC statue rig (25 deg), 1336 px.

    Returns
    -------
    rect : dict
        ``R1 R2`` (3, 3) float64, ``P1 P2`` (3, 4) float64 px, ``Q`` (4, 4) float64,
        ``roi1 roi2`` (x, y, w, h) int: the all-valid part of each rectified image,
        ``rect_size`` (w, h): the rectified grid, the left camera's raw size or, for a rig
        whose cameras stand above each other, that size turned (see :func:`_turn_upright`);
        ``turned`` (bool): whether it was turned (a square grid's size does not tell).
    """
    T = np.asarray(calib["T"], np.float64).ravel()
    vertical = abs(T[1]) > abs(T[0])
    size = camera_size(calib, "left")
    K1, D1, K2, D2 = (_f64(calib[k]) for k in ("K1", "D1", "K2", "D2"))
    # stereoRectify takes one image size. A right camera of another size is handed over as
    # the same camera resampled to the left's size (its pixel axes scaled, so its image's
    # corners stay its corners): that picks the grid's focal length and centres the views as
    # for two cameras of one size. R2, P2 hold for the real camera too; only K2 differs.
    right = camera_size(calib, "right")
    K2_as_left = np.diag([size[0] / right[0], size[1] / right[1], 1.0]) @ K2

    def rectify(flags):
        return cv2.stereoRectify(K1, D1, K2_as_left, D2, size, _f64(calib["R"]), T.reshape(3, 1),
                                 flags=flags, alpha=float(alpha), newImageSize=size)

    res = rectify(cv2.CALIB_ZERO_DISPARITY)
    if zero_disparity is None:
        along = 1 if vertical else 0          # the baseline's image axis

        def centre(cam_size, K, D, Rk, Pk):     # a raw image centre's place on the grid
            w, h = cam_size
            return cv2.undistortPoints(np.array([[[(w - 1) / 2, (h - 1) / 2]]]), K, D, R=Rk, P=Pk).ravel()

        xl = centre(size, K1, D1, res[0], res[2])[along]
        xr = centre(right, K2, D2, res[1], res[3])[along]
        zero_disparity = abs(xl - xr) <= 0.05 * size[along]
    if not zero_disparity:
        res = rectify(0)
    R1, R2, P1, P2, Q, roi1, roi2 = res
    rect = {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q,
            "roi1": tuple(int(v) for v in roi1), "roi2": tuple(int(v) for v in roi2),
            "rect_size": size, "turned": False}
    return _turn_upright(rect) if vertical else rect


def _turn_upright(rect: dict) -> dict:
    """A vertical rig's rectification turned by 90 deg about the optical axis.

    OpenCV rectifies cameras that stand above each other onto common *columns*
    (``P2[1, 3] != 0``); slscan matches along rows. Turning both rectified views by 90 deg
    (the sense that puts the second camera on the right: ``P2[0, 3] < 0``) makes the columns
    rows, with the same focal length and pixels; the grid's width and height swap. ``R1``
    and ``R2`` carry the turn, so points still come back into each camera's own frame, and
    every later stage sees a side-by-side rig.
    """
    w, h = rect["rect_size"]
    s = -1.0 if rect["P2"][1, 3] > 0 else 1.0
    turn = np.array([[0.0, s, 0.0], [-s, 0.0, 0.0], [0.0, 0.0, 1.0]])

    def principal(P):
        cx, cy = P[0, 2], P[1, 2]
        return (cy, (w - 1) - cx) if s > 0 else ((h - 1) - cy, cx)

    def roi(r):
        x, y, rw, rh = r
        return (y, w - (x + rw), rh, rw) if s > 0 else (h - (y + rh), x, rh, rw)

    f = float(rect["P1"][0, 0])
    out = {"R1": turn @ rect["R1"], "R2": turn @ rect["R2"], "rect_size": (h, w), "turned": True,
           "roi1": tuple(int(v) for v in roi(rect["roi1"])),
           "roi2": tuple(int(v) for v in roi(rect["roi2"]))}
    for k in ("P1", "P2"):
        cx, cy = principal(rect[k])
        P = np.zeros((3, 4))
        P[0, 0] = P[1, 1] = f
        P[:, 2] = (cx, cy, 1.0)
        P[0, 3] = s * rect[k][1, 3]
        out[k] = P
    tx = out["P2"][0, 3] / f
    cx1, cy1, cx2 = out["P1"][0, 2], out["P1"][1, 2], out["P2"][0, 2]
    out["Q"] = np.array([[1.0, 0.0, 0.0, -cx1], [0.0, 1.0, 0.0, -cy1], [0.0, 0.0, 0.0, f],
                         [0.0, 0.0, -1.0 / tx, (cx1 - cx2) / tx]])
    return out


def rectify_maps(calib: dict) -> tuple:
    """Rect -> raw lookup maps of both cameras.

    Parameters
    ----------
    calib : dict
        A calibration; its ``R1 R2 P1 P2`` are used when present, else computed with
        :func:`rectification` (default alpha).

    Returns
    -------
    left_map_x, left_map_y, right_map_x, right_map_y : (H, W) float32, raw px
        For rectified pixel (y, x), the raw pixel to read (pixel centres at integers).
    """
    rect = calib if all(k in calib for k in _RECT_KEYS) else {**calib, **rectification(calib)}
    # side by side: a stage's process gives OpenCV one thread (slscan.parallel), and a
    # paper-size camera's maps take ~90 ms on it, in the calibrate stage's serial start
    with ThreadPoolExecutor(2) as pool:
        left, right = pool.map(camera_maps, (rect, rect), ("left", "right"))
    return left + right


def camera_maps(calib: dict, camera: str) -> tuple:
    """Rect -> raw lookup maps of one camera (what :func:`rectify_maps` gives for it).

    Parameters
    ----------
    calib : dict
        A calibration with its rectification: ``K1 D1 R1 P1`` (left) or ``K2 D2 R2 P2``
        (right), and ``image_size`` (w, h) (or the rectified ``rect_size``, where given).
    camera : {'left', 'right'}

    Returns
    -------
    map_x, map_y : (H, W) float32, raw px
        For rectified pixel (y, x), the raw pixel to read (pixel centres at integers).
        ``cv2.initUndistortRectifyMap`` of the same matrices gives the same bytes, so a
        stage rebuilds them (~90 ms a paper-size camera on one thread) rather than storing
        85 MB.
    """
    if camera not in ("left", "right"):
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
    k = "1" if camera == "left" else "2"
    size = tuple(int(v) for v in calib.get("rect_size") or calib["image_size"])
    return tuple(cv2.initUndistortRectifyMap(_f64(calib["K" + k]), _f64(calib["D" + k]),
                                             _f64(calib["R" + k]), _f64(calib["P" + k]),
                                             size, cv2.CV_32FC1))


def rect_lookup(map_x: np.ndarray, map_y: np.ndarray, raw_shape) -> "_Sampler":
    """One camera's rect -> raw lookup, for :func:`remap_decoded`.

    Building it (the valid region, the nearest-pixel map) costs about as much as remapping
    a camera's labels; a stage that remaps many poses with one calibration builds it once
    per camera.

    Parameters
    ----------
    map_x, map_y : (H, W) float32
        Rect -> raw lookup from :func:`rectify_maps`.
    raw_shape : (H_raw, W_raw)
        The camera's raw grid.
    """
    return _Sampler(np.asarray(map_x, np.float32), np.asarray(map_y, np.float32), raw_shape)


def remap_decoded(decoded: dict, map_x: np.ndarray, map_y: np.ndarray,
                  nearest: tuple = (), lookup=None, add_reason: bool = True) -> dict:
    """Carry one camera's decoded maps from its raw grid onto the rectified grid.

    Parameters
    ----------
    decoded : dict of name -> (..., H_raw, W_raw) ndarray
        Decoded maps (see :mod:`slscan.decode`). How each is resampled follows its dtype
        and name:

        * float: bilinear (never a blend of a valid and an invalid pixel). Where one of the
          4 raw neighbours with a non-zero weight is NaN, the nearest raw pixel's value plus
          its gradient (to its valid neighbours) times the sample's offset, at most 0.5 px:
          first order, like bilinear, so a region's edge pixels keep their coordinates. NaN
          where the nearest raw pixel is NaN, and outside the raw image.
        * ``reason`` (or a name ending in ``_reason``): nearest; ``OUTSIDE_VIEW`` outside.
        * signed integers (stripe indices, labels): nearest; -1 outside.
        * bool: nearest; False outside.
        * unsigned integers (images such as ``white``): bilinear, rounded (``cv2.remap``'s
          1/32 px weights: a gray level, not a measurement); 0 outside.

        Entries that are not arrays pass through unchanged.
    map_x, map_y : (H, W) float32
        Rect -> raw lookup from :func:`rectify_maps`.
    nearest : tuple of str
        Names of further unsigned-integer arrays to resample nearest (labels, not images).
    lookup : optional
        :func:`rect_lookup` of these maps and this raw grid, when the caller keeps one.
    add_reason : bool
        Add a ``reason`` array (VALID / OUTSIDE_VIEW) when ``decoded`` has none (default);
        False for a caller that remaps a camera's maps a few at a time.

    Returns
    -------
    rectified : dict
        The same names on the (H, W) rectified grid, same dtypes (and the added ``reason``).
    """
    map_x = np.asarray(map_x, np.float32)    # cv2's map type; float64 would only be cast back
    map_y = np.asarray(map_y, np.float32)
    if map_x.shape != map_y.shape or map_x.ndim != 2:
        raise ValueError(f"map_x {map_x.shape} and map_y {map_y.shape} must be one (H, W) shape")
    raw_shape = next((v.shape[-2:] for v in decoded.values() if isinstance(v, np.ndarray)), None)
    if raw_shape is None:
        raise ValueError("decoded holds no arrays to remap")
    if lookup is not None and (lookup.shape != map_x.shape or lookup.raw_shape != tuple(raw_shape)):
        raise ValueError(f"lookup is for a {lookup.raw_shape} raw grid and {lookup.shape} maps, not "
                         f"{tuple(raw_shape)} and {map_x.shape}")
    for name, value in decoded.items():
        if isinstance(value, np.ndarray) and value.shape[-2:] != raw_shape:
            raise ValueError(f"decoded[{name!r}] is {value.shape[-2:]} but the other maps are "
                             f"{raw_shape}: all maps of one camera share its raw grid")
    s = lookup if lookup is not None else _Sampler(map_x, map_y, raw_shape)
    # the float maps blended together: each band's weights are built once for all of them
    floats = [name for name, value in decoded.items() if isinstance(value, np.ndarray)
              and value.dtype.kind == "f" and not (name == "reason" or name.endswith("_reason"))]
    blended = dict(zip(floats, s.bilinear_arrays([decoded[name] for name in floats])))
    out = {}
    for name, value in decoded.items():
        if not isinstance(value, np.ndarray):
            out[name] = value
            continue
        kind = value.dtype.kind
        if name == "reason" or name.endswith("_reason"):
            out[name] = s.nearest(value, reasons.OUTSIDE_VIEW)
        elif kind == "f":
            out[name] = blended.pop(name).astype(value.dtype, copy=False)
        elif kind == "b":
            out[name] = s.nearest(value, False)
        elif kind == "i" or (kind == "u" and name in nearest):
            out[name] = s.nearest(value, -1 if kind == "i" else 0)
        elif kind == "u":
            out[name] = s.image(value)
        else:
            raise ValueError(f"decoded[{name!r}] has dtype {value.dtype}, which cannot be remapped")
    if add_reason and "reason" not in out:
        out["reason"] = np.where(s.inside, reasons.VALID, reasons.OUTSIDE_VIEW).astype(np.uint8)
    return out


def remap_stack(frames: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Rectify a stack of frames (for the paper mode's SSD match).

    Parameters
    ----------
    frames : (F, H_raw, W_raw) uint8 or uint16
    map_x, map_y : (H, W) float32
        Rect -> raw lookup from :func:`rectify_maps`.

    Returns
    -------
    rectified : (F, H, W), dtype of ``frames``
        Bilinear (``cv2.remap``); 0 outside the raw image.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise ValueError(f"frames must be (F, H, W), got shape {frames.shape}")
    mx = np.asarray(map_x, np.float32)
    my = np.asarray(map_y, np.float32)
    return np.stack([cv2.remap(f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0) for f in frames])


def truth_disparity(depth_raw: np.ndarray, calib: dict) -> np.ndarray:
    """Disparity on the rectified grid from a depth map on the raw left grid (for benches).

    Parameters
    ----------
    depth_raw : (H, W) float
        Left camera Z in mm at each raw left pixel, NaN where no surface.
    calib : dict
        Calibration with rectification (``R1 P1 P2``; computed when absent).

    Returns
    -------
    disparity : (H, W) float32, px
        x_left - x_right on the rectified grid; NaN where there is no surface or the depth's
        four raw neighbours are not all known. At depth steps the bilinear depth blends the
        two sides over one pixel.
    """
    rect = calib if all(k in calib for k in _RECT_KEYS) else {**calib, **rectification(calib)}
    lx, ly, _, _ = rectify_maps(rect)
    z_raw = _Sampler(lx, ly, depth_raw.shape).bilinear(
        np.asarray(depth_raw, np.float64))
    P1, P2, R1 = _f64(rect["P1"]), _f64(rect["P2"]), _f64(rect["R1"])
    h, w = lx.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ray = np.stack([(x - P1[0, 2]) / P1[0, 0], (y - P1[1, 2]) / P1[1, 1], np.ones_like(x)], -1)
    # the raw depth is Z in the original left frame: scale the rectified ray to match it
    z_rect = z_raw / (ray @ R1[:, 2])
    return (P1[0, 2] - P2[0, 2] - P2[0, 3] / z_rect).astype(np.float32)


# -- resampling kernel -------------------------------------------------------------------------

# Successive one-sided slopes at a region's edge may differ by this share of the larger one for
# the slope to be carried half a pixel on: the extrapolation then errs by at most ~0.1 of a
# pixel's step of the map (0.375 * 0.25), against noise-driven slope differences of ~10-25 %.
_EDGE_LINEARITY = 0.25
# rect rows per band of the bilinear blend (its corner maps and weights, ~0.5 MB a plane at
# paper width, stay in the CPU cache)
_BAND_ROWS = 32


class _Sampler:
    """One rect -> raw lookup: its nearest-pixel map, and its bilinear samples band by band.

    The neighbours are fetched with ``cv2.remap`` at exact integer positions (nearest
    neighbour, so no fixed-point weights; far faster than numpy's gather, which serves only
    images beyond cv2's 32767 px), and blended with exact float32 weights here. A neighbour
    that gets no weight (an exact pixel position, or the last row/column) is fetched from
    its weighted partner instead, so a NaN there cannot poison the result.
    """

    def __init__(self, map_x: np.ndarray, map_y: np.ndarray, raw_shape):
        h, w = (int(v) for v in raw_shape)
        if h < 2 or w < 2:
            raise ValueError(f"raw grid {h} x {w} is too small to interpolate")
        # inside: all four bilinear neighbours exist (a NaN map entry compares False)
        mx = np.asarray(map_x, np.float32)
        my = np.asarray(map_y, np.float32)
        self.inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
        self._outside = ~self.inside
        # the maps as given (not copied): every use reads them where they are inside, or
        # masks the outside afterwards (a band's bilinear corners mask it as they go)
        self.map_x, self.map_y = mx, my
        self.shape = mx.shape
        self.raw_shape = (h, w)
        if max(h, w) < 2 ** 15:
            # cv2's integer maps (int16 pairs), rounded half to even as np.rint, in one pass
            self.nearest_map = cv2.convertMaps(mx, my, cv2.CV_16SC2, nninterpolation=True)[0]
            self.nearest_map[self._outside] = -1
        else:                   # beyond cv2.remap's reach: int32 positions for numpy's gather
            self.nearest_map = _xy_map(*(np.rint(np.where(self.inside, m, np.float32(0))).astype(np.int32)
                                         for m in (mx, my)), self._outside)

    def _parts(self, r0: int, r1: int, c0: int = 0, c1: int | None = None) -> tuple:
        """(corners, weights) of the bilinear samples of rect rows [r0, r1), columns [c0, c1).

        Built per band of rows and dropped: a whole grid's four corner maps and four weight
        planes are ~32 bytes a pixel (a third of a GB a paper-size camera) that would have
        to be kept for every pose, or built through memory each time; a band's stay in the
        CPU cache. The same float32 operations on every pixel: the same bytes. A corner is
        a pair of integer-valued float32 maps (cv2.remap's nearest mode reads them exactly);
        outside the raw image they point at pixel (0, 0) and the caller masks the result.
        """
        h, w = self.raw_shape
        cols = slice(c0, c1)
        inside = self.inside[r0:r1, cols]
        x = np.where(inside, self.map_x[r0:r1, cols], np.float32(0))
        y = np.where(inside, self.map_y[r0:r1, cols], np.float32(0))
        # x, y >= 0 here; the last column/row is clipped so that x0 + 1 exists
        x0 = np.minimum(np.floor(x), np.float32(w - 2))
        y0 = np.minimum(np.floor(y), np.float32(h - 2))
        fx, fy = x - x0, y - y0
        gx, gy = 1 - fx, 1 - fy
        weights = [gx * gy, fx * gy, gx * fy, fx * fy]
        # fx == 1 only on the last column (x0 is clipped): the weighted neighbour is x0 + 1
        lo_x, hi_x = x0 + (fx >= 1), x0 + (fx > 0)
        lo_y, hi_y = y0 + (fy >= 1), y0 + (fy > 0)
        return [(lo_x, lo_y), (hi_x, lo_y), (lo_x, hi_y), (hi_x, hi_y)], weights

    def bilinear(self, img: np.ndarray) -> np.ndarray:
        """float32 on the rect grid; NaN outside or where a weighted neighbour is NaN."""
        return self.bilinear_arrays([img])[0]

    def bilinear_arrays(self, imgs: list) -> list:
        """:meth:`bilinear` of several (..., H_raw, W_raw) arrays, each band's weights built once."""
        arrays = [np.asarray(a) for a in imgs]
        planes = [np.ascontiguousarray(pl, dtype=np.float32)
                  for a in arrays for pl in a.reshape((-1,) + a.shape[-2:])]
        if not planes:          # nothing to blend: no band weights to build
            return []
        # A sample whose nearest raw pixel is NaN (or that lies outside) is NaN: that pixel
        # is one of its weighted neighbours, and it gets no first-order value either. Each
        # band is blended only between the first and the last column where some plane's
        # nearest pixel is finite: the background, often most of a view, costs nothing.
        near_ok = [np.isfinite(_fetch(plane, self.nearest_map, np.nan)) for plane in planes]
        any_ok = np.logical_or.reduce(near_ok)
        outs = [np.full(self.shape, np.nan, np.float32) for _ in planes]
        for r0 in range(0, self.shape[0], _BAND_ROWS):
            r1 = min(r0 + _BAND_ROWS, self.shape[0])
            span = spans.column_span(any_ok[r0:r1].any(axis=0))
            if span is None:
                continue
            c0, c1 = span
            corners, weights = self._parts(r0, r1, c0, c1)
            for plane, out in zip(planes, outs):
                band = np.zeros((r1 - r0, c1 - c0), np.float32)
                for (cx, cy), wgt in zip(corners, weights):
                    band += wgt * _fetch_at(plane, cx, cy)
                out[r0:r1, c0:c1] = band
        for plane, out, ok in zip(planes, outs, near_ok):
            out[self._outside] = np.nan
            # Only samples whose nearest raw pixel is valid can get a first-order value: the
            # rest (the background, shadows) would cost the gradient work for nothing.
            gap = np.isnan(out)
            gap &= ok
            if gap.any():
                out[gap] = self._first_order(plane, gap)
        result, k = [], 0
        for a in arrays:
            n = int(np.prod(a.shape[:-2], dtype=np.int64))
            result.append(np.stack(outs[k:k + n]).reshape(a.shape[:-2] + self.shape) if a.ndim > 2 else outs[k])
            k += n
        return result

    def image(self, img: np.ndarray) -> np.ndarray:
        """An unsigned-integer image, bilinear and rounded; 0 outside (``img``'s dtype)."""
        if self.nearest_map.dtype != np.int16 or img.dtype.itemsize > 2:   # beyond cv2's reach
            info = np.iinfo(img.dtype)
            blend = np.nan_to_num(self.bilinear(img), nan=0.0)
            return np.clip(np.rint(blend), info.min, info.max).astype(img.dtype)

        def plane(p):
            r = cv2.remap(p, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)
            r[self._outside] = 0
            return r
        return _per_plane(img, img.dtype, plane)

    def nearest(self, img: np.ndarray, fill) -> np.ndarray:
        """``img``'s dtype on the rect grid; ``fill`` outside."""
        if img.dtype == bool:
            return self.nearest(img.view(np.uint8), int(fill)).view(bool)
        return _per_plane(img, img.dtype, lambda plane: _fetch(plane, self.nearest_map, fill))

    def _first_order(self, plane, gap):
        """Values at the ``gap`` samples, from their nearest raw pixel and its gradient.

        At the edge of a decoded region (a silhouette, a shadow, a rejected pixel) one of the
        four bilinear neighbours is NaN although the sample lies within the footprint of a
        valid raw pixel (at most 0.5 px from its centre). There the value is that pixel's plus
        its gradient times the offset: exact for a locally linear map, as bilinear is. Each
        axis's derivative is the difference to the valid neighbour on the sample's side, else
        the slope from the other side where the two pixels behind agree on it (locally
        linear); a sample whose nearest pixel is NaN, or without such a slope along an axis
        (a 1- or 2-px sliver, a mixed pixel, a bend), stays NaN.
        """
        h, w = self.raw_shape
        ny, nx = (self.nearest_map[..., k][gap].astype(np.intp) for k in (1, 0))
        dx, dy = self.map_x[gap] - nx, self.map_y[gap] - ny
        value = plane[ny, nx]

        def derivative(along_x, offset):
            step = np.where(offset >= 0, 1, -1)

            def at(k):                               # the value k steps towards the sample
                yy, xx = (ny, nx + k * step) if along_x else (ny + k * step, nx)
                ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
                return np.where(ok, plane[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], np.nan)

            fwd, bwd, bwd2 = at(1), at(-1), at(-2)
            inward, beyond = value - bwd, bwd - bwd2
            # Towards the sample there is no valid pixel: carry the slope from behind only where
            # the map is locally linear (two successive slopes within _EDGE_LINEARITY of each
            # other). A mixed pixel at a depth edge, or a bend, breaks that and stays NaN.
            linear = np.abs(inward - beyond) <= _EDGE_LINEARITY * np.maximum(np.abs(inward), np.abs(beyond))
            slope = step * np.where(np.isfinite(fwd), fwd - value, np.where(linear, inward, np.nan))
            return np.where(offset == 0, np.float32(0), slope)   # on the pixel: no slope needed

        with np.errstate(invalid="ignore"):
            return value + derivative(True, dx) * dx + derivative(False, dy) * dy


def _xy_map(x, y, outside) -> np.ndarray:
    """(H, W, 2) map of integer positions for cv2.remap; -1 (the constant border) outside."""
    xy = np.empty(x.shape + (2,), x.dtype)
    for k, v in enumerate((x, y)):
        xy[..., k] = np.where(outside, v.dtype.type(-1), v)
    return xy


def _fetch(plane, xy_map, fill) -> np.ndarray:
    """Nearest-neighbour fetch at integer positions (exact), ``fill`` at -1."""
    if xy_map.dtype == np.int16:
        return cv2.remap(plane, xy_map, None, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=float(fill))
    # cv2.remap stops at 32767 px: numpy's (slower) gather beyond
    xs, ys = xy_map[..., 0], xy_map[..., 1]
    out = plane[np.maximum(ys, 0), np.maximum(xs, 0)]
    out[xs < 0] = fill
    return out


def _fetch_at(plane, x, y) -> np.ndarray:
    """``plane`` at integer-valued float32 positions ``x``, ``y`` (all within the plane)."""
    if max(plane.shape) < 2 ** 15:
        return cv2.remap(plane, x, y, cv2.INTER_NEAREST)
    return plane[y.astype(np.intp), x.astype(np.intp)]      # beyond cv2.remap's reach


def _per_plane(img, dtype, func) -> np.ndarray:
    """Apply a 2-D resampler to every (H_raw, W_raw) plane of ``img`` (..., H_raw, W_raw)."""
    img = np.asarray(img)
    planes = img.reshape((-1,) + img.shape[-2:])
    out = [func(np.ascontiguousarray(pl)) for pl in planes]
    stacked = out[0][None] if len(out) == 1 else np.stack(out)     # one plane: no copy
    return stacked.astype(dtype, copy=False).reshape(img.shape[:-2] + out[0].shape)


def _f64(a) -> np.ndarray:
    return np.asarray(a, np.float64)
