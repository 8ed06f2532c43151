"""The agent's send budget (automerge_core.link.budget) on a simulated clock."""

from __future__ import annotations

import pytest

from automerge_core.errors import ConfigError
from automerge_core.link.budget import DESCRIPTOR, GEOMETRY, BudgetConfig, RateMeter, SendBudget


def test_no_budget_sends_everything_at_once() -> None:
    b = SendBudget(BudgetConfig(), now_s=0.0)
    for k in range(5):
        b.offer(GEOMETRY, k, f"g{k}", 300_000, 0.0)
    assert [item for _, item in b.release(0.0)] == [f"g{k}" for k in range(5)]


def test_budget_holds_the_long_run_rate_and_bounds_bursts() -> None:
    rate, burst, size = 10_000.0, 30_000, 4_000
    b = SendBudget(BudgetConfig(bytes_per_s=rate, burst_bytes=burst, geometry_lease_s=0.0), now_s=0.0)
    for k in range(200):
        b.offer(GEOMETRY, k, k, size, 0.0)
    first = b.release(0.0)
    # a full bucket: at most burst plus one message at once
    assert len(first) * size <= burst + size and len(first) >= burst // size
    sent = len(first)
    t = 0.0
    while t < 50.0:
        t += 0.05
        sent += len(b.release(t))
    # after 50 s: burst + 50 s of rate, within one message
    assert abs(sent * size - (burst + rate * 50.0)) <= size + 1e-6, sent
    assert b.sent[GEOMETRY].total_b == sent * size


def test_descriptors_go_before_geometry_and_waiting_copies_are_not_queued_twice() -> None:
    b = SendBudget(BudgetConfig(bytes_per_s=1_000.0, burst_bytes=1_000), now_s=0.0)
    assert b.offer(GEOMETRY, ("s", 0), "g0", 900, 0.0)
    assert b.offer(DESCRIPTOR, ("s", 0), "d0", 600, 0.0)
    assert b.offer(DESCRIPTOR, ("s", 1), "d1", 600, 0.0)
    assert not b.offer(DESCRIPTOR, ("s", 1), "d1 again", 600, 0.0)  # a re-send while the first waits
    assert b.counters["duplicates_dropped"] == 1
    out = []
    t = 0.0
    while len(out) < 3:
        out += [item for _, item in b.release(t)]
        t += 0.1
    assert out == ["d0", "d1", "g0"]
    assert b.max_wait_s >= 0.25  # g0 waited until the bucket refilled past the descriptors
    assert b.max_wait_of(GEOMETRY) == b.max_wait_s and b.max_wait_of(DESCRIPTOR) < 0.15  # d1: one tick


def test_a_stopping_agent_releases_everything() -> None:
    b = SendBudget(BudgetConfig(bytes_per_s=10.0, burst_bytes=10), now_s=0.0)
    for k in range(3):
        b.offer(DESCRIPTOR, k, k, 1_000, 0.0)
    assert len(b.release(0.0)) == 1
    assert b.waiting_bytes() == 2_000 and b.oldest_wait_s(2.0) == 2.0
    assert [i for _, i in b.release(0.0, everything=True)] == [1, 2]
    assert b.waiting(DESCRIPTOR) == 0


def test_rate_meter_window() -> None:
    m = RateMeter(window_s=10.0)
    for t in range(20):
        m.add(1_000, float(t))
    assert m.rate_bps(19.0) == pytest.approx(1_000.0)
    assert m.rate_bps(100.0) == 0.0 and m.total_b == 20_000


def test_bad_budget_is_a_config_error() -> None:
    with pytest.raises(ConfigError):
        SendBudget(BudgetConfig(bytes_per_s=-1.0), now_s=0.0)


def test_a_waiting_sub_map_not_asked_for_again_expires_and_a_renewed_one_stays() -> None:
    b = SendBudget(BudgetConfig(bytes_per_s=100.0, burst_bytes=100, geometry_lease_s=12.0), now_s=0.0)
    b.offer(DESCRIPTOR, "d", "d", 2_000, 0.0)  # the bucket is in debt for the next 19 s
    b.offer(GEOMETRY, "old", "old", 100, 0.0)
    b.offer(GEOMETRY, "asked again", "asked again", 100, 0.0)
    assert [i for _, i in b.release(0.0)] == ["d"]
    for t in (5.0, 10.0, 13.0, 15.0, 19.0):
        if t != 13.0:  # the server asks every 5 s while it needs the sub-map
            assert not b.offer(GEOMETRY, "asked again", "asked again", 100, t)
        assert b.release(t) == []
        if t == 13.0:
            assert b.counters["geometry_expired"] == 1 and b.waiting(GEOMETRY) == 1
    assert [i for _, i in b.release(21.0)] == ["asked again"]
