"""Three units replay three lanes of one simulated forest with ``edge replay --zenoh`` at the same
time (separate processes, real Zenoh sessions on loopback): their consensus.csv must be
identical, name every unit, beat the best single unit's sigma where several units saw a tree,
keep the truth inside its 95 % intervals, and use at most 40 B per tree on the wire.

The three 30 s recordings are simulated once and kept in pytest's cache folder
(.pytest_cache/d/mesh_lanes_s301_30s_<digest of the simulator sources>) for later sessions.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from mesh_eval import evaluate
from mesh_harness import free_ports, peer_config, units_column

from edge.mesh import wire
from edge.mesh.config import MeshConfig
from edge.mesh.consensus import reconcile
from edge.mesh.replay import read_summaries
from edge.mesh.state import MeshState
from edge.outputs.inventory import format_inventory, rows_from_trees

SEED, SECONDS = 301, 30
ORIGIN = (61.8474, 24.2948, 180.0)  # edge.sim's default site origin: the truth's frame


def _edge(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from edge.cli.main import main; sys.exit(main())",
            *args]


def _simulator_digest() -> str:
    """A digest of the simulator's and drivers' sources: a cached lane is reused only while the
    code that wrote it is unchanged."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted([*(root / "edge" / "sim").rglob("*.py"), *(root / "drivers").rglob("*.py")]):
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


@pytest.fixture(scope="session")
def lanes(request) -> list[Path]:
    cache = Path(request.config.cache.mkdir(
        f"mesh_lanes_s{SEED}_{SECONDS}s_{_simulator_digest()}"))
    dirs = [cache / f"lane{k}" for k in range(3)]
    procs = [
        subprocess.Popen(_edge("simulate", "--out", str(d), "--seed", str(SEED), "--lanes", "3",
                               "--lane", str(k), "--seconds", str(SECONDS), "--camera", "off",
                               "--quiet"), stdout=subprocess.DEVNULL)
        for k, d in enumerate(dirs) if not (d / "truth.csv").exists()
    ]
    for p in procs:
        assert p.wait(timeout=900) == 0
    return dirs


@pytest.fixture(scope="module")
def fleet(lanes, tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("fleet")
    (d / "edge.toml").write_text(
        f'[site]\nname = "plot{SEED}"\norigin = [{ORIGIN[0]}, {ORIGIN[1]}, {ORIGIN[2]}]\n'
        "[mesh]\npublish_interval_s = 0.25\n", encoding="utf-8")
    p = free_ports(3)
    cfgs = [peer_config(d / f"u{k}.json5", p[k], p[:k]) for k in range(3)]
    outs = [d / f"out{k}" for k in range(3)]
    procs = [
        subprocess.Popen(
            _edge("replay", str(lanes[k] / "recording.mcap"), "--out", str(outs[k]),
                  "--config", str(d / "edge.toml"), "--zenoh", str(cfgs[k]), "--unit", f"u{k}",
                  "--linger", "4"),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for k in range(3)
    ]
    for proc in procs:
        out, _ = proc.communicate(timeout=900)
        assert proc.returncode == 0, out.decode()
    return outs


def test_three_units_write_the_same_consensus(fleet):
    texts = [(o / "consensus.csv").read_text(encoding="utf-8") for o in fleet]
    assert texts[0] == texts[1] == texts[2]
    assert units_column(texts[0]) == {"u0", "u1", "u2"}
    rows = [line.split(",") for line in texts[0].splitlines()[1:]]
    assert sum(";" in r[-1] for r in rows) >= 3, "no tree seen by two units"
    own = sum(len((o / "inventory.csv").read_text().splitlines()) - 1 for o in fleet)
    assert len(rows) < own, "shared trees were not merged"


def test_consensus_is_more_certain_and_still_honest(fleet, lanes):
    res = evaluate(fleet[0] / "consensus.csv", lanes[0] / "truth.csv",
                   [o / "inventory.csv" for o in fleet])
    assert res["multi_unit"] >= 3
    assert max(res["sigma_ratio_pos"]) < 1.0
    assert max(res["sigma_ratio_dbh"]) <= 1.0 + 1e-3  # never worse (CSV rounding aside)
    assert res["multi_position_coverage_95"] >= 0.8
    assert res["multi_dbh_coverage_95"] >= 0.8


def test_wire_budget_and_clean_input(fleet):
    for o in fleet:
        st = json.loads((o / "mesh.json").read_text())
        header = wire.HEADER.size * st["messages_sent"]
        assert st["records_sent"] > 0
        assert (st["bytes_sent"] - header) / st["records_sent"] == wire.RECORD.itemsize <= 40
        assert st["rejected"] == {}
        assert len(st["offsets"]) == 3
        report = json.loads((o / "report.json").read_text())
        assert report["mesh"]["consensus_trees"] == st["consensus_trees"]


def test_consensus_recomputes_offline_from_the_summaries(fleet):
    messages = read_summaries(fleet[1] / "summaries.bin")
    state = MeshState(MeshConfig(), wire.origin_crc(ORIGIN))
    for unit, payload in messages:
        state.ingest_payload(unit, payload, 0.0, rate_limit=False)
    trees = reconcile(state.snapshot(), MeshConfig()).trees
    text = format_inventory(rows_from_trees(trees, ORIGIN))
    assert text == (fleet[1] / "consensus.csv").read_text(encoding="utf-8")


def test_zenoh_without_a_shared_site_origin_is_a_clear_error(lanes, tmp_path, capsys):
    from edge.cli.main import main

    cfg = peer_config(tmp_path / "z.json5", free_ports(1)[0], [])
    rc = main(["replay", str(lanes[0] / "recording.mcap"), "--out", str(tmp_path / "o"),
               "--zenoh", str(cfg)])
    assert rc == 2
    assert "[site] origin" in capsys.readouterr().err
