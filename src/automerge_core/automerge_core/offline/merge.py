"""The offline pipeline: bags -> agent pipeline per bag -> merge server -> outputs.

The same stages as the online system, called directly (no ROS in the loop):
what a server node would request over the network, the offline job answers from
the keyframes' sub-maps in memory.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.agent.pipeline import AgentConfig, run_agent_on_bag
from automerge_core.config import from_dict
from automerge_core.errors import ConfigError
from automerge_core.eval.report import MergeOutputs, PoseGraphExport, write_outputs
from automerge_core.geometry import inv_T, transform_points
from automerge_core.server.graph import factor_rows
from automerge_core.server.merge_server import MergeResult, MergeServer, ServerConfig
from automerge_core.agent.submap import voxel_downsample
from automerge_core.link.wire import WireConfig, as_received
from automerge_core.node_config import AgentNodeConfig, ServerNodeConfig
from automerge_core.types import Keyframe

__all__ = ["MergeJob", "build_outputs", "cluster_map", "load_merge_config", "load_wire_config", "serve_offline"]

log = logging.getLogger(__name__)


def load_merge_config(path: str | Path | None) -> tuple[AgentConfig, ServerConfig]:
    """Agent and server configs from one YAML: the ROS parameter files' sections
    ``automerge_agent``/``automerge_server`` (config/agent.yaml, config/server.yaml, or
    both in one file), or plain sections ``agent``/``server``. A node's own parameters
    (queues, periods, files: automerge_core.node_config) are accepted and checked as the
    node would check them, then left aside (the agent's ``wire.*``: :func:`load_wire_config`)."""
    agent, server = _load_configs(path)
    return agent[0], server[0]


def load_wire_config(path: str | Path | None) -> WireConfig:
    """The agent's wire encoding (``wire.*`` of its section in ``path``; the default
    without one): what a live server would receive, which an offline merge reproduces."""
    return _load_configs(path)[0][1].wire


def _load_configs(path: str | Path | None) -> tuple[tuple[AgentConfig, AgentNodeConfig],
                                                   tuple[ServerConfig, ServerNodeConfig]]:
    """(core, node) configs of the agent and the server sections of ``path``."""
    from automerge_core.config import read_parameter_file, split_parameters

    if path is None:
        return (AgentConfig(), AgentNodeConfig()), (ServerConfig(), ServerNodeConfig())
    sections = read_parameter_file(path)
    unknown = set(sections) - {"agent", "server", "automerge_agent", "automerge_server"}
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {sorted(unknown)}; expected automerge_agent and/or "
                          "automerge_server (or agent and/or server)")

    def configs(names: tuple[str, str], core_cls: type, node_cls: type) -> Any:
        params = next((sections[n] for n in names if n in sections), {})
        core, node = split_parameters(params, core_cls, node_cls, where=f"{path}: {names[1]}")
        return from_dict(core_cls, core), from_dict(node_cls, node)  # the node's checked like the node checks it

    return (configs(("agent", "automerge_agent"), AgentConfig, AgentNodeConfig),
            configs(("server", "automerge_server"), ServerConfig, ServerNodeConfig))


def serve_offline(server: MergeServer, keyframes: list[Keyframe], max_rounds: int = 10,
                  on_result: Callable[[MergeResult], None] | None = None) -> MergeResult:
    """Feed keyframes to the server and answer its geometry requests from their sub-maps
    (automerge_core.server.loop.serve, one update after all keyframes); ``on_result`` sees
    every update's result."""
    from automerge_core.server.loop import serve

    submaps = {(kf.segment_id, kf.index): kf.submap for kf in keyframes}
    return serve(server, keyframes, lambda seg, idx: submaps.get((seg, idx)), max_rounds=max_rounds,
                 on_result=on_result)


def cluster_map(result: MergeResult, cluster: int, submap_of: Callable[[str, int], np.ndarray | None],
                map_voxel_m: float = 1.0) -> np.ndarray:
    """The merged point cloud of one cluster in its map frame, voxel-downsampled (M, 3) float32."""
    parts = []
    for s in result.clusters[cluster]:
        for i, T in enumerate(result.poses.get(s, [])):
            pts = submap_of(s, i)
            if pts is not None and len(pts):
                parts.append(transform_points(T, np.asarray(pts, dtype=np.float64)))
    if not parts:
        return np.zeros((0, 3), np.float32)
    return voxel_downsample(np.concatenate(parts), map_voxel_m).astype(np.float32)


def build_outputs(server: MergeServer, result: MergeResult,
                  submap_of: Callable[[str, int], np.ndarray | None] | None = None,
                  map_voxel_m: float = 1.0) -> MergeOutputs:
    """MergeOutputs of a server state; maps from ``submap_of`` (default: the geometry the server holds)."""
    submap_of = submap_of or server.geometry
    segments = sorted(result.cluster_of)
    maps = {k: cluster_map(result, k, submap_of, map_voxel_m) for k in range(len(result.clusters))}
    maps = {k: m for k, m in maps.items() if len(m)}
    difference = None
    accepted = [c for c in result.closures if c.accepted]
    if accepted:
        pairs: dict[tuple[str, str], list[tuple[int, int]]] = {}
        for c in accepted:
            pairs.setdefault((c.seg_a, c.seg_b), []).append((c.idx_a, c.idx_b))
        (a, b), matches = max(pairs.items(), key=lambda kv: len(kv[1]))
        da, db = server.descriptors(a), server.descriptors(b)
        difference = (a, b, 1.0 - da @ db.T, np.array(matches))
    bcfg = server.config.backend
    odometry = {s: server.keyframe_poses(s) for s in segments}
    closures = []
    for o, h in zip(result.overlaps, result.matches):
        if not o.accepted:
            continue
        Ta, Tb = odometry[o.seg_a][1], odometry[o.seg_b][1]
        for m in factor_rows(len(h.idx_a), server.config.max_factors_per_overlap):  # as the graph has them
            ia, ib = int(h.idx_a[m]), int(h.idx_b[m])
            closures.append((o.seg_a, ia, o.seg_b, ib, inv_T(Ta[ia]) @ o.T_a_b @ Tb[ib]))
    graph = PoseGraphExport(closures, (bcfg.odom_sigma_m, bcfg.odom_sigma_rad),
                            (bcfg.closure_sigma_m, bcfg.closure_sigma_rad))
    return MergeOutputs(
        segments=segments,
        clusters=[list(c) for c in result.clusters],
        trajectories={s: (result.stamps_ns[s], result.poses[s]) for s in segments},
        odometry=odometry,
        closures=[c.to_dict() for c in result.closures],
        weights=dict(result.weights),
        maps=maps,
        difference=difference,
        extra={"server_stats": dict(result.stats),
               "overlaps": [{"a": o.seg_a, "b": o.seg_b, "direction": o.direction, "length_m": round(o.length_m, 1),
                             "matches": o.num_matches, "accepted": o.accepted, "status": o.status,
                             "reason": o.reason} for o in result.overlaps]},
        graph=graph,
    )


def _agent_job(bag: str, config: AgentConfig, points_topic: str | None, imu_topic: str | None,
               progress: bool) -> tuple[list[Keyframe], dict[str, Any]]:
    from automerge_core.agent.pipeline import AgentPipeline

    pipe = AgentPipeline(config, Path(bag).name)
    t0 = time.perf_counter()
    keyframes = run_agent_on_bag(bag, points_topic=points_topic, imu_topic=imu_topic, pipeline=pipe,
                                 progress=progress)
    return keyframes, {"stats": dict(pipe.stats), "timings_s": dict(pipe.timings_s),
                       "wall_s": time.perf_counter() - t0}


class _Recording:
    """results.mcap of an offline merge: a snapshot per server update, the maps with the last
    (offline there is no clock: the updates are stamped a second apart)."""

    def __init__(self, path: Path, submap_of: Callable[[str, int], np.ndarray | None]):
        import foxglove

        from automerge_core.view.foxglove import MergeView, record

        self._ctx = foxglove.Context()
        self._writer = record(path, self._ctx)
        self._view = MergeView(self._ctx)
        self._submap_of = submap_of
        self._n = 0

    def snapshot(self, result: MergeResult) -> None:
        self._n += 1
        self._view.snapshot(result, None, self._n * 1_000_000_000)

    def close(self, result: MergeResult) -> None:
        self._n += 1
        self._view.snapshot(result, self._submap_of, self._n * 1_000_000_000, final=True)
        self._writer.close()


class MergeJob:
    """`automerge merge` as a function: bags in, MergeOutputs out.

    wire: the agents' wire encoding (automerge_core.link.wire; default: what an agent
        sends by default). The server merges the keyframes as a live server receives them,
        their descriptors and sub-maps encoded and decoded, so that offline and live merge
        the same numbers (with int8 descriptors and 1 cm geometry the merged poses move by
        millimetres otherwise). ``WireConfig(descriptor_encoding="float32",
        geometry_encoding="pointcloud2")`` merges the agents' float32 output unchanged.
    """

    def __init__(self, agent_config: AgentConfig | None = None, server_config: ServerConfig | None = None, *,
                 points_topic: str | None = None, imu_topic: str | None = None, jobs: int = 1,
                 wire: WireConfig | None = None) -> None:
        self.agent_config = agent_config or AgentConfig()
        self.server_config = server_config or ServerConfig()
        self.wire = wire or WireConfig()
        self.wire.validate()
        self.points_topic, self.imu_topic, self.jobs = points_topic, imu_topic, max(1, int(jobs))
        self._gt_in_map: dict[str, np.ndarray] | None = None

    def run_agents(self, bags: list[Path]) -> tuple[list[Keyframe], dict[str, Any]]:
        from tqdm import tqdm

        keyframes: list[Keyframe] = []
        per_bag: dict[str, Any] = {}
        bags = [Path(b) for b in bags]
        if self.jobs == 1 or len(bags) == 1:
            for bag in tqdm(bags, desc="agents", unit="bag", disable=len(bags) == 1):
                kfs, info = _agent_job(str(bag), self.agent_config, self.points_topic, self.imu_topic, True)
                keyframes += kfs
                per_bag[bag.name] = info
        else:
            import multiprocessing as mp

            # spawn: torch and open3d do not survive fork reliably.
            with ProcessPoolExecutor(self.jobs, mp_context=mp.get_context("spawn")) as pool:
                futures = {bag.name: pool.submit(_agent_job, str(bag), self.agent_config, self.points_topic,
                                                 self.imu_topic, False) for bag in bags}
                for name, fut in tqdm(futures.items(), desc="agents", unit="bag"):
                    kfs, info = fut.result()
                    keyframes += kfs
                    per_bag[name] = info
        return keyframes, per_bag

    def run(self, bags: list[Path], ground_truth: Path | None = None, record: Path | None = None) -> MergeOutputs:
        """``record``: an MCAP file for Foxglove with a snapshot of every server update
        (automerge_core.view.foxglove)."""
        t0 = time.perf_counter()
        keyframes, per_bag = self.run_agents(bags)
        keyframes = [as_received(kf, self.wire) for kf in keyframes]
        t_agents = time.perf_counter() - t0
        log.info("agents: %d keyframes from %d bags in %.1f s", len(keyframes), len(bags), t_agents)
        t1 = time.perf_counter()
        server = MergeServer(self.server_config)
        by_key = {(kf.segment_id, kf.index): kf.submap for kf in keyframes}
        recorder = _Recording(record, lambda s, i: by_key.get((s, i))) if record is not None else None
        result = serve_offline(server, keyframes, on_result=recorder.snapshot if recorder else None)
        if recorder is not None:
            recorder.close(result)
        t_server = time.perf_counter() - t1
        outputs = build_outputs(server, result, lambda s, i: by_key.get((s, i)))
        server.close()
        outputs.timings_s = {"agents": t_agents, "server": t_server, "total": time.perf_counter() - t0}
        outputs.extra["agents"] = {name: {"keyframes": info["stats"].get("keyframes", 0),
                                          "scans": info["stats"].get("scans", 0),
                                          "timings_s": {k: round(v, 2) for k, v in info["timings_s"].items()}}
                                   for name, info in per_bag.items()}
        if ground_truth is not None:
            from automerge_core.eval.evaluate import evaluate_outputs
            from automerge_core.sim import load_ground_truth

            gt_root = Path(ground_truth).parent if Path(ground_truth).is_file() else Path(ground_truth)
            evaluation = evaluate_outputs(outputs, load_ground_truth(gt_root))
            self._gt_in_map = evaluation.pop("_gt_in_map", None)
            outputs.extra["evaluation"] = evaluation
        return outputs

    def write(self, outputs: MergeOutputs, out_dir: Path, plots: bool = True) -> Path:
        out = write_outputs(outputs, out_dir, plots=plots)
        if plots and self._gt_in_map:
            from automerge_core.eval.plots import plot_trajectories

            plot_trajectories(outputs, Path(out_dir) / "plots" / "merged_vs_ground_truth.png", self._gt_in_map)
        return out
