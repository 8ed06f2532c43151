"""Registrations in a worker process (automerge_core.server.background): the same answer as
in the server's own process, and no worker left behind by a server that was killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from automerge_core.geometry import make_T, rot_z
from automerge_core.server import background
from automerge_core.server.registration import RegistrationConfig, icp_point_to_plane, refine_overlap
from automerge_core.testing.server_synth import scenario


def _job() -> background.RegistrationJob:
    """Two keyframes of the synthetic world's segments A and B that see the same street."""
    segs = scenario()
    A, B = segs["A"], segs["B"]
    ia, ib = 5, 5
    poses_a = np.stack([kf.T_odom_keyframe for kf in A.keyframes])
    poses_b = np.stack([kf.T_odom_keyframe for kf in B.keyframes])
    T_rough = make_T(rot_z(0.02), np.array([0.5, -0.3, 0.0])) @ poses_a[ia] @ np.linalg.inv(poses_b[ib])
    return background.RegistrationJob(T_rough, [(ia, ib)], poses_a, poses_b, {ia: A.keyframes[ia].submap},
                                      {ib: B.keyframes[ib].submap}, poses_b[ib, :3, 3], RegistrationConfig())


def test_a_worker_registers_as_the_servers_own_process_does() -> None:
    job = _job()
    out = background.submit(job, 1).result(timeout=120)

    def register(ia, ib, T_init, reseeded):
        return icp_point_to_plane(job.submaps_b[ib], job.submaps_a[ia], T_init, job.config)

    here = refine_overlap(job.T_rough, job.pairs, job.poses_a, job.poses_b, register, job.centre_b, job.config)
    assert out.result.accepted == here.accepted and out.result.reason == here.reason
    np.testing.assert_array_equal(out.result.T_a_b, here.T_a_b)  # bit for bit
    assert out.result.fitness == here.fitness and len(out.pair_icps) == len(here.pairs)


def test_a_killed_servers_worker_exits() -> None:
    """A process with a pool, killed outright (SIGKILL: no shutdown), leaves no worker behind."""
    script = textwrap.dedent("""
        import time
        from automerge_core.server import background
        from test_background import _job
        if __name__ == "__main__":
            background.submit(_job(), 1).result(timeout=120)
            import multiprocessing
            print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)
            time.sleep(120)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        children = [int(p) for p in proc.stdout.readline().split()]
        assert children, "the pool started no worker"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15.0
        alive = children
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [pid for pid in alive if _running(pid)]
        assert not alive, f"workers {alive} outlived their server"
    finally:
        if proc.poll() is None:
            proc.kill()


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (exited, not yet reaped) counts as gone
        return f.read().split(")")[-1].split()[0] != "Z"
