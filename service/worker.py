"""The worker: frames in over zenoh, fused into the tile store, tile updates out.

The zenoh callback checks a payload's size before it copies it into the inbox, one bounded queue per robot served in
turn (service/inbox.py: a frame that finds its robot's queue full is dropped and counted); one thread decodes, validates
and fuses; every ``bake_every_s``, once the bake thread can take them, the dirty tiles are checkpointed, baked and
published (under overload bakes and their checkpoints are shed, not frames). Rejected messages are counted per reason
and the worker keeps serving. The store is the worker's memory: on restart it resumes from the last checkpoint, and each
tile's frame log keeps a frame sent again from being fused twice.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
import psutil
import torch
import zenoh

from parkingtwin.geometry import Surface
from parkingtwin.params import Params, to_dict
from parkingtwin.tiles.bake import neighbour_reach
from parkingtwin.tiles.build import prior_tile_glb
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.committer import Committer, StoreError, error_record
from parkingtwin.tiles.fuser import FrameFuser
from parkingtwin.tiles.grid import TileId, parse_tile_key, tile_key
from parkingtwin.tiles.incremental import LiveBake
from parkingtwin.tiles.state import Changes, FrameLog
from parkingtwin.tiles.store import StoreGone, TileLocked, TileStore
from parkingtwin.tiles.tileset import root_transform
from parkingtwin.tiles.wall_halo import wall_reach

from .answers import Answers
from .baker import Baker
from .inbox import FairInbox
from .keys import Keys
from .latency import FrameTimes
from .messages import (
    MANIFEST_SCHEMA,
    STATUS_SCHEMA,
    FrameLimits,
    FrameMessage,
    Load,
    Reason,
    Rejected,
    decode_frame,
    encode_tile,
    pack,
)
from .occupancy import OccupancyPublisher
from .session import undeclare_all
from .shards import ReplayBuffer, Shards
from .trajectories import Trajectories
from .writers import LiveTokens

__all__ = ["Worker", "WorkerStats", "share_cores"]


@dataclass
class WorkerStats:
    received: int = 0
    fused: int = 0
    drops: Counter = field(default_factory=Counter)
    rejects: Counter = field(default_factory=Counter)
    last_reject: str = ""
    tile_frames_replayed: int = 0  # (frame, tile) pairs skipped because the tile holds the frame already
    last_drop: float | None = None  # epoch s of the last frame dropped
    checkpoint_s: float = 0.0
    checkpoint_deferred_s: float = 0.0  # checkpoints due but put off until the bake thread could take them
    fuse_s: float = 0.0
    decode_s: float = 0.0
    first_received: float | None = None  # epoch seconds
    last_fused: float | None = None


def share_cores(device: str) -> int:
    """For a worker process on a CPU: half the cores to torch (fusing), the rest to the committer and bake threads.

    With all cores to torch, fusing took 77-100 ms per frame instead of 50 on the 2-core CI machine (demo, 320 x 180).
    Process-wide, so the commands call it, not the class. Returns the thread count before, to restore.
    """
    before = torch.get_num_threads()
    if torch.device(device).type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))
    return before


def _placement(store: TileStore) -> dict:
    """What a watcher needs to lay the tiles out as a tileset: the floor's z range, its texel and world -> ECEF (None
    when the map is not on the Earth)."""
    g = store.geometry
    T = root_transform(store)
    return {"z_m": [-float(g.slab_m), float(g.storey_height_m)], "floor_texel_m": float(g.floor_texel_m),
            "ecef_from_world": None if T is None else T.tolist()}


class Worker:
    """One floor's worker on an open zenoh ``session`` and a writable ``store``. Use :meth:`start`, :meth:`run`,
    :meth:`close` (or the context manager)."""

    def __init__(self, session: zenoh.Session, store: TileStore, site: str, floor: str, name: str = "worker",
                 device: str = "cpu", params: Params = Params(), mode: str = "C", robots: set[str] | None = None,
                 occupancy: bool = True, shard: tuple[int, int] | str | None = None,
                 shard_peers: frozenset[str] | None = None) -> None:
        self.session, self.store, self.name, self.params, self.mode = session, store, name, params, mode
        self.keys = Keys(site, floor)
        sp = params.service
        self.limits = FrameLimits(sp.max_pixels, sp.max_message_bytes)
        self.inbox = FairInbox(sp.queue, int(sp.queue_mb * 2**20), sp.max_robots, sp.queue_s)
        self.admin: queue.Queue = queue.Queue(maxsize=1024)
        self.baker = self._baker()
        self.committer = Committer(store, max_pending=4)  # 4 snapshots: ~100 MB
        self.cache = TileCache(store, sp.cache_mb, device, committer=self.committer)
        self.fuser = FrameFuser(store, self.cache, params.dynamic, params.weights, fusion=params.fusion,
                                exposure=params.exposure, registration=params.registration)
        self.allowed = robots
        self.occupancy = OccupancyPublisher(session, store, site, floor, params.occupancy) if occupancy else None
        self.shard_spec = shard  # None: this worker owns every tile (service/shards.py)
        self.shard_peers = shard_peers  # the floor's workers by name (None: any owner token counts)
        self.shards: Shards | None = None
        self.replay = ReplayBuffer(int(sp.replay_mb * 2**20))
        self.handled_seq: dict[str, int] = {}  # robot -> the newest seq this worker has handled
        self._mark: dict[str, int] = {}  # handled_seq at the last checkpoint
        self.committed_through: dict[str, int] = {}  # ... once that checkpoint was written
        self.frames_elsewhere = 0  # frames that saw only other workers' tiles
        self._occupancy_later = False  # sharded, without range 0: occupancy starts if this worker takes range 0
        self.stats = WorkerStats()
        self.occupancy_error: OSError | None = None
        self.lock = threading.Lock()
        self.session_log = FrameLog()  # frames fused (or found fused) in this run: a repeat is a duplicate
        self.pending: dict[TileId, list[FrameTimes]] = {}  # the frames fused into a tile since its checkpoint
        self.robots: dict[str, dict] = {}
        self.trajectories = Trajectories(sp.trajectory_points, sp.trajectory_step_m, sp.max_robots)
        self.started = time.time()
        self.rate: deque[tuple[float, int]] = deque(maxlen=32)
        self._priors: dict[str, bytes] = {}  # tile -> its map prior GLB (static)
        self._prior_lock = threading.Lock()
        self._closing = threading.Event()  # set by close(): background work stops
        self._commit_soon = threading.Event()  # set by wait_baked(): the next checkpoint commits
        g = store.grid
        H = store.geometry.storey_height_m
        m = sp.map_margin_m
        self.extent = np.array([[-m, -m, -m], [g.ni * g.size_m + m, g.nj * g.size_m + m, H + m]])
        self.manifest = {tile_key(t): self._tile_entry(t) for t in store.tiles}
        self._placement = _placement(store)
        self._entities: list = []
        self.answers = Answers(name)  # queries answered off zenoh's threads (service/answers.py)
        self.connected: LiveTokens | None = None  # start(): the robots connected now

    def _baker(self) -> Baker:
        """The bake thread, reading the fuse thread's states (under their locks) and shedding by the inbox's fill."""
        sp = self.params.service
        return Baker(
            self.store,
            self._publish_tile,
            self.mode,
            on_error=lambda text: self._reject(Reason.INTERNAL_ERROR, text),
            share=sp.bake_share,
            load=self.inbox.fill,
            texture=sp.texture,
            infer=sp.infer_unseen,
            live=lambda tile: self.cache.tiles.get(tile),  # the fuse thread's states, read under their locks
            relabel=lambda tile, version: self.cache.relabel(tile, version),  # the inference when the bake is idle
            infer_every_s=sp.infer_every_s,
            frames_waiting=lambda: not self.inbox.empty() or bool(self.cache.dirty),  # the frames' rounds first
            infer_starve_s=sp.infer_starve_s,
            neighbour_wait_s=sp.neighbour_wait_s,
            write_every_s=sp.commit_every_s,  # the bakes stored as often as the states
        )

    # -- zenoh side ---------------------------------------------------------------------------------------------
    def start(self) -> Worker:
        s, a = self.session, self.answers
        self.status_pub = s.declare_publisher(self.keys.status(self.name))
        self._entities += [
            s.declare_subscriber(self.keys.frames("*"), self._on_frame),
            s.declare_queryable(self.keys.tile("*"), a.handler(self._on_tile_query)),
            s.declare_queryable(self.keys.manifest, a.handler(self._on_manifest_query)),
            s.declare_queryable(self.keys.status(self.name), a.handler(self._on_status_query)),
            s.declare_queryable(self.keys.reset("*"), a.handler(self._on_reset_query)),
            s.declare_queryable(self.keys.trajectories, a.handler(self._on_trajectories_query)),
            s.liveliness().declare_token(self.keys.status(self.name)),
        ]
        if self.shard_spec is not None:
            sp = self.params.service
            self.shards = Shards(s, self.keys, self.name, self.store.tiles, self.shard_spec, sp.takeover_after_s,
                                 new_epoch=self.store.new_epoch, peers=self.shard_peers)
            self.committer.fence_of, self.committer.on_fenced = self.shards.fence_of, self._fenced
            self.shards.start()
            if 0 not in self.shards.owned and self.occupancy is not None:  # the owner of range 0 judges the spaces
                self.occupancy = None
                self._occupancy_later = True
        self.connected = LiveTokens(s, self.keys.frames("*"))  # the robots connected now (their tokens)
        self.baker.start()
        threading.Thread(target=self._warm_priors, name="priors", daemon=True).start()
        return self

    def _on_frame(self, sample: zenoh.Sample) -> None:
        """Runs on a zenoh thread: check the size, copy into the robot's queue, never block."""
        now, key, size = time.time(), str(sample.key_expr), len(sample.payload)
        with self.lock:
            self.stats.received += 1
            if self.stats.first_received is None:
                self.stats.first_received = now
        if size > self.limits.max_bytes:  # refused before it is copied: memory is bounded by the limit, not the sender
            self._reject(
                Reason.OVERSIZE, f"{key}: message of {size} bytes exceeds the limit of {self.limits.max_bytes}"
            )
            return
        robot = key.rsplit("/", 1)[-1]
        refused = self.inbox.put(robot, size, lambda: (now, key, sample.payload.to_bytes()))
        if refused is not None:
            with self.lock:
                self.stats.drops[refused.value] += 1
                self.stats.last_drop = now
                name = robot[:64]
                if name in self.robots or len(self.robots) < self.inbox.max_robots:  # no growth by made-up names
                    r = self.robots.setdefault(name, {"frames": 0})
                    r["dropped"] = r.get("dropped", 0) + 1

    def _on_tile_query(self, query: zenoh.Query) -> None:
        """Each asked tile's newest bake, or its map prior (version 0, no frames) while no frame has reached it, so
        that a late joiner sees the whole floor; an error reply for a tile that does not exist."""
        asked = zenoh.KeyExpr(str(query.key_expr))
        with self.lock:
            known = {k: e["baked"] for k, e in self.manifest.items()}
        hits = [k for k in known if asked.intersects(zenoh.KeyExpr(self.keys.tile(k))) and self._owns(k)]
        if not hits and "*" not in str(asked) and (self.shards is None or str(asked).rsplit("/", 1)[-1] not in known):
            query.reply_err(pack({"error": "not_found", "tile": str(asked).rsplit("/", 1)[-1],
                                  "detail": "no such tile on this floor"}))
            return
        for k in hits:
            got = self._read_baked(parse_tile_key(k)) if known[k] else None
            version, glb = got if got is not None else (0, self._prior(k))
            with self.lock:
                e = self.manifest[k]
            query.reply(self.keys.tile(k), encode_tile(self.keys.site, self.keys.floor, k, version,
                                                       e["frames"] if version else 0, e["bounds"], glb,
                                                       worker=self.name))

    def _owns(self, key: str) -> bool:
        return self.shards is None or parse_tile_key(key) in self.shards.tiles

    def _prior(self, key: str) -> bytes:
        """The tile's map prior GLB, made once (about 40 ms and 18 KB a tile on ICPARK)."""
        with self._prior_lock:
            got = self._priors.get(key)
        if got is None:  # made outside the lock: a query never waits for the warm-up's whole floor
            got = prior_tile_glb(self.store, parse_tile_key(key))
            with self._prior_lock:
                self._priors[key] = got
        return got

    def _warm_priors(self) -> None:
        """Make the priors of the tiles no frame has reached yet, in the background at start (ICPARK: about 10 s of
        one core), so that a late joiner's query of the whole floor does not make them in zenoh's thread."""
        with self.lock:
            todo = sorted(k for k, e in self.manifest.items() if not e["baked"])
        for k in todo:
            if self._closing.is_set():
                return
            self._prior(k)

    def _read_baked(self, tile: TileId, retries: int = 3) -> tuple[int, bytes] | None:
        with self.baker.cv:
            got = self.baker.latest.get(tile)
        if got is not None:
            return got
        for _ in range(retries):  # the fuse thread may replace the bake between reading its version and its bytes
            try:
                return self.store.read_baked(tile)
            except (KeyError, FileNotFoundError):
                time.sleep(0.01)
        return None

    def _on_manifest_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.manifest, pack(self.manifest_message()))

    def _on_reset_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            tile = parse_tile_key(key)
        except Exception:
            tile = None
        if tile is None or key not in self.manifest:
            query.reply_err(pack({"error": "not_found", "tile": key[:40]}))
            return
        self.admin.put(tile)  # done by the fuse thread, which owns the tile states
        query.reply(str(query.key_expr), pack({"queued": key}))

    def _on_trajectories_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.trajectories, pack(self.trajectories.message(self.keys.site, self.keys.floor,
                                                                           self.name)))

    def _on_status_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status(self.name), pack(self.status_message()))

    # -- messages -------------------------------------------------------------------------------------------------
    def _tile_entry(self, tile: TileId) -> dict:
        info = self.store.state_info(tile)
        return {"version": int(info.get("version", 0)), "frames": int(info.get("frames", 0)),
                "baked": self.store.baked_version(tile), "bounds": list(self.store.grid.bounds(tile))}

    def manifest_message(self) -> dict:
        g = self.store.grid
        with self.lock:
            tiles = {k: dict(e) for k, e in self.manifest.items() if self._owns(k)}
        return {"schema": MANIFEST_SCHEMA, "site": self.keys.site, "floor": self.keys.floor, "worker": self.name,
                "grid": {"size_m": g.size_m, "ni": g.ni, "nj": g.nj},
                "world_from_map": self.store.attrs.get("world_from_map"), "tiles": tiles, "stamp_ns": time.time_ns(),
                **self._placement,
                "map": {k: self.store.attrs.get("map", {}).get(k) for k in ("sha256", "level", "source")}}

    def load_state(self, shedding: bool, now: float) -> Load:
        """:class:`Load` now: shedding while the bake rounds are held back or a frame was dropped in the last 10 s,
        behind while a robot's queue holds more than a twentieth of its frames (under the stats lock)."""
        if shedding or (self.stats.last_drop is not None and now - self.stats.last_drop < 10):
            return Load.SHEDDING
        return Load.BEHIND if self.inbox.fill() > 0.05 else Load.NORMAL

    def status_message(self) -> dict:
        b = self.baker
        with b.cv:
            to_bake, bakes, bake_s, published = len(b.to_bake), b.bakes, b.bake_s, b.published
            held_s, to_infer, infer_s = b.held_s, len(b.to_infer), b.infer_s
        with self.lock:
            st = self.stats
            now = time.time()
            window = [(t, n) for t, n in self.rate if now - t < 10]
            fps = (window[-1][1] - window[0][1]) / max(window[-1][0] - window[0][0], 1e-9) if len(window) > 1 else 0.0
            return {"schema": STATUS_SCHEMA, "site": self.keys.site, "floor": self.keys.floor, "worker": self.name,
                    "uptime_s": round(now - self.started, 1), "state": self.load_state(b.shedding, now).value,
                    "load_average": [round(v, 2) for v in os.getloadavg()],
                    "frames_received": st.received, "frames_fused": st.fused,
                    "fps": round(fps, 2), "first_received": st.first_received, "last_fused": st.last_fused,
                    "queue": self.inbox.qsize(), "queue_max": self.inbox.frames_per_robot,
                    "queue_mb": round(self.inbox.total / 2**20, 1),
                    "drops": dict(st.drops), "rejects": dict(st.rejects), "last_reject": st.last_reject,
                    "queries": self.answers.snapshot(),
                    "tiles_dirty": len(self.cache.dirty), "tiles_to_bake": to_bake,
                    "tiles_published": published, "tile_frames_replayed": st.tile_frames_replayed,
                    "bakes": bakes, "bake_s": round(bake_s, 2), "bake_share": b.share, "bake_held_s": round(held_s, 2),
                    "bake_shedding": b.shedding, "tiles_to_infer": to_infer, "inferred": b.live.inferred,
                    "infer_s": round(infer_s, 2),
                    "checkpoint_deferred_s": round(st.checkpoint_deferred_s, 2),
                    "checkpoint_s": round(st.checkpoint_s, 2),
                    "fuse_ms": round(1000 * st.fuse_s / max(st.fused, 1), 1),
                    "decode_ms": round(1000 * st.decode_s / max(st.received, 1), 1),
                    "latency_ms": b.latency.summary(),
                    "robots": dict(self.robots), "rss_mb": round(psutil.Process().memory_info().rss / 2**20, 1),
                    "store_error": self.store_error(), "stamp_ns": time.time_ns(), **self._shard_status()}

    def _shard_status(self) -> dict:
        """The status's ``shard`` part: the ranges held, the owners, the takeovers, how far this worker's
        checkpoints are written (``committed_through``, robot -> seq) and the frames it keeps for a takeover."""
        if self.shards is None:
            return {}
        r = self.replay
        return {"shard": {**self.shards.status(), "committed_through": dict(self.committed_through),
                          "frames_elsewhere": self.frames_elsewhere, "replay_frames": len(r.items),
                          "replay_mb": round(r.bytes / 2**20, 1), "replay_overflow": r.overflow}}

    def store_error(self) -> dict | None:
        """Why the store cannot be written now (path, errno, text, since, failures), from the committer, the bake
        thread or the occupancy's checkpoint; None while it can."""
        got = self.committer.store_error()
        if got is not None:
            return got
        exc = self.baker.error or self.occupancy_error
        return None if exc is None else error_record(self.store, exc)

    # -- the fuse thread ------------------------------------------------------------------------------------------
    def _reject(self, reason: str, text: str) -> None:
        with self.lock:
            self.stats.rejects[reason] += 1
            self.stats.last_reject = text[:300]

    def _validate(self, key: str, msg: FrameMessage) -> None:
        if (msg.site, msg.floor) != (self.keys.site, self.keys.floor):
            raise Rejected(
                Reason.WRONG_FLOOR, key, f"frame is for {msg.site}/{msg.floor}, this worker serves {self.keys.base}"
            )
        if key.rsplit("/", 1)[-1] != msg.robot:
            raise Rejected(Reason.ROBOT_MISMATCH, key, f"frame of robot {msg.robot!r} published on another robot's key")
        if self.allowed is not None and msg.robot not in self.allowed:
            raise Rejected(Reason.UNKNOWN_ROBOT, key, f"robot {msg.robot!r} is not in this worker's --robots")
        built = self.store.attrs.get("map", {})
        if msg.map_sha256 and built.get("sha256") and msg.map_sha256 != built["sha256"]:
            raise Rejected(Reason.WRONG_MAP, key, f"frame was recorded on map {msg.map_sha256[:12]}, this store holds "
                           f"{built['sha256'][:12]} ({built.get('source')})")
        if msg.map_level is not None and built.get("level") is not None and msg.map_level != str(built["level"]):
            raise Rejected(
                Reason.WRONG_MAP,
                key,
                f"frame was recorded on level {msg.map_level}, this store holds level {built['level']}",
            )
        c = msg.T_wc[:3, 3]
        if (c < self.extent[0]).any() or (c > self.extent[1]).any():
            raise Rejected(
                Reason.POSE_OUTSIDE_MAP, key, f"camera at {np.round(c, 2).tolist()} m is outside the floor's tiles"
            )
        if (msg.robot, msg.seq) in self.session_log:
            raise Rejected(Reason.DUPLICATE, key, f"frame {msg.robot}#{msg.seq} was fused already")

    def handle(self, received: float, key: str, data: bytes) -> bool:
        """Decode, validate and fuse one message. Returns True when it was fused."""
        started, t0 = time.time(), time.perf_counter()
        try:
            msg = decode_frame(data, self.limits, key)
            self._validate(key, msg)
        except Rejected as exc:
            self._reject(exc.reason, str(exc))
            return False
        t1 = time.perf_counter()
        if self.shards is not None:  # kept until every other owner has committed it (a takeover fuses it again)
            self.replay.add(received, key, msg.robot, msg.seq, data)
        try:
            out = self.fuser.fuse(msg.robot, msg.seq, msg.rgb, msg.depth, msg.K, msg.T_wc,
                                  tiles=None if self.shards is None else self.shards.tiles, exposure_ev=msg.exposure_ev)
        except TileLocked as exc:  # another worker owns a tile this frame sees (one writer per tile)
            self._reject(Reason.TILE_LOCKED, f"{key}: {exc}")
            return False
        self.session_log.add(msg.robot, msg.seq)
        self.handled_seq[msg.robot] = max(msg.seq, self.handled_seq.get(msg.robot, -1))
        if not self._usable(key, msg, out):
            return False
        if self.occupancy is not None:
            self.occupancy.observe(msg, out)
        times = FrameTimes(received, started, time.time())
        self._count(msg, out, times, t1 - t0, time.perf_counter() - t1)
        return bool(out["fused"]) or not out["elsewhere"]

    def _usable(self, key: str, msg: FrameMessage, out: dict) -> bool:
        """False (and a counted reject) for a frame every tile holds already or one without a usable pixel."""
        if out["replayed"]:
            with self.lock:
                self.stats.tile_frames_replayed += len(out["replayed"])
        if out["replayed"] and not out["fused"]:
            self._reject(Reason.DUPLICATE, f"{key}: frame {msg.robot}#{msg.seq} is in the store already")
            return False
        if not out["fused"] and not out["elsewhere"] and out["weight"] <= 0:
            self._reject(Reason.NO_USABLE_PIXELS, f"{key}: frame {msg.robot}#{msg.seq} has no valid depth on the map's "
                                              "surfaces (depth, depth_scale, K or the pose)")
            return False
        return True

    def _count(self, msg: FrameMessage, out: dict, times: FrameTimes, decode_s: float, fuse_s: float) -> None:
        """A handled frame in the stats (fused here, or seen only on other workers' tiles) and its robot's pose."""
        T = out["T_wc"]  # the pose fused at (registered to the map)
        yaw = float(np.degrees(np.arctan2(T[1, 2], T[0, 2])))  # the optical axis on the floor
        self.inbox.took(decode_s + fuse_s)
        with self.lock:
            st = self.stats
            if out["fused"] or not out["elsewhere"]:
                st.fused += 1
                st.last_fused = time.time()
                self.rate.append((st.last_fused, st.fused))
            else:
                self.frames_elsewhere += 1  # another worker's tiles only: theirs to count
            st.decode_s += decode_s
            st.fuse_s += fuse_s
            r = self.robots.setdefault(msg.robot, {"frames": 0})
            r.update(frames=r["frames"] + 1, seq=msg.seq, x=round(float(T[0, 3]), 3),
                     y=round(float(T[1, 3]), 3), yaw_deg=round(yaw, 1), stamp_ns=msg.stamp_ns)
            if out["exposure"] is not None:  # the camera's self-calibration (none where the frame gave its exposure)
                r["exposure"] = {k: out["exposure"][k] for k in ("ev", "source", "vignette_corner")}
            if out["registration"] is not None:  # how far the odometry was moved to fit the map
                r["registration"] = {k: out["registration"][k] for k in ("outcome", "step_m", "constrained", "sigma_m")}
        self.trajectories.add(msg.robot[:64], msg.stamp_ns or time.time_ns(), T[0, 3], T[1, 3], yaw)
        with self.lock:
            for t in out["fused"]:
                self.pending.setdefault(t, []).append(times)

    def _handle_safe(self, item: tuple[float, str, bytes]) -> None:
        try:
            self.handle(*item)
        except Exception as exc:  # a bug must not stop the service: count it, say what it was
            gone = self._store_gone()  # (a valid frame whose tiles cannot be read is not a bug of the worker's)
            reason = Reason.INTERNAL_ERROR if gone is None else Reason.STORE_UNAVAILABLE
            self._reject(reason, f"{item[1]}: {exc.__class__.__name__}: {exc}" if gone is None else str(gone))

    def _store_gone(self) -> StoreGone | None:
        """The :class:`StoreGone` error when the store this worker was started on is no longer there, else None."""
        try:
            self.store.check_present()
        except StoreGone as exc:
            return exc
        return None

    def checkpoint(self, commit: bool = True) -> list[TileId]:
        """Hand the tiles fused since the last checkpoint, labelled, to the bake thread (which reads them in memory),
        and with ``commit`` a snapshot of every tile changed since the last commit to the committer (fuse thread;
        both write in their own threads). Returns the tiles handed to the bake."""
        if self.occupancy is not None:
            self.occupancy.checkpoint()
        t0 = time.perf_counter()
        self._reach_neighbours()
        tiles = sorted(self.cache.dirty)
        self.cache.dirty.clear()
        handed, offers = time.time(), {}
        for t in tiles:
            offers[t] = offer = self.cache.offer(t)
            with self.lock:
                frames = self.pending.pop(t, [])
            self.baker.expect(t, offer.version, frames, handed)
        if commit:
            self._mark = dict(self.handled_seq)  # written once the committer is idle (after this flush)
            self.cache.flush()  # evictions went to the committer already
        self.baker.offer(offers)
        with self.lock:
            self.stats.checkpoint_s += time.perf_counter() - t0
        return tiles

    def _reach_neighbours(self) -> None:
        """A floor, ceiling or wall changed within the seam filter's reach of a border (a wall: of the end where it
        runs on into the next tile) changes the bake of the (fused, cached) tile across it: that tile is marked
        changed there and baked with this checkpoint, under a new label. A wall changed beyond the seams' reach but
        within the wall inference's changes only the neighbour's inferred walls: inferred again when idle."""
        live = self.baker.live
        for t in list(self.cache.dirty):
            state = self.cache.tiles.get(t)
            if state is None:
                continue
            reach = []
            if state.changed.floor is not None:
                reach += [(nb, Changes(floor=rect)) for nb, rect in
                          neighbour_reach(t, state.changed.floor, self.store.floor_n, live.r).items()]
            if state.changed.ceiling is not None:
                reach += [(nb, Changes(ceiling=rect)) for nb, rect in
                          neighbour_reach(t, state.changed.ceiling, live.nc, live.r_ceiling).items()]
            if state.changed.wall is not None:  # (a neighbour's strips that run on into the changed ones)
                seams = wall_reach(self.store, t, state.changed.wall, live.r_wall)
                inferred = wall_reach(self.store, t, state.changed.wall, live.r_wall_infer)
                again = {nb: span for nb, span in inferred.items() if nb not in seams
                         and not self.baker.reinfer(nb, {Surface.WALL})}
                reach += [(nb, Changes(wall=span)) for nb, span in {**seams, **again}.items()]
            for nb, changes in reach:
                other = self.cache.tiles.get(nb)
                if other is not None and other.frames:
                    other.changed = other.changed | changes
                    # the same sums, a new bake: a new label, committed too (a stored bake names a stored state)
                    other.dirty = other.unsaved = True
                    self.cache.dirty.add(nb)

    def _publish_tile(self, tile: TileId, version: int, bake: LiveBake, frames: int) -> None:
        """The bake thread's output: a tile update on the tile's key (texture-only where the bake says what
        changed since the version it patches), and the manifest entry."""
        self._put_update(tile, version, bake.glb, frames, bake.textures, bake.base)

    def _put_update(self, tile: TileId, version: int | None, glb: bytes | None, frames: int = 0,
                    textures: dict[str, bytes] | None = None, base: int = 0) -> None:
        """A tile update on the tile's key (a tombstone when ``glb`` is None: the tile's committed version, no
        frames; only the ``textures`` that changed since version ``base`` where given), then the tile's manifest
        entry (its ``frames``: those of the bake shown)."""
        entry = self._tile_entry(tile)
        if glb is not None:
            entry.update(frames=frames, baked=version)
        k = tile_key(tile)
        update = encode_tile(self.keys.site, self.keys.floor, k, entry["version"] if glb is None else version,
                             frames if glb is not None else 0, entry["bounds"], glb, worker=self.name,
                             textures=textures, base=base)
        self.session.put(self.keys.tile(k), update, congestion_control=zenoh.CongestionControl.BLOCK)
        with self.lock:
            self.manifest[k] = entry

    def wait_baked(self, timeout_s: float = 60.0) -> bool:
        """Block until everything fused so far has been checkpointed, committed, baked and published."""
        end = time.monotonic() + timeout_s
        self._commit_soon.set()  # the next checkpoint commits too, whenever the last one was
        while (self.cache.dirty or self.pending or self._commit_soon.is_set()) and time.monotonic() < end:
            time.sleep(0.02)
        return self._bakes_done(max(end - time.monotonic(), 0.0)) and not self.cache.dirty

    def _bakes_done(self, timeout_s: float = 60.0) -> bool:
        """Block until everything checkpointed has been committed, baked and published (the fuse thread may call
        it: it does not wait for a checkpoint)."""
        self.committer.drain(timeout_s)
        return self.baker.wait(timeout_s)

    def remove(self, tile: TileId) -> None:
        """Forget a tile's fused colours (e.g. after the floor was repainted): an empty state is committed, its bakes
        are deleted and a tombstone is published; the tile comes back with the next frame that sees it. Its frame
        log is cleared too, so frames sent again are fused again."""
        self._bakes_done()  # no bake of this tile in flight (only this thread checkpoints)
        self.baker.forget(tile)
        state = self.cache.get(tile)
        with state.lock:
            for acc in (state.floor, state.wall, state.ceiling):
                acc.zero_()
        state.log = FrameLog()
        state.dirty = state.unsaved = True
        self.cache.flush()
        self.committer.drain()
        self.baker.forget(tile)  # the empty state is not baked: the tombstone says what there is
        self.cache.dirty.discard(tile)
        self.store.delete_baked(tile)
        self.session_log = FrameLog()  # frames may be sent again for this tile; the other tiles' logs still hold
        self._put_update(tile, None, None)
        with self.lock:
            self.pending.pop(tile, None)

    def _fenced(self, tile: TileId, exc: Exception) -> None:
        """The store refused a commit of ``tile``: its range has a newer owner (it took the range while this worker
        was cut off). Give the range up (committer thread): no more fusing or commits into it; the status's
        ``shard.fenced`` says when and why. Its frames are the new owner's to fuse (it replays what it keeps)."""
        self.shards.give_up(tile, str(exc))

    def _shard_round(self) -> None:
        """Sharded: say how far this worker's checkpoints are written, forget the frames every other owner has
        committed, and take the ranges whose owner is gone (fuse thread)."""
        if self.committer.idle():
            self.committed_through = self._mark
        self.shards.prune(self.replay)
        for r, last, waited in self.shards.poll():
            self._take_over(r, last, waited)

    def _take_over(self, r: int, last: str, waited_s: float) -> None:
        """Own range ``r``: its tiles resume from their last checkpoint (a dead writer's commit claims dropped), and
        every kept frame is fused again into them; each tile's frame log skips the frames it holds already."""
        t0 = time.monotonic()
        tiles = self.shards.take(r)
        for t in tiles:
            self.store.release_claims(t)
        only, again = frozenset(tiles), 0
        for received, key, _, _, data in list(self.replay.items):
            try:
                started = time.time()
                msg = decode_frame(data, self.limits, key)
                out = self.fuser.fuse(msg.robot, msg.seq, msg.rgb, msg.depth, msg.K, msg.T_wc, tiles=only,
                                      exposure_ev=msg.exposure_ev)
                times = FrameTimes(received, started, time.time())
            except Exception as exc:  # a frame that failed here failed before: counted once, there
                self._reject(Reason.INTERNAL_ERROR, f"{key}: takeover of range {r}: {exc.__class__.__name__}: {exc}")
                continue
            again += bool(out["fused"])
            with self.lock:
                for t in out["fused"]:
                    self.pending.setdefault(t, []).append(times)
        if r == 0 and self._occupancy_later:
            sp = self.params.occupancy
            self.occupancy = OccupancyPublisher(self.session, self.store, self.keys.site, self.keys.floor, sp)
            self._occupancy_later = False
        with self.lock:
            for t in tiles:
                self.manifest[tile_key(t)] = self._tile_entry(t)
        self.shards.takeovers.append({"range": r, "from": last, "tiles": len(tiles), "frames_fused_again": again,
                                      "orphaned_s": round(waited_s, 2), "took_s": round(time.monotonic() - t0, 2),
                                      "at": time.time()})

    def publish_status(self) -> None:
        self.status_pub.put(pack(self.status_message()))

    def run(self, stop: threading.Event, idle_exit_s: float | None = None) -> None:
        """Serve until ``stop`` is set, or with ``idle_exit_s`` until that long after the last robot left: once a
        robot has come (a frame or its liveliness token), when none is connected, no frame came for that long and
        none is queued. A worker no robot has reached yet waits for one (a robot may start late on a loaded
        machine: an idle clock from the start once ended a worker before its robots had imported torch)."""
        sp = self.params.service
        last_bake = last_commit = last_status = last_frame = time.monotonic()
        while not stop.is_set():
            # a store that cannot be written pauses fusion: frames wait in the inbox (bounded; past it they are
            # dropped and counted per robot) until the committer's retries get through
            if self.committer.error is None:
                item = self.inbox.get(0.05)
            else:
                item = None
                stop.wait(0.05)
            while not self.admin.empty():
                self.remove(self.admin.get_nowait())
            now = time.monotonic()
            if item is not None:
                self._handle_safe(item)
                last_frame = now
            elif self.connected is not None and self.connected.snapshot():
                last_frame = now  # a connected robot that sends nothing yet is not idleness
            # the bake reads the fused tiles from memory as soon as it can; the commits (a dense tile's state is 26 MB,
            # written in 200-300 ms) follow every commit_every_s, when the committer has written the last ones
            if now - last_bake >= sp.bake_every_s and self.baker.ready():
                self.stats.checkpoint_deferred_s += now - last_bake - sp.bake_every_s
                commit = (now - last_commit >= sp.commit_every_s or self._commit_soon.is_set()) \
                    and self.committer.idle()
                try:
                    self.checkpoint(commit)
                    self.occupancy_error = None
                except OSError as exc:  # the occupancy's write: kept for the next checkpoint
                    self.occupancy_error = exc
                except Exception:  # a store gone under the worker (reported; the fused tiles wait in memory)
                    if (gone := self._store_gone()) is None:
                        raise
                    self.occupancy_error = gone
                last_bake = time.monotonic()
                if commit:
                    last_commit = last_bake
                    self._commit_soon.clear()
            if self.shards is not None:
                self._shard_round()
            if now - last_status >= sp.status_every_s:
                self._check_parts()
                self.publish_status()
                last_status = now
            if idle_exit_s is not None and now - last_frame > idle_exit_s and self.inbox.empty() \
                    and (self.stats.received or (self.connected is not None and self.connected.seen)):
                break

    def _check_parts(self) -> None:
        """RuntimeError when the bake or the committer thread has died (they catch every error of their own; only
        something like SystemExit ends them): a worker that no longer bakes or commits must not look alive."""
        for part, thread in (("bake", self.baker.thread), ("committer", self.committer.thread)):
            if not thread.is_alive():
                raise RuntimeError(f"the {part} thread stopped; frames fused since the last checkpoint are in memory "
                                   "only: restart the worker (it resumes from the store)")

    def close(self) -> None:
        """Stop taking frames, fuse those already queued, checkpoint, bake and publish, release the tiles.

        Raises :class:`StoreError` when the store stayed unwritable for ``[service] store_retry_s``: the tiles
        it names keep their last committed state, the frames fused since are lost (and said so)."""
        self._closing.set()
        self._stop_serving()
        if self.committer.error is None:
            while (item := self.inbox.get_nowait()) is not None:
                self._handle_safe(item)
        self.committer.give_up_s = self.params.service.store_retry_s  # from here on, an unwritable store ends it
        saved = self._last_checkpoint()
        self.baker.close()
        if self.occupancy is not None:
            try:
                self.occupancy.close()
            except OSError as exc:
                self.occupancy_error = exc
        if saved and self.committer.drain(self.params.service.store_retry_s):
            self.committed_through = dict(self.handled_seq)  # the peers may forget what this worker fused
        self.publish_status()
        if saved:
            self.cache.close()  # releases the tiles' locks
        if self.shards is not None:  # the tiles are written and unlocked: a peer may take them now
            self.shards.close()
        lost = self.committer.close(timeout_s=0.0 if not saved else None)
        gone = self._store_gone()
        if gone is not None:  # one line, and nothing written into what is left of it
            raise StoreError(gone.source, gone.fault, gone.hint).with_lost(lost, self.inbox.qsize())
        if lost or self.occupancy_error is not None:
            exc = self.committer.error or self.occupancy_error
            raise StoreError.of(self.store, exc).with_lost(lost, self.inbox.qsize())
        self.store.root.attrs["worker"] = {"name": self.name, "closed": time.time(), "params": to_dict(self.params)}

    def _stop_serving(self) -> None:
        """Undeclare the worker's subscribers, queryables and tokens; stop answering."""
        undeclare_all(self._entities)
        self._entities.clear()
        self.answers.close()
        if self.connected is not None:
            self.connected.close()

    def _last_checkpoint(self) -> bool:
        """The closing checkpoint and its commits; whether they were written."""
        try:
            self.checkpoint()
            return self.committer.drain()
        except StoreError:
            return False
        except OSError as exc:
            self.occupancy_error = exc
            return self.committer.drain(self.params.service.store_retry_s)
        except Exception:  # a store gone under the worker fails its reads anywhere (a tile's samples, a mesh)
            if self._store_gone() is None:
                raise
            return False

    def __enter__(self) -> Worker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
