"""Texture swaps at the GLB byte level: the named part's image replaced, everything else byte for byte the same, and
the result a GLB that trimesh reads with the new texture."""

import io

import numpy as np
import pytest
import trimesh
from PIL import Image

from parkingtwin.tiles.export import encode_texture, part_name, scene_glb
from parkingtwin.tiles.glb_bytes import glb_stamp, part_images, replace_part_images, split_glb


def _quad(name: str, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    image = Image.fromarray(np.full((8, 8, 3), rgb, np.uint8))
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    return trimesh.Trimesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), [[0, 1, 2], [0, 2, 3]],
                           visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False,
                           metadata={"name": name})


def test_a_part_image_is_swapped_and_nothing_else_moves():
    floor, walls = part_name("2_3", "floor"), part_name("2_3", "walls")
    glb = scene_glb([_quad(floor, (200, 10, 10)), _quad(walls, (10, 200, 10))], glb_stamp((2, 3), 4, 9))
    new = encode_texture(np.tile(np.arange(16, dtype=np.uint8)[:, None, None] * 16, (1, 16, 3)), "jpeg")
    out = replace_part_images(glb, {floor: new}, glb_stamp((2, 3), 5, 11))
    assert part_images(out) == {floor: new, walls: part_images(glb)[walls]}
    (a, abin), (b, bbin) = split_glb(glb), split_glb(out)
    assert b["scenes"][0]["extras"]["parkingtwin"] == {"tile": "2_3", "version": 5, "frames": 11}
    assert b["images"][0]["mimeType"] == "image/jpeg" and a["accessors"] == b["accessors"]
    for acc in a["accessors"]:  # the mesh bytes are the same bytes
        va, vb = a["bufferViews"][acc["bufferView"]], b["bufferViews"][acc["bufferView"]]
        assert abin[va["byteOffset"]:][:va["byteLength"]] == bbin[vb["byteOffset"]:][:vb["byteLength"]]
    scene = trimesh.load(io.BytesIO(out), file_type="glb")
    tex = np.asarray(scene.geometry[floor].visual.material.baseColorTexture.convert("RGB"))
    assert tex.shape == (16, 16, 3) and abs(int(tex[15, 0, 0]) - 240) <= 4  # the new image, decoded


def test_bad_swaps_are_refused_by_name():
    glb = scene_glb([_quad("a_floor", (1, 2, 3))])
    with pytest.raises(ValueError, match="'b_floor': no textured part"):
        replace_part_images(glb, {"b_floor": encode_texture(np.zeros((4, 4, 3), np.uint8))})
    with pytest.raises(ValueError, match="neither JPEG nor PNG"):
        replace_part_images(glb, {"a_floor": b"GIF89a...."})
    with pytest.raises(ValueError, match="not a GLB"):
        split_glb(b"glTF" + b"\0" * 4)
