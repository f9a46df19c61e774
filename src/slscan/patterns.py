"""Gray-code pattern sets, exactly as ../ARCHIVE_FORMAT (rig.yaml ``patterns``) defines them.

Conventions (used by the simulator, the decoder and ``slscan patterns`` alike):

* Projector pixel column ``i`` covers the continuous coordinate ``u`` in ``[i, i + 1)``;
  its centre is ``i + 0.5``. Rows likewise with ``v``.
* Column ``i`` lies in stripe ``s = floor(i / stripe_px_x)``; its code is the
  binary-reflected Gray code ``g = s ^ (s >> 1)``. Pattern ``xk`` is white where bit ``k``
  of ``g`` is 1; ``xki`` is its inverse.
* The boundary between stripes ``s - 1`` and ``s`` therefore lies on the pixel edge
  ``u = ceil(s * stripe_px_x)``; :func:`stripe_edges` lists them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from .errors import SlscanError

_NAME = re.compile(r"^(?:(white|black)|([xy])(\d+)(i?))$")


@dataclass(frozen=True)
class Pattern:
    """One projected frame: ``kind`` is 'white', 'black', 'x' or 'y'."""

    kind: str
    bit: int = -1
    inverse: bool = False


def parse_name(name: str) -> Pattern:
    """Parse a sequence entry such as ``'x6'``, ``'y0i'``, ``'white'``.

    Raises
    ------
    ValueError
        For a name the format does not know.
    """
    m = _NAME.match(str(name))
    if not m:
        raise ValueError(f"unknown pattern name {name!r} (expected white, black, xK, xKi, yK, yKi)")
    if m.group(1):
        return Pattern(m.group(1))
    return Pattern(m.group(2), int(m.group(3)), m.group(4) == "i")


@dataclass(frozen=True)
class PatternSet:
    """A Gray-code pattern set for one projector.

    Attributes
    ----------
    width, height : int
        Projector size in pixels.
    bits_x, bits_y : int
        Number of column (``x``) and row (``y``) code bits; 0 where that direction is not coded.
    stripe_px_x, stripe_px_y : float
        Projector pixels per stripe (may be fractional).
    sequence : tuple of str
        Frame names in projection order; frame ``i`` of a pose shows ``sequence[i]``.
    """

    width: int
    height: int
    bits_x: int
    bits_y: int
    stripe_px_x: float
    stripe_px_y: float
    sequence: tuple

    # -- queries -----------------------------------------------------------------
    def index(self, name: str) -> int | None:
        """Frame index of pattern ``name`` in the sequence, or None if it is not projected."""
        try:
            return self.sequence.index(name)
        except ValueError:
            return None

    def has_inverses(self, axis: str) -> bool:
        """True when every bit of ``axis`` ('x' or 'y') is projected with its inverse."""
        bits = self.bits_x if axis == "x" else self.bits_y
        return bits > 0 and all(f"{axis}{k}i" in self.sequence for k in range(bits))

    def coded(self, axis: str) -> bool:
        """True when every bit of ``axis`` is projected (with or without inverse)."""
        bits = self.bits_x if axis == "x" else self.bits_y
        return bits > 0 and all(f"{axis}{k}" in self.sequence for k in range(bits))

    def n_stripes(self, axis: str) -> int:
        """Number of stripes that cover the projector along ``axis``."""
        size, px = (self.width, self.stripe_px_x) if axis == "x" else (self.height, self.stripe_px_y)
        return int(math.ceil(size / px - 1e-9))

    def stripe_px(self, axis: str) -> float:
        return self.stripe_px_x if axis == "x" else self.stripe_px_y

    def to_rig(self) -> dict:
        """The ``projector`` and ``patterns`` blocks of rig.yaml for this set."""
        return {
            "projector": {"width": self.width, "height": self.height},
            "patterns": {
                "kind": "graycode",
                "bits_x": self.bits_x,
                "bits_y": self.bits_y,
                "stripe_px_x": _plain(self.stripe_px_x),
                "stripe_px_y": _plain(self.stripe_px_y),
                "sequence": list(self.sequence),
            },
        }


def _plain(x: float):
    return int(x) if float(x).is_integer() else float(x)


def paper_sequence(bits_x: int = 7, bits_y: int = 7, inverses: bool = True) -> list:
    """The paper's order: white, black, column codes MSB..LSB, their inverses, rows likewise."""
    seq = ["white", "black"]
    for axis, bits in (("x", bits_x), ("y", bits_y)):
        seq += [f"{axis}{k}" for k in reversed(range(bits))]
        if inverses:
            seq += [f"{axis}{k}i" for k in reversed(range(bits))]
    return seq


def opencv_pattern_set(width: int, height: int, inverses: bool = True) -> PatternSet:
    """OpenCV GrayCodePattern's frames for a ``width`` x ``height`` projector.

    One projector px a stripe with ``ceil(log2(size))`` bits each way; each code beside its
    inverse, most significant first, columns then rows, white and black last.
    """
    bx, by = math.ceil(math.log2(width)), math.ceil(math.log2(height))
    seq = []
    for axis, bits in (("x", bx), ("y", by)):
        for k in reversed(range(bits)):
            seq += [f"{axis}{k}", f"{axis}{k}i"] if inverses else [f"{axis}{k}"]
    seq += ["white", "black"]
    return make_pattern_set(width, height, bx, by, 1, 1, sequence=seq)


def make_pattern_set(width: int = 854, height: int = 480, bits_x: int = 7, bits_y: int = 7,
                     stripe_px_x: float | None = None, stripe_px_y: float | None = None,
                     sequence: list | None = None, inverses: bool = True) -> PatternSet:
    """Build and check a pattern set; defaults are the paper's 7 + 7 bits with inverses."""
    if stripe_px_x is None:
        stripe_px_x = width / 2 ** bits_x if bits_x else float(width)
    if stripe_px_y is None:
        stripe_px_y = height / 2 ** bits_y if bits_y else float(height)
    seq = tuple(sequence) if sequence is not None else tuple(paper_sequence(bits_x, bits_y, inverses))
    pset = PatternSet(int(width), int(height), int(bits_x), int(bits_y),
                      float(stripe_px_x), float(stripe_px_y), seq)
    check_pattern_set(pset)
    return pset


def coarsened(pset: PatternSet, drop_x: int = 0, drop_y: int = 0) -> tuple:
    """The pattern set without the ``drop_x`` finest column bits and ``drop_y`` finest row
    bits, and the frames of ``pset``'s sequence it is made of.

    Stripe ``s`` of ``pset`` lies in stripe ``s >> m`` of the coarser set, whose Gray code
    is ``g >> m``: bit ``k`` of the coarser code is bit ``k + m`` of ``pset``'s, so its
    frames are those patterns, renamed; the stripes are ``2**m`` times as wide.

    Returns
    -------
    coarse : PatternSet
    frames : list of int
        ``coarse.sequence[j]`` is frame ``frames[j]`` of ``pset.sequence``.
    """
    drop = {"x": int(drop_x), "y": int(drop_y)}
    for ax, m in drop.items():
        bits = pset.bits_x if ax == "x" else pset.bits_y
        if m and not 0 <= m < bits:
            raise ValueError(f"cannot drop {m} of the {bits} bits of {ax}")
    seq, frames = [], []
    for i, name in enumerate(pset.sequence):
        p = parse_name(name)
        if p.kind in drop:
            if p.bit < drop[p.kind]:
                continue
            name = f"{p.kind}{p.bit - drop[p.kind]}{'i' if p.inverse else ''}"
        seq.append(name)
        frames.append(i)
    coarse = PatternSet(pset.width, pset.height, pset.bits_x - drop["x"], pset.bits_y - drop["y"],
                        pset.stripe_px_x * 2 ** drop["x"], pset.stripe_px_y * 2 ** drop["y"],
                        tuple(seq))
    return coarse, frames


def check_pattern_set(pset: PatternSet) -> None:
    """Raise SlscanError naming the first problem with a pattern set."""
    problems = pattern_set_problems(pset)
    if problems:
        raise SlscanError(problems[0])


def pattern_set_problems(pset: PatternSet) -> list:
    """Every problem with a pattern set, one line each (empty when it is usable)."""
    out = []
    if pset.width <= 0 or pset.height <= 0:
        out.append(f"projector size {pset.width} x {pset.height} must be positive")
        return out
    seen = set()
    for name in pset.sequence:
        if name in seen:
            out.append(f"pattern {name!r} appears twice in the sequence")
        seen.add(name)
        try:
            p = parse_name(name)
        except ValueError as e:
            out.append(str(e))
            continue
        bits = pset.bits_x if p.kind == "x" else pset.bits_y if p.kind == "y" else None
        if bits is not None and p.bit >= bits:
            out.append(f"pattern {name!r} uses bit {p.bit} but bits_{p.kind} is {bits}")
    for axis, bits, size, px in (("x", pset.bits_x, pset.width, pset.stripe_px_x),
                                 ("y", pset.bits_y, pset.height, pset.stripe_px_y)):
        if bits < 0 or bits > 16:
            out.append(f"bits_{axis} = {bits} must be between 0 and 16")
            continue
        if bits == 0:
            continue
        if px <= 0:
            out.append(f"stripe_px_{axis} = {px} must be positive")
            continue
        if 2 ** bits * px < size - 1e-6:
            out.append(f"bits_{axis} = {bits} with stripe_px_{axis} = {px} codes only "
                       f"{2 ** bits * px:g} of the projector's {size} {'columns' if axis == 'x' else 'rows'}")
    if not any(parse_ok(n) and parse_name(n).kind == "x" for n in pset.sequence):
        out.append("the sequence holds no column code (x0...): nothing to match along rows")
    return out


def parse_ok(name) -> bool:
    return bool(_NAME.match(str(name)))


def gray_encode(s):
    """Binary-reflected Gray code of integer array ``s``."""
    s = np.asarray(s)
    return s ^ (s >> 1)


def gray_decode(g):
    """Inverse of :func:`gray_encode` for non-negative integer arrays (any width up to 32 bits)."""
    g = np.asarray(g).copy()
    shift = 1
    while shift < 32:
        g ^= g >> shift
        shift <<= 1
    return g


def stripe_index(pixel, stripe_px: float):
    """Stripe of integer projector pixel index ``pixel``: floor(pixel / stripe_px)."""
    return np.floor((np.asarray(pixel) + 1e-9) / stripe_px).astype(np.int64)


def stripe_edges(pset: PatternSet, axis: str) -> np.ndarray:
    """Continuous projector coordinate of each stripe boundary along ``axis``.

    Returns
    -------
    edges : (n_stripes + 1,) float64
        ``edges[s]`` is where stripe ``s`` starts (a pixel edge); ``edges[0] = 0`` and the
        last entry is the projector size. Stripe ``s`` covers ``[edges[s], edges[s + 1])``.
    """
    size = pset.width if axis == "x" else pset.height
    px = pset.stripe_px(axis)
    n = pset.n_stripes(axis)
    e = np.ceil(np.arange(n + 1) * px - 1e-9) + 0.0
    e[-1] = size
    return np.minimum(e, size).astype(np.float64)


def pattern_value(pset: PatternSet, name: str, u, v) -> np.ndarray:
    """Ideal value (0.0 or 1.0) of pattern ``name`` at continuous projector coordinates.

    Parameters
    ----------
    u, v : array_like, float
        Projector column and row coordinates in pixels (pixel ``i`` covers ``[i, i+1)``).
        Points outside the projector get 0.

    Returns
    -------
    value : ndarray of float32, shape of ``u``
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    inside = (u >= 0) & (u < pset.width) & (v >= 0) & (v < pset.height)
    p = parse_name(name)
    if p.kind == "white":
        val = inside.astype(np.float32)
        return val
    if p.kind == "black":
        return np.zeros(u.shape, np.float32)
    coord = u if p.kind == "x" else v
    size = pset.width if p.kind == "x" else pset.height
    pix = np.clip(np.floor(np.where(inside, coord, 0)), 0, size - 1)
    g = gray_encode(stripe_index(pix, pset.stripe_px(p.kind)))
    bit = ((g >> p.bit) & 1).astype(bool)
    if p.inverse:
        bit = ~bit
    return (bit & inside).astype(np.float32)


def render_frames(pset: PatternSet) -> dict:
    """Every frame of the sequence as the projector shows it.

    Returns
    -------
    frames : dict of str -> (height, width) uint8
        255 where the pattern is lit, 0 elsewhere, keyed by sequence name.
    """
    v, u = np.mgrid[0:pset.height, 0:pset.width].astype(np.float64) + 0.5
    return {name: (pattern_value(pset, name, u, v) * 255).astype(np.uint8) for name in pset.sequence}


def from_rig(rig: dict) -> PatternSet:
    """Pattern set of a parsed rig.yaml (see :mod:`slscan.rig` for validation)."""
    proj = rig["projector"]
    pat = rig["patterns"]
    return make_pattern_set(
        width=proj["width"], height=proj["height"],
        bits_x=pat.get("bits_x", 0), bits_y=pat.get("bits_y", 0),
        stripe_px_x=pat.get("stripe_px_x"), stripe_px_y=pat.get("stripe_px_y"),
        sequence=pat["sequence"],
    )
