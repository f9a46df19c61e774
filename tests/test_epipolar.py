"""The epipolar check on synthetic rectified decoded maps."""

import numpy as np
import pytest

from slscan.epipolar import epipolar_check

H, W = 240, 320
F, CX, CY = 420.0, 159.5, 119.5
BASELINE = 100.0


def _decoded_pair(row_codes=True, rounding=None):
    """Rectified decoded maps of a tilted plane lit by a projector between the cameras.

    Ideal rectified cameras (focal F, one principal point), the right one BASELINE mm to the
    right; the projector (854 x 480, 7 x 4 px stripes) sits between them.
    """
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(x - CX) / F, (y - CY) / F, np.ones_like(x)], -1)
    n, d = np.array([0.25, 0.1, 1.0]), 600.0           # plane n . p = d
    pk = np.array([[700.0, 0, 427], [0, 700.0, 240], [0, 0, 1]])
    proj_centre = np.array([BASELINE / 2, -20.0, 0.0])
    maps = []
    for k, centre in enumerate((np.zeros(3), np.array([BASELINE, 0.0, 0.0]))):
        if rounding is not None:
            ray = np.stack([(x - CX) / F, (y + rounding[k] - CY) / F, np.ones_like(x)], -1)
        s = (d - n @ centre) / (ray @ n)
        p = centre + ray * s[..., None] - proj_centre
        uv = p @ pk.T
        u, v = uv[..., 0] / uv[..., 2], uv[..., 1] / uv[..., 2]
        inside = (u >= 0) & (u < 854) & (v >= 0) & (v < 480)
        col = np.where(inside, np.floor(u / 7), -1).astype(np.int16)
        row = np.where(inside & row_codes, np.floor(v / 4), -1).astype(np.int16)
        maps.append({"col_index": col, "row_index": row,
                     "reason": np.where(inside, 0, 1).astype(np.uint8)})
    return maps


def test_consistent_pair_is_ok():
    left, right = _decoded_pair()
    check = epipolar_check(left, right)
    assert check["ok"] and check["verdict"] == "ok"
    assert check["n_codes"] > 100
    assert check["rms_row_px"] < 0.15          # centroids agree to about 0.1 px
    assert check["disparity_sign"] == 1 and check["positive_fraction"] > 0.99
    # disparity f * b / Z at Z ~ 600 mm
    assert 55 < check["median_disparity_px"] < 85
    assert check["threshold_px"] == 1.0         # 4-px row stripes are ~2.5 px tall here


def test_labels_rounded_to_the_nearest_pixel_pass():
    """Nearest-pixel labels move each camera's stripe borders by up to half a pixel, much the
    same along a border: a correct rig then scores a few tenths of a pixel, and must pass."""
    rng = np.random.default_rng(0)

    def rounding():
        # offsets in [-0.5, 0.5) px, constant over 40 x 8 px patches (a border rounds alike
        # until its raw position crosses a pixel row)
        r = np.repeat(rng.uniform(-0.5, 0.5, (H // 8 + 1, W // 40)), 40, axis=1)
        return np.repeat(r, 8, axis=0)[:H]

    left, right = _decoded_pair(rounding=(rounding(), rounding()))
    check = epipolar_check(left, right)
    assert 0.25 < check["rms_row_px"] < 0.6
    # the tolerance keeps a margin over this floor (half a pixel did not: real rigs with
    # their true calibration scored up to 0.58 px and failed)
    assert check["ok"], check["verdict"]
    assert check["threshold_px"] >= 1.5 * check["rms_row_px"]


def test_rows_off_by_two_pixels():
    left, right = _decoded_pair()
    shifted = {k: np.concatenate([np.full((2, W), -1 if k != "reason" else 1, v.dtype), v[:-2]])
               for k, v in right.items()}
    check = epipolar_check(left, shifted)
    assert not check["ok"]
    assert check["verdict"].startswith("rows differ by")
    assert check["rms_row_px"] == pytest.approx(2.0, abs=0.1)
    assert "the calibration does not fit these images" in check["verdict"]
    assert check["median_row_px"] == pytest.approx(-2.0, abs=0.2)


def test_swapped_cameras():
    left, right = _decoded_pair()
    check = epipolar_check(right, left)
    assert not check["ok"]
    assert check["verdict"].startswith("disparities are negative")
    assert "swapped" in check["verdict"] and check["disparity_sign"] == -1


def test_principal_point_offset_from_the_rectification():
    left, right = _decoded_pair()
    # a rectification with cx2 = cx1 - 300 expects x_l - x_r = 300 + f b / Z: the measured
    # ~70 px is then -230 px of geometric disparity, a point behind the rig
    P1 = np.array([[F, 0, CX, 0], [0, F, CY, 0], [0, 0, 1, 0]])
    P2 = np.array([[F, 0, CX - 300, -F * BASELINE], [0, F, CY, 0], [0, 0, 1, 0]])
    check = epipolar_check(left, right, {"P1": P1, "P2": P2})
    assert "swapped" in check["verdict"]
    P2[0, 2] = CX
    assert epipolar_check(left, right, {"P1": P1, "P2": P2})["ok"]


def test_cannot_check_without_row_codes_or_overlap():
    left, right = _decoded_pair(row_codes=False)
    check = epipolar_check(left, right)
    assert not check["ok"] and check["verdict"].startswith("cannot check: no row code")
    left, right = _decoded_pair()
    right = {**right, "col_index": np.full((H, W), -1, np.int16)}
    assert epipolar_check(left, right)["verdict"].startswith("cannot check")


def test_code_blocks_are_the_per_pixel_sums_and_extents():
    """The code summary groups runs along the rows; every code's count, coordinate sums and
    extent must be exactly those of its pixels (random maps: runs cut by the row ends,
    by invalid pixels and by other codes, codes in several pieces)."""
    from slscan.epipolar import _code_blocks, _valid

    rng = np.random.default_rng(3)
    for _ in range(100):
        h, w = rng.integers(1, 16, 2)
        maps = {"col_index": rng.integers(-1, 5, (h, w)).astype(np.int16),
                "row_index": rng.integers(-1, 3, (h, w)).astype(np.int16),
                "reason": (rng.random((h, w)) < 0.2).astype(np.uint8)}
        mask = _valid(maps)
        if not mask.any():
            continue
        got = _code_blocks(maps, mask)
        y, x = np.nonzero(mask)
        pairs = np.stack([maps["col_index"][mask], maps["row_index"][mask]], 1)
        codes, inverse = np.unique(pairs, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        np.testing.assert_array_equal(got["col"], codes[:, 0])
        np.testing.assert_array_equal(got["row"], codes[:, 1])
        for k, (c, r) in enumerate(codes):
            sel = inverse == k
            assert got["n"][k] == sel.sum()
            assert got["sx"][k] == x[sel].sum() and got["sy"][k] == y[sel].sum()
            assert (got["x0"][k], got["x1"][k]) == (x[sel].min(), x[sel].max())
            assert (got["y0"][k], got["y1"][k]) == (y[sel].min(), y[sel].max())
