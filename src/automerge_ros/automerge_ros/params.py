"""ROS parameters from a config dataclass: declared with dotted names, read back validated.

The dataclass stays the single source of truth: the node declares one
parameter per leaf field with its default, a --params-file or -p overrides
them, and the values are turned back into the dataclass through
automerge_core.config.from_dict (which rejects bad types and values).

A number field (a float, or a list of floats) is declared with dynamic typing: rclpy
would otherwise refuse `-p idle_flush_s:=30` or `spacing_m: 5` in a params file, an
integer where the default is a double, with a traceback. from_dict still checks the
value (a string for a number is a ConfigError naming the parameter).
"""

from __future__ import annotations

from typing import Any, TypeVar

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from automerge_core.config import flatten, from_dict, to_dict, unflatten
from automerge_core.errors import ConfigError

__all__ = ["declare_config", "reject_unknown_parameters"]

T = TypeVar("T")


def declare_config(node: Node, cls: type[T], defaults: T | None = None) -> T:
    """Declare every field of ``cls`` as a parameter of ``node`` and return the resulting config."""
    base = defaults if defaults is not None else cls()
    values: dict[str, Any] = {}
    for name, default in flatten(to_dict(base)).items():
        if default is None:  # optional: unset unless given, then of any type
            value = node.declare_parameter(name, None, ParameterDescriptor(dynamic_typing=True)).value
            values[name] = value
            continue
        if _is_number(default):  # 5 and 5.0 both mean five metres
            value = node.declare_parameter(name, default, ParameterDescriptor(dynamic_typing=True)).value
            values[name] = list(value) if isinstance(value, (list, tuple)) else value
            continue
        # An empty list has no ROS type: declare it as a string array (the empty lists are names).
        value = node.declare_parameter(name, default if default != [] else [""]).value
        if value is None and isinstance(default, list):  # `key: []` in a params file has no type
            value = []
        elif isinstance(value, (list, tuple)):
            value = [v for v in value if v != ""] if default == [] else list(value)
        values[name] = value
    return from_dict(cls, unflatten(values))


def _is_number(default: Any) -> bool:
    """A float default, or a non-empty list of them (an int default stays an integer parameter)."""
    if isinstance(default, list):
        return bool(default) and all(isinstance(v, float) for v in default)
    return isinstance(default, float)


def reject_unknown_parameters(node: Node) -> None:
    """Fail loudly on parameters given (params file, -p) that the node never declared.

    rclpy silently ignores such overrides; a typo in config/*.yaml would then go
    unnoticed. Call after every declare_parameter of the node.
    """
    overrides = getattr(node, "_parameter_overrides", {}) or {}
    declared = set(node._parameters) if hasattr(node, "_parameters") else set()
    unknown = sorted(k for k in overrides if k not in declared and not k.startswith("qos_overrides.")
                     and k != "use_sim_time")
    if unknown:
        raise ConfigError(f"{node.get_name()}: unknown parameter(s) {', '.join(unknown)}")
