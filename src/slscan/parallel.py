"""Run per-pose work as dask tasks: threads by default, a dask.distributed cluster on request."""

from __future__ import annotations

import os

import dask


def map_tasks(func, items, scheduler: str | None = None) -> list:
    """Apply ``func`` to every item as one dask task each; results in item order.

    Parameters
    ----------
    func : callable
        A module-level function (or functools.partial of one) so that it pickles for a
        distributed cluster. It should write its array output itself (each task its own
        chunks) and return a small JSON-able summary.
    items : sequence
        One entry per task (e.g. pose indices).
    scheduler : str, optional
        ``"threads"``, ``"synchronous"``, ``"processes"``, or the address of a
        dask.distributed scheduler (``"tcp://host:8786"``). Default: the environment
        variable ``SLSCAN_DASK_SCHEDULER`` (set by the Snakefile from config.yaml), else
        threads. It is not a stage parameter: every scheduler gives the same bytes.
    """
    tasks = [dask.delayed(func, pure=True)(it) for it in items]
    if not tasks:
        return []
    scheduler = scheduler or os.environ.get("SLSCAN_DASK_SCHEDULER") or "threads"
    if "://" in scheduler:
        from distributed import Client
        with Client(scheduler, set_as_default=False) as client:
            return list(client.gather(client.compute(tasks)))
    return list(dask.compute(*tasks, scheduler=scheduler))
