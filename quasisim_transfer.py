"""Human-to-robot manipulation transfer, stages 1-2: demonstrations, hands, metrics, and the differentiable
parameterized quasi-physical simulator with its physics curriculum (QuasiSim, seed A.2-A.3, C.3; DESIGN.md §3-§5, §7).

    python quasisim_transfer.py --demo synthetic:lift:box --hand shadow --run-name lift_box
    python quasisim_transfer.py --list-demos
    python quasisim_transfer.py --demo ../shared/data/taco/20231104_017.pkl --export-demo taco.npz

Writes runs/<run>/transfer.pt, the input of residual_train.py and mpc_track.py.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import importlib.util
import json
import os
import pathlib
import pickle
import re
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numba
import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import scipy.spatial.transform
import torch
import tqdm
import trimesh
import tyro
from numba.typed import List


@dataclass
class Args:
    # ---- run (H-sim) ----
    run_name: str | None = None
    """output folder name under runs/ (default: CleanRL-style quasisim_transfer__<exp>__<seed>__<time>)"""
    seed: int = 0
    """random seed (numpy and torch)"""
    threads: int = 1
    """torch threads of a transfer run (the rollout is thousands of small ops: more threads only add overhead)"""

    # ---- demonstration (H-data) ----
    demo: str = "synthetic:lift:box"
    """demo-v1 .npz, a DexMV folder, a TACO .pkl, a MediaPipe .pkl, or synthetic:TASK:OBJECT"""
    frames: str | None = None
    """window START:END of the demo's frames (python slice semantics)"""
    list_demos: bool = False
    """print the demos that exist (synthetic TASK:OBJECT pairs, real recordings beside the repo) and exit"""
    export_demo: str | None = None
    """write the loaded (converted, windowed) demo as demo-v1 .npz to this path and exit"""
    render_demo: str | None = None
    """draw the loaded demo (hand skeleton / points, object mesh) into this .mp4 and exit"""
    mano_dir: str | None = None
    """folder with MANO_RIGHT.pkl, only for GRAB / ARCTIC clips (default: $MANO_DIR)"""

    # ---- hand (H-hands) ----
    hand: str = "shadow"
    """robot hand: shadow | eyesight | human"""

    # ---- simulator and curriculum (H-sim) ----
    curriculum: str = "table4"
    """physics curriculum preset: table4 (seed Table 4, 10 simulators) | table5 (Table 5, 7) | none (only the
    stiffest simulator: no point-set stages, the ablation 'w/o curriculum')"""
    curriculum_table: tuple[tuple[float, float, float, float, float, float], ...] | None = None
    """the curriculum itself, overriding the preset: rows of (alpha, d_c [m], k_n [N/m], k_d [N s/m], k_f [N/m], mu);
    stiffnesses are whole-hand values (each of P points gets 1/P); row 1 with alpha > 0 is the point-set stage"""
    # Table 4's last step tightens everything 10x at once, and each of the three alone drops the object that row 8's
    # controls hold (DexMV Shadow, row 8 11.5 deg / 1.4 cm: d_c 0 -> 59.7 / 7.1, 3x k_n -> 71 / 11, 10x k_f -> lost at
    # frame 17). Measured at 1.5 (8 more simulators), Shadow, final row, transfer seeds 0 / 1 / 2, trans cm: DexMV 17.7
    # / 19.7 / 2.2 -> 3.0 / 20.1 / 1.8, TACO 11.2 / 11.3 / 11.3 -> 9.9 / 11.8 / 7.2; but identification then lowers the
    # mass further (DexMV 0.086 -> 0.027 kg), MuJoCo is unchanged (sampling MPC seed 0: TACO 3.01 deg / 1.04 cm -> 2.76
    # / 0.93, DexMV not lifted either way) and the transfer takes ~20 % longer (mean 259 vs 215 s, shared machine).
    # Together with --lr 5e-4 --lr-actuation 5e-3 --contact-skin 0.003 --no-identify-mass, 0 -> 1.5 (transfer seed 0,
    # final row, rot deg / trans cm): DexMV 80.1 / 12.4 -> 32.0 / 1.53 (held to frame 53 of 60), TACO 45.0 / 9.55 ->
    # 56.3 / 6.96; adding --ctrl-iters 100 --patience 25, TACO 45.8 / 6.16 (rows 3-7 5.2 / 0.39, but the simulators from
    # d_c 5 mm on stop after ~30 iterations without progress), 436 s.
    max_stiffening: float = 0.0
    """largest factor by which k_n and k_f may grow from one articulated simulator to the next: where the table jumps
    further, intermediate simulators are inserted (k_n, k_f, k_d geometric, d_c and mu linear), named after the row they
    follow (curriculum_08_1, ...); 0 = the table's rows only (the default: at 1.5 the final row holds the object better
    but MuJoCo does not gain and the transfer takes ~20 % longer)"""
    # Measured: TACO Shadow 20:80, controls optimised at 4 substeps replayed at 1 / 4 / 8 leave the object at frame 30
    # at 0.038 (still on the table) / 0.192 / 0.178 m against the reference 0.190 m; transfers at 4 keep the object
    # through curriculum rows 3-6 (at 1 every row from 3 on lost it by frame 14) and predict MuJoCo's held-out 10 frames
    # 3x better (analytic alone 31.1 deg / 4.13 cm -> 10.3 deg / 1.76 cm). With the compiled simulator the stiffest-row
    # rollout takes 85-94 ms forward + backward at 4 on a 2-core machine whose tiny torch op takes 3.8 us
    # (sweeps/bench_quasisim.sh), stages 1-2 ~90-150 s.
    substeps: int = 4
    """simulator substeps per demo frame. Linearly implicit, so 1 is already stable, but not accurate; 4 keeps the
    object through the curriculum and predicts MuJoCo 3x better, for 4x the work of 1"""
    init_velocity: str = "rest"
    """the object's velocity at frame 0: rest | demo (finite difference of frames 0-1; video pose estimates such as
    the DexMV mustard jump 60-90 deg a frame, which would start the object spinning)"""
    sdf_spacing: float = 0.004
    """object SDF grid spacing [m]. 0.002 does not make the TACO bin's ~1 mm walls solid enough for the last rows
    (Shadow, transfer seed 0, final row 31.4 deg / 10.85 cm -> 32.6 / 11.37, 7 points in contact in row 9; rows 7-8
    lose the bin earlier) and builds the SDF in 164 s instead of 11-30"""
    contact_smoothing: float = 5e-4
    """width [m] of the softplus that switches hand contact on at d_c (gradients reach points that near)"""
    # The TACO bin's ~1 mm walls read >= +0.5 mm on the 4 mm grid, and Table 4's last two rows hold the bin by 5-9
    # points and drop it (not only for that: a lookup that makes such walls solid raised the touching points to 16 and
    # still dropped it). Measured, Shadow, final row, transfer seeds 0 / 1 / 2, trans cm: 0 -> 3 mm TACO 10.9 / 11.0 /
    # 11.8 -> 4.3 / 5.2 / 5.3 (rot 33 -> 34 deg mean), DexMV 4.3 / 19.0 / 19.7 -> 2.4 / 2.0 / 2.5 (rot 22 -> 33: the
    # bottle is carried, no longer left on the table); at 5 mm TACO 2.2 / 3.6 / 2.5 (rot 18), DexMV 3.3 / 2.3 / 14.7
    # (rot 42). In MuJoCo (residual + sampling MPC, seeds 0 / 1 / 2) 0 -> 3 mm: DexMV 0.82 / 0.87 / 1.22 -> 1.10 / 1.53
    # / 19.6 cm (seed 2 not carried), TACO 0.69 / 0.85 / 0.78 -> 1.00 / 0.63 / 1.29 cm with S1 on 1 of 3 seeds (was 3;
    # seed 0's plan no longer lifted the bin: synthesized grasp, MPJPE 25 -> 61 mm): Shadow mean 5.1 deg / 0.87 cm, S3 6
    # / 6 -> 6.8 / 4.19, S3 5 / 6.
    contact_skin: float = 0.0
    """the hand meets the object this far [m] outside its mesh (the SDF minus a constant, in every row; penetration
    figures are then depths below this skin). A wall thinner than about one --sdf-spacing is invisible at d_c = 0
    (trilinear interpolation between grid nodes on its two sides never goes negative); a skin makes it solid, but the
    plan then grips a fatter object and did worse in MuJoCo, so 0 is the default"""
    object_density: float = 400.0
    """kg/m^3 on the object's convex-hull volume: the initial mass of S (identified afterwards)"""
    # Measured at 3000 (Shadow, transfer seed 0, final row rot deg / trans cm, 1000 -> 3000): DexMV 50:110 42.3 / 4.32
    # -> 19.4 / 17.95 (the bottle lost from row 6 on, at frame 28, where 1000 points hold it to frame 44), TACO 20:80
    # 31.4 / 10.85 -> 32.5 / 11.54: row 7 holds the bin to the last frame (9.1 deg / 1.55 cm), but at d_c = 0 only 17.5
    # of the 3000 points touch its walls, with no grip (1000: 5.1, 0 N); 193 / 231 s against 134 / 124 s.
    num_points: int = 1000
    """robot hand surface points (the point set)"""
    human_points: int = 1000
    """human hand surface points (stage 1)"""
    point_iters: int = 60
    """control-optimisation iterations of each point-set stage (human, robot)"""
    ctrl_iters: int = 40
    """control-optimisation iterations per curriculum simulator (seed: 100)"""
    s_iters: int = 15
    """parameter-identification iterations per curriculum simulator, controls fixed (seed: 1000)"""
    # DexMV Shadow 0.28 -> 0.086 kg over Table 4 (the YCB mustard bottle weighs 0.60 kg), TACO 0.63 -> 0.47 kg. Measured
    # without it, Shadow, final row, transfer seeds 0 / 1 / 2, trans cm: DexMV 17.7 / 19.7 / 2.2 -> 3.5 / 3.4 / 2.4
    # (held in all three), TACO 11.2 / 11.3 / 11.3 -> 11.2 / 11.2 / 11.5 (lost either way). The seed's identification
    # stays the default.
    identify_mass: bool = True
    """identify the object's mass and inertia along with its damping (seed); --no-identify-mass keeps them at
    --object-density's. With a kinematic hand only the ratio of contact stiffness to mass is observable, and each
    simulator's identification lowers the mass, undoing part of the curriculum's stiffening; the target simulators of
    stage 3 give the object --object-density's mass either way"""
    # Measured at the seed's 5e-4 (--lr-actuation 5e-3), Shadow, rot deg / trans cm, 2e-3 -> 5e-4: human point set DexMV
    # 50:110 10.1 / 1.59 -> 6.5 / 0.67, TACO 20:80 11.6 / 1.89 -> 3.5 / 0.26; robot point set 6.9 / 1.03 -> 3.7 / 0.28,
    # 5.9 / 1.29 -> 2.6 / 0.24 (transfer seed 0); but the final row is no better (transfer seeds 0 / 1 / 2, trans cm:
    # DexMV 2.2 / 19.4 / 17.1, TACO ~11 either way) and in MuJoCo (residual + sampling MPC) DexMV's bottle was carried
    # on 2 of 3 seeds (1.06 / 19.6 / 0.71 cm) against 3 of 3 at 2e-3 (0.82 / 0.87 / 1.22); TACO 0.81 / 0.62 / 0.64 cm,
    # S1 on 3 of 3 as at 2e-3 (seed 0: 0.69). So 2e-3 stays the default.
    lr: float = 2e-3
    """Adam learning rate of the controls (rad, m; seed: 5e-4). At 2e-3 the point-set stages' losses oscillate and early
    stopping keeps an early iterate; the seed's 5e-4 tracks better there but not in the final row or in MuJoCo"""
    lr_actuation: float = 2e-2
    """Adam learning rate of the per-point actuation of the point-set stages (offset = alpha * a, m)"""
    lr_s: float = 2e-2
    """Adam learning rate of log S during identification"""
    # Measured at 10 (Shadow, final row, rot deg / trans cm, 0 -> 10): DexMV 50:110 transfer seeds 0 / 1 42.3 / 4.32 ->
    # 37.3 / 2.39 (row 9 grips the bottle with 34.5 N instead of 4.8), 15.4 / 18.96 -> 14.0 / 18.87 (dropped either way;
    # rows 5-8 1.5-4.8 cm instead of 9.3-18.6), TACO 20:80 31.4 / 10.85 -> 31.8 / 11.22, for 2-2.5x the time; with
    # --max-stiffening's combination (--lr 5e-4 --lr-actuation 5e-3 --contact-skin 0.003 --no-identify-mass
    # --max-stiffening 1.5) DexMV seeds 0 / 1 / 2 32.0 / 1.53 -> 13.0 / 1.66, 19.3 / 1.85 -> 27.7 / 2.71, 37.9 / 1.57 ->
    # 9.9 / 1.03 (held to the last frame; mean 29.7 / 1.65 -> 16.9 / 1.80), TACO 52.0 / 7.11 (session 22 without: 56.3 /
    # 6.96).
    # Measured and not kept (session 34): a cross-entropy search over the knot offsets (windows of 2 knots in turn,
    # candidates spread 5 mm / 0.03 rad root, 0.05 rad fingers, kept only where the whole clip's loss falls), Shadow,
    # transfer seed 0, on the finished transfer's final row (32 candidates x 4 iterations a window, 145 s): DexMV 50:110
    # 42.3 / 4.32 -> 20.0 / 1.85 (held to the last frame), TACO 20:80 31.4 / 10.85 -> 24.0 / 9.94 (no grip: the thin
    # walls, --contact-skin). Where the final row had already lost the bottle (DexMV seeds 1 / 2, 18.96 / 19.65 cm)
    # 18.31 / 19.30. In every row of the curriculum (16 x 3 a window, from the window before the loss): DexMV seed 0
    # 44.1 / 3.75, seed 1 11.1 / 19.30, for 666 / 510 s against 124 / 112.
    horizon_step: int = 0
    """growing horizon for the curriculum rows' control optimisation: where a row's starting controls lose the object
    from frame L on (lost_frame), the object term first covers frames [0, L + this many), then [0, L' + this many) with
    L' the loss frame reached, and so on to the whole clip, each part up to --ctrl-iters iterations; 0 = the whole clip
    at once (the default: mixed results, 2-2.5x the time). Why: frames after the loss dominate the object term but give
    no gradient (nothing touches the object there), and early stopping sees no progress. A row whose start keeps the
    object is optimised as without it"""
    patience: int = 10
    """early stopping: iterations without a relative improvement of `tol` end an optimisation"""
    tol: float = 1e-3
    """early stopping: relative loss improvement that counts"""
    w_obj: float = 1.0
    """weight of the object tracking term (seed eq. 2)"""
    # DexMV 50:110 frame 0: 63 mm. Measured at 5 (transfer seeds 0 / 1, Shadow, residual + sampling MPC in MuJoCo, rot
    # deg / trans cm / MPJPE mm): quasi-sim final-row MPJPE TACO 20:80 24.1 -> 13.4 mm (seed 0; 20: 10.5), TACO in
    # MuJoCo seed 0 2.18 / 0.69 / 24.8 -> 1.88 / 0.66 / 23.0, seed 1 0.85 cm -> 2.28 / 0.77 / 23.8 (S1 all), but DexMV's
    # bottle is lost on both seeds (0.82 / 0.87 cm -> 18.2 / 19.5 cm: no synthesized grasp from the person-like plan
    # lifts it), so 1 stays.
    w_hand: float = 1.0
    """weight of the hand tracking term (seed eq. 3: keypoints [m]; point correspondences in stage 2). At 1 the rows
    trade the hand for the object (Shadow MPJPE after kinematic retargeting 3.4 mm, final row 24-27 mm); higher keeps
    the hand nearer the person's, but then no grasp lifts DexMV's bottle in MuJoCo"""
    w_smooth: float = 0.1
    """weight of the controls' second differences (per frame^2, m / rad)"""
    w_limit: float = 10.0
    """weight of squared joint-range violations of the raw controls (projected into the ranges anyway)"""
    # At 10 the term is a few thousandths of the object term (0.05-0.1): 50 points 2 cm deep add 2e-4. Measured, Shadow,
    # final row rot deg / trans cm, 10 -> 1e3 / 1e4 / 1e5 at transfer seed 0: DexMV 50:110 42.3 / 4.32 -> 40.9 / 1.78
    # (rows 7-8 carry the bottle to the last frame, 15 deg / 1.6-2.0 cm) / 16.8 / 19.4 / 12.6 / 19.3 (the robot point
    # set 2.0 / 0.8 mm deep instead of 19.9, and no grip from row 7 on), TACO 20:80 31.4 / 10.85 -> 33.6 / 11.49 / 31.0
    # / 11.42 / 35.0 / 11.23. At 1e3 the final row keeps DexMV's bottle on transfer seeds 1 / 2 too (15.4 / 18.96, 9.5 /
    # 19.65 -> 29.5 / 5.56, 42.5 / 3.14), but in MuJoCo (residual + sampling MPC, quickstart.sh's commands) DexMV seeds
    # 0 / 1 / 2 went from 5.39 / 0.82, 9.82 / 0.87, 8.82 / 1.22, S2 on all three, to 12.35 / 1.15 S3, 5.17 / 0.62 S2,
    # 13.15 / 0.90 S3, and TACO seed 0 from 2.18 / 0.69 S1 to 2.21 / 0.98 S2, so 10 stays.
    w_pen: float = 10.0
    """weight of the mean squared penetration depth [m] of hand points inside the object (the squares summed over
    the points that penetrate, divided by all --num-points: small next to the object term at this weight)"""
    w_act: float = 1.0
    """weight of the squared per-point offsets alpha * a [m] (the point set stays near its hand)"""
    # Measured: root acceleration robot point set -> final row 17 -> 45 mm/frame^2 (DexMV 50:110 Shadow), 32 -> 62 (TACO
    # 20:80) at 1; with knots 5 frames apart it stays 17 / 33. In MuJoCo (sampling MPC, both real clips, 3 seeds) 1 ->
    # 5: Shadow 6.78 deg / 10.4 cm -> 8.74 / 4.86 (DexMV's bottle is lifted; TACO loses S2), EyeSight 7.45 / 10.3 ->
    # 4.87 / 1.61; the transfer takes ~2x longer (later early stop).
    knot_every: int = 5
    """the curriculum rows optimise offsets of the controls at knots this many frames apart, linearly interpolated
    between them (1 = every frame on its own). Adam steps every coordinate by ~lr whatever its gradient's size, so
    per-frame controls random-walk on the rows' noisy object gradients; knots keep the motion smooth"""
    resume: bool = True
    """continue a run from runs/NAME/stages.pt (each finished stage is kept)"""
    video: bool = True
    """draw the final stage into runs/NAME/final.mp4"""


# ==== DEMONSTRATIONS ====

# Demo-v1 files (DESIGN.md §3) and converters from every supported source into them. All converters end in one world
# convention: SI units, z up, gravity -z and, for clips with an object, the object resting on the support plane z = 0
# at frame 0 (its lowest vertex touches z = 0, its origin is above the world origin).

DEMO_FORMAT = "demo-v1"
DEMO_REQUIRED_KEYS = ("format", "fps", "hand_keypoints", "source")
DEMO_OBJECT_KEYS = ("object_pos", "object_quat", "object_vertices", "object_faces")
DEMO_OPTIONAL_KEYS = ("hand_points", *DEMO_OBJECT_KEYS)
# parent of each of the 21 keypoints (MANO/MediaPipe order); bone i runs HAND_PARENTS[i] -> i for i >= 1
HAND_PARENTS = (0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
FINGERTIPS = (4, 8, 12, 16, 20)
# wrist -> middle fingertip along the keypoint chain: adults measure ~0.16-0.21 m; outside this the units or the
# joint order are wrong
HAND_LENGTH_RANGE_M = (0.10, 0.30)
MAX_BONE_M = 0.15
QUAT_UNIT_TOL = 1e-3
DEXMV_POOR_FRAMES = 10  # the DexMV folder's first estimates are poor (data README): the converted clip starts after
DEXMV_FPS = 30.0  # not stated by the source (video); 30 fps is the usual camera rate
TACO_FPS = 30.0
MEDIAPIPE_FPS = 30.0
MANO_TIP_VERTICES = (745, 317, 444, 556, 673)  # thumb, index, middle, ring, little: fingertip vertices of MANO topology
# Where the other joints sit along a finger, as multiples of the geodesic distance from its fingertip vertex to its
# web (the crotch between it and its neighbour finger, found topologically: the vertex minimising the larger of the two
# tips' geodesic distances). The palmar web lies about mid proximal phalanx, so with MANO-like phalanx proportions
# (distal+pad : middle : proximal ~ 24 : 22 : 33 mm for the index finger) the DIP, PIP and MCP rings sit at 0.38, 0.74
# and 1.26 web distances. The thumb's web spans its metacarpal: IP at 0.385, MCP at 0.7 of it; its CMC lies on the
# segment thumb MCP -> wrist, MANO_THUMB_CMC_FRACTION of the way. Measured against the MANO-fitted DexMV clip the
# resulting bones are human (see tests/test_demos.py::test_real_clip_measurements).
MANO_RING_AT_WEB = {"dip": 0.38, "pip": 0.74, "mcp": 1.26, "thumb_ip": 0.385, "thumb_mcp": 0.7}
MANO_THUMB_CMC_FRACTION = 0.45
MANO_RING_SIGMA_M = 0.003  # Gaussian width of a "vertex ring" in geodesic distance
# webs each finger's distance is averaged over (pairs of fingers: 0 thumb ... 4 little)
MANO_FINGER_WEBS = (((0, 1),), ((1, 2),), ((1, 2), (2, 3)), ((2, 3), (3, 4)), ((3, 4),))


class InputError(Exception):
    """Bad user input (a file, a field, an option): main prints the message and exits with code 2."""


def cli(args_class):
    """tyro.cli(args_class), every field's --help text one paragraph: tyro 1.0.17 joins a docstring's lines before it
    dedents them, so each indented continuation line kept its line break and the help wrapped raggedly."""
    field_docstring = tyro._docstrings.get_field_docstring
    if not getattr(field_docstring, "reflows", False):
        def reflowed(*a):
            text = field_docstring(*a)
            return None if text is None else re.sub(r"(?<!\n)\n(?!\n)", " ", text)

        reflowed.reflows = True
        tyro._docstrings.get_field_docstring = reflowed
    return tyro.cli(args_class)


@dataclass
class Demo:
    """A human hand(-object) clip in the world frame (z up, metres, quaternions w x y z); see DESIGN.md §3."""

    fps: float
    hand_keypoints: np.ndarray  # (T, 21, 3) float32
    hand_points: np.ndarray | None = None  # (T, P, 3) float32
    object_pos: np.ndarray | None = None  # (T, 3) float32
    object_quat: np.ndarray | None = None  # (T, 4) float32, w x y z
    object_vertices: np.ndarray | None = None  # (V, 3) float32, object frame
    object_faces: np.ndarray | None = None  # (F, 3) int32
    source: str = ""
    path: str = ""

    @property
    def has_object(self) -> bool:
        return self.object_pos is not None

    @property
    def num_frames(self) -> int:
        return int(self.hand_keypoints.shape[0])


def quat_to_mat_np(q: np.ndarray) -> np.ndarray:
    """(..., 4) w x y z -> (..., 3, 3); q need not be normalised."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def mat_to_quat_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion w x y z with w >= 0 (Shepperd's method, branch-free)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # the four candidate solutions; pick per element the one with the largest, well-conditioned denominator
    cand = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                      R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                      R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                      1 - m00 - m11 + m22], -1),
        ],
        -2,
    )
    diag = np.stack([cand[..., 0, 0], cand[..., 1, 1], cand[..., 2, 2], cand[..., 3, 3]], -1)
    best = np.take_along_axis(cand, np.argmax(diag, -1)[..., None, None], -2)[..., 0, :]
    q = best / np.linalg.norm(best, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def bone_lengths(keypoints: np.ndarray) -> np.ndarray:
    """(..., 21, 3) -> (..., 20) lengths of the bones HAND_PARENTS[i] -> i."""
    kp = np.asarray(keypoints)
    return np.linalg.norm(kp[..., 1:, :] - kp[..., list(HAND_PARENTS[1:]), :], axis=-1)


def hand_length(keypoints: np.ndarray) -> float:
    """Median over frames of the wrist -> middle-fingertip chain length (keypoints 0-9-10-11-12), metres."""
    b = bone_lengths(keypoints)
    return float(np.median(b[..., [8, 9, 10, 11]].sum(-1)))


def _check_array(where: str, name: str, x, shape: tuple, kind: str) -> None:
    """shape: ints or None (any); kind: 'f' floating or 'i' integer. Raises InputError naming the field."""
    if not isinstance(x, np.ndarray):
        raise InputError(f"{where}: {name}: expected a numpy array, got {type(x).__name__}")
    ok_kind = x.dtype.kind == "f" if kind == "f" else x.dtype.kind in "iu"
    if not ok_kind:
        raise InputError(f"{where}: {name}: expected {'float' if kind == 'f' else 'integer'} values, got {x.dtype}")
    if x.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, x.shape, strict=True)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise InputError(f"{where}: {name}: expected shape {want}, got {tuple(x.shape)}")
    if kind == "f" and not np.isfinite(x).all():
        raise InputError(f"{where}: {name}: {int((~np.isfinite(x)).sum())} non-finite values (NaN or inf)")


def validate_demo(demo: Demo) -> None:
    """Raises InputError naming the file and the field if `demo` breaks DESIGN.md §3 (shapes, dtypes, finite values,
    unit quaternions, a plausible hand size, a non-empty unbroken mesh)."""
    where = demo.path or demo.source or "demo"
    if not isinstance(demo.fps, int | float | np.number) or not np.isfinite(demo.fps) or not 0 < demo.fps <= 1000:
        raise InputError(f"{where}: fps: expected a frame rate in (0, 1000], got {demo.fps!r}")
    if not isinstance(demo.source, str):
        raise InputError(f"{where}: source: expected a string, got {type(demo.source).__name__}")
    _check_array(where, "hand_keypoints", demo.hand_keypoints, (None, 21, 3), "f")
    T = demo.hand_keypoints.shape[0]
    if T < 2:
        raise InputError(f"{where}: hand_keypoints: a clip needs at least 2 frames, got {T}")
    length = hand_length(demo.hand_keypoints)
    if not HAND_LENGTH_RANGE_M[0] <= length <= HAND_LENGTH_RANGE_M[1]:
        raise InputError(
            f"{where}: hand_keypoints: implausible hand size: wrist-to-middle-tip {length * 100:.1f} cm (expected "
            f"{HAND_LENGTH_RANGE_M[0] * 100:.0f}-{HAND_LENGTH_RANGE_M[1] * 100:.0f} cm; metres and MANO joint order?)"
        )
    longest = float(bone_lengths(demo.hand_keypoints).max())
    if longest > MAX_BONE_M:
        raise InputError(f"{where}: hand_keypoints: a bone is {longest * 100:.1f} cm long in some frame (max "
                         f"{MAX_BONE_M * 100:.0f} cm): broken keypoints")
    if demo.hand_points is not None:
        _check_array(where, "hand_points", demo.hand_points, (T, None, 3), "f")
        if demo.hand_points.shape[1] == 0:
            raise InputError(f"{where}: hand_points: no points")
    present = [k for k in DEMO_OBJECT_KEYS if getattr(demo, k) is not None]
    if present and len(present) != len(DEMO_OBJECT_KEYS):
        missing = sorted(set(DEMO_OBJECT_KEYS) - set(present))
        raise InputError(f"{where}: {missing[0]}: missing (an object needs all of {', '.join(DEMO_OBJECT_KEYS)})")
    if not present:
        return
    _check_array(where, "object_pos", demo.object_pos, (T, 3), "f")
    _check_array(where, "object_quat", demo.object_quat, (T, 4), "f")
    norm_err = np.abs(np.linalg.norm(demo.object_quat.astype(np.float64), axis=-1) - 1)
    if norm_err.max() > QUAT_UNIT_TOL:
        i = int(norm_err.argmax())
        raise InputError(f"{where}: object_quat: not unit at frame {i} (|q| = {1 + norm_err[i]:.4f}; w x y z)")
    _check_array(where, "object_vertices", demo.object_vertices, (None, 3), "f")
    _check_array(where, "object_faces", demo.object_faces, (None, 3), "i")
    V, F = len(demo.object_vertices), len(demo.object_faces)
    if V < 4 or F < 4:
        raise InputError(f"{where}: object_vertices/object_faces: empty mesh ({V} vertices, {F} faces; need >= 4)")
    if demo.object_faces.min() < 0 or demo.object_faces.max() >= V:
        raise InputError(f"{where}: object_faces: vertex indices outside [0, {V}) (broken mesh)")
    extent = float(np.ptp(demo.object_vertices, axis=0).max())
    if not 1e-3 <= extent <= 2.0:
        raise InputError(f"{where}: object_vertices: object size {extent:.4g} m outside [0.001, 2] m (units?)")
    tri = demo.object_vertices.astype(np.float64)[demo.object_faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    if (area > 1e-12).sum() < 4:
        raise InputError(f"{where}: object_faces: fewer than 4 non-degenerate faces (broken mesh)")


def save_demo(demo: Demo, path: str) -> None:
    """Validate and write a demo-v1 .npz atomically (temporary file in the same folder, then rename)."""
    validate_demo(demo)
    arrays = {"format": np.array(DEMO_FORMAT), "fps": np.array(float(demo.fps)), "source": np.array(demo.source),
              "hand_keypoints": demo.hand_keypoints.astype(np.float32)}
    if demo.hand_points is not None:
        arrays["hand_points"] = demo.hand_points.astype(np.float32)
    if demo.has_object:
        arrays.update(object_pos=demo.object_pos.astype(np.float32), object_quat=demo.object_quat.astype(np.float32),
                      object_vertices=demo.object_vertices.astype(np.float32),
                      object_faces=demo.object_faces.astype(np.int32))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _load_npz(path: str, mano_dir: str | None = None) -> Demo:
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:
        raise InputError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise InputError(f"{path}: not an .npz archive (a single array?)")
    with z:
        keys = set(z.files)
        if {"rhand", "object", "framerate"} <= keys:
            return _convert_grab(path, mano_dir)
        missing = [k for k in DEMO_REQUIRED_KEYS if k not in keys]
        if missing:
            raise InputError(f"{path}: {missing[0]}: missing key (a demo-v1 file has {', '.join(DEMO_REQUIRED_KEYS)})")
        extra = sorted(keys - set(DEMO_REQUIRED_KEYS) - set(DEMO_OPTIONAL_KEYS))
        if extra:
            raise InputError(f"{path}: {extra[0]}: unknown key (demo-v1 allows {', '.join(DEMO_REQUIRED_KEYS)}, "
                             f"{', '.join(DEMO_OPTIONAL_KEYS)})")
        a = {}
        for k in keys:
            try:
                a[k] = z[k]
            except Exception as e:
                raise InputError(f"{path}: {k}: unreadable ({type(e).__name__}: {e})") from None
    for k in ("format", "source"):
        if a[k].shape != () or a[k].dtype.kind != "U":
            raise InputError(f"{path}: {k}: expected a string, got {a[k].dtype} array of shape {a[k].shape}")
    if str(a["format"]) != DEMO_FORMAT:
        raise InputError(f"{path}: format: expected {DEMO_FORMAT!r}, got {str(a['format'])!r}")
    if a["fps"].shape != () or a["fps"].dtype.kind not in "fiu":
        raise InputError(f"{path}: fps: expected a number, got {a['fps'].dtype} array of shape {a['fps'].shape}")
    # check dtypes before casting so integer keypoints or float faces are reported, not silently converted
    for k, kind in [("hand_keypoints", "f"), ("hand_points", "f"), ("object_pos", "f"), ("object_quat", "f"),
                    ("object_vertices", "f"), ("object_faces", "i")]:
        if k in a:
            _check_array(path, k, a[k], (None,) * a[k].ndim, kind)
            a[k] = a[k].astype(np.float32 if kind == "f" else np.int32)
    demo = Demo(fps=float(a["fps"]), hand_keypoints=a["hand_keypoints"], hand_points=a.get("hand_points"),
                object_pos=a.get("object_pos"), object_quat=a.get("object_quat"),
                object_vertices=a.get("object_vertices"), object_faces=a.get("object_faces"),
                source=str(a["source"]), path=path)
    validate_demo(demo)
    return demo


# numpy arrays, their dtypes and scalars; containers (dict, list, tuple, str, numbers) need no globals at all
_PICKLE_ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
                   ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
                   ("numpy._core.multiarray", "scalar")}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _PICKLE_ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refuses {module}.{name}: only numpy arrays and builtin containers are allowed")


def restricted_unpickle(path: str, f=None):
    """Unpickle a file (or the rest of an open binary file f) admitting numpy arrays and builtin containers only."""
    try:
        if f is not None:
            return _NumpyOnlyUnpickler(f).load()
        with open(path, "rb") as fh:
            return _NumpyOnlyUnpickler(fh).load()
    except Exception as e:
        raise InputError(f"{path}: not a plain pickle of numpy arrays ({type(e).__name__}: {e})") from None


def _load_npy_restricted(path: str):
    """A .npy file; object arrays (pickled payloads) go through the restricted unpickler instead of allow_pickle."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = header(f)
            if dtype.hasobject:
                return restricted_unpickle(path, f)
            f.seek(0)
            return np.lib.format.read_array(f, allow_pickle=False)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{path}: not a readable .npy file ({type(e).__name__}: {e})") from None


def _rest_window(t: np.ndarray, tol: float = 0.03, min_frames: int = 5) -> slice:
    """Frames from the start while the object stays within `tol` metres of where it started (it is resting). The
    tolerance is wide because video pose estimates jitter by 1-2 cm (DexMV); a longer window averages the resting
    orientation better (gravity estimates from 12 vs 60 frames differ by ~15 deg on the DexMV clip)."""
    start = np.median(t[:min_frames], axis=0)
    moved = np.nonzero(np.linalg.norm(t - start, axis=-1) > tol)[0]
    return slice(0, max(int(moved[0]) if len(moved) else len(t), min_frames))


def _project_rotation(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


def support_frame(vertices, faces, R_obj, t_obj, hand_points, forward=(0.0, 0.0, 1.0)):
    """World frame of a clip recorded in an arbitrary source frame, from the object's resting pose.

    Gravity is not recorded, so it is estimated: the object rests on a plane at the start, so "down" in the object's
    frame is one of its stable resting directions (trimesh.poses.compute_stable_poses on its mesh). Mapped through the
    average resting pose into the source frame, each candidate defines a support plane under the object; the right
    one has the whole recording (hand keypoints and the moving object, every frame) above it, so the candidate with
    the most points above its plane (1 cm tolerance) wins, ties broken by stability. Returns (R_ws (3,3), o (3,),
    info): world point = R_ws @ (p - o); world z is up, the plane is z = 0, the resting object's origin is above the
    world origin, and world x is the source's `forward` axis made horizontal.
    """
    rest = _rest_window(t_obj)
    R_rest = _project_rotation(R_obj[rest].mean(0))
    t_rest = t_obj[rest].mean(0)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    poses, probs = trimesh.poses.compute_stable_poses(mesh, n_samples=1)
    obj_world = np.einsum("tij,vj->tvi", R_obj, vertices[:: max(1, len(vertices) // 200)]) + t_obj[:, None]
    pts = np.concatenate([hand_points.reshape(-1, 3), obj_world.reshape(-1, 3)])
    best = None
    for pose, prob in zip(poses, probs, strict=True):
        if prob < 0.01:
            continue
        up = R_rest @ (pose[:3, :3].T @ np.array([0.0, 0.0, 1.0]))
        h0 = float((vertices @ R_rest.T + t_rest).dot(up).min())
        score = float((pts @ up >= h0 - 0.01).mean())
        if best is None or score > best[0] + 1e-9:
            best = (score, up, h0, float(prob))
    if best is None:
        raise InputError("object mesh: no stable resting pose found (broken mesh?)")
    score, up, h0, prob = best
    x = np.asarray(forward, dtype=np.float64)
    x = x - x.dot(up) * up
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0]) - up[0] * up
    x /= np.linalg.norm(x)
    R_ws = np.stack([x, np.cross(up, x), up])
    o = t_rest + (h0 - t_rest.dot(up)) * up
    return R_ws, o, {"up_in_source": up.tolist(), "points_above_support": score, "rest_frames": rest.stop,
                     "stable_pose_probability": prob}


def _object_demo(fps, kp, hand_points, R_obj, t_obj, vertices, faces, source, path, forward=(0.0, 0.0, 1.0)):
    """Move a clip from its source frame into the world frame of `support_frame` and make the Demo."""
    pts = kp if hand_points is None else hand_points
    R_ws, o, info = support_frame(vertices, faces, R_obj, t_obj, pts, forward)
    source += (f"; world z = source ({', '.join(f'{u:.3f}' for u in info['up_in_source'])}), "
               f"{100 * info['points_above_support']:.1f}% of points above the support")

    def to_world(p):
        return ((p - o) @ R_ws.T).astype(np.float32)

    return as_right_hand(Demo(fps=fps, hand_keypoints=to_world(kp),
                              hand_points=None if hand_points is None else to_world(hand_points),
                              object_pos=to_world(t_obj), object_quat=mat_to_quat_np(R_ws @ R_obj).astype(np.float32),
                              object_vertices=vertices.astype(np.float32), object_faces=faces.astype(np.int32),
                              source=source, path=path))


def left_hand_fraction(keypoints: np.ndarray) -> float:
    """Share of frames whose keypoints are a left hand: a right hand's fingertips curl toward -z of its palm frame
    (palm_frames: z is the back of a right hand), a left hand's toward +z."""
    curl = np.einsum("tji,tkj->tki", palm_frames(keypoints), keypoints[:, [8, 12, 16, 20]] - keypoints[:, :1])
    return float((curl[..., 2].mean(1) > 0.01).mean())


def as_right_hand(demo: Demo) -> Demo:
    """Every robot hand here is a right hand: a clip of a left hand (the TACO sample is one, although its source says
    right) is mirrored across the world's y = 0 plane as a whole — hand, object poses and object mesh — which keeps
    z up, the support under the object and the physics of the scene, and turns the hand into a right one."""
    if left_hand_fraction(demo.hand_keypoints) <= 0.5:
        return demo
    flip = np.array([1.0, -1.0, 1.0], np.float32)
    fields = dict(demo.__dict__, hand_keypoints=demo.hand_keypoints * flip,
                  source=demo.source + "; left hand mirrored across world y = 0 into a right hand")
    if demo.hand_points is not None:
        fields["hand_points"] = demo.hand_points * flip
    if demo.object_pos is not None:
        R = quat_to_mat_np(demo.object_quat.astype(np.float64))
        fields.update(object_pos=demo.object_pos * flip,
                      object_quat=mat_to_quat_np(flip[:, None] * R * flip).astype(np.float32),
                      object_vertices=demo.object_vertices * flip,
                      object_faces=np.ascontiguousarray(demo.object_faces[:, ::-1]))
    return Demo(**fields)


def _numbered(folder: str, prefix: str) -> dict[int, str]:
    out = {}
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if ext == ".npy" and stem.startswith(prefix) and stem[len(prefix):].isdigit():
            out[int(stem[len(prefix):])] = os.path.join(folder, name)
    return out


def _load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:
        raise InputError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: empty mesh")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _convert_dexmv(folder: str) -> Demo:
    """DexMV-style folder: hand_pose/joints_N.npy (hand camera), object_pose/N.npy (pickled {'id': [R|t]}, object
    camera), camera_extrinsics.json (hand_cam_to_object_cam), mesh/*.obj. Drops the first DEXMV_POOR_FRAMES."""
    joints = _numbered(os.path.join(folder, "hand_pose"), "joints_")
    poses = _numbered(os.path.join(folder, "object_pose"), "")
    frames = sorted(set(joints) & set(poses))
    if len(frames) < DEXMV_POOR_FRAMES + 2 or frames != list(range(frames[0], frames[0] + len(frames))):
        raise InputError(f"{folder}: hand_pose/object_pose: need consecutive frames present in both, got "
                         f"{len(joints)} joint and {len(poses)} pose files with {len(frames)} in common")
    frames = frames[DEXMV_POOR_FRAMES:]
    kp = []
    for n in frames:
        j = _load_npy_restricted(joints[n])
        _check_array(joints[n], "joints", j, (21, 3), "f")
        kp.append(j)
    T_obj = []
    for n in frames:
        p = _load_npy_restricted(poses[n])
        p = p.item() if isinstance(p, np.ndarray) and p.dtype.hasobject and p.shape == () else p
        if not isinstance(p, dict) or len(p) != 1:
            raise InputError(f"{poses[n]}: expected a dict with one object's [R|t], got {type(p).__name__}"
                             + (f" with keys {sorted(p)}" if isinstance(p, dict) else ""))
        Rt = next(iter(p.values()))
        _check_array(poses[n], "object pose", Rt, (None, 4), "f")
        if Rt.shape[0] not in (3, 4):
            raise InputError(f"{poses[n]}: object pose: expected (3, 4) or (4, 4), got {Rt.shape}")
        T_obj.append(np.vstack([Rt[:3], [0.0, 0.0, 0.0, 1.0]]))
    ext_path = os.path.join(folder, "camera_extrinsics.json")
    try:
        with open(ext_path) as f:
            E = np.array(json.load(f)["hand_cam_to_object_cam"], dtype=np.float64)
    except Exception as e:
        raise InputError(f"{ext_path}: hand_cam_to_object_cam: unreadable ({type(e).__name__}: {e})") from None
    if E.shape != (4, 4) or not np.isfinite(E).all() or abs(np.linalg.det(E[:3, :3]) - 1) > 1e-2:
        raise InputError(f"{ext_path}: hand_cam_to_object_cam: expected a finite 4x4 rigid transform")
    meshes = sorted(glob.glob(os.path.join(folder, "mesh", "*.obj")))
    if len(meshes) != 1:
        raise InputError(f"{folder}/mesh: expected exactly one .obj object mesh, found {len(meshes)}")
    vertices, faces = _load_mesh(meshes[0])
    T_hand = np.linalg.inv(E) @ np.stack(T_obj)  # object pose in the hand camera (data README)
    R, spin = remove_spin_jitter(np.stack([_project_rotation(r) for r in T_hand[:, :3, :3]]))
    source = (f"dexmv:{os.path.basename(os.path.normpath(folder))} files {frames[0]}..{frames[-1]} "
              f"(fps {DEXMV_FPS:g} assumed)" + (f"; {spin}" if spin else ""))
    # world x follows the camera's optical axis (+z of an OpenCV camera) made horizontal
    return _object_demo(DEXMV_FPS, np.stack(kp).astype(np.float64), None, R, T_hand[:, :3, 3], vertices, faces,
                        source, folder)


def remove_spin_jitter(R: np.ndarray, jump_deg: float = 30.0, min_share: float = 0.1) -> tuple[np.ndarray, str]:
    """Video pose estimators lose a near-symmetric object's spin about its long axis: the DexMV mustard bottle turns
    60-120 degrees about one object axis between frames (thousands of degrees per second), which no hand did. When
    more than `min_share` of the frame-to-frame rotations exceed `jump_deg`, the axis those jumps share (principal
    direction of their rotation vectors, object frame) is found and each frame keeps only the swing of its rotation
    from the previous (fixed) frame: the axis's direction follows the measurement exactly, the spin about it is
    carried over. Returns the rotations and a note for `source` ('' when nothing was changed)."""
    rel = np.einsum("tji,tjk->tik", R[:-1], R[1:])  # R_{t-1}^T R_t, in the object frame
    q_rel = mat_to_quat_np(rel)
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs(q_rel[:, 0]), 0, 1)))
    big = angle > jump_deg
    if big.mean() <= min_share:
        return R, ""
    rotvec = q_rel[big, 1:] * np.sign(q_rel[big, :1])
    axis = np.linalg.svd(rotvec, full_matrices=False)[2][0]
    out = [R[0]]
    for t in range(1, len(R)):
        q = mat_to_quat_np(out[-1].T @ R[t])
        twist = np.concatenate([q[:1], (q[1:] @ axis) * axis])
        twist /= np.linalg.norm(twist)
        swing = quat_to_mat_np(q) @ quat_to_mat_np(twist).T  # q = swing * twist
        out.append(out[-1] @ swing)
    note = (f"spin jitter about object axis ({', '.join(f'{a:.2f}' for a in axis)}) removed: "
            f"{100 * big.mean():.0f}% of frame-to-frame rotations exceeded {jump_deg:g} deg")
    return np.stack(out), note


def mano_keypoints_from_vertices(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """21 MANO-order keypoints from posed MANO-topology vertices (T, 778, 3) without the MANO model.

    Wrist = centroid of the mesh's open wrist boundary. Tips = the MANO_TIP_VERTICES. Other joints = centroids of
    "vertex rings" around the finger: vertices weighted by a Gaussian (MANO_RING_SIGMA_M) in geodesic distance from
    the fingertip vertex, at the distances MANO_RING_AT_WEB (see there). Geodesics run over the mesh's edge graph with
    frame-averaged edge lengths, so each joint is one fixed vertex weighting for the whole clip."""
    T, V, _ = verts.shape
    if V != 778 or faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= V:
        raise InputError(f"hand_verts/hand_faces: expected MANO topology (778 vertices), got {V} vertices and faces "
                         f"{faces.shape}")
    edges_all = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    edges, count = np.unique(edges_all, axis=0, return_counts=True)
    length = np.linalg.norm(verts[:, edges[:, 0]] - verts[:, edges[:, 1]], axis=-1).mean(0)
    graph = scipy.sparse.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(V, V)).tocsr()
    geo = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=list(MANO_TIP_VERTICES))
    web = {pair: int(np.maximum(geo[pair[0]], geo[pair[1]]).argmin()) for pair in sum(MANO_FINGER_WEBS, ())}

    def ring(f, at):
        s = at * np.mean([geo[f, web[pair]] for pair in MANO_FINGER_WEBS[f]])
        w = np.exp(-0.5 * ((geo[f] - s) / MANO_RING_SIGMA_M) ** 2)
        return np.einsum("v,tvc->tc", w / w.sum(), verts)

    kp = np.zeros((T, 21, 3))
    kp[:, 0] = verts[:, np.unique(edges[count == 1])].mean(1)  # wrist: the boundary edges (one face each)
    kp[:, list(FINGERTIPS)] = verts[:, list(MANO_TIP_VERTICES)]
    kp[:, 3], kp[:, 2] = ring(0, MANO_RING_AT_WEB["thumb_ip"]), ring(0, MANO_RING_AT_WEB["thumb_mcp"])
    kp[:, 1] = kp[:, 2] + MANO_THUMB_CMC_FRACTION * (kp[:, 0] - kp[:, 2])
    for f in range(1, 5):
        for k, joint in enumerate(("mcp", "pip", "dip")):
            kp[:, 4 * f + 1 + k] = ring(f, MANO_RING_AT_WEB[joint])
    return kp


def _convert_taco(path: str, d: dict) -> Demo:
    """TACO/GeneOH pickle: posed MANO vertices + object poses (object-to-world) and the object mesh (posed)."""
    want = {"hand_verts": (None, 778, 3), "hand_faces": (None, 3), "obj_pose": (None, 4, 4),
            "obj_verts": (None, None, 3), "obj_faces": (None, 3)}
    for k, shape in want.items():
        if k not in d:
            raise InputError(f"{path}: {k}: missing (a TACO pickle has {', '.join(want)})")
        _check_array(path, k, d[k], shape, "i" if k.endswith("faces") else "f")
    verts = d["hand_verts"].astype(np.float64)
    pose = d["obj_pose"].astype(np.float64)
    T = len(verts)
    if len(pose) != T or len(d["obj_verts"]) != T:
        raise InputError(f"{path}: obj_pose/obj_verts: {len(pose)}/{len(d['obj_verts'])} frames, hand_verts has {T}")
    R = np.stack([_project_rotation(r) for r in pose[:, :3, :3]])
    t = pose[:, :3, 3]
    # the object's own-frame mesh, recovered from frame 0 (world = R v + t); check it explains every frame
    local = (d["obj_verts"][0].astype(np.float64) - t[0]) @ R[0]
    err = np.abs(np.einsum("tij,vj->tvi", R, local) + t[:, None] - d["obj_verts"]).max()
    if err > 1e-3:
        raise InputError(f"{path}: obj_pose: does not reproduce obj_verts (max error {err * 1000:.1f} mm)")
    kp = mano_keypoints_from_vertices(verts, d["hand_faces"].astype(np.int64))
    source = f"taco:{os.path.basename(path)} (keypoints from MANO vertices by vertex rings)"
    return _object_demo(TACO_FPS, kp, verts, R, t, local, d["obj_faces"].astype(np.int64), source, path,
                        forward=(1.0, 0.0, 0.0))


def _convert_mediapipe(path: str, frames: list) -> Demo:
    """MediaPipe world landmarks (list of (21, 3)): hand only, kept in the source's wrist-centred frame (no object,
    so nothing defines gravity)."""
    for i, f in enumerate(frames):
        _check_array(f"{path}[{i}]", "landmarks", f, (21, 3), "f")
    source = f"mediapipe:{os.path.basename(path)} (fps {MEDIAPIPE_FPS:g} assumed, source frame)"
    return as_right_hand(Demo(fps=MEDIAPIPE_FPS, hand_keypoints=np.stack(frames).astype(np.float32), source=source,
                              path=path))


def _need_mano(path: str, dataset: str, mano_dir: str | None, flat_hand_mean: bool):
    """GRAB and ARCTIC store MANO parameters: they need the smplx package and the (separately licensed) MANO files."""
    missing = []
    if importlib.util.find_spec("smplx") is None:
        missing.append("the smplx package (pip install smplx)")
    mano_dir = mano_dir or os.environ.get("MANO_DIR")
    if not mano_dir or not os.path.isfile(os.path.join(mano_dir, "MANO_RIGHT.pkl")):
        missing.append("the MANO model files (MANO_RIGHT.pkl from mano.is.tue.mpg.de, in $MANO_DIR)")
    if missing:
        raise InputError(f"{path}: {dataset} clips store MANO parameters; converting them needs "
                         + " and ".join(missing) + "; neither ships with this project")
    import smplx  # optional dependency, only for GRAB/ARCTIC

    return smplx.create(mano_dir, "mano", is_rhand=True, use_pca=False, flat_hand_mean=flat_hand_mean)


# smplx's 16 MANO joints are wrist, index 1-3, middle 1-3, little 1-3, ring 1-3, thumb 1-3; tips (-1) are vertices
MANO_JOINT_TO_KEYPOINT = (0, 13, 14, 15, -1, 1, 2, 3, -1, 4, 5, 6, -1, 10, 11, 12, -1, 7, 8, 9, -1)


def _mano_keypoints(layer, global_orient, hand_pose, transl, betas=None):
    """MANO forward pass -> (keypoints (T, 21, 3) in MANO/MediaPipe order, vertices (T, 778, 3))."""
    n = len(global_orient)
    betas = None if betas is None else torch.as_tensor(betas, dtype=torch.float32).reshape(1, 10).repeat(n, 1)
    out = layer(global_orient=torch.as_tensor(global_orient, dtype=torch.float32).reshape(n, 3),
                hand_pose=torch.as_tensor(hand_pose, dtype=torch.float32).reshape(n, 45),
                transl=torch.as_tensor(transl, dtype=torch.float32).reshape(n, 3),
                betas=betas)
    verts = out.vertices.detach().numpy().astype(np.float64)
    kp = out.joints.detach().numpy().astype(np.float64)[:, np.maximum(MANO_JOINT_TO_KEYPOINT, 0)]
    kp[:, list(FINGERTIPS)] = verts[:, list(MANO_TIP_VERTICES)]
    return kp, verts


def _convert_grab(path: str, mano_dir: str | None = None) -> Demo:
    """GRAB sequence (grab/sN/<seq>.npz of pickled dicts, GRAB root two folders up): right-hand MANO parameters
    (flat hand mean, average shape: the subject's vtemp is not applied) and the object's axis-angle + translation."""
    layer = _need_mano(path, "GRAB", mano_dir, flat_hand_mean=True)
    with zipfile.ZipFile(path) as zf:
        def member(name):
            with zf.open(name + ".npy") as f:
                version = np.lib.format.read_magic(f)
                (np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0)(f)
                return restricted_unpickle(f"{path}:{name}", f).item()

        rhand, obj = member("rhand"), member("object")
        fps = float(np.load(path, allow_pickle=False)["framerate"])
    p = rhand["params"]
    kp, verts = _mano_keypoints(layer, p["global_orient"], p["fullpose"], p["transl"])
    grab_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(path))))
    vertices, faces = _load_mesh(os.path.join(grab_root, obj["object_mesh"]))
    R = scipy.spatial.transform.Rotation.from_rotvec(obj["params"]["global_orient"]).as_matrix()
    return _object_demo(fps, kp, verts, R, np.asarray(obj["params"]["transl"], np.float64), vertices, faces,
                        f"grab:{os.path.basename(path)}", path)


def _convert_arctic(path: str, mano_dir: str | None = None) -> Demo:
    """ARCTIC raw sequence: <seq>.mano.npy (pickled {'right': {rot, pose, trans, shape}}) with <seq>.object.npy
    ((T, 7): articulation, axis-angle, translation in mm) beside it; the articulated object is taken as rigid (its
    top part's articulation is not represented in demo-v1) and its mesh is looked up as meta/object_vtemp/<name>/
    mesh.obj under the ARCTIC data root (raw_seqs/sNN/ two folders up)."""
    layer = _need_mano(path, "ARCTIC", mano_dir, flat_hand_mean=False)
    mano = _load_npy_restricted(path)
    mano = mano.item() if isinstance(mano, np.ndarray) and mano.dtype.hasobject else mano
    r = mano["right"]
    kp, verts = _mano_keypoints(layer, r["rot"], r["pose"], r["trans"], r["shape"])
    obj = _load_npy_restricted(path.replace(".mano.npy", ".object.npy")).astype(np.float64)
    name = os.path.basename(path).split("_")[0]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(path))))
    vertices, faces = _load_mesh(os.path.join(root, "meta", "object_vtemp", name, "mesh.obj"))
    R = scipy.spatial.transform.Rotation.from_rotvec(obj[:, 1:4]).as_matrix()
    return _object_demo(30.0, kp, verts, R, obj[:, 4:7] / 1000.0, vertices / 1000.0, faces,
                        f"arctic:{os.path.basename(path)}", path)


def parse_frames(frames: str, n: int, where: str = "--frames") -> slice:
    """'START:END' (python slice semantics, either side may be empty or negative) -> slice with >= 2 frames."""
    parts = frames.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, end = (int(p) if p.strip() else None for p in parts)
    except ValueError:
        raise InputError(f"{where}: expected START:END (integers, python slice), got {frames!r}") from None
    sl = slice(start, end)
    if len(range(*sl.indices(n))) < 2:
        raise InputError(f"{where}: {frames!r} selects {len(range(*sl.indices(n)))} of the clip's {n} frames "
                         f"(need >= 2)")
    return sl


def window_demo(demo: Demo, sl: slice, label: str) -> Demo:
    """The frames `sl` of a demo (same world frame; the table stays where the object rested in the full clip)."""
    def cut(x):
        return None if x is None else x[sl]

    out = Demo(fps=demo.fps, hand_keypoints=demo.hand_keypoints[sl], hand_points=cut(demo.hand_points),
               object_pos=cut(demo.object_pos), object_quat=cut(demo.object_quat),
               object_vertices=demo.object_vertices, object_faces=demo.object_faces,
               source=f"{demo.source} frames {label}", path=demo.path)
    validate_demo(out)
    return out


REAL_DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "shared", "data")


def _print_json_line(figures: dict) -> dict:
    """The final JSON line of a command that writes no run folder (export, render, list)."""
    print(json.dumps(figures, sort_keys=True))
    return figures


def list_demos(data_dir: str = REAL_DATA_DIR) -> dict:
    """Print every demo spec that load_demo accepts here: the synthetic TASK:OBJECT pairs and the real recordings
    found in data_dir (DexMV folders, TACO / MediaPipe pickles, demo-v1 files)."""
    synthetic = [f"synthetic:{t}:{o}" for t in SYNTHETIC_TASKS for o in SYNTHETIC_OBJECTS]
    real = []
    if os.path.isdir(data_dir):
        for dirpath, dirnames, filenames in os.walk(data_dir):
            dirnames.sort()
            if "hand_pose" in dirnames and "object_pose" in dirnames:
                real.append(os.path.relpath(dirpath))
                dirnames.clear()
                continue
            real += [os.path.relpath(os.path.join(dirpath, f)) for f in sorted(filenames)
                     if f.endswith((".pkl", ".npz"))]
    for spec in synthetic + real:
        print(spec)
    return _print_json_line({"synthetic": synthetic, "real": real})


def load_demo(spec: str, frames: str | None = None, mano_dir: str | None = None) -> Demo:
    """A demo-v1 .npz, a DexMV folder, a TACO .pkl, a MediaPipe .pkl, a GRAB .npz / ARCTIC .mano.npy (with smplx and
    MANO files), or "synthetic:TASK:OBJECT"; validated, then cut to `frames` ("START:END")."""
    if spec.startswith("synthetic:"):
        parts = spec.split(":")
        if len(parts) != 3:
            raise InputError(f"--demo: expected synthetic:TASK:OBJECT, got {spec!r}")
        demo = synthetic_demo(parts[1], parts[2])
    elif not os.path.exists(spec):
        raise InputError(f"{spec}: no such file or folder")
    elif os.path.isdir(spec):
        if not (os.path.isdir(os.path.join(spec, "hand_pose")) and os.path.isdir(os.path.join(spec, "object_pose"))):
            raise InputError(f"{spec}: a folder demo must be DexMV-style (hand_pose/, object_pose/, "
                             f"camera_extrinsics.json, mesh/)")
        demo = _convert_dexmv(spec)
    elif spec.endswith(".mano.npy"):
        demo = _convert_arctic(spec, mano_dir)
    elif spec.endswith(".npz"):
        demo = _load_npz(spec, mano_dir)
    elif spec.endswith(".pkl"):
        d = restricted_unpickle(spec)
        if isinstance(d, dict) and "hand_verts" in d:
            demo = _convert_taco(spec, d)
        elif isinstance(d, list) and d and all(isinstance(x, np.ndarray) for x in d):
            demo = _convert_mediapipe(spec, d)
        else:
            raise InputError(f"{spec}: unrecognised pickle (expected a TACO dict with hand_verts or a MediaPipe list "
                             f"of (21, 3) arrays), got {type(d).__name__}")
    else:
        raise InputError(f"{spec}: unknown demo type (expected .npz, .pkl, .mano.npy, a DexMV folder or "
                         f"synthetic:TASK:OBJECT)")
    validate_demo(demo)
    return demo if frames is None else window_demo(demo, parse_frames(frames, demo.num_frames), frames)


# ==== HANDS ====

HAND_NAMES = ("shadow", "eyesight", "human")
ROOT_JOINTS = ("root_x", "root_y", "root_z", "root_rx", "root_ry", "root_rz")
DIGITS = ("thumb", "index", "middle", "ring", "little")
# seed eq. 3: five fingertips + three wrist points (wrist, index MCP, little MCP), human keypoint indices
TRACK_SITES = tuple(f"kp_tip_{d}" for d in DIGITS) + ("kp_wrist_0", "kp_wrist_1", "kp_wrist_2")
TRACK_HUMAN_INDEX = (4, 8, 12, 16, 20, 0, 5, 17)
# the human hand's 21 sites, in DESIGN.md §3 order (wrist 0, thumb 1-4, index 5-8, ..., tips 4, 8, 12, 16, 20)
HUMAN_KEYPOINT_SITES = tuple(f"hkp_{i:02d}" for i in range(21))
ASSETS_DIR = pathlib.Path(__file__).resolve().parent / "assets"


@dataclass
class Hand:
    """A floating MJCF hand (DESIGN.md §4): qpos[0:6] = root_x, root_y, root_z, root_rx, root_ry, root_rz, then
    finger joints; position actuators act_<joint> in joint order (ctrl = joint targets, see `hand_ctrl`)."""

    name: str
    spec_xml: str  # MJCF text; meshes (shadow) by absolute path into the installed gymnasium-robotics package
    joint_names: list[str]
    joint_range: np.ndarray  # (nq, 2); +-inf where the model leaves a joint unlimited
    keypoint_sites: list[str]  # tracked keypoints (TRACK_SITES the hand has)
    human_keypoint_index: np.ndarray  # (K,) the human keypoint each site matches
    params: dict  # load_hand(name, **params) rebuilds this hand exactly


@contextlib.contextmanager
def _mujoco_quiet():
    """Silence MuJoCo's warnings about attaching without a name prefix (the source's names are kept on purpose),
    which it would print and append to MUJOCO_LOG.TXT in the working directory."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _add_root(spec: mujoco.MjSpec, name: str, mass: float, radius: float) -> mujoco.MjsBody:
    """Root body with the six virtual joints and their force-limited position actuators. Gains: critically damped
    10 Hz servos for the hand's mass (slides) and for mass * radius^2 (hinges) -- they stand in for an arm."""
    root = spec.worldbody.add_body(name=name)
    omega = 2 * np.pi * 10.0
    for i, jn in enumerate(ROOT_JOINTS):
        slide = i < 3
        axis = np.eye(3)[i % 3]
        root.add_joint(
            name=jn,
            type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE,
            axis=axis,
            damping=0.0,
            armature=0.0 if slide else 1e-3,
        )
        inertia = mass if slide else mass * radius**2
        act = spec.add_actuator(name=f"act_{jn}", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=inertia * omega**2, kv=2 * inertia * omega)
        fmax = 20 * mass * 9.81 if slide else 20 * mass * 9.81 * radius
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-fmax, fmax]
    return root


def _shadow_spec() -> mujoco.MjSpec:
    """Shadow hand of gymnasium-robotics (hand/robot.xml), re-rooted: the forearm is dropped, the wrist body
    (WRJ1, WRJ0 and all fingers) hangs under a floating root oriented like the other hands (at q = 0 the fingers
    point +x, the thumb side is +y, the palm faces -z). Its 24 joints, 20 actuators (renamed act_<joint>, same gains
    and force limits), tendons, contact pairs and touch sensors are kept. The four distal joints FFJ0/MFJ0/RFJ0/
    LFJ0 stay unactuated, coupled to J1 by the model's own tendon constraints T_*J1c, as in the real hand."""
    # located without importing gymnasium_robotics (its import prints deprecation notices)
    package = importlib.util.find_spec("gymnasium_robotics").submodule_search_locations[0]
    hand_dir = pathlib.Path(package).resolve() / "envs" / "assets" / "hand"
    src = mujoco.MjSpec.from_file(str(hand_dir / "reach.xml"))
    # the parent's defaults win on attach; align them so attach has nothing to report
    src.option.iterations = mujoco.MjSpec().option.iterations
    for f in ("njmax", "nconmax", "nuser_jnt", "nuser_site", "nuser_tendon", "nuser_actuator", "nuser_sensor"):
        setattr(src, f, -1)
    mesh_dir = (hand_dir / src.meshdir).resolve()
    spec = mujoco.MjSpec()
    spec.modelname = "shadow_hand"
    spec.compiler.degree = False
    root = _add_root(spec, "hand_root", mass=0.9, radius=0.1)
    root.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005, 0, 0], contype=0, conaffinity=0, group=3, mass=0.05)
    # shadow wrist frame (fingers +z, thumb +x, palm -y) -> root frame (fingers +x, thumb +y, palm -z)
    # and the palm's origin (WRJ0, kp_wrist_0) at the root's origin
    frame = root.add_frame(quat=[0.5, 0.5, 0.5, 0.5])
    with _mujoco_quiet():
        wrist = frame.attach_body(src.body("robot0:wrist"), "", "")
    wrist.pos = [0.0, 0.0, -src.body("robot0:palm").pos[2]]
    # the source's user numbers would make every scene that attaches the hand warn about nuser_* conflicts
    for kind in ("joints", "tendons", "actuators", "sensors", "sites"):
        for el in getattr(spec, kind):
            el.userdata = []
    for f in ("nuser_jnt", "nuser_site", "nuser_tendon", "nuser_actuator", "nuser_sensor"):
        setattr(spec, f, -1)
    # MjSpec references are by name, so the source's names (robot0:...) stay; only actuators are renamed
    for act in spec.actuators:
        if not act.name.startswith("act_"):
            act.name = "act_" + act.target
    for mesh in spec.meshes:
        mesh.file = str(mesh_dir / mesh.file)
    for d, f in zip(DIGITS, ("th", "ff", "mf", "rf", "lf"), strict=True):
        tip = spec.site(f"robot0:S_{f}tip")
        spec.body(f"robot0:{f}distal").add_site(name=f"kp_tip_{d}", pos=tip.pos, size=[0.004, 0, 0], group=3)
    # wrist keypoints: WRJ0's centre (palm origin), index and little MCP joint centres (knuckle origins)
    spec.body("robot0:palm").add_site(name="kp_wrist_0", size=[0.004, 0, 0], group=3)
    spec.body("robot0:ffknuckle").add_site(name="kp_wrist_1", size=[0.004, 0, 0], group=3)
    spec.body("robot0:lfknuckle").add_site(name="kp_wrist_2", size=[0.004, 0, 0], group=3)
    return spec


# Default human hand (right, metres), from the MANO-fitted DexMV clip, in the palm frame: origin at the wrist (0),
# x toward the middle MCP (9), y toward the index side (5 - 17), z = x * y (back of the hand).
HUMAN_PALM = ((0.023, 0.024, -0.018), (0.087, 0.023, -0.006), (0.094, 0.0, 0.0), (0.084, -0.023, -0.002),
              (0.071, -0.040, -0.006))  # keypoints 1 (thumb CMC), 5, 9, 13, 17 (MCPs)
HUMAN_BONES = (0.036, 0.030, 0.030, 0.032, 0.022, 0.025, 0.035, 0.025, 0.025, 0.031, 0.025, 0.025, 0.022, 0.020,
               0.019)  # the 15 phalanx lengths, thumb 1-2, 2-3, 3-4, index 5-6, 6-7, 7-8, ..., little 19-20
# thumb at q = 0: x along its metacarpal (DexMV's mean direction), z (the nail) toward the radial side; the roll about
# the metacarpal was chosen by fit error on the DexMV and MediaPipe clips (scan of -90..90 deg: 1.07 vs 1.29 mm
# mean on DexMV, fewest thumb joints at their limits)
HUMAN_THUMB_FRAME = ((0.70, 0.50, -0.50), (-0.615, 0.784, -0.077))
# joint limits (rad) like a real hand's; flexion is a positive rotation about the phalanx's y (toward the palm),
# abduction about its z (toward the thumb side is positive)
HUMAN_LIMITS = {
    "thumb_cmc_abd": (-0.70, 0.90), "thumb_cmc_flex": (-0.60, 1.20), "thumb_mcp_abd": (-0.35, 0.35),
    "thumb_mcp_flex": (-0.35, 1.20), "thumb_ip": (-0.35, 1.45),
    "index_mcp_abd": (-0.35, 0.45), "middle_mcp_abd": (-0.40, 0.40), "ring_mcp_abd": (-0.45, 0.35),
    "little_mcp_abd": (-0.60, 0.35),
}
for _d in DIGITS[1:]:
    HUMAN_LIMITS.update({f"{_d}_mcp_flex": (-0.50, 1.70), f"{_d}_pip": (-0.10, 1.95), f"{_d}_dip": (-0.35, 1.50)})


def _frame_from(x: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Rotation whose x axis is `x` and whose z axis is the part of `toward` orthogonal to x."""
    x, toward = np.asarray(x, dtype=np.float64), np.asarray(toward, dtype=np.float64)
    x = x / np.linalg.norm(x)
    z = toward - x * (toward @ x)
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _mat2quat(r: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q


def _human_spec(palm, bones) -> mujoco.MjSpec:
    """The license-free MANO-like right hand: a palm (root, keypoints 0, 1, 5, 9, 13, 17 fixed in it as in MANO) and
    15 phalanx bodies with capsules. Finger MCP: abduction then flexion; PIP, DIP: flexion. Thumb CMC: abduction
    then flexion (2 DoF), MCP: abduction + flexion, IP: flexion. Each phalanx frame has x along the bone (straight
    hand at q = 0), z toward the back of the digit. Sizes scale with the palm (middle MCP distance / 94 mm)."""
    palm = np.asarray(palm, dtype=np.float64).reshape(5, 3)
    bones = np.asarray(bones, dtype=np.float64).reshape(5, 3)
    s = np.linalg.norm(palm[2]) / 0.094
    spec = mujoco.MjSpec()
    spec.modelname = "human_hand"
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    root = _add_root(spec, "palm", mass=0.45, radius=0.08)
    site = {"size": [0.004 * s, 0, 0], "group": 3}
    root.add_site(name=HUMAN_KEYPOINT_SITES[0], **site)
    root.add_site(name="kp_wrist_0", **site)
    # contype 1 / conaffinity 0, as in the Shadow model: the hand touches objects and the table but not itself
    # (neighbouring capsules of a real-sized hand overlap at rest, e.g. ring and little finger)
    capsule = {"type": mujoco.mjtGeom.mjGEOM_CAPSULE, "density": 1000.0, "condim": 3, "friction": [1.0, 0.005, 1e-4],
               "contype": 1, "conaffinity": 0}
    # palm: the four metacarpals and the carpus as capsules
    r_palm = 0.011 * s
    for f in range(1, 5):
        root.add_geom(name=f"palm_{DIGITS[f]}", fromto=np.r_[0.25 * palm[f] + [0, 0, -0.002 * s], palm[f]],
                      size=[r_palm, 0, 0], **capsule)
    root.add_geom(name="palm_carpus", fromto=np.r_[0.3 * palm[4], 0.6 * palm[0] + [0, 0, 0.008 * s]],
                  size=[0.013 * s, 0, 0], **capsule)
    radii = np.array([[0.0115, 0.0105, 0.0095], [0.0095, 0.0085, 0.0075], [0.0095, 0.0085, 0.0075],
                      [0.0090, 0.0080, 0.0072], [0.0080, 0.0072, 0.0066]]) * s
    for f, digit in enumerate(DIGITS):
        base = 1 + 4 * f
        if digit == "thumb":
            rot = _frame_from(*HUMAN_THUMB_FRAME)
            names = [("thumb_cmc_abd", "thumb_cmc_flex"), ("thumb_mcp_abd", "thumb_mcp_flex"), ("thumb_ip",)]
        else:
            rot = np.eye(3)
            names = [(f"{digit}_mcp_abd", f"{digit}_mcp_flex"), (f"{digit}_pip",), (f"{digit}_dip",)]
        root.add_site(name=HUMAN_KEYPOINT_SITES[base], pos=palm[f], **site)
        parent, pos, quat = root, palm[f], _mat2quat(rot)
        for k in range(3):
            length = bones[f, k]
            body = parent.add_body(name=f"{digit}_{k + 1}", pos=pos, quat=quat)
            for jn in names[k]:
                axis = [0, 0, 1] if jn.endswith("_abd") else [0, 1, 0]
                body.add_joint(name=jn, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis, range=HUMAN_LIMITS[jn],
                               damping=0.05, armature=1e-4)
            r = radii[f, k]
            end = length - r if k == 2 else length  # the tip keypoint lies on the fingertip's surface
            body.add_geom(name=f"{digit}_{k + 1}", fromto=[0, 0, 0, end, 0, 0], size=[r, 0, 0], **capsule)
            body.add_site(name=HUMAN_KEYPOINT_SITES[base + 1 + k], pos=[length, 0, 0], **site)
            if k == 2:
                body.add_site(name=f"kp_tip_{digit}", pos=[length, 0, 0], **site)
            if digit == "index" and k == 0:
                body.add_site(name="kp_wrist_1", **site)
            if digit == "little" and k == 0:
                body.add_site(name="kp_wrist_2", **site)
            parent, pos, quat = body, [length, 0, 0], [1, 0, 0, 0]
    for j in spec.joints[len(ROOT_JOINTS):]:
        act = spec.add_actuator(name=f"act_{j.name}", target=j.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=2.0, kv=0.05, inheritrange=1.0)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-1.5, 1.5]
    return spec


def load_hand(name: str, **params) -> Hand:
    """Build a hand by name (HAND_NAMES). human: params palm (5x3) and bones (15) in metres (see HUMAN_PALM,
    HUMAN_BONES); shadow and eyesight take no parameters."""
    if name not in HAND_NAMES:
        raise InputError(f"--hand: unknown hand {name!r} (choose from {', '.join(HAND_NAMES)})")
    if name == "human":
        # micrometres: what the MJCF text keeps, so params and model agree exactly
        params = {"palm": np.asarray(params.pop("palm", HUMAN_PALM), float).reshape(5, 3).round(6).tolist(),
                  "bones": np.asarray(params.pop("bones", HUMAN_BONES), float).reshape(15).round(6).tolist(),
                  **params}
    if set(params) - ({"palm", "bones"} if name == "human" else set()):
        raise InputError(f"load_hand({name!r}): unknown parameters {sorted(params)}")
    if name == "shadow":
        with _mujoco_quiet():
            xml = _shadow_spec().to_xml()
    elif name == "human":
        xml = _human_spec(params["palm"], params["bones"]).to_xml()
    else:
        path = ASSETS_DIR / "eyesight_hand.xml"
        if not path.is_file():
            raise InputError(f"hand eyesight: {path} not found")
        xml = path.read_text()
    m = mujoco.MjModel.from_xml_string(xml)
    joints = [m.joint(i).name for i in range(m.njnt)]
    one_dof = (m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE) | (m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    if tuple(joints[:6]) != ROOT_JOINTS or not one_dof.all():
        raise InputError(f"hand {name}: needs root joints {ROOT_JOINTS} first and only hinge/slide joints")
    sites = [s for s in TRACK_SITES if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) >= 0]
    rng = np.where(m.jnt_limited[:, None].astype(bool), m.jnt_range, [-np.inf, np.inf])
    return Hand(
        name=name,
        spec_xml=xml,
        joint_names=joints,
        joint_range=rng.astype(np.float64),
        keypoint_sites=sites,
        human_keypoint_index=np.array([TRACK_HUMAN_INDEX[TRACK_SITES.index(s)] for s in sites], dtype=np.int64),
        params=params,
    )


def hand_spec(hand: Hand) -> mujoco.MjSpec:
    """An editable MjSpec of the hand (attach it into a scene with frame.attach_body(spec.body(...)))."""
    return mujoco.MjSpec.from_string(hand.spec_xml)


def hand_model(hand: Hand) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(hand.spec_xml)


@functools.lru_cache(maxsize=16)
def _hand_info(spec_xml: str) -> dict:
    """What the optimisers need from the compiled model, compiled once per hand."""
    m = mujoco.MjModel.from_xml_string(spec_xml)
    return {"actuated": m.jnt_qposadr[m.actuator_trnid[:, 0]].astype(np.int64), "couplings": _couplings(m)}


def hand_actuated_joints(hand: Hand) -> np.ndarray:
    """(nu,) index into qpos of the joint each actuator drives, in actuator order."""
    return _hand_info(hand.spec_xml)["actuated"].copy()


def hand_ctrl(hand: Hand, q):
    """Joint position targets (..., nu) for a hand configuration q (..., nq) (numpy or torch). For Shadow the
    four coupled distal joints have no actuator; they follow J1 through the tendon coupling."""
    return q[..., hand_actuated_joints(hand)]


def _couplings(m: mujoco.MjModel) -> list[tuple[int, int, float, float, float, float]]:
    """Joint couplings of the model: limited fixed tendons a*q_dep + b*q_drv in a narrow [lo, hi] whose q_dep has no
    actuator (Shadow's T_FFJ1c ...). Returns (dep, drv, a, b, lo, hi) with qpos indices."""
    driven = set(m.actuator_trnid[:, 0].tolist())
    out = []
    for t in range(m.ntendon):
        adr, num = m.tendon_adr[t], m.tendon_num[t]
        if num != 2 or not m.tendon_limited[t] or np.ptp(m.tendon_range[t]) > 0.01:
            continue
        if np.any(m.wrap_type[adr:adr + 2] != mujoco.mjtWrap.mjWRAP_JOINT):
            continue
        (j0, j1), (c0, c1) = m.wrap_objid[adr:adr + 2], m.wrap_prm[adr:adr + 2]
        if (j0 in driven) == (j1 in driven):
            continue
        if j0 in driven:
            (j0, c0), (j1, c1) = (j1, c1), (j0, c0)
        lo, hi = m.tendon_range[t]
        out.append((int(m.jnt_qposadr[j0]), int(m.jnt_qposadr[j1]), float(c0), float(c1), float(lo), float(hi)))
    return out


def project_qpos(hand: Hand, q: torch.Tensor, couple: bool = True) -> torch.Tensor:
    """q (..., nq) clamped into the joint ranges, with coupled joints set from their drivers (Shadow: J0 from J1,
    centred in the tendon band, and J1 limited so the band can be met). Differentiable (through the drivers)."""
    lo = torch.as_tensor(hand.joint_range[:, 0], dtype=q.dtype, device=q.device)
    hi = torch.as_tensor(hand.joint_range[:, 1], dtype=q.dtype, device=q.device)
    q = torch.maximum(torch.minimum(q, hi), lo)
    if not couple:
        return q
    cols = list(q.unbind(-1))
    for dep, drv, a, b, t_lo, t_hi in _hand_info(hand.spec_xml)["couplings"]:
        mid = 0.5 * (t_lo + t_hi)
        d = ((mid - b * cols[drv]) / a).clamp(hand.joint_range[dep, 0], hand.joint_range[dep, 1])
        # where the dependent joint saturates, keep the driver inside the band it allows
        b_lo, b_hi = (t_lo - a * d) / b, (t_hi - a * d) / b
        if b < 0:
            b_lo, b_hi = b_hi, b_lo
        cols[drv] = torch.maximum(torch.minimum(cols[drv], b_hi), b_lo)
        cols[dep] = ((mid - b * cols[drv]) / a).clamp(hand.joint_range[dep, 0], hand.joint_range[dep, 1])
    return torch.stack(cols, -1)


def limit_violations(hand: Hand, q: np.ndarray, tol: float = 1e-6) -> dict:
    """Count joint-range and coupling-tendon violations of a trajectory q (T, nq), measured with MuJoCo itself."""
    m = hand_model(hand)
    d = mujoco.MjData(m)
    q = np.asarray(q, dtype=np.float64).reshape(-1, m.nq)
    lim = m.jnt_limited.astype(bool)
    joint = int(((q[:, lim] < m.jnt_range[lim, 0] - tol) | (q[:, lim] > m.jnt_range[lim, 1] + tol)).sum())
    tendon = 0
    tl = m.tendon_limited.astype(bool)
    if tl.any():
        for qt in q:
            d.qpos[:] = qt
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_tendon(m, d)
            L = d.ten_length[tl]
            tendon += int(((L < m.tendon_range[tl, 0] - tol) | (L > m.tendon_range[tl, 1] + tol)).sum())
    return {"joint_limit_violations": joint, "tendon_limit_violations": tendon}


class TorchFK(torch.nn.Module):
    """Forward kinematics of a hand in torch, read from the compiled MjModel's body tree exactly as mj_kinematics
    does it (body offsets, then each body's joints in order: slides translate along their axis, hinges rotate about
    their anchor; angles relative to qpos0). q (..., nq) -> world pos (..., nbody, 3), rot (..., nbody, 3, 3);
    body 0 is the world. Differentiable, batched over any leading dims, dtype follows q."""

    def __init__(self, hand: Hand | mujoco.MjModel):
        super().__init__()
        m = hand_model(hand) if isinstance(hand, Hand) else hand
        one_dof = (m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE) | (m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
        if not one_dof.all():
            raise ValueError("TorchFK handles hinge and slide joints only")
        self.nq, self.nbody = m.nq, m.nbody
        self.parent = m.body_parentid.tolist()
        rot = np.zeros((m.nbody, 9))
        for b in range(m.nbody):
            mujoco.mju_quat2Mat(rot[b], m.body_quat[b])
        self.register_buffer("body_pos", torch.as_tensor(m.body_pos, dtype=torch.float64))
        self.register_buffer("body_rot", torch.as_tensor(rot.reshape(-1, 3, 3), dtype=torch.float64))
        axis = torch.as_tensor(m.jnt_axis, dtype=torch.float64)
        skew = torch.zeros(m.njnt, 3, 3, dtype=torch.float64)
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
        skew = skew - skew.transpose(1, 2)
        self.register_buffer("jnt_axis", axis)
        self.register_buffer("jnt_pos", torch.as_tensor(m.jnt_pos, dtype=torch.float64))
        self.register_buffer("jnt_skew", skew)
        self.register_buffer("jnt_skew2", skew @ skew)
        self.register_buffer("qpos0", torch.as_tensor(m.qpos0, dtype=torch.float64))
        self.joints = [
            [(j, int(m.jnt_qposadr[j]), m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE)
             for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])]
            for b in range(m.nbody)
        ]
        srot = np.zeros((m.nsite, 9))
        for s in range(m.nsite):
            mujoco.mju_quat2Mat(srot[s], m.site_quat[s])
        self.site_names = [m.site(i).name for i in range(m.nsite)]
        ancestor = np.zeros((m.nbody, m.njnt), dtype=bool)  # joint j moves body b
        for b in range(1, m.nbody):
            ancestor[b] = ancestor[m.body_parentid[b]]
            ancestor[b, m.body_jntadr[b]:m.body_jntadr[b] + m.body_jntnum[b]] = True
        self.register_buffer("ancestor", torch.as_tensor(ancestor))
        self.register_buffer("jnt_slide", torch.as_tensor(m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE))
        self.register_buffer("jnt_qposadr", torch.as_tensor(m.jnt_qposadr, dtype=torch.long))
        self.register_buffer("site_body", torch.as_tensor(m.site_bodyid, dtype=torch.long))
        self.register_buffer("site_pos", torch.as_tensor(m.site_pos, dtype=torch.float64))

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._kinematics(q)[:2]

    def _kinematics(self, q: torch.Tensor):
        """Body poses, and each joint's world axis and anchor (what mj_kinematics calls xaxis, xanchor)."""
        dt = q.dtype
        batch = q.shape[:-1]
        theta = q - self.qpos0.to(dt)
        eye = torch.eye(3, dtype=dt, device=q.device)
        pos = [torch.zeros(*batch, 3, dtype=dt, device=q.device)]
        rot = [eye.expand(*batch, 3, 3)]
        axes, anchors = [], []
        for b in range(1, self.nbody):
            pp, pr = pos[self.parent[b]], rot[self.parent[b]]
            p = pp + pr @ self.body_pos[b].to(dt)
            r = pr @ self.body_rot[b].to(dt)
            for j, adr, slide in self.joints[b]:
                a = theta[..., adr, None, None]
                jp = self.jnt_pos[j].to(dt)
                axes.append(r @ self.jnt_axis[j].to(dt))
                anchors.append(p + r @ jp)
                if slide:
                    p = p + axes[-1] * a[..., 0]
                    continue
                r = r @ (eye + torch.sin(a) * self.jnt_skew[j].to(dt) + (1 - torch.cos(a)) * self.jnt_skew2[j].to(dt))
                p = anchors[-1] - r @ jp
            pos.append(p)
            rot.append(r)
        return torch.stack(pos, -2), torch.stack(rot, -3), torch.stack(axes, -2), torch.stack(anchors, -2)

    def site_jacobian(self, q: torch.Tensor, site_names) -> tuple[torch.Tensor, torch.Tensor]:
        """Site positions (..., K, 3) and their analytic Jacobian d pos / d qpos (..., K, 3, nq): a slide moves a
        site along its axis, a hinge about its anchor (axis x (site - anchor)), for the joints above the site."""
        pos, rot, axis, anchor = self._kinematics(q)
        idx = torch.as_tensor(self.site_index(site_names), device=q.device)
        body = self.site_body[idx]
        x = pos[..., body, :] + torch.einsum("...kij,kj->...ki", rot[..., body, :, :], self.site_pos[idx].to(q.dtype))
        lever = torch.where(self.jnt_slide[:, None], 0.0, x[..., :, None, :] - anchor[..., None, :, :])
        axis = axis[..., None, :, :].expand_as(lever)
        jac = torch.where(self.jnt_slide[:, None], axis, torch.linalg.cross(axis, lever))  # (..., K, njnt, 3)
        jac = jac * self.ancestor[body][..., None].to(q.dtype)
        out = torch.zeros(*jac.shape[:-3], len(idx), 3, self.nq, dtype=q.dtype, device=q.device)
        out[..., self.jnt_qposadr] = jac.transpose(-1, -2)
        return x, out

    def site_index(self, names) -> list[int]:
        missing = [n for n in names if n not in self.site_names]
        if missing:
            raise KeyError(f"hand has no sites {missing}")
        return [self.site_names.index(n) for n in names]

    def site_positions(self, q: torch.Tensor, site_names) -> torch.Tensor:
        """World positions (..., K, 3) of the named sites."""
        idx = torch.as_tensor(self.site_index(site_names), device=q.device)
        return self.transform_points(q, self.site_body[idx], self.site_pos[idx].to(q.dtype))

    def transform_points(self, q: torch.Tensor, body_index: torch.Tensor, local_points: torch.Tensor) -> torch.Tensor:
        """Points given in their bodies' frames (P,) / (P, 3) -> world (..., P, 3), e.g. sample_surface_points'."""
        pos, rot = self(q)
        body_index = torch.as_tensor(body_index, device=q.device)
        local = torch.as_tensor(local_points, dtype=q.dtype, device=q.device)
        return pos[..., body_index, :] + torch.einsum("...pij,pj->...pi", rot[..., body_index, :, :], local)


def _geom_area(m: mujoco.MjModel, g: int) -> float:
    t, s = mujoco.mjtGeom(int(m.geom_type[g])), m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return 4 * np.pi * s[0] ** 2
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return 4 * np.pi * s[0] ** 2 + 4 * np.pi * s[0] * s[1]
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return 2 * np.pi * s[0] ** 2 + 4 * np.pi * s[0] * s[1]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        v, f = _mesh_arrays(m, g)
        return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
    raise ValueError(f"sample_surface_points: geom type {t} of geom {m.geom(g).name!r} not supported")


def _mesh_arrays(m: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray]:
    """A mesh geom's vertices (in the geom frame) and faces."""
    k = m.geom_dataid[g]
    v = m.mesh_vert[m.mesh_vertadr[k]:m.mesh_vertadr[k] + m.mesh_vertnum[k]]
    f = m.mesh_face[m.mesh_faceadr[k]:m.mesh_faceadr[k] + m.mesh_facenum[k]]
    return v.astype(np.float64), f.astype(np.int64)


def _sample_geom(m: mujoco.MjModel, g: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform (by area) on a geom's surface, in the geom frame."""
    t, s = mujoco.mjtGeom(int(m.geom_type[g])), m.geom_size[g]

    def sphere_dirs(k):
        d = rng.normal(size=(k, 3))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return s[0] * sphere_dirs(n)
    if t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
        r, h = s[0], s[1]
        side = 4 * np.pi * r * h
        ends = 4 * np.pi * r**2 if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 2 * np.pi * r**2
        on_side = rng.random(n) < side / (side + ends)
        phi = rng.uniform(0, 2 * np.pi, n)
        p = np.stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-h, h, n)], axis=1)
        k = int((~on_side).sum())
        if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            cap = r * sphere_dirs(k)  # the two hemispheres together make one sphere, split by the sign of z
            cap[:, 2] += np.sign(cap[:, 2]) * h
        else:
            rho, ang = r * np.sqrt(rng.random(k)), rng.uniform(0, 2 * np.pi, k)
            cap = np.stack([rho * np.cos(ang), rho * np.sin(ang), h * rng.choice([-1.0, 1.0], k)], axis=1)
        p[~on_side] = cap
        return p
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        face_area = np.array([s[1] * s[2], s[0] * s[2], s[0] * s[1]]).repeat(2)
        face = rng.choice(6, size=n, p=face_area / face_area.sum())
        p = rng.uniform(-1, 1, size=(n, 3)) * s
        axis = face // 2
        p[np.arange(n), axis] = s[axis] * np.where(face % 2 == 0, 1.0, -1.0)
        return p
    v, f = _mesh_arrays(m, g)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(f), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    return a + u[:, None] * (b - a) + w[:, None] * (c - a)


def _inside_geom(m: mujoco.MjModel, g: int, p: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Which points p (geom frame) lie strictly inside geom g (meshes: inside their convex hull, as MuJoCo
    collides them)."""
    t, s = mujoco.mjtGeom(int(m.geom_type[g])), m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.linalg.norm(p, axis=1) < s[0] - eps
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        z = np.clip(p[:, 2], -s[1], s[1])
        return np.linalg.norm(p - np.c_[np.zeros((len(p), 2)), z], axis=1) < s[0] - eps
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return (np.linalg.norm(p[:, :2], axis=1) < s[0] - eps) & (np.abs(p[:, 2]) < s[1] - eps)
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return np.all(np.abs(p) < s[:3] - eps, axis=1)
    v, _ = _mesh_arrays(m, g)
    hull = scipy.spatial.ConvexHull(v)
    return np.all(p @ hull.equations[:, :3].T + hull.equations[:, 3] < -eps, axis=1)


def _geom_frame(m: mujoco.MjModel, g: int) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, m.geom_quat[g])
    return r.reshape(3, 3)


def sample_surface_points(hand: Hand, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """n points spread uniformly (by area) over the hand's collision geometry (geoms with contype or conaffinity:
    spheres, capsules, cylinders, boxes, meshes), in their bodies' frames: (body_index (n,) long, local (n, 3)).
    Points buried inside another collision geom of the same body are dropped, so the set covers the outer surface.
    Move them with TorchFK.transform_points."""
    m = hand_model(hand)
    geoms = np.flatnonzero((m.geom_contype | m.geom_conaffinity) != 0)
    if n <= 0 or len(geoms) == 0:
        raise ValueError(f"sample_surface_points: need n > 0 and collision geoms (hand {hand.name}, n={n})")
    rng = np.random.default_rng(seed)
    area = np.array([_geom_area(m, g) for g in geoms])
    bodies, points = [], []
    total = 0
    while total < n:
        counts = rng.multinomial(2 * n, area / area.sum())
        for g, k in zip(geoms, counts, strict=True):
            if k == 0:
                continue
            p = _sample_geom(m, g, int(k), rng)
            rg = _geom_frame(m, g)
            local = p @ rg.T + m.geom_pos[g]  # body frame
            keep = np.ones(len(p), dtype=bool)
            for h in geoms[(m.geom_bodyid[geoms] == m.geom_bodyid[g]) & (geoms != g)]:
                keep &= ~_inside_geom(m, h, (local - m.geom_pos[h]) @ _geom_frame(m, h))
            bodies.append(np.full(int(keep.sum()), m.geom_bodyid[g]))
            points.append(local[keep])
            total += int(keep.sum())
    bodies, points = np.concatenate(bodies), np.concatenate(points)
    pick = np.sort(rng.choice(len(bodies), size=n, replace=False))
    return torch.as_tensor(bodies[pick], dtype=torch.long), torch.as_tensor(points[pick], dtype=torch.float32)


HUMAN_BONE_PAIRS = ((1, 2), (2, 3), (3, 4), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12), (13, 14), (14, 15),
                    (15, 16), (17, 18), (18, 19), (19, 20))


def _check_keypoints(keypoints, what: str) -> np.ndarray:
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (21, 3) or len(kp) == 0:
        raise InputError(f"{what}: hand keypoints must be (T, 21, 3), got {kp.shape}")
    if not np.isfinite(kp).all():
        raise InputError(f"{what}: hand keypoints contain NaN or inf")
    return kp


def palm_frames(keypoints: np.ndarray) -> np.ndarray:
    """(T, 3, 3) palm frames of human keypoints (T, 21, 3), columns x (wrist -> middle MCP), y (little -> index MCP,
    orthogonalised), z = x * y (back of a right hand): the human hand's root frame."""
    x = keypoints[:, 9] - keypoints[:, 0]
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = keypoints[:, 5] - keypoints[:, 17]
    y = y - x * (y * x).sum(-1, keepdims=True)
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def human_hand_params(keypoints: np.ndarray) -> dict:
    """The human hand's shape for a clip: palm keypoints (1, 5, 9, 13, 17) in the palm frame and the 15 phalanx
    lengths, each the median over frames (robust to the poor frames of video estimates)."""
    kp = _check_keypoints(keypoints, "human_hand_params")
    local = np.einsum("tji,tkj->tki", palm_frames(kp), kp - kp[:, :1])
    bones = [np.median(np.linalg.norm(kp[:, a] - kp[:, b], axis=-1)) for a, b in HUMAN_BONE_PAIRS]
    return {"palm": np.median(local[:, [1, 5, 9, 13, 17]], axis=0).tolist(), "bones": [float(b) for b in bones]}


def _euler_xyz(r: np.ndarray) -> np.ndarray:
    """Angles (..., 3) of R = Rx(a) Ry(b) Rz(c) -- root_rx, root_ry, root_rz applied in sequence."""
    a = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
    b = np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0))
    c = np.arctan2(-r[..., 0, 1], r[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def _root_init(hand: Hand, fk: TorchFK, q_rest: np.ndarray, robot_sites, human_points: np.ndarray) -> np.ndarray:
    """Per-frame root pose (T, 6) placing the hand's sites (at q_rest, root at zero) onto human points (T, K, 3) by
    a rigid least-squares fit (Kabsch); angles unwrapped over time and shifted by 2 pi into the root's range."""
    src = fk.site_positions(torch.as_tensor(q_rest), robot_sites).numpy()
    cs, ch = src.mean(0), human_points.mean(1)
    h = np.einsum("ki,tkj->tij", src - cs, human_points - ch[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, 1, 2) @ np.swapaxes(u, 1, 2)))
    fix = np.ones((len(h), 3))
    fix[:, 2] = d
    r = np.swapaxes(vt, 1, 2) @ (fix[:, :, None] * np.swapaxes(u, 1, 2))
    ang = np.unwrap(_euler_xyz(r), axis=0)
    lo, hi = hand.joint_range[3:6, 0], hand.joint_range[3:6, 1]
    finite = np.isfinite(lo) & np.isfinite(hi)
    centre = np.where(finite, 0.5 * (np.where(finite, lo, 0.0) + np.where(finite, hi, 0.0)), 0.0)
    ang -= 2 * np.pi * np.round((ang.mean(0) - centre) / (2 * np.pi))
    return np.concatenate([ch - np.einsum("tij,j->ti", r, cs), ang], axis=1)


def _track_sites(hand: Hand, fk: TorchFK, q0: np.ndarray, sites, target: np.ndarray, weight: np.ndarray, iters: int,
                 smooth: float) -> tuple[np.ndarray, float]:
    """Joint trajectory (T, nq) whose sites follow target (T, K, 3), all frames at once: projected Levenberg-Marquardt
    on the weighted keypoint residuals (mm) plus a temporal smoothness residual sqrt(smooth) * L * (q_t - mean of
    q_t-1, q_t+1), neighbours taken from the previous iterate (L: 1000 mm per m for slides, 50 mm per rad for
    hinges, roughly a phalanx's lever). Analytic Jacobians (TorchFK.site_jacobian); joint limits and couplings by
    projection after every step, so no iterate leaves them. Returns q and the final mean cost per frame."""
    T, nq = q0.shape
    q = project_qpos(hand, torch.as_tensor(q0, dtype=torch.float64), couple=False)
    tgt = torch.as_tensor(target * 1000.0, dtype=torch.float64)
    sw = torch.as_tensor(np.sqrt(weight / weight.mean()), dtype=torch.float64)[:, None]
    scale = torch.where(fk.jnt_slide, 1000.0, 50.0).to(torch.float64)[torch.argsort(fk.jnt_qposadr)]
    couplings = _hand_info(hand.spec_xml)["couplings"]
    lo = torch.as_tensor(hand.joint_range[:, 0])
    hi = torch.as_tensor(hand.joint_range[:, 1])

    def residual(qp, jacobian=False):
        qe = project_qpos(hand, qp)
        if not jacobian:
            return ((fk.site_positions(qe, sites) * 1000.0 - tgt) * sw).reshape(T, -1), None
        x, jac = fk.site_jacobian(qe, sites)
        jac = jac * 1000.0 * sw[..., None]  # (T, K, 3, nq)
        for dep, drv, a, b, _, _ in couplings:  # chain rule through q_dep = (c - b q_drv) / a while unsaturated
            free = ((qe[:, dep] > lo[dep]) & (qe[:, dep] < hi[dep])).to(jac.dtype)[:, None, None]
            jac[..., drv] += free * (-b / a) * jac[..., dep]
            jac[..., dep] = 0.0
        return ((x * 1000.0 - tgt) * sw).reshape(T, -1), jac.reshape(T, -1, nq)

    def neighbours(qp):
        if T == 1:
            return qp
        return 0.5 * (torch.cat([qp[1:2], qp[:-1]]) + torch.cat([qp[1:], qp[-2:-1]]))

    with _torch_threads(IK_TORCH_THREADS):
        q, cost = _lm_loop(hand, q, residual, neighbours, scale, smooth, iters, lo, hi)
    if not torch.isfinite(q).all():
        raise RuntimeError(f"IK of hand {hand.name} diverged (non-finite joint values)")
    return project_qpos(hand, q).numpy(), float(cost.mean())


# The IK's tensors are small (frames x a few dozen joints): intra-op threads only add synchronisation, which on the
# shared 2-core machine made it many times slower (sweeps/bench_hands.sh measures the ratio).
IK_TORCH_THREADS = 1


@contextlib.contextmanager
def _torch_threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _lm_loop(hand, q, residual, neighbours, scale, smooth, iters, lo, hi):
    """Levenberg-Marquardt iterations of _track_sites, with a damping factor and an accept test per frame."""
    T, nq = q.shape
    ss = float(np.sqrt(smooth))
    eye = torch.eye(nq, dtype=torch.float64)
    lam = torch.full((T, 1, 1), 1e-3, dtype=torch.float64)
    cost = torch.zeros(T, dtype=torch.float64)
    for _ in tqdm.trange(iters, desc=f"IK {hand.name}", leave=False, disable=T * iters < 20_000):
        r, jac = residual(q, jacobian=True)
        mean = neighbours(q)
        rs = ss * scale * (q - mean)
        cost = (r**2).sum(1) + (rs**2).sum(1)
        g = (jac.transpose(1, 2) @ r[..., None])[..., 0] + ss * scale * rs
        # joints held at a limit by a gradient pushing outward leave the step (projected LM's active set)
        held = ((q <= lo + 1e-9) & (g > 0)) | ((q >= hi - 1e-9) & (g < 0))
        jac = jac * (~held)[:, None, :]
        g = torch.where(held, 0.0, g)
        h = jac.transpose(1, 2) @ jac + torch.diag(smooth * scale**2)
        damp = lam * (torch.diag_embed(torch.diagonal(h, dim1=1, dim2=2)) + 1e-6 * eye)
        q_new = project_qpos(hand, q - torch.linalg.solve(h + damp, g), couple=False)
        r_new, _ = residual(q_new)
        cost_new = (r_new**2).sum(1) + ((ss * scale * (q_new - mean)) ** 2).sum(1)
        better = cost_new < cost
        q = torch.where(better[:, None], q_new, q)
        cost = torch.where(better, cost_new, cost)
        lam = torch.where(better[:, None, None], lam / 3, lam * 4).clamp(1e-9, 1e6)
    return q, cost


def _rest_pose(hand: Hand, n: int) -> np.ndarray:
    lo, hi = hand.joint_range[:, 0], hand.joint_range[:, 1]
    q = np.clip(np.zeros(len(lo)), lo, hi)
    return np.repeat(q[None], n, axis=0)


def fit_human_hand(keypoints, iters: int = 25, smooth: float = 0.1) -> tuple[Hand, np.ndarray, dict]:
    """The seed's 'dynamic MANO' step without MANO: the human hand scaled to the clip (human_hand_params), then IK of
    all 21 keypoints over all frames at once (joint limits, temporal smoothness). Returns (hand, q (T, nq), info)
    with the keypoint error after fitting (mm, mean and max) and the fit's frames per second."""
    kp = _check_keypoints(keypoints, "fit_human_hand")
    t0 = time.perf_counter()
    hand = load_hand("human", **human_hand_params(kp))
    fk = TorchFK(hand)
    q0 = _rest_pose(hand, len(kp))
    # the palm is rigid and its keypoints are the root frame's: the root starts from the observed palm pose
    q0[:, :6] = _root_init(hand, fk, q0[0], [HUMAN_KEYPOINT_SITES[i] for i in (0, 1, 5, 9, 13, 17)],
                           kp[:, [0, 1, 5, 9, 13, 17]])
    q, loss = _track_sites(hand, fk, q0, HUMAN_KEYPOINT_SITES, kp, np.ones(21), iters, smooth)
    wall = time.perf_counter() - t0
    err = np.linalg.norm(fk.site_positions(torch.as_tensor(q), HUMAN_KEYPOINT_SITES).numpy() - kp, axis=-1) * 1000
    # a right hand's fingers curl toward -z of its palm frame; mostly +z means mirrored (left-hand) keypoints
    curl = np.einsum("tji,tkj->tki", palm_frames(kp), kp[:, [8, 12, 16, 20]] - kp[:, :1])[..., 2].mean(1)
    info = {
        "keypoint_err_mean_mm": float(err.mean()),
        "keypoint_err_max_mm": float(err.max()),
        "keypoint_err_p95_mm": float(np.percentile(err, 95)),
        "keypoint_err_per_joint_mm": err.mean(0).round(2).tolist(),
        "mirrored_frames_fraction": float((curl > 0.01).mean()),
        "frames": len(kp),
        "frames_per_s": len(kp) / wall,
        "wall_s": wall,
        "iters": iters,
        "loss": loss,
        **limit_violations(hand, q),
    }
    return hand, q, info


def _jerk(x: np.ndarray, fps: float) -> float:
    """Mean norm over the last axis of the third difference of x (T, ..., D) along time, in units per s^3."""
    if len(x) < 4:
        return 0.0
    return float(np.linalg.norm(np.diff(x, n=3, axis=0) * fps**3, axis=-1).mean())


def retarget(hand: Hand, human_keypoints, iters: int = 25, smooth: float = 0.1, fps: float = 30.0
             ) -> tuple[np.ndarray, dict]:
    """Kinematic retargeting with the seed's sparse correspondences (A.3): the hand's keypoint sites (fingertips it
    has + 3 wrist points) track the human keypoints they match, all frames at once, joint limits and couplings held
    by projection (zero violations), temporally smooth. Returns q (T, nq) and info: fingertip and wrist errors (mm),
    limit violations counted by MuJoCo, jerk of the robot's fingertips and of the human's (m/s^3) and of the
    finger joints (rad/s^3)."""
    kp = _check_keypoints(human_keypoints, "retarget")
    t0 = time.perf_counter()
    fk = TorchFK(hand)
    target = kp[:, hand.human_keypoint_index]
    q0 = _rest_pose(hand, len(kp))
    wrist = [i for i, s in enumerate(hand.keypoint_sites) if s.startswith("kp_wrist")]
    q0[:, :6] = _root_init(hand, fk, q0[0], [hand.keypoint_sites[i] for i in wrist], target[:, wrist])
    q, loss = _track_sites(hand, fk, q0, hand.keypoint_sites, target, np.ones(len(hand.keypoint_sites)), iters,
                           smooth)
    wall = time.perf_counter() - t0
    x = fk.site_positions(torch.as_tensor(q), hand.keypoint_sites).numpy()
    err = np.linalg.norm(x - target, axis=-1) * 1000
    tips = [i for i, s in enumerate(hand.keypoint_sites) if s.startswith("kp_tip")]
    info = {
        "fingertip_err_mean_mm": float(err[:, tips].mean()),
        "fingertip_err_max_mm": float(err[:, tips].max()),
        "fingertip_err_per_tip_mm": err[:, tips].mean(0).round(2).tolist(),
        "wrist_err_mean_mm": float(err[:, wrist].mean()),
        "keypoint_err_mean_mm": float(err.mean()),
        "jerk_tip_m_s3": _jerk(x[:, tips], fps),
        "jerk_human_tip_m_s3": _jerk(target[:, tips], fps),
        "jerk_joint_rad_s3": _jerk(q[:, 6:, None], fps),
        "frames": len(kp),
        "frames_per_s": len(kp) / wall,
        "wall_s": wall,
        "iters": iters,
        "loss": loss,
        **limit_violations(hand, q),
    }
    return q, info


# ==== SYNTHETIC DEMOS ====

SYNTHETIC_TASKS = ("lift", "rotate", "slide", "place")
SYNTHETIC_OBJECTS = ("box", "cylinder", "duck", "mug")

# Synthetic clips of the license-free human hand (HANDS, `load_hand("human")`) grasping and moving an object in
# MuJoCo: a scripted root trajectory and finger closure drive the hand's position actuators, the object is a free
# body that moves only by contact and gravity, and the recording keeps the kinematics only (keypoints, surface
# points, object pose) at SYNTH_FPS. Generated clips are cached as demo-v1 files under SYNTH_CACHE_DIR, keyed by
# the arguments and a hash of this generator's settings.

SYNTH_FPS = 30.0
SYNTH_SUBSTEPS = 16  # physics steps per recorded frame (dt = 2.1 ms)
SYNTH_OBJECT_MASS = 0.1  # kg
SYNTH_OBJECT_SIZE = {"duck": 0.07, "mug": 0.06}  # largest horizontal extent after scaling, m
SYNTH_HAND_POINTS = 256  # hand surface samples recorded per frame
SYNTH_FRICTION = (1.0, 0.02, 1e-3)  # sliding, torsional, rolling
SYNTH_IMPRATIO = 10.0
# a stiffer table than MuJoCo's default (time constant 0.02 s): the light thumb phalanges, pressed down by their
# servos when the thumb brushes the table, would otherwise sink ~2 cm into it
SYNTH_TABLE_SOLREF = (0.005, 1.0)
# The grasp (hand frame: x toward the fingers, y toward the thumb side, z out of the back of the hand; the hand is
# palm down at q = 0): the object's centre sits SYNTH_GRASP_CENTRE below the palm, between the thumb, which points
# down and sweeps toward +x as its CMC abduction opens, and the fingertips, which sweep toward -x as they flex, so
# the two squeeze the object antipodally along x. Closed targets lie beyond contact: the force-limited position
# servos then press (finger and thumb torques are capped by the hand's forcerange).
SYNTH_GRASP_CENTRE = (0.07, 0.0, -0.065)
SYNTH_FINGERS_OPEN = (0.55, 0.45, 0.25)  # MCP flex, PIP, DIP (rad)
SYNTH_FINGERS_CLOSED = (1.1, 1.05, 0.6)
# thumb MCP, IP and tip keypoints (hand frame) open and closed; joint targets by IK (`_thumb_ik`), so the grasp does
# not depend on how the hand model parameterises its thumb
SYNTH_THUMB_OPEN = ((0.0195, 0.0305, -0.0232), (0.0172, 0.0270, -0.0529), (0.0159, 0.0148, -0.0803))
SYNTH_THUMB_CLOSED = ((0.0492, 0.0195, -0.0303), (0.0657, 0.0091, -0.0531), (0.0752, -0.0070, -0.0765))
# Task scripts: keyframes (time s, dx, dy, dz of the grasp centre from the object's start in m, yaw about world z in
# deg, finger closure 0..1); in between, smoothstep interpolation. The hand starts open, 9 cm to the side (-y).
_APPROACH = [(0.0, 0, -0.09, 0, 0, 0), (0.5, 0, 0, 0, 0, 0), (0.9, 0, 0, 0, 0, 1), (1.1, 0, 0, 0, 0, 1)]
SYNTH_SCRIPTS = {
    "lift": [*_APPROACH, (2.1, 0, 0, 0.10, 0, 1), (2.5, 0, 0, 0.10, 0, 1)],
    "rotate": [*_APPROACH, (1.4, 0, 0, 0.02, 0, 1), (2.4, 0, 0, 0.02, 90, 1), (2.8, 0, 0, 0.02, 90, 1)],
    "slide": [*_APPROACH, (2.5, 0, 0.15, 0, 0, 1), (2.8, 0, 0.15, 0, 0, 1)],
    "place": [*_APPROACH, (1.6, 0, 0, 0.07, 0, 1), (2.8, 0, 0.12, 0.07, 0, 1), (3.4, 0, 0.12, 0.002, 0, 1),
              (3.9, 0, 0.12, 0.002, 0, 0), (4.2, 0, 0.12, 0.06, 0, 0)],
}
SYNTH_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "quasisim_transfer", "synthetic")


def synthetic_object(obj: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a synthetic object in its own frame: resting pose upright, origin at its bounding-box
    centre. Meshes from pybullet_data are put in their most stable resting pose and scaled to SYNTH_OBJECT_SIZE."""
    if obj == "box":
        mesh = trimesh.creation.box((0.05, 0.05, 0.06))
    elif obj == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=32)
    elif obj in ("duck", "mug"):
        import pybullet_data  # the meshes ship inside the pybullet wheel

        path = os.path.join(pybullet_data.getDataPath(), "duck.obj" if obj == "duck" else "objects/mug.obj")
        mesh = trimesh.load(path, force="mesh")
        poses, _ = trimesh.poses.compute_stable_poses(mesh, n_samples=1)
        mesh.apply_transform(poses[0])
        mesh.apply_scale(SYNTH_OBJECT_SIZE[obj] / mesh.extents[:2].max())
    else:
        raise InputError(f"synthetic object {obj!r} unknown (choose from {', '.join(SYNTHETIC_OBJECTS)})")
    mesh.apply_translation(-mesh.bounds.mean(0))
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _thumb_ik(hand, targets) -> tuple[list[int], np.ndarray]:
    """Thumb joint angles within limits whose MCP, IP and tip keypoints (sites 2, 3, 4) best reach `targets` (hand
    frame, root at the origin): the grasp is defined by where the thumb is, not by its joint parameterisation."""
    model = hand_model(hand)
    data = mujoco.MjData(model)
    thumb = [i for i, n in enumerate(hand.joint_names) if n.startswith("thumb_")]
    sites = [model.site(HUMAN_KEYPOINT_SITES[k]).id for k in (2, 3, 4)]
    lo, hi = hand.joint_range[thumb, 0], hand.joint_range[thumb, 1]

    def residual(x):
        data.qpos[:] = 0
        data.qpos[thumb] = x
        mujoco.mj_kinematics(model, data)
        return (data.site_xpos[sites] - np.asarray(targets)).ravel()

    return thumb, scipy.optimize.least_squares(residual, (lo + hi) / 2, bounds=(lo, hi)).x


def _smoothstep(u):
    return u * u * (3 - 2 * u)


def simulate_synthetic(task: str, obj: str, seed: int = 0, noise_mm: float = 0.0) -> tuple[Demo, dict]:
    """Run the scripted grasp in MuJoCo; returns the demo and what the recording leaves out: per frame whether the
    hand touches the object during that frame's physics steps and the object's lowest point, and the frame at which
    the script starts to open the hand (T if it never does)."""
    if task not in SYNTH_SCRIPTS:
        raise InputError(f"synthetic task {task!r} unknown (choose from {', '.join(SYNTHETIC_TASKS)})")
    vertices, faces = synthetic_object(obj)
    hand = load_hand("human")
    spec = hand_spec(hand)
    spec.option.timestep = 1.0 / (SYNTH_FPS * SYNTH_SUBSTEPS)
    # elliptic friction cones with a high impedance ratio: MuJoCo's recommended setting against grasp slip
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = SYNTH_IMPRATIO
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.01],
                            friction=SYNTH_FRICTION, solref=SYNTH_TABLE_SOLREF)
    spec.add_mesh(name="object_mesh", uservert=vertices.ravel().tolist(), userface=faces.ravel().tolist())
    half = (vertices.max(0) - vertices.min(0)) / 2
    body = spec.worldbody.add_body(name="object", pos=[0, 0, -vertices[:, 2].min()])
    body.add_freejoint(name="object_free")
    body.add_geom(name="object", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_mesh", mass=SYNTH_OBJECT_MASS,
                  friction=SYNTH_FRICTION, condim=6)
    model = spec.compile()
    data = mujoco.MjData(model)
    nq_hand = len(hand.joint_names)
    obj_adr = model.jnt_qposadr[model.joint("object_free").id]
    obj_geom = model.geom("object").id
    hand_geoms = np.nonzero(model.body_rootid[model.geom_bodyid] == model.body("palm").id)[0]
    jid = {n: i for i, n in enumerate(hand.joint_names)}

    centre_h = np.array(SYNTH_GRASP_CENTRE)
    q_open, q_closed = np.zeros(nq_hand), np.zeros(nq_hand)
    thumb, q_open_thumb = _thumb_ik(hand, SYNTH_THUMB_OPEN)
    q_open[thumb], q_closed[thumb] = q_open_thumb, _thumb_ik(hand, SYNTH_THUMB_CLOSED)[1]
    for digit in DIGITS[1:]:
        for k, joint in enumerate((f"{digit}_mcp_flex", f"{digit}_pip", f"{digit}_dip")):
            q_open[jid[joint]], q_closed[jid[joint]] = SYNTH_FINGERS_OPEN[k], SYNTH_FINGERS_CLOSED[k]

    keys = np.array(SYNTH_SCRIPTS[task], dtype=np.float64)
    T = int(round(keys[-1, 0] * SYNTH_FPS)) + 1

    def targets(t):
        i = int(np.clip(np.searchsorted(keys[:, 0], t, side="right") - 1, 0, len(keys) - 2))
        u = _smoothstep(np.clip((t - keys[i, 0]) / (keys[i + 1, 0] - keys[i, 0]), 0, 1))
        k = keys[i] + u * (keys[i + 1] - keys[i])
        yaw = np.radians(k[4])
        rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        # the root moves so that the grasp centre follows the script (and yaws about it)
        q = q_open + k[5] * (q_closed - q_open)
        q[:6] = [*(np.array([0, 0, half[2]]) + k[1:4] - rot @ centre_h), 0, 0, yaw]
        return q

    q0 = targets(0.0)
    data.qpos[:nq_hand] = q0
    data.ctrl[:] = hand_ctrl(hand, q0)
    mujoco.mj_forward(model, data)
    surf_body, surf_local = sample_surface_points(hand, SYNTH_HAND_POINTS, seed=seed)
    surf_body, surf_local = surf_body.numpy(), surf_local.numpy().astype(np.float64)
    kp_sites = [model.site(s).id for s in HUMAN_KEYPOINT_SITES]
    rec = {"kp": [], "pts": [], "pos": [], "quat": [], "contact": [], "low": []}
    obj_local = vertices
    for f in range(T):
        if f:
            data.ctrl[:] = hand_ctrl(hand, targets(f / SYNTH_FPS))
            touching = False
            for _ in range(SYNTH_SUBSTEPS):
                mujoco.mj_step(model, data)
                c = data.contact
                g1, g2 = c.geom1[: data.ncon], c.geom2[: data.ncon]
                touching |= bool(np.any((g1 == obj_geom) & np.isin(g2, hand_geoms))
                                 | np.any((g2 == obj_geom) & np.isin(g1, hand_geoms)))
            if not np.isfinite(data.qpos).all():
                raise RuntimeError(f"synthetic {task}:{obj}: simulation diverged at frame {f}")
        else:
            touching = False
        pos, quat = data.qpos[obj_adr:obj_adr + 3].copy(), data.qpos[obj_adr + 3:obj_adr + 7].copy()
        rec["kp"].append(data.site_xpos[kp_sites].copy())
        xmat = data.xmat[surf_body].reshape(-1, 3, 3)
        rec["pts"].append(np.einsum("pij,pj->pi", xmat, surf_local) + data.xpos[surf_body])
        rec["pos"].append(pos)
        rec["quat"].append(quat / np.linalg.norm(quat))
        rec["contact"].append(touching)
        rec["low"].append(float((obj_local @ quat_to_mat_np(quat).T)[:, 2].min() + pos[2]))
    kp, pts = np.stack(rec["kp"]), np.stack(rec["pts"])
    if noise_mm > 0:
        rng = np.random.default_rng(seed)
        kp = kp + rng.normal(0, noise_mm / 1000, kp.shape)
        pts = pts + rng.normal(0, noise_mm / 1000, pts.shape)
    demo = Demo(fps=SYNTH_FPS, hand_keypoints=kp.astype(np.float32), hand_points=pts.astype(np.float32),
                object_pos=np.stack(rec["pos"]).astype(np.float32),
                object_quat=np.stack(rec["quat"]).astype(np.float32),
                object_vertices=vertices.astype(np.float32), object_faces=faces.astype(np.int32),
                source=f"synthetic:{task}:{obj} seed {seed} noise {noise_mm:g} mm (MuJoCo, human hand)",
                path=f"synthetic:{task}:{obj}")
    validate_demo(demo)
    opening = np.nonzero(np.diff(keys[:, 5]) < 0)[0]
    release = int(round(keys[opening[0], 0] * SYNTH_FPS)) if len(opening) else T
    return demo, {"contact": np.array(rec["contact"]), "object_lowest_z": np.array(rec["low"]),
                  "release_frame": release}


def _synthetic_cache_key(task: str, obj: str, seed: int, noise_mm: float) -> str:
    """Arguments + everything that shapes the clip (the generator's settings, the hand model, MuJoCo's version)."""
    settings = {k: v for k, v in globals().items() if k.startswith("SYNTH_") and k != "SYNTH_CACHE_DIR"}
    blob = json.dumps([task, obj, seed, float(noise_mm), repr(sorted(settings.items())), load_hand("human").spec_xml,
                       mujoco.__version__])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def synthetic_demo(task: str, obj: str, seed: int = 0, noise_mm: float = 0.0) -> Demo:
    """A synthetic clip synthetic:TASK:OBJECT (SYNTHETIC_TASKS x SYNTHETIC_OBJECTS), generated once and cached."""
    if task not in SYNTHETIC_TASKS or obj not in SYNTHETIC_OBJECTS:
        raise InputError(f"synthetic:{task}:{obj}: unknown (tasks {', '.join(SYNTHETIC_TASKS)}; objects "
                         f"{', '.join(SYNTHETIC_OBJECTS)})")
    path = os.path.join(SYNTH_CACHE_DIR, f"{task}_{obj}_{_synthetic_cache_key(task, obj, seed, noise_mm)}.npz")
    if os.path.isfile(path):
        demo = _load_npz(path)
    else:
        demo, _ = simulate_synthetic(task, obj, seed, noise_mm)
        save_demo(demo, path)
    demo.path = f"synthetic:{task}:{obj}"
    return demo


# ==== METRICS ====

# DESIGN.md §7, the one implementation every stage reports with. Per-frame errors against the demo, means over frames.

SUCCESS_LEVELS = {"success_s1": (10.0, 2.0), "success_s2": (20.0, 5.0), "success_s3": (30.0, 10.0)}  # (deg, cm)


def rotation_error_deg(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Angle of q_ref^-1 q in degrees, (..., 4) w x y z each (q and -q are the same rotation)."""
    q_ref = np.asarray(q_ref, np.float64)
    q = np.asarray(q, np.float64)
    dot = np.abs((q_ref * q).sum(-1)) / (np.linalg.norm(q_ref, axis=-1) * np.linalg.norm(q, axis=-1))
    return np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))


def chamfer_mm(a: np.ndarray, b: np.ndarray, max_pairs: int = 2**24) -> np.ndarray:
    """Symmetric Chamfer distance per frame, mm: the mean of the two one-sided mean nearest-neighbour distances
    between point sets a (T, P, 3) and b (T, Q, 3), batched over frames (at most `max_pairs` distances at once)."""
    a = torch.as_tensor(np.asarray(a), dtype=torch.float32)
    b = torch.as_tensor(np.asarray(b), dtype=torch.float32)
    chunk = max(1, max_pairs // (a.shape[1] * b.shape[1]))
    out = []
    for i in range(0, len(a), chunk):
        d = torch.cdist(a[i:i + chunk], b[i:i + chunk])
        out.append(0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1)))
    return torch.cat(out).double().numpy() * 1000.0


def compute_metrics(demo: Demo, object_pos=None, object_quat=None, robot_keypoints=None, human_keypoint_index=None,
                    robot_points=None, penetration=None) -> dict:
    """Figures of a trajectory against its demo (DESIGN.md §7). Inputs are per frame of the demo (T, ...):
    object_pos (T, 3) m and object_quat (T, 4) w x y z (the object's trajectory; needs a demo with an object),
    robot_keypoints (T, K, 3) m matched to the demo's keypoints human_keypoint_index (K,), robot_points (T, P, 3)
    robot surface points (CD against the demo's hand_points, or its 21 keypoints where it has none), penetration
    (T,) depth in mm. Returns the means over frames under the §7 names, success_s1..s3 (1.0 when the object stays
    within the level's rotation and translation bounds in every frame), and per-frame arrays under "per_frame"."""
    T = demo.num_frames
    out, per = {}, {}

    def frames(name, x, shape):
        x = np.asarray(x, dtype=np.float64)
        if x.shape != shape:
            raise InputError(f"compute_metrics: {name}: expected shape {(T, *shape[1:])}, got {x.shape}")
        return x

    if object_pos is not None or object_quat is not None:
        if not demo.has_object:
            raise InputError(f"compute_metrics: {demo.path or demo.source}: the demo has no object to compare with")
        pos = frames("object_pos", object_pos, (T, 3))
        quat = frames("object_quat", object_quat, (T, 4))
        per["rot_err_deg"] = rotation_error_deg(demo.object_quat, quat)
        per["trans_err_cm"] = np.linalg.norm(pos - demo.object_pos, axis=-1) * 100.0
        for name, (deg, cm) in SUCCESS_LEVELS.items():
            out[name] = float(np.all(per["rot_err_deg"] <= deg) and np.all(per["trans_err_cm"] <= cm))
    if robot_keypoints is not None:
        idx = np.asarray(human_keypoint_index, dtype=np.int64)
        kp = np.asarray(robot_keypoints, dtype=np.float64)
        if kp.ndim != 3 or kp.shape[0] != T or kp.shape[1:] != (len(idx), 3):
            raise InputError(f"compute_metrics: robot_keypoints: expected shape {(T, len(idx), 3)}, got {kp.shape}")
        per["mpjpe_mm"] = np.linalg.norm(kp - demo.hand_keypoints[:, idx], axis=-1).mean(1) * 1000.0
    if robot_points is not None:
        pts = np.asarray(robot_points)
        if pts.ndim != 3 or pts.shape[0] != T or pts.shape[2] != 3:
            raise InputError(f"compute_metrics: robot_points: expected shape ({T}, P, 3), got {pts.shape}")
        human = demo.hand_points if demo.hand_points is not None else demo.hand_keypoints
        per["cd_mm"] = chamfer_mm(pts, human)
    if penetration is not None:
        pen = np.asarray(penetration, dtype=np.float64).reshape(-1)
        if pen.shape != (T,):
            raise InputError(f"compute_metrics: penetration: expected {T} per-frame depths (mm), got {pen.shape}")
        out["penetration_max_mm"] = float(pen.max())
        out["penetration_mean_mm"] = float(pen.mean())
        per["penetration_mm"] = pen
    for name in ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "cd_mm"):
        if name in per:
            out[name] = float(per[name].mean())
    out["per_frame"] = per
    return out


# ==== QUASI-PHYSICAL SIMULATOR ====
# One rigid object (SDF grid from its mesh) on a table, pushed by a kinematic hand point set. The hand follows its
# joint targets exactly (FK), in every stage: contact moves only the object, so the optimiser, not the simulator,
# must keep the hand out of the object (penetration loss); residual_train.py learns what this leaves out. In the
# relaxed stage each point adds a free offset alpha*a_i (seed eq. 5 at quasi-static equilibrium, unit attachment
# stiffness, contact reaction on the point neglected). Contact: per point, active when sdf < d_c, normal spring-damper
# and a tangential spring on the displacement since contact began, Coulomb-limited (tanh);
# the on/off switch is a softplus of width contact_smoothing for the hand (gradients reach points just outside
# d_c) and 10 um for the table (a wider one would float the object on the force's tail). Each point carries 1/P of
# the stiffness: k_n, k_d, k_f are whole-hand values (the stiffness if every point were in contact), so a row means
# the same for 200 or 2,000 points. The object is integrated linearly implicitly (Baraff-Witkin: contact stiffness and
# damping enter a 6x6 solve per substep), which is what keeps k_n = 4e6 stable at a few substeps per 30 fps frame.

CURRICULUM_COLUMNS = ("alpha", "d_c", "k_n", "k_d", "k_f", "mu")
# Seed Tables 4 and 5 (alpha, d_c [m], k_n, k_d, k_f), as whole-hand stiffness (see above), with mu = 1 and k_n
# scaled by K_N_SCALE. Measured on the DexMV mustard window 50:110 (human and Shadow point sets after stage 1-2, no
# optimisation): at the seed's k_n the long-range rows push the bottle out of a one-sided grasp and tip it over
# (translation error 25 / 20 cm, human / Shadow); at k_n / 10, 19 / 12 cm; at k_n / 100, 3.8 / 3.5 cm, because
# friction (k_f unchanged) then carries the object with the hand instead. The seed's mu = 10 is not kept: with a
# kinematic hand squeezing harder is free, so a large mu only hides slip. The table is always TABLE_ROW (unscaled).
K_N_SCALE = 0.01
_T4_DC = (0.1, 0.1, 0.05, 0.03, 0.025, 0.02, 0.015, 0.01, 0.0, 0.0)
_T4_KN = tuple(K_N_SCALE * k for k in (4e4, 4e4, 8e4, 1e5, 2e5, 3e5, 3.5e5, 4e5, 4e6, 4e6))
_T4_KF = (1e5, 1e5, 2e5, 4e5, 5e5, 6e5, 8e5, 1e6, 1e7, 1e7)
_T5_DC = (0.1, 0.1, 0.05, 0.02, 0.01, 0.0, 0.0)
_T5_KN = tuple(K_N_SCALE * k for k in (4e4, 4e4, 8e4, 3e5, 4e5, 4e6, 4e6))
_T5_KF = (1e5, 1e5, 2e5, 6e5, 1e6, 1e7, 1e7)


def _seed_table(d_c, k_n, k_f) -> tuple:
    return tuple((0.1 if i == 0 else 0.0, *row, 1.0) for i, row in enumerate(zip(d_c, k_n, (1e3,) * len(d_c), k_f,
                                                                                 strict=True)))


CURRICULA = {"table4": _seed_table(_T4_DC, _T4_KN, _T4_KF), "table5": _seed_table(_T5_DC, _T5_KN, _T5_KF)}
CURRICULA["none"] = CURRICULA["table4"][-1:]
TABLE_ROW = dict(alpha=0.0, d_c=0.0, k_n=4e6, k_d=1e3, k_f=1e7, mu=1.0)  # shared out over the object's hull points


def curriculum_rows(name: str, table=None) -> list[dict]:
    """The curriculum as a list of row dicts (CURRICULUM_COLUMNS); `table` (rows of 6 numbers) overrides the preset."""
    if table is None:
        if name not in CURRICULA:
            raise InputError(f"--curriculum: unknown preset {name!r} (choose from {', '.join(CURRICULA)})")
        table = CURRICULA[name]
    rows = []
    for i, row in enumerate(table):
        if len(row) != len(CURRICULUM_COLUMNS) or not all(np.isfinite(row)) or min(row) < 0:
            raise InputError(f"--curriculum-table: row {i} must be {len(CURRICULUM_COLUMNS)} finite numbers >= 0 "
                             f"({', '.join(CURRICULUM_COLUMNS)}), got {row}")
        rows.append(dict(zip(CURRICULUM_COLUMNS, map(float, row), strict=True)))
    if not rows:
        raise InputError("--curriculum-table: needs at least one row")
    return rows


def refine_curriculum(rows: list[dict], max_factor: float) -> tuple[list[dict], list[str]]:
    """Rows with intermediate simulators inserted wherever k_n or k_f grows by more than max_factor from one row to
    the next (rows of equal alpha only: the point-set row is another kind of simulator), and the stage names:
    curriculum_NN for table row NN, curriculum_NN_J for the J-th simulator inserted after it."""
    out, names = [rows[0]], ["curriculum_01"]
    for i in range(1, len(rows)):
        a, b = rows[i - 1], rows[i]
        grow = max((b[k] / a[k] for k in ("k_n", "k_f") if a[k] > 0 and b[k] > 0), default=1.0)
        steps = 1
        if max_factor > 1 and grow > max_factor and a["alpha"] == b["alpha"]:
            steps = int(np.ceil(np.log(grow) / np.log(max_factor) - 1e-9))
        for j in range(1, steps):
            u = j / steps
            out.append({k: a[k] * (b[k] / a[k]) ** u if k in ("k_n", "k_f", "k_d") and a[k] > 0 and b[k] > 0
                        else (1 - u) * a[k] + u * b[k] for k in CURRICULUM_COLUMNS})
            names.append(f"curriculum_{i:02d}_{j}")
        out.append(b)
        names.append(f"curriculum_{i + 1:02d}")
    return out, names


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) w x y z quaternions."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return torch.cat([aw * bw - (av * bv).sum(-1, keepdim=True), aw * bv + bw * av + torch.cross(av, bv, dim=-1)], -1)


def _quat_to_mat_matrix() -> np.ndarray:
    """Q2R (9, 16) with vec(R) = Q2R @ vec(q q^T): the rotation in homogeneous form (exact for unit q), one matmul."""
    def homog(q):
        w, x, y, z = q
        return np.array([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
                         2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
                         2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
    eye = np.eye(4)
    q2r = np.zeros((9, 4, 4))
    for a in range(4):
        for b in range(4):
            q2r[:, a, b] = homog(eye[a]) if a == b else (homog(eye[a] + eye[b]) - homog(eye[a]) - homog(eye[b])) / 2
    return q2r.reshape(9, 16)


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit w x y z quaternions -> (..., 3, 3) rotation matrices."""
    q2r = torch.as_tensor(_Q2R, dtype=q.dtype)
    return ((q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 16) @ q2r.T).reshape(*q.shape[:-1], 3, 3)


_Q2R = _quat_to_mat_matrix()


_SDF_CACHE: dict[str, dict] = {}


def winding_numbers(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Generalized winding number (Jacobson et al. 2013) of a triangle soup at each point: ~1 inside, ~0 outside,
    robust to holes and non-manifold scans (Van Oosterom-Strackee solid angles, chunked)."""
    tri_t = torch.from_numpy(tri)
    out = []
    for chunk in torch.from_numpy(points).split(max(1, 4_000_000 // len(tri))):
        a, b, c = (tri_t[None, :, k] - chunk[:, None] for k in range(3))
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out.append(torch.atan2(det, den).sum(1) / (2 * np.pi))
    return torch.cat(out).numpy()


def build_object_sdf(vertices: np.ndarray, faces: np.ndarray, spacing: float = 0.004, pad: float = 0.03,
                     seed: int = 0) -> dict:
    """Signed distance grid of a mesh that need not be watertight (the real scans are not), cached by mesh hash.

    Unsigned distance: nearest of dense surface samples (cKDTree; error ~ spacing/8). Sign: next to the surface
    (within 1.5 voxels) from the nearest sample's face normal; elsewhere per connected region of the off-surface
    voxels by generalized winding numbers at up to 1,024 random voxels of the region, and at every voxel of a region
    whose probes disagree (a hole joins inside and outside). Returns numpy arrays: values (nx,ny,nz) [m, negative
    inside], grad (nx,ny,nz,3), origin (3,), spacing, build_s."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    key = hashlib.sha256(v.tobytes() + f.tobytes() + f"{spacing}:{pad}:{seed}".encode()).hexdigest()
    if key in _SDF_CACHE:
        return _SDF_CACHE[key]
    t0 = time.perf_counter()
    mesh = trimesh.Trimesh(v, f, process=False)
    lo = v.min(0) - pad
    shape = np.ceil((v.max(0) + pad - lo) / spacing).astype(int) + 1
    axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    n_samples = int(np.clip(64 * mesh.area / spacing**2, 20_000, 400_000))
    pts, fidx = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
    normals = mesh.face_normals[fidx]
    dist, nearest = cKDTree(pts).query(grid)
    inside = np.zeros(len(grid), bool)
    band = dist < 1.5 * spacing
    inside[band] = ((grid[band] - pts[nearest[band]]) * normals[nearest[band]]).sum(-1) < 0
    labels, n_regions = ndimage.label(~band.reshape(shape))
    labels = labels.reshape(-1)
    tri = v[f]
    rng = np.random.default_rng(seed)
    for region in range(1, n_regions + 1):
        idx = np.flatnonzero(labels == region)
        probe = rng.choice(idx, min(len(idx), 1024), replace=False)
        vote = (winding_numbers(grid[probe], tri) > 0.5).mean()
        inside[idx] = winding_numbers(grid[idx], tri) > 0.5 if 0 < vote < 1 else vote > 0.5
    values = np.where(inside, -dist, dist).reshape(shape)
    sdf = dict(values=values.astype(np.float32), grad=np.stack(np.gradient(values, spacing), -1).astype(np.float32),
               origin=lo, spacing=float(spacing), build_s=time.perf_counter() - t0)
    _SDF_CACHE[key] = sdf
    return sdf


# The simulator's inner loop is numba-compiled numpy with hand-written adjoints (each frame's substeps and each SDF
# lookup one autograd node). The torch version spent its time in per-op dispatch (~250 tiny ops per substep, ~3 us
# each); interpreted numpy still paid ~1-2 us per op, ~0.25 ms per substep whatever the point count (bench_quasisim:
# 190 ms for one 60-frame rollout at 4 substeps); compiled, an op costs what its arithmetic costs. Vectors are stored
# along the first axis, (3, N), as in the numpy version it replaced. Compiled once per checkout (cache=True: ~1
# min, then ~1 s to load); every array that enters is C-contiguous float64, so one signature serves every call.
_JIT = numba.njit(cache=True)
_GYRO_AXIS = np.array([0, 1, 2, 1, 0])  # (body axis, fraction of dt) of the split below
_GYRO_FRAC = np.array([0.5, 0.5, 1.0, 0.5, 0.5])


class SDFGrid(NamedTuple):
    """An object's SDF grid in the lookup form of _sdf_eval (see sdf_grid)."""
    table: np.ndarray  # (V, 4): distance and its gradient per voxel, the (X, Y, Z) grid in C order
    origin: np.ndarray  # (3,): the first voxel's position in the mesh frame [m]
    spacing: float  # [m]
    hi: np.ndarray  # (3,): the last voxel's index per axis (as float)
    strides: np.ndarray  # (3,) int64: table rows per unit step along each axis


class Contacts(NamedTuple):
    """What a frame's substeps need besides the state (QuasiSim._point_params): per contact point (N = P hand points,
    then the table's hull points) the coefficients, and the scene's constants."""
    grid: SDFGrid
    obj: np.ndarray  # (3, n_o): the hull points that meet the table, about the centre of mass (object frame)
    up: np.ndarray  # (3, n_o): the table's push direction
    far: np.ndarray  # (n_o,): the table gap when there is no table
    zeros: np.ndarray  # (3, n_o): the table's velocity
    com: np.ndarray  # (3, 1): the centre of mass in the mesh frame
    dt: float  # substep [s]
    fps: float
    substeps: int
    gravity: float
    has_table: bool
    table_z: float
    k_n: np.ndarray  # (N,) each below: per contact
    k_d: np.ndarray
    k_f: np.ndarray
    mu: np.ndarray
    beta: np.ndarray  # softplus sharpness [1/m]
    bdc: np.ndarray  # beta * d_c
    kdt: np.ndarray  # dt k_n + k_d


def sdf_grid(sdf: dict, skin: float = 0.0) -> SDFGrid:
    """The lookup form of a build_object_sdf grid: (distance, gradient) per voxel as one (V, 4) table, for _sdf_eval;
    `skin` [m] moves the zero level that far outward."""
    vals = np.concatenate([sdf["values"][..., None] - skin, sdf["grad"]], -1).astype(np.float64)
    shape = np.array(vals.shape[:3])
    return SDFGrid(table=np.ascontiguousarray(vals.reshape(-1, 4)), spacing=float(sdf["spacing"]),
                   origin=np.ascontiguousarray(sdf["origin"], np.float64), hi=shape - 1.0,
                   strides=np.array([shape[1] * shape[2], shape[2], 1], np.int64))


def sdf_distance(grid: SDFGrid, points: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points (..., 3) in the mesh frame: the quasi simulator's own trilinear lookup."""
    p = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3).T)
    return _sdf_eval(grid, p)[0].reshape(points.shape[:-1])


@_JIT
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for (3, ...) arrays."""
    out = np.empty_like(a)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@_JIT
def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x: _skew(v) @ r = v x r."""
    m = np.zeros((3, 3))
    m[0, 1], m[0, 2], m[1, 2] = -v[2], v[1], -v[0]
    m[1, 0], m[2, 0], m[2, 1] = v[2], -v[1], v[0]
    return m


# The object's torque-free rotation (the gyroscopic term of Euler's equations) over one substep, split from the forces:
# in the body frame L' = L x I^-1 L, and H = sum_i L_i^2 / (2 I_i) is split into its three axis terms, each of whose
# flows is an exact rotation of L about a body axis (McLachlan 1993, "Explicit Lie-Poisson integration and the Euler
# equations"), composed symmetrically (second order). |L| is kept exactly at any step, so |w| <= |L| / min(I) in free
# flight; the explicit torque -dt w x I w used before gains energy once |w| dt ~ 1 and then grows |w| quadratically
# (issue 4: 60 rad/s at 30 fps reached 1e137 rad/s within 12 substeps).
@_JIT
def _free_rotation(L: np.ndarray, inertia: np.ndarray, dt: float) -> tuple:
    """Body-frame angular momentum L (3,) after dt of torque-free rotation (principal inertia (3,)); and what
    _free_rotation_vjp needs, (5, 5): per split step cos, sin of the angle and L_i, L_j, L_k before it."""
    L, saved = L.copy(), np.empty((5, 5))
    for m in range(5):
        i = _GYRO_AXIS[m]
        j, k = (i + 1) % 3, (i + 2) % 3
        phi = _GYRO_FRAC[m] * dt * L[i] / inertia[i]  # the angle turned about axis i: w_i * frac dt
        cs, sn = np.cos(phi), np.sin(phi)
        saved[m, 0], saved[m, 1], saved[m, 2], saved[m, 3], saved[m, 4] = cs, sn, L[i], L[j], L[k]
        L[j], L[k] = cs * L[j] + sn * L[k], cs * L[k] - sn * L[j]
    return L, saved


@_JIT
def _free_rotation_vjp(saved: np.ndarray, inertia: np.ndarray, dt: float, gL: np.ndarray) -> tuple:
    """Adjoint of _free_rotation: gradient of its L out -> gradients of (L in, inertia)."""
    g, gI = gL.copy(), np.zeros(3)
    for m in range(4, -1, -1):
        i = _GYRO_AXIS[m]
        j, k = (i + 1) % 3, (i + 2) % 3
        cs, sn, li, lj, lk = saved[m, 0], saved[m, 1], saved[m, 2], saved[m, 3], saved[m, 4]
        gphi = g[j] * (cs * lk - sn * lj) - g[k] * (cs * lj + sn * lk)
        g[j], g[k] = cs * g[j] - sn * g[k], sn * g[j] + cs * g[k]
        hi = _GYRO_FRAC[m] * dt / inertia[i]
        g[i] += gphi * hi
        gI[i] -= gphi * hi * li / inertia[i]
    return g, gI


@_JIT
def _sdf_eval(grid: SDFGrid, p: np.ndarray) -> tuple:
    """Trilinear (distance, gradient) of an SDF grid at points p (3, N); beyond the grid the distance to the grid box
    is added. Returns distance (N,), unit normal (3, N) and what _sdf_vjp needs."""
    N = p.shape[1]
    d, n, gnorm = np.empty(N), np.empty((3, N)), np.empty(N)
    jac, out_dir = np.empty((3, 4, N)), np.empty((3, N))  # d(distance, gradient)/dp; direction out of the grid
    f, out, val = np.empty(3), np.empty(3), np.empty((4, 4))
    for i in range(N):
        base = 0
        for a in range(3):
            if not np.isfinite(p[a, i]):
                raise FloatingPointError("SDF lookup: a hand point's position is not finite (the simulation diverged)")
            u = (p[a, i] - grid.origin[a]) / grid.spacing
            uc = min(max(u, 0.0), grid.hi[a])
            i0 = min(np.floor(uc), grid.hi[a] - 1.0)
            f[a], out[a] = uc - i0, u - uc
            base += int(i0) * grid.strides[a]
        val[:] = 0.0  # (value, d/df_x, d/df_y, d/df_z) of each channel (distance, gradient x y z)
        for j in range(8):
            bx, by, bz = j >> 2, (j >> 1) & 1, j & 1
            wx, wy, wz = (f[0] if bx else 1 - f[0]), (f[1] if by else 1 - f[1]), (f[2] if bz else 1 - f[2])
            row = base + bx * grid.strides[0] + by * grid.strides[1] + bz * grid.strides[2]
            w0, w1, w2, w3 = wx * wy * wz, (2 * bx - 1) * wy * wz, wx * (2 * by - 1) * wz, wx * wy * (2 * bz - 1)
            for ch in range(4):
                t = grid.table[row, ch]
                val[0, ch] += w0 * t
                val[1, ch] += w1 * t
                val[2, ch] += w2 * t
                val[3, ch] += w3 * t
        out_len = np.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
        d[i] = val[0, 0] + out_len * grid.spacing
        gnorm[i] = np.sqrt(val[0, 1] ** 2 + val[0, 2] ** 2 + val[0, 3] ** 2) + 1e-9
        for a in range(3):
            n[a, i] = val[0, 1 + a] / gnorm[i]
            out_dir[a, i] = out[a] / (out_len + 1e-12)
            inside = 1.0 / grid.spacing if out[a] == 0.0 else 0.0  # clamped beyond the grid: no gradient
            for ch in range(4):
                jac[a, ch, i] = val[1 + a, ch] * inside
    return d, n, (jac, out_dir, n, gnorm)


@_JIT
def _sdf_vjp(saved: tuple, gd: np.ndarray, gn: np.ndarray) -> np.ndarray:
    jac, out_dir, n, gnorm = saved
    gp = np.empty((3, gd.shape[0]))
    for i in range(gd.shape[0]):
        ngn = n[0, i] * gn[0, i] + n[1, i] * gn[1, i] + n[2, i] * gn[2, i]
        for a in range(3):
            acc = jac[a, 0, i] * gd[i] + gd[i] * out_dir[a, i]
            for ch in range(3):
                acc += jac[a, 1 + ch, i] * (gn[ch, i] - n[ch, i] * ngn) / gnorm[i]
            gp[a, i] = acc
    return gp


@_JIT
def _min_voxel_distance(grid: SDFGrid, points: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Smallest nearest-voxel distance over frames per point: points (B, T, P, 3) in the world, the object's mesh
    frame at poses pos (B, T, 3), quat (B, T, 4) (unit); beyond the grid the distance to it is added. (B, P)."""
    B, T, P = points.shape[0], points.shape[1], points.shape[2]
    out = np.full((B, P), np.inf)
    for b in range(B):
        for t in range(T):
            R = (_Q2R @ np.outer(quat[b, t], quat[b, t]).reshape(16)).reshape(3, 3)
            for i in range(P):
                row, beyond = 0, 0.0
                d0 = points[b, t, i, 0] - pos[b, t, 0]
                d1 = points[b, t, i, 1] - pos[b, t, 1]
                d2 = points[b, t, i, 2] - pos[b, t, 2]
                for a in range(3):
                    local = d0 * R[0, a] + d1 * R[1, a] + d2 * R[2, a]
                    u = (local - grid.origin[a]) / grid.spacing
                    uc = min(max(u, 0.0), grid.hi[a])
                    row += int(np.rint(uc)) * grid.strides[a]
                    beyond += (u - uc) ** 2
                out[b, i] = min(out[b, i], grid.table[row, 0] + np.sqrt(beyond) * grid.spacing)
    return out


def _as_c(t: torch.Tensor) -> np.ndarray:
    """A tensor's values as the C-contiguous float64 array the compiled kernels take (one signature for every call)."""
    return np.ascontiguousarray(t.detach().numpy())


class _SDFLookup(torch.autograd.Function):
    @staticmethod
    def forward(ctx, p, grid):
        d, n, ctx.saved = _sdf_eval(grid, _as_c(p.T))
        return torch.from_numpy(d), torch.from_numpy(n.T)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_d, grad_n):
        gp = _sdf_vjp(ctx.saved, _as_c(grad_d), _as_c(grad_n.T))
        return torch.from_numpy(gp.T), None


@_JIT
def _point_velocity(vw: np.ndarray, r: np.ndarray, i: int, out: np.ndarray) -> None:
    """out = v + w x r[:, i]: the object's velocity at contact i."""
    out[0] = vw[0] + vw[4] * r[2, i] - vw[5] * r[1, i]
    out[1] = vw[1] + vw[5] * r[0, i] - vw[3] * r[2, i]
    out[2] = vw[2] + vw[3] * r[1, i] - vw[4] * r[0, i]


@_JIT
def _contact_force(c: Contacts, i: int, r, u, s, sig, vo, sp, act, z, f0, uj) -> tuple:
    """Contact i at the start of a substep: fills z (the friction spring made tangential and advanced by the hand
    point's slip), f0 (the contact force on the object) and uj = J_i^T u_i = (u, r x u); returns (vn_o, su, kfe, e_n,
    b, cc): the hand point's normal speed, the spring's normal part, the friction gain, the normal force magnitude,
    dt kfe and the normal stiffness left beside the friction's."""
    dt = c.dt
    vn_o = vo[0, i] * u[0, i] + vo[1, i] * u[1, i] + vo[2, i] * u[2, i]
    su = s[0, i] * u[0, i] + s[1, i] * u[1, i] + s[2, i] * u[2, i]
    kfe = sig[i] * c.k_f[i] * act[i]
    e_n = c.k_n[i] * sp[i] + c.k_d[i] * act[i] * vn_o
    b = dt * kfe
    cc = c.kdt[i] * act[i] - b
    for a in range(3):
        z[a] = s[a, i] - su * u[a, i] - dt * (vo[a, i] - vn_o * u[a, i])
        f0[a] = u[a, i] * e_n - kfe * z[a]
        uj[a] = u[a, i]
    uj[3] = r[1, i] * u[2, i] - r[2, i] * u[1, i]
    uj[4] = r[2, i] * u[0, i] - r[0, i] * u[2, i]
    uj[5] = r[0, i] * u[1, i] - r[1, i] * u[0, i]
    return vn_o, su, kfe, e_n, b, cc


@_JIT
def _spring_after(c: Contacts, i: int, vw1, r, u, s, vo, sp, act, vpt, y) -> tuple:
    """Contact i after a substep's solve: fills vpt (the object's velocity there) and y (the friction spring before
    the contact's activation scales it, s1 = act y); returns (vrel_n, pn, fn_pre, s1n): the normal relative and
    object speeds, the normal force before its clamp and |s1|."""
    dt = c.dt
    _point_velocity(vw1, r, i, vpt)
    vrel_n = (vpt[0] - vo[0, i]) * u[0, i] + (vpt[1] - vo[1, i]) * u[1, i] + (vpt[2] - vo[2, i]) * u[2, i]
    pn = vpt[0] * u[0, i] + vpt[1] * u[1, i] + vpt[2] * u[2, i]
    su = s[0, i] * u[0, i] + s[1, i] * u[1, i] + s[2, i] * u[2, i]
    for a in range(3):
        y[a] = s[a, i] - su * u[a, i] + dt * (vpt[a] - vo[a, i] - vrel_n * u[a, i])
    fn_pre = c.k_n[i] * (sp[i] - dt * act[i] * pn) - c.k_d[i] * act[i] * vrel_n
    # |s1| from s1 itself, not act |y|: it must underflow to 0 with s1 (the adjoint divides by it; act |y| gave
    # 1e-305 for a far point and an infinite gradient)
    s1n = np.sqrt((act[i] * y[0]) ** 2 + (act[i] * y[1]) ** 2 + (act[i] * y[2]) ** 2)
    return vrel_n, pn, fn_pre, s1n


# _substep and its adjoint handle each contact in one pass over the points, in scalars, rather than as (3, N) array
# expressions (~100 temporaries per substep) and BLAS calls on 3 x N blocks: the kernels ~1.6x faster (bench_quasisim:
# the whole stiffest-row rollout 2.0x against 58f9b5a's), the same figures to 1e-12 (1e-8 at the stiffest row, where
# the solve amplifies rounding)
@_JIT
def _substep(c: Contacts, x, q, vw, s, sig, hand, vo, S: tuple, wrench) -> tuple:
    """One substep (QuasiSim.step): state x (3,), q (4,), vw (6,), s (3, N), sig (N,); hand (3, P) the hand points at
    the end of the substep, vo (3, N) their velocity (zero for the table points), S = (mass, inertia_diag (3,),
    lin_damping, ang_damping), wrench (6,). Returns the new state and what _substep_vjp needs."""
    dt, N, P = c.dt, c.k_n.shape[0], hand.shape[1]
    mass, inertia, lin_damping, ang_damping = S
    R = (_Q2R @ np.outer(q, q).reshape(16)).reshape(3, 3)
    r, u, loc = np.empty((3, N)), np.empty((3, N)), np.empty((3, P))
    for i in range(P):
        for a in range(3):
            r[a, i] = hand[a, i] - x[a]
        for a in range(3):
            loc[a, i] = R[0, a] * r[0, i] + R[1, a] * r[1, i] + R[2, a] * r[2, i] + c.com[a, 0]
    d_h, n_h, sdf = _sdf_eval(c.grid, loc)
    # M' = M + dt (D + sum_i J_i^T (b_i + (kdt_i act_i - b_i) u_i u_i^T) J_i), J_i = [I, -[r_i]x]; and the wrench of
    # the contact forces f0_i at the start of the substep
    bpen, ez, sp, act = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    lhs, force, uj, f0, z = np.zeros((6, 6)), np.zeros(6), np.empty(6), np.empty(3), np.empty(3)
    sum_b, sum_brr, sum_br, brr = 0.0, 0.0, np.zeros(3), np.zeros((3, 3))
    for i in range(N):
        if i < P:  # a hand point: pushes along the object's inward normal
            for a in range(3):
                u[a, i] = -(R[a, 0] * n_h[0, i] + R[a, 1] * n_h[1, i] + R[a, 2] * n_h[2, i])
            dist = d_h[i]
        else:  # a hull point: the table pushes it up
            j = i - P
            for a in range(3):
                r[a, i] = R[a, 0] * c.obj[0, j] + R[a, 1] * c.obj[1, j] + R[a, 2] * c.obj[2, j]
                u[a, i] = c.up[a, j]
            dist = r[2, i] + (x[2] - c.table_z) if c.has_table else c.far[j]
        bpen[i] = c.bdc[i] - c.beta[i] * dist
        ez[i] = np.exp(min(bpen[i], 20.0))
        sp[i] = (bpen[i] if bpen[i] > 20 else np.log1p(ez[i])) / c.beta[i]  # torch's softplus threshold, as before
        act[i] = 1.0 / (1.0 + np.exp(-bpen[i]))
        b, cc = _contact_force(c, i, r, u, s, sig, vo, sp, act, z, f0, uj)[4:]
        r0, r1, r2 = r[0, i], r[1, i], r[2, i]
        for a in range(6):
            for k in range(6):
                lhs[a, k] += cc * uj[a] * uj[k]
        force[0] += f0[0]
        force[1] += f0[1]
        force[2] += f0[2]
        force[3] += r1 * f0[2] - r2 * f0[1]
        force[4] += r2 * f0[0] - r0 * f0[2]
        force[5] += r0 * f0[1] - r1 * f0[0]
        sum_b += b
        sum_brr += b * (r0 * r0 + r1 * r1 + r2 * r2)
        for a in range(3):
            sum_br[a] += b * r[a, i]
            for k in range(3):
                brr[a, k] += b * r[a, i] * r[k, i]
    skew_br = _skew(sum_br)
    lhs[:3, :3] += np.eye(3) * (sum_b + lin_damping)
    lhs[:3, 3:] -= skew_br
    lhs[3:, :3] += skew_br
    lhs[3:, 3:] += np.eye(3) * (sum_brr + ang_damping) - brr
    m6 = np.zeros((6, 6))
    m6[:3, :3] = np.eye(3) * mass
    m6[3:, 3:] = (R * inertia) @ R.T
    lhs = m6 + dt * lhs
    wb = R.T @ vw[3:]
    Lb1, gyro = _free_rotation(inertia * wb, inertia, dt)  # momentum after the torque-free rotation (body frame)
    rhs = np.concatenate((mass * vw[:3], R @ Lb1)) + dt * force
    rhs[2] -= dt * c.gravity * mass
    rhs += dt * wrench
    vw1 = np.linalg.solve(lhs, rhs)
    # the friction springs s1 after the step, limited by Coulomb (smoothly): s_out = s1 ratio
    s_out, ratio, th, vpt, y = np.empty((3, N)), np.empty(N), np.empty(N), np.empty(3), np.empty(3)
    for i in range(N):
        fn_pre, s1n = _spring_after(c, i, vw1, r, u, s, vo, sp, act, vpt, y)[2:]
        ft = c.k_f[i] * s1n
        lim = c.mu[i] * max(fn_pre, 0.0) + 1e-12
        th[i] = np.tanh(ft / lim)
        ratio[i] = lim * th[i] / (ft + 1e-12)
        for a in range(3):
            s_out[a, i] = act[i] * y[a] * ratio[i]
    w1, qv = vw1[3:], q[1:]
    q1 = q + (0.5 * dt) * np.concatenate((np.array([-np.sum(w1 * qv)]), q[0] * w1 + _cross(w1, qv)))
    nq1 = np.sqrt(np.sum(q1 * q1))
    qn = q1 / nq1
    saved = (R, r, u, sdf, n_h, bpen, ez, sp, act, th, lhs, wb, Lb1, gyro, vw, vw1, q, qn, nq1, s, sig, vo, inertia,
             mass)
    return (x + dt * vw1[:3], qn, vw1, s_out, ratio), saved


@_JIT
def _substep_vjp(c: Contacts, saved: tuple, gx1, gqn, gvw1, gs_out, gsig_out) -> tuple:
    """Adjoint of _substep: gradients of its outputs -> gradients of (x, q, vw, s, sig, hand, vo, S, wrench).
    Per-point values of the forward pass are recomputed from what it saved."""
    (R, r, u, sdf, n_h, bpen, ez, sp, act, th, lhs, wb, Lb1, gyro, vw, vw1, q, qn, nq1, s, sig, vo, inertia,
     mass) = saved
    dt, N, P, k_n, k_d, k_f = c.dt, c.k_n.shape[0], n_h.shape[1], c.k_n, c.k_d, c.k_f
    w1 = vw1[3:]
    # pass 1, back through the friction limit to the point velocities after the solve
    gu, gr, gvo, gy = np.empty((3, N)), np.empty((3, N)), np.empty((3, N)), np.empty((3, N))
    gact, gsp, gv_sum, gw_sum = np.empty(N), np.empty(N), np.zeros(3), np.zeros(3)
    vpt, y, s1, gs1, gvpt = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for i in range(N):
        vrel_n, pn, fn_pre, s1n = _spring_after(c, i, vw1, r, u, s, vo, sp, act, vpt, y)
        for a in range(3):
            s1[a] = act[i] * y[a]
        ft = k_f[i] * s1n
        lim = c.mu[i] * max(fn_pre, 0.0) + 1e-12
        ratio = lim * th[i] / (ft + 1e-12)
        # s_out = s1 ratio, sig_out = ratio = lim tanh(ft / lim) / (ft + eps)
        g_over = (gs_out[0, i] * s1[0] + gs_out[1, i] * s1[1] + gs_out[2, i] * s1[2] + gsig_out[i]) / (ft + 1e-12)
        sech2 = 1 - th[i] * th[i]
        g_s1n = g_over * (sech2 - ratio) * k_f[i] / s1n if s1n > 0 else 0.0
        gfn = g_over * (th[i] - ft / lim * sech2) * c.mu[i] if fn_pre > 0 else 0.0
        gsp[i] = k_n[i] * gfn
        gact[i] = -(k_n[i] * dt * pn + k_d[i] * vrel_n) * gfn
        for a in range(3):
            gs1[a] = gs_out[a, i] * ratio + g_s1n * s1[a]
            gact[i] += gs1[a] * y[a]
            gy[a, i] = act[i] * gs1[a]
        gvrel_n = -k_d[i] * act[i] * gfn - dt * (gy[0, i] * u[0, i] + gy[1, i] * u[1, i] + gy[2, i] * u[2, i])
        gpn = -k_n[i] * dt * act[i] * gfn
        for a in range(3):
            gvrel = dt * gy[a, i] + gvrel_n * u[a, i]
            gu[a, i] = gvrel_n * (vpt[a] - vo[a, i]) + gpn * vpt[a] - dt * vrel_n * gy[a, i]
            gvpt[a] = gpn * u[a, i] + gvrel
            gvo[a, i] = -gvrel
            gv_sum[a] += gvpt[a]
        r0, r1, r2 = r[0, i], r[1, i], r[2, i]
        gw_sum[0] += r1 * gvpt[2] - r2 * gvpt[1]
        gw_sum[1] += r2 * gvpt[0] - r0 * gvpt[2]
        gw_sum[2] += r0 * gvpt[1] - r1 * gvpt[0]
        gr[0, i] = gvpt[1] * w1[2] - gvpt[2] * w1[1]  # v + w x r: gr = gvpt x w
        gr[1, i] = gvpt[2] * w1[0] - gvpt[0] * w1[2]
        gr[2, i] = gvpt[0] * w1[1] - gvpt[1] * w1[0]
    # q_out = q1 / |q1|, q1 = q + dt/2 [0, w1] (x) q
    gq1 = (gqn - qn * np.sum(qn * gqn)) / nq1
    g0, gv = 0.5 * dt * gq1[0], 0.5 * dt * gq1[1:]
    qv = q[1:]
    gq = gq1 + np.concatenate((np.array([np.sum(gv * w1)]), _cross(gv, w1) - g0 * w1))
    gvw1 = gvw1 + np.concatenate((gv_sum + dt * gx1, gw_sum - g0 * qv + q[0] * gv + _cross(qv, gv)))
    # the implicit solve: lhs vw1 = rhs = (m v, R L1) + dt (sum_i J_i^T f0_i + gravity + wrench), L1 the momentum
    # after the torque-free rotation of L0 = I R^T w
    grhs = np.linalg.solve(np.ascontiguousarray(lhs.T), gvw1)
    glhs = -np.outer(grhs, vw1)
    h = dt * grhs
    giw = np.ascontiguousarray(glhs[3:, 3:])
    gmass = np.trace(glhs[:3, :3]) + np.sum(grhs[:3] * vw[:3]) - c.gravity * h[2]
    gL0, g_inertia = _free_rotation_vjp(gyro, inertia, dt, R.T @ grhs[3:])
    gwb = inertia * gL0
    g_inertia += gL0 * wb
    gvw = np.concatenate((mass * grhs[:3], R @ gwb))
    gR_rot = np.outer(grhs[3:], Lb1) + np.outer(vw[3:], gwb)
    ga = dt * glhs
    gsym = ga + ga.T
    g22 = np.ascontiguousarray(ga[3:, 3:])
    dg = ga[3:, :3] - ga[:3, 3:]
    axial = np.array([dg[2, 1] - dg[1, 2], dg[0, 2] - dg[2, 0], dg[1, 0] - dg[0, 1]])
    tr11, tr22 = np.trace(ga[:3, :3]), np.trace(g22)
    # pass 2, back through the solve's matrix and the contact forces f0 to the springs, the points and the distances
    gs, gsig, gd = np.empty((3, N)), np.empty(N), np.empty(N)
    uj, guj, f0, z, gf0, gz = np.empty(6), np.empty(6), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for i in range(N):
        vn_o, su, kfe, e_n, b, cc = _contact_force(c, i, r, u, s, sig, vo, sp, act, z, f0, uj)
        r0, r1, r2 = r[0, i], r[1, i], r[2, i]
        gcc = 0.0
        for a in range(6):
            acc = 0.0
            for k in range(6):
                gcc += uj[a] * ga[a, k] * uj[k]
                acc += gsym[a, k] * uj[k]
            guj[a] = cc * acc
        gf0[0] = h[0] + h[4] * r2 - h[5] * r1  # gf0 = h[:3] + h[3:] x r
        gf0[1] = h[1] + h[5] * r0 - h[3] * r2
        gf0[2] = h[2] + h[3] * r1 - h[4] * r0
        gr[0, i] += f0[1] * h[5] - f0[2] * h[4] + u[1, i] * guj[5] - u[2, i] * guj[4]
        gr[1, i] += f0[2] * h[3] - f0[0] * h[5] + u[2, i] * guj[3] - u[0, i] * guj[5]
        gr[2, i] += f0[0] * h[4] - f0[1] * h[3] + u[0, i] * guj[4] - u[1, i] * guj[3]
        gu[0, i] += guj[0] + guj[4] * r2 - guj[5] * r1
        gu[1, i] += guj[1] + guj[5] * r0 - guj[3] * r2
        gu[2, i] += guj[2] + guj[3] * r1 - guj[4] * r0
        gact[i] += c.kdt[i] * gcc
        gb = tr11 + axial[0] * r0 + axial[1] * r1 + axial[2] * r2 + tr22 * (r0 * r0 + r1 * r1 + r2 * r2) - gcc
        for a in range(3):
            g22r = g22[a, 0] * r0 + g22[a, 1] * r1 + g22[a, 2] * r2
            g22tr = g22[0, a] * r0 + g22[1, a] * r1 + g22[2, a] * r2
            gb -= r[a, i] * g22r
            gr[a, i] += b * (axial[a] + 2 * tr22 * r[a, i] - g22r - g22tr)
        # f0 = u e_n - kfe z, b = dt kfe
        ge = gf0[0] * u[0, i] + gf0[1] * u[1, i] + gf0[2] * u[2, i]
        gkfe = dt * gb - (gf0[0] * z[0] + gf0[1] * z[1] + gf0[2] * z[2])
        for a in range(3):
            gz[a] = -kfe * gf0[a]
        gsp[i] += k_n[i] * ge
        gact[i] += k_d[i] * vn_o * ge + gkfe * sig[i] * k_f[i]
        gvn_o = k_d[i] * act[i] * ge + dt * (gz[0] * u[0, i] + gz[1] * u[1, i] + gz[2] * u[2, i])
        gsu = 0.0
        for a in range(3):
            gsu -= (gy[a, i] + gz[a]) * u[a, i]
        for a in range(3):
            gs_t = gy[a, i] + gz[a]
            gvo[a, i] += gvn_o * u[a, i] - dt * gz[a]
            gu[a, i] += gf0[a] * e_n + gsu * s[a, i] - su * gs_t + dt * vn_o * gz[a] + gvn_o * vo[a, i]
            gs[a, i] = gs_t + gsu * u[a, i]
        gsig[i] = gkfe * k_f[i] * act[i]
        dsp = 1.0 if bpen[i] > 20 else ez[i] / (ez[i] + 1)
        gd[i] = -(gsp[i] * dsp + c.beta[i] * gact[i] * act[i] * (1 - act[i]))
    # u = [-R n_h, up], r = [r_h, R obj], distance = [sdf(R^T r_h + com), table gap]
    gn = np.empty((3, P))
    for i in range(P):
        for a in range(3):
            gn[a, i] = -(R[0, a] * gu[0, i] + R[1, a] * gu[1, i] + R[2, a] * gu[2, i])
    gloc = _sdf_vjp(sdf, gd[:P], gn)
    gx, gr_h = gx1.copy(), np.empty((3, P))
    gR = (giw + giw.T) @ R * inertia + gR_rot
    for i in range(N):
        if i < P:
            for a in range(3):
                gr_h[a, i] = gr[a, i] + R[a, 0] * gloc[0, i] + R[a, 1] * gloc[1, i] + R[a, 2] * gloc[2, i]
                gx[a] -= gr_h[a, i]
                for k in range(3):
                    gR[a, k] += r[a, i] * gloc[k, i] - gu[a, i] * n_h[k, i]
        else:
            j = i - P
            if c.has_table:
                gr[2, i] += gd[i]
                gx[2] += gd[i]
            for a in range(3):
                for k in range(3):
                    gR[a, k] += gr[a, i] * c.obj[k, j]
    mq = (gR.reshape(9) @ _Q2R).reshape(4, 4)
    gq += (mq + mq.T) @ q
    gS = (gmass, np.sum(R * (giw @ R), axis=0) + g_inertia, tr11, np.trace(g22))
    return gx, gq, gvw, gs, gsig, gr_h, gvo, gS, h


@_JIT
def _frame(c: Contacts, x, q, vw, s, sig, h0, h1, S: tuple, wrench) -> tuple:
    """QuasiSim.step's substeps, hand points (3, P) moving linearly from h0 to h1: the new state, and per substep
    what _substep_vjp needs."""
    vo = np.concatenate(((h1 - h0) * c.fps, c.zeros), axis=1)
    saved = List()
    n = c.substeps
    for k in range(n):
        hand = h1 if k == n - 1 else h0 + (h1 - h0) * ((k + 1) / n)
        (x, q, vw, s, sig), sv = _substep(c, x, q, vw, s, sig, hand, vo, S, wrench)
        saved.append(sv)
    return (x, q, vw, s, sig), saved


@_JIT
def _frame_vjp(c: Contacts, saved, gx, gq, gvw, gs, gsig) -> tuple:
    """Adjoint of _frame: gradients of the state out -> of (state in, h0, h1, S, wrench)."""
    n, P = c.substeps, c.k_n.shape[0] - c.obj.shape[1]
    gh0, gh1, gvo, gwr = np.zeros((3, P)), np.zeros((3, P)), np.zeros((3, c.k_n.shape[0])), np.zeros(6)
    gmass, ginertia, glin, gang = 0.0, np.zeros(3), 0.0, 0.0
    for k in range(n - 1, -1, -1):
        gx, gq, gvw, gs, gsig, ghand, gvo_k, gS, gwr_k = _substep_vjp(c, saved[k], gx, gq, gvw, gs, gsig)
        alpha = (k + 1) / n
        gh0 += (1 - alpha) * ghand
        gh1 += alpha * ghand
        gvo += gvo_k
        gwr += gwr_k
        gmass, ginertia, glin, gang = gmass + gS[0], ginertia + gS[1], glin + gS[2], gang + gS[3]
    gv_hand = c.fps * gvo[:, :P]
    return (gx, gq, gvw, gs, gsig), gh0 - gv_hand, gh1 + gv_hand, (gmass, ginertia, glin, gang), gwr


class _Frame(torch.autograd.Function):
    """QuasiSim.step: one frame's substeps, hand points moving linearly from h0 to h1 (P, 3), as one autograd node."""

    @staticmethod
    def forward(ctx, c, x, q, vw, s, sig, h0, h1, mass, inertia, lin_damping, ang_damping, wrench):
        S = (mass.item(), _as_c(inertia), lin_damping.item(), ang_damping.item())
        state, ctx.saved = _frame(c, _as_c(x), _as_c(q), _as_c(vw), _as_c(s.T), _as_c(sig), _as_c(h0.T), _as_c(h1.T),
                                  S, np.zeros(6) if wrench is None else _as_c(wrench))
        ctx.c, ctx.has_wrench = c, wrench is not None
        x, q, vw, s, sig = (torch.from_numpy(a) for a in state)
        return x, q, vw, s.T, sig

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gx, gq, gvw, gs, gsig):
        g, gh0, gh1, gS, gwr = _frame_vjp(ctx.c, ctx.saved, _as_c(gx), _as_c(gq), _as_c(gvw), _as_c(gs.T), _as_c(gsig))
        gx, gq, gvw, gs, gsig = (torch.from_numpy(a) for a in g)
        gS = (torch.as_tensor(a, dtype=torch.float64) for a in gS)
        return (None, gx, gq, gvw, gs.T, gsig, torch.from_numpy(gh0.T), torch.from_numpy(gh1.T), *gS,
                torch.from_numpy(gwr) if ctx.has_wrench else None)


# A culled rollout picks its points along a guessed trajectory this much [m] beyond the contact's reach, so that the
# rollout rarely strays enough to need a second pass. Teacher-forced world-model windows (TACO Shadow, 7 chunks of 3
# frames, guessed along the recording) redo 3.8 of 7 chunks at 5 mm, 1.2 at 1 cm, 0.3 at 2 cm (2x the points)
CULL_SLACK = 0.01


class QuasiSim(torch.nn.Module):
    """Differentiable quasi-physical simulator: a kinematic hand point set, one rigid object, a table (DESIGN §5).

    Learnable S (log-parametrised, positive): mass, inertia_diag (principal, in the mesh frame, about the centre of
    mass), lin_damping [N s/m], ang_damping [N m s]. Poses in and out are the object mesh frame's (pos, wxyz quat);
    internally the state is the centre of mass's. `rollout` is differentiable wrt hand points (hence controls) and S.
    float64 throughout (the inner loop is numba-compiled float64). The hand's contact surface is the mesh moved
    `contact_skin` [m] outward (Args.contact_skin: walls thinner than the grid); the table meets the hull itself.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, fps: float, substeps: int = 1,
                 table_z: float | None = None, density: float = 400.0,
                 gravity: float = 9.81, sdf_spacing: float = 0.004, object_points: int = 128,
                 contact_smoothing: float = 5e-4, contact_skin: float = 0.0, seed: int = 0):
        super().__init__()
        f64 = torch.float64
        mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
        hull = mesh.convex_hull
        mass = density * hull.volume
        inertia = np.diag(hull.moment_inertia) * density
        self.fps, self.substeps, self.gravity = float(fps), int(substeps), float(gravity)
        self.dt = 1.0 / (self.fps * self.substeps)
        self.table_z = table_z
        self.beta = 1.0 / contact_smoothing
        self.sdf = build_object_sdf(mesh.vertices, mesh.faces, spacing=sdf_spacing, seed=seed)
        self.skin = float(contact_skin)
        self._grid = sdf_grid(self.sdf, self.skin)
        self.register_buffer("com_local", torch.tensor(hull.center_mass, dtype=f64))
        hv = hull.vertices
        if len(hv) > object_points:  # farthest-point subset keeps the extremes (the lowest point meets the table)
            keep = [int(np.argmin(hv[:, 2]))]
            d = np.linalg.norm(hv - hv[keep[0]], axis=1)
            while len(keep) < object_points:
                keep.append(int(np.argmax(d)))
                d = np.minimum(d, np.linalg.norm(hv - hv[keep[-1]], axis=1))
            hv = hv[keep]
        self.register_buffer("object_points", torch.tensor(hv - hull.center_mass, dtype=f64))
        self._guess = None  # the last culled rollout's trajectory: where to look for contacts next time
        self.log_mass = torch.nn.Parameter(torch.tensor(np.log(mass), dtype=f64))
        self.log_inertia = torch.nn.Parameter(torch.tensor(np.log(inertia), dtype=f64))
        self.log_lin_damping = torch.nn.Parameter(torch.tensor(np.log(1e-3), dtype=f64))
        self.log_ang_damping = torch.nn.Parameter(torch.tensor(np.log(1e-5), dtype=f64))

    # ---- S ----
    def S(self) -> dict:
        """The parameters as values. Identification moves the principal moments freely in log space and can leave
        the triangle inequality (b5: DexMV EyeSight ended at I = [3.4, 4.2, 11.2]e-4); the largest moment is clamped
        to the sum of the other two, so every S is a rigid body (a physical S is returned unchanged)."""
        inertia = self.log_inertia.exp()
        inertia = torch.minimum(inertia, inertia[[1, 0, 0]] + inertia[[2, 2, 1]])
        return dict(mass=self.log_mass.exp(), inertia_diag=inertia,
                    lin_damping=self.log_lin_damping.exp(), ang_damping=self.log_ang_damping.exp())

    def set_S(self, S: dict) -> None:
        with torch.no_grad():
            for name, p in (("mass", self.log_mass), ("inertia_diag", self.log_inertia),
                            ("lin_damping", self.log_lin_damping), ("ang_damping", self.log_ang_damping)):
                p.copy_(torch.as_tensor(S[name], dtype=p.dtype).log())

    def S_parameters(self) -> list[torch.nn.Parameter]:
        return [self.log_mass, self.log_inertia, self.log_lin_damping, self.log_ang_damping]

    def S_log(self) -> list[torch.Tensor]:
        """The log-space parameters themselves, for resuming exactly: S() clamps the largest principal moment, so
        set_S(S()) moves it wherever identification left the triangle inequality, and the stiff rows amplify that
        (DexMV Shadow 50:110, row 8's raw moment 1.26e-3 clamped to 1.11e-3: the final row 42.3 deg resumed as 45.9)."""
        return [p.detach().clone() for p in self.S_parameters()]

    def set_S_log(self, values: list[torch.Tensor]) -> None:
        with torch.no_grad():
            for p, v in zip(self.S_parameters(), values, strict=True):
                p.copy_(v)

    # ---- geometry ----
    def sdf_lookup(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) points in the mesh frame -> signed distance (N,) and outward unit normal (N,3): trilinear in the
        grid (distance, gradient), differentiable in p; beyond the grid the distance to the grid box is added."""
        return _SDFLookup.apply(p.to(torch.float64), self._grid)

    def object_frame(self, points: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        """World points (..., P, 3) -> the mesh frame of the object at mesh-frame poses pos (..., 3), quat (..., 4)."""
        return (points - pos[..., None, :]) @ quat_to_mat(quat)

    def penetration(self, points: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        """Depth [m] of world points (T, P, 3) inside the object at poses (T,3), (T,4): relu(-sdf), (T, P)."""
        local = self.object_frame(points, pos, quat)
        d, _ = self.sdf_lookup(local.reshape(-1, 3))
        return torch.relu(-d).reshape(points.shape[:-1])

    # ---- dynamics ----
    def init_state(self, pos: torch.Tensor, quat: torch.Tensor, vel=None, angvel=None, num_points: int = 0,
                   num_table: int | None = None) -> dict:
        """State from a mesh-frame pose and the mesh origin's linear / world angular velocity (default at rest)."""
        dt = torch.float64
        pos, quat = torch.as_tensor(pos, dtype=dt), torch.as_tensor(quat, dtype=dt)
        quat = quat / quat.norm()
        w = torch.zeros(3, dtype=dt) if angvel is None else torch.as_tensor(angvel, dtype=dt)
        r = quat_to_mat(quat) @ self.com_local
        v = torch.zeros(3, dtype=dt) if vel is None else torch.as_tensor(vel, dtype=dt) + torch.cross(w, r, dim=-1)
        n = num_points + (len(self.object_points) if num_table is None else num_table)
        return dict(x=pos + r, q=quat, vw=torch.cat([v, w]), s=torch.zeros(n, 3, dtype=dt),
                    sig=torch.ones(n, dtype=dt))

    def pose(self, state: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Mesh-frame pose (pos, quat) of a state (or of stacked states)."""
        return state["x"] - quat_to_mat(state["q"]) @ self.com_local, state["q"]

    def _point_params(self, row: dict, num_points: int, share: int, table_keep: torch.Tensor | None = None
                      ) -> Contacts:
        """What step() needs besides the state, for P hand points then the kept table points (all hull points by
        default): per contact k_n, k_d, k_f, mu and the softplus sharpness beta (d_c enters as beta d_c), the hand's
        stiffness shared out 1/share, the table's 1/(number of hull points); the object's points, the SDF grid, the
        step's constants."""
        obj = self.object_points if table_keep is None else self.object_points[table_keep]
        n_all, n_o = len(self.object_points), len(obj)
        # the table is TABLE_ROW in every stage, never the hand's curriculum row: that is up to 100x softer, and a
        # resting object sinks into it (DexMV's bottle 1.3 mm, rolling 4.5 deg in 10 frames)
        tab = TABLE_ROW if self.table_z is not None else dict(k_n=0.0, k_d=0.0, k_f=0.0, mu=0.0)
        up = np.zeros((3, n_o))
        up[2] = 1.0
        per = {}
        for name in ("d_c", "k_n", "k_d", "k_f", "mu"):
            hand = row[name] / share if name.startswith("k") else row[name]
            table = (tab[name] / n_all if name.startswith("k") else tab[name]) if name != "d_c" else 0.0
            per[name] = np.concatenate([np.full(num_points, float(hand)), np.full(n_o, float(table))])
        beta = np.concatenate([np.full(num_points, self.beta), np.full(n_o, 1e5)])
        return Contacts(grid=self._grid, obj=np.ascontiguousarray(obj.numpy().T), up=up, far=np.ones(n_o),
                        zeros=np.zeros((3, n_o)), com=np.ascontiguousarray(self.com_local.numpy()[:, None]),
                        dt=self.dt, fps=self.fps, substeps=self.substeps, gravity=self.gravity,
                        has_table=self.table_z is not None, table_z=float(self.table_z or 0.0), k_n=per["k_n"],
                        k_d=per["k_d"], k_f=per["k_f"], mu=per["mu"], beta=beta, bdc=beta * per["d_c"],
                        kdt=self.dt * per["k_n"] + per["k_d"])

    def step(self, state: dict, h0: torch.Tensor, h1: torch.Tensor, params: dict, S: dict,
             wrench: torch.Tensor | None = None) -> dict:
        """One frame: `substeps` substeps with the hand points moving linearly from h0 to h1 (P, 3) at velocity
        (h1 - h0) fps; params from _point_params (for these P), S from S(); wrench (6,) an extra world force / torque
        about the centre of mass. Linearly implicit in the object's velocity (v, w): the contact forces at the end of
        each substep, linearised, enter M' = M + dt (D + sum_i J_i^T (dt K_i + C_i) J_i). One autograd node."""
        out = _Frame.apply(params, state["x"], state["q"], state["vw"], state["s"], state["sig"], h0, h1, S["mass"],
                           S["inertia_diag"], S["lin_damping"], S["ang_damping"], wrench)
        return dict(zip(("x", "q", "vw", "s", "sig"), out, strict=True))

    def min_sdf(self, hand_points: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        """Per hand point of (..., T, P, 3), a lower bound (nearest voxel minus one voxel diagonal) of the smallest
        signed distance a step sees, frame t+1's point vs. the object at frame t (poses (..., T, 3), (..., T, 4)):
        cheap enough to run on every point every rollout. Returns (..., P)."""
        lead, (T, P) = hand_points.shape[:-3], hand_points.shape[-3:-1]
        d = _min_voxel_distance(self._grid, _as_c(hand_points.reshape(-1, T, P, 3)[:, 1:].to(torch.float64)),
                                _as_c(pos.reshape(-1, T, 3)[:, :-1]), _as_c(quat.reshape(-1, T, 4)[:, :-1]))
        return torch.from_numpy(d - 0.87 * self.sdf["spacing"]).to(pos.dtype).reshape(*lead, P)

    def _table_near(self, pos: torch.Tensor, quat: torch.Tensor, margin: float) -> torch.Tensor:
        """Hull points (..., N) that come within margin of the table along poses (..., T, 3), (..., T, 4)."""
        with torch.no_grad():
            z = (quat_to_mat(quat) @ (self.object_points + self.com_local).T)[..., 2, :] + pos[..., 2:]
            return z.amin(-2) < self.table_z + margin

    def rollout(self, hand_points: torch.Tensor, row: dict, pos0, quat0, vel0=None, angvel0=None,
                wrench: torch.Tensor | None = None, cull: bool = True, share: int | None = None,
                wrench_fn=None, guess: tuple | None = None, lengths=None) -> dict:
        """Simulate the object through a hand point trajectory (T, P, 3) [world] under one curriculum row.

        Frame 0 is the given state; frames t -> t+1 take `substeps` substeps with hand points linearly interpolated.
        Batched: hand_points (B, T, P, 3) with pos0 (B, 3), quat0 (B, 4), vel0 / angvel0 (B, 3), wrench (B, T-1, 6)
        are B independent rollouts stepped frame by frame together; lengths (B,) ends rollout b at frame lengths[b]-1
        (its later poses repeat that one's).
        wrench (T-1, 6): an extra world force / torque about the centre of mass per frame (residual physics).
        wrench_fn(t, state, members) -> (len(members), 6): another one, computed (differentiably) from frame t's
        states x (A, 3), q (A, 4), vw (A, 6) of the batch members (indices) still running, added to their wrench[t].
        cull: only hand points within d_c + 20 smoothing widths of the object, and hull points within 1 cm of the
        table, enter the pass that counts (the others' forces are < k e^-20, i.e. the result is the same), per
        batch member: chosen along `guess` (pos, quat trajectories shaped like the output), else the previous
        culled rollout's trajectory, else a full no-grad pass, CULL_SLACK to spare; then checked on this rollout's,
        and the members that missed a point redone with more. Without a guess it runs only with autograd on (a
        no-grad full pass costs what the guess pass would).
        share: the point count the stiffness is shared over (default P; the culled pass keeps the full P).
        Returns pos (T,3), quat (T,4) of the mesh frame, the final state, hand_keep (the indices of the hand points
        simulated: every point that can touch the object) and points_simulated (with the table's, when culled);
        batched: (B, ...) poses and one state, hand_keep and points_simulated per member."""
        batched = hand_points.dim() == 4
        f64 = torch.float64

        def batch(a):  # every input with a leading batch axis
            if a is None:
                return None
            a = torch.as_tensor(a, dtype=f64)
            return a if batched else a[None]

        hand_points = batch(hand_points)
        pos0, quat0, vel0, angvel0, wrench = (batch(a) for a in (pos0, quat0, vel0, angvel0, wrench))
        if guess is not None and not batched:
            guess = tuple(g[None] for g in guess)
        B, T, P = hand_points.shape[:3]
        lengths = [T] * B if lengths is None else [int(n) for n in lengths]
        args = (row, pos0, quat0, vel0, angvel0, wrench, share or max(P, 1), wrench_fn, lengths)
        everyone = list(range(B))
        if cull and P and (torch.is_grad_enabled() or guess is not None):
            margin = row["d_c"] + 20 / self.beta
            if guess is None and self._guess is not None and self._guess[0].shape == (B, T, 3):
                guess = self._guess
            if guess is None:
                with torch.no_grad():
                    out = self._rollout(everyone, hand_points, None, None, *args)
                guess = (out["pos"], out["quat"])
            guess = tuple(g.detach().clone() for g in guess)
            keep = torch.zeros(B, P, dtype=torch.bool)
            tkeep = torch.zeros(B, len(self.object_points), dtype=torch.bool)
            has_table = self.table_z is not None
            pos, quat, states, todo = [None] * B, [None] * B, [None] * B, everyone
            for _ in range(4):  # chosen with CULL_SLACK to spare, checked without; redone only where one was missed
                keep[todo] |= self.min_sdf(hand_points[todo], guess[0][todo], guess[1][todo]) < margin + CULL_SLACK
                if has_table:
                    tkeep[todo] |= self._table_near(guess[0][todo], guess[1][todo], 0.01 + CULL_SLACK)
                out = self._rollout(todo, hand_points, keep, tkeep, *args)
                for j, b in enumerate(todo):
                    pos[b], quat[b], states[b] = out["pos"][j], out["quat"][j], out["state"][j]
                guess[0][todo], guess[1][todo] = out["pos"].detach(), out["quat"].detach()
                missed = ((self.min_sdf(hand_points[todo], guess[0][todo], guess[1][todo]) < margin)
                          & ~keep[todo]).any(1)
                if has_table:
                    missed |= (self._table_near(guess[0][todo], guess[1][todo], 0.01) & ~tkeep[todo]).any(1)
                todo = [b for b, m in zip(todo, missed.tolist(), strict=True) if m]
                if not todo:
                    break
            self._guess = guess
            out = dict(pos=torch.stack(pos), quat=torch.stack(quat), state=states,
                       points_simulated=(keep.sum(1) + tkeep.sum(1)).tolist(),
                       hand_keep=[torch.nonzero(k).squeeze(1) for k in keep])
        else:
            out = self._rollout(everyone, hand_points, None, None, *args)
            out["hand_keep"] = [torch.arange(P)] * B
        if not batched:
            out = {k: v[0] for k, v in out.items()}
        return out

    def _rollout(self, members, hand_points, keep, table_keep, row, pos0, quat0, vel0, angvel0, wrench, share,
                 wrench_fn, lengths) -> dict:
        """The batch members `members` (indices into every batched argument) of rollout(), each with its kept
        points; poses (len(members), T, ...)."""
        T = hand_points.shape[1]
        S = self.S()
        params, states, frames = {}, {}, {}
        for b in members:
            pts = hand_points[b] if keep is None else hand_points[b][:, keep[b]]
            params[b] = self._point_params(row, pts.shape[1], share, None if table_keep is None else table_keep[b])
            states[b] = self.init_state(pos0[b], quat0[b], None if vel0 is None else vel0[b],
                                        None if angvel0 is None else angvel0[b], pts.shape[1], params[b].obj.shape[1])
            frames[b] = pts.unbind(0)  # one autograd node for all frames' slices
        xs, qs = {b: [states[b]["x"]] for b in members}, {b: [states[b]["q"]] for b in members}
        for t in range(T - 1):
            running = [b for b in members if t < lengths[b] - 1]
            if not running:
                break
            wr = [None if wrench is None else wrench[b, t] for b in running]
            if wrench_fn is not None:
                now = {k: torch.stack([states[b][k] for b in running]) for k in ("x", "q", "vw")}
                wr = [e if w is None else e + w for e, w in zip(wrench_fn(t, now, running).unbind(0), wr, strict=True)]
            for b, w in zip(running, wr, strict=True):
                states[b] = self.step(states[b], frames[b][t], frames[b][t + 1], params[b], S, w)
                xs[b].append(states[b]["x"])
                qs[b].append(states[b]["q"])
        x = torch.stack([torch.stack(xs[b] + xs[b][-1:] * (T - len(xs[b]))) for b in members])
        q = torch.stack([torch.stack(qs[b] + qs[b][-1:] * (T - len(qs[b]))) for b in members])
        pos, quat = self.pose(dict(x=x, q=q))
        return dict(pos=pos, quat=quat, state=[states[b] for b in members])


def object_loss(pos: torch.Tensor, quat: torch.Tensor, ref_pos: torch.Tensor, ref_quat: torch.Tensor) -> torch.Tensor:
    """Seed eq. 2: mean over frames of (1 - |q . q_ref|) + ||t - t_ref|| (|.| makes q and -q equal)."""
    ref_pos, ref_quat = ref_pos.to(pos.dtype), ref_quat.to(quat.dtype)
    return ((1 - (quat * ref_quat).sum(-1).abs()) + (pos - ref_pos).norm(dim=-1)).mean()


def identify_S(sim: QuasiSim, rollout, ref_pos: torch.Tensor, ref_quat: torch.Tensor, iters: int = 100,
               lr: float = 5e-4, patience: int = 20, tol: float = 1e-4) -> dict:
    """Fit S (controls fixed) so that rollout() -> dict(pos, quat) tracks a reference trajectory (Adam on log S);
    stops early when the loss has not improved by a relative `tol` for `patience` iterations."""
    opt = torch.optim.Adam(sim.S_parameters(), lr=lr)
    best, since, losses = float("inf"), 0, []
    for _ in range(iters):
        out = rollout()
        loss = object_loss(out["pos"], out["quat"], ref_pos, ref_quat)
        if not torch.isfinite(loss):
            raise FloatingPointError("identify_S: loss is not finite (the simulation diverged)")
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        since = 0 if losses[-1] < best * (1 - tol) else since + 1
        best = min(best, losses[-1])
        if since >= patience:
            break
    return dict(iters=len(losses), loss_first=losses[0], loss_last=losses[-1])


# ==== TRANSFER STAGES ====
# Seed C.3 on a laptop CPU: (1) the human hand fitted to the demo, its point set (alpha > 0) optimised to move the
# object as the demo does; (2) the robot retargeted from keypoints, dense nearest-neighbour correspondences from the
# human points, the robot point set optimised to follow them and move the object; (3) the articulated robot hand
# (alpha = 0) through the rest of the curriculum, each simulator alternating identification of S (controls fixed) and
# control optimisation (S fixed). Controls are the joint targets per frame; the hand follows them kinematically.

TRANSFER_VERSION = 1
LOST_CM = 2.0  # a stage's simulated object that stays this far [cm] from its reference is lost (metric lost_frame)


def lost_frame(trans_err_cm: np.ndarray) -> int:
    """The frame from which on an object trajectory's error (T,) [cm] stays above LOST_CM (T: never lost)."""
    near = np.flatnonzero(np.asarray(trans_err_cm) <= LOST_CM)
    T = len(trans_err_cm)
    return T if len(near) and near[-1] == T - 1 else (int(near[-1]) + 1 if len(near) else 0)


def point_trajectory(fk: TorchFK, body: torch.Tensor, local: torch.Tensor, q: torch.Tensor,
                     actuation: torch.Tensor | None = None, alpha: float = 0.0) -> torch.Tensor:
    """World hand points (T, P, 3) for joints q (T, nq): attached to their bodies (FK) plus, in the relaxed point set,
    the free offset alpha * a_i of each point's actuation (seed eq. 5 at quasi-static equilibrium)."""
    pts = fk.transform_points(q, body, local.to(q.dtype))
    return pts if actuation is None or alpha == 0 else pts + alpha * actuation


def knot_basis(T: int, every: int, dtype=torch.float64) -> torch.Tensor:
    """(T, K) piecewise-linear interpolation to T frames from K knots `every` frames apart (and one at the last)."""
    knots = torch.as_tensor(sorted(set(range(0, T - 1, every)) | {T - 1}), dtype=dtype)
    t = torch.arange(T, dtype=dtype)
    seg = torch.clamp(torch.searchsorted(knots, t, right=True) - 1, 0, len(knots) - 2)
    u = (t - knots[seg]) / (knots[seg + 1] - knots[seg])
    w = torch.zeros(T, len(knots), dtype=dtype)
    w[torch.arange(T), seg] = 1 - u
    w[torch.arange(T), seg + 1] += u
    return w


def _second_diff(x: torch.Tensor) -> torch.Tensor:
    return (x[2:] - 2 * x[1:-1] + x[:-2]).square().mean() if len(x) > 2 else x.sum() * 0


def demo_velocity(demo: Demo) -> tuple[np.ndarray, np.ndarray]:
    """Object linear and world angular velocity at frame 0 by finite differences (the rollout's initial state)."""
    if demo.num_frames < 2:
        return np.zeros(3), np.zeros(3)
    v = (demo.object_pos[1] - demo.object_pos[0]) * demo.fps
    q0, q1 = torch.as_tensor(demo.object_quat[:2], dtype=torch.float64)
    dq = quat_mul(q1, q0 * torch.tensor([1.0, -1, -1, -1], dtype=torch.float64))
    dq = dq * torch.sign(dq[0] + 1e-12)
    return v.astype(np.float64), (2 * dq[1:] * demo.fps).numpy()


def demo_sha256(demo: Demo) -> str:
    """Hash of the demo-v1 arrays of the window (what the run tracked; a folder source has no single file)."""
    h = hashlib.sha256()
    for name in ("hand_keypoints", "hand_points", "object_pos", "object_quat", "object_vertices", "object_faces"):
        x = getattr(demo, name)
        if x is not None:
            h.update(name.encode() + np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def optimise(groups: list[dict], closure, iters: int, patience: int, tol: float, desc: str, writer=None,
             tag: str = "") -> dict:
    """Adam over param groups on closure() -> (loss, dict of logged terms); keeps the best iterate, stops early
    after `patience` iterations without a relative improvement `tol`. A step that makes the simulation diverge is
    reported and undone (the best iterate is kept and this optimisation stops); divergence at the starting point
    itself stops the run."""
    from tqdm import tqdm

    params = [p for g in groups for p in g["params"]]
    opt = torch.optim.Adam(groups)
    best, best_vals, since, log = float("inf"), [p.detach().clone() for p in params], 0, []
    bar = tqdm(range(iters), desc=desc, leave=False, file=sys.stderr, disable=iters == 0)
    diverged = None
    for it in bar:
        try:
            loss, terms = closure()
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss became {loss.item()}")
        except FloatingPointError as e:
            if it == 0:
                raise FloatingPointError(f"{desc}: {e} at the starting point (the simulation diverged)") from e
            diverged = it
            print(f"warning: {desc}: the simulation diverged at iteration {it} ({e}); kept the best iterate and "
                  f"stopped this optimisation", file=sys.stderr)
            break
        val = loss.item()
        log.append(val)
        if writer is not None:
            writer.add_scalar(f"{tag}/loss", val, it)
            for k, v in terms.items():
                writer.add_scalar(f"{tag}/{k}", v, it)
        bar.set_postfix(loss=f"{val:.4g}")
        improved = val < best * (1 - tol)
        if improved:  # the parameters this loss was evaluated at, before the step moves them
            best, since = val, 0
            best_vals = [p.detach().clone() for p in params]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if not improved:
            since += 1
            if since >= patience:
                break
    with torch.no_grad():
        for p, v in zip(params, best_vals, strict=True):
            p.copy_(v)
    return dict(iters=len(log), loss_first=log[0] if log else None, loss_best=best if log else None,
                diverged_at=diverged)


class TransferProblem:
    """Everything one clip's transfer optimises against: the demo as tensors, the simulator, the loss terms."""

    def __init__(self, args: Args, demo: Demo):
        if not demo.has_object:
            raise InputError(f"--demo {args.demo}: the clip has no object: nothing to transfer")
        if demo.num_frames < 3:
            raise InputError(f"--demo {args.demo}: needs at least 3 frames, the window has {demo.num_frames}")
        self.args, self.demo, self.T = args, demo, demo.num_frames
        if args.horizon_step < 0:
            raise InputError(f"--horizon-step: must be >= 0 (0 = off), got {args.horizon_step}")
        if args.max_stiffening != 0 and not args.max_stiffening > 1:
            raise InputError(f"--max-stiffening: must be > 1 (or 0 = off), got {args.max_stiffening}")
        self.rows, self.row_names = refine_curriculum(curriculum_rows(args.curriculum, args.curriculum_table),
                                                      args.max_stiffening)
        R0 = quat_to_mat_np(demo.object_quat[0])
        self.table_z = float((demo.object_vertices @ R0.T + demo.object_pos[0])[:, 2].min())
        self.sim = QuasiSim(demo.object_vertices, demo.object_faces, fps=demo.fps, substeps=args.substeps,
                            table_z=self.table_z, density=args.object_density,
                            sdf_spacing=args.sdf_spacing, contact_smoothing=args.contact_smoothing,
                            contact_skin=args.contact_skin, seed=args.seed)
        f64 = torch.float64
        self.ref_pos = torch.as_tensor(demo.object_pos, dtype=f64)
        self.ref_quat = torch.as_tensor(demo.object_quat, dtype=f64)
        self.ref_kp = torch.as_tensor(demo.hand_keypoints, dtype=f64)
        if args.init_velocity not in ("rest", "demo"):
            raise InputError(f"--init-velocity: 'rest' or 'demo', got {args.init_velocity!r}")
        self.vel0, self.angvel0 = demo_velocity(demo) if args.init_velocity == "demo" else (None, None)

    def simulate(self, pts: torch.Tensor, row: dict) -> dict:
        return self.sim.rollout(pts, row, self.ref_pos[0], self.ref_quat[0], self.vel0, self.angvel0)

    def losses(self, hand: Hand, fk: TorchFK, body, local, q_raw, act, row: dict, target: str, corr=None,
               human_pts=None, horizon: int | None = None) -> tuple[torch.Tensor, dict, dict]:
        """Seed eq. 1 (w_obj eq. 2 + w_hand eq. 3) plus smoothness, joint limits, penetration and point offsets.
        target: 'keypoints' (eq. 3 on the hand's keypoint sites; all 21 for the human hand) or 'points' (stage 2:
        mean distance of each human point to its corresponding robot point). horizon: eq. 2 over the first this
        many frames only (--horizon-step)."""
        a = self.args
        q = project_qpos(hand, q_raw)
        pts = point_trajectory(fk, body, local, q, act, row["alpha"])
        out = self.simulate(pts, row)
        h = horizon or self.T
        terms = dict(obj=object_loss(out["pos"][:h], out["quat"][:h], self.ref_pos[:h], self.ref_quat[:h]))
        if target == "points":
            terms["hand"] = (pts[:, corr] - human_pts).norm(dim=-1).mean()
        else:
            sites, idx = self.keypoint_sites(hand)
            terms["hand"] = (fk.site_positions(q, sites) - self.ref_kp[:, idx]).norm(dim=-1).mean()
        lo = torch.as_tensor(hand.joint_range[:, 0], dtype=q_raw.dtype)
        hi = torch.as_tensor(hand.joint_range[:, 1], dtype=q_raw.dtype)
        terms["limit"] = (torch.relu(q_raw - hi) + torch.relu(lo - q_raw)).square().sum(-1).mean()
        terms["smooth"] = _second_diff(q_raw) + (_second_diff(row["alpha"] * act) if act is not None else 0.0)
        # only simulated points can be inside the object (the others stayed > d_c away from it)
        depth = self.sim.penetration(pts[:, out["hand_keep"]], out["pos"].detach(), out["quat"].detach())
        terms["pen"] = depth.square().sum(1).mean() / pts.shape[1]
        terms["act"] = (row["alpha"] * act).square().sum(-1).mean() if act is not None else torch.zeros(())
        loss = (a.w_obj * terms["obj"] + a.w_hand * terms["hand"] + a.w_limit * terms["limit"]
                + a.w_smooth * terms["smooth"] + a.w_pen * terms["pen"] + a.w_act * terms["act"])
        return loss, {k: float(v.detach()) for k, v in terms.items()}, dict(out=out, pts=pts, q=q, depth=depth)

    def curriculum_row(self, hand: Hand, fk: TorchFK, body, local, q: torch.Tensor, row: dict, label: str,
                       writer=None, tag: str = "") -> dict:
        """One articulated simulator of stage 3: identify S with the controls fixed, then optimise the controls q
        (in place, best iterate kept) with S fixed. Returns the stage entry (opt / ident logs, metrics, trajectory)."""
        a = self.args
        self.sim._guess = None

        def s_closure():
            loss, terms, _ = self.losses(hand, fk, body, local, q.detach(), None, row, "keypoints")
            return loss, terms
        identified = self.sim.S_parameters() if a.identify_mass else [self.sim.log_lin_damping,
                                                                        self.sim.log_ang_damping]
        ident = optimise([dict(params=identified, lr=a.lr_s)], s_closure, a.s_iters, a.patience, a.tol,
                         f"{label} identify S", writer, f"{tag}_S")

        basis = knot_basis(self.T, a.knot_every, q.dtype)
        q_start = q.detach().clone()
        knots = torch.zeros(basis.shape[1], q.shape[1], dtype=q.dtype, requires_grad=True)

        def lost_from() -> int:
            with torch.no_grad():
                _, _, res = self.losses(hand, fk, body, local, q_start + basis @ knots, None, row, "keypoints")
            return lost_frame(100 * (res["out"]["pos"] - self.ref_pos).norm(dim=-1).numpy())

        horizon = self.T if a.horizon_step <= 0 else min(self.T, lost_from() + a.horizon_step)
        parts = []
        while True:
            def closure(h=horizon):
                loss, terms, _ = self.losses(hand, fk, body, local, q_start + basis @ knots, None, row, "keypoints",
                                             horizon=h)
                return loss, terms
            short = horizon < self.T
            parts.append(dict(optimise([dict(params=[knots], lr=a.lr)], closure, a.ctrl_iters, a.patience, a.tol,
                                       f"{label} controls" + (f" (frames < {horizon})" if short else ""), writer,
                                       f"{tag}_ctrl" + (f"_h{horizon}" if short else "")), horizon=horizon))
            if not short:
                break
            horizon = min(self.T, max(horizon, lost_from()) + a.horizon_step)
        opt_log = dict(parts[-1], parts=parts[:-1])
        with torch.no_grad():
            q.copy_(q_start + basis @ knots)
            _, _, res = self.losses(hand, fk, body, local, q, None, row, "keypoints")
        return dict(q=q.detach().clone(), row=row, opt=opt_log, ident=ident, S=_S_plain(self.sim),
                    metrics=self.metrics(hand, fk, res["q"], res["pts"], res["out"], res["depth"], row),
                    object_pos=res["out"]["pos"].detach(), object_quat=res["out"]["quat"].detach())

    @staticmethod
    def keypoint_sites(hand: Hand) -> tuple[list[str], np.ndarray]:
        if hand.name == "human":
            return list(HUMAN_KEYPOINT_SITES), np.arange(21)
        return list(hand.keypoint_sites), np.asarray(hand.human_keypoint_index)

    def metrics(self, hand: Hand, fk: TorchFK, q: torch.Tensor, pts: torch.Tensor, out: dict, depth, row: dict
                ) -> dict:
        """DESIGN §7 metrics plus why an object is lost (the simulator's grip at this row): lost_frame, the frame
        from which on the simulated object stays LOST_CM from its reference (T if never); contact_points, points within
        d_c of the simulated object (mean over frames); grip_n, the sum of their normal-force magnitudes [N] (median
        over frames), against weight_n = m g: friction can carry at most mu grip_n."""
        with torch.no_grad():
            kp = fk.site_positions(q, list(hand.keypoint_sites)).numpy()
            d, _ = self.sim.sdf_lookup(self.sim.object_frame(pts, out["pos"], out["quat"]).reshape(-1, 3))
            d = d.reshape(pts.shape[:2])
            beta = self.sim.beta
            grip = row["k_n"] / pts.shape[1] * torch.nn.functional.softplus(beta * (row["d_c"] - d)) / beta
            weight = float(self.sim.S()["mass"]) * self.sim.gravity
        pen = depth.detach().amax(1).numpy() * 1000.0 if depth.shape[1] else np.zeros(self.T)
        m = compute_metrics(self.demo, out["pos"].detach().numpy(), out["quat"].detach().numpy(), kp,
                            hand.human_keypoint_index, pts.detach().numpy(), pen)
        return dict(m, lost_frame=lost_frame(m.pop("per_frame")["trans_err_cm"]),
                    contact_points=float((d < row["d_c"]).sum(1).double().mean()),
                    grip_n=float(grip.sum(1).median()), weight_n=weight)


def correspondences(human_pts: torch.Tensor, robot_pts: torch.Tensor) -> torch.Tensor:
    """Seed A.3: for each human point, the robot point nearest to it (distance averaged over the frames)."""
    with torch.no_grad():
        d = torch.zeros(human_pts.shape[1], robot_pts.shape[1], dtype=human_pts.dtype)
        for t in range(len(human_pts)):
            d += torch.cdist(human_pts[t], robot_pts[t].to(human_pts.dtype))
        return d.argmin(1)


def save_checkpoint(obj: dict, path: str) -> None:
    """torch.save through a temporary file and a rename, so a crash never leaves a half-written checkpoint."""
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _S_plain(sim: QuasiSim) -> dict:
    return {k: (v.detach().tolist() if v.dim() else float(v.detach())) for k, v in sim.S().items()}


def run_transfer(args: Args, demo: Demo) -> dict:
    """Stages 1-2 of the pipeline for one clip and hand: writes runs/NAME/transfer.pt (DESIGN §9), stages.pt (resume),
    args.json, TensorBoard events, transfer.json (= the printed last line) and final.mp4."""
    from torch.utils.tensorboard import SummaryWriter

    t_start = time.time()
    if args.hand not in HAND_NAMES:
        raise InputError(f"--hand: unknown hand {args.hand!r} (choose from {', '.join(HAND_NAMES)})")
    for name in ("substeps", "num_points", "human_points", "threads", "knot_every"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    prob = TransferProblem(args, demo)
    rows, sim, T = prob.rows, prob.sim, prob.T
    run = args.run_name or f"quasisim_transfer__{os.path.basename(args.demo.rstrip('/'))}__{args.seed}__{int(t_start)}"
    run_dir = os.path.join("runs", run)
    os.makedirs(run_dir, exist_ok=True)
    args_plain = json.loads(json.dumps(vars(args), default=list))
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(args_plain, f, sort_keys=True, indent=1)
    print(json.dumps({"curriculum": rows, "table_z": prob.table_z, "sdf_build_s": round(sim.sdf["build_s"], 2)}),
          file=sys.stderr)
    stages_path = os.path.join(run_dir, "stages.pt")
    sha = demo_sha256(demo)
    saved = {}
    if args.resume and os.path.exists(stages_path):
        saved = torch.load(stages_path, weights_only=True)
        if saved.get("demo_sha256") != sha or saved.get("args") != args_plain or \
                any("S_log" not in e for e in saved.get("stage", {}).values()):
            raise InputError(f"{stages_path}: made with other args, another demo window or an older version; pass "
                             f"--no-resume or another --run-name")
    state = dict(kind="transfer-stages", version=TRANSFER_VERSION, args=args_plain, demo_sha256=sha,
                 done=list(saved.get("done", [])), stage=dict(saved.get("stage", {})), log=list(saved.get("log", [])))
    writer = SummaryWriter(run_dir)
    f64 = torch.float64
    point_row = rows[0] if rows[0]["alpha"] > 0 else None

    def finish(name, entry):
        state["stage"][name] = dict(entry, S_log=sim.S_log())
        state["done"].append(name)
        state["log"].append(dict(stage=name, **{k: v for k, v in entry.items() if k in ("opt", "ident", "row")},
                                 metrics=entry["metrics"], S=entry["S"]))
        for k, v in entry["metrics"].items():
            writer.add_scalar(f"metrics/{k}", v, len(state["done"]))
        save_checkpoint(state, stages_path)
        tqdm_write(f"[{name}] " + json.dumps({k: round(v, 3) for k, v in entry["metrics"].items()}))

    def tqdm_write(msg):
        print(msg, file=sys.stderr)

    try:
        # ---- stage 1: the human hand and its point set ----
        if "human" not in state["done"]:
            human, q_h0, fit_info = fit_human_hand(demo.hand_keypoints)
            fk_h = TorchFK(human)
            body_h, local_h = sample_surface_points(human, args.human_points, seed=args.seed)
            q = torch.as_tensor(q_h0, dtype=f64).clone().requires_grad_(True)
            act = torch.zeros(T, args.human_points, 3, dtype=f64, requires_grad=True)
            opt_log = {}
            if point_row is not None:
                def closure():
                    loss, terms, _ = prob.losses(human, fk_h, body_h, local_h, q, act, point_row, "keypoints")
                    return loss, terms
                opt_log = optimise([dict(params=[q], lr=args.lr), dict(params=[act], lr=args.lr_actuation)],
                                   closure, args.point_iters, args.patience, args.tol, "stage 1 human point set",
                                   writer, "1_human")
            with torch.no_grad():
                row = point_row or rows[-1]
                _, _, res = prob.losses(human, fk_h, body_h, local_h, q, act, row, "keypoints")
            finish("human", dict(q=q.detach(), act=act.detach(), points=res["pts"].detach(), opt=opt_log,
                                 fit=fit_info["keypoint_err_mean_mm"], S=_S_plain(sim),
                                 metrics=prob.metrics(human, fk_h, res["q"], res["pts"], res["out"], res["depth"],
                                                      row)))
        human_pts = state["stage"]["human"]["points"]

        # ---- stage 2: the robot's point set ----
        hand = load_hand(args.hand)
        fk = TorchFK(hand)
        body, local = sample_surface_points(hand, args.num_points, seed=args.seed)
        if "robot_points" not in state["done"]:
            q_r0, rt_info = retarget(hand, demo.hand_keypoints, fps=demo.fps)
            q = torch.as_tensor(q_r0, dtype=f64).clone().requires_grad_(True)
            act = torch.zeros(T, args.num_points, 3, dtype=f64, requires_grad=True)
            with torch.no_grad():
                corr = correspondences(human_pts, point_trajectory(fk, body, local, project_qpos(hand, q)))
            opt_log = {}
            if point_row is not None:
                def closure():
                    loss, terms, _ = prob.losses(hand, fk, body, local, q, act, point_row, "points", corr, human_pts)
                    return loss, terms
                opt_log = optimise([dict(params=[q], lr=args.lr), dict(params=[act], lr=args.lr_actuation)],
                                   closure, args.point_iters, args.patience, args.tol, "stage 2 robot point set",
                                   writer, "2_robot_points")
            with torch.no_grad():
                row = point_row or rows[-1]
                _, _, res = prob.losses(hand, fk, body, local, q, act, row, "points", corr, human_pts)
            finish("robot_points", dict(q=q.detach(), act=act.detach(), opt=opt_log, S=_S_plain(sim),
                                        retarget_keypoint_err_mm=rt_info.get("keypoint_err_mean_mm"),
                                        metrics=prob.metrics(hand, fk, res["q"], res["pts"], res["out"],
                                                             res["depth"], row)))
        # ---- stage 3: the articulated hand through the contact curriculum ----
        q = state["stage"]["robot_points"]["q"].clone().requires_grad_(True)
        stopped_at = None
        first = 1 if point_row is not None else 0
        for i in range(first, len(rows)):
            name = prob.row_names[i]
            if name in state["done"]:
                q = state["stage"][name]["q"].clone().requires_grad_(True)
                sim.set_S_log(state["stage"][name]["S_log"])
                continue
            try:
                entry = prob.curriculum_row(hand, fk, body, local, q, rows[i], f"stage 3 {name}", writer,
                                            f"3_{name.removeprefix('curriculum_')}")
            except FloatingPointError as e:
                # a stiffer row that diverges even at its best iterate: the curriculum ends at the last stage that
                # finished (reported), rather than losing the whole transfer
                stopped_at = name
                last = state["stage"][state["done"][-1]]
                sim.set_S_log(last["S_log"])
                print(f"warning: {name} diverged ({e}); the transfer ends at {state['done'][-1]}", file=sys.stderr)
                break
            finish(name, entry)
    except FloatingPointError as e:
        writer.close()
        print(f"error: {e}; the finished stages are kept in {stages_path}", file=sys.stderr)
        sys.exit(1)

    # ---- outputs ----
    final = state["done"][-1]
    with torch.no_grad():
        q_final = project_qpos(hand, state["stage"][final]["q"])
        try:
            _, _, res = prob.losses(hand, fk, body, local, q_final, None, state["stage"][final].get("row", rows[-1]),
                                    "keypoints")
        except FloatingPointError as e:
            print(f"error: {e} (the final controls); the finished stages are kept in {stages_path}", file=sys.stderr)
            sys.exit(1)
    wall = time.time() - t_start
    metrics = {name: state["stage"][name]["metrics"] for name in state["done"]}
    demo_arrays = {k: torch.as_tensor(np.ascontiguousarray(v)) for k, v in dict(
        hand_keypoints=demo.hand_keypoints, hand_points=demo.hand_points, object_pos=demo.object_pos,
        object_quat=demo.object_quat, object_vertices=demo.object_vertices, object_faces=demo.object_faces).items()
        if v is not None}
    demo_arrays.update(format=DEMO_FORMAT, fps=float(demo.fps), source=demo.source)
    ckpt = dict(kind="transfer", version=TRANSFER_VERSION, args=args_plain, demo_path=args.demo, demo_sha256=sha,
                demo=demo_arrays, frames=args.frames, hand=hand.name, hand_params=dict(hand.params),
                fps=float(demo.fps),
                robot_qpos=q_final.float(), ctrl=torch.as_tensor(hand_ctrl(hand, q_final)).float(),
                object_pos=res["out"]["pos"].float(), object_quat=res["out"]["quat"].float(), S=sim.S(),
                curriculum=rows, curriculum_log=state["log"], stopped_at=stopped_at, metrics=metrics, wall_s=wall,
                hand_point_body=body, hand_point_local=local.float(),
                sim=dict(table_z=prob.table_z, substeps=args.substeps, sdf_spacing=args.sdf_spacing,
                         contact_smoothing=args.contact_smoothing, contact_skin=args.contact_skin))
    ckpt["S"] = {k: v.detach().float() for k, v in ckpt["S"].items()}
    save_checkpoint(ckpt, os.path.join(run_dir, "transfer.pt"))
    if args.video:
        keep = np.random.default_rng(args.seed).choice(args.num_points, min(300, args.num_points), replace=False)
        render_demo(demo, os.path.join(run_dir, "final.mp4"),
                    robot_frames=dict(points=res["pts"][:, keep].numpy(), object_pos=res["out"]["pos"].numpy(),
                                      object_quat=res["out"]["quat"].numpy()))
    figures = dict(metrics[final], wall_s=wall, stages=metrics, run=run_dir, hand=hand.name,
                   curriculum=args.curriculum, S=_S_plain(sim), final_stage=final, stopped_at=stopped_at)
    writer.close()
    with open(os.path.join(run_dir, "transfer.json"), "w") as f:
        json.dump(figures, f, sort_keys=True)
    print(json.dumps(figures, sort_keys=True))
    return figures


# ==== PICTURES ====

RENDER_MAX_FACES = 1500  # faces drawn per object mesh (a random subset of bigger meshes keeps matplotlib fast)
SKELETON_COLORS = ("tab:red", "tab:orange", "tab:green", "tab:blue", "tab:purple")  # thumb .. little


def _draw_scene(ax, title, keypoints, points, obj_world, faces, lims):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.cla()
    ax.set_title(title, fontsize=9)
    if obj_world is not None:
        ax.add_collection3d(Poly3DCollection(obj_world[faces], facecolor="tan", edgecolor="sienna", linewidth=0.1,
                                             alpha=0.5))
    if points is not None:
        ax.scatter(*points.T, s=1, c="gray", alpha=0.4, depthshade=False)
    if keypoints is not None:
        for f, color in enumerate(SKELETON_COLORS):
            chain = [0, *range(1 + 4 * f, 5 + 4 * f)]
            ax.plot(*keypoints[chain].T, "-o", color=color, markersize=2, linewidth=1.5)
    ax.set_xlim(lims[0])
    ax.set_ylim(lims[1])
    ax.set_zlim(lims[2])
    ax.set_box_aspect(lims[:, 1] - lims[:, 0])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")


def render_demo(demo: Demo, out_path: str, robot_frames=None, fps: float | None = None) -> str:
    """Draw a demo into an .mp4 (matplotlib 3D -> imageio-ffmpeg): hand skeleton, hand points and the object mesh;
    with robot_frames, a second panel beside it: an array (T, N, 3) of robot points (keypoints or surface samples)
    or a dict with "points" (T, N, 3) and optionally the robot run's "object_pos" (T, 3) / "object_quat" (T, 4)."""
    # matplotlib and imageio load only when a picture is drawn (they cost every other run a second of import)
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = demo.num_frames
    robot = robot_frames if robot_frames is None or isinstance(robot_frames, dict) else {"points": robot_frames}
    if robot is not None:
        robot = {k: np.asarray(v, dtype=np.float64) for k, v in robot.items()}
        if robot["points"].ndim != 3 or robot["points"].shape[0] != T or robot["points"].shape[2] != 3:
            raise InputError(f"render_demo: robot points: expected ({T}, N, 3), got {robot['points'].shape}")
    faces, obj = None, None
    if demo.has_object:
        rng = np.random.default_rng(0)
        faces = demo.object_faces
        if len(faces) > RENDER_MAX_FACES:
            faces = faces[rng.choice(len(faces), RENDER_MAX_FACES, replace=False)]

        def posed(pos, quat):
            return np.einsum("tij,vj->tvi", quat_to_mat_np(quat), demo.object_vertices) + pos[:, None]

        obj = posed(demo.object_pos, demo.object_quat)
        if robot is not None and "object_pos" in robot:
            robot["object"] = posed(robot["object_pos"], robot["object_quat"])
    clouds = [demo.hand_keypoints.reshape(-1, 3)]
    for extra in (demo.hand_points, obj, None if robot is None else robot["points"],
                  None if robot is None else robot.get("object")):
        if extra is not None:
            clouds.append(extra.reshape(-1, 3))
    allp = np.concatenate(clouds)
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.05) * 1.1
    lims = np.stack([centre - half, centre + half], 1)
    if demo.has_object:
        lims[2, 0] = min(lims[2, 0], -0.01)  # keep the support plane z = 0 in view
    ncols = 1 if robot is None else 2
    fig = plt.figure(figsize=(4.8 * ncols, 4.8), dpi=100)
    axes = [fig.add_subplot(1, ncols, i + 1, projection="3d") for i in range(ncols)]
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    tmp = f"{out_path}.tmp{os.getpid()}.mp4"
    with imageio.get_writer(tmp, fps=fps or demo.fps, codec="libx264", macro_block_size=16) as writer:
        for t in tqdm.trange(T, desc="render", leave=False):
            _draw_scene(axes[0], f"demo frame {t}/{T}", demo.hand_keypoints[t],
                        None if demo.hand_points is None else demo.hand_points[t],
                        None if obj is None else obj[t], faces, lims)
            if robot is not None:
                robot_obj = robot["object"][t] if "object" in robot else (None if obj is None else obj[t])
                _draw_scene(axes[1], "robot", None, robot["points"][t], robot_obj, faces, lims)
            fig.canvas.draw()
            writer.append_data(np.asarray(fig.canvas.buffer_rgba())[..., :3])
    plt.close(fig)
    os.replace(tmp, out_path)
    return out_path


# ==== MAIN ====


def main(args: Args) -> dict:
    try:
        if args.list_demos:
            return list_demos()
        demo = load_demo(args.demo, args.frames, mano_dir=args.mano_dir)
        if args.export_demo:
            save_demo(demo, args.export_demo)
            return _print_json_line({"exported": args.export_demo, "frames": demo.num_frames, "source": demo.source})
        if args.render_demo:
            render_demo(demo, args.render_demo)
            return _print_json_line({"rendered": args.render_demo, "frames": demo.num_frames, "source": demo.source})
        return run_transfer(args, demo)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    # run as the imported module, not as __main__: numba's on-disk cache finds the compiled simulator by its argument
    # types, and a __main__ module's NamedTuples are new types in every process (each run would recompile, ~1 min)
    import quasisim_transfer

    quasisim_transfer.main(quasisim_transfer.cli(quasisim_transfer.Args))
