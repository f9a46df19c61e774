"""Coarse and fine matching on a ray-cast synthetic rectified scene (tests/match_scene.py)."""

import cv2
import numpy as np
import pytest

from slscan import match, match_fine, reasons
from match_scene import matchable, scene

RANGE = (60.0, 160.0)  # the scene's disparities are 84-120 px


@pytest.fixture(scope="module")
def sc():
    return scene(frames=True)


@pytest.fixture(scope="module")
def coarse(sc):
    return match.match_coarse(sc["left"], sc["right"], *RANGE)


def _occluded(s):
    return s["lit"] & ~s["seen_by_right"] & (s["left"]["reason"] == reasons.VALID)


# -- disparity range ------------------------------------------------------------------------
def test_disparity_range_from_P2_and_Q_agree_with_f_b_over_z():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.01, -0.05, 0.002]))[0]
    T = np.array([[-120.0], [0.5], [1.0]])
    for flags in (cv2.CALIB_ZERO_DISPARITY, 0):
        R1, R2, P1, P2, Q, *_ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (640, 480),
                                                  R, T, flags=flags, alpha=0)
        lo_p, hi_p = match.disparity_range(P1, P2, 300.0, 800.0)
        lo_q, hi_q = match.disparity_range(P1, Q, 300.0, 800.0)
        assert (lo_p, hi_p) == pytest.approx((lo_q, hi_q), rel=1e-9)
        f, b = P1[0, 0], np.linalg.norm(T)
        shift = P1[0, 2] - P2[0, 2]
        assert hi_p == pytest.approx(f * b / 300.0 + shift, rel=1e-6)
        assert lo_p == pytest.approx(f * b / 800.0 + shift, rel=1e-6)


@pytest.mark.parametrize("z", [(0.0, 500.0), (600.0, 500.0), (-1.0, 2.0)])
def test_disparity_range_rejects_bad_depths(z):
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    with pytest.raises(ValueError, match="z_min"):
        match.disparity_range(P1, P1, *z)


def test_disparity_range_rejects_vertical_rig():
    P1 = np.array([[800.0, 0, 320, 0], [0, 800, 240, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[1, 3] = -800.0 * 120
    with pytest.raises(ValueError, match="vertical"):
        match.disparity_range(P1, P2, 300, 800)


# -- coarse ---------------------------------------------------------------------------------
def test_stripe_size_is_the_stripe_width_in_camera_px(sc):
    bw, bh = match.stripe_size(sc["left"])
    # projector 854 px / 128 stripes = 6.67 px, the camera sees ~1.4 projector px per px
    assert 3.0 <= bw <= 6.5
    assert 1.5 <= bh <= 4.0


def test_coarse_finds_the_block_within_a_stripe(sc, coarse):
    disp, why = coarse
    m = matchable(sc, *RANGE)
    bw, _ = match.stripe_size(sc["left"])
    ok = m & (why == reasons.VALID)
    assert ok.sum() >= 0.99 * m.sum()
    err = np.abs(disp - sc["disparity"])[ok]
    assert np.mean(err <= bw) >= 0.995
    assert disp.dtype == np.float32 and why.dtype == np.uint8


def test_coarse_carries_left_decode_reasons(sc, coarse):
    _, why = coarse
    bad = sc["left"]["reason"] != reasons.VALID
    assert np.array_equal(why[bad], sc["left"]["reason"][bad])
    assert np.all(why[~np.isfinite(coarse[0])] != reasons.VALID)


def test_coarse_says_which_decoded_pixels_had_no_coordinate(sc):
    """A decoded stripe without a coordinate (its boundaries clipped or cut): 'stripe
    boundaries not located'; a pixel without a stripe (on a rig that matches the row code,
    the row code failed where the column code's reason is 0): no code to match."""
    left = {k: np.array(v, copy=True) for k, v in sc["left"].items()}
    ok = left["reason"] == reasons.VALID
    rows = np.zeros(ok.shape, bool)
    rows[40:50] = True
    no_coord, no_stripe = ok & rows & (np.arange(ok.shape[1]) < ok.shape[1] // 2), ok & rows
    no_stripe &= ~no_coord
    left["col_coord"][no_coord] = np.nan
    left["col_index"][no_stripe] = -1
    left["col_coord"][no_stripe] = np.nan
    _, why = match.match_coarse(left, sc["right"], *RANGE)
    assert no_coord.sum() > 100 and no_stripe.sum() > 100
    assert (why[no_coord] == reasons.NO_COORD).all()
    assert (why[no_stripe] == reasons.NO_CODE).all()
    assert not (why[~rows] == reasons.NO_COORD).any()


def test_coarse_flags_out_of_range_blocks(sc):
    disp, why = match.match_coarse(sc["left"], sc["right"], 60.0, 110.0)
    plate = matchable(sc, *RANGE) & (sc["disparity"] > 115)  # the plate: d = 120 px
    assert plate.sum() > 1000
    assert np.mean(why[plate] == reasons.DISPARITY_RANGE) > 0.99
    assert np.nanmax(disp) <= 110.0


def test_coarse_row_step_inherits_block_disparity(sc, coarse):
    disp2, why2 = match.match_coarse(sc["left"], sc["right"], *RANGE, step=(1, 2))
    both = (why2 == reasons.VALID) & (coarse[1] == reasons.VALID)
    assert both.sum() > 0.9 * (coarse[1] == reasons.VALID).sum()
    bw, _ = match.stripe_size(sc["left"])
    assert np.mean(np.abs(disp2 - coarse[0])[both] <= bw) > 0.99
    with pytest.raises(ValueError, match="block height"):
        match.match_coarse(sc["left"], sc["right"], *RANGE, step=(1, 40))


def test_coarse_rejects_bad_input(sc):
    with pytest.raises(ValueError, match="min_disp"):
        match.match_coarse(sc["left"], sc["right"], 100.0, 50.0)
    small = {k: v[:10] for k, v in sc["right"].items() if k != "frames"}
    with pytest.raises(ValueError, match="shape"):
        match.match_coarse(sc["left"], small, *RANGE)
    with pytest.raises(ValueError, match="lack"):
        match.match_coarse(sc["left"], {"col_index": sc["right"]["col_index"]}, *RANGE)


# -- precise fine match ---------------------------------------------------------------------
@pytest.mark.parametrize("kw", [{}, {"proj_f": -850.0}, {"bits": (7, 0)},
                                {"plate": (-60.0, 40.0, -50.0, 40.0, 470.0)}],
                         ids=["default", "mirrored projector", "no row code", "small step"])
def test_precise_accuracy_coverage_and_occlusion(kw):
    s = scene(noise=0.05, **kw)
    c = match.match_coarse(s["left"], s["right"], *RANGE)
    disp, cost, why = match.match_fine(s["left"], s["right"], c)
    m = matchable(s, *RANGE)
    ok = m & (why == reasons.VALID)
    err = (disp - s["disparity"])[ok]
    assert ok.sum() >= 0.97 * m.sum()
    assert np.sqrt(np.mean(err ** 2)) <= 0.1
    assert np.mean(np.abs(err) > 1.0) <= 0.005
    occ = _occluded(s)
    assert occ.sum() > 1000
    assert np.mean(why[occ] != reasons.VALID) >= 0.99
    # the few accepted lie on the visibility edge, beside a pixel the right camera sees (a
    # crossing may lie a little past a right segment's end), and are measured right
    accepted = occ & (why == reasons.VALID)
    beside_seen = cv2.dilate(s["seen_by_right"].astype(np.uint8), np.ones((1, 3), np.uint8)) > 0
    assert np.all(beside_seen[accepted])
    assert np.all(np.abs(disp - s["disparity"])[accepted] < 1.0)
    assert np.all(np.isfinite(disp) == (why == reasons.VALID))
    assert np.all(cost[ok] >= 0) and np.isnan(cost[why != reasons.VALID]).all()
    assert disp.dtype == cost.dtype == np.float32


def test_precise_flags_row_mismatch(sc, coarse):
    right = dict(sc["right"])
    right["row_coord"] = right["row_coord"].copy()
    right["row_coord"][:, 100:200] += 20.0  # rows that disagree by five stripes
    disp, _, why = match.match_fine(sc["left"], right, coarse)
    m = matchable(sc, *RANGE)
    x_right = np.arange(disp.shape[1])[None, :] - sc["disparity"]
    hit = m & (x_right > 102) & (x_right < 198)
    assert hit.sum() > 1000
    assert np.mean(why[hit] == reasons.ROW_MISMATCH) > 0.95
    assert np.isnan(disp[why == reasons.ROW_MISMATCH]).all()


def test_precise_carries_coarse_reasons(sc, coarse):
    _, _, why = match.match_fine(sc["left"], sc["right"], coarse)
    failed = coarse[1] != reasons.VALID
    assert np.array_equal(why[failed], coarse[1][failed])


def test_precise_range_check(sc, coarse):
    disp, _, why = match.match_fine(sc["left"], sc["right"], coarse, min_disp=60.0, max_disp=110.0)
    assert np.nanmax(disp) <= 110.0
    plate = matchable(sc, *RANGE) & (sc["disparity"] > 115)
    assert np.mean(why[plate] == reasons.DISPARITY_RANGE) > 0.99


# -- paper fine match -----------------------------------------------------------------------
def test_paper_gives_integer_disparities_inside_the_block(sc, coarse):
    disp, cost, why = match.match_fine(sc["left"], sc["right"], coarse, mode="paper")
    m = matchable(sc, *RANGE)
    ok = m & (why == reasons.VALID)
    assert ok.sum() >= 0.97 * m.sum()
    assert np.array_equal(disp[ok], np.round(disp[ok]))
    bw, _ = match.stripe_size(sc["left"])
    err = np.abs(disp - sc["disparity"])[ok]
    assert np.mean(err <= bw) > 0.99
    assert np.all(cost[ok] >= 0)
    # the right pixel it picked carries the left pixel's column stripe
    ys, xs = np.nonzero(ok)
    xr = (xs - disp[ys, xs]).astype(int)
    assert np.mean(sc["right"]["col_index"][ys, xr] == sc["left"]["col_index"][ys, xs]) > 0.999


def test_match_fine_rejects_bad_input(sc, coarse):
    with pytest.raises(ValueError, match="mode"):
        match.match_fine(sc["left"], sc["right"], coarse, mode="sgm")
    with pytest.raises(ValueError, match="coarse"):
        match.match_fine(sc["left"], sc["right"], coarse[0][:5])
    no_frames = {k: v for k, v in sc["left"].items() if k != "frames"}
    with pytest.raises(ValueError, match="frames"):
        match.match_fine(no_frames, sc["right"], coarse, mode="paper")


def test_precise_does_not_depend_on_banding_or_threads(sc, coarse):
    ref = match.match_fine(sc["left"], sc["right"], coarse, rows_per_band=sc["left"]["reason"].shape[0])
    for kw in ({"rows_per_band": 7}, {"rows_per_band": 16, "threads": 2}):
        got = match.match_fine(sc["left"], sc["right"], coarse, **kw)
        for a, b in zip(ref, got):
            assert np.array_equal(a, b, equal_nan=True)


def test_coarse_falls_back_to_the_neighbour_stripe(sc):
    """Where the right camera skips a stripe (narrower than a pixel there), left pixels of
    that stripe find no run with their label: the runs of the stripes beside it seed them,
    and the fine match still measures them."""
    right = dict(sc["right"])
    col = right["col_index"].copy()
    skipped = (col % 7 == 3) & (col >= 0)
    col[skipped] += 1                      # the right row never shows stripes 3, 10, 17, ...
    right["col_index"] = col
    disp, why = match.match_coarse(sc["left"], right, *RANGE)
    m = matchable(sc, *RANGE) & (sc["left"]["col_index"] % 7 == 3)
    bw, _ = match.stripe_size(sc["left"])
    assert m.sum() > 1000
    assert np.mean(why[m] == reasons.VALID) > 0.99
    assert np.mean(np.abs(disp - sc["disparity"])[m & (why == reasons.VALID)] <= bw) > 0.99
    fine, _, fine_why = match.match_fine(sc["left"], right, (disp, why))
    ok = m & (fine_why == reasons.VALID)
    assert ok.sum() > 0.97 * m.sum()
    assert np.sqrt(np.mean((fine - sc["disparity"])[ok] ** 2)) <= 0.1


def _edge_rows(h=24, noise=0.02, seed=1):
    """Rectified maps of a plate's edge in front of a plane, as a real decode gives them.

    Along every row: the plate (disparity 20 px) up to left x 80, the plane behind it
    (disparity 3.6 px) from x 84 on, the projector column rising 0.6 projector px per px on
    both. The left camera sees the plate's end face edge-on: its pixels 80-83 blend the two
    surfaces (a straight ramp of the column between them). The right camera sees the end face
    over 18 px, its column rising slowly (0.35 per px) from the plate's to the plane's.
    Returns left, right maps and the true disparity of the clean left pixels (NaN blended).
    """
    w = 160
    rng = np.random.default_rng(seed)
    x = np.arange(w, dtype=np.float64)
    plate = lambda xl: 100.0 + 0.6 * xl             # noqa: E731 (u of a left pixel on the plate)
    xr_face0 = 80 - 20.0                              # where the right sees the end face begin
    u_face_end = plate(80) + 0.35 * 18                # and end
    plane = lambda xl: u_face_end + 0.6 * (xl - 3.6 - (xr_face0 + 18))  # noqa: E731
    u_l = np.where(x < 80, plate(x), plane(x))
    u_l[80:84] = np.linspace(u_l[79], u_l[84], 6)[1:-1]   # blended pixels
    truth = np.where(x < 80, 20.0, 3.6)
    truth[80:84] = np.nan
    xr = x
    u_r = np.where(xr < xr_face0, plate(xr + 20.0),
                   np.where(xr < xr_face0 + 18, plate(80) + 0.35 * (xr - xr_face0),
                            plane(xr + 3.6)))

    def maps(u):
        u = np.repeat(u[None, :], h, axis=0) + rng.normal(0, noise, (h, w))
        v = np.repeat(np.arange(h, dtype=np.float64)[:, None] * 0.6 + 50, w, axis=1)
        return {"col_index": np.floor(u / (854 / 128)).astype(np.int16),
                "row_index": np.floor(v / 3.75).astype(np.int16),
                "col_coord": u.astype(np.float32), "row_coord": v.astype(np.float32),
                "reason": np.zeros((h, w), np.uint8)}
    return maps(u_l), maps(u_r), np.repeat(truth[None, :], h, axis=0)


def test_precise_drops_blended_pixels_at_depth_edges():
    """A left pixel that blends the plate and the plane behind it crosses the right's view of
    the end face: a match of neither surface, which passes the left-right check. It breaks
    from its row's disparity (a ramp steeper than any surface both cameras see) and is dropped;
    the clean pixels beside it are kept."""
    left, right, truth = _edge_rows()
    blended = np.isnan(truth)
    c = match.match_coarse(left, right, -10.0, 40.0)
    disp, _, why = match.match_fine(left, right, c)
    # without the continuity check the blended pixels are kept, wrong by pixels
    loose, _, _ = match.match_fine(left, right, c, continuity_tol_px=np.inf)
    off = np.minimum(np.abs(loose - 20.0), np.abs(loose - 3.6)) > 1.0
    assert np.sum(blended & off) > 0.5 * blended.sum()
    assert np.all(why[blended] != reasons.VALID)
    assert np.mean(why[blended & off] == reasons.BREAKS_ROW) > 0.5   # named for what they are
    assert np.isnan(disp[blended]).all()
    clean = ~blended & ~np.isnan(truth)
    clean[:, 76:88] = False    # the pixels beside the edge may go either way
    clean[:, :22] = clean[:, -2:] = False   # left x < 20: the partner is off the right image
    assert np.mean(why[clean] == reasons.VALID) > 0.99
    assert np.nanmax(np.abs(disp - truth)[clean]) < 0.2


def test_precise_reaches_a_little_past_a_segment_end(sc, coarse):
    """Right pixels 200-209 have no coordinate: a left pixel whose partner lies within
    _PAST_END_PX of 199 or 210 is matched to first order (the end pair's slope), further ones not."""
    reach_px = match_fine._PAST_END_PX
    right = dict(sc["right"])
    hole = slice(200, 210)
    right["col_coord"] = right["col_coord"].copy()
    right["col_coord"][:, hole] = np.nan
    right["reason"] = right["reason"].copy()
    right["reason"][:, hole] = reasons.SHADOW
    disp, _, why = match.match_fine(sc["left"], right, coarse)
    m = matchable(sc, *RANGE)
    x_true = np.arange(disp.shape[1])[None, :] - sc["disparity"]
    margin = 0.05                                       # the decoded coordinates' noise
    reach = m & (((x_true > 199 + margin) & (x_true < 199 + reach_px - margin))
                 | ((x_true > 210 - reach_px + margin) & (x_true < 210 - margin)))
    beyond = m & (x_true > 199 + reach_px + 0.3) & (x_true < 210 - reach_px - 0.3)
    assert reach.sum() > 50 and beyond.sum() > 1000
    got = reach & (why == reasons.VALID)
    assert got.sum() >= 0.9 * reach.sum()
    err = (disp - sc["disparity"])[got]
    assert np.sqrt(np.mean(err ** 2)) <= 0.1
    assert np.all(why[beyond] != reasons.VALID)


def test_precise_matches_the_columns_with_data_only(sc, monkeypatch):
    # with a background on both sides the fine match works on the columns between the
    # first and the last valid pixel of each band: the same bytes as over the whole width
    import slscan.spans
    cut = {}
    for cam, (x0, x1) in (("left", (70, 400)), ("right", (40, 350))):
        maps = dict(sc[cam])
        reason = np.array(maps["reason"])
        reason[:, :x0] = reasons.SHADOW
        reason[:, x1:] = reasons.SHADOW
        reason[100:140, :200] = reasons.SHADOW       # and bands whose span is narrower
        maps["reason"] = reason
        cut[cam] = maps
    coarse = match.match_coarse(cut["left"], cut["right"], *RANGE)
    seen = []
    real = slscan.spans.column_span
    monkeypatch.setattr(slscan.spans, "column_span",
                        lambda hit, margin=0: seen.append(real(hit, margin)) or seen[-1])
    got = match.match_fine(cut["left"], cut["right"], coarse, rows_per_band=16)
    assert seen and all(c0 > 30 and c1 < 410 for c0, c1 in seen)
    monkeypatch.setattr(slscan.spans, "column_span", lambda hit, margin=0: (0, hit.size))
    whole = match.match_fine(cut["left"], cut["right"], coarse, rows_per_band=16)
    assert np.isfinite(got[0]).sum() > 0.4 * got[0].size
    for a, b in zip(whole, got):
        assert a.tobytes() == b.tobytes()
