"""The OpenCV structured_light importer on the real GSoC statue capture, and self-calibration."""


import numpy as np
import pytest

from slscan.archive import archive_problems, open_archive
from slscan.calibfile import read_calibration_file
from slscan.decode import decode
from slscan.evaluate_real import plane_noise
from slscan.images import read_gray
from slscan.importers.opencv import import_opencv, opencv_pattern_set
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


def test_image_lists_of_two_sizes_are_paired_by_their_sizes(tmp_path):
    """Cameras of two sizes: only one pairing fits the calibration's sizes, whichever list
    comes first; lists that fit neither are refused, naming the sizes."""
    import zarr

    from slscan.errors import SlscanError
    from slscan.importers.opencv import choose_pairing
    from slscan.rig import load_rig, pattern_set
    from slscan.sim import simulate

    sim = simulate(tmp_path / "sim", {"width": 320, "height": 240, "right_scale": 0.75, "poses": 1,
                                      "board_views": 0})
    t = zarr.open_group(str(sim) + ".truth/truth.zarr", mode="r").attrs
    calib = {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")}
    calib.update(image_size=tuple(t["image_size"]), image_size_right=tuple(t["image_size_right"]))
    pset = pattern_set(load_rig(sim / "rig.yaml"))
    files = {cam: sorted((sim / "poses" / "pose00" / cam).glob("*.png")) for cam in ("left", "right")}
    for lists, left in (({"cam1": files["left"], "cam2": files["right"]}, "cam1"),
                        ({"cam1": files["right"], "cam2": files["left"]}, "cam2")):
        got_left, got_right, checks, why = choose_pairing(lists, pset, calib)
        assert (got_left, got_right) == (left, "cam2" if left == "cam1" else "cam1")
        assert "image sizes fit the calibration" in why
        assert checks[got_left, got_right]["ok"], checks
    with pytest.raises(SlscanError, match=r"cam1 240 x 180 px, cam2 240 x 180 px\) do not fit"):
        choose_pairing({"cam1": files["right"], "cam2": files["right"]}, pset, calib)
