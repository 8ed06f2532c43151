"""Keyframes and dense sub-maps: the agent's map-building stage.

Registered scans are accumulated in a bounded dense local map (numpy voxel
hashing in the odometry frame: one centroid per voxel). A keyframe is taken every
``spacing_m`` of travelled distance (the scan whose distance is closest to each
multiple of ``spacing_m``, so the mean spacing does not drift with the scan
rate). Once the vehicle is ``extract_after_m`` past a keyframe (or the stream
ends) its sub-map is extracted: all map points within ``radius_m`` of the
keyframe, expressed in the keyframe frame and voxelized at ``voxel_m``. A
further downsampled copy (``wire_voxel_m``, at most ``wire_max_points``) is what
the agent sends when the server asks for geometry; those copies live in a
bounded :class:`SubmapStore`.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.geometry import inv_T, transform_points

__all__ = [
    "KeyframeConfig",
    "SubmapConfig",
    "voxel_keys",
    "voxel_downsample",
    "VoxelMap",
    "PendingKeyframe",
    "KeyframeSelector",
    "SubmapBuilder",
    "SubmapStore",
]

# 21 bits per axis (signed, +-2^20 voxels): +-524 km at 0.5 m voxels.
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


@dataclass
class KeyframeConfig:
    """Keyframe selection.

    spacing_m: travelled distance between keyframes (the paper: 5 m).
    travel_chord_m: the direction of travel at a keyframe is that of the chord
        between the trajectory points half this distance before and after it [m]
        (a centred chord is tangent to a circular arc, so curves do not bias it).
    """

    spacing_m: float = 5.0
    travel_chord_m: float = 5.0

    def validate(self) -> None:
        if self.spacing_m <= 0 or self.travel_chord_m <= 0:
            raise ConfigError("keyframe.spacing_m and keyframe.travel_chord_m must be > 0")


@dataclass
class SubmapConfig:
    """Dense local map and keyframe sub-maps.

    radius_m: sub-map radius around the keyframe (the paper: 50 m).
    voxel_m: voxel size of the dense map and of the sub-maps (the paper: 0.5 m).
    extract_after_m: a keyframe's sub-map is extracted once the vehicle has travelled
        this far past it (the paper keeps 40-100 m); the stream's end extracts the rest.
    max_map_voxels: bound of the dense local map; beyond it the voxels farthest from
        the vehicle are dropped.
    max_scan_range_m: scan points farther than this from the sensor are not mapped.
    wire_voxel_m: voxel size of the downsampled copy sent on geometry requests.
    wire_max_points: cap of that copy's point count (random subset beyond it, seeded).
    """

    radius_m: float = 50.0
    voxel_m: float = 0.5
    extract_after_m: float = 50.0
    max_map_voxels: int = 2_000_000
    max_scan_range_m: float = 100.0
    wire_voxel_m: float = 1.0
    wire_max_points: int = 8000

    def validate(self) -> None:
        if self.radius_m <= 0 or self.voxel_m <= 0 or self.wire_voxel_m <= 0:
            raise ConfigError("submap: radius_m, voxel_m and wire_voxel_m must be > 0")
        if self.extract_after_m < 0:
            raise ConfigError("submap.extract_after_m must be >= 0")
        if self.max_map_voxels < 1000 or self.wire_max_points < 1:
            raise ConfigError("submap: max_map_voxels >= 1000 and wire_max_points >= 1 required")


def voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One int64 key per point: its voxel's integer coordinates packed in 3 x 21 bits."""
    ijk = np.floor(points / voxel_m).astype(np.int64) + _OFFSET
    np.clip(ijk, 0, _MASK, out=ijk)
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Centroid of the points of every occupied voxel, ordered by voxel key."""
    if len(points) == 0:
        return np.zeros((0, 3), dtype=points.dtype)
    keys = voxel_keys(points, voxel_m)
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, points)
    return (sums / counts[:, None]).astype(points.dtype, copy=False)


def random_subset(points: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    """At most ``max_points`` of ``points``: a seeded uniform random subset in their order
    (voxel-key order stays, which the wire format's differences rely on)."""
    if len(points) <= max_points:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))]


def _group_sums(keys: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    p = points[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    sums = np.add.reduceat(p, starts, axis=0)
    counts = np.diff(np.r_[starts, len(k)])
    return k[starts], sums, counts


class VoxelMap:
    """Bounded voxel-hash map: per voxel the running centroid of the points inserted.

    Keys are kept sorted, so insertion is a vectorized merge (no Python loop
    over points) and a radius query a vectorized distance test.
    """

    def __init__(self, voxel_m: float, max_voxels: int):
        self.voxel_m = float(voxel_m)
        self.max_voxels = int(max_voxels)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sums = np.zeros((0, 3))
        self._counts = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self._keys)

    def points(self) -> np.ndarray:
        """(M, 3) voxel centroids."""
        return self._sums / self._counts[:, None]

    def insert(self, points: np.ndarray) -> None:
        """Add points (map frame)."""
        if len(points) == 0:
            return
        k, s, c = _group_sums(voxel_keys(points, self.voxel_m), points)
        pos = np.searchsorted(self._keys, k)
        pos_c = np.minimum(pos, max(len(self._keys) - 1, 0))
        found = (pos < len(self._keys)) & (self._keys[pos_c] == k) if len(self._keys) else np.zeros(len(k), bool)
        self._sums[pos[found]] += s[found]
        self._counts[pos[found]] += c[found]
        new = ~found
        if new.any():
            # k is sorted, so inserting at the searchsorted positions keeps the order (O(M + K))
            at = pos[new]
            self._keys = np.insert(self._keys, at, k[new])
            self._sums = np.insert(self._sums, at, s[new], axis=0)
            self._counts = np.insert(self._counts, at, c[new])

    def _keep(self, mask: np.ndarray) -> None:
        self._keys = self._keys[mask]
        self._sums = self._sums[mask]
        self._counts = self._counts[mask]

    def prune(self, center: np.ndarray, max_distance_m: float) -> None:
        """Drop voxels farther than max_distance_m from center; then enforce max_voxels."""
        if not len(self._keys):
            return
        d = np.linalg.norm(self.points() - center[None, :], axis=1)
        if (d > max_distance_m).any():
            self._keep(d <= max_distance_m)
            d = d[d <= max_distance_m]
        if len(self._keys) > self.max_voxels:
            thr = np.partition(d, self.max_voxels - 1)[self.max_voxels - 1]
            self._keep(d <= thr)
            if len(self._keys) > self.max_voxels:  # ties
                self._keep(np.arange(len(self._keys)) < self.max_voxels)

    def query_radius(self, center: np.ndarray, radius_m: float) -> np.ndarray:
        """(K, 3) centroids within radius_m of center."""
        if not len(self._keys):
            return np.zeros((0, 3))
        P = self.points()
        return P[np.sum((P - center[None, :]) ** 2, axis=1) <= radius_m * radius_m]


@dataclass
class PendingKeyframe:
    """A keyframe whose sub-map is not extracted yet.

    travel_yaw_rad: direction of travel in the keyframe frame, set when the
    sub-map is extracted (0 until then, and when the robot barely moved).
    """

    index: int
    stamp_ns: int
    T_odom_keyframe: np.ndarray
    distance_m: float
    travel_yaw_rad: float = 0.0


class KeyframeSelector:
    """Picks the scan closest to every multiple of ``spacing_m`` of travelled distance.

    Feed it every scan (stamp, pose, cumulative distance) in order; it returns
    the keyframe decided by that scan (the scan itself or the previous one) or
    None. The first scan of a segment is keyframe 0; indices are consecutive.
    """

    def __init__(self, config: KeyframeConfig):
        self.config = config
        self._index = 0  # next keyframe index
        self._target = 0  # next multiple of spacing_m to reach
        self._prev: tuple[int, np.ndarray, float] | None = None
        self._last_kf_stamp: int | None = None

    def update(self, stamp_ns: int, T_odom_sensor: np.ndarray, distance_m: float) -> PendingKeyframe | None:
        cur = (int(stamp_ns), T_odom_sensor.copy(), float(distance_m))
        prev, self._prev = self._prev, cur
        goal = self._target * self.config.spacing_m
        if distance_m < goal:
            return None
        chosen = cur
        if (
            prev is not None
            and prev[0] != self._last_kf_stamp
            and abs(prev[2] - goal) < abs(distance_m - goal)
        ):
            chosen = prev
        kf = PendingKeyframe(self._index, chosen[0], chosen[1], chosen[2])
        self._index += 1
        self._target = max(self._target + 1, int(np.floor(chosen[2] / self.config.spacing_m)) + 1)
        self._last_kf_stamp = chosen[0]
        return kf


class SubmapBuilder:
    """Dense local map + keyframes + sub-map extraction for one segment.

    ``add(stamp_ns, T_odom_sensor, points_sensor, step_m)`` per registered scan
    returns the keyframes whose sub-maps became final, as (PendingKeyframe,
    submap (M, 3) float32 in the keyframe frame at ``voxel_m``); their
    ``travel_yaw_rad`` is set from the trajectory around them.
    """

    def __init__(self, keyframe: KeyframeConfig, config: SubmapConfig):
        keyframe.validate()
        config.validate()
        self.keyframe_config = keyframe
        self.config = config
        self.map = VoxelMap(config.voxel_m, config.max_map_voxels)
        self.selector = KeyframeSelector(keyframe)
        self.pending: list[PendingKeyframe] = []
        self.distance_m = 0.0
        self.num_keyframes = 0
        self._pruned_at_m = 0.0
        self._track_m: list[float] = []  # (distance, position) of recent scans, for travel_yaw
        self._track_xyz: list[np.ndarray] = []

    def add(
        self, stamp_ns: int, T_odom_sensor: np.ndarray, points_sensor: np.ndarray, step_m: float
    ) -> list[tuple[PendingKeyframe, np.ndarray]]:
        c = self.config
        self.distance_m += float(step_m)
        pts = points_sensor
        if c.max_scan_range_m > 0 and len(pts):
            pts = pts[np.einsum("ij,ij->i", pts, pts) <= c.max_scan_range_m**2]
        self.map.insert(transform_points(T_odom_sensor, pts))
        self._track_m.append(self.distance_m)
        self._track_xyz.append(T_odom_sensor[:3, 3].copy())
        kf = self.selector.update(stamp_ns, T_odom_sensor, self.distance_m)
        if kf is not None:
            self.pending.append(kf)
            self.num_keyframes += 1
        out = []
        while self.pending and self.distance_m - self.pending[0].distance_m >= c.extract_after_m:
            p = self.pending.pop(0)
            out.append((p, self.extract(p)))
        self._prune_track()
        # a pending keyframe is within its travelled distance of the vehicle, so
        # nothing its sub-map needs is farther than radius + that distance
        # (pruned every few metres, or at once when the map outgrows its bound)
        if self.distance_m - self._pruned_at_m >= 2.0 or len(self.map) > c.max_map_voxels:
            oldest = self.pending[0].distance_m if self.pending else self.distance_m
            self.map.prune(T_odom_sensor[:3, 3], c.radius_m + (self.distance_m - oldest) + 2 * c.voxel_m)
            self._pruned_at_m = self.distance_m
        return out

    def finish(self) -> list[tuple[PendingKeyframe, np.ndarray]]:
        """Extract every pending keyframe (end of stream or of segment)."""
        out = [(p, self.extract(p)) for p in self.pending]
        self.pending = []
        return out

    def _prune_track(self) -> None:
        """Forget trajectory points no pending keyframe's chord reaches back to."""
        oldest = self.pending[0].distance_m if self.pending else self.distance_m
        cut = int(np.searchsorted(self._track_m, oldest - self.keyframe_config.travel_chord_m))
        if cut > 0:
            del self._track_m[:cut], self._track_xyz[:cut]

    def travel_yaw(self, kf: PendingKeyframe) -> float:
        """Direction of travel at a keyframe, in its frame [rad]: the centred chord of the path."""
        if len(self._track_m) < 2:
            return 0.0
        half = 0.5 * self.keyframe_config.travel_chord_m
        d = np.asarray(self._track_m)
        xyz = np.asarray(self._track_xyz)
        ends = np.clip([kf.distance_m - half, kf.distance_m + half], d[0], d[-1])
        p0, p1 = (np.array([np.interp(e, d, xyz[:, i]) for i in range(3)]) for e in ends)
        chord = kf.T_odom_keyframe[:3, :3].T @ (p1 - p0)
        if np.hypot(chord[0], chord[1]) < 0.1 * half:  # barely moved: keep the sensor's heading
            return 0.0
        return float(np.arctan2(chord[1], chord[0]))

    def extract(self, kf: PendingKeyframe) -> np.ndarray:
        """The keyframe's sub-map: map points within radius_m, keyframe frame, voxel_m voxels, float32.

        Also sets ``kf.travel_yaw_rad``.
        """
        c = self.config
        kf.travel_yaw_rad = self.travel_yaw(kf)
        pts = self.map.query_radius(kf.T_odom_keyframe[:3, 3], c.radius_m)
        local = transform_points(inv_T(kf.T_odom_keyframe), pts)
        return voxel_downsample(local, c.voxel_m).astype(np.float32)

    def wire_copy(self, submap: np.ndarray, seed: int = 0) -> np.ndarray:
        """The downsampled copy sent on geometry requests (float32, at most wire_max_points)."""
        c = self.config
        w = random_subset(voxel_downsample(submap.astype(np.float64), c.wire_voxel_m), c.wire_max_points, seed)
        return w.astype(np.float32)


class SubmapStore:
    """Bounded store of wire sub-maps by (segment_id, index); least recently added first out."""

    def __init__(self, max_entries: int, max_bytes: int):
        self.max_entries = int(max_entries)
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.nbytes = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._items)

    def put(self, segment_id: str, index: int, points: np.ndarray) -> None:
        key = (segment_id, int(index))
        if key in self._items:
            self.nbytes -= self._items.pop(key).nbytes
        self._items[key] = points
        self.nbytes += points.nbytes
        while self._items and (len(self._items) > self.max_entries or self.nbytes > self.max_bytes):
            _, old = self._items.popitem(last=False)
            self.nbytes -= old.nbytes
            self.evicted += 1

    def get(self, segment_id: str, index: int) -> np.ndarray | None:
        return self._items.get((segment_id, int(index)))

    def rename(self, old: str, new: str) -> None:
        """Re-key a segment's entries (insertion order, hence eviction order, kept)."""
        self._items = OrderedDict(((new if seg == old else seg, i), pts) for (seg, i), pts in self._items.items())
