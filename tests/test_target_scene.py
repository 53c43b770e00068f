"""The target scene: object collision geometry (a container keeps its cavity, a convex object is one hull) and a
start pose that does not interpenetrate the object."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import residual_train as rt


def open_bin(size=(0.12, 0.08, 0.06), wall=0.006) -> trimesh.Trimesh:
    """A storage bin: a floor and four walls of thickness `wall`, open at the top (like the TACO clip's object)."""
    x, y, z = size
    slabs = [((x, y, wall), (0, 0, wall / 2))]
    slabs += [((wall, y, z), (s * (x - wall) / 2, 0, z / 2)) for s in (-1, 1)]
    slabs += [((x, wall, z), (0, s * (y - wall) / 2, z / 2)) for s in (-1, 1)]
    return trimesh.util.concatenate([trimesh.creation.box(e, trimesh.transformations.translation_matrix(c))
                                     for e, c in slabs])


def test_convex_share_tells_a_container_from_a_box():
    assert rt.convex_share(trimesh.creation.box((0.1, 0.08, 0.06))) > 0.97
    assert rt.convex_share(open_bin()) < 0.4


def test_auto_collision_keeps_the_cavity_of_a_container_and_caches_it(tmp_path, monkeypatch):
    monkeypatch.setattr(rt, "COACD_CACHE_DIR", str(tmp_path))
    mesh = open_bin()
    parts = rt.object_collision_parts(mesh.vertices, mesh.faces, "auto")
    volume = sum(trimesh.Trimesh(v, f).volume for v, f in parts)
    assert len(parts) > 1 and volume < 0.5 * mesh.convex_hull.volume
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = rt.object_collision_parts(mesh.vertices, mesh.faces, "auto")
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(parts, again, strict=True))
    box = trimesh.creation.box((0.1, 0.08, 0.06))
    assert len(rt.object_collision_parts(box.vertices, box.faces, "auto")) == 1


def test_unknown_collision_method_is_input_error():
    with pytest.raises(rt.qt.InputError, match="object_collision"):
        rt.physics_from_kwargs(object_collision="vhacd")


def test_a_start_pose_inside_the_object_is_moved_out_of_it():
    """A recorded grasp that interpenetrates the object must not start the simulation (MuJoCo would kick the object
    away); the hand is moved out, the object stays where the demo has it."""
    hand = rt.qt.load_hand("eyesight")
    box = trimesh.creation.box([0.05, 0.05, 0.08])
    n = 5
    demo = SimpleNamespace(fps=30.0, has_object=True, num_frames=n, object_vertices=box.vertices.astype(np.float32),
                           object_faces=box.faces.astype(np.int32),
                           object_pos=np.tile([0.1, 0.0, 0.04], (n, 1)).astype(np.float32),
                           object_quat=np.tile([1.0, 0, 0, 0], (n, 1)).astype(np.float32))
    q0 = np.zeros(len(hand.joint_names))
    q0[2] = 0.085  # the palm's underside 1-2 cm inside the box's top
    kept = rt.build_target_sim(hand, demo, "mujoco", q0=q0, start_clearance=-1.0)
    moved = rt.build_target_sim(hand, demo, "mujoco", q0=q0)
    assert np.array_equal(kept.q0, q0) and kept.penetration_mm() > 5.0
    before, after = moved.start_penetration_mm
    assert before > 5.0 and after == 0.0 and moved.penetration_mm() < 0.5
    assert np.abs(moved.q0[:3] - q0[:3]).max() < 0.03  # moved out, not thrown away (an ill-conditioned step did)
    assert np.allclose(moved.object_pose()[0], demo.object_pos[0], atol=1e-6)


def test_smoothed_motion_removes_jitter_and_ignores_quaternion_signs():
    """The carried motion of a synthesized grasp: per-frame jitter on a smooth lift and turn is cut, the motion
    itself kept, and a quaternion's sign (q and -q are one rotation) changes nothing."""
    import quasisim_transfer as qt

    rng = np.random.default_rng(0)
    T = 60
    s = np.linspace(0.0, 1.0, T)[:, None]
    pos = np.hstack([0.1 * s, 0.0 * s, 0.3 * s**2])
    quat = Rotation.from_rotvec(np.hstack([0 * s, 0 * s, 1.5 * s])).as_quat(scalar_first=True)
    noisy_pos = pos + rng.normal(0, 0.005, pos.shape)
    noisy_quat = (Rotation.from_rotvec(rng.normal(0, 0.05, (T, 3))) *
                  Rotation.from_quat(quat, scalar_first=True)).as_quat(scalar_first=True)
    flipped = noisy_quat * rng.choice([-1.0, 1.0], (T, 1))
    p, q = rt.smoothed_motion(noisy_pos, noisy_quat, 2.0)
    p2, q2 = rt.smoothed_motion(noisy_pos, flipped, 2.0)
    np.testing.assert_allclose(p2, p)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, -1)), 1.0, atol=1e-12)
    inner = slice(5, T - 5)  # the ends are filtered against a held end value
    assert np.abs(p - pos)[inner].max() < 0.5 * np.abs(noisy_pos - pos)[inner].max()
    assert qt.rotation_error_deg(q, quat)[inner].mean() < 0.5 * qt.rotation_error_deg(noisy_quat, quat)[inner].mean()
    same_p, same_q = rt.smoothed_motion(noisy_pos, noisy_quat, 0.0)
    assert same_p is noisy_pos and same_q is noisy_quat


def test_a_grasp_inside_the_table_is_replaced_by_one_the_scene_allows(data_dir):
    """DexMV 50:110's recorded fingers are under the lying bottle, inside the table: synthesize_grasp plans
    fingertips on the bottle's sides where the scene rests it (its frame-0 pose, not the demo's estimate at the grasp
    frame, which has drifted), reached with no other link in the bottle or the table, carried rigidly with the
    demo's bottle motion after the lift (as recorded: carry_sigma=0), without touching the simulation."""
    import torch

    import mpc_track as mt
    import quasisim_transfer as qt

    hand = qt.load_hand("shadow")
    demo = qt.load_demo(str(data_dir / "dexmv_relocate_mustard"), "50:110")
    touch = mt.Reference.from_demo(demo, hand, 0.015).touch
    q_plan, _ = qt.retarget(hand, demo.hand_keypoints)
    sim = rt.build_target_sim(hand, demo, q0=q_plan[0])
    state = sim.data.qpos.copy()
    (plan, info), (closing, _) = rt.synthesize_grasp(sim, hand, demo, q_plan, touch, press=0.01, kinematic_first=True,
                                                     fingers_close=(False, True), carry_sigma=0.0)
    assert np.array_equal(sim.data.qpos, state)
    tg = info["grasp_frame"]
    assert tg == rt.demo_lift_frame(demo) - 1 and "kp_tip_thumb" in info["sites"] and len(info["sites"]) >= 2
    assert max(info["site_err_mm"]) < 2.0 and info["penetration_mm"] < 1.0, info
    np.testing.assert_allclose(plan[0], q_plan[0])
    fk = qt.TorchFK(hand)
    x = fk.site_positions(torch.as_tensor(plan), list(hand.keypoint_sites)).numpy()
    pos, R = demo.object_pos, qt.quat_to_mat_np(demo.object_quat)
    assert np.linalg.norm(pos[tg] - pos[0]) > 0.005  # the estimate drifts before the lift: a test of where it aims
    grid = qt.sdf_grid(qt.build_object_sdf(demo.object_vertices, demo.object_faces))
    sites = [hand.keypoint_sites.index(s) for s in info["sites"]]
    at_rest = mt.surface_distance(grid, x[tg, sites], pos[0], demo.object_quat[0])
    np.testing.assert_allclose(at_rest, -0.01, atol=0.002)  # press=0.01 inside the resting bottle's surface
    carried = np.einsum("tij,kj->tki", R[tg + 1:] @ R[tg].T, x[tg] - pos[0]) + \
        (pos[tg + 1:] - pos[tg] + pos[0])[:, None]
    np.testing.assert_allclose(x[tg + 1:], carried, atol=1e-6)
    # the fingertips clear the table, and the thumb is across the bottle from the fingers
    tips = {s: x[tg, i] for i, s in enumerate(hand.keypoint_sites) if s in info["sites"]}
    assert min(p[2] for p in tips.values()) > sim.table_top + 0.003
    centre = pos[0, :2]
    fingers = np.mean([p[:2] for s, p in tips.items() if s != "kp_tip_thumb"], 0)
    assert (tips["kp_tip_thumb"][:2] - centre) @ (fingers - centre) < 0
    # fingers_close: the same grasp, approached with the fingers opened from it, so closing it moves no root joint
    np.testing.assert_allclose(closing[tg:], plan[tg:])
    np.testing.assert_allclose(closing[tg - 3:tg + 1, :6], np.repeat(plan[tg:tg + 1, :6], 4, axis=0), atol=1e-12)
    assert np.abs(closing[tg - 3, 6:] - plan[tg, 6:]).max() > 0.1
