"""KITTI reader/writer: real scans from the KITTI sample (fixture kitti_mini) and round trips through tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from automerge_core.io.kitti import (
    read_kitti_calib_Tr,
    read_kitti_poses,
    read_kitti_sequence,
    write_kitti_sequence,
)

def test_read_sequence_00_scans_poses_stamps(kitti_mini: Path):
    root = kitti_mini
    frames = read_kitti_sequence(root / "00")
    assert len(frames) == 10
    scan0, T0 = frames[0]
    assert scan0.points.shape[1] == 3 and scan0.points.dtype == np.float64
    assert len(scan0.points) > 100_000
    assert scan0.intensity is not None and len(scan0.intensity) == len(scan0.points)
    assert scan0.times_s is None
    # first pose is the identity in the LiDAR frame too
    np.testing.assert_allclose(T0, np.eye(4), atol=1e-6)
    stamps = [s.stamp_ns for s, _ in frames]
    assert stamps[0] == 0 and np.all(np.diff(stamps) > 0)
    assert abs(stamps[1] - 103_735_900) < 10
    # LiDAR frame: the car drives along +x of the velodyne (camera drives along +z)
    T9 = frames[9][1]
    assert T9[0, 3] > 6.0 and abs(T9[1, 3]) < 0.5 and abs(T9[2, 3]) < 0.5
    # rotations stay orthonormal
    for _, T in frames:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


def test_lidar_pose_is_conjugated_camera_pose(kitti_mini: Path):
    root = kitti_mini
    Tr = read_kitti_calib_Tr(root / "00" / "calib.txt")
    P = read_kitti_poses(root / "00" / "poses.txt")
    frames = read_kitti_sequence(root / "00")
    np.testing.assert_allclose(frames[5][1], np.linalg.inv(Tr) @ P[5] @ Tr, atol=1e-9)


def test_sparse_sequence_uses_frame_numbers(kitti_mini: Path):
    root = kitti_mini
    frames = read_kitti_sequence(root / "01")
    assert len(frames) == 2
    Tr = read_kitti_calib_Tr(root / "01" / "calib.txt")
    P = read_kitti_poses(root / "01" / "poses.txt")
    np.testing.assert_allclose(frames[1][1], np.linalg.inv(Tr) @ P[9] @ Tr, atol=1e-9)


def test_missing_tr_gives_no_poses(kitti_mini: Path):
    root = kitti_mini
    frames = read_kitti_sequence(root / "03")  # no calib.txt
    assert len(frames) == 2
    assert all(T is None for _, T in frames)
    assert all(len(s.points) > 1000 for s, _ in frames)


def test_missing_tr_line(tmp_path):
    pts = [np.random.default_rng(0).normal(size=(10, 3))]
    out = write_kitti_sequence(tmp_path / "seq", pts, [np.eye(4)])
    (out / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\n")
    ((scan, T),) = read_kitti_sequence(out)
    assert T is None
    np.testing.assert_allclose(scan.points, pts[0].astype(np.float32), atol=0)


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    pts = [rng.normal(size=(n, 3)) * 10 for n in (5, 0, 17)]
    inten = [rng.uniform(size=len(p)) for p in pts]
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, 3] = [1.0, 2.0, 3.0]
    c, s = np.cos(0.3), np.sin(0.3)
    T[2, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    stamps = [1_700_000_000_123_456_789, 1_700_000_000_223_456_789, 1_700_000_000_323_456_790]
    out = write_kitti_sequence(tmp_path / "seq", pts, T, stamps_ns=stamps, intensity_list=inten)
    assert sorted(p.name for p in (out / "velodyne").iterdir()) == [
        "000000.bin",
        "000001.bin",
        "000002.bin",
    ]
    frames = read_kitti_sequence(out)
    assert [f[0].stamp_ns for f in frames] == stamps
    for i, (scan, Ti) in enumerate(frames):
        np.testing.assert_allclose(scan.points, pts[i].astype(np.float32), atol=0)
        np.testing.assert_allclose(scan.intensity, inten[i].astype(np.float32), atol=0)
        np.testing.assert_allclose(Ti, T[i], atol=1e-11)


def test_write_without_poses(tmp_path):
    out = write_kitti_sequence(tmp_path / "seq", [np.zeros((3, 3))], None)
    assert not (out / "poses.txt").exists()
    ((scan, T),) = read_kitti_sequence(out)
    assert T is None and scan.stamp_ns == 0
