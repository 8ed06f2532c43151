"""The point-array check every descriptor applies to its input cloud."""

from __future__ import annotations

import numpy as np

from automerge_core.errors import InputError

__all__ = ["finite_points"]


def finite_points(points: np.ndarray) -> np.ndarray:
    """The (M, 3) float64 finite rows of an (N, >= 3) point array (columns past z dropped).

    Rows with a NaN or Inf coordinate are dropped; an array of another shape raises
    InputError.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"expected an (N, 3) point array, got shape {pts.shape}")
    pts = pts[:, :3].astype(np.float64, copy=False)
    return pts[np.isfinite(pts).all(axis=1)]
