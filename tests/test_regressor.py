"""Inertial-parameter regressors: parameters vs Inertia.toDynamicParameters, the torque
regressor vs computeJointTorqueRegressor, Y pi == inverse dynamics (torques and joint
wrenches), Y == autograd of inverse dynamics w.r.t. pi, the 6x10 link block; shapes; base
parameters (a hand-derived planar arm, the SVD rank, new states)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch
from torch.func import jacfwd

from torchcmtm import Model, ModelBuilder, check_finite, inverse_dynamics
from torchcmtm.regressor import (
    _random_states,
    base_columns,
    base_parameters,
    inertia_from_parameters,
    inertial_parameters,
    joint_torque_regressor,
    joint_wrench_regressor,
    link_regressor,
)
from torchcmtm.spatial import inertia_matrix, motion_cross, so3_exp

F64 = torch.float64
ROBOTS = ["panda", "solo12", "talos_reduced"]


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


@pytest.mark.parametrize("name", ROBOTS)
def test_parameters_match_to_dynamic_parameters(name):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    ref = np.concatenate([pm.inertias[i].toDynamicParameters() for i in range(1, pm.njoints)])
    close(inertial_parameters(model), ref, 1e-15)


def test_inertia_from_parameters_gradient_is_finite_at_zero_mass():
    """A massless link takes the c = 0 branch; the other branch (h / m) must not put NaN
    into the gradient, as it is masked out of the value: there d c / d pi = 0 and the
    inertia is the identity map of its entries; the massive link's gradient is jacfwd's."""
    pi = torch.zeros(2, 10, dtype=torch.float64)
    pi[0] = torch.tensor([2.0, 0.2, -0.4, 0.6, 1.0, 0.1, 2.0, 0.2, 0.3, 3.0],
                         dtype=torch.float64)
    pi[1, 4], pi[1, 6], pi[1, 9] = 1.0, 2.0, 3.0                       # m = 0, h = 0
    pi = pi.flatten().requires_grad_()
    _, c, inertia = inertia_from_parameters(pi)
    (grad,) = torch.autograd.grad(c.sum() + inertia.sum(), pi)
    assert torch.isfinite(grad).all()
    # d sum(I) / d(Ixx, Ixy, Iyy, Ixz, Iyz, Izz): 1 on the diagonal, 2 off it
    expected = torch.tensor([0, 0, 0, 0, 1, 2, 1, 2, 2, 1], dtype=torch.float64)
    assert torch.equal(grad[10:], expected)

    def massive(p):
        _, c_, I_ = inertia_from_parameters(torch.cat((p, pi[10:].detach())))
        return c_.sum() + I_.sum()

    torch.testing.assert_close(grad[:10], jacfwd(massive)(pi[:10].detach()), rtol=1e-14,
                               atol=1e-14)


def test_inertia_from_parameters_round_trip():
    model = rb.torch_model("talos_reduced")
    m, c, inertia = inertia_from_parameters(inertial_parameters(model))
    close(m, model.mass, 0)
    close(c, model.com, 1e-15)
    close(inertia, model.inertia, 1e-14)
    # a massless link: com 0, the inertia about the origin is returned as it is
    pi = torch.zeros(2, 10, dtype=F64)
    pi[:, 4], pi[:, 6], pi[:, 9] = 1.0, 2.0, 3.0
    m, c, inertia = inertia_from_parameters(pi.flatten())
    assert torch.equal(c, torch.zeros(2, 3, dtype=F64))
    close(inertia, torch.diag(torch.tensor([1.0, 2.0, 3.0], dtype=F64)).expand(2, 3, 3), 0)
    with pytest.raises(ValueError, match="10 L"):
        inertia_from_parameters(torch.zeros(7, dtype=F64))


def test_inertia_from_parameters_inverts_negative_masses_and_copies():
    """Least-squares estimates can have negative masses: com = h / m still inverts them, so
    the model they build reproduces ``Y pi`` (before, h was dropped for m <= 0); a massless
    link with a first moment is refused under check_finite; the mass is not a view of pi."""
    model = rb.torch_model("panda")
    pi = inertial_parameters(model).clone()
    pi[30], pi[40] = -0.5, -1e-3                                 # masses of links 3 and 4
    back = model.replace(**dict(zip(("mass", "com", "inertia"), inertia_from_parameters(pi))))
    close(inertial_parameters(back), pi, 1e-13)
    q, qd, qdd = _random_states(model, 3, torch.Generator().manual_seed(0))
    Y = joint_torque_regressor(model, q, qd, qdd)
    close(inverse_dynamics(back, q, qd, qdd).tau, Y @ pi, 1e-12)
    m = inertia_from_parameters(pi)[0]
    m.add_(1.0)
    assert pi[30] == -0.5
    massless = torch.zeros(10, dtype=F64)
    massless[1] = 0.1
    inertia_from_parameters(massless)                            # h dropped, as documented
    with check_finite(), pytest.raises(ValueError, match="mass 0 has a nonzero first"):
        inertia_from_parameters(massless)


def test_link_regressor_is_the_rigid_body_equation():
    """Phi(v, vd) pi == M vd - [v .]^T M v (eq. 13) for random bodies and motions."""
    g = torch.Generator().manual_seed(0)
    n = 20
    v, vd = (torch.randn(n, 6, generator=g, dtype=F64) for _ in range(2))
    m = torch.rand(n, generator=g, dtype=F64) + 0.5
    c = torch.randn(n, 3, generator=g, dtype=F64)
    A = torch.randn(n, 3, 3, generator=g, dtype=F64)
    Ic = A @ A.mT
    M = inertia_matrix(m, c, Ic)
    f = (M @ vd[..., None] - motion_cross(v).mT @ M @ v[..., None])[..., 0]
    pi = inertial_parameters(_one_link_model(m, c, Ic))            # (n, 10)
    close((link_regressor(v, vd) @ pi[..., None])[..., 0], f, 1e-14)


def _one_link_model(mass, com, inertia) -> Model:
    """A one-link model with the batch of bodies ``mass (n,)``, ``com``, ``inertia``."""
    b = ModelBuilder()
    b.add_joint("j", "base", "l", "revolute")
    return b.build().replace(mass=mass[:, None], com=com[:, None], inertia=inertia[:, None])


@pytest.mark.parametrize("name", ROBOTS)
def test_torque_regressor_matches_pinocchio(name):
    pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    for seed in range(2):
        q, qd, qdd = rb.random_state(model, seed)
        ref = pin.computeJointTorqueRegressor(pm, pm.createData(), rb.pin_config(model, q),
                                              rb.np64(qd), rb.np64(qdd))
        close(joint_torque_regressor(model, q, qd, qdd), ref, 1e-14)


@pytest.mark.parametrize("gravity", [(0.0, 0.0, -9.81), (1.0, -2.0, -8.0), None],
                         ids=["default", "tilted", "none"])
@pytest.mark.parametrize("name", ROBOTS + list(rb.TREES))
def test_regressors_times_parameters_are_inverse_dynamics(name, gravity):
    model = rb.torch_model(name) if name in ROBOTS else rb.tree(name, seed=2)[2]
    q, qd, qdd = rb.random_state(model, 3, batch=(2,))
    pi = inertial_parameters(model)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity=gravity)
    close(joint_torque_regressor(model, q, qd, qdd, gravity=gravity) @ pi, dyn.tau, 1e-13)
    close(joint_wrench_regressor(model, q, qd, qdd, gravity=gravity) @ pi, dyn.f_joint, 1e-13)


@pytest.mark.parametrize("name", ["floating_branched", "branched_mixed"])
def test_regressors_are_autograd_of_inverse_dynamics(name):
    """ID is linear in pi, so jacfwd w.r.t. pi (through the model's mass, com, inertia) is Y."""
    _, _, model = rb.tree(name, seed=4)
    q, qd, qdd = rb.random_state(model, 5)
    pi = inertial_parameters(model)

    def dynamics(p):
        m, c, inertia = inertia_from_parameters(p)
        dyn = inverse_dynamics(model.replace(mass=m, com=c, inertia=inertia), q, qd, qdd)
        return dyn.tau, dyn.f_joint

    d_tau, d_f = jacfwd(dynamics)(pi)
    close(joint_torque_regressor(model, q, qd, qdd), d_tau, 1e-12)
    close(joint_wrench_regressor(model, q, qd, qdd), d_f, 1e-12)


def test_torque_rows_are_joint_axes_times_wrench_rows():
    """tau = K^T f_joint row by row (eq. 39): Y[r] = K_r^T Y_f[link(r)]."""
    _, _, model = rb.tree("floating_branched", seed=6)
    q, qd, qdd = rb.random_state(model, 7)
    Y = joint_torque_regressor(model, q, qd, qdd)
    Yf = joint_wrench_regressor(model, q, qd, qdd)
    ref = (model.K_dof[:, None, :] @ Yf[model.dof_link])[:, 0]
    close(Y, ref, 1e-14)
    # a link's parameters never act on the joints below it
    for r in range(model.nv):
        for k in range(model.n_links):
            if not model.ancestors[k, int(model.dof_link[r])]:
                assert torch.all(Y[r, 10 * k:10 * k + 10] == 0)


def test_batch_shapes_and_float32():
    model = rb.torch_model("solo12")
    q, qd, qdd = rb.random_state(model, 8, batch=(2, 3))
    Y = joint_torque_regressor(model, q, qd, qdd)
    Yf = joint_wrench_regressor(model, q, qd, qdd)
    assert Y.shape == (2, 3, model.nv, 10 * model.n_links)
    assert Yf.shape == (2, 3, model.n_links, 6, 10 * model.n_links)
    close(Y[1, 2], joint_torque_regressor(model, q[1, 2], qd[1, 2], qdd[1, 2]), 1e-15)
    close(Yf[0, 1], joint_wrench_regressor(model, q[0, 1], qd[0, 1], qdd[0, 1]), 1e-15)
    Y32 = joint_torque_regressor(model.to(torch.float32), q.float(), qd.float(), qdd.float())
    assert Y32.dtype == torch.float32
    close(Y32, Y, 1e-5)
    # batched model parameters (many robots): pi (*Bm, 10 L)
    scaled = model.replace(mass=model.mass * torch.tensor([[1.0], [2.0]], dtype=F64))
    assert inertial_parameters(scaled).shape == (2, 10 * model.n_links)


@pytest.mark.parametrize("field", ["mass", "com", "inertia"])
def test_inertial_parameters_of_one_batched_parameter(field):
    """A batch of robots in which one parameter alone carries the batch (it failed in
    torch.cat for com or inertia): each robot's pi is that of the robot on its own."""
    model = rb.torch_model("panda")
    scale = torch.tensor([1.0, 1.5], dtype=F64)
    value = getattr(model, field)
    batched = value * scale.reshape((2,) + (1,) * value.ndim)
    robots = model.replace(**{field: batched})
    pi = inertial_parameters(robots)
    assert pi.shape == (2, 10 * model.n_links)
    for k in range(2):
        one = inertial_parameters(model.replace(**{field: batched[k]}))
        assert torch.equal(pi[k], one)


def test_rotated_link_regressor_is_equivariant():
    """The world block A^{-T} Phi(v, vd) pi is frame independent: rotating the body and its
    motion together rotates the force (a check on the 6x10 block's structure)."""
    g = torch.Generator().manual_seed(9)
    v, vd = torch.randn(6, generator=g, dtype=F64), torch.randn(6, generator=g, dtype=F64)
    R = so3_exp(torch.randn(3, generator=g, dtype=F64))
    m = torch.tensor(1.3, dtype=F64)
    c = torch.randn(3, generator=g, dtype=F64)
    A = torch.randn(3, 3, generator=g, dtype=F64)
    Ic = A @ A.T
    pi = inertial_parameters(_one_link_model(m[None], c[None], Ic[None]))[0]
    pi_rot = inertial_parameters(_one_link_model(m[None], (R @ c)[None],
                                                   (R @ Ic @ R.T)[None]))[0]

    def rot6(x):
        return torch.cat((R @ x[:3], R @ x[3:]))

    f = link_regressor(v, vd) @ pi
    f_rot = link_regressor(rot6(v), rot6(vd)) @ pi_rot
    close(f_rot, rot6(f), 1e-14)


# --------------------------------------------------------------------------- argument checks


@pytest.mark.parametrize("pi, exc, pattern", [
    (torch.zeros(10, dtype=torch.long), TypeError,
     r"pi must be a floating-point tensor of shape \(\*, 10 L\) with L >= 1, got a "
     "torch.int64 tensor"),
    (torch.zeros(10, dtype=torch.bool), TypeError, "pi must be a floating-point tensor"),
    (torch.zeros(10, dtype=torch.complex128), TypeError, "pi must be a floating-point tensor"),
    ([0.0] * 10, TypeError, "pi must be a floating-point tensor .*got list"),
    (torch.tensor(1.0, dtype=F64), ValueError, r"pi must have shape \(\*, 10 L\) .*got \(\)"),
    (torch.zeros(2, 0, dtype=F64), ValueError, r"pi must have shape .*got \(2, 0\)"),
], ids=["long", "bool", "complex", "list", "0-d", "empty"])
def test_inertia_from_parameters_argument_errors(pi, exc, pattern):
    with pytest.raises(exc, match=pattern):
        inertia_from_parameters(pi)


def test_inertia_from_parameters_keeps_the_floating_dtype():
    pi = inertial_parameters(rb.torch_model("panda")).float()
    assert all(x.dtype == torch.float32 for x in inertia_from_parameters(pi))


@pytest.mark.parametrize("model", [None, "panda", rb.TREES], ids=["none", "str", "dict"])
def test_inertial_parameters_needs_a_model(model):
    with pytest.raises(TypeError, match="model must be a torchcmtm.Model, got"):
        inertial_parameters(model)


@pytest.mark.parametrize("v, vd, exc, pattern", [
    ([0.0] * 6, torch.zeros(6, dtype=F64), TypeError,
     r"v must be a floating-point tensor of shape \(\*, 6\), got list"),
    (torch.zeros(6, dtype=F64), torch.zeros(6, dtype=torch.long), TypeError,
     "vd must be a floating-point tensor .*torch.int64"),
    (torch.zeros(6, dtype=F64), torch.zeros(5, dtype=F64), ValueError,
     r"vd must have shape \(\*, 6\), got \(5,\)"),
    (torch.tensor(0.0, dtype=F64), torch.zeros(6, dtype=F64), ValueError,
     r"v must have shape \(\*, 6\), got \(\)"),
    (torch.zeros(6, dtype=F64), torch.zeros(6), TypeError,
     "v and vd must have one dtype and device"),
    (torch.zeros(2, 6, dtype=F64), torch.zeros(3, 6, dtype=F64), ValueError,
     r"v and vd have batch shapes that do not broadcast: v \(2,\), vd \(3,\)"),
], ids=["list", "long", "width", "0-d", "dtypes", "batch"])
def test_link_regressor_argument_errors(v, vd, exc, pattern):
    with pytest.raises(exc, match=pattern):
        link_regressor(v, vd)


# --- base parameters -----------------------------------------------------------------------


def _planar_2r(length: float = 0.8):
    """Two revolute joints about parallel z axes, the second at (length, 0, 0) of link 1."""
    g = torch.Generator().manual_seed(5)
    b = ModelBuilder(name="planar_2r")
    b.add_root("base")
    for name, parent, p in (("j1", "base", (0.0, 0.0, 0.0)), ("j2", "l1", (length, 0.0, 0.0))):
        R = so3_exp(torch.randn(3, generator=g, dtype=F64))
        moments = torch.tensor([0.05, 0.06, 0.08], dtype=F64)
        b.add_joint(name, parent, "l" + name[1], "revolute", axis=(0, 0, 1), p=p,
                    mass=float(1 + torch.rand((), generator=g)),
                    com=torch.randn(3, generator=g, dtype=F64) * 0.2,
                    inertia=R @ torch.diag(moments) @ R.T)
    return b.build()


@pytest.mark.parametrize("gravity", ["in_plane", "none", "along_the_axes"])
def test_base_parameters_of_a_planar_two_link_arm(gravity):
    """The base parameters of a planar 2R arm, derived by hand: link 1 only rotates about
    z, so of its parameters only ZZ1 and, through gravity in the plane, MX1 and MY1 act;
    link 2's mass acts only through its origin, which moves on a circle of radius l, as
    ``m2 l^2`` about joint 1 and, with gravity, as ``l m2`` next to MX1.  So with gravity in
    the plane ``ZZ1 + l^2 m2, MX1 + l m2, MY1, MX2, MY2, ZZ2`` (6); without gravity, or
    with gravity along the joint axes, ``ZZ1 + l^2 m2, MX2, MY2, ZZ2`` (4).  Indices in the
    regressor's column order ``[m, mc_x, mc_y, mc_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``
    per link."""
    length = 0.8
    model = _planar_2r(length)
    g = {"in_plane": (0.0, -9.81, 0.0), "none": None, "along_the_axes": (0.0, 0.0, -9.81)}
    bp = base_parameters(model, gravity=g[gravity], generator=torch.Generator().manual_seed(0))
    pi = inertial_parameters(model)
    m2, mx1, zz1 = pi[10], pi[1], pi[9]
    if gravity == "in_plane":
        assert bp.independent.tolist() == [1, 2, 9, 11, 12, 19]
        close(bp.reduce(pi), torch.stack((mx1 + length * m2, pi[2], zz1 + length ** 2 * m2,
                                          pi[11], pi[12], pi[19])), 1e-12)
    else:
        assert bp.independent.tolist() == [9, 11, 12, 19]
        close(bp.reduce(pi), torch.stack((zz1 + length ** 2 * m2, pi[11], pi[12], pi[19])),
              1e-12)
    assert sorted(bp.independent.tolist() + bp.dependent.tolist()) == list(range(20))
    beta = torch.zeros(bp.beta.shape, dtype=F64)         # only m2 acts, with MX1 and ZZ1
    rows, col = bp.independent.tolist(), bp.dependent.tolist().index(10)
    beta[rows.index(9), col] = length ** 2
    if gravity == "in_plane":
        beta[rows.index(1), col] = length
    close(bp.beta, beta, 1e-12)
    assert (bp.beta[beta == 0] == 0).all()               # rounding of exact zeros removed
    single = base_parameters(model.to(torch.float32), gravity=g[gravity])   # float64 inside
    assert single.independent.tolist() == bp.independent.tolist()
    assert single.beta.dtype == F64
    moved = bp.to(torch.float32)                         # to(device) moves all three
    assert moved.beta.dtype == torch.float32 and moved.independent.dtype == torch.int64
    close(moved.reduce(pi.float()), bp.reduce(pi), 1e-6)
    assert torch.equal(bp.to("cpu", dtype=torch.float32).beta, moved.beta)
    for bad in (torch.int64, "float32"):
        with pytest.raises(TypeError, match="floating-point torch.dtype"):
            bp.to(dtype=bad)


def test_base_parameters_draw_and_index_on_the_cpu_under_another_default_device():
    """The random states and the column indices are made on the CPU, as documented, also
    when torch.set_default_device names another device (the default would mix devices)."""
    model = rb.torch_model("ur5")
    want = base_parameters(model, generator=torch.Generator().manual_seed(3))
    torch.set_default_device("meta")
    try:
        got = base_parameters(model, generator=torch.Generator().manual_seed(3))
    finally:
        torch.set_default_device(None)
    assert torch.equal(got.independent, want.independent)
    assert torch.equal(got.dependent, want.dependent)
    close(got.beta, want.beta, 1e-12)


@pytest.mark.parametrize("name", ["panda", "solo12", "talos_reduced"])
def test_base_regressor_reproduces_the_torques_of_new_states(name):
    """On states that the base parameters were not computed from, ``Y_b pi_b`` is the
    inverse dynamics; their number is the rank of the stacked regressor by SVD."""
    model = rb.torch_model(name)
    bp = base_parameters(model, generator=torch.Generator().manual_seed(1))
    q, qd, qdd = rb.random_state(model, 7, batch=(40,))
    Y = joint_torque_regressor(model, q, qd, qdd)
    tau = inverse_dynamics(model, q, qd, qdd).tau
    close(bp.columns(Y) @ bp.reduce(inertial_parameters(model)), tau, 1e-10)
    close(Y[..., bp.dependent], bp.columns(Y) @ bp.beta, 1e-9)
    assert int(torch.linalg.matrix_rank(Y.flatten(0, 1))) == bp.independent.numel()
    assert int(torch.linalg.matrix_rank(bp.columns(Y).flatten(0, 1))) == bp.independent.numel()
    W = Y.flatten(0, 1)
    again = base_columns(W)                              # the same set from other states
    assert again.independent.tolist() == bp.independent.tolist()


def test_base_columns_of_a_regressor_with_friction_columns():
    """``[Y | diag(qd) | diag(sign(qd))]`` (viscous and Coulomb friction, 2 nv columns of the
    user's own): the inertial set is unchanged, every friction column is independent, and
    the base parameters of new states reproduce torques with friction."""
    model = rb.torch_model("ur5")
    q, qd, qdd = rb.random_state(model, 11, batch=(400,))

    def stacked(q, qd, qdd):
        Y = joint_torque_regressor(model, q, qd, qdd)
        return torch.cat((Y, torch.diag_embed(qd), torch.diag_embed(qd.sign())), dim=-1)

    W = stacked(q, qd, qdd)
    inertial = base_columns(joint_torque_regressor(model, q, qd, qdd).flatten(0, 1))
    bp = base_columns(W.flatten(0, 1))
    n = 10 * model.n_links
    assert bp.independent.tolist() == (inertial.independent.tolist()
                                       + list(range(n, n + 2 * model.nv)))
    assert bp.independent.numel() == int(torch.linalg.matrix_rank(W.flatten(0, 1)))
    fv, fc = torch.linspace(0.1, 0.6, model.nv, dtype=F64), torch.full((model.nv,), 0.3,
                                                                        dtype=F64)
    theta = torch.cat((inertial_parameters(model), fv, fc))
    q, qd, qdd = rb.random_state(model, 12, batch=(20,))
    tau = inverse_dynamics(model, q, qd, qdd).tau + fv * qd + fc * qd.sign()
    close(bp.columns(stacked(q, qd, qdd)) @ bp.reduce(theta), tau, 1e-10)


def _scaled(model, s: float):
    """The model with every length scaled by s (offsets, centres of mass; inertia by s^2)."""
    return model.replace(p_off=model.p_off * s, com=model.com * s,
                         inertia=model.inertia * s * s)


@pytest.mark.parametrize("name, scale", [("panda", 1e-3), ("solo12", 1e-2)])
def test_base_parameters_of_a_rescaled_robot(name, scale):
    """Lengths in millimetres or centimetres (columns of very different sizes): the same set,
    the same zero pattern of beta from other states, and ``Y_b pi_b`` still the torques to
    rounding (zeroing beta by the largest column instead dropped real entries: 1.1e-5)."""
    model = rb.torch_model(name)
    small = _scaled(model, scale)
    bp, again = (base_parameters(small, generator=torch.Generator().manual_seed(s))
                 for s in (2, 3))
    assert bp.independent.tolist() == base_parameters(model).independent.tolist()
    assert ((bp.beta == 0) == (again.beta == 0)).all()
    q, qd, qdd = rb.random_state(small, 8, batch=(30,))
    tau = inverse_dynamics(small, q, qd, qdd).tau
    Y = joint_torque_regressor(small, q, qd, qdd)
    close(bp.columns(Y) @ bp.reduce(inertial_parameters(small)), tau, 1e-12)
    pis = inertial_parameters(small) * torch.tensor([[1.0], [0.5], [2.0]], dtype=F64)
    close(bp.reduce(pis)[1], bp.reduce(pis[1]), 0)                 # batched parameters


@pytest.mark.parametrize("name", ["panda", "solo12"])
def test_base_parameters_of_a_float32_robot_scaled_up(name):
    """Lengths times 100 in float32: column norms 1e8 apart.  A zero test against the
    largest column norm (instead of the QR factor's largest diagonal entry) took 29 of
    panda's 90 columns for zero and gave 38 base parameters (2.2 % torque error)."""
    model = rb.torch_model(name)
    big = _scaled(model, 100.0).to(torch.float32)
    bp = base_parameters(big, generator=torch.Generator().manual_seed(0))
    assert bp.independent.tolist() == base_parameters(model).independent.tolist()


def test_base_columns_raises_its_ordering_tolerance_only_past_the_rank():
    """Columns in order, one nearly in the span of those before it (2e-8) and one weakly
    independent (1e-7): as many columns as the rank, no error (a rule that also required the
    chosen columns to be well conditioned raised here)."""
    W = torch.zeros(10, 5, dtype=F64)
    W[0, 0] = W[0, 1] = W[1, 2] = W[2, 3] = W[2, 4] = 1.0
    W[1, 1], W[3, 4] = 2e-8, 1e-7
    bp = base_columns(W)
    assert bp.independent.numel() == int(torch.linalg.matrix_rank(W)) == 4
    close(W[:, bp.independent] @ bp.beta, W[:, bp.dependent], 1e-6)


def test_base_parameters_of_a_float32_model_and_random_states_within_limits():
    """A float32 model's rounding is not taken for a combination (tol of its dtype: with
    float64's, panda without gravity had 49 instead of 47); the sampled states respect the
    joint limits."""
    model = rb.torch_model("panda")
    ref = base_parameters(model, gravity=None)
    single = base_parameters(model.to(torch.float32), gravity=None)
    assert single.independent.tolist() == ref.independent.tolist()
    g32 = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float32)
    assert base_parameters(model.to(torch.float32), gravity=g32).independent.numel() == 51
    q, _, _ = _random_states(model, 500, torch.Generator().manual_seed(0))
    assert ((q >= model.q_lower) & (q <= model.q_upper)).all()
    spread = (q.amax(0) - q.amin(0)) / (model.q_upper - model.q_lower)
    assert (spread > 0.9).all()


def test_base_parameters_of_a_humanoid_with_hands():
    """Romeo (56 links, fingers): the QR factor's diagonal chose 417 columns of a regressor of
    rank 395, singular together (cond 1e16, Y_b pi_b 56 % from Y pi).  Now as many as the
    rank of the regressor of other states, well conditioned, and exact."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # massless links, its inertias
        model = Model.from_urdf(rb.robots_dir() / "romeo_description/urdf/romeo.urdf",
                                floating_base=True, check_inertia=False)
    bp = base_parameters(model, generator=torch.Generator().manual_seed(0))
    q, qd, qdd = _random_states(model, 120, torch.Generator().manual_seed(7))
    Y = joint_torque_regressor(model, q, qd, qdd)
    W, pi = Y.flatten(0, 1), inertial_parameters(model)
    assert bp.independent.numel() == int(torch.linalg.matrix_rank(W)) == 395
    assert torch.linalg.cond(bp.columns(W)) < 1e3                        # measured 183
    close(bp.columns(Y) @ bp.reduce(pi), Y @ pi, 1e-12)


def test_base_parameters_argument_errors():
    model = _planar_2r()
    with pytest.raises(ValueError, match="n_samples must be at least 40 L / nv = 40"):
        base_parameters(model, n_samples=39)
    assert base_parameters(model, n_samples=40).independent.numel() == 4   # g along z
    with pytest.raises(TypeError, match="n_samples must be an int"):
        base_parameters(model, n_samples=10.0)
    with pytest.raises(ValueError, match="parameter batch"):
        base_parameters(model.replace(mass=model.mass.expand(3, -1)))
    with pytest.raises(ValueError, match="base_parameters needs a model with data .* meta"):
        base_parameters(model.to(device="meta"))
    with pytest.raises(TypeError, match="generator must be a torch.Generator"):
        base_parameters(model, generator=0)
    with pytest.raises(ValueError, match=r"gravity must be one vector \(3,\) or None, got a "
                                         r"batch of shape \(2,\)"):
        base_parameters(model, gravity=torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"W must be a stacked regressor \(n, p\) with p >= 1 "
                                         r"columns and at least as many rows as columns"):
        base_columns(torch.zeros(5, 20, dtype=F64))
    with pytest.raises(ValueError, match=r"flatten\(0, -2\)"):
        base_columns(torch.zeros(30, 2, 20, dtype=F64))
    with pytest.raises(ValueError, match=r"p >= 1 columns"):
        base_columns(torch.zeros(30, 0, dtype=F64))
    with pytest.raises(TypeError, match=r"W must be a float32 or float64 tensor \(n, p\)"):
        base_columns(torch.zeros(30, 7, dtype=torch.float16))
    with pytest.raises(TypeError, match=r"W must be a float32 or float64 tensor .* got list"):
        base_columns([[0.0]])
    with pytest.raises(ValueError, match=r"tol must be in \(0, 1\)"):
        base_columns(torch.randn(30, 20, dtype=F64), tol=0.0)
    W = torch.randn(30, 20, dtype=F64)
    W[3, 4] = math.nan
    with pytest.raises(ValueError, match="W contains NaN or Inf values"):
        base_columns(W)
    with pytest.raises(ValueError, match="W must be a tensor with data .* meta"):
        base_columns(torch.zeros(30, 20, dtype=F64, device="meta"))
    for half in (torch.float16, torch.bfloat16):        # bfloat16: 33 of 36 ur5 columns
        with pytest.raises(TypeError, match="needs a float32 or float64 model, got"):
            base_parameters(model.to(half))
    bp = base_parameters(model)
    with pytest.raises(ValueError, match=r"pi must have shape \(\*, 20\)"):
        bp.reduce(torch.zeros(30, dtype=F64))
    with pytest.raises(TypeError, match="Y must be a floating-point tensor"):
        bp.columns(torch.zeros(4, 20, dtype=torch.long))
