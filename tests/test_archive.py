import io
import os
import tarfile
import zipfile

import cv2
import numpy as np
import pytest

from archive_factory import make_archive, tree_hash
from slscan.archive import archive_problems, open_archive, safe_extract
from slscan.errors import SlscanError
from slscan.images import read_gray


@pytest.fixture
def arch(tmp_path):
    return make_archive(tmp_path / "scan", poses=("pose00", "pose01"))


def test_valid_archive_opens(arch):
    assert archive_problems(arch) == []
    a = open_archive(arch)
    assert a.name == "scan" and a.poses == ["pose00", "pose01"]
    assert len(a.frame_paths("pose01", "right")) == 30
    assert list(a.calib_views["left"]) == ["v00"]


def _one(problems, text):
    assert len(problems) == 1, problems
    assert text in problems[0], problems[0]
    return problems[0]


def test_missing_frame(arch):
    os.remove(arch / "poses/pose01/left/007.png")
    msg = _one(archive_problems(arch), "frame 007 missing")
    assert "pose pose01, left camera" in msg and "'x1'" in msg


def test_extra_frame(arch):
    (arch / "poses/pose00/right/030.png").write_bytes((arch / "poses/pose00/right/000.png").read_bytes())
    _one(archive_problems(arch), "extra frame")


def test_frame_of_another_size(arch):
    cv2.imwrite(str(arch / "poses/pose01/right/003.png"), np.zeros((40, 60), np.uint8))
    msg = _one(archive_problems(arch), "size 60 x 40 differs")
    assert "003.png" in msg


def test_zero_byte_and_truncated_png(arch):
    (arch / "poses/pose00/left/004.png").write_bytes(b"")
    data = (arch / "poses/pose00/left/005.png").read_bytes()
    (arch / "poses/pose00/left/005.png").write_bytes(data[: len(data) // 2])
    problems = archive_problems(arch)
    assert any("004.png: empty file" in p for p in problems)
    assert any("005.png" in p and ("truncated" in p or "not a readable" in p) for p in problems)


def test_non_image_file(arch):
    (arch / "poses/pose00/left/002.png").write_text("hello")
    _one(archive_problems(arch), "not a readable image")


def test_hidden_files_of_a_mac_copy_are_ignored(arch):
    """.DS_Store and AppleDouble ``._*`` files (a copy made on macOS) are not frames, views or
    poses; a file the user put there still is a problem."""
    appledouble = b"\x00\x05\x16\x07" + bytes(60)          # not an image
    for folder in ("", "poses", "poses/pose00", "poses/pose00/left", "calib/left"):
        (arch / folder / ".DS_Store").write_bytes(bytes(16))
    (arch / "poses/pose00/left/._000.png").write_bytes(appledouble)
    (arch / "calib/left/._v00.png").write_bytes(appledouble)
    (arch / "poses/.Trashes").mkdir()
    assert archive_problems(arch) == []
    a = open_archive(arch)
    assert a.poses == ["pose00", "pose01"] and list(a.calib_views["left"]) == ["v00"]
    assert len(a.frame_paths("pose00", "left")) == 30
    (arch / "poses/pose00/left/notes.txt").write_text("exposure 20 ms")
    _one(archive_problems(arch), "notes.txt: not a frame")


def test_16bit_and_colour_frames_accepted(tmp_path):
    p16 = tmp_path / "a.png"
    cv2.imwrite(str(p16), (np.arange(64 * 48).reshape(48, 64) * 20).astype(np.uint16))
    assert read_gray(p16).dtype == np.uint16
    pc = tmp_path / "c.jpg"
    cv2.imwrite(str(pc), np.full((48, 64, 3), (10, 200, 30), np.uint8))
    g = read_gray(pc)
    assert g.shape == (48, 64) and g.dtype == np.uint8


@pytest.mark.parametrize("text,msg", [
    (None, "rig.yaml is missing"),
    ("format: [unclosed", "not valid YAML"),
    ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\n", "'patterns' is a required property"),
    ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\npatterns: {kind: graycode, bits_x: 7, sequence: [white, x7]}\n", "uses bit 7"),
    ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\npatterns: {kind: graycode, bits_x: 7, sequence: [white, q1]}\n", "unknown pattern"),
    ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\npatterns: {kind: graycode, bits_x: 5, stripe_px_x: 7, sequence: [x0]}\n", "codes only 224"),
    ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\npatterns: {kind: graycode, bits_x: 7, sequence: [x0, x1, x0]}\n", "appears twice"),
    ("format: slscan-archive/2\nprojector: {width: 854, height: 480}\npatterns: {kind: graycode, sequence: [x0]}\n", "format"),
])
def test_rig_yaml_problems(arch, text, msg):
    if text is None:
        os.remove(arch / "rig.yaml")
    else:
        (arch / "rig.yaml").write_text(text)
    problems = archive_problems(arch)
    assert problems and msg in problems[0], problems
    assert "rig.yaml" in problems[0]
    with pytest.raises(SlscanError, match="rig.yaml"):
        open_archive(arch)


def test_zip_and_tar_roundtrip(arch, tmp_path):
    z = tmp_path / "scan.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for p in arch.rglob("*"):
            zf.write(p, "scan/" + str(p.relative_to(arch)))
    t = tmp_path / "scan.tar.gz"
    with tarfile.open(t, "w:gz") as tf:
        tf.add(arch, "scan")
    for packed in (z, t):
        assert archive_problems(packed) == []
        a = open_archive(packed, extract_to=tmp_path / f"x-{packed.name}")
        assert a.name == "scan" and a.poses == ["pose00", "pose01"]
    # macOS's "Compress" adds __MACOSX/ (AppleDouble files) and .DS_Store beside the folder
    mac = tmp_path / "mac.zip"
    with zipfile.ZipFile(mac, "w") as zf:
        for p in arch.rglob("*"):
            zf.write(p, "scan/" + str(p.relative_to(arch)))
        zf.writestr("__MACOSX/scan/._rig.yaml", b"\x00\x05\x16\x07" + bytes(60))
        zf.writestr(".DS_Store", bytes(16))
    assert archive_problems(mac) == []
    a = open_archive(mac, extract_to=tmp_path / "x-mac")
    assert a.root.name == "scan" and a.poses == ["pose00", "pose01"]


def _zip_with(tmp_path, name, data=b"x"):
    z = tmp_path / "evil.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr(name, data)
    return z


@pytest.mark.parametrize("entry,msg", [("../escape.txt", "escapes"), ("/etc/evil", "absolute"),
                                       ("a/../../b", "escapes")])
def test_zip_escape_refused_before_writing(tmp_path, entry, msg):
    z = _zip_with(tmp_path, entry)
    dest = tmp_path / "out"
    with pytest.raises(SlscanError, match=msg):
        safe_extract(z, dest)
    assert not dest.exists() and not (tmp_path / "escape.txt").exists()


def test_tar_symlink_refused(tmp_path):
    t = tmp_path / "evil.tar"
    with tarfile.open(t, "w") as tf:
        info = tarfile.TarInfo("scan/link")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tf.addfile(info)
    with pytest.raises(SlscanError, match="link"):
        safe_extract(t, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_zip_symlink_refused(tmp_path):
    z = tmp_path / "evil.zip"
    with zipfile.ZipFile(z, "w") as zf:
        info = zipfile.ZipInfo("scan/link")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(SlscanError, match="link"):
        safe_extract(z, tmp_path / "out")


def test_huge_declared_size_refused(tmp_path, monkeypatch):
    import slscan.archive as A
    monkeypatch.setattr(A, "MAX_UNPACKED_BYTES", 1000)
    t = tmp_path / "big.tar"
    with tarfile.open(t, "w") as tf:
        info = tarfile.TarInfo("scan/big.bin")
        info.size = 5000
        tf.addfile(info, io.BytesIO(b"\0" * 5000))
    with pytest.raises(SlscanError, match="declares more than"):
        safe_extract(t, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_validation_leaves_input_unchanged(arch):
    before = tree_hash(arch)
    os.remove(arch / "poses/pose00/left/001.png")
    mid = tree_hash(arch)
    archive_problems(arch)
    assert tree_hash(arch) == mid != before
