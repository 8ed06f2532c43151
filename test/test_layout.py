"""The layout rules of the project: a pure core, declared dependencies, idempotent set-up."""

from __future__ import annotations

import ast
import importlib.metadata
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROS_MODULES = ("rclpy", "rosidl", "builtin_interfaces", "rosbag2_py", "tf2_ros", "launch")


def _ros_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    bad = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            top = name.split(".")[0]
            if top in ROS_MODULES or top.endswith("_msgs") or top.endswith("_srvs"):
                bad.append(f"{path}:{node.lineno}: import {name}")
    return bad


def test_core_never_imports_ros(repo_root: Path) -> None:
    files = sorted((repo_root / "src" / "automerge_core").rglob("*.py"))
    assert len(files) > 5, "automerge_core sources not found"
    bad = [line for f in files for line in _ros_imports(f)]
    assert not bad, "automerge_core must stay free of ROS imports:\n" + "\n".join(bad)


def test_purity_check_catches_a_ros_import(tmp_path: Path) -> None:
    # The check above must be able to fail.
    f = tmp_path / "x.py"
    f.write_text("import numpy\nfrom sensor_msgs.msg import PointCloud2\ndef f():\n    import rclpy\n")
    assert len(_ros_imports(f)) == 2


def _imports(path: Path) -> dict[str, bool]:
    """Top-level modules imported by a file (absolute imports), each with whether every import
    of it sits in a ``try`` that catches ImportError (an optional dependency)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    optional: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
            h.type is not None and "ImportError" in ast.unparse(h.type) for h in node.handlers
        ):
            optional |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    found: dict[str, bool] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            found[top] = found.get(top, True) and id(node) in optional
    return found


def _setup_requirements(setup_py: Path) -> set[str]:
    """Distribution names in install_requires and extras_require of a setup.py (normalized)."""
    call = next(n for n in ast.walk(ast.parse(setup_py.read_text())) if isinstance(n, ast.Call)
                and getattr(n.func, "id", "") == "setup")
    kw = {k.arg: ast.literal_eval(k.value) for k in call.keywords if k.arg in ("install_requires", "extras_require")}
    reqs = list(kw.get("install_requires", [])) + [r for rs in kw.get("extras_require", {}).values() for r in rs]
    return {_norm(re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0]) for r in reqs}


def _norm(dist: str) -> str:
    return re.sub(r"[-_.]+", "-", dist).lower()


def test_core_declares_every_third_party_import(repo_root: Path) -> None:
    """Every import of automerge_core outside the standard library is a requirement of its setup.py."""
    core = repo_root / "src" / "automerge_core"
    declared = _setup_requirements(core / "setup.py")
    dists = importlib.metadata.packages_distributions()
    missing = []
    for f in sorted((core / "automerge_core").rglob("*.py")):
        for top in _imports(f):
            if top in sys.stdlib_module_names or top == "automerge_core":
                continue
            if not {_norm(d) for d in dists.get(top, [top])} & declared:
                missing.append(f"{f.relative_to(repo_root)}: {top} ({', '.join(dists.get(top, ['?']))})")
    assert not missing, "imports not declared in src/automerge_core/setup.py:\n" + "\n".join(missing)


def test_ros_declares_every_ros_import(repo_root: Path) -> None:
    """Every ROS package that automerge_ros imports (unless optional) is a dependency of its package.xml."""
    ros = repo_root / "src" / "automerge_ros"
    xml = ET.parse(ros / "package.xml").getroot()
    declared = {e.text for e in xml if e.tag in ("depend", "exec_depend") and e.text}
    missing = []
    for f in sorted((ros / "automerge_ros").rglob("*.py")):
        for top, optional in _imports(f).items():
            ros_pkg = top == "rclpy" or top.startswith("rcl_") or top.endswith(("_msgs", "_srvs", "_interfaces"))
            if ros_pkg and not optional and top not in declared:
                missing.append(f"{f.relative_to(repo_root)}: {top}")
    assert not missing, "ROS imports without <exec_depend> in src/automerge_ros/package.xml:\n" + "\n".join(missing)


def test_dependency_checks_catch_a_missing_one(tmp_path: Path) -> None:
    # The checks above must be able to fail, and must tell an optional import from a required one.
    f = tmp_path / "x.py"
    f.write_text("import yaml\ntry:\n    from tf2_msgs.msg import TFMessage\nexcept ImportError:\n    pass\n"
                 "from diagnostic_msgs.msg import KeyValue\n")
    assert _imports(f) == {"yaml": False, "tf2_msgs": True, "diagnostic_msgs": False}
    s = tmp_path / "setup.py"
    s.write_text('setup(name="x", install_requires=["numpy>=2", "PyYAML"], extras_require={"n": ["torch>=2"]})\n')
    assert _setup_requirements(s) == {"numpy", "pyyaml", "torch"}


def test_setup_is_idempotent(repo_root: Path) -> None:
    """A second set-up run reuses the environment and the build: it changes nothing."""
    stamp = repo_root / "install" / ".automerge-build"
    venv = Path(os.environ["AUTOMERGE_VENV"])
    before = (stamp.stat().st_mtime_ns, (venv / ".automerge-complete").stat().st_mtime_ns)
    out = subprocess.run(
        ["bash", str(repo_root / "scripts" / "setup.sh")],
        capture_output=True, text=True, timeout=300, check=True,
    )
    after = (stamp.stat().st_mtime_ns, (venv / ".automerge-complete").stat().st_mtime_ns)
    assert before == after, out.stderr
    assert "colcon build" not in out.stderr and "creating" not in out.stderr, out.stderr
    assert "ready" in out.stderr
