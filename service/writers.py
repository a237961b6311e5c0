"""Which workers are alive: the workers' liveliness tokens (``<floor>/status/<worker>``), followed with history.

Workers sharing a floor (``--shard``) pick who takes an orphaned range among the live ones. Watchers and the gateway
take a tile's updates from the worker that wrote it first; when that worker's token is gone (stopped, crashed,
killed) and another worker has taken its tiles over, the new owner's updates are taken instead of being refused as
another worker's.
"""

from __future__ import annotations

import threading

import zenoh

from .keys import Keys

__all__ = ["LiveTokens", "live_workers"]


class LiveTokens:
    """The last key chunks of the liveliness tokens under ``key_expr`` held now (thread-safe): the floor's workers
    (``status/*``), its connected robots (``frames/*``). ``seen``: whether any token was ever held."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.lock = threading.Lock()
        self.names: set[str] = set()
        self.seen = False
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            (self.names.discard if sample.kind == zenoh.SampleKind.DELETE else self.names.add)(name)
            self.seen = self.seen or bool(self.names)

    def __contains__(self, name: str) -> bool:
        with self.lock:
            return name in self.names

    def snapshot(self) -> frozenset[str]:
        with self.lock:
            return frozenset(self.names)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


def live_workers(session: zenoh.Session, keys: Keys) -> LiveTokens:
    """The floor's workers that hold a liveliness token now."""
    return LiveTokens(session, keys.status("*"))
