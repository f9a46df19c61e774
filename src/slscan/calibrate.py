"""Stereo calibration from checkerboard views.

The pipeline is the one OpenCV's stereo samples follow, with the checks a metrology rig
needs around it:

1. find the board in every view (:func:`detect_board`: the sector-based detector, the
   classic one as fallback, corners refined by ``cornerSubPix``, a corner that does not
   look like a checker X-corner refined again from where its grid neighbours put it) and
   measure how sharp it is; a view with a corner still misplaced is left out;
2. leave out views whose board edges are much wider than the camera's other views
   (:func:`blurred_views`), and say so;
3. intrinsics of each camera from all its views, paired or not (``cv2.calibrateCamera``),
   leaving out views whose error is far above the others (:func:`outlier_views`);
4. R, T from the stereo pairs with the intrinsics fixed, then a joint refinement of
   everything from the pairs (``cv2.stereoCalibrate``).

Every view ends up in ``per_view`` with the reason it was left out, if it was.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from .errors import SlscanError

log = logging.getLogger(__name__)

#: fewest views per camera for the intrinsics: fx, fy, cx, cy and 5 distortion
#: coefficients need at least 3 board poses that are not all parallel.
MIN_VIEWS = 3
#: a view is blurred when its board edges are this many times wider than the camera's
#: sharp views (the lower quartile of its edge widths): a focus or motion blur that
#: doubles the edge width moves corners by a good fraction of a pixel.
BLUR_FACTOR = 2.0
#: a view's reprojection error is an outlier when it is more than this many times the
#: median error AND more than OUTLIER_SIGMAS robust standard deviations above it.
OUTLIER_FACTOR = 3.0
OUTLIER_SIGMAS = 5.0
#: below this share of the image reached by corners (:func:`field_coverage`) the lens
#: distortion is mostly extrapolated: a warning
MIN_FIELD_COVERAGE = 0.5
#: a principal point known to worse than this (OpenCV's standard deviation, px): a warning
MAX_PRINCIPAL_POINT_STD_PX = 1.0
#: ... and a focal length known to worse than this share of itself
MAX_FOCAL_STD_SHARE = 1e-3
#: The 6th-order radial term k3 is kept only where a camera's views call for it: holding it
#: at 0 must worsen the corners' fit by more than this F statistic (one parameter, p = 0.001,
#: the chi-square quantile). Where the views do not call for it, a free k3 fits the corners'
#: noise and bends the distortion beyond the radius they reach: on a simulated T-joint rig
#: (640 x 480, 40 views, 60 % of the field reached) k3 came out 0.3 and 10.4 against -0.05
#: and 0.02, with F = 0.04 and 5.7, and points over the whole field were 0.43 mm RMS off
#: (2.1 mm p99) against 0.14 mm (0.42 mm) with k3 held at 0.
K3_F_CRITICAL = 10.83

#: a corner is misplaced (:func:`misplaced_corners`) where its normalised X-corner score
#: (:func:`corner_saddles`: 1 at an X-corner, -1 on a square's edge or inside a square) is
#: below this. The detector's failure on the simulated rig with a 50 mm baseline (right
#: view07) left a corner on a square's edge 10 px from the X-corner, where the samples
#: straddle both: 0.06. True corners scored 0.76 or more in 1120 simulated board views, and
#: 0.51 or more on boards rendered through a lens with k1 = -0.3 at f = 800 px (1280 px
#: wide), tilted up to 40 degrees.
MIN_SADDLE = 0.25

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-5)
# a quick pass first; the exhaustive, accurate pass only for views the quick one misses
_SB_PASSES = (cv2.CALIB_CB_NORMALIZE_IMAGE,
              cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE)
_CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


# -- board model and detection -------------------------------------------------------

def board_points(inner_corners, square_mm: float) -> np.ndarray:
    """3D board corners in the board frame, in the detectors' order.

    Parameters
    ----------
    inner_corners : (cols, rows)
        Inner corners along the board's width and height.
    square_mm : float
        Side of one square in mm.

    Returns
    -------
    points : (cols * rows, 3) float32, mm
        Row-major (x fastest), z = 0.
    """
    cols, rows = _board_size(inner_corners)
    if not square_mm > 0:
        raise SlscanError(f"board square_mm = {square_mm} must be positive")
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float32)
    return np.hstack([grid * np.float32(square_mm), np.zeros((len(grid), 1), np.float32)])


def _board_size(inner_corners) -> tuple:
    try:
        cols, rows = (int(n) for n in inner_corners)
    except (TypeError, ValueError):
        raise SlscanError(f"board inner_corners {inner_corners!r} must be two integers (cols, rows)")
    if cols < 2 or rows < 2:
        raise SlscanError(f"board inner_corners {inner_corners!r}: need at least 2 x 2 inner corners")
    return cols, rows


def _to_gray8(image: np.ndarray) -> np.ndarray:
    """8-bit grayscale for the detectors (16-bit views are scaled by their own range)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def detect_board(image: np.ndarray, inner_corners, view: str = "board view") -> tuple:
    """Find the checkerboard's inner corners to sub-pixel accuracy.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 or uint16
        One board view.
    inner_corners : (cols, rows)
    view : str
        What the log calls the view (e.g. ``calib/left/view03``).

    Returns
    -------
    corners : (cols * rows, 2) float32 or None
        Corner positions in px (pixel centres at integers), in :func:`board_points` order;
        None when the board is not found.
    edge_width : float
        Mean width of the board's black/white edges in px (``cv2.estimateChessboardSharpness``;
        about 1-2 px for a sharp view, larger when blurred); NaN when not found.
    """
    return _detect_board(image, inner_corners, view)[:2]


def _detect_board(image: np.ndarray, inner_corners, view: str) -> tuple:
    """:func:`detect_board`'s (corners, edge_width) and each corner's :func:`corner_saddles`
    score ((cols * rows,) float32; None when the board is not found)."""
    size = _board_size(inner_corners)
    gray = _to_gray8(image)
    found, corners = False, None
    for flags in _SB_PASSES:
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
        if found:
            break
    if not found:
        found, corners = cv2.findChessboardCorners(gray, size, flags=_CLASSIC_FLAGS)
        if not found:
            return None, float("nan"), None
    # The sector-based detector finds boards robustly, but its corners were 0.2-0.4 px RMS
    # off on rendered boards; the saddle-point refinement brings them to 0.05-0.1 px. Its
    # window spans two thirds of the smallest square, so it never reaches another corner.
    corners = np.asarray(corners, np.float32).reshape(-1, 1, 2)
    square = _min_corner_spacing(corners.reshape(-1, 2), size)
    win = int(np.clip(square / 3, 2, 15))
    corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), _SUBPIX_CRITERIA)
    corners, score = _relocate_misplaced(gray, corners.reshape(-1, 2).astype(np.float32), size, win, view)
    sharp = cv2.estimateChessboardSharpness(gray, size, corners.reshape(-1, 1, 2))
    return corners, float(sharp[0][0]), score


def corner_saddles(gray: np.ndarray, corners: np.ndarray, inner_corners) -> np.ndarray:
    """How much the image around each corner looks like a checker X-corner.

    :func:`_saddle_value` at the corner itself, normalised: four samples a third of a
    square diagonally around it, the board's directions there taken from a homography of
    its neighbours (:func:`_local_homographies`: the lens's distortion turns and stretches
    the squares towards the image's edges). Near 1 at an X-corner, near -1 on a square's
    edge or inside a square, whatever the light (the board's contrast falls towards the
    image's edges and at steep angles).

    Parameters
    ----------
    gray : (H, W) uint8
        The view (:func:`_to_gray8`).
    corners : (cols * rows, 2) float
        Corners in px, in :func:`board_points` order (the detector's numbering).
    inner_corners : (cols, rows)

    Returns
    -------
    score : (cols * rows,) float32
        In [-1, 1]; NaN where a sample falls outside the image, too few neighbours fix the
        directions, or the four samples are equal.
    """
    pts, grid, Hs = _local_homographies(corners, inner_corners)
    judged = [i for i, H in enumerate(Hs) if H is not None]
    score = np.full(len(pts), np.nan, np.float32)
    if not judged:
        return score
    # each corner's samples by its own homography, moved with the neighbours' position of
    # the corner onto the detected one
    samples = np.stack([cv2.perspectiveTransform(np.vstack([grid[i], grid[i] + _SADDLE_OFFSETS])
                                                 .reshape(-1, 1, 2), Hs[i]).reshape(-1, 2)
                        for i in judged])
    samples = samples[:, 1:] + (pts[judged] - samples[:, 0])[:, None, :]
    score[judged] = _saddle_value(gray, samples, normalise=True)
    return score


def misplaced_corners(score: np.ndarray) -> np.ndarray:
    """Indices of the corners whose :func:`corner_saddles` score is under
    :data:`MIN_SADDLE`: the image there looks more like a square's edge or inside than like
    an X-corner (a NaN score is not judged)."""
    score = np.asarray(score, np.float64)
    with np.errstate(invalid="ignore"):      # NaN (a sample off the image): not judged
        return np.flatnonzero(score < MIN_SADDLE)


def predicted_corners(corners: np.ndarray, inner_corners, exclude=()) -> np.ndarray:
    """Where its grid neighbours put each corner (:func:`_local_homographies` without the
    corners in ``exclude``, at the corner's grid position).

    Parameters
    ----------
    corners : (cols * rows, 2) float
        px, :func:`board_points` order.
    inner_corners : (cols, rows)
    exclude : sequence of int
        Corners no prediction may use (the misplaced ones).

    Returns
    -------
    predicted : (cols * rows, 2) float64
        px; the corner itself where too few neighbours are left.
    """
    pts, grid, Hs = _local_homographies(corners, inner_corners, exclude)
    predicted = pts.copy()
    for i, H in enumerate(Hs):
        if H is not None:
            predicted[i] = cv2.perspectiveTransform(grid[i].reshape(1, 1, 2), H).ravel()
    return predicted


def _local_homographies(corners, inner_corners, exclude=()) -> tuple:
    """(corners (n, 2) float64, grid (n, 2) float64, [H or None] * n): per corner, the
    homography from the board grid to the other corners within two grid steps of it (up
    to 24, not those in ``exclude``); None where fewer than 4 are left. Over two squares
    perspective and the lens distortion are close to projective."""
    cols, rows = _board_size(inner_corners)
    pts = np.asarray(corners, np.float64).reshape(-1, 2)
    if len(pts) != cols * rows:
        raise ValueError(f"{len(pts)} corners, the {cols} x {rows} board has {cols * rows}")
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    usable = np.isfinite(pts).all(axis=1)
    usable[np.asarray(exclude, np.intp)] = False
    Hs = []
    for i, g in enumerate(grid):
        near = usable & (np.abs(grid - g).max(axis=1) <= 2)
        near[i] = False
        # least squares, not RANSAC: deterministic
        Hs.append(cv2.findHomography(grid[near], pts[near], 0)[0] if near.sum() >= 4 else None)
    return pts, grid, Hs


def _relocate_misplaced(gray, corners, size, win, view: str) -> tuple:
    """Refine each misplaced corner again from where its neighbours put it; (corners,
    their :func:`corner_saddles` scores).

    The sector-based detector now and then returns a corner on a square's edge, ~10 px
    from the X-corner; the saddle refinement cannot move it along the edge. Started from
    the neighbours' prediction it finds the X-corner. A corner that still does not look
    like one is left as is: :func:`calibrate_stereo` leaves its view out.
    """
    score = corner_saddles(gray, corners, size)
    bad = misplaced_corners(score)
    if bad.size == 0:
        return corners, score
    start = predicted_corners(corners, size, exclude=bad)[bad].astype(np.float32).reshape(-1, 1, 2)
    moved = cv2.cornerSubPix(gray, start, (win, win), (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    out = corners.copy()
    out[bad] = moved
    after = corner_saddles(gray, out, size)
    fixed = bad[after[bad] >= MIN_SADDLE]
    result = corners.copy()
    result[fixed] = out[fixed]
    for i in fixed:
        log.info("%s: board %s was not on an X-corner (score %.2f of -1 to 1); located again %.1f px "
                 "away, now %.2f", view, _corner_name(i, size), score[i],
                 float(np.hypot(*(result[i] - corners[i]))), after[i])
    # every corner's score depends on its neighbours: ``after`` is the result's only
    # where every misplaced corner moved
    return result, (after if fixed.size == bad.size else corner_saddles(gray, result, size))


def _corner_name(i: int, inner_corners) -> str:
    """How messages name corner ``i`` (:func:`board_points` order)."""
    cols = _board_size(inner_corners)[0]
    return f"corner (col {i % cols}, row {i // cols} in the detector's numbering)"


def _saddle_scores(gray: np.ndarray, H: np.ndarray, grid_pts: np.ndarray) -> np.ndarray:
    """How much each board-grid point looks like a checker X-corner in the image.

    Four samples sit a third of a square diagonally around the point (board coordinates
    mapped by ``H``): at an X-corner the diagonal pairs agree and the pairs differ. The score
    is ``|(a + b) - (c + d)| / 2 - |a - b| - |c - d|`` in DN: about the board's contrast at
    an inner corner, negative at the board's outer edge, near 0 on a plain margin.
    """
    pts = (grid_pts[:, None, :] + _SADDLE_OFFSETS[None]).reshape(-1, 1, 2)
    return _saddle_value(gray, cv2.perspectiveTransform(pts, H).reshape(-1, 4, 2))


#: the four samples of an X-corner test, in board squares from the point: a, b on one
#: diagonal, c, d on the other
_SADDLE_OFFSETS = np.array([[1, 1], [-1, -1], [1, -1], [-1, 1]], np.float64) / 3.0


def _saddle_value(gray, samples, normalise: bool = False) -> np.ndarray:
    """``|(a + b) - (c + d)| / 2 - |a - b| - |c - d|`` of the image (blurred, sigma 1 px) at
    ``samples`` ((N, 4, 2) px, :data:`_SADDLE_OFFSETS` order); NaN where one is off the
    image. ``normalise``: over ``|(a + b) - (c + d)| / 2 + |a - b| + |c - d|``, in [-1, 1]
    whatever the light: near 1 at an X-corner, near -1 on a square's edge or a plain square
    (where only the noise differs)."""
    img_pts = np.asarray(samples).astype(np.float32)
    blurred = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    v = cv2.remap(blurred, img_pts[..., 0], img_pts[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    a, b, c, d = v[:, 0], v[:, 1], v[:, 2], v[:, 3]
    cross, within = np.abs((a + b) - (c + d)) / 2, np.abs(a - b) + np.abs(c - d)
    if not normalise:
        return cross - within
    with np.errstate(invalid="ignore", divide="ignore"):
        return (cross - within) / (cross + within)


def board_continues(image: np.ndarray, corners: np.ndarray, inner_corners) -> bool:
    """True when the checker pattern goes on past the detected corners on some side.

    A detector asked for fewer inner corners than the board has finds a part of it; then
    the grid extended by one square still lands on X-corners. (A correct board ends there
    in its border.)
    """
    cols, rows = _board_size(inner_corners)
    gray = _to_gray8(image)
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    H, _ = cv2.findHomography(grid, corners.reshape(-1, 2).astype(np.float64))
    if H is None:
        return False
    inner = np.nanmedian(_saddle_scores(gray, H, grid))
    if not inner > 0:
        return False
    sides = [np.column_stack([np.full(rows, -1.0), np.arange(rows)]),
             np.column_stack([np.full(rows, float(cols)), np.arange(rows)]),
             np.column_stack([np.arange(cols), np.full(cols, -1.0)]),
             np.column_stack([np.arange(cols), np.full(cols, float(rows))])]
    return any(np.nanmedian(_saddle_scores(gray, H, side)) > 0.5 * inner for side in sides)


def _min_corner_spacing(corners: np.ndarray, size) -> float:
    cols, rows = size
    grid = corners.reshape(rows, cols, 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(min(dx.min(), dy.min()))


# -- decisions from the data --------------------------------------------------------------

def blurred_views(edge_widths: dict) -> dict:
    """Views whose board edges are much wider than the camera's sharp views.

    Parameters
    ----------
    edge_widths : dict of name -> float
        Edge width in px per view of one camera (from :func:`detect_board`).

    Returns
    -------
    blurred : dict of name -> str
        The reason, for every blurred view.
    """
    if len(edge_widths) < 2:
        return {}
    widths = np.array(list(edge_widths.values()), dtype=np.float64)
    # the lower quartile stands for the sharp views even when a few are blurred
    ref = float(np.percentile(widths, 25))
    limit = BLUR_FACTOR * ref
    return {name: f"blurred (board edges {w:.1f} px wide, sharp views {ref:.1f} px)"
            for name, w in edge_widths.items() if w > limit}


def outlier_views(errors: dict) -> dict:
    """Views whose reprojection error is far above the others'.

    Parameters
    ----------
    errors : dict of name -> float
        RMS reprojection error in px per view.

    Returns
    -------
    outliers : dict of name -> str
        The reason, for every outlier view.
    """
    if len(errors) < 3:
        return {}
    e = np.array(list(errors.values()), dtype=np.float64)
    med = float(np.median(e))
    sigma = 1.4826 * float(np.median(np.abs(e - med)))
    limit = max(OUTLIER_FACTOR * med, med + OUTLIER_SIGMAS * sigma)
    return {name: f"outlier error ({err:.3f} px, median {med:.3f} px)"
            for name, err in errors.items() if err > limit}


# -- calibration ----------------------------------------------------------------------------

def camera_size(calib: dict, camera: str) -> tuple:
    """(w, h) px of ``camera``'s raw frames, from a calibration (or the simulator's rig) dict.

    ``image_size`` is the left camera's; ``image_size_right`` the right's, where the two
    cameras differ (a dict without it is for two cameras of one size).
    """
    if camera not in ("left", "right"):
        raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")
    size = calib.get("image_size_right") if camera == "right" else None
    return tuple(int(v) for v in (size if size is not None else calib["image_size"]))



def calibrate_stereo(left_views: dict, right_views: dict, inner_corners, square_mm: float,
                     fix_k3=None) -> dict:
    """Calibrate a stereo rig from checkerboard views.

    Parameters
    ----------
    left_views, right_views : dict of name -> (H, W) uint8/uint16 ndarray
        Board views per camera; a name in both is a stereo pair (same board pose).
    inner_corners : (cols, rows)
        Inner corners of the board.
    square_mm : float
        Square size in mm (sets the unit of T).
    fix_k3 : bool, dict or None
        Keep the 6th-order radial term at 0: True, False, {"left": bool, "right": bool}, or
        None (default) to decide per camera from its views (:data:`K3_F_CRITICAL`).

    Returns
    -------
    calib : dict
        ``K1 D1 K2 D2`` (3x3, (5,) float64), ``R`` (3x3), ``T`` (3,) mm (x_right = R x_left + T),
        ``E F``, ``image_size`` (w, h) of the left camera, ``image_size_right`` of the right
        one, ``rms`` (stereo, px), ``rms_left``, ``rms_right``, ``k3_fixed`` ({"left": bool,
        "right": bool}: whether k3 was held at 0), ``k3_f`` ({"left": float or None, ...}: the
        F statistic that decided it, None where it was not decided from the views),
        ``per_view`` (list of {name, camera, rms_px, used, reason}), ``left_out`` (list of
        "camera/name"), ``corners`` ({"left": {name: (cols * rows, 2) float32 px}, "right":
        ...}: the corners found, for :func:`slscan.calib_uncertainty.calibration_uncertainty`).

    Raises
    ------
    SlscanError
        One camera's views of different sizes, no board in any view, or too few usable views.
    """
    board_points(inner_corners, square_mm)          # check the board spec before the slow part
    sizes = _camera_sizes(left_views, right_views)
    records = {}   # (camera, name) -> per-view record
    partial_boards = []
    corners = {"left": {}, "right": {}}
    for camera, views in (("left", left_views), ("right", right_views)):
        widths = {}
        for name, image in views.items():
            pts, width, score = _detect_board(image, inner_corners, f"calib/{camera}/{name}")
            rec = {"name": str(name), "camera": camera, "rms_px": None, "used": False, "reason": None}
            records[camera, name] = rec
            if pts is None:
                rec["reason"] = "board not found"
                log.warning("calib/%s/%s: no %d x %d checkerboard found; view left out",
                            camera, name, *_board_size(inner_corners))
                continue
            bad = misplaced_corners(score)
            if bad.size:
                i = int(bad[np.argmin(score[bad])])
                rec["reason"] = (f"{_corner_name(i, inner_corners)} not located: no X-corner "
                                 f"there (score {score[i]:.2f} of -1 to 1)")
                log.warning("calib/%s/%s: %s; view left out", camera, name, rec["reason"])
                continue
            corners[camera][name] = pts
            widths[name] = width
            if board_continues(image, pts, inner_corners):
                partial_boards.append(f"calib/{camera}/{name}")
        for name, reason in blurred_views(widths).items():
            records[camera, name]["reason"] = reason
            log.warning("calib/%s/%s: %s; view left out", camera, name, reason)
            del corners[camera][name]
    if not corners["left"] and not corners["right"]:
        n = len(left_views) + len(right_views)
        cols, rows = _board_size(inner_corners)
        raise SlscanError(f"no checkerboard with {cols} x {rows} inner corners found in any of the "
                          f"{n} board views: check board.inner_corners (cols x rows of INNER corners) "
                          "and that the views show the whole board")
    n_found = len(corners["left"]) + len(corners["right"])
    if partial_boards and len(partial_boards) * 2 >= n_found:
        cols, rows = _board_size(inner_corners)
        raise SlscanError(f"board inner_corners [{cols}, {rows}] is smaller than the board in the views: "
                          f"the checker pattern goes on past the detected corners in {len(partial_boards)} "
                          f"of {n_found} views (e.g. {partial_boards[0]}); give the board's full count of "
                          "INNER corners (cols x rows)")
    out = calibrate_from_corners(corners["left"], corners["right"], inner_corners, square_mm,
                                 sizes["left"], fix_k3=fix_k3, image_size_right=sizes["right"])
    # merge the detection records with the calibration's
    by_key = {(r["camera"], r["name"]): r for r in out["per_view"]}
    per_view = []
    for key, rec in records.items():
        per_view.append(by_key.pop((key[0], str(key[1])), rec))
    per_view += list(by_key.values())          # the stereo entries
    out["per_view"] = per_view
    out["left_out"] = [f"{r['camera']}/{r['name']}" for r in per_view if not r["used"]]
    out["corners"] = corners
    return out


def calibrate_from_corners(left_corners: dict, right_corners: dict, inner_corners,
                           square_mm: float, image_size, fix_k3=None,
                           image_size_right=None) -> dict:
    """Calibrate a stereo rig from detected board corners (the math of :func:`calibrate_stereo`).

    Parameters
    ----------
    left_corners, right_corners : dict of name -> (cols * rows, 2) float32
        Corners in px per view, in :func:`board_points` order.
    inner_corners, square_mm, fix_k3
        As :func:`calibrate_stereo`.
    image_size, image_size_right : (w, h)
        The left and the right camera's image size (the right's default: the left's).

    Returns
    -------
    calib : dict
        As :func:`calibrate_stereo` (``per_view`` covers the given views and the pairs).
    """
    obj = board_points(inner_corners, square_mm)
    w, h = (int(v) for v in image_size)
    size = {"left": (w, h), "right": tuple(int(v) for v in (image_size_right or image_size))}
    right_corners = dict(right_corners)     # _orient_pairs may reverse some; keep the caller's
    per_view = []
    intr = {}
    for camera, views in (("left", left_corners), ("right", right_corners)):
        for name, pts in views.items():
            if np.asarray(pts).shape != (len(obj), 2):
                raise SlscanError(f"calib/{camera}/{name}: {np.asarray(pts).shape[0]} corners, "
                                  f"the board has {len(obj)}")
        fix = fix_k3.get(camera) if isinstance(fix_k3, dict) else fix_k3
        intr[camera] = _calibrate_camera(camera, views, obj, size[camera], fix)
        per_view += intr[camera]["per_view"]
    # the stereo calls hold k3 (at 0, or at a camera's own value) where either camera's is held
    flags = cv2.CALIB_FIX_K3 if intr["left"]["k3_fixed"] or intr["right"]["k3_fixed"] else 0

    pairs = sorted(set(intr["left"]["used"]) & set(intr["right"]["used"]))
    if not pairs:
        raise SlscanError("no usable stereo pair: no board view name is usable in both "
                          "calib/left and calib/right, so R and T cannot be found")
    _orient_pairs(left_corners, right_corners, pairs, inner_corners)
    K1, D1 = intr["left"]["K"], intr["left"]["D"]
    K2, D2 = intr["right"]["K"], intr["right"]["D"]

    # R, T with the intrinsics of all views fixed; then drop pairs far off and redo.
    # (stereoCalibrate reads its one image size only to initialise intrinsics, which both
    # calls give it: the left camera's size serves a rig of two sizes too.)
    errs, res = _stereo(obj, left_corners, right_corners, pairs, K1, D1, K2, D2, (w, h),
                        cv2.CALIB_FIX_INTRINSIC | flags)
    bad = outlier_views(dict(zip(pairs, errs)))
    stereo_err = dict(zip(pairs, errs))
    good = [p for p in pairs if p not in bad]
    if bad:
        log.warning("stereo pairs left out: %s", ", ".join(f"{n} ({r})" for n, r in bad.items()))
        errs, res = _stereo(obj, left_corners, right_corners, good, K1, D1, K2, D2, (w, h),
                            cv2.CALIB_FIX_INTRINSIC | flags)
        stereo_err.update(zip(good, errs))
    # Joint refinement only when the pairs carry most of each camera's views: refining
    # from a few pairs would throw away what the single-camera views taught the intrinsics.
    n_mono = max(len(intr["left"]["used"]), len(intr["right"]["used"]))
    refined = len(good) >= MIN_VIEWS and 2 * len(good) >= n_mono
    if refined:
        errs_r, res_r = _stereo(obj, left_corners, right_corners, good, res[1], res[2], res[3],
                                res[4], (w, h), cv2.CALIB_USE_INTRINSIC_GUESS | flags)
        if res_r[0] <= res[0] * 1.05:
            errs, res = errs_r, res_r
            stereo_err.update(zip(good, errs))
        else:
            refined = False
    rms, K1, D1, K2, D2, R, T, E, F = res[:9]
    for name in pairs:
        per_view.append({"name": str(name), "camera": "stereo", "rms_px": float(stereo_err[name]),
                         "used": name not in bad, "reason": bad.get(name)})
    return {
        "K1": K1, "D1": D1.ravel(), "K2": K2, "D2": D2.ravel(),
        "R": R, "T": T.ravel(), "E": E, "F": F,
        "image_size": (w, h), "image_size_right": size["right"],
        "rms": float(rms),
        "rms_left": intr["left"]["rms"], "rms_right": intr["right"]["rms"],
        "field_coverage": {c: intr[c]["coverage"] for c in ("left", "right")},
        "intrinsics_std_px": {c: intr[c]["std_px"] for c in ("left", "right")},
        "refined": bool(refined),
        "k3_fixed": {c: intr[c]["k3_fixed"] for c in ("left", "right")},
        "k3_f": {c: intr[c]["k3_f"] for c in ("left", "right")},
        "per_view": per_view,
        "left_out": [f"{r['camera']}/{r['name']}" for r in per_view if not r["used"]],
    }


def _calibrate_camera(camera: str, views: dict, obj: np.ndarray, size, fix_k3=None) -> dict:
    """Intrinsics of one camera; outlier views dropped once and the camera recalibrated.

    ``fix_k3`` True or False holds k3 at 0 or frees it; None decides from the views: k3 is
    freed only where holding it worsens the fit by more than :data:`K3_F_CRITICAL`.
    """
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    names = list(views)
    if len(names) < MIN_VIEWS:
        raise SlscanError(f"calib/{camera}: only {len(names)} usable board view(s) "
                          f"({', '.join(map(str, names)) or 'none'}); need at least {MIN_VIEWS} "
                          "(board poses at different angles) for the intrinsics")
    rms, K, D, err, std = _mono(obj, views, names, size, flags)
    bad = outlier_views(dict(zip(names, err)))
    errors = dict(zip(names, err))
    good = [n for n in names if n not in bad]
    if bad:
        log.warning("calib/%s: left out %s", camera, ", ".join(f"{n} ({r})" for n, r in bad.items()))
        if len(good) < MIN_VIEWS:
            raise SlscanError(f"calib/{camera}: only {len(good)} view(s) left after dropping "
                              f"outliers {sorted(bad)}; need at least {MIN_VIEWS}")
        rms, K, D, err, std = _mono(obj, views, good, size, flags)
        errors.update(zip(good, err))
    k3_f = None
    if fix_k3 is None:
        held = _mono(obj, views, good, size, cv2.CALIB_FIX_K3)
        # OpenCV's RMS is over corners: the sums of squares are RMS^2 times the corners, and
        # the free fit has 2 residuals a corner less fx fy cx cy k1 k2 p1 p2 k3 and a pose a view
        dof = max(2 * len(good) * len(obj) - (9 + 6 * len(good)), 1)
        k3_f = float((held[0] ** 2 - rms ** 2) / max(rms ** 2, 1e-300) * dof)
        if k3_f < K3_F_CRITICAL:
            log.info("calib/%s: k3 held at 0: freeing it would improve the fit by F = %.2f only "
                     "(< %.1f), too little to tell it from the corners' noise", camera, k3_f, K3_F_CRITICAL)
            rms, K, D, err, std = held
            errors.update(zip(good, err))
    per_view = [{"name": str(n), "camera": camera, "rms_px": float(errors[n]), "used": n not in bad,
                 "reason": bad.get(n)} for n in names]
    coverage = field_coverage([views[n] for n in good], size)
    # OpenCV's standard deviations of fx fy cx cy (the first four of its list), px
    std_px = {k: float(v) for k, v in zip(("fx", "fy", "cx", "cy"), std[:4])}
    if coverage < MIN_FIELD_COVERAGE:
        log.warning("calib/%s: the board's corners cover only %.0f%% of the image: the lens "
                    "distortion is extrapolated beyond them; add views with the board near the "
                    "image's corners and edges", camera, 100 * coverage)
    vague = []
    if max(std_px["cx"], std_px["cy"]) > MAX_PRINCIPAL_POINT_STD_PX:
        vague.append(f"the principal point to +-{std_px['cx']:.1f} px (cx), +-{std_px['cy']:.1f} px (cy)")
    f_share = max(std_px["fx"] / K[0, 0], std_px["fy"] / K[1, 1])
    if f_share > MAX_FOCAL_STD_SHARE:
        vague.append(f"the focal length to +-{100 * f_share:.2f} % (distances scale with it)")
    if vague:
        log.warning("calib/%s: the board views fix %s only: add views with the board tilted "
                    "more and nearer the image's edges", camera, " and ".join(vague))
    return {"K": K, "D": D.ravel(), "rms": float(rms), "used": good, "per_view": per_view,
            "coverage": coverage, "std_px": std_px, "k3_fixed": bool(fix_k3) if k3_f is None
            else k3_f < K3_F_CRITICAL, "k3_f": k3_f}


def field_coverage(corner_sets, image_size, cells: int = 10) -> float:
    """Share of the image that board corners reach: of a grid of ``cells`` cells across (and
    as many of the same size down), the share holding at least one corner of some view.

    A calibration fits its distortion to where the corners are and extrapolates it beyond;
    a board that never came near the image's corners leaves them to the polynomial.

    Parameters
    ----------
    corner_sets : list of (N, 2) float arrays
        Corner positions (px) of the views used.
    image_size : (w, h)
    """
    w, h = (float(v) for v in image_size)
    rows = max(1, int(round(cells * h / w)))
    hit = np.zeros((rows, cells), bool)
    for pts in corner_sets:
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        cx = np.clip((p[:, 0] / w * cells).astype(int), 0, cells - 1)
        cy = np.clip((p[:, 1] / h * rows).astype(int), 0, rows - 1)
        hit[cy, cx] = True
    return float(hit.mean())


def _mono(obj, views, names, size, flags):
    try:
        rms, K, D, _, _, std, _, err = cv2.calibrateCameraExtended(
            [obj] * len(names), [np.asarray(views[n], np.float32).reshape(-1, 1, 2) for n in names],
            tuple(size), None, None, flags=flags, criteria=_CRITERIA)
    except cv2.error as e:
        raise SlscanError(f"camera calibration failed on views {names}: {e.err}")
    return rms, K, D, err.ravel(), np.asarray(std, np.float64).ravel()


def _stereo(obj, left, right, names, K1, D1, K2, D2, size, flags):
    try:
        res = cv2.stereoCalibrateExtended(
            [obj] * len(names),
            [np.asarray(left[n], np.float32).reshape(-1, 1, 2) for n in names],
            [np.asarray(right[n], np.float32).reshape(-1, 1, 2) for n in names],
            K1.copy(), D1.reshape(1, -1).copy(), K2.copy(), D2.reshape(1, -1).copy(), tuple(size),
            None, None, flags=flags, criteria=_CRITERIA)
    except cv2.error as e:
        raise SlscanError(f"stereo calibration failed on pairs {names}: {e.err}")
    # OpenCV 4 returns (..., F, perViewErrors), OpenCV 5 adds rvecs, tvecs before the errors
    (rms, K1, D1, K2, D2, R, T, E, F), err = res[:9], res[-1]
    # a pair's error: RMS over both cameras' corners
    per_pair = np.sqrt(np.mean(np.asarray(err).reshape(len(names), 2) ** 2, axis=1))
    return per_pair, (rms, K1, D1.ravel(), K2, D2.ravel(), R, T, E, F)


def _orient_pairs(left: dict, right: dict, pairs, inner_corners) -> None:
    """Reverse a right view's corner order where the detector numbered it the other way round.

    A board whose pattern is symmetric under a half turn (both corner counts odd or both even)
    can be numbered from either end; in a side-by-side rig both cameras see the board
    the same way up, so the first-to-last corner direction must agree.
    """
    for name in pairs:
        a = left[name][-1] - left[name][0]
        b = right[name][-1] - right[name][0]
        if float(np.dot(a, b)) < 0:
            right[name] = right[name][::-1].copy()


def _camera_sizes(left_views: dict, right_views: dict) -> dict:
    """{"left": (w, h), "right": (w, h)}: each camera's one view size, or SlscanError naming the
    view that differs from the camera's others. A camera without views takes the other's size."""
    sizes = {}
    for camera, views in (("left", left_views), ("right", right_views)):
        first = None
        for name, image in views.items():
            shape = np.asarray(image).shape[:2]
            if first is None:
                first = (f"calib/{camera}/{name}", shape)
            elif shape != first[1]:
                raise SlscanError(f"calib/{camera}/{name} is {shape[1]} x {shape[0]} px but "
                                  f"{first[0]} is {first[1][1]} x {first[1][0]}: all board views "
                                  "of one camera must have one size")
        if first is not None:
            sizes[camera] = (int(first[1][1]), int(first[1][0]))
    if not sizes:
        raise SlscanError("no board views given (calib/left and calib/right are empty)")
    return {c: sizes.get(c) or next(iter(sizes.values())) for c in ("left", "right")}
