"""Analytical Jacobians of link motion (J), link forces (L), joint wrenches (N) and torques.

Section IV and Appendices B-D of the paper, with the corrected equations of
docs/equations.md secs. 4-5 (eqs. 69, 71, 73, 74, 87, 96: eqs. 71/96 are evaluated as the
subtree sums below, eq. 74 in :func:`_descendant_columns`, the others enter through the
factorisation of eq. 57).  Variations are with respect to every joint's ``d chi = (d theta, d psi,
d psidot)`` (eq. 49), the tangent coordinates Pinocchio differentiates with respect to, or,
with ``coords="q"``, with respect to the user's own ``(q, qdot, qddot)`` through the jet map
of docs/equations.md sec. 6 (:func:`coordinate_jet`).

How the pair blocks are formed
------------------------------
The link Jacobian block of eqs. (57, 59), ``J_(j,k) = S_j^{-1} X_k^j S_k^{p(k)} G_k`` for
``k in P^(j)``, factorises with ``X_k^j = X_j^{-1} X_k`` (eq. 40) into a column part that
depends on joint k only and a row part that depends on link j only:

* columns ``rho_k = X_k S_k^{p(k)} G_k`` (18 x 3n_k, world frame,
  :func:`~torchcmtm.cmtm.joint_variation_world`), computed once per joint;
* rows ``S_j^{-1} X_j^{-1} = [[E,O,O],[O,E,O],[O,-[v_j .],2E]] blkdiag(A_j^{-1})``
  (:func:`~torchcmtm.cmtm.local_variation`).

``H_j = [O, D_j, M_j]`` (eq. 62) and ``H^_j = [O, D^_j, M^_j]`` (eqs. 96-99) then reduce
each pair block to a 9-term inner product: with world-frame ``M^w = A^{-T} M A^{-1}`` and
``G^w = D^w - M^w [(A v) .]``,

    L_(j,k) = A_j^T (G^w_j rho2_k + 2 M^w_j rho3_k)              (eq. 64)
    N_(j,k) = A_j^T (G^^w_j rho2_k + 2 M^^w_j rho3_k),  k in P^(j)  (eq. 78, first case)
    N_(j,k) = A_j^T Psi_k,                              k in Desc(j) (eq. 78, second case)

with ``Psi_k = A_k^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)``; the left (linear) half of
``G^w`` is zero (:func:`_link_quantities`), so only the angular half of ``rho2`` enters.
The torque block is ``K_j^T N_(j,k)`` (eq. 39).  All pairs are assembled at once with the
ancestor tables of the model; a row (one joint against all joints) costs O(N).

Everything runs in the world frame (:func:`~torchcmtm.kinematics.world_motion`): twists
and accelerations are sums along the path from the root, the composite blocks
``M^^w, G^^w`` of the level-by-level backward recursion of eqs. (97)-(98) are plain sums
over the subtree, and so are the joint wrenches of eq. (38).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ._batching import (
    check_chunk_size,
    forward_ad_active,
    in_chunks,
    under_func_transform,
)
from ._checks import (
    as_state,
    as_vector,
    check_broadcast,
    check_choice,
    constant_tensor,
    index_list,
)
from ._indexing import select
from .cmtm import joint_variation_blocks, joint_variation_world, local_variation
from .dynamics import GRAVITY, check_loads
from .kinematics import (
    Kinematics,
    WorldMotion,
    ancestor_sum,
    check_kinematics,
    frame_placements,
    link_poses,
    subtree_sum,
    world_axes,
    world_motion,
)
from .model import JointType, Model
from .spatial import (
    A_inv_vec,
    A_invT_vec,
    A_vec,
    _constant,
    _inertia_table,
    _levi_civita,
    apply_A_inv,
    apply_A_T,
    cross,
    cross_motion_T,
    force_cross,
    force_cross_vec,
    inertia_apply,
    inertia_transform,
    matmul_motion_cross,
    motion_cross,
    rot,
    skew,
    so3_exp,
    so3_right_jacobian,
    so3_right_jacobian_inv,
    so3_right_jacobian_jet,
)

COORDS = ("tangent", "q")
REFERENCES = ("local", "local_world_aligned", "world")


class Jacobian(NamedTuple):
    """A Jacobian split by variable: derivatives w.r.t. q (or d theta), qd (d psi), qdd.

    Each field has shape ``(*B, rows..., nv)``.
    """

    dq: Tensor
    dqd: Tensor
    dqdd: Tensor


# --- shared building blocks ------------------------------------------------------------------


def _dof_motion(model: Model, wm: WorldMotion) -> tuple[Tensor, ...]:
    """The world axes and, of each DoF's link, ``nu, sigma, alpha, varsigma`` (*B, nv, 6)."""
    return (wm.a,) + tuple(model.per_dof(x, -2)
                           for x in (wm.nu, wm.sigma, wm.alpha, wm.varsigma))


def _variations(model: Model, wm: WorldMotion) -> Tensor:
    """:func:`~torchcmtm.cmtm.joint_variation_world` of every DoF, (*B, nv, 3, 3, 6)."""
    return joint_variation_world(*_dof_motion(model, wm))


def _column_matrix(rho: Tensor) -> Tensor:
    """(*B, nv, 3, 3, 6) -> (*B, 18, 3 nv): columns ordered [theta | psi | psidot]."""
    x = rho.movedim(-4, -1).movedim(-4, -2)                      # (*B, 3, 6, 3, nv)
    return x.flatten(-2).flatten(-3, -2)


def _force_columns(model: Model, wm: WorldMotion) -> Tensor:
    """The part of each DoF's variation that the force blocks ``H`` meet, (*B, nv, 9, 3).

    Column c (d theta, d psi, d psidot) of DoF r holds ``[rho2_angular; rho3]`` of
    :func:`~torchcmtm.cmtm.joint_variation_world`: ``(theta_2[3:], theta_3)``,
    ``(a[3:], psi_3)`` and ``(0, a / 2)`` (the linear half of rho2 meets the zero half of
    ``G``, see :func:`_link_quantities`).
    """
    a = wm.a
    t2, t3, p3 = joint_variation_blocks(*_dof_motion(model, wm))
    return _stack_columns((torch.cat((t2[..., 3:], t3), -1), torch.cat((a[..., 3:], p3), -1),
                           torch.cat((torch.zeros_like(a[..., :3]), 0.5 * a), -1)))


def _stack_columns(cols: Sequence[Tensor]) -> Tensor:
    """The d theta, d psi, d psidot columns (each *B, nv, k) of every DoF, (*B, nv, k, 3).

    Under ``torch.compile`` the result is a view of a DoF-last tensor (*B, k, 3, nv): the
    layout in which the fused assembly of :func:`_pair_products` reads it contiguously.
    """
    if torch.compiler.is_compiling():
        return torch.stack([c.mT for c in cols], dim=-2).movedim(-1, -3)
    return torch.stack(cols, dim=-1)


def _flat_columns(X: Tensor) -> Tensor:
    """Per-DoF column blocks (*B, nv, k, 3) -> (*B, k, 3 nv), ordered [theta | psi | psidot]."""
    return X.movedim(-3, -1).flatten(-2)


def _force_block_map() -> list[list[float]]:
    """(28, 54) linear map from the packed link quantities of :func:`_link_quantities` to
    ``H = [G_r, 2 M]`` (6 x 9, row-major), see there."""
    I, E = _inertia_table(), _levi_civita()
    H = [[0.0] * 54 for _ in range(28)]
    for r in range(13):                                             # 2 M from (m, h, Ibar)
        for a in range(6):
            for b in range(6):
                H[r][9 * a + 3 + b] = 2 * I[r][6 * a + b]
    for k in range(3):
        for a in range(3):
            for b in range(3):
                H[13 + k][9 * a + b] = -2 * E[k][a][b]              # -2 [mu_lin x]
                H[16 + k][9 * (3 + a) + b] = -E[k][a][b]            # -[mu_ang x]
    for i in range(3):
        for j in range(3):
            T_ij = H[19 + 3 * i + j]                                # -T - T^T + 2 tr(T) E
            T_ij[9 * (3 + i) + j] -= 1.0
            T_ij[9 * (3 + j) + i] -= 1.0
            if i == j:
                for a in range(3):
                    T_ij[9 * (3 + a) + a] += 2.0
    return H


def _link_quantities(model: Model, R: Tensor, p: Tensor, nu: Tensor,
                     alpha: Tensor | None = None, f_ext: Tensor | None = None) -> Tensor:
    """World-frame quantities of each link that its force block ``H`` is linear in.

    ``H_j = [G_r, 2 M]`` (6 x 9) stands for ``[G^w_j, 2 M^w_j]`` with ``G^w = D^w - M^w
    [nu .]`` (eq. 62) and ``D^w`` of eq. (15) as corrected: writing ``M^w = [[m E, -[h x]],
    [[h x], Ibar]]`` (origin form) and ``nu = [v; w]``, ``G^w = -[mu .] - [nu .]^T M^w - M^w
    [nu .]`` has a zero left half, and its right half is ``G_r = [-2 [mu_lin x];
    -[mu_ang x] - T - T^T + 2 tr(T) E]`` with ``mu = M^w nu`` and ``T = v h^T + Ibar [w x]``
    (``tr T = h . v``).  So ``H`` is a fixed linear map (:func:`_force_block_map`) of
    ``(m, h, Ibar, mu, T)``, and sums of ``H`` over links are that map of summed quantities.

    R, p, nu (*B, L, ...): world poses and twists.  Returns (*B, L, 28): ``m, h, Ibar
    (row-major), mu, T (row-major)``; with the world accelerations ``alpha`` 6 more
    columns, the link wrench of eq. (13) in the world frame, ``M^w alpha - [nu .]^T mu -
    A^{-T} f_ext``.
    """
    m, h, Ibar = inertia_transform(R, p, *model.inertia_params())
    m = m.expand(R.shape[:-2])
    mu = inertia_apply(m, h, Ibar, nu)
    T = nu[..., :3, None] * h[..., None, :] + cross(Ibar, nu[..., None, 3:])
    parts = [m[..., None], h, Ibar.flatten(-2), mu, T.flatten(-2)]
    if alpha is not None:
        f = inertia_apply(m, h, Ibar, alpha) - cross_motion_T(nu, mu)
        parts.append(f if f_ext is None else f - A_invT_vec(R, p, f_ext))
    return torch.cat(parts, dim=-1)


def _force_blocks(x: Tensor) -> Tensor:
    """``H = [G_r, 2 M]`` (*, 6, 9) from quantities (*, 28+) of :func:`_link_quantities`:
    one matrix product of all rows with the (28, 54) map (under ``torch.compile`` too, where
    it is faster than the entries written out; :func:`_force_products` avoids forming ``H``
    altogether there)."""
    x = x[..., :28]
    H = x.reshape(-1, 28) @ _constant(_force_block_map, x)
    return H.view(x.shape[:-1] + (6, 9))


def _composite_sums(model: Model, R: Tensor, p: Tensor, nu: Tensor,
                    alpha: Tensor | None = None, f_ext: Tensor | None = None) -> Tensor:
    """Subtree sums of the link quantities of :func:`_link_quantities`, (*B, L, 28 or 34):
    the composite blocks ``H^_j = [G^_r, 2 M^_j]`` of eqs. (97)-(98) are
    :func:`_force_blocks` of them and, with ``alpha``, the last 6 are the joint wrenches.

    In the world frame the recursion is a subtree sum: ``M^^w_j = sum_{k in C^(j)} M^w_k``
    and ``D^^w_j = -[mu^_j .] - sum_{k in C^(j)} [nu_k .]^T M^w_k - sum_{k in C(j)} M^^w_k
    [sigma_k .]`` with the momenta ``mu_k = M^w_k nu_k`` (eq. 15 corrected, summed) and the
    world joint twists ``sigma_k = nu_k - nu_{p(k)}``.  Expanding ``M^^w_k`` and telescoping
    the ``sigma`` along each path gives ``sum_{k in C(j)} M^^w_k [sigma_k .] = sum_{i in
    C^(j)} M^w_i [nu_i .] - M^^w_j [nu_j .]``, so ``G^^w_j = D^^w_j - M^^w_j [nu_j .] =
    sum_{i in C^(j)} G^w_i``: the composite blocks are the map of :func:`_force_blocks`
    applied to the subtree sums of the link quantities, one level-by-level pass.

    With the world accelerations ``alpha`` the same pass sums the link wrenches into the
    joint wrenches of eq. (38) in the world frame, ``A_j^{-T} f_j^{p(j)}``.
    """
    return subtree_sum(model, _link_quantities(model, R, p, nu, alpha, f_ext), -2)


def _composite(model: Model, R: Tensor, p: Tensor, nu: Tensor, alpha: Tensor | None = None,
               f_ext: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Composite blocks ``H^_j`` (*B, L, 6, 9) of eqs. (97)-(98) and, with ``alpha``, the
    world joint wrenches (*B, L, 6) (otherwise None), world frame (:func:`_composite_sums`).
    """
    x = _composite_sums(model, R, p, nu, alpha, f_ext)
    return _force_blocks(x), (None if alpha is None else x[..., 28:])


def composite_blocks(model: Model, kin: Kinematics) -> tuple[Tensor, Tensor, Tensor]:
    """``M^_j``, ``D^_j`` (eqs. 97-98) and ``G^_j = D^_j - M^_j [(A_j v_j) .]``, world frame.

    Returns three (*B, L, 6, 6) tensors; ``A_j^T M^w A_j`` is the paper's local ``M^_j``.
    """
    check_kinematics(model, kin)
    nu = A_vec(kin.R, kin.p, kin.v)
    H, _ = _composite(model, kin.R, kin.p, nu)
    M = 0.5 * H[..., 3:]
    G = torch.cat((torch.zeros_like(H[..., :3]), H[..., :3]), dim=-1)
    return M, G + matmul_motion_cross(M, nu), G


def _descendant_columns(a: Tensor, C: Tensor, H: Tensor, f_world: Tensor) -> Tensor:
    """``Psi_k = A_k^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)`` per DoF, (*B, nv, 6, 3).

    The second case of eq. (78) with eq. (74) corrected, in the world frame:
    ``Psi = G^_k rho2 + 2 M^_k rho3 - [f^w_k .] a = H^_k C - [f^w_k .] a`` (the last term for
    d theta only), with the world axes ``a`` (*B, nv, 6), the columns ``C`` of
    :func:`_force_columns`, and per DoF the composite block ``H`` (*B, nv, 6, 9) and world
    joint wrench ``f_world`` (*B, nv, 6) of its link: a batched product of the 6x9 and 9x3
    blocks.
    """
    Psi = (H @ C).unbind(-1)
    return _stack_columns((Psi[0] - force_cross_vec(f_world, a), Psi[1], Psi[2]))


def _force_products(a: Tensor, C: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """Row factors ``ell = a^T H^`` (*B, nv, 9) and descendant columns ``Psi`` (*B, nv, 6, 3)
    of every DoF (:func:`_descendant_columns`) from its link's composite sums ``x`` (*B, nv,
    34) of :func:`_composite_sums`.

    Eager: ``H^`` from :func:`_force_blocks` and batched products.  Under ``torch.compile``
    the products are written with the structure of ``H = [G_r, 2 M]`` (:func:`_link_quantities`)
    instead, about a tenth of the flops and no ``H`` in memory: ``a^T M = (M a)^T`` (``M`` is
    symmetric: :meth:`~torchcmtm.Model.inertia_symmetric`),
    ``a^T G_r = [2 mu_lin x a_lin + mu_ang x a_ang - (T + T^T) a_ang + 2 tr(T) a_ang]^T`` and,
    for a column ``c = [c_r; c_m]`` (3 + 6) of ``C``, ``H c = [-2 mu_lin x c_r; -mu_ang x c_r -
    (T + T^T) c_r + 2 tr(T) c_r] + 2 M c_m``.
    """
    if not torch.compiler.is_compiling():
        H = _force_blocks(x)
        return (a[..., None, :] @ H)[..., 0, :], _descendant_columns(a, C, H, x[..., 28:])
    m, h, Ibar = x[..., 0], x[..., 1:4], x[..., 4:13].unflatten(-1, (3, 3))
    mu_l, mu_a, T = x[..., 13:16], x[..., 16:19], x[..., 19:28].unflatten(-1, (3, 3))
    S = T + T.mT
    trT = T[..., 0, 0] + T[..., 1, 1] + T[..., 2, 2]
    a_l, a_a = a[..., :3], a[..., 3:]
    ell = torch.cat((2 * cross(mu_l, a_l) + cross(mu_a, a_a) - rot(S, a_a)
                     + 2 * trT[..., None] * a_a, 2 * inertia_apply(m, h, Ibar, a)), dim=-1)
    cols = C.mT                                                     # (*B, nv, 3, 9)
    c_r, c_m = cols[..., :3], cols[..., 3:]
    lin = -2 * cross(mu_l[..., None, :], c_r)
    ang = (-cross(mu_a[..., None, :], c_r) - rot(S[..., None, :, :], c_r)
           + 2 * trT[..., None, None] * c_r)
    Psi = torch.cat((lin, ang), -1) + 2 * inertia_apply(m[..., None], h[..., None, :],
                                                        Ibar[..., None, :, :], c_m)
    fa = force_cross_vec(x[..., 28:], a)
    Psi = torch.cat((Psi[..., :1, :] - fa[..., None, :], Psi[..., 1:, :]), -2)  # (*B, nv, 3, 6)
    return ell, _stack_columns(Psi.unbind(-2))


def _pair_products(model: Model, rows: Sequence[int] | None, ell: Tensor, a: Tensor,
                   C: Tensor, Psi: Tensor, anc: Tensor, desc: Tensor | None,
                   out: Tensor | None = None) -> Tensor:
    """Torque rows against all columns: ``ell_r . C_c`` on ancestor pairs, ``a_r . Psi_c``
    on descendant pairs, zero elsewhere (:func:`torque_jacobian`), (*B, n_r, 3 nv).

    rows: the DoFs of the rows (None: all); ell (*B, n_r, 9), a (*B, n_r, 6): row
    factors; C (*B, nv, 9, 3), Psi (*B, nv, 6, 3): columns (:func:`_force_columns`,
    :func:`_descendant_columns`); anc (n_r, 3 nv) bool and desc (n_r, 3 nv) (None for
    chains, whose pairs are all related) select the pairs.  Eager: two batched products
    (the first into ``out``) and a select.  Under ``torch.compile``: the 9- and 6-term sums
    written out (``addcmul``) on the ancestor and the descendant pairs only
    (:func:`_pair_lists`), and one gather into place, which inductor fuses into a few
    loops; the batched products would be external kernels, and a select would evaluate
    both sums at every entry.
    """
    if not torch.compiler.is_compiling():
        X = torch.matmul(ell, _flat_columns(C), out=out)
        Y = a @ _flat_columns(Psi)
        if desc is not None:
            Y = Y.mul_(desc)
        return torch.where(anc, X, Y, out=out)
    ra, ca, rd, cd, pos = (torch.tensor(x, dtype=torch.long, device=a.device)
                           for x in _pair_lists(model, rows))
    Cf, Pf = select(_flat_columns(C), -1, ca), select(_flat_columns(Psi), -1, cd)
    ell, a = select(ell, -2, ra), select(a, -2, rd)     # (*B, P, k)
    X = ell[..., 0] * Cf[..., 0, :]
    for k in range(1, 9):
        X = torch.addcmul(X, ell[..., k], Cf[..., k, :])
    Y = a[..., 0] * Pf[..., 0, :]
    for k in range(1, 6):
        Y = torch.addcmul(Y, a[..., k], Pf[..., k, :])
    flat = select(torch.cat((X, Y, X.new_zeros(X.shape[:-1] + (1,))), -1), -1, pos)
    return flat.unflatten(-1, (anc.shape[0], anc.shape[1]))


def _with_armature(model: Model, r: Tensor | None, flat: Tensor, in_place: bool) -> Tensor:
    """``flat`` (*B, n_r, 3 nv) torque rows with the rotor inertias ``d (armature_r psidot_r)
    / d psidot_r = armature_r`` added to their own ``psidot`` columns (r: the DoFs of the
    rows, None: all): with ``in_place`` n_r entries per sample written into ``flat`` (the
    eager output buffer, without autograd), else a new tensor with the rows of
    ``diag(armature)`` added (autograd, ``torch.func`` and ``torch.compile``: no scatter)."""
    nv = model.nv
    at = torch.arange(flat.shape[-2], device=flat.device)
    dofs = at if r is None else r
    arm = select(model.armature, -1, dofs)                                  # (*Bm, n_r)
    if in_place:
        flat[..., at, dofs + 2 * nv] += arm
        return flat
    own = dofs[:, None] == torch.arange(nv, device=flat.device)             # (n_r, nv)
    rotor = torch.where(own, arm[..., None], 0.0)                           # (*Bm, n_r, nv)
    return torch.cat((flat[..., :2 * nv], flat[..., 2 * nv:] + rotor), -1)


def _pair_lists(model: Model, rows: Sequence[int] | None
                ) -> tuple[list[int], list[int], list[int], list[int], list[int]]:
    """The related (row, column) pairs of :func:`_pair_products`, from the model's Python
    tables (no tensor data is read, so that ``torch.compile`` traces it as constants).

    Returns the row positions and columns of the ancestor pairs (``link(c) in P^(link(r))``)
    and of the descendant pairs, and for every entry of the (n_r, 3 nv) result, row-major,
    its place in ``[ancestor pairs | descendant pairs | 0]``.
    """
    rows = range(model.nv) if rows is None else rows
    dl, anc, nv = model.dof_link_list, model.ancestor_table, model.nv
    ra, ca, rd, cd, kind = [], [], [], [], []
    for i, r in enumerate(rows):
        for c in range(3 * nv):
            j, k = dl[r], dl[c % nv]
            if anc[j][k]:
                kind.append((0, len(ra)))
                ra.append(i)
                ca.append(c)
            elif anc[k][j]:
                kind.append((1, len(rd)))
                rd.append(i)
                cd.append(c)
            else:
                kind.append((2, 0))
    base = (0, len(ra), len(ra) + len(rd))
    return ra, ca, rd, cd, [base[t] + n for t, n in kind]


def _split(x: Tensor) -> Jacobian:
    """(..., 3 nv) columns [theta | psi | psidot] -> Jacobian of three (..., nv) tensors."""
    a, b, c = x.chunk(3, dim=-1)
    return Jacobian(a, b, c)


def _link_selection(model: Model, links) -> Tensor:
    if links is None:
        return torch.arange(model.n_links, device=model.device)
    idx = index_list("links", links, model.n_links, model.link_index, "links")
    return constant_tensor(idx, torch.long, model.device)


def _check_coords(coords: str) -> str:
    """ValueError unless ``coords`` is one of :data:`COORDS`; returns it."""
    return check_choice("coords", coords, COORDS)


def _masked(mask: Tensor, x: Tensor) -> Tensor:
    return torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))


def _on_ancestor_columns(model: Model, sel: Tensor, x: Tensor) -> Tensor:
    """``x (*B, n, k, 3 nv)`` of links ``sel`` with 0 in the columns (of all three blocks) of
    the DoFs whose link is not in ``P^(j)``, link j and its ancestors (eq. 33)."""
    return _masked(model.link_anc_cols[sel][:, None, :], x)


# --- coordinate maps (docs/equations.md sec. 6) ---------------------------------------------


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
    """Batched block-diagonal matrix from groups of equal square blocks (*, n_g, k_g, k_g)."""
    batch = torch.broadcast_shapes(*(b.shape[:-3] for b in blocks))
    m = sum(b.shape[-3] * b.shape[-1] for b in blocks)
    out = blocks[0].new_zeros(batch + (m * m,))
    start = 0
    for b in blocks:
        n, k = b.shape[-3], b.shape[-1]
        idx = start + torch.arange(n, device=b.device)[:, None, None] * k + torch.arange(
            k, device=b.device)[:, None]
        flat = (idx * m + (idx - torch.arange(k, device=b.device)[:, None]
                           + torch.arange(k, device=b.device))).flatten()
        out = out.index_copy(-1, flat, b.expand(batch + b.shape[-3:]).flatten(-3))
        start += n * k
    return out.unflatten(-1, (m, m))


def _blkdiag2(A: Tensor, B: Tensor) -> Tensor:
    """``blkdiag(A, B)`` of two batches of 3x3 blocks (*, 3, 3) -> (*, 6, 6)."""
    A, B = torch.broadcast_tensors(A, B)
    O = torch.zeros_like(A)
    return torch.cat((torch.cat((A, O), -1), torch.cat((O, B), -1)), -2)


def _with_columns(X: Tensor, idx: Tensor, new: Tensor) -> Tensor:
    """``X`` with its last-dimension entries ``idx`` replaced by ``new`` (*, len(idx)), the
    leading dimensions broadcast; out of place."""
    shape = torch.broadcast_shapes(X.shape[:-1], new.shape[:-1])
    return X.expand(shape + X.shape[-1:]).index_copy(-1, idx, new.expand(shape + new.shape[-1:]))


class _JetGroup(NamedTuple):
    """The jet of the joints of one multi-DoF type along the motion (docs/equations.md sec. 6).

    ``dofs (n, k)``: their DoF indices; ``J, Jd, Jdd (*B, n, k, k)``: the tangent map
    ``d theta = J dq`` and its first two time derivatives; ``psi, psid (*B, n, k)``: the
    joint velocity ``J qdot`` and its rate ``J qddot + Jd qdot``; ``qdot, qddot (*B, n,
    k)``: the coordinate rates.  ``Jdd`` is None where it was not asked for.
    """

    dofs: Tensor
    J: Tensor
    Jd: Tensor
    Jdd: Tensor | None
    psi: Tensor
    psid: Tensor
    qdot: Tensor
    qddot: Tensor


def _rate_jets(model: Model, q: Tensor, qdot: Tensor, qddot: Tensor, second: bool = True
               ) -> list[_JetGroup]:
    """One :class:`_JetGroup` per multi-DoF joint type from the coordinate rates.

    A spherical joint has ``J = J_r(q)`` (one :func:`~torchcmtm.spatial.so3_right_jacobian_jet`
    along ``(qdot, qddot)``); a free joint ``q = [p; r]`` has ``J = blkdiag(R^T, J_r(r))``
    with ``d/dt R^T = -[w x] R^T``.  q (*B, nq), qdot, qddot (*B, nv), one batch shape;
    ``second=False`` leaves ``Jdd`` out.
    """
    groups = []
    for t, idx in model.rotvec_groups:                                  # idx (n, k)
        qi, qdi, qddi = (select(x, -1, idx) for x in (q, qdot, qddot))  # (*B, n, k)
        r, rd, rdd = qi[..., -3:], qdi[..., -3:], qddi[..., -3:]
        Jr, Jrd, Jrdd = so3_right_jacobian_jet(r, rd, rdd if second else None)
        w = rot(Jr, rd)
        wd = rot(Jr, rdd) + rot(Jrd, rd)
        if t == JointType.SPHERICAL:
            groups.append(_JetGroup(idx, Jr, Jrd, Jrdd, w, wd, qdi, qddi))
            continue
        Rt = so3_exp(r).mT
        vl = rot(Rt, qdi[..., :3])
        vld = rot(Rt, qddi[..., :3]) - cross(w, vl)
        W, Wd = skew(w), skew(wd)
        WRt = W @ Rt
        Jdd = None if Jrdd is None else _blkdiag2(W @ WRt - Wd @ Rt, Jrdd)
        groups.append(_JetGroup(idx, _blkdiag2(Rt, Jr), _blkdiag2(-WRt, Jrd), Jdd,
                                torch.cat((vl, w), -1), torch.cat((vld, wd), -1), qdi, qddi))
    return groups


def _jet_groups(model: Model, q: Tensor, qd: Tensor, qdd: Tensor, qdot: Tensor | None = None
                ) -> list[_JetGroup]:
    """:func:`_rate_jets` of the library's state (qd = psi, qdd = psidot): the coordinate
    rates ``qdot = J^{-1} psi``, ``qddot = J^{-1} (psidot - Jd qdot)`` recovered first.

    ``qdot`` (*B, nv), when the state came from known rates (``psi = J qdot``), is used
    instead of ``J^{-1} psi``: near rotation angle 2 pi, where ``J_r`` becomes singular,
    recovering it from psi loses digits (about 4e-13 relative at 1e-3 from 2 pi, 3e-12 at
    1e-4, and more in what is built on it: qddot 6e-10 and 4e-8), and only ``qddot`` is recovered.
    """
    extra = () if qdot is None else (qdot.shape[:-1],)
    batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1], qdd.shape[:-1], *extra)
    q, qd, qdd = (x.expand(batch + x.shape[-1:]) for x in (q, qd, qdd))
    known = qdot is not None
    qdot = qd if qdot is None else qdot.expand(batch + qdot.shape[-1:])
    qddot = qdd
    for t, idx in model.rotvec_groups:                                  # idx (n, k)
        qi, psi, psid = (select(x, -1, idx) for x in (q, qd, qdd))       # (*B, n, k)
        r, w, wd = qi[..., -3:], psi[..., -3:], psid[..., -3:]
        Jinv = so3_right_jacobian_inv(r)
        rd = select(qdot, -1, idx)[..., -3:] if known else rot(Jinv, w)
        _, Jrd, _ = so3_right_jacobian_jet(r, rd, None)
        rdd = rot(Jinv, wd - rot(Jrd, rd))
        if t == JointType.FREE:
            R = so3_exp(r)
            pd = select(qdot, -1, idx)[..., :3] if known else rot(R, psi[..., :3])
            pdd = rot(R, cross(w, psi[..., :3]) + psid[..., :3])
            rd, rdd = torch.cat((pd, rd), -1), torch.cat((pdd, rdd), -1)
        flat = idx.flatten()
        if not known:
            qdot = _with_columns(qdot, flat, rd.flatten(-2))
        qddot = _with_columns(qddot, flat, rdd.flatten(-2))
    return _rate_jets(model, q, qdot, qddot)


def _jet_weights(grp: _JetGroup) -> tuple[Tensor, Tensor, Tensor]:
    """``W1, W2, W3`` of :class:`CoordinateJet` for one group, with ``[psi .]`` the 3D cross
    ``[w x]`` (spherical) or the 6D motion cross (free)."""
    op = skew if grp.psi.shape[-1] == 3 else motion_cross
    Vs, Vsd = op(grp.psi), op(grp.psid)
    VsJ = Vs @ grp.J
    return grp.Jd + VsJ, grp.Jdd + Vsd @ grp.J + Vs @ grp.Jd, 2 * grp.Jd + VsJ


def coordinate_jet(model: Model, q: Tensor, qd: Tensor, qdd: Tensor) -> CoordinateJet | None:
    """Jet map (docs/equations.md sec. 6) of every spherical and free joint (None if none).

    A spherical joint has ``R = exp([q x])``, ``theta``-tangent ``J = J_r(q)`` and
    ``psi = J_r qdot``, ``psidot = J_r qddot + Jd_r qdot``.  A free joint with
    ``q = [p; r]`` has ``J = blkdiag(R^T, J_r(r))`` (the SE(3) right tangent), and its left
    factor uses the 6D motion cross ``[psi .]``.  q (*B, nq), qd, qdd (*B, nv) are the
    library's state (qd = psi, qdd = psidot); qdot, qddot are recovered from them.
    """
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    return _coordinate_jet(_jet_groups(model, q, qd, qdd))


def _coordinate_jet(groups: list[_JetGroup]) -> CoordinateJet | None:
    """The :class:`CoordinateJet` of :func:`_rate_jets` groups (None if there are none)."""
    if not groups:
        return None
    weights = [(g.J, *_jet_weights(g)) for g in groups]
    dense = (_block_diag([w[i] for w in weights]) for i in range(4))
    return CoordinateJet(torch.cat([g.dofs.flatten() for g in groups]), *dense,
                         torch.cat([g.qdot.flatten(-2) for g in groups], -1),
                         torch.cat([g.qddot.flatten(-2) for g in groups], -1))


def _jet_inverse(model: Model, q: Tensor) -> Tensor:
    """``J^{-1}`` (*B, m, m) of the :class:`CoordinateJet` of q (*B, nq), in closed form (no
    linear solve, no host synchronisation on a GPU): ``J_r(q)^{-1}`` of a spherical joint
    (:func:`~torchcmtm.spatial.so3_right_jacobian_inv`), ``blkdiag(R, J_r(r)^{-1})`` of a
    free joint ``q = [p; r]``; blocks in the order of ``CoordinateJet.dofs``."""
    blocks = []
    for t, idx in model.rotvec_groups:                                  # idx (n, k)
        r = select(q, -1, idx)[..., -3:]
        Jinv = so3_right_jacobian_inv(r)                                 # (*B, n, 3, 3)
        blocks.append(Jinv if t == JointType.SPHERICAL else _blkdiag2(so3_exp(r), Jinv))
    return _block_diag(blocks)


def _theta_columns_to_q(model: Model, q: Tensor, X: Tensor, n_rows: int = 0) -> Tensor:
    """Re-express columns w.r.t. ``d theta`` as columns w.r.t. the entries of q.

    ``d theta = J(q) dq`` on spherical and free joints (``J = J_r(r)``, or
    ``blkdiag(R^T, J_r(r))`` for a free joint: the ``J`` of :func:`coordinate_jet`), so
    ``X_q = X_theta J`` there; other DoFs are unchanged.  Joint by joint, with only ``J``
    computed.  q (*B, nq); X (*B, *rows, nv) with ``n_rows`` row dimensions.
    """
    for t, idx in model.rotvec_groups:                                  # idx (n, k)
        r = select(q, -1, idx)[..., -3:]
        J = so3_right_jacobian(r)                                     # (*B, n, 3, 3)
        if t == JointType.FREE:
            J = _blkdiag2(so3_exp(r).mT, J)
        J = J.reshape(J.shape[:-3] + (1,) * n_rows + J.shape[-3:])
        flat = idx.flatten()
        cols = select(X, -1, idx)[..., None, :]                           # (.., n, 1, k)
        X = _with_columns(X, flat, (cols @ J)[..., 0, :].flatten(-2))
    return X


def _to_q_coords(jac: Jacobian, jet: CoordinateJet | None) -> Jacobian:
    """Chain ``[dT/dtheta, dT/dpsi, dT/dpsidot]`` through the jet map (columns = last dim)."""
    if jet is None:
        return jac
    idx = jet.dofs
    Tt, Tp, Tpd = (select(x, -1, idx) for x in jac)

    def mm(x, W):
        return x @ W.reshape(W.shape[:-2] + (1,) * (x.ndim - W.ndim) + W.shape[-2:])

    dq = mm(Tt, jet.J) + mm(Tp, jet.W1) + mm(Tpd, jet.W2)
    dqd = mm(Tp, jet.J) + mm(Tpd, jet.W3)
    dqdd = mm(Tpd, jet.J)
    return Jacobian(*(_with_columns(full, idx, new) for full, new in zip(jac, (dq, dqd, dqdd))))


def velocity_from_qdot(model: Model, q: Tensor, qdot: Tensor, qddot: Tensor
                       ) -> tuple[Tensor, Tensor]:
    """Joint velocities ``(qd, qdd)`` (v layout: psi, psidot) from coordinate rates.

    For spherical joints ``psi = J_r(q) qdot``, ``psidot = J_r qddot + Jd_r qdot``
    (docs/equations.md sec. 6); for a free root ``psi = [R^T pdot; J_r rdot]`` and its derivative;
    revolute and prismatic joints are unchanged.  q, qdot, qddot (*B, nq) -> (*B, nv) twice,
    new tensors (never views of the inputs).
    """
    q, qdot, qddot, _ = as_state(model, q, qdot, qddot, names=("q", "qdot", "qddot"))
    batch = torch.broadcast_shapes(q.shape[:-1], qdot.shape[:-1], qddot.shape[:-1])
    q, qdot, qddot = (x.expand(batch + x.shape[-1:]) for x in (q, qdot, qddot))
    groups = _rate_jets(model, q, qdot, qddot, second=False)
    if not groups:                                   # nothing replaced: copies, not views
        return qdot.clone(), qddot.clone()
    return _velocities(qdot, qddot, groups)


def _velocities(qdot: Tensor, qddot: Tensor, groups: list[_JetGroup]) -> tuple[Tensor, Tensor]:
    """``(psi, psidot)`` (*B, nv): the rates with each group's DoFs replaced by its own."""
    qd, qdd = qdot, qddot
    for grp in groups:
        flat = grp.dofs.flatten()
        qd = _with_columns(qd, flat, grp.psi.flatten(-2))
        qdd = _with_columns(qdd, flat, grp.psid.flatten(-2))
    return qd, qdd


# --- the four Jacobian families ---------------------------------------------------------------


def link_motion_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                         qdd: Tensor | None = None, *, coords: str = "tangent", links=None,
                         gravity=None) -> Jacobian:
    """Jacobian ``J_j`` of every link's ``dx_j = [d alpha_j; dv_j; dvd_j]`` (eqs. 51-59).

    ``d alpha_j`` is the local (right) tangent of the world pose, ``A_j^{-1} dA_j =
    [d alpha_j .]``; ``dv_j``, ``dvd_j`` vary the local twist and acceleration.  Equals
    ``jacfwd`` of ``[log(A_j^{-1} A_j(q + dq)); v_j; vd_j]`` of :func:`forward_kinematics`
    w.r.t. the joint variations.  ``gravity`` (None: the kinematic acceleration, as
    ``forward_kinematics``) shifts ``vd`` by the base acceleration ``[-g; 0]``.
    ``J_(j,k) = S_j^{-1} X_j^{-1} (X_k S_k^{p(k)} G_k)`` (eqs. 57, 59 with eq. 40).

    Args:
        links: link indices/names to return (default all): the cost is O(N) per link.
        coords: ``"tangent"`` (d theta, d psi, d psidot) or ``"q"`` (dq, dqdot, dqddot).

    Returns:
        :class:`Jacobian`, each field ``(*B, n_links, 18, nv)``.
    """
    return _link_motion(model, q, qd, qdd, coords, links, gravity)[0]


def _link_motion(model: Model, q: Tensor, qd: Tensor | None, qdd: Tensor | None, coords: str,
                 links, gravity) -> tuple[Jacobian, Tensor]:
    """:func:`link_motion_jacobian` and the selected links' local twists ``v (*B, n, 6)``,
    which its variations use."""
    _check_coords(coords)
    wm, (q, qd, qdd), _ = _world_motion_of(model, q, qd, qdd, gravity, None)
    sel = _link_selection(model, links)
    C = _column_matrix(_variations(model, wm)).unsqueeze(-3)               # (*B,1,18,3nv)
    R, p = select(wm.R, -3, sel), select(wm.p, -2, sel)
    v = A_inv_vec(R, p, select(wm.nu, -2, sel))
    dx = local_variation(R, p, v, C)
    jac = _split(_on_ancestor_columns(model, sel, dx))
    return (_to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac), v


def frame_motion_jacobian(model: Model, frames: Sequence[str] | str, q: Tensor,
                          qd: Tensor | None = None, qdd: Tensor | None = None, *,
                          coords: str = "tangent", gravity=None) -> Jacobian:
    """Jacobian of named frames' ``dx_f = [d alpha_f; dv_f; dvd_f]`` (the frames of
    :func:`~torchcmtm.frame_motion`: merged links, tool points).

    A frame rigidly attached to link l at ``A_f = A(p_f, R_f)`` has ``X_f = X_l X(A_f, 0,
    0)``: its twist and acceleration are ``A_f^{-1}`` of the link's (eqs. 46, 48 with no
    joint motion) and so is its pose tangent (``A_f^{-1} [d alpha_l .] A_f = [(A_f^{-1}
    d alpha_l) .]``, eq. 10), so each 6-row block of the frame's Jacobian is ``A_f^{-1}``
    times that of :func:`link_motion_jacobian`.  Equals ``jacfwd`` of ``[log(A_f^{-1}
    A_f(q + dq)); v_f; vd_f]`` of :func:`~torchcmtm.frame_motion` w.r.t. the joint
    variations.  The pose block is Pinocchio's ``computeFrameJacobian(..., LOCAL)``.  Frames
    on the world (a fixed root's merged links) do not move: zero.

    Args:
        frames: a frame name or a sequence of them.
        q, qd, qdd, coords, gravity: as :func:`link_motion_jacobian`.

    Returns:
        :class:`Jacobian`, each field ``(*B, n_frames, 18, nv)``.
    """
    return _frame_motion(model, frames, q, qd, qdd, coords, gravity)[0]


def frame_jacobian(model: Model, frames: Sequence[str] | str, q: Tensor,
                   reference: str = "local", *, coords: str = "tangent") -> Tensor:
    """Velocity Jacobian ``J_f (*B, F, 6, nv)`` of named frames: ``[v; w]_f = J_f psi``
    (Pinocchio's ``getFrameJacobian``), in one of Pinocchio's ``reference`` frames:

    * ``"local"``: the frame's local twist (the pose block of :func:`frame_motion_jacobian`);
    * ``"local_world_aligned"``: the velocity of the frame's origin and the angular velocity,
      world axes (``R_f`` times the local rows), the usual Jacobian of Cartesian control;
    * ``"world"``: the spatial twist about the world origin, world axes.

    Column r is the world axis ``a_r = A_{link(r)} K_r`` (the ``d theta`` column of eqs. 57,
    59) where link(r) is the frame's link or one of its ancestors, and 0 elsewhere (frames on
    the world: all 0), moved to the reference point and axes.  Only the link poses are
    computed.  ``coords="q"``: columns w.r.t. the entries of q (``J_f J`` with the ``J`` of
    :func:`coordinate_jet`), so that the ``local_world_aligned`` linear rows are ``d p_f /
    dq``.  ``"local"`` equals ``frame_motion_jacobian(...).dq[..., :6, :]`` (itself the
    ``jacfwd`` of the frames' pose tangent), and with ``coords="q"`` the first three rows of
    ``"local_world_aligned"`` are ``jacrev`` of ``frame_motion(model,
    forward_kinematics(model, q), frames).p`` w.r.t. q.
    """
    _check_coords(coords)
    check_choice("reference", reference, REFERENCES)
    q = as_state(model, q, expand=True)[0]                   # with the parameters' batch
    R, p, _, p_rel = link_poses(model, q, centred=True)    # about the first link's origin
    Rf, pf, frame_links = frame_placements(model, frames)
    dev = model.device
    links = constant_tensor([max(k, 0) for k in frame_links], torch.long, dev)
    on_link = constant_tensor([k >= 0 for k in frame_links], torch.bool, dev)
    a = world_axes(model, R, p)                                         # (*B, nv, 6)
    mask = model.ancestors.index_select(0, links)[:, model.dof_link] & on_link[:, None]
    a = torch.where(mask[..., None], a[..., None, :, :], 0.0)          # (*B, F, nv, 6)
    lin, ang = a[..., :3], a[..., 3:]
    if reference == "world":               # v at the world origin: v_O - w x p_O
        lin = lin - cross(ang, p_rel[..., None, None, 0, :].expand(ang.shape))
    else:                                  # v at the frame's origin: v_O + w x p_f
        Rl = select(R, -3, links)
        p_f = select(p, -2, links) + (Rl @ pf[..., None])[..., 0]     # (*B, F, 3)
        lin = lin + cross(ang, p_f[..., None, :].expand(ang.shape))
        if reference == "local":
            R_f = (Rl @ Rf).mT[..., None, :, :]                           # (*B, F, 1, 3, 3)
            lin, ang = (R_f @ lin[..., None])[..., 0], (R_f @ ang[..., None])[..., 0]
    J = torch.cat((lin, ang), dim=-1).mT                                # (*B, F, 6, nv)
    return _theta_columns_to_q(model, q, J, n_rows=2) if coords == "q" else J


def _frame_motion(model: Model, frames: Sequence[str] | str, q: Tensor, qd: Tensor | None,
                  qdd: Tensor | None, coords: str, gravity) -> tuple[Jacobian, Tensor]:
    """:func:`frame_motion_jacobian` and the frames' local twists ``v (*B, F, 6)``."""
    Rf, pf, frame_links = frame_placements(model, frames)
    links = sorted({k for k in frame_links if k >= 0}) or [0]       # [0]: all on the world
    J, v_links = _link_motion(model, q, qd, qdd, coords, links, gravity)
    rows = constant_tensor([links.index(k) if k >= 0 else 0 for k in frame_links],
                           torch.long, model.device)
    on_world = constant_tensor([k < 0 for k in frame_links], torch.bool, model.device)
    zero = torch.zeros((), dtype=model.dtype, device=model.device)

    def to_frames(x: Tensor) -> Tensor:
        blocks = select(x, -3, rows).unflatten(-2, (3, 6))       # (*B, F, 3, 6, nv)
        y = apply_A_inv(Rf[:, None], pf[:, None], blocks)
        return torch.where(on_world[:, None, None, None], zero, y).flatten(-3, -2)

    v = A_inv_vec(Rf, pf, select(v_links, -2, rows))
    return Jacobian(*(to_frames(x) for x in J)), torch.where(on_world[:, None], zero, v)


def classical_acceleration_jacobian(model: Model, frames: Sequence[str] | str, q: Tensor,
                                    qd: Tensor | None = None, qdd: Tensor | None = None, *,
                                    coords: str = "tangent", gravity=None) -> Jacobian:
    """Jacobian of named frames' classical acceleration ``a_c = [a + w x u; wd]``.

    ``a_c`` (:func:`~torchcmtm.classical_acceleration`) is a function of the frame's twist
    ``v = [u; w]`` and acceleration ``vd = [a; wd]``, so by the product rule

        d a_c = [ d a + [w x] du - [u x] dw ;  d wd ]

    with ``dv``, ``dvd`` the rows 6-11 and 12-17 of :func:`frame_motion_jacobian` (eqs. 10,
    46, 48 on top of 51-59) and ``v`` the frames' twists at the same state.  Equals
    ``jacfwd`` of ``classical_acceleration(*frame_motion(model, kin, frames)[2:])`` (kin:
    the kinematics with the base acceleration of ``gravity``) in either coordinates; with
    gravity the first half is the derivative of an accelerometer's reading ``R^T (p'' -
    g)``.  Frames on the world do not move: zero.

    Args:
        frames: a frame name or a sequence of them (every link is a frame too).
        q, qd, qdd, coords, gravity: as :func:`link_motion_jacobian`.

    Returns:
        :class:`Jacobian`, each field ``(*B, n_frames, 6, nv)``.
    """
    jac, v = _frame_motion(model, frames, q, qd, qdd, coords, gravity)   # v (*B, F, 6)
    Wu, Ww = skew(v[..., :3]), skew(v[..., 3:])                     # [u x], [w x]

    def classical(x: Tensor) -> Tensor:
        du, dw, da, dwd = x[..., 6:9, :], x[..., 9:12, :], x[..., 12:15, :], x[..., 15:, :]
        lin = da + Ww @ du - Wu @ dw
        return torch.cat((lin, dwd.expand(lin.shape)), dim=-2)

    return Jacobian(*(classical(x) for x in jac))


def _to_local_wrench(wm: WorldMotion, sel: Tensor, W: Tensor) -> Tensor:
    """World wrench columns (*B, n, 6, m) to the frames of links ``sel``: ``A_j^T W``."""
    return apply_A_T(select(wm.R, -3, sel), select(wm.p, -2, sel), W)


def _pair_blocks(model: Model, sel: Tensor, H: Tensor, C: Tensor) -> Tensor:
    """``H_j C = G_j rho2 + 2 M_j rho3`` for links ``sel`` on their ancestor pairs, world
    frame; H (*B, L, 6, 9), C (*B, 9, 3nv) -> (*B, n, 6, 3nv)."""
    return _on_ancestor_columns(model, sel, select(H, -3, sel) @ C.unsqueeze(-3))


def link_force_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                        qdd: Tensor | None = None, *, coords: str = "tangent", links=None,
                        gravity=GRAVITY) -> Jacobian:
    """Jacobian ``L_j`` of every link's inertial force ``f_j`` (eqs. 60-64, corrected D).

    ``L_(j,k) = H_j J_(j,k)`` with ``H_j = [O, D_j, M_j]``.  Equals ``jacfwd`` of
    ``inverse_dynamics(...).f_link`` w.r.t. the joint variations (for any ``f_ext``: local
    external wrenches do not vary with the state).  Returns :class:`Jacobian`, each
    ``(*B, n_links, 6, nv)``.
    """
    _check_coords(coords)
    wm, (q, qd, qdd), _ = _world_motion_of(model, q, qd, qdd, gravity, None)
    sel = _link_selection(model, links)
    H = _force_blocks(_link_quantities(model, wm.R, wm.p, wm.nu))
    blocks = _pair_blocks(model, sel, H, _flat_columns(_force_columns(model, wm)))
    jac = _split(_to_local_wrench(wm, sel, blocks))
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


def joint_wrench_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                          qdd: Tensor | None = None, *, coords: str = "tangent", links=None,
                          gravity=GRAVITY, f_ext: Tensor | None = None) -> Jacobian:
    """Jacobian ``N_j`` of every joint's constraint wrench ``f_j^{p(j)}`` (eqs. 66-78).

    The 6D wrench each joint transmits (``inverse_dynamics(...).f_joint``, Pinocchio's
    ``data.f``), differentiated w.r.t. all joints: ``N_(j,k) = H^_j J_(j,k)`` for ``k`` in
    ``P^(j)`` and ``(A_k^j)^{-T} (H^_k J_(k,k) - [f_k^{p(k)} .] T G_k)`` for descendants.
    Equals ``jacfwd`` of ``inverse_dynamics(...).f_joint``.  Returns :class:`Jacobian`,
    each ``(*B, n_links, 6, nv)``, local link frames.
    """
    _check_coords(coords)
    wm, (q, qd, qdd), f_ext = _world_motion_of(model, q, qd, qdd, gravity, f_ext)
    sel = _link_selection(model, links)
    C = _force_columns(model, wm)
    H, f_joint = _composite(model, wm.R, wm.p, wm.nu, wm.alpha, f_ext)
    blocks = _pair_blocks(model, sel, H, _flat_columns(C))
    Psi = _flat_columns(_descendant_columns(wm.a, C, model.per_dof(H, -3),
                                            model.per_dof(f_joint, -2)))
    Psi = Psi.unsqueeze(-3)
    blocks = blocks + _masked(model.link_desc_cols[sel][:, None, :], Psi)
    jac = _split(_to_local_wrench(wm, sel, blocks))
    return _to_q_coords(jac, coordinate_jet(model, q, qd, qdd)) if coords == "q" else jac


def _torque_factors(model: Model, q: Tensor, qd: Tensor, qdd: Tensor, base_acc, f_ext):
    """World axes ``a (*B, nv, 6)``, column blocks ``C (*B, nv, 9, 3)`` and the composite
    sums ``x (*B, L, 34)`` of :func:`_composite_sums` (blocks ``H^`` and joint wrenches) of
    one state."""
    wm = world_motion(model, q, qd, qdd, base_acc)
    return wm.a, _force_columns(model, wm), _composite_sums(model, wm.R, wm.p, wm.nu,
                                                            wm.alpha, f_ext)


def _state_inputs(model: Model, vectors: dict[str, Tensor], batch: torch.Size, gravity, f_ext
                  ) -> tuple[dict[str, Tensor], Tensor | None, Tensor | None, torch.Size]:
    """The checked base acceleration (from gravity) and external wrenches, the full batch
    shape and the (*B, n) ``vectors`` expanded to it (views): gravity and ``f_ext`` may carry
    batch dims the state lacks."""
    g, f_ext, batch = check_loads(model, gravity, f_ext, batch)
    return {k: v.expand(batch + v.shape[-1:]) for k, v in vectors.items()}, g, f_ext, batch


def _world_motion_of(model: Model, q, qd, qdd, gravity, f_ext
                     ) -> tuple[WorldMotion, tuple[Tensor, Tensor, Tensor], Tensor | None]:
    """The checked state expanded to the full batch (:func:`_state_inputs`), its
    :func:`~torchcmtm.kinematics.world_motion` and the checked ``f_ext``: the set-up of the
    unchunked link Jacobians."""
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    state, g, f_ext, _ = _state_inputs(model, dict(q=q, qd=qd, qdd=qdd), batch, gravity, f_ext)
    q, qd, qdd = state.values()
    return world_motion(model, q, qd, qdd, g), (q, qd, qdd), f_ext


def _in_state_chunks(run, model: Model, vectors: dict[str, Tensor], batch, gravity, f_ext,
                     chunk_size: int | None, out_shape: tuple[int, ...] | None = None):
    """``run(model, **vectors, base_acc, f_ext)`` over chunks of the batch (``_batching``).

    ``vectors`` are (*B, n) inputs; gravity becomes the base acceleration
    (:func:`_state_inputs`); ``chunk_size`` -1 picks
    :func:`~torchcmtm._batching.default_chunk`; ``out_shape`` as
    :func:`~torchcmtm._batching.in_chunks`.
    """
    vectors, g, f_ext, batch = _state_inputs(model, vectors, batch, gravity, f_ext)
    chunk = check_chunk_size(chunk_size, model)
    return in_chunks(run, model, dict(vectors, base_acc=g, f_ext=f_ext),
                     dict(dict.fromkeys(vectors, 1), base_acc=1, f_ext=2), batch, chunk,
                     out_shape)


def torque_jacobian(model: Model, q: Tensor, qd: Tensor | None = None,
                    qdd: Tensor | None = None, *, coords: str = "tangent",
                    rows: Sequence[int | str] | int | str | None = None, gravity=GRAVITY,
                    f_ext: Tensor | None = None, chunk_size: int | None = -1) -> Jacobian:
    """``d tau / d(q, qd, qdd)`` = ``K^T N`` (eqs. 39, 78), each ``(*B, nv, nv)``, with
    ``diag(model.armature)`` in ``d tau / d psidot`` (rotor inertias).

    Equals ``jacfwd`` of ``inverse_dynamics(model, q, qd, qdd).tau`` w.r.t. the joint
    variations; in tangent coordinates it equals Pinocchio's ``computeRNEADerivatives``
    (``dtau_dq``, ``dtau_dv``, ``M``), whose ``dtau/dpsidot`` is the mass matrix; with
    ``coords="q"`` ``dtau/dqddot`` is ``M J`` (the ``J`` of :func:`coordinate_jet`, the
    identity on revolute and prismatic DoFs).
    Row r (link j) against column c (link k): ``a_r^T (G^_j rho2_c + 2 M^_j rho3_c)`` if
    ``k in P^(j)`` and ``a_r^T Psi_c`` if ``k in Desc(j)``, with the world axis ``a_r = A_j K_r``.

    Args:
        model, q, qd, qdd, gravity, f_ext: as :func:`~torchcmtm.inverse_dynamics`.
        coords: ``"tangent"`` (d theta, d psi, d psidot: right tangent of the joint pose,
            joint velocity, its derivative) or ``"q"``: the user's (q, qdot, qddot), with
            ``qdot`` the time derivative of the rotation-vector coordinates
            (:func:`velocity_from_qdot` gives the matching ``qd``, ``qdd``).
        rows: joints (indices in model order, negative ones from the end, or names) whose
            torque rows are wanted, one or a sequence; only
            their DoF rows are returned, ``(*B, n_rows, nv)``, each in O(N).
        chunk_size: samples per chunk of the flattened batch; -1 picks a cache-friendly size
            on CPU (no chunking on GPUs or under ``torch.compile``), None disables chunking.
    """
    _check_coords(coords)
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    anc, desc = model.anc_cols, None if model.is_chain else model.desc_cols
    r = dofs = None                                            # all rows
    if rows is not None:
        joints = index_list("rows", rows, model.n_links, model.joint_index, "joints")
        dofs = [d for j in joints for d in model.joint_dofs(j)]
        r = constant_tensor(dofs, torch.long, model.device)
        anc, desc = anc[r], None if desc is None else desc[r]
    n_r = model.nv if r is None else r.numel()

    def run(model, q, qd, qdd, base_acc, f_ext, out=None):
        a, C, x = _torque_factors(model, q, qd, qdd, base_acc, f_ext)
        ell, Psi = _force_products(a, C, model.per_dof(x, -2))  # per DoF
        ell_r, a_r = (ell, a) if r is None else (select(ell, -2, r), select(a, -2, r))
        flat = _pair_products(model, dofs, ell_r, a_r, C, Psi, anc, desc, out)
        jac = _split(_with_armature(model, r, flat, in_place=out is not None))
        if coords == "q":
            jac = _to_q_coords(jac, coordinate_jet(model, q, qd, qdd))
        return jac

    # tangent Jacobians without autograd or torch.func transforms (out= arguments support
    # neither) are written chunk by chunk into one output
    direct = (coords == "tangent" and not torch.compiler.is_compiling()
              and not under_func_transform()
              and not _needs_grad(model, q, qd, qdd, gravity, f_ext))
    out = _in_state_chunks(run, model, dict(q=q, qd=qd, qdd=qdd), batch, gravity, f_ext,
                           chunk_size, (n_r, 3 * model.nv) if direct else None)
    return _split(out) if direct else out


def _needs_reverse_grad(model: Model, *inputs) -> bool:
    """Whether reverse-mode autograd would record a result computed from ``inputs`` and the
    model: grad mode on and some tensor input or model parameter requires grad."""
    tensors = [x for x in inputs if isinstance(x, Tensor)] + list(model.parameters().values())
    return torch.is_grad_enabled() and any(x.requires_grad for x in tensors)


def _needs_grad(model: Model, *inputs) -> bool:
    """Whether autograd of either mode would record the result: :func:`_needs_reverse_grad`
    or forward-mode AD active (:func:`~torchcmtm._batching.forward_ad_active`)."""
    return _needs_reverse_grad(model, *inputs) or forward_ad_active()


def _vjp_weights(u: Tensor, nu: Tensor, sigma: Tensor, delta: Tensor, z: Tensor) -> Tensor:
    """Per-link weights ``W_k`` (*B, L, 6, 3) with ``u_k . C_c + z_k . a_c [theta column] =
    a_c^T W_k`` for every column c of link k, so that the column blocks ``C`` of
    :func:`_force_columns` are never formed.

    ``C_c`` is bilinear in the world axis ``a = a_c`` and the link's ``nu, sigma`` and
    ``delta = alpha - varsigma`` (:func:`~torchcmtm.cmtm.joint_variation_blocks`).  With
    ``u = [u_1 (3, meets the angular half of rho2); u_2 (6, meets rho3)]``, ``P = [0;
    u_1]`` and ``y^T [x .] a = ([y .] x) . a`` (``[x .]^T y = [y .] x``, eq. 16 as corrected;
    :func:`~torchcmtm.spatial.force_cross_vec`), writing ``y_x = [u_2 .] x`` for ``x = nu,
    sigma, delta``, the three columns (d theta, d psi, d psidot) of ``W`` are

        w_psi    = P + y_nu - y_sigma / 2
        w_theta  = [(P + y_nu / 2) .] nu - [w_psi .] sigma + y_delta / 2 + z
        w_psidot = u_2 / 2.

    u (*B, L, 9), z (*B, L, 6) and the twists (*B, L, 6), world frame.
    """
    u1, u2 = u[..., :3], u[..., 3:]
    P = torch.cat((torch.zeros_like(u1), u1), dim=-1)
    y_nu, y_sigma, y_delta = (force_cross(u2) @ torch.stack((nu, sigma, delta), -1)).unbind(-1)
    w_psi = P + y_nu - 0.5 * y_sigma
    w_theta = (force_cross_vec(P + 0.5 * y_nu, nu) - force_cross_vec(w_psi, sigma)
               + 0.5 * y_delta + z)
    return torch.stack((w_theta, w_psi, 0.5 * u2), dim=-1)


def torque_vjp(model: Model, q: Tensor, qd: Tensor | None, qdd: Tensor | None, grad: Tensor,
               *, coords: str = "tangent", gravity=GRAVITY, f_ext: Tensor | None = None,
               chunk_size: int | None = -1) -> Jacobian:
    """``grad^T d tau / d(q, qd, qdd)`` in O(N) per sample, without forming the Jacobian.

    The torque Jacobian of eqs. 39, 78 weighted by ``grad``: equals ``grad[..., None, :] @
    torque_jacobian(...)`` for each block (and so the ``torch.func.vjp`` of inverse dynamics
    w.r.t. the joint variations).  The pair factors
    of :func:`torque_jacobian` collapse under the row weights: with the weighted axes of
    each link ``b_j = sum_{link(r) = j} grad_r a_r``, a column c of link k receives
    ``Lambda_k . C_c + Gamma_k . Psi_c`` with ``Lambda_k = sum_{j in C^(k)} H_j^T b_j`` (a
    subtree sum) and ``Gamma_k = sum_{j in P(k)} b_j`` (a sum over the strict ancestors),
    both one level-by-level pass.  As ``Psi_c = H_k C_c - [f_k .] a_c`` (theta column
    only for the last term) and ``[f .]^T = -[f .]``, that is ``u_k . C_c + z_k . a_c``
    with ``u_k = Lambda_k + H_k^T Gamma_k`` and ``z_k = [f_k .] Gamma_k``, all per link;
    :func:`_vjp_weights` turns them into a 6x3 matrix per link, and each DoF's three entries
    are its world axis times its link's matrix.

    Args:
        qd, qdd: (*B, nv), or None for zeros, as in :func:`torque_jacobian`, but required
            arguments here (``grad`` follows them).
        grad: (*B, nv) weights of the torque rows.  Other arguments as
            :func:`torque_jacobian`.

    Returns:
        :class:`Jacobian` of three (*B, nv) vectors.
    """
    _check_coords(coords)
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    grad = as_vector("grad", grad, model, model.nv)
    check_broadcast("grad", grad.shape[:-1], batch)
    batch = torch.broadcast_shapes(batch, grad.shape[:-1])

    def run(model, q, qd, qdd, base_acc, f_ext, grad):
        vjp = _vjp_tangent(model, world_motion(model, q, qd, qdd, base_acc), f_ext, grad)
        if coords == "q":
            vjp = _vjp_to_q_coords(vjp, _jet_groups(model, q, qd, qdd))
        return vjp

    return _in_state_chunks(run, model, dict(q=q, qd=qd, qdd=qdd, grad=grad), batch, gravity,
                            f_ext, chunk_size)


def _vjp_tangent(model: Model, wm: WorldMotion, f_ext: Tensor | None, grad: Tensor) -> Jacobian:
    """:func:`torque_vjp` in tangent coordinates from the world motion of the state (its
    derivation there), with the rotor inertias' ``grad * armature`` in the psidot part;
    grad (*B, nv), f_ext checked or None."""
    x = _composite_sums(model, wm.R, wm.p, wm.nu, wm.alpha, f_ext)
    H, f_joint = _force_blocks(x), x[..., 28:]
    shape = torch.broadcast_shapes(wm.a.shape[:-2], grad.shape[:-1])
    b = model.link_sums((grad[..., None] * wm.a).expand(shape + (model.nv, 6)), -2)
    gam = ancestor_sum(model, b, -2)                                         # (*B, L, 6)
    bH = torch.stack((b, gam), dim=-2) @ H                                   # (*B, L, 2, 9)
    u = subtree_sum(model, bH[..., 0, :], -2) + bH[..., 1, :]                # (*B, L, 9)
    W = _vjp_weights(u, wm.nu, wm.sigma, wm.alpha - wm.varsigma,
                     force_cross_vec(f_joint, gam))                          # (*B, L, 6, 3)
    out = (wm.a[..., None, :] @ model.per_dof(W, -3))[..., 0, :]             # (*B, nv, 3)
    vjp = _split(out.mT.flatten(-2))
    return vjp._replace(dqdd=vjp.dqdd + grad * model.armature)


def _row_cross(v: Tensor, psi: Tensor) -> Tensor:
    """Rows ``v^T [psi .]``: ``v x w`` for 3-vectors (``v^T [w x] = (v x w)^T``), else the
    6D ``[v .] psi`` (``[psi .]^T v = [v .] psi``, eq. 16 as corrected).  v (*, k), psi (*, k)."""
    return cross(v, psi) if psi.shape[-1] == 3 else force_cross_vec(v, psi)


def _vjp_to_q_coords(vjp: Jacobian, groups: list[_JetGroup]) -> Jacobian:
    """Row vectors ``g^T [T_theta, T_psi, T_psidot]`` chained through the jet map, joint by
    joint, without its ``W`` blocks: with ``v^T W1 = v^T Jd + (v^T [psi .]) J`` and so on
    (:class:`CoordinateJet`), and ``c = g_psi + g_psidot^T [psi .]``,

        g_q     = (g_theta + g_psi^T [psi .] + g_psidot^T [psidot .]) J + c Jd + g_psidot Jdd
        g_qdot  = c J + 2 g_psidot Jd
        g_qddot = g_psidot J.
    """
    out = list(vjp)
    for grp in groups:
        idx = grp.dofs.flatten()
        vt, vp, vpd = (select(x, -1, grp.dofs) for x in vjp)            # (*B, n, k)
        c = vp + _row_cross(vpd, grp.psi)
        a0 = vt + _row_cross(vp, grp.psi) + _row_cross(vpd, grp.psid)
        by_J = torch.stack((a0, c, vpd), -2) @ grp.J                    # (*B, n, 3, k)
        by_Jd = torch.stack((c, 2 * vpd), -2) @ grp.Jd                  # (*B, n, 2, k)
        by_Jdd = (vpd[..., None, :] @ grp.Jdd)[..., 0, :]
        new = (by_J[..., 0, :] + by_Jd[..., 0, :] + by_Jdd, by_J[..., 1, :] + by_Jd[..., 1, :],
               by_J[..., 2, :])
        out = [_with_columns(full, idx, x.flatten(-2)) for full, x in zip(out, new)]
    return Jacobian(*out)


__all__ = [
    "Jacobian",
    "CoordinateJet",
    "link_motion_jacobian",
    "frame_motion_jacobian",
    "frame_jacobian",
    "classical_acceleration_jacobian",
    "link_force_jacobian",
    "joint_wrench_jacobian",
    "torque_jacobian",
    "torque_vjp",
    "composite_blocks",
    "coordinate_jet",
    "velocity_from_qdot",
]
