#!/usr/bin/env bash
# The GPU measurements of the simulator issues in one process (after staging Warp and MuJoCo
# Warp with ../shared/device/stage-warp). One JSON line per measurement is appended to
# $OUT/bench_lines.jsonl as it finishes; the summary goes to $OUT/bench.json.
#   source .devstage/env.sh || exit 3; bash eval/gpu_bench.sh [scenario ...]
# Our kernels can be precompiled here for sm_90 into the kernel cache (eval/precompile.py) so
# the device spends no time compiling them; --cuda-output cubin makes Warp look for those.
set -uo pipefail
export PYTHONUNBUFFERED=1
out=${OUT:-out}
mkdir -p "$out"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
scenarios=("$@")
[ "${#scenarios[@]}" -gt 0 ] || scenarios=(pd-stand ragdoll pd-air)
python3 -m eval.bench --device "${DEVICE:-cuda:0}" --worlds ${WORLDS:-4096 16384 65536} \
    --steps "${STEPS:-10}" --scenario "${scenarios[@]}" --vs ${VS:-mujoco-warp} \
    --block-dims ${BLOCK_DIMS:-256} --cuda-output cubin --out "$out/bench.json" 2>&1 |
    grep --line-buffered -v '^ \|^{$\|^}$' | tee -a "$out/bench_lines.jsonl"
