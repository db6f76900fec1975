"""edge.heap: freed heap pages go back to the system (glibc), so a long run's RSS stays flat."""

from __future__ import annotations

import sys

import pytest

from edge import heap


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_trim_returns_the_pages_of_freed_blocks_below_a_live_one() -> None:
    """80 MB of 4 kB blocks (each below the mmap threshold: on the heap), then one live block
    above them: freeing the 80 MB cannot shrink the heap from its top, so the pages stay
    resident until ``trim`` hands them back."""
    blocks = [bytearray(4000) for _ in range(20_000)]
    pin = bytearray(4000)
    del blocks
    freed = _rss_mib()
    assert heap.trim()
    assert freed - _rss_mib() > 40.0
    assert len(pin) == 4000


def test_the_trimmer_trims_once_its_interval_has_passed() -> None:
    trimmer = heap.HeapTrimmer(interval_s=3600.0)
    trimmer.maybe()
    assert trimmer.trims == 0
    trimmer = heap.HeapTrimmer(interval_s=0.0)
    trimmer.maybe()
    trimmer.maybe()
    assert trimmer.trims == (2 if sys.platform.startswith("linux") else 0)
