"""The conventional torque Jacobian of the paper's reference [25], as a baseline.

Suleiman et al. (ICRA 2008), building on Park, Bobrow and Ploen, differentiate the classical
Newton-Euler recursion "with respect to the coordinates of one joint ... according to the
recursive formula, and it is applied for every joint coordinate" (paper, Sec. I).  For each
joint k (a Python loop over k) :class:`ConventionalJacobian` propagates the
directional derivatives of the link velocities and accelerations along d/dq_k, d/dqdot_k
and d/dqddot_k from link k to the leaves, then those of the joint wrenches from the leaves
back to the base: column k of ``d tau / d(q, qd, qdd)``.  All N columns cost O(N^2), and so
does any single row (the paper's Fig. 2 times row 0).

The recursion uses the library's conventions (local frames, twists ``[v; w]``, wrenches
``[f; n]``, link frame = joint frame, ``A_i^{p(i)} = A(p_off, R_off) exp([(K_i q_i) .])``,
gravity as the base acceleration ``[-g; 0]``), written with plain 3-vector and 3x3 torch
ops, vectorised over the batch and over the links of one tree level like the library.  Every
3-vector is stored as a column, ``(*B, n, 3, c)`` for the n links of a level: c = 1 for the
nominal values, c = 3 for the derivatives along (dq_k, dqd_k, dqdd_k), so that the three
directions of joint k ride in the same 3x3 products.  Only 1-DoF joints (revolute,
prismatic) are supported, as in [25].

Newton-Euler, with ``u_i = A_i^{-1} v_{p(i)}`` the parent twist seen in link i, ``s_i`` the
joint screw (``K_i``), ``x`` the motion cross product and ``x*`` its dual on wrenches:

    v_i   = u_i + s_i qd_i
    vd_i  = A_i^{-1} vd_{p(i)} + s_i qdd_i + u_i x (s_i qd_i)
    f_i   = M_i vd_i + v_i x* (M_i v_i)                      link inertial wrench
    F_i   = f_i + sum_{c child of i} A_c^{-T} F_c             joint wrench (Pinocchio data.f)
    tau_i = s_i . F_i

Since ``d A_k^{-1} / d q_k = -[s_k .] A_k^{-1}``, the derivatives along joint k are

    link k:       d v_k  = (u_k x s_k, s_k, 0)                               for (dq, dqd, dqdd)
                  d vd_k = ((A_k^{-1} vd_{p(k)}) x s_k + (u_k x s_k) x (s_k qd_k), u_k x s_k, s_k)
    descendants:  d v_j  = A_j^{-1} d v_{p(j)},
                  d vd_j = A_j^{-1} d vd_{p(j)} + (A_j^{-1} d v_{p(j)}) x (s_j qd_j)
    all links:    d f_j  = M_j d vd_j + d v_j x* (M_j v_j) + v_j x* (M_j d v_j)
                  d F_j  = d f_j + sum_c A_c^{-T} d F_c  (+ A_k^{-T} (s_k x* F_k) if c = k, dq)
                  d tau_j = s_j . d F_j
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

import torchcmtm
from torchcmtm import JointType, Model
from torchcmtm.kinematics import joint_poses
from torchcmtm.spatial import skew

GRAVITY = (0.0, 0.0, -9.81)


class Twist(NamedTuple):
    """A spatial vector (twist or wrench) as two sets of 3-vector columns (*, 3, c)."""

    lin: Tensor
    ang: Tensor

    def __add__(self, other):  # type: ignore[override]
        return Twist(self.lin + other.lin, self.ang + other.ang)

    def cols(self, sl: slice) -> Twist:
        return Twist(self.lin[..., sl], self.ang[..., sl])


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Column-wise cross products a x b of (*, 3, c) tensors (broadcasting)."""
    if a.ndim < b.ndim:
        a = a.reshape((1,) * (b.ndim - a.ndim) + a.shape)
    elif b.ndim < a.ndim:
        b = b.reshape((1,) * (a.ndim - b.ndim) + b.shape)
    return torch.linalg.cross(a, b, dim=-2)


def _motion_cross(a: Twist, b: Twist) -> Twist:
    """a x b for twists (the Lie bracket ``[a .] b``)."""
    return Twist(_cross(a.ang, b.lin) + _cross(a.lin, b.ang), _cross(a.ang, b.ang))


def _force_cross(v: Twist, f: Twist) -> Twist:
    """v x* f = ``-[v .]^T f`` for a twist v and a wrench f."""
    return Twist(_cross(v.ang, f.lin), _cross(v.lin, f.lin) + _cross(v.ang, f.ang))


class _Level(NamedTuple):
    """Data of one tree level of n links (in level order): pose terms R, Rt, Px depend on
    q, the rest on the model only."""

    Rt: Tensor       # (*B, n, 3, 3) R^T of the joint pose A_i^{p(i)} = (R, p)
    R: Tensor        # (*B, n, 3, 3)
    Px: Tensor       # (*B, n, 3, 3) [p x]
    s: Twist         # (n, 3, 1) joint screws K_i
    mass: Tensor     # (n, 1, 1)
    com: Tensor      # (n, 3, 1)
    Ic: Tensor       # (n, 3, 3) inertia about the centre of mass
    parent: Tensor | None   # (n,) parent slots in the previous level; None: one-to-one


def _to_child(L: _Level, t: Twist) -> Twist:
    """``A^{-1} t``: a parent-frame twist in the child frame, ``[R^T (v - p x w); R^T w]``."""
    return Twist(L.Rt @ (t.lin - L.Px @ t.ang), L.Rt @ t.ang)


def _to_parent(L: _Level, f: Twist) -> Twist:
    """``A^{-T} f``: a child-frame wrench in the parent frame, ``[R f; p x (R f) + R n]``."""
    lin = L.R @ f.lin
    return Twist(lin, L.Px @ lin + L.R @ f.ang)


def _inertia(L: _Level, t: Twist) -> Twist:
    """``M t`` about the frame origin: ``h = m (v + w x c)``, ``[h; Ic w + c x h]``."""
    h = L.mass * (t.lin + _cross(t.ang, L.com))
    return Twist(h, L.Ic @ t.ang + _cross(L.com, h))


def _gather(L: _Level, t: Twist) -> Twist:
    """Parent values (previous level, links along dim -3) for the links of this level."""
    if L.parent is None:
        return t
    return Twist(t.lin.index_select(-3, L.parent), t.ang.index_select(-3, L.parent))


def _add_to_parents(L: _Level, prev: Twist, t: Twist) -> Twist:
    """``prev[parent[i]] += t[i]`` along the link dimension -3."""
    if L.parent is None:
        return prev + t
    return Twist(prev.lin.index_add(-3, L.parent, t.lin), prev.ang.index_add(-3, L.parent, t.ang))


class ConventionalJacobian:
    """``d tau / d(q, qd, qdd)`` by differentiating Newton-Euler joint by joint ([25]).

    The model's constant tables (per level: screws, inertias, parent slots; per joint k:
    its screw one-hot over its level) are built once here, as :class:`torchcmtm.Model`
    builds those of the CMTM method; a call computes the joint poses, the nominal
    Newton-Euler pass and one derivative pass per joint.

    Args:
        model: a tree of revolute and prismatic joints (the method of [25] is for 1-DoF
            joints), unbatched parameters.
    """

    def __init__(self, model: Model):
        bad = [n for n, t in zip(model.joint_names, model.joint_types)
               if t not in (JointType.REVOLUTE, JointType.PRISMATIC)]
        if bad:
            raise ValueError(f"conventional_torque_jacobian handles 1-DoF joints only; {bad} "
                             "are not revolute or prismatic")
        self.model = model
        self.constants: list[_Level] = []                      # R, Rt, Px left empty
        for d, (s, e) in enumerate(model.levels):
            links = model.level_order[s:e]
            K = model.K_dof[links][..., None]                  # one DoF per link: (n, 6, 1)
            parent = model.level_parent[d]
            if parent is not None and parent.tolist() == list(range(e - s)) \
                    and e - s == model.levels[d - 1][1] - model.levels[d - 1][0]:
                parent = None                                  # one child per parent, in order
            self.constants.append(_Level(None, None, None, Twist(K[:, :3], K[:, 3:]),
                                         model.mass[links][:, None, None],
                                         model.com[links][..., None], model.inertia[links],
                                         parent))
        pos = model.level_order_inv.tolist()
        self.screws: list[Twist] = []                          # s_k at k, zero elsewhere
        for k in range(model.n_links):
            L, (s, e) = self.constants[model.depth[k]], model.levels[model.depth[k]]
            pick = torch.zeros(e - s, 1, 1, dtype=model.dtype, device=model.device)
            pick[pos[k] - s] = 1.0                             # one-hot over k's level
            self.screws.append(Twist(L.s.lin * pick, L.s.ang * pick))

    def _levels(self, q: Tensor) -> list[_Level]:
        """The levels with their joint poses ``A_i^{p(i)}`` filled in
        (:func:`~torchcmtm.kinematics.joint_poses`)."""
        model = self.model
        R_rel, p_rel = joint_poses(model, q)
        out = []
        for (s, e), L in zip(model.levels, self.constants):
            links = model.level_order[s:e]
            R, p = R_rel.index_select(-3, links), p_rel.index_select(-2, links)
            out.append(L._replace(Rt=R.mT, R=R, Px=skew(p)))
        return out

    def __call__(self, q: Tensor, qd: Tensor, qdd: Tensor, gravity=GRAVITY
                 ) -> torchcmtm.Jacobian:
        """The Jacobian at (q, qd, qdd) (*B, nv), gravity (3,) or None: three (*B, nv, nv)
        tensors; column k comes from its own forward and backward pass.  Equals
        :func:`torchcmtm.torque_jacobian`."""
        model = self.model
        if not (q.shape == qd.shape == qdd.shape) or q.ndim < 1 or q.shape[-1] != model.nv:
            raise ValueError(f"q, qd, qdd must all have shape (*B, {model.nv}); got "
                             f"{tuple(q.shape)}, {tuple(qd.shape)}, {tuple(qdd.shape)}")
        dt, dev, batch = q.dtype, q.device, q.shape[:-1]
        Ls = self._levels(q)
        nlev, spans = len(Ls), model.levels
        qd_l = [qd.index_select(-1, model.level_order[s:e])[..., None, None] for s, e in spans]
        qdd_l = [qdd.index_select(-1, model.level_order[s:e])[..., None, None]
                 for s, e in spans]
        g = torch.zeros(3, 1, dtype=dt, device=dev) if gravity is None else \
            torch.as_tensor(gravity, dtype=dt, device=dev).reshape(3, 1)

        # --- nominal Newton-Euler: u, w = A^{-1} vd_parent, v, s qd, M v, F; columns (*B,n,3,1)
        u, w, v, vd, sqd, Mv, F = [], [], [], [], [], [], []
        for d, L in enumerate(Ls):
            if d == 0:
                zero = torch.zeros(batch + (spans[0][1], 3, 1), dtype=dt, device=dev)
                u_d = Twist(zero, zero)
                w_d = _to_child(L, Twist(zero - g, zero))           # base acceleration [-g; 0]
            else:
                u_d, w_d = _to_child(L, _gather(L, v[-1])), _to_child(L, _gather(L, vd[-1]))
            sqd_d = Twist(L.s.lin * qd_l[d], L.s.ang * qd_l[d])
            v_d = u_d + sqd_d
            vd_d = w_d + Twist(L.s.lin * qdd_l[d], L.s.ang * qdd_l[d]) + _motion_cross(u_d, sqd_d)
            Mv_d = _inertia(L, v_d)
            u.append(u_d)
            w.append(w_d)
            v.append(v_d)
            vd.append(vd_d)
            sqd.append(sqd_d)
            Mv.append(Mv_d)
            F.append(_inertia(L, vd_d) + _force_cross(v_d, Mv_d))
        for d in range(nlev - 1, 0, -1):                           # joint wrenches, leaves first
            F[d - 1] = _add_to_parents(Ls[d], F[d - 1], _to_parent(Ls[d], F[d]))

        # --- one forward and one backward derivative pass per joint k -------------------------
        # derivative columns: [dv | dvd] (*B, n, 3, 6), each block (dq_k, dqd_k, dqdd_k)
        dirs = slice(0, 3)
        cols = []
        for k in range(model.n_links):
            dk = model.depth[k]
            L, s_k = Ls[dk], self.screws[k]                        # s_k at k, zero elsewhere
            du = _motion_cross(u[dk], s_k)                         # d u_k / d q_k
            dvd_q = _motion_cross(w[dk], s_k) + _motion_cross(du, sqd[dk])
            zero = torch.zeros_like(du.lin)
            s_b = Twist(s_k.lin.expand_as(zero), s_k.ang.expand_as(zero))
            D = Twist(torch.cat((du.lin, s_b.lin, zero, dvd_q.lin, du.lin, s_b.lin), -1),
                      torch.cat((du.ang, s_b.ang, zero, dvd_q.ang, du.ang, s_b.ang), -1))
            dF: list[Twist | None] = [None] * nlev
            for d in range(dk, nlev):                              # link k to the leaves
                Ld = Ls[d]
                if d > dk:
                    D = _to_child(Ld, _gather(Ld, D))
                    c = _motion_cross(D.cols(dirs), sqd[d])
                    D = Twist(torch.cat((D.lin[..., :3], D.lin[..., 3:] + c.lin), -1),
                              torch.cat((D.ang[..., :3], D.ang[..., 3:] + c.ang), -1))
                MD = _inertia(Ld, D)                               # [M dv | M dvd]
                dF[d] = (MD.cols(slice(3, 6)) + _force_cross(D.cols(dirs), Mv[d])
                         + _force_cross(v[d], MD.cols(dirs)))
            for d in range(nlev - 1, 0, -1):                       # the leaves to the base
                up = _to_parent(Ls[d], dF[d])
                if d == dk:                                        # (d A_k^{-T} / d q_k) F_k
                    ex = _to_parent(L, _force_cross(s_k, F[d]))
                    z = torch.zeros(ex.lin.shape[:-1] + (2,), dtype=dt, device=dev)
                    up = up + Twist(torch.cat((ex.lin, z), -1), torch.cat((ex.ang, z), -1))
                prev = dF[d - 1]
                if prev is None:                                   # no link motion change there
                    z = torch.zeros(up.lin.shape[:-3] + (spans[d - 1][1] - spans[d - 1][0], 3, 3),
                                    dtype=dt, device=dev)
                    prev = Twist(z, z)
                dF[d - 1] = _add_to_parents(Ls[d], prev, up)
            dtau = torch.cat([(dF[d].lin * Ls[d].s.lin).sum(-2) + (dF[d].ang * Ls[d].s.ang).sum(-2)
                              for d in range(nlev)], dim=-2)       # (*B, L, 3), level order
            cols.append(dtau)
        J = torch.stack(cols, dim=-1).index_select(-3, model.level_order_inv)  # (*B, L, 3, L)
        return torchcmtm.Jacobian(J[..., 0, :], J[..., 1, :], J[..., 2, :])


def conventional_torque_jacobian(model: Model, q: Tensor, qd: Tensor, qdd: Tensor,
                                 gravity=GRAVITY) -> torchcmtm.Jacobian:
    """One call of :class:`ConventionalJacobian` (its tables built for this call)."""
    return ConventionalJacobian(model)(q, qd, qdd, gravity)
