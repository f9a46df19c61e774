"""report: the archive's HTML report (figures beside index.html), written atomically."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..errors import SlscanError
from ..report.build import build_report

STAGE = "report"


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: every stage store; outputs: ``html`` (results/NAME/report/index.html)."""
    if not params.get("archive"):
        raise SlscanError("the report needs the parameter 'archive' (the archive's path, for its ground truth)")
    html = Path(outputs["html"])
    final = html.parent
    tmp = final.with_name(final.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        build_report(inputs, params["archive"], tmp, final.parent)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
