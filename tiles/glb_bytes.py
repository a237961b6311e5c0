"""GLB containers at the byte level: the JSON and binary chunks apart and together again, buffer views replaced, and
the base-colour image of a named part swapped in place. A texture-only tile update is applied this way: the mesh
bytes stay as they are, only the changed images move (tens of microseconds, no mesh parsed).

A textured part's per-texel :class:`~parkingtwin.texels.TexelState` rides in its glTF mesh's ``extras`` under
:data:`STATE_EXTRA` (engines ignore extras): a grayscale PNG of the codes, texel for texel as the base-colour texture,
base64, with ``codes`` naming them. This module stays light (no mesh or tensor library): robots and dashboards use it.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct

import cv2
import numpy as np

from parkingtwin.texels import TexelState

from .grid import TileId, tile_key

__all__ = ["STATE_EXTRA", "STATE_SUFFIX", "decode_state", "encode_state", "glb_stamp", "image_mime", "join_glb",
           "part_images", "part_states", "replace_part_images", "replace_views", "split_glb", "state_extra",
           "state_part", "with_view_targets"]

STATE_EXTRA = "parkingtwin_texel_state"
STATE_SUFFIX = ".state"  # a texture update's key of a part's texel states: <part>.state
_CODES = {str(int(s)): s.name.lower() for s in TexelState}

_GLB_MAGIC, _JSON, _BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_MIME = {b"\xff\xd8\xff": "image/jpeg", b"\x89PNG": "image/png"}
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # glTF bufferView.target


def state_part(name: str) -> str:
    """The key of a part's texel-state image among a texture update's images: ``<part>.state``."""
    return name + STATE_SUFFIX


def encode_state(state: np.ndarray) -> bytes:
    """(H, W) uint8 TexelState codes as a grayscale PNG."""
    ok, png = cv2.imencode(".png", np.ascontiguousarray(state, np.uint8))
    if not ok:
        raise ValueError("the texel states could not be encoded as PNG")
    return png.tobytes()


def state_extra(png: bytes) -> dict:
    """A part's mesh extras entry for its texel-state PNG."""
    return {STATE_EXTRA: {"png_base64": base64.b64encode(png).decode("ascii"), "codes": _CODES}}


def decode_state(extra: dict) -> np.ndarray:
    """(H, W) uint8 codes from a mesh's ``extras[STATE_EXTRA]``; ValueError when it is not such an entry."""
    try:
        data = np.frombuffer(base64.b64decode(extra["png_base64"], validate=True), np.uint8)
    except (KeyError, TypeError, binascii.Error) as e:
        raise ValueError(f"not a texel-state image: {e}") from e
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data[:4].tobytes() == b"\x89PNG" else None
    if image is None or image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError("not a texel-state image: a grayscale 8-bit PNG is expected")
    return image


def glb_stamp(tile: TileId, version: int, frames: int) -> dict:
    """The scene extras a tile GLB carries: which tile, version and frames it shows."""
    return {"parkingtwin": {"tile": tile_key(tile), "version": int(version), "frames": int(frames)}}


def image_mime(data: bytes) -> str | None:
    """``image/jpeg`` or ``image/png`` from the bytes' signature, else None."""
    return next((m for sig, m in _MIME.items() if data[:len(sig)] == sig), None)


def split_glb(glb: bytes) -> tuple[dict, bytes]:
    """(the glTF JSON, the binary chunk); ValueError when ``glb`` is not a GLB."""
    if len(glb) < 20:
        raise ValueError("not a GLB: shorter than its header")
    magic, _, _ = struct.unpack_from("<III", glb)
    n, kind = struct.unpack_from("<II", glb, 12)
    if magic != _GLB_MAGIC or kind != _JSON or 20 + n > len(glb):
        raise ValueError("not a GLB")
    gltf = json.loads(glb[20:20 + n])
    at = 20 + n
    binary = b""
    if at + 8 <= len(glb):
        m, kind = struct.unpack_from("<II", glb, at)
        binary = glb[at + 8: at + 8 + m] if kind == _BIN else b""
    return gltf, binary


def join_glb(gltf: dict, binary: bytes) -> bytes:
    """The GLB of a glTF JSON and its binary chunk (both padded to 4 bytes)."""
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<II", len(text), _JSON) + text + struct.pack("<II", len(binary), _BIN) + binary
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(body)) + body


def with_view_targets(glb: bytes) -> bytes:
    """``glb`` with each buffer view that vertex attributes or indices read marked as such (``bufferView.target``,
    which trimesh leaves out): loaders then upload it to the GPU buffer it belongs in without guessing."""
    gltf, binary = split_glb(glb)
    views, accessors = gltf.get("bufferViews", []), gltf.get("accessors", [])
    for mesh in gltf.get("meshes", []):
        for prim in mesh.get("primitives", []):
            uses = [(a, ARRAY_BUFFER) for a in prim.get("attributes", {}).values()]
            uses += [(prim["indices"], ELEMENT_ARRAY_BUFFER)] if "indices" in prim else []
            for a, target in uses:
                if "bufferView" in accessors[a]:
                    views[accessors[a]["bufferView"]]["target"] = target
    return join_glb(gltf, binary)


def replace_views(gltf: dict, binary: bytes, data: dict[int, bytes]) -> bytes:
    """The binary chunk again with buffer view ``k`` holding ``data[k]`` (each view 4-byte aligned); ``gltf``'s
    views and buffer are updated in place to match."""
    views = gltf["bufferViews"]
    out = bytearray()
    for k, view in enumerate(views):
        chunk = data.get(k, binary[view.get("byteOffset", 0):][:view["byteLength"]])
        out += b"\0" * (-len(out) % 4)
        view["byteOffset"], view["byteLength"] = len(out), len(chunk)
        out += chunk
    gltf["buffers"] = [{"byteLength": len(out)}]
    return bytes(out)


def _part_image(gltf: dict) -> dict[str, int]:
    """Mesh name -> the image index of its first primitive's base-colour texture (textured parts only)."""
    out = {}
    for mesh in gltf.get("meshes", []):
        try:
            material = gltf["materials"][mesh["primitives"][0]["material"]]
            texture = gltf["textures"][material["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
            out[mesh["name"]] = texture["source"]
        except (KeyError, IndexError, TypeError):
            continue
    return out


def part_images(glb: bytes) -> dict[str, bytes]:
    """Each textured part's (mesh name's) base-colour image bytes, as embedded."""
    gltf, binary = split_glb(glb)
    views = gltf.get("bufferViews", [])
    out = {}
    for name, k in _part_image(gltf).items():
        view = views[gltf["images"][k]["bufferView"]]
        out[name] = binary[view.get("byteOffset", 0):][:view["byteLength"]]
    return out


def part_states(glb: bytes) -> dict[str, np.ndarray]:
    """Each textured part's (mesh name's) (H, W) uint8 texel states (:class:`parkingtwin.fusion.TexelState`), as its
    texture, from its mesh's extras (:data:`parkingtwin.tiles.export.STATE_EXTRA`); parts without them are left
    out."""
    gltf, _ = split_glb(glb)
    return {m["name"]: decode_state(m["extras"][STATE_EXTRA]) for m in gltf.get("meshes", [])
            if isinstance(m.get("extras"), dict) and STATE_EXTRA in m["extras"]}


def _put_states(gltf: dict, states: dict[str, bytes], check: bool = True) -> None:
    """Each named part's texel-state PNG (part name -> bytes) into its mesh's extras; ValueError names a part the
    GLB does not have, or (with ``check``) bytes that are not a texel-state image."""
    meshes = {m.get("name"): m for m in gltf.get("meshes", [])}
    for name, png in states.items():
        entry = state_extra(png)
        if check:
            decode_state(entry[STATE_EXTRA])  # raises on what is not one
        if name not in meshes:
            raise ValueError(f"part {name!r}: no part of that name in the GLB")
        mesh = meshes[name]
        mesh["extras"] = {**(mesh.get("extras") or {}), **entry}


def replace_part_images(glb: bytes, images: dict[str, bytes], scene_extras: dict | None = None,
                        check_states: bool = True) -> bytes:
    """``glb`` with the base-colour image of each named part replaced by ``images[name]`` (JPEG or PNG bytes), the
    texel states of those named ``<part>.state`` (:func:`parkingtwin.tiles.export.state_part`; PNG bytes) put into
    their mesh's extras, and ``scene_extras`` merged into the scene's extras (a tile's version and frames).
    ValueError names a part the GLB has no texture for, or an image that is neither JPEG nor PNG (or, with
    ``check_states``, texel states that do not decode as such: a bake's own :func:`encode_state` output need not,
    which saves decoding 800 x 800 PNGs on every live bake)."""
    gltf, binary = split_glb(glb)
    where = _part_image(gltf)
    states = {name: images[state_part(name)] for name in where if state_part(name) in images}
    _put_states(gltf, states, check_states)
    data = {}
    for name, image in images.items():
        if name in (state_part(k) for k in states):
            continue
        mime = image_mime(image)
        if name not in where or mime is None:
            raise ValueError(f"part {name!r}: " + ("no textured part of that name in the GLB" if name not in where
                                                   else "the image is neither JPEG nor PNG"))
        record = gltf["images"][where[name]]
        record["mimeType"] = mime
        data[record["bufferView"]] = image
    binary = replace_views(gltf, binary, data)
    if scene_extras:
        scene = gltf["scenes"][gltf.get("scene", 0)]
        scene["extras"] = {**scene.get("extras", {}), **scene_extras}
    return join_glb(gltf, binary)
