"""Multi-view registration of turntable poses into the left camera frame of pose 0.

Every pose's cloud is in its own left camera frame. The steps:

1. **Levels.** Each cloud is voxel-downsampled to coarse-to-fine levels (sizes from the
   data: point spacing and part size, see :func:`voxel_levels`), with normals facing the
   camera and FPFH features at the coarse level.
2. **Neighbour pairs, global search.** Every pair of consecutive poses (and the last with
   the first) gets several hypotheses - FPFH correspondences with RANSAC (scored by the
   features it explains), fast global registration, the identity and, when given, the
   turntable hint - each refined by coarse point-to-plane ICP with a Tukey kernel and
   ranked by the fraction of points with a partner within a tight distance.
3. **Turntable consensus.** All relative motions of a turntable are rotations about one
   line. The consensus axis and step angle are the ones most neighbour pairs agree with;
   the axis line is then fitted to the coarse levels of all poses at once, turned by
   that step (the single steps' translations slide where views share a plate). Pairs
   that disagree are registered again from the turntable's prediction, so a symmetric
   part cannot pick a wrong rotation.
4. **More pairs.** Every other pair whose predicted overlap is large enough is refined by
   ICP from the prediction. An edge inconsistent with the turntable is registered again
   turning about the axis only, and kept where that fits no worse than its free motion;
   else it is dropped.
5. **Pose graph** (open3d, Levenberg-Marquardt): the data edges carry point-to-plane
   information matrices, so a pair that only constrains some directions (two views
   sharing only a flat strip) adds only those; weak turntable-prediction edges between
   consecutive poses fill in the rest.
6. **Turntable adjustment** (``motion='turntable'``, the default): robust point-to-plane
   ICP of every pose against every other at once, over the turntable's own parameters
   (the axis line, one angle per pose; the steps need not be equal). A free pose slides
   along what its overlaps leave unconstrained (a plate's plane; the thin strip a front
   and a back view share): on the bracket that cost 0.2-0.3 mm, the turntable model
   0.003 mm on the same clouds. ``motion='free'``: multi-view ICP instead, each pose
   against the union of the others (for a part moved by hand, or a wobbling table).
7. **Checks**: a pose is registered when it overlaps the union of the other registered
   poses well (fraction and RMS); the others are reported and left out, never forced in.

Thresholds are multiples of the voxel sizes (or, for the final Tukey kernel, of the
robust noise of the residuals), never absolute millimetres. Deterministic: the RANSAC
draws come from a seeded generator and open3d's random state is seeded.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from .rigid import kabsch, transform_points

reg = o3d.pipelines.registration
NORMAL_AGREEMENT = 0.5  # cos 60 deg: partners whose normals differ more face opposite ways
QUANTUM = 1e-7  # rad and mm: open3d's results are rounded to this (see _quantise)

DEFAULTS = {
    "seed": 0,                  # seed of the RANSAC draws and of open3d's random state
    "coarse_divisions": 40.0,   # coarse voxel = part diagonal / this ...
    "coarse_spacing": 4.0,      # ... but at least this many point spacings
    "fine_spacing": 1.5,        # finest ICP voxel = this many point spacings ...
    "fine_points": 15000,       # ... or coarser, so that a pose has at most ~this many points
    "fine_levels": 3,           # at most 2**fine_levels between the coarse and fine voxels
    "corr_factor": 2.0,         # ICP correspondence distance = this * level voxel
    "min_fitness": 0.2,         # minimum overlap fraction of an accepted edge / pose
    "max_rmse_ratio": 0.3,      # maximum point-to-plane RMS / d_fine of an accepted edge / pose
    "feature_ratio": 0.9,       # Lowe ratio test on FPFH matches
    "ransac_samples": 20000,    # correspondence triplets drawn
    "global_candidates": 3,     # distinct RANSAC hypotheses refined by ICP
    "icp_iterations": 15,       # per level (the final multi-view refinement has its own)
    "icp_tol": 1e-3,            # ICP stops when a step moves the points less than this * voxel
    "tukey_sigmas": 2.5,        # final Tukey kernel width, in robust noise sigmas
    "normal_neighbours": 16,    # finest level: normals from this many measured points ...
    "edge_ratio": 3.0,          # ... and points on edges (surface variation > this * median) dropped
    "point_weight": 0.0,        # final refinement: weight of point-to-point vs point-to-plane
    "normal_max_deg": 45.0,     # final ICP: partners whose normals differ more are rejected
    "axis_tol_deg": 2.0,        # a pair agrees with the turntable when its axis and angle ...
    "step_tol_deg": 2.0,        # ... are within these of the consensus
    "consistency_voxels": 2.0,  # and its centroid displacement within this many coarse voxels
    "prior_weight": 0.1,        # turntable-prediction edges, relative to a mean data edge
    "refine_sweeps": 3,         # multi-view ICP sweeps after the pose graph ...
    "refine_iterations": 10,    # ... and ICP steps per pose and sweep
    "shared_motions": 3,        # best coarse motions of each neighbour pair tried on the others
    "max_surface_variation": 0.1,  # a pose whose points spread through a volume is unusable
    "motion": "turntable",      # final adjustment: "turntable" (one axis, an angle per pose) or "free"
    "turntable_iterations": 20,  # Gauss-Newton steps of the turntable adjustment
}


# ----------------------------------------------------------------------------- clouds

def _to_pcd(points, normals=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pcd


def _check_clouds(clouds, normals):
    """Validate shapes; drop non-finite points. Returns lists of float64 arrays."""
    if len(clouds) < 2:
        raise ValueError(f"register_poses needs at least 2 clouds, got {len(clouds)}")
    if normals is not None and len(normals) != len(clouds):
        raise ValueError(f"{len(normals)} normal arrays for {len(clouds)} clouds")
    pts_out, nrm_out = [], []
    for i, c in enumerate(clouds):
        c = np.asarray(c, np.float64)
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"cloud {i}: expected shape (N, 3) in mm, got {c.shape}")
        ok = np.isfinite(c).all(axis=1)
        n = None
        if normals is not None and normals[i] is not None:
            n = np.asarray(normals[i], np.float64)
            if n.shape != c.shape:
                raise ValueError(f"cloud {i}: normals shape {n.shape} != points {c.shape}")
            ok &= np.isfinite(n).all(axis=1)
            n = n[ok]
        pts_out.append(c[ok])
        nrm_out.append(n)
    return pts_out, nrm_out


def point_spacing(points) -> float:
    """Median nearest-neighbour distance of a cloud (mm); NaN for fewer than 2 points."""
    if len(points) < 2:
        return float("nan")
    return float(np.median(np.asarray(_to_pcd(points).compute_nearest_neighbor_distance())))


def _robust_diagonal(points) -> float:
    """Bounding-box diagonal of the central 98% per axis, so stray points do not inflate it."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


def voxel_levels(clouds, voxel_mm=None, **params):
    """Coarse-to-fine voxel sizes derived from the clouds.

    Parameters
    ----------
    clouds : list of (N_i, 3) float arrays, mm.
    voxel_mm : float, optional
        Coarse voxel (global registration, FPFH). Default: ``max(diagonal /
        coarse_divisions, coarse_spacing * spacing)``, medians over the clouds.

    Returns
    -------
    levels : (L,) float64 array, mm, decreasing; ``levels[0]`` is the coarse voxel,
        ``levels[-1]`` the finest ICP voxel: ``fine_spacing`` point spacings, or coarser
        so that the median pose keeps about ``fine_points`` points.
    spacing : float, mm, median point spacing.
    """
    p = {**DEFAULTS, **params}
    usable = [c for c in clouds if len(c) >= 10]
    if not usable:
        raise ValueError("no cloud has 10 or more points: nothing to register")
    spacing = float(np.median([point_spacing(c) for c in usable]))
    if voxel_mm is None:
        diag = float(np.median([_robust_diagonal(c) for c in usable]))
        voxel_mm = max(diag / p["coarse_divisions"], p["coarse_spacing"] * spacing)
    elif not voxel_mm > 0:
        raise ValueError(f"voxel_mm must be > 0 mm, got {voxel_mm}")
    # A surface of N points at spacing s covers ~N s^2: a voxel v keeps ~N (s / v)^2.
    n_median = float(np.median([len(c) for c in usable]))
    fine = max(p["fine_spacing"] * spacing, spacing * np.sqrt(n_median / p["fine_points"]),
               voxel_mm / 2 ** p["fine_levels"])
    # Slanted views sample anisotropically (the median spacing is the short one): count
    # what the median cloud keeps at that voxel and widen it to the wanted number.
    median_cloud = usable[int(np.argsort([len(c) for c in usable])[len(usable) // 2])]
    kept = len(np.unique(np.floor(np.asarray(median_cloud) / fine).astype(np.int64), axis=0))
    fine = min(max(fine, fine * np.sqrt(kept / p["fine_points"])), voxel_mm)
    n = max(1, int(np.ceil(np.log2(voxel_mm / fine))) + 1) if fine < voxel_mm else 1
    return np.geomspace(voxel_mm, min(fine, voxel_mm), n), spacing


class _Cloud:
    """Points (N, 3) and unit normals (N, 3), float64 mm, with an exact nearest-neighbour
    index built on first use (open3d.core's search: exact, and the same answer every run,
    unlike open3d's ICP whose parallel sums differ in the last bits from run to run)."""

    def __init__(self, points, normals):
        self.pts = np.ascontiguousarray(points, np.float64)
        self.nrm = np.ascontiguousarray(normals, np.float64)
        self._index = None

    def __len__(self):
        return len(self.pts)

    def nearest(self, query):
        """Index (M,) int64 and distance (M,) float64 mm of each query point's nearest point."""
        if self._index is None:
            self._index = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.pts))
            self._index.knn_index()
        idx, d2 = self._index.knn_search(o3d.core.Tensor(np.ascontiguousarray(query)), 1)
        return idx.numpy()[:, 0], np.sqrt(d2.numpy()[:, 0])

    def moved(self, transform):
        """(points, normals) after ``transform`` (4x4)."""
        return transform_points(transform, self.pts), _apply_rotation(transform, self.nrm)

    def pcd(self):
        return _to_pcd(self.pts, self.nrm)


def _union(clouds, transforms):
    """One _Cloud of several clouds, each moved by its transform."""
    moved = [c.moved(t) for c, t in zip(clouds, transforms)]
    if not moved:
        return _Cloud(np.zeros((0, 3)), np.zeros((0, 3)))
    return _Cloud(np.vstack([m[0] for m in moved]), np.vstack([m[1] for m in moved]))


def _level_cloud(points, normals, voxel):
    """Voxel-downsampled _Cloud with unit normals facing the camera (origin of its frame)."""
    pcd = _to_pcd(points, normals).voxel_down_sample(voxel)
    if normals is None or not pcd.has_normals():
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    else:
        pcd.normalize_normals()
    # Camera at the origin: every measured surface faced it, so this orients consistently.
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return _Cloud(np.asarray(pcd.points), np.asarray(pcd.normals))


def _local_planes(points, query, neighbours):
    """Unit normals (M, 3) and surface variation (M,) (lambda_min / sum of lambdas) of the
    ``neighbours`` nearest ``points`` around each ``query`` point (exact search, numpy
    sums: deterministic)."""
    index = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points))
    index.knn_index()
    idx = index.knn_search(o3d.core.Tensor(query), int(neighbours))[0].numpy()
    nb = points[idx]
    d = nb - np.einsum("mki->mi", nb)[:, None, :] / nb.shape[1]
    ev, evec = np.linalg.eigh(np.einsum("mki,mkj->mij", d, d))
    return evec[:, :, 0], ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-30)


def _fine_cloud(points, voxel, neighbours, edge_ratio):
    """The cloud the final refinement uses: one measured point per ``voxel`` cell (not the
    cell's average, which sits inside the part at every edge and corner), normals from the
    ``neighbours`` nearest measured points, facing the camera, and without the points on
    edges (surface variation above ``edge_ratio`` times the cloud's median).

    Why: on a plate the in-plane position is fixed by the edges and holes alone, and
    averaged or edge-blended points there differ from view to view; they bias the pose
    by tenths of a millimetre.
    """
    points = np.ascontiguousarray(points, np.float64)
    cells = np.floor(points / voxel).astype(np.int64)
    pick = np.sort(np.unique(cells, axis=0, return_index=True)[1])
    nrm, variation = _local_planes(points, points[pick], neighbours)
    flip = np.einsum("ij,ij->i", nrm, points[pick]) > 0  # towards the camera at the origin
    nrm[flip] *= -1.0
    keep = variation <= edge_ratio * np.median(variation)
    return _Cloud(points[pick][keep], nrm[keep])


def _fpfh(cloud, voxel):
    return reg.compute_fpfh_feature(
        cloud.pcd(), o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))


# ----------------------------------------------------------------------------- geometry

def _apply_rotation(transform, vectors):
    return np.einsum("ij,nj->ni", transform[:3, :3], vectors)


def _quantise(transform, step=QUANTUM):
    """The transform with its rotation vector (rad) and translation (mm) rounded to ``step``.

    Why: open3d's FGR and pose graph sum in parallel, so their results differ in the last
    bits from run to run; rounded, they are the same start for the deterministic steps
    after them (a value within ~1e-15 of a rounding boundary is the only, negligible, risk).
    """
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.round(_rotvec(transform[:3, :3]) / step) * step)[0]
    t[:3, 3] = np.round(np.asarray(transform[:3, 3], np.float64) / step) * step
    return t


def _rotation_deg(r):
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def _rotvec(r):
    """Axis * angle (rad) of a rotation matrix, angle in [0, pi]."""
    return cv2.Rodrigues(np.asarray(r, np.float64))[0].ravel()


def _screw(axis, point, angle_deg):
    """4x4 rotation by ``angle_deg`` about the line through ``point`` along unit ``axis``."""
    r = cv2.Rodrigues(np.asarray(axis, np.float64) * np.deg2rad(angle_deg))[0]
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = point - r @ point
    return t


def _discrepancy(a, b, centre):
    """Rotation (deg) between two transforms, and how far they move ``centre`` apart (mm)."""
    d = np.linalg.inv(b) @ a
    return _rotation_deg(d[:3, :3]), float(np.linalg.norm(d[:3, :3] @ centre + d[:3, 3] - centre))


def _axis_vector(axis):
    if isinstance(axis, str):
        try:
            return np.eye(3)["xyz".index(axis.lower())]
        except ValueError:
            raise ValueError(f"hint axis must be 'x', 'y', 'z' or a 3-vector, got {axis!r}")
    v = np.asarray(axis, np.float64)
    if v.shape != (3,) or not np.linalg.norm(v) > 0:
        raise ValueError(f"hint axis must be 'x', 'y', 'z' or a non-zero 3-vector, got {axis!r}")
    return v / np.linalg.norm(v)


#: a registration contradicts the rig's turntable hint when its axis is further from the
#: hinted one than this (a hint is a rough direction: "y" for a table the camera looks down
#: on at an angle) ...
HINT_AXIS_TOL_DEG = 30.0
#: ... or its step differs by more than this share of the hinted step (and 5 deg)
HINT_STEP_TOL = 0.25


def hint_disagreement(turntable, hint) -> str | None:
    """Why the registered turntable motion contradicts the rig's hint, or None.

    Registration does not need the hint, so it can find another motion: a part that is
    nearly symmetric (a cylinder) matches itself turned about another axis, and poses far
    apart can then be put together wrongly with a high overlap. The hint cannot say which
    motion is right, but a motion far from it is worth the user's look.

    Parameters
    ----------
    turntable : dict or None
        :func:`register_poses`' ``turntable`` (``axis`` (3,), ``step_deg``).
    hint : dict or None
        ``{'axis': 'x'|'y'|'z' or 3-vector, 'step_deg': float}`` (rig.yaml's turntable).
    """
    if not turntable or not hint or turntable.get("step_deg") is None or "step_deg" not in hint:
        return None
    axis = np.asarray(turntable["axis"], np.float64)
    axis = axis / np.linalg.norm(axis)
    want = _axis_vector(hint.get("axis", "y"))
    # an axis and its opposite with the step's sign flipped are one motion
    off_deg = float(np.degrees(np.arccos(min(1.0, abs(float(axis @ want))))))
    step, want_step = abs(float(turntable["step_deg"])), abs(float(hint["step_deg"]))
    if off_deg <= HINT_AXIS_TOL_DEG and abs(step - want_step) <= max(5.0, HINT_STEP_TOL * want_step):
        return None
    return (f"the poses registered as turns of {step:.1f} deg about axis "
            f"({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f}) (camera frame), {off_deg:.0f} deg from "
            f"the rig's turntable hint ({hint.get('axis', 'y')}, {want_step:g} deg a step): a nearly "
            "symmetric part can match itself turned the wrong way; check the merged model, or scan "
            "with smaller steps")


# ----------------------------------------------------------------------------- pairs

def _correspondences(source, target, transform, dist):
    """Source points within ``dist`` (mm) of their nearest target point after ``transform``:
    (moved source points, their normals moved, target points, target normals)."""
    src, src_nrm = source.moved(transform)
    idx, d = target.nearest(src)
    near = d <= dist
    return src[near], src_nrm[near], target.pts[idx[near]], target.nrm[idx[near]]


def _overlap(source, target, transform, dist):
    """Fraction of source points with a target point within ``dist`` after ``transform``
    (source -> target), and the RMS point-to-plane distance (target normals) of those."""
    if len(source) == 0 or len(target) == 0:
        return 0.0, float("nan")
    src, src_nrm, tgt, nrm = _correspondences(source, target, transform, dist)
    # Partners must face the same way: single-sided views of a slab or shell otherwise fit
    # just as well turned over (front face onto back face).
    same_side = np.einsum("ij,ij->i", src_nrm, nrm) > NORMAL_AGREEMENT
    if not same_side.any():
        return 0.0, float("nan")
    r = np.einsum("ij,ij->i", src[same_side] - tgt[same_side], nrm[same_side])
    return same_side.sum() / len(source), float(np.sqrt(np.mean(r * r)))


def _pair_overlap(src, tgt, transform, dist):
    """Symmetric overlap: the smaller fraction of the two directions, the larger RMS."""
    f1, r1 = _overlap(src, tgt, transform, dist)
    f2, r2 = _overlap(tgt, src, np.linalg.inv(transform), dist)
    rmse = float(np.nanmax([r1, r2])) if np.isfinite([r1, r2]).any() else float("nan")
    return min(f1, f2), rmse


def _p2plane_information(source, target, transform, dist):
    """6x6 information matrix (rotation, translation; target frame) of point-to-plane
    correspondences: sum of J^T J with J = [p x n, n].

    Why not open3d's get_information_matrix_from_point_clouds: it is point-to-point and
    claims every direction is constrained; two views sharing only a flat strip constrain
    three directions, and the pose graph must leave the other three to other edges.
    """
    _, _, tgt, nrm = _correspondences(source, target, transform, dist)
    j = np.hstack([np.cross(tgt, nrm), nrm])
    return np.einsum("ni,nj->ij", j, j)


def _match_features(f_src, f_tgt, ratio):
    """Feature correspondences passing Lowe's ratio test, as (M, 2) index pairs.

    Why the ratio test: on a body of revolution most FPFH features are alike; only the
    distinctive ones (edges, attached features) carry information about the rotation.
    """
    a = np.asarray(f_src.data, np.float64).T
    b = np.asarray(f_tgt.data, np.float64).T
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    if d2.shape[1] < 2:
        return np.zeros((0, 2), np.int64)
    rows = np.arange(len(a))
    two = np.argpartition(d2, 1, axis=1)[:, :2]   # the two nearest, the first the nearest
    best, second = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
    keep = np.sqrt(np.maximum(best, 0)) < ratio * np.sqrt(np.maximum(second, 0))
    return np.stack([rows[keep], two[keep, 0]], axis=1)


def _ransac_guesses(src, tgt, f_src, f_tgt, voxel, p):
    """Candidate transforms source -> target from RANSAC over FPFH correspondences.

    A hypothesis is scored by the number of feature correspondences it explains (on a
    nearly symmetric part geometric overlap hardly tells rotations apart; the distinctive
    features agree only with the right one). Returns the best few distinct hypotheses.
    """
    corr = _match_features(f_src, f_tgt, p["feature_ratio"])
    if len(corr) < 3:
        return []
    a, b = src.pts[corr[:, 0]], tgt.pts[corr[:, 1]]
    na, nb = src.nrm[corr[:, 0]], tgt.nrm[corr[:, 1]]
    rng = np.random.default_rng(int(p["seed"]))
    inlier = 1.5 * voxel
    idx = rng.integers(0, len(corr), size=(int(p["ransac_samples"]), 3))
    ta, tb = a[idx], b[idx]
    la = np.linalg.norm(ta - ta[:, [1, 2, 0]], axis=2)
    lb = np.linalg.norm(tb - tb[:, [1, 2, 0]], axis=2)
    # Rigid motions keep edge lengths; short edges give ill-conditioned rotations.
    ok = ((np.minimum(la, lb) >= 0.9 * np.maximum(la, lb)).all(axis=1)
          & (la.min(axis=1) > 2 * inlier))
    if not ok.any():
        return []
    hyp = kabsch(ta[ok], tb[ok])
    # A correspondence supports a hypothesis when it lands close and facing the same way.
    counts = np.concatenate([
        ((np.linalg.norm(np.einsum("kij,nj->kni", h[:, :3, :3], a) + h[:, None, :3, 3] - b,
                         axis=2) < inlier)
         & (np.einsum("kij,nj,ni->kn", h[:, :3, :3], na, nb) > NORMAL_AGREEMENT)).sum(axis=1)
        for h in np.array_split(hyp, max(1, len(hyp) // 256))])
    out = []
    for k in np.argsort(-counts, kind="stable"):
        if len(out) == p["global_candidates"] or counts[k] < 3:
            break
        h = hyp[k]
        if any(_rotation_deg(h[:3, :3] @ o[:3, :3].T) < 10.0 for o in out):
            continue  # non-maximum suppression: one candidate per rotation
        inl = np.linalg.norm(a @ h[:3, :3].T + h[:3, 3] - b, axis=1) < inlier
        out.append(kabsch(a[None, inl], b[None, inl])[0])
    return out


def _fgr_guess(src, tgt, f_src, f_tgt, voxel, p):
    """Fast global registration (Zhou et al. 2016) over the same features."""
    o3d.utility.random.seed(int(p["seed"]))
    opt = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * voxel)
    return _quantise(np.asarray(reg.registration_fgr_based_on_feature_matching(
        src.pcd(), tgt.pcd(), f_src, f_tgt, opt).transformation))


def _hint_guesses(src, tgt, steps, hint):
    """Rotations by +-steps*step_deg about the hinted axis through the mean centroid (the
    axis position is unknown; the part sits near it, and ICP finds the rest)."""
    axis = _axis_vector(hint.get("axis", "y"))
    centre = 0.5 * (src.pts.mean(axis=0) + tgt.pts.mean(axis=0))
    return [_screw(axis, centre, s * steps * float(hint["step_deg"])) for s in (1.0, -1.0)]


def _tukey(r, c):
    """Tukey biweight weights of residuals ``r`` for kernel width ``c``."""
    u = np.clip(1.0 - (r / c) ** 2, 0.0, None)
    return u * u


def _robust_sigma(r):
    """Noise (sigma) of residuals from their median absolute deviation."""
    return 1.4826 * float(np.median(np.abs(r - np.median(r))))


def _icp_step(src, tgt, nrm, kernel, kernel_floor, point_weight=0.0, point_kernel=None):
    """One Gauss-Newton step of weighted point-to-plane ICP: the 4x4 motion (target frame)
    that best moves ``src`` onto the tangent planes of its partners, how far it moves them
    (RMS, mm), and the Tukey width used; or None.

    The width is ``kernel`` (mm), but at least ``kernel_floor`` times the residuals' robust
    noise when that is given. The 6x6 normal equations are summed with einsum (a fixed
    order: the same bits every run) about the partners' centroid (well conditioned) and
    solved by least squares (directions a pair does not constrain are left unmoved).
    """
    r = np.einsum("ij,ij->i", src - tgt, nrm)
    if kernel_floor is not None:
        kernel = max(kernel, kernel_floor * _robust_sigma(r))
    w = _tukey(r, kernel)
    if np.count_nonzero(w) < 6:
        return None
    centre = np.einsum("n,ni->i", w, src) / w.sum()
    d = src - centre
    j = np.hstack([np.cross(d, nrm), nrm])
    jw = j * w[:, None]
    a, b = np.einsum("ni,nj->ij", jw, j), np.einsum("ni,n->i", jw, r)
    if point_weight > 0:
        # A weak point-to-point term: along a plane point-to-plane feels nothing, while
        # the rims of faces and holes pull the points into place.
        e = src - tgt
        wp = point_weight * _tukey(np.sqrt(np.einsum("ij,ij->i", e, e)), point_kernel)
        dd = np.einsum("n,ni,nj->ij", wp, d, d)
        sk = np.einsum("n,ni->i", wp, d)
        skew = np.array([[0, -sk[2], sk[1]], [sk[2], 0, -sk[0]], [-sk[1], sk[0], 0]])
        a[:3, :3] += np.trace(dd) * np.eye(3) - dd
        a[:3, 3:] += skew
        a[3:, :3] -= skew
        a[3:, 3:] += wp.sum() * np.eye(3)
        b[:3] += np.einsum("n,ni->i", wp, np.cross(d, e))
        b[3:] += np.einsum("n,ni->i", wp, e)
    x = np.linalg.lstsq(a, -b, rcond=1e-12)[0]
    step = np.eye(4)
    step[:3, :3] = cv2.Rodrigues(x[:3])[0]
    step[:3, 3] = centre + x[3:] - step[:3, :3] @ centre
    moved = np.linalg.norm(x[:3]) * np.sqrt(np.einsum("ni,ni->", d, d) / len(d)) + np.linalg.norm(x[3:])
    return step, float(moved), kernel


def icp_point_to_plane(source, target, init, dist, kernel, iterations=30, min_cos=None,
                       tol=1e-6, noise_sigmas=None, shrink=0.7, point_weight=0.0):
    """Robust point-to-plane ICP of ``source`` onto ``target`` (both _Cloud), deterministic.

    Parameters
    ----------
    source, target : _Cloud
        Points and unit normals (mm) in their own frames.
    init : (4, 4) float64, source -> target start.
    dist : float, mm. Partners farther apart are not partners.
    kernel : float, mm
        Tukey width of the point-to-plane residual at the start.
    iterations : int, the most Gauss-Newton steps.
    min_cos : float, optional
        Partners whose normals make a larger angle than ``arccos(min_cos)`` are rejected:
        they lie on different faces (across an edge), and pairing them biases the pose.
    tol : float, mm. Stop when a step moves the points by less than this (RMS).
    noise_sigmas : float, optional
        When given, the width shrinks by ``shrink`` per step down to ``noise_sigmas`` times
        the robust (MAD) noise of the residuals. Why gradually: a narrow kernel at once
        would reject the very partners (on small faces that alone fix a sliding direction)
        that are still too far off.

    Returns
    -------
    (4, 4) float64, source -> target.
    """
    t = np.array(init, np.float64)
    width = float(kernel)
    for _ in range(int(iterations)):
        src, src_nrm, tgt, nrm = _correspondences(source, target, t, dist)
        if min_cos is not None:
            keep = np.einsum("ij,ij->i", src_nrm, nrm) >= min_cos
            src, tgt, nrm = src[keep], tgt[keep], nrm[keep]
        res = (_icp_step(src, tgt, nrm, width, noise_sigmas, point_weight, dist)
               if len(src) >= 6 else None)
        if res is None:
            break
        t = res[0] @ t
        annealed = noise_sigmas is None or res[2] > width
        if res[1] < tol and annealed:
            break
        if noise_sigmas is not None:
            width *= shrink
    return t


def _icp(src_levels, tgt_levels, levels, init, p, final=True):
    """Point-to-plane ICP with a Tukey kernel, from the coarse to the fine level.

    Why the kernel: partners across sharp edges and at the view boundaries are not on the
    same surface; unweighted they bias the weakly constrained directions. At each level the
    kernel width is the level's voxel; at the end (``final``) it is ``tukey_sigmas`` times
    the robust (MAD) noise of the residuals, and partners must face the same way.
    """
    t = np.asarray(init, np.float64)
    for src, tgt, v in zip(src_levels, tgt_levels, levels):
        t = icp_point_to_plane(src, tgt, t, p["corr_factor"] * v, v, p["icp_iterations"],
                               tol=p["icp_tol"] * v)
    if final:
        src, tgt, v = src_levels[-1], tgt_levels[-1], levels[-1]
        t = icp_point_to_plane(src, tgt, t, p["corr_factor"] * v, v, p["icp_iterations"],
                               np.cos(np.deg2rad(p["normal_max_deg"])), tol=p["icp_tol"] * v,
                               noise_sigmas=p["tukey_sigmas"])
    return t


def surface_variation(points, neighbours=20) -> float:
    """Median of lambda_min / (sum of lambdas) of the local covariances of (N, 3) points:
    ~0 for points on a surface, ~0.2 or more for points spread through a volume (noise, a
    failed pose)."""
    pcd = _to_pcd(points)
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    ev = np.linalg.eigvalsh(np.asarray(pcd.covariances))
    return float(np.median(ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-30)))


class _Poses:
    """The per-pose level clouds and the ICP / overlap helpers over them."""

    def __init__(self, pts, nrm, levels, p):
        self.levels, self.p = levels, p
        # The finest level is made of measured points (see _fine_cloud); the others of
        # voxel averages (smooth, fewer points: what the global search needs).
        self.pcd = [[_level_cloud(pts[k], nrm[k], v) for v in levels[:-1]]
                    + [_fine_cloud(pts[k], levels[-1], p["normal_neighbours"], p["edge_ratio"])]
                    for k in range(len(pts))]
        self.unusable = {}
        for k, lv in enumerate(self.pcd):
            # fewer coarse points than this cannot give FPFH features or ICP a chance
            if len(lv[0]) < 30:
                self.unusable[k] = f"too few points ({len(lv[0])} at {levels[0]:.2f} mm voxels)"
            elif (sv := surface_variation(lv[0].pts)) > p["max_surface_variation"]:
                self.unusable[k] = (f"points do not lie on a surface (surface variation {sv:.2f} > "
                                    f"{p['max_surface_variation']})")
        self.usable = [k not in self.unusable for k in range(len(pts))]
        # Features at the two coarsest levels: the coarse one sees the part's shape, the
        # next one smaller details (holes, steps) that a flat part is told apart by.
        self.feat_levels = list(range(min(2, len(levels))))
        self.feats = [[_fpfh(lv[m], levels[m]) if ok else None for m in self.feat_levels]
                      for lv, ok in zip(self.pcd, self.usable)]
        self.d_fine = p["corr_factor"] * levels[-1]

    def fine(self, k):
        return self.pcd[k][-1]

    def refine(self, i, j, init):
        """ICP i -> j from ``init`` over all levels; (transform, fitness, rmse)."""
        t = _icp(self.pcd[i], self.pcd[j], self.levels, init, self.p)
        fit, rmse = _pair_overlap(self.fine(i), self.fine(j), t, self.d_fine)
        return t, fit, rmse

    def refine_on_turntable(self, i, j, axis, point, angle_deg):
        """ICP i -> j turning about a known axis line only (one angle), from the rotation by
        ``angle_deg``, over all levels; (transform, fitness, rmse, angle_deg).

        Why: two views that share only a plate or an extruded profile leave free ICP
        directions to slide along (a plate's own plane, the profile's length: 49 mm on the
        welded T-joint's front views); a pose on the turntable can only turn.
        """
        p = self.p
        min_cos = np.cos(np.deg2rad(p["normal_max_deg"]))
        angles = [np.deg2rad(angle_deg), 0.0]
        for lv, v in enumerate(self.levels):
            pair, dist = [self.pcd[i][lv], self.pcd[j][lv]], p["corr_factor"] * v
            angles = turntable_adjust(pair, axis, point, angles, dist, dist, p["icp_iterations"],
                                      min_cos, 0.0, shrink=1.0, fixed=1, fit_axis=False)[2]
        angles = turntable_adjust(pair, axis, point, angles, dist, v, p["icp_iterations"], min_cos,
                                  p["tukey_sigmas"], fixed=1, fit_axis=False)[2]
        t = _quantise(_screw(axis, point, np.degrees(angles[0])))
        return (t, *_pair_overlap(self.fine(i), self.fine(j), t, self.d_fine),
                float(np.degrees(angles[0])))

    def guesses(self, i, j, steps, hint):
        """Initial transforms i -> j: RANSAC and FGR on the features of the two coarsest
        levels, the identity and, with a hint, the hinted rotations."""
        out = [np.eye(4)]
        for m in self.feat_levels:
            a, b, v = self.pcd[i][m], self.pcd[j][m], self.levels[m]
            fa, fb = self.feats[i][m], self.feats[j][m]
            out += _ransac_guesses(a, b, fa, fb, v, self.p)
            out.append(_fgr_guess(a, b, fa, fb, v, self.p))
        if hint is not None:
            out += _hint_guesses(self.pcd[i][0], self.pcd[j][0], steps, hint)
        return out

    def coarse(self, i, j, init):
        """(score, transform): ICP on the two coarsest levels, scored by the overlap within
        the second level's voxel (tight: it tells near-misses from alignment)."""
        nc = min(2, len(self.levels))
        a, b, v = self.pcd[i][:nc], self.pcd[j][:nc], self.levels[:nc]
        t = _icp(a, b, v, init, self.p, final=False)
        return _pair_overlap(a[-1], b[-1], t, v[-1])[0], t

    def finish(self, i, j, ranked):
        """The best of the ranked coarse results after ICP down to the finest level, scored
        by the overlap within the finest voxel; (transform, fitness, rmse)."""
        nc = min(2, len(self.levels))
        best = None
        for _, t in ranked[:2]:
            t = _icp(self.pcd[i][nc - 1:], self.pcd[j][nc - 1:], self.levels[nc - 1:], t, self.p)
            score = _pair_overlap(self.fine(i), self.fine(j), t, self.levels[-1])[0]
            if best is None or score > best[0]:
                best = (score, t)
        t = best[1]
        return (t, *_pair_overlap(self.fine(i), self.fine(j), t, self.d_fine))

    def edge_ok(self, fit, rmse):
        p = self.p
        return fit >= p["min_fitness"] and np.isfinite(rmse) and rmse <= p["max_rmse_ratio"] * self.d_fine

    def reject_reason(self, fit, rmse):
        p = self.p
        if fit < p["min_fitness"]:
            return f"overlap {fit:.2f} < min_fitness {p['min_fitness']}"
        return f"point-to-plane RMS {rmse:.3f} mm > {p['max_rmse_ratio']} * {self.d_fine:.3f} mm"


def _distinct(motions, rot_deg, dist_mm, centre):
    """The motions (score-sorted (score, 4x4) pairs) that differ from every better one."""
    out = []
    for s, t in motions:
        if all(max(np.divide(_discrepancy(t, u, centre), (rot_deg, dist_mm))) > 1 for _, u in out):
            out.append((s, t))
    return out


def _neighbour_search(data, pairs, hint, centre, steps):
    """Global registration of the neighbour pairs, sharing what each pair found.

    Every turntable step is the same motion in the (fixed) camera frame, so a motion that
    aligns one pair is a good start for the others: the best few distinct coarse results
    of every pair are tried on every other pair. A pair whose own features failed (a flat
    or symmetric view) is then found from its neighbours' motion. ``steps`` {pair: the
    turntable steps it spans, nominally}: a pair across poses that failed earlier spans
    more than one, and is tried with the motions of the pairs of as many steps, and a single
    step's applied that many times. Returns {pair: (transform, fitness, rmse)}.
    """
    def best_first(results):
        return sorted(results, key=lambda r: -r[0])

    best = data.p["shared_motions"]
    tried = {(i, j): best_first(data.coarse(i, j, g) for g in data.guesses(i, j, steps[(i, j)], hint))
             for i, j in pairs}
    # a pool of distinct motions per count of steps spanned: the best few of each such pair
    pools = {}
    for m in set(steps[pair] for pair in pairs):
        found = [r for pair, res in tried.items() if steps[pair] == m for r in res[:best]]
        pools[m] = _distinct(best_first(found), 2.0, data.levels[0], centre)
    out = {}
    for pair in pairs:
        own, m = tried[pair], steps[pair]
        motions = list(pools[m])
        if m != 1:   # and a single step's motions, made m steps
            motions += [(s, np.linalg.matrix_power(t, m)) for s, t in pools.get(1, [])]
        shared = [data.coarse(*pair, t) for _, t in motions if not any(t is u for _, u in own[:best])]
        out[pair] = data.finish(*pair, best_first(own + shared))
    return out


# ----------------------------------------------------------------------------- turntable

def turntable_consensus(relative, steps=None, axis_tol_deg=2.0, step_tol_deg=2.0, guess=None,
                        score=None):
    """The rotation axis (line) and step most relative motions agree with.

    Parameters
    ----------
    relative : list of (4, 4) float arrays
        Motions of one pose's frame into another's, mm.
    steps : list of int, optional
        Turntable steps each motion spans (signed: -2 for two steps back); all 1 when None.
        A motion of ``s`` steps predicts a rotation of ``s`` times the step about the axis.
    axis_tol_deg, step_tol_deg : float
        A motion supports a candidate when its rotation axis is within ``axis_tol_deg`` of
        the candidate's (not checked for motions under 20 deg, whose axis is poorly defined)
        and its rotation within ``step_tol_deg`` of the candidate's prediction for it.
    guess : dict, optional
        An earlier consensus (``axis``, ``step_deg``). Steps that differ by 180 deg predict
        the same rotation for every even step count; among candidates of equal support the
        one whose step rotation is nearest the guess's wins.
    score : callable, optional
        ``score(candidate) -> float`` of a candidate result (the dict returned): among
        candidates of equal support (and nearness to the guess) from different motions, the
        highest wins (within 0.01). Then the one whose supporters span the fewest steps, and
        the smallest step.

    Returns
    -------
    dict or None
        ``axis`` (3,) unit vector, ``point`` (3,) mm (a point of the axis line),
        ``step_deg`` (right-handed about ``axis``), ``inliers`` (indices into ``relative``).
        None when ``relative`` is empty or no motion turns by :data:`MIN_STEP_DEG` a step
        or more (a stalled turntable: no axis).
    """
    if not relative:
        return None
    steps = np.ones(len(relative), int) if steps is None else np.asarray(steps, int)
    rv = np.array([_rotvec(t[:3, :3]) for t in relative])
    ang = np.linalg.norm(rv, axis=1)
    axes = rv / np.maximum(ang, 1e-12)[:, None]
    # Candidates: every per-step angle a motion allows, s * phi = +-theta (mod 2 pi), |phi| <= pi.
    # A step of (almost) none is a stalled turntable's: it gives no axis, and would leave the
    # poses that did turn without a model.
    least = np.deg2rad(MIN_STEP_DEG)
    cands = [(axes[k], phi) for k in range(len(relative)) for sign in (1, -1)
             for m in range(-abs(steps[k]), abs(steps[k]) + 1)
             for phi in [(sign * ang[k] + 2 * np.pi * m) / steps[k]]
             if abs(sign * ang[k] + 2 * np.pi * m) <= np.pi * abs(steps[k]) + 1e-9 and abs(phi) >= least]
    if not cands:
        return None

    turned = ang >= least                # a stall's motion supports no step

    def support(axis, phi):
        rot = np.array([_rotation_deg(cv2.Rodrigues(axis * phi * s)[0].T @ t[:3, :3])
                        for s, t in zip(steps, relative)])
        tilt = np.degrees(np.arccos(np.clip(np.abs(axes @ axis), -1.0, 1.0)))
        return (rot <= step_tol_deg) & ((tilt <= axis_tol_deg) | (ang < np.deg2rad(20.0))) & turned

    # The most support wins; among equals, the one nearest the guess; among candidates of
    # different supporters, the caller's score (how well the candidate predicts every pair:
    # one wrong registration supports a candidate as much as one right one), within 0.01;
    # then the one whose supporters span the fewest steps (a single step's views overlap
    # the most), and the smallest step.
    guess_r = None if guess is None else cv2.Rodrigues(
        np.asarray(guess["axis"], np.float64) * np.deg2rad(guess["step_deg"]))[0]

    def near(axis, phi):
        return 0.0 if guess_r is None else -_rotation_deg(cv2.Rodrigues(axis * phi)[0].T @ guess_r)

    scored = [(support(a, phi), a, phi) for a, phi in cands]
    rank = [(c[0].sum(), near(c[1], c[2])) for c in scored]
    top = max(rank)
    if top[0] == 0:                          # only stalls gave candidates
        return None
    tied = {}     # one fit per inlier set and step (to a degree, about one sense of the axis)
    for c, r in zip(scored, rank):
        inl = np.flatnonzero(c[0])
        if r == top:
            turn = np.degrees(c[2]) * np.sign(c[1] @ axes[inl[0]])
            tied.setdefault((tuple(inl), round(float(turn))), (inl, c))
    fits = [f for f in (_consensus_fit(relative, steps, rv, ang, axes, inl, c[1], c[2])
                        for inl, c in tied.values()) if f is not None]
    if not fits:
        return None
    if score is not None and len({tuple(f["inliers"]) for f in fits}) > 1:
        # a step of each inlier set: what the pairs turned by it overlap (alike within a
        # hundredth, for a score of the pairs' mean overlap: the same)
        scores = [score(f) for f in fits]
        fits = [f for f, sc in zip(fits, scores) if sc >= max(scores) - 0.01]
    # Even step counts alone cannot tell a step from the one 180 deg off: the smaller turn,
    # as a turntable of over 90 deg a step leaves views that hardly overlap.
    return min(fits, key=lambda f: (np.abs(steps[f["inliers"]]).sum(), abs(f["step_deg"])))


def _consensus_fit(relative, steps, rv, ang, axes, inl, axis_guess, phi):
    """:func:`turntable_consensus`'s result from one candidate's inliers (None where they
    give no axis or a step under :data:`MIN_STEP_DEG`)."""
    # Axis: the inliers' axes, sign-aligned and weighted by how well each angle defines it.
    sign = np.sign(axes[inl] @ axis_guess)
    w = np.sin(np.minimum(ang[inl], np.pi - 1e-6) / 2.0)
    axis = ((axes[inl] * sign[:, None]) * w[:, None]).sum(axis=0)
    if not np.linalg.norm(axis) > 0:        # no inlier turned: no axis to tell
        return None
    axis /= np.linalg.norm(axis)
    # Step: least squares over the inliers' angles about that axis, each unwrapped to its
    # prediction (a motion of s steps weighs s times more: its angle is s steps' worth).
    theta = (rv[inl] @ axis)
    pred = phi * steps[inl]
    theta += 2 * np.pi * np.round((pred - theta) / (2 * np.pi))
    step = float(np.degrees((steps[inl] * theta).sum() / (steps[inl] ** 2).sum()))
    if abs(step) < MIN_STEP_DEG:
        return None
    # Point on the axis: (I - R) p = t - (a.t) a for every inlier, least squares.
    rows, rhs = [], []
    for k in inl:
        r, t = relative[k][:3, :3], relative[k][:3, 3]
        rows.append(np.eye(3) - r)
        rhs.append(t - axis * (axis @ t))
    point = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return {"axis": axis, "point": point, "step_deg": step, "inliers": inl.tolist()}


def _chained(steps):
    """The transform into pose 0 of the pose reached by ``steps`` (4x4 each, pose k ->
    pose k + 1) from pose 0."""
    pose = np.eye(4)
    for step in steps:
        pose = pose @ np.linalg.inv(step)
    return pose


def step_counts(relative, tt, axis_tol_deg=2.0, step_tol_deg=2.0, nominal=None) -> np.ndarray:
    """How many turntable steps each neighbour motion spans: its nominal count, or the whole
    number ``m`` (0 to :data:`MAX_STEPS_SPANNED`, or the nominal count where more) of
    consensus steps about its axis whose rotation is the nearest the motion's, where within
    ``step_tol_deg`` of it (and the motion's axis, where it turns 20 deg or more, within
    ``axis_tol_deg`` of the consensus's).

    A turntable that stalls between two poses gives the same view twice (0 steps); one that
    skips a step gives 2. Taken as one step, such a pair disagrees with the turntable, and
    re-registered turning one step it fits wrongly, or not at all (a part nearly symmetric
    about the axis fits at any angle), and so do the poses after it. A motion that is no
    whole number of steps (a turn ICP got wrong, a pair that did not register) keeps its
    nominal count; the caller checks a count of 0 further (:func:`_confirm_stalls`: a slide
    without a turn).

    Parameters
    ----------
    relative : list of (4, 4) float arrays or None
        Each neighbour pair's motion (pose k -> pose k + 1), None where not registered.
    tt : dict
        :func:`turntable_consensus`'s ``axis`` and ``step_deg``.
    nominal : (len(relative),) int, optional
        The steps each pair spans by the poses' places in the archive (2 across a pose that
        failed earlier); all 1 when None.

    Returns
    -------
    counts : (len(relative),) int
    """
    axis = np.asarray(tt["axis"], np.float64)
    counts = np.ones(len(relative), int) if nominal is None else np.array(nominal, int)
    for k, t in enumerate(relative):
        if t is None:
            continue
        rv = _rotvec(t[:3, :3])
        ang = float(np.linalg.norm(rv))
        if ang >= np.deg2rad(20.0) and np.degrees(np.arccos(min(1.0, abs(rv @ axis) / ang))) > axis_tol_deg:
            continue
        # the nearest whole number of steps: a step under twice the tolerance is within it
        # of both its neighbours
        off = [_rotation_deg(cv2.Rodrigues(axis * np.deg2rad(m * tt["step_deg"]))[0].T @ t[:3, :3])
               for m in range(max(MAX_STEPS_SPANNED, counts[k]) + 1)]
        m = int(np.argmin(off))
        if off[m] <= step_tol_deg:
            counts[k] = m
    return counts


def _fits_turned(data, edge, steps, tt) -> bool:
    """Whether the pair of ``edge``, registered turning about the axis line only from
    ``steps`` consensus steps, stays at that turn (within the step tolerance) and fits at
    least :data:`STALL_FIT_SHARE` of the overlap ``edge`` has: what a part symmetric about
    the axis does at any turn, so its count cannot be told from the views."""
    p = data.p
    angle_deg = steps * tt["step_deg"]
    _, fit, rmse, angle = data.refine_on_turntable(edge["source"], edge["target"], tt["axis"],
                                                   tt["point"], angle_deg)
    stays = abs((angle - angle_deg + 180.0) % 360.0 - 180.0) <= p["step_tol_deg"]
    return stays and data.edge_ok(fit, rmse) and fit >= STALL_FIT_SHARE * edge["fitness"]


def _confirm_stalls(data, edges, counts, tt, centre, tol_mm, nominal) -> np.ndarray:
    """``counts`` (:func:`step_counts`) with each pair counted 0 steps kept at 0 only where
    its motion moves the part's ``centre`` within ``tol_mm`` (a slide is no stall) and the
    pair turned its ``nominal`` steps does not fit as well (:func:`_fits_turned`): a part
    nearly symmetric about the axis (or a fixture in view) fits a real step at no motion
    too, and then the regular step is the likelier. Turned its nominal steps, a stall's
    views fit less (they overlap less) or turn back to no motion."""
    counts = counts.copy()
    for k in np.flatnonzero(counts == 0):
        e = edges[(k, k + 1)]
        if _discrepancy(e["transform"], np.eye(4), centre)[1] > tol_mm or _fits_turned(data, e, nominal[k], tt):
            counts[k] = nominal[k]
    return counts


def _recount(data, edge, count, tt, centre, tol_mm) -> int:
    """The whole number of steps (1 or more, not ``count``) a neighbour pair registered
    from its predicted turn of ``count`` steps went on to, or 0 where it did not: its
    motion turns that many steps about the axis line (within the step tolerance, and the
    part's ``centre`` within ``tol_mm``: a slide is no turn), and the pair turned its
    ``count`` steps does not fit as well (:func:`_fits_turned`). A part symmetric about
    the axis fits both: the predicted count is kept."""
    if not edge["accepted"]:
        return 0
    p = data.p
    m = int(step_counts([edge["transform"]], tt, p["axis_tol_deg"], p["step_tol_deg"], [count])[0])
    if m < 1 or m == count:
        return 0
    rot, move = _discrepancy(edge["transform"], _screw(tt["axis"], tt["point"], m * tt["step_deg"]), centre)
    if rot > p["step_tol_deg"] or move > tol_mm or _fits_turned(data, edge, count, tt):
        return 0
    return m


#: turned one step, a pair counted as a stall that keeps this share of its overlap is taken
#: to have turned (a part symmetric about the axis)
STALL_FIT_SHARE = 0.9
#: a consensus step smaller than this (deg) is a stalled turntable's (ICP's rotations are
#: good to a few hundredths of a degree)
MIN_STEP_DEG = 1.0
#: the reason of a usable pose that no pair registered (the merge stage adds each pair's)
NO_REGISTRATION = "no accepted registration to any other pose"
#: the most steps a neighbour pair is taken to span (a turntable that skipped steps)
MAX_STEPS_SPANNED = 3


def _coarse_turntable(data, tt, position):
    """The consensus's axis line fitted to every usable pose at once, over all levels but
    the finest (:func:`turntable_adjust`, the poses turned by the consensus step).

    The angles stay: a step's rotation is what a sliding pair still gets right, and freed
    here, a group of poses tied to the others only by thin rims (a plate's back views)
    turned 15 deg away while the line came back from 12 mm off (the bracket, 320 x 240).

    ``position`` (P,): each pose's place on the turntable, in steps from the first pose
    (:func:`step_counts` summed).

    Returns
    -------
    axis (3,), point (3,) mm, and ``angles`` (P,) rad: each pose's rotation into the first
    usable pose's frame, the consensus step's multiples.
    """
    p = data.p
    n = len(data.pcd)
    nodes = [k for k in range(n) if data.usable[k]]
    angles = np.deg2rad(-(np.asarray(position) - position[nodes[0]]) * tt["step_deg"])
    axis, point = tt["axis"], tt["point"]
    min_cos = np.cos(np.deg2rad(p["normal_max_deg"]))
    # The kernel is the partners' distance, and stays: from a line mm off, the residuals are
    # alike, their spread (what the final fit narrows its kernel to) small, and a kernel
    # narrowed to it stalled half-way (6 of 12 mm).
    for lv, v in enumerate(data.levels[:-1]):
        dist = p["corr_factor"] * v
        axis, point, _, _ = turntable_adjust(
            [data.pcd[k][lv] for k in nodes], axis, point, angles[nodes], dist, dist,
            p["icp_iterations"], min_cos, 0.0, shrink=1.0, fit_angles=False)
    return axis, point, angles


def _nominal_steps(n, positions, places) -> dict:
    """{(k, k + 1): steps, and (n - 1, 0) for n > 2} the neighbour pairs span by the poses'
    places in the archive (:func:`register_poses`' ``positions`` and ``places``)."""
    pos = np.arange(n) if positions is None else np.asarray(positions)
    if pos.shape != (n,) or pos.dtype.kind not in "iu" or (n > 1 and np.any(np.diff(pos) < 1)):
        raise ValueError(f"positions must be {n} increasing whole numbers (one per cloud), got {positions!r}")
    places = int(pos[-1] + 1) if places is None else int(places)
    if n and (pos[0] < 0 or pos[-1] >= places):
        raise ValueError(f"positions {pos.tolist()} must lie in 0 .. places - 1 = {places - 1}")
    out = {(k, k + 1): int(pos[k + 1] - pos[k]) for k in range(n - 1)}
    if n > 2:
        out[(n - 1, 0)] = int(places - pos[-1] + pos[0])
    return out


# ----------------------------------------------------------------------------- the graph

def _optimise(nodes, edges, init, prior, prior_weight, ref):
    """Pose-graph optimisation over ``nodes``; data edges plus weak prior edges."""
    index = {k: m for m, k in enumerate(nodes)}
    graph = reg.PoseGraph()
    for k in nodes:
        graph.nodes.append(reg.PoseGraphNode(init[k]))
    mean_info = np.mean([e["information"] for e in edges], axis=0)
    for e in edges:
        graph.edges.append(reg.PoseGraphEdge(index[e["source"]], index[e["target"]],
                                             e["transform"], e["information"], uncertain=False))
    for s, t, transform in prior:
        graph.edges.append(reg.PoseGraphEdge(index[s], index[t], transform,
                                             prior_weight * mean_info, uncertain=False))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(
            graph, reg.GlobalOptimizationLevenbergMarquardt(),
            reg.GlobalOptimizationConvergenceCriteria(),
            reg.GlobalOptimizationOption(max_correspondence_distance=1.0,
                                         edge_prune_threshold=0.0,
                                         preference_loop_closure=1.0,
                                         reference_node=index[ref]))
    to_ref = np.linalg.inv(np.asarray(graph.nodes[index[ref]].pose))
    out = list(init)
    for k in nodes:
        out[k] = _quantise(to_ref @ np.asarray(graph.nodes[index[k]].pose))
    return out


def _multiview_refine(poses, nodes, ref, data, p):
    """Each pose against the union of the others (fine level), ``refine_sweeps``
    Gauss-Seidel sweeps in pose order, the reference fixed: robust point-to-plane ICP with
    partners facing the same way. Deterministic (numpy sums, exact neighbours), so the
    same (quantised) start gives the same bits."""
    min_cos = np.cos(np.deg2rad(p["normal_max_deg"]))
    for _ in range(int(p["refine_sweeps"])):
        for k in nodes:
            if k == ref:
                continue
            others = [m for m in nodes if m != k]
            union = _union([data.fine(m) for m in others], [poses[m] for m in others])
            poses[k] = icp_point_to_plane(data.fine(k), union, poses[k], data.d_fine,
                                          data.levels[-1], p["refine_iterations"], min_cos,
                                          tol=1e-5 * data.levels[-1],
                                          noise_sigmas=p["tukey_sigmas"],
                                          point_weight=p["point_weight"])
    return poses


# ----------------------------------------------------------------------------- turntable model

def _perpendicular_basis(axis):
    """Two unit vectors (3,) perpendicular to unit ``axis`` and to each other."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _turntable_poses(axis, point, angles):
    """Pose -> reference transforms (K, 4, 4) of a turntable: rotations by ``angles`` (rad)
    about the line through ``point`` (mm) along ``axis``."""
    return [_screw(axis, point, np.degrees(a)) for a in angles]


def _turntable_jacobians(axis, point, angles, centre, h=1e-6):
    """d(twist of each pose about ``centre``)/d(parameters), (K, 6, 4 + K), by central
    differences. Parameters: axis tilts (2, rad), axis shifts (2, mm) perpendicular to the
    axis, then one angle (rad) per pose. A twist (w, v) moves a point X by w x (X - c) + v."""
    u, v = _perpendicular_basis(axis)
    k = len(angles)
    base = [np.linalg.inv(t) for t in _turntable_poses(axis, point, angles)]
    jac = np.zeros((k, 6, 4 + k))
    for m in range(4 + k):
        twists = []
        for s in (h, -h):
            a, p, ang = axis, point, np.array(angles, np.float64)
            if m < 2:
                a = axis + s * (u, v)[m]
                a = a / np.linalg.norm(a)
            elif m < 4:
                p = point + s * (u, v)[m - 2]
            else:
                ang = ang.copy()
                ang[m - 4] += s
            moved = [t @ b for t, b in zip(_turntable_poses(a, p, ang), base)]
            # the rotation vector of a near-identity R is vee((R - R^T) / 2); cv2.Rodrigues
            # rounds rotations this small to zero
            twists.append(np.array([np.concatenate([0.5 * (d[[2, 0, 1], [1, 2, 0]] - d[[1, 2, 0], [2, 0, 1]]),
                                                    d[:3, :3] @ centre + d[:3, 3] - centre])
                                    for d in moved]))
        jac[:, :, m] = (twists[0] - twists[1]) / (2 * h)
    return jac


def _angles_about(axis, point, poses):
    """Signed rotation angle (rad) about unit ``axis`` of each pose -> reference transform:
    the angle by which it turns a vector perpendicular to the axis (``point`` unused: the
    angle does not depend on where the line lies)."""
    u, v = _perpendicular_basis(axis)
    return np.array([np.arctan2(t[:3, :3] @ u @ v, t[:3, :3] @ u @ u) for t in poses])


def _partners_among(clouds, poses, i, dist, min_cos):
    """Every point of pose ``i`` and its nearest partner among all other poses, in the
    reference frame: (points, partner points, partner normals, partner's pose index), only
    the pairs within ``dist`` (mm) whose normals agree to ``min_cos``."""
    x, xn = clouds[i].moved(poses[i])
    best = np.full(len(x), np.inf)
    owner = np.full(len(x), -1)
    tgt, tnrm = np.zeros_like(x), np.zeros_like(x)
    for j in range(len(clouds)):
        if j == i:
            continue
        idx, d = clouds[j].nearest(transform_points(np.linalg.inv(poses[j]), x))
        better = d < best
        best[better], owner[better] = d[better], j
        tgt[better] = transform_points(poses[j], clouds[j].pts[idx[better]])
        tnrm[better] = _apply_rotation(poses[j], clouds[j].nrm[idx[better]])
    keep = best <= dist
    if min_cos is not None:
        keep &= np.einsum("ij,ij->i", xn, tnrm) >= min_cos
    return x[keep], tgt[keep], tnrm[keep], owner[keep]


def turntable_adjust(clouds, axis, point, angles, dist, kernel, iterations=20, min_cos=None,
                     noise_sigmas=2.5, shrink=0.7, fixed=0, fit_axis=True, fit_angles=True):
    """All poses at once on one turntable: robust point-to-plane ICP of every pose against
    every other, over the turntable's parameters only (axis line, one angle per pose).

    Why: a free 6-dof pose can slide along what its overlaps do not constrain (a plate's
    own plane, a thin strip shared by a front and a back view); a pose on a turntable
    only turns about the one axis, which every pair measures together.

    Parameters
    ----------
    clouds : list of K _Cloud, points and unit normals (mm) in each pose's own frame.
    axis : (3,) unit vector; point : (3,) mm: the axis line in the reference frame.
    angles : (K,) float, rad: rotation of each pose's frame into the reference frame.
    dist : float, mm: partners farther apart are not partners.
    kernel : float, mm: Tukey width at the start; it shrinks by ``shrink`` per step down
        to ``noise_sigmas`` times the robust noise of the residuals.
    min_cos : float, optional: partners whose normals differ more are rejected.
    fixed : int: index of the pose whose angle stays (the reference frame's own pose).
    fit_axis : bool: False keeps the axis line as given and moves the angles only (two
        poses alone cannot tell a tilted axis from a slide along what they share).
    fit_angles : bool: False keeps the angles and moves the axis line only.

    Returns
    -------
    axis (3,), point (3,) mm, angles (K,) rad, and the (K, 4, 4) pose -> reference transforms.
    """
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    point, angles = np.asarray(point, np.float64), np.array(angles, np.float64)
    k = len(clouds)
    width = float(kernel)
    radius = np.sqrt(np.mean([np.mean(np.sum((c.pts - c.pts.mean(axis=0)) ** 2, axis=1))
                              for c in clouds]))
    for _ in range(int(iterations)):
        poses = _turntable_poses(axis, point, angles)
        centre = np.mean([transform_points(t, c.pts).mean(axis=0) for t, c in zip(poses, clouds)], axis=0)
        # the same line, its point level with the part: a tilt then pivots there, and does
        # not swing the part about a point far along the axis (where it drifted to 15 m)
        point = point + axis * (axis @ (centre - point))
        jac = _turntable_jacobians(axis, point, angles, centre)
        rows = [(i, *_partners_among(clouds, poses, i, dist, min_cos)) for i in range(k)]
        r_all = np.concatenate([np.einsum("ij,ij->i", x - y, nn) for _, x, y, nn, _ in rows])
        if len(r_all) < 6:
            break
        width_used = max(width, noise_sigmas * _robust_sigma(r_all)) if noise_sigmas else width
        h = np.zeros((4 + k, 4 + k))
        b = np.zeros(4 + k)
        for i, x, y, nn, own in rows:
            r = np.einsum("ij,ij->i", x - y, nn)
            w = _tukey(r, width_used)
            g = np.hstack([np.cross(x - centre, nn), nn])
            for j in np.unique(own):
                sel = own == j
                gq = np.einsum("nk,kq->nq", g[sel], jac[i] - jac[j])  # einsum: fixed order of sums
                h += np.einsum("n,ni,nj->ij", w[sel], gq, gq)
                b += np.einsum("n,ni,n->i", w[sel], gq, r[sel])
        free = [m for m in range(4 + k) if (fit_axis if m < 4 else fit_angles and m != 4 + fixed)]
        step = np.zeros(4 + k)
        step[free] = np.linalg.lstsq(h[np.ix_(free, free)], -b[free], rcond=1e-12)[0]
        u, v = _perpendicular_basis(axis)
        axis = axis + step[0] * u + step[1] * v
        axis /= np.linalg.norm(axis)
        point = point + step[2] * u + step[3] * v
        angles = angles + step[4:]
        # how far the step moves the points (mm): angles and tilts act at the part's radius
        moved = (np.abs(step[:2]).max() + np.abs(step[4:]).max()) * radius + np.abs(step[2:4]).max()
        if moved < 1e-4 * dist and (width_used > width or shrink >= 1.0):
            break
        width *= shrink
    return axis, point, angles, _turntable_poses(axis, point, angles)


def register_poses(clouds, normals=None, voxel_mm=None, hint=None, positions=None, places=None,
                   **params) -> dict:
    """Register turntable poses into the left camera frame of pose 0.

    Parameters
    ----------
    clouds : list of (N_i, 3) float arrays
        Measured points of each pose, mm, in that pose's left camera frame (camera at the
        origin), in turntable order. Non-finite rows are ignored.
    normals : list of (N_i, 3) float arrays or None, optional
        Per-point normals; estimated from the points when absent.
    voxel_mm : float, optional
        Coarse voxel size (mm) for the global registration; derived from the data when
        None (see :func:`voxel_levels`).
    hint : dict, optional
        Turntable hint ``{'axis': 'x'|'y'|'z' or 3-vector (camera frame), 'step_deg': float}``.
        Only seeds extra initial guesses; registration does not need it.
    positions : (P,) int, optional
        Each cloud's place among the archive's poses (increasing), where poses that failed
        earlier are not given: a neighbour pair across one spans two turntable steps, not
        one. ``range(P)`` when None.
    places : int, optional
        The archive's number of poses (a full turn's places, where the scan turns one);
        ``positions[-1] + 1`` when None.
    **params
        Overrides of :data:`DEFAULTS`; ``motion='free'`` replaces the final turntable
        adjustment by free multi-view ICP (a part moved by hand, a wobbling table).

    Returns
    -------
    dict
        ``transforms`` (P, 4, 4) float64, pose -> reference (pose 0) left frame, mm; NaN for
        poses left out. ``registered`` (P,) bool. ``fitness`` (P,) float64: overlap fraction
        with the other registered poses. ``inlier_rmse_mm`` (P,) float64: RMS point-to-plane
        distance of those overlapping points. ``reasons`` list of P strings ('' when
        registered). ``edges`` list of dicts (source, target, kind: 'neighbour', 'loop',
        or 'turntable' for a pair registered turning about the axis only, accepted, reason,
        pairwise_fitness, pairwise_rmse_mm, fitness, rmse_mm after the optimisation).
        ``turntable``: consensus ``axis`` (3,), ``point`` (3,) mm, ``step_deg``,
        ``loop_closure_deg`` (rotation left after chaining a full turn of neighbour pairs;
        None unless the poses make a full turn), ``angles_deg`` {pose index: rotation of
        that pose into the reference frame about ``axis``, deg} after the turntable
        adjustment (None with ``motion='free'``), ``steps_spanned`` (P - 1 counts: the
        consensus steps each neighbour pair k, k + 1 turned, :func:`step_counts`, or
        recounted where ICP from its predicted turn went on to another (:func:`_recount`):
        0 where the turntable stalled, the nominal count across poses not given, more where
        it skipped; the last-to-first pair is not counted), or None. ``voxel_mm`` coarse voxel,
        ``levels_mm`` the ICP voxel levels, ``spacing_mm`` point spacing,
        ``correspondence_mm`` the finest correspondence distance, ``reference`` the pose
        whose frame is used (0 unless pose 0 itself failed).
    """
    p = {**DEFAULTS, **params}
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown register_poses parameters: {sorted(unknown)}")
    if p["motion"] not in ("turntable", "free"):
        raise ValueError(f"motion must be 'turntable' or 'free', got {p['motion']!r}")
    if hint is not None and "step_deg" not in hint:
        raise ValueError("hint needs 'step_deg' (and optionally 'axis'), e.g. {'axis': 'y', 'step_deg': 45}")
    pts, nrm = _check_clouds(clouds, normals)
    n = len(pts)
    nominal = _nominal_steps(n, positions, places)
    levels, spacing = voxel_levels(pts, voxel_mm, **params)
    data = _Poses(pts, nrm, levels, p)
    if sum(data.usable) < 2:
        return _result(n, [None] * n, {}, data, spacing, 0, None, p)
    pairs = _Pairs(data)
    # 2. neighbours, global search
    both = _register_neighbours(pairs, hint, nominal)
    # 3. turntable consensus over the accepted neighbour pairs (each its nominal steps)
    tt, inliers, single = _consensus(pairs, both, nominal)
    if tt is None:  # no neighbour pair registered, or none turned: nothing to chain the poses with
        return _no_turn(pairs, single, spacing)
    # 3b. the poses' places on the turntable, and the others re-registered from them
    full_turn, turn = _place_on_turntable(pairs, tt, inliers, nominal)
    loop_deg = _loop_closure(pairs, full_turn)
    # 4. every other pair (and the cyclic one) from the turntable's prediction; 4c. each
    # pair checked against the turntable motion between its poses
    _register_the_others(pairs, tt, turn)
    _check_against_the_turntable(pairs, tt, turn)
    accepted = [e for e in pairs.edges.values() if e["accepted"]]
    nodes = sorted({e["source"] for e in accepted} | {e["target"] for e in accepted})
    if not nodes:
        return _result(n, [None] * n, pairs.edges, data, spacing, 0, tt, p, loop_deg)
    ref = 0 if 0 in nodes else nodes[0]
    # 5. the pose graph, and 6. all poses at once: on the turntable, or free
    poses, tt = _solve(pairs, accepted, nodes, ref, tt, turn, full_turn)
    poses = [poses[k] if k in nodes else None for k in range(n)]
    return _result(n, poses, pairs.edges, data, spacing, ref, tt, p, loop_deg)


class _Pairs:
    """The pairs of poses registered so far (``edges``: {(i, j): edge}, i -> j) over the
    poses' clouds (``data``), with what every step shares: the part's ``centre`` and the
    consistency tolerance ``tol_mm``."""

    def __init__(self, data):
        self.data, self.p, self.n = data, data.p, len(data.pcd)
        self.edges = {}
        self.centre = np.median([data.pcd[k][0].pts.mean(axis=0) for k in range(self.n)
                                 if data.usable[k]], axis=0)
        self.tol_mm = self.p["consistency_voxels"] * data.levels[0]

    def add(self, i, j, kind, t, fit, rmse, reason=""):
        ok = t is not None and self.data.edge_ok(fit, rmse) and not reason
        if t is not None and not reason and not ok:
            reason = self.data.reject_reason(fit, rmse)
        self.edges[(i, j)] = dict(source=i, target=j, kind=kind, accepted=ok, fitness=fit,
                                  rmse_mm=rmse, transform=t, reason=reason)

    def neighbour(self, k):
        """The edge of neighbour pair k, k + 1 (the last-to-first one for the last k)."""
        return self.edges[(k, (k + 1) % self.n)]

    def both_usable(self, i, j):
        return self.data.usable[i] and self.data.usable[j]


def _predicted(tt, turn, i, j):
    """Pose i -> pose j on the turntable ``tt`` (``turn``: each pose's angle, rad)."""
    return _screw(tt["axis"], tt["point"], np.degrees(turn[i] - turn[j]))


def _register_neighbours(pairs, hint, nominal) -> list:
    """Step 2: every neighbour pair by the global search; the pairs of usable poses."""
    data, n = pairs.data, pairs.n
    neighbours = [(k, k + 1) for k in range(n - 1)] + ([(n - 1, 0)] if n > 2 else [])
    both = [(i, j) for i, j in neighbours if pairs.both_usable(i, j)]
    for i, j in neighbours:
        if (i, j) not in both:
            pairs.add(i, j, "neighbour", None, 0.0, np.nan, "; ".join(
                f"{'source' if k == i else 'target'}: {data.unusable[k]}" for k in (i, j)
                if k in data.unusable))
    for pair, res in _neighbour_search(data, both, hint, pairs.centre, nominal).items():
        pairs.add(*pair, "neighbour", *res)
    return both


def _consensus(pairs, both, nominal) -> tuple:
    """Step 3: (turntable, the neighbour pairs k that support it, the accepted single
    pairs (k, transform)); the turntable None where none turned."""
    data, p, n = pairs.data, pairs.p, pairs.n
    single = [(k, pairs.neighbour(k)["transform"]) for k in range(n if n > 2 else 1)
              if pairs.neighbour(k)["accepted"]]

    def predicts(cand):
        """How well a candidate turntable predicts every neighbour pair (the last-to-first
        one too: only a full turn predicts it): their mean coarse overlap turned by it by
        their nominal steps (no ICP)."""
        return float(np.mean([_pair_overlap(data.pcd[i][0], data.pcd[j][0],
                                            _screw(cand["axis"], cand["point"], nominal[(i, j)] * cand["step_deg"]),
                                            p["corr_factor"] * data.levels[0])[0] for i, j in both]))

    tt = turntable_consensus([t for _, t in single], [nominal[(k, (k + 1) % n)] for k, _ in single],
                             p["axis_tol_deg"], p["step_tol_deg"], score=predicts)
    inliers = {single[m][0] for m in tt["inliers"]} if tt is not None and single else set()
    return tt, inliers, single


def _no_turn(pairs, single, spacing) -> dict:
    """The result where no neighbour pair turned: nothing registered, and why."""
    n = pairs.n
    res = _result(n, [None] * n, pairs.edges, pairs.data, spacing, 0, None, pairs.p)
    if single:
        turned = max(_rotation_deg(t[:3, :3]) for _, t in single)
        for k in sorted({i for i, _ in single} | {(i + 1) % n for i, _ in single}):
            res["reasons"][k] = (f"the poses did not turn: the neighbour pairs that register turn "
                                 f"{turned:.2f} deg at most, under the {MIN_STEP_DEG:g} deg a "
                                 "turntable step is told by (a stalled turntable, or the same "
                                 "view twice)")
    return res


def _place_on_turntable(pairs, tt, inliers, nominal) -> tuple:
    """Step 3b: each pose's place (``tt['steps_spanned']``), the axis line fitted to every
    pose at once (``tt['axis']``, ``tt['point']``, updated), and the neighbour pairs that did
    not support the consensus registered again from their predicted turn, recounted where
    ICP carried them on to another whole number of steps. Returns (full_turn, turn: each
    pose's angle, rad)."""
    data, p, n = pairs.data, pairs.p, pairs.n
    # a stalled or skipping turntable: the neighbour pairs that span no step, or several
    gaps = [nominal[(k, k + 1)] for k in range(n - 1)]
    counts = step_counts([pairs.edges[(k, k + 1)]["transform"] if pairs.edges[(k, k + 1)]["accepted"]
                          else None for k in range(n - 1)], tt, p["axis_tol_deg"], p["step_tol_deg"], gaps)
    counts = _confirm_stalls(data, pairs.edges, counts, tt, pairs.centre, pairs.tol_mm, gaps)
    # The last-to-first pair spans its nominal steps too (``closing``) on a full turn
    # (otherwise it just disagrees).
    closing = nominal.get((n - 1, 0), 1)

    def turns_fully(counts):
        return n > 2 and abs(abs(tt["step_deg"]) * (counts.sum() + closing) - 360.0) < 0.5 * abs(tt["step_deg"])

    def place(counts):
        # The axis line from every pose at once: the consensus places it by the single
        # steps' translations, and a step between two views that share a plate slides in
        # its plane (the bracket at 800 x 600: the line 11-12 mm off, so that every edge
        # then disagreed with it); on the turntable, all the overlaps measure the line together.
        tt["steps_spanned"] = counts.tolist()
        tt["axis"], tt["point"], turn = _coarse_turntable(data, tt, np.concatenate([[0], np.cumsum(counts)]))
        return turns_fully(counts), turn

    full_turn, turn = place(counts)
    recounted = False
    for k in range(n if full_turn else n - 1):
        j = (k + 1) % n
        if k in inliers or not pairs.both_usable(k, j):
            continue
        pairs.add(k, j, "neighbour", *data.refine(k, j, _predicted(tt, turn, k, j)))  # checked in 4c
        # ICP may carry a pair from its predicted turn to another whole number of steps: a
        # turntable that skipped one where the global search found a wrong motion (the
        # vessel at 30 deg, poses 0, 1, 2, 4, 5: a flip about the view that fits as well;
        # counted one step, poses 4 and 5 were placed 28 deg off and said registered)
        m = (_recount(data, pairs.edges[(k, j)], counts[k], tt, pairs.centre, pairs.tol_mm)
             if j == k + 1 and counts[k] >= 1 else 0)
        if m:
            counts[k], recounted = m, True
    if recounted:   # the poses' places follow, and the axis line fitted to them
        was_full = full_turn
        full_turn, turn = place(counts)
        if full_turn and not was_full and n - 1 not in inliers and pairs.both_usable(n - 1, 0):
            pairs.add(n - 1, 0, "neighbour", *data.refine(n - 1, 0, _predicted(tt, turn, n - 1, 0)))
    return full_turn, turn


def _loop_closure(pairs, full_turn):
    """What a full turn of neighbour pairs leaves (deg): pose 0 chained around back onto
    itself; None unless the poses make a full turn and every neighbour pair registered."""
    turn_edges = [pairs.neighbour(k) for k in range(pairs.n)] if full_turn else []
    if turn_edges and all(e["accepted"] for e in turn_edges):
        return _rotation_deg(_chained(e["transform"] for e in turn_edges)[:3, :3])
    return None


def _register_the_others(pairs, tt, turn) -> None:
    """Step 4: every pair not yet registered (and the cyclic one) from the turntable's
    prediction, where that predicts an overlap."""
    data, p, n = pairs.data, pairs.p, pairs.n
    for i in range(n):
        for j in range(i + 1, n):
            done = any(e["accepted"] for e in (pairs.edges.get((i, j)), pairs.edges.get((j, i))) if e)
            if done or not pairs.both_usable(i, j):
                continue
            pred = _predicted(tt, turn, i, j)
            if _pair_overlap(data.pcd[i][0], data.pcd[j][0], pred, p["corr_factor"] * data.levels[0])[0] \
                    < p["min_fitness"]:
                continue
            pairs.add(i, j, "neighbour" if j == i + 1 else "loop", *data.refine(i, j, pred))


def _check_against_the_turntable(pairs, tt, turn) -> None:
    """Step 4c, loop consistency: every edge must agree with the turntable motion between
    its poses (a prediction that, unlike a chain of pairs, does not accumulate their errors).
    One that does not is registered again turning about the axis only: where two views
    share a plate or a profile, free ICP slid along it."""
    data, p = pairs.data, pairs.p
    for (i, j), e in pairs.edges.items():
        pred_deg = float(np.degrees(turn[i] - turn[j]))
        pred = _screw(tt["axis"], tt["point"], pred_deg)
        if not e["accepted"]:
            continue
        rot_deg, move_mm = _discrepancy(e["transform"], pred, pairs.centre)
        if rot_deg > p["step_tol_deg"] or move_mm > pairs.tol_mm:
            why = (f"disagrees with the turntable motion by {rot_deg:.2f} deg, {move_mm:.2f} mm "
                   f"(tolerances {p['step_tol_deg']} deg, {pairs.tol_mm:.2f} mm)")
            # ... and taken where it fits the pair no worse than the free motion did: worse,
            # the line itself is off (views that share only a plate cannot place it)
            t, fit, rmse, angle = data.refine_on_turntable(i, j, tt["axis"], tt["point"], pred_deg)
            off_deg = abs((angle - pred_deg + 180.0) % 360.0 - 180.0)
            if not data.edge_ok(fit, rmse):
                why += "; turning about the axis only: " + data.reject_reason(fit, rmse)
            elif off_deg > p["step_tol_deg"]:
                why += f"; turning about the axis only: {off_deg:.2f} deg away from the prediction"
            elif rmse > e["rmse_mm"]:
                why += (f"; turning about the axis only fits worse (point-to-plane RMS {rmse:.3f} "
                        f"mm against {e['rmse_mm']:.3f} mm)")
            else:
                e.update(kind="turntable", transform=t, fitness=fit, rmse_mm=rmse)
                continue
            e.update(accepted=False, reason=why)


def _solve(pairs, accepted, nodes, ref, tt, turn, full_turn) -> tuple:
    """Steps 5 and 6: the pose graph over the ``accepted`` edges with weak turntable edges
    between consecutive ``nodes``, then all poses at once on the turntable (the axis line and
    one angle a pose) or, with ``motion='free'``, free multi-view ICP. Returns ({node: pose
    -> ``ref`` 4 x 4}, the turntable with its final axis line and ``angles_deg``)."""
    data, p = pairs.data, pairs.p
    for e in accepted:
        e["information"] = _p2plane_information(data.fine(e["source"]), data.fine(e["target"]),
                                                e["transform"], data.d_fine)
    links = list(zip(nodes[:-1], nodes[1:])) + ([(nodes[-1], nodes[0])] if full_turn and len(nodes) > 2 else [])
    prior = [(s, t, _predicted(tt, turn, s, t)) for s, t in links]
    init = [_screw(tt["axis"], tt["point"], np.degrees(turn[k])) for k in range(pairs.n)]
    poses = _optimise(nodes, accepted, init, prior, p["prior_weight"], ref)
    if p["motion"] != "turntable":
        return _multiview_refine(poses, nodes, ref, data, p), tt
    angles = _angles_about(tt["axis"], tt["point"], [poses[k] for k in nodes])
    axis, point, _, moved = turntable_adjust(
        [data.fine(k) for k in nodes], tt["axis"], tt["point"], angles, data.d_fine,
        data.levels[-1], p["turntable_iterations"], np.cos(np.deg2rad(p["normal_max_deg"])),
        p["tukey_sigmas"], fixed=nodes.index(ref))
    for k, t in zip(nodes, moved):
        poses[k] = _quantise(t)
    return poses, {**tt, "axis": axis, "point": point, "angles_deg": {
        k: float(np.degrees(a)) for k, a in zip(nodes, _angles_about(axis, point, moved))}}


def _result(n, poses, edges, data, spacing, ref, tt, p, loop_deg=None):
    """Per-pose overlap with the union of the others; edge residuals after optimisation."""
    connected = [poses[k] is not None and data.usable[k] for k in range(n)]
    fitness = np.zeros(n)
    rmse = np.full(n, np.nan)
    # Two passes: a pose that fails is taken out of the union the others are checked against.
    registered = list(connected)
    for _ in range(2):
        for k in range(n):
            if not connected[k]:
                continue
            others = [m for m in range(n) if m != k and registered[m]]
            others = _union([data.fine(m) for m in others], [poses[m] for m in others])
            fitness[k], rmse[k] = ((0.0, np.nan) if len(others) == 0 else
                                   _overlap(data.fine(k), others, poses[k], data.d_fine))
        registered = [connected[k] and data.edge_ok(fitness[k], rmse[k]) for k in range(n)]
    reasons = [""] * n
    for k in range(n):
        if not data.usable[k]:
            reasons[k] = data.unusable[k]
        elif not connected[k]:
            reasons[k] = NO_REGISTRATION
        elif not registered[k]:
            reasons[k] = "after optimisation: " + data.reject_reason(fitness[k], rmse[k])
            if fitness[k] < p["min_fitness"]:
                reasons[k] += ("; poses register on the surface they share: a smaller turntable "
                               "step (more poses) gives them more")
    if sum(registered) == 1:  # a lone reference registered nothing
        registered = [False] * n
        reasons = [r or "no other pose registered" for r in reasons]
    transforms = np.full((n, 4, 4), np.nan)
    for k in range(n):
        if registered[k]:
            transforms[k] = poses[k]
    edge_out = []
    for e in edges.values():
        s, t = e["source"], e["target"]
        out = {key: e[key] for key in ("source", "target", "kind", "accepted", "reason")}
        out["pairwise_fitness"], out["pairwise_rmse_mm"] = float(e["fitness"]), float(e["rmse_mm"])
        out["fitness"], out["rmse_mm"] = np.nan, np.nan
        if registered[s] and registered[t]:
            rel = np.linalg.inv(poses[t]) @ poses[s]
            out["fitness"], out["rmse_mm"] = _pair_overlap(data.fine(s), data.fine(t), rel, data.d_fine)
        edge_out.append(out)
    turntable = None if tt is None else {
        "axis": tt["axis"].tolist(), "point": tt["point"].tolist(), "step_deg": tt["step_deg"],
        "loop_closure_deg": loop_deg, "angles_deg": tt.get("angles_deg"),
        "steps_spanned": tt.get("steps_spanned")}
    return dict(transforms=transforms, registered=np.array(registered), fitness=fitness,
                inlier_rmse_mm=rmse, reasons=reasons, edges=edge_out, turntable=turntable,
                voxel_mm=float(data.levels[0]), levels_mm=[float(v) for v in data.levels],
                spacing_mm=spacing, correspondence_mm=float(data.d_fine), reference=ref)
