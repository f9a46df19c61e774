"""The ground-truth figures the benches and the report quote."""

import numpy as np
import pytest
import zarr

from slscan.evaluate import (COVERAGE_MM, coverage_radius, read_mesh, truth_completeness,
                             truth_surface_points)


def _truth(h=60, w=80):
    """A truth group: a plane 500 mm away, seen by both cameras in columns 5-59 of 80."""
    g = zarr.group(store=zarr.storage.MemoryStore())
    g.attrs.update(K1=[[200.0, 0, 40.0], [0, 200.0, 30.0], [0, 0, 1]],
                   D1=[-0.1, 0.02, 0.0, 0.0, 0.0])
    depth = np.full((1, h, w), 500.0, np.float32)
    depth[:, :, :5] = np.nan                  # no surface in the first 5 columns
    seen = np.zeros((1, h, w), bool)
    seen[:, :, : 3 * w // 4] = True
    g.create_array("depth", data=depth)
    g.create_array("left/lit", data=np.ones((1, h, w), bool))
    g.create_array("left/seen_by_right", data=seen)
    return g


def test_completeness_counts_points_however_far_off_they_are():
    truth = _truth()
    pts = truth_surface_points(truth, 0)
    assert truth_completeness(pts, truth, 0) == 1.0
    # 3 mm too far along their rays: no point within the coverage's 0.5 mm, all still there
    assert truth_completeness(pts * (503.0 / 500.0), truth, 0) == 1.0
    # every other row of points: the 1 px tolerance bridges it; a band of 20 rows missing
    rows = np.repeat(np.arange(60), 55)     # columns 5-59 of each row, in row-major order
    assert truth_completeness(pts[rows % 2 == 0], truth, 0) > 0.995
    kept = pts[(rows < 20) | (rows >= 40)]
    assert truth_completeness(kept, truth, 0) == pytest.approx(42 / 60, abs=0.01)   # 1 px each side bridged
    assert truth_completeness(np.zeros((0, 3)), truth, 0) == 0.0
    assert truth_completeness(np.full((3, 3), np.nan), truth, 0) == 0.0


def test_coverage_radius_follows_a_coarse_scan():
    y, x = np.mgrid[0:50, 0:50].astype(np.float64)
    for spacing, radius in ((0.1, COVERAGE_MM), (2.0, 1.5)):     # 1.5 = 0.75 spacings
        grid = np.column_stack([x.ravel() * spacing, y.ravel() * spacing, np.full(x.size, 500.0)])
        assert coverage_radius(grid) == pytest.approx(radius)
    assert coverage_radius(np.zeros((1, 3))) == COVERAGE_MM


def test_a_missing_or_empty_truth_mesh_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="pose00.ply: ground-truth mesh missing"):
        read_mesh(tmp_path / "pose00.ply")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(ValueError, match="no triangles"):
        read_mesh(tmp_path / "empty.ply")
