"""Multi-unit reconciliation over Zenoh: every unit shares the summaries of its own trees, every
unit computes the same consensus map from the same set of summaries.

Modules, one concern each:

- :mod:`edge.mesh.config`    ``MeshConfig``, the ``[mesh]`` config section.
- :mod:`edge.mesh.wire`      the versioned compact codec (30 B header + 39 B per tree, batched)
                             and its validating decoder (rejects and counts bad input).
- :mod:`edge.mesh.keys`      the key space ``forest/<site>/<unit>/{summary,status,state,alive}``.
- :mod:`edge.mesh.state`     the latest record per (unit, tree): versions, epochs, tombstones,
                             flood limits; idempotent and order independent.
- :mod:`edge.mesh.resync`    when a unit that lost some of a peer's messages asks for its state
                             again (the digest its status announces).
- :mod:`edge.mesh.offsets`   the per-unit GNSS offsets and the joint position solution.
- :mod:`edge.mesh.consensus` gated association across units and the deterministic fusion.
- :mod:`edge.mesh.evidence`  own trees and their systematic shares from a tree map.
- :mod:`edge.mesh.node`      the Zenoh participant (publisher, subscriber, liveliness token,
                             queryable, status), used by ``edge replay --zenoh`` and the daemon.
- :mod:`edge.mesh.replay`    the replay's hook: publish while replaying, linger, write
                             consensus.csv, mesh.json and summaries.bin.

The API for the daemon and the replay (all thread safe; frames: site ENU metres, which every unit
must share: set the same ``[site] origin`` on every unit)::

    from edge.mesh import MeshNode, MeshConfig
    node = MeshNode("deploy/zenoh/peer.json5", site="stand7", unit="harvester1",
                    origin=(lat, lon, h), config=MeshConfig())
    node.publish(trees)             # list[edge.fusion.estimate.TreeEstimate]: own trees, any time;
                                    # only changed trees go out, rate-limited, with full refreshes
    node.flush(full=False)          # send queued changes now if the rate limit allows;
                                    # full=True: every own tree now (end of a run)
    node.publish_status({"state": "running"})   # JSON-able dict -> forest/<site>/<unit>/status
    node.peer_status()              # {unit: latest status dict} of the peers alive now
    rows = node.consensus_rows()    # list[edge.outputs.inventory.InventoryRow], the consensus now
    node.stats()                    # dict: bytes/messages sent and received, rejections, offsets
    node.close()                    # undeclares the token (peers see the unit leave), closes

``consensus_rows`` can be written with ``edge.outputs.inventory.write_inventory`` (consensus.csv
has the inventory's columns; ``units`` lists the contributing unit ids).
"""

from edge.mesh.config import MeshConfig

__all__ = ["MeshConfig", "MeshNode"]


def __getattr__(name: str):
    if name == "MeshNode":  # imports zenoh only when a node is wanted
        from edge.mesh.node import MeshNode

        return MeshNode
    raise AttributeError(name)
