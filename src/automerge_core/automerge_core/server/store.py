"""Persistent SQLite store of the merge server (stdlib sqlite3, WAL mode).

Everything the server receives is written (and committed) as it arrives:
keyframes (descriptor blobs, poses, stamps, model), sub-map geometry, the
cached results of sub-map registrations (the expensive step), the rejection
counters, the latest closure ledger and weights, the frozen segments'
poses (so that a restarted server does not solve a large cluster whole), and
the overlap hypotheses of settled pairs with the keyframe counts they hold for
(so that it does not match every pair again). A server reopened on the same
file replays the keyframes and reuses the cached registrations, so it reaches
the same result without recomputing the ICP.
"""

from __future__ import annotations

import json
import logging
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from automerge_core.errors import InputError
from automerge_core.types import Keyframe, SegmentLink

__all__ = ["StoreConfig", "KeyframeStore"]

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS keyframes (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    segment_id TEXT NOT NULL, idx INTEGER NOT NULL, stamp_ns INTEGER NOT NULL,
    pose BLOB NOT NULL, distance_m REAL NOT NULL, descriptor BLOB NOT NULL,
    model TEXT NOT NULL, yaw_hint_rad REAL, link TEXT, UNIQUE (segment_id, idx));
CREATE TABLE IF NOT EXISTS geometry (
    segment_id TEXT NOT NULL, idx INTEGER NOT NULL, points BLOB NOT NULL,
    PRIMARY KEY (segment_id, idx));
CREATE TABLE IF NOT EXISTS registrations (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS ledger (id INTEGER PRIMARY KEY, record TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS weights (a TEXT NOT NULL, b TEXT NOT NULL, w REAL NOT NULL,
    PRIMARY KEY (a, b));
CREATE TABLE IF NOT EXISTS frozen (segment_id TEXT PRIMARY KEY, anchor TEXT NOT NULL,
    T_map_odom BLOB NOT NULL, poses BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS hypotheses (seg_a TEXT NOT NULL, seg_b TEXT NOT NULL,
    n_a INTEGER NOT NULL, n_b INTEGER NOT NULL, records TEXT NOT NULL, PRIMARY KEY (seg_a, seg_b));
"""


@dataclass
class StoreConfig:
    """Persistence.

    synchronous: SQLite ``PRAGMA synchronous`` ("NORMAL": durable against a
        process crash in WAL mode, fast; "FULL": also against power loss).
    keep_geometry: keep sub-map geometry on disk once registered (false drops
        it after the registration result is cached, to bound the file size).
    """

    synchronous: str = "NORMAL"
    keep_geometry: bool = True


class KeyframeStore:
    """The server's on-disk state. ``path`` None: an in-memory database."""

    def __init__(self, path: str | Path | None, config: StoreConfig | None = None):
        self.config = config or StoreConfig()
        self.path = None if path is None else Path(path)
        try:
            self.db = sqlite3.connect(":memory:" if path is None else str(path),
                                      check_same_thread=False, isolation_level=None)
            if path is not None:
                self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute(f"PRAGMA synchronous={self.config.synchronous}")
            self.db.executescript(_SCHEMA)
            columns = {row[1] for row in self.db.execute("PRAGMA table_info(keyframes)")}
            if "link" not in columns:  # a store written before segment links
                self.db.execute("ALTER TABLE keyframes ADD COLUMN link TEXT")
        except sqlite3.DatabaseError as exc:
            raise InputError(f"cannot open the server store {path}: {exc}") from exc

    def close(self) -> None:
        self.db.close()

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """Writes inside commit together or not at all (a kill between them leaves neither)."""
        self.db.execute("BEGIN")
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    # -- meta -------------------------------------------------------------------------------
    def set_meta(self, key: str, value: Any) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value)))

    def get_meta(self, key: str, default: Any = None) -> Any:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    # -- keyframes --------------------------------------------------------------------------
    def put_keyframe(self, kf: Keyframe) -> None:
        self.db.execute(
            "INSERT INTO keyframes (segment_id, idx, stamp_ns, pose, distance_m, descriptor, model,"
            " yaw_hint_rad, link) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (kf.segment_id, int(kf.index), int(kf.stamp_ns),
             np.asarray(kf.T_odom_keyframe, np.float64).tobytes(), float(kf.distance_m),
             np.asarray(kf.descriptor, np.float32).tobytes(), kf.model,
             None if not np.isfinite(kf.yaw_hint_rad) else float(kf.yaw_hint_rad),
             None if kf.link is None else json.dumps(
                 {"from_segment": kf.link.from_segment, "T_prev_odom": np.asarray(kf.link.T_prev_odom).tolist(),
                  "sigmas": np.asarray(kf.link.sigmas).tolist()})))

    def keyframes(self) -> list[Keyframe]:
        """All stored keyframes in arrival order (without sub-maps)."""
        out = []
        for seg, idx, stamp, pose, dist, desc, model, yaw, link in self.db.execute(
                "SELECT segment_id, idx, stamp_ns, pose, distance_m, descriptor, model, yaw_hint_rad, link"
                " FROM keyframes ORDER BY seq"):
            lk = None
            if link is not None:
                d = json.loads(link)
                lk = SegmentLink(d["from_segment"], np.asarray(d["T_prev_odom"], np.float64),
                                 np.asarray(d["sigmas"], np.float64))
            out.append(Keyframe(seg, idx, stamp, np.frombuffer(pose, np.float64).reshape(4, 4).copy(),
                                dist, np.frombuffer(desc, np.float32).copy(), model,
                                float("nan") if yaw is None else yaw, link=lk))
        return out

    # -- geometry ---------------------------------------------------------------------------
    def put_geometry(self, segment_id: str, index: int, points: np.ndarray) -> None:
        self.db.execute("INSERT OR REPLACE INTO geometry VALUES (?, ?, ?)",
                        (segment_id, int(index), np.asarray(points, np.float32).tobytes()))

    def get_geometry(self, segment_id: str, index: int) -> np.ndarray | None:
        row = self.db.execute("SELECT points FROM geometry WHERE segment_id = ? AND idx = ?",
                              (segment_id, int(index))).fetchone()
        return None if row is None else np.frombuffer(row[0], np.float32).reshape(-1, 3)

    def geometry_keys(self) -> set[tuple[str, int]]:
        return {(s, i) for s, i in self.db.execute("SELECT segment_id, idx FROM geometry")}

    def drop_geometry(self, keys: list[tuple[str, int]]) -> None:
        self.db.executemany("DELETE FROM geometry WHERE segment_id = ? AND idx = ?",
                            [(s, int(i)) for s, i in keys])

    # -- registrations, ledger --------------------------------------------------------------
    def put_registration(self, key: str, value: dict) -> None:
        self.db.execute("INSERT OR REPLACE INTO registrations VALUES (?, ?)", (key, json.dumps(value)))

    def get_registration(self, key: str) -> dict | None:
        row = self.db.execute("SELECT value FROM registrations WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def registrations(self) -> dict[str, dict]:
        return {k: json.loads(v) for k, v in self.db.execute("SELECT key, value FROM registrations")}

    def replace_ledger(self, records: list[dict], weights: dict[tuple[str, str], float]) -> None:
        self.db.execute("BEGIN")
        self.db.execute("DELETE FROM ledger")
        self.db.executemany("INSERT INTO ledger (record) VALUES (?)",
                            [(json.dumps(r),) for r in records])
        self.db.execute("DELETE FROM weights")
        self.db.executemany("INSERT INTO weights VALUES (?, ?, ?)",
                            [(a, b, float(w)) for (a, b), w in weights.items()])
        self.db.execute("COMMIT")

    def ledger(self) -> list[dict]:
        return [json.loads(r) for (r,) in self.db.execute("SELECT record FROM ledger ORDER BY id")]

    # -- frozen segments --------------------------------------------------------------------
    def replace_frozen(self, frozen: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]) -> None:
        """cluster anchor -> segment -> (T_map_odom, (n, 4, 4) T_map_keyframe), all at once."""
        with self.transaction():
            self.db.execute("DELETE FROM frozen")
            self.db.executemany("INSERT INTO frozen VALUES (?, ?, ?, ?)", [
                (seg, anchor, np.asarray(T, np.float64).tobytes(), np.asarray(P, np.float64).tobytes())
                for anchor, segs in frozen.items() for seg, (T, P) in segs.items()])

    def frozen(self) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
        out: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        for seg, anchor, T, P in self.db.execute(
                "SELECT segment_id, anchor, T_map_odom, poses FROM frozen ORDER BY segment_id"):
            out.setdefault(anchor, {})[seg] = (np.frombuffer(T, np.float64).reshape(4, 4).copy(),
                                               np.frombuffer(P, np.float64).reshape(-1, 4, 4).copy())
        return out

    # -- settled pairs' overlap hypotheses ---------------------------------------------------
    def put_hypotheses(self, rows: list[tuple[str, str, int, int, list[dict]]],
                       dropped: list[tuple[str, str]]) -> None:
        """(seg_a, seg_b, n_a, n_b, records) replace a pair's; ``dropped`` pairs are removed."""
        self.db.executemany("INSERT OR REPLACE INTO hypotheses VALUES (?, ?, ?, ?, ?)",
                            [(a, b, int(na), int(nb), json.dumps(r)) for a, b, na, nb, r in rows])
        self.db.executemany("DELETE FROM hypotheses WHERE seg_a = ? AND seg_b = ?", dropped)

    def hypotheses(self) -> list[tuple[str, str, int, int, list[dict]]]:
        return [(a, b, na, nb, json.loads(r)) for a, b, na, nb, r in self.db.execute(
            "SELECT seg_a, seg_b, n_a, n_b, records FROM hypotheses ORDER BY seg_a, seg_b")]
