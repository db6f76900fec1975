"""A check of the LiDAR's range noise from the stem fits: report.json's ``lidar_noise_check``.

Each circle fit's residual RMS over the one the budget expects from the rig's range and angle
sigmas (``features["residual_rms_m"]`` / ``features["nominal_rms_m"]``, edge.measure.stem)
reads 0.82-0.90 (median over a drive's readings) on 31 simulated drives of every kind whose
LiDAR is as noisy as rig.toml says (the fits' inlier cut and degrees of freedom keep it under
1), 0.65 at two thirds of it and 0.44-0.63 at a third. A LiDAR quieter than stated biases the
DBH high (+0.4 cm at 2 cm of noise and +0.7 to +1.1 cm at 1 cm against the stated 3 cm on
those forests; README, "quieter than its rig.toml"), so a median under QUIETER_RATIO is
reported and logged with what to do. A noisier LiDAR is not told apart this way (the inlier
cut takes the tails off: 0.90 at 1.5 times the stated noise).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from edge.measure.types import StemObservation

log = logging.getLogger(__name__)

#: a median ratio under this says the LiDAR is quieter than stated (see the module doc)
QUIETER_RATIO = 0.75
#: ratios are counted in bins this wide (the median is read from them: no readings are kept)
_BIN = 0.01
_N_BINS = 400  # ratios over 4 land in the last bin


class NoiseCheck:
    """The fits' residual ratios, counted in bins (bounded memory however long the run)."""

    def __init__(self) -> None:
        self.counts = np.zeros(_N_BINS, dtype=np.int64)
        self._warned = False

    def add(self, observations: Iterable[StemObservation]) -> None:
        """Count the readings that have both figures (a camera reading without a fit has none)."""
        ratios = [o.features["residual_rms_m"] / o.features["nominal_rms_m"]
                  for o in observations if o.features.get("nominal_rms_m", 0.0) > 0.0
                  and "residual_rms_m" in o.features]
        if ratios:
            bins = np.minimum((np.asarray(ratios) / _BIN).astype(np.int64), _N_BINS - 1)
            self.counts += np.bincount(bins, minlength=_N_BINS)

    def median(self) -> float | None:
        """The median ratio (to the bin's middle), None before any reading."""
        n = int(self.counts.sum())
        if not n:
            return None
        return (int(np.searchsorted(np.cumsum(self.counts), (n + 1) / 2)) + 0.5) * _BIN

    def report(self) -> dict[str, object]:
        """report.json's ``lidar_noise_check``; a quieter LiDAR is logged once as a warning."""
        median, n = self.median(), int(self.counts.sum())
        quieter = median is not None and median < QUIETER_RATIO
        if quieter and not self._warned:
            self._warned = True
            log.warning("the stem fits' residuals are %.2f of what rig.toml's LiDAR sigmas "
                        "expect (about 0.85 where it is as noisy as stated; under %.2f: "
                        "quieter): a LiDAR quieter than stated biases the DBH high; set "
                        "[lidar] range_sigma_m to the sensor's noise", median, QUIETER_RATIO)
        return {"fit_residual_over_expected": None if median is None else round(median, 3),
                "readings": n, "quieter_than_stated": quieter,
                "quieter_below": QUIETER_RATIO}
