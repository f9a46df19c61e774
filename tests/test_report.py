"""The report, as a person sees it: every section there, every image loads, no console errors."""

import zarr

from slscan.report.browser import check_page


def test_report_loads_in_chromium(tiny_results, tmp_path):
    shot = tmp_path / "report.png"
    res = check_page(tiny_results / "report" / "index.html", shot)
    assert res["broken"] == [] and res["console_errors"] == [] and res["failed_requests"] == []
    for s in ("summary", "calibration", "pose-pose00", "pose-pose01", "merged", "truth", "timings"):
        assert s in res["sections"], res["sections"]
    # per pose: white, decode reasons, match reasons, disparity, depth, filled, cloud, error map
    assert res["images"] >= 2 * 8 + 3
    assert shot.stat().st_size > 10_000


def test_report_shows_counts_and_accuracy(tiny_results):
    html = (tiny_results / "report" / "index.html").read_text()
    for text in ("reprojection error", "Epipolar check", "measured", "filled", "rejected: shadow",
                 "Local plane noise", "registered", "measured RMS (mm)", "wall time (s)", "mm</"):
        assert text in html, text
    # the tiny scene's 8 board views do not call for k3 (its lenses have -0.05 and 0.02)
    cal = zarr.open_group(str(tiny_results / "work" / "calibrate.zarr"), mode="r").attrs
    assert cal["k3_fixed"] == {"left": True, "right": True}
    assert "k3 held at 0 (left: F = " in html


def test_a_damaged_ground_truth_costs_the_accuracy_sections_not_the_report(
        tiny_archive, tiny_results, tmp_path, caplog):
    """The truth beside a simulated archive is an extra: with a mesh missing the report is
    still written, says why the accuracy is not there, and the log says it too."""
    import shutil

    from slscan.report.build import build_report

    archive = tmp_path / "tiny"
    archive.symlink_to(tiny_archive)
    truth = tmp_path / "tiny.truth"
    shutil.copytree(str(tiny_archive) + ".truth", truth)
    (truth / "meshes" / "pose01.ply").unlink()
    stage = {"ingest": "ingest", "calibrate": "calibrate", "decode": "decode", "rectify": "rectify",
             "fine": "match_fine", "fill": "fill", "triangulate": "triangulate", "merge": "merge"}
    stores = {k: tiny_results / "work" / f"{v}.zarr" for k, v in stage.items()}
    with caplog.at_level("WARNING", logger="slscan"):
        html = build_report(stores, archive, tmp_path / "report", tiny_results).read_text()
    assert "ground truth beside the archive is unusable" in html and "pose01.ply" in html
    assert "Accuracy against ground truth" not in html and "Local plane noise" in html
    assert any("pose01.ply" in r.getMessage() for r in caplog.records)


def test_the_calibration_says_what_its_own_scatter_means_in_mm(tiny_results):
    """calibrate stores the board calibration's jackknife (slscan.calib_uncertainty) and the
    report says it in millimetres, beside the reprojection error."""
    import zarr

    u = zarr.open_group(str(tiny_results / "work" / "calibrate.zarr"), mode="r").attrs["uncertainty"]
    assert u["status"] == "estimated" and u["views"] >= 4 and u["points"] > 100
    assert 300 < u["distance_mm"] < 900          # where the tiny scene's board was held
    assert 0 < u["shape_mm"] < u["position_mm"] and 0 < u["depth_mm"] < u["position_mm"]
    html = (tiny_results / "report" / "index.html").read_text()
    assert "Calibration uncertainty at the board" in html and f"{u['shape_mm']:.3f} mm" in html


def test_every_reason_has_its_own_colour_in_the_maps():
    """A reason without a colour would be painted in a neighbouring code's and left out of
    the legend: every code maps onto its own colour, and no two share one."""
    import matplotlib.colors as mcolors
    from slscan import reasons
    from slscan.report import figures
    assert set(figures._REASON_COLOURS) == set(reasons.NAMES)
    _, cmap, norm = figures._reason_colour_map()
    for code, colour in figures._REASON_COLOURS.items():
        assert mcolors.to_hex(cmap(norm(code))) == mcolors.to_hex(colour), reasons.NAMES[code]
    assert len({mcolors.to_hex(c) for c in figures._REASON_COLOURS.values()}) == len(reasons.NAMES)


def test_boundaries_locked_to_the_pixel_grid_are_said_in_mm_of_depth(tiny_archive, tiny_results, tmp_path):
    """Where decode says the stripe boundaries lock to the pixel grid, the summary says it,
    and for the code matched along the baseline what that many px are in depth: Z**2 /
    (f b) at the pose's median Z, f that camera's. Where only the other code (a check)
    locks, the line has no millimetres."""
    import shutil

    import numpy as np

    from slscan.report.build import build_report
    from slscan.steps.decode import locking_note

    stage = {"ingest": "ingest", "calibrate": "calibrate", "decode": "decode", "rectify": "rectify",
             "fine": "match_fine", "fill": "fill", "triangulate": "triangulate", "merge": "merge"}
    stores = {k: tiny_results / "work" / f"{v}.zarr" for k, v in stage.items()}
    cal = zarr.open_group(str(stores["calibrate"]), mode="r")
    assert cal.attrs["matching_code"] == "column"
    z = zarr.open_group(str(stores["triangulate"]), mode="r")["depth"][1]
    z_med = float(np.median(z[np.isfinite(z)]))
    mm = 0.25 * z_med ** 2 / (float(cal["K2"][...][0, 0]) * cal.attrs["baseline_mm"])
    assert 0.01 < mm < 5

    def report_with(axis, name):
        stores["decode"] = tmp_path / f"{name}.zarr"
        shutil.copytree(tiny_results / "work" / "decode.zarr", stores["decode"])
        dec = zarr.open_group(str(stores["decode"]), mode="r+")
        summaries = [dict(s) for s in dec.attrs["pose_summary"]]
        summaries[1]["right"]["quality"][axis].update(boundary_locking_px=0.25,
                                                      unmixed_boundary_share=1.0)
        dec.attrs.update(pose_summary=summaries, locking_note=locking_note(summaries))
        return build_report(stores, tiny_archive, tmp_path / name, tiny_results).read_text()

    html = report_with("x", "column")
    assert "Stripe boundaries lock to the pixel grid" in html and "pose pose01, right camera, column code: 0.25 px" in html
    assert f"at least about <b>{mm:.2f} mm</b> of depth" in html
    html = report_with("y", "row")
    assert "pose pose01, right camera, row code: 0.25 px" in html and "mm</b> of depth" not in html
    plain = (tiny_results / "report" / "index.html").read_text()
    assert "lock to the pixel grid" not in plain


def test_the_summary_says_a_row_code_that_did_not_decode(tiny_results, tiny_archive, tmp_path):
    """The decode stage counts each camera's decoded pixels without a row stripe (a few at
    the rims on the tiny scan: no line); where a camera's row code did not decode, the
    report's summary says decode's line."""
    import shutil

    from slscan.report.build import build_report
    from slscan.steps.decode import row_code_note

    stage = {"ingest": "ingest", "calibrate": "calibrate", "decode": "decode", "rectify": "rectify",
             "fine": "match_fine", "fill": "fill", "triangulate": "triangulate", "merge": "merge"}
    stores = {k: tiny_results / "work" / f"{v}.zarr" for k, v in stage.items()}
    dec = zarr.open_group(str(stores["decode"]), mode="r")
    counts = [s[cam]["row_code"] for s in dec.attrs["pose_summary"] for cam in ("left", "right")]
    assert all(0 <= c["without"] < 0.05 * c["decoded"] for c in counts), counts
    assert dec.attrs["row_code_note"] is None
    stores["decode"] = tmp_path / "decode.zarr"
    shutil.copytree(tiny_results / "work" / "decode.zarr", stores["decode"])
    dec = zarr.open_group(str(stores["decode"]), mode="r+")
    summaries = [dict(s) for s in dec.attrs["pose_summary"]]
    summaries[0]["left"]["row_code"] = {"decoded": 1000, "without": 900}
    dec.attrs.update(pose_summary=summaries, row_code_note=row_code_note(summaries))
    html = build_report(stores, tiny_archive, tmp_path / "report", tiny_results).read_text()
    assert "The row code is missing on 90 % of the decoded pixels of pose pose00 (left camera" in html
