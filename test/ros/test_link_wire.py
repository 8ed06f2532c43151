"""A segment link on the wire: SubmapDescriptor round trip, and the HMAC covers it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")

from automerge_core.geometry import make_T, rot_z  # noqa: E402
from automerge_core.link.auth import descriptor_tag, verify_tag  # noqa: E402
from automerge_core.types import Keyframe, SegmentLink  # noqa: E402
from automerge_ros.conversions import descriptor_fields, keyframe_to_msg, msg_to_keyframe  # noqa: E402

KEY = bytes(range(32))


def _kf(link: SegmentLink | None) -> Keyframe:
    d = np.ones(8, np.float32) / np.sqrt(8.0)
    return Keyframe("robot1#1", 0, 10**9, make_T(np.eye(3), [1.0, 2.0, 0.0]), 0.0, d, "bev_spectrum", 0.1, link=link)


def test_link_round_trip_and_signature():
    link = SegmentLink("robot1", make_T(rot_z(0.3), [40.0, -2.0, 0.5]), np.array([0.01, 0.02, 0.3, 1.5, 2.5, 0.5]))
    msg = keyframe_to_msg(_kf(link), "robot1", "robot1/odom")
    back = msg_to_keyframe(msg)
    assert back.link is not None and back.link.from_segment == "robot1"
    np.testing.assert_allclose(back.link.T_prev_odom, link.T_prev_odom, atol=1e-9)
    np.testing.assert_allclose(back.link.sigmas, link.sigmas, rtol=1e-9)
    tag = descriptor_tag(KEY, **descriptor_fields(msg))
    assert verify_tag(KEY, tag, **descriptor_fields(msg))
    msg.link_t_prev_odom[0].pose.position.x = 41.0  # a changed link fails the tag
    assert not verify_tag(KEY, tag, **descriptor_fields(msg))


def test_unlinked_keyframe_signs_as_before_links():
    msg = keyframe_to_msg(_kf(None), "robot1", "robot1/odom")
    assert msg_to_keyframe(msg).link is None and msg.link_from_segment == ""
    fields = descriptor_fields(msg)
    assert "link_from_segment" not in fields  # the v1 encoding: old agents' tags still verify
    assert descriptor_tag(KEY, **fields) == descriptor_tag(KEY, **fields, link_from_segment="")


def test_the_link_travels_only_on_the_keyframe_that_has_one():
    """An unlinked keyframe carries no PoseWithCovariance on the wire (an empty sequence); a linked
    one survives serialization; a link without its pose is refused with a clear error."""
    from rclpy.serialization import deserialize_message, serialize_message

    from automerge_msgs.msg import SubmapDescriptor

    link = SegmentLink("robot1", make_T(rot_z(0.3), [40.0, -2.0, 0.5]), np.array([0.01, 0.02, 0.3, 1.5, 2.5, 0.5]))
    plain, linked = (keyframe_to_msg(_kf(x), "robot1", "robot1/odom") for x in (None, link))
    assert len(plain.link_t_prev_odom) == 0 and len(linked.link_t_prev_odom) == 1
    n_plain, n_linked = len(serialize_message(plain)), len(serialize_message(linked))
    assert n_linked - n_plain >= 344  # a PoseWithCovariance: 43 float64, only where a link is
    back = msg_to_keyframe(deserialize_message(serialize_message(linked), SubmapDescriptor))
    assert back.link is not None
    np.testing.assert_allclose(back.link.T_prev_odom, link.T_prev_odom, atol=1e-9)
    plain.link_from_segment = "robot1"  # a name without its pose
    with pytest.raises(ValueError, match="without its pose"):
        msg_to_keyframe(plain)


# -- the compact wire format (automerge_core.link.wire) ---------------------------------------


def _unit_kf(dim: int = 325, seed: int = 0) -> Keyframe:
    v = np.abs(np.random.default_rng(seed).normal(size=dim)).astype(np.float32)
    return Keyframe("robot1", 4, 10**9, make_T(rot_z(0.2), [3.0, -1.0, 0.2]), 20.0, v / np.linalg.norm(v),
                    "bev_spectrum", 0.1)


@pytest.mark.parametrize("encoding,tol", [("float32", 0.0), ("float16", 2e-4), ("int8", 2e-3), ("int4", 3e-2)])
def test_compact_descriptor_decodes_to_the_same_keyframe(encoding, tol):
    from rclpy.serialization import deserialize_message, serialize_message

    from automerge_msgs.msg import SubmapDescriptor

    kf = _unit_kf()
    msg = keyframe_to_msg(kf, "robot1", "robot1/odom", encoding)
    wire = deserialize_message(serialize_message(msg), SubmapDescriptor)  # what crosses the network
    back = msg_to_keyframe(wire)
    assert (back.segment_id, back.index, back.stamp_ns, back.model) == (kf.segment_id, kf.index, kf.stamp_ns, kf.model)
    np.testing.assert_allclose(back.T_odom_keyframe, kf.T_odom_keyframe, atol=1e-12)
    assert back.descriptor.dtype == np.float32 and np.max(np.abs(back.descriptor - kf.descriptor)) <= tol
    assert wire.descriptor_encoding == {"float32": 0, "float16": 1, "int8": 2, "int4": 3}[encoding]
    assert wire.DESCRIPTOR_INT4 == 3  # the .msg constant is the codec's
    assert (len(wire.descriptor) == 325) == (encoding == "float32")  # the old format: float32 descriptor[]
    # the HMAC covers the payload as sent; the float32 message signs as before encodings existed
    fields = descriptor_fields(wire)
    assert ("descriptor_payload" in fields) == (encoding != "float32")
    tag = descriptor_tag(KEY, **fields)
    assert verify_tag(KEY, tag, **descriptor_fields(wire))
    if encoding == "float32":
        assert tag == descriptor_tag(KEY, **fields, descriptor_encoding=0, descriptor_payload=b"")  # v1
    else:
        payload = bytearray(wire.descriptor_payload)
        payload[9] ^= 1
        wire.descriptor_payload = bytes(payload)
        assert not verify_tag(KEY, tag, **descriptor_fields(wire))


def test_compact_geometry_decodes_to_the_same_points_and_malformed_is_rejected():
    from rclpy.serialization import deserialize_message, serialize_message

    from automerge_core.link.validate import Rejection
    from automerge_core.link.wire import WireConfig
    from automerge_msgs.msg import KeyframeGeometry
    from automerge_ros.conversions import geometry_to_msg, msg_to_geometry, serialized_size

    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-50, 50, (8000, 2)), rng.uniform(-2, 12, 8000)].astype(np.float32)
    pts = pts[np.lexsort(np.floor(pts).T[::-1])]  # voxel-key order, as the agent sends its sub-maps
    old = geometry_to_msg(pts, "robot1", "robot1", 4, 10**9, "robot1/lidar")  # the old format
    new = geometry_to_msg(pts, "robot1", "robot1", 4, 10**9, "robot1/lidar", WireConfig())
    assert old.encoding == 0 and len(old.payload) == 0 and old.points.width == 8000
    assert new.encoding == 1 and new.points.width == 0 and len(new.points.data) == 0
    assert serialized_size(new) < 0.4 * serialized_size(old)
    for msg, tol in ((old, 0.0), (new, WireConfig().geometry_resolution_m / 2 + 1e-5)):  # half a step
        back = msg_to_geometry(deserialize_message(serialize_message(msg), KeyframeGeometry))
        assert back.shape == pts.shape and np.max(np.abs(back - pts)) <= tol
    broken = deserialize_message(serialize_message(new), KeyframeGeometry)
    broken.payload = bytes(broken.payload)[:-7]
    with pytest.raises(Rejection, match="bad_geometry_payload"):
        msg_to_geometry(broken)
    broken.encoding = 5
    with pytest.raises(Rejection, match="bad_encoding"):
        msg_to_geometry(broken)
    half_span_m = 0.6 * 65534 * WireConfig().geometry_resolution_m  # beyond int16 at the default step
    wide = np.array([[-half_span_m, 0.0, 0.0], [half_span_m, 1.0, 0.0]], np.float32)
    fallback = geometry_to_msg(wide, "robot1", "robot1", 4, 10**9, "robot1/lidar", WireConfig())
    assert fallback.encoding == 0 and np.array_equal(msg_to_geometry(fallback), wide)


@pytest.mark.parametrize("descriptor_encoding,geometry_encoding",
                         [("int8", "int16_zstd"), ("int4", "int16_zstd"), ("float16", "int16_zstd"),
                          ("float32", "pointcloud2")])
def test_offline_merge_feeds_the_server_what_the_wire_delivers(descriptor_encoding, geometry_encoding):
    """automerge_core.link.wire.as_received (what `automerge merge` gives its server) equals,
    bit for bit, what a live server decodes from the messages of an agent with that wire config."""
    from rclpy.serialization import deserialize_message, serialize_message

    from automerge_core.link.wire import WireConfig, as_received
    from automerge_msgs.msg import KeyframeGeometry, SubmapDescriptor
    from automerge_ros.conversions import geometry_to_msg, msg_to_geometry

    wire = WireConfig(descriptor_encoding=descriptor_encoding, geometry_encoding=geometry_encoding)
    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform(-50, 50, (3000, 2)), rng.uniform(-2, 12, 3000)].astype(np.float32)
    kf = _unit_kf(seed=2)
    kf.submap = pts[np.lexsort(np.floor(pts).T[::-1])]
    offline = as_received(kf, wire)
    msg = keyframe_to_msg(kf, "robot1", "robot1/odom", wire.descriptor_encoding)
    live = msg_to_keyframe(deserialize_message(serialize_message(msg), SubmapDescriptor))
    geometry = geometry_to_msg(kf.submap, "robot1", kf.segment_id, kf.index, kf.stamp_ns, "robot1/lidar", wire)
    live_points = msg_to_geometry(deserialize_message(serialize_message(geometry), KeyframeGeometry))
    assert offline.descriptor.dtype == live.descriptor.dtype == np.float32
    assert np.array_equal(offline.descriptor, live.descriptor)
    assert offline.submap is not None and np.array_equal(offline.submap, live_points)
    changed = not np.array_equal(offline.descriptor, kf.descriptor)
    assert changed == (descriptor_encoding != "float32")  # the encoding is applied, not skipped
    assert kf.submap is not offline.submap and np.array_equal(kf.submap, pts[np.lexsort(np.floor(pts).T[::-1])])
