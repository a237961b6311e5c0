"""Queries answered on the service's own threads, never on zenoh's.

A zenoh callback runs on one of the session runtime's few threads (two on a 2-core machine). A callback that works
for seconds (a late joiner's query of the whole floor makes every tile's map prior) holds that thread, and under load
the session stops taking new peers' declarations: robots then waited 30 s for a worker that was up. The callback
here only queues the query; a bounded pool answers it. A query that finds the queue full is answered at once with a
``busy`` error and counted, so a flood of queries costs the session nothing but the refusals.
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from collections.abc import Callable

import zenoh

from .messages import pack

__all__ = ["Answers"]

Answer = Callable[[zenoh.Query], None]


class Answers:
    """A bounded queue of ``(answer, query)`` and ``threads`` daemon threads that run them.

    ``counts``: ``answered``, ``busy`` (refused: the queue was full), ``failed`` (the answer raised; the query gets an
    ``internal_error`` reply). :meth:`close` stops the threads after the queued queries are answered."""

    def __init__(self, name: str, threads: int = 2, max_queued: int = 64) -> None:
        self._q: queue.Queue[tuple[Answer, zenoh.Query] | None] = queue.Queue(max_queued)
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._run, name=f"{name}-answers-{k}", daemon=True)
                         for k in range(threads)]
        for t in self._threads:
            t.start()

    def handler(self, answer: Answer) -> Callable[[zenoh.Query], None]:
        """The zenoh callback for a queryable whose queries ``answer`` replies to (on a pool thread)."""

        def queue_it(query: zenoh.Query) -> None:
            try:
                self._q.put_nowait((answer, query))
            except queue.Full:
                self._count("busy")
                query.reply_err(pack({"error": "busy", "detail": "the worker's query queue is full; ask again"}))
                query.drop()

        return queue_it

    def snapshot(self) -> dict[str, int]:
        """The counts now (for the status)."""
        with self._lock:
            return dict(self.counts)

    def _count(self, what: str) -> None:
        with self._lock:
            self.counts[what] += 1

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            answer, query = item
            try:
                answer(query)
                self._count("answered")
            except Exception as exc:  # a bug answering one query must not end the pool
                self._count("failed")
                try:
                    query.reply_err(pack({"error": "internal_error", "detail": str(exc)[:300]}))
                except Exception:  # the querier may be gone
                    pass
            finally:
                query.drop()  # the final reply: the querier's get ends now, not when the object is collected

    def close(self, timeout_s: float = 5.0) -> None:
        """Answer what is queued, then stop the threads."""
        for _ in self._threads:
            self._q.put(None)
        for t in self._threads:
            t.join(timeout_s)
