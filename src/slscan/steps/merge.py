"""merge: register the rotated poses and merge them into one cloud and mesh (pose 0's frame)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import yaml

from ..errors import SlscanError
from ..merge import (NO_REGISTRATION, hint_disagreement, merge_clouds, mesh_from_cloud,
                     register_poses, write_cloud_ply, write_mesh_ply)
from ..ply import read_ply
from ..store import jsonable, open_store, output_store
from .triangulate import clouds_hold_filled

log = logging.getLogger("slscan")
STAGE = "merge"


def pose_clouds(clouds_dir, poses, failed, include_filled: bool) -> tuple:
    """Per-pose (points, normals), (N, 3) float64 mm each, of triangulate's clouds.

    Parameters
    ----------
    clouds_dir : path-like
        triangulate's ``clouds`` folder: ``<pose>.ply`` for every pose that did not fail.
    poses : list of str
    failed : dict of pose -> why
        A failed pose has no cloud: it gets (0, 3) arrays.
    include_filled : bool
        Keep the filled (interpolated) points too, as far as the clouds hold them
        (triangulate's own ``include_filled``).

    Raises
    ------
    SlscanError
        A working pose's cloud is missing, damaged (a body shorter than its header says) or
        not one triangulate wrote (no normals or filled flags).
    """
    clouds, normals = [], []
    for pose in poses:
        path = Path(clouds_dir) / f"{pose}.ply"
        if pose in failed:
            clouds.append(np.zeros((0, 3)))
            normals.append(np.zeros((0, 3)))
            continue
        if not path.is_file():
            raise SlscanError(f"{path}: pose {pose}'s cloud is missing (rerun triangulate)")
        try:   # slscan's reader: it refuses a truncated body, which open3d's fills with garbage
            c = read_ply(path)
        except ValueError as e:
            why = str(e).removeprefix(f"{path}: ")
            raise SlscanError(f"{path}: pose {pose}'s cloud cannot be read ({why}); rerun triangulate") from None
        if not {"nx", "ny", "nz", "filled"} <= set(c):
            raise SlscanError(f"{path}: pose {pose}'s cloud has no normals or filled flags "
                              "(not a cloud triangulate wrote)")
        keep = slice(None) if include_filled else c["filled"] == 0
        clouds.append(np.column_stack([c["x"], c["y"], c["z"]])[keep].astype(np.float64))
        normals.append(np.column_stack([c["nx"], c["ny"], c["nz"]])[keep].astype(np.float64))
    return clouds, normals


def single_pose(points: np.ndarray, voxel_mm) -> dict:
    """What register_poses returns, for a scan of one pose (identity, nothing to check)."""
    from ..merge import voxel_levels
    levels, spacing = voxel_levels([points], voxel_mm)
    return {"transforms": np.eye(4)[None], "registered": [True], "fitness": [1.0],
            "inlier_rmse_mm": [0.0], "reasons": ["the only pose"], "edges": [],
            "voxel_mm": float(levels[0]), "spacing_mm": float(spacing)}


def uneven_steps(turntable, pose_ids, positions=None, registered=None) -> list:
    """One line per neighbour pair of poses (``pose_ids``, the usable ones in order) that the
    turntable did not turn by the steps their places in the archive (``positions``, their
    indices among its poses; ``range`` when None) are apart (its ``steps_spanned``): the
    same view twice, or steps skipped. A pair across a pose that failed is two steps apart,
    and said only where it is not. A pair with a pose that did not register in the end
    (``registered``, per usable pose; all when None) is not said: that pose's reason is."""
    spans = (turntable or {}).get("steps_spanned") or []
    step = abs(float((turntable or {}).get("step_deg") or 0.0))
    positions = range(len(pose_ids)) if positions is None else positions
    out = []
    for k, m in enumerate(spans):
        apart = positions[k + 1] - positions[k]
        said_by_its_pose = registered is not None and not (registered[k] and registered[k + 1])
        if m != apart and not said_by_its_pose:
            out.append(_uneven_line(f"poses {pose_ids[k]} and {pose_ids[k + 1]}", m, apart, step))
    return out


def _uneven_line(pair: str, m: int, apart: int, step: float) -> str:
    """The line for a pair that turned ``m`` steps of ``step`` deg, ``apart`` places apart."""
    if m == 0:
        between = "" if apart == 1 else f", where their places in the archive are {apart} apart"
        return (f"{pair} show the same view: the turntable did not turn between them "
                f"(registered as one place{between})")
    turned = f"{pair} are {m} turntable step{'s' if m != 1 else ''} of {step:.1f} deg apart, not"
    if apart == 1:
        return f"{turned} one (steps skipped, or poses missing)"
    return (f"{turned} the {apart} their places in the archive give (the turntable skipped or "
            "missed a step)")


def pose_edges(edges, pose_ids) -> list:
    """register_poses' ``edges`` with their ``source`` and ``target`` as pose ids
    (``pose_ids``: the poses it was given, in order; it counts them from 0)."""
    return [{**e, "source": pose_ids[e["source"]], "target": pose_ids[e["target"]]} for e in edges]


def unconnected_detail(k, edges, pose_ids, positions, poses) -> str:
    """What each pair tried with pose ``k`` (an index into ``pose_ids``) gave, where it
    registered to no other: "with pose B (N places apart, across pose A, which failed
    earlier): why; ...".

    ``edges``: register_poses' (indices into ``pose_ids``); ``positions``: each given
    pose's index among the archive's ``poses``. A pair across poses that failed earlier is
    farther apart on the turntable than a step, and overlaps less: those poses are named,
    since rescanning them is what would tie pose ``k`` in.
    """
    given, n = set(positions), len(pose_ids)
    parts = []
    for e in edges:
        if k not in (e["source"], e["target"]) or e["accepted"]:
            continue
        other = e["target"] if e["source"] == k else e["source"]
        lo, hi = sorted((positions[k], positions[other]))
        # the last-to-first neighbour pair goes on round the turntable
        wraps = n > 2 and e["kind"] == "neighbour" and {e["source"], e["target"]} == {n - 1, 0}
        between = [*range(hi + 1, len(poses)), *range(lo)] if wraps else [*range(lo + 1, hi)]
        missing = [poses[m] for m in between if m not in given]
        apart = len(between) + 1
        across = (f", across pose{'s' if len(missing) > 1 else ''} {', '.join(missing)}, which "
                  f"failed earlier" if missing else "")
        parts.append(f"with pose {pose_ids[other]} ({apart} place{'s' if apart != 1 else ''} "
                     f"apart{across}): {e['reason'] or 'not registered'}")
    return "; ".join(parts)


def _write_yaml(path: Path, data) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(yaml.safe_dump(jsonable(data), sort_keys=False))
    os.replace(tmp, path)


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``triangulate``, ``clouds`` (its PLY folder), ``ingest``; outputs: ``store``,
    ``cloud``, ``mesh``, ``poses``."""
    tri = open_store(inputs["triangulate"], "triangulate")
    ing = open_store(inputs["ingest"], "ingest")
    poses = tri.attrs["poses"]
    failed = tri.attrs.get("failed_poses", {})
    include_filled = params.get("include_filled", False)
    if include_filled and not clouds_hold_filled(tri.attrs["parameters"]):
        raise SlscanError(f"archive {ing.attrs['archive']}: merge.include_filled is true but the clouds "
                          "hold no filled points (triangulate.include_filled is false): set "
                          "triangulate.include_filled: true, or merge.include_filled: false")
    clouds, normals = pose_clouds(inputs["clouds"], poses, failed, include_filled)
    usable = [i for i, p in enumerate(poses) if p not in failed and len(clouds[i]) > 0]
    if not usable:
        raise SlscanError(f"archive {ing.attrs['archive']}: no pose has any point to merge")
    hint = ing.attrs["rig"].get("turntable") if params.get("use_turntable_hint", True) else None
    if len(usable) == 1:   # one pose: nothing to register, its own frame is the model's
        reg = single_pose(clouds[usable[0]], params.get("voxel_mm"))
    else:
        # motion: "turntable" (one axis, an angle per pose) or "free" (a part moved by hand)
        # a pose that failed leaves its place on the table empty: its neighbours are two
        # steps apart
        reg = register_poses([clouds[i] for i in usable], [normals[i] for i in usable],
                             voxel_mm=params.get("voxel_mm"), hint=hint, positions=usable,
                             places=len(poses), motion=params.get("motion", "turntable"))
    if not any(reg["registered"]):
        # the first usable pose is the model's frame by definition, whatever its neighbours do
        reg["transforms"][0] = np.eye(4)
        reg["registered"][0] = True
        reg["reasons"][0] = f"reference pose; no other pose registered ({reg['reasons'][0]})"
    n = len(poses)
    ids = [poses[i] for i in usable]
    transforms = np.full((n, 4, 4), np.nan)
    registered = np.zeros(n, bool)
    per_pose = []
    k = 0
    for i, pose in enumerate(poses):
        rec = {"pose": pose, "registered": False, "fitness": None, "rmse_mm": None, "reason": None}
        if i in usable:
            transforms[i] = reg["transforms"][k]
            registered[i] = bool(reg["registered"][k])
            why = reg["reasons"][k]
            if not registered[i] and why == NO_REGISTRATION:
                why += ": " + unconnected_detail(k, reg["edges"], ids, usable, poses)
            rec.update(registered=bool(registered[i]), fitness=float(reg["fitness"][k]),
                       rmse_mm=float(reg["inlier_rmse_mm"][k]), reason=why)
            k += 1
        else:
            rec["reason"] = failed.get(pose, "no points")
        if not rec["registered"]:
            log.warning("pose %s left out of the merged model: %s", pose, rec["reason"])
        per_pose.append(rec)
    idx = [i for i in range(n) if registered[i]]
    # the model keeps the scan's detail: a voxel of about two point spacings
    cloud_voxel = params.get("cloud_voxel_mm") or 2.0 * float(reg["spacing_mm"])
    pts, nrm = merge_clouds([clouds[i] for i in idx], transforms[idx], cloud_voxel,
                            normals=[normals[i] for i in idx])
    verts, tris = mesh_from_cloud(pts, nrm)
    turntable = reg.get("turntable")
    if turntable is not None:  # angles keyed by pose id (register_poses counts usable poses)
        turntable = {**turntable, "angles_deg": {
            poses[usable[k]]: a for k, a in (turntable.get("angles_deg") or {}).items()}}
    step_notes = uneven_steps(turntable, ids, usable, registered[usable])
    for note in step_notes:
        log.warning("archive %s: %s", ing.attrs["archive"], note)
    hint_check = hint_disagreement(turntable, hint) if len(idx) > 1 else None
    if hint_check:
        log.warning("archive %s: %s", ing.attrs["archive"], hint_check)
    attrs = {"poses": poses, "per_pose": per_pose, "voxel_mm": reg["voxel_mm"], "cloud_voxel_mm": cloud_voxel,
             "turntable": turntable, "turntable_hint_check": hint_check, "step_notes": step_notes,
             "edges": pose_edges(reg.get("edges", []), ids), "frame": "left camera of the first registered pose, mm"}
    with output_store(outputs["store"], STAGE, params, dict(inputs), attrs) as w:
        w.write("poses", transforms, ("pose", "row", "col"), "mm",
                description="pose -> reference pose's left camera frame (4x4; NaN: not registered)")
        write_cloud_ply(outputs["cloud"], pts, nrm)
        write_mesh_ply(outputs["mesh"], verts, tris)
        _write_yaml(Path(outputs["poses"]), {
            "frame": attrs["frame"], "voxel_mm": float(reg["voxel_mm"]), "turntable": turntable,
            "poses": [{**r, "transform": None if not r["registered"] else
                       np.round(transforms[i], 6).tolist()} for i, r in enumerate(per_pose)]})
    log.info("merged %d of %d poses: %d points, %d triangles", len(idx), n, len(pts), len(tris))
