"""Synthetic demos: the human hand really moves each object by contact in MuJoCo, as each task says."""

import numpy as np
import pytest

import quasisim_transfer as qt

SPEED_MOVING = 0.02  # m/s: the object counts as moving above this


def _angle_from_start_deg(quat):
    R = qt.quat_to_mat_np(quat)
    rel = np.einsum("ji,tjk->tik", R[0], R)
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("obj", qt.SYNTHETIC_OBJECTS)
@pytest.mark.parametrize("task", qt.SYNTHETIC_TASKS)
def test_synthetic_task_moves_object_by_contact(task, obj):
    demo, info = qt.simulate_synthetic(task, obj)
    qt.validate_demo(demo)
    assert demo.fps == 30.0 and demo.num_frames >= 60
    low = info["object_lowest_z"]
    disp = np.linalg.norm(demo.object_pos[:, :2] - demo.object_pos[0, :2], axis=1)
    angle = _angle_from_start_deg(demo.object_quat)
    assert abs(low[0]) < 2e-3, "resting on the table at frame 0"
    if task == "lift":
        assert low.max() >= 0.05
    elif task == "rotate":
        assert angle.max() >= 45
    elif task == "slide":
        assert disp[-1] >= 0.08 and low.max() < 0.01, "pushed along the table, never lifted"
    elif task == "place":
        assert low.max() >= 0.05 and disp[-1] >= 0.08 and abs(low[-1]) < 0.01, "carried, set down elsewhere"
    speed = np.r_[0.0, np.linalg.norm(np.diff(demo.object_pos, axis=0), axis=1) * demo.fps]
    moving = speed > SPEED_MOVING
    first_touch = int(np.argmax(info["contact"]))
    assert info["contact"].any() and not moving[:first_touch].any(), "nothing moves it before the hand does"
    held = moving[: info["release_frame"]]
    assert np.all(info["contact"][: info["release_frame"]][held]), "while held, it moves only when touched"
    assert np.all(info["contact"][low > 0.01]), "never in the air untouched"


def test_synthetic_default_cached_and_noise(tmp_path, monkeypatch):
    monkeypatch.setattr(qt, "SYNTH_CACHE_DIR", str(tmp_path))
    a = qt.load_demo("synthetic:lift:box")
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"
    b = qt.load_demo("synthetic:lift:box", frames="10:70")
    assert len(list(tmp_path.iterdir())) == 1, "second load hits the cache"
    np.testing.assert_array_equal(a.hand_keypoints[10:70], b.hand_keypoints)
    assert qt.Args().demo == "synthetic:lift:box"
    noisy = qt.synthetic_demo("lift", "box", noise_mm=2.0)
    err = np.linalg.norm(noisy.hand_keypoints - a.hand_keypoints, axis=-1)
    assert 1.5e-3 < err.mean() < 4.5e-3  # 3-D Gaussian noise of 2 mm per axis: mean norm ~3.2 mm
    np.testing.assert_array_equal(noisy.object_pos, a.object_pos)
