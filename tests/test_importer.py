"""The OpenCV structured_light importer on the real GSoC statue capture, and self-calibration."""


import numpy as np
import pytest

from slscan.archive import archive_problems, open_archive
from slscan.calibfile import read_calibration_file
from slscan.decode import decode
from slscan.evaluate_real import plane_noise
from slscan.images import read_gray
from slscan.importers.opencv import import_opencv
from slscan.patterns import opencv_pattern_set
from slscan.selfcal import refine_if_needed

from conftest import REAL as _REAL

REAL = _REAL / "statue_front"


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "statue_front"
    res = import_opencv(REAL / "images_statue_front_side.yaml", REAL / "calibrationParameters.yml",
                        (1280, 800), out)
    return out, res


def test_import_writes_a_valid_archive_with_cam2_left(imported):
    out, res = imported
    assert archive_problems(out) == []
    assert (res["left"], res["right"]) == ("cam2", "cam1")
    assert "needs refining" in res["why"] and not res["calibration_fits"]
    # the archive holds the originals in order: frame 0 of its left camera is cam2's first image
    np.testing.assert_array_equal(read_gray(out / "poses/pose00/left/000.jpg"),
                                  read_gray(REAL / "statue_front_side/pattern_cam2_im1.jpg"))


def test_refined_calibration_passes_the_epipolar_check(imported):
    out, _ = imported
    arc = open_archive(out)
    pset = opencv_pattern_set(1280, 800)
    assert arc.pset.sequence == pset.sequence
    maps = [decode(np.stack([read_gray(p) for p in arc.frame_paths("pose00", cam)]), pset)
            for cam in ("left", "right")]
    calib = read_calibration_file(out / "calib/calibration.yml")
    refined, rep = refine_if_needed(calib, [tuple(maps)], pset, mode="auto")
    assert not rep["check_before"][0]["ok"] and rep["check_before"][0]["rms_row_px"] > 5
    assert rep["status"] == "refined", rep["reason"]
    assert rep["check_after"][0]["ok"]
    assert rep["check_after"][0]["rms_row_px"] <= 0.5
    assert np.linalg.norm(refined["T"]) == pytest.approx(np.linalg.norm(calib["T"]), rel=1e-9)
    # refining what now fits is not needed
    again, rep2 = refine_if_needed(refined, [tuple(maps)], pset, mode="auto")
    assert rep2["status"] == "not needed" and again is refined


def test_plane_noise_of_a_noisy_plane():
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:90, 0:90].astype(float)
    z = 500 + 0.3 * x - 0.2 * y
    pts = np.stack([x, y, z + rng.normal(0, 0.1, z.shape)], -1)
    pts[:9, :9] = np.nan                        # one tile without points
    res = plane_noise(pts, window=9, min_valid=0.9)
    assert res["n_windows"] == 99
    # 81 points, 3 plane parameters: the residual RMS is sigma * sqrt(78 / 81)
    assert res["median_mm"] == pytest.approx(0.1 * np.sqrt(78 / 81), rel=0.1)


@pytest.fixture(scope="module")
def two_sizes(tmp_path_factory):
    """A simulated rig of two sizes (320 x 240 left, 240 x 180 right) projecting OpenCV's
    GrayCodePattern order for an 854 x 480 projector (10 + 9 bits): its frames as OpenCV image
    lists, in either order, and its true calibration as a file recording both sizes."""
    import cv2
    import zarr

    from slscan.calibfile import write_calibration_file
    from slscan.rig import load_rig
    from slscan.sim import simulate

    root = tmp_path_factory.mktemp("two_sizes")
    sim = simulate(root / "sim", {"width": 320, "height": 240, "right_scale": 0.75, "poses": 1,
                                  "board_views": 0, "bits": [10, 9]})
    sequence = load_rig(sim / "rig.yaml")["patterns"]["sequence"]
    order = [sequence.index(name) for name in opencv_pattern_set(854, 480).sequence]
    files = {cam: [sim / "poses" / "pose00" / cam / f"{i:03d}.png" for i in order] for cam in ("left", "right")}
    lists = {}
    for name, (cam1, cam2) in (("in_order", ("left", "right")), ("swapped", ("right", "left"))):
        fs = cv2.FileStorage(str(root / f"{name}.yaml"), cv2.FILE_STORAGE_WRITE)
        for key, cam in (("cam1", cam1), ("cam2", cam2)):
            fs.startWriteStruct(key, cv2.FileNode_SEQ)
            for f in files[cam]:
                fs.write("", str(f))
            fs.endWriteStruct()
        fs.release()
        lists[name] = root / f"{name}.yaml"
    t = zarr.open_group(str(sim) + ".truth/truth.zarr", mode="r").attrs
    calib = {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")}
    calib.update(image_size=tuple(t["image_size"]), image_size_right=tuple(t["image_size_right"]))
    write_calibration_file(root / "calibration.yml", calib)
    fs = cv2.FileStorage(str(root / "unsized.yml"), cv2.FILE_STORAGE_WRITE)   # OpenCV's sample keys
    for key, name in (("M1", "K1"), ("D1", "D1"), ("M2", "K2"), ("D2", "D2"), ("R", "R"), ("T", "T")):
        fs.write(key, calib[name])
    fs.release()
    return root, lists, calib


def test_image_lists_of_two_sizes_are_paired_by_their_sizes(two_sizes):
    """Whichever list comes first, the sizes pair them and the epipolar check agrees; the
    archive's left camera is the calibration's. A file that records no sizes is tried both
    ways round, and the epipolar check picks the pairing."""
    root, lists, _ = two_sizes
    for file, why in (("calibration.yml", "the only pairing whose image sizes fit"),
                      ("unsized.yml", "only this pairing passes the epipolar check")):
        for name, left in (("in_order", "cam1"), ("swapped", "cam2")):
            out = root / f"archive_{name}_{file[:-4]}"
            res = import_opencv(lists[name], root / file, (854, 480), out)
            assert (res["left"], res["right"]) == (left, "cam2" if left == "cam1" else "cam1")
            assert why in res["why"] and res["calibration_fits"], res["why"]
            assert archive_problems(out) == []
            assert read_gray(out / "poses/pose00/left/000.png").shape == (240, 320)
            assert read_gray(out / "poses/pose00/right/000.png").shape == (180, 240)
            written = read_calibration_file(out / "calib/calibration.yml")
            assert (written["image_size"], written["image_size_right"]) == ((320, 240), (240, 180))


def test_a_pairing_the_sizes_force_must_still_fit_the_calibration(two_sizes, tmp_path):
    """The calibration's right camera said to stand on its left (T turned round): the one
    pairing the sizes allow shows negative disparities, and the import refuses, naming it.
    A file whose right camera fits neither list is refused, naming the sizes."""
    from slscan.calibfile import write_calibration_file
    from slscan.errors import SlscanError

    root, lists, calib = two_sizes
    write_calibration_file(tmp_path / "turned.yml", {**calib, "T": -calib["T"]})
    with pytest.raises(SlscanError, match=r"cam1 as left, the only pairing whose image sizes fit .*"
                                          r"disparity negative: the cameras' images do not fit"):
        import_opencv(lists["in_order"], tmp_path / "turned.yml", (854, 480), tmp_path / "a")
    write_calibration_file(tmp_path / "small.yml", {**calib, "image_size_right": (200, 150)})
    with pytest.raises(SlscanError, match=r"right camera but its frames are 240 x 180"):
        import_opencv(lists["in_order"], tmp_path / "small.yml", (854, 480), tmp_path / "b")
