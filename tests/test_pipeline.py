"""The DAG end to end on the tiny simulated archive (outputs, frames, reruns, schedulers) and on
the welded T-joint."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
import zarr

from conftest import REPO, slscan
from slscan.evaluate import distances_to_mesh, read_mesh
from slscan.ply import read_ply

STORES = ("ingest", "decode", "calibrate", "rectify", "match_coarse", "match_fine", "fill",
          "triangulate", "merge")


def digests(results: Path) -> dict:
    return {s: zarr.open_group(str(results / "work" / f"{s}.zarr"), mode="r").attrs["content_digest"]
            for s in STORES}


def snakemake(results: Path, archive: Path, *extra, configfile=REPO / "config.yaml", check=True):
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
           "--directory", str(results.parent.parent), "--cores", "2",
           "--configfile", str(configfile),
           "--config", f"archives=[\"{archive}\"]", f"results=\"{results.parent}\"", *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    if check and r.returncode != 0:
        raise AssertionError(r.stdout[-3000:] + r.stderr[-3000:])
    return r


def planned_jobs(text: str) -> set:
    """Rule names in snakemake's 'Job stats' table of a dry run."""
    lines = text[text.index("Job stats:"):].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("---")) + 1
    jobs = set()
    for ln in lines[start:]:
        if not ln.strip() or ln.startswith("total"):
            break
        jobs.add(ln.split()[0])
    return jobs


def test_user_visible_outputs(tiny_results):
    for rel in ("calibration.yml", "merged.ply", "merged_mesh.ply", "poses.yaml", "report/index.html",
                "clouds/pose00.ply", "clouds/pose01.ply"):
        assert (tiny_results / rel).is_file(), rel
    assert not list(tiny_results.rglob("*.tmp-*"))


def test_ply_is_in_the_left_camera_frame(tiny_results, tiny_archive):
    """The per-pose cloud lies on the true mesh placed in the left camera frame."""
    R1 = zarr.open_group(str(tiny_results / "work" / "calibrate.zarr"), mode="r")["R1"][...]
    for pose in ("pose00", "pose01"):
        c = read_ply(tiny_results / "clouds" / f"{pose}.ply")
        pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
        verts, tris = read_mesh(Path(str(tiny_archive) + ".truth") / "meshes" / f"{pose}.ply")
        d = distances_to_mesh(pts, verts, tris)
        assert len(pts) > 5000
        # 320 x 240 px: one px of disparity is ~3 mm of depth here, so sub-mm is a real fit
        assert np.sqrt(np.mean(d ** 2)) < 0.8, np.sqrt(np.mean(d ** 2))
        # the same points in the rectified frame (x_rect = R1 x_left) would be far off the mesh
        d_rect = distances_to_mesh(pts @ R1.T, verts, tris)
        assert np.median(d_rect) > 5 * np.median(d), (np.median(d_rect), np.median(d))


def _turned_to_upright_projector(archive: Path) -> None:
    """Relabel an archive's patterns as a projector turned by 90 deg (x codes <-> y codes)."""
    rig_path = archive / "rig.yaml"
    rig = yaml.safe_load(rig_path.read_text())
    proj, pat = rig["projector"], rig["patterns"]
    proj["width"], proj["height"] = proj["height"], proj["width"]
    for a, b in (("bits_x", "bits_y"), ("stripe_px_x", "stripe_px_y")):
        pat[a], pat[b] = pat[b], pat[a]
    swap = {"x": "y", "y": "x"}
    pat["sequence"] = [swap.get(n[0], n[0]) + n[1:] for n in pat["sequence"]]
    rig_path.write_text(yaml.safe_dump(rig, sort_keys=False))


def test_cameras_turned_by_90_degrees_measure_the_same_part(tiny_results, tiny_archive, tmp_path):
    """Every image of the tiny archive turned by 90 deg: the baseline runs down the images
    (slscan once refused such rigs). Two rigs see that:
    * "portrait": cameras mounted turned, the column code down their columns too: decode
      turns the frames, rectify the grid, the matchers follow the column code;
    * "above": the patterns relabelled as a projector turned by 90 deg, i.e. cameras above
      each other with an upright projector: the column code runs across the baseline, the
      row code along it, and the matchers follow the row code.
    Their clouds, in the turned left camera's frame, lie on the true surface about as well
    as the unturned archive's (0.25 / 0.37 mm RMS; 0.30 / 0.38 for both when written)."""
    import shutil

    import cv2

    portrait = tmp_path / "portrait"
    shutil.copytree(tiny_archive, portrait)
    for png in portrait.rglob("*.png"):
        cv2.imwrite(str(png), np.ascontiguousarray(np.rot90(cv2.imread(str(png), cv2.IMREAD_UNCHANGED))))
    above = tmp_path / "above"
    shutil.copytree(portrait, above)
    _turned_to_upright_projector(above)
    # np.rot90 (counter-clockwise): x' = y, y' = -x in the camera frame, so p_old = p_new @ M
    M = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for archive, code in ((portrait, "column"), (above, "row")):
        slscan("run", archive, "--results", tmp_path / "results", "--cores", "2")
        res = tmp_path / "results" / archive.name
        cal = zarr.open_group(str(res / "work" / "calibrate.zarr"), mode="r")
        assert cal.attrs["matching_code"] == code
        assert f"matching follows the <b>{code} code</b>" in (res / "report" / "index.html").read_text()
        for pose in ("pose00", "pose01"):
            rms = {}
            for name, run, to_old in (("unturned", tiny_results, np.eye(3)), ("turned", res, M)):
                c = read_ply(run / "clouds" / f"{pose}.ply")
                pts = (np.column_stack([c["x"], c["y"], c["z"]]) @ to_old)[c["filled"] == 0]
                verts, tris = read_mesh(Path(str(tiny_archive) + ".truth") / "meshes" / f"{pose}.ply")
                rms[name] = (float(np.sqrt(np.mean(distances_to_mesh(pts, verts, tris) ** 2))), len(pts))
            assert rms["turned"][0] < max(0.5, 1.3 * rms["unturned"][0]), (archive.name, rms)
            assert rms["turned"][1] > 0.9 * rms["unturned"][1], (archive.name, rms)


def test_the_organised_grid_recipe_gives_the_ply_and_merges_input(tiny_results):
    """triangulate stores the points once, in the PLY. The recipe stages/README.md gives
    for the organised grid (disparity_to_points of fill's disparity, point_normals of it)
    gives the PLY's points and normals exactly, in raster order; merge reads the measured
    ones from the PLY."""
    from slscan.steps.merge import pose_clouds
    from slscan.triangulate import disparity_to_points, point_normals

    work = tiny_results / "work"
    cal = zarr.open_group(str(work / "calibrate.zarr"), mode="r")
    fill = zarr.open_group(str(work / "fill.zarr"), mode="r")
    tri = zarr.open_group(str(work / "triangulate.zarr"), mode="r")
    assert "points" not in tri and "normals" not in tri
    poses = ["pose00", "pose01"]
    clouds, normals = pose_clouds(tiny_results / "clouds", poses, {}, include_filled=False)
    for i, pose in enumerate(poses):
        grid = disparity_to_points(fill["disparity"][i], cal["Q"][...], cal["R1"][...])
        nrm = point_normals(grid)
        keep = np.isfinite(nrm).all(axis=-1)
        c = read_ply(tiny_results / "clouds" / f"{pose}.ply")
        np.testing.assert_array_equal(np.column_stack([c["x"], c["y"], c["z"]]), grid[keep])
        np.testing.assert_array_equal(np.column_stack([c["nx"], c["ny"], c["nz"]]), nrm[keep])
        np.testing.assert_array_equal(c["filled"].astype(bool), fill["filled"][i][keep])
        np.testing.assert_array_equal(tri["depth"][i], grid[..., 2])
        measured = keep & ~fill["filled"][i]
        np.testing.assert_array_equal(clouds[i], grid[measured].astype(np.float64))
        np.testing.assert_array_equal(normals[i], nrm[measured].astype(np.float64))


def test_merge_refuses_damaged_clouds_and_filled_points_they_lack(tiny_results, tmp_path):
    """merge reads the PLYs: a truncated one is an error naming it and its pose, not garbage
    points; asking for filled points that triangulate left out is an error, not a quiet
    merge of the measured ones."""
    import shutil

    import pytest
    from slscan.errors import SlscanError
    from slscan.steps import merge
    from slscan.steps.merge import pose_clouds

    clouds = tmp_path / "clouds"
    shutil.copytree(tiny_results / "clouds", clouds)
    ply = clouds / "pose01.ply"
    ply.write_bytes(ply.read_bytes()[:-1000])
    with pytest.raises(SlscanError, match="pose01.ply: pose pose01's cloud cannot be read"):
        pose_clouds(clouds, ["pose00", "pose01"], {}, include_filled=False)
    # a failed pose has no cloud to read
    got, _ = pose_clouds(clouds, ["pose00", "pose01"], {"pose01": "dark"}, include_filled=False)
    assert len(got[0]) > 5000 and got[1].shape == (0, 3)

    work = tiny_results / "work"
    tri = tmp_path / "triangulate.zarr"
    shutil.copytree(work / "triangulate.zarr", tri)
    g = zarr.open_group(str(tri), mode="a")
    g.attrs["parameters"] = {**g.attrs["parameters"], "include_filled": False}
    out = {"store": tmp_path / "merge.zarr", "cloud": tmp_path / "m.ply", "mesh": tmp_path / "mm.ply",
           "poses": tmp_path / "poses.yaml"}
    with pytest.raises(SlscanError, match="triangulate.include_filled is false"):
        merge.run({"triangulate": tri, "clouds": tiny_results / "clouds", "ingest": work / "ingest.zarr"},
                  out, {"include_filled": True})
    assert not any(tmp_path.glob("merge.zarr*")) and not out["cloud"].exists()


def test_merge_places_the_poses_by_their_index_in_the_archive(tiny_results, tmp_path, monkeypatch):
    """A pose that failed leaves its place on the table empty: merge hands registration the
    working poses' indices in the archive, so that the pair across it spans two steps (taken
    as one, the vessel's 8 poses with two failed placed a pose 45 deg off, said registered)."""
    import shutil

    from slscan.steps import merge

    seen = {}
    real = merge.register_poses

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(merge, "register_poses", spy)
    work = tiny_results / "work"
    tri = tmp_path / "triangulate.zarr"
    shutil.copytree(work / "triangulate.zarr", tri)
    g = zarr.open_group(str(tri), mode="a")
    g.attrs["poses"] = ["pose00", "gone", "pose01"]          # the middle one failed in decode
    g.attrs["failed_poses"] = {"gone": "too dark to decode"}
    out = {"store": tmp_path / "merge.zarr", "cloud": tmp_path / "m.ply", "mesh": tmp_path / "mm.ply",
           "poses": tmp_path / "poses.yaml"}
    merge.run({"triangulate": tri, "clouds": tiny_results / "clouds", "ingest": work / "ingest.zarr"}, out, {})
    assert seen["positions"] == [0, 2] and seen["places"] == 3, seen
    m = zarr.open_group(str(out["store"]), mode="r")
    per_pose = {r["pose"]: r for r in m.attrs["per_pose"]}
    assert per_pose["gone"]["reason"] == "too dark to decode" and not per_pose["gone"]["registered"]
    assert per_pose["pose01"]["registered"], per_pose
    assert m.attrs["turntable"]["steps_spanned"] == [2] and m.attrs["step_notes"] == [], m.attrs["turntable"]
    # the edges name their poses by id (registration counts the poses it was given)
    assert [(e["source"], e["target"]) for e in m.attrs["edges"]] == [("pose00", "pose01")], m.attrs["edges"]


def test_rectify_uses_the_calibrate_stores_rectification(tiny_results):
    """calibrate.zarr keeps no lookup maps: rectify rebuilds them from its matrices, and its
    grids are the decoded maps remapped through exactly those (pose 1, both cameras)."""
    from slscan.rectify import camera_maps, remap_decoded
    from slscan.steps.calibrate import load_calibration

    work = tiny_results / "work"
    calib = load_calibration(work / "calibrate.zarr")
    dec = zarr.open_group(str(work / "decode.zarr"), mode="r")
    rect = zarr.open_group(str(work / "rectify.zarr"), mode="r")
    names = ("col_index", "row_index", "col_coord", "row_coord", "reason", "white")
    for cam in ("left", "right"):
        mx, my = camera_maps(calib, cam)
        assert mx.shape == rect[f"{cam}/reason"].shape[1:]
        want = remap_decoded({n: dec[f"{cam}/{n}"][1] for n in names}, mx, my)
        for n in names:
            np.testing.assert_array_equal(rect[f"{cam}/{n}"][1], want[n], err_msg=f"{cam}/{n}")
    other = camera_maps(calib, "right")
    assert not np.array_equal(camera_maps(calib, "left")[0], other[0])


def test_decode_tasks_per_camera_or_per_pose_give_the_same_bytes(tiny_results, tmp_path, monkeypatch):
    """A task per pose and camera, on one thread where they fill the cores, else sharing out
    the idle ones. The store is the same whatever the threads."""
    from slscan.steps import decode

    per_camera = [(0, "left"), (0, "right"), (1, "left"), (1, "right")]
    assert decode.camera_tasks(2, 2) == (per_camera, 1)
    assert decode.camera_tasks(1, 2) == (per_camera[:2], 1)
    assert decode.camera_tasks(2, 8) == (per_camera, 2)
    ingest = tiny_results / "work" / "ingest.zarr"
    stored = {}
    for cores in (1, 8):
        monkeypatch.setattr(decode, "CPU_COUNT", cores)
        decode.run({"ingest": ingest}, {"store": tmp_path / f"d{cores}.zarr"}, {"band_rows": 64})
        stored[cores] = zarr.open_group(str(tmp_path / f"d{cores}.zarr"), mode="r").attrs.asdict()
    assert stored[1]["content_digest"] == stored[8]["content_digest"]
    assert stored[1]["pose_summary"] == stored[8]["pose_summary"]


def test_the_workflow_lints_and_is_formatted():
    """``snakemake --lint`` finds nothing, and the Snakefile and rule files are as snakefmt
    writes them (the layout of snakemake-workflows: directives in its order)."""
    r = subprocess.run([sys.executable, "-m", "snakemake", "--lint", "--snakefile", str(REPO / "Snakefile")],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0 and "in a good condition" in r.stdout + r.stderr, r.stdout[-3000:] + r.stderr[-3000:]
    files = [str(REPO / "Snakefile"), *map(str, sorted((REPO / "stages").glob("*.smk")))]
    r = subprocess.run([sys.executable, "-m", "snakefmt", "--check", *files], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]


def test_rerun_is_a_noop(tiny_results, tiny_archive):
    r = snakemake(tiny_results, tiny_archive, "--dry-run")
    assert "Nothing to be done" in r.stdout + r.stderr


def test_changing_a_fill_parameter_reruns_only_fill_and_later(tiny_results, tiny_archive, tmp_path):
    cfg = yaml.safe_load((REPO / "config.yaml").read_text())
    cfg["fill"]["max_hole_px"] = 7
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    r = snakemake(tiny_results, tiny_archive, "--dry-run", configfile=tmp_path / "config.yaml")
    jobs = planned_jobs(r.stdout + r.stderr)
    assert {"fill", "triangulate", "merge", "report"} <= jobs
    assert not jobs & {"ingest", "decode", "calibrate", "rectify", "match_coarse", "match_fine"}, jobs


def test_rerun_gives_the_same_bytes(tiny_results, tiny_archive, tmp_path):
    again = tmp_path / "results" / "tiny"
    slscan("run", tiny_archive, "--results", again.parent)
    assert digests(again) == digests(tiny_results)
    for pose in ("pose00", "pose01"):
        assert (again / "clouds" / f"{pose}.ply").read_bytes() == (tiny_results / "clouds" / f"{pose}.ply").read_bytes()


def test_distributed_cluster_gives_the_same_bytes(tiny_results, tmp_path):
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        out = tmp_path / "decode.zarr"
        r = subprocess.run([sys.executable, str(REPO / "stages" / "decode.py"),
                            "--ingest", str(tiny_results / "work" / "ingest.zarr"), "--store", str(out),
                            "--params", str(REPO / "tests" / "decode_params.yaml")],
                           capture_output=True, text=True, env={**os.environ, "SLSCAN_DASK_SCHEDULER": cluster.scheduler_address},
                           timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    assert zarr.open_group(str(out), mode="r").attrs["content_digest"] == digests(tiny_results)["decode"]


def test_killed_stage_recovers(tiny_results, tiny_archive, tmp_path):
    """SIGKILL part-way through the DAG; the next run completes and equals an uninterrupted one."""
    results = tmp_path / "results"
    cmd = [sys.executable, "-m", "slscan.cli", "run", str(tiny_archive), "--results", str(results)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    work = results / "tiny" / "work"
    while time.time() < deadline and not (work / "decode.zarr").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    slscan("run", tiny_archive, "--results", results)
    assert digests(results / "tiny") == digests(tiny_results)


def _weld_faces(points, part_to_left):
    """Masks of the measured points on the T-joint's two 45 degree weld faces, and on the two
    sides of its web, by their position in the part's centred frame (tjoint() in
    slscan.sim.workpieces: plate front at z = 25, web x in [-5, 5] standing to z = -35, weld
    faces x - z = -12 and -x - z = -12 between |x| = 5 and 13)."""
    A = np.asarray(part_to_left, np.float64)
    part = (np.asarray(points, np.float64) - A[:3, 3]) @ A[:3, :3]
    x, z = part[:, 0], part[:, 2]
    out = {}
    for side, name in ((1, "+x"), (-1, "-x")):
        weld = (np.abs(side * x - z + 12) / np.sqrt(2) < 1.0) & (side * x > 5.5) & (side * x < 12.5)
        web = (np.abs(side * x - 5) < 1.0) & (z > -33) & (z < 15)
        out[name] = (weld, web)
    return out


def test_a_welded_tjoint_is_measured_on_both_welds(tmp_path):
    """The third scene end to end (480 x 360, 12 board views, -30, 0 and +30 degrees): each
    side of the web and its weld, at steep angles beside concave corners, is measured from
    the pose that turns it to the cameras, to a fifth of a pixel of disparity (~3.7 mm a px
    here)."""
    archive = tmp_path / "tjoint"
    slscan("simulate", "--scene", REPO / "data/scenes/tjoint.yaml", "--out", archive,
           "--width", 480, "--height", 360, "--poses", 3, "--board-views", 12)
    slscan("run", archive, "--results", tmp_path / "results", "--cores", "2")
    truth = zarr.open_group(str(archive) + ".truth/truth.zarr", mode="r")
    seen = {}
    for pose in ("pose00", "pose01", "pose02"):
        c = read_ply(tmp_path / "results" / "tjoint" / "clouds" / f"{pose}.ply")
        pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
        d = distances_to_mesh(pts, *read_mesh(Path(str(archive) + ".truth") / "meshes" / f"{pose}.ply"))
        assert np.sqrt(np.mean(d ** 2)) < 0.8, (pose, np.sqrt(np.mean(d ** 2)))
        for side, (weld, web) in _weld_faces(pts, truth.attrs["part_to_left"][pose]).items():
            if weld.sum() > 1000:
                seen[side] = pose
                assert np.sqrt(np.mean(d[weld] ** 2)) < 0.8, (pose, side, np.sqrt(np.mean(d[weld] ** 2)))
                assert web.sum() > weld.sum()          # the web's side beside it, too
    # -30 degrees turns the -x side to the cameras, +30 degrees the +x side
    assert seen == {"-x": "pose00", "+x": "pose02"}, seen


def _cloud_rms(results: Path, archive: Path, pose: str) -> tuple:
    """RMS distance (mm) of a pose's measured points to the true surface, and their count."""
    c = read_ply(results / "clouds" / f"{pose}.ply")
    pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
    d = distances_to_mesh(pts, *read_mesh(Path(str(archive) + ".truth") / "meshes" / f"{pose}.ply"))
    return float(np.sqrt(np.mean(d ** 2))), len(pts)


def test_cameras_of_two_sizes_measure_the_part(tiny_results, tiny_archive, tmp_path):
    """The tiny scene with a right camera of 0.7 times the left's pixels along each axis
    (224 x 168 beside 320 x 240), and again of 1.5 times (480 x 360).
    * Given the true calibration, the clouds lie on the true surface about as well as
      with two cameras of one size (0.09 / 0.10 mm RMS for 0.7 times, 0.05 / 0.04 for one size):
      the rectified grid is the left camera's, and the right's coordinates are carried onto it.
    * Calibrated from the board views of each camera at its own size, the report gives both
      sizes; the 8 board views limit the accuracy as they do for two cameras of one size (0.4 /
      0.5 mm RMS, against the tiny archive's 0.25 / 0.37)."""
    import shutil

    import yaml as _yaml

    from slscan.calibfile import write_calibration_file

    scene = _yaml.safe_load((REPO / "data/scenes/tiny.yaml").read_text())
    for name, scale in (("small_right", 0.7), ("large_right", 1.5)):
        (tmp_path / f"{name}.yaml").write_text(_yaml.safe_dump({**scene, "right_scale": scale}))
        slscan("simulate", "--scene", tmp_path / f"{name}.yaml", "--out", tmp_path / name)
    # the small right camera with its true calibration as the archive's calibration file
    given = tmp_path / "given"
    shutil.copytree(tmp_path / "small_right", given, ignore=shutil.ignore_patterns("calib"))
    (given / "calib").mkdir()
    t = zarr.open_group(str(tmp_path / "small_right") + ".truth/truth.zarr", mode="r").attrs
    write_calibration_file(given / "calib" / "calibration.yml",
                           {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")}
                           | {"image_size": t["image_size"], "image_size_right": t["image_size_right"]})
    shutil.copytree(str(tmp_path / "small_right") + ".truth", str(given) + ".truth")
    for archive, limit in ((given, 0.15), (tmp_path / "large_right", 0.8)):
        slscan("run", archive, "--results", tmp_path / "results", "--cores", "2")
        res = tmp_path / "results" / archive.name
        cal = zarr.open_group(str(res / "work" / "calibrate.zarr"), mode="r")
        right = [224, 168] if archive == given else [480, 360]
        assert cal.attrs["image_size"] == [320, 240] and cal.attrs["image_size_right"] == right
        assert f"{right[0]} x {right[1]} px (right" in (res / "report" / "index.html").read_text()
        depth = zarr.open_group(str(res / "work" / "triangulate.zarr"), mode="r")["depth"]
        assert depth.shape[1:] == (240, 320)
        for pose in ("pose00", "pose01"):
            rms, n = _cloud_rms(res, archive, pose)
            _, same_n = _cloud_rms(tiny_results, tiny_archive, pose)
            assert rms < limit, (archive.name, pose, rms)
            assert n > 0.9 * same_n, (archive.name, pose, n, same_n)


def test_a_left_camera_that_stands_on_the_right_measures_the_part(tiny_archive, tmp_path):
    """The tiny archive with its cameras' names swapped, so that the "left" camera (whose frame
    the clouds are in) stands on the right of the other: the baseline points the other way
    (T x > 0) and disparities are negative. With each rig's true calibration, the clouds,
    taken into the original left frame, lie on the true surface as the unswapped ones do
    (0.054 / 0.043 mm RMS both)."""
    import shutil

    from slscan.calibfile import write_calibration_file

    t = zarr.open_group(str(tiny_archive) + ".truth/truth.zarr", mode="r").attrs
    R, T = np.asarray(t["R"], float), np.asarray(t["T"], float)
    true = {"K1": t["K1"], "D1": t["D1"], "K2": t["K2"], "D2": t["D2"], "R": R, "T": T}
    swapped = {"K1": t["K2"], "D1": t["D2"], "K2": t["K1"], "D2": t["D1"], "R": R.T, "T": -R.T @ T}
    rms = {}
    for name, calib, names in (("given", true, ("left", "right")), ("swapped", swapped, ("right", "left"))):
        archive = tmp_path / name
        (archive / "calib").mkdir(parents=True)
        shutil.copy(tiny_archive / "rig.yaml", archive / "rig.yaml")
        write_calibration_file(archive / "calib" / "calibration.yml",
                               {k: np.asarray(v, float) for k, v in calib.items()} | {"image_size": t["image_size"]})
        for pose in ("pose00", "pose01"):
            for cam, source in zip(("left", "right"), names):
                shutil.copytree(tiny_archive / "poses" / pose / source, archive / "poses" / pose / cam)
        slscan("run", archive, "--results", tmp_path / "results", "--cores", "2")
        for pose in ("pose00", "pose01"):
            c = read_ply(tmp_path / "results" / name / "clouds" / f"{pose}.ply")
            pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
            if name == "swapped":
                pts = (pts - T) @ R              # the other camera's frame into the original left's
            d = distances_to_mesh(pts, *read_mesh(Path(str(tiny_archive) + ".truth") / "meshes" / f"{pose}.ply"))
            rms[name, pose] = (float(np.sqrt(np.mean(d ** 2))), len(pts))
    cal = zarr.open_group(str(tmp_path / "results" / "swapped" / "work" / "calibrate.zarr"), mode="r")
    assert cal["P2"][0, 3] > 0                  # the second camera on the left of the grid
    for pose in ("pose00", "pose01"):
        assert rms["swapped", pose][0] < max(0.1, 1.3 * rms["given", pose][0]), rms
        assert rms["swapped", pose][1] > 0.85 * rms["given", pose][1], rms


def test_frames_of_an_srgb_camera_measure_the_part(tiny_archive, tmp_path):
    """The tiny archive's frames as a camera with gamma on (or a renderer) writes them, through
    the sRGB curve, with its true calibration: decode finds the response from the frames
    (pattern + inverse = white + black holds in light, not in encoded levels), says so, and
    the clouds lie on the true surface as a linear camera's do (0.053 / 0.043 mm RMS; the
    linear camera 0.054 / 0.043; decoded as written, before, 0.098 / 0.081)."""
    import shutil

    import cv2

    from slscan.calibfile import write_calibration_file
    from slscan.decode import NONLINEAR_NOTE
    from slscan.sim.sensor import srgb_encode

    t = zarr.open_group(str(tiny_archive) + ".truth/truth.zarr", mode="r").attrs
    archive = tmp_path / "srgb"
    (archive / "calib").mkdir(parents=True)
    shutil.copy(tiny_archive / "rig.yaml", archive / "rig.yaml")
    write_calibration_file(archive / "calib" / "calibration.yml",
                           {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")}
                           | {"image_size": t["image_size"]})
    lut = np.rint(255 * srgb_encode(np.arange(256, dtype=np.float32) / 255)).astype(np.uint8)
    for src in sorted((tiny_archive / "poses").rglob("*.png")):
        dst = archive / src.relative_to(tiny_archive)
        dst.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dst), cv2.LUT(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), lut))
    slscan("run", archive, "--results", tmp_path / "results", "--cores", "2")
    dec = zarr.open_group(str(tmp_path / "results" / "srgb" / "work" / "decode.zarr"), mode="r").attrs
    assert NONLINEAR_NOTE in dec["decode_notes"]
    for s in dec["pose_summary"]:
        for cam in ("left", "right"):
            resp = s[cam]["quality"]["response"]
            assert resp["linearised"] and 2.0 < resp["gamma"] < 2.4, resp
    report = (tmp_path / "results" / "srgb" / "report" / "index.html").read_text()
    assert "not linear in light" in report
    for pose in ("pose00", "pose01"):
        c = read_ply(tmp_path / "results" / "srgb" / "clouds" / f"{pose}.ply")
        pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
        d = distances_to_mesh(pts, *read_mesh(Path(str(tiny_archive) + ".truth") / "meshes" / f"{pose}.ply"))
        rms = float(np.sqrt(np.mean(d ** 2)))
        assert rms < 0.065 and len(pts) > 19000, (pose, rms, len(pts))


def test_stripes_finer_than_the_cameras_pixels_are_decoded_without_their_finest_bits(tmp_path):
    """The tiny scene lit by OpenCV's layout from a 1280 x 800 projector: its finest stripes
    fall a quarter of a camera px wide. Decode measures that on the first pose, leaves out
    the finest bits of both cameras alike (3 column bits: stripes of 2.25 px), says so, and
    the cloud lies on the true surface as the tiny scene's own does (0.044 mm RMS, 21,000
    points; 0.24 mm leaving out 2, 1.12 px stripes); with every bit decoded (min_stripe_px: 0) the pixels alias the stripe
    boundaries and almost none is located: the run stops with the pose's why, no traceback."""
    import shutil

    from slscan.calibfile import write_calibration_file

    spec = yaml.safe_load((REPO / "data/scenes/tiny.yaml").read_text())
    spec.update(patterns="opencv", projector=[1280, 800], poses=1, seed=3)
    (tmp_path / "fine.yaml").write_text(yaml.safe_dump(spec))
    archive = tmp_path / "fine"
    slscan("simulate", "--scene", tmp_path / "fine.yaml", "--out", archive)
    # the true calibration, so that the cloud's error is the decoding's (the tiny scene's
    # eight board views place the points to about +-2 mm)
    t = zarr.open_group(str(archive) + ".truth/truth.zarr", mode="r").attrs
    shutil.rmtree(archive / "calib")
    (archive / "calib").mkdir()
    write_calibration_file(archive / "calib" / "calibration.yml",
                           {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")}
                           | {"image_size": t["image_size"]})
    out = tmp_path / "fewer"
    slscan("run", archive, "--results", out, "--cores", "2")
    dec = zarr.open_group(str(out / "fine" / "work" / "decode.zarr"), mode="r").attrs
    levels = dec["code_levels"]
    assert 0.2 < levels["x"]["stripe_px"] < 0.35 and levels["x"]["dropped_bits"] == 3, levels
    assert levels["y"]["dropped_bits"] >= 2 and levels["x"]["pose"] == 0, levels
    assert dec["decoded_patterns"]["bits_x"] == 11 - 3 and dec["decoded_patterns"]["stripe_px_x"] == 8
    assert "finest column bits" in dec["decode_notes"][0], dec["decode_notes"]
    assert "finest column bits" in (out / "fine" / "report" / "index.html").read_text()
    c = read_ply(out / "fine" / "clouds" / "pose00.ply")
    pts = np.column_stack([c["x"], c["y"], c["z"]])[c["filled"] == 0]
    d = distances_to_mesh(pts, *read_mesh(Path(str(archive) + ".truth") / "meshes" / "pose00.ply"))
    rms = float(np.sqrt(np.mean(d ** 2)))
    assert rms < 0.07 and len(pts) > 19000, (rms, len(pts))

    cfg = yaml.safe_load((REPO / "config.yaml").read_text())
    cfg["decode"]["min_stripe_px"] = 0
    (tmp_path / "all_bits.yaml").write_text(yaml.safe_dump(cfg))
    r = slscan("run", archive, "--results", tmp_path / "all", "--cores", "2",
               "--config", tmp_path / "all_bits.yaml", check=False)
    said = r.stdout + r.stderr
    assert r.returncode != 0 and "every pose failed to decode" in said, said[-2000:]
    assert "with their stripe boundaries located" in said and "min_stripe_px" in said, said[-2000:]
    assert "Traceback" not in said
    assert not (tmp_path / "all" / "fine" / "clouds").exists()
