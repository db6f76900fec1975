"""A recording through the whole pipeline into DIR: inventory.csv, inventory.geojson,
report.json and the effective config.toml. What ``edge replay`` and ``edge demo`` run."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from edge import __version__
from edge.errors import InputError
from edge.outputs.geojson import write_geojson
from edge.outputs.inventory import InventoryRow, rows_from_trees, write_inventory, write_text_atomic
from edge.outputs.report import ReportBuilder, write_report
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.recording import RecordingReader, replay
from edge.recording.layout import ATTACHMENT_RIG
from edge.rig import Rig, parse_rig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplayOutcome:
    rows: list[InventoryRow]
    report: dict[str, Any]
    out_dir: Path


def rig_of(recording: Path) -> Rig:
    """The rig embedded in a recording; InputError when it has none."""
    with RecordingReader(recording) as reader:
        text = reader.prelude().attachments.get(ATTACHMENT_RIG)
    if text is None:
        raise InputError(f"{recording}: the recording carries no rig.toml; pass --rig RIG.toml")
    return parse_rig(text.decode("utf-8"), f"{recording}:rig.toml")


def run_replay(
    recording: str | Path,
    out_dir: str | Path,
    *,
    config: EdgeConfig | None = None,
    rig: Rig | None = None,
    unit: str | None = None,
    progress: bool | None = None,
) -> ReplayOutcome:
    """Replay ``recording`` through the pipeline and write the outputs into ``out_dir``."""
    recording, out = Path(recording), Path(out_dir)
    config = config or EdgeConfig()
    if unit is not None:
        config = replace(config, fusion=replace(config.fusion, unit_id=unit))
    rig = rig or rig_of(recording)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.toml", config.to_toml())
    pipeline = Pipeline(rig, config, site_origin=config.site.origin)
    start = time.perf_counter()
    stats = replay(recording, pipeline, config=config.replay, progress=progress)
    pipeline.finish()
    wall_s = time.perf_counter() - start
    if pipeline.site is None:
        log.warning("%s: no valid GNSS fix: the inventory is empty", recording)
        rows: list[InventoryRow] = []
    else:
        rows = rows_from_trees(pipeline.tree_map.trees(), pipeline.site.origin)
    write_inventory(out / "inventory.csv", rows)
    origin = pipeline.site.origin if pipeline.site else (0.0, 0.0, 0.0)
    write_geojson(out / "inventory.geojson", rows, origin)
    report = _report(pipeline, stats, recording, wall_s)
    write_report(out / "report.json", report)
    return ReplayOutcome(rows, report, out)


def _report(pipeline: Pipeline, stats, recording: Path, wall_s: float) -> dict[str, Any]:
    builder = ReportBuilder()
    builder.add_observations(pipeline.observations)
    builder.rejections.update(pipeline.rejections)
    for stage, seconds in sorted(pipeline.timings.items()):
        builder.add_timing(stage, seconds)
    span = None
    if stats.delivered and pipeline.track.span_ns:
        first, last = pipeline.track.span_ns
        span = (last - first) / 1e9
    extra = {
        "edge": __version__,
        "recording": {
            "file": str(recording),
            "messages": dict(sorted(stats.delivered.items())),
            "skipped_topics": dict(sorted(stats.skipped.items())),
            "undecodable": dict(sorted(stats.undecodable.items())),
            "late": stats.late,
            "damage": [d.describe(recording) for d in stats.damage],
        },
        "pipeline": {
            "counters": dict(sorted(pipeline.counters.items())),
            "lidar": dict(sorted(pipeline.lidar.counters.items())),
            "decoder": pipeline.lidar.decoder.counters.as_dict(),
            "gnss": dict(sorted(pipeline.gnss.counters.items())),
            "gnss_sigma_sources": dict(sorted(pipeline.gnss.sigma_sources.items())),
            "gnss_fix_qualities": dict(sorted(pipeline.gnss.fix_qualities.items())),
            "imu": dict(sorted(pipeline.imu.counters.items())),
        },
        "site_origin": list(pipeline.site.origin) if pipeline.site else None,
        "wall_s": wall_s,
        "data_s": span,
        "realtime_factor": (span / wall_s) if span and wall_s > 0 else None,
    }
    return builder.build(pipeline.tree_map, extra=extra)
