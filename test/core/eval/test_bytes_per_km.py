"""The report's bandwidth: the server node's bytes_received per km driven, split by kind."""

from __future__ import annotations

from automerge_core.eval.evaluate import bytes_per_km


def test_bytes_per_km_splits_descriptors_and_geometry():
    received = {"seg_00": {"descriptor": 88_800, "geometry": 250_000, "descriptor_messages": 100,
                           "geometry_messages": 10},
                "seg_01": {"descriptor": 44_400, "geometry": 0}}  # a report written before the counts
    out = bytes_per_km(received, {"seg_00": 500.0, "seg_01": 250.0, "seg_02": 100.0})
    assert out["seg_00"] == {"descriptor": 177_600, "geometry": 500_000, "total": 677_600, "geometry_messages": 10}
    assert out["seg_01"] == {"descriptor": 177_600, "geometry": 0, "total": 177_600, "geometry_messages": 0}
    assert out["seg_02"]["total"] == 0  # a recording that sent nothing
