"""Tiny scan archives for tests of the reader and validation (content is not a real scan)."""

import hashlib
from pathlib import Path

import cv2
import numpy as np

from slscan.patterns import make_pattern_set
from slscan.rig import dump_rig, make_rig

BOARD = {"type": "checkerboard", "inner_corners": [9, 6], "square_mm": 20.0}


def make_archive(root, poses=("pose00",), size=(64, 48), pset=None, views=("v00",), seed=0) -> Path:
    root = Path(root)
    pset = pset or make_pattern_set(854, 480, 7, 7)
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True)
    (root / "rig.yaml").write_text(dump_rig(make_rig(pset, board=BOARD)))
    for cam in ("left", "right"):
        for v in views:
            d = root / "calib" / cam
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"{v}.png"), rng.integers(0, 255, size[::-1], dtype=np.uint8))
        for pose in poses:
            d = root / "poses" / pose / cam
            d.mkdir(parents=True)
            for i in range(len(pset.sequence)):
                cv2.imwrite(str(d / f"{i:03d}.png"), rng.integers(0, 255, size[::-1], dtype=np.uint8))
    return root


def tree_hash(root) -> str:
    """sha256 over a file, or over a folder's entries (names, folders too) and file bytes."""
    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(root.rglob("*")) if root.is_dir() else [root]:
        h.update(str(p.relative_to(root) if root.is_dir() else p.name).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()
