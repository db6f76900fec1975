"""The residual-correction hook (Munjer et al.): a learned DBH correction from observation
features. Training needs simulated data (later); the default is the identity."""

from __future__ import annotations

from typing import Protocol

__all__ = ["IDENTITY", "Corrector", "IdentityCorrector"]


class Corrector(Protocol):
    """Maps an uncorrected DBH (cm) and the observation features to (corrected DBH cm, the
    correction's own 1-sigma cm, which enters the budget as stage "correction")."""

    def correct(self, dbh_cm: float, features: dict[str, float]) -> tuple[float, float]: ...


class IdentityCorrector:
    """No correction, no added uncertainty."""

    def correct(self, dbh_cm: float, features: dict[str, float]) -> tuple[float, float]:
        return dbh_cm, 0.0


IDENTITY = IdentityCorrector()
