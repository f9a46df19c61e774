"""Fuzzing the archive reader and the rig.yaml parser: a clean error or a valid result."""

import io
import tarfile
import zipfile

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slscan.archive import archive_problems, safe_extract
from slscan.errors import SlscanError
from slscan.images import read_gray
from slscan.rig import parse_rig

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10, 5000), st.floats(allow_nan=True),
                    st.text(max_size=8))
values = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=5),
                                                   st.dictionaries(st.text(max_size=10), c, max_size=5)),
                      max_leaves=20)
names = st.sampled_from(["white", "black", "x0", "x1", "x6", "x6i", "y0", "y3i", "x12", "q", ""])
rig_like = st.fixed_dictionaries({
    "format": st.sampled_from(["slscan-archive/1", "slscan-archive/2", 1]),
    "projector": st.fixed_dictionaries({"width": st.integers(-5, 5000), "height": st.integers(-5, 5000)}),
    "patterns": st.fixed_dictionaries({
        "kind": st.sampled_from(["graycode", "phase"]),
        "bits_x": st.integers(-2, 20), "bits_y": st.integers(-2, 20),
        "stripe_px_x": st.floats(-1, 100), "sequence": st.lists(names, max_size=12)}),
}, optional={"board": values, "turntable": values})


def _parse(text):
    try:
        rig = parse_rig(text)
    except SlscanError as e:
        assert str(e) and "\n" not in str(e).strip()
        return None
    assert rig["format"] == "slscan-archive/1"
    return rig


@SETTINGS
@given(st.text(max_size=300))
def test_rig_parser_any_text(text):
    _parse(text)


@SETTINGS
@given(st.one_of(values, rig_like))
def test_rig_parser_any_structure(obj):
    _parse(yaml.safe_dump(obj))


@SETTINGS
@given(st.binary(max_size=2000))
def test_image_reader_any_bytes(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("img") / "000.png"
    p.write_bytes(data)
    try:
        img = read_gray(p)
    except SlscanError as e:
        assert "000.png" in str(e)
    else:
        assert img.ndim == 2


entries = st.lists(st.tuples(st.text(st.characters(codec="ascii", exclude_characters="\0"), min_size=1, max_size=30),
                             st.binary(max_size=50)), max_size=6)


@SETTINGS
@given(entries, st.sampled_from(["zip", "tar"]))
def test_packed_reader_any_entries(tmp_path_factory, members, kind):
    d = tmp_path_factory.mktemp("pack")
    path = d / f"scan.{kind}"
    try:
        if kind == "zip":
            with zipfile.ZipFile(path, "w") as zf:
                for name, data in members:
                    zf.writestr(name, data)
        else:
            with tarfile.open(path, "w") as tf:
                for name, data in members:
                    info = tarfile.TarInfo(name)
                    info.size = len(data)
                    tf.addfile(info, io.BytesIO(data))
    except (ValueError, OSError, tarfile.TarError):
        return   # the writer itself refused the name; nothing to read
    dest = d / "out"
    try:
        root = safe_extract(path, dest)
    except SlscanError as e:
        assert str(e).startswith(str(path))
        assert not dest.exists()
    else:
        assert root.resolve().is_relative_to(dest.resolve())
        for p in dest.rglob("*"):
            assert p.resolve().is_relative_to(dest.resolve()) and not p.is_symlink()
    for p in archive_problems(path):
        assert isinstance(p, str) and p


@SETTINGS
@given(st.binary(max_size=3000))
def test_packed_reader_any_bytes(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("raw")
    for suffix in (".zip", ".tar", ".tar.gz"):
        path = d / f"scan{suffix}"
        path.write_bytes(data)
        for p in archive_problems(path):
            assert isinstance(p, str) and p
