"""simulate(): render a scene into a scan archive folder plus its ground truth beside it.

``<out_dir>/`` is a scan archive exactly as ARCHIVE_FORMAT.md defines it; ``<out_dir>.truth/``
holds ``truth.zarr`` (a store of stage "simulate") and ``meshes/<pose>.ply`` (the part in the
left camera frame of that pose, mm) and ``meshes/part.ply`` (part frame). Both folders are
built under temporary names and renamed into place only when complete.
"""

from __future__ import annotations

import copy
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from ..calibrate import camera_size
from ..patterns import PatternSet, make_pattern_set, opencv_pattern_set
from ..rig import dump_rig, make_rig
from ..store import output_store
from .board import board_poses, pixel_centres, render_board_view
from .projector import pattern_profiles
from .render import raycaster, ray_bytes, render_camera
from .rig import left_to_right, make_rig_geometry, pixel_rays, turntable_pose
from .scene import check_scene, right_size
from .workpieces import make_workpiece

# Run-length strategy: as small as zlib's default on these images, and several times faster.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
RAY_CACHE_BYTES = 512 << 20   # keep both cameras' rays between poses when they fit in this
PROJECTOR_CONVENTION = ("proj_K maps projector-frame points to continuous projector pixels: "
                        "u = fx X/Z + cx, pixel i covers [i, i + 1) (slscan.patterns); "
                        "x_proj = left_to_projector @ x_left")


def simulate(out_dir, spec: dict | None = None) -> Path:
    """Render a scene into a scan archive and its ground truth.

    Parameters
    ----------
    out_dir : path-like
        The archive folder to write (replaced if it exists). The truth goes to the sibling
        ``<out_dir>.truth/``.
    spec : dict
        Scene spec (see :data:`slscan.sim.scene.SCENE_KEYS`); missing keys take defaults.

    Returns
    -------
    archive : Path
        ``out_dir``.

    Notes
    -----
    Deterministic: the same spec (seed included) gives byte-identical PNGs.
    """
    scene = check_scene(spec)
    out = Path(out_dir)
    truth_dir = out.with_name(out.name + ".truth")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    tmp_truth = out.with_name(f".{out.name}.truth.tmp-{os.getpid()}")
    out.parent.mkdir(parents=True, exist_ok=True)
    for t in (tmp, tmp_truth):
        shutil.rmtree(t, ignore_errors=True)
    try:
        _write(tmp, tmp_truth, scene)
        for final, built in ((truth_dir, tmp_truth), (out, tmp)):
            if final.exists():
                shutil.rmtree(final)
            os.replace(built, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(tmp_truth, ignore_errors=True)
        raise
    return out


def _write(archive: Path, truth_dir: Path, scene: dict) -> None:
    w, h = scene["width"], scene["height"]
    geom = make_rig_geometry(w, h, scene["working_distance"], scene["baseline"],
                             projector_size=scene["projector"], right_size=right_size(scene))
    pset = scene_pattern_set(scene, geom["proj_size"])
    board = {"type": "checkerboard", **copy.deepcopy(scene["board"])}
    rig = make_rig(pset, board=board, turntable={"axis": "y", "step_deg": scene["step_deg"]})
    archive.mkdir(parents=True)
    (archive / "rig.yaml").write_text(dump_rig(rig), encoding="utf-8")

    views = _write_board_views(archive, geom, scene)
    pose_ids = [f"pose{k:02d}" for k in range(scene["poses"])]
    angles = [scene["start_deg"] + k * scene["step_deg"] for k in range(scene["poses"])]
    part = make_workpiece(scene["workpiece"])
    (truth_dir / "meshes").mkdir(parents=True)
    o3d.io.write_triangle_mesh(str(truth_dir / "meshes" / "part.ply"), part)
    part_to_left = [turntable_pose(geom, a) for a in angles]
    profiles = pattern_profiles(pset, scene["projector_blur_px"])

    attrs = _truth_attrs(geom, pset, scene, pose_ids, angles, part_to_left, views)
    # Rays are the same for every pose: keep them when there are several poses and they fit.
    cache_rays = len(pose_ids) > 1 and sum(ray_bytes(geom, scene["supersample"], c)
                                           for c in ("left", "right")) <= RAY_CACHE_BYTES
    caches = {"left": {} if cache_rays else None, "right": {} if cache_rays else None}
    # PNG encoding releases the GIL: one writer thread overlaps it with the next rendering.
    with output_store(truth_dir / "truth.zarr", "simulate", params=scene, attrs=attrs) as st, \
            ThreadPoolExecutor(max_workers=1) as pool:
        arrays = _create_truth_arrays(st, len(pose_ids), geom)
        pending = []
        for k, (pid, M) in enumerate(zip(pose_ids, part_to_left)):
            mesh = copy.deepcopy(part).transform(M)
            o3d.io.write_triangle_mesh(str(truth_dir / "meshes" / f"{pid}.ply"), mesh)
            caster = raycaster(mesh)
            for ci, camera in enumerate(("left", "right")):
                frames, truth = render_camera(caster, geom, pset, profiles, scene, camera,
                                              (scene["seed"], 1, k, ci), caches[camera])
                folder = archive / "poses" / pid / camera
                folder.mkdir(parents=True)
                for f in pending:           # at most one camera's frames wait in memory
                    f.result()
                pending = [pool.submit(_imwrite, folder / f"{i:03d}.png", frame)
                           for i, frame in enumerate(frames)]
                _store_truth(arrays, camera, k, truth)
        for f in pending:
            f.result()


def scene_pattern_set(scene: dict, projector_size) -> PatternSet:
    """The pattern set a checked scene projects from a projector of ``projector_size`` (w, h)."""
    if scene["patterns"] == "opencv":
        return opencv_pattern_set(*projector_size, inverses=scene["inverses"])
    bits_x, bits_y = scene["bits"]
    return make_pattern_set(*projector_size, bits_x=bits_x, bits_y=bits_y, inverses=scene["inverses"])


def _write_board_views(archive: Path, geom: dict, scene: dict) -> dict:
    """Render and write the checkerboard views; return {name: board_to_left}."""
    n = scene["board_views"]
    if n == 0:
        return {}
    corners, square = scene["board"]["inner_corners"], scene["board"]["square_mm"]
    poses = board_poses(geom, n, corners, square, np.random.default_rng((scene["seed"], 2)))
    to_right = left_to_right(geom)
    views = {}
    cams = (("left", geom["K1"], geom["D1"], np.eye(4)), ("right", geom["K2"], geom["D2"], to_right))
    for ci, (camera, K, D, to_cam) in enumerate(cams):
        folder = archive / "calib" / camera
        folder.mkdir(parents=True)
        size = camera_size(geom, camera)
        rays = pixel_rays(K, D, pixel_centres(*size))   # the same for every view of this camera
        for i, M in enumerate(poses):
            img = render_board_view(K, D, size, to_cam @ M, corners, square,
                                    np.random.default_rng((scene["seed"], 3, i, ci)),
                                    noise=scene["noise"], bit_depth=scene["bit_depth"],
                                    centre_rays=rays, encoding=scene["encoding"])
            _imwrite(folder / f"view{i:02d}.png", img)
    for i, M in enumerate(poses):
        views[f"view{i:02d}"] = M
    return views


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, PNG_PARAMS):
        raise OSError(f"{path}: could not write the image")


def _truth_attrs(geom, pset, scene, pose_ids, angles, part_to_left, views) -> dict:
    w, h = geom["image_size"]
    return {
        "K1": geom["K1"], "D1": geom["D1"], "K2": geom["K2"], "D2": geom["D2"],
        "R": geom["R"], "T": geom["T"], "image_size": [w, h],
        "image_size_right": list(camera_size(geom, "right")),
        "right_centre": geom["right_centre"],
        "projector": {"width": pset.width, "height": pset.height, "K": geom["proj_K"],
                      "left_to_projector": geom["left_to_proj"], "centre": geom["proj_centre"],
                      "convention": PROJECTOR_CONVENTION},
        "sequence": list(pset.sequence),
        "poses": pose_ids,
        "part_to_left": {p: M for p, M in zip(pose_ids, part_to_left)},
        "turntable": {"axis": geom["axis_dir"], "point": geom["axis_point"],
                      "step_deg": scene["step_deg"], "angles_deg": angles},
        "board": {**scene["board"], "board_to_left": views,
                  "convention": "inner corner (i, j) at (i*square_mm, j*square_mm, 0) in the "
                                "board frame; OpenCV object-point order"},
        "scene": scene,
        "seed": scene["seed"],
        "units": "mm, px; left camera frame is the world frame",
    }


_TRUTH = {  # name: (dtype, units, description); C = left / right, O = the other camera
    "depth": ("float32", "mm", "Z in the C camera frame of the surface point at the pixel "
                               "centre; NaN where none"),
    "proj_u": ("float32", "projector px", "true continuous projector column of that point "
                                          "(pixel i covers [i, i+1)); NaN where not lit"),
    "proj_v": ("float32", "projector px", "true continuous projector row; NaN where not lit"),
    "visible": ("bool", "1", "a surface point is seen at the pixel centre"),
    "lit": ("bool", "1", "that point is inside the projector image, faces it, unshadowed"),
    "seen_by_other": ("bool", "1", "that point is visible, unoccluded and inside the image "
                                   "of the O camera"),
}


def _truth_name(camera: str, key: str) -> str:
    """Store path of truth ``key`` of ``camera``; the contract names the left depth "depth"."""
    other = "right" if camera == "left" else "left"
    if key == "depth" and camera == "left":
        return "depth"
    return f"{camera}/{key if key != 'seen_by_other' else f'seen_by_{other}'}"


def _create_truth_arrays(st, n_poses: int, geom: dict) -> dict:
    arrays = {}
    for camera, other in (("left", "right"), ("right", "left")):
        w, h = camera_size(geom, camera)
        chunks = (1, h, w) if h * w <= (1 << 22) else None   # else the store's row bands
        for key, (dtype, units, desc) in _TRUTH.items():
            desc = desc.replace("C camera", f"{camera} camera").replace("O camera", f"{other} camera")
            path = _truth_name(camera, key)
            arrays[path] = st.create(path, (n_poses, h, w), dtype, ["pose", "y", "x"], units,
                                     chunks=chunks, description=desc)
    return arrays


def _store_truth(arrays: dict, camera: str, k: int, truth: dict) -> None:
    for key, value in truth.items():
        arrays[_truth_name(camera, key)][k] = value
