"""Tilesets as validators and engines take them: 0 errors and 0 warnings from CesiumGS's 3d-tiles-validator on what
``export`` and ``assemble --tileset`` write (a geodetic map and a map in local metres placed by ``--origin``, both
codec choices), the glTF-Validator's on every GLB, KTX2 images in multiples of 4, and Blender importing the floor."""

from __future__ import annotations

import dataclasses
import json
import shutil
import struct
import subprocess
import warnings
from pathlib import Path

import pytest

from parkingtwin.cli import main
from parkingtwin.params import MapParams, Params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.glb_bytes import split_glb
from tests.osm.maps import vmb_lot
from tests.tiles.validators import gltf_findings, validate_3dtiles

BLENDER = shutil.which("blender")
ORIGIN = "48.1372,11.5756,519,12"


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, Path]:
    """A geodetic map (London, level 1) and one in local metres (Vector Map Builder), their static twins; and the
    local map's site extent (world x0, y0, x1, y1 metres) under ``"local_site"``."""
    from tests.conftest import LONDON

    tmp = tmp_path_factory.mktemp("conformance")
    local, _ = vmb_lot(tmp / "vmb.osm", rows=3, per_row=14)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, osm, level in (("geodetic", LONDON, "1"), ("local", local, None)):
            store, _, plan = build_geometry(osm, tmp / f"{name}.zarr",
                                            dataclasses.replace(Params(), map=MapParams(level=level)))
            out[name] = Path(store.path)
            out[f"{name}_site"] = plan.site.bounds
    return out


def _ktx2_sizes(glb: Path) -> list[tuple[int, int]]:
    """(width, height) of each KTX2 image a GLB embeds, from the KTX2 header (pixelWidth, pixelHeight)."""
    gltf, binary = split_glb(glb.read_bytes())
    out = []
    for im in gltf.get("images", []):
        if im.get("mimeType") == "image/ktx2":
            view = gltf["bufferViews"][im["bufferView"]]
            data = binary[view.get("byteOffset", 0):][:view["byteLength"]]
            assert data[:12] == b"\xabKTX 20\xbb\r\n\x1a\n", "not a KTX2 image"
            out.append(struct.unpack_from("<II", data, 20))
    return out


@pytest.mark.parametrize("command", ["export", "assemble"])
@pytest.mark.parametrize("codecs", [("ktx2", "meshopt"), ("jpeg", "plain")])
@pytest.mark.parametrize("kind", ["geodetic", "local"])
def test_tilesets_pass_cesiums_validator_and_every_glb_the_gltf_validator(stores, tmp_path, kind, codecs, command):
    if command == "assemble" and (kind, codecs[0]) != ("local", "ktx2"):
        pytest.skip("one tileset of the assemble job suffices: it writes them through the same code as export")
    store = tmp_path / "twin.zarr"
    shutil.copytree(stores[kind], store)
    out = tmp_path / "ts"
    origin = ["--origin", ORIGIN] if kind == "local" else []
    assert main([command, str(store), "--tileset", str(out), "--textures", codecs[0], "--meshes", codecs[1],
                 *origin]) == 0
    report = validate_3dtiles(out / "tileset.json")
    assert report["errors"] == 0 and not report["found"], report
    assert report["ktx2_unlisted"] == 0 or codecs[0] == "ktx2"
    ts = json.loads((out / "tileset.json").read_text())
    assert "extensionsUsed" not in ts  # glTF extensions are declared in the GLBs, not here
    glbs = sorted(out.rglob("*.glb"))
    assert glbs and not gltf_findings(glbs, ktx2=codecs[0] == "ktx2")
    if codecs[0] == "ktx2":
        sizes = [s for g in glbs for s in _ktx2_sizes(g)]
        assert sizes and all(w % 4 == 0 and h % 4 == 0 and min(w, h) >= 4 for w, h in sizes), sizes


# Debian's Blender 3.4 importer still says np.bool, which Debian's numpy 1.24 no longer has: the alias, restored
_BLENDER_SCRIPT = """
import bpy, json, sys
import numpy
numpy.bool = bool
path, out = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
lo, hi = [1e30] * 3, [-1e30] * 3
images, faces = [], 0
for ob in bpy.context.scene.objects:
    if ob.type != "MESH":
        continue
    faces += len(ob.data.polygons)
    for v in ob.data.vertices:
        w = ob.matrix_world @ v.co
        lo, hi = [min(a, b) for a, b in zip(lo, w)], [max(a, b) for a, b in zip(hi, w)]
    for slot in ob.material_slots:
        for node in (slot.material.node_tree.nodes if slot.material and slot.material.use_nodes else []):
            if node.type == "TEX_IMAGE" and node.image is not None:
                images.append([node.image.size[0], node.image.size[1]])
json.dump({"lo": lo, "hi": hi, "images": images, "faces": faces}, open(out, "w"))
"""


def _blender_import(glb: Path, tmp_path: Path) -> dict:
    script, out = tmp_path / "import.py", tmp_path / f"{glb.stem}.json"
    script.write_text(_BLENDER_SCRIPT)
    run = subprocess.run([BLENDER, "-b", "--factory-startup", "--python", str(script), "--", str(glb), str(out)],
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0 and out.exists(), (run.stdout + run.stderr)[-1500:]
    return json.loads(out.read_text())


def test_blender_imports_the_floor_and_a_tile_with_textures_at_metre_scale(stores, tmp_path):
    """Blender's glTF importer (Debian's blender, headless) takes the whole-floor GLB and a leaf of the JPEG tileset:
    z-up in Blender as in the world, metres, the map's extent within a centimetre, textured."""
    from parkingtwin.tiles.store import TileStore

    assert BLENDER, "Debian's blender is needed (./install.sh installs it)"
    store = tmp_path / "twin.zarr"
    shutil.copytree(stores["local"], store)
    assert main(["export", str(store), "--out", str(tmp_path / "floor.glb"), "--tileset", str(tmp_path / "ts"),
                 "--textures", "jpeg", "--meshes", "plain"]) == 0
    s = TileStore.open(store)
    g = s.geometry
    floor = _blender_import(tmp_path / "floor.glb", tmp_path)
    site = stores["local_site"]
    lo, hi = floor["lo"], floor["hi"]
    assert lo[2] == pytest.approx(-g.slab_m, abs=0.01) and hi[2] == pytest.approx(g.storey_height_m, abs=0.01)
    assert lo[:2] == pytest.approx(site[:2], abs=0.01) and hi[:2] == pytest.approx(site[2:], abs=0.01)
    assert floor["faces"] > 0 and floor["images"] and all(min(wh) > 1 for wh in floor["images"])
    ts = json.loads((tmp_path / "ts" / "tileset.json").read_text())
    leaf = ts["root"]
    while leaf.get("children"):
        leaf = leaf["children"][0]
    tile = _blender_import(tmp_path / "ts" / leaf["content"]["uri"], tmp_path)
    box = leaf["boundingVolume"]["box"]
    for axis in range(2):  # within the leaf's box, which is its tile square
        assert box[axis] - box[3 + 4 * axis] - 0.01 <= tile["lo"][axis] <= tile["hi"][axis]
        assert tile["hi"][axis] <= box[axis] + box[3 + 4 * axis] + 0.01
    assert tile["images"]
