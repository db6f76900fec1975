"""Benchmark: per-update cost of the tree map with few and with many trees.

The performance issue asks for the cost of one update with 10,000 trees to be at most twice that
with 100. ``python -m edge.fusion.bench`` prints the figures, and the map's memory per tree;
nothing here asserts a time or a size.
"""

from __future__ import annotations

import json
import time
import tracemalloc

import numpy as np

from edge.fusion.config import FusionConfig
from edge.fusion.synthetic import forest, scans
from edge.fusion.treemap import TreeMap


def update_cost(n_trees: int, *, batch_size: int = 20, batches: int = 200, seed: int = 1) -> float:
    """Mean seconds per ``TreeMap.update`` of ``batch_size`` observations of existing trees in a
    map already holding ``n_trees`` confirmed trees."""
    rng = np.random.default_rng(seed)
    trees = forest(n_trees, rng)
    treemap = TreeMap(FusionConfig())
    warm = scans(trees, 3, rng)
    for batch in warm:  # three scans of every tree: all confirmed
        treemap.update(batch)
    more = scans(trees, 1 + (batches * batch_size) // n_trees, rng)
    flat = [obs for batch in more for obs in batch]
    chunks = [flat[i * batch_size : (i + 1) * batch_size] for i in range(batches)]
    # observations of one scan are of neighbouring trees: keep each chunk local
    start = time.perf_counter()
    for chunk in chunks:
        treemap.update(chunk)
    return (time.perf_counter() - start) / batches


def run(sizes: tuple[int, ...] = (100, 10_000), repeats: int = 3) -> dict[str, float]:
    """Per-update seconds for each map size (the best of ``repeats`` runs, runs interleaved so a
    busy machine hurts both sizes alike) and the ratio largest / smallest."""
    best = {n: float("inf") for n in sizes}
    for r in range(repeats):
        for n in sizes:
            best[n] = min(best[n], update_cost(n, seed=1 + r))
    figures = {f"update_s_{n}_trees": best[n] for n in sizes}
    first, last = sizes[0], sizes[-1]
    figures["ratio"] = figures[f"update_s_{last}_trees"] / figures[f"update_s_{first}_trees"]
    return figures


def map_bytes(n_trees: int, n_obs: int, *, seed: int = 1) -> int:
    """Bytes the Python heap holds for a tree map of ``n_trees`` confirmed trees with ``n_obs``
    observations each, fed as a drive feeds it (a GNSS-bias covariance and an antenna position
    with every batch, so the drift and heading sums are kept): traced by tracemalloc from an
    empty map, the observations themselves freed."""
    rng = np.random.default_rng(seed)
    batches = scans(forest(n_trees, rng), n_obs, rng)
    bias_cov = np.eye(2) * 0.02**2
    antenna = np.zeros(2)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        treemap = TreeMap(FusionConfig())
        for batch in batches:
            treemap.update(batch, bias_cov, antenna)
        del batches
        return tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


def memory_per_tree(n_trees: int = 100, observations: tuple[int, int] = (5, 60)
                    ) -> dict[str, float]:
    """The tree map's memory as bytes per tree plus bytes per observation, from two maps of
    ``n_trees`` trees that differ only in the observations per tree (a straight line through
    the two: what a tree costs once, and what each further observation of it adds, up to the
    history's bound: edge.fusion.history)."""
    few, many = observations
    b_few = map_bytes(n_trees, few) / n_trees
    b_many = map_bytes(n_trees, many) / n_trees
    per_obs = (b_many - b_few) / (many - few)
    return {"bytes_per_tree": b_few - few * per_obs, "bytes_per_observation": per_obs}


if __name__ == "__main__":
    print(json.dumps(run() | memory_per_tree(), indent=2))
