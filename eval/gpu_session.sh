#!/usr/bin/env bash
# The GPU runs of the env and imitator issues, in device calls of at most 10 minutes each
# (after staging Warp with ../shared/device/stage-warp; every call starts with
# `source .devstage/env.sh || exit 3;`). Run directories live under out/runs on the GPU machine,
# which keeps them between calls while it stays warm; results go to $OUT as they finish.
#
#   bash eval/gpu_session.sh bench            # step layouts vs MuJoCo Warp and their A/Bs, env
#                                             # table, network-only PPO cost (at most 580 s)
#   bash eval/gpu_session.sh bench-short [S] [S2]  # fused, tiled, pairs and compact vs MuJoCo Warp
#                                             # at 4,096 and 65,536 worlds (S s, default 240), the
#                                             # base A/B (55 s), then 16,384 and 8,192 worlds (S2, 150)
#   bash eval/gpu_session.sh bench-mid [S] [S2]  # fused, tiled, compact and pairs vs MuJoCo Warp at 8,192
#                                             # and 16,384 worlds (S s, default 200), then the imitation
#                                             # env there with fused, compact and tiled (S2, 90), and the
#                                             # clip evaluation of the shipped policy with each (at most
#                                             # 3 x 45 s): at most 425 s
#   bash eval/gpu_session.sh profile          # Nsight Compute of the step kernels, ragdoll: fused,
#                                             # tiled, compact, pairs, fused spilling to shared (at
#                                             # most 9 min)
#   bash eval/gpu_session.sh train SECONDS    # start (or resume) the runs in RUNS, SECONDS each
#   bash eval/gpu_session.sh eval RUN         # metrics of run RUN on the train and test splits (latest.pt
#                                             # and its best evaluation's checkpoint), the better exported
#   bash eval/gpu_session.sh ablations T [S]  # the seed's ablation table T (phc | pulse) for S s
#                                             # (default 540; SAMPLES per row, default 1e8; TEACHER)
#   bash eval/gpu_session.sh phc [SECONDS]    # the PHC+ stages for SECONDS (default 500) of this call,
#                                             # resumable; the export evaluated and returned at the end
#                                             # (STOP_AFTER=STAGE: that stage's policy returned instead)
#   bash eval/gpu_session.sh pulse [SECONDS]  # the PULSE distillation from TEACHER for SECONDS (default
#                                             # 300), resumable; the export comes back and is evaluated
#   bash eval/gpu_session.sh finish SECONDS   # train, then eval every run in RUNS; $OUT gets
#                                             # results.tar.gz and the best b run's warm start in
#                                             # parts (cat them into .gpu/warm/NAME.safetensors: a
#                                             # fresh machine that carries .gpu/warm starts from it)
#
# MOTIONS (default .gpu/motions.npz) is the cache of `python -m warp_sim.data build --src
# ../shared/data/bandai-namco --src ../shared/data/cmu`; SINGLE (default .gpu/walk1.npz) holds the
# one walking clip of run a. WARP_SIM_CUDA_OUTPUT=cubin uses kernels precompiled by eval/precompile.py.
set -uo pipefail
export PYTHONUNBUFFERED=1 WARP_SIM_CUDA_OUTPUT=${WARP_SIM_CUDA_OUTPUT:-cubin}
# the wheels that an earlier call installed into out/site (tyro, safetensors, ...: not on the GPU
# image) stay on a warm machine, but an export of that call does not
if [ -d out/site ] && [[ ":${PYTHONPATH:-}:" != *":$PWD/out/site:"* ]]; then
    export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD/out/site
fi
out=${OUT:-out/gpu}
mkdir -p "$out" out/runs
MOTIONS=${MOTIONS:-.gpu/motions.npz}
SINGLE=${SINGLE:-.gpu/walk1.npz}
SUBSET=${SUBSET:-.gpu/sub77.npz}  # 62 training + the 15 test clips: fits one call with a staging part
WORLDS=${WORLDS:-8192}
RUNS=${RUNS:-a b_res b_phc}
DEVICE=${DEVICE:-cuda:0}
EXTRA=${EXTRA:-}  # more train.imitate options (e.g. small networks for a CPU dry run)
INIT=${INIT:-}  # a new run (no latest.pt, no .gpu/warm/NAME.safetensors) starts from this file (of the
               # run's action mode: the shipped policy's residual fits a, b_res and b_sub, not b_phc)
LANES=${LANES:-8}  # threads per world of the tiled layout that the layout benches time (8: the default)
EVAL_EVERY=${EVAL_EVERY:-25}  # iterations between the runner's clip evaluations (the learning curve)

# name -> "motions worlds action-mode learning-rate" (the start of the adaptive schedule)
run_args() {
    case "$1" in
        a) echo "$SINGLE 2048 residual 5e-5" ;;
        b_res) echo "$MOTIONS $WORLDS residual 5e-5" ;;
        b_phc) echo "$MOTIONS $WORLDS phc 5e-5" ;;
        b_sub) echo "$SUBSET $WORLDS residual 5e-5" ;;
        *) echo "unknown run $1" >&2; return 2 ;;
    esac
}

train_run() {  # name seconds
    local name=$1 secs=$2 motions worlds mode lr resume=()
    read -r motions worlds mode lr < <(run_args "$name") || return 2
    # resume on this machine; else start from a warm start brought back from an earlier machine;
    # else from INIT (a warm start or an act-only policy such as the shipped one) when given
    if [ -f "out/runs/$name/latest.pt" ]; then resume=(--resume)
    elif [ -f ".gpu/warm/$name.safetensors" ]; then resume=(--init-from ".gpu/warm/$name.safetensors")
    elif [ -n "$INIT" ]; then resume=(--init-from "$INIT")
    fi
    python3 -m train.imitate --motions "$motions" --out "out/runs/$name" --num-worlds "$worlds" \
        --device "$DEVICE" --time-limit "$secs" --checkpoint-every 25 --eval-every "$EVAL_EVERY" --log-every 5 \
        --ppo.learning-rate "$lr" --env.action-mode "$mode" "${resume[@]}" $EXTRA \
        >> "out/runs/$name.log" 2>&1
    local rc=$?
    cp "out/runs/$name/metrics.jsonl" "$out/$name.metrics.jsonl" 2>/dev/null
    cp "out/runs/$name/profile.txt" "$out/$name.profile.txt" 2>/dev/null  # --profile-iteration's table
    return $rc
}

keep() {  # the bench's record lines (a killed call keeps those it finished), appended to $1
    grep --line-buffered -v '^ \|^{$\|^}$' | tee -a "$1" | cut -c1-400
}

layouts_vs_mjw() {  # seconds layouts...
    # the step's kernel layouts (kernels/step.py, step_staged.py, step_tiled.py), self-collision on, same run,
    # the training workload (track) included, MuJoCo Warp beside each (it collides the
    # humanoid's own bodies as ours does with --self-collision; its kernels compile here, the
    # first scenario pays for that)
    local secs=$1; shift
    # shellcheck disable=SC2086  # BENCH_WORLDS is a list
    timeout "$secs" python3 -m eval.bench --device "$DEVICE" --worlds ${BENCH_WORLDS:-4096 65536} --steps 10 \
        --scenario pd-stand ragdoll track --self-collision --motions "$MOTIONS" \
        --step-layouts "$@" --tile-lanes $LANES --vs mujoco-warp --cuda-output cubin 2>&1 | keep "$out/layouts.jsonl"
}

base_ab() {  # seconds
    # fused and compact built from another source, when carried: .gpu/base holds the kernels/
    # and warp_sim/ of the commit in .gpu/base/SOURCE (the one before the contacts were stored
    # [contact, world]: docs/training.md "The GPU runs") and this tree's eval/, its cubins
    # precompiled from there into the same kernel cache; its records are tagged with the commit
    [ -f .gpu/base/SOURCE ] || return 0
    local base
    base=$(cat .gpu/base/SOURCE)
    (cd .gpu/base && timeout "$1" python3 -m eval.bench --device "$DEVICE" --worlds 4096 65536 --steps 10 \
        --scenario pd-stand ragdoll --self-collision --step-layouts fused compact --cuda-output cubin) 2>&1 \
        | sed -u "s/^{\"engine\"/{\"source\": \"$base\", \"engine\"/" | keep "$out/layouts.jsonl"
}

case "${1:-}" in
    bench-short)
        # for a call with little device time: fused, tiled, pairs and compact beside MuJoCo Warp, then the base A/B
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
        : > "$out/layouts.jsonl"
        layouts_vs_mjw "${2:-240}" fused tiled pairs compact
        base_ab 55
        # then the batch sizes the first pass leaves out, last so that a call cut short loses only
        # them: 16,384 (the physics issue's middle size) and 8,192 (what the trainings run)
        BENCH_WORLDS="16384 8192" layouts_vs_mjw "${3:-150}" fused tiled pairs compact
        ;;
    bench-mid)
        # the batch sizes the other benches leave out, alone: 16,384 (the physics issue's middle
        # size) and 8,192 (what the trainings run: it picks their --step-layout)
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
        : > "$out/layouts.jsonl"
        BENCH_WORLDS="8192 16384" layouts_vs_mjw "${2:-200}" fused tiled compact pairs
        # the imitation env itself with the layouts that could replace fused in training
        : > "$out/env.jsonl"
        timeout "${3:-90}" python3 -m eval.bench --scenario imitation --device "$DEVICE" --worlds 8192 16384 \
            --steps 20 --motions "$MOTIONS" --block-dims 64 --step-layouts fused compact tiled --cuda-output cubin \
            2>&1 | keep "$out/env.jsonl"
        # the training runs' clip evaluation (one world per clip: 140 worlds, 480 steps; 5.2 s fused
        # on 2026-12-21) with each layout: its eval_time_s picks their --eval-step-layout
        for layout in fused tiled compact; do  # its printed line names the layout and the rollouts' time
            timeout 45 python3 -m eval.imitation --ckpt checkpoints/imitator/policy.safetensors --motions "$MOTIONS" \
                --split train --device "$DEVICE" --worlds 512 --step-layout $layout --out "$out/eval_$layout.json" \
                2>&1 | grep -E "^Succ|clips \("
        done
        ;;
    bench)
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.txt" 2>&1
        : > "$out/layouts.jsonl"; : > "$out/env.jsonl"
        # first, so that a call cut short still brings it back
        # the tiled layout with a warp per world and with 8 threads per world (4 worlds a warp)
        LANES="32 8" layouts_vs_mjw 285 fused tiled compact pairs
        base_ab 45
        timeout 80 python3 -m eval.bench --scenario imitation --device "$DEVICE" --worlds 4096 16384 65536 \
            --steps 20 --motions "$MOTIONS" --block-dims 64 --cuda-output cubin --out "$out/env_bench.json" \
            2>&1 | keep "$out/env.jsonl"  # its records as they come: env_bench.json is written at the end
        # the step kernels with Warp's loop-unroll limit at 2 instead of 16 (kernels/types.py: a
        # local-memory frame of 552 instead of 944 bytes in the sm_90 cubin), against the
        # default records above; each record carries its max_unroll
        WARP_SIM_MAX_UNROLL=2 timeout 45 python3 -m eval.bench --device "$DEVICE" --worlds 4096 65536 --steps 10 \
            --scenario pd-stand ragdoll --self-collision --step-layouts fused compact --cuda-output cubin \
            2>&1 | keep "$out/layouts.jsonl"
        # the step kernels with launch bounds of 64 and register spills in shared memory
        # (kernels/types.py: 168 registers instead of 255, six blocks per SM instead of four);
        # each record carries its spill_to_shared
        WARP_SIM_SPILL_TO_SHARED=64 timeout 50 python3 -m eval.bench --device "$DEVICE" --worlds 4096 65536 \
            --steps 10 --scenario pd-stand ragdoll --self-collision --step-layouts fused compact pairs \
            --cuda-output cubin 2>&1 | keep "$out/layouts.jsonl"
        timeout 40 python3 -m eval.ppo_bench --device "$DEVICE" --worlds "$WORLDS" --precision bf16 \
            --out "$out/ppo_bench.json" 2>&1 | tail -c 4000
        # the friction tolerance doubling with each solve of a step (ContactParams, off by
        # default): fewer solves on average, which the compact layout should turn into time
        timeout 20 python3 -m eval.bench --device "$DEVICE" --worlds 65536 --steps 10 --scenario ragdoll \
            --self-collision --step-layouts fused compact --friction-tolerance-growths 2 --cuda-output cubin \
            2>&1 | keep "$out/layouts.jsonl"
        ;;
    profile)
        # Nsight Compute on the step kernels of the limp ragdoll with self-collision (the slow
        # case of the physics issue), each layout (the fused one also spilling to shared
        # memory): occupancy, registers, stall reasons, memory; the bench's own record line
        # (registers, local bytes, solves) is kept.
        # Appended to gpu.txt, so a call that also benches still brings back at most 8 files.
        # after the 30 warm-up control steps (landed), counting matching launches only: fused 1
        # per control step (2 of them profiled), compact 6 per physics step (begin, 4 rounds,
        # end; its listed rounds match solve_round; one physics step of the 4 per control step
        # profiled), pairs 8 (substep_kinematics, pair_contacts, substep_contacts, the 4 rounds,
        # end), tiled 5 (substep_kinematics, pair_contacts, substep_contacts, solve_tiled, end).
        # The small list_solving launches are left out. Run after `bench`, which rewrites gpu.txt.
        for spec in "fused 30 2" "tiled 600 5" "compact 720 6" "pairs 960 8" "fused 30 2 64"; do
            read -r layout skip count spill <<< "$spec"
            echo "== ncu: ragdoll, self-collision, 16384 worlds, layout $layout${spill:+, spill to shared $spill}" \
                >> "$out/gpu.txt"
            WARP_SIM_SPILL_TO_SHARED=${spill:-} timeout -k 10 95 ncu --kernel-name regex:"step_kernel|substep_begin|substep_kinematics|substep_contacts|solve_round|solve_tiled|substep_end|pair_contacts" \
                --launch-skip "$skip" --launch-count "$count" --section SpeedOfLight --section Occupancy \
                --section LaunchStats --section WarpStateStats --section MemoryWorkloadAnalysis \
                python3 -m eval.bench --device "$DEVICE" --worlds 16384 --steps 2 --scenario ragdoll \
                --self-collision --step-layouts "$layout" --cuda-output cubin 2>&1 \
                | grep -v '^ *"\|^ *[]{}],\?$' >> "$out/gpu.txt"
        done
        tail -c 6000 "$out/gpu.txt"
        ;;
    train)
        secs=${2:-400}
        pids=()
        for name in $RUNS; do
            train_run "$name" "$secs" &
            pids+=($!)
        done
        # a run whose trainer exits non-zero (a mistyped flag in EXTRA, say) is said at once, with
        # the end of its log, and the mode exits non-zero: finish then still evaluates the others
        failed=0
        read -ra names <<< "$RUNS"
        for i in "${!pids[@]}"; do
            wait "${pids[$i]}" || { rc=$?; name=${names[$i]}
                echo "== $name: training failed (exit $rc); the end of out/runs/$name.log:"
                tail -n 12 "out/runs/$name.log"; failed=1; }
        done
        for name in $RUNS; do
            echo "== $name"; grep -E "^it|eval at|stopped|Error|error" "out/runs/$name.log" | tail -5
            { echo "== $name"; tail -c 60000 "out/runs/$name.log"; } >> "$out/train.log"
        done
        exit $failed
        ;;
    eval)
        name=${2:?run name}
        read -r motions worlds mode lr < <(run_args "$name") || exit 2
        # latest.pt, and the numbered checkpoint of the best in-training evaluation where that is
        # another one (training past a peak can lose it); the one with the higher training-split
        # success is exported. The candidates' JSON stay in the run folder (at most 8 files come
        # back): $OUT gets the exported one's as NAME.train.json / NAME.test.json.
        runs=out/runs/$name
        rm -f "$runs"/eval.*.json "$out/$name.train.json" "$out/$name.test.json"  # none of an earlier call
        peak=$(python3 -c "import sys; from train.runner import best_eval_checkpoint as b; print(b(sys.argv[1]) or '')" \
            "$runs")
        picked=latest; ckpt="$runs/latest.pt"
        for tag in latest peak; do
            c="$runs/latest.pt"
            if [ "$tag" = peak ]; then
                [ -n "$peak" ] || continue
                c=$peak
            fi
            for split in train test; do
                echo "== $name $tag ($c), $split"
                timeout 150 python3 -m eval.imitation --ckpt "$c" --motions "$motions" --split "$split" \
                    --device "$DEVICE" --worlds 512 --out "$runs/eval.$tag.$split.json" 2>&1 | tail -12
            done
        done
        if [ -n "$peak" ] && python3 - "$runs/eval.latest.train.json" "$runs/eval.peak.train.json" <<'PY'
import json, sys
try:
    succ = [json.load(open(p))["summary"]["succ"] for p in sys.argv[1:]]
except (OSError, ValueError, KeyError):  # an evaluation that did not finish: keep latest.pt
    sys.exit(1)
sys.exit(0 if succ[1] > succ[0] else 1)
PY
        then picked=peak; ckpt=$peak
        fi
        echo "$name: exporting $picked ($ckpt)"
        for split in train test; do
            [ -f "$runs/eval.$picked.$split.json" ] && cp "$runs/eval.$picked.$split.json" "$out/$name.$split.json"
        done
        # networks and normalisers without Adam (about 34 MB in bf16; the act-only policy is
        # `python -m train.export_policy warm.safetensors policy.safetensors` of it); a file comes
        # back only under 16 MiB, so it travels in parts
        python3 -m train.export_policy "$ckpt" "$runs/warm.safetensors" --warm-start
        split -b 15m -d "$runs/warm.safetensors" "$out/$name.warm.part"
        cp "$runs/metrics.jsonl" "$out/$name.metrics.jsonl"
        ;;
    finish)
        res=out/gpu-results
        [ -n "${KEEP:-}" ] || rm -rf "$res"
        mkdir -p "$res"
        # results.tar.gz after training and after each evaluation, so that a call cut short (its
        # device time ran out) still brings back the logs and whatever was evaluated
        pack() { tar -czf "$out/results.tar.gz" --exclude='*.warm.part*' -C "$res" .; }
        OUT=$res bash "$0" train "${2:-400}" || train_failed=1
        pack
        for name in $RUNS; do OUT=$res bash "$0" eval "$name"; pack; done
        # the b run with the highest training-split success ships
        best=$(python3 - "$res" <<'PY'
import json, pathlib, sys
res = pathlib.Path(sys.argv[1])
scores = {}
for f in res.glob("b_*.train.json"):  # NAME.train.json: the exported checkpoint's (not NAME.latest/peak.*)
    if f.name.count(".") == 2:
        scores[f.name.split(".")[0]] = json.loads(f.read_text())["summary"]["succ"]
print(max(scores, key=scores.get) if scores else "")
PY
)
        echo "best b run: $best"
        [ -n "$best" ] && cp "$res/$best".warm.part* "$out/" && echo "$best" > "$res/best.txt"
        rm -f "$res"/*.warm.part*
        pack
        [ -z "${train_failed:-}" ]
        ;;
    phc)
        # the PHC+ stages (train.phc_plus) in budgets that fit a few calls: P(0) (AMP, soft mining
        # with UNIFORM_MIX of the samples uniform) from INIT where given, the fail-state primitive,
        # the composer (K = 2: one imitation primitive; PHC+ has 3); residual actions, as the
        # shipped imitator. The same command in the next call on the machine resumes (stages.json);
        # at the end the export is evaluated (train, test, recovery) and comes back in parts.
        res=${PHC_OUT:-out/runs/phc}  # another folder for another run (an ablation) on the same machine
        secs=${2:-500}
        python3 -m train.phc_plus --motions "$MOTIONS" --out "$res" --run.num-worlds "$WORLDS" --run.device "$DEVICE" \
            --env.action-mode residual --num-primitives "${K:-2}" --primitive.time-limit "${P_SECS:-420}" \
            --recovery.time-limit "${R_SECS:-300}" --composer.time-limit "${C_SECS:-300}" --run.eval-every 25 \
            --composer.eval-every 50 --run.checkpoint-every 50 --run.log-every 5 \
            --mining.uniform-mix "${UNIFORM_MIX:-0.5}" --time-limit "$secs" ${INIT:+--run.init-from "$INIT"} \
            ${STOP_AFTER:+--stop-after "$STOP_AFTER"} $EXTRA >> "$res.log" 2>&1
        grep -E "^\[phc_plus\]|eval at|stopped|Error|error|Unrecognized" "$res.log" | tail -20
        # at most 8 files come back: the records in one archive (packed again after each step, so
        # that a call cut short still brings back what it has), the export in parts
        bundle=out/phc-results
        rm -rf "$bundle"; mkdir -p "$bundle"
        pack_phc() { tar -czf "$out/phc-results.tar.gz" -C "$bundle" .; }
        cp "$res/stages.json" "$bundle/" 2>/dev/null
        tail -c 200000 "$res.log" > "$bundle/phc.log"
        for stage in "$res"/*/; do
            [ -f "$stage/metrics.jsonl" ] && cp "$stage/metrics.jsonl" "$bundle/$(basename "$stage").metrics.jsonl"
        done
        pack_phc
        if [ -f "$res/phc_plus.safetensors" ]; then
            # K = 2 is about 51 MB in bf16 (3 parts); K = 3 (68 MB) would not fit in what a call returns
            split -b 15m -d "$res/phc_plus.safetensors" "$out/phc_plus.part"
            for split in train test; do
                timeout 100 python3 -m eval.imitation --ckpt "$res/phc_plus.safetensors" --motions "$MOTIONS" \
                    --split "$split" --device "$DEVICE" --worlds 512 --step-layout tiled --out "$bundle/$split.json" 2>&1 \
                | tail -4  # tiled: one world per clip, so 8 threads each shorten the rollout (docs/benchmarks.md)
                pack_phc
            done
            timeout 100 python3 -m eval.imitation --ckpt "$res/phc_plus.safetensors" --motions "$MOTIONS" \
                --split train --device "$DEVICE" --recovery both --out "$bundle/recovery.json" 2>&1 | tail -6
            pack_phc
        elif [ -n "${STOP_AFTER:-}" ] && python3 -c 'import json, sys; d = json.load(open(sys.argv[1]))
sys.exit(all(s["name"] != sys.argv[2] for s in d["completed"]))' "$res/stages.json" "$STOP_AFTER" 2>/dev/null; then
            # a run ended by STOP_AFTER (an ablation of P(0), a longer fail-state stage): that stage's
            # policy comes back in parts (2 in bf16); a fail-state primitive's recovery is evaluated here
            stage_policy=out/$(basename "$res").$STOP_AFTER.safetensors
            python3 -m train.export_policy "$res/$STOP_AFTER/latest.pt" "$stage_policy" | tail -1
            split -b 15m -d "$stage_policy" "$out/$STOP_AFTER.part"
            if [ "$STOP_AFTER" = "primitive_$(( ${K:-2} - 1 ))" ]; then
                timeout 100 python3 -m eval.imitation --ckpt "$stage_policy" --motions "$MOTIONS" \
                    --split train --device "$DEVICE" --recovery both --out "$bundle/recovery.json" 2>&1 | tail -6
                pack_phc
            fi
        fi
        ;;
    pulse)
        # the PULSE distillation (train.distill_pulse) from TEACHER (default: the shipped imitator)
        # for SECONDS of training, resumable (out/runs/pulse), the tiled layout (12 % faster env at
        # 8,192 worlds: docs/benchmarks.md); the export (two files of at most 15 MB,
        # as checkpoints/ ships it: --export-max-file-mb) evaluated on the train and test splits, and
        # its prior's random motion (eval.generate) from a walking start and from fallen poses
        res=${PULSE_OUT:-out/runs/pulse}
        resume=(); [ -f "$res/latest.pt" ] && resume=(--resume)
        mkdir -p out/pulse
        python3 -m train.distill_pulse --teacher "${TEACHER:-checkpoints/imitator/policy.safetensors}" \
            --motions "$MOTIONS" --out "$res" --num-worlds "$WORLDS" --device "$DEVICE" --time-limit "${2:-300}" \
            --eval-every 40 --checkpoint-every 40 --log-every 5 --step-layout tiled --eval-step-layout tiled \
            --export out/pulse/pulse.safetensors --export-max-file-mb 15 "${resume[@]}" $EXTRA >> "$res.log" 2>&1
        grep -E "^\[pulse\]|eval at|Error|error" "$res.log" | tail -12
        cp "$res/metrics.jsonl" "$out/pulse.metrics.jsonl" 2>/dev/null
        tail -c 100000 "$res.log" > "$out/pulse.log"
        [ -f out/pulse/pulse.safetensors ] || exit 1
        cp out/pulse/pulse*.safetensors "$out/"
        for split in train test; do
            timeout 60 python3 -m eval.imitation --ckpt out/pulse/pulse.safetensors --motions "$MOTIONS" \
                --split "$split" --device "$DEVICE" --worlds 512 --step-layout tiled --out "$out/pulse.$split.json" 2>&1 | tail -2
        done
        # random motion from the prior, 60 s: from a walking start and from fallen poses (statistics only)
        for start in walk fallen; do
            if [ "$start" = walk ]; then from=(--clip "${GEN_CLIP:-walk_normal_001}"); else from=(--start fallen); fi
            timeout 60 python3 -m eval.generate --model out/pulse/pulse.safetensors --motions "$MOTIONS" --seconds 60 \
                --worlds 8 --seed 0 --device "$DEVICE" --no-video --no-usd "${from[@]}" --out "out/pulse/gen_$start" 2>&1 | tail -1
            cp "out/pulse/gen_$start/stats.json" "$out/pulse.gen_$start.json" 2>/dev/null
        done
        ;;
    ablations)
        # a seed ablation table (eval.ablations phc | pulse): every row to SAMPLES samples, then
        # evaluated; resumable, so the same command in the next call goes on where this one stopped
        table=${2:?phc or pulse}
        res=out/runs/abl_$table
        # the PHC+ rows act in residual mode (as the shipped imitator); PULSE's decoder acts with
        # absolute targets (the default "phc" mode, the residual teacher's labels relabelled)
        mode=""; [ "$table" = phc ] && mode="--env.action-mode residual"
        python3 -m eval.ablations "$table" --motions "$MOTIONS" --out "$res" --samples "${SAMPLES:-1e8}" \
            --device "$DEVICE" --time-limit "${3:-540}" --teacher "${TEACHER:-checkpoints/imitator/policy.safetensors}" \
            --extra "--num-worlds $WORLDS $mode $EXTRA" \
            ${ABL_ARGS:-} 2>&1 | grep -E '^\[ablations\]|^\||Error|error' | tail -c 8000
        for f in table.md table.json; do [ -f "$res/$f" ] && cp "$res/$f" "$out/abl_$table.$f"; done
        ;;
    *) echo "usage: $0 bench | bench-short [S] | bench-mid [S] [S2] | profile | train SECONDS | eval RUN | finish SECONDS |" \
            "phc [SECONDS] | pulse [SECONDS] | ablations phc|pulse [SECONDS]" >&2; exit 2 ;;
esac
