"""Queries answered on the service's threads: a slow or flooded queryable never holds zenoh's threads."""

from __future__ import annotations

import threading
import time

import msgpack
import zenoh

from parkingtwin.service.answers import Answers
from parkingtwin.service.session import free_port, zenoh_config


def _replies(session: zenoh.Session, key: str, out: list, timeout_s: float = 10.0) -> None:
    for reply in session.get(key, timeout=timeout_s):
        out.append("ok" if reply.ok is not None else msgpack.unpackb(reply.err.payload.to_bytes())["error"])


def test_a_flood_of_slow_queries_is_refused_counted_and_never_holds_the_session():
    ep = f"tcp/127.0.0.1:{free_port()}"
    release = threading.Event()

    def slow(query: zenoh.Query) -> None:
        release.wait(10)
        query.reply("t/q", b"x")

    answers = Answers("test", threads=1, max_queued=2)
    with zenoh.open(zenoh_config("peer", listen=[ep])) as server, zenoh.open(zenoh_config("peer", [ep])) as client:
        queryable = server.declare_queryable("t/q", answers.handler(slow))
        heard = threading.Event()
        sub = server.declare_subscriber("t/frames", lambda s: heard.set())
        time.sleep(0.5)
        got: list[str] = []
        askers = [threading.Thread(target=_replies, args=(client, "t/q", got)) for _ in range(8)]
        for t in askers:
            t.start()
        time.sleep(1.0)  # one answer holds the pool, two wait in the queue, the rest were refused
        # while the pool is held, a new peer still meets the server and its frames arrive
        with zenoh.open(zenoh_config("peer", [ep])) as late:
            pub = late.declare_publisher("t/frames")
            end = time.monotonic() + 5
            while not pub.matching_status.matching and time.monotonic() < end:
                time.sleep(0.05)
            assert pub.matching_status.matching
            pub.put(b"frame")
            assert heard.wait(5)
        release.set()
        for t in askers:
            t.join(15)
        sub.undeclare()
        queryable.undeclare()
    answers.close()
    # every query had exactly one answer: at most 1 in the pool + 2 queued answered, the rest refused as busy (2 only
    # when the flood filled the queue before the pool's thread took the first: a loaded machine's schedule)
    counts = answers.snapshot()
    assert len(got) == 8 and counts["answered"] + counts["busy"] == 8 and counts["answered"] in (2, 3), counts
    assert sorted(got) == ["busy"] * counts["busy"] + ["ok"] * counts["answered"], got


def test_an_answer_that_raises_replies_an_error_and_the_pool_goes_on():
    ep = f"tcp/127.0.0.1:{free_port()}"
    calls = []

    def flaky(query: zenoh.Query) -> None:
        calls.append(1)
        if len(calls) == 1:
            raise ValueError("bad tile")
        query.reply("t/q", b"x")

    answers = Answers("test", threads=1)
    with zenoh.open(zenoh_config("peer", listen=[ep])) as server, zenoh.open(zenoh_config("peer", [ep])) as client:
        queryable = server.declare_queryable("t/q", answers.handler(flaky))
        time.sleep(0.5)
        got: list[str] = []
        _replies(client, "t/q", got)
        _replies(client, "t/q", got)
        queryable.undeclare()
    answers.close()
    assert got == ["internal_error", "ok"]
    assert answers.snapshot() == {"failed": 1, "answered": 1}
