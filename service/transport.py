"""The worker's zenoh side: the frames subscriber (a payload's size checked before it is copied into the robot's
inbox queue, never blocking zenoh's thread) and the peers' hand-offs of frames, the queryables (tiles, manifest,
status, reset, trajectories: answered on the query pool, service/answers.py), the status publisher and the worker's
liveliness token."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

import zenoh

from parkingtwin.tiles.grid import TileId, parse_tile_key

from .answers import Answers
from .inbox import FairInbox
from .keys import Keys
from .ledger import Ledger
from .messages import RESEND, FrameLimits, Reason, pack
from .session import undeclare_all
from .trajectories import Trajectories
from .updates import TileUpdates
from .writers import LiveTokens

__all__ = ["Transport"]


class Transport:
    """Worker ``name``'s declarations on ``session``. Frames go into ``inbox`` (refusals counted in ``ledger``);
    a reset query queues its tile on ``admin`` for the fuse thread; ``status()`` makes the status message.
    ``connected``: the robots' liveliness tokens, once :meth:`start` ran."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, inbox: FairInbox, ledger: Ledger,
                 limits: FrameLimits, updates: TileUpdates, trajectories: Trajectories) -> None:
        self.session, self.keys, self.name, self.inbox, self.ledger = session, keys, name, inbox, ledger
        self.limits, self.updates, self.trajectories = limits, updates, trajectories
        self.answers = Answers(name)  # queries answered off zenoh's threads
        self.admin: queue.Queue[TileId] = queue.Queue(maxsize=1024)
        self.connected: LiveTokens | None = None
        self._entities: list = []
        self._status_pub = None
        self._status: Callable[[], dict] = dict
        self._acks: Callable[[str], dict] = lambda robot: {}

    def start(self, status: Callable[[], dict], acks: Callable[[str], dict]) -> Transport:
        """Declare everything; ``status()`` makes the status message, ``acks(robot)`` the answer to a robot's ask
        of what its frames' commits hold."""
        s, a = self.session, self.answers
        self._status, self._acks = status, acks
        self._status_pub = s.declare_publisher(self.keys.status(self.name))
        self._entities += [
            s.declare_subscriber(self.keys.frames("*"), self.on_frame),
            s.declare_subscriber(self.keys.handoff(self.name, "*"), self.on_handoff),
            s.declare_queryable(self.keys.tile("*"), a.handler(self.updates.on_tile_query)),
            s.declare_queryable(self.keys.manifest, a.handler(self.updates.on_manifest_query)),
            s.declare_queryable(self.keys.status(self.name), a.handler(self._on_status_query)),
            s.declare_queryable(self.keys.acks("*"), a.handler(self._on_acks_query)),
            s.declare_queryable(self.keys.reset("*"), a.handler(self._on_reset_query)),
            s.declare_queryable(self.keys.trajectories, a.handler(self._on_trajectories_query)),
            s.liveliness().declare_token(self.keys.status(self.name)),
        ]
        self.connected = LiveTokens(s, self.keys.frames("*"))  # the robots connected now (their tokens)
        return self

    def on_frame(self, sample: zenoh.Sample) -> None:
        """Runs on a zenoh thread: check the size, copy into the robot's queue, never block."""
        self.ledger.received(time.time())
        self._queue(sample)

    def on_handoff(self, sample: zenoh.Sample) -> None:
        """A frame a peer kept and this worker lacks (service/ownership.py): queued as a robot's frame is."""
        self.ledger.handoff("received")
        self._queue(sample)

    def hand_off(self, worker: str, robot: str, data: bytes) -> None:
        """Offer peer ``worker`` a kept frame of ``robot`` (dropped, not waited for, when the link is congested: it is
        offered again later)."""
        self.session.put(self.keys.handoff(worker, robot), data, congestion_control=zenoh.CongestionControl.DROP,
                         priority=zenoh.Priority.DATA_LOW)
        self.ledger.handoff("sent")

    def _queue(self, sample: zenoh.Sample) -> None:
        now, key, size = time.time(), str(sample.key_expr), len(sample.payload)
        if size > self.limits.max_bytes:  # refused before it is copied: memory is bounded by the limit, not the sender
            self.ledger.reject(
                Reason.OVERSIZE, f"{key}: message of {size} bytes exceeds the limit of {self.limits.max_bytes}"
            )
            return
        robot = key.rsplit("/", 1)[-1]
        resend = sample.attachment is not None and sample.attachment.to_bytes() == RESEND
        if resend:
            self.ledger.resend("received")
        refused = self.inbox.put(robot, size, lambda: (now, key, sample.payload.to_bytes(), resend))
        if refused is not None:
            self.ledger.dropped(robot, refused.value, now)

    def _on_reset_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            tile = parse_tile_key(key)
        except Exception:
            tile = None
        with self.updates.lock:
            known = key in self.updates.manifest
        if tile is None or not known:
            query.reply_err(pack({"error": "not_found", "tile": key[:40]}))
            return
        self.admin.put(tile)  # done by the fuse thread, which owns the tile states
        query.reply(str(query.key_expr), pack({"queued": key}))

    def _on_trajectories_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.trajectories, pack(self.trajectories.message(self.keys.site, self.keys.floor,
                                                                           self.name)))

    def _on_acks_query(self, query: zenoh.Query) -> None:
        robot = str(query.key_expr).rsplit("/", 1)[-1]
        if not robot or "*" in robot or len(robot) > 64:
            query.reply_err(pack({"error": "one robot's name, please", "key": robot[:40]}))
            return
        query.reply(self.keys.acks(robot), pack(self._acks(robot)))

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status(self.name), pack(self._status()))

    def publish_status(self) -> None:
        if self._status_pub is not None:
            self._status_pub.put(pack(self._status()))

    def close(self) -> None:
        """Undeclare the subscribers, queryables and tokens; stop answering."""
        undeclare_all(self._entities)
        self._entities.clear()
        self.answers.close()
        if self.connected is not None:
            self.connected.close()
