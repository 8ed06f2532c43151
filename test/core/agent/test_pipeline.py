"""AgentPipeline: config file, keyframes and drift on the simulator, malformed input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from automerge_core.agent.pipeline import AgentConfig, AgentPipeline, run_agent_on_bag, run_agent_on_scans
from automerge_core.config import from_dict
from automerge_core.node_config import load_node_parameters
from automerge_core.errors import ConfigError
from automerge_core.geometry import rot_z, yaw_of
from automerge_core.types import Scan

ROOT = Path(__file__).resolve().parents[3]


def test_config_file_mirrors_the_dataclass():
    cfg, _ = load_node_parameters(ROOT / "config" / "agent.yaml", "automerge_agent")
    assert cfg == AgentConfig()
    assert cfg.keyframe.spacing_m == 5.0 and cfg.submap.radius_m == 50.0 and cfg.submap.voxel_m == 0.5
    assert cfg.descriptor.model == "bev_spectrum"
    with pytest.raises(ConfigError, match="spacing_mm"):
        from_dict(AgentConfig, {"keyframe": {"spacing_mm": 5.0}})
    with pytest.raises(ConfigError):
        from_dict(AgentConfig, {"gravity": {"mode": "magic"}})


# ---------------------------------------------------------------- synthetic stream
def _corridor(rng: np.random.Generator) -> np.ndarray:
    """A static street: ground, two facades with window recesses, poles (world frame)."""
    n = 30000
    ground = np.c_[rng.uniform(-60, 200, n), rng.uniform(-12, 12, n), np.zeros(n)]
    xs = rng.uniform(-60, 200, n)
    zs = rng.uniform(0, 10, n)
    recess = (np.floor(xs / 3.0) % 2 == 0) & (np.floor(zs / 2.0) % 2 == 1)
    left = np.c_[xs, np.where(recess, 12.5, 12.0), zs]
    right = np.c_[xs, np.where(recess, -12.5, -12.0), zs]
    poles = []
    for x in np.arange(-60, 200, 17.0):
        for y in (-9.0, 8.5):
            a = rng.uniform(0, 2 * np.pi, 300)
            poles.append(np.c_[x + 0.2 * np.cos(a), y + 0.2 * np.sin(a), rng.uniform(0, 6, 300)])
    return np.vstack([ground, left, right, *poles])


def _stream(num: int, speed_mps: float = 10.0, rng_seed: int = 0) -> list[Scan]:
    rng = np.random.default_rng(rng_seed)
    world = _corridor(rng)
    scans = []
    for k in range(num):
        p = np.array([k * speed_mps * 0.1, 0.0, 1.8])
        local = world - p
        keep = np.linalg.norm(local, axis=1) < 60
        pts = local[keep][rng.random(keep.sum()) < 0.5]
        scans.append(Scan(stamp_ns=1_000_000_000 + k * 100_000_000, points=pts + rng.normal(0, 0.01, pts.shape)))
    return scans


@pytest.fixture(scope="module")
def synthetic_run():
    cfg = from_dict(AgentConfig, {"submap": {"extract_after_m": 20.0}})
    pipe = AgentPipeline(cfg, "robotA")
    scans = _stream(60)
    kfs = run_agent_on_scans(scans, pipeline=pipe)
    return pipe, kfs, scans


def test_keyframes_of_a_synthetic_drive(synthetic_run):
    pipe, kfs, _ = synthetic_run
    assert pipe.segments == ["robotA"] and pipe.stats["scans_used"] == 60
    assert [k.index for k in kfs] == list(range(len(kfs)))
    assert all(k.segment_id == "robotA" for k in kfs)
    # 59 m driven: keyframes at 0, 5, ..., 55 m
    assert len(kfs) == 12
    gaps = np.diff([k.T_odom_keyframe[0, 3] for k in kfs])
    assert np.all(np.abs(gaps - 5.0) < 0.6)
    for k in kfs:
        assert k.descriptor.dtype == np.float32 and abs(np.linalg.norm(k.descriptor) - 1.0) < 1e-5
        assert k.model == "bev_spectrum"
        assert k.submap is not None and k.submap.dtype == np.float32
        np.testing.assert_array_equal(pipe.get_submap("robotA", k.index), k.submap)
    # the sub-map lies in the keyframe frame: the facades at y = +-12 (+-12.5)
    sub = kfs[3].submap
    wall = sub[sub[:, 2] > 1.0]
    assert np.mean((np.abs(np.abs(wall[:, 1]) - 12.25) < 1.0)) > 0.8
    assert np.linalg.norm(sub[:, :2], axis=1).max() <= 50.0 + 1.0
    assert pipe.get_submap("robotA", 99) is None
    assert pipe.stats["keyframes"] == len(kfs)
    assert set(pipe.timings_s) == {"odometry", "submap", "descriptor"}


def test_flush_mid_stream_keeps_the_segment(synthetic_run):
    """A pause (idle flush) sends the pending keyframes and the drive continues the same segment."""
    ref_pipe, ref, scans = synthetic_run
    cfg = from_dict(AgentConfig, {"submap": {"extract_after_m": 20.0}})
    pipe = AgentPipeline(cfg, "robotA")
    out = []
    for k, scan in enumerate(scans):
        out += pipe.add_scan(scan)
        if k == 30:
            flushed = pipe.flush()
            assert flushed and all(kf.segment_id == "robotA" for kf in flushed)
            out += flushed
            assert pipe.flush() == []  # nothing pending twice
    out += pipe.finish()
    assert pipe.segments == ["robotA"]
    assert [k.index for k in out] == list(range(len(ref)))
    np.testing.assert_allclose([k.T_odom_keyframe for k in out], [k.T_odom_keyframe for k in ref], atol=1e-9)


def test_segment_ids_held_from_an_earlier_run_are_skipped_or_moved_away_from():
    scans = _stream(30)
    pipe = AgentPipeline(AgentConfig(), "r")
    pipe.reserve_segment_ids(["r", "r#2", "other", "r#x"])  # the server holds r and r#2 already
    out = []
    for scan in scans[:15]:
        out += pipe.add_scan(scan)
    assert pipe.segment_id == "r#1" and pipe.segments == ["r#1"]
    # the server turns out to hold r#1 too (an ack came late): this run moves on to r#3
    assert pipe.rename_segment("r#1") == "r#3"
    assert pipe.segment_id == "r#3" and pipe.segments == ["r#3"]
    for scan in scans[15:]:
        out += pipe.add_scan(scan)
    out += pipe.finish()
    assert {k.segment_id for k in out if k.index >= 1} == {"r#3"}
    assert all(pipe.get_submap("r#3", k.index) is not None for k in out)
    assert pipe.get_submap("r#1", 0) is None
    jump = Scan(stamp_ns=scans[-1].stamp_ns + 10_000_000_000, points=scans[0].points)
    pipe.add_scan(jump)
    pipe.add_scan(Scan(stamp_ns=jump.stamp_ns + 100_000_000, points=scans[0].points))
    assert pipe.segment_id == "r#4"  # the next segment skips every id used or held
    with pytest.raises(ValueError):
        pipe.rename_segment("someone_else")


# ---------------------------------------------------------------- malformed input
def _fresh(scans_before: int = 3):
    pipe = AgentPipeline(AgentConfig(), "r")
    good = _stream(scans_before + 3)
    for s in good[:scans_before]:
        pipe.add_scan(s)
    assert pipe.last_skip_reason == ""
    return pipe, good


def _assert_skipped(pipe, reason):
    assert pipe.last_skip_reason == reason
    assert pipe.stats[f"skipped_{reason}"] == 1


def test_skip_empty_cloud():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=np.zeros((0, 3))))
    _assert_skipped(pipe, "empty")
    pipe.add_scan(good[3])  # the stream goes on
    assert pipe.last_skip_reason == "" and pipe.stats["scans_used"] == 4


def test_skip_nearly_empty_cloud():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=good[3].points[:20]))
    _assert_skipped(pipe, "too_few_points")


def test_skip_points_all_inside_min_range():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=np.full((5000, 3), 0.1)))
    _assert_skipped(pipe, "too_few_points")


def test_skip_nonfinite_cloud_and_drop_nonfinite_points():
    pipe, good = _fresh()
    pts = good[3].points.copy()
    pts[:] = np.nan
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=pts))
    _assert_skipped(pipe, "nonfinite")
    pts = good[3].points.copy()
    pts[::10] = np.inf
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=pts))
    assert pipe.last_skip_reason == ""
    assert pipe.stats["dropped_nonfinite_points"] == len(pts[::10]) + len(pts)


def test_skip_absurd_ranges():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=good[3].points * 1e6))
    _assert_skipped(pipe, "absurd_range")
    pts = good[3].points.copy()
    pts[:5] = 1e9
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=pts))
    assert pipe.last_skip_reason == "" and pipe.stats["dropped_absurd_points"] == 5


def test_skip_malformed_shape():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points=np.zeros((100, 4))))
    _assert_skipped(pipe, "malformed")
    pipe.add_scan(Scan(stamp_ns=good[3].stamp_ns, points="not points"))  # type: ignore[arg-type]
    assert pipe.last_skip_reason == "malformed"


def test_skip_duplicate_stamp():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[2].stamp_ns, points=good[3].points))
    _assert_skipped(pipe, "duplicate_stamp")


def test_skip_backwards_stamp():
    pipe, good = _fresh()
    pipe.add_scan(Scan(stamp_ns=good[0].stamp_ns, points=good[3].points))
    _assert_skipped(pipe, "backwards_stamp")
    pipe.add_scan(good[3])
    assert pipe.last_skip_reason == "" and pipe.segments == ["r"]


def test_time_jump_skips_and_starts_a_new_segment():
    pipe, good = _fresh(scans_before=5)
    jump = Scan(stamp_ns=good[5].stamp_ns + 10_000_000_000, points=good[5].points)
    out = pipe.add_scan(jump)
    _assert_skipped(pipe, "time_jump")
    assert [k.segment_id for k in out] == ["r"]  # the old segment's pending keyframes
    nxt = Scan(stamp_ns=jump.stamp_ns + 100_000_000, points=good[5].points)
    pipe.add_scan(nxt)
    assert pipe.segments == ["r", "r#1"] and pipe.segment_id == "r#1"
    np.testing.assert_allclose(pipe.T_odom_sensor, np.eye(4))


def test_bad_per_point_times_are_dropped_not_fatal():
    pipe, good = _fresh()
    s = good[3]
    pipe.add_scan(Scan(stamp_ns=s.stamp_ns, points=s.points, times_s=np.full(len(s.points) - 1, 0.01)))
    assert pipe.last_skip_reason == "" and pipe.stats["times_dropped"] == 1


def test_odometry_restart_starts_a_sub_segment():
    # keep_chain off: every implausible registration restarts (the chain-keeping and the
    # links: test_odometry_breaks.py)
    cfg = from_dict(AgentConfig, {"odometry": {"max_speed_mps": 15.0, "keep_chain": False}})
    pipe = AgentPipeline(cfg, "r")
    good = _stream(30)
    for s in good[:10]:
        pipe.add_scan(s)
    # the next scan seen 0.1 s later but from 20 m ahead: 200 m/s
    out = pipe.add_scan(Scan(stamp_ns=good[10].stamp_ns, points=good[29].points))
    assert pipe.stats["odometry_failure_speed"] == 1
    assert pipe.segments == ["r", "r#1"] and pipe.segment_id == "r#1"
    assert out and all(k.segment_id == "r" for k in out)
    rest = run_agent_on_scans(
        [Scan(stamp_ns=good[10].stamp_ns + (i + 1) * 100_000_000, points=s.points) for i, s in enumerate(good[11:20])],
        pipeline=pipe,
    )
    assert rest and all(k.segment_id == "r#1" for k in rest) and rest[0].index == 0


# ---------------------------------------------------------------- simulator
@pytest.fixture(scope="module")
def tiny_vlp16(tmp_path_factory):
    from automerge_core.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("tiny_vlp16")
    generate_dataset(out, "tiny", 0, overwrite=True, progress=False)
    return out


def _drift_4dof(stamps_est, T_est, stamps_gt, T_gt):
    """End-point error after aligning the first poses by position and yaw (both frames z-up)."""
    idx = {int(s): i for i, s in enumerate(stamps_gt)}
    G = np.array([T_gt[idx[int(s)]] for s in stamps_est])
    E = np.array(T_est)
    A = np.eye(4)
    A[:3, :3] = rot_z(yaw_of(G[0]) - yaw_of(E[0]))
    A[:3, 3] = G[0][:3, 3] - A[:3, :3] @ E[0][:3, 3]
    E = A @ E
    length = np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1))
    return float(np.linalg.norm(E[-1][:3, 3] - G[-1][:3, 3]) / length), G, length


def test_tiny_vlp16_with_imu_drift_and_keyframe_spacing(tiny_vlp16):
    from automerge_core.sim import load_ground_truth

    gt = load_ground_truth(tiny_vlp16)
    name = sorted(gt.segments)[0]
    pipe = AgentPipeline(AgentConfig(), name)
    stamps, poses = [], []

    orig = pipe.add_scan

    def add_scan(scan):
        out = orig(scan)
        if pipe.last_skip_reason == "":
            stamps.append(scan.stamp_ns)
            poses.append(pipe.T_odom_sensor.copy())
        return out

    pipe.add_scan = add_scan  # record every pose
    kfs = run_agent_on_bag(tiny_vlp16 / name, pipeline=pipe)
    assert pipe.segments == [name]
    assert pipe.odometry.stats["imu_corrections"] > 0
    st_gt, T_gt = gt.poses(name)
    drift, G, length = _drift_4dof(stamps, poses, st_gt, T_gt)
    assert length > 100
    assert drift < 0.01, f"VLP-16 + IMU drift {drift:.4f}"
    # roll/pitch against gravity, once the start's running mean has settled (10 s):
    # gyro-propagated and held by the accelerometer (ICP's tilt pulled by the
    # accelerometer with a 1 s constant, before, left 1.2 deg median here)
    z = np.array([0.0, 0.0, 1.0])
    up_est = np.array([T[:3, :3].T @ z for T in poses[100:]])
    up_gt = np.array([T[:3, :3].T @ z for T in G[100:]])
    tilt_err_deg = np.degrees(np.arccos(np.clip(np.sum(up_est * up_gt, axis=1), -1.0, 1.0)))
    assert np.median(tilt_err_deg) < 0.5, f"median tilt error {np.median(tilt_err_deg):.2f} deg"
    # keyframe spacing on the ground-truth path
    idx = {int(s): i for i, s in enumerate(st_gt)}
    kp = np.array([T_gt[idx[k.stamp_ns]][:3, 3] for k in kfs])
    gaps = np.linalg.norm(np.diff(kp, axis=0), axis=1)
    assert abs(gaps.mean() - 5.0) < 0.5, gaps
    assert [k.index for k in kfs] == list(range(len(kfs)))


def test_tiny_64_beam_without_imu_drift():
    """HDL-64 model on the first 60 m of a tiny segment, cast in memory (no bag): the
    ground-vehicle constraint only (no IMU samples are given)."""
    from automerge_core.sim.generate import build_scenario, sweeps
    from automerge_core.sim.lidar import get_lidar_model

    scen = build_scenario("tiny", 0)
    model = get_lidar_model("hdl64")
    pipe = AgentPipeline(AgentConfig(), "hdl")
    stamps, poses, T_gt = [], [], []
    for k, (t, sweep, T_world_lidar) in enumerate(sweeps(scen, 0, model)):
        if k >= 60:
            break
        stamp = 1_000_000_000 + int(round(t * 1e9))
        pipe.add_scan(Scan(stamp, sweep.points.astype(np.float64), sweep.time.astype(np.float64)))
        assert pipe.last_skip_reason == ""
        stamps.append(stamp)
        poses.append(pipe.T_odom_sensor.copy())
        T_gt.append(T_world_lidar)
    pipe.finish()
    assert pipe.segments == ["hdl"] and pipe.odometry.stats["imu_corrections"] == 0
    # full first-pose alignment: without IMU the odometry frame is the first sensor frame
    G = np.array(T_gt)
    E = G[0] @ np.linalg.inv(poses[0]) @ np.array(poses)
    length = np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1))
    drift = np.linalg.norm(E[-1][:3, 3] - G[-1][:3, 3]) / length
    assert length > 50
    assert drift < 0.015, f"64-beam drift without IMU {drift:.4f}"
