#!/usr/bin/env bash
# Install vimu-mav as a systemd service on Raspberry Pi OS (64-bit, bookworm, Python 3.11).
#
#     sudo ./systemd/install.sh            # from a checkout of the repository
#
# What it does (each step is idempotent; an existing /etc/vimu-mav/vimu-mav.toml is kept):
#   1. python3-venv from apt; a virtual environment /opt/vimu-mav/venv with vimu-mav installed into it
#   2. a system user and group "vimu", member of "dialout" (serial ports)
#   3. /etc/vimu-mav/vimu-mav.toml from config/vimu-mav.toml (edit it, then `vimu-mav check-config`)
#   4. the udev rule (/dev/vimu-board) and the unit, verified; the service enabled and started
# Options: --no-start (install and enable, do not start), --uart (enable the Pi's UART for the autopilot
# link and remove the serial console; needs a reboot).
set -euo pipefail

PREFIX=/opt/vimu-mav
VENV=$PREFIX/venv
ETC=/etc/vimu-mav
UNIT=/etc/systemd/system/vimu-mav.service
RULE=/etc/udev/rules.d/99-vimu-board.rules
SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
START=1
UART=0
for arg in "$@"; do
  case "$arg" in
    --no-start) START=0 ;;
    --uart) UART=1 ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    *) echo "unknown option: $arg" >&2; exit 2 ;;
  esac
done

if [ "$(id -u)" -ne 0 ]; then
  echo "run as root: sudo $0 $*" >&2
  exit 1
fi

step() { printf '\n==> %s\n' "$*"; }

step "packages"
apt-get update -qq
apt-get install -y -qq python3 python3-venv python3-pip

step "user vimu (groups: vimu, dialout)"
if ! id -u vimu >/dev/null 2>&1; then
  useradd --system --user-group --home-dir /var/lib/vimu-mav --no-create-home \
          --shell /usr/sbin/nologin --comment "vimu-mav service" vimu
fi
usermod -a -G dialout vimu

step "virtual environment $VENV"
install -d -m 0755 "$PREFIX"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip
"$VENV/bin/python" -m pip install --quiet "$SRC"
install -d -m 0755 "$PREFIX/docs"
install -m 0644 "$SRC"/docs/*.md "$PREFIX/docs/"
"$VENV/bin/vimu-mav" --version

step "configuration $ETC"
install -d -m 0750 -o root -g vimu "$ETC"
if [ ! -f "$ETC/vimu-mav.toml" ]; then
  install -m 0640 -o root -g vimu "$SRC/config/vimu-mav.toml" "$ETC/vimu-mav.toml"
  echo "installed $ETC/vimu-mav.toml: edit the [[imu]] rotations and the endpoints for this vehicle"
else
  echo "keeping the existing $ETC/vimu-mav.toml"
fi
"$VENV/bin/vimu-mav" check-config "$ETC/vimu-mav.toml"

step "udev rule $RULE"
install -m 0644 "$SRC/systemd/99-vimu-board.rules" "$RULE"
udevadm control --reload-rules
udevadm trigger --subsystem-match=tty

if [ "$UART" -eq 1 ]; then
  step "UART for the autopilot (/dev/serial0), serial console off"
  raspi-config nonint do_serial_cons 1
  raspi-config nonint do_serial_hw 0
  echo "reboot for the UART change to take effect"
fi

step "systemd unit $UNIT"
install -m 0644 "$SRC/systemd/vimu-mav.service" "$UNIT"
systemd-analyze verify "$UNIT"
systemctl daemon-reload
systemctl enable vimu-mav.service
if [ "$START" -eq 1 ]; then
  systemctl restart vimu-mav.service
  sleep 3
  systemctl --no-pager status vimu-mav.service || true
fi
echo
echo "done. logs: journalctl -u vimu-mav -f    live view: $VENV/bin/vimu-mav status"
