"""The Foxglove scene of the tree map: entities per tree, 95 % ellipses, and MCAP channels whose
schema alone decodes the messages (what Foxglove does)."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer

from edge.fusion.estimate import TreeEstimate
from edge.outputs.scene import (
    BREAST_HEIGHT_M,
    ELLIPSE_95_D2,
    TOPIC_TREES,
    SceneFile,
    ellipse_95,
    register_scene_channels,
    scene_update,
    write_scene,
)

ORIGIN = (47.0, 8.0, 400.0)
T = 1_780_000_000_123_456_789


def _tree(tree_id, east, north, cov, dbh=31.4, sigma=0.6) -> TreeEstimate:
    return TreeEstimate(
        tree_id, east, north, np.asarray(cov, float), dbh, sigma, 12, "lidar", T - 10**9, T, ("u1",)
    )


TREES = [
    _tree(3, 10.0, -4.0, [[4e-4, 1e-4], [1e-4, 1e-4]]),
    _tree(8, -2.5, 7.25, [[1e-4, 0.0], [0.0, 9e-4]], dbh=12.05, sigma=0.35),
]


def test_each_tree_is_a_breast_height_cylinder_an_ellipse_and_a_label():
    update = scene_update(TREES, T, ground_z=[1.0, np.nan])
    assert [d.type for d in update.deletions] == [update.deletions[0].Type.ALL]
    assert [e.id for e in update.entities] == ["tree/3", "tree/8"]
    for entity, tree, z0 in zip(update.entities, TREES, (1.0, 0.0), strict=True):
        assert entity.frame_id == "site"
        assert entity.timestamp.seconds * 10**9 + entity.timestamp.nanos == T
        (cyl,) = entity.cylinders
        p = cyl.pose.position
        assert (p.x, p.y, p.z) == pytest.approx((tree.east_m, tree.north_m, z0 + BREAST_HEIGHT_M))
        assert cyl.size.x == cyl.size.y == pytest.approx(tree.dbh_cm / 100)
        (ring,) = entity.lines
        assert ring.type == ring.Type.LINE_LOOP
        pts = np.array([(q.x - tree.east_m, q.y - tree.north_m) for q in ring.points])
        d2 = np.einsum("ki,ij,kj->k", pts, np.linalg.inv(tree.cov_en), pts)
        np.testing.assert_allclose(d2, ELLIPSE_95_D2, rtol=1e-9)
        assert all(q.z == pytest.approx(z0 + BREAST_HEIGHT_M) for q in ring.points)
        assert (
            entity.texts[0].text
            == f"{tree.tree_id}  {tree.dbh_cm:.1f} +/- {tree.sigma_dbh_cm:.1f} cm"
        )
    with pytest.raises(ValueError, match="ground_z"):
        scene_update(TREES, T, ground_z=[0.0])


def test_the_95_ellipse_holds_95_percent_of_draws():
    cov = np.array([[4e-4, 1.5e-4], [1.5e-4, 1e-4]])
    ring = ellipse_95(cov, 720)
    rng = np.random.default_rng(0)
    draws = rng.multivariate_normal([0, 0], cov, 20000)
    # inside the polygon <=> Mahalanobis radius below the ring's (the ring is that level set)
    inside = np.einsum("ki,ij,kj->k", draws, np.linalg.inv(cov), draws) <= np.mean(
        np.einsum("ki,ij,kj->k", ring, np.linalg.inv(cov), ring)
    )
    assert inside.mean() == pytest.approx(0.95, abs=0.006)
    assert ellipse_95(np.zeros((2, 2))).shape == (48, 2)


def _decode_with_schema_only(schema_data: bytes, name: str, data: bytes):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return cls.FromString(data)


def test_scene_file_round_trips_and_its_schema_decodes_alone(tmp_path):
    path = tmp_path / "trees.mcap"
    with SceneFile(path) as scene:
        scene.write(TREES[:1], ORIGIN, T)
        scene.write(TREES, ORIGIN, T + 10**9, ground_z=[0.5, 0.25])
        scene.write([], ORIGIN, T + 2 * 10**9)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        got = []
        for schema, channel, message in reader.iter_messages(topics=[TOPIC_TREES]):
            assert schema.encoding == channel.message_encoding == "protobuf"
            generic = _decode_with_schema_only(schema.data, schema.name, message.data)
            typed = SceneUpdate.FromString(message.data)
            assert generic.SerializeToString() == typed.SerializeToString()
            got.append((message.log_time, [e.id for e in typed.entities]))
    assert got == [(T, ["tree/3"]), (T + 10**9, ["tree/3", "tree/8"]), (T + 2 * 10**9, [])]


def test_scene_channels_join_another_writer(tmp_path):
    """The live daemon's case: the scene beside other channels in one recording."""
    path = tmp_path / "rec.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="test")
        other_schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        other = writer.register_channel("/other", "cdr", other_schema)
        channels = register_scene_channels(writer)
        writer.add_message(other, log_time=T, publish_time=T, data=b"\x00\x01\x00\x00")
        write_scene(writer, channels, TREES, ORIGIN, T)
        writer.finish()
    with path.open("rb") as f:
        topics = sorted(ch.topic for _, ch, _ in make_reader(f).iter_messages())
    assert topics == ["/edge/site_origin", "/edge/trees", "/edge/trees_geo", "/other"]
