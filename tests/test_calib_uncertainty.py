"""The board calibration's jackknife: its figures against the true error of simulated rigs."""

import logging

import cv2
import numpy as np
import pytest

from slscan.calib_uncertainty import (MAX_SHAPE_UNCERTAINTY_MM, board_pixel_pairs,
                                     calibration_uncertainty, triangulate)
from slscan.calibrate import board_points, calibrate_from_corners
from slscan.rigid import rigid_fit
from slscan.steps.calibrate import _say_uncertainty

SIZE = (800, 600)
INNER, SQUARE = (9, 6), 18.0
TRUE = {
    "K1": np.array([[930.0, 0, 402.0], [0, 931.0, 297.0], [0, 0, 1]]),
    "D1": np.array([-0.12, 0.08, 5e-4, -3e-4, 0.0]),
    "K2": np.array([[928.0, 0, 396.0], [0, 929.0, 304.0], [0, 0, 1]]),
    "D2": np.array([-0.10, 0.06, -4e-4, 2e-4, 0.0]),
    "R": cv2.Rodrigues(np.deg2rad([0.3, -13.0, 0.2]))[0],
    "T": np.array([-117.0, 0.8, 13.5]),
}


def _views(n: int, noise_px: float, seed: int) -> tuple:
    """Board corners of ``n`` random board poses seen whole by both cameras, with noise."""
    rng = np.random.default_rng(seed)
    obj = board_points(INNER, SQUARE).astype(np.float64)
    obj = obj - obj.mean(axis=0)
    left, right = {}, {}
    while len(left) < n:
        rvec = np.deg2rad(rng.uniform(-35, 35, 3)) * np.array([1, 1, 0.3])
        tvec = np.array([rng.uniform(-90, 90), rng.uniform(-60, 60), rng.uniform(450, 700)])
        X = obj @ cv2.Rodrigues(rvec)[0].T + tvec
        pl = cv2.projectPoints(X, np.zeros(3), np.zeros(3), TRUE["K1"], TRUE["D1"])[0].reshape(-1, 2)
        pr = cv2.projectPoints(X, cv2.Rodrigues(TRUE["R"])[0], TRUE["T"], TRUE["K2"], TRUE["D2"])[0].reshape(-1, 2)
        if not all(((p >= 5) & (p <= np.array(SIZE) - 6)).all() for p in (pl, pr)):
            continue
        name = f"view{len(left):02d}"
        left[name] = (pl + rng.normal(0, noise_px, pl.shape)).astype(np.float32)
        right[name] = (pr + rng.normal(0, noise_px, pr.shape)).astype(np.float32)
    return left, right


def _estimate_and_truth(n_views: int, seed: int, noise_px: float = 0.15) -> tuple:
    left, right = _views(n_views, noise_px, seed)
    calib = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    u = calibration_uncertainty(left, right, INNER, SQUARE, SIZE, calib, threads=2)
    # the true error at the same test points: the pixels the full calibration makes of the
    # board corners, triangulated with it and with the truth
    pl, pr, _ = board_pixel_pairs(left, calib, INNER, SQUARE, SIZE)
    est, true = triangulate(calib, pl, pr), triangulate(TRUE, pl, pr)
    position = float(np.sqrt(((est - true) ** 2).sum(axis=1).mean()))
    shape = float(np.sqrt(((true - rigid_fit(true, est)) ** 2).sum(axis=1).mean()))
    return u, position, shape


def test_the_jackknife_follows_the_true_error_of_the_calibration():
    # over several noise draws the true error and the jackknife's estimate agree to within
    # a factor of two (the error of one calibration is one draw of what the jackknife
    # estimates the spread of)
    runs = [_estimate_and_truth(12, seed) for seed in range(4)]
    for u, _, _ in runs:
        assert u["status"] == "estimated" and u["views"] == 12
        assert 450 < u["distance_mm"] < 750
        assert u["shape_mm"] < u["position_mm"] and u["depth_mm"] < u["position_mm"]
        assert u["rigid_mm"] ** 2 + u["shape_mm"] ** 2 == pytest.approx(u["position_mm"] ** 2)
    est_pos = np.sqrt(np.mean([u["position_mm"] ** 2 for u, _, _ in runs]))
    true_pos = np.sqrt(np.mean([p ** 2 for _, p, _ in runs]))
    est_shape = np.sqrt(np.mean([u["shape_mm"] ** 2 for u, _, _ in runs]))
    true_shape = np.sqrt(np.mean([s ** 2 for _, _, s in runs]))
    assert 0.5 < true_pos / est_pos < 2.0, (true_pos, est_pos)
    assert 0.4 < true_shape / est_shape < 2.5, (true_shape, est_shape)


def test_fewer_views_and_more_noise_give_a_larger_uncertainty():
    few, _, _ = _estimate_and_truth(5, seed=1)
    many, _, _ = _estimate_and_truth(20, seed=1)
    noisy, _, _ = _estimate_and_truth(20, seed=1, noise_px=0.6)
    assert few["position_mm"] > 1.5 * many["position_mm"]
    assert few["shape_mm"] > many["shape_mm"]
    assert noisy["position_mm"] > 2.5 * many["position_mm"]
    assert noisy["shape_mm"] > 2.5 * many["shape_mm"]


def test_too_few_views_are_not_estimated_and_the_inner_calibrations_stay_quiet(caplog):
    left, right = _views(3, 0.1, seed=2)
    calib = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    u = calibration_uncertainty(left, right, INNER, SQUARE, SIZE, calib)
    assert u["status"] == "not estimated" and "needs 4" in u["why"]
    # left has 3 views only: without any of them the left intrinsics cannot be found, and
    # dropping those runs would understate the scatter
    left, right = _views(6, 0.1, seed=2)
    left = {n: c for n, c in left.items() if n < "view03"}
    calib = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
    u = calibration_uncertainty(left, right, INNER, SQUARE, SIZE, calib)
    assert u["status"] == "not estimated" and "view00, view01, view02" in u["why"]
    # a view the full calibration left out stays out of the jackknife
    left, right = _views(6, 0.1, seed=3)
    bad = np.random.default_rng(4).normal(0, 3.0, right["view02"].shape)
    right["view02"] = (right["view02"] + bad).astype(np.float32)   # a bad view
    with caplog.at_level(logging.WARNING):
        calib = calibrate_from_corners(left, right, INNER, SQUARE, SIZE)
        n_warnings = len(caplog.records)
        u = calibration_uncertainty(left, right, INNER, SQUARE, SIZE, calib)
    assert any("view02" in r for r in calib["left_out"])
    assert u["status"] == "estimated" and u["views"] == 6    # view02 is still used on the left
    assert len(caplog.records) == n_warnings                  # the jackknife added no warning


@pytest.mark.parametrize("shape_mm, warned", [(0.2 * MAX_SHAPE_UNCERTAINTY_MM, False),
                                              (3 * MAX_SHAPE_UNCERTAINTY_MM, True)])
def test_a_calibration_that_limits_the_scan_is_warned_about(caplog, shape_mm, warned):
    u = {"status": "estimated", "views": 8, "points": 400, "distance_mm": 600.0,
         "position_mm": 0.3, "depth_mm": 0.1, "shape_mm": shape_mm}
    with caplog.at_level(logging.INFO, logger="slscan"):
        _say_uncertainty("a1", u)
    (rec,) = [r for r in caplog.records if "calibration uncertainty" in r.getMessage()]
    assert (rec.levelno == logging.WARNING) == warned
    assert f"shape +-{shape_mm:.3f} mm" in rec.getMessage()
    # after self-calibration refined the rig the figures are said to be the board calibration's
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="slscan"):
        _say_uncertainty("a1", {**u, "of": "the board calibration, before self-calibration refined it"})
    assert "(of the board calibration, before self-calibration refined it)" in caplog.records[-1].getMessage()
