"""Hands (DESIGN.md §4): models, torch FK against MuJoCo, surface points, human-hand IK and retargeting."""

import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch

import quasisim_transfer as qt


@pytest.fixture(scope="module", params=qt.HAND_NAMES)
def hand(request):
    return qt.load_hand(request.param)


def random_q(hand, n, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(hand.joint_range[:, 0]), hand.joint_range[:, 0], -0.5)
    hi = np.where(np.isfinite(hand.joint_range[:, 1]), hand.joint_range[:, 1], 0.5)
    q = rng.uniform(lo, hi, size=(n, len(lo)))
    q[:, 3:6] = rng.uniform(-3.0, 3.0, size=(n, 3))
    return q


def test_hand_follows_contract(hand):
    m = qt.hand_model(hand)
    assert hand.joint_names == [m.joint(i).name for i in range(m.njnt)] and m.nq == m.njnt == len(hand.joint_range)
    assert tuple(hand.joint_names[:6]) == qt.ROOT_JOINTS
    for i in range(6):
        want = mujoco.mjtJoint.mjJNT_SLIDE if i < 3 else mujoco.mjtJoint.mjJNT_HINGE
        assert m.jnt_type[i] == want and m.jnt_bodyid[i] == m.jnt_bodyid[0]
        np.testing.assert_allclose(m.jnt_axis[i], np.eye(3)[i % 3])
    root = m.jnt_bodyid[0]
    assert m.body_parentid[root] == 0 and m.body_jntnum[root] == 6
    np.testing.assert_allclose(m.body_pos[root], 0)
    np.testing.assert_allclose(m.body_quat[root], [1, 0, 0, 0])
    # one position actuator per driven joint, in joint order, act_<joint>, finite force limits
    names = [m.actuator(i).name for i in range(m.nu)]
    driven = m.actuator_trnid[:, 0]
    assert names == ["act_" + hand.joint_names[j] for j in driven]
    assert np.all(np.diff(driven) > 0) and list(driven[:6]) == list(range(6))
    assert np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    assert np.all(m.actuator_forcelimited) and np.all(np.isfinite(m.actuator_forcerange))
    assert np.all(m.actuator_forcerange[:, 1] > 0)
    assert hand.keypoint_sites[:3] == ["kp_tip_thumb", "kp_tip_index", "kp_tip_middle"]
    assert hand.keypoint_sites[-3:] == ["kp_wrist_0", "kp_wrist_1", "kp_wrist_2"]
    five = [4, 8, 12, 16, 20, 0, 5, 17]
    expect = {"shadow": five, "eyesight": [4, 8, 12, 0, 5, 17], "human": five}
    assert hand.human_keypoint_index.tolist() == expect[hand.name]
    for s in hand.keypoint_sites:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) >= 0
    rebuilt = qt.load_hand(hand.name, **hand.params)
    assert rebuilt.spec_xml == hand.spec_xml


def test_hand_counts():
    shadow, eyesight, human = (qt.hand_model(qt.load_hand(n)) for n in ("shadow", "eyesight", "human"))
    assert (shadow.nq, shadow.nu) == (6 + 24, 6 + 20)
    assert (eyesight.nq, eyesight.nu) == (15, 15)
    assert human.nq == human.nu and human.nbody == 1 + 1 + 15
    assert eyesight.nsensor == 3 and all(eyesight.sensor_type == mujoco.mjtSensor.mjSENS_TOUCH)


def test_hand_compiles_elsewhere_and_attaches(tmp_path):
    """The MJCF text compiles from any working directory (absolute mesh paths) and attaches into a scene."""
    code = ("import quasisim_transfer as qt, mujoco\n"
            "h = qt.load_hand('shadow')\n"
            "scene = mujoco.MjSpec()\n"
            "scene.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])\n"
            "f = scene.worldbody.add_frame(pos=[0, 0, 0.3])\n"
            "spec = qt.hand_spec(h)\n"
            "f.attach_body(spec.body('hand_root'), 'rh/', '')\n"
            "m = scene.compile()\n"
            "print(m.nmesh, m.nu, m.nq)\n")
    env = dict(os.environ, PYTHONPATH=str(qt.ASSETS_DIR.parent))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         check=True)
    assert out.stdout.split() == ["12", "26", "30"]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_torch_fk_matches_mujoco(hand):
    m = qt.hand_model(hand)
    d = mujoco.MjData(m)
    fk = qt.TorchFK(hand)
    q = random_q(hand, 20, seed=1)
    pos, rot = fk(torch.as_tensor(q).reshape(4, 5, -1))  # any leading dims
    pos, rot = pos.reshape(20, m.nbody, 3).numpy(), rot.reshape(20, m.nbody, 3, 3).numpy()
    sites = fk.site_positions(torch.as_tensor(q, dtype=torch.float32), hand.keypoint_sites).numpy()
    for i in range(len(q)):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(pos[i], d.xpos, atol=1e-5)
        np.testing.assert_allclose(rot[i].reshape(-1, 9), d.xmat, atol=1e-5)
        np.testing.assert_allclose(sites[i], [d.site(s).xpos for s in hand.keypoint_sites], atol=1e-5)


def test_site_jacobian_matches_mujoco(hand):
    m = qt.hand_model(hand)
    d = mujoco.MjData(m)
    q = random_q(hand, 4, seed=12)
    x, jac = qt.TorchFK(hand).site_jacobian(torch.as_tensor(q), hand.keypoint_sites)
    for i in range(len(q)):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        for k, s in enumerate(hand.keypoint_sites):
            want = np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, want, None, m.site(s).id)
            np.testing.assert_allclose(jac[i, k].numpy(), want, atol=1e-9)
            np.testing.assert_allclose(x[i, k].numpy(), d.site(s).xpos, atol=1e-9)


def test_torch_fk_is_differentiable():
    hand = qt.load_hand("human")
    fk = qt.TorchFK(hand)
    q = torch.as_tensor(random_q(hand, 3, seed=2)).requires_grad_()
    tips = fk.site_positions(q, ["kp_tip_index"])
    tips.sum().backward()
    # finite differences on one joint of one frame
    j = hand.joint_names.index("index_pip")
    eps = 1e-6
    qp, qm = q.detach().clone(), q.detach().clone()
    qp[0, j] += eps
    qm[0, j] -= eps
    fd = (fk.site_positions(qp, ["kp_tip_index"]).sum() - fk.site_positions(qm, ["kp_tip_index"]).sum()) / (2 * eps)
    assert abs(float(fd) - float(q.grad[0, j])) < 1e-6
    assert float(q.grad[0, j]) != 0


def _geom_sdf(m, g, p):
    """Signed distance of points p (geom frame) to a primitive geom, written independently of the code under test."""
    t, s = m.geom_type[g], m.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return np.linalg.norm(p, axis=1) - s[0]
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        c = np.zeros_like(p)
        c[:, 2] = np.clip(p[:, 2], -s[1], s[1])
        return np.linalg.norm(p - c, axis=1) - s[0]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        q = np.abs(p) - s
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    raise AssertionError(f"test has no SDF for geom type {t}")


def test_surface_points_lie_on_collision_surfaces(hand):
    m = qt.hand_model(hand)
    d = mujoco.MjData(m)
    n = 1500 if hand.name == "shadow" else 600
    body, local = qt.sample_surface_points(hand, n, seed=3)
    assert body.shape == (n,) and local.shape == (n, 3) and body.dtype == torch.long
    again = qt.sample_surface_points(hand, n, seed=3)
    assert torch.equal(again[0], body) and torch.equal(again[1], local)
    q = random_q(hand, 1, seed=4)[0]
    world = qt.TorchFK(hand).transform_points(torch.as_tensor(q), body, local.double()).numpy()
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    geoms = np.flatnonzero((m.geom_contype | m.geom_conaffinity) != 0)
    sdf = np.full((n, len(geoms)), np.inf)
    for k, g in enumerate(geoms):
        mine = body.numpy() == m.geom_bodyid[g]
        pg = (world[mine] - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        sdf[mine, k] = _geom_sdf(m, g, pg)
    assert np.all(np.isfinite(sdf.min(axis=1)))  # every point belongs to a body with collision geoms
    on_surface = np.abs(sdf).min(axis=1)
    assert on_surface.max() < 1e-5  # on some geom's surface ...
    assert sdf.min() > -1e-5  # ... and inside none of its body's geoms
    if hand.name != "shadow":  # shadow's 1 mm collision boxes (thbase, thhub) may get no sample
        assert set(np.unique(body.numpy())) == set(m.geom_bodyid[geoms])


def test_surface_points_area_weighted():
    hand = qt.load_hand("eyesight")  # one collision geom per body, none overlapping within a body
    m = qt.hand_model(hand)
    n = 4000
    body, _ = qt.sample_surface_points(hand, n, seed=5)
    area = np.zeros(m.nbody)
    for g in np.flatnonzero(m.geom_contype | m.geom_conaffinity):
        r, h = m.geom_size[g][:2]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            area[m.geom_bodyid[g]] += 4 * np.pi * r * r + 4 * np.pi * r * h
        else:
            s = m.geom_size[g]
            area[m.geom_bodyid[g]] += 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
    expect = n * area / area.sum()
    counts = np.bincount(body.numpy(), minlength=m.nbody)
    assert np.all(np.abs(counts - expect) < 5 * np.sqrt(expect + 1))


def test_shadow_has_enough_surface_points():
    body, _ = qt.sample_surface_points(qt.load_hand("shadow"), 1000)
    assert len(body) == 1000 and len(np.unique(body.numpy())) >= 15


def test_project_qpos_respects_shadow_coupling():
    hand = qt.load_hand("shadow")
    q = torch.as_tensor(random_q(hand, 200, seed=6))
    q[:, 6:] += torch.randn(200, q.shape[1] - 6, dtype=q.dtype)  # far outside the ranges
    assert qt.limit_violations(hand, q.numpy())["joint_limit_violations"] > 0
    p = qt.project_qpos(hand, q)
    v = qt.limit_violations(hand, p.numpy())
    assert v == {"joint_limit_violations": 0, "tendon_limit_violations": 0}
    ctrl = qt.hand_ctrl(hand, p)
    assert ctrl.shape == (200, 26)
    ff0, ff1 = hand.joint_names.index("robot0:FFJ0"), hand.joint_names.index("robot0:FFJ1")
    assert ff0 not in qt.hand_actuated_joints(hand).tolist() and ff1 in qt.hand_actuated_joints(hand).tolist()


def test_human_hand_joint_limits_are_radians():
    hand = qt.load_hand("human")
    for name, (lo, hi) in qt.HUMAN_LIMITS.items():
        np.testing.assert_allclose(hand.joint_range[hand.joint_names.index(name)], [lo, hi])
    assert np.isinf(hand.joint_range[:6]).all()


def test_human_hand_scales_to_params():
    """The 21 sites of a hand built from (palm, bones) reproduce exactly those palm points and bone lengths."""
    rng = np.random.default_rng(7)
    palm = np.array(qt.HUMAN_PALM) * 1.1 + rng.normal(0, 0.002, (5, 3))
    palm[2] = [np.linalg.norm(palm[2]), 0, 0]  # the palm frame puts the middle MCP on +x
    bones = np.array(qt.HUMAN_BONES) * rng.uniform(0.8, 1.2, 15)
    hand = qt.load_hand("human", palm=palm, bones=bones)
    fk = qt.TorchFK(hand)
    q = torch.as_tensor(random_q(hand, 5, seed=8))
    kp = fk.site_positions(q, qt.HUMAN_KEYPOINT_SITES).numpy()
    params = qt.human_hand_params(kp)
    np.testing.assert_allclose(params["bones"], hand.params["bones"], atol=1e-9)
    np.testing.assert_allclose(hand.params["bones"], bones, atol=1e-6)
    q0 = torch.zeros(hand.joint_range.shape[0], dtype=torch.float64)
    rest = fk.site_positions(q0, qt.HUMAN_KEYPOINT_SITES).numpy()
    np.testing.assert_allclose(rest[[1, 5, 9, 13, 17]], hand.params["palm"], atol=1e-9)
    np.testing.assert_allclose(rest[[1, 5, 9, 13, 17]], palm, atol=1e-6)


def smooth_human_clip(hand, frames, seed):
    """Keypoints of a smooth motion of `hand` between random poses within 80 % of its joint ranges."""
    rng = np.random.default_rng(seed)
    lo, hi = hand.joint_range[6:, 0], hand.joint_range[6:, 1]
    mid, half = 0.5 * (lo + hi), 0.4 * (hi - lo)
    a, b = mid + half * rng.uniform(-1, 1, len(lo)), mid + half * rng.uniform(-1, 1, len(lo))
    s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, frames))[:, None]
    q = np.zeros((frames, len(hand.joint_names)))
    q[:, 6:] = a + s * (b - a)
    q[:, :3] = [0.3, -0.1, 0.2] + s * [0.05, 0.02, -0.03]
    q[:, 3:6] = [0.4, -0.3, 2.0] + s * [0.3, 0.2, -0.4]
    kp = qt.TorchFK(hand).site_positions(torch.as_tensor(q), qt.HUMAN_KEYPOINT_SITES).numpy()
    return q, kp


def test_fit_human_hand_recovers_known_pose():
    truth = qt.load_hand("human", palm=np.array(qt.HUMAN_PALM) * 0.93, bones=np.array(qt.HUMAN_BONES) * 0.95)
    q_true, kp = smooth_human_clip(truth, 12, seed=9)
    hand, q, info = qt.fit_human_hand(kp)
    np.testing.assert_allclose(hand.params["bones"], truth.params["bones"], atol=1e-6)
    assert q.shape == q_true.shape and info["frames"] == 12
    assert info["keypoint_err_mean_mm"] < 0.5 and info["keypoint_err_max_mm"] < 2.0
    assert info["joint_limit_violations"] == 0 and info["mirrored_frames_fraction"] == 0.0
    assert np.abs(q[:, 6:] - q_true[:, 6:]).max() < 0.1  # finger joints, radians
    assert np.abs(q[:, :3] - q_true[:, :3]).max() < 1e-3  # wrist position, metres


def test_fit_human_hand_rejects_bad_keypoints():
    with pytest.raises(qt.InputError, match="21, 3"):
        qt.fit_human_hand(np.zeros((4, 20, 3)))
    kp = np.zeros((4, 21, 3))
    kp[1, 3, 0] = np.nan
    with pytest.raises(qt.InputError, match="NaN"):
        qt.fit_human_hand(kp)


@pytest.mark.parametrize("name", ["shadow", "eyesight"])
def test_retarget_respects_limits_and_tracks(name):
    """Retarget a human clip that asks for more than the robot can do: every frame stays inside the joint ranges
    and the coupling tendons (MuJoCo's own count), and the fingertips end up much closer than at the start."""
    human = qt.load_hand("human")
    lo, hi = human.joint_range[6:, 0].copy(), human.joint_range[6:, 1].copy()
    _, kp = smooth_human_clip(human, 16, seed=10)
    kp_rest = qt.TorchFK(human).site_positions(torch.zeros(len(human.joint_names), dtype=torch.float64),
                                               qt.HUMAN_KEYPOINT_SITES).numpy()
    assert lo.min() < 0 < hi.max()
    hand = qt.load_hand(name)
    q0, info0 = qt.retarget(hand, kp, iters=0)
    q, info = qt.retarget(hand, kp)
    assert q.shape == (16, len(hand.joint_names))
    assert info["joint_limit_violations"] == 0 and info["tendon_limit_violations"] == 0
    assert qt.limit_violations(hand, q) == {"joint_limit_violations": 0, "tendon_limit_violations": 0}
    assert info["fingertip_err_mean_mm"] < 0.5 * info0["fingertip_err_mean_mm"]
    assert info["fingertip_err_mean_mm"] < 25.0
    assert np.isfinite(info["jerk_tip_m_s3"]) and info["jerk_tip_m_s3"] >= 0
    assert not np.allclose(kp_rest[4], kp[0, 4])


def test_retarget_human_to_itself_is_exact():
    human = qt.load_hand("human")
    q_true, kp = smooth_human_clip(human, 10, seed=11)
    q, info = qt.retarget(human, kp, smooth=0.0)
    assert info["fingertip_err_mean_mm"] < 1.0 and info["wrist_err_mean_mm"] < 1.0


def test_fit_and_retarget_real_clips(data_dir):
    """The real recordings (figures for all clips: sweeps/bench_hands.sh): the MANO-fitted DexMV clip is explained
    by the human hand to about a millimetre; the MediaPipe clip retargets with no limit violations."""
    demo = qt.load_demo(str(data_dir / "dexmv_relocate_mustard"))
    hand, q, info = qt.fit_human_hand(demo.hand_keypoints)
    assert info["keypoint_err_mean_mm"] < 2.0 and info["keypoint_err_p95_mm"] < 5.0
    assert info["mirrored_frames_fraction"] == 0.0 and info["joint_limit_violations"] == 0
    assert 0.06 < np.linalg.norm(hand.params["palm"][2]) < 0.12  # wrist to middle MCP of an adult hand
    demo = qt.load_demo(str(data_dir / "mediapipe_hand" / "human_joint_right.pkl"), frames="0:150")
    for name, tol in (("shadow", 5.0), ("eyesight", 8.0)):
        q, info = qt.retarget(qt.load_hand(name), demo.hand_keypoints, fps=demo.fps)
        assert info["joint_limit_violations"] == 0 and info["tendon_limit_violations"] == 0
        assert info["fingertip_err_mean_mm"] < tol
