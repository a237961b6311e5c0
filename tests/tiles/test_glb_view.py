"""The twin as seen: a GLB rendered in the world frame (textures and vertex colours where they belong), and the
whole-frame scores (no gain, nothing masked) that `eval` and `paper-tables` report for it."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from parkingtwin.camera import Intrinsics, look_at
from parkingtwin.sim import generate
from parkingtwin.tiles.evaluate import held_out_view
from parkingtwin.tiles.export import scene_glb
from parkingtwin.tiles.glb_view import GlbRenderer, score_as_seen


def _floor_and_wall() -> bytes:
    """World z-up: a 10 m floor at z = 0 textured left half red, right half blue (x < 5 / x > 5), and a green
    vertex-coloured wall at y = 10."""
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4] = (255, 0, 0)
    img[:, 4:] = (0, 0, 255)
    floor = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], [[0, 1, 2], [0, 2, 3]], process=False,
                            visual=trimesh.visual.TextureVisuals(uv=[[0, 0], [1, 0], [1, 1], [0, 1]],
                                                                 material=trimesh.visual.material.PBRMaterial(
                                                                     baseColorTexture=Image.fromarray(img))))
    wall = trimesh.Trimesh([[0, 10, 0], [10, 10, 0], [10, 10, 3], [0, 10, 3]], [[0, 1, 2], [0, 2, 3]], process=False,
                           vertex_colors=np.tile([0, 255, 0, 255], (4, 1)))
    return scene_glb([floor, wall])  # the exporter's y-up conversion, as every GLB of the twin


def test_textures_and_vertex_colours_land_where_the_world_has_them():
    K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
    r = GlbRenderer(_floor_and_wall())
    img, hit, depth = r.render(K, look_at(np.array([5.0, 2.0, 1.5]), np.array([5.0, 10.0, 1.5])))
    assert 0.6 < hit.mean() < 0.9  # above the 3 m wall the rays meet nothing
    assert tuple(img[20, 32]) == (0, 255, 0) and not hit[2, 32]  # straight ahead: the wall; above it nothing
    assert depth[20, 32] == pytest.approx(8.0, abs=0.05)  # z-depth to the wall, 8 m ahead
    assert tuple(img[45, 5]) == (255, 0, 0) and tuple(img[45, 58]) == (0, 0, 255)  # floor: left red, right blue


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("seen") / "ds"
    generate("tiny", out, seed=5, frames=12)
    return out


class _Replay:
    """Answers each held-out view with an image made from its GT (the identity, or black)."""

    def __init__(self, dataset, black: bool) -> None:
        from parkingtwin.datasets import IcparkDataset

        ds = IcparkDataset(dataset)
        self.by_pose = {}
        for p in sorted((dataset / "eval" / "pose").glob("*.txt")):
            T, gt, _ = held_out_view(dataset, ds, p)
            self.by_pose[T.round(6).tobytes()] = np.zeros_like(gt) if black else gt

    def render(self, K, T):
        img = self.by_pose[T.round(6).tobytes()]
        return img, img.any(-1), np.zeros(img.shape[:2], np.float32)


def test_the_whole_frame_is_scored_without_gain(tiny, tmp_path):
    perfect = score_as_seen(tiny, _Replay(tiny, black=False), out_dir=tmp_path, name="glb")
    assert perfect["psnr_glb"] > 100 and perfect["ssim_glb"] == pytest.approx(1.0, abs=1e-4)
    black = score_as_seen(tiny, _Replay(tiny, black=True), name="glb")
    assert black["psnr_glb"] < 12 and black["covered_glb"] == 0
    assert black["psnr_glb_in_range"] != black["psnr_glb"]  # the 20 m subset is its own figure
    assert sorted(p.name for p in tmp_path.iterdir())[0].startswith("glb_")  # GT | render | difference
