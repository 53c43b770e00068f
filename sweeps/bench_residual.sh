#!/usr/bin/env bash
# Benchmark of stage 3 (residual_train.py, issue 5) on the two real clips with an object (60-frame windows), in
# MuJoCo and PyBullet: open-loop replay metrics of transfer.pt's controls before / after stage 3, world-model error
# on held-out 10-frame transitions (analytic quasi simulator vs + residual, and the seed's Fig. 7 shares), stage-3
# wall-clock and CPU time (the steadier figure on a shared machine) and their split; plus, side by side in one
# process, replay-buffer collection on 1 vs 2 threads and a world-model training window (forward + backward)
# with fps vs knn region sampling.
#
# One job = one clip x simulator -> runs/${PREFIX}__CLIP__SIM/ (residual.pt, result.json, fig7_residual_share.png).
#   bash sweeps/bench_residual.sh              every job in turn, then the table
#   bash sweeps/bench_residual.sh ids          job ids (GNU parallel: ... ids | parallel -j1 bash $0 job {})
#   bash sweeps/bench_residual.sh job K        one job;   SLURM_ARRAY_TASK_ID=K bash sweeps/bench_residual.sh
#   bash sweeps/bench_residual.sh aggregate    table -> runs/${PREFIX}_residual.{md,json}
#   bash sweeps/bench_residual.sh threads      collection speed-up, 1 vs 2 threads
#   bash sweeps/bench_residual.sh regions      one world-model training window, fps vs knn region sampling
# Env: HAND (default shadow), PREFIX (default bres), TRANSFER_PREFIX (default bench: reuses
#      runs/${TRANSFER_PREFIX}__CLIP__HAND/transfer.pt when it exists, else runs quasisim_transfer.py),
#      EXTRA (extra residual_train.py flags, e.g. "--lr 3e-3").
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PREFIX="${PREFIX:-bres}"
HAND="${HAND:-shadow}"
TRANSFER_PREFIX="${TRANSFER_PREFIX:-bench}"
DATA=../shared/data
CLIPS=("dexmv_mustard|$DATA/dexmv_relocate_mustard|50:110" "taco_017|$DATA/taco/20231104_017.pkl|20:80")
SIMS=(mujoco pybullet)
JOBS=()
for clip in "${CLIPS[@]}"; do for sim in "${SIMS[@]}"; do JOBS+=("$clip|$sim"); done; done

job() {
  IFS='|' read -r name spec frames sim <<<"${JOBS[$1]}"
  local tr="runs/${TRANSFER_PREFIX}__${name}__${HAND}"
  [[ -f "$tr/transfer.pt" ]] ||
    python quasisim_transfer.py --demo "$spec" --frames "$frames" --hand "$HAND" --run-name "${tr#runs/}"
  # shellcheck disable=SC2086
  python residual_train.py --transfer "$tr/transfer.pt" --sim "$sim" --run-name "${PREFIX}__${name}__${sim}" \
    ${EXTRA:-}
}

threads() {
  python - "$HAND" <<'EOF'
import json, sys, time
import numpy as np
import quasisim_transfer as qt
import residual_train as rt

demo = qt.load_demo("../shared/data/dexmv_relocate_mustard", "50:110")
hand = qt.load_hand(sys.argv[1])
q, _ = qt.retarget(hand, demo.hand_keypoints, iters=50)
sim = rt.build_target_sim(hand, demo, "mujoco", q0=q[0])
ctrls = rt.exploration(qt.hand_ctrl(hand, q), 8, 1.0, rt.ctrl_scale_of(sim.model), np.random.default_rng(0))
wall = {}
for n in (1, 2, 1, 2):  # interleaved: the machine is shared
    t = time.perf_counter()
    out = rt.collect(sim, ctrls, threads=n)
    wall.setdefault(n, []).append(time.perf_counter() - t)
best = {n: min(v) for n, v in wall.items()}
frames = ctrls.shape[0] * ctrls.shape[1]
print(json.dumps({"collect_frames": frames, "wall_s_1thread": best[1], "wall_s_2threads": best[2],
                  "speedup_2_vs_1": best[1] / best[2], "frames_per_s_2threads": frames / best[2]}))
EOF
}

regions() {
  local tr="runs/${TRANSFER_PREFIX}__taco_017__${HAND}"
  [[ -f "$tr/transfer.pt" ]] ||
    python quasisim_transfer.py --demo "$DATA/taco/20231104_017.pkl" --frames 20:80 --hand "$HAND" \
      --run-name "${tr#runs/}"
  python - "$tr/transfer.pt" <<'EOF'
import json, sys, time
from dataclasses import asdict, replace
import numpy as np
import torch
import quasisim_transfer as qt
import residual_train as rt

torch.set_num_threads(1)
base = rt.Args(transfer=sys.argv[1])
tr = rt.load_transfer(base.transfer)
demo = rt.demo_of(tr, base.transfer)
hand = qt.load_hand(tr["hand"], **(tr.get("hand_params") or {}))
sim = rt.build_target_sim(hand, demo, "mujoco", q0=np.asarray(tr["robot_qpos"][0]),
                          **rt.scene_physics(tr, asdict(base)))
ctrls = rt.exploration(np.asarray(tr["ctrl"], np.float64), 6, base.explore_std, rt.ctrl_scale_of(sim.model),
                       np.random.default_rng(0))
states = rt.collect(sim, ctrls, 1)
windows = [(i, t0) for i in range(len(states)) for t0 in (0, 20, 40)]
stages = {}
for method in ("fps", "knn"):
    torch.manual_seed(0)
    stages[method] = rt.build_stage3(tr, hand, demo, sim, replace(base, residual=replace(base.residual,
                                                                                          sampling=method)))
wall = {}
for method in ("fps", "knn", "fps", "knn"):  # interleaved: the machine is shared
    t = time.perf_counter()
    for i, t0 in windows:
        rt.window_loss(stages[method], states[i], t0, base.window, base.reset_every).backward()
    wall.setdefault(method, []).append((time.perf_counter() - t) / len(windows))
best = {m: min(v) for m, v in wall.items()}
print(json.dumps({"windows": len(windows), "window_frames": base.window, "step_s_fps": best["fps"],
                  "step_s_knn": best["knn"], "speedup_knn_vs_fps": best["fps"] / best["knn"]}))
EOF
}

aggregate() {
  python - "$PREFIX" <<'EOF'
import glob, json, os, sys

prefix = sys.argv[1]
rows = []
for path in sorted(glob.glob(f"runs/{prefix}__*/result.json")):
    r = json.load(open(path))
    _, clip, sim = os.path.basename(os.path.dirname(path)).split("__")
    wm, b, t = r["world_model"], r["before"], r["timing"]
    rows.append(dict(clip=clip, sim=sim, rot_before=b["rot_err_deg"], rot_after=r["rot_err_deg"],
                     trans_before=b["trans_err_cm"], trans_after=r["trans_err_cm"], mpjpe_before=b["mpjpe_mm"],
                     mpjpe_after=r["mpjpe_mm"], cd_before=b["cd_mm"], cd_after=r["cd_mm"],
                     wm_trans_analytic=wm["trans_analytic_cm"], wm_trans_residual=wm["trans_residual_cm"],
                     wm_rot_analytic=wm["rot_analytic_deg"], wm_rot_residual=wm["rot_residual_deg"],
                     wm_trans_cut=wm["trans_error_cut"], wm_rot_cut=wm["rot_error_cut"],
                     share_rot=wm["share_rot"], share_trans=wm["share_trans"], stage3_s=t["stage3_s"],
                     collect_s=t["collect_s"], fit_residual_s=t["fit_residual_s"], fit_control_s=t["fit_control_s"],
                     optimise_controls_s=t["optimise_controls_s"], stage3_vs_3min=t["stage3_s"] / 180.0,
                     stage3_cpu_s=t.get("stage3_cpu_s", float("nan")),
                     stage3_cpu_vs_3min=t.get("stage3_cpu_s", float("nan")) / 180.0))
cols = list(rows[0]) if rows else []
md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
md += ["| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r.values()) + " |" for r in rows]
open(f"runs/{prefix}_residual.md", "w").write("\n".join(md) + "\n")
out = {"rows": rows}
json.dump(out, open(f"runs/{prefix}_residual.json", "w"), indent=1)
print("\n".join(md))
print(json.dumps(out))
EOF
}

case "${1:-all}" in
  ids) seq 0 $((${#JOBS[@]} - 1)) ;;
  job) job "$2" ;;
  aggregate) aggregate ;;
  threads) threads ;;
  regions) regions ;;
  all)
    if [[ -n "${SLURM_ARRAY_TASK_ID:-}" ]]; then job "$SLURM_ARRAY_TASK_ID"; exit; fi
    for k in $(seq 0 $((${#JOBS[@]} - 1))); do job "$k"; done
    threads
    regions
    aggregate ;;
  *) echo "usage: $0 [all|ids|job K|aggregate|threads|regions]" >&2; exit 2 ;;
esac
