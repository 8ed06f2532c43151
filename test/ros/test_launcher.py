"""The scenario launcher: prefixes, task/service roles, failures, clean stop."""

from __future__ import annotations

import io
import time

import pytest

from automerge_core.errors import ConfigError
from automerge_ros.launch.launcher import Launcher, LaunchError, ProcessSpec, Scenario, load_scenario


def _sh(name: str, script: str, role: str, **kw) -> ProcessSpec:
    return ProcessSpec(name=name, command="bash", args=["-c", script], role=role, ros=False, **kw)


def test_tasks_finish_then_services_stop() -> None:
    out = io.StringIO()
    scenario = Scenario(processes=[
        _sh("worker", "sleep 1; echo one; echo two", "task"),  # lets the trap be set
        _sh("daemon", "trap 'echo bye; exit 0' INT; while true; do sleep 0.1; done", "service"),
    ])
    t0 = time.monotonic()
    codes = Launcher(scenario, out=out).run()
    assert time.monotonic() - t0 < 20
    assert codes["worker"] == 0
    lines = out.getvalue().splitlines()
    assert "[worker] one" in lines and "[worker] two" in lines
    assert "[daemon] bye" in lines  # got SIGINT and shut down by itself


def test_a_failing_task_fails_the_scenario() -> None:
    scenario = Scenario(processes=[_sh("bad", "exit 3", "task"), _sh("svc", "sleep 30", "service")])
    with pytest.raises(LaunchError, match="'bad'.*code 3"):
        Launcher(scenario, out=io.StringIO()).run()


def test_a_dying_service_fails_the_scenario() -> None:
    scenario = Scenario(processes=[_sh("t", "sleep 30", "task"), _sh("svc", "exit 0", "service")])
    with pytest.raises(LaunchError, match="'svc' \\(service\\)"):
        Launcher(scenario, out=io.StringIO()).run()


def test_ros_arguments_and_scenario_file(tmp_path) -> None:
    (tmp_path / "agent.yaml").write_text("{}\n")
    f = tmp_path / "s.yaml"
    f.write_text(
        "name: x\nenv: {ROS_DOMAIN_ID: 7}\nprocesses:\n"
        "  - {name: a, command: automerge_agent, namespace: /r1, params_file: agent.yaml,"
        " params: {rate: 2.0, flag: true, topics: [/points, /imu]}, remap: {points: velodyne_points}}\n"
    )
    scenario = load_scenario(f)
    assert scenario.env == {"ROS_DOMAIN_ID": "7"}
    argv = scenario.processes[0].argv(tmp_path)
    assert argv == ["automerge_agent", "--ros-args", "-r", "__ns:=/r1", "-r", "points:=velodyne_points",
                    "--params-file", str(tmp_path / "agent.yaml"), "-p", "rate:=2.0", "-p", "flag:=true",
                    "-p", "topics:=[/points,/imu]"]


def test_unknown_scenario_keys_are_rejected(tmp_path) -> None:
    f = tmp_path / "s.yaml"
    f.write_text("name: x\nprocesses:\n  - {name: a, command: x, rolle: task}\n")
    with pytest.raises(ConfigError, match="rolle"):
        load_scenario(f)


def test_a_process_runs_at_its_niceness_with_every_thread() -> None:
    """``nice`` applies from the start, so threads a process creates early get it too (the
    server's DDS threads are created before its first callback)."""
    out = io.StringIO()
    # field 19 of /proc/<pid>/stat is the niceness; `cut` runs as a child of the niced shell
    script = "echo nice=$(cut -d' ' -f19 /proc/$$/stat) child=$(cut -d' ' -f19 /proc/self/stat)"
    scenario = Scenario(processes=[_sh("low", script, "task", nice=7), _sh("normal", script, "task")])
    Launcher(scenario, out=out).run()
    lines = {line.split("]", 1)[0].strip("[ "): line.split("]", 1)[1].strip() for line in out.getvalue().splitlines()}
    with open("/proc/self/stat") as f:
        base = int(f.read().rsplit(")", 1)[1].split()[16])  # this process's niceness
    assert lines["low"] == f"nice={min(19, base + 7)} child={min(19, base + 7)}"
    assert lines["normal"] == f"nice={base} child={base}"


def test_a_niceness_outside_0_19_is_rejected(tmp_path) -> None:
    f = tmp_path / "s.yaml"
    f.write_text("name: x\nprocesses:\n  - {name: a, command: x, nice: -5}\n")
    with pytest.raises(ConfigError, match="nice"):
        load_scenario(f)


def test_the_demo_starts_its_robots_one_after_another_unless_staggered() -> None:
    """By default each robot's player starts SEQUENTIAL_GAP_S after the one before it
    stopped (two cores keep up with one agent driving, not two); with a stagger, every
    that many seconds whatever the drives' lengths."""
    from automerge_ros.launch.demo import SEQUENTIAL_GAP_S, start_times_s

    durations = {"b": 80.0, "a": 30.0, "c": 50.0}
    starts = start_times_s(["b", "a", "c"], durations, None)
    assert starts["a"] - starts["b"] == pytest.approx(80.0 + SEQUENTIAL_GAP_S)
    assert starts["c"] - starts["a"] == pytest.approx(30.0 + SEQUENTIAL_GAP_S)
    assert min(starts.values()) == starts["b"] > 0
    staggered = start_times_s(["b", "a", "c"], durations, 10.0)
    assert [staggered[s] - staggered["b"] for s in "bac"] == [0.0, 10.0, 20.0]
