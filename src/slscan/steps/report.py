"""report: the archive's HTML report (figures beside index.html), written atomically."""

from __future__ import annotations

from pathlib import Path

from ..errors import SlscanError
from ..report.build import build_report
from ..store import output_folder

STAGE = "report"


def run(inputs: dict, outputs: dict, params: dict) -> None:
    """inputs: every stage store; outputs: ``html`` (results/NAME/report/index.html)."""
    if not params.get("archive"):
        raise SlscanError("the report needs the parameter 'archive' (the archive's path, for its ground truth)")
    final = Path(outputs["html"]).parent
    with output_folder(final) as tmp:
        build_report(inputs, params["archive"], tmp, final.parent)
