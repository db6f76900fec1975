"""The tree map: observations in, trees out.

Per batch (one scan's observations):
1. Gating. For each observation only tracks within ``search_radius_m`` are candidates (a grid hash
   of ``GRID_CELL_M`` cells, so the cost does not grow with the number of trees). A pair passes when
   the squared Mahalanobis distance on (east, north, dbh) is within the chi-square (3 dof) gate of
   ``gate_probability``. The gate covariance of a confirmed tree is P + Q + R_new + S_new +
   S_track: the systematic parts are treated as independent, which is conservative (a drifting
   pose bias or a view-dependent shape bias does not split a tree). A tentative track's gate
   (``correlated_gate``) takes off the GNSS bias it shares with the observation (a scan apart
   nearly all of it; Track.innovation_systematic): confirmation needs readings that agree to the
   noise, so an undergrowth bush's scattered readings rarely chain into a "stem" under RTK float.
2. Assignment (edge.fusion.assignment): one ``scipy.optimize.linear_sum_assignment`` over the
   gated squared distances per batch, so one scan's observation goes to at most one tree and
   vice versa.
3. Updates of assigned tracks; a new tentative track for each unassigned observation.
4. Merging of duplicates: two tracks (at least one confirmed) whose stem circles overlap (centre
   distance below the sum of the radii, and below ``merge_max_distance_m``) and whose states
   agree within the chi-square (3 dof) gate of ``merge_probability`` (covariance
   P_a + P_b + S_a + S_b) are one tree; the lower id absorbs the higher.
5. Lifecycle: tentative tracks older than ``tentative_window_s`` are dropped.
6. Output: two confirmed tracks whose centres lie inside one another's stem (distance below the
   larger radius) cannot be two stems, whatever their DBH: the one with fewer observations is a
   bad reading of the other (a partial arc or a branch at the stem: half the DBH at the same
   place) and is not reported (:meth:`TreeMap.shadowed`); with ``shadow_overlap`` also one whose
   centre lies on the other's rim within what the GNSS drift between their scans explains. Both
   are kept and keep growing: the choice follows the evidence, no observation is lost.
7. Output: the GNSS bias drifts (edge.fusion.drift): given each batch's GNSS-bias covariance,
   the map reads the bias's correlation time from its own trees (:meth:`TreeMap.gnss_bias_tau_s`)
   and each tree's floor keeps only the share of the bias its observation times do not average.
   Where the trees show a bias far larger than that covariance (``drift_check``, drift_check.py),
   a batch is fused with theirs (gates and floors), and earlier trees report the share they lack;
   their scatter is read with step 8's correction where that is what explains it.
8. Output: given each batch's antenna position, a heading bias read from the trees' readings
   is taken off them where the rig's heading sigma does not cover it (edge.fusion.heading_check).
9. Output: a tree's DBH is its mean over all view directions, its ovality fitted (ovality.py).

Deterministic: a batch is sorted by (t_ns, east, north, dbh) before use, candidates are visited in
id order, new ids come from a counter, no set or dict iteration order reaches the result.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable, Sequence

import numpy as np
from scipy.special import gammaincinv  # chi2.ppf(p, k) = 2 gammaincinv(k / 2, p)

from edge.fusion.assignment import assign
from edge.fusion.config import FusionConfig
from edge.fusion.drift_check import RECENT_NS, DriftStats
from edge.fusion.estimate import MapView, TrackStatus, TreeEstimate
from edge.fusion.grid import TrackGrid
from edge.fusion.heading_check import (
    REFRESH_BATCHES,
    REFRESH_RADIUS_M,
    HeadingEstimate,
    applied_yaw,
    corrected,
    correction_of,
)
from edge.fusion.observation import (
    filter_noise,
    invalid_reason,
    observation_vector,
    systematic_covariance,
)
from edge.fusion.ovality import MODEL_PRIOR, map_prior
from edge.fusion.overlap import shadowed_ids
from edge.fusion.track import Track
from edge.measure.types import StemObservation

log = logging.getLogger(__name__)

#: cell size (m) of the track grid. Merges and shadows look one cell around a track (for
#: stems that touch or overlap); gating looks ``search_radius_m`` around an observation.
GRID_CELL_M = 1.0


class TreeMap:
    """All tracks of one unit, updated batch by batch with :meth:`update`.

    ``batches`` counts the batches applied and ``clock_ns`` is the latest observation time seen:
    together with the tracks and ``next_id`` they are the whole state (see edge.fusion.store).
    """

    def __init__(self, config: FusionConfig | None = None) -> None:
        self.config = config or FusionConfig()
        self.gate_d2 = float(2 * gammaincinv(1.5, self.config.gate_probability))
        self.merge_d2 = float(2 * gammaincinv(1.5, self.config.merge_probability))
        self._tracks: dict[int, Track] = {}
        self._grid = TrackGrid(GRID_CELL_M)
        self.next_id = 1
        self.batches = 0
        self.clock_ns: int | None = None
        self.last_removed: list[int] = []
        #: the rig's heading sigma (deg; None: not stated), for :meth:`heading_correction`
        self.heading_sigma_deg: float | None = 0.2
        #: the yaw error (rad) taken off each batch's readings before they are fused (state)
        self.heading_applied = 0.0
        #: the per-axis GNSS-bias variance (m^2) the last batch's pose stated (state; None:
        #: none given), for :meth:`scatter_yaw`
        self.stated_gnss_var: float | None = None
        #: observations skipped as unusable, by reason (see :func:`invalid_reason`)
        self.skipped: Counter[str] = Counter()
        self._dirty: set[int] = set()
        self._removed: set[int] = set()
        self._tentative: set[int] = set()
        #: what the trees say of the GNSS bias, cached per track (never stored)
        self._drift = DriftStats(self.config.gate_tau_prior_s)
        self.overlap_d2 = float(2 * gammaincinv(0.5, self.config.merge_probability))

    # -- state access (used by the store) -------------------------------------------------------
    def tracks(self) -> list[Track]:
        """Every track, tentative ones included, in id order."""
        return [self._tracks[i] for i in sorted(self._tracks)]

    def track(self, track_id: int) -> Track:
        """The track with this id (KeyError if there is none)."""
        return self._tracks[track_id]

    def restore(self, tracks: Iterable[Track], *, next_id: int, batches: int,
                clock_ns: int | None, heading_applied: float = 0.0,
                stated_gnss_var: float | None = None) -> None:
        """Replace the state with stored tracks and counters."""
        self._tracks, self._tentative, self._grid = {}, set(), TrackGrid(GRID_CELL_M)
        self._drift.clear()
        for track in tracks:
            self._tracks[track.track_id] = track
            self._grid.put(track.track_id, track.x[0], track.x[1])
            if track.status is TrackStatus.TENTATIVE:
                self._tentative.add(track.track_id)
        self.next_id, self.batches, self.clock_ns = next_id, batches, clock_ns
        self.heading_applied, self.stated_gnss_var = heading_applied, stated_gnss_var
        self._dirty.clear()
        self._removed.clear()

    def drain_changes(self) -> tuple[list[int], list[int]]:
        """Ids of tracks changed and removed since the last call (sorted), for the store."""
        changed = sorted(i for i in self._dirty if i in self._tracks)
        removed = sorted(i for i in self._removed if i not in self._tracks)
        self._dirty.clear()
        self._removed.clear()
        return changed, removed

    # -- the update -----------------------------------------------------------------------------
    def update(self, observations: Sequence[StemObservation],
               gnss_bias_cov_en: np.ndarray | None = None,
               antenna_en: np.ndarray | None = None) -> list[int]:
        """Fold in one batch of observations; returns the sorted ids of confirmed trees whose
        estimate changed (``last_removed`` then lists confirmed trees merged away).

        gnss_bias_cov_en: the (2, 2) covariance (m^2) of the GNSS position bias common to the
        batch (one scan: one pose), the part of the observations' systematic position covariance
        that drifts; None when unknown (the trees then keep the full floor). antenna_en: the
        GNSS antenna's (E, N) m at the batch's scan, for the heading check (None: unknown).

        An unusable observation (:func:`invalid_reason`) is skipped, counted in ``skipped`` and
        logged; the rest of the batch is fused."""
        yaw, realigned = self._heading_yaw(antenna_en)
        if yaw:
            observations = [corrected(o, antenna_en, yaw) for o in observations]
        if gnss_bias_cov_en is not None:
            gnss_bias_cov_en = np.asarray(gnss_bias_cov_en, dtype=np.float64).reshape(2, 2)
            if not np.isfinite(gnss_bias_cov_en).all():
                self.skipped["non_finite_gnss_bias"] += 1
                gnss_bias_cov_en = None
            else:
                self.stated_gnss_var = float(np.trace(gnss_bias_cov_en)) / 2.0
                if self.config.drift_check:
                    observations, gnss_bias_cov_en = self._drift.as_shown(
                        observations, gnss_bias_cov_en, self.shown_bias_var())
        touched: set[int] = set()
        # the trees a changed correction moved: their duplicates (split while the readings were
        # fused with another correction) can be merged now
        removed_confirmed = self._merge(realigned, touched)
        self._dirty.update(i for i in realigned if i in self._tracks)
        usable = []
        for obs in observations:
            reason = invalid_reason(obs)
            if reason is None:
                usable.append(obs)
            else:
                self.skipped[reason] += 1
                log.warning("skipped an observation at t_ns=%d: %s", obs.t_ns, reason)
        if usable:
            batch = sorted(usable, key=lambda o: (o.t_ns, o.east_m, o.north_m, o.dbh_cm,
                                                  o.n_points))
            now = max(o.t_ns for o in batch)
            self.clock_ns = now if self.clock_ns is None else max(self.clock_ns, now)
            tau = math.inf
            if self.config.correlated_gate and gnss_bias_cov_en is not None:
                tau = self.gnss_bias_tau_s()
                if not math.isfinite(tau):
                    tau = self.config.gate_tau_prior_s
            assigned = self._associate(batch, gnss_bias_cov_en, tau)
            for i, obs in enumerate(batch):
                track_id = assigned.get(i)
                if track_id is None:
                    track_id = self.next_id
                    self.next_id += 1
                    self._tracks[track_id] = Track.start(track_id, obs, self.config,
                                                         gnss_bias_cov_en, antenna_en, yaw)
                    if self._tracks[track_id].status is TrackStatus.TENTATIVE:
                        self._tentative.add(track_id)
                else:
                    self._tracks[track_id].update(obs, self.config, gnss_bias_cov_en, antenna_en,
                                                  yaw)
                track = self._tracks[track_id]
                self._grid.put(track_id, track.x[0], track.x[1])
                touched.add(track_id)
            removed_confirmed |= self._merge(sorted(touched), touched)
            for track_id in touched:
                if self._tracks[track_id].status is TrackStatus.CONFIRMED:
                    self._tentative.discard(track_id)
        self._drop_expired()
        self.batches += 1
        self._dirty |= touched
        self.last_removed = sorted(removed_confirmed)
        return sorted(i for i in touched
                      if i in self._tracks and self._tracks[i].status is TrackStatus.CONFIRMED)

    def _heading_yaw(self, antenna_en: np.ndarray | None) -> tuple[float, list[int]]:
        """The correction this batch's readings are fused with (0 without an antenna): the
        :attr:`heading_applied` yaw, read anew every REFRESH_BATCHES batches from the confirmed
        trees near the antenna (edge.fusion.heading_check.applied_yaw); and the ids of the trees
        near the antenna moved to a changed correction (Track.realign), the trees the next
        readings can be of (the others are moved when the vehicle is back near them)."""
        if antenna_en is None or not self.config.heading_correction:
            return 0.0, []
        realigned: list[int] = []
        if self.batches % REFRESH_BATCHES == 0:
            near = [self._tracks[i] for i in self._grid.within(
                float(antenna_en[0]), float(antenna_en[1]), REFRESH_RADIUS_M)]
            applied = applied_yaw([t for t in near if t.status is TrackStatus.CONFIRMED],
                                  self.heading_sigma_deg, self.heading_applied)
            for track in near:
                if track.realign(applied):
                    self._grid.put(track.track_id, track.x[0], track.x[1])
                    realigned.append(track.track_id)
            self.heading_applied = applied
        return self.heading_applied, sorted(realigned)

    def _associate(self, batch: Sequence[StemObservation],
                   gnss_bias_cov_en: np.ndarray | None = None,
                   gnss_tau_s: float = math.inf) -> dict[int, int]:
        """Batch index -> track id, by gate and one global assignment (with
        ``config.correlated_gate`` the batch's GNSS-bias covariance and the map's correlation
        time take the GNSS bias a tentative track shares with the observation off its gate:
        Track.innovation_systematic; a confirmed tree keeps the full, drift-proof gate)."""
        bias = gnss_bias_cov_en if self.config.correlated_gate else None
        radius = self.config.search_radius_m
        pairs = [(i, track_id) for i, obs in enumerate(batch)
                 for track_id in self._grid.within(obs.east_m, obs.north_m, radius)]
        if not pairs:
            return {}
        obs_idx, track_ids = np.array(pairs, dtype=np.int64).T
        z = np.array([observation_vector(o) for o in batch])
        nu = z[obs_idx] - np.array([self._tracks[t].x for _, t in pairs])
        # the grid's cells reach beyond the radius: drop those pairs before their covariances
        near = np.hypot(nu[:, 0], nu[:, 1]) <= radius
        if not near.any():
            return {}
        obs_idx, track_ids, nu = obs_idx[near], track_ids[near], nu[near]
        noise = [filter_noise(o) for o in batch]
        systematic = [systematic_covariance(o) for o in batch]
        cov = np.empty((len(obs_idx), 3, 3))
        for k, (i, track_id) in enumerate(zip(obs_idx.tolist(), track_ids.tolist(), strict=True)):
            t, o = self._tracks[track_id], batch[i]
            shared = bias if t.status is TrackStatus.TENTATIVE else None
            cov[k] = (t.p_random + t.process_noise(o.t_ns, self.config) + noise[i]
                      + t.innovation_systematic(systematic[i], o.t_ns, shared, gnss_tau_s))
        d2 = np.einsum("ki,ki->k", nu, np.linalg.solve(cov, nu[:, :, None])[:, :, 0])
        ok = d2 <= self.gate_d2
        if not ok.any():
            return {}
        return assign(obs_idx[ok], track_ids[ok], d2[ok])

    def _consistent(self, a: Track, b: Track) -> bool:
        """Two tracks, at least one confirmed, are one tree: their stem circles overlap (two real
        stems cannot), they are within ``merge_max_distance_m`` and their states agree within the
        merge gate. Two tentative tracks are never merged (their sigmas are too wide to tell
        neighbours apart); a tentative one next to a confirmed tree is folded into it."""
        if a.status is TrackStatus.TENTATIVE and b.status is TrackStatus.TENTATIVE:
            return False
        diff = a.x - b.x
        distance = math.hypot(diff[0], diff[1])
        radii_m = max(a.x[2] + b.x[2], 0.0) / 200.0
        if distance > min(self.config.merge_max_distance_m, radii_m):
            return False
        cov = a.p_random + b.p_random + a.s_systematic + b.s_systematic
        return float(diff @ np.linalg.solve(cov, diff)) <= self.merge_d2

    def _merge(self, candidates: list[int], touched: set[int]) -> set[int]:
        """Merge duplicate tracks around the touched ones; returns confirmed ids merged away."""
        removed: set[int] = set()
        for track_id in candidates:
            track = self._tracks.get(track_id)
            if track is None:
                continue
            for other_id in self._grid.near(track.x[0], track.x[1]):
                if other_id == track_id or other_id not in self._tracks:
                    continue
                other = self._tracks[other_id]
                if not self._consistent(track, other):
                    continue
                keep, gone = (track, other) if track_id < other_id else (other, track)
                if gone.status is TrackStatus.CONFIRMED:
                    removed.add(gone.track_id)
                keep.absorb(gone, self.config)
                self._remove(gone.track_id)
                self._grid.put(keep.track_id, keep.x[0], keep.x[1])
                touched.discard(gone.track_id)
                touched.add(keep.track_id)
                if gone is track:
                    break
                track = keep
        return removed

    def _remove(self, track_id: int) -> None:
        del self._tracks[track_id]
        self._drift.forget(track_id)
        self._tentative.discard(track_id)
        self._grid.remove(track_id)
        self._removed.add(track_id)
        self._dirty.discard(track_id)

    def _drop_expired(self) -> None:
        if self.clock_ns is None:
            return
        for track_id in [i for i in sorted(self._tentative)
                         if self._tracks[i].expired(self.clock_ns, self.config)]:
            self._remove(track_id)

    # -- output ---------------------------------------------------------------------------------
    def _drift_tracks(self, since_ns: int | None = None) -> list[Track]:
        """The confirmed tracks with drift moments (seen since ``since_ns``), in id order."""
        return [t for i in sorted(self._tracks) if (t := self._tracks[i]).drift is not None
                and t.status is TrackStatus.CONFIRMED
                and (since_ns is None or t.last_seen_ns >= since_ns)]

    def gnss_bias_tau_s(self) -> float:
        """The GNSS bias's correlation time (s) read from the confirmed trees' scatter
        (:func:`edge.fusion.drift.map_tau_s`, read at :meth:`scatter_yaw`); inf when no tree
        tells (then K = 1)."""
        return self._drift.tau_s(self._drift_tracks(), self.scatter_yaw())

    @property
    def drift_checked(self) -> int:
        """Batches fused with the GNSS bias the trees show (``config.drift_check``)."""
        return self._drift.batches_shown

    def shown_bias_var(self) -> float | None:
        """The per-axis GNSS-bias variance (m^2) that the confirmed trees seen in the last
        minute show, at ``config.gate_tau_prior_s`` (edge.fusion.drift_check); None where too
        few tell."""
        if self.clock_ns is None:
            return None
        recent = self._drift_tracks(self.clock_ns - RECENT_NS)
        return self._drift.bias_var(recent, self._drift.scatter_yaw(
            recent, self.heading_applied, self.stated_gnss_var))

    def scatter_yaw(self, yaw_rad: float | None = None) -> float:
        """The heading correction (rad) the trees' scatter is read at
        (edge.fusion.drift_check.DriftStats.scatter_yaw over the confirmed trees seen in the
        last minute): ``yaw_rad`` (None: :attr:`heading_applied`) where it is what brings them
        within the receiver's stated sigma, else 0."""
        yaw = self.heading_applied if yaw_rad is None else yaw_rad
        if not yaw or self.clock_ns is None:
            return 0.0
        return self._drift.scatter_yaw(self._drift_tracks(self.clock_ns - RECENT_NS), yaw,
                                       self.stated_gnss_var)

    def shadowed(self) -> list[int]:
        """Ids of confirmed tracks not reported: each lies inside the stem of a confirmed
        track with more observations (ties: the lower id wins), or has such a track inside
        its own; with ``config.shadow_overlap`` also when it lies on the rim of such a stem
        within what the GNSS drift between the two tracks' scans explains
        (:func:`edge.fusion.overlap.shadow`): partial arcs of a thick stem seen in a few
        scans whose GNSS error the stem's average over its pass does not share. A small stem
        touching a thick one, seen in the same scans, shares their GNSS error: a tree."""
        confirmed = {t.track_id: t for t in self.tracks() if t.status is TrackStatus.CONFIRMED}
        tau = self.gnss_bias_tau_s() if self.config.shadow_overlap else math.inf
        return shadowed_ids(confirmed, self._grid.near, tau, self.overlap_d2,
                            self.config.shadow_overlap)

    def reported(self) -> list[Track]:
        """The tracks the inventory reports: confirmed and not :meth:`shadowed`, in id order."""
        hidden = set(self.shadowed())
        return [t for t in self.tracks()
                if t.status is TrackStatus.CONFIRMED and t.track_id not in hidden]

    def heading_correction(self, reported: list[Track] | None = None) -> HeadingEstimate | None:
        """What :meth:`trees` takes off: the heading bias the :meth:`reported` trees show where
        it is significant (edge.fusion.heading_check.correction_of, against
        :attr:`heading_sigma_deg`); None without ``config.heading_correction``."""
        if not self.config.heading_correction:
            return None
        return correction_of(self.reported() if reported is None else reported,
                             self.heading_sigma_deg)

    def view(self, reported: list[Track]) -> MapView:
        """What the ``reported`` trees tell each one's report: :meth:`gnss_bias_tau_s`,
        :meth:`heading_correction`, their ovality prior (edge.fusion.ovality.map_prior, with
        ``ovality_fit``), :meth:`shown_bias_var` (with ``drift_check``) and the
        :meth:`scatter_yaw` of the heading correction."""
        c, sums = self.config, [t.ovality for t in reported if t.ovality is not None]
        heading = self.heading_correction(reported)
        return MapView(self.gnss_bias_tau_s(), heading,
                       map_prior(sums, c.ovality_scale) if c.ovality_fit else MODEL_PRIOR,
                       self.shown_bias_var() if c.drift_check else None,
                       self.scatter_yaw(0.0 if heading is None else heading.yaw_rad))

    def trees(self) -> list[TreeEstimate]:
        """The reported trees (confirmed, not :meth:`shadowed`), in id order, as :meth:`view`."""
        view = self.view(reported := self.reported())
        return [t.estimate(self.config, view) for t in reported]

    def __len__(self) -> int:
        """The number of reported trees (as :meth:`trees` gives)."""
        return len(self.reported())
