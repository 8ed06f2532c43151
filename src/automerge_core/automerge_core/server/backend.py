"""GTSAM pose graph of one cluster of segments (paper Section VI-C).

Variables: the keyframe poses of every segment of the cluster (every
``keyframes_per_variable``-th, below), in the map frame (= the odometry frame of
the cluster's anchor segment, its smallest segment id).  Factors: Pose3
between-factors of consecutive variables of each segment (odometry), the
accepted inter-segment closures with a robust noise model (Cauchy or Huber),
and one prior fixing the anchor's first keyframe at its odometry pose.

Pose variables every ``keyframes_per_variable`` keyframes: a segment's variables are
its keyframes 0, k, 2k, ... (its newest keyframes hang on the last one). The odometry
between two variables is one factor whose covariance is the k steps' composed (to first
order the marginal of the full chain); a closure at a keyframe between them attaches to
the variable before it through the odometry, its noise carried into that variable's frame
(the adjoint, so that the error whitened is the keyframe's). The keyframes between two
variables take their two map corrections (T_map_keyframe T_odom_keyframe^-1),
interpolated. At city scale the Bayes tree held 6 kB per pose and an iSAM2 step of a
10,000-pose cluster took seconds: both scale with the variables, and the odometry over
k * 5 m is far more certain than any closure.

Incremental: a cluster's iSAM2 is kept between calls; when only keyframes and
closures were added (same segments), only the new factors are given to
iSAM2, and with ``live_update`` closures that left are
removed from it by their factor indices (and its extra iterations stop once they
relinearize nothing), and segments that joined the cluster are added to it (their
variables warm-started where the spanning tree places them, their odometry and closures
new factors): at city scale a segment joins a 10,000-keyframe cluster every few updates,
and a rebuild of it took seconds. When a segment leaves (a merge undone) or the frozen
segments change, and outside live updates when a segment joins or the cluster took live
steps (_rebuild_reason), the cluster is rebuilt: a fresh iSAM2 from a warm start (each
segment placed by the cluster's spanning tree of overlaps), iterated
``rebuild_iterations`` times (Gauss-Newton steps with relinearization, QR factorization).

Fixed segments (map as a prior): segments whose poses the caller has frozen
are constants, not variables. A closure to one of them becomes a robust prior
on the other keyframe, a closure between two of them is only evaluated, and
they fix the gauge instead of the anchor prior. A street's hundredth pass is
then optimized against the earlier ones instead of jointly with all of them:
the elimination's separators, and the memory of the Bayes tree, no longer
grow with the square of the passes.

Rigid groups: segments frozen in another map frame (that of a cluster which has
since merged into this one, or of a former anchor) keep their shape; one Pose3
per group, T_map_group, places them all. A closure from a group's keyframe to a
free one is a between-factor on (T_map_group, free keyframe); one between a group
and a fixed segment or another group constrains T_map_group alone, its noise
carried into the group's tangent space by the adjoint so that the error is the
same one a free keyframe would have. Two large clusters merging thus add one
variable each, not every frozen keyframe back into the elimination.
"""

from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from automerge_core.server.clustering import connected_components
from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T, make_T

if TYPE_CHECKING:
    import gtsam

__all__ = ["BackendConfig", "ClosureFactor", "ClusterSolution", "PoseGraphBackend",
           "chain_covariance", "closure_residual_m", "closure_residuals_m", "fit_T_map_odom",
           "interpolate_between_variables"]

log = logging.getLogger(__name__)


@dataclass
class BackendConfig:
    """Pose graph optimization.

    odom_sigma_m, odom_sigma_rad: std-dev of a between-factor of consecutive
        keyframes (translation per axis [m], rotation per axis [rad]).
    closure_sigma_m, closure_sigma_rad: std-dev of an inter-segment closure (translation
        per horizontal axis of keyframe A's frame [m], rotation per axis [rad]).
    closure_sigma_z_m: std-dev of a closure's height (z of keyframe A's frame) [m]; closure
        residuals (:func:`closure_residuals_m`, what the consistency rounds judge) weigh the
        height by closure_sigma_m / closure_sigma_z_m. Every closure of an overlap is implied
        by its one registered T_odomA_odomB, so away from the registered sub-map pairs it
        carries both segments' odometry drift, which is largest in height on the simulated
        city (6.4 m over 1.6 km against 2.8 m lateral). There the closures of long overlaps
        bend the maps by metres in height, and the rounds reject true overlaps elsewhere as
        contradicted: at 5 m the city's recall went from 0.921 to 0.937 and its largest
        cluster's ATE from 7.8 to 5.6 m (3.8 to 2.5 m on a second drift draw), but the
        small cities' ATE rose by 1-6 % (their short overlaps hold height well) and one more
        cluster split (docs/results.md, 2026-12-25). Hence the default: as the other axes.
    robust_kernel: "cauchy" or "huber" (on closures).
    robust_k: the kernel's parameter (in whitened units).
    prior_sigma: std-dev of the anchor prior (translation m / rotation rad).
    rebuild_iterations: iSAM2 iterations (relinearize + solve) when a cluster is
        rebuilt from its warm start.
    relinearize_threshold: iSAM2 relinearization threshold.
    isam_extra_updates: extra iSAM2 iterations after each incremental update
        (a closed loop needs a few relinearizations to converge).
    live_extra_updates: the same after a live update's step, at most (they stop at the
        first that relinearizes nothing). At city scale the five were half of a live
        update's consistency rounds, but with one (the rest left to the next updates'
        steps) segments that had just joined stayed metres off, their closures were judged
        contradicted, a segment left and rejoined its cluster update after update, and in
        a live demo two robots got no shared-frame pose while they drove
        (docs/results.md); hence five.
    keyframes_per_variable: a pose variable every this many keyframes of a segment
        (1: every keyframe is one); see the module docstring.
    """

    odom_sigma_m: float = 0.1
    odom_sigma_rad: float = 0.005
    closure_sigma_m: float = 0.3
    closure_sigma_rad: float = 0.02
    closure_sigma_z_m: float = 0.3
    robust_kernel: str = "cauchy"
    robust_k: float = 1.0
    prior_sigma: float = 1e-4
    rebuild_iterations: int = 8
    relinearize_threshold: float = 0.01
    isam_extra_updates: int = 5
    live_extra_updates: int = 5
    keyframes_per_variable: int = 4

    def validate(self) -> None:
        if self.robust_kernel not in ("cauchy", "huber"):
            raise ConfigError("backend.robust_kernel must be 'cauchy' or 'huber'")
        if min(self.odom_sigma_m, self.odom_sigma_rad, self.closure_sigma_m,
               self.closure_sigma_rad, self.closure_sigma_z_m, self.prior_sigma) <= 0:
            raise ConfigError("backend sigmas must be positive")
        if self.isam_extra_updates < 0 or self.live_extra_updates < 0:
            raise ConfigError("backend.isam_extra_updates and live_extra_updates must be >= 0")
        if self.keyframes_per_variable < 1:
            raise ConfigError("backend.keyframes_per_variable must be 1 or more")


@dataclass
class ClosureFactor:
    """Measured T_kfA_kfB between keyframe idx_a of seg_a and idx_b of seg_b.

    sigmas: (6,) std-devs [rx, ry, rz, x, y, z] of this measurement, or None for the
    configured closure sigmas (a segment link's motion model is much weaker).
    """

    seg_a: str
    idx_a: int
    seg_b: str
    idx_b: int
    T_a_b: np.ndarray
    sigmas: np.ndarray | None = None

    def key(self) -> tuple[str, int, str, int]:
        return (self.seg_a, self.idx_a, self.seg_b, self.idx_b)


@dataclass
class ClusterSolution:
    """T_map_odom per free segment, optimized keyframe poses (n, 4, 4) per segment
    (T_map_keyframe, fixed and grouped ones included), each closure's translation
    residual [m], and T_map_group per rigid group."""

    T_map_odom: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    residuals_m: dict[tuple[str, int, str, int], float] = field(default_factory=dict)
    T_map_group: dict[str, np.ndarray] = field(default_factory=dict)


def closure_residual_m(poses: dict[str, np.ndarray], c: ClosureFactor, z_weight: float = 1.0) -> float:
    """Translation [m] by which the poses (T_map_keyframe per segment) miss a closure, its
    height (z of keyframe A's frame) weighted by ``z_weight`` (1: the full 3-D distance)."""
    pred = inv_T(poses[c.seg_a][c.idx_a]) @ poses[c.seg_b][c.idx_b]
    d = pred[:3, 3] - c.T_a_b[:3, 3]  # the miss in keyframe A's frame (closure_residuals_m)
    d[2] *= z_weight
    return float(np.linalg.norm(d))


def closure_residuals_m(poses: dict[str, np.ndarray], closures: list[ClosureFactor],
                        z_weight: float | np.ndarray = 1.0) -> np.ndarray:
    """(len(closures),) closure_residual_m of each closure (``z_weight``: one, or one per
    closure), in one pass per segment.

    The translation of T_a_b^-1 P_a^-1 P_b is R_ab^T (R_a^T (t_b - t_a) - t_ab), whose norm is
    that of R_a^T (t_b - t_a) - t_ab: no 4x4 products. A live update's consistency rounds
    evaluate tens of thousands of closures at city scale, where the loop of 4x4 inverses
    and products took a sixth of the rounds."""
    n = len(closures)
    t_ab = np.empty((n, 3))
    rows: dict[str, list[int]] = {}
    idx = np.empty((2, n), dtype=np.int64)
    for r, c in enumerate(closures):
        t_ab[r] = c.T_a_b[:3, 3]
        idx[0, r], idx[1, r] = c.idx_a, c.idx_b
        rows.setdefault(c.seg_a, []).append(r)
        rows.setdefault(c.seg_b, []).append(-1 - r)  # b's rows, told apart by their sign
    P_a = np.empty((n, 4, 4))
    t_b = np.empty((n, 3))
    for seg, rs in rows.items():
        P = poses[seg]
        signed = np.asarray(rs)
        a, b = signed[signed >= 0], -1 - signed[signed < 0]
        P_a[a] = P[idx[0, a]]
        t_b[b] = P[idx[1, b], :3, 3]
    local = np.einsum("nji,nj->ni", P_a[:, :3, :3], t_b - P_a[:, :3, 3])
    d = local - t_ab
    d[:, 2] *= z_weight
    return np.linalg.norm(d, axis=1)


def fit_T_map_odom(T_odom_kf: np.ndarray, T_map_kf: np.ndarray) -> np.ndarray:
    """Rigid T_map_odom best mapping the segment's odometry poses onto the optimized ones.

    Rotation: chordal mean of the per-keyframe corrections (well defined even on a
    straight road); translation: least squares given that rotation.
    """
    Rm = T_map_kf[:, :3, :3] @ np.swapaxes(T_odom_kf[:, :3, :3], 1, 2)
    U, _, Vt = np.linalg.svd(Rm.sum(0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    t = (T_map_kf[:, :3, 3] - T_odom_kf[:, :3, 3] @ R.T).mean(0)
    return make_T(R, t)


def _adjoint(T: np.ndarray) -> np.ndarray:
    """(m, 6, 6) adjoint maps of a stack (m, 4, 4) of poses, in GTSAM's order (rotation first)."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    skew = np.zeros_like(R)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    A = np.zeros((len(T), 6, 6))
    A[:, :3, :3] = R
    A[:, 3:, 3:] = R
    A[:, 3:, :3] = skew @ R
    return A


def chain_covariance(T_odom_kf: np.ndarray, p: int, q: int, sigmas: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of the odometry T_kf_p^-1 T_kf_q composed of the q - p steps
    between consecutive keyframes, each with independent diagonal ``sigmas`` ([rx, ry, rz,
    x, y, z]), to first order: the sum over the steps j of Ad(T_jq^-1) Sigma Ad(T_jq^-1)^T
    (step j's error carried to keyframe q, as GTSAM's right-hand perturbations compose)."""
    A = _adjoint(inv_T(T_odom_kf[q])[None] @ T_odom_kf[p + 1:q + 1])
    return np.einsum("mij,j,mkj->ik", A, np.asarray(sigmas, dtype=np.float64) ** 2, A)


def interpolate_between_variables(T_odom_kf: np.ndarray, T_map_var: np.ndarray, k: int) -> np.ndarray:
    """(n, 4, 4) T_map_keyframe of a segment whose variables are its keyframes 0, k, 2k, ...
    (``T_map_var``, their optimized poses). A keyframe between two variables gets their map
    corrections (T_map_kf T_odom_kf^-1) interpolated by its place between them (rotation
    along the geodesic, translation linearly); the newest ones, after the last variable,
    its correction."""
    n, m = len(T_odom_kf), len(T_map_var)
    C = T_map_var @ inv_T(T_odom_kf[::k])
    i = np.arange(n)
    v = i // k
    nxt = np.minimum(v + 1, m - 1)
    w = np.where(v + 1 < m, (i % k) / k, 0.0)
    R0 = C[v, :3, :3]
    dR = Rotation.from_matrix(np.swapaxes(R0, 1, 2) @ C[nxt, :3, :3]).as_rotvec()
    Ci = np.zeros((n, 4, 4))
    Ci[:, :3, :3] = R0 @ Rotation.from_rotvec(w[:, None] * dR).as_matrix()
    Ci[:, :3, 3] = (1.0 - w)[:, None] * C[v, :3, 3] + w[:, None] * C[nxt, :3, 3]
    Ci[:, 3, 3] = 1.0
    out = Ci @ T_odom_kf
    out[::k] = T_map_var
    return out


def _ungauged(anchor: str, odom: dict[str, np.ndarray], closures: list[ClosureFactor],
              fixed: dict[str, np.ndarray], group_of: dict[str, str]) -> list[str]:
    """The first variable (a free segment, else a rigid group) of each connected set of
    variables that no closure ties to a fixed segment, nor, without fixed ones, holds
    the anchor (such a set would float)."""
    def node(seg: str) -> str:
        return "\0" + group_of[seg] if seg in group_of else seg  # "\0": a group, sorted last

    links: dict[tuple[str, str], float] = {}
    tied: set[str] = set()
    for c in closures:
        if c.seg_a in fixed or c.seg_b in fixed:
            tied.update(node(s) for s in (c.seg_a, c.seg_b) if s not in fixed)
        else:
            links[(node(c.seg_a), node(c.seg_b))] = 1.0
    if not fixed:
        tied.add(anchor)
    nodes = sorted(set(odom) | {node(s) for s in group_of})
    return [g[0] for g in connected_components(nodes, links) if not tied & set(g)]


def _rebuild_reason(st: _State | None, odom: dict[str, np.ndarray], closure_keys: set,
                    fixed_n: dict[str, int], groups_n: dict[str, dict[str, int]], live_update: bool) -> str | None:
    """Why a solve cannot step the cluster's iSAM2 incrementally (None: it can).

    Only a live update (``live_update``) adds segments that joined the cluster and removes
    closures that left it incrementally; elsewhere either rebuilds, and so does a one-shot
    solve after live steps, so that the one-shot merge never depends on the live history.
    A segment that left, a change of the frozen segments (fixed or grouped, or one of them
    longer) or a segment shorter than before always rebuilds: iSAM2 cannot take variables
    out, and constants do not change in place."""
    if st is None:
        return "new cluster"
    if st.live_steps and not live_update:
        return "one-shot after live steps"
    if not set(st.slots) <= set(odom) or (not live_update and set(st.slots) != set(odom)):
        return "segments changed"
    if st.fixed != fixed_n or st.groups != groups_n:
        return "frozen changed"
    if any(len(odom[s]) < n for s, n in st.n.items()):
        return "segment shorter"
    if not st.closures <= closure_keys and not (live_update and st.closures - closure_keys <= st.factor_of.keys()):
        return "closure removed"
    return None


class _State:
    # set by PoseGraphBackend.solve before it keeps the state (never read before)
    isam: gtsam.ISAM2
    estimate: gtsam.Values

    def __init__(self) -> None:
        self.slots: dict[str, int] = {}
        self.n: dict[str, int] = {}
        self.closures: set[tuple[str, int, str, int]] = set()
        self.factor_of: dict[tuple[str, int, str, int], int] = {}  # closure key -> its iSAM2 factor index
        self.live_steps = False  # a live update's step (a removal, early-stopped iterations) since the build
        self.fixed: dict[str, int] = {}  # fixed segment -> keyframes
        self.groups: dict[str, dict[str, int]] = {}  # rigid group -> segment -> keyframes
        self.group_slots: dict[str, int] = {}


class PoseGraphBackend:
    """One iSAM2 per cluster (keyed by the cluster's anchor segment)."""

    def __init__(self, config: BackendConfig | None = None):
        self.config = config or BackendConfig()
        self._states: dict[str, _State] = {}
        # solves by what they did: "incremental", or why the cluster was rebuilt (_rebuild_reason);
        # and the seconds spent in rebuilds. Counted since construction; callers take differences.
        self.rebuilds: collections.Counter[str] = collections.Counter()
        self.rebuild_s = 0.0
        # seconds of the extra iterations after incremental steps (past 20,000 keyframes of
        # the city's live run, about half of the consistency rounds)
        self.iterate_s = 0.0

    # -- noise models ---------------------------------------------------------------------
    def _noises(self):
        import gtsam

        c = self.config
        odom = gtsam.noiseModel.Diagonal.Sigmas(np.array([c.odom_sigma_rad] * 3 + [c.odom_sigma_m] * 3))
        base = gtsam.noiseModel.Diagonal.Sigmas(self._closure_sigmas())
        est = (gtsam.noiseModel.mEstimator.Cauchy if c.robust_kernel == "cauchy"
               else gtsam.noiseModel.mEstimator.Huber).Create(c.robust_k)
        closure = gtsam.noiseModel.Robust.Create(est, base)
        prior = gtsam.noiseModel.Isotropic.Sigma(6, c.prior_sigma)
        return odom, closure, prior, est

    def _closure_sigmas(self) -> np.ndarray:
        """(6,) [rx, ry, rz, x, y, z] std-devs of an overlap's closure."""
        c = self.config
        return np.array([c.closure_sigma_rad] * 3 + [c.closure_sigma_m] * 2 + [c.closure_sigma_z_m])

    def z_weights(self, closures: list[ClosureFactor]) -> np.ndarray:
        """Per closure, the weight of its height in its residual (closure_residuals_m): its
        horizontal over its vertical std-dev, the configured ones or its own."""
        default = self.config.closure_sigma_m / self.config.closure_sigma_z_m
        return np.array([default if c.sigmas is None else float(c.sigmas[3] / c.sigmas[5]) for c in closures])

    @staticmethod
    def _key(slot: int, index: int) -> int:
        return (slot << 32) | index

    def drop(self, anchor: str) -> None:
        """Forget a cluster's incremental state."""
        self._states.pop(anchor, None)

    def keep_only(self, anchors: set[str]) -> None:
        for a in list(self._states):
            if a not in anchors:
                del self._states[a]

    def solve(self, anchor: str, odom: dict[str, np.ndarray], closures: list[ClosureFactor],
              init_T_map_odom: dict[str, np.ndarray],
              fixed: dict[str, np.ndarray] | None = None,
              groups: dict[str, dict[str, np.ndarray]] | None = None,
              init_T_map_group: dict[str, np.ndarray] | None = None, *,
              live_update: bool = False) -> ClusterSolution:
        """Optimize the cluster whose segments are ``odom``'s keys (plus ``fixed``'s and
        ``groups``').

        odom: segment -> (n, 4, 4) T_odom_keyframe (a growing prefix across calls);
        init_T_map_odom: warm start per segment (the anchor's is ignored: identity).
        fixed: segment -> (n, 4, 4) T_map_keyframe held constant (frozen segments;
        their odometry is not needed). Every free segment must reach a fixed one
        through the closures when ``fixed`` is not empty (they carry the gauge).
        groups: rigid group -> segment -> (n, 4, 4) T_group_keyframe (segments frozen
        in another frame), placed by one T_map_group each, warm-started at
        ``init_T_map_group`` (identity where missing). Without fixed segments the
        anchor's first keyframe carries the gauge, so the anchor must then be free.
        While the cluster stays incremental, a closure already in the graph (same
        keyframe pair) keeps its first measurement; a rebuild uses the current ones.
        A closure that was in the graph and is not in ``closures`` (its overlap was
        contradicted) forces a rebuild, unless ``live_update`` (a live update's solve): then
        iSAM2 removes its factor, as long as every segment stays tied to the gauge, a
        segment that joined the cluster is added, and the extra iterations after an
        incremental step are at most ``live_extra_updates`` and stop at the first that
        relinearizes nothing. A live update's consistency rounds add and drop the same
        contradicted overlaps every update; at city scale a rebuild took 1-2 s per
        4,000 poses, and each of the five extra iterations nearly as long as the step.
        The one-shot merge keeps the full ones, and its first solve of a cluster that took
        live steps rebuilds it: the final (unbudgeted) update of a live run then equals the
        one-shot merge whatever the live history was.
        """
        import gtsam

        fixed, groups, init_T_map_group = fixed or {}, groups or {}, init_T_map_group or {}
        group_of = {seg: g for g, members in groups.items() for seg in members}
        if not fixed and groups and anchor not in odom:
            raise ValueError(f"cluster {anchor}: without fixed segments the anchor must be free")
        st = self._states.get(anchor)
        # closures within the constants (fixed, or one rigid group) constrain nothing: evaluated only
        graph_closures = [c for c in closures if not (
            (c.seg_a in fixed and c.seg_b in fixed)
            or (c.seg_a in group_of and group_of[c.seg_a] == group_of.get(c.seg_b)))]
        keys = {c.key() for c in graph_closures}
        fixed_n = {s: len(P) for s, P in fixed.items()}
        groups_n = {g: {s: len(P) for s, P in m.items()} for g, m in groups.items()}
        reason = _rebuild_reason(st, odom, keys, fixed_n, groups_n, live_update)
        if reason is None and st is not None and live_update and (set(odom) - set(st.slots) or st.closures - keys) \
                and _ungauged(anchor, odom, graph_closures, fixed, group_of):
            reason = "ungauged"
        incremental = reason is None
        self.rebuilds[reason or "incremental"] += 1
        if reason is not None and st is not None:
            log.debug("cluster %s rebuilt (%s): %d segments, %s left, %s joined", anchor, reason, len(odom),
                      sorted(set(st.slots) - set(odom)), sorted(set(odom) - set(st.slots)))
        t_start = time.perf_counter()
        odom_noise, base_noise, prior_noise, robust = self._noises()
        closure_sigmas = self._closure_sigmas()
        odom_sigmas = np.array([self.config.odom_sigma_rad] * 3 + [self.config.odom_sigma_m] * 3)
        k = self.config.keyframes_per_variable

        def variable(i: int) -> int:
            """The keyframe whose pose variable keyframe i hangs on."""
            return i - i % k

        def add_odometry(graph, slot: int, T: np.ndarray, p: int, q: int) -> None:
            """The odometry between the variables of keyframes p < q of one segment."""
            noise = odom_noise if q - p == 1 else gtsam.noiseModel.Gaussian.Covariance(
                chain_covariance(T, p, q, odom_sigmas))
            graph.add(gtsam.BetweenFactorPose3(self._key(slot, p), self._key(slot, q),
                                               gtsam.Pose3(inv_T(T[p]) @ T[q]), noise))

        def carried_noise(T_lever: np.ndarray, sigmas: np.ndarray | None):
            """The closure noise of a keyframe at T_lever in a variable's frame: the error
            whitened as at the keyframe (Log(X^-1 E X) = Ad_{X^-1} Log(E))."""
            sig = closure_sigmas if sigmas is None else sigmas
            R = np.diag(1.0 / sig) @ gtsam.Pose3(T_lever).inverse().AdjointMap()
            return gtsam.noiseModel.Robust.Create(robust, gtsam.noiseModel.Gaussian.SqrtInformation(R))

        def add_closure(graph, st: _State, c: ClosureFactor) -> None:
            a, b = c.seg_a, c.seg_b
            closure_noise = base_noise if c.sigmas is None else gtsam.noiseModel.Robust.Create(
                robust, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(c.sigmas, dtype=np.float64)))

            def at(seg: str, i: int) -> tuple[int, np.ndarray | None]:
                """A free segment's keyframe i: the key of its variable, and the keyframe's
                pose in that variable's frame (None: it is the variable)."""
                v = variable(i)
                return self._key(st.slots[seg], v), None if v == i else inv_T(odom[seg][v]) @ odom[seg][i]

            def to_variable(M: np.ndarray, D: np.ndarray | None) -> np.ndarray:
                return M if D is None else M @ inv_T(D)

            def noise_at(D: np.ndarray | None):
                return closure_noise if D is None else carried_noise(D, c.sigmas)

            ga, gb = group_of.get(a), group_of.get(b)
            if ga is not None and gb is None:
                if b not in fixed:  # group - free: T_map_b = G P_a T_a_b
                    kb, Db = at(b, c.idx_b)
                    graph.add(gtsam.BetweenFactorPose3(
                        self._group_key(st, ga), kb,
                        gtsam.Pose3(to_variable(groups[ga][a][c.idx_a] @ c.T_a_b, Db)), noise_at(Db)))
                else:  # group - fixed: F_b = G P_a T_a_b
                    Q = groups[ga][a][c.idx_a] @ c.T_a_b
                    graph.add(gtsam.PriorFactorPose3(self._group_key(st, ga), gtsam.Pose3(fixed[b][c.idx_b] @ inv_T(Q)),
                                                     carried_noise(Q, c.sigmas)))
            elif gb is not None:
                if a not in fixed and ga is None:  # free - group: T_map_a = G P_b T_a_b^-1
                    ka, Da = at(a, c.idx_a)
                    graph.add(gtsam.BetweenFactorPose3(
                        self._group_key(st, gb), ka,
                        gtsam.Pose3(to_variable(groups[gb][b][c.idx_b] @ inv_T(c.T_a_b), Da)), noise_at(Da)))
                else:  # fixed or group - group: G_b P_b = G_a P_a T_a_b (G_a = I when fixed)
                    Pb = groups[gb][b][c.idx_b]
                    Pa = fixed[a][c.idx_a] if ga is None else groups[ga][a][c.idx_a]
                    M = gtsam.Pose3(Pa @ c.T_a_b @ inv_T(Pb))
                    if ga is None:
                        graph.add(gtsam.PriorFactorPose3(self._group_key(st, gb), M, carried_noise(Pb, c.sigmas)))
                    else:
                        graph.add(gtsam.BetweenFactorPose3(self._group_key(st, ga), self._group_key(st, gb),
                                                           M, carried_noise(Pb, c.sigmas)))
            elif a in fixed:  # T_map_b = T_map_a(fixed) T_a_b
                kb, Db = at(b, c.idx_b)
                graph.add(gtsam.PriorFactorPose3(kb, gtsam.Pose3(to_variable(fixed[a][c.idx_a] @ c.T_a_b, Db)),
                                                 noise_at(Db)))
            elif b in fixed:  # T_map_a = T_map_b(fixed) T_a_b^-1
                ka, Da = at(a, c.idx_a)
                graph.add(gtsam.PriorFactorPose3(ka, gtsam.Pose3(to_variable(fixed[b][c.idx_b] @ inv_T(c.T_a_b), Da)),
                                                 noise_at(Da)))
            else:  # the error at b's variable is b's keyframe's, carried by b's offset alone
                ka, Da = at(a, c.idx_a)
                kb, Db = at(b, c.idx_b)
                M = c.T_a_b if Da is None else Da @ c.T_a_b
                graph.add(gtsam.BetweenFactorPose3(ka, kb, gtsam.Pose3(to_variable(M, Db)), noise_at(Db)))

        if st is not None and incremental:  # (incremental implies a kept state)
            st.live_steps = st.live_steps or live_update
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            for s in sorted(set(odom) - set(st.slots)):  # joined the cluster (live updates only)
                st.slots[s] = slot = max([*st.slots.values(), *st.group_slots.values()]) + 1
                T = odom[s]
                init = init_T_map_odom.get(s, np.eye(4)) @ T
                for i in range(0, len(T), k):
                    values.insert(self._key(slot, i), gtsam.Pose3(init[i]))
                    if i > 0:
                        add_odometry(graph, slot, T, i - k, i)
                st.n[s] = len(T)
            for s, T in odom.items():
                slot, n0 = st.slots[s], st.n[s]
                if len(T) == n0:
                    continue
                p = variable(n0 - 1)
                prev = st.estimate.atPose3(self._key(slot, p)).matrix()
                for q in range(p + k, len(T), k):
                    add_odometry(graph, slot, T, p, q)
                    prev = prev @ inv_T(T[p]) @ T[q]
                    values.insert(self._key(slot, q), gtsam.Pose3(prev))
                    p = q
                st.n[s] = len(T)
            added: list[tuple[int, tuple[str, int, str, int]]] = []  # (graph position, closure key)
            for c in graph_closures:
                if c.key() in st.closures:
                    continue
                added.append((graph.size(), c.key()))
                add_closure(graph, st, c)
                st.closures.add(c.key())
            removed = sorted(st.closures - keys)
            remove_indices = [st.factor_of.pop(k) for k in removed]
            st.closures -= set(removed)
            if graph.size() > 0 or remove_indices:
                res = st.isam.update(graph, values, remove_indices)
                new_indices = res.getNewFactorsIndices()
                st.factor_of.update((key, int(new_indices[pos])) for pos, key in added)
                t_iterate = time.perf_counter()
                for _ in range(self.config.live_extra_updates if live_update else self.config.isam_extra_updates):
                    # further relinearization steps after a loop closes
                    if st.isam.update().getVariablesRelinearized() == 0 and live_update:
                        break
                self.iterate_s += time.perf_counter() - t_iterate
                st.estimate = st.isam.calculateEstimate()
        else:
            st = _State()
            st.slots = {s: k for k, s in enumerate(sorted(odom))}
            st.fixed = fixed_n
            st.groups = groups_n
            st.group_slots = {g: len(odom) + k for k, g in enumerate(sorted(groups))}
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            for s in sorted(odom):
                T = odom[s]
                slot = st.slots[s]
                Tmo = np.eye(4) if s == anchor else init_T_map_odom.get(s, np.eye(4))
                init = Tmo @ T
                for i in range(0, len(T), k):
                    values.insert(self._key(slot, i), gtsam.Pose3(init[i]))
                    if i > 0:
                        add_odometry(graph, slot, T, i - k, i)
                st.n[s] = len(T)
                if s == anchor and not fixed:
                    graph.add(gtsam.PriorFactorPose3(self._key(slot, 0), gtsam.Pose3(T[0]), prior_noise))
            for g in sorted(groups):
                values.insert(self._group_key(st, g), gtsam.Pose3(init_T_map_group.get(g, np.eye(4))))
            added = []
            for c in sorted(graph_closures, key=lambda c: c.key()):
                added.append((graph.size(), c.key()))
                add_closure(graph, st, c)
                st.closures.add(c.key())
            for v in _ungauged(anchor, odom, graph_closures, fixed, group_of):  # (only a caller's slip)
                log.warning("cluster %s: %s reaches no fixed segment; held at its warm start", anchor,
                            v.lstrip("\0"))
                key = self._group_key(st, v[1:]) if v.startswith("\0") else self._key(st.slots[v], 0)
                graph.add(gtsam.PriorFactorPose3(key, values.atPose3(key), prior_noise))
            ip = gtsam.ISAM2Params()
            ip.setRelinearizeThreshold(self.config.relinearize_threshold)
            ip.relinearizeSkip = 1
            # QR: long chains (city-scale segments) make the normal equations too
            # ill-conditioned for Cholesky (GTSAM's IndeterminateSystemException)
            ip.setFactorization("QR")
            st.isam = gtsam.ISAM2(ip)
            new_indices = st.isam.update(graph, values).getNewFactorsIndices()
            st.factor_of = {key: int(new_indices[pos]) for pos, key in added}
            for _ in range(self.config.rebuild_iterations - 1):
                if st.isam.update().getVariablesRelinearized() == 0:
                    break  # converged: the next incremental update starts from a settled tree
            st.estimate = st.isam.calculateEstimate()
            self._states[anchor] = st
            self.rebuild_s += time.perf_counter() - t_start
        return self._solution(st, odom, closures, fixed, groups)

    def _group_key(self, st: _State, group: str) -> int:
        return self._key(st.group_slots[group], 0)

    def _solution(self, st: _State, odom: dict[str, np.ndarray], closures: list[ClosureFactor],
                  fixed: dict[str, np.ndarray], groups: dict[str, dict[str, np.ndarray]]) -> ClusterSolution:
        import gtsam

        keys = np.array(list(st.estimate.keys()), dtype=np.int64)
        flat = gtsam.utilities.extractPose3(st.estimate)  # rows in key order: R (row-major), t
        allT = np.zeros((len(keys), 4, 4))
        allT[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
        allT[:, :3, 3] = flat[:, 9:]
        allT[:, 3, 3] = 1.0
        order = np.argsort(keys)
        keys, allT = keys[order], allT[order]
        poses: dict[str, np.ndarray] = {}
        T_map_odom: dict[str, np.ndarray] = {}
        k = self.config.keyframes_per_variable
        for s, T in odom.items():
            want = (np.int64(st.slots[s]) << 32) | np.arange(0, len(T), k, dtype=np.int64)
            X = allT[np.searchsorted(keys, want)]
            poses[s] = X if k == 1 else interpolate_between_variables(T, X, k)
            T_map_odom[s] = fit_T_map_odom(T, poses[s])
        poses.update(fixed)  # (their T_map_odom is the caller's, fitted when it froze them)
        T_map_group = {g: allT[np.searchsorted(keys, self._group_key(st, g))] for g in groups}
        for g, members in groups.items():
            poses.update((s, T_map_group[g] @ P) for s, P in members.items())
        res = dict(zip([c.key() for c in closures],
                       closure_residuals_m(poses, closures, self.z_weights(closures)).tolist()))
        return ClusterSolution(T_map_odom, poses, res, T_map_group)
