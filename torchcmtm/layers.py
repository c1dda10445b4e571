"""``nn.Module`` layers over the functional core; inverse dynamics with an analytical backward.

The modules are thin shells in the PyTorch/kornia style.  :class:`ModelModule` holds a
:class:`~torchcmtm.Model`'s tensors as buffers, or as :class:`~torch.nn.Parameter` s for the
ones named learnable, so ``.to(device, dtype)``, ``state_dict`` and optimisers just work;
:meth:`ModelModule.model` rebuilds the :class:`~torchcmtm.Model` around the current tensors
and each layer's ``forward`` is one call into the functional core.

:class:`InverseDynamicsFunction` computes ``tau`` (and on request the joint wrenches
``f_j^{p(j)}``) by :func:`~torchcmtm.inverse_dynamics` (eqs. 13, 38, 39); its backward is,
for torques alone, the O(N) analytical vector-Jacobian product
(:func:`~torchcmtm.torque_vjp`), and with the wrenches as outputs too the product with the
analytical Jacobians ``[K^T N; N]`` (eqs. 39, 78) of
:func:`~torchcmtm.joint_wrench_jacobian`.  Gradients are always those of the tensors passed
in, so they equal plain autograd's, for rotation matrices ``R_off`` (see
:class:`InverseDynamics`).  PyTorch's legacy batched gradients
(``torch.autograd.grad(..., is_grads_batched=True)``,
``torch.autograd.functional.jacobian(..., vectorize=True)``) cannot run the analytical
backward; ``torch.func.vmap`` / ``jacrev`` can.
"""

from __future__ import annotations

import reprlib
import warnings
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ._batching import forward_ad_active
from ._checks import (
    as_state,
    as_vector,
    caller_stacklevel,
    check_flag,
    check_layout,
    check_model,
    index_list,
    layout_tensor,
    name_digest,
)
from ._indexing import select
from .dynamics import GRAVITY, _inverse_dynamics, check_f_ext, check_loads, inverse_dynamics
from .jacobians import (
    Jacobian,
    _check_coords,
    _coordinate_jet,
    _JetGroup,
    _needs_reverse_grad,
    _rate_jets,
    _theta_columns_to_q,
    _to_q_coords,
    _velocities,
    _vjp_tangent,
    _vjp_to_q_coords,
    joint_wrench_jacobian,
    torque_jacobian,
    velocity_from_qdot,
)
from .kinematics import (
    FrameMotion,
    Kinematics,
    base_acceleration,
    forward_kinematics,
    frame_motion,
    frame_names,
    link_poses,
    world_motion_at,
)
from .model import Frame, Model, check_frame

PARAMS = ("R_off", "p_off", "mass", "com", "inertia", "armature")
_LIMITS = ("q_lower", "q_upper", "v_limit", "tau_limit")


# why a checkpoint's names can differ; it keeps a digest of them, not the names
_NAMES_DIFFER = ("the joint, link or frame names differ (the checkpoint keeps a digest of "
                 "them; compare the models' joint_names, link_names and frames: "
                 "Model.from_urdf and Model.from_pinocchio give one URDF different frames)")


class ModelModule(nn.Module):
    """A :class:`~torchcmtm.Model` whose tensors are module buffers or Parameters.

    Buffers: ``axis (L, 3)``; the parameters ``R_off (*Bm, L, 3, 3)``, ``p_off (*Bm, L, 3)``,
    ``mass (*Bm, L)``, ``com (*Bm, L, 3)``, ``inertia (*Bm, L, 3, 3)``, ``armature (*Bm,
    nv)``; the limits
    ``q_lower``, ``q_upper``, ``v_limit``, ``tau_limit (nv,)``; the named frames' placements
    ``frame_R (F, 3, 3)``, ``frame_p (F, 3)``.  The parameters named in ``learnable`` (some
    of :data:`PARAMS`) are :class:`~torch.nn.Parameter` s instead.  All are copies: the
    module never writes into ``model``.  Names, parents and joint types stay Python data;
    ``state_dict`` adds ``structure`` (int64: the parents, joint types, continuity and a
    digest of the joint, link and frame names), so that ``load_state_dict`` refuses a
    checkpoint of another structure, whose tensors could have the same shapes (ValueError
    naming what differs, raised before this module's tensors are copied).

    A learnable ``R_off`` is a plain 3x3 matrix: a gradient step moves it off SO(3), and a
    learnable ``inertia`` is not kept positive definite; constrain them in the caller (the
    analytical backwards assume rotations, see :class:`InverseDynamics`).  A model tensor
    that requires grad but is not named in ``learnable`` is copied detached, so gradients
    do not reach it (a warning says so); the functions (:func:`inverse_dynamics_ad`, ...)
    differentiate the model's own tensors.
    """

    def __init__(self, model: Model, *, learnable: Sequence[str] = ()):
        super().__init__()
        check_model(model)
        if isinstance(learnable, str):
            learnable = (learnable,)
        if not isinstance(learnable, Sequence) or not all(isinstance(x, str) for x in learnable):
            raise TypeError(f"learnable must be a parameter name or a sequence of them (some "
                            f"of {list(PARAMS)}), got {reprlib.repr(learnable)}")
        unknown = sorted(set(learnable) - set(PARAMS))
        if unknown:
            raise ValueError(f"learnable: unknown parameters {unknown}; expected some of "
                             f"{list(PARAMS)}")
        self._structure = (model.joint_names, model.link_names, model.parents,
                           model.joint_types)
        self._continuous, self._name = model.continuous, model.name
        frames = [check_frame(model, key) for key in model.frames]
        self._frames = tuple((f.name, f.link) for f in frames)
        for name in ("axis",) + _LIMITS:
            self.register_buffer(name, getattr(model, name).detach().clone())
        ignored = [n for n in PARAMS if n not in learnable and getattr(model, n).requires_grad]
        if ignored:
            warnings.warn(f"ModelModule: model.{', model.'.join(ignored)} requires grad but "
                          "is copied as a buffer, so no gradient reaches it; name it in "
                          "learnable=... to make it a Parameter of the module",
                          stacklevel=caller_stacklevel())
        for name in PARAMS:
            t = getattr(model, name).detach().clone()
            if name in learnable:
                self.register_parameter(name, nn.Parameter(t))
            else:
                self.register_buffer(name, t)
        kw = dict(dtype=model.dtype, device=model.device)
        self.register_buffer("frame_R", torch.stack([f.R for f in frames]) if frames
                             else torch.zeros(0, 3, 3, **kw))
        self.register_buffer("frame_p", torch.stack([f.p for f in frames]) if frames
                             else torch.zeros(0, 3, **kw))

    def _structure_parts(self) -> dict[str, list[int]]:
        """The entries of the state dict's ``structure`` (a
        :func:`~torchcmtm._checks.layout_tensor`)."""
        names, links, parents, types = self._structure
        return {"parents": list(parents), "joint types": [int(t) for t in types],
                "continuity": [int(c) for c in self._continuous],
                "names": name_digest(names, links, self._frames)}

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        destination[prefix + "structure"] = layout_tensor(self._structure_parts())

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        """A checkpoint saved before models had rotor inertias has no ``armature``: it loads
        with zeros, a :class:`~torchcmtm.Model`'s default.  Its ``structure`` is checked (and
        taken out) before any tensor is copied; one saved before the structure was has none,
        and loads unchecked (``state_dict`` is ``load_state_dict``'s own copy)."""
        state_dict.setdefault(prefix + "armature", torch.zeros_like(self.armature))
        check_layout("ModelModule", self._structure_parts(), state_dict, prefix + "structure",
                     digests={"names": _NAMES_DIFFER})
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def model(self) -> Model:
        """The :class:`~torchcmtm.Model` around the module's current tensors (no copies)."""
        frames = {n: Frame(n, link, R, p)
                  for (n, link), R, p in zip(self._frames, self.frame_R, self.frame_p)}
        return Model(*self._structure, self.axis, self.R_off, self.p_off, self.mass, self.com,
                     self.inertia, frames, self.q_lower, self.q_upper, self.v_limit,
                     self.tau_limit, self._continuous, self._name, self.armature)

    def extra_repr(self) -> str:
        return f"{self._name!r}, links={len(self._structure[0])}"


def _robot(model: Model | ModelModule) -> ModelModule:
    if isinstance(model, ModelModule):
        return model
    if isinstance(model, Model):
        return ModelModule(model)
    raise TypeError(f"model must be a torchcmtm.Model or a ModelModule, got "
                    f"{type(model).__name__}")


def _model_for(robot: ModelModule, gravity: Tensor | None, **inputs) -> Model:
    """``robot.model()``, after checking the dtype and device of the tensor ``inputs``
    against it: a layer holds its own copy of the model, which ``layer.to(...)`` converts
    (converting the Model the layer was built from does not).  Converting the layer is
    suggested only when every tensor input agrees on a floating dtype and a device; else
    the input that differs is named.  ``gravity`` is the layer's own, which can differ
    from the model only when the model's :class:`ModelModule` is shared with a layer that
    was converted alone."""
    model = robot.model()
    tensors = {n: x for n, x in inputs.items() if isinstance(x, Tensor)}
    for name, x in tensors.items():
        if x.dtype == model.dtype and x.device == model.device:
            continue
        have = f"{name} has dtype {x.dtype} on {x.device}, but the layer's model has " \
               f"{model.dtype} on {model.device}"
        if x.is_floating_point() and all(y.dtype == x.dtype and y.device == x.device
                                         for y in tensors.values()):
            fixes = ([f"layer.to({x.dtype})"] if x.dtype != model.dtype else []) + \
                    ([f"layer.to({str(x.device)!r})"] if x.device != model.device else [])
            raise TypeError(f"{have}; convert the layer ({' and '.join(fixes)}) or the inputs")
        raise TypeError(f"{have}; convert {name} to the model's dtype and device")
    if gravity is not None and (gravity.dtype != model.dtype or gravity.device != model.device):
        raise TypeError(f"the layer's gravity has dtype {gravity.dtype} on "
                        f"{gravity.device}, but its model has {model.dtype} on {model.device} "
                        "(the layer shares its ModelModule with a layer that was converted "
                        "alone); convert this layer too (layer.to(...))")
    return model


def _broadcast_state(model: Model, q, qd, qdd) -> tuple[Tensor, ...]:
    """The checked state, expanded to one batch shape (as velocity_from_qdot needs).

    Views only; autograd sums the gradients back to the callers' shapes.
    """
    return torch.broadcast_tensors(*as_state(model, q, qd, qdd)[:3])


def _gravity_tensor(model: Model, gravity) -> Tensor | None:
    return None if gravity is None else as_vector("gravity", gravity, model, 3)


def _register_gravity(layer: nn.Module, gravity) -> None:
    """Keep ``gravity`` ((3,) or (*B, 3), a tensor or a sequence; None for none) in ``layer``
    (whose ``robot`` is set): an :class:`~torch.nn.Parameter` (of the model's dtype and
    device) as the parameter ``gravity``, learnable and shared with the caller, anything
    else as the buffer ``gravity``, a detached copy in the model's dtype and device (with a
    warning where the tensor requires grad: no gradient would reach it)."""
    g = _gravity_tensor(layer.robot.model(), gravity)
    if isinstance(gravity, nn.Parameter):
        layer.register_parameter("gravity", gravity)
        return
    if g is not None and g.requires_grad:
        warnings.warn(f"{type(layer).__name__}: gravity requires grad but is copied as a "
                      "buffer, so no gradient reaches it; pass an nn.Parameter to learn it",
                      stacklevel=caller_stacklevel())
    layer.register_buffer("gravity", None if g is None else g.detach().clone())


# --- inverse dynamics with the analytical backward ---------------------------------------------


def _with_params(model: Model, params: Sequence[Tensor]) -> Model:
    """``model`` rebuilt around the tensors ``params`` (in :data:`PARAMS` order).

    Always a rebuild: under ``torch.func`` transforms the Function runs on unwrapped tensors,
    and a model built inside a transform holds index tables (``K_full``, ...) wrapped at the
    transform's level, which must not be used below it.
    """
    return model.rebuilt(**dict(zip(PARAMS, params)))


def _outputs(model: Model, coords: str, wrenches: bool, q: Tensor, qd: Tensor, qdd: Tensor,
             gravity: Tensor | None, f_ext: Tensor | None):
    """``tau`` or ``(tau, f_joint)``; with coords "q", ``qd``, ``qdd`` are qdot, qddot."""
    if coords == "q":
        qd, qdd = velocity_from_qdot(model, q, qd, qdd)
    dyn = inverse_dynamics(model, q, qd, qdd, gravity=gravity, f_ext=f_ext)
    return (dyn.tau, dyn.f_joint) if wrenches else dyn.tau


def _state_jacobian(model: Model, coords: str, wrenches: bool, q: Tensor, qd: Tensor,
                    qdd: Tensor, gravity: Tensor | None, f_ext: Tensor | None) -> list[Tensor]:
    """Derivatives of the outputs w.r.t. the input tensors q, qd, qdd: three (*B, rows, nv).

    Rows are ``tau`` (nv), then with ``wrenches`` the flattened ``f_joint`` (6 L):
    ``[K^T N; N]`` (eqs. 39, 78), the torque rows with ``diag(armature)`` in the psidot
    block.  With coords "tangent" the analytical Jacobians are w.r.t. ``d theta``; the
    rotation-vector input varies it by ``d theta = J dq`` (the SE(3)/SO(3) right Jacobian of
    :func:`~torchcmtm.coordinate_jet`), so those columns are chained.
    """
    def tangent(psi, psid):
        if not wrenches:
            return torque_jacobian(model, q, psi, psid, gravity=gravity, f_ext=f_ext)
        N = [n.flatten(-3, -2) for n in joint_wrench_jacobian(model, q, psi, psid,
                                                              gravity=gravity, f_ext=f_ext)]
        tau = [model.K_full.mT @ n for n in N]
        tau[2] = tau[2] + torch.diag_embed(model.armature)                  # rotor inertias
        return Jacobian(*(torch.cat(pair, dim=-2) for pair in zip(tau, N)))

    if coords == "tangent":
        jac = tangent(qd, qdd)
        return list(jac._replace(dq=_theta_columns_to_q(model, q, jac.dq, n_rows=1)))
    return list(_q_coords_jacobian(model, tangent, q, qd, qdd, gravity, f_ext))


def _q_coords_jacobian(model: Model, tangent, q: Tensor, qdot: Tensor, qddot: Tensor,
                       gravity: Tensor | None, f_ext: Tensor | None) -> Jacobian:
    """A Jacobian w.r.t. ``(q, qdot, qddot)`` from ``tangent(psi, psidot)``, the same
    Jacobian w.r.t. ``(d theta, d psi, d psidot)`` at the velocities of the rates, chained
    through the jet of the rates themselves (:func:`~torchcmtm.jacobians._rate_jets`)
    rather than of rates recovered from psi (``coords="q"`` of the Jacobian functions,
    which loses digits near rotation angle 2 pi).  q (*B, nq), qdot, qddot (*B, nv) of one
    batch shape, expanded here to the batch that gravity, f_ext and the model's parameters
    add (the Jacobian's)."""
    batch = check_loads(model, gravity, f_ext,
                        torch.broadcast_shapes(q.shape[:-1], model.param_batch))[2]
    q, qdot, qddot = (x.expand(batch + x.shape[-1:]) for x in (q, qdot, qddot))
    groups = _rate_jets(model, q, qdot, qddot)
    return _to_q_coords(tangent(*_velocities(qdot, qddot, groups)), _coordinate_jet(groups))


def _vjp_state(model: Model, coords: str, q: Tensor, qd: Tensor, qdd: Tensor
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, list]:
    """What :func:`_state_vjp` starts from: the world link poses ``R``, ``p``
    (:func:`~torchcmtm.kinematics.link_poses`), the joint velocities ``psi``, ``psidot`` and,
    with coords "q", the jet of the coordinate rates (one
    :func:`~torchcmtm.jacobians._rate_jets` evaluation; ``[]`` otherwise)."""
    R, p, _, _ = link_poses(model, q, centred=True)
    groups = _rate_jets(model, q, qd, qdd) if coords == "q" else []
    return (R, p, *_velocities(qd, qdd, groups), groups)


def _state_vjp(model: Model, coords: str, q: Tensor, gravity: Tensor | None,
               f_ext: Tensor | None, g: Tensor, R: Tensor, p: Tensor, psi: Tensor,
               psid: Tensor, groups: list) -> list[Tensor]:
    """``g^T d tau / d(q, qd, qdd)`` w.r.t. the input tensors, O(N) (:func:`torque_vjp`),
    from the :func:`_vjp_state` of the state.

    As :func:`_state_jacobian`, the tangent ``d theta`` part is chained to the
    rotation-vector entries of q; with coords "q" the jet chains the whole product
    (:func:`~torchcmtm.jacobians._vjp_to_q_coords`).
    """
    batch = g.shape[:-1]                  # the torques': f_ext may extend the state's batch
    R, p = R.expand(batch + R.shape[-3:]), p.expand(batch + p.shape[-2:])
    wm = world_motion_at(model, R, p, psi, psid, base_acceleration(model, gravity))
    vjp = _vjp_tangent(model, wm, check_f_ext(model, f_ext), g)
    if coords == "q":
        return list(_vjp_to_q_coords(vjp, groups))
    return [_theta_columns_to_q(model, q, vjp.dq), vjp.dqd, vjp.dqdd]


def _jet_tensors(groups: list) -> list[Tensor]:
    """The tensors of the jet groups that :func:`_state_vjp` reads, flat (5 per group)."""
    return [x for grp in groups for x in (grp.J, grp.Jd, grp.Jdd, grp.psi, grp.psid)]


def _jet_from_tensors(model: Model, qdot: Tensor, qddot: Tensor, tensors: Sequence[Tensor]
                      ) -> list:
    """The jet groups back from :func:`_jet_tensors` (groups in the order of
    :func:`~torchcmtm.jacobians._rate_jets`; the rates gathered from qdot, qddot)."""
    return [_JetGroup(idx, *tensors[5 * i:5 * i + 5], select(qdot, -1, idx), select(qddot, -1, idx))
            for i, (_, idx) in enumerate(model.rotvec_groups)]


def _torques_and_state(model: Model, coords: str, q: Tensor, qd: Tensor, qdd: Tensor,
                       gravity: Tensor | None, f_ext: Tensor | None) -> tuple[Tensor, ...]:
    """``tau`` (as :func:`_outputs`) and the :func:`_vjp_state` of the state, flat: ``R,
    p`` of the inverse dynamics' own pose chain, then with coords "q" and multi-DoF joints
    ``psi, psidot`` and :func:`_jet_tensors` (the coordinate rates' second-order jet; its
    first order gives ``psi``, ``psidot`` as :func:`~torchcmtm.velocity_from_qdot` does)."""
    groups = _rate_jets(model, q, qd, qdd) if coords == "q" else []
    psi, psid = _velocities(qd, qdd, groups)
    dyn = _inverse_dynamics(model, q, psi, psid, gravity, f_ext, centred=True)
    extra = (psi, psid, *_jet_tensors(groups)) if groups else ()
    return (dyn.tau, dyn.kin.R, dyn.kin.p, *extra)


class InverseDynamicsFunction(torch.autograd.Function):
    """``tau`` (or ``(tau, f_joint)``) with the analytical vector-Jacobian product as backward.

    ``apply(model, coords, wrenches, q, qd, qdd, gravity, f_ext, *params)``, with q (*B, nq),
    qd, qdd (*B, nv), gravity (3,), (*B, 3) or None, f_ext (*B, L, 6) or None, returns
    ``(tau (*B, nv), *state)`` (the state below) or, with ``wrenches``, ``(tau, f_joint (*B,
    L, 6))``; ``params`` are ``model``'s tensors in :data:`PARAMS` order, passed so that
    autograd sees them; use :func:`inverse_dynamics_ad`, which fills them in.  Backward:
    ``grad_x = g @ dy/dx`` for x in (q, qd, qdd): for torques alone the O(N) analytical
    vector-Jacobian product (:func:`~torchcmtm.jacobians.torque_vjp`, :func:`_state_vjp`),
    with joint wrenches one batched Jacobian evaluation (:func:`_state_jacobian`); the
    gradients of ``gravity``, ``f_ext`` and the model parameters, when they need one, are a
    ``torch.func.vjp`` of the forward (plain autograd, one extra forward/backward pass).
    In both coords the gradient of q is w.r.t. its entries (rotation vectors), as autograd's.
    The forward keeps no graph.  For torques alone it returns, after ``tau``, the link poses
    of its pose chain and (coords "q") the jet of the coordinate rates
    (:func:`_torques_and_state`, non-differentiable outputs that :func:`inverse_dynamics_ad`
    drops), where the first-order backward starts; under ``create_graph`` the backward
    recomputes them from the inputs (:func:`_vjp_state`), all differentiable operations, so
    double backward (Hessians) works.
    Reverse mode only: forward-mode AD (``torch.func.jvp``/``jacfwd``) is not implemented;
    :func:`inverse_dynamics_ad` applies the Function only where a reverse-mode backward may
    follow and no forward-mode AD is active, and computes the plain forward otherwise.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(model, coords, wrenches, q, qd, qdd, gravity, f_ext, *params):
        model = _with_params(model, params)
        if wrenches:
            return _outputs(model, coords, True, q, qd, qdd, gravity, f_ext)
        return _torques_and_state(model, coords, q, qd, qdd, gravity, f_ext)

    @staticmethod
    def setup_context(ctx, inputs, output):
        model, coords, wrenches, *tensors = inputs
        state = () if wrenches else output[1:]
        ctx.mark_non_differentiable(*state)
        ctx.save_for_backward(*tensors, *state)
        ctx.model, ctx.coords, ctx.wrenches, ctx.n_state = model, coords, wrenches, len(state)

    @staticmethod
    def backward(ctx, *grads):
        saved = ctx.saved_tensors
        n_in = len(saved) - ctx.n_state
        q, qd, qdd, gravity, f_ext, *params = saved[:n_in]
        model, coords, wrenches = _with_params(ctx.model, params), ctx.coords, ctx.wrenches
        need = ctx.needs_input_grad[3:]
        out = [None] * len(need)
        if any(need[:3]) and wrenches:
            g = torch.cat((grads[0], grads[1].flatten(-2)), dim=-1)
            jac = _state_jacobian(model, coords, wrenches, q, qd, qdd, gravity, f_ext)
            for i, (x, J) in enumerate(zip((q, qd, qdd), jac)):
                if need[i]:
                    out[i] = (g.unsqueeze(-2) @ J).squeeze(-2).sum_to_size(x.shape)
        elif any(need[:3]):
            if torch.is_grad_enabled():   # double backward: from q, qd, qdd, differentiably
                state = _vjp_state(model, coords, q, qd, qdd)
            else:
                R, p, *rest = saved[n_in:]
                state = ((R, p, *rest[:2], _jet_from_tensors(model, qd, qdd, rest[2:])) if rest
                         else (R, p, qd, qdd, []))
            vjp = _state_vjp(model, coords, q, gravity, f_ext, grads[0], *state)
            for i, (x, v) in enumerate(zip((q, qd, qdd), vjp)):
                if need[i]:
                    out[i] = v.sum_to_size(x.shape)
        others = [gravity, f_ext, *params]
        wanted = [k for k in range(len(others)) if need[3 + k]]
        if wanted:
            def fn(*xs):
                o = list(others)
                for k, x in zip(wanted, xs):
                    o[k] = x
                return _outputs(_with_params(model, o[2:]), coords, wrenches, q, qd, qdd,
                                o[0], o[1])

            _, pullback = torch.func.vjp(fn, *(others[k] for k in wanted))
            for k, gk in zip(wanted, pullback(tuple(grads) if wrenches else grads[0])):
                out[3 + k] = gk
        return (None, None, None, *out)


def inverse_dynamics_ad(model: Model, q: Tensor, qd: Tensor | None = None,
                        qdd: Tensor | None = None, *, gravity=GRAVITY,
                        f_ext: Tensor | None = None, coords: str = "tangent",
                        return_wrenches: bool = False,
                        analytical_grad: bool = True):
    """Joint torques, differentiated by the analytical Jacobians (or plain autograd).

    Args:
        model, gravity, f_ext: as :func:`~torchcmtm.inverse_dynamics`.
        q: (*B, nq).  qd, qdd: (*B, nv); zeros if None.  With ``coords="tangent"`` they are
            the library's state (``qd = psi``, ``qdd = psidot``); with ``coords="q"`` they are
            the time derivatives of q (``qdot``, ``qddot``), converted by
            :func:`~torchcmtm.velocity_from_qdot`.
        return_wrenches: also return the joint wrenches ``f_joint (*B, L, 6)``.
        analytical_grad: backward by :class:`InverseDynamicsFunction` (applied where grad
            mode is on, an input or model parameter requires grad and no forward-mode AD is
            active; elsewhere the plain forward runs: forward mode (``jvp``, ``jacfwd``) and
            forward over reverse (``hessian``) differentiate it by plain autograd); False:
            plain autograd through the forward recursion everywhere.

    Returns:
        ``tau (*B, nv)``, or ``(tau, f_joint)``; the values of
        :func:`~torchcmtm.inverse_dynamics` and, for either choice of backward, the same
        gradients w.r.t. every tensor input (q, qd, qdd, gravity, f_ext, model parameters),
        where ``R_off`` is a rotation (see :class:`InverseDynamics`).
    """
    _check_coords(coords)
    check_flag("return_wrenches", return_wrenches)
    check_flag("analytical_grad", analytical_grad)
    q, qd, qdd = _broadcast_state(model, q, qd, qdd)
    gravity = _gravity_tensor(model, gravity)
    if not _function_applies(analytical_grad, model, q, qd, qdd, gravity, f_ext):
        return _outputs(model, coords, return_wrenches, q, qd, qdd, gravity, f_ext)
    _check_axis_constant(model)
    out = InverseDynamicsFunction.apply(model, coords, bool(return_wrenches), q, qd, qdd,
                                        gravity, f_ext, *(getattr(model, n) for n in PARAMS))
    return out if return_wrenches else out[0]


def _function_applies(analytical_grad: bool, model: Model, *inputs) -> bool:
    """Whether a layer's analytical-backward Function is applied: asked for, a reverse-mode
    backward may follow (inside ``torch.func.grad``, ``vjp`` and ``jacrev`` the inputs
    require grad) and no forward mode is active (the Functions have no jvp).  Otherwise the
    plain forward runs, with the Function's values, which ``torch.compile`` traces as one
    graph (dynamo does not trace the Function when no input requires grad) and forward mode
    (``jacfwd``, ``jvp``, ``hessian``) differentiates."""
    return analytical_grad and not forward_ad_active() and _needs_reverse_grad(model, *inputs)


def _check_axis_constant(model: Model) -> None:
    """The analytical backwards differentiate the model parameters of :data:`PARAMS`, not
    the joint axes: refuse axes that autograd would differentiate (their gradient would be
    dropped)."""
    if torch.is_grad_enabled() and model.axis.requires_grad:
        raise ValueError("model.axis requires grad, but the analytical backward does not "
                         "differentiate the joint axes; use analytical_grad=False")


# --- modules -----------------------------------------------------------------------------------


class InverseDynamics(nn.Module):
    """Inverse dynamics layer: ``forward(q, qd, qdd, f_ext)`` is :func:`inverse_dynamics_ad`.

    Args:
        model: a :class:`~torchcmtm.Model`, or a :class:`ModelModule` to share its tensors
            (e.g. learnable inertias) with other layers.
        gravity: (3,) or (*B, 3) world gravity, kept as the buffer ``gravity`` (an
            :class:`~torch.nn.Parameter`: as the learnable parameter ``gravity``); None for
            none.
        coords, analytical_grad, return_wrenches: as :func:`inverse_dynamics_ad`.

    ``forward`` returns ``tau (*B, nv)`` or ``(tau, f_joint (*B, L, 6))``.  Works under
    ``torch.func.vmap``, ``grad``, ``vjp``, ``jacrev`` (and ``functional_call``) with the
    analytical backward; forward mode (``jacfwd``, ``jvp``) and forward over reverse
    (``torch.func.hessian``) differentiate the plain forward (learnable parameters or not;
    around ``torch.compile`` with parameters that require grad only with dynamo's
    ``backend="eager"``: AOT autograd's compiled Function has no jvp).  The analytical
    backward assumes rotation ``R_off`` (a learnable one leaves SO(3) after a step, see
    :class:`ModelModule`; there its state gradients differ from autograd's:
    ``analytical_grad=False``, or parametrise the rotation); under double backward the
    derivative of the state gradients w.r.t. ``R_off`` is autograd's along SO(3) only
    (exact through a parametrisation such as ``so3_exp(w) @ R0``).  PyTorch's legacy
    batched gradients (``is_grads_batched=True``, ``autograd.functional.jacobian(...,
    vectorize=True)``) cannot run the analytical backward; use ``torch.func``.
    """

    def __init__(self, model: Model | ModelModule, *, gravity=GRAVITY, coords: str = "tangent",
                 analytical_grad: bool = True, return_wrenches: bool = False):
        super().__init__()
        self.robot = _robot(model)
        self.coords = _check_coords(coords)
        self.analytical_grad = check_flag("analytical_grad", analytical_grad)
        self.return_wrenches = check_flag("return_wrenches", return_wrenches)
        _register_gravity(self, gravity)

    def forward(self, q: Tensor, qd: Tensor | None = None, qdd: Tensor | None = None,
                f_ext: Tensor | None = None):
        """Torques ``tau (*B, nv)`` (and ``f_joint (*B, L, 6)`` with ``return_wrenches``) of
        q (*B, nq) and qd, qdd (*B, nv): psi, psidot, or with ``coords="q"`` the rates
        qdot, qddot; f_ext (*B, L, 6) local link wrenches or None
        (:func:`inverse_dynamics_ad`)."""
        model = _model_for(self.robot, self.gravity, q=q, qd=qd, qdd=qdd, f_ext=f_ext)
        return inverse_dynamics_ad(model, q, qd, qdd, gravity=self.gravity, f_ext=f_ext,
                                   coords=self.coords, return_wrenches=self.return_wrenches,
                                   analytical_grad=self.analytical_grad)

    def extra_repr(self) -> str:
        return (f"coords={self.coords!r}, analytical_grad={self.analytical_grad}, "
                f"return_wrenches={self.return_wrenches}")


class ForwardKinematics(nn.Module):
    """Forward kinematics layer (plain autograd; no custom backward).

    ``forward(q, qd=None, qdd=None)`` returns :func:`~torchcmtm.forward_kinematics`'s
    :class:`~torchcmtm.Kinematics` of all links, or, when ``frames`` (names of the model's
    frames) are given, their :class:`~torchcmtm.FrameMotion` (:func:`~torchcmtm.frame_motion`).
    :meth:`position` is the world position of those frames (or of the link origins), e.g.
    an end effector's: ``ForwardKinematics(model, ["tool"]).position(q)[..., 0, :]``.
    """

    def __init__(self, model: Model | ModelModule, frames: Sequence[str] | None = None):
        super().__init__()
        self.robot = _robot(model)
        self.frames = None if frames is None else frame_names(self.robot.model(), frames)

    def forward(self, q: Tensor, qd: Tensor | None = None, qdd: Tensor | None = None
                ) -> Kinematics | FrameMotion:
        """Kinematics of q (*B, nq), qd, qdd (*B, nv) (psi, psidot; zeros if None): of all
        links, or of the layer's frames."""
        model = _model_for(self.robot, None, q=q, qd=qd, qdd=qdd)
        kin = forward_kinematics(model, q, qd, qdd)
        return kin if self.frames is None else frame_motion(model, kin, self.frames)

    def position(self, q: Tensor) -> Tensor:
        """World positions (*B, F, 3) of the frames, or (*B, L, 3) of the link origins."""
        return self(q).p


class TorqueJacobian(nn.Module):
    """``d tau / d(q, qd, qdd)`` layer: :func:`~torchcmtm.torque_jacobian` as a module.

    ``forward(q, qd, qdd, f_ext)`` -> :class:`~torchcmtm.Jacobian`, each ``(*B, nv, nv)``
    (``(*B, n_rows, nv)`` with ``rows``).  The inputs follow :class:`InverseDynamics`:
    with ``coords="q"`` they are ``(q, qdot, qddot)`` and the result is the Jacobian of
    ``InverseDynamics(model, coords="q")``; with ``coords="tangent"`` they are
    ``(q, psi, psidot)`` and the derivatives are w.r.t. ``(d theta, d psi, d psidot)``
    (Pinocchio's ``computeRNEADerivatives``).  ``gravity`` is kept as in
    :class:`InverseDynamics`.
    """

    def __init__(self, model: Model | ModelModule, *, coords: str = "tangent",
                 rows: Sequence[int | str] | int | str | None = None, gravity=GRAVITY):
        super().__init__()
        self.robot = _robot(model)
        model = self.robot.model()
        self.coords = _check_coords(coords)
        self.rows = None if rows is None else \
            index_list("rows", rows, model.n_links, model.joint_index, "joints")
        _register_gravity(self, gravity)

    def forward(self, q: Tensor, qd: Tensor | None = None, qdd: Tensor | None = None,
                f_ext: Tensor | None = None) -> Jacobian:
        """The torque Jacobian (*B, n_rows, nv) blocks of q (*B, nq), qd, qdd (*B, nv) in
        the layer's coordinates (see the class doc); f_ext (*B, L, 6) or None."""
        model = _model_for(self.robot, self.gravity, q=q, qd=qd, qdd=qdd, f_ext=f_ext)
        if self.coords == "tangent":
            return torque_jacobian(model, q, qd, qdd, rows=self.rows, gravity=self.gravity,
                                   f_ext=f_ext)
        q, qd, qdd = _broadcast_state(model, q, qd, qdd)
        return _q_coords_jacobian(
            model, lambda psi, psid: torque_jacobian(model, q, psi, psid, rows=self.rows,
                                                     gravity=self.gravity, f_ext=f_ext),
            q, qd, qdd, self.gravity, f_ext)


__all__ = [
    "PARAMS",
    "ModelModule",
    "InverseDynamicsFunction",
    "inverse_dynamics_ad",
    "InverseDynamics",
    "ForwardKinematics",
    "TorqueJacobian",
]
