"""What the agent node costs beside its pipeline: one bag replayed at real time through the real
`automerge_agent` and `automerge_player` processes (DDS, as the demo runs them), against the
same bag through the pipeline alone in this process.

    python bench/bench_agent_node.py                    # generates the tiny preset in a temp dir
    python bench/bench_agent_node.py --bag DIR/seg_00   # an existing VLP-16 bag (e.g. the demo's)
    python bench/bench_agent_node.py --bag DIR/seg_00 --rate 2   # faster than the agent keeps up: a backlog

Prints the agent process's CPU seconds from the player's start until the agent reports the
stream flushed (its start-up before the player is left out), the cores that makes at the
sensor's rate, how long after the drive's end the agent was done (its lag), and the ratio
to the pipeline's own CPU seconds on the same bag, the floor for the node (everything above
it is ROS: decoding the clouds, the executor, publishing), and the player's CPU seconds.
With ``--rate`` above what the agent keeps up with, the scans queue in DDS while it works:
what that backlog costs the two processes shows against the real-time run. Run it on an
otherwise idle machine: the agent's CPU does not depend on the load, its lag does. The two runs use
config/agent.yaml with the demo's one KISS-ICP thread (--threads to change it).

    python bench/bench_agent_node.py --bag DIR/seg_02 --best-effort --no-pipeline   # as from a live driver

``--best-effort`` subscribes as to a live driver (``sensors_reliable: false``): the player
no longer waits for the agent, and a scan the agent has not taken when the queue
(``points_queue_depth``) is full is lost, as it would be on a robot; past ``sync.max_lag_s``
behind, the agent sheds every other scan. It prints the scans lost and shed and the segments
the drive came out as, against the bag's scans. Where the bag's folder has the simulator's
ground truth, it prints the keyframes' ATE (per segment, after one rigid alignment) of the
node's keyframes (recorded by ``automerge_descriptor_echo``) beside the pipeline's on the
same bag, which loses and sheds nothing: what a live agent behind its sensor costs the map.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
IDLE_FLUSH_S = 2.0  # the agent's idle_flush_s here: its flush line says it is done


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process, all threads (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _replay(bag: Path, threads: int, log_dir: Path, timeout_s: float, rate: float = 1.0,
            reliable: bool = True) -> dict:
    """The bag through real agent and player processes; the agent's keyframes are recorded
    as JSON lines into log_dir/keyframes.jsonl."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(100 + os.getpid() % 100))
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_large_data.xml"))
    agent_log, player_log = log_dir / "agent.log", log_dir / "player.log"
    with open(log_dir / "keyframes.jsonl", "w") as out:
        echo = subprocess.Popen(["automerge_descriptor_echo"], stdout=out, stderr=subprocess.DEVNULL, env=env)
    try:
        return _replay_with(bag, threads, agent_log, player_log, env, timeout_s, rate, reliable)
    finally:
        _stop(echo)


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT (a node's clean shutdown), then SIGKILL if it has not exited in 15 s."""
    proc.send_signal(2)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()


def _replay_with(bag: Path, threads: int, agent_log: Path, player_log: Path, env: dict, timeout_s: float,
                 rate: float, reliable: bool) -> dict:
    with open(agent_log, "w") as log:
        agent = subprocess.Popen(
            ["automerge_agent", "--ros-args", "-r", "__ns:=/bench",
             "--params-file", str(ROOT / "config" / "agent.yaml"),
             "-p", f"sensors_reliable:={str(reliable).lower()}", "-p", f"idle_flush_s:={IDLE_FLUSH_S}",
             "-p", f"odometry.max_num_threads:={threads}"],
            stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 60.0
        while "descriptor" not in agent_log.read_text() and time.monotonic() < deadline:  # its start-up line
            if agent.poll() is not None:
                raise SystemExit(f"the agent exited: {agent_log.read_text()[-2000:]}")
            time.sleep(0.2)
        cpu0, t0 = _cpu_s(agent.pid), time.monotonic()
        with open(player_log, "w") as log:
            player = subprocess.Popen(["automerge_player", "--ros-args", "-r", "__ns:=/bench", "-p", f"bag:={bag}",
                                       "-p", f"rate:={rate}", "-p", "topics:=[/points, /imu]"],
                                      stdout=log, stderr=subprocess.STDOUT, env=env)
            player_cpu_s = 0.0
            while player.poll() is None and time.monotonic() < t0 + timeout_s:
                try:
                    player_cpu_s = _cpu_s(player.pid)  # the last reading before it exits
                except (FileNotFoundError, ProcessLookupError):
                    break
                time.sleep(0.2)
            if player.wait(timeout=30) != 0:
                raise SystemExit(f"the player failed: {player_log.read_text()[-2000:]}")
        t_player = time.monotonic()
        # the flush after the last input (an agent that stalls its reader for idle_flush_s mid-drive flushes
        # earlier too): the first one logged after the player exited
        pattern = re.compile(r"stream idle: flushed; (\d+) scans received, (\d+) used.*?(\d+) segment\(s\), "
                             r"(\d+) keyframes sent.*?(\d+) shed")
        before = len(pattern.findall(agent_log.read_text()))
        flushed = None
        while flushed is None and time.monotonic() < t_player + timeout_s:
            found = list(pattern.finditer(agent_log.read_text()))
            flushed = found[before] if len(found) > before else None
            time.sleep(0.1)
        if flushed is None:
            raise SystemExit(f"the agent did not flush its stream: {agent_log.read_text()[-2000:]}")
        # the flush comes idle_flush_s after the last input: the agent was done by then at the latest
        t_done = time.monotonic() - IDLE_FLUSH_S
        return {"cpu_s": _cpu_s(agent.pid) - cpu0, "player_s": t_player - t0, "done_after_player_s": t_done - t_player,
                "player_cpu_s": player_cpu_s,
                "scans": int(flushed.group(1)), "used": int(flushed.group(2)), "segments": int(flushed.group(3)),
                "keyframes": int(flushed.group(4)), "shed": int(flushed.group(5))}
    finally:
        _stop(agent)


def _recorded_keyframes(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """segment id -> (stamps [ns], T_odom_keyframe (n, 4, 4)) of the echoed keyframes, each
    once (the agent re-sends what no server acknowledged)."""
    by_key = {}
    for line in path.read_text().splitlines():
        if line.startswith("{"):
            m = json.loads(line)
            by_key[(m["segment_id"], m["keyframe_index"])] = (m["stamp_ns"], m["T_odom_keyframe"])
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for seg in sorted({k[0] for k in by_key}):
        rows = [by_key[k] for k in sorted(k for k in by_key if k[0] == seg)]
        out[seg] = (np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.float64))
    return out


def _ate_line(gt, recording: str, keyframes: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """'SEG ATE m (KEYFRAMES)' per segment, after one rigid alignment with the truth of
    ``recording`` (the bag's name; the node's segments are named after its namespace)."""
    from automerge_core.eval.metrics import ate_rmse

    parts = []
    for seg, (stamps, T) in keyframes.items():
        ate = ate_rmse(T, gt.poses_at(recording, stamps), align=True) if len(T) >= 3 else float("nan")
        parts.append(f"{seg} {ate:.2f} m ({len(T)})")
    return ", ".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", type=Path, help="rosbag2 directory of one VLP-16 segment (default: generate tiny)")
    ap.add_argument("--threads", type=int, default=1, help="KISS-ICP threads (default 1, as the demo's agents)")
    ap.add_argument("--rate", type=float, default=1.0,
                    help="the player's rate (default 1: real time; above what the agent keeps up with, a backlog)")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the pipeline-alone run (the node only)")
    ap.add_argument("--best-effort", action="store_true",
                    help="subscribe as to a live driver (sensors_reliable: false): scans can be lost or shed")
    ap.add_argument("--timeout-s", type=float, default=600.0)
    ap.add_argument("--keep", type=Path, help="copy the agent's and player's logs and the keyframes (JSON lines) here")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from bench_agent import run_timed  # bench/: the pipeline alone, timed

    from automerge_core.io.rosbag import iter_sensor_data
    from automerge_core.node_config import load_node_parameters
    from automerge_core.types import Scan

    with tempfile.TemporaryDirectory() as tmp:
        bag = args.bag
        if bag is None:
            from automerge_core.sim.generate import generate_dataset

            generate_dataset(tmp, "tiny", 0, progress=False)
            bag = Path(tmp) / "seg_00"
        node = _replay(bag.resolve(), args.threads, Path(tmp), args.timeout_s, args.rate, not args.best_effort)
        bag_scans = sum(1 for _ in iter_sensor_data(bag.resolve()) if isinstance(_, Scan))
        if not args.no_pipeline:
            cfg, _ = load_node_parameters(ROOT / "config" / "agent.yaml", "automerge_agent")
            cfg.odometry.max_num_threads = args.threads
            pipe, keyframes, sensor_s, _, pipeline_cpu_s, _ = run_timed(bag, cfg)
        if args.keep:
            args.keep.mkdir(parents=True, exist_ok=True)
            for name in ("agent.log", "player.log", "keyframes.jsonl"):
                shutil.copy(Path(tmp) / name, args.keep / name)
        ate_lines = []  # read while the bag's folder (a temporary one without --bag) exists
        if (bag.resolve().parent / "ground_truth.json").is_file():
            from automerge_core.sim.ground_truth import load_ground_truth

            gt = load_ground_truth(bag.resolve().parent)
            live = _recorded_keyframes(Path(tmp) / "keyframes.jsonl")
            ate_lines.append(f"keyframe ATE per segment (aligned; keyframes): the node {_ate_line(gt, bag.name, live)}")
            if not args.no_pipeline:
                offline: dict[str, list] = {}
                for kf in keyframes:
                    offline.setdefault(kf.segment_id, []).append(kf)
                ate_lines.append("  the pipeline alone " + _ate_line(gt, bag.name, {
                    seg: (np.array([k.stamp_ns for k in kfs], np.int64), np.array([k.T_odom_keyframe for k in kfs]))
                    for seg, kfs in offline.items()}))
    print(f"machine: {os.cpu_count()} cores; KISS-ICP threads: {args.threads}")
    print(f"agent node (real processes, replay at {args.rate:g} x real time): {node['cpu_s']:.1f} CPU-s; "
          f"done {max(node['done_after_player_s'], 0):.1f} s "
          f"after its player ({node['player_s']:.1f} s); {node['used']} of {node['scans']} scans used, "
          f"{node['keyframes']} keyframes in {node['segments']} segment(s); "
          f"the player {node['player_cpu_s']:.1f} CPU-s")
    print(f"sensors {'best effort (a live driver)' if args.best_effort else 'reliable (a replay)'}: "
          f"{bag_scans} scans in the bag, {node['shed']} shed by the agent (behind its sensor), "
          f"{bag_scans - node['scans'] - node['shed']} never taken (lost in DDS)")
    if not args.no_pipeline:
        print(f"bag {bag}: {pipe.stats['scans']} scans, {sensor_s:.1f} s of data; the node "
              f"{node['cpu_s'] / sensor_s:.2f} cores at the sensor's rate")
        print(f"pipeline alone (this process, bag decoding included): {pipeline_cpu_s:.1f} CPU-s = "
              f"{pipeline_cpu_s / sensor_s:.2f} cores; {len(keyframes)} keyframes")
        print(f"node / pipeline: {node['cpu_s'] / pipeline_cpu_s:.2f} (1.0: the node adds nothing to its pipeline)")
    for line in ate_lines:
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
