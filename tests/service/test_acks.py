"""A robot keeps each frame until the workers' acks say every range of the floor holds it (service/acks.py), from
what each worker's written checkpoints hold (service/durable.py)."""

import pytest

from parkingtwin.service.acks import AckPolicy, Unacked
from parkingtwin.service.durable import Durable


def _answer(of: int, settled: dict[int, list[int]], refused: list[int] = ()) -> dict:
    return {"worker": "w", "of": of, "settled": {str(r): runs for r, runs in settled.items()}, "refused": list(refused)}


def test_a_frame_is_forgotten_only_once_every_range_holds_it_or_it_was_refused():
    u = Unacked(AckPolicy())
    for seq in range(6):
        u.sent(seq, bytes(10), now=0.0)
    u.learn(_answer(2, {0: [0, 4]}))  # one worker: range 0 holds 0-3
    assert list(u.items) == [0, 1, 2, 3, 4, 5]
    u.learn(_answer(2, {1: [2, 6]}, refused=[5, 6]))  # another: range 1 holds 2-5, and frame 5 was refused
    assert list(u.items) == [0, 1, 4]  # 2 and 3 held in both ranges; 5 refused; 4 only in range 1
    assert u.summary() == {"held": 2, "refused": 1, "resent": 0, "forgotten": 0, "unacked": 3}
    u.learn(_answer(2, {0: [0, 2], 1: [0, 2]}))  # answers of different workers and times are joined
    assert list(u.items) == [4] and u.bytes == 10
    u.learn(_answer(3, {0: [4, 5], 1: [4, 5]}))  # the floor cut anew: earlier answers say nothing of range 2
    assert list(u.items) == [4]


def test_frames_go_again_with_a_growing_interval_and_the_oldest_are_forgotten_past_the_bound():
    u = Unacked(AckPolicy(resend_after_s=2.0, resend_max_s=5.0, resend_per_s=3.0, keep_mb=3 * 100 / 2**20))
    for seq in range(4):  # 4 frames of 100 bytes in a bound of 300
        u.sent(seq, bytes(100), now=0.0)
    assert list(u.items) == [1, 2, 3] and u.summary()["forgotten"] == 1
    assert u.due(1.9) == []
    assert [s for s, _ in u.due(2.0)] == [1, 2, 3]
    assert u.due(3.9) == []  # again after twice as long
    assert [s for s, _ in u.due(6.0)] == [1, 2, 3]
    assert u.due(10.9) == [] and len(u.due(11.0)) == 3  # at most resend_max_s apart
    assert u.summary()["resent"] == 9
    paced = Unacked(AckPolicy(resend_after_s=1.0, resend_per_s=2.0))
    for seq in range(5):
        paced.sent(seq, b"x", 0.0)
    assert [s for s, _ in paced.due(1.0)] == [0, 1] and [s for s, _ in paced.due(1.0)] == [2, 3]  # two a round
    keep_none = Unacked(AckPolicy(keep_mb=None))
    keep_none.sent(0, bytes(10), 0.0)
    assert not keep_none.items


@pytest.mark.parametrize("answer", [{"of": 0, "settled": {}, "refused": []}, {"of": 2, "settled": {"0": [3, 1]},
                                    "refused": []}, {"of": 2, "settled": {}, "refused": [1]}, {"settled": {}}])
def test_a_malformed_answer_is_refused_whole(answer):
    u = Unacked()
    u.sent(1, b"x", 0.0)
    with pytest.raises((ValueError, KeyError, TypeError)):
        u.learn(answer)
    assert list(u.items) == [1]


def test_a_worker_acks_what_its_written_checkpoints_hold_in_the_ranges_it_still_owns():
    owned = {0, 1}
    d = Durable(lambda: set(owned), lambda: 2)
    for seq in range(3):
        d.handled("r1", seq)
    d.mark()  # a committing checkpoint: its commits hold 0-2
    d.handled("r1", 3)
    assert d.acks("r1")["settled"] == {}  # nothing written yet
    d.written()
    assert d.acks("r1") == {"of": 2, "settled": {"0": [0, 3], "1": [0, 3]}, "refused": []}
    assert d.acks("r2")["settled"] == {"0": [], "1": []}
    d.mark()
    owned.discard(1)  # fenced off range 1 before its commits were written: they may have been refused
    d.written()
    assert d.acks("r1")["settled"] == {"0": [0, 4]}
    d.refuse("r1", 9)
    assert d.acks("r1")["refused"] == [9, 10] and d.acks("r2")["refused"] == []
