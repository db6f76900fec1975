"""What a map's confirmed trees say about the GNSS bias, and the drift check that acts on it.

The trees tell two things (edge.fusion.drift): the bias's correlation time
(:meth:`DriftStats.tau_s`, read with the receiver's sigma) and, whatever that sigma says, the
bias's size that makes their readings scatter as they do (:meth:`DriftStats.bias_var`, at an
assumed correlation time: a pass shows the drift's rate, sigma^2 / tau, not its size), both
read with the map's heading correction taken off the readings where that is what makes them
agree with the receiver (:meth:`DriftStats.scatter_yaw`: a heading bias moves a stem's
readings as the vehicle passes, which is no GNSS drift). Where
the trees seen lately show a bias over ``UNDERSTATED_FACTOR`` times the receiver's sigma (a
receiver that says RTK fixed while it drifts by decimetres), :meth:`DriftStats.as_shown` fuses
a batch with the bias they show: the readings' systematic position covariance and the batch's
GNSS-bias covariance get the difference, so the gates widen and the floors take it in, exactly
as if the receiver had stated it. Both readings are cached per track by its observation count.

Positions in site ENU metres, variances in m^2, times int64 ns.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from edge.fusion.drift import UNDERSTATED_FACTOR, map_tau_s, shown_bias_var
from edge.fusion.track import Track
from edge.measure.types import StemObservation

log = logging.getLogger(__name__)

#: the trees the drift check reads: those seen within this time of the newest reading (ns)
RECENT_NS = 60_000_000_000


class DriftStats:
    """Per-track cache of (observations, own tau, informative, drift variance at
    ``tau_prior_s``) for tracks with drift moments (edge.fusion.drift.DriftMoments), each read
    at a heading correction ``yaw_rad`` (rad, edge.fusion.heading_check; the last two a track
    was read at are kept), and the count of batches fused with the bias the trees show
    (:meth:`as_shown`)."""

    def __init__(self, tau_prior_s: float) -> None:
        self.tau_prior_s = tau_prior_s
        self._cache: dict[int, dict[float, tuple[int, float, bool, float | None]]] = {}
        self.batches_shown = 0

    def clear(self) -> None:
        self._cache.clear()

    def forget(self, track_id: int) -> None:
        self._cache.pop(track_id, None)

    def _stats(self, track: Track, yaw_rad: float) -> tuple[int, float, bool, float | None]:
        by_yaw = self._cache.setdefault(track.track_id, {})
        cached = by_yaw.get(yaw_rad)
        if cached is None or cached[0] != track.n_obs:
            d, h = track.drift, track.history
            assert d is not None
            cached = (track.n_obs, map_tau_s([(d, h.t_ns, h.counts)], yaw_rad), d.informative(),
                      d.drift_variance(h.t_ns, self.tau_prior_s, h.counts, yaw_rad))
            by_yaw.pop(yaw_rad, None)
            if len(by_yaw) >= 2:
                del by_yaw[next(iter(by_yaw))]
            by_yaw[yaw_rad] = cached
        return cached

    def tau_s(self, tracks: Sequence[Track], yaw_rad: float = 0.0) -> float:
        """The bias's correlation time (s): the median of the informative tracks' own
        (edge.fusion.drift.map_tau_s); inf with none."""
        taus = [s[1] for s in (self._stats(t, yaw_rad) for t in tracks) if s[2]]
        return float(np.median(np.array(taus))) if taus else math.inf

    def bias_var(self, tracks: Sequence[Track], yaw_rad: float = 0.0) -> float | None:
        """The per-axis bias variance (m^2) the tracks show (edge.fusion.drift.shown_bias_var);
        None where too few tell."""
        return shown_bias_var([self._stats(t, yaw_rad)[3] for t in tracks])

    def scatter_yaw(self, tracks: Sequence[Track], yaw_rad: float,
                    stated_var: float | None) -> float:
        """The heading correction (rad) to read the tracks' scatter at: ``yaw_rad`` where it is
        what makes them agree with the receiver's per-axis GNSS-bias variance ``stated_var``
        (m^2): as fused they show a bias over UNDERSTATED_FACTOR times its sigma, with the
        correction taken off all their readings one within it. Else 0 (as fused): on a straight
        pass a GNSS drift turns the readings as a heading bias does, and a correction read from
        drifting trees would take some of the drift with it."""
        if not yaw_rad or stated_var is None:
            return 0.0
        limit = UNDERSTATED_FACTOR**2 * stated_var
        as_fused, corrected = self.bias_var(tracks), self.bias_var(tracks, yaw_rad)
        explained = (as_fused is not None and as_fused > limit and corrected is not None
                     and corrected <= limit)
        return yaw_rad if explained else 0.0

    def as_shown(
        self, observations: Sequence[StemObservation], gnss_bias_cov_en: np.ndarray,
        shown_var: float | None,
    ) -> tuple[Sequence[StemObservation], np.ndarray]:
        """A batch and its (2, 2) GNSS-bias covariance, with the bias the trees show
        (``shown_var`` per axis, m^2) where it exceeds UNDERSTATED_FACTOR^2 times the stated
        one's per-axis variance: the difference added, isotropic, to both (counted in
        ``batches_shown``; the first such batch logged as a warning)."""
        stated = float(np.trace(gnss_bias_cov_en)) / 2.0
        if shown_var is None or shown_var <= UNDERSTATED_FACTOR**2 * stated:
            return observations, gnss_bias_cov_en
        if not self.batches_shown:
            log.warning("the trees show a GNSS bias of %.3f m per axis against the %.3f m of "
                        "the pose: fusing with theirs ([fusion] drift_check; on a straight "
                        "pass a heading bias moves the readings alike: see report.json "
                        "heading_check)", math.sqrt(shown_var), math.sqrt(stated))
        self.batches_shown += 1
        add = (shown_var - stated) * np.eye(2)
        shown = [replace(o, cov_en_systematic=np.asarray(o.cov_en_systematic) + add)
                 for o in observations]
        return shown, gnss_bias_cov_en + add
