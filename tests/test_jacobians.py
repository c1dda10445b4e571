"""Analytical Jacobians (Sec. IV, Apps. B-D) against independent references.

References:

* tangent coordinates: ``jacfwd`` of the library's forward kinematics / inverse dynamics
  under group perturbations ``q (+) d theta`` (revolute/prismatic add; spherical
  ``log(exp(q) exp(d))``; free ``[p + R d_lin, log(R exp(d_ang))]``), velocities and
  accelerations added, and Pinocchio's ``computeRNEADerivatives``;
* ``coords="q"``: ``jacfwd`` of the same functions of the user's ``(q, qdot, qddot)``, with
  ``(psi, psidot)`` built here from ``R(t) = exp(q + qdot t + qddot t^2 / 2)`` by ``jacfwd`` in
  t (no use of the library's right Jacobian or jet code).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import robots as rb
import torch
from torch.func import jacfwd

from torchcmtm import (
    JointType,
    classical_acceleration,
    classical_acceleration_jacobian,
    composite_blocks,
    coordinate_jet,
    forward_kinematics,
    frame_jacobian,
    frame_motion,
    frame_motion_jacobian,
    inverse_dynamics,
    joint_wrench_jacobian,
    link_force_jacobian,
    link_motion_jacobian,
    torque_jacobian,
    torque_vjp,
    velocity_from_qdot,
)
from torchcmtm.kinematics import kinematics
from torchcmtm.spatial import A_matrix, motion_cross, so3_exp, so3_log

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")

F64 = torch.float64
GRAVITY = (0.4, -0.3, -9.81)  # tilted, so that every axis sees it
FAMILIES = ("motion", "force", "wrench", "torque")
JAC_TREES = ["serial_revolute", "serial_prismatic", "serial_spherical", "branched_mixed",
             "floating_serial", "floating_branched"]


def close(a, b, tol: float) -> None:
    err = rb.rel_err(a, b)
    assert err <= tol, f"relative error {err:.3e} > {tol:.1e}"


def wrenches(model, seed: int, batch=()) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 10 * torch.randn(batch + (model.n_links, 6), generator=g, dtype=F64)


def vee(W: torch.Tensor) -> torch.Tensor:
    return torch.stack((W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]), dim=-1)


# --- the functions being differentiated ----------------------------------------------------


def family_function(model, family, q0, gravity, f_ext):
    """``fn(q, qd, qdd)`` of one family; poses as the error w.r.t. the pose at ``q0``."""
    if family == "motion":
        k0 = forward_kinematics(model, q0)

        def fn(q, qd, qdd):
            if gravity is None:
                k = forward_kinematics(model, q, qd, qdd)
            else:
                k = inverse_dynamics(model, q, qd, qdd, gravity=gravity).kin
            dp = (k0.R.mT @ (k.p - k0.p)[..., None])[..., 0]
            return torch.cat((dp, so3_log(k0.R.mT @ k.R), k.v, k.vd), dim=-1)  # (L, 18)
    else:
        field = {"force": "f_link", "wrench": "f_joint", "torque": "tau"}[family]

        def fn(q, qd, qdd):
            return getattr(inverse_dynamics(model, q, qd, qdd, gravity=gravity, f_ext=f_ext),
                           field)
    return fn


def library_jacobian(model, family, q, qd, qdd, gravity, f_ext, **kw):
    if family == "motion":
        return link_motion_jacobian(model, q, qd, qdd, gravity=gravity, **kw)
    if family == "force":
        return link_force_jacobian(model, q, qd, qdd, gravity=gravity, **kw)
    if family == "wrench":
        return joint_wrench_jacobian(model, q, qd, qdd, gravity=gravity, f_ext=f_ext, **kw)
    return torque_jacobian(model, q, qd, qdd, gravity=gravity, f_ext=f_ext, **kw)


def integrate(model, q, d):
    """``q (+) d``: the group update whose derivative at d = 0 is the tangent variation."""
    parts = []
    for i, t in enumerate(model.joint_types):
        s = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
        qi, di = q[..., s], d[..., s]
        if t == JointType.SPHERICAL:
            parts.append(so3_log(so3_exp(qi) @ so3_exp(di)))
        elif t == JointType.FREE:
            R = so3_exp(qi[..., 3:])
            parts.append(qi[..., :3] + (R @ di[..., :3, None])[..., 0])
            parts.append(so3_log(R @ so3_exp(di[..., 3:])))
        else:
            parts.append(qi + di)
    return torch.cat(parts, dim=-1)


def tangent_reference(model, fn, q, qd, qdd):
    """``jacfwd`` of fn w.r.t. (d theta, d psi, d psidot) at 0."""
    nv = model.nv

    def g(chi):
        return fn(integrate(model, q, chi[:nv]), qd + chi[nv:2 * nv], qdd + chi[2 * nv:])

    J = jacfwd(g)(torch.zeros(3 * nv, dtype=F64))
    return J[..., :nv], J[..., nv:2 * nv], J[..., 2 * nv:]


def body_rates(model, q, qdot, qddot):
    """``(psi, psidot)`` of the coordinate trajectory q + qdot t + qddot t^2 / 2.

    Spherical: psi = vee(R^T dR/dt) with R(t) = exp(r(t)); free root: [R^T dp/dt; same];
    psidot = d psi / dt.  All time derivatives by ``jacfwd`` in t.
    """
    def q_of(t):
        return q + qdot * t + qddot * t**2 / 2

    def psi_of(t):
        parts = []
        for i, jt in enumerate(model.joint_types):
            s = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
            if jt in (JointType.REVOLUTE, JointType.PRISMATIC):
                parts.append(jacfwd(lambda u, s=s: q_of(u)[s])(t))
                continue

            def R_of(u, s=s):
                return so3_exp(q_of(u)[s][-3:])

            R, Rd = R_of(t), jacfwd(R_of)(t)
            if jt == JointType.FREE:
                pd = jacfwd(lambda u, s=s: q_of(u)[s][:3])(t)
                parts.append(R.mT @ pd)
            parts.append(vee(R.mT @ Rd))
        return torch.cat(parts)

    t0 = torch.zeros((), dtype=F64)
    return psi_of(t0), jacfwd(psi_of)(t0)


def q_reference(model, fn, q, qdot, qddot):
    """``jacfwd`` of fn(q, psi(q, qdot, qddot), psidot(...)) w.r.t. (q, qdot, qddot)."""
    def g(q, qdot, qddot):
        return fn(q, *body_rates(model, q, qdot, qddot))

    return jacfwd(g, argnums=(0, 1, 2))(q, qdot, qddot)


def check_family(model, family, q, qd, qdd, gravity, f_ext, tol=1e-12):
    ref = tangent_reference(model, family_function(model, family, q, gravity, f_ext), q, qd,
                            qdd)
    got = library_jacobian(model, family, q, qd, qdd, gravity, f_ext)
    for a, b in zip(got, ref):
        assert a.shape == b.shape
        assert torch.isfinite(a).all()
        close(a, b, tol)
    return got


# --- tangent coordinates against jacfwd ------------------------------------------------------


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("name", JAC_TREES)
def test_tangent_jacobians_equal_jacfwd(name, family):
    _, _, model = rb.tree(name, seed=1)
    q, qd, qdd = rb.random_state(model, 2)
    gravity = None if family == "motion" else GRAVITY
    check_family(model, family, q, qd, qdd, gravity, wrenches(model, 3))


@pytest.mark.parametrize("family", FAMILIES)
def test_tangent_jacobians_builder_model_with_gravity_on_motion(family):
    """ModelBuilder trees (fixed joints merged), link motion with gravity as well."""
    model, _, _ = rb.tree("floating_branched", seed=4)
    q, qd, qdd = rb.random_state(model, 5)
    check_family(model, family, q, qd, qdd, GRAVITY, wrenches(model, 6))


@pytest.mark.parametrize("family", FAMILIES)
def test_tangent_jacobians_non_depth_first_tree(family):
    types = ["spherical", "revolute", "prismatic", "spherical", "revolute", "spherical"]
    spec = rb.random_spec(types, [-1, 0, 0, 1, 2, 1], seed=7, floating=True, dfs=False)
    model = rb.build_torch(spec)
    q, qd, qdd = rb.random_state(model, 8)
    check_family(model, family, q, qd, qdd, GRAVITY, wrenches(model, 9))


@pytest.mark.parametrize("family", ["wrench", "torque"])
def test_f_ext_changes_the_jacobian(family):
    _, _, model = rb.tree("floating_branched", seed=10)
    q, qd, qdd = rb.random_state(model, 11)
    with_f = check_family(model, family, q, qd, qdd, GRAVITY, wrenches(model, 12))
    without = check_family(model, family, q, qd, qdd, GRAVITY, None)
    assert rb.rel_err(with_f.dq, without.dq) > 1e-2
    close(with_f.dqd, without.dqd, 1e-14)  # f_ext is constant: only d/dtheta sees it
    close(with_f.dqdd, without.dqdd, 1e-14)


# --- against Pinocchio ------------------------------------------------------------------------


def check_pinocchio(model, pm, q, qd, qdd, f_ext, tol=1e-12):
    J = torque_jacobian(model, q, qd, qdd, f_ext=f_ext)
    dq, dv, M = rb.pin_rnea_derivatives(pm, model, q, qd, qdd, f_ext)
    close(J.dq, dq, tol)
    close(J.dqd, dv, tol)
    close(J.dqdd, M, tol)


@pytest.mark.parametrize("with_fext", [False, True], ids=["no_fext", "fext"])
@pytest.mark.parametrize("name", list(rb.ROBOT_FILES))
def test_torque_jacobian_matches_pinocchio_rnea_derivatives(name, with_fext):
    model, pm = rb.torch_model(name), rb.cached_pin_model(name)
    for seed in range(2):
        q, qd, qdd = rb.random_state(model, seed)
        check_pinocchio(model, pm, q, qd, qdd, wrenches(model, 13 + seed) if with_fext else None)


@pytest.mark.parametrize("name", ["serial_spherical", "branched_mixed", "floating_branched"])
def test_torque_jacobian_matches_pinocchio_on_spherical_trees(name):
    for seed in range(2):
        built, pm, converted = rb.tree(name, seed=20 + seed)
        for model in (built, converted):
            q, qd, qdd = rb.random_state(model, 30 + seed)
            check_pinocchio(model, pm, q, qd, qdd, wrenches(model, 40 + seed))


def test_mass_matrix_block_is_symmetric_positive_definite():
    for name in ("talos_reduced", "panda"):
        model, pm = rb.torch_model(name), rb.cached_pin_model(name)
        q, qd, qdd = rb.random_state(model, 50)
        M = torque_jacobian(model, q, qd, qdd).dqdd
        close(M, M.mT, 1e-14)
        assert float(torch.linalg.eigvalsh(M).min()) > 0
        data = pm.createData()
        Mp = pin.crba(pm, data, rb.pin_config(model, q))
        close(M, np.triu(Mp) + np.triu(Mp, 1).T, 1e-13)
        if not model.has_free_root:  # all-1-DoF joints: q coordinates are the tangent ones
            close(torque_jacobian(model, q, qd, qdd, coords="q").dqdd, M, 0)


# --- coords="q" ---------------------------------------------------------------------------------


def test_body_rates_reference_equals_velocity_from_qdot():
    _, _, model = rb.tree("floating_branched", seed=60)
    q, qdot, qddot = rb.random_state(model, 61)
    psi, psid = body_rates(model, q, qdot, qddot)
    qd, qdd = velocity_from_qdot(model, q, qdot, qddot)
    close(qd, psi, 1e-14)
    close(qdd, psid, 1e-14)


Q_CASES = [(name, family) for name in ("serial_spherical", "floating_branched")
           for family in FAMILIES] + [("serial_revolute", "torque")]


@pytest.mark.parametrize(("name", "family"), Q_CASES)
def test_q_coordinate_jacobians_equal_jacfwd(name, family):
    _, _, model = rb.tree(name, seed=62)
    q, qdot, qddot = rb.random_state(model, 63)
    qd, qdd = body_rates(model, q, qdot, qddot)
    f = wrenches(model, 64)
    gravity = None if family == "motion" else GRAVITY
    fn = family_function(model, family, q, gravity, f)
    ref = q_reference(model, fn, q, qdot, qddot)
    got = library_jacobian(model, family, q, qd, qdd, gravity, f, coords="q")
    for a, b in zip(got, ref):
        assert torch.isfinite(a).all()
        close(a, b, 1e-12)
    if name != "serial_revolute":  # the coordinate change matters
        tan = library_jacobian(model, family, q, qd, qdd, gravity, f)
        assert rb.rel_err(tan.dq, got.dq) > 1e-3


@pytest.mark.parametrize(("gap", "tol", "rate_tol"), [(1e-3, 2e-10, 4e-12), (1e-4, 2e-8, 4e-11)],
                         ids=["1e-3", "1e-4"])
def test_q_coordinate_functions_near_angle_two_pi(gap, tol, rate_tol):
    """At rotation angle 2 pi - gap, where J_r becomes singular, the functions take
    ``(q, psi, psidot)`` and recover qdot from psi: digits are lost, as README states
    (measured here: qdot 4.0e-13 and 3.3e-12, qddot 6.3e-10 and 3.7e-8, dq 3.1e-11 and
    1.9e-9), within these bounds; the layers, given qdot, stay at rounding
    (test_layers.py)."""
    _, _, model = rb.tree("serial_spherical", seed=62)
    q, qdot, qddot = rb.random_state(model, 63)
    r = q.view(-1, 3)
    q = ((2 * torch.pi - gap) * r / torch.linalg.norm(r, dim=-1, keepdim=True)).flatten()
    qd, qdd = body_rates(model, q, qdot, qddot)
    jet = coordinate_jet(model, q, qd, qdd)
    assert rb.rel_err(jet.qdot, qdot) < rate_tol and rb.rel_err(jet.qddot, qddot) < 3e3 * rate_tol
    ref = q_reference(model, family_function(model, "torque", q, GRAVITY, None), q, qdot, qddot)
    got = torque_jacobian(model, q, qd, qdd, gravity=GRAVITY, coords="q")
    errs = [rb.rel_err(a, b) for a, b in zip(got, ref)]
    assert max(errs) < tol, errs
    assert max(errs) > 1e-14                          # the loss the README describes is real


@pytest.mark.parametrize("angle", [0.0, 1e-9], ids=["zero", "1e-9"])
@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_spherical_joints_at_identity(angle, coords):
    """Angle-axis joints at (or within 1e-9 of) the identity: finite, equal to the reference."""
    spec = rb.random_spec(["spherical", "revolute", "spherical", "spherical"], [-1, 0, 1, 1],
                          seed=65)
    model = rb.build_torch(spec)
    q, qdot, qddot = rb.random_state(model, 66)
    q = q.clone()
    for i, t in enumerate(model.joint_types):
        if t == JointType.SPHERICAL:
            s = slice(model.v_start[i], model.v_start[i] + 3)
            q[s] = q[s] / torch.linalg.norm(q[s]) * angle
    f = wrenches(model, 67)
    for family in ("motion", "torque"):
        fn = family_function(model, family, q, GRAVITY, f)
        if coords == "q":
            qd, qdd = body_rates(model, q, qdot, qddot)
            ref = q_reference(model, fn, q, qdot, qddot)
        else:
            qd, qdd = qdot, qddot
            ref = tangent_reference(model, fn, q, qd, qdd)
        got = library_jacobian(model, family, q, qd, qdd, GRAVITY, f, coords=coords)
        for a, b in zip(got, ref):
            assert torch.isfinite(a).all()
            close(a, b, 1e-12)


# --- row / link selections -----------------------------------------------------------------


def test_torque_rows_equal_rows_of_the_full_jacobian():
    _, _, model = rb.tree("floating_branched", seed=70)
    q, qd, qdd = rb.random_state(model, 71)
    f = wrenches(model, 72)
    for coords in ("tangent", "q"):
        full = torque_jacobian(model, q, qd, qdd, coords=coords, f_ext=f)
        for rows in ("root_joint", [3], [model.joint_names[-1], 0, 4]):
            sel = [rows] if isinstance(rows, (int, str)) else rows
            dofs = [d for j in sel for d in model.joint_dofs(j)]
            got = torque_jacobian(model, q, qd, qdd, coords=coords, rows=rows, f_ext=f)
            for a, b in zip(got, full):
                assert a.shape == (len(dofs), model.nv)
                close(a, b[dofs], 1e-15)


@pytest.mark.parametrize("family", ["motion", "force", "wrench"])
def test_link_selection_equals_slices_of_the_full_jacobian(family):
    _, _, model = rb.tree("branched_mixed", seed=73)
    q, qd, qdd = rb.random_state(model, 74)
    f = wrenches(model, 75)
    full = library_jacobian(model, family, q, qd, qdd, GRAVITY, f)
    names = model.link_names
    for links, idx in ((2, [2]), (names[3], [3]), ([names[-1], 0, 4], [model.n_links - 1, 0, 4]),
                       (model.joint_names[1], [1])):
        got = library_jacobian(model, family, q, qd, qdd, GRAVITY, f, links=links)
        for a, b in zip(got, full):
            close(a, b[idx], 1e-15)


def test_torque_jacobian_under_forward_ad_dual_numbers():
    """Dual-number inputs (``torch.autograd.forward_ad``) take the autograd path, not the
    ``out=`` one (which forward AD refuses): the tangent equals ``torch.func.jvp``'s."""
    import torch.autograd.forward_ad as fwAD

    _, _, model = rb.tree("floating_branched", seed=3)
    q, qd, qdd = rb.random_state(model, 4, batch=(2,))
    t = torch.randn(q.shape, generator=torch.Generator().manual_seed(5), dtype=F64)
    with fwAD.dual_level():
        got = fwAD.unpack_dual(torque_jacobian(model, fwAD.make_dual(q, t), qd, qdd).dqd).tangent
    want = torch.func.jvp(lambda x: torque_jacobian(model, x, qd, qdd).dqd, (q,), (t,))[1]
    assert want.abs().max() > 0.1 and rb.rel_err(got, want) < 1e-12


def test_selection_errors():
    model = rb.torch_model("ur5")
    q = torch.zeros(6, dtype=F64)
    with pytest.raises(IndexError, match="out of range"):
        link_motion_jacobian(model, q, links=[6])
    with pytest.raises(KeyError, match=r"links: 'nope' is not a link.*links: \['shoulder_link'"):
        link_force_jacobian(model, q, links="nope")
    with pytest.raises(KeyError, match=r"rows\[1\]: joint name 'nope' is not a moving joint"):
        torque_jacobian(model, q, rows=[0, "nope"])
    with pytest.raises(KeyError, match="'tool0' is a frame on link 'wrist_3_link'"):
        link_motion_jacobian(model, q, links="tool0")
    assert link_motion_jacobian(model, q, links="shoulder_pan_joint").dq.shape[-3] == 1
    with pytest.raises(ValueError, match="coords"):
        torque_jacobian(model, q, coords="angle")
    with pytest.raises(ValueError, match=r"\bq must"):
        joint_wrench_jacobian(model, q[:5])
    with pytest.raises(TypeError, match=r"\bq has dtype"):
        torque_jacobian(model, q.float())


# --- batching and dtypes -------------------------------------------------------------------


@pytest.mark.parametrize(("family", "coords", "batch"),
                         [("motion", "tangent", (3,)), ("force", "q", (3,)),
                          ("wrench", "tangent", (2, 2)), ("torque", "q", (2, 2)),
                          ("torque", "tangent", (3,))])
def test_batch_shapes_equal_looping(family, coords, batch):
    _, _, model = rb.tree("floating_branched", seed=80)
    q, qd, qdd = rb.random_state(model, 81, batch=batch)
    f = wrenches(model, 82, batch)
    got = library_jacobian(model, family, q, qd, qdd, GRAVITY, f, coords=coords)
    n = int(np.prod(batch))
    flat = [x.reshape((n,) + x.shape[len(batch):]) for x in (q, qd, qdd, f)]
    for k in range(n):
        one = library_jacobian(model, family, *(x[k] for x in flat[:3]), GRAVITY, flat[3][k],
                               coords=coords)
        for a, b in zip(got, one):
            assert a.shape == batch + b.shape
            close(a.reshape((n,) + a.shape[len(batch):])[k], b, 1e-15)


def test_torque_jacobian_under_autograd_equals_direct_output_and_differentiates():
    """Without autograd the tangent Jacobian is written chunk by chunk into one output; with
    inputs that require grad it is built functionally: same values, and its gradient is the
    central difference of the sum of its entries along a random direction."""
    _, _, model = rb.tree("floating_branched", seed=87)
    q, qd, qdd = rb.random_state(model, 88, batch=(5,))
    direct = torque_jacobian(model, q, qd, qdd, gravity=GRAVITY, chunk_size=2)
    qg = q.clone().requires_grad_()
    tracked = torque_jacobian(model, qg, qd, qdd, gravity=GRAVITY, chunk_size=2)
    for a, b in zip(direct, tracked):
        assert b.requires_grad and torch.allclose(a, b, rtol=0, atol=1e-13 * a.abs().max())
    (grad,) = torch.autograd.grad(sum(x.sum() for x in tracked), qg)
    d = torch.randn(q.shape, dtype=F64, generator=torch.Generator().manual_seed(89))
    eps = 1e-6
    total = [sum(x.sum() for x in torque_jacobian(model, q + s * eps * d, qd, qdd,
                                                  gravity=GRAVITY)) for s in (1, -1)]
    fd = (total[0] - total[1]) / (2 * eps)
    assert torch.allclose((grad * d).sum(), fd, rtol=1e-6)


def test_torque_jacobian_under_vmap_equals_the_batched_call():
    """torch.func.vmap over single states (no out= path there) equals the batched call."""
    _, _, model = rb.tree("floating_branched", seed=90)
    q, qd, qdd = rb.random_state(model, 91, batch=(3,))
    want = torque_jacobian(model, q, qd, qdd)
    got = torch.func.vmap(lambda *x: tuple(torque_jacobian(model, *x)))(q, qd, qdd)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, rtol=0, atol=1e-13 * b.abs().max())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_torque_jacobian_on_cuda_equals_cpu():
    """The direct (preallocated-output) path and the torque VJP on a GPU equal the CPU."""
    _, _, model = rb.tree("floating_branched", seed=92)
    q, qd, qdd = rb.random_state(model, 93, batch=(5,))
    g = torch.randn(5, model.nv, dtype=F64, generator=torch.Generator().manual_seed(94))
    cuda = model.to(device="cuda")
    for got, want in ((torque_jacobian(cuda, q.cuda(), qd.cuda(), qdd.cuda()),
                       torque_jacobian(model, q, qd, qdd)),
                      (torque_vjp(cuda, q.cuda(), qd.cuda(), qdd.cuda(), g.cuda()),
                       torque_vjp(model, q, qd, qdd, g))):
        for a, b in zip(got, want):
            assert a.device.type == "cuda"
            assert torch.allclose(a.cpu(), b, rtol=0, atol=1e-12 * b.abs().max())


def test_float32_agrees_with_float64():
    """float32 torque Jacobian within 1e-4 relative (to max(1, norm)) of float64."""
    model = rb.torch_model("solo12")
    m32 = model.to(torch.float32)
    q, qd, qdd = rb.random_state(model, 83)
    J64 = torque_jacobian(model, q, qd, qdd)
    J32 = torque_jacobian(m32, q.float(), qd.float(), qdd.float())
    for a, b in zip(J32, J64):
        assert a.dtype == torch.float32
        close(a, b, 1e-4)


def test_inputs_are_not_mutated():
    _, _, model = rb.tree("floating_branched", seed=84)
    q, qd, qdd = rb.random_state(model, 85)
    f = wrenches(model, 86)
    copies = [x.clone() for x in (q, qd, qdd, f)]
    for family in FAMILIES:
        for coords in ("tangent", "q"):
            library_jacobian(model, family, q, qd, qdd, GRAVITY, f, coords=coords)
    for x, c in zip((q, qd, qdd, f), copies):
        assert torch.equal(x, c)


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_torque_vjp_equals_weighted_rows_of_the_jacobian(coords):
    """torque_vjp(g) == g @ torque_jacobian, on a floating branched tree with f_ext."""
    model = rb.build_torch(rb.random_spec(["spherical", "revolute", "prismatic", "spherical",
                                     "revolute", "fixed", "revolute"], [-1, 0, 1, 0, 3, 4, 2],
                                    seed=8, floating=True, n_frames=0))
    q, qd, qdd = rb.random_state(model, 2, batch=(3,))
    g = torch.randn(3, model.nv, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    f_ext = torch.randn(model.n_links, 6, dtype=torch.float64,
                        generator=torch.Generator().manual_seed(2))
    jac = torque_jacobian(model, q, qd, qdd, coords=coords, f_ext=f_ext)
    for chunk in (None, 2):
        vjp = torque_vjp(model, q, qd, qdd, g, coords=coords, f_ext=f_ext, chunk_size=chunk)
        for v, J in zip(vjp, jac):
            ref = (g[:, None, :] @ J)[:, 0]
            assert torch.allclose(v, ref, rtol=1e-12, atol=1e-12 * ref.abs().max())


# --- composite blocks, cotangent batches, derivatives of the Jacobian ------------------------


@pytest.mark.parametrize("name", ["floating_branched", "branched_mixed"])
def test_composite_blocks_equal_dense_subtree_sums_and_pinocchio(name):
    """M^_j = sum_{k in C^(j)} A_k^-T M_k A_k^-1 (world frame), also Pinocchio's
    ``data.oYcrb`` after ``crba`` (WORLD convention); G^_j = sum_k (D^w_k - M^w_k [nu_k .])
    with D^w_k = d/dnu of -[nu .]^T M^w_k nu (jacfwd), and D^_j = G^_j + M^_j [nu_j .]."""
    _, pm, model = rb.tree(name, seed=1)
    q, qd, qdd = rb.random_state(model, 2)
    kin = forward_kinematics(model, q, qd, qdd)
    M, D, G = composite_blocks(model, kin)
    A = A_matrix(kin.R, kin.p)                                   # (L, 6, 6)
    Ainv = torch.linalg.inv(A)
    Mw = Ainv.mT @ model.M() @ Ainv                              # world inertias
    nu = (A @ kin.v[..., None])[..., 0]

    def bias(v, Mk):
        return -(motion_cross(v).mT @ (Mk @ v[..., None]))[..., 0]

    Dw = torch.stack([jacfwd(bias)(nu[k], Mw[k]) for k in range(model.n_links)])
    Gw = Dw - Mw @ motion_cross(nu)
    sub = model.ancestors.T.to(F64)                              # sub[j, k]: k in C^(j)
    M_ref = torch.einsum("jk,kab->jab", sub, Mw)
    G_ref = torch.einsum("jk,kab->jab", sub, Gw)
    close(M, M_ref, 1e-14)
    close(G, G_ref, 1e-13)
    close(D, G_ref + M_ref @ motion_cross(nu), 1e-13)
    data = pm.createData()
    pin.crba(pm, data, rb.pin_config(model, q), pin.Convention.WORLD)
    oY = np.stack([np.array(data.oYcrb[i].matrix()) for i in range(1, pm.njoints)])
    close(M, oY, 1e-13)


def test_torque_vjp_with_batched_cotangents_on_one_state():
    """grad (3, nv) against an unbatched state: each row is g_k @ torque_jacobian."""
    _, _, model = rb.tree("floating_branched", seed=1)
    q, qd, qdd = rb.random_state(model, 5)
    g = torch.randn(3, model.nv, generator=torch.Generator().manual_seed(6), dtype=F64)
    J = torque_jacobian(model, q, qd, qdd)
    for v, b in zip(torque_vjp(model, q, qd, qdd, g), J):
        assert v.shape == (3, model.nv)
        close(v, g @ b, 1e-13)


@pytest.mark.parametrize("which", ["f_ext", "gravity", "mass"])
def test_torque_jacobian_is_differentiable_in_loads_and_parameters(which):
    """With f_ext, gravity or a model parameter requiring grad, the Jacobian is built with
    autograd history (the preallocated output has none); the gradient of a weighted sum of
    its entries equals central differences."""
    _, _, model = rb.tree("floating_branched", seed=1)
    q, qd, qdd = rb.random_state(model, 8)
    gen = torch.Generator().manual_seed(9)
    x0 = {"f_ext": wrenches(model, 9), "gravity": torch.tensor(GRAVITY, dtype=F64),
          "mass": model.mass.clone()}
    weights = [torch.randn(model.nv, model.nv, generator=gen, dtype=F64) for _ in range(3)]

    def total(x):
        kw = {**x0, which: x}
        J = torque_jacobian(model.replace(mass=kw["mass"]), q, qd, qdd, gravity=kw["gravity"],
                            f_ext=kw["f_ext"])
        return sum((w * b).sum() for w, b in zip(weights, J))

    x = x0[which].clone().requires_grad_()
    (grad,) = torch.autograd.grad(total(x), x)
    d = torch.randn(x.shape, generator=gen, dtype=F64)
    eps = 1e-6
    fd = (total(x0[which] + eps * d) - total(x0[which] - eps * d)) / (2 * eps)
    assert abs(float((grad * d).sum() - fd)) <= 1e-7 * max(1.0, abs(float(fd)))


# --- frames -------------------------------------------------------------------------------


def frames_function(model, names, q0):
    """``fn(q, qd, qdd)``: [pose error w.r.t. q0 (local); v; vd] of the frames (F, 18)."""
    f0 = frame_motion(model, forward_kinematics(model, q0), names)

    def fn(q, qd, qdd):
        fm = frame_motion(model, forward_kinematics(model, q, qd, qdd), names)
        dp = (f0.R.mT @ (fm.p - f0.p)[..., None])[..., 0]
        return torch.cat((dp, so3_log(f0.R.mT @ fm.R), fm.v, fm.vd), dim=-1)
    return fn


@pytest.mark.parametrize("name", ["frame_tree", "solo12"])
def test_frame_motion_jacobian_equals_jacfwd_in_both_coordinates(name):
    """Frames on links (merged links, offset frames) against jacfwd of frame_motion under
    group perturbations, and in q coordinates against jacfwd of the user's coordinates."""
    if name == "solo12":
        model, names = rb.torch_model("solo12"), ["FL_FOOT", "HR_ANKLE", "base_link"]
    else:
        model, names = rb.tree("floating_branched", seed=1)[2], ["frame0", "frame1", "l4"]
    q, qdot, qddot = rb.random_state(model, 70)
    qd, qdd = body_rates(model, q, qdot, qddot)
    fn = frames_function(model, names, q)
    for got, want in zip(frame_motion_jacobian(model, names, q, qd, qdd),
                         tangent_reference(model, fn, q, qd, qdd)):
        assert got.shape == (3, 18, model.nv)
        close(got, want, 1e-12)
    for got, want in zip(frame_motion_jacobian(model, names, q, qd, qdd, coords="q"),
                         q_reference(model, fn, q, qdot, qddot)):
        close(got, want, 1e-12)


@pytest.mark.parametrize("gravity", [None, GRAVITY], ids=["kinematic", "gravity"])
@pytest.mark.parametrize("name", ["solo12", "branched_mixed", "floating_branched"])
def test_classical_acceleration_jacobian_equals_jacfwd(name, gravity):
    """d [a + w x u; wd] of frames against jacfwd of classical_acceleration(frame_motion)
    under group perturbations and in q coordinates, without and with gravity (then of the
    accelerometer reading): solo12's feet and base; trees with spherical joints, a free
    root, offset frames, every link, and frames on the world (zero)."""
    if name == "solo12":
        model, names = rb.torch_model("solo12"), ["FL_FOOT", "HR_FOOT", "base_link"]
    else:
        model = rb.tree(name, seed=3)[0]
        names = list(model.frames)
    if name == "branched_mixed":
        assert any(model.frames[n].link < 0 for n in names)          # the fixed root
    q, qdot, qddot = rb.random_state(model, 72)
    qd, qdd = body_rates(model, q, qdot, qddot)
    base_acc = None if gravity is None else torch.cat((-torch.tensor(gravity, dtype=F64),
                                                        torch.zeros(3, dtype=F64)))

    def fn(q, qd, qdd):
        fm = frame_motion(model, kinematics(model, q, qd, qdd, base_acc), names)
        return classical_acceleration(fm.v, fm.vd)

    for coords, ref in (("tangent", tangent_reference(model, fn, q, qd, qdd)),
                        ("q", q_reference(model, fn, q, qdot, qddot))):
        jac = classical_acceleration_jacobian(model, names, q, qd, qdd, coords=coords,
                                              gravity=gravity)
        for got, want in zip(jac, ref):
            assert got.shape == (len(names), 6, model.nv)
            close(got, want, 1e-12)
    world = [i for i, n in enumerate(names) if model.frames[n].link < 0]
    assert all(not x[world].any() for x in jac)


def test_classical_acceleration_jacobian_batches():
    """A batch of states, and a gravity batch on one state (the twists then have a smaller
    batch than the Jacobian): each entry as computed alone."""
    model, names = rb.torch_model("solo12"), ["FL_FOOT", "base_link"]
    q, qd, qdd = rb.random_state(model, 73, batch=(2,))
    Jb = classical_acceleration_jacobian(model, names, q, qd, qdd)
    one = classical_acceleration_jacobian(model, names, q[1], qd[1], qdd[1])
    for a, b in zip(Jb, one):
        assert a.shape == (2, 2, 6, model.nv)
        close(a[1], b, 1e-15)
    g = torch.tensor([[0.0, 0.0, -9.81], [0.5, 0.0, -9.0]], dtype=F64)
    Jg = classical_acceleration_jacobian(model, names, q[0], qd[0], qdd[0], gravity=g)
    alone = classical_acceleration_jacobian(model, names, q[0], qd[0], qdd[0], gravity=g[1])
    for a, b in zip(Jg, alone):
        assert a.shape == (2, 2, 6, model.nv)
        close(a[1], b, 1e-15)
    with pytest.raises(KeyError, match="unknown frame names"):
        classical_acceleration_jacobian(model, ["nope"], q)


def test_frame_jacobian_matches_pinocchio_and_frames_on_the_world_are_zero():
    """The pose block is Pinocchio's LOCAL frame Jacobian; a frame on the world does not
    move; batches keep their shape."""
    model, pm = rb.torch_model("panda"), rb.cached_pin_model("panda")
    names = ["panda_hand", "panda_link0", "panda_link8"]
    q, qd, qdd = rb.random_state(model, 71, batch=(2,))
    J = frame_motion_jacobian(model, names, q, qd, qdd, gravity=GRAVITY)
    assert J.dq.shape == (2, 3, 18, model.nv)
    data = pm.createData()
    for b in range(2):
        pin.computeJointJacobians(pm, data, rb.pin_config(model, q[b]))
        pin.updateFramePlacements(pm, data)
        for i, n in enumerate(names):
            close(J.dq[b, i, :6], pin.getFrameJacobian(pm, data, pm.getFrameId(n), pin.LOCAL),
                  1e-14)
    assert all(torch.equal(x[:, 1], torch.zeros_like(x[:, 1])) for x in J)
    world = frame_motion_jacobian(model, "panda_link0", q)
    assert world.dq.shape == (2, 1, 18, model.nv) and not world.dq.any()
    with pytest.raises(KeyError, match="unknown frame names"):
        frame_motion_jacobian(model, ["nope"], q)
    with pytest.raises(TypeError, match="gravity"):          # checked for world frames too
        frame_motion_jacobian(model, "panda_link0", q, gravity="bad")


PIN_REFERENCES = {"local": pin.ReferenceFrame.LOCAL, "world": pin.ReferenceFrame.WORLD,
                  "local_world_aligned": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED}


@pytest.mark.parametrize("name", ["panda", "solo12", "talos_reduced", "floating_branched"])
def test_frame_jacobian_matches_pinocchio_in_its_three_references(name):
    """pin.getFrameJacobian in LOCAL, LOCAL_WORLD_ALIGNED and WORLD, for every frame (panda's
    panda_link0 is on the world: zero); "local" is frame_motion_jacobian's pose block."""
    if name in rb.TREES:
        _, pm, model = rb.tree(name, seed=12)
    else:
        pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    frames = list(model.frames)
    q = rb.random_state(model, 13, batch=(2,))[0]
    for ref, pin_ref in PIN_REFERENCES.items():
        J = frame_jacobian(model, frames, q, reference=ref)
        assert J.shape == (2, len(frames), 6, model.nv)
        for k in range(2):
            data = pm.createData()
            pin.computeJointJacobians(pm, data, rb.pin_config(model, q[k]))
            pin.updateFramePlacements(pm, data)
            want = np.stack([pin.getFrameJacobian(pm, data, pm.getFrameId(f), pin_ref)
                             for f in frames])
            close(J[k], want, 1e-14)
    close(frame_jacobian(model, frames, q),
          frame_motion_jacobian(model, frames, q).dq[..., :6, :], 1e-15)
    if name == "panda":
        assert not frame_jacobian(model, "panda_link0", q, "world").any()


@pytest.mark.parametrize("name", ["panda", "solo12", "floating_branched"])
def test_link_motion_jacobian_matches_pinocchio_kinematics_derivatives(name):
    """The twist and acceleration rows are Pinocchio's joint velocity and acceleration
    derivatives (computeForwardKinematicsDerivatives, LOCAL), free base and spherical joints
    included; the pose rows its joint Jacobian."""
    if name in rb.TREES:
        _, pm, model = rb.tree(name, seed=16)
    else:
        pm, model = rb.cached_pin_model(name), rb.torch_model(name)
    q, qd, qdd = rb.random_state(model, 17)
    J = link_motion_jacobian(model, q, qd, qdd)
    data = pm.createData()
    x = (rb.pin_config(model, q), rb.np64(qd), rb.np64(qdd))
    pin.computeForwardKinematicsDerivatives(pm, data, *x)
    pin.computeJointJacobians(pm, data, x[0])
    for link in range(model.n_links):
        j = link + 1
        v_dq, v_dv = pin.getJointVelocityDerivatives(pm, data, j, pin.LOCAL)
        _, a_dq, a_dv, a_da = pin.getJointAccelerationDerivatives(pm, data, j, pin.LOCAL)
        want = [(J.dq[link, :6], pin.getJointJacobian(pm, data, j, pin.LOCAL)),
                (J.dq[link, 6:12], v_dq), (J.dqd[link, 6:12], v_dv),
                (J.dq[link, 12:], a_dq), (J.dqd[link, 12:], a_dv), (J.dqdd[link, 12:], a_da)]
        for got, ref in want:
            close(got, ref, 1e-13)
        assert not J.dqdd[link, 6:12].any()


def test_frame_jacobian_in_q_coordinates_is_the_derivative_of_the_frame_position():
    """coords="q": the local_world_aligned linear rows are jacrev of the world position of
    the frame w.r.t. q (free root and spherical joints: rotation-vector entries)."""
    _, _, model = rb.tree("floating_branched", seed=14)
    frames = ["frame0", "l4"]
    q = rb.random_state(model, 15)[0]

    def positions(x):
        return frame_motion(model, forward_kinematics(model, x), frames).p

    want = torch.func.jacrev(positions)(q)                          # (F, 3, nq)
    got = frame_jacobian(model, frames, q, "local_world_aligned", coords="q")
    close(got[..., :3, :], want, 1e-13)
    tangent = frame_jacobian(model, frames, q, "local_world_aligned")
    robots = model.replace(mass=model.mass * torch.tensor([[1.0], [2.0]], dtype=F64))
    assert frame_jacobian(robots, frames, q).shape == (2, 2, 6, model.nv)   # batch of robots
    assert not torch.allclose(tangent[..., :3, :], want)           # the columns differ
    with pytest.raises(ValueError, match=r"reference must be one of \('local', "
                                         r"'local_world_aligned', 'world'\), got 'LOCAL'"):
        frame_jacobian(model, frames, q, "LOCAL")
    with pytest.raises(ValueError, match="coords must be one of"):
        frame_jacobian(model, frames, q, coords="euler")

