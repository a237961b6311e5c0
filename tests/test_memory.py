"""glibc's heap as the worker sees it: what is free in it, and giving that back to the system."""

import subprocess
import sys

import pytest

from parkingtwin.memory import heap_mb

pytestmark = pytest.mark.skipif(heap_mb() is None, reason="not glibc 2.33 or later")

# a heap with every other 4 MB block freed: free, but not at the heap's top, so no trim threshold returns it
FRAGMENTED = """
import json, numpy as np, psutil
from parkingtwin.memory import heap_mb, set_mmap_threshold, trim_heap
set_mmap_threshold(16 << 20, 256 << 20)  # as the worker runs
blocks = [np.ones(1_000_000, np.float32) for _ in range(200)]
blocks = blocks[1::2]
rss = lambda: psutil.Process().memory_info().rss / 2**20
before, free = rss(), heap_mb()["heap_free"]
kept = trim_heap(above_mb=4 * free)
mid = rss()
trimmed = trim_heap(above_mb=free / 4)
print(json.dumps({"free": free, "kept": kept, "trimmed": trimmed, "before": before, "mid": mid, "after": rss(),
                  "sum": float(sum(b[0] for b in blocks))}))
"""


def test_the_free_heap_is_given_back_only_above_the_limit():
    import json

    got = json.loads(subprocess.run([sys.executable, "-c", FRAGMENTED], capture_output=True, text=True,
                                    check=True).stdout)
    assert got["free"] > 300 and got["sum"] == 100  # about 400 MB free between the 100 blocks still held
    assert not got["kept"] and got["mid"] > got["before"] - 50  # below the limit: nothing given back
    assert got["trimmed"] and got["after"] < got["mid"] - 250, got  # above it: the free pages leave the RSS
