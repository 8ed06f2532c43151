"""Agent pipeline speed and bandwidth on a simulated VLP-16 bag.

Prints the real-time factor (sensor time / processing time) split into
odometry, sub-map and descriptor, and the bytes per km the agent sends:
descriptor messages (SubmapDescriptor) plus the geometry of the keyframes the
server requests (the downsampled sub-maps), for an assumed fraction of requested
keyframes, in the agent's default wire format (automerge_core.link.wire: the payloads
encoded as sent) and as float32 + PointCloud2 (the format before it).

    python bench/bench_agent.py                    # generates the tiny preset in a temp dir
    python bench/bench_agent.py --bag DIR/seg_00   # an existing VLP-16 bag
    python bench/bench_agent.py --descriptor fused # another place descriptor than the agents' default
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from automerge_core.agent.pipeline import AgentConfig, AgentPipeline, run_agent_on_bag
from automerge_core.link.wire import WireConfig, encode_descriptor, encode_geometry

# Serialized (CDR) bytes beyond the payloads, measured with automerge_ros.conversions.serialized_size
# (the server node's accounting), for the ids of a robot named "robot1": a SubmapDescriptor's header,
# ids, pose, distance, model, an empty segment link and an empty HMAC (180-183 B with alignment);
# before 2026-12-24 the segment link was a PoseWithCovariance on every keyframe (+344 B, the "before"
# column). A KeyframeGeometry's header and ids with its PointCloud2 (fields x, y, z) or empty cloud.
_DESCRIPTOR_FIXED_BYTES = 182
_DESCRIPTOR_FIXED_BYTES_BEFORE = _DESCRIPTOR_FIXED_BYTES + 344
_POINTCLOUD2_FIXED_BYTES = 184
_COMPACT_GEOMETRY_FIXED_BYTES = 124


def run_timed(bag: Path, cfg: AgentConfig) -> tuple[AgentPipeline, list, float, float, float, list]:
    """The agent pipeline over ``bag`` in this process: (pipeline, keyframes, sensor time
    [s, first to last scan stamp plus one 10 Hz sweep], wall time [s], process CPU time [s,
    all threads], and (stamp [ns], wall time [s]) of each scan's add_scan), bag decoding
    included."""
    pipe = AgentPipeline(cfg, bag.name)
    per_scan: list[tuple[int, float]] = []
    add_scan = pipe.add_scan

    def counted(scan):
        t = time.perf_counter()
        out = add_scan(scan)
        per_scan.append((scan.stamp_ns, time.perf_counter() - t))
        return out

    pipe.add_scan = counted  # type: ignore[method-assign]
    t0, c0 = time.perf_counter(), time.process_time()
    keyframes = run_agent_on_bag(bag, pipeline=pipe)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sensor_s = (per_scan[-1][0] - per_scan[0][0]) * 1e-9 + 0.1
    return pipe, keyframes, sensor_s, wall, cpu, per_scan


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", type=Path, help="rosbag2 directory of one VLP-16 segment (default: generate tiny)")
    ap.add_argument("--request-fraction", type=float, default=0.2,
                    help="fraction of keyframes whose geometry the server requests (default 0.2)")
    ap.add_argument("--threads", type=int, default=AgentConfig().odometry.max_num_threads,
                    help="KISS-ICP threads (0 = automatic: every core, as config/agent.yaml; the demo's "
                         "agents, five on two cores, use 1)")
    ap.add_argument("--descriptor", default=AgentConfig().descriptor.model,
                    help="place descriptor (registry name; default: the agent config's)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    tmp = None
    bag = args.bag
    if bag is None:
        from automerge_core.sim.generate import generate_dataset

        tmp = tempfile.TemporaryDirectory()
        generate_dataset(tmp.name, "tiny", 0, progress=False)
        bag = Path(tmp.name) / "seg_00"

    cfg = AgentConfig()
    cfg.odometry.max_num_threads = args.threads
    cfg.descriptor.model = args.descriptor
    pipe, kfs, sensor_s, wall, cpu, per_scan = run_timed(bag, cfg)
    t = pipe.timings_s
    compute = sum(t.values())
    km = max(pipe.distance_m, 1e-9) / 1000.0
    wire = WireConfig()
    desc_before = sum(_DESCRIPTOR_FIXED_BYTES_BEFORE + 4 * k.descriptor.size for k in kfs)
    geo_before = args.request_fraction * sum(_POINTCLOUD2_FIXED_BYTES + 12 * len(k.submap) for k in kfs)
    encoded = [encode_descriptor(k.descriptor, wire.descriptor_encoding) for k in kfs]
    desc_bytes = sum(_DESCRIPTOR_FIXED_BYTES + 4 * len(values) + len(payload) for _, values, payload in encoded)
    geo_bytes = args.request_fraction * sum(
        _COMPACT_GEOMETRY_FIXED_BYTES + len(encode_geometry(k.submap, wire.geometry_resolution_m, wire.zstd_level))
        for k in kfs)
    print(f"machine: {os.cpu_count()} cores; KISS-ICP threads: {args.threads or 'automatic'}")
    print(f"bag {bag}: {pipe.stats['scans']} scans, {sensor_s:.1f} s of data, {pipe.distance_m:.0f} m, "
          f"{len(kfs)} keyframes ({pipe.descriptor.name}, dim {pipe.descriptor.dim})")
    print(f"real-time factor (wall, incl. bag decoding): {sensor_s / wall:.2f}x  ({wall:.1f} s)")
    print(f"real-time factor (pipeline only):             {sensor_s / compute:.2f}x  ({compute:.1f} s)")
    print(f"real-time factor (process CPU time, all threads): {sensor_s / cpu:.2f}x  ({cpu:.1f} CPU-s; "
          "the wall-clock figures depend on the machine's load)")
    for name, v in t.items():
        print(f"  {name:10s} {v:7.2f} s  {1000 * v / max(pipe.stats['scans_used'], 1):7.1f} ms/scan")
    # What a live agent falls behind by at the bag's hardest place: a sweep is 0.1 s, and a
    # scan that takes longer delays every scan after it until the slack of the easy ones
    # has caught up.
    scan_s = np.array([dt for _, dt in per_scan])
    slow = sorted(per_scan, key=lambda x: -x[1])[:5]
    print(f"per scan (wall): p50 {1000 * np.median(scan_s):.0f} ms, p99 {1000 * np.percentile(scan_s, 99):.0f} ms, "
          f"max {scan_s.max():.2f} s; {(scan_s > 0.1).sum()} scans over one 0.1 s sweep, {(scan_s > 0.5).sum()} "
          f"over 0.5 s; slowest at stamps " + ", ".join(f"{stamp} ({dt:.2f} s)" for stamp, dt in slow))
    n = max(len(kfs), 1)
    print(f"wire format {wire.descriptor_encoding} + {wire.geometry_encoding} (before: float32 + pointcloud2):")
    print(f"  descriptor messages: {desc_bytes / km / 1000:.1f} kB/km ({desc_bytes / n:.0f} B each; before "
          f"{desc_before / km / 1000:.1f} kB/km, {desc_before / n:.0f} B)")
    print(f"  requested geometry ({args.request_fraction:.0%} of keyframes, mean "
          f"{np.mean([len(k.submap) for k in kfs]):.0f} points): {geo_bytes / km / 1000:.1f} kB/km "
          f"(before {geo_before / km / 1000:.1f} kB/km)")
    print(f"  total sent: {(desc_bytes + geo_bytes) / km / 1000:.1f} kB/km (before "
          f"{(desc_before + geo_before) / km / 1000:.1f} kB/km)")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
