"""The agent pipeline: LiDAR stream in, keyframes (pose, descriptor, sub-map) out.

One :class:`AgentPipeline` per robot, driven one message at a time (the ROS
node calls it from its callbacks, the offline helpers from a bag)::

    pipe = AgentPipeline(AgentConfig(), agent_id="robot1")
    pipe.add_imu(sample)               # whenever an IMU sample arrives
    keyframes = pipe.add_scan(scan)    # keyframes whose sub-maps just became final
    ...
    keyframes += pipe.finish()         # end of stream: the pending ones

Stages: input sanity -> :class:`~automerge_core.agent.odometry.Odometry` (KISS-ICP,
deskewing, gravity) -> :class:`~automerge_core.agent.submap.SubmapBuilder` (dense local
map, keyframe every ``keyframe.spacing_m``, sub-maps) -> descriptor from the
registry -> bounded store of the downsampled sub-maps the server may request.

Bad input never raises out of :meth:`AgentPipeline.add_scan`: the scan is
skipped and counted in ``stats["skipped_<reason>"]`` (reasons: malformed, empty,
too_few_points, nonfinite, absurd_range, duplicate_stamp, backwards_stamp,
time_jump, internal_error). An implausible registration does not end a segment
(automerge_core.agent.odometry keeps the chain on the motion model's prediction).
A lost odometry chain or a time jump ends the current segment (its pending
keyframes are extracted and returned) and the next scan starts a new one: the
first segment is named ``agent_id``, later ones ``f"{agent_id}#1"``,
``f"{agent_id}#2"``, ... Where the motion model can bridge the break (a chain
that ran on predictions for too long, a stamp gap of up to
``odometry.link_max_gap_s``), the new segment's first keyframe carries a
:class:`~automerge_core.types.SegmentLink` to the previous one, so the server
keeps the pieces of one recording together; a chain that the data contradicts
("lost": a kidnapping), a clock reset or an internal error start an unlinked
piece. Ids the server already holds
from an earlier run of the same robot are skipped (:meth:`AgentPipeline.reserve_segment_ids`)
or moved away from (:meth:`AgentPipeline.rename_segment`), so a restarted
robot never mixes its new data into an old segment.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from automerge_core.errors import AutoMergeError, ConfigError
from automerge_core.geometry import principal_yaw, rot_z
from automerge_core.link.segment_ids import segment_index as index_of_segment
from automerge_core.link.segment_ids import segment_name
from automerge_core.link.sync import SensorSync, SyncConfig
from automerge_core.agent.odometry import GravityConfig, MotionState, Odometry, OdometryConfig, OdometryLink
from automerge_core.agent.submap import (
    KeyframeConfig,
    SubmapBuilder,
    SubmapConfig,
    SubmapStore,
)
from automerge_core.types import ImuSample, Keyframe, Scan, SegmentLink

__all__ = [
    "AgentConfig",
    "DescriptorConfig",
    "SubmapCacheConfig",
    "SanityConfig",
    "AgentPipeline",
    "run_agent_on_bag",
    "run_agent_on_scans",
    "segment_name",
]

log = logging.getLogger(__name__)


@dataclass
class DescriptorConfig:
    """Place descriptor of the sub-maps.

    model: registry name for automerge_core.descriptor.get_descriptor. The default,
        "bev_spectrum", finds reverse and other-lane traversals that Scan Context
        and the shipped fused network miss (README, Results).
    """

    model: str = "bev_spectrum"


@dataclass
class SubmapCacheConfig:
    """Bounded store of the downsampled sub-maps the server may request.

    max_entries: keyframes kept (oldest dropped first).
    max_bytes: total size kept [bytes].
    """

    max_entries: int = 2000
    max_bytes: int = 256 * 1024 * 1024

    def validate(self) -> None:
        if self.max_entries < 1 or self.max_bytes < 1:
            raise ConfigError("store: max_entries and max_bytes must be >= 1")


@dataclass
class SanityConfig:
    """Input checks applied to every scan before it reaches the odometry.

    min_points: scans with fewer usable points (finite, within the odometry's
        range limits) are skipped.
    max_point_range_m: points farther than this are absurd and dropped...
    max_absurd_fraction: ...and a scan with a larger fraction of them is skipped.
    max_gap_s: a stamp gap larger than this is a time jump: the scan is skipped and
        the segment ends (the next scan starts a new one).
    max_backwards_scans: after this many consecutive backwards stamps the clock is
        taken as reset (e.g. a replayed bag) and a new segment starts.
    """

    min_points: int = 100
    max_point_range_m: float = 1000.0
    max_absurd_fraction: float = 0.5
    max_gap_s: float = 1.0
    max_backwards_scans: int = 20

    def validate(self) -> None:
        if self.min_points < 1 or self.max_point_range_m <= 0 or self.max_gap_s <= 0:
            raise ConfigError("sanity: min_points >= 1, max_point_range_m > 0, max_gap_s > 0 required")
        if not 0.0 <= self.max_absurd_fraction <= 1.0:
            raise ConfigError("sanity.max_absurd_fraction must be in [0, 1]")


@dataclass
class AgentConfig:
    """Everything the agent pipeline (and the ``automerge_agent`` node) is configured by.

    odometry: KISS-ICP and failure limits (automerge_core.agent.odometry.OdometryConfig).
    gravity: roll/pitch correction from IMU or ground (GravityConfig).
    keyframe: keyframe spacing (automerge_core.agent.submap.KeyframeConfig).
    submap: dense map and sub-map extraction (SubmapConfig).
    descriptor: descriptor model (DescriptorConfig).
    store: bounds of the cache of sub-maps the server may request (SubmapCacheConfig).
    sanity: input checks (SanityConfig).
    """

    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    gravity: GravityConfig = field(default_factory=GravityConfig)
    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    submap: SubmapConfig = field(default_factory=SubmapConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    store: SubmapCacheConfig = field(default_factory=SubmapCacheConfig)
    sanity: SanityConfig = field(default_factory=SanityConfig)

    def validate(self) -> None:
        for part in (self.odometry, self.gravity, self.keyframe, self.submap, self.store, self.sanity):
            part.validate()


class AgentPipeline:
    """Stateful agent pipeline of one robot (see the module docstring).

    Attributes: ``T_odom_sensor`` (latest pose in the current segment's odometry
    frame), ``segment_id``, ``segments`` (all segment ids so far), ``stats``
    (counters), ``timings_s`` (cumulative seconds per stage: odometry, submap,
    descriptor), ``last_skip_reason`` ("" when the last scan was used),
    ``odometry_steady`` (the last scan registered plainly: no implausible increment,
    no re-registration or prediction; a live agent sheds no scan for lag while false).
    """

    def __init__(self, config: AgentConfig | None = None, agent_id: str = "agent"):
        from automerge_core.descriptor import get_descriptor

        self.config = config or AgentConfig()
        self.config.validate()
        self.agent_id = str(agent_id)
        self.descriptor = get_descriptor(self.config.descriptor.model)
        self.odometry = Odometry(self.config.odometry, self.config.gravity)
        self.store = SubmapStore(self.config.store.max_entries, self.config.store.max_bytes)
        self.stats: dict[str, int] = {"scans": 0, "scans_used": 0, "imu": 0, "keyframes": 0, "segments": 0}
        self.timings_s: dict[str, float] = {"odometry": 0.0, "submap": 0.0, "descriptor": 0.0}
        self.segments: list[str] = []
        self.T_odom_sensor = np.eye(4)
        self.distance_m = 0.0
        self.last_skip_reason = ""
        self.odometry_steady = True
        self._segment_index = -1
        self._taken: set[int] = set()  # segment indices used by this run or held by the server
        self._builder: SubmapBuilder | None = None
        self._last_stamp_ns: int | None = None
        self._backwards_run = 0
        self._break_pending = False
        self._gap_from: tuple[str, MotionState] | None = None  # a time jump's chain, linked at the next scan
        self._pending_link: SegmentLink | None = None  # for the current segment's first keyframe
        self._unfit_step_m = 0.0  # path travelled by "unfit" scans since the last scan used

    # ------------------------------------------------------------------ public
    @property
    def segment_id(self) -> str:
        """The current segment (the one the next scan continues)."""
        return segment_name(self.agent_id, max(self._segment_index, 0))

    def segment_index(self, segment_id: str) -> int | None:
        """k of ``segment_name(agent_id, k)``; None when the id is not one of this agent's."""
        return index_of_segment(segment_id, self.agent_id)

    def reserve_segment_ids(self, segment_ids: Iterable[str]) -> None:
        """Never start a segment under these ids (held by the server from an earlier run)."""
        self._taken.update(k for k in map(self.segment_index, segment_ids) if k is not None)

    def rename_segment(self, segment_id: str) -> str:
        """Move one of this run's segments to a fresh id and return it.

        For a segment id the server turned out to hold from an earlier run of
        the robot: keyframes still to come, and the stored sub-maps, follow the
        new id; the caller re-sends what it had sent under the old one.
        """
        k_old = self.segment_index(segment_id)
        if k_old is None:
            raise ValueError(f"{segment_id!r} is not a segment of agent {self.agent_id!r}")
        self._taken.add(k_old)
        k_new = self._free_index(k_old)
        self._taken.add(k_new)
        new = segment_name(self.agent_id, k_new)
        if k_old == self._segment_index:
            self._segment_index = k_new
        self.segments = [new if s == segment_id else s for s in self.segments]
        self.store.rename(segment_id, new)
        log.warning("agent %s: segment %s renamed %s (the id is held from an earlier run)",
                    self.agent_id, segment_id, new)
        return new

    def add_imu(self, sample: ImuSample) -> None:
        """Feed one IMU sample (IMU frame = LiDAR frame)."""
        self.stats["imu"] += 1
        try:
            self.odometry.add_imu(sample)
        except Exception:  # never let one bad sample out
            self._count("skipped_imu")

    def add_scan(self, scan: Scan) -> list[Keyframe]:
        """Process one scan; return the keyframes whose sub-maps just became final."""
        self.stats["scans"] += 1
        self.last_skip_reason = ""
        out: list[Keyframe] = []
        try:
            reason, cleaned = self._sanitize(scan)
            if reason == "time_jump":
                state = self.odometry.motion_state() if self._builder is not None else None
                segment = self.segment_id
                out += self._end_segment()
                self._gap_from = (segment, state) if state is not None else None
            if cleaned is None:  # (a reason given)
                return self._skip(reason, out)
            if self._break_pending:
                out += self._end_segment()
            out += self._process(cleaned)
        except Exception:
            log.exception("agent %s: internal error on scan %s; segment restarted", self.agent_id,
                          getattr(scan, "stamp_ns", "?"))
            try:
                out += self._end_segment()
            except Exception:
                log.exception("agent %s: could not close the segment", self.agent_id)
                self._builder = None
                self.odometry.reset()
            return self._skip("internal_error", out)
        return out

    def feed(self, items: Iterable[Scan | ImuSample]) -> list[Keyframe]:
        """Feed IMU samples and scans in the given order (what SensorSync releases)."""
        out: list[Keyframe] = []
        for item in items:
            if isinstance(item, ImuSample):
                self.add_imu(item)
            else:
                out += self.add_scan(item)
        return out

    def finish(self) -> list[Keyframe]:
        """End of stream: extract and return every pending keyframe."""
        return self._end_segment()

    def flush(self) -> list[Keyframe]:
        """Extract and return every pending keyframe, keeping the segment open.

        For a stream that paused (a stalled link, a replay that ended): if scans
        resume with continuous stamps they continue the same segment and odometry,
        so a pause in wall-clock time never splits a trajectory; the sensor stamps
        decide that (``sanity.max_gap_s``).
        """
        if self._builder is None:
            return []
        t0 = time.perf_counter()
        finals = self._builder.finish()
        self.timings_s["submap"] += time.perf_counter() - t0
        return self._make_keyframes(self._builder, finals)

    def get_submap(self, segment_id: str, index: int) -> np.ndarray | None:
        """The downsampled sub-map of a keyframe (keyframe frame, float32), or None when not held."""
        return self.store.get(segment_id, index)

    # ------------------------------------------------------------------ internals
    def _count(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def _skip(self, reason: str, out: list[Keyframe]) -> list[Keyframe]:
        self._count(f"skipped_{reason}")
        self.last_skip_reason = reason
        return out

    def _sanitize(self, scan: Scan) -> tuple[str, Scan | None]:
        s = self.config.sanity
        try:
            stamp = int(scan.stamp_ns)
            pts = np.asarray(scan.points, dtype=np.float64)
        except (TypeError, ValueError, AttributeError):
            return "malformed", None
        if pts.ndim != 2 or pts.shape[1] != 3:
            if pts.size == 0:
                return "empty", None
            return "malformed", None
        if len(pts) == 0:
            return "empty", None
        # stamps first: a duplicate is skipped whatever its content
        if self._last_stamp_ns is not None:
            if stamp == self._last_stamp_ns:
                return "duplicate_stamp", None
            if stamp < self._last_stamp_ns:
                self._backwards_run += 1
                if self._backwards_run < s.max_backwards_scans:
                    return "backwards_stamp", None
                log.warning("agent %s: clock went back for %d scans; new segment", self.agent_id,
                            self._backwards_run)
                self._count("clock_resets")
                self._break_pending = True
            elif (stamp - self._last_stamp_ns) * 1e-9 > s.max_gap_s:
                self._last_stamp_ns = stamp
                self._backwards_run = 0
                return "time_jump", None
        finite = np.isfinite(pts).all(axis=1)
        n_bad = int((~finite).sum())
        times = scan.times_s
        if n_bad:
            self._count("dropped_nonfinite_points", n_bad)
            pts = pts[finite]
            if times is not None and len(times) == finite.size:
                times = np.asarray(times)[finite]
            if len(pts) < s.min_points:
                return "nonfinite", None
        r2 = np.einsum("ij,ij->i", pts, pts)
        absurd = r2 > s.max_point_range_m**2
        if absurd.any():
            if absurd.mean() > s.max_absurd_fraction:
                return "absurd_range", None
            self._count("dropped_absurd_points", int(absurd.sum()))
            pts = pts[~absurd]
            r2 = r2[~absurd]
            if times is not None and len(times) == len(absurd):
                times = np.asarray(times)[~absurd]
        o = self.config.odometry
        usable = int(((r2 >= o.min_range_m**2) & (r2 <= o.max_range_m**2)).sum())
        if usable < s.min_points:
            return "too_few_points", None
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if len(times) != len(pts) or not np.isfinite(times).all() or times.min() < -1.0 or times.max() > 1.0:
                self._count("times_dropped")
                times = None
        self._last_stamp_ns = stamp
        self._backwards_run = 0
        return "", Scan(stamp_ns=stamp, points=pts, times_s=times, intensity=None)

    def _free_index(self, after: int) -> int:
        k = max(after, self._segment_index) + 1
        while k in self._taken:
            k += 1
        return k

    def _start_segment(self) -> SubmapBuilder:
        self._segment_index = self._free_index(self._segment_index)
        self._taken.add(self._segment_index)
        self._builder = builder = SubmapBuilder(self.config.keyframe, self.config.submap)
        self.segments.append(self.segment_id)
        self.stats["segments"] += 1
        self.distance_m = 0.0
        self._unfit_step_m = 0.0
        return builder

    def _link_new_segment(self, previous: str, link: OdometryLink | None, carried: SegmentLink | None) -> None:
        """Set the link of the segment just started to ``previous``. A previous piece
        that made no keyframe is skipped: its own link (``carried``) is composed with
        this one, so the link always names a segment the server holds."""
        self._pending_link = None
        if link is None:
            return
        T, sig = link.T_prev_odom, link.sigmas
        if carried is not None:  # previous made no keyframe: link to its predecessor instead
            previous, T, sig = carried.from_segment, carried.T_prev_odom @ T, np.hypot(carried.sigmas, sig)
        self._pending_link = SegmentLink(previous, T.copy(), np.asarray(sig, dtype=np.float64).copy())
        self._count("segments_linked")

    def _end_segment(self, *, reset_odometry: bool = True) -> list[Keyframe]:
        """Close the current segment: pending keyframes out, odometry restarted."""
        self._break_pending = False
        self._gap_from = None
        if self._builder is None:
            return []
        t0 = time.perf_counter()
        finals = self._builder.finish()
        self.timings_s["submap"] += time.perf_counter() - t0
        out = self._make_keyframes(self._builder, finals)
        self._builder = None
        if reset_odometry:
            self.odometry.reset()
        return out

    def _process(self, scan: Scan) -> list[Keyframe]:
        t0 = time.perf_counter()
        res = self.odometry.register(scan)
        t1 = time.perf_counter()
        self.timings_s["odometry"] += t1 - t0
        self.odometry_steady = res.confidence == "icp" and not res.implausible
        out: list[Keyframe] = []
        if res.implausible:
            self._count(f"odometry_implausible_{res.implausible}")
        if res.confidence != "icp":
            self._count(f"odometry_{res.confidence}")
        previous = self.segment_id
        link: OdometryLink | None = None
        if res.failure:
            self._count(f"odometry_failure_{res.failure}")
            # the odometry already restarted on this scan: keep that, close the old chain
            link = res.link
            out += self._end_segment(reset_odometry=False)
        elif self._builder is None and self._gap_from is not None:  # the first scan after a time jump
            previous, state = self._gap_from
            link = state.link_to(scan.stamp_ns, self.config.odometry)
        if self._builder is None:
            started = self._segment_index >= 0
            builder = self._start_segment()
            if started:  # a link still pending belongs to a previous piece that made no keyframe
                self._link_new_segment(previous, link, self._pending_link)
            self._gap_from = None
        else:
            builder = self._builder
        self.T_odom_sensor = res.T_odom_sensor
        if res.confidence == "unfit":  # its points would smear the sub-maps: the pose only
            self._unfit_step_m += res.step_m  # (the path still goes on)
            return out
        self.stats["scans_used"] += 1
        t1 = time.perf_counter()
        step_m, self._unfit_step_m = res.step_m + self._unfit_step_m, 0.0
        finals = builder.add(scan.stamp_ns, res.T_odom_sensor, res.points, step_m)
        self.distance_m = builder.distance_m
        self.timings_s["submap"] += time.perf_counter() - t1
        out += self._make_keyframes(builder, finals)
        return out

    def _make_keyframes(self, builder: SubmapBuilder, finals) -> list[Keyframe]:
        out = []
        seg = self.segment_id
        for pk, submap in finals:
            t0 = time.perf_counter()
            try:
                # descriptors see the sub-map in the travel frame (x along the path): the same
                # for every robot whatever its sensor's mounting yaw (bev_spectrum needs it)
                travel = submap @ rot_z(pk.travel_yaw_rad).astype(np.float32)
                desc = np.asarray(self.descriptor.compute(travel), dtype=np.float32)
            except AutoMergeError as exc:
                log.warning("agent %s: no descriptor for keyframe %s/%d: %s", self.agent_id, seg, pk.index, exc)
                self._count("descriptor_errors")
                continue
            finally:
                self.timings_s["descriptor"] += time.perf_counter() - t0
            t1 = time.perf_counter()
            wire = builder.wire_copy(submap, seed=pk.index)
            self.store.put(seg, pk.index, wire)
            kf = Keyframe(
                segment_id=seg,
                index=pk.index,
                stamp_ns=pk.stamp_ns,
                T_odom_keyframe=pk.T_odom_keyframe.copy(),
                distance_m=pk.distance_m,
                descriptor=desc,
                model=self.descriptor.model_id,
                yaw_hint_rad=principal_yaw(submap),
                submap=wire,
                link=self._pending_link,
            )
            self._pending_link = None
            self.timings_s["submap"] += time.perf_counter() - t1
            self.stats["keyframes"] += 1
            out.append(kf)
        return out


def run_agent_on_scans(
    items: Iterable[Scan | ImuSample],
    config: AgentConfig | None = None,
    agent_id: str = "agent",
    *,
    pipeline: AgentPipeline | None = None,
    sync: SyncConfig | None = None,
) -> list[Keyframe]:
    """Feed scans and IMU samples (in the order they were recorded) through a pipeline,
    merged by :class:`~automerge_core.link.sync.SensorSync` in the stamp order the live
    agent uses; return all keyframes.

    Pass ``pipeline`` to inspect its stats, store and poses afterwards.
    """
    pipe = pipeline if pipeline is not None else AgentPipeline(config, agent_id)
    merger = SensorSync(sync or SyncConfig())
    out: list[Keyframe] = []
    for item in items:
        if isinstance(item, ImuSample):
            merger.add_imu(item)
        else:
            merger.add_scan(item)
        out += pipe.feed(merger.pop())
        merger.take_events()  # counted in merger.stats; reported once below
    out += pipe.feed(merger.flush())
    out += pipe.finish()
    pipe.stats.update({f"sync_{k}": v for k, v in merger.stats.items()})
    if merger.stats["scans_without_imu"]:
        log.warning("agent %s: %d scans processed without their IMU samples (the IMU fell silent)",
                    pipe.agent_id, merger.stats["scans_without_imu"])
    return out


def run_agent_on_bag(
    bag_dir: str | Path,
    config: AgentConfig | None = None,
    agent_id: str | None = None,
    points_topic: str | None = None,
    *,
    imu_topic: str | None = None,
    pipeline: AgentPipeline | None = None,
    progress: bool = False,
) -> list[Keyframe]:
    """Run the agent over one rosbag2 directory (sqlite3 or MCAP); return its keyframes.

    agent_id defaults to the bag directory's name, so the first segment is named
    after the bag. IMU: the bag's only sensor_msgs/Imu topic unless ``imu_topic``.
    """
    from automerge_core.io.rosbag import iter_sensor_data

    bag_dir = Path(bag_dir)
    aid = agent_id if agent_id is not None else bag_dir.name
    pipe = pipeline if pipeline is not None else AgentPipeline(config, aid)
    reader = iter_sensor_data(bag_dir, points_topic=points_topic, imu_topic=imu_topic)
    items: Iterable[Scan | ImuSample] = reader
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc=f"agent {aid}", unit="msg")
    return run_agent_on_scans(items, pipeline=pipe, sync=SyncConfig(expect_imu=reader.imu_topic is not None))
