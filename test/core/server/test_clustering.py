"""Overlap weights and spectral clustering of the segment graph."""

from __future__ import annotations

import random

import numpy as np
import pytest

from automerge_core.server.clustering import ClusteringConfig, connected_components, overlap_weight, spectral_clusters


def test_overlap_weight_formula():
    cfg = ClusteringConfig(c_w_m=100.0, epsilon=1e-4)
    assert overlap_weight(200.0, 0.1, cfg) == pytest.approx(200.0 / (100.0 * (0.1 + 1e-4)))
    assert overlap_weight(0.0, 0.1, cfg) == 0.0
    assert np.isfinite(overlap_weight(50.0, 0.0, cfg))
    # longer and more similar overlaps weigh more
    assert overlap_weight(300.0, 0.1, cfg) > overlap_weight(100.0, 0.1, cfg) > overlap_weight(100.0, 0.3, cfg)


def test_components_and_singletons():
    nodes = ["d", "a", "c", "b", "e"]
    w = {("a", "b"): 5.0, ("c", "d"): 2.0}
    assert connected_components(nodes, w) == [["a", "b"], ["c", "d"], ["e"]]
    assert spectral_clusters(nodes, w, ClusteringConfig()) == [["a", "b"], ["c", "d"], ["e"]]


def test_weak_bridge_between_strong_groups_is_cut():
    g1 = ["a1", "a2", "a3", "a4"]
    g2 = ["b1", "b2", "b3", "b4"]
    w = {}
    for g in (g1, g2):
        for i in range(len(g)):
            for j in range(i + 1, len(g)):
                w[(g[i], g[j])] = 20.0
    w[("a4", "b1")] = 0.05
    assert spectral_clusters(g1 + g2, w, ClusteringConfig()) == [g1, g2]
    w[("a4", "b1")] = 20.0  # the same link, now strong: one cluster
    assert spectral_clusters(g1 + g2, w, ClusteringConfig()) == [sorted(g1 + g2)]


def test_weak_link_between_two_lone_segments_is_not_a_merge():
    cfg = ClusteringConfig(self_weight=1.0, theta=0.1)
    assert spectral_clusters(["x", "y"], {("x", "y"): 0.02}, cfg) == [["x"], ["y"]]
    assert spectral_clusters(["x", "y"], {("x", "y"): 2.0}, cfg) == [["x", "y"]]


def test_a_chain_of_strong_links_stays_one_cluster():
    nodes = [f"s{i:02d}" for i in range(8)]
    w = {(nodes[i], nodes[i + 1]): 10.0 for i in range(7)}
    assert spectral_clusters(nodes, w, ClusteringConfig()) == [nodes]


def test_labels_do_not_depend_on_input_order():
    rng = np.random.default_rng(0)
    nodes = [f"n{i}" for i in range(12)]
    w = {}
    for g in (nodes[:5], nodes[5:9], nodes[9:]):
        for i in range(len(g) - 1):
            w[(g[i], g[i + 1])] = float(rng.uniform(5, 20))
    w[("n4", "n5")] = 0.03
    ref = spectral_clusters(nodes, w, ClusteringConfig())
    assert ref == [nodes[:5], ["n10", "n11", "n9"], nodes[5:9]]  # ordered by smallest id (strings)
    for seed in range(5):
        items = list(w.items())
        random.Random(seed).shuffle(items)
        shuffled_nodes = nodes[:]
        random.Random(seed + 1).shuffle(shuffled_nodes)
        assert spectral_clusters(shuffled_nodes, dict(items), ClusteringConfig()) == ref
