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
