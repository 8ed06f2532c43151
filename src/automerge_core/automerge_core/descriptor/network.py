"""The paper's fusion-enhanced place descriptor (AutoMerge, Section IV), in torch.

Two branches see the same sub-map (keyframe frame, z up):

* point branch: PointNetVLAD-style preprocessing (points inside an
  ``point_box_m`` x ``point_box_m`` box, ground removed, yaw canonicalized, a fixed
  number of points, coordinates scaled to [-1, 1]), a shared per-point MLP
  (PointNet local features), NetVLAD, a fully connected layer.
  Yaw handling: the cloud is rotated onto its dominant edge orientation modulo
  90 deg (:func:`edge_yaw`: facades and kerbs of a street grid; for crops 3 m
  apart on the demo city it agrees within 2.9 deg in 9 of 10 keyframes, steadier
  than the principal axis of the point spread: docs/results.md), the box is
  cut in that frame, and the points
  are symmetrized (a quarter of them plus their copies rotated by 90, 180 and 270
  deg, which removes the ambiguity of that orientation): the point input is exactly
  invariant to yaw, up to the stability of the orientation under noise and
  translation. Next to the NetVLAD vector the FC layer sees the *BEV spectrum
  magnitudes* of the same points (:func:`preprocess_bev`, a Fourier-Mellin
  construction): the magnitude of the 2-D Fourier transform of a bird's-eye height
  image ignores where the keyframe stands (a shift changes only phases), and on a
  polar grid of frequencies a yaw rotation becomes a cyclic shift along the angle,
  whose DFT magnitudes ignore it too (exactly for 180 deg, otherwise up to the
  image's cells: cosine above 0.995 in the tests). The projection, seen from the keyframe's
  origin, changes when a robot drives the other lane; this part does not. On the
  validation city the hand-crafted vector alone has a Recall@1 of 0.87 (model card;
  what it added to the network: docs/results.md).
* projection branch: spherical projection of the points within
  ``proj_max_range_m`` (rows: elevation, columns: azimuth; channels: nearness,
  height above ground, occupancy), convolutions with circular padding along the
  azimuth and strides only along the elevation (a yaw rotation by a multiple of
  360/proj_cols degrees shifts the feature columns and nothing else), max over
  elevation, NetVLAD over the azimuth columns (a sum over columns, so invariant to
  their cyclic shift) next to the magnitudes of the lowest ``proj_fourier_terms``
  Fourier terms of every feature channel along the azimuth (also invariant to the
  cyclic shift, but they keep where the columns are relative to each other, which
  a bag of columns forgets), a fully connected layer.

Fusion, as the paper writes it: each branch vector (``branch_dim``) is viewed as
a matrix V of ``attention_channels`` channels; channel self-attention
``V_SA = V + gamma * softmax(V V^T)^T V`` with a learned scalar gamma per branch;
the concatenation V_cat (2 * attention_channels channels) is reweighted by
cross-attention ``E = V_cat V_cat^T``, ``alpha_corr = E (x) AvgPool(E)`` (matrix
product of E with its row means), ``alpha_w = sigmoid(W alpha_corr)``,
``V_CA = alpha_w (.) V_cat``; the flattened V_CA is L2-normalized
(``out_dim = 2 * branch_dim``).

Output dimension 256 (paper: 1024): 1 KiB per descriptor on the wire, and it
keeps the FC layers, the server's difference matrices and the CPU cost small;
the retrieval sets of this project (thousands of keyframes per city) do not
need more.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.ndimage import map_coordinates
from torch import nn
from torch.nn import functional as F

from automerge_core.config import from_dict, to_dict
from automerge_core.descriptor._points import finite_points
from automerge_core.descriptor.bev_spectrum import BevSpectrum, BevSpectrumConfig
from automerge_core.descriptor.scancontext import estimate_ground_z
from automerge_core.errors import ConfigError
from automerge_core.geometry import principal_yaw

__all__ = [
    "NetworkConfig",
    "FusionNet",
    "NetVLAD",
    "AttentionFusion",
    "NetworkDescriptor",
    "preprocess_points",
    "preprocess_projection",
    "preprocess_bev",
    "save_model",
    "load_model",
    "weights_digest",
]


@dataclass
class NetworkConfig:
    """Architecture and preprocessing of the fused network.

    point_box_m: side of the square box (centred on the keyframe) whose points the
        point branch sees [m].
    num_points: fixed point count of the point branch (a quarter sampled, the rest
        their copies rotated by 90, 180 and 270 degrees).
    ground_clearance_m: points lower than this above the estimated ground are
        removed for the point branch [m].
    max_height_m: points higher than this above the estimated ground are ignored
        by both branches [m]. Sensor independence: what lies higher depends on the
        sensor's upper field of view (a 64-beam sensor with +2 deg sees little above
        ~5 m along a street, a 16- or 128-beam one with +15..22 deg sees roofs), so
        the network only sees the band every sensor model covers.
    point_mlp: widths of the shared per-point MLP (PointNet local features).
    point_clusters: NetVLAD clusters of the point branch.
    proj_max_range_m: range of the points the spherical projection sees [m].
    proj_min_range_m: points closer than this are ignored by the projection [m].
    proj_rows: elevation bins of the spherical projection.
    proj_cols: azimuth bins (exact yaw equivariance for multiples of 360/proj_cols deg).
    proj_elevation_min_deg: lowest elevation of the projection [deg].
    proj_elevation_max_deg: highest elevation of the projection [deg].
    proj_channels: widths of the projection branch's conv layers (each after the
        first halves the rows).
    proj_clusters: NetVLAD clusters of the projection branch.
    proj_fourier_terms: azimuth Fourier magnitudes per feature channel next to the
        NetVLAD vector (0: NetVLAD alone).
    bev_radius_m: radius of the disc of the bird's-eye height image of the BEV
        spectrum (raised-cosine window, so what enters or leaves the disc changes
        the image gradually) [m].
    bev_cell_m: cell size of that image [m].
    bev_radii: radial frequencies 1..bev_radii of the polar spectrum (cycles per
        image diameter; wavelengths down to 2 * bev_radius_m / bev_radii).
    bev_angles: angles of the polar spectrum over [0, 180) deg (the magnitude of a
        real image's spectrum is point symmetric).
    bev_harmonics: DFT magnitudes 0..bev_harmonics along the angle per radius, fed
        to the point branch's FC layer (0: no BEV spectrum).
    branch_dim: output of each branch's fully connected layer.
    attention_channels: channels each branch vector is split into for the attention
        fusion (must divide branch_dim).
    """

    point_box_m: float = 80.0
    num_points: int = 4096
    ground_clearance_m: float = 0.4
    max_height_m: float = 5.0
    point_mlp: tuple[int, ...] = (32, 64, 64)
    point_clusters: int = 16
    proj_max_range_m: float = 50.0
    proj_min_range_m: float = 0.5
    proj_rows: int = 32
    proj_cols: int = 120
    proj_elevation_min_deg: float = -25.0
    proj_elevation_max_deg: float = 45.0
    proj_channels: tuple[int, ...] = (16, 32, 64, 128)
    proj_clusters: int = 16
    proj_fourier_terms: int = 8
    bev_radius_m: float = 40.0
    bev_cell_m: float = 1.0
    bev_radii: int = 24
    bev_angles: int = 64
    bev_harmonics: int = 8
    branch_dim: int = 128
    attention_channels: int = 16

    def __post_init__(self) -> None:
        if self.branch_dim % self.attention_channels:
            raise ConfigError("branch_dim must be a multiple of attention_channels")
        if self.num_points % 4:
            raise ConfigError("num_points must be a multiple of 4 (the 90-degree copies)")
        if self.bev_harmonics and not (self.bev_radii < self.bev_radius_m / self.bev_cell_m
                                       and 2 * self.bev_harmonics < self.bev_angles):
            raise ConfigError("bev_radii < bev_radius_m / bev_cell_m and bev_harmonics < bev_angles / 2 required")

    @property
    def bev_shape(self) -> tuple[int, int]:
        return (self.bev_radii, self.bev_harmonics + 1) if self.bev_harmonics else (0, 0)

    @property
    def out_dim(self) -> int:
        return 2 * self.branch_dim


# ----------------------------------------------------------------------------- preprocessing


def edge_yaw(xy: np.ndarray, cell_m: float = 0.5) -> float:
    """Dominant orientation [rad] of the edges in a bird's-eye occupancy image, modulo 90 deg.

    Gradients of the (smoothed) occupancy grid, their angles quadrupled and averaged
    with squared-magnitude weights (a 4-fold circular mean), so the walls of a street
    grid, whichever of them a crop sees, vote for the same angle. The grid is laid
    in the points' principal frame, so the result turns exactly with the points.
    """
    from scipy.ndimage import gaussian_filter

    if len(xy) < 3:
        return 0.0
    base = principal_yaw(xy)
    if np.isnan(base):  # no principal axis: any frame serves
        base = 0.0
    c, s = np.cos(base), np.sin(base)
    local = np.column_stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]])
    # cells counted from the centroid: a 180-deg flip of the frame maps the grid onto itself
    ij = np.floor((local - local.mean(axis=0)) / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    grid = np.zeros(tuple(ij.max(axis=0) + 3), dtype=np.float32)
    grid[ij[:, 0] + 1, ij[:, 1] + 1] = 1.0
    grid = gaussian_filter(grid, 1.0)
    gx, gy = np.gradient(grid)
    w = gx * gx + gy * gy
    theta4 = 4.0 * np.arctan2(gy, gx)
    return base + 0.25 * float(np.arctan2((w * np.sin(theta4)).sum(), (w * np.cos(theta4)).sum()))


def preprocess_points(
    points: np.ndarray, cfg: NetworkConfig, rng: np.random.Generator | None = None
) -> np.ndarray:
    """(num_points, 3) float32 input of the point branch (see the module docstring).

    rng: point sampling; None samples deterministically (seed 0) so that the
    same cloud always gives the same descriptor.
    """
    pts = finite_points(points)
    rng = rng if rng is not None else np.random.default_rng(0)
    out = np.zeros((cfg.num_points, 3), dtype=np.float32)
    if len(pts) == 0:
        return out
    half = 0.5 * cfg.point_box_m
    ground_z = estimate_ground_z(pts)
    pts = pts[(pts[:, 2] > ground_z + cfg.ground_clearance_m) & (pts[:, 2] < ground_z + cfg.max_height_m)]
    # edge orientation of the points in the box's inscribed disc (a yaw-invariant set),
    # then the box in that canonical frame: the whole input is yaw invariant
    disc = np.hypot(pts[:, 0], pts[:, 1]) < half
    yaw = edge_yaw(pts[disc, :2])
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * pts[:, 0] + s * pts[:, 1]
    y = -s * pts[:, 0] + c * pts[:, 1]
    keep = np.flatnonzero((np.abs(x) < half) & (np.abs(y) < half))
    if len(keep) == 0:
        return out
    n = cfg.num_points // 4
    idx = keep[rng.choice(len(keep), n, replace=len(keep) < n)]
    sample = np.column_stack([x[idx], y[idx], (pts[idx, 2] - ground_z) / cfg.max_height_m * half]) / half
    for k in range(4):  # the copies turned by k * 90 deg: (x, y) -> (-y, x) per turn
        out[k * n : (k + 1) * n] = sample
        sample = np.column_stack([-sample[:, 1], sample[:, 0], sample[:, 2]])
    return out


def preprocess_projection(points: np.ndarray, cfg: NetworkConfig) -> np.ndarray:
    """(3, proj_rows, proj_cols) float32 spherical projection (see the module docstring).

    Per pixel the nearest point wins; channels: 1 - range/max_range, height above
    ground / max_height_m, occupancy. Column j covers azimuth [-pi + j*dA, -pi + (j+1)*dA).
    """
    pts = finite_points(points)
    img = np.zeros((3, cfg.proj_rows, cfg.proj_cols), dtype=np.float32)
    if len(pts) == 0:
        return img
    ground_z = estimate_ground_z(pts)
    pts = pts[pts[:, 2] < ground_z + cfg.max_height_m]
    r = np.linalg.norm(pts, axis=1)
    keep = (r < cfg.proj_max_range_m) & (r > cfg.proj_min_range_m)
    pts, r = pts[keep], r[keep]
    elevation = np.degrees(np.arcsin(np.clip(pts[:, 2] / r, -1.0, 1.0)))
    span = cfg.proj_elevation_max_deg - cfg.proj_elevation_min_deg
    row = np.floor((elevation - cfg.proj_elevation_min_deg) / span * cfg.proj_rows).astype(np.int64)
    ok = (row >= 0) & (row < cfg.proj_rows)
    pts, r, row = pts[ok], r[ok], row[ok]
    azimuth = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi
    col = np.floor(azimuth / (2 * np.pi) * cfg.proj_cols).astype(np.int64) % cfg.proj_cols
    flat = row * cfg.proj_cols + col
    size = cfg.proj_rows * cfg.proj_cols
    r_min = np.full(size, np.inf)
    np.minimum.at(r_min, flat, r)
    win = np.flatnonzero(r <= r_min[flat])  # the nearest point of each pixel
    near = np.zeros(size, dtype=np.float32)
    height = np.zeros(size, dtype=np.float32)
    near[flat[win]] = 1.0 - r[win] / cfg.proj_max_range_m
    height[flat[win]] = (pts[win, 2] - ground_z) / cfg.max_height_m
    img[0] = near.reshape(cfg.proj_rows, cfg.proj_cols)
    img[1] = height.reshape(cfg.proj_rows, cfg.proj_cols)
    img[2] = (img[0] > 0).astype(np.float32)
    return img


@functools.lru_cache(maxsize=8)
def _bev_grid(radius_m: float, cell_m: float, max_height_m: float, radii: int,
              angles: int) -> tuple[BevSpectrum, np.ndarray, np.ndarray]:
    """(height image maker, window, polar sample coordinates into the centred spectrum)."""
    image = BevSpectrum(BevSpectrumConfig(size_m=2 * radius_m, cell_m=cell_m, max_height_m=max_height_m,
                                          num_frequencies=1))
    n = image.cells
    yy, xx = (np.mgrid[0:n, 0:n] + 0.5) * cell_m - radius_m
    r = np.hypot(xx, yy)
    window = np.where(r < radius_m, 0.5 * (1 + np.cos(np.pi * r / radius_m)), 0.0)
    theta = np.pi * np.arange(angles) / angles
    rho = np.arange(1, radii + 1)[:, None]
    coords = np.stack([n // 2 + rho * np.sin(theta), n // 2 + rho * np.cos(theta)]).reshape(2, -1)
    return image, window, coords


def preprocess_bev(points: np.ndarray, cfg: NetworkConfig) -> np.ndarray:
    """(bev_radii, bev_harmonics + 1) float32 BEV spectrum magnitudes (module docstring).

    Image: the highest point above the ground per cell, clipped at max_height_m
    (:meth:`BevSpectrum.image`), in the windowed disc; the square roots of its Fourier
    magnitudes (compressing the dominant low frequencies) sampled on the polar grid;
    per radius, the DFT magnitudes along the angle; L2-normalized as a whole.
    """
    out = np.zeros(cfg.bev_shape, dtype=np.float32)
    if not cfg.bev_harmonics:
        return out
    image, window, coords = _bev_grid(cfg.bev_radius_m, cfg.bev_cell_m, cfg.max_height_m,
                                      cfg.bev_radii, cfg.bev_angles)
    # image() checks the shape and drops non-finite points; an empty cloud gives zeros
    spectrum = np.abs(np.fft.fftshift(np.fft.fft2(image.image(points) * window)))
    polar = np.sqrt(map_coordinates(spectrum, coords, order=1)).reshape(cfg.bev_radii, cfg.bev_angles)
    v = np.abs(np.fft.rfft(polar, axis=1))[:, : cfg.bev_harmonics + 1]
    norm = np.linalg.norm(v)
    if norm > 1e-12:
        out[:] = v / norm
    return out


# ----------------------------------------------------------------------------- modules


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelovic et al.) over a set of local features (B, N, C) -> (B, K * C).

    Permutation invariant over N (a soft-assigned sum), intra-normalized per
    cluster, then L2-normalized.
    """

    def __init__(self, dim: int, clusters: int) -> None:
        super().__init__()
        self.assign = nn.Linear(dim, clusters)
        self.centroids = nn.Parameter(torch.randn(clusters, dim) * 0.1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(x, dim=2)
        a = F.softmax(self.assign(x), dim=2)  # (B, N, K)
        vlad = torch.bmm(a.transpose(1, 2), x) - a.sum(dim=1).unsqueeze(2) * self.centroids[None]
        vlad = F.normalize(vlad, dim=2).flatten(1)
        return F.normalize(vlad, dim=1)


class PointBranch(nn.Module):
    """Shared per-point MLP (PointNet) + NetVLAD, next to the BEV spectrum magnitudes,
    + FC: (B, N, 3), (B, R, H) -> (B, branch_dim)."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for w in cfg.point_mlp:
            layers += [nn.Linear(width, w), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            width = w
        self.mlp = nn.Sequential(*layers)
        self.vlad = NetVLAD(width, cfg.point_clusters)
        bev_r, bev_h = cfg.bev_shape
        # standardized per feature: places differ by a few percent of these magnitudes
        # (cosine 0.98-0.99 between unrelated places), which a plain FC would not see
        self.bev_norm = nn.BatchNorm1d(bev_r * bev_h) if bev_r * bev_h else nn.Identity()
        self.fc = nn.Linear(width * cfg.point_clusters + bev_r * bev_h, cfg.branch_dim)

    def forward(self, points: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        b, n, _ = points.shape
        local = self.mlp(points.reshape(b * n, 3)).reshape(b, n, -1)
        return self.fc(torch.cat([self.vlad(local), self.bev_norm(bev.flatten(1))], dim=1))


class _CircularConv(nn.Module):
    """3x3 conv, circular padding along azimuth (last axis), zeros along elevation."""

    def __init__(self, cin: int, cout: int, row_stride: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=(row_stride, 1), padding=(1, 0))
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(F.pad(x, (1, 1, 0, 0), mode="circular"))), inplace=True)


class ProjectionBranch(nn.Module):
    """Yaw-equivariant convs + NetVLAD over azimuth columns and their azimuth Fourier
    magnitudes + FC: (B, 3, H, W) -> (B, branch_dim)."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        convs = []
        width = 3
        for i, w in enumerate(cfg.proj_channels):
            convs.append(_CircularConv(width, w, 1 if i == 0 else 2))
            width = w
        self.convs = nn.Sequential(*convs)
        self.vlad = NetVLAD(width, cfg.proj_clusters)
        self.fourier_terms = cfg.proj_fourier_terms
        self.fc = nn.Linear(width * (cfg.proj_clusters + cfg.proj_fourier_terms), cfg.branch_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        columns = self.convs(image).amax(dim=2)  # (B, C, W): equivariant to column shifts
        v = self.vlad(columns.transpose(1, 2))
        if self.fourier_terms:
            # a cyclic shift of the columns only changes the phases of their DFT
            spectrum = torch.fft.rfft(columns, dim=2)[:, :, : self.fourier_terms].abs()
            v = torch.cat([v, F.normalize(spectrum.flatten(1), dim=1)], dim=1)
        return self.fc(v)


class ChannelSelfAttention(nn.Module):
    """V_SA = V + gamma * softmax(V V^T)^T V over the channels of V (B, C, L); gamma learned."""

    def __init__(self) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        attention = F.softmax(torch.bmm(v, v.transpose(1, 2)), dim=-1)  # (B, C, C)
        return v + self.gamma * torch.bmm(attention.transpose(1, 2), v)


class AttentionFusion(nn.Module):
    """Self-attention per branch, then cross-attention reweighting of the concatenation.

    E = V_cat V_cat^T; alpha_corr = E (x) AvgPool(E); alpha_w = sigmoid(W alpha_corr);
    V_CA = alpha_w (.) V_cat; output: L2-normalized flattened V_CA.
    """

    def __init__(self, branch_dim: int, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.sa_point = ChannelSelfAttention()
        self.sa_proj = ChannelSelfAttention()
        self.w = nn.Linear(2 * channels, 2 * channels)

    def forward(self, v_point: torch.Tensor, v_proj: torch.Tensor) -> torch.Tensor:
        b = v_point.shape[0]
        vp = self.sa_point(v_point.reshape(b, self.channels, -1))
        vr = self.sa_proj(v_proj.reshape(b, self.channels, -1))
        v_cat = torch.cat([vp, vr], dim=1)  # (B, 2C, L)
        e = torch.bmm(v_cat, v_cat.transpose(1, 2))  # (B, 2C, 2C)
        pooled = e.mean(dim=2, keepdim=True)  # AvgPool(E): (B, 2C, 1)
        alpha_corr = torch.bmm(e, pooled).squeeze(2)  # (B, 2C)
        alpha_w = torch.sigmoid(self.w(alpha_corr))
        v_ca = alpha_w.unsqueeze(2) * v_cat
        return F.normalize(v_ca.flatten(1), dim=1)


class FusionNet(nn.Module):
    """The whole network: forward(points, image, bev) -> dict of unit vectors
    ``fused`` (B, out_dim), ``point`` and ``projection`` (B, branch_dim)."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.point = PointBranch(cfg)
        self.projection = ProjectionBranch(cfg)
        self.fusion = AttentionFusion(cfg.branch_dim, cfg.attention_channels)

    def forward(self, points: torch.Tensor, image: torch.Tensor, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        vp = self.point(points, bev)
        vr = self.projection(image)
        return {
            "fused": self.fusion(vp, vr),
            "point": F.normalize(vp, dim=1),
            "projection": F.normalize(vr, dim=1),
        }


# ----------------------------------------------------------------------------- checkpoints


def save_model(path: str | Path, model: FusionNet, meta: dict[str, Any] | None = None) -> None:
    """Weights-only file (what ships): config, state dict, metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save({"format": "automerge-fusionnet-1", "config": to_dict(model.cfg),
                "state_dict": state, "meta": meta or {}}, path)


def load_model(path: str | Path) -> tuple[FusionNet, dict[str, Any]]:
    """(model in eval mode, metadata) from a file of :func:`save_model` or a training checkpoint."""
    from automerge_core.descriptor import DescriptorWeightsError

    try:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
        cfg = from_dict(NetworkConfig, {"bev_harmonics": 0, **blob["config"]})  # older files: none
        model = FusionNet(cfg)
        model.load_state_dict(blob["state_dict"])
    except (OSError, KeyError, RuntimeError, ConfigError) as exc:
        raise DescriptorWeightsError(f"cannot load descriptor weights {path}: {exc}") from exc
    model.eval()
    return model, dict(blob.get("meta", {}))


def weights_digest(model: nn.Module) -> str:
    """First 12 hex digits of a SHA-256 over the model's parameters and buffers."""
    import hashlib

    h = hashlib.sha256()
    for key, tensor in sorted(model.state_dict().items()):
        h.update(key.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


class NetworkDescriptor:
    """A registry entry backed by :class:`FusionNet` ("fused", "point" or "projection")."""

    def __init__(self, model: FusionNet, branch: str = "fused", meta: dict[str, Any] | None = None) -> None:
        if branch not in ("fused", "point", "projection"):
            raise ConfigError(f"unknown branch {branch!r}")
        self.model = model.eval()
        self.cfg = model.cfg
        self.name = branch
        self.meta = meta or {}
        self.dim = self.cfg.out_dim if branch == "fused" else self.cfg.branch_dim
        self.model_id = f"{branch}@{weights_digest(self.model)}"

    @classmethod
    def from_checkpoint(cls, path: str | Path, branch: str = "fused") -> NetworkDescriptor:
        model, meta = load_model(path)
        return cls(model, branch, meta)

    def inputs(self, clouds: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Network inputs (points, image, bev) of a batch of clouds (deterministic preprocessing)."""
        pts = np.stack([preprocess_points(c, self.cfg) for c in clouds])
        img = np.stack([preprocess_projection(c, self.cfg) for c in clouds])
        bev = np.stack([preprocess_bev(c, self.cfg) for c in clouds])
        return torch.from_numpy(pts), torch.from_numpy(img), torch.from_numpy(bev)

    def compute_batch(self, clouds: list[np.ndarray]) -> np.ndarray:
        """(B, dim) float32 unit vectors of a batch of clouds."""
        if not clouds:
            return np.zeros((0, self.dim), dtype=np.float32)
        with torch.inference_mode():
            out = self.model(*self.inputs(clouds))[self.name]
        return out.numpy().astype(np.float32)

    def compute_all(self, clouds: list[np.ndarray], batch: int = 32) -> dict[str, np.ndarray]:
        """All three outputs ("fused", "point", "projection") of a list of clouds, one pass."""
        outs: dict[str, list[np.ndarray]] = {"fused": [], "point": [], "projection": []}
        for s in range(0, len(clouds), batch):
            with torch.inference_mode():
                res = self.model(*self.inputs(clouds[s : s + batch]))
            for k in outs:
                outs[k].append(res[k].numpy().astype(np.float32))
        return {k: np.concatenate(v) if v else np.zeros((0, 1), np.float32) for k, v in outs.items()}

    def compute(self, points: np.ndarray) -> np.ndarray:
        """(dim,) float32 unit vector of an (N, 3) cloud in the keyframe frame."""
        return self.compute_batch([points])[0]

