"""All message <-> numpy conversions of the nodes, in one place.

PointCloud2 decoding itself lives in automerge_core.io.pointcloud (duck-typed,
shared with the offline bag reader); this module only builds and takes apart
ROS message objects.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, TransformStamped
from sensor_msgs.msg import Imu, PointCloud2, PointField

from automerge_core.geometry import T_to_xyz_quat, xyz_quat_to_T
from automerge_core.io.pointcloud import decode_pointcloud2, encode_pointcloud2
from automerge_core.link import segment_ids
from automerge_core.types import ImuSample, Keyframe, Scan, SegmentLink
from automerge_msgs.msg import SubmapDescriptor

__all__ = [
    "stamp_to_ns",
    "ns_to_stamp",
    "pose_to_T",
    "T_to_pose",
    "T_to_transform",
    "cloud_to_scan",
    "points_to_cloud",
    "imu_to_sample",
    "keyframe_to_msg",
    "descriptor_fields",
    "check_agent_id",
    "msg_to_keyframe",
]

def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def pose_to_T(pose: Pose) -> np.ndarray:
    p, q = pose.position, pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=float)
    norm = np.linalg.norm(quat)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError("pose has an invalid quaternion")
    return xyz_quat_to_T(np.array([p.x, p.y, p.z]), quat / norm)


def T_to_transform(T: np.ndarray, parent_frame: str, child_frame: str, stamp: Time) -> TransformStamped:
    """(4, 4) pose of ``child_frame`` in ``parent_frame`` -> TransformStamped (for /tf)."""
    xyz, q = T_to_xyz_quat(T)
    tf = TransformStamped()
    tf.header.stamp, tf.header.frame_id, tf.child_frame_id = stamp, parent_frame, child_frame
    tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = (float(v) for v in xyz)
    r = tf.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return tf


def T_to_pose(T: np.ndarray) -> Pose:
    xyz, q = T_to_xyz_quat(T)
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in xyz)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
    return pose


def cloud_to_scan(msg: PointCloud2) -> Scan:
    """PointCloud2 -> Scan; raises automerge_core.errors.InputError when malformed."""
    cloud = decode_pointcloud2(msg)
    return Scan(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        points=cloud.points,
        times_s=cloud.times_s,
        intensity=cloud.intensity,
    )


def points_to_cloud(points: np.ndarray, frame_id: str, stamp_ns: int) -> PointCloud2:
    """(N, 3) points -> PointCloud2 with float32 x, y, z."""
    fields, point_step, data = encode_pointcloud2(points)
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.height, msg.width = 1, len(points)
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in fields]
    msg.is_bigendian = False
    msg.point_step = point_step
    msg.row_step = point_step * len(points)
    msg.data = data
    msg.is_dense = True
    return msg


def imu_to_sample(msg: Imu) -> ImuSample:
    a, w, q = msg.linear_acceleration, msg.angular_velocity, msg.orientation
    orientation = None
    # REP 145: covariance[0] == -1 marks "no orientation estimate".
    if msg.orientation_covariance[0] != -1.0 and (q.x or q.y or q.z or q.w):
        orientation = np.array([q.x, q.y, q.z, q.w], dtype=float)
    return ImuSample(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        linear_acceleration=np.array([a.x, a.y, a.z], dtype=float),
        angular_velocity=np.array([w.x, w.y, w.z], dtype=float),
        orientation_xyzw=orientation,
    )


def keyframe_to_msg(kf: Keyframe, agent_id: str, odom_frame: str) -> SubmapDescriptor:
    msg = SubmapDescriptor()
    msg.header.stamp = ns_to_stamp(kf.stamp_ns)
    msg.header.frame_id = odom_frame
    msg.agent_id = agent_id
    msg.segment_id = kf.segment_id
    msg.keyframe_index = int(kf.index)
    msg.t_odom_keyframe = T_to_pose(kf.T_odom_keyframe)
    msg.distance_m = float(kf.distance_m)
    msg.model = kf.model
    msg.dim = int(kf.descriptor.shape[0])
    msg.descriptor = np.asarray(kf.descriptor, dtype=np.float32)
    msg.yaw_hint_rad = float(kf.yaw_hint_rad)
    if kf.link is not None:
        msg.link_from_segment = kf.link.from_segment
        msg.link_t_prev_odom.pose = T_to_pose(kf.link.T_prev_odom)
        msg.link_t_prev_odom.covariance = _link_covariance(np.asarray(kf.link.sigmas, dtype=np.float64))
    return msg


def _link_covariance(sigmas: np.ndarray) -> np.ndarray:
    """[rx ry rz x y z] std-devs -> the row-major 6x6 covariance of geometry_msgs/PoseWithCovariance
    ([x y z rx ry rz] order)."""
    return np.diag(np.r_[sigmas[3:], sigmas[:3]] ** 2).ravel()


def _link_of(msg: SubmapDescriptor) -> SegmentLink | None:
    if not msg.link_from_segment:
        return None
    cov = np.asarray(msg.link_t_prev_odom.covariance, dtype=np.float64).reshape(6, 6)
    var = np.diag(cov)
    if not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise ValueError("link covariance has a non-positive or non-finite variance")
    sig = np.sqrt(var)
    return SegmentLink(msg.link_from_segment, pose_to_T(msg.link_t_prev_odom.pose), np.r_[sig[3:], sig[:3]])


def descriptor_fields(msg: SubmapDescriptor) -> dict:
    """The wire fields automerge_core.link.auth.descriptor_tag signs, read from the message."""
    p, q = msg.t_odom_keyframe.position, msg.t_odom_keyframe.orientation
    return {"agent_id": msg.agent_id, "segment_id": msg.segment_id, "index": int(msg.keyframe_index),
            "stamp_ns": stamp_to_ns(msg.header.stamp), "pose": (p.x, p.y, p.z, q.x, q.y, q.z, q.w),
            "distance_m": msg.distance_m, "model": msg.model,
            "descriptor": np.asarray(msg.descriptor, dtype=np.float32), "yaw_hint_rad": msg.yaw_hint_rad,
            **_link_fields(msg)}


def _link_fields(msg: SubmapDescriptor) -> dict:
    if not msg.link_from_segment:
        return {}
    lp, lq = msg.link_t_prev_odom.pose.position, msg.link_t_prev_odom.pose.orientation
    return {"link_from_segment": msg.link_from_segment, "link_pose": (lp.x, lp.y, lp.z, lq.x, lq.y, lq.z, lq.w),
            "link_covariance": [float(v) for v in msg.link_t_prev_odom.covariance]}


def check_agent_id(agent_id: str) -> str:
    """``agent_id`` when it can name the agent's topics (/<agent_id>/automerge/...); else ValueError
    (automerge_core.link.segment_ids.InvalidIdError). The server answers an agent on those
    topics: an id that makes no valid ROS name once made create_publisher raise inside its timer."""
    return segment_ids.check_agent_id(agent_id, ros_name=True)


def msg_to_keyframe(msg: SubmapDescriptor) -> Keyframe:
    """SubmapDescriptor -> Keyframe; raises ValueError when the content is inconsistent
    (including an agent id that cannot name the agent's topics, see check_agent_id)."""
    check_agent_id(msg.agent_id)
    descriptor = np.asarray(msg.descriptor, dtype=np.float32)
    if descriptor.shape != (int(msg.dim),):
        raise ValueError(f"descriptor has {descriptor.shape[0]} values, dim says {msg.dim}")
    if not math.isfinite(msg.distance_m):
        raise ValueError("distance_m is not finite")
    return Keyframe(
        segment_id=msg.segment_id,
        index=int(msg.keyframe_index),
        stamp_ns=stamp_to_ns(msg.header.stamp),
        T_odom_keyframe=pose_to_T(msg.t_odom_keyframe),
        distance_m=float(msg.distance_m),
        descriptor=descriptor,
        model=msg.model,
        yaw_hint_rad=float(msg.yaw_hint_rad),
        link=_link_of(msg),
    )
