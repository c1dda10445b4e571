"""Inertial-parameter regressors: ``tau = Y(q, qd, qdd) pi`` and ``f_joint = Y_f pi``.

The rigid-body equation (13), ``f = M vd - [v .]^T M v``, is linear in the ten inertial
parameters of the link about its frame origin (Pinocchio's ``Inertia.toDynamicParameters``
order)

    pi = [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz],
    I = I_c + m [c x]^T [c x]           (the inertia tensor about the link origin),

because ``M = [[m E, -[h x]], [[h x], I]]`` with ``h = m c`` (eq. 11).  Writing
``v = [u; w]``, ``vd = [a; wd]`` (local, ``vd`` with the base acceleration ``[-g; 0]``) and
``beta = a + w x u``:

    f = [ beta m + ([wd x] + [w x]^2) h ;
          -[beta x] h + (L(wd) + [w x] L(w)) [I_xx .. I_zz] ] = Phi(v, vd) pi,

with ``L(x)`` the 3x6 matrix such that ``I x = L(x) [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``.
The joint wrenches of eq. (38) sum the link forces of a subtree,
``f_j^{p(j)} = sum_{k in C^(j)} (A_k^j)^{-T} f_k`` with ``(A_k^j)^{-T} = A_j^T A_k^{-T}``,
and the torques are ``tau_r = K_r^T f_{link(r)}^{p} = a_r^T A_j^{-T} f_j^{p}`` (eq. 39) with the
world axes ``a_r``.  Both regressors are therefore assembled from world-frame blocks
``A_k^{-T} Phi_k`` and the ancestor table, without a recursion.  Parameters of link k occupy
columns ``10 k .. 10 k + 9`` (model order, Pinocchio's joint order).

Not every parameter acts on the torques, and some act only in fixed combinations (e.g. a
child's mass with its parent's first moment): :func:`base_parameters` finds the
identifiable combinations ``pi_b`` with ``Y pi = Y_b pi_b`` numerically, from the QR
factor of regressors stacked over random states.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ._checks import (
    as_real,
    as_state,
    check_floating,
    check_int,
    check_model,
    check_values,
    finite_checks,
)
from .dynamics import GRAVITY
from .kinematics import Kinematics, base_acceleration, kinematics, world_axes
from .model import Model
from .spatial import apply_A_invT, apply_A_T, skew


def _sym_map(x: Tensor) -> Tensor:
    """``L(x)`` (*, 3, 6): ``I x = L(x) [I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``. x (*, 3)."""
    x1, x2, x3 = x.unbind(-1)
    z = torch.zeros_like(x1)
    return torch.stack((x1, x2, z, x3, z, z,
                        z, x1, x2, z, x3, z,
                        z, z, z, x1, x2, x3), dim=-1).unflatten(-1, (3, 6))


def link_regressor(v: Tensor, vd: Tensor) -> Tensor:
    """``Phi(v, vd)`` (*, 6, 10) with ``M vd - [v .]^T M v = Phi pi`` (eq. 13).

    v, vd (*, 6): local twist and its derivative (include the base acceleration ``[-g; 0]``
    in vd for gravity); pi in the order of the module doc, about the frame origin.  The
    batch shapes broadcast; one dtype and device.
    """
    check_floating("v", v, "(*, 6)", 6)
    check_floating("vd", vd, "(*, 6)", 6)
    check_values("v", v)
    check_values("vd", vd)
    if vd.dtype != v.dtype or vd.device != v.device:
        raise TypeError(f"v and vd must have one dtype and device, got {v.dtype} on "
                        f"{v.device} and {vd.dtype} on {vd.device}")
    try:
        torch.broadcast_shapes(v.shape[:-1], vd.shape[:-1])
    except RuntimeError:
        raise ValueError(f"v and vd have batch shapes that do not broadcast: v "
                         f"{tuple(v.shape[:-1])}, vd {tuple(vd.shape[:-1])}") from None
    return _link_regressor(v, vd)


def _link_regressor(v: Tensor, vd: Tensor) -> Tensor:
    """:func:`link_regressor` without the argument checks."""
    u, w, a, wd = v[..., :3], v[..., 3:], vd[..., :3], vd[..., 3:]
    W = skew(w)
    beta = a + (W @ u[..., None])[..., 0]
    Bx = skew(beta)
    zeros3 = torch.zeros_like(Bx)
    lin = torch.cat((beta[..., None], skew(wd) + W @ W,
                     torch.zeros(Bx.shape[:-1] + (6,), dtype=v.dtype, device=v.device)), -1)
    ang = torch.cat((zeros3[..., :1], -Bx, _sym_map(wd) + W @ _sym_map(w)), -1)
    return torch.cat((lin, ang), dim=-2)


def inertial_parameters(model: Model) -> Tensor:
    """The model's inertial parameters ``pi`` (*Bm, 10 L) in regressor order.

    Per link ``[m, m c, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]``, in the link frame: ``c`` the
    centre of mass and ``I = I_c + m [c x]^T [c x]`` the inertia tensor about the link
    origin, link axes (Pinocchio's ``toDynamicParameters``).
    """
    check_model(model)
    m, c = model.mass, model.com
    C = skew(c)
    I = model.inertia_symmetric() + m[..., None, None] * (C.mT @ C)
    six = torch.stack((I[..., 0, 0], I[..., 0, 1], I[..., 1, 1], I[..., 0, 2], I[..., 1, 2],
                       I[..., 2, 2]), dim=-1)
    parts = (m[..., None], m[..., None] * c, six)          # each parameter its own batch
    lead = torch.broadcast_shapes(*(x.shape[:-1] for x in parts))   # (*Bm, L)
    return torch.cat([x.expand(lead + x.shape[-1:]) for x in parts], dim=-1).flatten(-2)


def inertia_from_parameters(pi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(mass (*, L), com (*, L, 3), inertia about the CoM (*, L, 3, 3))`` from pi (*, 10 L).

    The inverse of :func:`inertial_parameters` (``model.replace(mass=..., com=...,
    inertia=...)`` takes the result) for any nonzero mass, negative ones included
    (``com = h / m``, as least-squares estimates can have), up to rounding that grows like
    ``eps |h|^2 / |m|`` for tiny masses.  Links with ``m = 0`` get
    ``com = 0`` and ``inertia = I`` (about the origin), which holds only if their first
    moment ``h`` is 0: a massless link cannot have one (ValueError under
    :func:`~torchcmtm.check_finite`, otherwise ``h`` is dropped).  There the gradient w.r.t.
    ``h`` is 0 (``com = h / m`` has no derivative at ``m = 0``); to fit ``pi`` from a massless
    start, differentiate the torques ``Y pi`` of :func:`joint_torque_regressor` instead,
    which are linear in ``pi``.  Physical consistency is not checked.  ``pi`` is a
    floating-point tensor (the outputs have its dtype; new tensors, never views of it).
    """
    check_floating("pi", pi, "(*, 10 L) with L >= 1")
    check_values("pi", pi)
    p = pi.unflatten(-1, (-1, 10))
    m, h, s = p[..., 0].clone(), p[..., 1:4], p[..., 4:]
    I = torch.stack((s[..., 0], s[..., 1], s[..., 3], s[..., 1], s[..., 2], s[..., 4],
                     s[..., 3], s[..., 4], s[..., 5]), dim=-1).unflatten(-1, (3, 3))
    massive = m != 0
    if finite_checks() and bool(((h != 0).any(-1) & ~massive).any()):
        raise ValueError("pi: a link of mass 0 has a nonzero first moment mc, which no "
                         "(mass, com, inertia) can represent (check_finite is enabled)")
    safe = torch.where(massive, m, torch.ones_like(m))
    c = torch.where(massive[..., None], h / safe[..., None], torch.zeros_like(h))
    C = skew(c)
    return m, c, I - m[..., None, None] * (C.mT @ C)


def _world_link_regressors(model: Model, kin: Kinematics) -> Tensor:
    """``A_k^{-T} Phi(v_k, vd_k)`` of every link, (*B, L, 6, 10), world axes, about the
    origin of ``kin.p``."""
    return apply_A_invT(kin.R, kin.p, _link_regressor(kin.v, kin.vd))


def _kinematics(model: Model, q, qd, qdd, gravity) -> Kinematics:
    """The state's kinematics with the positions relative to the first link's origin
    (:func:`~torchcmtm.kinematics.link_poses` with ``centred=True``): the regressors are the
    same about any origin, and about a distant one they would lose digits."""
    q, qd, qdd, batch = as_state(model, q, qd, qdd)
    return kinematics(model, q, qd, qdd, base_acceleration(model, gravity, batch), centred=True)


def joint_torque_regressor(model: Model, q: Tensor, qd: Tensor | None = None,
                           qdd: Tensor | None = None, *, gravity=GRAVITY) -> Tensor:
    """Joint-torque regressor ``Y (*B, nv, 10 L)``: ``tau = Y @ pi`` (eqs. 13, 38, 39).

    ``Y[r, 10k:10k+10] = a_r^T A_k^{-T} Phi(v_k, vd_k)`` if link k is link(r) or one of its
    descendants, else 0 (``a_r``: world axis of DoF r).  With ``pi =
    inertial_parameters(model)``, ``Y @ pi`` equals ``inverse_dynamics(model, q, qd,
    qdd, gravity=gravity).tau`` less the rotor inertias' ``model.armature * qdd`` (the rigid
    bodies' torques; to identify rotor inertias, append the columns ``diag(qdd)`` and use
    :func:`base_columns`); Y equals Pinocchio's ``computeJointTorqueRegressor``.

    Args:
        model, q, qd, qdd, gravity: as :func:`~torchcmtm.inverse_dynamics` (no external
            wrenches: they enter as ``-K^T`` of their accumulated wrench, not through pi).
    """
    kin = _kinematics(model, q, qd, qdd, gravity)
    Yw = _world_link_regressors(model, kin)                          # (*B, L, 6, 10)
    a = world_axes(model, kin.R, kin.p)                                 # (*B, nv, 6)
    Y = torch.einsum("...rs,...ksc->...rkc", a, Yw)                  # (*B, nv, L, 10)
    mask = model.ancestors.T[model.dof_link]                         # k in C^(link(r))
    Y = torch.where(mask[:, :, None], Y, torch.zeros((), dtype=Y.dtype, device=Y.device))
    return Y.flatten(-2)


def joint_wrench_regressor(model: Model, q: Tensor, qd: Tensor | None = None,
                           qdd: Tensor | None = None, *, gravity=GRAVITY) -> Tensor:
    """Joint-wrench regressor ``Y_f (*B, L, 6, 10 L)``: ``f_joint = Y_f @ pi`` (eq. 38).

    ``Y_f[j, :, 10k:10k+10] = A_j^T A_k^{-T} Phi(v_k, vd_k)`` for k in the subtree of j,
    else 0; each joint wrench ``f_j^{p(j)}`` in its link frame, as
    ``inverse_dynamics(...).f_joint`` (Pinocchio's ``data.f``).
    """
    kin = _kinematics(model, q, qd, qdd, gravity)
    Yw = _world_link_regressors(model, kin)                          # (*B, L, 6, 10)
    cols = Yw.movedim(-3, -2).flatten(-2)                            # (*B, 6, 10 L)
    mask = model.ancestors.T.repeat_interleave(10, dim=1)            # (L, 10 L): k in C^(j)
    blocks = torch.where(mask[:, None, :], cols.unsqueeze(-3),
                         torch.zeros((), dtype=cols.dtype, device=cols.device))
    return apply_A_T(kin.R, kin.p, blocks)                           # A_j^T (world wrench)


class BaseParameters(NamedTuple):
    """The identifiable combinations of the inertial parameters (base parameters).

    independent (n_b,), dependent (n_d,): column indices of the regressor (long, on the CPU);
    beta (n_b, n_d): ``Y[..., dependent] = Y[..., independent] @ beta`` for every state, so
    ``Y pi = Y_b pi_b`` with ``Y_b = Y[..., independent]`` and
    ``pi_b = pi[independent] + beta @ pi[dependent]``.  A dependent column with a zero beta
    column does not act at all (e.g. the mass of a fixed arm's first link, whose origin
    does not move).  :meth:`reduce` moves the indices and ``beta`` to the device of its
    argument and ``beta`` to its dtype, :meth:`columns` the independent indices to its
    argument's device, at each call; after :meth:`to` with that device and dtype the calls
    copy nothing.
    """

    independent: Tensor
    dependent: Tensor
    beta: Tensor

    def to(self, device: torch.device | str | torch.dtype | None = None,
           dtype: torch.dtype | None = None) -> BaseParameters:
        """The same base parameters with all three tensors on ``device`` and ``beta`` of
        floating ``dtype`` (None: unchanged); as with ``Tensor.to``, a dtype may be given
        alone as the first argument."""
        if isinstance(device, torch.dtype) and dtype is None:
            device, dtype = None, device
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
        return BaseParameters(self.independent.to(device), self.dependent.to(device),
                              self.beta.to(device=device, dtype=dtype))

    def _check(self, name: str, x: Tensor) -> None:
        n = self.independent.numel() + self.dependent.numel()
        check_floating(name, x, f"(*, {n})", n)

    def reduce(self, pi: Tensor) -> Tensor:
        """``pi_b (*, n_b)`` of the parameters ``pi (*, n_b + n_d)`` (inertial parameters
        ``(*, 10 L)``, with the user's own appended where W had their columns)."""
        self._check("pi", pi)
        return pi[..., self.independent.to(pi.device)] + pi[..., self.dependent.to(
            pi.device)] @ self.beta.to(pi).mT

    def columns(self, Y: Tensor) -> Tensor:
        """The base regressor ``Y_b (*, n_b)``: the independent columns of ``Y (*, n_b +
        n_d)``."""
        self._check("Y", Y)
        return Y[..., self.independent.to(Y.device)]


def base_columns(W: Tensor, *, tol: float | None = None) -> BaseParameters:
    """Base parameters of a stacked regressor ``W (n, p)`` (Gautier's numerical method).

    W is usually ``Y.flatten(0, -2)`` of :func:`joint_torque_regressor` (p = 10 L), or that
    with columns of the user's own appended, e.g. ``[Y | diag(qd) | diag(sign(qd))]`` for
    viscous and Coulomb friction: any p columns.

    The columns are chosen in their order (Gautier): column k is independent when its
    distance from the span of the independent columns before it exceeds ``tau`` times its
    norm (:func:`_ordered_columns`; columns below ``tol`` times the largest diagonal entry
    of W's QR factor are zero), ``tau = tol``.  A column nearly in the span of those before
    it can keep the rounding of later, exactly dependent ones above ``tau`` (on Romeo's
    hands, 417 columns of a regressor of rank 395, singular together): while more columns
    are chosen than W's numerical rank (the singular values of W with unit columns above
    ``tol`` times the largest), ``tau`` is raised tenfold.  ``tol`` defaults to the square
    root of W's machine epsilon (1.5e-8 in float64, 3.5e-4 in float32).

    ``beta`` is the least-squares solution of ``W_b beta = W_d``, with the rounding of exact
    zeros removed: a column of ``W_d`` below ``1e3 eps`` times the largest diagonal entry of
    the QR factor does not act (its beta column is zero), and
    an entry whose part of its column, ``|beta_ij| |W_b[:, i]|``, is below ``1e3 eps
    |W_d[:, j]|`` is zero.  The result is that of the states stacked in W: states that do
    not excite a combination leave it out; :func:`base_parameters` samples generic states
    (Gautier, "Numerical calculation of the base inertial parameters of robots", 1991).
    A W with NaN or Inf entries is refused (ValueError) whether or not
    :func:`~torchcmtm.check_finite` is on: the choice of columns reads its values.
    """
    if not isinstance(W, Tensor) or W.dtype not in (torch.float32, torch.float64):
        got = f"a {W.dtype} tensor" if isinstance(W, Tensor) else type(W).__name__
        raise TypeError(f"W must be a float32 or float64 tensor (n, p) (QR factorisation), "
                        f"got {got}")
    if W.ndim != 2 or W.shape[1] < 1 or W.shape[0] < W.shape[1]:
        raise ValueError(f"W must be a stacked regressor (n, p) with p >= 1 columns and at "
                         f"least as many rows as columns (a regressor Y (*B, nv, 10 L) stacks "
                         f"as Y.flatten(0, -2)), got {tuple(W.shape)}")
    if W.device.type == "meta":
        raise ValueError("W must be a tensor with data (it chooses columns by their values), "
                         "got one on the meta device")
    tol = math.sqrt(torch.finfo(W.dtype).eps) if tol is None else as_real("tol", tol)
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol}")
    # the columns' geometry: W^T W = R^T R, on the CPU (the loop below reads every column)
    R = torch.linalg.qr(W, mode="r")[1].cpu()
    if not bool(torch.isfinite(R).all()):
        raise ValueError("W contains NaN or Inf values")
    norms = torch.linalg.vector_norm(R, dim=0)
    scale = float(R.diagonal().abs().max())
    nonzero = norms > tol * scale
    s = torch.linalg.svdvals(R[:, nonzero] / norms[nonzero])
    rank = int((s > tol * s[0]).sum()) if s.numel() else 0
    tau = tol
    keep = _ordered_columns(R, norms, nonzero, tau)
    while int(keep.sum()) > rank and tau < 1:
        tau *= 10
        keep = _ordered_columns(R, norms, nonzero, tau)
    idx = torch.arange(W.shape[1], device="cpu")          # the indices are kept on the CPU
    ib, id_ = idx[keep], idx[~keep]
    Wb, Wd = W[:, ib.to(W.device)], W[:, id_.to(W.device)]
    beta = torch.linalg.lstsq(Wb, Wd).solution
    small = 1e3 * torch.finfo(W.dtype).eps
    norm_d = torch.linalg.vector_norm(Wd, dim=0)
    acts = (beta.abs() * torch.linalg.vector_norm(Wb, dim=0)[:, None] > small * norm_d) \
        & (norm_d > small * scale)
    return BaseParameters(ib, id_, torch.where(acts, beta, 0.0))


def _ordered_columns(R: Tensor, norms: Tensor, nonzero: Tensor, tau: float) -> Tensor:
    """Which columns of ``W = Q R`` (``R (p, p)``, the columns' norms ``norms``) are
    independent in their order: column k is kept when it is ``nonzero`` and its distance
    from the span of the columns kept before it exceeds ``tau`` times its norm (Gram-Schmidt
    against the kept columns only, twice for orthogonality).  A bool mask (p,)."""
    basis = R.new_zeros(R.shape)
    keep = torch.zeros(R.shape[1], dtype=torch.bool, device=R.device)
    n_kept = 0
    for k, (use, norm) in enumerate(zip(nonzero.tolist(), norms.tolist())):
        if not use:
            continue
        v = R[:, k]
        for _ in range(2):
            v = v - basis[:, :n_kept] @ (basis[:, :n_kept].T @ v)
        distance = float(torch.linalg.vector_norm(v))
        if distance > tau * norm:
            basis[:, n_kept] = v / distance
            n_kept += 1
            keep[k] = True
    return keep


def _random_states(model: Model, n: int, generator: torch.Generator | None
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """n generic states: q uniform within finite joint limits (in [-pi, pi] where a limit is
    infinite), qd and qdd standard normal; drawn on the CPU."""
    lo, hi = model.q_lower.cpu(), model.q_upper.cpu()
    finite = torch.isfinite(lo) & torch.isfinite(hi)
    lo = torch.where(finite, lo, -math.pi)
    hi = torch.where(finite, hi, math.pi)
    u = torch.rand(n, model.nv, generator=generator, dtype=model.dtype, device="cpu")
    qd, qdd = torch.randn(2, n, model.nv, generator=generator, dtype=model.dtype, device="cpu")
    return tuple(x.to(model.device) for x in (lo + (hi - lo) * u, qd, qdd))


def base_parameters(model: Model, *, n_samples: int = 100, gravity=GRAVITY,
                    tol: float | None = None, generator: torch.Generator | None = None
                    ) -> BaseParameters:
    """The model's base parameters: :func:`base_columns` of the joint-torque regressors of
    ``n_samples`` random states (uniform within the joint limits, standard normal velocities
    and accelerations), stacked, computed in float64 (``beta`` is float64).

    Which combinations are identifiable depends on the kinematic structure and on gravity
    (without gravity the first moments that only gravity excites drop out), not on the
    masses and inertias.  Needs ``n_samples * nv >= 40 L`` (four rows per column: with
    barely as many rows as columns random states can miss a combination), a model without a
    parameter batch and one gravity vector (3,) or None.  ``tol`` defaults to that of the
    model's dtype (a float32 model's rounding would pass float64's).
    """
    check_model(model)
    if model.device.type == "meta":
        raise ValueError("base_parameters needs a model with data (it samples states within "
                         "the joint limits and factorises their regressors), got one on the "
                         "meta device")
    if model.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"base_parameters needs a float32 or float64 model, got {model.dtype}: "
                        "a half-precision model's rounded geometry breaks the exact relations "
                        "between the regressor's columns by more than a tolerance can tell "
                        "from real combinations (model.to(torch.float64) converts it)")
    if model.param_batch != torch.Size():
        raise ValueError(f"base_parameters: the model has a parameter batch "
                         f"{tuple(model.param_batch)}; give one model")
    n = check_int("n_samples", n_samples, 1)
    if n * model.nv < 40 * model.n_links:
        raise ValueError(f"n_samples must be at least 40 L / nv = "
                         f"{math.ceil(40 * model.n_links / model.nv)} for this model, got {n}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got "
                        f"{type(generator).__name__}")
    base_acc = base_acceleration(model, gravity)                    # checks gravity
    if base_acc is not None and base_acc.ndim != 1:
        raise ValueError(f"gravity must be one vector (3,) or None, got a batch of shape "
                         f"{tuple(base_acc.shape[:-1])}")
    if tol is None:
        tol = math.sqrt(torch.finfo(model.dtype).eps)
    model = model.to(torch.float64)
    if isinstance(gravity, Tensor):
        gravity = gravity.to(torch.float64)
    Y = joint_torque_regressor(model, *_random_states(model, n, generator), gravity=gravity)
    return base_columns(Y.flatten(0, 1), tol=tol)


__all__ = [
    "BaseParameters",
    "base_columns",
    "base_parameters",
    "link_regressor",
    "inertial_parameters",
    "inertia_from_parameters",
    "joint_torque_regressor",
    "joint_wrench_regressor",
]
