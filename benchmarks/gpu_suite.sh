#!/usr/bin/env bash
# The GPU benchmark suite as run on the offline GPU host (after `source .c2/install.sh`, see
# ../shared/device/README.md). Results land in benchmarks/results/*_<tag>.json and are copied to $OUT.
#   bash benchmarks/gpu_suite.sh [env|env_quick|graph|graph_cb|cache_out|cache_in|profile_env|warm|solo|breakdown|buffer|learner|learner_target|learner_opts|learner_lowering|learner_variants|profile|study|study1|study27|studypair ...]     (default: env buffer learner)
set -uo pipefail
export PYTHONUNBUFFERED=1  # no MUJOCO_GL: the GPU host lacks EGL libs for mujoco.Renderer (baseline renders then error out, recorded)
TAG=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o 'H[0-9]\+' | tr 'A-Z' 'a-z')
TAG=${TAG:-gpu}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
R=benchmarks/results
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
filt() { grep -v '^Module ' ; }
[ $# -gt 0 ] || set -- env buffer learner
STUDY_ARGS=${STUDY_ARGS:---seeds 3 --num-worlds 32 --updates-per-iter 16 --image-size 64 --env-steps 24000 --eval-every 2000}
for what in "$@"; do
  case $what in
    env) timeout "${ENV_TIMEOUT:-420}" python benchmarks/env_throughput.py --worlds 8192 --res 64,128 \
           --steps 20 --repeats 5 --baseline-steps 40 --render-baseline --alt-physics 0.01x10 --device-tag "$TAG" 2>&1 | filt | tee "$OUT/env.log"
         cp $R/env_throughput_"$TAG".json "$OUT"/ ;;
    env_quick) timeout "${ENV_TIMEOUT:-300}" python benchmarks/env_throughput.py --worlds "${ENV_WORLDS:-8192}" \
           --res ${ENV_RES:-64,128} --steps 20 --repeats 5 --baseline-steps 40 ${ENV_ARGS:-} --device-tag "$TAG" 2>&1 | filt | tee "$OUT/env.log"
         cp $R/env_throughput_"$TAG".json "$OUT"/ ;;
    cache_out) # Warp's kernel cache (built on this machine's sm_90) to $OUT, for a later fresh machine's carry
         tar -C "$HOME/.cache" -cf - warp | xz -T0 -6 > "$OUT/warp_cache.tar.xz"; ls -la "$OUT/warp_cache.tar.xz" ;;
    cache_in) # restore it from a carried folder (CACHE_DIR, default .c3): saves the ~130 s kernel build
         mkdir -p "$HOME/.cache" && xz -dc "${CACHE_DIR:-.c3}/warp_cache.tar.xz" | tar -C "$HOME/.cache" -xf - \
           && du -sh "$HOME/.cache/warp" ;;
    graph) # the headline row (8192 worlds, 2 x 128^2, the donated state stepped forward) under each Warp graph mode;
           # GRAPH_ARGS="--cull-baseline" adds the row with every geom in the BVH first
         timeout "${GRAPH_TIMEOUT:-420}" python benchmarks/env_throughput.py --worlds "${ENV_WORLDS:-8192}" --res 128 \
           --steps 20 --repeats 5 --baseline-steps 40 --skip-physics-only \
           --graph-modes ${GRAPH_MODES:-auto,warp_staged_ex,warp_staged,jax} --loops ${GRAPH_LOOPS:-python,scan} \
           ${GRAPH_ARGS:-} --device-tag "$TAG" --out $R/env_throughput_"$TAG"_graph${GRAPH_TAG:-}.json 2>&1 | filt | tee "$OUT/env_graph${GRAPH_TAG:-}.log"
         cp $R/env_throughput_"$TAG"_graph${GRAPH_TAG:-}.json "$OUT"/ ;;
    graph_cb) # graph_mode "jax" with XLA's command buffers also capturing custom calls and loops (one process)
         XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=${CB_TYPES:-FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,WHILE,CONDITIONAL}" \
           GRAPH_TAG=_cb GRAPH_MODES=${GRAPH_MODES:-jax,auto} bash "$0" graph ;;
    profile_env) timeout "${PROFILE_ENV_TIMEOUT:-420}" python benchmarks/profile_env.py --worlds "${ENV_WORLDS:-8192}" \
           --res 128 --calls 10 --baseline-controller ${PE_ARGS:-} --device-tag "$TAG" --out $R/profile_env_"$TAG"${PE_TAG:-}.json \
           2>&1 | filt | tee "$OUT/profile_env${PE_TAG:-}.log"
         cp $R/profile_env_"$TAG"${PE_TAG:-}.json "$OUT"/ ;;
    breakdown) timeout "${BREAKDOWN_TIMEOUT:-400}" python benchmarks/train_breakdown.py --seeds 1,3 --num-worlds 32 \
           --image-size 64 --calls 5 ${BREAKDOWN_ARGS:-} --device-tag "$TAG" 2>&1 | filt | tee "$OUT/breakdown.log"
         cp $R/train_breakdown_"$TAG".json "$OUT"/ ;;
    buffer) timeout 90 python benchmarks/buffer_throughput.py --iters 50 --capacity 20000 \
           --device-tag "$TAG" 2>&1 | filt | tee "$OUT/buffer.log"
         cp $R/buffer_throughput_"$TAG".json "$OUT"/ ;;
    learner) timeout 150 python benchmarks/learner_throughput.py --device-tag "$TAG" --utd 8 \
           --modes scan,naive,sampling --calls 20 2>&1 | filt | tee "$OUT/learner.log"
         cp $R/learner_throughput_"$TAG".json "$OUT"/ ;;
    learner_opts) # the learner's throughput options at the training profile's U = 16, SERL's ratio 4 (no Warp needed)
         LT="timeout 200 python benchmarks/learner_throughput.py --device-tag $TAG --utd 16 --ratio 4 --calls 40 --resolutions 128"
         $LT --modes scan --trunks patch4 --dtypes bfloat16 \
           --agent "|optimizer_layout=flat|actor_embedding=reuse|target_batching=per_call|optimizer_layout=flat;actor_embedding=reuse|optimizer_layout=flat;actor_embedding=reuse;target_batching=per_call" \
           --out $OUT/learner_opts_"$TAG"_patch4_bf16.json 2>&1 | filt | tee "$OUT/learner_opts.log"
         $LT --modes scan --trunks patch4,default --dtypes float32 --agent "|optimizer_layout=flat;actor_embedding=reuse" \
           --out $OUT/learner_opts_"$TAG"_fp32.json 2>&1 | filt | tee -a "$OUT/learner_opts.log"
         $LT --modes scan --trunks default --dtypes bfloat16 --agent "|optimizer_layout=flat;actor_embedding=reuse;target_batching=per_call" \
           --out $OUT/learner_opts_"$TAG"_default_bf16.json 2>&1 | filt | tee -a "$OUT/learner_opts.log"
         $LT --modes sampling --resolutions 128,64 --trunks patch4 --dtypes bfloat16 --agent "|optimizer_layout=flat;actor_embedding=reuse" \
           --out $OUT/learner_opts_"$TAG"_sampling.json 2>&1 | filt | tee -a "$OUT/learner_opts.log"
         timeout 120 python benchmarks/profile_update.py --res 128 --dtype bfloat16 --utd 16 --top 60 --device-tag "$TAG" \
           --agent "critic_actor_ratio=4;conv_kernel_sizes=4,3,3,3;conv_strides=4,2,2,1" \
           --out $OUT/profile_update_"$TAG"_128_bf16_patch4_r4.json 2>&1 | filt | tail -4 | tee -a "$OUT/learner_opts.log" ;;
    learner_target) # the issue-4 target row alone (~2 min): patch4 bf16, 128^2, U = 16, ratio 4, as is and with
                    # flat + reuse, critic updates alone and with K = 27 sampling inside the call
         timeout 300 python benchmarks/learner_throughput.py --device-tag $TAG --utd 16 --ratio 4 --calls 40 \
           --resolutions 128 --trunks patch4 --dtypes bfloat16 --modes scan,sampling \
           --agent "|optimizer_layout=flat;actor_embedding=reuse" \
           --out $OUT/learner_target_"$TAG".json 2>&1 | filt | tee "$OUT/learner_target.log" ;;
    learner_lowering) # patch4 bf16 at U = 16, ratio 4: the stem's lowerings with and without flat + reuse, then K = 27 sampling
         LT="timeout 200 python benchmarks/learner_throughput.py --device-tag $TAG --utd 16 --ratio 4 --calls 40 --resolutions 128 --trunks patch4 --dtypes bfloat16"
         $LT --modes scan --conv-lowering ${LOW:-xla,pad_stem,stem_patches} --agent "|optimizer_layout=flat;actor_embedding=reuse" \
           --out $OUT/learner_lowering_"$TAG".json 2>&1 | filt | tee "$OUT/learner_lowering.log"
         $LT --modes sampling --conv-lowering ${SAMPLING_LOW:-xla} --agent "|optimizer_layout=flat;actor_embedding=reuse" \
           --out $OUT/learner_lowering_"$TAG"_sampling.json 2>&1 | filt | tee -a "$OUT/learner_lowering.log" ;;
    warm) # builds Warp's kernels for the study's env (32 worlds, 64^2) so later runs find them cached
         t0=$SECONDS; timeout 300 python benchmarks/env_throughput.py --worlds 32 --res 64 --steps 2 --baseline-steps 0 \
           --skip-physics-only --device-tag warm > "$OUT/warm.log" 2>&1
         echo "warm: rc $? after $((SECONDS - t0)) s (Warp kernel build + one tiny env benchmark)" | tee -a "$OUT/warm.log" ;;
    learner_variants) timeout ${LEARNER_TIMEOUT:-240} python benchmarks/learner_throughput.py --device-tag "$TAG" --utd 8 \
           --modes scan --calls 20 --camera-batching ${CB:-per_camera} --conv-lowering ${LOW:-xla,stem_patches,patches} \
           --trunks ${TRUNKS:-default} --resolutions ${RES:-128,64} \
           --out $R/learner_variants_"$TAG".json \
           2>&1 | filt | tee "$OUT/learner_variants.log"
         cp $R/learner_variants_"$TAG".json "$OUT"/ ;;
    profile) for dt in float32 bfloat16; do timeout 120 python benchmarks/profile_update.py --res 128 --dtype $dt \
           --device-tag "$TAG" 2>&1 | filt | tee -a "$OUT/profile.log"; done
         timeout 120 python benchmarks/profile_update.py --res 64 --dtype float32 --seeds 3 \
           --device-tag "$TAG" --out $R/profile_update_"$TAG"_64_float32_3seeds.json 2>&1 | filt | tee -a "$OUT/profile.log"
         cp $R/profile_update_"$TAG"_*.json "$OUT"/ ;;
    studypair)  # K=1 and K=27 as two processes sharing the GPU (half its memory each): both curves in one call;
                # their wall-clock figures are for a shared GPU, not comparable with a study run alone
         for KV in 1 27; do NAME=peg_insert_study_"$TAG"_K$KV
           XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout ${STUDY_TIMEOUT:-540} python benchmarks/peg_insert_study.py \
             --device-tag "$TAG" --K-values $KV --out $R/$NAME.json --runs-dir runs/study_K$KV \
             $STUDY_ARGS > "$OUT/study_K$KV.log" 2>&1 &
         done; wait
         for KV in 1 27; do cp $R/peg_insert_study_"$TAG"_K$KV.json $R/peg_insert_study_"$TAG"_K${KV}_curves.png "$OUT"/
           for k in runs/study_K$KV/*/; do cp "$k/metrics.jsonl" "$OUT/metrics_K${KV}_$(basename "$k").jsonl"; done; done
         tail -n 5 "$OUT"/study_K*.log ;;
    solo)  # single-seed runs one after another, alone on the GPU: SOLO="27:0 1:0 27:1" (K:seed pairs);
           # SOLO_TAG="_patch4" SOLO_ARGS="... --conv-trunk patch4" keeps a variant's files apart
         SOLO_ARGS=${SOLO_ARGS:---num-worlds 32 --updates-per-iter 16 --image-size 64 --env-steps 18432 --eval-every 2048}
         for KS in ${SOLO:-27:0 1:0}; do KV=${KS%:*}; SD=${KS#*:}; NAME=peg_insert_study_"$TAG"_1seed_K${KV}_seed$SD${SOLO_TAG:-}
           RD=runs/solo_K${KV}_s$SD${SOLO_TAG:-}; rm -rf $RD  # a run dir left by an earlier call on this machine would be refused
           timeout ${STUDY_TIMEOUT:-200} python benchmarks/peg_insert_study.py --device-tag "$TAG" --K-values $KV \
             --seeds 1 --seed $SD --out $R/$NAME.json --runs-dir $RD $SOLO_ARGS > "$OUT/$NAME.log" 2>&1
           cp $R/$NAME.json "$OUT"/; cp $RD/*/metrics.jsonl "$OUT/${NAME}_metrics.jsonl"
           grep -h "startup\|eval @" "$OUT/$NAME.log" | tail -12
           if [ -n "${SOLO_TAR:-}" ]; then  # a call returns at most 8 files: bundle each run's three
             tar -C "$OUT" -rf "$OUT/$SOLO_TAR" "$NAME.json" "$NAME.log" "${NAME}_metrics.jsonl" \
               && rm -f "$OUT/$NAME.json" "$OUT/$NAME.log" "$OUT/${NAME}_metrics.jsonl"; fi; done ;;
    study|study1|study27) KV=${what#study}; KV=${KV:-1,27}; NAME=peg_insert_study_"$TAG"_K${KV/,/_}
         timeout ${STUDY_TIMEOUT:-540} python benchmarks/peg_insert_study.py --device-tag "$TAG" --K-values "$KV" \
           --out $R/$NAME.json --runs-dir runs/study_K${KV/,/_} \
           $STUDY_ARGS \
           2>&1 | filt | tee "$OUT/study_K${KV/,/_}.log"
         cp $R/$NAME.json $R/${NAME}_curves.png "$OUT"/
         for k in runs/study_K${KV/,/_}/*/; do cp "$k/metrics.jsonl" "$OUT/metrics_$(basename "$k").jsonl"; done ;;
  esac
done
ls -la "$OUT"
