"""Property-based tests: random trees, joint types, offsets, inertias, states, batch shapes.

Identities that must hold for every model and state:
- the analytical torque Jacobian equals autograd of the library's own inverse dynamics;
- dtau/dqdd is the symmetric positive-definite mass matrix;
- tau is affine in qdd;
- inputs are never mutated;
- results do not depend on the batch layout.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from robots import build_torch, random_spec, random_state
from torch.func import jacfwd

import torchcmtm as tc
from torchcmtm import JointType
from torchcmtm.spatial import so3_exp, so3_log

SETTINGS = settings(max_examples=12, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
TYPES = ["revolute", "continuous", "prismatic", "spherical", "fixed"]


@st.composite
def trees(draw, max_joints: int = 6):
    """A random tree (joint types, parents, floating root, seed for offsets/inertias)."""
    n = draw(st.integers(1, max_joints))
    types = [draw(st.sampled_from(TYPES)) for _ in range(n)]
    if all(t == "fixed" for t in types):
        types[-1] = "revolute"
    parents = [draw(st.integers(-1, j - 1)) for j in range(n)]
    floating = draw(st.booleans())
    seed = draw(st.integers(0, 2**16))
    return build_torch(random_spec(types, parents, seed=seed, floating=floating, n_frames=0))


def integrate(model, q, dtheta):
    """``q (+) dtheta`` on the joint groups (exact to first order in dtheta)."""
    parts = []
    for i, t in enumerate(model.joint_types):
        sl = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
        qi, di = q[..., sl], dtheta[..., sl]
        if t == JointType.SPHERICAL:
            parts.append(so3_log(so3_exp(qi) @ so3_exp(di)))
        elif t == JointType.FREE:
            R = so3_exp(qi[..., 3:])
            parts += [qi[..., :3] + (R @ di[..., :3, None])[..., 0],
                      so3_log(R @ so3_exp(di[..., 3:]))]
        else:
            parts.append(qi + di)
    return torch.cat(parts, dim=-1)


@SETTINGS
@given(model=trees(), seed=st.integers(0, 1000))
def test_torque_jacobian_equals_autograd(model, seed):
    q, qd, qdd = random_state(model, seed, max_angle=0.9 * math.pi)
    nv = model.nv

    def tau(dchi):
        return tc.inverse_dynamics(model, integrate(model, q, dchi[:nv]), qd + dchi[nv:2 * nv],
                                   qdd + dchi[2 * nv:]).tau

    ref = jacfwd(tau)(torch.zeros(3 * nv, dtype=torch.float64))
    got = torch.cat(tc.torque_jacobian(model, q, qd, qdd), dim=-1)
    assert torch.allclose(got, ref, rtol=1e-9, atol=1e-9 * max(1.0, ref.abs().max().item()))


@SETTINGS
@given(model=trees(), seed=st.integers(0, 1000))
def test_mass_matrix_symmetric_positive_definite_and_tau_affine_in_qdd(model, seed):
    q, qd, a = random_state(model, seed)
    b = torch.randn(model.nv, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    M = tc.torque_jacobian(model, q, qd, a).dqdd
    assert torch.allclose(M, M.mT, atol=1e-12 * M.abs().max())
    assert torch.linalg.eigvalsh(M).min() > 0
    tau = [tc.inverse_dynamics(model, q, qd, x).tau for x in (a + b, a, b, torch.zeros_like(a))]
    scale = max(1.0, max(t.abs().max().item() for t in tau))
    assert (tau[0] - tau[1] - tau[2] + tau[3]).abs().max() < 1e-11 * scale
    assert torch.allclose(tau[0] - tau[1], M @ b, atol=1e-11 * scale)


@SETTINGS
@given(model=trees(max_joints=4), seed=st.integers(0, 1000),
       batch=st.sampled_from([(), (1,), (3, 1, 2), (2, 3)]))
def test_batch_layout_and_no_mutation(model, seed, batch):
    q, qd, qdd = random_state(model, seed, batch=batch)
    copies = [x.clone() for x in (q, qd, qdd)]
    dyn = tc.inverse_dynamics(model, q, qd, qdd)
    jac = tc.torque_jacobian(model, q, qd, qdd)
    for x, c in zip((q, qd, qdd), copies):
        assert torch.equal(x, c)
    flat = [x.reshape(-1, model.nv) for x in (q, qd, qdd)]
    for k in range(flat[0].shape[0]):
        one = tc.inverse_dynamics(model, flat[0][k], flat[1][k], flat[2][k]).tau
        assert torch.allclose(dyn.tau.reshape(-1, model.nv)[k], one, rtol=1e-13, atol=1e-12)
        one_jac = tc.torque_jacobian(model, flat[0][k], flat[1][k], flat[2][k])
        for full, single in zip(jac, one_jac):
            assert torch.allclose(full.reshape(-1, model.nv, model.nv)[k], single,
                                  rtol=1e-13, atol=1e-12)
    if len(batch) >= 1 and math.prod(batch) > 1:
        perm = torch.randperm(flat[0].shape[0], generator=torch.Generator().manual_seed(seed))
        permuted = tc.inverse_dynamics(model, *(x[perm] for x in flat)).tau
        assert torch.allclose(permuted, dyn.tau.reshape(-1, model.nv)[perm], rtol=1e-13,
                              atol=1e-12)


@SETTINGS
@given(model=trees(max_joints=4), seed=st.integers(0, 1000))
def test_chunked_batches_equal_unchunked(model, seed):
    q, qd, qdd = random_state(model, seed, batch=(7,))
    whole = tc.torque_jacobian(model, q, qd, qdd, chunk_size=None)
    chunked = tc.torque_jacobian(model, q, qd, qdd, chunk_size=3)
    for a, b in zip(whole, chunked):
        assert torch.allclose(a, b, rtol=1e-14, atol=1e-13)


def test_chunks_take_their_own_robots_parameters():
    """Seven robots (batched masses and centres of mass) at seven states in chunks of 3:
    each chunk evaluates its own robots, equal to the unchunked call and to one call per
    robot, for the Jacobian and the vector-Jacobian product."""
    model = build_torch(random_spec(["revolute", "spherical", "prismatic", "revolute"],
                                    [-1, 0, 1, 1], seed=8, floating=True, n_frames=0))
    g = torch.Generator().manual_seed(5)
    mass = model.mass * (0.5 + torch.rand(7, model.n_links, generator=g, dtype=torch.float64))
    com = model.com + 0.05 * torch.randn(7, model.n_links, 3, generator=g, dtype=torch.float64)
    robots = model.replace(mass=mass, com=com)
    q, qd, qdd = random_state(model, 6, batch=(7,))
    w = torch.randn(7, model.nv, generator=g, dtype=torch.float64)
    for fn in (lambda m, c: tc.torque_jacobian(m, q, qd, qdd, chunk_size=c),
               lambda m, c: tc.torque_vjp(m, q, qd, qdd, w, chunk_size=c)):
        for a, b in zip(fn(robots, 3), fn(robots, None)):
            assert torch.allclose(a, b, rtol=1e-14, atol=1e-13)
    J = tc.torque_jacobian(robots, q, qd, qdd, chunk_size=3)
    for k in range(7):
        one = tc.torque_jacobian(model.replace(mass=mass[k], com=com[k]), q[k], qd[k], qdd[k])
        for a, b in zip(J, one):
            assert torch.allclose(a[k], b, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_joint_wrench_jacobian_rows_match_full(coords):
    model = build_torch(random_spec(["spherical", "revolute", "prismatic", "spherical"],
                                    [-1, 0, 1, 0], seed=3, floating=True, n_frames=0))
    q, qd, qdd = random_state(model, 5)
    full = tc.joint_wrench_jacobian(model, q, qd, qdd, coords=coords)
    part = tc.joint_wrench_jacobian(model, q, qd, qdd, coords=coords, links=[3, 1])
    for a, b in zip(full, part):            # different batched products: 1e-15, not bitwise
        assert torch.allclose(a[[3, 1]], b, rtol=0, atol=1e-15 * float(a.abs().max()))
