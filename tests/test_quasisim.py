"""The quasi-physical simulator: SDF, gradients, physics sanity, identification (issue 4)."""

import math

import numpy as np
import pytest
import torch
import trimesh

import quasisim_transfer as qt

torch.set_num_threads(1)

BOX = 0.06  # edge [m] of the test box
STIFF = qt.curriculum_rows("table4")[-1]


def box_sim(substeps=2, table=True, **kw):
    box = trimesh.creation.box((BOX, BOX, BOX))
    return qt.QuasiSim(box.vertices, box.faces, fps=30, substeps=substeps, table_z=0.0 if table else None, **kw)


def rest_pose(sim):
    """Box resting on the table: its lowest hull point at z=0 (plus the static sag is left to the sim)."""
    return torch.tensor([0.0, 0.0, BOX / 2], dtype=torch.float64), torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)


def far_hand(T):
    return torch.full((T, 1, 3), 1.0, dtype=torch.float64)


def squeeze_hand(T, lift=0.05, depth=0.005):
    """Two fingertip pads (3x3 points, 1 cm square) pressing opposite faces of the box `depth` deep, holding still for
    T/4 frames (the grasp settles), then rising by `lift`. (Two single points would let the box spin about them.)"""
    g = torch.linspace(-0.005, 0.005, 3, dtype=torch.float64)
    yz = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    x = BOX / 2 - depth
    pad = torch.cat([torch.full((9, 1), x, dtype=torch.float64), yz[:, :1], yz[:, 1:] + BOX / 2], 1)
    pts = torch.cat([pad, pad * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)])
    up = torch.zeros(T, 1, 3, dtype=torch.float64)
    up[T // 4:, 0, 2] = torch.linspace(0, lift, T - T // 4)
    return pts[None] + up


def test_S_log_restores_the_parameters_exactly():
    """S_log / set_S_log (what a resumed transfer restores) give back the very parameters; S() and set_S do not
    where identification left the principal moments outside the triangle inequality (S() clamps the largest; DexMV
    Shadow's final row: 42.3 deg whole, 45.9 resumed that way)."""
    sim, other = box_sim(), box_sim()
    with torch.no_grad():
        sim.log_inertia.copy_(torch.tensor([3.4e-4, 4.2e-4, 11.2e-4], dtype=torch.float64).log())
    other.set_S_log(sim.S_log())
    assert all(torch.equal(p, q) for p, q in zip(other.S_parameters(), sim.S_parameters(), strict=True))
    other.set_S(sim.S())
    assert not torch.equal(other.log_inertia, sim.log_inertia)


def test_sdf_sphere_matches_analytic():
    s = trimesh.creation.icosphere(4, radius=0.05)
    sim = qt.QuasiSim(s.vertices, s.faces, fps=30)
    p = torch.tensor(np.random.default_rng(0).uniform(-0.075, 0.075, (2000, 3)))
    d, n = sim.sdf_lookup(p)
    ref = p.norm(dim=1) - 0.05
    assert (d - ref).abs().mean() < 6e-4  # icosphere facets are ~0.2 mm inside the sphere
    assert (d - ref).abs().max() < 3e-3
    ok = p.norm(dim=1) > 0.01
    assert ((n * p / p.norm(dim=1, keepdim=True)).sum(1)[ok] > 0.98).all()
    far = torch.tensor([[0.5, 0.0, 0.0]], dtype=torch.float64)  # beyond the grid: distance still grows
    assert abs(sim.sdf_lookup(far)[0].item() - 0.45) < 0.01


def test_sdf_sign_survives_a_hole():
    """A box with one face missing (not watertight): inside stays inside (winding numbers), outside outside."""
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    keep = box.face_normals[:, 2] < 0.5  # drop the top face's two triangles
    sdf = qt.build_object_sdf(box.vertices, box.faces[keep], spacing=0.005)
    vals, lo, h = sdf["values"], sdf["origin"], sdf["spacing"]

    def at(p):
        i = np.round((np.asarray(p) - lo) / h).astype(int)
        return vals[tuple(i)]

    assert at([0, 0, 0]) < -0.04
    assert at([0, 0, -0.03]) < -0.015
    assert at([0.08, 0, 0]) > 0.025
    assert at([0, 0, -0.08]) > 0.025


def test_sdf_lookup_gradcheck():
    sim = box_sim()
    p = torch.tensor(np.random.default_rng(1).uniform(-0.05, 0.05, (12, 3)), requires_grad=True)
    p.data[0] = torch.tensor([0.2, 0.0111, -0.0133])  # one beyond the grid (off the cell faces: FD straddles no kink)
    assert torch.autograd.gradcheck(lambda x: sim.sdf_lookup(x), (p,), eps=1e-6, atol=1e-5)


def test_free_fall_matches_analytic():
    sim = box_sim(substeps=4, table=False)
    sim.set_S(dict(mass=0.3, inertia_diag=[1e-4] * 3, lin_damping=1e-12, ang_damping=1e-12))
    T = 31
    out = sim.rollout(far_hand(T), STIFF, [0, 0, 1.0], [1, 0, 0, 0], vel0=[0.1, 0, 0.5])
    t = torch.arange(T, dtype=torch.float64) / 30
    z = 1.0 + 0.5 * t - 0.5 * 9.81 * t**2
    n = t * 30 * 4
    dt = 1 / 120  # semi-implicit Euler's exact discrete answer, and its O(dt) distance to the analytic one
    z_discrete = 1.0 + 0.5 * t - 9.81 * dt**2 * n * (n + 1) / 2
    assert torch.allclose(out["pos"][:, 2], z_discrete, atol=1e-9)
    assert (out["pos"][:, 2] - z).abs().max() <= 9.81 * dt * 1.0 / 2 + 1e-9
    assert torch.allclose(out["pos"][:, 0], 0.1 * t, atol=1e-9)
    assert torch.allclose(out["quat"], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(T, 4))


def test_resting_object_stays_put():
    sim = box_sim()
    pos, quat = rest_pose(sim)
    out = sim.rollout(far_hand(61), STIFF, pos, quat)
    drift = (out["pos"] - pos).norm(dim=1)
    assert drift.max() < 1e-3
    assert qt.quat_to_mat(out["quat"][-1])[2, 2] > math.cos(math.radians(0.5))


@pytest.mark.parametrize("mu, lifted", [(1.0, True), (0.01, False)])
def test_squeeze_lifts_with_friction_and_slips_without(mu, lifted):
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = squeeze_hand(40)
    row = dict(STIFF, mu=mu)
    # the pads are 18 of a 1,000-point hand: each point carries 1/1000 of the whole-hand stiffness (squeeze ~4 N;
    # friction 4 mu N against a weight of 0.85 N)
    rise = sim.rollout(hand, row, pos, quat, cull=False, share=1000)["pos"][-1, 2] - pos[2]
    if lifted:
        assert rise > 0.9 * 0.05
    else:
        assert rise < 0.2 * 0.05


def test_contact_skin_makes_a_wall_thinner_than_the_grid_solid():
    """A 1 mm plate on the 4 mm grid: every node is outside it, so trilinear interpolation reads > 0 even in its middle
    plane and, at d_c = 0, a pad under it holds nothing; with a 3 mm skin the plate is solid and rests on the pad."""
    plate = trimesh.creation.box((0.06, 0.06, 0.001))
    bare = qt.QuasiSim(plate.vertices, plate.faces, fps=30, substeps=4)
    skinned = qt.QuasiSim(plate.vertices, plate.faces, fps=30, substeps=4, contact_skin=0.003)
    g = torch.linspace(-0.02, 0.02, 9, dtype=torch.float64)
    xy = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    mid = torch.cat([xy, torch.zeros(len(xy), 1, dtype=torch.float64)], 1)
    assert (bare.sdf_lookup(mid)[0] > 0).all()
    assert (skinned.sdf_lookup(mid)[0] < 0).all()
    off = mid + torch.tensor([0.0, 0.0, 0.02], dtype=torch.float64)
    assert torch.allclose(skinned.sdf_lookup(off)[0], bare.sdf_lookup(off)[0] - 0.003)
    T = 16
    pad = (mid - torch.tensor([0.0, 0.0, 0.002], dtype=torch.float64))[None].expand(T, -1, -1)
    for sim, held in ((bare, False), (skinned, True)):
        sim.set_S(dict(mass=0.05, inertia_diag=[2e-5, 2e-5, 4e-5], lin_damping=1e-3, ang_damping=1e-5))
        z = sim.rollout(pad, STIFF, [0, 0, 0], [1, 0, 0, 0], cull=False, share=1000)["pos"][-1, 2]  # a hand's pad
        assert (abs(z) < 0.005) if held else (z < -0.05)


def test_stiffest_stage_does_not_gain_energy():
    sim = box_sim()
    pos, quat = rest_pose(sim)
    tilt = torch.tensor([math.cos(0.2), math.sin(0.2), 0.0, 0.0], dtype=torch.float64)
    T = 60
    sim_state = sim.init_state(pos + torch.tensor([0, 0, 0.05], dtype=torch.float64), tilt, num_points=1)
    zero = torch.zeros((), dtype=torch.float64)
    S = dict(sim.S(), lin_damping=zero, ang_damping=zero)
    params = sim._point_params(STIFF, 1, 1)
    hand = torch.ones(1, 3, dtype=torch.float64)
    m, inertia = S["mass"].item(), S["inertia_diag"].detach()

    def energy(s):
        R = qt.quat_to_mat(s["q"])
        w_body = R.T @ s["vw"][3:]
        return 0.5 * m * s["vw"][:3].square().sum() + 0.5 * (inertia * w_body**2).sum() + m * 9.81 * s["x"][2]

    e0 = energy(sim_state).item()
    with torch.no_grad():
        for _ in range(T):
            sim_state = sim.step(sim_state, hand, hand, params, S)
            assert energy(sim_state).item() <= e0 + 1e-6
    assert sim_state["vw"].norm() < 0.05  # it came to rest on the table


def push_scene(sim, T=30):
    """A soft-contact finger of 20 points pushing the box off-centre along +x: it slides and turns."""
    rng = np.random.default_rng(2)
    blob = torch.tensor(rng.normal(scale=0.004, size=(20, 3)) + [-BOX / 2 - 0.004, 0.015, BOX / 2])
    path = torch.zeros(T, 1, 3, dtype=torch.float64)
    path[:, 0, 0] = torch.linspace(0, 0.04, T)
    return blob[None] + path


SOFT = dict(alpha=0.0, d_c=0.01, k_n=2e3, k_d=20.0, k_f=1e4, mu=0.5)


def test_rollout_gradients_match_finite_differences():
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = push_scene(sim, T=12)
    ctrl = torch.zeros(12, 1, 3, dtype=torch.float64, requires_grad=True)  # a per-frame offset of the finger
    w = torch.tensor(np.random.default_rng(3).normal(size=7))

    def loss():
        out = sim.rollout(hand + ctrl, SOFT, pos, quat)
        return (torch.cat([out["pos"][-1], out["quat"][-1]]) * w).sum() + out["pos"][6:, 0].sum()

    loss().backward()
    g_ctrl, g_S = ctrl.grad.clone(), [p.grad.clone() for p in sim.S_parameters()]
    assert g_ctrl.abs().max() > 1e-3 and g_S[0].abs() > 1e-6  # the scene really couples controls, mass and motion
    eps = 1e-6
    with torch.no_grad():
        for t, k in [(3, 0), (5, 1), (8, 2), (10, 0)]:
            ctrl[t, 0, k] += eps
            lp = loss().item()
            ctrl[t, 0, k] -= 2 * eps
            lm = loss().item()
            ctrl[t, 0, k] += eps
            assert (lp - lm) / (2 * eps) == pytest.approx(g_ctrl[t, 0, k].item(), rel=2e-3, abs=1e-6)
        for p, g in zip(sim.S_parameters(), g_S, strict=True):
            idx = (0,) * p.dim()
            p[idx] += eps
            lp = loss().item()
            p[idx] -= 2 * eps
            lm = loss().item()
            p[idx] += eps
            assert (lp - lm) / (2 * eps) == pytest.approx(g[idx].item(), rel=2e-3, abs=1e-7)


def test_culling_changes_nothing():
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = push_scene(sim, T=10)
    far = torch.full((10, 30, 3), 0.5, dtype=torch.float64)
    pts = torch.cat([hand, far], 1).requires_grad_(True)
    a = sim.rollout(pts, SOFT, pos, quat, cull=True)
    b = sim.rollout(pts, SOFT, pos, quat, cull=False)
    assert torch.allclose(a["pos"], b["pos"], atol=1e-12) and torch.allclose(a["quat"], b["quat"], atol=1e-12)
    ga = torch.autograd.grad(a["pos"].sum(), pts)[0]
    gb = torch.autograd.grad(b["pos"].sum(), pts)[0]
    assert torch.allclose(ga, gb, atol=1e-10)


def test_min_sdf_bounds_the_distance_from_below():
    """Culling keeps every point whose min_sdf is within reach, so min_sdf must never exceed the simulator's own
    distance, per point the smallest over the steps (frame t+1's point against the object at frame t), for any batch
    shape."""
    sim = box_sim()
    rng = np.random.default_rng(3)
    B, T, P = 2, 5, 200
    pts = torch.tensor(rng.uniform(-0.08, 0.08, (B, T, P, 3)))
    pos = torch.tensor(rng.normal(scale=0.01, size=(B, T, 3)))
    quat = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(B, T, 4))), dim=-1)
    bound = sim.min_sdf(pts, pos, quat)
    assert bound.shape == (B, P)
    d, _ = sim.sdf_lookup(sim.object_frame(pts[:, 1:], pos[:, :-1], quat[:, :-1]).reshape(-1, 3))
    exact = d.reshape(B, T - 1, P).amin(1)
    assert (bound <= exact + 1e-12).all()
    assert (exact - bound).max() < 2 * sim.sdf["spacing"]  # a bound, not a guess: within two voxels
    assert torch.equal(sim.min_sdf(pts[1], pos[1], quat[1]), bound[1])


def test_batched_rollout_is_its_members_alone():
    """B rollouts stepped together (culled along a guess, ragged lengths, a batched wrench hook) give each member's
    own rollout, gradients too; a member's frames after its length repeat its last pose."""
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = push_scene(sim, T=10)
    far = torch.full((10, 30, 3), 0.5, dtype=torch.float64)
    pts = torch.stack([torch.cat([hand, far], 1), torch.cat([hand + 0.004, far], 1),
                       torch.cat([hand.flip(0), far], 1)]).requires_grad_(True)
    pos0 = torch.stack([pos, pos + torch.tensor([0.002, 0.0, 0.0], dtype=torch.float64), pos])
    quat0 = quat.expand(3, 4)
    w = torch.tensor(np.random.default_rng(5).normal(scale=0.2, size=(3, 9, 6)))

    def hook(members):
        return lambda t, state, idx: w[[members[i] for i in idx], t] * state["q"].norm(dim=-1, keepdim=True)

    lengths = [10, 6, 8]
    with torch.no_grad():
        guess = sim.rollout(pts, SOFT, pos0, quat0, cull=False, lengths=lengths)
    assert (guess["pos"][1, 6:] == guess["pos"][1, 5]).all()
    both = sim.rollout(pts, SOFT, pos0, quat0, wrench_fn=hook([0, 1, 2]), lengths=lengths,
                       guess=(guess["pos"], guess["quat"]))
    assert all(n < 30 + len(hand[0]) for n in both["points_simulated"])  # the far points were culled
    grads = torch.autograd.grad(both["pos"].sum(), pts)[0]
    for b, n in enumerate(lengths):
        alone = sim.rollout(pts[b, :n], SOFT, pos0[b], quat0[b], cull=False, wrench_fn=hook([b]))
        assert torch.allclose(both["pos"][b, :n], alone["pos"], atol=1e-12)
        assert torch.allclose(both["quat"][b, :n], alone["quat"], atol=1e-12)
        g = torch.autograd.grad(alone["pos"].sum() + (10 - n) * alone["pos"][-1].sum(), pts)[0]  # the padding
        assert torch.allclose(grads[b], g[b], atol=1e-9)


def test_wrench_fn_hook_equals_a_precomputed_wrench():
    """The per-frame hook (CorrectedSim's residual wrench) is the same force as the wrench argument, gradients too."""
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = push_scene(sim, T=8)
    w = torch.tensor(np.random.default_rng(4).normal(scale=0.3, size=(7, 6)), requires_grad=True)
    a = sim.rollout(hand, SOFT, pos, quat, wrench=w, cull=False)
    b = sim.rollout(hand, SOFT, pos, quat, cull=False,
                    wrench_fn=lambda t, state, members: w[t] * state["q"].norm(dim=-1, keepdim=True))
    plain = sim.rollout(hand, SOFT, pos, quat, cull=False)
    assert (a["pos"] - plain["pos"]).abs().max() > 1e-4  # the wrench matters
    assert torch.allclose(a["pos"], b["pos"], atol=1e-13) and torch.allclose(a["quat"], b["quat"], atol=1e-13)
    ga, gb = (torch.autograd.grad(o["pos"].sum() + o["quat"][-1, 1], w)[0] for o in (a, b))
    assert torch.allclose(ga, gb, atol=1e-10) and ga.abs().max() > 1e-3


def test_identification_recovers_known_S():
    torch.manual_seed(0)
    sim = box_sim()
    pos, quat = rest_pose(sim)
    hand = push_scene(sim, T=20)
    true = dict(mass=0.25, inertia_diag=[1.5e-4, 1.5e-4, 1.5e-4], lin_damping=1e-3, ang_damping=1e-5)
    sim.set_S(true)
    with torch.no_grad():
        ref = sim.rollout(hand, SOFT, pos, quat)
    assert (ref["pos"][-1, 0] - pos[0]) > 0.005 and qt.quat_to_mat(ref["quat"][-1])[0, 0] < 0.9999  # slid, turned
    sim.set_S(dict(true, mass=0.4, inertia_diag=[0.8e-4] * 3))
    info = qt.identify_S(sim, lambda: sim.rollout(hand, SOFT, pos, quat), ref["pos"], ref["quat"], iters=120, lr=0.05,
                         patience=15, tol=1e-3)
    S = {k: v.detach().numpy() for k, v in sim.S().items()}
    assert abs(S["mass"] / 0.25 - 1) < 0.1, (S, info)
    assert abs(S["inertia_diag"][2] / 1.5e-4 - 1) < 0.1, (S, info)  # the push turns it about z only


def test_S_is_always_a_rigid_body():
    sim = box_sim()
    physical = dict(mass=0.3, inertia_diag=[2e-4, 3e-4, 4e-4], lin_damping=1e-3, ang_damping=1e-5)
    sim.set_S(physical)
    assert np.allclose(sim.S()["inertia_diag"].detach().numpy(), physical["inertia_diag"], rtol=1e-12)
    sim.set_S(dict(physical, inertia_diag=[3.4e-4, 4.2e-4, 11.2e-4]))  # where a b5 identification ended
    inertia = sim.S()["inertia_diag"].detach().numpy()
    assert np.allclose(inertia, [3.4e-4, 4.2e-4, 7.6e-4], rtol=1e-12)
    assert (inertia <= inertia.sum() - inertia + 1e-15).all()


def test_curriculum_presets_and_overrides():
    t4, t5, none = (qt.curriculum_rows(n) for n in ("table4", "table5", "none"))
    assert len(t4) == 10 and len(t5) == 7 and none == t4[-1:]
    assert t4[0]["alpha"] == 0.1 and all(r["alpha"] == 0 for r in t4[1:])
    assert [r["d_c"] for r in t4] == sorted((r["d_c"] for r in t4), reverse=True)  # tightening, never loosening
    assert [r["k_n"] for r in t4] == sorted(r["k_n"] for r in t4)
    assert qt.curriculum_rows("table4", ((0.0, 0.0, 1e5, 1e2, 1e6, 0.5),))[0]["mu"] == 0.5
    with pytest.raises(qt.InputError, match="curriculum"):
        qt.curriculum_rows("table9")
    with pytest.raises(qt.InputError, match="row 0"):
        qt.curriculum_rows("table4", ((0.0, 0.0, -1.0, 1e2, 1e6, 0.5),))


def test_refined_curriculum_keeps_the_table_and_stiffens_by_at_most_the_factor():
    table = qt.curriculum_rows("table4")
    rows, names = qt.refine_curriculum(table, 1.5)
    assert [rows[names.index(f"curriculum_{i + 1:02d}")] for i in range(len(table))] == table
    assert names[-1] == "curriculum_10" and names.count("curriculum_08_5") == 1 and "curriculum_08_6" not in names
    assert not any(n.startswith("curriculum_01_") for n in names)  # the point-set row is not blended into the rest
    for a, b in zip(rows[1:-1], rows[2:], strict=True):
        assert b["k_n"] / a["k_n"] <= 1.5 + 1e-9 and b["k_f"] / a["k_f"] <= 1.5 + 1e-9 and b["d_c"] <= a["d_c"]
    assert qt.refine_curriculum(table, 0) == (table, [f"curriculum_{i + 1:02d}" for i in range(len(table))])


def test_optimise_keeps_the_iterate_its_best_loss_was_measured_at():
    """A first step that overshoots must not be what is kept: the best loss belongs to the starting point."""
    x = torch.tensor([1e-3], dtype=torch.float64, requires_grad=True)

    def closure():
        loss = x.square().sum()
        return loss, {}

    log = qt.optimise([dict(params=[x], lr=1.0)], closure, iters=10, patience=3, tol=1e-3, desc="overshoot")
    assert log["loss_best"] == pytest.approx(1e-6) and log["iters"] >= 2
    assert float(x.detach()) == pytest.approx(1e-3)


def test_knot_basis_interpolates_linearly_between_knots():
    B = qt.knot_basis(13, 5)  # knots at frames 0, 5, 10, 12
    assert B.shape == (13, 4) and torch.allclose(B.sum(1), torch.ones(13, dtype=B.dtype))
    knots_at = torch.tensor([0.0, 5.0, 10.0, 12.0], dtype=B.dtype)
    line = 0.3 + 0.7 * knots_at  # a line through the knots is reproduced at every frame
    assert torch.allclose(B @ line, 0.3 + 0.7 * torch.arange(13, dtype=B.dtype))
    assert torch.equal(qt.knot_basis(6, 1), torch.eye(6, dtype=B.dtype))


def test_transfer_run_writes_a_resumable_checkpoint(tmp_path, monkeypatch, data_dir):
    """The whole CLI on a tiny window (8 frames, 150 points, 1 control iteration and 3 identification steps a stage):
    transfer.pt with the CONTRACT's keys, loadable with weights_only; a second run resumes every stage instead of
    redoing it, and a run resumed from a middle stage (the later ones removed from stages.pt, as after an
    interruption) ends exactly where the whole run did (its identified S restored exactly,
    test_S_log_restores_the_parameters_exactly)."""
    import json
    import os
    import subprocess
    import sys

    monkeypatch.chdir(tmp_path)
    script = str(qt.__file__)
    cmd = [sys.executable, script, "--demo", str(data_dir / "dexmv_relocate_mustard"), "--frames", "60:68",
           "--hand", "eyesight", "--run-name", "t", "--curriculum", "table5", "--point-iters", "1", "--ctrl-iters", "1",
           "--s-iters", "3", "--num-points", "150", "--human-points", "150", "--no-video"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    line = json.loads(first.stdout.strip().splitlines()[-1])
    assert {"rot_err_deg", "trans_err_cm", "mpjpe_mm", "cd_mm", "wall_s", "stages"} <= set(line)
    # human, robot point set, table5's six articulated simulators and those --max-stiffening puts between them
    refined = qt.refine_curriculum(qt.curriculum_rows("table5"), qt.Args().max_stiffening)
    assert set(line["stages"]) == {"human", "robot_points", *refined[1][1:]}
    ck = torch.load(tmp_path / "runs/t/transfer.pt", weights_only=True)
    for key in ("kind", "version", "args", "demo_path", "demo_sha256", "demo", "hand", "hand_params", "fps",
                "robot_qpos", "ctrl", "object_pos", "object_quat", "S", "curriculum", "curriculum_log", "metrics",
                "wall_s", "hand_point_body", "hand_point_local"):
        assert key in ck, key
    assert ck["kind"] == "transfer" and ck["robot_qpos"].shape[0] == 8 and ck["object_quat"].shape == (8, 4)
    assert set(ck["S"]) == {"mass", "inertia_diag", "lin_damping", "ang_damping"}
    assert json.load(open(tmp_path / "runs/t/transfer.json")) == line
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "identify S" not in second.stderr  # every stage came from stages.pt
    assert json.loads(second.stdout.strip().splitlines()[-1])["stages"] == line["stages"]
    stages = torch.load(tmp_path / "runs/t/stages.pt", weights_only=True)
    keep = stages["done"][:stages["done"].index("curriculum_03") + 1]
    stages.update(done=keep, stage={k: stages["stage"][k] for k in keep},
                  log=[e for e in stages["log"] if e["stage"] in keep])
    torch.save(stages, tmp_path / "runs/t/stages.pt")
    third = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stderr[-2000:]
    assert "curriculum_04 identify S" in third.stderr and "curriculum_03 identify S" not in third.stderr
    assert json.loads(third.stdout.strip().splitlines()[-1])["stages"] == line["stages"]
    # sweeps/diagnose_curriculum.py replays a finished stage's controls: under its own row it reproduces the stage
    diag = subprocess.run([sys.executable, "-m", "sweeps.diagnose_curriculum", "--run", str(tmp_path / "runs/t"),
                           "--stage", "curriculum_03", "--rows", "0", "40000", "1e7", "--line-search",
                           "--steps", "1e-4"],
                          capture_output=True, text=True, timeout=600, cwd=os.path.dirname(script))
    assert diag.returncode == 0, diag.stderr[-2000:]
    out = json.loads(diag.stdout.strip().splitlines()[-1])
    for k in ("rot_err_deg", "trans_err_cm", "lost_frame"):
        assert out["replays"][0][k] == pytest.approx(line["stages"]["curriculum_03"][k], abs=1e-3), k
    assert len(out["replays"]) == 2 and [s["step"] for s in out["line_search"]] == [0.0, 1e-4]


def test_bad_input_exits_2(tmp_path, monkeypatch):
    import subprocess
    import sys

    monkeypatch.chdir(tmp_path)
    r = subprocess.run([sys.executable, str(qt.__file__), "--demo", "synthetic:lift:box", "--curriculum", "table9",
                        "--run-name", "bad"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "curriculum" in r.stderr
    r = subprocess.run([sys.executable, str(qt.__file__), "--demo", "synthetic:lift:box", "--max-stiffening", "0.5",
                        "--run-name", "bad"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "--max-stiffening" in r.stderr and not (tmp_path / "runs/bad/args.json").exists()


def test_stage_metrics_tell_when_and_why_the_object_is_lost():
    """lost_frame is the frame from which on the simulated object stays LOST_CM from the demo's; contact_points and
    grip_n count the hand points within d_c of the simulated object and their normal forces (k_n/P * depth each)."""
    demo = qt.synthetic_demo("lift", "box")
    prob = qt.TransferProblem(qt.Args(demo="synthetic:lift:box"), demo)
    hand = qt.load_hand("shadow")
    fk = qt.TorchFK(hand)
    T, f64 = demo.num_frames, torch.float64
    q = torch.zeros(T, len(hand.joint_names), dtype=f64)
    row = qt.curriculum_rows("table4")[-1]
    followed = dict(pos=prob.ref_pos, quat=prob.ref_quat)
    left = dict(pos=prob.ref_pos[:1].expand(T, 3), quat=prob.ref_quat[:1].expand(T, 4))  # stayed on the table
    far = torch.ones(T, 10, 3, dtype=f64)
    m = prob.metrics(hand, fk, q, far, followed, torch.zeros(T, 0), row)
    assert m["lost_frame"] == T and m["contact_points"] == 0 and m["grip_n"] == 0
    com = left["pos"][0] + qt.quat_to_mat(left["quat"][0]) @ prob.sim.com_local  # 10 points at the centre of mass
    m = prob.metrics(hand, fk, q, com.expand(T, 10, 3), left, torch.zeros(T, 0), row)
    moved_cm = np.linalg.norm(demo.object_pos - demo.object_pos[0], axis=1) * 100
    stays_away = [t for t in range(T) if (moved_cm[t:] > qt.LOST_CM).all()]
    assert stays_away and m["lost_frame"] == stays_away[0]
    depth = -float(prob.sim.sdf_lookup(prob.sim.com_local[None])[0])
    assert m["contact_points"] == 10 and m["grip_n"] == pytest.approx(row["k_n"] * depth, rel=1e-3)
    assert m["weight_n"] == pytest.approx(prob.sim.S()["mass"].item() * 9.81)


def test_growing_horizon_tracks_the_object_up_to_where_it_is_lost_then_further():
    """--horizon-step: a row whose start loses the object optimises eq. 2 over the frames up to the loss + the step
    first, then further, in parts that end with the whole clip; the object term of a horizon covers its frames only."""
    demo = qt.synthetic_demo("lift", "box")
    args = qt.Args(demo="synthetic:lift:box", horizon_step=5, s_iters=0, ctrl_iters=2, num_points=100)
    prob = qt.TransferProblem(args, demo)
    hand = qt.load_hand("shadow")
    fk = qt.TorchFK(hand)
    body, local = qt.sample_surface_points(hand, args.num_points)
    T = demo.num_frames
    q = torch.zeros(T, len(hand.joint_names), dtype=torch.float64)  # the hand far away: the box is never lifted
    row = prob.rows[-1]
    with torch.no_grad():
        _, terms, res = prob.losses(hand, fk, body, local, q, None, row, "keypoints", horizon=7)
    assert terms["obj"] == pytest.approx(float(qt.object_loss(res["out"]["pos"][:7], res["out"]["quat"][:7],
                                                              prob.ref_pos[:7], prob.ref_quat[:7])))
    lost = qt.lost_frame(100 * (res["out"]["pos"] - prob.ref_pos).norm(dim=-1).numpy())
    assert 0 < lost < T - args.horizon_step
    entry = prob.curriculum_row(hand, fk, body, local, q, row, "horizon")
    horizons = [p["horizon"] for p in entry["opt"]["parts"]] + [entry["opt"]["horizon"]]
    assert horizons[0] == lost + args.horizon_step and horizons[-1] == T
    assert all(b > a for a, b in zip(horizons, horizons[1:], strict=False))
    with pytest.raises(qt.InputError, match="--horizon-step"):
        qt.TransferProblem(qt.Args(demo="synthetic:lift:box", horizon_step=-1), demo)


@pytest.mark.parametrize("identify_mass", [True, False])
def test_identification_moves_the_mass_only_when_asked(identify_mass):
    """--no-identify-mass: a curriculum simulator's identification fits the damping and leaves mass and inertia at
    their density-based values; by default (the seed) all of S moves."""
    demo = qt.synthetic_demo("lift", "box")
    # 6x the mass the box was simulated with (0.6 vs 0.1 kg): the lifted box lags, so identification has work to do
    args = qt.Args(demo="synthetic:lift:box", identify_mass=identify_mass, object_density=4000.0, s_iters=3,
                   ctrl_iters=0, num_points=200)
    prob = qt.TransferProblem(args, demo)
    hand = qt.load_hand("shadow")
    body, local = qt.sample_surface_points(hand, args.num_points)
    q = torch.as_tensor(qt.retarget(hand, demo.hand_keypoints, fps=demo.fps)[0]).requires_grad_(True)
    before = {k: v.detach().clone() for k, v in prob.sim.S().items()}
    entry = prob.curriculum_row(hand, qt.TorchFK(hand), body, local, q, prob.rows[1], "identify")  # soft: in touch
    after = prob.sim.S()
    assert entry["ident"]["iters"] == 3
    for k in ("mass", "inertia_diag"):
        assert torch.equal(after[k], before[k]) != identify_mass, k
