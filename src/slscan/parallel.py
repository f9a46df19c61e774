"""Run per-pose work as dask tasks: threads by default, a dask.distributed cluster on request."""

from __future__ import annotations

import logging
import os

import dask
from dask.callbacks import Callback

log = logging.getLogger("slscan")


class _PoseProgress(Callback):
    """Logs 'k/N poses done' as tasks finish (the stage log, and slscan run's screen)."""

    def __init__(self, n: int, what: str):
        super().__init__()
        self.n, self.what, self.done = n, what, 0

    def _posttask(self, key, result, dsk, state, worker_id):
        if isinstance(key, tuple) or str(key).startswith("_captured"):
            self.done += 1
            if self.n > 1:
                log.info("progress: %d/%d %s done", self.done, self.n, self.what)


def map_tasks(func, items, scheduler: str | None = None, what: str = "poses") -> list:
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
    tasks = [dask.delayed(_captured, pure=True)(func, it) for it in items]
    if not tasks:
        return []
    scheduler = scheduler or os.environ.get("SLSCAN_DASK_SCHEDULER") or "threads"
    if "://" in scheduler:
        from distributed import Client
        with Client(scheduler, set_as_default=False) as client:
            results = list(client.gather(client.compute(tasks)))
    else:
        with _PoseProgress(len(tasks), what):
            results = list(dask.compute(*tasks, scheduler=scheduler))
    for r in results:
        if isinstance(r, _Failed):
            raise r.error
    return results


class _Failed:
    def __init__(self, error: BaseException):
        self.error = error


def _captured(func, item):
    """Run one task; an exception is returned, not raised, so that every task has finished
    (and written nothing more) before the caller cleans up its temporary output."""
    try:
        return func(item)
    except Exception as e:   # re-raised by map_tasks once all tasks are done
        return _Failed(e)


def working_poses(poses, failed) -> list:
    """Indices of the poses still to process: all but those an earlier stage failed."""
    return [i for i, p in enumerate(poses) if p not in (failed or {})]
