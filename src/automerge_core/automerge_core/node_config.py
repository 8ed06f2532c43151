"""The ROS nodes' own parameters: what the core pipelines do not need (queues, QoS
choices, periods, files), one dataclass per node.

They live here, not in automerge_ros, so that one definition serves the node (which
declares every field as a ROS parameter, as it does the core configs) and
``automerge merge --config`` (which reads a node's parameter file without ROS and
must accept, and check, every key the node accepts). A node's parameters are its
core config's fields plus these; the names do not overlap
(:func:`automerge_core.config.split_parameters` routes each key to its class).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from automerge_core.config import from_dict, read_parameter_file, split_parameters
from automerge_core.errors import ConfigError
from automerge_core.link.auth import SigningConfig
from automerge_core.link.budget import BudgetConfig
from automerge_core.link.outbox import OutboxConfig
from automerge_core.link.sync import SyncConfig
from automerge_core.link.wire import WireConfig
from automerge_core.view.foxglove import ViewConfig

__all__ = ["AgentNodeConfig", "ServerNodeConfig", "PlayerNodeConfig", "RecorderNodeConfig", "FleetStatusNodeConfig",
           "NODES", "load_node_parameters"]


@dataclass
class AgentNodeConfig:
    """Node-level parameters of ``automerge_agent`` (the pipeline's are AgentConfig's).

    agent_id: the robot's id, which names its segments and topics; empty: the node's
        namespace with '/' turned into '_' ("agent" in the root namespace).
    sensors_reliable: read scans and IMU reliably (a bag player: a slow agent then
        throttles the player and loses nothing, so its keyframes equal `automerge
        merge`'s); false for live drivers, which publish best effort.
    points_queue_depth: best-effort scan queue [messages] between two takes of the
        IMU poll, which takes every queued scan into the sync while it sheds
        (``sync.max_waiting_scans`` bounds the backlog); without shedding, the queue
        is the backlog and overflows at its oldest.
    imu_queue_depth: best-effort IMU queue [messages] (200 Hz for 5 s).
    imu_poll_period_s: IMU samples are taken from their queue this often [s] (0.005-0.5),
        all at once: one executor wake-up per sample cost a third of a core at 200 Hz.
    idle_flush_s: wall time [s] without a scan or IMU sample after which the scans
        still waiting for IMU samples are processed and the pending sub-maps are sent
        (the stream paused: a bag ended, a driver died); the segment stays open.
    warn_period_s: at most one warning per reason per this many seconds.
    sync: merging of the scan and IMU streams (automerge_core.link.sync).
    outbox: re-sending of unacknowledged keyframes (automerge_core.link.outbox).
    budget: what the robot may send per second, descriptors before geometry
        (automerge_core.link.budget); no budget by default.
    auth: signing of the descriptors (secure profile, automerge_core.link.auth).
    wire: the encoding of descriptors and geometry on the wire (automerge_core.link.wire;
        compact by default, the server reads every encoding).
    """

    agent_id: str = ""
    sensors_reliable: bool = False
    points_queue_depth: int = 50
    imu_queue_depth: int = 1000
    imu_poll_period_s: float = 0.05
    idle_flush_s: float = 3.0
    warn_period_s: float = 5.0
    sync: SyncConfig = field(default_factory=SyncConfig)
    outbox: OutboxConfig = field(default_factory=OutboxConfig)
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    auth: SigningConfig = field(default_factory=SigningConfig)
    wire: WireConfig = field(default_factory=WireConfig)

    def validate(self) -> None:
        if self.points_queue_depth < 1 or self.imu_queue_depth < 1:
            raise ConfigError("points_queue_depth and imu_queue_depth must be >= 1")
        if not 0.005 <= self.imu_poll_period_s <= 0.5:
            raise ConfigError("imu_poll_period_s must be in [0.005, 0.5] s")
        if self.idle_flush_s <= 0 or self.warn_period_s < 0:
            raise ConfigError("idle_flush_s > 0 and warn_period_s >= 0 required")
        self.sync.validate()
        self.outbox.validate()
        self.budget.validate()
        self.wire.validate()


@dataclass
class ServerNodeConfig:
    """Node-level parameters of ``automerge_server`` (the server's are ServerConfig's).

    store_path: SQLite file of the keyframe store; empty: in memory (a restart
        loses everything).
    out_dir: where /automerge/save_results writes the offline outputs by default.
    update_period_s: period [s] of the server's updates (corrections, status, acks); an
        update also runs as soon as the sub-maps it asked for are in. A robot waits for its
        first correction through about one period after its keyframes arrive.
    update_verify_budget_s: wall time [s] an update may spend registering sub-maps (sub-map
        ICP, automerge_core.server.verify; 0: no limit). Where many overlaps grow at once
        (a city's worth of robots), verifying them all in one update held every robot's
        correction back for tens of seconds; past the budget the rest is deferred to the
        next update, which runs at the next tick, and the corrections of what is verified
        go out meanwhile. /automerge/save_results and the final result have no budget, so
        they equal a one-shot `automerge merge`.
    geometry_request_timeout_s: a geometry request unanswered this long [s] is sent again.
    geometry_max_outstanding: at most this many sub-maps asked of one robot and not yet
        received; the rest wait, asked in the order of their expected gain as answers come
        in, so a robot over its byte budget spends it on the verifications that merge most
        (0: no limit).
    diagnostics_period_s: period [s] of /automerge/diagnostics (per robot: bytes received
        per second, keyframes held, sub-maps asked and waited for); 0: never.
    map_frame_prefix: a cluster's map frame is this plus its anchor segment's id.
    map_period_s: period [s] of /automerge/merged_map (only while subscribed); 0: never.
    record_mcap: write every update's snapshot of the merge to this MCAP file, for
        Foxglove (automerge_core.view.foxglove; the demo's results.mcap); empty: no file.
    view: the Foxglove live view (a WebSocket server; off by default).
    """

    store_path: str = ""
    out_dir: str = "results/server"
    update_period_s: float = 1.0
    update_verify_budget_s: float = 1.0
    geometry_request_timeout_s: float = 5.0
    geometry_max_outstanding: int = 16
    diagnostics_period_s: float = 2.0
    map_frame_prefix: str = "automerge/map_"
    map_period_s: float = 10.0
    record_mcap: str = ""
    view: ViewConfig = field(default_factory=ViewConfig)

    def validate(self) -> None:
        if self.update_period_s <= 0 or self.geometry_request_timeout_s <= 0 or self.map_period_s < 0:
            raise ConfigError("update_period_s > 0, geometry_request_timeout_s > 0 and map_period_s >= 0 required")
        if self.update_verify_budget_s < 0:
            raise ConfigError("update_verify_budget_s >= 0 required (0: no limit)")
        if self.geometry_max_outstanding < 0 or self.diagnostics_period_s < 0:
            raise ConfigError("geometry_max_outstanding >= 0 and diagnostics_period_s >= 0 required")
        self.view.validate()


@dataclass
class PlayerNodeConfig:
    """Parameters of ``automerge_player`` (a bag into ROS topics).

    bag: the rosbag2 directory to play.
    rate: playback rate (1.0 real time); 0: as fast as the readers take it.
    topics: topics to play; empty: all.
    start_delay_s: wait [s] after discovery before the first message.
    wait_for_subscribers_s: wait up to this long [s] until every topic has a reader
        (volatile messages published before discovery completes are lost); 0: do not wait.
    drain_timeout_s: at the end, wait until every reliable reader has acknowledged every
        message, as long as the reader is there (a process that died unmatches within
        the DDS lease, about 20 s), at most this long [s]. A slow reader is waited for:
        the tail of the bag is never dropped for being late.
    """

    bag: str = ""
    rate: float = 1.0
    topics: list[str] = field(default_factory=list)
    start_delay_s: float = 0.5
    wait_for_subscribers_s: float = 15.0
    drain_timeout_s: float = 900.0

    def validate(self) -> None:
        if self.rate < 0 or self.start_delay_s < 0 or self.wait_for_subscribers_s < 0 or self.drain_timeout_s <= 0:
            raise ConfigError("rate, start_delay_s, wait_for_subscribers_s >= 0 and drain_timeout_s > 0 required")


@dataclass
class RecorderNodeConfig:
    """Parameters of ``automerge_recorder`` (global poses and the server's results to files).

    agents: the robots whose global poses and paths are recorded.
    out_dir: where everything is written.
    expect_segments: the run is complete once the server holds this many segments...
    settle_s: ...and nothing changed for this long [s]; then the results are saved.
    timeout_s: save and stop after this long [s] in any case.
    """

    agents: list[str] = field(default_factory=list)
    out_dir: str = "results/recorder"
    expect_segments: int = 1
    settle_s: float = 10.0
    timeout_s: float = 600.0

    def validate(self) -> None:
        if self.expect_segments < 0 or self.settle_s < 0 or self.timeout_s <= 0:
            raise ConfigError("expect_segments >= 0, settle_s >= 0 and timeout_s > 0 required")


@dataclass
class FleetStatusNodeConfig:
    """Parameters of ``automerge_fleet_status`` (the operator's view of the fleet's links).

    period_s: print a table every this many seconds [s].
    count: stop after this many tables (0: run until stopped).
    json: print one JSON line per table instead (for scripts and tests).
    """

    period_s: float = 2.0
    count: int = 0
    json: bool = False

    def validate(self) -> None:
        if self.period_s <= 0 or self.count < 0:
            raise ConfigError("period_s > 0 and count >= 0 required")


# node name -> (core config class path, node config class); the core classes load lazily
NODES: dict[str, tuple[str, type]] = {
    "automerge_agent": ("automerge_core.agent.pipeline:AgentConfig", AgentNodeConfig),
    "automerge_server": ("automerge_core.server.merge_server:ServerConfig", ServerNodeConfig),
}


def _core_class(node: str) -> type:
    import importlib

    module, name = NODES[node][0].split(":")
    return getattr(importlib.import_module(module), name)


def load_node_parameters(path: str | Path, node: str) -> tuple[Any, Any]:
    """(core config, node config) of ``node`` ("automerge_agent" or "automerge_server")
    from a ROS parameter file: every key must belong to one of the two (ConfigError
    naming it otherwise), exactly what the node itself would accept. A file without
    that node's section gives both defaults."""
    if node not in NODES:
        raise ConfigError(f"no node {node!r}; known: {', '.join(NODES)}")
    core_cls, node_cls = _core_class(node), NODES[node][1]
    params = read_parameter_file(path).get(node, {})
    core, own = split_parameters(params, core_cls, node_cls, where=f"{path}: {node}")
    return from_dict(core_cls, core), from_dict(node_cls, own)
