"""Data records passed between the stages of the data flow.

Names carry frames and units: ``T_odom_keyframe`` maps keyframe-frame points
into the odometry frame; ``stamp_ns`` is nanoseconds since the epoch of the
sensor's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Scan", "ImuSample", "Keyframe", "SegmentLink"]


@dataclass
class Scan:
    """One LiDAR sweep in the sensor frame.

    points: (N, 3) float64, sensor frame [m].
    times_s: (N,) float64 seconds since the sweep's first point, or None.
    stamp_ns: the sweep's header stamp.
    """

    stamp_ns: int
    points: np.ndarray
    times_s: np.ndarray | None = None
    intensity: np.ndarray | None = None


@dataclass
class ImuSample:
    """One IMU reading in the IMU frame (taken equal to the LiDAR frame unless
    ``gravity.imu_rotation_rpy_deg`` of the agent's config says otherwise).

    linear_acceleration: (3,) specific force [m/s^2] (reads +9.81 up at rest).
    angular_velocity: (3,) [rad/s].
    orientation_xyzw: (4,) or None when the IMU gives none.
    """

    stamp_ns: int
    linear_acceleration: np.ndarray
    angular_velocity: np.ndarray
    orientation_xyzw: np.ndarray | None = None


@dataclass
class SegmentLink:
    """A segment continues another one of the same recording after an odometry restart.

    from_segment: the previous piece (same agent).
    T_prev_odom: (4, 4) pose of this segment's odometry frame in from_segment's,
        predicted by the agent's motion model across the restart.
    sigmas: (6,) std-devs of that pose [rx, ry, rz (rad), x, y, z (m)], in this
        segment's frame (GTSAM Pose3 tangent order): the motion model's covariance,
        diagonal. The server adds it as a weak between-factor and keeps the two
        pieces in one cluster unless the evidence contradicts it.
    """

    from_segment: str
    T_prev_odom: np.ndarray
    sigmas: np.ndarray


@dataclass
class Keyframe:
    """One keyframe of a segment, as the agent sends it and the server stores it.

    index: 0-based, consecutive within the segment.
    T_odom_keyframe: (4, 4) keyframe (sensor) pose in the segment's odometry frame.
    distance_m: path length from the segment's start to this keyframe.
    descriptor: (dim,) float32, unit length, of model ``model``.
    yaw_hint_rad: the sub-map's principal direction in the keyframe frame, or NaN.
    submap: (M, 3) float32 downsampled sub-map in the keyframe frame, or None
        when it is not (or no longer) held.
    link: on the first keyframe the agent sends of a segment that continues
        another after an odometry restart, the link to it; else None.
    """

    segment_id: str
    index: int
    stamp_ns: int
    T_odom_keyframe: np.ndarray
    distance_m: float
    descriptor: np.ndarray
    model: str
    yaw_hint_rad: float = float("nan")
    submap: np.ndarray | None = field(default=None, repr=False)
    link: SegmentLink | None = None
