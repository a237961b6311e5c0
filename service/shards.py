"""Tile ownership across the workers of one floor (DESIGN.md, "Scaling out").

The floor's tiles are cut into ``n`` ranges, contiguous in the store's tile order (column stripes of the floor). A
worker owns a range while it holds the zenoh liveliness token ``<floor>/owners/<range>/<worker>``; every worker
receives every frame and fuses only the tiles of its ranges. A range whose last token vanished (its owner closed,
crashed or lost its link) for ``takeover_after_s`` is taken by the live worker with the smallest name: it declares the
token, drops the dead writer's commit claims, and fuses again, from the tiles' last checkpoint, the frames it kept
that those tiles do not hold (each tile's frame log says which). Peers keep a frame until every other owner's status
says its checkpoints hold it (``settled``, runs of seqs per robot: service/settled.py), so the frames a dead worker
had queued but not committed are kept, and so are those an owner cut off from some robots never received: once it is
back, the peers that kept them hand them over (service/ownership.py).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import msgpack
import zenoh

from parkingtwin.errors import InputError
from parkingtwin.tiles.grid import TileId

from .keys import Keys
from .session import undeclare_all
from .settled import Settled
from .writers import live_workers

__all__ = ["parse_shard", "shard_ranges", "ShardPolicy", "Shards", "ReplayBuffer"]


def parse_shard(text: str) -> tuple[int, int] | str:
    """``auto``, or ``i/n`` (0 <= i < n <= 1024) -> (i, n); anything else is an InputError naming ``--shard``."""
    if text == "auto":
        return "auto"
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        i, n = -1, 0
    if not 0 <= i < n <= 1024:
        raise InputError("--shard", f"{text!r} is not auto or i/n with 0 <= i < n <= 1024", "e.g. --shard 0/2")
    return i, n


def shard_ranges(tiles: list[TileId], n: int) -> list[list[TileId]]:
    """The sorted ``tiles`` cut into ``n`` contiguous ranges of near-equal size."""
    tiles = sorted(tiles)
    return [tiles[len(tiles) * k // n: len(tiles) * (k + 1) // n] for k in range(n)]


class ReplayBuffer:
    """Frame messages (received, key, robot, seq, bytes) kept for a takeover, at most ``max_bytes`` (oldest go)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes, self.bytes, self.overflow = max_bytes, 0, 0
        self.items: deque[tuple[float, str, str, int, bytes]] = deque()

    def add(self, received: float, key: str, robot: str, seq: int, data: bytes) -> None:
        self.items.append((received, key, robot, seq, data))
        self.bytes += len(data)
        while self.bytes > self.max_bytes and self.items:
            self.bytes -= len(self.items.popleft()[4])
            self.overflow += 1

    def prune(self, settled: list[Settled]) -> None:
        """Drop the frames every one of ``settled`` (the other owners' :class:`Settled`) holds."""
        keep = deque(it for it in self.items if not all((it[2], it[3]) in s for s in settled))
        self.bytes = sum(len(it[4]) for it in keep)
        self.items = keep

    def clear(self) -> None:
        self.items.clear()
        self.bytes = 0


@dataclass(frozen=True)
class ShardPolicy:
    """How a worker shares a floor: a range orphaned ``takeover_after_s`` is taken over; an ``auto`` worker alone
    cuts the floor into ``n_auto`` ranges; ``peers``: the floor's workers by name (None: any owner token counts)."""

    takeover_after_s: float = 0.5
    n_auto: int = 4
    peers: frozenset[str] | None = None


class Shards:
    """This worker's share of a floor and what it knows of the other owners. Thread-safe; :meth:`poll` (the fuse
    thread) returns the ranges this worker should take over now."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, tiles: list[TileId], spec: tuple[int, int] | str,
                 policy: ShardPolicy = ShardPolicy(), new_epoch: Callable[[str], int] | None = None) -> None:
        n_auto, peers = policy.n_auto, policy.peers
        self.session, self.keys, self.name, self.after_s = session, keys, name, policy.takeover_after_s
        # the floor's workers named at start (None: any): owner and status tokens of other names are ignored, as in
        # peer mode nothing authenticates them (behind routers the ACL lets only workers declare them)
        self.peers = None if peers is None else frozenset(peers) | {name}
        self.ignored: dict[str, int] = {}  # owner tokens of names not among the peers, by name
        # each take of a range gets the range's next epoch from the store (TileStore.new_epoch); commits carry it
        self.new_epoch = new_epoch
        self.epochs: dict[int, int] = {}
        self.fenced: list[dict] = []  # ranges given up because the store refused a commit: a newer owner has them
        self._range_of: dict[TileId, int] = {}
        self.auto = spec == "auto"
        self.n = n_auto if self.auto else spec[1]  # an auto worker takes the floor's n from its workers' tokens
        self.all_tiles = tiles
        self.ranges = shard_ranges(tiles, self.n)
        self.want = set() if self.auto else {spec[0]}
        self.lock = threading.Lock()
        self.owned: set[int] = set()
        self.tiles: frozenset[TileId] = frozenset()
        self.owners: dict[int, set[str]] = {k: set() for k in range(self.n)}
        self.orphaned: dict[int, tuple[float, str]] = {}  # range -> (since, last owner)
        self.workers = live_workers(session, keys)  # the floor's workers holding a liveliness token
        self.settled: dict[str, dict[int, Settled]] = {}  # worker -> range -> what its checkpoints hold of it
        self.met: set[str] = set()  # the other owners this worker has seen (it keeps frames for them once it has)
        self.takeovers: list[dict] = []
        self._stop = threading.Event()
        self._gone: dict[tuple[str, str], float] = {}  # (range key, worker) -> when its token was last seen to end
        self._tokens: dict[int, object] = {}
        self._entities: list = []

    def _owner_key(self, r: int, worker: str = "*") -> str:
        return self.keys.owner(f"{r}of{self.n}", worker)

    def start(self, wait_s: float = 1.0) -> Shards:
        """Learn the current owners (liveliness history), then take this worker's range (``i/n``) or every range
        nobody holds (``auto``); a range another live worker holds is left to it."""
        lv = self.session.liveliness()
        held = [str(r.ok.key_expr).rsplit("/", 2)[-2] for r in lv.get(self.keys.owner(), timeout=wait_s)
                if r.ok is not None]
        ns = {part.split("of")[-1] for part in held}
        if self.auto and len(ns) == 1 and next(iter(ns)).isdigit():
            self.n = int(next(iter(ns)))
            self.ranges = shard_ranges(self.all_tiles, self.n)
            self.owners = {k: set() for k in range(self.n)}
        elif ns and ns != {str(self.n)}:
            raise InputError("--shard", f"this floor's workers cut it into {', '.join(sorted(ns))} ranges, not "
                             f"{self.n}", f"give i/{min(ns)} or auto")
        self._entities += [lv.declare_subscriber(self.keys.owner(), self._on_owner, history=True),
                           self.session.declare_subscriber(self.keys.status("*"), self._on_status)]
        end = time.monotonic() + wait_s
        for r in lv.get(self.keys.owner(), timeout=wait_s):
            if r.ok is not None:
                self._on_owner(r.ok)
        time.sleep(max(0.0, end - time.monotonic()))
        with self.lock:
            held = {r for r, names in self.owners.items() if names - {self.name}}
        # a range held already (its worker took it over while this one was down, or two were given the same i/n):
        # this worker stands by and takes ranges whose holder goes; never two writers of a tile
        for r in sorted((self.want or set(range(self.n))) - held):
            self.take(r)
        threading.Thread(target=self._refresh, name="owners", daemon=True).start()
        return self

    def take(self, r: int) -> list[TileId]:
        """Declare this worker the owner of range ``r`` at the range's next epoch; returns its tiles."""
        epoch = self.new_epoch(f"{r}of{self.n}") if self.new_epoch is not None else 0
        token = self.session.liveliness().declare_token(self._owner_key(r, self.name))
        with self.lock:
            self._tokens[r] = token
            self.epochs[r] = epoch
            self._range_of = {t: k for k, ts in enumerate(self.ranges) for t in ts}
            self.owned.add(r)
            self.owners[r].add(self.name)
            self.orphaned.pop(r, None)
            self.tiles = frozenset(t for k in self.owned for t in self.ranges[k])
        return list(self.ranges[r])

    def fence_of(self, tile: TileId) -> tuple[str, int] | None:
        """The ownership and epoch this worker writes ``tile`` under: the last it held of the tile's range, so that a
        range given up stays fenced for the states still in memory (None: a range it never held)."""
        with self.lock:
            r = self._range_of.get(tile)
            return (f"{r}of{self.n}", self.epochs[r]) if self.epochs.get(r) else None

    def give_up(self, tile: TileId, why: str) -> int | None:
        """The store fenced this worker off ``tile``'s range (a newer owner took it): stop owning it; the range, or
        None when it was given up already."""
        with self.lock:
            r = self._range_of.get(tile)
            if r not in self.owned:
                return None
            self.owned.discard(r)
            self.owners[r].discard(self.name)
            self.tiles = frozenset(t for k in self.owned for t in self.ranges[k])
            token = self._tokens.pop(r, None)
            self.fenced.append({"range": r, "epoch": self.epochs.get(r), "why": why, "at": time.time()})
        undeclare_all([token] if token is not None else [])
        return r

    def _on_owner(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).rsplit("/", 2)
        try:
            r, n = (int(x) for x in parts[-2].split("of"))
        except ValueError:
            return
        if n != self.n or not 0 <= r < n:
            return
        worker = parts[-1]
        with self.lock:
            if self.peers is not None and worker not in self.peers:
                self.ignored[worker[:64]] = self.ignored.get(worker[:64], 0) + 1
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                self._gone[(parts[-2], worker)] = time.monotonic()
                self.owners[r].discard(worker)
                if not self.owners[r]:
                    self.orphaned[r] = (time.monotonic(), worker)
                self.settled.pop(worker, None)
            else:
                self.owners[r].add(worker)
                if worker != self.name:
                    self.met.add(worker)
                self.orphaned.pop(r, None)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            s = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            worker = str(s["worker"])
            settled = {int(r): Settled.from_wire(w) for r, w in s["shard"]["settled"].items()}
            if any(not 0 <= r < self.n for r in settled):
                return
        except Exception:  # another worker's garbage, or one without shards: nothing to learn
            return
        if worker != self.name:
            with self.lock:
                self.settled[worker] = settled

    def poll(self) -> list[tuple[int, str, float]]:
        """Ranges to take now: (range, its last owner, seconds since it had none). This worker takes an orphan when
        it has the smallest name among the live workers but the range's last owner; the last owner itself (a worker
        fenced off it) only when no other worker is alive, and after three times as long."""
        now = time.monotonic()
        if not self._linked():  # cut off from every router and peer: the others' tokens ended here, not there
            return []
        with self.lock:
            named = self.workers.snapshot() & self.peers if self.peers is not None else self.workers.snapshot()
            live = named | {self.name}
            out = []
            for r, (t, last) in sorted(self.orphaned.items()):
                others = live - {last}
                if others and min(others) == self.name and now - t >= self.after_s:
                    out.append((r, last, now - t))
                elif not others and last == self.name and now - t >= 3 * self.after_s:
                    out.append((r, last, now - t))
            return out

    def _linked(self) -> bool:
        """Whether this worker's session has a link to some router or peer. A worker cut off from all of them sees
        every other worker's token end; taking their ranges then would fence off owners that still serve the
        robots, while it can receive nothing (it still reaches the store)."""
        try:
            return bool(list(self.session.info.routers_zid()) or list(self.session.info.peers_zid()))
        except Exception:  # a closing session
            return False

    def _refresh(self, every_s: float = 2.0) -> None:
        """Every ``every_s``, the owner tokens held now, asked of the routers: a token declared while this worker's
        link was down is not always told to it once the link is back (its range would look orphaned for good).
        Only adds owners: a token's end is the subscriber's to tell (a slow reply must not orphan a range)."""
        while not self._stop.wait(every_s):
            asked = time.monotonic()
            try:
                replies = list(self.session.liveliness().get(self.keys.owner(), timeout=1.0))
            except Exception:  # the session is closing, or the routers are out of reach: next time
                continue
            for reply in replies:
                if reply.ok is None:
                    continue
                r_part, worker = str(reply.ok.key_expr).rsplit("/", 2)[-2:]
                with self.lock:  # not this worker's own (it knows what it holds), nor a token gone since the ask
                    stale = worker == self.name or self._gone.get((r_part, worker), -1.0) >= asked
                if not stale:
                    self._on_owner(reply.ok)

    def prune(self, buffer: ReplayBuffer, mine: dict[int, Settled]) -> None:
        """Forget the kept frames that every range's owners hold for that range (``mine``: what this worker's own
        checkpoints hold of its ranges). Nothing while a range has no owner or an owner has not said what it holds. A
        worker that never met another owner keeps nothing; one that did and is alone now (its peers gone or cut off)
        keeps what its own ranges do not cover, up to the buffer's bound, for the owners it will meet again."""
        with self.lock:
            if not self._others() and not self.met:
                buffer.clear()
                return
            held = []
            for r in range(self.n):
                if not self.owners[r]:
                    return
                for w in self.owners[r]:
                    got = mine.get(r) if w == self.name else self.settled.get(w, {}).get(r)
                    if got is None:
                        return
                    held.append(got)
        buffer.prune(held)

    def lacking(self) -> dict[str, dict[int, Settled]]:
        """The other owners whose status said what their checkpoints hold: worker -> range it owns -> held."""
        with self.lock:
            return {w: {r: h for r, h in self.settled[w].items() if w in self.owners.get(r, ())}
                    for w in self._others() if w in self.settled}

    def _others(self) -> set[str]:
        return {w for names in self.owners.values() for w in names if w != self.name}

    def status(self) -> dict:
        with self.lock:
            now = time.monotonic()
            return {"of": self.n, "ranges": sorted(self.owned), "tiles": len(self.tiles), "auto": self.auto,
                    "owners": {str(r): sorted(v) for r, v in self.owners.items()},
                    "workers": sorted(self.workers.snapshot()),
                    "orphaned": {str(r): {"last_owner": w, "for_s": round(now - t, 2)}
                                 for r, (t, w) in self.orphaned.items()},
                    "takeovers": list(self.takeovers), "epochs": {str(r): e for r, e in self.epochs.items()
                                                                   if r in self.owned},
                    "fenced": list(self.fenced), "peers": sorted(self.peers) if self.peers is not None else None,
                    "ignored_owners": dict(self.ignored)}

    def close(self) -> None:
        self._stop.set()
        undeclare_all([*self._entities, *self._tokens.values()])
        self._entities.clear()
        self._tokens.clear()
        self.workers.close()
