"""The five real Kinect frames (../shared/data/kinect_room_5frames): read, fused by depth fusion into a model, and
their colours fused onto that model's vertices by the same mask, weights and LAB accumulators."""

import numpy as np
import pytest

from parkingtwin.camera import Intrinsics
from parkingtwin.datasets import TumDataset
from parkingtwin.depth_fusion import DepthFusion
from parkingtwin.errors import InputError
from parkingtwin.mesh_fusion import MeshFusion
from tests.conftest import KINECT

K = Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)


def test_kinect_frames_fuse_onto_a_depth_fusion_model():
    ds = TumDataset(KINECT, K)
    assert len(ds) == 5
    frames = [ds.frame(i) for i in range(5)]
    assert frames[0].rgb.shape == (480, 640, 3) and 0.3 < np.median(frames[0].depth[frames[0].depth > 0]) < 8
    model = DepthFusion(voxel_m=0.02, depth_max_m=6.0, block_count=40_000)
    for f in frames:
        model.integrate(f.rgb, f.depth, K, f.T_wc)
    v, faces, _ = model.mesh()
    assert len(v) > 10_000 and len(faces) > 10_000
    fusion = MeshFusion(v, faces)
    seen = [fusion.fuse(f.rgb, f.depth, K, f.T_wc) for f in frames]
    assert all(s > 1000 for s in seen)
    rgb, observed = fusion.colours()
    assert observed.mean() > 0.3
    # the fused colours look like the frames: their mean brightness is close to the images'
    assert abs(rgb[observed].mean() - np.mean([f.rgb.mean() for f in frames])) < 40


def test_bad_tum_pose_list(tmp_path):
    (tmp_path / "pose.txt").write_text("0 0 0 0 0 0 2\n")
    with pytest.raises(InputError, match="not a finite unit quaternion"):
        TumDataset(tmp_path, K)
    (tmp_path / "pose.txt").write_text("0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="7 numbers"):
        TumDataset(tmp_path, K)


def test_why_the_legacy_scalable_tsdf_is_empty():
    """The finding in parkingtwin/depth_fusion.py: with Open3D 0.20 a float depth image is divided by depth_scale
    again, which is what ScalableTSDFVolume does to find its volume units; a flat wall 2 m away gives no voxel."""
    import open3d as o3d

    W, H = 64, 48
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, 50, 50, 31.5, 23.5)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.full((H, W, 3), 128, np.uint8)), o3d.geometry.Image(np.full((H, W), 2000, np.uint16)),
        depth_scale=1000.0, depth_trunc=5.0, convert_rgb_to_intensity=False)
    pts = np.asarray(
        o3d.geometry.PointCloud.create_from_depth_image(rgbd.depth, intr, np.eye(4), 1000.0, 1000.0, 4).points
    )
    assert np.allclose(pts[:, 2], 0.002)  # the 2 m wall at 2 mm
    colour = o3d.pipelines.integration.TSDFVolumeColorType.RGB8
    scalable = o3d.pipelines.integration.ScalableTSDFVolume(voxel_length=0.02, sdf_trunc=0.08, color_type=colour)
    uniform = o3d.pipelines.integration.UniformTSDFVolume(length=4.0, resolution=128, sdf_trunc=0.08, color_type=colour,
                                                          origin=np.array([-2.0, -2.0, 0.0]))
    for vol in (scalable, uniform):
        vol.integrate(rgbd, intr, np.eye(4))
    assert len(scalable.extract_voxel_point_cloud().points) == 0
    assert len(uniform.extract_triangle_mesh().vertices) > 1000
