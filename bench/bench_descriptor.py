"""Descriptor cost: ms per descriptor (2 CPU threads, sub-map preprocessing included),
bytes per descriptor on the wire, model size. Prints figures; asserts nothing.

    python bench/bench_descriptor.py [--threads 2] [--repeats 30] [--submaps SET.npz]

Sub-maps: a cached simulator set (``automerge train --cache DIR`` writes them) or,
by default, a simulated tiny-preset HDL-64 set (takes ~half a minute to simulate).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--submaps", type=Path, default=None, help="a SubmapSet .npz")
    ap.add_argument("--weights", type=Path, default=None)
    args = ap.parse_args()

    import torch

    from automerge_core.descriptor import default_weights_path, get_descriptor
    from automerge_core.descriptor.dataset import TrainingSubmapConfig, SubmapSet, simulate_submaps
    from automerge_core.descriptor.network import preprocess_bev, preprocess_points, preprocess_projection

    torch.set_num_threads(args.threads)
    if args.submaps:
        data = SubmapSet.load(args.submaps)
    else:
        data = simulate_submaps("tiny", 0, "hdl64", TrainingSubmapConfig(), progress=False)
    idx = np.linspace(0, len(data) - 1, args.repeats).astype(int)
    clouds = [data.cloud(int(i)) for i in idx]
    print(f"sub-maps: {len(clouds)} ({data.lidar}), {np.mean([len(c) for c in clouds]):.0f} points on average")
    print(f"torch threads: {torch.get_num_threads()}")
    weights = args.weights or default_weights_path()
    for name in ("fused", "point", "projection", "scancontext", "bev_spectrum"):
        d = get_descriptor(name, weights=weights) if name in ("fused", "point", "projection") else get_descriptor(name)
        d.compute(clouds[0])
        t = time.perf_counter()
        for c in clouds:
            v = d.compute(c)
        ms = (time.perf_counter() - t) / len(clouds) * 1000
        wire = v.nbytes + len(name.encode()) + 4  # float32 vector + model name + dim
        print(f"{name:12s} dim {d.dim:5d}  {ms:7.1f} ms/descriptor  {wire:5d} bytes on the wire")
    d = get_descriptor("fused", weights=weights)
    cfg = d.cfg
    t = time.perf_counter()
    for c in clouds:
        preprocess_points(c, cfg)
    t_pts = (time.perf_counter() - t) / len(clouds) * 1000
    t = time.perf_counter()
    for c in clouds:
        preprocess_projection(c, cfg)
    t_img = (time.perf_counter() - t) / len(clouds) * 1000
    t = time.perf_counter()
    for c in clouds:
        preprocess_bev(c, cfg)
    t_bev = (time.perf_counter() - t) / len(clouds) * 1000
    print(f"fused breakdown: point preprocessing {t_pts:.1f} ms, projection {t_img:.1f} ms, "
          f"BEV spectrum {t_bev:.1f} ms, network = the rest")
    params = sum(p.numel() for p in d.model.parameters())
    size = Path(weights).stat().st_size
    print(f"model: {params} parameters, weights file {size / 1e6:.2f} MB ({weights.name})")


if __name__ == "__main__":
    main()
