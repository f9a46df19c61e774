"""Ray-cast rendering of one turntable pose: the frame stack of each camera and its truth.

Per camera pixel: rays through the *distorted* pixel (``supersample`` x ``supersample`` of
them for anti-aliasing, plus one through the centre for the ground truth) -> surface point
(open3d RaycastingScene) -> shadow ray to the projector -> projector coordinates (u, v) ->
blurred pattern value -> Lambertian shading (projector incidence, albedo, distance falloff),
optional Blinn-Phong specular lobe, ambient light, lens vignetting -> average over the rays ->
optionally one bounce of the part's own light onto itself (:func:`_interreflection`) ->
sensor noise and quantisation. The geometry is cast once per pose and camera and reused for
every frame of the sequence. Rays are processed in row bands so memory stays bounded at the
paper's 3856 x 2764 px.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..calibrate import camera_size
from ..patterns import PatternSet, parse_name
from .projector import lookup_weights, sample
from .rig import in_image, pixel_rays, rotate
from .sensor import expose

PROJECTOR_GAIN = 0.9        # white at normal incidence, working distance, albedo 1 -> 0.9 full scale
SAMPLES_PER_BAND = 1 << 20  # rays per band (bounds memory: ~0.5 GB of temporaries)
SHADOW_EPS_MM = 0.01        # a hit closer than this to the point itself is the point, not a shadow
# One bounce: rays per pixel over its hemisphere (one fixed set, so that neighbouring pixels
# sample nearly the same surfaces and the indirect light is as smooth as on a real part,
# not Monte Carlo noise), and pixels per chunk (~0.2 GB of temporaries at 30 frames).
BOUNCE_RAYS = 64
BOUNCE_CHUNK = 4096


def raycaster(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """A RaycastingScene holding ``mesh`` (legacy mesh, left camera frame, mm)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def _cast(scene, origin, dirs) -> tuple:
    """First hit along rays ``origin + t * dirs``: t (NaN where none) and unit normals."""
    rays = np.empty((len(dirs), 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    t = np.where(np.isfinite(t), t, np.nan)
    return t, hit["primitive_normals"].numpy()


def _norm(a) -> np.ndarray:
    """Row lengths of (N, 3) (np.linalg.norm is several times slower for this shape)."""
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def _unoccluded(scene, source, points) -> np.ndarray:
    """True where the segment from ``source`` (3,) to each point (N, 3) is free of surfaces."""
    d = points - source.astype(points.dtype)
    dist = _norm(d)
    # Stop SHADOW_EPS_MM short of the point, so its own surface does not shadow it.
    d *= (1.0 - SHADOW_EPS_MM / np.maximum(dist, 1e-9))[:, None]
    rays = np.empty((len(points), 6), np.float32)
    rays[:, :3] = source
    rays[:, 3:] = d
    occ = scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0)
    return ~occ.numpy().astype(bool)


def _to_proj(geom, points) -> tuple:
    """Continuous projector coordinates (u, v) of left-frame points (N, 3), and in-frustum."""
    M = geom["left_to_proj"].astype(points.dtype)
    pc = np.einsum("ij,kj->ik", points, M[:3, :3]) + M[:3, 3]
    K = geom["proj_K"]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / pc[:, 2]
        u = K[0, 0] * pc[:, 0] * iz + K[0, 2]
        v = K[1, 1] * pc[:, 1] * iz + K[1, 2]
    w, h = geom["proj_size"]
    inside = (pc[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return u, v, inside


def _surface(scene, geom, origin, dirs) -> dict:
    """Hit points, camera-facing normals and projector geometry of rays (left frame).

    Computed in the dtype of ``dirs``: float64 for the ground-truth centre rays, float32
    for the anti-aliasing rays (their t_hit is float32 anyway).
    """
    dt = dirs.dtype
    t, n = _cast(scene, origin, dirs)
    n = n.astype(dt, copy=False)
    hit = np.isfinite(t)
    p = origin.astype(dt) + dirs * np.where(hit, t, 0.0).astype(dt)[:, None]
    # Face the normal towards the camera (meshes may hold inward-facing pieces).
    flip = np.einsum("ij,ij->i", n, dirs) > 0
    n[flip] *= -1
    l_dir = geom["proj_centre"].astype(dt) - p
    dist_p = _norm(l_dir)
    l_dir /= np.maximum(dist_p, 1e-9)[:, None]
    cos_p = np.einsum("ij,ij->i", n, l_dir)
    u, v, in_frustum = _to_proj(geom, p)
    lit = hit & (cos_p > 0)
    if lit.any():
        lit[lit] = _unoccluded(scene, geom["proj_centre"], p[lit])
    return {"t": t, "hit": hit, "p": p, "n": n, "l": l_dir, "dist_p": dist_p, "cos_p": cos_p,
            "u": u, "v": v, "lit": lit, "in_frustum": in_frustum}


def _light(s: dict, geom: dict, origin, scene_spec: dict) -> tuple:
    """Ambient term a and projector term b of each ray: radiance = a + b * projector value."""
    d_ref = np.linalg.norm(geom["axis_point"] - geom["proj_centre"])
    falloff = PROJECTOR_GAIN * (d_ref / np.maximum(s["dist_p"], 1e-9)) ** 2
    albedo = scene_spec["albedo"]
    b = albedo * np.clip(s["cos_p"], 0, None) * falloff
    if scene_spec["specular"] > 0:
        view = origin.astype(s["p"].dtype) - s["p"]
        half = s["l"] + view / np.maximum(_norm(view), 1e-9)[:, None]
        half /= np.maximum(_norm(half), 1e-9)[:, None]
        nh = np.clip(np.einsum("ij,ij->i", s["n"], half), 0, None)
        b = b + scene_spec["specular"] * nh ** scene_spec["shininess"] * falloff
    b = np.where(s["lit"], b, 0.0)
    a = np.where(s["hit"], albedo * scene_spec["ambient"], 0.0)
    return a, b


def camera_setup(geom: dict, camera: str) -> dict:
    """K, D, image size (w, h), centre and camera->left rotation of ``camera`` ('left' or 'right')."""
    if camera == "left":
        return {"K": geom["K1"], "D": geom["D1"], "size": camera_size(geom, camera),
                "centre": np.zeros(3), "to_left": np.eye(3)}
    if camera == "right":
        return {"K": geom["K2"], "D": geom["D2"], "size": camera_size(geom, camera),
                "centre": geom["right_centre"], "to_left": geom["R"].T}
    raise ValueError(f"camera must be 'left' or 'right', got {camera!r}")


def band_rays(geom: dict, camera: str, supersample: int, y0: int, y1: int) -> dict:
    """The rays of image rows ``y0:y1`` of ``camera`` (the same for every pose).

    Centre rays are undistorted exactly (iterated to convergence). The anti-aliasing rays
    are a second-order Taylor expansion of the centre rays over the sub-pixel offsets, from
    finite differences of the neighbours' centre rays: the undistortion map is so smooth
    that this is exact to ~1e-6 px, at a fraction of the cost of undistorting every ray.

    Returns
    -------
    rays : dict
        ``centre`` (n, 3) float64 pixel-centre rays (x_n, y_n, 1) in the camera frame;
        ``centre_left`` (n, 3) float64 the same directions in the left frame; ``sub`` (m, 3)
        float32 left-frame directions of the anti-aliasing rays, sample-major
        (m = supersample**2 * n; the centre rays again when supersample is 1); ``vignette``
        (m,) float32 cos^4 lens falloff of those rays.
    """
    cam = camera_setup(geom, camera)
    w, h = cam["size"]
    ya, yb = max(0, y0 - 1), min(h, y1 + 1)
    yy, xx = np.mgrid[ya:yb, 0:w]
    centres = np.column_stack([xx.ravel(), yy.ravel()]).astype(np.float64)
    grid = pixel_rays(cam["K"], cam["D"], centres)[:, :2].reshape(yb - ya, w, 2)
    rc = np.concatenate([grid[y0 - ya:y1 - ya].reshape(-1, 2), np.ones(((y1 - y0) * w, 1))], axis=1)
    out = {"centre": rc, "centre_left": rotate(cam["to_left"], rc)}
    if supersample > 1:
        # One ring of neighbours (linearly extrapolated at the image border).
        g = np.pad(grid, ((1 if ya == y0 else 0, 1 if yb == y1 else 0), (1, 1), (0, 0)),
                   mode="reflect", reflect_type="odd")
        c = g[1:-1, 1:-1]
        dx = (g[1:-1, 2:] - g[1:-1, :-2]) / 2
        dy = (g[2:, 1:-1] - g[:-2, 1:-1]) / 2
        dxx = g[1:-1, 2:] - 2 * c + g[1:-1, :-2]
        dyy = g[2:, 1:-1] - 2 * c + g[:-2, 1:-1]
        dxy = (g[2:, 2:] - g[2:, :-2] - g[:-2, 2:] + g[:-2, :-2]) / 4
        off = (np.arange(supersample) + 0.5) / supersample - 0.5
        subs = []
        for oy in off:
            for ox in off:
                r = c + ox * dx + oy * dy + (0.5 * ox * ox) * dxx + (0.5 * oy * oy) * dyy + (ox * oy) * dxy
                subs.append(r.reshape(-1, 2))
        rs = np.concatenate(subs)
        rs = np.concatenate([rs, np.ones((len(rs), 1))], axis=1)
    else:
        rs = rc
    out["sub"] = rotate(cam["to_left"], rs).astype(np.float32)
    out["vignette"] = _vignette(rs).astype(np.float32)
    return out


def _vignette(rays) -> np.ndarray:
    """cos^4 lens falloff of camera-frame rays (x_n, y_n, 1), (n, 3) -> (n,)."""
    return 1.0 / (rays[:, 0] ** 2 + rays[:, 1] ** 2 + 1.0) ** 2


def ray_bytes(geom: dict, supersample: int, camera: str = "left") -> int:
    """Memory (bytes) that caching every :func:`band_rays` of ``camera`` takes."""
    w, h = camera_size(geom, camera)
    return w * h * (48 + 16 * supersample ** 2)


def band_rows(geom: dict, supersample: int, camera: str = "left") -> int:
    """Image rows per band of ``camera``: about SAMPLES_PER_BAND rays each."""
    return max(1, SAMPLES_PER_BAND // (camera_size(geom, camera)[0] * (supersample ** 2 + 1)))


def render_camera(scene, geom: dict, pset: PatternSet, profiles: dict, scene_spec: dict,
                  camera: str, rng_key: tuple, ray_cache: dict | None = None) -> tuple:
    """Render one camera's frame stack for one pose, and its ground truth.

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
        The part, in the left camera frame (mm).
    geom : dict
        Rig geometry (:func:`slscan.sim.rig.make_rig_geometry`).
    pset : PatternSet
    profiles : dict
        :func:`slscan.sim.projector.pattern_profiles` of ``pset``.
    scene_spec : dict
        Checked scene spec (albedo, ambient, specular, shininess, noise, supersample,
        projector_black, bit_depth).
    camera : str
        'left' or 'right'.
    rng_key : tuple of int
        Seeds the noise: each row band draws from ``default_rng(rng_key + (band,))``.
    ray_cache : dict, optional
        Keeps this camera's rays between calls (poses); see :func:`ray_bytes` for its size.

    Returns
    -------
    frames : (F, H, W) uint8 or uint16
        Frame ``i`` shows ``pset.sequence[i]``.
    truth : dict of (H, W) arrays
        ``depth`` float32 (this camera's Z, mm, NaN none), ``proj_u``, ``proj_v`` float32
        (projector coordinate of the point at the pixel centre; NaN where no lit point),
        ``visible``, ``lit``, ``seen_by_other`` bool (visible, unoccluded and inside the
        image of the other camera).
    """
    cam = camera_setup(geom, camera)
    w, h = cam["size"]
    other = camera_setup(geom, "right" if camera == "left" else "left")
    ss = scene_spec["supersample"]
    band = band_rows(geom, ss, camera)
    F = len(pset.sequence)
    dtype = np.uint8 if scene_spec["bit_depth"] == 8 else np.uint16
    frames = np.empty((F, h, w), dtype)
    truth = {k: np.full((h, w), np.nan, np.float32) for k in ("depth", "proj_u", "proj_v")}
    truth.update({k: np.zeros((h, w), bool) for k in ("visible", "lit", "seen_by_other")})
    for bi, y0 in enumerate(range(0, h, band)):
        y1 = min(h, y0 + band)
        if ray_cache is not None and y0 in ray_cache:
            rays = ray_cache[y0]
        else:
            rays = band_rays(geom, camera, ss, y0, y1)
            if ray_cache is not None:
                ray_cache[y0] = rays
        # Centre rays: the ground truth.
        s = _surface(scene, geom, cam["centre"], rays["centre_left"])
        _fill_truth(truth, s, rays["centre"], geom, scene, cam, other, y0, y1, w)
        ds = rays["sub"]
        s_sub = _surface(scene, geom, cam["centre"], ds) if ss > 1 else s
        a, b = _light(s_sub, geom, cam["centre"], scene_spec)
        a = (a * rays["vignette"]).astype(np.float32)
        b = (b * rays["vignette"]).astype(np.float32)
        rad = _frame_radiance(pset, profiles, s_sub["u"], s_sub["v"], a, b,
                              scene_spec["projector_black"], ss * ss, (y1 - y0, w))
        if scene_spec["interreflection"] > 0:
            rad += _interreflection(scene, geom, pset, profiles, s, rays["centre"],
                                    scene_spec).reshape(rad.shape)
        rng = np.random.default_rng(tuple(rng_key) + (bi,))
        frames[:, y0:y1] = expose(rad, rng, scene_spec["noise"], scene_spec["bit_depth"],
                                  scene_spec["encoding"])
    return frames, truth


def _hemisphere(k: int) -> np.ndarray:
    """``k`` cosine-weighted directions over the hemisphere about +z, (k, 3): equal-area
    rings on the unit disc (a Fibonacci spiral) lifted onto the hemisphere, so each carries
    the same share of the irradiance."""
    i = np.arange(k) + 0.5
    r = np.sqrt(i / k)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - r * r)])


def _interreflection(scene, geom, pset, profiles, s: dict, rays_cam, scene_spec) -> np.ndarray:
    """Radiance (F, n) float32 that one bounce of the part's light adds at the pixel centres.

    A pixel's surface point p gathers the light of the points q it sees over its hemisphere
    (:data:`BOUNCE_RAYS` cosine-weighted rays, the same set about every normal): q is lit
    by the projector as a directly seen point is (shadow, falloff, Lambertian and the
    specular lobe towards p), and p reflects the mean of what reaches it with its albedo
    (a Lambertian p: ``albedo / pi`` times the cosine-weighted integral). Concave parts
    (the inside of a T-joint, a vessel's wall) then carry a second, displaced copy of the
    patterns, which moves a stripe boundary where the two overlap, as on a real part.
    ``interreflection`` scales it (1: physical). Computed at pixel centres only: the
    bounced light varies slowly.

    Parameters
    ----------
    s : dict
        The band's centre-ray surface (:func:`_surface`, float64).
    rays_cam : (n, 3) float64
        The centre rays in the camera frame (for the lens vignetting).
    """
    n_pix = s["hit"].size
    out = np.zeros((len(pset.sequence), n_pix), np.float32)
    idx = np.flatnonzero(s["hit"])
    local = _hemisphere(BOUNCE_RAYS)
    spec = {**scene_spec, "ambient": 0.0}
    gain = np.float32(scene_spec["interreflection"] * scene_spec["albedo"])
    vignette = _vignette(rays_cam)
    for c0 in range(0, idx.size, BOUNCE_CHUNK):
        pix = idx[c0:c0 + BOUNCE_CHUNK]
        n = s["n"][pix]
        # a tangent frame about each normal (any one: the set of rays is symmetric enough)
        helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t1 = np.cross(n, helper)
        t1 /= _norm(t1)[:, None]
        t2 = np.cross(n, t1)
        lx, ly, lz = (local[:, k, None, None] for k in range(3))               # (rays, 1, 1)
        dirs = (lx * t1 + ly * t2 + lz * n).reshape(-1, 3).astype(np.float32)   # ray-major
        origin = np.tile(s["p"][pix] + SHADOW_EPS_MM * n, (BOUNCE_RAYS, 1)).astype(np.float32)
        q = _surface(scene, geom, origin, dirs)
        _, b = _light(q, geom, origin, spec)
        # q's light towards p, as the patterns vary it; p gathers the mean over its rays
        gathered = _frame_radiance(pset, profiles, q["u"], q["v"], np.zeros_like(b),
                                   b.astype(np.float32), scene_spec["projector_black"],
                                   BOUNCE_RAYS, (1, pix.size)).reshape(len(pset.sequence), -1)
        out[:, pix] = gathered * (gain * vignette[pix]).astype(np.float32)
    return out


def _fill_truth(truth, s, rays_cam, geom, scene, cam, other, y0, y1, w) -> None:
    """Ground truth of one band from its centre rays."""
    shape = (y1 - y0, w)
    hit = s["hit"]
    truth["depth"][y0:y1] = np.where(hit, s["t"] * rays_cam[:, 2], np.nan).reshape(shape)
    lit = s["lit"] & s["in_frustum"]
    truth["proj_u"][y0:y1] = np.where(lit, s["u"], np.nan).reshape(shape)
    truth["proj_v"][y0:y1] = np.where(lit, s["v"], np.nan).reshape(shape)
    truth["visible"][y0:y1] = hit.reshape(shape)
    truth["lit"][y0:y1] = lit.reshape(shape)
    seen = np.zeros_like(hit)
    p = s["p"][hit]
    if len(p):
        # In the other camera's frame: x_o = to_left^T (x_left - centre).
        po = rotate(other["to_left"].T, p - other["centre"])
        inside, _ = in_image(other["K"], other["D"], other["size"], po)
        facing = np.einsum("ij,ij->i", s["n"][hit], other["centre"] - p) > 0
        ok = inside & facing
        if ok.any():
            ok[ok] = _unoccluded(scene, other["centre"], p[ok])
        seen[hit] = ok
    truth["seen_by_other"][y0:y1] = seen.reshape(shape)


def _frame_radiance(pset, profiles, u, v, a, b, black, n_samples, shape) -> np.ndarray:
    """Radiance (F, *shape) float32 of every frame, averaged over ``n_samples`` rays a pixel.

    ``u, v, a, b`` are flat (n_samples * shape[0] * shape[1],) arrays of the rays, sample-major.
    Frame value at a ray: ``a + b * (black * white(u, v) + (1 - black) * pattern(u, v))``.
    """
    iu, wu = lookup_weights(profiles, u, "x")
    iv, wv = lookup_weights(profiles, v, "y")
    box_u = sample(profiles["box_x"], iu, wu)
    box_v = sample(profiles["box_y"], iv, wv)
    white = b * box_u * box_v

    def mean(x):   # (n_samples * pixels, ...) -> (pixels, ...); sums of slices beat .mean()
        parts = x.reshape((n_samples, -1) + x.shape[1:])
        acc = parts[0].copy()
        for q in parts[1:]:
            acc += q
        acc *= np.float32(1.0 / n_samples)
        return acc

    base = mean(a) + black * mean(white)
    out = np.empty((len(pset.sequence), shape[0] * shape[1]), np.float32)
    kinds = [parse_name(name).kind for name in pset.sequence]
    for k, kind in enumerate(kinds):
        if kind == "white":
            out[k] = base + (1 - black) * mean(white)
        elif kind == "black":
            out[k] = base
    for axis, i, w_, weight in (("x", iu, wu, b * box_v), ("y", iv, wv, b * box_u)):
        names = [n for n, kind in zip(pset.sequence, kinds) if kind == axis]
        if not names:
            continue
        # All frames of one axis share the lookup: one row gather fetches every frame.
        nf = len(names)
        g = np.take(profiles[f"table_{axis}"], i, axis=0)
        val = g[:, nf:] * w_[:, None]
        val += g[:, :nf]
        val *= weight[:, None]
        frames = mean(val)
        for j, name in enumerate(profiles[f"names_{axis}"]):
            k = pset.sequence.index(name)
            out[k] = base + (1 - black) * frames[:, j]
    return out.reshape((len(pset.sequence),) + tuple(shape))
