"""mpc_track.py: evaluated rollouts in the target simulator, replayable export (DESIGN §6), planners, CLI."""

import json
import pathlib
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import torch
import trimesh

mt = pytest.importorskip("mpc_track", reason="mpc_track's upstream imports (quasisim_transfer, residual_train)")
qt = pytest.importorskip("quasisim_transfer")

ROOT = pathlib.Path(__file__).resolve().parents[1]
N = 12  # frames: short clips keep each test to seconds


@pytest.fixture(scope="module")
def hand():
    return qt.load_hand("eyesight")


def box_demo(n=N):
    """A 5 x 5 x 8 cm box standing 10 cm in front of the palm, rotated 30 deg about z; it should stay put."""
    box = trimesh.creation.box([0.05, 0.05, 0.08])
    quat = np.array([np.cos(np.pi / 12), 0, 0, np.sin(np.pi / 12)])
    # a flat right hand 16 cm up, fingers along +x (wrist to middle tip 18 cm)
    kp = np.zeros((21, 3), np.float32)
    for f, y in enumerate((0.04, 0.02, 0.0, -0.02, -0.04)):
        kp[1 + 4 * f : 5 + 4 * f] = [[x, y, 0.0] for x in (0.07, 0.11, 0.15, 0.18)]
    kp = np.tile(kp + [0.0, 0.0, 0.16], (n, 1, 1)).astype(np.float32)
    return SimpleNamespace(fps=30.0, has_object=True, num_frames=n, object_vertices=box.vertices.astype(np.float32),
                           object_faces=box.faces.astype(np.int32), hand_keypoints=kp, hand_points=None,
                           object_pos=np.tile([0.1, 0.0, 0.05], (n, 1)).astype(np.float32),
                           object_quat=np.tile(quat, (n, 1)).astype(np.float32), source="test", path="test")


def grasp_ctrl(n=N):
    """Lower the palm onto the box and curl the fingers: a rollout with contact."""
    c = np.zeros((n, 15))
    c[:, 2] = 0.16 - 0.006 * np.arange(n)
    c[:, 0] = 0.02
    c[:, 6:] = 0.8 * np.minimum(1.0, np.arange(n) / 10)[:, None]
    return c


def exported_sim(hand, demo, q0, out_dir):
    sim = mt.build_target_sim(hand, demo, sim="mujoco", q0=q0)
    mt.use_exported_model(sim, sim.export_scene(str(out_dir)))
    return sim


def test_rollout_export_replays_exactly(hand, tmp_path):
    demo, ctrl = box_demo(), grasp_ctrl()
    sim = exported_sim(hand, demo, ctrl[0], tmp_path)
    traj = mt.run_rollout(sim, "open-loop", ctrl)
    assert traj.step_ctrl.shape == ((N - 1) * sim.steps_per_frame, sim.nu)
    assert traj.step_qpos.shape == ((N - 1) * sim.steps_per_frame + 1, sim.model.nq)
    assert traj.penetration_mm.max() >= 0 and len(traj.object_pos) == N
    path = mt.write_rollout(str(tmp_path), sim, traj, "demo.npz")
    r = np.load(path)
    assert set(r.files) == {"ctrl", "qpos0", "qvel0", "qpos", "timestep", "steps_per_frame", "object_qpos_adr", "demo"}
    assert int(r["object_qpos_adr"]) == sim.object_qpos_adr and str(r["demo"]) == "demo.npz"
    # the hand moved and touched the box: the replay check is not vacuous
    assert np.abs(r["qpos"][-1] - r["qpos"][0]).max() > 0.05
    assert mt.replay_error(str(tmp_path)) <= 1e-6
    # a changed control is caught
    bad = dict(r)
    bad["ctrl"] = r["ctrl"].copy()
    bad["ctrl"][len(bad["ctrl"]) // 2, 2] += 0.01
    np.savez(path, **bad)
    assert mt.replay_error(str(tmp_path)) > 1e-6


def test_own_stepping_equals_step_frame(hand, tmp_path):
    """run_rollout steps MuJoCo itself (to record every physics step); it must do exactly what step_frame does."""
    demo, ctrl = box_demo(), grasp_ctrl()
    sim = exported_sim(hand, demo, ctrl[0], tmp_path)
    traj = mt.run_rollout(sim, "open-loop", ctrl)
    sim.reset()
    for k in range(1, N):
        sim.step_frame(ctrl[k])
    np.testing.assert_allclose(sim.data.qpos, traj.step_qpos[-1], atol=1e-12)
    p, q = sim.object_pose()
    np.testing.assert_allclose(p, traj.object_pos[-1], atol=1e-12)


def test_sampling_planner_reads_but_never_writes_the_evaluated_state(hand, tmp_path):
    demo, ctrl = box_demo(), grasp_ctrl()
    sim = exported_sim(hand, demo, ctrl[0], tmp_path)
    args = mt.Args(transfer="x", samples=8, iterations=1, horizon=3, threads=2)
    planner = mt.SamplingPlanner(sim, ctrl, mt.Reference.from_demo(demo, hand, 0.015), hand, args)
    for k in range(1, 4):
        sim.step_frame(ctrl[k])
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    before = np.empty(mujoco.mj_stateSize(sim.model, spec))
    mujoco.mj_getState(sim.model, sim.data, before, spec)
    u = planner(3, sim)
    after = np.empty_like(before)
    mujoco.mj_getState(sim.model, sim.data, after, spec)
    np.testing.assert_array_equal(before, after)
    lo, hi = mt.actuator_limits(sim.model)
    assert u.shape == (sim.nu,) and np.all(u >= lo) and np.all(u <= hi)


def test_sampling_mpc_corrects_what_open_loop_cannot(hand, tmp_path):
    """The nominal controls hold the palm still, the reference keypoints are 4 cm to the side: closed-loop sampling
    must move the hand toward them (open-loop replay cannot)."""
    n = 16
    demo, ctrl = box_demo(n), np.tile(grasp_ctrl()[0], (n, 1))
    sim = exported_sim(hand, demo, ctrl[0], tmp_path)
    ref = mt.Reference.from_demo(demo, hand, 0.015)
    ref.keypoints = np.asarray(sim.keypoints())[None].repeat(n, 0) + [0.0, 0.04, 0.0]
    args = mt.Args(transfer="x", samples=16, iterations=1, horizon=3, threads=2, w_object=0.0, w_keypoint=1.0,
                   w_nominal=0.0, w_smooth=0.0, noise_root_pos=0.01)
    err = {}
    for p in ("open-loop", "sampling"):
        planner = mt.SamplingPlanner(sim, ctrl, ref, hand, args) if p == "sampling" else None
        traj = mt.run_rollout(sim, p, ctrl, planner)
        err[p] = np.linalg.norm(traj.keypoints[-1] - ref.keypoints[-1], axis=-1).mean()
    assert err["open-loop"] > 0.035
    assert err["sampling"] < 0.5 * err["open-loop"]


def transfer_dict(hand, demo, ctrl):
    """A transfer.pt in the CONTRACT's layout from given controls (a stand-in for quasisim_transfer's stage 2)."""
    arrays = {k: torch.as_tensor(np.asarray(getattr(demo, k))) for k in
              ("hand_keypoints", "object_pos", "object_quat", "object_vertices", "object_faces")}
    body, local = qt.sample_surface_points(hand, 200)
    return {"kind": "transfer", "version": 1, "args": {}, "demo_path": "test", "demo": arrays, "hand": hand.name,
            "hand_params": {}, "fps": 30.0, "robot_qpos": torch.as_tensor(ctrl), "ctrl": torch.as_tensor(ctrl),
            "S": {"mass": torch.tensor(0.2), "inertia_diag": torch.full((3,), 1e-4), "lin_damping": torch.tensor(1e-3),
                  "ang_damping": torch.tensor(1e-5)},
            "curriculum": qt.curriculum_rows("table4"), "hand_point_body": torch.as_tensor(body),
            "hand_point_local": torch.as_tensor(local)}


def make_transfer(path, hand, demo, ctrl):
    torch.save(transfer_dict(hand, demo, ctrl), path)


@pytest.mark.parametrize("model", ["base", "base-soften"])
def test_gradient_mpc_moves_toward_the_reference(hand, tmp_path, model):
    """Gradient MPC through the base quasi simulator, from the target's actual state: with the reference keypoints
    2 cm to the side of a hand whose nominal plan holds still, the executed targets move the hand toward them, and
    the planner never writes the evaluated simulation's state."""
    n = 4
    demo, ctrl = box_demo(n), np.tile(grasp_ctrl()[0], (n, 1))
    sim = exported_sim(hand, demo, ctrl[0], tmp_path)
    ref = mt.Reference.from_demo(demo, hand, 0.015)
    ref.keypoints = np.asarray(sim.keypoints())[None].repeat(n, 0) + [0.0, 0.02, 0.0]
    args = mt.Args(transfer="x", planner="gradient", model=model, grad_horizon=2, grad_steps=5, grad_lr=2e-3,
                   w_object=0.0, w_nominal=0.0, w_smooth=0.0, mpc_points=64, soften_samples=2)
    qm = mt.quasi_model(args, transfer_dict(hand, demo, ctrl), hand, demo, sim)
    assert len(qm.point_body) == 64 and (qm.soften > 0) == (model == "base-soften")
    planner = mt.GradientPlanner(qm, hand, ctrl, ref, args, (demo.object_pos, demo.object_quat))
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    before = np.empty(mujoco.mj_stateSize(sim.model, spec))
    mujoco.mj_getState(sim.model, sim.data, before, spec)
    u = planner(0, sim)
    after = np.empty_like(before)
    mujoco.mj_getState(sim.model, sim.data, after, spec)
    np.testing.assert_array_equal(before, after)
    assert u.shape == (sim.nu,) and np.isfinite(u).all()
    assert u[1] - ctrl[1, 1] > 0.005  # root_y target moved toward +y by most of Adam's 5 x 2e-3 steps
    if model == "base":
        traj = mt.run_rollout(sim, "gradient", ctrl, planner)
        err = np.linalg.norm(traj.keypoints[-1] - ref.keypoints[-1], axis=-1).mean()
        assert err < 0.5 * 0.02


def test_cli_end_to_end(hand, tmp_path, monkeypatch):
    demo, ctrl = box_demo(), grasp_ctrl()
    make_transfer(tmp_path / "transfer.pt", hand, demo, ctrl)
    monkeypatch.chdir(tmp_path)
    out = mt.main(mt.Args(transfer="transfer.pt", planner="sampling", run_name="t", samples=8, iterations=1,
                          horizon=3, threads=2, video=False))
    res = tmp_path / "runs" / "t" / "result"
    for f in ("scene.xml", "rollout.npz", "demo.npz", "metrics.json", "errors.png", "frames.npz"):
        assert (res / f).is_file(), f
    for k in ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "cd_mm", "success_s1", "success_s2", "success_s3",
              "penetration_max_mm", "penetration_mean_mm", "wall_s"):
        assert k in out and np.isfinite(out[k]), k
    assert out["replay_max_abs_err"] <= 1e-6
    assert "open_loop" in out and "improvement_vs_open_loop" in out
    line = (tmp_path / "runs" / "t" / "mpc_track.json").read_text().strip()
    assert json.loads(line)["rot_err_deg"] == pytest.approx(out["rot_err_deg"])
    args_json = json.loads((tmp_path / "runs" / "t" / "args.json").read_text())
    assert list(args_json) == sorted(args_json)
    check = subprocess.run([sys.executable, str(ROOT / "mpc_track.py"), "--check-replay", str(res)],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    assert json.loads(check.stdout.strip().splitlines()[-1])["replay_ok"] is True


def test_bad_input_exits_2_and_names_the_file(tmp_path, monkeypatch):
    p = subprocess.run([sys.executable, str(ROOT / "mpc_track.py"), "--transfer", "missing.pt", "--run-name", "x"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and "missing.pt" in p.stderr, p.stderr
    monkeypatch.chdir(tmp_path)
    torch.save({"kind": "residual", "version": 1}, tmp_path / "wrong.pt")
    with pytest.raises(qt.InputError, match="wrong.pt"):
        mt.main(mt.Args(transfer="wrong.pt", run_name="x"))
    make_transfer(tmp_path / "transfer.pt", qt.load_hand("eyesight"), box_demo(), grasp_ctrl())
    with pytest.raises(qt.InputError, match="needs --residual"):
        mt.main(mt.Args(transfer="transfer.pt", planner="gradient", run_name="x"))
    with pytest.raises(qt.InputError, match="lift its object"):  # the box is never lifted: nothing to grasp for
        mt.main(mt.Args(transfer="transfer.pt", grasp="synthesize", run_name="x"))
    assert not (tmp_path / "runs").exists()


def test_gradient_mpc_through_residual_stage_and_pybullet(hand, tmp_path, monkeypatch):
    """The whole downstream chain on a tiny clip: residual_train.py's residual.pt feeds the gradient planner
    (corrected quasi simulator + control transformation), evaluated in PyBullet."""
    import residual_train as rt

    demo, ctrl = box_demo(), grasp_ctrl()
    make_transfer(tmp_path / "transfer.pt", hand, demo, ctrl)
    monkeypatch.chdir(tmp_path)
    rt.main(rt.Args(transfer="transfer.pt", sim="pybullet", run_name="r", iterations=1, rollouts_per_iter=2,
                    fit_steps=2, ct_steps=2, ctrl_steps=1, eval_rollouts=1, eval_length=5))
    out = mt.main(mt.Args(transfer="transfer.pt", residual="runs/r/residual.pt", sim="pybullet", planner="gradient",
                          run_name="g", grad_horizon=2, grad_steps=2, mpc_points=64, video=False))
    assert out["sim"] == "pybullet" and out["model"] == "residual" and np.isfinite(out["rot_err_deg"])
    assert out["stage_wall_s"]["residual"] > 0 and "open_loop" in out
    frames = np.load(tmp_path / "runs" / "g" / "result" / "frames.npz")
    assert frames["ctrl"].shape == (N - 1, 15) and np.isfinite(frames["ctrl"]).all()
    # the closed loop acted: its targets differ from the residual stage's open-loop ones
    residual_ctrl = torch.load("runs/r/residual.pt", weights_only=True)["ctrl"].numpy()
    assert np.abs(frames["ctrl"] - residual_ctrl[1:]).max() > 1e-6
    # with no gradient step it executes the plan's own targets: the open-loop replay
    out0 = mt.main(mt.Args(transfer="transfer.pt", residual="runs/r/residual.pt", sim="pybullet", planner="gradient",
                           run_name="g0", grad_horizon=2, grad_steps=0, mpc_points=64, video=False))
    frames0 = np.load(tmp_path / "runs" / "g0" / "result" / "frames.npz")
    np.testing.assert_allclose(frames0["ctrl"], residual_ctrl[1:], rtol=0, atol=1e-4)
    assert out0["trans_err_cm"] == pytest.approx(out0["open_loop"]["trans_err_cm"])
    # a residual.pt fitted to another simulator is refused
    with pytest.raises(qt.InputError, match="pybullet"):
        mt.main(mt.Args(transfer="transfer.pt", residual="runs/r/residual.pt", sim="mujoco", run_name="x"))


def test_aggregate_groups_clips_into_means_and_success_rates(tmp_path):
    """sweeps/aggregate.py: one row per run, seeds of a clip averaged first (with their spread), group means over
    clips, success = fraction of clips, JSON last line."""
    rows = [("bench__a__shadow__mujoco__sampling", "x.pkl", 10.0, 1.0, 1), ("bench__b__shadow__mujoco__sampling",
            "synthetic:lift:box", 20.0, 3.0, 0), ("bench__c__shadow__mujoco__sampling", "y.pkl", 30.0, 5.0, 0),
            ("bench__a__shadow__mujoco__sampling__seed1", "x.pkl", 14.0, 3.0, 0),
            ("bench__a__shadow__tseed1__mujoco__sampling", "x.pkl", 18.0, 2.0, 1)]
    for run, demo, rot, trans, s3 in rows:
        (tmp_path / run).mkdir()
        out = {"rot_err_deg": rot, "trans_err_cm": trans, "mpjpe_mm": 1.0, "cd_mm": 1.0, "success_s1": 0.0,
               "success_s2": 0.0, "success_s3": float(s3), "penetration_max_mm": 1.0, "penetration_mean_mm": 0.5,
               "wall_s": 9.0, "planner": "sampling", "model": "-", "sim": "mujoco", "hand": "shadow", "demo": demo,
               "stage_wall_s": {"transfer": 100.0, "sampling": 8.0}, "replay_max_abs_err": 0.0}
        (tmp_path / run / "mpc_track.json").write_text("progress\n" + json.dumps(out) + "\n")
    p = subprocess.run([sys.executable, str(ROOT / "sweeps" / "aggregate.py"), "--runs", str(tmp_path / "bench__*"),
                        "--out", str(tmp_path / "summary")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    last = json.loads(p.stdout.strip().splitlines()[-1])
    assert last["clips"] == 3 and last["runs"] == 5
    groups = {g["set"]: g for g in last["groups"]}
    assert groups["real"]["clips"] == 2 and groups["real"]["runs"] == 4
    # clip a: the mean of its three runs (two MPC seeds of transfer seed 0, one of transfer seed 1)
    assert groups["real"]["rot_err_deg"] == pytest.approx((14.0 + 30.0) / 2)
    assert groups["real"]["rot_err_deg_seed_std"] == pytest.approx(np.std([10.0, 14.0, 18.0]))
    assert groups["real"]["success_s3"] == pytest.approx(1 / 3) and groups["synthetic"]["trans_err_cm"] == 3.0
    assert "rot_err_deg_seed_std" not in groups["synthetic"]
    assert groups["real"]["wall_s_transfer"] == 100.0
    md = (tmp_path / "summary.md").read_text()
    assert md.count("| a | shadow__mujoco__sampling |") == 1 and (tmp_path / "summary.png").is_file()


def test_grasp_synthesis_replaces_the_plan_and_is_reported(hand, tmp_path, monkeypatch):
    """--grasp synthesize plans the grasp in the target scene (the candidates replayed, the best tracked) and says so;
    --grasp auto replans where the transferred plan does not lift what the demo lifts, and not where nothing is
    lifted."""
    n = 20
    demo = box_demo(n)
    lift = np.clip((np.arange(n) - 12) / 8, 0, 1)
    demo.object_pos = (demo.object_pos + np.outer(lift, [0.0, 0.0, 0.08])).astype(np.float32)
    R = qt.quat_to_mat_np(demo.object_quat[0])
    for k, side in ((4, [0.0, -0.03, 0.0]), (8, [0.01, 0.03, 0.0]), (12, [-0.01, 0.03, 0.0])):  # thumb vs two fingers
        demo.hand_keypoints[:, k] = demo.object_pos + R @ side
    make_transfer(tmp_path / "transfer.pt", hand, demo, grasp_ctrl(n))
    monkeypatch.chdir(tmp_path)
    common = dict(transfer="transfer.pt", planner="open-loop", video=False, grasp_press=(0.01,),
                  grasp_opposition=(0.3,), grasp_start_raise=(0.03,))
    out = mt.main(mt.Args(run_name="s", grasp="synthesize", **common))
    assert out["grasp"] == "synthesized" and len(out["grasp_info"]["candidates"]) == 4
    info = out["grasp_info"]
    assert info["grasp_frame"] == mt.rt.demo_lift_frame(demo) - 1 and "kp_tip_thumb" in info["sites"]
    # the MPC is asked to hold the object only where the grasp's replay carried it
    carried = info["rise_cm"] >= 0.15 * info["demo_rise_cm"]
    assert info["hold_from"] == (info["grasp_frame"] if carried else None)
    assert out["replay_max_abs_err"] <= 1e-6
    # the evaluated simulation starts the hand where the chosen candidate's replay did, so it replays it (measured to
    # 5e-6 cm: it runs the scene exported to scene.xml, the search the scene compiled in memory)
    obj_z = np.load("runs/s/result/frames.npz")["object_pos"][:, 2]
    assert 100 * (obj_z - obj_z[0]).max() == pytest.approx(info["rise_cm"], abs=1e-3)
    info = mt.main(mt.Args(run_name="a", grasp="auto", **common))["grasp_info"]  # the palm never lifts the box
    assert info["transferred_rise_cm"] < 0.15 * info["demo_rise_cm"] and "candidates" in info
    still = box_demo(n)
    make_transfer(tmp_path / "still.pt", hand, still, grasp_ctrl(n))
    out = mt.main(mt.Args(**dict(common, transfer="still.pt", run_name="b", grasp="auto")))
    assert out["grasp"] == "demo" and "grasp_info" not in out  # nothing is lifted: nothing to replan


def test_the_hold_term_prices_slip_in_the_objects_frame():
    """A hand that moves rigidly with the object pays nothing for holding it, wherever the object goes; one that
    slides 1 cm over it pays w_hold per frame from the hold frame on, and nothing before."""
    rng = np.random.default_rng(0)
    T, K = 6, 5
    pos = rng.normal(0.0, 0.1, (T, 3))
    quat = rng.normal(size=(T, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    local = rng.normal(0.0, 0.05, (K, 3))
    held = np.einsum("kj,tij->tki", local, qt.quat_to_mat_np(quat)) + pos[:, None]
    ref = mt.Reference(pos, quat, held, np.arange(K), np.zeros((T, K), bool), None, hold_from=2, hold_local=local)
    frames = np.arange(T)[None]
    args = mt.Args(w_hold=0.7)
    free = mt.tracking_cost(replace(ref, hold_from=None), frames, pos[None], quat[None], held[None], args)
    assert mt.tracking_cost(ref, frames, pos[None], quat[None], held[None], args) == pytest.approx(free, abs=1e-9)
    slid = held + np.einsum("j,tij->ti", [0.01, 0.0, 0.0], qt.quat_to_mat_np(quat))[:, None]
    extra = mt.tracking_cost(ref, frames, pos[None], quat[None], slid[None], args) - mt.tracking_cost(
        replace(ref, hold_from=None), frames, pos[None], quat[None], slid[None], args)
    assert extra == pytest.approx(0.7 * (T - 2), rel=1e-9)
