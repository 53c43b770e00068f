#!/usr/bin/env bash
# Speed of the quasi-physical simulator (issue 4). Prints ratios measured side by side in one process (the machine
# is shared: absolute times move with its load, which is printed too).
#  1. forward + backward of one 60-frame rollout, 1,000 Shadow surface points, the stiffest curriculum row, one
#     thread: the default (contact culling) vs. every point simulated, and vs. the simulator of commit $REF, loaded
#     from git (default 7f405b6: the same maths in interpreted numpy, before numba; e50c42c: the torch-autograd one
#     before issue 4; REF= skips it); FK of the hand included; profile to stderr.
#  2. (FULL=1) stages 1-2 of a 60-frame clip on 2 threads, the default Args: wall-clock from the run's JSON.
# Usage: sweeps/bench_quasisim.sh            FULL=1 sweeps/bench_quasisim.sh            REF= sweeps/bench_quasisim.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO=${DEMO:-../shared/data/dexmv_relocate_mustard}
FRAMES=${FRAMES:-50:110}
REF=${REF-7f405b6}
mkdir -p runs/bench_quasisim
if [[ -n "$REF" ]]; then git show "$REF:quasisim_transfer.py" > runs/bench_quasisim/quasisim_ref.py; fi
python - "$DEMO" "$FRAMES" "$REF" <<'PY' | tee runs/bench_quasisim/rollout.json
import importlib.util, json, os, statistics, sys, time
import torch
import quasisim_transfer as qt

torch.set_num_threads(1)
demo = qt.load_demo(sys.argv[1], sys.argv[2])
hand = qt.load_hand("shadow")
q, _ = qt.retarget(hand, demo.hand_keypoints, fps=demo.fps)
body, local = qt.sample_surface_points(hand, 1000)
fk = qt.TorchFK(hand)
prob_args = qt.Args(demo=sys.argv[1], frames=sys.argv[2])
prob = qt.TransferProblem(prob_args, demo)
row = prob.rows[-1]
qt_ = torch.as_tensor(q, dtype=torch.float64).requires_grad_(True)
sims = {True: prob.sim, False: prob.sim}
if sys.argv[3]:  # the reference simulator: the same scene built by that commit's module
    spec = importlib.util.spec_from_file_location("quasisim_ref", "runs/bench_quasisim/quasisim_ref.py")
    ref = sys.modules["quasisim_ref"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    sims["ref"] = ref.TransferProblem(ref.Args(demo=sys.argv[1], frames=sys.argv[2]), demo).sim


def once(kind):
    t = time.perf_counter()
    pts = qt.point_trajectory(fk, body, local, qt_)
    out = sims[kind].rollout(pts, row, prob.ref_pos[0], prob.ref_quat[0], prob.vel0, prob.angvel0, cull=kind is not False)
    qt.object_loss(out["pos"], out["quat"], prob.ref_pos, prob.ref_quat).backward()
    return time.perf_counter() - t, out.get("points_simulated", 1000 + len(prob.sim.object_points))


res = {}
for _ in range(5):  # interleaved: the same load for each
    for kind in sims:
        dt, n = once(kind)
        res.setdefault(kind, []).append(dt)
        res[f"n{kind}"] = n
x = torch.zeros(3)
t = time.perf_counter()
for _ in range(10000):
    x = x + 1
op_us = (time.perf_counter() - t) / 10000 * 1e6
from torch.profiler import profile
with profile() as prof:
    once(True)
print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15), file=sys.stderr)
med = {k: statistics.median(res[k][1:]) for k in sims}
extra = dict(ref=sys.argv[3], ref_ms=round(med["ref"] * 1e3, 1), speedup_vs_ref=round(med["ref"] / med[True], 2)) \
    if "ref" in med else {}
print(json.dumps(dict(rollout_fwd_bwd_ms=round(med[True] * 1e3, 1), rollout_all_points_ms=round(med[False] * 1e3, 1),
                      speedup=round(med[False] / med[True], 2), **extra, points_simulated=res["nTrue"],
                      hand_points=1000, frames=demo.num_frames, substeps=prob.sim.substeps, row=row,
                      tiny_op_us=round(op_us, 2), load_avg=os.getloadavg()[0])))
PY
if [[ "${FULL:-0}" == "1" ]]; then
  OMP_NUM_THREADS=2 python quasisim_transfer.py --demo "$DEMO" --frames "$FRAMES" --hand shadow \
    --run-name bench_quasisim/stages --no-resume --no-video | tail -1 > runs/bench_quasisim/stages.json
  python -c "import json; d=json.load(open('runs/bench_quasisim/stages.json')); \
print(json.dumps(dict(stages_wall_s=round(d['wall_s'], 1), **json.load(open('runs/bench_quasisim/rollout.json')))))"
fi
