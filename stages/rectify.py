"""rectify stage: decoded maps (and, in paper mode, frames) onto the rectified grid.

Runs under snakemake (script: directive) or alone: python stages/rectify.py --help.
Contract: stages/README.md.
"""

from slscan.steps import rectify
from slscan.steps.runner import stage_main

stage_main("rectify", rectify.run, inputs=['decode', 'calibrate', 'ingest'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
