"""The tree map for Foxglove: ``foxglove.SceneUpdate`` messages (protobuf) and the MCAP channels
that carry them.

Per confirmed tree, one entity ``tree/<id>`` in the site ENU frame (``frame_id`` "site", metres,
x east, y north, z up):

- a cylinder centred at breast height (ground + 1.3 m) whose diameter is the DBH, ``STEM_HEIGHT_M``
  tall;
- the 95 % position ellipse (chi-square 2 dof) of its horizontal covariance, a line loop at
  breast height;
- a text label above it: ``<id>  <dbh> +/- <sigma> cm``.

Every update starts with a deletion of ALL entities, so each message is the whole map and a
viewer that seeks shows the state at that time. Beside it, ``/edge/site_origin`` carries a
``foxglove.LocationFix`` of the site origin (frame "site") and ``/edge/trees_geo`` a
``foxglove.LocationFixes`` with each tree's latitude/longitude and position covariance (Foxglove's
Map panel), so the local frame is anchored on the globe.

API for any MCAP writer (the replay's DIR/trees.mcap, the live daemon's recording):
``register_scene_channels(writer)`` once, then ``write_scene(writer, channels, trees, origin,
t_ns, ground_z=...)``; or :class:`SceneFile` for a file of its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.LocationFixes_pb2 import LocationFixes
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import Descriptor
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from scipy.special import gammaincinv  # chi2.ppf(p, k) = 2 gammaincinv(k / 2, p)

from edge import __version__
from edge.fusion.estimate import TreeEstimate
from edge.pose import SiteFrame

FRAME_SITE = "site"
TOPIC_TREES = "/edge/trees"
TOPIC_TREES_GEO = "/edge/trees_geo"
TOPIC_SITE_ORIGIN = "/edge/site_origin"
BREAST_HEIGHT_M = 1.3
STEM_HEIGHT_M = 0.3  # drawn height of the breast-height cylinder (m)
ELLIPSE_POINTS = 48
#: the squared Mahalanobis radius of the 95 % ellipse (chi-square, 2 dof)
ELLIPSE_95_D2 = float(2 * gammaincinv(1.0, 0.95))
#: data time between two scene updates in a replay (s)
SCENE_INTERVAL_S = 1.0

_NS = 1_000_000_000
_STEM_COLOR = Color(r=0.55, g=0.35, b=0.15, a=0.9)
_ELLIPSE_COLOR = Color(r=1.0, g=0.8, b=0.1, a=1.0)
_TEXT_COLOR = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

Origin = tuple[float, float, float]


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // _NS, nanos=t_ns % _NS)


def ellipse_95(cov_en: np.ndarray, n: int = ELLIPSE_POINTS) -> np.ndarray:
    """(n, 2) points (east, north offsets, m) on the 95 % ellipse of a (2, 2) covariance (m^2)."""
    values, vectors = np.linalg.eigh(np.asarray(cov_en, dtype=np.float64))
    radii = np.sqrt(ELLIPSE_95_D2 * np.clip(values, 0.0, None))
    angle = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    unit = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return (unit * radii) @ vectors.T


def tree_label(tree: TreeEstimate) -> str:
    return f"{tree.tree_id}  {tree.dbh_cm:.1f} +/- {tree.sigma_dbh_cm:.1f} cm"


def scene_update(
    trees: Sequence[TreeEstimate],
    t_ns: int,
    *,
    ground_z: Sequence[float] | np.ndarray | None = None,
    frame_id: str = FRAME_SITE,
) -> SceneUpdate:
    """The whole tree map as one SceneUpdate at ``t_ns`` (int64 ns UTC). ``ground_z`` (m, site
    frame) is the local ground height under each tree (0 where None or NaN)."""
    z0 = np.zeros(len(trees)) if ground_z is None else np.asarray(ground_z, dtype=np.float64)
    if z0.shape != (len(trees),):
        raise ValueError(f"ground_z has shape {z0.shape}, expected ({len(trees)},)")
    z0 = np.where(np.isfinite(z0), z0, 0.0)
    stamp = _stamp(t_ns)
    update = SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletion.Type.ALL)]
    )
    for tree, z in zip(trees, z0, strict=True):
        zb = float(z) + BREAST_HEIGHT_M
        d_m = tree.dbh_cm / 100.0
        ring = ellipse_95(tree.cov_en) + np.array([tree.east_m, tree.north_m])
        update.entities.append(
            SceneEntity(
                timestamp=stamp,
                frame_id=frame_id,
                id=f"tree/{tree.tree_id}",
                frame_locked=True,
                cylinders=[
                    CylinderPrimitive(
                        pose=Pose(
                            position=Vector3(x=tree.east_m, y=tree.north_m, z=zb),
                            orientation=_IDENTITY,
                        ),
                        size=Vector3(x=d_m, y=d_m, z=STEM_HEIGHT_M),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=_STEM_COLOR,
                    )
                ],
                lines=[
                    LinePrimitive(
                        type=LinePrimitive.Type.LINE_LOOP,
                        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY),
                        thickness=0.01,
                        scale_invariant=False,
                        points=[Point3(x=float(e), y=float(n), z=zb) for e, n in ring],
                        color=_ELLIPSE_COLOR,
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=Pose(
                            position=Vector3(x=tree.east_m, y=tree.north_m, z=zb + 0.6),
                            orientation=_IDENTITY,
                        ),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=_TEXT_COLOR,
                        text=tree_label(tree),
                    )
                ],
            )
        )
    return update


def site_origin_fix(origin: Origin, t_ns: int, frame_id: str = FRAME_SITE) -> LocationFix:
    """The site origin (WGS84 degrees, ellipsoidal height m) as a LocationFix of ``frame_id``."""
    return LocationFix(
        timestamp=_stamp(t_ns),
        frame_id=frame_id,
        latitude=origin[0],
        longitude=origin[1],
        altitude=origin[2],
        position_covariance_type=LocationFix.PositionCovarianceType.UNKNOWN,
    )


def tree_fixes(trees: Sequence[TreeEstimate], origin: Origin, t_ns: int) -> LocationFixes:
    """Each tree's position as a LocationFix (covariance in ENU m^2, as Foxglove expects)."""
    stamp = _stamp(t_ns)
    out = LocationFixes()
    if not trees:
        return out
    east = np.array([t.east_m for t in trees])
    north = np.array([t.north_m for t in trees])
    lat, lon, h = SiteFrame(origin).to_geodetic(east, north, np.zeros(len(trees)))
    for k, tree in enumerate(trees):
        c = tree.cov_en
        out.fixes.append(
            LocationFix(
                timestamp=stamp,
                frame_id=f"tree/{tree.tree_id}",
                latitude=float(lat[k]),
                longitude=float(lon[k]),
                altitude=float(h[k]),
                position_covariance=[c[0, 0], c[0, 1], 0.0, c[1, 0], c[1, 1], 0.0, 0.0, 0.0, 0.0],
                position_covariance_type=LocationFix.PositionCovarianceType.KNOWN,
            )
        )
    return out


def file_descriptor_set(descriptor: Descriptor) -> bytes:
    """The serialized FileDescriptorSet of a message type and its imports (dependencies first):
    the MCAP schema data of the ``protobuf`` encoding."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(descriptor.file)
    return fds.SerializeToString()


@dataclass(frozen=True)
class SceneChannels:
    """Channel ids of the scene topics in one MCAP writer."""

    trees: int
    trees_geo: int
    site_origin: int


def register_scene_channels(writer: Writer) -> SceneChannels:
    """Register the protobuf schemas and the three scene channels in an (already started) MCAP
    writer; the writer may also hold other channels (e.g. the ros2msg raw streams)."""
    ids = []
    for topic, message in (
        (TOPIC_TREES, SceneUpdate),
        (TOPIC_TREES_GEO, LocationFixes),
        (TOPIC_SITE_ORIGIN, LocationFix),
    ):
        name = message.DESCRIPTOR.full_name
        schema = writer.register_schema(name, "protobuf", file_descriptor_set(message.DESCRIPTOR))
        ids.append(writer.register_channel(topic, "protobuf", schema))
    return SceneChannels(*ids)


def write_scene(
    writer: Writer,
    channels: SceneChannels,
    trees: Sequence[TreeEstimate],
    origin: Origin,
    t_ns: int,
    *,
    ground_z: Sequence[float] | np.ndarray | None = None,
    sequence: int = 0,
) -> None:
    """One map state at ``t_ns``: the SceneUpdate, the trees' LocationFixes and the origin."""
    messages = (
        (channels.site_origin, site_origin_fix(origin, t_ns)),
        (channels.trees, scene_update(trees, t_ns, ground_z=ground_z)),
        (channels.trees_geo, tree_fixes(trees, origin, t_ns)),
    )
    for channel, msg in messages:
        writer.add_message(
            channel,
            log_time=t_ns,
            publish_time=t_ns,
            data=msg.SerializeToString(),
            sequence=sequence,
        )


class SceneFile:
    """DIR/trees.mcap: an MCAP file (chunked, zstd) holding only the scene channels."""

    def __init__(self, path: str | Path, *, chunk_size: int = 1 << 20) -> None:
        self.path = Path(path)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"edge {__version__}")
        self._channels = register_scene_channels(self._writer)
        self.updates = 0
        self._closed = False

    def write(
        self,
        trees: Sequence[TreeEstimate],
        origin: Origin,
        t_ns: int,
        *,
        ground_z: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        write_scene(
            self._writer,
            self._channels,
            trees,
            origin,
            t_ns,
            ground_z=ground_z,
            sequence=self.updates,
        )
        self.updates += 1

    def close(self) -> None:
        """Write the index and summary and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> SceneFile:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
