"""The per-stage uncertainty budget of one stem observation, by linear propagation.

Stages (the names of StemObservation.budget / position_budget):
- lidar: range and beam-angle noise and azimuth quantisation propagated through each candidate
  (circle: sandwich covariance of the per-point sigmas; extreme: the silhouette-angle algebra).
- footprint: the beam footprint's widening of a stem's silhouette sides (edge samples off the
  surface, the extreme points' edges: a return fires while any part of the footprint clips the
  stem; DBH only, its share of the centre stays in lidar). The widening lies in [0, w] and is
  corrected by footprint_widening x w (MeasureConfig; the midpoint by default, see
  edge.measure.extreme); each reading books the largest variance a distribution on that
  interval can have, w^2 / 4, half of it systematic (FOOTPRINT_COMMON = 0.5) and half random:
  how much of the footprint has to clip the stem before the return fires is a matter of the
  sensor's detection threshold, the bark's reflectivity and the range, which a stem's readings
  share, and of the background behind each edge, which changes from one reading to the next.
  Booked all random it was averaged away over the 40-60 readings of a far stem (on eight
  simulated drives the fused DBH of stems 9-12 m from the path erred by 1.42x its sigma, 95 %
  coverage 0.74); with a uniform's w^2 / 12 common 1.20x (0.89); all of it common, with the
  outline averaged over the view directions (shape), 1.12x (0.91). With the readings' scatter
  floor of the fusion (2026-12-24) all of it common over-covered (21 drives within 15 m: 0.986,
  z rms 0.81; the four held-out drives 1.00), and half of it covers 0.95-0.97, also where the
  correction is off by half the footprint (README, "footprint's common share").
- fit: the residual scatter beyond that noise (mixed pixels, bark, clutter kept by the robust loss),
  i.e. s^2 (J^T J)^-1 minus the LiDAR part, clipped at zero; plus the noise share of the
  candidates' disagreement beyond their sigmas (the PDG scale factor, see shape).
- shape: model discrepancy of a circle for a real stem. A section r(phi) = R (1 + sum_k a_k
  cos(k (phi - phi_k))) has a tape DBH = girth / pi. Its caliper width from one side deviates from
  that linearly in a_k (Cauchy: the mean over directions is exact), and so does a circle fitted
  to an arc of A degrees; the second moments of both over view directions and their cross moment
  (SHAPE_CC, SHAPE_CX, SHAPE_XX, computed by shape_moment_tables()) give the covariance of the
  candidates' shape errors for prior rms amplitudes a_k of real stems (config; default 0.05
  ovality, i.e. diameter ratios around 1.1, and 0.015 / 0.015 / 0.01 for 3..5 lobes).
  That outline part is booked per harmonic as well (StemObservation.sigma_dbh_outline_cm,
  shape_rel_terms): harmonic k's error goes as cos(k (view - phi_k)) with the view direction, so
  the fusion averages it over the directions a stem was seen from (edge.fusion.floor) instead of
  taking it as one error common to every reading.
  Added to it: the evidence of the data, a coherent outline deviation of rms e (the residual rms
  beyond noise, significance-thresholded) moves a fitted circle's radius by about e; and the
  shape share of the candidates' disagreement beyond their sigmas (S^2 = chi2 / dof > 1 scales
  w^T (C_noise + C_shape) w: the excess is split between fit and shape in the proportion of
  those two parts). These stay common to every reading.
- ground: the ground height the breast height is measured from. From the ground map (the
  finder's ground_z) its 1-sigma is ground_sigma_m (0.15 m) out to ground_sigma_onset_m (10 m)
  of range, growing e-fold every ground_sigma_efold_m (8 m) beyond: a VLP-16 sees the ground
  beyond about 10 m only at grazing angles, past undergrowth that hides it, so cells seen from
  afar read too high. On 31 simulated drives (lean up to 15 deg, tall undergrowth) the readings'
  ground erred by 0.12-0.17 m rms at 3-9 m, 0.18-0.29 at 9-15 m, 0.31-0.44 at 15-21 m and
  0.55-0.86 at 21-27 m (the map's error by the reading's range, not its own scatter, which does
  not show a bias every scan of a cell shares). From the stem's own annulus (local_ground) the
  robust spread of its lowest points. It moves a leaning stem's breast-height centre by the
  lean (dx/dz of the fit) times that sigma, and the DBH by the taper times it. Systematic: a
  stem's readings share the map's cells (the fusion's floor weighs the nearer readings' smaller
  sigmas in as the filter weighs their readings).
- extrinsic: rig calibration: lever-arm sigmas and the yaw sigma times the stem's range across the
  line of sight, roll/pitch times the height difference; DBH only through the height error (taper).
- segmentation: sigma_DBH = seg_dbh_gain x (1 - IoU) x DBH and sigma_pos = seg_pos_gain x (1 -
  IoU) x DBH: an IoU of 1 - u for a mask across a stem of width W means edge errors with
  |d1| + |d2| = u W; the LiDAR selection and robust fit undo about half (gain 0.5 on DBH, 0.25 on
  the centre).
- clutter: a stem the LiDAR-only finder split out of a cluster too wide for a stem (foliage of
  undergrowth touching the bark, StemPoints.cluttered): the foliage in front of the bark that the
  split leaves with it reads as bark. sigma_DBH = clutter_dbh_rel x DBH (config, 0.1: on our
  simulated drives stems inside a tall shrub read +2.0 cm biased, MAE 3.0 cm, on 20-30 cm), the
  position along the line of sight by half that (the radius error), across by a quarter (as
  shape). Systematic: the same shrub stands in front of every reading; the fusion also weighs
  such readings down by it (edge.fusion.observation.filter_noise), so where the stem was found
  clear of the foliage too those readings count.
- pose: GNSS/IMU: pose_cov_en (its bias part systematic) and heading sigma x range across the line
  of sight (systematic: headings drift slowly); no DBH term (a rigid shift keeps the shape).
- correction: the Corrector's own sigma (0 for the identity).

Random between scans: lidar, fit, segmentation, the non-bias part of pose. Systematic (common to all
scans of a tree): footprint, clutter, shape, extrinsic, pose bias and heading, ground,
correction; shape's outline harmonics common to the scans from one view direction only.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SHAPE_ARCS_DEG",
    "SHAPE_CC",
    "SHAPE_CX",
    "SHAPE_XX",
    "STAGES",
    "excess_residual_m",
    "extrinsic_terms",
    "ground_map_sigma_m",
    "ground_terms",
    "pose_terms",
    "psd",
    "segmentation_terms",
    "shape_moment_tables",
    "shape_rel_terms",
    "view_cov",
]

#: the share of the footprint widening's variance common to a stem's readings (module doc)
FOOTPRINT_COMMON = 0.5

STAGES = ("lidar", "footprint", "extrinsic", "segmentation", "clutter", "pose", "ground", "fit",
          "shape", "correction")

#: the outline harmonics k of the shape prior (config shape_harmonic_rms) and of the tables' columns
SHAPE_HARMONICS = (2, 3, 4, 5)
SHAPE_ARCS_DEG = np.array([60, 90, 120, 150, 180, 240, 300, 360], float)
# Second moments over view directions, per unit relative amplitude of harmonic k = 2, 3, 4, 5
# (columns) and arc (rows), of the relative radius errors of a circle fitted to the visible arc
# (c) and of the half caliper width across the line of sight (x): E[c c], E[c x], E[x x].
# Computed by shape_moment_tables() (noise-free fits of harmonic outlines, 24 view directions).
SHAPE_CC = np.array([
    [3.854, 22.588, 60.253, 106.096],
    [3.148, 14.016, 24.23, 21.942],
    [2.361, 6.918, 5.6, 0.85],
    [1.616, 2.546, 0.379, 0.286],
    [1.002, 0.595, 0.046, 0.214],
    [0.267, 0.006, 0.03, 0.029],
    [0.032, 0.02, 0.009, 0.002],
    [0.0, 0.0, 0.0, 0.0],
])
SHAPE_CX = np.array([
    [1.387, 0.009, -5.43, 0.1],
    [1.254, 0.005, -3.458, 0.02],
    [1.086, 0.003, -1.666, 0.001],
    [0.899, 0.001, -0.433, 0.0],
    [0.707, 0.0, 0.151, 0.0],
    [0.365, 0.0, 0.122, 0.0],
    [0.126, 0.0, -0.066, 0.0],
    [-0.002, 0.0, 0.002, 0.0],
])
SHAPE_XX = np.array([0.5, 0.001, 0.499, 0.006])  # independent of the arc


def shape_moment_tables(arcs_deg=SHAPE_ARCS_DEG, n_dirs: int = 24) -> tuple[np.ndarray, ...]:
    """Recompute (SHAPE_CC, SHAPE_CX, SHAPE_XX per arc) for r = R (1 + a cos(k (phi - p))): the
    documentation of the tables, and their test."""
    from edge.measure.circle import fit_geometric, fit_taubin

    a = 0.01
    dense = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    cc, cx, xx = (np.zeros((len(arcs_deg), 4)) for _ in range(3))
    for i, arc in enumerate(arcs_deg):
        t = np.linspace(-np.radians(arc) / 2, np.radians(arc) / 2, 200)
        for j, k in enumerate(range(2, 6)):
            ec, ex = [], []
            for ph in np.linspace(0, 2 * np.pi, n_dirs, endpoint=False):
                r = 1 + a * np.cos(k * (t - ph))
                xy = np.column_stack([r * np.cos(t), r * np.sin(t)])
                fit = fit_geometric(
                    xy, np.zeros(len(t)), 0.0, fit_taubin(xy), np.full(len(t), 0.01),
                    loss="linear",
                )
                ec.append((fit.radius - 1) / a)
                y = (1 + a * np.cos(k * (dense - ph))) * np.sin(dense)
                ex.append(((y.max() - y.min()) / 2 - 1) / a)
            ec_a, ex_a = np.array(ec), np.array(ex)
            cc[i, j], cx[i, j], xx[i, j] = np.mean(ec_a**2), np.mean(ec_a * ex_a), np.mean(ex_a**2)
    return cc, cx, xx


def _interp(table: np.ndarray, arc_deg: float) -> np.ndarray:
    arc = float(np.clip(arc_deg, SHAPE_ARCS_DEG[0], SHAPE_ARCS_DEG[-1]))
    return np.array([np.interp(arc, SHAPE_ARCS_DEG, table[:, j]) for j in range(4)])


def shape_rel_terms(kind_a: str, kind_b: str, arc_deg: float, harmonic_rms) -> np.ndarray:
    """(4,) covariance, per outline harmonic k of SHAPE_HARMONICS, of the relative (of the
    radius) shape errors of two candidates of the kinds "circle" (a circle fitted to the visible
    arc; slices are circles too) or "extreme"."""
    tau2 = np.asarray(harmonic_rms, float) ** 2
    if kind_a == kind_b == "extreme":
        return tau2 * SHAPE_XX
    if "extreme" in (kind_a, kind_b):
        return tau2 * _interp(SHAPE_CX, arc_deg)
    return tau2 * _interp(SHAPE_CC, arc_deg)


def excess_residual_m(residual_rms_m: float, nominal_rms_m: float, dof: float) -> float:
    """rms of the outline's deviation from a circle beyond the LiDAR noise (m), counted only where
    the residual variance exceeds the noise by more than two standard errors of a variance."""
    floor = nominal_rms_m**2 * (1 + 2 * np.sqrt(2 / max(dof, 1.0)))
    return float(np.sqrt(max(0.0, residual_rms_m**2 - floor)))


def psd(cov: np.ndarray) -> np.ndarray:
    """The nearest positive semi-definite matrix (eigenvalues clipped at 0): the symmetric part
    itself where it is one already (a 2 x 2 with non-negative diagonal and determinant: the
    common case, without an eigendecomposition)."""
    sym = 0.5 * (cov + cov.T)
    if sym.shape == (2, 2):
        a, b, c = sym[0, 0], sym[0, 1], sym[1, 1]
        if a >= 0 and c >= 0 and a * c >= b * b:
            return sym
    vals, vecs = np.linalg.eigh(sym)
    return (vecs * np.clip(vals, 0, None)) @ vecs.T


def view_cov(view_dir: np.ndarray, sigma_along: float, sigma_across: float) -> np.ndarray:
    """(2, 2) covariance with the given 1-sigmas along and across the line of sight (EN)."""
    u = np.asarray(view_dir, float)
    p = np.array([-u[1], u[0]])
    return sigma_along**2 * np.outer(u, u) + sigma_across**2 * np.outer(p, p)


def extrinsic_terms(
    view_dir: np.ndarray,
    range_m: float,
    dz_m: float,
    sigma_xyz: tuple[float, float, float],
    sigma_rpy: tuple[float, float, float],
    taper_cm_per_m: float,
) -> tuple[np.ndarray, float]:
    """(position cov m^2, DBH sigma cm) of the LiDAR extrinsic calibration at a stem range_m away
    and dz_m below/above the sensor. The lever-arm part is taken isotropic (the vehicle heading
    mixes x and y); yaw moves the stem across the line of sight; roll/pitch tilt shifts it by dz
    and moves the section height by range x tilt, which changes DBH by the taper."""
    sx, sy, sz = sigma_xyz
    sr, sp, syaw = sigma_rpy
    lever = 0.5 * (sx**2 + sy**2) + 0.5 * dz_m**2 * (sr**2 + sp**2)
    cov = lever * np.eye(2) + view_cov(view_dir, 0.0, range_m * syaw)
    dheight = np.sqrt(sz**2 + 0.5 * range_m**2 * (sr**2 + sp**2))
    return cov, float(taper_cm_per_m * dheight)


def pose_terms(
    pose_cov_en: np.ndarray,
    pose_bias_cov_en: np.ndarray,
    heading_sigma_rad: float,
    view_dir: np.ndarray,
    range_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(random cov, systematic cov) m^2 of the stem position from the GNSS/IMU pose."""
    total = np.asarray(pose_cov_en, float)
    bias = np.asarray(pose_bias_cov_en, float)
    random = psd(total - bias)
    systematic = psd(bias) + view_cov(view_dir, 0.0, range_m * heading_sigma_rad)
    return random, systematic


def ground_map_sigma_m(range_m: float, sigma_m: float, onset_m: float, efold_m: float) -> float:
    """The ground map's height 1-sigma (m) under a stem read from ``range_m`` (m): ``sigma_m``
    out to ``onset_m``, growing e-fold every ``efold_m`` beyond (module doc, ground)."""
    return sigma_m * float(np.exp(max(0.0, range_m - onset_m) / efold_m))


def ground_terms(ground_sigma_m: float, lean: np.ndarray,
                 taper_cm_per_m: float) -> tuple[float, np.ndarray]:
    """(DBH variance cm^2, position covariance m^2) of a ground height error of 1-sigma
    ``ground_sigma_m`` (m): the breast height moves by it, the centre of a stem leaning by
    ``lean`` (2,) (dx/dz, dy/dz) along the lean, the DBH along the taper."""
    lean = np.asarray(lean, float)
    return (taper_cm_per_m * ground_sigma_m) ** 2, ground_sigma_m**2 * np.outer(lean, lean)


def segmentation_terms(
    seg_uncertainty: float, dbh_cm: float, dbh_gain: float, pos_gain: float
) -> tuple[float, float]:
    """(DBH sigma cm, position sigma m, isotropic) from 1 - IoU of the detection mask."""
    u = float(np.clip(seg_uncertainty, 0.0, 1.0))
    return dbh_gain * u * dbh_cm, pos_gain * u * dbh_cm / 100.0
