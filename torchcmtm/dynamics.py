"""Inverse dynamics: link inertial forces, joint constraint forces, torques (eqs. 13, 38, 39).

Gravity enters as the base acceleration: the base CMTM is ``X_0 = X(E, 0, [-g; 0])``.
Joint wrenches are accumulated from the leaves to the root level by level.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._checks import as_state, check_broadcast, check_given, check_values
from .kinematics import (
    Kinematics,
    base_acceleration,
    from_levels,
    kinematics,
    link_poses,
    to_levels,
)
from .model import Model
from .spatial import A_invT_vec, cross_motion_T, inertia_apply, inertia_transform

GRAVITY = (0.0, 0.0, -9.81)


class Dynamics(NamedTuple):
    """Inverse dynamics results, in model order.

    tau (*B, nv): joint torques/forces (eq. 39), with the rotor inertias' ``armature * psidot``.
    f_joint (*B, L, 6): wrench ``f_j^{p(j)}`` transmitted by each joint, in the link frame
        (eq. 38; Pinocchio's ``data.f``).
    f_link (*B, L, 6): inertial force of each link ``M vd - [v .]^T M v - f_ext`` (eq. 13).
    kin: the :class:`~torchcmtm.kinematics.Kinematics` used (``vd`` includes gravity).
    """

    tau: Tensor
    f_joint: Tensor
    f_link: Tensor
    kin: Kinematics


def world_inertias(model: Model, R: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Inertia of every link in world axes about the origin of ``p``, origin form ``(m, h,
    Ibar)``, from the link poses R (*B, L, 3, 3), p (*B, L, 3) (positions from any fixed
    origin, e.g. the first link's: :func:`~torchcmtm.kinematics.link_poses` with
    ``centred=True``).

    ``A_k^{-T} M_k A_k^{-1}`` (eq. 11 transformed); shapes (*B, L), (*B, L, 3), (*B, L, 3, 3).
    :func:`~torchcmtm.spatial.inertia_matrix_from_params` gives the 6x6 matrices.
    """
    m, h, Ibar = inertia_transform(R, p, *model.inertia_params())
    return m.expand(R.shape[:-2]), h, Ibar


def check_f_ext(model: Model, f_ext, batch: torch.Size | None = None, name: str = "f_ext"
                ) -> Tensor | None:
    """Validate external link wrenches ``(*B, L, 6)`` (or None), named ``name`` in the
    errors; with ``batch``, the state's batch shape, a batch that does not broadcast with it
    is refused.  Under :func:`~torchcmtm.check_finite`, non-finite wrenches are too."""
    if f_ext is None:
        return None
    if not isinstance(f_ext, Tensor):
        raise TypeError(f"{name} must be a tensor of shape (*B, n_links, 6) = (*B, "
                        f"{model.n_links}, 6) or None, got {type(f_ext).__name__}")
    if f_ext.ndim < 2 or f_ext.shape[-2:] != (model.n_links, 6):
        raise ValueError(f"{name} must be a tensor of shape (*B, n_links, 6) = (*B, "
                         f"{model.n_links}, 6), got {tuple(f_ext.shape)}")
    if f_ext.dtype != model.dtype or f_ext.device != model.device:
        raise TypeError(f"{name} must have the model's dtype {model.dtype} and device "
                        f"{model.device}, got {f_ext.dtype} on {f_ext.device}")
    if batch is not None:
        check_broadcast(name, f_ext.shape[:-2], batch)
    check_values(name, f_ext)
    return f_ext


def check_loads(model: Model, gravity, f_ext, batch: torch.Size
                ) -> tuple[Tensor | None, Tensor | None, torch.Size]:
    """Gravity and external wrenches checked against ``batch`` (the state's and the model
    parameters', or more) and against each other: returns the base acceleration
    (:func:`~torchcmtm.kinematics.base_acceleration`, or None), ``f_ext`` (or None) and the
    batch shape all of them broadcast to."""
    base_acc = base_acceleration(model, gravity, batch)
    if base_acc is not None:
        batch = torch.broadcast_shapes(batch, base_acc.shape[:-1])
    f_ext = check_f_ext(model, f_ext, batch)
    if f_ext is not None:
        batch = torch.broadcast_shapes(batch, f_ext.shape[:-2])
    return base_acc, f_ext, batch


def link_forces(model: Model, v: Tensor, vd: Tensor, *, f_ext: Tensor | None = None) -> Tensor:
    """Rigid-body equation (13): ``f = M vd - [v .]^T M v`` (minus external wrenches).

    v, vd (*, L, 6) local twists and accelerations; f_ext (*, L, 6) local wrenches applied
    to the links, or None.  Returns (*, L, 6).
    """
    m, h, Ibar = model.inertia_params()
    f = inertia_apply(m, h, Ibar, vd) - cross_motion_T(v, inertia_apply(m, h, Ibar, v))
    return f if f_ext is None else f - f_ext


def joint_forces(model: Model, kin: Kinematics, f_link: Tensor) -> Tensor:
    """Joint constraint forces ``f_j^{p(j)} = f_j + sum_{k in C(j)} (A_k^j)^{-T} f_k^j``.

    Eq. (38), accumulated from the deepest level to the root level.  f_link (*B, L, 6)
    -> (*B, L, 6), each in its own link frame.
    """
    batch = torch.broadcast_shapes(f_link.shape[:-2], kin.R_rel.shape[:-3])
    f = to_levels(model, f_link.expand(batch + f_link.shape[-2:]), -2)
    Rr, pr = to_levels(model, kin.R_rel, -3), to_levels(model, kin.p_rel, -2)
    for d in range(model.n_levels - 1, 0, -1):
        to_parent = A_invT_vec(Rr[d], pr[d], f[d])
        f[d - 1] = f[d - 1].index_add(-2, model.level_parent[d], to_parent)
    return from_levels(model, f, -2)


def inverse_dynamics(model: Model, q: Tensor, qd: Tensor | None = None,
                     qdd: Tensor | None = None, *, gravity=GRAVITY,
                     f_ext: Tensor | None = None) -> Dynamics:
    """Joint torques, joint wrenches and link forces of a state (eqs. 13, 38, 39).

    Args:
        model: the kinematic tree.
        q: (*B, nq); qd, qdd: (*B, nv) as in :func:`~torchcmtm.forward_kinematics`.
        gravity: (3,) or (*B, 3) world gravity; None for none.
        f_ext: (*B, L, 6) external wrenches on the links, in the link frames (as
            Pinocchio's ``fext``), or None.

    Returns:
        :class:`Dynamics`: ``tau`` equals ``pinocchio.rnea(model, data, q, v, a, fext)``
        (``K^T f_joint + armature * qdd``), ``f_joint`` equals ``data.f``.
    """
    return _inverse_dynamics(model, q, qd, qdd, gravity, f_ext, centred=False)


def _inverse_dynamics(model: Model, q: Tensor, qd: Tensor | None, qdd: Tensor | None, gravity,
                      f_ext: Tensor | None, centred: bool) -> Dynamics:
    """:func:`inverse_dynamics`, whose ``kin.p`` is, with ``centred``, relative to the first
    link's origin (:func:`~torchcmtm.kinematics.link_poses`): for the world-frame algorithms
    that start from its poses (the recursion itself is local and the same)."""
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    base_acc, f_ext, _ = check_loads(model, gravity, f_ext, batch)
    kin = kinematics(model, q, qd, qdd, base_acc, centred=centred)
    f_link = link_forces(model, kin.v, kin.vd, f_ext=f_ext)
    f_joint = joint_forces(model, kin, f_link)
    tau = f_joint.flatten(-2) @ model.K_full + model.armature * qdd       # eq. 39, rotors
    return Dynamics(tau, f_joint, f_link, kin)


def kinetic_energy(model: Model, q: Tensor, qd: Tensor) -> Tensor:
    """Kinetic energy ``T = 1/2 sum_k v_k^T M_k v_k = 1/2 psi^T M(q) psi`` (*B,), ``M(q)`` the
    joint-space inertia of :func:`~torchcmtm.mass_matrix`.

    ``v_k`` is the local twist of link k (eqs. 40-48) and ``M_k`` its spatial inertia
    (eq. 11); q (*B, nq) and qd (*B, nv) as in :func:`~torchcmtm.forward_kinematics`.
    With rotor inertias, ``+ 1/2 sum_r armature_r psi_r^2``, so that ``T = 1/2 psi^T M psi``
    with :func:`~torchcmtm.mass_matrix`'s M.  Equals Pinocchio's ``computeKineticEnergy``
    (pin 4.1 leaves out the armature of unaligned revolute joints there, though its ``rnea``
    and ``crba`` include it); differentiable by autograd in every input and in the model's
    inertial parameters.
    """
    check_given("qd", qd, "of joint velocities (*B, nv)")
    q, qd, _, _ = as_state(model, q, qd)
    v = kinematics(model, q, qd, None, None).v
    m, h, Ibar = model.inertia_params()
    return 0.5 * ((v * inertia_apply(m, h, Ibar, v)).sum((-2, -1))
                  + (model.armature * qd * qd).sum(-1))


def potential_energy(model: Model, q: Tensor, *, gravity=GRAVITY) -> Tensor:
    """Gravitational potential energy ``U = -sum_k m_k g . c_k`` (*B,), zero at the world
    origin.

    ``c_k = p_k + R_k com_k`` is the world centre of mass of link k; q (*B, nq); gravity
    (3,) or (*B, 3) world gravity (None: U = 0).  Equals Pinocchio's
    ``computePotentialEnergy`` with ``model.gravity.linear = g``.  Its gradient in the
    tangent coordinates is the gravity torque: ``dU/dtheta = inverse_dynamics(model, q,
    gravity=gravity).tau`` at zero velocity and acceleration.
    """
    q, _, _, batch = as_state(model, q)
    base_acc = base_acceleration(model, gravity, batch)
    c = link_coms(model, q)                                                # (*B, L, 3)
    if base_acc is None:
        return torch.zeros(torch.broadcast_shapes(batch, c.shape[:-2]), dtype=model.dtype,
                           device=model.device)
    return (model.mass * (c @ base_acc[..., :3, None])[..., 0]).sum(-1)  # -g = base_acc[:3]


def link_coms(model: Model, q: Tensor) -> Tensor:
    """World centre of mass of every link, ``c_k = p_k + R_k com_k`` (*B, L, 3), from the
    pose chain alone (:func:`~torchcmtm.kinematics.link_poses`); q (*B, nq), checked by the
    caller."""
    R, p, _, _ = link_poses(model, q)
    return p + (R @ model.com[..., None])[..., 0]


__all__ = ["Dynamics", "inverse_dynamics", "kinetic_energy", "potential_energy", "link_forces",
           "joint_forces", "world_inertias", "check_loads", "GRAVITY"]
