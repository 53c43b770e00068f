"""residual_train.py: target simulators (MuJoCo, PyBullet), honest physics, scene export, residual training."""

import json
import pathlib
from dataclasses import dataclass
from types import SimpleNamespace

import mujoco
import numpy as np
import pybullet as pb
import pytest
import torch
import trimesh

import residual_train as rt

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The quasi simulator is many small ops: on a shared 2-core machine extra torch threads only contend
    (residual_train.main sets the same)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def hand():
    """The EyeSight hand (capsules and a box): small and quick to simulate."""
    return rt.qt.load_hand("eyesight")


@pytest.fixture(scope="module")
def demo():
    """A 20-frame, 30 fps clip of a 5 x 5 x 8 cm box standing 10 cm in front of the wrist, rotated 30° about z."""
    # the mesh frame is not the box's principal frame (offset and tilted), so centre-of-mass bookkeeping shows
    tf = trimesh.transformations.rotation_matrix(0.3, [1, 0, 0])
    tf[:3, 3] = [0.01, -0.005, 0.0]
    box = trimesh.creation.box([0.05, 0.05, 0.08], transform=tf)
    n = 20
    quat = np.array([np.cos(np.pi / 12), 0, 0, np.sin(np.pi / 12)])
    return SimpleNamespace(fps=30.0, has_object=True, num_frames=n, object_vertices=box.vertices.astype(np.float32),
                           object_faces=box.faces.astype(np.int32),
                           object_pos=np.tile([0.1, 0.0, 0.05], (n, 1)).astype(np.float32),
                           object_quat=np.tile(quat, (n, 1)).astype(np.float32))


def q_start(hand):
    q = np.zeros(len(hand.joint_names))
    q[2] = 0.16  # palm 16 cm up, above the box (its top is at 9 cm)
    return q


def grasp_ctrl(hand, k):
    """Lower the palm onto the box and curl the fingers: a rollout with contact."""
    c = q_start(hand)
    c[2] = 0.16 - 0.006 * k
    c[0] = 0.02
    c[6:] = 0.8 * min(1.0, k / 10)
    return c


def rollout(sim, hand, frames=20):
    obj, qs = [], []
    for k in range(frames):
        sim.step_frame(grasp_ctrl(hand, k))
        p, q = sim.object_pose()
        obj.append(np.r_[p, q])
        qs.append(sim.hand_qpos())
    return np.array(obj), np.array(qs)


@pytest.mark.parametrize("sim", rt.SIMS)
def test_scene_builds(hand, demo, sim):
    s = rt.build_target_sim(hand, demo, sim, q0=q_start(hand))
    assert s.sim == sim and s.nu == 15 and s.nq_hand == 15
    assert s.steps_per_frame * s.timestep == pytest.approx(1 / 30)
    assert s.timestep <= 0.002
    # table top at the object's lowest point at frame 0 (the frame-0 rotation is about z, so it keeps z)
    m = s.model
    tg = m.geom("table").id
    lowest = demo.object_vertices[:, 2].min() + demo.object_pos[0, 2]
    assert m.geom_pos[tg][2] + m.geom_size[tg][2] == pytest.approx(lowest, abs=1e-6)
    # every actuator has a finite force limit
    assert m.actuator_forcelimited.all() and np.isfinite(m.actuator_forcerange).all()
    p, q = s.object_pose()
    np.testing.assert_allclose(p, demo.object_pos[0], atol=1e-6)
    np.testing.assert_allclose(q, demo.object_quat[0], atol=1e-6)
    np.testing.assert_allclose(s.hand_qpos(), q_start(hand), atol=1e-9)


@pytest.mark.parametrize("hand_name", ["eyesight", "shadow"])
def test_bullet_kinematics_match_mujoco(hand_name, demo):
    """The URDF generated from the compiled MjModel has the same kinematics: random joint positions (root
    rotations included) give the same keypoints and body frames in both simulators (Shadow: mesh geoms too)."""
    hand = rt.qt.load_hand(hand_name)
    mj = rt.build_target_sim(hand, demo, "mujoco")
    bl = rt.build_target_sim(hand, demo, "pybullet")
    rng = np.random.default_rng(0)
    lo, hi = mj.model.jnt_range[mj.joint_ids].T
    for _ in range(5):
        q = rng.uniform(np.maximum(lo, -1.5), np.minimum(hi, 1.5))
        mj.data.qpos[mj.hand_qpos_adr] = q
        mujoco.mj_forward(mj.model, mj.data)
        for j, v in zip(bl.bullet_joints, q, strict=True):
            pb.resetJointState(bl.hand_id, j, float(v), 0.0, physicsClientId=bl.client)
        np.testing.assert_allclose(bl.keypoints(), mj.keypoints(), atol=1e-6)
        if hand_name == "shadow":  # every collision geom made it into the URDF (capsules as 3 shapes)
            shapes = sum(len(pb.getCollisionShapeData(bl.hand_id, i, physicsClientId=bl.client))
                         for i in range(pb.getNumJoints(bl.hand_id, physicsClientId=bl.client)))
            m = mj.model
            coll = [g for g in range(m.ngeom) if mj.hand_body_mask[m.geom_bodyid[g]]
                    and (m.geom_contype[g] or m.geom_conaffinity[g])]
            caps = sum(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE for g in coll)
            assert shapes == len(coll) + 2 * caps
        pos, rot = bl.body_poses()
        hand_b = np.flatnonzero(mj.hand_body_mask)
        np.testing.assert_allclose(pos[hand_b], mj.data.xpos[hand_b], atol=1e-6)
        np.testing.assert_allclose(rot[hand_b], mj.data.xmat.reshape(-1, 3, 3)[hand_b], atol=1e-6)


@pytest.mark.parametrize("sim", rt.SIMS)
def test_stepping_is_deterministic_and_moves_the_object_by_contact(hand, demo, sim):
    a = rt.build_target_sim(hand, demo, sim, q0=q_start(hand))
    b = rt.build_target_sim(hand, demo, sim, q0=q_start(hand))
    oa, qa = rollout(a, hand)
    ob, qb = rollout(b, hand)
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(qa, qb)
    a.reset()  # reset returns to the same start
    oc, _ = rollout(a, hand)
    np.testing.assert_array_equal(oa, oc)
    # the palm pressing down on the box must disturb it (contact works) without blowing up
    assert np.isfinite(oa).all()
    assert np.abs(qa[-1, 2] - 0.16) > 0.03


@pytest.mark.parametrize("sim", rt.SIMS)
def test_fingertips_push_the_box(hand, demo, sim):
    """The hand, fingers pointing at the box at its centre height, moves 10 cm forward: the box must be pushed
    (finger capsules collide in both simulators, in PyBullet through the generated URDF)."""
    q = np.zeros(len(hand.joint_names))
    q[0], q[2] = -0.125, 0.05
    s = rt.build_target_sim(hand, demo, sim, q0=q)
    for k in range(25):
        c = q.copy()
        c[0] += 0.004 * (k + 1)
        s.step_frame(c)
    p, _ = s.object_pose()
    assert p[0] - demo.object_pos[0, 0] > 0.02


@pytest.mark.parametrize("sim", rt.SIMS)
def test_state_roundtrip(hand, demo, sim):
    s = rt.build_target_sim(hand, demo, sim, q0=q_start(hand))
    for k in range(5):
        s.step_frame(grasp_ctrl(hand, k))
    st = s.get_state()
    first, _ = rollout(s, hand, 8)
    s.set_state(st)
    again, _ = rollout(s, hand, 8)
    np.testing.assert_allclose(first, again, atol=1e-9)


def test_honest_physics_mujoco(hand, demo):
    """No constraint, mocap or applied force touches the object, and step_frame writes no state: replaying the
    same controls with plain mj_step from the initial state reproduces the object's trajectory exactly."""
    s = rt.build_target_sim(hand, demo, "mujoco", q0=q_start(hand))
    m = s.model
    assert m.neq == 0 and m.nmocap == 0
    assert m.body_parentid[s.object_body] == 0 and m.body_jntnum[s.object_body] == 1
    assert m.jnt_type[m.body_jntadr[s.object_body]] == mujoco.mjtJoint.mjJNT_FREE
    obj, _ = rollout(s, hand)
    assert not s.data.xfrc_applied.any() and not s.data.qfrc_applied.any()
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = s.qpos0, s.qvel0
    ref = []
    for k in range(20):
        d.ctrl[:] = grasp_ctrl(hand, k)
        for _ in range(s.steps_per_frame):
            mujoco.mj_step(m, d)
        a = s.object_qpos_adr
        ref.append(d.qpos[a:a + 7].copy())
    np.testing.assert_array_equal(obj, np.array(ref))


def test_honest_physics_pybullet(hand, demo, monkeypatch):
    """During a PyBullet rollout no call sets the object's state, applies a force to it or adds a constraint, and
    the only bodies driven are the hand's joints (torques)."""
    s = rt.build_target_sim(hand, demo, "pybullet", q0=q_start(hand))
    calls = []
    for name in ("resetBasePositionAndOrientation", "resetBaseVelocity", "applyExternalForce", "applyExternalTorque",
                 "createConstraint", "resetJointState", "changeConstraint", "restoreState"):
        monkeypatch.setattr(rt.pb, name, lambda *a, _n=name, **k: calls.append(_n))
    driven = []
    real = pb.setJointMotorControlArray
    monkeypatch.setattr(rt.pb, "setJointMotorControlArray",
                        lambda body, *a, **k: (driven.append(body), real(body, *a, **k))[1])
    obj, _ = rollout(s, hand)
    monkeypatch.undo()
    assert calls == []
    assert set(driven) == {s.hand_id}
    assert pb.getNumConstraints(physicsClientId=s.client) == 0
    assert np.isfinite(obj).all()


def test_export_reloads_in_plain_mujoco(hand, demo, tmp_path):
    s = rt.build_target_sim(hand, demo, "mujoco", q0=q_start(hand))
    path = s.export_scene(str(tmp_path / "result"))
    files = sorted(p.name for p in (tmp_path / "result").iterdir())
    assert "scene.xml" in files and any(f.endswith(".obj") for f in files)
    m = mujoco.MjModel.from_xml_path(path)
    assert (m.nq, m.nu, m.nbody, m.ngeom) == (s.model.nq, s.model.nu, s.model.nbody, s.model.ngeom)
    assert m.opt.impratio == s.model.opt.impratio == rt.Physics.impratio
    # the exported scene steps exactly like the live one
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = s.qpos0, s.qvel0
    obj, _ = rollout(s, hand, 10)
    for k in range(10):
        d.ctrl[:] = grasp_ctrl(hand, k)
        for _ in range(s.steps_per_frame):
            mujoco.mj_step(m, d)
    a = s.object_qpos_adr
    # (the XML and OBJ text round numbers, so agreement is to rounding, not bitwise)
    np.testing.assert_allclose(d.qpos[a:a + 7], obj[-1], atol=1e-6)


def test_friction_below_its_limit_holds_the_object_without_creeping(hand, demo):
    """MuJoCo's friction is soft: at its default impratio 1 an object held by friction alone creeps (here a box
    standing on the table tilted 31 deg, friction 1 holding to 45 deg: 8 mm in 1 s), which is how fingertip grasps
    lose their object; the scene's impratio holds it."""
    box = trimesh.creation.box([0.05, 0.05, 0.08])  # flat on its face (the fixture's mesh is tilted: on an edge)
    upright = SimpleNamespace(**dict(vars(demo), object_vertices=box.vertices.astype(np.float32),
                                     object_faces=box.faces.astype(np.int32)))
    creep = {}
    for imp in (1.0, rt.Physics.impratio):
        s = rt.build_target_sim(hand, upright, "mujoco", q0=q_start(hand), impratio=imp)
        assert s.model.opt.impratio == imp
        s.model.opt.gravity[:] = [0.6 * 9.81, 0.0, -9.81]
        for _ in range(30):
            s.step_frame(q_start(hand))
        creep[imp] = abs(s.object_pose()[0][0] - demo.object_pos[0, 0])
    assert creep[1.0] > 0.004 and creep[rt.Physics.impratio] < 0.002


def test_bad_sim_name_is_input_error(hand, demo):
    with pytest.raises(rt.qt.InputError, match="sim"):
        rt.build_target_sim(hand, demo, "gazebo")
    with pytest.raises(rt.qt.InputError, match="unknown physics"):
        rt.build_target_sim(hand, demo, "mujoco", gravity=3)


def test_object_mass_is_the_clips_not_the_identified_one(hand):
    """The target scene's object weighs --object-density times its volume whatever the quasi simulator identified
    (S.mass), unless --object-mass is given; the physics keywords carry the transfer's density."""
    tr = push_transfer(hand)
    tr["S"]["mass"] = torch.tensor(0.01)
    tr["args"] = {"object_density": 500.0}
    demo = rt.demo_of(tr, "push")
    phys = rt.scene_physics(tr)
    assert phys == {"object_density": 500.0}
    sim = rt.build_target_sim(hand, demo, "mujoco", **phys)
    assert sim.object_mass == pytest.approx(500.0 * 0.05 * 0.05 * 0.08, rel=1e-6)
    for name in ("mujoco", "pybullet"):  # the PyBullet world is built from the MuJoCo model: the same mass
        sim = rt.build_target_sim(hand, demo, name, **rt.scene_physics(tr, {"object_mass": 0.3}))
        assert sim.object_mass == pytest.approx(0.3, rel=1e-6)
    assert rt.pb.getDynamicsInfo(sim.object_id, -1, physicsClientId=sim.client)[0] == pytest.approx(0.3, rel=1e-6)
    with pytest.raises(rt.qt.InputError, match="positive"):
        rt.build_target_sim(hand, demo, "mujoco", **rt.scene_physics(tr, {"object_mass": 0.0}))


def push_transfer(hand, T=12):
    """A transfer.pt-shaped dict: the hand's fingertips push a 5 x 5 x 8 cm box along +x (no H-sim run needed)."""
    box = trimesh.creation.box([0.05, 0.05, 0.08])
    q = np.zeros((T, len(hand.joint_names)))
    q[:, 0] = -0.115 + 0.006 * np.arange(T)
    q[:, 2] = 0.05
    ox = 0.1 + np.maximum(0.0, q[:, 0] + 0.115)
    qs = rt.qt.QuasiSim(box.vertices, box.faces, 30.0)
    body, local = rt.qt.sample_surface_points(hand, 150)
    demo = dict(hand_keypoints=np.zeros((T, 21, 3), np.float32),
                object_pos=np.stack([ox, np.zeros(T), np.full(T, 0.05)], 1).astype(np.float32),
                object_quat=np.tile([1.0, 0, 0, 0], (T, 1)).astype(np.float32),
                object_vertices=box.vertices.astype(np.float32), object_faces=box.faces.astype(np.int32))
    demo = {k: torch.as_tensor(v) for k, v in demo.items()}  # a checkpoint holds tensors (weights_only loading)
    return dict(kind="transfer", version=1, args={}, demo_path="push", demo=demo, hand="eyesight", hand_params={},
                fps=30.0, robot_qpos=torch.as_tensor(q), ctrl=torch.as_tensor(rt.qt.hand_ctrl(hand, q)),
                S={k: v.detach() for k, v in qs.S().items()}, curriculum=[], hand_point_body=body,
                hand_point_local=local)


def push_stage3(hand, sim_name="mujoco", **kw):
    tr = push_transfer(hand)
    demo = rt.demo_of(tr, "push")
    sim = rt.build_target_sim(hand, demo, sim_name, q0=tr["robot_qpos"][0].numpy(),
                              object_mass=float(tr["S"]["mass"]))
    args = rt.Args(**kw)
    return tr, rt.build_stage3(tr, hand, demo, sim, args), args


def test_stage3_keeps_a_lying_cylinder_at_rest_on_the_stages_table(hand):
    """Stage 3's quasi simulator has stages 1-2's table (TABLE_ROW) whatever the hand's last curriculum row is: with
    that row as the table's (k_n 100x lower) DexMV's lying bottle sank 1.3 mm into it and rolled 4.5 deg in 10
    frames. A 6 cm cylinder lying on the table, the hand far away, stays within 0.1 mm and 0.5 deg."""
    lying = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32, transform=lying)
    tr = push_transfer(hand)
    T = len(tr["robot_qpos"])
    tr["demo"].update(object_vertices=torch.as_tensor(cyl.vertices, dtype=torch.float32),
                      object_faces=torch.as_tensor(cyl.faces, dtype=torch.int32),
                      object_pos=torch.tensor([[0.1, 0.0, 0.03]] * T))
    tr["curriculum"] = [rt.qt.curriculum_rows("table4")[-1]]  # the stiffest hand row: k_n 4e4 (K_N_SCALE)
    demo = rt.demo_of(tr, "push")
    sim = rt.build_target_sim(hand, demo, "mujoco", q0=tr["robot_qpos"][0].numpy())
    st = rt.build_stage3(tr, hand, demo, sim, rt.Args())
    far = torch.full((11, 1, 3), 5.0, dtype=torch.float64)
    with torch.no_grad():
        out = st.qs.rollout(far, st.row, demo.object_pos[0], demo.object_quat[0], cull=False)
    assert float((out["pos"] - out["pos"][0]).norm(dim=-1).max()) < 1e-4
    assert float(rt._quat_err(out["quat"], out["quat"][:1].expand(11, 4))[1].max()) < 0.5


def test_stage3_quasi_mass_is_the_target_scenes(hand):
    """--quasi-mass target gives stage 3's quasi simulator the target scene's object mass, the inertia scaled with it
    (same shape, same damping); transfer keeps transfer.pt's identified S."""
    tr = push_transfer(hand)
    demo = rt.demo_of(tr, "push")
    sim = rt.build_target_sim(hand, demo, "mujoco", q0=tr["robot_qpos"][0].numpy(), object_mass=0.5)
    S0 = {k: v.double() for k, v in tr["S"].items()}
    kept = rt.build_stage3(tr, hand, demo, sim, rt.Args(quasi_mass="transfer")).qs.S()
    moved = rt.build_stage3(tr, hand, demo, sim, rt.Args(quasi_mass="target")).qs.S()
    for k in S0:
        assert torch.allclose(kept[k], S0[k], rtol=1e-6)
    assert float(moved["mass"]) == pytest.approx(sim.object_mass, rel=1e-9) and sim.object_mass == pytest.approx(0.5)
    ratio = sim.object_mass / float(S0["mass"])
    assert torch.allclose(moved["inertia_diag"], S0["inertia_diag"] * ratio, rtol=1e-6)
    assert torch.allclose(moved["lin_damping"], S0["lin_damping"]) and abs(ratio - 1) > 0.5


def test_teacher_forcing_restarts_from_the_buffer(hand):
    """world_model_loss with reset_every k is the frame-weighted mean of free rollouts of k frames, each starting from
    the buffer's state; 0 is one free rollout through the window; and the restarts change the loss where the quasi sim
    drifts from the target (the pushed box). Windows batched give each window's own figures."""
    tr, st, _ = push_stage3(hand)
    ctrls = rt.exploration(tr["ctrl"].numpy(), 1, 1.0, rt.ctrl_scale_of(st.sim.model), np.random.default_rng(0))
    states = rt.collect(st.sim, ctrls)[0]
    with torch.no_grad():
        def free(t, n):
            return float(rt.world_model_loss(st, [(states, t)], n)[0])

        def forced(t, n, k):
            return float(rt.world_model_loss(st, [(states, t)], n, reset_every=k)[0])

        assert forced(1, 9, 0) == pytest.approx(free(1, 9), rel=1e-12)
        chunked = (4 * free(1, 4) + 4 * free(5, 4) + free(9, 1)) / 9
        assert forced(1, 9, 4) == pytest.approx(chunked, rel=1e-12)
        assert abs(forced(1, 9, 2) - free(1, 9)) > 0.05 * free(1, 9)
        # windows batched: the mean of the windows alone, their errors per window
        both = rt.world_model_loss(st, [(states, 1), (states, 5)], 4, reset_every=2)
        assert float(both[0]) == pytest.approx((forced(1, 4, 2) + forced(5, 4, 2)) / 2, rel=1e-12)
        free_both = rt.world_model_loss(st, [(states, 1), (states, 5)], 4)
        torch.testing.assert_close(free_both[1][1], rt.world_model_loss(st, [(states, 5)], 4)[1][0])


def test_world_model_figures_split_by_hand_contact(hand):
    """The held-out figures are split into transitions where the hand comes within contact_radius of the object and
    the rest: the pushing rollout's windows are "touching" (its hand is at the box from the start), the same rollout
    with the hand lifted 0.5 m has only "free" ones, and the parts' window-weighted means are the overall mean."""
    tr, st, _ = push_stage3(hand)
    ctrls = rt.exploration(tr["ctrl"].numpy(), 1, 1.0, rt.ctrl_scale_of(st.sim.model), np.random.default_rng(0))
    pushed = rt.collect(st.sim, ctrls)[0]
    lifted = pushed.copy()
    lifted[:, 2] += 0.5  # the root's z slide
    wm = rt.evaluate_world_model(st, [pushed, lifted], 4, stride=2)
    rows, mean = wm["transitions"], wm["mean"]
    n = len(rows) // 2
    assert all(r["touching"] for r in rows[:n]) and not any(r["touching"] for r in rows[n:])
    touching, free = mean["touching"], mean["free"]
    assert touching["windows"] == free["windows"] == n
    for k in ("rot_analytic_deg", "trans_residual_cm"):
        parts = touching[k] * touching["windows"] + free[k] * free["windows"]
        assert mean[k] == pytest.approx(parts / len(rows), rel=1e-12)


def test_residual_wrench_is_bounded(hand):
    """However large the networks' outputs, the residual force stays <= RESIDUAL_LIMIT m g (and the torque <=
    RESIDUAL_LIMIT m g 5 cm); small outputs pass unchanged."""
    x = torch.tensor([3e-4, -4e-4, 0.0], dtype=torch.float64)
    torch.testing.assert_close(rt.soft_limit(x, 2.0), x)
    _, st, _ = push_stage3(hand)
    res = st.corrected.residual
    with torch.no_grad():
        res.glob.head[-1].bias.fill_(1e6)
        state = st.qs.init_state(torch.tensor([0.1, 0.0, 0.05]), torch.tensor([1.0, 0, 0, 0]))
        state = {k: state[k][None] for k in ("x", "q", "vw")}
        hand_pts = torch.tensor([[[0.07, 0.0, 0.05], [0.2, 0.0, 0.3]]], dtype=torch.float64)
        w = res(st.qs, state, hand_pts, torch.zeros_like(hand_pts))[0]
    assert float(w[:3].norm()) == pytest.approx(rt.RESIDUAL_LIMIT * res.force_scale, rel=1e-6)
    assert float(w[3:].norm()) == pytest.approx(rt.RESIDUAL_LIMIT * res.torque_scale, rel=1e-6)


@pytest.mark.parametrize("sampling", ["knn", "fps"])
def test_residual_batch_is_its_states_alone(hand, sampling):
    """The residual networks on a batch of states (contacts and regions as masks, fixed shapes) give each state's
    own wrench and gradients, for states with and without contacts."""
    tr, st, args = push_stage3(hand)
    res = rt.ResidualPhysics(rt.replace(args.residual, sampling=sampling), st.corrected.residual.force_scale).double()
    torch.manual_seed(0)
    with torch.no_grad():
        for p in res.parameters():  # the head starts at zero: every state's wrench would be 0
            p.normal_(0.0, 0.08)
    q = torch.as_tensor(tr["robot_qpos"], dtype=torch.float64)[[0, 5, 11]]
    pts = st.fk.transform_points(q, st.point_body, st.point_local)
    pos = torch.as_tensor(tr["demo"]["object_pos"][[0, 5, 11]], dtype=torch.float64)
    pos[1, 0] -= 0.006  # pressed into the hand, tilted: more and other contacts than state 0's
    pos[2, 2] += 0.5  # far from the hand: no contact, an empty object region
    quat = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.985, 0.174, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    state = dict(x=pos + st.qs.com_local, q=quat / quat.norm(dim=-1, keepdim=True),
                 vw=torch.tensor(np.random.default_rng(1).normal(scale=0.1, size=(3, 6))))
    pts = pts.clone().requires_grad_(True)
    vel = torch.tensor(np.random.default_rng(2).normal(scale=0.05, size=pts.shape))
    w = res(st.qs, state, pts, vel)
    g = torch.autograd.grad(w.square().sum(), pts)[0]
    assert w.abs().min(1).values.gt(0).all() and g[:2].abs().max() > 1e-3
    for b in range(3):
        one = pts.detach()[b:b + 1].clone().requires_grad_(True)
        wb = res(st.qs, {k: v[b:b + 1] for k, v in state.items()}, one, vel[b:b + 1])
        torch.testing.assert_close(wb[0], w[b], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(torch.autograd.grad(wb.square().sum(), one)[0][0], g[b], rtol=1e-9, atol=1e-12)


def test_normalise_grads_per_window():
    """unit scales every window's gradient to norm 1 (tiny ones up, huge ones down); clip only shrinks."""
    p = [torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2))]
    for scale, how, after in ((1e-3, "unit", 1.0), (1e4, "unit", 1.0), (1e-3, "clip", 5e-3), (1e4, "clip", 1.0)):
        p[0].grad, p[1].grad = torch.tensor([3.0, 0, 0]) * scale, torch.tensor([0, 4.0]) * scale
        assert rt.normalise_grads(p, how) == pytest.approx(5 * scale)
        assert float(torch.cat([q.grad for q in p]).norm()) == pytest.approx(after)


def test_residual_fit_reduces_world_model_loss(hand):
    """On a small buffer the residual networks (zero at start = the analytic quasi sim) must lower the loss of
    tracking the buffer's transitions; the buffer keeps only its last `capacity` transitions."""
    torch.manual_seed(0)
    tr, st, args = push_stage3(hand)
    ctrls = rt.exploration(tr["ctrl"].numpy(), 2, 1.0, rt.ctrl_scale_of(st.sim.model), np.random.default_rng(0))
    buf = rt.ReplayBuffer(15)
    buf.add(rt.collect(st.sim, ctrls), ctrls)
    assert len(buf) == 11 and buf.states[0].shape == (12, st.sim.nq_hand + 13)
    short = ctrls[:, :5]  # 5 transitions: one window, before the box's tipping makes the loss chaotic
    buf = rt.ReplayBuffer(5)
    buf.add(rt.collect(st.sim, short), short)
    assert len(buf) == 5 and buf.windows(5) == [(0, 0)]

    def loss():
        with torch.no_grad():
            return float(rt.world_model_loss(st, [(buf.states[0], 0)], 5)[0])

    before = loss()
    opt = torch.optim.RAdam(st.corrected.residual.parameters(), lr=3e-2)
    rt.fit_world_model(st, buf, opt, 50, 5, np.random.default_rng(0), SimpleNamespace(add_scalar=lambda *a: None), 0)
    assert loss() < 0.97 * before  # measured: 6.77 -> 6.40 (25 steps: 6.70; lr 1e-1: 6.57)


def test_fit_on_two_processes_is_the_fit_on_one(hand):
    """Two windows a step (their unit-normalised gradients averaged), and one window a step computed one step ahead
    (--fit-staleness 1), give the same fit on two processes (each job on a forked copy that loads the parameters it
    was submitted with) as on one, to rounding; the batch and the staleness each give another fit, so both are
    used."""
    out = {}
    for batch, staleness, processes in ((2, 0, 1), (2, 0, 2), (1, 0, 1), (1, 0, 2), (1, 1, 1), (1, 1, 2)):
        torch.manual_seed(0)
        tr, st, _ = push_stage3(hand)
        ctrls = rt.exploration(tr["ctrl"].numpy(), 3, 1.0, rt.ctrl_scale_of(st.sim.model),
                               np.random.default_rng(0))[:, :8]
        buf = rt.ReplayBuffer(30)
        buf.add(rt.collect(st.sim, ctrls), ctrls)
        opt = torch.optim.RAdam(st.corrected.residual.parameters(), lr=1e-1)
        fit = rt.fit_world_model(st, buf, opt, 20, 5, np.random.default_rng(0),
                                 SimpleNamespace(add_scalar=lambda *a: None), 0, val_length=5, val_every=5,
                                 reset_every=1, val_rollouts=2, batch=batch, staleness=staleness, processes=processes)
        out[batch, staleness, processes] = fit, torch.cat([p.detach().reshape(-1)
                                                            for p in st.corrected.residual.parameters()])
    for setting in ((2, 0), (1, 0), (1, 1)):  # measured, held-out loss first -> kept: 9.86 -> 8.45 at step 5 (2, 0),
        (one, p_one), (two, p_two) = out[(*setting, 1)], out[(*setting, 2)]  # 8.54 at 5 (1, 0), 8.50 at 20 (1, 1)
        for k in ("first", "last", "train_mean"):
            assert two[k] == pytest.approx(one[k], rel=1e-12)
        assert two["kept_step"] == one["kept_step"] > 0 and one["last"] < 0.9 * one["first"]
        torch.testing.assert_close(p_two, p_one, rtol=1e-10, atol=1e-12)
    assert (out[1, 0, 1][1] - out[2, 0, 1][1]).abs().max() > 1e-6
    assert (out[1, 1, 1][1] - out[1, 0, 1][1]).abs().max() > 1e-6


@pytest.mark.parametrize("val_rollouts", [1, 2])
def test_residual_fit_keeps_the_state_best_on_the_held_out_trajectories(hand, val_rollouts):
    """With several buffer trajectories the newest val_rollouts are held out, and the fit leaves the networks in the
    state it reports, never one worse than where it started: with 2 held out (1 trained on) it lowers their loss
    (measured, teacher forcing every frame: 4.12 -> 3.80), with 1 held out what it learns from the other 2 does not
    carry over to it (1.46 at every check, lr 3e-2 or 1e-1, 20-40 steps), so it keeps the starting state."""
    torch.manual_seed(0)
    tr, st, _ = push_stage3(hand)
    ctrls = rt.exploration(tr["ctrl"].numpy(), 3, 1.0, rt.ctrl_scale_of(st.sim.model), np.random.default_rng(0))[:, :5]
    buf = rt.ReplayBuffer(15)
    buf.add(rt.collect(st.sim, ctrls), ctrls)
    start = [p.detach().clone() for p in st.corrected.residual.parameters()]
    opt = torch.optim.RAdam(st.corrected.residual.parameters(), lr=1e-1)
    fit = rt.fit_world_model(st, buf, opt, 20, 5, np.random.default_rng(0), SimpleNamespace(add_scalar=lambda *a: None),
                             0, val_length=5, val_every=5, reset_every=1, val_rollouts=val_rollouts)
    with torch.no_grad():
        held = float(rt.world_model_loss(st, [(s, 0) for s in buf.states[-val_rollouts:]], 5)[0])
    assert held == pytest.approx(fit["last"], rel=1e-9)
    if val_rollouts == 2:
        assert fit["last"] < 0.97 * fit["first"] and fit["kept_step"] > 0
    else:
        assert fit["last"] == fit["first"] and fit["kept_step"] == 0
        assert all(torch.equal(p, q) for p, q in zip(st.corrected.residual.parameters(), start, strict=True))


def test_collect_matches_sequential_stepping(hand):
    """mujoco.rollout (threads) gives the same frames as step_frame one after another."""
    tr, st, _ = push_stage3(hand)
    ctrls = rt.exploration(tr["ctrl"].numpy(), 2, 1.0, rt.ctrl_scale_of(st.sim.model), np.random.default_rng(0))
    par = rt.collect(st.sim, ctrls, threads=2)
    st.sim.reset()
    seq = [rt._frame_state(st.sim)]
    for u in ctrls[1]:
        st.sim.step_frame(u)
        seq.append(rt._frame_state(st.sim))
    np.testing.assert_allclose(par[1], np.array(seq), atol=1e-9)


def test_cli_writes_checkpoint_that_loads_weights_only(hand, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save(push_transfer(hand), tmp_path / "transfer.pt")
    args = rt.Args(transfer=str(tmp_path / "transfer.pt"), run_name="r", iterations=1, rollouts_per_iter=2,
                   fit_steps=2, ct_steps=2, ctrl_steps=1, eval_rollouts=1, eval_length=5)
    out = rt.main(args)
    ck = torch.load(tmp_path / "runs" / "r" / "residual.pt", weights_only=True)
    assert ck["kind"] == "residual" and ck["version"] == rt.RESIDUAL_VERSION and ck["sim"] == "mujoco"
    assert ck["ctrl"].shape == (12, 15) and torch.isfinite(ck["ctrl"]).all()
    for k in ("networks", "control_transform", "S", "log", "args", "transfer"):
        assert k in ck
    assert "rot_err_deg" in out and "before" in out and "world_model" in out
    last = json.loads((tmp_path / "runs" / "r" / "result.json").read_text())
    assert last["rot_err_deg"] == out["rot_err_deg"]
    cs = rt.load_corrected_sim(str(tmp_path / "runs" / "r" / "residual.pt"))
    pts = torch.zeros(3, 5, 3, dtype=torch.float64) + torch.tensor([0.5, 0.5, 0.5], dtype=torch.float64)
    roll = cs.rollout(pts, None, torch.tensor([0.1, 0.0, 0.05]), torch.tensor([1.0, 0, 0, 0]))
    assert roll["pos"].shape == (3, 3) and torch.isfinite(roll["pos"]).all()
    # the saved control transformation reproduces the checkpoint's refined controls
    with torch.no_grad():
        ctrl = cs.pd_targets(ck["q_plan"], ck["object_plan"]["pos"], ck["object_plan"]["quat"])
    torch.testing.assert_close(ctrl, ck["ctrl"])


@pytest.mark.parametrize("bad", [dict(grad_norm="adam"), dict(reset_every=-1), dict(iterations=0),
                                 dict(eval_rollouts=0), dict(refined_rollouts=0), dict(fit_batch=0),
                                 dict(fit_staleness=-1), dict(threads=0)])
def test_bad_loop_args_are_input_errors(tmp_path, monkeypatch, bad):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(rt.qt.InputError, match=next(iter(bad)).replace("_", "-")):
        rt.main(rt.Args(transfer=str(tmp_path / "missing.pt"), run_name="r", **bad))
    assert not (tmp_path / "runs").exists()


def test_bad_physics_fails_before_the_run_folder(hand, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save(push_transfer(hand), tmp_path / "transfer.pt")
    with pytest.raises(rt.qt.InputError, match="object_mass"):
        rt.main(rt.Args(transfer=str(tmp_path / "transfer.pt"), run_name="r", object_mass=0.0))
    assert not (tmp_path / "runs").exists()


def test_bad_transfer_is_input_error(tmp_path):
    bad = tmp_path / "x.pt"
    torch.save({"kind": "mpc"}, bad)
    with pytest.raises(rt.qt.InputError, match="not a transfer.pt"):
        rt.load_transfer(str(bad))
    with pytest.raises(rt.qt.InputError, match="not found"):
        rt.load_transfer(str(tmp_path / "missing.pt"))


def test_corrected_sim_without_residual_is_quasisim(hand):
    """CorrectedSim adds a state-dependent wrench each frame through QuasiSim.rollout's hook: without the residual
    it must give QuasiSim.rollout's own trajectory."""
    tr, st, _ = push_stage3(hand)
    q = torch.as_tensor(tr["robot_qpos"], dtype=torch.float64)
    pts = st.fk.transform_points(q, st.point_body, st.point_local)
    pos0 = torch.as_tensor(tr["demo"]["object_pos"][0], dtype=torch.float64)
    quat0 = torch.as_tensor(tr["demo"]["object_quat"][0], dtype=torch.float64)
    with torch.no_grad():
        ref = st.qs.rollout(pts, st.row, pos0, quat0, cull=False)
        ours = st.corrected.rollout(pts, st.row, pos0, quat0, use_residual=False)
    assert float((ref["pos"][-1] - ref["pos"][0]).norm()) > 0.01  # the push moves the box in the quasi sim too
    torch.testing.assert_close(ours["pos"], ref["pos"])
    torch.testing.assert_close(ours["quat"], ref["quat"])


def test_tracking_score_is_zero_on_the_demo_and_counts_success_level_units(demo):
    """The stage-3 loop keeps the plan whose target rollout scores best: 0 on the demo's own motion, and a 2 cm
    offset in every frame (one S1 unit) scores 1."""
    st = SimpleNamespace(sim=SimpleNamespace(nq_hand=2), demo=demo)
    states = np.concatenate([np.zeros((demo.num_frames, 2)), demo.object_pos, demo.object_quat,
                             np.zeros((demo.num_frames, 6))], 1)
    assert rt.tracking_score(st, states) == pytest.approx(0.0, abs=1e-6)
    states[:, 2] += 0.02
    assert rt.tracking_score(st, states) == pytest.approx(1.0, rel=1e-6)


def test_grip_presses_near_fingertips_into_the_object(hand):
    """The control transformation's grip: finger PD targets move so that near fingertips press into the object
    (a small step along the offsets shortens their signed distance), far ones and the root stay; grip 0 = none."""
    tr, st, _ = push_stage3(hand, grip=1.0)
    q = tr["robot_qpos"][-1:].to(torch.float64)  # the fingertips at the box's face
    pos, quat = tr["demo"]["object_pos"][-1:].double(), tr["demo"]["object_quat"][-1:].double()
    off = st.corrected.grip(q, pos, quat)[0]
    actuated = torch.as_tensor(rt.qt.hand_actuated_joints(hand))
    assert torch.all(off[actuated < rt.ROOT_DOF] == 0) and off.abs().max() > 1e-3
    tips = [s for s in st.fk.site_names if s.startswith("kp_tip")]

    def tip_distance(qq):
        x = st.fk.site_positions(qq, tips)
        return st.qs.sdf_lookup(st.qs.object_frame(x, pos, quat).reshape(-1, 3))[0]
    step = q.clone()
    step[0, actuated] += 0.1 * off
    d0, d1 = tip_distance(q), tip_distance(step)
    near = d0 < rt.GRIP_RADIUS[0]
    assert near.any() and torch.all(d1[near] < d0[near])
    far = q.clone()
    far[0, 0] -= 0.1  # the hand 10 cm back: no fingertip within GRIP_RADIUS
    assert torch.all(st.corrected.grip(far, pos, quat) == 0)
    _, st0, _ = push_stage3(hand, grip=0.0)
    assert torch.all(st0.corrected.grip(q, pos, quat) == 0)


@dataclass
class _TwoLineHelp:
    knob: int = 1
    """first half of the help,
    second half of the help"""


def test_help_shows_each_multiline_docstring_as_one_paragraph(capsys, monkeypatch):
    # tyro 1.0.17 keeps the line breaks of an indented field docstring; qt.cli (used by every script's main) joins them
    monkeypatch.setenv("COLUMNS", "200")
    monkeypatch.setattr("sys.argv", ["script.py", "--help"])
    with pytest.raises(SystemExit) as exit_:
        rt.qt.cli(_TwoLineHelp)
    assert exit_.value.code == 0
    assert "first half of the help, second half of the help" in capsys.readouterr().out
