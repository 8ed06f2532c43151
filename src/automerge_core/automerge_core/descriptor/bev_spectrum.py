"""BEV spectrum: a hand-crafted descriptor that ignores lateral offsets and reverse traversals.

A robot that drives a street in the other lane, or the other way, sees the same
buildings from an origin a few metres to the side. Scan Context bins the cloud
in rings around that origin, so a 4 m lateral offset moves every nearby facade
into another ring: on the simulated demo city its top-1 retrieval across
segments drops from 0.96 (same direction) to 0.06 (reverse, opposite lane;
bench/bench_place_lanes.py).

This descriptor is built so that the offset does not matter:

1. a bird's-eye-view image of the sub-map, ``size_m`` x ``size_m`` in cells of
   ``cell_m``, each holding the highest point above the ground (clipped at
   ``max_height_m``), in the *travel frame* (x along the direction of travel);
2. a Hann window (so that structure entering or leaving the square changes the
   image gradually);
3. the magnitudes of its 2-D discrete Fourier transform at the lowest
   ``num_frequencies`` frequencies (one half plane: the other is its mirror),
   square-rooted (compresses the dominant low frequencies) and L2-normalized.

The magnitude of a Fourier transform does not change when the image is shifted
(only the phases do), so the vector is invariant to translations up to the
window's edge effects; a 180-degree rotation of a real image conjugates its
transform, so reverse traversals give exactly the same vector. It is *not*
invariant to other yaw rotations (a 10-degree rotation already loses most
matches): clouds must come in a frame that is consistent between visits, which
is why the agent computes it in the travel frame, not the sensor frame (robots
with differently mounted sensors then still agree). Use Scan Context or the
fused network where no such frame exists (single scans of a robot that turns in
place).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.descriptor._points import finite_points
from automerge_core.descriptor.scancontext import estimate_ground_z
from automerge_core.errors import ConfigError

__all__ = ["BevSpectrumConfig", "BevSpectrum"]


@dataclass
class BevSpectrumConfig:
    """Parameters of the BEV spectrum.

    size_m: side of the square bird's-eye view, centred on the keyframe [m].
    cell_m: cell size of the view [m].
    max_height_m: heights above the ground are clipped here [m] (taller buildings
        would dominate the spectrum, and what lies higher depends on the sensor's
        upper field of view).
    num_frequencies: K; frequencies -K..K (along travel) x 0..K (across) are kept,
        i.e. wavelengths down to size_m / K. dim = (2K + 1) (K + 1).
    """

    size_m: float = 80.0
    cell_m: float = 1.0
    max_height_m: float = 8.0
    num_frequencies: int = 12

    def validate(self) -> None:
        cells = self.size_m / self.cell_m
        if self.cell_m <= 0 or self.max_height_m <= 0 or cells < 8:
            raise ConfigError("bev_spectrum: cell_m, max_height_m > 0 and size_m >= 8 cells required")
        if not 1 <= self.num_frequencies < cells / 2:
            raise ConfigError("bev_spectrum.num_frequencies must be in [1, cells / 2)")


class BevSpectrum:
    """The BEV spectrum descriptor; registry name ``"bev_spectrum"``."""

    name = "bev_spectrum"
    model_id = name  # no weights: the name says it all

    def __init__(self, config: BevSpectrumConfig | None = None) -> None:
        self.config = config or BevSpectrumConfig()
        self.config.validate()
        self.cells = int(round(self.config.size_m / self.config.cell_m))
        k = self.config.num_frequencies
        self.dim = (2 * k + 1) * (k + 1)
        window = np.hanning(self.cells)
        self._window = np.outer(window, window)
        # rows -K..K of the (cells, cells // 2 + 1) half-plane spectrum (negative ones wrap around)
        self._rows = np.r_[np.arange(self.cells - k, self.cells), np.arange(0, k + 1)]

    def image(self, points: np.ndarray) -> np.ndarray:
        """(cells, cells) bird's-eye view: highest point above the ground per cell (0 where empty)."""
        pts = finite_points(points)
        c = self.config
        img = np.zeros(self.cells * self.cells)
        if len(pts) == 0:
            return img.reshape(self.cells, self.cells)
        ij = np.floor((pts[:, :2] + 0.5 * c.size_m) / c.cell_m).astype(np.int64)
        inside = ((ij >= 0) & (ij < self.cells)).all(axis=1)
        height = np.clip(pts[inside, 2] - estimate_ground_z(pts), 0.0, c.max_height_m)
        np.maximum.at(img, ij[inside, 0] * self.cells + ij[inside, 1], height)
        return img.reshape(self.cells, self.cells)

    def compute(self, points: np.ndarray) -> np.ndarray:
        """(dim,) unit float32 vector of an (N, 3) cloud in the travel frame."""
        k = self.config.num_frequencies
        spectrum = np.abs(np.fft.rfft2(self.image(points) * self._window))
        vec = np.sqrt(spectrum[self._rows, : k + 1]).reshape(-1)
        norm = np.linalg.norm(vec)
        if norm < 1e-12:  # empty view: a fixed unit vector, dissimilar to real places
            vec = np.zeros(self.dim)
            vec[0] = 1.0
            return vec.astype(np.float32)
        return (vec / norm).astype(np.float32)
