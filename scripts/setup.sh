#!/usr/bin/env bash
# One-shot set-up for a fresh Debian 12 machine (root, registries only):
#   system packages for headless rendering and video, a Python 3.12 venv in .venv,
#   and plug_vla with every extra installed in ONE pip command (stepwise installs left
#   stray packages behind when this was measured). Re-running is cheap: each step is skipped
#   when its stamp matches.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${PLUG_VLA_VENV:-$ROOT/.venv}
log() { printf '[setup] %s\n' "$*"; }

# --- system packages -------------------------------------------------------------------
# ffmpeg: torchcodec/av need its libraries. EGL/OSMesa: MuJoCo renders headless on the CPU.
# ManiSkill's SAPIEN renderer fails with Debian 12's Mesa 22, so Mesa comes from the
# backports suite of the same Debian mirror this machine already uses.
APT_PKGS="ffmpeg libegl1 libgl1 libosmesa6 libvulkan1 mesa-vulkan-drivers libglvnd0 libopengl0"
BACKPORTS_PKGS="mesa-vulkan-drivers libosmesa6 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 libgbm1"
need_apt=0
for p in ffmpeg libosmesa6 mesa-vulkan-drivers; do dpkg -s "$p" >/dev/null 2>&1 || need_apt=1; done
mesa_ver=$(dpkg-query -W -f='${Version}' libgl1-mesa-dri 2>/dev/null || echo 0)
case "$mesa_ver" in 22.*|0) need_apt=1 ;; esac
if [ "$need_apt" = 1 ] && command -v apt-get >/dev/null; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  src=/etc/apt/sources.list.d/debian.sources
  if [ -f "$src" ] && ! grep -q bookworm-backports /etc/apt/sources.list.d/*.sources 2>/dev/null; then
    uri=$(awk '/^URIs:/ {print $2; exit}' "$src")
    log "adding bookworm-backports from $uri"
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      "$uri" | $SUDO tee /etc/apt/sources.list.d/plug-vla-backports.sources >/dev/null
  fi
  log "apt-get install (first time only)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $APT_PKGS >/dev/null
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports $BACKPORTS_PKGS >/dev/null || \
    log "WARNING: Mesa from bookworm-backports not installed; ManiSkill tests will be skipped"
fi

# --- python venv -----------------------------------------------------------------------
PY=${PLUG_VLA_PYTHON:-}
if [ -z "$PY" ]; then
  for cand in "$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" "$(command -v python3.12 || true)"; do
    if [ -n "$cand" ] && [ -x "$cand" ] && "$cand" -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null; then PY=$cand; break; fi
  done
fi
[ -n "$PY" ] || { echo "setup: Python 3.12 not found (lerobot 0.6 needs it); set PLUG_VLA_PYTHON" >&2; exit 1; }
[ -x "$VENV/bin/python" ] || { log "creating venv with $PY"; "$PY" -m venv "$VENV"; }

stamp="$VENV/.plug_vla_stamp"
want=$(cat pyproject.toml plugins/*/pyproject.toml 2>/dev/null | sha256sum | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  log "pip install (one command; a cold cache takes a few minutes)"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -e ".[sims,dev]"
  # lerobot's plugin discovery finds these by distribution name (lerobot-rollout --policy.type=plug_vla,
  # --robot.type=plug_vla_sim); their dependencies are the ones just installed
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation \
    -e plugins/lerobot_policy_plug_vla -e plugins/lerobot_robot_plug_vla_sim
  echo "$want" > "$stamp"
fi
# setuptools may leave a *.egg-info in the source tree; first on sys.path when running from the
# repo root, a stale one would hide entry points added since (the installed dist-info is the truth).
rm -rf ./*.egg-info plugins/*/*.egg-info
"$VENV/bin/python" -m plug_vla.sims.libero_setup
log "ready: $VENV"
