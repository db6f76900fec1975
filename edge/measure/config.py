"""Settings of the breast-height stem measurement (edge.measure); defaults in code.

Units: metres, radians, centimetres for DBH. The lead maps these onto the TOML config later.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MeasureConfig"]


@dataclass(frozen=True)
class MeasureConfig:
    """Every tunable of measure_stem, with physically motivated defaults.

    Heights are above the local ground (m). Angles in radians. Fractions are of the DBH.
    """

    # --- breast-height band and neighbouring slices ---
    breast_height_m: float = 1.3
    band_half_width_m: float = 0.10  # primary band 1.3 +/- this
    max_band_half_width_m: float = 0.30  # widened (in 0.05 m steps) until min_band_points are in
    slice_low_m: float = 1.0  # neighbouring slices cover [slice_low, slice_high]
    slice_high_m: float = 1.6
    slice_height_m: float = 0.2
    min_band_points: int = 8
    min_slice_points: int = 6
    # --- local ground ---
    ground_inner_margin_m: float = 0.10  # annulus starts this far outside the rough stem radius
    ground_outer_radius_m: float = 1.5  # ... and ends this far from the rough stem centre
    ground_min_points: int = 3
    ground_quantile: float = 0.10  # low quantile of the annulus heights taken as ground
    # the ground map's height 1-sigma under a stem (the ground_z the finder hands over): this
    # out to ground_sigma_onset_m of range, growing e-fold every ground_sigma_efold_m beyond
    # (edge.measure.uncertainty, "ground")
    ground_sigma_m: float = 0.15
    ground_sigma_onset_m: float = 10.0
    ground_sigma_efold_m: float = 8.0
    # --- stem points: largest cluster linked within max(eps, sigmas x range sigma) ---
    cluster_eps_m: float = 0.10
    cluster_eps_sigmas: float = 3.0
    # --- circle fit ---
    algebraic: str = "taubin"  # "kasa" | "pratt" | "taubin" initialisation
    robust_loss: str = "soft_l1"  # scipy least_squares loss ("linear" for plain LS)
    f_scale_sigmas: float = 2.0  # robust loss scale = this x the per-point noise sigma
    lean_prior_sigma: float = 0.10  # prior on the stem lean dx/dz, dy/dz (about 6 degrees)
    inlier_sigmas: float = 3.0  # points within this many sigmas of the circle are inliers
    # --- extreme points ---
    # the beam footprint, full width (exit_width + divergence x range): a return fires while the
    # footprint clips the stem, so silhouettes are widened and edge samples are off the surface
    beam_divergence_rad: float = 0.003  # VLP-16 datasheet horizontal divergence (full angle)
    beam_exit_width_m: float = 0.0127  # VLP-16 datasheet beam width at the exit window
    # the expected share of the footprint's half-width w by which a silhouette edge is widened:
    # anywhere in [0, w] (the stem's echo must beat the background's; a sensor calibration, see
    # edge.measure.extreme), 0.5 the midpoint (the least worst case for an unknown background)
    footprint_widening: float = 0.5
    ring_gap_rad: float = 0.0044  # elevation gap (0.25 deg) that separates two rings
    ring_margin_m: float = 0.3  # rings are taken whole: points this far beyond the slice range
    # --- quality gates ---
    min_points: int = 8
    min_arc_deg: float = 45.0
    min_sectors: int = 3  # sectors of sector_deg seen from the centre that hold an inlier
    sector_deg: float = 15.0
    inner_circle_frac: float = 0.6  # no inlier may lie deeper than this x radius inside
    inner_circle_max_frac_points: float = 0.1  # ... beyond this fraction of points
    min_dbh_cm: float = 4.0
    max_dbh_cm: float = 150.0
    slice_alpha: float = 0.001  # slice agreement chi-square false-rejection probability
    # --- reconciliation ---
    reconcile_rule: str = "chi2"  # "chi2" (default) | "paper"
    reconcile_alpha: float = 0.01  # chi-square gate false-rejection probability
    # the readings a tree's fused DBH averages: the candidates are weighted by their systematic
    # variance plus their random variance / this (1: the single reading's weights). A tree fuses
    # 40-150 readings, over which the random parts average out and the systematic ones (the
    # beam footprint's widening, the outline, a short arc's radius bias) do not; values under 1
    # count as 1. The "chi2" rule only: the paper's rule keeps its own weights
    reconcile_scans: float = 20.0
    # a circle fit's radius on a short arc runs high by about this x cov_rr / R (second order:
    # R is 1 / curvature); the circle candidates take it off (edge.measure.candidates). 1.5:
    # what leaves noisy synthetic arcs of 60-150 deg unbiased (1.0-2.0 by arc; 0: off)
    short_arc_debias: float = 1.5
    scale_by_disagreement: bool = True  # inflate by the PDG scale factor sqrt(chi2 / dof) > 1
    # --- uncertainty model (documented in edge.measure.uncertainty) ---
    # prior rms relative amplitudes of the harmonics k = 2..5 of real stem sections (ovality,
    # lobes); see edge.measure.uncertainty
    shape_harmonic_rms: tuple[float, float, float, float] = (0.05, 0.015, 0.015, 0.01)
    taper_cm_per_m: float = 1.0  # stem taper, DBH cm per m of height
    seg_dbh_gain: float = 0.5  # sigma_DBH = gain x seg_uncertainty x DBH
    seg_pos_gain: float = 0.25  # sigma_pos = gain x seg_uncertainty x DBH
    clutter_dbh_rel: float = 0.1  # DBH 1-sigma / DBH of a stem split out of foliage (cluttered)
    # --- residual correction (edge.measure.correction; models/residual/README.md) ---
    correction_enabled: bool = False  # off: the uncorrected estimate, no "correction" term
    correction_model: str = ""  # ONNX file; "" = the repository's models/residual/residual.onnx
    # --- evaluation ---
    # also fit the residual-learning paper's uncorrected baseline on the band's points (Kasa,
    # then plain least-squares Levenberg-Marquardt: no robust loss, weights, lean or edge
    # offsets) into features["plain_circle_dbh_cm"]; off in the pipeline (one more fit)
    baseline_features: bool = False
