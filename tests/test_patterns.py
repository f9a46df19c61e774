import numpy as np
import pytest

from slscan.errors import SlscanError
from slscan.patterns import (gray_decode, gray_encode, make_pattern_set, parse_name,
                             pattern_value, render_frames, stripe_edges)


def test_gray_roundtrip_and_single_bit_steps():
    s = np.arange(1 << 12)
    g = gray_encode(s)
    assert np.array_equal(gray_decode(g), s)
    changed = g[1:] ^ g[:-1]
    assert np.all((changed & (changed - 1)) == 0)   # neighbours differ in one bit


@pytest.mark.parametrize("name,kind,bit,inv", [("x6", "x", 6, False), ("y0i", "y", 0, True),
                                               ("white", "white", -1, False), ("x10i", "x", 10, True)])
def test_parse_name(name, kind, bit, inv):
    p = parse_name(name)
    assert (p.kind, p.bit, p.inverse) == (kind, bit, inv)


@pytest.mark.parametrize("bad", ["z1", "x", "xi", "white1", "X3", ""])
def test_parse_name_rejects(bad):
    with pytest.raises(ValueError):
        parse_name(bad)


def test_paper_defaults():
    p = make_pattern_set()
    assert len(p.sequence) == 30 and p.sequence[:3] == ("white", "black", "x6")
    assert p.stripe_px_x == pytest.approx(854 / 128) and p.n_stripes("x") == 128
    assert p.has_inverses("x") and p.has_inverses("y")


def test_frames_follow_the_code_definition():
    p = make_pattern_set(854, 480, 7, 7, 7, 4)
    frames = render_frames(p)
    cols = np.arange(854)
    s = cols // 7
    g = s ^ (s >> 1)
    for k in range(7):
        assert np.array_equal(frames[f"x{k}"][0] > 0, ((g >> k) & 1) == 1)
        assert np.array_equal(frames[f"x{k}i"][0] > 0, ((g >> k) & 1) == 0)
    rows = np.arange(480) // 4
    gy = rows ^ (rows >> 1)
    assert np.array_equal(frames["y3"][:, 0] > 0, ((gy >> 3) & 1) == 1)
    assert frames["white"].min() == 255 and frames["black"].max() == 0


def test_decoding_rendered_frames_gives_every_column_its_stripe():
    p = make_pattern_set(1280, 800, 11, 10, 1, 1)
    f = render_frames(p)
    g = sum(((f[f"x{k}"][0] > f[f"x{k}i"][0]).astype(int) << k) for k in range(11))
    assert np.array_equal(gray_decode(g), np.arange(1280))


def test_stripe_edges_fractional():
    p = make_pattern_set()
    e = stripe_edges(p, "x")
    assert e[0] == 0 and e[-1] == 854 and len(e) == 129
    # the pattern changes exactly at the listed edges
    u = np.arange(854) + 0.5
    val = np.stack([pattern_value(p, f"x{k}", u, np.full_like(u, 1.0)) for k in range(7)])
    change = np.nonzero(np.any(val[:, 1:] != val[:, :-1], axis=0))[0] + 1
    assert np.array_equal(change, e[1:-1].astype(int))


def test_pattern_value_outside_is_dark():
    p = make_pattern_set()
    assert pattern_value(p, "white", np.array([-1.0, 854.0, 10.0]), np.array([1.0, 1.0, 480.0])).max() == 0


@pytest.mark.parametrize("kw,msg", [
    (dict(bits_x=6, stripe_px_x=6), "codes only"),
    (dict(sequence=["white", "x0", "x0"]), "twice"),
    (dict(sequence=["white", "q3"]), "unknown pattern"),
    (dict(sequence=["white", "x9"]), "uses bit 9"),
    (dict(sequence=["white", "y0"]), "no column code"),
])
def test_bad_pattern_sets(kw, msg):
    with pytest.raises(SlscanError, match=msg):
        make_pattern_set(**kw)


def test_a_coarsened_set_is_the_finer_sets_coarse_bits_renamed():
    """Without the m finest bits, stripe s of the set lies in stripe s >> m; the coarse set's
    frames are the finer set's frames of its coarse bits, and its boundaries are theirs."""
    from slscan.patterns import coarsened, opencv_pattern_set, stripe_index

    full = opencv_pattern_set(1280, 800)
    coarse, frames = coarsened(full, 2, 1)
    assert (coarse.bits_x, coarse.bits_y, coarse.stripe_px_x, coarse.stripe_px_y) == (9, 9, 4, 2)
    assert coarse.sequence[:2] == ("x8", "x8i") and "x0" in coarse.sequence and "y8i" in coarse.sequence
    assert len(coarse.sequence) == len(full.sequence) - 6 == len(frames)
    assert [full.sequence[i] for i in frames if full.sequence[i].startswith(("white", "black"))] \
        == ["white", "black"]
    shown, coarse_shown = render_frames(full), render_frames(coarse)
    for j, i in enumerate(frames):
        assert np.array_equal(coarse_shown[coarse.sequence[j]], shown[full.sequence[i]])
    u = np.arange(1280)
    assert np.array_equal(stripe_index(u, coarse.stripe_px_x), stripe_index(u, full.stripe_px_x) >> 2)
    assert np.allclose(stripe_edges(coarse, "y"), stripe_edges(full, "y")[::2])
    same, all_frames = coarsened(full)
    assert same.sequence == full.sequence and all_frames == list(range(len(full.sequence)))
    with pytest.raises(ValueError, match="cannot drop 11 of the 11 bits of x"):
        coarsened(full, 11, 0)
