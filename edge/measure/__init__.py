"""Stem measurement at breast height with a propagated uncertainty budget.

Arrays and dataclasses in, dataclasses out (no files, no sockets). Entry point:
measure_stem(StemPoints, MeasureConfig) -> StemObservation | Rejection; see edge.measure.stem.
"""

from edge.measure.config import MeasureConfig
from edge.measure.correction import IDENTITY, Corrector, IdentityCorrector
from edge.measure.errors import MeasureError
from edge.measure.gates import REASONS, GateCounts
from edge.measure.stem import measure_stem
from edge.measure.types import Rejection, StemObservation, StemPoints
from edge.measure.uncertainty import STAGES

__all__ = [
    "IDENTITY",
    "REASONS",
    "STAGES",
    "Corrector",
    "GateCounts",
    "IdentityCorrector",
    "MeasureConfig",
    "MeasureError",
    "Rejection",
    "StemObservation",
    "StemPoints",
    "measure_stem",
]
