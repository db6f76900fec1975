"""The windows between their preparation and their fusion: where each window's job runs (in this
process, in a worker of edge.pipeline.window_pool, or in parts in both) and the order its result
is fused in (window order, so the map is the same wherever the jobs ran). A window's camera
frame travels in its job and is detected where the job runs (a split window's before its parts
are sent, here or, with ``detect_here`` False, in a worker: the parts share the detections).
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from edge.pipeline.window_pool import WindowPool, WindowWorkerError
from edge.pipeline.window_stage import (
    DetectionJob,
    DetectionResult,
    WindowJob,
    WindowResult,
    WindowSettings,
    detected,
    merge_parts,
    run_window,
    with_detections,
)

if TYPE_CHECKING:
    from drivers.messages import CameraFrame

log = logging.getLogger(__name__)


@dataclass
class PendingWindow:
    """A window between its job and its fusion: what the pipeline counted for it (applied when
    it is fused, before the job's own counts), its job (until it runs or is sent), and the job's
    result or, sent to a worker, its Future; ``antenna_en``: the GNSS antenna (E, N) m at the
    window's mid time, for the tree map's heading check."""

    t_last_ns: int
    counters: Counter[str]
    result: WindowResult | None = None
    future: Future[WindowResult] | None = None
    job: WindowJob | None = None
    antenna_en: np.ndarray | None = None


class WindowQueue:
    """Windows in (``add``), fused in window order through ``fuse``.

    ``workers`` = 0: each window runs here as it comes and is fused at once. Otherwise jobs go
    to the workers round robin and are fused once their results are back (``poll`` folds in
    what is ready); at most ``max_pending`` windows wait, and when the workers fall behind this
    process takes the newest job not sent yet itself. ``split``: a window that comes while none
    is waiting is run at once in parts, one here and one in each worker (``WindowJob.part``).
    ``detect_here`` False: no frame is detected in this process (a split window's goes to the
    first worker first, and only windows without a frame are taken over from the workers), so
    that this process never opens the detector. Seconds waited for the workers go into
    ``timings["worker_wait"]``."""

    #: jobs in a worker's pipe or in progress at most: the others wait here, so that this
    #: process can take them itself when the workers fall behind (``_collect``)
    IN_FLIGHT_PER_WORKER = 2

    def __init__(self, settings: WindowSettings, workers: int, *, max_pending: int, split: bool,
                 fuse: Callable[[PendingWindow], None], timings: Counter[str],
                 detect_here: bool = True) -> None:
        self.settings = settings
        self.detect_here = detect_here
        self.max_pending = max_pending
        self.split = split
        self.windows_split = 0  # windows run in parts
        #: frames sent for detection before their window was complete (``detect_early``), and
        #: those whose window used the result
        self.early_detections = 0
        self.early_used = 0
        self._early: dict[int, Future[DetectionResult]] = {}  # by the frame's time
        self._fuse = fuse
        self._timings = timings
        self._pools = [WindowPool(settings) for _ in range(workers)]
        self._pending: deque[PendingWindow] = deque()
        self._sent = 0  # jobs submitted to the workers (round robin)
        self._replies = 0  # the workers' replies when ``poll`` last looked

    def __len__(self) -> int:
        """Windows waiting for their result or their fusion."""
        return len(self._pending)

    def add(self, pending: PendingWindow) -> None:
        """Run or queue a window's job (see the class doc)."""
        if not self._pools:
            self._run_here(pending)
            self._fuse(pending)
            return
        self._pending.append(pending)
        early = self._take_early(pending.job)
        if self.split and len(self._pending) == 1:
            self._run_split(pending, early)
        self._send()
        self._collect(block_above=self.max_pending)

    def detect_early(self, frame: CameraFrame) -> None:
        """Have the first worker detect ``frame`` now, ahead of the window that is to take it
        (with ``detect_here`` False; a frame sent once is not sent again): a split window whose
        frame it is then waits only for what is left of its detection. A window that is not
        split leaves it unused (its worker detects the frame with the job)."""
        if self.detect_here or not self._pools or frame.sensor_ns in self._early:
            return
        self._early[frame.sensor_ns] = self._pools[0].submit(DetectionJob(frame))
        self.early_detections += 1

    def _take_early(self, job: WindowJob | None) -> Future[DetectionResult] | None:
        """The early detection of ``job``'s frame, if any, taken; those of earlier frames,
        which no later window takes, are dropped."""
        if job is None or job.frame is None or not self._early:
            return None
        t = job.frame.sensor_ns
        for stale in [k for k in self._early if k < t]:
            del self._early[stale]
        return self._early.pop(t, None)

    def poll(self) -> int:
        """Send what can be sent and fuse the windows whose results are in; returns the windows
        fused. Nothing changes between two replies of the workers (``add`` sends and fuses
        what it can itself), so a poll without a new reply returns at once."""
        replies = sum(pool.replies for pool in self._pools)
        if replies == self._replies:
            return 0
        self._replies = replies
        self._send()
        return self._collect(block_above=None)

    def settle(self, windows: int) -> None:
        """Wait until at most ``windows`` windows are left unfused (the older ones fused)."""
        self._collect(block_above=windows)

    def drain(self) -> None:
        """Wait for every window and fuse it."""
        self._collect(block_above=0)

    def close(self) -> None:
        """Stop the workers (idempotent); windows not yet fused are dropped."""
        for pool in self._pools:
            pool.close()
        self._pools = []
        self._pending.clear()
        self._early.clear()

    def _send(self) -> None:
        """Submit the queued windows' jobs to the workers, in window order, while fewer than
        ``IN_FLIGHT_PER_WORKER`` per worker are in flight."""
        in_flight = sum(p.future is not None and not p.future.done() for p in self._pending)
        for pending in self._pending:
            if pending.job is None:
                continue
            if in_flight >= self.IN_FLIGHT_PER_WORKER * len(self._pools):
                return
            self._submit(pending)
            in_flight += 1

    def _submit(self, pending: PendingWindow) -> None:
        """Send a window's job to the next worker (round robin)."""
        self._sent += 1
        pending.future = self._pools[self._sent % len(self._pools)].submit(pending.job)
        pending.job = None

    def _run_here(self, pending: PendingWindow) -> None:
        """Run a window's job in this process."""
        job, pending.job = pending.job, None
        assert job is not None
        pending.result = self._result_of(pending, lambda: run_window(job, self.settings))

    def _run_split(self, pending: PendingWindow,
                   early: Future[DetectionResult] | None = None) -> None:
        """Run a window's job in parts, the first here while the workers run the others (none
        of them has another job: nothing else is waiting), and join their results. Its frame
        is detected first, for all parts: here, or in the first worker (``detect_here``;
        ``early``: the frame's detection sent ahead, ``detect_early``)."""
        job, pending.job = pending.job, None
        assert job is not None
        camera: Counter[str] = Counter()
        seconds: Counter[str] = Counter()
        try:
            if self.detect_here or job.frame is None:
                job = with_detections(job, self.settings, camera, seconds)
            else:
                start = time.perf_counter()
                if early is not None:
                    self.early_used += 1
                else:
                    early = self._pools[0].submit(DetectionJob(job.frame))
                found = early.result()
                self._timings["worker_wait"] += time.perf_counter() - start
                job, camera, seconds = detected(job, found.found), found.camera, found.seconds
        except WindowWorkerError:
            raise
        except Exception as exc:
            pending.result = self._failed(pending, exc)
            return
        n = 1 + len(self._pools)
        futures = [pool.submit(replace(job, part=(k, n))) for k, pool in enumerate(self._pools, 1)]
        here = self._result_of(pending, lambda: run_window(replace(job, part=(0, n)),
                                                           self.settings))
        start = time.perf_counter()
        parts = [here, *(self._result_of(pending, f.result) for f in futures)]
        self._timings["worker_wait"] += time.perf_counter() - start
        failed = [p for p in parts if p.counters["windows_failed"]]
        pending.result = failed[0] if failed else merge_parts(parts)
        pending.result.camera.update(camera)
        pending.result.seconds.update(seconds)
        self.windows_split += 1

    def _result_of(self, pending: PendingWindow, result: Callable[[], WindowResult]
                   ) -> WindowResult:
        """``result()``, the window stage's result for ``pending``; where the stage raised, the
        window is logged and counted (``windows_failed``) and measures nothing, wherever it ran,
        and the run goes on. A worker that is gone (WindowWorkerError) is raised."""
        try:
            return result()
        except WindowWorkerError:
            raise
        except Exception as exc:
            return self._failed(pending, exc)

    @staticmethod
    def _failed(pending: PendingWindow, exc: Exception) -> WindowResult:
        """A failed window's result (logged; counted ``windows_failed``; measures nothing)."""
        log.error("window ending at %d ns: the window stage failed (%s: %s); window skipped",
                  pending.t_last_ns, type(exc).__name__, exc)
        return WindowResult(Counter(windows_failed=1), Counter(), [], None, Counter())

    def _collect(self, block_above: int | None) -> int:
        """Fuse finished windows from the front of the queue; with ``block_above``, wait for
        the oldest while more than that many are queued. Returns the windows fused."""
        done = 0
        while self._pending:
            head = self._pending[0]
            must = block_above is not None and len(self._pending) > block_above
            if head.result is None and (head.future is None or not head.future.done()):
                if not must:
                    break
                # rather than wait for the workers, take the newest job not sent yet (the
                # workers go on with theirs; the results are the same wherever a job runs)
                unsent = [p for p in self._pending if p.job is not None
                          and (self.detect_here or p.job.frame is None)]
                if unsent:
                    self._run_here(unsent[-1])
                    self._send()
                    continue
                if head.job is not None:  # its frame may not be detected here: a worker's
                    self._submit(head)
            if head.future is not None:
                start = time.perf_counter()
                head.result = self._result_of(head, head.future.result)
                self._timings["worker_wait"] += time.perf_counter() - start
                head.future = None
            self._pending.popleft()
            self._fuse(head)
            done += 1
        return done
