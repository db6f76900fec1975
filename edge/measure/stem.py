"""measure_stem: one stem candidate's points -> a breast-height observation with its budget.

Steps: local ground -> breast-height band (and neighbouring slices) -> algebraic + robust
geometric circle fit -> quality gates -> extreme-points and slices candidates -> reconciliation
(chi-square gate by default) -> per-stage uncertainty budget -> optional residual correction.
Frames: site ENU metres; DBH in cm; every sigma is 1-sigma.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from edge.measure import uncertainty as unc
from edge.measure.arrays import group_medians
from edge.measure.candidates import candidate_covariance, circle_candidate, extreme_candidate
from edge.measure.circle import (
    CircleFit,
    behind_circle,
    circle_residuals,
    fit_robust,
    plain_circle_fit,
)
from edge.measure.cluster import main_cluster
from edge.measure.config import MeasureConfig
from edge.measure.correction import Corrector, corrector_for
from edge.measure.errors import MeasureError
from edge.measure.extreme import edge_samples, extreme_points_diameter, ring_labels
from edge.measure.gates import (
    arc_coverage,
    arc_degrees,
    inner_circle,
    radius_plausibility,
    sector_occupancy,
    slice_agreement,
    too_few_points,
)
from edge.measure.ground import local_ground
from edge.measure.occlusion import ring_occluders
from edge.measure.reconcile import reconcile
from edge.measure.slices import Band, breast_height_band, neighbour_slices
from edge.measure.types import Rejection, StemObservation, StemPoints

__all__ = ["MeasureConfig", "measure_stem"]

log = logging.getLogger(__name__)


def _fit(xy, z, z_ref, sensor_xy, points: StemPoints, cfg: MeasureConfig,
         init: tuple[float, float, float] | None = None, offsets=None, extra=None,
         groups=None, max_fits: int = 3) -> CircleFit:
    """fit_robust with the measurement's settings, its lean prior centred on the finder's lean
    (``points.lean``): the points are fitted moved onto that lean's upright axis (a translation
    of the lean parameters, residuals and covariance unchanged), the lean put back after."""
    lean0 = np.asarray(points.lean, dtype=np.float64)
    if lean0.any():
        xy = xy - (z - z_ref)[:, None] * lean0
    fit, _ = fit_robust(
        xy, z, z_ref, sensor_xy, range_sigma_m=points.range_sigma_m,
        angle_sigma_rad=points.angle_sigma_rad, beam_divergence_rad=cfg.beam_divergence_rad,
        loss=cfg.robust_loss, f_scale_sigmas=cfg.f_scale_sigmas,
        lean_prior_sigma=cfg.lean_prior_sigma, inlier_sigmas=cfg.inlier_sigmas,
        algebraic=cfg.algebraic, init=init, offsets=offsets, extra_sigma=extra, groups=groups,
        max_fits=max_fits, inliers=False,
    )
    if lean0.any():
        fit = replace(fit, params=fit.params + np.concatenate([np.zeros(3), lean0]))
    return fit


def measure_stem(
    points: StemPoints, config: MeasureConfig | None = None, corrector: Corrector | None = None
) -> StemObservation | Rejection:
    """Measure one stem at breast height from one scan's candidate points.

    Returns a StemObservation (position at 1.3 m above the local ground, DBH cm, both with their
    random and systematic uncertainty and the per-stage budget) or a Rejection naming the gate
    that failed (see edge.measure.gates). Raises MeasureError only for malformed arrays (and
    CorrectionModelError for an unusable residual model). ``corrector`` None: the one the config
    asks for (correction_enabled, correction_model; edge.measure.correction).
    """
    cfg = config or MeasureConfig()
    xyz, sensor, sweep = points.finite_arrays()
    if (reason := too_few_points(len(xyz), cfg.min_points)) is not None:
        return Rejection(reason, f"{len(xyz)} finite points in the candidate")
    xy_all, sxy_all = xyz[:, :2], sensor[:, :2]

    # --- local ground ------------------------------------------------------------------------
    if points.ground_z is not None:
        # the map's ground: its sigma is a range prior, set with the budget below
        ground_z, ground_sigma, ground_measured = float(points.ground_z), None, False
    else:
        centre0 = np.median(xy_all, axis=0)
        r0 = float(np.clip(np.median(np.linalg.norm(xy_all - centre0, axis=1)), 0.05, 0.5))
        est = local_ground(
            xyz, centre0, 2 * r0, inner_margin_m=cfg.ground_inner_margin_m,
            outer_radius_m=cfg.ground_outer_radius_m, quantile=cfg.ground_quantile,
            min_points=cfg.ground_min_points,
        )
        if est is None:
            return Rejection("no_ground", "no ground_z given and no ground points around the stem")
        ground_z, ground_sigma, ground_measured = est.z, est.sigma_m, True
    height = xyz[:, 2] - ground_z
    z_ref = ground_z + cfg.breast_height_m

    # --- breast-height band and circle fit -----------------------------------------------------
    band = breast_height_band(
        height, breast_height_m=cfg.breast_height_m, half_width_m=cfg.band_half_width_m,
        max_half_width_m=cfg.max_band_half_width_m, min_points=cfg.min_band_points,
    )
    if (reason := too_few_points(band.n, cfg.min_band_points)) is not None:
        detail = f"{band.n} points in the band {band.low_m:.2f}-{band.high_m:.2f} m"
        return Rejection(reason, detail)
    # the stem's own points: the largest connected cluster in the slice range
    in_range = (height >= min(cfg.slice_low_m, band.low_m) - cfg.ring_margin_m) & (
        height <= max(cfg.slice_high_m, band.high_m) + cfg.ring_margin_m)
    eps = max(cfg.cluster_eps_m, cfg.cluster_eps_sigmas * points.range_sigma_m)
    own = np.zeros(len(xyz), dtype=bool)
    own[np.flatnonzero(in_range)[main_cluster(xy_all[in_range], eps)]] = True
    band = Band(band.mask & own, band.low_m, band.high_m)
    if (reason := too_few_points(band.n, cfg.min_band_points)) is not None:
        return Rejection(reason, f"{band.n} points in the band's main cluster")
    # rings are per (sweep, laser): each sweep of a window sees the stem from its own position
    rings = ring_labels(xyz, sensor, cfg.ring_gap_rad, sweep)
    init, n_hidden = None, 0
    while True:
        # edge samples (a footprint clipping a ring's silhouette) lie off the surface, outward:
        # the fits take their offsets, sigmas and silhouette sides' common errors (edge_samples)
        off_all, ext_all, grp_all = edge_samples(
            xy_all, sxy_all, rings, own, exit_width_m=cfg.beam_exit_width_m,
            divergence_rad=cfg.beam_divergence_rad, widening=cfg.footprint_widening)
        surf = band.mask  # all band points: edge samples enter with their offsets and sigmas
        bxy, bz = xy_all[surf], xyz[surf, 2]
        try:
            fit = _fit(bxy, bz, z_ref, sxy_all[surf], points, cfg, init=init,
                       offsets=off_all[surf], extra=ext_all[surf], groups=grp_all[surf])
        except MeasureError as exc:
            return Rejection("fit_failed", str(exc))
        tol = cfg.inlier_sigmas * max(fit.residual_rms_m, fit.nominal_rms_m)
        if init is not None:  # the refit without the hidden points
            break
        # no echo comes from an opaque stem's far side: points there are clutter (foliage
        # around the stem, a neighbour behind it), left out and the fit redone from this one
        hidden = own & behind_circle(fit, xy_all, xyz[:, 2], sxy_all, tol)
        if not hidden.any():
            break
        n_hidden = int(np.count_nonzero(hidden))
        own &= ~hidden
        band = Band(band.mask & own, band.low_m, band.high_m)
        if (reason := too_few_points(band.n, cfg.min_band_points)) is not None:
            return Rejection(reason, f"{band.n} points in the band in front of the stem")
        init = tuple(fit.params[:3])
    resid_all = circle_residuals(fit, xy_all, xyz[:, 2])
    inl = np.abs(resid_all[surf]) < tol
    ixy = bxy[inl]
    arc = arc_degrees(ixy, fit.centre)
    for reason in (
        too_few_points(int(inl.sum()), cfg.min_points),
        arc_coverage(arc, cfg.min_arc_deg),
        sector_occupancy(ixy, fit.centre, cfg.sector_deg, cfg.min_sectors),
        inner_circle(bxy, fit.centre, fit.radius, cfg.inner_circle_frac,
                     cfg.inner_circle_max_frac_points),
    ):
        if reason is not None:
            return Rejection(reason, f"circle r={fit.radius:.3f} m, arc {arc:.0f} deg")
    candidates = [circle_candidate("circle", fit, points.range_sigma_m, cfg.short_arc_debias)]

    # --- neighbouring slices: agreement gate and the "slices" candidate ------------------------
    sl_range = (height >= cfg.slice_low_m) & (height < cfg.slice_high_m)
    near_fit = own & (np.abs(resid_all) < tol)
    stem_pts = sl_range & near_fit
    start = tuple(fit.params[:3])
    lean = fit.params[3:5]
    sl_dbh, sl_sig = [], []
    for sl in neighbour_slices(height, low_m=cfg.slice_low_m, high_m=cfg.slice_high_m,
                               slice_height_m=cfg.slice_height_m):
        m = sl.mask & stem_pts
        if m.sum() < cfg.min_slice_points:
            continue
        try:
            # no groups: a slice's DBH sigma takes cov / cov_nominal only, never cov_common
            # started from the band's circle moved up or down its leaning axis to the slice
            rise = sl.centre_m - cfg.breast_height_m
            f = _fit(xy_all[m], xyz[m, 2], ground_z + sl.centre_m, sxy_all[m], points, cfg,
                     init=(start[0] + lean[0] * rise, start[1] + lean[1] * rise, start[2]),
                     offsets=off_all[m], extra=ext_all[m], max_fits=1)
        except MeasureError:
            continue
        sl_dbh.append(200 * f.radius)
        sl_sig.append(200 * np.sqrt(max(f.cov[2, 2], f.cov_nominal[2, 2])))
    if (reason := slice_agreement(np.array(sl_dbh), np.array(sl_sig), cfg.slice_alpha)):
        return Rejection(reason, f"slice DBHs {np.round(sl_dbh, 1).tolist()} cm")
    outside = stem_pts & ~band.mask
    if outside.sum() >= cfg.min_band_points:
        try:
            f = _fit(xy_all[outside], xyz[outside, 2], z_ref, sxy_all[outside], points, cfg,
                     init=start, offsets=off_all[outside], extra=ext_all[outside],
                     groups=grp_all[outside], max_fits=1)
            if 0.5 * cfg.min_dbh_cm < 200 * f.radius < 2 * cfg.max_dbh_cm:
                candidates.append(
                    circle_candidate("slices", f, points.range_sigma_m, cfg.short_arc_debias))
        except MeasureError:
            pass

    # --- extreme points ----------------------------------------------------------------------
    # whole rings whose median height is in the slice range (a ring's sides lie higher or lower
    # than its front, so cutting by height would narrow its silhouette)
    ring_pts = near_fit.copy()
    ids, med_h = group_medians(rings, height)
    ok_ids = ids[(med_h >= cfg.slice_low_m) & (med_h < cfg.slice_high_m)]
    ok_ring = np.zeros(int(rings.max()) + 1, dtype=bool)  # rings are labelled 0..K-1
    ok_ring[ok_ids] = True
    ring_pts &= ok_ring[rings]
    occ_xy, occ_ring = ring_occluders(xy_all[in_range & ~own], rings, xyz, sensor, sweep,
                                      points.occluders, cfg.ring_gap_rad)
    try:
        ext = extreme_points_diameter(
            xy_all[ring_pts], sxy_all[ring_pts], rings[ring_pts], fit.centre,
            range_sigma_m=points.range_sigma_m, angle_sigma_rad=points.angle_sigma_rad,
            beam_divergence_rad=cfg.beam_divergence_rad,
            beam_exit_width_m=cfg.beam_exit_width_m,
            occluder_xy=occ_xy, occluder_ring=occ_ring,
            n_sweeps=len(set(sweep[ring_pts].tolist())),
            widening=cfg.footprint_widening,
        )
        candidates.append(extreme_candidate(ext))
    except MeasureError:
        ext = None

    # --- reconciliation ----------------------------------------------------------------------
    names = [c.name for c in candidates]
    dbh = np.array([c.dbh_cm for c in candidates])
    joint = candidate_covariance(candidates, arc, cfg.shape_harmonic_rms, cfg.reconcile_scans)
    c_outline, c_shape, c_noise, kinds = joint.outline, joint.shape, joint.noise, joint.extreme
    rec = reconcile(names, dbh, c_noise + c_shape, rule=cfg.reconcile_rule,
                    alpha=cfg.reconcile_alpha, weight_var=joint.weight_var)
    idx = [names.index(n) for n in rec.used]
    w = np.array([rec.weights[n] for n in rec.used])
    used = [candidates[i] for i in idx]
    dbh_cm = rec.value
    if (reason := radius_plausibility(dbh_cm, cfg.min_dbh_cm, cfg.max_dbh_cm)) is not None:
        return Rejection(reason, f"DBH {dbh_cm:.1f} cm")
    centre = np.sum([wi * c.centre for wi, c in zip(w, used, strict=True)], axis=0)

    # --- budget --------------------------------------------------------------------------------
    sensor_c = sensor[band.mask].mean(axis=0)
    view = centre - sensor_c[:2]
    range_m = float(np.linalg.norm(view))
    view = view / max(range_m, 1e-9)
    var = {s: 0.0 for s in unc.STAGES}
    cov = {s: np.zeros((2, 2)) for s in unc.STAGES}
    # noise parts with the same correlation structure as in the reconciliation
    corr = np.where(kinds[:, None] != kinds[None, :], 1.0, 0.0)[np.ix_(idx, idx)] + np.eye(len(idx))
    s_lidar = np.sqrt([c.var_lidar for c in used])
    s_fit = np.sqrt([c.var_fit for c in used])
    s_edge_u = np.sqrt([c.var_edge for c in used])
    circ_u = np.array([c.kind != "extreme" for c in used])
    corr_edge = np.where(circ_u[:, None] & circ_u[None, :], 1.0, corr)
    v_edge = float((w * s_edge_u) @ corr_edge @ (w * s_edge_u))
    var["lidar"] = float((w * s_lidar) @ corr @ (w * s_lidar)) + (1 - unc.FOOTPRINT_COMMON) * v_edge
    var["footprint"] = unc.FOOTPRINT_COMMON * v_edge
    var["fit"] = float((w * s_fit) @ corr @ (w * s_fit))
    shape_sub = c_shape[np.ix_(idx, idx)]
    var["shape"] = float(w @ shape_sub @ w)
    outline_var = np.einsum("i,kij,j->k", w, c_outline[:, idx][:, :, idx], w)
    # candidates that agree less well than their sigmas say are evidence of a model discrepancy
    # beyond the prior (PDG scale factor S^2 = chi2 / dof where > 1). S^2 scales the whole
    # combination's covariance w^T (C_noise + C_shape) w, so its excess is shared the same way:
    # the noise share on "fit" (random: another scan's noise is another draw), the shape share on
    # "shape" (systematic). Booking it all on "shape" made a noisy single sweep's chance
    # disagreement a floor that fusion never averages down (over-coverage under RTK float,
    # where sweeps are measured one by one).
    if cfg.scale_by_disagreement and rec.dof >= 1 and rec.chi2 > rec.dof:
        excess = rec.chi2 / rec.dof - 1
        noise_sub = c_noise[np.ix_(idx, idx)]
        v_noise, v_shape = float(w @ noise_sub @ w), float(w @ shape_sub @ w)
        share = v_noise / max(v_noise + v_shape, 1e-12)
        var["fit"] += excess * share * rec.sigma**2
        var["shape"] += excess * (1 - share) * rec.sigma**2
    # correlated pairs bounded by (C_i + C_j) / 2 (S_i S_j + S_j S_i <= C_i + C_j)
    for stage, attr in (("lidar", "cov_lidar"), ("fit", "cov_fit")):
        cov[stage] = sum(
            w[a] * w[b] * corr[a, b] * 0.5 * (getattr(used[a], attr) + getattr(used[b], attr))
            for a in range(len(used)) for b in range(len(used))
        ) + np.zeros((2, 2))
    s_shape_m = np.sqrt(var["shape"]) / 200.0  # radius error moves the centre along the view
    cov["shape"] = unc.view_cov(view, s_shape_m, 0.5 * s_shape_m)
    cov["extrinsic"], s_ext = unc.extrinsic_terms(
        view, range_m, z_ref - float(sensor_c[2]), points.extrinsic_sigma_xyz_m,
        points.extrinsic_sigma_rpy_rad, cfg.taper_cm_per_m,
    )
    var["extrinsic"] = s_ext**2
    s_seg_d, s_seg_p = unc.segmentation_terms(points.seg_uncertainty, dbh_cm, cfg.seg_dbh_gain,
                                              cfg.seg_pos_gain)
    var["segmentation"] = s_seg_d**2
    cov["segmentation"] = s_seg_p**2 * np.eye(2)
    if points.cluttered:
        s_clutter = cfg.clutter_dbh_rel * dbh_cm
        var["clutter"] = s_clutter**2
        cov["clutter"] = unc.view_cov(view, s_clutter / 200.0, s_clutter / 400.0)
    pose_rand, pose_sys = unc.pose_terms(points.pose_cov_en, points.pose_bias_cov_en,
                                         points.heading_sigma_rad, view, range_m)
    cov["pose"] = pose_rand + pose_sys
    if ground_sigma is None:
        ground_sigma = unc.ground_map_sigma_m(range_m, cfg.ground_sigma_m,
                                              cfg.ground_sigma_onset_m, cfg.ground_sigma_efold_m)
    var["ground"], cov["ground"] = unc.ground_terms(ground_sigma, fit.params[3:5],
                                                    cfg.taper_cm_per_m)

    # --- features and correction ----------------------------------------------------------------
    by_name = {c.name: c.dbh_cm for c in candidates}
    features = {
        "arc_deg": arc,
        "n_points": float(len(xyz)),
        "n_band_points": float(band.n),
        "n_inliers": float(inl.sum()),
        "n_rings": float(ext.n_rings if ext else 0),
        "range_m": range_m,
        "view_azimuth_rad": float(np.arctan2(view[0], view[1])),
        "band_half_width_m": 0.5 * (band.high_m - band.low_m),
        "residual_rms_m": fit.residual_rms_m,
        "nominal_rms_m": fit.nominal_rms_m,
        "excess_residual_m": unc.excess_residual_m(fit.residual_rms_m, fit.nominal_rms_m,
                                                   fit.weights.sum() - 3),
        "lean_east": float(fit.params[3]),
        "lean_north": float(fit.params[4]),
        "circle_dbh_cm": by_name["circle"],
        "circle_fit_dbh_cm": 200 * fit.radius,  # the uncorrected fit: before the short-arc debias
        "extreme_dbh_cm": by_name.get("extreme", float("nan")),
        "slices_dbh_cm": by_name.get("slices", float("nan")),
        **{f"{c.name}_sigma_cm": float(np.sqrt(c_noise[i, i] + c_shape[i, i]))
           for i, c in enumerate(candidates)},
        "azimuth_step_rad": ext.azimuth_step_rad if ext else float("nan"),
        "half_width_rad": ext.half_width_rad if ext else float("nan"),
        "chi2": rec.chi2,
        "n_rejected_candidates": float(len(rec.rejected)),
        "ground_measured": float(ground_measured),
        "seg_uncertainty": float(points.seg_uncertainty),
        "cluttered": float(points.cluttered),
        "n_hidden": float(n_hidden),
        "detection_score": float(points.detection_score),
        "box_size_px": float("nan") if points.box_size_px is None else float(points.box_size_px),
        "uncorrected_dbh_cm": dbh_cm,
    }
    if cfg.baseline_features:
        try:
            features["plain_circle_dbh_cm"] = 200 * plain_circle_fit(bxy)[2]
        except MeasureError:
            features["plain_circle_dbh_cm"] = float("nan")
    if corrector is None:
        corrector = corrector_for(cfg.correction_enabled, cfg.correction_model)
    dbh_corr, s_corr = corrector.correct(dbh_cm, features)
    var["correction"] = float(s_corr) ** 2

    random_d = var["lidar"] + var["fit"] + var["segmentation"]
    sys_d = (var["footprint"] + var["clutter"] + var["shape"] + var["extrinsic"] + var["pose"]
             + var["ground"] + var["correction"])
    cov_random = cov["lidar"] + cov["fit"] + cov["segmentation"] + pose_rand
    cov_sys = cov["shape"] + cov["clutter"] + cov["extrinsic"] + cov["ground"] + pose_sys
    return StemObservation(
        t_ns=int(points.t_ns),
        east_m=float(centre[0]),
        north_m=float(centre[1]),
        cov_en_random=cov_random,
        cov_en_systematic=cov_sys,
        dbh_cm=float(dbh_corr),
        sigma_dbh_random_cm=float(np.sqrt(random_d)),
        sigma_dbh_systematic_cm=float(np.sqrt(sys_d)),
        ground_z=ground_z,
        n_points=len(xyz),
        arc_deg=arc,
        range_m=range_m,
        based_on="+".join(rec.used),
        budget={s: float(np.sqrt(var[s])) for s in unc.STAGES},
        position_budget={s: float(np.sqrt(max(cov[s].trace(), 0.0) / 2)) for s in unc.STAGES},
        features=features,
        source=points.source,
        view_azimuth_rad=features["view_azimuth_rad"],
        sigma_dbh_outline_cm=tuple(float(v) for v in np.sqrt(np.clip(outline_var, 0.0, None))),
    )
