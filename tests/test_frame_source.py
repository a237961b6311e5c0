"""One contract over every recorded input (``parkingtwin/frame_source.py``): the ICPARK folder reader on a folder
written here by hand (not by the sim), the sim's own output, a ROS recording written with ``rosbags`` (read by the
bag reader) and the TUM reader on the real Kinect frames. Whatever reads them (reconstruct, the robot, the mapless
twin) relies on exactly this."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from parkingtwin.camera import Intrinsics
from parkingtwin.datasets import IcparkDataset, TumDataset, known_photometry, open_dataset
from parkingtwin.frame_source import FrameSource
from tests.conftest import KINECT

KINECT_K = Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)


def _icpark_by_hand(out, tum: TumDataset):
    """The Kinect frames re-laid as an ICPARK folder by a writer that is not the sim (cv2, numpy, zipfile)."""
    for folder in ("color", "depth", "pose"):
        (out / folder).mkdir(parents=True)
    T0 = tum.pose(0)
    for i in range(len(tum)):
        name = f"{i:06d}"
        cv2.imwrite(str(out / "color" / f"{name}.png"), tum.colour(i)[:, :, ::-1])
        cv2.imwrite(str(out / "depth" / f"{name}.png"), tum.raw_depth(i))
        np.savetxt(out / "pose" / f"{name}.txt", np.linalg.inv(T0) @ tum.pose(i))
    np.savetxt(out / "first_pose_osm.txt", T0)
    K = KINECT_K
    np.savez(out / "K_rectified.npz", K=np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]]), W=K.width, H=K.height)
    return out


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """Reader kind -> where its input is: a sim sequence, a RealSense recording of it (PNG colour, 16UC1 depth, the
    driver's exposure metadata), the Kinect frames and an ICPARK folder written from them."""
    from parkingtwin.bags.write import BagEncoding, Camera, write_bag
    from parkingtwin.sim import generate

    tmp = tmp_path_factory.mktemp("sources")
    sim = tmp / "sim"
    generate("tiny", sim, seed=8, frames=6)
    encoding = BagEncoding(camera=Camera.REALSENSE, storage="mcap", colour="png", depth="16UC1")
    bag = write_bag(sim, tmp / "bag", encoding)["bag"]
    tum = TumDataset(KINECT, KINECT_K)
    return {"icpark": _icpark_by_hand(tmp / "icpark", tum), "sim": sim, "bag": bag, "tum": KINECT}


def _open(kind: str, where):
    if kind == "tum":
        return TumDataset(where, KINECT_K)
    if kind == "bag":
        from parkingtwin.bags import BagOptions
        from parkingtwin.bags.write import Camera
        from tests.bags.recordings import world_tuple

        options = BagOptions(camera=Camera.REALSENSE, world_from_odom=world_tuple(where + ".world_from_odom.txt"))
        return open_dataset(where, bag=options)
    return open_dataset(where)


def _rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return T.shape == (4, 4) and np.isfinite(T).all() and np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
        and np.allclose(T[3], [0, 0, 0, 1]) and abs(np.linalg.det(R) - 1) < 1e-6


@pytest.mark.parametrize("kind", ["icpark", "sim", "bag", "tum"])
def test_every_reader_keeps_the_frame_source_contract(sources, kind):
    ds = _open(kind, sources[kind])
    assert isinstance(ds, FrameSource)
    n, K = len(ds), ds.K
    assert n >= 5 and len(ds.names) == n and len(set(ds.names)) == n and all(isinstance(s, str) for s in ds.names)
    assert isinstance(ds.sequence_id, str) and ds.sequence_id.startswith("seq-")
    assert _open(kind, sources[kind]).sequence_id == ds.sequence_id  # stable: the store's logs are keyed by it
    for i in (0, n - 1):
        f = ds.frame(i)
        assert f.index == i and f.rgb.shape == (K.height, K.width, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (K.height, K.width) and f.depth.dtype == np.float32
        assert np.isfinite(f.depth).all() and (f.depth >= 0).all() and (f.depth > 0).mean() > 0.3
        assert _rigid(f.T_wc) and np.array_equal(f.T_wc, ds.pose(i))
        assert np.array_equal(ds.colour(i), f.rgb)
        raw = ds.raw_depth(i)
        assert raw.shape == f.depth.shape
        assert np.allclose(raw.astype(np.float64) / ds.depth_scale, f.depth, atol=1e-6)
        b = ds.frame(i, bin=2)
        assert b.K is not None and (b.K.width, b.K.height) == (K.width // 2, K.height // 2)
        assert b.rgb.shape == (K.height // 2, K.width // 2, 3) and b.depth.shape == b.rgb.shape[:2]
    exposure, vignette = known_photometry(ds)
    assert exposure <= set(ds.names)
    with pytest.raises(IndexError):
        ds.frame(n)


def test_what_each_reader_knows_of_the_photometry(sources):
    """The sim writes the camera's calibration, a RealSense driver reports exposure and nothing else, a hand-written
    folder and a TUM list know none: the twin estimates what is not given."""
    sim, bag = open_dataset(sources["sim"]), _open("bag", sources["bag"])
    assert known_photometry(sim) == (frozenset(sim.names), True)
    assert known_photometry(bag) == (frozenset(bag.names), False)
    for kind in ("icpark", "tum"):
        assert known_photometry(_open(kind, sources[kind])) == (frozenset(), False)


def test_the_hand_written_folder_reads_as_the_frames_it_was_written_from(sources):
    tum, icpark = TumDataset(KINECT, KINECT_K), IcparkDataset(sources["icpark"])
    for i in range(len(tum)):
        assert np.array_equal(tum.colour(i), icpark.colour(i))
        assert np.allclose(tum.pose(i), icpark.pose(i), atol=1e-6)
