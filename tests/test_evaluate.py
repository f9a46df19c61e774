"""The ground-truth figures the benches and the report quote."""

import numpy as np
import pytest

from slscan.evaluate import COVERAGE_MM, coverage_radius, read_mesh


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
