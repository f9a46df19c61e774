"""Point clouds as binary little-endian PLY, with slscan's per-point properties.

Properties, in order: ``x y z nx ny nz`` (float, mm and unit normals), ``gray`` (uchar, the
white frame's gray level), ``filled`` (uchar 0/1: interpolated, not measured),
``confidence`` (float). open3d, MeshLab and CloudCompare read the points and normals and
keep (or ignore) the other properties. The header is written here: it is a few lines of text,
and the body is a numpy structured array.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
              "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1",
              "ushort": "<u2", "uint16": "<u2", "short": "<i2", "int16": "<i2",
              "uint": "<u4", "uint32": "<u4", "int": "<i4", "int32": "<i4"}

VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                   ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                   ("gray", "u1"), ("filled", "u1"), ("confidence", "<f4")])
_NAMES = {"<f4": "float", "u1": "uchar"}


def write_ply(path, points, normals, gray, filled, confidence) -> Path:
    """Write one point cloud, atomically (a temporary file renamed into place).

    Parameters
    ----------
    path : str or Path
    points, normals : (N, 3) float
        mm; unit normals (NaN allowed, written as is).
    gray : (N,) uint8
    filled : (N,) bool
    confidence : (N,) float32

    Returns
    -------
    path : Path
    """
    return write_ply_parts(path, [ply_vertices(points, normals, gray, filled, confidence)])


def ply_vertices(points, normals, gray, filled, confidence) -> np.ndarray:
    """The vertices of :func:`write_ply` (same parameters) as one (N,) :data:`VERTEX` array:
    a part of a cloud that :func:`write_ply_parts` writes with others."""
    points = np.asarray(points)
    n = len(points)
    cols = {"points": (points, (n, 3)), "normals": (np.asarray(normals), (n, 3)),
            "gray": (np.asarray(gray), (n,)), "filled": (np.asarray(filled), (n,)),
            "confidence": (np.asarray(confidence), (n,))}
    for name, (arr, shape) in cols.items():
        if arr.shape != shape:
            raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    body = np.empty(n, dtype=VERTEX)
    # x y z and nx ny nz are adjacent floats in a vertex: one (n, 3) copy each, not six
    # strided columns (~2x faster)
    for first, arr in (("x", points), ("nx", cols["normals"][0])) if n else ():
        np.copyto(_triple(body, first), arr, casting="same_kind")
    body["gray"] = cols["gray"][0]
    body["filled"] = cols["filled"][0].astype(bool)
    body["confidence"] = cols["confidence"][0]
    return body


def _triple(body: np.ndarray, first: str) -> np.ndarray:
    """The (n, 3) float32 view of the three adjacent fields of ``body`` from ``first``."""
    return np.ndarray((len(body), 3), "<f4", buffer=body, offset=VERTEX.fields[first][1],
                      strides=(VERTEX.itemsize, 4))


def write_ply_parts(path, parts) -> Path:
    """Write one point cloud from its parts (:func:`ply_vertices` arrays, in order),
    atomically: the same file as :func:`write_ply` of the parts' columns joined, without
    joining them (the parts of a paper-size pose are ~100 MB).

    Returns
    -------
    path : Path
    """
    parts = list(parts)
    for k, part in enumerate(parts):
        if part.dtype != VERTEX or part.ndim != 1:
            raise ValueError(f"part {k} is not a (N,) array of slscan's PLY vertices")
    n = sum(len(part) for part in parts)
    header = ["ply", "format binary_little_endian 1.0", "comment slscan point cloud, mm",
              f"element vertex {n}"]
    header += [f"property {_NAMES[VERTEX[k].str.lstrip('|')]} {k}" for k in VERTEX.names]
    header.append("end_header")
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            for part in parts:
                part.tofile(f)   # no copy of the part
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_ply(path) -> dict:
    """Read the vertex element of a binary little-endian PLY (e.g. one :func:`write_ply` wrote).

    Returns
    -------
    dict of str -> (N,) array, one per vertex property, in the file's types.
    """
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary_little_endian PLY is read here")
    fields, count, current = [], None, None
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            current = words[1]
            if current != "vertex" and count is None:
                raise ValueError(f"{path}: the vertex element must come first")
            if current == "vertex":
                count = int(words[2])
            elif count is not None:
                break  # vertices come first; later elements are not read
        elif words[:1] == ["property"] and current == "vertex":
            if words[1] == "list":
                raise ValueError(f"{path}: list properties on vertices are not supported")
            fields.append((words[2], _PLY_TYPES[words[1]]))
    if count is None:
        raise ValueError(f"{path}: no vertex element")
    body = np.frombuffer(data, dtype=np.dtype(fields), count=count, offset=end + len(b"end_header\n"))
    return {name: body[name].copy() for name in body.dtype.names}
