"""Why a city run missed its overlaps: each missed pair's hypotheses against the ground truth.

    python bench/missed_overlaps.py --work DIR [--result DIR/city_scale.json] [--set lcd.rigid_hypotheses=0]

For every true overlap of 50 m or more that a `bench/city_scale.py` run (WORK/city_scale.json,
or --result) did not accept, it rebuilds the pair's hypotheses from the cached keyframes of
WORK/keyframes/ as the server does (config/server.yaml's lcd and registration, with the
--set overrides) and prints per direction: the matches, how many of them are true (their two
keyframes within --true-within-m of each other in the ground truth, headed the same way for a
same-direction hypothesis, opposite ways for a reverse one), the path length they
span, and how far the rough fit (registration.rough_transform of the matches) starts each
verify pair's ICP from the true relative pose (median over the verify pairs; ICP's first
correspondence distance is correspondence_schedule_m[0], 3 m), beside the run's verdict.
The last lines count the hypotheses whose matches are mostly true but whose rough fit starts
ICP more than 10 m or 5 degrees off.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from automerge_core.geometry import inv_T, yaw_of

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="the city_scale.py --work folder (keyframe cache)")
    ap.add_argument("--result", type=Path, default=None, help="its result (default WORK/city_scale.json)")
    ap.add_argument("--true-within-m", type=float, default=8.0,
                    help="a match is true when its keyframes are this close in the ground truth [m]")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.NAME=VALUE",
                    help="override a server parameter of config/server.yaml (repeatable)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "bench"))
    from city_scale import load_dataset

    from automerge_core.config import with_overrides
    from automerge_core.node_config import load_node_parameters
    from automerge_core.server.lcd import PairMatcher
    from automerge_core.server.registration import rough_transform, verify_pairs_of

    res = json.loads((args.result or args.work / "city_scale.json").read_text())
    cfg, _ = load_node_parameters(ROOT / "config" / "server.yaml", "automerge_server")
    cfg = with_overrides(cfg, args.set)
    verdicts: dict[tuple[str, str, str], str] = {(r["a"], r["b"], r["direction"]): r["status"]
                                                 for r in res.get("overlap_records", [])}
    missed = [tuple(m) for m in res["overlaps"]["missed"]]
    names = sorted({n for m in missed for n in m})
    data = load_dataset(res["preset"], res["seed"], args.work, segments=names, progress=False)
    length = {(t["a"], t["b"]): t["length_m"] for t in res.get("true_overlaps", [])}
    print("| pair | true overlap m | direction | matches | true | span m | rough fit at the verify pairs "
          "(median m / deg) | verdict |")
    print("|---|---|---|---|---|---|---|---|")
    mostly_true = far_off = 0
    for a, b in missed:
        A, B = data.segments[a], data.segments[b]
        m = PairMatcher(a, b, cfg.lcd)
        m.grow(A.descriptors, B.descriptors)
        true_d = np.linalg.norm(A.T_world_keyframe[:, None, :3, 3] - B.T_world_keyframe[None, :, :3, 3], axis=-1)
        hyps = m.hypotheses(A.T_odom_keyframe[:, :3, 3], B.T_odom_keyframe[:, :3, 3], A.distance_m, B.distance_m)
        if not hyps:
            print(f"| {a}-{b} | {length.get((a, b), float('nan')):.0f} | - | no hypothesis | | | | "
                  f"{verdicts.get((a, b, 'same'), verdicts.get((a, b, 'reverse'), 'no verdict'))} |")
        for h in hyps:
            heading = np.einsum("ij,ij->i", A.T_world_keyframe[h.idx_a, :3, 0], B.T_world_keyframe[h.idx_b, :3, 0])
            true = (true_d[h.idx_a, h.idx_b] <= args.true_within_m) & ((heading > 0) == (h.direction == "same"))
            T, _ = rough_transform(A.T_odom_keyframe[h.idx_a], B.T_odom_keyframe[h.idx_b], h.direction,
                                   cfg.registration)
            errs = []
            for ia, ib in verify_pairs_of(h.idx_a, h.idx_b, cfg.registration.num_verify_pairs):
                start = inv_T(A.T_odom_keyframe[ia]) @ T @ B.T_odom_keyframe[ib]  # ICP's T_kfA_kfB start
                E = inv_T(inv_T(A.T_world_keyframe[ia]) @ B.T_world_keyframe[ib]) @ start
                errs.append((float(np.linalg.norm(E[:3, 3])), float(np.degrees(abs(yaw_of(E))))))
            e_m, e_deg = np.median(np.array(errs), axis=0)
            if true.mean() >= 0.5:
                mostly_true += 1
                far_off += bool(e_m > 10 or e_deg > 5)
            print(f"| {a}-{b} | {length.get((a, b), float('nan')):.0f} | {h.direction} | {len(true)} | "
                  f"{int(true.sum())} | {h.length_m:.0f} | {e_m:.1f} / {e_deg:.1f} | "
                  f"{verdicts.get((a, b, h.direction), 'no verdict')} |")
    print(f"\n{len(missed)} missed overlaps; {mostly_true} hypotheses with at least half their matches true, "
          f"{far_off} of them with a rough fit more than 10 m or 5 degrees off at the verify pairs"
          + (f" (overrides: {', '.join(args.set)})" if args.set else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
