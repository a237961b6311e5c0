"""Offline reconstruction on the sim's tiny sequence: fused, baked, evaluated; frame order does not matter."""

import json

import pytest
import torch

from parkingtwin.cli import main
from parkingtwin.fusion import resolve
from parkingtwin.tiles.store import TileStore


def test_reconstruct_eval_cli(tiny, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    assert main(["reconstruct", str(tiny), "--store", str(store), "--device", "cpu", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["frames"] == 16 and r["mask_iou"] > 0.5 and (tmp_path / "s.glb").exists()
    # the RSS less the tile states held: below the RSS in every quarter, by the cached states (a tiny tile: > 1 MB)
    rss, beside = r["peak_rss_mb_by_quarter"], r["peak_rss_mb_less_tile_states_by_quarter"]
    assert all(0 < b < q for b, q in zip(beside, rss, strict=True)) and rss[-1] - beside[-1] > 1
    assert main(["eval", str(tiny), "--store", str(store), "--json"]) == 0
    e = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in (
        "psnr",
        "ssim",
        "completeness",
        "mask_iou",
        "vehicle_residue",
        "vertices",
        "faces",
        "seconds",
        "peak_rss_mb",
        "psnr_glb",
        "psnr_glb_in_range",
        "ssim_glb",
    ):
        assert key in e
    assert e["completeness"] > 0.1 and e["psnr"] > 12
    assert 8 < e["psnr_glb"] < e["psnr"] and 0 < e["ssim_glb"] < 1  # the whole frame, no gain: lower
    assert TileStore.open(store).dirty_tiles() == []


def test_frame_order_does_not_change_the_twin(tiny, tmp_path):
    import warnings

    from parkingtwin.params import Params, RegistrationParams
    from parkingtwin.tiles.build import build_geometry
    from parkingtwin.tiles.reconstruct import FuseRun, reconstruct

    stores = []
    for name, order in (("fwd", range(16)), ("rev", range(15, -1, -1))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s, _, _ = build_geometry(tiny / "map.osm", tmp_path / f"{name}.zarr", Params())
        # at the poses given: a registration carries its correction from frame to frame, so it depends on the order
        reconstruct(tiny, TileStore.open(s.path, "r+"), Params(registration=RegistrationParams(enabled=False)),
                    FuseRun(frames=order))
        stores.append(TileStore.open(s.path))
    a, b = stores
    assert a.info()["versions"].keys() == b.info()["versions"].keys()
    ceiling = 0
    for t in a.tiles:
        if a.state_info(t):
            sa, sb = a.load_state(t), b.load_state(t)
            for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall), (sa.ceiling, sb.ceiling)):
                assert torch.allclose(resolve(x)[0], resolve(y)[0], atol=1e-5)
            ceiling += int(resolve(sa.ceiling)[1].sum())
    assert ceiling > 0  # the frames saw the ceiling


def test_bad_max_width_exits_2(tiny, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reconstruct", str(tiny), "--store", str(tmp_path / "s.zarr"), "--max-width", "-3"])
    assert exc.value.code == 2 and "--max-width" in capsys.readouterr().err


def test_cuda_refused_without_a_gpu(tiny, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert main(["reconstruct", str(tiny), "--store", str(tmp_path / "s.zarr"), "--device", "cuda"]) == 2
    assert "CUDA is not available" in capsys.readouterr().err


def test_paper_tables(tiny, tmp_path, capsys):
    out = tmp_path / "tables"
    assert main(["paper-tables", str(tiny), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(r) == {"A", "B", "C", "blind", "fusion"}
    # the depth-fusion baseline is far heavier than the map's prior
    assert r["fusion"]["vertices"] > 100 * r["C"]["vertices"]
    # the baseline ran in its own process (as Open3D's users run it) on every frame, and says where its time went
    full = json.loads((out / "results.json").read_text())
    timing = full["fusion"]["timing"]
    assert timing["frames"] == full["C"]["reconstruct"]["frames"] and timing["integrate_s"] > 0
    assert full["fusion"]["seconds_build"] >= timing["integrate_s"]
    for name in ("table1.md", "table2.md", "table3.md", "results.json"):
        assert (out / name).exists()
    assert "30.1" in (out / "table1.md").read_text() and "3,290,000" in (out / "table2.md").read_text()


def test_completeness_counts_the_right_surface_only(tiny):
    import numpy as np

    from parkingtwin.tiles.evaluate import MeshRenderer, evaluate

    def quad(z):
        v = np.array([[-200, -200, z], [300, -200, z], [300, 300, z], [-200, 300, z]], np.float32)
        return MeshRenderer(v, np.array([[0, 1, 2], [0, 2, 3]]), np.full((4, 3), 128.0))

    floor = evaluate(tiny, renderer=quad(0.0))
    raised = evaluate(tiny, renderer=quad(0.6))  # what a mesh that kept a car's bonnet would show
    assert floor["completeness"] > 0.2 and floor["completeness_below_ceiling"] > floor["completeness"]
    assert raised["shown"] > 0.2 and raised["completeness"] < 0.3 * floor["completeness"]


def test_binned_frames_give_the_same_twin(tiny, tmp_path):
    """Frames binned 2 x 2 before fusion (``[fusion] max_width_px``) paint the floor as the full frames do."""
    import dataclasses
    import warnings

    from parkingtwin.params import FusionParams, Params
    from parkingtwin.tiles.build import build_geometry
    from parkingtwin.tiles.reconstruct import reconstruct

    colours, results = [], []
    for name, width in (("full", 0), ("binned", 160)):  # the tiny sequence is 320 wide
        params = dataclasses.replace(Params(), fusion=FusionParams(max_width_px=width))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s, _, _ = build_geometry(tiny / "map.osm", tmp_path / f"{name}.zarr", params)
        results.append(reconstruct(tiny, TileStore.open(s.path, "r+"), params=params))
        store = TileStore.open(s.path)
        colours.append({t: resolve(store.load_state(t).floor) for t in store.tiles if store.state_info(t)})
    full, binned = colours
    assert full.keys() == binned.keys()
    both = diff = 0
    for t in full:
        (a, seen_a), (b, seen_b) = full[t], binned[t]
        common = seen_a & seen_b
        assert common.sum() >= 0.5 * seen_a.sum()  # the same floor, less densely sampled (4x fewer pixels)
        both += int(common.sum())
        diff += float((a[common] - b[common]).abs().sum())
    # mean colour difference on the floor seen by both, sRGB in [0, 1]: 0.019; a camera half a binned pixel off: 0.023
    assert diff / (3 * both) < 0.021
    assert results[1]["mask_iou"] > 0.5 and results[1]["pixels_per_frame"] < 0.3 * results[0]["pixels_per_frame"]


def test_the_residue_is_counted_by_place(tiny, tmp_path):
    """A tile whose every floor texel was seen, and whose texels inside the map's parking spaces took their weight
    from vehicle pixels: the residue is 1 in the spaces, 0 on the lanes, and 0 in the fallback tier (none of it)."""
    import types
    import warnings

    import numpy as np
    import shapely

    from parkingtwin.params import Params
    from parkingtwin.tiles.build import build_geometry
    from parkingtwin.tiles.reconstruct import _texel_residues, _tile_places

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store = build_geometry(tiny / "map.osm", tmp_path / "r.zarr", Params())[0]
    spaces = shapely.union_all([shapely.Polygon(sp["polygon"]) for sp in store.spaces()])
    key = next(k for k in store.tiles if _tile_places(store, k, None, spaces)[1].any())
    state = store.load_state(key)
    state.floor[0] = 1.0  # channel ``w``: every floor texel seen
    store.commit_state(state)
    inside = np.flatnonzero(_tile_places(store, key, None, spaces)[1])
    tally = types.SimpleNamespace(tiles={key}, vehicle_floor={key: [(inside, np.full(len(inside), 2.0))]},
                                  vehicle_floor_fallback={})
    r = _texel_residues(store, tally, None)
    assert r["vehicle_residue_spaces"] == 1.0 and r["vehicle_residue_lanes"] == 0.0
    assert r["vehicle_residue"] is None  # no footprints without a scene
    assert r["vehicle_residue_spaces_fallback"] is None  # the fallback tier shows nothing where the first is seen
