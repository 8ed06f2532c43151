"""Training of the fused descriptor: the loss decreases, resume continues exactly, export loads."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from automerge_core.testing.descriptor_synth import synthetic_set  # noqa: E402

from automerge_core.descriptor import get_descriptor  # noqa: E402
from automerge_core.descriptor.network import FusionNet, NetworkConfig  # noqa: E402
from automerge_core.descriptor.training import (  # noqa: E402
    TrainConfig,
    TupleMiner,
    export_weights,
    lazy_quadruplet_loss,
    precompute_inputs,
    train,
)

SMALL = NetworkConfig(num_points=512, point_mlp=(16, 32), point_clusters=8, proj_rows=16, proj_cols=60,
                      proj_channels=(8, 16, 32), proj_clusters=8, branch_dim=32, attention_channels=8,
                      bev_radii=8, bev_harmonics=4)


def small_config(**kw) -> TrainConfig:
    # no field-of-view augmentation: on these small synthetic towns it is most of what
    # 30 steps would have to learn (it has its own test)
    base = dict(steps=30, batch_tuples=3, num_neg=4, variants=2, lr=3e-3, hard_refresh_steps=0,
                checkpoint_every=5, threads=1, network=SMALL, augment_upper_fov_prob=0.0)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def data():
    return synthetic_set(0, size_m=260.0)


def _fixed_loss(model: FusionNet, data, cfg: TrainConfig) -> float:
    """Fused-output loss of 24 fixed tuples on fixed inputs."""
    rng = np.random.default_rng(123)
    miner = TupleMiner(data.positions, np.zeros(len(data), dtype=int), cfg, data.segment)
    pts, img, bev = precompute_inputs(data, cfg.network, 1, 0.0, np.random.default_rng(5), progress=False)
    tuples = [miner.sample(rng) for _ in range(24)]
    idx = np.concatenate([[a, *p, *n, o] for a, p, n, o in tuples])
    model.eval()
    with torch.inference_mode():
        out = model(torch.from_numpy(pts[idx, 0].astype(np.float32)),
                    torch.from_numpy(img[idx, 0].astype(np.float32)), torch.from_numpy(bev[idx, 0]))["fused"]
    v = out.reshape(24, 2 + cfg.num_pos + cfg.num_neg, -1)
    return float(lazy_quadruplet_loss(v[:, 0], v[:, 1 : 1 + cfg.num_pos], v[:, 1 + cfg.num_pos : -1], v[:, -1]))


def test_training_decreases_loss_and_exports(data, tmp_path) -> None:
    # 60 steps: the BEV features' batch norm needs a few dozen steps before the point
    # branch gains from them (after 30: 0.64 of a loss of 0.69)
    cfg = small_config(steps=60)
    torch.manual_seed(cfg.seed)
    before = _fixed_loss(FusionNet(cfg.network), data, cfg)
    result = train([data], cfg, tmp_path / "run", resume=False, progress=False)
    after = _fixed_loss(result["model"], data, cfg)
    assert result["step"] == cfg.steps and len(result["history"]) == cfg.steps
    assert after < 0.8 * before
    export_weights(tmp_path / "run" / "checkpoint.pt", tmp_path / "w.pt", {"test": True})
    d = get_descriptor("fused", weights=tmp_path / "w.pt")
    assert d.dim == 2 * SMALL.branch_dim
    assert abs(float(np.linalg.norm(d.compute(data.cloud(3)))) - 1.0) < 1e-5


def test_resume_continues_from_checkpoint(data, tmp_path) -> None:
    cfg = small_config(steps=10, hard_refresh_steps=4)
    full = train([data], cfg, tmp_path / "full", resume=False, progress=False)
    part = train([data], cfg, tmp_path / "part", resume=False, progress=False, stop_after=5)
    assert part["step"] == 5
    rest = train([data], cfg, tmp_path / "part", resume=True, progress=False)
    assert rest["step"] == 10 and len(rest["history"]) == 10
    np.testing.assert_allclose(rest["history"], full["history"], rtol=1e-4, atol=1e-5)
    # resuming a finished run does nothing
    again = train([data], cfg, tmp_path / "part", resume=True, progress=False)
    assert again["step"] == 10 and again["history"] == rest["history"]


def test_miner_draws_a_positive_from_another_segment_where_there_is_one(data) -> None:
    cfg = small_config(num_pos=2)
    miner = TupleMiner(data.positions, np.zeros(len(data), dtype=int), cfg, data.segment)
    assert len(miner.cross_anchors) > 0  # the east and west passes overlap
    rng = np.random.default_rng(0)
    cross_drawn = 0
    for _ in range(200):
        a, pos, neg, other = miner.sample(rng)
        d = np.linalg.norm(data.positions[pos] - data.positions[a], axis=1)
        assert (d <= cfg.pos_radius_m).all() and a not in pos
        assert (np.linalg.norm(data.positions[neg] - data.positions[a], axis=1) > cfg.neg_radius_m).all()
        if len(miner.cross[a]):
            assert data.segment[pos[0]] != data.segment[a]
            cross_drawn += 1
    assert cross_drawn >= 80  # half the anchors are drawn among those with such positives


def test_upper_fov_augmentation_removes_what_a_narrow_sensor_misses(data) -> None:
    """With the augmentation on every crop, nothing lies above the drawn elevation."""
    cfg = SMALL
    _, full, _ = precompute_inputs(data, cfg, 1, 0.0, np.random.default_rng(5), progress=False)
    _, cut, _ = precompute_inputs(data, cfg, 1, 0.0, np.random.default_rng(5), progress=False,
                               upper_fov_prob=1.0, upper_fov_deg=(2.0, 2.0))
    span = cfg.proj_elevation_max_deg - cfg.proj_elevation_min_deg
    first_row_above = int(np.ceil((2.0 - cfg.proj_elevation_min_deg) / span * cfg.proj_rows))
    occupied = full[:, 0, 2].astype(bool), cut[:, 0, 2].astype(bool)
    assert occupied[0][:, first_row_above:].any()  # the synthetic towns rise above 2 deg
    assert not occupied[1][:, first_row_above:].any()
    assert occupied[1][:, : first_row_above - 1].sum() > 0.5 * occupied[0][:, : first_row_above - 1].sum()
