"""Bytes on the wire per km per robot, before (float32 + PointCloud2) and after (compact wire format).

    python bench/wire_bytes.py --work /tmp/eval_demo7 [--work DIR ...] [--descriptor-encoding float16]
                               [--recall-descriptors fused] [--resolution-m 0.01] [--zstd-level 3]
                               [--max-points 8000]
    python bench/wire_bytes.py --held-out demo:99:hdl64 --held-out-cache /tmp/place_cache

WORK is a folder of bench/eval_sim.py (simulated bags, ground truth and the agents'
keyframes cached in keyframes.pkl: real keyframes with their wire sub-maps). For each
format, every keyframe goes through the messages the nodes send
(automerge_ros.conversions: SubmapDescriptor, KeyframeGeometry) and back, and the
server runs offline on what it decoded, asking for geometry as the node does: the
keyframes arrive without sub-maps, and after each update the server gets the sub-maps
it names in ``needed_geometry()`` until it names none. Bytes are the serialized
(CDR) sizes of those messages, the server node's ``bytes_received`` accounting, per
km of each recording's ground-truth length (automerge_core.eval.evaluate.bytes_per_km,
the report's ``bytes_per_km_split``). One offline update requests fewer sub-maps than
a live server that updates every second while the segments grow (the demo's
report.json counts those).

Also prints: top-1 place recall among the other segments' keyframes (the server's
cosine comparison, correct within 10 m, queries with another segment's keyframe within
8 m) with the agents' descriptors as float32 and decoded from each compact encoding; the
merge of each format (clusters, merged keyframe ATE per cluster); geometry encode and
decode time per keyframe; and the point error of the quantization (max per axis and
RMS of the 3-D error, m). With --held-out: `automerge eval-place`'s rotation x
translation grid (the README's place-recognition protocol) on that simulated city, each
descriptor as float32 and decoded from each compact encoding (mean Recall@1). Asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from automerge_core.agent.submap import random_subset
from automerge_core.eval.evaluate import bytes_per_km
from automerge_core.link.segment_ids import agent_of
from automerge_core.link.wire import (
    DESCRIPTOR_ENCODINGS,
    WireConfig,
    decode_descriptor,
    decode_geometry,
    encode_descriptor,
    encode_geometry,
)
from automerge_core.server.merge_server import MergeServer, ServerConfig
from automerge_core.sim import load_ground_truth
from automerge_ros.conversions import (
    geometry_to_msg,
    keyframe_to_msg,
    msg_to_geometry,
    msg_to_keyframe,
    serialized_size,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_place_lanes import _load, _travel_frame  # noqa: E402
from eval_sim import _evaluate  # noqa: E402

KEY_BYTES = 32  # an HMAC-SHA256 tag, as the secure profile sends (0 without it)
ENCODINGS = tuple(DESCRIPTOR_ENCODINGS)  # float32 first: the others are compared with it


def _recall(work: Path, recompute: str = "") -> dict[str, float]:
    seg, kfs, T_world = _load(work)
    vectors = [k.descriptor for k in kfs]
    if recompute:  # another model's descriptors of the wire sub-maps (bench_place_lanes.py's way)
        from automerge_core.descriptor import get_descriptor

        model = get_descriptor(recompute)
        vectors = [model.compute(c) for c in _travel_frame(kfs, seg)]
    pos = T_world[:, :2, 3]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    other = seg[:, None] != seg[None]
    has = np.where(other, dist, np.inf).min(axis=1) < 8.0
    out, top = {}, {}
    for enc in ENCODINGS:
        V = np.stack([decode_descriptor(*encode_descriptor(v, enc), len(v)) for v in vectors])
        S = np.where(other, V @ V.T, -np.inf)
        top[enc] = S.argmax(axis=1)
        out[enc] = float((dist[np.arange(len(S)), top[enc]] < 10.0)[has].mean())
    out["queries"], out["dim"] = int(has.sum()), int(len(vectors[0]))
    for enc in ENCODINGS[1:]:
        out[f"same_top1_{enc}"] = float((top[enc] == top["float32"])[has].mean())
    return out


def _variants(kfs: dict) -> None:
    """Bytes per point of the codec variants tried for the geometry, on every 10th sub-map."""
    import lz4.frame
    import zstandard

    subs = [k.submap for ks in kfs.values() for k in ks if k.submap is not None and len(k.submap)][::10]

    def planes(u: np.ndarray) -> bytes:
        return np.ascontiguousarray(u.astype("<u2").T).view(np.uint8).reshape(3, -1, 2).transpose(0, 2, 1).tobytes()

    def zigzag_differences(codes: np.ndarray) -> np.ndarray:
        """Consecutive codes' differences modulo 2**16, zigzag-coded (the wire format's step)."""
        d = np.diff(codes, axis=0, prepend=np.zeros((1, 3), np.int64)).astype(np.int16).astype(np.int32)
        return (d << 1) ^ (d >> 15)

    for r in (0.01, 0.02, 0.05, 0.1):
        sizes: dict[str, list[float]] = {}
        for p in subs:
            q = np.rint(p.astype(np.float64) / r).astype(np.int64)
            u = q - q.min(axis=0)
            zz = zigzag_differences(u)
            for name, data in (("int16, zstd 3", u.astype("<u2").tobytes()),
                               ("int16 byte planes, zstd 3", planes(u)),
                               ("differences, byte planes, lz4", None),
                               ("differences, byte planes, zstd 3", None),
                               ("differences, byte planes, zstd 19", None)):
                if data is None:
                    data = planes(zz)
                if "lz4" in name:
                    n = len(lz4.frame.compress(data))
                else:
                    n = len(zstandard.ZstdCompressor(level=19 if "19" in name else 3).compress(data))
                sizes.setdefault(name, []).append(n / len(p))
            # the agent's 1 m voxels apart from the place inside them (what a step cannot drop)
            cell = max(int(round(1.0 / r)), 1)
            voxel = np.floor_divide(q, cell)
            offset = q - cell * voxel
            offsets = offset.T.astype(np.uint8).tobytes()  # fewer than 100 steps per voxel at these steps
            split = (len(zstandard.ZstdCompressor(level=3).compress(planes(zigzag_differences(voxel))))
                     + len(zstandard.ZstdCompressor(level=3).compress(offsets)))
            sizes.setdefault("1 m voxels' differences and offsets apart, zstd 3", []).append(split / len(p))
            entropy = 0.0
            for axis in range(3):
                f = np.bincount(offset[:, axis]) / len(p)
                entropy -= float(np.sum(f[f > 0] * np.log2(f[f > 0])))
            sizes.setdefault("order-0 entropy of the offsets alone", []).append(entropy / 8)
        print(f"  codec variants at {r} m ({len(subs)} sub-maps): " +
              "; ".join(f"{k} {np.mean(v):.2f}" for k, v in sizes.items()) + " B/point")


def _held_out(spec: str, cache: Path | None, names: list[str], max_queries: int) -> dict:
    """``automerge eval-place``'s rotation x translation grid on a simulated held-out city (the
    README's place-recognition protocol), each descriptor as float32 and decoded from each
    compact encoding: mean Recall@1 per descriptor and encoding."""
    from automerge_core.cli.train import simulated_set
    from automerge_core.descriptor.evaluation import Embedder, EvalConfig, evaluate_submaps, make_embedders

    def wrapped(base: Embedder, enc: str, cache_codes: dict) -> Embedder:
        def encode(clouds):
            if cache_codes.get("clouds") is not clouds:  # one base encoding for the three wrappers
                cache_codes["clouds"], cache_codes["codes"] = clouds, base.encode(clouds)
            codes = np.asarray(cache_codes["codes"], dtype=np.float32)
            return np.stack([decode_descriptor(*encode_descriptor(c, enc), len(c)) for c in codes])

        return Embedder(f"{base.name}@{enc}", encode, base.score)

    embedders = []
    for base in make_embedders(names):
        shared: dict = {}
        embedders += [wrapped(base, enc, shared) for enc in ENCODINGS]
    res = evaluate_submaps(simulated_set(spec, cache), embedders, EvalConfig(max_queries=max_queries))
    return {name: round(r["mean_recall_at_1"], 4) for name, r in res["descriptors"].items()} | {
        "queries": res["dataset"]["queries"]}


def _run_format(kfs: dict, wire: WireConfig | None, signed: bool) -> tuple[dict, object, dict]:
    """The server offline on what the messages of one format carry; (bytes per segment, result, stats)."""
    desc_enc = wire.descriptor_encoding if wire else "float32"
    received: dict[str, dict[str, int]] = {}
    subs = {}
    srv = MergeServer(ServerConfig())
    for ks in kfs.values():
        for k in ks:
            msg = keyframe_to_msg(k, agent_of(k.segment_id), f"{agent_of(k.segment_id)}/odom", desc_enc)
            if signed:
                msg.hmac = bytes(KEY_BYTES)
            back = msg_to_keyframe(msg)
            if srv.add_keyframe(back):
                per = received.setdefault(k.segment_id, {"descriptor": 0, "geometry": 0})
                per["descriptor"] += serialized_size(msg)
            subs[(k.segment_id, k.index)] = (k.stamp_ns, k.submap)
    t_enc, t_dec, requested = [], [], 0
    r = None
    for _ in range(20):
        r = srv.update()
        need = srv.needed_geometry()
        if not need:
            break
        for s, i in need:
            stamp, pts = subs[(s, i)]
            t0 = time.perf_counter()
            g = geometry_to_msg(pts, agent_of(s), s, i, stamp, f"{agent_of(s)}/lidar", wire)
            t1 = time.perf_counter()
            points = msg_to_geometry(g)
            t2 = time.perf_counter()
            t_enc.append(t1 - t0)
            t_dec.append(t2 - t1)
            requested += 1
            srv.add_geometry(s, i, points)
            per = received.setdefault(s, {"descriptor": 0, "geometry": 0})
            per["geometry"] += serialized_size(g)
            per["geometry_messages"] = per.get("geometry_messages", 0) + 1
    stats = {"geometry_requested": requested, "geometry_encode_ms": 1e3 * float(np.mean(t_enc or [0])),
             "geometry_decode_ms": 1e3 * float(np.mean(t_dec or [0]))}
    return received, r, stats


def _capped(kfs: dict, max_points: int) -> dict:
    """The keyframes with their wire sub-maps cut to ``max_points`` by the agent's own
    subset (submap.random_subset, seeded by the keyframe index as SubmapBuilder.wire_copy
    is): the cached copies are a uniform random subset of the sub-map's voxel centroids
    already, so a further one is distributed as the agent's would be with
    ``submap.wire_max_points`` at that."""
    if max_points <= 0:
        return kfs
    def cut(k):
        return k if k.submap is None else dataclasses.replace(k, submap=random_subset(k.submap, max_points, k.index))

    return {name: [cut(k) for k in ks] for name, ks in kfs.items()}


def _by_recording(received: dict) -> dict:
    out: dict[str, dict[str, int]] = {}
    for s, v in received.items():
        acc = out.setdefault(s.split("#")[0], {})
        for kind, n in v.items():
            acc[kind] = acc.get(kind, 0) + n
    return out


def _quantization(kfs: dict, wire: WireConfig) -> dict:
    err_max, sq, n, t_enc, t_dec, size, pts_n = 0.0, 0.0, 0, [], [], 0, 0
    for ks in kfs.values():
        for k in ks[::3]:
            if k.submap is None or len(k.submap) == 0:
                continue
            t0 = time.perf_counter()
            payload = encode_geometry(k.submap, wire.geometry_resolution_m, wire.zstd_level)
            t1 = time.perf_counter()
            back = decode_geometry(payload)
            t_dec.append(time.perf_counter() - t1)
            t_enc.append(t1 - t0)
            e = back.astype(np.float64) - k.submap.astype(np.float64)
            err_max = max(err_max, float(np.abs(e).max()))
            sq += float((e**2).sum())
            n += len(e)
            size += len(payload)
            pts_n += len(k.submap)
    return {"submaps": len(t_enc), "error_max_per_axis_m": err_max, "error_rms_m": float(np.sqrt(sq / max(n, 1))),
            "bytes_per_point": size / max(pts_n, 1), "encode_ms": 1e3 * float(np.mean(t_enc)),
            "decode_ms": 1e3 * float(np.mean(t_dec))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, action="append", default=[])
    ap.add_argument("--descriptor-encoding", default=WireConfig().descriptor_encoding,
                    help=f"the compact descriptor encoding ({', '.join(ENCODINGS[1:])}; default: the agent config's)")
    ap.add_argument("--resolution-m", type=float, default=WireConfig().geometry_resolution_m)
    ap.add_argument("--zstd-level", type=int, default=WireConfig().zstd_level)
    ap.add_argument("--max-points", type=int, default=0,
                    help="cap the cached wire sub-maps at this many points, a seeded random subset kept in "
                         "order as the agent's SubmapBuilder.wire_copy takes it (submap.wire_max_points; "
                         "0: as cached)")
    ap.add_argument("--signed", action="store_true", help="count a 32-byte HMAC on every descriptor")
    ap.add_argument("--recall-descriptors", default="",
                    help="comma-separated registry names whose recall is measured as well, recomputed from the "
                         "wire sub-maps (e.g. fused; the bytes and the merge use the agents' own descriptors)")
    ap.add_argument("--held-out", default="", metavar="PRESET:SEED:LIDAR",
                    help="also the place-recognition protocol of `automerge eval-place` on this simulated city "
                         "(the README's held-out city: demo:99:hdl64), each descriptor in every encoding")
    ap.add_argument("--held-out-descriptors", default="fused,bev_spectrum")
    ap.add_argument("--held-out-cache", type=Path, default=None, help="cache of the simulated sub-map set")
    ap.add_argument("--max-queries", type=int, default=300, help="held-out queries at most")
    ap.add_argument("--variants", action="store_true",
                    help="also the geometry codec variants tried and the offsets' entropy (B/point)")
    args = ap.parse_args()
    wire = WireConfig(descriptor_encoding=args.descriptor_encoding, geometry_resolution_m=args.resolution_m,
                      zstd_level=args.zstd_level)
    wire.validate()
    if args.held_out:
        names = [n for n in args.held_out_descriptors.split(",") if n]
        held = _held_out(args.held_out, args.held_out_cache, names, args.max_queries)
        print(f"held-out city {args.held_out} ({held['queries']} queries, mean Recall@1 over the rotation x "
              f"translation grid):")
        for name in names:
            r = {enc: held[f"{name}@{enc}"] for enc in ENCODINGS}
            print(f"  {name}: float32 {r['float32']:.4f}, " + ", ".join(
                f"{enc} {r[enc]:.4f} ({r[enc] - r['float32']:+.4f})" for enc in ENCODINGS[1:]))
        if args.held_out_cache:
            (args.held_out_cache / "wire_recall.json").write_text(json.dumps(held, indent=1) + "\n")
    all_out = {}
    for work in args.work:
        kfs = _capped(pickle.loads((work / "keyframes.pkl").read_bytes()), args.max_points)
        gt = load_ground_truth(work)
        lengths = {s: gt.segments[s]["length_m"] for s in {n.split("#")[0] for n in kfs} if s in gt.segments}
        out: dict = {"recall": _recall(work), "quantization": _quantization(kfs, wire)}
        if args.variants:
            _variants(kfs)
        for name in [n for n in args.recall_descriptors.split(",") if n]:
            out[f"recall_{name}"] = _recall(work, name)
        for key in [k for k in out if k.startswith("recall")]:
            rec = out[key]
            which = "agents' descriptors" if key == "recall" else key[7:] + " of the wire sub-maps"
            print(f"{work}: place recall R@1, {which} (dim {rec['dim']}, {rec['queries']} queries): " +
                  ", ".join(f"{enc} {rec[enc]:.4f}" for enc in ENCODINGS) + "; same top-1 as float32: " +
                  ", ".join(f"{enc} {rec['same_top1_' + enc]:.4f}" for enc in ENCODINGS[1:]))
        q = out["quantization"]
        print(f"  geometry int16_zstd at {wire.geometry_resolution_m} m, zstd {wire.zstd_level} ({q['submaps']} "
              f"sub-maps): {q['bytes_per_point']:.2f} B/point (float32: 12), encode {q['encode_ms']:.2f} ms, "
              f"decode {q['decode_ms']:.2f} ms per keyframe; error max {q['error_max_per_axis_m']:.4f} m per axis, "
              f"RMS {q['error_rms_m']:.4f} m")
        results = {}
        for label, w in (("before", None), ("after", wire)):
            desc_enc = w.descriptor_encoding if w else "float32"
            t0 = time.perf_counter()
            received, r, stats = _run_format(kfs, w, args.signed)
            ev = _evaluate(r, gt)
            split = bytes_per_km(_by_recording(received), lengths)
            results[label] = {"bytes_per_km": split, "merge": ev, **stats}
            name = "float32 + PointCloud2" if w is None else f"{w.descriptor_encoding} + {w.geometry_encoding}"
            print(f"  {label} ({name}; {stats['geometry_requested']} sub-maps requested, "
                  f"{time.perf_counter() - t0:.0f} s):")
            for s, v in split.items():
                print(f"    {s}: descriptors {v['descriptor'] / 1000:6.1f} kB/km (= B/m), "
                      f"geometry {v['geometry'] / 1000:7.1f} kB/km ({v['geometry_messages']} sub-maps), "
                      f"total {v['total'] / 1e6:.3f} MB/km")
            tot = [v["total"] for v in split.values()]
            desc = [v["descriptor"] for v in split.values()]
            dim = next(len(k.descriptor) for ks in kfs.values() for k in ks)
            vector = 4 * dim if w is None else len(encode_descriptor(np.ones(dim) / np.sqrt(dim), desc_enc)[2])
            spacing = np.median([b.distance_m - a.distance_m for ks in kfs.values() for a, b in zip(ks, ks[1:])])
            print(f"    per robot: total {min(tot) / 1e6:.3f}-{max(tot) / 1e6:.3f} MB/km "
                  f"(mean {np.mean(tot) / 1e6:.3f}),"
                  f" descriptor messages {min(desc) / 1000:.1f}-{max(desc) / 1000:.1f} B/m, of which the vector "
                  f"{vector} B per keyframe ({vector / spacing:.1f} B/m at {spacing:.2f} m spacing)")
            print(f"    merge: clusters {ev['clusters']}, ATE {ev['ate_aligned_m']}, precision {ev['precision']}, "
                  f"recall {ev['recall_50m']}, wrong merges {ev['wrong_merges']}, closures {ev['closures']}")
            if w is not None:
                print(f"    geometry message encode {stats['geometry_encode_ms']:.2f} ms, decode "
                      f"{stats['geometry_decode_ms']:.2f} ms per keyframe (conversions, zstd included)")
        b, a = results["before"]["merge"], results["after"]["merge"]
        same = b["clusters"] == a["clusters"]
        ratio = {k: round(a["ate_aligned_m"].get(k, float("nan")) / v, 4) if v else None
                 for k, v in b["ate_aligned_m"].items()}
        print(f"  after vs before: same clusters {same}; ATE after/before {ratio}")
        out.update(results)
        out["same_clusters"], out["ate_ratio"] = same, ratio
        all_out[str(work)] = out
        (work / "wire_bytes.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
