"""Analytical Jacobians of link motion (J), link forces (L), joint wrenches (N) and torques.

Section IV and Appendices B-D of the paper, with the corrected eqs. 69, 71, 73, 74, 87 and 96
of the ERRATA.  Variations are with respect to every joint's ``d chi = (d theta, d psi,
d psidot)`` (eq. 49), the tangent coordinates Pinocchio differentiates with respect to, or,
with ``coords="q"``, with respect to the user's own ``(q, qdot, qddot)`` through the jet map
of ERRATA sec. 6 (:func:`coordinate_jet`).

How the pair blocks are formed
------------------------------
The link Jacobian block of eq. (57), ``J_(j,k) = S_j^{-1} X_k^j S_k^{p(k)} G_k`` for
``k in P^(j)``, factorises with ``X_k^j = X_j^{-1} X_k`` (eq. 40) into a column part that
depends on joint k only and a row part that depends on link j only:

* columns ``rho_k = X_k S_k^{p(k)} G_k`` (18 x 3n_k, world frame,
  :func:`~torchcmtm.cmtm.joint_variation_world`), computed once per joint;
* rows ``S_j^{-1} X_j^{-1} = [[E,O,O],[O,E,O],[O,-[v_j .],2E]] blkdiag(A_j^{-1})``
  (:func:`~torchcmtm.cmtm.local_variation`).

``H_j = [O, D_j, M_j]`` (eq. 62) and ``H^_j = [O, D^_j, M^_j]`` (eqs. 96-99) then reduce
each pair block to a 12-term inner product: with world-frame ``M^w = A^{-T} M A^{-1}`` and
``G^w = D^w - M^w [(A v) .]``,

    L_(j,k) = A_j^T (G^w_j rho2_k + 2 M^w_j rho3_k)              (eq. 64)
    N_(j,k) = A_j^T (G^^w_j rho2_k + 2 M^^w_j rho3_k),  k in P^(j)  (eq. 78, first case)
    N_(j,k) = A_j^T Psi_k,                              k in C(j)   (eq. 78, second case)

with ``Psi_k = A_k^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)``.  The torque block is
``K_j^T N_(j,k)`` (eq. 39).  All pairs are assembled at once with the ancestor tables of
the model; a row (one joint against all joints) costs O(N).  The composite blocks
``M^^w, D^^w`` come from the level-by-level backward recursion of eqs. (97)-(98) in the
world frame, where it is a plain sum over the subtree.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ._checks import as_state
from .cmtm import joint_variation_world
from .dynamics import GRAVITY, inverse_dynamics
from .kinematics import Kinematics, base_acceleration, from_levels, kinematics, to_levels
from .model import JointType, Model
from .spatial import (
    A_matrix,
    D_matrix,
    apply_A_invT,
    force_cross,
    motion_cross,
    skew,
    so3_exp,
    so3_right_jacobian_jet,
    vec,
)

COORDS = ("tangent", "q")


class Jacobian(NamedTuple):
    """A Jacobian split by variable: derivatives w.r.t. q (or d theta), qd (d psi), qdd.

    Each field has shape ``(*B, rows..., nv)``.
    """

    dq: Tensor
    dqd: Tensor
    dqdd: Tensor


# --- shared building blocks ------------------------------------------------------------------


def _A_inv(R: Tensor, p: Tensor) -> Tensor:
    Rt = R.mT
    return A_matrix(Rt, -(Rt @ p[..., None])[..., 0])


def _columns(model: Model, kin: Kinematics) -> Tensor:
    """World columns ``rho`` of every DoF, (*B, 3, nv, 18) for (d theta, d psi, d psidot)."""
    dl = model.dof_link
    return torch.stack(joint_variation_world(
        kin.R[..., dl, :, :], kin.p[..., dl, :], kin.v[..., dl, :], kin.vd[..., dl, :],
        kin.v_rel[..., dl, :], kin.a_rel[..., dl, :], model.K_dof), dim=-3)


def _world_inertia(model: Model, kin: Kinematics) -> tuple[Tensor, Tensor, Tensor]:
    """World-frame ``M^w``, ``D^w`` (eq. 15 corrected) and twist ``A v`` of every link."""
    Ainv = _A_inv(kin.R, kin.p)
    Mw = Ainv.mT @ model.M() @ Ainv
    nu = (A_matrix(kin.R, kin.p) @ kin.v[..., None])[..., 0]
    return Mw, D_matrix(Mw, nu), nu


def composite_blocks(model: Model, kin: Kinematics) -> tuple[Tensor, Tensor, Tensor]:
    """``M^_j``, ``D^_j`` of eqs. (97)-(98) in the world frame, and ``G^_j``.

    World-frame forms: ``M^^w_j = sum_{k in C^(j)} M^w_k`` and
    ``D^^w_j = D^w_j + sum_{k in C(j)} (D^^w_k - M^^w_k [sigma_k .])`` with the world joint
    twist ``sigma_k = A_k K_k psi_k``; ``G^^w_j = D^^w_j - M^^w_j [(A_j v_j) .]``.
    Level-by-level backward recursion.  Returns three (*B, L, 6, 6) tensors (world frame).
    """
    Mw, Dw, nu = _world_inertia(model, kin)
    sigma = (A_matrix(kin.R, kin.p) @ kin.v_rel[..., None])[..., 0]
    batch = torch.broadcast_shapes(Mw.shape[:-3], kin.R.shape[:-3])
    Mh = to_levels(model, Mw.expand(batch + Mw.shape[-3:]), -3)
    Dh = to_levels(model, Dw.expand(batch + Dw.shape[-3:]), -3)
    Sx = to_levels(model, motion_cross(sigma), -3)
    for d in range(model.n_levels - 1, 0, -1):
        idx = model.level_parent[d]
        Mh[d - 1] = Mh[d - 1].index_add(-3, idx, Mh[d])
        Dh[d - 1] = Dh[d - 1].index_add(-3, idx, Dh[d] - Mh[d] @ Sx[d])
    Mh, Dh = from_levels(model, Mh, -3), from_levels(model, Dh, -3)
    return Mh, Dh, Dh - Mh @ motion_cross(nu)


def _descendant_columns(model: Model, kin: Kinematics, rho: Tensor, Mh: Tensor, Gh: Tensor,
                        f_joint: Tensor) -> Tensor:
    """``Psi_k = A_k^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)`` per DoF, (*B, 3, nv, 6).

    The second case of eq. (78), with eq. (74) corrected; world frame.
    """
    dl = model.dof_link
    Gk, Mk = Gh[..., dl, :, :].unsqueeze(-4), Mh[..., dl, :, :].unsqueeze(-4)
    psi = (Gk @ rho[..., 6:12, None] + 2 * Mk @ rho[..., 12:, None])[..., 0]
    fK = (force_cross(f_joint[..., dl, :]) @ model.K_dof[..., None])[..., 0]
    fK_world = vec(apply_A_invT, kin.R[..., dl, :, :], kin.p[..., dl, :], fK)
    return torch.cat((psi[..., :1, :, :] - fK_world.unsqueeze(-3), psi[..., 1:, :, :]), dim=-3)


def _split(x: Tensor) -> Jacobian:
    """(..., 3 nv) columns [theta | psi | psidot] -> Jacobian of three (..., nv) tensors."""
    a, b, c = x.chunk(3, dim=-1)
    return Jacobian(a, b, c)


def _link_selection(model: Model, links) -> Tensor:
    if links is None:
        return torch.arange(model.n_links, device=model.device)
    if isinstance(links, (int, str)):
        links = [links]
    idx = [model.link_index(x) if isinstance(x, str) else int(x) for x in links]
    bad = [i for i in idx if not 0 <= i < model.n_links]
    if bad:
        raise IndexError(f"links: indices {bad} out of range for {model.n_links} links")
    return torch.tensor(idx, dtype=torch.long, device=model.device)


def _check_coords(coords: str) -> None:
    if coords not in COORDS:
        raise ValueError(f"coords must be one of {COORDS}, got {coords!r}")


def _masked(mask: Tensor, x: Tensor) -> Tensor:
    return torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))


# --- coordinate maps (ERRATA sec. 6) -----------------------------------------------------------


class CoordinateJet(NamedTuple):
    """Jet map from (dq, dqdot, dqddot) to (d theta, d psi, d psidot) of multi-DoF joints.

    ``dofs`` (m,): the DoF indices of the spherical and free joints; the other blocks are
    (*B, m, m) block-diagonal matrices such that

        d theta  = J dq
        d psi    = W1 dq + J dqdot                      W1 = Jd + [psi x] J
        d psidot = W2 dq + W3 dqdot + J dqddot          W2 = Jdd + [psidot x] J + [psi x] Jd,
                                                        W3 = 2 Jd + [psi x] J
    ``qdot``, ``qddot`` (*B, m): the coordinate rates of those joints.
    """

    dofs: Tensor
    J: Tensor
    W1: Tensor
    W2: Tensor
    W3: Tensor
    qdot: Tensor
    qddot: Tensor


def _block_diag(blocks: list[Tensor]) -> Tensor:
    """Batched block-diagonal matrix of square blocks (*, m_i, m_i)."""
    n = sum(b.shape[-1] for b in blocks)
    batch = torch.broadcast_shapes(*(b.shape[:-2] for b in blocks))
    rows, k = [], 0
    for b in blocks:
        m = b.shape[-1]
        rows.append(torch.nn.functional.pad(b.expand(batch + b.shape[-2:]), (k, n - k - m)))
        k += m
    return torch.cat(rows, dim=-2)


def coordinate_jet(model: Model, q: Tensor, qd: Tensor, qdd: Tensor) -> CoordinateJet | None:
    """Jet map of ERRATA sec. 6 for every spherical and free joint (None if there are none).

    A spherical joint has ``R = exp([q x])``, ``theta``-tangent ``J = J_r(q)`` and
    ``psi = J_r qdot``, ``psidot = J_r qddot + Jd_r qdot``.  A free joint with
    ``q = [p; r]`` has ``J = blkdiag(R^T, J_r(r))`` (the SE(3) right tangent), and its left
    factor uses the 6D motion cross ``[psi .]``.  q (*B, nq), qd, qdd (*B, nv) are the
    library's state (qd = psi, qdd = psidot); qdot, qddot are recovered from them.
    """
    dofs, J, W1, W2, W3, qdot, qddot = ([] for _ in range(7))
    for i, t in enumerate(model.joint_types):
        if t not in (JointType.SPHERICAL, JointType.FREE):
            continue
        sl = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
        qi, psi, psid = q[..., sl], qd[..., sl], qdd[..., sl]
        r, w, wd = qi[..., -3:], psi[..., -3:], psid[..., -3:]
        Jr = so3_right_jacobian_jet(r, None, None)[0]
        rd = torch.linalg.solve(Jr, w[..., None])[..., 0]
        _, Jrd, _ = so3_right_jacobian_jet(r, rd, torch.zeros_like(rd))
        rdd = torch.linalg.solve(Jr, (wd - (Jrd @ rd[..., None])[..., 0])[..., None])[..., 0]
        _, _, Jrdd = so3_right_jacobian_jet(r, rd, rdd)
        if t == JointType.SPHERICAL:
            Jq, Jqd, Jqdd = Jr, Jrd, Jrdd
            Vs, Vsd = skew(w), skew(wd)
            qdi, qddi = rd, rdd
        else:
            Rt = so3_exp(r).mT
            W, Wd = skew(w), skew(wd)
            O = torch.zeros_like(Jr)
            Jq = torch.cat((torch.cat((Rt, O), -1), torch.cat((O, Jr), -1)), -2)
            Jqd = torch.cat((torch.cat((-W @ Rt, O), -1), torch.cat((O, Jrd), -1)), -2)
            Jqdd = torch.cat((torch.cat((-Wd @ Rt + W @ W @ Rt, O), -1),
                              torch.cat((O, Jrdd), -1)), -2)
            Vs, Vsd = motion_cross(psi), motion_cross(psid)
            pd = (Rt.mT @ psi[..., :3, None])[..., 0]
            pdd = (Rt.mT @ ((W @ psi[..., :3, None])[..., 0] + psid[..., :3])[..., None])[..., 0]
            qdi, qddi = torch.cat((pd, rd), -1), torch.cat((pdd, rdd), -1)
        dofs += list(range(sl.start, sl.stop))
        J.append(Jq)
        W1.append(Jqd + Vs @ Jq)
        W2.append(Jqdd + Vsd @ Jq + Vs @ Jqd)
        W3.append(2 * Jqd + Vs @ Jq)
        qdot.append(qdi)
        qddot.append(qddi)
    if not dofs:
        return None
    return CoordinateJet(torch.tensor(dofs, dtype=torch.long, device=q.device),
                         _block_diag(J), _block_diag(W1), _block_diag(W2), _block_diag(W3),
                         torch.cat(qdot, -1), torch.cat(qddot, -1))


def _to_q_coords(jac: Jacobian, jet: CoordinateJet | None) -> Jacobian:
    """Chain ``[dT/dtheta, dT/dpsi, dT/dpsidot]`` through the jet map (columns = last dim)."""
    if jet is None:
        return jac
    idx = jet.dofs
    Tt, Tp, Tpd = (x.index_select(-1, idx) for x in jac)

    def mm(x, W):
        return x @ W.reshape(W.shape[:-2] + (1,) * (x.ndim - W.ndim) + W.shape[-2:])

    dq = mm(Tt, jet.J) + mm(Tp, jet.W1) + mm(Tpd, jet.W2)
    dqd = mm(Tp, jet.J) + mm(Tpd, jet.W3)
    dqdd = mm(Tpd, jet.J)
    out = []
    for full, new in zip(jac, (dq, dqd, dqdd)):
        shape = torch.broadcast_shapes(full.shape[:-1], new.shape[:-1])
        out.append(full.expand(shape + full.shape[-1:]).index_copy(
            -1, idx, new.expand(shape + new.shape[-1:])))
    return Jacobian(*out)


def velocity_from_qdot(model: Model, q: Tensor, qdot: Tensor, qddot: Tensor
                       ) -> tuple[Tensor, Tensor]:
    """Joint velocities ``(qd, qdd)`` (v layout: psi, psidot) from coordinate rates.

    For spherical joints ``psi = J_r(q) qdot``, ``psidot = J_r qddot + Jd_r qdot``
    (ERRATA sec. 6); for a free root ``psi = [R^T pdot; J_r rdot]`` and its derivative;
    revolute and prismatic joints are unchanged.  q, qdot, qddot (*B, nq) -> (*B, nv) twice.
    """
    q, qdot, qddot, _ = as_state(model, q, qdot, qddot)
    qd, qdd = qdot, qddot
    for i, t in enumerate(model.joint_types):
        if t not in (JointType.SPHERICAL, JointType.FREE):
            continue
        sl = slice(model.v_start[i], model.v_start[i] + model.link_nv[i])
        r, rd, rdd = q[..., sl][..., -3:], qdot[..., sl][..., -3:], qddot[..., sl][..., -3:]
        Jr, Jrd, _ = so3_right_jacobian_jet(r, rd, rdd)
        w = (Jr @ rd[..., None])[..., 0]
        wd = (Jr @ rdd[..., None] + Jrd @ rd[..., None])[..., 0]
        if t == JointType.FREE:
            Rt = so3_exp(r).mT
            pd, pdd = qdot[..., sl][..., :3], qddot[..., sl][..., :3]
            vl = (Rt @ pd[..., None])[..., 0]
            vld = (Rt @ pdd[..., None])[..., 0] - torch.linalg.cross(w, vl)
            w, wd = torch.cat((vl, w), -1), torch.cat((vld, wd), -1)
        qd = torch.cat((qd[..., :sl.start], w, qd[..., sl.stop:]), -1)
        qdd = torch.cat((qdd[..., :sl.start], wd, qdd[..., sl.stop:]), -1)
    return qd, qdd


# --- the four Jacobian families ---------------------------------------------------------------


def link_motion_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                         qdd: Tensor | None = None, coords: str = "tangent", links=None,
                         gravity=None) -> Jacobian:
    """Jacobian ``J_j`` of every link's ``dx_j = [d alpha_j; dv_j; dvd_j]`` (eqs. 51-59).

    ``d alpha_j`` is the local (right) tangent of the world pose, ``A_j^{-1} dA_j =
    [d alpha_j .]``; ``dv_j``, ``dvd_j`` vary the local twist and acceleration.  Equals
    ``jacfwd`` of ``[log(A_j^{-1} A_j(q + dq)); v_j; vd_j]`` of :func:`forward_kinematics`
    w.r.t. the joint variations.  ``gravity`` (None: the kinematic acceleration, as
    ``forward_kinematics``) shifts ``vd`` by the base acceleration ``[-g; 0]``.

    Args:
        links: link indices/names to return (default all): the cost is O(N) per link.
        coords: ``"tangent"`` (d theta, d psi, d psidot) or ``"q"`` (dq, dqdot, dqddot).

    Returns:
        :class:`Jacobian`, each field ``(*B, n_links, 18, nv)``.
    """
    _check_coords(coords)
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    kin = kinematics(model, q, qd, qdd, base_acceleration(model, gravity))
    sel = _link_selection(model, links)
    rho = _columns(model, kin)                                   # (*B, 3, nv, 18)
    cols = rho.transpose(-3, -2).flatten(-2).mT                  # (*B, nv, 54) -> (*B,54,nv)
    cols = torch.cat(cols.split(18, dim=-2), dim=-1)             # (*B, 18, 3nv)
    Ainv = _A_inv(kin.R[..., sel, :, :], kin.p[..., sel, :]).unsqueeze(-3)  # (*B,n,1,6,6)
    c1, c2, c3 = (c.unsqueeze(-3) for c in cols.split(6, dim=-2))  # (*B, 1, 6, 3nv)
    y1, y2, y3 = (Ainv[..., 0, :, :] @ c for c in (c1, c2, c3))
    y3 = 2 * y3 - motion_cross(kin.v[..., sel, :]) @ y2
    dx = torch.cat((y1, y2, y3), dim=-2)                         # (*B, n, 18, 3nv)
    mask = model.ancestors[sel][:, model.dof_link].repeat(1, 3)[:, None, :]
    jac = _split(_masked(mask, dx))
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


def link_force_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                        qdd: Tensor | None = None, coords: str = "tangent", links=None,
                        gravity=GRAVITY) -> Jacobian:
    """Jacobian ``L_j`` of every link's inertial force ``f_j`` (eqs. 60-64, corrected D).

    ``L_(j,k) = H_j J_(j,k)`` with ``H_j = [O, D_j, M_j]``.  Equals ``jacfwd`` of
    ``inverse_dynamics(...).f_link`` w.r.t. the joint variations.  Returns
    :class:`Jacobian`, each ``(*B, n_links, 6, nv)``.
    """
    _check_coords(coords)
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    kin = kinematics(model, q, qd, qdd, base_acceleration(model, gravity))
    sel = _link_selection(model, links)
    Mw, Dw, nu = _world_inertia(model, kin)
    Gw = Dw - Mw @ motion_cross(nu)
    jac = _left_times_columns(model, kin, sel, Mw[..., sel, :, :], Gw[..., sel, :, :],
                              _columns(model, kin))
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


def _left_times_columns(model, kin, sel, Ml, Gl, rho, Psi=None) -> Jacobian:
    """``A_j^T (G_j rho2 + 2 M_j rho3)`` on ancestor pairs (+ ``A_j^T Psi`` on descendants)."""
    r23 = torch.cat(rho[..., 6:].unbind(-3), dim=-2).mT          # (*B, 12, 3nv)
    left = torch.cat((Gl, 2 * Ml), dim=-1)                       # (*B, n, 6, 12)
    world = left @ r23.unsqueeze(-3)                             # (*B, n, 6, 3nv)
    mask = model.ancestors[sel][:, model.dof_link].repeat(1, 3)[:, None, :]
    world = _masked(mask, world)
    if Psi is not None:
        dmask = (model.ancestors.T[sel] & ~model.ancestors[sel])[:, model.dof_link]
        dmask = dmask.repeat(1, 3)[:, None, :]
        psi = torch.cat(Psi.unbind(-3), dim=-2).mT.unsqueeze(-3)  # (*B, 1, 6, 3nv)
        world = world + _masked(dmask, psi)
    Rs, ps = kin.R[..., sel, :, :], kin.p[..., sel, :]
    Rt = Rs.mT
    lin = Rt @ world[..., :3, :]
    ang = Rt @ (world[..., 3:, :] - torch.linalg.cross(ps[..., None, :], world[..., :3, :].mT).mT)
    return _split(torch.cat((lin, ang), dim=-2))


def joint_wrench_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                          qdd: Tensor | None = None, coords: str = "tangent", links=None,
                          gravity=GRAVITY, f_ext: Tensor | None = None) -> Jacobian:
    """Jacobian ``N_j`` of every joint's constraint wrench ``f_j^{p(j)}`` (eqs. 66-78).

    The 6D wrench each joint transmits (``inverse_dynamics(...).f_joint``, Pinocchio's
    ``data.f``), differentiated w.r.t. all joints: ``N_(j,k) = H^_j J_(j,k)`` for ``k`` in
    ``P^(j)`` and ``(A_k^j)^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)`` for descendants.
    Equals ``jacfwd`` of ``inverse_dynamics(...).f_joint``.  Returns :class:`Jacobian`,
    each ``(*B, n_links, 6, nv)``, local link frames.
    """
    _check_coords(coords)
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity, f_ext)
    kin = dyn.kin
    sel = _link_selection(model, links)
    Mh, _, Gh = composite_blocks(model, kin)
    rho = _columns(model, kin)
    Psi = _descendant_columns(model, kin, rho, Mh, Gh, dyn.f_joint)
    jac = _left_times_columns(model, kin, sel, Mh[..., sel, :, :], Gh[..., sel, :, :], rho,
                              Psi)
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


def torque_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                    qdd: Tensor | None = None, coords: str = "tangent",
                    rows: Sequence[int | str] | int | str | None = None, gravity=GRAVITY,
                    f_ext: Tensor | None = None) -> Jacobian:
    """``d tau / d(q, qd, qdd)`` = ``K^T N`` (eqs. 39, 78), each ``(*B, nv, nv)``.

    Equals ``jacfwd`` of ``inverse_dynamics(model, q, qd, qdd).tau`` w.r.t. the joint
    variations; in tangent coordinates it equals Pinocchio's ``computeRNEADerivatives``
    (``dtau_dq``, ``dtau_dv``, ``M``), and ``dtau/dqdd`` is the mass matrix in both.

    Args:
        model, q, qd, qdd, gravity, f_ext: as :func:`~torchcmtm.inverse_dynamics`.
        coords: ``"tangent"`` (d theta, d psi, d psidot: right tangent of the joint pose,
            joint velocity, its derivative) or ``"q"``: the user's (q, qdot, qddot), with
            ``qdot`` the time derivative of the rotation-vector coordinates
            (:func:`velocity_from_qdot` gives the matching ``qd``, ``qdd``).
        rows: joints (indices in model order or names) whose torque rows are wanted; only
            their DoF rows are returned, ``(*B, n_rows, nv)``, each in O(N).
    """
    _check_coords(coords)
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity, f_ext)
    kin = dyn.kin
    if rows is None:
        r = torch.arange(model.nv, device=model.device)
    else:
        joints = [rows] if isinstance(rows, (int, str)) else list(rows)
        r = torch.tensor([d for j in joints for d in model.joint_dofs(j)], dtype=torch.long,
                         device=model.device)
    Mh, _, Gh = composite_blocks(model, kin)
    rho = _columns(model, kin)                                   # (*B, 3, nv, 18)
    Psi = _descendant_columns(model, kin, rho, Mh, Gh, dyn.f_joint)
    a = rho[..., 0, r, :6]                                       # world axes A_j K_j (rows)
    jl = model.dof_link[r]
    ell = torch.cat(((a[..., None, :] @ Gh[..., jl, :, :])[..., 0, :],
                     2 * (a[..., None, :] @ Mh[..., jl, :, :])[..., 0, :]), dim=-1)
    r23 = torch.cat(rho[..., 6:].unbind(-3), dim=-2).mT          # (*B, 12, 3nv)
    psi = torch.cat(Psi.unbind(-3), dim=-2).mT                   # (*B, 6, 3nv)
    anc = model.anc_dof[r].repeat(1, 3)
    desc = model.desc_dof[r].repeat(1, 3)
    out = _masked(anc, ell @ r23) + _masked(desc, a @ psi)
    jac = _split(out)
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


__all__ = [
    "Jacobian",
    "CoordinateJet",
    "link_motion_jacobian",
    "link_force_jacobian",
    "joint_wrench_jacobian",
    "torque_jacobian",
    "composite_blocks",
    "coordinate_jet",
    "velocity_from_qdot",
]
