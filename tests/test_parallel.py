import subprocess
import sys

import pytest

PROBE = """
import numpy as np
try:
    from numpy._core.multiarray import _set_madvise_hugepage
except ImportError:
    from numpy.core.multiarray import _set_madvise_hugepage
_set_madvise_hugepage(True)           # numpy's default on Linux: huge pages asked for
from slscan.parallel import reuse_freed_memory
reuse_freed_memory()
print(_set_madvise_hugepage(False))   # the setting it found
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc and THP are Linux's")
def test_stage_processes_ask_for_no_huge_pages():
    # process-wide, so in a process of its own
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False"]


def test_threads_per_task_share_the_idle_cores():
    from slscan.parallel import threads_per_task

    assert [threads_per_task(n, 2) for n in (1, 2, 8)] == [2, 1, 1]
    assert [threads_per_task(n, 8) for n in (1, 2, 3, 16)] == [8, 4, 2, 1]
    assert threads_per_task(0, 2) == 2


STAGE_PROBE = """
import cv2
cv2.setNumThreads(4)
from slscan.steps.runner import stage_main
stage_main("probe", lambda i, o, p: print("opencv threads", cv2.getNumThreads()), [], [], argv=[])
"""


def test_stage_processes_run_opencv_on_one_thread():
    # the stage's tasks fill the cores; process-wide, so in a process of its own
    out = subprocess.run([sys.executable, "-c", STAGE_PROBE], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["opencv", "threads", "1"]
