"""One check of every keyframe (and sub-map) that arrives at the merge server.

What an agent sends crosses a network, so the server takes nothing on trust: a
keyframe is checked here before anything is stored, and a rejected one raises
:class:`Rejection` whose ``reason`` the server counts as ``rejected_<reason>``
(the server node reports those counters). Two stages:

:func:`check_keyframe`
    the keyframe on its own (and the server's model and dimension), in this order:

    ==================== ===========================================================
    bad_segment_id       not a segment id of automerge_core.link.segment_ids
    unknown_agent        its agent is not in the server's allowed_agents
    bad_index            not an integer, negative, or beyond ``max_index``
    malformed            a field of the wrong type (stamp not an integer, ...)
    bad_stamp            negative stamp, or beyond ``max_stamp_ns``
    bad_distance         travelled distance negative, not finite or beyond ``max_distance_m``
    bad_pose             T_odom_keyframe not a finite rigid (4, 4) transform (a zero
                         quaternion gives a zero rotation: caught here), or its position
                         beyond ``max_distance_m``
    bad_descriptor       not a non-empty vector
    oversized_descriptor longer than ``max_descriptor_dim``
    nan_descriptor       NaN or infinite entries
    bad_model            model name not a printable ASCII string of 1 to ``max_model_chars``
    model_mismatch       another model than the server's (its first keyframe's)
    dim_mismatch         another dimension than the server's
    zero_descriptor      (near) zero vector
    not_unit_descriptor  norm not within ``unit_tolerance`` of 1
    bad_yaw_hint         infinite yaw hint (NaN means "none" and is accepted)
    bad_link             a segment link that names no other segment of the same agent,
                         or whose pose or sigmas are not a rigid transform and six
                         positive finite std-devs
    ==================== ===========================================================

:func:`check_in_segment`
    against what the server holds of the segment: the same index and stamp again is
    a duplicate (a re-send, not an error); ``conflict``: the same index with another
    stamp, or a stamp not after the held keyframe before it (not before the one after
    it) -- an agent restarted under a segment id the server holds; ``bad_stamp``: a
    stamp further from a held neighbour than ``max_stamp_step_s`` per index;
    ``bad_distance``: a distance that decreases along the segment; ``buffer_full``:
    too many keyframes already wait for a gap to fill.

Non-unit descriptors are rejected, not normalized: every descriptor this project
computes is unit length (automerge_core.descriptor: the networks' outputs are
L2-normalized, Scan Context and the BEV spectrum divide by their norm and return
a fixed unit vector for an empty view), so a vector of another length comes from a
broken or hostile sender, and normalizing it would hide that. The tolerance
leaves room for float32 rounding only. The descriptor the server stores is still
divided by its norm (as it always was), so stored vectors are unit to float32
precision.

:func:`check_geometry` checks a sub-map (``bad_geometry``, ``oversized_geometry``).

Decoding the compact wire format (automerge_core.link.wire) raises the same
:class:`Rejection`, before any of the checks above, with these reasons besides
``nan_descriptor``, ``zero_descriptor``, ``not_unit_descriptor`` and ``oversized_*``:

==================== ===============================================================
bad_encoding         a descriptor or geometry encoding this server does not know
bad_payload          a descriptor payload of the wrong length for its encoding and dim,
                     values in both descriptor[] and the payload, an int8 or int4 offset
                     or scale no unit vector has (|offset| > 1, scale not in (0, 1/127]
                     or (0, 1/7]), an int4 code -8 or a non-zero pad nibble; a
                     geometry message with both points and a payload
bad_geometry_payload a geometry payload with a short header, a resolution outside
                     [0.1 mm, 1 m], or a zstd frame that is corrupt, does not announce
                     its size, or holds another size than its point count needs
==================== ===============================================================
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np

from automerge_core.errors import InputError
from automerge_core.link.segment_ids import InvalidIdError, agent_of, parse_segment_id
from automerge_core.types import Keyframe, SegmentLink

__all__ = [
    "KeyframeLimits",
    "Neighbour",
    "Rejection",
    "SegmentContext",
    "check_geometry",
    "check_in_segment",
    "check_keyframe",
]

_INTEGERS = (int, np.integer)
_REALS = (int, float, np.integer, np.floating)


class Rejection(InputError):
    """A keyframe or sub-map that failed a check; ``reason`` names its counter (``rejected_<reason>``)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class KeyframeLimits:
    """Bounds of a plausible keyframe; what lies beyond is rejected (reason in brackets).

    max_index: keyframes per segment [bad_index]. 10,000,000 at one keyframe every
        5 m is 50,000 km of one odometry chain, beyond any drive; an index near 2**31
        is a corrupted or hostile counter.
    max_stamp_ns: latest stamp [ns, bad_stamp]. 2**62 ns (about the year 2116) keeps
        every sum and difference of two stamps within the int64 that the arrays and
        the store hold. A stamp of 0 is accepted (simulated and test clocks start
        there); negative ones are not.
    max_stamp_step_s: largest stamp step per index step between a keyframe and the
        nearest held one of its segment [s, bad_stamp]. A month: an agent starts a new
        segment when its scans pause (automerge_core.agent.pipeline, sanity.max_gap_s),
        so only a robot standing still keeps its keyframes this far apart, while a
        corrupted stamp (a flipped high bit, a sign error) jumps by years.
    max_distance_m: travelled distance, and distance of a keyframe from its odometry
        origin [m, bad_distance, bad_pose]. 1e7 m, a quarter of the Earth's
        circumference: no single odometry chain comes near it.
    rigid_tolerance: largest deviation of R^T R from the identity, and of the bottom
        row from (0, 0, 0, 1), of a pose [bad_pose]. Float64 odometry stays orders of
        magnitude below 1e-3; a scaled, sheared or mirrored matrix does not.
    unit_tolerance: largest relative deviation of a descriptor's norm from 1
        [not_unit_descriptor] (see the module docstring: float32 rounding only).
    max_descriptor_dim: longest descriptor [entries, oversized_descriptor]. 2**14 = 16384
        float32 (64 KiB) is many times the longest model's (automerge_core.descriptor);
        an 8 MB vector is a payload attack.
    max_model_chars: longest model name [characters, bad_model]; names are
        ``<branch>@<digest>`` (automerge_core.descriptor.network).
    max_geometry_points: largest sub-map [points, oversized_geometry]. 1,000,000
        (12 MB of float32) is far above what an agent sends (its sub-maps are
        downsampled to ``submap.wire_max_points``).
    """

    max_index: int = 10_000_000
    max_stamp_ns: int = 2**62
    max_stamp_step_s: float = 30 * 86400.0
    max_distance_m: float = 1e7
    rigid_tolerance: float = 1e-3
    unit_tolerance: float = 1e-3
    max_descriptor_dim: int = 2**14
    max_model_chars: int = 128
    max_geometry_points: int = 1_000_000


@dataclass(frozen=True, slots=True)
class Neighbour:
    """A held keyframe next to the one being checked."""

    index: int
    stamp_ns: int
    distance_m: float


@dataclass(frozen=True, slots=True)
class SegmentContext:
    """What the server holds of a keyframe's segment around its index.

    held_stamp_ns: the stamp held under the same index (None: nothing held there);
    before, after: the nearest held keyframes with a smaller / larger index (None:
    none, or the index is held); contiguous: keyframes held without a gap; buffered:
    keyframes held ahead of a gap.
    """

    held_stamp_ns: int | None
    before: Neighbour | None
    after: Neighbour | None
    contiguous: int
    buffered: int


def _is_int(value: object) -> bool:
    return isinstance(value, _INTEGERS) and not isinstance(value, (bool, np.bool_))


def _is_real(value: object) -> bool:
    return isinstance(value, _REALS) and not isinstance(value, (bool, np.bool_))


def check_keyframe(kf: object, limits: KeyframeLimits = KeyframeLimits(), *,
                   allowed_agents: Collection[str] = (), model: str | None = None,
                   dim: int | None = None) -> Keyframe:
    """The keyframe, checked and cleaned (int index and stamp, float64 pose, unit float32
    descriptor, float32 sub-map or None); :class:`Rejection` when a check fails.

    allowed_agents: agent ids accepted (empty: any valid id); model, dim: the server's
    model and descriptor dimension (None: not fixed yet, any).
    """
    try:
        return _check_keyframe(kf, limits, allowed_agents, model, dim)
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise Rejection("malformed", f"{type(exc).__name__}: {exc}") from exc


def _check_keyframe(kf: Any, limits: KeyframeLimits, allowed_agents: Collection[str],
                    model: str | None, dim: int | None) -> Keyframe:
    seg = kf.segment_id
    try:
        parse_segment_id(seg)
    except InvalidIdError as exc:
        raise Rejection("bad_segment_id", str(exc)) from None
    if allowed_agents and agent_of(seg) not in allowed_agents:
        raise Rejection("unknown_agent", f"agent {agent_of(seg)!r} is not allowed")
    index = kf.index
    if not _is_int(index) or not 0 <= index <= limits.max_index:
        raise Rejection("bad_index", f"{index!r} is not an integer in [0, {limits.max_index}]")
    stamp = kf.stamp_ns
    if not _is_int(stamp):
        raise Rejection("malformed", f"stamp {stamp!r} is not an integer of nanoseconds")
    if not 0 <= stamp <= limits.max_stamp_ns:
        raise Rejection("bad_stamp", f"stamp {stamp} ns is outside [0, {limits.max_stamp_ns}]")
    distance = kf.distance_m
    if not _is_real(distance):
        raise Rejection("malformed", f"distance {distance!r} is not a number")
    if not 0.0 <= float(distance) <= limits.max_distance_m:  # NaN fails too
        raise Rejection("bad_distance", f"distance {distance} m is outside [0, {limits.max_distance_m:g}]")
    T = np.asarray(kf.T_odom_keyframe, dtype=np.float64)
    _check_pose(T, limits)
    raw = np.asarray(kf.descriptor)
    if raw.ndim != 1 or raw.size == 0:
        raise Rejection("bad_descriptor", f"shape {raw.shape} is not (dim,) with dim >= 1")
    if raw.size > limits.max_descriptor_dim:
        raise Rejection("oversized_descriptor", f"{raw.size} entries > {limits.max_descriptor_dim}")
    desc = np.asarray(raw, dtype=np.float32)
    if not np.all(np.isfinite(desc)):
        raise Rejection("nan_descriptor", "NaN or infinite entries")
    name = kf.model
    if (not isinstance(name, str) or not 0 < len(name) <= limits.max_model_chars
            or not (name.isascii() and name.isprintable())):
        raise Rejection("bad_model", f"model {str(name)[:40]!r} is not 1-{limits.max_model_chars} printable ASCII")
    if model is not None and name != model:
        raise Rejection("model_mismatch", f"model {name!r}, the server's is {model!r}")
    if dim is not None and desc.size != dim:
        raise Rejection("dim_mismatch", f"{desc.size} entries, the server's model has {dim}")
    norm = float(np.linalg.norm(desc))
    if norm < 1e-6:
        raise Rejection("zero_descriptor", f"norm {norm:g}")
    if abs(norm - 1.0) > limits.unit_tolerance:
        raise Rejection("not_unit_descriptor", f"norm {norm:g} is not 1 within {limits.unit_tolerance:g}")
    yaw = float(kf.yaw_hint_rad)
    if math.isinf(yaw):
        raise Rejection("bad_yaw_hint", f"yaw hint {yaw}")
    submap = None if kf.submap is None else np.asarray(kf.submap, dtype=np.float32)
    link = getattr(kf, "link", None)
    return Keyframe(seg, int(index), int(stamp), T, float(distance), desc / np.linalg.norm(desc), name, yaw,
                    submap, None if link is None else _check_link(link, seg, limits))


def _check_link(link: Any, seg: str, limits: KeyframeLimits) -> SegmentLink:
    prev = link.from_segment
    try:
        parse_segment_id(prev)
    except InvalidIdError as exc:
        raise Rejection("bad_link", f"from_segment: {exc}") from None
    if prev == seg or agent_of(prev) != agent_of(seg):
        raise Rejection("bad_link", f"{prev!r} is not another segment of agent {agent_of(seg)!r}")
    T = np.asarray(link.T_prev_odom, dtype=np.float64)
    try:
        _check_pose(T, limits)
    except Rejection as exc:
        raise Rejection("bad_link", f"T_prev_odom: {exc}") from None
    sig = np.asarray(link.sigmas, dtype=np.float64)
    if sig.shape != (6,) or not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise Rejection("bad_link", "sigmas are not six positive finite std-devs")
    return SegmentLink(prev, T, sig)


def _check_pose(T: np.ndarray, limits: KeyframeLimits) -> None:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise Rejection("bad_pose", f"shape {T.shape} or non-finite entries")
    R = T[:3, :3]
    tol = limits.rigid_tolerance
    if (abs(np.linalg.det(R) - 1) > tol or np.max(np.abs(R.T @ R - np.eye(3))) > tol
            or np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > tol):
        raise Rejection("bad_pose", "not a rigid transform")
    if np.linalg.norm(T[:3, 3]) > limits.max_distance_m:
        raise Rejection("bad_pose", f"position {np.linalg.norm(T[:3, 3]):g} m from the origin")


def check_in_segment(kf: Keyframe, held: SegmentContext, limits: KeyframeLimits = KeyframeLimits(), *,
                     max_buffered: int) -> bool:
    """A checked keyframe against what the server holds of its segment: True when it is new,
    False when it is held already (same index and stamp: a re-send); :class:`Rejection`
    (conflict, bad_stamp, bad_distance, buffer_full) otherwise."""
    if held.held_stamp_ns is not None:
        if held.held_stamp_ns == kf.stamp_ns:
            return False
        # same name, other data: a restarted agent reusing a segment id
        raise Rejection("conflict", f"index {kf.index} is held with stamp {held.held_stamp_ns}, not {kf.stamp_ns}")
    step_ns = limits.max_stamp_step_s * 1e9
    for other, sign in ((held.before, 1), (held.after, -1)):
        if other is None:
            continue
        if sign * (kf.stamp_ns - other.stamp_ns) <= 0:
            raise Rejection("conflict", f"stamp {kf.stamp_ns} is not {'after' if sign > 0 else 'before'} "
                                        f"{other.stamp_ns} of keyframe {other.index}")
        if abs(kf.stamp_ns - other.stamp_ns) > step_ns * abs(kf.index - other.index):
            raise Rejection("bad_stamp", f"stamp {kf.stamp_ns} is too far from {other.stamp_ns} of keyframe "
                                         f"{other.index}")
        if sign * (kf.distance_m - other.distance_m) < 0:
            raise Rejection("bad_distance", f"distance {kf.distance_m} m goes back from {other.distance_m} m "
                                            f"of keyframe {other.index}")
    if kf.index > held.contiguous and held.buffered >= max_buffered:
        raise Rejection("buffer_full", f"{held.buffered} keyframes already wait for a gap to fill")
    return True


def check_geometry(points: object, limits: KeyframeLimits = KeyframeLimits()) -> np.ndarray | None:
    """A sub-map as (M, 3) float32 finite points; None when empty or None (the agent no longer
    holds it); :class:`Rejection` (bad_geometry, oversized_geometry) otherwise."""
    if points is None:
        return None
    try:
        pts = np.asarray(points, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise Rejection("bad_geometry", f"{type(exc).__name__}: {exc}") from exc
    if pts.size == 0:
        return None
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise Rejection("bad_geometry", "not finite (N, 3) points")
    if len(pts) > limits.max_geometry_points:
        raise Rejection("oversized_geometry", f"{len(pts)} points > {limits.max_geometry_points}")
    return pts
