"""Shared fixtures: one simulated tiny archive and one pipeline run per test session."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the real captures live in the shared folder beside the checkout (never copied into it)
REAL = Path(os.environ.get("SLSCAN_REAL_DATA", REPO.parent / "shared" / "real"))


def slscan(*args, cwd=None, env=None, check=True, timeout=900):
    """Run the ``slscan`` command as a user would; returns the CompletedProcess."""
    r = subprocess.run([sys.executable, "-m", "slscan.cli", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"slscan {' '.join(map(str, args))} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="session")
def tiny_archive(tmp_path_factory):
    """The tiny scene (320 x 240, 2 poses) rendered once per session."""
    root = tmp_path_factory.mktemp("sim")
    slscan("simulate", "--scene", REPO / "data/scenes/tiny.yaml", "--out", root / "tiny")
    return root / "tiny"


@pytest.fixture(scope="session")
def tiny_results(tiny_archive, tmp_path_factory):
    """The whole pipeline run once on the tiny archive; returns results/tiny."""
    results = tmp_path_factory.mktemp("run") / "results"
    slscan("run", tiny_archive, "--results", results, "--cores", "2")
    return results / "tiny"
