"""Forward dynamics ``qdd = M^{-1} (tau - b)``, its analytical derivatives, a layer, rollouts.

The equation of motion of the tree is the inverse dynamics of eqs. (13), (38), (39),

    tau = ID(q, psi, psidot) = M(q) psidot + b(q, psi),      b = ID(q, psi, 0),

so the forward dynamics solves ``M psidot = tau - b`` by a batched Cholesky factorisation.
The joint-space inertia ``M = d tau / d psidot`` is assembled in the CRBA way from the
world-frame composite inertias ``M^^w_j = sum_{k in C^(j)} A_k^{-T} M_k A_k^{-1}`` (the first
composite block of eqs. 97-98) and the world joint axes ``a_r = A_j K_r`` (the theta
column of ``X_j S_j G_j``, eqs. 57, 59):

    M[r, c] = a_r^T M^^w_{deeper(r, c)} a_c    if one of link(r), link(c) is an ancestor
                                                 of the other (or they are equal), else 0.

Differentiating ``ID(q, psi, FD(q, psi, tau)) = tau`` gives the forward-dynamics
derivatives from the analytical torque Jacobian (eqs. 39, 78) at ``psidot = FD``:

    d psidot / d theta = -M^{-1} d tau/d theta,   d psidot / d psi = -M^{-1} d tau/d psi,
    d psidot / d tau   =  M^{-1},

which is what Pinocchio's ``computeABADerivatives`` returns (``ddq_dq``, ``ddq_dv``,
``Minv``).  With ``coords="q"`` the same implicit differentiation is done for the user's
coordinates ``(q, qdot, qddot)`` with ``torque_jacobian(coords="q")`` (see
:func:`forward_dynamics_derivatives`).

:func:`rollout` integrates the dynamics with the semi-implicit (symplectic) Euler scheme on
the joint group, :func:`integrate` being the group update ``q (+) v``.
"""

from __future__ import annotations

import math
import numbers
import operator
import reprlib
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._batching import under_func_transform
from ._checks import (
    _tensor,
    as_state,
    check_broadcast,
    check_flag,
    check_given,
    check_model,
    constant_tensor,
    finite_checks,
)
from ._indexing import select
from .dynamics import (
    GRAVITY,
    _inverse_dynamics,
    check_f_ext,
    check_loads,
    inverse_dynamics,
    world_inertias,
)
from .jacobians import (
    _check_coords,
    _composite,
    _coordinate_jet,
    _jet_groups,
    _jet_inverse,
    _theta_columns_to_q,
    _to_q_coords,
    _with_columns,
    torque_jacobian,
    velocity_from_qdot,
)
from .kinematics import (
    Kinematics,
    check_kinematics,
    kinematics,
    subtree_sum,
    world_axes,
    world_motion,
)
from .layers import (
    PARAMS,
    ModelModule,
    _check_axis_constant,
    _function_applies,
    _gravity_tensor,
    _model_for,
    _register_gravity,
    _robot,
    _with_params,
)
from .model import JointType, Model
from .spatial import (
    cross_motion,
    inertia_apply,
    so3_exp,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_inv,
)

# --- mass matrix ---------------------------------------------------------------------------


def mass_matrix_from_kinematics(model: Model, kin: Kinematics) -> Tensor:
    """Joint-space inertia ``M (*B, nv, nv)`` from link poses (CRBA, see the module doc);
    ``kin.p`` relative to the first link's origin (``centred=True`` of
    :func:`~torchcmtm.kinematics.kinematics`), or to any fixed point: the result does not
    depend on it, but about a distant one its terms would lose digits."""
    check_kinematics(model, kin)
    m, h, Ibar = world_inertias(model, kin.R, kin.p)
    packed = subtree_sum(model, torch.cat((m[..., None], h, Ibar.flatten(-2)), dim=-1), -2)
    packed = model.per_dof(packed, -2)
    mh, hh = packed[..., 0], packed[..., 1:4]
    Ih = packed[..., 4:].unflatten(-1, (3, 3))
    a = world_axes(model, kin.R, kin.p)
    F = inertia_apply(mh, hh, Ih, a)                                 # M^^w_{link(r)} a_r
    P = F @ a.mT                                                     # P[r, c] = F_r . a_c
    zero = torch.zeros((), dtype=P.dtype, device=P.device)
    M = torch.where(model.anc_dof, P, zero) + torch.where(model.desc_dof, P.mT, zero)
    M = 0.5 * (M + M.mT)                     # exactly symmetric (blocks of multi-DoF joints)
    if torch.compiler.is_compiling() or under_func_transform():    # a vmapped armature alone
        return M + torch.diag_embed(model.armature)                 # cannot go in place
    M.diagonal(dim1=-2, dim2=-1).add_(model.armature)              # the rotor inertias
    return M


def mass_matrix(model: Model, q: Tensor) -> Tensor:
    """Joint-space inertia matrix ``M(q) = d tau / d qdd`` (*B, nv, nv), symmetric, with
    ``diag(model.armature)``.

    ``M[r, c] = a_r^T M^^w a_c`` with world composite inertias (the ``M^`` of eqs. 97-98) and
    world joint axes (CRBA); only the link poses are computed.  Equals Pinocchio's ``crba``
    (symmetrised) and ``torque_jacobian(...).dqdd``.
    """
    q, _, _, _ = as_state(model, q)
    return mass_matrix_from_kinematics(model, kinematics(model, q, None, None, None,
                                                          centred=True))


def coriolis_matrix(model: Model, q: Tensor, qd: Tensor) -> Tensor:
    """Coriolis matrix ``C(q, psi)`` (*B, nv, nv): ``C psi`` is the velocity part of the bias
    torques, ``inverse_dynamics(model, q, qd, gravity=None).tau``, and ``dM/dt - 2 C`` is
    skew-symmetric (Pinocchio's ``computeCoriolisMatrix``; for fixed bases with revolute and
    prismatic joints it is the Christoffel form ``1/2 d(C psi)/d psi``).

    With world inertias ``M^w_k = A_k^{-T} M_k A_k^{-1}`` and twists ``nu_k`` (about the first
    link's origin), world axes ``a_r`` and their rates ``adot_r = [nu_{link(r)} .] a_r``,
    ``C = sum_k J_k^T (M^w_k Jdot_k + B_k J_k)`` (Echeandia and Wensing's factorisation)
    with ``B_k = 1/2 ([nu .]* M^w - M^w [nu .] + (M^w nu) xbar)``, ``[nu .]* = -[nu .]^T``
    and ``(f xbar) v = [v .]* f = -[f .] v`` (eq. 16): ``B_k = G^w_k / 2``, half the force
    block ``G^w = D^w - M^w [nu .]`` of eq. 62.  Summed in the CRBA way, the subtree sums
    are the composite blocks ``M^``, ``G^`` of the torque Jacobian (eqs. 97-98,
    :func:`~torchcmtm.jacobians._composite`): ``C[r, c] = (M^_j a_r) . adot_c + (G^_j^T a_r) .
    a_c / 2`` if link(c) is link(r) = j or one of its ancestors, ``a_r . (M^_k adot_c + G^_k
    a_c / 2)`` if link(c) = k is a descendant, else 0.  Rotor inertias (constant) add
    nothing.  q (*B, nq), qd (*B, nv).
    """
    check_given("qd", qd, "of joint velocities (*B, nv)")
    q, qd, _, _ = as_state(model, q, qd, expand=True)         # with the parameters' batch
    wm = world_motion(model, q, qd, torch.zeros_like(qd), None)
    H = model.per_dof(_composite(model, wm.R, wm.p, wm.nu)[0], -3)   # (*B, nv, 6, 9)
    Mh, Gr = 0.5 * H[..., 3:], H[..., :3]        # M^ and the right half of G^ (its left is 0)
    a = wm.a
    adot = cross_motion(model.per_dof(wm.nu, -2), a)
    u = (Mh @ a[..., None])[..., 0]
    w = 0.5 * (Gr.mT @ a[..., None])[..., 0]                    # G^T a / 2: its angular half
    P_anc = u @ adot.mT + w @ a[..., 3:].mT                     # deeper link: the row's
    y = (Mh @ adot[..., None] + 0.5 * Gr @ a[..., 3:, None])[..., 0]
    P_desc = a @ y.mT                                           # deeper link: the column's
    zero = torch.zeros((), dtype=a.dtype, device=a.device)
    return torch.where(model.anc_dof, P_anc, zero) + torch.where(model.desc_dof, P_desc, zero)


# --- forward dynamics ----------------------------------------------------------------------


def _as_tau(model: Model, tau, batch: torch.Size, name: str = "tau") -> Tensor:
    """``tau (*B, nv)`` checked as :func:`~torchcmtm._checks._tensor`, and its batch shape
    against the state's ``batch`` (shapes only)."""
    tau = _tensor(name, tau, model, model.nv)
    check_broadcast(name, tau.shape[:-1], batch)
    return tau


def _solve_parts(model: Model, q: Tensor, qd: Tensor | None, tau: Tensor, gravity,
                 f_ext: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Checked ``(q, qd)``, ``qdd`` and the Cholesky factor of M of the forward dynamics."""
    check_model(model)
    if model.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"forward dynamics needs a float32 or float64 model (torch's Cholesky "
                        f"factorisation has no {model.dtype} kernel), got {model.dtype}: "
                        "convert it with model.to(torch.float32)")
    q, qd, _, batch = as_state(model, q, qd)
    tau = _as_tau(model, tau, batch)
    # against the torques' batch too (the inverse dynamics sees the state's alone)
    check_loads(model, gravity, f_ext, torch.broadcast_shapes(batch, tau.shape[:-1]))
    dyn = _inverse_dynamics(model, q, qd, None, gravity, f_ext, centred=True)  # b = ID(q, qd, 0)
    # cholesky_ex: no host synchronisation; a failed factorisation turns the result to NaN
    chol, info = torch.linalg.cholesky_ex(mass_matrix_from_kinematics(model, dyn.kin))
    chol = torch.where((info == 0)[..., None, None], chol, torch.nan)
    qdd = torch.cholesky_solve((tau - dyn.tau)[..., None], chol)[..., 0]
    return q, qd, qdd, chol


def forward_dynamics(model: Model, q: Tensor, qd: Tensor | None, tau: Tensor, *,
                     gravity=GRAVITY, f_ext: Tensor | None = None) -> Tensor:
    """Joint accelerations ``qdd = M(q)^{-1} (tau - b(q, qd))`` of a batch of states.

    Args:
        model: the kinematic tree.
        q: (*B, nq) joint coordinates; qd: (*B, nv) joint velocities psi (v layout, as
            :func:`~torchcmtm.inverse_dynamics`), zeros if None.
        tau: (*B, nv) joint torques/forces (a free root's six entries are the wrench on the
            root in its local frame, as Pinocchio's).
        gravity, f_ext: as :func:`~torchcmtm.inverse_dynamics` (f_ext: local link wrenches).

    Returns:
        qdd (*B, nv): ``psidot`` (v layout), such that ``inverse_dynamics(model, q, qd,
        qdd).tau == tau``; equals ``pinocchio.aba(model, data, q, v, tau, fext)``.
        ``b = inverse_dynamics(q, qd, 0).tau`` and ``M`` by :func:`mass_matrix`; the
        solve is a batched Cholesky (``torch.linalg.cholesky_ex`` / ``cholesky_solve``).
        States whose M is singular (a DoF that moves no mass) give NaN where the
        factorisation fails; when rounding leaves such a pivot slightly positive instead
        (e.g. 1e-16), the solve succeeds and that DoF's acceleration is huge (about
        ``1e16`` times the torque), so models with massless DoFs should not be solved.
    """
    return _solve_parts(model, q, qd, tau, gravity, f_ext)[2]


class ForwardDynamicsDerivatives(NamedTuple):
    """Forward dynamics and its derivatives.

    qdd (*B, nv): the differentiated output: ``psidot`` (coords "tangent") or the
        coordinate acceleration ``qddot`` (coords "q").
    dq, dqd, dtau (*B, nv, nv): its derivatives w.r.t. (d theta | dq), (d psi | dqdot), tau.
    """

    qdd: Tensor
    dq: Tensor
    dqd: Tensor
    dtau: Tensor


def _derivatives(model: Model, q: Tensor, qd: Tensor | None, tau: Tensor, gravity,
                 f_ext: Tensor | None, coords: str, qdot: Tensor | None = None
                 ) -> tuple[ForwardDynamicsDerivatives, Tensor, Tensor]:
    """:class:`ForwardDynamicsDerivatives`, and the state's ``psi``, ``psidot``; with
    coords "q", ``qdot`` are the rates that ``qd = psi`` came from, if known (the jet then
    does not recover them, :func:`~torchcmtm.jacobians._jet_groups`)."""
    _check_coords(coords)
    q, qd, psidot, chol = _solve_parts(model, q, qd, tau, gravity, f_ext)
    jac = torque_jacobian(model, q, qd, psidot, gravity=gravity, f_ext=f_ext)
    eye = torch.eye(model.nv, dtype=q.dtype, device=q.device)
    Tinv = torch.cholesky_solve(eye.expand(chol.shape), chol)        # M^{-1}
    out = psidot
    if coords == "q":
        jet = _coordinate_jet(_jet_groups(model, q, qd, psidot, qdot))
        jac = _to_q_coords(jac, jet)
        if jet is not None:
            # d tau / d qddot = M J (J block-diagonal), so its inverse is J^{-1} M^{-1}
            rows = _jet_inverse(model, q) @ select(Tinv, -2, jet.dofs)
            Tinv = Tinv.index_copy(-2, jet.dofs, rows)
            out = _with_columns(psidot, jet.dofs, jet.qddot)
    # M depends on q alone: its batch may lack the dims that gravity or f_ext add
    der = ForwardDynamicsDerivatives(out, -Tinv @ jac.dq, -Tinv @ jac.dqd,
                                     Tinv.expand(out.shape[:-1] + Tinv.shape[-2:]))
    return der, qd, psidot


def forward_dynamics_derivatives(model: Model, q: Tensor, qd: Tensor | None, tau: Tensor, *,
                                 gravity=GRAVITY, f_ext: Tensor | None = None,
                                 coords: str = "tangent") -> ForwardDynamicsDerivatives:
    """Forward dynamics and its analytical derivatives w.r.t. (q, qd, tau).

    From ``ID(q, psi, FD(q, psi, tau)) = tau`` with the torque Jacobian ``T`` of
    :func:`~torchcmtm.torque_jacobian` at ``psidot = FD``:

    * ``coords="tangent"``: derivatives of ``psidot`` w.r.t. ``(d theta, d psi, tau)``:
      ``dq = -M^{-1} T_theta``, ``dqd = -M^{-1} T_psi``, ``dtau = M^{-1}`` (Pinocchio's
      ``computeABADerivatives``: ``ddq_dq``, ``ddq_dv``, ``Minv``).
    * ``coords="q"``: derivatives of the coordinate acceleration ``qddot(q, qdot, tau)``
      w.r.t. ``(q, qdot, tau)``, where ``qdot`` is the time derivative of the
      rotation-vector coordinates (``psi = J(q) qdot`` for spherical/free joints) and
      ``tau = ID(q, psi(q, qdot), psidot(q, qdot, qddot))``:
      ``dq = -T_qddot^{-1} T_q``, ``dqd = -T_qddot^{-1} T_qdot``, ``dtau = T_qddot^{-1}``
      with ``T_qddot = M J`` (J: the jet map of :func:`~torchcmtm.coordinate_jet`).
      Revolute/prismatic-only models give the same numbers in both choices.

    Args:
        model, q, qd, tau, gravity, f_ext: as :func:`forward_dynamics` (``qd`` is always the
            v-layout psi; :func:`~torchcmtm.velocity_from_qdot` converts a qdot).
        coords: ``"tangent"`` or ``"q"``.

    Returns:
        :class:`ForwardDynamicsDerivatives` ``(qdd, dq, dqd, dtau)``, the Jacobians
        ``(*B, nv, nv)``; ``qdd`` is ``psidot`` ("tangent") or ``qddot`` ("q").  ``dtau``
        depends on q and the model's parameters: where tau or f_ext add batch dimensions
        that they lack it is an expanded view, one matrix shared by those samples
        (``.clone()`` it before writing into it).
    """
    return _derivatives(model, q, qd, tau, gravity, f_ext, coords)[0]


# --- layer with the analytical backward ----------------------------------------------------


def _layer_output(model: Model, coords: str, q: Tensor, qd: Tensor, tau: Tensor,
                  gravity: Tensor | None, f_ext: Tensor | None) -> Tensor:
    """``psidot`` of (q, psi, tau), or with coords "q" ``qddot`` of (q, qdot, tau)."""
    if coords == "tangent":
        return forward_dynamics(model, q, qd, tau, gravity=gravity, f_ext=f_ext)
    psi = velocity_from_qdot(model, q, qd, torch.zeros_like(qd))[0]
    psidot = forward_dynamics(model, q, psi, tau, gravity=gravity, f_ext=f_ext)
    jet = _coordinate_jet(_jet_groups(model, q, psi, psidot, qdot=qd))
    return psidot if jet is None else _with_columns(psidot, jet.dofs, jet.qddot)


class ForwardDynamicsFunction(torch.autograd.Function):
    """Forward dynamics with the analytical vector-Jacobian product as backward.

    ``apply(model, coords, q, qd, tau, gravity, f_ext, *params)`` (``params``: the model's
    tensors in :data:`~torchcmtm.layers.PARAMS` order; use :func:`forward_dynamics_ad`).
    With ``coords="tangent"`` the output is ``psidot(q, psi, tau)`` and the q gradient is
    ``g^T (d psidot / d theta) J(q)`` (the rotation-vector input varies ``d theta = J dq``);
    with ``coords="q"`` inputs are ``(q, qdot, tau)``, the output is ``qddot`` and the
    Jacobians of :func:`forward_dynamics_derivatives` are used as they are.  The gradients
    of gravity and f_ext follow from the implicit function theorem: with ``lambda = g^T
    T_qddot^{-1}`` (= the tau gradient), they are the vector-Jacobian product of ``-lambda``
    with the inverse dynamics at the solution (``torch.func.vjp``).  The model parameters'
    gradients are a ``torch.func.vjp`` of the forward itself (plain autograd, one extra
    forward/backward pass): the theorem needs ``d tau / d qdd`` to be the mass matrix that
    the forward solves with, which holds only for rotation ``R_off``, and a learnable one
    also varies off SO(3).  The backward consists of
    differentiable operations (double backward works).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(model, coords, q, qd, tau, gravity, f_ext, *params):
        return _layer_output(_with_params(model, params), coords, q, qd, tau, gravity, f_ext)

    @staticmethod
    def setup_context(ctx, inputs, output):
        model, coords, *tensors = inputs
        ctx.save_for_backward(*tensors)
        ctx.model, ctx.coords = model, coords

    @staticmethod
    def backward(ctx, grad):
        q, qd, tau, gravity, f_ext, *params = ctx.saved_tensors
        model, coords = _with_params(ctx.model, params), ctx.coords
        need = ctx.needs_input_grad[2:]
        psi = qd if coords == "tangent" else velocity_from_qdot(model, q, qd,
                                                                torch.zeros_like(qd))[0]
        der, psi, psidot = _derivatives(model, q, psi, tau, gravity, f_ext, coords,
                                        None if coords == "tangent" else qd)
        g = grad.unsqueeze(-2)
        lam = (g @ der.dtau).squeeze(-2)
        gq = (g @ der.dq).squeeze(-2)
        if coords == "tangent":
            gq = _theta_columns_to_q(model, q, gq)
        out = [gq.sum_to_size(q.shape) if need[0] else None,
               (g @ der.dqd).squeeze(-2).sum_to_size(qd.shape) if need[1] else None,
               lam.sum_to_size(tau.shape) if need[2] else None]
        others = [gravity, f_ext, *params]
        rest = [None] * len(others)

        def pull(wanted, outputs, cotangent):
            """``cotangent^T d outputs(others) / d others[k]`` into ``rest[k]``, k in wanted."""
            def fn(*xs):
                o = list(others)
                for k, x in zip(wanted, xs):
                    o[k] = x
                return outputs(_with_params(model, o[2:]), o[0], o[1])

            _, pullback = torch.func.vjp(fn, *(others[k] for k in wanted))
            for k, gk in zip(wanted, pullback(cotangent)):
                rest[k] = gk

        loads = [k for k in (0, 1) if need[3 + k]]            # gravity, f_ext: not in M
        if loads:
            pull(loads, lambda m, gr, fe: inverse_dynamics(m, q, psi, psidot, gravity=gr,
                                                           f_ext=fe).tau, -lam)
        wanted = [k for k in range(2, len(others)) if need[3 + k]]
        if wanted:
            pull(wanted, lambda m, gr, fe: _layer_output(m, coords, q, qd, tau, gr, fe), grad)
        return (None, None, *out, *rest)


def forward_dynamics_ad(model: Model, q: Tensor, qd: Tensor | None, tau: Tensor, *,
                        gravity=GRAVITY, f_ext: Tensor | None = None, coords: str = "tangent",
                        analytical_grad: bool = True) -> Tensor:
    """Forward dynamics differentiated by the analytical derivatives (or plain autograd).

    Args:
        model, q, tau, gravity, f_ext: as :func:`forward_dynamics`.
        qd: (*B, nv): ``psi`` (coords "tangent") or ``qdot`` (coords "q"); zeros if None.
        coords: ``"tangent"``: returns ``psidot``; ``"q"``: returns ``qddot``, the second
            time derivative of q.
        analytical_grad: backward by :class:`ForwardDynamicsFunction` (applied only where
            a reverse-mode backward may follow and no forward-mode AD is active; otherwise
            the plain forward runs: forward mode (``jvp``, ``jacfwd``) and forward over
            reverse (``hessian``) differentiate it by plain autograd); False: plain autograd
            through the recursion and the Cholesky solve everywhere.

    Returns:
        (*B, nv), with the same gradients w.r.t. every tensor input for either backward
        (where ``R_off`` is a rotation, as for :func:`~torchcmtm.layers.inverse_dynamics_ad`).
    """
    _check_coords(coords)
    q, qd, _, batch = as_state(model, q, qd)
    tau = _as_tau(model, tau, batch)
    check_loads(model, gravity, f_ext, torch.broadcast_shapes(batch, tau.shape[:-1]))
    gravity = _gravity_tensor(model, gravity)
    check_flag("analytical_grad", analytical_grad)
    if not _function_applies(analytical_grad, model, q, qd, tau, gravity, f_ext):
        return _layer_output(model, coords, q, qd, tau, gravity, f_ext)
    _check_axis_constant(model)
    return ForwardDynamicsFunction.apply(model, coords, q, qd, tau, gravity, f_ext,
                                         *(getattr(model, n) for n in PARAMS))


class ForwardDynamics(nn.Module):
    """Forward dynamics layer: ``forward(q, qd, tau, f_ext=None)`` is :func:`forward_dynamics_ad`.

    Args:
        model: a :class:`~torchcmtm.Model`, or a :class:`~torchcmtm.layers.ModelModule` to
            share (e.g. learnable) tensors with other layers.
        gravity: (3,) or (*B, 3) world gravity, kept as the buffer ``gravity`` (an
            :class:`~torch.nn.Parameter`: as the learnable parameter ``gravity``); None for
            none.
        coords, analytical_grad: as :func:`forward_dynamics_ad`.

    Returns ``qdd (*B, nv)``.  Reverse mode (``backward``, ``torch.func.grad``/``vjp``/
    ``jacrev``) uses the analytical derivatives; forward mode (``jacfwd``, ``jvp``) and
    forward over reverse (``hessian``) differentiate the plain forward.  As for
    :class:`~torchcmtm.layers.InverseDynamics`, the analytical backward assumes rotation
    ``R_off``.
    """

    def __init__(self, model: Model | ModelModule, *, gravity=GRAVITY, coords: str = "tangent",
                 analytical_grad: bool = True):
        super().__init__()
        _check_coords(coords)
        self.robot = _robot(model)
        self.coords, self.analytical_grad = coords, check_flag("analytical_grad", analytical_grad)
        _register_gravity(self, gravity)

    def forward(self, q: Tensor, qd: Tensor | None, tau: Tensor,
                f_ext: Tensor | None = None) -> Tensor:
        """Accelerations (*B, nv), psidot (or qddot with ``coords="q"``), of q (*B, nq), qd
        (*B, nv) (psi, or qdot; zeros if None) under torques tau (*B, nv) and f_ext
        (*B, L, 6) or None (:func:`forward_dynamics_ad`)."""
        model = _model_for(self.robot, self.gravity, q=q, qd=qd, tau=tau, f_ext=f_ext)
        return forward_dynamics_ad(model, q, qd, tau, gravity=self.gravity, f_ext=f_ext,
                                   coords=self.coords, analytical_grad=self.analytical_grad)

    def extra_repr(self) -> str:
        return f"coords={self.coords!r}, analytical_grad={self.analytical_grad}"


# --- integration on the joint group --------------------------------------------------------


def integrate(model: Model, q: Tensor, v: Tensor) -> Tensor:
    """``q (+) v``: move the configuration along the tangent vector v (v layout) for unit time.

    Revolute and prismatic joints add; a spherical joint composes on the right,
    ``exp([q' x]) = exp([q x]) exp([v x])`` (so ``v`` is ``d theta`` of the library's
    tangent coordinates); a free root follows the SE(3) exponential of the local twist
    ``v = [v_lin; w]``: ``R' = R exp([w x])``, ``p' = p + R J_l(w) v_lin`` with the left
    Jacobian ``J_l(w) = J_r(-w)`` (Pinocchio's ``integrate`` for its free flyer).  Rotation
    vectors are returned with angle in ``[0, pi]`` (:func:`~torchcmtm.spatial.so3_log`).

    q: (*B, nq), v: (*B, nv) -> (*B, nq).
    """
    check_given("v", v, "of tangent increments (*B, nv)")
    q, v, _, _ = as_state(model, q, v, names=("q", "v", "qdd"), expand=True)
    out = q + v
    for t, dofs in model.rotvec_groups:                              # dofs (n, nv_t)
        qt, vt = select(q, -1, dofs), select(v, -1, dofs)
        R = so3_exp(qt[..., -3:])
        rot = so3_log(R @ so3_exp(vt[..., -3:]))
        if t == JointType.SPHERICAL:
            new = rot
        else:
            Jl = so3_right_jacobian(-vt[..., 3:])
            pos = qt[..., :3] + (R @ Jl @ vt[..., :3, None])[..., 0]
            new = torch.cat((pos, rot), dim=-1)
        out = _with_columns(out, dofs.flatten(), new.flatten(-2))
    return out


def difference(model: Model, q0: Tensor, q1: Tensor) -> Tensor:
    """``q1 (-) q0``: the tangent vector v (v layout) with ``integrate(model, q0, v) = q1``
    (for continuous joints modulo 2 pi: integrate does not wrap their angles).

    The inverse of :func:`integrate` (Pinocchio's ``difference``): revolute and prismatic
    joints subtract, continuous joints wrapped to the shorter way round, ``[-pi, pi)``; a
    spherical joint gives ``log(R0^T R1)`` (:func:`~torchcmtm.spatial.so3_log`, angle in
    ``[0, pi]``); a free root the SE(3) logarithm of ``A0^{-1} A1``: ``w = log(R0^T R1)``,
    ``v_lin = J_l(w)^{-1} R0^T (p1 - p0)``.  So it measures errors between configurations
    (costs, feedback) in the tangent coordinates, with no jump where :func:`integrate`
    wraps a rotation vector.  Differentiable, also at ``q1 = q0``.

    q0, q1: (*B, nq) -> (*B, nv).
    """
    check_model(model)
    _tensor("q1", q1, model, model.nq, configuration=True)          # Pinocchio's size: a hint
    q0, q1, _, _ = as_state(model, q0, q1, names=("q0", "q1", "qdd"), expand=True)
    out = q1 - q0
    wrapped = [model.v_start[i] for i, c in enumerate(model.continuous) if c]
    if wrapped:
        cols = constant_tensor(wrapped, torch.long, model.device)
        out = _with_columns(out, cols, torch.remainder(out[..., cols] + math.pi, 2 * math.pi)
                            - math.pi)
    for t, dofs in model.rotvec_groups:                              # dofs (n, nv_t)
        a, b = select(q0, -1, dofs), select(q1, -1, dofs)
        R0 = so3_exp(a[..., -3:])
        w = so3_log(R0.mT @ so3_exp(b[..., -3:]))
        if t == JointType.SPHERICAL:
            new = w
        else:
            lin = so3_right_jacobian_inv(-w) @ (R0.mT @ (b[..., :3] - a[..., :3])[..., None])
            new = torch.cat((lin[..., 0], w), dim=-1)
        out = _with_columns(out, dofs.flatten(), new.flatten(-2))
    return out


def _check_dt(model: Model, dt):
    """``dt`` of :func:`rollout`: a positive finite real number (as a float), or a 0-d
    floating-point tensor of the model's dtype, on its device or the CPU (values read under
    check_finite only); a CPU one that needs a gradient is moved to the model's device, so
    that the backward of each step does not copy its gradient to the host."""
    if isinstance(dt, Tensor):
        if dt.ndim != 0 or not dt.is_floating_point():
            raise TypeError(f"dt must be a positive number or a 0-d floating-point tensor, got "
                            f"a tensor of shape {tuple(dt.shape)} and dtype {dt.dtype}")
        if dt.device != model.device and dt.device.type != "cpu":
            raise TypeError(f"dt is on {dt.device}, but the model is on {model.device}")
        if dt.dtype != model.dtype:
            raise TypeError(f"dt has dtype {dt.dtype}, but the model has {model.dtype} (give a "
                            "Python number or a tensor of the model's dtype)")
        if finite_checks() and not bool(torch.isfinite(dt) & (dt > 0)):
            raise ValueError(f"dt must be positive and finite, got {float(dt)} (check_finite "
                             "is enabled)")
        return dt.to(model.device) if dt.requires_grad else dt
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise TypeError(f"dt must be a positive number or a 0-d floating-point tensor, got "
                        f"{dt!r}")
    try:
        value = float(dt)
    except OverflowError:                                 # an int beyond the float range
        value = math.inf
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"dt must be a positive finite number, got {reprlib.repr(dt)}")
    return value


def _check_steps(n_steps) -> int:
    """``n_steps`` of :func:`rollout`: an int >= 0 (Python, NumPy or 0-d integer tensor)."""
    if isinstance(n_steps, Tensor):
        ok = n_steps.ndim == 0 and not (n_steps.is_floating_point() or n_steps.is_complex()
                                        or n_steps.dtype == torch.bool)
    else:
        ok = not isinstance(n_steps, bool) and hasattr(n_steps, "__index__")
    if not ok:
        raise TypeError(f"n_steps must be an int, got {reprlib.repr(n_steps)}")
    n = operator.index(n_steps) if not isinstance(n_steps, Tensor) else int(n_steps)
    if n < 0:
        raise ValueError(f"n_steps must be >= 0, got {n}")
    return n


class Rollout(NamedTuple):
    """A simulated trajectory: q (*B, T+1, nq), qd (*B, T+1, nv), qdd (*B, T, nv), and tau
    (*B, T, nv), the torques applied at each step (a controller's outputs)."""

    q: Tensor
    qd: Tensor
    qdd: Tensor
    tau: Tensor


def _step_torques(model: Model, tau, n_steps, batch: torch.Size
                  ) -> tuple[Callable[[int, Tensor, Tensor], Tensor], int, torch.Size]:
    """``tau`` of :func:`rollout` checked: the torques of step k as a function of
    ``(k, q_k, qd_k)`` (a callable as given: :func:`rollout` checks its outputs), the number
    of steps, and the batch shape of the state and the torques."""
    if callable(tau):
        if n_steps is None:
            raise ValueError("rollout: n_steps is required when tau is a callable")
        return tau, _check_steps(n_steps), batch
    if not isinstance(tau, Tensor):
        raise TypeError(f"tau must be a tensor of shape (*B, T, {model.nv}) or a callable "
                        f"tau(k, q, qd), got {type(tau).__name__}")
    if tau.ndim < 2 or tau.shape[-1] != model.nv:
        raise ValueError(f"tau must be a tensor of shape (*B, T, {model.nv}) or a "
                         f"callable, got {tuple(tau.shape)}")
    tau = _tensor("tau", tau, model, model.nv)                      # dtype, device
    check_broadcast("tau", tau.shape[:-2], batch)
    steps = tau.shape[-2]
    if n_steps is not None and _check_steps(n_steps) != steps:
        raise ValueError(f"n_steps = {n_steps} but tau has {steps} steps")
    return (lambda k, q, qd: tau[..., k, :]), steps, torch.broadcast_shapes(batch, tau.shape[:-2])


def rollout(model: Model, q0: Tensor, qd0: Tensor, tau: Tensor | Callable, dt: float,
            n_steps: int | None = None, *, gravity=GRAVITY,
            f_ext: Tensor | Callable | None = None,
            analytical_grad: bool = False) -> Rollout:
    """Simulate with the semi-implicit Euler scheme on the joint group.

        qdd_k     = FD(q_k, qd_k, tau_k, f_ext_k)
        qd_{k+1}  = qd_k + dt qdd_k
        q_{k+1}   = q_k (+) dt qd_{k+1}                    (:func:`integrate`)

    The scheme is first order.  It updates the velocity, not the momentum ``M(q) qd``, so
    it is symplectic (and its energy error bounded) only where M is constant; with a
    configuration-dependent M the energy of a conservative system can drift slowly (O(dt)
    per unit time).  Everything is batched over ``*B`` and
    differentiable (plain autograd, or the analytical forward-dynamics backward with
    ``analytical_grad=True``).

    Args:
        q0: (*B, nq), qd0: (*B, nv) initial state (qd in v layout).
        tau: (*B, T, nv) torques of each step (T steps), or a callable
            ``tau(k, q_k, qd_k) -> (*B, nv)`` (a controller), which needs ``n_steps``;
            :class:`Rollout` keeps the tensors it returns, so it should return a new tensor
            at each step rather than refill one buffer.
        dt: time step, a positive finite number, or a 0-d tensor of the model's dtype (e.g.
            one that requires grad; its value is checked only inside ``check_finite()``:
            reading it would synchronise).
        n_steps: number of steps (an int >= 0); must equal T if given with a tensor ``tau``.
        gravity: as :func:`forward_dynamics`.
        f_ext: local link wrenches as :func:`forward_dynamics`: a tensor (*B, L, 6), the same
            at every step, or a callable ``f_ext(k, q_k, qd_k) -> (*B, L, 6) or None``
            (wrenches that change with time or state, e.g. a contact or damping model, or
            ``lambda k, q, qd: F[k]`` for a (T, L, 6) tensor F of per-step wrenches; None
            at a step applies none; its outputs are checked at each step and
            differentiated like the rest), or None.

    Returns:
        :class:`Rollout` with the T+1 states, the T accelerations and the T torques, all
        with the batch shape of the state, the torques, the loads and the model's
        parameters (also when T = 0).
    """
    check_given("qd0", qd0, "of initial joint velocities (*B, nv)")
    q, qd, _, batch = as_state(model, q0, qd0, names=("q0", "qd0", "qdd"))
    dt = _check_dt(model, dt)
    check_flag("analytical_grad", analytical_grad)
    torque, steps, batch = _step_torques(model, tau, n_steps, batch)
    # checked before the steps, which may be none: the state's, tau's and the loads' batch
    inputs = check_loads(model, gravity, None if callable(f_ext) else f_ext, batch)[2]

    def checked(fn, check, name: str):
        """A callable's outputs at each step, checked against the batch of every input."""
        return lambda k, q, qd: check(model, fn(k, q, qd), torch.broadcast_shapes(
            inputs, q.shape[:-1], qd.shape[:-1]), name)

    if callable(tau):
        torque = checked(tau, _as_tau, "tau(k, q, qd)")
    wrench = checked(f_ext, check_f_ext, "f_ext(k, q, qd)") if callable(f_ext) else (
        lambda k, q, qd: f_ext)
    qs, qds, qdds, taus = [q], [qd], [], []
    for k in range(steps):
        tau_k = torque(k, q, qd)
        qdd = forward_dynamics_ad(model, q, qd, tau_k, gravity=gravity, f_ext=wrench(k, q, qd),
                                  analytical_grad=analytical_grad)
        qd = qd + dt * qdd
        q = integrate(model, q, dt * qd)
        qs.append(q)
        qds.append(qd)
        qdds.append(qdd)
        taus.append(tau_k)
    batch = torch.broadcast_shapes(inputs, *(x.shape[:-1] for x in qs + qds + qdds + taus))

    def stack(xs):
        if not xs:
            return torch.zeros(batch + (0, model.nv), dtype=q.dtype, device=q.device)
        return torch.stack([x.expand(batch + x.shape[-1:]) for x in xs], dim=-2)

    return Rollout(stack(qs), stack(qds), stack(qdds), stack(taus))


__all__ = [
    "mass_matrix",
    "coriolis_matrix",
    "forward_dynamics",
    "ForwardDynamicsDerivatives",
    "forward_dynamics_derivatives",
    "ForwardDynamicsFunction",
    "forward_dynamics_ad",
    "ForwardDynamics",
    "integrate",
    "difference",
    "Rollout",
    "rollout",
    "mass_matrix_from_kinematics",
]
