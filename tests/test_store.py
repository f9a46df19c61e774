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


def test_task_output_writes_every_chunk(tmp_path):
    """A chunk holding only the fill value is written too (ARRAY_CONFIG), by the task's
    handle as by the creating one, so which chunk files exist never depends on the handle."""
    from slscan.store import task_output
    with output_store(tmp_path / "s.zarr", "test") as w:
        w.create("a", (2, 8, 8), "float32", ("pose", "y", "x"), "1", chunks=(1, 8, 8))
        w.write("b", np.full((8, 8), np.nan, np.float32), ("y", "x"), "1")
        task_output(w.root.store.root)["a"][1] = np.nan          # the fill value
    chunks = sorted(p.relative_to(tmp_path / "s.zarr").as_posix()
                    for p in (tmp_path / "s.zarr").rglob("*") if p.is_file() and p.name != "zarr.json")
    assert "a/c/1/0/0" in chunks and "a/c/0/0/0" not in chunks
    assert any(c.startswith("b/c/") for c in chunks)
