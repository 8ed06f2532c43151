"""The per-robot byte budget's trade-off: `automerge demo` without a budget, then with
budgets of fractions of the unbudgeted rate.

    python bench/byte_budget.py --preset tiny --seed 0 --fractions 1 0.3 0.1 --work /tmp/budget

The unbudgeted run gives each robot's mean send rate (bytes the server received from it
over its drive's duration); a budget of fraction f gives every robot f times the largest
of those rates (``budget.bytes_per_s``; burst: ``--burst-fraction`` seconds' worth).
For every run: the budget, bytes received (descriptors / geometry), the time from an
overlap's first hypothesis to its acceptance (median and max over the overlaps), time to
merge per robot, whether the clusters are the expected ones, wrong merges and the merged
keyframe ATE per cluster. Writes WORK/byte_budget.json.
The start order is the same in every run (--order-seed).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _config_with_budget(work: Path, name: str, bytes_per_s: float, burst_bytes: int) -> Path:
    out = work / f"config_{name}"
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(ROOT / "config", out)
    agent = out / "agent.yaml"
    text = agent.read_text()
    text, n1 = re.subn(r"(\n\s+bytes_per_s:) [0-9.e+]+", rf"\1 {bytes_per_s:.1f}", text)
    text, n2 = re.subn(r"(\n\s+burst_bytes:) [0-9]+", rf"\1 {int(burst_bytes)}", text)
    if n1 != 1 or n2 != 1:
        raise SystemExit("config/agent.yaml has no budget.bytes_per_s / budget.burst_bytes to set")
    agent.write_text(text)
    return out


def _run(args, work: Path, name: str, config_dir: Path) -> dict:
    run = work / name
    rc = subprocess.run(["automerge", "demo", "--preset", args.preset, "--seed", str(args.seed),
                         "--data", str(work / "data"), "--out", str(run), "--order-seed", str(args.order_seed),
                         "--config-dir", str(config_dir), *(["--stagger-s", str(args.stagger_s)]
                                                            if args.stagger_s is not None else [])]).returncode
    report = json.loads((run / "report.json").read_text())
    report["_exit"] = rc
    return report


def _summary(name: str, report: dict, gt, budget_bps: float | None) -> dict:
    ev = report.get("evaluation", {})
    received = report.get("bytes_received", {})
    desc = sum(v.get("descriptor", 0) for v in received.values())
    geom = sum(v.get("geometry", 0) for v in received.values())
    waits = [o["accepted_wall_s"] - o["seen_wall_s"] for o in report.get("timeline", {}).get("overlaps", {}).values()
             if "accepted_wall_s" in o]
    rates = {}
    for seg, v in received.items():
        g = gt.segments.get(seg.split("#")[0])
        if g:
            duration_s = max(1e-9, (g["end_stamp_ns"] - g["start_stamp_ns"]) * 1e-9)
            rates[seg] = (v.get("descriptor", 0) + v.get("geometry", 0)) / duration_s
    return {
        "run": name, "budget_bytes_per_s": budget_bps, "exit": report.get("_exit"),
        "descriptor_bytes": desc, "geometry_bytes": geom, "mean_rate_bytes_per_s": rates,
        "overlap_accept_wait_s": {"median": round(float(np.median(waits)), 1) if waits else None,
                                  "max": round(float(max(waits)), 1) if waits else None, "count": len(waits)},
        "time_to_merge_s": ev.get("time_to_merge_s"),
        "clusters": report.get("clusters"), "clusters_match": ev.get("clusters_match"),
        "wrong_merges": ev.get("wrong_merges"),
        "ate_m": {k: c["ate_rmse_m"] for k, c in ev.get("clusters_ate", {}).items()},
        "lost": ev.get("delivery", {}).get("_total", {}).get("lost"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fractions", type=float, nargs="+", default=[1.0, 0.3, 0.1])
    ap.add_argument("--burst-fraction", type=float, default=2.0,
                    help="burst as seconds' worth of the budget (default: %(default)s)")
    ap.add_argument("--order-seed", type=int, default=3)
    ap.add_argument("--stagger-s", type=float, default=None, help="passed to automerge demo (default: its own)")
    ap.add_argument("--work", type=Path, required=True)
    args = ap.parse_args()

    from automerge_core.sim import load_ground_truth
    from automerge_ros.launch.demo import ensure_dataset

    args.work.mkdir(parents=True, exist_ok=True)
    gt = load_ground_truth(ensure_dataset(args.work / "data", args.preset, args.seed))
    rows = []
    base = _run(args, args.work, "unbudgeted", ROOT / "config")
    rows.append(_summary("no budget", base, gt, None))
    peak = max(rows[0]["mean_rate_bytes_per_s"].values())
    for f in args.fractions:
        bps = f * peak
        burst = max(int(args.burst_fraction * bps), 16_000)
        name = f"budget_{f:g}"
        report = _run(args, args.work, name, _config_with_budget(args.work, name, bps, burst))
        rows.append(_summary(f"{f:g} x {peak / 1000:.1f} kB/s", report, gt, round(bps)))
    (args.work / "byte_budget.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"\n{args.preset} seed {args.seed}, start order {args.order_seed}: per-robot byte budget")
    print("| budget | bytes received (descriptors / geometry) | overlap hypothesis to acceptance s "
          "(median / max) | time to merge s | clusters as expected | wrong merges | merged ATE m | exit |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        budget = "none" if r["budget_bytes_per_s"] is None else f"{r['run']} = {r['budget_bytes_per_s']} B/s"
        w = r["overlap_accept_wait_s"]
        ttm = ", ".join(f"{a} {v}" for a, v in (r["time_to_merge_s"] or {}).items()) or "-"
        wrong = len(r["wrong_merges"] or [])
        ate = ", ".join(str(v) for v in r["ate_m"].values())
        print(f"| {budget} | {r['descriptor_bytes'] / 1e3:.0f} kB / {r['geometry_bytes'] / 1e6:.2f} MB | "
              f"{w['median']} / {w['max']} ({w['count']}) | {ttm} | {r['clusters_match']} | {wrong} | {ate} | "
              f"{r['exit']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
