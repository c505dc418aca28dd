#!/usr/bin/env bash
# Install gazetable on a table PC: venv under /opt/gazetable, config in /etc/gazetable, data in
# /var/lib/gazetable, the pinned model, udev rules and the systemd unit (enabled, not started).
# Run as root from a checkout: sudo deploy/install.sh [--start]
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=/opt/gazetable
USER_NAME=gazetable
CONFIG=/etc/gazetable/config.toml
export DEPTHAI_PROTOCOL=usb DEPTHAI_TELEMETRY=0
[[ $(id -u) -eq 0 ]] || { echo "install.sh: run as root" >&2; exit 1; }

grep -v '^#' "$SRC/deploy/apt-packages.txt" | grep -v chromium | xargs apt-get install -y -qq --no-install-recommends python3-venv
id "$USER_NAME" >/dev/null 2>&1 || useradd --system --home-dir /var/lib/gazetable --shell /usr/sbin/nologin "$USER_NAME"
usermod -aG video,dialout "$USER_NAME"

mkdir -p "$PREFIX" /etc/gazetable /var/lib/gazetable
rsync -a --delete --exclude .venv --exclude .git "$SRC/" "$PREFIX/src/"
python3 -m venv "$PREFIX/venv"
"$PREFIX/venv/bin/pip" install -q -c "$PREFIX/src/constraints.txt" "$PREFIX/src"
GAZETABLE_DATA_DIR=/var/lib/gazetable "$PREFIX/venv/bin/gazetable" models fetch
[[ -f $CONFIG ]] || install -m 0640 -g "$USER_NAME" "$SRC/deploy/example-config.toml" "$CONFIG"
chown -R "$USER_NAME:$USER_NAME" /var/lib/gazetable

ln -sf "$PREFIX/venv/bin/gazetable" /usr/local/bin/gazetable
# the generic OAK rule; `gazetable devices udev` writes the table's own (kept on reinstall)
[[ -f /etc/udev/rules.d/99-gazetable.rules ]] || install -m 0644 "$SRC/deploy/99-gazetable.rules" /etc/udev/rules.d/99-gazetable.rules
udevadm control --reload-rules && udevadm trigger || true
sed -e "s#@VENV@#$PREFIX/venv#g" -e "s#@CONFIG@#$CONFIG#g" -e "s#@USER@#$USER_NAME#g" \
  "$SRC/deploy/gazetable.service.in" > /etc/systemd/system/gazetable.service
systemctl daemon-reload
systemctl enable gazetable.service
[[ "${1:-}" == "--start" ]] && systemctl restart gazetable.service
echo "installed; next (README, Operator's guide): gazetable devices, devices config --out $CONFIG, devices udev,"
echo "the board wizard (gazetable calibrate board / capture / run), gazetable calibrate sync, gazetable doctor,"
echo "then 'systemctl start gazetable'"
