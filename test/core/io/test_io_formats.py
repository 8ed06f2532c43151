"""TUM and PLY round trips."""

from __future__ import annotations

import numpy as np

from automerge_core.geometry import make_T, rot_z
from automerge_core.io.ply import read_ply, write_ply
from automerge_core.io.tum import read_tum, write_tum


def test_tum_round_trip_keeps_nanoseconds(tmp_path) -> None:
    stamps = np.array([1_700_000_000_000_000_001, 1_700_000_000_123_456_789], dtype=np.int64)
    T = np.stack([make_T(rot_z(0.3), [1, 2, 3]), make_T(rot_z(-2.0), [-4.5, 0.25, 9])])
    write_tum(tmp_path / "t.tum", stamps, T)
    s2, T2 = read_tum(tmp_path / "t.tum")
    assert s2.tolist() == stamps.tolist()
    np.testing.assert_allclose(T2, T, atol=1e-6)
    first = (tmp_path / "t.tum").read_text().split()[0]
    assert first == "1700000000.000000001"


def test_ply_round_trip(tmp_path) -> None:
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    write_ply(tmp_path / "m.ply", pts)
    np.testing.assert_array_equal(read_ply(tmp_path / "m.ply"), pts)
