#!/usr/bin/env bash
# Install edge on an edge box (Debian/Ubuntu, systemd): a venv in /opt/edge, the service user,
# the config in /etc/edge, udev rules, and the systemd unit. Run as root from the repository:
#   sudo deploy/install.sh [--with-oak] [--no-start]
# Idempotent: a second run upgrades the package and keeps /etc/edge files that already exist.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
prefix=/opt/edge
extras="sim"
start=1
for arg in "$@"; do
  case "$arg" in
    --with-oak) extras="sim,oak" ;;
    --no-start) start=0 ;;
    -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $arg" >&2; exit 2 ;;
  esac
done
if [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo)" >&2
  exit 2
fi

# The service user: no login, in the groups that own serial ports and USB devices.
getent group plugdev >/dev/null || groupadd --system plugdev
getent passwd edge >/dev/null || \
  useradd --system --home-dir /var/lib/edge --shell /usr/sbin/nologin --user-group edge
usermod -a -G dialout,plugdev edge

# The software.
python3 -m venv "$prefix/venv"
"$prefix/venv/bin/python" -m pip install -q --upgrade pip
"$prefix/venv/bin/python" -m pip install -q "$repo[$extras]"
install -m 0644 "$repo/README.md" "$prefix/README.md"

# Configuration (kept when present).
install -d -m 0755 /etc/edge /etc/edge/zenoh
[ -e /etc/edge/edge.toml ] || install -m 0644 "$here/edge.toml" /etc/edge/edge.toml
for f in "$here"/zenoh/*.json5; do
  [ -e "/etc/edge/zenoh/$(basename "$f")" ] || install -m 0644 "$f" /etc/edge/zenoh/
done
if [ ! -e /etc/edge/rig.toml ]; then
  echo "install.sh: write /etc/edge/rig.toml (the vehicle's sensor geometry) before starting" >&2
  start=0
fi
install -d -m 0750 -o edge -g edge /var/lib/edge

# Devices and the service.
install -m 0644 "$here/udev/70-edge.rules" /etc/udev/rules.d/70-edge.rules
udevadm control --reload || true
udevadm trigger || true
install -m 0644 "$here/edge.service" /etc/systemd/system/edge.service
systemd-analyze verify /etc/systemd/system/edge.service
systemctl daemon-reload
systemctl enable edge.service
if [ "$start" -eq 1 ]; then
  systemctl restart edge.service
  systemctl --no-pager status edge.service || true
fi
echo "edge installed: journalctl -u edge -f; outputs in /var/lib/edge"
