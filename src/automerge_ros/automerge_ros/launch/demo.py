"""`automerge demo`: the whole system as separate ROS 2 processes on a simulated city.

1. simulate the `demo` preset once (reused from --data afterwards);
2. start the merge server, one agent and one bag player per segment (segments in a
   random order, one after another or staggered), and a recorder, on a ROS_DOMAIN_ID of
   their own;
3. wait until every player is done and the server has settled; the recorder saves
   the server's outputs and every agent's global poses;
4. evaluate against the ground truth and write OUT/report.md and OUT/report.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import shutil
import time
from pathlib import Path

from automerge_core.errors import ConfigError
from automerge_ros.launch.launcher import Launcher, ProcessSpec, Scenario

log = logging.getLogger("automerge.demo")

SEQUENTIAL_GAP_S = 5.0  # between one robot's stop and the next one's start [s, wall]
TIMEOUT_SPARE_S = 600.0  # the default --timeout-s past the last robot's stop [s, wall]


def start_times_s(order: list[str], durations_s: dict[str, float], stagger_s: float | None) -> dict[str, float]:
    """When each robot's player starts [s after launch, wall]: every ``stagger_s``, or with
    None one after another (each ``SEQUENTIAL_GAP_S`` after the one before it stopped;
    ``durations_s``: each drive's length in wall time)."""
    starts, t = {}, 2.0
    for seg in order:
        starts[seg] = t
        t += stagger_s if stagger_s is not None else durations_s[seg] + SEQUENTIAL_GAP_S
    return starts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("results/demo"),
                        help="output directory (default: %(default)s)")
    parser.add_argument("--preset", default="demo",
                        help="simulator preset (default: %(default)s; 'tiny' for a quick run)")
    parser.add_argument("--seed", type=int, default=1, help="simulator seed (default: %(default)s)")
    parser.add_argument("--data", type=Path, default=Path("data"),
                        help="where simulated datasets are kept and reused (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback rate of the bags (default: real time)")
    parser.add_argument("--stagger-s", type=float, default=None,
                        help="delay between the starts of consecutive segments [s] (default: none, the robots "
                             "drive one after another, each starting %(gap)s s after the one before it stopped: "
                             "an agent takes about one core, and two cores keep up with one driving robot beside "
                             "the server, not with two (README, Demo)); with a delay shorter than the drives "
                             "several robots drive at once, which wants a core per agent"
                             % {"gap": SEQUENTIAL_GAP_S})
    parser.add_argument("--server-nice", type=int, default=10,
                        help="niceness of the server process, 0-19 (default: %(default)s). On one machine the "
                             "agents must keep pace with their sensors (a scan not registered in time delays "
                             "every keyframe after it), while the server's verification is elastic: what one "
                             "update's budget leaves waits for the next (README, Demo)")
    parser.add_argument("--order-seed", type=int, default=None,
                        help="seed of the random start order (default: random)")
    parser.add_argument("--timeout-s", type=float, default=None,
                        help="give up after this long [s] (default: the last robot's stop plus %(spare)s s)"
                             % {"spare": TIMEOUT_SPARE_S})
    parser.add_argument("--config-dir", type=Path, default=None,
                        help="directory with agent.yaml and server.yaml (default: the repository's config/)")
    parser.add_argument("--lossy-link", type=float, default=0.0, metavar="DROP",
                        help="put a bad link between agents and server (automerge_fault_relay): drop this "
                             "fraction of descriptors, geometry and geometry requests, duplicate 10%% and "
                             "reorder the rest (default: %(default)s, a perfect link)")


def _config_dir(args: argparse.Namespace) -> Path:
    if args.config_dir:
        return args.config_dir
    root = os.environ.get("AUTOMERGE_ROOT")
    candidates = [Path(root) / "config"] if root else []
    candidates.append(Path.cwd() / "config")
    for c in candidates:
        if (c / "agent.yaml").is_file() and (c / "server.yaml").is_file():
            return c
    raise ConfigError("config/agent.yaml and config/server.yaml not found; pass --config-dir")


def ensure_dataset(data_dir: Path, preset: str, seed: int) -> Path:
    """The simulated dataset, generated on the first call and reused afterwards."""
    from automerge_core.sim import generate_dataset

    root = data_dir / f"{preset}_seed{seed}"
    if (root / "ground_truth.json").is_file():
        log.info("reusing %s", root)
        return root
    log.info("simulating preset %r seed %d into %s (once)", preset, seed, root)
    tmp = root.with_name(root.name + ".partial")
    generate_dataset(tmp, preset, seed, overwrite=True)
    if root.exists():
        shutil.rmtree(root)
    tmp.rename(root)
    return root


# The agents' side of automerge_fault_relay (see its docstring).
LOSSY_REMAP = {"/automerge/descriptors": "/lossy/descriptors", "/automerge/geometry": "/lossy/geometry",
               "/automerge/geometry_requests": "/lossy/geometry_requests"}


def build_scenario(dataset: Path, segments: list[str], out: Path, config_dir: Path, *, rate: float,
                   stagger_s: float | None, order_seed: int | None, timeout_s: float | None,
                   lossy_link: float = 0.0, server_nice: int = 0) -> Scenario:
    """The demo's processes. ``stagger_s`` None: the robots drive one after another
    (start_times_s, from the dataset's ground truth); ``timeout_s`` None: the last robot's
    stop plus TIMEOUT_SPARE_S."""
    from automerge_core.sim import load_ground_truth

    order = list(segments)
    random.Random(order_seed).shuffle(order)
    gt = load_ground_truth(dataset)
    durations_s = {}
    for seg in order:
        stamps_ns, _ = gt.poses(seg)
        durations_s[seg] = float(stamps_ns[-1] - stamps_ns[0]) * 1e-9 / rate
    starts = start_times_s(order, durations_s, stagger_s)
    if timeout_s is None:
        timeout_s = max(starts[s] + durations_s[s] for s in order) + TIMEOUT_SPARE_S
    domain = os.environ.get("ROS_DOMAIN_ID") or str(random.Random().randrange(1, 100))
    procs = [ProcessSpec(
        name="server", command="automerge_server", role="service",
        params_file=str(config_dir / "server.yaml"),
        params={"store_path": str(out / "server.db"), "out_dir": str(out), "record_mcap": str(out / "results.mcap")},
        nice=server_nice,
    )]
    if lossy_link > 0:
        procs.append(ProcessSpec(name="link", command="automerge_fault_relay", role="service",
                                 params={"drop_prob": lossy_link, "duplicate_prob": 0.1, "reorder_window": 8,
                                         "seed": 0 if order_seed is None else order_seed}))
    for seg in order:
        start = starts[seg]
        procs.append(ProcessSpec(name=seg, command="automerge_agent", namespace=f"/{seg}", role="service",
                                 params_file=str(config_dir / "agent.yaml"), start_after_s=start - 1.0,
                                 remap=dict(LOSSY_REMAP) if lossy_link > 0 else {},
                                 # a replay: read reliably (nothing lost, never shed), as offline
                                 params={"sensors_reliable": True, "idle_flush_s": 30.0,
                                         # one KISS-ICP thread each: several agents share two cores
                                         "odometry.max_num_threads": 1}))
        procs.append(ProcessSpec(name=f"{seg}_player", command="automerge_player", namespace=f"/{seg}",
                                 role="task", start_after_s=start,
                                 params={"bag": str(dataset / seg), "rate": rate, "topics": ["/points", "/imu"]}))
    procs.append(ProcessSpec(
        name="recorder", command="automerge_recorder", role="task", start_after_s=1.0,
        params={"agents": order, "out_dir": str(out), "expect_segments": len(order), "settle_s": 15.0,
                "timeout_s": timeout_s},
    ))
    log.info("start order: %s (ROS_DOMAIN_ID=%s)", ", ".join(f"{s} at {starts[s]:.0f} s" for s in order), domain)
    env = {"ROS_DOMAIN_ID": domain}
    profile = config_dir / "fastdds_large_data.xml"
    if profile.is_file() and "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile.resolve())
    return Scenario(name="demo", env=env, processes=procs, timeout_s=timeout_s + 60)


def run(args: argparse.Namespace) -> int:
    from automerge_core.eval.evaluate import evaluate_run, judge, write_markdown_report
    from automerge_core.sim import load_ground_truth

    if not 0.0 <= args.lossy_link < 1.0:
        raise ConfigError("--lossy-link is a drop fraction in [0, 1)")
    if not 0 <= args.server_nice <= 19:
        raise ConfigError("--server-nice is a niceness in [0, 19]")
    t0 = time.monotonic()
    config_dir = _config_dir(args)
    dataset = ensure_dataset(args.data, args.preset, args.seed)
    t_sim = time.monotonic() - t0
    gt = load_ground_truth(dataset)
    segments = sorted(gt.segments)
    out = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    scenario = build_scenario(dataset, segments, out, config_dir, rate=args.rate, stagger_s=args.stagger_s,
                              order_seed=args.order_seed, timeout_s=args.timeout_s, lossy_link=args.lossy_link,
                              server_nice=args.server_nice)
    t1 = time.monotonic()
    Launcher(scenario, log_dir=out / "logs").run()
    t_run = time.monotonic() - t1
    evaluation = evaluate_run(out, gt, rate=args.rate)
    evaluation["failures"] = judge(evaluation)
    evaluation["timings_s"] = {"simulation": round(t_sim, 1), "ros_run": round(t_run, 1),
                               "total": round(time.monotonic() - t0, 1)}
    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    report["evaluation"] = evaluation
    report_path.write_text(json.dumps(report, indent=2) + "\n")
    write_markdown_report(out / "report.md", report, dataset)
    print(f"\nAutoMerge demo done in {evaluation['timings_s']['total']:.0f} s")
    print(f"  clusters:          {report.get('clusters')}")
    ov = evaluation.get("overlaps", {})
    print(f"  overlaps found:    precision {ov.get('precision')}, recall {ov.get('recall')}")
    if evaluation.get("delivery"):
        t = evaluation["delivery"]["_total"]
        print(f"  keyframes:         {t['sent']} sent, {t['held_by_server']} held by the server, "
              f"{t['lost']} lost, {t['resent']} re-sent")
    for k, c in evaluation.get("clusters_ate", {}).items():
        print(f"  cluster {k}: keyframe ATE {c.get('ate_rmse_m')} m, global path ATE "
              f"{c.get('global_path_ate_rmse_m')} m, live global_pose ATE {c.get('global_pose_live_ate_rmse_m')} m")
    print(f"  time to merge:     {evaluation.get('time_to_merge_s')} (sensor s)")
    print(f"  scans without IMU: {evaluation.get('scans_without_imu')}")
    print(f"  report:            {out / 'report.md'}")
    print(f"  plots:             {out / 'plots'}")
    if evaluation["failures"]:
        print("\nThe demo MISSED its targets:")
        for f in evaluation["failures"]:
            print(f"  - {f}")
        return 1
    print("  every target met")
    return 0
