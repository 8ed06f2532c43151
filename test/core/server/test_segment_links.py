"""Segment links on the server: linked pieces of one recording share a cluster, placed by
the link's weak factor; a link is checked at the boundary and stored."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.geometry import make_T
from automerge_core.server.clustering import ClusteringConfig, spectral_clusters
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.types import Keyframe, SegmentLink

SIGMAS = np.array([0.05] * 3 + [2.0] * 3)


def _segment(seg: str, n: int, rng: np.random.Generator, t0_ns: int, link: SegmentLink | None = None,
             dim: int = 16) -> list[Keyframe]:
    """n keyframes 5 m apart along x (the segment's odometry frame), random descriptors
    (nothing overlaps); the first carries ``link``."""
    out = []
    for i in range(n):
        d = rng.normal(size=dim).astype(np.float32)
        out.append(Keyframe(seg, i, t0_ns + i * 500_000_000, make_T(np.eye(3), [5.0 * i, 0, 0]), 5.0 * i,
                            d / np.linalg.norm(d), "bev_spectrum", link=link if i == 0 else None))
    return out


def _two_pieces(rng: np.random.Generator, T_prev_odom: np.ndarray) -> list[Keyframe]:
    return (_segment("r", 12, rng, 10**9)
            + _segment("r#1", 12, rng, 10**9 + 10**10, SegmentLink("r", T_prev_odom, SIGMAS))
            + _segment("q", 12, rng, 5 * 10**9))


def test_linked_pieces_share_a_cluster_placed_by_the_link(tmp_path):
    rng = np.random.default_rng(0)
    T_link = make_T(np.eye(3), [62.0, 1.0, 0.0])  # r#1 starts 7 m after r's last keyframe (55 m)
    srv = MergeServer(ServerConfig(), store_path=tmp_path / "s.sqlite")
    for kf in _two_pieces(rng, T_link):
        assert srv.add_keyframe(kf)
    r = srv.update()
    assert r.clusters == [["q"], ["r", "r#1"]]
    assert r.links == [{"from": "r", "to": "r#1", "sigma_m": 2.0, "accepted": True, "reason": ""}]
    # nothing else constrains them: r#1's frame sits where the link puts it
    np.testing.assert_allclose((np.linalg.inv(r.T_map_odom["r"]) @ r.T_map_odom["r#1"])[:3, 3], T_link[:3, 3],
                               atol=0.05)
    srv.close()
    again = MergeServer(ServerConfig(), store_path=tmp_path / "s.sqlite")  # the link is stored
    assert again.update().clusters == [["q"], ["r", "r#1"]]
    again.close()


def test_unlinked_pieces_stay_apart():
    rng = np.random.default_rng(0)
    srv = MergeServer(ServerConfig())
    for kf in _segment("r", 12, rng, 10**9) + _segment("r#1", 12, rng, 10**9 + 10**10):
        srv.add_keyframe(kf)
    assert srv.update().clusters == [["r"], ["r#1"]]


@pytest.mark.parametrize("link", [
    SegmentLink("q", np.eye(4), SIGMAS),  # another agent's segment
    SegmentLink("r#1", np.eye(4), SIGMAS),  # itself
    SegmentLink("r", np.full((4, 4), np.nan), SIGMAS),
    SegmentLink("r", np.eye(4), np.zeros(6)),
])
def test_bad_links_are_rejected(link):
    rng = np.random.default_rng(0)
    srv = MergeServer(ServerConfig())
    assert not srv.add_keyframe(_segment("r#1", 1, rng, 10**9, link)[0])
    assert srv.rejected == {"bad_link": 1}


def test_tied_segments_are_one_clustering_node():
    # a weak overlap from each piece to a different segment: untied, the normalised cut
    # separates the two pieces; tied, the recording stays whole
    w = {("a", "x"): 5.0, ("a#1", "y"): 5.0, ("x", "y"): 0.01}
    cfg = ClusteringConfig()
    nodes = ["a", "a#1", "x", "y"]
    assert spectral_clusters(nodes, w, cfg) != [nodes]
    assert spectral_clusters(nodes, w, cfg, [("a", "a#1")]) == [["a", "a#1", "x", "y"]]
