#!/usr/bin/env bash
# Remove the service and the software. Data in /var/lib/gazetable and config in /etc/gazetable
# are kept unless --purge is given (children's data: back it up or erase it deliberately).
set -euo pipefail
[[ $(id -u) -eq 0 ]] || { echo "uninstall.sh: run as root" >&2; exit 1; }
systemctl disable --now gazetable.service 2>/dev/null || true
rm -f /etc/systemd/system/gazetable.service /etc/udev/rules.d/99-gazetable.rules /usr/local/bin/gazetable
systemctl daemon-reload
rm -rf /opt/gazetable
if [[ "${1:-}" == "--purge" ]]; then
  rm -rf /var/lib/gazetable /etc/gazetable
  userdel gazetable 2>/dev/null || true
fi
echo "gazetable removed"
