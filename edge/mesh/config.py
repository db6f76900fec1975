"""The ``[mesh]`` config section: publishing cadence, decoder limits and consensus settings.

Plain numbers and strings only (built by :func:`edge.tomlconf.from_mapping`). Times in seconds,
lengths in metres, DBH in centimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

from edge.errors import ConfigError


@dataclass(frozen=True)
class MeshConfig:
    """How a unit takes part in the mesh.

    publish_interval_s: at most one summary (delta) message per this interval; changes in between
        are coalesced (a tree changed twice goes out once, with its latest state).
    full_refresh_s: every this many seconds all own trees (and tombstones) go out again, so a peer
        that lost messages converges without asking.
    status_interval_s: cadence of the status message (JSON) while the node runs.
    max_batch: trees per message at most (a longer change set is split); the decoder rejects a
        message claiming more.
    max_messages_per_s / burst_messages: per-unit token bucket on received messages; beyond it a
        message is dropped and counted as ``flood`` (a full refresh repairs what a real unit lost).
    max_trees_per_unit: a unit announcing more distinct trees is capped (``too_many_trees``).
    max_abs_coordinate_m: |east|, |north| beyond this (site frame) is ``absurd_coordinate``.
    min_sigma_pos_m / min_sigma_dbh_cm: smaller sigmas are implausible (``sigma_too_small``).
    max_dbh_cm: larger DBH values are ``absurd_dbh``.
    gate_probability: chi-square probability (3 dof: east, north, dbh) of the cross-unit gate.
    gate_max_distance_m: two units' trees further apart than this are never one tree.
    offset_share: share of a unit's systematic position variance modelled as one offset common to
        all its trees of the run (the rest stays independent per tree). GNSS biases are
        Gauss-Markov with tau 5-15 s: over a run of T s about 2 tau / T of their variance is a
        constant offset, so 0.3 suits runs of about a minute; 0 switches the offsets off.
    offset_min_trees: a unit needs this many trees shared with others to get an offset estimate.
    dbh_shared_share: share of the smallest systematic DBH variance among the units that see a
        tree taken as common to all of them (kept as a floor in the consensus; the rest is fused
        as independent). 1: units on parallel lanes see a stem from opposite sides, where the
        shape error of a circle fit is the same.
    """

    publish_interval_s: float = 0.25
    full_refresh_s: float = 5.0
    status_interval_s: float = 1.0
    max_batch: int = 1000
    max_messages_per_s: float = 100.0
    burst_messages: int = 400
    max_trees_per_unit: int = 100_000
    max_abs_coordinate_m: float = 50_000.0
    min_sigma_pos_m: float = 0.001
    min_sigma_dbh_cm: float = 0.01
    max_dbh_cm: float = 400.0
    gate_probability: float = 0.9999
    gate_max_distance_m: float = 1.0
    offset_share: float = 0.3
    offset_min_trees: int = 3
    dbh_shared_share: float = 1.0

    def __post_init__(self) -> None:
        positive = (
            "publish_interval_s", "full_refresh_s", "status_interval_s", "max_messages_per_s",
            "max_abs_coordinate_m", "min_sigma_pos_m", "min_sigma_dbh_cm", "max_dbh_cm",
            "gate_max_distance_m",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"mesh.{name} = {getattr(self, name)}: must be > 0")
        for name in ("max_batch", "burst_messages", "max_trees_per_unit", "offset_min_trees"):
            if getattr(self, name) < 1:
                raise ConfigError(f"mesh.{name} = {getattr(self, name)}: must be >= 1")
        if not 0.0 < self.gate_probability < 1.0:
            raise ConfigError(f"mesh.gate_probability = {self.gate_probability}: must be in (0, 1)")
        if not 0.0 <= self.dbh_shared_share <= 1.0:
            raise ConfigError(
                f"mesh.dbh_shared_share = {self.dbh_shared_share}: must be in [0, 1]"
            )
        if not 0.0 <= self.offset_share < 1.0:
            raise ConfigError(f"mesh.offset_share = {self.offset_share}: must be in [0, 1)")
        if self.max_batch > 65535:
            raise ConfigError(f"mesh.max_batch = {self.max_batch}: at most 65535 (u16 count)")
