"""Outbox: acknowledgements, re-sends and segment renaming on a simulated clock."""

from __future__ import annotations

import numpy as np

from automerge_core.agent.pipeline import AgentConfig, AgentPipeline, DescriptorConfig
from automerge_core.link.outbox import Outbox, OutboxConfig
from automerge_core.types import Keyframe


def _pipeline() -> AgentPipeline:
    return AgentPipeline(AgentConfig(descriptor=DescriptorConfig(model="scancontext")), "robot1")


def _kf(seg: str, i: int, stamp0: int = 1000) -> Keyframe:
    return Keyframe(seg, i, stamp0 + i, np.eye(4), 5.0 * i, np.ones(4, np.float32) / 2, "m",
                    submap=np.zeros((3, 3), np.float32))


def _sent(box: Outbox, kfs: list[Keyframe], now: float) -> list[Keyframe]:
    out = box.add(kfs)
    for kf in out:
        box.mark_sent(kf, now)
    return out


def test_nothing_is_resent_before_the_server_speaks_and_sub_maps_are_not_kept() -> None:
    box = Outbox(OutboxConfig(resend_after_s=5.0), _pipeline())
    out = _sent(box, [_kf("robot1", i) for i in range(3)], 0.0)
    assert all(kf.submap is None for kf in out)
    assert box.due(100.0) == [] and box.unacked() == 3 and box.since_ack_s(100.0) is None


def test_unacknowledged_keyframes_are_resent_once_the_server_had_time() -> None:
    box = Outbox(OutboxConfig(resend_after_s=5.0, resend_batch=2), _pipeline())
    _sent(box, [_kf("robot1", i) for i in range(4)], 0.0)
    assert box.on_ack(["robot1"], [1], [1000], now_s=3.0) == []  # holds keyframe 0; too early for the rest
    assert box.due(3.0) == []
    box.server_alive(6.0)
    again = box.due(6.0)
    assert [kf.index for kf in again] == [1, 2]  # the batch bound
    for kf in again:
        box.mark_sent(kf, 6.0)
    assert [kf.index for kf in box.due(6.0)] == [3]
    assert box.counters["resent"] == 3
    box.on_ack(["robot1"], [4], [1000], now_s=7.0)
    assert box.unacked() == 0 and box.due(50.0) == [] and box.since_ack_s(9.0) == 2.0


def test_an_ack_without_a_segment_means_the_server_lost_it() -> None:
    box = Outbox(OutboxConfig(resend_after_s=1.0), _pipeline())
    _sent(box, [_kf("robot1", i) for i in range(2)], 0.0)
    box.on_ack(["robot1"], [2], [1000], now_s=1.0)
    assert box.unacked() == 0
    box.on_ack([], [], [], now_s=5.0)  # a server that lost its store
    assert box.unacked() == 2 and [kf.index for kf in box.due(5.0)] == [0, 1]


def test_a_segment_the_server_holds_from_an_earlier_run_is_renamed_and_resent() -> None:
    pipe = _pipeline()
    box = Outbox(OutboxConfig(), pipe)
    pipe._start_segment()  # this run's first segment, robot1
    _sent(box, [_kf("robot1", i, stamp0=5000) for i in range(3)], 0.0)
    # the server holds robot1 with another keyframe 0 (an earlier run) and robot1#1
    moved = box.on_ack(["robot1", "robot1#1", "other"], [7, 2, 1], [1000, 2000, 3000], now_s=1.0)
    assert [(kf.segment_id, kf.index) for kf in moved] == [("robot1#2", 0), ("robot1#2", 1), ("robot1#2", 2)]
    assert box.renamed == [("robot1", "robot1#2")] and pipe.segment_id == "robot1#2"
    assert "robot1" not in box.keyframes and box.counters["segments_renamed"] == 1
    assert box.unacked() == 3
    pipe._start_segment()  # the next segment skips every id the server holds
    assert pipe.segment_id == "robot1#3"


def test_indices_must_grow() -> None:
    box = Outbox(OutboxConfig(), _pipeline())
    box.add([_kf("robot1", 0), _kf("robot1", 1)])
    try:
        box.add([_kf("robot1", 1)])
    except ValueError:
        pass
    else:
        raise AssertionError("a repeated index was accepted")
    assert box.find("robot1", 1) is not None and box.find("robot1", 5) is None
