"""g2o pose graphs (3-D): ``VERTEX_SE3:QUAT`` and ``EDGE_SE3:QUAT`` lines.

The format g2o, GTSAM (``gtsam.readG2o(path, is3D=True)``), Ceres' pose-graph examples
and most SLAM back ends read. A vertex is ``id x y z qx qy qz qw``; an edge is
``id_from id_to x y z qx qy qz qw`` (the pose of ``id_to`` in the frame of ``id_from``)
followed by the 21 upper-triangular entries of its 6x6 information matrix, rows and
columns ordered (x, y, z, roll, pitch, yaw) as g2o orders them: translation first.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from automerge_core.geometry import T_to_xyz_quat

__all__ = ["write_g2o", "information_from_sigmas"]


def information_from_sigmas(sigma_m: float, sigma_rad: float) -> np.ndarray:
    """The (6, 6) information matrix, g2o order, of independent per-axis standard deviations."""
    return np.diag([1.0 / sigma_m**2] * 3 + [1.0 / sigma_rad**2] * 3)


def _pose(T: np.ndarray) -> str:
    xyz, q = T_to_xyz_quat(np.asarray(T, dtype=np.float64))
    return " ".join(f"{v:.9g}" for v in (*xyz, *q))


def write_g2o(path: str | Path, vertices: dict[int, np.ndarray],
              edges: Iterable[tuple[int, int, np.ndarray, np.ndarray]]) -> Path:
    """Write vertices (id -> (4, 4) pose) and edges (id_from, id_to, (4, 4) T_from_to,
    (6, 6) information in g2o order) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iu = np.triu_indices(6)
    with path.open("w") as f:
        for vid in sorted(vertices):
            f.write(f"VERTEX_SE3:QUAT {vid} {_pose(vertices[vid])}\n")
        for a, b, T_ab, info in edges:
            upper = " ".join(f"{v:.9g}" for v in np.asarray(info, dtype=np.float64)[iu])
            f.write(f"EDGE_SE3:QUAT {a} {b} {_pose(T_ab)} {upper}\n")
    return path
