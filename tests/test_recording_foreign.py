"""Foreign MCAP files: rosbag2 recordings written by the ROS 2 MCAP writer."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from drivers.messages import LidarPacket, NmeaSentence
from edge.cli.main import main
from edge.config import ReplayConfig
from edge.errors import RecordingError
from edge.recording import ReplayStats, iter_raw
from edge.recording.schemas import DEFINITIONS, NMEA_SENTENCE, VELODYNE_SCAN

T0 = 1_780_000_000_000_000_000


def write_rosbag(path: Path) -> list[bytes]:
    """A rosbag2-style MCAP: std_msgs/String chatter, a VelodyneScan topic and NMEA."""
    packets = [os.urandom(1206) for _ in range(6)]
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        string = writer.register_msgdef("std_msgs/msg/String", "string data")
        scan = writer.register_msgdef(VELODYNE_SCAN, DEFINITIONS[VELODYNE_SCAN])
        nmea = writer.register_msgdef(NMEA_SENTENCE, DEFINITIONS[NMEA_SENTENCE])
        for i in range(10):
            writer.write_message("/chatter", string, {"data": f"hello {i}"}, log_time=T0 + i)
        for k in range(2):
            msg = {
                "header": {"stamp": {"sec": 1780000000, "nanosec": k}, "frame_id": "velodyne"},
                "packets": [
                    {"stamp": {"sec": 1780000000, "nanosec": 100 * k + j}, "data": p}
                    for j, p in enumerate(packets[3 * k : 3 * k + 3])
                ],
            }
            writer.write_message("/velodyne_packets", scan, msg, log_time=T0 + 100 + k)
        sentence = {
            "header": {"stamp": {"sec": 1780000000, "nanosec": 5}, "frame_id": "gps"},
            "sentence": "$GPHDT,123.4,T*00",
        }
        writer.write_message("/nmea_sentence", nmea, sentence, log_time=T0 + 200)
        writer.finish()
    return packets


def test_info_lists_a_rosbag2_file_with_unknown_types(tmp_path, capsys) -> None:
    path = tmp_path / "ros.mcap"
    write_rosbag(path)
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    by_topic = {c["topic"]: c for c in info["channels"]}
    assert by_topic["/chatter"]["schema"] == "std_msgs/msg/String"
    assert by_topic["/chatter"]["messages"] == 10
    assert by_topic["/velodyne_packets"]["messages"] == 2
    assert info["end_ns"] - info["start_ns"] == 200
    assert main(["info", str(path)]) == 0
    assert "std_msgs/msg/String" in capsys.readouterr().out


def test_replay_unbatches_velodyne_scan_and_skips_unknown_types(tmp_path) -> None:
    path = tmp_path / "ros.mcap"
    packets = write_rosbag(path)
    stats = ReplayStats()
    raws = list(iter_raw(path, stats=stats))
    lidar = [m for m in raws if isinstance(m, LidarPacket)]
    assert [m.data for m in lidar] == packets
    assert [m.sensor_ns for m in lidar] == [T0 + n for n in (0, 1, 2, 100, 101, 102)]
    assert [m.sentence for m in raws if isinstance(m, NmeaSentence)] == [b"$GPHDT,123.4,T*00"]
    assert "/chatter" in stats.skipped


def test_topic_map_selects_topics(tmp_path) -> None:
    path = tmp_path / "ros.mcap"
    write_rosbag(path)
    stats = ReplayStats()
    cfg = ReplayConfig(topics={"/nmea_sentence": "nmea"})
    raws = list(iter_raw(path, config=cfg, stats=stats))
    assert len(raws) == 1 and isinstance(raws[0], NmeaSentence)
    assert stats.skipped["/velodyne_packets"] == "not in the topic map"
    bad = ReplayConfig(topics={"/chatter": "lidar"})
    list(iter_raw(path, config=bad, stats=(s := ReplayStats())))
    assert "cannot carry 'lidar'" in s.skipped["/chatter"]
    with pytest.raises(RecordingError, match="unknown kind"):
        list(iter_raw(path, config=ReplayConfig(topics={"/chatter": "sonar"})))


def test_info_exit_codes_for_bad_files(tmp_path, capsys) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    assert main(["info", str(junk)]) == 2
    err = capsys.readouterr().err
    assert str(junk) in err and "not an MCAP file" in err
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    assert "cannot open" in capsys.readouterr().err
