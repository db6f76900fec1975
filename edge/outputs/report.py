"""report.json: counts, rejections by reason, the uncertainty budget, timings and the comparison
of the temporal DBH filters against the default fusion.

:class:`ReportBuilder` collects what the pipeline saw (observations, rejections, stage timings)
and :meth:`ReportBuilder.build` turns it, with the tree map, into one JSON-ready dict:

- ``counts``: observations, by source, rejections, confirmed trees, tentative tracks, batches,
  observations the tree map skipped as unusable (by reason);
- ``rejections``: count per gate name (sorted);
- ``uncertainty_budget``: per stage, the RMS over observations of that stage's DBH sigma (cm) and
  position sigma (m) (the observations' ``budget`` / ``position_budget``), and the RMS reported
  tree sigmas (cm, m), with their random and systematic parts; ``trees_dbh_floor_from_scatter``:
  the reported trees whose DBH floor is their readings' scatter (``[fusion] scatter_floor``:
  readings that disagree beyond their sigmas, e.g. stems in tall undergrowth), and
  ``trees_position_floor_from_scatter`` those whose position floor is (``[fusion]
  position_scatter_floor``: readings spread beyond their noise and the GNSS drift, e.g. a
  receiver that claims a smaller sigma than it delivers); ``batches_gnss_bias_from_trees``: the
  batches fused with the GNSS bias the trees show instead of the receiver's (``[fusion]
  drift_check``: they showed over 3x its sigma), and ``gnss_bias_sigma_from_trees_m`` that bias's
  1-sigma per axis (m) as the trees seen in the last minute show it (null where too few tell);
  ``ovality_prior``: what the trees tell of their stems' ovality (``[fusion] ovality_fit``,
  edge.fusion.ovality.map_prior), in units of the outline model's harmonic-2 sigma: the view
  bias ``along_view`` with its ``along_view_sigma``, and the ovality's spread ``scale`` (1: as
  modelled, more: more oval than modelled, or something that trends with the view direction);
- ``timings_s``: total seconds per named stage and calls;
- ``temporal_filters``: :func:`edge.fusion.temporal.compare_filters` over the confirmed trees
  (with truth where a truth DBH per tree id is given).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from edge.fusion.estimate import TrackStatus
from edge.fusion.temporal import DbhSeries, compare_filters
from edge.fusion.treemap import TreeMap
from edge.measure.types import Rejection, StemObservation
from edge.outputs.inventory import write_text_atomic


class ReportBuilder:
    """Accumulates what report.json counts; cheap per call (sums, no per-observation storage)."""

    def __init__(self) -> None:
        self.observations = 0
        self.by_source: Counter[str] = Counter()
        self.rejections: Counter[str] = Counter()
        self._dbh_sq: dict[str, float] = {}
        self._pos_sq: dict[str, float] = {}
        self._dbh_random_sq = 0.0
        self._dbh_sys_sq = 0.0
        self._pos_random_sq = 0.0
        self._pos_sys_sq = 0.0
        self._seconds: dict[str, float] = {}
        self._calls: Counter[str] = Counter()

    def add_observations(self, observations: Iterable[StemObservation]) -> None:
        observations = list(observations)
        for obs in observations:
            self.observations += 1
            self.by_source[obs.source] += 1
            for stage, sigma in obs.budget.items():
                self._dbh_sq[stage] = self._dbh_sq.get(stage, 0.0) + float(sigma) ** 2
            for stage, sigma in obs.position_budget.items():
                self._pos_sq[stage] = self._pos_sq.get(stage, 0.0) + float(sigma) ** 2
            self._dbh_random_sq += obs.sigma_dbh_random_cm**2
            self._dbh_sys_sq += obs.sigma_dbh_systematic_cm**2
            self._pos_random_sq += float(np.trace(np.asarray(obs.cov_en_random))) / 2.0
            self._pos_sys_sq += float(np.trace(np.asarray(obs.cov_en_systematic))) / 2.0

    def add_rejections(self, rejections: Iterable[Rejection]) -> None:
        for rejection in rejections:
            self.rejections[rejection.reason] += 1

    def add_timing(self, stage: str, seconds: float) -> None:
        self._seconds[stage] = self._seconds.get(stage, 0.0) + seconds
        self._calls[stage] += 1

    def _rms(self, total_sq: float) -> float | None:
        return math.sqrt(total_sq / self.observations) if self.observations else None

    def build(
        self,
        treemap: TreeMap,
        *,
        truth_dbh_cm: Mapping[int, float] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The report as a dict. ``truth_dbh_cm`` maps tree_id -> true DBH (e.g. from an
        evaluation's matches) for the filter comparison; ``extra`` is merged in at the top."""
        # the map's view and its reported trees once (TreeMap.trees, with its parts kept here)
        config, reported = treemap.config, treemap.reported()
        view = treemap.view(reported)
        trees = [t.estimate(config, view) for t in reported]
        tentative = sum(1 for t in treemap.tracks() if t.status is TrackStatus.TENTATIVE)
        series = []  # each reported tree's DBH sequence with the fusion's estimate
        for t, tree in zip(reported, trees, strict=True):
            h = t.history
            series.append(DbhSeries(t.track_id, h.values_cm, h.sigmas_cm, tree.dbh_cm,
                                    (truth_dbh_cm or {}).get(t.track_id)))
        tree_dbh = np.array([t.sigma_dbh_cm for t in trees])
        unscattered = replace(config, position_scatter_floor=False)
        from_scatter = pos_from_scatter = 0
        for t in reported:
            floor, floored = t.floor(view.gnss_tau_s), t.reported_floor(config, view)
            from_scatter += t.dbh_floor_var(config, floor[2, 2]) > floor[2, 2]
            booked = t.reported_floor(unscattered, view)
            pos_from_scatter += np.trace(floored[:2, :2]) > np.trace(booked[:2, :2])
        tree_pos = np.array([math.sqrt(np.trace(t.cov_en) / 2.0) for t in trees])
        ovality = view.ovality
        report: dict[str, Any] = {
            "counts": {
                "observations": self.observations,
                "observations_by_source": dict(sorted(self.by_source.items())),
                "rejections": sum(self.rejections.values()),
                "trees_confirmed": len(trees),
                "tracks_tentative": tentative,
                "batches": treemap.batches,
                "fusion_skipped": dict(sorted(treemap.skipped.items())),
            },
            "rejections": dict(sorted(self.rejections.items())),
            "uncertainty_budget": {
                "observation_dbh_sigma_cm_rms": {
                    k: self._rms(v) for k, v in sorted(self._dbh_sq.items())
                },
                "observation_position_sigma_m_rms": {
                    k: self._rms(v) for k, v in sorted(self._pos_sq.items())
                },
                "observation_dbh_random_cm_rms": self._rms(self._dbh_random_sq),
                "observation_dbh_systematic_cm_rms": self._rms(self._dbh_sys_sq),
                "observation_position_random_m_rms": self._rms(self._pos_random_sq),
                "observation_position_systematic_m_rms": self._rms(self._pos_sys_sq),
                "tree_dbh_sigma_cm_rms": _rms_array(tree_dbh),
                "tree_position_sigma_m_rms": _rms_array(tree_pos),
                "trees_dbh_floor_from_scatter": int(from_scatter),
                "trees_position_floor_from_scatter": int(pos_from_scatter),
                "batches_gnss_bias_from_trees": int(treemap.drift_checked),
                "gnss_bias_sigma_from_trees_m": _sqrt_or_none(treemap.shown_bias_var()),
                "ovality_prior": {"along_view": ovality.along_view,
                                  "along_view_sigma": math.sqrt(ovality.along_view_var),
                                  "scale": ovality.scale},
            },
            "timings_s": {
                k: {"total": self._seconds[k], "calls": self._calls[k]}
                for k in sorted(self._seconds)
            },
            "temporal_filters": {
                "default": "fusion",
                "selected": treemap.config.dbh_filter,
                "figures": compare_filters(series),
            },
        }
        if extra:
            report |= dict(extra)
        return _jsonable(report)


def _sqrt_or_none(value: float | None) -> float | None:
    return None if value is None else math.sqrt(value)


def _rms_array(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(values**2))) if values.size else None


def _jsonable(value: Any) -> Any:
    """nan/inf to None, recursively, so the file is strict JSON."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_report(path: str | Path, report: Mapping[str, Any]) -> None:
    """Write report.json atomically (strict JSON, keys in insertion order)."""
    text = json.dumps(_jsonable(dict(report)), indent=2, allow_nan=False) + "\n"
    write_text_atomic(path, text)
