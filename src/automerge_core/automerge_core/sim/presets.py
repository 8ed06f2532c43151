"""Named, seeded scenarios: the city and the segment plan of each preset.

A plan is a list of segment specs:
  ("walk", length_m)                          a free walk on the street graph;
  ("overlap", ref, overlap_m, before_m, after_m, "same"|"reverse")
                                              drives `overlap_m` of segment `ref`;
  ("isolated", length_m)                      a walk that overlaps no other segment;
  ("straight", x_m, y_m, heading_deg, length_m, trim_m)
                                              straight on from the intersection nearest
                                              (x_m, y_m), trim_m into its first street.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from automerge_core.errors import ConfigError
from automerge_core.sim.motion import ImuConfig, MotionConfig
from automerge_core.sim.world import CityConfig

__all__ = ["SimPreset", "PRESETS", "get_preset"]


@dataclass
class SimPreset:
    """A scenario.

    name: preset name.
    city: the procedural city.
    plan: segment specs (see the module docstring); a callable(seed) -> plan for
        procedural plans.
    lidar: default LiDAR model name.
    lane_offset_range_m: (min, max) lateral offset to the right of the street's
        centreline, drawn per segment [m].
    motion: vehicle motion.
    imu: IMU model.
    with_imu: write the IMU topic (False: a LiDAR-only recording).
    """

    name: str
    city: CityConfig
    plan: list[tuple] | object
    lidar: str = "vlp16"
    lane_offset_range_m: tuple[float, float] = (0.0, 3.5)
    motion: MotionConfig = field(default_factory=MotionConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    with_imu: bool = True

    def segment_plan(self, seed: int) -> list[tuple]:
        return self.plan(seed) if callable(self.plan) else list(self.plan)  # type: ignore[arg-type]


def _city_plan(seed: int, n: int = 55, mean_len_m: float = 2000.0) -> list[tuple]:
    rng = np.random.default_rng([seed, 7])
    plan: list[tuple] = []
    for i in range(n):
        length = float(rng.uniform(0.75, 1.25) * mean_len_m)
        r = rng.random()
        if i < 3 or r < 0.35:
            plan.append(("walk", length))
        elif r < 0.45:
            plan.append(("isolated", length))
        else:
            ref = int(rng.integers(i))
            while plan[ref][0] == "isolated":
                ref = int(rng.integers(i))
            ov = float(rng.uniform(0.15, 0.5) * length)
            before = float(rng.uniform(0.1, 0.9) * (length - ov))
            plan.append(("overlap", ref, ov, before, length - ov - before,
                         "reverse" if rng.random() < 0.4 else "same"))
    return plan


def lookalike_preset(dropout: float = 0.15, jitter_m: float = 0.0, reheight: float = 0.2,
                     lidar: str = "hdl64") -> SimPreset:
    """A one-template city (every block side a near-copy of one template, ``dropout`` of its
    objects dropped and ``reheight`` of its buildings re-heighted per block; a regular grid of
    110 m blocks whose intersections move by ``jitter_m``): seg_00 and seg_01 drive parallel
    streets three blocks apart in the same direction and share no road, the periodic street
    that merges wrongly when nothing asks whether the alignment one block on fits as well;
    seg_02 drives 220 m of seg_00's street and seg_03 200 m of seg_01's the other way, each
    turning in from and off into cross streets (the true overlaps)."""
    city = CityConfig(grid_nx=7, grid_ny=6, block_m=110.0, block_spread=0.0, jitter_m=jitter_m, curve_rel=0.0,
                      prune_fraction=0.0, terrain_amplitude_m=(0.8, 0.1), terrain_wavelength_m=(600.0, 60.0),
                      aliasing_templates=1, template_dropout=dropout, template_reheight=reheight)
    plan = [("straight", -330.0, -165.0, 0.0, 400.0, 40.0), ("straight", -330.0, 165.0, 0.0, 400.0, 60.0),
            ("overlap", 0, 220.0, 120.0, 100.0, "same"), ("overlap", 1, 220.0, 100.0, 120.0, "reverse")]
    return SimPreset("lookalike", city, plan, lidar=lidar)


PRESETS: dict[str, SimPreset] = {
    "tiny": SimPreset(
        "tiny",
        CityConfig(grid_nx=5, grid_ny=5, block_m=80.0),
        [("walk", 190.0), ("overlap", 0, 90.0, 40.0, 40.0, "same"),
         ("overlap", 0, 90.0, 35.0, 45.0, "reverse"), ("isolated", 160.0)],
    ),
    "demo": SimPreset(
        "demo",
        CityConfig(grid_nx=10, grid_ny=9, block_m=95.0),
        [("walk", 700.0), ("overlap", 0, 300.0, 150.0, 250.0, "same"),
         ("overlap", 0, 260.0, 200.0, 200.0, "reverse"), ("overlap", 1, 200.0, 250.0, 150.0, "same"),
         ("isolated", 450.0)],
    ),
    "city": SimPreset(
        "city",
        CityConfig(grid_nx=26, grid_ny=26, block_m=100.0),
        _city_plan,
    ),
    "aliasing": SimPreset(
        "aliasing",
        CityConfig(grid_nx=9, grid_ny=4, block_m=85.0, block_spread=0.0, jitter_m=0.0, curve_rel=0.0,
                   prune_fraction=0.0, terrain_amplitude_m=(0.8, 0.1), terrain_wavelength_m=(600.0, 60.0),
                   aliasing_templates=2),
        [("walk", 600.0), ("isolated", 500.0), ("overlap", 0, 250.0, 100.0, 150.0, "same"),
         ("overlap", 0, 200.0, 150.0, 100.0, "reverse")],
    ),
    # one block of uniform corridors (every street: one flat facade per side, no clutter),
    # driven at a steady 8 m/s without an IMU: the degenerate case of LiDAR odometry
    "corridor": SimPreset(
        "corridor",
        CityConfig(grid_nx=2, grid_ny=2, block_m=400.0, block_spread=0.0, jitter_m=0.0, curve_rel=0.0,
                   prune_fraction=0.0, degenerate_fraction=1.0),
        [("walk", 900.0)],
        lidar="hdl64",
        motion=MotionConfig(speed_range_mps=(8.0, 8.0)),
        with_imu=False,
    ),
    # the demo's city with a third of its streets degenerate, LiDAR only
    "degenerate": SimPreset(
        "degenerate",
        CityConfig(grid_nx=8, grid_ny=7, block_m=110.0, degenerate_fraction=0.35),
        [("walk", 700.0), ("overlap", 0, 300.0, 150.0, 250.0, "same"),
         ("overlap", 0, 260.0, 200.0, 200.0, "reverse"), ("overlap", 1, 200.0, 250.0, 150.0, "same"),
         ("isolated", 450.0)],
        lidar="hdl64",
        motion=MotionConfig(speed_range_mps=(8.0, 8.0)),
        with_imu=False,
    ),
    "lookalike": lookalike_preset(),
}


def get_preset(name: str) -> SimPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None
