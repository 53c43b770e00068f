#!/usr/bin/env bash
# Thesis Fig. 4.1: position vs delta vs velocity control (observation joint+control+box+force, fixed block).
# Independent jobs, one run folder each (runs/thesis_controllers/<controller>__<seed>):
#   sweeps/thesis_controllers.sh                 all jobs in sequence, then the plot and table
#   sweeps/thesis_controllers.sh --list | parallel -j 1     (GNU parallel; one job per line)
#   sbatch --array=0-8 sweeps/thesis_controllers.sh         (SLURM_ARRAY_TASK_ID picks one job)
# STEPS, SEEDS and EXTRA (more ppo_eyesight.py flags) are environment variables. Last line: plot_thesis.py's JSON.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
STEPS="${STEPS:-1000000}" SEEDS="${SEEDS:-1 2 3}" EXTRA="${EXTRA:-}"
jobs=()
for c in position delta velocity; do
  for s in $SEEDS; do
    jobs+=("python ppo_eyesight.py --controller $c --obs joint+control+box+force --seed $s --total-timesteps $STEPS \
--exp-name controller_$c --run-name thesis_controllers/${c}__$s $EXTRA")
  done
done
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then eval "${jobs[$SLURM_ARRAY_TASK_ID]}"; exit; fi
if [ "${1:-}" = "--list" ]; then printf '%s\n' "${jobs[@]}"; exit; fi
for j in "${jobs[@]}"; do eval "$j"; done
python sweeps/plot_thesis.py runs/thesis_controllers --tags charts/mean_reward charts/success_rate
