"""The exports of a merge read back by the tools users take them to: g2o by GTSAM, PCD by
Open3D, KITTI poses, and the TUM trajectories by evo (the same ATE as ours)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from automerge_core.eval.metrics import ate_rmse
from automerge_core.eval.report import write_outputs
from automerge_core.io.kitti import read_kitti_poses
from automerge_core.io.tum import write_tum
from automerge_core.offline.merge import build_outputs
from automerge_core.server.loop import serve
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.testing.server_synth import scenario


@pytest.fixture(scope="module")
def merged(tmp_path_factory):
    segs = scenario()
    kfs = [dataclasses.replace(kf, submap=None) for s in segs.values() for kf in s.keyframes]
    submaps = {(kf.segment_id, kf.index): kf.submap for s in segs.values() for kf in s.keyframes}
    server = MergeServer(ServerConfig())
    result = serve(server, kfs, lambda s, i: submaps[(s, i)])
    outputs = build_outputs(server, result, lambda s, i: submaps[(s, i)])
    out = write_outputs(outputs, tmp_path_factory.mktemp("merge"), plots=False)
    server.close()
    return segs, outputs, out


def test_g2o_reads_back_in_gtsam_and_its_optimum_is_the_merge(merged) -> None:
    gtsam = pytest.importorskip("gtsam")
    segs, outputs, out = merged
    k = next(i for i, c in enumerate(outputs.clusters) if len(c) > 1)
    members = sorted(outputs.clusters[k])
    graph, initial = gtsam.readG2o(str(out / f"graph_{k}.g2o"), True)
    n = sum(len(outputs.trajectories[s][1]) for s in members)
    assert initial.size() == n
    closures = [c for c in outputs.graph.closures if c[0] in members and c[2] in members]
    assert graph.size() == (n - len(members)) + len(closures) > n - len(members)
    vertex = 0
    for seg in members:  # vertices in the order of the CSV: segments sorted, keyframes in order
        for T in outputs.trajectories[seg][1]:
            np.testing.assert_allclose(initial.atPose3(vertex).matrix(), T, atol=1e-6)
            vertex += 1
    rows = (out / f"graph_{k}_vertices.csv").read_text().splitlines()
    assert rows[0] == "id,segment,keyframe,stamp_s" and len(rows) == n + 1
    # the information matrices arrive as the server's sigmas (GTSAM: rotation first)
    f = graph.at(graph.size() - 1)
    sig = f.noiseModel().sigmas()
    np.testing.assert_allclose(sig, [0.02, 0.02, 0.02, 0.3, 0.3, 0.3], rtol=1e-6)
    # the graph is the merge's: optimized from a start 2 m off, it returns to the exported poses
    graph.add(gtsam.PriorFactorPose3(0, initial.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    start = gtsam.Values()
    for i in range(n):
        start.insert(i, initial.atPose3(i).compose(gtsam.Pose3(gtsam.Rot3(), np.array([2.0, -1.0, 0.0]))))
    start.update(0, initial.atPose3(0))
    solved = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
    err = max(np.linalg.norm(solved.atPose3(i).translation() - initial.atPose3(i).translation()) for i in range(n))
    assert err < 0.1, err  # (4e-6 m here; with inverted closures 160 m)


def test_pcd_and_kitti_read_back(merged) -> None:
    o3d = pytest.importorskip("open3d")
    _, outputs, out = merged
    for k, points in outputs.maps.items():
        pcd = o3d.io.read_point_cloud(str(out / f"map_{k}.pcd"))
        np.testing.assert_allclose(np.asarray(pcd.points), points, atol=1e-6)
    for seg, (stamps, T) in outputs.trajectories.items():
        np.testing.assert_allclose(read_kitti_poses(out / "kitti" / f"{seg}.txt"), T, atol=1e-6)
        np.testing.assert_allclose(np.loadtxt(out / "kitti" / f"{seg}.times.txt", ndmin=1), stamps * 1e-9, atol=1e-6)


def test_evo_gives_our_ate_on_the_tum_trajectories(merged, tmp_path: Path) -> None:
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    segs, outputs, out = merged
    for seg, (stamps, T) in outputs.trajectories.items():
        truth = segs[seg].T_world_kf
        write_tum(tmp_path / f"{seg}_gt.tum", stamps, truth)
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / f"{seg}_gt.tum"))
        est = file_interface.read_tum_trajectory_file(str(out / "trajectories" / f"{seg}.tum"))
        ref, est = sync.associate_trajectories(ref, est, max_diff=1e-6)
        est.align(ref)  # evo_ape -a
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        ours = ate_rmse(T, truth, align=True)
        assert abs(ape.get_statistic(metrics.StatisticsType.rmse) - ours) < 1e-3, seg
