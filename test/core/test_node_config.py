"""The nodes' parameter files list every parameter once, with its default, and
`automerge merge --config` reads them as the nodes do."""

from __future__ import annotations

from pathlib import Path

import pytest

from automerge_core.agent.pipeline import AgentConfig
from automerge_core.config import flatten, read_parameter_file, to_dict
from automerge_core.errors import ConfigError
from automerge_core.node_config import AgentNodeConfig, ServerNodeConfig, load_node_parameters
from automerge_core.link.wire import WireConfig
from automerge_core.offline.merge import load_merge_config, load_wire_config
from automerge_core.server.merge_server import ServerConfig

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("node, classes", [("automerge_agent", (AgentConfig, AgentNodeConfig)),
                                           ("automerge_server", (ServerConfig, ServerNodeConfig))])
def test_parameter_file_lists_every_parameter_with_its_default(node: str, classes: tuple[type, type]) -> None:
    path = ROOT / "config" / f"{node.removeprefix('automerge_')}.yaml"
    listed = flatten(read_parameter_file(path)[node])
    declared: dict = {}
    for cls in classes:
        declared.update(flatten(to_dict(cls())))
    assert sorted(listed) == sorted(declared)
    for key, default in declared.items():
        assert listed[key] == default, key


def test_merge_config_accepts_the_nodes_own_parameters(tmp_path: Path) -> None:
    """A ROS parameter file that sets node-level parameters (resend, sync, store path) is a
    valid --config: the core parts are used, the node parts checked and left aside."""
    f = tmp_path / "fleet.yaml"
    f.write_text("/**/automerge_agent:\n  ros__parameters:\n    outbox.resend_after_s: 2.0\n"
                 "    sync:\n      imu_silence_wall_s: 1.0\n    keyframe.spacing_m: 4.0\n"
                 "automerge_server:\n  ros__parameters:\n    store_path: /tmp/x.db\n    update_period_s: 1.0\n"
                 "    lcd.sequence_length: 9\n")
    agent, server = load_merge_config(f)
    assert agent.keyframe.spacing_m == 4.0 and server.lcd.sequence_length == 9
    core, own = load_node_parameters(f, "automerge_agent")
    assert core.keyframe.spacing_m == 4.0 and own.outbox.resend_after_s == 2.0 and own.sync.imu_silence_wall_s == 1.0


@pytest.mark.parametrize("text, match", [
    ("automerge_agent:\n  ros__parameters:\n    resend_after: 2.0\n", "resend_after"),
    ("automerge_agent:\n  ros__parameters:\n    outbox.resend_after_s: -1.0\n", "resend_after_s"),
    ("automerge_server:\n  ros__parameters:\n    update_period_s: fast\n", "update_period_s"),
    ("robot:\n  ros__parameters: {}\n", "unknown section"),
])
def test_merge_config_rejects_what_the_node_rejects(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_merge_config(f)


def test_the_shipped_files_load_offline() -> None:
    agent, server = load_merge_config(ROOT / "config" / "agent.yaml")
    assert agent == AgentConfig() and server == ServerConfig()
    agent, server = load_merge_config(ROOT / "config" / "server.yaml")
    assert server == ServerConfig()


def test_merge_takes_the_agents_wire_encoding(tmp_path: Path) -> None:
    """`automerge merge --config` encodes keyframes as the agents of that file would send them."""
    assert load_wire_config(None) == WireConfig() == load_wire_config(ROOT / "config" / "agent.yaml")
    f = tmp_path / "wire.yaml"
    f.write_text("automerge_agent:\n  ros__parameters:\n    wire.descriptor_encoding: float16\n"
                 "    wire.geometry_resolution_m: 0.02\n")
    assert load_wire_config(f) == WireConfig(descriptor_encoding="float16", geometry_resolution_m=0.02)
    f.write_text("automerge_agent:\n  ros__parameters:\n    wire.descriptor_encoding: int4\n")
    assert load_wire_config(f) == WireConfig(descriptor_encoding="int4")
    f.write_text("automerge_agent:\n  ros__parameters:\n    wire.descriptor_encoding: int2\n")  # no such encoding
    with pytest.raises(ConfigError, match="descriptor_encoding"):
        load_wire_config(f)
