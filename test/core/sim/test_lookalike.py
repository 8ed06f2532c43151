"""The one-template (look-alike) city: every block a near-copy of one template."""

from __future__ import annotations

import numpy as np
import pytest

from automerge_core.cli.sim import preset_with_city
from automerge_core.errors import ConfigError
from automerge_core.sim.generate import build_scenario
from automerge_core.sim.presets import lookalike_preset
from automerge_core.sim.world import generate_world


def test_the_parallel_streets_share_no_road_and_the_true_overlaps_are_in_the_ground_truth():
    scen = build_scenario("lookalike", 0)
    found = {(o["a"], o["b"], o["direction"]) for o in scen.overlaps}
    assert found == {("seg_00", "seg_02", "same"), ("seg_01", "seg_03", "reverse")}
    assert all(o["length_m"] >= 150.0 for o in scen.overlaps)
    a, b = scen.paths["seg_00"], scen.paths["seg_01"]
    assert abs(np.median(b[:, 1]) - np.median(a[:, 1])) == pytest.approx(330.0, abs=5.0)  # three blocks
    assert np.ptp(a[:, 1]) < 5.0 and np.ptp(b[:, 1]) < 5.0  # straight, parallel, same direction
    assert np.sign(a[-1, 0] - a[0, 0]) == np.sign(b[-1, 0] - b[0, 0]) == 1.0


def test_dropout_removes_that_fraction_of_the_template_and_reheight_changes_buildings():
    def objects(dropout: float, reheight: float):
        return generate_world(lookalike_preset(dropout=dropout, reheight=reheight).city, 0).objects

    full, half = objects(0.0, 0.0), objects(0.5, 0.0)
    assert 0.4 < len(half) / len(full) < 0.6
    heights = sorted(o.size[2] for o in full if o.material == "building")
    reheighted = sorted(o.size[2] for o in objects(0.0, 1.0) if o.material == "building")
    assert len(heights) == len(reheighted) and not np.allclose(heights, reheighted, rtol=0.1)


def test_city_overrides_of_automerge_sim():
    preset = preset_with_city("lookalike", ["template_dropout=0.25", "jitter_m=2", "terrain_amplitude_m=0.5,0.1"])
    assert preset.city.template_dropout == 0.25 and preset.city.jitter_m == 2.0
    assert preset.city.terrain_amplitude_m == (0.5, 0.1)
    assert preset.city.aliasing_templates == 1  # the rest stays the preset's
    with pytest.raises(ConfigError, match="no_such_field"):
        preset_with_city("lookalike", ["no_such_field=1"])
    with pytest.raises(ConfigError, match="template_dropout"):
        preset_with_city("lookalike", ["template_dropout=1.5"])
