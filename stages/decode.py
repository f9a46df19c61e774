"""decode stage: Gray-code frames into stripe indices, continuous projector coordinates and reason codes (raw grid).

Runs under snakemake (script: directive) or alone: python stages/decode.py --help.
Contract: stages/README.md.
"""

from slscan.steps import decode
from slscan.steps.runner import stage_main

stage_main("decode", decode.run, inputs=['ingest'], outputs=['store'],
           smk=globals().get("snakemake"), doc=__doc__)
