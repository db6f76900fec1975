"""Mutual TLS with deploy/zenoh/tls-peer.json5: units whose certificates the site CA signed form
the mesh; a unit with a certificate from another CA cannot join (it sees nobody, nobody sees it).
Certificates are made here with the openssl CLI; real Zenoh sessions in separate processes."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from mesh_harness import Unit, free_ports, wait_identical

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "tls-peer.json5"
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def _run(*args: str, cwd: Path) -> None:
    subprocess.run(args, cwd=cwd, check=True, capture_output=True)


def _ca(d: Path, name: str) -> None:
    _run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-keyout", f"{name}.key", "-out", f"{name}.pem", "-subj", f"/CN={name}", cwd=d)


def _leaf(d: Path, ca: str, name: str) -> None:
    (d / f"{name}.ext").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    _run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key",
         "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    _run("openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey",
         f"{ca}.key", "-CAcreateserial", "-out", f"{name}.pem", "-days", "2",
         "-extfile", f"{name}.ext", cwd=d)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    _ca(d, "siteca")
    _ca(d, "rogueca")
    for unit in ("u0", "u1"):
        _leaf(d, "siteca", unit)
    _leaf(d, "rogueca", "u2")
    return d


def _overrides(certs: Path, unit: str, ca: str, listen: int, connect: list[int]) -> list[str]:
    tls = {
        "root_ca_certificate": str(certs / f"{ca}.pem"),
        "listen_private_key": str(certs / f"{unit}.key"),
        "listen_certificate": str(certs / f"{unit}.pem"),
        "connect_private_key": str(certs / f"{unit}.key"),
        "connect_certificate": str(certs / f"{unit}.pem"),
    }
    sets = [f"listen/endpoints={json.dumps([f'tls/127.0.0.1:{listen}'])}",
            f"connect/endpoints={json.dumps([f'tls/127.0.0.1:{p}' for p in connect])}"]
    sets += [f"transport/link/tls/{k}={json.dumps(v)}" for k, v in tls.items()]
    return [x for s in sets for x in ("--set", s)]


def test_only_units_with_site_certificates_join(tmp_path, certs):
    p = free_ports(3)
    specs = [("u0", "siteca", p[0], []), ("u1", "siteca", p[1], [p[0]]),
             ("u2", "rogueca", p[2], [p[0], p[1]])]
    units = [Unit(tmp_path / unit, DEPLOY, unit, f"9:{k}", *_overrides(certs, unit, ca, lp, cp))
             for k, (unit, ca, lp, cp) in enumerate(specs)]
    try:
        text, _ = wait_identical(units[:2], {"u0", "u1"}, 20.0, min_rows=10)
        time.sleep(3.0)  # the rogue keeps retrying meanwhile
        assert [u.consensus() for u in units[:2]] == [text, text]
        rogue = units[2].consensus()
        assert rogue is not None and "u0" not in rogue and "u1" not in rogue
    finally:
        for u in units:
            u.stop()
    for u in units[:2]:
        st = u.stats()
        assert "u2" not in st["units_held"] and "u2" not in st["peers_alive"]
    assert units[2].stats()["peers_alive"] == []
