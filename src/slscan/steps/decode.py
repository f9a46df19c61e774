"""decode: every pose's Gray-code frames → stripe indices, projector coordinates, reasons."""

from __future__ import annotations

import logging
from functools import partial

import numpy as np
import zarr
from dask.system import CPU_COUNT

from .. import reasons
from ..archive import CAMERAS
from ..decode import decode, decodes_row_code
from ..parallel import map_tasks, threads_per_task
from ..patterns import PatternSet, from_rig
from ..errors import SlscanError
from ..store import open_store, output_store, task_output
from ..stripe_width import (MIN_STRIPE_PX, bit_pair_reader, camera_widths, coded_bits,
                            decoded_set, levels_of)

log = logging.getLogger("slscan")
STAGE = "decode"
MAPS = {  # name: (dtype (None: the frames'), units, description)
    "col_index": ("int16", "stripe", "column stripe index of the decoded code (attrs "
                  "decoded_patterns), -1 invalid"),
    "row_index": ("int16", "stripe", "row stripe index of the decoded code (attrs "
                  "decoded_patterns), -1 invalid or no row code"),
    "col_coord": ("float32", "projector px", "continuous projector column u, NaN invalid"),
    "row_coord": ("float32", "projector px", "continuous projector row v, NaN invalid"),
    "contrast": (None, "DN", "white - black contrast (the frames' dtype)"),
    "reason": ("uint8", "code", "0 valid, else why not (slscan.reasons)"),
    "row_reason": ("uint8", "code", "why the row code alone failed (row_index -1 with reason 0)"),
}
# a camera with less than this share of decoded pixels did not see the patterns at all
FAILED_POSE_SHARE = 0.002
# clipping that costs more than this share of a camera's lit pixels their depth is said: a
# highlight smaller than that is a spot the other poses cover; larger, the exposure is the
# user's to shorten (slscan cannot measure a clipped stripe boundary)
OVEREXPOSED_SHARE = 0.05


def pose_verdict(reason_counts: dict, white: np.ndarray, located: int | None = None) -> tuple:
    """(failed, why) of one camera: a pose fails when almost nothing decodes.

    ``reason_counts``: pixels per reason name (the decoder's ``quality["x"]["reason_counts"]``).
    ``located``: of the decoded pixels, those with a column coordinate (None: all of them);
    a stripe without located boundaries has nothing to match. Why is told from the white
    frame: mostly at the sensor's maximum is overexposure (every frame saturated reads as
    white = black, i.e. as a shadow), else a dark scene.
    """
    valid_name = reasons.NAMES[reasons.VALID]
    decoded = reason_counts.get(valid_name, 0) / max(white.size, 1)
    valid = decoded if located is None else min(decoded, located / max(white.size, 1))
    if valid >= FAILED_POSE_SHARE:
        return False, None
    if decoded >= FAILED_POSE_SHARE:
        return True, (f"{100 * decoded:.2f}% of pixels decoded, {100 * valid:.2f}% with their "
                      "stripe boundaries located (finer stripes than the camera resolves? "
                      "decode: min_stripe_px)")
    full = np.iinfo(white.dtype).max if white.dtype.kind in "ui" else float(np.nanmax(white))
    if float(np.mean(white >= full)) > 0.5:
        hint = "saturated: exposure too long or projector too bright?"
    elif float(np.percentile(white, 99)) < 0.1 * full:
        hint = "all dark: projector off or not aimed at the part?"
    else:
        others = {k: n for k, n in reason_counts.items() if k != valid_name and n}
        hint = max(others, key=others.get) if others else "?"
    return True, f"{100 * valid:.2f}% of pixels decoded ({hint})"


def _decode_camera(item, ingest, tmp_store, params, pset, keep, measure=False):
    """Decode one camera of one pose with ``pset``, made of the frames ``keep`` of the
    archive's sequence (None: all); one task. Returns its summary, with ``widths``
    (:func:`~slscan.stripe_width.camera_widths`) where ``measure``."""
    index, cam = item
    frames = zarr.open_group(ingest, mode="r")[f"{cam}/frames"]
    out = task_output(tmp_store)
    stack = frames[index] if keep is None else frames.get_orthogonal_selection((index, keep))
    res = decode(stack, pset, **params)
    for name in MAPS:
        out[f"{cam}/{name}"][index] = res[name]
    out[f"{cam}/white"][index] = res["white"]
    # the column code's reasons are the pixels' reasons: the decoder has counted them
    by_reason = dict(res["quality"]["x"]["reason_counts"])
    located = int(np.count_nonzero(res["col_coord"] == res["col_coord"]))    # not NaN
    failed, why = pose_verdict(by_reason, res["white"], located)
    summary = {"failed": failed, "why": why, "quality": res.get("quality"), "reason_counts": by_reason}
    if decodes_row_code(pset):
        summary["row_code"] = row_code_counts(res)
    if measure:
        # along the image axis decode found each code to change along
        summary["widths"] = camera_widths(bit_pair_reader(stack.__getitem__, pset.sequence),
                                          coded_bits(pset), res["quality"]["turned"])
    return summary


# poses decoded with every bit, first to last, until one tells the finest stripes' width
LEVEL_POSES = 3


def first_levels(decode_pose, n_poses: int, bits: dict, min_stripe_px: float) -> tuple:
    """(levels, summaries): the :func:`~slscan.stripe_width.levels_of` of the first pose
    whose cameras tell the column code's width, up to pose :data:`LEVEL_POSES` - 1 (the
    first may have failed), each code's entry holding that ``pose`` (its index); and the
    summaries of the poses so decoded, in order.

    ``decode_pose``: pose index -> its cameras' summaries, each with its ``widths``
    (:func:`~slscan.stripe_width.camera_widths`), which are taken out.
    """
    done, levels, i = [], {}, 0
    for i in range(min(LEVEL_POSES, n_poses)):
        cams = decode_pose(i)
        done += cams
        levels = levels_of([c.pop("widths") for c in cams], bits, min_stripe_px)
        if levels.get("x", {}).get("stripe_px") is not None:
            break
    for lv in levels.values():
        lv["pose"] = i
    return levels, done


def levels_note(levels: dict, pset: PatternSet, min_stripe_px: float, poses) -> str | None:
    """One line where finest bits are left out (:func:`first_levels`), else None."""
    parts = []
    for ax, lv in levels.items():
        m = lv["dropped_bits"]
        if m:
            code = AXIS_CODES[ax]
            parts.append(f"the {f'{m} ' * (m > 1)}finest {code} bit{'s' * (m > 1)} ({code} stripes of "
                         f"{pset.stripe_px(ax):.3g} projector px, about {lv['stripe_px']:.2g} camera px "
                         f"wide) left out: {code} stripes of {pset.stripe_px(ax) * 2 ** m:.3g} "
                         f"projector px (about {lv['stripe_px'] * 2 ** m:.2g} camera px) decoded")
    if not parts:
        return None
    pose = poses[next(iter(levels.values()))["pose"]]
    return (f"the cameras see the finest stripes narrower than {min_stripe_px:g} camera px (pose "
            f"{pose}, the narrower camera), so that most hold no whole pixel between the two "
            "their boundaries cut and the boundaries they place are far noisier: "
            + "; ".join(parts) + " (decode: min_stripe_px). A pattern set whose finest stripes a "
            "camera resolves would need fewer frames")


def camera_quality(summary: dict, cam: str) -> dict:
    """The decoder's ``quality`` of one camera in a pose's summary ({} where it has none)."""
    return (summary.get(cam) or {}).get("quality") or {}


def decode_notes(summaries) -> list:
    """What decoding had to make do without (no inverses, no white frame, no row code, ...):
    the decoder's notes of every pose and camera, each once, in the order first met."""
    notes = {}
    for s in summaries:
        for cam in CAMERAS:
            for note in camera_quality(s, cam).get("notes") or []:
                notes.setdefault(note, None)
    return list(notes)


def _worst_above(shares, limit) -> tuple | None:
    """(share, pose, camera, poses above): the largest of ``shares`` ((share, pose, camera)
    each) over ``limit``, and how many poses have one over it; None where none has."""
    above = [t for t in shares if t[0] > limit]
    if not above:
        return None
    return (*max(above), len({pose for _, pose, _ in above}))


def exposure_note(summaries) -> str | None:
    """One line for the archive where clipping costs a camera more than
    :data:`OVEREXPOSED_SHARE` of its lit pixels (the worst pose and camera, and how many
    poses), else None."""
    worst = _worst_above([(camera_quality(s, cam).get("overexposed_fraction_of_lit") or 0.0,
                           s["pose"], cam) for s in summaries for cam in CAMERAS], OVEREXPOSED_SHARE)
    if worst is None:
        return None
    share, pose, cam, n_poses = worst
    return (f"overexposed: clipping leaves {100 * share:.1f} % of the lit pixels of pose {pose} "
            f"({cam} camera) without depth ({n_poses} of {len(summaries)} poses above "
            f"{100 * OVEREXPOSED_SHARE:.0f} %): the lit pattern clips beside the stripe boundaries, "
            "or pattern and inverse both clip; a shorter exposure or a dimmer projector would "
            "measure them")


# The row code decodes where the column code does, but at the rims of surfaces that run
# along the rows: 1.3 % and 0.7 % of the real statue's decoded pixels lack a row stripe, the
# simulated vessel's none. Far more without one, the row frames were not seen as the rig's
# pattern list says (clipped, or a projector turned): the pose is matched on the column code
# alone, which is what matching needs, but without the rows' check against a wrong stripe
# (or, where the matchers follow the row code, not at all).
ROW_CODE_LOST_SHARE = 0.25


def row_code_counts(res: dict) -> dict:
    """``decoded``: a camera's decoded pixels (reason valid); ``without``: those of them
    without a row stripe (row index -1). ``res``: :func:`~slscan.decode.decode`'s result."""
    decoded = res["reason"] == reasons.VALID
    return {"decoded": int(np.count_nonzero(decoded)),
            "without": int(np.count_nonzero(decoded & (res["row_index"] < 0)))}


def row_code_note(summaries) -> str | None:
    """One line for the archive where more than :data:`ROW_CODE_LOST_SHARE` of a camera's
    decoded pixels have no row stripe (the worst pose and camera, and how many poses), else
    None (also where the pattern set has no row code)."""
    worst = _worst_above([(rc["without"] / rc["decoded"], s["pose"], cam) for s in summaries
                          for cam in CAMERAS for rc in [(s.get(cam) or {}).get("row_code")]
                          if rc and rc["decoded"]], ROW_CODE_LOST_SHARE)
    if worst is None:
        return None
    share, pose, cam, n_poses = worst
    return (f"the row code is missing on {100 * share:.0f} % of the decoded pixels of pose {pose} "
            f"({cam} camera; {n_poses} of {len(summaries)} poses above "
            f"{100 * ROW_CODE_LOST_SHARE:.0f} %): those pixels are matched on the column code "
            "alone, without the check of the rows between the cameras that rejects a pixel "
            "matched to a wrong stripe (and where the baseline runs down the images, so that "
            "the matchers follow the row code, they have no depth). Its frames did not decode "
            "as the rig's pattern list says: clipped, too faint, or a projector turned against "
            "the list")


# Located stripe boundaries that lock to the pixel grid are said where both hold:
# - decode's ``boundary_locking_px`` is over LOCKED_PX (camera px RMS). Evenly spread
#   positions read ~0.01 px (the real statue 0.006-0.009, the paper-size simulation 0.009);
#   but the T-joint's flat faces, whose boundaries repeat at a few phases, read up to 0.056
#   however blurred (the phases are the geometry's there, not the pixels'). A sharp
#   projector seen through 2 x 2 rays a pixel reads 0.12-0.13; one ray a pixel 0.27-0.29.
# - and ``unmixed_boundary_share`` is over UNMIXED_SHARE: boundaries with neither pixel
#   graded by it. A camera that integrates over its pixels leaves ~20 % at the sharpest;
#   every simulated default and the real statue below 0.06 (mostly 0); the 2 x 2 rays 0.45,
#   the one ray 1.0, one ray and a projector blur of 0.3 px 0.33 (locking 0.06 px, and
#   four times the default's error).
LOCKED_PX = 0.05
UNMIXED_SHARE = 0.25
AXIS_CODES = {"x": "column", "y": "row"}


def worst_locking(summaries, codes=("column", "row")) -> dict | None:
    """The pose, camera and code (of ``codes``) whose boundaries lock to the pixel grid the
    most, where they lock by more than :data:`LOCKED_PX` with more than
    :data:`UNMIXED_SHARE` of them unmixed (``px``, ``pose``, ``camera``, ``code``, and
    ``n_poses`` so); else None."""
    locked = [(q.get("boundary_locking_px"), s["pose"], cam, ax)
              for s in summaries for cam in CAMERAS for ax in AXIS_CODES
              if AXIS_CODES[ax] in codes
              for q in [camera_quality(s, cam).get(ax) or {}]
              if (q.get("boundary_locking_px") or 0.0) > LOCKED_PX
              and (q.get("unmixed_boundary_share") or 0.0) > UNMIXED_SHARE]
    if not locked:
        return None
    px, pose, cam, ax = max(locked)
    return {"px": px, "pose": pose, "camera": cam, "code": AXIS_CODES[ax],
            "n_poses": len({p for _, p, _, _ in locked})}


def locking_note(summaries) -> str | None:
    """One line for the archive where the located stripe boundaries lock to the pixel grid
    (:func:`worst_locking`), else None."""
    w = worst_locking(summaries)
    if w is None:
        return None
    return (f"stripe boundaries lock to the pixel grid: their positions between two pixels "
            f"bunch at a few places instead of spreading evenly (pose {w['pose']}, {w['camera']} "
            f"camera, {w['code']} code: {w['px']:.2f} px RMS from even; {w['n_poses']} of "
            f"{len(summaries)} poses so). The pixels at the boundaries read only a few levels "
            "between dark and lit, so that neither grades where the boundary cuts it (an image "
            "rendered with one or a few rays a pixel and a sharp projector; or a camera that "
            "does not average the light over its pixels: a small fill factor, sharpening, "
            "nearest-neighbour scaling). Each boundary is then located to at least about that "
            "many px, not to the noise, and where this is the code matched along the baseline "
            "the points are off by as many px of disparity. The error is systematic: the local "
            "plane noise does not show it. A projector defocused by about half a camera pixel, "
            "or more rays a pixel, would measure to the noise (one ray a pixel with the "
            "simulator's default projector blur: as accurate as its default)")


def camera_tasks(n_poses: int, cores: int) -> tuple:
    """(items, threads): the decode tasks, ``(pose index, camera)`` each, and the threads
    inside each task.

    A task per pose and camera; where they are fewer than the cores, each shares out the
    idle ones (:func:`~slscan.parallel.threads_per_task`). A lone pose on two cores used to
    decode its cameras one after the other on both cores, so that the second reused the
    first's memory (peak ~0.8 GB): but each camera's frames are read and its maps written
    on one thread, and the other core waited (~0.4 s a camera at paper size). Side by side
    the two cameras fill both cores: the decode stage of one paper-size pose took 2.45 s
    against 2.75 s (mean of 8 paired runs, faster in 7; peak memory about that of two
    poses). The bytes are the same either way.
    """
    items = [(i, cam) for i in range(n_poses) for cam in CAMERAS]
    return items, threads_per_task(len(items), cores)


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: ``ingest``; outputs: ``store`` (decode.zarr, raw grids)."""
    ing = open_store(inputs["ingest"], "ingest")
    poses = ing.attrs["poses"]
    kernel_params = {k: v for k, v in params.items() if v is not None and k != "min_stripe_px"}
    full = from_rig(ing.attrs["rig"])
    min_px = params.get("min_stripe_px", MIN_STRIPE_PX)
    items, threads = camera_tasks(len(poses), CPU_COUNT)   # the threaded scheduler's workers
    kernel_params.setdefault("threads", threads)
    with output_store(outputs["store"], STAGE, params, {"ingest": inputs["ingest"]},
                      {"poses": poses}) as w:
        for cam in CAMERAS:
            frames = ing[f"{cam}/frames"]
            shape = (len(poses),) + frames.shape[2:]
            for name, (dtype, units, desc) in MAPS.items():
                dtype = dtype or frames.dtype       # gray levels: the frames' own type
                w.create(f"{cam}/{name}", shape, dtype, ("pose", "y", "x"), units,
                         fill_value=-1 if dtype == "int16" else None, description=desc,
                         attrs={"legend": reasons.legend()} if name.endswith("reason") else None)
            w.create(f"{cam}/white", shape, frames.dtype, ("pose", "y", "x"), "DN",
                     description="white frame (gray level of the points)")
        task = partial(_decode_camera, ingest=inputs["ingest"], tmp_store=str(w.root.store.root),
                       params=kernel_params)
        # The first pose's cameras decode with every bit and measure the finest stripes'
        # width on the frames they hold (reading them apart cost 0.85 s at paper size); only
        # where bits are to be left out does it decode again, and every pose without them.
        def decode_pose(i):
            return map_tasks(partial(task, pset=full, keep=None, measure=True),
                             [it for it in items if it[0] == i], what="pose cameras")
        levels, done = first_levels(decode_pose, len(poses), coded_bits(full), min_px)
        pset, keep = decoded_set(full, levels)
        if keep is None:
            done += map_tasks(partial(task, pset=full, keep=None), items[len(done):],
                              what="pose cameras")
        else:
            done = map_tasks(partial(task, pset=pset, keep=keep), items, what="pose cameras")
        summaries = [{"pose": p} for p in poses]
        for (i, cam), summary in zip(items, done):
            summaries[i][cam] = summary
        notes = decode_notes(summaries)
        dropped = levels_note(levels, full, min_px, poses)
        if dropped:
            notes.insert(0, dropped)
        for note in notes:      # what the pattern set lacks holds for every pose: said once
            log.warning("archive %s: %s", ing.attrs["archive"], note)
        exposure = exposure_note(summaries)
        if exposure:
            log.warning("archive %s: %s", ing.attrs["archive"], exposure)
        locking = locking_note(summaries)
        if locking:
            log.warning("archive %s: %s", ing.attrs["archive"], locking)
        rows = row_code_note(summaries)
        if rows:
            log.warning("archive %s: %s", ing.attrs["archive"], rows)
        failed = {}
        for s in summaries:
            for cam in CAMERAS:
                if s[cam]["failed"]:
                    failed.setdefault(s["pose"], []).append(f"{cam} camera: {s[cam]['why']}")
        w.set_attrs(pose_summary=summaries, decode_notes=notes, exposure_note=exposure,
                    code_levels=levels, decoded_patterns=pset.to_rig()["patterns"],
                    locking_note=locking, row_code_note=rows,
                    failed_poses={p: "; ".join(v) for p, v in failed.items()})
        for pose, why in failed.items():
            log.warning("archive %s, pose %s failed: %s; the other poses go on",
                        ing.attrs["archive"], pose, "; ".join(why))
        if len(failed) == len(poses):   # raised before the store is finished
            raise SlscanError(f"archive {ing.attrs['archive']}: every pose failed to decode "
                              f"(e.g. pose {poses[0]}: {'; '.join(failed[poses[0]])})")
