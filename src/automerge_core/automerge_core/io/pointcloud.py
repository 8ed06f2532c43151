"""PointCloud2 <-> numpy, for rclpy messages and rosbags messages alike.

Both message flavours expose the same attributes (``fields[i].name/offset/
datatype/count``, ``point_step``, ``row_step``, ``width``, ``height``,
``is_bigendian``, ``data``), so one duck-typed decoder serves the nodes and the
offline bag reader without importing any ROS package.

Per-point time conventions of real drivers are normalized to seconds since the
first point of the sweep:

- Velodyne (velodyne_pointcloud): ``time`` float32 seconds relative to the sweep
  (may be negative: relative to the sweep end);
- Ouster: ``t`` uint32 nanoseconds since the sweep start;
- Hesai / Robosense / Livox-style: ``timestamp`` float64 absolute (seconds, or
  nanoseconds when the values are too large to be seconds);
- Livox custom: ``offset_time`` uint32 nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from automerge_core.errors import InputError

__all__ = [
    "DATATYPES",
    "PointField",
    "DecodedCloud",
    "decode_pointcloud2",
    "encode_pointcloud2",
    "TIME_FIELDS",
]

# sensor_msgs/PointField datatype constants -> numpy dtypes.
DATATYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
_DATATYPE_OF = {v: k for k, v in DATATYPES.items()}

# Recognized per-point time fields, in order of preference.
TIME_FIELDS = ("time", "t", "timestamp", "offset_time", "time_stamp")

# A sensor sweep lasts well under a second; longer per-point spans are bogus.
_MAX_SWEEP_S = 1.0


@dataclass(frozen=True)
class PointField:
    """One field of a PointCloud2 layout (mirrors sensor_msgs/PointField)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass
class DecodedCloud:
    """A decoded cloud: finite points and their times.

    points: (N, 3) float64 in the cloud's frame.
    times_s: (N,) float64 seconds since the earliest point, or None when the
        cloud has no recognized time field.
    intensity: (N,) float32 or None.
    dropped_nonfinite: points removed because x, y or z was NaN/Inf.
    """

    points: np.ndarray
    times_s: np.ndarray | None
    intensity: np.ndarray | None
    dropped_nonfinite: int


def _structured_dtype(fields: list[Any], point_step: int, big_endian: bool) -> np.dtype:
    names, formats, offsets = [], [], []
    order: Literal[">", "<"] = ">" if big_endian else "<"
    for f in fields:
        if f.datatype not in DATATYPES:
            raise InputError(f"field {f.name!r} has unknown datatype {f.datatype}")
        count = int(f.count) if int(f.count) > 0 else 1
        base = DATATYPES[f.datatype].newbyteorder(order)
        if f.offset < 0 or f.offset + base.itemsize * count > point_step:
            raise InputError(f"field {f.name!r} (offset {f.offset}) does not fit point_step {point_step}")
        if f.name in names or not f.name:
            continue  # duplicate or empty names: keep the first, ignore the rest
        names.append(f.name)
        formats.append((base, (count,)) if count > 1 else base)
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except ValueError as exc:  # overlapping fields etc.
        raise InputError(f"invalid PointCloud2 layout: {exc}") from exc


def _normalize_times(name: str, raw: np.ndarray) -> np.ndarray | None:
    t = raw.astype(np.float64)
    if t.size == 0 or not np.all(np.isfinite(t)):
        return None
    if name in ("t", "offset_time"):
        t = t * 1e-9
    elif name in ("timestamp", "time_stamp") and np.nanmax(np.abs(t)) > 1e12:
        t = t * 1e-9  # absolute nanoseconds
    t = t - t.min()
    if t.max() > _MAX_SWEEP_S:
        return None  # not a per-sweep time (wrong unit or corrupt): no deskewing
    return t


def decode_pointcloud2(msg: Any) -> DecodedCloud:
    """Decode a PointCloud2 (rclpy or rosbags) into finite xyz points and times.

    Raises InputError for layouts that cannot be trusted: no x/y/z, unknown
    datatypes, point_step/row_step/data sizes that disagree.
    """
    fields = list(msg.fields)
    names = {f.name for f in fields}
    if not {"x", "y", "z"} <= names:
        raise InputError(f"PointCloud2 lacks x/y/z fields (has {sorted(names)})")
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    n = width * height
    data = msg.data
    buf = data if isinstance(data, (bytes, bytearray, memoryview)) else np.asarray(data, dtype=np.uint8)
    nbytes = len(buf) if not isinstance(buf, np.ndarray) else buf.nbytes
    if point_step <= 0 or (n > 0 and row_step < width * point_step):
        raise InputError(f"inconsistent point_step {point_step} / row_step {row_step} for width {width}")
    if nbytes < row_step * height:
        raise InputError(f"data has {nbytes} bytes, layout needs {row_step * height}")
    dtype = _structured_dtype(fields, point_step, bool(msg.is_bigendian))
    raw = np.frombuffer(buf, dtype=np.uint8, count=row_step * height)
    if row_step != width * point_step:  # padded rows: cut each row to its points
        raw = raw.reshape(height, row_step)[:, : width * point_step].reshape(-1)
    arr = raw.view(dtype) if n else np.zeros(0, dtype=dtype)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    if xyz.ndim != 2:
        raise InputError("x/y/z fields must have count 1")
    finite = np.all(np.isfinite(xyz), axis=1)
    times = None
    for name in TIME_FIELDS:
        if name in names and arr.dtype[name].shape == ():
            times = _normalize_times(name, np.asarray(arr[name])[finite])
            break
    intensity = None
    if "intensity" in names and arr.dtype["intensity"].shape == ():
        intensity = np.asarray(arr["intensity"], dtype=np.float32)[finite]
    return DecodedCloud(
        points=xyz[finite],
        times_s=times,
        intensity=intensity,
        dropped_nonfinite=int((~finite).sum()),
    )


def encode_pointcloud2(
    points: np.ndarray,
    extra: dict[str, np.ndarray] | None = None,
) -> tuple[list[PointField], int, bytes]:
    """Pack (N, 3) points plus optional per-point fields into PointCloud2 layout.

    Returns (fields, point_step, data). x/y/z are float32; each extra array
    keeps its own dtype (e.g. intensity float32, time float32, ring uint16).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {pts.shape}")
    cols: list[tuple[str, np.ndarray]] = [
        ("x", pts[:, 0].astype(np.float32)),
        ("y", pts[:, 1].astype(np.float32)),
        ("z", pts[:, 2].astype(np.float32)),
    ]
    for name, values in (extra or {}).items():
        v = np.asarray(values)
        if v.shape != (len(pts),):
            raise InputError(f"field {name!r} must have shape ({len(pts)},), got {v.shape}")
        if v.dtype not in _DATATYPE_OF:
            v = v.astype(np.float32)
        cols.append((name, v))
    fields, offset = [], 0
    for name, v in cols:
        fields.append(PointField(name, offset, _DATATYPE_OF[v.dtype], 1))
        offset += v.dtype.itemsize
    rec = np.empty(len(pts), dtype=[(name, v.dtype.newbyteorder("<")) for name, v in cols])
    for name, v in cols:
        rec[name] = v
    return fields, offset, rec.tobytes()
