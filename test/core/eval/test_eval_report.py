"""The merge outputs follow the contract of ARCHITECTURE.md."""

from __future__ import annotations

import csv
import json

import numpy as np

from automerge_core.eval.report import MergeOutputs, write_outputs
from automerge_core.geometry import make_T, rot_z
from automerge_core.io.ply import read_ply
from automerge_core.io.tum import read_tum


def _outputs() -> MergeOutputs:
    def traj(n, yaw, x0):
        T = np.stack([make_T(rot_z(yaw), [x0 + 5 * i * np.cos(yaw), 5 * i * np.sin(yaw), 0]) for i in range(n)])
        return np.arange(n, dtype=np.int64) * 500_000_000 + 10**18, T

    closures = [
        {"segment_a": "a", "segment_b": "b", "keyframe_a": 3, "keyframe_b": 1, "stamp_a_s": 1.5,
         "stamp_b_s": 0.5, "feature_distance": 0.1, "accepted": True},
        {"segment_a": "a", "segment_b": "c", "keyframe_a": 4, "keyframe_b": 7, "accepted": False, "reason": "ransac"},
    ]
    return MergeOutputs(
        segments=["a", "b", "c"],
        clusters=[["a", "b"], ["c"]],
        trajectories={"a": traj(10, 0.0, 0), "b": traj(8, 0.1, 10), "c": traj(5, 2.0, 100)},
        closures=closures,
        weights={("a", "b"): 3.5},
        maps={0: np.random.default_rng(0).normal(size=(100, 3)), 1: np.zeros((5, 3))},
        difference=("a", "b", np.random.default_rng(1).random((10, 8)), np.array([[3, 1], [4, 2]])),
        timings_s={"total": 1.23456},
    )


def test_write_outputs_contract(tmp_path) -> None:
    out = write_outputs(_outputs(), tmp_path / "out")
    report = json.loads((out / "report.json").read_text())
    assert report["segments"] == ["a", "b", "c"]
    assert report["clusters"] == [["a", "b"], ["c"]]
    assert report["loop_closures"] == {"accepted": 1, "rejected": 1}
    assert report["timings_s"]["total"] == 1.235
    stamps, T = read_tum(out / "trajectories" / "b.tum")
    assert len(stamps) == 8 and stamps[0] == 10**18
    np.testing.assert_allclose(T[3, :3, 3], [10 + 15 * np.cos(0.1), 15 * np.sin(0.1), 0], atol=1e-5)
    rows = list(csv.DictReader((out / "loop_closures.csv").open()))
    assert [r["accepted"] for r in rows] == ["True", "False"] and rows[1]["reason"] == "ransac"
    assert read_ply(out / "map_0.ply").shape == (100, 3)
    for name in ("trajectories.png", "cluster_graph.png", "difference_matrix.png"):
        assert (out / "plots" / name).stat().st_size > 10_000
