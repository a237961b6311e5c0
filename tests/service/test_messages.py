"""The frame codec: lossless round trip, and every malformed message rejected with a reason, never a crash."""

import cv2
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parkingtwin.camera import Intrinsics
from parkingtwin.service.messages import (
    FrameHeader,
    FrameLimits,
    Rejected,
    TileHeader,
    decode_frame,
    decode_tile,
    encode_frame,
    encode_tile,
    pack,
    patched_update,
)

K = Intrinsics.zed(64, 36)
RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 255, (36, 64, 3), dtype=np.uint8)
DEPTH = RNG.integers(0, 20000, (36, 64), dtype=np.uint16)
T = np.eye(4)
T[:3, 3] = (3.0, 4.0, 1.5)


def frame(**kw) -> bytes:
    return encode_frame(FrameHeader("site", "B1", "r1", 7), T, K, RGB, DEPTH, colour_codec="png", **kw)


def test_round_trip_is_lossless_with_png():
    m = decode_frame(frame())
    assert (m.site, m.floor, m.robot, m.seq) == ("site", "B1", "r1", 7)
    assert np.array_equal(m.rgb, RGB) and np.allclose(m.T_wc, T) and m.K == K
    assert np.array_equal(m.depth, DEPTH.astype(np.float32) / 1000)


def test_jpeg_is_close():
    m = decode_frame(encode_frame(FrameHeader("s", "f", "r", 0), T, K, RGB, DEPTH))
    assert m.rgb.shape == RGB.shape and np.array_equal(m.depth, DEPTH.astype(np.float32) / 1000)


def mutate(**fields) -> bytes:
    obj = msgpack.unpackb(frame(), raw=False)
    for k, v in fields.items():
        if v is KeyError:
            del obj[k]
        else:
            obj[k] = v
    return pack(obj)


BAD = [
    (b"", "not_msgpack"), (b"\xc1\xc1", "not_msgpack"), (frame()[:-10], "not_msgpack"), (pack([1, 2]), "not_a_map"),
    (mutate(schema="parkingtwin.frame/9"), "schema"), (mutate(seq=KeyError), "missing_field"),
    (mutate(seq="7"), "bad_type"), (mutate(seq=-1), "bad_type"), (mutate(robot="../etc"), "bad_type"),
    (mutate(T_wc=[float("nan")] * 16), "bad_pose"), (mutate(T_wc=[1.0] * 16), "bad_pose"),
    (mutate(T_wc=[float("inf")] + [0.0] * 15), "bad_pose"), (mutate(T_wc=[0.0] * 15), "bad_type"),
    (mutate(K=[0.0, 1.0, 2.0, 3.0]), "bad_intrinsics"), (mutate(width=100000, height=100000), "oversize"),
    (mutate(width=32), "size_mismatch"), (mutate(colour=b"\x89PNG garbage"), "bad_colour"),
    (mutate(depth=b"\x00" * 8), "bad_depth"), (mutate(depth_codec="lzma"), "bad_depth"),
    (mutate(depth_scale=float("nan")), "bad_depth"), (mutate(width=True), "bad_type"),
]


@pytest.mark.parametrize("data,reason", BAD, ids=[r for _, r in BAD])
def test_bad_messages_have_reasons(data, reason):
    with pytest.raises(Rejected) as e:
        decode_frame(data)
    assert e.value.reason == reason


def test_size_limits():
    with pytest.raises(Rejected) as e:
        decode_frame(frame(), FrameLimits(max_pixels=100))
    assert e.value.reason == "oversize"
    with pytest.raises(Rejected) as e:
        decode_frame(frame(), FrameLimits(max_bytes=1000))
    assert e.value.reason == "oversize"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_random_bytes_never_crash(data):
    with pytest.raises(Rejected):
        decode_frame(data)


FIELDS = ["schema", "site", "floor", "robot", "seq", "stamp_ns", "T_wc", "K", "width", "height", "colour", "depth",
          "depth_codec", "depth_scale"]
VALUES = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                   st.text(max_size=20), st.binary(max_size=64), st.lists(st.floats(), max_size=20),
                   st.dictionaries(st.text(max_size=5), st.integers(-2**63, 2**63 - 1), max_size=3))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(FIELDS), VALUES, max_size=6), st.integers(0, 3000))
def test_wrong_fields_and_truncation_are_rejected(fields, cut):
    obj = msgpack.unpackb(frame(), raw=False)
    obj.update(fields)
    data = pack(obj)
    data = data[:cut] if cut < len(data) else data
    try:
        m = decode_frame(data)
    except Rejected as exc:
        assert exc.reason
        return
    assert m.rgb.shape == (m.K.height, m.K.width, 3) and np.isfinite(m.T_wc).all()


def test_tile_update_and_tombstone():
    u = decode_tile(encode_tile(TileHeader("s", "f", "1_2", 3, 10, (16, 32, 32, 48)), b"glTF" + b"\0" * 8))
    assert (u["tile"], u["version"], u["removed"]) == ("1_2", 3, False)
    assert decode_tile(encode_tile(TileHeader("s", "f", "1_2", 4, 10, (16, 32, 32, 48)), None))["removed"]
    with pytest.raises(Rejected):
        decode_tile(encode_tile(TileHeader("s", "f", "1_2", 3, 10, (0, 0, 1, 1)), b"not a glb"))


def test_texture_only_updates_patch_the_version_they_name():
    import trimesh
    from PIL import Image

    from parkingtwin.tiles.export import encode_texture, scene_glb
    from parkingtwin.tiles.glb_bytes import part_images

    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(uv=box.vertices[:, :2] + 0.5, material=trimesh.visual.material.
                                               PBRMaterial(baseColorTexture=Image.new("RGB", (4, 4))))
    box.metadata["name"] = "1_2_floor"
    known = decode_tile(encode_tile(TileHeader("s", "f", "1_2", 3, 10, (16, 32, 32, 48)), scene_glb([box])))
    jpeg = encode_texture(np.full((4, 4, 3), 90, np.uint8), "jpeg")
    header = TileHeader("s", "f", "1_2", 5, 12, (16, 32, 32, 48))
    u = decode_tile(encode_tile(header, None, textures={"1_2_floor": jpeg}, base=3))
    assert u["removed"] is False and u["glb"] is None and u["base"] == 3
    whole = patched_update(known, u)
    assert whole["version"] == 5 and "textures" not in whole and part_images(whole["glb"]) == {"1_2_floor": jpeg}
    assert patched_update({**known, "version": 4}, u) is None  # it patches a version this client missed: ask
    assert patched_update(known, {**u, "textures": {"9_9_floor": jpeg}}) is None  # a part the GLB does not have
    for bad in ({"textures": {"1_2_floor": b"GIF89a"}}, {"base": 5}, {"base": 0}, {"removed": True},
                {"textures": {f"p{k}": jpeg for k in range(9)}}, {"textures": {"../x": jpeg}}, {"textures": [jpeg]}):
        header = TileHeader("s", "f", "1_2", 5, 12, (0, 0, 1, 1))
        obj = msgpack.unpackb(encode_tile(header, None, textures={"a": jpeg}, base=3))
        obj.update(bad)
        with pytest.raises(Rejected):
            decode_tile(pack(obj))


@pytest.mark.parametrize("codec", ["jpeg", "png"])
def test_a_truncated_colour_image_is_bad_colour_not_grey(codec):
    # libjpeg decodes a JPEG cut short (its header intact) and fills the rest with grey: it must not be fused
    obj = msgpack.unpackb(encode_frame(FrameHeader("s", "f", "r", 0), T, K, RGB, DEPTH, colour_codec=codec))
    obj["colour"] = obj["colour"][: len(obj["colour"]) * 2 // 3]
    with pytest.raises(Rejected) as err:
        decode_frame(pack(obj))
    assert err.value.reason == "bad_colour" and "truncated" in str(err.value)


@pytest.mark.parametrize("share", [0.3, 0.8])
def test_a_jpeg_cut_short_with_its_end_marker_is_bad_colour(share):
    """A JPEG whose scan data stops early but that still ends with its end marker (a writer cut off and closed):
    libjpeg only warns, OpenCV and PIL fill the rest with grey; the strict decoder refuses it."""
    obj = msgpack.unpackb(encode_frame(FrameHeader("s", "f", "r", 0), T, K, RGB, DEPTH, colour_codec="jpeg"))
    whole = obj["colour"]
    keep = int(len(whole) * share)
    assert cv2.imdecode(np.frombuffer(whole[:keep] + b"\xff\xd9", np.uint8), cv2.IMREAD_COLOR) is not None
    obj["colour"] = whole[:keep] + b"\xff\xd9"
    with pytest.raises(Rejected) as err:
        decode_frame(pack(obj))
    assert err.value.reason == "bad_colour" and "corrupt JPEG" in str(err.value)
    obj["colour"] = whole
    assert decode_frame(pack(obj)).rgb.shape == RGB.shape  # the whole image still decodes


def test_a_camera_with_an_absurd_focal_length_is_refused():
    for fx in (1e-6, 1e9):
        obj = msgpack.unpackb(frame())
        obj["K"] = [fx, fx, 32.0, 18.0]
        with pytest.raises(Rejected) as err:
            decode_frame(pack(obj))
        assert err.value.reason == "bad_intrinsics" and "field of view" in str(err.value)


def test_update_refusal_rules():
    from parkingtwin.service.messages import update_refusal

    known = {"version": 5, "worker": "w1"}
    upd = lambda **kw: {"version": 6, "worker": "w1", "removed": False, **kw}  # noqa: E731
    assert update_refusal(None, upd(worker="anyone")) is None  # the first one is taken on trust
    assert update_refusal(known, upd()) is None
    assert update_refusal(known, upd(version=5)) == "stale" and update_refusal(known, upd(version=2)) == "stale"
    assert update_refusal(known, upd(worker="w2")) == "foreign_worker"
    assert update_refusal(known, upd(version=5 + 100_001)) == "version_jump"
    assert update_refusal(known, upd(version=5, removed=True)) is None  # the owner's tombstone at its version
    assert update_refusal(known, upd(removed=True, worker="w2")) == "foreign_worker"
    # a takeover: w1's liveliness token is gone, so w2's update is taken, even at a lower version
    assert update_refusal(known, upd(worker="w2", version=3), alive={"w2"}) is None
    assert update_refusal(known, upd(worker="w2"), alive={"w1", "w2"}) == "foreign_worker"


def test_a_frame_may_say_its_exposure_and_a_hostile_one_is_refused():
    assert decode_frame(frame()).exposure_ev is None  # not said: the worker estimates it
    assert decode_frame(frame(exposure_ev=-1.25)).exposure_ev == -1.25
    for bad in (float("nan"), float("inf"), 21.0, "1.0", True):
        obj = msgpack.unpackb(frame())
        obj["exposure_ev"] = bad
        with pytest.raises(Rejected) as err:
            decode_frame(pack(obj))
        assert err.value.reason == "bad_type" and "exposure_ev" in str(err.value)
