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
#   2. creates /opt/convoy/venv (needs the Debian package python3-venv, checked first; a venv
#      left half-made by an earlier run is made anew) and installs the bundle's wheels into it
#      OFFLINE, exactly as they are in the bundle: the project wheel is always reinstalled, so a
#      rebuilt bundle reaches the robot even when its version number did not change; links
#      /usr/local/bin/convoy to /opt/convoy/venv/bin/convoy;
#   3. copies robot.toml to /etc/convoy/robot.toml unless one is already there (your edits stay);
#   4. installs the udev rules (/dev/convoy-arduino, /dev/convoy-lidar) and reloads udev
#      (when udev runs);
#   5. installs convoy-agent.service and enables it. Without a running systemd (building an
#      SD-card image in a chroot) it is only enabled, and starts at the next boot.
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

usage() { sed -n '2,28p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; }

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

# A venv is reused only if its pip runs; one that an earlier run left without pip (python3-venv
# was missing then) is made anew.
venv_ok() { "$ROOT$VENV/bin/python" -m pip --version > /dev/null 2>&1; }
NEW_VENV=1
if [[ -x "$ROOT$VENV/bin/python" ]] && venv_ok; then
  NEW_VENV=0
fi
# Debian's python3 makes a venv only with python3-venv (ensurepip); an offline robot cannot
# fetch it, so say so before anything is changed.
if [[ $NEW_VENV -eq 1 ]] && ! "$PYTHON" -c "import ensurepip, venv" > /dev/null 2>&1; then
  echo "install.sh: $PYTHON cannot make a venv: the Debian package python3-venv is missing." >&2
  echo "  Install it first (sudo apt-get install python3-venv; on an offline robot copy its" >&2
  echo "  .deb files from a machine with the same OS: apt-get download python3-venv" >&2
  echo "  python3.11-venv python3-pip-whl python3-setuptools-whl, then sudo dpkg -i *.deb)." >&2
  exit 2
fi

# systemd and udev are talked to only when they run: building an image in a chroot has
# neither, and there the unit is enabled (a link) and the rules apply from the first boot.
SYSTEMD_RUNNING=0
UDEV_RUNNING=0
if [[ $SYSTEM -eq 1 ]]; then
  if command -v systemctl > /dev/null 2>&1; then
    state="$(systemctl is-system-running 2> /dev/null || true)"
    [[ -n "$state" && "$state" != offline && "$state" != unknown ]] && SYSTEMD_RUNNING=1
  fi
  if command -v udevadm > /dev/null 2>&1 && udevadm control --ping > /dev/null 2>&1; then
    UDEV_RUNNING=1
  fi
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
if [[ $NEW_VENV -eq 0 ]]; then
  echo "    venv exists; installing the bundle's wheels into it"
else
  if [[ -e "$ROOT$VENV" ]]; then
    echo "    $ROOT$VENV has no working pip (left half-made); making it anew"
    run rm -rf "$ROOT$VENV"
  fi
  run "$PYTHON" -m venv "$ROOT$VENV"
fi
# Every wheel by its file: pip then installs exactly the bundle's versions (up or down). The
# project wheel is reinstalled whatever its version, so a rebuilt bundle always lands.
PROJECT_WHEELS=("$WHEELS"/convoy_runtime-*.whl)
run "$ROOT$VENV/bin/python" -m pip install --disable-pip-version-check \
  --no-index --find-links "$WHEELS" "$WHEELS"/*.whl
run "$ROOT$VENV/bin/python" -m pip install --disable-pip-version-check \
  --no-index --find-links "$WHEELS" --force-reinstall --no-deps "${PROJECT_WHEELS[@]}"
run "$ROOT$VENV/bin/python" -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('numpy') is not None)"
if [[ -f "$BUNDLE/MANIFEST.json" ]]; then
  run install -m 0644 "$BUNDLE/MANIFEST.json" "$ROOT/opt/convoy/MANIFEST.json"
fi
# `convoy` on PATH (sudo and login shells have /usr/local/bin); an existing file that is not
# a link is left alone.
LINK="$ROOT/usr/local/bin/convoy"
if [[ -L "$LINK" || ! -e "$LINK" ]]; then
  run install -d -m 0755 "$ROOT/usr/local/bin"
  run ln -sfn "$VENV/bin/convoy" "$LINK"
else
  echo "    $LINK exists and is not a link; left alone (use $VENV/bin/convoy)"
fi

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
if [[ $UDEV_RUNNING -eq 1 ]]; then
  run udevadm control --reload
  run udevadm trigger --subsystem-match=tty
elif [[ $SYSTEM -eq 1 ]]; then
  echo "    udev is not running here (image build?): the rules apply from the next boot"
fi

say "5/5 systemd unit $ROOT$UNIT"
run install -D -m 0644 "$DEPLOY/convoy-agent.service" "$ROOT$UNIT"
if [[ $SYSTEMD_RUNNING -eq 1 ]]; then
  run systemctl daemon-reload
  run systemctl enable convoy-agent.service
  if [[ $START -eq 1 ]]; then
    run systemctl restart convoy-agent.service
  fi
elif [[ $SYSTEM -eq 1 ]]; then
  echo "    systemd is not running here (image build?): enabling only; it starts at the next boot"
  if command -v systemctl > /dev/null 2>&1; then
    run systemctl enable convoy-agent.service
  else
    # What `systemctl enable` does for WantedBy=multi-user.target.
    run install -d -m 0755 /etc/systemd/system/multi-user.target.wants
    run ln -sfn "$UNIT" /etc/systemd/system/multi-user.target.wants/convoy-agent.service
  fi
  if [[ $START -eq 1 ]]; then
    echo "    --start ignored: there is no running systemd to start it"
  fi
fi

say "done. Check the robot with: convoy doctor --endpoint tcp/<laptop>:7447"
say "  (convoy is $VENV/bin/convoy, linked from /usr/local/bin/convoy)"
say "start it with: sudo systemctl start convoy-agent; logs: journalctl -u convoy-agent -f"
