"""A small process launcher for scenario files (ros2 launch is not on PyPI).

A scenario YAML lists processes; each is started as its own OS process with
``--ros-args`` (namespace, parameter file, parameters), its output lines
prefixed with its name. Roles:

- ``task``: the scenario is done when every task has exited (0 expected);
- ``service``: runs until the scenario is done, then gets SIGINT (then SIGTERM,
  then SIGKILL). A service that dies on its own fails the scenario.

Example (config/scenarios/*.yaml)::

    name: two_robots
    env: {ROS_DOMAIN_ID: "42"}
    processes:
      - {name: server, command: automerge_server, role: service,
         params_file: config/server.yaml, params: {store_path: /tmp/am.db}}
      - {name: robot1, command: automerge_agent, namespace: /robot1, role: service}
      - {name: robot1_player, command: automerge_player, namespace: /robot1, role: task,
         start_after_s: 2.0, params: {bag: data/demo/seg_00, rate: 1.0}}
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from automerge_core.config import from_dict
from automerge_core.errors import AutoMergeError, ConfigError

__all__ = ["ProcessSpec", "Scenario", "Launcher", "load_scenario", "LaunchError"]

log = logging.getLogger(__name__)


class LaunchError(AutoMergeError):
    """A process of the scenario failed."""


@dataclass
class ProcessSpec:
    """One process of a scenario.

    name: label of its log lines (unique).
    command: executable (a console entry point such as automerge_agent).
    args: arguments before --ros-args.
    namespace: ROS namespace (``-r __ns:=``), empty for none.
    params_file: ROS 2 parameter file (``--params-file``), relative to the scenario's base dir.
    params: parameters (``-p name:=value``).
    remap: topic remappings (``-r from:=to``).
    role: "task" (must finish) or "service" (stopped when the tasks are done).
    start_after_s: delay after the scenario start.
    env: extra environment variables.
    ros: false for a plain (non-ROS) command: no --ros-args are added.
    nice: niceness added to the process (0-19; higher yields the CPU to the others). On one
        machine the demo runs its server at 10: the agents must keep pace with their sensors,
        while the server's verification is elastic work that waits for the next update.
    """

    name: str
    command: str
    args: list[str] = field(default_factory=list)
    namespace: str = ""
    params_file: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    remap: dict[str, str] = field(default_factory=dict)
    role: str = "service"
    start_after_s: float = 0.0
    env: dict[str, str] = field(default_factory=dict)
    ros: bool = True
    nice: int = 0

    def validate(self) -> None:
        if self.role not in ("task", "service"):
            raise ConfigError(f"process {self.name!r}: role must be 'task' or 'service', not {self.role!r}")
        if not 0 <= self.nice <= 19:
            raise ConfigError(f"process {self.name!r}: nice must be in [0, 19], not {self.nice}")

    def argv(self, base_dir: Path) -> list[str]:
        argv = [self.command, *self.args]
        if not self.ros:
            return argv
        argv.append("--ros-args")
        if self.namespace:
            argv += ["-r", f"__ns:={self.namespace}"]
        for src, dst in self.remap.items():
            argv += ["-r", f"{src}:={dst}"]
        if self.params_file:
            path = Path(self.params_file)
            argv += ["--params-file", str(path if path.is_absolute() else base_dir / path)]
        for key, value in self.params.items():
            argv += ["-p", f"{key}:={_param_text(value)}"]
        return argv


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_param_text(v) for v in value) + "]"
    return str(value)


@dataclass
class Scenario:
    """A set of processes started together.

    name: label.
    env: environment for every process (e.g. ROS_DOMAIN_ID).
    processes: the processes.
    timeout_s: the scenario fails when its tasks are not done by then (0: no limit).
    stop_grace_s: how long a service may take to exit after SIGINT.
    """

    name: str = "scenario"
    env: dict[str, str] = field(default_factory=dict)
    processes: list[ProcessSpec] = field(default_factory=list)
    timeout_s: float = 0.0
    stop_grace_s: float = 10.0

    def validate(self) -> None:
        names = [p.name for p in self.processes]
        if len(set(names)) != len(names):
            raise ConfigError(f"scenario {self.name!r}: process names must be unique")


def load_scenario(path: str | Path) -> Scenario:
    import yaml

    data = yaml.safe_load(Path(path).read_text()) or {}
    data["env"] = {str(k): str(v) for k, v in (data.get("env") or {}).items()}
    return from_dict(Scenario, data)


class Launcher:
    """Runs a Scenario: start, prefix output, wait for tasks, stop services."""

    def __init__(self, scenario: Scenario, base_dir: str | Path = ".", out: TextIO | None = None,
                 log_dir: str | Path | None = None) -> None:
        self.scenario = scenario
        self.base_dir = Path(base_dir)
        self.out = out or sys.stdout
        self.log_dir = Path(log_dir) if log_dir else None
        self.procs: dict[str, subprocess.Popen] = {}
        self.returncodes: dict[str, int] = {}
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._stopping = False

    def _pump(self, name: str, stream: TextIO) -> None:
        width = max(len(p.name) for p in self.scenario.processes)
        logfile = open(self.log_dir / f"{name}.log", "a") if self.log_dir else None
        try:
            for line in stream:
                with self._lock:
                    self.out.write(f"[{name:<{width}}] {line}")
                    self.out.flush()
                if logfile:
                    logfile.write(line)
        finally:
            if logfile:
                logfile.close()

    def _start(self, spec: ProcessSpec) -> None:
        env = dict(os.environ, **self.scenario.env, **spec.env, PYTHONUNBUFFERED="1")
        argv = spec.argv(self.base_dir)
        log.debug("start %s: %s", spec.name, " ".join(argv))
        try:
            proc = subprocess.Popen(
                argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                bufsize=1, start_new_session=True,
                preexec_fn=(lambda n=spec.nice: os.nice(n)) if spec.nice else None,
            )
        except OSError as exc:
            raise LaunchError(f"cannot start {spec.name!r} ({spec.command}): {exc}") from exc
        self.procs[spec.name] = proc
        thread = threading.Thread(target=self._pump, args=(spec.name, proc.stdout), daemon=True)
        thread.start()
        self._threads.append(thread)

    def run(self, until: Any = None) -> dict[str, int]:
        """Run the scenario; returns each process's exit code. Raises LaunchError on failure.

        ``until``: optional callable polled every 0.2 s; when it returns True the
        scenario is done even if tasks are still running (they are stopped too).
        """
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        pending = sorted(self.scenario.processes, key=lambda p: p.start_after_s)
        specs = {p.name: p for p in self.scenario.processes}
        t0 = time.monotonic()
        failure: str | None = None
        previous = signal.getsignal(signal.SIGINT)
        interrupted = threading.Event()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, lambda *_: interrupted.set())
        try:
            while True:
                now = time.monotonic() - t0
                while pending and pending[0].start_after_s <= now:
                    self._start(pending.pop(0))
                for name, proc in self.procs.items():
                    rc = proc.poll()
                    if rc is not None and name not in self.returncodes:
                        self.returncodes[name] = rc
                        role = specs[name].role
                        if rc != 0 or role == "service":
                            failure = failure or f"{name!r} ({role}) exited with code {rc}"
                tasks = [p.name for p in self.scenario.processes if p.role == "task"]
                tasks_done = not pending and all(t in self.returncodes for t in tasks)
                if failure or interrupted.is_set() or (tasks and tasks_done) or (until and until()):
                    break
                if self.scenario.timeout_s and now > self.scenario.timeout_s:
                    failure = f"scenario not done after {self.scenario.timeout_s:.0f} s"
                    break
                time.sleep(0.2)
        finally:
            self.stop()
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, previous)
        if interrupted.is_set():
            raise KeyboardInterrupt
        if failure:
            raise LaunchError(f"scenario {self.scenario.name!r}: {failure}")
        return dict(self.returncodes)

    def stop(self) -> None:
        """SIGINT every running process, then SIGTERM, then SIGKILL."""
        if self._stopping:
            return
        self._stopping = True
        for sig, grace in ((signal.SIGINT, self.scenario.stop_grace_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            alive = [p for p in self.procs.values() if p.poll() is None]
            if not alive:
                break
            for p in alive:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)
        for name, p in self.procs.items():
            self.returncodes.setdefault(name, p.wait())
        for t in self._threads:
            t.join(timeout=2.0)
