"""Simulated GNSS receiver: NMEA 0183 GGA, RMC, GST, HDT and VTG at 10 Hz (``rate_hz``).

Position errors (site ENU metres, per axis) are white noise plus a first-order Gauss-Markov bias
(``b[k+1] = phi b[k] + sqrt(1 - phi^2) sigma_b w``, ``phi = exp(-dt / tau)``, started in its
stationary distribution), so RTK float drifts as real float solutions do. GST reports the total
1-sigma of what is simulated, ``sqrt(sigma_white^2 + sigma_gm^2)`` per axis, so over a run long
against ``tau`` the realised spread matches it. The heading (HDT, dual-antenna) carries a
constant bias plus white noise whose total 1-sigma is the rig's ``heading_sigma_deg``.

The antenna phase centre is the rig's ``[gnss].xyz`` lever arm on the vehicle. Latitude and
longitude come from site ENU via pymap3d at the site origin; GGA altitude is the ellipsoidal height
minus a constant geoid separation. Sentences are framed by ``drivers.nmea.format_sentence``;
``NmeaSentence.sentence`` carries them without CR LF. Times: int64 ns since the Unix epoch (UTC).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np
import pymap3d
from scipy.signal import lfilter

from drivers.messages import NmeaSentence
from drivers.nmea import format_sentence
from edge.sim.trajectory import Trajectory

KNOTS_PER_MPS = 3600.0 / 1852.0
GEOID_SEPARATION_M = 18.0
_SERIAL_BAUD = 115_200


@dataclass(frozen=True)
class GnssMode:
    """Error model of one fix type: 1-sigma white and Gauss-Markov parts (E, N, U) in metres."""

    name: str
    quality: int  # GGA fix quality
    mode_char: str  # RMC / VTG mode indicator
    white_m: tuple[float, float, float]
    gm_m: tuple[float, float, float]
    tau_s: float
    n_sats: int
    hdop: float
    diff_age_s: float | None

    @property
    def sigma_m(self) -> np.ndarray:
        """Total 1-sigma per axis (E, N, U), m: what GST reports."""
        return np.hypot(np.asarray(self.white_m), np.asarray(self.gm_m))


GNSS_MODES: dict[str, GnssMode] = {
    "rtk-fixed": GnssMode("rtk-fixed", 4, "R", (0.006, 0.006, 0.012), (0.009, 0.009, 0.015),
                          5.0, 18, 0.7, 1.0),
    "rtk-float": GnssMode("rtk-float", 5, "F", (0.03, 0.03, 0.05), (0.15, 0.15, 0.25),
                          10.0, 16, 0.9, 1.0),
    "single": GnssMode("single", 1, "A", (0.3, 0.3, 0.5), (1.2, 1.2, 2.0),
                       15.0, 12, 1.1, None),
}


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, tau_s: float,
                 sigma: np.ndarray) -> np.ndarray:
    """(n, k) stationary first-order Gauss-Markov sequences of 1-sigma ``sigma`` (k,)."""
    sigma = np.atleast_1d(np.asarray(sigma, dtype=np.float64))
    phi = float(np.exp(-dt_s / tau_s))
    w = rng.standard_normal((n, sigma.size))
    b0 = rng.standard_normal(sigma.size)
    out = lfilter([np.sqrt(1.0 - phi**2)], [1.0, -phi], w, axis=0, zi=(phi * b0)[None, :])[0]
    return out * sigma


def _lat_field(lat: float) -> tuple[str, str]:
    a = abs(lat)
    deg = int(a)
    minutes = (a - deg) * 60.0
    return f"{deg:02d}{minutes:010.7f}", "N" if lat >= 0 else "S"


def _lon_field(lon: float) -> tuple[str, str]:
    a = abs(lon)
    deg = int(a)
    minutes = (a - deg) * 60.0
    return f"{deg:03d}{minutes:010.7f}", "E" if lon >= 0 else "W"


def _utc(t_ns: int) -> dt.datetime:
    return dt.datetime.fromtimestamp(t_ns // 1_000_000_000, tz=dt.UTC)


def _time_field(t_ns: int) -> str:
    t = _utc(t_ns)
    cs = (t_ns % 1_000_000_000) // 10_000_000
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{cs:02d}"


@dataclass(frozen=True, eq=False)
class GnssTruth:
    """The receiver's epochs and what it was fed: ``t_ns`` (K,), true antenna site ENU (K, 3),
    the simulated error (K, 3) m, true heading (deg from north, clockwise) and its error (deg)."""

    t_ns: np.ndarray
    true_enu: np.ndarray
    error_enu: np.ndarray
    heading_deg: np.ndarray
    heading_error_deg: np.ndarray


class GnssSimulator:
    """All NMEA of a run; the errors of the whole run are drawn at construction (they are small:
    10 Hz), and ``sentences(t0, t1)`` returns the messages of epochs in [t0, t1) ns."""

    def __init__(
        self,
        traj: Trajectory,
        origin_llh: tuple[float, float, float],
        lever_arm_m: np.ndarray,
        start_ns: int,
        duration_s: float,
        rng: np.random.Generator,
        *,
        mode: str = "rtk-fixed",
        claims: str | None = None,
        rate_hz: float = 10.0,
        heading_sigma_deg: float = 0.2,
        heading_bias_deg: float | None = None,
        talker: str = "GN",
    ) -> None:
        for name in (mode, claims or mode):
            if name not in GNSS_MODES:
                raise ValueError(f"unknown GNSS mode {name!r}; known: {', '.join(GNSS_MODES)}")
        self.mode = GNSS_MODES[mode]
        #: what the sentences say (GGA quality, satellites, HDOP, GST sigma, mode indicator):
        #: ``claims``, where given, instead of the mode whose errors are drawn (a receiver that
        #: says RTK fixed while it drifts as float)
        self.claims = GNSS_MODES[claims or mode]
        self.origin = origin_llh
        self.talker = talker
        self.start_ns = int(start_ns)
        self.rng = rng
        period_ns = round(1e9 / rate_hz)
        self.period_ns = period_ns
        n = max(1, int(np.ceil(duration_s * 1e9 / period_ns)))  # epochs in [0, duration)
        k = np.arange(n, dtype=np.int64)
        # epochs on the receiver's grid (whole multiples of the period in UTC)
        first = -(-self.start_ns // period_ns) * period_ns
        t_ns = first + k * period_ns
        t_s = (t_ns - self.start_ns) * 1e-9
        p, R = traj.point_track(t_s, lever_arm_m)
        vel = (traj.point_track(t_s + 0.05, lever_arm_m)[0]
               - traj.point_track(t_s - 0.05, lever_arm_m)[0]) / 0.1
        m = self.mode
        err = rng.standard_normal((n, 3)) * np.asarray(m.white_m) + gauss_markov(
            rng, n, period_ns * 1e-9, m.tau_s, np.asarray(m.gm_m))
        yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        heading = (90.0 - np.rad2deg(yaw)) % 360.0
        bias_sigma = min(0.1, heading_sigma_deg / 2)
        bias = float(rng.normal(0.0, bias_sigma)) if heading_bias_deg is None else heading_bias_deg
        white = np.sqrt(max(heading_sigma_deg**2 - bias_sigma**2, 0.0))
        h_err = bias + rng.normal(0.0, white, n)
        self.heading_bias_deg = bias
        self.truth = GnssTruth(t_ns, p, err, heading, h_err)
        meas = p + err
        lat, lon, h = pymap3d.enu2geodetic(meas[:, 0], meas[:, 1], meas[:, 2], *origin_llh)
        self._lat, self._lon, self._h = np.asarray(lat), np.asarray(lon), np.asarray(h)
        vel_meas = vel + rng.normal(0.0, 0.02, vel.shape)
        self._speed = np.hypot(vel_meas[:, 0], vel_meas[:, 1])
        cog = (90.0 - np.rad2deg(np.arctan2(vel_meas[:, 1], vel_meas[:, 0]))) % 360.0
        self._cog = np.where(self._speed > 0.1, cog, (heading + h_err) % 360.0)
        self._hdt = (heading + h_err) % 360.0
        self._last_host = -1

    # ------------------------------------------------------------------ sentence bodies
    def _index(self, t_ns: int) -> int:
        i = (int(t_ns) - int(self.truth.t_ns[0])) // self.period_ns
        if not 0 <= i < len(self.truth.t_ns):
            raise IndexError(f"no GNSS epoch at {t_ns}")
        return int(i)

    def bodies(self, i: int, talker: str | None = None) -> list[str]:
        """The sentence bodies (between $ and *) of epoch i: GGA, RMC, GST, HDT, VTG."""
        tk = talker or self.talker
        m = self.claims
        t_ns = int(self.truth.t_ns[i])
        tf = _time_field(t_ns)
        la, ns = _lat_field(float(self._lat[i]))
        lo, ew = _lon_field(float(self._lon[i]))
        alt = float(self._h[i]) - GEOID_SEPARATION_M
        age = "" if m.diff_age_s is None else f"{m.diff_age_s:.1f}"
        station = "" if m.diff_age_s is None else "0001"
        gga = (f"{tk}GGA,{tf},{la},{ns},{lo},{ew},{m.quality},{m.n_sats:02d},{m.hdop:.1f},"
               f"{alt:.3f},M,{GEOID_SEPARATION_M:.3f},M,{age},{station}")
        u = _utc(t_ns)
        date = f"{u.day:02d}{u.month:02d}{u.year % 100:02d}"
        spd_kn = float(self._speed[i]) * KNOTS_PER_MPS
        cog = float(self._cog[i])
        rmc = f"{tk}RMC,{tf},A,{la},{ns},{lo},{ew},{spd_kn:.3f},{cog:.2f},{date},,,{m.mode_char}"
        s = m.sigma_m
        smaj, smin = max(s[0], s[1]), min(s[0], s[1])
        rms = float(np.linalg.norm(s)) / 2
        gst = (f"{tk}GST,{tf},{rms:.3f},{smaj:.3f},{smin:.3f},0.0,"
               f"{s[1]:.3f},{s[0]:.3f},{s[2]:.3f}")
        hdt = f"{tk}HDT,{float(self._hdt[i]):.3f},T"
        vtg = (f"{tk}VTG,{cog:.2f},T,,M,{spd_kn:.3f},N,{float(self._speed[i]) * 3.6:.3f},K,"
               f"{m.mode_char}")
        return [gga, rmc, gst, hdt, vtg]

    def rmc_at(self, t_ns: int) -> bytes:
        """The $GPRMC sentence (no CR LF) of the epoch at t_ns, for the LiDAR's position packets."""
        body = self.bodies(self._index(t_ns), talker="GP")[1]
        return format_sentence(body).rstrip(b"\r\n")

    def sentences(self, t0_ns: int, t1_ns: int) -> list[NmeaSentence]:
        """NmeaSentence messages of the epochs in [t0, t1) ns after the start, in host order:
        ``sensor_ns`` the fix epoch, ``host_ns`` the epoch plus the receiver's output latency
        and the serial transmission time of the bytes so far."""
        t = self.truth.t_ns - self.start_ns
        idx = np.nonzero((t >= t0_ns) & (t < t1_ns))[0]
        out: list[NmeaSentence] = []
        for i in idx:
            epoch = int(self.truth.t_ns[i])
            host = epoch + 25_000_000 + int(self.rng.integers(0, 3_000_000))
            for body in self.bodies(int(i)):
                raw = format_sentence(body)
                host += len(raw) * 10 * 1_000_000_000 // _SERIAL_BAUD
                host = max(host, self._last_host + 1)
                self._last_host = host
                out.append(NmeaSentence(host_ns=host, sensor_ns=epoch, sentence=raw[:-2]))
        return out
