"""Run per-pose work as dask tasks: threads by default, a dask.distributed cluster on request."""

from __future__ import annotations

import ctypes
import logging
import os
import sys

import dask
from dask.base import named_schedulers
from dask.callbacks import Callback
from dask.system import CPU_COUNT

log = logging.getLogger("slscan")


def reuse_freed_memory() -> None:
    """Let glibc keep and reuse freed memory instead of unmapping it.

    A stage makes and drops hundreds of image-sized numpy temporaries (40-130 MB each at
    paper resolution). By default glibc maps each one afresh and unmaps it on free, so every
    temporary pays page faults and zeroing in the kernel: the paper-resolution bench spent a
    third of its CPU time in the kernel. One arena grown with brk, never trimmed, serves
    them from memory already mapped; the peak RSS stays that of the largest working set.
    Without glibc (or on another OS) nothing changes. Process-wide, so only a stage's own
    process calls it (``steps.runner.stage_main``), never a program that imports slscan.

    numpy also stops asking the kernel for transparent huge pages for its arrays. A huge
    page needs a whole free 2 MB block, and on a virtual machine whose host takes free
    memory back (virtio free page reporting) those are the blocks the host has taken: each
    first touch faults in 512 host pages. On a 2-core virtual machine a 1 GB array first
    filled took ~2.4 s with huge pages, ~0.6 s without; the decode stage of one paper-size
    pose, run alone, 2.1 -> 1.6 s (half its system time). The arrays are streamed through
    once or twice, so the huge pages' fewer TLB misses do not pay for it.
    """
    if not sys.platform.startswith("linux"):
        return
    _no_numpy_huge_pages()
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -2, -3, -8
    mallopt(M_ARENA_MAX, 1)                # threads share the one growable arena
    mallopt(M_MMAP_THRESHOLD, 1 << 30)     # arrays up to 1 GB from the heap, not fresh maps
    mallopt(M_TRIM_THRESHOLD, 1 << 31)     # keep freed memory for the next temporary
    mallopt(M_TOP_PAD, 64 << 20)


def stage_process_settings() -> None:
    """What a stage's own process sets before it runs (``steps.runner.stage_main``, and the
    pipeline bench's worker, which calls the stage functions as stage processes run them):
    :func:`reuse_freed_memory`, :func:`one_opencv_thread`, :func:`one_blas_thread` and
    :func:`zarr_codec_threads`. Process-wide."""
    reuse_freed_memory()
    one_opencv_thread()
    one_blas_thread()
    zarr_codec_threads()


def zarr_codec_threads() -> None:
    """As many threads in zarr's own pool, which compresses and decompresses the chunks, as
    the threaded scheduler has workers.

    zarr runs every chunk's codec through its event loop on a pool of its own, by default
    the cores plus four threads, beside the stage's tasks that already fill the cores. With
    one thread per core the stages of one paper-size pose (decode to triangulate) took
    4.03-4.35 s against 4.36-4.42 s with the default pool (4 interleaved runs each); with 8
    poses the difference was within the machine's noise. One thread
    in all serialises the codecs of the tasks side by side (two cameras' frames read at
    once: 0.33 s against 0.21 s). The bytes do not change. Process-wide, and set before
    zarr makes its pool, so only a stage's own process calls it.
    """
    import zarr
    zarr.config.set({"threading.max_workers": int(CPU_COUNT)})


def one_opencv_thread() -> None:
    """Turn OpenCV's own thread pool off in a stage's process.

    A stage's dask tasks, and the threads a lone task starts itself
    (:func:`threads_per_task`), already fill the cores. OpenCV would split each call again
    over its own pool and synchronise it per call: rectify's remaps, 32 rows at a time, took
    ~40 % more CPU time on two threads than on one, for no shorter wall time even beside an
    idle core (the rectify stage of 8 paper-size poses: ~8 % less CPU time, ~6 % less wall
    time with one thread). Process-wide, so only a stage's own process calls it.
    """
    import cv2
    cv2.setNumThreads(1)


def one_blas_thread() -> None:
    """One thread for BLAS (the OpenBLAS of numpy, and of OpenCV's wheels) in a stage's process.

    OpenBLAS starts a pool of threads at import; after a call, even a tiny one, they spin a
    while before they sleep, on the cores the stage's tasks already fill. The calibrate
    stage's jackknife (:mod:`slscan.calib_uncertainty`: 40 board calibrations, OpenCV's
    least squares going through OpenBLAS) took 20.6 s of CPU time for 10.4 s of wall time
    with the pool, and two calibrations side by side took twice as long as one; with one
    BLAS thread, 10.3 s of CPU time, and side by side 5.2 s of wall time. No stage does
    large matrix products, so nothing needs the pool. Process-wide, so only a stage's own
    process calls it.
    """
    from threadpoolctl import threadpool_limits
    threadpool_limits(limits=1, user_api="blas")     # applied when made; kept for the process


def _no_numpy_huge_pages() -> None:
    # numpy's switch for what NUMPY_MADVISE_HUGEPAGE=0 does at import
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:                      # numpy < 2
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            return
    _set_madvise_hugepage(False)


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


#: Rows per band of the banded stages (fill, triangulate). Not a stage parameter:
#: every band size gives the same bytes. ~500 rows of a paper-resolution image (3856 px)
#: make 6 bands a pose, enough for two cores to share a single pose evenly, and few enough
#: that the per-band overhead (slicing, task bookkeeping) stays in the milliseconds.
BAND_ROWS = 512


def threads_per_task(n_tasks: int, cores: int = CPU_COUNT) -> int:
    """Threads inside each of ``n_tasks`` tasks that run side by side: the cores the tasks
    alone leave idle, shared out (1 where they fill the cores: beside other tasks, threads
    inside a task would only contend for the cores and the GIL).

    ``cores`` defaults to the threaded scheduler's workers (``dask.system.CPU_COUNT``).
    """
    return max(1, int(cores) // max(int(n_tasks), 1))


def row_bands(n_rows: int, band_rows: int | None = None) -> list:
    """``[(r0, r1), ...]``: consecutive row bands covering ``range(n_rows)``.

    Parameters
    ----------
    n_rows : int
        Image height (rows).
    band_rows : int, optional
        Rows per band (the last one may be shorter). Default :data:`BAND_ROWS`, or the
        environment variable ``SLSCAN_BAND_ROWS`` (tests use it to show that the band size
        does not change a byte).
    """
    if band_rows is None:
        band_rows = os.environ.get("SLSCAN_BAND_ROWS") or BAND_ROWS
    band_rows = int(band_rows)
    if band_rows < 1:
        raise ValueError(f"band_rows must be at least 1, got {band_rows}")
    return [(r0, min(r0 + band_rows, n_rows)) for r0 in range(0, max(n_rows, 1), band_rows)]


def step(func, *args, **kwargs):
    """A dask task of :func:`map_graphs`' graphs: ``func(*args, **kwargs)`` run lazily.

    ``func`` must pickle (module-level or a ``functools.partial`` of one). When an argument
    (or an entry of a list argument) is a failed task's result, ``func`` is not called and
    the failure passes on, so that the pose's last task reports the first error.
    """
    return dask.delayed(_step, pure=True)(func, *args, **kwargs)


def last_step(func, *args, **kwargs):
    """Like :func:`step`, for the one task per item whose result :func:`map_graphs` returns
    (the progress log counts these)."""
    return dask.delayed(_captured_step, pure=True)(func, *args, **kwargs)


def map_graphs(build, items, scheduler: str | None = None, what: str = "poses") -> list:
    """Run a small task graph per item (e.g. read, row bands, join); results in item order.

    Parameters
    ----------
    build : callable
        ``build(item)`` returns the item's last task, made with :func:`last_step` from
        tasks made with :func:`step`. Each task of the graph is a dask task, so the bands
        of one pose run on all the workers (threads, or a dask.distributed cluster).
    items : sequence
        One entry per graph (e.g. pose indices).
    scheduler : str, optional
        As for :func:`map_tasks`.
    """
    return _compute([build(it) for it in items], scheduler, what)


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
    return _compute([dask.delayed(_captured, pure=True)(func, it) for it in items], scheduler, what)


def _compute(tasks, scheduler, what) -> list:
    if not tasks:
        return []
    scheduler = scheduler or os.environ.get("SLSCAN_DASK_SCHEDULER") or "threads"
    if "://" in scheduler:
        from distributed import Client
        with Client(scheduler, set_as_default=False) as client:
            results = list(client.gather(client.compute(tasks)))
    else:
        # a named local scheduler is passed as its function: given a name, dask imports
        # distributed (~0.6 s, in every stage) only to look for a client nobody started
        scheduler = named_schedulers.get(scheduler, scheduler)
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


def _failure(args):
    for a in args:
        if isinstance(a, _Failed):
            return a
        if isinstance(a, (list, tuple)):
            f = _failure(a)
            if f is not None:
                return f
    return None


def _step(func, *args, **kwargs):
    """Run one inner task of a graph; an exception is returned (see :func:`_captured`)."""
    failed = _failure(args) or _failure(list(kwargs.values()))
    if failed is not None:
        return failed
    try:
        return func(*args, **kwargs)
    except Exception as e:   # passed on to the last task, re-raised by map_graphs
        return _Failed(e)


def _captured_step(func, *args, **kwargs):
    """The last task of a graph (its key starts with ``_captured``: the progress log counts it)."""
    return _step(func, *args, **kwargs)


def working_poses(poses, failed) -> list:
    """Indices of the poses still to process: all but those an earlier stage failed."""
    return [i for i, p in enumerate(poses) if p not in (failed or {})]
