"""Whole trajectories: an implausible registration keeps the chain, a restart the motion
model can bridge is linked, a jump in the data is not; the vehicle profiles."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.agent.odometry import VEHICLE_PROFILES, MotionState, OdometryConfig
from automerge_core.agent.pipeline import AgentConfig, AgentPipeline
from automerge_core.config import from_dict
from automerge_core.errors import ConfigError
from automerge_core.geometry import make_T
from automerge_core.types import Scan

SPEED_MPS = 10.0


def _box_surface(rng: np.random.Generator, c: np.ndarray, size: np.ndarray, n: int) -> np.ndarray:
    """Points on the vertical faces of an axis-aligned box standing on z = 0."""
    face = rng.integers(4, size=n)
    u = rng.uniform(-0.5, 0.5, n)
    z = rng.uniform(0, size[2], n)
    x = np.where(face < 2, u * size[0], np.where(face == 2, -0.5, 0.5) * size[0])
    y = np.where(face < 2, np.where(face == 0, -0.5, 0.5) * size[1], u * size[1])
    return np.c_[c[0] + x, c[1] + y, z]


def _street(rng: np.random.Generator, length_m: float, corridor: tuple[float, float] | None = None) -> np.ndarray:
    """A street along x (world frame): ground, and irregular buildings of random sizes and
    set-backs on both sides; inside ``corridor`` (x from, x to) two flat uniform walls and
    nothing else (degenerate along x)."""
    ground = np.c_[rng.uniform(-60, length_m + 60, 60000), rng.uniform(-14, 14, 60000), np.zeros(60000)]
    parts = [ground]
    x = -60.0
    while x < length_m + 60:
        w = rng.uniform(6, 25)
        for side in (-1.0, 1.0):
            cx = x + w / 2
            if corridor is None or not corridor[0] - 20 < cx < corridor[1] + 20:
                depth, h = rng.uniform(5, 15), rng.uniform(3, 20)
                c = np.array([cx, side * (9.0 + rng.uniform(0, 4) + depth / 2)])
                parts.append(_box_surface(rng, c, np.array([w * 0.9, depth, h]), int(60 * w)))
        x += w + rng.uniform(0, 5)
    if corridor is not None:
        n = int(40 * (corridor[1] - corridor[0]))
        for y in (-10.0, 10.0):
            parts.append(np.c_[rng.uniform(*corridor, n), np.full(n, y), rng.uniform(0, 10, n)])
    return np.vstack(parts)


def _scans(world: np.ndarray, rng: np.random.Generator, num: int, *, start_x: float = 0.0,
           jump_at: int | None = None, jump_m: float = 0.0, t0_ns: int = 1_000_000_000) -> list[Scan]:
    """Scans every 0.1 s of a vehicle driving +x at SPEED_MPS (sensor 1.8 m up), 50 m range;
    from scan ``jump_at`` on the data come from ``jump_m`` further along (a kidnapping)."""
    out = []
    for k in range(num):
        x = start_x + k * SPEED_MPS * 0.1 + (jump_m if jump_at is not None and k >= jump_at else 0.0)
        local = world - np.array([x, 0.0, 1.8])
        keep = np.linalg.norm(local, axis=1) < 50
        pts = local[keep][rng.random(keep.sum()) < 0.5]
        out.append(Scan(stamp_ns=t0_ns + k * 100_000_000, points=pts + rng.normal(0, 0.01, pts.shape)))
    return out


def _pipeline() -> AgentPipeline:
    return AgentPipeline(from_dict(AgentConfig, {"submap": {"extract_after_m": 20.0},
                                                 "gravity": {"mode": "none"}}), "r")


def _run(pipe: AgentPipeline, scans: list[Scan]) -> list:
    out = []
    for s in scans:
        out += pipe.add_scan(s)
    return out + pipe.finish()


# ---------------------------------------------------------------- profiles
def test_limits_derive_from_the_vehicle_profile():
    assert OdometryConfig().limits() == VEHICLE_PROFILES["car"]
    robot = OdometryConfig(vehicle="ground_robot").limits()
    assert robot.max_speed_mps < VEHICLE_PROFILES["car"].max_speed_mps
    assert OdometryConfig(vehicle="handheld", max_speed_mps=7.0).limits().max_speed_mps == 7.0
    with pytest.raises(ConfigError, match="vehicle"):
        OdometryConfig(vehicle="boat").validate()
    with pytest.raises(ConfigError):
        OdometryConfig(max_accel_mps2=-1.0).validate()


def test_link_is_the_constant_velocity_prediction_with_growing_sigmas():
    cfg = OdometryConfig()
    state = MotionState(10**9, make_T(np.eye(3), [5.0, 0, 0]), make_T(np.eye(3), [1.0, 0, 0]), 0.1, 0.0)
    short, long_ = state.link_to(10**9 + 500_000_000, cfg), state.link_to(10**9 + 2_000_000_000, cfg)
    assert short is not None and long_ is not None
    np.testing.assert_allclose(short.T_prev_odom[:3, 3], [10.0, 0, 0], atol=1e-9)  # 5 m + 0.5 s at 10 m/s
    np.testing.assert_allclose(long_.T_prev_odom[:3, 3], [25.0, 0, 0], atol=1e-9)
    assert np.all(long_.sigmas > short.sigmas) and short.span_s == pytest.approx(0.5)
    assert state.link_to(10**9 + int((cfg.link_max_gap_s + 1) * 1e9), cfg) is None


# ---------------------------------------------------------------- the chain is kept
def test_degenerate_stretch_keeps_one_segment_within_one_percent():
    rng = np.random.default_rng(2)
    length = 330.0
    world = _street(rng, length + 40, corridor=(80.0, 260.0))  # 180 m with nothing along x
    scans = _scans(world, rng, int(length / (SPEED_MPS * 0.1)))
    pipe = _pipeline()
    kfs = _run(pipe, scans)
    assert pipe.segments == ["r"], pipe.stats
    true_x = (len(scans) - 1) * SPEED_MPS * 0.1
    assert abs(pipe.T_odom_sensor[0, 3] - true_x) < 0.01 * true_x
    assert abs(kfs[-1].T_odom_keyframe[0, 3] - kfs[-1].distance_m) < 0.01 * true_x


def test_kidnapping_starts_a_new_unlinked_piece():
    rng = np.random.default_rng(3)
    world = _street(rng, 250.0)
    pipe = _pipeline()
    kfs = _run(pipe, _scans(world, rng, 120, jump_at=60, jump_m=50.0))
    assert pipe.segments == ["r", "r#1"], pipe.stats
    assert pipe.stats["odometry_failure_lost"] == 1
    assert all(k.link is None for k in kfs)


def test_stamp_gap_links_the_pieces():
    rng = np.random.default_rng(4)
    world = _street(rng, 200.0)
    before = _scans(world, rng, 60)
    # 3 s without scans (beyond sanity.max_gap_s = 1 s), the vehicle keeps going at 10 m/s
    after = _scans(world, rng, 60, start_x=90.0, t0_ns=before[-1].stamp_ns + 3_000_000_000)
    pipe = _pipeline()
    kfs = _run(pipe, before + after)
    assert pipe.segments == ["r", "r#1"]
    linked = [k for k in kfs if k.link is not None]
    assert len(linked) == 1 and linked[0].segment_id == "r#1" and linked[0].link.from_segment == "r"
    # the new frame starts 3 s (30 m) after the last scan of "r", at x = 59 + 30 = 89 m
    assert abs(linked[0].link.T_prev_odom[0, 3] - 89.0) < 3.0
    assert linked[0].link.sigmas[3] > 1.0  # metres of doubt after 3 s of dead reckoning


def test_long_gap_is_not_linked():
    rng = np.random.default_rng(5)
    world = _street(rng, 200.0)
    before = _scans(world, rng, 40)
    after = _scans(world, rng, 40, start_x=90.0, t0_ns=before[-1].stamp_ns + 60_000_000_000)
    pipe = _pipeline()
    kfs = _run(pipe, before + after)
    assert pipe.segments == ["r", "r#1"] and all(k.link is None for k in kfs)


def _swept_scans(world: np.ndarray, rng: np.random.Generator, num: int, yaw_rate_radps: float) -> list[Scan]:
    """Scans of a rotating LiDAR (one 0.1 s sweep each, per-point times by azimuth, the
    stamp at the sweep's start) moving +x at SPEED_MPS and yawing at ``yaw_rate_radps``
    about itself: every point is seen from the pose of its instant."""
    out = []
    for k in range(num):
        local0 = world - np.array([k * SPEED_MPS * 0.1, 0.0, 1.8])
        near = local0[np.linalg.norm(local0, axis=1) < 50]
        near = near[rng.random(len(near)) < 0.5]
        t = (np.arctan2(near[:, 1], near[:, 0]) + np.pi) / (2 * np.pi) * 0.1  # azimuth -> time in the sweep
        yaw = yaw_rate_radps * (k * 0.1 + t)
        # the sensor at time t: yawed by `yaw` about its own position, which moves along x
        p = near - np.c_[SPEED_MPS * t, np.zeros_like(t), np.zeros_like(t)]
        c, s = np.cos(yaw), np.sin(yaw)
        pts = np.c_[c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]]
        out.append(Scan(stamp_ns=1_000_000_000 + k * 100_000_000, points=pts + rng.normal(0, 0.01, pts.shape),
                        times_s=t))
    return out


def _errors_from_scan_1(scans: list[Scan], keep: list[int], yaw_rate_radps: float) -> tuple[np.ndarray, list, dict]:
    """Position errors [m] of the kept scans relative to scan 1 (the first deskewed one; the
    first sets the frame half a sweep off), the velocities [m/s] a restart's link would take
    after each, and the odometry's counters."""
    from automerge_core.agent.odometry import GravityConfig, Odometry

    od = Odometry(OdometryConfig(), GravityConfig(mode="none"))
    T, speeds = {}, []
    for k in keep:
        T[k] = od.register(scans[k]).T_odom_sensor
        state = od.motion_state()
        if state is not None:
            speeds.append(np.linalg.norm(state.delta[:3, 3]) / state.frame_dt_s)
    yaw1 = yaw_rate_radps * 0.1  # the truth: scan k at x = k m, yawed by the rate times its stamp
    R1 = np.array([[np.cos(yaw1), np.sin(yaw1)], [-np.sin(yaw1), np.cos(yaw1)]])  # world -> scan 1
    err = [np.linalg.norm((np.linalg.inv(T[1]) @ T[k])[:2, 3] - R1 @ [(k - 1) * SPEED_MPS * 0.1, 0.0])
           for k in keep[1:]]
    return np.array(err), speeds, od.stats


def test_scans_shed_irregularly_keep_the_constant_velocity_model() -> None:
    """A live agent behind its sensor sheds scans (every other one, then its backlog's densest),
    and a driver loses some: the intervals become irregular. The constant-velocity prediction
    and the deskew must take the motion over the interval the last increment spans, not over
    the mean period, which lags behind: with it, 40 % of the demo's seg_00 dropped at random
    gave 0.59-2.68 m of ATE against 0.34-0.65 m now (bench/odometry_drops.py, four seeds),
    and here the shed turn drifted 0.27 m more than the full one (0.89 against 0.62 m)."""
    rng = np.random.default_rng(6)
    world = _street(rng, 160.0)
    yaw_rate = 1.0  # rad/s: a turn, where a wrong deskew shows
    scans = _swept_scans(world, rng, 120, yaw_rate)
    full_err, _, _ = _errors_from_scan_1(scans, list(range(len(scans))), yaw_rate)
    keep = [k for k in range(len(scans)) if k < 10 or k % 7 not in (1, 2, 4)]  # intervals of 0.1, 0.2, 0.3 s
    err, speeds, stats = _errors_from_scan_1(scans, keep, yaw_rate)
    assert stats["failures"] == 0
    assert err.max() < full_err.max() + 0.05, (err.max(), full_err.max())  # shedding costs nothing here
    np.testing.assert_allclose(speeds[10:], SPEED_MPS, rtol=0.15)  # a restart's link (with the mean period: 3.6-22)
