"""Thread scheduling: background work yields the cores to the frames.

A worker's fuse thread is its bottleneck; the bake and the commits run beside it on the same cores. Linux schedules
threads, not processes, and gives each its own nice value: a background thread at a higher one takes the cores only
while the fuse thread (and the OpenMP threads it wakes) does not need them. The threads a thread starts inherit its
value, so the OpenMP team of a lowered thread is lowered too.
"""

from __future__ import annotations

import os
import threading

__all__ = ["lower_priority"]


def lower_priority(nice: int = 10) -> bool:
    """Raise the calling thread's nice value by ``nice`` (Linux; elsewhere, or where refused, nothing happens).
    Returns True when it was lowered."""
    if not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        return False
    return True
