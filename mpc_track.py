"""Stage 5: track the transferred manipulation in the target simulator (MuJoCo or PyBullet) with open-loop replay or
closed-loop model-predictive control, measure it against the human demonstration, and export a replayable result
(QuasiSim seed A.3 "tracking via closed-loop MPC", B.2, C.2 baselines; DESIGN.md §6-§7).

    python mpc_track.py --transfer runs/lift_box/transfer.pt --planner sampling --run-name lift_box_mpc
    python mpc_track.py --transfer runs/lift_box/transfer.pt --residual runs/lift_box_res/residual.pt \
        --planner gradient --run-name lift_box_grad
    python mpc_track.py --check-replay runs/lift_box_mpc/result

Writes runs/<run>/result/: scene.xml (+ meshes), rollout.npz (ctrl per physics step; replays with plain mj_step),
demo.npz (the tracked window), metrics.json, errors.png, video.mp4; and runs/<run>/mpc_track.json (= the last line).
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from typing import Literal

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering of video.mp4; before mujoco loads

import mujoco  # noqa: E402
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402
import scipy.ndimage  # noqa: E402
import torch  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402
from tqdm import tqdm  # noqa: E402

import quasisim_transfer as qt  # noqa: E402
import residual_train as rt  # noqa: E402
from quasisim_transfer import Demo, InputError, compute_metrics, load_hand, save_demo  # noqa: E402
from residual_train import SimDiverged, build_target_sim  # noqa: E402


@dataclass
class Args:
    transfer: str = ""
    """runs/<run>/transfer.pt written by quasisim_transfer.py (required unless --check-replay)"""
    residual: str | None = None
    """residual.pt written by residual_train.py: its refined controls are replayed / are the MPC's nominal plan"""
    sim: Literal["mujoco", "pybullet"] = "mujoco"
    """target simulator the manipulation is evaluated in"""
    planner: Literal["open-loop", "gradient", "sampling"] = "sampling"
    """open-loop: replay the controls; gradient: the seed's MPC, gradient steps through the corrected quasi simulator
    from the target's actual state; sampling: predictive sampling (MPPI) over look-ahead copies of the target MuJoCo,
    rolled out with mujoco.rollout across cores"""
    model: Literal["residual", "base", "base-soften"] = "residual"
    """quasi simulator of --planner gradient: residual (corrected: residual physics + control transformation, needs
    --residual), base (the stiffest analytical quasi simulator, no residual), base-soften (base with contact
    stiffness, damping and friction sampled in +-soften, randomized smoothing; seed C.2)"""
    run_name: str | None = None
    """output folder under runs/ (default: CleanRL-style mpc_track__<planner>__<seed>__<unix time>)"""
    seed: int = 0
    """random seed (numpy and torch)"""
    compare_open_loop: bool = True
    """also replay the controls open-loop in a fresh copy of the target simulator, for errors.png and the
    MPC-vs-open-loop figures in the JSON"""
    check_replay: str | None = None
    """only check a result folder: replay its rollout.npz in plain MuJoCo from its scene.xml and print the error"""
    replay_tol: float = 1e-6
    """largest allowed |qpos| difference of the replay check"""

    # ---- MPC cost (errors are divided by the success-level-1 sizes, so the terms are dimensionless) ----
    horizon: int = 4
    """look-ahead q of the sampling planner, in frames (see iterations for how it was chosen)"""
    w_object: float = 1.0
    """weight of the object pose error ((trans / 2 cm)^2 + (rot / 10 deg)^2) per look-ahead frame"""
    # Measured (sampling, b16's transfers, rot deg / trans cm / MPJPE mm), 0.02 -> 0.3: TACO Shadow seeds 0-2 mean 4.17
    # / 1.18 / 33.8 -> 4.22 / 1.21 / 29.6; DexMV Shadow seed 0 12.9 / 19.5 / 29.4 -> 8.35 / 19.6 / 22.4; TACO EyeSight
    # 5.13 / 1.23 / 31.9 -> 6.09 / 1.49 / 29.9 (seed 0 loses S3 there); TACO Shadow seed 0 at 0.1: 4.56 / 1.30 / 32.7,
    # at 1.0: 4.35 / 1.30 / 26.2 (loses S2).
    w_keypoint: float = 0.3
    """weight of the hand keypoint error ((mean keypoint distance / 3 cm)^2) per look-ahead frame: keeps the hand nearer
    the person's without costing the object"""
    w_smooth: float = 0.01
    """weight of control smoothness (squared change between frames, in units of the sampling noise)"""
    w_nominal: float = 0.001
    """weight of the deviation from the nominal controls (in units of the sampling noise), keeps MPC near the plan"""
    # Measured (sampling, Shadow), rot deg / trans cm / MPJPE mm at 0 -> 1: TACO 20:80 33.1 / 12.1 / 22 -> 25.8 / 9.5 /
    # 47; DexMV 50:110 11.4 / 19.6 / 20 -> 18.1 / 19.1 / 67 (w_keypoint 0.1); synthetic lift box 5.4 / 0.85 / 16 -> 5.0
    # / 0.69 / 14.
    w_contact: float = 0.0
    """weight of the contact term: in frames where a human fingertip touches the object (within contact_dist of its
    surface in the demo), the matching robot fingertip's distance to the object surface ((distance / 1 cm)^2) in the
    look-ahead, to close a grasp before the object has to move; 0 = off (the default: on the real clips it pulls the
    hand off the person's pose without lifting their objects)"""
    # Measured on b22's DexMV transfers (seed 0), rot deg / trans cm, 0 -> 1: Shadow tseed 0 4.70 / 0.79 (S2 S3) -> 4.86
    # / 0.51 (S1 S2 S3); EyeSight tseeds 1 / 2 12.1 / 18.7, 10.8 / 18.5 -> 14.7 / 7.11, 10.9 / 9.74 (the bottle carried
    # 40-50 frames instead of 6-10, then dropped).
    w_hold: float = 1.0
    """weight of the hold term (sampling planner) of a synthesized grasp whose open-loop replay carried the object: from
    the grasp frame on, the hand keypoints' mean distance, in the object's frame, from where they held it in the replay
    ((distance / 1 cm)^2)"""
    hold_lost_cm: float = 5.0
    """the hold term is dropped for the rest of the run once the object is this far (cm) from the demo's: the grip
    is lost, and the hand should not chase a dropped object"""
    contact_dist: float = 0.015
    """human fingertip-to-surface distance (m) below which the demo counts the fingertip as touching"""

    # ---- the grasp the plan starts from ----
    # Every b22 DexMV transfer raised the bottle 0-2.5 cm of the demo's 33; TACO 20:80 4.4-11.5 of 17.7 cm. Measured on
    # b22's DexMV transfers (sampling, seed 0), rot deg / trans cm / MPJPE mm, auto vs demo: Shadow tseeds 0 / 1 / 2
    # 4.86 / 0.51 / 54 (S1 S2 S3), 6.09 / 1.19 / 56 (S3), 8.64 / 1.11 / 59 (S3) vs 15.0 / 18.1 / 28, 10.5 / 19.5 / 18,
    # 9.53 / 19.5 / 19; EyeSight tseeds 0 / 1 / 2 21.8 / 13.4 / 62, 14.7 / 7.11 / 59, 10.9 / 9.74 / 60 vs 9.2 / 16.0 /
    # 24, 5.5 / 3.31 / 26, 19.7 / 19.2 / 23. Fragile: over MPC seeds 0 1 2 those Shadow transfers reach S3 in 6 of 9
    # runs, with residual.pt v3's refined plans (stage 3 on the stiff table) in 3 of 9, and 6 of 9 again with the grasp
    # aimed at the object's resting pose and carried along its smoothed motion (--grasp-carry-sigma; session 16 note),
    # and 9 of 9 once the scene's friction is stiff (residual_train --impratio 10: the bottle no longer tilts out of the
    # grip).
    grasp: Literal["auto", "demo", "synthesize"] = "auto"
    """demo: track the transferred plan's grasp; synthesize: replace it with one planned in the target scene
    (residual_train.synthesize_grasp: fingertips on the object's sides where they clear the table, the thumb opposing,
    closed before the demo's lift, then carried along the demo's object motion); auto: where the demo lifts its object
    but the transferred plan, replayed open-loop in a copy of the target MuJoCo, raises it by less than --grasp-lifted
    of the demo's rise, synthesize, and track the synthesized grasp if one of the candidates lifts it by that much in
    its own replay. The object then follows the demo, at the price of MPJPE against a person's hand the scene does not
    allow (DexMV 50:110's fingers are under the lying bottle, inside the table)"""
    grasp_lifted: float = 0.15
    """auto: the share of the demo object's rise below which the transferred plan counts as not lifting it"""
    grasp_press: tuple[float, ...] = (0.005, 0.01, 0.02, 0.04)
    """synthesized grasp candidates: their fingertip targets lie this far (m) inside the object's surface, so the PD
    servos squeeze it. The hand follows its plan only to 1.5-4 cm at the fingertips; b22's DexMV transfers,
    open-loop, adding 0.02 and 0.04: EyeSight tseed 1 / 2 carry the bottle (rise 26 / 22 cm, before 0-2), Shadow
    tseed 0 3.7 cm from it (before 3.3), the others still not lifted"""
    grasp_opposition: tuple[float, ...] = (0.1, 0.3)
    """synthesized grasp candidates: how far (m) the thumb's contact may move from the recorded thumb per unit of
    opposition gained (1 + n_thumb . n_fingers, 0 when the thumb pushes straight against the fingers)"""
    # DexMV Shadow tseed 1 lifts the bottle only with the fingers-alone closing. On DexMV Shadow (b23's transfer) the 9
    # of 64 candidates that lift the bottle replay at 45-49 mm MPJPE (the chosen one 48): which of them is taken cannot
    # bring the grasp near the person's.
    grasp_start_raise: tuple[float, ...] = (0.03, 0.06)
    """synthesized grasp candidates: the grasp pose is searched from the planned one raised this much (m), once directly
    and once reached through the object first and then out of it, and each closed once from an open pose it is reached
    from and once by the fingers alone (the open pose is the grasp with its fingers opened). Every combination is
    planned and replayed open-loop in a copy of the target MuJoCo; the one whose object follows the demo best (the MPC's
    tracking cost) is tracked"""
    grasp_carry_sigma: float = 2.0
    """a synthesized grasp carries the object along the demo's motion low-passed with a Gaussian of this many frames
    (0 = as recorded): DexMV's video-estimated bottle jitters 5-10 mm and up to 8 deg per frame, and a hand that
    follows that rigidly shakes its grasp loose. DexMV Shadow, 3 transfer x 3 MPC seeds, sampling, at impratio 1:
    S3 in 4 of 9 runs with 0, 6 of 9 with 2"""

    # ---- gradient planner ----
    grad_horizon: int = 3
    """look-ahead q of the gradient planner, in frames (each frame is differentiated through, so it costs more)"""
    grad_steps: int = 10
    """gradient steps per frame (seed: 10)"""
    grad_lr: float = 1e-4
    """Adam learning rate on the joint-space plan offsets (seed: 1e-4)"""
    soften: float = 0.1
    """base-soften: relative range of the sampled contact coefficients (seed: +-10 %)"""
    soften_samples: int = 4
    """base-soften: contact-coefficient samples averaged per gradient step"""
    mpc_points: int = 256
    """hand points (a fixed random subset of transfer.pt's point set) the gradient planner simulates"""

    # ---- sampling planner ----
    samples: int = 64
    """control sequences sampled per MPPI iteration (the current plan is always one of them)"""
    # Measured, TACO 20:80 Shadow (one transfer.pt + residual.pt), rot deg / trans cm, seeds 0 / 1 / 2, at horizon 8: 32
    # samples x 2 iterations 21.4 / 9.5, 23.3 / 9.9, 14.8 / 2.5 (no S level); 64 x 2: 12.5 / 1.59 (seed 0, S3); 32 x 4:
    # 8.5 / 1.75 (S3); 64 x 4: 7.7 / 2.14, 5.7 / 1.29 (S3 both). At the same cost, horizon 4 x 8 iterations against 8 x
    # 4 (b15's transfers, 64 samples): TACO Shadow 3.82 / 0.98, 4.65 / 1.67, 4.04 / 0.90 vs 7.11 / 2.00, 7.15 / 2.01,
    # 6.27 / 1.94 (S3 all, S2 2 of 3 both); TACO EyeSight seeds 0 / 1 5.14 / 1.32, 4.20 / 0.92 vs 5.65 / 1.11, 6.25 /
    # 1.10; DexMV (not lifted either way) Shadow 12.9 vs 11.6 deg, EyeSight 5.9 vs 9.9 deg. Horizon 4 x 4 iterations:
    # TACO Shadow 7.04 / 1.41, 11.03 / 2.36, 6.20 / 1.78; 4 x 12: 4.16 / 1.15, 2.96 / 0.95 (seeds 0, 2) at 1.7x the
    # time.
    iterations: int = 8
    """MPPI iterations per frame. A frame costs samples x horizon x iterations look-ahead frames; at the same cost a
    short horizon with more iterations tracked better (4 x 8 against 8 x 4)"""
    temperature: float = 0.1
    """MPPI temperature as a fraction of the spread of the samples' costs (0 = keep the best sample)"""
    noise_root_pos: float = 0.01
    """sampling noise std of the hand's root position targets (m)"""
    noise_root_rot: float = 0.05
    """sampling noise std of the hand's root rotation targets (rad)"""
    noise_finger: float = 0.1
    """sampling noise std of the finger joint targets, as a fraction of each actuator's control range"""
    noise_knots: int = 0
    """the sampling noise is drawn at this many knots over the horizon and linearly interpolated between them, so a
    sample is a coherent motion rather than per-frame jitter (< 2 or >= horizon: independent noise every frame).
    Measured with --noise-finger 0.2, rot / trans: TACO 20:80 34.9 deg / 10.7 cm at 3 knots vs 27.5 / 6.1 white;
    synthetic lift box 4.0 / 0.80 vs 8.6 / 1.18: no consistent gain, so off by default"""
    threads: int = 0
    """threads for mujoco.rollout (0: all cores)"""

    # ---- pictures ----
    video: bool = True
    """render result/video.mp4 (robot and object in the target simulator beside the demo's hand and object)"""
    video_width: int = 480
    """width of the robot view in pixels"""
    video_height: int = 360
    """height of the robot view in pixels"""


# ==== LOADING ====


def load_checkpoint(path: str, kind: str) -> dict:
    """A checkpoint of the given kind, or InputError naming the file and what is wrong."""
    if not path or not os.path.isfile(path):
        raise InputError(f"{kind} checkpoint not found: {path!r}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for corrupt files
        raise InputError(f"{path}: not a readable {kind} checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        found = ckpt.get("kind") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise InputError(f"{path}: kind is {found!r}, not {kind!r}")
    return ckpt


def as_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def nominal_controls(transfer: dict, residual: dict | None, paths: tuple[str, str | None]) -> np.ndarray:
    """Controls (T, nu) to replay: the residual stage's refined ones when given, else the transfer's."""
    src, path = (residual, paths[1]) if residual is not None else (transfer, paths[0])
    if "ctrl" not in src:
        raise InputError(f"{path}: field 'ctrl' missing")
    ctrl = as_numpy(src["ctrl"]).astype(np.float64)
    if ctrl.ndim != 2 or not np.isfinite(ctrl).all():
        raise InputError(f"{path}: 'ctrl' must be a finite (T, nu) array, got shape {ctrl.shape}")
    return ctrl


def nominal_qpos(transfer: dict, residual: dict | None) -> np.ndarray:
    """The planned hand trajectory (T, nq) the gradient planner perturbs: residual.pt's q_plan when it has one,
    else transfer.pt's robot_qpos."""
    if residual is not None and "q_plan" in residual:
        return as_numpy(residual["q_plan"]).astype(np.float64)
    return as_numpy(transfer["robot_qpos"]).astype(np.float64)


# ==== TRACKING ERRORS ====


@dataclass
class Reference:
    """Per-frame tracking targets from the demo, in the target simulator's terms."""

    object_pos: np.ndarray  # (T, 3)
    object_quat: np.ndarray  # (T, 4)
    keypoints: np.ndarray  # (T, K, 3) human keypoints matched to the robot's keypoint sites
    tips: np.ndarray  # (F,) which keypoint sites are fingertips
    touch: np.ndarray  # (T, F) the matching human fingertip touches the object in the demo
    sdf: qt.SDFGrid  # the object's signed distance grid
    hold_from: int | None = None  # frame from which the hand should hold the object as in hold_local
    hold_local: np.ndarray | None = None  # (K, 3) keypoints in the object's frame of a grasp that held it

    @classmethod
    def from_demo(cls, demo: Demo, hand, contact_dist: float) -> Reference:
        kp = np.asarray(demo.hand_keypoints, np.float64)[:, np.asarray(hand.human_keypoint_index)]
        pos, quat = np.asarray(demo.object_pos, np.float64), np.asarray(demo.object_quat, np.float64)
        tips = np.array([i for i, s in enumerate(hand.keypoint_sites) if s.startswith("kp_tip")])
        sdf = qt.sdf_grid(qt.build_object_sdf(demo.object_vertices, demo.object_faces))
        touch = surface_distance(sdf, kp[:, tips], pos, quat) < contact_dist
        return cls(pos, quat, kp, tips, touch, sdf)


def surface_distance(grid: qt.SDFGrid, points: np.ndarray, obj_pos: np.ndarray, obj_quat: np.ndarray) -> np.ndarray:
    """Signed distance (m) of world points (..., P, 3) to the object at poses (..., 3), (..., 4)."""
    local = np.einsum("...pi,...ij->...pj", points - obj_pos[..., None, :], qt.quat_to_mat_np(obj_quat))
    return qt.sdf_distance(grid, local)


def tracking_cost(ref: Reference, frames: np.ndarray, obj_pos, obj_quat, keypoints, args: Args) -> np.ndarray:
    """Dimensionless object + keypoint (+ contact) cost summed over look-ahead frames; leading dims are samples."""
    trans_cm = 100.0 * np.linalg.norm(obj_pos - ref.object_pos[frames], axis=-1)
    rot_deg = qt.rotation_error_deg(ref.object_quat[frames], obj_quat)
    kp_cm = 100.0 * np.linalg.norm(keypoints - ref.keypoints[frames], axis=-1).mean(-1)
    per_frame = args.w_object * ((trans_cm / 2.0) ** 2 + (rot_deg / 10.0) ** 2) + args.w_keypoint * (kp_cm / 3.0) ** 2
    if args.w_contact > 0 and len(ref.tips):
        # a diverged (non-finite) sample is priced out by the caller; here it only must not stop the lookup
        tips, pos, quat = (np.nan_to_num(x, nan=1.0) for x in (keypoints[..., ref.tips, :], obj_pos, obj_quat))
        gap_cm = 100.0 * np.maximum(surface_distance(ref.sdf, tips, pos, quat), 0.0)
        per_frame = per_frame + args.w_contact * (ref.touch[frames] * gap_cm**2).sum(-1)
    if args.w_hold > 0 and ref.hold_from is not None:
        local = np.einsum("...ki,...ij->...kj", keypoints - obj_pos[..., None, :], qt.quat_to_mat_np(obj_quat))
        slip_cm = 100.0 * np.linalg.norm(local - ref.hold_local, axis=-1).mean(-1)
        per_frame = per_frame + args.w_hold * (frames >= ref.hold_from) * slip_cm**2
    return per_frame.sum(-1)


# ==== A GRASP THE TARGET SCENE ALLOWS ====


def grasp_controls(corrected, hand, demo: Demo, q_plan: np.ndarray) -> np.ndarray:
    """PD targets (T, nu) of a planned hand trajectory along the demo's object motion: through the control
    transformation and grip of residual.pt's corrected simulator when given, else the joint targets themselves."""
    if corrected is None:
        return qt.hand_ctrl(hand, q_plan)
    f64 = torch.float64
    with torch.no_grad():
        return corrected.pd_targets(
            torch.as_tensor(q_plan, dtype=f64), torch.as_tensor(demo.object_pos, dtype=f64),
            torch.as_tensor(demo.object_quat, dtype=f64)).numpy()


def open_loop_cost(sim, ref: Reference, ctrl: np.ndarray, args: Args) -> tuple[float, float, dict]:
    """The MPC's tracking cost of an open-loop replay of ctrl in sim (a planning copy of the target MuJoCo), how
    far (m) the object rose above its start, and the replay (rt.replay)."""
    r = rt.replay(sim, ctrl)
    cost = tracking_cost(ref, np.arange(len(ctrl)), r["object_pos"], r["object_quat"], r["keypoints"], args)
    return float(cost), float((r["object_pos"][:, 2] - r["object_pos"][0, 2]).max()), r


def plan_grasp(args: Args, sim, hand, demo: Demo, ref: Reference, q_plan: np.ndarray, min_rise: float) -> tuple:
    """The best of the synthesized grasp candidates (--grasp-press x --grasp-opposition x --grasp-start-raise x
    reaching through the object first or not x closing by the fingers alone or not) by open-loop replay in sim (the
    lowest cost of those that raise the object by min_rise (m), if any do): its hand trajectory, PD targets,
    open-loop replay, and what was tried."""
    best, tried = None, []
    corrected = rt.load_corrected_sim(args.residual) if args.residual else None
    grid = list(itertools.product(args.grasp_press, args.grasp_opposition, args.grasp_start_raise, (False, True)))
    for press, opposition, start_raise, kinematic_first in tqdm(grid, desc="grasp candidates", leave=False):
        plans = rt.synthesize_grasp(sim, hand, demo, q_plan, ref.touch, press, opposition, start_raise,
                                    kinematic_first, (False, True), args.seed, args.grasp_carry_sigma)
        for fingers_close, (q, info) in zip((False, True), plans, strict=True):
            ctrl = grasp_controls(corrected, hand, demo, q)
            cost, rise, replayed = open_loop_cost(sim, ref, ctrl, args)
            tried.append(dict(press=press, opposition=opposition, start_raise=start_raise,
                              kinematic_first=kinematic_first, fingers_close=fingers_close, open_loop_cost=cost,
                              rise_cm=100 * rise, site_err_mm=info["site_err_mm"]))
            if best is None or (rise < min_rise, cost) < best[0]:
                best = ((rise < min_rise, cost), q, ctrl, replayed, dict(info, rise_cm=100 * rise))
    (_, cost), q, ctrl, replayed, info = best
    return q, ctrl, replayed, dict(info, open_loop_cost=cost, candidates=tried)


def choose_grasp(args: Args, hand, demo: Demo, q0: np.ndarray, physics: dict, ref: Reference, q_nominal: np.ndarray,
                 nominal: np.ndarray) -> tuple:
    """--grasp: the hand plan (T, nq), its PD targets (T, nu), the MPC's reference and what was decided (the JSON's
    grasp / grasp_info), searched in a planning copy of the target MuJoCo (the hand starting at q0, physics as
    build_target_sim's keywords)."""
    grasp = {"grasp": "demo"}
    if args.grasp == "demo" or (args.grasp == "auto" and rt.demo_lift_frame(demo) is None):
        return q_nominal, nominal, ref, grasp
    plan_sim = build_target_sim(hand, demo, sim="mujoco", q0=q0, **physics)
    cost, rise, _ = open_loop_cost(plan_sim, ref, nominal, args)
    demo_rise = float(np.max(demo.object_pos[:, 2] - demo.object_pos[0][2]))
    grasp["grasp_info"] = {"transferred_open_loop_cost": cost, "transferred_rise_cm": 100 * rise,
                           "demo_rise_cm": 100 * demo_rise}
    if args.grasp == "auto" and rise >= args.grasp_lifted * demo_rise:
        return q_nominal, nominal, ref, grasp
    q, ctrl, replayed, info = plan_grasp(args, plan_sim, hand, demo, ref, q_nominal, args.grasp_lifted * demo_rise)
    grasp["grasp_info"].update(info)
    lifted = info["rise_cm"] >= args.grasp_lifted * 100 * demo_rise
    # only a grasp that lifts the object is worth it (one that does not can look better only by chance: b22's DexMV
    # Shadow tseed 2, a lower cost, MPJPE 19 -> 109 mm); but whether it beats the transferred plan open-loop says
    # little of the MPC, which holds it (that tseed's lifting grasp, dearer open-loop than the plan: 19.5 -> 1.1 cm)
    if args.grasp == "auto" and not lifted:
        return q_nominal, nominal, ref, grasp
    # the person's keypoints hold the grasp that failed: the MPC follows the hand as it moved in the grasp's replay
    # (its fingertips stopped by the object, not where the squeeze aims them inside it; MPJPE is still measured
    # against the person). If the replay carried the object, the MPC is also asked to keep holding it as the replay
    # did from the grasp frame on: its short look-ahead cannot see a drop coming, and trades the grip for the
    # object's rotation (DexMV: the bottle dropped 20-30 frames after the lift)
    ref = replace(ref, keypoints=replayed["keypoints"])
    if lifted:
        t = info["grasp_frame"] + 1
        kp, pos, quat = (replayed[k][t] for k in ("keypoints", "object_pos", "object_quat"))
        ref = replace(ref, hold_from=info["grasp_frame"], hold_local=(kp - pos) @ qt.quat_to_mat_np(quat))
    grasp["grasp_info"]["hold_from"] = ref.hold_from
    return q, ctrl, ref, dict(grasp, grasp="synthesized")


# ==== SAMPLING PLANNER (predictive sampling / MPPI over the target MuJoCo) ====


class SamplingPlanner:
    """MPPI over look-ahead copies of the target MuJoCo. Each frame it reads the evaluated simulation's full physics
    state (without writing it), rolls out `samples` perturbed control sequences of `horizon` frames with
    mujoco.rollout on its own MjData copies, and returns the first frame of the cost-weighted plan."""

    def __init__(self, sim, nominal: np.ndarray, ref: Reference, hand, args: Args):
        self.model, self.spf, self.args, self.ref = sim.model, sim.steps_per_frame, args, ref
        self.nominal = nominal
        nthread = args.threads or os.cpu_count() or 1
        self.datas = [mujoco.MjData(self.model) for _ in range(nthread)]
        self.scratch = mujoco.MjData(self.model)
        self.roller = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self.rng = np.random.default_rng(args.seed)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.qpos_at = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_TIME)
        self.obj_adr = int(sim.object_qpos_adr)
        self.site_ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, s) for s in hand.keypoint_sites]
        self.noise = actuator_noise_scale(self.model, args)
        self.lo, self.hi = actuator_limits(self.model)
        self.plan = np.stack([nominal[min(i, len(nominal) - 1)] for i in range(1, 1 + args.horizon)])
        self.hold_released = None  # the frame at which the grip was found lost

    def __call__(self, n: int, sim) -> np.ndarray:
        """Controls for the step from frame n to n+1, planned from the evaluated simulation's current state."""
        a, H, T, data = self.args, self.args.horizon, len(self.nominal), sim.data
        frames = np.minimum(np.arange(n + 1, n + 1 + H), T - 1)
        state = np.empty(mujoco.mj_stateSize(self.model, self.spec))
        mujoco.mj_getState(self.model, data, state, self.spec)
        warm = data.qacc_warmstart.copy()
        nominal = self.nominal[frames]
        if self.ref.hold_from is not None and n >= self.ref.hold_from:
            obj_pos = data.qpos[self.obj_adr : self.obj_adr + 3]
            if 100.0 * np.linalg.norm(obj_pos - self.ref.object_pos[n]) > a.hold_lost_cm:
                self.ref, self.hold_released = replace(self.ref, hold_from=None), n
        prev = data.ctrl.copy()  # the targets held now: smoothness is measured from them
        for _ in range(a.iterations):
            eps = self.sample_noise()
            U = np.clip(np.concatenate([self.plan[None], self.plan[None] + eps]), self.lo, self.hi)
            states, _ = self.roller.rollout(
                self.model, self.datas, state[None], np.repeat(U, self.spf, axis=1), initial_warmstart=warm[None]
            )
            qpos = states[:, self.spf - 1 :: self.spf, self.qpos_at : self.qpos_at + self.model.nq]
            cost = self.cost(qpos, U, frames, prev, nominal)
            if not np.isfinite(cost).any():
                raise SimDiverged(f"every look-ahead rollout diverged at frame {n}")
            cost = np.where(np.isfinite(cost), cost, np.inf)
            if a.temperature <= 0:
                self.plan = U[int(np.argmin(cost))]
            else:
                lam = a.temperature * max(np.ptp(cost[np.isfinite(cost)]), 1e-12)
                w = np.exp(-(cost - cost.min()) / lam)
                self.plan = np.einsum("k,khu->hu", w / w.sum(), U)
        u = self.plan[0].copy()
        self.plan = np.concatenate([self.plan[1:], self.nominal[min(n + 1 + H, T - 1)][None]])
        return u

    def sample_noise(self) -> np.ndarray:
        """(samples - 1, horizon, nu) perturbations of the plan, white or interpolated between knots."""
        a, H = self.args, self.args.horizon
        knots = a.noise_knots if 2 <= a.noise_knots < H else H
        eps = self.rng.standard_normal((a.samples - 1, knots, self.model.nu)) * self.noise
        if knots == H:
            return eps
        at = np.linspace(0, knots - 1, H)
        lo = np.minimum(at.astype(int), knots - 2)
        w = (at - lo)[None, :, None]
        return (1 - w) * eps[:, lo] + w * eps[:, lo + 1]

    def cost(self, qpos: np.ndarray, U: np.ndarray, frames, prev, nominal) -> np.ndarray:
        K, H, _ = qpos.shape
        obj_pos = qpos[..., self.obj_adr : self.obj_adr + 3]
        obj_quat = qpos[..., self.obj_adr + 3 : self.obj_adr + 7]
        kp = np.empty((K, H, len(self.site_ids), 3))
        for k in range(K):
            for h in range(H):
                self.scratch.qpos[:] = qpos[k, h]
                mujoco.mj_kinematics(self.model, self.scratch)
                kp[k, h] = self.scratch.site_xpos[self.site_ids]
        c = tracking_cost(self.ref, frames, obj_pos, obj_quat, kp, self.args)
        dU = np.diff(np.concatenate([np.broadcast_to(prev, (K, 1, U.shape[2])), U], axis=1), axis=1) / self.noise
        c = c + self.args.w_smooth * (dU**2).sum((1, 2))
        c = c + self.args.w_nominal * (((U - nominal) / self.noise) ** 2).sum((1, 2))
        return np.where(np.isfinite(qpos).all((1, 2)), c, np.nan)


def actuator_noise_scale(model: mujoco.MjModel, args: Args) -> np.ndarray:
    """Per-actuator sampling std: root slides and hinges by the CONTRACT's joint names, fingers by control range."""
    width = np.where(model.actuator_ctrllimited.astype(bool), np.ptp(model.actuator_ctrlrange, axis=1), 1.0)
    scale = args.noise_finger * width
    for i in range(model.nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[i, 0])) or ""
        if name in ("root_x", "root_y", "root_z"):
            scale[i] = args.noise_root_pos
        elif name in ("root_rx", "root_ry", "root_rz"):
            scale[i] = args.noise_root_rot
    return scale


def actuator_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    limited = model.actuator_ctrllimited.astype(bool)
    lo = np.where(limited, model.actuator_ctrlrange[:, 0], -np.inf)
    hi = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf)
    return lo, hi


# ==== GRADIENT PLANNER (the seed's MPC through the corrected quasi simulator) ====


@dataclass
class QuasiModel:
    """What the gradient planner differentiates through: a quasi simulator with QuasiSim.rollout's signature
    (hand points (T, P, 3) world, curriculum row, object pose / velocity at frame 0 -> pos (T, 3), quat (T, 4)), the
    hand's point set and FK, and how a planned hand motion becomes the target simulator's PD targets."""

    rollout: object  # callable(hand_points, row, pos0, quat0, vel0, angvel0) -> dict(pos, quat)
    row: dict  # contact parameters of the (stiffest) base simulator
    fk: object  # quasisim_transfer.TorchFK of the hand
    point_body: torch.Tensor  # (P,) body of each hand point
    point_local: torch.Tensor  # (P, 3) in its body's frame
    control: object = None  # callable(q_plan (2, nq), obj_pos (2, 3), obj_quat (2, 4)) -> ctrl (nu,) of the step
    # between the two planned frames; None: the joint targets themselves (hand_ctrl)
    soften: float = 0.0  # randomized smoothing: contact stiffness / damping / friction sampled in [1 - s, 1 + s]
    soften_samples: int = 1


def quasi_model(args: Args, transfer: dict, hand, demo: Demo, sim, residual: dict | None = None) -> QuasiModel:
    """The gradient planner's quasi simulator. residual: the corrected one of residual.pt (residual physics, and its
    control transformation turns planned hand motion into PD targets); base / base-soften: transfer.pt's quasi
    simulator (its S, its last curriculum row) on the target scene's table, as residual_train builds it, without
    residual or control transformation. The hand's point set is transfer.pt's."""
    body = torch.as_tensor(transfer["hand_point_body"], dtype=torch.long)
    local = torch.as_tensor(transfer["hand_point_local"], dtype=torch.float64)
    fk = qt.TorchFK(hand)
    control = None
    if args.model == "residual":
        if residual is None:
            raise InputError("--planner gradient --model residual needs --residual (or use --model base)")
        corrected = rt.load_corrected_sim(args.residual)
        roll, row = corrected.rollout, corrected.row

        def control(q_plan, obj_pos, obj_quat):
            return corrected.pd_targets(q_plan, obj_pos, obj_quat)[1]
    else:
        st = rt.build_stage3(transfer, hand, demo, sim, rt.Args())
        roll, row = st.qs.rollout, st.row
    g = torch.Generator().manual_seed(args.seed)
    keep = torch.randperm(len(body), generator=g)[: args.mpc_points]
    return QuasiModel(rollout=roll, row=row, fk=fk, point_body=body[keep], point_local=local[keep], control=control,
                      soften=args.soften if args.model == "base-soften" else 0.0, soften_samples=args.soften_samples)


class GradientPlanner:
    """Seed A.3: at frame n, from the target simulator's actual hand and object state, optimise the next `grad_horizon`
    frames of the hand motion (joint-space offsets on the nominal plan) through the quasi simulator for
    `grad_steps` gradient steps; execute the first frame's PD targets; shift the plan. The PD targets come from
    the plan alone (the previous planned frame, the next one, `object_plan`'s object there), as the nominal plan's
    own were made, so that with no gradient step the planner is the open-loop replay: from the measured hand and
    object instead, DexMV's synthesized grasp (lifted open-loop, 1.9 cm) never lifted the bottle even with no step
    (17.7 cm)."""

    def __init__(self, model: QuasiModel, hand, nominal_q: np.ndarray, ref: Reference, args: Args,
                 object_plan: tuple[np.ndarray, np.ndarray]):
        self.m, self.hand, self.args, self.ref = model, hand, args, ref
        self.nominal_q = torch.as_tensor(nominal_q, dtype=torch.float64)
        self.delta = torch.zeros(args.grad_horizon, self.nominal_q.shape[1], dtype=torch.float64)
        self.q_planned = self.nominal_q[0]  # the plan's frame the hand is heading from (not the measured one)
        self.object_plan = tuple(torch.as_tensor(np.asarray(x), dtype=torch.float64) for x in object_plan)
        self.rng = np.random.default_rng(args.seed)
        jt = qt.hand_model(hand).jnt_type
        slide = torch.as_tensor(jt == mujoco.mjtJoint.mjJNT_SLIDE)
        self.scale = torch.where(slide, args.noise_root_pos, args.noise_root_rot).to(torch.float64)

    def rows(self) -> list[dict]:
        m = self.m
        if m.soften <= 0:
            return [m.row]
        out = []
        for _ in range(m.soften_samples):
            r = dict(m.row)
            for k in ("k_n", "k_d", "k_f"):
                r[k] = m.row[k] * self.rng.uniform(1 - m.soften, 1 + m.soften)
            out.append(r)
        return out

    def __call__(self, n: int, sim) -> np.ndarray:
        a, m, T = self.args, self.m, len(self.nominal_q)
        frames = np.minimum(np.arange(n + 1, n + 1 + a.grad_horizon), T - 1)
        f64 = torch.float64
        q_now = torch.as_tensor(sim.hand_qpos(), dtype=f64)
        pos, quat = (torch.as_tensor(x, dtype=f64) for x in sim.object_pose())
        vel, angvel = (torch.as_tensor(x, dtype=f64) for x in sim.object_velocity())
        ref_pos = torch.as_tensor(self.ref.object_pos[frames], dtype=f64)
        ref_quat = torch.as_tensor(self.ref.object_quat[frames], dtype=f64)
        ref_kp = torch.as_tensor(self.ref.keypoints[frames], dtype=f64)
        base = self.nominal_q[frames]
        delta = self.delta.clone().requires_grad_(True)
        opt = torch.optim.Adam([delta], lr=a.grad_lr)
        for _ in range(a.grad_steps):
            loss = self.loss(delta, base, q_now, pos, quat, vel, angvel, ref_pos, ref_quat, ref_kp)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            q_next = qt.project_qpos(self.hand, base[0] + delta[0])
            if m.control is None:
                ctrl = qt.hand_ctrl(self.hand, q_next)
            else:
                ctrl = m.control(torch.stack([self.q_planned, q_next]), self.object_plan[0][n:n + 2],
                                 self.object_plan[1][n:n + 2])
        self.q_planned = q_next
        self.delta = torch.cat([delta.detach()[1:], torch.zeros_like(delta[:1])])
        return np.asarray(ctrl.detach().numpy(), np.float64)

    def loss(self, delta, base, q_now, pos, quat, vel, angvel, ref_pos, ref_quat, ref_kp) -> torch.Tensor:
        a, m = self.args, self.m
        q = qt.project_qpos(self.hand, base + delta)
        pts = m.fk.transform_points(torch.cat([q_now[None], q]), m.point_body, m.point_local)
        obj = 0.0
        rows = self.rows()
        for row in rows:
            out = m.rollout(pts, row, pos, quat, vel, angvel)
            trans_cm = 100 * (out["pos"][1:] - ref_pos).norm(dim=-1)
            # 4 (1 - <q, q_ref>^2) ~ angle^2 for small angles, with a finite gradient at zero error
            rot_sq = 4 * (1 - (out["quat"][1:] * ref_quat).sum(-1).square())
            obj = obj + ((trans_cm / 2.0) ** 2 + rot_sq / np.deg2rad(10.0) ** 2).sum() / len(rows)
        kp_cm = 100 * (m.fk.site_positions(q, self.hand.keypoint_sites) - ref_kp).norm(dim=-1).mean(-1)
        smooth = ((torch.diff(torch.cat([q_now[None], q]), dim=0) - torch.diff(torch.cat([q_now[None], base]), dim=0))
                  / self.scale).square().sum()
        nominal = (delta / self.scale).square().sum()
        return a.w_object * obj + a.w_keypoint * ((kp_cm / 3.0) ** 2).sum() + a.w_smooth * smooth \
            + a.w_nominal * nominal


# ==== EVALUATED ROLLOUT ====


@dataclass
class Trajectory:
    """What one planner did in the target simulator, per frame (T) and, for MuJoCo, per physics step (S)."""

    planner: str
    object_pos: np.ndarray  # (T, 3)
    object_quat: np.ndarray  # (T, 4)
    keypoints: np.ndarray  # (T, K, 3)
    surface_points: np.ndarray  # (T, P, 3)
    penetration_mm: np.ndarray  # (T,)
    hand_qpos: np.ndarray  # (T, nq_hand)
    frame_ctrl: np.ndarray  # (T-1, nu)
    wall_s: float
    step_ctrl: np.ndarray | None = None  # (S, nu), MuJoCo only
    step_qpos: np.ndarray | None = None  # (S+1, nq), MuJoCo only
    qvel0: np.ndarray | None = None


def run_rollout(sim, planner_name: str, nominal: np.ndarray, planner=None) -> Trajectory:
    """Drive the target simulator through the clip, frame by frame, from its reset state: planner(n, sim) gives the
    PD targets of the step to frame n+1, or nominal[n+1] is replayed when there is no planner. In MuJoCo every
    physics step is taken here with plain mj_step (PD targets held for steps_per_frame steps, as
    TargetSim.step_frame does), so the exported ctrl/qpos are exactly what ran."""
    T = len(nominal)
    t0 = time.time()
    sim.reset()
    mujoco_sim = sim.sim == "mujoco"
    rec = {k: [] for k in ("pos", "quat", "kp", "pts", "pen", "q", "u")}
    step_ctrl, step_qpos = [], []
    if mujoco_sim:
        model, data = sim.model, sim.data
        data.qacc_warmstart[:] = 0.0  # the replay starts from (qpos0, qvel0) with a zero warm start too
        step_qpos.append(data.qpos.copy())
        qvel0 = data.qvel.copy()

    def record():
        pos, quat = sim.object_pose()
        rec["pos"].append(np.asarray(pos, np.float64))
        rec["quat"].append(np.asarray(quat, np.float64))
        rec["kp"].append(np.asarray(sim.keypoints(), np.float64))
        rec["pts"].append(np.asarray(sim.surface_points(), np.float64))
        rec["pen"].append(float(sim.penetration_mm()))
        rec["q"].append(np.asarray(sim.hand_qpos(), np.float64))

    record()
    for n in tqdm(range(T - 1), desc=f"{planner_name} ({sim.sim})", leave=False, disable=None):
        u = planner(n, sim) if planner is not None else nominal[n + 1]
        if mujoco_sim:
            for _ in range(sim.steps_per_frame):
                data.ctrl[:] = u
                mujoco.mj_step(model, data)
                step_ctrl.append(data.ctrl.copy())
                step_qpos.append(data.qpos.copy())
            if not np.isfinite(data.qpos).all():
                raise SimDiverged(f"{planner_name}: {sim.sim} diverged (non-finite qpos) at frame {n + 1}")
            # positions, sites and contacts of the state just reached (mj_step leaves them one step behind);
            # mj_forward writes no state, so the replay is unaffected
            mujoco.mj_forward(model, data)
        else:
            sim.step_frame(u)
        record()
        rec["u"].append(np.asarray(u, np.float64))
    traj = Trajectory(
        planner=planner_name,
        object_pos=np.stack(rec["pos"]),
        object_quat=np.stack(rec["quat"]),
        keypoints=np.stack(rec["kp"]),
        surface_points=np.stack(rec["pts"]),
        penetration_mm=np.asarray(rec["pen"]),
        hand_qpos=np.stack(rec["q"]),
        frame_ctrl=np.stack(rec["u"]),
        wall_s=time.time() - t0,
    )
    if mujoco_sim:
        traj.step_ctrl, traj.step_qpos, traj.qvel0 = np.stack(step_ctrl), np.stack(step_qpos), qvel0
    return traj


def trajectory_metrics(demo: Demo, hand, traj: Trajectory) -> dict:
    return compute_metrics(
        demo,
        traj.object_pos,
        traj.object_quat,
        robot_keypoints=traj.keypoints,
        human_keypoint_index=np.asarray(hand.human_keypoint_index),
        robot_points=traj.surface_points,
        penetration=traj.penetration_mm,
    )


# ==== RESULT EXPORT AND REPLAY CHECK ====


def save_npz_atomic(path: str, **arrays) -> None:
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def use_exported_model(sim, scene_xml: str) -> None:
    """Make a MuJoCo TargetSim simulate with the model compiled from its exported scene.xml. MjSpec.to_xml rounds
    numbers (the timestep to 6 digits, for one), so only that model replays the exported rollout exactly."""
    sim.model = mujoco.MjModel.from_xml_path(scene_xml)
    sim.data = mujoco.MjData(sim.model)
    sim.timestep = float(sim.model.opt.timestep)
    sim.reset()


def write_rollout(result_dir: str, sim, traj: Trajectory, demo_path: str) -> str:
    """rollout.npz exactly as DESIGN.md §6."""
    path = os.path.join(result_dir, "rollout.npz")
    save_npz_atomic(
        path,
        ctrl=traj.step_ctrl,
        qpos0=traj.step_qpos[0],
        qvel0=traj.qvel0,
        qpos=traj.step_qpos,
        timestep=np.float64(sim.model.opt.timestep),
        steps_per_frame=np.int64(sim.steps_per_frame),
        object_qpos_adr=np.int64(sim.object_qpos_adr),
        demo=np.str_(demo_path),
    )
    return path


def replay_error(result_dir: str) -> float:
    """Max |qpos| difference between rollout.npz and a replay of its ctrl with plain mj_step in scene.xml."""
    scene, roll = os.path.join(result_dir, "scene.xml"), os.path.join(result_dir, "rollout.npz")
    for p in (scene, roll):
        if not os.path.isfile(p):
            raise InputError(f"replay check: {p} not found")
    r = np.load(roll)
    model = mujoco.MjModel.from_xml_path(scene)
    if abs(model.opt.timestep - float(r["timestep"])) > 0:
        raise InputError(f"{scene}: timestep {model.opt.timestep} differs from rollout.npz's {float(r['timestep'])}")
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = r["qpos0"], r["qvel0"]
    qpos, ctrl = r["qpos"], r["ctrl"]
    err = float(np.abs(qpos[0] - data.qpos).max())
    for s in range(len(ctrl)):
        data.ctrl[:] = ctrl[s]
        mujoco.mj_step(model, data)
        err = max(err, float(np.abs(qpos[s + 1] - data.qpos).max()))
    return err


# ==== PICTURES ====


def plot_errors(path: str, per_planner: dict[str, dict], fps: float) -> None:
    """errors.png: object rotation/translation error and MPJPE over time, one line per planner that ran."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("rot_err_deg", "object rotation error (deg)"), ("trans_err_cm", "object translation error (cm)"),
            ("mpjpe_mm", "keypoint MPJPE (mm)")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.2))
    for ax, (k, label) in zip(axes, keys, strict=True):
        for name, m in per_planner.items():
            y = np.asarray(m["per_frame"].get(k, []), dtype=float)
            if y.size:
                ax.plot(np.arange(y.size) / fps, y, label=f"{name} (mean {np.nanmean(y):.2f})")
        ax.set_xlabel("time (s)")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


HAND_BONES = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
              (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17)]


def add_skeleton(scene: mujoco.MjvScene, keypoints: np.ndarray, rgba) -> None:
    """Draw 21 human keypoints (MANO order) as spheres and bones into a scene about to be rendered."""
    for a, b in HAND_BONES:
        if scene.ngeom >= scene.maxgeom:
            return
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(),
                            np.asarray(rgba, np.float32))
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.004, keypoints[a], keypoints[b])
        scene.ngeom += 1
    for p in keypoints:
        if scene.ngeom >= scene.maxgeom:
            return
        mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, 0.006), p,
                            np.eye(3).ravel(), np.asarray(rgba, np.float32))
        scene.ngeom += 1


def render_video(path: str, scene, qpos_frames: np.ndarray, demo: Demo, args: Args) -> None:
    """video.mp4 with MuJoCo offscreen rendering, two panels per frame from one camera: left the demo (its object
    at the demo's pose, the human hand's keypoint skeleton), right the robot run (robot hand and object as simulated,
    the human skeleton faint for reference)."""
    import imageio.v2 as imageio

    model = scene.model
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, args.video_width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, args.video_height)
    model.vis.headlight.ambient[:] = 0.35  # visual settings only: the physics of the model is untouched
    model.vis.headlight.diffuse[:] = 0.6
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    # a camera that follows the hand and object (Gaussian, sigma a quarter second) at the distance that frames the
    # largest single frame: one fixed view of the whole clip shows a 35 cm lift with the hand a few pixels wide
    pts = np.concatenate([np.asarray(demo.object_pos)[:, None], np.asarray(demo.hand_keypoints)], axis=1)
    centre = scipy.ndimage.gaussian_filter1d(0.5 * (pts.min(1) + pts.max(1)), sigma=demo.fps / 4, axis=0,
                                             mode="nearest")
    cam.distance = 2.2 * float(np.ptp(pts, axis=1).max()) + 0.1
    cam.azimuth, cam.elevation = 150.0, -25.0
    a = scene.object_qpos_adr
    root_z = int(scene.hand_qpos_adr[2])
    tmp = path + ".tmp.mp4"
    with mujoco.Renderer(model, args.video_height, args.video_width) as r, \
            imageio.get_writer(tmp, fps=demo.fps, codec="libx264", macro_block_size=16) as writer:
        for t, q in enumerate(tqdm(qpos_frames, desc="video", leave=False, disable=None)):
            kp = np.asarray(demo.hand_keypoints[t], np.float64)
            cam.lookat[:] = centre[t]
            data.qpos[:] = q
            data.qpos[root_z] += 100.0  # the robot hand out of the demo panel
            data.qpos[a : a + 3], data.qpos[a + 3 : a + 7] = demo.object_pos[t], demo.object_quat[t]
            mujoco.mj_kinematics(model, data)
            r.update_scene(data, camera=cam)
            add_skeleton(r.scene, kp, (0.95, 0.75, 0.6, 1.0))
            left = r.render().copy()
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            r.update_scene(data, camera=cam)
            add_skeleton(r.scene, kp, (0.95, 0.75, 0.6, 0.25))
            writer.append_data(np.concatenate([left, r.render()], axis=1))
    os.replace(tmp, path)


def mujoco_qpos_frames(scene, traj: Trajectory) -> np.ndarray:
    """(T, nq) qpos of the MuJoCo scene posing each frame's hand joints and object pose (from either simulator)."""
    q = np.tile(scene.model.qpos0, (len(traj.hand_qpos), 1))
    q[:, scene.hand_qpos_adr] = traj.hand_qpos
    a = scene.object_qpos_adr
    q[:, a : a + 3], q[:, a + 3 : a + 7] = traj.object_pos, traj.object_quat
    return q


# ==== MAIN ====


def residual_wall_s(path: str | None) -> float | None:
    """residual_train's wall-clock, from the result.json it writes beside residual.pt."""
    res = os.path.join(os.path.dirname(path), "result.json") if path else ""
    if not os.path.isfile(res):
        return None
    with open(res) as f:
        return json.load(f).get("wall_s")


def make_run_dir(args: Args) -> tuple[str, str]:
    name = args.run_name or f"mpc_track__{args.planner}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", name)
    os.makedirs(os.path.join(run_dir, "result"), exist_ok=True)
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(asdict(args), f, indent=2, sort_keys=True)
    return name, run_dir


def jsonable(o):
    """json.dump default: numpy arrays and scalars, tensors."""
    if isinstance(o, torch.Tensor):
        o = o.detach().cpu().numpy()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def summary(m: dict) -> dict:
    return {k: v for k, v in m.items() if k != "per_frame"}


def main(args: Args) -> dict:
    if args.check_replay is not None:
        err = replay_error(args.check_replay)
        out = {"replay_max_abs_err": err, "replay_ok": bool(err <= args.replay_tol), "result": args.check_replay}
        print(json.dumps(out))
        if err > args.replay_tol:
            sys.exit(1)
        return out
    t_start = time.time()
    # the gradient planner is many small ops: two benchmark jobs with torch's default threads (one per core) took
    # 355 s each for TACO 20:80, one job alone 29 s (sampling's parallelism is mujoco.rollout's, not torch's)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    transfer = rt.load_transfer(args.transfer)
    residual = load_checkpoint(args.residual, "residual") if args.residual else None
    if residual is not None and residual.get("sim") not in (None, args.sim):
        raise InputError(f"{args.residual}: fitted to sim {residual.get('sim')!r}, not --sim {args.sim}")
    if args.planner == "gradient" and args.model == "residual" and not args.residual:
        raise InputError("--planner gradient --model residual needs --residual (or use --model base)")
    if args.planner == "sampling" and args.sim != "mujoco":
        raise InputError("--planner sampling rolls out copies of the target MuJoCo: use it with --sim mujoco")
    demo = rt.demo_of(transfer, args.transfer)
    if not demo.has_object:
        raise InputError(f"{args.transfer}: the demo has no object; mpc_track tracks an object's motion")
    hand = load_hand(transfer["hand"], **dict(transfer.get("hand_params") or {}))
    nominal = nominal_controls(transfer, residual, (args.transfer, args.residual))
    if len(nominal) != demo.num_frames:
        raise InputError(f"controls have {len(nominal)} frames but the demo window has {demo.num_frames}")
    q0 = as_numpy(transfer["robot_qpos"])[0].astype(np.float64)
    physics = rt.scene_physics(transfer, residual["args"] if residual is not None else None)
    ref = Reference.from_demo(demo, hand, args.contact_dist)
    t_grasp = time.time()
    q_nominal, nominal, ref, grasp = choose_grasp(args, hand, demo, q0, physics, ref, nominal_qpos(transfer, residual),
                                                  nominal)
    grasp_wall_s = time.time() - t_grasp

    name, run_dir = make_run_dir(args)
    result_dir = os.path.join(run_dir, "result")
    demo_path = os.path.join(result_dir, "demo.npz")
    save_demo(demo, demo_path)
    writer = SummaryWriter(run_dir)

    planners = [args.planner] + (["open-loop"] if args.compare_open_loop and args.planner != "open-loop" else [])
    trajs, metrics = {}, {}
    for p in planners:
        sim = build_target_sim(hand, demo, sim=args.sim, q0=q0, **physics)
        if args.sim == "mujoco":
            use_exported_model(sim, sim.export_scene(result_dir))
        planner = None
        if p == "sampling":
            planner = SamplingPlanner(sim, nominal, ref, hand, args)
        elif p == "gradient":
            # the object motion the nominal PD targets were made along: a synthesized grasp's is the demo's
            object_plan = ((residual["object_plan"]["pos"], residual["object_plan"]["quat"])
                           if residual is not None and grasp["grasp"] != "synthesized"
                           else (demo.object_pos, demo.object_quat))
            planner = GradientPlanner(quasi_model(args, transfer, hand, demo, sim, residual), hand,
                                      q_nominal, ref, args, object_plan)
        trajs[p] = run_rollout(sim, p, nominal, planner)
        if p == "sampling" and ref.hold_from is not None:
            grasp["grasp_info"]["hold_released"] = planner.hold_released
        metrics[p] = trajectory_metrics(demo, hand, trajs[p])
        if p == args.planner:
            main_sim = sim
    traj = trajs[args.planner]

    out = summary(metrics[args.planner])
    stage_wall = {"transfer": transfer.get("wall_s"), "residual": residual_wall_s(args.residual)}
    stage_wall = {k: float(v) for k, v in stage_wall.items() if isinstance(v, int | float)}
    stage_wall.update({p: trajs[p].wall_s for p in planners}, grasp=grasp_wall_s)
    out.update(planner=args.planner, model=args.model if args.planner == "gradient" else "-", sim=args.sim,
               hand=hand.name, frames=demo.num_frames, run=name, demo=str(transfer.get("demo_path", "")),
               residual=args.residual, stage_wall_s=stage_wall, object_mass_kg=main_sim.object_mass, **grasp)
    # the MuJoCo description of the scene (the PyBullet twin is built from the same one), for replay and video
    if args.sim == "mujoco":
        scene = main_sim
    else:
        scene = build_target_sim(hand, demo, sim="mujoco", q0=q0, **physics)
        use_exported_model(scene, scene.export_scene(result_dir))
    save_npz_atomic(os.path.join(result_dir, "frames.npz"), hand_qpos=traj.hand_qpos, object_pos=traj.object_pos,
                    object_quat=traj.object_quat, keypoints=traj.keypoints, ctrl=traj.frame_ctrl,
                    penetration_mm=traj.penetration_mm, sim=np.str_(args.sim), planner=np.str_(args.planner))
    if args.sim == "mujoco":
        write_rollout(result_dir, main_sim, traj, demo_path)
        out["replay_max_abs_err"] = replay_error(result_dir)
        if out["replay_max_abs_err"] > args.replay_tol:
            print(f"warning: rollout.npz replays to {out['replay_max_abs_err']:.3g} > {args.replay_tol:g}",
                  file=sys.stderr)
    if "open-loop" in metrics and args.planner != "open-loop":
        ol = summary(metrics["open-loop"])
        out["open_loop"] = ol
        out["improvement_vs_open_loop"] = {k: ol[k] - out[k] for k in ("rot_err_deg", "trans_err_cm", "mpjpe_mm")}
    for p, m in metrics.items():
        for k in ("rot_err_deg", "trans_err_cm", "mpjpe_mm"):
            for t, v in enumerate(m["per_frame"].get(k, [])):
                writer.add_scalar(f"{p}/{k}", float(v), t)
    plot_errors(os.path.join(result_dir, "errors.png"), metrics, demo.fps)
    if args.video:
        render_video(os.path.join(result_dir, "video.mp4"), scene, mujoco_qpos_frames(scene, traj), demo, args)
    out["wall_s"] = time.time() - t_start
    for k, v in out.items():
        if isinstance(v, int | float):
            writer.add_scalar(f"final/{k}", v, 0)
    writer.close()
    with open(os.path.join(result_dir, "metrics.json"), "w") as f:
        json.dump({"summary": out, "per_planner": metrics}, f, indent=1, default=jsonable)
    line = json.dumps(out, default=jsonable)
    with open(os.path.join(run_dir, "mpc_track.json"), "w") as f:
        f.write(line + "\n")
    print(line)
    return out


if __name__ == "__main__":
    try:
        main(qt.cli(Args))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except SimDiverged as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
