"""Relative transform T_odomA_odomB of an accepted overlap (paper Section V-C).

1. Rough rigid fit from the matched keyframe positions (Kabsch/Umeyama,
   yaw + translation for ground vehicles, full 3-D on request).  When the
   matched keyframes are (nearly) collinear — a straight road — the rotation
   about the road's axis is unobservable from positions, so the rotation comes
   from the keyframe orientations instead: same-direction matches have equal
   headings, reverse matches headings 180 deg apart.
2. Refinement by point-to-plane ICP of the two keyframes' sub-maps (numpy +
   scipy cKDTree, multi-scale correspondence distances), for a few matched
   pairs spread along the overlap.
3. Validation: each pair's fitness (fraction of source *structure* points —
   points whose normal is not vertical, so that a flat ground plane, which
   matches anywhere, does not count — within the final correspondence
   distance) and inlier RMSE; the pairs must agree with each other and stay
   near the rough fit. Otherwise the overlap is rejected with a reason.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T, make_T, rot_z, transform_points, yaw_of

__all__ = ["RegistrationConfig", "RegistrationResult", "rough_transform", "icp_point_to_plane",
           "refine_overlap", "verify_pairs_of"]

log = logging.getLogger(__name__)


@dataclass
class RegistrationConfig:
    """Relative transform of an overlap.

    planar: the rough fit estimates yaw + 3-D translation only (ground vehicles
        in gravity-aligned odometry frames); false: full 3-D rotation. ICP always
        refines all six degrees of freedom (slopes tilt keyframes differently).
    collinear_ratio: matched positions are treated as collinear when the
        second singular value of their spread is below this fraction of the
        first; the rotation then comes from the keyframe orientations.
    num_verify_pairs: matched keyframe pairs whose sub-maps are registered
        (spread along the overlap on a grid that nests as it grows:
        :func:`verify_pairs_of`); their geometry is requested.
    min_valid_pairs: registered pairs that must pass validation (capped at the
        number of pairs available).
    voxel_m: voxel size of the source sub-map's downsampling before ICP.
    max_source_points: at most this many source points (evenly strided).
    correspondence_schedule_m: ICP correspondence distances, coarse to fine.
    iterations_per_scale: ICP iterations per correspondence distance.
    normal_neighbors: neighbours of the target's PCA normals.
    structure_normal_z_max: points whose |normal z| is below this count as
        structure for the fitness (walls, poles, cars, not ground).
    min_fitness: minimum fraction of structure points within the final
        correspondence distance.
    max_rmse_m: maximum point-to-plane RMSE of the inliers at the final
        correspondence distance.
    max_pair_disagreement_m: the pairs' T_odomA_odomB must map the overlap's
        centre within this distance of each other ...
    pair_disagreement_per_m: ... plus this fraction of the distance between the
        pairs (odometry drift between distant pairs makes them disagree a little).
    max_correction_m: ICP may move the overlap centre at most this far from
        the rough fit.
    max_correction_rad: ... and rotate it at most this much.
    """

    planar: bool = True
    collinear_ratio: float = 0.05
    num_verify_pairs: int = 3
    min_valid_pairs: int = 2
    voxel_m: float = 1.0
    max_source_points: int = 6000
    correspondence_schedule_m: list[float] = field(default_factory=lambda: [3.0, 1.5, 0.6])
    iterations_per_scale: int = 10
    normal_neighbors: int = 10
    structure_normal_z_max: float = 0.7
    min_fitness: float = 0.3
    max_rmse_m: float = 0.3
    max_pair_disagreement_m: float = 1.5
    pair_disagreement_per_m: float = 0.02
    max_correction_m: float = 8.0
    max_correction_rad: float = 0.35

    def validate(self) -> None:
        if not self.correspondence_schedule_m or min(self.correspondence_schedule_m) <= 0:
            raise ConfigError("registration.correspondence_schedule_m must be positive distances")
        if self.num_verify_pairs < 1 or self.min_valid_pairs < 1:
            raise ConfigError("registration.num_verify_pairs and min_valid_pairs must be >= 1")


@dataclass
class RegistrationResult:
    """Outcome of refining one overlap.

    T_a_b: refined T_odomA_odomB (the rough fit when rejected);
    T_rough: the rough fit; fitness, rmse_m: of the best valid pair (or the
    best tried); pairs: per verified pair (idx_a, idx_b, fitness, rmse_m, ok);
    accepted; reason: "" or why it was rejected.
    """

    T_a_b: np.ndarray
    T_rough: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str
    pairs: list[tuple[int, int, float, float, bool]]


def _kabsch(P: np.ndarray, Q: np.ndarray, planar: bool) -> np.ndarray:
    """R minimizing sum ||P_c - R Q_c||^2 of centred point sets."""
    if planar:
        H = Q[:, :2].T @ P[:, :2]
        U, _, Vt = np.linalg.svd(H)
        R2 = Vt.T @ U.T
        if np.linalg.det(R2) < 0:
            Vt[-1] *= -1
            R2 = Vt.T @ U.T
        return rot_z(float(np.arctan2(R2[1, 0], R2[0, 0])))
    H = Q.T @ P
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def rough_transform(T_a: np.ndarray, T_b: np.ndarray, direction: str,
                    config: RegistrationConfig) -> tuple[np.ndarray, bool]:
    """Rough T_odomA_odomB from matched keyframe poses (K, 4, 4) in each odom frame.

    Returns (T, collinear): collinear is True when the orientations gave the rotation.
    """
    P = T_a[:, :3, 3]
    Q = T_b[:, :3, 3]
    Pc, Qc = P - P.mean(0), Q - Q.mean(0)
    spread = Qc[:, :2] if config.planar else Qc
    s = np.linalg.svd(spread, compute_uv=False) if len(Q) >= 2 else np.zeros(2)
    collinear = len(Q) < 3 or s[0] <= 1e-9 or s[1] < config.collinear_ratio * s[0]
    if collinear:
        flip = rot_z(np.pi) if direction == "reverse" else np.eye(3)
        Rm = T_a[:, :3, :3] @ flip @ np.swapaxes(T_b[:, :3, :3], 1, 2)
        if config.planar:
            yaws = np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0])
            R = rot_z(float(np.arctan2(np.sin(yaws).mean(), np.cos(yaws).mean())))
        else:
            U, _, Vt = np.linalg.svd(Rm.sum(0))
            R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    else:
        R = _kabsch(Pc, Qc, config.planar)
    t = P.mean(0) - R @ Q.mean(0)
    return make_T(R, t), bool(collinear)


def _voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _normals(points: np.ndarray, tree, k: int) -> np.ndarray:
    k = min(k, len(points))
    _, nn = tree.query(points, k=k)
    nb = points[nn]  # (M, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]


def _se3_exp(x: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return make_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])


def icp_point_to_plane(source: np.ndarray, target: np.ndarray, T_init: np.ndarray,
                       config: RegistrationConfig) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP: T_target_source, structure fitness, inlier point-to-plane RMSE [m]."""
    from scipy.spatial import cKDTree

    src = _voxel_downsample(np.asarray(source, np.float64), config.voxel_m)
    if len(src) > config.max_source_points:
        src = src[:: int(np.ceil(len(src) / config.max_source_points))]
    tgt = np.asarray(target, np.float64)
    if len(src) < 10 or len(tgt) < 10:
        return T_init.copy(), 0.0, float("inf")
    tree = cKDTree(tgt)
    normals = _normals(tgt, tree, config.normal_neighbors)
    T = T_init.copy()
    for dmax in config.correspondence_schedule_m:
        for _ in range(config.iterations_per_scale):
            s = transform_points(T, src)
            d, nn = tree.query(s, k=1, distance_upper_bound=dmax)
            ok = np.isfinite(d)
            if ok.sum() < 6:
                break
            p, q, n = s[ok], tgt[nn[ok]], normals[nn[ok]]
            r = np.einsum("ij,ij->i", p - q, n)
            J = np.hstack([np.cross(p, n), n])
            w = 1.0 / (1.0 + (r / (0.5 * dmax)) ** 2)  # Cauchy weights
            H = J.T @ (J * w[:, None]) + 1e-6 * np.eye(6)
            x = -np.linalg.solve(H, J.T @ (w * r))
            T = _se3_exp(x) @ T
            if np.linalg.norm(x) < 1e-4:
                break
    s = transform_points(T, src)
    dfin = config.correspondence_schedule_m[-1]
    d, nn = tree.query(s, k=1, distance_upper_bound=dfin)
    ok = np.isfinite(d)
    # point-to-plane residuals: two samplings of one surface are ~voxel/2 apart point to
    # point, but on the same plane
    r_plane = np.abs(np.einsum("ij,ij->i", s[ok] - tgt[nn[ok]], normals[nn[ok]]))
    src_tree = cKDTree(src)
    src_n = _normals(src, src_tree, config.normal_neighbors) @ T[:3, :3].T
    structure = np.abs(src_n[:, 2]) < config.structure_normal_z_max
    if structure.sum() < 20:
        structure = np.ones(len(src), dtype=bool)
    fitness = float(ok[structure].mean())
    rmse = float(np.sqrt(np.mean(r_plane ** 2))) if ok.any() else float("inf")
    return T, fitness, rmse


def verify_pairs_of(idx_a: np.ndarray, idx_b: np.ndarray, count: int) -> list[tuple[int, int]]:
    """``count`` matched pairs spread along the overlap, on a grid that nests as it grows.

    A function of the overlap only (so the settled result does not depend on when updates
    ran). The pairs are picked evenly among the matches whose keyframe index in A is a
    multiple of a power of two ``s``, the largest that leaves ``2 count - 1`` of them or
    more: the pairs then span at least two thirds of the overlap (with ``count``
    candidates they could sit half of it apart).
    As a live overlap grows, ``s`` doubles and the coarser grid is a subset of the finer
    one, so a re-verification mostly reuses the sub-maps (and the cached pair ICPs) of the
    last one; spreading ``count`` over all the matches instead (first, middle, last) picks
    new keyframes at every growth step, and their sub-maps cost the robots' link (an
    overlap re-verified at every 25 % of growth from 3 to 400 matches: 29 pairs in all
    against 45). The merged ATE moves by a few percent either way with the pairs picked
    (demo seeds 1 / 7, BEV spectrum: 0.799 / 0.733 m before, 0.774 / 0.753 m with this).
    """
    a, b = np.asarray(idx_a, dtype=np.int64), np.asarray(idx_b, dtype=np.int64)
    if len(a) == 0 or count < 1:
        return []
    keep = np.sort(np.unique(a, return_index=True)[1])  # one pair per keyframe of A: its first match
    a, b = a[keep], b[keep]
    step = 1
    while np.count_nonzero(a % (2 * step) == 0) >= 2 * count - 1:
        step *= 2
    on_grid = np.flatnonzero(a % step == 0) if len(a) >= count else np.arange(len(a))
    slots = np.unique(np.round(np.linspace(0, len(on_grid) - 1, min(count, len(on_grid)))).astype(int))
    return [(int(a[k]), int(b[k])) for k in on_grid[slots]]


PairRegistrar = Callable[[int, int, np.ndarray, bool], tuple[np.ndarray, float, float]]


def refine_overlap(T_rough: np.ndarray, pairs: list[tuple[int, int]], poses_a: np.ndarray,
                   poses_b: np.ndarray, register_pair: PairRegistrar, centre_b: np.ndarray,
                   config: RegistrationConfig) -> RegistrationResult:
    """Validate and refine ``T_rough`` by registering the sub-maps of ``pairs`` (idx_a, idx_b).

    poses_a/b: (n, 4, 4) T_odom_keyframe of each segment; register_pair(idx_a, idx_b,
    T_init_kfA_kfB, reseeded) -> (T_kfA_kfB, fitness, rmse_m), e.g. :func:`icp_point_to_plane`
    on the two sub-maps (possibly cached; ``reseeded`` marks a second try from a better
    start); centre_b: overlap centre in odomB.

    The descriptors' rough fit can be metres off along the road, too far for ICP's first
    correspondence radius; once one pair registered, the pairs that failed get a second
    try from its transform. Each must still pass on its own, and all must agree.
    """
    implied: list[tuple[float, float, np.ndarray]] = []
    valid_b: list[np.ndarray] = []

    def attempt(ia: int, ib: int, T_guess: np.ndarray, reseeded: bool) -> tuple[int, int, float, float, bool]:
        Ta, Tb = poses_a[ia], poses_b[ib]
        T, fit, rmse = register_pair(ia, ib, inv_T(Ta) @ T_guess @ Tb, reseeded)
        ok = fit >= config.min_fitness and rmse <= config.max_rmse_m
        if ok:
            implied.append((fit, rmse, Ta @ T @ inv_T(Tb)))
            valid_b.append(Tb[:3, 3])
        return ia, ib, fit, rmse, bool(ok)

    results = [attempt(ia, ib, T_rough, False) for ia, ib in pairs]
    if implied and len(implied) < len(results):
        T_seed = max(implied, key=lambda x: x[0])[2]
        results = [r if r[4] else attempt(r[0], r[1], T_seed, True) for r in results]
    need = min(config.min_valid_pairs, len(pairs))
    best = max(results, key=lambda r: r[2]) if results else (0, 0, 0.0, float("inf"), False)
    if len(implied) < max(1, need):
        return RegistrationResult(T_rough, T_rough, best[2], best[3], False,
                                  f"{len(implied)}/{len(pairs)} sub-map pairs passed validation", results)
    c_rough = transform_points(T_rough, centre_b[None])[0]
    centres = np.array([transform_points(Tk, centre_b[None])[0] for _, _, Tk in implied])
    spread = float(np.max(np.linalg.norm(centres - centres.mean(0), axis=1)))
    vb = np.array(valid_b)
    span = float(np.max(np.linalg.norm(vb[:, None] - vb[None], axis=-1)))
    if spread > config.max_pair_disagreement_m + config.pair_disagreement_per_m * span:
        return RegistrationResult(T_rough, T_rough, best[2], best[3], False,
                                  f"sub-map pairs disagree by {spread:.2f} m", results)
    fit_best, rmse_best, T_best = max(implied, key=lambda x: x[0])
    moved = float(np.linalg.norm(transform_points(T_best, centre_b[None])[0] - c_rough))
    dyaw = abs(float(np.angle(np.exp(1j * (yaw_of(T_best) - yaw_of(T_rough))))))
    if moved > config.max_correction_m or dyaw > config.max_correction_rad:
        return RegistrationResult(T_rough, T_rough, best[2], best[3], False,
                                  f"ICP moved the overlap {moved:.1f} m / {dyaw:.2f} rad from the rough fit",
                                  results)
    return RegistrationResult(T_best, T_rough, fit_best, rmse_best, True, "", results)
