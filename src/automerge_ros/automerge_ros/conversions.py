"""All message <-> numpy conversions of the nodes, in one place.

PointCloud2 decoding itself lives in automerge_core.io.pointcloud (duck-typed,
shared with the offline bag reader), and the compact wire format of descriptors and
geometry in automerge_core.link.wire; this module only builds and takes apart ROS
message objects.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseWithCovariance, TransformStamped
from sensor_msgs.msg import Imu, PointCloud2, PointField

from automerge_core.geometry import T_to_xyz_quat, xyz_quat_to_T
from automerge_core.io.pointcloud import decode_pointcloud2, encode_pointcloud2
from automerge_core.link import segment_ids
from automerge_core.link.validate import KeyframeLimits
from automerge_core.link.wire import (
    DESCRIPTOR_FLOAT32,
    GEOMETRY_POINTCLOUD2,
    WireConfig,
    decode_descriptor,
    encode_descriptor,
    pack_geometry,
    unpack_geometry,
)
from automerge_core.types import ImuSample, Keyframe, Scan, SegmentLink
from automerge_msgs.msg import KeyframeGeometry, SubmapDescriptor

_LIMITS = KeyframeLimits()  # the server's defaults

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
    "geometry_to_msg",
    "msg_to_geometry",
    "serialized_size",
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


def keyframe_to_msg(kf: Keyframe, agent_id: str, odom_frame: str,
                    descriptor_encoding: str = "float32") -> SubmapDescriptor:
    """Keyframe -> SubmapDescriptor with its descriptor in ``descriptor_encoding``
    (automerge_core.link.wire: "float32", the format before encodings, "float16", "int8", "int4")."""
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
    code, values, payload = encode_descriptor(kf.descriptor, descriptor_encoding)
    msg.descriptor_encoding, msg.descriptor, msg.descriptor_payload = code, values, payload
    msg.yaw_hint_rad = float(kf.yaw_hint_rad)
    if kf.link is not None:
        msg.link_from_segment = kf.link.from_segment
        link = PoseWithCovariance()
        link.pose = T_to_pose(kf.link.T_prev_odom)
        link.covariance = _link_covariance(np.asarray(kf.link.sigmas, dtype=np.float64))
        msg.link_t_prev_odom = [link]
    return msg


def _link_covariance(sigmas: np.ndarray) -> np.ndarray:
    """[rx ry rz x y z] std-devs -> the row-major 6x6 covariance of geometry_msgs/PoseWithCovariance
    ([x y z rx ry rz] order)."""
    return np.diag(np.r_[sigmas[3:], sigmas[:3]] ** 2).ravel()


def _link_pose_of(msg: SubmapDescriptor) -> PoseWithCovariance:
    """The one PoseWithCovariance of a message whose link_from_segment is set; ValueError without it."""
    if len(msg.link_t_prev_odom) != 1:
        raise ValueError(f"segment link from {msg.link_from_segment!r} without its pose (link_t_prev_odom is empty)")
    return msg.link_t_prev_odom[0]


def _link_of(msg: SubmapDescriptor) -> SegmentLink | None:
    if not msg.link_from_segment:
        return None
    link = _link_pose_of(msg)
    cov = np.asarray(link.covariance, dtype=np.float64).reshape(6, 6)
    var = np.diag(cov)
    if not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise ValueError("link covariance has a non-positive or non-finite variance")
    sig = np.sqrt(var)
    return SegmentLink(msg.link_from_segment, pose_to_T(link.pose), np.r_[sig[3:], sig[:3]])


def descriptor_fields(msg: SubmapDescriptor) -> dict:
    """The wire fields automerge_core.link.auth.descriptor_tag signs, read from the message."""
    p, q = msg.t_odom_keyframe.position, msg.t_odom_keyframe.orientation
    return {"agent_id": msg.agent_id, "segment_id": msg.segment_id, "index": int(msg.keyframe_index),
            "stamp_ns": stamp_to_ns(msg.header.stamp), "pose": (p.x, p.y, p.z, q.x, q.y, q.z, q.w),
            "distance_m": msg.distance_m, "model": msg.model,
            "descriptor": np.asarray(msg.descriptor, dtype=np.float32), "yaw_hint_rad": msg.yaw_hint_rad,
            **_link_fields(msg), **_wire_fields(msg)}


def _wire_fields(msg: SubmapDescriptor) -> dict:
    """The descriptor's encoding and payload, for a compact descriptor only: a float32 one
    signs as before encodings existed."""
    if msg.descriptor_encoding == DESCRIPTOR_FLOAT32 and not len(msg.descriptor_payload):
        return {}
    return {"descriptor_encoding": int(msg.descriptor_encoding), "descriptor_payload": bytes(msg.descriptor_payload)}


def _link_fields(msg: SubmapDescriptor) -> dict:
    if not msg.link_from_segment:
        return {}
    link = _link_pose_of(msg)
    lp, lq = link.pose.position, link.pose.orientation
    return {"link_from_segment": msg.link_from_segment, "link_pose": (lp.x, lp.y, lp.z, lq.x, lq.y, lq.z, lq.w),
            "link_covariance": [float(v) for v in link.covariance]}


def check_agent_id(agent_id: str) -> str:
    """``agent_id`` when it can name the agent's topics (/<agent_id>/automerge/...); else ValueError
    (automerge_core.link.segment_ids.InvalidIdError). The server answers an agent on those
    topics: an id that makes no valid ROS name once made create_publisher raise inside its timer."""
    return segment_ids.check_agent_id(agent_id, ros_name=True)


def msg_to_keyframe(msg: SubmapDescriptor, limits: KeyframeLimits = _LIMITS) -> Keyframe:
    """SubmapDescriptor (any descriptor encoding) -> Keyframe with a float32 descriptor; raises
    ValueError when the content is inconsistent (including an agent id that cannot name the
    agent's topics, see check_agent_id), automerge_core.link.validate.Rejection when a compact
    descriptor does not decode (its reason: bad_encoding, bad_payload, ...)."""
    check_agent_id(msg.agent_id)
    descriptor = decode_descriptor(msg.descriptor_encoding, msg.descriptor, msg.descriptor_payload, msg.dim, limits)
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


def geometry_to_msg(points: np.ndarray, agent_id: str, segment_id: str, index: int, stamp_ns: int,
                    frame_id: str, wire: WireConfig | None = None) -> KeyframeGeometry:
    """A keyframe's sub-map [m, keyframe frame] -> KeyframeGeometry in ``wire``'s geometry
    encoding (None: PointCloud2, the format before encodings; a sub-map the compact encoding
    cannot hold goes as PointCloud2 too, see automerge_core.link.wire.pack_geometry)."""
    out = KeyframeGeometry()
    out.header.stamp = ns_to_stamp(stamp_ns)
    out.header.frame_id = frame_id
    out.agent_id, out.segment_id, out.keyframe_index = agent_id, segment_id, int(index)
    code, payload = pack_geometry(points, wire) if wire is not None else (GEOMETRY_POINTCLOUD2, b"")
    out.encoding = code
    if code == GEOMETRY_POINTCLOUD2:
        out.points = points_to_cloud(points, frame_id, stamp_ns)
    else:
        out.points.header = out.header  # an empty cloud: width 0, no fields, no data
        out.payload = payload
    return out


def msg_to_geometry(msg: KeyframeGeometry, limits: KeyframeLimits = _LIMITS) -> np.ndarray:
    """KeyframeGeometry (any encoding) -> (N, 3) float32 points in the keyframe frame; raises
    automerge_core.errors.InputError (a Rejection with its reason for the compact encoding)
    when malformed."""
    cloud = int(msg.points.width) * int(msg.points.height) or len(msg.points.data)
    points = unpack_geometry(msg.encoding, cloud, msg.payload, limits)
    if points is None:
        return cloud_to_scan(msg.points).points.astype(np.float32)
    return points


def serialized_size(msg: object) -> int:
    """Bytes of ``msg`` serialized as it crosses the network (CDR, without the DDS/RTPS headers)."""
    from rclpy.serialization import serialize_message

    return len(serialize_message(msg))
