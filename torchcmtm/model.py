"""The kinematic tree as tensors, and its loaders (URDF, Pinocchio, programmatic builder).

A :class:`Model` is a tree of *links*; link i is the child of moving joint i (model order),
and its frame is the joint frame.  Its pose relative to its parent link is

    A_i^{p(i)} = A(p_off,i, R_off,i) exp([(K_i q_i) .])

(the fixed offset first, then the joint motion: docs/equations.md sec. 3.1; this is
Pinocchio's ``jointPlacement * jMi(q)``); for a free joint the motion is ``A(p, exp([r x]))``
of its position ``p`` and rotation vector ``r``, not an SE(3) exponential.  Fixed joints
are merged into their moving ancestor at load time; the merged link names stay available as
named frames.

Joint types and their coordinates (q layout equals v layout, ``nq == nv``):

=============  ====  =================================  ================================
type           nv    q                                  v (= psi, the tangent velocity)
=============  ====  =================================  ================================
revolute       1     angle                              angle rate
prismatic      1     displacement                       displacement rate
spherical      3     rotation vector (angle-axis)       local angular velocity
free           6     [position (3), rotation vector]    local twist [v; w] (Pinocchio)
=============  ====  =================================  ================================

Structure (parent indices, joint types, index tables) is plain integer data, built once per
structure, device and dtype and shared by the models that have it; parameters (offsets,
inertias) are tensors that may require grad and may carry leading batch dimensions
``(*Bm, L, ...)`` (many robots).
"""

from __future__ import annotations

import copy
import math
import os
import reprlib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from ._cache import SharedCache
from ._checks import (
    INERTIA_RTOL,
    as_index,
    as_real,
    caller_stacklevel,
    check_flag,
    check_floating,
    check_values,
    inertia_problem,
)
from ._indexing import select
from .spatial import (
    A_matrix,
    inertia_matrix,
    inertia_params,
    matrix_to_quat,
    quat_to_rotvec,
    rotvec_to_quat,
    skew,
)

_PARAM_DIMS = {"R_off": 3, "p_off": 2, "mass": 1, "com": 2, "inertia": 3, "armature": 1}


class JointType(IntEnum):
    """Moving joint types (fixed joints are merged at load time)."""

    REVOLUTE = 0
    PRISMATIC = 1
    SPHERICAL = 2
    FREE = 3


NV_OF = {JointType.REVOLUTE: 1, JointType.PRISMATIC: 1, JointType.SPHERICAL: 3, JointType.FREE: 6}
_TYPE_NAMES = {
    "revolute": JointType.REVOLUTE,
    "continuous": JointType.REVOLUTE,
    "prismatic": JointType.PRISMATIC,
    "spherical": JointType.SPHERICAL,
    "free": JointType.FREE,
    "floating": JointType.FREE,
}


@dataclass(frozen=True, eq=False)
class Frame:
    """A named frame rigidly attached to link ``link`` (-1: the world) at ``(R, p)``: its
    rotation ``R (3, 3)`` and origin ``p (3,)`` in the link frame (in the world frame for
    link -1), of the model's dtype and device.

    Compared by identity (its tensors have no single truth value)."""

    name: str
    link: int
    R: Tensor
    p: Tensor


def rpy_to_matrix(rpy: Sequence[float]) -> Tensor:
    """URDF roll-pitch-yaw to a float64 rotation matrix ``Rz(y) Ry(p) Rx(r)``."""
    r, p, y = (float(x) for x in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), \
        math.sin(y)
    return torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=torch.float64,
    )


# the tables of _build_structure_tables by (parents, joint types, device, dtype)
_STRUCTURES = SharedCache(256)


def _build_structure_tables(parents: tuple[int, ...], joint_types: tuple[JointType, ...],
                            device: torch.device, dtype: torch.dtype) -> dict:
    """The tables of :class:`Model` that depend on the structure alone (see its attributes);
    keys starting with "_" are the constant parts of ``K_dof`` and ``K_full``."""
    L, dev = len(parents), device
    nvs = [NV_OF[t] for t in joint_types]
    nv = sum(nvs)
    v_start = [sum(nvs[:i]) for i in range(L)]
    dof_link = [i for i, n in enumerate(nvs) for _ in range(n)]
    T: dict = {"nv": nv, "v_start": tuple(v_start), "link_nv": tuple(nvs),
               "dof_link_list": tuple(dof_link)}
    T["dof_link"] = dl = torch.tensor(dof_link, dtype=torch.long, device=dev)
    # K_dof = [axis; axis] * weights + units: weights pick the axis half of revolute (angular)
    # and prismatic (linear) DoFs; units are the spherical (angular) and free columns
    # built on the CPU whatever torch's default device (the tables then move to ``dev``)
    weights = torch.zeros(nv, 6, dtype=dtype, device="cpu")
    units = torch.zeros(nv, 6, dtype=dtype, device="cpu")
    for t, s in zip(joint_types, v_start):
        if t == JointType.REVOLUTE:
            weights[s, 3:] = 1
        elif t == JointType.PRISMATIC:
            weights[s, :3] = 1
        elif t == JointType.SPHERICAL:
            units[s:s + 3, 3:] = torch.eye(3, dtype=dtype, device="cpu")
        else:
            units[s:s + 6] = torch.eye(6, dtype=dtype, device="cpu")
    T["_K_weights"], T["_K_units"] = weights.to(dev), units.to(dev)
    # (L, 1, nv): 1 where DoF d belongs to link l
    onehot = torch.zeros(L, 1, nv, dtype=dtype, device="cpu")
    onehot[dof_link, 0, range(nv)] = 1
    T["_dof_onehot"] = onehot.to(dev)
    # tree levels: depth of each link; level order = links sorted by (depth, index)
    depth = []
    for par in parents:
        depth.append(0 if par < 0 else depth[par] + 1)
    T["depth"] = tuple(depth)
    order = sorted(range(L), key=lambda i: (depth[i], i))
    pos = {link: k for k, link in enumerate(order)}
    T["level_order"] = torch.tensor(order, dtype=torch.long, device=dev)
    T["level_order_inv"] = torch.tensor([pos[i] for i in range(L)], dtype=torch.long,
                                        device=dev)
    T["level_order_is_identity"] = order == list(range(L))
    # per level: its span in level order, and in model order its links and their parents'
    # positions in the previous level / indices (None at the roots)
    levels, level_parent, level_links, level_link_parents = [], [], [], []
    start = 0
    for d in range(max(depth) + 1):
        links = [i for i in order if depth[i] == d]
        end = start + len(links)
        levels.append((start, end))
        level_links.append(torch.tensor(links, dtype=torch.long, device=dev))
        if d == 0:
            level_parent.append(None)
            level_link_parents.append(None)
        else:
            prev_start = levels[d - 1][0]
            level_parent.append(torch.tensor([pos[parents[i]] - prev_start for i in links],
                                             dtype=torch.long, device=dev))
            level_link_parents.append(torch.tensor([parents[i] for i in links],
                                                   dtype=torch.long, device=dev))
        start = end
    T["levels"], T["level_parent"] = tuple(levels), tuple(level_parent)
    T["level_links"], T["level_link_parents"] = tuple(level_links), tuple(level_link_parents)
    # ancestor table: anc[j][k] = k in P^(j) = {j and its ancestors} (eq. 33); the Python
    # tables serve code that torch.compile traces (no tensor data read there)
    anc = [[False] * L for _ in range(L)]
    for j in range(L):
        k = j
        while k >= 0:
            anc[j][k] = True
            k = parents[k]
    T["ancestor_table"] = tuple(tuple(row) for row in anc)
    T["ancestors"] = ancestors = torch.tensor(anc, dtype=torch.bool, device=dev)
    T["anc_dof"] = anc_dof = ancestors[dl][:, dl]                   # link(c) in P^(link(r))
    T["desc_dof"] = desc_dof = ancestors.T[dl][:, dl] & ~anc_dof    # link(c) strict descendant
    # every DoF pair related (from the Python table: no tensor read, no graph break)
    T["is_chain"] = all(anc[j][k] or anc[k][j] for j in dof_link for k in dof_link)
    # per link and Jacobian column [theta | psi | psidot], (L, 3 nv): link(c) in P^(j), and
    # link(c) a strict descendant of j; per DoF row (nv, 3 nv), desc as 0/1 weights
    T["link_anc_cols"] = link_anc = ancestors[:, dl].repeat(1, 3)
    T["link_desc_cols"] = (ancestors.T & ~ancestors)[:, dl].repeat(1, 3)
    T["anc_cols"] = link_anc[dl]
    T["desc_cols"] = desc_dof.repeat(1, 3).to(dtype)
    # joint-type groups for vectorised joint transforms
    type_links, type_dofs = {}, {}
    for t in JointType:
        links = [i for i, tt in enumerate(joint_types) if tt == t]
        if links:
            type_links[t] = torch.tensor(links, dtype=torch.long, device=dev)
            type_dofs[t] = torch.tensor([[v_start[i] + k for k in range(NV_OF[t])]
                                         for i in links], dtype=torch.long, device=dev)
    T["type_links"], T["type_dofs"] = type_links, type_dofs
    # the joints with rotation-vector coordinates, one group per type (spherical, free):
    # (type, dofs (n, nv_t)), the groups of the jet map and the manifold retraction
    T["rotvec_groups"] = tuple((t, type_dofs[t]) for t in (JointType.SPHERICAL, JointType.FREE)
                               if t in type_dofs)
    perm = torch.cat(list(type_links.values()))
    T["type_order_inv"] = torch.empty_like(perm)
    T["type_order_inv"][perm] = torch.arange(L, device=dev)
    return T


class Model:
    """Kinematic tree with its parameters and precomputed index tables.

    Build one with :meth:`from_urdf`, :meth:`from_pinocchio` or :class:`ModelBuilder`.

    Attributes (L links = moving joints, nv DoFs):
        joint_names, link_names: names in model order (tuple of str).
        parents: parent link of each link, -1 for a root (tuple of int, ``parents[i] < i``).
        joint_types: :class:`JointType` of each link's joint.
        axis: (L, 3) unit axis of revolute/prismatic joints (zero for the others).
            ``K_dof`` and ``K_full`` are computed from it at construction: to change the
            axes, build a new model (:meth:`rebuilt` of a copy, :class:`ModelBuilder`)
            rather than assigning to ``axis``.
        R_off (*Bm, L, 3, 3), p_off (*Bm, L, 3): fixed joint placements in the parent frame.
        mass (*Bm, L), com (*Bm, L, 3), inertia (*Bm, L, 3, 3): link inertia, the inertia
            tensor about the centre of mass in link axes (its symmetric part is used,
            :meth:`inertia_symmetric`).
        armature (*Bm, nv): rotor inertia of each DoF (Pinocchio's ``armature``, zeros by
            default): ``tau += armature * psidot`` and ``M += diag(armature)``, in the
            inverse and forward dynamics, their Jacobians and the kinetic energy; not in the
            rigid-body regressors, joint wrenches or centroidal quantities.  Set it with
            :meth:`replace` (``model.replace(armature=...)``).
        frames: dict name -> :class:`Frame`.
        q_lower, q_upper, v_limit, tau_limit: (nv,) limits (+-inf where unknown).
        nq, nv: sizes of q and v (equal here).
        v_start: first DoF index of each link; dof_link (nv,): link of each DoF.
        K_dof (nv, 6): the column of K_i (eq. 35) of each DoF in its link frame.

    The other index tables (levels, ancestors, type groups, ...) are shared by the models of
    one structure, device and dtype (:func:`_build_structure_tables`): read-only.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        link_names: Sequence[str],
        parents: Sequence[int],
        joint_types: Sequence[JointType],
        axis: Tensor,
        R_off: Tensor,
        p_off: Tensor,
        mass: Tensor,
        com: Tensor,
        inertia: Tensor,
        frames: dict[str, Frame] | None = None,
        q_lower: Tensor | None = None,
        q_upper: Tensor | None = None,
        v_limit: Tensor | None = None,
        tau_limit: Tensor | None = None,
        continuous: Sequence[bool] | None = None,
        name: str = "robot",
        armature: Tensor | None = None,
    ):
        L = len(parents)
        if L == 0:
            raise ValueError("Model: a model needs at least one moving joint")
        if not (len(joint_names) == len(link_names) == len(joint_types) == L):
            raise ValueError("Model: joint_names, link_names, joint_types and parents differ "
                             "in length")
        for i, par in enumerate(parents):
            if not -1 <= par < i:
                raise ValueError(f"Model: parents[{i}] = {par}; each parent must come before "
                                 "its child (-1 for a root)")
        _check_tensors(L, axis=(axis, (3,)), R_off=(R_off, (3, 3)), p_off=(p_off, (3,)),
                       mass=(mass, ()), com=(com, (3,)), inertia=(inertia, (3, 3)))
        if axis.ndim != 2:
            raise ValueError(f"Model: axis must have shape (L, 3) = ({L}, 3) (the joint screws "
                             f"are built from it: no parameter batch), got {tuple(axis.shape)}")
        self.name = name
        self.joint_names = tuple(joint_names)
        self.link_names = tuple(link_names)
        self.parents = tuple(int(x) for x in parents)
        self.joint_types = tuple(JointType(t) for t in joint_types)
        if continuous is not None and len(continuous) != L:
            raise ValueError(f"Model: continuous has {len(continuous)} entries for {L} links")
        self.continuous = tuple(bool(c) for c in (continuous or [False] * L))
        self.axis = axis
        self.R_off, self.p_off = R_off, p_off
        self.mass, self.com, self.inertia = mass, com, inertia
        self.frames = dict(frames or {})
        self.n_links = L
        self._build_tables()                                # nv, v_start, link_nv, ...
        self.nq = self.nv

        for key, limit in (("q_lower", q_lower), ("q_upper", q_upper), ("v_limit", v_limit),
                           ("tau_limit", tau_limit)):
            if limit is not None and (not isinstance(limit, Tensor)
                                      or tuple(limit.shape) != (self.nv,)):
                got = tuple(limit.shape) if isinstance(limit, Tensor) else type(limit).__name__
                raise ValueError(f"Model: {key} must be a tensor of shape (nv,) = ({self.nv},), "
                                 f"got {got}")

        def unbounded(sign: float) -> Tensor:          # one tensor per limit: none aliases
            return torch.full((self.nv,), sign * math.inf, dtype=axis.dtype, device=axis.device)

        if armature is not None and (not isinstance(armature, Tensor) or armature.ndim < 1
                                     or armature.shape[-1] != self.nv):
            got = tuple(armature.shape) if isinstance(armature, Tensor) else \
                type(armature).__name__
            raise ValueError(f"Model: armature must be a tensor of shape (*Bm, nv) = "
                             f"(*Bm, {self.nv}), got {got}")
        for key, x in (("q_lower", q_lower), ("q_upper", q_upper), ("v_limit", v_limit),
                       ("tau_limit", tau_limit), ("armature", armature)):
            if x is not None and (x.dtype != axis.dtype or x.device != axis.device):
                raise TypeError(f"Model: {key} must have axis' dtype {axis.dtype} and device "
                                f"{axis.device}, got {x.dtype} on {x.device}")
        self.armature = torch.zeros(self.nv, dtype=axis.dtype, device=axis.device) \
            if armature is None else armature
        self.q_lower = unbounded(-1.0) if q_lower is None else q_lower
        self.q_upper = unbounded(1.0) if q_upper is None else q_upper
        self.v_limit = unbounded(1.0) if v_limit is None else v_limit
        self.tau_limit = unbounded(1.0) if tau_limit is None else tau_limit

    # --- derived integer tables ---------------------------------------------------------

    def _build_tables(self) -> None:
        """The index tables of the structure and the joint screws ``K_dof``, ``K_full`` from
        ``axis``.  The tables are cached (:class:`~torchcmtm._cache.SharedCache`): every
        Model of one structure, device and dtype shares them, so a layer's rebuild of its
        Model in every forward costs no table construction, nor, on a GPU, host-to-device
        copies."""
        key = (self.parents, self.joint_types, self.axis.device, self.axis.dtype)
        tables = _STRUCTURES.get(key, lambda: _build_structure_tables(*key))
        vars(self).update({k: v for k, v in tables.items() if not k.startswith("_")})
        # K_dof (nv, 6): [axis; 0] (prismatic) or [0; axis] (revolute) of the DoF's link, plus
        # the unit columns of the spherical and free joints (exact: products with 0/1 weights)
        axes = self.axis.index_select(0, self.dof_link).repeat(1, 2)
        self.K_dof = axes * tables["_K_weights"] + tables["_K_units"]
        # K_full (L*6, nv): the block matrix diag(K_i), so v_rel = (K_full @ psi).view(L, 6)
        self.K_full = (tables["_dof_onehot"] * self.K_dof.T).reshape(self.n_links * 6, self.nv)

    # --- conveniences -------------------------------------------------------------------

    @property
    def dtype(self) -> torch.dtype:
        return self.axis.dtype

    @property
    def device(self) -> torch.device:
        return self.axis.device

    @property
    def n_levels(self) -> int:
        return len(self.levels)

    @property
    def has_free_root(self) -> bool:
        return JointType.FREE in self.joint_types

    @property
    def param_batch(self) -> torch.Size:
        """``*Bm``: the leading batch dims of the parameters, broadcast together (each
        parameter may carry its own, see the module docstring)."""
        return torch.broadcast_shapes(*(t.shape[:t.dim() - _PARAM_DIMS[n]]
                                        for n, t in self.parameters().items()))

    def inertia_symmetric(self) -> Tensor:
        """``(inertia + inertia^T) / 2`` (*Bm, L, 3, 3): the part of ``inertia`` that every
        computation uses, so a non-symmetric ``inertia`` (set by hand or by a
        parametrisation) acts as its symmetric part and gradients with respect to
        ``inertia`` are symmetric: optimiser steps from a symmetric inertia keep it
        symmetric, though not positive definite or within the triangle inequality (project
        or parametrise for those).  Exact for a symmetric ``inertia``."""
        return 0.5 * (self.inertia + self.inertia.mT)

    def M(self) -> Tensor:
        """Spatial inertia of every link (eq. 11), (*Bm, L, 6, 6), local frames."""
        return inertia_matrix(self.mass, self.com, self.inertia_symmetric())

    def inertia_params(self) -> tuple[Tensor, Tensor, Tensor]:
        """Link inertias about the link origins, ``(m, m c, Ibar)`` (*Bm, L, ...), local
        (of :meth:`inertia_symmetric`)."""
        m, h, Ibar = inertia_params(self.mass, self.com, self.inertia_symmetric())
        if not torch.compiler.is_compiling():
            return m, h, Ibar
        # under torch.compile one packed tensor: computed once per call, not inside every
        # per-sample entry that reads it
        batch = torch.broadcast_shapes(m.shape, h.shape[:-1], Ibar.shape[:-2])
        x = torch.cat((m.expand(batch)[..., None], h.expand(batch + (3,)),
                       Ibar.expand(batch + (3, 3)).flatten(-2)), dim=-1)
        return x[..., 0], x[..., 1:4], x[..., 4:].unflatten(-1, (3, 3))

    def per_dof(self, x: Tensor, dim: int) -> Tensor:
        """Per-link values ``x`` (size L along ``dim``) taken at each DoF's link (size nv):
        ``x.index_select(dim, dof_link)``, or ``x`` itself (not a copy) when every link has
        one DoF, so that ``dof_link`` is the identity."""
        return x if self.nv == self.n_links else select(x, dim, self.dof_link)

    def link_sums(self, x: Tensor, dim: int) -> Tensor:
        """Per-DoF values ``x`` (size nv along ``dim``) summed over each link's DoFs (size L),
        the adjoint of :meth:`per_dof`; ``x`` itself when every link has one DoF.  Under
        ``torch.compile`` one sum over each link's DoF slice (they are contiguous): inductor
        writes the ``index_add`` as atomic adds."""
        if self.nv == self.n_links:
            return x
        if torch.compiler.is_compiling():
            return torch.stack([x.narrow(dim, s, n).sum(dim)
                                for s, n in zip(self.v_start, self.link_nv)], dim)
        shape = list(x.shape)
        shape[dim] = self.n_links
        return x.new_zeros(shape).index_add(dim, self.dof_link, x)

    def joint_index(self, name: str) -> int:
        """Index (model order) of the moving joint ``name``."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            if name in self.link_names:
                hint = (f" ({name!r} is the link of joint "
                        f"{self.joint_names[self.link_names.index(name)]!r})")
            else:
                hint = self._frame_hint(name)
            raise KeyError(f"joint name {name!r} is not a moving joint of {self.name!r}; "
                           f"known: {list(self.joint_names)}{hint}") from None

    def link_index(self, name: str) -> int:
        """Index of the link named ``name`` (a moving joint's child link or joint name)."""
        if name in self.link_names:
            return self.link_names.index(name)
        if name in self.joint_names:
            return self.joint_names.index(name)
        raise KeyError(f"{name!r} is not a link or moving-joint name of {self.name!r}; links: "
                       f"{list(self.link_names)}{self._frame_hint(name)}")

    def _frame_hint(self, name: str) -> str:
        """For a lookup error: where the frame ``name`` is, if the model has one."""
        if not isinstance(name, str) or name not in self.frames:
            return ""
        link = self.frames[name].link
        on = "the world" if link < 0 else f"link {self.link_names[link]!r}"
        return f" ({name!r} is a frame on {on}: see frame_motion)"

    def joint_dofs(self, joint: int | str) -> range:
        """Range of v (and q) indices of one joint: its name or its index in model order
        (an integer; negative ones count from the end)."""
        i = self.joint_index(joint) if isinstance(joint, str) else \
            as_index("joint", joint, self.n_links, "joints")
        return range(self.v_start[i], self.v_start[i] + self.link_nv[i])

    def parameters(self) -> dict[str, Tensor]:
        """The differentiable parameters (offsets, inertias, rotor inertias) by name."""
        return {"R_off": self.R_off, "p_off": self.p_off, "mass": self.mass, "com": self.com,
                "inertia": self.inertia, "armature": self.armature}

    def replace(self, **params: Tensor) -> Model:
        """A copy with some parameters replaced (e.g. batched masses, tensors with grad)."""
        unknown = set(params) - set(self.parameters())
        if unknown:
            raise KeyError(f"Model.replace: unknown parameters {sorted(unknown)}; "
                           f"expected some of {sorted(self.parameters())}")
        for name, t in params.items():
            k = _PARAM_DIMS[name]
            trailing = tuple(getattr(self, name).shape[-k:])
            dtype, device = self.dtype, self.device
            if not isinstance(t, Tensor) or t.dim() < k or tuple(t.shape[-k:]) != trailing \
                    or t.dtype != dtype or t.device != device:
                got = (f"{tuple(t.shape)} {t.dtype} on {t.device}" if isinstance(t, Tensor)
                       else type(t).__name__)
                raise ValueError(f"Model.replace: {name} must be a {dtype} tensor on {device} "
                                 f"of shape (*Bm, {', '.join(map(str, trailing))}), got {got}")
        # the structure tables depend on names, parents, types and axes only: share them
        new = copy.copy(self)
        new.__dict__.update(params)
        new.frames = dict(self.frames)
        try:
            _ = new.param_batch
        except RuntimeError:
            shapes = {n: tuple(t.shape[:t.dim() - _PARAM_DIMS[n]])
                      for n, t in new.parameters().items()}
            raise ValueError(f"Model.replace: the parameters' batch shapes do not broadcast: "
                             f"{shapes}") from None
        return new

    def rebuilt(self, **params: Tensor) -> Model:
        """Like :meth:`replace`, but rebuilds the index tables from this model's tensors.

        Needed where the model's tensors were wrapped by a ``torch.func`` transform and the
        model is then used below that transform (inside an ``autograd.Function``).
        """
        self.replace(**params)  # validates
        return self._remake(lambda name, t: params.get(name, t))

    def to(self, *args, dtype: torch.dtype | None = None, device=None) -> Model:
        """A new model with every tensor in ``dtype`` (a floating torch.dtype) and on
        ``device`` (a torch.device, a device string such as ``"cuda:0"`` or a CUDA index);
        as :meth:`torch.Tensor.to`, the two may also be given positionally, in either order
        (``model.to("cuda")``, ``model.to(torch.float32)``), and tensors already there are
        shared, not copied."""
        for arg in args:
            if arg is None:
                continue
            if isinstance(arg, torch.dtype) and dtype is None:
                dtype = arg
            elif not isinstance(arg, torch.dtype) and device is None:
                device = arg
            else:
                raise TypeError(f"Model.to: takes one dtype and one device at most, got "
                                f"{reprlib.repr(args)} (dtype={dtype!r}, device={device!r})")
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"Model.to: dtype must be a floating point torch.dtype (e.g. "
                            f"torch.float32), got {reprlib.repr(dtype)}")
        if device is not None:
            if isinstance(device, bool) or not isinstance(device, (str, int, torch.device)):
                raise TypeError(f"Model.to: device must be a torch.device, a device string or "
                                f"a device index, got {type(device).__name__}")
            try:
                device = torch.device(device)
            except (RuntimeError, ValueError) as e:
                raise ValueError(f"Model.to: device {device!r} is not a valid device: {e}"
                                 ) from None
        return self._remake(lambda name, t: t.to(dtype=dtype, device=device))

    def _remake(self, fn) -> Model:
        frames = {n: Frame(f.name, f.link, fn("frame", f.R), fn("frame", f.p))
                  for n, f in ((n, check_frame(self, n)) for n in self.frames)}
        return Model(
            self.joint_names, self.link_names, self.parents, self.joint_types,
            fn("axis", self.axis), fn("R_off", self.R_off), fn("p_off", self.p_off),
            fn("mass", self.mass), fn("com", self.com), fn("inertia", self.inertia), frames,
            fn("limit", self.q_lower), fn("limit", self.q_upper), fn("limit", self.v_limit),
            fn("limit", self.tau_limit), self.continuous, self.name,
            fn("armature", self.armature))

    def __repr__(self) -> str:
        types = ",".join(t.name[0] for t in self.joint_types)
        return (f"Model({self.name!r}, links={self.n_links}, nv={self.nv}, "
                f"levels={self.n_levels}, types=[{types}], dtype={self.dtype})")

    # --- Pinocchio configuration interop ------------------------------------------------

    def _nq_pinocchio(self) -> int:
        """Size of Pinocchio's configuration: 4 per spherical joint, 7 per free joint, 2 per
        continuous joint, 1 per other joint."""
        return sum(4 if t == JointType.SPHERICAL else 7 if t == JointType.FREE else
                   2 if c else 1 for t, c in zip(self.joint_types, self.continuous))

    def q_to_pinocchio(self, q: Tensor) -> Tensor:
        """Our q (*, nq) to Pinocchio's configuration (*, pin_model.nq).

        Spherical and free joints use quaternions ``(x, y, z, w)`` there; continuous joints
        (Pinocchio's unbounded revolute) use ``(cos q, sin q)``.
        """
        check_floating("q", q, f"(*, {self.nq})", self.nq)
        check_values("q", q)
        parts = []
        for i, t in enumerate(self.joint_types):
            qi = q[..., self.v_start[i]:self.v_start[i] + self.link_nv[i]]
            if t == JointType.SPHERICAL:
                parts.append(rotvec_to_quat(qi))
            elif t == JointType.FREE:
                parts += [qi[..., :3], rotvec_to_quat(qi[..., 3:])]
            elif self.continuous[i]:
                parts += [torch.cos(qi), torch.sin(qi)]
            else:
                parts.append(qi)
        return torch.cat(parts, dim=-1)

    def q_from_pinocchio(self, q_pin: Tensor) -> Tensor:
        """Pinocchio's configuration (*, pin_model.nq) to our q (*, nq)."""
        n_pin = self._nq_pinocchio()
        check_floating("q_pin", q_pin, f"(*, {n_pin})", n_pin)
        check_values("q_pin", q_pin)
        parts, k = [], 0
        for i, t in enumerate(self.joint_types):
            if t == JointType.SPHERICAL:
                parts.append(quat_to_rotvec(q_pin[..., k:k + 4]))
                k += 4
            elif t == JointType.FREE:
                parts += [q_pin[..., k:k + 3], quat_to_rotvec(q_pin[..., k + 3:k + 7])]
                k += 7
            elif self.continuous[i]:
                parts.append(torch.atan2(q_pin[..., k + 1:k + 2], q_pin[..., k:k + 1]))
                k += 2
            else:
                parts.append(q_pin[..., k:k + 1])
                k += 1
        return torch.cat(parts, dim=-1)

    # --- loaders ------------------------------------------------------------------------

    @classmethod
    def from_urdf(cls, source: str | bytes | os.PathLike, *, floating_base: bool = False,
                  mimic: str = "independent", check_inertia: bool = True) -> Model:
        """Load a URDF file path or XML document (str or bytes; float64).

        The file is read with a hardened XML parser and pytorch-kinematics' URDF object
        model (:func:`torchcmtm.urdf.read_urdf`); offsets and inertias are the file's own
        numbers in float64.  ``continuous`` joints are revolute; a joint without ``<axis>``
        turns about +X.  Revolute and prismatic joints need a ``<limit>`` (as the URDF
        specification and Pinocchio require); its velocity and effort are kept as written,
        0 included (Pinocchio's ``velocityLimit``, ``effortLimit``), and joints without one
        are unbounded (+inf).  Fixed joints are merged; each merged link stays a named frame.
        With ``floating_base=True`` the root link gets a free joint named ``root_joint``.
        ``mimic`` and ``check_inertia`` are passed to :func:`~torchcmtm.urdf.read_urdf`
        (by default mimic joints stay independent, as in Pinocchio, with a warning).
        """
        from .urdf import read_urdf

        _check_bool("from_urdf", "floating_base", floating_base)
        _check_bool("from_urdf", "check_inertia", check_inertia)
        tree = read_urdf(source, mimic=mimic, check_inertia=check_inertia)
        # read_urdf checked every inertia (or, with check_inertia=False, warned about the
        # inconsistent ones); the builder's rotated copy of the same check is not repeated
        b = ModelBuilder(name=tree.name, check_inertia=False)

        def inertia_of(link_name):
            lk = tree.links[link_name]
            Rc = rpy_to_matrix(lk.com_rpy)
            ixx, ixy, ixz, iyy, iyz, izz = lk.inertia
            Ic = torch.tensor([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]],
                              dtype=torch.float64)
            return dict(mass=lk.mass, com=lk.com_xyz, inertia=Rc @ Ic @ Rc.T)

        b.add_root(tree.root, floating=floating_base, **inertia_of(tree.root))
        for j in tree.joints:
            lim = {}
            if j.type in ("revolute", "prismatic"):
                lim = dict(lower=j.lower, upper=j.upper)
            b.add_joint(j.name, j.parent, j.child, j.type, axis=j.axis, p=j.xyz,
                        R=rpy_to_matrix(j.rpy), velocity_limit=j.velocity,
                        effort_limit=j.effort, **lim, **inertia_of(j.child))
        return b.build()

    @classmethod
    def from_pinocchio(cls, pin_model, *, check_inertia: bool = True) -> Model:
        """Convert a ``pinocchio.Model`` (float64).

        Supported joints: revolute about X/Y/Z, unaligned and unbounded (continuous)
        revolute, prismatic (aligned or unaligned), spherical (quaternion there, angle-axis
        here) and free-flyer.  Joint names are ``pin_model.names[1:]``; link names are the
        BODY frames attached to each joint where Pinocchio has them; every other BODY,
        FIXED_JOINT and OP_FRAME frame becomes a named frame.

        ``pin_model.armature`` becomes :attr:`armature`.  ``pin_model.gravity`` is not part
        of a :class:`Model` (the functions take ``gravity=``): a non-default one raises a
        :class:`UserWarning` that says so.

        Pinocchio accepts any inertia; here, as in :class:`ModelBuilder`, a negative mass
        raises ValueError and so (unless ``check_inertia=False``) does an inertia that is not
        positive semi-definite or violates the triangle inequality.
        """
        import numpy as np
        import pinocchio as pin

        if not isinstance(pin_model, pin.Model):
            raise TypeError(f"from_pinocchio: pin_model must be a pinocchio.Model, got "
                            f"{type(pin_model).__name__}")
        _check_bool("from_pinocchio", "check_inertia", check_inertia)
        names, parents, types, axes, Rs, ps, masses, coms, inertias, cont = ([] for _ in
                                                                             range(10))
        lower, upper, vlim, tlim = [], [], [], []
        neutral = pin.neutral(pin_model)

        def subspace(i):
            """Motion subspace [lin; ang] of a 1-DoF joint at its neutral configuration."""
            jm = pin_model.joints[i]
            jd = jm.createData()
            jm.calc(jd, neutral)
            return np.array(jd.S).ravel()

        for i in range(1, pin_model.njoints):
            jm = pin_model.joints[i]
            short = jm.shortname()
            axis = np.zeros(3)
            is_cont = False
            if short.startswith("JointModelRUB"):
                t, is_cont = JointType.REVOLUTE, True
                axis["XYZ".index(short[-1])] = 1.0
            elif short in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                t = JointType.REVOLUTE
                axis["XYZ".index(short[-1])] = 1.0
            elif short == "JointModelRevoluteUnaligned":
                t, axis = JointType.REVOLUTE, subspace(i)[3:]
            elif short == "JointModelRevoluteUnboundedUnaligned":
                t, axis, is_cont = JointType.REVOLUTE, subspace(i)[3:], True
            elif short in ("JointModelPX", "JointModelPY", "JointModelPZ"):
                t = JointType.PRISMATIC
                axis["XYZ".index(short[-1])] = 1.0
            elif short == "JointModelPrismaticUnaligned":
                t, axis = JointType.PRISMATIC, subspace(i)[:3]
            elif short == "JointModelSpherical":
                t = JointType.SPHERICAL
            elif short == "JointModelFreeFlyer":
                t = JointType.FREE
            else:
                raise ValueError(f"from_pinocchio: joint {pin_model.names[i]!r} has type "
                                 f"{short}, which is not supported (revolute, prismatic, "
                                 "spherical, free-flyer)")
            names.append(pin_model.names[i])
            parents.append(pin_model.parents[i] - 1)
            types.append(t)
            axes.append(axis)
            cont.append(is_cont)
            M = pin_model.jointPlacements[i]
            Rs.append(np.array(M.rotation))
            ps.append(np.array(M.translation))
            Y = pin_model.inertias[i]
            _check_pinocchio_inertia(pin_model.names[i], Y, check_inertia)
            masses.append(Y.mass)
            coms.append(np.array(Y.lever))
            inertias.append(np.array(Y.inertia))
            iq, iv, nv = pin_model.idx_qs[i], pin_model.idx_vs[i], jm.nv
            if t in (JointType.REVOLUTE, JointType.PRISMATIC) and not is_cont:
                lower.append(pin_model.lowerPositionLimit[iq])
                upper.append(pin_model.upperPositionLimit[iq])
            else:
                lower += [-math.inf] * nv
                upper += [math.inf] * nv
            vlim += list(pin_model.velocityLimit[iv:iv + nv])
            tlim += list(pin_model.effortLimit[iv:iv + nv])
        link_names = list(names)
        frames = {}
        for f in pin_model.frames:
            if f.name == "universe" or f.parentJoint < 0:
                continue
            link = f.parentJoint - 1
            placement = f.placement
            is_body_of_joint = (
                f.type == pin.FrameType.BODY and link >= 0
                and np.allclose(placement.homogeneous, np.eye(4))
                and link_names[link] == names[link]
            )
            if is_body_of_joint:
                link_names[link] = f.name
            if f.type in (pin.FrameType.BODY, pin.FrameType.FIXED_JOINT, pin.FrameType.OP_FRAME):
                frames[f.name] = Frame(f.name, link,
                                       torch.tensor(np.array(placement.rotation)),
                                       torch.tensor(np.array(placement.translation)))

        def t64(x):
            return torch.tensor(np.array(x, dtype=np.float64))

        def lim(x):
            x = np.array(x, dtype=np.float64)
            huge = np.abs(x) > 1e300  # Pinocchio's "no limit"
            x[huge] = np.copysign(np.inf, x[huge])
            return torch.tensor(x)

        gravity = np.array(pin_model.gravity.vector, dtype=np.float64)
        if not np.array_equal(gravity, [0.0, 0.0, -9.81, 0.0, 0.0, 0.0]):
            warnings.warn(f"from_pinocchio: pin_model.gravity {gravity.tolist()} is not part "
                          "of a Model, whose functions take gravity= (default (0, 0, -9.81))",
                          UserWarning, stacklevel=caller_stacklevel())
        return cls(names, link_names, parents, types, t64(axes), t64(Rs), t64(ps),
                   t64(masses), t64(coms), t64(inertias), frames, lim(lower), lim(upper),
                   lim(vlim), lim(tlim), cont, name=pin_model.name or "robot",
                   armature=t64(pin_model.armature))


# --- argument checks of the builder (it runs once per model: values may be read) -------------


def _check_str(where: str, arg: str, x) -> None:
    if not isinstance(x, str):
        raise TypeError(f"{where}: {arg} must be a str, got {type(x).__name__}")


def _check_tensors(L: int, **tensors: tuple) -> None:
    """The Model constructor's per-link tensors, ``name=(x, trailing shape)``: each a
    floating tensor of shape ``(*Bm, L, *trailing)``, of ``axis``' dtype and device (shapes
    only, no data is read)."""
    like = tensors["axis"][0]
    for name, (x, trailing) in tensors.items():
        if not isinstance(x, Tensor) or not x.is_floating_point():
            got = f"a {x.dtype} tensor" if isinstance(x, Tensor) else type(x).__name__
            raise TypeError(f"Model: {name} must be a floating tensor, got {got}")
        shape = (L, *trailing)
        if tuple(x.shape[x.ndim - len(shape):]) != shape or x.ndim < len(shape):
            raise ValueError(f"Model: {name} must have shape (*Bm, L{', ' if trailing else ''}"
                             f"{', '.join(map(str, trailing))}) = (*Bm, "
                             f"{', '.join(map(str, shape))}), got {tuple(x.shape)}")
        if x.dtype != like.dtype or x.device != like.device:
            raise TypeError(f"Model: {name} must have axis' dtype {like.dtype} and device "
                            f"{like.device}, got {x.dtype} on {x.device}")


def check_frame(model: Model, key: str) -> Frame:
    """The frame ``model.frames[key]``, checked: a :class:`Frame` named ``key`` on a link of
    the model (or -1, the world) with ``R (3, 3)`` and ``p (3,)`` of the model's dtype and
    device (the frames dict can be changed after construction)."""
    f = model.frames[key]
    where = f"model.frames[{key!r}]"
    if not isinstance(f, Frame):
        raise TypeError(f"{where} must be a torchcmtm.Frame, got {type(f).__name__}")
    if f.name != key:
        raise ValueError(f"{where} is named {f.name!r}: a frame's key must be its name")
    if isinstance(f.link, bool) or not isinstance(f.link, int) \
            or not -1 <= f.link < model.n_links:
        raise ValueError(f"{where}: link must be a link index in [-1, {model.n_links}) (-1: the "
                         f"world), got {f.link!r}")
    for arg, x, shape in (("R", f.R, (3, 3)), ("p", f.p, (3,))):
        if not isinstance(x, Tensor) or tuple(x.shape) != shape:
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{where}: {arg} must be a tensor of shape {shape}, got {got}")
        if x.dtype != model.dtype or x.device != model.device:
            raise TypeError(f"{where}: {arg} must have the model's dtype {model.dtype} and "
                            f"device {model.device}, got {x.dtype} on {x.device}")
    return f


def _check_bool(where: str, arg: str, x) -> None:
    check_flag(f"{where}: {arg}", x)


def _check_pinocchio_inertia(joint: str, Y, check_inertia: bool) -> None:
    """ValueError for a ``pinocchio.Inertia`` ``Y`` of joint ``joint`` that
    :class:`ModelBuilder` would refuse: a negative mass, or (with ``check_inertia``) an
    inertia about the COM that :func:`~torchcmtm._checks.inertia_problem` finds
    inconsistent."""
    where = f"from_pinocchio: joint {joint!r}"
    if not Y.mass >= 0:
        raise ValueError(f"{where}: mass must be >= 0, got {Y.mass}")
    problem = inertia_problem(Y.inertia) if check_inertia else None
    if problem is not None:
        raise ValueError(f"{where}: inertia is not physically consistent: {problem}; "
                         "pass check_inertia=False to accept it")


def _array(where: str, arg: str, x, shape: tuple[int, ...]) -> Tensor:
    """``x`` (a sequence, NumPy array or tensor of real numbers) as a new float64 tensor of
    ``shape`` with finite entries."""
    what = "3 numbers" if shape == (3,) else "a 3x3 matrix of numbers"
    kind = getattr(getattr(x, "dtype", None), "kind", None)              # NumPy arrays
    if isinstance(x, (str, bytes)) or (isinstance(x, Tensor) and (
            x.is_complex() or x.dtype == torch.bool)) or kind not in (None, "f", "i", "u"):
        raise TypeError(f"{where}: {arg} must be {what} (a sequence, array or tensor of shape "
                        f"{shape}), got {reprlib.repr(x)}")
    try:
        t = torch.as_tensor(x, dtype=torch.float64).clone()
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"{where}: {arg} must be {what} (a sequence, array or tensor of shape "
                        f"{shape}), got {reprlib.repr(x)}") from None
    if t.shape != shape:
        raise ValueError(f"{where}: {arg} must have shape {shape}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{where}: {arg} must be finite, got {t.tolist()}")
    return t


def _rotation(where: str, arg: str, x) -> Tensor:
    """``x`` checked to be a rotation matrix (``R^T R = I``, ``det R = 1`` within 1e-6)."""
    R = _array(where, arg, x, (3, 3))
    err = float((R.mT @ R - torch.eye(3, dtype=torch.float64)).abs().max())
    det = float(torch.linalg.det(R))
    if err > 1e-6 or abs(det - 1) > 1e-6:
        raise ValueError(f"{where}: {arg} must be a rotation matrix (R^T R = I and det R = +1 "
                         f"within 1e-6), got {R.tolist()} (det {det:.6g})")
    return R


class ModelBuilder:
    """Build a :class:`Model` joint by joint.

    Example, a two-link planar arm::

        b = ModelBuilder()
        b.add_root("base")
        b.add_joint("j1", "base", "l1", "revolute", axis=(0, 0, 1), mass=1.0,
                    com=(0.5, 0, 0), inertia=torch.eye(3) * 1e-2)
        b.add_joint("j2", "l1", "l2", "revolute", axis=(0, 0, 1), p=(1, 0, 0), mass=1.0)
        b.add_frame("tip", "l2", p=(1, 0, 0))
        model = b.build()

    Joint types: ``revolute`` (or ``continuous``), ``prismatic``, ``spherical``, ``free``
    and ``fixed`` (merged into the parent; its child link stays a named frame).  Offsets
    ``p``, ``R`` place the joint frame in the parent link frame; inertias (``mass``, ``com``,
    ``inertia`` about the centre of mass) are in the child link frame.  Joint names (fixed
    ones included), link names and frame names are each unique, and a new link may not take
    the name of a frame.

    Every argument is checked when it is given (ValueError/TypeError naming it): vectors
    ``(3,)`` and matrices ``(3, 3)`` finite, ``R`` a rotation (``R^T R = I``, ``det R = 1``
    within 1e-6), ``mass >= 0``, ``inertia`` symmetric (to 1e-6 of its largest entry),
    positive semi-definite (to 1e-12 of its largest principal moment) and obeying the
    triangle inequality (to 1e-6 of it: the float32 rounding of a valid inertia, such as a
    thin plate's, passes), the rule of :func:`~torchcmtm.urdf.read_urdf`
    (``check_inertia=False`` accepts inertias that fail the last two); ``lower <= upper``,
    limits ``>= 0``; ``axis``
    finite for every type (or None where unused), and non-zero for revolute and prismatic
    joints, the only ones that use it.
    """

    def __init__(self, name: str = "robot", *, check_inertia: bool = True):
        _check_str("ModelBuilder", "name", name)
        _check_bool("ModelBuilder", "check_inertia", check_inertia)
        self.name = name
        self.check_inertia = check_inertia
        self._placement: dict[str, tuple[int, Tensor, Tensor]] = {}  # link -> (link idx, R, p)
        self._names, self._links, self._parents, self._types = [], [], [], []
        self._fixed_names: set[str] = set()
        self._axes, self._R, self._p, self._cont = [], [], [], []
        self._M: list[Tensor] = []
        self._frames: dict[str, Frame] = {}
        self._lower, self._upper, self._vlim, self._tlim = [], [], [], []

    def _body(self, where: str, mass, com, inertia) -> Tensor:
        """The checked spatial inertia (6, 6) of ``mass``, ``com``, ``inertia`` (about the COM)."""
        m = as_real(f"{where}: mass", mass)
        if not math.isfinite(m):
            raise ValueError(f"{where}: mass must be a finite number, got {m}")
        if m < 0:
            raise ValueError(f"{where}: mass must be >= 0, got negative mass {m}")
        c = _array(where, "com", com, (3,))
        if inertia is None:
            I_c = torch.zeros(3, 3, dtype=torch.float64)
        else:
            I_c = _array(where, "inertia", inertia, (3, 3))
            scale = float(I_c.abs().max())
            if float((I_c - I_c.mT).abs().max()) > INERTIA_RTOL * scale:
                raise ValueError(f"{where}: inertia must be a symmetric matrix, got "
                                 f"{I_c.tolist()}")
            if self.check_inertia:
                problem = inertia_problem((I_c + I_c.mT) / 2)
                if problem is not None:
                    raise ValueError(f"{where}: inertia is not physically consistent: "
                                     f"{problem}; build with ModelBuilder(check_inertia=False) "
                                     "to accept it")
        return inertia_matrix(torch.tensor(m, dtype=torch.float64), c, I_c)

    def add_root(self, link: str, floating: bool = False, mass: float = 0.0, com=(0, 0, 0),
                 inertia=None) -> None:
        """Declare the root link; ``floating=True`` gives it a free joint ``root_joint``."""
        _check_str("add_root", "link", link)
        _check_bool("add_root", "floating", floating)
        if self._placement:
            raise ValueError("add_root: the root is already declared")
        # checked here also for a fixed root, whose inertia does not enter the model
        M = self._body(f"add_root {link!r}", mass, com, inertia)
        eye = torch.eye(3, dtype=torch.float64)
        if floating:                                    # a free joint from the world
            self._append_joint("root_joint", link, JointType.FREE, False, -1, eye,
                               torch.zeros(3, dtype=torch.float64), M,
                               torch.zeros(3, dtype=torch.float64), None, None, None, None)
            return
        self._placement[link] = (-1, eye, torch.zeros(3, dtype=torch.float64))
        self._frames[link] = Frame(link, -1, eye, torch.zeros(3, dtype=torch.float64))

    def add_joint(self, name: str, parent: str, child: str, type: str, axis=(0, 0, 1),
                  p=(0, 0, 0), R=None, mass: float = 0.0, com=(0, 0, 0), inertia=None,
                  lower: float | None = None, upper: float | None = None,
                  velocity_limit: float | None = None,
                  effort_limit: float | None = None) -> None:
        """Add a joint from link ``parent`` to a new link ``child``; see the class doc.

        ``lower``, ``upper`` bound revolute and prismatic joints (ignored for the others,
        ``continuous`` included, which are unbounded as the URDF loader makes them);
        a ``velocity_limit`` or ``effort_limit`` of None means none (+inf); 0 is kept, as
        Pinocchio keeps it.
        """
        _check_str("add_joint", "name", name)
        where = f"add_joint {name!r}"
        for arg, x in (("parent", parent), ("child", child), ("type", type)):
            _check_str(where, arg, x)
        if self._placement and parent not in self._placement:
            raise KeyError(f"add_joint {name!r}: parent link {parent!r} does not exist; known "
                           f"links: {sorted(self._placement)}")
        if child in self._placement or (not self._placement and child == parent):
            raise ValueError(f"add_joint {name!r}: link {child!r} already exists")
        if child in self._frames:
            raise ValueError(f"add_joint {name!r}: link name {child!r} is already the name of "
                             "a frame (add_frame)")
        if name in self._names or name in self._fixed_names:
            root = name == "root_joint" and self._types[0] == JointType.FREE
            raise ValueError(f"add_joint: joint name {name!r} is used twice"
                             + ("; it is the free joint of the floating root" if root else ""))
        if type not in _TYPE_NAMES and type != "fixed":
            raise ValueError(f"add_joint {name!r}: unsupported joint type {type!r}; expected "
                             f"one of {sorted(_TYPE_NAMES) + ['fixed']}")
        jt = _TYPE_NAMES.get(type)
        R = torch.eye(3, dtype=torch.float64) if R is None else _rotation(where, "R", R)
        p = _array(where, "p", p, (3,))
        M = self._body(where, mass, com, inertia)
        ax = torch.zeros(3, dtype=torch.float64)        # the axis of the 1-DoF joints only
        if jt not in (JointType.REVOLUTE, JointType.PRISMATIC):
            if axis is not None:                        # unused, but not left unchecked
                _array(where, "axis", axis, (3,))
        else:
            ax = _array(where, "axis", axis, (3,))
            n = torch.linalg.norm(ax)
            if n < 1e-12:
                raise ValueError(f"add_joint {name!r}: axis must be a non-zero finite vector, "
                                 f"got {ax.tolist()}")
            ax = ax / n
        lo, hi = (as_real(f"{where}: {arg}", x, none=True) for arg, x in (("lower", lower),
                                                                 ("upper", upper)))
        for arg, x in (("lower", lo), ("upper", hi)):
            if x is not None and math.isnan(x):
                raise ValueError(f"{where}: {arg} must be a number, got nan")
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"{where}: lower = {lo} is greater than upper = {hi}")
        vlim, tlim = (as_real(f"{where}: {arg}", x, none=True) for arg, x in
                      (("velocity_limit", velocity_limit), ("effort_limit", effort_limit)))
        for arg, x in (("velocity_limit", vlim), ("effort_limit", tlim)):
            if x is not None and not x >= 0:
                raise ValueError(f"{where}: {arg} must be >= 0 (or None), got {x}")
        if jt == JointType.FREE and self._placement and self._placement[parent][0] >= 0:
            raise ValueError(f"add_joint {name!r}: a free joint must be the root joint")
        # every argument is checked: the builder changes from here on
        if not self._placement:
            self.add_root(parent)
        anc, Ra, pa = self._placement[parent]
        R_tot, p_tot = Ra @ R, pa + Ra @ p
        if type == "fixed":
            self._fixed_names.add(name)
            self._placement[child] = (anc, R_tot, p_tot)
            self._frames[child] = Frame(child, anc, R_tot, p_tot)
            if anc >= 0:
                Ainv = torch.linalg.inv(A_matrix(R_tot, p_tot))
                self._M[anc] = self._M[anc] + Ainv.T @ M @ Ainv
            return
        self._append_joint(name, child, jt, type == "continuous", anc, R_tot, p_tot, M, ax,
                           lo, hi, vlim, tlim)

    def _append_joint(self, name: str, child: str, jt: JointType, continuous: bool, anc: int,
                      R_tot: Tensor, p_tot: Tensor, M: Tensor, ax: Tensor, lo, hi, vlim,
                      tlim) -> None:
        """Append a checked moving joint and its link ``child``: parent link index ``anc``
        (-1: the world), placement ``(R_tot, p_tot)`` in that link's frame, spatial inertia
        ``M``, axis ``ax`` (1-DoF joints) and limits (None: unbounded)."""
        idx = len(self._names)
        self._names.append(name)
        self._links.append(child)
        self._parents.append(anc)
        self._types.append(jt)
        self._axes.append(ax)
        self._R.append(R_tot)
        self._p.append(p_tot)
        self._cont.append(continuous)
        self._M.append(M)
        nv = NV_OF[jt]
        bounded = jt in (JointType.REVOLUTE, JointType.PRISMATIC) and not continuous
        self._lower += [lo if (bounded and lo is not None) else -math.inf] * nv
        self._upper += [hi if (bounded and hi is not None) else math.inf] * nv
        self._vlim += [math.inf if vlim is None else vlim] * nv
        self._tlim += [math.inf if tlim is None else tlim] * nv
        eye = torch.eye(3, dtype=torch.float64)
        self._placement[child] = (idx, eye, torch.zeros(3, dtype=torch.float64))
        self._frames[child] = Frame(child, idx, eye, torch.zeros(3, dtype=torch.float64))

    def add_frame(self, name: str, link: str, p=(0, 0, 0), R=None) -> None:
        """Add a named frame on ``link`` (or on a merged fixed link) at ``(R, p)``."""
        _check_str("add_frame", "name", name)
        _check_str(f"add_frame {name!r}", "link", link)
        if link not in self._placement:
            raise KeyError(f"add_frame {name!r}: link {link!r} does not exist")
        if name in self._frames:
            raise ValueError(f"add_frame: frame name {name!r} is used twice")
        where = f"add_frame {name!r}"
        R = torch.eye(3, dtype=torch.float64) if R is None else _rotation(where, "R", R)
        p = _array(where, "p", p, (3,))
        anc, Ra, pa = self._placement[link]
        self._frames[name] = Frame(name, anc, Ra @ R, pa + Ra @ p)

    def build(self) -> Model:
        """The :class:`Model` (float64)."""
        if not self._names:
            raise ValueError("ModelBuilder.build: the tree has no moving joint (a single free "
                             "body needs a free root: add_root(..., floating=True), or "
                             "Model.from_urdf(..., floating_base=True))")
        M = torch.stack(self._M)
        mass = M[:, 0, 0].clone()
        safe = torch.where(mass > 0, mass, torch.ones_like(mass))
        mc = torch.stack((M[:, 5, 1], M[:, 3, 2], M[:, 4, 0]), dim=-1)  # entries of m [c x]
        com = torch.where((mass > 0)[:, None], mc / safe[:, None], torch.zeros_like(mc))
        C = skew(com)
        inertia = M[:, 3:, 3:] - mass[:, None, None] * (C @ C.mT)
        inertia = 0.5 * (inertia + inertia.mT)
        t = torch.tensor
        return Model(self._names, self._links, self._parents, self._types,
                     torch.stack(self._axes), torch.stack(self._R), torch.stack(self._p),
                     mass, com, inertia, self._frames, t(self._lower, dtype=torch.float64),
                     t(self._upper, dtype=torch.float64), t(self._vlim, dtype=torch.float64),
                     t(self._tlim, dtype=torch.float64), self._cont, name=self.name)


__all__ = ["Model", "ModelBuilder", "JointType", "Frame", "rpy_to_matrix", "matrix_to_quat"]
