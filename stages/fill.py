"""fill stage: Lanczos filling of occlusion holes in the disparity map (filled pixels marked).

Runs under snakemake (script: directive) or alone: python stages/fill.py --help.
Contract: stages/README.md.
"""

from slscan.steps import fill
from slscan.steps.runner import stage_main

stage_main("fill", fill.run, inputs=['fine', 'rectify'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
