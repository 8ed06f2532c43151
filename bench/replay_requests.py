"""Sub-maps a live server asks the robots for, against a one-shot merge, on a replay of the agents' keyframes.

    python bench/replay_requests.py --work DIR [--descriptor D] [--order seg_02,seg_00,...] [--stagger-s 45]
                                    [--wire-resolution-m 0.1]

WORK is a folder of bench/eval_sim.py (its cached agent keyframes: keyframes.pkl, or
keyframes_<model id>.pkl for --descriptor).
The segments start in --order (default: a random one from --order-seed), --stagger-s apart
as the demo starts its robots, and each keyframe arrives at its start plus its stamp's
offset in the bag; the server updates every --update-every keyframes with the live node's
verification budget (config/server.yaml's ``update_verify_budget_s``) and its requests are
answered at once (automerge_core.server.loop.serve). It prints, per segment, the distinct
sub-maps asked for live and by one one-shot update of the same keyframes, when (on the
stream's clock) it first shares a map with another segment, and whether the live result
settled on the one-shot's poses. A few seconds to a minute, against about five
minutes for a live demo run (bench/live_vs_offline.py), whose counts it reproduces within a
few sub-maps (demo seed 1, order 11: 142 against 141 live, 2026-12-18). It leaves out
what the live node's timing does: its timer often updates without new keyframes (then no
overlap waits for growth), the requests' round trips, a byte budget, and the two cores the
server shares with the agents (so a change that merges earlier here may not live:
docs/results.md, Sub-maps a live server asks for). The keyframes are the agent's as
cached, not through the wire format, unless --wire-resolution-m names a geometry step:
then descriptors and sub-maps reach the server as the wire delivers them (the default
WireConfig with that step, automerge_core.link.wire.as_received), as in the live demo.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from automerge_core.link.wire import WireConfig, as_received
from automerge_core.server.loop import serve
from automerge_core.server.merge_server import MergeResult, MergeServer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="a bench/eval_sim.py folder")
    ap.add_argument("--descriptor", default=None, help="whose cached keyframes (default: the agent config's)")
    ap.add_argument("--order", default="", help="start order, comma-separated segments (default: random)")
    ap.add_argument("--order-seed", type=int, default=0, help="seed of the random start order")
    ap.add_argument("--stagger-s", type=float, default=45.0, help="between consecutive starts (the demo's)")
    ap.add_argument("--update-every", type=int, default=2, help="keyframes between two live updates")
    ap.add_argument("--wire-resolution-m", type=float, default=0.0,
                    help="send the keyframes through the wire format at this geometry step [m] (0: as cached)")
    args = ap.parse_args()

    from automerge_core.agent.pipeline import DescriptorConfig
    from automerge_core.node_config import load_node_parameters
    from eval_sim import keyframes_cache  # bench/: the folders' cache names

    descriptor = args.descriptor or DescriptorConfig().model
    cache = keyframes_cache(args.work, args.descriptor)
    if not cache.is_file():
        named = f" --descriptor {args.descriptor}" if args.descriptor else ""
        raise SystemExit(f"{cache} is missing: run bench/eval_sim.py --work {args.work}{named} first")
    keyframes = pickle.loads(cache.read_bytes())
    if args.wire_resolution_m > 0:
        wire = WireConfig(geometry_resolution_m=args.wire_resolution_m)
        wire.validate()
        keyframes = {seg: [as_received(k, wire) for k in ks] for seg, ks in keyframes.items()}
    names = sorted(keyframes)
    order = args.order.split(",") if args.order else \
        [names[k] for k in np.random.default_rng(args.order_seed).permutation(len(names))]
    if sorted(order) != names:
        raise SystemExit(f"--order must name each of {names} once")
    arrivals = []
    for j, seg in enumerate(order):
        t0 = keyframes[seg][0].stamp_ns
        arrivals += [(args.stagger_s * j + (k.stamp_ns - t0) * 1e-9, k) for k in keyframes[seg]]
    arrivals.sort(key=lambda e: e[0])
    stream = [dataclasses.replace(k, submap=None) for _, k in arrivals]
    submaps = {(k.segment_id, k.index): k.submap for ks in keyframes.values() for k in ks}
    root = Path(__file__).resolve().parents[1]
    config, node = load_node_parameters(root / "config" / "server.yaml", "automerge_server")
    budget_s = float(node.update_verify_budget_s)

    def run(live: bool) -> tuple[Counter, MergeResult, float, dict[str, float]]:
        asked: set[tuple[str, int]] = set()
        now = [0.0]  # the stream's clock: arrival of the keyframe before the update [s]
        merged_at: dict[str, float] = {}  # segment -> when it first shared a map with another

        def geometry(seg: str, idx: int):
            asked.add((seg, idx))
            return submaps.get((seg, idx))

        def on_event(kind: str, k: int, _accepted: bool) -> None:
            if kind == "update":
                now[0] = arrivals[k][0]

        def on_result(r) -> None:
            for c in r.clusters:
                for seg in c if len(c) > 1 else ():
                    merged_at.setdefault(seg.split("#")[0], now[0])

        t = time.perf_counter()
        server = MergeServer(config)
        result = serve(server, stream, geometry, update_every=args.update_every if live else 0,
                       verify_budget_s=budget_s if live else 0.0, on_event=on_event, on_result=on_result)
        return Counter(s.split("#")[0] for s, _ in asked), result, time.perf_counter() - t, merged_at

    live, r_live, t_live, merged_at = run(True)
    once, r_once, t_once, _ = run(False)
    start_s = {seg: args.stagger_s * j for j, seg in enumerate(order)}
    end_s = {seg: start_s[seg] + (keyframes[seg][-1].stamp_ns - keyframes[seg][0].stamp_ns) * 1e-9 for seg in names}
    same = all(np.allclose(r_live.poses[s], r_once.poses[s], atol=1e-6) for s in r_once.poses)
    print(f"{args.work.name}, {descriptor}, start order {','.join(order)}, stagger {args.stagger_s:g} s, "
          f"update every {args.update_every} keyframes, budget {budget_s:g} s")
    print("| segment | sub-maps asked live | one-shot | shares a map, s after its start (drive s) |")
    print("|---|---|---|---|")
    for seg in names:
        when = f"{merged_at[seg] - start_s[seg]:.0f}" if seg in merged_at else "never"
        if seg in merged_at and merged_at[seg] > end_s[seg]:
            when += " (after its drive)"
        print(f"| {seg} | {live.get(seg, 0)} | {once.get(seg, 0)} | {when} ({end_s[seg] - start_s[seg]:.0f}) |")
    print(f"| all | {sum(live.values())} | {sum(once.values())} | |")
    print(f"live settled on the one-shot's poses: {same}; closures {r_live.stats['closures_accepted']} / "
          f"{r_once.stats['closures_accepted']}; {t_live:.0f} s live, {t_once:.0f} s one-shot")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
