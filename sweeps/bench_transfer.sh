#!/usr/bin/env bash
# Benchmark suite of the transfer pipeline (issue 6): the real recordings with an object (60-frame windows) plus
# synthetic clips, for the Shadow and EyeSight hands, in MuJoCo and PyBullet; then a markdown table + JSON + plot
# (rotation / translation error, MPJPE, CD, S1-S3, penetration, wall-clock per clip and per stage).
#
# One job = one clip x hand: stages 1-2 once, then for each simulator residual physics + the planners. Jobs are
# independent (each writes only runs/bench__CLIP__HAND__*), so the same file runs
#   bash sweeps/bench_transfer.sh                       every job in turn, then the aggregation
#   bash sweeps/bench_transfer.sh list                  job ids and what they run
#   bash sweeps/bench_transfer.sh job K                 job K only, e.g. under GNU parallel:
#       bash sweeps/bench_transfer.sh ids | parallel -j2 bash sweeps/bench_transfer.sh job {} && \
#       bash sweeps/bench_transfer.sh aggregate
#   SLURM_ARRAY_TASK_ID=K bash sweeps/bench_transfer.sh (sbatch --array=0-$((N-1)) sweeps/bench_transfer.sh)
#   bash sweeps/bench_transfer.sh aggregate             table from the run folders -> runs/bench_transfer.{md,json,png}
# Env: CLIPS (real | synthetic | all, default all), HANDS (default "shadow eyesight"), SIMS (default
#      "mujoco pybullet"), MUJOCO_PLANNERS (default "sampling gradient"), PYBULLET_PLANNERS (default "gradient"),
#      MPC_SEEDS (default "0"; several, e.g. "0 1 2": one MPC run per seed (open-loop once), named __seedK for
#      K > 0, and the table averages them per clip with their spread: one seed's DexMV rotation error ranged 7.9-29
#      deg),
#      TRANSFER_SEEDS (default "0"; several, e.g. "0 1 2": stages 1-2 once per seed (quasisim_transfer --seed),
#      named __tseedK for K > 0, each followed by its residual and MPC runs; the table averages a clip over transfer
#      and MPC seeds alike: whether the stiffest curriculum simulators keep DexMV's bottle changed with the transfer
#      seed in 1 of 3 seeds),
#      TRANSFER_ARGS (extra quasisim_transfer.py options for every transfer, e.g. "--lr 5e-4 --lr-actuation 5e-3";
#      give such a sweep its own PREFIX: a transfer.pt already there is reused),
#      PREFIX (run-name prefix, default bench).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PREFIX="${PREFIX:-bench}"
HANDS=(${HANDS:-shadow eyesight})
SIMS=(${SIMS:-mujoco pybullet})
MUJOCO_PLANNERS="${MUJOCO_PLANNERS:-sampling gradient}"
PYBULLET_PLANNERS="${PYBULLET_PLANNERS:-gradient}"
MPC_SEEDS=(${MPC_SEEDS:-0})
TRANSFER_SEEDS=(${TRANSFER_SEEDS:-0})
TRANSFER_ARGS=(${TRANSFER_ARGS:-})
DATA=../shared/data
# name|demo spec|frames window (60 frames: DexMV's lift of the mustard bottle, TACO's lift-off of the tool)
REAL=("dexmv_mustard|$DATA/dexmv_relocate_mustard|50:110" "taco_017|$DATA/taco/20231104_017.pkl|20:80")
SYNTH=()
for spec in ${SYNTHETIC:-lift:box lift:cylinder lift:mug rotate:box rotate:cylinder slide:box slide:duck \
                         place:mug}; do
  SYNTH+=("syn_${spec//:/_}|synthetic:$spec|")
done
case "${CLIPS:-all}" in
  real) ALL=("${REAL[@]}") ;;
  synthetic) ALL=("${SYNTH[@]}") ;;
  all) ALL=("${REAL[@]}" "${SYNTH[@]}") ;;
  *) echo "CLIPS must be real, synthetic or all" >&2; exit 2 ;;
esac
JOBS=()
for clip in "${ALL[@]}"; do for hand in "${HANDS[@]}"; do JOBS+=("$clip|$hand"); done; done

run_job() {
  IFS='|' read -r name spec frames hand <<<"${JOBS[$1]}"
  local fr=()
  [[ -n "$frames" ]] && fr=(--frames "$frames")
  for tseed in "${TRANSFER_SEEDS[@]}"; do
    local base="${PREFIX}__${name}__${hand}"
    [[ "$tseed" != 0 ]] && base+="__tseed${tseed}"
    [[ -f "runs/${base}__transfer/transfer.pt" ]] ||
      python quasisim_transfer.py --demo "$spec" "${fr[@]}" --hand "$hand" --seed "$tseed" \
        --run-name "${base}__transfer" "${TRANSFER_ARGS[@]}"
    for sim in "${SIMS[@]}"; do
      python residual_train.py --transfer "runs/${base}__transfer/transfer.pt" --sim "$sim" \
        --run-name "${base}__${sim}__residual"
      planners="$MUJOCO_PLANNERS"
      [[ "$sim" == pybullet ]] && planners="$PYBULLET_PLANNERS"
      for planner in $planners; do
        seeds=("${MPC_SEEDS[@]}")
        [[ "$planner" == open-loop ]] && seeds=(0)  # a replay draws nothing: b14 ran it 3x to identical figures
        for seed in "${seeds[@]}"; do
          local tag=""
          [[ "$seed" != 0 ]] && tag="__seed${seed}"
          python mpc_track.py --transfer "runs/${base}__transfer/transfer.pt" \
            --residual "runs/${base}__${sim}__residual/residual.pt" --sim "$sim" --planner "$planner" \
            --seed "$seed" --run-name "${base}__${sim}__${planner}${tag}"
        done
      done
    done
  done
}

aggregate() {
  python sweeps/aggregate.py --runs "runs/${PREFIX}__*" --out "runs/${PREFIX}_transfer"
}

. sweeps/_dispatch.sh  # the script has cd-ed to the repository root
dispatch "$@"
