"""Comprehensive motion transformation matrices (Sec. III.B, eqs. 17-32).

A CMTM ``X(A, v, vd)`` (eq. 17) is the 2-jet of a pose trajectory A(t):

    X = [[A,                       O,       O],
         [A [v .],                 A,       O],
         [1/2 A ([vd .] + [v .]^2), A [v .], A]]

It is kept in factored form, :class:`CMTM` ``(R, p, v, vd)`` with ``A = A(p, R)``, and never
multiplied as a dense 18x18 matrix by the library: the group law (eqs. 40-48)

    X(A1, v1, a1) X(A2, v2, a2) = X(A1 A2, v2 + A2^{-1} v1, a2 + A2^{-1} a1 + (A2^{-1} v1) . v2)

costs three 6-vector transforms.  The dense forms (:func:`to_matrix`, :func:`S_matrix`,
:func:`S_inv_matrix`, :func:`xi_cross`) exist to check identities in tests.

18-vectors are the stacked 6-vectors ``[x1; x2; x3]``; a variation ``dx = [d alpha; dv; dvd]``
(eq. 18) maps to ``d xi = [d alpha; d zeta; d eta] = S(v, vd) dx`` (eqs. 20-24).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .spatial import A_matrix, A_vec, apply_A_inv, cross_motion, motion_cross, vec


class CMTM(NamedTuple):
    """``X(A(p, R), v, vd)`` of eq. (17): R (*, 3, 3), p (*, 3), v (*, 6), vd (*, 6)."""

    R: Tensor
    p: Tensor
    v: Tensor
    vd: Tensor


def cmtm_mul(X1: CMTM, X2: CMTM) -> CMTM:
    """Product ``X1 X2`` by the group law (eqs. 41-48; eq. 47 as corrected, see
    docs/equations.md sec. 3)."""
    R = X1.R @ X2.R
    p = X1.p + (X1.R @ X2.p[..., None])[..., 0]
    v1 = vec(apply_A_inv, X2.R, X2.p, X1.v)  # A2^{-1} v1
    a1 = vec(apply_A_inv, X2.R, X2.p, X1.vd)  # A2^{-1} a1
    v = X2.v + v1
    vd = X2.vd + a1 + (motion_cross(v1) @ X2.v[..., None])[..., 0]
    return CMTM(R, p, v, vd)


def cmtm_inv(X: CMTM) -> CMTM:
    """Inverse ``X(A, v, vd)^{-1} = X(A^{-1}, -A v, -A vd)`` (docs/equations.md sec. 2)."""
    Rt = X.R.mT
    p = -(Rt @ X.p[..., None])[..., 0]
    return CMTM(Rt, p, -A_vec(X.R, X.p, X.v), -A_vec(X.R, X.p, X.vd))


def cmtm_identity(batch_shape=(), *, dtype=None, device=None) -> CMTM:
    """``X(E, 0, 0)`` with the given batch shape."""
    eye = torch.eye(3, dtype=dtype, device=device).expand(*batch_shape, 3, 3)
    z3 = torch.zeros(*batch_shape, 3, dtype=dtype, device=device)
    z6 = torch.zeros(*batch_shape, 6, dtype=dtype, device=device)
    return CMTM(eye, z3, z6, z6)


# --- dense 18x18 forms, for checking identities ---------------------------------------------


def _blocks(rows) -> Tensor:
    return torch.cat([torch.cat(r, dim=-1) for r in rows], dim=-2)


def to_matrix(X: CMTM) -> Tensor:
    """Dense 18x18 matrix of eq. (17). (*) -> (*, 18, 18)."""
    A = A_matrix(X.R, X.p)
    V, Vd = motion_cross(X.v), motion_cross(X.vd)
    O = torch.zeros_like(A)
    AV = A @ V
    return _blocks([[A, O, O], [AV, A, O], [0.5 * A @ (Vd + V @ V), AV, A]])


def S_matrix(v: Tensor, vd: Tensor) -> Tensor:
    """``S(v, vd)`` of eq. (24), ``d xi = S dx``. (*, 6) -> (*, 18, 18)."""
    V, Vd = motion_cross(v), motion_cross(vd)
    E = torch.eye(6, dtype=v.dtype, device=v.device).expand_as(V)
    O = torch.zeros_like(V)
    return _blocks([[E, O, O], [-V, E, O], [-0.5 * (Vd - V @ V), -0.5 * V, 0.5 * E]])


def S_inv_matrix(v: Tensor, vd: Tensor) -> Tensor:
    """``S(v, vd)^{-1}`` of eq. (25). (*, 6) -> (*, 18, 18)."""
    V, Vd = motion_cross(v), motion_cross(vd)
    E = torch.eye(6, dtype=v.dtype, device=v.device).expand_as(V)
    O = torch.zeros_like(V)
    return _blocks([[E, O, O], [V, E, O], [Vd, V, 2 * E]])


def xi_cross(xi: Tensor) -> Tensor:
    """``[d xi .]`` of eq. (26) for an 18-vector. (*, 18) -> (*, 18, 18)."""
    a, z, e = (motion_cross(x) for x in xi.split(6, dim=-1))
    O = torch.zeros_like(a)
    return _blocks([[a, O, O], [z, a, O], [e, z, a]])


def joint_variation_world(a: Tensor, nu: Tensor, sigma: Tensor, alpha: Tensor,
                          varsigma: Tensor) -> Tensor:
    """World-frame columns ``X_k S_k^{p(k)} G_k`` of a joint's variations (eqs. 24, 50, 57).

    For one DoF of link k with world axis ``a = A_k K``, the link's CMTM ``X_k = X(A_k, v_k,
    vd_k)`` and joint screw ``S_k^{p(k)} = S(v_rel, a_rel)`` (``v_rel = K psi``,
    ``a_rel = K psidot``), returns the 18-vectors ``X_k S_k^{p(k)} [K; 0; 0]``,
    ``... [0; K; 0]`` and ``... [0; 0; K]`` -- the variation of the world CMTM caused by
    ``d theta``, ``d psi`` and ``d psidot``.  With ``X_k^j = X_j^{-1} X_k`` (eq. 40) the
    Jacobian block of eq. (57) is :func:`local_variation` of these columns.

    Block form: ``X = blkdiag(A) [[E, O, O], [V, E, O], [(Vd + V^2)/2, V, E]]`` with
    ``V = [v .]``, ``Vd = [vd .]`` (eq. 17) and S of eq. (24); pushed through ``A_k`` with
    ``A [x .] A^{-1} = [(A x) .]`` (eq. 10), every product becomes a motion cross product of
    world-frame 6-vectors: ``nu = A_k v_k``, ``sigma = A_k v_rel``, ``alpha = A_k vd_k``,
    ``varsigma = A_k a_rel``.

    Args: a, nu, sigma, alpha, varsigma: (*, 6).
    Returns: (*, 3, 3, 6): ``[column (d theta, d psi, d psidot), block (1, 2, 3), 6]``; the
    blocks other than those of :func:`joint_variation_blocks` are ``a`` (theta, 1 and psi,
    2), ``a / 2`` (psidot, 3) and zero.
    """
    theta2, theta3, psi3 = joint_variation_blocks(a, nu, sigma, alpha, varsigma)
    z = torch.zeros_like(a)
    theta = (a, theta2, theta3)
    psi = (z, a, psi3)
    psidot = (z, z, 0.5 * a)
    return torch.stack([torch.stack(col, dim=-2) for col in (theta, psi, psidot)], dim=-3)


def joint_variation_blocks(a: Tensor, nu: Tensor, sigma: Tensor, alpha: Tensor,
                           varsigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The three blocks of :func:`joint_variation_world` that are not ``a``, ``a/2`` or zero.

    Returns ``(theta_2, theta_3, psi_3)`` (*, 6): blocks 2 and 3 of the ``d theta`` column
    and block 3 of the ``d psi`` column, ``theta_2 = [nu .] a - [sigma .] a``,
    ``theta_3 = ([alpha .] a + [nu .]^2 a - [varsigma .] a + [sigma .]^2 a) / 2
    - [nu .][sigma .] a`` and ``psi_3 = [nu .] a - [sigma .] a / 2``.

    The products with ``a`` on the right, ``[x .] a`` for ``x = nu, sigma, alpha -
    varsigma``, are in eager mode one matrix product, ``[x .] a = -[a .] x`` (under
    ``torch.compile`` three :func:`~torchcmtm.spatial.cross_motion`, which inductor fuses);
    then ``theta_3 = [(alpha - varsigma) .] a / 2 + [nu .] ([nu .] a / 2 - [sigma .] a) +
    [sigma .] [sigma .] a / 2``.
    """
    if torch.compiler.is_compiling():
        n_a, s_a, d_a = (cross_motion(x, a) for x in (nu, sigma, alpha - varsigma))
    else:
        x = torch.stack(torch.broadcast_tensors(nu, sigma, alpha - varsigma), dim=-1)
        n_a, s_a, d_a = (-(motion_cross(a) @ x)).unbind(-1)
    theta3 = 0.5 * d_a + cross_motion(nu, 0.5 * n_a - s_a) + 0.5 * cross_motion(sigma, s_a)
    return n_a - s_a, theta3, n_a - 0.5 * s_a


def local_variation(R: Tensor, p: Tensor, v: Tensor, Y: Tensor) -> Tensor:
    """``S_j^{-1} X_j^{-1} Y``: a world-frame CMTM variation seen as ``dx_j`` of link j.

    From eqs. (17) and (25), ``S(v, vd)^{-1} X(A, v, vd)^{-1} = [[E, O, O], [O, E, O],
    [O, -[v .], 2E]] blkdiag(A^{-1}, A^{-1}, A^{-1})``: the acceleration of the link drops out.
    R (*, 3, 3), p (*, 3), v (*, 6) of link j; Y (*, 18, n) -> (*, 18, n).
    """
    y1, y2, y3 = (apply_A_inv(R, p, y) for y in Y.split(6, dim=-2))
    return torch.cat((y1, y2, 2 * y3 - motion_cross(v) @ y2), dim=-2)


__all__ = [
    "CMTM",
    "cmtm_mul",
    "cmtm_inv",
    "cmtm_identity",
    "to_matrix",
    "S_matrix",
    "S_inv_matrix",
    "xi_cross",
    "joint_variation_world",
    "joint_variation_blocks",
    "local_variation",
]
