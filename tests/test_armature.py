"""Rotor inertias (``Model.armature``, Pinocchio's ``armature``): ``tau += armature * qdd``
and ``M += diag(armature)`` through the inverse and forward dynamics, their derivatives, the
layers and the kinetic energy, against Pinocchio with the same armature; the rigid-body
regressors and joint wrenches do not include it, as Pinocchio's do not."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch

import torchcmtm as tc

F64 = torch.float64


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def with_armature(name: str):
    """(pinocchio model with a rotor inertia on every DoF, from_pinocchio of it)."""
    if name in rb.TREES:
        _, pm, _ = rb.tree(name, seed=4)
    else:
        pm = rb.pin_model(name)
    pm.armature[:] = np.linspace(0.02, 0.6, pm.nv)
    return pm, tc.Model.from_pinocchio(pm)


NAMES = ["ur5", "solo12", "talos_reduced", "branched_mixed", "floating_branched"]


@pytest.mark.parametrize("name", NAMES)
def test_dynamics_and_derivatives_match_pinocchio_with_armature(name):
    pm, model = with_armature(name)
    assert torch.equal(model.armature, torch.as_tensor(pm.armature))
    q, qd, qdd = rb.random_state(model, 5, batch=(3,))
    dyn = tc.inverse_dynamics(model, q, qd, qdd)
    J = tc.torque_jacobian(model, q, qd, qdd)
    M, T = tc.mass_matrix(model, q), tc.kinetic_energy(model, q, qd)
    qdd_fd = tc.forward_dynamics(model, q, qd, dyn.tau)
    fd = tc.forward_dynamics_derivatives(model, q, qd, dyn.tau)
    for k in range(3):
        data = pm.createData()
        qp, v, a = rb.pin_config(model, q[k]), rb.np64(qd[k]), rb.np64(qdd[k])
        close(dyn.tau[k], pin.rnea(pm, data, qp, v, a), 1e-13)
        close(dyn.f_joint[k], np.stack([data.f[i].vector for i in range(1, pm.njoints)]),
              1e-13)
        pin.computeRNEADerivatives(pm, data, qp, v, a)
        Mp = np.triu(data.M) + np.triu(data.M, 1).T
        for got, want in zip(J, (data.dtau_dq, data.dtau_dv, Mp)):
            close(got[k], want, 1e-12)
        close(M[k], Mp, 1e-13)
        close(T[k], 0.5 * v @ Mp @ v, 1e-13)
        if name not in rb.TREES:
            # pin 4.1's computeKineticEnergy leaves out the armature of unaligned revolute
            # joints (which the trees have), though its rnea and crba include it
            close(T[k], pin.computeKineticEnergy(pm, data, qp, v), 1e-13)
        close(qdd_fd[k], a, 1e-10)
        pin.computeABADerivatives(pm, data, qp, v, rb.np64(dyn.tau[k]))
        Minv = np.triu(data.Minv) + np.triu(data.Minv, 1).T
        for got, want in zip(fd[1:], (data.ddq_dq, data.ddq_dv, Minv)):
            close(got[k], want, 1e-10)


def test_rows_chunks_vjp_and_parameter_batches():
    """Selected rows, chunked batches and the vector-Jacobian product carry the armature
    terms as the full Jacobian does; a batch of armatures is a batch of robots."""
    _, model = with_armature("talos_reduced")
    q, qd, qdd = rb.random_state(model, 6, batch=(5,))
    J = tc.torque_jacobian(model, q, qd, qdd)
    rows = [model.joint_names[-1], 3]
    dofs = [d for j in rows for d in model.joint_dofs(j)]
    for got, full in zip(tc.torque_jacobian(model, q, qd, qdd, rows=rows), J):
        close(got, full[:, dofs], 1e-14)
    for got, full in zip(tc.torque_jacobian(model, q, qd, qdd, chunk_size=2), J):
        assert torch.equal(got, full)
    w = torch.randn(5, model.nv, generator=torch.Generator().manual_seed(7), dtype=F64)
    for coords in tc.jacobians.COORDS:
        Jc = tc.torque_jacobian(model, q, qd, qdd, coords=coords)
        for got, full in zip(tc.torque_vjp(model, q, qd, qdd, w, coords=coords), Jc):
            close(got, (w[:, None, :] @ full)[:, 0], 1e-13)
    scale = torch.tensor([[0.0], [1.0], [3.0]], dtype=F64)
    many = model.replace(armature=model.armature * scale)           # (3, nv)
    tau = tc.inverse_dynamics(many, q[:1], qd[:1], qdd[:1]).tau
    rigid = tau[0]
    close(tau[2] - rigid, 3 * model.armature * qdd[0], 1e-12)
    close(tc.mass_matrix(many, q[:1])[2] - tc.mass_matrix(many, q[:1])[0],
          torch.diag(3 * model.armature), 1e-13)
    close(tc.torque_jacobian(many, q[:1], qd[:1], qdd[:1]).dqdd[2],
          tc.mass_matrix(many, q[:1])[2], 1e-13)
    # vmap over the armature alone (the state and the mass matrix's terms are not batched)
    arms = model.armature * scale
    for fn in (lambda a: tc.mass_matrix(model.replace(armature=a), q[0]),
               lambda a: tc.inverse_dynamics(model.replace(armature=a), q[0], qd[0], qdd[0]).tau,
               lambda a: tc.torque_jacobian(model.replace(armature=a), q[0], qd[0], qdd[0]).dqdd):
        close(torch.func.vmap(fn)(arms), torch.stack([fn(a) for a in arms]), 1e-14)


@pytest.mark.parametrize("name", ["solo12", "floating_branched"])
def test_q_coordinate_jacobians_equal_autograd_with_armature(name):
    """In the rotation-vector coordinates psidot depends on q and qdot, so the armature term
    reaches every block: the TorqueJacobian layer equals jacrev of the plain-autograd
    InverseDynamics(coords="q"), also with selected rows."""
    _, model = with_armature(name)
    q, qdot, qddot = rb.random_state(model, 8, batch=(2,))
    layer = tc.InverseDynamics(model, coords="q", analytical_grad=False)
    ref = torch.func.vmap(torch.func.jacrev(layer, argnums=(0, 1, 2)))(q, qdot, qddot)
    for got, want in zip(tc.TorqueJacobian(model, coords="q")(q, qdot, qddot), ref):
        close(got, want, 1e-12)
    rows = tc.TorqueJacobian(model, coords="q", rows=[-1])(q, qdot, qddot)
    dofs = list(model.joint_dofs(-1))
    for got, want in zip(rows, ref):
        close(got, want[:, dofs], 1e-12)


def test_rollout_and_learnable_armature():
    """A rollout with rotor inertias equals the semi-implicit Euler scheme driven by
    pin.aba; identification: a learnable armature gets the gradient of plain autograd."""
    pm, model = with_armature("ur5")
    q0, qd0, _ = rb.random_state(model, 9)
    tau = 0.5 * torch.randn(20, model.nv, generator=torch.Generator().manual_seed(10),
                            dtype=F64)
    traj = tc.rollout(model, q0, qd0, tau, 1e-3)
    q, v, data = rb.np64(q0), rb.np64(qd0), pm.createData()
    for k in range(20):
        a = pin.aba(pm, data, q, v, rb.np64(tau[k]))
        v = v + 1e-3 * a
        q = pin.integrate(pm, q, 1e-3 * v)
    close(traj.q[-1], q, 1e-12)
    close(traj.qd[-1], v, 1e-12)
    x = rb.random_state(model, 11, batch=(4,))
    grads = []
    for analytical in (True, False):
        robot = tc.ModelModule(model, learnable=("armature",))
        layer = tc.InverseDynamics(robot, analytical_grad=analytical)
        layer(*x).square().sum().backward()
        grads.append(robot.armature.grad)
    close(*grads, 1e-13)
    assert grads[0].abs().min() > 0
    assert not any(g.requires_grad for g in grads)
    robot = tc.ModelModule(model, learnable=("armature",))
    assert "armature" in robot.state_dict()
    close(robot.model().armature.detach(), model.armature, 0.0)


def test_checkpoints_without_armature_load_with_zeros():
    """A state_dict saved before models had rotor inertias (no "armature" key) loads
    strictly into a module and into a layer, with zero armature; the caller's dict is not
    changed."""
    _, model = with_armature("ur5")
    for make, key in ((lambda m: tc.ModelModule(m), "armature"),
                      (lambda m: tc.InverseDynamics(m), "robot.armature")):
        old = make(rb.torch_model("ur5")).state_dict()
        del old[key]
        keys = set(old)
        target = make(model)
        target.load_state_dict(old)
        assert set(old) == keys
        robot = target if isinstance(target, tc.ModelModule) else target.robot
        assert torch.equal(robot.armature, torch.zeros(model.nv, dtype=F64))


def test_regressors_and_wrenches_are_rigid_body_only():
    """As Pinocchio's computeJointTorqueRegressor: ``Y pi = tau - armature * qdd``; the joint
    wrenches and the centroidal momentum do not change with the armature."""
    pm, model = with_armature("solo12")
    rigid = model.replace(armature=torch.zeros_like(model.armature))
    q, qd, qdd = rb.random_state(model, 12, batch=(3,))
    Y = tc.joint_torque_regressor(model, q, qd, qdd)
    tau = tc.inverse_dynamics(model, q, qd, qdd).tau
    close(Y @ tc.inertial_parameters(model), tau - model.armature * qdd, 1e-12)
    data = pm.createData()
    Yp = pin.computeJointTorqueRegressor(pm, data, rb.pin_config(model, q[0]), rb.np64(qd[0]),
                                         rb.np64(qdd[0]))
    close(Y[0], Yp, 1e-12)
    assert torch.equal(tc.inverse_dynamics(model, q, qd, qdd).f_joint,
                       tc.inverse_dynamics(rigid, q, qd, qdd).f_joint)
    close(tc.centroidal_momentum(model, q, qd, qdd).h,
          tc.centroidal_momentum(rigid, q, qd, qdd).h, 0.0)


def test_armature_shape_is_checked():
    model = rb.torch_model("ur5")
    with pytest.raises(ValueError, match=r"Model.replace: armature must be a torch.float64 "
                                         r"tensor on cpu of shape \(\*Bm, 6\)"):
        model.replace(armature=torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError, match=r"Model: armature must be a tensor of shape \(\*Bm, "
                                         r"nv\) = \(\*Bm, 6\), got \(7,\)"):
        tc.Model(model.joint_names, model.link_names, model.parents, model.joint_types,
                 model.axis, model.R_off, model.p_off, model.mass, model.com, model.inertia,
                 armature=torch.zeros(7, dtype=F64))
    assert torch.equal(model.armature, torch.zeros(6, dtype=F64))
    assert model.to(torch.float32).armature.dtype == torch.float32
