"""DESIGN.md §7 metrics against answers known in closed form."""

import numpy as np
import pytest

import quasisim_transfer as qt


def _demo(T=20, seed=0):
    rng = np.random.default_rng(seed)
    kp = np.zeros((T, 21, 3), np.float32)
    # a straight hand: each finger chain 4 x 2.5 cm along x, fingers 2 cm apart -> hand length 0.17 m
    for f in range(5):
        for k in range(4):
            kp[:, 1 + 4 * f + k] = [0.07 + 0.025 * k if k else 0.07, 0.02 * (f - 2), 0.0]
    kp[:, 9:13, 0] = [0.095, 0.12, 0.145, 0.17]
    kp += rng.normal(0, 1e-4, kp.shape).astype(np.float32)
    verts = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05], [0.05, 0.05, 0.05]], np.float32)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [1, 4, 3]], np.int32)
    pos = np.stack([np.zeros(T), np.zeros(T), np.linspace(0, 0.1, T)], 1).astype(np.float32)
    quat = np.tile(np.array([1, 0, 0, 0], np.float32), (T, 1))
    demo = qt.Demo(fps=30.0, hand_keypoints=kp, hand_points=kp.copy(), object_pos=pos, object_quat=quat,
                   object_vertices=verts, object_faces=faces, source="test", path="test")
    qt.validate_demo(demo)
    return demo


def _yaw_quat(deg):
    a = np.radians(deg) / 2
    return np.array([np.cos(a), 0, 0, np.sin(a)])


def test_identical_trajectory_is_perfect():
    d = _demo()
    m = qt.compute_metrics(d, d.object_pos, d.object_quat, robot_keypoints=d.hand_keypoints[:, [4, 8, 0]],
                           human_keypoint_index=[4, 8, 0], robot_points=d.hand_points, penetration=np.zeros(20))
    for k in ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "cd_mm", "penetration_max_mm", "penetration_mean_mm"):
        assert m[k] == pytest.approx(0.0, abs=1e-3), k
    assert m["success_s1"] == m["success_s2"] == m["success_s3"] == 1.0
    assert m["per_frame"]["rot_err_deg"].shape == (20,)


@pytest.mark.parametrize("deg, levels", [(5, (1, 1, 1)), (15, (0, 1, 1)), (25, (0, 0, 1)), (40, (0, 0, 0))])
def test_known_rotation(deg, levels):
    d = _demo()
    q = np.tile(_yaw_quat(deg), (20, 1))
    m = qt.compute_metrics(d, d.object_pos, q)
    assert m["rot_err_deg"] == pytest.approx(deg, abs=1e-3)
    assert (m["success_s1"], m["success_s2"], m["success_s3"]) == levels


def test_rotation_error_is_relative_and_sign_free():
    a = np.array([_yaw_quat(30), _yaw_quat(-170)])
    b = np.array([-_yaw_quat(50), _yaw_quat(170)])  # -q is the same rotation; -170 -> 170 is 20 deg
    assert qt.rotation_error_deg(a, b) == pytest.approx([20, 20], abs=1e-6)


@pytest.mark.parametrize("cm, levels", [(1.0, (1, 1, 1)), (3.0, (0, 1, 1)), (7.0, (0, 0, 1)), (12.0, (0, 0, 0))])
def test_known_translation(cm, levels):
    d = _demo()
    pos = d.object_pos + np.array([0, cm / 100, 0], np.float32)
    m = qt.compute_metrics(d, pos, d.object_quat)
    assert m["trans_err_cm"] == pytest.approx(cm, abs=1e-4)
    assert (m["success_s1"], m["success_s2"], m["success_s3"]) == levels


def test_dropped_object_fails_every_level():
    d = _demo(T=30)
    pos = d.object_pos.copy()
    pos[15:, 2] = 0.0  # tracked the lift for half the clip, then the object falls back to the table
    m = qt.compute_metrics(d, pos, d.object_quat)
    assert (m["success_s1"], m["success_s2"], m["success_s3"]) == (0, 0, 0)
    assert m["per_frame"]["trans_err_cm"][:15].max() < 1e-6
    assert m["per_frame"]["trans_err_cm"][-1] == pytest.approx(10.0, abs=1e-4)


def test_mpjpe_and_chamfer_known_offsets():
    d = _demo()
    idx = [4, 8, 12, 16, 20, 0, 5, 17]
    shifted = d.hand_keypoints[:, idx] + np.array([0, 0, 0.005])
    m = qt.compute_metrics(d, robot_keypoints=shifted, human_keypoint_index=idx)
    assert m["mpjpe_mm"] == pytest.approx(5.0, abs=1e-3)
    # one robot point at distance 3 mm above a one-point human set: both one-sided means are 3 mm
    a = np.zeros((2, 1, 3))
    b = np.array([[[0, 0, 0.003]], [[0, 0, 0.003]]])
    assert qt.chamfer_mm(a, b) == pytest.approx([3.0, 3.0], abs=1e-4)
    # asymmetric sets: a = {0, 10 mm}, b = {0}: a->b mean 5 mm, b->a 0 -> symmetric 2.5 mm
    a = np.array([[[0, 0, 0], [0.01, 0, 0]]])
    b = np.zeros((1, 1, 3))
    assert qt.chamfer_mm(a, b, max_pairs=1) == pytest.approx([2.5], abs=1e-4)


def test_penetration_figures():
    d = _demo()
    pen = np.zeros(20)
    pen[3], pen[7] = 4.0, 2.0
    m = qt.compute_metrics(d, penetration=pen)
    assert m["penetration_max_mm"] == 4.0
    assert m["penetration_mean_mm"] == pytest.approx(0.3)


def test_shape_mismatch_is_input_error():
    d = _demo()
    with pytest.raises(qt.InputError, match="object_pos"):
        qt.compute_metrics(d, d.object_pos[:10], d.object_quat)
    hand_only = qt.Demo(fps=30.0, hand_keypoints=d.hand_keypoints, source="test", path="hand_only")
    with pytest.raises(qt.InputError, match="no object"):
        qt.compute_metrics(hand_only, d.object_pos, d.object_quat)
