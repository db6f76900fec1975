"""Process, config and link helpers for the multi-process mesh tests (loopback only)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
UNIT_SCRIPT = HERE / "mesh_unit.py"


def free_ports(n: int) -> list[int]:
    """n distinct free TCP ports on 127.0.0.1."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def peer_config(path: Path, listen: int, connect: list[int], proto: str = "tcp") -> Path:
    """A peer-mode Zenoh config (JSON is JSON5): explicit loopback endpoints, no scouting."""
    cfg = {
        "mode": "peer",
        "listen": {"endpoints": [f"{proto}/127.0.0.1:{listen}"]},
        "connect": {
            "endpoints": [f"{proto}/127.0.0.1:{p}" for p in connect],
            "timeout_ms": {"router": -1, "peer": -1, "client": 0},
            "exit_on_failure": {"router": False, "peer": False, "client": True},
            "retry": {"period_init_ms": 200, "period_max_ms": 500, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    path.write_text(json.dumps(cfg, indent=1), encoding="utf-8")
    return path


class Relay:
    """A TCP relay 127.0.0.1:listen -> 127.0.0.1:target whose link the test cuts and heals:
    while cut, every connection is closed and new ones are refused (accepted and closed)."""

    def __init__(self, listen: int, target: int) -> None:
        self.target = target
        self.cut_now = False
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._srv = socket.socket()
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", listen))
        self._srv.listen(16)
        self._srv.settimeout(0.2)
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop:
            try:
                c, _ = self._srv.accept()
            except OSError:
                continue
            if self.cut_now:
                c.close()
                continue
            try:
                u = socket.create_connection(("127.0.0.1", self.target), timeout=2)
            except OSError:
                c.close()
                continue
            with self._lock:
                self._conns += [c, u]
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        self.cut_now = True
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    def heal(self) -> None:
        self.cut_now = False

    def close(self) -> None:
        self._stop = True
        self.cut()
        self._srv.close()


class Unit:
    """A tests/mesh_unit.py process."""

    def __init__(self, out: Path, zenoh_cfg: Path, unit: str, view: str, *extra: str,
                 script: Path = UNIT_SCRIPT) -> None:
        self.out, self.unit = out, unit
        self.args = [sys.executable, str(script), "--zenoh", str(zenoh_cfg), "--unit", unit,
                     "--out", str(out), "--view", view, *extra]
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "stop").unlink(missing_ok=True)
        (self.out / "published").unlink(missing_ok=True)
        with open(self.out / "log.txt", "ab") as log:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(self.args, stdout=log, stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self, timeout: float = 20.0) -> int:
        (self.out / "stop").touch()
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill9()
            return -9

    def consensus(self) -> str | None:
        p = self.out / "consensus.csv"
        return p.read_text(encoding="utf-8") if p.exists() else None

    def stats(self) -> dict:
        return json.loads((self.out / "mesh.json").read_text(encoding="utf-8"))


def until(cond, timeout_s: float = 10.0) -> bool:
    """Poll ``cond()`` every 50 ms until it is true (True) or ``timeout_s`` passed (False)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def units_column(text: str) -> set[str]:
    """Every unit id named in a consensus CSV text."""
    out: set[str] = set()
    for line in text.splitlines()[1:]:
        out |= set(line.rsplit(",", 1)[-1].split(";"))
    return out


def wait_identical(units: list[Unit], expect_units: set[str], timeout_s: float,
                   min_rows: int = 1) -> tuple[str, float]:
    """Wait until every unit has published all its trees and every unit's consensus.csv is the
    same text naming exactly ``expect_units``;
    returns (text, seconds waited). AssertionError with the last texts on timeout."""
    t0 = time.monotonic()
    texts: list[str | None] = []
    while time.monotonic() - t0 < timeout_s:
        texts = [u.consensus() for u in units]
        done = all((u.out / "published").exists() for u in units)
        if (done and texts[0] is not None and all(t == texts[0] for t in texts)
                and units_column(texts[0]) == expect_units
                and texts[0].count("\n") - 1 >= min_rows):
            return texts[0], time.monotonic() - t0
        for u in units:
            if u.proc is not None and u.proc.poll() is not None:
                raise AssertionError(f"{u.unit} exited early: {(u.out / 'log.txt').read_text()}")
        time.sleep(0.1)
    summary = [(u.unit, None if t is None else (t.count("\n"), sorted(units_column(t))))
               for u, t in zip(units, texts, strict=True)]
    raise AssertionError(f"no identical consensus within {timeout_s} s: {summary}")
