"""SQLite store: round trips, WAL mode, and the server resuming from it."""

from __future__ import annotations

import numpy as np

from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.server.store import KeyframeStore
from automerge_core.types import Keyframe


def _kf(seg: str, i: int, dim: int = 8) -> Keyframe:
    d = np.random.default_rng(i).normal(size=dim).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [5.0 * i, 1.0, 0.5]
    return Keyframe(seg, i, 10**9 * i, T, 5.0 * i, d / np.linalg.norm(d), "m", yaw_hint_rad=0.25)


def test_round_trip_in_wal_mode(tmp_path):
    path = tmp_path / "s.sqlite"
    st = KeyframeStore(path)
    assert st.db.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"
    kfs = [_kf("a", 0), _kf("b", 0), _kf("a", 1)]
    for kf in kfs:
        st.put_keyframe(kf)
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    st.put_geometry("a", 1, pts)
    st.put_registration("k", {"accepted": True, "T_a_b": np.eye(4).tolist()})
    st.set_meta("model", "m")
    st.replace_ledger([{"x": 1}], {("a", "b"): 2.5})
    del st  # no close: as if the process died
    st2 = KeyframeStore(path)
    back = st2.keyframes()
    assert [(k.segment_id, k.index) for k in back] == [("a", 0), ("b", 0), ("a", 1)]  # arrival order
    for a, b in zip(kfs, back):
        np.testing.assert_array_equal(a.descriptor, b.descriptor)
        np.testing.assert_array_equal(a.T_odom_keyframe, b.T_odom_keyframe)
        assert (a.stamp_ns, a.distance_m, a.model, a.yaw_hint_rad) == (b.stamp_ns, b.distance_m, b.model,
                                                                      b.yaw_hint_rad)
    np.testing.assert_array_equal(st2.get_geometry("a", 1), pts)
    assert st2.get_geometry("a", 0) is None
    assert st2.geometry_keys() == {("a", 1)}
    assert st2.registrations()["k"]["accepted"] is True
    assert st2.get_meta("model") == "m" and st2.get_meta("missing", 3) == 3
    assert st2.ledger() == [{"x": 1}]


def test_server_resumes_keyframes_buffer_and_counters(tmp_path):
    path = tmp_path / "server.sqlite"
    srv = MergeServer(ServerConfig(), store_path=path)
    for i in (0, 1, 3):  # 3 is out of order: buffered
        assert srv.add_keyframe(_kf("a", i))
    assert not srv.add_keyframe(_kf("a", 1))  # duplicate
    assert srv.num_keyframes("a") == 2
    del srv
    srv2 = MergeServer(ServerConfig(), store_path=path)
    assert srv2.num_keyframes("a") == 2
    assert srv2.rejected == {}  # a duplicate is counted (not persisted), never rejected
    assert not srv2.add_keyframe(_kf("a", 3))  # the buffered one survived the restart
    assert srv2.add_keyframe(_kf("a", 2))
    assert srv2.num_keyframes("a") == 4
    np.testing.assert_array_equal(srv2.descriptors("a")[3], _kf("a", 3).descriptor)
    stamps, T = srv2.keyframe_poses("a")
    assert stamps.tolist() == [0, 10**9, 2 * 10**9, 3 * 10**9] and T[2][0, 3] == 10.0
    assert not srv2.add_keyframe(_kf("a", 4, dim=9))  # the first model's dimension is remembered
    assert srv2.rejected["dim_mismatch"] == 1
