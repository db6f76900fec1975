"""Config and rig files: defaults in code, unknown keys rejected by name."""

from __future__ import annotations

import pytest

from edge.errors import ConfigError
from edge.pipeline.config import EdgeConfig, load_config, parse_config
from edge.rig import load_rig, parse_rig, rotation_rpy_deg

CONTRACT_RIG = """
[lidar]
model = "VLP-16"
xyz = [0.25, 0.0, 1.05]
rpy_deg = [0.0, 0.0, 0.0]
range_sigma_m = 0.03
sigma_xyz_m = [0.01, 0.01, 0.01]
sigma_rpy_deg = [0.1, 0.1, 0.2]

[gnss]
xyz = [-0.30, 0.10, 1.60]
heading_sigma_deg = 0.2
time_offset_s = 0.0

[imu]
xyz = [0.0, 0.0, 0.5]
rpy_deg = [0.0, 0.0, 0.0]

[camera]
width = 1280
height = 800
fx = 800.0
fy = 800.0
cx = 640.0
cy = 400.0
dist = [0.0, 0.0, 0.0, 0.0, 0.0]
xyz = [0.30, 0.0, 0.90]
rpy_deg = [-90.0, 0.0, -90.0]
"""


def test_contract_rig_parses_and_round_trips() -> None:
    rig = parse_rig(CONTRACT_RIG)
    assert rig.lidar.model == "VLP-16" and rig.gnss.xyz == (-0.30, 0.10, 1.60)
    assert rig.camera.calibration().fx == 800.0
    assert parse_rig(rig.to_toml()) == rig


def test_camera_mount_looks_along_base_x() -> None:
    rig = parse_rig(CONTRACT_RIG)
    r = rig.camera.rotation()
    # optical z (forward) is base +x, optical x (right) is base -y, optical y (down) is base -z
    assert r @ [0, 0, 1] == pytest.approx([1, 0, 0], abs=1e-12)
    assert r @ [1, 0, 0] == pytest.approx([0, -1, 0], abs=1e-12)
    assert r @ [0, 1, 0] == pytest.approx([0, 0, -1], abs=1e-12)
    assert rotation_rpy_deg((0, 0, 90)) @ [1, 0, 0] == pytest.approx([0, 1, 0], abs=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[lidar]\nmodel="VLP-16"\nxyz=[0,0,0]\nrpy_deg=[0,0,0]\nrange_sigma=0.1\n',
            "unknown key 'lidar.range_sigma'",
        ),
        ('[lidar]\nmodel="VLP-16"\nxyz=[0,0,0]\n', "missing required key 'lidar.rpy_deg'"),
        ("[gnss]\nxyz=[0,0,0]\n", "missing required key 'lidar'"),
        ('[lidar]\nmodel="VLP-64"\nxyz=[0,0,0]\nrpy_deg=[0,0,0]\n', "'lidar.model' must be one of"),
        ('[lidar]\nmodel="VLP-16"\nxyz=[0,0]\nrpy_deg=[0,0,0]\n', "'lidar.xyz' must have 3"),
        (
            '[lidar]\nmodel="VLP-16"\nxyz=[0,0,"a"]\nrpy_deg=[0,0,0]\n',
            "'lidar.xyz' must be a number",
        ),
        ("[lidar\n", "not valid TOML"),
    ],
)
def test_bad_rigs_name_the_key_and_the_file(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=r"myrig\.toml") as exc:
        parse_rig(text, "myrig.toml")
    assert message in str(exc.value)


def test_config_defaults_and_overrides(tmp_path) -> None:
    assert load_config(None) == EdgeConfig()
    path = tmp_path / "edge.toml"
    path.write_text('[recording]\nchunk_seconds = 0.5\n[replay.topics]\n"/points" = "lidar"\n')
    cfg = load_config(path)
    assert cfg.recording.chunk_seconds == 0.5 and cfg.recording.compression == "zstd"
    assert cfg.replay.topics == {"/points": "lidar"}
    assert parse_config(cfg.to_toml()) == cfg


def test_config_unknown_key_is_named(tmp_path) -> None:
    path = tmp_path / "edge.toml"
    path.write_text("[recording]\nchunk_secs = 0.5\n")
    with pytest.raises(ConfigError, match=r"edge\.toml: unknown key 'recording\.chunk_secs'"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        load_rig(tmp_path / "absent.toml")
