"""A recording through the whole pipeline into DIR: inventory.csv, inventory.geojson,
report.json and the effective config.toml. What ``edge replay`` and ``edge demo`` run."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from edge import __version__, heap
from edge.errors import InputError
from edge.outputs.geojson import write_geojson
from edge.outputs.inventory import InventoryRow, rows_from_trees, write_inventory, write_text_atomic
from edge.outputs.report import ReportBuilder, write_report
from edge.outputs.scene import SCENE_INTERVAL_S, SceneFile
from edge.perception.detection import Detector
from edge.pipeline.checkpoint import (
    CHECKPOINT_FILE,
    Checkpoint,
    CheckpointSink,
    run_key,
    scene_tick,
)
from edge.pipeline.config import EdgeConfig
from edge.pipeline.pipeline import Pipeline
from edge.pose.time_offset import alignment_report
from edge.recording import RecordingReader, replay
from edge.recording.layout import ATTACHMENT_RIG
from edge.recording.schemas import COMPRESSED_IMAGE
from edge.rig import Rig, parse_rig

log = logging.getLogger(__name__)

HEAP_TRIM_INTERVAL_S = 10.0  # data time between two returns of freed heap pages (edge.heap)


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


def check_camera_channel(recording: Path) -> None:
    """InputError when the recording's summary lists no compressed-image channel (a recording
    without a summary, e.g. cut short, is not checked: its windows fall back to LiDAR-only)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(recording, "rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, OSError, ValueError):
        return
    if summary is None or not summary.channels:
        return
    names = {summary.schemas[c.schema_id].name for c in summary.channels.values()
             if c.schema_id in summary.schemas}
    if COMPRESSED_IMAGE not in names:
        raise InputError(
            f"{recording}: --camera on, but the recording has no camera images "
            f"({COMPRESSED_IMAGE} channel); use --camera off (LiDAR-only)"
        )


def run_replay(
    recording: str | Path,
    out_dir: str | Path,
    *,
    config: EdgeConfig | None = None,
    rig: Rig | None = None,
    unit: str | None = None,
    progress: bool | None = None,
    camera: bool | None = None,
    detector: Detector | None = None,
    fresh: bool = False,
    checkpoint_interval_s: float = 1.0,
    zenoh: str | Path | None = None,
    linger_s: float = 5.0,
    measure_workers: int | None = None,
) -> ReplayOutcome:
    """Replay ``recording`` through the pipeline and write the outputs into ``out_dir``.

    ``camera``: True/False switch the camera path on/off over ``config.camera.enabled`` (None
    keeps the config's); on, the recording must carry camera frames (InputError when its summary
    lists no image channel). ``detector``: the camera path's detector (default: the ONNX model
    of ``config.camera.model``).

    The tree map is checkpointed into DIR/treemap.sqlite every ``checkpoint_interval_s`` of data
    time; a run into a DIR that holds an interrupted run's checkpoint (same recording, rig and
    config) resumes from it unless ``fresh`` (see edge.pipeline.checkpoint). DIR/trees.mcap gets
    the Foxglove scene of the map once per second of data and at the end.

    ``measure_workers``: worker processes for the window stage (stem finding, association,
    breast-height measurement; None: one where the machine has more than one CPU; 0:
    in-process); the map is the same either way."""
    recording, out = Path(recording), Path(out_dir)
    config = config or EdgeConfig()
    if unit is not None:
        config = replace(config, fusion=replace(config.fusion, unit_id=unit))
    if camera is not None:
        config = replace(config, camera=replace(config.camera, enabled=camera))
    rig = rig or rig_of(recording)
    if config.camera.enabled:
        check_camera_channel(recording)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.toml", config.to_toml())
    if measure_workers is None:
        measure_workers = 1 if (os.cpu_count() or 1) > 1 else 0
    pipeline = Pipeline(rig, config, site_origin=config.site.origin, detector=detector,
                        measure_workers=measure_workers)
    mesh = None
    if zenoh is not None:  # joins the mesh (edge.mesh): publishes while it replays, then lingers
        from edge.mesh.replay import ReplayMesh

        mesh = ReplayMesh.start(zenoh, site=config.site.name, unit=config.fusion.unit_id,
                                origin=config.site.origin, config=config.mesh, linger_s=linger_s)
    key = run_key(recording, repr(rig), config.to_toml())
    with (
        Checkpoint.open(out / CHECKPOINT_FILE, key, fresh=fresh) as checkpoint,
        SceneFile(out / "trees.mcap") as scene,
    ):
        checkpoint.restore(pipeline)
        builder = ReportBuilder()  # report.json's sums, fed as the observations are fused
        sink = CheckpointSink(
            pipeline,
            checkpoint,
            on_observations=builder.add_observations,
            interval_s=checkpoint_interval_s,
            on_tick=(("scene", SCENE_INTERVAL_S, scene_tick(scene)),
                     ("heap_trim", HEAP_TRIM_INTERVAL_S, lambda _: heap.trim())),
        )
        start = time.perf_counter()
        fed = mesh.wrap(sink, pipeline) if mesh is not None else sink
        try:
            stats = replay(recording, fed, config=config.replay, progress=progress)
            sink.finish()
        finally:
            pipeline.close()
        wall_s = time.perf_counter() - start
        resumed = checkpoint.describe() | {"scene_updates": scene.updates}
    if pipeline.site is None:
        log.warning("%s: no valid GNSS fix: the inventory is empty", recording)
        rows: list[InventoryRow] = []
    else:
        rows = rows_from_trees(pipeline.tree_map.trees(), pipeline.site.origin)
    write_inventory(out / "inventory.csv", rows)
    origin = pipeline.site.origin if pipeline.site else (0.0, 0.0, 0.0)
    write_geojson(out / "inventory.geojson", rows, origin)
    report = _report(builder, pipeline, stats, recording, wall_s)
    report["checkpoint"] = resumed
    offset = rig.gnss.time_offset_s if rig.gnss is not None else 0.0
    report["time_alignment"] = alignment_report(pipeline.track, pipeline.gyro, offset)
    report["heading_check"] = pipeline.heading_report()
    if mesh is not None:  # DIR/consensus.csv and DIR/mesh.json after the linger
        report["mesh"] = mesh.finish(pipeline, out)
    write_report(out / "report.json", report)
    return ReplayOutcome(rows, report, out)


def _report(builder: ReportBuilder, pipeline: Pipeline, stats, recording: Path, wall_s: float
            ) -> dict[str, Any]:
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
        "pipeline": pipeline.counter_report(),
        "lidar_noise_check": pipeline.lidar_noise.report(),
        "site_origin": list(pipeline.site.origin) if pipeline.site else None,
        "wall_s": wall_s,
        "data_s": span,
        "realtime_factor": (span / wall_s) if span and wall_s > 0 else None,
    }
    return builder.build(pipeline.tree_map, extra=extra)
