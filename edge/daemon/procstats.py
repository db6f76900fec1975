"""This process's CPU use and memory, from ``os.times``, ``/proc/PID/status`` and
``/proc/PID/smaps_rollup`` (Linux)."""

from __future__ import annotations

import os
import time


def _status_kib(pid: str) -> dict[str, int]:
    out: dict[str, int] = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                out["rss_kib"] = int(line.split()[1])
            elif line.startswith("VmHWM:"):
                out["peak_rss_kib"] = int(line.split()[1])
    return out


def _pss_kib(pid: str) -> int:
    """The process's proportional set size: its RSS with each page shared with N processes
    counted 1/N."""
    with open(f"/proc/{pid}/smaps_rollup") as f:
        for line in f:
            if line.startswith("Pss:"):
                return int(line.split()[1])
    raise ValueError(f"/proc/{pid}/smaps_rollup has no Pss line")


def child_pids() -> list[int]:
    """This process's children (e.g. the measurement worker), from /proc; empty off Linux."""
    pids: set[int] = set()
    try:
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/children") as f:
                pids.update(int(p) for p in f.read().split())
    except (OSError, ValueError):
        pass
    return sorted(pids)


def memory_kib() -> dict[str, int]:
    """``rss_kib`` (VmRSS) and ``peak_rss_kib`` (VmHWM) of this process, ``children_rss_kib``,
    the RSS of its child processes now (the window worker), and ``pss_kib``, the PSS of this
    process and its children together: the memory they use with each page they share (the
    libraries both load) counted once, as the service's memory cgroup counts it. Empty off
    Linux; no ``pss_kib`` where smaps_rollup is missing (kernels before 4.14)."""
    try:
        out = _status_kib("self")
    except (OSError, ValueError, IndexError):
        return {}
    try:
        pss: int | None = _pss_kib("self")
    except (OSError, ValueError, IndexError):
        pss = None
    rss = 0
    for pid in child_pids():
        try:
            rss += _status_kib(str(pid)).get("rss_kib", 0)
            if pss is not None:
                pss += _pss_kib(str(pid))
        except (OSError, ValueError, IndexError):
            continue  # ended meanwhile
    out["children_rss_kib"] = rss
    if pss is not None:
        out["pss_kib"] = pss
    return out


class CpuMeter:
    """CPU use (user + system, all threads) between calls, in % of one core."""

    def __init__(self) -> None:
        self._last = self._sample()

    @staticmethod
    def _sample() -> tuple[float, float]:
        t = os.times()
        return t.user + t.system, time.monotonic()

    def percent(self) -> float:
        cpu, wall = self._sample()
        last_cpu, last_wall = self._last
        self._last = (cpu, wall)
        return 100.0 * (cpu - last_cpu) / max(wall - last_wall, 1e-9)

    @staticmethod
    def total_s() -> float:
        t = os.times()
        return t.user + t.system


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) per live Python thread, by thread name, from
    ``/proc/self/task/<tid>/stat``; other native threads (zenoh, onnxruntime) are summed under
    ``"native"``. Empty off Linux."""
    import threading

    names = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return {}
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        seconds = (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14, 15)
        name = names.get(int(tid), "native")
        out[name] = round(out.get(name, 0.0) + seconds, 2)
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))
