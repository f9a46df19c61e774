"""Self-calibration of the extrinsics from structured-light correspondences."""

import cv2
import numpy as np
import pytest

from slscan import selfcal
from slscan.patterns import make_pattern_set

W, H = 640, 480


def _rig():
    K = np.array([[800.0, 0, 322.0], [0, 800.0, 238.0], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.35, 0.02]))[0]       # ~20 deg toe-in
    C = np.array([300.0, 5.0, 0.0])                            # right camera centre, mm
    return {"K1": K, "D1": np.array([-0.1, 0.05, 0, 0, 0]), "K2": K.copy(),
            "D2": np.array([-0.08, 0.03, 0, 0, 0]), "R": R, "T": -R @ C, "image_size": (W, H)}


def _pairs(calib, n=6000, noise=0.05, seed=0):
    """Points seen all over the left image at 0.6-1.5 m, projected into both cameras."""
    rng = np.random.default_rng(seed)
    px = rng.uniform([0, 0], [W, H], (3 * n, 2))
    ray = cv2.undistortPoints(px.reshape(-1, 1, 2), calib["K1"], calib["D1"]).reshape(-1, 2)
    x = np.c_[ray, np.ones(len(ray))] * rng.uniform(600, 1500, (len(ray), 1))
    pl = cv2.projectPoints(x, np.zeros(3), np.zeros(3), calib["K1"], calib["D1"])[0].reshape(-1, 2)
    pr = cv2.projectPoints(x, cv2.Rodrigues(calib["R"])[0], calib["T"], calib["K2"],
                           calib["D2"])[0].reshape(-1, 2)
    inside = ((pl >= 0) & (pl < [W, H])).all(1) & ((pr >= 0) & (pr < [W, H])).all(1)
    pl, pr = pl[inside][:n], pr[inside][:n]
    return pl + rng.normal(0, noise, pl.shape), pr + rng.normal(0, noise, pr.shape)


def _perturbed(calib, rot_deg=0.5, t_deg=2.0, seed=1):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    dR = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(rot_deg))[0]
    T = calib["T"]
    perp = np.cross(T, rng.normal(size=3))
    dT = cv2.Rodrigues(perp / np.linalg.norm(perp) * np.radians(t_deg))[0]
    return {**calib, "R": dR @ calib["R"], "T": dT @ T}


def _angles(a, b):
    return selfcal._angle_deg(a["R"], b["R"]), selfcal._direction_change_deg(a["T"], b["T"])


@pytest.mark.parametrize("intrinsics", ["keep", "auto"])
def test_recovers_perturbed_extrinsics(intrinsics):
    true = _rig()
    pl, pr = _pairs(true)
    bad = _perturbed(true)
    assert selfcal.rectified_row_difference(bad, pl, pr)["rms_px"] > 2.0
    fixed, rep = selfcal.refine_extrinsics(bad, pl, pr, intrinsics=intrinsics)
    assert rep["status"] == "refined", rep["reason"]
    d_rot, d_t = _angles(fixed, true)
    assert d_rot < 0.02 and d_t < 0.1, (d_rot, d_t)
    assert np.linalg.norm(fixed["T"]) == pytest.approx(np.linalg.norm(true["T"]), rel=1e-12)
    # correct intrinsics: 'auto' must find nothing to change in them
    for k in ("K1", "K2", "D1", "D2"):
        np.testing.assert_array_equal(fixed[k], true[k])
    assert rep["rms_row_after_px"] < 0.1
    assert rep["rotation_change_deg"] == pytest.approx(0.5, abs=0.03)
    assert rep["t_direction_change_deg"] == pytest.approx(2.0, abs=0.1)


def test_correct_calibration_is_left_alone():
    true = _rig()
    pl, pr = _pairs(true)
    out, rep = selfcal.refine_extrinsics(true, pl, pr, intrinsics="auto")
    assert rep["status"] == "not needed"
    assert out is true


def test_refuses_too_few_points():
    true = _rig()
    pl, pr = _pairs(true, n=150)
    bad = _perturbed(true)
    out, rep = selfcal.refine_extrinsics(bad, pl, pr)
    assert len(pl) < selfcal.MIN_POINTS
    assert rep["status"] == "refused" and f"only {len(pl)} stereo correspondences" in rep["reason"]
    assert out is bad


def test_without_row_codes_says_why_the_images_cannot_tell():
    """No row code: neither the epipolar check nor the pairs exist; the report says so
    instead of 'only 0 stereo correspondences'."""
    true = _rig()
    rng = np.random.default_rng(0)
    col = np.tile((np.arange(W) // 5).astype(np.int16), (H, 1))

    def maps():
        return {"col_index": col, "row_index": np.full((H, W), -1, np.int16),
                "col_coord": (col * 5.0 + rng.uniform(0, 5, (H, W))).astype(np.float32),
                "row_coord": np.full((H, W), np.nan, np.float32),
                "reason": np.zeros((H, W), np.uint8)}

    pset = make_pattern_set(bits_y=0, sequence=["white", "black"] + [f"x{k}{i}" for k in range(6, -1, -1) for i in ("", "i")])
    out, rep = selfcal.refine_if_needed(true, [(maps(), maps())], pset)
    assert out is true and rep["status"] == "refused"
    assert "no row code" in rep["reason"] and "0 stereo correspondences" not in rep["reason"]


def test_refuses_implausible_change():
    true = _rig()
    pl, pr = _pairs(true)
    bad = _perturbed(true, rot_deg=25.0, t_deg=1.0)
    out, rep = selfcal.refine_extrinsics(bad, pl, pr)
    assert rep["status"] == "refused" and "implausible" in rep["reason"]
    assert out is bad


def test_rejects_bad_arguments():
    true = _rig()
    with pytest.raises(ValueError, match="pair up"):
        selfcal.refine_extrinsics(true, np.zeros((10, 2)), np.zeros((9, 2)))
    with pytest.raises(ValueError, match="intrinsics"):
        selfcal.refine_extrinsics(true, np.zeros((10, 2)), np.zeros((10, 2)), intrinsics="all")


def test_correspondences_locate_projector_points():
    """Maps of a known camera -> projector mapping: the pairs follow it to sub-pixel."""
    pset = make_pattern_set(400, 300, 9, 9, 1, 1)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    shift = 12.5 + 0.01 * y                        # right image: shifted, as by a disparity

    def maps(xx):
        u, v = 0.6 * xx + 0.05 * y + 7.3, 0.55 * y + 3.1
        inside = (u >= 0) & (u < 400) & (v >= 0) & (v < 300)
        u, v = np.where(inside, u, np.nan), np.where(inside, v, np.nan)
        return {"col_coord": u.astype(np.float32), "row_coord": v.astype(np.float32),
                "reason": np.where(inside, 0, 1).astype(np.uint8)}

    left, right = maps(x), maps(x + shift)
    pl, pr = selfcal.stereo_correspondences(left, right, pset)
    assert len(pl) > 1000
    # the same projector point: right x = left x - shift(y), same row
    np.testing.assert_allclose(pr[:, 0], pl[:, 0] - (12.5 + 0.01 * pl[:, 1]), atol=0.02)
    np.testing.assert_allclose(pr[:, 1], pl[:, 1], atol=0.02)


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_correspondences_of_cameras_of_two_sizes(scale):
    """A right camera of ``scale`` times the left's pixels along each axis, seeing the same
    projector field: the cells are sized for the coarser camera, so both cameras fill them,
    and the pairs follow the mapping (right = scale * left) to sub-pixel. (Sized for both
    cameras' pixels together, the cells came out too small for the coarser camera: 0 pairs.)"""
    pset = make_pattern_set(400, 300, 9, 9, 1, 1)

    def maps(w, h, s):
        y, x = np.mgrid[0:h, 0:w].astype(np.float64) / s
        u, v = 0.6 * x + 0.05 * y + 7.3, 0.55 * y + 3.1
        inside = (u >= 0) & (u < 400) & (v >= 0) & (v < 300)
        return {"col_coord": np.where(inside, u, np.nan).astype(np.float32),
                "row_coord": np.where(inside, v, np.nan).astype(np.float32),
                "reason": np.where(inside, 0, 1).astype(np.uint8)}

    left, right = maps(W, H, 1.0), maps(round(W * scale), round(H * scale), scale)
    pl, pr = selfcal.stereo_correspondences(left, right, pset)
    assert len(pl) > 500
    np.testing.assert_allclose(pr, scale * pl, atol=0.02 * max(1.0, scale))
