"""glibc's allocator tuned for processes that allocate and free arrays of many megabytes per frame."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import resource
import sys

__all__ = ["heap_mb", "peak_rss_mb", "set_mmap_threshold", "trim_heap"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """The C library, looked up once (``find_library`` runs ``ldconfig``: the status asks for the heap every
    second); None where it cannot be loaded."""
    try:
        return ctypes.CDLL(ctypes.util.find_library("c"))
    except OSError:
        return None


def set_mmap_threshold(nbytes: int, trim_bytes: int | None = None) -> bool:
    """Serve allocations above ``nbytes`` by mmap (and give them back on free), the rest from the heap; keep up to
    ``trim_bytes`` of free heap instead of returning it. Returns False where the C library is not glibc.

    Above the threshold every fresh array is faulted in page by page: a frame's temporaries of 10 MB each (1280 x 720
    x 3 float32) cost the sim 60 ms a frame that way (``benchmarks/bench_sim.py``); tile states of tens of MB, on the
    other hand, should go back to the system when evicted (``tiles/cache.py``).
    """
    try:
        libc = _libc()
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(nbytes)))
        if trim_bytes is not None:
            ok &= bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_bytes)))
        return ok
    except (OSError, AttributeError, TypeError):
        return False  # not glibc: nothing to tune


def peak_rss_mb() -> float:
    """The process's resident-set high-water mark so far (the kernel's, not a sample), in MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def heap_mb() -> dict[str, float] | None:
    """glibc's heap, all arenas together (MiB): ``heap`` the bytes its arenas span, ``heap_free`` those of it free
    (not in use: fragmentation or trim lag; after a :func:`trim_heap` their pages are the system's again, so not all
    of it is in the RSS), ``mmapped`` the blocks mapped on their own. None where the C library is not glibc 2.33 or
    later."""
    try:
        fn = _libc().mallinfo2
    except AttributeError:  # (no C library: None has no attribute either)
        return None
    fn.restype = _Mallinfo2
    m = fn()
    return {"heap": round(m.arena / 2**20, 1), "heap_free": round(m.fordblks / 2**20, 1),
            "mmapped": round(m.hblkhd / 2**20, 1)}


def trim_heap(above_mb: float) -> bool:
    """Give glibc's free heap back to the system (``malloc_trim``) when more than ``above_mb`` of it is free: the
    trim threshold kept high for the frames' temporaries (:func:`set_mmap_threshold`) applies per arena, and a
    worker's threads (fuse, bake, committer) each fill their own: on the whole floor 1.6 GB stayed free in them. Call
    it after bursts of work, not per frame. Returns whether it trimmed (False, too, where it is not glibc)."""
    got = heap_mb()
    if got is None or got["heap_free"] <= above_mb:
        return False
    return bool(_libc().malloc_trim(0))  # (heap_mb said it is glibc)
