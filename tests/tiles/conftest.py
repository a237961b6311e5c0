"""Fixtures of the store's tests: the sim's tiny sequence."""

import pytest


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """The tiny preset, seed 2, 16 frames (a sequence folder with its map and GT)."""
    from parkingtwin.sim import generate

    out = tmp_path_factory.mktemp("rec") / "ds"
    generate("tiny", out, seed=2, frames=16)
    return out
