"""automerge_core.io.rosbag: write with BagWriter, read back with the public readers."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.errors import ConfigError, InputError
from automerge_core.geometry import make_T, rot_z
from automerge_core.io.rosbag import (
    BagWriter,
    imu_topics,
    iter_sensor_data,
    pointcloud_topics,
    read_odometry,
    typestore,
)
from automerge_core.types import ImuSample, Scan

S = 1_000_000_000


def _cloud(k: int, n: int = 50) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(k)
    pts = rng.normal(0, 10, (n, 3)).astype(np.float32)
    extra = {"intensity": rng.uniform(0, 255, n).astype(np.float32),
             "time": np.linspace(0.0, 0.09, n).astype(np.float32),
             "ring": (np.arange(n) % 16).astype(np.uint16)}
    return pts, extra


def _write_bag(path, storage="sqlite3", n_scans=3, extra_cloud_topic=False, malformed=False):
    with BagWriter(path, storage=storage) as bag:
        for k in range(n_scans):
            stamp = 10 * S + k * S // 10
            for j in range(5):  # IMU at 50 Hz, logged before the scan that completes after them
                t = stamp + j * S // 50
                bag.write_imu("/imu", t, "lidar", np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.1 * j]))
            pts, extra = _cloud(k)
            bag.write_pointcloud("/points", stamp, "lidar", pts, extra, log_ns=stamp + S // 10)
            bag.write_odometry("/odom", stamp, "odom", "lidar", make_T(rot_z(0.1 * k), [k, 2.0 * k, 0.5]))
            if extra_cloud_topic:
                bag.write_pointcloud("/points2", stamp, "lidar", pts, extra)
        if malformed:
            ts = typestore()
            t = ts.types
            F = t["sensor_msgs/msg/PointField"]
            bad = t["sensor_msgs/msg/PointCloud2"](
                header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=11, nanosec=0),
                                                frame_id="lidar"),
                height=1, width=100, fields=[F(name=c, offset=4 * i, datatype=7, count=1)
                                             for i, c in enumerate("xyz")],
                is_bigendian=False, point_step=12, row_step=1200, data=np.zeros(60, np.uint8), is_dense=True)
            conn = bag._conn("/points", "sensor_msgs/msg/PointCloud2")
            bag._writer.write(conn, 11 * S, ts.serialize_cdr(bad, "sensor_msgs/msg/PointCloud2"))
            bag._writer.write(conn, 12 * S, b"\x00\x01\x00\x00garbage")  # truncated CDR
            pts, extra = _cloud(99)
            bag.write_pointcloud("/points", 13 * S, "lidar", pts, extra)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_roundtrip_scans_imu_in_log_order(tmp_path, storage):
    bag = tmp_path / "bag"
    _write_bag(bag, storage)
    assert pointcloud_topics(bag) == ["/points"]
    assert imu_topics(bag) == ["/imu"]
    it = iter_sensor_data(bag)
    items = list(it)
    scans = [x for x in items if isinstance(x, Scan)]
    imus = [x for x in items if isinstance(x, ImuSample)]
    assert len(scans) == 3 and len(imus) == 15
    assert it.stats["scans"] == 3 and it.stats["imu"] == 15 and it.stats["skipped_malformed_scans"] == 0
    # Log-time order: the 5 IMU samples of each sweep precede that sweep's scan.
    kinds = ["s" if isinstance(x, Scan) else "i" for x in items]
    assert kinds == (["i"] * 5 + ["s"]) * 3
    for k, s in enumerate(scans):
        pts, extra = _cloud(k)
        assert s.stamp_ns == 10 * S + k * S // 10
        np.testing.assert_allclose(s.points, pts.astype(np.float64))
        np.testing.assert_allclose(s.intensity, extra["intensity"])
        np.testing.assert_allclose(s.times_s, extra["time"] - extra["time"].min(), atol=1e-7)
    assert imus[3].orientation_xyzw is None
    np.testing.assert_allclose(imus[3].angular_velocity, [0, 0, 0.3])
    np.testing.assert_allclose(imus[3].linear_acceleration, [0, 0, 9.81])


def test_read_odometry(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag)
    stamps, T = read_odometry(bag, "/odom")
    assert stamps.dtype == np.int64 and T.shape == (3, 4, 4)
    for k in range(3):
        assert stamps[k] == 10 * S + k * S // 10
        np.testing.assert_allclose(T[k], make_T(rot_z(0.1 * k), [k, 2.0 * k, 0.5]), atol=1e-12)
    with pytest.raises(InputError):
        read_odometry(bag, "/points")
    with pytest.raises(InputError):
        read_odometry(bag, "/nope")


def test_malformed_scans_are_skipped_and_counted(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, malformed=True)
    it = iter_sensor_data(bag, imu_topic=None)
    scans = [x for x in it if isinstance(x, Scan)]
    assert [s.stamp_ns for s in scans][-1] == 13 * S  # iteration went on past the bad ones
    assert len(scans) == 4
    assert it.stats["skipped_malformed_scans"] == 2


def test_topic_selection_errors(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, extra_cloud_topic=True)
    with pytest.raises(ConfigError, match="/points2"):
        iter_sensor_data(bag)
    assert len([x for x in iter_sensor_data(bag, points_topic="/points2") if isinstance(x, Scan)]) == 3
    with pytest.raises(InputError):
        iter_sensor_data(bag, points_topic="/missing")
    with pytest.raises(InputError):
        iter_sensor_data(tmp_path / "not_a_bag")
    empty = tmp_path / "imu_only"
    with BagWriter(empty) as w:
        w.write_imu("/imu", S, "lidar", np.zeros(3), np.zeros(3))
    with pytest.raises(InputError):
        iter_sensor_data(empty)


def test_writer_rejects_unknown_storage(tmp_path):
    with pytest.raises(ConfigError):
        BagWriter(tmp_path / "b", storage="rosbag1")


def _write_ros1_bag(path, n_scans=3):
    """A ROS 1 bag as a Velodyne driver and an IMU record one (Header with seq)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    t = ts.types

    def header(k, stamp, frame):
        time = t["builtin_interfaces/msg/Time"](sec=stamp // S, nanosec=stamp % S)
        return t["std_msgs/msg/Header"](seq=k, stamp=time, frame_id=frame)

    v3 = t["geometry_msgs/msg/Vector3"]
    clouds = []
    with Writer(path) as w:
        cp = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        ci = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts)
        for k in range(n_scans):
            stamp = 10 * S + k * S // 10
            for j in range(5):
                ti = stamp + j * S // 50
                imu = t["sensor_msgs/msg/Imu"](
                    header=header(5 * k + j, ti, "imu"),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=np.zeros(9), angular_velocity=v3(x=0.0, y=0.0, z=0.1 * j),
                    angular_velocity_covariance=np.zeros(9), linear_acceleration=v3(x=0.0, y=0.0, z=9.81),
                    linear_acceleration_covariance=np.zeros(9))
                w.write(ci, ti, ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
            pts, _ = _cloud(k)
            clouds.append(pts)
            field = t["sensor_msgs/msg/PointField"]
            fields = [field(name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate("xyz")]
            cloud = t["sensor_msgs/msg/PointCloud2"](
                header=header(k, stamp, "velodyne"), height=1, width=len(pts), fields=fields, is_bigendian=False,
                point_step=12, row_step=12 * len(pts), data=pts.view(np.uint8).ravel(), is_dense=True)
            w.write(cp, stamp + S // 10, ts.serialize_ros1(cloud, "sensor_msgs/msg/PointCloud2"))
    return clouds


def test_a_ros1_bag_is_refused_with_the_conversion_that_works(tmp_path):
    """Most public LiDAR datasets are ROS 1 bags: the error gives the command that converts
    one, and the converted bag reads as the driver recorded it."""
    import shlex
    import subprocess

    from automerge_core.io.rosbag import not_a_rosbag2_reason

    bag = tmp_path / "drive.bag"
    clouds = _write_ros1_bag(bag)
    with pytest.raises(InputError, match="ROS 1 bag") as err:
        iter_sensor_data(bag)
    command = str(err.value).split("first: ", 1)[1]
    assert command.startswith("rosbags-convert ")
    subprocess.run(shlex.split(command), check=True, capture_output=True)
    converted = tmp_path / "drive"
    assert not_a_rosbag2_reason(converted) == ""
    items = list(iter_sensor_data(converted))
    scans = [x for x in items if isinstance(x, Scan)]
    imus = [x for x in items if isinstance(x, ImuSample)]
    assert [s.stamp_ns for s in scans] == [10 * S + k * S // 10 for k in range(3)]
    for scan, pts in zip(scans, clouds):
        np.testing.assert_array_equal(scan.points, pts.astype(np.float64))
    assert len(imus) == 15 and imus[3].angular_velocity[2] == pytest.approx(0.3)
    assert "one file of a rosbag2 directory" in not_a_rosbag2_reason(next(converted.glob("*.db3")))
    assert "does not exist" in not_a_rosbag2_reason(tmp_path / "missing")
