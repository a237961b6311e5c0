"""A robot's frames until the service holds them: each frame sent is kept until the workers say their written
checkpoints hold it in every range of the floor's tiles (service/durable.py), and sent again, marked as a resend,
when no worker has said so ``resend_after_s`` after it went out. A frame put while the robot's router is down, dropped
by a full queue, or fused only by a worker that lost its range before it committed, is so sent again; a worker that
has it already counts the resend as known. At the end of a recording the robot waits up to ``wait_s`` for the last
frames to be held. Memory is bounded: past ``keep_mb`` the oldest kept frames are forgotten, and counted.

A frame is held once, for each of the floor's ``n`` ranges, some worker's answer said that range holds it (the answers
of different workers and times are joined: a commit once written stays written), or once a worker refused it for
what it is (sending it again cannot help).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import msgpack
import zenoh
from tqdm import tqdm

from .keys import EVERY_WORKER, Keys
from .messages import RESEND
from .settled import Settled

__all__ = ["AckPolicy", "Keeper", "Unacked", "ask_acks"]


@dataclass(frozen=True)
class AckPolicy:
    """How a robot keeps its frames: ask the workers every ``every_s``; send a frame again ``resend_after_s`` after it
    went out while no answer holds it, and again after twice as long each time, at most ``resend_max_s`` (a store out
    of reach for a minute costs a few resends a frame, not one every few seconds), at most ``resend_per_s`` frames a
    second (a backlog goes in steps a worker's queue takes, beside the new frames); at the end wait at most
    ``wait_s`` (0: not at all); keep at most ``keep_mb`` of frames (None: keep nothing, send each once)."""

    every_s: float = 1.0
    resend_after_s: float = 10.0
    resend_max_s: float = 60.0
    resend_per_s: float = 5.0
    wait_s: float = 60.0
    keep_mb: float | None = 256.0


class Unacked:
    """The frames a robot has sent that the service does not hold yet: seq -> (when last sent, times sent again,
    message)."""

    def __init__(self, policy: AckPolicy = AckPolicy()) -> None:
        self.policy = policy
        self.items: OrderedDict[int, tuple[float, int, bytes]] = OrderedDict()
        self.bytes = 0
        self.of = 0  # the floor's ranges, as the last answer said
        self.held: dict[int, Settled] = {}  # range -> the seqs some worker said it holds (robot "": this robot's)
        self.refused = Settled()
        self.counts = {"held": 0, "refused": 0, "resent": 0, "forgotten": 0}

    def sent(self, seq: int, msg: bytes, now: float) -> None:
        """Frame ``seq`` went out at ``now`` (monotonic s); kept until held (the oldest forgotten past the bound)."""
        if self.policy.keep_mb is None or self._done(seq):
            return
        old = self.items.pop(seq, None)
        self.bytes -= len(old[2]) if old is not None else 0
        self.items[seq] = (now, 0, msg)
        self.bytes += len(msg)
        while self.bytes > self.policy.keep_mb * 2**20 and self.items:
            self.bytes -= len(self.items.popitem(last=False)[1][2])
            self.counts["forgotten"] += 1

    def learn(self, answer: dict) -> None:
        """One worker's answer (service/durable.py ``Durable.acks``); a malformed one changes nothing (ValueError,
        KeyError or TypeError)."""
        of = int(answer["of"])
        if not 0 < of <= 1024:
            raise ValueError(f"acks: {of} ranges")
        held = {int(r): Settled.from_wire({"": flat}) for r, flat in answer["settled"].items()}
        refused = Settled.from_wire({"": answer["refused"]})
        if of != self.of:  # the floor was cut anew (an auto worker learnt it): earlier answers are of other ranges
            self.of, self.held = of, {}
        for r, runs in held.items():
            if 0 <= r < of:
                self.held.setdefault(r, Settled()).join(runs)
        self.refused.join(refused)
        for seq in [s for s in self.items if self._done(s)]:
            self.bytes -= len(self.items.pop(seq)[2])
            self.counts["refused" if ("", seq) in self.refused else "held"] += 1

    def _done(self, seq: int) -> bool:
        if ("", seq) in self.refused:
            return True
        return self.of > 0 and all(("", seq) in self.held.get(r, ()) for r in range(self.of))

    def due(self, now: float) -> list[tuple[int, bytes]]:
        """The kept frames due to be sent again at monotonic ``now`` (oldest first, at most a round's share of
        ``resend_per_s``), marked as sent again then."""
        p = self.policy
        most = max(1, round(p.resend_per_s * p.every_s))
        out = [(seq, n, msg) for seq, (t, n, msg) in self.items.items()
               if now - t >= min(p.resend_after_s * 2 ** min(n, 16), max(p.resend_max_s, p.resend_after_s))][:most]
        for seq, n, msg in out:
            self.items[seq] = (now, n + 1, msg)
            self.items.move_to_end(seq)
        self.counts["resent"] += len(out)
        return [(seq, msg) for seq, _, msg in out]

    def summary(self) -> dict:
        return {**self.counts, "unacked": len(self.items)}


def ask_acks(session: zenoh.Session, keys: Keys, robot: str, timeout_s: float = 1.0) -> list[dict]:
    """Every worker's answer to what it holds of ``robot``'s frames (a worker busy or out of reach answers nothing:
    it is asked again next time)."""
    try:
        replies = list(session.get(keys.acks(robot), timeout=timeout_s, **EVERY_WORKER))
    except zenoh.ZError:
        return []
    out = []
    for reply in replies:
        try:
            out.append(msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False))
        except (ValueError, TypeError, AttributeError, msgpack.UnpackException):
            continue
    return out


class Keeper:
    """Robot ``robot``'s kept frames on ``publisher`` (its frame key): :meth:`sent` after each put; a thread asks the
    workers every ``policy.every_s`` and puts the frames due again; :meth:`finish` waits for the last ones."""

    def __init__(self, session: zenoh.Session, keys: Keys, robot: str, publisher: zenoh.Publisher,
                 policy: AckPolicy = AckPolicy()) -> None:
        self.session, self.keys, self.robot, self.publisher = session, keys, robot, publisher
        self.unacked, self.lock = Unacked(policy), threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="acks", daemon=True)

    def start(self) -> Keeper:
        if self.unacked.policy.keep_mb is not None:
            self.thread.start()
        return self

    def sent(self, seq: int, msg: bytes) -> None:
        with self.lock:
            self.unacked.sent(seq, msg, time.monotonic())

    def _round(self) -> int:
        """Ask, then put what is due again; returns how many frames are still kept."""
        answers = ask_acks(self.session, self.keys, self.robot)  # (outside the lock: a put goes on meanwhile)
        with self.lock:
            u = self.unacked
            for answer in answers:
                try:
                    u.learn(answer)
                except (ValueError, TypeError, KeyError, AttributeError):  # a worker of another release: next one
                    continue
            due = u.due(time.monotonic())
            left = len(u.items)
        for _, msg in due:
            self.publisher.put(msg, attachment=RESEND)
        return left

    def _run(self) -> None:
        while not self._stop.wait(self.unacked.policy.every_s):
            self._round()

    def finish(self, progress: bool = False) -> dict:
        """Wait until every kept frame is held (at most ``policy.wait_s``; ``progress``: a bar of the frames held);
        what happened to the frames."""
        p = self.unacked.policy
        if p.keep_mb is not None:
            end = time.monotonic() + p.wait_s
            with self.lock:
                left = len(self.unacked.items)
            bar = tqdm(total=left, desc=f"robot {self.robot}: held by the service", unit="frame",
                       disable=not progress or not left)
            while left and time.monotonic() < end:
                now_left = self._round()
                bar.update(left - now_left)
                left = now_left
                if left:
                    time.sleep(p.every_s)
            bar.close()
        self.stop()
        with self.lock:
            return self.unacked.summary()

    def stop(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
