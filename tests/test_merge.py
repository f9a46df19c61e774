"""Merge kernel on the simulated vessel and bracket turntables (6 poses x 60 deg, no hint).

Per-pose clouds come straight from the simulator's ground-truth depth (the points both
cameras and the projector see) plus 0.05 mm noise, so these tests exercise registration
and merging alone. The helpers are also used by bench/merge.py.
"""

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import zarr

import slscan.sim
from slscan.evaluate import distances_to_mesh, read_mesh
from slscan.merge import hint_disagreement, merge_clouds, mesh_from_cloud, register_poses, write_mesh_ply

REPO = Path(__file__).resolve().parents[1]
NOISE_MM = 0.05


def render_truth(out_dir, workpiece, n_poses, size=(320, 240)):
    """Simulate a full turn of ``workpiece`` (no board views); returns the truth folder."""
    spec = slscan.sim.load_scene(REPO / "data" / "scenes" / f"{workpiece}.yaml")
    spec.update(width=size[0], height=size[1], poses=n_poses, step_deg=360.0 / n_poses,
                start_deg=0.0, board_views=0, supersample=1)
    archive = slscan.sim.simulate(Path(out_dir) / workpiece, spec)
    return archive.with_name(archive.name + ".truth")


def truth_clouds(truth_dir, noise_mm=NOISE_MM, seed=0):
    """Per-pose clouds from the GT depth: depth x undistorted ray where lit & seen_by_right.

    Returns
    -------
    clouds : list of (N_i, 3) float64, mm, left camera frame of each pose (+ noise).
    part_to_left : (P, 4, 4) float64.
    meshes : list of P (vertices, triangles), the part in each pose's left frame.
    """
    truth_dir = Path(truth_dir)
    t = zarr.open_group(str(truth_dir / "truth.zarr"), mode="r")
    K, D = np.asarray(t.attrs["K1"], float), np.asarray(t.attrs["D1"], float)
    depth = t["depth"][:]
    mask = t["left/lit"][:] & t["left/seen_by_right"][:] & np.isfinite(depth)
    h, w = depth.shape[1:]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray = cv2.undistortPoints(np.stack([xs, ys], -1).reshape(-1, 1, 2), K, D).reshape(h, w, 2)
    rng = np.random.default_rng(seed)
    clouds = []
    for k in range(len(depth)):
        z = depth[k][mask[k]].astype(np.float64)
        pts = np.column_stack([ray[mask[k]] * z[:, None], z])
        clouds.append(pts + rng.normal(0.0, noise_mm, pts.shape))
    poses = [str(p) for p in t.attrs["poses"]]
    part_to_left = np.array([t.attrs["part_to_left"][p] for p in poses], np.float64)
    meshes = [read_mesh(truth_dir / "meshes" / f"{p}.ply") for p in poses]
    return clouds, part_to_left, meshes


def spoil(clouds, k, seed=1):
    """Replace pose k by random points filling its bounding box (a pose that failed)."""
    clouds = list(clouds)
    rng = np.random.default_rng(seed)
    c = clouds[k]
    clouds[k] = rng.uniform(c.min(axis=0), c.max(axis=0), c.shape)
    return clouds


def pose_errors(transforms, part_to_left, clouds):
    """Per pose: rotation error (deg) and displacement error of the cloud's centroid (mm),
    |(T_est - T_gt) c|, of each pose -> pose 0 transform."""
    out = []
    for t, p, c in zip(transforms, part_to_left, clouds):
        gt = part_to_left[0] @ np.linalg.inv(p)
        d = np.linalg.inv(gt) @ t
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        centre = np.append(np.mean(c, axis=0), 1.0)
        out.append((ang, np.linalg.norm(((t - gt) @ centre)[:3])))
    return np.array(out)


@pytest.fixture(scope="module")
def vessel(tmp_path_factory):
    return truth_clouds(render_truth(tmp_path_factory.mktemp("merge"), "vessel", 6))


@pytest.fixture(scope="module")
def registered(vessel):
    return register_poses(vessel[0])  # no hint


def test_poses_match_truth_without_hint(vessel, registered):
    clouds, part_to_left, _ = vessel
    assert registered["registered"].all(), registered["reasons"]
    assert registered["transforms"].shape == (6, 4, 4)
    assert np.allclose(registered["transforms"][0], np.eye(4))
    err = pose_errors(registered["transforms"], part_to_left, clouds)
    assert err[:, 0].max() < 0.1, err
    assert err[:, 1].max() < 0.2, err
    tt = registered["turntable"]
    assert abs(tt["step_deg"] - 60.0) < 0.1
    assert tt["loop_closure_deg"] is not None and tt["loop_closure_deg"] < 0.2


def test_a_motion_far_from_the_turntable_hint_is_said(registered):
    """The vessel's six poses, registered without a hint, turn 60 deg about the camera's y
    axis (the simulated table's, the camera pitched down): the rig's hint agrees; a hint of
    another axis or step does not, and says what was found."""
    tt = registered["turntable"]
    assert hint_disagreement(tt, {"axis": "y", "step_deg": 60}) is None
    flipped = {"axis": [-v for v in tt["axis"]], "step_deg": -tt["step_deg"]}   # the same motion
    assert hint_disagreement(flipped, {"axis": "y", "step_deg": 60}) is None
    why = hint_disagreement(tt, {"axis": "z", "step_deg": 60})
    assert why and "from the rig's turntable hint (z, 60 deg a step)" in why
    why = hint_disagreement(tt, {"axis": "y", "step_deg": 90})
    assert why and "turns of 60.0 deg" in why
    assert hint_disagreement(tt, None) is None and hint_disagreement(None, {"step_deg": 60}) is None


def test_registration_is_bit_identical(vessel, registered):
    # open3d's ICP differs in the last bits from run to run; the merge stage's poses must not
    again = register_poses(vessel[0])
    assert again["transforms"].tobytes() == registered["transforms"].tobytes()
    assert again["fitness"].tobytes() == registered["fitness"].tobytes()


def test_icp_point_to_plane_recovers_a_motion():
    from slscan.merge_register import _Cloud, icp_point_to_plane
    # a box corner (three perpendicular faces) constrains all six directions
    rng = np.random.default_rng(3)
    faces = []
    for axis in range(3):
        f = rng.uniform(0, 40, (3000, 3))
        f[:, axis] = 0.0
        faces.append(f)
    pts = np.vstack(faces)
    nrm = np.repeat(np.eye(3), 3000, axis=0)
    motion = np.eye(4)
    motion[:3, :3] = cv2.Rodrigues(np.array([0.01, -0.02, 0.015]))[0]
    motion[:3, 3] = [0.5, -0.3, 0.4]
    moved = pts @ motion[:3, :3].T + motion[:3, 3] + rng.normal(0, 0.02, pts.shape)
    src = _Cloud(pts, nrm)
    tgt = _Cloud(moved, nrm @ motion[:3, :3].T)
    t = icp_point_to_plane(src, tgt, np.eye(4), 3.0, 2.0, 40, min_cos=0.7, noise_sigmas=2.5)
    assert np.abs(t - motion).max() < 2e-3, t - motion
    again = icp_point_to_plane(src, tgt, np.eye(4), 3.0, 2.0, 40, min_cos=0.7, noise_sigmas=2.5)
    assert t.tobytes() == again.tobytes()


def test_unusable_pose_left_out(vessel):
    clouds, part_to_left, _ = vessel
    clouds = spoil(clouds, 3)
    res = register_poses(clouds)
    assert not res["registered"][3] and res["reasons"][3]
    assert np.isnan(res["transforms"][3]).all()
    others = [0, 1, 2, 4, 5]
    assert res["registered"][others].all(), res["reasons"]
    err = pose_errors(res["transforms"][others], part_to_left[others],
                      [clouds[k] for k in others])
    assert err[:, 0].max() < 0.1, err
    assert err[:, 1].max() < 0.2, err


def test_merged_cloud_and_mesh(vessel, registered, tmp_path):
    clouds, _, meshes = vessel
    pts, nrm = merge_clouds(clouds, registered["transforms"], voxel_mm=registered["spacing_mm"])
    d = distances_to_mesh(pts, *meshes[0])
    assert np.sqrt(np.mean(d.astype(np.float64) ** 2)) < 0.1
    verts, tris = mesh_from_cloud(pts, nrm, depth=8)
    assert len(tris) > 1000
    dv = distances_to_mesh(verts, *meshes[0])
    assert np.median(dv) < 0.2 and np.percentile(dv, 95) < 1.0
    path = tmp_path / "mesh.ply"
    write_mesh_ply(path, verts, tris)
    assert len(o3d.io.read_triangle_mesh(str(path)).triangles) == len(tris)
    assert not list(tmp_path.glob("*.tmp*"))


@pytest.fixture(scope="module")
def bracket(tmp_path_factory):
    return truth_clouds(render_truth(tmp_path_factory.mktemp("merge"), "bracket", 6))


def test_flat_part_on_the_turntable(bracket):
    # A plate turned a full turn: the front views and the back views share only the thin
    # end faces, and a plate's own plane constrains no in-plane slide. Free 6-dof poses
    # slid by millimetres here; the turntable adjustment must hold every pose.
    clouds, part_to_left, _ = bracket
    res = register_poses(clouds)
    assert res["registered"].all(), res["reasons"]
    err = pose_errors(res["transforms"], part_to_left, clouds)
    assert err[:, 0].max() < 0.1, err
    assert err[:, 1].max() < 0.2, err
    # the simulated table turns about +y (camera frame) by +60 deg per pose, so pose k
    # maps into pose 0's frame by -60 k deg about +y (about -y: the other sign)
    axis = np.array(res["turntable"]["axis"])
    assert abs(abs(axis[1]) - 1.0) < 1e-4, axis
    angles = np.sign(axis[1]) * np.array([res["turntable"]["angles_deg"][k] for k in range(6)])
    truth = [(-60.0 * k + 180.0) % 360.0 - 180.0 for k in range(6)]
    assert np.abs((angles - truth + 180.0) % 360.0 - 180.0).max() < 0.1, angles


def test_bad_input():
    with pytest.raises(ValueError, match="at least 2"):
        register_poses([np.zeros((10, 3))])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        register_poses([np.zeros((10, 2)), np.zeros((10, 3))])
    with pytest.raises(ValueError, match="unknown"):
        register_poses([np.zeros((10, 3))] * 2, bogus=1)
    with pytest.raises(ValueError, match="step_deg"):
        register_poses([np.zeros((10, 3))] * 2, hint={"axis": "y"})
    with pytest.raises(ValueError, match="motion"):
        register_poses([np.zeros((10, 3))] * 2, motion="wobbly")


def test_turntable_consensus_from_multi_step_edges():
    # One single step that is 3 deg off (a plate slid in its own plane) and three good
    # edges spanning 2, -2 and 4 steps: the consensus must follow the many, not the one,
    # and the 4-step edge (240 deg, seen as -120 deg) must be read as four steps. Even step
    # counts alone cannot tell 60 from -120 deg per step: the earlier guess decides.
    from slscan.merge_register import _screw, turntable_consensus
    axis = np.array([0.02, 0.9996, -0.01])
    axis /= np.linalg.norm(axis)
    point = np.array([3.0, -20.0, 500.0])
    wrong = _screw(axis, point, 63.0)
    edges = [wrong, _screw(axis, point, 120.0), _screw(axis, point, -120.0), _screw(axis, point, 240.0)]
    tt = turntable_consensus(edges, [1, 2, -2, 4], guess={"axis": axis, "step_deg": 63.0})
    assert tt["inliers"] == [1, 2, 3], tt
    step = tt["step_deg"] * np.sign(tt["axis"] @ axis)
    assert abs(step - 60.0) < 1e-6, tt
    assert abs(abs(tt["axis"] @ axis) - 1.0) < 1e-9, tt
    # the point is any point of the axis line
    off = tt["point"] - point
    assert np.linalg.norm(off - (off @ axis) * axis) < 1e-6, tt
    # single steps only (the default) still work, the outlier left out
    tt1 = turntable_consensus([_screw(axis, point, 60.0), wrong, _screw(axis, point, 60.0)])
    assert tt1["inliers"] == [0, 2] and abs(abs(tt1["step_deg"]) - 60.0) < 1e-6, tt1
    # one right and one wrong registration support two candidates alike: the caller's score
    # (how well each predicts every pair) decides, else the one of the fewest steps
    odd = _screw(np.array([0.0, 0.0, 1.0]), point, 173.0)
    right = _screw(axis, point, 60.0)
    for want in (0, 1):
        tt2 = turntable_consensus([odd, right], score=lambda c: (abs(abs(c["step_deg"]) - 60.0) < 1.0) == want)
        assert tt2["inliers"] == [want], (want, tt2)
    assert turntable_consensus([_screw(axis, point, 100.0), right], [2, 1])["inliers"] == [1]
    assert turntable_consensus([right, _screw(axis, point, 100.0)], [1, 2])["inliers"] == [0]


def test_neighbour_pairs_that_span_no_step_or_several_are_counted():
    """A turntable that stalls gives the same view twice (0 steps), one that skips gives 2:
    each pair's motion is a whole number of consensus steps about its axis, or it keeps 1
    (a slid or tilted motion, a pair not registered). No motion turning: no consensus."""
    from slscan.merge_register import _screw, step_counts, turntable_consensus
    axis = np.array([0.02, 0.9996, -0.01])
    axis /= np.linalg.norm(axis)
    point = np.array([3.0, -20.0, 500.0])
    tilted = np.array([0.3, 0.95, 0.0]) / np.linalg.norm([0.3, 0.95, 0.0])
    motions = [_screw(axis, point, 60.0), _screw(axis, point, 0.5), _screw(axis, point, 121.0),
               _screw(axis, point, 30.0), _screw(tilted, point, 60.0), None, _screw(axis, point, 180.0)]
    counts = step_counts(motions, {"axis": axis, "step_deg": 60.0})
    assert counts.tolist() == [1, 0, 2, 1, 1, 1, 3], counts
    assert step_counts(motions[:3], {"axis": -axis, "step_deg": -60.0}).tolist() == [1, 0, 2]
    assert turntable_consensus([np.eye(4), _screw(axis, point, 0.3)]) is None
    assert abs(turntable_consensus([np.eye(4), _screw(axis, point, 60.0)])["step_deg"]) == pytest.approx(60.0)
    # a fine step (3 deg, within the tolerance of none) is still a step: the nearest count
    fine = turntable_consensus([_screw(axis, point, 3.0)] * 3 + [np.eye(4)])
    assert abs(fine["step_deg"]) == pytest.approx(3.0)
    assert step_counts([_screw(axis, point, 2.2), _screw(axis, point, 0.4), _screw(axis, point, 5.6)],
                       fine).tolist() == [1, 0, 2]


def test_a_stall_is_no_motion_that_a_step_does_not_fit_as_well():
    """A pair counted 0 steps stays so only where the part does not move (a slide is no
    stall) and, registered turning about the axis from one step's turn, it fits less (a
    stall's views overlap less turned) or turns back; where the turn fits as well (a part
    symmetric about the axis), the regular step is kept."""
    from slscan.merge_register import _confirm_stalls

    axis, point, centre = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 500.0]), np.array([0.0, 0.0, 480.0])
    tt = {"axis": axis, "point": point, "step_deg": 45.0}

    class Poses:
        p = {"step_tol_deg": 2.0}

        def __init__(self, result):
            self.result = result

        def refine_on_turntable(self, i, j, axis_, point_, angle_deg):
            assert (i, j) == (0, 1) and angle_deg == 45.0
            return self.result

        def edge_ok(self, fit, rmse):
            return fit >= 0.2

    slid = np.eye(4)
    slid[:3, 3] = [15.0, 0.0, 0.0]
    still = {"source": 0, "target": 1, "transform": np.eye(4), "fitness": 0.98}
    cases = [(still, (None, 0.6, 0.1, 45.0), 0),       # turned, the views overlap less: a stall
             (still, (None, 0.98, 0.1, 0.3), 0),       # turned back to no motion: a stall
             (still, (None, 0.95, 0.1, 45.2), 1),      # fits as well turned: symmetric, a step
             ({**still, "transform": slid, "fitness": 0.9}, None, 1)]   # moved, not turned: no stall
    for edge, result, want in cases:
        got = _confirm_stalls(Poses(result), {(0, 1): edge}, np.array([0]), tt, centre, 2.0, [1])
        assert got.tolist() == [want], (edge, result, got)
    # across a pose that failed, a pair that is no stall keeps its two steps
    got = _confirm_stalls(Poses(None), {(0, 1): cases[-1][0]}, np.array([0]), tt, centre, 2.0, [2])
    assert got.tolist() == [2], got


def test_a_stalled_turntable_registers_its_repeated_view(vessel):
    """Poses 0, 1, 1 again (new noise: the turntable stalled), 2, 3: taken a step each, every
    pose after the stall was predicted 60 deg off; the pair now spans 0 steps. Two views of
    one pose alone show no turntable and say so."""
    clouds, part_to_left, _ = vessel
    rng = np.random.default_rng(7)
    again = clouds[1] + rng.normal(0.0, NOISE_MM, clouds[1].shape)
    order = [0, 1, 1, 2, 3]
    res = register_poses([clouds[0], clouds[1], again, clouds[2], clouds[3]])
    assert res["registered"].all(), res["reasons"]
    assert res["turntable"]["steps_spanned"] == [1, 0, 1, 1], res["turntable"]
    err = pose_errors(res["transforms"], part_to_left[order], [clouds[0], clouds[1], again, clouds[2], clouds[3]])
    assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.2, err
    from slscan.steps.merge import uneven_steps
    ids = ["p0", "p1", "p1b", "p2", "p3"]
    assert uneven_steps(res["turntable"], ids) == [
        "poses p1 and p1b show the same view: the turntable did not turn between them "
        "(registered as one place)"]
    assert uneven_steps({"steps_spanned": [2], "step_deg": -45.0}, ids) == [
        "poses p0 and p1 are 2 turntable steps of 45.0 deg apart, not one (steps skipped, or "
        "poses missing)"]
    assert uneven_steps(None, ids) == []
    # a pair whose pose did not register in the end: that pose's reason says it
    assert uneven_steps(res["turntable"], ids, registered=[True, True, False, True, True]) == []
    lone = register_poses([clouds[1], again])
    assert not lone["registered"].any() and lone["turntable"] is None
    assert all(r.startswith("the poses did not turn") for r in lone["reasons"]), lone["reasons"]


def test_poses_that_failed_leave_their_places_on_the_table_empty(vessel):
    """Poses 1 and 3 failed (dark, say): their neighbours are two steps apart. Taken a step
    each, the pairs across them were predicted 60 deg off (the vessel at 8 poses, poses 1
    and 4 failed: a pose placed 45 deg and 55 mm wrong, and said to be registered)."""
    clouds, part_to_left, _ = vessel
    kept = [0, 2, 4, 5]
    res = register_poses([clouds[k] for k in kept], positions=kept, places=6)
    assert res["registered"].all(), res["reasons"]
    assert res["turntable"]["steps_spanned"] == [2, 2, 1], res["turntable"]
    err = pose_errors(res["transforms"], part_to_left[kept], [clouds[k] for k in kept])
    assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.2, err
    from slscan.steps.merge import uneven_steps
    ids = [f"pose{k:02d}" for k in kept]
    assert uneven_steps(res["turntable"], ids, kept) == []      # the failed poses are said apart
    assert uneven_steps({"steps_spanned": [1, 2, 1], "step_deg": 60.0}, ids, kept) == [
        "poses pose00 and pose02 are 1 turntable step of 60.0 deg apart, not the 2 their places "
        "in the archive give (the turntable skipped or missed a step)"]
    with pytest.raises(ValueError, match="increasing"):
        register_poses([clouds[k] for k in kept], positions=[0, 2, 2, 5])


def test_a_pose_left_out_names_each_pair_tried_and_the_failed_poses_between():
    """The pose ids, not register_poses' count of the poses it was given: with pose 1 of 8
    failed, its index 1 is the archive's pose 2. A pose that registered to no other says
    what each pair with it gave, and which failed poses they spanned (the vessel's poses 0,
    2, 3 and 4 of 8 at 45 deg: pose 0 is 90 deg from pose 2 and 180 deg from pose 4)."""
    from slscan.steps.merge import pose_edges, unconnected_detail
    poses = [f"p{k}" for k in range(8)]
    given = [0, 2, 3, 4]
    ids = [poses[k] for k in given]

    def edge(s, t, kind, ok, why=""):
        return dict(source=s, target=t, kind=kind, accepted=ok, reason=why)
    edges = [edge(0, 1, "neighbour", False, "overlap 0.09 < min_fitness 0.2"),
             edge(1, 2, "neighbour", True), edge(2, 3, "neighbour", True),
             edge(3, 0, "neighbour", False, "overlap 0.10 < min_fitness 0.2"),
             edge(1, 3, "loop", False, "overlap 0.12 < min_fitness 0.2")]
    assert [(e["source"], e["target"]) for e in pose_edges(edges, ids)] == [
        ("p0", "p2"), ("p2", "p3"), ("p3", "p4"), ("p4", "p0"), ("p2", "p4")]
    assert unconnected_detail(0, edges, ids, given, poses) == (
        "with pose p2 (2 places apart, across pose p1, which failed earlier): overlap 0.09 < "
        "min_fitness 0.2; with pose p4 (4 places apart, across poses p5, p6, p7, which failed "
        "earlier): overlap 0.10 < min_fitness 0.2")
    # a loop pair (not round the table) spans the places between its poses; none failed
    assert unconnected_detail(3, edges[4:], ids, given, poses) == (
        "with pose p2 (2 places apart): overlap 0.12 < min_fitness 0.2")


@pytest.fixture(scope="module")
def vessel12(tmp_path_factory):
    return truth_clouds(render_truth(tmp_path_factory.mktemp("merge"), "vessel", 12))


def test_a_turntable_that_skipped_a_step_or_every_other_pose_failed(vessel12):
    """Poses 0, 1, 2, 4, 5 of 30 deg steps (the turntable skipped one, nothing says so): the
    global search found the pair across the skip flipped about the view (the vessel fits
    so too); counted one step, poses 4 and 5 were placed 28 deg off and said registered.
    ICP from one step's turn goes on to two: the pair is recounted. Every other pose failed:
    even counts alone cannot tell 30 from -150 deg a step; the smaller, and a full turn."""
    clouds, part_to_left, _ = vessel12
    kept = [0, 1, 2, 4, 5]
    res = register_poses([clouds[k] for k in kept])
    assert res["registered"].all(), res["reasons"]
    assert res["turntable"]["steps_spanned"] == [1, 1, 2, 1], res["turntable"]
    err = pose_errors(res["transforms"], part_to_left[kept], [clouds[k] for k in kept])
    assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.2, err
    # a full turn with a step skipped: the recount finds it full, and closes it
    kept = [k for k in range(12) if k != 5]
    res = register_poses([clouds[k] for k in kept])
    assert res["registered"].all(), res["reasons"]
    tt = res["turntable"]
    assert tt["steps_spanned"] == [1, 1, 1, 1, 2, 1, 1, 1, 1, 1] and tt["loop_closure_deg"] is not None, tt
    err = pose_errors(res["transforms"], part_to_left[kept], [clouds[k] for k in kept])
    assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.2, err
    kept = list(range(0, 12, 2))
    res = register_poses([clouds[k] for k in kept], positions=kept, places=12)
    assert res["registered"].all(), res["reasons"]
    tt = res["turntable"]
    assert abs(abs(tt["step_deg"]) - 30.0) < 0.1 and tt["steps_spanned"] == [2] * 5, tt
    assert tt["loop_closure_deg"] is not None and tt["loop_closure_deg"] < 0.5, tt
    err = pose_errors(res["transforms"], part_to_left[kept], [clouds[k] for k in kept])
    assert err[:, 0].max() < 0.1 and err[:, 1].max() < 0.2, err


def test_a_pair_is_recounted_only_where_its_own_count_fits_worse():
    """ICP from a pair's predicted turn went on to two steps: recounted where the pair turned
    about the axis by its one step fits less, or goes on too; not where it fits as well (a
    part symmetric about the axis), nor for a slide, nor for a pair not accepted."""
    from slscan.merge_register import _recount, _screw

    axis, point, centre = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 500.0]), np.array([0.0, 0.0, 480.0])
    tt = {"axis": axis, "point": point, "step_deg": 30.0}
    two = _screw(axis, point, 60.0)

    class Poses:
        p = {"step_tol_deg": 2.0, "axis_tol_deg": 2.0}

        def __init__(self, result):
            self.result = result

        def refine_on_turntable(self, i, j, axis_, point_, angle_deg):
            assert angle_deg == 30.0
            return self.result

        def edge_ok(self, fit, rmse):
            return fit >= 0.2

    edge = {"source": 2, "target": 3, "accepted": True, "transform": two, "fitness": 0.9}
    slid = two.copy()
    slid[:3, 3] += [15.0, 0.0, 0.0]
    cases = [(edge, (None, 0.5, 0.1, 30.0), 2),           # one step fits less: two
             (edge, (None, 0.88, 0.1, 59.5), 2),          # goes on to two itself
             (edge, (None, 0.88, 0.1, 30.2), 0),          # fits as well at one: kept
             ({**edge, "transform": slid}, None, 0),      # a slide is no turn
             ({**edge, "accepted": False}, None, 0)]
    for e, result, want in cases:
        assert _recount(Poses(result), e, 1, tt, centre, 2.0) == want, (e, result)


def _true_turntable(part_to_left):
    """Axis (3,), a point of the axis line (3,) mm and the step (deg) of the simulated
    turntable, from the true motion of pose 0 into pose 1."""
    from slscan.merge_register import turntable_consensus
    return turntable_consensus([part_to_left[1] @ np.linalg.inv(part_to_left[0])])


def _line_offset(axis, point, true):
    """Distance (mm) between a point of an axis line and the true line, across the axis."""
    off = np.asarray(point) - true["point"]
    return float(np.linalg.norm(off - (off @ true["axis"]) * true["axis"]))


@pytest.fixture(scope="module")
def bracket_poses(bracket):
    from slscan.merge_register import DEFAULTS, _check_clouds, _Poses, voxel_levels
    pts, nrm = _check_clouds(bracket[0], None)
    return _Poses(pts, nrm, voxel_levels(pts)[0], dict(DEFAULTS))


def test_the_axis_line_is_fitted_to_every_pose(bracket, bracket_poses):
    # The consensus places the axis line by single steps, which slide in a plate's plane
    # (the bracket at 800 x 600: 11-12 mm, and every pair then disagreed with it); fitted
    # to the coarse levels of all poses at once, it comes back to the table's own line.
    # The rotation is the consensus's (single steps that slide still turn right).
    from slscan.merge_register import _coarse_turntable
    true = _true_turntable(bracket[1])
    across = np.cross(true["axis"], [1.0, 0.0, 0.0])
    start = {**true, "point": true["point"] + 12.0 * across / np.linalg.norm(across)}
    axis, point, angles = _coarse_turntable(bracket_poses, start, np.arange(6))
    assert _line_offset(axis, point, true) < 0.3, point
    assert np.degrees(np.arccos(min(1.0, abs(axis @ true["axis"])))) < 0.05, axis
    assert np.allclose(np.degrees(angles), -60.0 * np.arange(6)), angles   # the consensus's


def test_a_pair_turned_about_the_axis_only(bracket, bracket_poses):
    # Front and back views of the bracket (poses 2 and 4) share a plate: turning about the
    # true axis alone from a start 1.5 deg off, the pair lands on its true motion. About a
    # line 12 mm off, it fits worse than about the true one: what register_poses tells a
    # line it cannot trust by.
    true = _true_turntable(bracket[1])
    truth = bracket[1][4] @ np.linalg.inv(bracket[1][2])
    start = 2 * true["step_deg"] + 1.5
    t, fit, rmse, angle = bracket_poses.refine_on_turntable(2, 4, true["axis"], true["point"], start)
    assert abs(angle - 2 * true["step_deg"]) < 0.02, angle
    assert np.abs(t[:3, 3] - truth[:3, 3]).max() < 0.1 and fit > 0.5, (t, truth, fit)
    across = np.cross(true["axis"], [1.0, 0.0, 0.0])
    off = true["point"] + 12.0 * across / np.linalg.norm(across)
    _, fit_off, rmse_off, _ = bracket_poses.refine_on_turntable(2, 4, true["axis"], off, start)
    assert rmse_off > 2 * rmse or fit_off < 0.5 * fit, (rmse, rmse_off, fit, fit_off)


@pytest.fixture(scope="module")
def tjoint(tmp_path_factory):
    return truth_clouds(render_truth(tmp_path_factory.mktemp("merge"), "tjoint", 6, (640, 480)))


def test_a_welded_tjoint_turned_a_full_turn(tjoint):
    # The T-joint's front views share the plate and the web, both long along the table's
    # axis, and its front and back views only the plate's rims: pairs slide along what they
    # share, and with the axis line placed by those steps, four poses registered, one of
    # them 1.3 mm off. On the turntable every pose is held.
    clouds, part_to_left, _ = tjoint
    res = register_poses(clouds)
    assert res["registered"].all(), res["reasons"]
    err = pose_errors(res["transforms"], part_to_left, clouds)
    assert err[:, 0].max() < 0.05, err
    assert err[:, 1].max() < 0.1, err
