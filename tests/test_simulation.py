"""Forward dynamics: mass matrix vs crba, FD vs aba, derivatives vs computeABADerivatives and
autograd (both coordinate choices), the analytical-backward layer (gradcheck, parameters,
gravity, f_ext), the group update vs pinocchio.integrate, and semi-implicit Euler rollouts
(energy on a double pendulum, the same scheme driven by Pinocchio)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch
from torch.func import jacfwd, jacrev

from torchcmtm import (
    InverseDynamics,
    JointType,
    ModelBuilder,
    centroidal_derivatives,
    centroidal_momentum,
    check_finite,
    classical_acceleration_jacobian,
    coordinate_jet,
    frame_motion_jacobian,
    inverse_dynamics,
    joint_torque_regressor,
    joint_wrench_jacobian,
    link_force_jacobian,
    torque_jacobian,
    torque_vjp,
    velocity_from_qdot,
)
from torchcmtm.centroidal import center_of_mass
from torchcmtm.jacobians import _jet_inverse
from torchcmtm.layers import ModelModule
from torchcmtm.simulation import (
    ForwardDynamics,
    coriolis_matrix,
    difference,
    forward_dynamics,
    forward_dynamics_ad,
    forward_dynamics_derivatives,
    integrate,
    mass_matrix,
    rollout,
)

F64 = torch.float64
ROBOTS = ["panda", "solo12", "talos_reduced"]


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def sym(M) -> np.ndarray:
    """Pinocchio fills the upper triangle of M / Minv only."""
    M = np.array(M, copy=True)
    return np.triu(M) + np.triu(M, 1).T


def wrenches(model, seed: int, batch=()) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 5 * torch.randn(batch + (model.n_links, 6), generator=g, dtype=F64)


def qdot_of(model, q, qd, qdd=None):
    """Coordinate rates (qdot, qddot) of the library state (q, psi, psidot)."""
    qdd = torch.zeros_like(qd) if qdd is None else qdd
    jet = coordinate_jet(model, q, qd, qdd)
    if jet is None:
        return qd, qdd
    return qd.index_copy(-1, jet.dofs, jet.qdot), qdd.index_copy(-1, jet.dofs, jet.qddot)


# --------------------------------------------------------------------------- vs Pinocchio


@pytest.mark.parametrize("name", ROBOTS)
def test_mass_matrix_matches_crba(name):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    for seed in range(2):
        q, _, _ = rb.random_state(model, seed)
        M = mass_matrix(model, q)
        close(M, sym(pin.crba(pm, pm.createData(), rb.pin_config(model, q))), 1e-14)
        assert torch.equal(M, M.mT)
        close(M, torque_jacobian(model, q, *rb.random_state(model, seed)[1:]).dqdd, 1e-14)


@pytest.mark.parametrize("name", list(rb.TREES))
def test_mass_matrix_random_trees(name):
    built, pm, converted = rb.tree(name, seed=1)
    q, _, _ = rb.random_state(built, 2)
    ref = sym(pin.crba(pm, pm.createData(), rb.pin_config(built, q)))
    for model in (built, converted):
        close(mass_matrix(model, q), ref, 1e-14)


@pytest.mark.parametrize("name", [*ROBOTS, *rb.TREES])
def test_coriolis_matrix_matches_pinocchio_and_its_definitions(name):
    """pin.computeCoriolisMatrix; C psi = the bias torques without gravity; dM/dt - 2 C is
    skew-symmetric (dM/dt along q (+) t psi by jacfwd); for fixed bases without spherical
    joints, the Christoffel form 1/2 d(C psi)/d psi of the torque Jacobian."""
    if name in rb.TREES:
        _, pm, model = rb.tree(name, seed=2)
    else:
        pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    q, qd, _ = rb.random_state(model, 3, batch=(2,))
    C = coriolis_matrix(model, q, qd)
    assert C.shape == (2, model.nv, model.nv)
    for k in range(2):
        close(C[k], pin.computeCoriolisMatrix(pm, pm.createData(), rb.pin_config(model, q[k]),
                                              rb.np64(qd[k])), 1e-13)
    close((C @ qd[..., None])[..., 0], inverse_dynamics(model, q, qd, gravity=None).tau, 1e-13)
    Mdot = torch.func.vmap(lambda x, v: torch.func.jacfwd(
        lambda t: mass_matrix(model, integrate(model, x, t * v)))(torch.zeros((), dtype=F64)))(
        q, qd)
    S = Mdot - 2 * C
    close(S + S.mT, torch.zeros_like(S), 1e-12)
    if all(t in (JointType.REVOLUTE, JointType.PRISMATIC) for t in model.joint_types):
        half = 0.5 * torque_jacobian(model, q, qd, torch.zeros_like(qd), gravity=None).dqd
        close(C, half, 1e-13)


def test_coriolis_matrix_batches_armature_and_errors():
    model = rb.torch_model("solo12")
    q, qd, _ = rb.random_state(model, 4, batch=(3, 1))
    qd = qd.expand(3, 2, -1) * torch.tensor([[1.0], [-2.0]], dtype=F64)
    C = coriolis_matrix(model, q, qd)
    assert C.shape == (3, 2, model.nv, model.nv)
    close(C[1, 1], coriolis_matrix(model, q[1, 0], qd[1, 1]), 1e-15)
    close(C[:, 1], -2 * C[:, 0], 1e-14)                          # linear in psi
    rotors = model.replace(armature=torch.full((model.nv,), 0.3, dtype=F64))
    close(coriolis_matrix(rotors, q, qd), C, 0.0)                # constant rotor inertias
    # a batch of robots (masses, or rotor inertias alone) with one state
    scale = torch.tensor([[1.0], [2.0], [0.5], [3.0]], dtype=F64)
    heavy = model.replace(mass=model.mass * scale)
    Cm = coriolis_matrix(heavy, q[0, 0], qd[0, 0])
    assert Cm.shape == (4, model.nv, model.nv)
    close(Cm[1], coriolis_matrix(model.replace(mass=model.mass * 2), q[0, 0], qd[0, 0]), 1e-15)
    assert coriolis_matrix(model.replace(armature=model.armature + scale), q[0, 0],
                           qd[0, 0]).shape == (4, model.nv, model.nv)
    with pytest.raises(TypeError, match=r"qd must be a tensor of joint velocities"):
        coriolis_matrix(model, q, None)
    with pytest.raises(ValueError, match=r"\bqd must have shape"):
        coriolis_matrix(model, q, torch.zeros(5, dtype=F64))


@pytest.mark.parametrize("with_fext", [False, True], ids=["no_fext", "fext"])
@pytest.mark.parametrize("name", ROBOTS)
def test_forward_dynamics_matches_aba(name, with_fext):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    for seed in range(2):
        q, qd, tau = rb.random_state(model, 10 + seed)
        f = wrenches(model, seed) if with_fext else None
        args = (pm, pm.createData(), rb.pin_config(model, q), rb.np64(qd), rb.np64(tau))
        ref = pin.aba(*args, rb.pin_forces(f)) if with_fext else pin.aba(*args)
        close(forward_dynamics(model, q, qd, tau, f_ext=f), ref, 1e-12)


@pytest.mark.parametrize("name", list(rb.TREES))
def test_forward_dynamics_inverts_inverse_dynamics(name):
    _, _, model = rb.tree(name, seed=3)
    q, qd, qdd = rb.random_state(model, 4, batch=(3,))
    g = (0.5, -1.0, -9.0)
    tau = inverse_dynamics(model, q, qd, qdd, gravity=g).tau
    close(forward_dynamics(model, q, qd, tau, gravity=g), qdd, 1e-12)
    tau0 = inverse_dynamics(model, q, qd, qdd, gravity=None).tau
    close(forward_dynamics(model, q, qd, tau0, gravity=None), qdd, 1e-12)
    assert rb.rel_err(forward_dynamics(model, q, qd, tau0), qdd) > 1e-2


@pytest.mark.parametrize("with_fext", [False, True], ids=["no_fext", "fext"])
@pytest.mark.parametrize("name", ROBOTS)
def test_derivatives_match_compute_aba_derivatives(name, with_fext):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    q, qd, tau = rb.random_state(model, 20)
    f = wrenches(model, 21) if with_fext else None
    data = pm.createData()
    args = (pm, data, rb.pin_config(model, q), rb.np64(qd), rb.np64(tau))
    if with_fext:
        pin.computeABADerivatives(*args, rb.pin_forces(f))
    else:
        pin.computeABADerivatives(*args)
    d = forward_dynamics_derivatives(model, q, qd, tau, f_ext=f)
    # both sides round with the conditioning of M (6e3 to 8e4 on these robots): measured
    # errors are at most 0.6 cond(M) eps over 20 seeds, allowed 10 cond(M) eps
    tol = max(1e-13, 10 * float(torch.linalg.cond(mass_matrix(model, q))) * 2.2e-16)
    close(d.qdd, data.ddq, tol)
    close(d.dq, data.ddq_dq, tol)
    close(d.dqd, data.ddq_dv, tol)
    close(d.dtau, sym(data.Minv), tol)


# --------------------------------------------------------------------------- vs autograd


@pytest.mark.parametrize("name", ["floating_branched", "serial_spherical", "branched_mixed"])
def test_tangent_derivatives_match_autograd(name):
    """d psidot / (d theta, d psi, tau) = jacfwd of FD(q (+) d theta, psi + d psi, tau)."""
    _, _, model = rb.tree(name, seed=5)
    q, qd, tau = rb.random_state(model, 6)
    f = wrenches(model, 7)
    z = torch.zeros(model.nv, dtype=F64)

    def fd(dth, dpsi, dtau):
        return forward_dynamics(model, integrate(model, q, dth), qd + dpsi, tau + dtau, f_ext=f)

    ref = jacfwd(fd, argnums=(0, 1, 2))(z, z, z)
    d = forward_dynamics_derivatives(model, q, qd, tau, f_ext=f)
    for got, want in zip(d[1:], ref):
        close(got, want, 1e-12)


@pytest.mark.parametrize("name", ["floating_branched", "serial_spherical"])
def test_q_coordinate_derivatives_match_autograd(name):
    """coords="q": d qddot / d(q, qdot, tau) of qddot(q, qdot, tau), by jacrev."""
    _, _, model = rb.tree(name, seed=8)
    q, qd, tau = rb.random_state(model, 9)
    qdot, _ = qdot_of(model, q, qd)

    def qddot(q_, qdot_, tau_):
        psi = velocity_from_qdot(model, q_, qdot_, torch.zeros_like(qdot_))[0]
        psid = forward_dynamics(model, q_, psi, tau_)
        return qdot_of(model, q_, psi, psid)[1]

    ref = jacrev(qddot, argnums=(0, 1, 2))(q, qdot, tau)
    d = forward_dynamics_derivatives(model, q, qd, tau, coords="q")
    close(d.qdd, qddot(q, qdot, tau), 1e-14)
    assert rb.rel_err(d.qdd, forward_dynamics(model, q, qd, tau)) > 1e-3   # differs: spherical
    for got, want in zip(d[1:], ref):
        close(got, want, 1e-12)


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_derivatives_share_the_batch_of_gravity_and_f_ext(coords):
    """Gravity (4, 1, 3) and f_ext (3, L, 6) on one state: every field is (4, 3, ...), each
    entry the single-load result (``dtau`` depends on q alone and is expanded)."""
    _, _, model = rb.tree("floating_branched", seed=23)
    q, qd, tau = rb.random_state(model, 24)
    g = torch.Generator().manual_seed(25)
    grav = torch.randn(4, 1, 3, generator=g, dtype=F64)
    f = wrenches(model, 26, batch=(3,))
    d = forward_dynamics_derivatives(model, q, qd, tau, gravity=grav, f_ext=f, coords=coords)
    for field in d:
        assert field.shape[:2] == (4, 3)
    for i, j in ((0, 0), (3, 2)):
        one = forward_dynamics_derivatives(model, q, qd, tau, gravity=grav[i, 0], f_ext=f[j],
                                           coords=coords)
        for a, b in zip(d, one):
            close(a[i, j], b, 1e-14)


def test_jet_inverse_inverts_the_coordinate_jacobian():
    """The closed-form ``J^{-1}`` of the q-coordinate derivatives, also for rotation angles
    beyond pi (up to just below 2 pi, where ``J_r`` becomes singular)."""
    _, _, model = rb.tree("floating_branched", seed=13)
    q, qd, qdd = rb.random_state(model, 13, batch=(4,))
    for i, scale in enumerate((0.5, 1.5, 1.99)):             # |r| up to about 6.25
        for _, idx in model.rotvec_groups:
            r = q[i, idx[:, -3:]]
            q[i, idx[:, -3:]] = scale * math.pi * r / r.norm(dim=-1, keepdim=True)
    jet = coordinate_jet(model, q, qd, qdd)
    eye = torch.eye(jet.J.shape[-1], dtype=F64)
    close(_jet_inverse(model, q) @ jet.J, eye.expand(jet.J.shape), 1e-11)


def test_coordinate_choices_agree_without_multi_dof_joints():
    model = rb.torch_model("panda")
    q, qd, tau = rb.random_state(model, 11)
    a = forward_dynamics_derivatives(model, q, qd, tau)
    b = forward_dynamics_derivatives(model, q, qd, tau, coords="q")
    for x, y in zip(a, b):
        close(x, y, 1e-15)


# --------------------------------------------------------------------------- shapes, dtypes


def test_batch_shapes_and_broadcasting():
    model = rb.torch_model("solo12")
    q, qd, tau = rb.random_state(model, 12, batch=(2, 3))
    out = forward_dynamics(model, q, qd, tau)
    assert out.shape == (2, 3, model.nv)
    d = forward_dynamics_derivatives(model, q[0], qd[0], tau[0])
    assert d.dq.shape == d.dqd.shape == d.dtau.shape == (3, model.nv, model.nv)
    for i in range(2):
        for j in range(3):
            # batched and single-state Cholesky factorisations round differently with the
            # threads (up to 2.6e-14 at 2-4 threads)
            close(out[i, j], forward_dynamics(model, q[i, j], qd[i, j], tau[i, j]), 1e-13)
            if i == 0:
                close(d.dq[j], forward_dynamics_derivatives(model, q[0, j], qd[0, j],
                                                            tau[0, j]).dq, 1e-13)
    # one state, many torques: tau broadcasts against q
    many = forward_dynamics(model, q[0, 0], qd[0, 0], tau)
    assert many.shape == (2, 3, model.nv)
    close(many[1, 2], forward_dynamics(model, q[0, 0], qd[0, 0], tau[1, 2]), 1e-13)
    assert mass_matrix(model, q).shape == (2, 3, model.nv, model.nv)


def test_float32_smoke():
    model = rb.torch_model("talos_reduced")
    m32 = model.to(torch.float32)
    q, qd, tau = rb.random_state(model, 13)
    out = forward_dynamics(m32, q.float(), qd.float(), tau.float())
    assert out.dtype == torch.float32
    close(out, forward_dynamics(model, q, qd, tau), 1e-4)            # measured 1.3e-5
    d = forward_dynamics_derivatives(m32, q.float(), qd.float(), tau.float())
    ref = forward_dynamics_derivatives(model, q, qd, tau)
    assert d.dq.dtype == torch.float32
    for a, b in zip((d.dq, d.dqd, d.dtau), (ref.dq, ref.dqd, ref.dtau)):
        close(a, b, 1e-4)                                             # measured <= 2.1e-5


def test_float32_forward_dynamics_of_ill_conditioned_states():
    """README's figure: over 64 random states of talos_reduced (cond(M) up to 9.5e4), the
    float32 accelerations are within 3.0e-5 of float64 per state (median 4.4e-6), far
    below the cond(M) * eps bound (5.7e-3)."""
    model = rb.torch_model("talos_reduced")
    q, qd, tau = rb.random_state(model, 21, batch=(64,))
    ref = forward_dynamics(model, q, qd, tau)
    out = forward_dynamics(model.to(torch.float32), q.float(), qd.float(), tau.float())
    err = (out.double() - ref).norm(dim=-1) / ref.norm(dim=-1)
    assert torch.linalg.cond(mass_matrix(model, q)).max() > 5e4          # the hard cases
    assert err.max() <= 2e-4 and err.median() <= 2e-5


def test_argument_errors():
    model = rb.torch_model("panda")
    q, qd, tau = rb.random_state(model, 14)
    with pytest.raises(ValueError, match="tau"):
        forward_dynamics(model, q, qd, tau[:-1])
    with pytest.raises(TypeError, match="tau"):
        forward_dynamics(model, q, qd, tau.float())
    with pytest.raises(ValueError, match="coords"):
        forward_dynamics_derivatives(model, q, qd, tau, coords="world")
    with pytest.raises(ValueError, match="n_steps"):
        rollout(model, q, qd, lambda k, q, qd: tau, 1e-3)
    with pytest.raises(ValueError, match="tau"):
        rollout(model, q, qd, tau, 1e-3)                 # no time dimension


# --------------------------------------------------------------------------- layer


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_layer_gradcheck(coords):
    _, _, model = rb.tree("floating_serial", seed=15)
    q, qd, tau = rb.random_state(model, 16, batch=(2,))
    inputs = tuple(x.clone().requires_grad_() for x in (q, qd, tau))
    assert torch.autograd.gradcheck(
        lambda a, b, c: forward_dynamics_ad(model, a, b, c, coords=coords), inputs,
        fast_mode=True)


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_layer_gradients_equal_plain_autograd(coords):
    """All inputs at once: q, qd, tau, gravity, f_ext and the model parameters, every entry
    (also the directions off symmetric inertias and rotation R_off, along which the
    implicit function theorem does not give the forward's derivative)."""
    _, _, base = rb.tree("floating_branched", seed=17)
    q, qd, tau = (x.requires_grad_() for x in rb.random_state(base, 18, batch=(2,)))
    f = wrenches(base, 19, batch=(2,)).requires_grad_()
    grav = torch.tensor([0.3, -0.2, -9.7], dtype=F64, requires_grad=True)
    params = {k: v.clone().requires_grad_() for k, v in base.parameters().items()}
    model = base.replace(**params)
    w = torch.randn(2, model.nv, generator=torch.Generator().manual_seed(0), dtype=F64)
    xs = (q, qd, tau, f, grav, *params.values())
    got, want = (torch.autograd.grad((w * forward_dynamics_ad(
        model, q, qd, tau, gravity=grav, f_ext=f, coords=coords,
        analytical_grad=analytical)).sum(), xs)
        for analytical in (True, False))
    names = ("q", "qd", "tau", "f_ext", "gravity", *params)
    for name, a, b in zip(names, got, want):
        assert rb.rel_err(a, b) <= 1e-12, name


def test_layer_double_backward():
    _, _, model = rb.tree("floating_serial", seed=20)
    q, qd, tau = (x.requires_grad_() for x in rb.random_state(model, 21))
    out = []
    for analytical in (True, False):
        y = forward_dynamics_ad(model, q, qd, tau, analytical_grad=analytical)
        g = torch.autograd.grad(y.square().sum(), (q, qd), create_graph=True)
        out.append(torch.autograd.grad(g[0].sum() + g[1].sum(), (q, tau)))
    for a, b in zip(*out):
        close(a, b, 1e-11)


def test_layer_under_torch_func():
    """jacrev of the layer is the analytical Jacobian (q chained through J); vmap(grad)."""
    _, _, model = rb.tree("floating_serial", seed=24)
    q, qd, tau = rb.random_state(model, 25, batch=(3,))
    J = jacrev(lambda a, b: forward_dynamics_ad(model, a, qd[0], b), argnums=(0, 1))(q[0],
                                                                                   tau[0])
    d = forward_dynamics_derivatives(model, q[0], qd[0], tau[0])
    jet = coordinate_jet(model, q[0], qd[0], d.qdd)
    dq = d.dq.index_copy(-1, jet.dofs, d.dq[:, jet.dofs] @ jet.J)
    close(J[0], dq, 1e-13)
    close(J[1], d.dtau, 1e-14)

    def loss(analytical):
        return lambda a, b, c: forward_dynamics_ad(model, a, b, c,
                                                   analytical_grad=analytical).square().sum()

    got = torch.func.vmap(torch.func.grad(loss(True), argnums=(0, 1, 2)))(q, qd, tau)
    want = torch.func.vmap(torch.func.grad(loss(False), argnums=(0, 1, 2)))(q, qd, tau)
    for a, b in zip(got, want):
        close(a, b, 1e-12)
    # forward mode: inside jacfwd nothing requires grad, so the plain forward runs
    Jf = jacfwd(lambda a, b: forward_dynamics_ad(model, a, qd[0], b), argnums=(0, 1))(q[0],
                                                                                    tau[0])
    for a, b in zip(Jf, J):
        close(a, b, 1e-12)
    H, H_ref = (torch.func.hessian(lambda a, ad=ad: forward_dynamics_ad(
        model, a, qd[0], tau[0], analytical_grad=ad).sum())(q[0]) for ad in (True, False))
    assert H.abs().max() > 0.1                                # forward over reverse
    close(H, H_ref, 1e-12)


def test_module_with_learnable_inertia():
    _, _, model = rb.tree("branched_mixed", seed=22)
    layer = ForwardDynamics(ModelModule(model, learnable=("mass", "inertia")))
    q, qd, tau = rb.random_state(model, 23, batch=(4,))
    out = layer(q, qd, tau)
    close(out.detach(), forward_dynamics(model, q, qd, tau), 1e-15)
    out.square().sum().backward()
    mass, inertia = model.mass.clone().requires_grad_(), model.inertia.clone().requires_grad_()
    ref = forward_dynamics(model.replace(mass=mass, inertia=inertia), q, qd, tau)
    ref_g = torch.autograd.grad(ref.square().sum(), (mass, inertia))
    close(layer.robot.mass.grad, ref_g[0], 1e-12)
    # only symmetric perturbations of the inertia tensor are meaningful (see the docs)
    close(layer.robot.inertia.grad + layer.robot.inertia.grad.mT, ref_g[1] + ref_g[1].mT, 1e-12)
    assert "coords='tangent'" in repr(layer)


# --------------------------------------------------------------------------- integration


@pytest.mark.parametrize("name", ["solo12", "talos_reduced"])
def test_integrate_matches_pinocchio(name):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    for seed in range(3):
        q, v, _ = rb.random_state(model, 24 + seed, max_angle=2.5)
        ref = pin.integrate(pm, rb.pin_config(model, q), 0.7 * rb.np64(v))
        close(integrate(model, q, 0.7 * v), model.q_from_pinocchio(torch.tensor(ref)), 1e-14)


def test_integrate_spherical_composes_rotations():
    _, _, model = rb.tree("serial_spherical", seed=27)
    q, v, _ = rb.random_state(model, 28, batch=(5,))
    from torchcmtm.spatial import so3_exp

    out = integrate(model, q, v)
    for k in range(model.n_links):
        sl = slice(3 * k, 3 * k + 3)
        close(so3_exp(out[..., sl]), so3_exp(q[..., sl]) @ so3_exp(v[..., sl]), 1e-14)


@pytest.mark.parametrize("name", ["solo12", "talos_reduced", *rb.TREES])
def test_difference_matches_pinocchio_and_inverts_integrate(name):
    """pin.difference (continuous joints wrapped, spherical and free joints by the SO(3) and
    SE(3) logarithms); difference(q0, integrate(q0, v)) = v for rotations below pi, and
    integrate(q0, difference(q0, q1)) is q1's configuration."""
    if name in rb.TREES:
        _, pm, model = rb.tree(name, seed=30)
    else:
        pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    q0, _, _ = rb.random_state(model, 31, batch=(4,))
    q1, _, _ = rb.random_state(model, 32, batch=(4,))
    d = difference(model, q0, q1)
    assert d.shape == (4, model.nv)
    for k in range(4):
        close(d[k], pin.difference(pm, rb.pin_config(model, q0[k]), rb.pin_config(model, q1[k])),
              1e-14)
    close(difference(model, q1, integrate(model, q0, d)), torch.zeros_like(d), 1e-14)
    v = rb.random_state(model, 33, batch=(4,), max_angle=3.0)[0]
    if model.joint_types[0] == JointType.FREE:
        v[..., :3] *= 3.0
    close(difference(model, q0, integrate(model, q0, v)), v, 1e-13)


def test_difference_is_smooth_at_zero_and_across_the_wrap_of_integrate():
    """d difference(q0, q0 (+) v) / dv = E at v = 0 (finite at q1 = q0); a base turning in
    place past yaw pi, where integrate's rotation vector jumps, has the same step every
    time; shapes broadcast; arguments are named."""
    model = rb.torch_model("solo12")
    q0 = rb.random_state(model, 34)[0]
    J = torch.func.jacrev(lambda v: difference(model, q0, integrate(model, q0, v)))(
        torch.zeros(model.nv, dtype=F64))
    close(J, torch.eye(model.nv, dtype=F64), 1e-14)
    q = torch.zeros(model.nq, dtype=F64)
    step = torch.zeros(model.nv, dtype=F64)
    step[5] = 0.05                                              # yaw rate 0.05 per step
    yaw = []
    for _ in range(80):                                         # 4 rad: past pi
        nxt = integrate(model, q, step)
        close(difference(model, q, nxt), step, 1e-14)
        yaw.append(float(nxt[5]))
        q = nxt
    assert max(yaw) > 3.0 and min(yaw) < -2.0                  # the coordinates jumped
    qs = rb.random_state(model, 35, batch=(3, 1))[0]
    assert difference(model, qs, q0).shape == (3, 1, model.nv)
    with pytest.raises(ValueError, match=r"q1 must have shape \(\*B, 18\) .*q_from_pinocchio"):
        difference(model, q0, torch.zeros(19, dtype=F64))
    with pytest.raises(ValueError, match=r"\bq0 must have shape"):
        difference(model, torch.zeros(3, dtype=F64), q0)
    with pytest.raises(TypeError, match="q1 must be a torch.Tensor"):
        difference(model, q0, q0.tolist())


def _double_pendulum():
    b = ModelBuilder(name="double_pendulum")
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute", axis=(0, 1, 0), mass=1.0, com=(0, 0, -0.5),
                inertia=torch.eye(3, dtype=F64) * 1e-2)
    b.add_joint("j2", "l1", "l2", "revolute", axis=(0, 1, 0), p=(0, 0, -1.0), mass=0.7,
                com=(0, 0, -0.4), inertia=torch.eye(3, dtype=F64) * 5e-3)
    return b.build()


def _energy(model, q, qd, g=9.81):
    M = mass_matrix(model, q)
    kinetic = 0.5 * (qd[..., None, :] @ M @ qd[..., :, None])[..., 0, 0]
    return kinetic + model.mass.sum() * g * center_of_mass(model, q)[..., 2]


def test_rollout_energy_of_a_double_pendulum_over_one_swing():
    """Over one swing the semi-implicit scheme's energy error stays below 0.6 % of m g l and
    5x below explicit Euler's.  It is not symplectic where M depends on q (it updates the
    velocity, not the momentum), so no bound over long times is claimed."""
    model = _double_pendulum()
    q0 = torch.tensor([[0.5, -0.3], [0.8, 0.3], [0.3, 0.6]], dtype=F64)
    qd0 = torch.tensor([[0.0, 0.0], [0.5, -0.5], [0.0, 1.0]], dtype=F64)
    dt, steps = 5e-3, 400                                  # 2 s, about one swing period
    tau = torch.zeros(3, steps, 2, dtype=F64)
    traj = rollout(model, q0, qd0, tau, dt)
    assert traj.q.shape == (3, steps + 1, 2) and traj.qdd.shape == (3, steps, 2)
    E = _energy(model, traj.q, traj.qd)
    err = (E - E[:, :1]).abs().amax(-1)
    scale = 9.81 * float(model.mass.sum())                 # m g l, l = 1
    assert (err < 0.006 * scale).all(), err
    q, qd, qs, qds = q0, qd0, [q0], [qd0]
    for _ in range(steps):
        q, qd = q + dt * qd, qd + dt * forward_dynamics(model, q, qd, tau[:, 0])
        qs.append(q)
        qds.append(qd)
    E_explicit = _energy(model, torch.stack(qs, -2), torch.stack(qds, -2))
    err_explicit = (E_explicit - E[:, :1]).abs().amax(-1)
    assert (err_explicit > 5 * err).all(), (err, err_explicit)


@pytest.mark.parametrize("loads", [False, True], ids=["earth_gravity", "gravity_and_f_ext"])
def test_rollout_matches_pinocchio_scheme(loads):
    """The same semi-implicit scheme with pin.aba and pin.integrate (free-flyer solo12);
    with a tilted gravity and constant external wrenches, set on Pinocchio's side too."""
    pm, model = pin.Model(rb.cached_pin_model("solo12")), rb.torch_model("solo12")
    q0, qd0, _ = rb.random_state(model, 29)
    g = torch.Generator().manual_seed(30)
    steps, dt = 40, 5e-3
    tau = torch.randn(steps, model.nv, generator=g, dtype=F64)
    kw, forces = {}, ()
    if loads:
        gravity = torch.tensor([0.8, -0.5, -4.0], dtype=F64)
        f_ext = 0.1 * torch.randn(model.n_links, 6, generator=g.manual_seed(31), dtype=F64)
        pm.gravity = pin.Motion(rb.np64(gravity), np.zeros(3))
        kw, forces = dict(gravity=gravity, f_ext=f_ext), (rb.pin_forces(f_ext),)
    traj = rollout(model, q0, qd0, tau, dt, **kw)
    data = pm.createData()
    qp, v = rb.pin_config(model, q0), rb.np64(qd0)
    for k in range(steps):
        a = pin.aba(pm, data, qp, v, rb.np64(tau[k]), *forces)
        v = v + dt * a
        qp = pin.integrate(pm, qp, dt * v)
        close(traj.qdd[k], a, 1e-11)
    close(traj.q[-1], model.q_from_pinocchio(torch.tensor(qp)), 1e-12)
    close(traj.qd[-1], v, 1e-11)


def test_rollout_with_wrenches_of_time_and_state_matches_pinocchio():
    """A callable f_ext: a damper on the free base (its wrench from the base's local twist,
    ``qd[:6]``) plus a wrench on a lower leg that turns with the step index, on solo12 against
    the same scheme with pin.aba and the same wrenches; the rollout returns the torques it
    applied."""
    pm, model = pin.Model(rb.cached_pin_model("solo12")), rb.torch_model("solo12")
    q0, qd0, _ = rb.random_state(model, 41)
    g = torch.Generator().manual_seed(42)
    steps, dt = 30, 5e-3
    tau = torch.randn(steps, model.nv, generator=g, dtype=F64)
    damping = torch.tensor([3.0, 2.0, 4.0, 0.5, 0.3, 0.4], dtype=F64)
    foot = model.link_index("FR_LOWER_LEG")
    push = torch.tensor([0.0, 1.5, -2.0, 0.1, 0.0, 0.2], dtype=F64)

    def wrenches(k, q, qd):
        f = torch.zeros(q.shape[:-1] + (model.n_links, 6), dtype=F64)
        f[..., 0, :] = -damping * qd[..., :6]
        f[..., foot, :] = math.cos(0.3 * k) * push
        return f

    traj = rollout(model, q0, qd0, tau, dt, f_ext=wrenches)
    close(traj.tau, tau, 0)
    data = pm.createData()
    qp, v = rb.pin_config(model, q0), rb.np64(qd0)
    for k in range(steps):
        f = wrenches(k, model.q_from_pinocchio(torch.tensor(qp)), torch.tensor(v))
        a = pin.aba(pm, data, qp, v, rb.np64(tau[k]), rb.pin_forces(f))
        v = v + dt * a
        qp = pin.integrate(pm, qp, dt * v)
        close(traj.qdd[k], a, 1e-11)
    close(traj.q[-1], model.q_from_pinocchio(torch.tensor(qp)), 1e-12)
    close(traj.qd[-1], v, 1e-11)
    constant = rollout(model, q0, qd0, tau, dt, f_ext=wrenches(0, q0, torch.zeros_like(qd0)))
    assert rb.rel_err(constant.q, traj.q) > 1e-6                 # the wrenches do change


def test_rollout_wrench_callable_errors_name_it():
    model, q0, qd0 = _pendulum_state((2,))
    L = model.n_links
    with pytest.raises(ValueError, match=r"f_ext\(k, q, qd\) must be a tensor of shape "
                                         rf"\(\*B, n_links, 6\) = \(\*B, {L}, 6\), "
                                         rf"got \({L + 1}, 6\)"):
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=2,
                f_ext=lambda k, q, qd: torch.zeros(L + 1, 6, dtype=F64))
    with pytest.raises(ValueError, match=r"f_ext\(k, q, qd\) has batch shape \(3,\), which "
                                         r"does not broadcast with the batch shape \(2,\)"):
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=2,
                f_ext=lambda k, q, qd: torch.zeros(3, L, 6, dtype=F64))
    with pytest.raises(TypeError, match=r"f_ext\(k, q, qd\) must have the model's dtype"):
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=2,
                f_ext=lambda k, q, qd: torch.zeros(L, 6, dtype=torch.float32))
    with pytest.raises(ValueError, match="gravity"):         # checked before any step
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=0, gravity=[1.0, 2.0],
                f_ext=lambda k, q, qd: torch.zeros(L, 6, dtype=F64))
    with pytest.raises(ValueError, match=r"f_ext\(k, q, qd\) has batch shape \(3,\)"):
        rollout(model, q0[0], qd0[0], _zero_torque, 1e-2, n_steps=1,   # gravity's batch (2,)
                gravity=torch.tensor([[0.0, 0.0, -9.81], [0.0, 1.0, -9.0]], dtype=F64),
                f_ext=lambda k, q, qd: torch.zeros(3, L, 6, dtype=F64))
    calls = []
    rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=3,
            f_ext=lambda k, q, qd: calls.append(k) or torch.zeros(L, 6, dtype=F64))
    assert calls == [0, 1, 2]


@pytest.mark.parametrize("n_steps", [0, 1])
def test_rollout_batch_comes_from_every_input_also_without_steps(n_steps):
    """The state, the torques, gravity, f_ext and the model's parameters all set the batch
    of every field, with no steps as with one."""
    model, q0, qd0 = _pendulum_state()
    L = model.n_links
    cases = {
        (3,): dict(model=model.replace(mass=model.mass * torch.tensor([[1.0], [2.0], [3.0]],
                                                                      dtype=F64))),
        (2,): dict(gravity=torch.tensor([[0.0, 0.0, -9.81], [0.0, 1.0, -9.0]], dtype=F64)),
        (4,): dict(f_ext=torch.zeros(4, L, 6, dtype=F64)),
        (5,): dict(tau=torch.zeros(5, n_steps, model.nv, dtype=F64)),
    }
    for batch, kw in cases.items():
        m, tau = kw.pop("model", model), kw.pop("tau", torch.zeros(n_steps, model.nv,
                                                                   dtype=F64))
        traj = rollout(m, q0, qd0, tau, 1e-2, **kw)
        assert traj.q.shape == batch + (n_steps + 1, model.nq), batch
        assert traj.qd.shape == batch + (n_steps + 1, model.nv)
        assert traj.qdd.shape == traj.tau.shape == batch + (n_steps, model.nv)


def test_rollout_controller_and_gradients():
    """A callable PD controller and a callable damping wrench on the second link; gradients
    w.r.t. the gains, the damping and q0 through the rollout with both backwards; the
    rollout's torques are the controller's outputs at the returned states."""
    model = _double_pendulum()
    gains = torch.tensor([20.0, 5.0], dtype=F64, requires_grad=True)
    damping = torch.tensor(0.7, dtype=F64, requires_grad=True)
    q0 = torch.tensor([0.4, -0.2], dtype=F64, requires_grad=True)
    qd0 = torch.zeros(2, dtype=F64)

    def pd(k, q, qd):
        return -gains[0] * q - gains[1] * qd

    def damper(k, q, qd):                    # a torque about the second joint's axis (y)
        f = torch.zeros(model.n_links, 6, dtype=F64)
        return f.index_put((torch.tensor([model.link_index("l2")]), torch.tensor([4])),
                           -damping * qd[..., 1:])

    out = []
    for analytical in (True, False):
        traj = rollout(model, q0, qd0, pd, 1e-2, n_steps=30, f_ext=damper,
                       analytical_grad=analytical)
        loss = traj.q[-1].square().sum() + 1e-3 * traj.tau.square().sum()  # effort too
        out.append((loss.detach(), *torch.autograd.grad(loss, (gains, damping, q0))))
    close(out[0][0], out[1][0], 1e-15)
    for a, b in zip(out[0][1:], out[1][1:]):
        close(a, b, 1e-11)
    assert float(out[0][2].abs()) > 1e-4                     # the wrench is in the graph
    # traj.tau carries its graph: the same loss with the torques recomputed from the states
    traj = rollout(model, q0, qd0, pd, 1e-2, n_steps=30, f_ext=damper)
    effort = sum(pd(k, traj.q[k], traj.qd[k]).square().sum() for k in range(30))
    again = torch.autograd.grad(traj.q[-1].square().sum() + 1e-3 * effort,
                                (gains, damping, q0))
    for a, b in zip(again, out[1][1:]):
        close(a, b, 1e-13)
    with torch.no_grad():
        close(traj.tau, torch.stack([pd(k, traj.q[k], traj.qd[k]) for k in range(30)]), 0)
    empty = rollout(model, q0, qd0, torch.zeros(0, 2, dtype=F64), 1e-2)
    assert empty.q.shape == (1, 2) and empty.qdd.shape == empty.tau.shape == (0, 2)
    assert math.isfinite(float(out[0][0]))


# --------------------------------------------------------------------------- argument checks


def _pendulum_state(batch=()):
    model = _double_pendulum()
    q0 = torch.full(batch + (2,), 0.3, dtype=F64)
    return model, q0, torch.zeros_like(q0)


def _zero_torque(k, q, qd):
    return torch.zeros_like(qd)


@pytest.mark.parametrize("n_steps, exc, pattern", [
    (-1, ValueError, "n_steps must be >= 0, got -1"),
    (2.5, TypeError, "n_steps must be an int, got 2.5"),
    ("2", TypeError, "n_steps must be an int, got '2'"),
    (True, TypeError, "n_steps must be an int, got True"),
    (torch.tensor(2.0), TypeError, "n_steps must be an int"),
], ids=["negative", "float", "str", "bool", "float_tensor"])
def test_rollout_n_steps_is_checked(n_steps, exc, pattern):
    model, q0, qd0 = _pendulum_state()
    with pytest.raises(exc, match=pattern):
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=n_steps)
    if exc is TypeError:                                     # also beside a tensor of torques
        with pytest.raises(exc, match=pattern):
            rollout(model, q0, qd0, torch.zeros(2, 2, dtype=F64), 1e-2, n_steps=n_steps)


@pytest.mark.parametrize("dt, exc, pattern", [
    (math.nan, ValueError, "dt must be a positive finite number, got nan"),
    (math.inf, ValueError, "dt must be a positive finite number, got inf"),
    (0.0, ValueError, "dt must be a positive finite number, got 0.0"),
    (-0.01, ValueError, "dt must be a positive finite number, got -0.01"),
    ("0.01", TypeError, "dt must be a positive number or a 0-d floating-point tensor, got "
                        "'0.01'"),
    ([0.01], TypeError, r"dt must be a positive number .*got \[0.01\]"),
    (None, TypeError, "dt must be a positive number .*got None"),
    (True, TypeError, "dt must be a positive number .*got True"),
    (torch.full((1,), 0.01, dtype=F64), TypeError, r"dt must be .*shape \(1,\)"),
    (torch.tensor(1), TypeError, r"dt must be .*dtype torch.int64"),
], ids=["nan", "inf", "zero", "negative", "str", "list", "none", "bool", "vector_tensor",
        "int_tensor"])
def test_rollout_dt_is_checked(dt, exc, pattern):
    model, q0, qd0 = _pendulum_state()
    with pytest.raises(exc, match=pattern):
        rollout(model, q0, qd0, _zero_torque, dt, n_steps=2)


def test_missing_velocities_are_refused_not_read_as_zeros():
    """integrate's increment and rollout's initial velocity are required: None was read as
    zeros (q unchanged, a start from rest) where the other functions refuse it."""
    model, q0, qd0 = _pendulum_state()
    with pytest.raises(TypeError, match=r"v must be a tensor of tangent increments .*got None"):
        integrate(model, q0, None)
    with pytest.raises(TypeError, match=r"qd0 must be a tensor of initial joint velocities"):
        rollout(model, q0, None, _zero_torque, 0.01, n_steps=2)


def test_rollout_tensor_dt_and_other_valid_steps():
    """A 0-d tensor dt works (and carries a gradient); integer-like n_steps and dt work."""
    model, q0, qd0 = _pendulum_state((3,))
    ref = rollout(model, q0, qd0, _zero_torque, 0.01, n_steps=5)
    dt = torch.tensor(0.01, dtype=F64, requires_grad=True)
    traj = rollout(model, q0, qd0, _zero_torque, dt, n_steps=5)
    close(traj.q.detach(), ref.q, 1e-15)
    (grad,) = torch.autograd.grad(traj.q[..., -1, :].sum(), dt)
    h = 1e-6
    ends = [rollout(model, q0, qd0, _zero_torque, 0.01 + s, n_steps=5).q[..., -1, :].sum()
            for s in (h, -h)]
    close(grad, (ends[0] - ends[1]) / (2 * h), 1e-6)
    for n in (np.int64(5), torch.tensor(5), 5):
        close(rollout(model, q0, qd0, _zero_torque, np.float64(0.01), n_steps=n).q, ref.q, 0)
    assert rollout(model, q0, qd0, _zero_torque, 1, n_steps=0).q.shape == (3, 1, 2)
    with check_finite(), pytest.raises(ValueError, match="dt must be positive and finite"):
        rollout(model, q0, qd0, _zero_torque, torch.tensor(math.nan, dtype=F64), n_steps=1)


@pytest.mark.parametrize("case, exc, pattern", [
    ("q0_width", ValueError, r"q0 must have shape \(\*B, 2\)"),
    ("qd0_width", ValueError, r"qd0 must have shape \(\*B, 2\)"),
    ("q0_list", TypeError, "q0 must be a torch.Tensor"),
    ("qd0_dtype", TypeError, "qd0 has dtype torch.float32"),
    ("tau_list", TypeError, r"tau must be a tensor of shape \(\*B, T, 2\) or a callable"),
], ids=lambda x: x if isinstance(x, str) and " " not in x else "")
def test_rollout_names_its_arguments(case, exc, pattern):
    model, q0, qd0 = _pendulum_state()
    tau = torch.zeros(3, 2, dtype=F64)
    args = {"q0_width": (q0[:1], qd0, tau), "qd0_width": (q0, qd0[:1], tau),
            "q0_list": ([0.3, 0.3], qd0, tau), "qd0_dtype": (q0, qd0.float(), tau),
            "tau_list": (q0, qd0, [[0.0, 0.0]] * 3)}[case]
    with pytest.raises(exc, match=pattern):
        rollout(model, *args, 1e-2)


def test_integrate_names_v():
    model, q, _ = _pendulum_state()
    with pytest.raises(ValueError, match=r"v must have shape \(\*B, 2\)"):
        integrate(model, q, torch.zeros(3, dtype=F64))
    with pytest.raises(TypeError, match="v must be a torch.Tensor"):
        integrate(model, q, [0.0, 0.0])
    with pytest.raises(ValueError, match=r"q, v and the model's parameters .*q \(2,\), "
                                         r"v \(3,\)"):
        integrate(model, torch.zeros(2, 2, dtype=F64), torch.zeros(3, 2, dtype=F64))


TAU_BROADCAST = r"tau has batch shape \(3,\), which does not broadcast with the batch shape " \
    r"\(2,\) of the state"
FD_CALLS = {
    "forward_dynamics": lambda m, q, qd, tau, **kw: forward_dynamics(m, q, qd, tau, **kw),
    "derivatives": lambda m, q, qd, tau, **kw: forward_dynamics_derivatives(m, q, qd, tau, **kw),
    "derivatives_q": lambda m, q, qd, tau, **kw: forward_dynamics_derivatives(
        m, q, qd, tau, coords="q", **kw),
    "ad": lambda m, q, qd, tau, **kw: forward_dynamics_ad(m, q, qd, tau, **kw),
    "ad_plain": lambda m, q, qd, tau, **kw: forward_dynamics_ad(m, q, qd, tau,
                                                                analytical_grad=False, **kw),
    "ad_q": lambda m, q, qd, tau, **kw: forward_dynamics_ad(m, q, qd, tau, coords="q", **kw),
    "layer": lambda m, q, qd, tau, gravity=(0.0, 0.0, -9.81), f_ext=None: ForwardDynamics(
        m, gravity=gravity)(q, qd, tau, f_ext),
}


@pytest.mark.parametrize("call", list(FD_CALLS))
def test_tau_batch_that_does_not_broadcast(call):
    model = rb.torch_model("solo12")
    q, qd, tau = rb.random_state(model, 40, batch=(3,))
    with pytest.raises(ValueError, match=TAU_BROADCAST):
        FD_CALLS[call](model, q[:2], qd[:2], tau)
    out = FD_CALLS[call](model, q[:1], qd[:1], tau)                       # (1,) with (3,)
    assert (out if isinstance(out, torch.Tensor) else out.qdd).shape == (3, model.nv)


@pytest.mark.parametrize("load", ["gravity", "f_ext"])
@pytest.mark.parametrize("call", list(FD_CALLS))
def test_loads_whose_batch_conflicts_with_the_torques(call, load):
    """Gravity or f_ext that broadcast with the state but not with the torques' batch are
    refused by name (the inverse dynamics alone sees only the state's batch)."""
    model = rb.torch_model("ur5")
    q, qd, tau = rb.random_state(model, 41, batch=(2,))
    kwargs = {"gravity": dict(gravity=torch.zeros(3, 3, dtype=F64)),
              "f_ext": dict(f_ext=torch.zeros(3, model.n_links, 6, dtype=F64))}[load]
    with pytest.raises(ValueError, match=rf"{load} has batch shape \(3,\), which does not "
                                         r"broadcast with the batch shape \(2,\)"):
        FD_CALLS[call](model, q[0], qd[0], tau, **kwargs)


def test_rollout_checks_its_loads_and_dt_before_any_step():
    model, q0, qd0 = _pendulum_state()
    no_steps = torch.zeros(0, 2, dtype=F64)
    with pytest.raises(TypeError, match="gravity must be a tensor or a sequence of 3 numbers"):
        rollout(model, q0, qd0, no_steps, 1e-2, gravity="down")
    with pytest.raises(ValueError, match=r"gravity must have shape \(\*B, 3\)"):
        rollout(model, q0, qd0, no_steps, 1e-2, gravity=[1.0, 2.0])
    with pytest.raises(ValueError, match="f_ext must be a tensor of shape"):
        rollout(model, q0, qd0, _zero_torque, 1e-2, n_steps=0, f_ext=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="dt must be a positive finite number, got 1000"):
        rollout(model, q0, qd0, no_steps, 10 ** 400)


def test_forward_dynamics_layer_in_q_coordinates_near_angle_two_pi():
    """qddot of the layer at rotation angle 2 pi - 1e-4 comes from the given qdot, not from
    one recovered from psi: the round trip tau -> qddot stays at 1e-9 (6e-8 before)."""
    model = rb.build_torch(rb.random_spec(["spherical", "revolute"], [-1, 0], seed=1,
                                          n_frames=0))
    axis = torch.tensor([0.48, -0.6, 0.64], dtype=F64)
    q = torch.cat(((2 * math.pi - 1e-4) * axis, torch.tensor([0.3], dtype=F64)))
    qdot = torch.tensor([0.3, -1.1, 0.7, 0.4], dtype=F64)
    qddot = torch.tensor([0.2, 0.5, -0.4, 0.3], dtype=F64)
    tau = inverse_dynamics(model, q, *velocity_from_qdot(model, q, qdot, qddot)).tau
    for analytical in (True, False):
        got = ForwardDynamics(model, coords="q", analytical_grad=analytical)(q, qdot, tau)
        assert float((got - qddot).abs().max()) < 1e-9
    # the analytical backward there (its derivatives chain through the same jet): 1.3e-10
    # from plain autograd when they recovered qdot from psi, 1.6e-14 now
    x = [t.clone().requires_grad_() for t in (q, qdot, tau)]
    w = torch.tensor([0.3, -0.7, 0.2, 0.9], dtype=F64)
    g_a, g_p = (torch.autograd.grad((ForwardDynamics(model, coords="q", analytical_grad=a)(
        *x) * w).sum(), x) for a in (True, False))
    assert max(rb.rel_err(a, b) for a, b in zip(g_a, g_p)) < 1e-12


def test_rollout_tau_batch_that_does_not_broadcast():
    model, q0, qd0 = _pendulum_state((2,))
    with pytest.raises(ValueError, match=r"tau has batch shape \(3,\), which does not "
                                         r"broadcast with the batch shape \(2,\)"):
        rollout(model, q0, qd0, torch.zeros(3, 4, 2, dtype=F64), 1e-2)
    with pytest.raises(ValueError, match=r"tau\(k, q, qd\) has batch shape \(3,\), which does "
                                         r"not broadcast with the batch shape \(2,\)"):
        rollout(model, q0, qd0, lambda k, q, qd: torch.zeros(3, 2, dtype=F64), 1e-2, n_steps=2)
    traj = rollout(model, q0[:1], qd0[:1], torch.zeros(3, 4, 2, dtype=F64), 1e-2)
    assert traj.q.shape == (3, 5, 2)


def test_singular_mass_matrix_gives_nan_and_leaves_other_samples():
    """A DoF that moves no mass makes M singular: that sample's accelerations are all NaN (as
    documented), while a regular sample of the same parameter batch is finite and inverts
    the inverse dynamics."""
    b = ModelBuilder()
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "revolute", axis=(0, 0, 1), mass=1.0, com=(0.5, 0, 0),
                inertia=torch.eye(3, dtype=F64) * 1e-2)
    b.add_joint("j2", "l1", "l2", "revolute", axis=(0, 1, 0), p=(1, 0, 0))
    base = b.build()
    # sample 0: link 2 massless (singular M); sample 1: link 2 with mass and inertia
    mass = torch.tensor([[1.0, 0.0], [1.0, 0.5]], dtype=F64)
    com = base.com.clone()
    com[1] = torch.tensor([0.3, 0.0, 0.1], dtype=F64)
    inertia = base.inertia.expand(2, -1, -1, -1).clone()
    inertia[1, 1] = torch.eye(3, dtype=F64) * 1e-2
    model = base.replace(mass=mass, com=com, inertia=inertia)
    q, qd, tau = (torch.tensor(x, dtype=F64) for x in ([0.3, -0.2], [0.4, 0.1], [1.0, 0.5]))
    qdd = forward_dynamics(model, q, qd, tau)
    assert torch.isnan(qdd[0]).all(), qdd
    assert torch.isfinite(qdd[1]).all()
    one = base.replace(mass=mass[1], com=com, inertia=inertia[1])
    close(inverse_dynamics(one, q, qd, qdd[1]).tau, tau, 1e-13)


def _graph_names(t: torch.Tensor) -> set[str]:
    """Names of the autograd nodes that ``t`` depends on."""
    seen, todo, names = set(), [t.grad_fn], set()
    while todo:
        fn = todo.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        names.add(type(fn).__name__)
        todo.extend(f for f, _ in fn.next_functions)
    return names


def test_rollout_analytical_grad_uses_the_analytical_backward():
    """analytical_grad=True puts the forward-dynamics Function in the rollout's graph (False
    does not), with the same gradient: the gradient tests alone could not tell if the
    analytical backward were bypassed."""
    _, _, model = rb.tree("serial_spherical", seed=2)
    q0, qd0, _ = rb.random_state(model, 3)
    q0.requires_grad_()
    tau = torch.zeros(4, model.nv, dtype=F64)
    grads = []
    for analytical in (True, False):
        traj = rollout(model, q0, qd0, tau, 1e-2, analytical_grad=analytical)
        names = _graph_names(traj.q[-1])
        assert ("ForwardDynamicsFunctionBackward" in names) == analytical, names
        grads.append(torch.autograd.grad(traj.q[-1].square().sum(), q0)[0])
    close(*grads, 1e-12)


@pytest.mark.parametrize("dtype, tol", [(F64, 1e-14), (torch.float32, 1e-6)],
                         ids=["float64", "float32"])
def test_a_free_base_far_from_the_origin_loses_no_digits(dtype, tol):
    """Translation invariance: with the base 1 km away the joint-space and local results
    equal those at the origin, in float32 too, and Pinocchio's (local-frame) aba; the
    world-frame algorithms start their pose chain at the first link's origin.  (With world
    positions centred after the chain, float32 forward dynamics of talos_reduced was 2.6e-2
    off at 1 km and the mass matrix 4.7e-5; about the world origin, 4e-8 from aba in
    float64 here.)"""
    pm = rb.cached_pin_model("solo12")
    model = rb.torch_model("solo12").to(dtype)
    q, qd, tau = rb.random_state(model, 40, batch=(3,), dtype=dtype)
    w = torch.randn(3, model.nv, generator=torch.Generator().manual_seed(41), dtype=dtype)
    far = q.clone()
    offset = torch.tensor([1000.0, -700.0, 300.0], dtype=dtype)
    far[:, :3] += offset
    feet = ["FL_FOOT", "HR_FOOT"]

    def results(q):
        x = q.clone().requires_grad_()
        layer_grad = torch.autograd.grad((InverseDynamics(model)(x, qd, tau) * w).sum(), x)[0]
        return (mass_matrix(model, q), forward_dynamics(model, q, qd, tau),
                *forward_dynamics_derivatives(model, q, qd, tau)[1:],
                *torque_jacobian(model, q, qd, tau), *torque_vjp(model, q, qd, tau, w),
                centroidal_momentum(model, q, qd, tau).A,
                centroidal_derivatives(model, q, qd, tau).dhdot.dq,
                joint_torque_regressor(model, q, qd, tau), layer_grad,
                *frame_motion_jacobian(model, feet, q, qd, tau),
                classical_acceleration_jacobian(model, feet, q, qd, tau).dq,
                joint_wrench_jacobian(model, q, qd, tau).dq,
                link_force_jacobian(model, q, qd, tau).dq)

    for a, b in zip(results(far), results(q)):
        close(a, b, tol)
    com = centroidal_momentum(model, far).com - centroidal_momentum(model, q).com
    close(com, (far[:, :3] - q[:, :3]), 10 * tol)
    if dtype != F64:
        return
    data = pm.createData()
    qdd = forward_dynamics(model, far, qd, tau)
    for k in range(3):
        close(qdd[k], pin.aba(pm, data, rb.pin_config(model, far[k]), rb.np64(qd[k]),
                              rb.np64(tau[k])), 1e-12)


def test_half_precision_models_and_mismatched_dt_are_named():
    """torch's Cholesky has no float16/bfloat16 kernel: forward dynamics says so instead of
    raising NotImplementedError from inside; a dt tensor of another dtype is refused as the
    other inputs are (a float32 dt of 1e-3 is 1.0000000475e-3)."""
    model, q0, qd0 = _pendulum_state((2,))
    for dtype in (torch.float16, torch.bfloat16):
        half = model.to(dtype)
        with pytest.raises(TypeError, match=rf"float32 or float64 model .* {dtype}"):
            forward_dynamics(half, q0.to(dtype), qd0.to(dtype), torch.zeros_like(q0, dtype=dtype))
    with pytest.raises(TypeError, match="dt has dtype torch.float32, but the model has "
                                        "torch.float64"):
        rollout(model, q0, qd0, _zero_torque, torch.tensor(1e-3), n_steps=2)
