#!/usr/bin/env bash
# Thesis Fig. 4.2: observation spaces (delta control). Names as in the figure; history+box uses history4 (the
# thesis does not give n). One run folder per config x seed (runs/thesis_obs/<obs>__<seed>):
#   sweeps/thesis_obs.sh | sweeps/thesis_obs.sh --list | parallel -j 1 | sbatch --array=0-14 sweeps/thesis_obs.sh
# STEPS, SEEDS, EXTRA as environment variables. Last line: plot_thesis.py's JSON.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
STEPS="${STEPS:-1500000}" SEEDS="${SEEDS:-1 2 3}" EXTRA="${EXTRA:-}"
jobs=()
for o in joint+box joint+box+force history4+box joint+box+randombox joint+box+force+randombox; do
  for s in $SEEDS; do
    jobs+=("python ppo_eyesight.py --controller delta --obs $o --seed $s --total-timesteps $STEPS \
--exp-name obs_$o --run-name thesis_obs/${o}__$s $EXTRA")
  done
done
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then eval "${jobs[$SLURM_ARRAY_TASK_ID]}"; exit; fi
if [ "${1:-}" = "--list" ]; then printf '%s\n' "${jobs[@]}"; exit; fi
for j in "${jobs[@]}"; do eval "$j"; done
python sweeps/plot_thesis.py runs/thesis_obs --tags charts/mean_reward charts/success_rate
