"""Fuzzing over DDS: thousands of random and malformed messages into real node processes.

An agent gets PointCloud2 messages (random field layouts, wrong point_step /
row_step, truncated data, NaN/inf, huge counts, unknown datatypes, empty
clouds, random bytes, valid-but-absurd clouds, stamps jumping back and forth,
plus a few raw random CDR payloads); a server gets SubmapDescriptor messages
(unicode / very long / empty ids, NaN and wrong-dim descriptors, invalid
quaternions, huge indices, random model names, ...) and KeyframeGeometry.

Asserted: both processes stay alive, nearly every message arrives and is
counted (agent diagnostics / server MergeStatus), the nodes still work
afterwards (the agent publishes odometry for valid scans, the server stores a
valid descriptor of a fresh segment) and their resident memory stays bounded.

Everything random comes from one seeded numpy Generator (``FUZZ_SEED``, or
the environment variable AUTOMERGE_FUZZ_SEED) so a failure reproduces; the
number of messages scales with AUTOMERGE_FUZZ_SCALE (default 1.0).
"""

from __future__ import annotations

import os
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.qos import DurabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402

from automerge_core.geometry import make_T  # noqa: E402
from automerge_core.link.validate import KeyframeLimits  # noqa: E402
from automerge_core.types import Keyframe  # noqa: E402
from automerge_msgs.msg import KeyframeGeometry, MergeStatus, SubmapDescriptor  # noqa: E402
from automerge_ros import qos  # noqa: E402
from automerge_ros.conversions import keyframe_to_msg, ns_to_stamp, points_to_cloud  # noqa: E402
from ros.procs import stop_process  # noqa: E402

try:  # rclpy raises this when a keep-all reliable writer is full (Fast DDS max_blocking_time)
    from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
except ImportError:  # pragma: no cover
    RCLError = RuntimeError

FUZZ_SEED = int(os.environ.get("AUTOMERGE_FUZZ_SEED", "20240608"))
SCALE = float(os.environ.get("AUTOMERGE_FUZZ_SCALE", "1.0"))
N_CLOUDS = int(6000 * SCALE)  # PointCloud2 into the agent
N_RAW = int(200 * SCALE)  # raw random CDR payloads on the same topic (dropped by the middleware)
N_DESCRIPTORS = int(4500 * SCALE)  # SubmapDescriptor into the server
N_GEOMETRY = int(500 * SCALE)  # KeyframeGeometry into the server
N_BIG = 6  # very large clouds (200,000 points, 2.4 MB), published together after the stream
MAX_RSS_GROWTH_MB = 150.0
# Clouds published before waiting for the agent to count the previous burst. The
# points subscription is reliable keep-all: its queue is unbounded, and the
# middleware keeps the memory of its deepest backlog (measured: ~+200 MB after
# bursts of 400 clouds of up to 60,000 points), so the fuzzer paces itself and
# keeps the stream's clouds small (<= 3,000 points); the few big ones come apart.
BURST = 400
MIN_COUNTED = 0.9  # share of the messages the nodes must report having seen

BASE_NS = 1_700_000_000 * 10**9  # stamps of the fuzz stream
AFTER_NS = BASE_NS + 2_000_000 * 10**9  # later than any fuzz stamp: the valid scans afterwards

# The publisher's own queue: reliable and keep-all, so a slow node throttles the
# fuzzer (publish() raises when the writer is full; we retry) instead of losing messages.
FUZZ_PUB = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# ----------------------------------------------------------------------------- helpers
def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


def _publish(pub, msg) -> None:
    """Publish, retrying while a reliable keep-all reader is behind (backpressure)."""
    for _ in range(2000):
        try:
            pub.publish(msg)
            return
        except RCLError:
            time.sleep(0.01)
    raise AssertionError(f"could not publish on {pub.topic_name}: reader stuck")


def _spin_until(node, predicate, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return False
    return predicate()


def _spin_while_progress(node, done, progress, stall_s: float, cap_s: float,
                         proc: subprocess.Popen | None = None) -> bool:
    """Spin until ``done()``; give up after ``stall_s`` without a change of ``progress()`` (or ``cap_s``).

    A loaded machine slows the nodes down; as long as they keep counting, wait.
    """
    t_start = last_change = time.monotonic()
    seen = progress()
    while not done():
        now = time.monotonic()
        if now - last_change > stall_s or now - t_start > cap_s or (proc is not None and proc.poll() is not None):
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
        p = progress()
        if p != seen:
            seen, last_change = p, time.monotonic()
    return True


def _log_tail(path: Path, n: int = 60) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    # The nodes log every rejection (rate-limited, but the core logs each one):
    # write to a file, never to an unread pipe that would fill and block them.
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)


def _scene(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """A static box-shaped room with pillars and a floor: ICP-friendly valid scans."""
    k = n // 6
    parts = [
        np.c_[rng.uniform(-25, 25, k), np.full(k, 18.0), rng.uniform(-1.5, 4, k)],
        np.c_[rng.uniform(-25, 25, k), np.full(k, -18.0), rng.uniform(-1.5, 4, k)],
        np.c_[np.full(k, 25.0), rng.uniform(-18, 18, k), rng.uniform(-1.5, 4, k)],
        np.c_[np.full(k, -25.0), rng.uniform(-18, 18, k), rng.uniform(-1.5, 4, k)],
        np.c_[rng.uniform(-25, 25, k), rng.uniform(-18, 18, k), np.full(k, -1.5)],
    ]
    ang = rng.uniform(0, 2 * np.pi, k)
    cx, cy = rng.choice([-10.0, 0.0, 10.0], k), rng.choice([-8.0, 8.0], k)
    parts.append(np.c_[cx + 0.5 * np.cos(ang), cy + 0.5 * np.sin(ang), rng.uniform(-1.5, 4, k)])
    return np.concatenate(parts) + rng.normal(0, 0.01, (6 * k, 3))


# ------------------------------------------------------------------ PointCloud2 fuzzing
_NAMES = ["x", "y", "z", "intensity", "t", "time", "timestamp", "offset_time", "ring", "", "x", "ü∆ñ", "rgb"]


class _Clock:
    """Stamps of the fuzz stream: mostly a 10 Hz sensor clock, with jumps back and forth."""

    def __init__(self) -> None:
        self.now_ns = BASE_NS

    def __call__(self, rng: np.random.Generator) -> int:
        r = rng.random()
        if r < 0.7:  # the regular stream
            self.now_ns += 100_000_000
            return self.now_ns
        if r < 0.8:  # jitter back and forth, repeated stamps
            return self.now_ns + int(rng.choice([0, 1, -1])) * int(rng.integers(0, 5 * 10**9))
        if r < 0.85:  # a big jump either way
            return self.now_ns + int(rng.integers(-10**15, 10**15))
        if r < 0.9:
            return 0
        if r < 0.95:  # negative seconds (int32 sec)
            return -int(rng.integers(1, 2**31 - 1)) * 10**9
        return int(rng.integers(0, BASE_NS // 10**9)) * 10**9 + int(rng.integers(0, 10**9))  # anywhere earlier


def _valid_cloud(rng: np.random.Generator, n: int | None = None) -> PointCloud2:
    n = int(rng.integers(1, 3000)) if n is None else n
    return points_to_cloud(rng.uniform(-40, 40, (n, 3)), "lidar", 0)


def _layout_cloud(rng: np.random.Generator) -> PointCloud2:
    """Random field layout, point_step, sizes and data."""
    msg = PointCloud2()
    nf = int(rng.integers(0, 7))
    msg.fields = [PointField(name=str(rng.choice(_NAMES)), offset=int(rng.integers(0, 40)),
                             datatype=int(rng.choice([1, 2, 3, 4, 5, 6, 7, 8, 0, 9, 42, 255])),
                             count=int(rng.choice([0, 1, 1, 1, 2, 3, 1000])))
                  for _ in range(nf)]
    msg.width, msg.height = int(rng.integers(0, 300)), int(rng.integers(0, 3))
    msg.point_step = int(rng.integers(0, 48))
    msg.row_step = int(msg.width * msg.point_step + rng.choice([0, 0, 0, -1, 1, 8]))
    msg.row_step = max(msg.row_step, 0)
    msg.is_bigendian = bool(rng.random() < 0.2)
    size = msg.row_step * msg.height + int(rng.choice([0, 0, -1, -7, 5]))
    msg.data = rng.integers(0, 256, max(size, 0), dtype=np.uint8).tobytes()
    return msg


def _big_cloud(rng: np.random.Generator, clock: _Clock) -> PointCloud2:
    """A huge cloud (200,000 points, 2.4 MB): a dense room, far points or one repeated point.

    Not volumetric noise: KISS-ICP needs ~1 min per scan for 200,000 uniform random
    points in range (500 iterations over a full voxel map), a known stall kept out of
    this test (see the fuzz report); the stream's noise clouds have <= 3,000 points.
    """
    n = 200_000
    pts = [lambda: _scene(rng, n), lambda: rng.uniform(-1e4, 1e4, (n, 3)),
           lambda: np.tile([5.0, 5.0, 0.0], (n, 1))][int(rng.integers(3))]()
    clock.now_ns += 100_000_000
    return points_to_cloud(pts, "lidar", clock.now_ns)


def _fuzz_cloud(rng: np.random.Generator, clock: _Clock) -> tuple[str, PointCloud2]:
    kind = str(rng.choice([
        "layout", "layout", "layout", "steps", "truncated", "nan_inf", "huge_counts", "datatypes",
        "empty", "random_bytes", "absurd", "padded", "garbage_times", "valid",
    ], p=[.12, .12, .12, .08, .08, .08, .06, .08, .05, .07, .05, .03, .03, .03]))
    if kind == "layout":
        msg = _layout_cloud(rng)
    elif kind == "steps":  # wrong point_step / row_step
        msg = _valid_cloud(rng)
        if rng.random() < 0.5:
            msg.point_step = int(rng.choice([0, 1, 4, 11, 13, 24, 2**31, 2**32 - 1]))
        else:
            msg.row_step = int(rng.choice([0, 1, 3, msg.row_step - 1, msg.row_step * 2, 2**32 - 1]))
    elif kind == "truncated":
        msg = _valid_cloud(rng)
        data = bytes(msg.data)
        msg.data = data[: int(rng.integers(0, max(len(data), 1)))]
    elif kind == "nan_inf":
        pts = rng.uniform(-40, 40, (int(rng.integers(1, 2000)), 3))
        bad = rng.random(pts.shape) < rng.choice([0.01, 0.5, 1.0])
        pts[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
        msg = points_to_cloud(pts, "lidar", 0)
    elif kind == "huge_counts":  # the header claims far more points than the data holds
        msg = _valid_cloud(rng, 10)
        msg.width = int(rng.choice([2**31, 2**32 - 1, 10**9]))
        msg.height = int(rng.choice([1, 2**32 - 1, 10**6]))
        msg.row_step = int(rng.choice([msg.row_step, 2**32 - 1, 0]))
    elif kind == "datatypes":  # x, y, z declared with other (or unknown) datatypes
        msg = _valid_cloud(rng)
        msg.fields = [PointField(name=n, offset=4 * i, datatype=int(rng.choice([1, 2, 3, 4, 5, 6, 8, 0, 77])),
                                 count=int(rng.choice([1, 1, 2]))) for i, n in enumerate("xyz")]
    elif kind == "empty":
        msg = PointCloud2() if rng.random() < 0.5 else _valid_cloud(rng, 0)
    elif kind == "random_bytes":  # a valid layout over random bytes (NaNs, huge floats, ...)
        msg = _valid_cloud(rng)
        msg.data = rng.integers(0, 256, len(msg.data), dtype=np.uint8).tobytes()
    elif kind == "absurd":  # decodes fine, absurd content
        n = int(rng.choice([1, 5, 100, 3000]))
        c = rng.choice(["far", "origin", "one_point", "plane", "huge_float"])
        if c == "far":
            pts = rng.uniform(-1e6, 1e6, (n, 3))
        elif c == "origin":
            pts = np.zeros((n, 3))
        elif c == "one_point":
            pts = np.tile(rng.uniform(-30, 30, 3), (n, 1))
        elif c == "plane":
            pts = np.c_[rng.uniform(-50, 50, (n, 2)), np.zeros(n)]
        else:
            pts = rng.choice([3.0e38, -3.0e38, 1e-38], (n, 3))
        msg = points_to_cloud(pts, "lidar", 0)
    elif kind == "padded":  # several rows with padding (valid), sometimes a row_step too short
        w, h = int(rng.integers(1, 200)), int(rng.integers(2, 8))
        msg = _valid_cloud(rng, w * h)
        msg.width, msg.height = w, h
        pad = int(rng.choice([0, 4, 16, -4]))
        msg.row_step = w * msg.point_step + pad
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(h, w * msg.point_step)
        msg.data = np.concatenate([rows, np.zeros((h, max(pad, 0)), np.uint8)], axis=1).tobytes()
    elif kind == "garbage_times":  # a per-point time field full of garbage
        n = int(rng.integers(100, 3000))
        name = str(rng.choice(["t", "time", "timestamp", "offset_time"]))
        times = rng.choice([np.nan, 1e30, -5.0, 0.0, 1e12], n).astype(np.float64)
        from automerge_core.io.pointcloud import encode_pointcloud2

        fields, step, data = encode_pointcloud2(rng.uniform(-40, 40, (n, 3)), {name: times})
        msg = PointCloud2(height=1, width=n, point_step=step, row_step=step * n, data=data,
                          fields=[PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                                  for f in fields])
    else:  # a valid random cloud (odometry runs on noise)
        msg = _valid_cloud(rng, int(rng.integers(100, 3000)))
    msg.header.frame_id = str(rng.choice(["lidar", "", "ü" * 300]))
    msg.header.stamp = ns_to_stamp(clock(rng))
    return kind, msg


def _agent_counters(diag: list[DiagnosticArray]) -> dict[str, int]:
    if not diag:
        return {}
    return {kv.key: int(kv.value) for kv in diag[-1].status[0].values if kv.value.lstrip("-").isdigit()}


def _agent_seen(c: dict[str, int]) -> int:
    """Clouds the agent has taken: decoded ones reach the pipeline ("scans"), the rest are counted by the node."""
    return c.get("scans", 0) + c.get("node_malformed_cloud", 0) + c.get("node_rejected_scan", 0)


def test_fuzz_agent_clouds(ros_domain, repo_root, tmp_path) -> None:
    rng = np.random.default_rng(FUZZ_SEED)
    log = tmp_path / "agent.log"
    agent = _start(["automerge_agent", "--ros-args", "-r", "__ns:=/fuzz",
                    "--params-file", str(repo_root / "config" / "agent.yaml"),
                    "-p", "sensors_reliable:=true", "-p", "idle_flush_s:=1.0"], log)
    rclpy.init()
    node = rclpy.create_node("test_fuzz_agent")
    diag: list[DiagnosticArray] = []
    odom: list[Odometry] = []
    node.create_subscription(DiagnosticArray, "/fuzz/automerge/diagnostics", diag.append, 10)
    node.create_subscription(Odometry, "/fuzz/odom", odom.append, 1000)
    pub = node.create_publisher(PointCloud2, "/fuzz/points", FUZZ_PUB)
    scene_rng = np.random.default_rng(1)
    scene = [_scene(scene_rng) for _ in range(4)]

    def valid_scans(start_ns: int, n: int) -> None:
        for k in range(n):
            _publish(pub, points_to_cloud(scene[k % len(scene)], "lidar", start_ns + k * 100_000_000))

    try:
        assert _spin_until(node, lambda: pub.get_subscription_count() > 0 and diag, 40, agent), _log_tail(log)
        # Warm-up: valid scans, so the odometry and descriptor code are loaded before the first sample.
        valid_scans(BASE_NS - 100 * 10**9, 10)
        assert _spin_until(node, lambda: len(odom) >= 8 and _agent_seen(_agent_counters(diag)) >= 10, 30,
                           agent), (len(odom), _agent_counters(diag), _log_tail(log))
        before = _agent_counters(diag)
        rss0 = _rss_mb(agent.pid)

        kinds: Counter[str] = Counter()
        clock = _Clock()
        trace: list[tuple[int, int, float]] = []  # (published, counted, RSS MB)
        t0 = time.monotonic()
        for k in range(N_CLOUDS):
            kind, msg = _fuzz_cloud(rng, clock)
            kinds[kind] += 1
            _publish(pub, msg)
            if k % BURST == BURST - 1:  # pace: at most ~2 bursts in flight (the reader's keep-all queue is unbounded)
                _spin_until(node, lambda n=k + 1 - BURST: _agent_seen(_agent_counters(diag)) - _agent_seen(before) >= n,
                            10, agent)
                assert agent.poll() is None, _log_tail(log)
            if k % 1000 == 999:
                trace.append((k + 1, _agent_seen(_agent_counters(diag)) - _agent_seen(before), _rss_mb(agent.pid)))
        for _ in range(N_BIG):
            kinds["big"] += 1
            _publish(pub, _big_cloud(rng, clock))
        raw_pub = node.create_publisher(PointCloud2, "/fuzz/points", FUZZ_PUB)  # raw CDR, not decodable
        for _ in range(N_RAW):
            n = int(rng.integers(0, 400))
            _publish(raw_pub, bytes([0, 1, 0, 0]) + rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        t_pub = time.monotonic() - t0
        target = _agent_seen(before) + N_CLOUDS + N_BIG
        _spin_while_progress(node, lambda: _agent_seen(_agent_counters(diag)) >= target,
                             lambda: _agent_seen(_agent_counters(diag)), 30, 240, agent)
        assert agent.poll() is None, f"agent died: rc {agent.returncode}\n{_log_tail(log)}"
        during = _agent_counters(diag)
        rss1 = _rss_mb(agent.pid)

        # Still working: valid scans with fresh stamps get odometry.
        n_odom = len(odom)
        valid_scans(AFTER_NS, 15)
        ok = _spin_until(node, lambda: sum(
            1 for o in odom[n_odom:] if o.header.stamp.sec >= AFTER_NS // 10**9) >= 10, 30, agent)
        after = _agent_counters(diag)
        rss2 = _rss_mb(agent.pid)
        assert agent.poll() is None, f"agent died: rc {agent.returncode}\n{_log_tail(log)}"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(agent)
    seen = _agent_seen(during) - _agent_seen(before)
    sent = N_CLOUDS + N_BIG
    delta = {k: during.get(k, 0) - before.get(k, 0) for k in sorted(during)
             if k.startswith(("skipped_", "node_", "odometry_failure", "dropped_", "times_"))
             or k in ("scans", "scans_used", "segments", "keyframes", "clock_resets")}
    print(f"\nagent fuzz (seed {FUZZ_SEED}): {sent} clouds + {N_RAW} raw CDR payloads published in "
          f"{t_pub:.1f} s; kinds {dict(sorted(kinds.items()))}")
    print(f"agent counted {seen}/{sent} clouds ({100 * seen / max(sent, 1):.1f} %): {delta}")
    print("agent RSS while fuzzing (published, counted, MB):", [(p, c, round(m, 1)) for p, c, m in trace])
    print(f"agent RSS: {rss0:.1f} MB before, {rss1:.1f} MB after the fuzz, {rss2:.1f} MB after the valid scans "
          f"(growth {rss2 - rss0:+.1f} MB)")
    assert ok, f"no odometry for valid scans after the fuzz: {after}\n{_log_tail(log)}"
    assert seen >= MIN_COUNTED * sent, (seen, during)
    assert seen <= sent, (seen, before, during)  # raw CDR garbage must never be taken as a cloud
    assert during.get("skipped_internal_error", 0) == before.get("skipped_internal_error", 0), during
    assert rss2 - rss0 < MAX_RSS_GROWTH_MB, (rss0, rss1, rss2)


# -------------------------------------------------------------- SubmapDescriptor fuzzing
DIM, MODEL = 64, "scancontext"


def _kf(rng: np.random.Generator, seg: str, i: int, dim: int = DIM, model: str = MODEL) -> Keyframe:
    v = rng.normal(size=dim).astype(np.float32)
    return Keyframe(seg, i, BASE_NS + i * 500_000_000, make_T(t=[5.0 * i, 0, 0]), 5.0 * i,
                    v / np.linalg.norm(v), model)


def _valid_msg(rng: np.random.Generator, seg: str, i: int, **kw) -> SubmapDescriptor:
    return keyframe_to_msg(_kf(rng, seg, i, **kw), seg.split("#")[0], f"{seg}/odom")


def _random_text(rng: np.random.Generator, n: int) -> str:
    pools = [range(0x20, 0x7F), range(0xA0, 0x2FF), range(0x4E00, 0x4FFF), range(0x1F600, 0x1F64F),
             range(0x1, 0x20)]
    pool = pools[int(rng.integers(len(pools)))]
    return "".join(chr(int(c)) for c in rng.integers(pool.start, pool.stop, n))


def _fuzz_descriptor(rng: np.random.Generator, k: int, clock: _Clock) -> tuple[str, bool, SubmapDescriptor]:
    """(kind, expected accepted, message). Rejected kinds are built so that exactly one check fails."""
    seg = f"fz{k}"
    kind = str(rng.choice([
        "bad_id", "long_id", "nan_descriptor", "inf_descriptor", "dim_disagrees", "other_dim", "empty_descriptor",
        "bad_quaternion", "bad_position", "random_model", "empty_model", "zero_descriptor", "nan_distance",
        "conflict", "huge_index", "valid_weird", "agent_mismatch", "bad_agent_name", "bad_payload",
    ], p=[.08, .03, .08, .04, .08, .06, .04, .10, .05, .1, .03, .04, .04, .05, .08, .03, .02, .02, .03]))
    accepted = False
    msg = _valid_msg(rng, seg, 0)
    if kind == "bad_id":  # unicode, control characters, empty, spaces, leading '#', a bad '#k' suffix
        r = rng.random()
        if r < 0.2:
            msg.segment_id = str(rng.choice(["", " ", "#1", "a b", "-lead", "fz#1#2", "fz#", "fz#١٢"]))
        elif r < 0.6:  # a valid agent part (passes the node's checks), garbage after '#': the core rejects it
            msg.segment_id = f"fz{k}#" + _random_text(rng, int(rng.integers(1, 60)))
        else:
            msg.segment_id = "é" + _random_text(rng, int(rng.integers(1, 60)))
    elif kind == "long_id":  # 10,000 characters, one of them invalid
        msg.segment_id = "L" * 5000 + "!" + "L" * 5000
    elif kind in ("nan_descriptor", "inf_descriptor"):
        d = np.asarray(msg.descriptor).copy()
        d[rng.random(DIM) < rng.choice([0.05, 1.0])] = np.nan if kind == "nan_descriptor" else np.inf
        d[int(rng.integers(DIM))] = np.nan if kind == "nan_descriptor" else -np.inf
        msg.descriptor = d
    elif kind == "dim_disagrees":
        msg.dim = int(rng.choice([0, DIM - 1, DIM + 1, 2**32 - 1]))
    elif kind == "other_dim":
        n = int(rng.choice([1, 3, 63, 65, 256, 4096]))
        msg = _valid_msg(rng, seg, 0, dim=n)
    elif kind == "empty_descriptor":
        msg.descriptor, msg.dim = np.zeros(0, np.float32), 0
    elif kind == "bad_quaternion":
        q = msg.t_odom_keyframe.orientation
        v = [[0.0, 0.0, 0.0, 0.0], [np.nan, 0, 0, 1], [np.inf, 0, 0, 1], [0, 0, 0, 1e-12],
             [1e300, 1e300, 0, 0]][int(rng.integers(5))]
        q.x, q.y, q.z, q.w = (float(x) for x in v)
    elif kind == "bad_position":
        p = msg.t_odom_keyframe.position
        setattr(p, str(rng.choice(["x", "y", "z"])), float(rng.choice([np.nan, np.inf, -np.inf])))
    elif kind == "random_model":
        msg.model = _random_text(rng, int(rng.integers(1, 200)))
        if msg.model == MODEL:
            msg.model += "x"
    elif kind == "empty_model":
        msg.model = ""
    elif kind == "bad_payload":  # a compact descriptor (automerge_core.link.wire) of random bytes or encoding
        msg.descriptor = np.zeros(0, np.float32)
        msg.descriptor_encoding = int(rng.choice([1, 2, int(rng.integers(3, 256))]))
        n = int(rng.choice([0, 2 * DIM, 8 + DIM, int(rng.integers(1, 5000))]))
        msg.descriptor_payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    elif kind == "zero_descriptor":
        msg.descriptor = np.zeros(DIM, np.float32)
    elif kind == "nan_distance":
        msg.distance_m = float(rng.choice([np.nan, np.inf, -np.inf]))
    elif kind == "conflict":  # another keyframe under an index the server already holds
        msg = _valid_msg(rng, "warm", int(rng.integers(0, 10)))
    elif kind == "huge_index":  # beyond the keyframes a segment may have: rejected (bad_index, link/validate.py)
        msg = _valid_msg(rng, "fzhuge", 0)
        msg.keyframe_index = int(rng.integers(KeyframeLimits().max_index + 1, 2**32))
    elif kind == "bad_agent_name":  # a segment id the core accepts, whose agent part is no ROS name
        # ('-', '.', '//', a leading digit, > 200 characters): the server could not create
        # /<agent>/automerge/correction and died (fixed: conversions.check_agent_id)
        agent = str(rng.choice(["robot-1", "robot.1", "a//b", "team/", "7robot", "r" * 230, "a/-b", "a/1b"]))
        msg = _valid_msg(rng, f"{agent}#{int(rng.integers(0, 9))}", 0)
    elif kind == "valid_weird":  # long ASCII id of '/'-separated tokens, '#k', odd quaternion scale, NaN yaw
        tokens = ["W" + "".join(rng.choice(list("abc_0123"), int(rng.integers(0, 45))))
                  for _ in range(int(rng.integers(1, 5)))]
        # k of the grammar (link/segment_ids.py): 1 to 999,999,999, no leading zero
        msg = _valid_msg(rng, f"{'/'.join(tokens)}#{int(rng.integers(1, 10**9))}", 0)
        q = msg.t_odom_keyframe.orientation
        s = float(rng.choice([1e-3, 1.0, 1e6]))  # not unit: the server normalizes
        q.x, q.y, q.z, q.w = q.x * s, q.y * s, q.z * s, q.w * s
        msg.yaw_hint_rad = float("nan")
        accepted = True
    # The sender must be the segment's agent (the server checks it before anything else).
    msg.agent_id = msg.segment_id.split("#")[0]
    if kind == "agent_mismatch":  # another robot speaking for this segment
        msg.agent_id = _random_text(rng, int(rng.integers(0, 30))) + "_not_me"
    msg.hmac = rng.integers(0, 256, int(rng.choice([0, 32, 1000])), dtype=np.uint8).tobytes()
    msg.header.frame_id = _random_text(rng, int(rng.integers(0, 30)))
    msg.header.stamp = ns_to_stamp(clock(rng) % (2**31 * 10**9))
    return kind, accepted, msg


def _fuzz_geometry(rng: np.random.Generator) -> KeyframeGeometry:
    msg = KeyframeGeometry()
    msg.agent_id = _random_text(rng, int(rng.integers(0, 20)))
    msg.segment_id = str(rng.choice(["warm", "fzhuge", _random_text(rng, 10)]))
    msg.keyframe_index = int(rng.integers(0, 2**32))
    msg.points = _fuzz_cloud(rng, _Clock())[1]
    return msg


def test_fuzz_server_descriptors(ros_domain, repo_root, tmp_path) -> None:
    rng = np.random.default_rng(FUZZ_SEED + 1)
    log = tmp_path / "server.log"
    server = _start(["automerge_server", "--ros-args", "--params-file", str(repo_root / "config" / "server.yaml"),
                     "-p", f"store_path:={tmp_path / 'server.db'}", "-p", "update_period_s:=0.5",
                     "-p", "map_period_s:=0.0"], log)
    rclpy.init()
    node = rclpy.create_node("test_fuzz_server")
    status: list[MergeStatus] = []
    node.create_subscription(MergeStatus, "/automerge/status", status.append, qos.STATUS)
    pub = node.create_publisher(SubmapDescriptor, "/automerge/descriptors", qos.DESCRIPTORS)
    geo_pub = node.create_publisher(KeyframeGeometry, "/automerge/geometry", qos.GEOMETRY)

    def last() -> MergeStatus | None:
        return status[-1] if status else None

    def keyframes_of(seg: str) -> int:
        s = last()
        return int(s.segment_keyframes[list(s.segments).index(seg)]) if s and seg in s.segments else 0

    try:
        assert _spin_until(node, lambda: pub.get_subscription_count() > 0, 40, server), _log_tail(log)
        warm_rng = np.random.default_rng(0)
        for i in range(10):  # fixes the server's model and dim
            _publish(pub, _valid_msg(warm_rng, "warm", i))
        assert _spin_until(node, lambda: keyframes_of("warm") == 10, 30, server), _log_tail(log)
        rejected0 = int(last().messages_rejected)
        segments0 = set(last().segments)
        rss0 = _rss_mb(server.pid)

        kinds: Counter[str] = Counter()
        clock = _Clock()
        expected_valid = 0
        t0 = time.monotonic()
        for k in range(N_DESCRIPTORS):
            kind, accepted, msg = _fuzz_descriptor(rng, k, clock)
            kinds[kind] += 1
            expected_valid += accepted
            _publish(pub, msg)
            if k % 10 == 0 and k // 10 < N_GEOMETRY:  # geometry nobody asked for: ignored, never fatal
                _publish(geo_pub, _fuzz_geometry(rng))
            if k % 200 == 0:
                rclpy.spin_once(node, timeout_sec=0)
                assert server.poll() is None, _log_tail(log)
        n_geometry = min(N_GEOMETRY, (N_DESCRIPTORS + 9) // 10)
        t_pub = time.monotonic() - t0
        expected_rejected = N_DESCRIPTORS - expected_valid

        # Still working: a fresh segment's valid descriptors are stored and counted.
        fresh_rng = np.random.default_rng(2)
        for i in range(5):
            _publish(pub, _valid_msg(fresh_rng, "fresh_after_fuzz", i))

        def done() -> bool:
            s = last()
            return bool(s and keyframes_of("fresh_after_fuzz") == 5
                        and s.messages_rejected - rejected0 >= expected_rejected)

        _spin_while_progress(node, done, lambda: (last().messages_rejected if last() else 0,
                                                  keyframes_of("fresh_after_fuzz")), 30, 240, server)
        _spin_until(node, lambda: False, 1.5, server)  # the last status after everything settled
        assert server.poll() is None, f"server died: rc {server.returncode}\n{_log_tail(log)}"
        rss1 = _rss_mb(server.pid)
        s = last()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process(server)
    rejected = int(s.messages_rejected) - rejected0
    new_segments = sorted(set(s.segments) - segments0)
    print(f"\nserver fuzz (seed {FUZZ_SEED + 1}): {N_DESCRIPTORS} descriptors + {n_geometry} geometry messages "
          f"published in {t_pub:.1f} s; kinds {dict(sorted(kinds.items()))}")
    print(f"server counted {rejected} rejected of {expected_rejected} built to be rejected "
          f"({100 * rejected / max(expected_rejected, 1):.1f} %); {expected_valid} valid (odd) ones; "
          f"{len(new_segments)} new active segments; fresh segment keyframes {keyframes_of('fresh_after_fuzz')}")
    print(f"server RSS: {rss0:.1f} MB before, {rss1:.1f} MB after (growth {rss1 - rss0:+.1f} MB)")
    assert "fresh_after_fuzz" in s.segments and keyframes_of("fresh_after_fuzz") == 5, list(s.segments)[:20]
    assert "warm" in s.segments and keyframes_of("warm") == 10
    assert rejected >= MIN_COUNTED * expected_rejected, (rejected, expected_rejected)
    assert rejected <= N_DESCRIPTORS, rejected
    # every valid odd id became a segment of its own (1 keyframe); the fresh one too
    assert len(new_segments) >= MIN_COUNTED * kinds["valid_weird"] + 1, len(new_segments)
    assert rss1 - rss0 < MAX_RSS_GROWTH_MB, (rss0, rss1)


@pytest.mark.parametrize("agent_id, ok", [
    ("robot1", True), ("team/robot_2", True), ("_r", True), ("r" * 200, True),
    ("", False), ("robot-1", False), ("robot.1", False), ("a//b", False), ("team/", False), ("/robot1", False),
    ("7robot", False), ("a/1b", False), ("r" * 201, False), ("robötér", False), ("a b", False),
])
def test_check_agent_id(agent_id: str, ok: bool) -> None:
    """The server names /<agent_id>/automerge/correction after it: only ROS names pass."""
    from automerge_ros.conversions import check_agent_id

    if ok:
        assert check_agent_id(agent_id) == agent_id
    else:
        with pytest.raises(ValueError):
            check_agent_id(agent_id)
    if ok:  # and such a topic can be created
        from rclpy.validate_full_topic_name import validate_full_topic_name

        validate_full_topic_name(f"/{agent_id}/automerge/correction")
