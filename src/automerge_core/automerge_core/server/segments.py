"""The keyframes the merge server holds of one segment, in growable arrays.

Contiguous keyframes (indices 0 .. n-1) live in arrays that the matching, the
verification and the pose graphs read as slices (``T[: n]``); keyframes that
arrive ahead of the next expected index wait in ``buffer`` until the gap fills.
"""

from __future__ import annotations

import numpy as np

from automerge_core.link.validate import Neighbour, SegmentContext
from automerge_core.types import Keyframe, SegmentLink

__all__ = ["SegmentArrays"]

_ARRAYS = ("desc", "T", "stamps", "dist", "yaw")


class SegmentArrays:
    """Contiguous keyframes of one segment in growable arrays, plus the out-of-order buffer.

    n: contiguous keyframes; desc (n, dim) float32 unit descriptors; T (n, 4, 4)
    T_odom_keyframe; stamps (n,) [ns]; dist (n,) travelled distance [m]; yaw (n,)
    yaw hints [rad] (rows beyond n are spare capacity); buffer: index -> keyframe
    held out of order; link: the segment it continues (the link of its first
    contiguous keyframe that carries one), or None.
    """

    def __init__(self, dim: int):
        self.n = 0
        cap = 64
        self.desc = np.zeros((cap, dim), np.float32)
        self.T = np.zeros((cap, 4, 4))
        self.stamps = np.zeros(cap, np.int64)
        self.dist = np.zeros(cap)
        self.yaw = np.zeros(cap)
        self.buffer: dict[int, Keyframe] = {}
        self.link: SegmentLink | None = None

    def append(self, kf: Keyframe) -> None:
        if self.n == len(self.stamps):
            cap = 2 * self.n
            for name in _ARRAYS:
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[: self.n] = old[: self.n]
                setattr(self, name, new)
        i = self.n
        self.desc[i] = kf.descriptor
        self.T[i] = kf.T_odom_keyframe
        self.stamps[i] = kf.stamp_ns
        self.dist[i] = kf.distance_m
        self.yaw[i] = kf.yaw_hint_rad
        self.n += 1
        if kf.link is not None and self.link is None:
            self.link = kf.link

    def admit(self, kf: Keyframe) -> bool:
        """Append a validated keyframe, or buffer it when it is ahead; True when buffered."""
        if kf.index != self.n:
            self.buffer[kf.index] = kf
            return True
        self.append(kf)
        while self.n in self.buffer:
            self.append(self.buffer.pop(self.n))
        return False

    def compact(self) -> None:
        """Drop the spare rows (a settled segment: growable arrays hold up to twice its keyframes)."""
        if len(self.stamps) > self.n:
            for name in _ARRAYS:
                setattr(self, name, getattr(self, name)[: self.n].copy())

    def context(self, index: int) -> SegmentContext:
        """What is held around ``index``, for automerge_core.link.validate.check_in_segment:
        the stamp held under it, or else its nearest held neighbours (buffered ones, or the
        last contiguous keyframe)."""
        if index < self.n:
            return SegmentContext(int(self.stamps[index]), None, None, self.n, len(self.buffer))
        if index in self.buffer:
            return SegmentContext(self.buffer[index].stamp_ns, None, None, self.n, len(self.buffer))
        lower = max((k for k in self.buffer if k < index), default=None)
        upper = min((k for k in self.buffer if k > index), default=None)
        if lower is not None:
            before: Neighbour | None = _neighbour(self.buffer[lower])
        elif self.n:
            before = Neighbour(self.n - 1, int(self.stamps[self.n - 1]), float(self.dist[self.n - 1]))
        else:
            before = None
        after = None if upper is None else _neighbour(self.buffer[upper])
        return SegmentContext(None, before, after, self.n, len(self.buffer))


def _neighbour(kf: Keyframe) -> Neighbour:
    return Neighbour(kf.index, kf.stamp_ns, kf.distance_m)
