"""Lanczos hole filling: enclosed holes only, near-exact on planes, never into background."""

import numpy as np
import pytest

from slscan.fill import lanczos, lanczos_fill


def _plane(h=120, w=160, dtype=np.float32):
    y, x = np.mgrid[0:h, 0:w]
    return (80.0 + 0.05 * x + 0.03 * y).astype(dtype)


def test_kernel_is_lanczos_2():
    assert lanczos(0.0) == pytest.approx(1.0)
    assert lanczos([1.0, 2.0, 2.5, -3.0]) == pytest.approx([0, 0, 0, 0], abs=1e-12)
    x = 0.5
    assert lanczos(x) == pytest.approx(np.sin(np.pi * x) / (np.pi * x)
                                       * np.sin(np.pi * x / 2) / (np.pi * x / 2))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("hole", [(slice(50, 51), slice(70, 71)), (slice(40, 48), slice(60, 66)),
                                  (slice(30, 33), slice(20, 140))],
                         ids=["one pixel", "8 x 6 block", "long thin strip"])
def test_plane_hole_is_filled_near_exactly(dtype, hole):
    truth = _plane(dtype=dtype)
    d = truth.copy()
    d[hole] = np.nan
    out, filled = lanczos_fill(d, max_hole_px=10)
    assert out.dtype == np.float32 and filled.dtype == bool
    assert np.array_equal(filled, np.isnan(d))
    assert np.abs(out - truth)[filled].max() < 0.03
    assert np.array_equal(out[~filled], d[~filled].astype(np.float32))


def test_occlusion_strip_beside_a_step_is_filled_from_its_row():
    # a tall, narrow occlusion strip: bounded along rows only
    d = _plane()
    d[20:100, 70:100] += 20.0  # a box in front
    d[20:100, 64:70] = np.nan  # the strip that only the left camera sees
    out, filled = lanczos_fill(d, max_hole_px=8)
    assert filled[20:100, 64:70].all() and filled.sum() == 80 * 6
    lo, hi = np.nanmin(d[20:100, 60:104]), np.nanmax(d[20:100, 60:104])
    assert np.all((out[filled] > lo - 1) & (out[filled] < hi + 1))


def test_does_not_grow_into_background():
    y, x = np.mgrid[0:120, 0:160]
    part = (x - 80) ** 2 + (y - 60) ** 2 < 45 ** 2
    truth = _plane()
    d = np.where(part, truth, np.nan).astype(np.float32)
    d[70:75, 60:65] = np.nan  # an enclosed hole
    d[10:60, 78:82] = np.nan  # a notch open to the background
    out, filled = lanczos_fill(d, max_hole_px=12)
    assert not filled[~part].any()
    assert not filled[10:60, 78:82].any()
    assert filled[70:75, 60:65].all() and filled.sum() == 25
    assert np.abs(out - truth)[filled].max() < 0.03
    assert np.isnan(out[~part]).all()


def test_hole_joined_to_an_open_notch_is_not_filled():
    d = _plane()
    d[:, :10] = np.nan  # background along the left edge
    d[50:54, 10:30] = np.nan  # a slot from the background into the part
    out, filled = lanczos_fill(d, max_hole_px=30)
    assert not filled.any()
    assert np.isnan(out[50:54, 10:30]).all()


def test_too_large_a_hole_is_left():
    d = _plane()
    d[30:60, 40:80] = np.nan
    _, filled = lanczos_fill(d, max_hole_px=20)
    assert not filled.any()
    _, filled = lanczos_fill(d, max_hole_px=40)
    assert filled[30:60, 40:80].all()


def test_region_limits_filling():
    d = _plane()
    d[40:46, 40:46] = np.nan
    region = np.ones(d.shape, bool)
    region[40:46, 43:46] = False  # e.g. a projector shadow
    _, filled = lanczos_fill(d, max_hole_px=10, region=region)
    assert not filled[~region].any()
    # the allowed part is still bounded along its columns
    assert filled[40:46, 40:43].all()
    region[38:48, 38:48] = False  # shadow all round: nothing bounds the hole any more
    region[40:46, 40:43] = True
    d[~region] = np.nan  # the shadow has no disparity either
    _, filled = lanczos_fill(d, max_hole_px=10, region=region)
    assert not filled.any()


def test_bad_input():
    with pytest.raises(ValueError, match="2-D"):
        lanczos_fill(np.zeros((3, 4, 5)), 4)
    with pytest.raises(ValueError, match="max_hole_px"):
        lanczos_fill(np.zeros((3, 4)), 0)
    with pytest.raises(ValueError, match="region"):
        lanczos_fill(np.zeros((3, 4)), 4, region=np.ones((4, 3), bool))
    with pytest.raises(ValueError, match="a = 2"):
        lanczos_fill(np.zeros((3, 4)), 4, a=3)
