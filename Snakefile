# slscan: Gray-code structured-light stereo, one DAG per scan archive.
# Every stage is a script in stages/ over one library function (see stages/README.md).
from snakemake.utils import min_version

min_version("9.0")


configfile: "config.yaml"


include: "stages/common.smk"


wildcard_constraints:
    name=ARCHIVE_NAMES,


include: "stages/rules.smk"


rule all:
    default_target: True
    input:
        all_targets(),
