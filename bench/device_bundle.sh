#!/usr/bin/env bash
# Build what a device call carries, on this (CPU) machine: bash bench/device_bundle.sh
#
# Writes .whl/device/ (ignored by git), which a device call names in `carry: [".whl/device"]`:
#   *.whl      wheels of the packages the device image lacks (KINDS.md's package list: it has torch,
#              transformers, timm, lightning, msgpack, numpy, pyyaml, ...), each pinned to the
#              version in scripts/constraints.txt (the anchor's wheels_carried.txt for the two the
#              venv lacks), fetched with the device README's pip-download recipe
#              (--no-deps --only-binary=:all: --python-version 3.12 --platform manylinux...);
#              a pure-Python sdist with no wheel on PyPI (antlr4 4.9.3) is built into one here
#   site/      plug_vla's entry-point metadata (plug_vla-<v>.dist-info/entry_points.txt from
#              pyproject.toml), so the component registry finds our classes in the carried source
#              tree without an install (PYTHONPATH=.../site:$PWD)
#   anchor/    a copy of ../shared/anchors/lerobot_smolvla (the lerobot SmolVLA baseline timed in
#              the same call; ../shared does not travel)
#   MANIFEST   what is in it, with sizes and the commit it was built from
# bench/device_run.sh installs and uses it on the device. Re-running rebuilds from scratch.
# Needs: the README's set-up (.venv), network to PyPI. Size limit of a carry: 64 MiB.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
D=$ROOT/.whl/device
ANCHOR=${ANCHOR:-$ROOT/../shared/anchors/lerobot_smolvla}
# The packages plug_vla's serve / eval / predict paths, bench/accel_heads.py, bench/serve_clients.py
# and the anchor import that the device image lacks (checked by `bench/device_run.sh smoke` with
# DEVICE_SIM=1, which hides every package the image lacks and the bundle does not carry).
PKGS=(
  lerobot draccus mergedeep toml gymnasium farama-notifications termcolor num2words docopt
  hydra-core omegaconf antlr4-python3-runtime websockets
)

# the git ignore (the device README's recipe; .gitignore holds /.whl/ too)
EXCL=$(git rev-parse --git-path info/exclude)
mkdir -p "$(dirname "$EXCL")"
grep -qxF /.whl/ "$EXCL" 2>/dev/null || echo /.whl/ >>"$EXCL"

norm() { echo "$1" | tr 'A-Z_.' 'a-z--'; }
version_of() {  # NAME -> the pinned version (constraints.txt, else the anchor's wheels_carried.txt)
  local n v
  n=$(norm "$1")
  v=$(grep -v '^#' scripts/constraints.txt | while IFS='=' read -r k _ ver; do
        [ "$(norm "$k")" = "$n" ] && { echo "$ver"; break; }; done)
  if [ -z "$v" ] && [ -f "$ANCHOR/wheels_carried.txt" ]; then
    v=$(while read -r w; do k=${w%%-[0-9]*}; [ "$(norm "$k")" = "$(norm "${n//-/_}")" ] && {
          w=${w#*-}; echo "${w%%-*}"; break; }; done <"$ANCHOR/wheels_carried.txt")
  fi
  [ -n "$v" ] || { echo "device_bundle: no pinned version for $1" >&2; return 1; }
  echo "$v"
}

rm -rf "$D"
mkdir -p "$D/site"
PLAT=(--python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64)
for p in "${PKGS[@]}"; do
  v=$(version_of "$p")
  if ! "$PY" -m pip download -q --no-deps --only-binary=:all: "${PLAT[@]}" -d "$D" "$p==$v" 2>/tmp/device_bundle.err; then
    # no wheel on PyPI: build one from the sdist, and take it only if it is pure Python
    tmp=$(mktemp -d)
    "$PY" -m pip wheel -q --no-deps --no-build-isolation -w "$tmp" "$p==$v"
    compgen -G "$tmp/*-none-any.whl" >/dev/null ||
      { echo "device_bundle: $p==$v has no wheel and its build is not pure Python:" "$tmp"/* >&2; exit 1; }
    mv "$tmp"/*.whl "$D/"
    rm -rf "$tmp"
  fi
  echo "  $p==$v"
done

# one version of each (two stop the install)
dups=$(ls "$D"/*.whl | xargs -n1 basename | sed -E 's/-[0-9].*//' | tr 'A-Z_' 'a-z-' | sort | uniq -d)
[ -z "$dups" ] || { echo "device_bundle: two wheels of: $dups" >&2; exit 1; }

# plug_vla's entry points, from pyproject.toml, as an installed distribution's metadata
"$PY" - "$D/site" <<'EOF'
import sys, tomllib
from pathlib import Path

proj = tomllib.loads(Path("pyproject.toml").read_text())["project"]
info = Path(sys.argv[1]) / f"{proj['name'].replace('-', '_')}-{proj['version']}.dist-info"
info.mkdir(parents=True)
(info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {proj['name']}\nVersion: {proj['version']}\n")
lines = []
for group, eps in {"console_scripts": proj.get("scripts", {}), **proj.get("entry-points", {})}.items():
    lines += [f"[{group}]", *(f"{k} = {v}" for k, v in eps.items()), ""]
(info / "entry_points.txt").write_text("\n".join(lines))
(info / "top_level.txt").write_text("plug_vla\n")
print(f"  {info.name}: {sum(len(v) for v in proj.get('entry-points', {}).values())} entry points")
EOF

if [ -f "$ANCHOR/bench.py" ]; then
  mkdir -p "$D/anchor"
  cp -r "$ANCHOR"/bench.py "$ANCHOR"/README.md "$ANCHOR"/smolvlm2_500m_cfg "$D/anchor/"
  chmod -R u+w "$D/anchor"
  echo "  anchor: $ANCHOR"
else
  echo "device_bundle: no anchor at $ANCHOR (the device run skips it)" >&2
fi

{
  echo "built $(date -u +%FT%TZ) from $(git rev-parse --short HEAD)"
  (cd "$D" && ls -l -- *.whl | awk '{print $5, $NF}')
} >"$D/MANIFEST"
size=$(du -sm "$D" | cut -f1)
echo "device_bundle: $D, ${size} MiB ($(ls "$D"/*.whl | wc -l) wheels)"
tree_mb=$(git ls-files -co --exclude-standard -z | du -cm --files0-from=- 2>/dev/null | tail -1 | cut -f1)
echo "device_bundle: with the working tree that travels (~${tree_mb} MiB): $((size + tree_mb)) MiB of the 64 MiB limit"
[ $((size + tree_mb)) -lt 64 ] || { echo "device_bundle: over the 64 MiB carry limit" >&2; exit 1; }
