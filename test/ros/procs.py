"""Process helpers shared by the ROS integration tests."""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 15.0) -> None:
    """SIGINT (a node's clean shutdown), then SIGKILL if it does not exit in time."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    """Start a node with its output in a file: a pipe nobody reads fills up and blocks the node."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, text=True)


def tail(log_path: Path, n_chars: int = 4000) -> str:
    """The end of a node's log, for assertion messages."""
    return log_path.read_text(errors="replace")[-n_chars:] if log_path.is_file() else "(no log)"


def assert_targets_but_time_to_merge(proc: subprocess.CompletedProcess, report: dict) -> None:
    """The demo's exit status says whether its targets were met, and on the tiny preset
    every target but one must be: tiny's drives last 20-25 s and the tests start its four
    robots 4 s apart on two cores, so a robot may finish driving before the server merges
    it (time to merge is judged on the demo preset, README)."""
    failures = report["evaluation"]["failures"]
    assert proc.returncode == (1 if failures else 0), (failures, proc.stdout[-3000:] + proc.stderr[-3000:])
    assert all(f.endswith("no pose in the shared map frame while it drove") for f in failures), failures
