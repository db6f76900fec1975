"""Small-array helpers that give numpy's values without its per-call overhead (the circle fits
and the extreme-points rings call them thousands of times per replay)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["group_medians", "median", "norm"]


def median(x: np.ndarray) -> float:
    """np.median of a non-empty 1-D float array (the same value: the middle one or the mean of
    the two middle ones; NaN if any is NaN), by a full sort (fast for the small arrays here)."""
    x = np.sort(x)
    if math.isnan(x[-1]):  # NaN sorts last
        return math.nan
    m = len(x) // 2
    return float(0.5 * (x[m] + x[~m]))


def norm(v: np.ndarray) -> float:
    """np.linalg.norm of a 1-D vector (the same dot product)."""
    return math.sqrt(v.dot(v))


def group_medians(labels: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the distinct labels, sorted; the median of the values of each), as ``median`` gives it
    per label (NaN where a value of the label is NaN), vectorised: one sort for all labels."""
    order = np.lexsort((values, labels))
    lab, val = labels[order], values[order]
    starts = np.flatnonzero(np.concatenate([[True], lab[1:] != lab[:-1]]))
    counts = np.diff(np.concatenate([starts, [len(lab)]]))
    med = 0.5 * (val[starts + (counts - 1) // 2] + val[starts + counts // 2])
    return lab[starts], np.where(np.isnan(val[starts + counts - 1]), np.nan, med)  # NaN last
