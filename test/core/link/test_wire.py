"""The compact wire format: descriptors and geometry round trip within their bounds, malformed
payloads are rejected with a reason (and counted by the server), the HMAC covers the encoding."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import zstandard

from automerge_core.errors import ConfigError
from automerge_core.geometry import make_T
from automerge_core.link.auth import descriptor_tag, verify_tag
from automerge_core.link.validate import KeyframeLimits, Rejection, check_keyframe
from automerge_core.link.wire import (
    DESCRIPTOR_FLOAT16,
    DESCRIPTOR_FLOAT32,
    DESCRIPTOR_INT4,
    DESCRIPTOR_INT8,
    GEOMETRY_INT16_ZSTD,
    GEOMETRY_POINTCLOUD2,
    WireConfig,
    WireRangeError,
    decode_descriptor,
    decode_geometry,
    encode_descriptor,
    encode_geometry,
    pack_geometry,
    unpack_geometry,
)
from automerge_core.types import Keyframe


def _unit(dim: int = 325, seed: int = 0, positive: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = np.abs(rng.normal(size=dim)) if positive else rng.normal(size=dim)
    return (v / np.linalg.norm(v)).astype(np.float32)


def _submap(n: int = 8000, seed: int = 0) -> np.ndarray:
    """Voxel centroids of a 50 m sub-map, ordered by voxel key, as the agent sends them."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 12, n)].astype(np.float32)
    return pts[np.lexsort(np.floor(pts).T[::-1])]


@pytest.mark.parametrize("encoding,size", [("float32", 0), ("float16", 2 * 325), ("int8", 8 + 325),
                                           ("int4", 8 + 163)])
def test_descriptor_round_trip(encoding, size):
    for positive in (False, True):  # the BEV spectrum's entries are all >= 0
        v = _unit(positive=positive)
        code, values, payload = encode_descriptor(v, encoding)
        assert len(payload) == size and (values.size == 325) == (encoding == "float32")
        back = decode_descriptor(code, values, payload, 325)
        assert back.dtype == np.float32 and back.shape == (325,)
        assert abs(float(np.linalg.norm(back)) - 1.0) < 1e-6
        tol = {"float32": 0.0, "float16": 2e-4, "int8": 2e-3, "int4": 3e-2}[encoding]
        assert np.max(np.abs(back - v)) <= tol
        assert float(back @ v) > 1 - {"float32": 1e-6, "float16": 1e-6, "int8": 1e-4, "int4": 1e-2}[encoding]  # cosine
    one_hot = np.zeros(325, np.float32)
    one_hot[0] = 1.0  # the BEV spectrum's empty view: kept exactly
    for encoding in ("float16", "int8", "int4"):
        assert np.array_equal(decode_descriptor(*encode_descriptor(one_hot, encoding), 325), one_hot)


def test_int4_packs_two_square_root_codes_per_byte():
    """The layout the .msg documents: codes of sign(v) sqrt(|v|) spanning its min..max, the low
    nibble first, an odd dim padded with a zero nibble."""
    v = np.array([0.0, 0.25, 0.64], np.float32)
    v /= np.linalg.norm(v)  # sqrt: 0, 0.603, 0.965; offset 0.4825, scale 0.0689
    code, _, payload = encode_descriptor(v, "int4")
    assert code == DESCRIPTOR_INT4 and len(payload) == 8 + 2
    offset, scale = struct.unpack_from("<ff", payload)
    u = np.sqrt(v)
    assert offset == pytest.approx(0.5 * (u[0] + u[2])) and scale == pytest.approx((u[2] - u[0]) / 14)
    # codes -7, 2, 7: byte 0 = (2 << 4) | (-7 & 0xF), byte 1 = (pad 0 << 4) | 7
    assert payload[8:] == bytes([0x29, 0x07])
    w = offset + scale * np.array([-7, 2, 7], np.float32)
    np.testing.assert_allclose(decode_descriptor(code, [], payload, 3), w * w / np.linalg.norm(w * w), rtol=1e-6)
    for dim in (1, 2, 7, 256, 325):  # odd and even lengths round trip
        r = _unit(dim, seed=dim)
        assert float(decode_descriptor(*encode_descriptor(r, "int4"), dim) @ r) > 0.98


def test_malformed_descriptor_payloads_are_rejected_with_their_reason():
    v = _unit()
    _, _, f16 = encode_descriptor(v, "float16")
    _, _, i8 = encode_descriptor(v, "int8")
    _, _, i4 = encode_descriptor(v, "int4")
    _, _, i4_odd = encode_descriptor(_unit(7), "int4")
    cases = [
        ("bad_encoding", (7, [], f16, 325)),
        ("bad_payload", (DESCRIPTOR_FLOAT16, [], f16[:-2], 325)),  # one entry short
        ("bad_payload", (DESCRIPTOR_FLOAT16, [], f16, 324)),  # dim disagrees
        ("bad_payload", (DESCRIPTOR_FLOAT16, v, f16, 325)),  # values in both fields
        ("bad_payload", (DESCRIPTOR_FLOAT32, v, f16, 325)),
        ("bad_payload", (DESCRIPTOR_INT8, [], i8[:-1], 325)),
        ("bad_payload", (DESCRIPTOR_INT8, [], struct.pack("<ff", 0.0, float("nan")) + i8[8:], 325)),
        ("bad_payload", (DESCRIPTOR_INT8, [], struct.pack("<ff", 0.0, -0.01) + i8[8:], 325)),
        ("nan_descriptor", (DESCRIPTOR_FLOAT16, [], np.full(325, np.inf, "<f2").tobytes(), 325)),
        ("zero_descriptor", (DESCRIPTOR_FLOAT16, [], bytes(650), 325)),
        ("not_unit_descriptor", (DESCRIPTOR_FLOAT16, [], (2 * v).astype("<f2").tobytes(), 325)),
        ("bad_payload", (DESCRIPTOR_INT8, [], struct.pack("<ff", 0.0, 0.01) + i8[8:], 325)),  # scale > 1/127
        ("bad_payload", (DESCRIPTOR_INT8, [], struct.pack("<ff", 1.5, 0.001) + i8[8:], 325)),
        ("not_unit_descriptor", (DESCRIPTOR_INT8, [], struct.pack("<ff", 0.0, 0.0078) + bytes([100]) * 325, 325)),
        ("oversized_descriptor", (DESCRIPTOR_FLOAT16, [], b"", 2**20)),
        ("bad_payload", (DESCRIPTOR_INT4, [], i4[:-1], 325)),  # one byte short
        ("bad_payload", (DESCRIPTOR_INT4, [], i4, 327)),  # dim disagrees (164 bytes of codes)
        ("bad_payload", (DESCRIPTOR_INT4, [], struct.pack("<ff", 0.0, 0.2) + i4[8:], 325)),  # scale > 1/7
        ("bad_payload", (DESCRIPTOR_INT4, [], struct.pack("<ff", float("nan"), 0.1) + i4[8:], 325)),
        ("bad_payload", (DESCRIPTOR_INT4, [], i4[:8] + bytes([0x88]) + i4[9:], 325)),  # code -8
        ("bad_payload", (DESCRIPTOR_INT4, [], i4_odd[:-1] + bytes([i4_odd[-1] | 0x30]), 7)),  # pad nibble
        ("not_unit_descriptor",  # every code +7: u = 0.99, far from a unit vector's entries
         (DESCRIPTOR_INT4, [], struct.pack("<ff", 0.5, 0.07) + bytes([0x77]) * 162 + bytes([0x07]), 325)),
    ]
    for reason, args in cases:
        with pytest.raises(Rejection) as exc:
            decode_descriptor(*args)
        assert exc.value.reason == reason, (reason, exc.value)


def test_float16_descriptors_pass_the_servers_checks_as_float32():
    v = _unit(64)
    kf = Keyframe("robot1", 0, 10**9, make_T(), 0.0, decode_descriptor(*encode_descriptor(v, "float16"), 64),
                  "bev_spectrum", 0.0)
    clean = check_keyframe(kf, KeyframeLimits(), model="bev_spectrum", dim=64)
    assert clean.descriptor.dtype == np.float32 and np.max(np.abs(clean.descriptor - v)) < 1e-4


def test_geometry_round_trip_within_half_a_step():
    pts = _submap()
    for resolution in (0.01, 0.05):
        payload = encode_geometry(pts, resolution)
        back = decode_geometry(payload)
        assert back.shape == pts.shape and back.dtype == np.float32
        # half a step per axis, plus float32 rounding of coordinates up to 50 m
        assert np.max(np.abs(back.astype(np.float64) - pts)) <= resolution / 2 + 1e-5
    assert len(encode_geometry(pts, 0.01)) < 6 * len(pts)  # better than bare int16, against 12 bytes of float32
    # offset sub-maps (the origin is per sub-map) and the widest span int16 holds
    far = pts + np.float32([300.0, -250.0, 40.0])
    assert np.max(np.abs(decode_geometry(encode_geometry(far, 0.01)) - far)) <= 0.005 + 3e-5
    wide = np.array([[-327.0, 0.0, 0.0], [327.0, 1.0, -1.0]], np.float32)
    assert np.max(np.abs(decode_geometry(encode_geometry(wide, 0.01)) - wide)) <= 0.005 + 3e-5
    assert decode_geometry(encode_geometry(np.zeros((0, 3)))).shape == (0, 3)


def test_geometry_beyond_int16_is_refused_and_sent_as_pointcloud2():
    wide = np.array([[-400.0, 0.0, 0.0], [400.0, 0.0, 0.0]])
    with pytest.raises(WireRangeError):
        encode_geometry(wide, 0.01)
    with pytest.raises(WireRangeError):
        encode_geometry(np.array([[np.nan, 0.0, 0.0]]), 0.01)
    assert pack_geometry(wide, WireConfig(geometry_resolution_m=0.01)) == (GEOMETRY_POINTCLOUD2, b"")  # falls back
    assert pack_geometry(wide, WireConfig(geometry_resolution_m=0.05))[0] == GEOMETRY_INT16_ZSTD  # 3.3 km span
    half_span_m = 0.6 * 65534 * WireConfig().geometry_resolution_m  # 1.2 times what int16 spans at the default step
    wider = np.array([[-half_span_m, 0.0, 0.0], [half_span_m, 0.0, 0.0]])
    assert pack_geometry(wider, WireConfig()) == (GEOMETRY_POINTCLOUD2, b"")  # beyond the default's 6.5 km
    assert pack_geometry(_submap(10), WireConfig(geometry_encoding="pointcloud2")) == (GEOMETRY_POINTCLOUD2, b"")


def test_malformed_geometry_payloads_are_rejected_with_their_reason():
    pts = _submap(500)
    good = encode_geometry(pts)
    header, body = good[:20], good[20:]
    raw = zstandard.ZstdDecompressor().decompress(body)
    no_size = zstandard.ZstdCompressor(write_content_size=False).compress(raw)
    cases = [
        ("bad_geometry_payload", good[:10]),  # short header
        ("bad_geometry_payload", good[:-3]),  # truncated frame
        ("bad_geometry_payload", good + b"\0"),  # trailing bytes
        ("bad_geometry_payload", header + b"not zstd at all"),
        ("bad_geometry_payload", header + no_size),  # no content size: would need a guess
        ("bad_geometry_payload", struct.pack("<If3i", 501, 0.01, 0, 0, 0) + body),  # count disagrees
        ("bad_geometry_payload", struct.pack("<If3i", 500, 0.0, 0, 0, 0) + body),
        ("bad_geometry_payload", struct.pack("<If3i", 500, float("nan"), 0, 0, 0) + body),
        ("oversized_geometry", struct.pack("<If3i", 2**31, 0.01, 0, 0, 0) + body),  # before decompressing
        # a bomb: a tiny frame announcing 6 MB for a sub-map of 100 points
        ("bad_geometry_payload", struct.pack("<If3i", 100, 0.01, 0, 0, 0)
         + zstandard.ZstdCompressor().compress(bytes(6_000_000))),
    ]
    for reason, payload in cases:
        with pytest.raises(Rejection) as exc:
            decode_geometry(payload)
        assert exc.value.reason == reason, (reason, exc.value)
    with pytest.raises(Rejection, match="bad_encoding"):
        unpack_geometry(9, 0, good)
    with pytest.raises(Rejection, match="bad_payload"):
        unpack_geometry(GEOMETRY_INT16_ZSTD, 500, good)  # points in the cloud as well
    with pytest.raises(Rejection, match="bad_payload"):
        unpack_geometry(GEOMETRY_POINTCLOUD2, 500, good)
    assert unpack_geometry(GEOMETRY_POINTCLOUD2, 500, b"") is None  # the caller decodes the cloud


def test_hmac_covers_the_encoding_and_payload_and_float32_signs_as_before():
    key = bytes(range(32))
    v = _unit(64)
    base = {"agent_id": "robot1", "segment_id": "robot1", "index": 3, "stamp_ns": 10**9,
            "pose": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), "distance_m": 15.0, "model": "bev_spectrum",
            "yaw_hint_rad": 0.1}
    v1 = descriptor_tag(key, **base, descriptor=v)
    # the float32 encoding with an empty payload is the v1 encoding: old tags still verify
    assert descriptor_tag(key, **base, descriptor=v, descriptor_encoding=0, descriptor_payload=b"") == v1
    code, values, payload = encode_descriptor(v, "float16")
    fields = {**base, "descriptor": values, "descriptor_encoding": code, "descriptor_payload": payload}
    tag = descriptor_tag(key, **fields)
    assert tag != v1 and verify_tag(key, tag, **fields)
    flipped = bytearray(payload)
    flipped[5] ^= 1
    for change in ({"descriptor_payload": bytes(flipped)}, {"descriptor_payload": payload[:-2]},
                   {"descriptor_encoding": DESCRIPTOR_INT8}, {"descriptor_encoding": 0, "descriptor_payload": b""}):
        assert not verify_tag(key, tag, **{**fields, **change}), change
    assert not verify_tag(key, tag, **{**fields, "descriptor_encoding": 300})  # malformed: False, no raise


def test_wire_config_is_checked():
    WireConfig().validate()
    for bad in ({"descriptor_encoding": "float8"}, {"geometry_encoding": "png"}, {"geometry_resolution_m": 0.0},
                {"geometry_resolution_m": 2.0}, {"zstd_level": 0}):
        with pytest.raises(ConfigError):
            WireConfig(**bad).validate()
