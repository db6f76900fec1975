"""Cut a stream of data packets into rotations at a configurable azimuth."""

from __future__ import annotations

from drivers.messages import LidarPacket
from drivers.velodyne.calibration import AZIMUTH_UNITS, BLOCK_FLAG_BYTES, PACKET_SIZE


class ScanAssembler:
    """Group data packets into rotations that start where the azimuth crosses ``cut_angle_deg``.

    Cutting is at packet granularity: a rotation starts with the first packet whose first block
    azimuth has passed the cut angle, so the packet that straddles the cut stays whole in the
    rotation before it (a rotation may hold up to one packet's sweep, ~4.8 degrees at 600 rpm,
    beyond the cut). A crossing is a wrap of the azimuth measured from the cut angle by more than
    half a turn, so small backward jitter never cuts. Packets that are not data packets (wrong
    length or first flag) are ignored and counted in ``ignored``.
    """

    def __init__(self, cut_angle_deg: float = 0.0) -> None:
        self.cut_cdeg = round((cut_angle_deg % 360.0) * 100) % AZIMUTH_UNITS
        self._current: list[LidarPacket] = []
        self._last_rel: int | None = None
        self.ignored = 0
        self.rotations = 0

    def push(self, packet: LidarPacket) -> list[list[LidarPacket]]:
        """Add one packet; returns the rotations it completed (zero or one)."""
        data = packet.data
        if len(data) != PACKET_SIZE or data[0:2] != BLOCK_FLAG_BYTES:
            self.ignored += 1
            return []
        azimuth = data[2] | (data[3] << 8)
        rel = (azimuth - self.cut_cdeg) % AZIMUTH_UNITS
        done: list[list[LidarPacket]] = []
        if (
            self._last_rel is not None
            and rel < self._last_rel
            and self._last_rel - rel > AZIMUTH_UNITS // 2
            and self._current
        ):
            done.append(self._current)
            self._current = []
            self.rotations += 1
        self._last_rel = rel
        self._current.append(packet)
        return done

    @property
    def first_packet_ns(self) -> int | None:
        """The sensor time (int64 ns) of the first packet of the rotation being assembled, None
        before its first packet."""
        return self._current[0].sensor_ns if self._current else None

    def flush(self) -> list[list[LidarPacket]]:
        """Return the partial rotation held so far (zero or one) and start afresh."""
        done = [self._current] if self._current else []
        self._current = []
        self._last_rel = None
        return done
