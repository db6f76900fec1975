"""The LiDAR range sigma a run's windows are measured with: the rig's, until the stem fits have
read the LiDAR's own noise (edge.measure.noise_check), then the one they read.

A LiDAR quieter than rig.toml says biases the DBH high (README, "quieter than its rig.toml"):
the fits weigh the edge samples and the mixed pixels behind them as if the centre's ranges were
as noisy as stated. With ``[lidar] range_sigma_from_fits`` (the default) the run reads the noise
once, from the first ``MIN_READINGS`` readings measured with the stated sigma, and measures the
windows from ``LAG_WINDOWS`` windows after the one that completed the reading with the sigma read
(1: as stated, nothing changes). The change takes effect at a window fixed by the fusion order, not
by how far the measurement workers have run ahead (the pipeline waits for them before a window
that could be affected, ``settle``), so a replay gives the same inventory with or without
workers. A checkpoint carries the reading (``state``), so a resumed replay goes on with it, and
so does ``edge run``'s tree store: a restarted daemon measures with it from its first window.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

from edge.measure.noise_check import QUIETER_RATIO, NoiseCheck
from edge.measure.types import StemObservation

log = logging.getLogger(__name__)


class LidarNoise:
    """The run's range sigma by window (windows are counted from 1 in the order they are
    assembled, which is the order they are fused in). ``stated_sigma_m``: the rig's (m);
    ``from_fits``: read it from the fits (else the check is only reported)."""

    #: windows between the one that completes the reading and the first measured with it: more
    #: than the measurement queue holds (``Pipeline`` ``max_pending``, 4 by default)
    LAG_WINDOWS = 8

    def __init__(self, stated_sigma_m: float, from_fits: bool) -> None:
        self.stated_sigma_m = stated_sigma_m
        self.from_fits = from_fits
        #: the readings measured with the stated sigma
        self.check = NoiseCheck()
        self.scale: float | None = None  # read once (from_fits); None until then
        self.from_window: int | None = None  # the first window measured with it
        self._warned = False

    @property
    def reading(self) -> bool:
        """Whether a window may yet be measured with another sigma than the one it is given
        now (the pipeline then keeps at most LAG_WINDOWS windows in the queue)."""
        return self.from_fits and self.scale is None

    def sigma_for(self, window: int) -> float:
        """The range sigma (m) window number ``window`` is measured with."""
        if self.from_window is not None and window >= self.from_window:
            assert self.scale is not None
            return self.stated_sigma_m * self.scale
        return self.stated_sigma_m

    def add(self, observations: Iterable[StemObservation], window: int) -> None:
        """Window number ``window``'s readings, as it is fused: those measured with the stated
        sigma are counted; with ``from_fits`` the sigma is read once they are enough."""
        if self.sigma_for(window) != self.stated_sigma_m:
            return
        self.check.add(observations)
        if not self.reading or (scale := self.check.range_sigma_scale()) is None:
            return
        self.scale = scale
        if scale < 1.0:
            self.from_window = window + self.LAG_WINDOWS + 1
            self._warned = True
            log.warning("the stem fits' residuals are %.2f of what rig.toml's LiDAR range sigma "
                        "expects (about 0.85 where the LiDAR is as noisy as stated): measuring "
                        "from window %d on with %.1f mm instead of %.1f mm ([lidar] "
                        "range_sigma_from_fits); a LiDAR quieter than stated biases the DBH "
                        "high, state its noise in rig.toml to have it from the first window",
                        self.check.median(), self.from_window, 1e3 * scale * self.stated_sigma_m,
                        1e3 * self.stated_sigma_m)

    def report(self) -> dict[str, Any]:
        """report.json's ``lidar_noise_check``: the check over the readings measured with the
        stated sigma, and the sigma read (null until read, or without ``from_fits``). A quieter
        LiDAR that the run did not read is logged once as a warning."""
        quieter = self.check.quieter()
        if quieter and not self._warned:
            self._warned = True
            log.warning("the stem fits' residuals are %.2f of what rig.toml's LiDAR sigmas "
                        "expect (about 0.85 where it is as noisy as stated; under %.2f: "
                        "quieter): a LiDAR quieter than stated biases the DBH high; set "
                        "[lidar] range_sigma_m to the sensor's noise", self.check.median(),
                        QUIETER_RATIO)
        return {**self.check.report(),
                "range_sigma_m_stated": self.stated_sigma_m,
                "range_sigma_scale": None if self.scale is None else round(self.scale, 4),
                "range_sigma_m_applied": round(self.sigma_for(self.from_window), 6)
                if self.from_window is not None else self.stated_sigma_m,
                "applied_from_window": self.from_window}

    def state(self) -> dict[str, Any]:
        """What a checkpoint keeps (JSON-able)."""
        return {"counts": self.check.state(), "scale": self.scale, "from_window": self.from_window}

    def restore(self, state: dict[str, Any], renumbered: bool = False) -> None:
        """Go on from a checkpoint's ``state``. ``renumbered``: the windows are counted anew
        from 1 (a live daemon after a restart, whose old windows are not fed again), so a
        sigma read before applies from the first."""
        self.check = NoiseCheck.from_state(state["counts"])
        self.scale = None if state["scale"] is None else float(state["scale"])
        self.from_window = None if state["from_window"] is None else int(state["from_window"])
        if renumbered and self.from_window is not None:
            self.from_window = 1
        self._warned = self.from_window is not None
