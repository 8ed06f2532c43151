"""Place descriptors of sub-maps: the fused network, its single branches, Scan Context, BEV spectrum.

Registry (**contract**, ARCHITECTURE.md)::

    from automerge_core.descriptor import get_descriptor, available_descriptors
    d = get_descriptor("fused")          # or "point", "projection", "scancontext", "bev_spectrum"
    v = d.compute(points)                # (N, 3) cloud in the keyframe frame
    assert v.dtype == np.float32 and v.shape == (d.dim,)   # unit L2 norm

Every descriptor has ``.name`` (its registry name), ``.model_id`` (what the
descriptor messages carry, and the server only compares vectors of equal
model_id and dim: the name, and for the networks also a digest of their weights,
so that a fleet running two trainings of "fused" is told apart) and ``.dim``.
Compare vectors by cosine similarity (their dot product).

The network descriptors ("fused", "point", "projection") load the weights
shipped in ``descriptor/weights/`` (one training run of the fused network with
auxiliary per-branch losses; the single branches are that model's branch
outputs). A missing weights file raises :class:`DescriptorWeightsError`; the
network is never used with random weights. torch is imported only when a
network descriptor is requested. "bev_spectrum" (what the agents send by
default) is invariant to lateral offsets and reverse traversals but not to other
yaw rotations: it needs clouds in the travel frame (module ``bev_spectrum``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from automerge_core.errors import AutoMergeError, ConfigError

__all__ = [
    "Descriptor",
    "DescriptorWeightsError",
    "available_descriptors",
    "get_descriptor",
    "default_weights_path",
    "DEFAULT_DESCRIPTOR",
]

DEFAULT_DESCRIPTOR = "fused"
_NETWORK_NAMES = ("fused", "point", "projection")
_NAMES = (*_NETWORK_NAMES, "scancontext", "bev_spectrum")


class DescriptorWeightsError(AutoMergeError):
    """The weights of a network descriptor are missing or do not fit the network."""


class Descriptor(Protocol):
    """What every registry entry provides."""

    name: str
    model_id: str
    dim: int

    def compute(self, points: np.ndarray) -> np.ndarray:
        """(dim,) float32 unit vector of an (N, 3) cloud in the keyframe frame."""
        ...


def available_descriptors() -> list[str]:
    """The registry's names, the default first."""
    return list(_NAMES)


def default_weights_path() -> Path:
    """The shipped weights of the fused network (and of its branches)."""
    return Path(__file__).resolve().parent / "weights" / "fused.pt"


def get_descriptor(name: str = DEFAULT_DESCRIPTOR, *, weights: str | Path | None = None) -> Descriptor:
    """A descriptor by registry name.

    weights: checkpoint for the network descriptors (default: the shipped
    ``weights/fused.pt``); ignored by the hand-crafted ones.
    Raises ConfigError for an unknown name, DescriptorWeightsError when the
    weights are missing.
    """
    if name == "scancontext":
        from automerge_core.descriptor.scancontext import ScanContext

        return ScanContext()
    if name == "bev_spectrum":
        from automerge_core.descriptor.bev_spectrum import BevSpectrum

        return BevSpectrum()
    if name in _NETWORK_NAMES:
        path = Path(weights) if weights is not None else default_weights_path()
        if not path.is_file():
            raise DescriptorWeightsError(
                f"descriptor {name!r}: no weights at {path}; train them with `automerge train` "
                "or use get_descriptor('scancontext')"
            )
        from automerge_core.descriptor.network import NetworkDescriptor

        return NetworkDescriptor.from_checkpoint(path, branch=name)
    raise ConfigError(f"unknown descriptor {name!r}; available: {', '.join(_NAMES)}")
