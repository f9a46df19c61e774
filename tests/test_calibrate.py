"""Stereo calibration: the math on projected corners, detection on rendered boards, bad input."""

import logging

import cv2
import numpy as np
import pytest

from slscan import calibrate as calibrate_module
from slscan.calibrate import (_SUBPIX_CRITERIA, _relocate_misplaced, _to_gray8, blurred_views,
                              board_points, calibrate_from_corners, calibrate_stereo,
                              corner_saddles, detect_board, field_coverage, misplaced_corners,
                              outlier_views, predicted_corners)
from slscan.errors import SlscanError

INNER = (9, 6)
SQUARE = 20.0
SIZE = (640, 480)


def _rig():
    K1 = np.array([[800.0, 0, 322.0], [0, 801.0, 236.0], [0, 0, 1]])
    K2 = np.array([[805.0, 0, 317.0], [0, 804.0, 243.0], [0, 0, 1]])
    D1 = np.array([-0.12, 0.10, 5e-4, -3e-4, 0.0])
    D2 = np.array([-0.08, 0.06, -2e-4, 4e-4, 0.0])
    R = cv2.Rodrigues(np.deg2rad([0.3, 14.0, 0.4]))[0]      # converging at ~500 mm
    T = np.array([-118.0, 0.8, 12.0])
    return K1, D1, K2, D2, R, T


def _project(K, D, pts):
    return cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)


def _board_poses(n, rng, rig, right_size=SIZE):
    """Board poses (R, t) that both cameras see whole, filling much of the image, tilted up to 40 deg."""
    K1, D1, K2, D2, R, T = rig
    obj = board_points(INNER, SQUARE).astype(np.float64)
    centre = obj.mean(axis=0)
    poses = []
    while len(poses) < n:
        Rb = cv2.Rodrigues(np.deg2rad(rng.uniform([-40, -40, -15], [40, 40, 15])))[0]
        t = np.array([rng.uniform(-40, 100), rng.uniform(-40, 40), rng.uniform(380, 520)]) - Rb @ centre
        pl = obj @ Rb.T + t
        pr = pl @ R.T + T
        inside = all(((p := _project(K, D, q)) > 10).all() and (p < np.array(size) - 10).all()
                     for K, D, q, size in ((K1, D1, pl, SIZE), (K2, D2, pr, right_size)))
        if inside:
            poses.append((Rb, t))
    return poses


def _corners(n, noise_px=0.05, seed=0, right_scale=1.0, k3=0.0):
    """A rig (its right camera's pixel grid scaled by ``right_scale``, both lenses' k3 set to
    ``k3``) and its board corners."""
    rng = np.random.default_rng(seed)
    K1, D1, K2, D2, R, T = _rig()
    D1, D2 = D1.copy(), D2.copy()
    D1[4] = D2[4] = k3
    K2 = np.diag([right_scale, right_scale, 1.0]) @ K2
    rig = K1, D1, K2, D2, R, T
    right_size = tuple(round(v * right_scale) for v in SIZE)
    obj = board_points(INNER, SQUARE).astype(np.float64)
    left, right = {}, {}
    for i, (Rb, t) in enumerate(_board_poses(n, rng, rig, right_size)):
        pl = obj @ Rb.T + t
        left[f"v{i}"] = (_project(K1, D1, pl) + rng.normal(0, noise_px, (len(obj), 2))).astype(np.float32)
        right[f"v{i}"] = (_project(K2, D2, pl @ R.T + T)
                          + rng.normal(0, noise_px, (len(obj), 2))).astype(np.float32)
    return rig, left, right


def _rotation_error_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0])))


def _check_rig(out, rig, f_tol=0.003, c_tol_px=3.0, rot_tol=0.15, t_tol=0.005):
    """Focal lengths to a relative f_tol; the principal point, which a dozen 640 x 480 views
    pin down least (about 1 px at 0.05 px corner noise), to c_tol_px, and R to rot_tol deg
    (1 px of principal point at f = 800 px is 0.07 deg)."""
    K1, D1, K2, D2, R, T = rig
    for K, Kt in ((out["K1"], K1), (out["K2"], K2)):
        assert np.abs(np.diag(K)[:2] / np.diag(Kt)[:2] - 1).max() < f_tol, K
        assert np.abs(K[:2, 2] - Kt[:2, 2]).max() < c_tol_px, K
    assert abs(out["D1"][0] - D1[0]) < 0.02 and abs(out["D2"][0] - D2[0]) < 0.02
    assert _rotation_error_deg(out["R"], R) < rot_tol
    assert np.linalg.norm(out["T"] - T) < t_tol * np.linalg.norm(T)


def test_board_points_order_and_units():
    pts = board_points((3, 2), 25.0)
    assert pts.shape == (6, 3) and pts.dtype == np.float32
    np.testing.assert_array_equal(pts[:4], [[0, 0, 0], [25, 0, 0], [50, 0, 0], [0, 25, 0]])


def test_recovers_rig_from_projected_corners():
    rig, left, right = _corners(12)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    _check_rig(out, rig)
    # noise of 0.05 px per coordinate: 0.07 px per corner
    assert 0.04 < out["rms"] < 0.1
    assert out["refined"] and out["left_out"] == []
    assert out["image_size"] == SIZE and out["T"].shape == (3,)
    # E and F agree with R, T
    t = out["T"]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    np.testing.assert_allclose(out["E"] / np.linalg.norm(out["E"]),
                               tx @ out["R"] / np.linalg.norm(tx @ out["R"]), atol=1e-6)
    cams = {(r["camera"], r["name"]) for r in out["per_view"]}
    assert len(cams) == 36 and ("stereo", "v0") in cams


def test_recovers_a_rig_of_two_image_sizes_from_projected_corners():
    """A right camera of 1.5 times the left's pixels along each axis (960 x 720): each
    camera is calibrated on its own grid (the coverage is counted on it too)."""
    rig, left, right = _corners(12, right_scale=1.5)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True, image_size_right=(960, 720))
    _check_rig(out, rig, c_tol_px=4.5)
    assert out["image_size"] == SIZE and out["image_size_right"] == (960, 720)
    assert 0.04 < out["rms"] < 0.1
    assert out["field_coverage"]["right"] > 0.3


def test_k3_is_freed_only_where_the_views_call_for_it():
    """A lens with k3 = 2 (1.5 px at the farthest corner the boards reach, 290 px from the
    centre; F = 25 and 49) keeps a free k3, found to 0.3. The same rig's lens without it gets
    k3 held at 0, where a free one only fits the corners' noise. (With k3 = 0.5, 0.4 px there,
    k2 takes it over the boards' reach: F = 1.8 and 4.7, held.)"""
    rig, left, right = _corners(12, k3=2.0)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    assert out["k3_fixed"] == {"left": False, "right": False}
    assert min(out["k3_f"].values()) > calibrate_module.K3_F_CRITICAL
    assert abs(out["D1"][4] - 2.0) < 0.3 and abs(out["D2"][4] - 2.0) < 0.3
    _check_rig(out, rig)
    rig, left, right = _corners(12)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    assert out["k3_fixed"] == {"left": True, "right": True}
    assert max(out["k3_f"].values()) < calibrate_module.K3_F_CRITICAL
    assert out["D1"][4] == 0.0 and out["D2"][4] == 0.0
    _check_rig(out, rig)
    # asked for, a free k3 stays free; its decision is not made
    free = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=False)
    assert free["k3_fixed"] == {"left": False, "right": False} and free["k3_f"] == {"left": None, "right": None}
    assert free["D1"][4] != 0.0


def test_field_coverage_counts_the_cells_corners_reach():
    corners = [np.array([[0, 0], [639, 0], [0, 479], [639.9, 479.9]])]
    assert field_coverage(corners, SIZE) == pytest.approx(4 / 80)        # 10 x 8 cells
    y, x = np.mgrid[0:8, 0:10]
    grid = np.column_stack([(x.ravel() + 0.5) * 64, (y.ravel() + 0.5) * 60])
    assert field_coverage([grid[:40], grid[40:]], SIZE) == 1.0


def test_calibration_says_how_well_the_views_fix_the_intrinsics(caplog):
    """A dozen views spread over the image: the principal point to under a pixel, quietly;
    three views: corners in a quarter of the image and a vaguer principal point, said."""
    rig, left, right = _corners(12)
    with caplog.at_level(logging.WARNING, logger="slscan"):
        out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    assert caplog.records == []
    for cam in ("left", "right"):
        assert 0.45 < out["field_coverage"][cam] < 0.7
        std = out["intrinsics_std_px"][cam]
        assert 0.3 < std["cx"] < 1.0 and 0.2 < std["fx"] < 0.8
    rig, left, right = _corners(3)
    with caplog.at_level(logging.WARNING, logger="slscan"):
        few = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    text = caplog.text
    assert few["field_coverage"]["left"] < 0.35 and "cover only 28% of the image" in text
    assert few["intrinsics_std_px"]["left"]["cx"] > 1.0 and "principal point to +-1.8 px" in text


def test_outlier_view_is_left_out_and_named():
    rig, left, right = _corners(10, seed=1)
    left["v4"] = left["v4"] + np.random.default_rng(5).normal(0, 1.5, left["v4"].shape).astype(np.float32)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    rec = next(r for r in out["per_view"] if r["camera"] == "left" and r["name"] == "v4")
    assert not rec["used"] and rec["reason"].startswith("outlier error")
    assert "left/v4" in out["left_out"]
    _check_rig(out, rig)


def test_pair_from_a_moved_board_is_left_out_of_the_extrinsics():
    rig, left, right = _corners(10, seed=2)
    K1, D1, K2, D2, R, T = rig
    # the board moved 3 mm between the two shots of v2: each view fits its camera,
    # the pair does not fit R, T
    rng = np.random.default_rng(3)
    Rb, t = _board_poses(1, rng, rig)[0]
    obj = board_points(INNER, SQUARE).astype(np.float64)
    left["v2"] = _project(K1, D1, obj @ Rb.T + t).astype(np.float32)
    right["v2"] = _project(K2, D2, (obj @ Rb.T + t + [3.0, 0, 0]) @ R.T + T).astype(np.float32)
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    stereo = {r["name"]: r for r in out["per_view"] if r["camera"] == "stereo"}
    assert not stereo["v2"]["used"] and stereo["v2"]["reason"].startswith("outlier error")
    assert all(r["used"] for n, r in stereo.items() if n != "v2")
    _check_rig(out, rig)


def test_single_camera_views_serve_the_intrinsics_and_reversed_corners_are_fixed():
    rig, left, right = _corners(12, seed=4)
    # only two pairs: the rest are single-camera views (under other names)
    left = {("L" + n if n not in ("v0", "v1") else n): c for n, c in left.items()}
    right = {("R" + n if n not in ("v0", "v1") else n): c for n, c in right.items()}
    right["v1"] = right["v1"][::-1].copy()        # numbered from the other end
    out = calibrate_from_corners(left, right, INNER, SQUARE, SIZE, fix_k3=True)
    assert not out["refined"]         # two pairs must not overrule ten views per camera
    _check_rig(out, rig, rot_tol=0.25, t_tol=0.01)


def test_too_few_views_or_no_pair_is_an_error():
    _, left, right = _corners(4, seed=5)
    with pytest.raises(SlscanError, match="calib/left: only 2 usable board view.*at least 3"):
        calibrate_from_corners({k: left[k] for k in ("v0", "v1")}, right, INNER, SQUARE, SIZE)
    right = {"R" + n: c for n, c in right.items()}
    with pytest.raises(SlscanError, match="no usable stereo pair"):
        calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    with pytest.raises(SlscanError, match="calib/left/v0: 53 corners, the board has 54"):
        calibrate_from_corners({**left, "v0": left["v0"][:53]}, right, INNER, SQUARE, SIZE)


def test_blur_and_outlier_rules_come_from_the_distribution():
    assert blurred_views({"a": 1.5, "b": 1.7, "c": 1.6, "d": 4.0}) == {
        "d": "blurred (board edges 4.0 px wide, sharp views 1.6 px)"}
    assert blurred_views({"a": 1.5, "b": 2.2}) == {}
    assert set(outlier_views({"a": 0.05, "b": 0.06, "c": 0.055, "d": 0.07, "e": 0.5})) == {"e"}
    assert outlier_views({"a": 0.05, "b": 0.09, "c": 0.07}) == {}


def test_the_grid_neighbours_predict_a_corner():
    _, left, right = _corners(12)
    # tilted up to 40 deg, with the lens's distortion, at the board's edge and corners too:
    # a start well within the refinement's window
    for views in (left, right):
        for pts in views.values():
            assert np.abs(predicted_corners(pts, INNER) - pts).max() < 0.6
    pts = left["v3"].copy()
    truth = pts.copy()
    pts[31] += (-6.0, 4.0)
    # its own prediction does not use it; its neighbours' do not once it is excluded
    assert np.abs(predicted_corners(pts, INNER)[31] - truth[31]).max() < 0.6
    assert np.abs(predicted_corners(pts, INNER, exclude=[31]) - truth).max() < 0.6
    assert np.abs(predicted_corners(pts, INNER) - truth).max() > 1.0
    with pytest.raises(ValueError, match="53 corners, the 9 x 6 board has 54"):
        predicted_corners(pts[:-1], INNER)


# -- detection on rendered boards -----------------------------------------------------------

@pytest.fixture(scope="module")
def rendered():
    """Four board pairs at 480 x 360, rendered by the simulator's camera model."""
    from slscan.sim.board import board_corners, board_poses, render_board_view
    from slscan.sim.rig import left_to_right, make_rig_geometry

    rng = np.random.default_rng(7)
    geom = make_rig_geometry(480, 360)
    poses = board_poses(geom, 4, INNER, SQUARE, rng)
    to_right = left_to_right(geom)
    views = {"left": {}, "right": {}, "truth": {}}
    for i, M in enumerate(poses):
        views["left"][f"p{i}"] = render_board_view(geom["K1"], geom["D1"], geom["image_size"], M,
                                                   INNER, SQUARE, rng, noise=1.0)
        views["right"][f"p{i}"] = render_board_view(geom["K2"], geom["D2"], geom["image_size"],
                                                    to_right @ M, INNER, SQUARE, rng, noise=1.0)
        pts = board_corners(INNER, SQUARE) @ M[:3, :3].T + M[:3, 3]
        views["truth"][f"p{i}"] = _project(geom["K1"], geom["D1"], pts)
    views["geom"] = geom
    return views


def test_detect_board_subpixel(rendered):
    for name, image in rendered["left"].items():
        corners, width = detect_board(image, INNER)
        truth = rendered["truth"][name]
        # the detector may number the board from either end
        err = min(np.abs(corners - truth).max(), np.abs(corners[::-1] - truth).max())
        assert err < 0.3, (name, err)
        assert 0.5 < width < 3.0
    assert detect_board(np.full((360, 480), 128, np.uint8), INNER) == (None, pytest.approx(np.nan, nan_ok=True))


def test_a_corner_on_a_squares_edge_is_located_again(rendered, caplog):
    image = rendered["left"]["p0"]
    corners, _ = detect_board(image, INNER)
    truth = rendered["truth"]["p0"]
    if np.abs(corners - truth).max() > np.abs(corners[::-1] - truth).max():
        truth = truth[::-1]
    gray = _to_gray8(image)
    assert corner_saddles(gray, corners, INNER).min() > 0.8          # every true corner
    # the detector's failure: a corner half-way along the edge to its neighbour, where the
    # saddle refinement alone does not move it off the edge
    i = 22
    bad = corners.copy()
    bad[i] = (corners[i] + corners[i + 1]) / 2
    win = int(np.clip(np.linalg.norm(corners[1] - corners[0]) / 3, 2, 15))   # as detect_board
    stuck = cv2.cornerSubPix(gray, bad[i].reshape(1, 1, 2).copy(), (win, win), (-1, -1),
                             _SUBPIX_CRITERIA).ravel()
    assert np.abs(stuck - truth[i]).max() > 3
    assert list(misplaced_corners(corner_saddles(gray, bad, INNER))) == [i]
    with caplog.at_level(logging.INFO, logger="slscan.calibrate"):
        fixed, _ = _relocate_misplaced(gray, bad, INNER, win, "calib/left/p0")
    assert np.abs(fixed[i] - truth[i]).max() < 0.3
    np.testing.assert_array_equal(np.delete(fixed, i, 0), np.delete(bad, i, 0))
    assert ("calib/left/p0: board corner (col 4, row 2 in the detector's numbering) was not on an "
            "X-corner") in caplog.text


def test_a_view_with_a_corner_not_located_is_left_out_and_named(rendered, monkeypatch, caplog):
    found = calibrate_module._detect_board

    def detect(image, inner, view):               # as if relocation had failed in one view
        pts, width, score = found(image, inner, view)
        if image is rendered["right"]["p2"]:
            pts = pts.copy()
            pts[10] = (pts[10] + pts[11]) / 2        # on the edge to its neighbour
            score = corner_saddles(_to_gray8(image), pts, inner)
        return pts, width, score

    monkeypatch.setattr(calibrate_module, "_detect_board", detect)
    with caplog.at_level(logging.WARNING):
        out = calibrate_stereo(rendered["left"], rendered["right"], INNER, SQUARE)
    rec = [r for r in out["per_view"] if r["camera"] == "right" and r["name"] == "p2"]
    assert rec[0]["used"] is False
    assert rec[0]["reason"].startswith("corner (col 1, row 1 in the detector's numbering) not "
                                       "located: no X-corner there (score ")
    assert "calib/right/p2: corner (col 1, row 1 in the detector's numbering) not located" in caplog.text
    assert "right/p2" in out["left_out"]


def test_calibrate_stereo_reports_every_view(rendered, caplog):
    left = dict(rendered["left"])
    right = dict(rendered["right"])
    left["blank"] = np.full((360, 480), 30, np.uint8)
    left["blurry"] = cv2.GaussianBlur(left["p1"], (0, 0), 2.0)
    with caplog.at_level(logging.WARNING):
        out = calibrate_stereo(left, right, INNER, SQUARE)
    assert "calib/left/blank: no 9 x 6 checkerboard found" in caplog.text
    rec = {(r["camera"], r["name"]): r for r in out["per_view"]}
    assert rec["left", "blank"]["reason"] == "board not found" and not rec["left", "blank"]["used"]
    assert rec["left", "blurry"]["reason"].startswith("blurred") and not rec["left", "blurry"]["used"]
    assert all(rec[c, f"p{i}"]["used"] for c in ("left", "right", "stereo") for i in range(4))
    assert sorted(out["left_out"]) == ["left/blank", "left/blurry"]
    assert out["rms"] < 0.3
    geom = rendered["geom"]
    assert _rotation_error_deg(out["R"], geom["R"]) < 0.5
    assert abs(np.linalg.norm(out["T"]) / np.linalg.norm(geom["T"]) - 1) < 0.02


def test_calibrate_stereo_takes_each_cameras_size_from_its_views():
    """Board views rendered for a 480 x 360 left and a 360 x 270 right camera (same field):
    the sizes come from the views, and the rig is found as with two cameras of one size."""
    from slscan.sim.board import board_poses, render_board_view
    from slscan.sim.rig import left_to_right, make_rig_geometry

    rng = np.random.default_rng(3)
    geom = make_rig_geometry(480, 360, right_size=(360, 270))
    to_right = left_to_right(geom)
    views = {"left": {}, "right": {}}
    for i, M in enumerate(board_poses(geom, 8, INNER, SQUARE, rng)):
        for cam, K, D, size, to_cam in (("left", geom["K1"], geom["D1"], (480, 360), np.eye(4)),
                                        ("right", geom["K2"], geom["D2"], (360, 270), to_right)):
            views[cam][f"p{i}"] = render_board_view(K, D, size, to_cam @ M, INNER, SQUARE, rng, noise=1.0)
    out = calibrate_stereo(views["left"], views["right"], INNER, SQUARE, fix_k3=True)
    assert out["image_size"] == (480, 360) and out["image_size_right"] == (360, 270)
    assert out["left_out"] == [] and out["rms"] < 0.3
    assert np.abs(np.diag(out["K2"])[:2] / np.diag(geom["K2"])[:2] - 1).max() < 0.01
    assert np.abs(out["K2"][:2, 2] - geom["K2"][:2, 2]).max() < 3.0
    assert _rotation_error_deg(out["R"], geom["R"]) < 0.5
    assert abs(np.linalg.norm(out["T"]) / np.linalg.norm(geom["T"]) - 1) < 0.02
    odd = {**views["right"], "p1": cv2.resize(views["right"]["p1"], (480, 360))}
    with pytest.raises(SlscanError, match=r"calib/right/p1 is 480 x 360 px but calib/right/p0 is "
                                          r"360 x 270: all board views of one camera must have one size"):
        calibrate_stereo(views["left"], odd, INNER, SQUARE)


def test_calibrate_stereo_bad_input(rendered):
    left, right = rendered["left"], rendered["right"]
    small = {**left, "p1": left["p1"][:300]}
    with pytest.raises(SlscanError, match=r"calib/left/p1 is 480 x 300 px but calib/left/p0 is 480 x 360"):
        calibrate_stereo(small, right, INNER, SQUARE)
    tiny = {"p0": cv2.resize(left["p0"], (240, 180), interpolation=cv2.INTER_AREA)}
    with pytest.raises(SlscanError, match="no checkerboard with 8 x 6 inner corners found in any of the 1"):
        calibrate_stereo(tiny, {}, (8, 6), SQUARE)
    with pytest.raises(SlscanError, match="inner_corners"):
        calibrate_stereo(left, right, (9,), SQUARE)
    with pytest.raises(SlscanError, match="square_mm"):
        calibrate_stereo(left, right, INNER, 0.0)
