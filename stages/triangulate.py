"""triangulate stage: disparity into 3D points in the left camera frame (mm), depth maps and per-pose PLY.

Runs under snakemake (script: directive) or alone: python stages/triangulate.py --help.
Contract: stages/README.md.
"""

from slscan.steps import triangulate
from slscan.steps.runner import stage_main

stage_main("triangulate", triangulate.run, inputs=['fill', 'fine', 'rectify', 'calibrate'], outputs=['store', 'clouds'],
           smk=globals().get("snakemake"), doc=__doc__)
