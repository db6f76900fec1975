"""Reconciliation of candidate estimates of one quantity (e.g. DBH from circle, extreme points and
slices).

Two rules:
- "paper" (Wolk et al. 2026, eq. in 3.5.2): merge two estimates by inverse-variance weighting when
  |e_i - e_j| < sigma_i + sigma_j; otherwise keep the more precise one.
- "chi2" (default): a chi-square consistency gate over all candidates with their full covariance
  (shape errors of different candidates are correlated); while the set is inconsistent at
  false-rejection probability alpha, drop the candidate whose removal leaves the smallest
  chi-square (ties: the larger sigma); the rest are combined with inverse-variance weights (of
  their own variances, or of those the caller gives for the weights) and the variance of that
  combination is computed with the full covariance (w^T C w), so correlated errors are not
  averaged down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # chi-square quantile; scipy.stats is a heavy import

from edge.measure.errors import MeasureError

__all__ = ["Reconciled", "reconcile", "reconcile_chi2", "reconcile_paper"]


@dataclass(frozen=True)
class Reconciled:
    """The reconciled value and 1-sigma, weights per used candidate, and what was rejected."""

    value: float
    sigma: float
    weights: dict[str, float]
    used: tuple[str, ...]
    rejected: tuple[str, ...]
    chi2: float
    dof: int


def _inverse_variance(
    values: np.ndarray, cov: np.ndarray, weight_var: np.ndarray | None = None
) -> tuple[float, float, np.ndarray]:
    """(value, sigma, weights): weights 1 / weight_var (default diag(cov)), normalised; sigma of
    that combination under the full cov."""
    w = 1 / (np.diag(cov) if weight_var is None else np.asarray(weight_var, float))
    w = w / w.sum()
    return float(w @ values), float(np.sqrt(max(w @ cov @ w, 0.0))), w


def _chi2(values: np.ndarray, cov: np.ndarray) -> float:
    """The candidates' chi-square of "all equal": the generalised least-squares statistic, from
    their k - 1 differences to the last one, d = L v with L = [I, -1], and its covariance
    L C L': d' (L C L')^-1 d. Any full set of differences gives the same value; a solve needs no
    cut-off, where the pseudo-inverse of the residuals' singular covariance did (its null
    eigenvalue, zero up to rounding, fell on either side of the cut for strongly correlated
    candidates, and the chi-square jumped with the last bits of the covariance)."""
    if len(values) < 2:
        return 0.0
    d = values[:-1] - values[-1]
    s = cov[:-1, :-1] - cov[:-1, -1:] - cov[-1:, :-1] + cov[-1, -1]
    try:
        return float(d @ np.linalg.solve(s, d))
    except np.linalg.LinAlgError:  # candidates with identical errors: their differences are exact
        return float(d @ np.linalg.pinv(s) @ d)


def _prepare(names, values, cov):
    values = np.asarray(values, float)
    cov = np.atleast_2d(np.asarray(cov, float))
    if cov.shape == (1, len(values)) and len(values) > 1:
        cov = np.diag(cov[0] ** 2)  # sigmas given
    if len(names) != len(values) or cov.shape != (len(values), len(values)) or len(values) == 0:
        raise MeasureError("reconcile needs as many names, values and covariance rows")
    if not np.all(np.isfinite(values)) or not np.all(np.diag(cov) > 0):
        raise MeasureError("reconcile needs finite values and positive variances")
    return list(names), values, cov


def reconcile_chi2(
    names: list[str], values: np.ndarray, cov: np.ndarray, alpha: float = 0.01,
    weight_var: np.ndarray | None = None,
) -> Reconciled:
    """The chi-square gate (default rule). cov: (k, k) covariance of the candidates (or a 1-D
    array of k sigmas for independent ones). weight_var: (k,) variances the inverse-variance
    weights use instead of diag(cov) (measure_stem: each candidate's variance as a tree's fusion
    of many readings sees it); the gate and the sigma always use cov."""
    names, values, cov = _prepare(names, values, cov)
    if weight_var is not None and (np.shape(weight_var) != (len(values),)
                                   or not np.all(np.asarray(weight_var) > 0)):
        raise MeasureError("reconcile needs one positive weight variance per candidate")
    keep = list(range(len(values)))
    rejected: list[str] = []
    stat = _chi2(values[keep], cov[np.ix_(keep, keep)])  # of those in keep, kept up to date
    while len(keep) > 1:
        if stat <= chdtri(len(keep) - 1, alpha):
            break
        best = None
        for j in keep:
            rest = [i for i in keep if i != j]
            score = (_chi2(values[rest], cov[np.ix_(rest, rest)]), -cov[j, j])
            if best is None or score < best[0]:
                best = (score, j)
        keep.remove(best[1])
        rejected.append(names[best[1]])
        stat = best[0][0]  # the chi-square of the candidates left
    sub = np.ix_(keep, keep)
    value, sigma, w = _inverse_variance(
        values[keep], cov[sub], None if weight_var is None else np.asarray(weight_var)[keep])
    return Reconciled(
        value=value,
        sigma=sigma,
        weights={names[i]: float(wi) for i, wi in zip(keep, w, strict=True)},
        used=tuple(names[i] for i in keep),
        rejected=tuple(rejected),
        chi2=stat,
        dof=len(keep) - 1,
    )


def reconcile_paper(names: list[str], values: np.ndarray, sigmas: np.ndarray) -> Reconciled:
    """The paper's rule, applied from the most precise candidate on: each further candidate is
    merged (inverse-variance) when |e_merged - e_j| < sigma_merged + sigma_j, else rejected.
    Treats the candidates as independent, as the paper does."""
    sig = np.asarray(sigmas, float)
    names, values, cov = _prepare(names, values, np.diag(sig**2))
    order = np.argsort(sig)
    m, s = values[order[0]], sig[order[0]]
    used, rejected = [order[0]], []
    for j in order[1:]:
        if abs(m - values[j]) < s + sig[j]:
            m = (sig[j] ** 2 * m + s**2 * values[j]) / (s**2 + sig[j] ** 2)
            s = float(np.sqrt(s**2 * sig[j] ** 2 / (s**2 + sig[j] ** 2)))
            used.append(j)
        else:
            rejected.append(names[j])
    w = 1 / sig[used] ** 2
    w = w / w.sum()
    return Reconciled(
        value=float(m),
        sigma=float(s),
        weights={names[i]: float(wi) for i, wi in zip(used, w, strict=True)},
        used=tuple(names[i] for i in used),
        rejected=tuple(rejected),
        chi2=_chi2(values[used], cov[np.ix_(used, used)]),
        dof=len(used) - 1,
    )


def reconcile(
    names: list[str], values: np.ndarray, cov: np.ndarray, *, rule: str = "chi2",
    alpha: float = 0.01, weight_var: np.ndarray | None = None,
) -> Reconciled:
    """Dispatch: rule "chi2" (default; weight_var as there) or "paper" (uses only the diagonal
    of cov, and its own weights)."""
    if rule == "chi2":
        return reconcile_chi2(names, values, cov, alpha, weight_var)
    if rule == "paper":
        return reconcile_paper(names, values, np.sqrt(np.diag(np.atleast_2d(cov))))
    raise MeasureError(f"unknown reconcile rule {rule!r}; use 'chi2' or 'paper'")
