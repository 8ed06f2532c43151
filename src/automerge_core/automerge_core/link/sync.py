"""Sensor synchronisation: scans and IMU samples merged into one stream in stamp order.

The agent pipeline must see the same sequence live as offline, whatever the
load, or its odometry (and every keyframe after it) differs. The sequence is a
function of the stamps alone::

    for each scan, in the order the scans come:
        every IMU sample with stamp <= scan.stamp + lookahead, in stamp order
        then the scan

where ``lookahead`` is the end of the scan's own sweep (the largest per-point
time, 0 when the scan has none, at most ``max_lookahead_s``): the odometry
deskews and propagates the tilt to the middle of the sweep with the gyro, so a
scan needs the samples of its whole sweep. A scan waits at the head of the
queue until the IMU has passed it (a sample with a later stamp arrived), so the
set of samples fed before it does not depend on when messages arrived.

A scan goes on without its samples only when the IMU is *silent*:

- sensor time: the scans have run ``imu_silence_s`` ahead of the newest IMU
  stamp (an IMU publishes at 100-1000 Hz; half a second without a stamp is not
  jitter), and
- wall time (online only): no IMU sample at all has arrived for
  ``imu_silence_wall_s``. While samples keep arriving, whatever their stamps,
  the stream is alive and is waited for: an agent that falls behind its
  sensors sees old IMU stamps because its own queues are late, not because the
  IMU stopped. Three seconds is longer than any stall of a loaded process seen
  here (the IMU callback runs in a thread of its own) and short enough that a
  robot whose IMU died loses three seconds once. A robot with no IMU at all
  waits that long for its first scan, unless ``expect_imu`` is false.

Offline (``now_s=None``) only the sensor-time rule applies, and the end of the
bag releases everything (:meth:`SensorSync.flush`). The IMU is also given up
when its stamps stay ``imu_max_lag_s`` behind while it keeps arriving (a clock
other than the LiDAR's). Every scan released without its samples is counted
(``stats["scans_without_imu"]``) and reported at once (:attr:`SensorSync.events`).

Load shedding (``shed_load``, for live drivers whose messages are lost anyway
when the agent falls behind): while the agent is more than ``max_lag_s`` behind
its sensor, every other waiting scan is skipped whole (never an IMU sample), so
the odometry sees consecutive sweeps at a lower rate instead of a gap. Two
refinements, both measured on the demo's seg_02 (a 3.6 rad/s turn where a scan
takes up to 5 s to register, README Results):

- The backlog is bounded here (``max_waiting_scans``), not by the driver's DDS
  queue, which drops its oldest scans in a block: the gap that leaves broke the
  odometry in the turn (a second segment in every run). Past the bound, the
  waiting scan whose neighbours are closest in time is shed (never the oldest
  or the newest), so the backlog keeps its span at the most even spacing.
- While the odometry recovers (``hold_shedding``, set by the agent when the last
  registration was implausible or not plain ICP), nothing is shed for lag: the
  scans right after a hard one are the ones that bring the chain back, and
  skipping every other one there lost it (two runs in three).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.types import ImuSample, Scan

__all__ = ["SyncConfig", "SensorSync", "SyncEvent", "scan_lookahead_ns"]


@dataclass
class SyncConfig:
    """How an agent merges its scan and IMU streams (see the module docstring).

    expect_imu: wait for an IMU at start-up (the first scan waits up to
        ``imu_silence_wall_s`` for a first sample); false for a robot without one.
    imu_silence_s: sensor time [s] the scans may run ahead of the newest IMU stamp
        before the IMU counts as silent (0.05-5).
    imu_silence_wall_s: wall time [s] without any IMU arrival before it counts as
        silent online (>= 0.1).
    imu_max_lag_s: sensor time [s] the IMU's stamps may stay behind the scans while
        samples keep arriving before they are taken as another clock's (> imu_silence_s).
    max_lookahead_s: cap on a scan's lookahead [s] (a sweep lasts 0.05-0.2 s).
    shed_load: skip whole scans while the agent lags; the agent node applies it only to
        best-effort (live) sensors: a reliable replay loses nothing and is never shed.
    max_lag_s: lag behind the sensor [s] beyond which scans are shed.
    max_waiting_scans: most scans waiting to be processed (live only, with
        ``shed_load``); past it the most closely spaced one is shed (>= 3; 100 is
        10 s of a 10 Hz LiDAR, a few MB).
    """

    expect_imu: bool = True
    imu_silence_s: float = 0.5
    imu_silence_wall_s: float = 3.0
    imu_max_lag_s: float = 30.0
    max_lookahead_s: float = 0.5
    shed_load: bool = True
    max_lag_s: float = 1.0
    max_waiting_scans: int = 100

    def validate(self) -> None:
        if not 0.05 <= self.imu_silence_s <= 5.0:
            raise ConfigError("sync.imu_silence_s must be in [0.05, 5] s")
        if self.imu_silence_wall_s < 0.1:
            raise ConfigError("sync.imu_silence_wall_s must be >= 0.1 s")
        if self.imu_max_lag_s <= self.imu_silence_s:
            raise ConfigError("sync.imu_max_lag_s must exceed sync.imu_silence_s")
        if not 0.0 <= self.max_lookahead_s <= 1.0:
            raise ConfigError("sync.max_lookahead_s must be in [0, 1] s")
        if self.max_lag_s <= 0:
            raise ConfigError("sync.max_lag_s must be > 0")
        if self.max_waiting_scans < 3:
            raise ConfigError("sync.max_waiting_scans must be >= 3 (the oldest and the newest are never shed)")


@dataclass(frozen=True)
class SyncEvent:
    """Something the agent must report at once: ``kind`` is "scan_without_imu" (with
    ``reason`` "imu_silent", "no_imu" or "imu_clock") or "shedding" / "caught_up"."""

    kind: str
    stamp_ns: int
    count: int
    reason: str = ""
    lag_s: float = 0.0


def scan_lookahead_ns(scan: Scan, max_lookahead_s: float = 0.5) -> int:
    """Nanoseconds after its stamp that a scan's sweep ends (its largest per-point time)."""
    times = scan.times_s
    if times is None or len(times) == 0:
        return 0
    t_max = float(np.max(times))
    if not math.isfinite(t_max) or t_max <= 0.0:
        return 0
    return int(round(min(t_max, max_lookahead_s) * 1e9))


@dataclass
class _Queued:
    scan: Scan
    horizon_ns: int  # stamp + lookahead: the IMU must pass this
    arrival_s: float | None


@dataclass
class SensorSync:
    """Merges scans and IMU samples into the stamp order above.

    Feed it with :meth:`add_scan` and :meth:`add_imu` as messages arrive (``now_s``:
    a monotonic wall clock in seconds, or None offline), take what is ready with
    :meth:`pop` (a list of ImuSample and Scan, in the order the pipeline must see
    them), and :meth:`flush` at the end of a stream.
    """

    config: SyncConfig = field(default_factory=SyncConfig)
    stats: dict[str, int] = field(default_factory=lambda: {
        "scans_without_imu": 0, "imu_late_dropped": 0, "scans_shed": 0})
    events: list[SyncEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.config.validate()
        self._scans: deque[_Queued] = deque()
        self._imu: list[tuple[int, int, ImuSample]] = []  # (stamp, arrival order, sample), sorted
        self._imu_seq = 0
        self._newest_imu_ns: int | None = None  # largest IMU stamp seen
        self._released_ns: int | None = None  # IMU up to here went out (later ones only)
        self._last_imu_arrival_s: float | None = None
        self._first_scan_arrival_s: float | None = None
        self._newest_scan_ns: int | None = None
        self._latency_floor_s: float | None = None  # min over scans of (arrival - stamp)
        self._last_scan_out_ns: int | None = None
        self._last_scan_out_s: float | None = None  # when it went out (pop's now_s)
        self._shedding = False
        self._shed_next = False
        # True while the odometry recovers (set by the caller): no scan is shed for lag
        self.hold_shedding = False

    # ------------------------------------------------------------------ input
    def add_imu(self, sample: ImuSample, now_s: float | None = None) -> None:
        stamp = int(sample.stamp_ns)
        if now_s is not None:
            self._last_imu_arrival_s = now_s
        if self._released_ns is not None and stamp <= self._released_ns:
            self.stats["imu_late_dropped"] += 1  # its scan already went out without it
            return
        self._newest_imu_ns = stamp if self._newest_imu_ns is None else max(self._newest_imu_ns, stamp)
        bisect.insort(self._imu, (stamp, self._imu_seq, sample), key=lambda e: (e[0], e[1]))
        self._imu_seq += 1

    def add_scan(self, scan: Scan, now_s: float | None = None) -> None:
        stamp = int(scan.stamp_ns)
        if now_s is not None:
            if self._first_scan_arrival_s is None:
                self._first_scan_arrival_s = now_s
            offset = now_s - stamp * 1e-9
            self._latency_floor_s = offset if self._latency_floor_s is None else min(self._latency_floor_s, offset)
        self._newest_scan_ns = stamp if self._newest_scan_ns is None else max(self._newest_scan_ns, stamp)
        self._scans.append(_Queued(scan, stamp + scan_lookahead_ns(scan, self.config.max_lookahead_s), now_s))
        if self.config.shed_load and now_s is not None and len(self._scans) > self.config.max_waiting_scans:
            self._thin(now_s)

    # ------------------------------------------------------------------ output
    @property
    def waiting_scans(self) -> int:
        return len(self._scans)

    @property
    def last_imu_arrival_s(self) -> float | None:
        """Wall time of the latest IMU arrival (None offline or before the first)."""
        return self._last_imu_arrival_s

    def lag_s(self, now_s: float) -> float:
        """Seconds the agent is behind its sensor: the age now of the oldest scan not yet
        processed, less the smallest latency seen (which absorbs any offset between the
        sensor's clock and ours). When none waits, the age the last released scan had when
        it went out: a sensor that fell silent (a bag that ended, a driver that stopped) is
        no lag, and counting the silence made an idle agent report itself behind (the
        demo's last diagnostics, 30 s after each stream's end, read 30 s too much)."""
        if self._latency_floor_s is None:
            return 0.0
        if self._scans:
            stamp, at_s = self._scans[0].scan.stamp_ns, now_s
        elif self._last_scan_out_ns is not None:
            stamp = self._last_scan_out_ns
            at_s = now_s if self._last_scan_out_s is None else self._last_scan_out_s
        else:
            return 0.0
        return max(0.0, at_s - stamp * 1e-9 - self._latency_floor_s)

    def pop(self, now_s: float | None = None, *, max_scans: int | None = None) -> list[ImuSample | Scan]:
        """The items ready now, in pipeline order (at most ``max_scans`` scans)."""
        out: list[ImuSample | Scan] = []
        n = 0
        while self._scans and (max_scans is None or n < max_scans):
            head = self._scans[0]
            verdict = self._verdict(head, now_s)
            if verdict == "wait":
                break
            self._scans.popleft()
            self._last_scan_out_ns, self._last_scan_out_s = head.scan.stamp_ns, now_s
            self._release_imu(head.horizon_ns, out)
            if verdict not in ("covered", "no_imu_expected"):
                self.stats["scans_without_imu"] += 1
                self.events.append(SyncEvent("scan_without_imu", head.scan.stamp_ns,
                                             self.stats["scans_without_imu"], verdict))
            if self._shed(head, now_s):
                continue
            out.append(head.scan)
            n += 1
        return out

    def flush(self) -> list[ImuSample | Scan]:
        """End of stream: every waiting item, in pipeline order (IMU up to each scan's horizon)."""
        out: list[ImuSample | Scan] = []
        while self._scans:
            head = self._scans.popleft()
            covered = self._newest_imu_ns is not None and self._newest_imu_ns > head.horizon_ns
            self._release_imu(head.horizon_ns, out)
            if not covered and self._newest_imu_ns is not None:
                self.stats["scans_without_imu"] += 1
                self.events.append(SyncEvent("scan_without_imu", head.scan.stamp_ns,
                                             self.stats["scans_without_imu"], "end_of_stream"))
            out.append(head.scan)
        self._release_imu(None, out)
        return out

    def take_events(self) -> list[SyncEvent]:
        events, self.events = self.events, []
        return events

    # ------------------------------------------------------------------ rules
    def _verdict(self, q: _Queued, now_s: float | None) -> str:
        """"covered", a reason to go on without the IMU, or "wait"."""
        c = self.config
        newest = self._newest_imu_ns
        if newest is not None and newest > q.horizon_ns:
            return "covered"
        ahead_s = ((self._newest_scan_ns or q.scan.stamp_ns) - (newest if newest is not None else 0)) * 1e-9
        if newest is None:
            if not c.expect_imu:
                return "no_imu_expected"
            if now_s is None:  # offline: a bag without IMU samples before its scans moved on
                return "no_imu" if self._sensor_silent(q) else "wait"
            return "no_imu" if now_s - (self._first_scan_arrival_s or now_s) >= c.imu_silence_wall_s else "wait"
        if now_s is None:
            return "imu_silent" if ahead_s > c.imu_silence_s else "wait"
        wall_silent = now_s - (self._last_imu_arrival_s or now_s) >= c.imu_silence_wall_s
        if ahead_s > c.imu_silence_s and wall_silent:
            return "imu_silent"
        if (q.scan.stamp_ns - newest) * 1e-9 > c.imu_max_lag_s:
            return "imu_clock"
        return "wait"

    def _sensor_silent(self, q: _Queued) -> bool:
        return ((self._newest_scan_ns or q.scan.stamp_ns) - q.scan.stamp_ns) * 1e-9 > self.config.imu_silence_s

    def _release_imu(self, horizon_ns: int | None, out: list[ImuSample | Scan]) -> None:
        k = len(self._imu) if horizon_ns is None else bisect.bisect_right(self._imu, horizon_ns, key=lambda e: e[0])
        out.extend(e[2] for e in self._imu[:k])
        del self._imu[:k]
        if horizon_ns is not None:
            self._released_ns = horizon_ns if self._released_ns is None else max(self._released_ns, horizon_ns)

    def _thin(self, now_s: float) -> None:
        """Shed the waiting scan whose neighbours are closest in time (of equals, the newest;
        never the oldest or the newest scan): the backlog keeps its span, evenly spaced."""
        stamps = np.fromiter((q.scan.stamp_ns for q in self._scans), np.int64, len(self._scans))
        span_from_newest = (stamps[2:] - stamps[:-2])[::-1]
        del self._scans[len(self._scans) - 2 - int(np.argmin(span_from_newest))]
        self.stats["scans_shed"] += 1
        if not self._shedding:
            self._shedding = True
            self.events.append(SyncEvent("shedding", int(stamps[-1]), self.stats["scans_shed"],
                                         lag_s=self.lag_s(now_s)))

    def _shed(self, q: _Queued, now_s: float | None) -> bool:
        """True when this scan is skipped to catch up (live drivers only)."""
        if not self.config.shed_load or now_s is None or self.hold_shedding:
            return False
        lag = self.lag_s(now_s)
        if lag > self.config.max_lag_s:
            if not self._shedding:
                self._shedding = True
                self.events.append(SyncEvent("shedding", q.scan.stamp_ns, self.stats["scans_shed"], lag_s=lag))
            self._shed_next = not self._shed_next
            if self._shed_next:
                self.stats["scans_shed"] += 1
                return True
            return False
        if self._shedding:
            self._shedding = False
            self.events.append(SyncEvent("caught_up", q.scan.stamp_ns, self.stats["scans_shed"], lag_s=lag))
        return False
