"""deploy/: the systemd unit passes ``systemd-analyze verify`` (and its offline security
assessment stays below a threshold), the example edge.toml is a valid daemon config, the udev
rules are well-formed, the install script parses."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge.daemon.config import check_daemon_config
from edge.pipeline.config import load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd = pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed")


def _unit_for_here(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this environment's ``edge`` (verify checks that the
    binary exists); everything else byte for byte."""
    edge = Path(sys.executable).with_name("edge")
    assert edge.exists(), f"{edge}: install the package (pip install -e .)"
    text = (DEPLOY / "edge.service").read_text()
    assert "ExecStart=/opt/edge/venv/bin/edge run --config /etc/edge/edge.toml" in text
    unit = tmp_path / "edge.service"
    unit.write_text(text.replace("/opt/edge/venv/bin/edge", str(edge)))
    return unit


@needs_systemd
def test_unit_verifies_without_warnings(tmp_path):
    unit = _unit_for_here(tmp_path)
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)],
        capture_output=True, text=True, timeout=60,
    )
    ours = [line for line in (proc.stdout + proc.stderr).splitlines() if "edge.service" in line]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr


def test_unit_is_notify_with_watchdog_and_hardening():
    text = (DEPLOY / "edge.service").read_text()
    keys = dict(re.findall(r"^(\w+)=(.*)$", text, flags=re.M))
    assert keys["Type"] == "notify" and keys["Restart"] == "on-failure"
    assert int(keys["WatchdogSec"]) > 0
    assert keys["ProtectSystem"] == "strict" and keys["NoNewPrivileges"] == "yes"
    assert "/var/lib/edge" in keys["ReadWritePaths"]
    assert "dialout" in keys["SupplementaryGroups"] and "plugdev" in keys["SupplementaryGroups"]


@needs_systemd
def test_unit_security_exposure_is_low(tmp_path):
    unit = _unit_for_here(tmp_path)
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "security", "--offline=yes", "--threshold=40", "--no-pager", str(unit)],
        capture_output=True, text=True, timeout=60,
    )
    match = re.search(r"Overall exposure level for edge\.service: ([\d.]+)", proc.stdout)
    if match is None:
        pytest.skip(f"this systemd-analyze has no offline security assessment: {proc.stderr}")
    assert float(match.group(1)) <= 4.0, proc.stdout


def test_example_config_is_a_valid_daemon_config():
    cfg = load_config(DEPLOY / "edge.toml")
    check_daemon_config(cfg.daemon, "deploy/edge.toml")
    assert cfg.daemon.gnss.port == "/dev/gnss0" and cfg.daemon.imu.port == "/dev/imu0"
    assert cfg.daemon.camera.source == "oak" and cfg.daemon.mesh.enabled
    zenoh = Path(cfg.daemon.mesh.zenoh_config).name
    assert (DEPLOY / "zenoh" / zenoh).is_file()


def test_udev_rules_name_the_oak_and_the_serial_links():
    rules = (DEPLOY / "udev" / "70-edge.rules").read_text()
    lines = [ln for ln in rules.splitlines() if ln.strip() and not ln.startswith("#")]
    for line in lines:
        for part in (p.strip() for p in line.split(",")):
            assert re.fullmatch(r'[A-Z]+(\{\w+\})?(==|!=|\+=|=)"[^"]*"', part), part
    assert any('ATTRS{idVendor}=="03e7"' in ln and 'GROUP="plugdev"' in ln for ln in lines)
    assert any('SYMLINK+="gnss0"' in ln for ln in lines)
    assert any('SYMLINK+="imu0"' in ln for ln in lines)


def test_install_script_parses():
    proc = subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
