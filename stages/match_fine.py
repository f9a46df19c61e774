"""match_fine stage: sub-pixel disparity (precise) or SSD inside the block (paper).

Runs under snakemake (script: directive) or alone: python stages/match_fine.py --help.
Contract: stages/README.md.
"""

from slscan.steps import match_fine
from slscan.steps.runner import stage_main

stage_main("match_fine", match_fine.run, inputs=['rectify', 'coarse'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
