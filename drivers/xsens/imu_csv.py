"""The IMU table: ``XbusMessage``s to ``ImuRow``s and imu.csv.

``ImuDecoder`` / ``imu_rows`` turn messages into rows (counting what they skip), and
``write_imu_csv`` writes them in ``IMU_CSV_COLUMNS`` order.
"""

from __future__ import annotations

import csv
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivers.messages import XbusMessage
from drivers.xsens.decode import decode_mtdata2
from drivers.xsens.errors import XsensFrameError
from drivers.xsens.framing import parse_frame
from drivers.xsens.xdi import MID_MTDATA2, Quat, Vec3

IMU_CSV_COLUMNS = (
    "t_ns", "qw", "qx", "qy", "qz", "ax", "ay", "az", "gx", "gy", "gz",
    "packet_counter", "sample_time_fine",
)  # fmt: skip


@dataclass(frozen=True, slots=True)
class ImuRow:
    """One IMU sample for imu.csv: ``t_ns`` = the message's sensor stamp (int64 ns UTC);
    quaternion (w, x, y, z) as the device output it; acceleration m/s^2 and rate of turn rad/s
    in the sensor frame; None where the message did not carry the field."""

    t_ns: int
    quaternion: Quat | None
    acceleration: Vec3 | None
    rate_of_turn: Vec3 | None
    packet_counter: int | None
    sample_time_fine: int | None

    def csv_fields(self) -> list[str]:
        """The row in ``IMU_CSV_COLUMNS`` order, empty strings where absent."""

        def cells(v: Sequence[float] | None, n: int) -> list[str]:
            return [repr(x) for x in v] if v is not None else [""] * n

        return [
            str(self.t_ns),
            *cells(self.quaternion, 4),
            *cells(self.acceleration, 3),
            *cells(self.rate_of_turn, 3),
            "" if self.packet_counter is None else str(self.packet_counter),
            "" if self.sample_time_fine is None else str(self.sample_time_fine),
        ]


class ImuDecoder:
    """Turns ``XbusMessage``s into ``ImuRow``s; counts what it skips in ``counters``
    (``bad_frame``, ``other_mid``, ``no_imu_data``, and the MTData2 item reasons)."""

    def __init__(self) -> None:
        self.counters: Counter[str] = Counter()

    def row(self, msg: XbusMessage) -> ImuRow | None:
        try:
            frame = parse_frame(msg.frame)
        except XsensFrameError:
            self.counters["bad_frame"] += 1
            return None
        if frame.mid != MID_MTDATA2:
            self.counters["other_mid"] += 1
            return None
        data = decode_mtdata2(frame.payload)
        self.counters.update(data.skipped)
        if (
            data.quaternion is None
            and data.acceleration is None
            and data.rate_of_turn is None
            and data.packet_counter is None
            and data.sample_time_fine is None
        ):
            self.counters["no_imu_data"] += 1
            return None
        self.counters["rows"] += 1
        return ImuRow(
            t_ns=msg.sensor_ns,
            quaternion=data.quaternion,
            acceleration=data.acceleration,
            rate_of_turn=data.rate_of_turn,
            packet_counter=data.packet_counter,
            sample_time_fine=data.sample_time_fine,
        )


def imu_rows(
    messages: Iterable[XbusMessage], decoder: ImuDecoder | None = None
) -> Iterator[ImuRow]:
    """The IMU rows of ``messages`` in their order; pass a ``decoder`` to read its counters."""
    decoder = decoder if decoder is not None else ImuDecoder()
    for msg in messages:
        row = decoder.row(msg)
        if row is not None:
            yield row


def write_imu_csv(rows: Iterable[ImuRow], path: str | Path) -> int:
    """Write imu.csv (``IMU_CSV_COLUMNS``); returns the number of rows written."""
    count = 0
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(IMU_CSV_COLUMNS)
        for row in rows:
            writer.writerow(row.csv_fields())
            count += 1
    return count
