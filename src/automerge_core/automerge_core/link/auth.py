"""Per-agent message authentication of keyframe descriptors (HMAC-SHA256).

An allow-list stops names it does not know; it cannot stop a publisher that
uses a known robot's name. With authentication on, each agent signs every
descriptor with its own key and the server drops what does not verify, so a
misconfigured or hostile publisher cannot inject keyframes into another
robot's segments. The keys live in one YAML file (deploy each robot only its
own entry)::

    keys:
      robot1: 3f1c...   # hex, at least 16 bytes (32 hex digits)
      robot2: 9ab0...

``automerge keygen robot1 robot2 --out keys.yaml`` writes one. The tag covers
the wire values of every field the server uses (not the header frame), so a
changed bit anywhere fails it: for a compact descriptor (automerge_core.link.wire)
its encoding and payload bytes as sent, while a float32 descriptor signs exactly as
before encodings existed, so old-format messages keep their tags. The keyframe
geometry answers are not signed. This authenticates, it does not encrypt: use
SROS2 / DDS Security for confidentiality where the ROS install has it.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from automerge_core.errors import ConfigError

__all__ = ["AuthConfig", "SigningConfig", "load_keys", "write_keys", "descriptor_tag", "verify_tag", "MIN_KEY_BYTES"]

MIN_KEY_BYTES = 16
_VERSION = b"automerge-descriptor-v1"


@dataclass
class AuthConfig:
    """Descriptor authentication.

    require_hmac: accept only descriptors whose HMAC verifies with their agent's
        key (off by default; on in config/secure/).
    keys_file: YAML file with ``keys: {agent_id: hex key}``; the agents allowed
        are then those with a key.
    """

    require_hmac: bool = False
    keys_file: str = ""

    def validate(self) -> None:
        if self.require_hmac and not self.keys_file:
            raise ConfigError("auth.require_hmac needs auth.keys_file")


@dataclass
class SigningConfig:
    """Descriptor signing on the agent (the server's side is AuthConfig).

    keys_file: YAML file with ``keys: {agent_id: hex key}`` (a robot needs only its
        own entry); every descriptor then carries an HMAC under this agent's key.
        Empty: descriptors are not signed.
    """

    keys_file: str = ""

    def validate(self) -> None:
        pass


def load_keys(path: str | Path) -> dict[str, bytes]:
    """agent_id -> key from a keys file; ConfigError on anything malformed."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read keys file {path}: {exc}") from exc
    keys = data.get("keys") if isinstance(data, dict) else None
    if not isinstance(keys, dict) or not keys:
        raise ConfigError(f"{path}: expected a mapping 'keys: {{agent_id: hex key}}'")
    out = {}
    for agent, value in keys.items():
        try:
            key = bytes.fromhex(str(value))
        except ValueError as exc:
            raise ConfigError(f"{path}: key of {agent!r} is not hex") from exc
        if len(key) < MIN_KEY_BYTES:
            raise ConfigError(f"{path}: key of {agent!r} has {len(key)} bytes, at least {MIN_KEY_BYTES} needed")
        out[str(agent)] = key
    return out


def write_keys(path: str | Path, agents: Iterable[str], nbytes: int = 32) -> dict[str, bytes]:
    """Write a keys file with fresh random keys (mode 0600) and return them."""
    keys = {str(a): secrets.token_bytes(nbytes) for a in agents}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_text(yaml.safe_dump({"keys": {a: k.hex() for a, k in keys.items()}}, sort_keys=True))
    return keys


def _text(s: str) -> bytes:
    b = s.encode("utf-8", "surrogatepass")
    return struct.pack("<I", len(b)) + b  # length-prefixed: no two field lists encode alike


def descriptor_tag(
    key: bytes,
    *,
    agent_id: str,
    segment_id: str,
    index: int,
    stamp_ns: int,
    pose: Sequence[float],
    distance_m: float,
    model: str,
    descriptor: np.ndarray,
    yaw_hint_rad: float,
    link_from_segment: str = "",
    link_pose: Sequence[float] = (),
    link_covariance: Sequence[float] = (),
    descriptor_encoding: int = 0,
    descriptor_payload: bytes | bytearray | memoryview = b"",
) -> bytes:
    """HMAC-SHA256 over the descriptor's wire fields.

    pose: position x, y, z and orientation x, y, z, w as sent (float64), so the
    tag does not depend on a pose -> matrix -> pose round trip. The segment link's
    fields (pose as 7 values, covariance as 36) are covered when the link is set;
    a keyframe without one signs as before links existed. Likewise the descriptor's
    wire encoding and payload (automerge_core.link.wire): covered when the encoding is
    not float32 (0) or a payload is present, so a float32 descriptor signs as before
    encodings existed; an encoded one has an empty ``descriptor``.
    """
    if len(pose) != 7:
        raise ValueError("pose must hold 7 values (x, y, z, qx, qy, qz, qw)")
    desc = np.ascontiguousarray(descriptor, dtype="<f4")
    parts = [
        _VERSION, _text(agent_id), _text(segment_id), struct.pack("<Qq", int(index), int(stamp_ns)),
        struct.pack("<7d", *map(float, pose)), struct.pack("<d", float(distance_m)), _text(model),
        struct.pack("<I", desc.size), desc.tobytes(), struct.pack("<f", float(yaw_hint_rad)),
    ]
    if link_from_segment:
        if len(link_pose) != 7 or len(link_covariance) != 36:
            raise ValueError("a link needs a 7-value pose and a 36-value covariance")
        parts += [b"link", _text(link_from_segment), struct.pack("<7d", *map(float, link_pose)),
                  struct.pack("<36d", *map(float, link_covariance))]
    payload = bytes(descriptor_payload)
    if int(descriptor_encoding) or payload:
        parts += [b"wire", struct.pack("<BI", int(descriptor_encoding), len(payload)), payload]
    return hmac.new(key, b"".join(parts), hashlib.sha256).digest()


def verify_tag(key: bytes, tag: bytes, **fields) -> bool:
    """True when ``tag`` is the descriptor_tag of ``fields`` (constant-time compare)."""
    try:
        expected = descriptor_tag(key, **fields)
    except (ValueError, TypeError, OverflowError, struct.error):
        return False
    return hmac.compare_digest(expected, bytes(tag))
