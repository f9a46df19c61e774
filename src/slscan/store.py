"""Zarr v3 stores with provenance, written atomically.

Every stage writes one store (a folder). It is built under a temporary name beside the
final one and renamed into place only when complete, so a killed or failed stage never
leaves a store that looks finished. The root group records the stage, its version, the
parameters, the digests of its inputs and a digest of its own content; every array
records its dimension names (``_ARRAY_DIMENSIONS`` for xarray, and zarr's own
``dimension_names``) and units.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from . import __version__
from .errors import SlscanError

STORE_FORMAT = "slscan-store/1"
# lz4 through blosc: a stage writes and reads ~1 GB of maps per pose at paper resolution, and
# lz4 encodes ~4x faster than zstd level 3 for ~10-30 % more bytes (bench/pipeline.py).
# Byte shuffle groups the bytes of multi-byte values (floats, int16) by significance. Of
# 1-byte values, gray levels (frames, white; units DN) compress to half the bytes with the
# bit shuffle; codes and flags (reasons, masks) are long runs of one value, which lz4 packs
# as well unshuffled. Blosc's bit shuffle has no SIMD path for an odd element size: on a
# paper-size reason map it made the write ~6x and the read ~12x slower, for the same size,
# and 8-bit gray levels are shuffled as pairs of pixels (typesize 2: frames 4 % larger,
# read ~20 % faster than as single bytes).
_COMPRESSORS = {"wide": BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
                "gray": BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle", typesize=2),
                "codes": BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")}
GRAY_UNITS = "DN"


# Every chunk is written, even one that holds only the fill value: zarr's test for that
# compares each chunk with the fill value (on a paper-size map it made the write ~3x
# slower), and reading a chunk that was left out builds it afresh (~5x slower than
# decompressing it); such chunks compress to a few bytes. zarr keeps this setting out of
# the metadata, and it decides which chunk files exist, i.e. the store's bytes: every
# handle that writes gets it from here (:func:`task_output`, :meth:`StoreWriter.create`).
ARRAY_CONFIG = {"write_empty_chunks": True}


class _TaskOutput:
    def __init__(self, path):
        self._group = zarr.open_group(str(path), mode="r+")

    def __getitem__(self, name: str) -> zarr.Array:
        return self._group[name].with_config(ARRAY_CONFIG)


def task_output(path) -> _TaskOutput:
    """A stage's temporary store, opened by one task to write its part of the arrays:
    ``task_output(tmp)[name][index] = data`` (with :data:`ARRAY_CONFIG`)."""
    return _TaskOutput(path)


def compressor_for(dtype, units: str = "") -> BloscCodec:
    """The codec of an array of ``dtype`` and ``units`` (every store uses these, so reruns
    match byte for byte): 1-byte arrays in :data:`GRAY_UNITS` are gray levels, other 1-byte
    arrays codes or flags."""
    if np.dtype(dtype).itemsize > 1:
        return _COMPRESSORS["wide"]
    return _COMPRESSORS["gray" if units == GRAY_UNITS else "codes"]


def jsonable(obj):
    """Attrs stay JSON: numpy scalars and arrays become plain numbers and lists."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def content_digest(path) -> str:
    """sha256 of a file; of a folder, sha256 over every file's relative name and sha256.

    The files are hashed on all cores (hashlib releases the GIL), in name order. The root
    ``zarr.json`` of a store is left out so that the digest can be stored in it.
    """
    path = Path(path)
    if path.is_file():
        return _file_sha256(path).hex()
    names = [rel for rel in (f.relative_to(path).as_posix()
                             for f in sorted(p for p in path.rglob("*") if p.is_file())) if rel != "zarr.json"]
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        digests = list(pool.map(_file_sha256, (path / rel for rel in names)))
    h = hashlib.sha256()
    for rel, d in zip(names, digests):
        h.update(rel.encode() + b"\0" + d)
    return h.hexdigest()


def _file_sha256(path: Path) -> bytes:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.digest()


def store_digest(path) -> str:
    """The content digest a finished store recorded about itself."""
    return open_store(path).attrs["content_digest"]


class StoreWriter:
    """Builds one stage's store; see :func:`output_store`."""

    def __init__(self, root: zarr.Group, stage: str):
        self.root = root
        self.stage = stage

    def set_attrs(self, **attrs) -> None:
        """Add root attributes (made JSON-safe: lists, plain numbers, None for NaN)."""
        # one metadata write: zarr's attrs.update() rewrites zarr.json once per key
        self.root.update_attributes(jsonable(attrs))

    def create(self, name: str, shape, dtype, dims, units: str, chunks=None,
               fill_value=None, attrs: dict | None = None, description: str = ""):
        """Create an array to be filled part by part (e.g. one pose per dask task)."""
        shape = tuple(int(s) for s in shape)
        if len(dims) != len(shape):
            raise ValueError(f"{name}: dims {dims} do not match shape {shape}")
        if chunks is None:
            chunks = default_chunks(shape, np.dtype(dtype))
        # the attributes go in with the metadata: set afterwards, each update rewrote the
        # array's zarr.json (~5 ms an array, in the serial start of every stage)
        return self.root.create_array(
            name, shape=shape, dtype=dtype, chunks=tuple(int(c) for c in chunks),
            compressors=[compressor_for(dtype, units)], dimension_names=list(dims),
            fill_value=fill_value if fill_value is not None else _default_fill(dtype),
            config=ARRAY_CONFIG, attributes=jsonable({
                "_ARRAY_DIMENSIONS": list(dims), "units": units, "stage": self.stage,
                "version": __version__, "description": description, **(attrs or {}),
            }),
        )

    def write(self, name: str, data, dims, units: str, chunks=None, attrs: dict | None = None,
              description: str = ""):
        """Create an array and write ``data`` (a numpy array) into it at once."""
        data = np.asarray(data)
        a = self.create(name, data.shape, data.dtype, dims, units, chunks, attrs=attrs,
                        description=description)
        a[...] = data
        return a


def _default_fill(dtype):
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return np.nan
    if dt.kind == "b":
        return False
    return 0


def default_chunks(shape, dtype) -> tuple:
    """One chunk per leading index (pose, frame) and bands of ~4 MB over the image rows."""
    shape = tuple(shape)
    if len(shape) < 2:
        return shape or (1,)
    if len(shape) == 2 and shape[0] < 64:
        return shape
    # image-like: (..., y, x[, c])
    img_axes = 2 if shape[-1] > 8 else 3
    lead = len(shape) - img_axes
    row_bytes = int(np.prod(shape[lead + 1:])) * np.dtype(dtype).itemsize
    rows = max(1, min(shape[lead], (4 << 20) // max(row_bytes, 1)))
    return (1,) * lead + (rows,) + tuple(shape[lead + 1:])


@contextmanager
def output_store(path, stage: str, params: dict | None = None, inputs: dict | None = None,
                 attrs: dict | None = None):
    """Write a stage's store atomically.

    Parameters
    ----------
    path : path-like
        Final store folder (``*.zarr``). Replaced only once the block finishes cleanly.
    stage : str
        Stage name, recorded with the package version.
    params : dict
        The stage's parameters (JSON-able), recorded so a store says how it was made.
    inputs : dict of str -> path
        Named inputs; each is recorded with its content digest.
    attrs : dict
        Further root attributes (JSON-able).

    Yields
    ------
    StoreWriter
    """
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    path.parent.mkdir(parents=True, exist_ok=True)
    root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    writer = StoreWriter(root, stage)
    try:
        yield writer
        recorded_inputs = {}
        for k, p in (inputs or {}).items():
            recorded_inputs[k] = {"path": Path(p).name, "digest": input_digest(p)}
        # the digest leaves the root zarr.json out, so it can go in with the rest: one write
        writer.set_attrs(**{
            "format": STORE_FORMAT, "stage": stage, "version": __version__,
            "parameters": params or {}, "inputs": recorded_inputs, **(attrs or {}),
            "content_digest": content_digest(tmp),
        })
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def output_folder(path):
    """Fill a plain folder (PLY clouds, a report) under a temporary name; rename it into place
    only when the block finishes cleanly.

    Yields
    ------
    Path
        The temporary folder to write into.
    """
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def input_digest(p) -> str:
    """Digest of an input: a finished store's recorded digest, else the file(s) content."""
    p = Path(p)
    if (p / "zarr.json").is_file():
        try:
            return store_digest(p)
        except SlscanError:   # a zarr folder that is no finished slscan store: hash its files
            pass
    return content_digest(p)


def open_store(path, stage: str | None = None) -> zarr.Group:
    """Open a finished store read-only; a clear error when it is missing or unfinished."""
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise SlscanError(f"{path}: no finished store here (run the stage that makes it first)")
    g = zarr.open_group(str(path), mode="r")
    if g.attrs.get("format") != STORE_FORMAT or "content_digest" not in g.attrs:
        raise SlscanError(f"{path}: not a finished slscan store")
    if stage is not None and g.attrs.get("stage") != stage:
        raise SlscanError(f"{path}: expected the output of stage {stage!r}, found {g.attrs.get('stage')!r}")
    return g


def dumps_params(params: dict) -> str:
    """Canonical JSON of a parameter dict (stable key order, for rerun triggers)."""
    return json.dumps(jsonable(params), sort_keys=True, separators=(",", ":"))
