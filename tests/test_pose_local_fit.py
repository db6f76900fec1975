"""The local fit of the antenna track (edge.pose.local_fit) and what it does for the LiDAR windows
of an RTK-float drive: sweeps merged with relative offsets from the fit, the jitter booked as
random, and a single fix's decimetre jitter still measured sweep by sweep."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pipeline.run import rig_of
from edge.pose.local_fit import fit_track
from edge.recording import replay
from edge.sim.gnss import GNSS_MODES, gauss_markov
from edge.sim.run import SimConfig, simulate

T0_NS = 1_780_000_000_000_000_000
RATE_HZ = 10.0


def _path(t_s: np.ndarray) -> np.ndarray:
    """(N, 2) east/north (m) of a vehicle accelerating along a gentle curve at ``t_s`` (s)."""
    return np.stack([1.0 * t_s + 0.02 * t_s**2, 0.3 * np.sin(t_s / 6.0)], axis=1)


def _float_track(seed: int, seconds: float = 40.0, rate_hz: float = RATE_HZ):
    """The path seen through RTK-float fixes (the simulator's white noise plus Gauss-Markov
    drift): times (N,) ns, truth and fixes (N, 2) m."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    t_s = np.arange(n) / rate_hz
    truth = _path(t_s)
    mode = GNSS_MODES["rtk-float"]
    err = rng.standard_normal((n, 2)) * np.asarray(mode.white_m[:2]) + gauss_markov(
        rng, n, 1 / rate_hz, mode.tau_s, np.asarray(mode.gm_m[:2]))
    return T0_NS + (t_s * 1e9).astype(np.int64), truth, truth + err


def _relative(err: np.ndarray) -> np.ndarray:
    return err - err.mean(axis=0)


def test_the_fit_places_half_a_second_of_sweeps_better_than_the_fixes():
    rel_fix, rel_fit, predicted, scatter = [], [], [], []
    for seed in range(8):
        t, truth, fixes = _float_track(seed)
        for end in range(30, len(t), 5):
            fit = fit_track(t, fixes, int(t[end]), span_s=2.0)
            assert fit is not None
            mids = t[end - 4:end + 1]  # five sweeps ending at the fix
            true = truth[end - 4:end + 1]
            rel_fix.append(_relative(fixes[end - 4:end + 1] - true))
            rel_fit.append(_relative(fit.at(mids) - true))
            predicted.append(fit.relative_sigma_m(mids))
            scatter.append(fit.sigma_m)
    rms_fix = float(np.sqrt(np.mean(np.square(rel_fix))))
    rms_fit = float(np.sqrt(np.mean(np.square(rel_fit))))
    assert rms_fix > 0.02  # the raw fixes blur a merged stem by centimetres
    assert rms_fit < 0.6 * rms_fix
    # the fixes' scatter about the fit is about the white part of the fix error (3 cm)
    assert 0.025 < float(np.median(scatter)) < 0.045
    # its own prediction is below the gate an RTK-float track has to pass (1 cm)
    assert float(np.median(predicted)) < 0.01


def test_the_epoch_sigma_is_the_fixes_white_noise_whatever_the_motion():
    """The fixes' epoch-to-epoch sigma reads the white part of the error (3 cm under RTK
    float) from second differences, which the vehicle's smooth motion does not reach; a braking
    stop, which a quadratic over 2 s does not follow, raises the fit's scatter, not it."""
    epoch = []
    for seed in range(4):
        t, _, fixes = _float_track(seed)
        for end in range(30, len(t), 10):
            fit = fit_track(t, fixes, int(t[end]), span_s=2.0)
            assert fit is not None
            epoch.append(fit.epoch_sigma_m)
    assert 0.025 < float(np.median(epoch)) < 0.035
    # an RTK-fixed track (6 mm white) braking from 2 m/s to a stop in 0.5 s inside the span
    rng = np.random.default_rng(5)
    t_s = np.arange(20) / RATE_HZ
    east = np.where(t_s < 1.0, 2.0 * t_s, 2.0 + 2.0 * (t_s - 1.0) - 2.0 * (t_s - 1.0) ** 2)
    east = np.where(t_s > 1.5, east[t_s <= 1.5][-1], east)
    fixes = np.stack([east, np.zeros_like(east)], axis=1) + rng.normal(0.0, 0.006, (20, 2))
    t = T0_NS + (t_s * 1e9).astype(np.int64)
    fit = fit_track(t, fixes, int(t[-1]), span_s=2.0)
    assert fit is not None
    assert fit.epoch_sigma_m < 0.012 < fit.sigma_m
    # a 5 Hz receiver on a vehicle speeding up at 1 m/s^2: second differences of 4 cm, all alike
    t_s = np.arange(10) / 5.0
    fixes = np.stack([0.5 * t_s**2, np.zeros_like(t_s)], axis=1) + rng.normal(0.0, 0.006, (10, 2))
    t = T0_NS + (t_s * 1e9).astype(np.int64)
    fit = fit_track(t, fixes, int(t[-1]), span_s=2.0)
    assert fit is not None and fit.epoch_sigma_m < 0.012


def test_the_fit_reads_only_the_fixes_up_to_its_end():
    t, _, fixes = _float_track(1, seconds=10.0)
    end = int(t[60])
    whole = fit_track(t, fixes, end, span_s=2.0)
    upto = fit_track(t[:61], fixes[:61], end, span_s=2.0)
    assert whole is not None and upto is not None
    np.testing.assert_array_equal(whole.coef, upto.coef)
    assert fit_track(t[:5], fixes[:5], int(t[4]), span_s=2.0) is None  # too few fixes


def test_a_1_hz_fit_takes_five_fixes_up_to_the_one_after_the_sweeps():
    """At 1 Hz two seconds hold two fixes: no fit. Taking the five newest fixes and running up
    to the fix after the sweeps (the one a slow receiver's deskew waits for), the fit places
    five sweeps 0.1 s apart relative to each other better than the fixes interpolated between
    (which move them with the next fix's jitter) and than the same fit ending at the sweeps
    (extrapolated up to a period)."""
    rel = {"interpolated": [], "fit": [], "fit_to_sweeps": []}
    predicted = []
    for seed in range(8):
        t, _, fixes = _float_track(seed, rate_hz=1.0)
        for j in range(6, len(t)):
            assert fit_track(t, fixes, int(t[j]), span_s=2.0, min_fixes=5) is None
            fit = fit_track(t, fixes, int(t[j]), span_s=2.0, min_fixes=5, max_span_s=10.0)
            assert fit is not None and fit.t_ref_ns == t[j]
            # five fixes span 4 s: not within a 3 s limit
            assert fit_track(t, fixes, int(t[j]), span_s=2.0, min_fixes=5, max_span_s=3.0) is None
            for phase_ns in (200_000_000, 500_000_000, 800_000_000):  # the sweeps' end
                end = int(t[j]) - phase_ns
                mids = end - 50_000_000 - 100_000_000 * np.arange(5)[::-1]
                true = _path((mids - T0_NS) * 1e-9)
                to_sweeps = fit_track(t, fixes, end, span_s=2.0, min_fixes=5, max_span_s=10.0)
                assert to_sweeps is not None
                between = np.stack([np.interp(mids, t, fixes[:, i]) for i in range(2)], axis=1)
                rel["interpolated"].append(_relative(between - true))
                rel["fit"].append(_relative(fit.at(mids) - true))
                rel["fit_to_sweeps"].append(_relative(to_sweeps.at(mids) - true))
                predicted.append(fit.relative_sigma_m(mids))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in rel.items()}
    assert rms["fit"] < 0.85 * rms["interpolated"]  # measured 0.76
    assert rms["fit"] < 0.8 * rms["fit_to_sweeps"]  # 0.66
    assert float(np.median(predicted)) < 0.01  # such windows pass the 1 cm gate


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """The same 4 s LiDAR drive under RTK float, under a single fix, and under RTK float from
    a receiver that says RTK fixed (GGA quality 4 and GST's 1.1 cm)."""
    out = {}
    for name, mode, claims in (("rtk-float", "rtk-float", None), ("single", "single", None),
                               ("claims-fixed", "rtk-float", "rtk-fixed")):
        d = tmp_path_factory.mktemp(name)
        simulate(d, SimConfig(seed=31, seconds=4.0, camera=False, gnss_mode=mode,
                              gnss_claims=claims, progress=False))
        out[name] = d / "recording.mcap"
    return out


def _replay(recording, **lidar):
    """The LiDAR-only pipeline over ``recording`` with ``[lidar]`` settings changed."""
    config = EdgeConfig()
    config = replace(config, lidar=replace(config.lidar, **lidar))
    pipeline = Pipeline(rig_of(recording), config, site_origin=config.site.origin)
    replay(recording, pipeline, config=config.replay, progress=False)
    pipeline.finish()
    return pipeline


def test_float_sweeps_are_merged_through_the_fit_and_a_single_fix_is_not(drives):
    merged = _replay(drives["rtk-float"])
    counters = merged.lidar.counters
    assert counters["windows_track_fit"] > 0
    # five sweeps a window, apart from the first 8 fixes' (no fit yet) and the last window
    assert counters["windows"] < 0.6 * counters["scans"]
    # the jitter varies between windows: booked as random, taken off the common bias
    # (past the first 2.5 s, where the fit has its 2 s of fixes)
    start = min(o.t_ns for o in merged.observations)
    observations = [o for o in merged.observations if o.t_ns > start + 2_500_000_000]
    assert observations
    jitter_var = 0.02**2  # well under the 3 cm white noise the fit reads
    assert min(float(np.trace(o.cov_en_random)) / 2 for o in observations) > jitter_var
    apart = _replay(drives["rtk-float"], track_fit_span_s=0.0)
    assert apart.lidar.counters["windows"] == apart.lidar.counters["scans"]
    assert apart.lidar.counters["windows_track_fit"] == 0
    # without the fit the whole receiver sigma is the common bias (gnss_bias_fraction 1)
    assert np.median([float(np.trace(o.cov_en_random)) / 2
                      for o in apart.observations]) < jitter_var
    single = _replay(drives["single"])
    assert single.lidar.counters["windows"] == single.lidar.counters["scans"]


def test_fixes_that_jitter_more_than_their_fix_claims_are_merged_as_float(drives):
    """The receiver says RTK fixed (1.1 cm) while its fixes jitter by 3 cm from one epoch to
    the next: merged as they are they would blur a stem by the jitter, so the sweeps are merged
    through the track fit as under float (as many such windows as on the honest float drive;
    before the fit has its fixes, the first second, they are merged as they are)."""
    claimed = _replay(drives["claims-fixed"]).lidar.counters
    honest = _replay(drives["rtk-float"]).lidar.counters
    assert claimed["scans_fix_jitter_over_sigma"] > 0
    assert claimed["windows_track_fit"] == honest["windows_track_fit"] > 0
    assert honest["scans_fix_jitter_over_sigma"] == 0  # its sigma tells: the float branch


def test_a_1_hz_receiver_has_its_rotations_interpolated_and_merged(tmp_path):
    """RTK fixed at 1 Hz over 4 s (40 rotations): a rotation waits for the fix after it and is
    interpolated between the two, so only those before the first fix and over half a second
    after the last one go without a pose (extrapolated a whole period, 17 went, and each
    sweep was measured alone: its covariance grown past the fixed branch's 3 cm)."""
    simulate(tmp_path, SimConfig(seed=31, seconds=4.0, camera=False, gnss_hz=1.0,
                                 progress=False))
    counters = _replay(tmp_path / "recording.mcap").lidar.counters
    assert counters["rotations"] == 40
    assert counters["no_pose"] <= 10
    assert counters["windows"] < 0.6 * counters["scans"]  # five sweeps a window


def test_a_1_hz_float_receiver_has_its_sweeps_merged_through_the_fit(tmp_path):
    """10 s at 1 Hz: under RTK float the track fit of the five newest fixes, up to the fix after
    the rotation, places windows of sweeps (57 windows of 92 scans; the 2 s span held two
    fixes: every sweep was measured alone). RTK fixed at 1 Hz is merged as it is: the second
    differences of its second-long epochs hold the vehicle's change of acceleration, which
    read as a jitter over its sigma would take 10 of its scans as float."""
    counters = {}
    for mode in ("rtk-float", "rtk-fixed"):
        simulate(tmp_path / mode, SimConfig(seed=33, seconds=10.0, camera=False, gnss_mode=mode,
                                            gnss_hz=1.0, progress=False))
        counters[mode] = _replay(tmp_path / mode / "recording.mcap").lidar.counters
    floating = counters["rtk-float"]
    assert floating["windows_track_fit"] > 0
    assert floating["windows"] < 0.7 * floating["scans"]
    fixed = counters["rtk-fixed"]
    assert fixed["scans_fix_jitter_over_sigma"] == 0
    assert fixed["windows"] < 0.3 * fixed["scans"]
