"""Descriptor HMAC: a tag verifies only with its agent's key and unchanged fields; keys files are checked."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.link.auth import AuthConfig, descriptor_tag, load_keys, verify_tag, write_keys
from automerge_core.errors import ConfigError


def _fields(**over):
    f = {"agent_id": "robot1", "segment_id": "robot1#2", "index": 7, "stamp_ns": 1_700_000_000_123_456_789,
         "pose": (1.0, -2.0, 0.5, 0.0, 0.0, 0.3826834, 0.9238795), "distance_m": 35.0, "model": "scancontext",
         "descriptor": np.linspace(0, 1, 64, dtype=np.float32), "yaw_hint_rad": 0.25}
    f.update(over)
    return f


def test_tag_verifies_and_any_change_breaks_it(tmp_path):
    keys = write_keys(tmp_path / "keys.yaml", ["robot1", "robot2"])
    assert (tmp_path / "keys.yaml").stat().st_mode & 0o777 == 0o600
    assert load_keys(tmp_path / "keys.yaml") == keys
    tag = descriptor_tag(keys["robot1"], **_fields())
    assert len(tag) == 32 and verify_tag(keys["robot1"], tag, **_fields())
    assert not verify_tag(keys["robot2"], tag, **_fields())
    desc = _fields()["descriptor"].copy()
    desc[5] = np.nextafter(desc[5], np.float32(2))  # one ulp
    changes = [{"agent_id": "robot2"}, {"segment_id": "robot1#3"}, {"index": 8},
               {"stamp_ns": 1_700_000_000_123_456_790},
               {"pose": (1.0, -2.0, 0.5000001, 0.0, 0.0, 0.3826834, 0.9238795)}, {"distance_m": 35.5},
               {"model": "fused"}, {"descriptor": desc}, {"yaw_hint_rad": 0.26}]
    for change in changes:
        assert not verify_tag(keys["robot1"], tag, **_fields(**change)), change
    # length-prefixed strings: moving a character between fields changes the tag
    assert descriptor_tag(keys["robot1"], **_fields(agent_id="ab", segment_id="c")) != \
        descriptor_tag(keys["robot1"], **_fields(agent_id="a", segment_id="bc"))
    assert not verify_tag(keys["robot1"], tag[:-1], **_fields())
    assert not verify_tag(keys["robot1"], tag, **_fields(pose=(1.0, 2.0)))  # malformed: False, no raise


def test_bad_keys_files_are_config_errors(tmp_path):
    cases = {"missing.yaml": None, "empty.yaml": "", "list.yaml": "keys: [a, b]\n",
             "short.yaml": "keys: {robot1: abcd}\n", "nothex.yaml": "keys: {robot1: " + "zz" * 16 + "}\n"}
    for name, text in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        with pytest.raises(ConfigError):
            load_keys(tmp_path / name)
    with pytest.raises(ConfigError, match="keys_file"):
        AuthConfig(require_hmac=True).validate()
