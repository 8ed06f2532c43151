"""Time to merge: from 50 m of road another robot had mapped to the first pose in a shared frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.eval.evaluate import judge, time_to_merge


@dataclass
class _Truth:
    """The part of GroundTruth that time_to_merge reads: true poses at scan stamps."""

    tracks: dict[str, tuple[np.ndarray, np.ndarray]]

    @property
    def segments(self) -> dict[str, dict]:
        return {name: {} for name in self.tracks}

    def poses(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return self.tracks[name]


def _drive(x0: float, n: int, t0_ns: int, speed: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    stamps = t0_ns + np.arange(n, dtype=np.int64) * 100_000_000
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = x0 + speed * 0.1 * np.arange(n)
    return stamps, T


def _timeline(b_poses, clusters):
    return {"first_scan": {"A": {"wall_s": 0.0, "stamp_ns": 10**12}, "B": {"wall_s": 30.0, "stamp_ns": 5 * 10**12}},
            "clusters": clusters, "global_poses": {"B": b_poses}}


def _truth() -> _Truth:
    # A drives x = 0..200 m from wall 0 s; B the same road from wall 30 s, 20 s long
    return _Truth({"A": _drive(0.0, 200, 10**12), "B": _drive(0.0, 200, 5 * 10**12)})


def test_seconds_from_50_m_of_mapped_road_to_the_first_shared_pose() -> None:
    clusters = [{"wall_s": 0.0, "segment_cluster": {"A": 0, "B": 1}},
                {"wall_s": 40.0, "segment_cluster": {"A": 0, "B": 0}}]
    poses = [[36.0, 0, "automerge/map_B"], [40.5, 0, "automerge/map_B"], [41.0, 0, "automerge/map_A"]]
    out = time_to_merge(_timeline(poses, clusters), _truth())
    assert out == {"B": 6.0}  # B had 50 m of A's road at wall 35 s (5 s in); A overlaps nobody before it


def test_never_merged_while_driving_is_none_and_fails_the_demo() -> None:
    clusters = [{"wall_s": 0.0, "segment_cluster": {"A": 0, "B": 1}},
                {"wall_s": 55.0, "segment_cluster": {"A": 0, "B": 0}}]  # after B's drive (30-49.9 s)
    poses = [[36.0, 0, "automerge/map_B"], [56.0, 0, "automerge/map_A"]]
    out = time_to_merge(_timeline(poses, clusters), _truth())
    assert out == {"B": None}
    assert judge({"clusters_match": True, "time_to_merge_s": out}) == [
        "B: no pose in the shared map frame while it drove"]


def test_an_anchor_whose_frame_becomes_shared_counts_from_the_merge() -> None:
    """A anchors the cluster (the smallest id names the frame), so its frame keeps its name
    when B joins: its first pose after the server put the two together is its first shared one."""
    truth = _Truth({"A": _drive(0.0, 200, 5 * 10**12), "B": _drive(0.0, 200, 10**12)})
    timeline = {"first_scan": {"B": {"wall_s": 0.0, "stamp_ns": 10**12}, "A": {"wall_s": 30.0, "stamp_ns": 5 * 10**12}},
                "clusters": [{"wall_s": 0.0, "segment_cluster": {"A": 0, "B": 1}},
                             {"wall_s": 42.0, "segment_cluster": {"A": 0, "B": 0}}],
                "global_poses": {"A": [[36.0, 0, "automerge/map_A"], [41.9, 0, "automerge/map_A"],
                                       [43.0, 0, "automerge/map_A"]]}}
    assert time_to_merge(timeline, truth) == {"A": 8.0}


def test_a_stale_frame_is_not_shared() -> None:
    """A pose still in the robot's own frame after the server merged it under another anchor
    (the correction on its way) does not count."""
    clusters = [{"wall_s": 0.0, "segment_cluster": {"A": 0, "B": 1}},
                {"wall_s": 40.0, "segment_cluster": {"A": 0, "B": 0}}]
    poses = [[40.5, 0, "automerge/map_B"], [44.0, 0, "automerge/map_A"]]
    assert time_to_merge(_timeline(poses, clusters), _truth()) == {"B": 9.0}


def test_judge_names_every_missed_target() -> None:
    ev = {"clusters_match": False, "clusters_expected": [["a", "b"]],
          "wrong_merges": [{"segment": "b", "error_m": 4.2}],
          "clusters_ate": {"0": {"segments": ["a", "b"], "ate_rmse_m": 1.3}},
          "delivery": {"_total": {"lost": 2}}, "scans_without_imu": {"a": 0, "b": 7}, "time_to_merge_s": {"b": 3.0}}
    failures = judge(ev)
    assert len(failures) == 5 and any("4.2 m" in f for f in failures) and any("7 scans" in f for f in failures)
    assert judge({"clusters_match": True, "clusters_ate": {"0": {"ate_rmse_m": 0.5}}}) == []
