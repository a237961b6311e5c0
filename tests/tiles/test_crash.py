"""A writer killed with SIGKILL at random moments of its checkpoints never leaves the store unreadable or mixed."""

import os
import random
import signal
import subprocess
import sys
import time

import pytest

from parkingtwin.tiles.store import TileStore

WRITER = r"""
import sys, torch
from parkingtwin.tiles.store import TileStore
store = TileStore.open(sys.argv[1], "r+")
tiles = store.tiles[:3]
locks = [store.lock(t) for t in tiles]
states = [store.load_state(t) for t in tiles]


def round():
    for s in states:
        v = s.version + 1
        # every array of version v says v, so a reader can tell a mix of versions apart
        s.floor[:, :5000] = float(v)
        s.wall[:, :50] = float(v)
        s.log.add("w", v)
        store.commit_state(s)


round()  # one committed version before the kills start, however loaded the machine is
print("ready", flush=True)
while True:
    round()
"""


@pytest.mark.slow
def test_sigkill_during_checkpoints(fresh_store):
    store = fresh_store()
    rng = random.Random(7)
    committed_before, caught_mid_checkpoint = 0, 0
    for _ in range(8):
        p = subprocess.Popen([sys.executable, "-c", WRITER, store.path], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.05, 0.6))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        reader = TileStore.open(store.path)  # opens
        versions = []
        for t in reader.tiles[:3]:
            s = reader.load_state(t)
            v = s.version
            versions.append(v)
            assert v == reader.state_info(t).get("version", 0)
            if v:
                assert (s.floor[:, :5000] == v).all() and (s.wall[:, :50] == v).all()
                assert len(s.log) == v and ("w", v) in s.log
            # the next version's arrays, half written when the kill came, are there and ignored
            caught_mid_checkpoint += f"v{v + 1}" in reader.root.get(f"state/{t[0]}_{t[1]}", {})
        assert min(versions) >= committed_before  # committed versions never go back
        committed_before = min(versions)
    assert committed_before > 0  # what the writer committed survived the kills
    assert caught_mid_checkpoint >= 4  # and most kills landed inside a checkpoint
    # a new writer can take the tiles again: the kernel dropped the dead writer's locks
    for t in store.tiles[:3]:
        store.lock(t).release()
