"""PPO for the EyeSight hand: lift a block to a target point in MuJoCo (thesis 004; DESIGN.md §8).

    python ppo_eyesight.py                                    # thesis final config: delta, joint+control+box+force
    python ppo_eyesight.py --obs joint+control+box+force+randombox --curriculum success
    python ppo_eyesight.py --eval-checkpoint runs/<run>/agent.pt --eval-episodes 100 --capture-video

`import ppo_eyesight` registers the gymnasium environment `EyesightLift-v0` (one env, for checkers and other code);
training uses `LiftVec`, the same task batched over N environments and stepped with `mujoco.rollout` threads, so
physics, not Python, is the cost. Writes runs/<run>/ with TensorBoard events, args.json, agent.pt, result.json.
"""

from __future__ import annotations

import json
import os
import pathlib
import random
import re
import resource
import sys
import time
from dataclasses import asdict, dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering for --capture-video; before mujoco loads

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
from mujoco import rollout  # noqa: E402
from torch.distributions.normal import Normal  # noqa: E402
from torch.utils.tensorboard import SummaryWriter  # noqa: E402
from tqdm import tqdm  # noqa: E402

from quasisim_transfer import cli  # noqa: E402  (tyro.cli with each option's help as one paragraph)

ROOT = pathlib.Path(__file__).resolve().parent
HAND_XML = ROOT / "assets" / "eyesight_hand.xml"

OBS_TOKENS = {"joint": 12, "force": 3, "torque": 15, "box": 7, "control": 12}
"""observation components and their sizes; `history<n>` adds 12*n, `randombox` is a flag with no size"""
CONTROLLERS = ("position", "delta", "velocity")
CURRICULA = ("none", "progressive", "success")
PRESETS = ("thesis", "fast")
CONTROL_HZ = 25.0
EPISODE_STEPS = 50
SUCCESS_RADIUS = 0.008


@dataclass
class Args:
    # ---- run ----
    exp_name: str = "ppo_eyesight"
    """experiment name, part of the default run folder name"""
    run_name: str | None = None
    """output folder under runs/ (default: ppo_eyesight__<exp_name>__<seed>__<unix time>)"""
    seed: int = 1
    """random seed (python, numpy, torch, block sampling)"""
    torch_deterministic: bool = True
    """torch.backends.cudnn.deterministic (CleanRL habit; CPU runs are deterministic anyway)"""
    torch_threads: int = 1
    """torch intra-op threads (measured: 2 threads on 2 busy shared cores make the update ~30x slower than 1)"""

    # ---- environment (the keyword arguments of EyesightLift-v0) ----
    obs: str = "joint+control+box+force"
    """observation spec: tokens joint(12) force(3) torque(15) box(7) control(12) history<n>(12n), plus the flag
    randombox (randomise block position and size), joined by '+'"""
    controller: str = "delta"
    """position (action = absolute targets) | delta (thesis eq. 4.1-4.4) | velocity (velocity servos)"""
    preset: str = "fast"
    """physics: thesis (Tables 3.1/3.2: 1 ms, CG, 150 iterations, noslip 30) | fast (8 ms, Newton, see PHYSICS)"""
    delta_scale: float = 0.1
    """delta controller: largest change per step, as a fraction of each actuator's half control range"""
    w_target: float = 1.0
    """weight of the Gaussian target term exp(-(d/target_sigma)^2), d = block-to-target distance"""
    target_sigma: float = 0.05
    """length scale (m) of the Gaussian target term"""
    w_lifted: float = 0.5
    """weight of the lifted term: -1 while the block touches the floor"""
    w_contact: float = 0.25
    """weight of the contact term: 1 while at least one digit touches the block"""
    w_grasp: float = 0.5
    """weight of the grasp term (ours, beyond the thesis): 1 while the thumb and the index or middle finger both
    touch the block, i.e. an opposing grasp; the thesis's contact term alone rewards pushing the block around"""
    w_success: float = 2.0
    """success bonus when the block is within 8 mm of the target (0 disables it)"""
    dense_success: bool = True
    """pay the success bonus on every step within 8 mm (ours: it teaches holding at the target); with
    --no-dense-success only at the episode's last step (the thesis's terminal bonus). Episode success is always
    judged at the last step"""
    lift_height: float = 0.08
    """target point: this far (m) above the nominal block's starting centre (one fixed point for every episode)"""
    box_size: float = 0.04
    """side (m) of the fixed block"""
    box_size_range: tuple[float, float] = (0.032, 0.048)
    """randombox: smallest and largest block side (m)"""
    box_pos_range: float = 0.015
    """randombox: largest spawn offset (m) of the block from its nominal position, in x and y"""
    nthread: int = 2
    """physics threads of mujoco.rollout"""

    # ---- curriculum (needs randombox) ----
    curriculum: str = "none"
    """none | progressive (eq. 4.5: ranges grow as min(1, k/(alpha K))) | success (eq. 4.7)"""
    curriculum_alpha: float = 0.1
    """progressive: the ranges reach their maximum after this fraction of the PPO iterations"""
    success_threshold: float = 0.5
    """success: raise the difficulty when the success rate exceeds this"""
    # Measured at 0: the level rose on lucky iterations to 0.8 while the training success rate stayed at 0.25, and then
    # collapsed to 0.13.
    curriculum_window: int = 64
    """success: judge, after every iteration, the success rate of the last this many episodes spawned at the current
    level (the window empties at each raise); 0 = the episodes of that one iteration, the literal 'success rate at epoch
    k' (one iteration ends only 16-32 episodes: its rate is noise of +-0.1)"""
    curriculum_steps: int = 10
    """success: number of increments from the fixed block to the full range (sets delta_s and delta_d)"""

    # ---- PPO (CleanRL ppo_continuous_action.py, thesis §3.2 settings) ----
    total_timesteps: int = 3_000_000
    """total environment steps"""
    learning_rate: float = 1e-4
    """Adam learning rate"""
    anneal_lr: bool = True
    """anneal the learning rate linearly to 0"""
    num_envs: int = 16
    """parallel environments"""
    num_steps: int = 64
    """steps per environment per rollout (16 x 64 = 1,024 transitions per update)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 1
    """minibatches per epoch"""
    update_epochs: int = 10
    """epochs per update"""
    norm_adv: bool = True
    """normalise advantages"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clip the value loss"""
    ent_coef: float = 0.0
    """entropy coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    target_kl: float | None = None
    """stop an update's epochs early above this approximate KL"""
    hidden: int = 512
    """units of each of the two hidden ReLU layers of actor and critic"""
    learn_logstd: bool = False
    """learn the policy's log-std (thesis: fixed at init_logstd)"""
    init_logstd: float = 0.0
    """initial (or fixed) policy log-std"""
    norm_reward: bool = True
    """scale rewards by a running std of the discounted return (CleanRL NormalizeReward)"""

    # ---- outputs, evaluation ----
    save_every: int = 50
    """write agent.pt every this many updates (and at the end)"""
    resume: str | None = None
    """continue training from this agent.pt (same run folder)"""
    eval_episodes: int = 100
    """episodes of the deterministic evaluation at the end of training (or of --eval-checkpoint)"""
    eval_checkpoint: str | None = None
    """evaluate this agent.pt instead of training; prints JSON with success_rate"""
    capture_video: bool = False
    """write MP4s of the first evaluation episodes to runs/<run>/videos/"""
    video_episodes: int = 2
    """how many evaluation episodes to film"""


class InputError(Exception):
    """Bad user input: main prints it and exits with code 2."""


# ==== PHYSICS AND SCENE ====

PHYSICS = {
    # Thesis Tables 3.1/3.2. The tables name no integrator, so MuJoCo's default (Euler) is kept.
    "thesis": dict(timestep=0.001, solver="CG", iterations=150, ls_iterations=50, noslip_iterations=30,
                   tolerance=1e-12, impratio=10, cone="pyramidal", integrator="Euler"),
    # 8 ms steps (5 per control step instead of 40), Newton (converges in a few iterations on this small
    # system, so 20 are plenty), no noslip; impratio 10 and pyramidal cones are kept because they are what keeps
    # the block from creeping out of the grasp at this step size (measured: elliptic or impratio 1 drop it);
    # implicitfast integrates the actuators' damping implicitly, which keeps the stiff root servos stable.
    # MuJoCo clamps solref's time constant to 2 steps, so contacts are a little softer than at 1 ms.
    "fast": dict(timestep=0.008, solver="Newton", iterations=20, ls_iterations=10, noslip_iterations=0,
                 tolerance=1e-8, impratio=10, cone="pyramidal", integrator="implicitfast"),
}

CONTACT = 'condim="3" friction="3 1 0.0001" solimp="0.99 0.99 0.001" solref="0.0002 1" margin="1e-5"'
PALM_START = (0.0, 0.0, 0.09)  # wrist position at reset: palm down, block under the palm between thumb and fingers
BLOCK_XY = (0.07, 0.035)  # nominal block centre in x, y: under the thumb-fingers pinch (measured, scripted closures)
ROOT_RANGE = ((-0.05, 0.05), (-0.05, 0.05), (-0.06, 0.15))  # palm x, y, z targets relative to PALM_START
CONTROLLED = np.array([0, 1, 2, 6, 7, 8, 9, 10, 11, 12, 13, 14])  # 12 of the 15 actuators; palm rotation held at 0
# Reset pose of the 15 joints: thumb partly swung under the palm, fingers half curled, none touching the block, so
# that the random walk of early delta-control exploration reaches contact (from the open hand it almost never does).
PREGRASP = np.array([0, 0, 0, 0, 0, 0, 1.0, 0.3, 0.4, 0, 0.6, 0.6, 0, 0.6, 0.6])
VELOCITY_LIMIT = np.array([0.25, 0.25, 0.25] + [4.0] * 9)  # velocity controller: m/s for the palm, rad/s fingers
VELOCITY_GAIN = np.array([60.0, 60.0, 60.0] + [0.2] * 9)  # velocity servo gains (N s/m, N m s/rad)


def scene_xml(box_size: float, preset: str, lift_height: float = 0.08) -> str:
    """The lift scene: floor, a free block, the EyeSight hand attached palm-down above it, the target point."""
    p = PHYSICS[preset]
    bx, by = BLOCK_XY
    h = box_size / 2
    return f"""<mujoco model="eyesight_lift">
  <option timestep="{p['timestep']}" solver="{p['solver']}" iterations="{p['iterations']}"
          ls_iterations="{p['ls_iterations']}" noslip_iterations="{p['noslip_iterations']}"
          tolerance="{p['tolerance']}" impratio="{p['impratio']}" cone="{p['cone']}" integrator="{p['integrator']}"/>
  <asset><model name="eyesight" file="{HAND_XML}"/></asset>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0.1 -0.3 0.6" dir="0 0.4 -1"/>
    <camera name="side" pos="0.07 -0.45 0.12" xyaxes="1 0 0 0 0.2 1"/>
    <frame pos="{PALM_START[0]} {PALM_START[1]} {PALM_START[2]}">
      <attach model="eyesight" body="palm" prefix="hand/"/>
    </frame>
    <geom name="floor" type="plane" size="0.5 0.5 0.05" rgba="0.3 0.3 0.32 1" {CONTACT}/>
    <body name="block" pos="{bx} {by} {h}">
      <freejoint name="block"/>
      <geom name="block" type="box" size="{h} {h} {h}" density="500" rgba="0.8 0.3 0.2 1" {CONTACT}/>
    </body>
    <site name="target" pos="{bx} {by} {h + lift_height}" size="0.008" rgba="1 0 0 0.6" group="2"/>
  </worldbody>
  <sensor>
    <contact name="block_floor" geom1="block" geom2="floor" data="found"/>
    <contact name="block_thumb" geom1="block" subtree2="hand/thumb_metacarpal" data="found"/>
    <contact name="block_index" geom1="block" subtree2="hand/index_proximal" data="found"/>
    <contact name="block_middle" geom1="block" subtree2="hand/middle_proximal" data="found"/>
    {''.join(f'<actuatorfrc actuator="hand/act_{j}"/>' for j in HAND_JOINTS)}
  </sensor>
</mujoco>"""


HAND_JOINTS = ("root_x", "root_y", "root_z", "root_rx", "root_ry", "root_rz", "thumb_rot", "thumb_mcp", "thumb_ip",
               "index_sway", "index_mcp", "index_pip", "middle_sway", "middle_mcp", "middle_pip")


def build_model(box_size: float, preset: str, controller: str, lift_height: float = 0.08) -> mujoco.MjModel:
    """Compile the scene; the palm's targets are limited to ROOT_RANGE; velocity control swaps in velocity servos."""
    m = mujoco.MjModel.from_xml_string(scene_xml(box_size, preset, lift_height))
    m.actuator_ctrlrange[:3] = ROOT_RANGE
    if controller == "velocity":
        for k, i in enumerate(CONTROLLED):
            m.actuator_gainprm[i, 0] = VELOCITY_GAIN[k]
            m.actuator_biasprm[i, :3] = (0.0, 0.0, -VELOCITY_GAIN[k])
            m.actuator_ctrlrange[i] = (-VELOCITY_LIMIT[k], VELOCITY_LIMIT[k])
    return m


def parse_obs(spec: str) -> tuple[list[tuple[str, int]], bool]:
    """'joint+box+randombox' -> ([('joint', 12), ('box', 7)], randombox=True); history<n> -> ('history', n)."""
    tokens, randombox = [], False
    for tok in spec.split("+"):
        m = re.fullmatch(r"history(\d+)", tok)
        if tok in OBS_TOKENS:
            tokens.append((tok, OBS_TOKENS[tok]))
        elif m and int(m.group(1)) > 0:
            tokens.append(("history", int(m.group(1))))
        elif tok == "randombox":
            randombox = True
        else:
            valid = ", ".join([*OBS_TOKENS, "history<n> (n >= 1)", "randombox"])
            raise InputError(f"--obs: unknown token {tok!r} in {spec!r}; valid tokens: {valid}")
    if not tokens:
        raise InputError(f"--obs {spec!r} has no observation component (randombox alone is only a flag)")
    return tokens, randombox


def obs_size(tokens: list[tuple[str, int]]) -> int:
    return sum(12 * n if name == "history" else n for name, n in tokens)


def check_choice(value: str, valid: tuple[str, ...], flag: str) -> None:
    if value not in valid:
        raise InputError(f"{flag}: unknown value {value!r}; valid: {', '.join(valid)}")


# ==== BATCHED ENVIRONMENT ====


class LiftVec:
    """N lift environments on one model (one per block size), stepped together by mujoco.rollout's thread pool.

    Each control step (1/25 s) holds the command for `substeps` physics steps inside one rollout call; Python only
    maps actions to commands and reads observations and rewards from the returned state and sensors, in numpy
    over the batch. Episodes are 50 steps; an environment that ends is reset at once (its next observation is the
    new episode's first). The block moves only by contact and gravity.
    """

    def __init__(self, num_envs: int = 16, obs: str = "joint+control+box+force", controller: str = "delta",
                 preset: str = "fast", delta_scale: float = 0.1, w_target: float = 1.0, target_sigma: float = 0.05,
                 w_lifted: float = 0.5, w_contact: float = 0.25, w_grasp: float = 0.5, w_success: float = 2.0,
                 dense_success: bool = True, lift_height: float = 0.08,
                 box_size: float = 0.04, box_size_range: tuple[float, float] = (0.032, 0.048),
                 box_pos_range: float = 0.015, nthread: int = 2, seed: int = 0):
        check_choice(controller, CONTROLLERS, "--controller")
        check_choice(preset, PRESETS, "--preset")
        self.tokens, self.randombox = parse_obs(obs)
        self.n, self.controller, self.preset = num_envs, controller, preset
        self.delta_scale, self.lift_height = delta_scale, lift_height
        self.w = dict(target=w_target, lifted=w_lifted, contact=w_contact, grasp=w_grasp, success=w_success)
        self.sigma, self.dense_success = target_sigma, dense_success
        self.box_size, self.size_range, self.pos_range_max = box_size, tuple(box_size_range), box_pos_range
        # curriculum-controlled sampling: offsets up to pos_range, sides in [size_min, size_range[1]]
        self.pos_range = box_pos_range if self.randombox else 0.0
        self.size_min = self.size_range[0] if self.randombox else box_size
        self.size_max = self.size_range[1] if self.randombox else box_size
        self.rng = np.random.default_rng(seed)
        self.models: dict[int, mujoco.MjModel] = {}
        m = self.model_for(box_size)
        self.nq, self.nu, self.dt = m.nq, m.nu, m.opt.timestep
        self.substeps = int(round(1.0 / CONTROL_HZ / m.opt.timestep))
        self.nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.nsensor = m.nsensordata
        self.half = (m.actuator_ctrlrange[CONTROLLED, 1] - m.actuator_ctrlrange[CONTROLLED, 0]) / 2
        self.mid = m.actuator_ctrlrange[CONTROLLED].mean(1)
        self.lo, self.hi = m.actuator_ctrlrange[CONTROLLED, 0], m.actuator_ctrlrange[CONTROLLED, 1]
        self.nthread = max(1, nthread)
        self.pool = rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        # one chunk of environments per thread: a control step is only a few physics steps per environment, too
        # little work to hand out env by env (rollout's default chunking) without the pool's overhead showing
        self.chunk = max(1, -(-self.n // self.nthread))
        self.datas = [mujoco.MjData(m) for _ in range(self.nthread)]
        self.hist_n = max([n for name, n in self.tokens if name == "history"], default=0)
        self.obs_dim = obs_size(self.tokens)
        self.state = np.zeros((self.n, self.nstate))
        self.sens = np.zeros((self.n, self.nsensor))
        self.cmd = np.zeros((self.n, 12))
        self.hist = np.zeros((self.n, self.hist_n, 12))
        self.t = np.zeros(self.n, dtype=np.int64)
        self.ep_return = np.zeros(self.n)
        self.env_model: list[mujoco.MjModel] = [m] * self.n
        self.target = np.zeros((self.n, 3))
        self.ctrl = np.zeros((self.n, self.substeps, self.nu))  # palm rotation entries stay 0
        self.out_state = np.zeros((self.n, self.substeps, self.nstate))
        self.out_sens = np.zeros((self.n, self.substeps, self.nsensor))

    def model_for(self, size: float) -> mujoco.MjModel:
        """Models are cached per block side in whole millimetres (all have the same size signature)."""
        key = int(round(size * 1000))
        if key not in self.models:
            self.models[key] = build_model(key / 1000, self.preset, self.controller, self.lift_height)
        return self.models[key]

    def close(self) -> None:
        self.pool.close()

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.reset_envs(np.arange(self.n))
        return self.observe()

    def reset_envs(self, idx: np.ndarray) -> None:
        for i in idx:
            size = self.rng.uniform(self.size_min, self.size_max) if self.randombox else self.box_size
            m = self.model_for(size)
            size = m.geom_size[m.geom("block").id, 0] * 2
            off = self.rng.uniform(-self.pos_range, self.pos_range, 2) if self.randombox else np.zeros(2)
            d = self.datas[0]
            mujoco.mj_resetData(m, d)
            qa = m.jnt_qposadr[m.joint("block").id]
            d.qpos[qa:qa + 3] = (BLOCK_XY[0] + off[0], BLOCK_XY[1] + off[1], size / 2)
            d.qpos[qa + 3:qa + 7] = (1, 0, 0, 0)
            d.qpos[:15] = PREGRASP
            mujoco.mj_forward(m, d)
            mujoco.mj_getState(m, d, self.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            self.sens[i] = d.sensordata
            self.env_model[i] = m
            # one designated target point in the world (thesis §3.3), whatever block was spawned: with the palm's
            # lateral motion disabled, a target above each spawn point is out of reach when the grasp pulls an
            # off-centre block into the hand (with such targets the success curriculum stalled at offsets of 7.5 mm)
            self.target[i] = (BLOCK_XY[0], BLOCK_XY[1], self.box_size / 2 + self.lift_height)
            self.cmd[i] = 0.0 if self.controller == "velocity" else PREGRASP[CONTROLLED]
            q = self.state[i, 1:1 + self.nq]
            self.hist[i] = q[CONTROLLED]
            self.t[i] = 0
            self.ep_return[i] = 0.0

    def command(self, action: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1]^12 -> the 12 actuator commands (thesis eq. 4.1-4.4 for delta)."""
        a = np.clip(action, -1.0, 1.0)
        if self.controller == "delta":
            a = a.copy()
            a[:, :2] = 0.0  # eq. 4.2-4.3: no lateral or forward/backward palm motion
            return np.clip(self.cmd + self.delta_scale * self.half * a, self.lo, self.hi)
        if self.controller == "position":
            return self.mid + self.half * a
        return self.lo + (a + 1.0) * self.half  # velocity: the ctrl range is the velocity range

    def step(self, action: np.ndarray):
        self.cmd = self.command(np.asarray(action, dtype=np.float64).reshape(self.n, 12))
        self.ctrl[:, :, CONTROLLED] = self.cmd[:, None]
        self.pool.rollout(self.env_model, self.datas, self.state, self.ctrl,
                          control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True, nstep=self.substeps,
                          state=self.out_state, sensordata=self.out_sens, chunk_size=self.chunk)
        self.state[:] = self.out_state[:, -1]
        self.sens[:] = self.out_sens[:, -1]
        # MuJoCo resets a simulation whose state or accelerations go bad (with a warning), which shows up as a
        # clock that restarted; either that or a non-finite state means the physics diverged
        clock = (self.t + 1) * self.substeps * self.dt
        bad = np.flatnonzero(~np.isfinite(self.state).all(1) | (np.abs(self.state[:, 0] - clock) > self.dt / 2))
        if len(bad):
            raise FloatingPointError(f"physics diverged (MuJoCo reset or non-finite state) in environments "
                                     f"{bad.tolist()}")
        q = self.state[:, 1:1 + self.nq]
        if self.hist_n:  # kept only when observed: bookkeeping here is a measurable part of a 5-physics-step call
            self.hist[:, 1:] = self.hist[:, :-1]
            self.hist[:, 0] = q[:, CONTROLLED]
        self.t += 1
        block = q[:, 15:18]
        dist = np.linalg.norm(block - self.target, axis=1)
        on_floor = self.sens[:, 0] > 0
        digit = self.sens[:, 1:4] > 0  # thumb, index, middle touch the block
        touching = digit.any(1)
        grasp = digit[:, 0] & digit[:, 1:].any(1)
        truncated = self.t >= EPISODE_STEPS
        success = truncated & (dist < SUCCESS_RADIUS)
        terms = dict(target=np.exp(-((dist / self.sigma) ** 2)), lifted=-on_floor.astype(float),
                     contact=touching.astype(float), grasp=grasp.astype(float),
                     success=(dist < SUCCESS_RADIUS if self.dense_success else success).astype(float))
        reward = sum(self.w[k] * v for k, v in terms.items())
        self.ep_return += reward
        info = {f"r_{k}": v for k, v in terms.items()}
        info.update(success=success, distance=dist, episode_return=self.ep_return.copy(), done=truncated.copy(),
                    within=dist < SUCCESS_RADIUS)
        obs_final = self.observe()
        done = np.flatnonzero(truncated)
        if len(done):
            self.reset_envs(done)
        obs = self.observe() if len(done) else obs_final
        return obs, reward, np.zeros(self.n, dtype=bool), truncated, info, obs_final

    def observe(self) -> np.ndarray:
        q = self.state[:, 1:1 + self.nq]
        parts = []
        for name, n in self.tokens:
            if name == "joint":
                parts.append(q[:, CONTROLLED])
            elif name == "force":
                parts.append(self.sens[:, 4 + 15:4 + 18] / 10.0)  # touch sensors (N), scaled as the thesis does
            elif name == "torque":
                parts.append(self.sens[:, 4:4 + 15])
            elif name == "box":
                parts.append(q[:, 15:22])
            elif name == "control":
                parts.append(self.cmd)
            else:
                parts.append(self.hist[:, :n].reshape(self.n, 12 * n))
        return np.concatenate(parts, 1).astype(np.float32)

    def render_frames(self, renderer: mujoco.Renderer, i: int = 0) -> np.ndarray:
        m = self.env_model[i]
        d = mujoco.MjData(m)
        mujoco.mj_setState(m, d, self.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(m, d)
        renderer.update_scene(d, camera="side")
        return renderer.render()


class EyesightLiftEnv(gym.Env):
    """One lift environment (gymnasium API) on top of LiftVec; keyword arguments mirror Args' environment fields."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, render_mode: str | None = None, **kwargs):
        kwargs.setdefault("nthread", 1)
        self.vec = LiftVec(num_envs=1, **kwargs)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.vec.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (12,), np.float32)
        self.renderer = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None and not hasattr(self, "_seeded"):
            seed = int(self.np_random.integers(2**31))
        self._seeded = True
        return self.vec.reset(seed=seed)[0], {}

    def step(self, action):
        _, reward, terminated, truncated, info, obs_final = self.vec.step(np.asarray(action)[None])
        info = {k: (v[0].item() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        return obs_final[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self):
        if self.renderer is None:
            self.renderer = mujoco.Renderer(self.vec.env_model[0], 480, 640)
        return self.vec.render_frames(self.renderer)

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
        self.vec.close()


gym.register(id="EyesightLift-v0", entry_point=EyesightLiftEnv, max_episode_steps=EPISODE_STEPS)


# ==== CURRICULA ====


class Curriculum:
    """Block sampling ranges over training (needs randombox). Level 0 is the fixed nominal block, level 1 the full
    randombox range: spawn offsets up to d, sides from s_min to s_max, where d grows from 0 to box_pos_range and
    [s_min, s_max] widens from the nominal side to box_size_range (the thesis shrinks the block from large; we widen
    around the nominal block, the task that is learnt first). progressive: eq. 4.5, the level is min(1, k/(alpha K));
    success: eq. 4.7, the level rises by 1/curriculum_steps (delta_s, delta_d) when the success rate of the episodes
    played at the current level (the last `window` of them, or one iteration's if window is 0) exceeds the
    threshold."""

    def __init__(self, kind: str, env: LiftVec, num_iterations: int, alpha: float, threshold: float, steps: int,
                 window: int = 0):
        self.kind, self.env, self.K, self.alpha, self.threshold, self.steps = kind, env, num_iterations, alpha, \
            threshold, steps
        self.nominal, self.size_range, self.d_max = env.box_size, env.size_range, env.pos_range_max
        self.window, self.results = window, []
        self.f = 0.0
        if kind != "none":
            self.set_level(0.0)

    def set_level(self, f: float) -> None:
        self.f = min(1.0, max(0.0, f))
        lo, hi = self.size_range
        self.env.pos_range = self.d_max * self.f
        self.env.size_min = self.nominal - (self.nominal - lo) * self.f
        self.env.size_max = self.nominal + (hi - self.nominal) * self.f

    def update(self, k: int, successes: list[float]) -> bool:
        """Called after PPO iteration k (1-based) with the successes (0/1) of the episodes that ended in it and were
        spawned at the current level; True if the level changed (the caller then stops crediting episodes in
        flight, which were spawned at the old level)."""
        before = self.f
        if self.kind == "progressive":
            self.set_level(k / (self.alpha * self.K))
        elif self.kind == "success":
            self.results = (self.results + successes)[-self.window:] if self.window else successes
            if len(self.results) >= max(1, self.window) and self.rate() > self.threshold:
                self.set_level(self.f + 1.0 / self.steps)
                self.results = []
        return self.f != before

    def rate(self) -> float | None:
        """The success rate the success curriculum is judging (None before any episode at this level)."""
        return float(np.mean(self.results)) if self.results else None

    def level(self) -> float:
        """0 = fixed block, 1 = the full randombox range."""
        return self.f if self.kind != "none" else 1.0

    def state(self) -> dict:
        return dict(level=self.f, pos_range=float(self.env.pos_range), size_min=float(self.env.size_min),
                    size_max=float(self.env.size_max))


# ==== AGENT ====


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 512, init_logstd: float = 0.0,
                 learn_logstd: bool = False):
        super().__init__()
        self.critic = nn.Sequential(layer_init(nn.Linear(obs_dim, hidden)), nn.ReLU(),
                                    layer_init(nn.Linear(hidden, hidden)), nn.ReLU(),
                                    layer_init(nn.Linear(hidden, 1), std=1.0))
        self.actor_mean = nn.Sequential(layer_init(nn.Linear(obs_dim, hidden)), nn.ReLU(),
                                        layer_init(nn.Linear(hidden, hidden)), nn.ReLU(),
                                        layer_init(nn.Linear(hidden, act_dim), std=0.01))
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_logstd)), requires_grad=learn_logstd)

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None):
        mean = self.actor_mean(x)
        probs = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


class RunningMeanStd:
    """Running mean and variance (parallel algorithm), as in gymnasium's NormalizeObservation."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x: np.ndarray) -> None:
        bm, bv, bc = x.mean(0), x.var(0), x.shape[0]
        delta, tot = bm - self.mean, self.count + bc
        self.mean = self.mean + delta * bc / tot
        self.var = (self.var * self.count + bv * bc + delta**2 * self.count * bc / tot) / tot
        self.count = tot

    def state_dict(self) -> dict:
        return dict(mean=torch.as_tensor(self.mean), var=torch.as_tensor(self.var), count=float(self.count))

    def load_state_dict(self, s: dict) -> None:
        self.mean, self.var, self.count = s["mean"].numpy().copy(), s["var"].numpy().copy(), float(s["count"])


OBS_STD_FLOOR = 0.05
"""normalisation std floor: the fixed block's pose and the untouched sensors are constant until the first contact,
so a plain running std (~0) turns that contact into +-10 inputs and the policy learns to flinch from the block"""


def normalize_obs(obs: np.ndarray, rms: RunningMeanStd) -> np.ndarray:
    return np.clip((obs - rms.mean) / np.sqrt(rms.var + OBS_STD_FLOOR**2), -10.0, 10.0).astype(np.float32)


# ==== CHECKPOINTS, EVALUATION ====


def env_kwargs(args: Args) -> dict:
    """The Args fields that are EyesightLift-v0 / LiftVec keyword arguments."""
    names = ("obs", "controller", "preset", "delta_scale", "w_target", "target_sigma", "w_lifted", "w_contact",
             "w_grasp", "w_success", "dense_success", "lift_height", "box_size", "box_size_range", "box_pos_range",
             "nthread")
    return {k: getattr(args, k) for k in names}


def save_checkpoint(path: pathlib.Path, **payload) -> None:
    tmp = path.with_suffix(".pt.tmp")
    torch.save(dict(kind="ppo_eyesight", version=1, **payload), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    if not os.path.isfile(path):
        raise InputError(f"checkpoint {path!r} not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is bad input
        raise InputError(f"checkpoint {path!r} is not a readable torch file: {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "ppo_eyesight":
        raise InputError(f"checkpoint {path!r} is not a ppo_eyesight agent.pt (kind={ckpt.get('kind')!r})")
    return ckpt


def evaluate(agent: Agent, obs_rms: RunningMeanStd, args: Args, episodes: int, seed: int,
             video_dir: pathlib.Path | None = None) -> dict:
    """The policy as trained (actions sampled with its std, as CleanRL evaluates) and the deterministic policy (the
    mean action), with frozen normalisation, on the full randombox range if randombox is on. A fixed block makes
    every deterministic episode the same trajectory, so its rate is 0 or 1 there."""
    out = {}
    for mode in ("stochastic", "deterministic"):
        n = min(args.num_envs, episodes)
        env = LiftVec(num_envs=n, seed=seed, **env_kwargs(args))
        film = video_dir is not None and mode == "stochastic"
        renderer = mujoco.Renderer(env.env_model[0], 480, 640) if film else None
        frames: list[list[np.ndarray]] = [[] for _ in range(min(n, args.video_episodes))] if film else []
        gen = torch.Generator().manual_seed(seed)
        successes, returns, dists = [], [], []
        obs = env.reset(seed=seed)
        first_obs_norm = normalize_obs(obs, obs_rms)
        for _ in range(-(-episodes // n)):
            for _t in range(EPISODE_STEPS):
                for i, f in enumerate(frames):
                    f.append(env.render_frames(renderer, i))
                with torch.no_grad():
                    action = agent.actor_mean(torch.as_tensor(normalize_obs(obs, obs_rms)))
                    if mode == "stochastic":
                        action = action + agent.actor_logstd.exp() * torch.randn(action.shape, generator=gen)
                obs, _, _, _, info, _ = env.step(action.numpy())
            successes += info["success"].tolist()
            returns += info["episode_return"].tolist()
            dists += info["distance"].tolist()
            if frames:
                import imageio.v2 as imageio

                video_dir.mkdir(parents=True, exist_ok=True)
                for i, f in enumerate(frames):
                    imageio.mimsave(video_dir / f"eval_episode_{i}.mp4", f, fps=int(CONTROL_HZ))
                frames = []
        env.close()
        if renderer is not None:
            renderer.close()
        key = "" if mode == "stochastic" else "_deterministic"
        out.update({f"success_rate{key}": float(np.mean(successes[:episodes])),
                    f"mean_return{key}": float(np.mean(returns[:episodes])),
                    f"final_distance_mm{key}": float(1000 * np.mean(dists[:episodes]))})
    out.update(episodes=episodes, first_obs_norm_mean=float(first_obs_norm.mean()))
    return out


def run_eval(args: Args) -> dict:
    ckpt = load_checkpoint(args.eval_checkpoint)
    saved = Args(**{k: tuple(v) if k == "box_size_range" else v for k, v in ckpt["args"].items()})
    saved.num_envs, saved.video_episodes = args.num_envs, args.video_episodes
    agent = Agent(ckpt["obs_dim"], 12, saved.hidden, saved.init_logstd, saved.learn_logstd)
    agent.load_state_dict(ckpt["agent"])
    obs_rms = RunningMeanStd()
    obs_rms.load_state_dict(ckpt["obs_rms"])
    run_dir = pathlib.Path(args.eval_checkpoint).resolve().parent
    t0 = time.time()
    res = evaluate(agent, obs_rms, saved, args.eval_episodes, args.seed,
                   run_dir / "videos" if args.capture_video else None)
    res.update(sps=0.0, env_steps=int(ckpt["global_step"]), wall_s=time.time() - t0,
               checkpoint=str(args.eval_checkpoint), obs_rms_count=ckpt["obs_rms"]["count"])
    with open(run_dir / "eval.json", "w") as f:
        json.dump(res, f, indent=1, sort_keys=True)
    return res


# ==== TRAINING ====


def train(args: Args) -> dict:
    _, randombox = parse_obs(args.obs)
    check_choice(args.controller, CONTROLLERS, "--controller")
    check_choice(args.preset, PRESETS, "--preset")
    check_choice(args.curriculum, CURRICULA, "--curriculum")
    if args.curriculum != "none" and not randombox:
        raise InputError(f"--curriculum {args.curriculum} needs randombox in --obs (got {args.obs!r})")
    if args.curriculum_window < 0:
        raise InputError(f"--curriculum-window must be >= 0 (got {args.curriculum_window})")
    ckpt = load_checkpoint(args.resume) if args.resume else None
    run_name = args.run_name or f"ppo_eyesight__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = ROOT / "runs" / run_name
    if ckpt is not None:
        run_dir = pathlib.Path(args.resume).resolve().parent
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "args.json", "w") as f:
        json.dump(asdict(args), f, indent=1, sort_keys=True)

    random.seed(args.seed)
    shuffle_rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)

    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = max(1, args.total_timesteps // batch_size)
    env = LiftVec(num_envs=args.num_envs, seed=args.seed, **env_kwargs(args))
    curriculum = Curriculum(args.curriculum, env, num_iterations, args.curriculum_alpha, args.success_threshold,
                            args.curriculum_steps, args.curriculum_window)
    agent = Agent(env.obs_dim, 12, args.hidden, args.init_logstd, args.learn_logstd)
    optimizer = torch.optim.Adam([p for p in agent.parameters() if p.requires_grad], lr=args.learning_rate, eps=1e-5)
    obs_rms, ret_rms = RunningMeanStd((env.obs_dim,)), RunningMeanStd()
    start_iter, global_step = 1, 0
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])
        obs_rms.load_state_dict(ckpt["obs_rms"])
        ret_rms.load_state_dict(ckpt["ret_rms"])
        curriculum.set_level(ckpt["curriculum"]["level"])
        curriculum.results = list(ckpt["curriculum"].get("results", []))  # older agent.pt: empty window
        start_iter, global_step = ckpt["iteration"] + 1, ckpt["global_step"]
    writer = SummaryWriter(str(run_dir))
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in
                                                                         asdict(args).items()))

    obs_buf = torch.zeros((args.num_steps, args.num_envs, env.obs_dim))
    act_buf = torch.zeros((args.num_steps, args.num_envs, 12))
    logp_buf = torch.zeros((args.num_steps, args.num_envs))
    rew_buf = torch.zeros((args.num_steps, args.num_envs))
    done_buf = torch.zeros((args.num_steps, args.num_envs))
    val_buf = torch.zeros((args.num_steps, args.num_envs))
    ret_acc = np.zeros(args.num_envs)  # discounted return, for reward scaling

    def checkpoint(iteration: int) -> None:
        save_checkpoint(run_dir / "agent.pt", args=asdict(args), agent=agent.state_dict(),
                        optimizer=optimizer.state_dict(), obs_rms=obs_rms.state_dict(), ret_rms=ret_rms.state_dict(),
                        obs_dim=env.obs_dim, iteration=iteration, global_step=global_step,
                        curriculum=dict(curriculum.state(), results=curriculum.results))

    raw_obs = env.reset(seed=args.seed)
    obs_rms.update(raw_obs)
    next_obs = torch.as_tensor(normalize_obs(raw_obs, obs_rms))
    next_done = torch.zeros(args.num_envs)
    recent_success: list[float] = []
    at_level = np.ones(args.num_envs, dtype=bool)  # whose running episode was spawned at the curriculum's level
    recent_return: list[float] = []
    t_start, steps_at_start = time.time(), global_step
    iteration = start_iter - 1
    bar = tqdm(range(start_iter, num_iterations + 1), desc="ppo", unit="it", disable=None)
    for iteration in bar:
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
        it_success: list[float] = []
        level_success: list[float] = []
        terms_sum: dict[str, float] = {}
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logprob
            raw_obs, reward, terminated, truncated, info, _ = env.step(action.numpy())
            done = terminated | truncated
            for k in ("r_target", "r_lifted", "r_contact", "r_grasp", "r_success"):
                terms_sum[k] = terms_sum.get(k, 0.0) + float(info[k].mean()) / args.num_steps
            if args.norm_reward:
                ret_acc = ret_acc * args.gamma + reward
                ret_rms.update(ret_acc)
                ret_acc[done] = 0.0
                reward = np.clip(reward / np.sqrt(ret_rms.var + 1e-8), -10.0, 10.0)
            rew_buf[step] = torch.as_tensor(reward, dtype=torch.float32)
            obs_rms.update(raw_obs)
            next_obs = torch.as_tensor(normalize_obs(raw_obs, obs_rms))
            next_done = torch.as_tensor(done, dtype=torch.float32)
            for i in np.flatnonzero(done):
                it_success.append(float(info["success"][i]))
                recent_return.append(float(info["episode_return"][i]))
                if at_level[i]:
                    level_success.append(float(info["success"][i]))
            at_level |= done
        recent_success = (recent_success + it_success)[-100:]
        recent_return = recent_return[-100:]

        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(rew_buf)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                nextnonterminal = 1.0 - (next_done if t == args.num_steps - 1 else done_buf[t + 1])
                nextvalues = next_value if t == args.num_steps - 1 else val_buf[t + 1]
                delta = rew_buf[t] + args.gamma * nextvalues * nextnonterminal - val_buf[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + val_buf

        b_obs, b_act = obs_buf.reshape(-1, env.obs_dim), act_buf.reshape(-1, 12)
        b_logp, b_adv = logp_buf.reshape(-1), advantages.reshape(-1)
        b_ret, b_val = returns.reshape(-1), val_buf.reshape(-1)
        b_inds = np.arange(batch_size)
        clipfracs = []
        for _epoch in range(args.update_epochs):
            shuffle_rng.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb = b_inds[start:start + minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_act[mb])
                logratio = newlogprob - b_logp[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs.append(((ratio - 1.0).abs() > args.clip_coef).float().mean().item())
                mb_adv = b_adv[mb]
                if args.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    v_clipped = b_val[mb] + torch.clamp(newvalue - b_val[mb], -args.clip_coef, args.clip_coef)
                    v_loss = 0.5 * torch.max((newvalue - b_ret[mb]) ** 2, (v_clipped - b_ret[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_ret[mb]) ** 2).mean()
                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
            if args.target_kl is not None and approx_kl > args.target_kl:
                break
        if not all(torch.isfinite(p).all() for p in agent.parameters()):
            raise FloatingPointError(f"policy parameters became non-finite at iteration {iteration}")

        it_rate = float(np.mean(it_success)) if it_success else None
        if curriculum.update(iteration, level_success):
            at_level[:] = False
        sps = (global_step - steps_at_start) / (time.time() - t_start)
        y_pred, y_true = b_val.numpy(), b_ret.numpy()
        var_y = np.var(y_true)
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("charts/mean_reward", float(np.mean(recent_return)) / EPISODE_STEPS if recent_return
                          else 0.0, global_step)
        if recent_return:
            writer.add_scalar("charts/episodic_return", float(np.mean(recent_return)), global_step)
        if it_rate is not None:
            writer.add_scalar("charts/success_rate", it_rate, global_step)
        for k, v in terms_sum.items():
            writer.add_scalar(f"reward/{k}", v, global_step)
        writer.add_scalar("curriculum/level", curriculum.level(), global_step)
        if curriculum.rate() is not None:
            writer.add_scalar("curriculum/success_rate", curriculum.rate(), global_step)
        writer.add_scalar("curriculum/pos_range", env.pos_range, global_step)
        writer.add_scalar("curriculum/size_min", env.size_min, global_step)
        writer.add_scalar("curriculum/size_max", env.size_max, global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", float(np.mean(clipfracs)), global_step)
        writer.add_scalar("losses/explained_variance", float("nan") if var_y == 0 else
                          float(1 - np.var(y_true - y_pred) / var_y), global_step)
        bar.set_postfix(sps=int(sps), success=f"{np.mean(recent_success) if recent_success else 0:.2f}",
                        level=f"{curriculum.level():.2f}")
        if iteration % args.save_every == 0:
            checkpoint(iteration)
    wall = time.time() - t_start
    env.close()
    checkpoint(iteration)
    # the evaluation env is new, so it samples the full randombox range whatever level the curriculum reached
    reached = dict(kind=args.curriculum, **curriculum.state())
    res = evaluate(agent, obs_rms, args, args.eval_episodes, args.seed + 10_000,
                   run_dir / "videos" if args.capture_video else None)
    res.update(sps=(global_step - steps_at_start) / wall, env_steps=int(global_step), wall_s=wall,
               train_success_rate=float(np.mean(recent_success)) if recent_success else 0.0,
               curriculum=reached,
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, run_dir=str(run_dir))
    writer.add_scalar("eval/success_rate", res["success_rate"], global_step)
    writer.close()
    with open(run_dir / "result.json", "w") as f:
        json.dump(res, f, indent=1, sort_keys=True)
    return res


def main(args: Args) -> dict:
    try:
        res = run_eval(args) if args.eval_checkpoint else train(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:
        print(f"error: {e}; the last good checkpoint (if any) is kept", file=sys.stderr)
        sys.exit(1)
    print(json.dumps(res, sort_keys=True))
    return res


if __name__ == "__main__":
    main(cli(Args))
