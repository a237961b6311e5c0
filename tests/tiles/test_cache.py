"""The tile cache: its memory budget, evictions, and checkpoints in the committer thread."""


from state_helpers import assert_same_colours, colours_of, frames_along, fuse_frames

from parkingtwin.tiles.cache import TileCache


def test_cache_stays_within_budget_and_flushes_on_eviction(fresh_store):
    store = fresh_store()
    one_tile = store.load_state(store.tiles[0]).nbytes
    frames = frames_along(store, 10)
    cache = TileCache(store, budget_mb=1.5 * one_tile / 2**20)
    peak = 0
    for robot, seq, update in frames:
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, obs)
            peak = max(peak, cache.nbytes)
    assert cache.stats.evictions > 0 and cache.stats.flushes > 0
    assert peak <= 2 * one_tile
    cache.close()
    ref = fresh_store("ref")
    with TileCache(ref) as big:
        fuse_frames(big, frames)
    assert_same_colours(colours_of(ref), colours_of(store))


def test_a_frames_tiles_stay_through_evictions(fresh_store):
    """A frame that fuses into more tiles than the budget holds keeps them all: the next frame over the same tiles
    loads none of them again (plain LRU would miss on every tile of every frame). A miss outside the hold brings the
    cache back to the budget, and the colours are those of a cache that never evicts."""
    store = fresh_store()
    one_tile = store.load_state(store.tiles[0]).nbytes
    *scan, other = sorted({t for _, _, update in frames_along(store, 6) for t in update})
    assert len(scan) >= 2
    frames = [(r, s, {t: o for t, o in u.items() if t in scan}) for r, s, u in frames_along(store, 6)]
    cache = TileCache(store, budget_mb=0.5 * one_tile / 2**20)  # less than one tile
    for robot, seq, update in frames:
        with cache.holding(scan):  # every frame over the same tiles: a cyclic scan
            for tile, obs in update.items():
                cache.fuse(tile, robot, seq, obs)
    assert cache.stats.misses == len(scan) and cache.stats.evictions == 0
    assert set(cache.tiles) == set(scan) and cache.nbytes > cache.budget
    cache.fuse(other, "late", 0)
    assert list(cache.tiles) == [other] and cache.stats.evictions == len(scan)
    cache.close()
    ref = fresh_store("ref")
    with TileCache(ref) as big:
        fuse_frames(big, frames)
    assert_same_colours(colours_of(ref), colours_of(store))


def test_checkpoints_in_a_committer_thread_match_inline_ones(fresh_store):
    """Evictions and flushes handed to a Committer: same colours, versions in order, every frame once."""
    from parkingtwin.tiles.committer import Committer

    store = fresh_store()
    one_tile = store.load_state(store.tiles[0]).nbytes
    frames = frames_along(store, 10)
    committed = []
    committer = Committer(store, on_commit=lambda t, v, _state: committed.append((t, v)), max_pending=2)
    cache = TileCache(store, budget_mb=1.5 * one_tile / 2**20, committer=committer)
    for k, (robot, seq, update) in enumerate(frames):
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, obs)
        if k % 3 == 2:
            cache.flush()
    cache.close()
    committer.close()
    assert cache.stats.evictions > 0
    for t in {t for t, _ in committed}:  # each tile's versions were written 1, 2, 3, ... in order
        assert [v for u, v in committed if u == t] == list(range(1, store.state_info(t)["version"] + 1))
    ref = fresh_store("ref")
    with TileCache(ref) as big:
        fuse_frames(big, frames)
    assert_same_colours(colours_of(ref), colours_of(store))
    for t in store.tiles:
        assert store.state_info(t).get("frames", 0) == ref.state_info(t).get("frames", 0)
