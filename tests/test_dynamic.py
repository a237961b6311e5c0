"""Vehicle masks on the sim's tiny sequence: the default rule finds the GT vehicles; the paper's literal AND keeps
only their boundaries."""

import warnings

import cv2
import numpy as np
import pytest

from parkingtwin.camera import Intrinsics
from parkingtwin.datasets import IcparkDataset, check_pose
from parkingtwin.dynamic import RULES, DynamicParams, _upsample, constraint_fields, frame_mask, vehicle_mask
from parkingtwin.errors import InputError
from parkingtwin.geometry import build_static_twin
from parkingtwin.geometry.raycast import StaticRaycaster
from parkingtwin.osm import read_floorplan
from parkingtwin.params import Params
from parkingtwin.sim import SimOptions, generate
from parkingtwin.tiles import TileGrid


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("dyn") / "ds"
    generate("tiny", out, seed=1, frames=12, options=SimOptions(width=320, height=180))
    ds = IcparkDataset(out)
    p = Params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(out / "map.osm")
    grid = TileGrid.covering(plan.site.bounds, p.tiles.size_m)
    return ds, StaticRaycaster(build_static_twin(plan, p.geometry, grid.all(), grid.size_m).meshes)


def test_static_depth_matches_the_sensor_off_vehicles(seq):
    ds, rc = seq
    f = ds.frame(0)
    dm = rc.render(ds.K, f.T_wc)["depth"]
    gt = cv2.imread(str(ds.root / "gt" / "mask" / "0000.png"), cv2.IMREAD_UNCHANGED) > 0
    ok = (f.depth > 0) & (dm > 0) & ~gt & (f.depth < 8)
    assert ok.mean() > 0.2
    # the sim's structure is 2 cm off the map and its depth noisy, but the floor and walls agree
    assert np.median(np.abs(f.depth[ok] - dm[ok])) < 0.05


def test_strided_static_depth_equals_casting_every_pixel(seq):
    ds, rc = seq
    for i in range(0, len(ds), 7):
        T = ds.pose(i)
        full = rc.render(ds.K, T, stride=1)
        for stride in (2, 3, 5):
            r = rc.render(ds.K, T, stride=stride)
            patch = lambda face: np.where(face >= 0, rc.face_patch[np.maximum(face, 0)], -1)  # noqa: E731
            same = patch(r["face"]) == patch(full["face"])  # a pixel may get another face of the same patch
            assert same.mean() > 0.999
            assert np.abs(r["depth"] - full["depth"])[same].max() < 1e-3


def test_default_rule_finds_the_vehicles(seq):
    ds, rc = seq
    tp = fp = fn = 0
    paper = 0
    for i in range(0, len(ds), 3):
        f = ds.frame(i)
        gt = cv2.imread(str(ds.root / "gt" / "mask" / f"{ds.names[i]}.png"), cv2.IMREAD_UNCHANGED) > 0
        dm = rc.render(ds.K, f.T_wc)["depth"]
        fields = constraint_fields(f.depth, dm, ds.K, f.T_wc, full=True)
        m = vehicle_mask(fields)
        lean = constraint_fields(f.depth, dm, ds.K, f.T_wc)  # what the core rule needs only
        assert "normal" not in lean and np.array_equal(vehicle_mask(lean), m)
        assert np.allclose(lean["z"], fields["z"], atol=1e-4)
        tp, fp, fn = tp + (m & gt).sum(), fp + (m & ~gt).sum(), fn + (~m & gt).sum()
        paper += vehicle_mask(fields, rule="paper").sum()
    assert tp / (tp + fp + fn) > 0.6
    assert paper < 0.2 * (tp + fn)  # the literal AND keeps a thin boundary only
    with pytest.raises(ValueError, match="unknown vehicle-mask rule"):
        vehicle_mask(fields, rule="magic")


@pytest.mark.parametrize("width", [160, 100])
def test_frame_mask_decimates_before_the_fields(seq, width):
    """The core rule's fields computed on every k-th pixel give the mask of the fields decimated afterwards."""
    ds, rc = seq
    params = DynamicParams(mask_width_px=width)  # k = 2 and 3 on the 320-wide sequence
    differ = pixels = vehicle = 0
    for i in range(0, len(ds), 4):
        f = ds.frame(i)
        dm = rc.render(ds.K, f.T_wc)["depth"]
        m = frame_mask(f.depth, dm, ds.K, f.T_wc, params)
        ref = vehicle_mask(constraint_fields(f.depth, dm, ds.K, f.T_wc, params), params)
        assert m.shape == ref.shape == f.depth.shape
        differ, pixels, vehicle = differ + (m != ref).sum(), pixels + m.size, vehicle + ref.sum()
    assert vehicle > 0.01 * pixels  # there are vehicles to find
    # the same mask, up to rounding of the heights at the band's limits and the silhouette's nearest model surface,
    # taken over the decimated columns rather than every column
    assert differ <= 1e-3 * pixels
    assert set(RULES) == {"paper", "paper_dilate", "edge_seeded", "core"}


@pytest.mark.parametrize("k", [2, 3, 4])
def test_the_mask_comes_back_to_full_size_where_its_samples_are(k):
    """Sample (i, j) of a mask decimated by k is pixel (k i, k j): brought back to full size, a block of samples
    keeps its centre (repeating each sample over the block below and right of it moved it by (k - 1) / 2 pixels) and
    its edge lies between the last sample in and the first out."""
    m = np.zeros((20, 30), bool)
    m[5:11, 7:19] = True
    up = _upsample(m, k, (20 * k, 30 * k))
    rows, cols = np.nonzero(up)
    assert rows.mean() == pytest.approx(k * 7.5) and cols.mean() == pytest.approx(k * 12.5)
    assert up[5 * k, 7 * k] and up[10 * k, 18 * k] and not up[5 * k - k // 2 - 1, 7 * k] and not up[11 * k, 18 * k]


def test_bad_poses_and_images(tmp_path, seq):
    ds, _ = seq
    with pytest.raises(InputError, match="NaN"):
        check_pose(np.full((4, 4), np.nan), "p.txt")
    bad = np.eye(4)
    bad[:3, :3] *= 2
    with pytest.raises(InputError, match="not a proper rotation"):
        check_pose(bad, "p.txt")
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(ds.root, copy)
    (copy / "color" / "0001.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="0001.png: not a readable image"):
        IcparkDataset(copy).frame(1)
    (copy / "pose" / "0002.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="0002.txt"):
        IcparkDataset(copy).pose(2)


# a level camera 1.5 m above the floor looking along +y (optical z forward, x right, y down), 320 x 180
_K = Intrinsics(160.0, 160.0, 160.0, 90.0, 320, 180)
_T = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]], np.float64)


def _car(depth_m: float, rows: slice, cols: slice) -> tuple[np.ndarray, np.ndarray]:
    """A model of one wall 20 m ahead, and observed depth with a box ``depth_m`` ahead at ``rows``, ``cols``."""
    dm = np.full((180, 320), 20.0, np.float32)
    d = dm.copy()
    d[rows, cols] = depth_m
    return d, dm


def test_a_wall_edge_a_few_pixels_off_is_not_a_vehicle():
    """A near wall's vertical edge that the sensor sees 3 px past the model's is in front of the model there, by 16 m;
    within ``silhouette_px`` of the model's own edge it is not inconsistent, so not a vehicle."""
    dm = np.full((180, 320), 20.0, np.float32)
    dm[:, :160] = 4.0  # the near wall ends at column 160 in the model ...
    d = dm.copy()
    d[:, :163] = 4.0  # ... and at 163 in the frame
    assert not frame_mask(d, dm, _K, _T, DynamicParams()).any()
    strip = frame_mask(d, dm, _K, _T, DynamicParams(silhouette_px=0))
    assert strip[60:120, 160:163].all() and strip.sum() < 5 * 180  # without the tolerance: the strip


def test_a_car_just_beside_a_column_is_a_vehicle():
    """A car 8 m ahead right beside a column 4 m ahead: the car's pixels within ``silhouette_px`` of the column's edge
    are behind the column's surface but explained by no model surface near them (the column's, the far wall's), so
    they are in front of the model and the car's; with ``between_px = 0`` only the nearest surface counts."""
    dm = np.full((180, 320), 20.0, np.float32)
    dm[:, 100:140] = 4.0  # the column
    d = dm.copy()
    d[90:120, 140:240] = 8.0
    assert frame_mask(d, dm, _K, _T, DynamicParams())[92:118, 140:240].all()
    assert not frame_mask(d, dm, _K, _T, DynamicParams(between_px=0))[92:118, 140:142].any()


def test_a_hole_the_car_encloses_is_the_car():
    """A dark body: a depth hole 30 rows high inside a car 6 m ahead joins the mask because the car encloses it;
    without the enclosure test it does not."""
    d, dm = _car(6.0, slice(90, 130), slice(60, 260))
    d[95:125, 100:220] = 0
    m = frame_mask(d, dm, _K, _T, DynamicParams())
    assert m[90:126, 60:260].all()  # all but its last rows, below grow_floor_m
    # (nor the extension down to the floor, which would fill it from above)
    assert not frame_mask(d, dm, _K, _T, DynamicParams(hole_enclosed=2.0, contact_m=1.0))[108:112, 150:170].any()


def test_glass_is_the_car_and_the_range_edge_above_it_is_not():
    """A car 8 m ahead whose windows return one point in 3 x 3 (glass), under holes where a far wall is out of the
    sensor's range: the windows' holes join the mask as it grows over their points (``glass_px``), the range edge
    above the roof, which only touches the mask, does not. Without ``glass_px`` the windows stay out."""
    d, dm = _car(8.0, slice(90, 120), slice(80, 240))
    window = np.zeros((12, 160), bool)
    window[::3, ::3] = True
    d[90:102, 80:240] = np.where(window, 8.0, 0.0)  # 0.9 to 1.5 m above the floor at 8 m
    d[70:90, 40:280] = 0
    m = frame_mask(d, dm, _K, _T, DynamicParams())
    assert m[91:118, 84:236].all()
    assert not m[70:88].any()
    assert not frame_mask(d, dm, _K, _T, DynamicParams(glass_px=0))[91:96, 100:220].any()


def test_a_car_reaches_down_to_the_floor():
    """A car 6 m ahead on the floor: its lowest rows (below ``grow_floor_m``, their depth as close to the floor's as
    to be consistent with it) join the mask; the floor in front of it, in the rows below, does not."""
    v = np.arange(180, dtype=np.float32)[:, None]
    floor = np.where(v > 90, 1.5 * 160.0 / np.maximum(v - 90, 1e-3), np.inf)  # z-depth of the floor, row by row
    dm = np.broadcast_to(np.minimum(floor, 20.0), (180, 320)).astype(np.float32).copy()
    d = dm.copy()
    d[90:130, 60:260] = 6.0  # the car: rows 90 (1.5 m) to 129 (0.04 m above the floor at 6 m)
    m = frame_mask(d, dm, _K, _T, DynamicParams())
    assert m[90:130, 60:260].all()
    assert not m[134:, :].any()  # the floor in front of it
    assert not frame_mask(d, dm, _K, _T, DynamicParams(contact_m=1.0))[129, 60:260].any()  # 0.04 m: in front by 0.15
