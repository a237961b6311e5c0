"""Parking-space occupancy: the tracker's rules on hand-made frames, and the whole path on the sim's tiny sequence."""

import json

import numpy as np
import pytest

from parkingtwin.camera import Intrinsics
from parkingtwin.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyTracker
from parkingtwin.params import OccupancyParams

SPACE = {"id": "w1", "polygon": [[0.0, 0.0], [2.5, 0.0], [2.5, 5.0], [0.0, 5.0]]}
K = Intrinsics(100.0, 100.0, 79.5, 79.5, 160, 160)


def down(x: float, y: float, h: float = 3.0) -> np.ndarray:
    """A camera h metres above (x, y) looking straight down (image x along world x, image y along world -y)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, h)
    return T


def frame(car: bool, T: np.ndarray, h_car: float = 1.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth, model depth, mask): the floor at z = 0, and a car-sized box over the space's middle when ``car``."""
    v, u = np.mgrid[0:K.height, 0:K.width]
    d = np.stack([(u - K.cx) / K.fx, -(v - K.cy) / K.fy, -np.ones(u.shape)], -1)  # world ray per unit z-depth
    o = T[:3, 3]
    model = np.full((K.height, K.width), o[2], np.float32)
    if not car:
        return model.copy(), model, np.zeros(model.shape, bool)
    lo, hi = np.array([0.4, 0.3, 0.0]), np.array([2.1, 4.7, h_car])  # slab test: entry depth of each ray
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    enter, leave = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    hit = (enter <= leave) & (leave > 0)
    depth = np.where(hit, enter, model).astype(np.float32)
    return depth, model, hit


def test_states_change_only_after_confirmation_and_unseen_stays_unknown():
    tr = OccupancyTracker([SPACE], OccupancyParams(confirm_frames=3))
    T = down(1.25, 2.5)
    seen_nowhere = down(200.0, 200.0)
    tr.observe(K, seen_nowhere, *frame(True, seen_nowhere), 1, "r#0")
    assert tr.spaces["w1"].state == UNKNOWN and tr.spaces["w1"].last_observed_ns is None
    for k in range(2):
        tr.observe(K, T, *frame(True, T), 10 + k, f"r#{k + 1}")
    assert tr.spaces["w1"].state == UNKNOWN  # two observations do not make a state
    ch = tr.observe(K, T, *frame(True, T), 12, "r#3")
    assert ch == [{"space": "w1", "from": UNKNOWN, "to": OCCUPIED, "stamp_ns": 12, "ref": "r#3"}]
    s = tr.spaces["w1"]
    assert s.state == OCCUPIED and s.last_change_ns == 12 and s.confidence > 0.5 and s.taken_share > 0.9
    for k in range(2):
        tr.observe(K, T, *frame(False, T), 20 + k, "r#x")
    assert tr.spaces["w1"].state == OCCUPIED
    tr.observe(K, T, *frame(False, T), 22, "r#y")
    assert tr.spaces["w1"].state == FREE and tr.spaces["w1"].last_change_ns == 22
    assert tr.spaces["w1"].last_observed_ns == 22 and tr.spaces["w1"].observations == 6


def test_a_space_hidden_behind_something_else_stays_unseen():
    """The probes hidden behind what is neither a vehicle nor standing in the space (a duct at 2.7 m): no state."""
    tr = OccupancyTracker([SPACE], OccupancyParams(confirm_frames=1))
    T = down(1.25, 2.5)
    depth, model, mask = frame(False, T)
    depth[:] = 0.3  # a slab 2.7 m up between the camera and the whole space
    tr.observe(K, T, depth, model, mask, 1, "r#0")
    assert tr.spaces["w1"].state == UNKNOWN


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    import warnings

    from parkingtwin.params import Params
    from parkingtwin.sim import generate
    from parkingtwin.tiles.build import build_geometry
    from parkingtwin.tiles.reconstruct import reconstruct
    from parkingtwin.tiles.store import TileStore

    ds = tmp_path_factory.mktemp("occ") / "ds"
    generate("tiny", ds, seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store, _, _ = build_geometry(ds / "map.osm", ds.parent / "s.zarr", Params())
        store = TileStore.open(ds.parent / "s.zarr", "r+")
        reconstruct(ds, store)
    return ds, TileStore.open(ds.parent / "s.zarr")


def test_reconstruct_reports_occupancy_against_gt(tiny, tmp_path):
    from parkingtwin.cli import main
    from parkingtwin.tiles.evaluate import evaluate

    ds, store = tiny
    spaces, changes = store.read_occupancy()
    history = store.root["occupancy"].attrs["history"]
    ever = {sid for _, ids in history for sid in ids}
    assert ever, "the tiny route observes no space"
    for sid, s in spaces.items():  # never seen: unknown, never free
        if sid not in ever:
            assert s["state"] == UNKNOWN and s["last_observed_ns"] is None
    e = evaluate(ds, store)
    assert e["occupancy_observed"] >= 1 and e["occupancy_accuracy"] >= 0.9, e
    assert main(["occupancy", str(store.path), "--geojson", str(tmp_path / "o.geojson")]) == 0
    g = json.loads((tmp_path / "o.geojson").read_text())
    assert len(g["features"]) == len(store.spaces()) and g["frame"].startswith("WGS84")
    # map coordinates: the space's ring is the OSM way's own nodes (lon, lat)
    import xml.etree.ElementTree as ET

    root = ET.parse(ds / "map.osm").getroot()
    nodes = {n.get("id"): (float(n.get("lon")), float(n.get("lat"))) for n in root.iter("node")}
    f = g["features"][0]
    way = next(w for w in root.iter("way") if f"w{w.get('id')}" == f["id"])
    ring = np.array([nodes[nd.get("ref")] for nd in way.iter("nd")])
    got = np.array(f["geometry"]["coordinates"][0])
    assert np.abs(got[:, None, :] - ring[None, :, :]).sum(-1).min(1).max() < 2e-6  # about 0.2 m
