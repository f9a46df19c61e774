"""Refine a stereo calibration's extrinsics from the scan's own structured-light codes.

Every projector pixel the two cameras both see is a stereo correspondence, known to a
fraction of a camera pixel from the decoded continuous projector coordinates (u, v). A
calibration that fits puts each pair on one rectified row; when it does not (a rig knocked
after calibrating, a calibration file from another session), the correspondences say how R
and the direction of T must change.

What is kept and what is re-estimated:

* The scale: ``|T|`` (the baseline) is the calibration's. Epipolar geometry fixes only the
  direction of T; the baseline length sets every distance the scan measures, so it must
  come from the calibration (or a measured object), never from these correspondences.
* The intrinsics K1 D1 K2 D2 are kept by default (``intrinsics='keep'``). With
  ``intrinsics='auto'`` two data-driven tests may change them, and the report says so:

  - distortion: a fundamental matrix (7 dof, no intrinsics assumed) is fitted to the pixels
    undistorted with the calibration's coefficients and to the raw pixels. When the raw
    pixels fit clearly better (median residual below half), the coefficients contradict the
    images and are dropped (set to zero).
  - principal points: when the best R, T for the given intrinsics still leave the pairs
    clearly further off their epipolar lines than the fundamental matrix does, no R, T fits
    these intrinsics; the horizontal principal points cx1, cx2 are then re-estimated with
    R and T. They are the intrinsics a row check can see and the ones nearly equivalent to
    a small rotation about the vertical axis (so the metric scale, set by f and |T|, is
    untouched). The change along the flat direction they form with R is fixed by a weak
    prior towards the calibration's values.

Refinement refuses (returns the calibration unchanged, says why) when there are too few
correspondences or the change is implausibly large (:data:`MAX_ROTATION_CHANGE_DEG`,
:data:`MAX_T_DIRECTION_CHANGE_DEG`, :data:`MAX_PP_SHIFT_FRACTION`).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from .calibrate import camera_size
from .epipolar import CHECKED_MAPS, code_summary, compare_codes
from .rectify import rect_lookup, rectification, rectify_maps, remap_decoded

log = logging.getLogger("slscan")

#: a correspondence cell spans about this many camera px each way (enough pixels for an
#: affine fit, small enough that the surface is flat across it)
CELL_CAMERA_PX = 6.0
#: fewest pixels in a cell, and largest RMS (camera px) of its affine fit
MIN_CELL_PIXELS = 12
MAX_CELL_FIT_PX = 1.0
#: fewest correspondences for a refinement (5 parameters, robustly)
MIN_POINTS = 200
#: largest plausible change; beyond it the data, not the rig, are suspect
MAX_ROTATION_CHANGE_DEG = 10.0
MAX_T_DIRECTION_CHANGE_DEG = 15.0
MAX_PP_SHIFT_FRACTION = 0.25        # of the image width
#: a correspondence is an outlier beyond max(OUTLIER_SIGMAS * robust sigma, MIN_OUTLIER_PX)
OUTLIER_SIGMAS = 4.0
MIN_OUTLIER_PX = 0.25
#: the row measure leaves out pairs this far off the median (like the epipolar check)
ROW_OUTLIER_PX = 5.0
#: rows of sub-pixel pairs that agree to this (px RMS) need no refinement: the pairs are
#: far more precise than the epipolar check's rounded labels (slscan.epipolar.ROW_TOL_PX)
PAIR_ROW_TOL_PX = 0.5
#: intrinsics are inconsistent when the essential fit's median residual exceeds the
#: fundamental fit's by this factor and this many px
E_OVER_F_FACTOR = 1.5
E_OVER_F_PX = 0.02
#: weak prior on principal-point shifts: a shift of this many px costs as much as one px
#: of RMS residual over all pairs (it only picks a point on the flat direction)
PP_PRIOR_PX = 2000.0
_RECT_KEYS = ("R1", "R2", "P1", "P2", "Q", "roi1", "roi2", "rect_size", "turned")


# -- correspondences -------------------------------------------------------------------------

def stereo_correspondences(left: dict, right: dict, pset, cell_px=None) -> tuple:
    """Sub-pixel stereo pairs: where each small projector cell lands in both cameras.

    The projector plane is cut into cells of ``cell_px`` projector px. In each camera, the
    pixels of a cell give an affine fit of camera (x, y) against projector (u, v); evaluated
    at the cell centre it locates that projector point to a small fraction of a pixel, and
    unlike a centroid it does not move when an occlusion or the image border cuts the cell.

    Parameters
    ----------
    left, right : dict
        Raw-grid decoded maps of one pose (:func:`slscan.decode.decode`): ``col_coord``,
        ``row_coord`` (H, W) float projector px, NaN invalid; ``reason`` (H, W) uint8.
    pset : PatternSet
        The projected patterns (its projector size bounds the cells).
    cell_px : (float, float), optional
        Cell size (u, v) in projector px. Default: :data:`CELL_CAMERA_PX` camera px
        converted with the median projector px per camera px of the coarser camera.

    Returns
    -------
    pts_left, pts_right : (N, 2) float64
        Raw-grid pixel coordinates (x, y) of the same projector points in each camera
        (pixel centres at integers). Empty when there is no row code.
    """
    maps = (left, right)
    for name, d in zip(("left", "right"), maps):
        for k in ("col_coord", "row_coord", "reason"):
            if k not in d:
                raise ValueError(f"{name} decoded maps lack {k!r}")
    if not all(np.isfinite(d["row_coord"]).any() for d in maps):   # no row code: no pairs
        return np.empty((0, 2)), np.empty((0, 2))
    if cell_px is None:
        # the coarser camera's (cameras may differ in size): a cell must hold pixels in both
        du = max(np.nanmedian(np.abs(np.diff(d["col_coord"], axis=1))) for d in maps)
        dv = max(np.nanmedian(np.abs(np.diff(d["row_coord"], axis=0))) for d in maps)
        if not (np.isfinite(du) and np.isfinite(dv)):
            return np.empty((0, 2)), np.empty((0, 2))
        cell_px = (CELL_CAMERA_PX * du, CELL_CAMERA_PX * dv)
    su, sv = (float(v) for v in cell_px)
    if not (su > 0 and sv > 0):
        raise ValueError(f"cell_px {cell_px} must be positive")
    nv = int(np.ceil(pset.height / sv)) + 1
    lab_l, pl = _cell_points(left, su, sv, nv)
    lab_r, pr = _cell_points(right, su, sv, nv)
    _, il, ir = np.intersect1d(lab_l, lab_r, assume_unique=True, return_indices=True)
    return pl[il], pr[ir]


def _cell_points(d: dict, su: float, sv: float, nv: int) -> tuple:
    """Label and camera position (x, y) of each well-fitted projector cell of one camera."""
    u = np.asarray(d["col_coord"], np.float64)
    v = np.asarray(d["row_coord"], np.float64)
    ok = np.isfinite(u) & np.isfinite(v) & (np.asarray(d["reason"]) == 0)
    y, x = np.nonzero(ok)
    u, v = u[ok], v[ok]
    cu, cv_ = np.floor(u / su).astype(np.int64), np.floor(v / sv).astype(np.int64)
    label, inv = np.unique(cu * nv + cv_, return_inverse=True)
    n = len(label)
    a = u - (label[inv] // nv + 0.5) * su         # offsets from the cell centre
    b = v - (label[inv] % nv + 0.5) * sv

    def total(w):
        return np.bincount(inv, w, minlength=n)

    count = total(None)
    A = np.empty((n, 3, 3))
    A[:, 0, 0] = count
    A[:, 0, 1] = A[:, 1, 0] = total(a)
    A[:, 0, 2] = A[:, 2, 0] = total(b)
    A[:, 1, 1] = total(a * a)
    A[:, 1, 2] = A[:, 2, 1] = total(a * b)
    A[:, 2, 2] = total(b * b)
    rhs = np.stack([np.stack([total(x), total(x * a), total(x * b)], -1),
                    np.stack([total(y), total(y * a), total(y * b)], -1)], -1)
    # enough pixels, spread around the centre (an interpolation, not an extrapolation)
    good = ((count >= MIN_CELL_PIXELS) & (np.abs(A[:, 0, 1]) < count * su / 4)
            & (np.abs(A[:, 0, 2]) < count * sv / 4))
    good[good] = np.linalg.cond(A[good]) < 1e8
    coef = np.zeros((n, 3, 2))
    coef[good] = np.linalg.solve(A[good], rhs[good])
    fx = coef[inv, 0, 0] + coef[inv, 1, 0] * a + coef[inv, 2, 0] * b
    fy = coef[inv, 0, 1] + coef[inv, 1, 1] * a + coef[inv, 2, 1] * b
    fit_rms = np.sqrt(total((fx - x) ** 2 + (fy - y) ** 2) / np.maximum(count, 1))
    good &= fit_rms < MAX_CELL_FIT_PX
    return label[good], coef[good, 0, :]


# -- geometry helpers ------------------------------------------------------------------------

def _normalized(pts, K, D) -> np.ndarray:
    return cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), K, D).reshape(-1, 2)


def _skew(t) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def _sampson(M, a, b) -> np.ndarray:
    """Signed Sampson distance of pairs a, b (N, 2) to the epipolar constraint b^T M a = 0."""
    A = np.c_[a, np.ones(len(a))]
    B = np.c_[b, np.ones(len(b))]
    Ma, Mtb = A @ M.T, B @ M
    return np.sum(B * Ma, 1) / np.sqrt(Ma[:, 0] ** 2 + Ma[:, 1] ** 2 + Mtb[:, 0] ** 2 + Mtb[:, 1] ** 2)


def _robust_sigma(r) -> float:
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def _fundamental_floor(a, b) -> float:
    """Median |Sampson residual| (same units as a, b) of the best fundamental matrix."""
    F, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, 0.5, 0.999)
    if F is None or F.shape != (3, 3):
        return float("inf")
    inl = np.abs(_sampson(F, a, b)) < 0.5
    if inl.sum() >= 8:
        F8, _ = cv2.findFundamentalMat(a[inl], b[inl], cv2.FM_8POINT)
        if F8 is not None and F8.shape == (3, 3):
            F = F8
    return float(np.median(np.abs(_sampson(F, a, b))))


def _angle_deg(Ra, Rb) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0])))


def _direction_change_deg(ta, tb) -> float:
    c = np.dot(ta, tb) / (np.linalg.norm(ta) * np.linalg.norm(tb))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rectified_row_difference(calib: dict, pts_left, pts_right) -> dict:
    """How far apart the pairs land in rows after rectifying with ``calib``.

    Returns
    -------
    dict with ``rms_px`` (RMS of row_left - row_right, leaving out pairs more than
    :data:`ROW_OUTLIER_PX` off the median), ``median_px``, ``n`` and ``n_outliers``.
    """
    if len(pts_left) == 0:
        return {"rms_px": float("nan"), "median_px": float("nan"), "n": 0, "n_outliers": 0}
    rect = rectification(calib)
    yl = cv2.undistortPoints(np.asarray(pts_left, np.float64).reshape(-1, 1, 2), calib["K1"],
                             calib["D1"], R=rect["R1"], P=rect["P1"]).reshape(-1, 2)[:, 1]
    yr = cv2.undistortPoints(np.asarray(pts_right, np.float64).reshape(-1, 1, 2), calib["K2"],
                             calib["D2"], R=rect["R2"], P=rect["P2"]).reshape(-1, 2)[:, 1]
    dy = yl - yr
    med = float(np.median(dy))
    keep = np.abs(dy - med) <= ROW_OUTLIER_PX
    return {"rms_px": float(np.sqrt(np.mean(dy[keep] ** 2))), "median_px": med,
            "n": int(len(dy)), "n_outliers": int((~keep).sum())}


# -- the fit ---------------------------------------------------------------------------------

class _Model:
    """Parameters -> (R, unit t, cx1, cx2): rotation vector applied to R0, tangent step of t0,
    and optionally the two horizontal principal-point shifts (px)."""

    def __init__(self, R0, t0, free_pp: bool):
        self.R0 = np.asarray(R0, np.float64)
        t0 = np.asarray(t0, np.float64).ravel()
        self.t0 = t0 / np.linalg.norm(t0)
        helper = np.eye(3)[np.argmin(np.abs(self.t0))]
        self.e1 = np.cross(self.t0, helper)
        self.e1 /= np.linalg.norm(self.e1)
        self.e2 = np.cross(self.t0, self.e1)
        self.n = 7 if free_pp else 5

    def unpack(self, p):
        R = cv2.Rodrigues(p[:3].reshape(3, 1))[0] @ self.R0
        t = self.t0 + p[3] * self.e1 + p[4] * self.e2
        pp = (p[5], p[6]) if self.n == 7 else (0.0, 0.0)
        return R, t / np.linalg.norm(t), pp


def _levenberg_marquardt(fun, p0, iters: int = 60):
    """Minimise |fun(p)|^2 (small parameter vector, numerical Jacobian)."""
    p = np.asarray(p0, np.float64).copy()
    r = fun(p)
    cost, lam = r @ r, 1e-3
    for _ in range(iters):
        J = np.empty((len(r), len(p)))
        for k in range(len(p)):
            q = p.copy()
            q[k] += 1e-7
            J[:, k] = (fun(q) - r) / 1e-7
        A, g = J.T @ J, J.T @ r
        improved = False
        while lam < 1e10:
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            rn = fun(p + step)
            if rn @ rn < cost:
                p, r, cost, improved = p + step, rn, rn @ rn, True
                lam = max(lam / 10, 1e-12)
                break
            lam *= 10
        if not improved or np.abs(step).max() < 1e-12:
            break
    return p


def _fit(calib, pl, pr, D1, D2, R0, t0, free_pp: bool, f_px: float):
    """Robust fit of R, t (and cx1, cx2) to the pairs; residuals are Sampson distances in px."""
    model = _Model(R0, t0, free_pp)
    K1, K2 = np.asarray(calib["K1"], np.float64), np.asarray(calib["K2"], np.float64)

    def cameras(p):
        R, t, (dc1, dc2) = model.unpack(p)
        k1, k2 = K1.copy(), K2.copy()
        k1[0, 2] += dc1
        k2[0, 2] += dc2
        return R, t, k1, k2

    def normalized(p, sel):
        if not free_pp:
            return nl[sel], nr[sel]
        _, _, k1, k2 = cameras(p)
        if not (D1.any() or D2.any()):
            # without distortion a principal-point shift only shifts normalized x
            return (nl[sel] - [(k1[0, 2] - K1[0, 2]) / K1[0, 0], 0.0],
                    nr[sel] - [(k2[0, 2] - K2[0, 2]) / K2[0, 0], 0.0])
        return _normalized(pl[sel], k1, D1), _normalized(pr[sel], k2, D2)

    def residual(p, sel):
        R, t, _ = model.unpack(p)
        res = _sampson(_skew(t) @ R, *normalized(p, sel)) * f_px
        return np.r_[res, p[5:] / PP_PRIOR_PX * np.sqrt(len(res))] if free_pp else res

    nl, nr = _normalized(pl, K1, D1), _normalized(pr, K2, D2)
    everything = np.ones(len(pl), bool)
    p = np.zeros(model.n)
    r = residual(p, everything)[: len(pl)]
    inl = np.abs(r) < max(20.0, np.percentile(np.abs(r), 50))
    # shrink the inlier set as the fit improves: a far-off start must not lose whole
    # depth layers to a threshold set by the others
    for _ in range(6):
        p = _levenberg_marquardt(lambda q, sel=inl: residual(q, sel), p)
        r = residual(p, everything)[: len(pl)]
        new = np.abs(r) < max(OUTLIER_SIGMAS * _robust_sigma(r[inl]), MIN_OUTLIER_PX)
        if np.array_equal(new, inl):
            break
        inl = new
    R, t, k1, k2 = cameras(p)
    return R, t, k1, k2, r, inl


def refine_extrinsics(calib: dict, pts_left, pts_right, intrinsics: str = "keep",
                      force: bool = False) -> tuple:
    """Re-estimate R and the direction of T from stereo correspondences.

    Parameters
    ----------
    calib : dict
        ``K1 D1 K2 D2 R T image_size`` (T in mm, x_right = R x_left + T).
    pts_left, pts_right : (N, 2) float
        Raw-grid pixel coordinates of the same points (:func:`stereo_correspondences`).
    intrinsics : {'keep', 'auto'}
        'keep': K1 D1 K2 D2 unchanged. 'auto': the distortion and principal-point tests of
        the module docstring may drop the distortion and move cx1, cx2.
    force : bool
        Refine even when the rectified rows already agree (to :data:`PAIR_ROW_TOL_PX`).

    Returns
    -------
    calib_refined : dict
        A copy with the new ``R``, ``T`` (|T| kept) and, if changed, ``K1 K2 D1 D2``; its
        stale rectification keys are removed. The input itself when nothing changed.
    report : dict
        ``status`` ('not needed', 'refined' or 'refused'), ``reason``; ``n_points``,
        ``n_inliers``; ``rms_row_before_px``, ``rms_row_after_px`` (rectified rows of the
        pairs); ``residual_median_px`` (Sampson, inliers); ``fundamental_floor_px`` (the
        same for a free fundamental matrix); ``rotation_change_deg``,
        ``t_direction_change_deg``; ``distortion`` ('kept' or 'dropped: ...');
        ``principal_point_shift_px`` [dcx1, dcx2]; ``baseline_mm`` (kept).
    """
    if intrinsics not in ("keep", "auto"):
        raise ValueError(f"intrinsics must be 'keep' or 'auto', got {intrinsics!r}")
    pl = np.asarray(pts_left, np.float64).reshape(-1, 2)
    pr = np.asarray(pts_right, np.float64).reshape(-1, 2)
    if pl.shape != pr.shape:
        raise ValueError(f"pts_left {pl.shape} and pts_right {pr.shape} must pair up")
    T = np.asarray(calib["T"], np.float64).ravel()
    baseline = float(np.linalg.norm(T))
    before = rectified_row_difference(calib, pl, pr)
    report = {"status": "refused", "reason": "", "n_points": int(len(pl)), "n_inliers": 0,
              "rms_row_before_px": before["rms_px"], "rms_row_after_px": before["rms_px"],
              "residual_median_px": float("nan"), "fundamental_floor_px": float("nan"),
              "rotation_change_deg": 0.0, "t_direction_change_deg": 0.0, "distortion": "kept",
              "principal_point_shift_px": [0.0, 0.0], "baseline_mm": baseline}
    if len(pl) < MIN_POINTS:
        report["reason"] = (f"only {len(pl)} stereo correspondences (need {MIN_POINTS}): the "
                            "calibration is left as it is")
        return calib, report
    if not force and before["rms_px"] <= PAIR_ROW_TOL_PX:
        report.update(status="not needed", reason=f"rectified rows already agree to "
                      f"{before['rms_px']:.3f} px RMS (tolerance {PAIR_ROW_TOL_PX} px)")
        return calib, report

    K1, K2 = np.asarray(calib["K1"], np.float64), np.asarray(calib["K2"], np.float64)
    D1, D2 = np.asarray(calib["D1"], np.float64), np.asarray(calib["D2"], np.float64)
    f_px = float(np.mean([K1[0, 0], K1[1, 1]]))     # residuals in the left camera's (the grid's) px

    def pixels(K, D, p):
        return cv2.undistortPoints(p.reshape(-1, 1, 2), K, D, P=K).reshape(-1, 2)

    floor = _fundamental_floor(pixels(K1, D1, pl), pixels(K2, D2, pr))
    if intrinsics == "auto" and (D1.any() or D2.any()):
        floor_raw = _fundamental_floor(pl, pr)
        if floor_raw < 0.5 * floor:
            report["distortion"] = (f"dropped: the raw pixels fit a fundamental matrix to "
                                    f"{floor_raw:.3f} px (median), the pixels undistorted with "
                                    f"the calibration's coefficients to {floor:.3f} px, so these "
                                    "coefficients contradict the images")
            D1, D2, floor = np.zeros_like(D1), np.zeros_like(D2), floor_raw
    report["fundamental_floor_px"] = floor

    # start from the calibration, and from a RANSAC essential matrix; keep the better fit
    starts = [(np.asarray(calib["R"], np.float64), T / baseline)]
    nl, nr = _normalized(pl, K1, D1), _normalized(pr, K2, D2)
    E, mask = cv2.findEssentialMat(nl, nr, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=1.0 / f_px)
    if E is not None and E.shape == (3, 3):
        _, Re, te, _ = cv2.recoverPose(E, nl, nr, np.eye(3), mask=mask.copy())
        starts.append((Re, te.ravel()))
    fits = [_fit(calib, pl, pr, D1, D2, R0, t0, False, f_px) for R0, t0 in starts]
    R, t, k1, k2, r, inl = min(fits, key=lambda f: np.median(np.abs(f[4])))
    if (intrinsics == "auto"
            and np.median(np.abs(r[inl])) > E_OVER_F_FACTOR * floor + E_OVER_F_PX):
        R, t, k1, k2, r, inl = _fit(calib, pl, pr, D1, D2, R, t, True, f_px)

    refined = {k: v for k, v in calib.items() if k not in _RECT_KEYS}
    refined.update(R=R, T=t * baseline, K1=k1, K2=k2, D1=D1, D2=D2)
    after = rectified_row_difference(refined, pl, pr)
    shift = [float(k1[0, 2] - K1[0, 2]), float(k2[0, 2] - K2[0, 2])]
    report.update(n_inliers=int(inl.sum()), rms_row_after_px=after["rms_px"],
                  residual_median_px=float(np.median(np.abs(r[inl]))),
                  rotation_change_deg=_angle_deg(R, np.asarray(calib["R"], np.float64)),
                  t_direction_change_deg=_direction_change_deg(t, T),
                  principal_point_shift_px=shift)
    widths = [float(camera_size(calib, c)[0]) for c in ("left", "right")]
    problems = []
    if report["rotation_change_deg"] > MAX_ROTATION_CHANGE_DEG:
        problems.append(f"R would turn by {report['rotation_change_deg']:.2f} deg "
                        f"(at most {MAX_ROTATION_CHANGE_DEG})")
    if report["t_direction_change_deg"] > MAX_T_DIRECTION_CHANGE_DEG:
        problems.append(f"T would turn by {report['t_direction_change_deg']:.2f} deg "
                        f"(at most {MAX_T_DIRECTION_CHANGE_DEG})")
    for cam, s, width in zip(("left", "right"), shift, widths):
        if abs(s) > MAX_PP_SHIFT_FRACTION * width:
            problems.append(f"the {cam} principal point would move by {abs(s):.0f} px "
                            f"(at most {MAX_PP_SHIFT_FRACTION * width:.0f})")
    if inl.sum() < MIN_POINTS:
        problems.append(f"only {int(inl.sum())} correspondences agree with the fit")
    if not after["rms_px"] < before["rms_px"]:
        problems.append(f"rows would not agree better ({after['rms_px']:.3f} px RMS against "
                        f"{before['rms_px']:.3f} px)")
    if problems:
        report["reason"] = ("implausible refinement, the calibration is left as it is: "
                            + "; ".join(problems))
        return calib, report
    report.update(status="refined", reason=(
        f"rectified rows agreed to {before['rms_px']:.2f} px RMS, now {after['rms_px']:.3f} px; "
        f"R turned by {report['rotation_change_deg']:.3f} deg, T by "
        f"{report['t_direction_change_deg']:.3f} deg; baseline kept at {baseline:.2f} mm"))
    return refined, report


# -- pipeline entry --------------------------------------------------------------------------

def _checks(calib: dict, decoded_poses, rectified=None) -> list:
    if rectified is None:
        rect = {**calib, **rectification(calib)}
        lx, ly, rx, ry = rectify_maps(rect)
    else:
        rect = {**calib, **rectified[0]}
        lx, ly, rx, ry = rectified[1]
    if not decoded_poses:
        return []

    def summary(m, mx, my, lk):
        return code_summary(remap_decoded({k: m[k] for k in CHECKED_MAPS}, mx, my, lookup=lk))

    out = []
    with ThreadPoolExecutor(2) as pool:     # the two cameras side by side (numpy, cv2: no GIL)
        shapes = [m["reason"].shape for m in decoded_poses[0]]
        lookups = list(pool.map(rect_lookup, (lx, rx), (ly, ry), shapes))   # one per camera, all poses
        for left, right in decoded_poses:
            out.append(compare_codes(*pool.map(summary, (left, right), (lx, rx), (ly, ry), lookups), rect))
    return out


def _summary(check: dict) -> dict:
    return {k: check[k] for k in ("ok", "verdict", "n_codes", "rms_row_px", "median_row_px",
                                  "threshold_px")}


def refine_if_needed(calib: dict, decoded_poses, pset, mode: str = "auto", rectified=None) -> tuple:
    """The calibrate stage's self-calibration: check the calibration, refine when it fails.

    Parameters
    ----------
    calib : dict
        ``K1 D1 K2 D2 R T image_size`` (rectification keys, if any, are ignored).
    decoded_poses : list of (left_maps, right_maps)
        Raw-grid decoded maps of every pose (``col_index row_index col_coord row_coord
        reason``, (H, W) each).
    pset : PatternSet
    mode : {'auto', 'never', 'always'}
        'auto': refine only when the epipolar check of some pose fails; 'never': only check;
        'always': refine whatever the check says.
    rectified : (dict, tuple), optional
        ``calib``'s rectification (:func:`slscan.rectify.rectification`) and its maps
        (:func:`slscan.rectify.rectify_maps`) as the caller will use them: the check of
        ``calib`` uses these instead of building its own (default alpha).

    Returns
    -------
    calib : dict
        The refined calibration (rectification keys removed: recompute them), or the input.
    report : dict
        ``mode``, ``status`` ('not needed', 'not requested', 'refined', 'refused'),
        ``reason``, ``check_before`` and ``check_after`` (per pose: ok, verdict, n_codes,
        rms_row_px, median_row_px, threshold_px), ``refinement`` (the
        :func:`refine_extrinsics` report, or None).
    """
    if mode not in ("auto", "never", "always"):
        raise ValueError(f"mode must be 'auto', 'never' or 'always', got {mode!r}")
    base = {k: v for k, v in calib.items() if k not in _RECT_KEYS}
    before = _checks(base, decoded_poses, rectified)
    report = {"mode": mode, "status": "", "reason": "", "refinement": None,
              "check_before": [_summary(c) for c in before], "check_after": None}
    if mode == "never":
        report.update(status="not requested", reason="calibrate.refine_extrinsics is 'never'")
        return calib, report
    if mode == "auto" and all(c["ok"] for c in before):
        report.update(status="not needed", reason="the epipolar check passes on every pose")
        return calib, report
    pairs = [stereo_correspondences(l, r, pset) for l, r in decoded_poses]
    pl = np.concatenate([p[0] for p in pairs]) if pairs else np.empty((0, 2))
    pr = np.concatenate([p[1] for p in pairs]) if pairs else np.empty((0, 2))
    refined, rep = refine_extrinsics(base, pl, pr, intrinsics="auto", force=True)
    report["refinement"] = rep
    if rep["status"] != "refined":
        reason = rep["reason"]
        if len(pl) == 0 and before and all(c["verdict"].startswith("cannot check") for c in before):
            # e.g. no row code: say why the images cannot tell, not that 0 pairs are too few
            reason = (f"the images cannot test the calibration ({before[0]['verdict']}); "
                      "self-calibration needs the same: the calibration is used as it is")
        report.update(status="refused", reason=reason)
        log.warning("calibration not refined: %s", reason)
        return calib, report
    after = _checks(refined, decoded_poses)
    report["check_after"] = [_summary(c) for c in after]
    rms = lambda cs: float(np.nanmax([c["rms_row_px"] for c in cs]))  # noqa: E731
    if not rms(after) < rms(before):
        report.update(status="refused", reason=(
            f"the refined calibration does not pass the epipolar check better "
            f"({rms(after):.3f} px RMS against {rms(before):.3f} px); the calibration is left as it is"))
        log.warning("calibration not refined: %s", report["reason"])
        return calib, report
    passes = all(c["ok"] for c in after)
    report.update(status="refined", reason=rep["reason"] + (
        "; the epipolar check now passes" if passes else
        f"; the epipolar check still fails ({after[0]['verdict']})"))
    log.info("calibration refined from the scan: %s", report["reason"])
    return refined, report
