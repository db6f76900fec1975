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

``range_sigma_scale`` reads the noise from the median. On those drives the median falls on a
straight line in the range noise: 0.85 at the stated noise, 0.65 at two thirds and 0.45 at a third
of it (seed 307), which meets zero noise at ZERO_RATIO. The reading takes the line from ZERO_RATIO
to QUIETER_RATIO at the stated noise instead, so it is 1 wherever the check does not say quieter
and reads up to a fifth noisier than the drives' line: residuals also hold what no range noise
makes (bark, an outline that is not a circle, the pose's jitter between merged sweeps: 0.63 on the
RTK-float drive at a third), and a sigma read too small would make the DBH's sigma too small. It
never says noisier than stated.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from edge.measure.types import StemObservation

#: a median ratio under this says the LiDAR is quieter than stated (see the module doc)
QUIETER_RATIO = 0.75
#: where the median's straight line in the range noise meets zero noise (see the module doc)
ZERO_RATIO = 0.25
#: the range sigma is never read below this share of the stated one
MIN_SCALE = 1 / 3
#: readings the median needs before ``range_sigma_scale`` reads it (its standard error is then
#: under 0.02: the ratios' interquartile range is about 0.15 to 0.2)
MIN_READINGS = 150
#: ratios are counted in bins this wide (the median is read from them: no readings are kept)
_BIN = 0.01
_N_BINS = 400  # ratios over 4 land in the last bin


class NoiseCheck:
    """The fits' residual ratios, counted in bins (bounded memory however long the run)."""

    def __init__(self) -> None:
        self.counts = np.zeros(_N_BINS, dtype=np.int64)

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

    @property
    def readings(self) -> int:
        return int(self.counts.sum())

    def quieter(self) -> bool:
        """Whether the median says the LiDAR is quieter than stated."""
        median = self.median()
        return median is not None and median < QUIETER_RATIO

    def range_sigma_scale(self) -> float | None:
        """The LiDAR's range sigma as a share of the stated one that the median reads (see the
        module doc), in [MIN_SCALE, 1]: 1 from QUIETER_RATIO up; None under MIN_READINGS."""
        median = self.median()
        if median is None or self.readings < MIN_READINGS:
            return None
        return float(min(1.0, max(MIN_SCALE, (median - ZERO_RATIO) / (QUIETER_RATIO - ZERO_RATIO))))

    def report(self) -> dict[str, object]:
        """report.json's ``lidar_noise_check`` figures."""
        median = self.median()
        return {"fit_residual_over_expected": None if median is None else round(median, 3),
                "readings": self.readings, "quieter_than_stated": self.quieter(),
                "quieter_below": QUIETER_RATIO}

    def state(self) -> dict[str, int]:
        """The counts as JSON-able {bin: count} of the bins that have any (a checkpoint's)."""
        return {str(k): int(self.counts[k]) for k in np.flatnonzero(self.counts)}

    @classmethod
    def from_state(cls, state: dict[str, int]) -> NoiseCheck:
        check = cls()
        for k, n in state.items():
            check.counts[int(k)] = int(n)
        return check
