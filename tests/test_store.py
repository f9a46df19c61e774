import numpy as np
import pytest

from slscan.errors import SlscanError
from slscan.store import content_digest, open_store, output_store


def test_store_records_provenance(tmp_path):
    src = tmp_path / "in.bin"
    src.write_bytes(b"abc")
    with output_store(tmp_path / "s.zarr", "demo", {"k": 1.5}, {"src": src}, attrs={"poses": ["p0"]}) as w:
        w.write("a/b", np.arange(6, dtype=np.float32).reshape(2, 3), ("y", "x"), "mm", description="d")
    g = open_store(tmp_path / "s.zarr", "demo")
    assert g.attrs["parameters"] == {"k": 1.5}
    assert g.attrs["inputs"]["src"]["digest"] == content_digest(src)
    a = g["a/b"]
    assert a.attrs["_ARRAY_DIMENSIONS"] == ["y", "x"] and a.attrs["units"] == "mm"
    assert tuple(a.metadata.dimension_names) == ("y", "x")
    assert g.attrs["content_digest"] == content_digest(tmp_path / "s.zarr")


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with output_store(tmp_path / "s.zarr", "demo") as w:
            w.write("a", np.zeros(3), ("x",), "1")
            raise RuntimeError("boom")
    assert not any(tmp_path.iterdir())
    with pytest.raises(SlscanError, match="no finished store"):
        open_store(tmp_path / "s.zarr")


def test_same_data_same_bytes(tmp_path):
    for n in ("a.zarr", "b.zarr"):
        with output_store(tmp_path / n, "demo", {"x": 1}) as w:
            w.write("v", np.linspace(0, 1, 1000, dtype=np.float32).reshape(10, 100), ("y", "x"), "1")
    assert open_store(tmp_path / "a.zarr").attrs["content_digest"] == open_store(tmp_path / "b.zarr").attrs["content_digest"]


def test_wrong_stage_is_named(tmp_path):
    with output_store(tmp_path / "s.zarr", "decode") as w:
        w.write("v", np.zeros(2), ("x",), "1")
    with pytest.raises(SlscanError, match="expected the output of stage 'fill'"):
        open_store(tmp_path / "s.zarr", "fill")
