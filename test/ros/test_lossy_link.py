"""The demo's processes on tiny behind a bad link (automerge_fault_relay: 20% of descriptors,
geometry and geometry requests dropped, 10% duplicated, the rest reordered): nothing lost,
nothing counted twice, and still no false merge."""

from __future__ import annotations

import json
import subprocess

import pytest

pytest.importorskip("rclpy")

from ros.procs import assert_targets_but_time_to_merge  # noqa: E402


@pytest.mark.slow
def test_demo_on_tiny_through_a_lossy_link_loses_nothing(tiny_dataset, ros_domain, tmp_path, repo_root) -> None:
    out = tmp_path / "lossy"
    proc = subprocess.run(
        ["automerge", "demo", "--preset", "tiny", "--seed", "0", "--data", str(tiny_dataset.parent),
         "--out", str(out), "--stagger-s", "4", "--order-seed", "5", "--timeout-s", "400",
         "--config-dir", str(repo_root / "config"), "--lossy-link", "0.2"],
        capture_output=True, text=True, timeout=600,
    )
    report = json.loads((out / "report.json").read_text())
    assert_targets_but_time_to_merge(proc, report)
    status = json.loads((out / "status.json").read_text())
    delivery = report["evaluation"]["delivery"]
    agents = sorted(a for a in delivery if not a.startswith("_"))
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    assert agents == sorted(s["name"] for s in gt["segments"])
    for agent in agents:
        d = delivery[agent]
        assert d["sent"] > 0 and d["lost"] == 0, (agent, d)  # every keyframe arrived ...
        assert status["agents"][agent]["keyframes_unacked"] == 0, agent
    # ... exactly once: the server's contiguous count per segment is what the agents sent
    held = dict(zip(status["segments"], status["segment_keyframes"]))
    assert held == {a: delivery[a]["sent"] for a in agents}
    # the link really was bad, and the agents had to make up for it
    assert delivery["_total"]["resent"] > 0
    assert report["evaluation"]["overlaps"]["precision"] == 1.0
    assert status["messages_rejected"] == 0  # re-sends and duplicates are not errors
