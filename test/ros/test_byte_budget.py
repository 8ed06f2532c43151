"""A real agent under a byte budget (budget.bytes_per_s): what it sends never runs ahead of
the token bucket, descriptors go before the geometry asked beside them, and nothing is
lost, only delayed."""

from __future__ import annotations

import json
import time
from collections import Counter

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from automerge_msgs.msg import KeyframeGeometry, KeyframeGeometryRequest, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from ros.procs import spawn, stop_process, tail  # noqa: E402

# Sub-maps are about 14 kB in the compact wire format (10 cm): a full bucket of less than one
# lets one go at once (a message goes on a positive balance), and the rest wait for the rate.
# The ten asked for then take about 12 s to drain, ten times what a descriptor may wait behind
# the one sub-map sent before it, so a descriptor stuck behind the geometry shows; the leases
# outlast the drain.
RATE_BPS, BURST_B, LEASE_S = 12_000, 10_000, 60.0


def test_agent_sends_within_its_budget_descriptors_first_and_loses_nothing(tiny_dataset, ros_domain, repo_root,
                                                                            tmp_path) -> None:
    gt = json.loads((tiny_dataset / "ground_truth.json").read_text())
    seg = min(gt["segments"], key=lambda s: s["length_m"])["name"]
    rclpy.init()
    node = rclpy.create_node("test_budget_listener")
    arrivals: list[tuple[float, str, int, object]] = []  # (wall s, kind, serialized bytes, key)
    diag: dict[str, str] = {}
    node.create_subscription(
        SubmapDescriptor, "/automerge/descriptors",
        lambda m: arrivals.append((time.monotonic(), "descriptor", len(serialize_message(m)), m.keyframe_index)),
        qos.DESCRIPTORS)
    node.create_subscription(
        KeyframeGeometry, "/automerge/geometry",
        lambda m: arrivals.append((time.monotonic(), "geometry", len(serialize_message(m)), m.keyframe_index)),
        qos.GEOMETRY)
    node.create_subscription(DiagnosticArray, f"/{seg}/automerge/diagnostics",
                             lambda m: diag.update({kv.key: kv.value for st in m.status for kv in st.values}), 10)
    requests = node.create_publisher(KeyframeGeometryRequest, "/automerge/geometry_requests", qos.GEOMETRY)
    agent = player = None
    try:
        agent = spawn(["automerge_agent", "--ros-args", "-r", f"__ns:=/{seg}",
                       "--params-file", str(repo_root / "config" / "agent.yaml"), "-p", "idle_flush_s:=2.0",
                       "-p", "sensors_reliable:=true", "-p", f"budget.bytes_per_s:={float(RATE_BPS)}",
                       "-p", f"budget.burst_bytes:={BURST_B}", "-p", f"budget.geometry_lease_s:={LEASE_S}"],
                      tmp_path / "agent.log")
        time.sleep(3.0)
        player = spawn(["automerge_player", "--ros-args", "-r", f"__ns:=/{seg}", "-p", f"bag:={tiny_dataset / seg}",
                        "-p", "rate:=1.0", "-p", "topics:=[/points, /imu]"], tmp_path / "player.log")

        def spin_until(cond, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and not cond():
                rclpy.spin_once(node, timeout_sec=0.1)
            return cond()

        # halfway through the drive, ask for the sub-maps of the first ten keyframes: about
        # about 150 kB, many seconds of budget, while the drive goes on making descriptors
        assert spin_until(lambda: sum(k == "descriptor" for _, k, _, _ in arrivals) >= 10, 120), \
            tail(tmp_path / "agent.log")
        asked_at = time.monotonic()
        req = KeyframeGeometryRequest(agent_id=seg, segment_id=seg, keyframe_indices=list(range(10)))
        requests.publish(req)
        requests.publish(req)  # a repeated request while the first copies wait: not sent twice
        assert spin_until(lambda: len({i for _, k, _, i in arrivals if k == "geometry"}) >= 10, 240), \
            tail(tmp_path / "agent.log")
        assert spin_until(lambda: diag.get("stream_flushed") == "1", 120), tail(tmp_path / "agent.log")
        spin_until(lambda: False, 3.0)  # late copies, if any
    finally:
        for p in (player, agent):
            stop_process(p)
        node.destroy_node()
        rclpy.try_shutdown()

    geometry = sorted((a for a in arrivals if a[1] == "geometry"), key=lambda a: a[0])
    descriptors = [a for a in arrivals if a[1] == "descriptor"]
    # every sub-map asked for arrives; the repeated request re-queues only what had already
    # gone (the first one or two, by when the agent took the repeat), not the copies still
    # waiting: those sent twice are a prefix of the request, the rest went once
    assert sorted(set(a[3] for a in geometry)) == list(range(10))
    sent = Counter(a[3] for a in geometry)
    twice = sorted(i for i, n in sent.items() if n == 2)
    assert max(sent.values()) <= 2 and twice == list(range(len(twice))) and len(twice) <= 3, sorted(sent.items())
    assert sorted(a[3] for a in descriptors) == list(range(len(descriptors))), "every descriptor, once"
    assert int(diag["keyframes_sent"]) == len(descriptors)
    # The bucket: over any stretch from the first arrival, the bytes are at most the burst,
    # the budget's rate over the stretch and one message (sent on a positive balance);
    # 1 s of slack for delivery jitter.
    t0 = arrivals[0][0]
    total, biggest = 0, max(a[2] for a in arrivals)
    for t, _, size, _ in sorted(arrivals, key=lambda a: a[0]):
        total += size
        assert total <= BURST_B + RATE_BPS * (t - t0 + 1.0) + biggest, (t - t0, total)
    drain_s = sum(a[2] for a in geometry) / RATE_BPS  # the geometry's bytes at the budget's rate
    assert geometry[-1][0] - asked_at > 0.5 * drain_s, "the geometry was not held back"
    # descriptors made while the geometry waited did not wait behind it: they kept coming
    # while it drained (behind it, none would have come before the last sub-map), and each
    # waited in the agent's queue at most for the one sub-map sent before it on a positive
    # balance (about 1.2 s at this rate), while the last sub-map waited for most of the drain.
    # The queue's own waits, not the gaps between arrivals: those also hold the agent's lag
    # behind the sensor, which a loaded machine stretches (CI saw a 9.7 s gap, then the
    # keyframes of the backlog in a burst).
    during = [a[0] for a in descriptors if asked_at < a[0] < geometry[-1][0]]
    assert len(during) >= 3, "too few descriptors made while the geometry waited (drive too short for the test)"
    waited_descriptor_s = float(diag["budget_max_wait_descriptor_s"])
    waited_geometry_s = float(diag["budget_max_wait_geometry_s"])
    assert waited_geometry_s > 0.5 * drain_s > waited_descriptor_s, (waited_geometry_s, drain_s, waited_descriptor_s)
    assert float(diag["budget_max_wait_s"]) > 1.0 and int(diag["sent_geometry_bytes"]) > 0
