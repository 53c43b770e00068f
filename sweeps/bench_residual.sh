#!/usr/bin/env bash
# Benchmark of stage 3 (residual_train.py, issue 5) on the two real clips with an object (60-frame windows), in
# MuJoCo and PyBullet: open-loop replay metrics of transfer.pt's controls before / after stage 3, world-model error
# on held-out 10-frame transitions (analytic quasi simulator vs + residual, and the seed's Fig. 7 shares), stage-3
# wall-clock and CPU time (the steadier figure on a shared machine) and their split; plus, side by side in one
# process, replay-buffer collection on 1 vs 2 threads, a world-model training window (forward + backward) with fps
# vs knn region sampling and at three network sizes, and 50 fit steps (2 held-out checks) on 1 vs 2 processes,
# with 1 or 2 windows a step and delayed gradients (--fit-staleness 1).
#
# One job = one clip x simulator -> runs/${PREFIX}__CLIP__SIM/ (residual.pt, result.json, fig7_residual_share.png).
#   bash sweeps/bench_residual.sh              every job in turn, then the table
#   bash sweeps/bench_residual.sh ids          job ids (GNU parallel: ... ids | parallel -j1 bash $0 job {})
#   bash sweeps/bench_residual.sh job K        one job;   SLURM_ARRAY_TASK_ID=K bash sweeps/bench_residual.sh
#   bash sweeps/bench_residual.sh aggregate    table -> runs/${PREFIX}_residual.{md,json}
#   bash sweeps/bench_residual.sh threads      collection speed-up, 1 vs 2 threads
#   bash sweeps/bench_residual.sh regions      one world-model training window: fps vs knn region sampling, CPU
#                                              time at the default, a middle and the seed's network sizes
#                                              (ResidualConfig's notes); 50 fit steps on 1 vs 2 processes
#                                              (WindowGradients): 1 window a step, 2 (--fit-batch 2), 1 with
#                                              --fit-staleness 1
#   bash sweeps/bench_residual.sh batching     a training window (forward + backward) and the held-out check, this
#                                              code (chunks / windows batched) vs commit $REF's (one at a time)
# Env: HAND (default shadow), PREFIX (default bres), TRANSFER_PREFIX (default bench: reuses
#      runs/${TRANSFER_PREFIX}__CLIP__HAND/transfer.pt when it exists, else runs quasisim_transfer.py),
#      EXTRA (extra residual_train.py flags, e.g. "--lr 3e-3"), REF (batching's reference commit, default 40236e8).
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
from types import SimpleNamespace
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
        rt.world_model_loss(stages[method], [(states[i], t0)], base.window,
                            reset_every=base.reset_every)[0].backward()
    wall.setdefault(method, []).append((time.perf_counter() - t) / len(windows))
best = {m: min(v) for m, v in wall.items()}
middle = dict(point_hidden=(64, 128), head_hidden=(128, 64), local_points=16, global_points=64, type_dim=16)
sizes = {}
for name, kw in (("default", {}), ("middle", middle), ("seed", rt.SEED_RESIDUAL)):
    torch.manual_seed(0)
    st = rt.build_stage3(tr, hand, demo, sim, replace(base, residual=replace(base.residual, **kw)))
    timed = windows if name != "seed" else windows[:3]  # ~14 s each
    c = time.process_time()
    for i, t0 in timed:
        rt.world_model_loss(st, [(states[i], t0)], base.window, reset_every=base.reset_every)[0].backward()
    sizes[name] = dict(parameters=sum(p.numel() for p in st.corrected.residual.parameters()),
                       cpu_s_per_window=(time.process_time() - c) / len(timed))
buf = rt.ReplayBuffer(base.buffer_size)
buf.add(states, ctrls)
fits = {"1_window_1_process": (1, 0, 1), "1_window_2_processes": (1, 0, 2), "2_windows_2_processes": (2, 0, 2),
        "1_window_staleness_1_2_processes": (1, 1, 2)}
fit_wall = {}
for name in [*fits, *fits]:  # interleaved: the machine is shared
    batch, staleness, processes = fits[name]
    torch.manual_seed(0)
    st = rt.build_stage3(tr, hand, demo, sim, base)
    opt = torch.optim.RAdam(st.corrected.residual.parameters(), lr=base.lr)
    t = time.perf_counter()
    rt.fit_world_model(st, buf, opt, 50, base.window, np.random.default_rng(0),
                       SimpleNamespace(add_scalar=lambda *a: None), 0, base.eval_length, reset_every=base.reset_every,
                       val_rollouts=base.val_rollouts, batch=batch, staleness=staleness, processes=processes)
    fit_wall.setdefault(name, []).append(time.perf_counter() - t)
fit = {n: min(v) for n, v in fit_wall.items()}
print(json.dumps({"windows": len(windows), "window_frames": base.window, "step_s_fps": best["fps"],
                  "step_s_knn": best["knn"], "speedup_knn_vs_fps": best["fps"] / best["knn"], "sizes": sizes,
                  "fit_50_steps_wall_s": fit,
                  "fit_steps_per_s_vs_1_window_1_process": {n: fit["1_window_1_process"] / v for n, v in fit.items()}}))
EOF
}

batching() {
  local tr="runs/${TRANSFER_PREFIX}__taco_017__${HAND}" ref="${REF:-40236e8}"
  [[ -f "$tr/transfer.pt" ]] ||
    python quasisim_transfer.py --demo "$DATA/taco/20231104_017.pkl" --frames 20:80 --hand "$HAND" \
      --run-name "${tr#runs/}"
  mkdir -p runs/bench_residual
  git show "$ref:quasisim_transfer.py" > runs/bench_residual/quasisim_ref.py
  git show "$ref:residual_train.py" > runs/bench_residual/residual_ref.py
  python - "$tr/transfer.pt" "$ref" <<'EOF'
import importlib.util, json, sys, time
from dataclasses import asdict
import numpy as np
import torch
import residual_train as rt

torch.set_num_threads(1)


def load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


# the reference stage 3 on the reference simulator: its `import quasisim_transfer` gets that one while it loads
ours_qt = sys.modules["quasisim_transfer"]
sys.modules["quasisim_transfer"] = load("quasisim_ref", "runs/bench_residual/quasisim_ref.py")
rt_ref = load("residual_ref", "runs/bench_residual/residual_ref.py")
sys.modules["quasisim_transfer"] = ours_qt
stages = {}
for name, mod in (("ours", rt), ("ref", rt_ref)):
    args = mod.Args(transfer=sys.argv[1])
    tr = mod.load_transfer(args.transfer)
    demo = mod.demo_of(tr, args.transfer)
    hand = mod.qt.load_hand(tr["hand"], **(tr.get("hand_params") or {}))
    sim = mod.build_target_sim(hand, demo, "mujoco", q0=np.asarray(tr["robot_qpos"][0]),
                               **mod.scene_physics(tr, asdict(args)))
    torch.manual_seed(0)
    stages[name] = mod.build_stage3(tr, hand, demo, sim, args)
    if name == "ours":  # one buffer for both
        ctrls = mod.exploration(np.asarray(tr["ctrl"], np.float64), 6, args.explore_std,
                                mod.ctrl_scale_of(sim.model), np.random.default_rng(0))
        states = mod.collect(sim, ctrls, 1)
train = [(i, t0) for i in range(3) for t0 in (0, 20, 40)]
L = args.eval_length
val = [(states[i], t) for i in range(3, 6) for t in range(0, len(states[i]) - L, L // 2)]


def ours():
    st, t = stages["ours"], time.perf_counter()
    for i, t0 in train:
        rt.world_model_loss(st, [(states[i], t0)], args.window, reset_every=args.reset_every)[0].backward()
    step = (time.perf_counter() - t) / len(train)
    t = time.perf_counter()
    with torch.no_grad():
        loss = rt.world_model_loss(st, val, L)[0].item()
    return step, time.perf_counter() - t, loss


def ref():
    st, t = stages["ref"], time.perf_counter()
    for i, t0 in train:
        rt_ref.window_loss(st, states[i], t0, args.window, args.reset_every).backward()
    step = (time.perf_counter() - t) / len(train)
    t = time.perf_counter()
    with torch.no_grad():
        loss = float(np.mean([rt_ref.world_model_loss(st, s, t0, L)[0].item() for s, t0 in val]))
    return step, time.perf_counter() - t, loss


wall = {}
for name in ("ours", "ref", "ours", "ref"):  # interleaved: the machine is shared
    wall.setdefault(name, []).append((ours if name == "ours" else ref)())
best = {n: (min(r[0] for r in v), min(r[1] for r in v), v[-1][2]) for n, v in wall.items()}
print(json.dumps({"ref": sys.argv[2], "train_window_s": best["ours"][0], "train_window_s_ref": best["ref"][0],
                  "speedup_train": best["ref"][0] / best["ours"][0], "val_windows": len(val),
                  "val_s": best["ours"][1], "val_s_ref": best["ref"][1],
                  "speedup_val": best["ref"][1] / best["ours"][1],
                  "val_loss": best["ours"][2], "val_loss_ref": best["ref"][2]}))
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
                     **{f"wm_{part}_{k}": wm.get(part, {}).get(f"{k}_error_cut", float("nan"))
                        for part in ("touching", "free") for k in ("rot", "trans")},
                     free_windows=wm.get("free", {}).get("windows", float("nan")),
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
  batching) batching ;;
  all)
    if [[ -n "${SLURM_ARRAY_TASK_ID:-}" ]]; then job "$SLURM_ARRAY_TASK_ID"; exit; fi
    for k in $(seq 0 $((${#JOBS[@]} - 1))); do job "$k"; done
    threads
    regions
    batching
    aggregate ;;
  *) echo "usage: $0 [all|ids|job K|aggregate|threads|regions|batching]" >&2; exit 2 ;;
esac
