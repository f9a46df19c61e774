"""match_coarse stage: block search: equal (column, row) stripe labels along rectified rows.

Runs under snakemake (script: directive) or alone: python stages/match_coarse.py --help.
Contract: stages/README.md.
"""

from slscan.steps import match_coarse
from slscan.steps.runner import stage_main

stage_main("match_coarse", match_coarse.run, inputs=['rectify', 'calibrate'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
