"""Sums commute: frame order, and two stores merged, give the same colours."""

import pytest
from state_helpers import assert_same_colours, colours_of, frames_along, fuse_frames

from parkingtwin.errors import InputError
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.merge import merge_into


def test_frame_order_and_split_merge_give_the_same_colours(fresh_store):
    a, b, c, d = (fresh_store(n) for n in "abcd")
    frames = frames_along(a, 12)
    with TileCache(a) as cache:
        fuse_frames(cache, frames)
    with TileCache(b) as cache:
        fuse_frames(cache, frames[::-1])
    with TileCache(c) as cache:
        fuse_frames(cache, frames[0::2])
    with TileCache(d) as cache:
        fuse_frames(cache, frames[1::2])
    assert merge_into(c, d) > 0
    ref = colours_of(a)
    assert_same_colours(ref, colours_of(b))
    assert_same_colours(ref, colours_of(c))
    with pytest.raises(InputError, match="are in both stores"):
        merge_into(c, d)  # the same frames again would count twice
