"""Shared fixtures: the repository root, a private ROS_DOMAIN_ID per test, the KITTI sample."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The real KITTI sample (kitti_mini: sequences 00-10, <seq>/velodyne/*.bin, calib.txt, poses.txt)
# is not part of the repository: AUTOMERGE_KITTI_MINI names it, else ../shared/data/kitti_mini.
KITTI_MINI_DEFAULT = ROOT.parent / "shared" / "data" / "kitti_mini"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS_DOMAIN_ID of this test's own, so parallel runs never cross.

    Domains 1-101 (valid for Fast DDS default ports) drawn from the pid and a
    random number; set in this process's environment, so subprocesses inherit it.
    With the Fast DDS profile the README prescribes for LiDAR-sized messages on one
    host: through the default 512 kB shared-memory segments, VLP-16 clouds fell back
    to fragmented UDP and reliable readers waited seconds for their repair.
    """
    domain = 1 + (os.getpid() * 7 + random.randrange(1000)) % 101
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(ROOT / "config" / "fastdds_large_data.xml"))
    return domain


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The simulator's `tiny` preset (seed 0), generated once per test session."""
    from automerge_core.sim import generate_dataset

    out = tmp_path_factory.mktemp("sim") / "tiny_seed0"
    generate_dataset(out, "tiny", 0, progress=False)
    return out


def _is_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


@pytest.fixture(scope="session")
def kitti_mini() -> Path:
    """The KITTI sample's root folder, for the tests that read real scans.

    Missing, the test is skipped, except under CI=true (or when AUTOMERGE_KITTI_MINI names
    a folder that lacks it), where a missing sample must not pass unnoticed: it fails.
    """
    env = os.environ.get("AUTOMERGE_KITTI_MINI")
    root = Path(env).expanduser() if env else KITTI_MINI_DEFAULT
    if (root / "00" / "velodyne").is_dir():
        return root
    message = (f"KITTI mini data not found at {root} (no 00/velodyne/): set AUTOMERGE_KITTI_MINI "
               f"to the folder of the KITTI sample, e.g. AUTOMERGE_KITTI_MINI=../shared/data/kitti_mini")
    if _is_ci() or env:
        pytest.fail(message + (" (CI=true: the sample is required)" if _is_ci() else ""))
    pytest.skip(message)
