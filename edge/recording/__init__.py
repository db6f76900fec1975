"""Recording and replay of raw sensor streams (MCAP, ROS 2 types)."""

from edge.recording.reader import Damage, RecordingReader
from edge.recording.recorder import Recorder
from edge.recording.replay import ReplayStats, iter_raw, replay

__all__ = ["Damage", "Recorder", "RecordingReader", "ReplayStats", "iter_raw", "replay"]
