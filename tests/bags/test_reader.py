"""ROS recordings written with rosbags' writers from a sim sequence, read back as frames and fused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from parkingtwin.bags import BagDataset, BagOptions, Camera
from parkingtwin.bags.write import BagEncoding, write_bag
from parkingtwin.cli import main
from parkingtwin.datasets import IcparkDataset
from parkingtwin.errors import InputError
from parkingtwin.tiles.store import TileStore
from tests.bags.recordings import restamp, rewrite, world_tuple


def _states(path):
    store = TileStore.open(path)
    return {k: store.load_state(k) for k in store.tiles}


def _texels_differing(a, b, tol: float = 1e-4) -> tuple[int, int]:
    """(texels whose accumulators differ by more than ``tol``, texels observed in ``a``)."""
    bad = seen = 0
    for k in a:
        for part in ("floor", "wall", "ceiling"):
            x, y = getattr(a[k], part), getattr(b[k], part)
            if x.numel():
                bad += int(((x - y).abs() > tol).any(0).sum())
                seen += int((x[0] > 0).sum())
    return bad, seen


@pytest.mark.parametrize("storage,colour,depth,camera", [("mcap", "png", "32FC1", "zed"),
                                                         ("sqlite3", "raw", "16UC1", "realsense")])
def test_bag_fuses_as_its_folder(seq, seq_store, tmp_path, storage, colour, depth, camera):
    """The same frames as a lossless recording and as a folder give the same accumulators (within 1e-4): the bag's
    colour is the raw frames' (no camera undoes its exposure), both self-calibrated alike."""
    # without RealSense's metadata (see the test below)
    got = write_bag(seq, tmp_path / "rec", BagEncoding(camera, storage, colour, depth, depth_skew_ms=-6.0,
                                                       exposure=False))
    folder, bag = seq_store("folder"), seq_store("bag")
    raw = tmp_path / "raw.toml"
    raw.write_text("[dataset]\nphotometric = false\n")
    assert main(["reconstruct", str(seq), "--store", str(folder), "--json", "--out", str(tmp_path / "a.glb"),
                 "--params", str(raw)]) == 0
    assert main(["reconstruct", got["bag"], "--store", str(bag), "--camera", camera, "--json", "--out",
                 str(tmp_path / "b.glb"), "--world-from-odom", got["bag"] + ".world_from_odom.txt"]) == 0
    bad, seen = _texels_differing(_states(folder), _states(bag))
    # a pose through tf's quaternions differs from the folder's by ~1e-15 m; a pixel that falls exactly on a texel
    # border may then land on the neighbouring texel (2 of ~100,000 texels in the runs seen): nothing more
    assert seen > 50_000 and bad <= seen * 1e-4
    attrs = TileStore.open(bag).attrs["reconstruct"]
    rec = attrs["recording"]
    assert rec["frames"] == 24 and rec["skipped"] == {} and rec["camera"] == camera
    assert attrs["exposure"]["frames"] == 24  # every frame's exposure estimated: the recording gives none


def test_realsense_metadata_gives_each_frames_exposure(seq, seq_store, tmp_path):
    """RealSense's colour metadata (``actual_exposure``, ``gain_level``) gives each frame's exposure: the bag fuses as
    the folder with the same exposures (relative to the first frame's) and no vignette file, and nothing is
    estimated; a metadata message that does not parse is counted and its frame self-calibrated."""
    from parkingtwin.datasets import known_photometry
    from parkingtwin.photometric import read_photometric, write_photometric

    got = write_bag(seq, tmp_path / "rec", BagEncoding(camera="realsense", storage="mcap", colour="raw", depth="16UC1"))
    assert got["topics"]["metadata"] == "/camera/camera/color/metadata"
    folder = IcparkDataset(seq, photometric=False)
    truth = read_photometric(seq, folder.names, (folder.K.height, folder.K.width)).exposure
    view = tmp_path / "view"  # the folder with the driver's exposures and no vignette.png
    view.mkdir()
    for f in seq.iterdir():
        if f.name not in ("exposure.txt", "vignette.png"):
            (view / f.name).symlink_to(f)
    first = truth[folder.names[0]]
    write_photometric(view, {n: round(e - first, 6) for n, e in truth.items()})
    world = got["bag"] + ".world_from_odom.txt"
    ds = BagDataset(got["bag"], BagOptions(camera=Camera.REALSENSE, world_from_odom=world_tuple(world)))
    assert known_photometry(ds) == (frozenset(ds.names), False)
    np.testing.assert_allclose([ds.photometric.exposure[n] for n in ds.names],
                               [truth[n] - first for n in folder.names], atol=1e-5)
    a, b = seq_store("folder"), seq_store("bag")
    assert main(["reconstruct", str(view), "--store", str(a), "--json"]) == 0
    assert main(["reconstruct", got["bag"], "--store", str(b), "--camera", "realsense", "--json",
                 "--world-from-odom", world]) == 0
    bad, seen = _texels_differing(_states(a), _states(b))
    assert seen > 50_000 and bad <= seen * 1e-4
    assert TileStore.open(b).attrs["reconstruct"]["exposure"] is None  # every frame's exposure given

    n = {"k": 0}

    def garble(topic, t, raw, msgtype):
        if topic.endswith("color/metadata"):
            n["k"] += 1
            if n["k"] == 3:
                from rosbags.typesys import Stores, get_types_from_msg, get_typestore

                from parkingtwin.bags.exposure import METADATA_DEFINITION, METADATA_TYPE

                ts = get_typestore(Stores.ROS2_HUMBLE)
                ts.register(get_types_from_msg(METADATA_DEFINITION, METADATA_TYPE))
                msg = ts.deserialize_cdr(raw, msgtype)
                msg.json_data = '{"actual_exposure": NaN'
                return [(t, bytes(ts.serialize_cdr(msg, msgtype)))]
        return [(t, raw)]

    broken = BagDataset(rewrite(got["bag"], tmp_path / "broken", garble),
                        BagOptions(camera=Camera.REALSENSE, world_from_odom=world_tuple(world)))
    assert broken.skipped == {"broken metadata message": 1} and len(broken) == len(ds)
    assert len(known_photometry(broken)[0]) == len(ds) - 1 and broken.names[2] not in broken.photometric.exposure


def test_ros1_bag_compressed_depth(seq, tmp_path):
    encoding = BagEncoding(camera="generic", storage="ros1", colour="png", depth="compressedDepth")
    got = write_bag(seq, tmp_path / "rec.bag", encoding)
    ds = BagDataset(got["bag"], BagOptions(world_from_odom=world_tuple(got["bag"] + ".world_from_odom.txt")))
    ref = IcparkDataset(seq, photometric=False)  # the frames as the camera gave them
    assert len(ds) == len(ref)
    for i in (0, len(ds) - 1):
        assert np.abs(ds.pose(i) - ref.pose(i)).max() < 1e-6
        f, g = ds.frame(i), ref.frame(i)
        assert np.array_equal(f.rgb, g.rgb)
        both = (g.depth > 0) & (g.depth < 5) & (f.depth > 0)  # compressedDepth keeps 10 m; inverse-depth steps
        assert both.mean() > 0.3 * (g.depth > 0).mean()
        step = g.depth[both] ** 2 / 1100.0  # the plugin's inverse-depth step at depth d: d^2 / A
        assert (np.abs(f.depth[both] - g.depth[both]) <= step / 2 + 1e-3).all()


def test_zed_bag_one_command(zed_bag, seq_store, tmp_path, capsys):
    """A ZED recording (JPEG colour, 32FC1 depth, odometry, skewed depth stamps) fused with one command."""
    bag, world = zed_bag
    store = seq_store()
    assert main(["reconstruct", str(bag), "--store", str(store), "--camera", "zed", "--world-from-odom", str(world),
                 "--json", "--out", str(tmp_path / "z.glb")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 24 and out["frames_skipped"] == 0
    assert out["recording"]["topics"]["odom"] == "/zed/zed_node/odom"
    assert (tmp_path / "z.glb").stat().st_size > 10_000


def test_odom_frame_not_placed_is_refused(zed_bag, seq_store, capsys):
    """Poses in the robot's odom frame without the map placement do not land on the floor: exit 2 saying which flag."""
    bag, _ = zed_bag
    wrong = ",".join(str(v) for v in np.eye(4).reshape(-1) + np.array([0] * 11 + [50.0] + [0] * 4))
    assert (
        main(["reconstruct", str(bag), "--store", str(seq_store()), "--camera", "zed", "--world-from-odom", wrong]) == 2
    )
    err = capsys.readouterr().err
    assert "--world-from-odom" in err and err.count("\n") == 1


def test_first_pose_places_the_recording(zed_bag, seq):
    bag, _ = zed_bag
    first = tuple(np.loadtxt(seq / "first_pose_osm.txt").reshape(-1))
    ds = BagDataset(bag, BagOptions(camera=Camera.ZED, first_pose_world=first))
    ref = IcparkDataset(seq)
    assert np.abs(ds.pose(5) - ref.pose(5)).max() < 1e-6


def test_bag_info(zed_bag, capsys):
    bag, _ = zed_bag
    assert main(["bag-info", str(bag), "--camera", "zed", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    uses = {t["topic"]: t["use"] for t in info["topics"]}
    assert uses["/zed/zed_node/rgb/image_rect_color/compressed"] == "colour"
    assert uses["/zed/zed_node/depth/depth_registered"] == "depth"
    assert info["frames"] == 24 and info["fixed_frame"] == "odom"
    rate = next(t["rate_hz"] for t in info["topics"] if t["topic"].endswith("camera_info"))
    assert abs(rate - 30.0) < 0.5


def test_pairing_tolerance(zed_bag, capsys):
    """Depth 4 ms after the colour pairs at 20 ms; at 2 ms nothing pairs: one error, exit 2."""
    bag, _ = zed_bag
    assert len(BagDataset(bag, BagOptions(camera=Camera.ZED, tolerance_ms=20))) == 24
    # bag-info lists the topics, then says why no frame comes, as reconstruct would: exit 2 (it exited 0)
    assert main(["bag-info", str(bag), "--camera", "zed", "--pair-tolerance-ms", "2", "--json"]) == 2
    got = capsys.readouterr()
    info = json.loads(got.out)
    assert info["frames"] is None and "within 2 ms" in info["problem"] and "4.0 ms apart" in info["problem"]
    assert len(got.err.strip().splitlines()) == 1 and "gives no frames" in got.err and str(bag) in got.err
    assert {t["use"] for t in info["topics"] if t["topic"] in ("/tf", "/tf_static")} <= {"tf"}


def test_missing_topic_named(zed_bag, seq_store, capsys):
    bag, _ = zed_bag
    assert main(["reconstruct", str(bag), "--store", str(seq_store()), "--depth-topic", "/nope"]) == 2
    err = capsys.readouterr().err
    assert "/nope" in err and "/zed/zed_node/depth/depth_registered" in err and "bag-info" in err


def test_broken_and_out_of_order_messages_are_counted(zed_bag, tmp_path):
    """A truncated colour message and a colour stamp that goes back are left out and counted; the rest is read."""
    bag, world = zed_bag
    seen = {"n": 0}

    def change(topic, t, raw, msgtype):
        if topic.endswith("image_rect_color/compressed"):
            seen["n"] += 1
            if seen["n"] == 5:
                return [(t, raw[:40])]  # cut mid-message
            if seen["n"] == 9:
                return [(t, restamp(raw, msgtype, t - 10**9))]  # a second back in time
        return [(t, raw)]

    broken = rewrite(bag, tmp_path / "broken", change)
    ds = BagDataset(broken, BagOptions(camera=Camera.ZED, world_from_odom=world_tuple(world)))
    assert len(ds) == 22
    assert ds.skipped == {"broken colour message": 1, "colour stamp not after the previous one": 1}
    for i in range(len(ds)):  # every frame that is left decodes
        assert ds.frame(i).rgb.shape == (ds.K.height, ds.K.width, 3)


def test_frames_without_tf_are_counted_and_no_tf_at_all_refused(zed_bag, seq_store, tmp_path, capsys):
    bag, _ = zed_bag
    stop = {"t": None}

    def half(topic, t, raw, msgtype):
        if topic in ("/tf", "/zed/zed_node/odom"):
            stop["t"] = stop["t"] or t + 11 * 33_333_333
            return [(t, raw)] if t <= stop["t"] else []
        return [(t, raw)]

    ds = BagDataset(rewrite(bag, tmp_path / "half", half), BagOptions(camera=Camera.ZED))
    assert len(ds) == 12 and ds.skipped == {"no transform at the image's stamp": 12}

    def no_motion(topic, t, raw, msgtype):
        return [] if topic in ("/tf", "/zed/zed_node/odom") else [(t, raw)]

    none = rewrite(bag, tmp_path / "none", no_motion)
    assert main(["reconstruct", str(none), "--store", str(seq_store()), "--camera", "zed"]) == 2
    err = capsys.readouterr().err
    assert "zed_left_camera_frame_optical" in err and "base_link" in err and err.count("\n") == 1


def test_not_a_bag(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + bytes(200))
    assert main(["bag-info", str(junk)]) == 2
    assert "not a readable ROS bag" in capsys.readouterr().err
    with pytest.raises(InputError):
        BagDataset(tmp_path / "absent.mcap")


def test_depth_in_another_frame_needs_its_camera(zed_bag, tmp_path):
    """Depth stamped in another optical frame is registered through tf, which needs the depth camera's CameraInfo:
    without it, one error naming both frames."""
    from rosbags.typesys import Stores, get_typestore

    bag, _ = zed_bag
    ts = get_typestore(Stores.ROS2_HUMBLE)

    def other_frame(topic, t, raw, msgtype):
        if topic.endswith("depth_registered"):
            msg = ts.deserialize_cdr(raw, msgtype)
            msg.header.frame_id = "zed_right_camera_frame_optical"
            return [(t, bytes(ts.serialize_cdr(msg, msgtype)))]
        return [(t, raw)]

    with pytest.raises(InputError, match="zed_right_camera_frame_optical.*zed_left_camera_frame_optical.*CameraInfo"):
        BagDataset(rewrite(bag, tmp_path / "right", other_frame), BagOptions(camera=Camera.ZED))


def test_depth_through_the_compressed_plugin_under_another_name(zed_bag, seq_store, tmp_path, capsys):
    """Depth recorded through image_transport's ``compressed`` plugin (``16UC1; png compressed``) on a topic no
    preset names: chosen because it holds depth, read to the millimetre, fused."""
    import cv2
    from rosbags.typesys import Stores, get_typestore

    bag, world = zed_bag
    ts = get_typestore(Stores.ROS2_HUMBLE)
    depth = "/zed/zed_node/depth/depth_registered"
    kinds = "sensor_msgs/msg/CompressedImage"

    def to_png(topic, t, raw, msgtype):
        if topic != depth:
            return [(t, raw)]
        msg = ts.deserialize_cdr(raw, msgtype)
        m = np.frombuffer(bytes(msg.data), np.float32).reshape(msg.height, msg.width)
        mm = np.where(np.isfinite(m), np.round(m * 1000), 0).clip(0, 65535).astype(np.uint16)
        png = np.frombuffer(cv2.imencode(".png", mm)[1].tobytes(), np.uint8)
        out = ts.types[kinds](header=msg.header, format="16UC1; png compressed", data=png)
        return [(t, bytes(ts.serialize_cdr(out, kinds)))]

    png_bag = rewrite(bag, tmp_path / "png", to_png, {depth: ("/zed/zed_node/stereo/depth_png/compressed", kinds)})
    ds = BagDataset(png_bag, BagOptions(camera=Camera.ZED, world_from_odom=world_tuple(world)))
    ref = BagDataset(bag, BagOptions(camera=Camera.ZED, world_from_odom=world_tuple(world)))
    assert ds.topics["depth"] == "/zed/zed_node/stereo/depth_png/compressed" and len(ds) == len(ref) == 24
    a, b = ds.frame(3).depth, ref.frame(3).depth
    assert np.abs(a - b).max() <= 0.0005 + 1e-6  # millimetres
    assert main(["reconstruct", str(png_bag), "--store", str(seq_store()), "--camera", "zed", "--world-from-odom",
                 str(world), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 24


def test_a_recording_in_its_odom_frame_without_placement_is_refused(zed_bag, seq_store, capsys):
    """No --world-from-odom, no --first-pose: the cameras are not over the floor's free space; exit 2 naming both
    flags (it fused a few frames in the wrong place and exited 0)."""
    bag, _ = zed_bag
    assert main(["reconstruct", str(bag), "--store", str(seq_store()), "--camera", "zed"]) == 2
    err = capsys.readouterr().err
    assert "free floor" in err and "--world-from-odom" in err and "--first-pose" in err and err.count("\n") == 1
