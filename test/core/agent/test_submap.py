"""Keyframe selection, voxel map and sub-map extraction against synthetic known answers."""

from __future__ import annotations

import numpy as np

from automerge_core.geometry import make_T, principal_yaw, rot_z, transform_points
from automerge_core.agent.submap import (
    KeyframeConfig,
    KeyframeSelector,
    SubmapBuilder,
    SubmapConfig,
    SubmapStore,
    VoxelMap,
    voxel_downsample,
)


def test_voxel_downsample_centroids():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.5)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 0]), [0.2, 1.2])


def test_voxel_map_merges_and_prunes():
    m = VoxelMap(0.5, max_voxels=1000)
    m.insert(np.array([[0.1, 0.1, 0.1], [10.1, 0.1, 0.1]]))
    m.insert(np.array([[0.3, 0.3, 0.3], [-5.2, 0.0, 0.0]]))
    assert len(m) == 3
    P = m.points()
    np.testing.assert_allclose(P[np.argmin(np.abs(P[:, 0] - 0.2))], [0.2, 0.2, 0.2])
    m.prune(np.zeros(3), 6.0)
    assert len(m) == 2
    m.insert(np.random.default_rng(0).uniform(-100, 100, size=(5000, 3)))
    m.prune(np.zeros(3), 1e9)
    assert len(m) <= 1000
    # the kept voxels are the nearest ones
    assert np.linalg.norm(m.points(), axis=1).max() < 100


def test_keyframe_spacing_is_unbiased():
    sel = KeyframeSelector(KeyframeConfig(spacing_m=5.0))
    kfs = []
    step = 0.9  # does not divide 5 m: naive thresholds drift to 5.4 m
    for i in range(400):
        kf = sel.update(i, make_T(t=[i * step, 0, 0]), i * step)
        if kf is not None:
            kfs.append(kf)
    d = np.array([k.distance_m for k in kfs])
    assert [k.index for k in kfs] == list(range(len(kfs)))
    assert d[0] == 0.0
    gaps = np.diff(d)
    assert abs(gaps.mean() - 5.0) < 0.05
    assert np.all(np.abs(d - 5.0 * np.arange(len(d))) <= step / 2 + 1e-9)


def _box_scan(rng: np.random.Generator) -> np.ndarray:
    """Points on walls of a 40 m x 20 m box around the origin (world frame), plus a ground."""
    n = 3000
    xs = rng.uniform(-20, 20, n)
    walls = np.concatenate(
        [
            np.c_[xs, np.full(n, 10.0), rng.uniform(0, 5, n)],
            np.c_[xs, np.full(n, -10.0), rng.uniform(0, 5, n)],
            np.c_[rng.uniform(-20, 20, n), rng.uniform(-10, 10, n), np.zeros(n)],
        ]
    )
    return walls


def test_submap_in_keyframe_frame_known_answer():
    rng = np.random.default_rng(3)
    world = _box_scan(rng)
    cfg = SubmapConfig(radius_m=15.0, voxel_m=0.5, extract_after_m=6.0, max_scan_range_m=100.0)
    b = SubmapBuilder(KeyframeConfig(spacing_m=5.0), cfg)
    yaw = 0.4
    out = []
    for i in range(12):
        T = make_T(rot_z(yaw), [i * 1.0, 0.0, 0.0])  # driving along world x, sensor yawed
        pts_sensor = transform_points(np.linalg.inv(T), world)
        out += b.add(i * 100_000_000, T, pts_sensor, 1.0 if i else 0.0)
    out += b.finish()
    assert [p.index for p, _ in out] == [0, 1, 2]
    kf0, sub0 = out[0]
    assert kf0.distance_m == 0.0 and kf0.stamp_ns == 0
    assert sub0.dtype == np.float32
    # every sub-map point is within the radius of the keyframe, in the keyframe frame
    assert np.linalg.norm(sub0, axis=1).max() <= 15.0 + 0.5
    # expected: world points within 15 m of keyframe 0, in its frame, voxelized
    T0 = kf0.T_odom_keyframe
    near = world[np.linalg.norm(world - T0[:3, 3], axis=1) <= 15.0]
    expect = transform_points(np.linalg.inv(T0), near)
    # the walls are at world y = +-10: in the keyframe frame their points satisfy
    # (R^T applied) y_world = sin(yaw) x + cos(yaw) y
    y_world = np.sin(yaw) * sub0[:, 0] + np.cos(yaw) * sub0[:, 1]
    z = sub0[:, 2]
    on_wall = z > 0.5
    assert np.abs(np.abs(y_world[on_wall]) - 10.0).max() < 0.6
    assert np.abs(z[~on_wall]).max() < 0.6
    # same occupancy as the directly voxelized answer: every voxel of one has a
    # point of the other within a voxel diagonal
    from scipy.spatial import cKDTree

    ref = voxel_downsample(expect, 0.5)
    diag = 0.5 * np.sqrt(3)
    assert cKDTree(ref).query(sub0)[0].max() < diag
    assert np.quantile(cKDTree(sub0).query(ref)[0], 0.99) < diag
    # a keyframe extracted after the vehicle passed: keyframe 1 at x=5 sees the box too
    kf1, sub1 = out[1]
    np.testing.assert_allclose(kf1.T_odom_keyframe[:3, 3], [5.0, 0.0, 0.0])
    # the travel direction (world +x) in the frame of the sensor yawed by 0.4 rad
    assert all(abs(p.travel_yaw_rad + yaw) < 1e-6 for p, _ in out)


def test_travel_yaw_is_the_tangent_on_a_curve():
    """A sensor mounted 90 deg to the left of the direction of travel, on a circle of radius 20 m."""
    b = SubmapBuilder(KeyframeConfig(spacing_m=5.0), SubmapConfig(radius_m=10.0, extract_after_m=10.0))
    pts = np.random.default_rng(0).uniform(-5, 5, size=(200, 3))
    radius, step, mount = 20.0, 0.5, np.pi / 2
    out = []
    for i in range(120):
        a = i * step / radius  # arc angle; the path's tangent has yaw a + 90 deg
        T = make_T(rot_z(a + np.pi / 2 + mount), [radius * np.cos(a), radius * np.sin(a), 0.0])
        out += b.add(i, T, pts, step if i else 0.0)
    assert len(out) >= 8
    # interior keyframes (full chord on both sides): the tangent, exactly up to sampling
    for p, _ in out[1:]:
        assert abs(np.angle(np.exp(1j * (p.travel_yaw_rad + mount)))) < np.radians(0.5)
    # the first keyframe only has the chord ahead: off by half its arc angle at most
    assert abs(np.angle(np.exp(1j * (out[0][0].travel_yaw_rad + mount)))) < 2.5 / radius
    # the trajectory kept for the chords stays short
    assert len(b._track_m) < 60


def test_extraction_waits_for_extract_after_m():
    cfg = SubmapConfig(radius_m=10.0, extract_after_m=20.0)
    b = SubmapBuilder(KeyframeConfig(spacing_m=5.0), cfg)
    pts = np.random.default_rng(0).uniform(-5, 5, size=(500, 3))
    first_out_at = None
    for i in range(30):
        out = b.add(i, make_T(t=[float(i), 0, 0]), pts, 1.0 if i else 0.0)
        if out and first_out_at is None:
            first_out_at = i
            assert out[0][0].index == 0
    assert first_out_at == 20


def test_wire_copy_bounded_and_store_evicts():
    cfg = SubmapConfig(wire_voxel_m=1.0, wire_max_points=100)
    b = SubmapBuilder(KeyframeConfig(), cfg)
    sub = np.random.default_rng(0).uniform(-30, 30, size=(20000, 3)).astype(np.float32)
    w = b.wire_copy(sub)
    assert w.dtype == np.float32 and len(w) == 100
    store = SubmapStore(max_entries=3, max_bytes=10**9)
    for i in range(5):
        store.put("a", i, w)
    assert len(store) == 3 and store.get("a", 0) is None and store.get("a", 4) is not None
    small = SubmapStore(max_entries=100, max_bytes=2 * w.nbytes)
    for i in range(4):
        small.put("a", i, w)
    assert len(small) == 2 and small.nbytes <= 2 * w.nbytes


def test_principal_yaw():
    rng = np.random.default_rng(1)
    line = np.c_[rng.uniform(-20, 20, 1000), rng.normal(0, 0.5, 1000), np.zeros(1000)]
    yaw = principal_yaw(line @ rot_z(0.3).T)
    assert abs(yaw - 0.3) < 0.02
    assert principal_yaw(-(line @ rot_z(0.3).T)[:, :2]) == yaw  # an axis (turned by 180 deg); x, y suffice
    assert principal_yaw(np.c_[np.zeros(5), np.arange(5.0)]) == np.pi / 2  # along y: range (-pi/2, pi/2]
    assert np.isnan(principal_yaw(np.zeros((2, 3))))  # fewer than 3 points
    assert np.isnan(principal_yaw(np.ones((9, 3))))  # one place: no direction
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    assert np.isnan(principal_yaw(square))  # isotropic spread
