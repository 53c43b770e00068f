#!/usr/bin/env bash
# Hands on the real recordings (issue 3's must-show): human-hand IK on each clip (keypoint error after fitting,
# mean / p95 / max in mm, frames per second of the fit) and retargeting the MediaPipe clip to shadow and eyesight
# (fingertip error, joint-limit and coupling-tendon violations counted by MuJoCo, jerk of the robot's fingertips
# beside the human's). Also times the IK with one torch thread (what it uses) against torch's default, side by
# side, as a ratio. One JSON line last, also in runs/bench_hands/bench_hands.json.
#   bash sweeps/bench_hands.sh
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/bench_hands
python - <<'EOF'
import json
import time

import torch

import quasisim_transfer as qt

T0 = time.perf_counter()
DATA = "../shared/data"
clips = {"dexmv_relocate_mustard": f"{DATA}/dexmv_relocate_mustard",
         "taco_20231104_017": f"{DATA}/taco/20231104_017.pkl",
         "mediapipe_human_joint_right": f"{DATA}/mediapipe_hand/human_joint_right.pkl"}
out = {"fit": {}, "retarget_mediapipe": {}}
for name, path in clips.items():
    demo = qt.load_demo(path)
    hand, q, info = qt.fit_human_hand(demo.hand_keypoints)
    keep = ("keypoint_err_mean_mm", "keypoint_err_p95_mm", "keypoint_err_max_mm", "frames_per_s", "frames",
            "mirrored_frames_fraction", "joint_limit_violations")
    out["fit"][name] = {k: round(info[k], 3) for k in keep}
    out["fit"][name]["bones_mm"] = [round(b * 1000, 1) for b in hand.params["bones"]]
    print(name, json.dumps(out["fit"][name]), flush=True)
demo = qt.load_demo(clips["mediapipe_human_joint_right"])
for name in ("shadow", "eyesight"):
    q, info = qt.retarget(qt.load_hand(name), demo.hand_keypoints, fps=demo.fps)
    keep = ("fingertip_err_mean_mm", "fingertip_err_max_mm", "fingertip_err_per_tip_mm", "wrist_err_mean_mm",
            "joint_limit_violations", "tendon_limit_violations", "jerk_tip_m_s3", "jerk_human_tip_m_s3",
            "jerk_joint_rad_s3", "frames_per_s")
    out["retarget_mediapipe"][name] = {k: info[k] if isinstance(info[k], list) else round(info[k], 3) for k in keep}
    print(name, json.dumps(out["retarget_mediapipe"][name]), flush=True)

# the IK with one torch thread (IK_TORCH_THREADS) vs torch's default, alternated so both see the same load
hand = qt.load_hand("shadow")
kp = demo.hand_keypoints[:300]
default = torch.get_num_threads()
walls = {1: [], default: []}
for _ in range(2):
    for n in walls:
        qt.IK_TORCH_THREADS = n
        t0 = time.perf_counter()
        qt.retarget(hand, kp)
        walls[n].append(time.perf_counter() - t0)
qt.IK_TORCH_THREADS = 1
out["ik_threads"] = {"default_threads": default, "wall_s_1_thread": round(min(walls[1]), 3),
                     "wall_s_default": round(min(walls[default]), 3),
                     "ratio_default_over_1": round(min(walls[default]) / min(walls[1]), 2)}
out["wall_s"] = round(time.perf_counter() - T0, 1)
line = json.dumps(out)
open("runs/bench_hands/bench_hands.json", "w").write(line + "\n")
print(line)
EOF
