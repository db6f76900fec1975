"""One tree's state: a Kalman filter over (east, north, dbh), the systematic floor and the
lifecycle.

Model. A tree has a fixed true state s = (east m, north m, dbh cm). Observation i of it from one
scan is z_i = s + b + e_i, where e_i ~ N(0, R_i) is independent between scans (the observation's
``cov_en_random`` and ``sigma_dbh_random_cm``) and b ~ N(0, S) is common to every scan of the tree
(``cov_en_systematic``, ``sigma_dbh_systematic_cm``: the stem's non-circularity against the girth
DBH, a slowly drifting RTK bias, the extrinsic calibration). Position and DBH errors are taken as
uncorrelated.

- A Kalman filter (edge.fusion.kalman; the track keeps only x and P) with
  F = I (a stem does not move) and a small process noise
  Q = diag(qp^2, qp^2, qd^2) * dt (``process_sigma_*`` per sqrt(second) of observation time) is
  updated with the RANDOM covariances (edge.fusion.observation.filter_noise: in the DBH also the
  footprint's widening, which weighs a far reading down): its covariance P is the error of
  averaging e_i, which shrinks about as 1/n.
- The SYSTEMATIC part is not averaged down: the floor M M^T of edge.fusion.floor (the weighted
  mean of the observations' systematic square roots; the stem outline's DBH share averaged over
  the view directions).
- The reported covariance is P + M M^T: a floor that 50 correlated observations do not shrink by
  sqrt(50). The reported DBH fits the stem's ovality from the view directions, its variance in
  place of the floor's ovality share (edge.fusion.ovality).
- Except for the GNSS bias, which is not constant but drifts (edge.fusion.drift): when the tree
  map is given each batch's GNSS-bias covariance C, the track also keeps ``drift`` moments, and
  with the map's correlation time tau the floor's GNSS share is K(tau) C_bar instead of C_bar
  (K: the Gauss-Markov averaging factor over the tree's observation times). A track without
  drift moments (e.g. restored from a store that does not keep them) keeps the full floor.

Lifecycle: TENTATIVE on its first observation, CONFIRMED once it holds ``confirm_hits`` associated
observations, DROPPED (removed from the map) if still tentative ``tentative_window_s`` after its
first observation. A confirmed tree is never dropped; it can only be merged into another.
"""

from __future__ import annotations

import math

import numpy as np

from edge.fusion import kalman
from edge.fusion.config import FusionConfig
from edge.fusion.drift import DriftMoments, gm_average_factor, gm_cross_factor, unbooked_bias_var
from edge.fusion.estimate import MapView, TrackStatus, TreeEstimate
from edge.fusion.floor import FloorSums
from edge.fusion.heading_check import REALIGN_MIN_M, HeadingSums, as_read
from edge.fusion.history import History
from edge.fusion.observation import (
    filter_noise,
    observation_vector,
    psd_clip,
    systematic_covariance,
)
from edge.fusion.ovality import MODEL_PRIOR, OvalityPrior, OvalitySums
from edge.fusion.temporal import apply_filter
from edge.measure.types import StemObservation

_NS = 1_000_000_000


class Track:
    """A tree hypothesis: Kalman state, systematic floor, lifecycle, DBH sequence, provenance.

    Build it with :meth:`start` from a first observation, or the constructor from a stored one.
    """

    def __init__(
        self,
        track_id: int,
        x: np.ndarray,
        p: np.ndarray,
        *,
        status: TrackStatus,
        n_obs: int,
        first_seen_ns: int,
        last_seen_ns: int,
        floor_sums: FloorSums,
        history: History,
        based_on: tuple[str, ...],
        units: tuple[str, ...],
        drift: DriftMoments | None = None,
        heading: HeadingSums | None = None,
        ovality: OvalitySums | None = None,
    ) -> None:
        self.track_id = track_id
        #: filter state (3, 1) and its covariance (3, 3), random part only
        self._x = np.asarray(x, dtype=np.float64).reshape(3, 1).copy()
        self._p = np.asarray(p, dtype=np.float64).reshape(3, 3).copy()
        self.status = status
        self.n_obs = n_obs
        self.first_seen_ns = first_seen_ns
        self.last_seen_ns = last_seen_ns
        #: the systematic floor's running sums (edge.fusion.floor)
        self.floor_sums = floor_sums
        #: the observations' times, DBH and random sigmas (bounded: edge.fusion.history)
        self.history = history
        self.based_on = based_on
        self.units = units
        #: moments for the GNSS drift model (None: no GNSS-bias covariance was given)
        self.drift = drift
        #: the heading check's sums of its readings (None: no antenna position was given)
        self.heading = heading
        #: the DBH regression on the view directions (edge.fusion.ovality; None: not kept)
        self.ovality = ovality
        #: ((n_obs, tau), K) of the last gnss_average_factor call (derived, never stored)
        self._k_cache: tuple[tuple[int, float], float] | None = None

    @classmethod
    def start(
        cls,
        track_id: int,
        obs: StemObservation,
        config: FusionConfig,
        gnss_bias_cov_en: np.ndarray | None = None,
        antenna_en: np.ndarray | None = None,
        yaw_rad: float = 0.0,
    ) -> Track:
        """A new track from its first observation (tentative unless confirm_hits <= 1).

        gnss_bias_cov_en: the (2, 2) GNSS-bias covariance (m^2) at the observation's time (the
        part of its systematic position covariance that drifts), or None when unknown;
        antenna_en: the GNSS antenna's (E, N) m then, for the heading check (None: unknown);
        yaw_rad: the heading correction the observation comes with (edge.fusion.heading_check
        ``corrected``)."""
        r = filter_noise(obs)
        s = systematic_covariance(obs)
        floor_sums = FloorSums()
        floor_sums.add(obs, r, s)
        drift = None
        if gnss_bias_cov_en is not None:
            drift = DriftMoments.first(*_drift_reading(obs, antenna_en, yaw_rad, r, s,
                                                       gnss_bias_cov_en))
        return cls(
            track_id,
            observation_vector(obs),
            r,
            status=TrackStatus.CONFIRMED if config.confirm_hits <= 1 else TrackStatus.TENTATIVE,
            n_obs=1,
            first_seen_ns=obs.t_ns,
            last_seen_ns=obs.t_ns,
            floor_sums=floor_sums,
            history=History.first(obs.t_ns, obs.dbh_cm, obs.sigma_dbh_random_cm),
            based_on=_tokens(obs.based_on, obs.source),
            units=(config.unit_id,),
            drift=drift,
            heading=None if antenna_en is None else HeadingSums.first(obs, antenna_en, yaw_rad),
            ovality=OvalitySums.first(obs, float(r[2, 2])),
        )

    # -- the filter -----------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """Filter state (east m, north m, dbh cm), shape (3,)."""
        return self._x[:, 0]

    @property
    def p_random(self) -> np.ndarray:
        """(3, 3) covariance of the filter (random part only)."""
        return self._p

    @property
    def s_systematic(self) -> np.ndarray:
        """(3, 3) systematic floor with the GNSS bias taken as constant (edge.fusion.floor)."""
        return self.floor_sums.covariance()

    def gnss_average_factor(self, gnss_tau_s: float) -> float:
        """K(tau) over this track's observation times (1 without drift moments or for an
        infinite tau), each observation weighted by its DBH random information 1 / sigma^2: a
        stand-in, kept in the stored DBH sequence, for the filter's position weights (both
        follow the points and the range of the scan; on the RTK-float runs it gives 95 % ellipses
        covering 0.93 against 0.95 with the position weights and 0.91 with equal weights)."""
        if self.drift is None or not math.isfinite(gnss_tau_s):
            return 1.0
        key = (self.n_obs, float(gnss_tau_s))
        if self._k_cache is None or self._k_cache[0] != key:
            t, w = self.gnss_weights()
            self._k_cache = (key, float(gm_average_factor(t, gnss_tau_s, w)))
        return self._k_cache[1]

    def gnss_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns int64, weight) of each observation in the GNSS averaging: the DBH random
        information 1 / sigma^2 (see :meth:`gnss_average_factor`)."""
        h = self.history
        return h.t_ns, 1.0 / np.maximum(h.sigmas_cm, 1e-9) ** 2

    def innovation_systematic(
        self,
        s_obs: np.ndarray,
        t_ns: int,
        gnss_bias_cov_en: np.ndarray | None,
        gnss_tau_s: float,
    ) -> np.ndarray:
        """(3, 3) systematic share of the covariance of (observation - this track's state), for
        gating: the observation's systematic ``s_obs`` plus this track's :meth:`floor`, less
        twice the GNSS bias the two have in common. The GNSS error of an observation at t_ns is
        b(t), the track's the weighted mean of b(t_i) over its observations; their covariance is
        rho C with rho = sum_i w_i exp(-|t - t_i| / tau) (edge.fusion.drift.gm_cross_factor), so
        an observation a scan after the last one shares nearly all of the bias with the track
        and the gate is only as wide as the noise and the other systematic parts (shape,
        heading, extrinsics, taken as independent: conservative). Without drift moments or a
        GNSS-bias covariance both floors are added in full (the old, widest gate)."""
        if self.drift is None or gnss_bias_cov_en is None:
            return self.s_systematic + s_obs
        s = self.floor(gnss_tau_s) + s_obs
        t, w = self.gnss_weights()
        rho = gm_cross_factor(np.array([t_ns], dtype=np.int64), np.ones(1), t, w, gnss_tau_s)
        common = rho * 0.5 * (np.asarray(gnss_bias_cov_en, np.float64) + self.drift.mean_c)
        s[:2, :2] = psd_clip(s[:2, :2] - 2.0 * common)
        return s

    def floor(self, gnss_tau_s: float = math.inf) -> np.ndarray:
        """(3, 3) reported systematic floor: :attr:`s_systematic` with the GNSS share of its
        position part averaged over the observation times, (1 - K) C_bar taken off."""
        s = self.s_systematic
        k = self.gnss_average_factor(gnss_tau_s)
        if k < 1.0 and self.drift is not None:
            s[:2, :2] = psd_clip(s[:2, :2] - (1.0 - k) * self.drift.mean_c)
        return s

    def reported_floor(self, config: FusionConfig, view: MapView | None = None) -> np.ndarray:
        """(3, 3) the systematic floor the tree is reported with: :meth:`floor` at the ``view``'s
        tau, plus K times the GNSS-bias variance its readings lack against the view's
        (edge.fusion.drift.unbooked_bias_var: those fused before the drift check took over);
        with ``config.position_scatter_floor`` its position part raised (isotropically) to what
        the readings (read at the view's ``scatter_yaw_rad``) scatter beyond their noise and
        the GNSS drift over their times (DriftMoments.unexplained_scatter), per axis. Gating
        keeps :meth:`floor`."""
        view = view or MapView()
        s, tau, h = self.floor(view.gnss_tau_s), view.gnss_tau_s, self.history
        if self.drift is not None:
            lacked = unbooked_bias_var(self.drift, view.gnss_bias_var)
            s[:2, :2] += self.gnss_average_factor(tau) * lacked * np.eye(2)
            if config.position_scatter_floor:
                excess = self.drift.unexplained_scatter(h.t_ns, tau, h.counts,
                                                        view.scatter_yaw_rad)
                s[:2, :2] += max(excess - float(np.trace(s[:2, :2])) / 2.0, 0.0) * np.eye(2)
        return s

    def dbh_floor_var(self, config: FusionConfig, var_cm2: float) -> float:
        """A DBH systematic variance (cm^2) as reported: with ``config.scatter_floor`` at least
        the readings' heterogeneity beyond their outline's scatter (History.heterogeneity_cm2)."""
        if not config.scatter_floor:
            return var_cm2
        return max(var_cm2, self.history.heterogeneity_cm2(self.floor_sums.outline_scatter_cm2()))

    def dbh_estimate(self, config: FusionConfig, floor: np.ndarray,
                     prior: OvalityPrior = MODEL_PRIOR) -> tuple[float, float, float]:
        """(DBH cm, its random variance, its systematic variance cm^2) as reported, ``floor`` the
        (3, 3) :meth:`reported_floor`: the Kalman filter's DBH; with ``config.ovality_fit`` the
        regression's on the view directions (edge.fusion.ovality; ``prior``: what the map's
        trees tell of their ovality), its variance beyond the filter's for the floor's ovality;
        with ``config.dbh_filter`` other than "fusion" that filter's. Floored by dbh_floor_var."""
        dbh, var_random, var_floor = float(self._x[2, 0]), float(self._p[2, 2]), float(floor[2, 2])
        if config.dbh_filter != "fusion":
            dbh, var_random = apply_filter(config.dbh_filter, self.history.values_cm,
                                           self.history.sigmas_cm)
        elif config.ovality_fit and self.ovality is not None:
            dbh, fitted = self.ovality.dbh(prior)
            var_floor = (max(var_floor - self.floor_sums.harmonic_var_cm2(0), 0.0)
                         + max(fitted - var_random, 0.0))
        return dbh, var_random, self.dbh_floor_var(config, var_floor)

    def process_noise(self, t_ns: int, config: FusionConfig) -> np.ndarray:
        """(3, 3) process noise of the static model from the last observation to t_ns."""
        dt_s = max(0, t_ns - self.last_seen_ns) / _NS
        qp = config.process_sigma_pos_m**2 * dt_s
        qd = config.process_sigma_dbh_cm**2 * dt_s
        return np.diag([qp, qp, qd])

    def update(
        self,
        obs: StemObservation,
        config: FusionConfig,
        gnss_bias_cov_en: np.ndarray | None = None,
        antenna_en: np.ndarray | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        """Fold in one associated observation: predict to its time, update with its random part,
        add its systematic part to the floor, advance the lifecycle (gnss_bias_cov_en,
        antenna_en, yaw_rad: see :meth:`start`; a track started without a GNSS-bias covariance
        keeps no drift moments)."""
        x, p = kalman.predict(self._x, self._p, self.process_noise(obs.t_ns, config))
        r = filter_noise(obs)
        self._x, self._p = kalman.update(x, p, observation_vector(obs), r)
        s = systematic_covariance(obs)
        self.floor_sums.add(obs, r, s)
        if self.ovality is not None:
            self.ovality.add(obs, float(r[2, 2]))
        if self.drift is not None:
            if gnss_bias_cov_en is None:
                self.drift = None  # an observation of unknown GNSS bias: back to the full floor
            else:
                self.drift.add(*_drift_reading(obs, antenna_en, yaw_rad, r, s,
                                               gnss_bias_cov_en))
        if antenna_en is not None:
            if self.heading is None:
                self.heading = HeadingSums.first(obs, antenna_en, yaw_rad)
            else:
                self.heading.add(obs, antenna_en, yaw_rad)
        self.n_obs += 1
        self.first_seen_ns = min(self.first_seen_ns, obs.t_ns)
        self.last_seen_ns = max(self.last_seen_ns, obs.t_ns)
        self.history.add(obs.t_ns, obs.dbh_cm, obs.sigma_dbh_random_cm)
        self.based_on = tuple(sorted(set(self.based_on) | set(_tokens(obs.based_on, obs.source))))
        if self.status is TrackStatus.TENTATIVE and self.n_obs >= config.confirm_hits:
            self.status = TrackStatus.CONFIRMED

    def realign(self, yaw_rad: float) -> bool:
        """Move the state to where it would be had every reading been fused with the heading
        correction ``yaw_rad`` (edge.fusion.heading_check ``corrected``), so that readings fused
        with it are compared with the tree where they would put it; True when it moved (by
        more than REALIGN_MIN_M). What :meth:`estimate` reports does not change (it takes the
        same bias off either way)."""
        if self.heading is None or not self.heading.n:
            return False
        shift = self.heading.taken_off(yaw_rad)
        if np.abs(shift).max() <= REALIGN_MIN_M:
            return False
        self.heading.retake(yaw_rad)
        self._x = self._x - np.array([[shift[0]], [shift[1]], [0.0]])
        return True

    def absorb(self, other: Track, config: FusionConfig) -> None:
        """Merge ``other`` (the same tree) into this track: the two filter states are fused as
        independent estimates (information form), the floors, counts, sequences and provenance
        are pooled."""
        info_a = np.linalg.inv(self._p)
        info_b = np.linalg.inv(other.p_random)
        p = np.linalg.inv(info_a + info_b)
        x = p @ (info_a @ self.x + info_b @ other.x)
        self._x = x.reshape(3, 1)
        self._p = 0.5 * (p + p.T)
        self.floor_sums.merge(other.floor_sums)
        self.ovality = None if other.ovality is None else self.ovality
        if self.ovality is not None and other.ovality is not None:
            self.ovality.merge(other.ovality)
        if self.drift is not None and other.drift is not None:
            self.drift.merge(other.drift)
        else:
            self.drift = None
        if self.heading is None or other.heading is None:
            self.heading = self.heading or other.heading
        else:
            self.heading.merge(other.heading)
        self.n_obs += other.n_obs
        self.first_seen_ns = min(self.first_seen_ns, other.first_seen_ns)
        self.last_seen_ns = max(self.last_seen_ns, other.last_seen_ns)
        self.history = self.history.merged(other.history)
        self.based_on = tuple(sorted(set(self.based_on) | set(other.based_on)))
        self.units = tuple(sorted(set(self.units) | set(other.units)))
        confirmed = TrackStatus.CONFIRMED in (self.status, other.status)
        if confirmed or self.n_obs >= config.confirm_hits:
            self.status = TrackStatus.CONFIRMED

    # -- lifecycle and output -------------------------------------------------------------------
    def expired(self, now_ns: int, config: FusionConfig) -> bool:
        """True for a tentative track not confirmed within the window (observation time)."""
        window_ns = int(config.tentative_window_s * _NS)
        return self.status is TrackStatus.TENTATIVE and now_ns - self.first_seen_ns > window_ns

    def estimate(self, config: FusionConfig, view: MapView | None = None) -> TreeEstimate:
        """The reported tree: filter state with the systematic floor (:meth:`reported_floor`)
        added to its covariance, as the map's trees tell (``view``; None: nothing). The view's
        heading bias is taken off (edge.fusion.heading_check; None: none): the position moves
        by what the bias turned it by less what its readings' corrections took off already (so
        with None those are undone), and the bias's sigma enters the covariance. The DBH and
        its sigma are :meth:`dbh_estimate`'s with the view's ovality prior."""
        view = view or MapView()
        heading, x, p, s = view.heading, self.x, self._p, self.reported_floor(config, view)
        cov = p[:2, :2] + s[:2, :2]
        east, north = float(x[0]), float(x[1])
        if self.heading is not None and self.heading.n and (heading is not None
                                                            or self.heading.swtu.any()):
            off = self.heading.taken_off(0.0 if heading is None else heading.yaw_rad)
            east, north = east - off[0], north - off[1]
            if heading is not None:
                u = self.heading.mean_turn()
                cov = cov + math.radians(heading.sigma_deg) ** 2 * np.outer(u, u)
        cov = 0.5 * (cov + cov.T)
        dbh, dbh_var_random, dbh_var_floor = self.dbh_estimate(config, s, view.ovality)
        cov.setflags(write=False)
        return TreeEstimate(
            tree_id=self.track_id,
            east_m=east,
            north_m=north,
            cov_en=cov,
            dbh_cm=dbh,
            sigma_dbh_cm=float(np.sqrt(dbh_var_random + dbh_var_floor)),
            n_obs=self.n_obs,
            based_on="+".join(self.based_on),
            first_seen_ns=self.first_seen_ns,
            last_seen_ns=self.last_seen_ns,
            units=self.units,
        )


def _tokens(based_on: str, source: str) -> tuple[str, ...]:
    """Provenance tokens of one observation: its source and the candidates it reconciled."""
    parts = {p.strip() for p in based_on.split("+") if p.strip()}
    if source:
        parts.add(source)
    return tuple(sorted(parts))


def _drift_reading(obs: StemObservation, antenna_en: np.ndarray | None, yaw_rad: float,
                   r: np.ndarray, s: np.ndarray, gnss_bias_cov_en: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """DriftMoments.add's arguments for ``obs`` (fused with the heading correction ``yaw_rad``
    at the antenna ``antenna_en``; None: unknown): its position as fused, its turn where it
    was fused without a correction (else None), its random ``r`` and systematic ``s`` (3, 3)
    covariances' position parts, the GNSS-bias covariance."""
    c = np.asarray(gnss_bias_cov_en, float)
    u = None if antenna_en is None or yaw_rad else as_read(obs, antenna_en, 0.0)[1]
    return observation_vector(obs), r[:2, :2], c, s[:2, :2], u
