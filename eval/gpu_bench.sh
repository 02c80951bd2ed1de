#!/usr/bin/env bash
# The GPU measurements of the simulator issues in one device call (after staging Warp and
# MuJoCo Warp with ../shared/device/stage-warp). Writes JSON under $OUT as it goes.
#   source .devstage/env.sh || exit 3; bash eval/gpu_bench.sh
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
steps=${STEPS:-10}
for scenario in pd-air pd-stand ragdoll; do
    python3 -m eval.bench --device cuda:0 --worlds 4096 16384 65536 --steps "$steps" \
        --scenario "$scenario" --vs mujoco-warp --out "$out/bench_$scenario.json" \
        2>&1 | grep '^{"engine' | tee -a "$out/bench_lines.jsonl"
done
