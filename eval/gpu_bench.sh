#!/usr/bin/env bash
# The GPU measurements of the simulator issues (after staging Warp and MuJoCo Warp with
# ../shared/device/stage-warp). Writes JSON under $OUT as it goes. Scenarios as arguments
# (default all three), so the work can be split over several short device calls:
#   source .devstage/env.sh || exit 3; bash eval/gpu_bench.sh pd-air
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
steps=${STEPS:-10}
scenarios=("$@")
[ "${#scenarios[@]}" -gt 0 ] || scenarios=(pd-air pd-stand ragdoll)
for scenario in "${scenarios[@]}"; do
    python3 -m eval.bench --device cuda:0 --worlds ${WORLDS:-4096 16384 65536} --steps "$steps" \
        --scenario "$scenario" --vs mujoco-warp --block-dims ${BLOCK_DIMS:-64 128 256} \
        --out "$out/bench_$scenario.json" 2>&1 | grep -v '^ \|^{$\|^}$\|^\]' | tee -a "$out/bench_lines.jsonl"
done
