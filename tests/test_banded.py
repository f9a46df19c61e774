"""Row bands: fill and triangulate give the same bytes for any band size and any scheduler."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import zarr
from conftest import REPO

from slscan import triangulate as tri
from slscan.fill import lanczos_fill
from slscan.parallel import row_bands


def _holey_disparity(h=120, w=90, seed=0):
    """A tilted plane with holes of every kind: small blobs, a tall thin strip (bounded along
    its rows only, over many bands), a wide hole (never bounded), a hole joined to the
    border, and a region that forbids part of it."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (40 + 0.05 * x + 0.11 * y + 0.3 * np.sin(x / 7) * np.cos(y / 5)).astype(np.float32)
    hole = rng.random((h, w)) < 0.04
    hole[10:100, 30:33] = True            # tall strip, 90 rows
    hole[60:75, 50:80] = True             # 30 px wide: too wide along rows, 15 rows: bounded along columns
    hole[20:30, 60:85] = True
    hole[0:12, 5:8] = True                # touches the top border
    d[hole] = np.nan
    region = np.ones((h, w), bool)
    region[80:90, 0:20] = False
    return d, region


@pytest.mark.parametrize("band_rows", [1, 2, 5, 17, 33, 119])
def test_fill_does_not_depend_on_the_band_size(band_rows):
    d, region = _holey_disparity()
    whole, mask = lanczos_fill(d, max_hole_px=16, region=region)
    assert mask.sum() > 300 and np.isnan(whole).any()     # something filled, something left
    banded, bmask = lanczos_fill(d, max_hole_px=16, region=region, band_rows=band_rows)
    assert banded.tobytes() == whole.tobytes()
    assert np.array_equal(bmask, mask)


def test_a_hole_unbounded_in_one_band_is_left_in_every_band():
    """A strip bounded along its rows except where it meets a wide gap: one hole, so none of
    it is filled, though a band far from the gap sees only bounded pixels."""
    d, _ = _holey_disparity()
    d[95:100, 10:31] = np.nan                # joins the strip's bottom to a 21 px wide gap
    whole, mask = lanczos_fill(d, max_hole_px=16)
    assert not mask[10:95, 30:33].any()
    for band_rows in (3, 20):
        banded, bmask = lanczos_fill(d, max_hole_px=16, band_rows=band_rows)
        assert banded.tobytes() == whole.tobytes() and np.array_equal(bmask, mask)


def _points(h=70, w=50):
    d, _ = _holey_disparity(h, w, seed=3)
    Q = np.array([[1, 0, 0, -25.0], [0, 1, 0, -35.0], [0, 0, 0, 800.0], [0, 0, 1 / 60.0, 0]])
    a = 0.05
    R1 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return d, Q, R1


def test_normals_do_not_depend_on_the_block_size(monkeypatch):
    d, Q, R1 = _points()
    pts = tri.disparity_to_points(d, Q, R1)
    monkeypatch.setattr(tri, "_BLOCK_VALUES", 1 << 30)
    whole = tri.point_normals(pts)
    assert np.isfinite(whole).all(axis=-1).mean() > 0.5
    monkeypatch.setattr(tri, "_MIN_BLOCK_ROWS", 1)
    for values in (1, 50, 130, 1000):
        monkeypatch.setattr(tri, "_BLOCK_VALUES", values)
        assert tri.point_normals(pts).tobytes() == whole.tobytes(), values


def test_masking_band_by_band_is_the_whole_masking():
    d, Q, R1 = _points()
    whole = tri.disparity_to_points(d, Q, R1)
    raw = tri.reproject(d, Q, R1)
    bands = [tri.mask_points(raw[r0:r1].copy(), d[r0:r1]) for r0, r1 in row_bands(len(d), 9)]
    assert np.concatenate(bands).tobytes() == whole.tobytes()


@pytest.mark.parametrize("block_rows", [8, 64])
def test_rows_reprojected_alone_are_the_whole_grids_rows(monkeypatch, block_rows):
    # 70 rows: with 8-row blocks every band below starts or ends inside a block
    monkeypatch.setattr(tri, "REPROJECT_ROWS", block_rows)
    d, Q, R1 = _points()
    whole = tri.reproject(d, Q, R1)
    for r0, r1 in [(0, 70), (0, 9), (5, 13), (9, 18), (63, 70), (69, 70)]:
        assert tri.reproject(d, Q, R1, rows=(r0, r1)).tobytes() == whole[r0:r1].tobytes(), (r0, r1)
    # each block's row offset is in its matrix: the points are OpenCV's of the whole grid
    # (up to float rounding; a missed offset would move them by whole rows)
    one_shot = cv2.reprojectImageTo3D(np.where(np.isfinite(d), d, 0).astype(np.float32),
                                      np.vstack([R1.T @ Q[:3], Q[3:]]))
    ok = np.isfinite(d)
    np.testing.assert_allclose(whole[ok], one_shot[ok], rtol=1e-6, atol=1e-4)


def test_row_bands_cover_the_rows():
    assert row_bands(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert row_bands(3, 512) == [(0, 3)]
    with pytest.raises(ValueError):
        row_bands(10, 0)


def _stage(name, ins: dict, outs: dict, params: dict, env: dict):
    cmd = [sys.executable, str(REPO / "stages" / f"{name}.py")]
    for k, v in {**ins, **outs}.items():
        cmd += [f"--{k}", str(v)]
    r = subprocess.run(cmd + ["--params", json.dumps(params)], capture_output=True, text=True, check=False,
                       env={**os.environ, **env}, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]


def _fill_and_triangulate(work, out, env):
    """fill and triangulate of the tiny run again, into ``out``; their digests."""
    def params(stage):
        return zarr.open_group(str(work / f"{stage}.zarr"), mode="r").attrs["parameters"]
    _stage("fill", {"fine": work / "match_fine.zarr", "rectify": work / "rectify.zarr"},
           {"store": out / "fill.zarr"}, params("fill"), env)
    _stage("triangulate", {"fill": out / "fill.zarr", "fine": work / "match_fine.zarr",
                           "rectify": work / "rectify.zarr", "calibrate": work / "calibrate.zarr"},
           {"store": out / "triangulate.zarr", "clouds": out / "clouds"}, params("triangulate"), env)
    return [zarr.open_group(str(out / f"{s}.zarr"), mode="r").attrs["content_digest"]
            for s in ("fill", "triangulate")]


def _same_as_the_run(tiny_results, out):
    work = tiny_results / "work"
    want = [zarr.open_group(str(work / f"{s}.zarr"), mode="r").attrs["content_digest"]
            for s in ("fill", "triangulate")]
    clouds = sorted((tiny_results / "clouds").glob("*.ply"))
    assert clouds
    for p in clouds:
        assert (out / "clouds" / p.name).read_bytes() == p.read_bytes(), p.name
    return want


def test_small_bands_give_the_same_bytes(tiny_results, tmp_path):
    # 240 rows in bands of 7: 35 bands a pose, most of them with halos on both sides
    got = _fill_and_triangulate(tiny_results / "work", tmp_path, {"SLSCAN_BAND_ROWS": "7"})
    assert got == _same_as_the_run(tiny_results, tmp_path)


def test_distributed_cluster_gives_the_same_bytes_in_bands(tiny_results, tmp_path):
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        got = _fill_and_triangulate(tiny_results / "work", tmp_path,
                                    {"SLSCAN_BAND_ROWS": "50", "SLSCAN_DASK_SCHEDULER": cluster.scheduler_address})
    assert got == _same_as_the_run(tiny_results, tmp_path)


def _double(x):
    return 2 * x


def _fail_on_three(x):
    if x == 3:
        raise ValueError("band 3 broke")
    return x


def _total(item, parts):
    return item + sum(parts)


def test_map_graphs_joins_bands_and_passes_the_first_error_on():
    from slscan.parallel import last_step, map_graphs, step

    def build(item, band=_double):
        return last_step(_total, item, [step(band, b) for b in range(4)])

    assert map_graphs(build, [10, 20], scheduler="threads") == [10 + 12, 20 + 12]
    assert map_graphs(build, [], scheduler="threads") == []
    with pytest.raises(ValueError, match="band 3 broke"):
        map_graphs(lambda it: build(it, _fail_on_three), [1, 2], scheduler="threads")
