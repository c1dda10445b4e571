"""Forward kinematics of pose, velocity and acceleration by CMTM products (eqs. 40-48).

Every link's CMTM is ``X_j = X_{p(j)} X_j^{p(j)}`` (eq. 40) with the joint CMTM
``X_j^{p(j)} = X(A_j^{p(j)}, K_j psi_j, K_j psidot_j)`` (eqs. 34, 37).  Decoded, the product
is the pose chain (eq. 44, corrected), the velocity recursion (eq. 46) and the acceleration
recursion (eq. 48).  The recursion runs level by level over the tree: one Python iteration
per tree depth, all links of a level at once.
"""

from __future__ import annotations

import reprlib
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ._batching import under_func_transform
from ._checks import (
    as_state,
    as_vector,
    check_broadcast,
    check_floating,
    check_model,
    check_values,
    constant_tensor,
)
from ._indexing import select
from .model import JointType, Model, check_frame
from .spatial import A_inv_rows, A_inv_vec, A_vec, cross, cross_motion, mm, rot, skew, so3_exp


class Kinematics(NamedTuple):
    """Link motion, in model order.

    R (*B, L, 3, 3), p (*B, L, 3): world pose of each link frame (``data.oMi``).
    v, vd (*B, L, 6): local twist and its time derivative (``data.v``, ``data.a`` of
        Pinocchio, LOCAL); ``vd`` includes the base acceleration ``[-g; 0]`` when the
        kinematics were computed for dynamics.
    R_rel (*B, L, 3, 3), p_rel (*B, L, 3): joint pose ``A_j^{p(j)}`` in the parent frame.
    v_rel, a_rel (*B, L, 6): joint twist ``K_j psi_j`` and acceleration ``K_j psidot_j``.
    """

    R: Tensor
    p: Tensor
    v: Tensor
    vd: Tensor
    R_rel: Tensor
    p_rel: Tensor
    v_rel: Tensor
    a_rel: Tensor


class FrameMotion(NamedTuple):
    """Motion of named frames: R (*B, F, 3, 3), p (*B, F, 3), v, vd (*B, F, 6) local."""

    R: Tensor
    p: Tensor
    v: Tensor
    vd: Tensor


def joint_transforms(model: Model, q: Tensor) -> tuple[Tensor, Tensor]:
    """Joint motion ``exp([(K_i q_i) .])`` of every link as ``(R_J, p_J)``.

    q: (*B, nq) -> R_J (*B, L, 3, 3), p_J (*B, L, 3), vectorised per joint type.
    """
    Rs, ps = [], []
    batch = q.shape[:-1]
    for t, dofs in model.type_dofs.items():
        qt = select(q, -1, dofs)  # (*B, n, nv_t)
        n = dofs.shape[0]
        if t == JointType.REVOLUTE:
            axis = model.axis[model.type_links[t]]
            Ka = skew(axis)
            if torch.compiler.is_compiling():   # one buffer: computed once per joint, not
                # in each of the nine entries of its rotation
                s, c = torch.stack((torch.sin(qt), torch.cos(qt)))[..., None].unbind(0)
            else:
                s, c = torch.sin(qt)[..., None], torch.cos(qt)[..., None]
            eye = torch.eye(3, dtype=q.dtype, device=q.device)
            Rs.append(eye + s * Ka + (1 - c) * mm(Ka, Ka))
            ps.append(torch.zeros(batch + (n, 3), dtype=q.dtype, device=q.device))
        elif t == JointType.PRISMATIC:
            axis = model.axis[model.type_links[t]]
            Rs.append(torch.eye(3, dtype=q.dtype, device=q.device).expand(batch + (n, 3, 3)))
            ps.append(qt * axis)
        elif t == JointType.SPHERICAL:
            Rs.append(so3_exp(qt))
            ps.append(torch.zeros(batch + (n, 3), dtype=q.dtype, device=q.device))
        else:
            Rs.append(so3_exp(qt[..., 3:]))
            ps.append(qt[..., :3])
    R_J, p_J = torch.cat(Rs, dim=-3), torch.cat(ps, dim=-2)
    if len(Rs) > 1:
        R_J = select(R_J, -3, model.type_order_inv)
        p_J = select(p_J, -2, model.type_order_inv)
    return R_J, p_J


def to_levels(model: Model, x: Tensor, dim: int) -> list[Tensor]:
    """Split a per-link tensor (links along ``dim``) into per-level slices."""
    if not model.level_order_is_identity:
        x = select(x, dim, model.level_order)
    return [x.narrow(dim, s, e - s) for s, e in model.levels]


def from_levels(model: Model, parts: list[Tensor], dim: int) -> Tensor:
    """Inverse of :func:`to_levels`."""
    x = torch.cat(parts, dim=dim)
    if not model.level_order_is_identity:
        x = select(x, dim, model.level_order_inv)
    return x


def _accumulate_in_place() -> bool:
    """Whether the level sums may accumulate in place in model order: not under
    ``torch.func`` transforms, where ``index_select`` becomes a ``gather`` that saves its
    input for the backward pass (a later in-place update would invalidate it)."""
    return not under_func_transform()


def _per_link_sums(model: Model, x: Tensor, dim: int, up: bool, inclusive: bool = True
                   ) -> Tensor:
    """:func:`subtree_sum` (``up=False``) or :func:`ancestor_sum` (``up=True``) as one sum
    per link on the slices of ``x`` along ``dim``, in model order (parents come first).

    For ``torch.compile``: the level-wise ``index_add_`` becomes a scatter that inductor
    writes with atomic adds and a copy of ``x`` per level; these slice sums fuse.
    """
    xs, parents = list(x.unbind(dim)), model.parents
    if not up:
        for j in range(model.n_links - 1, -1, -1):
            if parents[j] >= 0:
                xs[parents[j]] = xs[parents[j]] + xs[j]
        return torch.stack(xs, dim)
    path = []                                   # sums over P^(j), the link and its ancestors
    for j, pj in enumerate(parents):
        path.append(xs[j] if pj < 0 else path[pj] + xs[j])
    if not inclusive:
        path = [torch.zeros_like(xs[j]) if pj < 0 else path[pj] for j, pj in enumerate(parents)]
    return torch.stack(path, dim)


def subtree_sum(model: Model, x: Tensor, dim: int) -> Tensor:
    """``y_j = x_j + sum_{k in C(j)} y_k``: sums of a per-link tensor over subtrees.

    ``x`` has the links along ``dim``; level-by-level backward accumulation, one Python
    iteration per tree depth (as eq. 38): in place on a copy of ``x`` in model order, or
    (under ``torch.func`` transforms) on slices reordered by level.  Under
    ``torch.compile``: one sum per link, children before parents (:func:`_per_link_sums`).
    Returns a tensor of the shape of ``x``.
    """
    if torch.compiler.is_compiling():
        return _per_link_sums(model, x, dim, up=False)
    if _accumulate_in_place():
        y = x.clone()
        for d in range(model.n_levels - 1, 0, -1):
            y.index_add_(dim, model.level_link_parents[d],
                         y.index_select(dim, model.level_links[d]))
        return y
    parts = to_levels(model, x, dim)
    for d in range(model.n_levels - 1, 0, -1):
        parts[d - 1] = parts[d - 1].index_add(dim, model.level_parent[d], parts[d])
    return from_levels(model, parts, dim)


def ancestor_sum(model: Model, x: Tensor, dim: int, *, inclusive: bool = False) -> Tensor:
    """``y_k = sum_{j in P(k)} x_j``: sums of a per-link tensor over each link's strict
    ancestors (zero at the roots), or with ``inclusive`` over ``P^(k)``, the link and its
    ancestors (eq. 33); level-by-level forward pass, accumulated as :func:`subtree_sum`.
    Same shape as ``x``."""
    if torch.compiler.is_compiling():
        return _per_link_sums(model, x, dim, up=True, inclusive=inclusive)
    if _accumulate_in_place():
        y = x.clone() if inclusive else torch.zeros_like(x)
        for d in range(1, model.n_levels):
            parents = model.level_link_parents[d]
            up = y.index_select(dim, parents)
            y.index_add_(dim, model.level_links[d],
                         up if inclusive else up + x.index_select(dim, parents))
        return y
    parts = to_levels(model, x, dim)
    out = [parts[0] if inclusive else torch.zeros_like(parts[0])]
    for d in range(1, model.n_levels):
        up = out[d - 1] if inclusive else out[d - 1] + parts[d - 1]
        y = up.index_select(dim, model.level_parent[d])
        out.append(y + parts[d] if inclusive else y)
    return from_levels(model, out, dim)


def world_axes(model: Model, R: Tensor, p: Tensor) -> Tensor:
    """World joint axes ``a_r = A_{link(r)} K_r`` of every DoF (*B, nv, 6), twists about the
    origin of ``p``: the ``d theta`` column of ``X_k S_k G_k`` (eqs. 57, 59) in its first block.
    R (*B, L, 3, 3), p (*B, L, 3): the world link poses (positions from any fixed origin,
    e.g. the first link's: :func:`link_poses` with ``centred=True``)."""
    return A_vec(model.per_dof(R, -3), model.per_dof(p, -2), model.K_dof)


def joint_poses(model: Model, q: Tensor) -> tuple[Tensor, Tensor]:
    """Joint poses in the parent frames, ``A_j^{p(j)} = A(p_off, R_off) exp([(K_j q_j) .])``.

    q (*B, nq) -> ``R_rel (*B', L, 3, 3)``, ``p_rel (*B', L, 3)``, ``*B'`` broadcast with the
    model's batch (not expanded).
    """
    R_J, p_J = joint_transforms(model, q)
    return mm(model.R_off, R_J), model.p_off + rot(model.R_off, p_J)


def link_poses(model: Model, q: Tensor, *, centred: bool = False
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """World poses by the pose chain ``A_j = A_{p(j)} A_j^{p(j)}`` (eq. 44, corrected).

    q (*B, nq) -> ``R (*B', L, 3, 3)``, ``p (*B', L, 3)`` (world, ``data.oMi``) and the joint
    poses ``R_rel``, ``p_rel`` in the parent frames (:func:`joint_poses`); ``*B'`` is q's
    batch broadcast with the model's.  One Python iteration per tree depth.

    ``centred=True``: ``p`` relative to the first link's origin (a root: its world position
    is ``p_rel[..., 0, :]``), the chain started from the roots' placements relative to it.
    The world-frame algorithms (world twists and axes, inertias about the origin and their
    subtree sums) are covariant under a translation of the origin, and what they return
    (joint-space quantities, local-frame Jacobians, quantities about the centre of mass)
    does not depend on it.  About a point of the robot their terms keep the robot's size;
    about a distant world origin the inertias' ``m p p^T`` terms grow with the square of the
    distance, and world positions subtracted after the chain keep its rounding
    ``|p| eps``: a free base 1 km away lost about a tenth of float32 forward dynamics.
    """
    R_rel, p_rel = joint_poses(model, q)
    batch = torch.broadcast_shapes(R_rel.shape[:-3], p_rel.shape[:-2])
    R_rel, p_rel = R_rel.expand(batch + R_rel.shape[-3:]), p_rel.expand(batch + p_rel.shape[-2:])
    Rr, pr = to_levels(model, R_rel, -3), to_levels(model, p_rel, -2)
    Rs, ps = [Rr[0]], [pr[0] - p_rel[..., :1, :] if centred else pr[0]]   # level 0: roots
    for d in range(1, model.n_levels):
        idx = model.level_parent[d]
        Rp, pp = select(Rs[-1], -3, idx), select(ps[-1], -2, idx)
        Rs.append(mm(Rp, Rr[d]))
        ps.append(pp + rot(Rp, pr[d]))
    return from_levels(model, Rs, -3), from_levels(model, ps, -2), R_rel, p_rel


def kinematics(model: Model, q: Tensor, qd: Tensor, qdd: Tensor, base_acc: Tensor | None,
               *, centred: bool = False) -> Kinematics:
    """CMTM chain ``X_j = X_{p(j)} X_j^{p(j)}`` with base ``X_0 = X(E, 0, base_acc)``.

    Unchecked core of :func:`forward_kinematics`.  q (*B, nq), qd, qdd (*B, nv),
    base_acc (*B, 6) or None (zero).  The poses come from :func:`link_poses` (``centred``:
    ``p`` relative to the first link's origin, for the world-frame algorithms); the twists
    and accelerations from the local recursions of eqs. (46) and (48).
    """
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    if base_acc is not None:
        batch = torch.broadcast_shapes(batch, base_acc.shape[:-1])
    L = model.n_links
    R, p, R_rel, p_rel = link_poses(model, q, centred=centred)
    v_rel = (qd @ model.K_full.T).unflatten(-1, (L, 6))
    a_rel = (qdd @ model.K_full.T).unflatten(-1, (L, 6))
    R, R_rel = (x.expand(batch + (L, 3, 3)) for x in (R, R_rel))
    p, p_rel, v_rel, a_rel = (x.expand(batch + x.shape[-2:]) for x in (p, p_rel, v_rel, a_rel))
    Rr, pr, vr, ar = (to_levels(model, x, d) for x, d in
                      ((R_rel, -3), (p_rel, -2), (v_rel, -2), (a_rel, -2)))
    vd = ar[0]
    if base_acc is not None:
        vd = vd + A_inv_vec(Rr[0], pr[0], base_acc[..., None, :])
    ws = [torch.stack(torch.broadcast_tensors(vr[0], vd), dim=-2)]  # (*B, n, 2, 6): (v, vd)
    for d in range(1, model.n_levels):
        wp = select(ws[-1], -3, model.level_parent[d])
        # A_j^{i -1} (v_i, vd_i) at once; eq. 46 and eq. 48
        wl = A_inv_rows(Rr[d], pr[d], wp)
        v = vr[d] + wl[..., 0, :]
        vd = ar[d] + wl[..., 1, :] + cross_motion(wl[..., 0, :], vr[d])
        ws.append(torch.stack((v, vd), dim=-2))
    w = from_levels(model, ws, -3)
    return Kinematics(R, p, w[..., 0, :], w[..., 1, :], R_rel, p_rel, v_rel, a_rel)


class WorldMotion(NamedTuple):
    """Link motion in world axes, about the first link's origin, model order.

    R (*B, L, 3, 3): world orientations; p (*B, L, 3): positions relative to the first
    link's origin (:func:`link_poses` with ``centred=True``), about which all twists are
    taken;
    a (*B, nv, 6): world axes ``A_k K_r``;
    nu, alpha (*B, L, 6): ``A_j v_j``, ``A_j vd_j``; sigma, varsigma (*B, L, 6): the world
    joint twist ``A_j K_j psi_j`` and its rate ``A_j K_j psidot_j``.
    """

    R: Tensor
    p: Tensor
    a: Tensor
    nu: Tensor
    sigma: Tensor
    alpha: Tensor
    varsigma: Tensor


def world_motion(model: Model, q: Tensor, qd: Tensor, qdd: Tensor, base_acc: Tensor | None
                 ) -> WorldMotion:
    """The motion of :func:`kinematics` directly in the world frame.

    Transformed by ``A_j``, eq. (46) becomes ``nu_j = nu_{p(j)} + sigma_j`` and eq. (48)
    ``alpha_j = alpha_{p(j)} + varsigma_j + [nu_j .] sigma_j`` (``A [x .] A^{-1} = [(A x)
    .]``, eq. 10, and ``[sigma .] sigma = 0``), with ``alpha`` of the base ``base_acc``:
    both are sums over the path from the root (:func:`ancestor_sum`), and only the pose
    chain needs transforms.  ``sigma_j = sum_r a_r psi_r`` over the joint's DoFs.
    """
    q, qd, qdd, _ = as_state(model, q, qd, qdd)
    R, p, _, _ = link_poses(model, q, centred=True)
    return world_motion_at(model, R, p, qd, qdd, base_acc)


def world_motion_at(model: Model, R: Tensor, p: Tensor, qd: Tensor, qdd: Tensor,
                    base_acc: Tensor | None) -> WorldMotion:
    """:func:`world_motion` from the world poses ``R (*B, L, 3, 3)``, ``p (*B, L, 3)`` of
    :func:`link_poses` with ``centred=True`` (unchecked): the part after the pose chain,
    about the first link's origin (``base_acc`` has no angular part, so it is the same
    twist about any point)."""
    batch = torch.broadcast_shapes(R.shape[:-3], p.shape[:-2], qd.shape[:-1], qdd.shape[:-1],
                                   *(() if base_acc is None else (base_acc.shape[:-1],)))
    R, p = R.expand(batch + R.shape[-3:]), p.expand(batch + p.shape[-2:])
    a = world_axes(model, R, p)
    rates = a[..., None, :] * torch.stack(torch.broadcast_tensors(qd, qdd), dim=-1)[..., None]
    rates = model.link_sums(rates.expand(batch + rates.shape[-3:]), -3)  # (*B, L, 2, 6)
    sigma, varsigma = rates.unbind(-2)
    nu = ancestor_sum(model, sigma, -2, inclusive=True)
    alpha = ancestor_sum(model, varsigma + cross_motion(nu, sigma), -2, inclusive=True)
    if base_acc is not None:
        alpha = alpha + base_acc[..., None, :]
    return WorldMotion(R, p, a, nu, sigma, alpha, varsigma)


def forward_kinematics(model: Model, q: Tensor, qd: Tensor | None = None,
                       qdd: Tensor | None = None) -> Kinematics:
    """World pose, local velocity and local acceleration of every link (eqs. 40-48).

    Args:
        model: the kinematic tree.
        q: (*B, nq) joint coordinates (rotation vectors for spherical/free joints).
        qd: (*B, nv) joint velocities psi (local angular velocity for spherical joints,
            local twist for a free root); zeros if None.
        qdd: (*B, nv) their time derivatives psidot; zeros if None.

    Returns:
        :class:`Kinematics` with ``R (*B, L, 3, 3)``, ``p (*B, L, 3)`` (Pinocchio's
        ``data.oMi[1:]``), ``v``, ``vd (*B, L, 6)`` (``data.v``, ``data.a``: the pure
        kinematic acceleration, no gravity).
    """
    return kinematics(model, q, qd, qdd, None)


def frame_names(model: Model, frames: Sequence[str] | str) -> tuple[str, ...]:
    """``frames`` (one name or a sequence of them) checked against the model's frames:
    TypeError for other values, ValueError for none, KeyError for unknown names."""
    if isinstance(frames, str):
        frames = (frames,)
    if not isinstance(frames, Sequence) or not all(isinstance(f, str) for f in frames):
        raise TypeError(f"frames must be a frame name or a sequence of them, got "
                        f"{reprlib.repr(frames)}")
    if not frames:
        raise ValueError("frames must name at least one frame")
    missing = [f for f in frames if f not in model.frames]
    if missing:
        raise KeyError(f"frames: unknown frame names {missing}; known frames: "
                       f"{sorted(model.frames)}")
    return tuple(frames)


def check_kinematics(model: Model, kin) -> None:
    """TypeError unless ``kin`` is a :class:`Kinematics`, ValueError unless of ``model``'s
    links (its link count, dtype and device); TypeError unless ``model`` is a Model."""
    check_model(model)
    if not isinstance(kin, Kinematics):
        raise TypeError(f"kin must be the Kinematics of forward_kinematics, got "
                        f"{type(kin).__name__}")
    if kin.R.shape[-3:] != (model.n_links, 3, 3) or kin.R.dtype != model.dtype \
            or kin.R.device != model.device:
        raise ValueError(f"kin must be of model {model.name!r} ({model.n_links} links, "
                         f"{model.dtype} on {model.device}), got kinematics of "
                         f"{kin.R.shape[-3]} links, {kin.R.dtype} on {kin.R.device}")


def frame_placements(model: Model, frames: Sequence[str] | str
                     ) -> tuple[Tensor, Tensor, list[int]]:
    """The named frames' placements in their links, ``R_f (F, 3, 3)`` and ``p_f (F, 3)`` in
    the model's dtype (and device), and their links (-1: the world); the names checked by
    :func:`frame_names`."""
    check_model(model)
    fr = [check_frame(model, f) for f in frame_names(model, frames)]
    return torch.stack([f.R for f in fr]), torch.stack([f.p for f in fr]), [f.link for f in fr]


def frame_motion(model: Model, kin: Kinematics, frames: Sequence[str] | str) -> FrameMotion:
    """Pose, local velocity and acceleration of named frames from link kinematics.

    A frame rigidly attached to link l at ``(R_f, p_f)`` has ``X_f = X_l X(A_f, 0, 0)``, so
    ``v_f = A_f^{-1} v_l`` and ``vd_f = A_f^{-1} vd_l`` (eqs. 46, 48 with no joint motion).
    Frames on the world (a fixed root's merged links) are at rest: ``v_f = vd_f = 0``.
    ``kin`` is meant to be :func:`forward_kinematics`' (no gravity); with the ``kin`` of
    :func:`~torchcmtm.inverse_dynamics`, whose ``vd`` includes the base acceleration
    ``[-g; 0]``, the frames on links include it too but the frames on the world do not.

    Returns :class:`FrameMotion`: world poses ``R (*B, F, 3, 3)``, ``p (*B, F, 3)`` and local
    ``v``, ``vd (*B, F, 6)`` for the F frames, in the order given.
    """
    check_kinematics(model, kin)
    Rf, pf, frame_links = frame_placements(model, frames)
    dt, dev = kin.R.dtype, kin.R.device
    batch = kin.R.shape[:-3]
    links = constant_tensor([max(k, 0) for k in frame_links], torch.long, dev)
    on_world = constant_tensor([k < 0 for k in frame_links], torch.bool, dev)
    eye = torch.eye(3, dtype=dt, device=dev)
    Rl = torch.where(on_world[:, None, None], eye, select(kin.R, -3, links))
    pl = torch.where(on_world[:, None], 0.0, select(kin.p, -2, links))
    vl = torch.where(on_world[:, None], 0.0, select(kin.v, -2, links))
    vdl = torch.where(on_world[:, None], 0.0, select(kin.vd, -2, links))
    R = mm(Rl, Rf)
    p = pl + rot(Rl, pf)
    v = A_inv_vec(Rf, pf, vl)
    vd = A_inv_vec(Rf, pf, vdl)
    return FrameMotion(R.expand(batch + R.shape[-3:]), p.expand(batch + p.shape[-2:]),
                       v.expand(batch + v.shape[-2:]), vd.expand(batch + vd.shape[-2:]))


def classical_acceleration(v: Tensor, vd: Tensor) -> Tensor:
    """The classical acceleration of a frame's origin from its local twist and acceleration.

    With ``v = [u; w]`` and ``vd = [a; wd]`` (*, 6), a frame's local twist and its time
    derivative (eqs. 46, 48: ``Kinematics.v, vd``, ``FrameMotion.v, vd``), the origin's
    acceleration in the frame's axes is ``R^T p'' = a + w x u`` (``vd`` is the spatial
    acceleration, the derivative of the twist at a fixed point of the body, not the origin's
    acceleration); returns ``[a + w x u; wd]`` (*, 6), Pinocchio's
    ``getFrameClassicalAcceleration(..., LOCAL)``; ``R @`` its first half is ``p''`` in the
    world.  With the kinematics of :func:`~torchcmtm.inverse_dynamics`, whose ``vd``
    includes the base acceleration ``[-g; 0]``, the first half is ``R^T (p'' - g)``, what an
    accelerometer at the frame reads.  Its Jacobian:
    :func:`~torchcmtm.classical_acceleration_jacobian` (of named frames).
    """
    check_floating("v", v, "(*, 6)", 6)
    check_floating("vd", vd, "(*, 6)", 6)
    if v.dtype != vd.dtype or v.device != vd.device:
        raise TypeError(f"v and vd must have one dtype and device, got {v.dtype} on {v.device} "
                        f"and {vd.dtype} on {vd.device}")
    try:
        batch = torch.broadcast_shapes(v.shape[:-1], vd.shape[:-1])
    except RuntimeError:
        raise ValueError(f"v of shape {tuple(v.shape)} and vd of shape {tuple(vd.shape)} do "
                         "not broadcast") from None
    check_values("v", v)
    check_values("vd", vd)
    u, w = v[..., :3], v[..., 3:]
    return torch.cat((vd[..., :3] + cross(w, u), vd[..., 3:].expand(batch + (3,))), dim=-1)


def base_acceleration(model: Model, gravity, batch: torch.Size | None = None) -> Tensor | None:
    """Base CMTM acceleration ``[-g; 0]`` (docs/equations.md sec. 7.5) from gravity (*, 3), or None;
    with ``batch``, the state's batch shape, a gravity batch that does not broadcast with
    it is refused."""
    if gravity is None:
        return None
    g = as_vector("gravity", gravity, model, 3)
    if batch is not None:
        check_broadcast("gravity", g.shape[:-1], batch)
    return torch.cat((-g, torch.zeros_like(g)), dim=-1)


__all__ = ["Kinematics", "FrameMotion", "WorldMotion", "forward_kinematics", "frame_motion",
           "classical_acceleration",
           "joint_transforms", "joint_poses", "link_poses", "frame_placements", "world_motion",
           "world_motion_at", "subtree_sum", "ancestor_sum", "world_axes"]
