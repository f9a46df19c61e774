"""ingest stage: a scan archive's frames and board views into ingest.zarr.

Runs under snakemake (script: directive) or alone: python stages/ingest.py --help.
Contract: stages/README.md.
"""

from slscan.steps import ingest
from slscan.steps.runner import stage_main

stage_main("ingest", ingest.run, inputs=['archive'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
