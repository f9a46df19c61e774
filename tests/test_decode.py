"""Decode: synthetic camera views with a known camera -> projector mapping."""

import numpy as np
import pytest

from slscan import reasons
from slscan._decode_edges import line_coords, transition_bits
from slscan._decode_synth import render_views
from slscan.decode import MODE_INVERSE, MODE_NONE, MODE_THRESHOLD, decode
from slscan.patterns import gray_encode, make_pattern_set, paper_sequence, stripe_edges, stripe_index

H, W = 240, 320
SHADOW = (20, 60, 30, 90)     # y0, y1, x0, x1
BRIGHT = (150, 190, 200, 250)
PAPER = make_pattern_set()    # 7 + 7 bits, stripes 854/128 x 480/128, white black first
OPENCV = make_pattern_set(1280, 800, 11, 10, 1, 1, sequence=(
    [f"x{k}{i}" for k in range(10, -1, -1) for i in ("", "i")]
    + [f"y{k}{i}" for k in range(9, -1, -1) for i in ("", "i")] + ["white", "black"]))


def _view(pset, **kw):
    return render_views(pset, H, W, noise_dn=1.5, shadow_box=SHADOW, bright_box=BRIGHT, **kw)


@pytest.fixture(scope="module")
def paper_view():
    return _view(PAPER)


@pytest.fixture(scope="module")
def paper_decoded(paper_view):
    return decode(paper_view["frames"], PAPER)


def _far_from_edges(true, pset, axis, min_px=1.0):
    """Pixels more than ``min_px`` camera px from a stripe boundary (local gradient)."""
    edges = stripe_edges(pset, axis)
    gy, gx = np.gradient(true)
    to_edge = np.abs(true[..., None] - edges[None, None, :]).min(axis=-1)
    return to_edge / np.hypot(gx, gy) > min_px


def _scores(view, dec, pset):
    """Per axis: fraction of the lit, unsaturated pixels away from boundaries with the true
    stripe, and the RMS / max coordinate error over all lit pixels with a coordinate."""
    seen = view["lit"] & ~view["saturated"]
    out = {}
    for ax, key, name in (("x", "u", "col"), ("y", "v", "row")):
        true = view[key]
        far = seen & _far_from_edges(true, pset, ax)
        right = dec[name + "_index"] == stripe_index(np.floor(true), pset.stripe_px(ax))
        err = (dec[name + "_coord"] - true)[seen & np.isfinite(dec[name + "_coord"])]
        out[ax] = {"index": right[far].mean(), "rms": np.sqrt(np.mean(err ** 2)),
                   "max": np.abs(err).max(), "coord_fraction": np.isfinite(dec[name + "_coord"])[far].mean()}
    return out


def test_transition_bit_is_the_one_gray_bit_that_changes():
    n = 1000
    bits = transition_bits(n)
    m = np.arange(n - 1)
    assert np.array_equal(gray_encode(m) ^ gray_encode(m + 1), 1 << bits)


def test_paper_set_indices_and_coordinates(paper_view, paper_decoded):
    sc = _scores(paper_view, paper_decoded, PAPER)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995, sc
        assert sc[ax]["coord_fraction"] >= 0.97, sc     # stripes at shadows have one edge
        # minified view (2.4 projector px per camera px): ~0.04 px RMS measured
        assert sc[ax]["rms"] <= 0.1, sc
    assert paper_decoded["quality"]["x"]["mode"] == MODE_INVERSE
    assert paper_decoded["quality"]["noise_dn"] == pytest.approx(1.5, rel=0.15)


def test_magnified_view_is_a_hundredth_of_a_projector_pixel():
    """About 4 camera px per projector px (the paper's rig): the crossings are sharp."""
    view = _view(PAPER, u_range=(300, 380), v_range=(200, 260))
    sc = _scores(view, decode(view["frames"], PAPER), PAPER)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.03, sc


def test_output_types(paper_decoded):
    d = paper_decoded
    for k, dt in (("col_index", np.int16), ("row_index", np.int16), ("col_coord", np.float32),
                  ("row_coord", np.float32), ("contrast", np.uint8), ("reason", np.uint8),
                  ("row_reason", np.uint8), ("white", np.uint8)):
        assert d[k].dtype == dt and d[k].shape == (H, W), k
    bad = d["reason"] > 0
    assert np.all(d["col_index"][bad] == -1) and np.all(np.isnan(d["col_coord"][bad]))
    # a coordinate never leaves its pixel's stripe (but for float32 rounding)
    s = d["col_index"]
    ok = np.isfinite(d["col_coord"])
    edges = stripe_edges(PAPER, "x")
    assert np.all(d["col_coord"][ok] >= edges[s[ok]] - 1e-3)
    assert np.all(d["col_coord"][ok] <= edges[s[ok] + 1] + 1e-3)


def test_reasons_in_shadow_and_saturated_patch(paper_view, paper_decoded):
    r = paper_decoded["reason"]
    y0, y1, x0, x1 = SHADOW
    inside = r[y0 + 2:y1 - 2, x0 + 2:x1 - 2]
    # all rejected; the odd pixel whose noise passes the shadow test fails its bits instead
    assert np.all(inside != reasons.VALID) and np.mean(inside == reasons.SHADOW) >= 0.99
    # the bright patch saturates the white and every lit pattern, but against its inverse
    # each bit is still decided (the unlit one is not clipped): right stripes; so bright
    # (the lit level ~2 x the sensor's maximum) that nearly every crossing has a clipped
    # pixel beside it: few coordinates, and those right (test_clipped_crossings_...)
    y0, y1, x0, x1 = BRIGHT
    patch = (slice(y0, y1), slice(x0, x1))
    assert np.mean(r[patch] == reasons.VALID) >= 0.99
    true_s = stripe_index(np.floor(paper_view["u"][patch]), PAPER.stripe_px_x)
    assert np.mean(paper_decoded["col_index"][patch] == true_s) >= 0.99
    inner = (slice(y0 + 2, y1 - 2), slice(x0 + 2, x1 - 2))
    coord = paper_decoded["col_coord"][inner]
    assert np.isfinite(coord).mean() <= 0.2
    assert np.nanmax(np.abs(coord - paper_view["u"][inner]), initial=0.0) <= 0.2
    # what clipping costs is the patch, less its few located pixels, of the lit area
    share = paper_decoded["quality"]["overexposed_fraction_of_lit"]
    patch_share = (y1 - y0) * (x1 - x0) / np.count_nonzero(r != reasons.SHADOW)
    assert 0.85 * patch_share <= share <= patch_share, (share, patch_share)
    # the shadow mask agrees with the truth almost everywhere (penumbra pixels differ)
    assert ((r == reasons.SHADOW) == ~paper_view["lit"]).mean() >= 0.99
    assert np.count_nonzero(r == reasons.VALID) / r.size >= 0.93


def test_low_contrast_and_out_of_range_and_outliers(paper_view):
    frames = paper_view["frames"].copy()

    def flatten(box, bits):
        # pattern and inverse of ``bits`` both near their mean (10 % modulation left)
        f = frames[:, box[0], box[1]].astype(np.float32)
        for k in bits:
            p, i = PAPER.index(f"x{k}"), PAPER.index(f"x{k}i")
            m = 0.5 * (f[p] + f[i])
            f[p], f[i] = m + 0.1 * (f[p] - m), m - 0.1 * (f[p] - m)
        frames[:, box[0], box[1]] = np.rint(f).astype(np.uint8)
    # interreflection-like: every bit, the coarse ones too, loses its contrast
    flatten((slice(100, 130), slice(20, 60)), range(7))
    # the fine bits alone: too little contrast to trust, but no sign of bounced light
    flatten((slice(140, 170), slice(20, 60)), range(3))
    # a code the projector does not have: 7 bits, 7 px stripes leave codes of stripes >= 122
    pset = make_pattern_set(854, 480, 7, 7, 7, 4)
    g = int(gray_encode(125))
    oor = (slice(200, 215), slice(20, 40))
    for k in range(7):
        hi, lo = (PAPER.index(f"x{k}"), PAPER.index(f"x{k}i"))[::1 if g >> k & 1 else -1]
        frames[hi, oor[0], oor[1]], frames[lo, oor[0], oor[1]] = 180, 20
    # one isolated wrong pixel in the middle of a stripe: flip the top bit
    y = 120
    x = 100 + int(np.argmax(_far_from_edges(paper_view["u"], PAPER, "x", 3.0)[y, 100:]))
    p, i = PAPER.index("x6"), PAPER.index("x6i")
    frames[p, y, x], frames[i, y, x] = frames[i, y, x], frames[p, y, x]
    d = decode(frames, pset)
    r = d["reason"]
    assert np.mean(r[102:128, 22:58] == reasons.INDIRECT) >= 0.99
    assert np.mean(r[142:168, 22:58] == reasons.LOW_CONTRAST) >= 0.99
    assert np.all(r[202:213, 22:38] == reasons.OUT_OF_RANGE)
    assert r[y, x] == reasons.INCONSISTENT
    assert np.all(r[y - 1:y + 2, x - 2:x] == reasons.VALID)


@pytest.mark.parametrize("inverses", [True, False])
def test_the_noise_quoted_is_that_of_the_lit_pixels(inverses):
    """Shot noise (sigma^2 = 0.5 + 0.04 level) on a view two thirds in shadow: the noise is
    quoted at the lit pixels' median level, whichever pixels the estimator sampled."""
    pset = make_pattern_set(inverses=inverses)
    view = render_views(pset, H, W, noise_dn=0.0, shadow_box=(0, H, 0, 200), seed=3)
    rng = np.random.default_rng(5)
    f = view["frames"].astype(np.float64)
    f = np.clip(np.rint(f + rng.standard_normal(f.shape) * np.sqrt(0.5 + 0.04 * f)), 0, 255)
    q = decode(f.astype(np.uint8), pset)["quality"]
    lit = view["lit"]
    level = np.median((f[0] + f[1])[lit] / 2)            # white and black come first
    assert q["noise_level_dn"] == pytest.approx(level, rel=0.05)
    assert q["noise_dn"] == pytest.approx(np.sqrt(0.5 + 0.04 * level), rel=0.1)


def test_no_inverses_is_flagged_lower_quality():
    pset = make_pattern_set(inverses=False)
    view = _view(pset)
    d = decode(view["frames"], pset)
    assert d["quality"]["x"]["mode"] == MODE_THRESHOLD == d["quality"]["y"]["mode"]
    assert any("inverse" in n for n in d["quality"]["notes"])
    # without inverses the response cannot be checked: said, as the frames are decoded as they are
    from slscan.decode import UNCHECKED_RESPONSE_NOTE
    assert UNCHECKED_RESPONSE_NOTE in d["quality"]["notes"] and d["quality"]["response"]["gamma"] is None
    sc = _scores(view, d, pset)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.15, sc


def test_no_row_code():
    pset = make_pattern_set(bits_y=0, sequence=paper_sequence(7, 0))
    view = _view(pset)
    d = decode(view["frames"], pset)
    assert np.all(d["row_index"] == -1) and np.all(np.isnan(d["row_coord"]))
    assert d["quality"]["y"]["mode"] == MODE_NONE
    assert any("no row code" in n for n in d["quality"]["notes"])
    assert set(np.unique(d["row_reason"])) <= {reasons.VALID, reasons.SHADOW, reasons.SATURATED}
    seen = view["lit"] & ~view["saturated"]
    far = seen & _far_from_edges(view["u"], pset, "x")
    assert np.mean(d["col_index"][far] == stripe_index(np.floor(view["u"][far]), pset.stripe_px_x)) >= 0.995


@pytest.mark.parametrize("drop", [("black",), ("white", "black")])
def test_missing_white_or_black_frames(drop):
    pset = make_pattern_set(sequence=[n for n in paper_sequence() if n not in drop])
    view = _view(pset)
    d = decode(view["frames"], pset)
    notes = " ".join(d["quality"]["notes"])
    assert all(f"no {name} frame" in notes for name in drop)
    sc = _scores(view, d, pset)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.1, sc
    y0, y1, x0, x1 = SHADOW
    assert np.mean(d["reason"][y0 + 2:y1 - 2, x0 + 2:x1 - 2] == reasons.SHADOW) >= 0.99


def test_opencv_pattern_set():
    """11 + 10 bits, 1 px stripes, white and black last; ~3 camera px per projector px."""
    view = _view(OPENCV, u_range=(500, 600), v_range=(300, 380))
    d = decode(view["frames"], OPENCV)
    sc = _scores(view, d, OPENCV)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.05, sc
    assert d["quality"]["x"]["stripes"] == 1280


def test_sharp_stripes_are_placed_from_the_mixed_pixel():
    """A focused projector: stripes sharper than a pixel. Only the pixel a boundary cuts is
    mixed; the blurred-step fit on atanh, which needs both pixels on the slope, put such
    boundaries ~0.2 projector px off here (RMS 0.22 / 0.13), worse than the plain linear
    crossing (0.14 / 0.09); placed from the mixed pixel: 0.05 / 0.05. Blurred views must not
    move (the paper view's 0.8 px blur, above)."""
    view = render_views(PAPER, H, W, blur_px=0.0, noise_dn=1.5, seed=2)
    sc = _scores(view, decode(view["frames"], PAPER), PAPER)
    plain = _scores(view, decode(view["frames"], PAPER, linearize_edges=False), PAPER)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.07, sc
        assert sc[ax]["rms"] <= 0.75 * plain[ax]["rms"], (sc, plain)


def test_a_sharp_step_is_located_exactly_from_its_area_coverage():
    """A line area-sampled through sharp stripes: the mixed pixel's signal is linear in
    where the boundary cuts it, so the crossings, and the coordinates between them, are
    exact; without the noise to tell a plateau (the atanh fit only) they are not."""
    n_stripes, period, slope, u0 = 16, 6.0, 0.7, 3.3
    edges = np.arange(n_stripes + 1) * period
    trans = transition_bits(n_stripes)
    x = np.arange(120, dtype=np.float64)
    u = u0 + slope * x
    s = np.floor(u / period).astype(np.int16)[None, :]
    sub = (np.arange(2000) + 0.5) / 2000 - 0.5          # area samples across a pixel

    def signal(li, pi, bit):
        m = np.floor((u0 + slope * (pi[:, None] + sub[None, :])) / period).astype(np.int64)
        value = (gray_encode(m) >> np.asarray(bit)[:, None]) & 1
        return (2.0 * value - 1.0).mean(axis=1).astype(np.float32)

    def noise(li, pi):
        return np.full(pi.shape, 0.01, np.float32)

    got, _ = line_coords(s, edges, trans, signal, signal_noise=noise)
    atanh, _ = line_coords(s, edges, trans, signal)
    ok = np.isfinite(got[0])
    assert ok.sum() >= 100
    assert np.abs(got[0, ok] - u[ok]).max() < 2e-3
    assert np.abs(atanh[0, ok] - u[ok]).max() > 0.05


def test_dim_light_keeps_its_coordinates():
    """At ~30 DN of modulation the noise alone moves W - B between neighbours by a third:
    the amplitude-step test must not take that for edges (it took ~45 % of the coordinates)."""
    view = render_views(PAPER, H, W, gain=30.0, ambient=30.0, noise_dn=2.0, seed=1)
    d = decode(view["frames"], PAPER)
    sc = _scores(view, d, PAPER)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.99 and sc[ax]["coord_fraction"] >= 0.9, sc
        assert sc[ax]["rms"] <= 0.3, sc       # 0.24 and 0.18 projector px at this noise


def test_stripes_narrower_than_a_projector_pixel_are_noted():
    from slscan.decode import _Plan
    notes = " ".join(_Plan(make_pattern_set(854, 480, 10, 10)).notes)
    assert "x: stripes of 0.834 projector px are narrower than a projector pixel" in notes
    assert "y: stripes of 0.469" in notes
    assert "narrower" not in " ".join(_Plan(OPENCV).notes)      # 1 px stripes: fine
    assert _Plan(PAPER).notes == []


def test_the_stage_says_each_decoding_note_once():
    from slscan.steps.decode import decode_notes
    q = {"quality": {"notes": ["no row code: ...", "no white frame: ..."]}}
    summaries = [{"pose": "p0", "left": q, "right": q},
                 {"pose": "p1", "left": {"quality": {"notes": ["no white frame: ...", "x: ..."]}},
                  "right": {"failed": True, "quality": None}}]
    assert decode_notes(summaries) == ["no row code: ...", "no white frame: ...", "x: ..."]


def test_the_stage_says_the_worst_locking_of_the_archive_once():
    """The pose, camera and code whose boundaries lock the most, over LOCKED_PX; None (no
    line) where all are below, where a camera failed or too few boundaries gave no figure."""
    from slscan.steps.decode import LOCKED_PX, UNMIXED_SHARE, locking_note, worst_locking

    def cam(x, y, unmixed=1.0):
        return {"quality": {ax: {"boundary_locking_px": q, "unmixed_boundary_share": unmixed}
                            for ax, q in (("x", x), ("y", y))}}
    # locked by the geometry (a few phases), not the pixels: every boundary has a mixed pixel
    calm = [{"pose": "p0", "left": cam(0.01, None), "right": {"failed": True, "quality": None}},
            {"pose": "p3", "left": cam(0.3, 0.3, UNMIXED_SHARE), "right": cam(0.3, 0.3, 0.0)}]
    assert worst_locking(calm) is None and locking_note(calm) is None
    summaries = calm + [{"pose": "p1", "left": cam(0.02, 0.27), "right": cam(0.12, 0.05)},
                        {"pose": "p2", "left": cam(LOCKED_PX, 0.01), "right": cam(0.2, 0.0)}]
    assert worst_locking(summaries) == {"px": 0.27, "pose": "p1", "camera": "left", "code": "row",
                                        "n_poses": 2}
    assert "pose p1, left camera, row code: 0.27 px" in locking_note(summaries)
    assert worst_locking(summaries, codes=("column",)) == {
        "px": 0.2, "pose": "p2", "camera": "right", "code": "column", "n_poses": 2}
    assert worst_locking(summaries[3:], codes=("row",)) is None       # p2: only its column code
    assert "2 of 4 poses" in locking_note(summaries)


def test_a_row_code_that_did_not_decode_is_said(paper_view, paper_decoded):
    """The row frames all at mid-grey (not seen as the pattern list says): the column code
    decodes as before and the row code nowhere; the archive's line names the worst pose and
    camera. A pose that decodes as usual, and a set without a row code, say nothing."""
    from slscan.steps.decode import ROW_CODE_LOST_SHARE, row_code_counts, row_code_note
    frames = paper_view["frames"].copy()
    mid = ((frames[PAPER.index("white")].astype(np.uint16) + frames[PAPER.index("black")]) // 2)
    for i, name in enumerate(PAPER.sequence):
        if name.startswith("y"):
            frames[i] = mid.astype(frames.dtype)
    spoiled = decode(frames, PAPER)
    assert np.array_equal(spoiled["col_index"], paper_decoded["col_index"])
    good, bad = row_code_counts(paper_decoded), row_code_counts(spoiled)
    assert good["decoded"] == bad["decoded"] > 0.5 * frames[0].size, (good, bad)
    assert good["without"] < 0.01 * good["decoded"] and bad["without"] == bad["decoded"], (good, bad)
    summaries = [{"pose": "p0", "left": {"row_code": good}, "right": {"row_code": good}},
                 {"pose": "p1", "left": {"row_code": good}, "right": {"row_code": bad}},
                 {"pose": "p2", "left": {"failed": True}, "right": {"row_code": {"decoded": 0, "without": 0}}}]
    assert row_code_note(summaries).startswith(
        "the row code is missing on 100 % of the decoded pixels of pose p1 (right camera; 1 of 3 "
        f"poses above {100 * ROW_CODE_LOST_SHARE:.0f} %)")
    assert row_code_note(summaries[:1]) is None
    assert row_code_note([{"pose": "p0", "left": {}, "right": {}}]) is None    # no row code


def test_uint16_frames_match_uint8():
    view = _view(PAPER, dtype=np.uint16)
    d = decode(view["frames"], PAPER)
    assert d["white"].dtype == np.uint16
    assert d["quality"]["saturation_dn"] == 4095
    y0, y1, x0, x1 = BRIGHT
    assert np.mean(d["reason"][y0:y1, x0:x1] == reasons.VALID) >= 0.99   # see above
    sc = _scores(view, d, PAPER)
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995 and sc[ax]["rms"] <= 0.1, sc


def test_saturated_only_where_a_bit_is_undecidable(paper_view):
    """Both pattern and inverse of a bit clipped: undecidable, SATURATED; without inverses
    a clipped white moves the mid-level reference: SATURATED too."""
    frames = paper_view["frames"].copy()
    y0, y1, x0, x1 = 100, 130, 40, 80
    for name in ("x3", "x3i"):
        frames[PAPER.index(name), y0:y1, x0:x1] = 255
    d = decode(frames, PAPER)
    assert np.all(d["reason"][y0:y1, x0:x1] == reasons.SATURATED)
    assert np.all(d["col_index"][y0:y1, x0:x1] == -1)
    assert np.mean(d["row_reason"][y0:y1, x0:x1] == reasons.VALID) >= 0.95   # rows: fine
    pset = make_pattern_set(inverses=False)
    view = _view(pset)
    d = decode(view["frames"], pset)
    y0, y1, x0, x1 = BRIGHT
    assert np.all(d["reason"][y0:y1, x0:x1] == reasons.SATURATED)


@pytest.mark.parametrize("albedo, share", [(1.7, 0.95), (2.0, 0.35)])
def test_clipped_crossings_are_located_from_the_unclipped_neighbour(albedo, share):
    """A highlight clips the white and the lit one of pattern / inverse beside a boundary.
    The clipped value is P + I of the unclipped pixel next to it, less the other: the
    crossings are located as on an unclipped surface (before, albedo 1.7 gave 22 % of the
    patch a column coordinate, 2.0 none)."""
    box = (60, 180, 60, 260)
    view = render_views(PAPER, H, W, noise_dn=1.5, bright_box=box, bright_albedo=albedo)
    d = decode(view["frames"], PAPER)
    y0, y1, x0, x1 = box
    inner = (slice(y0 + 2, y1 - 2), slice(x0 + 2, x1 - 2))
    assert (view["frames"][PAPER.index("white")][inner] == 255).all()
    for name, true in (("col_coord", view["u"]), ("row_coord", view["v"])):
        coord = d[name][inner]
        got = np.isfinite(coord)
        err = np.abs(coord - true[inner])[got]
        assert got.mean() >= share, (name, got.mean())
        assert np.sqrt(np.mean(err ** 2)) <= 0.05 and np.percentile(err, 99) <= 0.12, name


def test_a_clipped_value_is_rebuilt_only_where_the_neighbours_light_agrees():
    """The lit pattern P clips at pixel 1 (inverse I = 100, black 20). Unclipped neighbours
    with P + I = 400 rebuild P = 300, at or above the clipping level: the signal follows.
    Neighbours with P + I = 230 would rebuild P = 130, below the level P was seen at: the
    light changes there, no signal. Nor where both clip or no neighbour is unclipped."""
    from types import SimpleNamespace
    from slscan.decode import NoiseModel, _clipped_signal

    def signal(p_row, i_row, at=1):
        frames = np.array([[p_row], [i_row]], np.uint8)          # (2 frames, 1 row, 5 px)
        ctx = SimpleNamespace(frames=frames, sat=255.0, p={"n_sigma": 3.0},
                              model=NoiseModel(1.0, 0.0, 0.0))
        one = np.array([at])
        return _clipped_signal(ctx, "x", np.zeros(1, np.intp), one, np.zeros(1, np.intp),
                               np.ones(1, np.intp), frames[0, 0, one].astype(np.float32),
                               frames[1, 0, one].astype(np.float32), np.float32([20.0]))[0]

    assert signal([200, 255, 200, 0, 0], [200, 100, 200, 0, 0]) == pytest.approx(200 / 360, abs=1e-6)
    assert signal([255, 255, 200, 0, 0], [255, 100, 200, 0, 0]) == pytest.approx(200 / 360, abs=1e-6)
    assert np.isnan(signal([120, 255, 120, 0, 0], [110, 100, 110, 0, 0]))
    assert np.isnan(signal([200, 255, 200, 0, 0], [200, 255, 200, 0, 0]))      # both clipped
    assert np.isnan(signal([255, 255, 255, 0, 0], [100, 100, 100, 0, 0]))      # no unclipped neighbour
    # at the border: the one neighbour inside
    assert signal([255, 200, 0, 0, 0], [100, 200, 0, 0, 0], at=0) == pytest.approx(200 / 360, abs=1e-6)


def test_bands_and_threads_do_not_change_the_result(paper_view, paper_decoded):
    d = decode(paper_view["frames"], PAPER, band_rows=37, threads=1)
    for k in ("col_index", "row_index", "reason", "row_reason", "white", "contrast"):
        assert np.array_equal(d[k], paper_decoded[k]), k
    for k in ("col_coord", "row_coord"):
        assert np.array_equal(d[k], paper_decoded[k], equal_nan=True), k


# extrapolation limited by a fixed distance only (the defaults bound it by the stripes' width)
NEAR_ONLY = {"max_extrapolation_px": 2.0, "max_extrapolation_reach": None,
             "max_extrapolation_curvature": 0.1, "min_extrapolation_stripe_px": 0.0}


def test_limited_extrapolation_covers_more_within_the_stripe(paper_view):
    plain = decode(paper_view["frames"], PAPER, extrapolate=False)
    ext = decode(paper_view["frames"], PAPER, extrapolate=True, **NEAR_ONLY)
    n_with = np.isfinite(ext["col_coord"]).sum()
    n_without = np.isfinite(plain["col_coord"]).sum()
    assert n_with > n_without
    assert plain["quality"]["x"]["extrapolated_fraction_of_valid"] == 0
    assert ext["quality"]["x"]["extrapolated_fraction_of_valid"] > 0
    # the extra pixels border shadow and saturation, within 2 camera px of a located
    # boundary: worse than the interpolated ones, but far within the stripe
    extra = np.isfinite(ext["col_coord"]) & np.isnan(plain["col_coord"])
    err = np.abs(ext["col_coord"] - paper_view["u"])[extra & paper_view["lit"]]
    assert np.sqrt(np.mean(err ** 2)) < 0.25
    # and never farther than max_extrapolation_px (2) from the boundary, which lies
    # between two pixels: another stripe at most 3 px along the row
    s = ext["col_index"].astype(np.int32)
    near = np.zeros(s.shape, bool)
    for k in (1, 2, 3):
        step = (s[:, k:] != s[:, :-k]) & (np.minimum(s[:, k:], s[:, :-k]) >= 0)
        near[:, :-k] |= step
        near[:, k:] |= step
    assert near[extra].all(), (~near[extra]).sum()
    tight = decode(paper_view["frames"], PAPER, extrapolate=True, **{**NEAR_ONLY, "max_extrapolation_px": 1.0})
    assert np.isfinite(tight["col_coord"]).sum() < n_with


def test_default_extrapolation_where_stripes_are_wide(paper_view, paper_decoded):
    # magnified (~27 camera px per stripe): stripes cut by the shadow box and the image
    # borders get a coordinate over their run, about as accurate as the interpolated ones
    view = _view(PAPER, u_range=(300, 380), v_range=(200, 260))
    plain = decode(view["frames"], PAPER, extrapolate=False)
    ext = decode(view["frames"], PAPER)                  # the default: extrapolate
    for name, key, ax in (("col", "u", "x"), ("row", "v", "y")):
        c = ext[name + "_coord"]
        extra = np.isfinite(c) & np.isnan(plain[name + "_coord"])
        assert extra.sum() > 0.05 * (ext["reason"] == 0).sum(), name
        assert ext["quality"][ax]["extrapolated_fraction_of_valid"] > 0.05
        err = np.abs(c - view[key])[extra & view["lit"]]
        assert np.sqrt(np.mean(err ** 2)) < 0.03 and err.max() < 0.15, name
        # where both exist, the extrapolation changes nothing
        both = np.isfinite(plain[name + "_coord"])
        assert np.array_equal(c[both], plain[name + "_coord"][both])
    # bands do not change it (lines are independent)
    banded = decode(view["frames"], PAPER, band_rows=37, threads=1)
    for k in ("col_coord", "row_coord"):
        assert np.array_equal(banded[k], ext[k], equal_nan=True), k
    # minified (~2.8 camera px per stripe): under min_extrapolation_stripe_px (3), almost
    # nothing is extrapolated: so narrow a cut stripe lies within the blur of what cuts it
    assert paper_decoded["quality"]["x"]["extrapolated_fraction_of_valid"] < 0.005


def _line_through(u, edges):
    """One line seeing projector column ``u`` (increasing) through stripes with boundaries
    ``edges``: (s, transition bits, signal). Each Gray bit's signal is linear in u within 2
    projector px of the boundaries where it changes, so that the crossings (without
    ``linearize``) are exact where u is linear."""
    trans = transition_bits(edges.size - 1)

    def stripe(x):
        return np.searchsorted(edges, x, side="right") - 1

    def signal(li, pi, bit):
        m = stripe(u[pi]).astype(np.int64)
        value = (gray_encode(m) >> bit) & 1
        # the boundary of the pixel's own stripe where ``bit`` changes: its lower or upper
        k = np.where(trans[np.clip(m - 1, 0, trans.size - 1)] == bit, m, m + 1)
        return ((2 * value - 1) * np.minimum(np.abs(u[pi] - edges[k]) / 2.0, 1.0)).astype(np.float32)
    return stripe(u).astype(np.int16)[None, :], trans, signal


def _cut_line(cut_at: int, slope: float = 0.7, u0: float = 10.3, n: int = 60, period: float = 6.0,
              u=None):
    """:func:`_line_through` ``u = u0 + slope x`` (projector px; or the given ``u``) with
    stripes ``period`` projector px wide, cut (s = -1: a shadow) from ``cut_at`` on."""
    edges = np.arange(17) * period
    if u is None:
        u = u0 + slope * np.arange(n, dtype=np.float64)
    s, trans, signal = _line_through(u, edges)
    s[0, cut_at:] = -1
    return s, edges, trans, signal, u


def test_extrapolation_reach_is_a_share_of_the_measured_stripe_width():
    slope, u0 = 0.7, 10.3
    s, edges, trans, signal, u = _cut_line(cut_at=41, slope=slope, u0=u0)
    plain, _ = line_coords(s, edges, trans, signal, linearize=False)
    cut = int(s[0, 40])                              # the stripe the shadow cuts
    in_cut = s[0] == cut
    assert np.isnan(plain[0, in_cut]).all()          # one boundary: no coordinate
    width = 6.0 / slope                              # every whole stripe's width (camera px)
    x0 = (edges[cut] - u0) / slope                   # the located crossing, camera px
    x = np.arange(u.size)
    for reach in (0.3, 0.6, 1.0):
        got, counts = line_coords(s, edges, trans, signal, linearize=False, extrapolate=True,
                                  max_extrapolation_px=None, max_extrapolation_reach=reach,
                                  min_extrapolation_stripe_px=3.0)
        has = np.isfinite(got[0]) & in_cut
        # u is linear: the parabola is that line, to float32 rounding
        np.testing.assert_allclose(got[0, has], u[has], atol=2e-4)
        # every pixel of the cut stripe within ``reach`` widths of the crossing, none beyond
        assert np.array_equal(has, in_cut & (x - x0 <= reach * width + 1e-6)), reach
        # (the stripe at the line's start, cut by the image border, gets some too)
        assert counts["extrapolated"] == (np.isfinite(got) & np.isnan(plain)).sum() > has.sum()
    # the cap in camera px still holds; and stripes narrower than the minimum give nothing
    capped, _ = line_coords(s, edges, trans, signal, linearize=False, extrapolate=True,
                            max_extrapolation_px=2.0, max_extrapolation_reach=1.0)
    assert 0 < (x[np.isfinite(capped[0]) & in_cut] - x0).max() <= 2.0
    narrow, counts = line_coords(s, edges, trans, signal, linearize=False, extrapolate=True,
                                 max_extrapolation_px=None, max_extrapolation_reach=1.0,
                                 min_extrapolation_stripe_px=width + 0.5)
    assert counts["extrapolated"] == 0
    assert np.array_equal(np.isnan(narrow), np.isnan(plain))


def _bent_line(**kw):
    x = np.arange(80, dtype=np.float64)
    return _cut_line(cut_at=80, n=80, u=7.2 + 0.55 * x + 0.006 * x ** 2, **kw)


def test_the_coordinate_follows_the_bend_between_two_crossings():
    # u quadratic in x (a curved surface): the stripes' parabola is u itself; the straight
    # line between two crossings misses it by up to c w**2 / 4 in the stripe's middle
    s, edges, trans, signal, u = _bent_line()
    straight, _ = line_coords(s, edges, trans, signal, linearize=False)
    bent, counts = line_coords(s, edges, trans, signal, linearize=False, max_bend=1.0)
    has = np.isfinite(straight[0])
    assert np.array_equal(np.isfinite(bent[0]), has) and has.sum() > 50
    err_straight = np.abs(straight[0, has] - u[has]).max()
    err_bent = np.abs(bent[0, has] - u[has]).max()
    assert err_straight > 0.05 and err_bent < 0.005, (err_straight, err_bent)
    # 0 keeps straight lines
    again, _ = line_coords(s, edges, trans, signal, linearize=False, max_bend=0.0)
    assert np.array_equal(again, straight, equal_nan=True)


def test_a_kink_keeps_the_straight_lines_beside_it():
    # two planes meeting at x = 30: only the stripe across the kink may bend; its
    # neighbours' parabolas disagree (one bends, one does not), so they stay straight
    x = np.arange(70, dtype=np.float64)
    u = np.where(x < 30.0, 8.1 + 0.6 * x, 8.1 + 0.6 * 30.0 + 1.1 * (x - 30.0))
    s, edges, trans, signal, u = _cut_line(cut_at=70, n=70, u=u)
    straight, _ = line_coords(s, edges, trans, signal, linearize=False)
    bent, _ = line_coords(s, edges, trans, signal, linearize=False, max_bend=1.0)
    kinked = s[0] == s[0, 30]
    plain = np.isfinite(straight[0]) & ~kinked
    np.testing.assert_allclose(bent[0, plain], u[plain], atol=2e-4)
    np.testing.assert_allclose(straight[0, plain], u[plain], atol=2e-4)
    k = np.isfinite(straight[0]) & kinked
    assert np.abs(bent[0, k] - u[k]).max() <= np.abs(straight[0, k] - u[k]).max() + 1e-6


def test_a_bend_within_the_crossings_noise_is_not_followed():
    s, edges, trans, signal, u = _bent_line()
    straight, _ = line_coords(s, edges, trans, signal, linearize=False)

    def noise(sigma):
        return lambda li, pi: np.full(li.shape, sigma, np.float32)
    # the signal steps by ~0.3-0.7 a pixel at a crossing: sigma 0.3 is about half a camera
    # px of crossing noise, whose bend would be more than this one (~0.08 projector px); 1e-4
    # is none
    noisy, _ = line_coords(s, edges, trans, signal, linearize=False, max_bend=1.0,
                           signal_noise=noise(0.3))
    clean, _ = line_coords(s, edges, trans, signal, linearize=False, max_bend=1.0,
                           signal_noise=noise(1e-4))
    assert np.array_equal(noisy, straight, equal_nan=True)
    has = np.isfinite(clean[0])
    assert np.abs(clean[0, has] - u[has]).max() < 0.005


@pytest.mark.parametrize("max_bend", [0.05, 1.0, 10.0])
def test_bent_coordinates_stay_monotonic_within_their_stripes(max_bend):
    # u bent smoothly (its slope grows 13-fold) and u with runs of slopes from 0.05 to 3
    # projector px a pixel (surfaces at every angle: the parabolas through such crossings,
    # unchecked, leave the stripe in a third of these lines), under every bend cap: the bend
    # never leaves a pixel's own stripe, never reverses u along the line and never takes a
    # coordinate away
    x = np.arange(60, dtype=np.float64)
    rng = np.random.default_rng(3)
    lines = [(True, 7.5 + 0.2 * x + 0.02 * x ** 2)]
    while len(lines) < 12:
        slopes = np.repeat(np.exp(rng.uniform(np.log(0.05), np.log(3.0), 12)), 5)
        u = 7.5 + np.concatenate([[0.0], np.cumsum(slopes[:-1])])
        if u[-1] < 95.0:                          # within the line's 16 stripes
            lines.append((False, u))
    for hard, u in lines:
        s, edges, trans, signal, u = _cut_line(cut_at=60, n=60, u=u)
        straight, _ = line_coords(s, edges, trans, signal, linearize=False)
        bent, _ = line_coords(s, edges, trans, signal, linearize=False, max_bend=max_bend)
        has = np.isfinite(bent[0])
        assert np.array_equal(has, np.isfinite(straight[0])) and has.sum() > 20
        assert not hard or not np.array_equal(bent, straight, equal_nan=True)
        st = s[0, has]
        assert (bent[0, has] >= edges[st] - 1e-3).all()
        assert (bent[0, has] <= edges[st + 1] + 1e-3).all()
        assert (np.diff(bent[0, has]) >= -1e-3).all()


def test_extrapolation_stays_within_the_stripes_run():
    # the cut stripe has one invalid pixel within reach of its crossing: the pixels beyond
    # it may be another surface's (the same stripe index, but not the same run): none
    s, edges, trans, signal, u = _cut_line(cut_at=41)
    cut = int(s[0, 40])
    run = np.flatnonzero(s[0] == cut)
    gap = run[len(run) // 2]
    s[0, gap] = -1
    got, _ = line_coords(s, edges, trans, signal, linearize=False, extrapolate=True,
                         max_extrapolation_px=None, max_extrapolation_reach=2.0)
    before, beyond = run[run < gap], run[run > gap]
    np.testing.assert_allclose(got[0, before], u[before], atol=2e-4)
    assert np.isnan(got[0, beyond]).all()


def test_a_stripe_that_hides_a_depth_edge_gets_no_coordinate(monkeypatch):
    # a step down in depth inside one stripe: u jumps by 4 of its 6 projector px, so the
    # camera sees the stripe on 4 px instead of 12, its first crossing on the near surface
    # and its second on the far one; the line between them belongs to neither
    x = np.arange(80, dtype=np.float64)
    u = 4.0 + 0.5 * x + np.where(x >= 41, 4.0, 0.0)
    s, edges, trans, signal, u = _cut_line(cut_at=80, n=80, u=u)
    got, _ = line_coords(s, edges, trans, signal, linearize=False)
    import slscan._decode_edges as edges_module
    monkeypatch.setattr(edges_module, "_spans_a_depth_edge", lambda seg_ok, *a: np.zeros(seg_ok.size, bool))
    chord, _ = line_coords(s, edges, trans, signal, linearize=False)
    hidden = s[0] == s[0, 41]
    assert 2 <= hidden.sum() <= 5
    assert np.abs(chord[0, hidden] - u[hidden]).max() > 1.0     # the line between surfaces
    assert np.isnan(got[0, hidden]).all()
    rest = np.isfinite(chord[0]) & ~hidden
    np.testing.assert_array_equal(got[0, rest], chord[0, rest])
    np.testing.assert_allclose(got[0, rest], u[rest], atol=2e-4)


def test_a_step_that_hides_a_seventh_of_a_wide_stripe_is_found(monkeypatch):
    # stripes 6 projector px wide seen over 24 camera px; a step inside one hides 0.9 of its
    # projector px (3.6 camera px): its run is 0.85 of its neighbours', and the line through
    # it misses by up to half the step
    x = np.arange(160, dtype=np.float64)
    u = 3.0 + 0.25 * x + np.where(x >= 70, 0.9, 0.0)
    edges = np.arange(0, 61, 6.0)
    s, trans, signal = _line_through(u, edges)
    got, _ = line_coords(s, edges, trans, signal, linearize=False)
    import slscan._decode_edges as edges_module
    monkeypatch.setattr(edges_module, "_spans_a_depth_edge", lambda seg_ok, *a: np.zeros(seg_ok.size, bool))
    chord, _ = line_coords(s, edges, trans, signal, linearize=False)
    hidden = s[0] == s[0, 70]
    assert np.abs(chord[0, hidden] - u[hidden]).max() > 0.4
    assert np.isnan(got[0, hidden]).all()
    rest = np.isfinite(chord[0]) & ~hidden
    np.testing.assert_array_equal(got[0, rest], chord[0, rest])


def test_stripes_of_unequal_projector_widths_are_not_taken_for_steps():
    # a projector draws stripes a whole number of its pixels wide: 6.67 px stripes are 6 or
    # 7 px, so neighbours' camera widths alternate by a seventh on a plane; none is cut
    x = np.arange(200, dtype=np.float64)
    u = 2.0 + 0.4 * x
    edges = np.floor(np.arange(14) * 20.0 / 3.0)
    s, trans, signal = _line_through(u, edges)
    got, _ = line_coords(s, edges, trans, signal, linearize=False)
    inner = (s[0] > 0) & (s[0] < s[0].max())          # stripes with both boundaries
    assert np.isfinite(got[0, inner]).all()
    np.testing.assert_allclose(got[0, inner], u[inner], atol=1e-3)


def test_a_stripe_broken_by_a_mixed_pixel_gets_no_coordinate(monkeypatch):
    # a narrow side face (a ledge seen at a grazing angle) inside one stripe, its two edges
    # mixed pixels (no index): the stripe's run holds three faces, which no line follows
    x = np.arange(80, dtype=np.float64)
    slope = np.where((x >= 36) & (x < 46), 0.15, 0.6)
    u = 4.0 + np.concatenate([[0.0], np.cumsum(slope[:-1])])
    s, edges, trans, signal, u = _cut_line(cut_at=80, n=80, u=u)
    run = s[0] == s[0, 40]
    s[0, [36, 45]] = -1
    got, _ = line_coords(s, edges, trans, signal, linearize=False)
    import slscan._decode_edges as edges_module
    monkeypatch.setattr(edges_module, "_broken_runs", lambda s, li, pi, seg_ok, nxt: np.zeros(seg_ok.size, bool))
    chord, _ = line_coords(s, edges, trans, signal, linearize=False)
    pieces = run & (s[0] >= 0)
    assert np.abs(chord[0, pieces] - u[pieces]).max() > 0.5
    assert np.isnan(got[0, run]).all()
    rest = np.isfinite(chord[0]) & ~run
    np.testing.assert_array_equal(got[0, rest], chord[0, rest])


def _without_growth_check(monkeypatch):
    import slscan._decode_edges as edges_module
    monkeypatch.setattr(edges_module, "_bend_grows", lambda xx, *rest: np.zeros(xx.size, bool))


def test_a_bend_within_the_crossings_noise_never_cuts_an_extrapolation(monkeypatch):
    # u's bend grows by the same factor every stripe (exp): without the crossings' noise the
    # grown bend cuts the far end of the extrapolation; with crossing noise larger than that
    # growth, the extrapolation is the one without the check, pixel for pixel
    x = np.arange(90, dtype=np.float64)
    s, edges, trans, signal, u = _cut_line(cut_at=74, n=90, u=3.0 + 0.5 * x + 0.2 * np.exp((x - 60) / 8))
    kw = dict(linearize=False, extrapolate=True, max_extrapolation_px=None,
              max_extrapolation_reach=1.0, min_extrapolation_stripe_px=3.0)

    def noise(sigma):
        return lambda li, pi: np.full(li.shape, sigma, np.float32)
    checked, _ = line_coords(s, edges, trans, signal, **kw)
    noisy, _ = line_coords(s, edges, trans, signal, signal_noise=noise(0.2), **kw)
    _without_growth_check(monkeypatch)
    plain, _ = line_coords(s, edges, trans, signal, **kw)
    plain_noisy, _ = line_coords(s, edges, trans, signal, signal_noise=noise(0.2), **kw)
    cut = s[0] == s[0, 73]
    lost = np.isfinite(plain[0]) & np.isnan(checked[0])
    assert lost.any() and (lost <= cut).all()                 # only in the cut stripe ...
    first = np.flatnonzero(cut)[0]
    assert np.isfinite(checked[0, first])                     # ... never at its crossing
    np.testing.assert_array_equal(checked[0, ~lost], plain[0, ~lost])
    np.testing.assert_array_equal(noisy, plain_noisy)


def test_a_kink_beyond_the_cut_stripe_keeps_its_extrapolation(monkeypatch):
    # a plane, then from x = 55 on a curved surface. The stripe cut by the line's start has
    # the plane's small bend next to it and the kink's larger one further on: a bend that
    # shrinks towards the cut is no silhouette, and its extrapolation stays as it was
    x = np.arange(90, dtype=np.float64)
    u = np.where(x < 55, 6 + 0.3 * x, 6 + 0.3 * 55 + 0.5 * (x - 55) + 0.002 * (x - 55) ** 2)
    s, edges, trans, signal, u = _cut_line(cut_at=90, n=90, u=u)
    kw = dict(linearize=False, extrapolate=True, max_extrapolation_px=None,
              max_extrapolation_reach=1.0, min_extrapolation_stripe_px=3.0)
    checked, _ = line_coords(s, edges, trans, signal, **kw)
    _without_growth_check(monkeypatch)
    plain, _ = line_coords(s, edges, trans, signal, **kw)
    start = s[0] == s[0, 0]
    assert np.isfinite(checked[0, start]).sum() >= 3
    np.testing.assert_array_equal(checked[0, start], plain[0, start])


@pytest.fixture(scope="module")
def wide_stripe_scenes(tmp_path_factory):
    """A curved part and a faceted one at 640 x 480 with 5-bit codes (~20 camera px a stripe:
    a paper-size camera with 7 bits): frames and true projector columns of pose 0, left."""
    import cv2
    import zarr
    from slscan.rig import load_rig, pattern_set
    from slscan.sim import simulate
    root = tmp_path_factory.mktemp("wide")
    scenes = {}
    for part in ("vessel", "bracket"):
        archive = simulate(root / part, {"width": 640, "height": 480, "poses": 1, "board_views": 0,
                                         "seed": 5, "workpiece": part, "bits": [5, 5]})
        truth = zarr.open_group(str(archive.with_name(archive.name + ".truth") / "truth.zarr"), mode="r")
        files = sorted((archive / "poses" / "pose00" / "left").glob("*.png"))
        scenes[part] = {"frames": np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]),
                        "pset": pattern_set(load_rig(archive / "rig.yaml")),
                        "u": np.asarray(truth["left/proj_u"][0], np.float64),
                        "seen": (np.asarray(truth["left/lit"][0], bool)
                                 & np.asarray(truth["left/visible"][0], bool))}
    return scenes


def test_extrapolation_stops_where_the_bend_grows_towards_a_silhouette(wide_stripe_scenes, monkeypatch):
    # towards the vessel's silhouette the surface turns away and u bends ever faster: the
    # parabola through the last crossings misses the cut stripe's far end by up to a few
    # projector px. Those pixels lose their coordinate; the faceted bracket hardly any.
    got = {}
    for check in (True, False):
        if not check:
            _without_growth_check(monkeypatch)
        for part, sc in wide_stripe_scenes.items():
            got[part, check] = decode(sc["frames"], sc["pset"])["col_coord"]
    vessel = wide_stripe_scenes["vessel"]
    err = {k: np.abs(got["vessel", k] - vessel["u"]) for k in (True, False)}
    has = {k: vessel["seen"] & np.isfinite(got["vessel", k]) for k in (True, False)}
    lost = has[False] & ~has[True]
    assert (has[True] <= has[False]).all()
    assert 0.005 * has[False].sum() < lost.sum() < 0.03 * has[False].sum()
    assert np.median(err[False][lost]) > 0.3          # max_extrapolation_curvature: they were off

    def rms(k):
        return np.sqrt(np.mean(np.minimum(err[k][has[k]], 3.0) ** 2))
    assert rms(True) < 0.85 * rms(False)
    assert np.percentile(err[True][has[True]], 99) < 0.75 * np.percentile(err[False][has[False]], 99)
    bracket = [np.isfinite(got["bracket", k]) for k in (True, False)]
    assert (bracket[0] <= bracket[1]).all() and bracket[0].sum() > 0.998 * bracket[1].sum()


@pytest.mark.parametrize("frames,match", [
    (np.zeros((29, 8, 8), np.uint8), "29 frames but the pattern sequence has 30"),
    (np.zeros((30, 8), np.uint8), "dims"),
    (np.zeros((30, 8, 8), np.float32), "uint8 or uint16"),
    (np.zeros((30, 1, 8), np.uint8), "too small"),
])
def test_bad_frames_raise(frames, match):
    with pytest.raises(ValueError, match=match):
        decode(frames, PAPER)


def test_bad_parameters_and_sets_raise():
    frames = np.zeros((30, 8, 8), np.uint8)
    with pytest.raises(ValueError, match="unknown decode parameter"):
        decode(frames, PAPER, n_sgima=3)
    holey = make_pattern_set(sequence=[n for n in paper_sequence() if n != "x3"])
    with pytest.raises(ValueError, match="x3"):
        decode(np.zeros((29, 8, 8), np.uint8), holey)
    with pytest.raises(ValueError, match="PatternSet"):
        decode(frames, {"bits_x": 7})


def _lit_coord_scores(view, dec):
    """Fraction of lit pixels that are valid and that have a coordinate; its RMS error."""
    lit = view["lit"]
    has = lit & np.isfinite(dec["col_coord"])
    err = (dec["col_coord"] - view["u"])[has]
    return (dec["reason"] == reasons.VALID)[lit].mean(), has.sum() / lit.sum(), np.sqrt(np.mean(err ** 2))


def test_stripes_narrower_than_a_pixel_keep_their_coordinates():
    """1-px stripes at 1.25 projector px per camera px: neighbours often differ by two
    stripes; both boundaries between them are located (max_jump=2, the default)."""
    view = _view(OPENCV, u_range=(100, 500), v_range=(100, 400))
    _, cov_1, _ = _lit_coord_scores(view, decode(view["frames"], OPENCV, max_jump=1))
    _, cov_2, rms_2 = _lit_coord_scores(view, decode(view["frames"], OPENCV))
    assert cov_1 < 0.6                  # every skipped stripe costs both neighbours
    assert cov_2 >= 0.95 and rms_2 <= 0.1   # the rest: the saturated patch, shadow edges
    with pytest.raises(ValueError, match="max_jump"):
        decode(view["frames"], OPENCV, max_jump=0)


def test_both_boundary_bits_may_be_unsure_on_narrow_blurred_stripes():
    """1.6 camera px stripes blurred by 2.2 px: near both edges of its stripe a pixel has
    both boundary bits unsure. Allowed where stripes are under 2 px (the default); the
    strict one-unsure-bit rule calls a third of the pixels low contrast."""
    view = _view(OPENCV, u_range=(100, 300), v_range=(100, 250), blur_px=2.2)
    strict = decode(view["frames"], OPENCV, both_edges_unsure=False)
    auto = decode(view["frames"], OPENCV)
    v_strict, _, _ = _lit_coord_scores(view, strict)
    v_auto, cov, rms = _lit_coord_scores(view, auto)
    assert v_strict < 0.8
    assert v_auto >= 0.95 and cov >= 0.94 and rms <= 0.1   # less the saturated patch
    # wide stripes (the paper set, ~3 camera px): the strict rule stays
    wide = _view(PAPER)
    assert np.array_equal(decode(wide["frames"], PAPER)["reason"],
                          decode(wide["frames"], PAPER, both_edges_unsure=False)["reason"])


def test_a_wide_step_fit_gives_back_an_exact_step_and_falls_back_without_neighbours():
    """On an exact tanh step the four-pixel fit returns its zero; without a usable pixel
    beside the pair (NaN, another stripe), or on a steep step, it leaves the crossing to
    the two-pixel rule (NaN)."""
    from slscan._decode_edges import _wide_steps
    pos = np.arange(8.0)

    def crossing(slope, s_row, nan_beside=False):
        def signal(li, q, bit):
            f = np.tanh(slope * (q - 3.3))
            return np.where((q == 3) | (q == 4) | (not nan_beside), f, np.nan)
        s = np.array([s_row], np.int16)
        g0, g1 = np.arctanh(np.tanh(slope * (pos[[3, 4]] - 3.3)))
        one = np.zeros(1, np.intp)
        x_pair = np.array([g0 / (g0 - g1)])              # the two-pixel zero
        return _wide_steps(s, one, one + 3, one, np.array([g0]), np.array([g1]), x_pair,
                           np.ones(1, bool), np.array([3]), np.array([4]), signal)[0]
    stripes = [3, 3, 3, 3, 4, 4, 4, 4]
    assert crossing(0.3, stripes) == pytest.approx(0.3, abs=1e-9)
    assert crossing(-0.3, stripes) == pytest.approx(0.3, abs=1e-9)      # a falling step
    assert np.isnan(crossing(0.3, stripes, nan_beside=True))
    assert np.isnan(crossing(0.3, [3, 3, 2, 3, 4, 5, 4, 4]))          # neighbours of other stripes
    assert np.isnan(crossing(0.8, stripes))                             # steep: two pixels


def test_wide_steps_are_fitted_to_the_pixels_beside_the_pair(monkeypatch):
    """Stripes of ~11 camera px blurred by 2.5 px (a defocused projector, or a camera that
    resolves a projector pixel into several): each boundary's ramp reaches the pixels
    beside the two it falls between, and fitting all four places it ~20 % better than two
    (measured: x 0.0265 -> 0.0207, y 0.0297 -> 0.0250 projector px RMS), unbiased. Sharp
    steps keep their two-pixel (or area-coverage) position: the unblurred view decodes to
    the same bytes either way."""
    import slscan._decode_edges as edges_mod
    view = _view(PAPER, u_range=(100, 300), v_range=(100, 250), blur_px=2.5, seed=2)
    four = decode(view["frames"], PAPER)
    sharp = _view(PAPER, u_range=(100, 300), v_range=(100, 250), blur_px=0.0, seed=2)
    sharp_four = decode(sharp["frames"], PAPER)
    monkeypatch.setattr(edges_mod, "WIDE_STEP_SLOPE", 0.0)        # two pixels only
    two = decode(view["frames"], PAPER)
    sc4, sc2 = _scores(view, four, PAPER), _scores(view, two, PAPER)
    for ax, key in (("x", "col_coord"), ("y", "row_coord")):
        assert sc4[ax]["rms"] <= 0.9 * sc2[ax]["rms"], (sc4, sc2)
        assert sc4[ax]["coord_fraction"] >= sc2[ax]["coord_fraction"] - 0.001
        seen = view["lit"] & ~view["saturated"] & np.isfinite(four[key])
        assert abs(np.mean((four[key] - view["u" if ax == "x" else "v"])[seen])) < 0.003
    assert sc4["x"]["rms"] < 0.024 and sc4["y"]["rms"] < 0.0275, sc4
    sharp_two = decode(sharp["frames"], PAPER)
    for key in ("col_coord", "row_coord"):
        assert np.array_equal(sharp_four[key], sharp_two[key], equal_nan=True)


def test_noise_model_follows_the_level():
    """sigma**2 = a + b * level is recovered from residuals of that noise."""
    from slscan.decode import _fit_noise
    rng = np.random.default_rng(3)
    level = rng.uniform(2, 200, 200_000)
    a, b = 0.2, 0.03
    res = 2.0 * rng.normal(0, np.sqrt(a + b * level))      # residual = 2 x one frame's noise
    model = _fit_noise(res, level, 2.0)
    assert model.a == pytest.approx(a, abs=0.1)
    assert model.b == pytest.approx(b, rel=0.1)
    assert model.sigma(100.0) == pytest.approx(np.sqrt(a + 100 * b), rel=0.05)
    flat = _fit_noise(2.0 * rng.normal(0, 1.5, level.size), level, 2.0)
    assert flat.sigma(5.0) == pytest.approx(1.5, rel=0.05) and flat.sigma(190.0) == pytest.approx(1.5, rel=0.05)


def test_a_camera_turned_by_90_degrees_decodes_the_same_maps(paper_view, paper_decoded):
    """Portrait mounting: the column code's stripes run along the image rows, so along rows
    there are no boundaries to find. Decode sees it and decodes the transposed frames: the
    maps are exactly the transposed ones, and the quality notes say so."""
    from slscan.decode import TURNED_NOTE

    turned = np.ascontiguousarray(paper_view["frames"].transpose(0, 2, 1))
    d = decode(turned, PAPER)
    for k in ("col_index", "row_index", "reason", "row_reason", "white", "contrast",
              "col_coord", "row_coord"):
        np.testing.assert_array_equal(d[k], paper_decoded[k].T, err_msg=k)
    assert TURNED_NOTE in d["quality"]["notes"]
    assert TURNED_NOTE not in paper_decoded["quality"]["notes"]
    from slscan.decode import UNCHECKED_RESPONSE_NOTE
    assert UNCHECKED_RESPONSE_NOTE not in paper_decoded["quality"]["notes"]


def test_working_on_the_lit_columns_only_changes_nothing(wide_stripe_scenes, paper_view, monkeypatch):
    # the per-pixel pass and the coordinates work on the columns between the first and the
    # last lit (valid) pixel of each band; the same over the whole width, byte for byte
    import slscan.spans
    seen = []
    real = slscan.spans.column_span

    def record(hit, margin=0):
        span = real(hit, margin)
        seen.append((span, hit.size))
        return span
    scenes = [(sc["frames"], sc["pset"]) for sc in wide_stripe_scenes.values()]
    scenes.append((paper_view["frames"], PAPER))
    # and a view whose first band of rows (and its halo) is all shadow
    dark = wide_stripe_scenes["vessel"]["frames"].copy()
    black = wide_stripe_scenes["vessel"]["pset"].sequence.index("black")
    dark[:, :300] = dark[black, :300]
    scenes.append((dark, wide_stripe_scenes["vessel"]["pset"]))
    monkeypatch.setattr(slscan.spans, "column_span", record)
    cropped = [decode(f, p) for f, p in scenes]
    # the parts stand before a dark background: most bands are worked on in part
    assert sum(s is not None and s[1] - s[0] < 0.8 * n for s, n in seen) > 0.5 * len(seen)
    assert any(s is None for s, n in seen)               # and some bands have nothing lit
    # the whole width even where a band has nothing lit: its shortcut is checked too
    monkeypatch.setattr(slscan.spans, "column_span", lambda hit, margin=0: (0, hit.size))
    for (f, p), got in zip(scenes, cropped):
        whole = decode(f, p)
        for k, v in whole.items():
            if isinstance(v, np.ndarray):
                assert v.tobytes() == got[k].tobytes(), k


def test_the_span_worked_on_keeps_what_a_crossing_reads_beside_it():
    # a crossing at the first valid pair of a line reads the amplitude of the invalid pixel
    # before it (dark: the crossing is rejected); the span worked on must still hold it
    from slscan._decode_edges import _span_coords
    s, edges, trans, signal, u = _cut_line(cut_at=41)
    k = int(np.flatnonzero(np.diff(s[0]) != 0)[1])     # a boundary between pixels k, k + 1
    s[0, :k] = -1
    s = np.concatenate([s, s[:, ::-1]])                 # and one at the last valid pair
    n = s.shape[1]

    def mirrored(li, pi, bit):
        return signal(li, np.where(li == 1, n - 1 - pi, pi), bit)

    def amplitude(li, pi):
        return np.where(s[li, pi] >= 0, 100.0, 1.0)
    kw = {"amplitude": amplitude, "max_amplitude_change": 0.5, "linearize": False,
          "extrapolate": True, "max_jump": 2, "signal_noise": None, "plateau_sigmas": 3.0,
          "max_extrapolation_px": 2.0, "max_extrapolation_curvature": 0.1,
          "max_extrapolation_reach": None, "min_extrapolation_stripe_px": 0.0, "max_bend": 0.0}
    got, counts = line_coords(s, edges, trans, mirrored, **kw)
    whole, whole_counts = _span_coords(s, 0, edges, trans, mirrored, **kw)
    assert np.array_equal(counts.pop("phase_hist"), whole_counts.pop("phase_hist"))
    assert counts == whole_counts and counts["crossings_rejected"] == 2
    assert got.tobytes() == whole.tobytes()


def test_light_bounced_off_the_part_is_told_from_the_patterns(tmp_path):
    """A shiny T-joint whose plate lights its web: where the bounced light outweighs the
    direct patterns, the coarse bits lose their contrast and the pixels say INDIRECT.
    Without the bounce (or with the test off), none says so."""
    import cv2
    from slscan.rig import load_rig, pattern_set
    from slscan.sim import simulate
    spec = {"workpiece": "tjoint", "width": 320, "height": 240, "poses": 1, "start_deg": -30.0,
            "board_views": 0, "albedo": 0.8, "specular": 1.0, "supersample": 1}
    decoded, frames = {}, {}
    for k in (0.0, 2.0):
        out = tmp_path / f"bounce-{k}"
        simulate(out, {**spec, "interreflection": k})
        frames[k] = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                              for f in sorted((out / "poses" / "pose00" / "left").glob("*.png"))])
        pset = pattern_set(load_rig(out / "rig.yaml"))
        decoded[k] = decode(frames[k], pset)
    plain, bounced = decoded[0.0]["reason"], decoded[2.0]["reason"]
    assert not (plain == reasons.INDIRECT).any()
    told = bounced == reasons.INDIRECT
    assert told.sum() > 200
    # on the part, where the plain render decodes (a compact region, not scattered noise)
    assert (plain[told] == reasons.VALID).mean() > 0.9
    assert decoded[2.0]["quality"]["x"]["reason_counts"][reasons.NAMES[reasons.INDIRECT]] == told.sum()
    off = decode(frames[2.0], pset, min_coarse_modulation=None)
    assert not (off["reason"] == reasons.INDIRECT).any()


def _srgb_encoded(frames, top):
    """The frames as a camera or renderer that writes sRGB-encoded levels gives them."""
    from slscan.sim.sensor import srgb_encode
    lin = np.arange(top + 1, dtype=np.float32) / top
    return np.rint(top * srgb_encode(lin)).astype(frames.dtype)[frames]


@pytest.mark.parametrize("dtype, top", [(np.uint8, 255), (np.uint16, 4095)])
def test_gamma_encoded_frames_are_linearised_from_pattern_plus_inverse(dtype, top, monkeypatch):
    """sRGB-encoded frames: the response exponent comes from the data (~2.2), the frames are
    decoded in linear levels, and the coordinates are as good as a linear camera's; decoded
    as they are, the mid-grey edge pixels bias them. What is stored stays in the frames' own
    levels. A linear camera's exponent is 1 and nothing changes. Sharp stripes (no blur):
    their edges are placed from the mixed pixel's share of the light, which the encoding
    bends most."""
    import slscan.decode as dec_mod
    view = _view(PAPER, dtype=dtype, blur_px=0.0, seed=2)
    linear = decode(view["frames"], PAPER)
    resp = linear["quality"]["response"]
    assert abs(resp["gamma"] - 1.0) < 0.02 and not resp["linearised"] and abs(resp["plateau_residual"]) < 0.01
    assert dec_mod.NONLINEAR_NOTE not in linear["quality"]["notes"]
    assert dec_mod.UNSTEADY_NOTE not in linear["quality"]["notes"]
    frames = _srgb_encoded(view["frames"], top)
    d = decode(frames, PAPER)
    resp = d["quality"]["response"]
    assert resp["linearised"] and 2.0 < resp["gamma"] < 2.4 and resp["linear_residual"] > 0.1
    assert dec_mod.NONLINEAR_NOTE in d["quality"]["notes"]
    assert dec_mod.NOT_POWER_LAW_NOTE not in d["quality"]["notes"]
    assert np.ptp(resp["residual_by_level"]) < 0.01
    assert d["white"].dtype == dtype and np.array_equal(d["white"], frames[PAPER.index("white")])
    assert d["quality"]["saturation_dn"] == 65535          # the linear levels' scale
    monkeypatch.setattr(dec_mod, "RESPONSE_TOLERANCE", 10.0)   # decoded as they are
    raw = decode(frames, PAPER)
    assert not raw["quality"]["response"]["linearised"]
    sc_lin, sc, sc_raw = (_scores(view, x, PAPER) for x in (linear, d, raw))
    for ax in "xy":
        assert sc[ax]["index"] >= 0.995, sc
        assert sc[ax]["rms"] <= 1.15 * sc_lin[ax]["rms"] + 0.005, (sc, sc_lin)
        assert sc[ax]["coord_fraction"] >= sc_lin[ax]["coord_fraction"] - 0.01, (sc, sc_lin)
    assert max(sc_raw[ax]["rms"] for ax in "xy") > 1.3 * max(sc[ax]["rms"] for ax in "xy"), (sc_raw, sc)


def test_a_tone_curve_that_is_no_power_law_is_said():
    """An S-shaped tone curve (a film-like view, smoothstep over gamma 2.2): the power law
    linearises it only roughly, and decode says so."""
    import slscan.decode as dec_mod
    view = _view(PAPER, blur_px=0.0, seed=2)
    x = np.arange(256) / 255
    curve = (lambda v: v * v * (3 - 2 * v))(x ** (1 / 2.2))
    d = decode(np.rint(255 * curve).astype(np.uint8)[view["frames"]], PAPER)
    resp = d["quality"]["response"]
    assert resp["linearised"] and np.ptp(resp["residual_by_level"]) > 0.05, resp
    assert dec_mod.NOT_POWER_LAW_NOTE in d["quality"]["notes"]


@pytest.mark.parametrize("gain", [0.85, 1.15])
def test_light_that_changes_between_frames_is_not_taken_for_a_curve(gain):
    """The pattern frames 15 % darker (or brighter) than white and black, as an exposure that
    follows the scene or a projector warming up gives them: pattern + inverse misses white +
    black on the plateaus too, which no curve of the levels does, so nothing is linearised
    and decode says the light was not steady."""
    import slscan.decode as dec_mod
    view = _view(PAPER, blur_px=0.0, seed=2)
    frames = view["frames"].astype(np.float64)
    frames[2:] *= gain                              # every frame but white and black
    d = decode(np.clip(np.rint(frames), 0, 255).astype(np.uint8), PAPER)
    resp = d["quality"]["response"]
    assert not resp["linearised"] and abs(resp["plateau_residual"] - (gain - 1) * 1.2) < 0.06, resp
    assert dec_mod.UNSTEADY_NOTE in d["quality"]["notes"]
    assert dec_mod.NONLINEAR_NOTE not in d["quality"]["notes"]


def test_gamma_encoded_frames_of_a_turned_camera_or_without_inverses():
    """sRGB frames of a camera turned by 90 degrees decode as the upright ones do, transposed
    (the response is found on the transposed frames); without inverses there is no pattern +
    inverse to check the response by: nothing is linearised and ``gamma`` is None."""
    import slscan.decode as dec_mod
    from slscan.decode import TURNED_NOTE
    view = _view(PAPER, blur_px=0.0, seed=2)
    frames = _srgb_encoded(view["frames"], 255)
    upright = decode(frames, PAPER)
    turned = decode(np.ascontiguousarray(frames.transpose(0, 2, 1)), PAPER)
    assert turned["quality"]["response"]["linearised"]
    assert {TURNED_NOTE, dec_mod.NONLINEAR_NOTE} <= set(turned["quality"]["notes"])
    for k in ("col_index", "white", "contrast", "col_coord"):
        np.testing.assert_array_equal(turned[k], upright[k].T, err_msg=k)
    pset = make_pattern_set(inverses=False)
    plain = render_views(pset, H, W, noise_dn=1.5, blur_px=0.0, seed=2)
    d = decode(_srgb_encoded(plain["frames"], 255), pset)
    assert d["quality"]["response"]["gamma"] is None and not d["quality"]["response"]["linearised"]
    assert dec_mod.NONLINEAR_NOTE not in d["quality"]["notes"]


def test_boundary_locking_reads_even_positions_as_none_and_one_position_as_a_pixel():
    """Evenly spread sub-pixel positions lock by the bins' width only; all at the midpoint
    (no mixed pixel anywhere) by a pixel's uniform spread, 1 / sqrt(12); three levels by
    less; crossings not located (NaN) count nowhere."""
    from slscan._decode_edges import PHASE_BINS, boundary_locking, phase_histogram
    even = np.random.default_rng(0).uniform(0, 1, 200_000)
    assert boundary_locking(phase_histogram(even)) < 0.008
    mid = phase_histogram(np.full(5000, 0.5))
    assert boundary_locking(mid) == pytest.approx(1 / np.sqrt(12), abs=0.001)   # bin centre 0.51
    three = phase_histogram(np.repeat([0.0, 0.5, 1.0], [1000, 2000, 1000]))
    assert 0.1 < boundary_locking(three) < 0.2
    h = phase_histogram(np.array([0.0, 1.0, np.nan, 0.5]))
    assert h.sum() == 3 and h[0] == 1 and h[PHASE_BINS - 1] == 1
    assert np.isnan(boundary_locking(np.zeros(PHASE_BINS)))


def test_frames_without_mixed_pixels_say_how_far_their_boundaries_lock():
    """One ray a pixel and a sharp projector (an aliased rendering): every boundary falls
    midway between two pixels that read dark and lit, and the coordinates are off by about
    the locking (0.27 camera px) times the projector px a camera px spans, ~15x the error
    of an area-sampled view, whose boundaries spread evenly (measured: locking x 0.273,
    y 0.267 px, every boundary unmixed; coordinate RMS x 0.61, y 0.38 projector px, against
    locking 0.014 / 0.016, no boundary unmixed, and RMS 0.043 / 0.031)."""
    sharp = _view(PAPER, supersample=1, blur_px=0.0)
    d = decode(sharp["frames"], PAPER)
    sc = _scores(sharp, d, PAPER)
    good = decode(_view(PAPER)["frames"], PAPER)["quality"]
    per_px = {"x": (800.0 - 40.0) / W, "y": (450.0 - 30.0) / H}   # projector px a camera px
    for ax in "xy":
        lock = d["quality"][ax]["boundary_locking_px"]
        assert lock > 0.2, d["quality"][ax]
        assert 0.6 < sc[ax]["rms"] / (lock * per_px[ax]) < 1.4, (sc, lock)
        assert good[ax]["boundary_locking_px"] < 0.03, good[ax]
        assert d["quality"][ax]["unmixed_boundary_share"] > 0.95
        assert good[ax]["unmixed_boundary_share"] < 0.05


def test_stripes_finer_than_a_pixel_are_measured_and_their_bits_left_out():
    """OpenCV's 1-projector-px stripes seen 0.42 / 0.57 camera px wide (2.375 / 1.75
    projector px a camera px): the frames tell the width within 10 %; without the bits that
    leave stripes under 1.25 camera px (2 of each code) the coordinates are 6x as close to
    the truth and 4x as many pixels decode (measured 0.27 -> 0.041 projector px RMS, 23.5 ->
    99 % valid). The paper set's stripes (2.8 / 2.1 camera px) keep every bit."""
    from slscan.patterns import coarsened, opencv_pattern_set
    from slscan.stripe_width import bit_pair_reader, code_levels

    def err(d, view, key, truth):
        e = d[key] - view[truth]
        ok = np.isfinite(e)
        return float(np.sqrt(np.mean(e[ok] ** 2))), float(ok.mean())

    full = opencv_pattern_set(1280, 800)
    view = render_views(full, H, W, noise_dn=1.5)
    levels = code_levels([bit_pair_reader(lambda i: view["frames"][i], full.sequence)],
                         {"x": full.bits_x, "y": full.bits_y})
    assert abs(levels["x"]["stripe_px"] / (W / 760) - 1) < 0.1, levels
    assert abs(levels["y"]["stripe_px"] / (H / 420) - 1) < 0.1, levels
    assert (levels["x"]["dropped_bits"], levels["y"]["dropped_bits"]) == (2, 2)
    coarse, frames = coarsened(full, 2, 2)
    all_bits, fewer = decode(view["frames"], full), decode(view["frames"][frames], coarse)
    # the importer's and the real-capture bench's path: measured, left out and decoded alike
    from slscan.stripe_width import decode_stacks, decoded_set
    stacks = {"left": view["frames"], "right": view["frames"].copy()}
    maps, got, used = decode_stacks(stacks, full, keys=("col_coord", "reason"))
    assert not stacks and got == levels and used == coarse and set(maps["left"]) == {"col_coord", "reason"}
    for cam in ("left", "right"):
        assert np.array_equal(maps[cam]["col_coord"], fewer["col_coord"], equal_nan=True)
    assert decoded_set(full, levels)[1] == frames
    assert decoded_set(PAPER, {"x": {"dropped_bits": 0}})[1] is None     # the whole set
    for key, truth in (("col_coord", "u"), ("row_coord", "v")):
        (rms_all, valid_all), (rms, valid) = err(all_bits, view, key, truth), err(fewer, view, key, truth)
        assert rms < 0.06 and rms < rms_all / 3 and valid > 0.97, (key, rms, rms_all, valid)
        if key == "col_coord":
            assert valid_all < 0.5, valid_all

    paper = render_views(PAPER, H, W, noise_dn=1.5)
    kept = code_levels([bit_pair_reader(lambda i: paper["frames"][i], PAPER.sequence)],
                       {"x": 7, "y": 7})
    assert abs(kept["x"]["stripe_px"] / (W / 760 * PAPER.stripe_px_x) - 1) < 0.1, kept
    assert (kept["x"]["dropped_bits"], kept["y"]["dropped_bits"]) == (0, 0)
    assert code_levels([bit_pair_reader(lambda i: view["frames"][i], full.sequence)],
                       {"x": full.bits_x, "y": 0}, min_stripe_px=0)["x"]["dropped_bits"] == 0
    # two cameras: the narrower's; a camera turned by 90 deg: the same widths, read down it
    both = code_levels([bit_pair_reader(lambda i: paper["frames"][i], PAPER.sequence),
                        bit_pair_reader(lambda i: view["frames"][i], full.sequence)],
                       {"x": 7, "y": 7})
    assert both["x"]["stripe_px"] == levels["x"]["stripe_px"], both
    # the stage decodes on from a failed (flat) first pose to the next, and no further
    from slscan.steps.decode import first_levels
    from slscan.stripe_width import camera_widths
    poses = [np.full_like(view["frames"], 40), view["frames"], view["frames"]]
    asked = []

    def decode_pose(i):
        asked.append(i)
        widths = camera_widths(bit_pair_reader(poses[i].__getitem__, full.sequence),
                               {"x": full.bits_x, "y": full.bits_y}, turned=False)
        return [{"pose": i, "cam": cam, "widths": dict(widths)} for cam in ("left", "right")]

    read, done = first_levels(decode_pose, len(poses), {"x": full.bits_x, "y": full.bits_y}, 1.25)
    assert read == {ax: {**levels[ax], "pose": 1} for ax in "xy"}, read
    assert asked == [0, 1] and [(d["pose"], d["cam"]) for d in done] == [
        (0, "left"), (0, "right"), (1, "left"), (1, "right")] and not any("widths" in d for d in done)
    # a camera turned by 90 deg: the same widths, read down it (told, or found along both axes)
    turned = np.ascontiguousarray(view["frames"].transpose(0, 2, 1))
    sideways = code_levels([bit_pair_reader(lambda i: turned[i], full.sequence)],
                           {"x": full.bits_x, "y": full.bits_y})
    told = camera_widths(bit_pair_reader(turned.__getitem__, full.sequence),
                         {"x": full.bits_x, "y": full.bits_y}, turned=True)
    for ax in "xy":
        assert abs(sideways[ax]["stripe_px"] / levels[ax]["stripe_px"] - 1) < 0.05, sideways
        assert told[ax] == sideways[ax]["stripe_px"], (told, sideways)
    assert decode(turned, full)["quality"]["turned"] and not all_bits["quality"]["turned"]


def test_a_camera_with_stripes_but_no_located_boundaries_fails_its_pose():
    """Stripes decoded, hardly any boundary located: nothing to match, so the pose fails and
    says both shares and what to look at, as one that decodes nothing does."""
    from slscan.steps.decode import pose_verdict

    white = np.full((100, 100), 120, np.uint8)
    counts = {"valid": 5000, "shadow": 5000}
    assert pose_verdict(counts, white) == (False, None)
    assert pose_verdict(counts, white, located=5000) == (False, None)
    failed, why = pose_verdict(counts, white, located=3)
    assert failed and why.startswith("50.00% of pixels decoded, 0.03% with their stripe "
                                     "boundaries located") and "min_stripe_px" in why, why
    failed, why = pose_verdict({"valid": 3, "shadow": 9997}, np.zeros((100, 100), np.uint8))
    assert failed and "all dark" in why, why


def test_runs_are_whole_between_edges_and_cut_at_long_gaps():
    """Runs between the middles of consecutive edges along a line; decided pixels more than
    MAX_GAP_PX apart (a shadow between them) cut the runs either side."""
    from slscan.stripe_width import MAX_GAP_PX, run_lengths, stripe_width_px

    line = np.where((np.arange(200) // 10) % 2 == 1, 200, 0).astype(np.float32)
    line[95:95 + MAX_GAP_PX + 1] = 100                     # undecided: at the reference
    frames = np.tile(line, (64, 1))
    ref = np.full_like(frames, 100)
    runs = run_lengths(frames, ref, "x")
    # edges at 9.5, ..., 89.5 before the gap and 119.5, ..., 189.5 after: 8 + 7 runs a line
    assert runs.size == 15 * 64 and np.all(runs == 10.0), runs
    assert np.array_equal(run_lengths(frames.T, ref.T, "y"), runs)
    whole = np.where((np.arange(200) // 10) % 2 == 1, 200, 0).astype(np.float32)
    assert run_lengths(np.tile(whole, (64, 1)), ref, "x").size == 18 * 64     # no gap
    whole[92:92 + MAX_GAP_PX - 1] = 100       # decided pixels MAX_GAP_PX apart: an edge's ramp
    ramped = run_lengths(np.tile(whole, (64, 1)), ref, "x")
    assert ramped.size == 18 * 64 and sorted(set(ramped)) == [9.5, 10.0, 10.5], set(ramped)
    ramp = np.tile(np.where((np.arange(200) // 9) % 2 == 1, 200, 0).astype(np.float32), (64, 1))
    ramp[:, 9::9] = 100                                    # one undecided pixel at each edge
    assert np.allclose(run_lengths(ramp, ref, "x"), 9.0)
    assert stripe_width_px(lambda k: None, 7, "x") is None


def test_the_width_is_unknown_without_a_bit_to_read_it_by():
    """A bit with too few runs, or no reference (no inverse, no white and black), tells no
    width, and nothing is dropped then."""
    from slscan.stripe_width import (MIN_RUNS, bit_pair_reader, bits_to_drop, code_levels,
                                     stripe_width_px, typical_run)

    flat = np.full((64, 64), 100, np.uint8)
    assert stripe_width_px(lambda k: (flat, flat), 7, "x") is None
    assert typical_run(np.full(MIN_RUNS - 1, 20.0)) is None
    assert typical_run(np.r_[np.full(MIN_RUNS, 20.0), 1.0, 500.0]) == 20.0
    assert bit_pair_reader(lambda i: flat, ["x0", "x1"])("x", 0) is None
    assert code_levels([bit_pair_reader(lambda i: flat, ["x0", "x1"])], {"x": 2}) == {
        "x": {"stripe_px": None, "dropped_bits": 0}}
    assert [bits_to_drop(w, 11) for w in (None, 0.0, 1.25, 1.24, 0.3, 1e-4)] == [0, 0, 0, 1, 3, 10]
