"""Odometry: real KITTI accuracy, deskewing, tilt correction, failure detection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from automerge_core.errors import ConfigError
from automerge_core.geometry import make_T, transform_points
from automerge_core.io.kitti import read_kitti_sequence
from automerge_core.agent.odometry import (
    GRAVITY_MPS2,
    GravityConfig,
    Odometry,
    OdometryConfig,
    deskew_points,
    fit_ground_normal,
)
from automerge_core.types import ImuSample, Scan


@pytest.fixture(scope="module")
def kitti00(kitti_mini: Path):
    """Sequence 00 of the KITTI sample (test/conftest.py: skipped where it is absent, failed under CI=true)."""
    return read_kitti_sequence(kitti_mini / "00")


def test_kitti00_translation_error_under_2_percent(kitti00):
    od = Odometry(OdometryConfig(), GravityConfig(mode="none"))
    est = np.array([od.register(scan).T_odom_sensor for scan, _ in kitti00])
    gt = np.array([T for _, T in kitti00])
    path = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert path > 6.0
    assert err.max() < 0.02 * path
    assert od.stats["failures"] == 0


@pytest.mark.parametrize("keep_chain", [True, False])
def test_impossible_jump(kitti00, keep_chain):
    od = Odometry(OdometryConfig(max_speed_mps=20.0, keep_chain=keep_chain), GravityConfig(mode="none"))
    results = [od.register(kitti00[i][0]) for i in range(4)]
    assert results[0].new_segment and not any(r.new_segment for r in results[1:])
    # frame 9 presented 0.1 s after frame 3: ~3.5 m in 0.1 s = 35 m/s > 20 m/s
    jump = kitti00[9][0]
    fake = Scan(stamp_ns=kitti00[3][0].stamp_ns + 100_000_000, points=jump.points)
    r = od.register(fake)
    assert r.implausible == "speed" and od.stats["implausible"] == 1
    if keep_chain:  # the scan fits ICP's answer, not the prediction: taken as a real (if fast) motion
        assert not r.new_segment and od.stats["failures"] == 0 and od.stats["beyond_limits"] == 1
        assert np.linalg.norm(r.T_odom_sensor[:3, 3] - results[-1].T_odom_sensor[:3, 3]) > 2.5
    else:  # every implausible increment restarts
        assert r.failure == "speed" and r.new_segment and r.link is None
        np.testing.assert_allclose(r.T_odom_sensor, np.eye(4))
        assert od.stats["failures"] == 1


def test_deskew_points_known_motion():
    rng = np.random.default_rng(0)
    world = rng.uniform(-20, 20, size=(500, 3))
    times = np.sort(rng.uniform(0, 0.1, 500))
    v = np.array([10.0, 0.0, 0.0])
    wz = 0.5
    # sensor pose at time t: yaw wz t, position v t; each point measured from there
    raw = np.empty_like(world)
    for i, t in enumerate(times):
        T = make_T(Rotation.from_rotvec([0, 0, wz * t]).as_matrix(), v * t)
        raw[i] = transform_points(np.linalg.inv(T), world[i : i + 1])[0]
    delta = make_T(Rotation.from_rotvec([0, 0, wz * 0.1]).as_matrix(), v * 0.1)
    out = deskew_points(raw, times, delta, 0.1, reference_s=0.0)
    # constant twist vs. the separately integrated model: agree within a few mm
    assert np.abs(out - world).max() < 0.02
    assert np.abs(raw - world).max() > 0.5


def _ground_scan(rng, R_world_sensor, height=1.8, n=8000):
    """Flat ground and a few walls in the world, seen from a tilted sensor at `height`."""
    g = np.c_[rng.uniform(-30, 30, (n, 2)), np.zeros(n)]
    wall = np.c_[rng.uniform(-30, 30, n // 4), np.full(n // 4, 12.0), rng.uniform(0, 6, n // 4)]
    world = np.vstack([g, wall])
    T = make_T(R_world_sensor, [0, 0, height])
    return transform_points(np.linalg.inv(T), world)


def test_fit_ground_normal_recovers_tilt():
    rng = np.random.default_rng(1)
    R = Rotation.from_euler("xy", [2.0, -3.0], degrees=True).as_matrix()
    pts = _ground_scan(rng, R)
    n = fit_ground_normal(pts, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(n, R.T @ [0, 0, 1], atol=2e-3)


def _pitch_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arcsin(-R[2, 0])))


_MOUNT_PITCH = Rotation.from_euler("y", 3.0, degrees=True).as_matrix()  # T_level_tilted


def _run_tilted_mount(kitti00, gravity: GravityConfig, R_imu_sensor: np.ndarray | None = None) -> np.ndarray:
    """Last chain pose of the KITTI scans seen by a sensor mounted pitched by 3 deg, with
    IMU samples of the true motion (in an IMU frame turned by ``R_imu_sensor``, default none)."""
    if R_imu_sensor is None:
        R_imu_sensor = np.eye(3)
    rng = np.random.default_rng(2)
    M = _MOUNT_PITCH
    # specific force of the true motion: world acceleration (of a quadratic fit to the
    # ground-truth positions over the second; second differences are too noisy) plus
    # gravity, in the tilted sensor frame
    p = np.array([T[:3, 3] for _, T in kitti00])
    t = np.array([s.stamp_ns for s, _ in kitti00]) * 1e-9
    acc = np.tile(2.0 * np.polyfit(t, p, 2)[0], (len(t), 1))
    od = Odometry(OdometryConfig(), gravity)
    for k, (scan, T_gt) in enumerate(kitti00):
        f_sensor = M.T @ T_gt[:3, :3].T @ (acc[k] + np.array([0.0, 0.0, GRAVITY_MPS2]))
        for j in range(10):
            od.add_imu(
                ImuSample(
                    stamp_ns=scan.stamp_ns - 100_000_000 + (j + 1) * 10_000_000,
                    linear_acceleration=R_imu_sensor @ (f_sensor + rng.normal(0, 0.05, 3)),
                    angular_velocity=np.zeros(3),
                )
            )
        T = od.register(Scan(scan.stamp_ns, scan.points @ M)).T_odom_sensor  # points in tilted frame
    return T


def test_imu_gravity_fixes_tilt(kitti00):
    """The chain's frame becomes gravity-aligned: with the KITTI scans seen by a sensor
    mounted pitched by 3 deg, the IMU makes the chain read that pitch (KISS-ICP alone,
    starting at identity, cannot)."""
    # one second of data: the start frame must not outweigh the few IMU intervals
    out = {mode: _run_tilted_mount(kitti00, GravityConfig(mode=mode, imu_initial_weight=0.0))
           for mode in ("none", "imu")}
    T_gt = kitti00[-1][1]
    expect_imu = _pitch_deg(T_gt[:3, :3] @ _MOUNT_PITCH)
    assert abs(_pitch_deg(out["none"][:3, :3]) - _pitch_deg(T_gt[:3, :3])) < 0.5
    # one second of data: the acceleration estimate (speed trend over 0.5-1 s of
    # noisy ICP speeds) leaves about a degree
    assert abs(_pitch_deg(out["imu"][:3, :3]) - expect_imu) < 1.5
    # (z over a whole drive: test_agent.py's simulator drift test)


def test_imu_rotation_brings_the_samples_into_the_sensor_frame(kitti00):
    """An IMU whose axes are turned half round (yaw 180 deg) against the point cloud's:
    with ``imu_rotation_rpy_deg`` the chain is the one of an IMU in the sensor frame;
    without it, gravity seems tilted the other way."""
    turned = Rotation.from_euler("z", 180.0, degrees=True).as_matrix()  # R_imu_sensor
    ref = _run_tilted_mount(kitti00, GravityConfig(mode="imu", imu_initial_weight=0.0))
    fixed = _run_tilted_mount(
        kitti00, GravityConfig(mode="imu", imu_initial_weight=0.0, imu_rotation_rpy_deg=(0.0, 0.0, 180.0)), turned)
    wrong = _run_tilted_mount(kitti00, GravityConfig(mode="imu", imu_initial_weight=0.0), turned)
    assert np.allclose(fixed, ref, atol=1e-6)
    expect = _pitch_deg(kitti00[-1][1][:3, :3] @ _MOUNT_PITCH)
    assert abs(_pitch_deg(wrong[:3, :3]) - expect) > 4.0
    with pytest.raises(ConfigError):
        GravityConfig(imu_rotation_rpy_deg=(0.0, float("nan"), 0.0)).validate()


def test_ground_constraint_pulls_tilt_back_to_the_start(kitti00):
    """A ground vehicle: the fitted ground normal is pulled toward the first scan's one."""
    od = Odometry(OdometryConfig(), GravityConfig(mode="ground", ground_distance_constant_m=1.0))
    for scan, _ in kitti00[:5]:
        od.register(scan)
    # inject a pitch error into the chain, as KISS-ICP drift would
    od._chain[:3, :3] = Rotation.from_euler("y", 2.0, degrees=True).as_matrix() @ od._chain[:3, :3]
    for scan, _ in kitti00[5:]:
        T = od.register(scan).T_odom_sensor
    assert abs(_pitch_deg(T[:3, :3]) - _pitch_deg(kitti00[-1][1][:3, :3])) < 0.5
    assert od.stats["ground_corrections"] > 0
