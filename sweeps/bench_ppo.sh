#!/usr/bin/env bash
# The thesis's final configuration (delta control, joint+control+box+force) trained for 3 M env steps on this
# machine: (1) the fixed block, goal >= 90 % lift success; (2) randombox with the success curriculum, goal >= 70 %
# (evaluated on the full randombox range). Both are 16-environment runs, so their peak memory is that of a 16-env
# run. Success = block within 8 mm of the target at the end of the episode, 200 fresh evaluation episodes, judged
# twice: with actions sampled from the policy as trained (success_rate, the goals) and with its mean action
# (success_rate_deterministic). Then the learning curves (PNG) and a table.
#   sweeps/bench_ppo.sh            (STEPS, SEED, PPO (the PPO flags) are environment variables)
# Last line: one JSON object (fixed-block figures at the top, both runs nested), also in runs/bench_ppo/result.json.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
STEPS="${STEPS:-3000000}" SEED="${SEED:-1}"
# PPO settings of the benchmark. The script's defaults are the thesis's (2x512, 10 epochs, lr 1e-4, fixed log-std 0);
# on 2 shared cores those make the update ~8x the cost of the physics, so the benchmark uses 2x256 and 5 epochs,
# lr 3e-4 (still annealed), and a learnable log-std starting at -0.5 (std 0.6: with std 1 the random walk of the
# delta targets keeps breaking the grasp). 16 envs x 64 steps = 1,024 transitions per update, as in the thesis, but
# in 4 minibatches: the same compute per update buys 4x the gradient steps (the thesis's single minibatch gives 5
# steps per 1,024 transitions). Measured on the fixed block (level 0 of a randombox run), seed 2: with 1 minibatch
# the policy settled on a grasp that pushes the block 34 mm sideways (out of reach: the palm cannot move sideways)
# and never succeeded in 3 M steps; with 4 it succeeded in 40 % of the episodes at 160 k steps (seed 1: 69 % at
# 190 k steps, where 1 minibatch had 0 % at 500 k).
PPO="${PPO:---hidden 256 --update-epochs 5 --learning-rate 3e-4 --learn-logstd --init-logstd -0.5 --num-minibatches 4}"
OBS=joint+control+box+force
python ppo_eyesight.py --controller delta --obs $OBS --seed "$SEED" --total-timesteps "$STEPS" $PPO \
  --eval-episodes 200 --run-name "bench_ppo/fixed__$SEED" --exp-name bench_fixed | tail -n 1
python ppo_eyesight.py --controller delta --obs $OBS+randombox --curriculum success --seed "$SEED" \
  --total-timesteps "$STEPS" $PPO --eval-episodes 200 --run-name "bench_ppo/randombox_success__$SEED" \
  --exp-name bench_randombox_success | tail -n 1
python sweeps/plot_thesis.py runs/bench_ppo --tags charts/success_rate charts/mean_reward curriculum/level \
  >/dev/null
SEED="$SEED" python - <<'PY'
import json, os, pathlib

seed = os.environ["SEED"]
root = pathlib.Path("runs/bench_ppo")
runs = {name: json.loads((root / f"{name}__{seed}" / "result.json").read_text())
        for name in ("fixed", "randombox_success")}
f = runs["fixed"]
r = runs["randombox_success"]
out = dict(success_rate=f["success_rate"], success_rate_deterministic=f["success_rate_deterministic"],
           mean_return=f["mean_return"], sps=f["sps"], env_steps=f["env_steps"], wall_s=f["wall_s"],
           peak_rss_mb=f["peak_rss_mb"],
           goals=dict(fixed_ge_0_9=f["success_rate"] >= 0.9, randombox_success_ge_0_7=r["success_rate"] >= 0.7,
                      fixed_ge_0_9_deterministic=f["success_rate_deterministic"] >= 0.9,
                      randombox_success_ge_0_7_deterministic=r["success_rate_deterministic"] >= 0.7),
           runs=runs, curves=sorted(str(p) for p in root.glob("curves_*.png")))
(root / "result.json").write_text(json.dumps(out, indent=1, sort_keys=True))
print(json.dumps(out, sort_keys=True))
PY
