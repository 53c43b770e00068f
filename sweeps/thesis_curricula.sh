#!/usr/bin/env bash
# Thesis Figs. 4.3-4.4: fixed block vs randomised block without curriculum, with the progressive curriculum
# (eq. 4.5, alpha 0.1) and with the success curriculum (eq. 4.7, threshold 0.5); delta control,
# joint+control+box+force. One run folder per config x seed (runs/thesis_curricula/<config>__<seed>):
#   sweeps/thesis_curricula.sh | ... --list | parallel -j 1 | sbatch --array=0-11 sweeps/thesis_curricula.sh
# STEPS, SEEDS, EXTRA as environment variables. Last line: plot_thesis.py's JSON.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
STEPS="${STEPS:-3000000}" SEEDS="${SEEDS:-1 2 3}" EXTRA="${EXTRA:-}"
OBS=joint+control+box+force
jobs=()
for cfg in "fixed:$OBS:none" "randombox:$OBS+randombox:none" "progressive:$OBS+randombox:progressive" \
           "success:$OBS+randombox:success"; do
  IFS=: read -r name obs cur <<<"$cfg"
  for s in $SEEDS; do
    jobs+=("python ppo_eyesight.py --controller delta --obs $obs --curriculum $cur --seed $s \
--total-timesteps $STEPS --exp-name curriculum_$name --run-name thesis_curricula/${name}__$s $EXTRA")
  done
done
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then eval "${jobs[$SLURM_ARRAY_TASK_ID]}"; exit; fi
if [ "${1:-}" = "--list" ]; then printf '%s\n' "${jobs[@]}"; exit; fi
for j in "${jobs[@]}"; do eval "$j"; done
python sweeps/plot_thesis.py runs/thesis_curricula --tags charts/mean_reward charts/success_rate curriculum/level
