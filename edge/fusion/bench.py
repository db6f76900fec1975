"""Benchmark: per-update cost of the tree map with few and with many trees.

The performance issue asks for the cost of one update with 10,000 trees to be at most twice that
with 100. ``python -m edge.fusion.bench`` prints the figures; nothing here asserts a time.
"""

from __future__ import annotations

import json
import time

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


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
