"""The extreme-points diameter (edge.measure.extreme) on silhouettes sampled at the VLP-16's
azimuth step, where a small or far stem's ring holds only two to four samples."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from silhouette_rings import extreme_dbh_cm


def test_a_small_far_stems_rings_of_three_samples_give_an_unbiased_diameter() -> None:
    """A 10-14 cm stem at 14 m spans 2.5-3.5 azimuth steps: its rings hold two to four samples,
    and with the footprint's widening taken off, the outer two of three lie outside the central
    70 % of the silhouette. Every draw gives an estimate, unbiased over the quantisation phase
    (mean within 0.3 cm of the tape over 300 draws). Keeping only the rings whose phase gave a
    fourth sample read the 12 and 14 cm stems 4.8 and 2.8 cm wide, and gave the 10 cm one none."""
    for dbh in (10.0, 12.0, 14.0):
        est = extreme_dbh_cm(dbh, 14.0, 300)
        assert len(est) >= 295, dbh
        assert abs(est.mean() - dbh) < 0.3, (dbh, est.mean())
