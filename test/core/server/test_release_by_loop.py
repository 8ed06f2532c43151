"""An ambiguous overlap (look-alike streets) is released once a loop confirms it: its two
segments share a cluster through other overlaps, and that cluster's map places the pair
at the overlap's own alignment rather than at the rival's (a block away)."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.geometry import make_T
from automerge_core.server.consistency import Consensus
from automerge_core.server.distinct import Distinctiveness
from automerge_core.server.graph import GraphSolution
from automerge_core.server.lcd import OverlapHypothesis
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.server.segments import SegmentArrays
from automerge_core.server.verify import Candidate, release_key
from automerge_core.types import Keyframe

BLOCK_M = 110.0


def _server() -> MergeServer:
    srv = MergeServer(ServerConfig())
    for seg in ("A", "B", "C"):
        arrays = srv._segments[seg] = SegmentArrays(4)
        for i in range(20):
            arrays.append(Keyframe(seg, i, i, make_T(np.eye(3), [5.0 * i, 0, 0]), 5.0 * i,
                                   np.array([1.0, 0, 0, 0], np.float32), "m"))
    return srv


def _candidate(T_rough: np.ndarray) -> Candidate:
    idx = np.arange(4, 16)
    h = OverlapHypothesis("A", "B", "same", idx, idx, np.zeros(12), 60.0, 0.1, 12, np.zeros(12, int))
    d = Distinctiveness(0.1, True, 0.1, 0.11, 0.5, BLOCK_M, "B", BLOCK_M, BLOCK_M, "ambiguous alignment")
    return Candidate(h, T_rough, None, d)


def _consensus(T_map_odom_b: np.ndarray, same_cluster: bool = True) -> Consensus:
    T = {"A": np.eye(4), "B": T_map_odom_b, "C": np.eye(4)}
    clusters = [["A", "B", "C"]] if same_cluster else [["A", "C"], ["B"]]
    cluster_of = {s: k for k, c in enumerate(clusters) for s in c}
    return Consensus(clusters, cluster_of, {}, GraphSolution(T, {}, {}, {}), [], {})


@pytest.mark.parametrize("map_offset_m, same_cluster, released", [
    (2.0, True, True),  # the map (through C) agrees with the overlap's own alignment
    (BLOCK_M, True, False),  # the map puts B a block away: the rival was right, keep holding
    (2.0, False, False),  # not joined by other overlaps: nothing confirms it
])
def test_release_by_loop(map_offset_m, same_cluster, released):
    srv = _server()
    c = _candidate(make_T(np.eye(3), [30.0, 0, 0]))
    out = srv._released_by_loop([c], _consensus(make_T(np.eye(3), [30.0 + map_offset_m, 0, 0]), same_cluster))
    assert out == ({release_key(c.hypothesis)} if released else set())
