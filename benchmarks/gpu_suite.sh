#!/usr/bin/env bash
# The GPU benchmarks, from any directory on a machine with one NVIDIA GPU:
#   bash benchmarks/gpu_suite.sh [env|learner|buffer|study|prestudy|ablations|classifier|cable|relocation ...] (default: all)
# Each mode writes benchmarks/results/<benchmark>_<gpu>.json (e.g. env_throughput_h100.json; the study also
# its _curves.png, and its run dirs under runs/); then RESULTS.md is regenerated from every JSON there.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -gt 0 ] || set -- env learner buffer study prestudy ablations classifier cable relocation
for mode in "$@"; do
  case $mode in
    env|learner|buffer|study|prestudy|ablations|classifier|cable|relocation) ;;
    *) echo "unknown mode $mode; allowed: env, learner, buffer, study, prestudy, ablations, classifier, cable, relocation" >&2
       exit 2 ;;
  esac
done
GPU=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)
TAG=$(echo "$GPU" | grep -oiE '[a-z]*[0-9]+' | head -1 | tr 'A-Z' 'a-z' || true)
TAG=${TAG:-gpu}
echo "GPU: $GPU (file tag: $TAG)"

for mode in "$@"; do
  case $mode in
    env)  # env-steps/s of 8,192 worlds with both wrist cameras at 128^2, peg insertion and cable routing: one
          # jitted call per step, and blocks of 20 steps in one lax.scan (as training steps); baseline:
          # mujoco.mj_step, one world on the CPU
      python benchmarks/env_throughput.py --tasks peg_insert,cable_route --worlds 8192 --res 128 --steps 20 \
        --repeats 5 --baseline-steps 40 --skip-physics-only --loops python,scan --gl egl --device-tag "$TAG" ;;
    learner)  # RLPD critic updates/s, the default trunk against patch4 (the GPU profile's), 128^2 and 64^2; and the
              # aggregate of a vmapped grid of runs (K per run as data) next to one agent with sampling
      python benchmarks/learner_throughput.py --resolutions 128,64 --trunks default,patch4 --calls 20 \
        --grid-runs 10,50 --device-tag "$TAG" ;;
    buffer)  # K = 27 symmetric sampling on the device against host NumPy + cv2.remap
      python benchmarks/buffer_throughput.py --iters 50 --capacity 20000 --device-tag "$TAG" ;;
    study)  # peg insertion in the throughput regime (32 worlds, 64^2, 16 critic updates per step of all worlds):
            # K = 1 (SERL) against K = 27, 3 seeds, one program to 16,384 env steps (resumable)
      if [ -f runs/peg_study/study.json ]; then
        python benchmarks/prestudy.py --study-dir runs/peg_study --resume --name peg_insert_study --device-tag "$TAG"
      else
        python benchmarks/prestudy.py --study-dir runs/peg_study --name peg_insert_study --device-tag "$TAG" -- \
          --K 1,27 --width 0.3 --seeds 3 --regime throughput --num-worlds 32 --updates-per-iter 16 --image-size 64 \
          --env-steps 16384 --eval-every 2048
      fi ;;
    prestudy)  # the K x W pre-study in the robot's regime: 4 K x 3 W x 5 seeds (K = 1 once per seed: 50 runs) to
               # 10,000 env steps, in 5 programs of 10 runs (one agent already fills an H100: 10 vmapped runs give
               # 605 critic updates/s summed, 50 give 630); about 38 min on an H100 (docs/PRESTUDY.md, Cost);
               # resumable: rerun the same line, finished programs are kept
      if [ -f runs/prestudy_peg/study.json ]; then
        python benchmarks/prestudy.py --study-dir runs/prestudy_peg --resume --device-tag "$TAG"
      else
        python benchmarks/prestudy.py --study-dir runs/prestudy_peg --device-tag "$TAG" -- \
          --K 1,3,9,27 --width 0.1,0.175,0.3 --seeds 5 --parallel-runs 10
      fi ;;
    ablations)  # what could move the pre-study's answer: K = 1 against K = 27 (W = 0.3), 3 seeds, robot regime, one
                # setting changed each: the buffer's capacity in real transitions (the regime's 3.6M virtual entries
                # hold 4,938 real at K = 27), and 8 critic updates per 30 env steps (0.27 per transition, not 1.87);
                # one program of 6 runs each (resumable)
      for ab in "capacity_real --capacity-unit real" "utd_low --updates-per-iter 8"; do
        read -r name flags <<< "$ab"
        if [ -f runs/prestudy_peg_$name/study.json ]; then
          python benchmarks/prestudy.py --study-dir runs/prestudy_peg_$name --resume --name prestudy_peg_$name \
            --device-tag "$TAG"
        else
          python benchmarks/prestudy.py --study-dir runs/prestudy_peg_$name --name prestudy_peg_$name \
            --device-tag "$TAG" -- --K 1,27 --width 0.3 --seeds 3 $flags
        fi
      done ;;
    classifier)  # the peg reward classifier (collect, train, precision/recall on 1,000 fresh episodes), then K = 27
                 # trained with it against the privileged reward, 2 seeds each, 0.5 critic updates per env step
                 # (the GPU profile's 0.25 left both short of 90% at 20k env steps)
      [ -f runs/clf_peg128/classifier/classifier.json ] || python benchmarks/reward_classifier.py --task peg_insert \
        --image-size 128 --per-class 1000 --episodes 1000 --out runs/clf_peg128 --device-tag "$TAG"
      python benchmarks/classifier_training.py --classifier runs/clf_peg128/classifier --K 27 --seeds 2 \
        --env-steps 40000 --out-dir runs/clf_training_peg --device-tag "$TAG" -- --updates-per-iter 32 ;;
    cable)  # cable routing from pixels: K = 1 against K = 27 (W = 0.3), 3 seeds each, 128^2, 0.5 critic updates per
            # env step, in 2 programs of 3 runs (6 in one need ~112 GiB); about 11 min on an H100 (resumable); then
            # its reward classifier on 1,000 fresh episodes, from 4,000 frames a class and 6,000 steps
      if [ -f runs/cable_study/study.json ]; then
        python benchmarks/prestudy.py --study-dir runs/cable_study --resume --name cable_route_study --device-tag "$TAG"
      else
        python benchmarks/prestudy.py --study-dir runs/cable_study --name cable_route_study --device-tag "$TAG" -- \
          --task cable_route --K 1,27 --width 0.3 --seeds 3 --regime throughput --env-steps 50000 --updates-per-iter 32 \
          --parallel-runs 3
      fi
      [ -f runs/clf_cable128/classifier/classifier.json ] || python benchmarks/reward_classifier.py \
        --task cable_route --image-size 128 --per-class 4000 --steps 6000 --episodes 1000 --out runs/clf_cable128 \
        --device-tag "$TAG" ;;
    relocation)  # object relocation, reset-free forward/backward from the wrist and the warped front camera: K x W =
                 # {1,3,9,27} x {0.175,0.3}, 3 seeds (K = 1 once per seed: 21 runs, each two policies), the robot's
                 # regime to 10,000 env steps, in 3 programs of 7 runs, from the task's frozen encoders pretrained
                 # in the sim (the first program pretrains them into runs/encoders/) and with its behaviour cloning
                 # on the demos; on an H100 a program (measured before the cloning existed) trains
                 # at about 100 env steps/s (12 min; resumable: rerun the same line); then its front-camera reward
                 # classifier on 1,000 fresh episodes (6 min)
      if [ -f runs/relocation_study/study.json ]; then
        python benchmarks/prestudy.py --study-dir runs/relocation_study --resume --name object_relocation_study \
          --device-tag "$TAG"
      else
        python benchmarks/prestudy.py --study-dir runs/relocation_study --name object_relocation_study --device-tag "$TAG" \
          -- --task object_relocation --K 1,3,9,27 --width 0.175,0.3 --seeds 3 --parallel-runs 7
      fi
      [ -f runs/clf_reloc128/classifier/classifier.json ] || python benchmarks/reward_classifier.py \
        --task object_relocation --image-size 128 --per-class 1000 --episodes 1000 --out runs/clf_reloc128 \
        --device-tag "$TAG" ;;
  esac
done
python benchmarks/report.py
