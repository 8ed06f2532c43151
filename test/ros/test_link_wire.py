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
    msg.link_t_prev_odom.pose.position.x = 41.0  # a changed link fails the tag
    assert not verify_tag(KEY, tag, **descriptor_fields(msg))


def test_unlinked_keyframe_signs_as_before_links():
    msg = keyframe_to_msg(_kf(None), "robot1", "robot1/odom")
    assert msg_to_keyframe(msg).link is None and msg.link_from_segment == ""
    fields = descriptor_fields(msg)
    assert "link_from_segment" not in fields  # the v1 encoding: old agents' tags still verify
    assert descriptor_tag(KEY, **fields) == descriptor_tag(KEY, **fields, link_from_segment="")
