"""Tests of automerge_core.descriptor: registry contract, Scan Context, network, fused weights."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.descriptor import (
    DescriptorWeightsError,
    available_descriptors,
    get_descriptor,
)
from automerge_core.descriptor.scancontext import ScanContext, distance, distances
from automerge_core.errors import ConfigError
from automerge_core.geometry import rot_z
from automerge_core.testing.descriptor_synth import rotate, town


def test_registry_names_and_errors() -> None:
    names = available_descriptors()
    assert names[0] == "fused"
    assert set(names) == {"fused", "point", "projection", "scancontext", "bev_spectrum"}
    with pytest.raises(ConfigError):
        get_descriptor("nope")


@pytest.mark.parametrize("name", ["fused", "point", "projection"])
def test_missing_weights_raise(tmp_path, name: str) -> None:
    with pytest.raises(DescriptorWeightsError):
        get_descriptor(name, weights=tmp_path / "absent.pt")


def test_scancontext_contract_and_empty_cloud() -> None:
    sc = get_descriptor("scancontext")
    assert sc.name == "scancontext"
    v = sc.compute(town(0))
    assert v.dtype == np.float32 and v.shape == (sc.dim,)
    assert abs(float(np.linalg.norm(v)) - 1.0) < 1e-5
    e = sc.compute(np.zeros((0, 3)))
    assert e.shape == (sc.dim,) and abs(float(np.linalg.norm(e)) - 1.0) < 1e-5


@pytest.mark.parametrize("sectors", [0, 7, 30, 53])
def test_scancontext_yaw_search_recovers_rotation(sectors: int) -> None:
    sc = ScanContext()
    pts = town(1)
    yaw = np.deg2rad(6.0 * sectors + 1.0)  # 1 deg off the grid
    a = sc.matrix(pts)
    b = sc.matrix(rotate(pts, yaw))
    d, shift = distance(b, a)
    assert shift == sectors
    assert d < 0.25
    # a different place is much farther, and the vector of compute is yaw invariant
    d_other, _ = distance(sc.matrix(town(2)), a)
    assert d_other > 2 * d
    assert float(sc.compute(pts) @ sc.compute(rotate(pts, yaw))) > 0.98


def test_bev_spectrum_ignores_offsets_and_reverse_but_tells_places_apart() -> None:
    bev = get_descriptor("bev_spectrum")
    assert bev.name == "bev_spectrum"
    pts = town(4)
    v = bev.compute(pts)
    assert v.dtype == np.float32 and v.shape == (bev.dim,)
    assert abs(float(np.linalg.norm(v)) - 1.0) < 1e-5
    e = bev.compute(np.zeros((0, 3)))
    assert e.shape == (bev.dim,) and abs(float(np.linalg.norm(e)) - 1.0) < 1e-5
    # a reverse traversal (180 deg) conjugates the spectrum: same magnitudes, exactly
    # (for a cloud inside the view, whose cells the flip maps onto cells)
    inner = pts[np.abs(pts[:, :2]).max(axis=1) < 39.0]
    flipped = rotate(inner, np.pi)
    assert float(bev.compute(inner) @ bev.compute(flipped)) > 0.99999
    # the other lane, or a few metres along the road: nearly the same vector
    lateral = [float(v @ bev.compute(pts + np.array([dx, dy, 0.0]))) for dx, dy in [(0, 4), (3, -2), (0, -4)]]
    others = [float(v @ bev.compute(town(s))) for s in range(5, 10)]
    assert min(lateral) > max(others)
    # relative to the distance to other places, the 4 m offset moves Scan Context far more
    sc = get_descriptor("scancontext")
    sc_lateral = float(sc.compute(pts) @ sc.compute(pts + np.array([0.0, 4.0, 0.0])))
    sc_others = max(float(sc.compute(pts) @ sc.compute(town(s))) for s in range(5, 10))
    assert (1 - lateral[0]) / (1 - max(others)) < 0.5 * (1 - sc_lateral) / (1 - sc_others)


def test_scancontext_batch_distances_match_pairwise() -> None:
    sc = ScanContext()
    q = sc.matrix(town(3))
    refs = np.stack([sc.matrix(rotate(town(s), 0.3 * s)) for s in range(3, 7)])
    d, s = distances(q, refs)
    for i in range(len(refs)):
        di, si = distance(q, refs[i])
        assert d[i] == pytest.approx(di) and s[i] == si
    assert int(np.argmin(d)) == 0


# ----------------------------------------------------------------------------- network

torch = pytest.importorskip("torch")

from automerge_core.descriptor.network import (  # noqa: E402
    AttentionFusion,
    FusionNet,
    NetVLAD,
    NetworkConfig,
    NetworkDescriptor,
    edge_yaw,
    preprocess_bev,
    preprocess_points,
    save_model,
)
from automerge_core.descriptor.training import lazy_quadruplet_loss  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small tensors: one thread is faster and the machine is shared."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory) -> object:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "random.pt"
    save_model(path, FusionNet(NetworkConfig()), {"note": "random, for contract tests"})
    return path


@pytest.mark.parametrize("name", ["fused", "point", "projection"])
def test_network_contract(random_weights, name: str) -> None:
    d = get_descriptor(name, weights=random_weights)
    assert d.name == name
    assert d.dim == (256 if name == "fused" else 128)
    for cloud in (town(4), np.zeros((0, 3)), np.ones((5, 3))):
        v = d.compute(cloud)
        assert v.dtype == np.float32 and v.shape == (d.dim,)
        assert abs(float(np.linalg.norm(v)) - 1.0) < 1e-5
    np.testing.assert_array_equal(d.compute(town(4)), d.compute(town(4)))  # deterministic


def test_projection_branch_yaw_invariant_on_column_multiples(random_weights) -> None:
    d = NetworkDescriptor.from_checkpoint(random_weights, branch="projection")
    pts = town(5)
    ref = d.compute(pts)
    step = 2 * np.pi / d.cfg.proj_cols
    for k in (1, 17, 60, 119):
        np.testing.assert_allclose(d.compute(rotate(pts, k * step)), ref, atol=2e-5)
    # an arbitrary rotation changes it a little, another place a lot
    assert float(d.compute(rotate(pts, 0.5 * step)) @ ref) > float(d.compute(town(6)) @ ref)


def test_point_branch_and_fused_yaw_invariant(random_weights) -> None:
    """Exact for a reverse traversal; for any other yaw up to the BEV image's cells (the
    point input itself is exact), closer than another place."""
    fused = NetworkDescriptor.from_checkpoint(random_weights, branch="fused")
    point = NetworkDescriptor(fused.model, "point")
    pts = town(7)
    np.testing.assert_allclose(fused.compute(rotate(pts, np.pi)), fused.compute(pts), atol=1e-4)
    np.testing.assert_allclose(point.compute(rotate(pts, np.pi)), point.compute(pts), atol=1e-4)
    other = float(point.compute(town(6)) @ point.compute(pts))
    for yaw in (1.234, -2.0, 0.3):
        assert float(point.compute(rotate(pts, yaw)) @ point.compute(pts)) > max(other, 0.998)
    projection = NetworkDescriptor(fused.model, "projection")
    for k in (1, 17, 60):  # the projection is exact on column multiples
        yaw = k * 2 * np.pi / fused.cfg.proj_cols
        np.testing.assert_allclose(projection.compute(rotate(pts, yaw)), projection.compute(pts), atol=2e-5)


def test_bev_spectrum_ignores_where_the_keyframe_stands_and_its_yaw() -> None:
    """The BEV spectrum magnitudes: exact under a 180-degree turn, nearly so under any
    yaw and a few metres of offset (the other lane), and further from other places."""
    cfg = NetworkConfig()
    pts = town(7)
    ref = preprocess_bev(pts, cfg)
    assert ref.shape == cfg.bev_shape == (cfg.bev_radii, cfg.bev_harmonics + 1)
    assert abs(float(np.linalg.norm(ref)) - 1.0) < 1e-5
    np.testing.assert_allclose(preprocess_bev(rotate(pts, np.pi), cfg), ref, atol=1e-6)
    moved = [rotate(pts, yaw) for yaw in (1.234, -2.0, 0.3)]
    moved += [pts + np.array([dx, dy, 0.0]) for dx, dy in ((3.0, 0.0), (0.0, -4.0), (2.5, 2.5))]
    same = min(float(np.sum(preprocess_bev(m, cfg) * ref)) for m in moved)
    others = max(float(np.sum(preprocess_bev(town(k), cfg) * ref)) for k in (6, 8, 9))
    assert same > 0.995 and same > others
    assert not preprocess_bev(np.zeros((0, 3)), cfg).any()
    assert NetworkConfig(bev_harmonics=0).bev_shape == (0, 0)


def test_point_preprocessing_box_ground_and_count() -> None:
    cfg = NetworkConfig()
    pts = np.concatenate([town(8), [[100.0, 0.0, 5.0]]])
    x = preprocess_points(pts, cfg)
    assert x.shape == (cfg.num_points, 3) and x.dtype == np.float32
    assert np.abs(x[:, :2]).max() <= 1.0  # the box is cut in the canonical frame
    assert not np.any(np.all(np.isclose(x, [2.5, 0.0, x[0, 2]]), axis=1))
    assert x[:, 2].min() > 0.0  # ground removed
    n = cfg.num_points // 4
    for k in range(1, 4):  # copies turned by k * 90 deg
        turned = x[:n, :2] @ rot_z(k * np.pi / 2)[:2, :2].T
        np.testing.assert_allclose(x[k * n : (k + 1) * n, :2], turned, atol=1e-6)


def test_edge_yaw_turns_with_the_cloud_and_holds_under_another_crop() -> None:
    """A street grid: the orientation (mod 90 deg) turns with the points, exactly; a crop
    3.6 m off (the other lane) moves it by a few degrees at most."""
    rng = np.random.default_rng(0)
    walls = []
    for k in range(-4, 5):  # long streets along x, short cross streets along y
        walls.append(np.column_stack([rng.uniform(-60, 60, 600), np.full(600, 12.0 * k)]))
        walls.append(np.column_stack([np.full(100, 30.0 * k), rng.uniform(-50, 50, 100)]))
    xy = np.concatenate(walls)
    xy += rng.normal(0, 0.05, xy.shape)

    def wrap(deg: float, period: float) -> float:
        return abs((deg + period / 2) % period - period / 2)

    ref = np.rad2deg(edge_yaw(xy[np.hypot(*xy.T) < 40]))
    for yaw_deg in (20.0, 65.0, -37.0):
        turned = xy @ rot_z(np.deg2rad(yaw_deg))[:2, :2].T
        est = np.rad2deg(edge_yaw(turned[np.hypot(*turned.T) < 40]))
        assert wrap(est - ref - yaw_deg, 90.0) < 1e-3
        shifted = turned[np.hypot(*(turned + (3, -2)).T) < 40] + (3, -2)
        assert wrap(np.rad2deg(edge_yaw(shifted)) - ref - yaw_deg, 90.0) < 5.0


def test_netvlad_permutation_invariant_and_normalized() -> None:
    torch.manual_seed(0)
    vlad = NetVLAD(8, 4)
    x = torch.randn(2, 50, 8)
    y = vlad(x)
    assert y.shape == (2, 32)
    torch.testing.assert_close(y, vlad(x[:, torch.randperm(50)]))
    torch.testing.assert_close(y.norm(dim=1), torch.ones(2))


def test_attention_fusion_shapes_and_learnable_gamma() -> None:
    torch.manual_seed(0)
    fusion = AttentionFusion(branch_dim=32, channels=8)
    vp, vr = torch.randn(3, 32), torch.randn(3, 32)
    out = fusion(vp, vr)
    assert out.shape == (3, 64)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
    gammas = [fusion.sa_point.gamma, fusion.sa_proj.gamma]
    assert all(g.requires_grad and float(g.detach()) == 0.0 for g in gammas)
    opt = torch.optim.SGD(fusion.parameters(), lr=0.1)
    target = torch.nn.functional.normalize(torch.randn(3, 64), dim=1)
    ((out - target) ** 2).sum().backward()
    assert all(g.grad is not None and float(g.grad.abs()) > 0 for g in gammas)
    opt.step()
    assert all(float(g.detach()) != 0.0 for g in gammas)


def test_lazy_quadruplet_loss_zero_and_positive() -> None:
    eye = torch.eye(8)
    q = eye[0:1]
    pos = eye[0:1].repeat(1, 2, 1).reshape(1, 2, 8)
    neg = eye[1:5].reshape(1, 4, 8)
    other = eye[6:7]
    # positives equal the query, negatives orthogonal (d = 2 > margins): no loss
    assert float(lazy_quadruplet_loss(q, pos, neg, other)) == 0.0
    # one negative equal to the query: the first term is margin_1 + 0 - 0
    neg_bad = torch.cat([eye[0:1], eye[2:5]]).reshape(1, 4, 8)
    assert float(lazy_quadruplet_loss(q, pos, neg_bad, other)) == pytest.approx(0.5)
    # the other negative equal to a negative: the second term is margin_2
    assert float(lazy_quadruplet_loss(q, pos, neg, eye[1:2])) == pytest.approx(0.2)
    # the closest positive counts (lazy): one far positive changes nothing
    pos_mixed = torch.stack([eye[0], -eye[0]])[None]
    assert float(lazy_quadruplet_loss(q, pos_mixed, neg, other)) == 0.0


# ----------------------------------------------------------------------------- shipped weights


def test_shipped_fused_model_recognizes_held_out_places() -> None:
    """The shipped weights on a tiny simulated city never used in training (other seed, HDL-64)."""
    from automerge_core.descriptor import default_weights_path
    from automerge_core.descriptor.dataset import TrainingSubmapConfig, simulate_submaps
    from automerge_core.descriptor.evaluation import EvalConfig, evaluate_submaps, make_embedders

    assert default_weights_path().is_file(), "the fused weights must ship with the package"
    d = get_descriptor("fused")
    assert d.name == "fused" and d.dim == 256
    data = simulate_submaps("tiny", 5, "hdl64", TrainingSubmapConfig(scan_stride=8), progress=False)
    cfg = EvalConfig(yaws_deg=(0.0, 180.0), translations_m=(2.0,), max_queries=60)
    res = evaluate_submaps(data, make_embedders(["fused", "scancontext"]), cfg, progress=False)
    fused, sc = res["descriptors"]["fused"], res["descriptors"]["scancontext"]
    # chance: about (positives per query) / (keyframes of the other segments) ~ 5 %;
    # the shipped model reaches 0.97 / 0.94 here (a sensor it was not trained on),
    # Scan Context 0.68 / 0.71
    assert res["dataset"]["queries_with_positive"] >= 20
    for yaw in ("0.0", "180.0"):
        assert fused["recall_at_1_by_yaw"][yaw] >= 0.8
        assert fused["recall_at_1_by_yaw"][yaw] >= sc["recall_at_1_by_yaw"][yaw]


def test_drift_sets_blur_the_ground_as_odometry_does_and_keep_the_keyframe_poses() -> None:
    """PRESET:SEED:LIDAR:drift: the sweeps are cast from the true poses but accumulated with
    odometry-like errors, so the ground near a keyframe thickens; keyframes stay exact."""
    from automerge_core.descriptor.dataset import ODOMETRY_DRIFT, TrainingSubmapConfig, simulate_submaps

    def ground_band_std(cloud: np.ndarray) -> float:
        near = cloud[np.hypot(cloud[:, 0], cloud[:, 1]) < 15.0]
        low = near[near[:, 2] < np.percentile(near[:, 2], 5) + 1.0]
        return float(low[:, 2].std())

    kw = dict(segments=["seg_00"], progress=False)
    exact = simulate_submaps("tiny", 5, "vlp16", TrainingSubmapConfig(scan_stride=8), **kw)
    drift = simulate_submaps("tiny", 5, "vlp16", TrainingSubmapConfig(scan_stride=8, **ODOMETRY_DRIFT), **kw)
    np.testing.assert_array_equal(drift.T_world_keyframe, exact.T_world_keyframe)
    every = range(0, len(exact), 4)
    s_exact = np.median([ground_band_std(exact.cloud(i)) for i in every])
    s_drift = np.median([ground_band_std(drift.cloud(i)) for i in every])
    assert s_drift > 1.5 * s_exact, (s_exact, s_drift)


def test_network_model_id_names_the_weights(random_weights, tmp_path) -> None:
    """Messages carry name@digest: two trainings of "fused" are never compared."""
    a = get_descriptor("fused", weights=random_weights)
    assert a.model_id.startswith("fused@")
    assert a.model_id == get_descriptor("fused", weights=random_weights).model_id
    assert get_descriptor("point", weights=random_weights).model_id.startswith("point@")
    torch.manual_seed(1)
    other = tmp_path / "other.pt"
    save_model(other, FusionNet(NetworkConfig()))
    assert get_descriptor("fused", weights=other).model_id != a.model_id
    assert get_descriptor("scancontext").model_id == "scancontext"
