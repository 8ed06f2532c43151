"""Pictures of a simulated dataset: the world from above and one scan."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from automerge_core.sim.lidar import Sweep

__all__ = ["plot_world", "plot_scan", "plot_dataset"]


def _box_outline(o) -> np.ndarray:
    c, s = np.cos(o.yaw), np.sin(o.yaw)
    lx, ly = o.size[0] / 2, o.size[1] / 2
    pts = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]])
    return pts @ np.array([[c, s], [-s, c]]) + o.center[:2]


def plot_world(scenario, path: str | Path, overlaps: list[dict] | None = None) -> Path:
    """Top view: streets, buildings, trees; each segment coloured, overlaps marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from scipy.spatial import cKDTree

    from automerge_core.sim.routes import OVERLAP_LATERAL_M

    world = scenario.world
    fig, ax = plt.subplots(figsize=(11, 11))
    rh = world.config.road_half_width_m
    span_m = max(world.extent[2] - world.extent[0], world.extent[3] - world.extent[1]) - 200
    road_lw = max(0.5, 2 * rh * 11 * 72 / max(span_m, 1.0) * 0.8)
    for pl in world.graph.polylines:
        ax.plot(pl[:, 0], pl[:, 1], color="0.88", lw=road_lw, solid_capstyle="round", zorder=0)
    polys: dict[str, list[np.ndarray]] = {m: [] for m in ("building", "wall", "car")}
    for o in world.objects:
        if o.kind == "box" and o.material in polys:
            polys[o.material].append(_box_outline(o))
    colors = {"building": "0.55", "wall": "tab:brown", "car": "tab:blue"}
    for m, p in polys.items():
        if p:
            ax.add_collection(PolyCollection(p, facecolors=colors[m], edgecolors="none", alpha=0.8, zorder=1))
    trees = np.array([o.center[:2] for o in world.objects if o.kind == "crown"])
    if len(trees):
        ax.scatter(trees[:, 0], trees[:, 1], s=6, color="tab:green", alpha=0.6, zorder=1, lw=0)
    cmap = plt.get_cmap("tab10" if len(scenario.names) <= 10 else "tab20")
    driven = {}
    for i, (name, tr) in enumerate(zip(scenario.names, scenario.trajectories)):
        xy = tr.poses(np.linspace(0, tr.duration_s, max(int(tr.length_m), 4)))[:, :2, 3]
        driven[name] = xy
        col = cmap(i % cmap.N)
        label = f"{name} ({tr.length_m:.0f} m)" if len(scenario.names) <= 12 else None
        ax.plot(xy[:, 0], xy[:, 1], color=col, lw=1.6, zorder=3, alpha=0.85, label=label)
        ax.annotate("", xy=xy[min(15, len(xy) - 1)], xytext=xy[0],
                    arrowprops=dict(arrowstyle="-|>", color=col, lw=2), zorder=4)
        ax.plot(*xy[0], "o", color=col, ms=7, mec="k", zorder=4)
        if len(scenario.names) <= 12:
            ax.text(xy[0, 0], xy[0, 1] + 6, name, color=col, fontsize=9, weight="bold", zorder=5)
    ovs = overlaps if overlaps is not None else scenario.overlaps
    for ov in sorted(ovs, key=lambda o: o["direction"] == "same"):  # reverse first, same on top
        a, b = driven[ov["a"]], driven[ov["b"]]
        d, _ = cKDTree(b).query(a, distance_upper_bound=OVERLAP_LATERAL_M)
        near = a[np.isfinite(d)]
        same = ov["direction"] == "same"
        ax.scatter(near[:, 0], near[:, 1], s=90 if same else 40, color="gold" if same else "magenta",
                   alpha=0.15, lw=0, zorder=2)
    ax.scatter([], [], s=60, color="gold", label="overlap, same direction")
    ax.scatter([], [], s=60, color="magenta", label="overlap, reverse")
    ax.set_aspect("equal")
    xmin, ymin, xmax, ymax = world.extent
    ax.set_xlim(xmin + 100, xmax - 100)
    ax.set_ylim(ymin + 100, ymax - 100)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    total = sum(t.length_m for t in scenario.trajectories) / 1000
    ax.set_title(f"preset {scenario.preset.name}, seed {scenario.seed}: {len(scenario.names)} segments, "
                 f"{total:.2f} km, {len(scenario.overlaps)} overlaps")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_scan(sweep: Sweep, path: str | Path, title: str = "") -> Path:
    """One sweep: top view coloured by height and a side view coloured by ring."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = sweep.points
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(15, 7), gridspec_kw={"width_ratios": [1, 1.2]})
    sc = a1.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=1.5, cmap="viridis", vmin=-3, vmax=8, lw=0)
    a1.set_aspect("equal")
    a1.set_xlim(-60, 60)
    a1.set_ylim(-60, 60)
    a1.set_xlabel("x [m] (sensor frame)")
    a1.set_ylabel("y [m]")
    a1.set_title("top view, colour = z [m]")
    fig.colorbar(sc, ax=a1, shrink=0.7)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    rng = np.linalg.norm(p, axis=1)
    el = np.degrees(np.arcsin(p[:, 2] / np.maximum(rng, 1e-6)))
    sc2 = a2.scatter(az, el, c=np.minimum(rng, 60), s=0.5, cmap="turbo", lw=0)
    a2.set_xlabel("azimuth [deg]")
    a2.set_ylabel("elevation [deg]")
    a2.set_title("range image, colour = range [m]")
    fig.colorbar(sc2, ax=a2, shrink=0.7)
    fig.suptitle(title or f"{len(p)} points")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_dataset(out_dir: str | Path, preset, seed: int, lidar: str | None = None) -> list[Path]:
    """DIR/plots/world.png and DIR/plots/scan.png for a preset and seed (recomputed, no bags read)."""
    from automerge_core.sim.generate import build_scenario, cast_sweep
    from automerge_core.sim.lidar import RayCaster, get_lidar_model

    scen = build_scenario(preset, seed)
    model = get_lidar_model(lidar or scen.preset.lidar)
    out = Path(out_dir) / "plots"
    world_png = plot_world(scen, out / "world.png")
    k = len(scen.scan_times(0, model)) // 2  # the middle sweep of the first segment, as written
    sw, _ = cast_sweep(scen, 0, k, RayCaster(scen.world, model))
    scan_png = plot_scan(sw, out / "scan.png", f"{scen.names[0]}, {model.name}: sweep {k}, {len(sw.points)} points")
    return [world_png, scan_png]
