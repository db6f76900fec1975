"""The ``[fusion]`` config section: association gates, lifecycle and filter settings.

Plain numbers, strings and Literals only, so :func:`edge.tomlconf.from_mapping` can build it from a
TOML table (the lead adds it to :class:`edge.config.EdgeConfig` as ``fusion``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from edge.errors import ConfigError

#: names of the DBH estimators a tree may report (see edge.fusion.temporal)
DbhFilterName = Literal["fusion", "mean", "median", "ema", "kalman_paper"]


@dataclass(frozen=True)
class FusionConfig:
    """How observations become trees.

    gate_probability: chi-square probability of the association gate on (east, north, dbh), 3 dof;
        0.9999 gives a squared Mahalanobis distance of 21.1 (stems are tens of cm apart, sigmas a
        few cm: a wide gate costs nothing and rarely splits a tree).
    search_radius_m: only tracks within this horizontal distance (m) of an observation are gated
        (a prefilter: the gate decides). 3 m by default: a GNSS that drifts by metres (single
        point, under canopy) moves a stem's readings over a metre from its track in a few
        seconds, and a 1 m radius split such stems into two or three trees; under RTK the gate
        is far narrower than either radius and nothing changes.
    confirm_hits: observations a tentative track needs to become a confirmed tree. 3 by
        default: a stem seen only briefly (occluded, or at the end of a drive) still counts;
        10 removes the rare RTK-float duplicate (at most 7 observations on simulated drives)
        at the cost of such stems.
    tentative_window_s: a tentative track not confirmed this many seconds (observation time)
        after its first observation is dropped.
    merge_probability: chi-square probability (3 dof) under which two tracks whose stem circles
        overlap are one tree (0.999: squared Mahalanobis distance 16.27).
    merge_max_distance_m: two tracks further apart than this (m) are never merged.
    process_sigma_pos_m: process noise of the static model, m per sqrt(second). 0 by default: a
        stem does not move, and any process noise turns the filter into a fading memory that
        follows a drifting GNSS bias instead of averaging it over the pass (edge.fusion.drift).
    process_sigma_dbh_cm: process noise of the static model on DBH, cm per sqrt(second).
    dbh_filter: which estimator gives a tree's reported DBH: "fusion" (the Kalman filter with the
        systematic floor, the default) or one of the paper's temporal filters.
    unit_id: the id of this unit (vehicle) in the inventory's ``units`` column.
    correlated_gate: gate a tentative track with the GNSS bias it shares with the observation
        taken off (edge.fusion.track.Track.innovation_systematic): under RTK float the bias is
        common to a stem's scans a moment apart, so confirmation needs readings that agree to
        within the noise and the other systematic parts, where both floors in full give a gate
        about 1 m wide that chains an undergrowth bush's scattered readings into a "stem". A
        confirmed tree keeps the full gate (its readings drift with the GNSS over a pass).
        False: the full gate for every track.
    gate_tau_prior_s: the GNSS bias's correlation time (s) that gate assumes while no confirmed
        tree has told the map its own (TreeMap.gnss_bias_tau_s is inf: at the start of a drive).
        An infinite one would take the whole bias as shared by readings a scan apart, so under a
        GNSS that drifts by metres (single point: about 14 cm in a tenth of a second) no tentative
        track was ever confirmed; 10 s (RTK float's) is on the wide side of the gate. The drift
        check below reads the bias's size at this correlation time too.
    shadow_overlap: also hide a confirmed track whose centre lies on the rim of the stem of a
        track with more observations, outside it by no more than their random errors and the
        GNSS drift between their scans explain (chi-square 1 dof at ``merge_probability``;
        edge.fusion.overlap.drift_offset_covariance): partial arcs of a thick stem put on its
        rim by the drift of their few scans. Without drift (RTK fixed: tau infinite) only the
        random errors are left, and the rule is the plain inside rule within a few mm.
    heading_correction: take the heading bias the trees' readings show off the reported trees
        where it is beyond what the rig's heading sigma covers (edge.fusion.heading_check;
        report.json ``heading_check`` gives it either way).
    scatter_floor: a tree's DBH systematic variance is at least its readings' spread beyond
        their random sigmas and the outline's view-to-view scatter
        (edge.fusion.track.Track.dbh_floor_var): readings that disagree from view to view more
        than the model says show an error it does not hold (foliage of tall undergrowth read as
        bark, an occluder, an outline the prior understates), and such an error need not
        average out over the pass. It changes sigmas only.
    position_scatter_floor: likewise a tree's systematic position variance (per axis) is at
        least its readings' spread beyond their random noise and what the GNSS bias can drift
        over their times (edge.fusion.track.Track.reported_floor): a spread the receiver's
        sigma cannot explain says that sigma is too small. Gating is left as it is.
    drift_check: where the trees seen lately scatter as a GNSS bias over
        edge.fusion.drift.UNDERSTATED_FACTOR times the receiver's sigma would (a receiver that
        says RTK fixed while it drifts by decimetres), fuse the readings with the bias the trees
        show instead (TreeMap.shown_bias_var): the gates widen and the floors take it in, so a
        stem's drifting readings stay one tree; trees fused before it took over report the
        share of that bias their readings lack (Track.reported_floor). False: the receiver's
        sigma is trusted.
    ovality_fit: report a tree's DBH as the mean over all view directions, its stem's ovality
        fitted from the trend of its readings with the direction they were seen from
        (edge.fusion.ovality), instead of the mean of its readings. False: the Kalman filter's
        DBH, the ovality a floor term.
    ovality_scale: with ``ovality_fit``, the fit's variance as its error where the stems'
        ovality spreads as the map's trees show (edge.fusion.ovality.map_prior: more oval than
        the outline model, or a shrub that hides a side from some directions), never less than
        the model's. False: the outline model's spread.
    """

    gate_probability: float = 0.9999
    search_radius_m: float = 3.0
    confirm_hits: int = 3
    tentative_window_s: float = 5.0
    merge_probability: float = 0.999
    merge_max_distance_m: float = 0.3
    process_sigma_pos_m: float = 0.0
    process_sigma_dbh_cm: float = 0.005
    dbh_filter: DbhFilterName = "fusion"
    unit_id: str = "local"
    correlated_gate: bool = True
    gate_tau_prior_s: float = 10.0
    shadow_overlap: bool = True
    heading_correction: bool = True
    scatter_floor: bool = True
    position_scatter_floor: bool = True
    drift_check: bool = True
    ovality_fit: bool = True
    ovality_scale: bool = True

    def __post_init__(self) -> None:
        for name in ("gate_probability", "merge_probability"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"fusion.{name} = {getattr(self, name)}: must be in (0, 1)")
        for name in ("search_radius_m", "tentative_window_s", "gate_tau_prior_s"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"fusion.{name} = {getattr(self, name)}: must be > 0")
        for name in ("merge_max_distance_m", "process_sigma_pos_m", "process_sigma_dbh_cm"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"fusion.{name} = {getattr(self, name)}: must be >= 0")
        if self.confirm_hits < 1:
            raise ConfigError(f"fusion.confirm_hits = {self.confirm_hits}: must be >= 1")
