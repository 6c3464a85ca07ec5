#!/usr/bin/env bash
# Run a G0Tiny bench on the GPU machine: bash bench/g0tiny_device.sh infer|train [bench args...]
# Needs the wheels the device lacks in .whl/g0tiny (lerobot 0.6.1 and its small pure-Python deps;
# site/ holds plug_vla's entry-point metadata so the component registry finds our classes without an
# install). The device's own torch and transformers are used; only if the bench fails before any
# timing (exit 3: environment) is it retried once with the carried transformers 5.5.4 (what CI runs).
set -o pipefail
what=$1; shift
W=.whl/g0tiny
OUT=${OUT:-bench/out}
mkdir -p "$OUT"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $W/*.whl || exit 9
export PYTHONPATH=/tmp/site:$PWD/$W/site:$PWD PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm,clocks.max.sm,power.limit --format=csv,noheader
python3 -c "import torch, transformers, lerobot; print('torch', torch.__version__, 'transformers', transformers.__version__, 'lerobot', lerobot.__version__)"
python3 bench/g0tiny_$what.py --out "$OUT" "$@" 2>&1 | tee "$OUT/$what.log"
rc=$?
if [ $rc -eq 3 ]; then
  echo "== failed before timing with the device's transformers; retrying with the carried 5.5.4"
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site2 $W/fallback/*.whl || exit 9
  export PYTHONPATH=/tmp/site2:$PYTHONPATH
  python3 bench/g0tiny_$what.py --out "$OUT" "$@" 2>&1 | tee "$OUT/${what}_fallback.log"
  rc=$?
fi
exit $rc
