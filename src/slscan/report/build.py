"""Assemble one archive's report from its stage stores."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from .. import __version__, reasons
from ..calibrate import K3_F_CRITICAL, MIN_FIELD_COVERAGE
from ..calib_uncertainty import MAX_SHAPE_UNCERTAINTY_MM
from ..evaluate_real import plane_noise
from ..evaluate import distances_to_mesh, open_truth, pose_accuracy, read_mesh
from ..ply import read_ply
from ..triangulate import disparity_to_points
from ..archive import CAMERAS
from ..steps.decode import camera_quality, worst_locking
from ..store import open_store
from . import figures, render
from .page import esc, figure, fmt, matrix, page, table

log = logging.getLogger("slscan")


def _uncertainty_paragraph(u: dict) -> str:
    """The board calibration's jackknife (slscan.calib_uncertainty), in words."""
    if u.get("status") != "estimated":
        return f"<p class=note>Calibration uncertainty not estimated: {esc(u.get('why') or 'no board views')}.</p>"
    high = u["shape_mm"] > MAX_SHAPE_UNCERTAINTY_MM
    return (f'<p class="{"bad" if high else "note"}">Calibration uncertainty at the board\'s distance '
            f'(~{fmt(u["distance_mm"], 0)} mm), from {esc(u["views"])} calibrations each without one '
            f'board view (jackknife, 1 σ): <b>shape ± {fmt(u["shape_mm"], 3)} mm</b> (sizes and form, '
            f'what a part\'s dimensions carry{"; above " + fmt(MAX_SHAPE_UNCERTAINTY_MM, 2) + " mm: more board views would pin it down" if high else ""}); '
            f'position of the points in the left camera frame ± {fmt(u["position_mm"], 3)} mm (depth ± '
            f'{fmt(u["depth_mm"], 3)} mm), of which ± {fmt(u.get("rigid_mm"), 3)} mm is a rigid motion '
            f'of the whole scene, which a cell that registers the scanner by measuring with it takes up'
            f'{" (of " + esc(u["of"]) + ")" if u.get("of") else ""}.</p>')


def _locking_depth(st, poses) -> str:
    """What the boundaries' locking makes in depth: that of the code matched along the
    baseline (:func:`slscan.steps.decode.worst_locking`), at the median depth of its pose,
    where one px of its camera is ``Z**2 / (f b)`` mm of depth. Empty where that code does
    not lock (the other is only a check) or there is no depth to say it at."""
    code = st["calibrate"].attrs.get("matching_code") or "column"
    worst = worst_locking(st["decode"].attrs.get("pose_summary") or [], codes=(code,))
    baseline = st["calibrate"].attrs.get("baseline_mm")
    if not worst or worst["pose"] not in poses or not baseline:
        return ""
    depth = st["triangulate"]["depth"][poses.index(worst["pose"])]
    z = depth[np.isfinite(depth)]
    if z.size == 0:
        return ""
    z_med = float(np.median(z))
    f = float(st["calibrate"]["K1" if worst["camera"] == "left" else "K2"][...][0, 0])
    mm = worst["px"] * z_med ** 2 / (f * float(baseline))
    return (f"; the {esc(code)} code, matched along the baseline, locks by {worst['px']:.2f} px "
            f"(pose {esc(worst['pose'])}, {esc(worst['camera'])} camera): at that pose's median "
            f"depth of {z_med:.0f} mm, at least about <b>{mm:.2f} mm</b> of depth")


def _calibration_section(cal, rect, out: Path) -> str:
    a = cal.attrs
    w, h = a["image_size"]
    rw, rh = a.get("image_size_right") or (w, h)
    size = (f"image {esc(w)} x {esc(h)} px" if (rw, rh) == (w, h) else
            f"images {esc(w)} x {esc(h)} px (left), {esc(rw)} x {esc(rh)} px (right; the rectified "
            f"grid is the left camera's)")
    parts = [f"<p>Source: <b>{esc(a.get('source'))}</b>; {size}; baseline {fmt(a.get('baseline_mm'), 2)} mm; stereo RMS "
             f"reprojection error {fmt(a.get('rms'))} px (left {fmt(a.get('rms_left'))}, right "
             f"{fmt(a.get('rms_right'))}).</p>"]
    rect_size = a.get("rect_size")
    if rect_size and a.get("grid_turned", list(rect_size) != list(a["image_size"])):
        code = a.get("matching_code", "column")
        parts.append(f"<p>The baseline runs down the images: the rectified grid is turned by 90° "
                     f"({esc(rect_size[0])} x {esc(rect_size[1])} px) and matching follows the "
                     f"<b>{esc(code)} code</b>, which runs along the baseline.</p>")
    rows = []
    for cam, K, D in (("left", "K1", "D1"), ("right", "K2", "D2")):
        k, d = cal[K][...], cal[D][...]
        rows.append([cam, k[0, 0], k[1, 1], k[0, 2], k[1, 2], ", ".join(f"{v:.4g}" for v in d)])
    parts.append(table(["camera", "fx (px)", "fy (px)", "cx (px)", "cy (px)", "distortion (k1 k2 p1 p2 k3 ...)"], rows))
    k3_f = a.get("k3_f") or {}
    held = [c for c in ("left", "right") if (a.get("k3_fixed") or {}).get(c) and k3_f.get(c) is not None]
    if held:
        parts.append(f"<p class=note>k3 held at 0 ({', '.join(f'{c}: F = {fmt(k3_f[c], 2)}' for c in held)}, "
                     f"below {fmt(K3_F_CRITICAL, 2)}): over the radius the boards reach, freeing it would "
                     "only fit the corners' noise.</p>")
    cover, std = a.get("field_coverage"), a.get("intrinsics_std_px")
    if cover and std:
        low = min(cover.values()) < MIN_FIELD_COVERAGE
        parts.append(f'<p class="{"bad" if low else "note"}">The board\'s corners reach '
                     f'{fmt(100 * cover["left"], 0)} % (left) and {fmt(100 * cover["right"], 0)} % (right) '
                     f'of the image; beyond them the distortion is extrapolated.</p>')
        parts.append(table(["camera", "± fx (px)", "± fy (px)", "± cx (px)", "± cy (px)"],
                           [[c, std[c]["fx"], std[c]["fy"], std[c]["cx"], std[c]["cy"]] for c in ("left", "right")]) +
                     "<p class=note>Standard deviations of the single-camera fit (OpenCV).</p>")
    parts.append(_uncertainty_paragraph(a.get("uncertainty") or {}))
    angle = float(np.degrees(np.arccos(np.clip((np.trace(cal["R"][...]) - 1) / 2, -1, 1))))
    parts.append(f"<p>Right camera: rotated {fmt(angle, 3)}° from the left; T = "
                 f"{esc(np.round(cal['T'][...], 3).tolist())} mm (left camera frame into the right).</p>")
    parts.append("<details><summary>matrices</summary>" +
                 "".join(f"<b>{k}</b>{matrix(cal[k][...])}" for k in ("K1", "D1", "K2", "D2", "R", "T", "P1", "P2", "Q")) +
                 "</details>")
    sc = a.get("self_calibration") or {}
    if sc.get("status"):
        cls = "bad" if sc["status"] == "refined" else "note"
        parts.append(f'<p class="{cls}">Check against the scan\'s own correspondences: <b>{esc(sc["status"])}</b>'
                     f' — {esc(sc.get("reason") or "")}</p>')
    per_view = a.get("per_view") or []
    used = [v for v in per_view if v.get("rms_px") is not None]
    if used:
        parts.append(figure(figures.bar_chart(
            out / "calib_views.png", [f"{v['camera'][0]}:{v['name']}" for v in used],
            [v["rms_px"] for v in used], "reprojection error per view", "RMS (px)",
            ["#1f77b4" if v["used"] else "#d62728" for v in used]),
            "per-view reprojection error (red: left out)"))
    left_out = [v for v in per_view if not v.get("used")]
    if left_out:
        parts.append("<p>Views left out:</p>" + table(["view", "camera", "RMS (px)", "why"],
                     [[v["name"], v["camera"], v.get("rms_px"), v.get("reason") or ""] for v in left_out]))
    epi = rect.attrs.get("epipolar") or {}
    if epi:
        rows = []
        for pose, c in epi.items():
            cls = "ok" if c.get("ok") else "bad"
            rows.append([pose, c.get("rms_row_px"), c.get("median_disparity_px"), c.get("n_codes"),
                         f'<span class="{cls}">{esc(c.get("verdict"))}</span>'])
        parts.append("<h3>Epipolar check</h3><p class=note>Where the same projector code lands in the two "
                     "rectified images: its rows must agree.</p>" +
                     table(["pose", "RMS row difference (px)", "median disparity (px)", "code blocks", "verdict"], rows))
        vals = [c.get("rms_row_px") or 0.0 for c in epi.values()]
        parts.append(figure(figures.bar_chart(out / "epipolar.png", list(epi), vals,
                                              "epipolar check", "RMS row difference (px)"),
                            "RMS row difference of matched code blocks per pose"))
    return "".join(parts)


def _counts(reason: np.ndarray, filled: np.ndarray, measured: np.ndarray) -> list:
    rows = [["measured", int(measured.sum())], ["filled", int(filled.sum())]]
    for code, n in zip(*np.unique(reason[~measured & ~filled], return_counts=True)):
        if code != reasons.VALID:
            rows.append([f"rejected: {reasons.NAMES.get(int(code), code)}", int(n)])
    return rows


def _overexposed(dec, i: int) -> str | None:
    """'12.3 % (left camera), 8.0 % (right camera)' where clipping costs pose ``i`` depth
    (decode's overexposed_fraction_of_lit, shown from 0.1 %), else None."""
    summary = (dec.attrs.get("pose_summary") or [{}] * (i + 1))[i]
    shares = [(cam, camera_quality(summary, cam).get("overexposed_fraction_of_lit")) for cam in CAMERAS]
    shown = [f"{100 * s:.1f} % ({cam} camera)" for cam, s in shares if s is not None and s >= 0.001]
    return ", ".join(shown) or None


def _pose_section(i, pose, st, out: Path, truth, truth_dir, meshes, failed) -> tuple:
    dec, fine, fill, tri = st["decode"], st["fine"], st["fill"], st["triangulate"]
    p = f"pose_{pose}"
    parts = []
    if pose in failed:
        parts.append(f'<p class="bad">This pose failed: {esc(failed[pose])}</p>')
    parts.append(figure(figures.image(out / f"{p}_white.png", dec["left/white"][i], f"{pose}: white frame (left)"),
                        "white frame, left camera"))
    parts.append(figure(figures.reason_map(out / f"{p}_decode.png", dec["left/reason"][i],
                                           f"{pose}: decode (left, raw grid)"), "why a left pixel did not decode"))
    parts.append(figure(figures.reason_map(out / f"{p}_match.png", fine["reason"][i],
                                           f"{pose}: match (rectified grid)"), "why a rectified left pixel has no match"))
    disp = fill["disparity"][i]
    filled = fill["filled"][i]
    # the organised grid of the pose's points (triangulate stores them in the PLY only)
    pts_grid = disparity_to_points(disp, st["calibrate"]["Q"][...], st["calibrate"]["R1"][...])
    parts.append(figure(figures.scalar_map(out / f"{p}_disparity.png", disp, f"{pose}: disparity", "px"),
                        "disparity x_left - x_right (rectified px)"))
    parts.append(figure(figures.scalar_map(out / f"{p}_depth.png", tri["depth"][i], f"{pose}: depth", "mm",
                                           cmap="turbo"), "depth Z in the left camera frame (mm)"))
    parts.append(figure(figures.image(out / f"{p}_filled.png", (filled * 255).astype(np.uint8),
                                      f"{pose}: filled pixels (white)"), "pixels interpolated by the fill stage"))
    measured = np.isfinite(fine["disparity"][i])
    counts = _counts(fine["reason"][i], filled, measured)
    cloud = st["clouds"] / f"{pose}.ply"
    acc = None
    if cloud.is_file():
        c = read_ply(cloud)
        pts = np.column_stack([c["x"], c["y"], c["z"]])
        nrm = np.column_stack([c["nx"], c["ny"], c["nz"]])
        name = render.render_cloud_png(out / f"{p}_cloud.png", pts, nrm)[0]
        parts.append(figure(name, f"{pose}: point cloud ({len(pts)} points)"))
        if truth is not None:
            acc = pose_accuracy(pts, c["filled"].astype(bool), truth, truth_dir, pose, i,
                                mesh=meshes[pose])
            ok = np.isfinite(pts_grid).all(axis=-1)
            err = np.full(ok.shape, np.nan, np.float32)
            err[ok] = distances_to_mesh(pts_grid[ok], *meshes[pose])
            err[filled] = np.nan
            parts.append(figure(figures.scalar_map(out / f"{p}_error.png", err, f"{pose}: distance to truth",
                                                   "mm", cmap="magma"), "measured points: distance to the true surface"))
    parts.append(table(["pixels (rectified left grid)", "count"], counts))
    over = _overexposed(dec, i)
    if over:
        parts.append(f"<p class=bad>Overexposed: clipping leaves {over} of the lit pixels without "
                     "depth (a shorter exposure would measure them).</p>")
    pts_measured = np.where(filled[..., None], np.nan, pts_grid)
    noise = plane_noise(pts_measured)
    parts.append(f"<p>Local plane noise (RMS residual of planes fitted to 9 x 9 windows of measured "
                 f"points, median over {noise['n_windows']} windows): <b>{fmt(noise['median_mm'])} mm</b>.</p>")
    return "".join(parts), acc


def _merge_section(mrg, st, out: Path, truth, meshes) -> str:
    parts = []
    merged = read_ply(st["merged"])
    pts = np.column_stack([merged["x"], merged["y"], merged["z"]])
    nrm = np.column_stack([merged["nx"], merged["ny"], merged["nz"]]) if "nx" in merged else None
    for k, name in enumerate(render.render_cloud_png(out / "merged.png", pts, nrm, n_views=3)):
        parts.append(figure(name, f"merged cloud, view {k + 1} ({len(pts)} points)"))
    rows = [[r["pose"], "yes" if r["registered"] else '<span class="bad">no</span>', r.get("fitness"),
             r.get("rmse_mm"), esc(r.get("reason") or "")] for r in mrg.attrs["per_pose"]]
    parts.append(table(["pose", "registered", "fitness", "inlier RMSE (mm)", "note"], rows))
    for note in mrg.attrs.get("step_notes") or []:
        parts.append(f'<p class="bad">{esc(note)}</p>')
    if mrg.attrs.get("turntable_hint_check"):
        parts.append(f'<p class="bad">{esc(mrg.attrs["turntable_hint_check"])}</p>')
    if truth is not None:
        ref = next((i for i, r in enumerate(mrg.attrs["per_pose"]) if r["registered"]), 0)
        d = distances_to_mesh(pts, *meshes[mrg.attrs["poses"][ref]])
        parts.append(f"<p>Merged cloud vs truth: RMS {fmt(float(np.sqrt(np.mean(d ** 2))))} mm, "
                     f"99th percentile {fmt(float(np.percentile(d, 99)))} mm over {len(d)} points.</p>")
    return "".join(parts)


def _timings(bench_dir: Path) -> str:
    rows = []
    for f in sorted(bench_dir.glob("*.tsv")):
        with open(f) as fh:
            r = next(csv.DictReader(fh, delimiter="\t"), None)
        if r:
            rows.append([f.stem, float(r["s"]), float(r.get("max_rss") or "nan")])
    if not rows:
        return "<p class=note>No stage timings recorded.</p>"
    return table(["stage", "wall time (s)", "peak memory (MB)"], rows)


def build_report(stores: dict, archive, out_dir: Path, results_dir: Path) -> Path:
    """Write ``out_dir/index.html`` and its figures.

    Parameters
    ----------
    stores : dict of name -> path
        The stage stores (ingest, calibrate, decode, rectify, fine, fill, triangulate, merge).
    archive : path
        The archive (its ``.truth`` sibling adds the ground-truth sections).
    out_dir : Path
        Folder to fill (created).
    results_dir : Path
        ``results/NAME`` (clouds, merged PLY, benchmark files).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    st = {k: open_store(v) for k, v in stores.items()}
    st["clouds"] = results_dir / "clouds"
    st["merged"] = results_dir / "merged.ply"
    ing = st["ingest"]
    name = ing.attrs["archive"]
    poses = ing.attrs["poses"]
    failed = st["decode"].attrs.get("failed_poses") or {}
    truth, truth_dir = open_truth(archive)
    meshes, truth_note = {}, ""
    if truth is not None:
        try:
            meshes = {pose: read_mesh(truth_dir / "meshes" / f"{pose}.ply") for pose in poses}
        except ValueError as e:
            # the ground truth is an extra beside a simulated archive: a damaged one costs
            # the accuracy sections, not the report
            log.warning("report: %s: the ground-truth sections are left out", e)
            truth_note = (f"<p class=bad>The ground truth beside the archive is unusable ({esc(str(e))}): "
                          "the accuracy sections are left out.</p>")
            truth, truth_dir = None, None
    summary = (f"<p>slscan {esc(__version__)}; archive <b>{esc(name)}</b>; "
               f"{len(poses)} poses; matching mode <b>{esc(st['fine'].attrs.get('mode'))}</b>; "
               f"{len(failed)} failed pose(s).</p>")
    notes = st["decode"].attrs.get("decode_notes") or []
    if notes:
        summary += ("<p class=bad>What decoding had to work around:</p><ul>" +
                    "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    exposure = st["decode"].attrs.get("exposure_note")
    if exposure:
        summary += f"<p class=bad>{esc(exposure[:1].upper() + exposure[1:])}.</p>"
    rows = st["decode"].attrs.get("row_code_note")
    if rows:
        summary += f"<p class=bad>{esc(rows[:1].upper() + rows[1:])}.</p>"
    locking = st["decode"].attrs.get("locking_note")
    if locking:
        summary += (f"<p class=bad>{esc(locking[:1].upper() + locking[1:])}"
                    f"{_locking_depth(st, poses)}.</p>")
    summary += truth_note
    sections = [("summary", "Summary", summary)]
    sections.append(("calibration", "Calibration", _calibration_section(st["calibrate"], st["rectify"], out_dir)))
    accuracy = {}
    for i, pose in enumerate(poses):
        body, acc = _pose_section(i, pose, st, out_dir, truth, truth_dir, meshes, failed)
        accuracy[pose] = acc
        sections.append((f"pose-{pose}", f"Pose {pose}", body))
    sections.append(("merged", "Merged model", _merge_section(st["merge"], st, out_dir, truth, meshes)))
    if truth is not None:
        rows = [[p, a["measured"]["rms_mm"], a["measured"]["p99_mm"], a["coverage"], a["coverage_mm"],
                 a["completeness"], a["filled"]["rms_mm"], a["filled_share"]]
                for p, a in accuracy.items() if a]
        sections.append(("truth", "Accuracy against ground truth",
                         "<p class=note>Distance of every point to the true surface (simulated archive); "
                         "coverage: share of the surface both cameras and the projector see with a "
                         "measured point within the radius (0.5 mm, or 0.75 point spacings where the "
                         "scan samples coarser); completeness: share of that surface's left camera "
                         "pixels that a measured point projects to (within 1 px), however far off "
                         "the point is.</p>" +
                         table(["pose", "measured RMS (mm)", "measured p99 (mm)", "coverage",
                                "coverage radius (mm)", "completeness", "filled RMS (mm)",
                                "filled share"], rows)))
    sections.append(("timings", "Stage timings", _timings(results_dir / "benchmarks")))
    html_path = out_dir / "index.html"
    html_path.write_text(page(f"slscan report: {name}", sections))
    return html_path
