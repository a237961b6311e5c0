"""Bake: colours, versions and dirty tracking."""

import numpy as np
import torch
from state_helpers import frames_along, fuse_frames

from parkingtwin.fusion import ColourMode, resolve
from parkingtwin.geometry import Surface
from parkingtwin.tiles.bake import BakeOptions, bake_tile
from parkingtwin.tiles.build import bake_store, export_store
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.halo import HaloSources


def test_bake_colours_versions_and_dirty_tracking(fresh_store, tmp_path):
    import trimesh

    store = fresh_store()
    frames = frames_along(store, 6)
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
    dirty = store.dirty_tiles()
    assert dirty and {tile_key(t) for t in dirty} == set(store.info()["versions"])
    t = dirty[0]
    state = store.load_state(t)
    baked = bake_tile(store, t, state, options=BakeOptions(seams=None))
    rgb, obs = resolve(state.floor)
    img = baked.textures[Surface.FLOOR].image[::-1].reshape(-1, 3)  # back to row v along +y
    expect = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
    assert np.array_equal(img[obs.numpy()], expect[obs.numpy()])
    assert baked.observed(Surface.FLOOR) == int(obs.sum())
    bake_store(store)
    assert store.dirty_tiles() == []
    version, glb = store.read_baked(t)
    assert version == state.version
    path = tmp_path / "t.glb"
    path.write_bytes(glb)
    scene = trimesh.load(path, force="scene")
    assert len(scene.geometry) >= 2
    # the whole floor exports with the fused colours
    info = export_store(store, tmp_path / "floor.glb")
    assert info["bytes"] > 0


def test_the_glb_carries_each_texels_state(fresh_store):
    import pytest

    from parkingtwin.texels import TexelState
    from parkingtwin.tiles.bake import texel_states
    from parkingtwin.tiles.build import bake_one
    from parkingtwin.tiles.export import encode_texture, part_name
    from parkingtwin.tiles.glb_bytes import encode_state, part_states, replace_part_images, state_part

    store = fresh_store()
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        t = max(cache.tiles, key=lambda k: cache.tiles[k].frames)
        baked, _, glb = bake_one(store, t, cache.tiles[t])
    states, want = part_states(glb), texel_states(baked)
    key = tile_key(t)
    assert set(states) >= {part_name(key, "floor"), part_name(key, "walls")}
    for part, surface in (("floor", Surface.FLOOR), ("walls", Surface.WALL), ("ceiling", Surface.CEILING)):
        name = part_name(key, part)
        assert (name in states) == (surface in want)
        if name in states:
            assert np.array_equal(states[name], want[surface])
    floor = states[part_name(key, "floor")]
    image = baked.textures[Surface.FLOOR].image
    assert floor.shape == image.shape[:2]
    # the floor the synthetic frames saw, and the rest inferred from it: no texel left at the bare drawing
    assert np.array_equal(floor == TexelState.OBSERVED, baked.textures[Surface.FLOOR].observed[::-1])
    assert (floor == TexelState.INFERRED).any() and not (floor == TexelState.PRIOR).any()
    unseen = floor == TexelState.INFERRED
    assert np.abs(image[unseen].astype(int) - baked.drawing.inner[unseen]).mean() > 1  # not the drawing
    # a texture update carries the states with the images; what is not a state image is refused
    name = part_name(key, "floor")
    flipped = np.where(floor == TexelState.OBSERVED, TexelState.INFERRED, floor).astype(np.uint8)
    out = replace_part_images(glb, {name: encode_texture(image), state_part(name): encode_state(flipped)})
    assert np.array_equal(part_states(out)[name], flipped)
    with pytest.raises(ValueError, match="texel-state"):
        replace_part_images(glb, {name: encode_texture(image), state_part(name): encode_texture(image)})


def test_without_inference_the_unseen_floor_is_the_maps_drawing(fresh_store):
    from parkingtwin.texels import TexelState

    store = fresh_store()
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        t = max(cache.tiles, key=lambda k: cache.tiles[k].frames)
        plain = bake_tile(store, t, cache.tiles[t], options=BakeOptions(infer=False))
        inferred = bake_tile(store, t, cache.tiles[t])
    floor, prior = plain.textures[Surface.FLOOR], plain.drawing.inner
    unseen = floor.state[::-1] == TexelState.PRIOR
    assert unseen.any() and not (floor.state == TexelState.INFERRED).any()
    assert np.array_equal(floor.image[unseen], prior[unseen])
    seen = ~unseen
    both = inferred.textures[Surface.FLOOR]
    assert np.array_equal(floor.image[seen], both.image[seen])  # the seen texels are the same either way
    assert (both.state[::-1][unseen] == TexelState.INFERRED).all()
    # inferred later from the plain bake, each texel by the kind of its own drawing: as the texture's own inference
    from parkingtwin.geometry.paint import PALETTE
    from parkingtwin.inpaint import infer_unseen, prior_kinds
    from parkingtwin.tiles.bake import infer_parts

    later = infer_parts(store, plain, {Surface.FLOOR})
    want, _ = infer_unseen(floor.image, floor.state[::-1], prior, "cpu", prior_kinds(prior, PALETTE))
    assert np.abs(later.textures[Surface.FLOOR].image.astype(int) - want.astype(int)).max() <= 1


def _cache_bands(store, cache):
    """The readers of the floor, ceiling and wall sums of the cache's (fused, not committed) tiles."""
    from parkingtwin.fusion import C

    n, nc = store.floor_n, store.ceiling_n
    return (lambda t, ys, xs: cache.get(t).floor.reshape(C, n, n)[:, ys, xs],
            lambda t, ys, xs: cache.get(t).ceiling.reshape(C, nc, nc)[:, ys, xs],
            lambda t, span: cache.get(t).wall[:, span])


def test_the_inference_reads_across_tile_borders(fresh_store):
    """Unseen floor (and ceiling) on both sides of a border is inferred from the seen texels on both sides: the
    colours meet at the border more closely than when each tile infers from its own alone, and the seen texels stay
    as fused."""
    from parkingtwin.texels import TexelState
    from parkingtwin.tiles.bake import infer_parts

    store = fresh_store()
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        band, ceilings, _ = _cache_bands(store, cache)
        fused = sorted(t for t in cache.tiles if cache.tiles[t].frames)
        pairs = [(t, (t[0] + 1, t[1])) for t in fused if (t[0] + 1, t[1]) in fused]
        assert pairs
        gaps = {(part, kind): [] for part in (Surface.FLOOR, Surface.CEILING) for kind in ("across", "within")}
        for left, right in pairs:
            halo = HaloSources({Surface.FLOOR: band, Surface.CEILING: ceilings})
            plain = [bake_tile(store, t, cache.tiles[t], halo, BakeOptions(infer=False)) for t in (left, right)]
            across = [bake_tile(store, t, cache.tiles[t], halo) for t in (left, right)]
            within = [infer_parts(store, p, {Surface.FLOOR, Surface.CEILING}) for p in plain]
            for p, a in zip(plain, across, strict=True):
                seen = p.textures[Surface.FLOOR].state[::-1] != TexelState.PRIOR
                assert np.array_equal(a.textures[Surface.FLOOR].image[seen], p.textures[Surface.FLOOR].image[seen])
            for part in (Surface.FLOOR, Surface.CEILING):
                # the border: the left tile's last column of texels against the right one's first (rows alike)
                st = [b.textures[part].state[::-1] for b in across]
                unseen = (st[0][:, -1] == TexelState.INFERRED) | (st[1][:, 0] == TexelState.INFERRED)
                for kind, (a, b) in (("across", across), ("within", within)):
                    x, y = a.textures[part].image, b.textures[part].image
                    gaps[part, kind] += list(np.abs(x[:, -1].astype(int) - y[:, 0].astype(int))[unseen].ravel())
    mean = {k: round(float(np.mean(v)), 2) for k, v in gaps.items()}
    for part in (Surface.FLOOR, Surface.CEILING):
        assert len(gaps[part, "across"]) > 30, mean
        assert mean[part, "across"] < 0.8 * mean[part, "within"], mean


def test_walls_that_run_on_into_the_next_tile_are_smoothed_across_the_border(fresh_store):
    """A wall the tile border cuts is two strips; where it runs on, each strip's seam smoothing reads the columns of
    the other next to its end (and nothing farther than the filter's reach changes), and a change near such an end
    reaches the neighbour (one far from it does not)."""
    from parkingtwin.fusion import resolve_tiers
    from parkingtwin.seams import SeamParams, seam_radius
    from parkingtwin.tiles.bake import BakeOptions, _bytes, _walls_smoothed, bordered_walls
    from parkingtwin.tiles.halo import Halo, Reach, read_halo, read_statics, wall_links, wall_reach

    store = fresh_store()
    r = seam_radius(SeamParams(), store.geometry.wall_texel_m)
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        _, _, walls = _cache_bands(store, cache)
        fused = {t for t in cache.tiles if cache.tiles[t].frames}
        tiles = sorted({t for t in fused for link in wall_links(store, t) if link.neighbour in fused})
        assert tiles
        placed = 0
        for t in tiles:
            samples, state = store.samples(t), cache.tiles[t]
            rgb, st = resolve_tiers(state.wall, "C")
            rgb, st = _bytes(rgb), st.cpu().numpy()
            dev = state.wall.device
            statics = read_statics(store, t)
            halo = read_halo(store, statics, HaloSources({Surface.WALL: walls}), Reach(wall_columns=r), dev)
            across = _walls_smoothed(statics, halo, rgb, st, BakeOptions(), dev)
            alone = _walls_smoothed(statics, Halo(), rgb, st, BakeOptions(), dev)
            rows, cols = samples.wall_rows, np.asarray(samples.wall_columns)
            seg = np.repeat(np.arange(len(cols)), cols * rows)
            u = (np.arange(len(seg)) - np.repeat((np.cumsum(cols) - cols) * rows, cols * rows)) // rows
            near = np.zeros(len(seg), bool)
            for link in wall_links(store, t):
                if link.neighbour in fused:
                    end = (u >= cols[seg] - r) if link.at_end else (u < r)
                    near |= (seg == link.segment) & end
                    span = (int((np.cumsum(cols) - cols)[link.segment] + (cols[link.segment] - 1 if link.at_end
                                                                            else 0)) * rows,)
                    assert link.neighbour in wall_reach(store, t, (span[0], span[0] + rows), r)
            differs = np.any(across != alone, axis=1)
            assert not differs[~near].any()  # only within the filter's reach of a linked end
            # what the smoothing reads past a strip's end: the first columns of the strip it runs on into
            wide, wrgb, wst, own = bordered_walls(samples, rgb, st, halo.walls, ColourMode.C, r)
            for link in wall_links(store, t):
                if link.at_end and link.neighbour in fused:
                    theirs = store.samples(link.neighbour)
                    s0 = int((np.cumsum(theirs.wall_columns) - theirs.wall_columns)[link.theirs]) * rows
                    c, o = resolve_tiers(cache.tiles[link.neighbour].wall[:, s0:s0 + rows], "C")
                    first = int((np.cumsum(cols) - cols)[link.segment]) * rows  # the segment's first sample
                    at = int(own[first]) + int(cols[link.segment]) * rows
                    assert np.array_equal(wrgb[at:at + rows], _bytes(c))
                    assert np.array_equal(wst[at:at + rows], o.cpu().numpy())
                    placed += 1
            assert np.array_equal(wrgb[own], rgb)
        assert placed > 0
        # a change in the middle of a long strip reaches no neighbour
        t = tiles[0]
        samples = store.samples(t)
        k = int(np.argmax(samples.wall_columns))
        mid = int((np.cumsum(samples.wall_columns) - samples.wall_columns)[k] + samples.wall_columns[k] // 2)
        if samples.wall_columns[k] > 4 * r:
            assert not wall_reach(store, t, (mid * samples.wall_rows, (mid + 1) * samples.wall_rows), r)


def test_unseen_walls_are_inferred_across_the_border_into_the_wall_they_run_on_into(fresh_store):
    """A wall the border cuts: its unseen texels at the border are inferred from the seen ones of the continuing
    wall too, so the two tiles' colours meet there more closely than when each infers from its own walls alone; the
    seen texels stay as fused."""
    from parkingtwin.texels import TexelState
    from parkingtwin.tiles.bake import infer_parts
    from parkingtwin.tiles.halo import wall_links

    store = fresh_store()
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        band, ceilings, walls = _cache_bands(store, cache)
        fused = {t for t in cache.tiles if cache.tiles[t].frames}
        links = [(t, link) for t in sorted(fused) for link in wall_links(store, t)
                 if link.at_end and link.neighbour in fused]
        assert links
        bakes, alone = {}, {}
        for t in {t for t, _ in links} | {link.neighbour for _, link in links}:
            halo = HaloSources({Surface.FLOOR: band, Surface.CEILING: ceilings, Surface.WALL: walls})
            bakes[t] = bake_tile(store, t, cache.tiles[t], halo)
            plain = bake_tile(store, t, cache.tiles[t], halo, BakeOptions(infer=False))
            alone[t] = infer_parts(store, plain, {Surface.WALL})
            seen = plain.wall_state != TexelState.PRIOR
            assert np.array_equal(bakes[t].wall_rgb[seen], plain.wall_rgb[seen])
        gaps = {"across": [], "within": []}
        for t, link in links:
            mine, theirs = store.samples(t), store.samples(link.neighbour)
            rows = mine.wall_rows
            end = int((np.cumsum(mine.wall_columns))[link.segment]) * rows  # my last column: [end - rows, end)
            start = int((np.cumsum(theirs.wall_columns) - theirs.wall_columns)[link.theirs]) * rows
            for kind, got in (("across", bakes), ("within", alone)):
                a = got[t].wall_rgb[end - rows:end].astype(int)
                b = got[link.neighbour].wall_rgb[start:start + rows].astype(int)
                unseen = got[t].wall_state[end - rows:end] == TexelState.INFERRED
                gaps[kind] += list(np.abs(a - b)[unseen].ravel())
    mean = {k: round(float(np.mean(v)), 2) for k, v in gaps.items()}
    assert len(gaps["across"]) > 30, mean
    assert mean["across"] < 0.5 * mean["within"], mean
