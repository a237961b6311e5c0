"""Incremental bakes: baking only around a change gives the whole bake's colours, on the tile and across borders."""

import gc
import io

import numpy as np
from PIL import Image
from state_helpers import frames_along, fuse_frames

from parkingtwin.fusion import C
from parkingtwin.geometry import Surface
from parkingtwin.seams import SeamParams, seam_radius
from parkingtwin.texels import TexelState
from parkingtwin.tiles.bake import bake_tile, neighbour_reach
from parkingtwin.tiles.build import bake_one
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.glb_bytes import part_images, part_states, split_glb
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.halo import HaloSources, wall_windows
from parkingtwin.tiles.incremental import LiveBakes
from parkingtwin.tiles.state import Changes
from parkingtwin.tiles.synthetic import synthetic_update


def _local_change(store, cache, tile, rect, seq, rng, walls=False):
    """Fuse a frame of synthetic observations of ``tile`` limited to floor texels ``rect`` (v0, v1, u0, u1)."""
    n = store.floor_n
    S, texel = store.grid.size_m, store.geometry.floor_texel_m
    v0, v1, u0, u1 = rect
    centre = np.array([tile[0] * S + (u0 + u1) / 2 * texel, tile[1] * S + (v0 + v1) / 2 * texel])
    got = synthetic_update(store, centre, rng, radius_m=30.0, per_tile=60_000)[tile]
    (fi, fs), (wi, ws), (ci, cs) = (got[s] for s in (Surface.FLOOR, Surface.WALL, Surface.CEILING))
    v, u = fi // n, fi % n
    keep = (v >= v0) & (v < v1) & (u >= u0) & (u < u1)
    assert int(keep.sum()) > 50
    if walls:  # and a span of the walls and the ceiling in the middle of their samples
        w = (wi >= wi.max() // 3) & (wi < wi.max() // 2)
        c = (ci >= ci.max() // 3) & (ci < ci.max() // 2) if len(ci) else ci > 0
        cache.fuse(tile, "r9", seq, {Surface.FLOOR: (fi[keep], fs[keep]), Surface.WALL: (wi[w], ws[w]),
                                     Surface.CEILING: (ci[c], cs[c])})
    else:
        cache.fuse(tile, "r9", seq, {Surface.FLOOR: (fi[keep], fs[keep])})


def _band(cache, n):
    return lambda nb, ys, xs: cache.get(nb).floor.reshape(C, n, n)[:, ys, xs]


def _ceiling_band(cache, store):
    nc = store.ceiling_n
    return lambda nb, ys, xs: cache.get(nb).ceiling.reshape(C, nc, nc)[:, ys, xs]


def _wall_band(cache):
    return lambda nb, span: cache.get(nb).wall[:, span]


def _floor_halo(cache, n) -> HaloSources:
    return HaloSources({Surface.FLOOR: _band(cache, n)})


def _halo(cache, store, n) -> HaloSources:
    """Every surface's neighbours read from the cache (as the live bake reads the fuse thread's states)."""
    return HaloSources({Surface.FLOOR: _band(cache, n), Surface.CEILING: _ceiling_band(cache, store),
                        Surface.WALL: _wall_band(cache)})


def test_a_bake_around_the_change_equals_the_whole_bake(fresh_store):
    store = fresh_store()
    n, rng = store.floor_n, np.random.default_rng(3)
    r = seam_radius(SeamParams(), store.geometry.floor_texel_m)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 8))
        tile = max(cache.tiles, key=lambda t: cache.tiles[t].frames)
        state = cache.tiles[tile]
        state.take_changed()
        before = bake_tile(store, tile, state, _floor_halo(cache, n))
        # one change in the middle of the tile, one across its lower-left corner
        for k, rect in enumerate([(n // 2, n // 2 + 40, n // 3, n // 3 + 60), (0, 30, 0, 25)]):
            _local_change(store, cache, tile, rect, 100 + k, rng, walls=k == 0)
        changed = state.take_changed()
        f, w = changed.floor, changed.wall
        assert f[1] - f[0] < n and f[3] - f[2] < n  # less than the whole tile
        assert w[1] - w[0] < state.wall.shape[1]
        ww = wall_windows(store.samples(tile), w, 0)
        assert sum(c1 - c0 for _, c0, c1 in ww) < sum(store.samples(tile).wall_columns)  # some of the columns
        inc = bake_tile(store, tile, state, _floor_halo(cache, n), previous=before, changed=changed)
        whole = bake_tile(store, tile, state, _floor_halo(cache, n))
        F, W, CEIL = Surface.FLOOR, Surface.WALL, Surface.CEILING
        assert not np.array_equal(whole.textures[F].image, before.textures[F].image)  # the change shows
        assert not np.array_equal(whole.wall_rgb, before.wall_rgb)
        assert np.abs(inc.textures[F].image.astype(int) - whole.textures[F].image.astype(int)).max() <= 1
        assert np.array_equal(inc.textures[F].observed, whole.textures[F].observed)
        assert inc.observed(F) == whole.observed(F)
        assert np.array_equal(inc.textures[W].image, whole.textures[W].image)
        assert np.array_equal(inc.wall_state, whole.wall_state) and inc.observed(W) == whole.observed(W)
        if CEIL in whole.textures:  # the ceiling too is baked around its change alone
            nc = store.ceiling_n
            assert changed.ceiling is not None and changed.ceiling != (0, nc, 0, nc)
            assert not np.array_equal(whole.textures[CEIL].image, before.textures[CEIL].image)
            assert np.array_equal(inc.textures[CEIL].image, whole.textures[CEIL].image)
            assert np.array_equal(inc.textures[CEIL].state, whole.textures[CEIL].state)
        # nothing changed: the last textures as they were
        same = bake_tile(store, tile, state, _floor_halo(cache, n), previous=whole, changed=Changes())
        assert all(np.array_equal(same.textures[s].image, whole.textures[s].image) for s in whole.textures)
        # a neighbour's bake changes within r of the shared border, and baked there alone it equals its whole bake
        reach = neighbour_reach(tile, (0, 30, 0, 25), n, r)
        assert reach and all(0 <= a < b <= n and 0 <= c < d <= n for a, b, c, d in reach.values())
        for nb, rect in reach.items():
            if nb not in store.tiles or not cache.get(nb).frames:
                continue
            nstate = cache.get(nb)
            old = bake_tile(store, nb, nstate, _floor_halo(cache, n))  # (the band now holds the change)
            v0, v1, u0, u1 = (max(rect[0] - r, 0), min(rect[1] + r, n), max(rect[2] - r, 0), min(rect[3] + r, n))
            region = (slice(n - v1, n - v0), slice(u0, u1))
            # its fused colours around the change are not read back, only replaced (those elsewhere are the
            # inference's known texels)
            old.textures[Surface.FLOOR].image[region][old.textures[Surface.FLOOR].observed[::-1][region]] = 0
            part = bake_tile(store, nb, nstate, _floor_halo(cache, n), previous=old, changed=Changes(floor=rect))
            full = bake_tile(store, nb, nstate, _floor_halo(cache, n))
            got, want = (b.textures[Surface.FLOOR].image[region].astype(int) for b in (part, full))
            assert np.abs(got - want).max() <= 1


def test_live_bakes_keep_the_last_bake_and_read_the_live_states(fresh_store):
    store = fresh_store()
    n, rng = store.floor_n, np.random.default_rng(4)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        live = LiveBakes(store, texture="png", keep=2, live=cache.tiles.get)
        tiles = sorted(t for t in cache.tiles if cache.tiles[t].frames)
        for t in tiles:
            live.bake(cache.offer(t))
        assert live.whole == len(tiles) and live.incremental == 0 and len(live.previous) == min(2, len(tiles))
        t = tiles[-1]  # kept: baked again around its change only, under a new label
        v = cache.tiles[t].version
        _local_change(store, cache, t, (n // 2, n // 2 + 60, n // 2, n // 2 + 60), 200, rng)
        offer = cache.offer(t)
        assert offer.version == v + 1 and offer.changed.floor is not None and cache.tiles[t].changed == Changes()
        assert offer.state is cache.tiles[t]  # the state itself, not a copy
        bake = live.bake(offer)
        assert live.incremental == 1 and bake.glb[:4] == b"glTF"
        # a texture-only update: the floor's image alone, patching the last version; its GLB is a whole bake's
        key = tile_key(t)
        assert bake.base == v and set(bake.textures) == {f"{key}_floor", f"{key}_floor.state"}
        _, _, whole = bake_one(store, t, cache.tiles[t], _halo(cache, store, n))
        got, want = split_glb(bake.glb), split_glb(whole)
        assert got[0]["scenes"][0]["extras"]["parkingtwin"] == {"tile": key, "version": v + 1,
                                                                "frames": cache.tiles[t].frames}
        assert [m["name"] for m in got[0]["meshes"]] == [m["name"] for m in want[0]["meshes"]]
        for part, image in part_images(whole).items():  # the same images, the floor's within 1 of 255
            a, b = (np.asarray(Image.open(io.BytesIO(x))).astype(int) for x in (part_images(bake.glb)[part], image))
            assert np.abs(a - b).max() <= 1, part
        got_states, want_states = part_states(bake.glb), part_states(whole)  # the texel states travel with them
        assert set(got_states) == set(want_states) == set(part_images(whole))
        assert all(np.array_equal(got_states[p], want_states[p]) for p in want_states)
        assert cache.offer(t).version == v + 1  # nothing changed since: the same label
        # the halo of a neighbour comes from its state in memory, not the (never written) store
        ys, xs = slice(0, 3), slice(0, n)
        assert np.array_equal(live._band(t, ys, xs).numpy(), cache.tiles[t].floor.reshape(C, n, n)[:, ys, xs].numpy())
        assert store.state_info(t).get("frames", 0) == 0


def _same_images(a: bytes, b: bytes) -> None:
    """Two GLBs show the same images (within 1 of 255, the floor's seams) and the same texel states."""
    ia, ib = part_images(a), part_images(b)
    assert set(ia) == set(ib)
    for part in ib:
        x, y = (np.asarray(Image.open(io.BytesIO(v))).astype(int) for v in (ia[part], ib[part]))
        assert np.abs(x - y).max() <= 1, part
    sa, sb = part_states(a), part_states(b)
    assert set(sa) == set(sb) and all(np.array_equal(sa[p], sb[p]) for p in sb)


def test_the_inference_left_for_later_gives_the_bake_that_infers_at_once(fresh_store):
    """The live bake publishes what the frames saw and infers the rest later, under a new label: the result is the
    whole bake's; meanwhile a changed tile keeps the last inferred colours (no flicker to the prior)."""
    store = fresh_store()
    n, rng = store.floor_n, np.random.default_rng(5)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        live = LiveBakes(store, texture="png", live=cache.tiles.get)
        t = max(cache.tiles, key=lambda k: cache.tiles[k].frames)
        raw = live.bake(cache.offer(t), infer=False)
        v = cache.tiles[t].version
        states = part_states(raw.glb)
        assert all(not (s == TexelState.INFERRED).any() for s in states.values())  # nothing inferred yet
        assert any((s == TexelState.PRIOR).any() for s in states.values())
        version, frames, later = live.infer(t, cache.relabel)
        assert version == v + 1 and frames == cache.tiles[t].frames and later.base == v  # a texture-only update
        assert cache.tiles[t].version == v + 1 and cache.tiles[t].unsaved  # committed again under that label
        assert live.infer(t, cache.relabel) is None  # nothing left to infer
        _, _, whole = bake_one(store, t, cache.tiles[t], _halo(cache, store, n))
        _same_images(later.glb, whole)
        inferred = part_states(later.glb)
        # a change: baked at once without inference, the unseen texels keep their inferred colour and state
        _local_change(store, cache, t, (n // 2, n // 2 + 60, n // 3, n // 3 + 60), 300, rng, walls=True)
        raw = live.bake(cache.offer(t), infer=False)
        for part, s in part_states(raw.glb).items():
            was = inferred[part] == TexelState.INFERRED
            assert not (was & (s == TexelState.PRIOR)).any(), part
        # fused again before the inference: it waits for that content's bake
        _local_change(store, cache, t, (n // 4, n // 4 + 40, n // 4, n // 4 + 40), 301, rng)
        assert live.infer(t, cache.relabel) is None and live.uninferred[t]
        raw = live.bake(cache.offer(t), infer=False)
        version, _, later = live.infer(t, cache.relabel)
        _, _, whole = bake_one(store, t, cache.tiles[t], _halo(cache, store, n))
        _same_images(later.glb, whole)
        assert live.inferred == 2


def test_a_wall_change_only_the_neighbours_inference_reads_is_inferred_again_to_the_whole_bake(fresh_store):
    """A change of the wall a border cut, beyond the seams' reach of the border but within the wall inference's,
    re-bakes nothing in the neighbour: it is left for the neighbour's next inference, which gives the whole bake."""
    from parkingtwin.geometry import Surface
    from parkingtwin.tiles.halo import wall_links, wall_reach

    store = fresh_store()
    rng = np.random.default_rng(8)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        live = LiveBakes(store, texture="png", live=cache.tiles.get)
        fused = {t for t in cache.tiles if cache.tiles[t].frames}
        links = [(t, link) for t in sorted(fused) for link in wall_links(store, t)
                 if link.at_end and link.neighbour in fused
                 and store.samples(link.neighbour).wall_columns[link.theirs] > live.r_wall_infer]
        assert links
        t, link = links[0]
        nb, theirs = link.neighbour, store.samples(link.neighbour)
        live.bake(cache.offer(t))
        before = live.previous[t][0].wall_rgb.copy()
        # observations of their wall between the seams' reach and the inference's, from its start at my end
        rows, start = theirs.wall_rows, int((np.cumsum(theirs.wall_columns) - theirs.wall_columns)[link.theirs])
        span = ((start + live.r_wall + 2) * rows, (start + live.r_wall_infer - 2) * rows)
        xy = np.mean(theirs.walls[link.theirs], axis=0)
        wi, ws = synthetic_update(store, xy, rng, radius_m=30.0, per_tile=200_000)[nb][Surface.WALL]
        keep = (wi >= span[0]) & (wi < span[1])
        assert int(keep.sum()) > 100
        cache.fuse(nb, "r9", 400, {Surface.WALL: (wi[keep], ws[keep])})
        assert t not in wall_reach(store, nb, span, live.r_wall) and t in wall_reach(store, nb, span,
                                                                                    live.r_wall_infer)
        assert live.reinfer(t, {Surface.WALL})
        version, _, later = live.infer(t, cache.relabel)
        _, _, whole = bake_one(store, t, cache.tiles[t], _halo(cache, store, store.floor_n))
        _same_images(later.glb, whole)
        assert not np.array_equal(live.previous[t][0].wall_rgb, before)  # what it read did change its walls
        assert not live.reinfer((99, 99), {Surface.WALL})  # no bake of it kept


def test_an_offer_waiting_for_its_bake_does_not_keep_an_evicted_state_in_memory(fresh_store):
    store = fresh_store()
    n, rng = store.floor_n, np.random.default_rng(5)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        t = max(cache.tiles, key=lambda k: cache.tiles[k].frames)
    with TileCache(store, budget_mb=1e-6) as cache:  # one tile at a time
        _local_change(store, cache, t, (n // 2, n // 2 + 60, n // 2, n // 2 + 60), 200, rng)  # in memory only
        offer = cache.offer(t)
        early = LiveBakes(store, texture="png", live=cache.tiles.get).bake(offer)  # from the state in memory
        cache.get(next(k for k in sorted(store.tiles) if k != t))  # evicts t (committed: no committer here)
        gc.collect()
        assert t not in cache.tiles and offer.state is None  # nothing of the offer held it
        late = LiveBakes(store, texture="png", live=cache.tiles.get, load=cache.newest).bake(offer)
        assert split_glb(late.glb)[0]["scenes"] == split_glb(early.glb)[0]["scenes"]  # the offer's label
        for part, image in part_images(early.glb).items():  # the same colours, read back from the store
            assert part_images(late.glb)[part] == image, part
        # a tile not cached when offered is offered by its committed label, in full, and baked from the store
        again = cache.offer(t)
        assert (again.version, again.frames, again.changed, again.state) == (offer.version, offer.frames, None, None)
