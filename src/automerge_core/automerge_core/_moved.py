"""Import paths of modules that moved when the package took its data-flow layout.

``import automerge_core.server`` and ``automerge_core.agent`` are packages now
and re-export what the old modules exported; the flat modules below became
submodules. Old paths keep working (with a DeprecationWarning) through one
import hook, so users' code and pickles written by older versions still load,
while the tree holds no shim files.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

__all__ = ["MOVED", "install"]

# old module -> new module
MOVED: dict[str, str] = {
    "automerge_core.odometry": "automerge_core.agent.odometry",
    "automerge_core.submap": "automerge_core.agent.submap",
    "automerge_core.auth": "automerge_core.link.auth",
    "automerge_core.lcd": "automerge_core.server.lcd",
    "automerge_core.registration": "automerge_core.server.registration",
    "automerge_core.clustering": "automerge_core.server.clustering",
    "automerge_core.backend": "automerge_core.server.backend",
    "automerge_core.store": "automerge_core.server.store",
    "automerge_core.cli_merge": "automerge_core.cli.merge",
    "automerge_core.cli_sim": "automerge_core.cli.sim",
    "automerge_core.cli_train": "automerge_core.cli.train",
    "automerge_core.cli_eval_place": "automerge_core.cli.eval_place",
    "automerge_core.cli_keygen": "automerge_core.cli.keygen",
    "automerge_core.cli_version": "automerge_core.cli.version",
    "automerge_core.launcher": "automerge_ros.launch.launcher",
    "automerge_core.cli_demo": "automerge_ros.launch.demo",
    "automerge_core.cli_launch": "automerge_ros.launch.command",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves an old module name to the new module object itself (one module, two names)."""

    def find_spec(self, fullname, path=None, target=None):  # noqa: ANN001 - importlib's signature
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):  # noqa: ANN001
        warnings.warn(f"{spec.name} moved to {MOVED[spec.name]}", DeprecationWarning, stacklevel=3)
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module):  # noqa: ANN001
        pass  # already executed under its new name


def install() -> None:
    """Put the alias finder on sys.meta_path once."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
