"""What the benches share: simulated archives (cached by spec) and pipeline runs."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
WORK = Path(os.environ.get("SLSCAN_BENCH_WORK", REPO / "bench" / "out" / "work"))


def peak_rss_gb() -> float:
    """This process's peak resident memory (GB): VmHWM, the high-water mark of its own
    address space. getrusage's ru_maxrss is not that for a process started by a larger one:
    Linux carries the parent's peak across exec (a worker started by a bench that had just
    rendered a paper-size archive reported the bench's 1.68 GB, whatever it used itself)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2 ** 20
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def simulated(scene: str, **overrides) -> Path:
    """A simulated archive of ``data/scenes/<scene>.yaml`` with ``overrides``; made once, then reused."""
    from slscan.sim import load_scene, simulate
    spec = load_scene(REPO / "data" / "scenes" / f"{scene}.yaml")
    spec.update(overrides)
    key = hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:10]
    out = WORK / f"{scene}-{spec['width']}x{spec['height']}-{key}"
    if not (out / "rig.yaml").is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        simulate(out, spec)
        print(f"simulated {out.name} in {time.perf_counter() - t:.1f} s", flush=True)
    return out


def run_pipeline(archive: Path, results: Path, mode: str = "precise", cores: int = 2,
                 fresh: bool = True) -> Path:
    """``slscan run`` on one archive; returns results/NAME.

    ``fresh``: rerun every stage (the bench measures this code, not an older run's output);
    False reuses what another bench just computed.
    """
    cmd = [sys.executable, "-m", "slscan.cli", "run", str(archive), "--results", str(results),
           "--mode", mode, "--cores", str(cores)] + (["--forceall"] if fresh else [])
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"pipeline failed on {archive}:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return results / archive.name


def write_json(name: str, data: dict) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    p = OUT / f"{name}.json"
    p.write_text(json.dumps(data, indent=1, default=float))
    print(f"wrote {p}")
    return p


def table(rows: list, header: list) -> str:
    cells = [[f"{c:.4g}" if isinstance(c, float) else str(c) for c in r] for r in [header] + rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def given_calibration_copy(base: Path) -> Path:
    """A copy of ``base`` whose board views are replaced by its true calibration (made once),
    ``base``-givencal, with the same truth beside it: what a stage measures when the
    calibration is exact."""
    import shutil
    out = base.with_name(base.name + "-givencal")

    def copy_poses(tmp):
        shutil.copytree(base / "poses", tmp / "poses")
        truth = Path(str(out) + ".truth")   # the same scene: the same truth
        if not truth.exists():
            truth.symlink_to(Path(str(base) + ".truth").resolve(), target_is_directory=True)
    return with_true_calibration(base, out, copy_poses)


def with_true_calibration(base: Path, out: Path, copy_poses) -> Path:
    """``out``: the archive ``base`` with its true calibration as a file instead of board views
    (made once; written to a temporary folder and renamed). ``copy_poses(tmp)`` fills
    ``tmp/poses``."""
    import shutil

    import numpy as np
    import zarr
    from slscan.calibfile import write_calibration_file
    if (out / "rig.yaml").is_file():
        return out
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "calib").mkdir(parents=True)
    shutil.copy(base / "rig.yaml", tmp / "rig.yaml")
    t = zarr.open_group(str(base) + ".truth/truth.zarr", mode="r").attrs
    write_calibration_file(tmp / "calib" / "calibration.yml",
                           {k: np.asarray(t[k], float) for k in ("K1", "D1", "K2", "D2", "R", "T")} |
                           {"image_size": tuple(t["image_size"]),
                            "image_size_right": tuple(t.get("image_size_right") or t["image_size"])})
    copy_poses(tmp)
    tmp.rename(out)
    return out
