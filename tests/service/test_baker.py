"""The bake thread's share of the time: under overload it sheds bake rounds, not frames."""

import time
from types import SimpleNamespace

import pytest
import torch

from parkingtwin.fusion import C
from parkingtwin.service.baker import Baker
from parkingtwin.tiles.state import BakeOffer, Changes, TileState

ROUND_S = 0.1
OFFER = BakeOffer(TileState((0, 0), torch.zeros((C, 0)), torch.zeros((C, 0))), 1, 1, Changes())


class _Store:
    """What the baker reads of a store: every tile has fused frames and a baked GLB."""

    floor_n = 8
    geometry = SimpleNamespace(floor_texel_m=0.025)

    def state_info(self, tile):
        return {"frames": 1}

    def read_baked(self, tile):
        return 1, b"glb"


@pytest.fixture
def rounds(monkeypatch):
    starts: list[float] = []

    def bake_round(self, tiles):
        starts.append(time.monotonic())
        time.sleep(ROUND_S)

    monkeypatch.setattr(Baker, "_bake", bake_round)
    return starts


def _keep_busy(b: Baker, seconds: float) -> None:
    """A tile offered every 10 ms for ``seconds``: always something to bake."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b.offer({(0, 0): OFFER})
        time.sleep(0.01)


@pytest.mark.parametrize("share", [1.0, 0.25])
def test_rounds_take_at_most_their_share(rounds, share):
    b = Baker(_Store(), lambda *a: None, share=share).start()
    _keep_busy(b, 1.6)
    b.close()
    gaps = [b - a for a, b in zip(rounds, rounds[1:], strict=False)]
    assert len(gaps) >= 2
    if share == 1.0:  # back to back
        assert max(gaps) < ROUND_S * 2 and b.held_s < 0.1
    else:  # each round waits three of its own lengths: bakes take a quarter of the time
        assert min(gaps) > ROUND_S / share * 0.9 and b.held_s > 0.5
        assert ROUND_S * len(rounds) / (rounds[-1] + ROUND_S - rounds[0]) < share * 1.3


def test_rounds_are_shed_only_under_load(rounds):
    """While the robots' queues are short, a round follows the last at once whatever the share; once a queue is
    more than a quarter full, rounds are held back to the share (and status says it sheds)."""
    load = {"fill": 0.0}
    b = Baker(_Store(), lambda *a: None, share=0.25, load=lambda: load["fill"]).start()
    _keep_busy(b, 0.8)
    light = len(rounds)
    assert b.held_s < 0.1 and not b.shedding
    load["fill"] = 0.5
    _keep_busy(b, 1.2)
    heavy = len(rounds) - light
    b.close()
    assert light >= 6 and heavy <= 4 and b.held_s > 0.5


def test_close_does_not_wait_for_the_share(rounds):
    b = Baker(_Store(), lambda *a: None, share=0.01).start()  # a round then 9.9 s of hold
    b.offer({(0, 0): OFFER})
    assert b.wait(5)
    b.offer({(1, 0): OFFER})  # held back ...
    time.sleep(0.05)
    assert len(rounds) == 1
    t = time.monotonic()
    b.close()  # ... but baked at once on close
    assert len(rounds) == 2 and time.monotonic() - t < 1


def test_share_is_checked():
    with pytest.raises(ValueError, match="bake share"):
        Baker(_Store(), lambda *a: None, share=0)
