"""Benchmark decode: accuracy against ground truth, speed and memory at paper resolution.

Parts:
  * synthetic: known smooth camera -> projector maps (slscan._decode_synth), paper and
    OpenCV pattern sets, minified (2.4 projector px per camera px) and magnified views.
  * sim: archives rendered by slscan.sim.simulate, against truth.zarr (left and right
    cameras, every pose): of the pixels that camera and projector both see (truth visible &
    lit) and that the decoder does not call saturated (a sensor limit: the fraction is
    reported), more than one camera px from a stripe boundary, the fraction with the true stripe index, the
    RMS and 99th percentile of the continuous coordinate error, and how often the shadow
    mask agrees with the projector's true visibility (all pixels). Of those with a valid
    index: the fraction with a coordinate, the ones without counted per cause (the rule
    whose relaxation gives them one), the accuracy of the extrapolated coordinates
    apart from the interpolated ones, and, for the pixels whose stripe has one located
    boundary along its row, what cuts the stripe's run on the other side (a mixed pixel
    of the amplitude-step test, a shadow, low contrast, another stripe, the border).
  * speed: one paper-resolution camera (3856 x 2764, 30 frames uint8, from memory): wall
    and CPU time of decode (indices, masks and both continuous coordinates) with 2 threads,
    and the peak memory it allocates (tracemalloc).

Usage: python bench/decode.py [--skip-sim] [--skip-speed] [--sim-size W H]
Prints a table and writes bench/out/decode.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from slscan import reasons
from slscan._decode_synth import remap_views, render_views
from slscan.decode import decode
from slscan.patterns import make_pattern_set, stripe_edges, stripe_index

OUT = Path(__file__).resolve().parent / "out" / "decode.json"
OPENCV = make_pattern_set(1280, 800, 11, 10, 1, 1, sequence=(
    [f"x{k}{i}" for k in range(10, -1, -1) for i in ("", "i")]
    + [f"y{k}{i}" for k in range(9, -1, -1) for i in ("", "i")] + ["white", "black"]))


def far_from_edges(true, pset, axis, min_px=1.0):
    """Pixels more than ``min_px`` camera px from a stripe boundary (NaN: not far)."""
    edges = stripe_edges(pset, axis)
    gy, gx = np.gradient(true)
    pos = np.searchsorted(edges, np.nan_to_num(true, nan=-1.0))
    lo = edges[np.clip(pos - 1, 0, edges.size - 1)]
    hi = edges[np.clip(pos, 0, edges.size - 1)]
    to_edge = np.minimum(np.abs(true - lo), np.abs(hi - true))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.nan_to_num(to_edge / np.hypot(gx, gy), nan=0.0) > min_px


def score(dec, pset, true_u, true_v, seen, lit) -> dict:
    """Accuracy figures of one decoded view (see the module docstring)."""
    row = {"seen_px": int(seen.sum()),
           "saturated_fraction_of_lit": float(np.mean(dec["reason"][lit] == reasons.SATURATED))}
    for ax, true, name in (("x", true_u, "col"), ("y", true_v, "row")):
        if (ax == "y" and not pset.bits_y) or true is None:
            continue
        far = seen & far_from_edges(true, pset, ax)
        stripe = stripe_index(np.floor(np.nan_to_num(true, nan=0.0)), pset.stripe_px(ax))
        right = dec[name + "_index"] == stripe
        coord = dec[name + "_coord"]
        has = far & np.isfinite(coord)
        err = np.abs(coord[has] - true[has])
        row[f"{ax}_index_ok"] = float(right[far].mean())
        wrong = far & ~right
        rcode = dec["reason" if ax == "x" else "row_reason"][wrong]
        row[f"{ax}_index_wrong_by_reason"] = {reasons.NAMES[int(c)]: int(n) for c, n in
                                              zip(*np.unique(rcode, return_counts=True))}
        row[f"{ax}_coord_fraction"] = float(has.sum() / max(far.sum(), 1))
        row[f"{ax}_rms_px"] = float(np.sqrt(np.mean(err ** 2)))
        row[f"{ax}_p99_px"] = float(np.percentile(err, 99))
    row["shadow_agree"] = float(((dec["reason"] == reasons.SHADOW) == ~lit).mean())
    return row


# Relaxing one rule at a time, in this order, tells which rule left a valid-index pixel
# without a coordinate (a pixel that several relaxations recover counts for the first)
CAUSES = [
    ("mixed pixel (max_amplitude_step)", {"max_amplitude_step": None}),
    ("crossing rejected (max_amplitude_change)", {"max_amplitude_change": None}),
    ("one boundary (extrapolate=False; or beyond its limits)",
     {"extrapolate": True, "max_extrapolation_px": None, "max_extrapolation_curvature": 1e9,
      "max_extrapolation_reach": None, "min_extrapolation_stripe_px": 0.0}),
]
OTHER = "other (no two whole stripes beyond, stripe twice in a line, outside its stripe)"


def _run_ends(s):
    """Per pixel of ``s`` (lines along rows): x of the first and last pixel of its run of
    equal values."""
    h, w = s.shape
    x = np.broadcast_to(np.arange(w), (h, w))
    starts = np.ones((h, w), bool)
    starts[:, 1:] = s[:, 1:] != s[:, :-1]
    ends = np.ones((h, w), bool)
    ends[:, :-1] = s[:, :-1] != s[:, 1:]
    first = np.maximum.accumulate(np.where(starts, x, 0), axis=1)
    last = np.minimum.accumulate(np.where(ends, x, w - 1)[:, ::-1], axis=1)[:, ::-1]
    return first, last


def cut_by(dec, missing) -> dict:
    """What ends the run of the stripe of each ``missing`` pixel (no column coordinate) on the
    side with no located boundary: counts per cause (both sides unbounded: 'both sides';
    the pixel itself masked by the amplitude-step test: counted apart)."""
    from slscan.decode import DEFAULTS, NoiseModel, _amplitude_steps
    s = dec["col_index"].astype(np.int32)
    amp = dec["contrast"]                        # W - B as decode had it (integer DN)
    # the step's noise floor as decode computes it: 2 n_sigma sigma at the level (W + B) / 2
    model = NoiseModel(**{k: dec["quality"]["noise_model"][k + s_]
                          for k, s_ in (("a", "_dn2"), ("b", "_dn"), ("level", "_dn"))})
    level = dec["white"].astype(np.float32) - 0.5 * amp.astype(np.float32)
    floor = np.minimum(np.ceil(2.0 * DEFAULTS["n_sigma"] * model.sigma(level)),
                       np.iinfo(amp.dtype).max).astype(amp.dtype)
    step = _amplitude_steps(amp, DEFAULTS["max_amplitude_step"], 1, floor) > 0
    s = np.where(step, -1, s)                    # as the coordinate pass sees the line
    first, last = _run_ends(s)
    y, x = np.nonzero(missing & (s >= 0))
    w = s.shape[1]
    own = s[y, x]
    labels = np.full(y.size, "", object)
    sides = []
    for nx, inside in ((first[y, x] - 1, first[y, x] > 0), (last[y, x] + 1, last[y, x] < w - 1)):
        nx = np.clip(nx, 0, w - 1)
        nb = s[y, nx]
        located = inside & (nb >= 0) & (np.abs(nb - own) >= 1) & (np.abs(nb - own) <= DEFAULTS["max_jump"])
        why = np.full(y.size, "another stripe (jump > max_jump)", object)
        why[nb == own] = "?"
        why[~inside] = "image border"
        inv = inside & (nb < 0)
        r = dec["reason"][y, nx]
        why[inv & step[y, nx] & (r == reasons.VALID)] = "mixed pixel (amplitude step)"
        for code, name in reasons.NAMES.items():
            if code != reasons.VALID:
                why[inv & (r == code)] = name
        sides.append((located, why))
    (la, wa), (lb, wb) = sides
    labels[la & ~lb] = wb[la & ~lb]
    labels[lb & ~la] = wa[lb & ~la]
    labels[~la & ~lb] = "both sides"
    labels[la & lb] = "both located (crossing rejected, stripe twice in the line, range)"
    keys, n = np.unique(labels.astype(str), return_counts=True)
    out = {"the pixel itself mixed (amplitude step)": int((missing & (s < 0) & (dec["col_index"] >= 0)).sum()),
           **{str(k): int(c) for k, c in zip(keys, n)}}
    return dict(sorted(out.items(), key=lambda t: -t[1]))


def coverage(frames, pset, dec, true_u, true_v, seen) -> dict:
    """Why valid-index pixels (seen, far from boundaries) have no coordinate, counted per
    cause (and, along x, what cuts the stripes of those without it); and the accuracy of
    the interpolated coordinates apart from those that the limited extrapolation
    (``extrapolate``, on by default) adds."""
    row = {}
    plain = decode(frames, pset, extrapolate=False)
    extra = decode(frames, pset, extrapolate=True)
    relaxed = [decode(frames, pset, **kw) for _, kw in CAUSES]
    for ax, true, name in (("x", true_u, "col"), ("y", true_v, "row")):
        if (ax == "y" and not pset.bits_y) or true is None:
            continue
        far = seen & far_from_edges(true, pset, ax) & (dec[name + "_index"] >= 0)
        coord = dec[name + "_coord"]
        missing = far & np.isnan(coord)
        causes = {}
        for (label, _), d in zip(CAUSES, relaxed):
            got = missing & np.isfinite(d[name + "_coord"])
            causes[label] = int(got.sum())
            missing &= ~got
        causes[OTHER] = int(missing.sum())
        if ax == "x":
            row["x_no_coord_stripe_cut_by"] = cut_by(dec, far & np.isnan(coord))
        row[f"{ax}_coord_fraction_of_valid_index"] = float(np.isfinite(coord)[far].mean())
        row[f"{ax}_no_coord_by_cause"] = causes
        interp = far & np.isfinite(plain[name + "_coord"])
        extrap = far & np.isfinite(extra[name + "_coord"]) & ~interp
        row[f"{ax}_coord_fraction_with_extrapolation"] = float(
            np.isfinite(extra[name + "_coord"])[far].mean())
        for label, sel, c in (("interpolated", interp, plain), ("extrapolated", extrap, extra)):
            err = np.abs(c[name + "_coord"] - true)
            row[f"{ax}_{label}_px"] = int(sel.sum())
            row[f"{ax}_{label}_rms_px"] = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else None
            row[f"{ax}_{label}_p99_px"] = float(np.percentile(err[sel], 99)) if sel.any() else None
    return row


def synthetic_part() -> list:
    cases = [
        ("paper, minified, noise 1.5", make_pattern_set(), {}),
        ("paper, ~4 cam px / proj px", make_pattern_set(), {"u_range": (300, 380), "v_range": (200, 260)}),
        ("paper, no inverses", make_pattern_set(inverses=False), {}),
        ("paper, noise 4, blur 1.5", make_pattern_set(), {"noise_dn": 4.0, "blur_px": 1.5}),
        ("paper, sharp stripes (no blur)", make_pattern_set(), {"blur_px": 0.0}),
        ("paper, sharp stripes, noise 4", make_pattern_set(), {"blur_px": 0.0, "noise_dn": 4.0}),
        ("opencv 11+10, ~3 cam px / proj px", OPENCV, {"u_range": (500, 600), "v_range": (300, 380)}),
    ]
    rows = []
    for label, pset, kw in cases:
        kw = {"noise_dn": 1.5, "shadow_box": (60, 140, 80, 200), "bright_box": (300, 360, 400, 500), **kw}
        view = render_views(pset, 480, 640, **kw)
        dec = decode(view["frames"], pset)
        seen = view["lit"] & ~view["saturated"]
        rows.append({"case": "synthetic: " + label,
                     **score(dec, pset, view["u"], view["v"], seen, view["lit"])})
    return rows


def sim_part(size) -> list:
    try:
        from slscan.sim import simulate
        from slscan.rig import load_rig, pattern_set
        import zarr
    except ImportError as e:             # the simulator is not there yet
        return [{"case": f"sim: not run ({e})"}]
    rows = []
    scenes = [("vessel", {"workpiece": "vessel"}),
              ("bracket, shiny", {"workpiece": "bracket", "specular": 0.5})]
    with tempfile.TemporaryDirectory(prefix="slscan-bench-decode-") as tmp:
        for label, extra in scenes:
            spec = {"width": size[0], "height": size[1], "poses": 2, "board_views": 0, "seed": 5, **extra}
            try:
                archive = simulate(Path(tmp) / label.split(",")[0], spec)
            except Exception as e:       # noqa: BLE001 - a scene the simulator cannot do yet
                rows.append({"case": f"sim {label}: simulate failed ({type(e).__name__}: {e})"})
                continue
            pset = pattern_set(load_rig(archive / "rig.yaml"))
            truth = zarr.open_group(str(archive.with_name(archive.name + ".truth") / "truth.zarr"), mode="r")
            poses = list(truth.attrs["poses"])
            for i, pose in enumerate(poses):
                for cam in ("left", "right"):
                    files = sorted((archive / "poses" / pose / cam).glob("*.png"))
                    frames = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files])
                    dec = decode(frames, pset)
                    tu = np.asarray(truth[f"{cam}/proj_u"][i], np.float64)
                    tv = np.asarray(truth[f"{cam}/proj_v"][i], np.float64)
                    lit = (np.asarray(truth[f"{cam}/lit"][i], bool)
                           & np.asarray(truth[f"{cam}/visible"][i], bool))
                    seen = lit & (dec["reason"] != reasons.SATURATED)
                    rows.append({"case": f"sim {label} {size[0]}x{size[1]}: pose {pose} {cam}",
                                 **score(dec, pset, tu, tv, seen, lit),
                                 **coverage(frames, pset, dec, tu, tv, seen)})
    return rows


def speed_part() -> dict:
    h, w = 2764, 3856
    pset = make_pattern_set()
    t0 = time.perf_counter()
    frames = remap_views(pset, h, w)
    render_s = time.perf_counter() - t0
    decode(frames, pset, threads=2)                        # warm-up (page faults, imports)
    walls, cpus = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        dec = decode(frames, pset, threads=2)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    t0 = time.perf_counter()
    decode(frames, pset, threads=1)
    wall_1 = time.perf_counter() - t0
    tracemalloc.start()
    decode(frames, pset, threads=2)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    outputs = sum(v.nbytes for v in dec.values() if isinstance(v, np.ndarray))
    return {"case": f"speed: paper camera {w}x{h}, 30 frames uint8",
            "wall_s_best_of_3": round(min(walls), 3), "wall_s_median": round(float(np.median(walls)), 3),
            "cpu_s_best": round(min(cpus), 3), "wall_s_1_thread": round(wall_1, 3),
            "peak_alloc_mb": round(peak / 2 ** 20, 1), "of_which_outputs_mb": round(outputs / 2 ** 20, 1),
            "frames_mb": round(frames.nbytes / 2 ** 20, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "load_avg_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
            "render_s": round(render_s, 1),
            "x_coord_fraction_of_valid": round(dec["quality"]["x"]["coord_fraction_of_valid"], 4)}


def table(rows) -> str:
    keys = ["x_index_ok", "y_index_ok", "x_rms_px", "x_p99_px", "y_rms_px", "y_p99_px",
            "x_coord_fraction", "shadow_agree"]
    lines = [f"{'case':58s} " + " ".join(f"{k:>16s}" for k in keys)]
    for r in rows:
        if "x_index_ok" not in r:
            continue
        cells = [f"{r[k]:16.4f}" if isinstance(r.get(k), float) else f"{'-':>16s}" for k in keys]
        lines.append(f"{r['case'][:58]:58s} " + " ".join(cells))
    return "\n".join(lines)


def cause_table(rows) -> str:
    """Per simulated view and axis: the coordinate fraction of valid-index pixels, the
    missing ones per cause, and interpolated / extrapolated accuracy."""
    short = ["step", "change", "1 bound", "other"]
    lines = [f"{'case':44s} ax {'coord':>7s} " + " ".join(f"{k:>7s}" for k in short)
             + f" {'interp rms/p99':>15s} | extrapolate=True: {'coord':>6s} {'new n':>6s} {'rms/p99':>13s}"]
    for r in rows:
        for ax in "xy":
            causes = r.get(f"{ax}_no_coord_by_cause")
            if causes is None:
                continue
            def f(v):
                return "-" if v is None else f"{v:.3f}"
            lines.append(
                f"{r['case'][-44:]:44s} {ax}  {r[f'{ax}_coord_fraction_of_valid_index']:7.4f} "
                + " ".join(f"{n:7d}" for n in causes.values())
                + f" {f(r[f'{ax}_interpolated_rms_px']):>7s}/{f(r[f'{ax}_interpolated_p99_px']):<7s}"
                + f" | {'':17s} {r[f'{ax}_coord_fraction_with_extrapolation']:6.4f}"
                + f" {r[f'{ax}_extrapolated_px']:6d} {f(r[f'{ax}_extrapolated_rms_px']):>6s}/"
                + f"{f(r[f'{ax}_extrapolated_p99_px']):<6s}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--sim-size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    args = ap.parse_args()
    result = {"accuracy": synthetic_part()}
    if not args.skip_sim:
        result["accuracy"] += sim_part(args.sim_size)
    print(table(result["accuracy"]))
    if not args.skip_sim:
        print("\nvalid-index pixels (seen, > 1 px from a boundary) without a coordinate, per cause:")
        print(cause_table(result["accuracy"]))
        print("\nalong x, what cuts the stripes of valid-index pixels without a coordinate:")
        for r in result["accuracy"]:
            if "x_no_coord_stripe_cut_by" in r:
                print(f"{r['case'][-44:]:44s} " + ", ".join(
                    f"{k}: {v}" for k, v in r["x_no_coord_stripe_cut_by"].items()))
    for r in result["accuracy"]:
        if "x_index_ok" not in r:
            print(r["case"])
    if not args.skip_speed:
        result["speed"] = speed_part()
        print("\n" + "\n".join(f"{k:28s} {v}" for k, v in result["speed"].items()))
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {OUT}")


if __name__ == "__main__":
    main()
