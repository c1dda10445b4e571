"""Centre of mass, centroidal momentum, its rate, and their analytical Jacobians.

World-frame quantities of every link k (``A_k`` its world pose, ``v_k``, ``vd_k`` its local
twist and acceleration, no gravity), about a fixed point O, the first link's origin
(:func:`~torchcmtm.kinematics.link_poses` with ``centred=True``: the results do not depend
on O, and about a distant world origin they would lose digits):

    M^w_k = A_k^{-T} M_k A_k^{-1},   nu_k = A_k v_k,   alpha_k = A_k vd_k,
    h_k = M^w_k nu_k  (momentum about O),
    F_k = A_k^{-T} f_k = M^w_k alpha_k - [nu_k .]^T h_k   (its rate, eq. 13 mapped to world).

Summed over the tree, ``h_O = sum_k h_k`` and ``hdot_O = sum_k F_k``; moved to the centre of
mass c with ``X(c) = [[E, O], [-[c x], E]]`` they are the centroidal momentum
``h_G = X(c) h_O = [m c_dot; L_G]`` and its time derivative ``hdot_G = X(c) hdot_O`` (the
``-c_dot x m c_dot`` term vanishes): Pinocchio's ``data.hg`` and ``data.dhg``, world axes,
``[linear; angular]``.  ``hdot_G`` is the pure rate of change of momentum: by Newton-Euler it
equals the external wrenches about c plus the gravity wrench ``[m g; 0]``.

The centroidal momentum matrix (refs. [11], [24] of the paper, Sec. IV.C) follows from the
world composite inertias ``M^^w_j = sum_{k in C^(j)} M^w_k`` and world joint axes
``a_r = A_{link(r)} K_r``: ``h_O = sum_r M^^w_{link(r)} a_r psi_r``, so
``A_G = X(c) [M^^w_{link(r)} a_r]_r`` and ``h_G = A_G psi``; its linear rows over m are the
CoM Jacobian.

Derivatives in the tangent coordinates ``(d theta, d psi, d psidot)`` (Pinocchio's): with
``j = link(r)``, ``p = p(j)`` (``nu_p = alpha_p = 0`` for a root), the subtree sums
``h^_j, F^_j, M^^w_j`` and ``G^_j = sum_{k in C^(j)} (D^w_k - M^w_k [nu_k .])`` (D of eq. 15,
corrected), a joint variation ``d theta_r`` moves the subtree of j rigidly by ``exp([a_r .])``
in the world, which gives

    d h_O / d theta_r     = M^^w_j [nu_p .] a_r - [h^_j .] a_r
    d h_O / d psi_r       = M^^w_j a_r
    d hdot_O / d theta_r  = -[F^_j .] a_r + M^^w_j [alpha_p .] a_r
                            + (G^_j + M^^w_j [nu_p .]) [nu_p .] a_r
    d hdot_O / d psi_r    = M^^w_j [(nu_j + nu_p) .] a_r + G^_j a_r
    d hdot_O / d psidot_r = M^^w_j a_r

(``[f .]`` the force operator of eq. 16), and for the centroidal quantities
``d h_G = X(c) d h_O + [0; h_lin x dc]`` (same for hdot) with ``dc / d theta = A_G[:3] / m``.
The ``h_lin x dc`` term is the motion of the reference point (the CoM moves with q).  In
tangent coordinates these are Pinocchio's ``computeCentroidalDynamicsDerivatives``
(``dh_dq, dhdot_dq, dhdot_dv, dhdot_da``, checked against pin 4.1).  ``coords="q"`` chains
through the jet map of :func:`~torchcmtm.coordinate_jet`.  No autodiff is used.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._checks import as_state, check_positive, constant_tensor, finite_checks
from ._indexing import select
from .dynamics import link_coms, world_inertias
from .jacobians import Jacobian, _check_coords, _to_q_coords, coordinate_jet
from .kinematics import Kinematics, kinematics, subtree_sum, world_axes
from .model import Model
from .spatial import (
    D_matrix,
    apply_A,
    cross_motion,
    cross_motion_T,
    inertia_matrix_from_params,
    motion_cross,
    vec,
)


class Centroidal(NamedTuple):
    """Centroidal quantities, world axes, ``[linear; angular]`` 6-vectors.

    mass (*B,): total mass m.  com (*B, 3): centre of mass c (``data.com[0]``).
    h (*B, 6): centroidal momentum ``[m c_dot; L_G]`` (``data.hg``).
    hdot (*B, 6): its time derivative (``data.dhg``; no gravity, see the module doc).
    A (*B, 6, nv): centroidal momentum matrix, ``h = A psi`` (``data.Ag`` of ``ccrba``).
    """

    mass: Tensor
    com: Tensor
    h: Tensor
    hdot: Tensor
    A: Tensor


class CentroidalDerivatives(NamedTuple):
    """``centroidal``: the :class:`Centroidal` values; ``dh``, ``dhdot``: their Jacobians.

    ``dh``, ``dhdot`` are :class:`~torchcmtm.Jacobian` s with fields ``dq, dqd, dqdd``, each
    (*B, 6, nv) (``dh.dqdd`` is zero).
    """

    centroidal: Centroidal
    dh: Jacobian
    dhdot: Jacobian


def _shift(c: Tensor, F: Tensor) -> Tensor:
    """``X(c) F = [F_lin; F_ang - c x F_lin]`` for force-like columns F (*, 6, n)."""
    lin, ang = F[..., :3, :], F[..., 3:, :]
    return torch.cat((lin, ang - torch.linalg.cross(c[..., None, :].expand(lin.mT.shape),
                                                    lin.mT).mT), dim=-2)


def _com_cross(x: Tensor, J: Tensor) -> Tensor:
    """``[0; x X J]`` for a 3-vector x (*, 3) and columns J (*, 3, n) -> (*, 6, n)."""
    cols = torch.linalg.cross(x[..., None, :].expand(J.mT.shape), J.mT).mT
    return torch.cat((torch.zeros_like(cols), cols), dim=-2)


def _roots(model: Model) -> Tensor:
    return constant_tensor([i for i, par in enumerate(model.parents) if par < 0], torch.long,
                           model.device)


class _Parts(NamedTuple):
    """World-axis quantities about the first link's origin O (``link_poses(centred=True)``)."""

    kin: Kinematics
    a: Tensor        # (*B, nv, 6) world joint axes
    Mh: Tensor       # (*B, L, 6, 6) composite world inertias
    Gh: Tensor       # (*B, L, 6, 6) subtree sums of D^w - M^w [nu .] (derivatives only)
    hh: Tensor       # (*B, L, 6) subtree momenta about O
    Fh: Tensor       # (*B, L, 6) subtree momentum rates about O
    nu: Tensor       # (*B, L, 6) world twists
    alpha: Tensor    # (*B, L, 6) world accelerations
    com: Tensor      # (*B, 3) centre of mass relative to O
    centroidal: Centroidal


def _check_total_mass(model: Model) -> None:
    """Under :func:`~torchcmtm.check_finite`, ValueError unless the total mass is positive
    (the centre of mass divides by it); the sum is formed only then."""
    if finite_checks():
        check_positive(f"the total mass of {model.name!r}", model.mass.sum(-1))


def _parts(model: Model, q: Tensor, qd: Tensor | None, qdd: Tensor | None,
           derivatives: bool) -> _Parts:
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    _check_total_mass(model)
    kin = kinematics(model, q, qd, qdd, None, centred=True)   # about the first link's origin
    R, p = kin.R, kin.p
    Mw = inertia_matrix_from_params(*world_inertias(model, R, p))
    nu = vec(apply_A, R, p, kin.v)
    alpha = vec(apply_A, R, p, kin.vd)
    batch = torch.broadcast_shapes(Mw.shape[:-3], nu.shape[:-2])
    Mw = Mw.expand(batch + Mw.shape[-3:])
    h = (Mw @ nu[..., None])[..., 0]
    F = (Mw @ alpha[..., None])[..., 0] - cross_motion_T(nu, h)
    pieces = [Mw.flatten(-2), h, F]
    if derivatives:
        pieces.append((D_matrix(Mw, nu) - Mw @ motion_cross(nu)).flatten(-2))
    sums = subtree_sum(model, torch.cat(pieces, dim=-1), -2)
    Mh = sums[..., :36].unflatten(-1, (6, 6))
    hh, Fh = sums[..., 36:42], sums[..., 42:48]
    Gh = sums[..., 48:].unflatten(-1, (6, 6)) if derivatives else None
    roots = _roots(model)
    Mtot = select(Mh, -3, roots).sum(-3)
    m = Mtot[..., 0, 0]
    c = torch.stack((Mtot[..., 5, 1], Mtot[..., 3, 2], Mtot[..., 4, 0]), dim=-1) / m[..., None]
    a = world_axes(model, R, p)
    A_O = (model.per_dof(Mh, -3) @ a[..., None])[..., 0].mT                 # (*B, 6, nv)
    h_O = select(hh, -2, roots).sum(-2)
    hdot_O = select(Fh, -2, roots).sum(-2)
    hg = _shift(c, h_O[..., None])[..., 0]
    dhg = _shift(c, hdot_O[..., None])[..., 0]
    cen = Centroidal(m, c + kin.p_rel[..., 0, :], hg, dhg, _shift(c, A_O))  # + link 0's origin
    return _Parts(kin, a, Mh, Gh, hh, Fh, nu, alpha, c, cen)


def centroidal_momentum(model: Model, q: Tensor, qd: Tensor | None = None,
                        qdd: Tensor | None = None) -> Centroidal:
    """Total mass, CoM, centroidal momentum, its rate and the centroidal momentum matrix,
    world axes, ``[linear; angular]``.

    Args:
        model: the kinematic tree (positive total mass: with a zero total mass the results
            are NaN, and under :func:`~torchcmtm.check_finite` ValueError is raised).
        q: (*B, nq); qd, qdd: (*B, nv) psi and psidot (v layout); zeros if None.

    Returns:
        :class:`Centroidal`: ``h = A_G psi`` and ``hdot`` as Pinocchio's
        ``computeCentroidalMomentumTimeVariation`` (``data.hg``, ``data.dhg``), ``A`` as
        ``ccrba`` (``data.Ag``), ``com`` as ``centerOfMass``.
    """
    return _parts(model, q, qd, qdd, derivatives=False).centroidal


def centroidal_momentum_matrix(model: Model, q: Tensor) -> Tensor:
    """Centroidal momentum matrix ``A_G(q)`` (*B, 6, nv), world axes: ``h_G = A_G psi``
    (``ccrba``)."""
    return centroidal_momentum(model, q).A


def center_of_mass(model: Model, q: Tensor) -> Tensor:
    """Centre of mass ``c = sum_k m_k (p_k + R_k c_k) / sum_k m_k`` (*B, 3), world frame."""
    q, _, _, _ = as_state(model, q)
    _check_total_mass(model)
    m = model.mass
    return (m[..., None] * link_coms(model, q)).sum(-2) / m.sum(-1)[..., None]


def com_jacobian(model: Model, q: Tensor, *, coords: str = "tangent") -> Tensor:
    """Jacobian of the world centre of mass (*B, 3, nv): ``A_G[:3] / m``
    (``jacobianCenterOfMass``).

    ``coords="tangent"``: w.r.t. d theta (Pinocchio's); ``"q"``: w.r.t. the coordinates q.
    """
    _check_coords(coords)
    q, _, _, batch = as_state(model, q)
    cen = centroidal_momentum(model, q)
    J = cen.A[..., :3, :] / cen.mass[..., None, None]
    if coords == "q":
        q = q.expand(batch + q.shape[-1:])                   # the jet has J's batch dims
        zero = torch.zeros_like(q)
        J = _to_q_coords(Jacobian(J, torch.zeros_like(J), torch.zeros_like(J)),
                         coordinate_jet(model, q, zero, zero)).dq
    return J


def centroidal_derivatives(model: Model, q: Tensor, qd: Tensor | None = None,
                           qdd: Tensor | None = None, *, coords: str = "tangent"
                           ) -> CentroidalDerivatives:
    """Analytical Jacobians of ``h_G(q, psi)`` and ``hdot_G(q, psi, psidot)``, world axes.

    The formulas are in the module doc.  They are the exact derivatives of
    :func:`centroidal_momentum`'s ``h`` and ``hdot`` (including the motion of the CoM
    with q); in tangent coordinates ``(dh.dq, dhdot.dq, dhdot.dqd, dhdot.dqdd)`` equal
    Pinocchio's ``computeCentroidalDynamicsDerivatives`` ``(dh_dq, dhdot_dq, dhdot_dv,
    dhdot_da)``, and ``dh.dqd = dhdot.dqdd = A_G`` (``A_G J`` with ``coords="q"``, the
    ``J`` of :func:`~torchcmtm.coordinate_jet`).

    Args:
        model, q, qd, qdd: as :func:`centroidal_momentum` (qd, qdd always v layout).
        coords: ``"tangent"`` (d theta, d psi, d psidot) or ``"q"`` (q, qdot, qddot: the
            rotation-vector coordinates and their time derivatives).

    Returns:
        :class:`CentroidalDerivatives` ``(centroidal, dh, dhdot)``; each Jacobian field is
        (*B, 6, nv).
    """
    _check_coords(coords)
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    P = _parts(model, q, qd, qdd, derivatives=True)
    cen, a = P.centroidal, P.a
    L = model.n_links                                                # a root's parent: row L
    par = constant_tensor([L if model.parents[j] < 0 else model.parents[j]
                           for j in model.dof_link_list], torch.long, model.device)
    zero6 = torch.zeros_like(P.nu[..., :1, :])
    nu_p = select(torch.cat((P.nu, zero6), -2), -2, par)        # the parents', zero at roots
    alpha_p = select(torch.cat((P.alpha, zero6), -2), -2, par)
    Mh, Gh = model.per_dof(P.Mh, -3), model.per_dof(P.Gh, -3)
    hh, Fh, nu_j = (model.per_dof(x, -2) for x in (P.hh, P.Fh, P.nu))

    def mul(Mat, x):
        return (Mat @ x[..., None])[..., 0]

    s = cross_motion(nu_p, a)                                        # [nu_p .] a
    Ma = mul(Mh, a)
    dh_theta = mul(Mh, s) - cross_motion_T(a, hh)
    dhd_theta = (-cross_motion_T(a, Fh) + mul(Mh, cross_motion(alpha_p, a)) + mul(Gh, s)
                 + mul(Mh, cross_motion(nu_p, s)))
    dhd_psi = mul(Mh, cross_motion(nu_j + nu_p, a)) + mul(Gh, a)
    c = P.com
    dc = cen.A[..., :3, :] / cen.mass[..., None, None]
    h_lin, hd_lin = cen.h[..., :3], cen.hdot[..., :3]
    dh_q = _shift(c, dh_theta.mT) + _com_cross(h_lin, dc)
    dhd_q = _shift(c, dhd_theta.mT) + _com_cross(hd_lin, dc)
    A_G = _shift(c, Ma.mT)
    dh = Jacobian(dh_q, A_G, torch.zeros_like(A_G))
    dhdot = Jacobian(dhd_q, _shift(c, dhd_psi.mT), A_G)
    if coords == "q":
        jet = coordinate_jet(model, *(x.expand(batch + x.shape[-1:]) for x in (q, qd, qdd)))
        dh, dhdot = _to_q_coords(dh, jet), _to_q_coords(dhdot, jet)
    return CentroidalDerivatives(cen, dh, dhdot)


__all__ = [
    "Centroidal",
    "CentroidalDerivatives",
    "centroidal_momentum",
    "centroidal_momentum_matrix",
    "center_of_mass",
    "com_jacobian",
    "centroidal_derivatives",
]
