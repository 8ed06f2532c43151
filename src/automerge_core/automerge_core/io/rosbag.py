"""rosbag2 reading and writing with `rosbags` and the ROS 2 Jazzy typestore.

No ROS installation is needed: the offline pipeline reads sqlite3 and MCAP bags
directly. Writing serves the simulator (sqlite3 by default, MCAP on request).
"""

from __future__ import annotations

import logging
from collections.abc import Generator, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.errors import ConfigError, InputError
from automerge_core.io.pointcloud import decode_pointcloud2, encode_pointcloud2
from automerge_core.types import ImuSample, Scan

__all__ = [
    "POINTCLOUD2",
    "IMU",
    "ODOMETRY",
    "BagWriter",
    "pointcloud_topics",
    "imu_topics",
    "iter_sensor_data",
    "SensorDataIterator",
    "read_odometry",
    "typestore",
    "not_a_rosbag2_reason",
]

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
STORAGES = ("sqlite3", "mcap")

_TYPESTORE: Any = None


def typestore() -> Any:
    """The shared rosbags typestore (ROS 2 Jazzy)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _stamp(ts: Any, stamp_ns: int) -> Any:
    return ts.types["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                                  nanosec=int(stamp_ns % 1_000_000_000))


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class BagWriter:
    """Writes PointCloud2 / Imu / Odometry messages into a new rosbag2 directory.

    Use as a context manager. `storage` is "sqlite3" (default) or "mcap".
    Messages are logged with the given log time (default: the header stamp).
    """

    def __init__(self, bag_dir: str | Path, *, storage: str = "sqlite3") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if storage not in STORAGES:
            raise ConfigError(f"storage must be one of {STORAGES}, got {storage!r}")
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._ts = typestore()
        self._writer = Writer(Path(bag_dir), version=9, storage_plugin=plugin)
        self._conns: dict[str, Any] = {}

    def __enter__(self) -> BagWriter:
        self._writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.close()

    def _conn(self, topic: str, msgtype: str) -> Any:
        c = self._conns.get(topic)
        if c is None:
            c = self._writer.add_connection(topic, msgtype, typestore=self._ts)
            self._conns[topic] = c
        return c

    def _write(self, topic: str, msgtype: str, msg: Any, log_ns: int) -> None:
        self._writer.write(self._conn(topic, msgtype), int(log_ns), self._ts.serialize_cdr(msg, msgtype))

    def write_pointcloud(self, topic: str, stamp_ns: int, frame_id: str, points: np.ndarray,
                         extra: dict[str, np.ndarray] | None = None, *, log_ns: int | None = None) -> None:
        t = self._ts.types
        fields, point_step, data = encode_pointcloud2(points, extra)
        msg = t[POINTCLOUD2](
            header=t["std_msgs/msg/Header"](stamp=_stamp(self._ts, stamp_ns), frame_id=frame_id),
            height=1, width=len(points),
            fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype,
                                                    count=f.count) for f in fields],
            is_bigendian=False, point_step=point_step, row_step=point_step * len(points),
            data=np.frombuffer(data, dtype=np.uint8), is_dense=True)
        self._write(topic, POINTCLOUD2, msg, stamp_ns if log_ns is None else log_ns)

    def write_imu(self, topic: str, stamp_ns: int, frame_id: str, linear_acceleration: np.ndarray,
                  angular_velocity: np.ndarray, *, accel_var: float = 0.0, gyro_var: float = 0.0,
                  log_ns: int | None = None) -> None:
        t = self._ts.types
        V = t["geometry_msgs/msg/Vector3"]
        a, w = np.asarray(linear_acceleration, float), np.asarray(angular_velocity, float)
        ocov = np.zeros(9)
        ocov[0] = -1.0  # no orientation estimate
        msg = t[IMU](
            header=t["std_msgs/msg/Header"](stamp=_stamp(self._ts, stamp_ns), frame_id=frame_id),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=ocov,
            angular_velocity=V(x=float(w[0]), y=float(w[1]), z=float(w[2])),
            angular_velocity_covariance=np.eye(3).ravel() * gyro_var,
            linear_acceleration=V(x=float(a[0]), y=float(a[1]), z=float(a[2])),
            linear_acceleration_covariance=np.eye(3).ravel() * accel_var)
        self._write(topic, IMU, msg, stamp_ns if log_ns is None else log_ns)

    def write_odometry(self, topic: str, stamp_ns: int, frame_id: str, child_frame_id: str,
                       T: np.ndarray, linear_velocity: np.ndarray | None = None,
                       angular_velocity: np.ndarray | None = None, *, log_ns: int | None = None) -> None:
        from automerge_core.geometry import T_to_xyz_quat

        t = self._ts.types
        xyz, q = T_to_xyz_quat(np.asarray(T, dtype=np.float64))
        v = np.zeros(3) if linear_velocity is None else np.asarray(linear_velocity, float)
        w = np.zeros(3) if angular_velocity is None else np.asarray(angular_velocity, float)
        V = t["geometry_msgs/msg/Vector3"]
        msg = t[ODOMETRY](
            header=t["std_msgs/msg/Header"](stamp=_stamp(self._ts, stamp_ns), frame_id=frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                                  w=float(q[3]))),
                covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=V(x=float(v[0]), y=float(v[1]), z=float(v[2])),
                                                   angular=V(x=float(w[0]), y=float(w[1]), z=float(w[2]))),
                covariance=np.zeros(36)))
        self._write(topic, ODOMETRY, msg, stamp_ns if log_ns is None else log_ns)


def not_a_rosbag2_reason(path: str | Path) -> str:
    """Why ``path`` is not a rosbag2 directory, in words a user can act on; "" when it is one.

    ROS 1 bags (a ``.bag`` file) are the common case: most public LiDAR datasets ship
    them. rosbags' converter, installed with this project, turns one into a rosbag2
    directory."""
    p = Path(path)
    if p.is_dir():
        return "" if (p / "metadata.yaml").is_file() else f"{p} is not a rosbag2 directory (no metadata.yaml)"
    if p.is_file() and p.suffix == ".bag":
        return (f"{p} is a ROS 1 bag; convert it to a rosbag2 directory first: "
                f"rosbags-convert --src {p} --dst {p.with_suffix('')}")
    if p.is_file() and p.suffix in (".db3", ".mcap"):
        return f"{p} is one file of a rosbag2 directory; pass the directory {p.parent}"
    return f"{p} is not a rosbag2 directory" + ("" if p.exists() else " (it does not exist)")


def _open(bag_dir: str | Path) -> Any:
    from rosbags.rosbag2 import Reader

    p = Path(bag_dir)
    if reason := not_a_rosbag2_reason(p):
        raise InputError(reason)
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises its own ReaderError and OS errors
        raise InputError(f"cannot open bag {p}: {exc}") from exc
    return reader


def _topics_of(bag_dir: str | Path, msgtype: str) -> list[str]:
    reader = _open(bag_dir)
    try:
        return sorted({c.topic for c in reader.connections if c.msgtype == msgtype})
    finally:
        reader.close()


def pointcloud_topics(bag_dir: str | Path) -> list[str]:
    """The bag's sensor_msgs/PointCloud2 topics, sorted."""
    return _topics_of(bag_dir, POINTCLOUD2)


def imu_topics(bag_dir: str | Path) -> list[str]:
    """The bag's sensor_msgs/Imu topics, sorted."""
    return _topics_of(bag_dir, IMU)


class SensorDataIterator:
    """Scans and IMU samples of a bag in log-time order (see iter_sensor_data).

    stats: counters updated while iterating: "scans", "imu", "skipped_malformed_scans",
    "skipped_malformed_imu".
    """

    def __init__(self, bag_dir: str | Path, points_topic: str | None, imu_topic: str | None) -> None:
        reader = _open(bag_dir)
        try:
            pcs = sorted({c.topic for c in reader.connections if c.msgtype == POINTCLOUD2})
            imus = sorted({c.topic for c in reader.connections if c.msgtype == IMU})
        except Exception:
            reader.close()
            raise
        if points_topic is None:
            if not pcs:
                reader.close()
                raise InputError(f"{bag_dir}: no sensor_msgs/PointCloud2 topic")
            if len(pcs) > 1:
                reader.close()
                raise ConfigError(f"{bag_dir}: several PointCloud2 topics {pcs}; choose one (points_topic)")
            points_topic = pcs[0]
        elif points_topic not in pcs:
            reader.close()
            raise InputError(f"{bag_dir}: no PointCloud2 topic {points_topic!r} (has {pcs})")
        if imu_topic is None and len(imus) == 1:
            imu_topic = imus[0]
        elif imu_topic is not None and imu_topic not in imus:
            reader.close()
            raise InputError(f"{bag_dir}: no Imu topic {imu_topic!r} (has {imus})")
        self.bag_dir = Path(bag_dir)
        self.points_topic = points_topic
        self.imu_topic = imu_topic
        self.stats = {"scans": 0, "imu": 0, "skipped_malformed_scans": 0, "skipped_malformed_imu": 0}
        self._reader = reader
        conns = [c for c in reader.connections if c.topic in (points_topic, imu_topic)]
        self._gen = self._generate(conns)

    def _generate(self, conns: list[Any]) -> Generator[Scan | ImuSample, None, None]:
        ts = typestore()
        try:
            for conn, _, raw in self._reader.messages(connections=conns):
                if conn.topic == self.points_topic:
                    try:
                        msg = ts.deserialize_cdr(raw, conn.msgtype)
                        cloud = decode_pointcloud2(msg)
                        stamp = _stamp_ns(msg.header)
                    except Exception as exc:  # truncated CDR or untrusted layout: skip the message
                        self.stats["skipped_malformed_scans"] += 1
                        log.warning("%s: skipping malformed scan on %s: %s", self.bag_dir, conn.topic, exc)
                        continue
                    self.stats["scans"] += 1
                    yield Scan(stamp_ns=stamp, points=cloud.points, times_s=cloud.times_s,
                               intensity=cloud.intensity)
                else:
                    try:
                        msg = ts.deserialize_cdr(raw, conn.msgtype)
                        a, w = msg.linear_acceleration, msg.angular_velocity
                        acc = np.array([a.x, a.y, a.z], dtype=np.float64)
                        gyr = np.array([w.x, w.y, w.z], dtype=np.float64)
                        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
                            raise InputError("non-finite IMU values")
                        o = msg.orientation
                        ori = None
                        if msg.orientation_covariance[0] >= 0:
                            q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
                            if np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-3:
                                ori = q
                        sample = ImuSample(stamp_ns=_stamp_ns(msg.header), linear_acceleration=acc,
                                           angular_velocity=gyr, orientation_xyzw=ori)
                    except Exception as exc:
                        self.stats["skipped_malformed_imu"] += 1
                        log.warning("%s: skipping malformed IMU message: %s", self.bag_dir, exc)
                        continue
                    self.stats["imu"] += 1
                    yield sample
        finally:
            self._reader.close()

    def __iter__(self) -> SensorDataIterator:
        return self

    def __next__(self) -> Scan | ImuSample:
        return next(self._gen)

    def close(self) -> None:
        self._gen.close()


def iter_sensor_data(bag_dir: str | Path, points_topic: str | None = None,
                     imu_topic: str | None = None) -> SensorDataIterator:
    """Scans and IMU samples of one bag, merged in log-time order.

    points_topic None: the bag's only PointCloud2 topic (ConfigError listing the
    topics if there are several, InputError if none). imu_topic None: the only
    sensor_msgs/Imu topic if there is exactly one, else no IMU. Malformed
    messages are skipped with a warning and counted in the iterator's `stats`.
    """
    return SensorDataIterator(bag_dir, points_topic, imu_topic)


def read_odometry(bag_dir: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """All nav_msgs/Odometry poses of `topic`: (stamps_ns (N,) int64, T (N, 4, 4)), in log order."""
    from automerge_core.geometry import xyz_quat_to_T

    reader = _open(bag_dir)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise InputError(f"{bag_dir}: no topic {topic!r}")
        if conns[0].msgtype != ODOMETRY:
            raise InputError(f"{bag_dir}: topic {topic!r} is {conns[0].msgtype}, not {ODOMETRY}")
        ts = typestore()
        stamps, poses = [], []
        for conn, _, raw in reader.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            stamps.append(_stamp_ns(msg.header))
            poses.append(xyz_quat_to_T(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])))
        return np.asarray(stamps, dtype=np.int64), (np.stack(poses) if poses else np.zeros((0, 4, 4)))
    finally:
        reader.close()


def iter_raw_messages(bag_dir: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, log-time ns, serialized CDR) of every message, in log-time order.

    For replaying a bag into ROS topics without decoding (the player node).
    """
    reader = _open(bag_dir)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, stamp_ns, raw in reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, int(stamp_ns), bytes(raw)
    finally:
        reader.close()


def topic_types(bag_dir: str | Path) -> dict[str, str]:
    """topic -> message type name (e.g. 'sensor_msgs/msg/PointCloud2') of every topic in the bag."""
    reader = _open(bag_dir)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()
