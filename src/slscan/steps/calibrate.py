"""calibrate: board views (or the archive's calibration file) → calibration + rectification."""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from ..calib_uncertainty import MAX_SHAPE_UNCERTAINTY_MM, calibration_uncertainty
from ..calibfile import read_calibration_file, write_calibration_file
from ..calibrate import calibrate_stereo, camera_size
from ..decode import TURNED_NOTE, decodes_row_code
from ..errors import SlscanError
from ..parallel import threads_per_task, working_poses
from ..patterns import from_rig
from ..rectify import rectification, rectify_maps
from ..selfcal import refine_if_needed
from ..store import jsonable, open_store, output_store

log = logging.getLogger("slscan")
STAGE = "calibrate"
_MATRICES = {"K1": ("row", "col"), "K2": ("row", "col"), "D1": ("coef",), "D2": ("coef",),
             "R": ("row", "col"), "T": ("row",), "R1": ("row", "col"), "R2": ("row", "col"),
             "P1": ("row", "col"), "P2": ("row", "col"), "Q": ("row", "col")}
_UNITS = {"K1": "px", "K2": "px", "P1": "px", "P2": "px", "T": "mm", "D1": "1", "D2": "1",
          "R": "1", "R1": "1", "R2": "1", "Q": "mixed (px, 1/mm)"}


def _views(ing, camera: str) -> dict:
    names = ing.attrs["calib_views"][camera]
    return {n: ing[f"calib/{camera}/{n}"][...] for n in names}


def _frame_size(ing, camera: str) -> tuple:
    h, w = ing[f"{camera}/frames"].shape[2:]
    return int(w), int(h)


def calibration_of(ing) -> dict:
    """The stereo calibration of an ingested archive: from its file, else from its board views."""
    size = {cam: _frame_size(ing, cam) for cam in ("left", "right")}
    text = ing.attrs.get("calibration_file")
    archive = ing.attrs["archive"]
    if text:
        with tempfile.TemporaryDirectory() as td:
            p = Path(td) / "calibration.yml"
            p.write_text(text)
            try:
                calib = read_calibration_file(p, image_size=size["left"], image_size_right=size["right"])
            except SlscanError as e:
                raise SlscanError(str(e).replace(str(p), f"{archive}/calib/calibration.yml")) from None
        calib.update(source="calibration file", rms=calib.get("rms"), per_view=[], left_out=[],
                     uncertainty={"status": "not estimated",
                                  "why": "the archive gives a finished calibration, not its board views"})
        return calib
    board = ing.attrs["rig"].get("board")
    if not board:
        raise SlscanError(f"{archive}/rig.yaml: no 'board' block, and no calib/calibration.yml: "
                          "cannot calibrate")
    calib = calibrate_stereo(_views(ing, "left"), _views(ing, "right"), board["inner_corners"],
                             board["square_mm"])
    for cam in ("left", "right"):
        if camera_size(calib, cam) != size[cam]:
            raise SlscanError(f"{archive}: the {cam} camera's board views are {camera_size(calib, cam)} "
                              f"(w x h) but its pose frames are {size[cam]}: calibrate with views of "
                              "the scanning size")
    calib["source"] = "board views"
    corners = calib.pop("corners")
    try:
        calib["uncertainty"] = calibration_uncertainty(
            corners["left"], corners["right"], board["inner_corners"], board["square_mm"],
            calib["image_size"], calib, threads=threads_per_task(1))
    except (SlscanError, cv2.error, np.linalg.LinAlgError, ValueError) as e:
        # a diagnostic of the calibration, not the calibration: the scan goes on without it
        calib["uncertainty"] = {"status": "not estimated", "why": f"the jackknife failed: {e}"}
    return calib


def uncertainty_line(u: dict) -> str:
    """One line on the jackknife's figures (:func:`slscan.calib_uncertainty.calibration_uncertainty`)."""
    if u.get("status") != "estimated":
        return f"calibration uncertainty not estimated: {u.get('why')}"
    return (f"calibration uncertainty at the board's distance (~{u['distance_mm']:.0f} mm), from "
            f"{u['views']} calibrations each without one board view: shape +-{u['shape_mm']:.3f} mm, "
            f"position of the points in the camera frame +-{u['position_mm']:.3f} mm (depth "
            f"+-{u['depth_mm']:.3f} mm)")


# a few poses give self-calibration correspondences enough; all of a long scan would only
# cost memory (5 maps x 2 cameras x 10 MP per pose at paper resolution)
SELFCAL_POSES = 3


class _PoseMaps(Mapping):
    """One camera's decoded maps of one pose, each read from decode.zarr when first used
    (the check reads the labels; only a refinement reads the coordinates)."""

    def __init__(self, dec, cam: str, index: int, keys):
        self._dec, self._cam, self._index, self._keys = dec, cam, index, tuple(keys)
        self._read = {}

    def __getitem__(self, key):
        if key not in self._keys:
            raise KeyError(key)
        if key not in self._read:
            self._read[key] = self._dec[f"{self._cam}/{key}"][self._index]
        return self._read[key]

    def __contains__(self, key):
        return key in self._keys

    def __iter__(self):
        return iter(self._keys)

    def __len__(self):
        return len(self._keys)


def decoded_poses(dec) -> list:
    """(left maps, right maps) of up to SELFCAL_POSES working poses, spread over the scan."""
    keys = ("col_index", "row_index", "col_coord", "row_coord", "reason")
    ok = working_poses(dec.attrs["poses"], dec.attrs.get("failed_poses"))
    pick = [ok[j] for j in np.unique(np.linspace(0, len(ok) - 1, SELFCAL_POSES).round().astype(int))] if ok else []
    return [tuple(_PoseMaps(dec, c, i, keys) for c in ("left", "right")) for i in pick]


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``ingest``, ``decode``; outputs: ``store`` (calibrate.zarr), ``yml`` (calibration.yml)."""
    ing = open_store(inputs["ingest"], "ingest")
    dec = open_store(inputs["decode"], "decode")
    calib = calibration_of(ing)
    source, uncertainty = calib["source"], calib["uncertainty"]
    # the rectification the stage writes is the one checked (its maps serve the check only:
    # rectify rebuilds them from the stored matrices)
    alpha = params.get("alpha", -1.0)
    rect = rectification(calib, alpha=alpha)
    pset = from_rig(ing.attrs["rig"])
    code = matching_code(ing.attrs["archive"], calib, rect, dec.attrs.get("decode_notes") or [],
                         has_row_code=decodes_row_code(pset))
    maps = rectify_maps({**calib, **rect})
    calib, selfcal = refine_if_needed(calib, decoded_poses(dec), pset,
                                      params.get("refine_extrinsics", "auto"), rectified=(rect, maps))
    calib["source"] = source + (" + self-calibration" if selfcal.get("status") == "refined" else "")
    if selfcal.get("status") == "refined":
        before = (selfcal.get("check_before") or [{}])[0]
        log.warning("the %s does not fit the images (pose 1: %s); refined from the "
                    "structured-light correspondences: %s", source, before.get("verdict"),
                    selfcal.get("reason"))
        rect = rectification(calib, alpha=alpha)
    calib.update(rect)
    attrs = {k: calib.get(k) for k in ("image_size", "image_size_right", "k3_fixed", "k3_f", "rms",
                                       "rms_left", "rms_right", "per_view", "left_out", "roi1", "roi2",
                                       "rect_size", "source", "field_coverage", "intrinsics_std_px")}
    attrs["grid_turned"] = bool(rect["turned"])
    if selfcal.get("status") == "refined" and uncertainty.get("status") == "estimated":
        uncertainty = {**uncertainty, "of": "the board calibration, before self-calibration refined it"}
    attrs["uncertainty"] = uncertainty
    attrs["poses"] = ing.attrs["poses"]
    attrs["self_calibration"] = jsonable(selfcal)
    attrs["baseline_mm"] = float(np.linalg.norm(calib["T"]))
    attrs["matching_code"] = code
    if code == "row":
        log.info("archive %s: the cameras stand above each other: matching follows the row code, "
                 "which runs along the baseline", ing.attrs["archive"])
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        for k, dims in _MATRICES.items():
            w.write(k, np.asarray(calib[k], np.float64).reshape(-1) if len(dims) == 1
                    else np.asarray(calib[k], np.float64), dims, _UNITS[k])
        write_calibration_file(outputs["yml"], calib)
    rms = calib.get("rms")
    log.info("calibration from %s: baseline %.2f mm%s", calib["source"], attrs["baseline_mm"],
             f", RMS {rms:.3f} px" if rms is not None else "")
    _say_uncertainty(ing.attrs["archive"], uncertainty)


def _say_uncertainty(archive: str, u: dict) -> None:
    line = uncertainty_line(u) + (f" (of {u['of']})" if u.get("of") else "")
    if u.get("status") == "estimated" and u["shape_mm"] > MAX_SHAPE_UNCERTAINTY_MM:
        log.warning("archive %s: %s: above %.2f mm, the calibration limits what the scan can measure; "
                    "more board views, tilted more and nearer the image's edges, would pin it down",
                    archive, line, MAX_SHAPE_UNCERTAINTY_MM)
    else:
        log.info("archive %s: %s", archive, line)


def matching_code(archive, calib, rect, notes, has_row_code: bool) -> str:
    """The code that changes along the baseline, which the matchers follow: "column" or "row".

    The baseline runs down the images (cameras above each other, or turned by 90 deg) where
    the rectification had to be turned; the column code runs down them where decode had to
    turn the frames. A side-by-side pair of upright cameras has neither, portrait-mounted
    cameras both: the column code. One without the other (cameras above each other with an
    upright projector) leaves the column code across the baseline: the row code runs along it.

    Raises
    ------
    SlscanError
        The row code is needed and the patterns have none.
    """
    baseline_down = bool(rect["turned"])
    code_down = TURNED_NOTE in notes
    if baseline_down == code_down:
        return "column"
    if has_row_code:
        return "row"
    runs = {True: "down the images", False: "across the images"}
    raise SlscanError(
        f"archive {archive}: the baseline runs {runs[baseline_down]} (T = "
        f"{np.round(calib['T'], 1).tolist()} mm) but the projector's column code runs "
        f"{runs[code_down]} and there is no row code: slscan matches a code that changes along "
        "the baseline; turn the projector so that its stripes cross the baseline, or project "
        "the row code too")


def load_calibration(path) -> dict:
    """A finished calibrate store as a dict of numpy arrays (plus its attrs)."""
    g = open_store(path, STAGE)
    calib = {k: g[k][...] for k in _MATRICES}
    calib.update({k: v for k, v in g.attrs.items() if k not in ("parameters", "inputs")})
    return calib
