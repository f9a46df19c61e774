"""merge stage: registration of the rotated poses into one cloud and mesh.

Runs under snakemake (script: directive) or alone: python stages/merge.py --help.
Contract: stages/README.md.
"""

from slscan.steps import merge
from slscan.steps.runner import stage_main

stage_main("merge", merge.run, inputs=['triangulate', 'clouds', 'ingest'], outputs=['store', 'cloud', 'mesh', 'poses'],
           smk=globals().get("snakemake"), doc=__doc__)
