"""Each robot's trail: bounded, decimated by distance, and answered to a late query over zenoh."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
import zenoh
from svc_helpers import frame_message, worker_in_process

from parkingtwin.datasets import IcparkDataset
from parkingtwin.service.keys import Keys
from parkingtwin.service.trajectories import TRAJECTORIES_SCHEMA, Trajectories

KEYS = Keys("demo", "B1")


def test_trails_are_decimated_and_bounded():
    t = Trajectories(points=5, step_m=0.5, max_robots=2)
    kept = [t.add("a", k, 0.1 * k, 0.0, 0.0) for k in range(40)]  # 4 m at 0.1 m a pose
    trail = t.message("s", "f", "w")["robots"]["a"]
    assert sum(kept) > 5 and len(trail["x"]) == 5  # the oldest went
    assert np.all(np.diff(trail["x"]) >= 0.5 - 1e-9) and trail["x"][-1] == pytest.approx(3.5)
    assert trail["stamp_ns"] == sorted(trail["stamp_ns"])
    t.add("b", 0, 0, 0, 0)
    t.add("c", 0, 0, 0, 0)  # a third robot: the one heard from longest ago ("a") goes
    assert set(t.message("s", "f", "w")["robots"]) == {"b", "c"}
    with pytest.raises(ValueError, match="trajectory bounds"):
        Trajectories(points=0)


def test_a_late_query_gets_the_robots_trails(tiny_ds, tiny_store):
    ds = IcparkDataset(tiny_ds)
    with worker_in_process(tiny_store(), status_every_s=0.5, trajectory_step_m=0.05) as (worker, cs, _):
        for i in range(12):
            cs.put(KEYS.frames("r1"), frame_message(ds, i), congestion_control=zenoh.CongestionControl.BLOCK)
        end = time.monotonic() + 60
        while worker.stats.fused < 12 and time.monotonic() < end:
            time.sleep(0.1)
        replies = [r.ok for r in cs.get(KEYS.trajectories, timeout=5) if r.ok is not None]
    assert len(replies) == 1
    m = msgpack.unpackb(replies[0].payload.to_bytes())
    assert m["schema"] == TRAJECTORIES_SCHEMA and set(m["robots"]) == {"r1"}
    trail = m["robots"]["r1"]
    poses = np.array([ds.frame(i).T_wc[:2, 3] for i in range(12)])
    got = np.column_stack([trail["x"], trail["y"]])
    assert 2 <= len(got) <= 12
    # the first pose is kept, each later one is a frame's: as registered to the map (the poses given are exact here,
    # the registration's own error is about a centimetre)
    assert np.allclose(got[0], poses[0], atol=0.04)
    assert all(np.min(np.linalg.norm(poses - p, axis=1)) < 0.04 for p in got)
    assert np.all(np.linalg.norm(np.diff(got, axis=0), axis=1) >= 0.05 - 1e-3)
