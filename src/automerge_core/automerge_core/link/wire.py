"""The compact wire format of descriptors and keyframe geometry (encode on the agent, decode on the server).

What an agent sends per kilometre is about 200 descriptors and the few sub-maps the
server asks for. In the first format (encoding 0 of both messages, still accepted)
a descriptor was ``dim`` float32 values and a sub-map a float32 x, y, z PointCloud2
(12 bytes per point, about 96 kB for the 8,000 points of ``submap.wire_max_points``).
The compact format keeps what the server needs and drops the rest:

Descriptors (``SubmapDescriptor.descriptor_encoding``; the payload in ``descriptor_payload``)
    ``DESCRIPTOR_FLOAT32`` (0)  ``descriptor[]`` holds ``dim`` float32 values, the payload is
                                empty (the format before encodings existed).
    ``DESCRIPTOR_FLOAT16`` (1)  ``dim`` little-endian IEEE 754 half floats (2 bytes each). A unit
                                vector's entries lie in [-1, 1], where float16 keeps 11
                                significant bits: a relative error of at most 2**-11 per entry.
    ``DESCRIPTOR_INT8`` (2)     ``<f offset``, ``<f scale``, then ``dim`` int8 codes; entry
                                ``i`` is ``offset + scale * code[i]`` (codes -127..127 span
                                the vector's own min..max). 1 byte per entry plus 8.
    ``DESCRIPTOR_INT4`` (3)     ``<f offset``, ``<f scale``, then ``ceil(dim / 2)`` bytes of
                                4-bit codes -7..7 (two's complement nibbles: entry ``2k`` in
                                the low nibble of byte ``k``, ``2k + 1`` in the high one; an
                                odd ``dim`` pads with a zero nibble). The codes quantize the
                                square root: with ``u = offset + scale * code[i]``, entry
                                ``i`` is ``u * |u|`` (the codes span the min..max of
                                ``sign(v) * sqrt(|v|)``). Half a byte per entry plus 8. The
                                companding gives the many small entries of a spectrum finer
                                steps than its few large ones: on five simulated cities top-1
                                place recall moved by 0.000 to +0.007 against float32, where
                                linear 4-bit codes lost up to 0.006 (docs/results.md).

    The decoded values are float32, as the server compares them (cosine). A quantized vector
    is no longer exactly unit: its norm must be 1 within ``unit_tolerance`` plus the
    quantization's own bound (``sqrt(dim)`` times half a step), then it is divided by its
    norm, so :func:`automerge_core.link.validate.check_keyframe` sees a unit vector.

Keyframe geometry (``KeyframeGeometry.encoding``; the payload in ``payload``, ``points`` left empty)
    ``GEOMETRY_POINTCLOUD2`` (0) float32 x, y, z in ``points`` (the format before encodings).
    ``GEOMETRY_INT16_ZSTD`` (1)  the points quantized to ``resolution_m`` in the keyframe
                                (sub-map) frame around a per-sub-map origin, as int16 per axis,
                                then compressed. Payload: a 20-byte header ``<I count``,
                                ``<f resolution_m``, ``<3i origin`` (in units of
                                resolution_m), then one zstd frame of ``6 * count`` bytes: per
                                axis, the differences of consecutive points' int16 codes
                                (modulo 2**16, zigzag-coded), split into a low-byte plane and a
                                high-byte plane. Point ``k`` is ``(origin + code_k) * resolution_m``;
                                the point order is kept.

    Why this shape (bench/wire_bytes.py measures each step on real sub-maps): the agent's
    sub-maps are voxel centroids ordered by voxel key, so consecutive points are close and
    their differences small; the byte planes put the (mostly zero) high bytes together. At
    1 cm: 3.1 bytes per point (zstd level 3) against 12 for float32, 3.6 without the
    differences, 5.4 with neither; lz4 3.8. What is left is mostly the points' place inside
    their voxels, which is close to uniform (its order-0 entropy alone is 2.4 bytes per
    point at 1 cm), so no codec gains much more at a given step; the step is what sets the
    size (:class:`WireConfig`: 10 cm by default, 1.8 bytes per point). Quantizing to 10 cm
    moves a point by at most 5 cm per axis, far below the 1 m voxels the sub-map was
    downsampled to and the registration's correspondence distances. A sub-map wider than
    65,534 resolution steps along an axis (6.5 km at 10 cm, 655 m at 1 cm, where sub-maps
    have a 50 m radius) does not fit int16:
    :func:`encode_geometry` raises :class:`WireRangeError` and the agent sends that one
    keyframe as a PointCloud2.

Decoding takes nothing on trust: a payload of the wrong length, an unknown encoding, a zstd
frame that does not hold exactly what its header announces (or announces more than
``max_points``) raises :class:`automerge_core.link.validate.Rejection` with a reason the server
counts (``bad_encoding``, ``bad_payload``, ``bad_geometry_payload``, ``oversized_geometry``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace

import numpy as np
import zstandard

from automerge_core.errors import ConfigError
from automerge_core.link.validate import KeyframeLimits, Rejection
from automerge_core.types import Keyframe

__all__ = [
    "WireConfig",
    "WireRangeError",
    "DESCRIPTOR_FLOAT32",
    "DESCRIPTOR_FLOAT16",
    "DESCRIPTOR_INT8",
    "DESCRIPTOR_INT4",
    "DESCRIPTOR_ENCODINGS",
    "GEOMETRY_POINTCLOUD2",
    "GEOMETRY_INT16_ZSTD",
    "GEOMETRY_ENCODINGS",
    "encode_descriptor",
    "decode_descriptor",
    "encode_geometry",
    "decode_geometry",
    "pack_geometry",
    "unpack_geometry",
    "received_descriptor",
    "received_geometry",
    "as_received",
]

DESCRIPTOR_FLOAT32 = 0
DESCRIPTOR_FLOAT16 = 1
DESCRIPTOR_INT8 = 2
DESCRIPTOR_INT4 = 3
DESCRIPTOR_ENCODINGS = {"float32": DESCRIPTOR_FLOAT32, "float16": DESCRIPTOR_FLOAT16, "int8": DESCRIPTOR_INT8,
                        "int4": DESCRIPTOR_INT4}

GEOMETRY_POINTCLOUD2 = 0
GEOMETRY_INT16_ZSTD = 1
GEOMETRY_ENCODINGS = {"pointcloud2": GEOMETRY_POINTCLOUD2, "int16_zstd": GEOMETRY_INT16_ZSTD}

_GEOMETRY_HEADER = struct.Struct("<If3i")  # count, resolution_m, origin (3 x int32, resolution units)
_INT8_HEADER = struct.Struct("<ff")  # offset, scale
_INT16_MAX = 32767
_MAX_INT8_SCALE = (1.0 + 1e-6) / 127.0
_MAX_INT4_SCALE = (1.0 + 1e-6) / 7.0  # sqrt(|v|) of a unit vector spans at most [-1, 1]: 14 steps
_LIMITS = KeyframeLimits()  # the server's defaults
# A resolution the decoder accepts [m]: finer than 0.1 mm or coarser than 1 m is no sub-map of ours.
_MIN_RESOLUTION_M, _MAX_RESOLUTION_M = 1e-4, 1.0


class WireRangeError(ValueError):
    """The points do not fit the compact geometry encoding (a sub-map too wide for int16)."""


@dataclass
class WireConfig:
    """What an agent puts on the wire (the server decodes every encoding, old and new).

    descriptor_encoding: "int8" (the default: 1 byte per entry and 8 for offset and scale;
        top-1 place recall unchanged on the held-out demo city, docs/results.md), "int4"
        (half a byte per entry, square-root companded), "float16" (2 bytes per entry), or
        "float32" (4 bytes per entry: the format before encodings). With the BEV spectrum's
        325 entries every 5 m: 67, 34, 131 and 262 bytes per metre.
    geometry_encoding: "int16_zstd" (the default: points quantized to geometry_resolution_m,
        about 1.8 bytes per point at 10 cm) or "pointcloud2" (float32 x, y, z: 12 bytes per point).
    geometry_resolution_m: quantization step of the geometry [m]; a point moves by at most
        half of it per axis. 10 cm (5 cm at most, 2.9 cm RMS per axis) is about a LiDAR's own
        range noise (a VLP-16's +-3 cm), a tenth of the 1 m voxels of the sent sub-maps and
        a twelfth of the registration's finest correspondence distance (0.6 m), and it thins
        nothing (the fitness test counts neighbours within that distance: fewer points would
        change verdicts, a coarser step does not). Each halving of the step saves about 3
        bits per point: 3.1 bytes at 1 cm, 2.7 at 2 cm, 2.2 at 5 cm, 1.8 at 10 cm, 1.4 at
        20 cm. On five simulated cities every step up to 20 cm left the clusters and closures
        as they were at 1 cm; the merged ATE moved by -0.1 to +2.4 % against float32 at 10 cm
        and -2.1 to +1.3 % at 20 cm (docs/results.md, Wire format). 20 cm would put the
        wire's error at three times the sensor's; 10 cm keeps it at the sensor's.
    zstd_level: zstd compression level (1-22) of the geometry. Level 3 takes 0.5 ms per
        8,000-point sub-map; 19 saves 2 % more for 10 ms.
    """

    descriptor_encoding: str = "int8"
    geometry_encoding: str = "int16_zstd"
    geometry_resolution_m: float = 0.1
    zstd_level: int = 3

    def validate(self) -> None:
        if self.descriptor_encoding not in DESCRIPTOR_ENCODINGS:
            raise ConfigError(f"wire.descriptor_encoding must be one of {', '.join(DESCRIPTOR_ENCODINGS)}, "
                              f"not {self.descriptor_encoding!r}")
        if self.geometry_encoding not in GEOMETRY_ENCODINGS:
            raise ConfigError(f"wire.geometry_encoding must be one of {', '.join(GEOMETRY_ENCODINGS)}, "
                              f"not {self.geometry_encoding!r}")
        if not _MIN_RESOLUTION_M <= self.geometry_resolution_m <= _MAX_RESOLUTION_M:
            raise ConfigError(f"wire.geometry_resolution_m must be in [{_MIN_RESOLUTION_M}, {_MAX_RESOLUTION_M}] m")
        if not 1 <= self.zstd_level <= 22:
            raise ConfigError("wire.zstd_level must be in [1, 22]")


# -- descriptors ---------------------------------------------------------------


def encode_descriptor(descriptor: np.ndarray, encoding: str = "int8") -> tuple[int, np.ndarray, bytes]:
    """(encoding code, float32 values for ``descriptor[]``, payload bytes) of a unit descriptor.

    float32: the values go into ``descriptor[]`` and the payload is empty; the other
    encodings leave ``descriptor[]`` empty. ValueError for an unknown encoding or a vector
    with non-finite entries (the agent computes finite unit vectors; anything else is a bug).
    """
    code = DESCRIPTOR_ENCODINGS.get(encoding)
    if code is None:
        raise ValueError(f"unknown descriptor encoding {encoding!r}")
    v = np.ascontiguousarray(descriptor, dtype=np.float32).ravel()
    if not np.all(np.isfinite(v)):
        raise ValueError("descriptor has non-finite entries")
    empty = np.zeros(0, np.float32)
    if code == DESCRIPTOR_FLOAT32:
        return code, v, b""
    if code == DESCRIPTOR_FLOAT16:
        return code, empty, v.astype("<f2").tobytes()
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 0.0)
    offset = np.float32(0.5 * (lo + hi))
    scale = np.float32((hi - lo) / 254.0) if hi > lo else np.float32(1.0)
    if code == DESCRIPTOR_INT8:
        codes = np.clip(np.rint((v - offset) / scale), -127, 127).astype(np.int8)
        return code, empty, _INT8_HEADER.pack(float(offset), float(scale)) + codes.tobytes()
    u = np.sign(v) * np.sqrt(np.abs(v))  # int4: the codes quantize the square root
    lo, hi = (float(u.min()), float(u.max())) if u.size else (0.0, 0.0)
    offset = np.float32(0.5 * (lo + hi))
    scale = np.float32((hi - lo) / 14.0) if hi > lo else np.float32(1.0 / 7.0)
    nibbles = (np.clip(np.rint((u - offset) / scale), -7, 7).astype(np.int8) & 0xF).astype(np.uint8)
    if nibbles.size % 2:
        nibbles = np.append(nibbles, np.uint8(0))
    packed = nibbles[0::2] | (nibbles[1::2] << 4)
    return code, empty, _INT8_HEADER.pack(float(offset), float(scale)) + packed.astype(np.uint8).tobytes()


def _offset_and_scale(data: bytes, name: str, max_scale: float, max_label: str) -> tuple[float, float]:
    """The (offset, scale) header of an int8 or int4 payload, checked: a unit vector's entries
    lie in [-1, 1], so |offset| <= 1 and 0 < scale <= ``max_scale`` (``max_label``)."""
    offset, scale = _INT8_HEADER.unpack_from(data)
    if not (math.isfinite(offset) and math.isfinite(scale) and 0.0 < scale <= max_scale and abs(offset) <= 1.0):
        raise Rejection("bad_payload", f"{name} offset {offset} and scale {scale} (|offset| <= 1 and "
                                       f"0 < scale <= {max_label} required)")
    return offset, scale


def decode_descriptor(encoding: int, values: object, payload: bytes | bytearray | memoryview, dim: int,
                      limits: KeyframeLimits = _LIMITS) -> np.ndarray:
    """The (dim,) float32 descriptor of a message's ``descriptor_encoding``, ``descriptor[]``
    and ``descriptor_payload``.

    float32 returns ``descriptor[]`` as it came (validate.check_keyframe checks it); a
    quantized vector is checked for being unit within ``limits.unit_tolerance`` plus its
    quantization's bound and returned divided by its norm. Rejection: ``bad_encoding``
    (unknown code), ``bad_payload`` (wrong length, values in both fields, an int8 offset or
    scale that no unit vector has),
    ``nan_descriptor``, ``zero_descriptor``, ``not_unit_descriptor``, ``oversized_descriptor``.
    """
    enc = int(encoding)
    if enc not in DESCRIPTOR_ENCODINGS.values():
        known = sorted(DESCRIPTOR_ENCODINGS.values())
        raise Rejection("bad_encoding", f"descriptor encoding {enc} is not one of {known}")
    if not 0 <= int(dim) <= limits.max_descriptor_dim:
        raise Rejection("oversized_descriptor", f"dim {dim} is outside [0, {limits.max_descriptor_dim}]")
    raw = np.asarray(values, dtype=np.float32)
    data = bytes(payload)
    if enc == DESCRIPTOR_FLOAT32:
        if data:
            raise Rejection("bad_payload", f"a float32 descriptor with {len(data)} payload bytes")
        return raw
    if raw.size:
        raise Rejection("bad_payload", f"an encoded descriptor with {raw.size} float32 values as well")
    dim = int(dim)
    if enc == DESCRIPTOR_FLOAT16:
        if len(data) != 2 * dim:
            raise Rejection("bad_payload", f"{len(data)} payload bytes for {dim} float16 entries ({2 * dim} expected)")
        v = np.frombuffer(data, dtype="<f2").astype(np.float32)
        bound = 2.0**-11  # rounding moves each entry by at most 2**-11 of itself: the norm by as much
    elif enc == DESCRIPTOR_INT4:
        if len(data) != _INT8_HEADER.size + (dim + 1) // 2:
            raise Rejection("bad_payload", f"{len(data)} payload bytes for {dim} int4 entries "
                                           f"({_INT8_HEADER.size + (dim + 1) // 2} expected)")
        offset, scale = _offset_and_scale(data, "int4", _MAX_INT4_SCALE, "1/7")
        packed = np.frombuffer(data, dtype=np.uint8, offset=_INT8_HEADER.size)
        nibbles = np.empty(2 * packed.size, np.int8)
        nibbles[0::2], nibbles[1::2] = packed & 0xF, packed >> 4
        if dim % 2 and nibbles[-1] != 0:
            raise Rejection("bad_payload", "the pad nibble of an odd dim is not 0")
        codes = np.where(nibbles >= 8, nibbles - 16, nibbles)[:dim]
        if np.any(codes == -8):
            raise Rejection("bad_payload", "int4 code -8 (the codes are -7..7)")
        u = (np.float32(offset) + np.float32(scale) * codes.astype(np.float32)).astype(np.float32)
        v = (u * np.abs(u)).astype(np.float32)
        # half a step in u moves u * |u| by at most (2 |u| + step / 2) * step / 2 per entry
        u_max = abs(offset) + 7.0 * scale
        bound = 0.5 * scale * (2.0 * u_max + 0.5 * scale) * math.sqrt(dim)
    else:
        if len(data) != _INT8_HEADER.size + dim:
            raise Rejection("bad_payload", f"{len(data)} payload bytes for {dim} int8 entries "
                                           f"({_INT8_HEADER.size + dim} expected)")
        # a unit vector's entries span at most [-1, 1]: 254 steps of at most 1/127
        offset, scale = _offset_and_scale(data, "int8", _MAX_INT8_SCALE, "1/127")
        codes = np.frombuffer(data, dtype=np.int8, offset=_INT8_HEADER.size)
        v = (np.float32(offset) + np.float32(scale) * codes.astype(np.float32)).astype(np.float32)
        bound = 0.5 * scale * math.sqrt(dim)  # ||error|| <= half a step per entry
    if not np.all(np.isfinite(v)):
        raise Rejection("nan_descriptor", "NaN or infinite entries")
    norm = float(np.linalg.norm(v.astype(np.float64)))
    if norm < 1e-6:
        raise Rejection("zero_descriptor", f"norm {norm:g}")
    if abs(norm - 1.0) > limits.unit_tolerance + bound:
        raise Rejection("not_unit_descriptor", f"norm {norm:g} is not 1 within {limits.unit_tolerance + bound:g}")
    return (v / np.float32(norm)).astype(np.float32)


# -- geometry ------------------------------------------------------------------


def encode_geometry(points: np.ndarray, resolution_m: float = 0.1, level: int = 3) -> bytes:
    """The GEOMETRY_INT16_ZSTD payload of (N, 3) points in the keyframe (sub-map) frame [m].

    The origin is the middle of the points' bounding box, in whole resolution steps, so
    every code is within +-32767 steps of it. WireRangeError when the points span more
    than that (or are not finite); ValueError for a shape other than (N, 3).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points of shape {pts.shape}, (N, 3) expected")
    if not np.all(np.isfinite(pts)):
        raise WireRangeError("non-finite points")
    r = float(resolution_m)
    n = len(pts)
    if n == 0:
        origin = np.zeros(3, np.int64)
        codes = np.zeros((0, 3), np.int64)
    else:
        q = np.rint(pts / r)
        lo, hi = q.min(axis=0), q.max(axis=0)
        origin = np.floor(0.5 * (lo + hi))
        if np.any(hi - origin > _INT16_MAX) or np.any(origin - lo > _INT16_MAX) or np.any(np.abs(origin) >= 2**31):
            raise WireRangeError(f"points span {np.max(hi - lo) * r:.1f} m: more than {2 * _INT16_MAX} steps of "
                                 f"{r} m fit int16")
        codes = (q - origin).astype(np.int64)
        origin = origin.astype(np.int64)
    # per axis: differences of consecutive codes modulo 2**16 (exact), zigzag, then byte planes
    delta = np.diff(codes, axis=0, prepend=np.zeros((1, 3), np.int64)).astype(np.int16)
    zigzag = ((delta.astype(np.int32) << 1) ^ (delta.astype(np.int32) >> 15)).astype("<u2")
    planes = np.ascontiguousarray(zigzag.T).view(np.uint8).reshape(3, n, 2).transpose(0, 2, 1)
    body = zstandard.ZstdCompressor(level=int(level), write_content_size=True).compress(planes.tobytes())
    return _GEOMETRY_HEADER.pack(n, r, *(int(o) for o in origin)) + body


def decode_geometry(payload: bytes | bytearray | memoryview, limits: KeyframeLimits = _LIMITS) -> np.ndarray:
    """(N, 3) float32 points [m, keyframe frame] of a GEOMETRY_INT16_ZSTD payload.

    Rejection: ``bad_geometry_payload`` (short header, resolution outside [1e-4, 1] m, a zstd
    frame that is corrupt, lacks its content size, holds another length than ``6 * count``
    or trailing bytes), ``oversized_geometry`` (count beyond ``limits.max_geometry_points``:
    checked before anything is decompressed).
    """
    data = bytes(payload)
    if len(data) < _GEOMETRY_HEADER.size:
        raise Rejection("bad_geometry_payload", f"{len(data)} bytes, a {_GEOMETRY_HEADER.size}-byte header expected")
    n, r, *origin = _GEOMETRY_HEADER.unpack_from(data)
    if n > limits.max_geometry_points:
        raise Rejection("oversized_geometry", f"{n} points > {limits.max_geometry_points}")
    if not (math.isfinite(r) and _MIN_RESOLUTION_M <= r <= _MAX_RESOLUTION_M):
        raise Rejection("bad_geometry_payload",
                        f"resolution {r} m is outside [{_MIN_RESOLUTION_M}, {_MAX_RESOLUTION_M}]")
    body = data[_GEOMETRY_HEADER.size:]
    expected = 6 * n
    try:
        size = zstandard.frame_content_size(body)
    except zstandard.ZstdError as exc:
        raise Rejection("bad_geometry_payload", f"not a zstd frame: {exc}") from None
    if size != expected:
        raise Rejection("bad_geometry_payload", f"zstd frame announces {size} bytes, {expected} expected")
    try:
        raw = zstandard.ZstdDecompressor().decompress(body, max_output_size=expected, allow_extra_data=False)
    except zstandard.ZstdError as exc:
        raise Rejection("bad_geometry_payload", f"corrupt zstd frame: {exc}") from None
    if len(raw) != expected:
        raise Rejection("bad_geometry_payload", f"{len(raw)} decompressed bytes, {expected} expected")
    planes = np.frombuffer(raw, dtype=np.uint8).reshape(3, 2, n).transpose(0, 2, 1)
    zigzag = np.ascontiguousarray(planes).view("<u2").reshape(3, n).astype(np.int32)
    delta = ((zigzag >> 1) ^ -(zigzag & 1)).astype(np.int16)
    codes = np.cumsum(delta, axis=1, dtype=np.int16).T.astype(np.int64)  # modulo 2**16, as encoded
    return ((codes + np.asarray(origin, np.int64)) * np.float64(r)).astype(np.float32)


def pack_geometry(points: np.ndarray, config: WireConfig) -> tuple[int, bytes]:
    """(encoding code, payload) the agent sends for a sub-map under ``config``.

    (GEOMETRY_POINTCLOUD2, b"") when the config asks for PointCloud2 or the points do not
    fit the compact encoding (WireRangeError: a sub-map too wide for int16 at the
    resolution): the caller then sends the float32 points in the PointCloud2.
    """
    if GEOMETRY_ENCODINGS[config.geometry_encoding] == GEOMETRY_POINTCLOUD2:
        return GEOMETRY_POINTCLOUD2, b""
    try:
        return GEOMETRY_INT16_ZSTD, encode_geometry(points, config.geometry_resolution_m, config.zstd_level)
    except WireRangeError:
        return GEOMETRY_POINTCLOUD2, b""


def unpack_geometry(encoding: int, cloud_points: int, payload: bytes | bytearray | memoryview,
                    limits: KeyframeLimits = _LIMITS) -> np.ndarray | None:
    """The points of a geometry message with ``encoding``, ``cloud_points`` points in its
    PointCloud2 and ``payload``: None for GEOMETRY_POINTCLOUD2 (the caller decodes the
    cloud), the decoded (N, 3) float32 points otherwise. Rejection: ``bad_encoding``,
    ``bad_payload`` (a payload with a PointCloud2 message, or points with a compact one)
    and those of :func:`decode_geometry`."""
    enc = int(encoding)
    if enc == GEOMETRY_POINTCLOUD2:
        if len(payload):
            raise Rejection("bad_payload", f"a PointCloud2 geometry with {len(payload)} payload bytes")
        return None
    if enc != GEOMETRY_INT16_ZSTD:
        known = sorted(GEOMETRY_ENCODINGS.values())
        raise Rejection("bad_encoding", f"geometry encoding {enc} is not one of {known}")
    if cloud_points:
        raise Rejection("bad_payload", f"a compact geometry with {cloud_points} PointCloud2 points as well")
    return decode_geometry(payload, limits)


# -- what the server receives ---------------------------------------------------


def received_descriptor(descriptor: np.ndarray, config: WireConfig) -> np.ndarray:
    """The (dim,) float32 descriptor a server decodes from an agent that sends ``descriptor``
    under ``config``: the same vector for float32, the quantized one otherwise."""
    code, values, payload = encode_descriptor(descriptor, config.descriptor_encoding)
    return decode_descriptor(code, values, payload, int(np.asarray(descriptor).size))


def received_geometry(points: np.ndarray, config: WireConfig) -> np.ndarray:
    """The (N, 3) float32 sub-map [m, keyframe frame] a server decodes from an agent that
    sends ``points`` under ``config`` (the float32 points where they go as PointCloud2)."""
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    code, payload = pack_geometry(pts, config)
    decoded = unpack_geometry(code, 0, payload)
    return pts if decoded is None else decoded


def as_received(keyframe: Keyframe, config: WireConfig) -> Keyframe:
    """``keyframe`` as the server holds it once it crossed the wire under ``config``: its
    descriptor and sub-map through the encoding and back. An offline merge feeds the
    server these, so that it merges exactly what a live server is sent."""
    submap = None if keyframe.submap is None else received_geometry(keyframe.submap, config)
    return replace(keyframe, descriptor=received_descriptor(keyframe.descriptor, config), submap=submap)
