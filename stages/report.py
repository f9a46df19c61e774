"""report stage: the archive's HTML report.

Runs under snakemake (script: directive) or alone: python stages/report.py --help.
Contract: stages/README.md.
"""

from slscan.steps import report
from slscan.steps.runner import stage_main

stage_main("report", report.run, inputs=['ingest', 'calibrate', 'decode', 'rectify', 'fine', 'fill', 'triangulate', 'merge'], outputs=['html'],
           smk=globals().get("snakemake"), doc=__doc__)
