"""Config dataclasses: one per component, the single source of truth for its parameters.

Each component defines a (possibly nested) frozen-free dataclass whose field
docstrings live in the class docstring. This module turns them into and out of
plain dicts and YAML, rejecting unknown keys with a message that names the key,
and flattens them to the dotted names that ROS parameters use
(``keyframe.spacing_m``).

Why plain dataclasses and this coercion rather than pydantic (which kiss-icp uses): a
ROS parameter is one typed leaf with a dotted name, and these classes map onto that
one to one (``declare_config`` declares each leaf with its default, ``from_dict``
checks what comes back); the checks that matter are the ranges in each class's
``validate()``, which pydantic would not write for us either, and the library keeps
no dependency for it.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, TypeVar

from automerge_core.errors import ConfigError

__all__ = ["from_dict", "to_dict", "load_yaml", "flatten", "unflatten", "with_overrides", "dump_yaml",
           "read_parameter_file", "split_parameters"]

T = TypeVar("T")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a dataclass type (not an instance)
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return from_dict(tp, value, _where=where)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} does not match {tp}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (arg, *_) = typing.get_args(tp) or (Any,)
        items = [_coerce(v, arg, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any] | None, *, _where: str = "") -> T:
    """Build ``cls`` from a (nested) dict; unknown keys raise ConfigError naming the key."""
    data = dict(data or {})
    types = _field_types(cls)
    unknown = sorted(set(data) - set(types))
    if unknown:
        prefix = f"{_where}." if _where else ""
        raise ConfigError(
            f"unknown parameter(s) {', '.join(prefix + k for k in unknown)} for {cls.__name__}; "
            f"known: {', '.join(sorted(types))}"
        )
    kwargs = {
        k: _coerce(v, types[k], f"{_where}.{k}" if _where else k) for k, v in data.items()
    }
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from exc
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def to_dict(obj: Any) -> dict[str, Any]:
    """A plain nested dict of a config dataclass (tuples become lists, for YAML)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v

    return conv(obj)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}: the dotted names of ROS parameters."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def unflatten(d: dict[str, Any]) -> dict[str, Any]:
    """{"a.b": 1} -> {"a": {"b": 1}}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        node = out
        *parents, leaf = k.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def with_overrides(config: T, items: list[str]) -> T:
    """``config`` (a config dataclass) with ``SECTION.NAME=VALUE`` overrides, the dotted
    names of its parameters and the values read as YAML (0.1, true, [1, 2]), validated as a
    config file is (from_dict). ConfigError for an item without "=" or an unknown name."""
    import yaml

    flat = flatten(to_dict(config))
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in flat:
            raise ConfigError(f"{item!r}: expected NAME=VALUE with NAME a parameter of {type(config).__name__} "
                              f"(e.g. {next(iter(flat), 'section.name')})")
        flat[key] = yaml.safe_load(value)
    return from_dict(type(config), unflatten(flat))


def _read_mapping(path: str | Path) -> dict[str, Any]:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _parameters(body: Any, where: str) -> dict[str, Any]:
    """A node's nested parameters from its section (``ros__parameters`` unwrapped, dotted names nested)."""
    body = body or {}
    if not isinstance(body, dict):
        raise ConfigError(f"{where}: expected a mapping")
    if "ros__parameters" in body:
        body = body["ros__parameters"] or {}
    return unflatten(flatten(body))


def read_parameter_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The sections of a ROS 2 parameter file: node name -> nested parameters.

    ``<node>: {ros__parameters: {...}}`` with dotted names allowed; ``/**/`` and a
    leading ``/`` are stripped from the node names.
    """
    return {str(name).removeprefix("/**/").lstrip("/"): _parameters(body, f"{path}: {name}")
            for name, body in _read_mapping(path).items()}


def split_parameters(params: dict[str, Any], *classes: type, where: str = "") -> list[dict[str, Any]]:
    """Route a node's nested parameters to the config classes that declare them (by
    top-level field), one dict per class; a key no class declares raises ConfigError."""
    parts: list[dict[str, Any]] = [{} for _ in classes]
    owners = {name: k for k, cls in enumerate(classes) for name in _field_types(cls)}
    unknown = sorted(key for key in params if key not in owners)
    if unknown:
        raise ConfigError(f"{where + ': ' if where else ''}unknown parameter(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(owners))}")
    for key, value in params.items():
        parts[owners[key]][key] = value
    return parts


def load_yaml(cls: type[T], path: str | Path, *, section: str | None = None) -> T:
    """Load ``cls`` from a YAML file.

    Accepts either the plain nested mapping, or a ROS 2 parameter file
    (``<node>: {ros__parameters: {...}}``) whose parameters may be dotted.
    ``section`` picks one top-level key (a node name) when the file has several.
    For a node's file, which also holds the node's own parameters, see
    :func:`automerge_core.node_config.load_node_parameters`.
    """
    data = _read_mapping(path)
    if section is not None and section in data:
        data = data[section]
    elif len(data) == 1:
        (only,) = data.values()
        if isinstance(only, dict) and "ros__parameters" in only:
            data = only
    return from_dict(cls, _parameters(data, str(path)))


def dump_yaml(obj: Any) -> str:
    """YAML text of a config, for ``dump-config`` commands and config/ files."""
    import yaml

    return yaml.safe_dump(to_dict(obj), sort_keys=False)
