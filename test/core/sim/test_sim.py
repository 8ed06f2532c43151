"""automerge_core.sim: the tiny preset end to end, plus motion, IMU and KISS-ICP checks."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from automerge_core.geometry import inv_T
from automerge_core.io.rosbag import iter_sensor_data, read_odometry, typestore
from automerge_core.sim import load_ground_truth
from automerge_core.sim.ground_truth import read_tum
from automerge_core.types import ImuSample, Scan

SEED = 3


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    from automerge_core.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("sim") / "tiny"
    generate_dataset(out, "tiny", SEED, progress=False)
    return out


def test_ground_truth_schema_and_overlaps(tiny):
    data = json.loads((tiny / "ground_truth.json").read_text())
    assert set(data) >= {"preset", "seed", "lidar", "params", "segments", "overlaps"}
    assert data["preset"] == "tiny" and data["seed"] == SEED and data["lidar"] == "vlp16"
    names = [s["name"] for s in data["segments"]]
    assert 2 <= len(names) <= 4
    for s in data["segments"]:
        assert (tiny / s["name"] / "metadata.yaml").is_file()
        T = np.asarray(s["T_world_odom"])
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert 120 <= s["length_m"] <= 260
        assert s["num_scans"] > 50 and s["end_stamp_ns"] > s["start_stamp_ns"]
    dirs = {o["direction"] for o in data["overlaps"]}
    assert dirs == {"same", "reverse"}
    for o in data["overlaps"]:
        assert o["a"] in names and o["b"] in names and o["length_m"] >= 20
    touched = {o["a"] for o in data["overlaps"]} | {o["b"] for o in data["overlaps"]}
    assert set(names) - touched, "one segment must overlap nothing"
    # Segments start at unrelated places and headings.
    starts = np.array([s["T_world_odom"] for s in data["segments"]])[:, :2, 3]
    d = np.linalg.norm(starts[:, None] - starts[None], axis=-1)
    assert d[np.triu_indices(len(starts), 1)].min() > 10


def test_bags_read_back_with_jazzy_typestore(tiny):
    from rosbags.rosbag2 import Reader

    gt = load_ground_truth(tiny)
    ts = typestore()
    name = sorted(gt.segments)[0]
    info = gt.segments[name]
    with Reader(tiny / name) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {"/points": "sensor_msgs/msg/PointCloud2", "/imu": "sensor_msgs/msg/Imu",
                         "/ground_truth/odom": "nav_msgs/msg/Odometry"}
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/points"] == counts["/ground_truth/odom"] == info["num_scans"]
        duration_s = (info["end_stamp_ns"] - info["start_stamp_ns"]) / 1e9
        assert counts["/imu"] >= 100 * duration_s
        conns = [c for c in reader.connections if c.topic == "/points"]
        for k, (conn, _log_ns, raw) in enumerate(reader.messages(connections=conns)):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            if k == 0:
                assert msg.header.frame_id == "lidar"
                fields = {f.name: (f.datatype, f.offset) for f in msg.fields}
                assert {n: d for n, (d, _) in fields.items()} == {"x": 7, "y": 7, "z": 7, "intensity": 7,
                                                                  "time": 7, "ring": 4}
                stamp0 = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                assert stamp0 == info["start_stamp_ns"]
            assert msg.height == 1 and msg.width > 5000
            assert msg.row_step == msg.width * msg.point_step == len(msg.data)
            if k % 25:
                continue
            dt = np.dtype({"names": ["x", "y", "z", "intensity", "time", "ring"],
                           "formats": ["<f4"] * 5 + ["<u2"],
                           "offsets": [fields[n][1] for n in ("x", "y", "z", "intensity", "time", "ring")],
                           "itemsize": msg.point_step})
            a = np.frombuffer(msg.data.tobytes(), dtype=dt)
            r = np.sqrt(a["x"].astype(float) ** 2 + a["y"] ** 2 + a["z"] ** 2)
            assert np.all(np.isfinite(r)) and r.min() >= 0.5 and r.max() <= 101
            assert a["intensity"].min() >= 0 and a["intensity"].max() <= 255
            assert a["time"].min() >= 0 and a["time"].max() < 0.1
            assert np.all(np.diff(a["time"]) >= 0)
            assert set(np.unique(a["ring"])) <= set(range(16)) and len(np.unique(a["ring"])) >= 12
            # Ring k is beam k: its elevation matches the VLP-16 table (-15 + 2k deg).
            el = np.degrees(np.arcsin(a["z"] / r))
            np.testing.assert_allclose(el, -15 + 2 * a["ring"].astype(float), atol=0.05)


def test_ground_truth_consistent_with_odom_and_tum(tiny):
    gt = load_ground_truth(tiny)
    for name, info in gt.segments.items():
        stamps, T_odom = read_odometry(tiny / name, "/ground_truth/odom")
        tum_stamps, T_world = gt.poses(name)
        assert len(stamps) == info["num_scans"] == len(tum_stamps)
        np.testing.assert_array_equal(stamps, tum_stamps)
        assert stamps[0] == info["start_stamp_ns"] and stamps[-1] == info["end_stamp_ns"]
        np.testing.assert_allclose(T_odom[0], np.eye(4), atol=1e-9)
        np.testing.assert_allclose(info["T_world_odom"] @ T_odom, T_world, atol=2e-5)
        np.testing.assert_allclose(np.diff(stamps), 100_000_000)
        step = np.linalg.norm(np.diff(T_world[:, :3, 3], axis=0), axis=1)
        assert 0.3 < step.min() and step.max() < 1.3  # >= 3.5 m/s in sharp turns, <= 12 m/s
        assert abs(step.sum() - info["length_m"]) < 15
    # the TUM reader parses what the writer wrote (ns exact)
    s, T = read_tum(tiny / "ground_truth" / f"{name}.tum")
    assert s.dtype == np.int64 and T.shape[1:] == (4, 4)


def test_sensor_is_never_on_a_perfect_plane(tiny):
    gt = load_ground_truth(tiny)
    _, T = gt.poses(sorted(gt.segments)[0])
    pitch = np.degrees(np.arcsin(-T[:, 2, 0]))
    roll = np.degrees(np.arctan2(T[:, 2, 1], T[:, 2, 2]))
    assert pitch.std() > 0.1 and roll.std() > 0.05
    assert np.abs(pitch).max() < 6 and np.abs(roll).max() < 6
    assert np.ptp(T[:, 2, 3]) > 0.1  # terrain: height changes along the route


def test_same_seed_same_scan_bytes(tiny):
    from automerge_core.io.pointcloud import encode_pointcloud2
    from automerge_core.sim.generate import build_scenario, sweeps
    from automerge_core.sim.lidar import get_lidar_model
    from rosbags.rosbag2 import Reader

    model = get_lidar_model("vlp16")

    def first(seed, n=3):
        scen = build_scenario("tiny", seed)
        out = []
        for k, (_, sw, _) in enumerate(sweeps(scen, 0, model)):
            out.append(encode_pointcloud2(sw.points, {"intensity": sw.intensity, "time": sw.time,
                                                      "ring": sw.ring})[2])
            if k + 1 == n:
                return out

    a, b = first(SEED), first(SEED)
    assert a == b
    assert first(SEED + 1, 1)[0] != a[0]
    ts = typestore()
    with Reader(tiny / "seg_00") as reader:
        conns = [c for c in reader.connections if c.topic == "/points"]
        conn, _, raw = next(iter(reader.messages(connections=conns)))
        assert ts.deserialize_cdr(raw, conn.msgtype).data.tobytes() == a[0]


def test_imu_agrees_with_ground_truth(tiny):
    """Gravity and angular rates read from the bag agree with the ground-truth poses."""
    gt = load_ground_truth(tiny)
    name = sorted(gt.segments)[1]
    stamps, T = gt.poses(name)
    imu = [x for x in iter_sensor_data(tiny / name) if isinstance(x, ImuSample)]
    t_imu = np.array([x.stamp_ns for x in imu])
    acc = np.array([x.linear_acceleration for x in imu])
    gyr = np.array([x.angular_velocity for x in imu])
    duration_s = (t_imu[-1] - t_imu[0]) / 1e9
    assert len(imu) / duration_s >= 100
    # Specific force, rotated to the world with the true attitude and integrated over 1 s, is the
    # change of the true velocity (odometry twist) plus gravity.
    from scipy.spatial.transform import Rotation, Slerp

    ts = typestore()
    from rosbags.rosbag2 import Reader

    v_world = []
    with Reader(tiny / name) as reader:
        conns = [c for c in reader.connections if c.topic == "/ground_truth/odom"]
        for k, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
            lin = ts.deserialize_cdr(raw, conn.msgtype).twist.twist.linear
            v_world.append(T[k, :3, :3] @ np.array([lin.x, lin.y, lin.z]))
    v_world = np.array(v_world)
    speed = np.linalg.norm(v_world, axis=1)
    assert 5.5 < speed.mean() < 12.5 and speed.max() < 12.5
    slerp = Slerp(stamps.astype(np.float64), Rotation.from_matrix(T[:, :3, :3]))
    inside = (t_imu >= stamps[0]) & (t_imu <= stamps[-1])
    R_imu = slerp(t_imu[inside].astype(np.float64)).as_matrix()
    f_w = np.einsum("nij,nj->ni", R_imu, acc[inside])
    t_in = t_imu[inside]
    g = np.array([0.0, 0.0, 9.80665])
    errs = []
    for k in range(0, len(stamps) - 10, 5):
        sel = (t_in >= stamps[k]) & (t_in < stamps[k + 10])
        dv_imu = f_w[sel].sum(0) / 200.0 - g * 1.0
        errs.append(np.linalg.norm(dv_imu - (v_world[k + 10] - v_world[k])))
    assert np.median(errs) < 0.08 and np.max(errs) < 0.25, (np.median(errs), np.max(errs))
    # Over the whole segment: the mean world-frame specific force is gravity plus the mean acceleration.
    sel = (t_in >= stamps[0]) & (t_in < stamps[-1])
    span_s = (stamps[-1] - stamps[0]) / 1e9
    np.testing.assert_allclose(f_w[sel].mean(0), g + (v_world[-1] - v_world[0]) / span_s, atol=0.03)
    # Angular rates: integrating the gyro between scans reproduces the relative rotations.
    errs, angles = [], []
    for k in range(0, len(stamps) - 1, 3):
        sel = (t_imu >= stamps[k]) & (t_imu < stamps[k + 1])
        R = Rotation.identity()
        for w in gyr[sel]:
            R = R * Rotation.from_rotvec(w / 200.0)
        R_gt = Rotation.from_matrix(T[k, :3, :3].T @ T[k + 1, :3, :3])
        errs.append(np.degrees((R.inv() * R_gt).magnitude()))
        angles.append(np.degrees(R_gt.magnitude()))
    assert np.max(angles) > 0.5  # the segment turns
    assert np.median(errs) < 0.03 and np.max(errs) < 0.15


def test_kiss_icp_64_beams_drifts_under_1p5_percent():
    """The data is registrable like real data: KISS-ICP on a 64-beam sweep sequence."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from automerge_core.sim.generate import build_scenario, sweeps
    from automerge_core.sim.lidar import get_lidar_model

    # KITTI-like 64 beams at 0.4 deg azimuth (half the columns, to keep the test short).
    model = dataclasses.replace(get_lidar_model("hdl64"), columns=900)
    scen = build_scenario("tiny", SEED)
    cfg = KISSConfig()
    cfg.data.max_range = 100.0
    cfg.data.min_range = 1.0
    cfg.mapping.voxel_size = 1.0
    odom = KissICP(cfg)
    est, true = [], []
    for k, (_, sw, T_wl) in enumerate(sweeps(scen, 0, model)):
        if k == 150:
            break
        odom.register_frame(sw.points.astype(np.float64), sw.time.astype(np.float64) / model.period_s)
        est.append(odom.last_pose.copy())
        true.append(T_wl)
    true = np.array(true)
    T_rel = np.einsum("ij,njk->nik", inv_T(true[0]), true)
    dist = np.linalg.norm(np.diff(T_rel[:, :3, 3], axis=0), axis=1).sum()
    err = np.linalg.norm(est[-1][:3, 3] - T_rel[-1][:3, 3])
    assert dist > 80
    assert err / dist < 0.015, f"drift {100 * err / dist:.2f}% over {dist:.0f} m"


def test_plots(tmp_path):
    from automerge_core.sim.plots import plot_dataset

    paths = plot_dataset(tmp_path, "tiny", SEED)
    assert [p.name for p in paths] == ["world.png", "scan.png"]
    assert all(p.stat().st_size > 20_000 for p in paths)


def test_scans_decode_through_the_reader(tiny):
    it = iter_sensor_data(tiny / "seg_00")
    scans = [x for x in it if isinstance(x, Scan)]
    assert len(scans) == load_ground_truth(tiny).segments["seg_00"]["num_scans"]
    assert it.stats["skipped_malformed_scans"] == 0
    assert scans[0].times_s is not None and scans[0].times_s.max() < 0.1


def test_kitti_export(tmp_path):
    from automerge_core.io.kitti import read_kitti_poses
    from automerge_core.sim.generate import generate_dataset
    from automerge_core.sim.presets import SimPreset, get_preset

    base = get_preset("tiny")
    small = SimPreset("tiny-one", base.city, [("walk", 40.0)])
    gt = generate_dataset(tmp_path / "d", small, SEED, kitti=True, progress=False)
    seq = tmp_path / "d" / "kitti" / "seg_00"
    bins = sorted((seq / "velodyne").glob("*.bin"))
    assert len(bins) == gt.segments["seg_00"]["num_scans"]
    pts = np.fromfile(bins[0], dtype=np.float32).reshape(-1, 4)
    assert len(pts) > 5000 and 0 <= pts[:, 3].min() and pts[:, 3].max() <= 1
    _, T_world = gt.poses("seg_00")
    T = read_kitti_poses(seq / "poses.txt")
    np.testing.assert_allclose(T, np.einsum("ij,njk->nik", inv_T(T_world[0]), T_world), atol=1e-4)


def test_a_part_of_a_dataset_is_that_part_byte_for_byte(tiny, tmp_path):
    """`automerge sim --segments`: the named segments' bags exactly as in the whole dataset
    (their messages, byte for byte), the ground truth with those segments and the overlaps
    among them only; an unknown name is refused naming the preset's segments."""
    from rosbags.rosbag2 import Reader

    from automerge_core.errors import InputError
    from automerge_core.sim.generate import generate_dataset

    whole = load_ground_truth(tiny)
    names = sorted(whole.segments)
    part = names[1:]
    assert len(part) >= 2
    gt = generate_dataset(tmp_path / "part", "tiny", SEED, progress=False, segments=list(reversed(part)))
    assert sorted(gt.segments) == part
    assert not (tmp_path / "part" / names[0]).exists()
    among = [o for o in whole.overlaps if o["a"] in part and o["b"] in part]
    assert gt.overlaps == among and len(among) < len(whole.overlaps)
    entries = {s["name"]: s for s in json.loads((tiny / "ground_truth.json").read_text())["segments"]}
    for s in json.loads((tmp_path / "part" / "ground_truth.json").read_text())["segments"]:
        assert s == entries[s["name"]]
    for name in part:
        assert (tmp_path / "part" / "ground_truth" / f"{name}.tum").read_bytes() == \
            (tiny / "ground_truth" / f"{name}.tum").read_bytes()
        with Reader(tiny / name) as a, Reader(tmp_path / "part" / name) as b:
            msgs_a = [(c.topic, t, bytes(raw)) for c, t, raw in a.messages()]
            msgs_b = [(c.topic, t, bytes(raw)) for c, t, raw in b.messages()]
        assert msgs_a == msgs_b and len(msgs_a) > 100
    with pytest.raises(InputError, match="seg_99.*seg_00"):
        generate_dataset(tmp_path / "bad", "tiny", SEED, progress=False, segments=["seg_99"])
