"""Simulated GNSS: every sentence parses with a reference parser and the GST sigmas are honest."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from pynmeagps import NMEAReader

from drivers.nmea import checksum
from edge.sim.gnss import GNSS_MODES, GnssSimulator
from edge.sim.run import DEFAULT_START_NS
from edge.sim.scene import make_scene
from edge.sim.seeding import generator
from edge.sim.trajectory import Trajectory

LEVER = np.array([-0.30, 0.10, 1.60])


def _sim(mode: str, seconds: float, seed: int = 5, lane: int = 0,
         claims: str | None = None) -> GnssSimulator:
    scene = make_scene(seed)
    traj = Trajectory(scene, lane, seconds, generator(seed, "trajectory", lane))
    return GnssSimulator(traj, scene.origin_llh, LEVER, DEFAULT_START_NS, seconds,
                         generator(seed, "gnss", lane), mode=mode, claims=claims)


def _parse_all(msgs):
    out = []
    for m in msgs:
        assert m.sentence.startswith(b"$") and not m.sentence.endswith(b"\r\n")
        body, cs = m.sentence[1:].split(b"*")
        assert int(cs, 16) == checksum(body)
        out.append(NMEAReader.parse(m.sentence + b"\r\n", validate=1))  # raises on bad checksum
    return out


@pytest.mark.parametrize("mode", sorted(GNSS_MODES))
def test_gst_sigmas_match_the_realised_error_over_ten_minutes(mode):
    sim = _sim(mode, 600.0)
    parsed = _parse_all(sim.sentences(0, 600 * 10**9))
    gga = [p for p in parsed if p.msgID == "GGA"]
    gst = [p for p in parsed if p.msgID == "GST"]
    assert len(gga) == len(gst) == 6000
    assert {p.quality for p in gga} == {GNSS_MODES[mode].quality}
    lat = np.array([p.lat for p in gga])
    lon = np.array([p.lon for p in gga])
    h = np.array([p.alt + p.sep for p in gga])
    e, n, u = pymap3d.geodetic2enu(lat, lon, h, *make_scene(5).origin_llh)
    err = np.column_stack([e, n, u]) - sim.truth.true_enu
    sigma = np.array([[p.stdLong, p.stdLat, p.stdAlt] for p in gst])
    # the decoded error is the simulated one (up to the sentence's rounding)
    np.testing.assert_allclose(err, sim.truth.error_enu, atol=2e-3)
    z = err / sigma
    ratio = np.sqrt(np.mean(z**2))  # pooled over east, north and up
    assert 0.8 <= ratio <= 1.2, f"{mode}: realised/GST = {ratio:.3f}"


def test_a_receiver_can_claim_a_better_fix_than_its_errors():
    """--gnss rtk-float --gnss-claims rtk-fixed: the errors are float's (the same draw as the
    honest float receiver's), the sentences say fixed: GGA quality 4 and GST's 1.1 cm."""
    honest, claiming = _sim("rtk-float", 60.0), _sim("rtk-float", 60.0, claims="rtk-fixed")
    np.testing.assert_array_equal(claiming.truth.error_enu, honest.truth.error_enu)
    parsed = _parse_all(claiming.sentences(0, 60 * 10**9))
    assert {p.quality for p in parsed if p.msgID == "GGA"} == {GNSS_MODES["rtk-fixed"].quality}
    gst = np.array([[p.stdLong, p.stdLat] for p in parsed if p.msgID == "GST"])
    np.testing.assert_allclose(gst, np.tile(GNSS_MODES["rtk-fixed"].sigma_m[:2], (len(gst), 1)),
                               atol=1e-3)
    assert np.std(claiming.truth.error_enu[:, 0]) > 5 * GNSS_MODES["rtk-fixed"].sigma_m[0]


def test_every_sentence_type_parses_and_heading_speed_are_consistent():
    sim = _sim("rtk-float", 20.0)
    msgs = sim.sentences(0, 20 * 10**9)
    parsed = _parse_all(msgs)
    ids = [p.msgID for p in parsed]
    assert ids[:5] == ["GGA", "RMC", "GST", "HDT", "VTG"]
    assert len(msgs) == 5 * 200
    hosts = [m.host_ns for m in msgs]
    assert hosts == sorted(hosts) and len(set(hosts)) == len(hosts)
    assert all(m.host_ns > m.sensor_ns for m in msgs)
    hdt = np.array([p.headingT for p in parsed if p.msgID == "HDT"])
    herr = (hdt - sim.truth.heading_deg + 180.0) % 360.0 - 180.0
    assert np.abs(herr).max() < 1.5
    assert np.std(herr) < 0.3
    rmc = [p for p in parsed if p.msgID == "RMC"]
    assert all(p.status == "A" for p in rmc)
    assert max(p.spd for p in rmc) * 1852 / 3600 < 1.7  # the vehicle drives under 1.5 m/s


def test_antenna_is_the_lever_arm_on_the_vehicle():
    sim = _sim("rtk-fixed", 10.0)
    traj = Trajectory(make_scene(5), 0, 10.0, generator(5, "trajectory", 0))
    t_s = (sim.truth.t_ns - DEFAULT_START_NS) * 1e-9
    ps = traj.sample(t_s)
    expect = ps.p + ps.R @ LEVER
    np.testing.assert_allclose(sim.truth.true_enu, expect, atol=1e-9)
    assert np.all(np.linalg.norm(sim.truth.true_enu - ps.p, axis=1) == pytest.approx(
        np.linalg.norm(LEVER)))


def test_lanes_draw_independent_noise_and_seeds_repeat():
    a, b, c = _sim("rtk-float", 30, lane=0), _sim("rtk-float", 30, lane=1), _sim("rtk-float", 30)
    np.testing.assert_array_equal(a.truth.error_enu, c.truth.error_enu)
    corr = np.corrcoef(a.truth.error_enu[:, 0], b.truth.error_enu[:, 0])[0, 1]
    assert abs(corr) < 0.9
    assert not np.allclose(a.truth.error_enu, b.truth.error_enu)


def test_rmc_for_the_lidar_position_packet():
    sim = _sim("rtk-fixed", 5.0)
    s = sim.rmc_at(DEFAULT_START_NS + 2 * 10**9)
    p = NMEAReader.parse(s + b"\r\n", validate=1)
    assert p.msgID == "RMC" and p.talker == "GP" and str(p.time) == "09:00:02"
    with pytest.raises(IndexError):
        sim.rmc_at(DEFAULT_START_NS + 50 * 10**9)
