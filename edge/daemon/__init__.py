"""The live daemon on an edge box (``edge run --config F``): one process, a thread per driver,
bounded queues with explicit drop policies, the pipeline thread, the rotating recorder with a
free-disk floor, graceful shutdown, periodic status (log, Zenoh, status.json) and sd_notify.

Modules: ``config`` (the ``[daemon]`` section), ``queues`` (the per-kind bounded queue),
``recording`` (size rotation, disk floor), ``camera`` (a camera from a recording), ``status``
(Zenoh status), ``systemd`` (sd_notify), ``logs`` (journald-friendly logging), ``procstats``
(CPU, RSS), ``daemon`` (the wiring: :class:`Daemon`, :func:`run_daemon`).
"""

from edge.daemon.config import DaemonConfig

__all__ = ["DaemonConfig"]
