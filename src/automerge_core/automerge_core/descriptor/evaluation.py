"""Place-recognition evaluation, the paper's protocol, for every registry descriptor.

Queries are re-cut sub-maps of keyframes at perturbed poses: a yaw rotation from
``yaws_deg`` plus uniform noise of +-``yaw_noise_deg``, and a horizontal offset of
``translations_m`` in a random direction; every (yaw, translation) pair is one
condition of the grid. The database is every keyframe's unperturbed sub-map; a
query retrieves among the keyframes of the *other* segments (its own segment's
neighbours would be trivial matches), and a retrieval is correct when the
retrieved keyframe lies within ``pos_radius_m`` of the query keyframe.

Per condition: Recall@N (N = 1..max_n) over the queries that have a true match;
precision-recall over the top-1 retrievals of all queries (a query without a
true match contributes only false positives) and its maximum F1. Scan Context
ranks with its own yaw-searching distance (similarity = 1 - distance); the
networks rank by cosine similarity. :func:`evaluate_kitti` runs the same metrics
on real KITTI scans, where a scan's positives are the other scans of its sequence.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.descriptor.dataset import SubmapSet, voxel_downsample
from automerge_core.geometry import make_T, rot_z

__all__ = ["EvalConfig", "Embedder", "make_embedders", "retrieval_metrics", "evaluate_submaps",
           "evaluate_kitti", "write_report"]

log = logging.getLogger(__name__)


@dataclass
class EvalConfig:
    """Evaluation protocol.

    yaws_deg: query yaw rotations [deg].
    yaw_noise_deg: uniform noise added to every yaw, +- [deg].
    translations_m: horizontal query offsets [m].
    pos_radius_m: a retrieval within this distance is correct [m].
    max_n: largest N of Recall@N.
    max_queries: at most this many query keyframes (evenly spread; 0: all).
    seed: seed of the perturbations.
    """

    yaws_deg: tuple[float, ...] = (0.0, 15.0, 30.0, 90.0, 180.0)
    yaw_noise_deg: float = 2.5
    translations_m: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    pos_radius_m: float = 10.0
    max_n: int = 25
    max_queries: int = 0
    seed: int = 0


class Embedder:
    """Turns clouds into "codes" and scores a query code against database codes (higher = more alike)."""

    def __init__(self, name: str, encode: Callable[[list[np.ndarray]], Any],
                 score: Callable[[Any, Any], np.ndarray]) -> None:
        self.name, self.encode, self.score = name, encode, score


def _stacked(compute: Callable[[np.ndarray], np.ndarray]) -> Callable[[list[np.ndarray]], np.ndarray]:
    """An encoder of a list of clouds: ``compute`` of each, stacked."""
    return lambda clouds: np.stack([compute(x) for x in clouds])


def make_embedders(names: Sequence[str], weights: str | Path | None = None) -> list[Embedder]:
    """Embedders for registry names; the network names share one model (one forward pass)."""
    from automerge_core.descriptor import default_weights_path, get_descriptor

    out: list[Embedder] = []
    nets = [n for n in names if n in ("fused", "point", "projection")]
    shared: dict[str, Any] = {}
    if nets:
        from automerge_core.descriptor.network import NetworkDescriptor

        model_desc = get_descriptor("fused", weights=weights or default_weights_path())
        assert isinstance(model_desc, NetworkDescriptor)
        cache: dict[str, Any] = {}

        def encode_all(clouds: list[np.ndarray], branch: str) -> np.ndarray:
            if cache.get("clouds") is not clouds:  # holds the list, so its identity stays unique
                cache["clouds"] = clouds
                cache["codes"] = model_desc.compute_all(clouds)
            return cache["codes"][branch]

        shared["encode_all"] = encode_all
    for name in names:
        if name in nets:
            out.append(Embedder(name, functools.partial(shared["encode_all"], branch=name),
                                lambda q, db: db @ q))
        elif name == "scancontext":
            from automerge_core.descriptor.scancontext import ScanContext, distances

            sc = ScanContext()
            out.append(Embedder(name, _stacked(sc.matrix),
                                lambda q, db: 1.0 - distances(q, db)[0]))
        else:
            d = get_descriptor(name)
            out.append(Embedder(name, _stacked(d.compute),
                                lambda q, db: db @ q))
    return out


def retrieval_metrics(scores: np.ndarray, correct: np.ndarray, max_n: int) -> dict[str, Any]:
    """Metrics of a (Q, M) score matrix and its (Q, M) boolean ground truth.

    Recall@N over the queries with at least one correct entry; the PR curve of the
    top-1 retrievals of all queries, swept over their scores; max F1.
    """
    has_pos = correct.any(axis=1)
    order = np.argsort(-scores, axis=1, kind="stable")[:, :max_n]
    hit = np.take_along_axis(correct, order, axis=1)
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), max_n)
    n_pos = max(int(has_pos.sum()), 1)
    recall_at = [float(((first < n) & has_pos).sum() / n_pos) for n in range(1, max_n + 1)]
    top_score = np.take_along_axis(scores, order[:, :1], axis=1)[:, 0]
    top_ok = hit[:, 0]
    srt = np.argsort(-top_score, kind="stable")
    tp = np.cumsum(top_ok[srt])
    fp = np.cumsum(~top_ok[srt])
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / n_pos
    f1 = 2 * precision * recall / np.maximum(precision + recall, 1e-12)
    keep: np.ndarray | list[int] = (
        np.unique(np.linspace(0, len(srt) - 1, min(len(srt), 200)).astype(int)) if len(srt) else [])
    return {
        "num_queries": int(len(scores)),
        "num_with_positive": int(has_pos.sum()),
        "recall_at_1": recall_at[0] if recall_at else 0.0,
        "recall_at_n": recall_at,
        "max_f1": float(f1.max()) if len(f1) else 0.0,
        "pr_curve": {"precision": [float(precision[i]) for i in keep],
                     "recall": [float(recall[i]) for i in keep]},
    }


def _query_indices(data: SubmapSet, cfg: EvalConfig) -> np.ndarray:
    """Every keyframe is a query (at most max_queries, evenly spread)."""
    q = np.arange(len(data))
    if cfg.max_queries and len(q) > cfg.max_queries:
        q = q[np.linspace(0, len(q) - 1, cfg.max_queries).astype(int)]
    return q


def evaluate_submaps(data: SubmapSet, embedders: list[Embedder], cfg: EvalConfig | None = None,
                     progress: bool = True) -> dict[str, Any]:
    """The rotation x translation grid on one sub-map set; metrics per descriptor and condition."""
    cfg = cfg or EvalConfig()
    rng = np.random.default_rng(cfg.seed)
    queries = _query_indices(data, cfg)
    pos = data.positions
    dist = np.linalg.norm(pos[queries][:, None, :2] - pos[None, :, :2], axis=2)
    other = data.segment[queries][:, None] != data.segment[None, :]
    correct = (dist <= cfg.pos_radius_m) & other
    db_clouds = [data.cloud(i) for i in range(len(data))]
    db_codes = {e.name: e.encode(db_clouds) for e in embedders}
    del db_clouds
    conditions = [(y, t) for y in cfg.yaws_deg for t in cfg.translations_m]
    results: dict[str, Any] = {e.name: {"conditions": []} for e in embedders}
    it: Any = conditions
    if progress:
        from tqdm import tqdm

        it = tqdm(conditions, desc="conditions", unit="cond")
    for yaw_deg, trans_m in it:
        clouds = []
        for i in queries:
            yaw = np.deg2rad(yaw_deg + rng.uniform(-cfg.yaw_noise_deg, cfg.yaw_noise_deg))
            phi = rng.uniform(-np.pi, np.pi)
            T = make_T(rot_z(yaw)[:3, :3], [trans_m * np.cos(phi), trans_m * np.sin(phi), 0.0])
            clouds.append(data.cloud(int(i), T))
        for e in embedders:
            codes = e.encode(clouds)
            scores = np.stack([e.score(codes[k], db_codes[e.name]) for k in range(len(queries))])
            scores = np.where(other, scores, -np.inf)
            m = retrieval_metrics(scores, correct, cfg.max_n)
            m.update(yaw_deg=float(yaw_deg), translation_m=float(trans_m))
            results[e.name]["conditions"].append(m)
    for e in embedders:
        _summarize(results[e.name], cfg)
    return {"dataset": {"lidar": data.lidar, "world": data.world, "keyframes": len(data),
                        "segments": len(data.segments), "queries": int(len(queries)),
                        "queries_with_positive": int(correct.any(axis=1).sum())},
            "protocol": _protocol(cfg), "descriptors": results}


def _protocol(cfg: EvalConfig) -> dict[str, Any]:
    from automerge_core.config import to_dict

    return to_dict(cfg)


def _summarize(res: dict[str, Any], cfg: EvalConfig) -> None:
    conds = res["conditions"]
    res["mean_recall_at_1"] = float(np.mean([c["recall_at_1"] for c in conds]))
    res["mean_max_f1"] = float(np.mean([c["max_f1"] for c in conds]))
    res["mean_recall_at_n"] = np.mean([c["recall_at_n"] for c in conds], axis=0).tolist()
    res["recall_at_1_by_yaw"] = {
        str(float(y)): float(np.mean([c["recall_at_1"] for c in conds if c["yaw_deg"] == y]))
        for y in cfg.yaws_deg}


def evaluate_kitti(root: str | Path, embedders: list[Embedder], cfg: EvalConfig | None = None,
                   *, radius_m: float = 50.0, voxel_m: float = 0.5) -> dict[str, Any]:
    """Single KITTI scans: every scan queries all the others; positives: its own sequence.

    Each scan is cut to ``radius_m`` and voxelized at ``voxel_m`` like a sub-map; the
    queries get the same yaw x translation grid (the translation moves the cloud).
    """
    cfg = cfg or EvalConfig()
    rng = np.random.default_rng(cfg.seed)
    root = Path(root)
    clouds, seq = [], []
    for d in sorted(p for p in root.iterdir() if (p / "velodyne").is_dir()):
        for f in sorted((d / "velodyne").glob("*.bin")):
            pts = np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3]
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < radius_m]
            clouds.append(voxel_downsample(pts, voxel_m))
            seq.append(d.name)
    seq_arr = np.asarray(seq)
    correct = (seq_arr[:, None] == seq_arr[None, :]) & ~np.eye(len(seq), dtype=bool)
    db = {e.name: e.encode(clouds) for e in embedders}
    conditions = [(y, t) for y in cfg.yaws_deg for t in (0.0, *cfg.translations_m)]
    results: dict[str, Any] = {e.name: {"conditions": []} for e in embedders}
    for yaw_deg, trans_m in conditions:
        queries = []
        for c in clouds:
            yaw = np.deg2rad(yaw_deg + rng.uniform(-cfg.yaw_noise_deg, cfg.yaw_noise_deg))
            phi = rng.uniform(-np.pi, np.pi)
            shift = np.array([trans_m * np.cos(phi), trans_m * np.sin(phi), 0.0])
            queries.append(((c - shift) @ rot_z(yaw)[:3, :3]).astype(np.float32))
        for e in embedders:
            codes = e.encode(queries)
            scores = np.stack([e.score(codes[k], db[e.name]) for k in range(len(queries))])
            scores[np.eye(len(seq), dtype=bool)] = -np.inf
            m = retrieval_metrics(scores, correct, min(cfg.max_n, len(seq) - 1))
            m.update(yaw_deg=float(yaw_deg), translation_m=float(trans_m))
            results[e.name]["conditions"].append(m)
    for e in embedders:
        _summarize(results[e.name], cfg)
        results[e.name]["recall_at_1_untransformed"] = results[e.name]["conditions"][0]["recall_at_1"]
    return {"dataset": {"root": str(root), "scans": len(clouds), "sequences": sorted(set(seq))},
            "protocol": _protocol(cfg), "descriptors": results}


def write_report(results: dict[str, Any], out_dir: str | Path, title: str = "") -> Path:
    """results.json and plots (Recall@N, PR curves, Recall@1 per yaw) in out_dir."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=1))
    descs = results["descriptors"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    for name, r in descs.items():
        rn = r["mean_recall_at_n"]
        ax[0].plot(range(1, len(rn) + 1), rn, label=f"{name} (R@1 {r['mean_recall_at_1']:.3f})")
        c0 = r["conditions"][0]
        ax[1].plot(c0["pr_curve"]["recall"], c0["pr_curve"]["precision"],
                   label=f"{name} (F1 {c0['max_f1']:.3f})")
        ys = list(r["recall_at_1_by_yaw"])
        ax[2].plot([float(y) for y in ys], [r["recall_at_1_by_yaw"][y] for y in ys], "o-", label=name)
    ax[0].set(xlabel="N", ylabel="Recall@N", title="Recall@N (mean over the grid)")
    c0 = next(iter(descs.values()))["conditions"][0]
    ax[1].set(xlabel="recall", ylabel="precision",
              title=f"PR, yaw {c0['yaw_deg']:g} deg, shift {c0['translation_m']:g} m")
    ax[2].set(xlabel="query yaw [deg]", ylabel="Recall@1", title="Recall@1 by yaw")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out / "place_recognition.png", dpi=110)
    plt.close(fig)
    return path
