"""One grammar for agent and segment ids, used by the agent, the server and the nodes.

A *segment* is one continuous odometry chain of one agent. Its id is the agent's
id, then ``#k`` for the agent's k-th segment after the first::

    robot1      robot1#1      robot1#2   ...

(an agent starts a new segment when its odometry is lost or its clock jumps).
An *agent id* is at most :data:`MAX_ID_CHARS` characters of tokens joined by
single ``/``; a token is letters, digits, ``_``, ``.`` and ``-``, starting with a
letter, digit or ``_``. Offline, a bag's directory name is its agent id, so
``2011_09_26_drive_0001`` and ``run-3.bag`` are valid. Online, the server answers
an agent on ``/<agent_id>/automerge/...``, so a node's agent id must also be a
valid ROS name (``ros_name=True``): tokens of ``[A-Za-z0-9_]`` not starting with
a digit. Anything else is rejected where it enters (:class:`InvalidIdError`),
never deeper, where it once made ``create_publisher`` raise inside the server.
"""

from __future__ import annotations

import re

from automerge_core.errors import InputError

__all__ = [
    "MAX_ID_CHARS",
    "InvalidIdError",
    "segment_name",
    "parse_segment_id",
    "agent_of",
    "segment_index",
    "check_agent_id",
    "is_valid_segment_id",
]

MAX_ID_CHARS = 200
_TOKEN = r"[A-Za-z0-9_][A-Za-z0-9_.\-]*"
_ROS_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_AGENT_RE = re.compile(rf"{_TOKEN}(?:/{_TOKEN})*")
_ROS_AGENT_RE = re.compile(rf"{_ROS_TOKEN}(?:/{_ROS_TOKEN})*")
_SUFFIX_RE = re.compile(r"[1-9][0-9]{0,8}")  # k >= 1, no leading zero: one spelling per segment


class InvalidIdError(InputError, ValueError):
    """An agent or segment id outside the grammar (a ValueError too, for message decoders)."""


def _shown(value: object) -> str:
    text = repr(value)
    return text[:60] + "..." if len(text) > 60 else text


def check_agent_id(agent_id: object, *, ros_name: bool = False) -> str:
    """``agent_id`` if it is a valid agent id (and ROS name, with ``ros_name``); else InvalidIdError."""
    pattern = _ROS_AGENT_RE if ros_name else _AGENT_RE
    if not isinstance(agent_id, str) or len(agent_id) > MAX_ID_CHARS or not pattern.fullmatch(agent_id):
        what = "a valid ROS name" if ros_name else "a valid agent id"
        raise InvalidIdError(
            f"agent id {_shown(agent_id)} is not {what}: at most {MAX_ID_CHARS} characters, tokens of "
            + ("[A-Za-z0-9_] not starting with a digit" if ros_name else "[A-Za-z0-9_.-] not starting with . or -")
            + ", joined by single '/'")
    return agent_id


def segment_name(agent_id: str, k: int) -> str:
    """The id of an agent's k-th segment: ``agent_id`` for k = 0, else ``agent_id#k``."""
    if k < 0:
        raise ValueError(f"segment number must be >= 0, got {k}")
    return agent_id if k == 0 else f"{agent_id}#{k}"


def parse_segment_id(segment_id: object, *, ros_name: bool = False) -> tuple[str, int]:
    """(agent id, k) of a segment id; InvalidIdError when it is outside the grammar."""
    if not isinstance(segment_id, str):
        raise InvalidIdError(f"segment id {_shown(segment_id)} is not a string")
    agent, sep, k = segment_id.partition("#")
    if sep and not _SUFFIX_RE.fullmatch(k):
        raise InvalidIdError(f"segment id {_shown(segment_id)}: after '#' comes the segment number (1, 2, ...)")
    check_agent_id(agent, ros_name=ros_name)
    return agent, int(k) if sep else 0


def is_valid_segment_id(segment_id: object, *, ros_name: bool = False) -> bool:
    try:
        parse_segment_id(segment_id, ros_name=ros_name)
    except InvalidIdError:
        return False
    return True


def agent_of(segment_id: str) -> str:
    """The agent a segment belongs to: its id up to '#' (no validation; see parse_segment_id)."""
    return segment_id.partition("#")[0]


def segment_index(segment_id: str, agent_id: str) -> int | None:
    """k when ``segment_id`` is ``segment_name(agent_id, k)``; None when it is not one of the agent's."""
    try:
        agent, k = parse_segment_id(segment_id)
    except InvalidIdError:
        return None
    return k if agent == agent_id else None
