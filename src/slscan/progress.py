"""Run snakemake for ``slscan run`` and show the user progress, not snakemake's chatter."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

_STEPS = re.compile(r"(\d+) of (\d+) steps \((\d+%)\) done")
_RULE = re.compile(r"^(?:local)?rule (\w+):")
_WILDCARDS = re.compile(r"wildcards: .*name=([^,\s]+)")
_LOG = re.compile(r"^\s+log: (\S+)")
_ERROR = re.compile(r"^Error in rule (\w+):")


def _stage_error(logfile: str) -> str | None:
    """The one-line error a stage wrote to its log (its last ERROR line)."""
    try:
        lines = Path(logfile).read_text(errors="replace").splitlines()
    except OSError:
        return None
    errors = [ln for ln in lines if ln.startswith("ERROR")]
    return errors[-1] if errors else None


def run_snakemake(cmd: list, archives, results: Path, verbose: bool = False) -> int:
    """Run ``cmd`` (a snakemake command line); print progress lines and a clear ending."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    failed, current, in_error, error_logs, tail = [], None, None, [], []
    for line in proc.stdout:
        tail = (tail + [line.rstrip()])[-40:]
        if verbose:
            sys.stdout.write(line)
        m = _RULE.match(line)
        if m:
            current = [m.group(1), None]
            continue
        m = _WILDCARDS.search(line)
        if m and current:
            current[1] = m.group(1)
            if current[0] != "all" and not verbose:
                print(f"  running {current[0]:<13} {current[1]}", flush=True)
            continue
        m = _STEPS.search(line)
        if m and not verbose:
            print(f"[{m.group(1)}/{m.group(2)} stages done, {m.group(3)}]", flush=True)
            continue
        m = _ERROR.match(line)
        if m:
            in_error = m.group(1)
            failed.append(in_error)
            continue
        m = _LOG.match(line)
        if m and in_error:
            error_logs.append(m.group(1).split(" ")[0])
            in_error = None
        if line.startswith(("ERROR ", "WARNING ")) and not verbose:
            sys.stdout.write(line)
        elif "progress: " in line and not verbose:
            print(f"    {current[0] if current else ''}: {line.split('progress: ', 1)[1].strip()}", flush=True)
    rc = proc.wait()
    if rc != 0:
        shown = False
        for lg in error_logs:
            msg = _stage_error(lg)
            if msg:
                print(f"slscan run: {msg}  (log: {lg})", file=sys.stderr)
                shown = True
        if not shown:
            print("slscan run: the workflow failed; snakemake said:", file=sys.stderr)
            for ln in tail[-15:]:
                print(f"  {ln}", file=sys.stderr)
        return 1
    from .archive import archive_name
    for a in archives:
        out = Path(results) / archive_name(a)
        print(f"{archive_name(a)}: report {out / 'report' / 'index.html'}; clouds {out / 'clouds'}/; "
              f"merged model {out / 'merged.ply'}")
    return 0
