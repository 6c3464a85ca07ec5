#!/usr/bin/env bash
# Run a G0Tiny bench on the GPU machine: bash bench/g0tiny_device.sh infer|train [bench args...]
# Kept for the commands bench/README.md records; the work is bench/device_run.sh's (the wheels and
# plug_vla's entry-point metadata of bench/device_bundle.sh, carried as .whl/device; the device's own
# torch and transformers). G0_DEADLINE and G0_MIN_LEFT reach the bench unchanged.
what=$1; shift
DR_BUDGET_S=${DR_BUDGET_S:-590} exec bash "$(dirname "$0")/device_run.sh" "g0tiny-$what" "$@"
