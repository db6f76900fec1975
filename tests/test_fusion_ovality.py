"""The tree's DBH with its stem's ovality fitted from the view directions (edge.fusion.ovality)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from edge.fusion import FusionConfig, TreeMap
from edge.fusion.ovality import MODEL_PRIOR, OvalityPrior, OvalitySums, map_prior
from edge.fusion.synthetic import T0_NS, observation

OUTLINE = (1.2, 0.3, 0.2, 0.1)  # cm per harmonic k = 2..5, a reading's outline sigmas


def _readings(psi: np.ndarray, rng: np.random.Generator, *, dbh_cm: float = 30.0,
              ovality_cm: float = 0.0, phase: float = 0.4, noise_cm: float = 1.0) -> list:
    """Readings of one stem from view azimuths ``psi`` (rad): its width from each direction is
    the tape DBH plus ``ovality_cm`` cos(2 (psi - phase)), plus noise."""
    width = dbh_cm + ovality_cm * np.cos(2.0 * (psi - phase))
    return [observation(T0_NS + k * 100_000_000, 2.0, 3.0, w + rng.normal(0.0, noise_cm),
                        sigma_dbh_random_cm=noise_cm, sigma_dbh_systematic_cm=1.5,
                        view_azimuth_rad=float(a), sigma_dbh_outline_cm=OUTLINE)
            for k, (a, w) in enumerate(zip(psi, width, strict=True))]


def _sums(readings: list, noise_cm: float = 1.0) -> OvalitySums:
    sums = OvalitySums()
    for obs in readings:
        sums.add(obs, noise_cm**2)
    return sums


def test_from_one_direction_it_is_the_weighted_mean_with_the_floors_ovality():
    """Seen from one direction, the data cannot tell the DBH from the ovality: the estimate is
    the readings' mean, its variance the mean's plus the ovality's s^2 (what the floor books)."""
    readings = _readings(np.full(40, 0.7), np.random.default_rng(1))
    dbh, var = _sums(readings).dbh()
    assert dbh == pytest.approx(np.mean([o.dbh_cm for o in readings]), abs=1e-9)
    assert var == pytest.approx(1.0 / 40 + OUTLINE[0] ** 2, rel=1e-9)


def test_a_pass_takes_the_ovality_off():
    """An oval stem (widths 30 -+ 3 cm) passed from 10 to 170 deg, mostly seen from across its
    long axis: the readings' mean runs 2 cm high, the fit lands within its own sigma of the
    tape DBH, and its variance is below the one-direction bound."""
    rng = np.random.default_rng(2)
    psi = np.radians(np.concatenate([np.linspace(10, 170, 30), np.full(30, 90.0)]))
    readings = _readings(psi, rng, ovality_cm=-3.0, phase=0.0)
    mean = float(np.mean([o.dbh_cm for o in readings]))
    dbh, var = _sums(readings).dbh()
    assert mean - 30.0 > 1.5
    assert abs(dbh - 30.0) < 2.0 * np.sqrt(var)
    assert abs(dbh - 30.0) < 0.5 * abs(mean - 30.0)
    assert var < 1.0 / 60 + OUTLINE[0] ** 2


def test_readings_scattered_beyond_their_sigma_widen_the_fit():
    """Readings that scatter three times their stated sigma: the fit's variance grows by the
    scatter (the residuals' chi-square per degree of freedom), not just by the stated noise."""
    psi = np.radians(np.linspace(10, 170, 60))
    honest = _sums(_readings(psi, np.random.default_rng(3)))
    noisy = _sums(_readings(psi, np.random.default_rng(3), noise_cm=3.0), noise_cm=1.0)
    assert noisy.dbh()[1] > 3.0 * honest.dbh()[1]


def test_merge_and_store_form_are_exact():
    psi = np.radians(np.linspace(20, 160, 24))
    readings = _readings(psi, np.random.default_rng(4), ovality_cm=2.0)
    whole, a, b = _sums(readings), _sums(readings[:10]), _sums(readings[10:])
    a.merge(b)
    assert a.dbh() == pytest.approx(whole.dbh(), rel=1e-12)
    assert OvalitySums.from_array(whole.to_array()).dbh() == whole.dbh()
    with pytest.raises(ValueError):
        OvalitySums.from_array(np.zeros(5))


def test_the_tree_map_reports_the_direction_mean():
    """Through the tree map: an oval stem's DBH is reported within its sigma with the fit, and
    off by more than its sigma's half without ([fusion] ovality_fit = false: the Kalman mean);
    both keep the ovality in the sigma."""
    rng = np.random.default_rng(5)
    psi = np.radians(np.concatenate([np.linspace(10, 170, 30), np.full(30, 90.0)]))
    readings = _readings(psi, rng, ovality_cm=-3.0, phase=0.0)
    fitted, kalman = TreeMap(FusionConfig()), TreeMap(FusionConfig(ovality_fit=False))
    for obs in readings:
        fitted.update([obs])
        kalman.update([obs])
    (f,), (k,) = fitted.trees(), kalman.trees()
    assert abs(f.dbh_cm - 30.0) < f.sigma_dbh_cm
    assert abs(k.dbh_cm - 30.0) > 0.5 * k.sigma_dbh_cm
    assert abs(f.dbh_cm - 30.0) < 0.5 * abs(k.dbh_cm - 30.0)
    assert f.sigma_dbh_cm > 1.0 and k.sigma_dbh_cm > OUTLINE[0]


def _pass_map(rng: np.random.Generator, shared_cm: float, ovality_cm: float,
              n_trees: int = 60, half_deg: float = 80.0) -> tuple[list[OvalitySums], np.ndarray]:
    """Stems of DBH 30 cm passed along a straight road, each seen within ``half_deg`` of its
    own abeam direction (more readings abeam; 80: from 10-170 deg): their readings wider by
    ``shared_cm`` cos 2 (view - abeam) (the pass's geometry, common to all) and by their own
    ovality of random phase.
    Returns each tree's sums and the tape DBH's error of their mean readings."""
    sums, mean_err = [], []
    for _ in range(n_trees):
        abeam = rng.uniform(0, 2 * np.pi)
        offsets = np.radians(np.concatenate([np.linspace(-half_deg, half_deg, 30),
                                             rng.normal(0, half_deg / 4, 30)]))
        psi = abeam + offsets
        readings = _readings(psi, rng, ovality_cm=ovality_cm, phase=rng.uniform(0, np.pi))
        readings = [replace(o, dbh_cm=o.dbh_cm + shared_cm * np.cos(2 * d))
                    for o, d in zip(readings, offsets, strict=True)]
        sums.append(_sums(readings))
        mean_err.append(np.mean([o.dbh_cm for o in readings]) - 30.0)
    return sums, np.array(mean_err)


def test_what_every_pass_shares_is_not_taken_for_ovality():
    """Round stems whose readings abeam read 1 cm wider than ahead or behind (the pass's
    geometry): the fit alone would take it for ovality and lower every DBH; the map's view bias
    takes it as the trees' common prior mean and leaves the DBH where the readings put it.
    Stems with their own ovality and no shared trend show no view bias."""
    rng = np.random.default_rng(6)
    sums, mean_err = _pass_map(rng, shared_cm=1.0, ovality_cm=0.0)
    bias = map_prior(sums).along_view
    assert bias > 0.3
    alone = np.array([s.dbh()[0] - 30.0 for s in sums])
    shared = np.array([s.dbh(OvalityPrior(bias))[0] - 30.0 for s in sums])
    assert np.mean(alone - mean_err) < -0.3
    assert abs(np.mean(shared - mean_err)) < 0.1
    oval, _ = _pass_map(rng, shared_cm=0.0, ovality_cm=2.5)
    assert abs(map_prior(oval).along_view) < 0.5  # its standard error here: about 0.2
    assert map_prior(oval[:4]) == OvalityPrior()  # too few trees tell


def _coverage_and_z_rms(sums: list[OvalitySums], prior: OvalityPrior) -> tuple[float, float]:
    """The share of 95 % intervals that cover the tape DBH (30 cm), and the rms of z."""
    fits = np.array([s.dbh(prior) for s in sums])
    z = (fits[:, 0] - 30.0) / np.sqrt(fits[:, 1])
    return float(np.mean(np.abs(z) < 1.96)), float(np.sqrt(np.mean(z**2)))


def test_stems_more_oval_than_modelled_widen_the_fit_to_their_error():
    """Stems of 4 cm ovality (random phase) seen from +-30 deg about abeam only, where the
    prior decides most of the fit: with the outline model's 1.2 cm the intervals cover 3 in 4;
    the map's marginal likelihood finds the spread (4 / 1.2 / sqrt 2 = 2.4 per component) and
    the fit's variance becomes its error's. Stems as oval as modelled leave the scale at 1."""
    sums, _ = _pass_map(np.random.default_rng(7), 0.0, 4.0, n_trees=80, half_deg=30.0)
    prior = map_prior(sums)
    assert 2.0 < prior.scale < 2.8
    coverage, _ = _coverage_and_z_rms(sums, MODEL_PRIOR)
    assert coverage < 0.85
    coverage, z_rms = _coverage_and_z_rms(sums, prior)
    assert coverage > 0.93 and 0.8 < z_rms < 1.2
    assert map_prior(sums, fit_scale=False).scale == 1.0
    modelled, _ = _pass_map(np.random.default_rng(7), 0.0, 1.2, n_trees=80, half_deg=30.0)
    assert map_prior(modelled).scale == 1.0
    untold = [replace(o, sigma_dbh_outline_cm=()) for o in _readings(np.linspace(0, 3, 12),
                                                                     np.random.default_rng(9))]
    assert map_prior([_sums(untold)] * 6).scale == 1.0  # readings without an outline sigma


def test_the_view_bias_standard_error_is_its_spread_over_maps():
    """Over 30 maps of oval stems with no shared trend the view bias read is noise: its
    stated standard error matches its spread (z rms within 0.75-1.3)."""
    rng = np.random.default_rng(8)
    z = []
    for _ in range(30):
        prior = map_prior(_pass_map(rng, 0.0, 2.5, n_trees=30, half_deg=30.0)[0])
        z.append(prior.along_view / np.sqrt(prior.along_view_var))
    assert 0.75 < np.sqrt(np.mean(np.square(z))) < 1.3
