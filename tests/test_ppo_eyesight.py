"""ppo_eyesight.py and assets/eyesight_hand.xml: the hand model, the lift environment, curricula, PPO outputs."""

import json
import pathlib
import shutil
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import ppo_eyesight as pe

ROOT = pathlib.Path(pe.__file__).resolve().parent
JOINTS = ["root_x", "root_y", "root_z", "root_rx", "root_ry", "root_rz", "thumb_rot", "thumb_mcp", "thumb_ip",
          "index_sway", "index_mcp", "index_pip", "middle_sway", "middle_mcp", "middle_pip"]


def run_script(*argv, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "ppo_eyesight.py"), *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


# ---- the hand ----


def test_hand_model_names_and_limits():
    m = mujoco.MjModel.from_xml_path(str(pe.HAND_XML))
    assert [m.joint(i).name for i in range(m.njnt)] == JOINTS
    assert [m.actuator(i).name for i in range(m.nu)] == [f"act_{j}" for j in JOINTS]
    assert [m.joint(m.actuator_trnid[i, 0]).name for i in range(m.nu)] == JOINTS
    assert list(m.jnt_type[:3]) == [mujoco.mjtJoint.mjJNT_SLIDE] * 3
    assert list(m.jnt_type[3:]) == [mujoco.mjtJoint.mjJNT_HINGE] * 12
    np.testing.assert_allclose(m.jnt_axis[:6], np.vstack([np.eye(3), np.eye(3)]))
    assert m.actuator_forcelimited.all() and np.isfinite(m.actuator_forcerange).all()
    assert (m.actuator_forcerange[:, 1] > 0).all()
    for s in ["kp_tip_thumb", "kp_tip_index", "kp_tip_middle", "kp_wrist_0", "kp_wrist_1", "kp_wrist_2"]:
        m.site(s)
    assert [m.sensor(i).name for i in range(m.nsensor)] == ["touch_thumb", "touch_index", "touch_middle"]
    assert all(m.sensor_type[i] == mujoco.mjtSensor.mjSENS_TOUCH for i in range(m.nsensor))
    assert set(m.geom_bodyid) == set(range(1, m.nbody)) and (m.geom_contype > 0).all()  # collision on every link
    assert 0.2 < m.body_subtreemass[1] < 0.6  # a human-sized hand, in kg


def test_hand_composes_with_mjspec_and_fingers_oppose():
    spec = mujoco.MjSpec()
    frame = spec.worldbody.add_frame(pos=[0, 0, 0.3])
    frame.attach_body(mujoco.MjSpec.from_file(str(pe.HAND_XML)).body("palm"), "h/", "")
    m = spec.compile()
    d = mujoco.MjData(m)
    d.qpos[6:] = [1.7, 0.6, 0.6, 0, 1.0, 1.0, 0, 1.0, 1.0]  # thumb under the palm, fingers curled
    mujoco.mj_forward(m, d)
    thumb, index = d.site("h/kp_tip_thumb").xpos, d.site("h/kp_tip_index").xpos
    assert np.linalg.norm(thumb - index) < 0.04  # the thumb can meet the index finger (a pinch)
    assert thumb[2] < 0.3 - 0.05  # both below the palm
    assert index[2] < 0.3 - 0.05


# ---- environment ----


@pytest.mark.parametrize("controller", pe.CONTROLLERS)
def test_check_env_each_controller(controller):
    env = gym.make("EyesightLift-v0", controller=controller)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12 + 12 + 7 + 3,)
    for _ in range(3):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert {"success", "r_target", "r_lifted", "r_contact", "r_success"} <= set(info)
    env.close()


def test_reward_is_the_weighted_sum_of_its_terms():
    w = dict(w_target=0.7, w_lifted=0.2, w_contact=0.3, w_grasp=0.4, w_success=2.5)
    env = pe.LiftVec(num_envs=2, nthread=1, target_sigma=0.05, **w)
    env.reset(seed=0)
    _, r, _, _, info, _ = env.step(np.zeros((2, 12)))
    d = info["distance"]
    np.testing.assert_allclose(info["r_target"], np.exp(-(d / 0.05) ** 2))
    np.testing.assert_allclose(r, sum(v * info["r" + k[1:]] for k, v in w.items()))
    env.close()


@pytest.mark.parametrize("spec,size", [("joint", 12), ("force", 3), ("torque", 15), ("box", 7), ("control", 12),
                                       ("history1", 12), ("history4", 48), ("joint+box+randombox", 19),
                                       ("joint+control+box+force", 34), ("history3+box", 43)])
def test_obs_token_sizes(spec, size):
    env = pe.LiftVec(num_envs=2, obs=spec, nthread=1)
    assert env.obs_dim == size
    assert env.reset(seed=0).shape == (2, size)
    assert env.step(np.zeros((2, 12)))[0].shape == (2, size)
    env.close()


def test_obs_contents_match_the_state():
    env = pe.LiftVec(num_envs=1, obs="joint+box+control+history2", nthread=1)
    env.reset(seed=0)
    q_before = env.state[0, 1:1 + env.nq][pe.CONTROLLED].copy()
    obs = env.step(np.full((1, 12), 0.5))[5][0]
    q = env.state[0, 1:1 + env.nq]
    np.testing.assert_allclose(obs[:12], q[pe.CONTROLLED], atol=1e-6)
    np.testing.assert_allclose(obs[12:19], q[15:22], atol=1e-6)
    np.testing.assert_allclose(obs[19:31], env.cmd[0], atol=1e-6)
    np.testing.assert_allclose(obs[31:43], q[pe.CONTROLLED], atol=1e-6)  # history, newest first
    np.testing.assert_allclose(obs[43:55], q_before, atol=1e-6)
    env.close()


def test_thesis_preset_is_tables_3_1_and_3_2():
    env = pe.LiftVec(num_envs=2, preset="thesis", nthread=1)
    m = env.env_model[0]
    o = m.opt
    assert (o.timestep, o.iterations, o.noslip_iterations, o.impratio, o.tolerance) == (0.001, 150, 30, 10, 1e-12)
    assert o.solver == mujoco.mjtSolver.mjSOL_CG and o.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert env.substeps == 40  # 25 Hz control
    for g in range(m.ngeom):
        assert m.geom_condim[g] == 3 and m.geom_friction[g, 0] == 3.0 and m.geom_margin[g] == pytest.approx(1e-5)
        np.testing.assert_allclose(m.geom_solimp[g, :3], [0.99, 0.99, 0.001])
        np.testing.assert_allclose(m.geom_solref[g], [0.0002, 1])
    fingers = [m.joint(f"hand/{j}").dofadr[0] for j in JOINTS[6:]]
    np.testing.assert_allclose(m.dof_damping[fingers], 0.05)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.random.default_rng(0).uniform(-1, 1, (2, 12)))
    assert np.isfinite(env.state).all()
    env.close()


def test_delta_controller_follows_eq_4_1_to_4_4():
    env = pe.LiftVec(num_envs=1, controller="delta", nthread=1)
    env.reset(seed=0)
    a = np.full((1, 12), 2.0)  # clipped to 1
    env.step(a)
    u0 = pe.PREGRASP[pe.CONTROLLED]
    expected = np.clip(u0 + 0.1 * env.half, env.lo, env.hi)
    expected[:2] = 0.0  # no lateral / forward-backward palm motion
    np.testing.assert_allclose(env.cmd[0], expected)
    assert (expected[2:] > u0[2:]).all()
    env.step(-a)
    np.testing.assert_allclose(env.cmd[0], u0, atol=1e-12)
    q = env.state[0, 1:1 + env.nq]
    assert abs(q[0]) < 2e-3 and abs(q[1]) < 2e-3  # the palm did not move sideways
    env.close()


def test_scripted_grasp_lifts_block_and_rewards_follow():
    """The task is solvable by contact alone: from the pre-grasp pose close thumb and fingers, raise the palm."""
    env = pe.LiftVec(num_envs=1, nthread=1)
    env.reset(seed=0)
    z0 = env.state[0, 1 + 17]
    rewards, heights = [], []
    for k in range(50):
        a = np.zeros((1, 12))
        if k < 10:
            a[0, 3:6] = [0.55, 0.36, 0.44]
            a[0, [7, 8, 10, 11]] = [0.33, 0.33, 0.56, 0.56]
        elif k > 15:
            a[0, 2] = 0.4
        _, r, _, trunc, info, _ = env.step(a)
        rewards.append(r[0])
        heights.append(env.state[0, 1 + 17] if k < 49 else np.nan)
    assert trunc[0] and not trunc[:0].any()
    assert env.state[0, 1 + 17] == pytest.approx(z0)  # auto-reset put the block back on the floor
    assert np.nanmax(heights) > z0 + 0.06  # lifted by contact and friction only
    assert info["r_lifted"][0] == 0.0 and info["r_contact"][0] == 1.0
    assert max(rewards[20:]) > rewards[0] + 0.5
    env.close()


def test_randombox_samples_sizes_and_positions_in_range():
    env = pe.LiftVec(num_envs=16, obs="joint+box+randombox", nthread=1, seed=3)
    env.reset(seed=3)
    sizes = np.array([2 * m.geom_size[m.geom("block").id, 0] for m in env.env_model])
    assert sizes.min() >= 0.032 - 1e-9 and sizes.max() <= 0.048 + 1e-9 and sizes.std() > 0.002
    xy = env.state[:, 1 + 15:1 + 17] - np.array(pe.BLOCK_XY)
    assert np.abs(xy).max() <= 0.015 + 1e-9 and xy.std() > 0.002
    np.testing.assert_allclose(env.state[:, 1 + 17], sizes / 2)  # resting on the floor
    env.close()


def test_curricula():
    env = pe.LiftVec(num_envs=2, obs="joint+randombox", nthread=1)
    prog = pe.Curriculum("progressive", env, num_iterations=100, alpha=0.1, threshold=0.5, steps=10)
    assert (env.pos_range, env.size_min, env.size_max) == (0.0, 0.04, 0.04)  # level 0: the fixed block
    prog.update(5, [])  # eq. 4.5: min(1, 5 / (0.1 * 100)) = 0.5
    assert env.pos_range == pytest.approx(0.0075)
    assert (env.size_min, env.size_max) == (pytest.approx(0.036), pytest.approx(0.044))
    prog.update(50, [])
    assert env.pos_range == pytest.approx(0.015) and (env.size_min, env.size_max) == (0.032, 0.048)
    succ = pe.Curriculum("success", env, num_iterations=100, alpha=0.1, threshold=0.5, steps=10)  # window 0
    assert not succ.update(1, [1.0, 0.0])  # this iteration's rate 0.5: not above the threshold
    assert succ.level() == 0.0 and env.pos_range == 0.0
    assert succ.update(2, [1.0] * 51 + [0.0] * 49)
    assert succ.level() == pytest.approx(0.1) and env.pos_range == pytest.approx(0.0015)
    for k in range(12):
        succ.update(k + 3, [1.0])
    assert succ.level() == 1.0 and (env.size_min, env.size_max) == (0.032, 0.048)
    win = pe.Curriculum("success", env, num_iterations=100, alpha=0.1, threshold=0.5, steps=10, window=4)
    assert not win.update(1, [1.0, 1.0, 1.0]) and win.level() == 0.0  # 3 episodes: the window is not full yet
    assert not win.update(2, []) and win.rate() == 1.0
    assert win.update(3, [0.0]) and win.level() == pytest.approx(0.1)  # 3 of the last 4
    assert win.rate() is None  # the window restarts at the new level
    assert not win.update(4, [1.0, 0.0, 0.0, 1.0, 1.0, 0.0])  # the last 4: 0.5, not above
    assert win.rate() == 0.5 and len(win.results) == 4
    env.reset(seed=0)
    env.close()


# ---- command line ----


@pytest.mark.parametrize("argv,needle,valid", [(["--obs", "joint+bogus"], "bogus", "joint, force, torque, box"),
                                               (["--controller", "torque"], "torque", "position, delta, velocity")])
def test_bad_input_exits_2_naming_valid_choices(argv, needle, valid):
    p = run_script(*argv, "--run-name", "pytest_never_written")
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and valid in p.stderr
    if argv[0] == "--obs":
        assert "history<n>" in p.stderr and "randombox" in p.stderr
    assert not (ROOT / "runs" / "pytest_never_written").exists()


@pytest.mark.parametrize("kwargs,needle", [(dict(curriculum="success"), "randombox"),
                                           (dict(curriculum="steep", obs="joint+randombox"), "none, progressive"),
                                           (dict(preset="slow"), "thesis, fast"),
                                           (dict(curriculum="success", obs="joint+randombox", curriculum_window=-1),
                                            "--curriculum-window"),
                                           (dict(eval_checkpoint="no/such/agent.pt"), "no/such/agent.pt")])
def test_bad_input_in_process_exits_2(kwargs, needle, capsys):
    with pytest.raises(SystemExit) as e:
        pe.main(pe.Args(run_name="pytest_never_written", **kwargs))
    assert e.value.code == 2
    assert needle in capsys.readouterr().err
    assert not (ROOT / "runs" / "pytest_never_written").exists()


@pytest.fixture(scope="module")
def short_run():
    name = "pytest_ppo_short"
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)
    p = run_script("--total-timesteps", "4096", "--num-envs", "4", "--run-name", name, "--eval-episodes", "4",
                   "--nthread", "1")
    assert p.returncode == 0, p.stderr[-2000:]
    yield ROOT / "runs" / name, json.loads(p.stdout.strip().splitlines()[-1])
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)


def test_short_run_writes_events_checkpoint_json(short_run):
    run_dir, res = short_run
    assert list(run_dir.glob("events.out.tfevents.*"))
    assert (run_dir / "agent.pt").is_file() and not list(run_dir.glob("*.tmp"))
    assert json.loads((run_dir / "result.json").read_text()) == res
    args = json.loads((run_dir / "args.json").read_text())
    assert list(args) == sorted(args) and args["num_envs"] == 4
    for k in ("success_rate", "mean_return", "sps", "env_steps", "wall_s"):
        assert k in res
    assert res["env_steps"] == 4096


def test_checkpoint_loads_weights_only(short_run):
    ckpt = torch.load(short_run[0] / "agent.pt", weights_only=True)
    assert ckpt["kind"] == "ppo_eyesight" and ckpt["version"] == 1 and ckpt["args"]["num_envs"] == 4
    assert ckpt["obs_rms"]["count"] > 4096  # statistics were accumulated over training
    assert ckpt["obs_rms"]["mean"].shape == (34,) and ckpt["obs_rms"]["mean"].abs().sum() > 0
    assert ckpt["global_step"] == 4096


def test_eval_checkpoint_reproduces_training_normalisation(short_run):
    run_dir, res = short_run
    # training's final evaluation used seed + 10000 = 10001; the same seed must give the same numbers
    p = run_script("--eval-checkpoint", str(run_dir / "agent.pt"), "--eval-episodes", "4", "--seed", "10001")
    assert p.returncode == 0, p.stderr[-2000:]
    ev = json.loads(p.stdout.strip().splitlines()[-1])
    assert ev["first_obs_norm_mean"] == pytest.approx(res["first_obs_norm_mean"], abs=1e-6)
    assert ev["mean_return"] == pytest.approx(res["mean_return"], abs=1e-6)
    assert ev["success_rate"] == res["success_rate"]
    ckpt = torch.load(run_dir / "agent.pt", weights_only=True)
    assert ev["obs_rms_count"] == pytest.approx(ckpt["obs_rms"]["count"])


def test_divergence_is_detected_and_named():
    env = pe.LiftVec(num_envs=3, nthread=1)
    env.reset(seed=0)
    env.state[1, 1 + 16] = np.nan  # a corrupted block position in environment 1
    with pytest.raises(FloatingPointError, match=r"environments \[1\]"):
        env.step(np.zeros((3, 12)))
    env.close()


def test_resume_continues_the_run():
    name = "pytest_ppo_resume"
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)
    common = dict(num_envs=4, num_steps=64, hidden=32, update_epochs=2, eval_episodes=2, nthread=1, run_name=name)
    pe.train(pe.Args(total_timesteps=512, **common))
    first = torch.load(ROOT / "runs" / name / "agent.pt", weights_only=True)
    assert first["iteration"] == 2 and first["global_step"] == 512
    res = pe.train(pe.Args(total_timesteps=1024, resume=str(ROOT / "runs" / name / "agent.pt"), **common))
    second = torch.load(ROOT / "runs" / name / "agent.pt", weights_only=True)
    assert second["iteration"] == 4 and second["global_step"] == 1024 and res["env_steps"] == 1024
    assert second["obs_rms"]["count"] > first["obs_rms"]["count"]
    assert not torch.equal(first["agent"]["actor_mean.0.weight"], second["agent"]["actor_mean.0.weight"])
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)


def test_success_curriculum_credits_only_episodes_spawned_at_the_level():
    """Threshold -1 raises the level whenever the window (1 episode) is full. Iterations of 50 steps end one
    episode per env each: the episodes ending right after a raise were spawned before it, so only every other
    iteration may raise: 6 iterations -> 3 raises, not 6."""
    name = "pytest_ppo_curriculum"
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)
    res = pe.train(pe.Args(obs="joint+box+randombox", curriculum="success", success_threshold=-1.0,
                           curriculum_window=1, curriculum_steps=10, num_envs=4, num_steps=50,
                           total_timesteps=4 * 50 * 6, hidden=32, update_epochs=1, eval_episodes=2, nthread=1,
                           run_name=name))
    assert res["curriculum"]["level"] == pytest.approx(0.3)
    shutil.rmtree(ROOT / "runs" / name, ignore_errors=True)
