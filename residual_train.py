"""Stage 3 of the transfer: target simulators (MuJoCo, PyBullet), replay buffer, residual physics networks and the
control transformation (QuasiSim seed A.2 "parameterized residual physics", A.3 "optimizing towards a realistic
physical environment", C.3 "world model-style training" and "controlling the hand in Bullet"; DESIGN.md §5-§6).

    python residual_train.py --transfer runs/NAME/transfer.pt --sim mujoco --run-name NAME2
    python residual_train.py --transfer runs/NAME/transfer.pt --sim pybullet --run-name NAME2_bullet

Writes runs/<run>/residual.pt, the input of mpc_track.py.

Honest physics: in both target simulators the object is a free rigid body moved only by contact and gravity; the hand
moves only through position actuators (finite force limits) on its joints, the six virtual root joints included.

Where each design choice was measured (2-core machine, shared; `sweeps/bench_residual.sh`), the docstring of the code
it shaped says so: the PyBullet twin (BulletSim), object collision (_decompose), the residual networks'
size (ResidualConfig) and training (fit_world_model, world_model_loss), the control transformation and grip
(ControlTransform, CorrectedSim.grip), grasp synthesis (synthesize_grasp, TargetSim.reach).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import multiprocessing.connection
import os
import shutil
import sys
import tempfile
import time
import warnings
import weakref
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Literal

import mujoco
import numpy as np
import pybullet as pb
import scipy.ndimage
import torch
import trimesh
from scipy.spatial.transform import Rotation

import quasisim_transfer as qt

SIMS = ("mujoco", "pybullet")


@dataclass
class Args:
    transfer: str = "runs/transfer/transfer.pt"
    """transfer.pt written by quasisim_transfer.py (its controls, quasi-sim parameters S and demo window)"""
    sim: str = "mujoco"
    """target simulator: mujoco | pybullet"""
    run_name: str | None = None
    """output folder name under runs/ (default: CleanRL-style residual_train__<exp>__<seed>__<time>)"""
    exp_name: str = "residual"
    """experiment name used in the default run name"""
    seed: int = 0
    """random seed (numpy and torch)"""

    # ---- target simulator ----
    max_timestep: float = 0.002
    """largest physics step (s); the step is 1/(fps * steps_per_frame) with the fewest substeps that respect it"""
    object_collision: str = "auto"
    """object collision geometry from its mesh: hull (one convex hull) | coacd (convex decomposition, cached under
    ~/.cache) | auto (hull for a nearly convex object, else coacd; measured in _decompose)"""
    coacd_threshold: float = 0.08
    """CoACD concavity threshold (smaller = more parts)"""
    object_friction: float = 1.0
    """sliding friction of the object and the table (the hand keeps its own)"""
    # Measured, DexMV Shadow (synthesized grasp, sampling MPC on the same residual.pt files): the 3 of 9 transfer x MPC
    # seeds that lost S3 at 1 (the bottle tilted past 30 deg or dropped 20-30 frames after the lift) all reach S3 at 10,
    # mean 9.6 deg / 2.71 cm -> 7.8 / 1.03, for ~13 % more time per step. An elliptic friction cone held as well but
    # made the MPC 2x slower, so the cone stays pyramidal.
    impratio: float = 10.0
    """MuJoCo's ratio of frictional to normal constraint impedance (PyBullet has no such setting). At MuJoCo's default 1
    friction is as soft as the normal contact, and a fingertip grasp lets its object creep and tilt out"""
    object_mass: float | None = None
    """object mass (kg); default: the transfer's --object-density times the volume of the collision geometry, the
    solid the mesh encloses (TACO bin 0.19 kg, DexMV bottle 0.28 kg at 400 kg/m^3). Not the quasi simulator's S.mass:
    that starts from the convex hull (the bin's cavity filled: 0.63 kg) and the curriculum's identification moves it
    (benchmark b21: DexMV 0.28 -> 0.12-0.23 kg, TACO 0.63 -> 0.27-0.44 kg); it was the default before 4042b09"""
    start_clearance: float = 0.001
    """the hand's frame-0 pose is moved out of the object until every hand-object contact is at least this far
    apart (m): recorded grasps interpenetrate the object and MuJoCo kicks it away at the first step otherwise
    (TACO 20:80, Shadow: 15.4 mm deep at frame 0). Negative: start exactly at transfer.pt's pose"""

    # ---- the loop (seed A.3 / C.3) ----
    iterations: int = 2
    """outer iterations: sample the target simulator -> fit residual physics + control transformation -> optimise
    controls"""
    rollouts_per_iter: int = 6
    """target-simulator rollouts added to the buffer per iteration (the current controls, then noisy copies). At 12
    (2x the data, same fit steps) the 8 real-clip rows (as --fit-steps's) cut rot / trans, 6 -> 12: Shadow DexMV
    62 / 36, 63 / 49 -> 44 / 26, 59 / 46 %, TACO 34 / 38, 27 / 30 -> 28 / 38, 28 / 31 %; EyeSight DexMV -4 / -25,
    6 / 26 -> 15 / 3, 10 / 13 %, TACO 27 / 44, 30 / 48 -> 18 / 34, 29 / 38 % (both >= 30 % in 1 vs 3 of 8 rows)"""
    explore_std: float = 0.5
    """exploration noise on the PD targets, in units of 1 cm (slides) / 0.05 rad (hinges), smoothed over 3 frames"""
    buffer_size: int = 1024
    """replay buffer length in frame transitions (seed 1,024)"""
    window: int = 19
    """world-model training rollout length in frames (seed 19)"""
    # Measured (fit_world_model's notes: TACO Shadow rotation 12 % at 100 steps, 45 % at 300, fps regions); the 8
    # real-clip rows (DexMV 50:110 / TACO 20:80 x Shadow / EyeSight x MuJoCo / PyBullet, transfer seed 0), rot / trans
    # cut, 300 -> 500: Shadow DexMV 62 / 36, 63 / 49 -> 68 / 34, 55 / 30 %, TACO 34 / 38, 27 / 30 -> 33 / 42, 23 / 22 %;
    # EyeSight DexMV -4 / -25, 6 / 26 -> -13 / -17, 0 / 16 %, TACO 27 / 44, 30 / 48 -> 26 / 46, 39 / 51 % (both cuts >=
    # 30 % in 3 vs 4 of 8 rows, within the figure's noise).
    fit_steps: int = 300
    """residual-physics RAdam steps per iteration (--fit-batch buffer windows each; seed 256)"""
    # Measured (sessions 30-31), the 8 real-clip rows as above, mean rot / trans cut over the rows and rows with both
    # >= 30 %, seed 0: 300 steps x 1 window 27 / 30 %, 3 rows (b25); 1000 x 1 37 / 36 %, 5 rows, but stage 3 takes 2-3x
    # as long; 300 x 2 windows 34 / 37 %, 5 rows (seed 1 on 5 of the rows: 22 / 30 against 300 x 1's 34 / 27 %); 600 x 1
    # with --fit-staleness 1 38 / 36 %, 4 rows, and on seed 1 40 / 35 %, 5 rows, against 300 x 1's 36 / 32 %, 4 rows
    # (stage 3, TACO Shadow MuJoCo alone on 2 cores, 128 vs 88 s). That better world model did not carry downstream:
    # DexMV Shadow MuJoCo, residual + sampling MPC (quickstart.sh's commands) on transfer seeds 0 / 1 / 2, 600 x 1
    # staleness 1: 4.71 / 0.57 S1, 15.2 / 1.50 and 19.2 / 21.6 (no S3), against 300 x 1's 5.39 / 0.82, 9.82 / 0.87 and
    # 8.82 / 1.22 deg / cm, S3 on all three. So 300 x 1 stays the default (session 31's note). In-sample (trained on 21
    # of the 24 held-out rollouts themselves, TACO Shadow MuJoCo) the cut grows with steps: 38 / 46 % after 1,000 more,
    # 47 / 52 % after 2,000: the fit is short of steps.
    fit_batch: int = 1
    """buffer windows per residual-physics step: their unit-normalised gradients are averaged, computed at the same time
    on --threads processes (WindowGradients), so on 2 cores 2 windows a step take ~1.2x one window's time: a bigger
    fit budget for the same wall-clock (measured against 1 in the comment above this field in residual_train.py)"""
    fit_staleness: int = 0
    """residual-physics steps by which each step's windows are computed ahead, at the parameters of that earlier step
    (delayed gradients), so that --fit-batch x (1 + this) windows run at once on the --threads processes; 0 = every
    window at the current parameters. Measured at --fit-batch 1 (bench_residual.sh regions): on 2 cores 1 gives 1.73x
    the steps per second of the fit on one process, 0 gives 1.37x (the held-out checks run beside the windows)"""
    # Measured at 10 (chunks as long as the held-out transitions; session 17's transfer.pt files, Shadow, 8 held-out
    # rollouts, trans / rot cut at 3 -> 10): DexMV tseeds 0 / 1 / 2 +36 / +62 -> +60 / +71 %, +20 / +13 -> +19 / +35 %,
    # +11 / +4 -> +26 / +24 %, but TACO tseed 0 +38 / +34 -> -9 / +11 % (the bin tumbles in the analytic simulator);
    # stage 3 DexMV tseed 2 84 -> 135 s (each beside one other job): no single setting serves both clips.
    reset_every: int = 3
    """teacher forcing: world-model training restarts the quasi simulator's object state from the buffer's every this
    many frames of a window; 0 = one rollout through the window (seed), which did not learn (fit_world_model's notes).
    Held-out evaluation and early stopping always roll freely through eval_length frames"""
    val_rollouts: int = 3
    """buffer trajectories (the newest) held out for the world-model fit's early stopping: the networks keep the
    state with the lowest loss on them. Measured on the 8 real-clip rows x seeds 0, 1 (session 6 note): 1 (the old
    default) mean held-out cut rot / trans 14 / 7 % and 34 / 27 %, worst row -34 / -97 % (one trajectory is a noisy
    judge); 3: 32 / 30 % and 30 / 35 %, worst -18 / 1 %; stage 3 ~10 % longer"""
    grad_norm: str = "unit"
    """per-window gradient normalisation of the world-model fit: unit (norm 1 for every window) | clip (norm <= 1)"""
    # Measured, not kept (session 33): the learning rate falling along a cosine to 0.1 of it within each fit. On the
    # 3 held-out buffer rollouts the fit's loss fell further (DexMV EyeSight MuJoCo, iterations 1 / 2: 3.39 / 2.66 ->
    # 2.18 / 1.76), but on the 24 held-out rollouts 7 real-clip rows (b32's transfers, seed 0; TACO EyeSight PyBullet
    # not run) cut rot / trans 22.2 / 22.9 % on average at a constant rate against 21.6 / 24.6 % with the decay, and
    # both cuts were >= 30 % on 1 row either way.
    lr: float = 3e-3
    """RAdam learning rate of the residual networks (seed 1e-4: in this budget it barely moves them, outputs stay
    ~1 % of m g; 1e-3 cut the held-out DexMV error by 26 % / 9 % where 3e-3 cuts it by 30 % / 31 %)"""
    # Measured (session 34), the 8 real-clip rows on b32's transfers x residual seeds 0, 1, 2 (24 runs), rot / trans
    # cut %, transfer -> target: mean 28.1 / 26.1 -> 34.2 / 27.7, both >= 30 % on 6 -> 10 of 24 (2 / 2 / 2 -> 3 / 4 / 3
    # of 8 rows per seed; rotation cut higher on 17 of 24, translation on 11); e.g. DexMV Shadow MuJoCo seed 0 14.1 /
    # 4.2 -> 31.8 / 13.4, DexMV EyeSight MuJoCo seed 1 4.5 / 11.7 -> 31.2 / 31.4, but TACO Shadow PyBullet seed 1 12.2 /
    # 12.8 -> 1.0 / 0.5. Downstream (quickstart.sh's residual +
    # sampling MPC, Shadow, MuJoCo, transfer seeds 0 / 1 / 2, deg / cm): DexMV 5.39 / 0.82 S2, 9.82 / 0.87 S2, 8.82 /
    # 1.22 S2 -> 4.43 / 0.59 S2, 4.14 / 0.84 S3, 10.48 / 1.41 S3; TACO 2.18 / 0.69 S1, 2.55 / 0.85 S1, 1.94 / 0.78 S1 ->
    # 2.30 / 0.70 S1, 2.47 / 0.85 S2, 1.94 / 0.78 S1. Mean errors a little lower (5.12 / 0.87 -> 4.29 / 0.86), but a
    # lower success level on 3 of 6 clips and the same on 3, so transfer stays the default.
    quasi_mass: Literal["transfer", "target"] = "transfer"
    """the quasi simulator's object mass in stage 3: transfer (transfer.pt's identified S: the curriculum's
    identification moves it, DexMV bottle 0.13 kg against the scene's 0.28) | target (the target scene's object mass,
    the inertia scaled with it, damping kept): a better world model (the cut figures above), not a better tracker"""
    lr_S: float = 0.0
    """learning rate of the quasi simulator's parameters S (log-space) to identify them with the residual (seed);
    0 keeps transfer.pt's S: measured on the DexMV clip, 1e-2 made the held-out 10-frame error worse (40 -> 50 deg)"""
    ct_steps: int = 50
    """control-transformation steps per iteration (minibatches of buffer transitions)"""
    ct_batch: int = 256
    """control-transformation minibatch size"""
    ct_lr: float = 1e-3
    """control-transformation RAdam learning rate"""
    ctrl_steps: int = 8
    """control-optimisation Adam steps per iteration in the corrected quasi simulator (seed 256)"""
    ctrl_lr: float = 2e-3
    """control-optimisation learning rate (joint-target units: m, rad)"""
    w_hand: float = 0.1
    """weight of staying near the transferred hand keypoints (per cm^2) against object tracking (per cm^2, 5 deg)"""
    w_penetration: float = 0.01
    """weight of hand-object penetration (per mm^2) in control optimisation"""
    grip: float = 1.0
    """grip of the control transformation: every planned fingertip near the object (GRIP_RADIUS) gets finger PD targets
    that press it into the surface with this many times the object's weight in the target scene once the object stops
    it; 0 = the planned joint angles only (the quasi simulator's contact starts d_c before the surface, the target's at
    it, so a kinematic plan barely touches there; measured in CorrectedSim.grip's docstring)"""
    threads: int = 2
    """CPU cores stage 3 uses: threads for the MuJoCo rollouts (mujoco.rollout) and processes for the world-model fit's
    windows (--fit-batch)"""
    # The cut figures quoted elsewhere in this file were measured at 8 unless said. One row's fitted networks (transfer
    # seed 0, residual seed 0) judged on 4 more draws, rot / trans cut %, at 8 rollouts: TACO Shadow MuJoCo 27 / 35, 18
    # / 29, 20 / 31, 25 / 37 (the default draw's 34 / 38 was the luckiest), DexMV EyeSight MuJoCo 22 / 17, 9 / -7, 5 /
    # 4, -6 / -18; at 24: 25 / 33, 23 / 33, 27 / 36, 22 / 31 and 1 / 3, 6 / -1, 7 / 2, -7 / -13. At 24 (and the refined
    # set too) the part of a DexMV Shadow run outside stage 3 took 68 s in MuJoCo and 126 s in PyBullet, against 41 and
    # 44 at 8 in an earlier session (beside another job both times, but on a day the machine ran stage 3 itself ~1.6x
    # slower; --refined-rollouts). 8 real-clip rows, transfer seed 0, at 8 rollouts: both cuts >= 30 % in 3, 4 and 3 of
    # 8 rows for --seed 0, 1, 2.
    eval_rollouts: int = 24
    """held-out target rollouts (fresh noise around the controls the last iteration sampled) for the world-model
    accuracy figures (the JSON's world_model), 10-frame windows every 5 frames of each. The draw itself moves the cut by
    ~10-30 points at 8 rollouts and ~3 at 24; a row's cut also moves 10-20 points between --seed values (the fit's own
    spread): compare settings over seeds"""
    refined_rollouts: int = 8
    """held-out target rollouts around the refined controls (the JSON's world_model_refined: states the buffer
    never saw, where the control optimisation may exploit the model's errors); a side figure, kept at 8 because
    PyBullet collects its rollouts one by one (see --eval-rollouts for the cost)"""
    eval_length: int = 10
    """held-out transition length in frames (seed: 10-step transitions)"""
    seed_sizes: bool = False
    """use the seed's residual network sizes (SEED_RESIDUAL) instead of --residual.*: ~160x the CPU time of a training
    step (ResidualConfig's notes), so stage 3 takes hours on a CPU"""
    residual: ResidualConfig = field(default_factory=lambda: ResidualConfig())
    """residual physics networks (seed A.2)"""
    control: ControlConfig = field(default_factory=lambda: ControlConfig())
    """control transformation (seed C.3)"""


# ==== TARGET SIMULATORS ====


@dataclass
class Physics:
    """Target-scene settings shared by both simulators (keyword arguments of build_target_sim)."""

    max_timestep: float = 0.002
    object_collision: str = "auto"
    coacd_threshold: float = 0.08
    object_friction: float = 1.0
    impratio: float = 10.0
    object_mass: float | None = None  # None: object_density times the collision geometry's volume
    object_density: float = 400.0
    table_size: float = 1.0
    table_thickness: float = 0.05
    bullet_solver_iterations: int = 50
    start_clearance: float = 0.001


def physics_from_kwargs(**kw) -> Physics:
    names = {f.name for f in fields(Physics)}
    bad = sorted(set(kw) - names)
    if bad:
        raise qt.InputError(f"unknown physics option(s) {bad}; known: {sorted(names)}")
    phys = Physics(**{k: v for k, v in kw.items() if v is not None})
    if phys.object_collision not in COLLISION_METHODS:
        raise qt.InputError(f"object_collision must be one of {COLLISION_METHODS}, got {phys.object_collision!r}")
    if not (phys.max_timestep > 0 and phys.object_density > 0 and phys.impratio > 0
            and (phys.object_mass is None or phys.object_mass > 0)):
        raise qt.InputError("max_timestep, impratio, object_mass and object_density must be positive")
    return phys


COLLISION_METHODS = ("auto", "hull", "coacd")
CONVEX_SHARE = 0.7  # auto: hull when at least this share of the hull's volume is the object's
# CoACD's tree search, smaller than its defaults (150 iterations, 20 nodes, resolution 2,000): on the TACO bin 38 s vs
# 74-110 s, 33 vs 32 parts, 464 vs 457 cm^3
COACD_SEARCH = dict(mcts_iterations=30, mcts_nodes=10, resolution=1000)
COACD_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "quasisim_transfer", "coacd")


def convex_share(mesh: trimesh.Trimesh, n: int = 1500, seed: int = 0) -> float:
    """Share of the convex hull's volume inside the mesh (generalized winding number > 1/2 at random points of the
    hull): ~1 for a convex object, small for a container; works for the open, non-watertight scans."""
    hull = mesh.convex_hull
    rng = np.random.default_rng(seed)
    pts = hull.bounds[0] + rng.random((n, 3)) * hull.extents
    offset = (hull.face_normals * hull.triangles[:, 0]).sum(-1)
    pts = pts[(pts @ hull.face_normals.T <= offset).all(1)]  # inside every face plane of the convex hull
    return float((qt.winding_numbers(np.ascontiguousarray(pts, np.float64),
                                      np.ascontiguousarray(mesh.vertices[mesh.faces], np.float64)) > 0.5).mean())


def _decompose(mesh: trimesh.Trimesh, method: str, threshold: float) -> list[trimesh.Trimesh]:
    if method == "auto":
        method = "hull" if convex_share(mesh) >= CONVEX_SHARE else "coacd"
    if method == "hull":
        return [mesh.convex_hull]
    import coacd  # optional: only this option needs it

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=threshold, seed=0, **COACD_SEARCH)
    return [h for h in (trimesh.Trimesh(v, f).convex_hull for v, f in parts) if h.volume > 1e-9]


def object_collision_parts(vertices: np.ndarray, faces: np.ndarray, method: str, threshold: float = 0.08):
    """Convex pieces (list of (V,3) float64, (F,3) int32) that stand in for the object mesh in collision; auto and
    coacd are cached on disk by mesh, method and threshold (a scan's decomposition takes about a minute).
    auto: one convex hull when the hull is mostly the object itself (share of the hull's volume inside the mesh, by
    winding numbers, >= CONVEX_SHARE), else CoACD. Measured: the mustard bottle has share 0.87 -> hull (CoACD: 2
    parts, 657 vs 699 cm^3, the same replay errors); the TACO bin, an open box held by its wall with the fingers
    inside, 0.13: its hull (1,576 cm^3) fills the cavity the fingers are in and pushes the bin away at frame 0,
    CoACD (threshold 0.08: 33 parts, 464 cm^3, ~40 s once) lets the retargeted grasp hold it (open-loop replay,
    Shadow: translation error 16.0 -> 7.1 cm)."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)
    if method == "hull":
        hulls = [mesh.convex_hull]
    else:
        tag = f"{method}:{threshold}:{CONVEX_SHARE}".encode()
        key = hashlib.sha256(mesh.vertices.tobytes() + mesh.faces.tobytes() + tag).hexdigest()
        path = os.path.join(COACD_CACHE_DIR, f"{key[:32]}.npz")
        if os.path.isfile(path):
            with np.load(path) as z:
                hulls = [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"]) for i in range(int(z["n"]))]
        else:
            hulls = _decompose(mesh, method, threshold)
            os.makedirs(COACD_CACHE_DIR, exist_ok=True)
            tmp = f"{path}.tmp{os.getpid()}.npz"
            np.savez(tmp, n=len(hulls), **{f"v{i}": h.vertices for i, h in enumerate(hulls)},
                     **{f"f{i}": h.faces for i, h in enumerate(hulls)})
            os.replace(tmp, path)
    return [(np.asarray(h.vertices, np.float64), np.asarray(h.faces, np.int32)) for h in hulls]


def build_scene_spec(hand, demo, phys: Physics) -> tuple[mujoco.MjSpec, dict]:
    """MuJoCo description of the whole scene: the hand as loaded, the object (free body, convex collision pieces
    from its mesh, mass phys.object_mass or else density phys.object_density) at its frame-0 pose, a table whose top
    touches the object's lowest point at frame 0, gravity. Both simulators are built from this one description."""
    spec = qt.hand_spec(hand)
    spec.modelname = "target_scene"
    spec.option.gravity = [0.0, 0.0, -9.81]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.impratio = phys.impratio
    fps = float(demo.fps)
    steps = int(np.ceil(1.0 / (fps * phys.max_timestep) - 1e-9))
    spec.option.timestep = 1.0 / (fps * steps)
    info = {"steps_per_frame": steps, "has_object": bool(demo.has_object), "n_parts": 0}
    if demo.has_object:
        parts = object_collision_parts(demo.object_vertices, demo.object_faces, phys.object_collision,
                                       phys.coacd_threshold)
        volume = sum(trimesh.Trimesh(v, f).volume for v, f in parts)
        density = phys.object_density if phys.object_mass is None else phys.object_mass / volume
        p0 = np.asarray(demo.object_pos[0], np.float64)
        q0 = np.asarray(demo.object_quat[0], np.float64)
        body = spec.worldbody.add_body(name="object", pos=p0, quat=q0)
        body.add_freejoint(name="object_free")
        for i, (v, f) in enumerate(parts):
            spec.add_mesh(name=f"object_part{i}", uservert=v.ravel().tolist(), userface=f.ravel().tolist())
            body.add_geom(name=f"object_part{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"object_part{i}",
                          density=density, friction=[phys.object_friction, 0.005, 0.0001], condim=3,
                          rgba=[0.9, 0.6, 0.2, 1.0])
        world_v = demo.object_vertices @ Rotation.from_quat(q0, scalar_first=True).as_matrix().T + p0
        zmin = float(world_v[:, 2].min())
        half = phys.table_size / 2
        spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[half, half, phys.table_thickness / 2],
                                pos=[p0[0], p0[1], zmin - phys.table_thickness / 2],
                                friction=[phys.object_friction, 0.005, 0.0001], rgba=[0.5, 0.45, 0.4, 1.0])
        info.update(n_parts=len(parts), table_top=zmin, object_volume=float(volume))
    spec.worldbody.add_light(name="top", pos=[0, 0, 2.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    return spec, info


class SimDiverged(RuntimeError):
    """The target simulation produced non-finite values."""


REACH_CLEARANCE = 0.002  # m: TargetSim.reach keeps the hand's bodies this far out of what they must not touch


class TargetSim:
    """A realistic simulator of the transfer scene. ctrl (nu,) are the hand's joint position targets (the PD
    targets of its position actuators), held for steps_per_frame physics steps per demo frame."""

    sim = ""

    def __init__(self, hand, demo, spec: mujoco.MjSpec, info: dict, q0, phys: Physics):
        self.hand, self.phys, self.spec = hand, phys, spec
        self.model = spec.compile()
        m = self.model
        self.fps = float(demo.fps)
        self.steps_per_frame = info["steps_per_frame"]
        self.timestep = float(m.opt.timestep)
        self.has_object = info["has_object"]
        self.nu = m.nu
        self.joint_ids = np.array([m.joint(n).id for n in hand.joint_names])
        self.nq_hand = len(self.joint_ids)
        self.hand_qpos_adr = m.jnt_qposadr[self.joint_ids]
        self.site_ids = np.array([m.site(n).id for n in hand.keypoint_sites])
        self.object_body = m.body("object").id if self.has_object else -1
        self.object_qpos_adr = int(m.jnt_qposadr[m.joint("object_free").id]) if self.has_object else -1
        self.object_geoms = np.flatnonzero(m.geom_bodyid == self.object_body) if self.has_object else np.zeros(0, int)
        self.object_mass = float(m.body_mass[self.object_body]) if self.has_object else 0.0
        self.table_top = float(m.geom("table").size[2] + m.geom("table").pos[2]) if self.has_object else None  # m
        hand_bodies = np.unique(m.jnt_bodyid[self.joint_ids])
        root = hand_bodies[0]
        while m.body_parentid[root] != 0:
            root = m.body_parentid[root]
        self.hand_root_body = int(root)
        self.hand_body_mask = np.zeros(m.nbody, bool)
        for b in range(m.nbody):
            c = b
            while c > 0 and c != root:
                c = m.body_parentid[c]
            self.hand_body_mask[b] = c == root
        self.q0 = np.zeros(self.nq_hand) if q0 is None else np.asarray(q0, np.float64).copy()
        if self.q0.shape != (self.nq_hand,):
            raise qt.InputError(f"q0 has shape {self.q0.shape}, the hand has {self.nq_hand} joints")
        self.start_penetration_mm = (0.0, 0.0)
        if self.has_object and phys.start_clearance >= 0:
            self.q0, self.start_penetration_mm = self._separated(self.q0, phys.start_clearance)
        self._points = None

    def _separated(self, q: np.ndarray, clearance: float, iters: int = 60) -> tuple[np.ndarray, tuple]:
        """The hand's start pose moved out of the object: a recorded grasp interpenetrates the object (the human's
        skin is soft, the robot's links are thicker), and MuJoCo would resolve that by kicking the object away at the
        first step. Damped least squares on the hand-object contact Jacobians, joint limits held; the object stays
        at the demo's frame-0 pose. Returns the pose and the deepest penetration before and after (mm)."""
        m, d = self.model, mujoco.MjData(self.model)
        lo, hi = self.hand.joint_range[:, 0], self.hand.joint_range[:, 1]
        first, obstacles = 0.0, set(self.object_geoms.tolist())
        # the least-change step moves the fingers before the whole hand (root columns weighted down), and no joint
        # more than 2 mm / 0.02 rad per iteration: many contact rows make the step ill-conditioned
        weight = np.where(np.arange(len(q)) < 6, 0.1, 1.0)
        max_step = self._max_step(0.002, 0.02)
        for it in range(iters + 1):
            d.qpos[self.hand_qpos_adr] = q
            mujoco.mj_forward(m, d)
            rows, gaps = self._contact_rows(d, clearance, obstacles)
            depth = max(1000.0 * (max(gaps, default=clearance) - clearance), 0.0)
            first = depth if it == 0 else first
            if not rows or it == iters:
                break
            J, e = np.asarray(rows) * weight, np.asarray(gaps)
            dq = weight * (J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(len(e)), e))
            q = np.clip(q + dq * min(1.0, float(np.min(max_step / (np.abs(dq) + 1e-12)))), lo, hi)
        return q, (first, depth)

    def _max_step(self, slide: float, hinge: float) -> np.ndarray:
        return np.where(self.model.jnt_type[self.joint_ids] == mujoco.mjtJoint.mjJNT_SLIDE, slide, hinge)

    def _contact_rows(self, d: mujoco.MjData, clearance: float, obstacles: set, exempt: set = frozenset()):
        """For each contact of a hand body (not in exempt) with a geom in obstacles closer than clearance: the row
        (nq_hand,) of the body's velocity along the normal away from the obstacle, and the gap still to open."""
        m, jac = self.model, np.zeros((3, self.model.nv))
        dof = m.jnt_dofadr[self.joint_ids]
        rows, gaps = [], []
        for c in d.contact[:d.ncon]:
            if c.dist >= clearance:
                continue
            for hand_geom, other, sign in ((c.geom2, c.geom1, 1.0), (c.geom1, c.geom2, -1.0)):
                body = m.geom_bodyid[hand_geom]  # the normal points geom1 -> geom2
                if self.hand_body_mask[body] and other in obstacles and body not in exempt:
                    mujoco.mj_jac(m, d, jac, None, c.pos, body)
                    rows.append(sign * c.frame[:3] @ jac[:, dof])
                    gaps.append(clearance - c.dist)
        return rows, gaps

    def reach(self, q: np.ndarray, obj_pos, obj_quat, sites, targets: np.ndarray, press_bodies: set = frozenset(),
              iters: int = 150, fixed_root: bool = False) -> tuple[np.ndarray, dict]:
        """A hand pose near q whose sites reach targets (K, 3) with no hand body inside the object (press_bodies
        excepted: the fingertips meant to press into it) or the table, the object held at the given pose in a
        planning copy of the scene (the simulation itself is not touched). Damped least squares on the site errors
        and the violated contacts, joint limits and couplings held (fixed_root: the root too, only the fingers
        move). Returns q and the remaining site errors (mm) and deepest penetration (mm).
        Measured on b22's DexMV transfers x start heights 3 and 6 cm: converges (site errors 0 mm, no penetration)
        in 6 of 6 when it first reaches through the object and then out of it (synthesize_grasp's kinematic_first),
        against 7 of 12 reaching around it directly."""
        m, d = self.model, mujoco.MjData(self.model)
        lo, hi = self.hand.joint_range[:, 0], self.hand.joint_range[:, 1]
        driven = np.ones(len(q), bool)  # coupled joints follow their drivers (project_qpos), so they take no step
        driven[[c[0] for c in qt._hand_info(self.hand.spec_xml)["couplings"]]] = False
        if fixed_root:
            driven[:6] = False
        object_geoms, table = set(self.object_geoms.tolist()), {m.geom("table").id}
        damping = np.diag(self._max_step(0.02, 1e-3) ** 2 + 1e-6)  # Tikhonov: slides per m, hinges per rad
        max_step = self._max_step(0.003, 0.03)
        jac = np.zeros((3, m.nv))
        dof = m.jnt_dofadr[self.joint_ids]
        a = self.object_qpos_adr
        q = np.asarray(q, np.float64).copy()
        for it in range(iters + 1):
            d.qpos[self.hand_qpos_adr] = q
            d.qpos[a:a + 3], d.qpos[a + 3:a + 7] = obj_pos, obj_quat
            mujoco.mj_forward(m, d)
            rows, err = [], []
            for s, target in zip(sites, targets, strict=True):
                mujoco.mj_jacSite(m, d, jac, None, s)
                rows.extend(jac[:, dof])
                err.extend(target - d.site_xpos[s])
            site_err = np.linalg.norm(np.reshape(err, (-1, 3)), axis=1)
            obj_rows, obj_gaps = self._contact_rows(d, REACH_CLEARANCE, object_geoms, press_bodies)
            table_rows, table_gaps = self._contact_rows(d, REACH_CLEARANCE, table, set())
            cr, cg = obj_rows + table_rows, obj_gaps + table_gaps
            if it == iters:
                break
            # contact rows weigh 3x a site's: a pose that reaches but interpenetrates is worse than one 1 cm short
            J = np.asarray(rows + [3.0 * r for r in cr]) * driven
            e = np.asarray(err + [3.0 * g for g in cg])
            dq = np.linalg.solve(J.T @ J + damping, J.T @ e)
            q = q + dq * min(1.0, float(np.min(max_step / (np.abs(dq) + 1e-12))))
            q = qt.project_qpos(self.hand, torch.as_tensor(np.clip(q, lo, hi))).numpy()
        depth = max(max(cg, default=REACH_CLEARANCE) - REACH_CLEARANCE, 0.0)
        return q, dict(site_err_mm=(1000 * site_err).round(1).tolist(), penetration_mm=1000 * depth)

    # shared helpers -----------------------------------------------------------------------------------------------
    def _check(self, *arrays):
        for a in arrays:
            if not np.all(np.isfinite(a)):
                raise SimDiverged(f"{self.sim} simulation diverged (non-finite state)")

    def surface_points(self) -> np.ndarray:
        """Robot hand surface points in world (the H-hands sample, moved with the bodies), for Chamfer distance."""
        if self._points is None:
            body, local = qt.sample_surface_points(self.hand, 1000)
            self._points = (np.asarray(body, int), np.asarray(local, np.float64))
        body, local = self._points
        pos, rot = self.body_poses()
        return np.einsum("pij,pj->pi", rot[body], local) + pos[body]

    def export_scene(self, out_dir: str) -> str:
        return export_scene(self.spec, out_dir)


class MujocoSim(TargetSim):
    sim = "mujoco"

    def __init__(self, *a):
        super().__init__(*a)
        self.data = mujoco.MjData(self.model)
        self.reset()

    def reset(self):
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.hand_qpos_adr] = self.q0
        mujoco.mj_forward(m, d)
        d.ctrl[:] = d.actuator_length  # start at rest: targets = current actuator lengths
        self.qpos0, self.qvel0 = d.qpos.copy(), d.qvel.copy()

    def step_frame(self, ctrl) -> None:
        d = self.data
        d.ctrl[:] = ctrl
        for _ in range(self.steps_per_frame):
            mujoco.mj_step(self.model, d)
        self._check(d.qpos, d.qvel)

    def object_pose(self):
        if not self.has_object:
            return None
        a = self.object_qpos_adr
        return self.data.qpos[a:a + 3].copy(), self.data.qpos[a + 3:a + 7].copy()

    def object_velocity(self):
        """World linear velocity of the mesh-frame origin and world angular velocity of the object."""
        a, va = self.object_qpos_adr, self.model.jnt_dofadr[self.model.body_jntadr[self.object_body]]
        R = Rotation.from_quat(self.data.qpos[a + 3:a + 7], scalar_first=True).as_matrix()
        return self.data.qvel[va:va + 3].copy(), R @ self.data.qvel[va + 3:va + 6]

    def hand_qpos(self) -> np.ndarray:
        return self.data.qpos[self.hand_qpos_adr].copy()

    def keypoints(self) -> np.ndarray:
        return self.data.site_xpos[self.site_ids].copy()

    def body_poses(self):
        return self.data.xpos.copy(), self.data.xmat.reshape(-1, 3, 3).copy()

    def penetration_mm(self) -> float:
        """Deepest hand-object interpenetration among the current contacts (mm; 0 when none)."""
        d, m = self.data, self.model
        worst = 0.0
        for c in d.contact[:d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (b1 == self.object_body and self.hand_body_mask[b2]) or (b2 == self.object_body and
                                                                        self.hand_body_mask[b1]):
                worst = max(worst, -1000.0 * c.dist)
        return worst

    def get_state(self):
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        s = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, s, spec)
        return s

    def set_state(self, state) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, np.float64), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)


# ---- URDF export of a compiled MjModel subtree (the PyBullet side of the same description) ----


def _tf(pos, quat_wxyz) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(np.asarray(quat_wxyz, np.float64), scalar_first=True).as_matrix()
    t[:3, 3] = pos
    return t


def _origin(t: np.ndarray) -> str:
    with warnings.catch_warnings():  # gimbal lock only makes the angles non-unique, the rotation stays exact
        warnings.simplefilter("ignore")
        rpy = Rotation.from_matrix(t[:3, :3]).as_euler("xyz")  # URDF rpy = fixed-axis x, y, z
    return '<origin xyz="{:.9g} {:.9g} {:.9g}" rpy="{:.9g} {:.9g} {:.9g}"/>'.format(*t[:3, 3], *rpy)


def _geom_urdf(m: mujoco.MjModel, g: int, shift: np.ndarray, mesh_dir: str, tag: str) -> list[str]:
    """URDF <collision> elements for one MuJoCo geom (a capsule becomes a cylinder plus two spheres)."""
    t = np.linalg.inv(shift) @ _tf(m.geom_pos[g], m.geom_quat[g])
    s = m.geom_size[g]
    typ = mujoco.mjtGeom(int(m.geom_type[g]))
    G = mujoco.mjtGeom
    out = []

    def el(tt, shape):
        out.append(f"<collision>{_origin(tt)}<geometry>{shape}</geometry></collision>")

    if typ == G.mjGEOM_SPHERE:
        el(t, f'<sphere radius="{s[0]:.9g}"/>')
    elif typ == G.mjGEOM_ELLIPSOID:
        el(t, f'<sphere radius="{s.max():.9g}"/>')
    elif typ == G.mjGEOM_BOX:
        el(t, '<box size="{:.9g} {:.9g} {:.9g}"/>'.format(*(2 * s)))
    elif typ in (G.mjGEOM_CAPSULE, G.mjGEOM_CYLINDER):
        el(t, f'<cylinder radius="{s[0]:.9g}" length="{2 * s[1]:.9g}"/>')
        if typ == G.mjGEOM_CAPSULE:
            for z in (-s[1], s[1]):
                el(t @ _tf([0, 0, z], [1, 0, 0, 0]), f'<sphere radius="{s[0]:.9g}"/>')
    elif typ == G.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        f = m.mesh_face[m.mesh_faceadr[mid]:m.mesh_faceadr[mid] + m.mesh_facenum[mid]]
        path = os.path.join(mesh_dir, f"{tag}_g{g}.obj")
        trimesh.Trimesh(v, f, process=False).export(path)
        el(t, f'<mesh filename="{path}"/>')
    # planes, heightfields and SDFs have no URDF counterpart in a movable link; the hands use none of them
    return out


def mjcf_to_urdf(m: mujoco.MjModel, root: int, mesh_dir: str, name: str) -> tuple[str, dict]:
    """URDF text of the body subtree at `root` of a compiled MjModel. Bodies with several joints become chains of
    near-massless links (MuJoCo applies a body's joints in sequence in the moving frame, as a URDF chain does).
    The root body's joints are kept (a fixed-base URDF, e.g. the hand's six virtual root joints); a root with a free
    joint becomes a floating base. Returns (urdf, info) with each body's link name and link-from-body offset."""
    links, joints = [], []
    body_link, body_shift = {}, {}
    J = mujoco.mjtJoint

    def inertial(b, shift, dummy=False):
        if dummy:
            return '<inertial><mass value="1e-5"/><inertia ixx="1e-9" iyy="1e-9" izz="1e-9" ixy="0" ixz="0" iyz="0"/>' \
                   '</inertial>'
        t = np.linalg.inv(shift) @ _tf(m.body_ipos[b], m.body_iquat[b])
        inertia = m.body_inertia[b].copy()
        # MuJoCo's joint armature has no PyBullet counterpart; adding it to all three principal moments keeps
        # the tensor physical and gives each hinge about the same effective inertia
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            if m.jnt_type[j] == J.mjJNT_HINGE:
                inertia += m.dof_armature[m.jnt_dofadr[j]]
        mass = max(m.body_mass[b], 1e-5)
        inertia = np.maximum(inertia, 1e-9)
        return (f'<inertial>{_origin(t)}<mass value="{mass:.9g}"/><inertia ixx="{inertia[0]:.9g}" '
                f'iyy="{inertia[1]:.9g}" izz="{inertia[2]:.9g}" ixy="0" ixz="0" iyz="0"/></inertial>')

    def add_link(lname, body=None, shift=None, dummy=False):
        shift = np.eye(4) if shift is None else shift
        parts = [f'<link name="{lname}">']
        if body is not None:
            parts.append(inertial(body, shift, dummy))
            if not dummy:
                for g in range(m.body_geomadr[body], m.body_geomadr[body] + m.body_geomnum[body]):
                    if m.geom_contype[g] or m.geom_conaffinity[g]:
                        parts += _geom_urdf(m, g, shift, mesh_dir, name)
        parts.append("</link>")
        links.append("".join(parts))

    def visit(b, parent_link, parent_shift):
        bname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
        t_parent = np.linalg.inv(parent_shift) @ _tf(m.body_pos[b], m.body_quat[b])
        jids = [j for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
                if m.jnt_type[j] != J.mjJNT_FREE]
        prev_link, t_prev = parent_link, t_parent
        shift = np.eye(4)
        if not jids:
            joints.append(f'<joint name="{bname}_fixed" type="fixed"><parent link="{prev_link}"/>'
                          f'<child link="{bname}"/>{_origin(t_prev)}</joint>')
        for k, j in enumerate(jids):
            if m.qpos0[m.jnt_qposadr[j]] != 0:
                raise qt.InputError(f"joint {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)} has a nonzero ref")
            jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            shift = _tf(m.jnt_pos[j], [1, 0, 0, 0])
            last = k == len(jids) - 1
            child = bname if last else f"{bname}__{jname}"
            typ = "prismatic" if m.jnt_type[j] == J.mjJNT_SLIDE else "revolute"
            lim = m.jnt_range[j] if m.jnt_limited[j] else np.array([-1e3, 1e3])
            joints.append(f'<joint name="{jname}" type="{typ}"><parent link="{prev_link}"/><child link="{child}"/>'
                          f'{_origin(t_prev @ shift)}<axis xyz="{m.jnt_axis[j][0]:.9g} {m.jnt_axis[j][1]:.9g} '
                          f'{m.jnt_axis[j][2]:.9g}"/><limit lower="{lim[0]:.9g}" upper="{lim[1]:.9g}" '
                          f'effort="1e6" velocity="1e3"/><dynamics damping="0" friction="0"/></joint>')
            if not last:
                add_link(child, b, dummy=True)
                t_prev = np.linalg.inv(shift)  # next joint's anchor is again given in the body frame
            prev_link = child
        add_link(bname, b, shift)
        body_link[b], body_shift[b] = bname, shift
        for c in range(m.nbody):
            if c != b and m.body_parentid[c] == b:
                visit(c, bname, shift)

    free_root = m.body_jntnum[root] > 0 and m.jnt_type[m.body_jntadr[root]] == J.mjJNT_FREE
    if free_root:  # floating base: the link frame is the body frame, pose set at load time
        rname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, root)
        add_link(rname, root)
        body_link[root], body_shift[root] = rname, np.eye(4)
        for c in range(m.nbody):
            if c != root and m.body_parentid[c] == root:
                visit(c, rname, np.eye(4))
    else:
        add_link("base")
        links[-1] = '<link name="base"><inertial><mass value="0"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ' \
                    'ixz="0" iyz="0"/></inertial></link>'
        visit(root, "base", np.eye(4))
    urdf = f'<?xml version="1.0"?>\n<robot name="{name}">\n' + "\n".join(links + joints) + "\n</robot>\n"
    return urdf, {"body_link": body_link, "body_shift": body_shift}


class BulletSim(TargetSim):
    """PyBullet twin of the MuJoCo scene. The hand's position actuators are reproduced exactly as MuJoCo defines
    them (force = gain*ctrl + bias0 + bias1*length + bias2*velocity, clamped to forcerange, mapped to joint torques
    through the actuator moment) and applied as joint torques each physics step, with the joints' passive damping.
    Built from a URDF generated from the compiled MjModel (mjcf_to_urdf; capsules = cylinder + 2 spheres, meshes
    as OBJ): keypoints and body frames agree with MuJoCo to 1e-6 m at random poses (tests). Not reproduced:
    MuJoCo's armature (added to the link inertia instead), tendon couplings (Shadow's distal joints follow J1 only
    in MuJoCo), hand self-collision, soft-contact parameters."""

    sim = "pybullet"

    def __init__(self, *a):
        super().__init__(*a)
        m = self.model
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        self.hand_dofs = m.jnt_dofadr[self.joint_ids]
        moment = np.zeros((m.nu, m.nv))
        mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        self.moment = moment[:, self.hand_dofs]
        if np.abs(np.delete(moment, self.hand_dofs, axis=1)).max(initial=0) > 0:
            raise qt.InputError("an actuator of the hand drives something other than the hand's joints")
        self.gain, self.bias = m.actuator_gainprm[:, 0].copy(), m.actuator_biasprm[:, :3].copy()
        self.ctrl_lo = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 0], -np.inf)
        self.ctrl_hi = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], np.inf)
        self.frc_lo = np.where(m.actuator_forcelimited, m.actuator_forcerange[:, 0], -np.inf)
        self.frc_hi = np.where(m.actuator_forcelimited, m.actuator_forcerange[:, 1], np.inf)
        self.damping = m.dof_damping[self.hand_dofs].copy()
        self.stiffness = m.jnt_stiffness[self.joint_ids].copy()
        self.springref = m.qpos_spring[self.hand_qpos_adr].copy()

        self._tmp = tempfile.mkdtemp(prefix="bullet_scene_")
        self.client = pb.connect(pb.DIRECT)
        self._finalizer = weakref.finalize(self, _close_bullet, self.client, self._tmp)
        for part in ("hand", "object"):
            if part == "hand" or self.has_object:
                root = self.hand_root_body if part == "hand" else self.object_body
                urdf, info = mjcf_to_urdf(m, root, self._tmp, part)
                with open(os.path.join(self._tmp, f"{part}.urdf"), "w") as f:
                    f.write(urdf)
                if part == "hand":
                    self.body_shift, hand_links = info["body_shift"], info["body_link"]
        self._load_world()
        names = {}
        for i in range(pb.getNumJoints(self.hand_id, physicsClientId=self.client)):
            ji = pb.getJointInfo(self.hand_id, i, physicsClientId=self.client)
            names[ji[1].decode()] = i
            names["link:" + ji[12].decode()] = i
        self.bullet_joints = [names[n] for n in self.hand.joint_names]
        self.link_of_body = {b: names.get("link:" + ln, -1) for b, ln in hand_links.items()}
        self.site_link = [self.link_of_body[m.site_bodyid[s]] for s in self.site_ids]
        self.site_local = np.array([(np.linalg.inv(self.body_shift[m.site_bodyid[s]]) @ np.r_[m.site_pos[s], 1.0])[:3]
                                    for s in self.site_ids])
        self._configure_world()

    def _load_world(self):
        """(Re)create the world from the URDF files; a fresh world makes every rollout from reset() identical
        (PyBullet's restoreState keeps contact caches, which changes later steps slightly)."""
        c, m = self.client, self.model
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(self.timestep, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=self.phys.bullet_solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        self.hand_id = pb.loadURDF(os.path.join(self._tmp, "hand.urdf"), useFixedBase=True,
                                   flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        self.object_id = self.table_id = -1
        if self.has_object:
            a = self.object_qpos_adr
            pos, quat = m.qpos0[a:a + 3], m.qpos0[a + 3:a + 7]
            self.object_id = pb.loadURDF(os.path.join(self._tmp, "object.urdf"), pos.tolist(),
                                         [*quat[1:], quat[0]], flags=pb.URDF_USE_INERTIA_FROM_FILE,
                                         physicsClientId=c)
            tg = m.geom("table").id
            shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=m.geom_size[tg].tolist(), physicsClientId=c)
            self.table_id = pb.createMultiBody(0, shape, basePosition=m.geom_pos[tg].tolist(), physicsClientId=c)

    def _configure_world(self):
        c, m = self.client, self.model
        for i in range(-1, pb.getNumJoints(self.hand_id, physicsClientId=c)):
            pb.changeDynamics(self.hand_id, i, linearDamping=0, angularDamping=0, physicsClientId=c)
        for b, li in self.link_of_body.items():  # per-link friction from the MuJoCo geoms
            gs = range(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])
            fr = [m.geom_friction[g][0] for g in gs if m.geom_contype[g] or m.geom_conaffinity[g]]
            if fr:
                pb.changeDynamics(self.hand_id, li, lateralFriction=float(max(fr)), physicsClientId=c)
        if self.has_object:
            pb.changeDynamics(self.object_id, -1, linearDamping=0, angularDamping=0,
                              lateralFriction=self.phys.object_friction, physicsClientId=c)
            pb.changeDynamics(self.table_id, -1, lateralFriction=self.phys.object_friction, physicsClientId=c)
        # free the default velocity motors so only our PD torques drive the joints
        pb.setJointMotorControlArray(self.hand_id, self.bullet_joints, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * self.nq_hand, physicsClientId=c)
        for j, q in zip(self.bullet_joints, self.q0, strict=True):
            pb.resetJointState(self.hand_id, j, float(q), 0.0, physicsClientId=c)
        self.ctrl = np.clip(self.moment @ self.q0, self.ctrl_lo, self.ctrl_hi)

    def reset(self):
        self._load_world()
        self._configure_world()

    def _joint_states(self):
        st = pb.getJointStates(self.hand_id, self.bullet_joints, physicsClientId=self.client)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def step_frame(self, ctrl) -> None:
        c = self.client
        self.ctrl = np.clip(np.asarray(ctrl, np.float64), self.ctrl_lo, self.ctrl_hi)
        for _ in range(self.steps_per_frame):
            q, qd = self._joint_states()
            force = self.gain * self.ctrl + self.bias[:, 0] + self.bias[:, 1] * (self.moment @ q) \
                + self.bias[:, 2] * (self.moment @ qd)
            tau = self.moment.T @ np.clip(force, self.frc_lo, self.frc_hi) - self.damping * qd \
                - self.stiffness * (q - self.springref)
            pb.setJointMotorControlArray(self.hand_id, self.bullet_joints, pb.TORQUE_CONTROL, forces=tau.tolist(),
                                         physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
        self._check(*self._joint_states())

    def object_pose(self):
        """Pose of the object's mesh frame (PyBullet reports the base's centre-of-mass frame)."""
        if not self.has_object:
            return None
        c = self.client
        pos, q = pb.getBasePositionAndOrientation(self.object_id, physicsClientId=c)
        self._check(pos, q)
        ipos, iorn = pb.getDynamicsInfo(self.object_id, -1, physicsClientId=c)[3:5]
        pos, q = pb.multiplyTransforms(pos, q, *pb.invertTransform(ipos, iorn))
        return np.array(pos), np.array([q[3], q[0], q[1], q[2]])

    def object_velocity(self):
        c = self.client
        v, w = pb.getBaseVelocity(self.object_id, physicsClientId=c)
        com = np.array(pb.getBasePositionAndOrientation(self.object_id, physicsClientId=c)[0])
        v, w = np.array(v), np.array(w)
        return v + np.cross(w, self.object_pose()[0] - com), w

    def hand_qpos(self) -> np.ndarray:
        return self._joint_states()[0]

    def _link_frames(self, links):
        st = pb.getLinkStates(self.hand_id, links, computeForwardKinematics=True, physicsClientId=self.client)
        pos = np.array([s[4] for s in st])
        rot = np.array([np.array(pb.getMatrixFromQuaternion(s[5])).reshape(3, 3) for s in st])
        return pos, rot

    def keypoints(self) -> np.ndarray:
        pos, rot = self._link_frames(self.site_link)
        return np.einsum("kij,kj->ki", rot, self.site_local) + pos

    def body_poses(self):
        """World pose of every MuJoCo body of the hand (MuJoCo body frames), so body-frame points move alike."""
        m = self.model
        pos, rot = np.zeros((m.nbody, 3)), np.tile(np.eye(3), (m.nbody, 1, 1))
        bodies = [b for b, li in self.link_of_body.items() if li >= 0]
        lp, lr = self._link_frames([self.link_of_body[b] for b in bodies])
        for k, b in enumerate(bodies):
            s = self.body_shift[b]
            rot[b] = lr[k] @ s[:3, :3].T
            pos[b] = lp[k] - rot[b] @ s[:3, 3]
        return pos, rot

    def penetration_mm(self) -> float:
        if not self.has_object:
            return 0.0
        cps = pb.getContactPoints(self.hand_id, self.object_id, physicsClientId=self.client)
        return max([0.0] + [-1000.0 * cp[8] for cp in cps])

    def get_state(self):
        return pb.saveState(physicsClientId=self.client), self.ctrl.copy()

    def set_state(self, state) -> None:
        pb.restoreState(state[0], physicsClientId=self.client)
        self.ctrl = state[1].copy()

    def close(self):
        self._finalizer()


def _close_bullet(client, tmp):
    if pb.isConnected(physicsClientId=client):
        pb.disconnect(physicsClientId=client)
    shutil.rmtree(tmp, ignore_errors=True)


def scene_physics(transfer: dict, args: dict | None = None) -> dict:
    """build_target_sim's physics keywords for a transfer: the target-simulator fields of residual_train Args (a
    residual.pt's `args`, or this script's), the object's density the transfer's --object-density, so
    residual_train.py and mpc_track.py simulate the same scene."""
    args = args or {}
    phys = {k: args[k] for k in ("max_timestep", "object_collision", "coacd_threshold", "object_friction",
                                 "impratio", "start_clearance", "object_mass") if args.get(k) is not None}
    phys["object_density"] = float(transfer["args"].get("object_density", Physics.object_density))
    return phys


def build_target_sim(hand, demo, sim: str = "mujoco", q0: np.ndarray | None = None, **physics) -> TargetSim:
    """The realistic simulator of a demo's scene with `hand` starting at joint positions q0 (DESIGN.md §6)."""
    if sim not in SIMS:
        raise qt.InputError(f"--sim must be one of {SIMS}, got {sim!r}")
    phys = physics_from_kwargs(**physics)
    spec, info = build_scene_spec(hand, demo, phys)
    cls = MujocoSim if sim == "mujoco" else BulletSim
    return cls(hand, demo, spec, info, q0, phys)


def export_scene(spec: mujoco.MjSpec, out_dir: str) -> str:
    """Write out_dir/scene.xml that plain MuJoCo loads: every mesh (files the hand referenced, and meshes given
    by vertices) is written beside it as its own file."""
    os.makedirs(out_dir, exist_ok=True)
    s = spec.copy()
    base = s.modelfiledir or os.getcwd()
    meshdir = s.meshdir if os.path.isabs(s.meshdir or "") else os.path.join(base, s.meshdir or "")
    for mesh in s.meshes:
        name = f"{mesh.name or 'mesh'}_{mesh.id}"
        if mesh.file:
            src = mesh.file if os.path.isabs(mesh.file) else os.path.join(meshdir, mesh.file)
            dst = name + os.path.splitext(src)[1]
            shutil.copyfile(src, os.path.join(out_dir, dst))
        else:
            v = np.asarray(mesh.uservert).reshape(-1, 3)
            f = np.asarray(mesh.userface).reshape(-1, 3)
            dst = name + ".obj"
            trimesh.Trimesh(v, f, process=False).export(os.path.join(out_dir, dst))
            mesh.uservert, mesh.userface = [], []
        mesh.file = dst
    texdir = s.texturedir if os.path.isabs(s.texturedir or "") else os.path.join(base, s.texturedir or "")
    for tex in s.textures:
        if tex.file:
            src = tex.file if os.path.isabs(tex.file) else os.path.join(texdir, tex.file)
            dst = f"tex_{tex.id}_{os.path.basename(src)}"
            shutil.copyfile(src, os.path.join(out_dir, dst))
            tex.file = dst
    s.meshdir, s.texturedir = "", ""
    written = [x.file for x in list(s.meshes) + list(s.textures) if x.file]
    s.assets = {f: open(os.path.join(out_dir, f), "rb").read() for f in written}  # to_xml compiles the spec
    path = os.path.join(out_dir, "scene.xml")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(s.to_xml())
    os.replace(tmp, path)
    return path


# ==== GRASP SYNTHESIS (a recorded grasp the target scene cannot hold) ====

# a video-estimated grasp can put fingers inside the table (DexMV 50:110: under the lying bottle, 5-11 mm above the
# table top, where a robot fingertip of ~1 cm radius cannot be); the target simulator then stops them on the
# object's upper half and nothing lifts it (mpc_track --grasp auto notices it from an open-loop replay)
GRASP_TIP_RADIUS = 0.010  # m: a robot fingertip's radius, roughly (Shadow, EyeSight)
GRASP_LIFT = 0.01  # m: the demo object has been lifted once it is this far above its start
GRASP_APPROACH = 0.025  # m: the open hand's fingertips this far outside their grasp points before closing
# m: the hand first rises this far above its approach pose, clear of the object's top. Lower keeps it nearer the
# person's approach, but at 0.04 none of DexMV 50:110's 64 Shadow candidates raised the bottle by mpc_track's
# --grasp-lifted share of the demo's rise (highest 1.4 cm; at 0.08: 9 of 64, up to 31.5 cm). Tried in session 28, not
# kept (DexMV 50:110 Shadow, sampling MPC seed 0, transfer seeds 0 / 1 / 2, MPJPE mm; this plan 57.1 / 46.6 / 56.7,
# S3 on all three): the hand starting 3 cm above its approach pose instead, 43.7 / 78.5 / 84.0 (on seeds 1 and 2
# only 1 of 64 candidates lifts the bottle), and starting 3 cm further out along the grasp normals, 41.4 / 42.8 /
# 70.4 (seed 2 loses the bottle)
GRASP_HOVER = 0.08
GRASP_FRAMES = 11  # frames the plan needs before the lift: rise 3, move over the object >= 1, descend 4, close 3


def demo_lift_frame(demo) -> int | None:
    """First frame at which the demo's object is GRASP_LIFT above its start (None: never lifted)."""
    up = np.flatnonzero(np.asarray(demo.object_pos)[:, 2] - demo.object_pos[0][2] > GRASP_LIFT)
    return int(up[0]) if len(up) else None


def smoothed_motion(pos: np.ndarray, quat: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """An object trajectory (T, 3), (T, 4 wxyz) low-passed with a Gaussian of sigma frames (quaternions sign-aligned
    along the trajectory, filtered and renormalised; fine for the few degrees per frame of estimation jitter); sigma
    0: unchanged. Why: a video estimate jitters (DexMV's bottle, resting before the lift: 5-10 mm and 0.5-8 deg per
    frame), and a hand carrying the object rigidly along it shakes its own grasp loose."""
    if sigma <= 0:
        return pos, quat
    flip = np.concatenate([[1.0], np.cumprod(np.sign(np.sum(quat[1:] * quat[:-1], -1) + 1e-12))])
    q = scipy.ndimage.gaussian_filter1d(quat * flip[:, None], sigma, axis=0, mode="nearest")
    return scipy.ndimage.gaussian_filter1d(pos, sigma, axis=0, mode="nearest"), \
        q / np.linalg.norm(q, axis=-1, keepdims=True)


def synthesize_grasp(sim: TargetSim, hand, demo, q_plan: np.ndarray, touch: np.ndarray, press: float = 0.01,
                     opposition: float = 0.3, start_raise: float = 0.03, kinematic_first: bool = False,
                     fingers_close: tuple[bool, ...] = (False,), seed: int = 0, carry_sigma: float = 2.0
                     ) -> list[tuple[np.ndarray, dict]]:
    """Hand trajectories (T, nq), one (with what was planned) per entry of `fingers_close`, that grasp the object
    where the target scene allows and carry it along the demo's object motion. In the frame before the lift: each
    fingertip that touches in the demo (touch (T, F), the hand's tip sites in order) goes to the nearest surface
    point whose fingertip would clear the table, the thumb's traded for opposing the fingers (`opposition` m per
    unit of 1 + n_thumb . n_fingers), and fingers that would press from above are left out; the grasp pose puts them
    `press` inside the surface (the PD servos then squeeze), found with TargetSim.reach from the planned pose raised
    by `start_raise` (kinematic_first: reached through the object first, then out of it), so that no other link is
    in the object or the table; the grasp is reached from the open pose (fingertips GRASP_APPROACH outside their
    points), or, where `fingers_close` is True, the open pose is the grasp with only the fingers opened, so that
    closing it moves no root joint. Plan: the planned hand rises straight up, moves to GRASP_HOVER above its open
    approach pose, descends to it, closes, and from the lift on its root moves with the demo's object (fingers
    held), its motion low-passed with a Gaussian of carry_sigma frames (smoothed_motion). Planning only: the object
    moves in simulation through contact alone. Both closings share the grasp pose, reached once.
    Why (DexMV 50:110): the recorded grasp puts the thumb on top of the lying bottle and the fingers under it, i.e.
    inside the table it rests on; replayed in MuJoCo every hand contact is on the bottle's upper half (1.3-2.7 cm
    above its centre), pressing down with 2-27 N, and the transferred plan cannot lift it, with or without grip.
    Measured with mpc_track (DexMV Shadow, 3 transfer x 3 MPC seeds, session 16): aimed at the demo's bottle at
    the grasp frame (drifted 0.8 cm sideways, 0.4 cm up from where the scene rests it) S3 in 3 of 9 runs, at the
    resting pose 4 of 9, carried along the estimate's jitter (5-10 mm, up to 8 deg per frame) the grasp shakes
    loose, along its smoothed motion (carry_sigma 2) 6 of 9, and at the scene's impratio 10 instead of 1, 9 of 9
    (7.8 deg / 1.03 cm). The weak part is executing the grasp: the PD-driven hand follows the plan to 1.5-4 cm at
    the fingertips. Not kept: re-aiming at the bottle's pose in a first replay, and learning-control of the
    approach's lag (root 25 -> 7 mm): neither lifted in more candidates."""
    t_lift = demo_lift_frame(demo)
    if t_lift is None or t_lift - 1 < GRASP_FRAMES:
        raise qt.InputError(f"grasp synthesis needs the demo to lift its object after frame {GRASP_FRAMES} "
                            f"(lift frame: {t_lift})")
    tg = t_lift - 1
    m, table_top = sim.model, sim.table_top
    pos, quat = np.asarray(demo.object_pos, np.float64), np.asarray(demo.object_quat, np.float64)
    # the grasp goes where the object rests in the scene, at its frame-0 pose until the hand touches it: the demo's
    # estimated pose drifts before the lift (DexMV: 0.8 cm sideways and 0.4 cm up by the grasp frame), and grasps
    # aimed there closed on a bottle that was not there
    pos_g, quat_g = pos[0], quat[0]
    R = qt.quat_to_mat_np(quat_g)
    to_rest = R @ qt.quat_to_mat_np(quat[tg]).T
    mesh = trimesh.Trimesh(demo.object_vertices, demo.object_faces, process=False)
    local, face = trimesh.sample.sample_surface_even(mesh, 6000, seed=seed)
    surf, normal = local @ R.T + pos_g, mesh.face_normals[face] @ R.T
    # a fingertip centred GRASP_TIP_RADIUS off the surface point, 3 mm above the table (reach keeps 2 mm)
    reachable = (surf + GRASP_TIP_RADIUS * normal)[:, 2] > table_top + GRASP_TIP_RADIUS + 0.003
    if not reachable.any():
        raise qt.InputError("grasp synthesis: no point of the object's surface clears the table")
    surf, normal = surf[reachable], normal[reachable]
    kp = (np.asarray(demo.hand_keypoints, np.float64)[tg, np.asarray(hand.human_keypoint_index)] - pos[tg]) \
        @ to_rest.T + pos_g  # the person's hand, relative to the object, moved with it to the rest pose
    tips = [i for i, s in enumerate(hand.keypoint_sites) if s.startswith("kp_tip")]
    thumb = [i for i in tips if hand.keypoint_sites[i] == "kp_tip_thumb"]
    fingers = [i for k, i in enumerate(tips) if touch[tg, k] and i not in thumb]
    chosen, normals = {}, []
    for i in fingers:
        j = int(np.argmin(np.linalg.norm(surf - kp[i], axis=1)))
        if normal[j, 2] < 0.5:  # a fingertip on top would only press the object down
            chosen[i] = j
            normals.append(normal[j])
    if not chosen or not thumb:
        raise qt.InputError("grasp synthesis: needs a thumb and at least one finger touching the object's side")
    n_fingers = np.mean(normals, 0) / np.linalg.norm(np.mean(normals, 0))
    score = np.linalg.norm(surf - kp[thumb[0]], axis=1) + opposition * (1.0 + normal @ n_fingers)
    chosen[thumb[0]] = int(np.argmin(score))
    order = sorted(chosen)
    sites = [int(sim.site_ids[i]) for i in order]
    point, n = surf[[chosen[i] for i in order]], normal[[chosen[i] for i in order]]
    hand_bodies = set(np.flatnonzero(sim.hand_body_mask).tolist())
    start = q_plan[tg].copy()
    start[2] += start_raise  # from above: the planned fingers are on and in the object's top
    if kinematic_first:  # reach through the object first (only the table stops the hand), then get out of it
        start, _ = sim.reach(start, pos_g, quat_g, sites, point + GRASP_APPROACH * n, hand_bodies, iters=100)
    q_open, open_info = sim.reach(start, pos_g, quat_g, sites, point + GRASP_APPROACH * n, iters=300)
    press_bodies = {int(m.site_bodyid[s]) for s in sites}
    q_grasp, info = sim.reach(q_open, pos_g, quat_g, sites, point - press * n, press_bodies)
    R_grasp = Rotation.from_euler("XYZ", q_grasp[3:6]).as_matrix()
    pos_carry, quat_carry = smoothed_motion(pos, quat, carry_sigma)
    R_carry = qt.quat_to_mat_np(quat_carry)
    info.update(grasp_frame=tg, sites=[hand.keypoint_sites[i] for i in order])

    def plan(q_open: np.ndarray) -> np.ndarray:
        q_hover = q_open.copy()
        q_hover[2] += GRASP_HOVER
        q_rise = q_plan[0].copy()  # straight up first: moving sideways or turning would drag the fingers over it
        q_rise[2] = max(q_hover[2], q_plan[0][2] + start_raise)
        keys = [(0, q_plan[0]), (3, q_rise), (tg - 7, q_hover), (tg - 3, q_open), (tg, q_grasp)]
        out = q_plan.copy()
        for (t0, q0), (t1, q1) in zip(keys[:-1], keys[1:], strict=True):
            u = qt._smoothstep(np.linspace(0.0, 1.0, t1 - t0 + 1))[:, None]
            out[t0:t1 + 1] = (1 - u) * q0 + u * q1
        D = R_carry[tg + 1:] @ R_carry[tg].T  # (T - tg - 1, 3, 3): the demo object's motion since the grasp
        out[tg + 1:] = q_grasp
        out[tg + 1:, :3] = D @ (q_grasp[:3] - pos_g) + pos_g + pos_carry[tg + 1:] - pos_carry[tg]
        out[tg + 1:, 3:6] = Rotation.from_matrix(D @ R_grasp).as_euler("XYZ")
        out[:, 3:6] = np.unwrap(out[:, 3:6], axis=0)
        return out

    plans = []
    for closing in fingers_close:
        if closing:  # reached from the open pose, the root moved 1-10 cm and turned 7-57 deg (DexMV, Shadow)
            q_from, from_info = sim.reach(q_grasp, pos_g, quat_g, sites, point + GRASP_APPROACH * n, iters=300,
                                          fixed_root=True)
        else:
            q_from, from_info = q_open, open_info
        plans.append((plan(q_from), dict(info, open_site_err_mm=from_info["site_err_mm"])))
    return plans


# ==== REPLAY AND BUFFER ====


def replay(sim: TargetSim, ctrl: np.ndarray) -> dict:
    """Open-loop replay of per-frame PD targets ctrl (T, nu) from reset. Convention (as transfer.pt's ctrl): ctrl[t]
    is the target for frame t, so frame 0 is the start and the step to frame t+1 holds ctrl[t+1]. Returns per-frame
    (T) object pose, hand qpos, keypoints, surface points and hand-object penetration."""
    sim.reset()
    out = {k: [] for k in ("object_pos", "object_quat", "hand_qpos", "keypoints", "points", "penetration_mm")}

    def record():
        if sim.has_object:
            p, q = sim.object_pose()
            out["object_pos"].append(p)
            out["object_quat"].append(q)
        out["hand_qpos"].append(sim.hand_qpos())
        out["keypoints"].append(sim.keypoints())
        out["points"].append(sim.surface_points())
        out["penetration_mm"].append(sim.penetration_mm())

    record()
    for c in ctrl[1:]:
        sim.step_frame(c)
        record()
    return {k: np.asarray(v) for k, v in out.items()}


def replay_metrics(sim: TargetSim, demo, hand, ctrl: np.ndarray) -> dict:
    """DESIGN §7 metrics of an open-loop replay against the demo window."""
    r = replay(sim, ctrl)
    pen = r["penetration_mm"]
    metrics = qt.compute_metrics(demo, r["object_pos"], r["object_quat"], robot_keypoints=r["keypoints"],
                                 human_keypoint_index=hand.human_keypoint_index, robot_points=r["points"],
                                 penetration=pen)
    metrics.pop("per_frame", None)
    return {k: float(v) for k, v in metrics.items() if np.isscalar(v)}


def _frame_state(sim: TargetSim) -> np.ndarray:
    """hand qpos, object pos, quat, linear velocity of the mesh origin, angular velocity (world)."""
    p, q = sim.object_pose()
    v, w = sim.object_velocity()
    return np.concatenate([sim.hand_qpos(), p, q, v, w])


def collect(sim: TargetSim, ctrls: np.ndarray, threads: int = 2) -> np.ndarray:
    """Roll the target simulator out from reset under a batch of per-frame controls (B, T-1, nu) (the steps to
    frames 1..T-1, i.e. ctrl[1:] of replay's convention); returns per-frame states (B, T, nq_hand + 13)
    (see _frame_state). MuJoCo runs the batch on `threads` threads (mujoco.rollout);
    PyBullet one rollout after another."""
    B, n, _ = ctrls.shape
    if sim.sim != "mujoco":
        out = []
        for c in ctrls:
            sim.reset()
            traj = [_frame_state(sim)]
            for u in c:
                sim.step_frame(u)
                traj.append(_frame_state(sim))
            out.append(traj)
        return np.asarray(out)
    from mujoco import rollout as mj_rollout

    m = sim.model
    sim.reset()
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, sim.data, x0, spec)
    first = _frame_state(sim)
    steps = np.repeat(np.asarray(ctrls, np.float64), sim.steps_per_frame, axis=1)
    datas = [mujoco.MjData(m) for _ in range(max(1, threads))]
    state, _ = mj_rollout.rollout(m, datas, np.tile(x0, (B, 1)), steps)
    state = state[:, sim.steps_per_frame - 1::sim.steps_per_frame]  # end of each frame
    if not np.isfinite(state).all():
        raise SimDiverged("mujoco rollout diverged (non-finite state)")
    qpos, qvel = state[..., 1:1 + m.nq], state[..., 1 + m.nq:1 + m.nq + m.nv]
    a = sim.object_qpos_adr
    va = m.jnt_dofadr[m.body_jntadr[sim.object_body]]
    quat = qpos[..., a + 3:a + 7]
    R = Rotation.from_quat(quat.reshape(-1, 4), scalar_first=True).as_matrix().reshape(*quat.shape[:-1], 3, 3)
    w = np.einsum("...ij,...j->...i", R, qvel[..., va + 3:va + 6])
    rest = np.concatenate([qpos[..., sim.hand_qpos_adr], qpos[..., a:a + 3], quat, qvel[..., va:va + 3], w], -1)
    return np.concatenate([np.broadcast_to(first, (B, 1, first.size)), rest], 1)


class ReplayBuffer:
    """The last `capacity` frame transitions of target-simulator rollouts, kept as whole trajectories (seed: 1,024)."""

    def __init__(self, capacity: int = 1024):
        self.capacity = capacity
        self.states, self.ctrls = [], []

    def add(self, states: np.ndarray, ctrls: np.ndarray) -> None:
        for s, c in zip(states, ctrls, strict=True):
            self.states.append(s)
            self.ctrls.append(c)
        while sum(len(c) for c in self.ctrls) > self.capacity and len(self.ctrls) > 1:
            self.states.pop(0)
            self.ctrls.pop(0)

    def __len__(self) -> int:
        return sum(len(c) for c in self.ctrls)

    def windows(self, length: int) -> list[tuple[int, int]]:
        """(trajectory, start frame) of every window of `length` transitions."""
        return [(i, t) for i, c in enumerate(self.ctrls) for t in range(max(1, len(c) - length + 1))]


# ==== RESIDUAL PHYSICS ====

# Seed A.2 sizes: regions of 100 (local) / 500 (global) points per side, 128-d type embedding, PointNet
# [128, 256, 512, 1024], prediction MLP [512, 256, 128].
SEED_RESIDUAL = dict(local_points=100, global_points=500, type_dim=128, point_hidden=(128, 256, 512, 1024),
                     head_hidden=(512, 256, 128))


# Input units of the networks: positions in region radii, velocities in VEL_SCALE m/s (a hand point moving 3 mm per
# frame at 30 fps), angular velocity in rad/s, so that features are O(1): in raw metres (~0.01) the point features
# are nearly constant (on the push test the held-out fit went from no gain to 0.958 -> 0.908 with them).
VEL_SCALE = 0.1


@dataclass
class ResidualConfig:
    """Sizes of the residual networks: small by default (19k parameters; --seed-sizes gives the seed's, 2.8M). One
    19-frame training window (forward + backward, teacher forcing every 3 frames, TACO Shadow, one core) costs 0.084
    CPU s at the default sizes and 13.6 s at the seed's: its 500 points a side through a 1,024-wide per-point MLP are
    ~160x the work, so stage 3's 600 fit steps would take ~2 hours on a CPU core. A middle size (point MLP 64, 128,
    head 128, 64, 16 local / 64 global points, type 16: 72k parameters) costs 0.120 s and cut the held-out error less
    on the 3 rows measured (seed 0, rot / trans cut %, default -> middle: DexMV Shadow MuJoCo 66 / 44 -> 60 / 45,
    PyBullet 61 / 47 -> 55 / 32, TACO Shadow MuJoCo 28 / 38 -> 10 / 25). knn regions are cheaper than the seed's FPS
    (0.082 vs 0.149 s per window) and cut the held-out error as much or more (TACO Shadow, 2 x 300 steps: 57 / 59 %)."""
    # The CPU times: `bash sweeps/bench_residual.sh regions`; the middle size's cuts: residual_train.py
    # --residual.point-hidden 64 128 --residual.head-hidden 128 64 --residual.local-points 16 --residual.global-points
    # 64 --residual.type-dim 16 on runs/b27__CLIP__HAND/transfer.pt (session 30's note).

    contact_radius: float = 0.01
    """a hand point closer than this to the object surface (SDF) is a contact for the local network [m]"""
    max_contacts: int = 16
    """deepest contacts that get a local residual force per frame"""
    local_radius: float = 0.05
    """local contact region radius around each contact (seed 5 cm)"""
    local_points: int = 8
    """points per side (hand, object) sampled in a local region by farthest point sampling (seed 100)"""
    global_radius: float = 0.1
    """global contact region: object points within this of a contact, hand points within this of the object (10 cm)"""
    global_points: int = 32
    """points per side in the global region (seed 500)"""
    type_dim: int = 8
    """point type (hand / object) embedding size (seed 128)"""
    point_hidden: tuple[int, ...] = (32, 64)
    """PointNet per-point MLP widths (seed 128, 256, 512, 1024)"""
    head_hidden: tuple[int, ...] = (64, 32)
    """prediction MLP widths after the max-pool (seed 512, 256, 128)"""
    sampling: Literal["knn", "fps"] = "knn"
    """region sampling: knn (the points nearest the region's centre) | fps (farthest point sampling, seed: a Python
    loop per point, 1.4x the cost of a training window for no measured accuracy gain; ResidualConfig's notes)"""


def _mlp(sizes, last_zero=False) -> torch.nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(torch.nn.ReLU())
    if last_zero:  # the residual starts at exactly zero: the analytic simulator alone
        torch.nn.init.zeros_(layers[-1].weight)
        torch.nn.init.zeros_(layers[-1].bias)
    return torch.nn.Sequential(*layers)


class PointNet(torch.nn.Module):
    """Per-point MLP, max-pool over the (masked) region, prediction MLP on [pooled, extra] (seed A.2)."""

    def __init__(self, in_dim, point_hidden, extra_dim, head_hidden, out_dim):
        super().__init__()
        self.point = _mlp([in_dim, *point_hidden])
        self.head = _mlp([point_hidden[-1] + extra_dim, *head_hidden, out_dim], last_zero=True)

    def forward(self, feats, mask, extra):
        h = torch.relu(self.point(feats))
        h = torch.where(mask[..., None], h, torch.zeros_like(h)).amax(-2)  # relu >= 0: masked points pool as 0
        return self.head(torch.cat([h, extra], -1))


@torch.no_grad()
def sample_region(points: torch.Tensor, centre: torch.Tensor, radius: float, k: int, method: str = "fps",
                  candidates: torch.Tensor | None = None):
    """Per batch member b and region c: up to k of points[b] (B, N, 3) (those marked in candidates (B, N), default
    all) within `radius` of centre[b, c] (B, C, 3), by farthest point sampling started at the point nearest the
    centre (fps) or the k nearest (knn). Returns indices into N (B, C, k) and their validity (B, C, k)."""
    B, C, N = len(centre), centre.shape[1], points.shape[1]
    if N == 0:
        return torch.zeros(B, C, k, dtype=torch.long), torch.zeros(B, C, k, dtype=torch.bool)
    d_c = torch.cdist(centre, points)  # (B, C, N)
    inside = d_c <= radius
    if candidates is not None:
        inside &= candidates[:, None]
    if method == "knn" or k >= N:
        kk = min(k, N)
        dist, idx = torch.where(inside, d_c, torch.full_like(d_c, np.inf)).topk(kk, dim=-1, largest=False)
        valid = torch.isfinite(dist)
        if kk < k:
            idx = torch.cat([idx, idx[..., :1].expand(-1, -1, k - kk)], -1)
            valid = torch.cat([valid, torch.zeros(B, C, k - kk, dtype=torch.bool)], -1)
        return idx, valid
    idx = torch.zeros(B, C, k, dtype=torch.long)
    valid = torch.zeros(B, C, k, dtype=torch.bool)
    cur = torch.where(inside, d_c, torch.full_like(d_c, np.inf)).argmin(-1)
    dmin = torch.where(inside, torch.full_like(d_c, np.inf), torch.full_like(d_c, -1.0))
    for i in range(k):
        ok = dmin.gather(-1, cur[..., None]).squeeze(-1) > 0
        idx[..., i], valid[..., i] = cur, ok
        p_cur = points.gather(1, cur[..., None].expand(-1, -1, 3))  # (B, C, 3)
        dmin = torch.minimum(dmin, torch.where(inside, (points[:, None] - p_cur[:, :, None]).norm(dim=-1), dmin))
        dmin.scatter_(-1, cur[..., None], -1.0)
        cur = dmin.argmax(-1)
    return idx, valid


def _take(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Per batch member rows of a (B, N, F) at idx (B, ...) -> (B, ..., F); zeros where a has no rows (N = 0)."""
    if a.shape[1] == 0:
        return torch.zeros(*idx.shape, a.shape[-1], dtype=a.dtype)
    return a[torch.arange(len(a)).reshape(-1, *([1] * (idx.dim() - 1))), idx]


class ResidualPhysics(torch.nn.Module):
    """Residual forces for the quasi simulator (seed A.2): a local network gives a force at each contact from its
    contact region (hand and object points by FPS within local_radius: type embedding, position relative to the
    contact, velocity relative to the object, object normal), a global network a wrench on the object's centre of
    mass from the global contact region plus the object's own velocity, gravity direction and height above the
    table (ours: lets it also correct table contact and damping). Everything in the object's axes, so the networks
    see the same contact the same way wherever the object is. Output scaled by m*g (force) and m*g*5 cm (torque).
    Batched over states (teacher-forced chunks, held-out windows): fixed shapes, contacts and regions as masks."""

    def __init__(self, cfg: ResidualConfig, force_scale: float):
        super().__init__()
        self.cfg = cfg
        self.force_scale, self.torque_scale = float(force_scale), float(force_scale) * 0.05
        self.embed = torch.nn.Embedding(2, cfg.type_dim)
        in_dim = cfg.type_dim + 9
        self.local = PointNet(in_dim, cfg.point_hidden, 7, cfg.head_hidden, 3)
        self.glob = PointNet(in_dim, cfg.point_hidden, 10, cfg.head_hidden, 6)

    def forward(self, qs, state: dict, hand: torch.Tensor, hand_vel: torch.Tensor) -> torch.Tensor:
        """World wrenches (B, 6) = force, torque about the centre of mass, for B states (x (B, 3), q (B, 4),
        vw (B, 6)) and their hand points and velocities (B, P, 3)."""
        cfg, dt = self.cfg, hand.dtype
        B, P = hand.shape[:2]
        x, v, w = state["x"], state["vw"][:, :3], state["vw"][:, 3:]
        R = qt.quat_to_mat(state["q"])  # (B, 3, 3)
        rel = hand - x[:, None]
        rh = rel @ R
        vh = (hand_vel - v[:, None] - torch.cross(w[:, None].expand_as(rel), rel, dim=-1)) @ R
        d, n = qs.sdf_lookup((rh + qs.com_local).reshape(-1, 3))
        d, n = d.reshape(B, P), n.reshape(B, P, 3)
        ro = qs.object_points
        if not hasattr(self, "_obj_normal") or len(self._obj_normal) != len(ro):
            self._obj_normal = qs.sdf_lookup(ro + qs.com_local)[1].detach()
        no = self._obj_normal.to(dt)
        ro_b, no_b = ro[None].expand(B, -1, -1), no[None].expand(B, -1, -1)

        def zeros(idx):  # object points' velocity relative to the object, hand points' normals
            return torch.zeros(*idx.shape, 3, dtype=dt)

        force = torch.zeros(B, 3, dtype=dt)
        torque = torch.zeros(B, 3, dtype=dt)
        dd = d.detach()
        # local regions around the deepest hand points within contact_radius, up to max_contacts per state, as many
        # for every state as the one with the most has (the others' extra ones weigh 0)
        C = min(cfg.max_contacts, int((dd < cfg.contact_radius).sum(1).max())) if P else 0
        near = (-dd).topk(C, dim=1).indices  # (B, C)
        is_contact = dd.gather(1, near) < cfg.contact_radius
        if C:
            pc = _take(rh, near)
            ih, mh = sample_region(rh.detach(), pc.detach(), cfg.local_radius, cfg.local_points, cfg.sampling)
            io, mo = sample_region(ro_b.detach(), pc.detach(), cfg.local_radius, cfg.local_points, cfg.sampling)
            types = torch.cat([torch.zeros_like(ih), torch.ones_like(io)], -1)
            pos = torch.cat([_take(rh, ih), _take(ro_b, io)], -2)
            vel = torch.cat([_take(vh, ih), zeros(io)], -2)
            nrm = torch.cat([zeros(ih), _take(no_b, io)], -2)
            feats = torch.cat([self.embed(types), (pos - pc[..., None, :]) / cfg.local_radius, vel / VEL_SCALE,
                               nrm], -1)
            d_near = d.gather(1, near)
            extra = torch.cat([d_near[..., None] / cfg.contact_radius, _take(n, near), _take(vh, near) / VEL_SCALE],
                              -1)
            weight = ((cfg.contact_radius - d_near) / cfg.contact_radius).clamp(0, 1)[..., None]
            f = self.local(feats, torch.cat([mh, mo], -1), extra) * self.force_scale * weight
            force = force + f.sum(1)
            torque = torque + torch.cross(pc, f, dim=-1).sum(1)
        # global region: object points near any contact, hand points near the object (the nearest to the centre)
        centre = torch.zeros(B, 1, 3, dtype=dt)
        o_in = torch.zeros(B, len(ro), dtype=torch.bool)
        if C:
            dist_o = torch.cdist(ro_b.detach(), pc.detach())
            dist_o = torch.where(is_contact[:, None], dist_o, torch.full_like(dist_o, np.inf))
            o_in = dist_o.amin(-1) <= cfg.global_radius
        gh_idx, gh_ok = sample_region(rh.detach(), centre, np.inf, cfg.global_points, cfg.sampling,
                                      dd < cfg.global_radius)
        go_idx, go_ok = sample_region(ro_b.detach(), centre, np.inf, cfg.global_points, cfg.sampling, o_in)
        types = torch.cat([torch.zeros_like(gh_idx), torch.ones_like(go_idx)], -1)
        pos = torch.cat([_take(rh, gh_idx), _take(ro_b, go_idx)], -2)
        vel = torch.cat([_take(vh, gh_idx), zeros(go_idx)], -2)
        nrm = torch.cat([zeros(gh_idx), _take(no_b, go_idx)], -2)
        feats = torch.cat([self.embed(types), pos / cfg.global_radius, vel / VEL_SCALE, nrm], -1)
        gap = (x[:, 2] + (ro @ R.transpose(-1, -2))[..., 2].amin(-1) - qs.table_z) if qs.table_z is not None \
            else torch.zeros(B, dtype=dt)
        body_v, body_w = (v[:, None] @ R)[:, 0], (w[:, None] @ R)[:, 0]
        extra = torch.cat([body_v / VEL_SCALE, body_w, -R[:, 2], (gap / cfg.global_radius)[:, None]], -1)[:, None]
        g = self.glob(feats, torch.cat([gh_ok, go_ok], -1), extra)[:, 0]
        force = force + g[:, :3] * self.force_scale
        torque = torque + g[:, 3:] * self.torque_scale
        return torch.cat([(R @ soft_limit(force, RESIDUAL_LIMIT * self.force_scale)[..., None])[..., 0],
                          (R @ soft_limit(torque, RESIDUAL_LIMIT * self.torque_scale)[..., None])[..., 0]], -1)


# Bound of the residual wrench, in units of m g (force) and m g 5 cm (torque): a free per-frame wrench of <= 2 m g
# fixes the worst held-out window (153 -> 1.5 deg); unbounded, networks fitted on short teacher-forced windows
# met states off their training data in the 76-frame control-optimisation rollout and blew it up (non-finite).
RESIDUAL_LIMIT = 2.0


def soft_limit(x: torch.Tensor, limit: float) -> torch.Tensor:
    """x scaled to norm limit * tanh(|x| / limit): the identity near 0 (zero-initialised networks start as the
    analytic simulator with the same gradients), never above limit."""
    n = x.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    return x * (limit * torch.tanh(n / limit) / n)


GRIP_RADIUS = (0.01, 0.025)  # m: a planned fingertip this near the object's surface grips fully / not at all
ROOT_DOF = len(qt.ROOT_JOINTS)  # the virtual root joints lead every hand's qpos


class CorrectedSim(torch.nn.Module):
    """QuasiSim + residual physics (+ the control transformation for the target simulator's PD targets).
    rollout() has QuasiSim.rollout's signature; the residual wrench is recomputed from the state at each frame."""

    def __init__(self, qs, residual: ResidualPhysics, control: ControlTransform | None = None, row: dict | None = None):
        super().__init__()
        self.qs, self.residual, self.control = qs, residual, control
        self.row = row if row is not None else qt.TABLE_ROW
        self.fps = qs.fps

    def set_hand(self, fk, point_body: torch.Tensor, point_local: torch.Tensor, ct_subset: torch.Tensor) -> None:
        """The hand's FK and point set (transfer.pt's), and the subset the control transformation sees."""
        self.fk, self.point_body, self.point_local, self.ct_subset = fk, point_body, point_local, ct_subset

    def pd_targets(self, q_plan: torch.Tensor, obj_pos: torch.Tensor, obj_quat: torch.Tensor) -> torch.Tensor:
        """Target-simulator PD targets (T, nu) for a planned hand trajectory (T, nq) along a planned object
        trajectory (T, 3), (T, 4), in replay's convention: ctrl[0] = start targets, ctrl[t+1] = the control
        transformation of (q_t, q_{t+1}) plus the grip at q_{t+1}."""
        sub = self.ct_subset
        pts = self.fk.transform_points(q_plan[:-1], self.point_body[sub], self.point_local[sub])
        obj = object_points_world(self.qs, obj_pos[:-1], obj_quat[:-1])
        pose = torch.cat([obj_pos[:-1], obj_quat[:-1]], -1)
        step = self.control(q_plan[:-1], q_plan[1:], pts, obj, pose)
        return torch.cat([q_plan[:1, self.control.actuated], step]) + self.grip(q_plan, obj_pos, obj_quat)

    def grip(self, q: torch.Tensor, obj_pos: torch.Tensor, obj_quat: torch.Tensor) -> torch.Tensor:
        """PD-target offsets (T, nu) that press each fingertip near the object (weight 1 within GRIP_RADIUS[0] of
        the surface, fading to 0 at GRIP_RADIUS[1]) into it with grip_n newtons once the object stops the finger:
        the finger joints' share of the fingertip force, K^-1 J^T (-n grip_n). The root keeps its plan (it carries
        the object like an arm). A constant of the plan: no gradient flows through it.
        Why: the quasi simulator's contact acts from d_c before the surface, the target's only at it, so a grasp
        planned there barely touches in the target, and the Shadow fingers' PD servos are weak (kp 1 N m / rad).
        Measured, TACO 20:80, Shadow, one transfer.pt, seeded, grip 0 -> 1: open-loop replay of the stage-3
        controls 40.5 -> 47.6 deg, 12.7 -> 8.0 cm (the bin is carried further); after the sampling MPC (64 x 4)
        9.0 -> 7.7 deg, 1.68 -> 2.14 cm, MPJPE 30.4 -> 33.2 mm, S3 both: mixed, one clip."""
        ct = self.control
        out = torch.zeros(len(q), len(ct.actuated), dtype=q.dtype)
        if float(ct.grip_n) == 0.0:
            return out
        tips = [s for s in self.fk.site_names if s.startswith("kp_tip")]
        with torch.no_grad():
            x, jac = self.fk.site_jacobian(q.detach(), tips)  # (T, K, 3), (T, K, 3, nq)
            d, n = self.qs.sdf_lookup(self.qs.object_frame(x, obj_pos, obj_quat).reshape(-1, 3))
            n = (n.reshape(x.shape) @ qt.quat_to_mat(obj_quat).transpose(-1, -2)).to(q.dtype)
            lo, hi = GRIP_RADIUS
            w = torch.clamp((hi - d.reshape(x.shape[:2])) / (hi - lo), 0.0, 1.0).to(q.dtype)
            force = -n * (w * w * (3 - 2 * w) * ct.grip_n)[..., None]
            tau = torch.einsum("tkcj,tkc->tj", jac, force)[:, ct.actuated]
            return torch.where(ct.actuated >= ROOT_DOF, tau / ct.ctrl_gain, out)

    def rollout(self, hand_points, row=None, pos0=None, quat0=None, vel0=None, angvel0=None, wrench=None,
                use_residual: bool = True, share: int | None = None, guess: tuple | None = None, lengths=None) -> dict:
        """QuasiSim.rollout (one trajectory or a batch) with the residual wrench recomputed from the state at each
        frame. The networks see every given hand point (callers pass the ones that can matter to them: within the
        global region of the object), the contact only those that can touch (QuasiSim.rollout's culling, along
        `guess` when given); share: the point count the contact stiffness is shared over when hand_points is such
        a subset."""
        pts = hand_points.to(torch.float64)
        batched = pts.dim() == 4

        def residual(t, state, members):
            h0, h1 = (pts[members, t], pts[members, t + 1]) if batched else (pts[None, t], pts[None, t + 1])
            return self.residual(self.qs, state, h0, (h1 - h0) * self.qs.fps)

        return self.qs.rollout(pts, self.row if row is None else row, pos0, quat0, vel0, angvel0, wrench, share=share,
                               wrench_fn=residual if use_residual else None, guess=guess, lengths=lengths)


# ==== CONTROL TRANSFORMATION ====


@dataclass
class ControlConfig:
    hand_points: int = 64
    """hand surface points the geometry encoder sees (a fixed subset of transfer.pt's point set)"""
    point_hidden: tuple[int, ...] = (64, 64)
    """per-point feature MLP for hand and object points (seed 128, 128, 128)"""
    fuse: int = 64
    """width of the two-layer MLP on the concatenated hand/object features (seed 128)"""
    head_hidden: tuple[int, ...] = (64, 32)
    """prediction MLP widths (seed 128, 64)"""


class ControlTransform(torch.nn.Module):
    """Quasi-simulator controls -> target-simulator PD targets (seed C.3): the joint targets of the next frame plus
    a residual predicted from the hand and object geometry (PointNet-style max-pooled point features, relative to
    the wrist) and the joint controls (q_t, q_{t+1}, their difference) with the object's pose. It learns what the
    target's PD servos lose: gravity sag, lag, and the push-back of contact.
    Trained as an inverse model on the buffer (which PD targets took the hand from q_t to q_{t+1} in the target
    simulator), because the target simulator gives no gradients."""

    def __init__(self, cfg: ControlConfig, nq: int, actuated: np.ndarray, ctrl_scale: np.ndarray,
                 ctrl_gain: np.ndarray, grip_n: float):
        super().__init__()
        self.cfg = cfg
        ph = cfg.point_hidden
        self.hand_net, self.obj_net = _mlp([3, *ph]), _mlp([3, *ph])
        self.fuse = _mlp([2 * ph[-1], cfg.fuse, cfg.fuse])
        self.head = _mlp([cfg.fuse + 3 * nq + 7, *cfg.head_hidden, len(actuated)], last_zero=True)
        self.register_buffer("actuated", torch.as_tensor(actuated, dtype=torch.long))
        self.register_buffer("ctrl_scale", torch.as_tensor(ctrl_scale, dtype=torch.float64))
        self.register_buffer("ctrl_gain", torch.as_tensor(ctrl_gain, dtype=torch.float64))  # PD stiffness kp
        self.register_buffer("grip_n", torch.as_tensor(float(grip_n), dtype=torch.float64))  # per fingertip [N]

    def forward(self, q_t, q_next, hand_pts, obj_pts, obj_pose):
        dt = q_t.dtype
        wrist = q_t[..., None, :3]
        h = torch.relu(self.hand_net.to(dt)(hand_pts - wrist)).amax(-2)
        o = torch.relu(self.obj_net.to(dt)(obj_pts - wrist)).amax(-2)
        g = torch.relu(self.fuse.to(dt)(torch.cat([h, o], -1)))
        inp = torch.cat([g, q_t, q_next, 10.0 * (q_next - q_t), obj_pose[..., :3] - q_t[..., :3], obj_pose[..., 3:]],
                        -1)
        return q_next[..., self.actuated] + self.head.to(dt)(inp) * self.ctrl_scale.to(dt)


def ctrl_gain_of(model: mujoco.MjModel) -> np.ndarray:
    """Per-actuator PD stiffness kp (force per unit of target error) of the target scene's position actuators."""
    return model.actuator_gainprm[:, 0].copy()


def ctrl_scale_of(model: mujoco.MjModel) -> np.ndarray:
    """Per-actuator residual / exploration scale: 1 cm for slides, 0.05 rad for hinges."""
    jt = model.jnt_type[model.actuator_trnid[:, 0]]
    return np.where(jt == mujoco.mjtJoint.mjJNT_SLIDE, 0.01, 0.05)


# ==== THE LOOP (seed A.3: buffer -> fit -> optimise controls) ====


@dataclass
class Stage3:
    """What the loop needs, built once from transfer.pt and the target simulator."""

    hand: object
    demo: object
    sim: TargetSim
    qs: object
    fk: object
    point_body: torch.Tensor
    point_local: torch.Tensor
    ct_subset: torch.Tensor
    row: dict
    corrected: CorrectedSim
    q_init: torch.Tensor


def object_points_world(qs, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """The quasi simulator's object surface points (M, 3) at mesh-frame poses (..., 3), (..., 4) -> (..., M, 3)."""
    R = qt.quat_to_mat(quat)
    local = qs.object_points + qs.com_local
    return pos[..., None, :] + local @ R.transpose(-1, -2)


def target_ctrl(st: Stage3, q_plan: torch.Tensor, obj_pos, obj_quat) -> torch.Tensor:
    return st.corrected.pd_targets(q_plan, obj_pos, obj_quat)


def _quat_err(q, ref):
    """Rotation error measures of (..., 4) quaternions: squared-angle proxy 4(1 - <q, ref>^2) and angle [deg]."""
    dot = (q * ref).sum(-1).abs().clamp(max=1.0)
    return 4 * (1 - dot**2), torch.rad2deg(2 * torch.arccos(dot.detach()))


@torch.no_grad()
def near_points(st: Stage3, pts: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor, margin: float = 0.02):
    """Indices of the hand points (of (T, P, 3)) that come within the global contact radius + margin of the object
    along its trajectory (T, 3), (T, 4): the only ones that can matter to contact or to the residual networks."""
    d, _ = st.qs.sdf_lookup(st.qs.object_frame(pts, pos, quat).reshape(-1, 3))
    near = d.reshape(pts.shape[:2]).amin(0) < st.corrected.residual.cfg.global_radius + margin
    return torch.nonzero(near).squeeze(1)


def world_model_loss(st: Stage3, windows: list, length: int, use_residual=True, reset_every: int = 0):
    """Roll the corrected quasi simulator through buffer windows (recorded hand motion, initial object state): for
    each (states, t0) of `windows`, `length` frames of trajectory `states` from frame t0, all as one batch; compare
    the object's trajectory with the recorded one. reset_every > 0 (teacher forcing): each window restarts from the
    recorded object state every this many frames, its chunks batched too (why: through the stiff contact a rollout's
    gradient grows with its length, per-window norms 1e-3 .. 1e3 over 3 frames, .. 1e6 over 19, and where the
    analytic simulator drops a held object it tumbles it chaotically; over a few frames the same error is a plain,
    learnable fall). Returns the loss (per window the chunks' mean losses over their frames, weighted by their frame
    counts; mean over windows), per chunk (= per window without teacher forcing) the translation error cm and
    rotation error deg (chunks, chunk length + 1), and the rollout.
    One batch of the quasi simulator, frame by frame (one residual-network call per frame for all chunks), the
    contact seeing only the hand points that can touch, per chunk (QuasiSim.rollout's culling). Measured against
    the one-at-a-time code of 40236e8 (bench_residual.sh batching, TACO Shadow): training window 0.217 -> 0.085 s,
    30 held-out windows 1.51 -> 0.88 s, the same held-out loss to 1e-12; stage 3 at the defaults 219 -> 123 s."""
    nq = st.sim.nq_hand
    k = reset_every if reset_every > 0 else length
    chunks = [(s, t, min(k, t0 + length - t)) for s, t0 in windows for t in range(t0, t0 + length, k)]
    frames = torch.as_tensor(np.stack([s[t:t + k + 1] if t + k < len(s) else
                                       np.concatenate([s[t:], s[-1:].repeat(t + k + 1 - len(s), 0)])
                                       for s, t, _ in chunks]), dtype=torch.float64)  # (B, k + 1, state)
    q = frames[..., :nq]
    pos, quat = frames[..., nq:nq + 3], frames[..., nq + 3:nq + 7]
    vel, angvel = frames[:, 0, nq + 7:nq + 10], frames[:, 0, nq + 10:nq + 13]
    with torch.no_grad():
        pts = st.fk.transform_points(q.reshape(-1, nq), st.point_body, st.point_local).reshape(*q.shape[:2], -1, 3)
        keep = near_points(st, pts.flatten(0, 1), pos.flatten(0, 1), quat.flatten(0, 1))
    lengths = [n + 1 for _, _, n in chunks]
    out = st.corrected.rollout(pts[:, :, keep], st.row, pos[:, 0], quat[:, 0], vel, angvel, use_residual=use_residual,
                               share=pts.shape[2], guess=(pos, quat), lengths=lengths)
    valid = torch.arange(k + 1)[None] < torch.as_tensor(lengths)[:, None]
    dp = (out["pos"] - pos).norm(dim=-1)
    rot_l, rot_deg = _quat_err(out["quat"], quat)
    per_frame = torch.where(valid, (dp / 0.01) ** 2 + rot_l / np.deg2rad(5.0) ** 2, torch.zeros_like(dp))
    weight = torch.as_tensor([n for _, _, n in chunks], dtype=torch.float64) / length
    loss = (per_frame.sum(1) / valid.sum(1) * weight).sum() / len(windows)
    return loss, 100 * dp.detach(), rot_deg, out


GRAD_NORMS = ("unit", "clip")


def normalise_grads(params: list, how: str) -> float:
    """Per-window gradient normalisation before the optimiser step: unit (every window's gradient scaled to norm 1,
    so a few chaotic windows with norms 1e3 times the rest do not drown the others in RAdam's moments) | clip (to
    norm <= 1, which only bounds RAdam's SGD warm-up steps). Returns the norm before."""
    norm = float(torch.nn.utils.clip_grad_norm_(params, 1.0 if how == "clip" else float("inf")))
    if how == "unit" and norm > 0:
        for p in params:
            if p.grad is not None:
                p.grad.div_(norm)
    return norm


class WindowGradients:
    """World-model jobs of the fit, each at the parameters it was submitted with: a window's unit-normalised gradient
    ("grad": trajectory, t0, frames) or a held-out loss ("val": windows, length). With processes > 1 they run on that
    many forked copies of this process (which inherit the built simulator, buffer and networks and load each job's
    parameters from a shared buffer), this one only hands them out, gradients before held-out losses; with 1, here,
    when their result is asked for. Either way a job's result depends only on its window and its parameters, so the
    fit is the same on any number of processes, to rounding.
    Why: the fit is single-threaded Python over many small ops (extra torch threads only contend), so without the
    copies a second core idles while it runs, and the held-out checks (~30 % of the fit's time) need not wait for
    the windows (nor the windows for them)."""

    def __init__(self, st: Stage3, buf: ReplayBuffer, params: list, reset_every: int, grad_norm: str,
                 processes: int):
        self.st, self.states, self.params = st, buf.states, params
        self.reset_every, self.grad_norm = reset_every, grad_norm
        self.jobs, self.results, self.waiting = [], {}, {"grad": [], "val": []}
        self.workers, self.busy, self.reserve = [], {}, 0
        size = sum(p.numel() for p in params)
        ctx = multiprocessing.get_context("fork")
        for _ in range(processes if processes > 1 else 0):
            theta, out = (torch.zeros(size, dtype=torch.float64).share_memory_() for _ in range(2))
            here, there = ctx.Pipe()
            proc = ctx.Process(target=self._serve, args=(there, theta, out), daemon=True)
            proc.start()
            self.workers.append((here, proc, theta, out))

    def _flat(self, grad: bool) -> torch.Tensor:
        """The parameters (or their gradients) as one vector; NaN for a parameter without a gradient (the local
        network where nothing touches): such a parameter is left out of the step, as a single window's backward
        leaves it."""
        return torch.cat([(p if not grad else p.grad if p.grad is not None else torch.full_like(p, np.nan))
                          .detach().reshape(-1) for p in self.params])

    def _load(self, theta: torch.Tensor) -> None:
        with torch.no_grad():
            at = 0
            for p in self.params:
                p.copy_(theta[at:at + p.numel()].view_as(p))
                at += p.numel()

    def _window(self, job: tuple) -> tuple | None:
        """(loss, gradient norm before normalising, flat gradient or None where the loss is not finite) of one window
        (trajectory, t0, frames); None where the networks blow the window up (FloatingPointError)."""
        i, t0, n = job
        try:
            loss = world_model_loss(self.st, [(self.states[i], t0)], n, reset_every=self.reset_every)[0]
        except FloatingPointError:
            return None
        if not torch.isfinite(loss):
            return float(loss), float("nan"), None
        for p in self.params:
            p.grad = None
        loss.backward()
        return loss.item(), normalise_grads(self.params, self.grad_norm), self._flat(grad=True)

    def _val(self, windows: list, length: int) -> float:
        with torch.no_grad():
            try:
                loss = world_model_loss(self.st, windows, length)[0].item()
            except FloatingPointError:
                loss = float("inf")
        return loss * len(windows) if np.isfinite(loss) else float("inf")  # such networks are never the ones kept

    def _run(self, kind: str, arg: tuple):
        return self._window(arg) if kind == "grad" else self._val(*arg)

    def _serve(self, conn, theta: torch.Tensor, out: torch.Tensor) -> None:
        torch.set_num_threads(1)
        while (job := conn.recv()) is not None:
            try:
                self._load(theta)
                res = self._run(*job)
                if job[0] == "grad" and res is not None and res[2] is not None:
                    out.copy_(res[2])
                    res = (*res[:2], True)
                conn.send(("ok", res))
            except Exception as e:  # reported to the main process, which raises it
                conn.send(("error", f"{type(e).__name__}: {e}"))

    def submit(self, kind: str, arg: tuple) -> int:
        """Queue a job at the current parameters; returns its ticket."""
        self.jobs.append((kind, arg, self._flat(grad=False)))
        self.waiting[kind].append(len(self.jobs) - 1)
        self._dispatch()
        return len(self.jobs) - 1

    def _dispatch(self) -> None:
        """Hand waiting jobs to free copies: gradients first; a held-out loss only where that leaves enough copies
        free for the gradient jobs the fit keeps in flight (self.reserve), since it waits for each of those."""
        for w, (conn, _, theta, _) in enumerate(self.workers):
            if w in self.busy:
                continue
            if self.waiting["grad"]:
                ticket = self.waiting["grad"].pop(0)
            else:
                free = len(self.workers) - len(self.busy)
                grads = sum(self.jobs[t][0] == "grad" for t in self.busy.values())
                if not self.waiting["val"] or free - 1 < self.reserve - grads:
                    continue
                ticket = self.waiting["val"].pop(0)
            kind, arg, params = self.jobs[ticket]
            theta.copy_(params)
            conn.send((kind, arg))
            self.busy[w] = ticket

    def _collect(self, w: int) -> None:
        conn, _, _, out = self.workers[w]
        status, res = conn.recv()
        if status == "error":
            raise RuntimeError(f"world-model fit process: {res}")
        ticket = self.busy.pop(w)
        if self.jobs[ticket][0] == "grad" and res is not None:
            res = (*res[:2], out.clone() if res[2] else None)
        self.results[ticket] = res

    def result(self, ticket: int):
        """The job's result (see _window / _val), waiting for it."""
        while ticket not in self.results:
            if not self.workers:
                kind, arg, params = self.jobs[ticket]
                self.waiting[kind].remove(ticket)
                now = self._flat(grad=False)
                self._load(params)
                self.results[ticket] = self._run(kind, arg)
                self._load(now)
                continue
            self._dispatch()
            if not self.busy:  # a held-out loss waits while self.reserve copies are kept for gradients
                raise RuntimeError(f"world-model fit: job {ticket} was asked for but cannot start")
            ready = multiprocessing.connection.wait([self.workers[w][0] for w in self.busy])
            for w in [w for w in self.busy if self.workers[w][0] in ready]:
                self._collect(w)
        self.jobs[ticket] = None  # its parameters are no longer needed
        return self.results.pop(ticket)

    def val_loss(self, windows: list, length: int) -> list:
        """Tickets of the mean held-out loss over `windows` (free rollouts), split into one job per process; sum their
        results and divide by len(windows)."""
        parts = max(1, len(self.workers))
        return [self.submit("val", (windows[j::parts], length)) for j in range(parts) if windows[j::parts]]

    def close(self) -> None:
        for conn, _, _, _ in self.workers:
            try:
                conn.send(None)
            except OSError:  # the copy is gone already
                pass
        for _, proc, _, _ in self.workers:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


def cpu_time() -> float:
    """CPU seconds of this process and of its finished children (the fit's processes, WindowGradients)."""
    t = os.times()
    return time.process_time() + t.children_user + t.children_system


def fit_world_model(st: Stage3, buf: ReplayBuffer, opt, steps: int, length: int, rng, writer, step0: int,
                    val_length: int = 10, val_every: int = 25, reset_every: int = 3, grad_norm: str = "unit",
                    val_rollouts: int = 3, batch: int = 1, staleness: int = 0, processes: int = 1) -> dict:
    """RAdam on the residual networks (and S) so the quasi simulator tracks random buffer windows (world_model_loss,
    teacher forcing every reset_every frames; gradients normalised per window, normalise_grads, and averaged over
    `batch` windows a step; each step's windows drawn, and their gradients computed, `staleness` steps before it
    (at the parameters then), so that batch x (1 + staleness) windows are in flight on `processes` cores:
    WindowGradients), with early stopping: the newest val_rollouts buffer trajectories are held out (while others
    remain to train on) and the networks keep the state with the lowest loss on their val_length-frame windows (free
    rollouts, as the held-out evaluation), checked every val_every steps. Single random windows say nothing about
    progress (the analytic simulator's own loss ranges over 0..400 between windows), and the fit can make held-out
    transitions worse, so the kept state starts as the one it was given: never worse on the held-out trajectories
    than before this fit. Returns that held-out loss before ("first") and at the kept state ("last").
    Why teacher forcing and unit gradients: free 19-frame rollouts have per-window gradient norms 3e-4 .. 9e5 and
    did not learn (seed lr 1e-4: no change; 3e-3: -14 .. -20 %); --reset-every 3 + --grad-norm unit, lr 1e-3, on
    a fixed buffer of 6 rollouts around the quickstart transfer's controls cut 3 fresh held-out rollouts' rotation
    error 38.4 -> 12.2 deg and translation 3.22 -> 0.81 cm in 300 steps (clip instead of unit, 100 steps: -6 % /
    -31 %). In the full loop the cut is a matter of steps and lr: at 2 x 300 knn steps, lr 3e-3 (the defaults) TACO
    Shadow 38 / 46 %, TACO EyeSight 35 / 38 %, DexMV Shadow 30 / 31 % (lr 1e-3: 26 / 9 %), DexMV EyeSight 22 / 12 %,
    against 12 / 7, 20 / -6, 15 / 15 and -1 / 1 % at 2 x 100 FPS steps, lr 1e-3. The residual wrench is bounded
    (soft_limit, RESIDUAL_LIMIT m g): unbounded, the control optimisation's rollout diverged. Identifying S at the
    same time (--lr-S) made the cut worse."""
    held = len(buf.states) > 1  # a lone trajectory is trained on and judged on
    first_val = len(buf.states) - min(val_rollouts, len(buf.states) - 1) if held else 0
    train = [w for w in buf.windows(length) if not held or w[0] < first_val]
    val_len = min(val_length, len(buf.ctrls[-1]))
    val = [(buf.states[i], t) for i in range(first_val, len(buf.states))
           for t in range(0, len(buf.ctrls[i]) - val_len + 1, max(1, val_len // 2))]
    params = [p for g in opt.param_groups for p in g["params"]]
    jobs = WindowGradients(st, buf, params, reset_every, grad_norm, processes)
    drawn = 0

    def draw(upto: int) -> list:
        nonlocal drawn
        tickets = []
        for _ in range(max(0, min(upto, steps * batch) - drawn)):
            i, t0 = train[rng.integers(len(train))]
            tickets.append(jobs.submit("grad", (i, t0, min(length, len(buf.ctrls[i]) - t0))))
        drawn += len(tickets)
        return tickets

    try:
        ahead, losses, skipped = draw(batch * (1 + staleness)), [], 0
        jobs.reserve = len(ahead)
        checks = [(0, jobs.val_loss(val, val_len), [p.detach().clone() for p in params])]
        for k in range(steps):
            # a window the networks blow up (None) is skipped
            done = [r for r in (jobs.result(t) for t in ahead[:batch]) if r is not None]
            ahead = ahead[batch:]
            skipped += batch - len(done)
            if done:
                if not all(np.isfinite(r[0]) for r in done):
                    raise SimDiverged("world-model loss is not finite")
                flat = torch.stack([r[2] for r in done])
                mean = flat.nan_to_num(0.0).sum(0) / len(done)  # a window without a parameter's gradient adds 0 to it
                at = 0
                for p in params:
                    has = not bool(flat[:, at].isnan().all())
                    p.grad = mean[at:at + p.numel()].view_as(p).clone() if has else None
                    at += p.numel()
                writer.add_scalar("fit/grad_norm", float(np.mean([r[1] for r in done])), step0 + k)
                opt.step()
                losses.append(float(np.mean([r[0] for r in done])))
                writer.add_scalar("fit/world_model_loss", losses[-1], step0 + k)
            ahead += draw(drawn + batch)
            if (k + 1) % val_every == 0 or k == steps - 1:
                checks.append((k + 1, jobs.val_loss(val, val_len), [p.detach().clone() for p in params]))
        jobs.reserve = 0
        held_out = [(k, sum(jobs.result(t) for t in tickets) / len(val), state)
                    for k, tickets, state in checks]
    finally:
        jobs.close()
    for k, v, _ in held_out[1:]:
        writer.add_scalar("fit/world_model_val_loss", v, step0 + k - 1)
    best_step, best, best_state = min(held_out, key=lambda c: (c[1], c[0]))
    with torch.no_grad():
        for p, b in zip(params, best_state, strict=True):
            p.copy_(b)
    return {"first": held_out[0][1], "last": best, "kept_step": best_step, "skipped_windows": skipped,
            "train_mean": float(np.mean(losses)) if losses else float("nan")}


def _ct_batch(st: Stage3, buf: ReplayBuffer):
    """All buffer transitions as control-transformation training pairs."""
    nq = st.sim.nq_hand
    S = torch.as_tensor(np.concatenate([s[:-1] for s in buf.states]), dtype=torch.float64)
    N = torch.as_tensor(np.concatenate([s[1:] for s in buf.states]), dtype=torch.float64)
    U = torch.as_tensor(np.concatenate(buf.ctrls), dtype=torch.float64)
    with torch.no_grad():
        pts = st.fk.transform_points(S[:, :nq], st.point_body[st.ct_subset], st.point_local[st.ct_subset])
        obj = object_points_world(st.qs, S[:, nq:nq + 3], S[:, nq + 3:nq + 7])
    return S[:, :nq], N[:, :nq], pts, obj, S[:, nq:nq + 7], U


def fit_control(st: Stage3, buf: ReplayBuffer, opt, steps: int, batch: int, rng, writer, step0: int) -> dict:
    """Supervised inverse model on the buffer: which PD targets took the hand from q_t to q_{t+1} there."""
    q_t, q_n, pts, obj, pose, U = _ct_batch(st, buf)
    ct = st.corrected.control
    losses = []
    for k in range(steps):
        idx = torch.as_tensor(rng.integers(len(U), size=min(batch, len(U))))
        # the grip is a fixed part of the transformation: the network learns what is left
        grip = st.corrected.grip(q_n[idx], pose[idx, :3], pose[idx, 3:])
        pred = ct(q_t[idx], q_n[idx], pts[idx], obj[idx], pose[idx]) + grip
        loss = (((pred - U[idx]) / ct.ctrl_scale) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        writer.add_scalar("fit/control_loss", losses[-1], step0 + k)
    return {"first": losses[0], "last": float(np.mean(losses[-max(1, steps // 10):]))}


def optimise_controls(st: Stage3, q_plan: torch.nn.Parameter, opt, steps: int, args, writer, step0: int) -> dict:
    """Adam on the planned hand trajectory in the corrected quasi simulator: track the demo's object motion, stay
    near the transferred hand motion (keypoints), keep out of the object."""
    demo = st.demo
    ref_pos = torch.as_tensor(demo.object_pos, dtype=torch.float64)
    ref_quat = torch.as_tensor(demo.object_quat, dtype=torch.float64)
    with torch.no_grad():
        kp0 = st.fk.site_positions(st.q_init, st.hand.keypoint_sites)
    losses, best = [], None
    # The quasi simulator culls contacts along its last rollout of the same shape (QuasiSim.rollout), so a rollout's
    # figures depend a little on the rollouts before it. Each call starts afresh: otherwise whether the world-model fit
    # ran in this process (--threads 1) or in its copies would change the plan (measured: DexMV Shadow MuJoCo, open-loop
    # replay after stage 3 15.27 vs 15.04 deg, and the MPC after it)
    st.qs._guess = None
    for k in range(steps):
        q = qt.project_qpos(st.hand, q_plan)
        pts = st.fk.transform_points(q, st.point_body, st.point_local)
        if k == 0:  # near the reference object path, with room for the object to stray
            keep = near_points(st, pts.detach(), ref_pos, ref_quat, margin=0.05)
        try:
            out = st.corrected.rollout(pts[:, keep], st.row, ref_pos[0], ref_quat[0], share=pts.shape[1])
            rot_l, rot_deg = _quat_err(out["quat"], ref_quat)
            obj = ((out["pos"] - ref_pos).norm(dim=-1) / 0.01) ** 2 + rot_l / np.deg2rad(5.0) ** 2
            kp = st.fk.site_positions(q, st.hand.keypoint_sites)
            hand = (((kp - kp0).norm(dim=-1) / 0.01) ** 2).mean(-1)
            pen = (st.qs.penetration(pts[:, keep], out["pos"], out["quat"]) / 0.001).square().sum(-1) / pts.shape[1]
            loss = obj.mean() + args.w_hand * hand.mean() + args.w_penetration * pen.mean()
            if not torch.isfinite(loss):
                raise FloatingPointError("control optimisation loss is not finite")
        except FloatingPointError as e:  # the plan stays the best one seen (or unchanged): the loop carries on
            print(f"warning: control optimisation diverged at step {k} ({e}); kept the best plan", file=sys.stderr)
            if best is None:
                return {"first": None, "last": None, "diverged_at": k, "object_pos": ref_pos, "object_quat": ref_quat}
            break
        losses.append(loss.item())
        if best is None or losses[-1] < best[0]:
            best = (losses[-1], q_plan.detach().clone(), out["pos"].detach(), out["quat"].detach(), rot_deg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        writer.add_scalar("ctrl/loss", losses[-1], step0 + k)
        writer.add_scalar("ctrl/rot_err_deg", float(rot_deg.mean()), step0 + k)
    # the contact rollout makes this loss rough: Adam's steps often raise it (measured 176 -> 371 over 8 steps), so
    # the plan keeps the best iterate seen
    loss, q_best, pos, quat, rot_deg = best
    with torch.no_grad():
        q_plan.copy_(q_best)
    return {"first": losses[0], "last": loss, "rot_err_deg": float(rot_deg.mean()),
            "trans_err_cm": float(100 * (pos - ref_pos).norm(dim=-1).mean()), "object_pos": pos, "object_quat": quat}


def build_stage3(transfer: dict, hand, demo, sim: TargetSim, args: Args) -> Stage3:
    """Quasi simulator of transfer.pt (its S, its last curriculum row) on the target scene's table, residual
    networks and control transformation, and the planned hand trajectory's start (transfer.pt's robot_qpos)."""
    targs = transfer.get("args", {}) or {}
    table_top = sim.table_top
    row = dict(transfer["curriculum"][-1]) if transfer.get("curriculum") else None
    qs = qt.QuasiSim(demo.object_vertices, demo.object_faces, demo.fps, substeps=int(targs.get("substeps", 2)),
                     table_z=table_top, sdf_spacing=float(targs.get("sdf_spacing", 0.004)),
                     contact_smoothing=float(targs.get("contact_smoothing", qt.Args.contact_smoothing)),
                     contact_skin=float(targs.get("contact_skin", 0.0)))  # older files: made without one
    qs.set_S({k: torch.as_tensor(v, dtype=torch.float64) for k, v in transfer["S"].items()})
    if args.quasi_mass == "target":
        S = qs.S()
        ratio = sim.object_mass / float(S["mass"])
        qs.set_S(dict(S, mass=S["mass"] * ratio, inertia_diag=S["inertia_diag"] * ratio))
    cfg = replace(args.residual, **SEED_RESIDUAL) if args.seed_sizes else args.residual
    residual = ResidualPhysics(cfg, float(qs.S()["mass"].detach()) * 9.81).double()
    actuated = qt.hand_actuated_joints(hand)
    grip_n = args.grip * sim.object_mass * 9.81
    control = ControlTransform(args.control, sim.nq_hand, actuated, ctrl_scale_of(sim.model), ctrl_gain_of(sim.model),
                               grip_n).double()
    corrected = CorrectedSim(qs, residual, control, row)
    body = torch.as_tensor(transfer["hand_point_body"], dtype=torch.long)
    local = torch.as_tensor(transfer["hand_point_local"], dtype=torch.float64)
    g = torch.Generator().manual_seed(args.seed)
    subset = torch.randperm(len(body), generator=g)[:args.control.hand_points]
    fk = qt.TorchFK(hand)
    corrected.set_hand(fk, body, local, subset)
    return Stage3(hand=hand, demo=demo, sim=sim, qs=qs, fk=fk, point_body=body, point_local=local,
                  ct_subset=subset, row=corrected.row, corrected=corrected,
                  q_init=torch.as_tensor(transfer["robot_qpos"], dtype=torch.float64))


def exploration(ctrl: np.ndarray, n: int, std: float, scale: np.ndarray, rng) -> np.ndarray:
    """n copies of ctrl[1:] (T-1, nu): the first clean, the others with smoothed Gaussian noise."""
    base = np.asarray(ctrl[1:], np.float64)
    noise = rng.normal(size=(n, *base.shape)) * std * scale
    kernel = np.ones(3) / 3
    noise = np.apply_along_axis(lambda x: np.convolve(x, kernel, mode="same"), 1, noise)
    noise[0] = 0
    return base[None] + noise


def evaluate_world_model(st: Stage3, states: list[np.ndarray], length: int, stride: int = 5, S0: dict | None = None
                         ) -> dict:
    """Held-out `length`-frame transitions: final object translation / rotation error of the analytic quasi
    simulator alone (its identified S; and transfer.pt's S0 when given) and with the residual networks, and the
    seed's Fig. 7 shares of the predicted motion that come from the residual (rotation angle, translation, mean
    vertex displacement) relative to the same simulator's analytic part. The figures are also split by whether the
    hand comes within the residual's contact_radius of the object during the transition (mean's "touching" and
    "free"): the residual models contact, and a transition with the hand away is the object alone on the table."""
    rows = []
    nq, radius = st.sim.nq_hand, st.corrected.residual.cfg.contact_radius

    def hand_gap(s: np.ndarray) -> np.ndarray:
        """Per frame of a trajectory, the nearest hand point's distance to the object's surface [m]."""
        f = torch.as_tensor(s, dtype=torch.float64)
        pts = st.fk.transform_points(f[:, :nq], st.point_body, st.point_local)
        d, _ = st.qs.sdf_lookup(st.qs.object_frame(pts, f[:, nq:nq + 3], f[:, nq + 3:nq + 7]).reshape(-1, 3))
        return d.reshape(pts.shape[:2]).amin(1).numpy()

    verts = torch.as_tensor(st.demo.object_vertices, dtype=torch.float64)
    S_fit = {k: v.detach().clone() for k, v in st.qs.S().items()}

    def predict(windows):
        """Per window (states, t0), per model: translation error cm, rotation error deg (length + 1,), predicted
        pos, quat. All windows as one batch; one by one where one diverges (those are left out)."""
        try:
            def run(S, corrected):
                st.qs.set_S(S)
                _, trans, rot, out = world_model_loss(st, windows, length, use_residual=corrected)
                return trans, rot, out["pos"], out["quat"]
            models = dict(analytic=run(S_fit, False), residual=run(S_fit, True))
            if S0 is not None:  # unchanged S (not identified, --lr-S 0) is the analytic rollout itself
                same = all(torch.equal(S0[k], S_fit[k]) for k in S_fit)
                models["S0"] = models["analytic"] if same else run(S0, False)
            return [dict({name: tuple(a[j] for a in m) for name, m in models.items()},
                         touching=bool(gaps[id(s)][t0:t0 + length + 1].min() < radius))
                    for j, (s, t0) in enumerate(windows)]
        except FloatingPointError:
            return [] if len(windows) == 1 else [p for w in windows for p in predict([w])]
        finally:
            st.qs.set_S(S_fit)

    def angle(R):
        return float(torch.rad2deg(torch.arccos(((torch.trace(R) - 1) / 2).clamp(-1, 1))))

    windows = [(s, t0) for s in states for t0 in range(0, len(s) - length, stride)]
    with torch.no_grad():
        gaps = {id(s): hand_gap(s) for s in states}
        predicted = predict(windows) if windows else []
        diverged = len(windows) - len(predicted)  # counted and reported, not averaged in
        for w in predicted:
            (ta, ra, pos_a, quat_a), (tr, rr, pos_r, quat_r) = w["analytic"], w["residual"]
            extra = {} if S0 is None else dict(trans_analytic_S0_cm=float(w["S0"][0][-1]),
                                               rot_analytic_S0_deg=float(w["S0"][1][-1]))
            R0 = qt.quat_to_mat(quat_r[0])
            Ra, Rt = qt.quat_to_mat(quat_a[-1]) @ R0.T, qt.quat_to_mat(quat_r[-1]) @ R0.T
            p0 = pos_r[0]
            ta_, tt_ = pos_a[-1] - p0, pos_r[-1] - p0
            R_res = Rt @ Ra.T
            t_res = tt_ - R_res @ ta_
            v_init = verts @ R0.T + p0
            v_a = verts @ (Ra @ R0).T + pos_a[-1]
            v_t = verts @ (Rt @ R0).T + pos_r[-1]
            p_tot = float((v_t - v_init).norm(dim=-1).mean())
            p_res = float((v_t - v_a).norm(dim=-1).mean())
            rows.append(dict(trans_analytic_cm=float(ta[-1]), trans_residual_cm=float(tr[-1]),
                             rot_analytic_deg=float(ra[-1]), rot_residual_deg=float(rr[-1]),
                             share_rot=angle(R_res) / max(angle(Rt), 1e-9),
                             share_trans=float(t_res.norm() / tt_.norm().clamp(min=1e-12)),
                             share_points=p_res / max(p_tot, 1e-12), touching=w["touching"], **extra))

    def averaged(part: list[dict]) -> dict:
        mean = {k: float(np.mean([r[k] for r in part])) for k in part[0] if k != "touching"} if part else {}
        for kind, unit in (("trans", "cm"), ("rot", "deg")) if part else ():
            a, r = mean[f"{kind}_analytic_{unit}"], mean[f"{kind}_residual_{unit}"]
            mean[f"{kind}_error_cut"] = 1 - r / a if a > 0 else 0.0
            if S0 is not None:
                a0 = mean[f"{kind}_analytic_S0_{unit}"]
                mean[f"{kind}_error_cut_vs_S0"] = 1 - r / a0 if a0 > 0 else 0.0
        return mean

    mean = averaged(rows)
    for name, touching in (("touching", True), ("free", False)):
        part = [r for r in rows if r["touching"] == touching]
        mean[name] = dict(averaged(part), windows=len(part))
    mean["diverged_windows"] = diverged
    return {"mean": mean, "transitions": rows}


def plot_fig7(wm: dict, path: str) -> None:
    """Seed Fig. 7: per held-out transition, the share of the predicted motion that the residual contributes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = wm["transitions"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.arange(len(rows))
    for k, (key, label) in enumerate((("share_rot", "rotation angle"), ("share_trans", "translation"),
                                      ("share_points", "per-vertex displacement"))):
        ax[0].bar(x + (k - 1) * 0.27, [r[key] for r in rows], 0.27, label=label)
    ax[0].set(xlabel="held-out 10-frame transition", ylabel="residual / total", title="share from the residual")
    ax[0].legend(fontsize=8)
    m = wm["mean"]
    ax[1].bar([0, 1], [m["trans_analytic_cm"], m["trans_residual_cm"]], color=["C7", "C3"])
    ax2 = ax[1].twinx()
    ax2.bar([3, 4], [m["rot_analytic_deg"], m["rot_residual_deg"]], color=["C7", "C3"])
    ax[1].set_xticks([0, 1, 3, 4], ["trans\nanalytic", "trans\n+residual", "rot\nanalytic", "rot\n+residual"])
    ax[1].set_ylabel("final translation error [cm]")
    ax2.set_ylabel("final rotation error [deg]")
    ax[1].set_title("world-model error, held-out transitions")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def tracking_score(st: Stage3, states: np.ndarray) -> float:
    """How far a target-simulator rollout (T, nq_hand + 13) is from the demo's object motion: the mean over frames
    of translation / 2 cm + rotation / 10 deg (the S1 success level as the unit)."""
    n = st.sim.nq_hand
    trans_cm = 100 * np.linalg.norm(states[:, n:n + 3] - st.demo.object_pos, axis=-1)
    rot_deg = qt.rotation_error_deg(np.asarray(st.demo.object_quat, np.float64), states[:, n + 3:n + 7])
    return float((trans_cm / 2 + rot_deg / 10).mean())


def run_stage3(st: Stage3, args: Args, writer, log=print) -> dict:
    """The seed A.3 loop. Returns refined PD targets (T, nu), planned q, timing split and training log. The plan
    returned is the one whose clean rollout in the target simulator tracked the demo best (tracking_score): the
    target simulator is the judge, and a control optimisation in an imperfect corrected model can make the plan
    worse there (quickstart, H-res: open-loop rotation error 10.7 -> 22.7 deg)."""
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    sim, corrected = st.sim, st.corrected
    scale = ctrl_scale_of(sim.model)
    buf = ReplayBuffer(args.buffer_size)
    groups = [{"params": list(corrected.residual.parameters()), "lr": args.lr}]
    if args.lr_S > 0:
        groups.append({"params": st.qs.S_parameters(), "lr": args.lr_S})
    opt_res = torch.optim.RAdam(groups)
    opt_ct = torch.optim.RAdam(corrected.control.parameters(), lr=args.ct_lr)
    q_plan = torch.nn.Parameter(st.q_init.clone())
    opt_q = torch.optim.Adam([q_plan], lr=args.ctrl_lr)
    timing = dict(collect_s=0.0, fit_residual_s=0.0, fit_control_s=0.0, optimise_controls_s=0.0)
    cpu = dict(collect_cpu_s=0.0, fit_residual_cpu_s=0.0, fit_control_cpu_s=0.0, optimise_controls_cpu_s=0.0)

    def clock(name, t, c):  # wall and CPU time (the machine is shared: CPU time is the steadier)
        timing[name + "_s"] += time.perf_counter() - t
        cpu[name + "_cpu_s"] += cpu_time() - c
        return time.perf_counter(), cpu_time()

    history, best = [], dict(score=float("inf"))
    obj_pos = torch.as_tensor(st.demo.object_pos, dtype=torch.float64)
    obj_quat = torch.as_tensor(st.demo.object_quat, dtype=torch.float64)
    for it in range(args.iterations):
        with torch.no_grad():
            ctrl = target_ctrl(st, qt.project_qpos(st.hand, q_plan), obj_pos, obj_quat).numpy()
        t, c = time.perf_counter(), cpu_time()
        ctrls = exploration(ctrl, args.rollouts_per_iter, args.explore_std, scale, rng)
        states = collect(sim, ctrls, args.threads)
        buf.add(states, ctrls)
        sampled = ctrl
        score = tracking_score(st, states[0])
        if score < best["score"]:
            best = dict(score=score, iteration=it, ctrl=ctrl, q=qt.project_qpos(st.hand, q_plan).detach().clone(),
                        pos=obj_pos, quat=obj_quat)
        t, c = clock("collect", t, c)
        fit = fit_world_model(st, buf, opt_res, args.fit_steps, args.window, rng, writer, it * args.fit_steps,
                              args.eval_length, reset_every=args.reset_every, grad_norm=args.grad_norm,
                              val_rollouts=args.val_rollouts, batch=args.fit_batch, staleness=args.fit_staleness,
                              processes=args.threads)
        t, c = clock("fit_residual", t, c)
        fitc = fit_control(st, buf, opt_ct, args.ct_steps, args.ct_batch, rng, writer, it * args.ct_steps)
        t, c = clock("fit_control", t, c)
        opt = optimise_controls(st, q_plan, opt_q, args.ctrl_steps, args, writer, it * args.ctrl_steps) \
            if args.ctrl_steps > 0 else {}
        if opt:
            obj_pos, obj_quat = opt.pop("object_pos"), opt.pop("object_quat")
        clock("optimise_controls", t, c)
        row = dict(iteration=it, buffer=len(buf), world_model=fit, control=fitc, controls=opt, target_score=score)
        history.append(row)
        writer.add_scalar("loop/buffer", len(buf), it)
        log(json.dumps(row))
    with torch.no_grad():
        q_final = qt.project_qpos(st.hand, q_plan)
        ctrl = target_ctrl(st, q_final, obj_pos, obj_quat).numpy()
    score = tracking_score(st, collect(sim, ctrl[None, 1:], 1)[0])
    if score < best["score"]:
        best = dict(score=score, iteration=args.iterations, ctrl=ctrl, q=q_final, pos=obj_pos, quat=obj_quat)
    log(json.dumps({"kept_plan_of_iteration": best["iteration"], "target_score": best["score"]}))
    return dict(ctrl=best["ctrl"], q_plan=best["q"].numpy(), object_plan=dict(pos=best["pos"], quat=best["quat"]),
                timing=dict(timing, **cpu), history=history, buffer=buf, sampled_ctrl=sampled,
                kept_iteration=best["iteration"], kept_score=best["score"])


# ==== CHECKPOINT AND CORRECTED SIMULATOR FOR mpc_track.py ====

RESIDUAL_VERSION = 3  # 2: the control transformation holds the PD gains and the grip; 3: the table is TABLE_ROW


def load_transfer(path: str) -> dict:
    if not os.path.isfile(path):
        raise qt.InputError(f"--transfer: {path} not found")
    try:
        tr = torch.load(path, weights_only=True)
    except Exception as e:  # a torn or foreign file
        raise qt.InputError(f"--transfer: {path} is not a readable checkpoint ({e})") from e
    if not isinstance(tr, dict) or tr.get("kind") != "transfer":
        kind = tr.get("kind") if isinstance(tr, dict) else type(tr).__name__
        raise qt.InputError(f"--transfer: {path} is not a transfer.pt (kind={kind!r})")
    missing = [k for k in ("demo", "hand", "hand_params", "robot_qpos", "ctrl", "S", "hand_point_body",
                           "hand_point_local") if k not in tr]
    if missing:
        raise qt.InputError(f"--transfer: {path} lacks keys {missing}")
    return tr


def demo_of(transfer: dict, path: str):
    """The demo window stored in transfer.pt as a Demo."""
    d = transfer["demo"]

    def arr(k, dt):
        return None if d.get(k) is None else np.asarray(d[k], dt)

    return qt.Demo(fps=float(transfer.get("fps", d.get("fps"))), hand_keypoints=arr("hand_keypoints", np.float32),
                   hand_points=arr("hand_points", np.float32), object_pos=arr("object_pos", np.float32),
                   object_quat=arr("object_quat", np.float32), object_vertices=arr("object_vertices", np.float32),
                   object_faces=arr("object_faces", np.int32), source=str(d.get("source", "transfer.pt")),
                   path=str(transfer.get("demo_path", path)))


def load_corrected_sim(residual_path: str) -> CorrectedSim:
    """The corrected quasi simulator of a residual.pt: QuasiSim with the identified S on the target scene's table,
    the residual networks and the control transformation, ready for rollout() and pd_targets()."""
    ck = torch.load(residual_path, weights_only=True)
    if ck.get("kind") != "residual":
        raise qt.InputError(f"{residual_path} is not a residual.pt")
    if ck.get("version") != RESIDUAL_VERSION:
        raise qt.InputError(f"{residual_path}: residual.pt version {ck.get('version')}, this code reads "
                            f"{RESIDUAL_VERSION}: rerun residual_train.py")
    qc = ck["quasi"]
    qs = qt.QuasiSim(qc["vertices"].numpy(), qc["faces"].numpy(), qc["fps"], substeps=qc["substeps"],
                     table_z=qc["table_z"], sdf_spacing=qc["sdf_spacing"], contact_smoothing=qc["contact_smoothing"],
                     contact_skin=qc.get("contact_skin", 0.0))
    qs.set_S(ck["S"])
    net = ck["networks"]
    residual = ResidualPhysics(ResidualConfig(**net["config"]), net["force_scale"]).double()
    residual.load_state_dict(net["state_dict"])
    ctc = ck["control_transform"]
    control = ControlTransform(ControlConfig(**ctc["config"]), ctc["nq"], ctc["actuated"].numpy(),
                               ctc["ctrl_scale"].numpy(), ctc["ctrl_gain"].numpy(), float(ctc["grip_n"])).double()
    control.load_state_dict(ctc["state_dict"])
    cs = CorrectedSim(qs, residual, control, qc["row"])
    h = ck["hand"]
    cs.set_hand(qt.TorchFK(qt.load_hand(h["name"], **h["params"])), h["point_body"], h["point_local"], h["ct_subset"])
    return cs


# ==== MAIN ====


def main(args: Args) -> dict:
    t_start = time.perf_counter()
    torch.set_num_threads(1)  # the loop is many small ops: extra torch threads only contend (measured ~10x)
    torch.manual_seed(args.seed)  # the networks are initialised in build_stage3, before run_stage3 seeds its loop
    if args.sim not in SIMS:
        raise qt.InputError(f"--sim must be one of {SIMS}, got {args.sim!r}")
    if args.grad_norm not in GRAD_NORMS or args.reset_every < 0 or args.iterations < 1:
        raise qt.InputError(f"--grad-norm must be one of {GRAD_NORMS} (got {args.grad_norm!r}), --reset-every >= 0 "
                            f"(got {args.reset_every}), --iterations >= 1 (got {args.iterations})")
    if args.fit_batch < 1 or args.threads < 1 or args.fit_staleness < 0:
        raise qt.InputError(f"--fit-batch and --threads must be >= 1 and --fit-staleness >= 0, got {args.fit_batch}, "
                            f"{args.threads} and {args.fit_staleness}")
    if not args.grip >= 0:
        raise qt.InputError(f"--grip must be >= 0 (times the object's weight), got {args.grip}")
    if args.eval_rollouts < 1 or args.refined_rollouts < 1:
        raise qt.InputError(f"--eval-rollouts and --refined-rollouts must be >= 1 (the held-out figures need "
                            f"rollouts), got {args.eval_rollouts} and {args.refined_rollouts}")
    transfer = load_transfer(args.transfer)
    demo = demo_of(transfer, args.transfer)
    if not demo.has_object:
        raise qt.InputError(f"--transfer: {args.transfer} tracks a clip without an object; stage 3 needs one")
    hand = qt.load_hand(transfer["hand"], **(transfer.get("hand_params") or {}))
    physics = scene_physics(transfer, asdict(args))
    physics_from_kwargs(**physics)  # bad physics options fail here, before the run folder exists
    run = args.run_name or f"residual_train__{args.exp_name}__{args.seed}__{int(time.time())}"
    out_dir = os.path.join("runs", run)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "args.json"), "w") as f:
        json.dump(asdict(args), f, indent=2, sort_keys=True)
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(out_dir)
    sim = build_target_sim(hand, demo, args.sim, q0=np.asarray(transfer["robot_qpos"][0]), **physics)
    ctrl0 = np.asarray(transfer["ctrl"], np.float64)
    t = time.perf_counter()
    before = replay_metrics(sim, demo, hand, ctrl0)
    replay_s = time.perf_counter() - t
    print(json.dumps({"before": before}), flush=True)
    st = build_stage3(transfer, hand, demo, sim, args)
    S0 = {k: v.detach().clone() for k, v in st.qs.S().items()}
    t, c = time.perf_counter(), cpu_time()
    res = run_stage3(st, args, writer)
    stage3_s, stage3_cpu_s = time.perf_counter() - t, cpu_time() - c
    after = replay_metrics(sim, demo, hand, res["ctrl"])
    # Held-out world-model figures on two sets of fresh target rollouts: around the controls the last iteration
    # sampled (the buffer's distribution, fresh noise; its clean copy is in the buffer, so left out), and around the
    # refined controls, which the last control optimisation chose in the corrected simulator and the buffer never
    # saw (there the optimiser exploits the model's errors: quickstart, this default: rot -32 %, trans -49 %).
    rng = np.random.default_rng(args.seed + 1)
    scale = ctrl_scale_of(sim.model)
    held = collect(sim, exploration(res["sampled_ctrl"], args.eval_rollouts + 1, args.explore_std, scale, rng)[1:],
                   args.threads)
    wm = evaluate_world_model(st, list(held), args.eval_length, S0=S0)
    held = collect(sim, exploration(res["ctrl"], args.refined_rollouts, args.explore_std, scale, rng), args.threads)
    wm_refined = evaluate_world_model(st, list(held), args.eval_length, S0=S0)
    plot_fig7(wm, os.path.join(out_dir, "fig7_residual_share.png"))
    for k, v in after.items():
        writer.add_scalar(f"replay_after/{k}", v, 0)
        if k in before:
            writer.add_scalar(f"replay_before/{k}", before[k], 0)
    S = {k: v.detach().clone() for k, v in st.qs.S().items()}
    table_z = st.qs.table_z
    ck = dict(kind="residual", version=RESIDUAL_VERSION, args=asdict(args), transfer=args.transfer, sim=args.sim,
              networks=dict(state_dict=st.corrected.residual.state_dict(), config=asdict(st.corrected.residual.cfg),
                            force_scale=st.corrected.residual.force_scale),
              control_transform=dict(state_dict=st.corrected.control.state_dict(), config=asdict(args.control),
                                     nq=sim.nq_hand, actuated=torch.as_tensor(qt.hand_actuated_joints(hand)),
                                     ctrl_scale=torch.as_tensor(ctrl_scale_of(sim.model)),
                                     ctrl_gain=torch.as_tensor(ctrl_gain_of(sim.model)),
                                     grip_n=float(st.corrected.control.grip_n)),
              ctrl=torch.as_tensor(res["ctrl"]), q_plan=torch.as_tensor(res["q_plan"]), S=S,
              object_plan={k: torch.as_tensor(v) for k, v in res["object_plan"].items()},
              hand=dict(name=hand.name, params=hand.params, point_body=st.point_body, point_local=st.point_local,
                        ct_subset=st.ct_subset),
              quasi=dict(vertices=torch.as_tensor(demo.object_vertices), faces=torch.as_tensor(demo.object_faces),
                         fps=float(demo.fps), substeps=st.qs.substeps, table_z=table_z, row=dict(st.row),
                         sdf_spacing=float(st.qs.sdf["spacing"]), contact_smoothing=1.0 / st.qs.beta,
                         contact_skin=st.qs.skin),
              log=dict(history=res["history"], timing=res["timing"], world_model=wm["mean"],
                       world_model_refined=wm_refined["mean"]))
    qt.save_checkpoint(ck, os.path.join(out_dir, "residual.pt"))
    result = dict(after, before=before, world_model=wm["mean"], world_model_refined=wm_refined["mean"],
                  object_mass_kg=sim.object_mass, quasi_mass_kg=float(S["mass"]),
                  kept_plan=dict(iteration=res["kept_iteration"], target_score=res["kept_score"]),
                  timing=dict(res["timing"], replay_s=replay_s, stage3_s=stage3_s, stage3_cpu_s=stage3_cpu_s),
                  wall_s=time.perf_counter() - t_start, run=out_dir)
    writer.close()
    with open(os.path.join(out_dir, "result.json"), "w") as f:
        json.dump(result, f, sort_keys=True)
    print(json.dumps(result, sort_keys=True))
    return result


if __name__ == "__main__":
    try:
        main(qt.cli(Args))
    except qt.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except (SimDiverged, FloatingPointError) as e:  # the quasi simulator raises FloatingPointError on a NaN state
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
