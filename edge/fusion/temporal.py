"""The residual-learning paper's temporal filters over one tree's DBH sequence, and their
comparison against the default fusion.

Munjer et al., "Tree Stem Perimeter Estimation for Forestry Robots via Residual Learning and
LiDAR-RGB Fusion" (shared/seeds/001_*), section 2.4 and 3.2, filter a tree's per-frame perimeter
sequence with a mean, a median, an exponential moving average (alpha = 0.3) and a scalar Kalman
filter with initial uncertainty P = 0.01, process noise Q = 0.001 and measurement noise R = 0.0025.
The paper gives no units for P, Q, R; its perimeters are tens of centimetres to 1.6 m and R =
0.0025 is a 5 cm perimeter sigma, so they are read as m^2 of perimeter: the Kalman filter here runs
on the perimeter in metres (pi * dbh_cm / 100) and converts back, which is the paper's filter
exactly (a Kalman gain is not scale invariant).

Every filter here is linear in the observations except the median, so each returns its estimate
together with the variance of the estimate's random part: sum(w_i^2 sigma_i^2) for the weights the
filter gives the observations; for the median the mean's variance times pi/2 (its asymptotic
relative efficiency for Gaussian noise). The systematic part is not averaged by any filter and is
added by the caller (edge.fusion.track).

EMA: s_1 = z_1, s_t = alpha z_t + (1 - alpha) s_{t-1}. Kalman: x = z_1, P = P0 after the first
observation, then for each further z: P += Q; K = P / (P + R); x += K (z - x); P *= 1 - K.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

EMA_ALPHA = 0.3
KALMAN_P0 = 0.01
KALMAN_Q = 0.001
KALMAN_R = 0.0025

#: (values_cm, random sigmas_cm) -> (estimate_cm, variance of its random part, cm^2)
TemporalFilter = Callable[[np.ndarray, np.ndarray], tuple[float, float]]


def _check(values: np.ndarray, sigmas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values = np.asarray(values, dtype=np.float64)
    sigmas = np.asarray(sigmas, dtype=np.float64)
    if values.ndim != 1 or values.size == 0 or sigmas.shape != values.shape:
        raise ValueError("a temporal filter needs a non-empty 1-D sequence and one sigma per value")
    return values, sigmas


def mean_filter(values: np.ndarray, sigmas: np.ndarray) -> tuple[float, float]:
    """Arithmetic mean of the sequence (cm) and its random variance (cm^2)."""
    values, sigmas = _check(values, sigmas)
    n = values.size
    return float(values.mean()), float(np.sum(sigmas**2) / n**2)


def median_filter(values: np.ndarray, sigmas: np.ndarray) -> tuple[float, float]:
    """Median of the sequence (cm); variance pi/2 times the mean's (Gaussian efficiency)."""
    values, sigmas = _check(values, sigmas)
    _, var_mean = mean_filter(values, sigmas)
    return float(np.median(values)), float(var_mean * math.pi / 2.0)


def ema_weights(n: int, alpha: float = EMA_ALPHA) -> np.ndarray:
    """The weights an EMA seeded with the first value gives n values (they sum to 1)."""
    k = np.arange(n)
    weights = alpha * (1.0 - alpha) ** (n - 1 - k)
    weights[0] = (1.0 - alpha) ** (n - 1)
    return weights


def ema_filter(values: np.ndarray, sigmas: np.ndarray) -> tuple[float, float]:
    """EMA with alpha = 0.3 seeded with the first value (cm, cm^2)."""
    values, sigmas = _check(values, sigmas)
    weights = ema_weights(values.size)
    return float(weights @ values), float(np.sum(weights**2 * sigmas**2))


def kalman_paper_weights(n: int) -> np.ndarray:
    """The weights the paper's scalar Kalman filter (P0, Q, R above) gives n values."""
    weights = np.zeros(n)
    weights[0] = 1.0
    p = KALMAN_P0
    for t in range(1, n):  # one step per observation of one tree: a short scalar recursion
        p += KALMAN_Q
        gain = p / (p + KALMAN_R)
        weights *= 1.0 - gain
        weights[t] = gain
        p *= 1.0 - gain
    return weights


def kalman_paper_filter(values: np.ndarray, sigmas: np.ndarray) -> tuple[float, float]:
    """The paper's Kalman filter on the perimeter in metres, returned as DBH (cm, cm^2)."""
    values, sigmas = _check(values, sigmas)
    perimeter_m = math.pi * values / 100.0
    weights = kalman_paper_weights(values.size)
    estimate_cm = float(weights @ perimeter_m) * 100.0 / math.pi
    return estimate_cm, float(np.sum(weights**2 * sigmas**2))


TEMPORAL_FILTERS: dict[str, TemporalFilter] = {
    "mean": mean_filter,
    "median": median_filter,
    "ema": ema_filter,
    "kalman_paper": kalman_paper_filter,
}


def apply_filter(name: str, values: np.ndarray, sigmas: np.ndarray) -> tuple[float, float]:
    """Run the temporal filter ``name`` (one of TEMPORAL_FILTERS) over a DBH sequence."""
    try:
        fn = TEMPORAL_FILTERS[name]
    except KeyError:
        known = ", ".join(sorted(TEMPORAL_FILTERS))
        raise ValueError(f"unknown temporal filter {name!r} (known: {known})") from None
    return fn(values, sigmas)


@dataclass(frozen=True)
class DbhSeries:
    """One tree's DBH sequence in observation order (cm), the default fusion's estimate (cm) and,
    where known, the true DBH (cm)."""

    tree_id: int
    values_cm: np.ndarray
    sigmas_cm: np.ndarray
    fused_cm: float
    true_cm: float | None = None


def _errors_summary(errors: np.ndarray) -> dict[str, float | int]:
    if errors.size == 0:
        return {"n": 0, "mae_cm": math.nan, "rmse_cm": math.nan, "bias_cm": math.nan}
    return {
        "n": int(errors.size),
        "mae_cm": float(np.mean(np.abs(errors))),
        "rmse_cm": float(np.sqrt(np.mean(errors**2))),
        "bias_cm": float(np.mean(errors)),
    }


def compare_filters(series: Sequence[DbhSeries]) -> dict[str, dict[str, float | int]]:
    """Each estimator's figures over the trees, for report.json.

    For every estimator ("fusion", the default, and each temporal filter): MAE, RMSE and bias (cm)
    of the estimate against the truth over the trees whose truth is known, and the mean absolute
    difference from the default fusion over all trees (``mad_vs_fusion_cm``).
    """
    ordered = sorted(series, key=lambda s: s.tree_id)
    fused = np.array([s.fused_cm for s in ordered], dtype=np.float64)
    known = np.array([s.true_cm is not None for s in ordered], dtype=bool)
    truth = np.array([s.true_cm if s.true_cm is not None else np.nan for s in ordered])
    estimates: Mapping[str, np.ndarray] = {"fusion": fused} | {
        name: np.array([fn(s.values_cm, s.sigmas_cm)[0] for s in ordered], dtype=np.float64)
        for name, fn in TEMPORAL_FILTERS.items()
    }
    out: dict[str, dict[str, float | int]] = {}
    for name, est in estimates.items():
        figures = _errors_summary(est[known] - truth[known])
        figures["mad_vs_fusion_cm"] = float(np.mean(np.abs(est - fused))) if est.size else math.nan
        out[name] = figures
    return out
