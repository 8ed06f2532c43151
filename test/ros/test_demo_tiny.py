"""The demo's processes (server, agents, players, recorder) on the tiny preset, end to end."""

from __future__ import annotations

import json
import subprocess

import pytest

pytest.importorskip("rclpy")

from ros.procs import assert_targets_but_time_to_merge  # noqa: E402


@pytest.mark.slow
def test_demo_on_tiny_meets_the_merge_targets(tiny_dataset, ros_domain, tmp_path, repo_root) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        ["automerge", "demo", "--preset", "tiny", "--seed", "0", "--data", str(tiny_dataset.parent),
         "--out", str(out), "--stagger-s", "4", "--order-seed", "3", "--timeout-s", "400",
         "--config-dir", str(repo_root / "config")],
        capture_output=True, text=True, timeout=600,
    )
    report = json.loads((out / "report.json").read_text())
    assert_targets_but_time_to_merge(proc, report)
    ev = report["evaluation"]
    # The agents read the replay reliably and merge scans and IMU in stamp order, so their
    # keyframes equal the offline ones, and the server's result depends on the keyframes
    # only: the targets hold on every run.
    assert ev["overlaps"]["precision"] == 1.0 and ev["overlaps"]["recall"] == 1.0, ev["overlaps"]
    assert ev["clusters_match"], (report["clusters"], ev["clusters_expected"])
    assert ev["wrong_merges"] == [], ev["wrong_merges"]
    assert report["loop_closures"]["accepted"] > 0
    for k, c in ev["clusters_ate"].items():
        assert c["ate_rmse_m"] <= 1.0, (k, c)  # keyframes after merging
        if c["global_path_ate_rmse_m"] is not None:
            assert c["global_path_ate_rmse_m"] <= 1.5, (k, c)  # the agents' global poses
    assert any(c["global_path_ate_rmse_m"] is not None for c in ev["clusters_ate"].values())
    assert ev["delivery"]["_total"]["lost"] == 0
    for name in ("report.md", "loop_closures.csv", "plots/trajectories.png"):
        assert (out / name).is_file(), name
    assert list((out / "trajectories").glob("*.tum")) and list((out / "global_poses").glob("*/*.tum"))
