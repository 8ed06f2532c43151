"""Binary PLY and PCD point clouds (x, y, z float32), readable by Open3D, CloudCompare,
MeshLab and PCL."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from automerge_core.errors import InputError

__all__ = ["write_ply", "read_ply", "write_pcd"]


def write_ply(path: str | Path, points: np.ndarray) -> None:
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(pts.tobytes())


def read_ply(path: str | Path) -> np.ndarray:
    """Read what write_ply writes (binary little-endian float x, y, z)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: only binary little-endian PLY is supported")
    n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
    return np.frombuffer(data[end + len(b"end_header\n"):], dtype="<f4", count=n * 3).reshape(n, 3)


def write_pcd(path: str | Path, points: np.ndarray) -> None:
    """A binary PCD v0.7 file (PCL's format) of (N, 3) points as float32 x, y, z."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(pts)}\nDATA binary\n"
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(pts.tobytes())
