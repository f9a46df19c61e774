"""The simulator: its ground truth must agree with the images it renders."""

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from slscan.errors import SlscanError
from slscan.patterns import gray_decode, make_pattern_set, stripe_index
from slscan.rig import load_rig, pattern_set
from slscan.sim import (board_corners, check_scene, load_scene, make_rig_geometry,
                        make_workpiece, render_board_view, simulate)
from slscan.sim.workpieces import extrude_plate
from slscan.store import open_store

SCENES = Path(__file__).resolve().parents[1] / "data" / "scenes"
EXACT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """320 x 240, one pose at 30 degrees, two board views, default noise and blur."""
    out = tmp_path_factory.mktemp("sim") / "tiny"
    spec = {"width": 320, "height": 240, "poses": 1, "start_deg": 30.0, "board_views": 2}
    simulate(out, spec)
    return out


@pytest.fixture(scope="module")
def unequal(tmp_path_factory):
    """As ``tiny``, with a right camera of 0.75 times the pixels along each axis (240 x 180)."""
    out = tmp_path_factory.mktemp("sim") / "unequal"
    simulate(out, {"width": 320, "height": 240, "right_scale": 0.75, "poses": 1, "start_deg": 30.0,
                   "board_views": 2})
    return out


def test_a_right_camera_of_another_size_renders_at_its_size(unequal):
    for folder, shape in (("poses/pose00/left", (240, 320)), ("poses/pose00/right", (180, 240)),
                          ("calib/left", (240, 320)), ("calib/right", (180, 240))):
        files = sorted((unequal / folder).glob("*.png"))
        assert files and all(cv2.imread(str(f), cv2.IMREAD_UNCHANGED).shape == shape for f in files), folder
    g = _truth(unequal)
    assert g.attrs["image_size"] == [320, 240] and g.attrs["image_size_right"] == [240, 180]
    assert g["depth"].shape == (1, 240, 320) and g["right/depth"].shape == (1, 180, 240)
    assert g["right/seen_by_left"].shape == (1, 180, 240)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """640 x 480, no noise, no projector blur: pattern bits are exact away from edges."""
    out = tmp_path_factory.mktemp("sim") / "clean"
    simulate(out, {"width": 640, "height": 480, "poses": 1, "start_deg": 20.0,
                   "board_views": 0, "noise": 0.0, "projector_blur_px": 0.0})
    return out


def _truth(archive):
    return open_store(Path(str(archive) + ".truth") / "truth.zarr", stage="simulate")


def _calib(g):
    return [np.array(g.attrs[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")]


def _frames(archive, camera, pose="pose00"):
    files = sorted((archive / "poses" / pose / camera).glob("*.png"))
    return np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]).astype(np.int32)


def _points(depth, K, D):
    """GT surface points (N, 3) at the pixel centres with a depth, and those pixels (N, 2)."""
    yy, xx = np.nonzero(np.isfinite(depth))
    pix = np.column_stack([xx, yy]).astype(np.float64)
    n = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, D, criteria=EXACT).reshape(-1, 2)
    return np.column_stack([n, np.ones(len(n))]) * depth[yy, xx, None], pix


@pytest.mark.parametrize("archive", ["tiny", "unequal"])
@pytest.mark.parametrize("camera", ["left", "right"])
def test_truth_points_project_onto_their_pixels(archive, camera, request):
    g = _truth(request.getfixturevalue(archive))
    K1, D1, K2, D2, R, T = _calib(g)
    depth = g["depth"][0] if camera == "left" else g["right/depth"][0]
    assert np.isfinite(depth).sum() > 5000
    if camera == "left":
        pts, pix = _points(depth, K1, D1)
        px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K1, D1)
    else:
        pts_r, pix = _points(depth, K2, D2)
        pts = (pts_r - T) @ R          # into the left frame: R^T (x_r - T)
        px, _ = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], T, K2, D2)
    assert np.abs(px.reshape(-1, 2) - pix).max() < 0.01


@pytest.mark.parametrize("archive", ["tiny", "unequal"])
def test_left_points_seen_by_right_carry_the_same_projector_coordinate(archive, request):
    g = _truth(request.getfixturevalue(archive))
    K1, D1, K2, D2, R, T = _calib(g)
    depth = g["depth"][0]
    pts, pix = _points(depth, K1, D1)
    yy, xx = pix[:, 1].astype(int), pix[:, 0].astype(int)
    seen = g["left/seen_by_right"][0][yy, xx] & g["left/lit"][0][yy, xx]
    assert seen.sum() > 5000
    px, _ = cv2.projectPoints(pts[seen], cv2.Rodrigues(R)[0], T, K2, D2)
    px = px.reshape(-1, 2).astype(np.float32)
    for axis in ("u", "v"):
        right = cv2.remap(g[f"right/proj_{axis}"][0], px[:, 0].reshape(1, -1),
                          px[:, 1].reshape(1, -1), cv2.INTER_LINEAR, borderValue=np.nan).ravel()
        left = g[f"left/proj_{axis}"][0][yy[seen], xx[seen]]
        ok = np.isfinite(right)
        assert ok.mean() > 0.95            # only right-side silhouette pixels lose a neighbour
        # Bilinear interpolation over a smooth surface: a few hundredths of a projector px.
        assert np.median(np.abs(right[ok] - left[ok])) < 0.02


def test_masks_are_consistent(tiny):
    g = _truth(tiny)
    for cam, other in (("left", "right"), ("right", "left")):
        visible, lit = g[f"{cam}/visible"][0], g[f"{cam}/lit"][0]
        seen = g[f"{cam}/seen_by_{other}"][0]
        u = g[f"{cam}/proj_u"][0]
        depth = g["depth"][0] if cam == "left" else g[f"{cam}/depth"][0]
        assert np.array_equal(visible, np.isfinite(depth))
        assert not (lit & ~visible).any() and not (seen & ~visible).any()
        assert np.array_equal(np.isfinite(u), lit)
        assert (visible & ~lit).any()      # the nozzle and the shell's edges cast shadows
        assert (np.nanmin(u) >= 0) and (np.nanmax(u) < 854)


def _decode(frames, pset, axis):
    seq = pset.sequence
    bits = pset.bits_x if axis == "x" else pset.bits_y
    code = np.zeros(frames.shape[1:], np.int64)
    for k in range(bits):
        code |= (frames[seq.index(f"{axis}{k}")] > frames[seq.index(f"{axis}{k}i")]).astype(np.int64) << k
    return gray_decode(code)


def _interior_stripes(u, px):
    """GT stripe of each pixel, and where all 8 neighbours share it (away from stripe edges)."""
    s = np.where(np.isfinite(u), stripe_index(np.floor(np.nan_to_num(u)), px), -1)
    h, w = s.shape
    pad = np.pad(s, 1, constant_values=-2)
    same = s >= 0
    for dy in range(3):
        for dx in range(3):
            same &= pad[dy:dy + h, dx:dx + w] == s
    return s, same


@pytest.mark.parametrize("camera", ["left", "right"])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_reference_gray_decode_equals_truth_stripe(clean, camera, axis):
    pset = pattern_set(load_rig(clean / "rig.yaml"))
    g = _truth(clean)
    stripes, interior = _interior_stripes(g[f"{camera}/proj_{'u' if axis == 'x' else 'v'}"][0],
                                          pset.stripe_px(axis))
    decoded = _decode(_frames(clean, camera), pset, axis)
    assert interior.sum() > 1000
    assert np.array_equal(decoded[interior], stripes[interior])


def test_noisy_blurred_decode_still_matches_truth_mostly(tiny):
    pset = pattern_set(load_rig(tiny / "rig.yaml"))
    g = _truth(tiny)
    stripes, interior = _interior_stripes(g["left/proj_u"][0], pset.stripe_px("x"))
    decoded = _decode(_frames(tiny, "left"), pset, "x")
    assert interior.sum() > 1000
    assert (decoded[interior] == stripes[interior]).mean() > 0.99


def test_frames_show_light_only_where_lit(clean):
    g = _truth(clean)
    fr = _frames(clean, "left")
    white, black = fr[0], fr[1]
    lit = g["left/lit"][0]
    dark = ~cv2.dilate(lit.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    inner = cv2.erode(lit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    # Lit points receive light (little only at grazing projector incidence); others none.
    assert ((white - black)[inner] > 20).mean() > 0.97
    assert np.abs(white - black)[dark].max() <= 2


def test_archive_layout_and_rig(tiny):
    rig = load_rig(tiny / "rig.yaml")
    assert rig["format"] == "slscan-archive/1"
    pset = pattern_set(rig)
    assert pset == make_pattern_set()       # the paper's 7 + 7 bits with inverses
    assert rig["board"]["type"] == "checkerboard" and rig["turntable"]["axis"] == "y"
    for camera in ("left", "right"):
        names = sorted(p.name for p in (tiny / "poses" / "pose00" / camera).iterdir())
        assert names == [f"{i:03d}.png" for i in range(len(pset.sequence))]
        img = cv2.imread(str(tiny / "poses" / "pose00" / camera / "000.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (240, 320) and img.dtype == np.uint8
    assert sorted(p.name for p in (tiny / "calib" / "left").iterdir()) == ["view00.png", "view01.png"]
    assert sorted(p.name for p in (tiny / "calib" / "right").iterdir()) == ["view00.png", "view01.png"]
    g = _truth(tiny)
    assert g.attrs["poses"] == ["pose00"] and g.attrs["image_size"] == [320, 240]
    assert g["depth"].shape == (1, 240, 320) and g["depth"].dtype == np.float32
    assert g["left/visible"].dtype == bool
    assert g["depth"].attrs["_ARRAY_DIMENSIONS"] == ["pose", "y", "x"]
    meshes = Path(str(tiny) + ".truth") / "meshes"
    part = o3d.io.read_triangle_mesh(str(meshes / "part.ply"))
    posed = o3d.io.read_triangle_mesh(str(meshes / "pose00.ply"))
    M = np.array(g.attrs["part_to_left"]["pose00"])
    moved = np.asarray(part.vertices) @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(moved, np.asarray(posed.vertices), atol=1e-6)
    assert not list(tiny.parent.glob(".*tmp-*"))


def test_board_views_are_stereo_pairs_of_the_recorded_pose(tiny):
    g = _truth(tiny)
    K1, D1, K2, D2, R, T = _calib(g)
    board = g.attrs["board"]
    M = np.array(board["board_to_left"]["view00"])
    obj = board_corners(board["inner_corners"], board["square_mm"])
    pts = obj @ M[:3, :3].T + M[:3, 3]
    for camera, K, D, rvec, tvec in (("left", K1, D1, np.zeros(3), np.zeros(3)),
                                     ("right", K2, D2, cv2.Rodrigues(R)[0], T)):
        img = cv2.imread(str(tiny / "calib" / camera / "view00.png"), cv2.IMREAD_GRAYSCALE)
        gt, _ = cv2.projectPoints(pts, rvec, tvec, K, D)
        # Square (i, j) between corners (i, j) and (i + 1, j + 1) is black when i + j is even.
        centres = obj[[0, 1]] + np.array([[0.5, 0.5, 0]]) * board["square_mm"]
        c, _ = cv2.projectPoints(centres @ M[:3, :3].T + M[:3, 3], rvec, tvec, K, D)
        (x0, y0), (x1, y1) = np.rint(c.reshape(-1, 2)).astype(int)
        assert img[y0, x0] < 40 and img[y1, x1] > 100
        assert gt.reshape(-1, 2).min() > 0 and (gt.reshape(-1, 2) < [320, 240]).all()


def test_board_view_corners_are_where_the_camera_model_puts_them():
    geom = make_rig_geometry(640, 480)
    K, D = geom["K1"], geom["D1"]
    tilt = cv2.Rodrigues(np.array([0.25, -0.3, 0.1]))[0]
    M = np.eye(4)
    M[:3, :3] = tilt
    M[:3, 3] = tilt @ -np.array([72.0, 45.0, 0.0]) + [10.0, -5.0, 480.0]
    img = render_board_view(K, D, (640, 480), M, (9, 6), 18.0, np.random.default_rng(0))
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    ok, corners = cv2.findChessboardCorners(img, (9, 6))
    assert ok
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    obj = board_corners((9, 6), 18.0)
    gt, _ = cv2.projectPoints(obj @ M[:3, :3].T + M[:3, 3], np.zeros(3), np.zeros(3), K, D)
    err = np.linalg.norm(corners.reshape(-1, 2) - gt.reshape(-1, 2), axis=1)
    assert err.mean() < 0.1 and err.max() < 0.3


def test_same_seed_same_bytes_other_seed_other_noise(tmp_path):
    spec = {"width": 160, "height": 120, "poses": 1, "board_views": 1, "seed": 7}
    a, b, c = (simulate(tmp_path / n, dict(spec, seed=s)) for n, s in (("a", 7), ("b", 7), ("c", 8)))
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len(files) == 1 + 2 + 2 * 30
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "poses/pose00/left/000.png").read_bytes() != (c / "poses/pose00/left/000.png").read_bytes()


def test_sixteen_bit_and_fewer_bits(tmp_path):
    out = simulate(tmp_path / "a", {"width": 160, "height": 120, "poses": 1, "board_views": 0,
                                    "bit_depth": 16, "bits": [5, 0], "inverses": False})
    pset = pattern_set(load_rig(out / "rig.yaml"))
    assert pset.sequence == ("white", "black", "x4", "x3", "x2", "x1", "x0")
    img = cv2.imread(str(out / "poses/pose00/left/000.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.max() > 255


def test_an_srgb_camera_writes_the_encoded_levels(tmp_path):
    """encoding: srgb writes the sensor's levels through the sRGB curve (frames and board
    views); without noise, each is the linear camera's level encoded, to the rounding."""
    spec = {"width": 160, "height": 120, "poses": 1, "board_views": 1, "noise": 0.0}
    lin, enc = (simulate(tmp_path / e, dict(spec, encoding=e)) for e in ("linear", "srgb"))
    x = np.arange(256) / 255
    curve = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255
    for f in ("poses/pose00/left/002.png", "poses/pose00/right/017.png", "calib/left/view00.png"):
        a, b = (cv2.imread(str(d / f), cv2.IMREAD_UNCHANGED).astype(float) for d in (lin, enc))
        # a linear level rounded moves the encoded one by up to half a step of the curve
        slack = 0.5 * np.gradient(curve)[a.astype(int)] + 0.51
        assert np.all(np.abs(b - curve[a.astype(int)]) <= slack), f
        mid = (a > 10) & (a < 245)
        assert mid.any() and (b[mid] > a[mid]).all()    # mid levels are lifted
    with pytest.raises(SlscanError, match="encoding must be one of linear, srgb"):
        check_scene({"encoding": "gamma"})


def test_failed_simulation_leaves_nothing(tmp_path):
    # the scene's board does not fit the field: the user's to change, so a SlscanError (one
    # line from the command, no traceback)
    with pytest.raises(SlscanError, match="too big"):
        simulate(tmp_path / "a", {"width": 160, "height": 120, "poses": 1, "board_views": 1,
                                  "board": {"inner_corners": [9, 6], "square_mm": 60.0}})
    assert list(tmp_path.iterdir()) == []


def test_scene_specs(tmp_path):
    for name in ("vessel", "bracket", "tjoint", "tiny"):
        scene = load_scene(SCENES / f"{name}.yaml")
        assert scene["workpiece"] in ("vessel", "bracket", "tjoint") and scene["bits"] == [7, 7]
    assert check_scene({"bits": 6})["bits"] == [6, 6]
    with pytest.raises(SlscanError, match="unknown key.*'colour'"):
        check_scene({"colour": "red"})
    with pytest.raises(SlscanError, match="width"):
        check_scene({"width": 3.5})
    with pytest.raises(SlscanError, match="workpiece"):
        check_scene({"workpiece": "teapot"})
    assert check_scene({"patterns": "opencv", "projector": [1280, 800]})["projector"] == [1280, 800]
    with pytest.raises(SlscanError, match="patterns must be one of paper, opencv, got 'gray'"):
        check_scene({"patterns": "gray"})
    for bad in ([1280], [1280, 0.5], 1280, [True, 800]):
        with pytest.raises(SlscanError, match="projector must be"):
            check_scene({"projector": bad})
    bad = tmp_path / "bad.yaml"
    bad.write_text("noise: [1, 2\n")
    with pytest.raises(SlscanError, match="bad.yaml"):
        load_scene(bad)


@pytest.mark.parametrize("name", ["vessel", "bracket", "tjoint"])
def test_workpieces_fit_the_field(name):
    mesh = make_workpiece(name)
    ext = mesh.get_axis_aligned_bounding_box().get_extent()
    assert ext[0] < 270 and ext[1] < 190 and mesh.is_edge_manifold()
    assert np.allclose(mesh.get_axis_aligned_bounding_box().get_center(), 0, atol=1e-9)


def test_tjoint_pieces_are_closed_with_the_right_volumes():
    from slscan.sim.workpieces import _box, _prism
    box = _box((-5.0, 5.0), (-75.0, 75.0), (-60.0, 0.0))
    weld = _prism([(5.0, 0.0), (13.0, 0.0), (5.0, -8.0)], (-75.0, 75.0))
    assert box.is_watertight() and weld.is_watertight()
    assert box.get_volume() == pytest.approx(10 * 150 * 60)
    assert weld.get_volume() == pytest.approx(0.5 * 8 * 8 * 150)
    # the weld's 45 degree face: its normal bisects the plate's and the web's
    n = np.asarray(weld.compute_triangle_normals().triangle_normals)
    assert np.isclose(np.abs(n @ np.array([1.0, 0.0, -1.0]) / np.sqrt(2)), 1.0).sum() == 2


def test_extruded_plate_is_closed_with_the_right_volume():
    holes = [(-40.0, 0.0, 6.0), (30.0, 10.0, 9.0)]
    plate = extrude_plate((-60.0, 60.0, -30.0, 30.0), holes, 0.0, 10.0)
    assert plate.is_watertight()
    ideal = 10.0 * (120 * 60 - np.pi * (36 + 81))
    assert plate.get_volume() == pytest.approx(ideal, rel=2e-3)   # polygonal holes: a bit more


def test_bounce_rays_measure_view_factors():
    """The one-bounce rays are cosine-weighted, so the share of them that meets a surface is
    its view factor: from a floor point at distance x from a wall of height h (both long),
    F = (1 - x / sqrt(x**2 + h**2)) / 2, whichever way the tangent frame turns."""
    from slscan.sim.render import BOUNCE_RAYS, _hemisphere
    d = _hemisphere(BOUNCE_RAYS)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0) and (d[:, 2] > 0).all()
    assert abs(d[:, 2].mean() - 2 / 3) < 0.005          # E[cos] under a cosine-weighted pdf
    for x, h in ((5.0, 60.0), (20.0, 60.0), (60.0, 60.0), (100.0, 20.0)):
        exact = 0.5 * (1 - x / np.hypot(x, h))
        for turn in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            toward = np.cos(turn) * d[:, 0] - np.sin(turn) * d[:, 1]     # towards the wall: < 0
            hits = (toward < 0) & (x * d[:, 2] <= h * -toward)
            assert abs(hits.mean() - exact) < 0.04, (x, h, turn)


@pytest.fixture(scope="module")
def tjoint_bounce(tmp_path_factory):
    """The T-joint without noise, rendered without and with one bounce of its own light."""
    base = {"workpiece": "tjoint", "width": 320, "height": 240, "poses": 1, "start_deg": -30.0,
            "board_views": 0, "noise": 0.0, "supersample": 1, "albedo": 0.5}
    out = {}
    for k in (0.0, 1.0):
        out[k] = tmp_path_factory.mktemp("bounce") / f"tjoint-{k}"
        simulate(out[k], {**base, "interreflection": k})
    return out


def test_interreflection_lights_the_inner_corners(tjoint_bounce):
    """The bounce only adds light, and most where the base plate meets the web, whose lit
    face it sees over a large solid angle; the truth (the geometry) does not change."""
    plain, bounced = (_frames(tjoint_bounce[k], "left") for k in (0.0, 1.0))
    added = bounced - plain
    assert added.min() >= 0
    g, g0 = _truth(tjoint_bounce[1.0]), _truth(tjoint_bounce[0.0])
    assert np.array_equal(g["depth"][0], g0["depth"][0], equal_nan=True)
    K1, D1, *_ = _calib(g)
    pts, pix = _points(g["depth"][0], K1, D1)
    to_left = np.array(g.attrs["part_to_left"]["pose00"], float)
    part = (pts - to_left[:3, 3]) @ to_left[:3, :3]             # left frame -> part frame
    face = np.percentile(part[:, 2], 90)     # the plate's face: most of the points
    on_plate = np.abs(part[:, 2] - face) < 0.5
    beyond_weld = np.abs(part[:, 0]) - 13.0  # mm from the weld's toe (web 10 mm, welds 8 mm)
    near = on_plate & (beyond_weld > 1.0) & (beyond_weld < 15.0)
    far = on_plate & (beyond_weld > 60.0)
    assert near.sum() > 300 and far.sum() > 300
    white = added[list(g.attrs["sequence"]).index("white")]
    xy = pix.astype(int)
    at_near, at_far = (white[xy[m, 1], xy[m, 0]].mean() for m in (near, far))
    assert at_near > 5.0 and at_near > 4.0 * at_far, (at_near, at_far)   # ~10 and ~1 DN
