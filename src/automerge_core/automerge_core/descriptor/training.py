"""Training of the fused network: lazy quadruplet loss on tuples mined from ground truth.

Tuples (PointNetVLAD's lazy quadruplet): an anchor keyframe, ``num_pos``
positives within ``pos_radius_m`` of it (one of them, where there is one, from
another segment: a pass in the other lane or direction, or another sensor's
recording, which is what retrieval is for; neighbours on the anchor's own path
are near copies of it), ``num_neg`` negatives farther than
``neg_radius_m`` (half of them the hardest under the current model, refreshed
every ``hard_refresh_steps``, half random), and one "other" negative that is
farther than ``neg_radius_m`` from the anchor and from every negative. With
squared Euclidean distances d of unit vectors and delta_pos the distance to the
closest positive::

    L = max_j [m1 + delta_pos - d(q, n_j)]_+  +  max_j [m2 + delta_pos - d(n*, n_j)]_+

The loss of the fused output is trained together with the same loss on each
branch's own output (weight ``aux_weight``), so one run also yields the
single-branch descriptors ("point", "projection").

Keyframes of sub-map sets with the same ``world`` (same simulated city, e.g.
recorded with two LiDAR models) share coordinates, so their cross-sensor pairs
are positives too; keyframes of different worlds are always negatives.

Inputs are precomputed once (``variants`` per keyframe: random yaw, random
horizontal offset of up to ``augment_translation_m``, random point sampling), so a
step is only the network. Fixed seeds; a checkpoint every ``checkpoint_every``
steps holds the model, the optimizer and the sampler state, and ``resume``
continues from the latest one.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from automerge_core.config import from_dict, to_dict
from automerge_core.descriptor.dataset import SubmapSet
from automerge_core.descriptor.network import (
    FusionNet,
    NetworkConfig,
    preprocess_bev,
    preprocess_points,
    preprocess_projection,
    save_model,
)
from automerge_core.errors import InputError
from automerge_core.geometry import make_T, rot_z

__all__ = ["TrainConfig", "lazy_quadruplet_loss", "TupleMiner", "precompute_inputs", "train"]

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Training parameters.

    pos_radius_m: keyframes closer than this are positives [m] (paper: 10).
    neg_radius_m: keyframes farther than this are negatives [m] (paper: 50).
    num_pos: positives per tuple.
    cross_segment_positives: of them, this many from other segments where the
        anchor has such positives (anchors that have them are drawn half the time).
    num_neg: negatives per tuple.
    margin_1: margin of the anchor-negative term.
    margin_2: margin of the other-negative term.
    aux_weight: weight of each branch's own loss next to the fused loss.
    batch_tuples: tuples per optimizer step.
    steps: optimizer steps in total.
    max_minutes: wall-clock budget of the optimizer steps (0: none). The schedule
        runs on progress = max(step / steps, elapsed / budget), and training stops
        when progress reaches 1, so a slow (shared) machine ends on time with a
        fully decayed learning rate, after fewer steps.
    lr: Adam learning rate (cosine decay to 5 % over the progress).
    weight_decay: Adam weight decay.
    variants: precomputed augmented inputs per keyframe.
    augment_translation_m: horizontal offset of the augmented crops, at most [m].
    augment_upper_fov_prob: share of the augmented crops that lose every point above
        a random elevation (seen from the crop's origin) drawn from
        ``augment_upper_fov_deg``: sensors differ most in their upper field of view
        (+2 deg for an HDL-64 against +15 to +22 deg for a VLP-16 or an OS-128),
        and a dense sub-map keeps that difference near the sensor.
    augment_upper_fov_deg: range of that elevation [deg].
    hard_refresh_steps: steps between recomputations of the hard-negative bank
        (0: random negatives only).
    checkpoint_every: steps between checkpoints.
    seed: seed of numpy and torch.
    threads: torch CPU threads.
    network: the architecture.
    """

    pos_radius_m: float = 10.0
    neg_radius_m: float = 50.0
    num_pos: int = 2
    cross_segment_positives: int = 1
    num_neg: int = 6
    margin_1: float = 0.5
    margin_2: float = 0.2
    aux_weight: float = 0.5
    batch_tuples: int = 4
    steps: int = 1000
    max_minutes: float = 0.0
    lr: float = 1e-3
    weight_decay: float = 1e-5
    variants: int = 4
    augment_translation_m: float = 4.5
    augment_upper_fov_prob: float = 0.5
    augment_upper_fov_deg: tuple[float, float] = (1.0, 15.0)
    hard_refresh_steps: int = 250
    checkpoint_every: int = 100
    seed: int = 0
    threads: int = 2
    network: NetworkConfig = field(default_factory=NetworkConfig)


def lazy_quadruplet_loss(
    query: torch.Tensor,
    positives: torch.Tensor,
    negatives: torch.Tensor,
    other: torch.Tensor,
    margin_1: float = 0.5,
    margin_2: float = 0.2,
) -> torch.Tensor:
    """Mean lazy quadruplet loss: query (B, D), positives (B, P, D), negatives (B, N, D), other (B, D)."""
    d_pos = ((query[:, None] - positives) ** 2).sum(-1).min(dim=1).values  # best positive
    d_neg = ((query[:, None] - negatives) ** 2).sum(-1)
    d_other = ((other[:, None] - negatives) ** 2).sum(-1)
    term_1 = F.relu(margin_1 + d_pos[:, None] - d_neg).max(dim=1).values
    term_2 = F.relu(margin_2 + d_pos[:, None] - d_other).max(dim=1).values
    return (term_1 + term_2).mean()


class TupleMiner:
    """Draws (anchor, positives, negatives, other) index tuples from keyframe positions.

    segment: (K,) id of each keyframe's segment (None: unknown, so no positive
    counts as cross-segment).
    """

    def __init__(self, positions: np.ndarray, world: np.ndarray, cfg: TrainConfig,
                 segment: np.ndarray | None = None) -> None:
        from scipy.spatial import cKDTree

        self.positions = positions
        self.world = world
        self.cfg = cfg
        empty = np.zeros(0, dtype=np.int64)
        self.neighbours: list[np.ndarray] = [empty] * len(positions)
        self.cross: list[np.ndarray] = [empty] * len(positions)  # positives of other segments
        self.near_neg: list[np.ndarray] = [empty] * len(positions)
        for w in np.unique(world):
            idx = np.flatnonzero(world == w)
            tree = cKDTree(positions[idx])
            pos = tree.query_ball_point(positions[idx], cfg.pos_radius_m)
            non_neg = tree.query_ball_point(positions[idx], cfg.neg_radius_m)
            for a, p, nn in zip(idx, pos, non_neg):
                nb = idx[np.asarray(p, dtype=np.int64)]
                self.neighbours[a] = nb[nb != a]
                if segment is not None:
                    self.cross[a] = nb[segment[nb] != segment[a]]
                self.near_neg[a] = idx[np.asarray(nn, dtype=np.int64)]
        self.anchors = np.array([i for i, n in enumerate(self.neighbours) if len(n) > 0], dtype=np.int64)
        self.cross_anchors = np.array([i for i, c in enumerate(self.cross) if len(c) > 0], dtype=np.int64)
        if len(self.anchors) == 0:
            raise InputError("no keyframe has a positive within pos_radius_m: not enough data")
        self.hard: np.ndarray | None = None  # (K, H) hardest negatives per keyframe

    def is_negative(self, a: int, j: np.ndarray) -> np.ndarray:
        return ~np.isin(j, self.near_neg[a])

    def sample(self, rng: np.random.Generator) -> tuple[int, np.ndarray, np.ndarray, int]:
        cfg = self.cfg
        k = len(self.positions)
        use_cross = cfg.cross_segment_positives > 0 and len(self.cross_anchors) > 0 and rng.uniform() < 0.5
        a = int(rng.choice(self.cross_anchors if use_cross else self.anchors))
        nb, cross = self.neighbours[a], self.cross[a]
        n_cross = min(cfg.cross_segment_positives, cfg.num_pos) if len(cross) else 0
        pos = np.concatenate([rng.choice(cross, n_cross, replace=len(cross) < n_cross),
                              rng.choice(nb, cfg.num_pos - n_cross, replace=len(nb) < cfg.num_pos - n_cross)])
        negs: list[int] = []
        if self.hard is not None:
            hard = [int(j) for j in self.hard[a] if self.is_negative(a, np.array([j]))[0]]
            negs += hard[: cfg.num_neg // 2]
        while len(negs) < cfg.num_neg:
            cand = rng.integers(0, k, 4 * cfg.num_neg)
            cand = cand[self.is_negative(a, cand)]
            negs += [int(c) for c in cand if int(c) not in negs][: cfg.num_neg - len(negs)]
        neg = np.asarray(negs, dtype=np.int64)
        far = [a, *neg.tolist()]
        for _ in range(100):
            other = int(rng.integers(0, k))
            if all(self.is_negative(f, np.array([other]))[0] for f in far):
                break
        return a, pos, neg, other


def precompute_inputs(
    data: SubmapSet, net_cfg: NetworkConfig, variants: int, translation_m: float,
    rng: np.random.Generator, progress: bool = True, *,
    upper_fov_prob: float = 0.0, upper_fov_deg: tuple[float, float] = (1.0, 15.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, V, num_points, 3) float16 point inputs, (K, V, 3, H, W) float16 images and
    (K, V, *bev_shape) float32 BEV spectra (augmentations: see TrainConfig)."""
    k = len(data)
    pts = np.zeros((k, variants, net_cfg.num_points, 3), dtype=np.float16)
    img = np.zeros((k, variants, 3, net_cfg.proj_rows, net_cfg.proj_cols), dtype=np.float16)
    bev = np.zeros((k, variants, *net_cfg.bev_shape), dtype=np.float32)
    items = range(k)
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="inputs", unit="keyframe")
    for i in items:
        for v in range(variants):
            yaw = rng.uniform(-np.pi, np.pi)
            r, phi = translation_m * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
            T = make_T(rot_z(yaw)[:3, :3], [r * np.cos(phi), r * np.sin(phi), 0.0])
            cloud = data.cloud(i, T)
            if rng.uniform() < upper_fov_prob:
                top = np.tan(np.deg2rad(rng.uniform(*upper_fov_deg)))
                cloud = cloud[cloud[:, 2] <= top * np.hypot(cloud[:, 0], cloud[:, 1])]
            pts[i, v] = preprocess_points(cloud, net_cfg, rng)
            img[i, v] = preprocess_projection(cloud, net_cfg)
            bev[i, v] = preprocess_bev(cloud, net_cfg)
    return pts, img, bev


def _checkpoint_path(out_dir: Path) -> Path:
    return out_dir / "checkpoint.pt"


def _embed_bank(model: FusionNet, pts: np.ndarray, img: np.ndarray, bev: np.ndarray,
                batch: int = 64) -> np.ndarray:
    model.eval()
    out = []
    with torch.inference_mode():
        for s in range(0, len(pts), batch):
            p = torch.from_numpy(pts[s : s + batch, 0].astype(np.float32))
            m = torch.from_numpy(img[s : s + batch, 0].astype(np.float32))
            out.append(model(p, m, torch.from_numpy(bev[s : s + batch, 0]))["fused"].numpy())
    model.train()
    return np.concatenate(out)


def train(
    data: list[SubmapSet],
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = True,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) into out_dir; returns the history and writes ``checkpoint.pt``.

    data: sub-map sets; their ``lidar`` and ``world`` attributes (see TupleMiner)
    decide which keyframes may be positives of each other.
    stop_after: stop (with a checkpoint) after this many steps of this call, for
    tests of resume.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    data_rng = np.random.default_rng(cfg.seed)

    worlds = [getattr(d, "world", "") or f"set{i}" for i, d in enumerate(data)]
    world_id = {w: i for i, w in enumerate(dict.fromkeys(worlds))}
    positions = np.concatenate([d.positions for d in data])
    world = np.concatenate([np.full(len(d), world_id[w]) for d, w in zip(data, worlds)])
    first_segment = np.cumsum([0] + [len(d.segments) for d in data])
    segment = np.concatenate([d.segment + first_segment[i] for i, d in enumerate(data)])
    miner = TupleMiner(positions, world, cfg, segment)
    t0 = time.perf_counter()
    parts = [precompute_inputs(d, cfg.network, cfg.variants, cfg.augment_translation_m, data_rng, progress,
                               upper_fov_prob=cfg.augment_upper_fov_prob,
                               upper_fov_deg=cfg.augment_upper_fov_deg)
             for d in data]
    pts, img, bev = (np.concatenate([part[x] for part in parts]) for x in range(3))
    prep_s = time.perf_counter() - t0
    log.info("%d keyframes (%d anchors), inputs in %.0f s", len(positions), len(miner.anchors), prep_s)

    model = FusionNet(cfg.network)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    elapsed_s = 0.0
    history: list[float] = []
    rng = np.random.default_rng(cfg.seed + 1)
    ckpt = _checkpoint_path(out_dir)
    if resume and ckpt.is_file():
        blob = torch.load(ckpt, map_location="cpu", weights_only=False)
        model.load_state_dict(blob["state_dict"])
        opt.load_state_dict(blob["optimizer"])
        step = int(blob["step"])
        elapsed_s = float(blob["elapsed_s"])
        history = list(blob["history"])
        rng.bit_generator.state = blob["rng"]
        torch.set_rng_state(blob["torch_rng"])
        if blob.get("hard") is not None:
            miner.hard = blob["hard"]
        log.info("resumed from %s at step %d", ckpt, step)

    def save() -> None:
        torch.save({"config": to_dict(cfg.network), "train_config": to_dict(cfg),
                    "state_dict": model.state_dict(), "optimizer": opt.state_dict(),
                    "elapsed_s": elapsed_s, "step": step, "history": history,
                    "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "hard": miner.hard, "meta": {"step": step}}, ckpt)

    model.train()
    per_tuple = 1 + cfg.num_pos + cfg.num_neg + 1
    start_step = step
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step")
    t_train = time.perf_counter()
    budget_s = 60.0 * cfg.max_minutes

    def progress_of() -> float:
        p = step / cfg.steps
        return max(p, elapsed_s / budget_s) if budget_s > 0 else p

    while progress_of() < 1.0 and (stop_after is None or step - start_step < stop_after):
        t_step = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * progress_of())))
        if cfg.hard_refresh_steps and step > 0 and step % cfg.hard_refresh_steps == 0:
            bank = _embed_bank(model, pts, img, bev)
            sim = bank @ bank.T
            miner.hard = np.argsort(-sim, axis=1)[:, : 10 * cfg.num_neg]
        tuples = [miner.sample(rng) for _ in range(cfg.batch_tuples)]
        idx = np.concatenate([[a, *p, *n, o] for a, p, n, o in tuples]).astype(np.int64)
        var = rng.integers(0, cfg.variants, len(idx))
        p_in = torch.from_numpy(pts[idx, var].astype(np.float32))
        m_in = torch.from_numpy(img[idx, var].astype(np.float32))
        out = model(p_in, m_in, torch.from_numpy(bev[idx, var]))
        loss = torch.zeros(())
        for name, weight in (("fused", 1.0), ("point", cfg.aux_weight), ("projection", cfg.aux_weight)):
            v = out[name].reshape(cfg.batch_tuples, per_tuple, -1)
            loss = loss + weight * lazy_quadruplet_loss(
                v[:, 0], v[:, 1 : 1 + cfg.num_pos], v[:, 1 + cfg.num_pos : -1], v[:, -1],
                cfg.margin_1, cfg.margin_2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        elapsed_s += time.perf_counter() - t_step
        history.append(float(loss.detach()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(history[-50:]):.3f}")
        if step % cfg.checkpoint_every == 0:
            save()
    if bar is not None:
        bar.close()
    save()
    model.eval()
    return {"step": step, "history": history, "prep_s": prep_s, "elapsed_s": elapsed_s,
            "train_s": time.perf_counter() - t_train, "model": model}


def export_weights(checkpoint: str | Path, weights: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Write the shipped weights-only file from a training checkpoint."""
    blob = torch.load(Path(checkpoint), map_location="cpu", weights_only=False)
    model = FusionNet(from_dict(NetworkConfig, blob["config"]))
    model.load_state_dict(blob["state_dict"])
    save_model(weights, model, {"step": int(blob["step"]), **(meta or {})})
