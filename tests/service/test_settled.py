"""The runs of seqs a worker's status says its checkpoints hold (service/settled.py), and the kept frames a peer
prunes by them: a gap below an owner's newest frame stays kept."""

from __future__ import annotations

import random

import pytest

from parkingtwin.service.settled import MAX_RUNS, Settled
from parkingtwin.service.shards import ReplayBuffer


def test_runs_merge_in_any_order_and_answer_membership():
    seqs = [*range(0, 40), *range(60, 100), 150]
    order = seqs[:]
    random.Random(3).shuffle(order)
    s = Settled()
    for q in order:
        s.add("r1", q)
        s.add("r1", q)  # again: nothing changes
    assert s.runs == {"r1": [[0, 40], [60, 100], [150, 151]]}
    assert all(("r1", q) in s for q in seqs)
    assert not any(("r1", q) in s for q in (-1, 40, 59, 100, 149, 151)) and ("r2", 0) not in s
    assert s.newest() == {"r1": 150}
    s.add("r1", 101), s.add("r1", 100)
    assert s.runs["r1"][1] == [60, 102]
    assert Settled.from_wire(s.to_wire()).runs == s.runs
    c = s.copy()
    c.add("r1", 45)
    assert ("r1", 45) not in s


def test_scattered_seqs_are_bounded_the_oldest_forgotten():
    s = Settled()
    for q in range(0, 4 * MAX_RUNS, 2):
        s.add("r1", q)
    assert len(s.runs["r1"]) == MAX_RUNS and ("r1", 4 * MAX_RUNS - 2) in s and ("r1", 0) not in s


@pytest.mark.parametrize("wire", [[1, 2], {"r1": [3, 2]}, {"r1": [0, 5, 4, 9]}, {"r1": [0, 1, 2]}, {"r1": "ab"},
                                  {"r1": [0, "x"]}, {"r1": list(range(0, 4 * MAX_RUNS + 4, 2))}])
def test_a_peers_bad_runs_are_refused(wire):
    with pytest.raises((ValueError, TypeError)):
        Settled.from_wire(wire)


def test_kept_frames_in_an_owners_gap_stay_kept():
    """The owner holds frames 0-4 and 8-9 of r1 (cut off from 5-7): a newest-seq mark would let the peer forget 5-7."""
    buf = ReplayBuffer(2**20)
    for q in range(10):
        buf.add(0.0, "k", "r1", q, b"x")
    owner, other = Settled(), Settled()
    for q in [*range(5), 8, 9]:
        owner.add("r1", q)
    for q in range(10):
        other.add("r1", q)
    buf.prune([owner, other])
    assert [it[3] for it in buf.items] == [5, 6, 7] and buf.bytes == 3
