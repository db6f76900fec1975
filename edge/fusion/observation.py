"""A stem observation as the fusion sees it: whether it can be fused, its (east m, north m,
dbh cm) vector, its noise in the filter and its systematic covariance, and the (2, 2) matrix
helpers the systematic floor uses."""

from __future__ import annotations

import math

import numpy as np

from edge.measure.types import StemObservation


def invalid_reason(obs: StemObservation) -> str | None:
    """Why an observation cannot be fused (None when it can): non-finite or non-positive values,
    a random covariance that is not positive definite, a systematic one that is not PSD."""
    values = (obs.east_m, obs.north_m, obs.dbh_cm, obs.sigma_dbh_random_cm)
    if not all(math.isfinite(v) for v in values) or not math.isfinite(obs.sigma_dbh_systematic_cm):
        return "non_finite"
    if obs.dbh_cm <= 0 or obs.sigma_dbh_random_cm <= 0 or obs.sigma_dbh_systematic_cm < 0:
        return "non_positive_dbh_or_sigma"
    r = np.asarray(obs.cov_en_random, dtype=np.float64)
    s = np.asarray(obs.cov_en_systematic, dtype=np.float64)
    if (
        r.shape != (2, 2)
        or s.shape != (2, 2)
        or not (np.isfinite(r).all() and np.isfinite(s).all())
    ):
        return "bad_covariance"
    for cov, strict in ((r, True), (s, False)):
        a, b, c, d = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 0]), float(cov[1, 1])
        if abs(b - c) > 1e-9 * max(abs(a), abs(d), 1e-30):
            return "bad_covariance"
        det = a * d - b * c
        if strict and not (a > 0 and det > 0):  # positive definite
            return "bad_covariance"
        if not strict and not (a >= 0 and d >= 0 and det >= -1e-12 * max(a * d, 1e-30)):
            return "bad_covariance"  # positive semi-definite
    return None


def observation_vector(obs: StemObservation) -> np.ndarray:
    """(east m, north m, dbh cm) of one observation."""
    return np.array([obs.east_m, obs.north_m, obs.dbh_cm], dtype=np.float64)


def filter_noise(obs: StemObservation) -> np.ndarray:
    """(3, 3) measurement noise of an observation in the track's filter (m^2 / cm^2): its random
    part, and in the DBH the beam footprint's widening too (budget "footprint"). That one is
    booked systematic (the floor), but it grows with the range, so it still marks a far
    reading as worth less than a near one; counted in both, it is over-stated by 1 / n of
    itself. (On eight simulated drives, weighted by the random part alone the fused DBH MAE
    rose from 1.16 to 1.18 cm, by 0.14 cm on one.) Likewise the clutter stage of a stem split
    out of foliage (budget "clutter"; in the position as its per-axis sigma, isotropic), so
    that a tree also seen clear of the foliage leans on those readings."""
    cov = np.zeros((3, 3))
    clutter_m = obs.position_budget.get("clutter", 0.0)
    cov[:2, :2] = np.asarray(obs.cov_en_random, dtype=np.float64) + clutter_m**2 * np.eye(2)
    cov[2, 2] = (obs.sigma_dbh_random_cm**2 + obs.budget.get("footprint", 0.0) ** 2
                 + obs.budget.get("clutter", 0.0) ** 2)
    return cov


def systematic_covariance(obs: StemObservation) -> np.ndarray:
    """(3, 3) covariance of an observation's systematic part (m^2 / cm^2)."""
    cov = np.zeros((3, 3))
    cov[:2, :2] = np.asarray(obs.cov_en_systematic, dtype=np.float64)
    cov[2, 2] = obs.sigma_dbh_systematic_cm**2
    return cov


def sqrtm_psd(cov: np.ndarray) -> np.ndarray:
    """The symmetric square root of a (2, 2) positive semi-definite matrix (closed form:
    (A + sqrt(det A) I) / sqrt(trace A + 2 sqrt(det A)); zero for the zero matrix)."""
    a = 0.5 * (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T)
    root_det = math.sqrt(max(float(np.linalg.det(a)), 0.0))
    scale = float(np.trace(a)) + 2.0 * root_det
    if scale <= 0.0:
        return np.zeros((2, 2))
    return (a + root_det * np.eye(2)) / math.sqrt(scale)


def psd_clip(cov: np.ndarray) -> np.ndarray:
    """A symmetric matrix with its negative eigenvalues set to zero."""
    a = 0.5 * (cov + cov.T)
    vals, vecs = np.linalg.eigh(a)
    return (vecs * np.clip(vals, 0.0, None)) @ vecs.T
