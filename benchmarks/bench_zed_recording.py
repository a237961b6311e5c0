"""Benchmark: a recording written by another tool than the project's, as a ZED robot records it, against its folder.

    .venv/bin/python benchmarks/bench_zed_recording.py --work out/zed [--seeds 47] [--preset demo]
        [--width 640 --height 360] [--frames N]

Per seed: ``sim`` writes the sequence (kept in WORK for the next run). This script then writes it again as a ZED 2i
robot running zed_wrapper records it, with rosbags' writer directly and none of ``parkingtwin.bags`` (so that the
reader meets a layout it did not write itself):

- rosbag2 in SQLite 3 (the project's own writer uses MCAP);
- colour ``/zed/zed_node/rgb/image_rect_color`` as ``bgra8`` (what the wrapper publishes), or through
  image_transport's compressed plugin (``.../compressed``, JPEG at quality 90: what a robot that records its camera
  for a day keeps), as the sensor gave it: no exposure file applied, no exposure topic (the wrapper publishes none);
- depth ``/zed/zed_node/depth/depth_registered`` 32FC1 metres, NaN where there is none;
- ``/zed/zed_node/rgb/camera_info``;
- the wrapper's tf tree: ``odom -> zed_camera_link`` moving on ``/tf`` and on ``/zed/zed_node/odom`` (starting
  where the robot starts), ``zed_camera_link -> zed_camera_center -> zed_left_camera_frame ->
  zed_left_camera_frame_optical`` on ``/tf_static``;
- stamps 30 frames/s with a millisecond of jitter, colour and depth sharing each frame's.

Both are reconstructed (into a store ``geometry`` built from the lot's map) and evaluated by the CLI in processes of
their own with the defaults: the folder as recorded (``[dataset] photometric = false``: the same raw colour) and the
recording (``--camera zed --world-from-odom``).
Prints the protocol's PSNR / SSIM, the twin as seen after one gain and the frames fused for each; the last line is
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from bench_selfcal import _sequence, cli_json, sequence_flags, summary, twin_scores
from scipy.spatial.transform import Rotation

_CLI = [sys.executable, "-m", "parkingtwin.cli"]
_NS = "/zed/zed_node"
# zed_wrapper's static chain (a ZED 2i: 12 cm baseline, the left camera 6 cm left of the centre), camera link 1.1 m up
_LINK_FROM_CENTER = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0.015], [0, 0, 0, 1.0]])
_CENTER_FROM_LEFT = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0.06], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
_LEFT_FROM_OPTICAL = np.array([[0.0, 0, 1.0, 0], [-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
_LINK_FROM_OPTICAL = _LINK_FROM_CENTER @ _CENTER_FROM_LEFT @ _LEFT_FROM_OPTICAL


class _Messages:
    """ROS 2 Humble messages, built with rosbags' typestore."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.T = self.ts.types

    def header(self, ns: int, frame: str):
        t = self.T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame)

    def image(self, ns: int, frame: str, data: np.ndarray, encoding: str):
        raw = np.ascontiguousarray(data).view(np.uint8).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](header=self.header(ns, frame), height=data.shape[0],
                                                width=data.shape[1], encoding=encoding, is_bigendian=0,
                                                step=raw.size // data.shape[0], data=raw)

    def info(self, ns: int, frame: str, K) -> object:
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(ns, frame), height=K.height, width=K.width, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.array([K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1.0]), r=np.eye(3).reshape(-1),
            p=np.array([K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0, roi=roi)

    def _pose(self, T: np.ndarray):
        g, q = self.T, Rotation.from_matrix(T[:3, :3]).as_quat()
        return (g["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                g["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def tf(self, ns: int, links: list[tuple[str, str, np.ndarray]]):
        g, out = self.T, []
        for parent, child, T in links:
            v, _, q = self._pose(T)
            out.append(g["geometry_msgs/msg/TransformStamped"](
                header=self.header(ns, parent), child_frame_id=child,
                transform=g["geometry_msgs/msg/Transform"](translation=v, rotation=q)))
        return g["tf2_msgs/msg/TFMessage"](transforms=out)

    def odometry(self, ns: int, T: np.ndarray):
        g = self.T
        _, p, q = self._pose(T)
        zero = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return g["nav_msgs/msg/Odometry"](
            header=self.header(ns, "odom"), child_frame_id="zed_camera_link",
            pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=g["geometry_msgs/msg/Pose"](position=p, orientation=q),
                                                           covariance=np.zeros(36)),
            twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=g["geometry_msgs/msg/Twist"](linear=zero,
                                                                                                angular=zero),
                                                             covariance=np.zeros(36)))


def write_zed_recording(seq: Path, out: Path, jpeg: bool = False) -> Path:
    """The sequence ``seq`` written at ``out`` as zed_wrapper records it (module docstring; ``jpeg``: the colour
    compressed); returns the file with the recording's ``world_from_odom`` (4 x 4, where its odom frame lies in the
    map)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from parkingtwin.datasets import IcparkDataset

    ds = IcparkDataset(seq, photometric=False)  # the colour as the sensor gave it
    m, rng = _Messages(), np.random.default_rng(0)
    links = [ds.pose(i) @ np.linalg.inv(_LINK_FROM_OPTICAL) for i in range(len(ds))]
    world_from_odom = links[0]
    subprocess.run(["rm", "-rf", str(out)], check=True)
    optical = "zed_left_camera_frame_optical"
    with Writer(out, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        add = {name: w.add_connection(topic, kind, typestore=m.ts) for name, topic, kind in (
            ("colour", f"{_NS}/rgb/image_rect_color" + ("/compressed" if jpeg else ""),
             "sensor_msgs/msg/CompressedImage" if jpeg else "sensor_msgs/msg/Image"),
            ("depth", f"{_NS}/depth/depth_registered", "sensor_msgs/msg/Image"),
            ("info", f"{_NS}/rgb/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("odom", f"{_NS}/odom", "nav_msgs/msg/Odometry"),
            ("tf", "/tf", "tf2_msgs/msg/TFMessage"), ("tf_static", "/tf_static", "tf2_msgs/msg/TFMessage"))}
        t0 = 1_766_000_000 * 10**9
        w.write(add["tf_static"], t0, m.ts.serialize_cdr(m.tf(t0, [
            ("zed_camera_link", "zed_camera_center", _LINK_FROM_CENTER),
            ("zed_camera_center", "zed_left_camera_frame", _CENTER_FROM_LEFT),
            ("zed_left_camera_frame", optical, _LEFT_FROM_OPTICAL)]), "tf2_msgs/msg/TFMessage"))
        for i in range(len(ds)):
            ns = t0 + 10**6 + round(i * 1e9 / 30 + rng.uniform(-1e6, 1e6))
            f = ds.frame(i)
            odom = np.linalg.inv(world_from_odom) @ links[i]
            depth = np.where(f.depth > 0, f.depth, np.float32(np.nan)).astype(np.float32)
            for name, msg, kind in (
                    _colour(m, ns, optical, f.rgb, jpeg),
                    ("odom", m.odometry(ns, odom), "nav_msgs/msg/Odometry"),
                    ("tf", m.tf(ns, [("odom", "zed_camera_link", odom)]), "tf2_msgs/msg/TFMessage"),
                    ("info", m.info(ns, optical, ds.K), "sensor_msgs/msg/CameraInfo"),
                    ("depth", m.image(ns, optical, depth, "32FC1"), "sensor_msgs/msg/Image")):
                w.write(add[name], ns, m.ts.serialize_cdr(msg, kind))
    placed = out.parent / f"{out.name}.world_from_odom.txt"
    placed.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in world_from_odom) + "\n")
    return placed


def _colour(m: _Messages, ns: int, frame: str, rgb: np.ndarray, jpeg: bool) -> tuple[str, object, str]:
    """The colour message of ``rgb`` (H, W, 3) uint8: raw bgra8, or JPEG through the compressed plugin."""
    if jpeg:
        _, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        msg = m.T["sensor_msgs/msg/CompressedImage"](header=m.header(ns, frame), format="bgr8; jpeg compressed bgr8",
                                                      data=np.frombuffer(data.tobytes(), np.uint8))
        return "colour", msg, "sensor_msgs/msg/CompressedImage"
    bgra = np.concatenate([rgb[..., ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], 2)
    return "colour", m.image(ns, frame, bgra, "bgra8"), "sensor_msgs/msg/Image"


def _case(work: Path, seq: Path, source: Path, tag: str, flags: list[str]) -> dict:
    """``source`` reconstructed into a store built from the lot's map (a recording carries none), then scored."""
    store = work / f"{tag}.zarr"
    subprocess.run(["rm", "-rf", str(store)], check=True)
    level = json.loads((seq / "map.json").read_text())["level"]
    cli_json([*_CLI, "geometry", str(seq / "map.osm"), "--level", str(level), "--out", str(store), "--json"])
    params = work / "raw.toml"
    params.write_text("[dataset]\nphotometric = false\n")
    rec = cli_json([*_CLI, "reconstruct", str(source), "--store", str(store), "--params", str(params), "--json",
                    *flags])
    ev = cli_json([*_CLI, "eval", str(seq), "--store", str(store), "--json"])
    return {**twin_scores(ev, rec), "frames": rec["frames"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    sequence_flags(ap)
    ap.set_defaults(seeds=[47])
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for seed in args.seeds:
        seq, _ = _sequence(work, seed, args)
        cases = [("folder", seq, [])]
        for jpeg in (False, True):
            bag = work / f"seed{seed}-zed{'-jpeg' if jpeg else ''}"
            placed = write_zed_recording(seq, bag, jpeg)
            cases.append((f"ZED, {'JPEG 90' if jpeg else 'bgra8'}", bag,
                          ["--camera", "zed", "--world-from-odom", str(placed)]))
        for name, source, flags in cases:
            rows[f"seed {seed}, {name}"] = r = _case(work, seq, source, f"seed{seed}-{source.name}", flags)
            print(f"seed {seed:3d} {name:13s} frames {r['frames']} | protocol {r['psnr']:6.2f} dB {r['ssim']:.4f} |"
                  f" one gain {r['psnr_glb_in_range_gain']:6.2f} dB {r['ssim_glb_gain']:.4f} | fuse "
                  f"{r['fuse_ms']:5.1f} ms", flush=True)
    print(summary(args, rows))


if __name__ == "__main__":
    main()
