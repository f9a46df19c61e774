"""Bad input and faults through the real command line: one clear line, nothing lost.

Every case: exit status != 0 (or, where noted, a warning and the rest processed), one line
naming what is wrong, no Python traceback, the input unchanged (hashed before and after),
and no output that looks complete when it is not. docs/FAULTS.md lists the same cases.
"""

import os
import resource
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zarr

from archive_factory import make_archive, tree_hash
from conftest import REPO, slscan


def run_fails(archive: Path, results: Path, *expect: str) -> str:
    """``slscan run`` must fail with one line containing every ``expect``; returns that line."""
    before = tree_hash(archive)
    r = slscan("run", archive, "--results", results, check=False)
    assert r.returncode != 0, r.stdout[-2000:]
    assert "Traceback" not in r.stdout + r.stderr, r.stdout[-3000:] + r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("slscan run")]
    assert len(lines) == 1, r.stderr[-3000:]
    for e in expect:
        assert e in lines[0], lines[0]
    assert tree_hash(archive) == before
    name = archive.name.split(".")[0]
    assert not (results / name / "report" / "index.html").exists()
    assert not list(results.rglob("*.tmp-*")), list(results.rglob("*.tmp-*"))
    return lines[0]


@pytest.fixture
def sim_copy(tiny_archive, tmp_path):
    """A private copy of the tiny simulated archive to break."""
    dst = tmp_path / "tiny"
    shutil.copytree(tiny_archive, dst)
    return dst


# -- frames ---------------------------------------------------------------------------------

@pytest.fixture
def small(tmp_path):
    return make_archive(tmp_path / "scan", poses=("pose00", "pose01"))


def test_missing_frame(small, tmp_path):
    (small / "poses/pose01/left/012.png").unlink()
    run_fails(small, tmp_path / "r", "frame 012 missing", "pose pose01, left camera")


def test_extra_frame(small, tmp_path):
    shutil.copy(small / "poses/pose00/right/000.png", small / "poses/pose00/right/030.png")
    run_fails(small, tmp_path / "r", "030.png: extra frame", "pose pose00, right camera")


def test_frame_count_differs_from_sequence(small, tmp_path):
    rig = yaml.safe_load((small / "rig.yaml").read_text())
    rig["patterns"]["sequence"] = rig["patterns"]["sequence"][:-2]
    rig["patterns"]["bits_y"] = 7
    (small / "rig.yaml").write_text(yaml.safe_dump(rig))
    run_fails(small, tmp_path / "r", "extra frame", "the sequence has only 28 patterns")


def test_frame_of_another_size(small, tmp_path):
    cv2.imwrite(str(small / "poses/pose01/right/005.png"), np.zeros((30, 50), np.uint8))
    run_fails(small, tmp_path / "r", "005.png", "size 50 x 30 differs", "pose pose01, right camera")


@pytest.mark.parametrize("damage,expect", [
    (lambda p: p.write_bytes(b""), "empty file (0 bytes)"),
    (lambda p: p.write_bytes(p.read_bytes()[:200]), "truncated"),
    (lambda p: p.write_text("not an image"), "not a readable image"),
])
def test_broken_frame_file(small, tmp_path, damage, expect):
    damage(small / "poses/pose00/left/003.png")
    run_fails(small, tmp_path / "r", "003.png", expect, "pose pose00, left camera")


def test_16bit_and_colour_frames_are_accepted(sim_copy, tmp_path):
    from slscan.steps import decode, ingest
    for p in (sim_copy / "poses" / "pose00").rglob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), img.astype(np.uint16) * 257)
    for p in (sim_copy / "poses" / "pose01").rglob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        p.unlink()
        cv2.imwrite(str(p.with_suffix(".png")), cv2.merge([img, img, img]))
    # one pose 16-bit, the other colour: each camera must then be one bit depth
    with pytest.raises(Exception, match="8-bit frame in a 16-bit archive"):
        ingest.run({"archive": sim_copy}, {"store": tmp_path / "i.zarr"}, {})
    for p in (sim_copy / "poses" / "pose01").rglob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(p), cv2.merge([img, img, img]).astype(np.uint16) * 257)
    ingest.run({"archive": sim_copy}, {"store": tmp_path / "i.zarr"}, {})
    decode.run({"ingest": tmp_path / "i.zarr"}, {"store": tmp_path / "d.zarr"}, {})
    d = zarr.open_group(str(tmp_path / "d.zarr"), mode="r")
    assert d["left/white"].dtype == np.uint16
    assert np.mean(d["left/reason"][0] == 0) > 0.15       # the part decodes


# -- rig.yaml --------------------------------------------------------------------------------

RIG_CASES = {
    "missing": (None, "rig.yaml is missing"),
    "not yaml": ("format: [oops", "not valid YAML"),
    "missing keys": ("format: slscan-archive/1\nprojector: {width: 854}\n", "'height' is a required property"),
    "unknown pattern": ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\n"
                        "patterns: {kind: graycode, bits_x: 7, sequence: [white, x0, z1]}\n", "unknown pattern name 'z1'"),
    "bits too few": ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\n"
                     "patterns: {kind: graycode, bits_x: 6, stripe_px_x: 7, sequence: [x0]}\n", "codes only 448"),
    "duplicate names": ("format: slscan-archive/1\nprojector: {width: 854, height: 480}\n"
                        "patterns: {kind: graycode, bits_x: 7, sequence: [x0, x1, x1]}\n", "'x1' appears twice"),
}


@pytest.mark.parametrize("case", list(RIG_CASES))
def test_bad_rig_yaml(small, tmp_path, case):
    text, expect = RIG_CASES[case]
    if text is None:
        (small / "rig.yaml").unlink()
    else:
        (small / "rig.yaml").write_text(text)
    run_fails(small, tmp_path / "r", "rig.yaml", expect)


# -- calibration -------------------------------------------------------------------------------

def test_no_board_anywhere(sim_copy, tmp_path):
    for p in (sim_copy / "calib").rglob("*.png"):
        cv2.imwrite(str(p), np.full(cv2.imread(str(p), 0).shape, 128, np.uint8))
    run_fails(sim_copy, tmp_path / "r", "no checkerboard", "board views")


def test_too_few_views(sim_copy, tmp_path):
    names = sorted(p.name for p in (sim_copy / "calib" / "left").glob("*.png"))
    for cam in ("left", "right"):
        for n in names[2:]:
            (sim_copy / "calib" / cam / n).unlink()
    run_fails(sim_copy, tmp_path / "r", "view")


def test_board_spec_wrong(sim_copy, tmp_path):
    rig = yaml.safe_load((sim_copy / "rig.yaml").read_text())
    rig["board"]["inner_corners"] = [7, 5]
    (sim_copy / "rig.yaml").write_text(yaml.safe_dump(rig))
    run_fails(sim_copy, tmp_path / "r", "inner_corners [7, 5] is smaller than the board")


def test_calibration_file_with_wrong_shapes(sim_copy, tmp_path):
    shutil.rmtree(sim_copy / "calib")
    (sim_copy / "calib").mkdir()
    fs = cv2.FileStorage(str(sim_copy / "calib" / "calibration.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", np.eye(3)[:2])
    fs.write("D1", np.zeros(5)); fs.write("M2", np.eye(3)); fs.write("D2", np.zeros(5))
    fs.write("R", np.eye(3)); fs.write("T", np.array([-120.0, 0, 0]))
    fs.release()
    run_fails(sim_copy, tmp_path / "r", "calibration.yml", "M1")


# -- poses that fail, cameras swapped ---------------------------------------------------------------

@pytest.mark.parametrize("level,why,pose", [(0, "all dark", 1), (255, "saturated", 1), (0, "all dark", 0)])
def test_dark_or_saturated_pose_fails_alone(sim_copy, tmp_path, level, why, pose):
    """A failed first pose also tells decode nothing of the stripes' width: the next does."""
    bad, good = f"pose{pose:02d}", f"pose{1 - pose:02d}"
    for p in (sim_copy / "poses" / bad).rglob("*.png"):
        cv2.imwrite(str(p), np.full(cv2.imread(str(p), 0).shape, level, np.uint8))
    before = tree_hash(sim_copy)
    r = slscan("run", sim_copy, "--results", tmp_path / "r", check=False)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "Traceback" not in r.stdout + r.stderr
    warn = [ln for ln in (r.stdout + r.stderr).splitlines() if bad in ln and "failed" in ln]
    assert warn and why in warn[0], r.stdout[-3000:]
    out = tmp_path / "r" / "tiny"
    assert (out / "clouds" / f"{good}.ply").is_file() and not (out / "clouds" / f"{bad}.ply").exists()
    assert (out / "report" / "index.html").is_file()
    levels = zarr.open_group(out / "work" / "decode.zarr", mode="r").attrs["code_levels"]
    assert {ax: lv["pose"] for ax, lv in levels.items()} == {"x": 1 - pose, "y": 1 - pose}, levels
    assert all(lv["stripe_px"] > 1.25 for lv in levels.values()), levels
    assert tree_hash(sim_copy) == before


def test_a_turntable_that_did_not_turn_is_said(sim_copy, tmp_path):
    """The same view twice (pose01 a copy of pose00: a stalled turntable, a folder copied
    twice): no turntable to register them by (registration used to stop with an internal
    error there); the run finishes with pose00's model and says why pose01 is not in it."""
    shutil.rmtree(sim_copy / "poses" / "pose01")
    shutil.copytree(sim_copy / "poses" / "pose00", sim_copy / "poses" / "pose01")
    r = slscan("run", sim_copy, "--results", tmp_path / "r", check=False)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "Traceback" not in out and "internal error" not in out, out[-3000:]
    warn = [ln for ln in out.splitlines() if "pose pose01 left out of the merged model" in ln]
    assert warn and "the poses did not turn" in warn[0], out[-3000:]
    res = tmp_path / "r" / "tiny"
    assert (res / "merged.ply").is_file() and (res / "merged_mesh.ply").is_file(), sorted(res.iterdir())
    assert "the poses did not turn" in (res / "report" / "index.html").read_text()


def test_overexposed_pose_is_said_and_its_lost_pixels_say_why(sim_copy, tmp_path):
    """Twice the light on one pose clips the lit pattern beside many stripe boundaries: the
    pose still measures what it can; the log and the report say that the exposure costs
    depth, and the match reasons say 'stripe boundaries not located', not 'no match'."""
    import zarr
    from slscan import reasons
    for p in (sim_copy / "poses" / "pose01").rglob("*.png"):
        img = cv2.imread(str(p), 0).astype(np.float32)
        cv2.imwrite(str(p), np.clip(2.0 * img, 0, 255).astype(np.uint8))
    r = slscan("run", sim_copy, "--results", tmp_path / "r", check=False)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    warn = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith("WARNING") and "overexposed" in ln]
    assert len(warn) == 1 and "pose pose01" in warn[0] and "1 of 2 poses" in warn[0], warn
    out = tmp_path / "r" / "tiny"
    html = (out / "report" / "index.html").read_text()
    assert "Overexposed: clipping leaves" in html and "of the lit pixels of pose pose01 (" in html
    assert html.count("Overexposed: clipping leaves") == 2     # the summary and pose01's section
    dec = zarr.open_group(str(out / "work" / "decode.zarr"), mode="r")
    shares = [s["left"]["quality"]["overexposed_fraction_of_lit"] for s in dec.attrs["pose_summary"]]
    assert shares[0] < 0.01 and shares[1] > 0.15, shares
    fine = zarr.open_group(str(out / "work" / "match_fine.zarr"), mode="r")
    lost = [int(np.count_nonzero(fine["reason"][i] == reasons.NO_COORD)) for i in range(2)]
    assert lost[1] > 5 * max(lost[0], 100), lost
    assert (out / "clouds" / "pose01.ply").is_file()


def test_swapped_cameras_are_reported(sim_copy, tmp_path):
    for pose in ("pose00", "pose01"):
        d = sim_copy / "poses" / pose
        os.rename(d / "left", d / "tmp")
        os.rename(d / "right", d / "left")
        os.rename(d / "tmp", d / "right")
    run_fails(sim_copy, tmp_path / "r", "epipolar check", "swapped")


# -- packed archives ---------------------------------------------------------------------------

def _zip(path, entries):
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return path


@pytest.mark.parametrize("entry,expect", [("scan/../../escape.txt", "escapes the extraction folder"),
                                          ("/abs/escape.txt", "absolute path")])
def test_zip_entry_escaping_is_refused(tmp_path, entry, expect):
    z = _zip(tmp_path / "scan.zip", [("scan/rig.yaml", "format: x"), (entry, "x")])
    run_fails(z, tmp_path / "r", expect)
    assert not (tmp_path / "r" / "scan" / "work" / "archive").exists()
    assert not list(tmp_path.rglob("escape.txt"))


def test_tar_symlink_is_refused(tmp_path):
    t = tmp_path / "scan.tar"
    with tarfile.open(t, "w") as tf:
        info = tarfile.TarInfo("scan/rig.yaml")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tf.addfile(info)
    run_fails(t, tmp_path / "r", "is a link")
    assert not (tmp_path / "r" / "scan" / "work" / "archive").exists()


def test_huge_declared_size_is_refused(tmp_path):
    # a zip's central directory may declare any size; 17 entries of 4 GiB each exceed the
    # 64 GiB bound, and the check adds declared sizes before extracting anything
    z = tmp_path / "scan.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for k in range(17):
            zf.writestr(f"scan/blob{k:02d}.bin", b"x")
    data = bytearray(z.read_bytes())
    pos = data.find(b"PK\x01\x02")
    while pos >= 0:                       # central directory headers: size at offset 24
        data[pos + 24:pos + 28] = (0xFFFFFFFE).to_bytes(4, "little")
        pos = data.find(b"PK\x01\x02", pos + 4)
    z.write_bytes(bytes(data))
    run_fails(z, tmp_path / "r", "declares more than 64 GiB")
    assert not (tmp_path / "r" / "scan" / "work" / "archive").exists()


# -- killed stage, full disk ---------------------------------------------------------------------

def test_write_failing_part_way_leaves_no_store(tiny_results, tmp_path):
    """A write that fails part-way (file size limit: the same failure path as a full disk)."""
    out = tmp_path / "decode.zarr"
    cmd = [sys.executable, str(REPO / "stages" / "decode.py"), "--ingest",
           str(tiny_results / "work" / "ingest.zarr"), "--store", str(out)]

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    r = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=limit, timeout=600)
    assert r.returncode == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "File too large" in r.stderr
    assert not out.exists() and not list(tmp_path.glob("*.tmp-*"))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ref = zarr.open_group(str(tiny_results / "work" / "decode.zarr"), mode="r").attrs["content_digest"]
    assert zarr.open_group(str(out), mode="r").attrs["content_digest"] == ref
