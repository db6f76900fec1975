"""Where the daemon's status goes besides the log: a Zenoh put on
``forest/<site>/<unit>/status`` (JSON), through the mesh node when one is running, else a plain
Zenoh session of its own.

Zenoh configuration: ``zenoh_config`` (a JSON5 file) or the ``connect``/``listen`` endpoints of
``[daemon.mesh]``; multicast scouting is always switched off (explicit endpoints only).
"""

from __future__ import annotations

import json
import logging
from typing import Any, Protocol

from edge.daemon.config import DaemonMeshConfig
from edge.errors import ConfigError

log = logging.getLogger(__name__)


class StatusPublisher(Protocol):
    def publish(self, status: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


def status_key(site: str, unit: str) -> str:
    return f"forest/{site}/{unit}/status"


def zenoh_config(cfg: DaemonMeshConfig, source: str):
    """A ``zenoh.Config`` from ``cfg`` (multicast scouting off)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
        if not cfg.zenoh_config:
            conf.insert_json5("mode", json.dumps(cfg.mode))
            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
            conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        conf.insert_json5("scouting/multicast/enabled", "false")
    except (zenoh.ZError, OSError, ValueError) as exc:
        where = cfg.zenoh_config or "daemon.mesh"
        raise ConfigError(f"{source}: bad Zenoh configuration in {where}: {exc}") from exc
    return conf


class ZenohStatus:
    """Status puts from a Zenoh session of its own."""

    def __init__(self, cfg: DaemonMeshConfig, *, site: str, unit: str, source: str) -> None:
        import zenoh

        self.key = status_key(site, unit)
        try:
            self._session = zenoh.open(zenoh_config(cfg, source))
        except zenoh.ZError as exc:
            raise ConfigError(f"{source}: cannot open the Zenoh session: {exc}") from exc
        self._publisher = self._session.declare_publisher(self.key)
        self.published = 0
        log.info("status over Zenoh on %s", self.key)

    def publish(self, status: dict[str, Any]) -> None:
        try:
            self._publisher.put(json.dumps(status, separators=(",", ":")))
            self.published += 1
        except Exception as exc:  # a network hiccup costs one status message
            log.warning("status put on %s failed: %s", self.key, exc)

    def close(self) -> None:
        try:
            self._publisher.undeclare()
        finally:
            self._session.close()


class NullStatus:
    """No Zenoh (``[daemon.mesh] enabled = false``)."""

    published = 0

    def publish(self, status: dict[str, Any]) -> None:
        return None

    def close(self) -> None:
        return None


class MeshStatus:
    """Status merged into the mesh node's own status message (``MeshNode.publish_status``,
    sent on ``forest/<site>/<unit>/status`` every ``[mesh] status_interval_s``)."""

    def __init__(self, node) -> None:
        self.node = node
        self.published = 0

    def publish(self, status: dict[str, Any]) -> None:
        self.node.publish_status({"daemon": status})
        self.published += 1

    def close(self) -> None:
        return None  # the node is closed by its owner (the daemon), after the final summary
