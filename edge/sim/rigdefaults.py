"""The default simulated vehicle's rig.toml (CONTRACT format): what ``edge simulate`` writes to
DIR/rig.toml and embeds in the recording unless the user passes their own rig."""

from __future__ import annotations

DEFAULT_RIG_TOML = """\
# Sensor geometry of the simulated forestry vehicle (base frame: REP-103, x forward, y left, z up)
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
