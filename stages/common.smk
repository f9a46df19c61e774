# Helpers for the rules: config validation, the archive list, target lists.
import re
from pathlib import Path

from snakemake.utils import validate

from slscan.archive import archive_name, is_packed
from slscan.config import config_schema_path, discover_archives

validate(config, config_schema_path())

RESULTS = config.get("results", "results")
ARCHIVES = {
    archive_name(p): p for p in (config["archives"] or discover_archives("data"))
}
# the dask scheduler is how, not what: it must not change outputs, so it is a resource of
# every rule (passed to the job, rerunning nothing), not a parameter
DASK = {"dask_scheduler": config["dask"]["scheduler"]}
ARCHIVE_NAMES = "|".join(map(re.escape, ARCHIVES)) if ARCHIVES else "NONE"


def archive_path(wildcards):
    return ARCHIVES[wildcards.name]


def work(store):
    return f"{RESULTS}/{{name}}/work/{store}.zarr"


def log_of(stage):
    return f"{RESULTS}/{{name}}/logs/{stage}.log"


def bench_of(stage):
    return f"{RESULTS}/{{name}}/benchmarks/{stage}.tsv"


def section(name):
    """A config section with its keys sorted (reordering config.yaml then reruns nothing)."""
    return dict(sorted(config[name].items()))


def all_targets():
    return [f"{RESULTS}/{name}/report/index.html" for name in ARCHIVES]
