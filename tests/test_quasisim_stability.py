"""The quasi simulator's rotational dynamics stay bounded (issue 4: the stiff curriculum rows diverged).

The explicit gyroscopic torque -dt w x I w gained energy once |w| dt ~ 1 (an object kicked to 60 rad/s at 30 fps, one
substep) and then grew |w| quadratically until the quaternion overflowed. The torque-free rotation is now an exact
rotation of the body-frame angular momentum (split per principal axis): |L| is kept exactly at any step size."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.integrate import solve_ivp

import quasisim_transfer as qt

torch.set_num_threads(1)
STIFF = qt.curriculum_rows("table4")[-1]
F64 = torch.float64
# S identified in curriculum_05 of synthetic:lift:cylinder / shadow when it diverged (inertia from the mesh:
# 4.3e-5, 4.3e-5, 1.9e-5)
DIVERGED_S = dict(mass=0.0793, inertia_diag=[4.84e-5, 3.72e-5, 1.59e-5], lin_damping=1e-12, ang_damping=1e-12)


def cylinder_sim(substeps=1, table=False):
    cyl = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=32)
    return qt.QuasiSim(cyl.vertices, cyl.faces, fps=30, substeps=substeps, table_z=0.0 if table else None)


def spin(sim, w0, frames, pos=(0.0, 0.0, 1.0), quat=(1.0, 0.0, 0.0, 0.0)):
    """Per frame (world angular momentum, rotational energy, body-frame w) of a rollout with a far-away hand."""
    S = {k: v.detach() for k, v in sim.S().items()}
    inertia = S["inertia_diag"].numpy()
    params = sim._point_params(STIFF, 1, 1)
    hand = torch.full((1, 3), 5.0, dtype=F64)
    state = sim.init_state(torch.tensor(pos, dtype=F64), torch.tensor(quat, dtype=F64), angvel=w0, num_points=1)
    out = []
    with torch.no_grad():
        for _ in range(frames):
            R = qt.quat_to_mat(state["q"]).numpy()
            wb = R.T @ state["vw"][3:].numpy()
            out.append((R @ (inertia * wb), 0.5 * (inertia * wb * wb).sum(), wb))
            state = sim.step(state, hand, hand, params, S)
    return out


@pytest.mark.parametrize("S", [None, DIVERGED_S], ids=["mesh_inertia", "identified_inertia"])
def test_free_spin_keeps_angular_momentum_at_large_steps(S):
    sim = cylinder_sim()
    if S is not None:
        sim.set_S(S)
    else:
        sim.set_S(dict(qt._S_plain(sim), lin_damping=1e-12, ang_damping=1e-12))
    inertia = sim.S()["inertia_diag"].detach().numpy()
    w0 = 60.0 * np.array([1.0, 0.3, 0.5]) / np.linalg.norm([1.0, 0.3, 0.5])  # 2 rad per substep
    traj = spin(sim, w0, 60)
    L0, e0, _ = traj[0]
    for L, e, w in traj:
        assert np.isfinite(L).all()
        assert np.linalg.norm(L) == pytest.approx(np.linalg.norm(L0), rel=1e-6)  # torque-free: |L| is kept
        assert e <= e0 * inertia.max() / inertia.min() * (1 + 1e-6)  # hence E <= |L|^2 / (2 min I)
        assert np.linalg.norm(w) <= np.linalg.norm(L0) / inertia.min() * (1 + 1e-6)


def test_free_spin_matches_euler_equations():
    """At a resolved step (|w| dt = 0.1) the body-frame angular velocity follows Euler's equations (the rotation
    is the right way round, with the right rate)."""
    sim = cylinder_sim(substeps=4)
    sim.set_S(DIVERGED_S)
    inertia = sim.S()["inertia_diag"].detach().numpy()
    w0 = np.array([9.0, 4.0, -3.0]) * 12.0 / np.linalg.norm([9.0, 4.0, -3.0])
    frames = 16
    wb = spin(sim, w0, frames + 1)[-1][2]
    ref = solve_ivp(lambda t, w: np.cross(inertia * w, w) / inertia, (0, frames / 30), w0, rtol=1e-11,
                    atol=1e-12).y[:, -1]
    assert np.linalg.norm(wb - ref) < 0.01 * np.linalg.norm(w0), (wb, ref)


def test_spinning_object_dropped_on_the_stiff_table_stays_finite():
    """The divergence's scene: an object kicked to 60 rad/s in the stiffest row, here falling onto the table."""
    sim = cylinder_sim(table=True)
    sim.set_S(dict(DIVERGED_S, lin_damping=1e-3, ang_damping=1e-5))
    inertia = sim.S()["inertia_diag"].detach().numpy()
    w0 = 60.0 * np.array([1.0, 0.3, 0.5]) / np.linalg.norm([1.0, 0.3, 0.5])
    traj = spin(sim, w0, 60, pos=(0.0, 0.0, 0.15))
    L0 = np.linalg.norm(traj[0][0])
    for L, _, w in traj:
        assert np.isfinite(L).all() and np.linalg.norm(w) < 2 * L0 / inertia.min()


def test_gradients_with_spin_and_anisotropic_inertia_match_finite_differences():
    """The torque-free rotation's adjoint (inertia, angular velocity, pose) inside a contact rollout."""
    box = trimesh.creation.box((0.06, 0.04, 0.03))
    sim = qt.QuasiSim(box.vertices, box.faces, fps=30, substeps=2, table_z=0.0)
    sim.set_S(dict(mass=0.1, inertia_diag=[2e-5, 4e-5, 5.5e-5], lin_damping=1e-3, ang_damping=1e-5))
    soft = dict(alpha=0.0, d_c=0.01, k_n=2e3, k_d=20.0, k_f=1e4, mu=0.5)
    rng = np.random.default_rng(2)
    T = 8
    blob = torch.tensor(rng.normal(scale=0.004, size=(20, 3)) + [-0.034, 0.01, 0.02])
    path = torch.zeros(T, 1, 3, dtype=F64)
    path[:, 0, 0] = torch.linspace(0, 0.03, T)
    hand = blob[None] + path
    pos = torch.tensor([0, 0, 0.035], dtype=F64)
    quat = torch.tensor([0.98, 0.1, 0.15, 0.05], dtype=F64)
    quat = quat / quat.norm()
    w0 = torch.tensor([25.0, -12.0, 18.0], dtype=F64, requires_grad=True)
    ctrl = torch.zeros(T, 1, 3, dtype=F64, requires_grad=True)
    wv = torch.tensor(rng.normal(size=7))

    def loss():
        out = sim.rollout(hand + ctrl, soft, pos, quat, angvel0=w0, cull=False)
        return (torch.cat([out["pos"][-1], out["quat"][-1]]) * wv).sum() + out["quat"][3:, 1].sum()

    loss().backward()
    grads = [(sim.log_inertia, (i,), sim.log_inertia.grad[i].item()) for i in range(3)]
    grads += [(sim.log_mass, (), sim.log_mass.grad.item()), (sim.log_ang_damping, (), sim.log_ang_damping.grad.item())]
    grads += [(w0, (i,), w0.grad[i].item()) for i in range(3)] + [(ctrl, (5, 0, 1), ctrl.grad[5, 0, 1].item())]
    assert abs(grads[0][2]) > 1e-2 and abs(grads[5][2]) > 1e-3  # inertia and spin really matter
    eps = 1e-6
    with torch.no_grad():
        for p, idx, g in grads:
            p[idx] += eps
            lp = loss().item()
            p[idx] -= 2 * eps
            lm = loss().item()
            p[idx] += eps
            assert (lp - lm) / (2 * eps) == pytest.approx(g, rel=1e-3, abs=1e-7)
