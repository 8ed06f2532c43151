"""KITTI odometry sequences: ``velodyne/NNNNNN.bin`` scans, ``poses.txt``, ``calib.txt``, ``times.txt``.

Layout of one sequence directory::

    velodyne/NNNNNN.bin   float32 x, y, z, reflectance per point (LiDAR frame)
    poses.txt             one row-major 3x4 pose per frame, left-camera frame
    calib.txt             ``Tr:`` LiDAR -> left camera (3x4)
    times.txt             frame timestamps in seconds

Poses in ``poses.txt`` are camera poses ``P`` (camera of frame k in the camera
frame of frame 0). The LiDAR pose is ``T_world_lidar = inv(Tr) @ P @ Tr``, so the
world frame is the LiDAR frame of frame 0. Frames are matched to poses and
stamps by the number in the scan file name, so sparse sequences (only some
``.bin`` files present) keep the right pose for each scan.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from decimal import Decimal
from pathlib import Path

import numpy as np

from automerge_core.errors import InputError
from automerge_core.types import Scan

__all__ = [
    "read_kitti_sequence",
    "iter_kitti_sequence",
    "read_kitti_bin",
    "read_kitti_calib_Tr",
    "read_kitti_poses",
    "write_kitti_poses",
    "write_kitti_sequence",
]

log = logging.getLogger(__name__)


def read_kitti_bin(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float64, reflectance (N,) float64) of one velodyne .bin file."""
    raw = np.fromfile(str(path), dtype=np.float32)
    if raw.size % 4:
        raise InputError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16")
    raw = raw.reshape(-1, 4)
    keep = np.isfinite(raw).all(axis=1)
    raw = raw[keep]
    return raw[:, :3].astype(np.float64), raw[:, 3].astype(np.float64)


def read_kitti_calib_Tr(path: str | Path) -> np.ndarray | None:
    """The 4x4 ``Tr`` (LiDAR -> left camera) of a calib.txt, or None when the file or line is missing."""
    path = Path(path)
    if not path.is_file():
        return None
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            vals = np.array(rest.split(), dtype=np.float64)
            if vals.size != 12:
                raise InputError(f"{path}: Tr has {vals.size} values, expected 12")
            T = np.eye(4)
            T[:3, :4] = vals.reshape(3, 4)
            return T
    return None


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) poses of a KITTI poses.txt (as stored: left-camera frame)."""
    vals = np.loadtxt(str(path), dtype=np.float64, ndmin=2)
    if vals.shape[1] != 12:
        raise InputError(f"{path}: rows have {vals.shape[1]} values, expected 12")
    T = np.tile(np.eye(4), (len(vals), 1, 1))
    T[:, :3, :4] = vals.reshape(-1, 3, 4)
    return T


def write_kitti_poses(path: str | Path, T: np.ndarray) -> Path:
    """(N, 4, 4) poses as a KITTI poses file: one line per pose, the 3x4 [R | t] row by row
    (what evo's ``evo_ape kitti`` and the KITTI devkit read)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(T, dtype=np.float64)[:, :3, :4].reshape(-1, 12), fmt="%.9g")
    return path


def _lidar_poses(seq_dir: Path) -> np.ndarray | None:
    poses_path = seq_dir / "poses.txt"
    if not poses_path.is_file():
        return None
    Tr = read_kitti_calib_Tr(seq_dir / "calib.txt")
    if Tr is None:
        log.warning("%s: no Tr in calib.txt; poses are not available in the LiDAR frame", seq_dir)
        return None
    P = read_kitti_poses(poses_path)
    Tr_inv = np.linalg.inv(Tr)
    return Tr_inv @ P @ Tr


def _stamps_ns(seq_dir: Path, frame_ids: Sequence[int]) -> np.ndarray:
    times_path = seq_dir / "times.txt"
    if times_path.is_file():
        # Decimal keeps nanoseconds exact for epoch-sized stamps.
        lines = [ln.split()[0] for ln in times_path.read_text().splitlines() if ln.strip()]
        if len(lines) > max(frame_ids, default=-1):
            return np.array(
                [int((Decimal(lines[i]) * 10**9).to_integral_value()) for i in frame_ids],
                dtype=np.int64,
            )
        log.warning("%s: times.txt is shorter than the frames; using 10 Hz stamps", seq_dir)
    return np.asarray(frame_ids, dtype=np.int64) * 100_000_000


def iter_kitti_sequence(seq_dir: str | Path) -> Iterator[tuple[Scan, np.ndarray | None]]:
    """Yield (Scan, T_world_lidar or None) per scan file of a KITTI sequence, in frame order.

    ``Scan.times_s`` is None (KITTI scans are already motion-compensated) and
    ``Scan.intensity`` holds the reflectance. The pose is None when the
    sequence has no poses.txt, no ``Tr`` calibration, or no row for that frame.
    """
    seq_dir = Path(seq_dir)
    vel = seq_dir / "velodyne"
    if not vel.is_dir():
        raise InputError(f"{seq_dir}: no velodyne/ directory")
    files = sorted(vel.glob("*.bin"), key=lambda p: int(p.stem))
    frame_ids = [int(p.stem) for p in files]
    poses = _lidar_poses(seq_dir)
    stamps = _stamps_ns(seq_dir, frame_ids)
    for path, fid, stamp in zip(files, frame_ids, stamps):
        points, refl = read_kitti_bin(path)
        T = poses[fid].copy() if poses is not None and fid < len(poses) else None
        yield Scan(stamp_ns=int(stamp), points=points, times_s=None, intensity=refl), T


def read_kitti_sequence(seq_dir: str | Path) -> list[tuple[Scan, np.ndarray | None]]:
    """All (Scan, T_world_lidar or None) pairs of a KITTI sequence (see iter_kitti_sequence)."""
    return list(iter_kitti_sequence(seq_dir))


def write_kitti_sequence(
    out_dir: str | Path,
    points_list: Sequence[np.ndarray],
    T_world_lidar: Sequence[np.ndarray] | np.ndarray | None = None,
    *,
    stamps_ns: Sequence[int] | np.ndarray | None = None,
    intensity_list: Sequence[np.ndarray | None] | None = None,
) -> Path:
    """Write scans as a KITTI sequence directory and return it.

    points_list: per frame an (N, 3) array (LiDAR frame), written as float32
        x, y, z, reflectance (``intensity_list`` or zeros).
    T_world_lidar: per frame a 4x4 LiDAR pose, or None for no poses.txt. Written
        with an identity ``Tr`` in calib.txt, so the poses read back unchanged.
    stamps_ns: per frame stamp; default 10 Hz from 0. times.txt holds seconds.
    """
    out = Path(out_dir)
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    n = len(points_list)
    for i, pts in enumerate(points_list):
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        rec = np.zeros((len(pts), 4), dtype=np.float32)
        rec[:, :3] = pts
        if intensity_list is not None and intensity_list[i] is not None:
            rec[:, 3] = np.asarray(intensity_list[i], dtype=np.float32).reshape(-1)
        rec.tofile(str(out / "velodyne" / f"{i:06d}.bin"))
    if stamps_ns is None:
        stamps = np.arange(n, dtype=np.int64) * 100_000_000
    else:
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if len(stamps) != n:
            raise InputError(f"{len(stamps)} stamps for {n} scans")
    # exact decimal seconds (no float rounding of epoch stamps)
    (out / "times.txt").write_text(
        "".join(f"{'-' if s < 0 else ''}{abs(int(s)) // 10**9}.{abs(int(s)) % 10**9:09d}\n" for s in stamps)
    )
    ident = " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(-1))
    (out / "calib.txt").write_text(f"Tr: {ident}\n")
    if T_world_lidar is not None:
        T = np.asarray(T_world_lidar, dtype=np.float64).reshape(-1, 4, 4)
        if len(T) != n:
            raise InputError(f"{len(T)} poses for {n} scans")
        rows = T[:, :3, :4].reshape(n, 12)
        (out / "poses.txt").write_text(
            "".join(" ".join(f"{v:.12e}" for v in r) + "\n" for r in rows)
        )
    return out
