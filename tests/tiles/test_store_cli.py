"""The store commands: store info, store merge, bake."""


from state_helpers import frames_along, fuse_frames

from parkingtwin.tiles.cache import TileCache


def test_cli_info_merge_bake(fresh_store, capsys):
    import json

    from parkingtwin.cli import main

    a, b = fresh_store("a"), fresh_store("b")
    frames = frames_along(a, 6)
    with TileCache(a) as cache:
        fuse_frames(cache, frames[:3])
    with TileCache(b) as cache:
        fuse_frames(cache, frames[3:])
    assert main(["store", "merge", a.path, b.path, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tiles_merged"] > 0
    assert main(["store", "info", a.path, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames_fused"] == sum(len(u) for _, _, u in frames)
    assert main(["bake", a.path, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tiles_baked"] == info["tiles_fused"]
    assert main(["store", "info", a.path]) == 0
    assert "tiles fused" in capsys.readouterr().out
    other = fresh_store("c")
    other.root.attrs["map"] = {**other.attrs["map"], "sha256": "0" * 64}
    assert main(["store", "merge", a.path, other.path]) == 2
    assert "not a store of the same lot" in capsys.readouterr().err
