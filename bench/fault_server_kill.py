"""Fault injection: the merge server SIGKILLed at random moments of an online run and restarted.

Runs a simulated preset online as real ROS 2 processes (the `automerge demo` scenario:
server, one agent and one bag player per segment, recorder), SIGKILLs the
``automerge_server`` process at ``--kills`` seeded random moments of the playback and
restarts it each time on the same ``store_path``, then compares the final results with
uninterrupted runs of the same bags:

- ``online``: the same scenario online without kills;
- ``offline``: ``automerge merge`` on the same bags (agent pipeline + merge server in
  one process, deterministic).

Compared: clusters, accepted overlaps (pair + direction), accepted closures, keyframes
per segment (and which ones: data lost or duplicated), per-segment T_map_odom (from the
final server store, reopened after the run) and the ATE per cluster against the ground
truth. Prints a table and a verdict (see below).

    python bench/fault_server_kill.py                      # tiny, 3 kills, seed 0
    python bench/fault_server_kill.py --preset demo --kills 5 --seed 2
    python bench/fault_server_kill.py --reference offline  # skip the uninterrupted online run

Online runs vary from run to run even without kills: the agents' odometry and
descriptors differ (keyframe poses by metres on tiny), so closures, poses and sometimes
an overlap differ between any two runs.  To tell a kill's effect from that variance,
each online run's final server result is also compared with never-killed servers fed
exactly the keyframes that run's server stored (its store, replayed into a fresh
server with several update schedules; the geometry answered from the store), and with
the store reopened.  The verdict (PASS, exit code 0) is on what the restarts can
change: the killed run equals the never-killed servers on its inputs (clusters,
overlaps, closures exactly; T_map_odom within their spread), its saved outputs equal
its store, and no keyframe is lost or duplicated against the uninterrupted run; the
comparison of clusters and overlaps with the uninterrupted run(s) is reported below it.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from automerge_ros.launch.demo import _config_dir, build_scenario, ensure_dataset
from automerge_ros.launch.launcher import Launcher, ProcessSpec, Scenario

T_TOL_M = 0.05  # T_map_odom translation tolerance of "equal" [m]
REPLAY_UPDATE_EVERY = (3, 5, 10, 20, 40)  # update schedules of the same-input never-killed servers
R_TOL_DEG = 0.1  # and rotation [deg]


# ---------------------------------------------------------------------------------------------
# the online run, with a server supervisor that kills and restarts it
@dataclass
class KillEvent:
    t_s: float  # since the scenario start
    stored_keyframes: int  # keyframes in the store when it died
    down_s: float  # until the restart


@dataclass
class ServerSupervisor:
    """Runs the scenario's server process outside the Launcher (which fails a scenario whose
    service dies), SIGKILLs it at the given moments and restarts it with the same argv."""

    spec: ProcessSpec
    env: dict[str, str]
    log_path: Path
    store_path: Path
    kill_at_s: list[float]
    down_s: list[float]
    events: list[KillEvent] = field(default_factory=list)
    proc: subprocess.Popen | None = None
    starts: int = 0
    died_on_its_own: list[int] = field(default_factory=list)

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "a")
        log.write(f"==== fault_server_kill: server start #{self.starts + 1} ====\n")
        log.flush()
        self.proc = subprocess.Popen(self.spec.argv(Path(".")), env=dict(os.environ, **self.env, PYTHONUNBUFFERED="1"),
                                     stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.starts += 1

    def run(self, t0: float, stop: threading.Event) -> None:
        self.start()
        for at, down in zip(self.kill_at_s, self.down_s):
            while not stop.is_set() and time.monotonic() - t0 < at:
                self._check()
                stop.wait(0.05)
            if stop.is_set():
                return
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()
            t = time.monotonic() - t0
            self.events.append(KillEvent(round(t, 2), _stored_keyframes(self.store_path), down))
            print(f"[fault_server_kill] t={t:6.1f} s: SIGKILL automerge_server "
                  f"({self.events[-1].stored_keyframes} keyframes stored); restart in {down:.1f} s", flush=True)
            if stop.wait(down):
                return
            self.start()
        while not stop.is_set():
            self._check()
            stop.wait(0.2)

    def _check(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:  # died without our kill: restart too
            self.died_on_its_own.append(self.proc.returncode)
            print(f"[fault_server_kill] automerge_server exited on its own (rc {self.proc.returncode}); restarting",
                  flush=True)
            self.start()

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        for sig, grace in ((signal.SIGINT, 10.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                return
            try:
                self.proc.wait(timeout=grace)
                return
            except subprocess.TimeoutExpired:
                continue


def _stored_keyframes(store: Path) -> int:
    try:
        db = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
        try:
            return int(db.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0])
        finally:
            db.close()
    except sqlite3.Error:
        return -1


def _bag_duration_s(bag: Path) -> float:
    import yaml

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return info["duration"]["nanoseconds"] * 1e-9


def kill_schedule(rng: random.Random, kills: int, window: tuple[float, float], down: tuple[float, float],
                  min_gap_s: float = 4.0) -> tuple[list[float], list[float]]:
    """``kills`` sorted moments in ``window`` at least min_gap_s + the downtime apart."""
    downs = [round(rng.uniform(*down), 2) for _ in range(kills)]
    for _ in range(1000):
        at = sorted(round(rng.uniform(*window), 2) for _ in range(kills))
        if all(b - a >= min_gap_s + d for a, b, d in zip(at, at[1:], downs)):
            return at, downs
    raise SystemExit(f"cannot place {kills} kills {min_gap_s} s apart in {window}; fewer --kills or a longer run")


def run_online(dataset: Path, segments: list[str], out: Path, config_dir: Path, args: argparse.Namespace,
               kills: int) -> dict:
    if out.exists():
        shutil.rmtree(out)
    (out / "logs").mkdir(parents=True)
    scenario = build_scenario(dataset, segments, out, config_dir, rate=args.rate, stagger_s=args.stagger_s,
                              order_seed=args.order_seed, timeout_s=args.timeout_s)
    server = next(p for p in scenario.processes if p.command == "automerge_server")
    rest = Scenario(name=f"{scenario.name}_without_server", env=scenario.env,
                    processes=[p for p in scenario.processes if p is not server], timeout_s=scenario.timeout_s,
                    stop_grace_s=scenario.stop_grace_s)
    # Kill window: from the first agent's start to the end of the agents' final flush.
    starts = [p.start_after_s for p in scenario.processes if p.command == "automerge_player"]
    durations = [_bag_duration_s(dataset / s) / args.rate for s in segments]
    play_end = max(starts) + max(durations)
    rng = random.Random(args.seed)
    kill_at, downs = kill_schedule(rng, kills, (min(starts) + 1.0, play_end + args.kill_tail_s),
                                   (args.down_min_s, args.down_max_s)) if kills else ([], [])
    store = Path(server.params["store_path"])
    sup = ServerSupervisor(server, dict(scenario.env, **server.env), out / "logs" / "server.log", store,
                           kill_at, downs)
    print(f"[fault_server_kill] {out.name}: {kills} kill(s) at {kill_at} s (downtime {downs} s); "
          f"playback ends about {play_end:.0f} s", flush=True)
    stop = threading.Event()
    t0 = time.monotonic()
    thread = threading.Thread(target=sup.run, args=(t0, stop), daemon=True)
    thread.start()
    error = None
    try:
        launcher = Launcher(rest, log_dir=out / "logs", out=open(out / "logs" / "all.log", "a"))
        launcher.run()
    except Exception as exc:  # report it: a failed run is a result too
        error = f"{type(exc).__name__}: {exc}"
        print(f"[fault_server_kill] {out.name}: {error}", flush=True)
    finally:
        stop.set()
        thread.join(timeout=30)
        sup.stop()
    wall = time.monotonic() - t0
    info = {"out": str(out), "store": str(store), "kills": [e.__dict__ for e in sup.events],
            "server_starts": sup.starts, "server_died_on_its_own": sup.died_on_its_own, "error": error,
            "wall_s": round(wall, 1), "seed": args.seed, "kill_schedule_s": kill_at, "down_s": downs}
    (out / "fault_meta.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


# ---------------------------------------------------------------------------------------------
# results of a run, in one comparable form
def _from_result(result, server, stored: list[tuple[str, int, int]]) -> dict:
    return {
        "clusters": [list(c) for c in result.clusters],
        "overlaps": sorted((o.seg_a, o.seg_b, o.direction) for o in result.overlaps if o.accepted),
        "closures": sorted((c.seg_a, c.idx_a, c.seg_b, c.idx_b) for c in result.closures if c.accepted),
        "keyframes": {s: server.num_keyframes(s) for s in sorted(result.cluster_of)},
        "keyframe_ids": sorted(stored),
        "T_map_odom": {s: np.asarray(T) for s, T in result.T_map_odom.items()},
        "stats": dict(result.stats),
    }


def summarize_store(store: Path, config_dir: Path, tmp: Path) -> dict:
    """The final state of an online run: its server store, copied and reopened (the cached
    registrations make this a replay, not a recomputation)."""
    from automerge_core.offline.merge import load_merge_config
    from automerge_core.server.loop import serve
    from automerge_core.server.merge_server import MergeServer

    tmp.mkdir(parents=True, exist_ok=True)
    copy = tmp / "server.db"
    for suffix in ("", "-wal", "-shm"):
        src = Path(str(store) + suffix)
        if src.is_file():
            shutil.copy(src, str(copy) + suffix)
    _, cfg = load_merge_config(config_dir / "server.yaml")
    srv = MergeServer(cfg, store_path=copy)
    # geometry still missing at the end cannot be fetched any more: note it
    r = serve(srv, [], None, max_rounds=3)
    stored = [(kf.segment_id, kf.index, kf.stamp_ns) for kf in srv.store.keyframes()]
    out = _from_result(r, srv, stored)
    out["pending_geometry"] = len(srv.needed_geometry())
    out["stored_rows"] = len(stored)
    srv.close()
    return out


def replay_uninterrupted(store: Path, config_dir: Path, update_every: int = 10) -> dict:
    """The same inputs through a fresh, never-killed server: the keyframes of an online run's
    store in their arrival order (update() every ``update_every``), the geometry it asks
    for answered from that store. Isolates the server's restarts from the agents'
    run-to-run variance (online odometry and descriptors differ between runs)."""
    from automerge_core.offline.merge import load_merge_config
    from automerge_core.server.loop import serve
    from automerge_core.server.merge_server import MergeServer
    from automerge_core.server.store import KeyframeStore

    src = KeyframeStore(store)  # read only here: copied already where needed
    keyframes = src.keyframes()
    _, cfg = load_merge_config(config_dir / "server.yaml")
    srv = MergeServer(cfg)
    missing = set()

    def stored(seg: str, idx: int) -> np.ndarray | None:
        pts = src.get_geometry(seg, idx)
        if pts is None:
            missing.add((seg, idx))
        return pts

    r = serve(srv, keyframes, stored, update_every=update_every)
    out = _from_result(r, srv, [(kf.segment_id, kf.index, kf.stamp_ns) for kf in keyframes])
    out["pending_geometry"] = len(srv.needed_geometry())
    out["geometry_not_in_store"] = len(missing)
    src.close()
    srv.close()
    return out


def keyframe_variance(a: Path, b: Path) -> dict:
    """How much two runs' agents differ: largest keyframe pose / descriptor difference."""
    from automerge_core.server.store import KeyframeStore

    sa, sb = KeyframeStore(a), KeyframeStore(b)
    ka = {(k.segment_id, k.index): k for k in sa.keyframes()}
    kb = {(k.segment_id, k.index): k for k in sb.keyframes()}
    common = sorted(set(ka) & set(kb))
    out = {"common": len(common),
           "max_pose_dt_m": max((float(np.linalg.norm(ka[k].T_odom_keyframe[:3, 3] - kb[k].T_odom_keyframe[:3, 3]))
                                 for k in common), default=0.0),
           "max_descriptor_diff": max((float(np.max(np.abs(ka[k].descriptor - kb[k].descriptor))) for k in common),
                                      default=0.0)}
    sa.close()
    sb.close()
    return out


def read_online_outputs(out: Path, store_summary: dict) -> dict:
    """What the running server itself saved at the end (report.json, loop_closures.csv,
    trajectories/ and odometry/), in the comparable form; T_map_odom fitted from the
    optimized vs odometry keyframe poses (as the backend does). Keyframe ids: the store's."""
    from automerge_core.server.backend import fit_T_map_odom
    from automerge_core.io.tum import read_tum

    rep = out / "report.json"
    if not rep.is_file():
        return {}
    report = json.loads(rep.read_text())
    closures = []
    with (out / "loop_closures.csv").open() as f:
        for row in csv.DictReader(f):
            if row["accepted"] == "True":
                closures.append((row["segment_a"], int(row["keyframe_a"]), row["segment_b"], int(row["keyframe_b"])))
    T = {}
    for seg in report.get("segments", []):
        traj, odom = out / "trajectories" / f"{seg}.tum", out / "odometry" / f"{seg}.tum"
        if traj.is_file() and odom.is_file():
            _, Tm = read_tum(traj)
            _, To = read_tum(odom)
            T[seg] = fit_T_map_odom(To, Tm) if len(Tm) == len(To) else np.eye(4)
    return {"clusters": report.get("clusters"),
            "overlaps": sorted((o["a"], o["b"], o["direction"]) for o in report.get("overlaps", []) if o["accepted"]),
            "closures": sorted(closures), "keyframes": dict(sorted(report.get("keyframes", {}).items())),
            "keyframe_ids": store_summary["keyframe_ids"], "stored_rows": store_summary["stored_rows"],
            "T_map_odom": T, "stats": report.get("server_stats", {}),
            "pending_geometry": store_summary["pending_geometry"]}


def run_offline(dataset: Path, segments: list[str], config_dir: Path) -> dict:
    """`automerge merge` on the same bags, with the online agents' settings."""
    from automerge_core.offline.merge import MergeJob, build_outputs, load_merge_config, serve_offline
    from automerge_core.server.merge_server import MergeServer

    agent_cfg, _ = load_merge_config(config_dir / "agent.yaml")
    _, server_cfg = load_merge_config(config_dir / "server.yaml")
    if hasattr(agent_cfg, "odometry") and hasattr(agent_cfg.odometry, "max_num_threads"):
        agent_cfg.odometry.max_num_threads = 1  # as the demo's agents
    job = MergeJob(agent_cfg, server_cfg)
    t0 = time.monotonic()
    keyframes, _ = job.run_agents([dataset / s for s in segments])
    srv = MergeServer(server_cfg)
    r = serve_offline(srv, keyframes)
    stored = [(kf.segment_id, kf.index, kf.stamp_ns) for kf in keyframes]
    out = _from_result(r, srv, stored)
    by_key = {(kf.segment_id, kf.index): kf.submap for kf in keyframes}
    out["_outputs"] = build_outputs(srv, r, lambda s, i: by_key.get((s, i)))
    out["pending_geometry"] = len(srv.needed_geometry())
    out["wall_s"] = round(time.monotonic() - t0, 1)
    srv.close()
    return out


def ate_online(out: Path, gt) -> dict:
    from automerge_core.eval.evaluate import evaluate_run

    ev = evaluate_run(out, gt)
    return {k: (c.get("ate_rmse_m"), c.get("global_path_ate_rmse_m")) for k, c in ev.get("clusters_ate", {}).items()}


def ate_offline(outputs, gt) -> dict:
    from automerge_core.eval.evaluate import evaluate_outputs

    ev = evaluate_outputs(outputs, gt)
    return {k: (c.get("ate_rmse_m"), None) for k, c in ev.get("clusters_ate", {}).items()}


# ---------------------------------------------------------------------------------------------
# comparison
def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def compare(a: dict, ref: dict) -> dict:
    """Differences of run ``a`` against reference ``ref``."""
    d: dict = {}
    d["clusters_equal"] = sorted(map(sorted, a["clusters"])) == sorted(map(sorted, ref["clusters"]))
    d["overlaps_equal"] = a["overlaps"] == ref["overlaps"]
    d["overlaps_only_here"] = sorted(set(a["overlaps"]) - set(ref["overlaps"]))
    d["overlaps_missing"] = sorted(set(ref["overlaps"]) - set(a["overlaps"]))
    d["closures_equal"] = a["closures"] == ref["closures"]
    sa, sr = set(a["closures"]), set(ref["closures"])
    d["closures_common"], d["closures_only_here"], d["closures_missing"] = len(sa & sr), len(sa - sr), len(sr - sa)
    d["keyframes_equal"] = a["keyframes"] == ref["keyframes"]
    ka, kr = set(a["keyframe_ids"]), set(ref["keyframe_ids"])
    d["keyframes_lost"] = len(kr - ka)  # the reference holds, this run does not
    d["keyframes_extra"] = len(ka - kr)
    d["keyframe_rows_duplicated"] = a.get("stored_rows", len(a["keyframe_ids"])) - len(ka)
    dt, dr = {}, {}
    for s, T in a["T_map_odom"].items():
        if s in ref["T_map_odom"]:
            R = ref["T_map_odom"][s]
            dt[s] = float(np.linalg.norm(T[:3, 3] - R[:3, 3]))
            dr[s] = _rot_deg(R[:3, :3].T @ T[:3, :3])
    d["T_map_odom_dt_m"], d["T_map_odom_dr_deg"] = dt, dr
    d["T_equal"] = bool(dt) and max(dt.values()) <= T_TOL_M and max(dr.values()) <= R_TOL_DEG \
        and set(a["T_map_odom"]) == set(ref["T_map_odom"])
    d["equal"] = all(d[k] for k in ("clusters_equal", "overlaps_equal", "closures_equal", "keyframes_equal",
                                    "T_equal")) and d["keyframes_lost"] == 0 and d["keyframes_extra"] == 0
    return d


def _fmt_clusters(c) -> str:
    return " ".join("{" + ",".join(x) + "}" for x in c)


def print_table(runs: dict[str, dict], comparisons: dict[str, dict], ate: dict[str, dict]) -> None:
    names = list(runs)
    w = max(14, *(len(n) for n in names))
    print("\n== results ==")
    rows = [
        ("clusters", lambda r, n: _fmt_clusters(r["clusters"])),
        ("accepted overlaps", lambda r, n: str(len(r["overlaps"])) + " " + " ".join(
            f"{a}-{b}({d[0]})" for a, b, d in r["overlaps"])),
        ("accepted closures", lambda r, n: str(len(r["closures"]))),
        ("keyframes/segment", lambda r, n: " ".join(f"{s}:{k}" for s, k in r["keyframes"].items())),
        ("pending geometry", lambda r, n: str(r.get("pending_geometry", "-"))),
        ("ATE kf / path [m]", lambda r, n: " ".join(f"c{k}:{v[0]}/{v[1]}" for k, v in ate.get(n, {}).items())),
    ]
    for label, fn in rows:
        print(f"{label:<20}")
        for n in names:
            print(f"  {n:<{w}} {fn(runs[n], n)}")
    segs = sorted({s for r in runs.values() for s in r["T_map_odom"]})
    print("T_map_odom (translation x y z [m], yaw [deg])")
    for n in names:
        parts = []
        for s in segs:
            T = runs[n]["T_map_odom"].get(s)
            if T is not None:
                yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
                parts.append(f"{s}:({T[0, 3]:.2f},{T[1, 3]:.2f},{T[2, 3]:.2f};{yaw:.2f})")
        print(f"  {n:<{w}} {' '.join(parts)}")
    print("\n== differences ==")
    for label, d in comparisons.items():
        dt = max(d["T_map_odom_dt_m"].values(), default=float("nan"))
        dr = max(d["T_map_odom_dr_deg"].values(), default=float("nan"))
        print(f"  {label}: {'EQUAL' if d['equal'] else 'DIFFERENT'}")
        print(f"    clusters {'=' if d['clusters_equal'] else '≠'}  overlaps {'=' if d['overlaps_equal'] else '≠'}"
              f" (only here {d['overlaps_only_here']}, missing {d['overlaps_missing']})")
        print(f"    closures {'=' if d['closures_equal'] else '≠'} (common {d['closures_common']}, only here "
              f"{d['closures_only_here']}, missing {d['closures_missing']})")
        print(f"    keyframes {'=' if d['keyframes_equal'] else '≠'} (lost {d['keyframes_lost']}, extra "
              f"{d['keyframes_extra']}, duplicated rows {d['keyframe_rows_duplicated']})")
        print(f"    T_map_odom max |dt| {dt:.4f} m, max rotation {dr:.4f} deg (tolerance {T_TOL_M} m, {R_TOL_DEG} deg)")


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--preset", default="tiny", help="simulator preset: tiny (default) or demo")
    p.add_argument("--sim-seed", type=int, default=0, help="simulator seed (default: %(default)s)")
    p.add_argument("--data", type=Path, default=Path("data"), help="simulated datasets, reused (default: %(default)s)")
    p.add_argument("--out", type=Path, default=Path("results/fault_server_kill"), help="output directory")
    p.add_argument("--kills", type=int, default=3, help="SIGKILLs of the server during the run (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments and downtimes (default: %(default)s)")
    p.add_argument("--down-min-s", type=float, default=0.5, help="shortest downtime before the restart [s]")
    p.add_argument("--down-max-s", type=float, default=4.0, help="longest downtime before the restart [s]")
    p.add_argument("--kill-tail-s", type=float, default=40.0,
                   help="kills may also fall this long after the playback ends (the agents' final flush, "
                        "geometry requests) (default: %(default)s s)")
    p.add_argument("--reference", choices=["both", "online", "offline"], default="both",
                   help="uninterrupted run(s) to compare with (default: %(default)s)")
    p.add_argument("--rate", type=float, default=1.0, help="playback rate (default: real time)")
    p.add_argument("--stagger-s", type=float, default=4.0, help="delay between segment starts (default: %(default)s s)")
    p.add_argument("--order-seed", type=int, default=3, help="seed of the segments' start order (default: %(default)s)")
    p.add_argument("--timeout-s", type=float, default=400.0, help="recorder timeout per run (default: %(default)s s)")
    p.add_argument("--config-dir", type=Path, default=None, help="directory with agent.yaml and server.yaml")
    p.add_argument("--analyze-only", action="store_true",
                   help="reuse the online runs already in --out (their fault_meta.json) instead of running them")
    args = p.parse_args(argv)

    os.environ.setdefault("TQDM_DISABLE", "1")  # the offline agents' progress bars
    from automerge_core.sim import load_ground_truth

    if "ROS_DOMAIN_ID" not in os.environ:  # a domain of its own, as the demo
        os.environ["ROS_DOMAIN_ID"] = str(1 + (os.getpid() * 7 + random.randrange(1000)) % 101)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    config_dir = _config_dir(args)
    dataset = ensure_dataset(args.data, args.preset, args.sim_seed)
    gt = load_ground_truth(dataset)
    segments = sorted(gt.segments)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"[fault_server_kill] preset {args.preset} seed {args.sim_seed}: {len(segments)} segments; "
          f"{args.kills} kills (seed {args.seed}); ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}", flush=True)

    runs: dict[str, dict] = {}
    ate: dict[str, dict] = {}
    meta: dict[str, dict] = {}
    replays: dict[str, list[str]] = {}
    plan = [("killed", args.kills)]
    if args.reference in ("both", "online"):
        plan.insert(0, ("online", 0))
    for name, kills in plan:
        meta_file = args.out / name / "fault_meta.json"
        if args.analyze_only and meta_file.is_file():
            info = json.loads(meta_file.read_text())
        else:
            info = run_online(dataset, segments, args.out / name, config_dir, args, kills)
        info["out"], info["store"] = Path(info["out"]), Path(info["store"])
        meta[name] = info
        reopened = summarize_store(info["store"], config_dir, args.out / f"{name}_replay")
        saved = read_online_outputs(info["out"], reopened)
        if not saved:
            raise SystemExit(f"{name}: the server saved no results ({info['error']}); see {info['out'] / 'logs'}")
        runs[name] = saved
        runs[f"{name}/reopened"] = reopened
        replays[name] = [f"{name}/reopened"]
        for k in REPLAY_UPDATE_EVERY:
            runs[f"{name}/replay-u{k}"] = replay_uninterrupted(args.out / f"{name}_replay" / "server.db", config_dir, k)
            replays[name].append(f"{name}/replay-u{k}")
        ate[name] = ate_online(info["out"], gt)
    if args.reference in ("both", "offline"):
        runs["offline"] = run_offline(dataset, segments, config_dir)
        ate["offline"] = ate_offline(runs["offline"].pop("_outputs"), gt)
        meta["offline"] = {"wall_s": runs["offline"]["wall_s"]}

    comparisons = {}
    same_input: dict[str, dict] = {}
    for name in replays:
        # the run's own final result against never-killed servers fed the same keyframes
        cmps = [compare(runs[name], runs[r]) for r in replays[name]]
        spread = max((max(compare(runs[a], runs[b])["T_map_odom_dt_m"].values(), default=0.0)
                      for a in replays[name] for b in replays[name] if a < b), default=0.0)
        nearest = min(max(c["T_map_odom_dt_m"].values(), default=0.0) for c in cmps)
        same_input[name] = {
            "structure_equal": all(c["clusters_equal"] and c["overlaps_equal"] and c["closures_equal"]
                                   and c["keyframes_equal"] for c in cmps),
            "saved_equals_reopened_store": cmps[0]["clusters_equal"] and cmps[0]["closures_equal"]
            and cmps[0]["overlaps_equal"] and cmps[0]["keyframes_equal"],
            "T_nearest_m": nearest, "T_spread_m": spread,
            "T_within_spread": nearest <= max(T_TOL_M, spread)}
    primary = "online" if "online" in runs else "offline"
    for ref in ("online", "offline"):
        if ref in runs:
            comparisons[f"killed vs {ref}"] = compare(runs["killed"], runs[ref])
    if "online" in runs and "offline" in runs:
        comparisons["online vs offline (run-to-run baseline)"] = compare(runs["online"], runs["offline"])

    shown = {n: r for n, r in runs.items() if "/replay-u" not in n}
    print_table(shown, comparisons, ate)
    print("\n== same inputs, never-killed server (keyframes of the run's store, fresh server, "
          f"update() every {list(REPLAY_UPDATE_EVERY)} keyframes, and the store reopened) ==")
    for name, s_ in same_input.items():
        print(f"  {name}: clusters/overlaps/closures/keyframes equal to all: {s_['structure_equal']}; saved outputs == "
              f"reopened store: {s_['saved_equals_reopened_store']}; T_map_odom {s_['T_nearest_m']:.4f} m from the "
              f"nearest, the never-killed ones spread over {s_['T_spread_m']:.4f} m")
    print("\n== kills ==")
    for name, info in meta.items():
        if "kills" in info:
            kills = [(k['t_s'], k['stored_keyframes']) for k in info['kills']]
            print(f"  {name}: {len(info['kills'])} kill(s) {kills}"
                  f" (t [s], keyframes stored at the kill); server starts {info['server_starts']}; "
                  f"died on its own {info['server_died_on_its_own']}; run error {info['error']}; "
                  f"wall {info['wall_s']} s")
    k = runs["killed"]["stats"]
    print(f"  killed run's server counters: accepted {k.get('accepted')}, duplicates "
          f"{k.get('duplicates', k.get('rejected_duplicate'))}, rejected "
          f"{ {a: b for a, b in k.items() if a.startswith('rejected_')} }")
    variance = None
    if "online" in runs:
        variance = keyframe_variance(args.out / "online_replay" / "server.db", args.out / "killed_replay" / "server.db")
        print(f"  agents' run-to-run variance (online vs killed run, same keyframe ids): keyframe poses differ by up "
              f"to {variance['max_pose_dt_m']:.3f} m, descriptors by up to {variance['max_descriptor_diff']:.3f}")

    # Verdict. (1) the restarted server: its final result equals never-killed servers' on the
    # same keyframes (clusters, overlaps, closures exactly; T_map_odom within their spread);
    # (2) nothing lost: the same keyframes as the uninterrupted run, no geometry pending;
    # (3) the same clusters and accepted overlaps as the uninterrupted run(s).  Closures and
    # poses against another online run are reported: the agents differ between runs.
    si = same_input["killed"]
    main_cmp = comparisons[f"killed vs {primary}"]
    nothing_lost = (main_cmp["keyframes_lost"] == 0 and main_cmp["keyframes_extra"] == 0
                    and main_cmp["keyframes_equal"] and runs["killed"]["pending_geometry"] == 0)
    structure = all(c["clusters_equal"] and c["overlaps_equal"] for n, c in comparisons.items()
                    if n.startswith("killed vs"))
    checks = {"restarted server == never-killed server on the same inputs": si["structure_equal"]
              and si["T_within_spread"],
              "saved outputs == reopened store": si["saved_equals_reopened_store"],
              f"no keyframe lost or duplicated vs the uninterrupted {primary} run, no geometry pending": nothing_lost,
              "no run error": not meta["killed"]["error"]}
    ok = all(checks.values())
    verdict = "PASS" if ok else "FAIL"
    print(f"\nVERDICT: {verdict} ({len(meta['killed']['kills'])} server SIGKILLs, seed "
          f"{meta['killed'].get('seed', args.seed)}): the restarts "
          + ("lost nothing and changed nothing" if ok else "changed the result or lost data"))
    for label, v in checks.items():
        print(f"  [{'x' if v else ' '}] {label}")
    # Against the uninterrupted run(s): equal, or different by what the agents sent.
    agents_differ = variance is not None and variance["max_pose_dt_m"] > 1e-6
    print(f"  [{'x' if structure else ' '}] clusters and accepted overlaps == uninterrupted run(s)"
          + ("" if structure or not (ok and agents_differ) else
             "  <- not the restarts: a never-killed server on this run's keyframes gives the same; "
             "the agents' keyframes differ from run to run"))
    for label, c in comparisons.items():
        dt = max(c["T_map_odom_dt_m"].values(), default=float("nan"))
        print(f"  {label}: closures common {c['closures_common']}, only here {c['closures_only_here']}, missing "
              f"{c['closures_missing']}; T_map_odom up to {dt:.3f} m apart")
    (args.out / "summary.json").write_text(json.dumps(_jsonable(
        {"args": vars(args), "runs": runs, "comparisons": comparisons, "same_input": same_input, "ate": ate,
         "meta": meta, "agent_variance": variance, "checks": checks, "verdict": verdict,
         "clusters_and_overlaps_equal_to_uninterrupted": structure}), indent=1, default=str)
        + "\n")
    print(f"  details: {args.out / 'summary.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
