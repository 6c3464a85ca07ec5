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
# The backports suite is added however this machine lays out its apt sources: deb822 files
# (/etc/apt/sources.list.d/*.sources, Debian 12 images) or classic one-line sources.list entries.
# Without the newer Mesa the ManiSkill tests cannot run, so set-up fails (PLUG_VLA_SKIP_MESA=1
# goes on without it; CI's PLUG_VLA_REQUIRE_ALL=1 then fails those tests, naming the renderer).
add_backports() {  # $1: the release codename (bookworm); $2: the apt directory (/etc/apt)
  local code=$1 apt=$2 uri="" f
  if grep -rqs -- "$code-backports" "$apt/sources.list" "$apt/sources.list.d/" 2>/dev/null; then return 0; fi
  for f in "$apt"/sources.list.d/*.sources; do  # deb822: a stanza whose Suites name the release
    [ -f "$f" ] || continue
    uri=$(awk -v c="$code" '/^URIs:/ {u=$2} /^Suites:/ {for (i = 2; i <= NF; i++) if ($i == c) ok=1}
      /^[[:space:]]*$/ {if (ok && u) {print u; exit} ok=0; u=""} END {if (ok && u) print u}' "$f" | head -1)
    if [ -n "$uri" ]; then
      log "adding $code-backports from $uri (deb822, as $f)"
      printf 'Types: deb\nURIs: %s\nSuites: %s\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
        "$uri" "$code-backports" | $SUDO tee "$apt/sources.list.d/plug-vla-backports.sources" >/dev/null
      return 0
    fi
  done
  # classic one-line entries: "deb [options] URI bookworm main ..."
  uri=$(cat "$apt/sources.list" "$apt"/sources.list.d/*.list 2>/dev/null | grep -E '^deb[[:space:]]' \
    | sed -E 's/^deb[[:space:]]+(\[[^]]*\][[:space:]]+)?//' | awk -v c="$code" '$2 == c {print $1; exit}')
  if [ -n "$uri" ]; then
    log "adding $code-backports from $uri (sources.list)"
    echo "deb $uri $code-backports main" | $SUDO tee "$apt/sources.list.d/plug-vla-backports.list" >/dev/null
    return 0
  fi
  return 1
}
if [ "$need_apt" = 1 ] && command -v apt-get >/dev/null; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  codename=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-bookworm}")
  mesa_ok=1
  add_backports "${codename:-bookworm}" "${PLUG_VLA_APT_DIR:-/etc/apt}" || mesa_ok=0
  log "apt-get install (first time only)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $APT_PKGS >/dev/null
  if [ "$mesa_ok" = 1 ]; then
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t "${codename:-bookworm}-backports" $BACKPORTS_PKGS >/dev/null || mesa_ok=0
  fi
  if [ "$mesa_ok" = 0 ]; then
    msg="Mesa from ${codename:-bookworm}-backports could not be installed (no Debian mirror found in /etc/apt/sources.list or sources.list.d, or apt failed); ManiSkill's renderer needs Mesa >= 25"
    if [ "${PLUG_VLA_SKIP_MESA:-0}" = 1 ]; then log "WARNING: $msg (PLUG_VLA_SKIP_MESA=1: going on)"
    else echo "setup: $msg. Add the backports suite by hand, or set PLUG_VLA_SKIP_MESA=1 to go on without ManiSkill" >&2; exit 1; fi
  fi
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
# "bytecode": venvs made before uv compiled the .pyc files are rebuilt once
want=$( (echo bytecode; cat pyproject.toml plugins/*/pyproject.toml scripts/constraints.txt) 2>/dev/null | sha256sum | cut -c1-16)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  # uv installs the ~9 GB of packages (torch, lerobot, the simulators) in parallel and links them from its
  # cache: about 2 minutes on 2 cores once the cache is warm, where one pip command took 9-12. The
  # versions are pinned by scripts/constraints.txt (the set the suite passes with).
  log "uv pip install (one command, pinned by scripts/constraints.txt; a cold cache downloads ~4 GB)"
  "$VENV/bin/python" -m pip install -q "uv==0.13.15"
  # --compile-bytecode: uv writes no .pyc by default, and where PYTHONDONTWRITEBYTECODE is set (CI
  # containers) Python never writes them either, so every process compiled torch, transformers and
  # Lightning from source again: `import lightning, transformers` took 56 s without .pyc, 28 s with
  "$VENV/bin/uv" pip install -q --compile-bytecode --python "$VENV/bin/python" -c scripts/constraints.txt pip -e ".[sims,dev]"
  # lerobot's plugin discovery finds these by distribution name (lerobot-rollout --policy.type=plug_vla,
  # --robot.type=plug_vla_sim); their dependencies are the ones just installed
  "$VENV/bin/uv" pip install -q --python "$VENV/bin/python" --no-deps --no-build-isolation \
    -e plugins/lerobot_policy_plug_vla -e plugins/lerobot_robot_plug_vla_sim
  echo "$want" > "$stamp"
fi
# setuptools may leave a *.egg-info in the source tree; first on sys.path when running from the
# repo root, a stale one would hide entry points added since (the installed dist-info is the truth).
rm -rf ./*.egg-info plugins/*/*.egg-info
"$VENV/bin/python" -m plug_vla.sims.libero_setup

# --- the openpi-client environment (tests/serve/test_openpi_compat.py) ------------------------------
# The real openpi client pins numpy < 2, so it lives in a venv of its own, built here (never while
# the tests run) from any Python 3.11 / 3.12 found: PLUG_VLA_OPENPI_PYTHON, the PATH, pyenv, the
# interpreter of .venv. tests/serve/conftest.py reads the stamp and fails under PLUG_VLA_REQUIRE_ALL=1
# when it is missing.
OPENPI_VENV=$ROOT/.cache/openpi-client-venv
OPENPI_REQ="openpi-client==0.1.2 typing_extensions"  # keep in step with tests/serve/conftest.py
if [ "$(tr '\n' ' ' 2>/dev/null < "$OPENPI_VENV/.plug_vla_ready" | sed 's/ *$//')" != "$OPENPI_REQ" ]; then
  OPY=""
  for cand in "${PLUG_VLA_OPENPI_PYTHON:-}" python3.12 python3.11 "$PY" \
      $(ls -d "$(pyenv root 2>/dev/null || echo /nonexistent)"/versions/3.1[12]*/bin/python 2>/dev/null) python3; do
    [ -n "$cand" ] || continue
    c=$(command -v "$cand" 2>/dev/null || true)
    if [ -n "$c" ] && "$c" -c 'import sys, venv; assert sys.version_info[:2] in ((3, 11), (3, 12))' 2>/dev/null; then OPY=$c; break; fi
  done
  [ -n "$OPY" ] || { echo "setup: no Python 3.11/3.12 for the openpi-client venv; set PLUG_VLA_OPENPI_PYTHON" >&2; exit 1; }
  log "openpi-client venv in $OPENPI_VENV with $OPY"
  mkdir -p "$(dirname "$OPENPI_VENV")"
  "$OPY" -m venv --clear "$OPENPI_VENV"
  "$OPENPI_VENV/bin/python" -m pip install -q $OPENPI_REQ
  printf '%s\n' $OPENPI_REQ > "$OPENPI_VENV/.plug_vla_ready"
fi
log "ready: $VENV"
