"""Checkerboard views for calibration, rendered through the same camera model as the scans.

Board frame (mm): origin at the first inner corner, x along the ``cols`` inner corners, y along
the ``rows``, z into the board (the printed face looks towards -z). Inner corner (i, j) lies at
``(i * square_mm, j * square_mm, 0)``, which is the object-point order of OpenCV's
``findChessboardCorners(image, (cols, rows))`` for a board seen upright.
"""

from __future__ import annotations

import numpy as np

from ..calibrate import camera_size
from ..errors import SlscanError
from .rig import in_image, left_to_right, pixel_rays, rigid, rotation, transform
from .sensor import expose

WHITE, BLACK, BACKGROUND = 0.85, 0.05, 0.04   # reflectances (background: a dark room)
LIGHT = 0.75                                  # diffuse lamp beside the camera
MARGIN_SQUARES = 0.75                         # white border beyond the outer squares


def board_corners(inner_corners, square_mm: float) -> np.ndarray:
    """Inner corner positions (cols * rows, 3) float64 in the board frame, OpenCV order."""
    cols, rows = inner_corners
    j, i = np.mgrid[0:rows, 0:cols]
    return np.column_stack([i.ravel() * square_mm, j.ravel() * square_mm, np.zeros(i.size)])


def board_outline(inner_corners, square_mm: float, per_edge: int = 16) -> np.ndarray:
    """Points (4 * per_edge, 3) along the board's outer edge, board frame (mm)."""
    cols, rows = inner_corners
    m = (1 + MARGIN_SQUARES) * square_mm
    x0, x1, y0, y1 = -m, (cols - 1) * square_mm + m, -m, (rows - 1) * square_mm + m
    t = np.linspace(0, 1, per_edge, endpoint=False)
    xs, ys = x0 + (x1 - x0) * t, y0 + (y1 - y0) * t
    edge = [np.column_stack([xs, np.full_like(xs, y0)]), np.column_stack([np.full_like(ys, x1), ys]),
            np.column_stack([xs[::-1] + (x1 - x0) / per_edge, np.full_like(xs, y1)]),
            np.column_stack([np.full_like(ys, x0), ys[::-1] + (y1 - y0) / per_edge])]
    e = np.vstack(edge)
    return np.column_stack([e, np.zeros(len(e))])


def _reflectance(xb, yb, inner_corners, square_mm: float) -> np.ndarray:
    """Reflectance at board-frame points; BACKGROUND off the board."""
    cols, rows = inner_corners
    a = np.floor(xb / square_mm)
    b = np.floor(yb / square_mm)
    checker = (a >= -1) & (a <= cols - 1) & (b >= -1) & (b <= rows - 1)
    m = (1 + MARGIN_SQUARES) * square_mm
    on_board = ((xb >= -m) & (xb <= (cols - 1) * square_mm + m)
                & (yb >= -m) & (yb <= (rows - 1) * square_mm + m))
    black = checker & ((a + b) % 2 == 0)
    return np.where(on_board, np.where(black, BLACK, WHITE), BACKGROUND).astype(np.float32)


def _radiance(xn, yn, board_to_cam, inner_corners, square_mm, ambient) -> tuple:
    """Light reaching the camera along the rays ``(xn, yn, 1)``; also each ray's reflectance.

    Written out per component: (N, 3) @ (3, 3) products are several times slower.
    """
    Rbc, tbc = board_to_cam[:3, :3], board_to_cam[:3, 3]
    n = Rbc[:, 2]
    dn = n[0] * xn + n[1] * yn + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ tbc) / dn
    hit = np.isfinite(s) & (s > 0)
    s = np.where(hit, s, 0.0)
    # Board-frame point: Rbc^T (s r - t).
    rt = Rbc.T @ tbc
    xb = s * (Rbc[0, 0] * xn + Rbc[1, 0] * yn + Rbc[2, 0]) - rt[0]
    yb = s * (Rbc[0, 1] * xn + Rbc[1, 1] * yn + Rbc[2, 1]) - rt[1]
    refl = np.where(hit, _reflectance(xb, yb, inner_corners, square_mm), BACKGROUND)
    norm2 = xn * xn + yn * yn + 1.0
    cos_in = np.abs(dn) / np.sqrt(norm2)
    light = np.where(refl != BACKGROUND, ambient + LIGHT * cos_in, ambient + LIGHT)
    vignette = 1.0 / (norm2 * norm2)               # cos^4 falloff of the lens
    return (refl * light * vignette).astype(np.float32), refl


def render_board_view(K, D, size, board_to_cam, inner_corners, square_mm: float,
                      rng: np.random.Generator, noise: float = 1.0, ambient: float = 0.15,
                      supersample: int = 4, bit_depth: int = 8, centre_rays=None,
                      encoding: str = "linear") -> np.ndarray:
    """Render one camera's view of the checkerboard.

    Parameters
    ----------
    K : (3, 3) array_like
        Camera matrix (pixel centres at integer coordinates).
    D : (5,) array_like
        OpenCV distortion k1 k2 p1 p2 k3.
    size : (int, int)
        Image width, height in px.
    board_to_cam : (4, 4) array_like
        Board frame -> camera frame (mm).
    inner_corners : (int, int)
        Inner corners (cols, rows).
    square_mm : float
        Square size, mm.
    rng : numpy.random.Generator
        Noise source.
    noise : float
        Sensor noise scale (see :func:`slscan.sim.sensor.expose`); 0 for none.
    ambient : float
        Room light as a fraction of full scale.
    supersample : int
        Rays per pixel along x and y where the pixel straddles an edge (anti-aliasing).
    bit_depth : int
        8 (uint8 image) or 16 (uint16).
    centre_rays : (height * width, 3) float64, optional
        ``pixel_rays(K, D, pixel centres)`` in row-major order, to reuse over many views.
    encoding : str
        ``"linear"`` or ``"srgb"`` (see :func:`slscan.sim.sensor.expose`).

    Returns
    -------
    image : (height, width) uint8 (or uint16)
    """
    w, h = int(size[0]), int(size[1])
    M = np.asarray(board_to_cam, float)
    if centre_rays is None:
        centre_rays = pixel_rays(K, D, pixel_centres(w, h))
    rad, refl = _radiance(centre_rays[:, 0], centre_rays[:, 1], M, inner_corners, square_mm, ambient)
    rad, refl = rad.reshape(h, w), refl.reshape(h, w)
    if supersample > 1:
        # Only pixels next to a change of colour can straddle an edge: supersample those.
        label = refl
        pad = np.pad(label, 1, mode="edge")
        edge = np.zeros((h, w), bool)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                edge |= pad[dy:dy + h, dx:dx + w] != label
        ey, ex = np.nonzero(edge)
        off = (np.arange(supersample) + 0.5) / supersample - 0.5
        oy, ox = np.meshgrid(off, off, indexing="ij")
        sub = np.column_stack([(ex[:, None] + ox.ravel()).ravel(), (ey[:, None] + oy.ravel()).ravel()])
        sub_rays = pixel_rays(K, D, sub)
        srad, _ = _radiance(sub_rays[:, 0], sub_rays[:, 1], M, inner_corners, square_mm, ambient)
        rad[ey, ex] = srad.reshape(len(ey), -1).mean(axis=1)
    return expose(rad, rng, noise, bit_depth, encoding)


def pixel_centres(width: int, height: int) -> np.ndarray:
    """Integer pixel centres (height * width, 2) float64 as (x, y), row-major."""
    yy, xx = np.mgrid[0:height, 0:width]
    return np.column_stack([xx.ravel(), yy.ravel()]).astype(np.float64)


def board_poses(geom: dict, n: int, inner_corners, square_mm: float, rng: np.random.Generator,
                max_tilt_deg: float = 35.0, margin_px: float = 4.0) -> list:
    """Varied board poses that both cameras see whole.

    Parameters
    ----------
    geom : dict
        Rig geometry from :func:`slscan.sim.rig.make_rig_geometry`.
    n : int
        Number of poses.
    inner_corners, square_mm
        The board.
    rng : numpy.random.Generator
    max_tilt_deg : float
        Largest tilt about the board's x and y axes.
    margin_px : float
        The board's outline stays this far inside both images.

    Returns
    -------
    poses : list of (4, 4) float64
        board_to_left transforms.
    """
    w, h = geom["image_size"]
    to_right = left_to_right(geom)
    outline = board_outline(inner_corners, square_mm)
    cols, rows = inner_corners
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2, 0.0])
    wd = geom["axis_point"][2]
    out = []
    for _ in range(200 * max(n, 1)):
        if len(out) == n:
            break
        tilt = rotation((1, 0, 0), rng.uniform(-max_tilt_deg, max_tilt_deg)) \
            @ rotation((0, 1, 0), rng.uniform(-max_tilt_deg, max_tilt_deg)) \
            @ rotation((0, 0, 1), rng.uniform(-15, 15))
        z = wd * rng.uniform(0.9, 1.3)
        px = np.array([[rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h]])
        target = pixel_rays(geom["K1"], geom["D1"], px)[0] * z
        M = rigid(tilt, target - tilt @ centre)
        pts = transform(M, outline)
        ok = True
        for K, D, P, (cw, ch) in ((geom["K1"], geom["D1"], pts, camera_size(geom, "left")),
                                  (geom["K2"], geom["D2"], transform(to_right, pts),
                                   camera_size(geom, "right"))):
            inside, xy = in_image(K, D, (cw, ch), P)
            if not inside.all() or (xy.min(axis=0) < margin_px).any() \
                    or (xy[:, 0] > cw - 1 - margin_px).any() or (xy[:, 1] > ch - 1 - margin_px).any():
                ok = False
                break
        if ok:
            out.append(M)
    if len(out) < n:
        # the scene's choice (board, working distance, baseline), so the user's to change
        raise SlscanError(f"found only {len(out)} of {n} board poses that both cameras see whole: "
                          f"the board ({cols} x {rows} inner corners, {square_mm} mm) is too big "
                          f"for the field; make the scene's board smaller (board: square_mm) or "
                          f"its working_distance longer")
    return out
