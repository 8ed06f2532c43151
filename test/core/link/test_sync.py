"""SensorSync: the stamp order of scans and IMU samples, whatever the arrival order, on a simulated clock."""

from __future__ import annotations

import random

import numpy as np
import pytest

from automerge_core.errors import ConfigError
from automerge_core.link.sync import SensorSync, SyncConfig, scan_lookahead_ns
from automerge_core.types import ImuSample, Scan

SCAN_NS = 100_000_000  # 10 Hz
IMU_NS = 5_000_000  # 200 Hz
T0 = 1_700_000_000_000_000_000


def _scan(k: int, sweep_s: float = 0.099) -> Scan:
    times = np.linspace(0.0, sweep_s, 8)
    return Scan(stamp_ns=T0 + k * SCAN_NS, points=np.zeros((8, 3)), times_s=times)


def _imu(stamp_ns: int) -> ImuSample:
    return ImuSample(stamp_ns=stamp_ns, linear_acceleration=np.array([0.0, 0.0, 9.8]), angular_velocity=np.zeros(3))


def _cfg(**kw) -> SyncConfig:
    """A replay's sync (never shed, as the agent node runs it with reliable sensors)."""
    return SyncConfig(**{"shed_load": False, **kw})


def _streams(n_scans: int, imu_until_ns: int | None = None):
    """Scans and IMU of a recording, each (log time, item) as a driver publishes them: a
    scan when its sweep is complete, IMU samples as they are measured."""
    scans = [(T0 + k * SCAN_NS + SCAN_NS, _scan(k)) for k in range(n_scans)]
    end = T0 + (n_scans + 1) * SCAN_NS if imu_until_ns is None else imu_until_ns
    imus = [(t, _imu(t)) for t in range(T0 - 5 * IMU_NS, end, IMU_NS)]
    return scans, imus


def _key(item) -> tuple[str, int]:
    return ("scan" if isinstance(item, Scan) else "imu", int(item.stamp_ns))


def _offline(scans, imus, config: SyncConfig | None = None) -> list[tuple[str, int]]:
    """What `automerge merge` feeds the pipeline: the bag in log-time order through the sync."""
    sync = SensorSync(config or _cfg())
    out = []
    for _, item in sorted(scans + imus, key=lambda e: (e[0], isinstance(e[1], Scan))):
        (sync.add_imu if isinstance(item, ImuSample) else sync.add_scan)(item)
        out += sync.pop()
    out += sync.flush()
    return [_key(i) for i in out]


def _online(arrivals, config: SyncConfig | None = None, tick_s: float = 0.05, tail_s: float = 10.0):
    """arrivals: (wall s, item) in any order across topics. Pops after every arrival and on a
    timer tick, as the node does; the stream ends with an idle flush."""
    sync = SensorSync(config or _cfg())
    arrivals = sorted(arrivals, key=lambda e: e[0])
    out, t = [], 0.0
    end = arrivals[-1][0] + tail_s
    i = 0
    while t <= end:
        while i < len(arrivals) and arrivals[i][0] <= t:
            now, item = arrivals[i]
            (sync.add_imu if isinstance(item, ImuSample) else sync.add_scan)(item, now)
            out += sync.pop(now)
            i += 1
        out += sync.pop(t)
        t += tick_s
    out += sync.flush()
    return [_key(x) for x in out], sync


def _canonical(scans, imus, lookahead_ns: int) -> list[tuple[str, int]]:
    """The rule itself: every IMU sample up to a scan's stamp + lookahead, then the scan."""
    out, j = [], 0
    stamps = [s.stamp_ns for _, s in imus]
    for _, s in scans:
        while j < len(stamps) and stamps[j] <= s.stamp_ns + lookahead_ns:
            out.append(("imu", stamps[j]))
            j += 1
        out.append(("scan", s.stamp_ns))
    return out + [("imu", s) for s in stamps[j:]]


def test_offline_order_is_the_stamp_rule() -> None:
    scans, imus = _streams(30)
    la = scan_lookahead_ns(scans[0][1])
    assert la == 99_000_000  # the sweep's last point
    assert _offline(scans, imus) == _canonical(scans, imus, la)


@pytest.mark.parametrize("seed", range(6))
def test_any_delivery_delay_gives_the_offline_order(seed: int) -> None:
    """Scans and IMU delivered with independent, varying delays (an agent behind its
    sensors, its queues seconds late, bursts) give exactly the offline sequence."""
    rng = random.Random(seed)
    scans, imus = _streams(60)
    offline = _offline(scans, imus)

    def deliver(stream, max_delay_s):
        out, last = [], 0.0
        for log_ns, item in stream:
            t = max(last, (log_ns - T0) * 1e-9 + rng.uniform(0.0, max_delay_s))  # per topic in order
            out.append((t, item))
            last = t
        return out

    arrivals = deliver(scans, rng.choice([0.01, 0.5, 2.0])) + deliver(imus, rng.choice([0.01, 1.0, 2.5]))
    online, sync = _online(arrivals)
    assert online == offline
    assert sync.stats["scans_without_imu"] == 0


def test_a_late_imu_is_waited_for_however_many_scans_wait() -> None:
    """No cap on waiting scans: 200 scans (20 s) ahead of an IMU that is still arriving."""
    scans, imus = _streams(200)
    arrivals = [((log - T0) * 1e-9, s) for log, s in scans]
    arrivals += [(20.0 + k * 0.004, m) for k, (_, m) in enumerate(imus)]  # all 20 s late, then fast
    # keep the IMU alive in wall time meanwhile: a trickle of its oldest samples first
    online, sync = _online(arrivals, _cfg(imu_silence_wall_s=25.0))
    assert online == _offline(scans, imus)
    assert sync.stats["scans_without_imu"] == 0


def test_bursty_imu_every_two_seconds_is_alive() -> None:
    scans, imus = _streams(100)
    arrivals = [((log - T0) * 1e-9, s) for log, s in scans]
    arrivals += [(2.0 * (1 + int((log - T0) * 1e-9 // 2.0)), m) for log, m in imus]  # one burst per 2 s
    online, sync = _online(arrivals)
    assert online == _offline(scans, imus)
    assert sync.stats["scans_without_imu"] == 0


def test_a_gap_in_imu_stamps_while_it_streams_changes_nothing() -> None:
    scans, imus = _streams(50)
    gap = [(log, m) for log, m in imus if not T0 + 2 * 10**9 < m.stamp_ns < T0 + int(2.3e9)]
    online, sync = _online([((log - T0) * 1e-9, x) for log, x in scans + gap])
    assert online == _offline(scans, gap)
    assert sync.stats["scans_without_imu"] == 0


def test_an_imu_that_stops_for_good_is_given_up_after_the_silence_and_reported() -> None:
    stop_ns = T0 + 3 * 10**9
    scans, imus = _streams(80, imu_until_ns=stop_ns)
    cfg = _cfg(imu_silence_s=0.5, imu_silence_wall_s=3.0)
    online, sync = _online([((log - T0) * 1e-9, x) for log, x in scans + imus], cfg)
    # the same items in the same order as offline (nothing is lost, nothing reordered)
    assert online == _offline(scans, imus, cfg)
    without = sync.stats["scans_without_imu"]
    assert 45 <= without <= 52, without  # the scans after the IMU's last stamp, but its last sweep
    events = sync.take_events()
    assert events and events[0].kind == "scan_without_imu" and events[0].reason == "imu_silent"
    assert events[0].stamp_ns == stop_ns - SCAN_NS  # the first scan whose sweep the IMU did not cover


def test_the_wait_for_a_dead_imu_is_bounded_by_the_wall_silence() -> None:
    stop_ns = T0 + 1 * 10**9
    scans, imus = _streams(60, imu_until_ns=stop_ns)
    sync = SensorSync(_cfg(imu_silence_wall_s=3.0))
    for log, m in imus:
        sync.add_imu(m, (log - T0) * 1e-9)
    for log, s in scans[:20]:
        sync.add_scan(s, (log - T0) * 1e-9)
    released = [x for x in sync.pop(2.0) if isinstance(x, Scan)]
    assert len(released) == 9  # those the IMU covered; the rest wait: it may only be late
    assert not [x for x in sync.pop(3.9) if isinstance(x, Scan)]  # 2.9 s of silence: still waiting
    later = [x for x in sync.pop(4.1) if isinstance(x, Scan)]  # 3.1 s: silent, go on
    assert len(later) == 11 and sync.stats["scans_without_imu"] == 11


def test_a_robot_without_an_imu() -> None:
    scans, _ = _streams(10)
    sync = SensorSync(_cfg(expect_imu=False))
    for log, s in scans:
        sync.add_scan(s, (log - T0) * 1e-9)
    assert len(sync.pop(1.1)) == 10 and sync.stats["scans_without_imu"] == 0
    sync = SensorSync(_cfg(expect_imu=True, imu_silence_wall_s=3.0))
    for log, s in scans:
        sync.add_scan(s, (log - T0) * 1e-9)
    assert sync.pop(1.1) == []  # the first scan waits for an IMU that may still show up
    assert len(sync.pop(3.2)) == 10
    assert sync.take_events()[0].reason == "no_imu"


def test_late_imu_samples_of_a_released_scan_are_dropped_and_counted() -> None:
    sync = SensorSync(_cfg(expect_imu=False))
    sync.add_scan(_scan(0), 0.0)
    assert sync.pop(0.0)
    sync.add_imu(_imu(T0 + 10_000_000), 0.1)  # inside the released scan's sweep
    assert sync.stats["imu_late_dropped"] == 1


def test_shedding_skips_every_other_scan_while_lagging_and_never_an_imu() -> None:
    scans, imus = _streams(100)
    sync = SensorSync(SyncConfig(shed_load=True, max_lag_s=1.0))
    for log, m in imus:
        sync.add_imu(m, (log - T0) * 1e-9)
    for log, s in scans:
        sync.add_scan(s, (log - T0) * 1e-9)  # all received on time...
    # ...and processed from t = 10.2 s on: the head scan is 10 s behind its sensor
    out, t = [], 10.2
    while sync.waiting_scans:
        out += sync.pop(t, max_scans=1)
        t += 0.01
    kept = [x for x in out if isinstance(x, Scan)]
    last_ns = scans[-1][1].stamp_ns + 99_000_000
    assert [x.stamp_ns for x in out if isinstance(x, ImuSample)] == [m.stamp_ns for _, m in imus
                                                                       if m.stamp_ns <= last_ns]
    assert sync.stats["scans_shed"] == 100 - len(kept) >= 40
    gaps = np.diff([s.stamp_ns for s in kept]) * 1e-9
    assert gaps.max() <= 0.2 + 1e-9  # whole scans skipped, never two in a row
    assert [e.kind for e in sync.take_events()][:1] == ["shedding"]


def test_lag_is_seconds_behind_the_sensor_whatever_the_clock_offset() -> None:
    sync = SensorSync(_cfg(expect_imu=False))
    offset = 12345.0  # sensor clock and wall clock unrelated
    for k in range(10):
        sync.add_scan(_scan(k), offset + k * 0.1 + 0.02)
    assert sync.lag_s(offset + 0.92) == pytest.approx(0.9, abs=1e-6)  # the head (scan 0) is 0.9 s old
    sync.pop(offset + 0.92)
    assert sync.lag_s(offset + 0.92) == pytest.approx(0.0, abs=1e-6)


def test_a_sensor_that_falls_silent_is_no_lag() -> None:
    """Once every scan is out, the lag is what the last one had when it went out: the
    stream ending (or the driver stopping) does not make the agent look behind."""
    sync = SensorSync(_cfg(expect_imu=False))
    for k in range(10):
        sync.add_scan(_scan(k), k * 0.1 + 0.02)
    sync.pop(1.5)  # processed late: the last scan (stamp 0.9 s) went out 0.58 s after it arrived
    assert not sync.waiting_scans
    assert sync.lag_s(1.5) == pytest.approx(0.58, abs=1e-6)
    assert sync.lag_s(31.5) == pytest.approx(0.58, abs=1e-6)  # 30 s of silence later
    sync.add_scan(_scan(400), 40.02)  # the sensor again (stamp 40 s): a waiting scan's age counts
    assert sync.lag_s(40.52) == pytest.approx(0.5, abs=1e-6)


def test_a_backlog_past_its_bound_is_thinned_evenly_keeping_its_ends() -> None:
    """A live agent takes every scan into the sync, so the sync bounds the backlog: past
    max_waiting_scans it sheds the scan with the closest neighbours, never the oldest or the
    newest. A driver's queue that overflowed dropped its oldest scans in a block instead: the
    gap lost the odometry in a fast turn."""
    sync = SensorSync(SyncConfig(expect_imu=False, shed_load=True, max_waiting_scans=10))
    for k in range(40):  # nothing processed while 40 arrive
        sync.add_scan(_scan(k), k * 0.1)
    assert sync.waiting_scans == 10 and sync.stats["scans_shed"] == 30
    assert [e.kind for e in sync.take_events()] == ["shedding"]
    stamps = [s.stamp_ns for s in sync.flush() if isinstance(s, Scan)]
    assert stamps[0] == T0 and stamps[-1] == T0 + 39 * SCAN_NS  # the span is kept
    gaps = np.diff(stamps) / SCAN_NS
    assert gaps.max() <= 2 * gaps.min() and gaps.max() <= 8, gaps  # spread evenly, no block lost


def test_a_replay_and_an_offline_run_are_never_thinned() -> None:
    replay = SensorSync(SyncConfig(expect_imu=False, shed_load=False, max_waiting_scans=10))
    offline = SensorSync(SyncConfig(expect_imu=False, shed_load=True, max_waiting_scans=10))
    for k in range(40):
        replay.add_scan(_scan(k), k * 0.1)
        offline.add_scan(_scan(k))
    assert replay.waiting_scans == offline.waiting_scans == 40


def test_no_scan_is_shed_for_lag_while_the_odometry_recovers() -> None:
    sync = SensorSync(SyncConfig(expect_imu=False, shed_load=True, max_lag_s=1.0))
    for k in range(60):
        sync.add_scan(_scan(k), k * 0.1)
    sync.hold_shedding = True  # the agent: its last registration was not plain ICP
    held = sync.pop(8.0, max_scans=20)  # 8 s behind
    assert [s.stamp_ns for s in held] == [T0 + k * SCAN_NS for k in range(20)]
    sync.hold_shedding = False
    out = sync.pop(8.0, max_scans=10)
    assert sync.stats["scans_shed"] == 10 and len(out) == 10  # every other one, now
    assert np.diff([s.stamp_ns for s in out]).tolist() == [2 * SCAN_NS] * 9


def test_the_backlog_bound_is_validated() -> None:
    with pytest.raises(ConfigError, match="max_waiting_scans"):
        SyncConfig(max_waiting_scans=2).validate()
