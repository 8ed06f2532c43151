"""Sub-map registration off a live update's path, in worker processes.

A live update (``MergeServer.update`` with a budget) that needs an overlap's sub-map ICP
hands it to a worker process and lets the overlap stand as last verified meanwhile (or
unverified); a later update collects the verdict (automerge_core.server.verify). A job is a
pure function of what it is sent (the rough fit, the segments' keyframe poses, the verify
pairs' sub-maps and the registration settings), so its verdict is the one the update would
have computed itself, and a settled result is still the one-shot merge's.

Processes, not threads: the ICP's Python steps between its numpy and KD-tree calls hold the
interpreter's lock against the update's own work (and a ROS node's callbacks). Spawned, not
forked: a ROS node's process runs DDS threads, which a fork does not carry. One pool serves
every server of a process (a job depends on nothing else), created at the first job. A
worker ignores Ctrl-C (its server shuts it down) and exits when its server's process is
gone: killed outright, a parent leaves its pool's workers waiting for jobs forever.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from automerge_core.server.registration import (RegistrationConfig, RegistrationResult, icp_point_to_plane,
                                                refine_overlap)

__all__ = ["RegistrationJob", "JobResult", "run_job", "submit", "discard_broken"]


@dataclass(frozen=True)
class RegistrationJob:
    """One overlap's sub-map registration (registration.refine_overlap).

    T_rough: the rough T_odomA_odomB; pairs: the verify pairs (idx_a, idx_b) whose sub-maps
    are sent; poses_a, poses_b: (n, 4, 4) T_odom_keyframe of each segment's keyframes;
    submaps_a, submaps_b: each pair's sub-map points (m, 3) in its keyframe's frame, by
    keyframe index; centre_b: the overlap's centre in odomB.
    """

    T_rough: np.ndarray
    pairs: list[tuple[int, int]]
    poses_a: np.ndarray
    poses_b: np.ndarray
    submaps_a: dict[int, np.ndarray]
    submaps_b: dict[int, np.ndarray]
    centre_b: np.ndarray
    config: RegistrationConfig


@dataclass(frozen=True)
class JobResult:
    """The registration's result and each pair ICP it ran: (idx_a, idx_b, T_init,
    reseeded, T_kfA_kfB, fitness, rmse_m), which the server caches as it caches its own."""

    result: RegistrationResult
    pair_icps: list[tuple[int, int, np.ndarray, bool, np.ndarray, float, float]]


def run_job(job: RegistrationJob) -> JobResult:
    """The job's registration, as the update would have run it (in a worker process)."""
    icps: list[tuple[int, int, np.ndarray, bool, np.ndarray, float, float]] = []

    def register(ia: int, ib: int, T_init: np.ndarray, reseeded: bool) -> tuple[np.ndarray, float, float]:
        T, fitness, rmse = icp_point_to_plane(job.submaps_b[ib], job.submaps_a[ia], T_init, job.config)
        icps.append((ia, ib, T_init, reseeded, T, fitness, rmse))
        return T, fitness, rmse

    result = refine_overlap(job.T_rough, job.pairs, job.poses_a, job.poses_b, register, job.centre_b, job.config)
    return JobResult(result, icps)


def _worker_start(parent_pid: int) -> None:
    """In each worker, before its first job: no Ctrl-C, and a watch on the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(0)  # the server's process is gone (its pool cannot shut us down)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


_pools: dict[int, ProcessPoolExecutor] = {}
_lock = threading.Lock()


def submit(job: RegistrationJob, workers: int) -> Future:
    """Run ``job`` in the process's pool of ``workers`` spawned processes; its Future holds
    the JobResult (or raises, e.g. BrokenProcessPool when a worker died)."""
    with _lock:
        pool = _pools.get(workers)
        if pool is None:
            pool = _pools[workers] = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                         initializer=_worker_start, initargs=(os.getpid(),))
    return pool.submit(run_job, job)


def discard_broken(workers: int) -> None:
    """Forget the pool of ``workers`` processes (after one of its workers died): the next
    job starts a fresh one."""
    with _lock:
        pool = _pools.pop(workers, None)
    if pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)
