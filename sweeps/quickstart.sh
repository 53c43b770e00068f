#!/usr/bin/env bash
# The whole transfer pipeline on the built-in default demo (synthetic:lift:box, Shadow hand, MuJoCo), ending with
# the video and the metrics (README's main command; issue 6 budget: <= 10 min on 2 CPU cores):
#   stage 1-2  quasisim_transfer.py  -> runs/quickstart/transfer.pt
#   stage 3    residual_train.py     -> runs/quickstart_residual/residual.pt
#   stage 5    mpc_track.py          -> runs/quickstart_mpc/result/{video.mp4,errors.png,metrics.json,rollout.npz,...}
# Env: RUN (run-name prefix, default quickstart), DEMO, FRAMES (START:END of DEMO), HAND, SIM, PLANNER override the
# defaults; a person's clip: DEMO=../shared/data/dexmv_relocate_mustard FRAMES=50:110 RUN=dexmv bash sweeps/quickstart.sh
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
RUN="${RUN:-quickstart}"
DEMO="${DEMO:-synthetic:lift:box}"
HAND="${HAND:-shadow}"
SIM="${SIM:-mujoco}"
PLANNER="${PLANNER:-sampling}"
FRAMES_ARG=()
if [[ -n "${FRAMES:-}" ]]; then FRAMES_ARG=(--frames "$FRAMES"); fi
start=$(date +%s.%N)
python quasisim_transfer.py --demo "$DEMO" "${FRAMES_ARG[@]}" --hand "$HAND" --run-name "$RUN"
python residual_train.py --transfer "runs/$RUN/transfer.pt" --sim "$SIM" --run-name "${RUN}_residual"
python mpc_track.py --transfer "runs/$RUN/transfer.pt" --residual "runs/${RUN}_residual/residual.pt" --sim "$SIM" \
  --planner "$PLANNER" --run-name "${RUN}_mpc"
python mpc_track.py --check-replay "runs/${RUN}_mpc/result" >/dev/null
end=$(date +%s.%N)
python - "$RUN" "$start" "$end" <<'PY'
import json, sys
run, start, end = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
with open(f"runs/{run}_mpc/mpc_track.json") as f:
    out = json.loads(f.read().splitlines()[-1])
out["pipeline_wall_s"] = end - start
out["video"] = f"runs/{run}_mpc/result/video.mp4"
print(f"video: {out['video']}  errors over time: runs/{run}_mpc/result/errors.png", file=sys.stderr)
line = json.dumps(out)
with open(f"runs/{run}_mpc/quickstart.json", "w") as f:
    f.write(line + "\n")
print(line)
PY
