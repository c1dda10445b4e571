"""CMTM group and variation identities (torchcmtm.cmtm, Sec. III.B, eqs. 17-32), checked
on the dense 18x18 forms."""

from __future__ import annotations

import pytest
import torch
from torch.func import jacfwd

from torchcmtm.cmtm import (
    CMTM,
    S_inv_matrix,
    S_matrix,
    cmtm_identity,
    cmtm_inv,
    cmtm_mul,
    joint_variation_world,
    local_variation,
    to_matrix,
    xi_cross,
)
from torchcmtm.spatial import A_matrix, motion_cross, so3_exp

pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")

F64 = torch.float64
EYE18 = torch.eye(18, dtype=F64)


def randn(*shape, seed: int) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


def random_cmtm(batch=(), seed: int = 0) -> CMTM:
    return CMTM(so3_exp(randn(*batch, 3, seed=seed)), randn(*batch, 3, seed=seed + 1),
                randn(*batch, 6, seed=seed + 2), randn(*batch, 6, seed=seed + 3))


def close(a, b, tol: float) -> None:
    """``||a - b|| <= tol * max(1, ||b||)``."""
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(torch.linalg.norm((a - b).flatten()))
    scale = max(1.0, float(torch.linalg.norm(b.flatten())))
    assert err <= tol * scale, f"error {err:.3e} > {tol:.1e} * {scale:.3e}"


def _trajectory(t):
    """A smooth pose trajectory with its local twist and acceleration (exact, forward mode)."""
    def pose(t):
        r = torch.tensor([0.4, -0.2, 0.9], dtype=F64) + t * torch.tensor(
            [0.7, 1.1, -0.3], dtype=F64) + t**2 * torch.tensor([0.5, -0.8, 0.6], dtype=F64)
        p = torch.tensor([0.3, -0.1, 0.2], dtype=F64) + torch.cos(t * torch.tensor(
            [1.3, -0.7, 2.1], dtype=F64))
        return so3_exp(r), p

    def twist(t):
        R, _ = pose(t)
        Rd = jacfwd(lambda s: pose(s)[0])(t)
        pd = jacfwd(lambda s: pose(s)[1])(t)
        W = R.mT @ Rd
        return torch.cat((R.mT @ pd, torch.stack((W[2, 1], W[0, 2], W[1, 0]))))

    R, p = pose(t)
    return R, p, twist(t), jacfwd(twist)(t), lambda s: A_matrix(*pose(s))


def test_to_matrix_is_the_two_jet_of_the_pose():
    """Eq. (17): X(A, v, vd) = [[A, 0, 0], [Ad, A, 0], [Add / 2, Ad, A]]."""
    t0 = torch.tensor(0.6, dtype=F64)
    R, p, v, vd, A_of = _trajectory(t0)
    A, Ad, Add = A_of(t0), jacfwd(A_of)(t0), jacfwd(jacfwd(A_of))(t0)
    X = to_matrix(CMTM(R, p, v, vd))
    O = torch.zeros(6, 6, dtype=F64)
    ref = torch.cat((torch.cat((A, O, O), 1), torch.cat((Ad, A, O), 1),
                     torch.cat((Add / 2, Ad, A), 1)), 0)
    close(X, ref, 1e-14)


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_group_law(batch):
    X1, X2 = random_cmtm(batch, 0), random_cmtm(batch, 10)
    close(to_matrix(cmtm_mul(X1, X2)), to_matrix(X1) @ to_matrix(X2), 1e-14)
    # associativity through the factored form
    X3 = random_cmtm(batch, 20)
    close(to_matrix(cmtm_mul(cmtm_mul(X1, X2), X3)), to_matrix(cmtm_mul(X1, cmtm_mul(X2, X3))),
          1e-13)


def test_inverse_and_identity():
    X = random_cmtm((5,), 1)
    Xi = cmtm_inv(X)
    close(to_matrix(Xi), torch.linalg.inv(to_matrix(X)), 1e-13)
    close(to_matrix(cmtm_mul(X, Xi)), EYE18.expand(5, 18, 18), 1e-14)
    close(to_matrix(cmtm_mul(Xi, X)), EYE18.expand(5, 18, 18), 1e-14)
    E = cmtm_identity((5,), dtype=F64)
    close(to_matrix(E), EYE18.expand(5, 18, 18), 0)
    close(to_matrix(cmtm_mul(E, X)), to_matrix(X), 1e-15)


def test_S_times_S_inv_is_identity():
    """Eq. (25)."""
    v, vd = randn(6, 6, seed=2), randn(6, 6, seed=3)
    S, Si = S_matrix(v, vd), S_inv_matrix(v, vd)
    close(S @ Si, EYE18.expand(6, 18, 18), 1e-14)
    close(Si @ S, EYE18.expand(6, 18, 18), 1e-14)
    close(Si, torch.linalg.inv(S), 1e-13)


def test_variation_of_X_is_X_times_xi_cross():
    """Eq. (28): dX = X [dxi .] with dxi = S(v, vd) dx for dx = [d alpha; dv; dvd].

    dX is the derivative of to_matrix(X(A exp(eps d alpha), v + eps dv, vd + eps dvd)) at
    eps = 0; a first-order update ``(R exp(eps da_ang), p + eps R da_lin)`` of A suffices.
    """
    X = random_cmtm((), 4)
    for seed in range(3):
        dx = randn(18, seed=40 + seed)
        da, dv, dvd = dx.split(6)

        def X_of(eps, da=da, dv=dv, dvd=dvd):
            R = X.R @ so3_exp(eps * da[3:])
            p = X.p + eps * (X.R @ da[:3])
            return to_matrix(CMTM(R, p, X.v + eps * dv, X.vd + eps * dvd))

        dX = jacfwd(X_of)(torch.zeros((), dtype=F64))
        dxi = S_matrix(X.v, X.vd) @ dx
        close(dX, to_matrix(X) @ xi_cross(dxi), 1e-14)
        # the plain dx in place of dxi is wrong (docs/equations.md sec. 2)
        assert float(torch.linalg.norm(dX - to_matrix(X) @ xi_cross(dx))) > 1e-2


def test_adjoint_of_xi_cross():
    """Eq. (32), with zeta read as xi: X [xi .] X^-1 = [(X xi) .]."""
    X = random_cmtm((4,), 5)
    xi = randn(4, 18, seed=6)
    M = to_matrix(X)
    lhs = M @ xi_cross(xi) @ torch.linalg.inv(M)
    close(lhs, xi_cross((M @ xi[..., None])[..., 0]), 1e-13)


def test_joint_variation_world_equals_dense_product():
    """X_k S(v_rel, a_rel) G_k columns with G_k = blkdiag(K, K, K) (eqs. 24, 50, 57).

    joint_variation_world takes the world-frame 6-vectors a = A K, nu = A v, sigma = A v_rel,
    alpha = A vd, varsigma = A a_rel and returns (*, column, block, 6).
    """
    X = random_cmtm((5,), 7)
    v_rel, a_rel, K = randn(5, 6, seed=8), randn(5, 6, seed=9), randn(5, 6, seed=10)
    A = A_matrix(X.R, X.p)

    def world(x):
        return (A @ x[..., None])[..., 0]

    cols = joint_variation_world(world(K), world(X.v), world(v_rel), world(X.vd), world(a_rel))
    assert cols.shape == (5, 3, 3, 6)
    dense = to_matrix(X) @ S_matrix(v_rel, a_rel)
    z = torch.zeros_like(K)
    for b, G in enumerate((torch.cat((K, z, z), -1), torch.cat((z, K, z), -1),
                           torch.cat((z, z, K), -1))):
        close(cols[:, b].reshape(5, 18), (dense @ G[..., None])[..., 0], 1e-14)


def test_local_variation_equals_dense_product():
    """S(v, vd)^-1 X(A, v, vd)^-1 Y: the link acceleration vd drops out."""
    X = random_cmtm((3,), 11)
    Y = randn(3, 18, 7, seed=12)
    got = local_variation(X.R, X.p, X.v, Y)
    close(got, S_inv_matrix(X.v, X.vd) @ torch.linalg.inv(to_matrix(X)) @ Y, 1e-13)
    X2 = X._replace(vd=randn(3, 6, seed=13))
    close(got, S_inv_matrix(X2.v, X2.vd) @ torch.linalg.inv(to_matrix(X2)) @ Y, 1e-13)


def test_cmtm_mul_decodes_velocity_recursions():
    """Eqs. (46), (48): the product's v and vd are the velocity/acceleration recursions."""
    X1, X2 = random_cmtm((), 14), random_cmtm((), 15)
    X = cmtm_mul(X1, X2)
    A2inv = torch.linalg.inv(A_matrix(X2.R, X2.p))
    v1 = A2inv @ X1.v
    close(X.v, X2.v + v1, 1e-14)
    close(X.vd, X2.vd + A2inv @ X1.vd + motion_cross(v1) @ X2.v, 1e-14)
