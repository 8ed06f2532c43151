"""LiDAR odometry: KISS-ICP, deskewing, gravity-consistent roll/pitch, failure detection.

The front end stays KISS-ICP: every scan is registered by ``kiss_icp.KissICP``
against its own local map, and KISS-ICP's internal state (``last_pose``,
``last_delta``, local map) is never rewritten with corrected poses, so its map
stays self-consistent. What this module publishes is a *chain* built from
KISS-ICP's frame-to-frame increments::

    R_k = C_k R_{k-1} dR_k          (C_k: small tilt correction, see below)
    p_k = p_{k-1} + R_{k-1} dt_k

where ``(dR_k, dt_k) = inv(T^kiss_{k-1}) T^kiss_k``. Without a correction the
chain equals KISS-ICP's trajectory exactly. The tilt correction is a
complementary filter: it rotates the chain's orientation so that a measured
"up" direction (sensor frame) moves toward the frame's z axis by a small gain,
about a horizontal axis, so yaw is left to KISS-ICP:

- with an IMU (``gravity.mode`` "imu", or "auto" once IMU samples arrive): the
  gyro propagates the tilt from scan to scan (``imu_gyro_tilt``; ICP keeps the
  heading: a 16-beam KISS-ICP's roll and pitch drift by degrees per 100 m), and
  the median specific force over the scan interval, minus the vehicle acceleration
  (centripetal ``w x v`` from gyro and odometry velocity, along-track from the
  trend of the last second of odometry speeds), gated to quiet intervals, pulls it
  toward gravity with gain ``max(dt / imu_time_constant_s, 1 / (k + imu_initial_weight))``
  for the k-th correction of a segment (a running mean at first). The time constant
  is long (10 s) because the suspension's pitch and heave at 1-2 Hz put metres per
  second squared on the accelerometer that no model here removes; an integral term
  of the same loop estimates the gyro's bias. The odometry frame thus becomes
  gravity-aligned (z up) within the first scans, and since positions integrate
  corrected rotations the chain's z follows the real height instead of the pitch
  drift of a 16-beam KISS-ICP;
- without an IMU (``gravity.mode`` "ground", or "auto" without IMU): a
  ground-vehicle constraint that assumes the terrain is level on average: the
  ground-plane normal fitted in each scan is pulled toward the first scan's one,
  gain ``step_m / ground_distance_constant_m`` (a long constant: slopes shorter
  than it are kept);
- "none": KISS-ICP's trajectory as is.

Deskewing: when a scan carries per-point times, points are moved to the pose of
the middle of the sweep with the constant-velocity model of the last increment
before KISS-ICP sees them (KISS-ICP's own deskewing, referred to the end of the
sweep, is disabled). The published pose and points are then moved to the
instant of the scan's stamp (``times_s == deskew_reference_s``), so poses match
stamps.

Implausible registrations keep the chain. An increment the vehicle cannot make
(speed, rotation rate or acceleration above the limits its :class:`VehicleLimits`
profile derives from its dynamics) is not a reason to restart: in tunnels, along
long uniform walls, on highways and in fast turns the registration is unreliable
for a second or two, and a restart would only throw away the link between the
pieces. Instead (:meth:`Odometry.register`):

1. the scan is registered again from the motion model's prediction (constant
   velocity; the gyro's rotation where an IMU is there) with a tighter
   correspondence distance (``retry_max_correspondence_m``), so ICP cannot slide
   far along a degenerate direction; a plausible result is taken ("retried");
2. otherwise the data decides. The fitness (share of the scan's points with a
   local-map point within ``fitness_radius_m``) near the prediction is compared with
   the fitness at ICP's implausible answer. Where the prediction fits about as well
   (``keep_fitness_ratio``), the geometry does not tell the two apart (a degenerate
   stretch): the prediction is taken for this scan, flagged "predicted", and
   KISS-ICP's local map is kept. Where the data clearly prefers ICP's answer and
   fits there, the motion was real, if beyond the profile (counted as
   ``beyond_limits``; a simulated kink in a route turned at 3.6 rad/s): ICP's answer
   is kept.
   Where it fits nowhere, registrations from the prediction turned by up to
   +-0.6 rad (a fast turn) are tried; failing those, the scan is "unfit": its pose is
   the prediction and it stays out of the local map. A transient (a kink taken at
   3.6 rad/s, a burst of occlusion) ends within ``max_unfit_s``; data that stays
   elsewhere longer contradicts continuous motion (a kidnapping, a corrupted stream):
   KISS-ICP restarts and the new piece is *not* linked (failure "lost");
3. after more than ``max_predicted_s`` of predictions in a row the chain is truly
   lost: KISS-ICP restarts, and the result carries an :class:`OdometryLink`, the
   motion model's relative pose between the two pieces' frames with its
   covariance (failure "diverged"), which the agent sends and the server adds as
   a weak between-factor. :meth:`Odometry.motion_state` gives the same link
   across a gap in the stamps.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T, transform_points
from automerge_core.types import ImuSample, Scan

if TYPE_CHECKING:
    from kiss_icp.kiss_icp import KissICP  # imported when first used (_new_kiss)

__all__ = [
    "OdometryConfig",
    "VehicleLimits",
    "VEHICLE_PROFILES",
    "OdometryLink",
    "MotionState",
    "GravityConfig",
    "OdometryResult",
    "Odometry",
    "deskew_points",
    "fit_ground_normal",
    "GRAVITY_MPS2",
]

log = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.80665
_GRAVITY_MODES = ("auto", "imu", "ground", "none")


@dataclass(frozen=True)
class VehicleLimits:
    """What a platform can do, with margin: an increment beyond it is a registration error.

    max_speed_mps [m/s], max_rotation_rate_radps (about any axis) [rad/s],
    max_accel_mps2 (change of speed) [m/s^2].
    """

    max_speed_mps: float
    max_rotation_rate_radps: float
    max_accel_mps2: float


#: Plausibility limits per platform, from its dynamics (not from any dataset):
#:
#: - car: 50 m/s (180 km/h); 1.5 rad/s: a car's yaw rate is bounded by grip
#:   (lateral acceleration a <= ~9 m/s^2, rate a / v) and at low speed by its turning
#:   circle (v / R with R >= ~4.5 m): about 1 rad/s at most, plus margin for roll and
#:   pitch on bumps; 10 m/s^2: full braking on dry asphalt (~1 g).
#: - ground_robot (skid-steer or differential-drive field robot, e.g. Husky or Jackal
#:   class): 3 m/s; 3 rad/s turning on the spot; 5 m/s^2 (stops within ~0.3 s).
#: - handheld (a walking or running operator): 5 m/s; 6 rad/s (a hand swinging the
#:   sensor round); 20 m/s^2 (steps and swings shake a hand-held sensor by about 2 g).
VEHICLE_PROFILES: dict[str, VehicleLimits] = {
    "car": VehicleLimits(50.0, 1.5, 10.0),
    "ground_robot": VehicleLimits(3.0, 3.0, 5.0),
    "handheld": VehicleLimits(5.0, 6.0, 20.0),
}


@dataclass
class OdometryConfig:
    """KISS-ICP and failure-detection parameters.

    max_range_m: points farther than this from the sensor are dropped (KISS-ICP data.max_range).
    min_range_m: points closer than this are dropped (ego vehicle; KISS-ICP data.min_range).
    deskew: deskew scans that carry per-point times (constant-velocity model).
    deskew_reference_s: the per-point time (seconds since the sweep's first point) the
        scan's stamp refers to; points are deskewed to that instant, so poses match stamps.
    voxel_size_m: KISS-ICP local-map voxel size (KISS-ICP default: max_range / 100).
    max_points_per_voxel: KISS-ICP mapping.max_points_per_voxel.
    max_num_iterations: ICP iterations per scan (KISS-ICP registration.max_num_iterations).
    convergence_criterion: ICP stop criterion (KISS-ICP registration.convergence_criterion).
    max_num_threads: KISS-ICP threads; 0 = automatic.
    initial_threshold_m: KISS-ICP adaptive_threshold.initial_threshold.
    min_motion_th_m: KISS-ICP adaptive_threshold.min_motion_th.
    vehicle: the platform's dynamics profile, one of :data:`VEHICLE_PROFILES`
        ("car", "ground_robot", "handheld"); it gives the plausibility limits below.
    max_speed_mps: an increment faster than this is implausible [m/s]; 0: the profile's.
    max_rotation_rate_radps: an increment rotating faster than this is implausible
        [rad/s]; 0: the profile's.
    max_accel_mps2: a speed change faster than this (plus ``accel_slack_mps`` per scan)
        is implausible [m/s^2]; 0: the profile's (checked from the tenth scan of a
        segment on: the first registrations against a nearly empty local map are noisy).
    accel_slack_mps: the registration's speed noise allowed on top of
        ``max_accel_mps2 * dt`` [m/s]: a sensor property, not the vehicle's (an ICP
        error of 0.1 m at 10 Hz is 1 m/s; two consecutive ones 2 m/s).
    keep_chain: after an implausible registration, keep the chain (re-register, else
        predict; see the module docstring). False: restart KISS-ICP on every implausible
        increment, unlinked (the behaviour before chains were kept; for comparisons).
    retry_max_correspondence_m: correspondence distance of the re-registration from
        the prediction after an implausible increment [m] (KISS-ICP's own is 3 sigma of
        its adaptive threshold, up to metres at speed).
    fitness_radius_m: a scan point "fits" when a local-map point lies within this [m].
    keep_fitness_ratio: after an implausible registration the re-registration (or, if
        that is implausible too, the prediction) is kept when the scan's fitness there
        is at least this times its fitness at ICP's implausible answer (the data cannot
        tell them apart); below, the scan contradicts continuous motion and the chain
        restarts unlinked (0..1).
    min_fitness: ...and at least this share of its points above the ground fits there
        (0..1); a scan that fits nowhere near the prediction is a jump in the data.
    degeneracy_ratio: a registration is degenerate along the weakest direction of its
        translation information (sum of n n^T over the scan's surface normals) when
        that eigenvalue is below this share of the second weakest; along that
        direction the motion model's prediction replaces ICP's translation (solution
        remapping, Zhang et al. ICRA 2016). A uniform corridor constrains nothing
        along its axis, and nearest-neighbour ICP then slides toward the previous
        scan's ring pattern (zero motion). 0 (the default) disables it: on the simulated
        corridors it did not remove the drift (a speed change inside a corridor is
        unobservable without an IMU: docs/results.md), and on a street with poles and
        recesses it threw away real, if weak, constraints along the street.
    max_unfit_s: scans that fit the local map nowhere (not near the prediction, not at
        ICP's answer, not turned) for longer than this [s] are a jump in the data: the
        chain restarts, unlinked. Shorter runs are bridged by the prediction.
    max_predicted_s: after this long on predictions in a row [s] the chain is lost:
        KISS-ICP restarts, linked to the previous piece by the motion model.
    link_speed_sigma_mps: std of the motion model's speed error across a link [m/s]
        (the registration's speed noise, see accel_slack_mps).
    link_max_gap_s: a link spans at most this long without registrations [s]
        (stamp gaps included); beyond, the pieces are not linked.
    ground_vehicle_motion: a wheeled vehicle does not move along its own up axis (on a
        slope its body tilts with the road, and the climb then comes from the tilt);
        with it, the scan-to-scan translation's component along the sensor's z axis
        (taken as the vehicle's up axis: a level mount) is removed. Few-beam sensors
        observe vertical motion poorly and KISS-ICP then drifts in z by tens of metres
        per km; this keeps z honest when the tilt is (IMU or ground constraint).
        Switch off for legged, handheld or aerial platforms and tilted mounts.
    """

    max_range_m: float = 100.0
    min_range_m: float = 1.0
    deskew: bool = True
    deskew_reference_s: float = 0.0
    voxel_size_m: float = 1.0
    max_points_per_voxel: int = 20
    max_num_iterations: int = 500
    convergence_criterion: float = 0.0001
    max_num_threads: int = 0
    initial_threshold_m: float = 2.0
    min_motion_th_m: float = 0.1
    vehicle: str = "car"
    max_speed_mps: float = 0.0
    max_rotation_rate_radps: float = 0.0
    max_accel_mps2: float = 0.0
    accel_slack_mps: float = 3.0
    keep_chain: bool = True
    retry_max_correspondence_m: float = 0.5
    fitness_radius_m: float = 0.5
    keep_fitness_ratio: float = 0.8
    min_fitness: float = 0.5
    degeneracy_ratio: float = 0.0
    max_unfit_s: float = 1.0
    max_predicted_s: float = 3.0
    link_speed_sigma_mps: float = 1.0
    link_max_gap_s: float = 10.0
    ground_vehicle_motion: bool = True

    def validate(self) -> None:
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ConfigError("odometry: need 0 <= min_range_m < max_range_m")
        if self.voxel_size_m <= 0.0:
            raise ConfigError("odometry.voxel_size_m must be > 0")
        if self.vehicle not in VEHICLE_PROFILES:
            raise ConfigError(f"odometry.vehicle {self.vehicle!r}; expected one of {', '.join(VEHICLE_PROFILES)}")
        for name in ("max_speed_mps", "max_rotation_rate_radps", "max_accel_mps2"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"odometry.{name} must be >= 0 (0: the vehicle profile's)")
        for name in ("retry_max_correspondence_m", "fitness_radius_m", "max_unfit_s", "max_predicted_s",
                     "link_speed_sigma_mps",
                     "link_max_gap_s"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"odometry.{name} must be > 0")
        if not (0.0 <= self.keep_fitness_ratio <= 1.0 and 0.0 <= self.min_fitness <= 1.0):
            raise ConfigError("odometry.keep_fitness_ratio and min_fitness must be in [0, 1]")

    def limits(self) -> VehicleLimits:
        """The plausibility limits: the vehicle profile's, where a field is not set (0)."""
        p = VEHICLE_PROFILES[self.vehicle]
        return VehicleLimits(self.max_speed_mps or p.max_speed_mps,
                             self.max_rotation_rate_radps or p.max_rotation_rate_radps,
                             self.max_accel_mps2 or p.max_accel_mps2)


@dataclass
class GravityConfig:
    """Roll/pitch correction of the odometry chain.

    mode: "auto" (IMU when IMU samples arrive, else the ground constraint), "imu",
        "ground" (level-terrain ground-vehicle constraint, never the IMU) or "none".
    imu_time_constant_s: time constant of the pull toward the IMU's gravity direction.
    imu_initial_weight: at a segment's start the first sensor frame counts as this many
        IMU intervals of evidence for "up" (one interval is noisy: suspension, vibration).
    imu_accel_gate_mps2: intervals whose compensated specific force (median over the
        interval) differs from g by more than this are not used.
    imu_gyro_gate_radps: intervals rotating faster than this are not used.
    imu_gyro_tilt: propagate the tilt (roll, pitch) from scan to scan with the gyro rather
        than with ICP (the heading stays ICP's); the accelerometer then only has to
        hold the gyro's bias drift.
    imu_rotation_rpy_deg: orientation of the IMU's axes in the sensor (point cloud) frame,
        roll/pitch/yaw about x, y, z [deg]: samples are rotated into the sensor frame
        (the lever arm is neglected). Zero when the driver reports both in one frame.
    imu_max_age_s: in "auto" mode the IMU counts as present while its last sample is
        younger than this (relative to the scan stamp).
    ground_distance_constant_m: travel distance over which the ground constraint pulls
        the tilt back toward level (long: real slopes shorter than it survive).
    ground_min_radius_m: ground points are fitted in the ring between this radius...
    ground_max_radius_m: ...and this one (horizontal distance from the sensor).
    ground_max_tilt_deg: a fitted ground normal tilted more than this from the
        predicted one is rejected (a wall, a ramp).
    """

    mode: str = "auto"
    imu_time_constant_s: float = 10.0
    imu_initial_weight: float = 3.0
    imu_accel_gate_mps2: float = 2.0
    imu_gyro_gate_radps: float = 1.0
    imu_gyro_tilt: bool = True
    imu_rotation_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_max_age_s: float = 1.0
    ground_distance_constant_m: float = 300.0
    ground_min_radius_m: float = 3.0
    ground_max_radius_m: float = 25.0
    ground_max_tilt_deg: float = 10.0

    def validate(self) -> None:
        if self.mode not in _GRAVITY_MODES:
            raise ConfigError(f"gravity.mode {self.mode!r}; expected one of {', '.join(_GRAVITY_MODES)}")
        if self.imu_initial_weight < 0:
            raise ConfigError("gravity.imu_initial_weight must be >= 0")
        if self.imu_time_constant_s <= 0 or self.ground_distance_constant_m <= 0:
            raise ConfigError("gravity: time/distance constants must be > 0")
        if not 0 <= self.ground_min_radius_m < self.ground_max_radius_m:
            raise ConfigError("gravity: need 0 <= ground_min_radius_m < ground_max_radius_m")
        if len(self.imu_rotation_rpy_deg) != 3 or not np.all(np.isfinite(self.imu_rotation_rpy_deg)):
            raise ConfigError("gravity.imu_rotation_rpy_deg must be three finite angles [deg]")


@dataclass
class OdometryLink:
    """The motion model's relative pose between two pieces of one recording.

    T_prev_odom: (4, 4) pose of the new piece's odometry frame (its first scan) in the
        previous piece's odometry frame, predicted by constant velocity.
    sigmas: (6,) std-devs [rx, ry, rz (rad), x, y, z (m)] of that pose, in the new
        frame (GTSAM's Pose3 tangent order), grown over ``span_s``.
    span_s: how long the prediction bridges [s] (predicted scans and stamp gap).
    """

    T_prev_odom: np.ndarray
    sigmas: np.ndarray
    span_s: float


@dataclass
class MotionState:
    """What a link across a restart is predicted from: the last scan of a chain.

    stamp_ns: its stamp; T_odom_sensor: its pose (4, 4); delta: its last increment
    (4, 4) and frame_dt_s the interval that increment spans [s]; predicted_s: how long
    the chain had run on predictions before it [s].
    """

    stamp_ns: int
    T_odom_sensor: np.ndarray
    delta: np.ndarray
    frame_dt_s: float
    predicted_s: float

    def link_to(self, stamp_ns: int, config: OdometryConfig) -> OdometryLink | None:
        """The link to a new piece starting at ``stamp_ns``, or None beyond ``link_max_gap_s``.

        Position std: ``link_speed_sigma_mps * t + max_accel / 3 * t^2 / 2`` (speed error
        and an unknown acceleration whose 3-sigma is the vehicle's limit), plus 0.1 m;
        rotation std: ``max_rotation_rate / 3 * t`` plus 0.01 rad, with t the span.
        """
        gap_s = max(0.0, (int(stamp_ns) - self.stamp_ns) * 1e-9)
        span = gap_s + self.predicted_s
        if span > config.link_max_gap_s or self.frame_dt_s <= 0:
            return None
        lim = config.limits()
        T = self.T_odom_sensor @ _scale_motion(self.delta, gap_s / self.frame_dt_s)
        sig_m = 0.1 + config.link_speed_sigma_mps * span + lim.max_accel_mps2 / 6.0 * span**2
        sig_rad = 0.01 + lim.max_rotation_rate_radps / 3.0 * span
        return OdometryLink(T, np.array([sig_rad] * 3 + [sig_m] * 3), float(span))


@dataclass
class OdometryResult:
    """What :meth:`Odometry.register` returns for one scan.

    T_odom_sensor: (4, 4) corrected chain pose of the scan (at its stamp).
    points: (N, 3) deskewed, range-filtered scan points in the sensor frame.
    new_segment: True when this scan starts a new odometry frame (first scan, or a
        restart); T_odom_sensor then is the new frame's origin.
    failure: why the previous chain was abandoned: "lost" (the scans contradict
        continuous motion for longer than max_unfit_s: unlinked) or "diverged" (predictions for too long:
        ``link`` set), or "".
    step_m: distance travelled since the previous scan (0 on a new segment).
    confidence: "icp" (registered), "retried" (registered again from the prediction
        after an implausible increment), "predicted" (the prediction taken: low
        confidence) or "unfit" (the scan fits nowhere; the prediction taken, the scan
        kept out of the local map and of the sub-maps).
    implausible: why the first registration was implausible ("speed", "rotation",
        "accel"), or "".
    link: on a "diverged" restart, the motion model's link to the previous piece.
    """

    T_odom_sensor: np.ndarray
    points: np.ndarray
    new_segment: bool
    failure: str = ""
    step_m: float = 0.0
    confidence: str = "icp"
    implausible: str = ""
    link: OdometryLink | None = None


def _so3_log(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_rotvec()


def _so3_exp(w: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(w).as_matrix()


def _scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """exp(s * log(T)), with the translation scaled linearly (small motions)."""
    out = np.eye(4)
    out[:3, :3] = _so3_exp(s * _so3_log(T[:3, :3]))
    out[:3, 3] = s * T[:3, 3]
    return out


def deskew_points(
    points: np.ndarray, times_s: np.ndarray, delta: np.ndarray, frame_dt_s: float, reference_s: float = 0.0
) -> np.ndarray:
    """Move every point to the sensor pose at ``reference_s``.

    delta: (4, 4) sensor motion over one frame period ``frame_dt_s`` (pose of the
    next frame in the frame of the previous one), assumed constant in the sweep.
    A point measured at time t is seen from the pose exp(((t - reference_s) /
    frame_dt_s) log(delta)) relative to the reference pose.
    """
    if frame_dt_s <= 0:
        return points
    s = (np.asarray(times_s, dtype=np.float64) - reference_s) / frame_dt_s
    w = _so3_log(delta[:3, :3])
    if not np.any(w) and not np.any(delta[:3, 3]):
        return points
    R = Rotation.from_rotvec(s[:, None] * w[None, :])
    return R.apply(points) + s[:, None] * delta[:3, 3][None, :]


def fit_ground_normal(
    points: np.ndarray,
    up_prior: np.ndarray,
    *,
    min_radius_m: float = 3.0,
    max_radius_m: float = 25.0,
    max_tilt_deg: float = 10.0,
    min_inliers: int = 100,
    max_points: int = 20000,
) -> np.ndarray | None:
    """Unit normal (pointing up, sensor frame) of the ground plane under the sensor, or None.

    Points in a horizontal ring around the sensor are projected on the prior up
    direction; the lowest band is fitted by least squares, twice with a
    narrowing band (on at most ``max_points`` points, strided). None when too few points
    support a plane or it tilts more than ``max_tilt_deg`` from the prior.
    """
    up = up_prior / np.linalg.norm(up_prior)
    if len(points) > max_points:
        points = points[:: int(np.ceil(len(points) / max_points))]
    h = points @ up
    horiz = np.linalg.norm(points - h[:, None] * up[None, :], axis=1)
    ring = (horiz >= min_radius_m) & (horiz <= max_radius_m)
    P = points[ring]
    if len(P) < min_inliers:
        return None
    n = up
    d = float(np.percentile(P @ n, 10.0))
    for band in (0.4, 0.15):
        r = P @ n - d
        sel = P[np.abs(r) < band]
        if len(sel) < min_inliers:
            return None
        c = sel.mean(axis=0)
        _, _, vt = np.linalg.svd(sel - c, full_matrices=False)
        n = vt[2]
        if n @ up < 0:
            n = -n
        d = float(c @ n)
    if np.degrees(np.arccos(np.clip(n @ up, -1.0, 1.0))) > max_tilt_deg:
        return None
    return n


def _tilt_correction(up_meas_s: np.ndarray, up_pred_s: np.ndarray, gain: float) -> np.ndarray:
    """Rotation Q (sensor frame) with Q up_meas = up_pred when gain = 1, a fraction of it otherwise."""
    a = up_meas_s / np.linalg.norm(up_meas_s)
    b = up_pred_s / np.linalg.norm(up_pred_s)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    angle = np.arctan2(s, float(a @ b))
    return _so3_exp(axis / s * angle * gain)


@dataclass
class _ImuWindow:
    stamps_ns: deque = field(default_factory=lambda: deque(maxlen=4000))
    accel: deque = field(default_factory=lambda: deque(maxlen=4000))
    gyro: deque = field(default_factory=lambda: deque(maxlen=4000))

    def rotation_between(self, t0_ns: int, t1_ns: int, bias: np.ndarray) -> np.ndarray | None:
        """Gyro-integrated rotation (sensor frame at t0 -> at t1), or None without samples."""
        if not self.stamps_ns:
            return None
        st = np.fromiter(self.stamps_ns, dtype=np.int64, count=len(self.stamps_ns))
        i0, i1 = np.searchsorted(st, t0_ns, side="right"), np.searchsorted(st, t1_ns, side="right")
        if i1 <= i0 or i0 == 0 and st[0] > t0_ns + int(0.05e9):
            return None  # no samples in the interval, or the window starts after t0
        # sample k holds the rate over (st[k-1], st[k]]; the interval's ends are clipped
        edges = np.r_[t0_ns, st[i0:i1], t1_ns].astype(np.float64)
        gyro = np.asarray(self.gyro)
        rates = gyro[np.r_[np.arange(i0, i1), min(i1, len(st) - 1)]] - bias
        steps = Rotation.from_rotvec(rates * (np.diff(edges) * 1e-9)[:, None]).as_matrix()
        R = np.eye(3)
        for dR in steps:
            R = R @ dR
        return R

    def median_between(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        if not self.stamps_ns:
            return None
        st = np.fromiter(self.stamps_ns, dtype=np.int64, count=len(self.stamps_ns))
        sel = (st > t0_ns) & (st <= t1_ns)
        if not sel.any():
            return None
        acc = np.asarray(self.accel)[sel]
        gyr = np.asarray(self.gyro)[sel]
        return np.median(acc, axis=0), np.median(gyr, axis=0)  # robust to single bad samples

    def drop_before(self, t_ns: int) -> None:
        while self.stamps_ns and self.stamps_ns[0] <= t_ns:
            self.stamps_ns.popleft()
            self.accel.popleft()
            self.gyro.popleft()


class Odometry:
    """KISS-ICP front end with deskewing, tilt correction and failure detection.

    Drive it one message at a time: :meth:`add_imu` for each IMU sample (any
    order relative to scans, as long as a scan's samples arrive before it or
    with it), :meth:`register` for each scan in stamp order.
    """

    def __init__(self, config: OdometryConfig | None = None, gravity: GravityConfig | None = None):
        self.config = config or OdometryConfig()
        self.gravity = gravity or GravityConfig()
        self.config.validate()
        self.gravity.validate()
        self._imu = _ImuWindow()
        rpy = self.gravity.imu_rotation_rpy_deg
        self._R_sensor_imu = Rotation.from_euler("xyz", rpy, degrees=True).as_matrix() if any(rpy) else None
        self._last_imu_ns: int | None = None
        self.T_odom_sensor = np.eye(4)
        self.limits = self.config.limits()
        self.stats: dict[str, int] = {"gyro_tilts": 0, "imu_corrections": 0, "ground_corrections": 0, "failures": 0,
                                      "implausible": 0, "retried": 0, "predicted": 0}
        self.gyro_bias_radps = np.zeros(3)  # estimated by the tilt loop; a property of the IMU, kept over resets
        self._reset_state()

    # ------------------------------------------------------------------ state
    def _new_kiss(self) -> KissICP:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        c = self.config
        kc = KISSConfig()
        kc.data.max_range = c.max_range_m
        kc.data.min_range = c.min_range_m
        kc.data.deskew = False  # done here, referred to the stamp
        kc.mapping.voxel_size = c.voxel_size_m
        kc.mapping.max_points_per_voxel = c.max_points_per_voxel
        kc.registration.max_num_iterations = c.max_num_iterations
        kc.registration.convergence_criterion = c.convergence_criterion
        kc.registration.max_num_threads = c.max_num_threads
        kc.adaptive_threshold.initial_threshold = c.initial_threshold_m
        kc.adaptive_threshold.min_motion_th = c.min_motion_th_m
        return KissICP(kc)

    def _reset_state(self) -> None:
        self._kiss: KissICP = self._new_kiss()
        self._kiss_prev = np.eye(4)
        self._prev_stamp_ns: int | None = None
        self._frame_dt_s: float | None = None  # the scan period, a running mean of the intervals [s]
        # the interval [s] that KISS-ICP's last_delta and the chain's last increment span: the
        # last one, which a live agent's shedding or a lost scan makes irregular
        self._delta_dt_s: float | None = None
        self._num_frames = 0
        self._prev_speed = 0.0
        self._ground_ref_odom: np.ndarray | None = None
        self._imu_count = 0
        self._speeds: deque = deque(maxlen=10)  # (t_s, speed) of the last scans
        self._chain = np.eye(4)  # corrected pose of the last scan's mid-sweep frame
        self._chain_delta = np.eye(4)  # the chain's last increment (mid-sweep frames)
        self._predicted_s = 0.0  # time on predictions in a row
        self._unfit_s = 0.0  # time of scans in a row that fit the local map nowhere
        self._fit_tree: tuple[int, Any] | None = None  # this scan's KD-tree of the local map

    def reset(self) -> None:
        """Forget the odometry (a new odometry frame starts with the next scan)."""
        self._reset_state()
        self.T_odom_sensor = np.eye(4)

    def motion_state(self) -> MotionState | None:
        """The chain's last scan, for a link to the piece after a restart (None before
        two scans: no velocity yet)."""
        if self._num_frames < 2 or self._prev_stamp_ns is None or not self._delta_dt_s:
            return None
        return MotionState(self._prev_stamp_ns, self.T_odom_sensor.copy(), self._chain_delta.copy(),
                           float(self._delta_dt_s), self._predicted_s)

    # ------------------------------------------------------------------ inputs
    def add_imu(self, sample: ImuSample) -> None:
        """Buffer one IMU sample (in the IMU frame; see ``gravity.imu_rotation_rpy_deg``)."""
        acc = np.asarray(sample.linear_acceleration, dtype=np.float64).reshape(3)
        gyr = np.asarray(sample.angular_velocity, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
            return
        if self._R_sensor_imu is not None:
            acc, gyr = self._R_sensor_imu @ acc, self._R_sensor_imu @ gyr
        self._imu.stamps_ns.append(int(sample.stamp_ns))
        self._imu.accel.append(acc)
        self._imu.gyro.append(gyr)
        self._last_imu_ns = int(sample.stamp_ns)

    def _imu_active(self, stamp_ns: int) -> bool:
        mode = self.gravity.mode
        if mode == "imu":
            return True
        if mode != "auto" or self._last_imu_ns is None:
            return False
        # IMU samples ahead of the scan are fine (a node that lags behind its sensors
        # still has them buffered); only an IMU that went silent counts as absent.
        return self._last_imu_ns >= stamp_ns - self.gravity.imu_max_age_s * 1e9

    def register(self, scan: Scan) -> OdometryResult:
        """Register one scan (stamps strictly increasing; the agent checks them)."""
        c = self.config
        stamp = int(scan.stamp_ns)
        points = np.asarray(scan.points, dtype=np.float64)
        dt = None if self._prev_stamp_ns is None else (stamp - self._prev_stamp_ns) * 1e-9
        period = self._frame_dt_s or dt
        kiss = self._kiss
        # Constant-velocity prediction scaled to the actual interval (shed or lost scans):
        # the ratio is to the interval the last increment spans, not to the mean period,
        # which lags behind irregular intervals, and the deskew below takes the scaled
        # increment over dt. Within 20 % (a regular sensor's jitter) both stay as they were.
        if dt is not None and self._delta_dt_s and self._num_frames >= 2:
            ratio = dt / self._delta_dt_s
            if abs(ratio - 1.0) > 0.2:
                kiss.last_delta = _scale_motion(kiss.last_delta, ratio)
                period = dt
        # Deskew to the middle of the sweep: registration errors of the motion used
        # for deskewing then cancel to first order (referring to the sweep's start
        # feeds them back into the next scan's motion), and undeskewed first scans
        # agree with deskewed later ones. The pose is moved to the stamp afterwards.
        offset_s = 0.0
        times = scan.times_s
        if c.deskew and times is not None and len(times) == len(points) and len(times):
            t_mid = 0.5 * (float(np.min(times)) + float(np.max(times)))
            offset_s = c.deskew_reference_s - t_mid
            if self._num_frames >= 2 and period:
                points = deskew_points(points, times, kiss.last_delta, period, t_mid)
        frame = kiss.preprocessor.preprocess(points, np.empty(0), kiss.last_delta)  # range crop only
        source, frame_down = kiss.voxelize(frame)
        sigma = kiss.adaptive_threshold.get_threshold()
        guess = kiss.last_pose @ kiss.last_delta
        T_kiss = kiss.registration.align_points_to_map(points=source, voxel_map=kiss.local_map,
                                                       initial_guess=guess, max_correspondance_distance=3 * sigma,
                                                       kernel=sigma)
        implausible = self._implausible(T_kiss, dt)
        confidence = "icp"
        if implausible:
            self.stats["implausible"] += 1
            if not c.keep_chain:
                return self._restart(scan, implausible, implausible)
            T_kiss, confidence, lost = self._recover(source, guess, T_kiss, stamp, dt)
            if lost:
                return self._restart(scan, lost, implausible)
        elif self._unfit_s > 0 and self._fitness(source, [T_kiss])[0] < c.min_fitness:
            # after an unfit scan a plausible registration is not enough: it must fit again
            confidence, T_kiss = "unfit", self._prediction(guess, stamp)
            self.stats["unfit"] = self.stats.get("unfit", 0) + 1
        if confidence not in ("predicted", "unfit") and c.degeneracy_ratio > 0 and self._num_frames >= 2:
            T_kiss = self._remap_degenerate(source, T_kiss, self._prediction(guess, stamp))
        if confidence == "unfit":
            self._unfit_s += dt or 0.0
            if self._unfit_s > c.max_unfit_s:  # the data stays elsewhere: a jump, not a transient
                return self._restart(scan, "lost", implausible)
        else:
            self._unfit_s = 0.0
        if confidence in ("predicted", "unfit"):
            if self._predicted_s + (dt or 0.0) > c.max_predicted_s:  # (link_to adds this scan's interval)
                return self._restart(scan, "diverged", implausible)
            self._predicted_s += dt or 0.0
        else:
            self._predicted_s = 0.0
            kiss.adaptive_threshold.update_model_deviation(np.linalg.inv(guess) @ T_kiss)
        if confidence != "unfit":  # a scan that fits nowhere stays out of the local map
            kiss.local_map.update(frame_down, T_kiss)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ T_kiss
        kiss.last_pose = T_kiss
        delta = np.linalg.inv(self._kiss_prev) @ T_kiss
        if dt is not None and dt > 0:
            self._prev_speed = float(np.linalg.norm(delta[:3, 3])) / dt

        new_segment = self._num_frames == 0
        if new_segment:
            T = np.eye(4)
            step = 0.0
        else:
            T_prev = self._chain
            t = delta[:3, 3]
            if c.ground_vehicle_motion:
                t = t - t[2] * np.array([0.0, 0.0, 1.0])
            T = np.eye(4)
            T[:3, :3] = T_prev[:3, :3] @ delta[:3, :3]
            T[:3, 3] = T_prev[:3, 3] + T_prev[:3, :3] @ t
            step = float(np.linalg.norm(t))
        T = self._correct_tilt(T, frame, stamp, dt, delta, step, new_segment, int(round(-offset_s * 1e9)))
        self._chain_delta = inv_T(self._chain) @ T if not new_segment else np.eye(4)
        self._chain = T
        # from the mid-sweep frame to the stamp's frame
        if offset_s != 0.0 and period:
            motion = delta if not new_segment else np.eye(4)
            O = _scale_motion(motion, offset_s / (dt if dt else period))
            T_stamp = T @ O
            frame = transform_points(inv_T(O), frame)
        else:
            T_stamp = T

        if dt is not None and dt > 0:
            self._frame_dt_s = dt if self._frame_dt_s is None else 0.8 * self._frame_dt_s + 0.2 * dt
            self._delta_dt_s = dt
        self._kiss_prev = T_kiss.copy()
        self._prev_stamp_ns = stamp
        self._num_frames += 1
        self.T_odom_sensor = T_stamp
        self._imu.drop_before(stamp - int(2e9))
        return OdometryResult(T_odom_sensor=T_stamp.copy(), points=frame, new_segment=new_segment, step_m=step,
                              confidence=confidence, implausible=implausible)

    # ------------------------------------------------------------------ plausibility
    def _implausible(self, T_kiss: np.ndarray, dt: float | None) -> str:
        """Why KISS-ICP's pose T_kiss is an increment the vehicle cannot make, or ""."""
        if dt is None or dt <= 0:
            return ""
        lim = self.limits
        delta = np.linalg.inv(self._kiss_prev) @ T_kiss
        speed = float(np.linalg.norm(delta[:3, 3])) / dt
        if speed > lim.max_speed_mps:
            return "speed"
        if float(np.linalg.norm(_so3_log(delta[:3, :3]))) / dt > lim.max_rotation_rate_radps:
            return "rotation"
        accel_limit_mps = lim.max_accel_mps2 * dt + self.config.accel_slack_mps
        if self._num_frames >= 10 and abs(speed - self._prev_speed) > accel_limit_mps:
            return "accel"
        return ""

    def _prediction(self, guess: np.ndarray, stamp: int) -> np.ndarray:
        """KISS-ICP pose predicted for this scan: constant velocity, the rotation the
        gyro's where it has samples of the interval."""
        if self._prev_stamp_ns is None or not self._imu_active(stamp):
            return guess
        dR = self._imu.rotation_between(self._prev_stamp_ns, stamp, self.gyro_bias_radps)
        if dR is None:
            return guess
        out = guess.copy()
        out[:3, :3] = self._kiss.last_pose[:3, :3] @ dR
        return out

    def _remap_degenerate(self, source: np.ndarray, T_icp: np.ndarray, T_pred: np.ndarray) -> np.ndarray:
        """ICP's pose with its translation along a degenerate direction taken from the prediction."""
        from scipy.spatial import cKDTree

        if len(source) < 50:
            return T_icp
        pts = source[:: max(1, len(source) // 1500)]  # the information's direction, not its size: 1500 suffice
        _, nn = cKDTree(source).query(pts, k=8)
        nb = source[nn]  # (N, 8, 3)
        d = nb - nb.mean(axis=1, keepdims=True)
        w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d))
        planar = w[:, 0] < 0.1 * w[:, 1]  # a surface, not a line or a blob
        normals = v[planar, :, 0]  # (M, 3), sensor frame
        if len(normals) < 30:
            return T_icp
        lam, vec = np.linalg.eigh(normals.T @ normals)
        if lam[0] >= self.config.degeneracy_ratio * lam[1]:
            return T_icp
        self.stats["degenerate"] = self.stats.get("degenerate", 0) + 1
        axis = T_icp[:3, :3] @ vec[:, 0]  # the weak axis, from the sensor frame into KISS-ICP's map frame
        out = T_icp.copy()
        out[:3, 3] += axis * float(axis @ (T_pred[:3, 3] - T_icp[:3, 3]))
        return out

    def _fitness(self, source: np.ndarray, poses: list[np.ndarray]) -> list[float]:
        """Share of the scan's points (sensor frame) within fitness_radius_m of a
        local-map point, for each pose. Only points 0.5 m or more above the scan's
        lowest tenth count: the ground fits anywhere on a street and would hide a jump."""
        from scipy.spatial import cKDTree

        if len(source):
            source = source[source[:, 2] > np.percentile(source[:, 2], 10.0) + 0.5]
        key = self._num_frames  # the local map changes once per scan (and the tree goes on a reset)
        if self._fit_tree is None or self._fit_tree[0] != key:
            cloud = np.asarray(self._kiss.local_map.point_cloud())
            self._fit_tree = (key, cKDTree(cloud) if len(cloud) else None)
        tree = self._fit_tree[1]
        if tree is None or len(source) == 0:
            return [0.0 for _ in poses]
        r = self.config.fitness_radius_m
        return [float(np.mean(tree.query(transform_points(T, source), distance_upper_bound=r)[0] <= r))
                for T in poses]

    def _recover(self, source: np.ndarray, guess: np.ndarray, T_icp: np.ndarray, stamp: int,
                 dt: float | None) -> tuple[np.ndarray, str, str]:
        """After an implausible registration: (KISS pose, confidence, "" or "lost")."""
        c = self.config
        pred = self._prediction(guess, stamp)
        tight = min(c.retry_max_correspondence_m, 3 * self._kiss.adaptive_threshold.get_threshold())
        T_retry = self._kiss.registration.align_points_to_map(
            points=source, voxel_map=self._kiss.local_map, initial_guess=pred,
            max_correspondance_distance=tight, kernel=tight / 3.0)
        retry_ok = not self._implausible(T_retry, dt)
        T_keep = T_retry if retry_ok else pred
        fit_keep, fit_icp = self._fitness(source, [T_keep, T_icp])
        if fit_keep >= c.min_fitness and fit_keep >= c.keep_fitness_ratio * fit_icp:
            self.stats["retried" if retry_ok else "predicted"] += 1
            return T_keep, "retried" if retry_ok else "predicted", ""
        if fit_icp >= c.min_fitness:  # the data supports ICP's increment: a real motion beyond the limits
            self.stats["beyond_limits"] = self.stats.get("beyond_limits", 0) + 1
            return T_icp, "icp", ""
        T_turn, fit_turn = self._yaw_search(source, pred)
        if fit_turn >= c.min_fitness:  # a turn faster than the motion model's
            self.stats["yaw_recovered"] = self.stats.get("yaw_recovered", 0) + 1
            return T_turn, "retried", ""
        log.warning("odometry: scan at stamp %d fits nowhere near the prediction (fitness %.2f, %.2f at ICP's "
                    "answer, %.2f turned): predicted, kept out of the map", stamp, fit_keep, fit_icp, fit_turn)
        self.stats["unfit"] = self.stats.get("unfit", 0) + 1
        return pred, "unfit", ""

    def _yaw_search(self, source: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, float]:
        """The best of tight registrations from the prediction turned about the sensor's z
        axis by +-0.15 .. +-0.6 rad (a turn of up to 6 rad/s at 10 Hz that neither the
        constant-velocity model nor ICP's basin reaches), and its fitness."""
        c = self.config
        tight = max(c.retry_max_correspondence_m, 3 * self._kiss.adaptive_threshold.get_threshold())
        starts = []
        for yaw in (0.15, -0.15, 0.3, -0.3, 0.45, -0.45, 0.6, -0.6):
            T0 = pred.copy()
            T0[:3, :3] = pred[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix()
            starts.append(self._kiss.registration.align_points_to_map(
                points=source, voxel_map=self._kiss.local_map, initial_guess=T0,
                max_correspondance_distance=tight, kernel=tight / 3.0))
        fits = self._fitness(source, starts)
        best = int(np.argmax(fits))
        return starts[best], fits[best]

    def _restart(self, scan: Scan, failure: str, implausible: str) -> OdometryResult:
        """Restart KISS-ICP on this scan; a "diverged" chain is linked to the new one."""
        state = self.motion_state() if failure == "diverged" else None
        self.stats["failures"] += 1
        log.warning("odometry %s at stamp %d: restarting KISS-ICP%s", failure, int(scan.stamp_ns),
                    " (linked)" if state is not None else "")
        self.reset()
        res = self.register(scan)
        res.failure, res.implausible = failure, implausible
        if state is not None:
            # the predicted scans since the last registration already count in state.predicted_s
            res.link = state.link_to(int(scan.stamp_ns), self.config)
        return res

    # ------------------------------------------------------------------ gravity
    def _gyro_tilt(self, T: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray:
        """The chain's tilt propagated with the gyro instead of ICP; its heading stays ICP's.

        Sparse scans constrain roll and pitch poorly (a 16-beam KISS-ICP drifts by
        degrees per 100 m, and the accelerometer pull then lags behind by drift rate
        times its time constant); a gyro's tilt over one scan interval errs by its
        bias times 0.1 s. The accelerometer correction that follows bounds that drift.
        """
        dR = self._imu.rotation_between(t0_ns, t1_ns, self.gyro_bias_radps)
        if dR is None:
            return T
        R_gyro = self._chain[:3, :3] @ dR
        up_gyro_s = R_gyro.T @ np.array([0.0, 0.0, 1.0])  # world up, as the gyro says, in the sensor frame
        out = T.copy()
        out[:3, :3] = _tilt_correction(T[:3, :3] @ up_gyro_s, np.array([0.0, 0.0, 1.0]), 1.0) @ T[:3, :3]
        self.stats["gyro_tilts"] += 1
        return out

    def _correct_tilt(
        self,
        T: np.ndarray,
        frame: np.ndarray,
        stamp: int,
        dt: float | None,
        delta: np.ndarray,
        step: float,
        new_segment: bool,
        mid_offset_ns: int = 0,
    ) -> np.ndarray:
        g = self.gravity
        if g.mode == "none":
            return T
        if self._imu_active(stamp):
            t0 = self._prev_stamp_ns if self._prev_stamp_ns is not None else stamp - int(0.5e9)
            if g.imu_gyro_tilt and not new_segment:
                T = self._gyro_tilt(T, t0 + mid_offset_ns, stamp + mid_offset_ns)
            R = T[:3, :3]
            m = self._imu.median_between(t0, stamp)
            if m is None:
                return T
            f, w = m
            if dt is None or dt <= 0 or new_segment:
                return T  # no velocity yet: the vehicle's acceleration is unknown
            # vehicle acceleration in the sensor frame: centripetal w x v, plus the
            # along-track speed change, the slope of a line fitted to the last second
            # of odometry speeds (differencing consecutive ICP speeds is far too noisy);
            # no correction until five speeds are known
            v = delta[:3, 3] / dt
            speed = float(np.linalg.norm(v))
            self._speeds.append((stamp * 1e-9, speed))
            if len(self._speeds) < 5:
                return T
            ts, sp = np.array(self._speeds).T
            ts = ts - ts.mean()
            a = np.cross(w, v)
            if speed > 0.5:
                a = a + float(ts @ (sp - sp.mean()) / (ts @ ts)) * v / speed
            up = f - a
            if abs(np.linalg.norm(up) - GRAVITY_MPS2) > g.imu_accel_gate_mps2:
                return T  # a bump, hard braking or a bad sample
            if np.linalg.norm(w) > g.imu_gyro_gate_radps:
                return T
            # complementary filter in the odometry frame: the measured up direction
            # (noisy: suspension, vibration; zero-mean in the odometry frame) pulls the
            # chain's tilt by dt / time constant per scan; a segment's first corrections
            # use a running mean (gain 1/(k + w0): the start frame weighs w0 intervals),
            # so its frame becomes gravity-aligned fast without trusting one noisy interval
            self._imu_count += 1
            gain = max(min(1.0, dt / g.imu_time_constant_s), 1.0 / (self._imu_count + g.imu_initial_weight))
            err_odom = _so3_log(_tilt_correction(R @ up, np.array([0.0, 0.0, 1.0]), 1.0))
            out = T.copy()
            out[:3, :3] = _so3_exp(gain * err_odom) @ R
            if g.imu_gyro_tilt and gain <= dt / g.imu_time_constant_s:
                # integral term (a PI loop, critically damped): the persistent part of
                # the error is the gyro's bias, which the tilt propagation then removes
                self.gyro_bias_radps -= (R.T @ err_odom) * dt / (4.0 * g.imu_time_constant_s**2)
            self.stats["imu_corrections"] += 1
            return out
        if g.mode == "imu":
            return T
        R = T[:3, :3]
        # ground-vehicle constraint (level terrain on average)
        n = fit_ground_normal(
            frame,
            R.T @ self._ground_ref_odom if self._ground_ref_odom is not None else np.array([0.0, 0.0, 1.0]),
            min_radius_m=g.ground_min_radius_m,
            max_radius_m=g.ground_max_radius_m,
            max_tilt_deg=g.ground_max_tilt_deg,
        )
        if n is None:
            return T
        if self._ground_ref_odom is None:
            self._ground_ref_odom = R @ n
            return T
        gain = min(1.0, step / g.ground_distance_constant_m)
        if gain <= 0:
            return T
        Q = _tilt_correction(n, R.T @ self._ground_ref_odom, gain)
        self.stats["ground_corrections"] += 1
        out = T.copy()
        out[:3, :3] = R @ Q
        return out
