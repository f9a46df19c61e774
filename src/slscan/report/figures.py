"""Report figures as PNG files (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import BoundaryNorm, ListedColormap  # noqa: E402

from .. import reasons  # noqa: E402

MAX_PX = 900
_REASON_COLOURS = {
    reasons.VALID: "#2ca02c", reasons.SHADOW: "#202020", reasons.LOW_CONTRAST: "#7f7f7f",
    reasons.SATURATED: "#ff00ff", reasons.OUT_OF_RANGE: "#8c564b", reasons.INCONSISTENT: "#e377c2",
    reasons.OUTSIDE_VIEW: "#ffffff", reasons.NO_CODE: "#1f77b4", reasons.OCCLUDED: "#ff7f0e",
    reasons.ROW_MISMATCH: "#d62728", reasons.DISPARITY_RANGE: "#9467bd", reasons.BREAKS_ROW: "#bcbd22",
    reasons.NO_COORD: "#17becf", reasons.INDIRECT: "#ffbb78", reasons.POSE_FAILED: "#000000",
}


def _step(shape) -> int:
    return max(1, int(np.ceil(max(shape) / MAX_PX)))


def _save(fig, path) -> str:
    fig.savefig(path, dpi=100, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return Path(path).name


def image(path, img: np.ndarray, title: str) -> str:
    """A gray image (e.g. the white frame)."""
    s = _step(img.shape)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.imshow(img[::s, ::s], cmap="gray", interpolation="nearest")
    ax.set_title(title)
    ax.axis("off")
    return _save(fig, path)


def scalar_map(path, values: np.ndarray, title: str, units: str, cmap: str = "viridis",
               symmetric: bool = False) -> str:
    """A float map with a colour bar in ``units``; NaN shown white."""
    s = _step(values.shape)
    v = values[::s, ::s].astype(np.float64)
    finite = v[np.isfinite(v)]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    if finite.size:
        lo, hi = np.percentile(finite, [1, 99])
        if symmetric:
            hi = max(abs(lo), abs(hi))
            lo = -hi
        im = ax.imshow(np.ma.masked_invalid(v), cmap=cmap, vmin=lo, vmax=hi if hi > lo else lo + 1,
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, shrink=0.8, label=units)
    ax.set_title(title)
    ax.axis("off")
    return _save(fig, path)


def _reason_colour_map() -> tuple:
    """(codes, colour map, norm) that paint each reason code in its own colour."""
    codes = sorted(_REASON_COLOURS)
    cmap = ListedColormap([_REASON_COLOURS[c] for c in codes])
    return codes, cmap, BoundaryNorm(np.array(codes + [codes[-1] + 1]) - 0.5, cmap.N)


def reason_map(path, reason: np.ndarray, title: str) -> str:
    """Reason codes in fixed colours, with a legend of the codes present."""
    s = _step(reason.shape)
    r = reason[::s, ::s]
    codes, cmap, norm = _reason_colour_map()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.imshow(r, cmap=cmap, norm=norm, interpolation="nearest")
    present = [c for c in codes if np.any(r == c)]
    handles = [matplotlib.patches.Patch(facecolor=_REASON_COLOURS[c], edgecolor="k",
                                        label=reasons.NAMES[c]) for c in present]
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    ax.set_title(title)
    ax.axis("off")
    return _save(fig, path)


def bar_chart(path, labels, values, title: str, ylabel: str, colours=None) -> str:
    fig, ax = plt.subplots(figsize=(max(4.0, 0.35 * len(labels) + 2), 3.2))
    ax.bar(range(len(values)), values, color=colours or "#1f77b4")
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    return _save(fig, path)


def histogram(path, values: np.ndarray, title: str, xlabel: str, bins: int = 80) -> str:
    v = values[np.isfinite(values)]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    if v.size:
        lo, hi = np.percentile(v, [0.5, 99.5])
        ax.hist(np.clip(v, lo, hi), bins=bins, color="#1f77b4")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("pixels")
    ax.set_title(title)
    return _save(fig, path)
