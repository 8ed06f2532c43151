"""Scan Context (Kim & Kim, IROS 2018): the hand-crafted baseline, with its yaw search.

The sub-map is binned in polar coordinates around the keyframe origin into
``num_rings`` rings (radial bins up to ``max_range_m``) x ``num_sectors`` sectors
(azimuth bins); each cell holds the maximum point height above the sub-map's
ground level (0 where empty). A yaw rotation of the cloud is a circular shift
of the sectors, so two Scan Contexts are compared with the column-wise cosine
distance minimized over all shifts (:func:`distance`, :func:`distances`), which
also yields the relative yaw.

For the registry contract (a unit float32 vector compared by cosine similarity)
:meth:`ScanContext.compute` returns a yaw-invariant vector derived from the same
matrix: per ring, the magnitudes of the discrete Fourier transform along the
sectors (a circular shift only changes the phases), ring-normalized and then
L2-normalized as a whole. The first harmonic (index 0) is the ring key of the
original paper (the ring's mean height). Cosine similarity of these vectors is
exactly invariant to yaw rotations by multiples of 360/num_sectors degrees and
close to invariant in between; the full yaw search remains available for
re-ranking and is what the evaluation harness uses for this baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from automerge_core.descriptor._points import finite_points

__all__ = ["ScanContextConfig", "ScanContext", "distance", "distances", "estimate_ground_z"]


@dataclass
class ScanContextConfig:
    """Parameters of the Scan Context descriptor.

    num_rings: radial bins between 0 and ``max_range_m``.
    num_sectors: azimuth bins over 360 degrees (yaw resolution 360/num_sectors deg).
    max_range_m: points farther than this (horizontally) from the origin are ignored.
    num_harmonics: Fourier magnitudes kept per ring in the vector of ``compute``
        (at most num_sectors // 2 + 1).
    """

    num_rings: int = 20
    num_sectors: int = 60
    max_range_m: float = 80.0
    num_harmonics: int = 16


def estimate_ground_z(points: np.ndarray, *, percentile: float = 5.0) -> float:
    """Height of the ground under a sub-map: a low percentile of the point heights.

    Dense sub-maps are dominated by ground points, so a low percentile lands on
    the ground (slightly below its mean) and ignores a few outliers below it.
    """
    if len(points) == 0:
        return 0.0
    return float(np.percentile(points[:, 2], percentile))


class ScanContext:
    """The Scan Context descriptor; registry name ``"scancontext"``."""

    name = "scancontext"
    model_id = name  # no weights: the name says it all

    def __init__(self, config: ScanContextConfig | None = None) -> None:
        self.config = config or ScanContextConfig()
        c = self.config
        self.num_harmonics = min(c.num_harmonics, c.num_sectors // 2 + 1)
        self.dim = c.num_rings * self.num_harmonics

    def matrix(self, points: np.ndarray) -> np.ndarray:
        """The (num_rings, num_sectors) float32 Scan Context of a cloud in the keyframe frame."""
        c = self.config
        pts = finite_points(points)
        sc = np.zeros((c.num_rings, c.num_sectors), dtype=np.float32)
        if len(pts) == 0:
            return sc
        ground_z = estimate_ground_z(pts)
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = r < c.max_range_m
        pts, r = pts[keep], r[keep]
        ring = np.minimum((r / c.max_range_m * c.num_rings).astype(np.int64), c.num_rings - 1)
        azimuth = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi  # [0, 2pi]
        sector = (azimuth / (2 * np.pi) * c.num_sectors).astype(np.int64) % c.num_sectors
        height = np.maximum(pts[:, 2] - ground_z, 0.0).astype(np.float32)
        flat = sc.reshape(-1)
        np.maximum.at(flat, ring * c.num_sectors + sector, height)
        return sc

    def compute(self, points: np.ndarray) -> np.ndarray:
        """Yaw-invariant unit float32 vector (dim = num_rings * num_harmonics)."""
        return self.vector_from_matrix(self.matrix(points))

    def vector_from_matrix(self, sc: np.ndarray) -> np.ndarray:
        """The ``compute`` vector of an already computed Scan Context matrix."""
        mag = np.abs(np.fft.rfft(sc.astype(np.float64), axis=1))[:, : self.num_harmonics]
        mag /= sc.shape[1]
        vec = mag.reshape(-1)
        norm = np.linalg.norm(vec)
        if norm < 1e-12:
            vec = np.zeros_like(vec)
            vec[0] = 1.0
            return vec.astype(np.float32)
        return (vec / norm).astype(np.float32)


def distances(query: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scan Context distance from one matrix to many, with the exhaustive yaw search.

    query: (R, S) Scan Context; refs: (M, R, S). For every shift s the distance is
    1 - the sum of the cosine similarities of column j of ``query`` and column
    j - s of the reference (the query rotated by s sectors), divided by the number
    of columns non-empty in either. (The original divides by the columns non-empty
    in *both*, which lets two sparse matrices that share one column match
    perfectly; a column empty in only one of them counts here as dissimilar.)
    Computed for all shifts at once with FFTs.

    Returns (dist (M,) in [0, 1] (1 when nothing overlaps), shift (M,) int): the
    best distance and the shift, in sectors, of the query relative to the reference
    (a query cloud rotated by +k sectors of yaw gives shift k).
    """
    q = np.asarray(query, dtype=np.float64)
    refs = np.asarray(refs, dtype=np.float64)
    if refs.ndim == 2:
        refs = refs[None]
    num_sectors = q.shape[1]

    def col_normalize(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = np.linalg.norm(m, axis=-2, keepdims=True)
        valid = (n > 1e-12).astype(np.float64)
        return m / np.maximum(n, 1e-12), valid[..., 0, :]

    qn, qv = col_normalize(q)
    rn, rv = col_normalize(refs)
    fq = np.fft.rfft(qn, axis=-1)
    fr = np.fft.rfft(rn, axis=-1)
    # corr[m, s] = sum_j sum_r q[r, j] * ref[m, r, j - s]
    corr = np.fft.irfft((fq[None] * np.conj(fr)).sum(axis=1), n=num_sectors, axis=-1)
    both = np.fft.irfft(np.fft.rfft(qv)[None] * np.conj(np.fft.rfft(rv, axis=-1)), n=num_sectors, axis=-1)
    both = np.rint(both)
    union = qv.sum() + rv.sum(axis=1, keepdims=True) - both
    dist_all = np.where(union > 0.5, 1.0 - corr / np.maximum(union, 1.0), 1.0)
    shift = np.argmin(dist_all, axis=1)
    return dist_all[np.arange(len(refs)), shift], shift


def distance(a: np.ndarray, b: np.ndarray) -> tuple[float, int]:
    """Scan Context distance of two matrices with yaw search: (distance, shift in sectors)."""
    d, s = distances(a, b[None])
    return float(d[0]), int(s[0])
