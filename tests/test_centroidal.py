"""Centroidal quantities: CoM, its Jacobian, h_G, hdot_G and A_G vs Pinocchio (centerOfMass,
jacobianCenterOfMass, computeCentroidalMomentumTimeVariation, ccrba), their derivatives vs
computeCentroidalDynamicsDerivatives and vs autograd of the library's own functions (both
coordinate choices), Newton-Euler against inverse dynamics; shapes and dtypes."""

from __future__ import annotations

import pinocchio as pin
import pytest
import robots as rb
import torch
from torch.func import jacfwd

from torchcmtm import coordinate_jet, inverse_dynamics, velocity_from_qdot
from torchcmtm.centroidal import (
    center_of_mass,
    centroidal_derivatives,
    centroidal_momentum,
    centroidal_momentum_matrix,
    com_jacobian,
)
from torchcmtm.simulation import integrate
from torchcmtm.spatial import apply_A_invT, vec

F64 = torch.float64
ROBOTS = ["panda", "solo12", "talos_reduced"]
TREES = ["branched_mixed", "floating_branched", "serial_spherical"]


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def models(name):
    """(torchcmtm model, pinocchio model) of a robot or a random tree."""
    if name in ROBOTS:
        return rb.torch_model(name), rb.cached_pin_model(name)
    built, pm, _ = rb.tree(name, seed=1)
    return built, pm


def two_roots():
    """A fixed-base tree with two root chains (no common moving ancestor)."""
    spec = rb.random_spec(["revolute", "spherical", "prismatic", "revolute"], [-1, 0, -1, 2],
                          seed=5)
    return rb.build_torch(spec), rb.build_pin(spec)


@pytest.mark.parametrize("name", ROBOTS + TREES + ["two_roots"])
def test_values_match_pinocchio(name):
    model, pm = two_roots() if name == "two_roots" else models(name)
    for seed in range(2):
        q, qd, qdd = rb.random_state(model, seed)
        data = pm.createData()
        qp, v, a = rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd)
        pin.computeCentroidalMomentumTimeVariation(pm, data, qp, v, a)
        hg, dhg = data.hg.vector.copy(), data.dhg.vector.copy()
        com = pin.centerOfMass(pm, data, qp).copy()
        Ag = pin.ccrba(pm, data, qp, v).copy()
        Jc = pin.jacobianCenterOfMass(pm, data, qp).copy()
        cen = centroidal_momentum(model, q, qd, qdd)
        close(cen.mass, sum(pm.inertias[i].mass for i in range(1, pm.njoints)), 1e-14)
        close(cen.com, com, 1e-14)
        close(center_of_mass(model, q), com, 1e-14)
        close(cen.h, hg, 1e-14)
        close(cen.hdot, dhg, 1e-14)
        close(cen.A, Ag, 1e-14)
        close(centroidal_momentum_matrix(model, q), Ag, 1e-14)
        close(com_jacobian(model, q), Jc, 1e-14)
        close((cen.A @ qd[:, None])[:, 0], cen.h, 1e-14)


@pytest.mark.parametrize("name", ROBOTS + TREES)
def test_derivatives_match_pinocchio(name):
    """Tangent coordinates: computeCentroidalDynamicsDerivatives (pin 4.1) includes the
    motion of the CoM with q, as the exact derivative does."""
    model, pm = models(name)
    q, qd, qdd = rb.random_state(model, 2)
    data = pm.createData()
    ref = pin.computeCentroidalDynamicsDerivatives(pm, data, rb.pin_config(model, q),
                                                   rb.np64(qd), rb.np64(qdd))
    d = centroidal_derivatives(model, q, qd, qdd)
    for got, want in zip((d.dh.dq, d.dhdot.dq, d.dhdot.dqd, d.dhdot.dqdd), ref):
        close(got, want, 1e-13)
    close(d.dh.dqd, d.centroidal.A, 0)
    assert torch.all(d.dh.dqdd == 0)


@pytest.mark.parametrize("name", ["talos_reduced"] + TREES + ["two_roots"])
def test_tangent_derivatives_match_autograd(name):
    """jacfwd of h, hdot at (q (+) d theta, psi + d psi, psidot + d psidot)."""
    model, _ = two_roots() if name == "two_roots" else models(name)
    q, qd, qdd = rb.random_state(model, 3)
    z = torch.zeros(model.nv, dtype=F64)

    def fn(dth, dpsi, dpsid):
        cen = centroidal_momentum(model, integrate(model, q, dth), qd + dpsi, qdd + dpsid)
        return cen.h, cen.hdot, cen.com

    (h_th, h_psi, h_psid), (hd_th, hd_psi, hd_psid), (c_th, _, _) = jacfwd(
        fn, argnums=(0, 1, 2))(z, z, z)
    d = centroidal_derivatives(model, q, qd, qdd)
    for got, want in zip((*d.dh, *d.dhdot), (h_th, h_psi, h_psid, hd_th, hd_psi, hd_psid)):
        close(got, want, 1e-13)
    close(com_jacobian(model, q), c_th, 1e-14)


@pytest.mark.parametrize("name", ["solo12", "floating_branched", "serial_spherical"])
def test_q_coordinate_derivatives_match_autograd(name):
    """coords="q": derivatives of h(q, qdot), hdot(q, qdot, qddot) w.r.t. the coordinates."""
    model, _ = models(name)
    q, qd, qdd = rb.random_state(model, 4)
    jet = coordinate_jet(model, q, qd, qdd)
    qdot = qd.index_copy(-1, jet.dofs, jet.qdot)
    qddot = qdd.index_copy(-1, jet.dofs, jet.qddot)

    def fn(q_, qdot_, qddot_):
        psi, psid = velocity_from_qdot(model, q_, qdot_, qddot_)
        cen = centroidal_momentum(model, q_, psi, psid)
        return cen.h, cen.hdot, cen.com

    (h_q, h_qd, h_qdd), (hd_q, hd_qd, hd_qdd), (c_q, _, _) = jacfwd(
        fn, argnums=(0, 1, 2))(q, qdot, qddot)
    d = centroidal_derivatives(model, q, qd, qdd, coords="q")
    for got, want in zip((*d.dh, *d.dhdot), (h_q, h_qd, h_qdd, hd_q, hd_qd, hd_qdd)):
        close(got, want, 1e-13)
    close(com_jacobian(model, q, coords="q"), c_q, 1e-14)
    assert rb.rel_err(d.dh.dq, centroidal_derivatives(model, q, qd, qdd).dh.dq) > 1e-3


def test_newton_euler_against_inverse_dynamics():
    """hdot_G = (external wrench about c) + [m g; 0]: for a floating robot the only external
    wrench is the root's joint wrench of the inverse dynamics (with gravity)."""
    model = rb.torch_model("talos_reduced")
    q, qd, qdd = rb.random_state(model, 5, batch=(3,))
    g = torch.tensor([0.4, -0.3, -9.7], dtype=F64)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity=g)
    cen = centroidal_momentum(model, q, qd, qdd)
    root = vec(apply_A_invT, dyn.kin.R[..., 0, :, :], dyn.kin.p[..., 0, :], dyn.f_joint[..., 0, :])
    about_c = torch.cat((root[..., :3], root[..., 3:] - torch.linalg.cross(cen.com,
                                                                          root[..., :3])), -1)
    gravity_wrench = torch.cat((cen.mass[..., None] * g, torch.zeros(3, 3, dtype=F64)), -1)
    close(cen.hdot, about_c + gravity_wrench, 1e-13)
    # hdot is affine in psidot with slope A_G
    cen0 = centroidal_momentum(model, q, qd)
    close(cen.hdot - cen0.hdot, (cen.A @ qdd[..., None])[..., 0], 1e-13)


def test_batch_shapes_and_float32():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 6, batch=(2, 3))
    cen = centroidal_momentum(model, q, qd, qdd)
    assert cen.com.shape == (2, 3, 3) and cen.h.shape == cen.hdot.shape == (2, 3, 6)
    assert cen.A.shape == (2, 3, 6, model.nv) and cen.mass.shape == (2, 3)
    d = centroidal_derivatives(model, q, qd, qdd)
    assert all(x.shape == (2, 3, 6, model.nv) for x in (*d.dh, *d.dhdot))
    one = centroidal_derivatives(model, q[1, 2], qd[1, 2], qdd[1, 2])
    for a, b in zip((*d.dh, *d.dhdot), (*one.dh, *one.dhdot)):
        close(a[1, 2], b, 1e-15)
    assert com_jacobian(model, q).shape == (2, 3, 3, model.nv)
    m32 = model.to(torch.float32)
    c32 = centroidal_momentum(m32, q.float(), qd.float(), qdd.float())
    assert c32.h.dtype == torch.float32
    close(c32.h, cen.h, 1e-5)
    d32 = centroidal_derivatives(m32, q.float(), qd.float(), qdd.float(), coords="q")
    assert torch.isfinite(d32.dhdot.dq).all()
    with pytest.raises(ValueError, match="coords"):
        centroidal_derivatives(model, q, coords="world")


@pytest.mark.parametrize("state_batch", [(2,), (3,), (0,)])
def test_q_coordinates_of_a_batch_of_robots(state_batch):
    """A batch of robots (2, 1) in front of a state batch: the jet map of q had the state's
    batch alone and met the Jacobian's (2, *state_batch) dims misaligned (silently wrong
    for a state batch (2,), an error for (3,)).  Each robot must equal the robot alone."""
    model = rb.torch_model("solo12")
    scale = torch.tensor([[1.0], [1.7]], dtype=F64)[:, None]          # (2, 1, 1)
    robots = model.replace(mass=model.mass * scale)                   # param batch (2, 1)
    q, qd, qdd = rb.random_state(model, 9, batch=state_batch)
    J = com_jacobian(robots, q, coords="q")
    d = centroidal_derivatives(robots, q, qd, qdd, coords="q")
    assert J.shape == (2,) + state_batch + (3, model.nv)
    for k in range(2):
        one = model.replace(mass=model.mass * scale[k, 0])
        close(J[k], com_jacobian(one, q, coords="q"), 1e-14)
        d1 = centroidal_derivatives(one, q, qd, qdd, coords="q")
        for a, b in zip((*d.dh, *d.dhdot), (*d1.dh, *d1.dhdot)):
            close(a[k], b, 1e-14)
