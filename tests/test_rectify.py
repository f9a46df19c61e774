"""Calibration files, rectification, remapping decoded maps onto the rectified grid."""


import cv2
import numpy as np
import pytest

from slscan import reasons
from slscan.calibfile import read_calibration_file, write_calibration_file
from slscan.errors import SlscanError
from slscan.rectify import (rectification, rectify_maps, remap_decoded, remap_stack,
                            truth_disparity)

from conftest import REAL as _REAL

REAL = _REAL / "statue_front" / "calibrationParameters.yml"


def _calib(w=320, h=240):
    return {
        "K1": np.array([[400.0, 0, 161.0], [0, 401.0, 118.0], [0, 0, 1]]),
        "D1": np.array([-0.1, 0.05, 1e-3, -5e-4, 0.0]),
        "K2": np.array([[402.0, 0, 158.0], [0, 402.5, 122.0], [0, 0, 1]]),
        "D2": np.array([-0.08, 0.03, -4e-4, 6e-4, 0.0]),
        "R": cv2.Rodrigues(np.deg2rad([0.4, 12.0, -0.3]))[0],
        "T": np.array([-118.0, 1.5, 11.0]),
        "image_size": (w, h),
        "rms": 0.07,
    }


def _rect_rows(calib, rect, pts):
    """Rectified (x, y) of 3D left-frame points in both cameras."""
    out = []
    for K, D, Rr, P, (rv, t) in (("K1", "D1", "R1", "P1", (np.zeros(3), np.zeros(3))),
                                  ("K2", "D2", "R2", "P2", (cv2.Rodrigues(calib["R"])[0], calib["T"]))):
        raw = cv2.projectPoints(pts, rv, t, calib[K], calib[D])[0]
        out.append(cv2.undistortPoints(raw, calib[K], calib[D], R=rect[Rr], P=rect[P],
                                       criteria=(cv2.TERM_CRITERIA_COUNT, 50, 0)).reshape(-1, 2))
    return out


# -- files -------------------------------------------------------------------------------------

def test_real_calibration_file_loads_and_rectifies():
    calib = read_calibration_file(REAL)
    assert calib["image_size"] == (1920, 1280)
    assert calib["K1"][0, 0] == pytest.approx(2968.6235389751396)
    assert calib["D2"].shape == (5,) and calib["rms"] == pytest.approx(0.81485, abs=1e-5)
    np.testing.assert_allclose(calib["T"], [-1338.1573859355547, -68.725695023467424, 453.45777062926101])
    rect = rectification(calib)
    # a point in front of the rig lands on one row in both rectified views
    pts = np.array([[0.0, 0, 1500], [-200, 150, 1800], [250, -100, 1400]])
    left, right = _rect_rows(calib, rect, pts)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-3)
    # the rig converges by 25 deg: the principal points are shifted apart to keep the part
    # on the grid; depth from Q matches
    assert rect["P1"][0, 2] != rect["P2"][0, 2]
    d = left[:, 0] - right[:, 0]
    xyz = cv2.perspectiveTransform(np.column_stack([left, d])[None], rect["Q"])[0]
    np.testing.assert_allclose(xyz @ rect["R1"], pts, atol=0.05)   # back into the left frame
    lx, ly, rx, ry = rectify_maps({**calib, **rect})
    assert lx.shape == (1280, 1920) and lx.dtype == np.float32
    # the map takes a rectified pixel back to where the point is in the raw image
    raw = cv2.projectPoints(pts[:1], np.zeros(3), np.zeros(3), calib["K1"], calib["D1"])[0].ravel()
    xi, yi = np.rint(left[0]).astype(int)        # nearest rectified pixel: within a pixel
    np.testing.assert_allclose([lx[yi, xi], ly[yi, xi]], raw, atol=1.0)


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_round_trip(tmp_path, suffix):
    calib = _calib()
    path = write_calibration_file(tmp_path / f"calibration{suffix}", calib)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"calibration{suffix}"]  # no temp left
    back = read_calibration_file(path)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(back[key], calib[key], rtol=1e-12, err_msg=key)
    assert back["image_size"] == (320, 240) and back["rms"] == pytest.approx(0.07)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    rect = rectification(calib)
    for key in ("R1", "R2", "P1", "P2", "Q"):
        np.testing.assert_allclose(fs.getNode(key).mat(), rect[key], err_msg=key)
    fs.release()


def _write(path, entries):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        fs.write(key, value)
    fs.release()
    return path


def test_both_key_styles(tmp_path):
    c = _calib()
    opencv_sample = _write(tmp_path / "intrinsics.yml", {
        "M1": c["K1"], "D1": c["D1"].reshape(1, -1), "M2": c["K2"], "D2": c["D2"].reshape(1, -1),
        "R": c["R"], "T": c["T"].reshape(3, 1)})
    with pytest.raises(SlscanError, match="no image size"):
        read_calibration_file(opencv_sample)
    a = read_calibration_file(opencv_sample, image_size=(320, 240))
    with pytest.raises(SlscanError, match="for 320 x 240 px images but the frames are 640 x 480"):
        read_calibration_file(_write(tmp_path / "sized.yml", {
            "M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"], "R": c["R"], "T": c["T"],
            "image_width": 320, "image_height": 240}), image_size=(640, 480))
    structured_light = _write(tmp_path / "calibrationParameters.yml", {
        "cam1_intrinsics": c["K1"], "cam1_distorsion": c["D1"].reshape(1, -1),
        "cam2_intrinsics": c["K2"], "cam2_distorsion": c["D2"].reshape(1, -1),
        "R": c["R"], "T": c["T"].reshape(3, 1), "cam1_size": np.array([320, 240])})
    b = read_calibration_file(structured_light)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(a[key], c[key], err_msg=key)
        np.testing.assert_allclose(b[key], c[key], err_msg=key)
    assert b["image_size"] == (320, 240)
    # R as a rotation vector, as some tools write it
    rodrigues = read_calibration_file(_write(tmp_path / "rvec.yml", {
        "M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"], "R": cv2.Rodrigues(c["R"])[0],
        "T": c["T"], "image_width": 320, "image_height": 240}))
    np.testing.assert_allclose(rodrigues["R"], c["R"], atol=1e-12)
    with pytest.raises(SlscanError, match=r"R has shape \(4,\), expected 3 x 3 \(or a rotation vector of 3\)"):
        read_calibration_file(_write(tmp_path / "r4.yml", {
            "M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"], "R": np.ones(4), "T": c["T"],
            "image_width": 320, "image_height": 240}))


def test_a_right_camera_of_another_size_is_written_read_and_checked(tmp_path):
    calib = {**_calib(), "image_size_right": (480, 360)}
    back = read_calibration_file(write_calibration_file(tmp_path / "calibration.yml", calib))
    assert back["image_size"] == (320, 240) and back["image_size_right"] == (480, 360)
    assert read_calibration_file(tmp_path / "calibration.yml", image_size=(320, 240),
                                 image_size_right=(480, 360))["image_size_right"] == (480, 360)
    with pytest.raises(SlscanError, match="for a 480 x 360 px right camera but its frames are 320 x 240"):
        read_calibration_file(tmp_path / "calibration.yml", image_size=(320, 240))
    # a file that records one size (or none) is for frames as they are: the right's from its frames
    c = _calib()
    one = _write(tmp_path / "one.yml", {"M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"],
                                        "R": c["R"], "T": c["T"], "image_width": 320, "image_height": 240})
    assert read_calibration_file(one)["image_size_right"] == (320, 240)
    assert read_calibration_file(one, image_size=(320, 240),
                                 image_size_right=(480, 360))["image_size_right"] == (480, 360)
    kalibr_like = _write(tmp_path / "cams.yml", {**{k: c[k] for k in ("K1", "D1", "K2", "D2", "R", "T")},
                                                 "cam1_size": np.array([320, 240]),
                                                 "cam2_size": np.array([480, 360])})
    assert read_calibration_file(kalibr_like)["image_size_right"] == (480, 360)


def test_bad_files_name_the_key(tmp_path):
    c = _calib()
    good = {"K1": c["K1"], "D1": c["D1"], "K2": c["K2"], "D2": c["D2"], "R": c["R"], "T": c["T"],
            "image_width": 320, "image_height": 240}
    no_t = _write(tmp_path / "no_t.yml", {k: v for k, v in good.items() if k != "T"})
    with pytest.raises(SlscanError, match=r"no_t.yml: no T"):
        read_calibration_file(no_t)
    bad_k = _write(tmp_path / "bad_k.yml", {**good, "K2": np.eye(4)})
    with pytest.raises(SlscanError, match=r"bad_k.yml: K2 has shape \(4, 4\)"):
        read_calibration_file(bad_k)
    bad_r = _write(tmp_path / "bad_r.yml", {**good, "R": 2 * np.eye(3)})
    with pytest.raises(SlscanError, match="R is not a rotation"):
        read_calibration_file(bad_r)
    # a matrix for twice the frames' size (calibrated before binning): its centre lies outside them
    binned = _write(tmp_path / "binned.yml", {**good, "K1": np.diag([2.0, 2.0, 1.0]) @ c["K1"]})
    with pytest.raises(SlscanError, match=r"binned.yml: K1's principal point \(322.0, 236.0\) px lies outside "
                                          r"the left camera's 320 x 240 px frames"):
        read_calibration_file(binned)
    garbage = tmp_path / "garbage.yml"
    garbage.write_text("%YAML:1.0\nK1: [1, 2\n  :: nonsense {{\n")
    with pytest.raises(SlscanError, match="garbage.yml"):
        read_calibration_file(garbage)
    with pytest.raises(SlscanError, match="not found"):
        read_calibration_file(tmp_path / "missing.yml")


# -- rectification ---------------------------------------------------------------------------

def test_rectification_aligns_rows_and_keeps_the_grid():
    calib = _calib()
    rect = rectification(calib, zero_disparity=True)
    assert rect["P1"][0, 2] == rect["P2"][0, 2]          # zero disparity: one principal point
    assert rect["P2"][0, 3] < 0                          # right camera on the right
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-60, 60, 50), rng.uniform(-40, 40, 50), rng.uniform(400, 700, 50)])
    left, right = _rect_rows(calib, rect, pts)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-4)
    # Z = -P2[0, 3] / disparity in the rectified left frame
    z_rect = (pts @ rect["R1"].T)[:, 2]
    np.testing.assert_allclose(-rect["P2"][0, 3] / (left[:, 0] - right[:, 0]), z_rect, rtol=1e-6)
    maps = rectify_maps({**calib, **rect})
    assert all(m.shape == (240, 320) and m.dtype == np.float32 for m in maps)


def test_converging_rig_keeps_both_views_on_the_grid():
    """By default a converging rig gets two principal points, so neither view slides off."""
    calib = _calib()
    rect = rectification(calib)
    w, h = calib["image_size"]
    centre = np.array([[[(w - 1) / 2, (h - 1) / 2]]])
    for K, D, R, P in (("K1", "D1", "R1", "P1"), ("K2", "D2", "R2", "P2")):
        x = cv2.undistortPoints(centre, calib[K], calib[D], R=rect[R], P=rect[P]).ravel()[0]
        assert abs(x - (w - 1) / 2) < 0.1 * w
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-60, 60, 50), rng.uniform(-40, 40, 50), rng.uniform(400, 700, 50)])
    left, right = _rect_rows(calib, rect, pts)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-4)
    offset = rect["P1"][0, 2] - rect["P2"][0, 2]
    z_rect = (pts @ rect["R1"].T)[:, 2]
    np.testing.assert_allclose(-rect["P2"][0, 3] / (left[:, 0] - right[:, 0] - offset), z_rect, rtol=1e-6)


@pytest.mark.parametrize("scale", [0.6, 1.5])
def test_a_right_camera_of_another_size_is_rectified_onto_the_left_cameras_grid(scale):
    """The right camera of ``_calib`` with its pixel grid scaled (192 x 144 or 480 x 360 px
    for the same field): the rectification is the one of the unscaled rig, so each view keeps
    its place on the left camera's grid, and the right maps read the scaled raw pixels."""
    same = _calib()
    calib = {**same, "K2": np.diag([scale, scale, 1.0]) @ same["K2"],
             "image_size_right": (round(320 * scale), round(240 * scale))}
    rect, ref = rectification(calib), rectification(same)
    for key in ("R1", "R2", "P1", "P2", "Q"):
        np.testing.assert_allclose(rect[key], ref[key], rtol=1e-9, atol=1e-9, err_msg=key)
    assert rect["rect_size"] == (320, 240) and rect["roi2"] == ref["roi2"]
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-60, 60, 50), rng.uniform(-40, 40, 50), rng.uniform(400, 700, 50)])
    left, right = _rect_rows(calib, rect, pts)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-4)
    lx, ly, rx, ry = rectify_maps({**calib, **rect})
    _, _, rx_ref, ry_ref = rectify_maps({**same, **ref})
    assert rx.shape == (240, 320)
    # the scaled K2 puts the unscaled camera's raw pixel (x, y) at (s x, s y)
    np.testing.assert_allclose(rx, scale * rx_ref, atol=1e-3)
    np.testing.assert_allclose(ry, scale * ry_ref, atol=1e-3)


@pytest.mark.parametrize("sense", [1, -1])
def test_cameras_above_each_other_are_rectified_onto_rows(sense):
    """Both cameras of the side-by-side rig turned by 90 deg (portrait mounting): their
    baseline runs down the images, OpenCV rectifies onto common columns, slscan turns that
    onto rows. The rectified pixels and disparities are those of the unturned rig, the grid
    turned (w and h swapped), and Q with R1 gives the points in the turned left frame."""
    calib = _calib()
    turn = np.array([[0.0, -sense, 0.0], [sense, 0.0, 0.0], [0.0, 0.0, 1.0]])   # old -> turned frame
    w, h = calib["image_size"]

    def turned_k(K):
        # the turned image's pixel axes: x' along the old -y (or y), y' along the old x (or -x)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        c = (h - 1 - cy, cx) if sense > 0 else (cy, w - 1 - cx)
        return np.array([[fy, 0, c[0]], [0, fx, c[1]], [0, 0, 1.0]])

    zero = np.zeros(5)
    flat = {**calib, "D1": zero, "D2": zero}
    vert = {**flat, "K1": turned_k(calib["K1"]), "K2": turned_k(calib["K2"]),
            "R": turn @ calib["R"] @ turn.T, "T": turn @ calib["T"], "image_size": (h, w)}
    assert abs(vert["T"][1]) > abs(vert["T"][0])
    rect, ref = rectification(vert), rectification(flat)
    assert rect["rect_size"] == (w, h) and abs(rect["P2"][1, 3]) < 1e-9 and rect["P2"][0, 3] < 0
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-60, 60, 50), rng.uniform(-40, 40, 50), rng.uniform(400, 700, 50)])
    left, right = _rect_rows(vert, rect, pts @ turn.T)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-4)
    ref_left, ref_right = _rect_rows(flat, ref, pts)
    np.testing.assert_allclose(left[:, 0] - right[:, 0], ref_left[:, 0] - ref_right[:, 0], atol=1e-3)
    xyz = cv2.perspectiveTransform(np.column_stack([left, left[:, 0] - right[:, 0]])[None], rect["Q"])[0]
    np.testing.assert_allclose(xyz @ rect["R1"], pts @ turn.T, atol=1e-3)
    maps = rectify_maps({**vert, **rect})
    assert maps[0].shape == (h, w)        # rows of the turned grid: the raw width


def test_truth_disparity_of_a_plane():
    calib = _calib()
    rect = {**calib, **rectification(calib)}
    h, w = 240, 320
    # a fronto-parallel plane Z = 500 in the left raw frame
    depth = np.full((h, w), 500.0, np.float32)
    depth[:, :40] = np.nan
    disp = truth_disparity(depth, rect)
    assert disp.shape == (h, w) and disp.dtype == np.float32
    lx, ly, _, _ = rectify_maps(rect)
    ok = np.isfinite(disp)
    assert ok.mean() > 0.5 and not ok[lx < 39].any()
    # back to 3D with Q: every point on the plane
    xyz = cv2.reprojectImageTo3D(np.where(ok, disp, 0).astype(np.float32), rect["Q"])[ok]
    np.testing.assert_allclose((xyz @ rect["R1"])[:, 2], 500.0, rtol=1e-4)


# -- remapping ---------------------------------------------------------------------------------

def _decoded(h=40, w=50):
    y, x = np.mgrid[0:h, 0:w]
    coord = (3.0 * x + 0.5 * y).astype(np.float32)
    coord[10, 20] = np.nan
    reason = np.zeros((h, w), np.uint8)
    reason[10, 20] = reasons.LOW_CONTRAST
    return {"col_coord": coord, "col_index": (x // 4).astype(np.int16),
            "reason": reason, "white": (x * 5).astype(np.uint8), "lit": x < 25,
            "quality": "inverse"}


def test_remap_decoded_interpolates_and_propagates_nan():
    dec = _decoded()
    y, x = np.mgrid[0:40, 0:50].astype(np.float32)
    mx, my = x + 0.25, y + 0.5                      # read a quarter px right, half px down
    out = remap_decoded(dec, mx, my)
    c = out["col_coord"]
    assert c.dtype == np.float32 and out["quality"] == "inverse"
    expect = 3.0 * mx + 0.5 * my
    finite = np.isfinite(c)
    np.testing.assert_allclose(c[finite], expect[finite], atol=1e-4)
    # NaN exactly where the nearest raw pixel is the NaN pixel (10, 20), or outside; the
    # other samples next to it come from their nearest pixel's gradient (exact: a linear map)
    nan_expected = np.zeros((40, 50), bool)
    nan_expected[9:11, 20] = True                   # y + 0.5 rounds to 10 from rows 9 and 10
    nan_expected[-1, :] = nan_expected[:, -1] = True  # reads beyond the last row / column
    np.testing.assert_array_equal(~finite, nan_expected)
    assert np.isfinite(c[9:11, 19]).all()
    assert out["reason"][-1, 5] == reasons.OUTSIDE_VIEW and out["reason"][5, 5] == reasons.VALID
    assert out["col_index"][-1, 5] == -1 and out["col_index"].dtype == np.int16
    assert out["col_index"][5, 13] == dec["col_index"][6, 13]      # nearest: 5.5 rounds to 6
    assert out["white"].dtype == np.uint8 and out["white"][5, 10] == 51   # 5 * 10.25, rounded
    assert out["lit"].dtype == bool and not out["lit"][-1, 3]


def test_remap_decoded_keeps_a_regions_edge_to_first_order():
    # a region that ends at raw column 30 (a silhouette): samples up to half a pixel past its
    # last column keep a coordinate, extrapolated with the backward slope; beyond, NaN
    h, w = 20, 40
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    coord = (0.8 * x + 0.1 * y).astype(np.float32)
    coord[:, 31:] = np.nan
    coord[5, 10] = np.nan                           # a single rejected pixel inside
    for shift in (0.3, 0.45, 0.6):
        out = remap_decoded({"col_coord": coord}, x + shift, y + 0.2)["col_coord"]
        expect = 0.8 * (x + shift) + 0.1 * (y + 0.2)
        edge_col = 30 if shift < 0.5 else 29       # the last rect column whose sample rounds to 30
        assert np.isfinite(out[:h - 1, edge_col]).all() and np.isnan(out[:, edge_col + 1]).all()
        finite = np.isfinite(out)
        np.testing.assert_allclose(out[finite], expect[finite], atol=1e-4)
        # next to the rejected pixel only the samples that round to it are lost
        assert np.isnan(out[5, 10 if shift < 0.5 else 9]) and np.isfinite(out[5, 11 if shift < 0.5 else 10])
    # a one-pixel sliver has no slope across it: no value off its centre line
    sliver = np.full((h, w), np.nan, np.float32)
    sliver[:, 12] = 1.0
    out = remap_decoded({"col_coord": sliver}, x + 0.25, y)["col_coord"]
    assert np.isnan(out).all()
    np.testing.assert_array_equal(remap_decoded({"col_coord": sliver}, x, y)["col_coord"][:, 12], 1.0)


def test_remap_decoded_identity_and_outside():
    dec = _decoded()
    y, x = np.mgrid[0:40, 0:50].astype(np.float32)
    same = remap_decoded(dec, x, y)
    for key in ("col_coord", "col_index", "reason", "white", "lit"):
        np.testing.assert_array_equal(same[key], dec[key], err_msg=key)
    far = remap_decoded({k: v for k, v in dec.items() if k != "reason"}, x - 100, y)
    assert (far["reason"] == reasons.OUTSIDE_VIEW).all() and np.isnan(far["col_coord"]).all()
    with pytest.raises(ValueError, match="share its raw grid"):
        remap_decoded({**dec, "white": dec["white"][:-1]}, x, y)


def _bilinear_reference(plane, mx, my):
    """Bilinear blend of ``plane`` at (mx, my), pixel by pixel: each zero-weight neighbour read
    from its weighted partner, float32 in the kernel's order; NaN outside."""
    h, w = plane.shape
    out = np.full(mx.shape, np.nan, np.float32)
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    x, y = mx[inside], my[inside]
    x0, y0 = np.minimum(np.floor(x), np.float32(w - 2)), np.minimum(np.floor(y), np.float32(h - 2))
    fx, fy = x - x0, y - y0
    lo_x, hi_x = (x0 + (fx >= 1)).astype(int), (x0 + (fx > 0)).astype(int)
    lo_y, hi_y = (y0 + (fy >= 1)).astype(int), (y0 + (fy > 0)).astype(int)
    gx, gy = 1 - fx, 1 - fy
    acc = np.zeros(x.shape, np.float32)
    for cx, cy, wgt in ((lo_x, lo_y, gx * gy), (hi_x, lo_y, fx * gy), (lo_x, hi_y, gx * fy),
                        (hi_x, hi_y, fx * fy)):
        acc += wgt * plane[cy, cx]
    out[inside] = acc
    return out


def test_bilinear_blend_matches_the_pixel_by_pixel_blend_where_it_is_finite():
    # fractional and exact positions (whole columns and rows of them), the last column and
    # row, NaN holes; the lookup shared by two threads, as the rectify stage's tasks share it
    from concurrent.futures import ThreadPoolExecutor
    from slscan.rectify import rect_lookup
    rng = np.random.default_rng(3)
    h, w = 70, 90
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    mx = (x * 0.97 + 1.3 + rng.uniform(-0.4, 0.4, (h, w))).astype(np.float32)
    my = (y * 1.01 - 0.7 + 0.02 * x).astype(np.float32)
    mx[:, 10], my[20] = np.float32(12.0), np.float32(18.0)      # exact positions
    mx[:, -3], my[-2] = np.float32(w - 1), np.float32(h - 1)    # on the last column / row
    planes = [(0.8 * x + 0.1 * y + rng.normal(0, 0.01, (h, w))).astype(np.float32) for _ in range(2)]
    for p in planes:
        p[rng.random((h, w)) < 0.05] = np.nan
    p = planes[0]
    p[:, 13] = np.nan                 # beside the exact column: zero weight on a NaN
    p[19] = np.nan                    # beside the exact row
    lookup = rect_lookup(mx, my, (h, w))
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(lambda _: lookup.bilinear_arrays(planes), range(2)))
    for got in runs:
        for plane, out in zip(planes, got):
            ref = _bilinear_reference(plane, mx, my)
            fin = np.isfinite(ref)
            np.testing.assert_array_equal(out[fin], ref[fin])
            assert np.isfinite(ref[:, 10]).sum() > h // 2       # the exact column is not lost
            # where the blend has a NaN neighbour, the value is first order or NaN, never
            # a blend with the NaN
            assert not np.isinf(out).any()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])


def test_bilinear_blend_of_a_part_on_a_background_is_the_same_alone_and_beside_another():
    # a part in front of a background with no code (most of a view): each band is blended
    # only where some plane's nearest pixel is valid, so a plane's values must not depend on
    # the other planes it is blended with, nor on bands with nothing valid
    from slscan.rectify import rect_lookup
    h, w = 100, 120
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    mx = (x * 0.98 + 0.6 + 0.01 * y).astype(np.float32)
    my = (y * 1.02 - 0.4 - 0.015 * x).astype(np.float32)
    planes = []
    for cx, cy, r in ((40.0, 30.0, 18.0), (85.0, 50.0, 25.0)):
        p = (0.7 * x + 0.2 * y + 0.001 * x * y).astype(np.float32)
        p[(x - cx) ** 2 + (y - cy) ** 2 > r * r] = np.nan
        planes.append(p)
    assert np.isnan(planes[0][60:]).all() and np.isnan(planes[1][:20]).all()
    lookup = rect_lookup(mx, my, (h, w))
    together = lookup.bilinear_arrays(planes)
    for plane, both in zip(planes, together):
        alone = lookup.bilinear_arrays([plane])[0]
        np.testing.assert_array_equal(alone.view(np.uint32), both.view(np.uint32))
        ref = _bilinear_reference(plane, mx, my)
        fin = np.isfinite(ref)
        np.testing.assert_array_equal(both[fin], ref[fin])
        near_x = np.clip(np.rint(mx), 0, w - 1).astype(int)
        near_y = np.clip(np.rint(my), 0, h - 1).astype(int)
        # NaN wherever the nearest raw pixel is; the part's rim keeps first-order values
        assert np.isnan(both[np.isnan(plane[near_y, near_x])]).all()
        rim = np.isfinite(both) & ~fin
        assert rim.sum() > 10
        assert np.abs(both[rim] - (0.7 * mx + 0.2 * my + 0.001 * mx * my)[rim]).max() < 0.05


def test_remap_stack():
    frames = np.random.default_rng(0).integers(0, 65535, (3, 40, 50)).astype(np.uint16)
    y, x = np.mgrid[0:40, 0:50].astype(np.float32)
    out = remap_stack(frames, x, y)
    assert out.dtype == np.uint16 and out.shape == (3, 40, 50)
    np.testing.assert_array_equal(out, frames)
    assert (remap_stack(frames, x + 100, y) == 0).all()


def test_remap_decoded_beyond_int16_positions():
    """Images wider than 32767 px fetch with float maps instead of cv2's int16 ones."""
    h, w = 3, 33000
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    dec = {"col_coord": (0.5 * x + y).astype(np.float32), "col_index": (x // 7).astype(np.int16)}
    out = remap_decoded(dec, x + 0.5, y)
    np.testing.assert_allclose(out["col_coord"][:, :-1], 0.5 * (x[:, :-1] + 0.5) + y[:, :-1], atol=1e-3)
    assert np.isnan(out["col_coord"][:, -1]).all()       # reads beyond the last column
    same = remap_decoded(dec, x, y)
    np.testing.assert_array_equal(same["col_index"], dec["col_index"])


def test_nearest_remap_rounds_half_to_even_and_marks_the_outside():
    """Labels go to the raw pixel np.rint names (ties to even; cv2 builds the int16 map),
    and the fill value outside the raw grid, NaN and infinite map entries included."""
    rng = np.random.default_rng(3)
    h, w = 40, 300
    mx = (rng.integers(-6, 2 * w + 4, (30, 200)) / 2).astype(np.float32)   # halves: ties
    my = (rng.integers(-6, 2 * h + 4, (30, 200)) / 2).astype(np.float32)
    mx[0, :7], my[1, :7] = np.nan, np.inf
    labels = rng.integers(0, 30000, (h, w)).astype(np.int16)
    out = remap_decoded({"col_index": labels}, mx, my)["col_index"]
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    xs = np.rint(np.where(inside, mx, 0)).astype(int)
    ys = np.rint(np.where(inside, my, 0)).astype(int)
    np.testing.assert_array_equal(out, np.where(inside, labels[ys, xs], -1))
    assert (mx % 1 == 0.5).sum() > 1000 and (~inside).sum() > 100


def test_rectify_stage_remaps_every_carried_map_once():
    from slscan.steps.rectify import CARRIED, REMAP_GROUPS
    names = [name for group in REMAP_GROUPS for name in group]
    assert sorted(names) == sorted(CARRIED) and len(set(names)) == len(names)


def test_the_matchers_follow_the_code_that_runs_along_the_baseline():
    """Side-by-side upright cameras, or portrait-mounted ones (decode turned the frames), match
    the column code; cameras above each other with an upright projector have the column code
    across the baseline and the row code along it: the row code, and without a row code one
    clear error (a side-by-side pair whose column code runs down the images likewise)."""
    from slscan.decode import TURNED_NOTE
    from slscan.steps.calibrate import matching_code

    side = _calib()
    above = {**side, "T": np.array([2.0, -120.0, 0.0])}
    for calib, notes, code in ((side, [], "column"), (above, [TURNED_NOTE], "column"),
                               (above, [], "row"), (side, [TURNED_NOTE], "row")):
        assert matching_code("scan", calib, rectification(calib), notes, True) == code
        # square images: the turned grid has the raw grid's size, and the turn still counts
        square = {**calib, "image_size": (240, 240)}
        assert rectification(square)["turned"] == (calib is above)
        assert matching_code("scan", square, rectification(square), notes, True) == code
    for calib, notes, baseline, code in ((above, [], "down", "across"),
                                         (side, [TURNED_NOTE], "across", "down")):
        with pytest.raises(SlscanError, match=f"archive scan: the baseline runs {baseline} the images "
                           rf".* column code runs {code} the images and there is no row code"):
            matching_code("scan", calib, rectification(calib), notes, False)


def test_a_row_code_counts_only_where_decode_decodes_it():
    """matching_code's row code is decode's: an incomplete one is not decoded (row_index
    all -1), so it must not count, nor must a set with row bits but no row frames."""
    from slscan.decode import decodes_row_code
    from slscan.patterns import make_pattern_set, paper_sequence

    assert decodes_row_code(make_pattern_set())
    seq = [n for n in paper_sequence(7, 7, True) if n not in ("y3", "y3i")]
    assert not decodes_row_code(make_pattern_set(sequence=seq))
    assert not decodes_row_code(make_pattern_set(sequence=[n for n in seq if not n.startswith("y")]))
