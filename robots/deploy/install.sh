#!/usr/bin/env bash
# Install the convoy robot agent from an offline bundle (made on the laptop with
# `convoy bundle --platform linux_armv7l --out DIR`). Run it on the robot, from the bundle:
#
#   sudo ./deploy/install.sh                 # install, enable the unit (start it yourself)
#   sudo ./deploy/install.sh --start         # ... and start it now
#   ./deploy/install.sh --dry-run            # print every step, change nothing
#
# What it does (every step is safe to repeat):
#   1. creates the system user `convoy` (group `convoy`, member of `dialout`);
#   2. creates /opt/convoy/venv and installs the wheelhouse into it OFFLINE
#      (pip install --no-index --find-links <bundle>/wheels convoy-runtime);
#   3. copies robot.toml to /etc/convoy/robot.toml unless one is already there (your edits stay);
#   4. installs the udev rules (/dev/convoy-arduino, /dev/convoy-lidar) and reloads udev;
#   5. installs convoy-agent.service and enables it.
#
# Options:
#   --bundle DIR   the bundle folder (default: the folder above this script)
#   --root DIR     install below DIR instead of / (packaging and tests; implies no systemctl,
#                  udevadm or useradd calls unless DIR is /)
#   --python EXE   the interpreter for the venv (default: python3)
#   --start        start (or restart) the unit after enabling it
#   --dry-run      print the commands instead of running them
set -euo pipefail

BUNDLE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ROOT="/"
PYTHON="python3"
DRY_RUN=0
START=0

usage() { sed -n '2,26p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

while [[ $# -gt 0 ]]; do
  case "$1" in
    --bundle) BUNDLE="$2"; shift 2 ;;
    --root) ROOT="$2"; shift 2 ;;
    --python) PYTHON="$2"; shift 2 ;;
    --start) START=1; shift ;;
    --dry-run) DRY_RUN=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

ROOT="${ROOT%/}"
VENV="/opt/convoy/venv"
ETC="/etc/convoy"
STATE="/var/lib/convoy"
UNIT="/etc/systemd/system/convoy-agent.service"
RULES="/etc/udev/rules.d/99-convoy.rules"
WHEELS="$BUNDLE/wheels"
DEPLOY="$BUNDLE/deploy"
# System-wide steps (users, udev, systemd) only make sense on the real root.
SYSTEM=1
[[ -n "$ROOT" ]] && SYSTEM=0

run() {
  if [[ $DRY_RUN -eq 1 ]]; then
    printf 'would run:'
    printf ' %q' "$@"
    printf '\n'
  else
    "$@"
  fi
}

say() { printf '==> %s\n' "$*"; }

for f in "$DEPLOY/convoy-agent.service" "$DEPLOY/99-convoy.rules"; do
  [[ -f "$f" ]] || { echo "install.sh: $f is missing (is --bundle right?)" >&2; exit 2; }
done
if ! compgen -G "$WHEELS/convoy_runtime-*.whl" > /dev/null; then
  echo "install.sh: no convoy_runtime wheel in $WHEELS (build the bundle with 'convoy bundle')" >&2
  exit 2
fi
if [[ $DRY_RUN -eq 0 && $SYSTEM -eq 1 && $(id -u) -ne 0 ]]; then
  echo "install.sh: run as root (sudo), or use --dry-run to see the steps" >&2
  exit 2
fi

say "1/5 user convoy (groups convoy, dialout)"
if [[ $SYSTEM -eq 1 ]]; then
  if id -u convoy > /dev/null 2>&1; then
    run usermod --append --groups dialout convoy
  else
    run useradd --system --user-group --groups dialout --home-dir "$STATE" \
      --shell /usr/sbin/nologin convoy
  fi
else
  echo "    (skipped below --root $ROOT)"
fi
run install -d -m 0755 "$ROOT$STATE" "$ROOT$ETC" "$ROOT/opt/convoy"
if [[ $SYSTEM -eq 1 ]]; then
  run chown convoy:convoy "$STATE"
fi

say "2/5 venv $ROOT$VENV, offline install from $WHEELS"
if [[ -x "$ROOT$VENV/bin/python" ]]; then
  echo "    venv exists; upgrading in place"
else
  run "$PYTHON" -m venv "$ROOT$VENV"
fi
run "$ROOT$VENV/bin/python" -m pip install --no-index --find-links "$WHEELS" \
  --upgrade --upgrade-strategy eager convoy-runtime
run "$ROOT$VENV/bin/python" -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('numpy') is not None)"

say "3/5 config $ROOT$ETC/robot.toml"
if [[ -f "$ROOT$ETC/robot.toml" ]]; then
  echo "    kept the existing $ROOT$ETC/robot.toml"
elif [[ -f "$BUNDLE/robot.toml" ]]; then
  run install -m 0644 "$BUNDLE/robot.toml" "$ROOT$ETC/robot.toml"
  echo "    EDIT robot_id, role and [zenoh] connect in $ROOT$ETC/robot.toml before starting"
else
  echo "install.sh: no $BUNDLE/robot.toml to copy; write $ETC/robot.toml yourself" >&2
fi

say "4/5 udev rules $ROOT$RULES"
run install -D -m 0644 "$DEPLOY/99-convoy.rules" "$ROOT$RULES"
if [[ $SYSTEM -eq 1 ]]; then
  run udevadm control --reload
  run udevadm trigger --subsystem-match=tty
fi

say "5/5 systemd unit $ROOT$UNIT"
run install -D -m 0644 "$DEPLOY/convoy-agent.service" "$ROOT$UNIT"
if [[ $SYSTEM -eq 1 ]]; then
  run systemctl daemon-reload
  run systemctl enable convoy-agent.service
  if [[ $START -eq 1 ]]; then
    run systemctl restart convoy-agent.service
  fi
fi

say "done. Check the robot with: $VENV/bin/convoy doctor --endpoint tcp/<laptop>:7447"
say "start it with: sudo systemctl start convoy-agent; logs: journalctl -u convoy-agent -f"
