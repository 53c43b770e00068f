#!/usr/bin/env bash
# The seed's ablations (QuasiSim Table 2 / B.2 / C.2) on the real clips with the Shadow hand in MuJoCo:
#   full          curriculum of Table 4, residual physics, closed-loop MPC (sampling and gradient)
#   table5        Curriculum II (the seed's Table 5) instead of Table 4
#   no_curriculum only the stiffest simulator (the last row of Table 4), no curriculum
#   no_residual   MPC without residual physics: gradient through the base quasi simulator (--model base), the
#                 randomized-smoothing baseline (--model base-soften), sampling over the transfer's own controls
#   open_loop     open-loop replay of the residual stage's controls vs the MPC runs above
# One job = one clip x variant -> runs/abl__CLIP__VARIANT*; the same file runs
#   bash sweeps/ablations.sh                 every job in turn, then the table -> runs/abl_ablations.{md,json,png}
#   bash sweeps/ablations.sh list | ids      the jobs
#   bash sweeps/ablations.sh job K           one job (GNU parallel: ... ids | parallel -j2 bash sweeps/ablations.sh job {})
#   SLURM_ARRAY_TASK_ID=K bash sweeps/ablations.sh
#   bash sweeps/ablations.sh aggregate
# Env: HAND (default shadow), SIM (default mujoco), PREFIX (default abl), GRADIENT (default 1; 0 skips the gradient-MPC
#      runs, ~15 min per clip each on 2 cores). The no_residual and open_loop variants
# reuse the full variant's transfer / residual when they exist (run the full job first), else make them.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PREFIX="${PREFIX:-abl}"
HAND="${HAND:-shadow}"
SIM="${SIM:-mujoco}"
GRADIENT="${GRADIENT:-1}"
DATA=../shared/data
CLIPS=("dexmv_mustard|$DATA/dexmv_relocate_mustard|50:110" "taco_017|$DATA/taco/20231104_017.pkl|20:80")
VARIANTS=(full table5 no_curriculum no_residual open_loop)
JOBS=()
for clip in "${CLIPS[@]}"; do for v in "${VARIANTS[@]}"; do JOBS+=("$clip|$v"); done; done

transfer() {  # name spec frames run [extra quasisim_transfer flags]
  local name=$1 spec=$2 frames=$3 run=$4
  shift 4
  [[ -f "runs/$run/transfer.pt" ]] ||
    python quasisim_transfer.py --demo "$spec" --frames "$frames" --hand "$HAND" --run-name "$run" "$@"
}

residual() {  # transfer-run residual-run
  [[ -f "runs/$2/residual.pt" ]] || python residual_train.py --transfer "runs/$1/transfer.pt" --sim "$SIM" --run-name "$2"
}

mpc() {  # transfer-run run-name [mpc_track flags]
  local t=$1 run=$2
  shift 2
  python mpc_track.py --transfer "runs/$t/transfer.pt" --sim "$SIM" --run-name "$run" "$@"
}

run_job() {
  IFS='|' read -r name spec frames variant <<<"${JOBS[$1]}"
  local b="${PREFIX}__${name}"
  case "$variant" in
    full | no_residual | open_loop)
      transfer "$name" "$spec" "$frames" "${b}__full__transfer"
      residual "${b}__full__transfer" "${b}__full__residual" ;;
  esac
  case "$variant" in
    full)
      planners=(sampling)
      [[ "$GRADIENT" == 1 ]] && planners+=(gradient)
      for p in "${planners[@]}"; do
        mpc "${b}__full__transfer" "${b}__full__${p}" --residual "runs/${b}__full__residual/residual.pt" --planner "$p"
      done ;;
    table5 | no_curriculum)
      if [[ "$variant" == table5 ]]; then
        transfer "$name" "$spec" "$frames" "${b}__${variant}__transfer" --curriculum table5
      else
        stiff=$(python -c "import quasisim_transfer as qt; print(*qt.CURRICULA['table4'][-1])")
        # shellcheck disable=SC2086
        transfer "$name" "$spec" "$frames" "${b}__${variant}__transfer" --curriculum-table $stiff
      fi
      residual "${b}__${variant}__transfer" "${b}__${variant}__residual"
      mpc "${b}__${variant}__transfer" "${b}__${variant}__sampling" \
        --residual "runs/${b}__${variant}__residual/residual.pt" --planner sampling ;;
    no_residual)
      if [[ "$GRADIENT" == 1 ]]; then
        mpc "${b}__full__transfer" "${b}__no_residual__gradient_base" --planner gradient --model base
        mpc "${b}__full__transfer" "${b}__no_residual__gradient_soften" --planner gradient --model base-soften
      fi
      mpc "${b}__full__transfer" "${b}__no_residual__sampling" --planner sampling
      mpc "${b}__full__transfer" "${b}__no_residual__open_loop" --planner open-loop ;;
    open_loop)
      mpc "${b}__full__transfer" "${b}__open_loop__open_loop" --residual "runs/${b}__full__residual/residual.pt" \
        --planner open-loop ;;
  esac
}

aggregate() {
  python sweeps/aggregate.py --runs "runs/${PREFIX}__*" --group-by config planner model set --out "runs/${PREFIX}_ablations"
}

. sweeps/_dispatch.sh  # the script has cd-ed to the repository root
dispatch "$@"
