"""The report, as a person sees it: every section there, every image loads, no console errors."""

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
