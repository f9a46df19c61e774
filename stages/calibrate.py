"""calibrate stage: board views (or calib/calibration.yml) into the stereo calibration and rectification.

Runs under snakemake (script: directive) or alone: python stages/calibrate.py --help.
Contract: stages/README.md.
"""

from slscan.steps import calibrate
from slscan.steps.runner import stage_main

stage_main("calibrate", calibrate.run, inputs=['ingest', 'decode'], outputs=['store', 'yml'],
           smk=globals().get("snakemake"), doc=__doc__)
