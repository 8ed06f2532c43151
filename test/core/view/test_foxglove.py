"""results.mcap read back with an independent reader (the mcap package): channels, schemas,
a snapshot per server update, and what the messages hold."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

foxglove = pytest.importorskip("foxglove")
mcap_reader = pytest.importorskip("mcap.reader")

from automerge_core.offline.merge import cluster_map  # noqa: E402
from automerge_core.server.loop import serve  # noqa: E402
from automerge_core.server.merge_server import MergeServer, ServerConfig  # noqa: E402
from automerge_core.testing.server_synth import scenario  # noqa: E402
from automerge_core.view.foxglove import MergeView, ViewConfig, record  # noqa: E402


def test_results_mcap_holds_a_snapshot_per_update(tmp_path) -> None:
    segs = scenario()
    kfs = [dataclasses.replace(kf, submap=None) for s in segs.values() for kf in s.keyframes]
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    ctx = foxglove.Context()
    path = tmp_path / "results.mcap"
    writer = record(path, ctx)
    view = MergeView(ctx, ViewConfig(map_period_s=0.0))
    results = []

    def snapshot(r) -> None:
        results.append(r)
        view.snapshot(r, lambda s, i: submaps[(s, i)], len(results) * 10**9)

    server = MergeServer(ServerConfig())
    final = serve(server, kfs, lambda s, i: submaps[(s, i)], update_every=40, on_result=snapshot)
    writer.close()
    server.close()
    n = len(results)
    assert n >= 3 and final.clusters == [["A", "B", "C"], ["D"]]

    by_topic: dict[str, list] = {}
    schemas: dict[str, tuple[str, str]] = {}
    with path.open("rb") as f:
        for schema, channel, message in mcap_reader.make_reader(f).iter_messages():
            by_topic.setdefault(channel.topic, []).append(message)
            schemas[channel.topic] = (schema.name, schema.encoding)
    assert schemas["/automerge/trajectories"] == ("foxglove.SceneUpdate", "protobuf")
    assert schemas["/automerge/loop_closures"] == ("foxglove.SceneUpdate", "protobuf")
    assert schemas["/automerge/status"] == ("automerge.MergeStatus", "jsonschema")
    assert schemas["/automerge/map/A"] == ("foxglove.PointCloud", "protobuf")
    assert {t for t in schemas if t.startswith("/automerge/robots/")} == {f"/automerge/robots/{a}/pose" for a in "ABCD"}
    assert schemas["/automerge/robots/A/pose"] == ("foxglove.PoseInFrame", "protobuf")
    for topic in ("/automerge/trajectories", "/automerge/loop_closures", "/automerge/status"):
        assert len(by_topic[topic]) == n, topic  # one per update
    assert [m.log_time for m in by_topic["/automerge/status"]] == [k * 10**9 for k in range(1, n + 1)]
    status = [json.loads(m.data) for m in by_topic["/automerge/status"]]
    assert status[-1]["clusters"] == final.clusters and status[-1]["revision"] == final.revision
    assert status[0]["clusters"] != final.clusters  # the recording shows the merge as it grew
    # the last map of the big cluster: its points, float32 x, y, z
    data = by_topic["/automerge/map/A"][-1].data
    expected = cluster_map(final, 0, lambda s, i: submaps[(s, i)], ViewConfig().map_voxel_m)
    assert len(expected) > 100 and bytes(np.ascontiguousarray(expected, "<f4").tobytes()) in data
