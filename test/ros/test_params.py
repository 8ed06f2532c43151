"""Node parameters come from the config dataclasses; unknown ones fail loudly."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from rclpy.exceptions import InvalidParameterTypeException  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from automerge_core.errors import ConfigError  # noqa: E402
from automerge_ros.params import declare_config, reject_unknown_parameters  # noqa: E402


@dataclass
class Inner:
    spacing_m: float = 5.0
    names: list[str] = field(default_factory=list)


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    model: str = "scancontext"
    limit: int | None = None
    gains: list[float] = field(default_factory=lambda: [0.5, 1.0])


@pytest.fixture
def ros(ros_domain):
    rclpy.init()
    yield
    rclpy.try_shutdown()


def _node(overrides: dict) -> Node:
    return Node("t", parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def test_overrides_reach_the_dataclass(ros) -> None:
    node = _node({"inner.spacing_m": 7.5, "inner.names": ["a", "b"], "limit": 3})
    cfg = declare_config(node, Outer)
    reject_unknown_parameters(node)
    assert cfg == Outer(Inner(7.5, ["a", "b"]), "scancontext", 3)
    node.destroy_node()


def test_defaults_round_trip(ros) -> None:
    node = _node({})
    assert declare_config(node, Outer) == Outer()
    node.destroy_node()


def test_unknown_parameter_is_an_error(ros) -> None:
    node = _node({"inner.spacing": 3.0})
    declare_config(node, Outer)
    with pytest.raises(ConfigError, match="inner.spacing"):
        reject_unknown_parameters(node)
    node.destroy_node()


def test_wrong_type_is_an_error(ros) -> None:
    node = _node({"inner.spacing_m": "far"})
    with pytest.raises(ConfigError, match="inner.spacing_m"):  # a number field checks its value itself
        declare_config(node, Outer)
    node.destroy_node()
    node = _node({"model": 3})
    with pytest.raises(InvalidParameterTypeException):  # rclpy rejects the type against the declared default
        declare_config(node, Outer)
    node.destroy_node()


def test_an_integer_is_a_number(ros) -> None:
    """`-p spacing_m:=5` (or `spacing_m: 5` in a params file) is five metres, not a type error."""
    node = _node({"inner.spacing_m": 5, "gains": [1, 2]})
    cfg = declare_config(node, Outer)
    assert cfg.inner.spacing_m == 5.0 and isinstance(cfg.inner.spacing_m, float)
    assert cfg.gains == [1.0, 2.0] and all(isinstance(g, float) for g in cfg.gains)
    assert node.get_parameter("inner.spacing_m").value == 5
    node.destroy_node()
