"""Numerical edge cases and input validation (clear errors, documented NaN policy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from robots import build_torch, random_spec, random_state

import torchcmtm as tc
from torchcmtm._cache import SharedCache
from torchcmtm.spatial import so3_exp, so3_right_jacobian

torch_f64 = torch.float64


def spherical_chain(n=3, length=0.3):
    b = tc.ModelBuilder("chain")
    b.add_root("base")
    parent = "base"
    for j in range(n):
        b.add_joint(f"s{j}", parent, f"l{j}", "spherical", p=(0, 0, length if j else 0.0),
                    mass=1.0 + j, com=(0.01, -0.02, 0.1),
                    inertia=torch.diag(torch.tensor([0.02, 0.03, 0.04])))
        parent = f"l{j}"
    return b.build()


def mixed_tree():
    return build_torch(random_spec(["revolute", "spherical", "prismatic", "revolute"],
                                   [-1, 0, 1, 0], seed=11, floating=True, n_frames=0))


# --- angle-axis at and near 0 and pi ------------------------------------------------------


def _psi_from_rotvec_path(q, qdot, qddot):
    """Independent psi, psidot of R(t) = exp([q(t) x]) by differentiating in t."""
    def R(t):
        return torch.linalg.matrix_exp(_skew(q + qdot * t + qddot * t**2 / 2))

    def psi(t):
        Rt = R(t)
        W = Rt.mT @ torch.func.jacfwd(R)(t)
        return torch.stack((W[2, 1], W[0, 2], W[1, 0]))

    t0 = torch.zeros((), dtype=q.dtype)
    return psi(t0), torch.func.jacfwd(psi)(t0)


def _skew(x):
    z = torch.zeros((), dtype=x.dtype)
    return torch.stack((torch.stack((z, -x[2], x[1])), torch.stack((x[2], z, -x[0])),
                        torch.stack((-x[1], x[0], z))))


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 1.4142, 1.4143,
                                   math.pi - 1e-6, math.pi - 1e-3])
def test_rotvec_maps_values_and_gradients_near_zero_and_pi(angle):
    axis = torch.tensor([0.3, -0.5, 0.81], dtype=torch_f64)
    q = (axis / axis.norm() * angle).requires_grad_()
    R = so3_exp(q)
    ref = torch.linalg.matrix_exp(_skew(q.detach()))
    assert torch.allclose(R.detach(), ref, atol=1e-15)
    (R * torch.arange(9, dtype=torch_f64).reshape(3, 3)).sum().backward()
    assert torch.isfinite(q.grad).all()
    # gradient of exp equals the one of torch.linalg.matrix_exp
    q2 = q.detach().clone().requires_grad_()
    (torch.linalg.matrix_exp(_skew(q2)) * torch.arange(9, dtype=torch_f64).reshape(3, 3)
     ).sum().backward()
    assert torch.allclose(q.grad, q2.grad, atol=1e-12)
    Jr = so3_right_jacobian(q.detach())
    qdot = torch.tensor([0.2, 0.7, -0.4], dtype=torch_f64)
    qddot = torch.tensor([-0.3, 0.1, 0.5], dtype=torch_f64)
    psi, psid = _psi_from_rotvec_path(q.detach(), qdot, qddot)
    assert torch.allclose(Jr @ qdot, psi, atol=1e-12)
    model = spherical_chain(1)
    qd, qdd = tc.velocity_from_qdot(model, q.detach(), qdot, qddot)
    assert torch.allclose(qd, psi, atol=1e-12)
    assert torch.allclose(qdd, psid, atol=1e-9)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5])
def test_jacobians_finite_and_exact_at_identity(scale):
    model = spherical_chain(3)
    q = torch.tensor([1.0, -2.0, 0.5] * 3, dtype=torch_f64) * scale
    qd = torch.linspace(-1, 1, 9, dtype=torch_f64)
    qdd = torch.linspace(2, -1, 9, dtype=torch_f64)
    for coords in ("tangent", "q"):
        jac = tc.torque_jacobian(model, q, qd, qdd, coords=coords)
        assert all(torch.isfinite(x).all() for x in jac)
    # exactly at q = 0 the q-coordinate Jacobian equals its limit from a tiny nonzero q
    if scale == 0.0:
        near = tc.torque_jacobian(model, q + 1e-10, qd, qdd, coords="q")
        at = tc.torque_jacobian(model, q, qd, qdd, coords="q")
        for a, b in zip(at, near):
            assert torch.allclose(a, b, atol=1e-8)


def test_autograd_through_inverse_dynamics_at_zero_rotation():
    model = spherical_chain(2)
    q = torch.zeros(6, dtype=torch_f64, requires_grad=True)
    qd = torch.ones(6, dtype=torch_f64)
    tau = tc.inverse_dynamics(model, q, qd, qd).tau
    (g,) = torch.autograd.grad(tau.sum(), q)
    assert torch.isfinite(g).all()
    ref = tc.torque_jacobian(model, q.detach(), qd, qd).dq.sum(0)
    assert torch.allclose(g, ref, atol=1e-12)  # d theta = dq at q = 0 (J_r(0) = E)


# --- extreme states, degenerate links ------------------------------------------------------


@pytest.mark.parametrize("speed", [1e-8, 1.0, 1e4])
def test_huge_and_tiny_velocities_scale_exactly(speed):
    """With gravity off, tau(q, s qd, s^2 qdd) = s^2 tau(q, qd, qdd)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, 2)
    base = tc.inverse_dynamics(model, q, qd, qdd, gravity=None).tau
    scaled = tc.inverse_dynamics(model, q, speed * qd, speed**2 * qdd, gravity=None).tau
    assert torch.allclose(scaled, speed**2 * base, rtol=1e-12, atol=1e-300)


def test_massless_and_zero_length_links():
    b = tc.ModelBuilder()
    b.add_root("base")
    b.add_joint("a", "base", "la", "revolute", axis=(0, 0, 1))                   # massless
    b.add_joint("b", "la", "lb", "spherical", p=(0, 0, 0))                      # zero length
    b.add_joint("c", "lb", "lc", "revolute", axis=(1, 0, 0), mass=2.0, com=(0, 0, 0.5),
                inertia=torch.eye(3, dtype=torch_f64) * 1e-2)
    model = b.build()
    q, qd, qdd = random_state(model, 4)
    jac = tc.torque_jacobian(model, q, qd, qdd)
    assert all(torch.isfinite(x).all() for x in jac)
    M = jac.dqdd
    assert torch.allclose(M, M.mT, atol=1e-13)
    assert torch.linalg.eigvalsh(M).min() > -1e-12   # PSD; massless joints make it singular


def test_float32_accuracy_bound():
    """float32 results agree with float64 to a relative 1e-4 (the documented bound)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, 7, batch=(16,))
    m32 = model.to(torch.float32)
    tau64 = tc.inverse_dynamics(model, q, qd, qdd).tau
    tau32 = tc.inverse_dynamics(m32, q.float(), qd.float(), qdd.float()).tau
    assert ((tau32.double() - tau64).norm() / tau64.norm()) < 1e-4
    j64 = tc.torque_jacobian(model, q, qd, qdd)
    j32 = tc.torque_jacobian(m32, q.float(), qd.float(), qdd.float())
    for a, b in zip(j32, j64):
        assert ((a.double() - b).norm() / b.norm()) < 1e-4


# --- NaN / Inf policy ---------------------------------------------------------------------


def test_nan_propagates_by_default_and_raises_under_check_finite():
    model = mixed_tree()
    q, qd, qdd = random_state(model, 1)
    q = q.clone()
    q[0] = float("nan")
    assert torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any()
    with tc.check_finite():
        with pytest.raises(ValueError, match="q contains NaN or Inf"):
            tc.inverse_dynamics(model, q, qd, qdd)
        with pytest.raises(ValueError, match="qd contains NaN or Inf"):
            tc.torque_jacobian(model, q.nan_to_num(), qd * float("inf"), qdd)
    # the flag is restored on exit
    assert torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any()


# --- input validation ---------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    model = mixed_tree()
    q, qd, qdd = random_state(model, 1)
    with pytest.raises(ValueError, match=rf"q must have shape \(\*B, {model.nq}\)"):
        tc.inverse_dynamics(model, q[:-1], qd, qdd)
    with pytest.raises(ValueError, match=r"qdd must have shape"):
        tc.torque_jacobian(model, q, qd, qdd[..., :2])
    with pytest.raises(ValueError, match="do not broadcast"):
        tc.inverse_dynamics(model, q.expand(3, -1), qd.expand(2, -1), qdd)
    with pytest.raises(TypeError, match="q has dtype torch.int64"):
        tc.forward_kinematics(model, q.long())
    with pytest.raises(TypeError, match="qd has dtype torch.float32"):
        tc.inverse_dynamics(model, q, qd.float(), qdd)
    with pytest.raises(TypeError, match="q must be a torch.Tensor"):
        tc.inverse_dynamics(model, q.tolist())
    with pytest.raises(TypeError, match="is on meta"):
        tc.inverse_dynamics(model, q.to("meta"), qd, qdd)
    with pytest.raises(ValueError,
                       match=rf"f_ext must be a tensor of shape \(\*B, {model.n_links}, 6\)"):
        tc.inverse_dynamics(model, q, qd, qdd, f_ext=torch.zeros(model.n_links, 3,
                                                                 dtype=torch_f64))
    with pytest.raises(ValueError, match="gravity must have shape"):
        tc.inverse_dynamics(model, q, qd, qdd, gravity=(0.0, -9.81))
    with pytest.raises(ValueError, match="coords must be one of"):
        tc.torque_jacobian(model, q, qd, qdd, coords="angles")
    with pytest.raises(KeyError, match="not a moving joint"):
        tc.torque_jacobian(model, q, qd, qdd, rows=["no_such_joint"])
    with pytest.raises(KeyError, match="unknown frame names"):
        tc.frame_motion(model, tc.forward_kinematics(model, q), ["nope"])
    with pytest.raises(IndexError, match="out of range"):
        tc.joint_wrench_jacobian(model, q, qd, qdd, links=[model.n_links])


def test_gravity_sequences_are_converted_once_and_match_tensors(monkeypatch):
    """A flat gravity sequence is converted once per dtype and device (cached, made outside
    inference mode); nested sequences (per-sample gravity) are converted each call.  All
    give the results of the equivalent tensor."""
    from torchcmtm import _checks

    monkeypatch.setattr(_checks, "_SEQUENCES", SharedCache(64))
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=31, batch=(2,))
    with torch.inference_mode():
        first = _checks.as_vector("gravity", (0.0, 0.0, -9.81), model, 3)
    again = _checks.as_vector("gravity", [0.0, 0.0, -9.81], model, 3)
    assert again is first and not again.is_inference()
    assert torch.equal(again, torch.tensor([0.0, 0.0, -9.81], dtype=torch_f64))
    assert _checks.as_vector("gravity", (0, 0, -9.81), model.to(torch.float32), 3).dtype \
        == torch.float32
    idx = _checks.constant_tensor([2, 0], torch.long, torch.device("cpu"))
    assert idx is _checks.constant_tensor((2, 0), torch.long, torch.device("cpu"))
    assert idx.tolist() == [2, 0] and idx.dtype == torch.long
    assert torch.equal(_checks.as_vector("gravity", np.array([0.0, 0.0, -9.81]), model, 3),
                       first)
    # keys tell -0.0 from 0.0; what torch.as_tensor refuses stays refused
    signed = _checks.as_vector("gravity", (-0.0, 0.0, -9.81), model, 3)
    assert torch.signbit(signed).tolist() == [True, False, True]
    assert not torch.signbit(_checks.as_vector("gravity", (0.0, 0.0, -9.81), model, 3)[0])
    for bad in ({0.0, 1.0, -9.81}, (1 + 0j, 0, 0)):
        with pytest.raises(TypeError):
            _checks.as_vector("gravity", bad, model, 3)
    per_sample = [[0.0, 0.0, -9.81], [0.5, 0.0, -9.0]]
    ref = tc.inverse_dynamics(model, q, qd, qdd, gravity=torch.tensor(per_sample,
                                                                      dtype=torch_f64)).tau
    assert torch.equal(tc.inverse_dynamics(model, q, qd, qdd, gravity=per_sample).tau, ref)
    q = q.requires_grad_(True)
    (g,) = torch.autograd.grad(tc.inverse_dynamics(model, q, qd, qdd, gravity=(0, 0, -9.81))
                               .tau.sum(), q)
    (g_ref,) = torch.autograd.grad(tc.inverse_dynamics(model, q, qd, qdd, gravity=torch.tensor(
        [0, 0, -9.81], dtype=torch_f64)).tau.sum(), q)
    assert torch.equal(g, g_ref)
