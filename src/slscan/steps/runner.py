"""What every stage script shares: arguments from snakemake or the shell, logging, errors."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import yaml

from ..errors import SlscanError
from ..parallel import stage_process_settings

log = logging.getLogger("slscan")


def _from_snakemake(smk, inputs, outputs):
    ins = {k: str(getattr(smk.input, k)) for k in inputs}
    outs = {k: str(getattr(smk.output, k)) for k in outputs}
    params = {}
    for k, v in smk.params.items():
        # a rule passes a config section as ``cfg``; its keys are the stage's parameters
        if k == "cfg":
            params.update(v)
        else:
            params[k] = v
    logfile = smk.log[0] if len(smk.log) else None
    scheduler = getattr(smk.resources, "dask_scheduler", None)
    if scheduler:
        os.environ["SLSCAN_DASK_SCHEDULER"] = str(scheduler)
    return ins, outs, params, logfile


def _from_shell(name, doc, inputs, outputs, argv):
    ap = argparse.ArgumentParser(prog=f"stages/{name}.py", description=doc,
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for k in inputs:
        ap.add_argument(f"--{k}", required=True, help=f"input: {k}")
    for k in outputs:
        ap.add_argument(f"--{k}", required=True, help=f"output: {k}")
    ap.add_argument("--params", default=None,
                    help="YAML/JSON file of parameters (a config.yaml section), or inline JSON")
    ap.add_argument("--log", default=None, help="log file (default: standard error)")
    a = ap.parse_args(argv)
    params = {}
    if a.params:
        p = Path(a.params)
        try:
            params = yaml.safe_load(p.read_text()) if p.is_file() else json.loads(a.params)
        except (yaml.YAMLError, json.JSONDecodeError, OSError) as e:
            ap.error(f"--params {a.params!r}: neither a readable YAML/JSON file nor inline JSON "
                     f"({str(e).strip().splitlines()[0]})")
        if not isinstance(params, (dict, type(None))):
            ap.error(f"--params {a.params!r}: expected a mapping of parameter names to values")
    return ({k: getattr(a, k) for k in inputs}, {k: getattr(a, k) for k in outputs},
            params or {}, a.log)


def stage_main(name: str, run, inputs, outputs, smk=None, doc: str = "", argv=None) -> int:
    """Parse the stage's arguments, run it, and turn a user's mistake into one clear line.

    Parameters
    ----------
    name : str
        Stage name (for messages).
    run : callable
        ``run(inputs: dict, outputs: dict, params: dict)``.
    inputs, outputs : sequence of str
        Names of the stage's inputs and outputs (snakemake named input/output, or
        ``--name PATH`` options from the shell).
    smk : object, optional
        The ``snakemake`` object when run by snakemake's ``script:`` directive.
    """
    stage_process_settings()        # first, before any store is opened (zarr sizes its codec pool)
    if smk is not None:
        ins, outs, params, logfile = _from_snakemake(smk, inputs, outputs)
    else:
        ins, outs, params, logfile = _from_shell(name, doc, inputs, outputs, argv)
    handlers = [logging.StreamHandler(sys.stderr)]
    if logfile:
        Path(logfile).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(logfile, mode="w"))
    logging.basicConfig(level=logging.INFO, format=f"%(levelname)s {name}: %(message)s",
                        handlers=handlers, force=True)
    try:
        run(ins, outs, params)
    except SlscanError as e:
        log.error("%s", e)
        sys.exit(1)
    except MemoryError:
        log.error("out of memory; use fewer dask workers or smaller row bands")
        sys.exit(1)
    except OSError as e:
        # a full disk or a permission problem is the machine's state, not a bug
        log.error("%s: %s", getattr(e, "filename", "") or "write failed", e.strerror or e)
        sys.exit(1)
    except Exception as e:   # a bug: the traceback goes to the log, one line to the user
        for h in handlers[1:]:
            h.handle(logging.makeLogRecord({"name": "slscan", "levelno": logging.ERROR, "levelname": "ERROR",
                                            "msg": "internal error", "exc_info": sys.exc_info()}))
        log.error("internal error in stage %s: %s: %s (traceback in the log)", name, type(e).__name__, e)
        sys.exit(2)
    return 0
