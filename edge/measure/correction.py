"""The residual correction of the DBH (Munjer et al.), with its own uncertainty.

A shallow MLP (two hidden ReLU layers; an ensemble of them in one ONNX graph) maps physical
observation features to the residual ``tape DBH - uncorrected DBH`` (cm) and to the 1-sigma (cm)
of the corrected DBH's error beyond the measurement's own budget. It is trained on simulated
recordings (models/residual/: dataset.py, train.py, the model card README.md) with a tree-wise
split and a Gaussian negative log-likelihood whose variance is the observation's budget plus the
model's sigma squared, so that sigma is the "correction" stage of the DBH budget
(edge.measure.uncertainty; booked systematic: one tree's scans share their features' errors).

Honesty out of the training support: the inputs are clipped to the range seen in training (an MLP
extrapolates linearly), and an observation with an input beyond that range by more than
``OOD_MARGIN`` of it keeps the correction but adds its magnitude to the sigma (the correction may
be entirely wrong there). The ensemble's spread is part of the sigma everywhere.

The inputs (``INPUTS``, in order) are computed by :func:`model_inputs` from
StemObservation.features: only quantities with a physical meaning that another sensor or
simulator would share (arc coverage, points, range, beam footprint over the stem, fit residuals,
disagreement of the candidates...), never directions or ids. The ONNX file names its inputs in
its metadata; a mismatch is a CorrectionModelError.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Protocol

import numpy as np

from edge.measure.errors import MeasureError
from edge.measure.types import StemObservation

__all__ = [
    "DEFAULT_MODEL",
    "IDENTITY",
    "INPUTS",
    "OOD_MARGIN",
    "CorrectionModelError",
    "Corrector",
    "IdentityCorrector",
    "OnnxCorrector",
    "apply_correction",
    "corrector_for",
    "model_inputs",
]

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "residual" / "residual.onnx"
"""The repository's trained model (models/residual/residual.onnx)."""

OOD_MARGIN = 0.1  # an input beyond the training range by this fraction of it is out of support

# VLP-16 datasheet beam footprint (full width = exit width + divergence x range), the physical
# scale of mixed pixels at a stem's silhouette; the same constants as MeasureConfig's defaults
_BEAM_EXIT_M = 0.0127
_BEAM_DIVERGENCE_RAD = 0.003

INPUTS = (
    "dbh_cm",  # the uncorrected (reconciled) DBH
    "arc_deg",  # arc of the fitted circle covered by inliers, seen from its centre
    "log_n_inliers",  # ln(inlier points of the breast-height band)
    "n_rings",  # rings (laser x sweep) in the extreme-points candidate
    "range_m",  # mean range from the sensor
    "footprint_rel",  # beam footprint at that range / DBH
    "subtended_rel",  # azimuth step x range / DBH: how many firings span the stem (inverse)
    "residual_ratio",  # fit residual rms / the nominal (noise-only) rms
    "excess_rel",  # outline's excess residual (beyond noise) / radius
    "circle_sigma_rel",  # the circle candidate's sigma / DBH
    "circle_rel",  # (circle DBH - DBH) / DBH
    "extreme_rel",  # (extreme-points DBH - circle DBH) / DBH; 0 without that candidate
    "extreme_sigma_rel",  # its sigma / DBH; 0 without it
    "has_extreme",
    "slices_rel",  # (slices DBH - circle DBH) / DBH; 0 without that candidate
    "slices_sigma_rel",  # its sigma / DBH; 0 without it
    "has_slices",
    "lean",  # |fitted lean| (dx/dz, dy/dz)
    "band_half_width_m",
    "log1p_chi2",  # reconciliation chi-square
    "n_rejected_candidates",
)


class CorrectionModelError(MeasureError):
    """The residual model file is missing, unreadable or not made for these inputs."""


class Corrector(Protocol):
    """Maps an uncorrected DBH (cm) and the observation features to (corrected DBH cm, the
    correction's own 1-sigma cm, which enters the budget as stage "correction")."""

    def correct(self, dbh_cm: float, features: dict[str, float]) -> tuple[float, float]: ...


class IdentityCorrector:
    """No correction, no added uncertainty."""

    def correct(self, dbh_cm: float, features: dict[str, float]) -> tuple[float, float]:
        return dbh_cm, 0.0


IDENTITY = IdentityCorrector()


def _num(features: dict[str, float], key: str) -> float:
    v = features.get(key, math.nan)
    return float(v) if v is not None else math.nan


def model_inputs(dbh_cm: float, features: dict[str, float]) -> np.ndarray:
    """The model's input vector (float32, len(INPUTS)) from StemObservation.features (see INPUTS
    for each entry; units cm, m, degrees, or ratios)."""
    d = max(float(dbh_cm), 1e-3)
    circle = _num(features, "circle_dbh_cm")
    extreme = _num(features, "extreme_dbh_cm")
    slices = _num(features, "slices_dbh_cm")
    rng = _num(features, "range_m")
    step = _num(features, "azimuth_step_rad")
    nominal = max(_num(features, "nominal_rms_m"), 1e-6)
    lean = math.hypot(_num(features, "lean_east"), _num(features, "lean_north"))
    has_ext, has_sl = math.isfinite(extreme), math.isfinite(slices)
    x = [
        d,
        _num(features, "arc_deg"),
        math.log(max(_num(features, "n_inliers"), 1.0)),
        _num(features, "n_rings"),
        rng,
        (_BEAM_EXIT_M + _BEAM_DIVERGENCE_RAD * rng) / (d / 100.0),
        (step * rng / (d / 100.0)) if math.isfinite(step) else 0.0,
        _num(features, "residual_rms_m") / nominal,
        _num(features, "excess_residual_m") / (d / 200.0),
        _num(features, "circle_sigma_cm") / d,
        (circle - d) / d,
        (extreme - circle) / d if has_ext else 0.0,
        _num(features, "extreme_sigma_cm") / d if has_ext else 0.0,
        float(has_ext),
        (slices - circle) / d if has_sl else 0.0,
        _num(features, "slices_sigma_cm") / d if has_sl else 0.0,
        float(has_sl),
        lean,
        _num(features, "band_half_width_m"),
        math.log1p(max(_num(features, "chi2"), 0.0)),
        _num(features, "n_rejected_candidates"),
    ]
    out = np.asarray(x, dtype=np.float32)
    return np.where(np.isfinite(out), out, np.float32(0.0))


class OnnxCorrector:
    """The residual model (an ONNX file with input "x" (n, len(INPUTS)) float32 and outputs
    "residual_cm" (n,) and "sigma_cm" (n,)) run with onnxruntime on the CPU."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise CorrectionModelError(f"{self.path}: no residual model (models/residual/)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise CorrectionModelError(f"{self.path}: cannot load ({exc})") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        names = tuple(json.loads(meta.get("inputs", "[]")))
        if names != INPUTS:
            raise CorrectionModelError(
                f"{self.path}: trained on inputs {list(names)}, the runtime computes {list(INPUTS)}"
            )
        self.lo = np.asarray(json.loads(meta["input_min"]), dtype=np.float32)
        self.hi = np.asarray(json.loads(meta["input_max"]), dtype=np.float32)
        self.metadata = dict(meta)

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(residual cm, sigma cm, out-of-support flags) for inputs x (n, len(INPUTS))."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float32))
        span = np.maximum(self.hi - self.lo, 1e-6)
        ood = np.any((x < self.lo - OOD_MARGIN * span) | (x > self.hi + OOD_MARGIN * span), axis=1)
        xc = np.clip(x, self.lo, self.hi)
        mu, sigma = self.session.run(["residual_cm", "sigma_cm"], {"x": xc})
        mu = np.asarray(mu, dtype=np.float64).reshape(-1)
        sigma = np.asarray(sigma, dtype=np.float64).reshape(-1)
        sigma = np.where(ood, np.hypot(sigma, mu), sigma)
        return mu, sigma, ood

    def correct(self, dbh_cm: float, features: dict[str, float]) -> tuple[float, float]:
        mu, sigma, _ = self.predict(model_inputs(dbh_cm, features)[None, :])
        return float(dbh_cm + mu[0]), float(sigma[0])


def apply_correction(obs: StemObservation, corrector: Corrector) -> StemObservation:
    """An uncorrected observation (its budget's "correction" 0) corrected offline, exactly as
    measure_stem does with that corrector: DBH + residual, sigma booked as systematic."""
    uncorrected = float(obs.features.get("uncorrected_dbh_cm", obs.dbh_cm))
    dbh, s = corrector.correct(uncorrected, obs.features)
    budget = dict(obs.budget, correction=float(s))
    sys_var = obs.sigma_dbh_systematic_cm**2 - obs.budget.get("correction", 0.0) ** 2 + s**2
    return replace(obs, dbh_cm=float(dbh), sigma_dbh_systematic_cm=float(np.sqrt(sys_var)),
                   budget=budget)


@lru_cache(maxsize=4)
def _load(path: str) -> OnnxCorrector:
    return OnnxCorrector(path)


def corrector_for(enabled: bool, model: str = "") -> Corrector:
    """The corrector that MeasureConfig asks for: the identity when disabled, else the ONNX model
    at ``model`` ("" = DEFAULT_MODEL), loaded once per path."""
    if not enabled:
        return IDENTITY
    return _load(str(Path(model) if model else DEFAULT_MODEL))
