"""Locate the example-robot-data URDFs and build matching Pinocchio models for tests.

Also: shared test helpers (random trees built both with ModelBuilder and as a programmatic
pinocchio.Model, random states, Pinocchio conversions computed with Pinocchio's own maps).
"""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

ROBOT_FILES = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", False),
    "solo12": ("solo_description/robots/solo12.urdf", True),
    "talos_reduced": ("talos_data/robots/talos_reduced.urdf", True),
}


def robots_dir() -> Path:
    """``cmeel.prefix/share/example-robot-data/robots`` of the installed package."""
    for entry in sys.path:
        d = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if d.is_dir():
            return d
    raise RuntimeError("example-robot-data is not installed (pip install example-robot-data)")


def urdf_path(name: str) -> Path:
    return robots_dir() / ROBOT_FILES[name][0]


def is_floating(name: str) -> bool:
    return ROBOT_FILES[name][1]


def pin_model(name: str):
    """Pinocchio model of a robot, with a free-flyer root for the legged ones."""
    import pinocchio as pin

    path = str(urdf_path(name))
    if is_floating(name):
        return pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer())
    return pin.buildModelFromUrdf(path)


# --------------------------------------------------------------------------- shared helpers
# Everything below is test scaffolding shared by test_model/test_kinematics/test_dynamics/
# test_jacobians: cached robot models, random trees built twice (ModelBuilder and a
# programmatic pinocchio.Model), random states and independent Pinocchio conversions.


def rel_err(a, b) -> float:
    """``||a - b|| / max(1, ||b||)`` (Frobenius over all entries), as a Python float."""
    a = torch.as_tensor(np.asarray(a) if not isinstance(a, torch.Tensor) else a)
    b = torch.as_tensor(np.asarray(b) if not isinstance(b, torch.Tensor) else b)
    a, b = a.to(torch.float64), b.to(torch.float64)
    return float(torch.linalg.norm((a - b).flatten()) / max(1.0, float(torch.linalg.norm(
        b.flatten()))))


def tensors_in(obj) -> list[torch.Tensor]:
    """The tensors of ``obj``: a tensor, or lists, tuples (NamedTuples too) and dicts of
    them, nested; other values hold none."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, dict):
        obj = list(obj.values())
    if isinstance(obj, (list, tuple)):
        return [t for o in obj for t in tensors_in(o)]
    return []


@functools.cache
def cached_pin_model(name: str):
    """:func:`pin_model`, built once per session (do not mutate it)."""
    return pin_model(name)


@functools.cache
def torch_model(name: str):
    """``Model.from_pinocchio`` of :func:`pin_model` (built once per session)."""
    from torchcmtm import Model

    return Model.from_pinocchio(cached_pin_model(name))


# --- random trees, built twice -----------------------------------------------------------

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


@dataclass
class JointSpec:
    """One joint of a random tree: ``parent``/``child`` are link names."""

    name: str
    parent: str
    child: str
    type: str
    axis: np.ndarray
    R: np.ndarray
    p: np.ndarray
    mass: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass
class TreeSpec:
    root: str
    floating: bool
    root_mass: float
    root_com: np.ndarray
    root_inertia: np.ndarray
    joints: list[JointSpec]
    frames: list[tuple[str, str, np.ndarray, np.ndarray]] = field(default_factory=list)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    qu = rng.standard_normal(4)
    x, y, z, w = qu / np.linalg.norm(qu)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _random_inertia(rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and a physically valid inertia about it (triangle inequality)."""
    mass = float(rng.uniform(0.5, 2.0))
    a, b, c = rng.uniform(0.01, 0.1, 3)  # second moments of a mass distribution
    Rc = _random_rotation(rng)
    inertia = Rc @ np.diag([b + c, a + c, a + b]) @ Rc.T
    return mass, rng.uniform(-0.2, 0.2, 3), 0.5 * (inertia + inertia.T)


def _depth_first(types, parents):
    """Renumber a tree into depth-first pre-order (children in index order)."""
    children = {}
    for j, par in enumerate(parents):
        children.setdefault(par, []).append(j)
    order, stack = [], children.get(-1, [])[::-1]
    while stack:
        j = stack.pop()
        order.append(j)
        stack += children.get(j, [])[::-1]
    new = {old: k for k, old in enumerate(order)}
    return [types[j] for j in order], [new[parents[j]] if parents[j] >= 0 else -1 for j in order]


def random_spec(types, parents, seed: int, floating: bool = False, n_frames: int = 2,
                dfs: bool = True) -> TreeSpec:
    """A random tree: joint ``j`` of type ``types[j]`` hangs below link ``parents[j]``.

    ``parents[j] = -1`` is the root link ``"base"`` (given a free joint when ``floating``),
    ``k >= 0`` the child link of joint k.  Types: revolute, continuous, prismatic, spherical,
    fixed.  Revolute/prismatic axes are random unit vectors or, for every third joint, a
    coordinate axis (Pinocchio's RX/RY/RZ, PX/PY/PZ); continuous joints get a coordinate axis.
    Offsets, inertias and ``n_frames`` extra named frames are random.  With ``dfs`` the
    joints are renumbered into depth-first order: Pinocchio's CRBA and RNEA derivatives
    assume contiguous subtrees (its FK and RNEA do not), torchcmtm assumes neither.
    """
    if dfs:
        types, parents = _depth_first(types, parents)
    rng = np.random.default_rng(seed)
    m0, c0, I0 = _random_inertia(rng)
    joints = []
    for j, (t, par) in enumerate(zip(types, parents)):
        if t == "continuous" or j % 3 == 2:
            axis = np.array(AXES["xyz"[int(rng.integers(3))]])
        else:
            axis = rng.standard_normal(3)
            axis /= np.linalg.norm(axis)
        m, c, inertia = _random_inertia(rng)
        joints.append(JointSpec(
            f"j{j}", "base" if par < 0 else f"l{par}", f"l{j}", t, axis,
            _random_rotation(rng), rng.uniform(-0.5, 0.5, 3), m, c, inertia))
    links = ["base"] * (not floating) + [js.child for js in joints]
    frames = [(f"frame{k}", links[int(rng.integers(len(links)))], _random_rotation(rng),
               rng.uniform(-0.3, 0.3, 3)) for k in range(n_frames)]
    return TreeSpec("base", floating, m0, c0, I0, joints, frames)


def build_torch(spec: TreeSpec):
    """The spec through :class:`torchcmtm.ModelBuilder`."""
    from torchcmtm import ModelBuilder

    b = ModelBuilder(name="random")
    b.add_root(spec.root, floating=spec.floating, mass=spec.root_mass, com=spec.root_com,
               inertia=spec.root_inertia)
    for js in spec.joints:
        b.add_joint(js.name, js.parent, js.child, js.type, axis=js.axis, p=js.p, R=js.R,
                    mass=js.mass, com=js.com, inertia=js.inertia)
    for name, link, R, p in spec.frames:
        b.add_frame(name, link, p=p, R=R)
    return b.build()


def _pin_joint_model(js: JointSpec):
    import pinocchio as pin

    aligned = [k for k, a in AXES.items() if np.array_equal(js.axis, a)]
    if js.type == "spherical":
        return pin.JointModelSpherical()
    if js.type == "continuous":
        return getattr(pin, "JointModelRUB" + aligned[0].upper())()
    if js.type == "revolute":
        if aligned:
            return getattr(pin, "JointModelR" + aligned[0].upper())()
        return pin.JointModelRevoluteUnaligned(js.axis)
    if js.type == "prismatic":
        if aligned:
            return getattr(pin, "JointModelP" + aligned[0].upper())()
        return pin.JointModelPrismaticUnaligned(js.axis)
    raise ValueError(js.type)


def build_pin(spec: TreeSpec):
    """The same tree as a programmatic ``pinocchio.Model`` (addJoint + appendBodyToJoint).

    Fixed joints are merged by hand here: their inertia is appended to the moving ancestor
    with the composed placement and their link becomes a BODY frame.
    """
    import pinocchio as pin

    model = pin.Model()
    model.name = "random"
    place = {}  # link -> (joint id, placement of the link frame in that joint frame)
    if spec.floating:
        jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
        model.appendBodyToJoint(jid, pin.Inertia(spec.root_mass, spec.root_com,
                                                 spec.root_inertia), pin.SE3.Identity())
        model.addFrame(pin.Frame(spec.root, jid, pin.SE3.Identity(), pin.FrameType.BODY))
        place[spec.root] = (jid, pin.SE3.Identity())
    else:
        place[spec.root] = (0, pin.SE3.Identity())
    for js in spec.joints:
        jpar, Mpar = place[js.parent]
        M = Mpar * pin.SE3(js.R, js.p)
        inertia = pin.Inertia(js.mass, js.com, js.inertia)
        if js.type == "fixed":
            if jpar > 0:
                model.appendBodyToJoint(jpar, inertia, M)
            model.addFrame(pin.Frame(js.child, jpar, M, pin.FrameType.BODY))
            place[js.child] = (jpar, M)
            continue
        jid = model.addJoint(jpar, _pin_joint_model(js), M, js.name)
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        model.addFrame(pin.Frame(js.child, jid, pin.SE3.Identity(), pin.FrameType.BODY))
        place[js.child] = (jid, pin.SE3.Identity())
    for name, link, R, p in spec.frames:
        jid, M = place[link]
        model.addFrame(pin.Frame(name, jid, M * pin.SE3(R, p), pin.FrameType.OP_FRAME))
    return model


# --- states and Pinocchio conversions ------------------------------------------------------


def random_state(model, seed: int, batch=(), max_angle: float = 0.95 * math.pi,
                 dtype=torch.float64):
    """Random ``(q, qd, qdd)`` of shape ``(*batch, nv)``.

    Revolute angles in (-pi, pi), prismatic displacements in (-0.5, 0.5), rotation vectors of
    spherical/free joints with a uniformly random axis and angle in [0, max_angle), free
    positions in (-1, 1); velocities and accelerations standard normal.
    """
    from torchcmtm import JointType

    g = torch.Generator().manual_seed(seed)
    parts = []
    for t in model.joint_types:
        if t == JointType.REVOLUTE:
            parts.append((torch.rand(batch + (1,), generator=g, dtype=torch.float64) * 2 - 1)
                         * math.pi)
        elif t == JointType.PRISMATIC:
            parts.append(torch.rand(batch + (1,), generator=g, dtype=torch.float64) - 0.5)
        else:
            d = torch.randn(batch + (3,), generator=g, dtype=torch.float64)
            ang = torch.rand(batch + (1,), generator=g, dtype=torch.float64) * max_angle
            r = d / torch.linalg.norm(d, dim=-1, keepdim=True) * ang
            if t == JointType.FREE:
                parts.append(torch.rand(batch + (3,), generator=g, dtype=torch.float64) * 2 - 1)
            parts.append(r)
    q = torch.cat(parts, dim=-1)
    qd = torch.randn(batch + (model.nv,), generator=g, dtype=torch.float64)
    qdd = torch.randn(batch + (model.nv,), generator=g, dtype=torch.float64)
    return q.to(dtype), qd.to(dtype), qdd.to(dtype)


def pin_config(model, q) -> np.ndarray:
    """Pinocchio configuration of our q (1-D), computed with Pinocchio's own maps.

    Spherical/free rotation vectors -> ``Quaternion(exp3(r)).coeffs()`` (x, y, z, w);
    continuous joints -> (cos, sin).  Independent of ``Model.q_to_pinocchio``.
    """
    import pinocchio as pin

    from torchcmtm import JointType

    q = np.asarray(q.detach().cpu(), dtype=np.float64)
    out = []
    for i, t in enumerate(model.joint_types):
        qi = q[model.v_start[i]:model.v_start[i] + model.link_nv[i]]
        if t in (JointType.SPHERICAL, JointType.FREE):
            if t == JointType.FREE:
                out += list(qi[:3])
            out += list(pin.Quaternion(pin.exp3(qi[-3:])).coeffs())
        elif model.continuous[i]:
            out += [math.cos(qi[0]), math.sin(qi[0])]
        else:
            out.append(qi[0])
    return np.array(out)


def np64(x) -> np.ndarray:
    return np.asarray(x.detach().cpu(), dtype=np.float64)


def pin_forces(f) -> object:
    """StdVec_Force of local joint-frame wrenches ``f (L, 6)`` (universe gets zero)."""
    import pinocchio as pin

    out = pin.StdVec_Force()
    out.append(pin.Force.Zero())
    for row in np64(f):
        out.append(pin.Force(row))
    return out


def pin_kinematics(pm, model, q, qd, qdd):
    """``(R (L,3,3), p (L,3), v (L,6), a (L,6))`` of ``pinocchio.forwardKinematics``."""
    import pinocchio as pin

    data = pm.createData()
    pin.forwardKinematics(pm, data, pin_config(model, q), np64(qd), np64(qdd))
    R = np.stack([np.array(data.oMi[i].rotation) for i in range(1, pm.njoints)])
    p = np.stack([np.array(data.oMi[i].translation) for i in range(1, pm.njoints)])
    v = np.stack([np.array(data.v[i].vector) for i in range(1, pm.njoints)])
    a = np.stack([np.array(data.a[i].vector) for i in range(1, pm.njoints)])
    return R, p, v, a


def pin_rnea(pm, model, q, qd, qdd, f_ext=None):
    """``(tau (nv,), data.f (L, 6))`` of ``pinocchio.rnea`` (with ``fext`` if given)."""
    import pinocchio as pin

    data = pm.createData()
    args = (pm, data, pin_config(model, q), np64(qd), np64(qdd))
    tau = pin.rnea(*args) if f_ext is None else pin.rnea(*args, pin_forces(f_ext))
    f = np.stack([np.array(data.f[i].vector) for i in range(1, pm.njoints)])
    return np.array(tau), f


def pin_rnea_derivatives(pm, model, q, qd, qdd, f_ext=None):
    """``(dtau_dq, dtau_dv, M)`` of ``computeRNEADerivatives``, copied, M symmetrised."""
    import pinocchio as pin

    data = pm.createData()
    args = (pm, data, pin_config(model, q), np64(qd), np64(qdd))
    if f_ext is None:
        pin.computeRNEADerivatives(*args)
    else:
        pin.computeRNEADerivatives(*args, pin_forces(f_ext))
    dq, dv, M = (np.array(x, copy=True) for x in (data.dtau_dq, data.dtau_dv, data.M))
    M = np.triu(M) + np.triu(M, 1).T  # data.M holds the upper triangle only
    return dq, dv, M


# --- a catalogue of small random trees ---------------------------------------------------

TREES = {
    # name: (joint types, parent of each joint (-1: root link), floating root)
    "serial_revolute": (["revolute"] * 4, [-1, 0, 1, 2], False),
    "serial_prismatic": (["prismatic", "revolute", "prismatic", "prismatic"], [-1, 0, 1, 2],
                         False),
    "serial_spherical": (["spherical"] * 4, [-1, 0, 1, 2], False),
    "branched_mixed": (["revolute", "spherical", "prismatic", "spherical", "continuous",
                        "revolute", "fixed", "spherical"], [-1, 0, 1, 1, 3, 0, 5, 6], False),
    "floating_serial": (["revolute", "spherical", "prismatic"], [-1, 0, 1], True),
    "floating_branched": (["spherical", "revolute", "fixed", "prismatic", "spherical",
                           "revolute", "continuous"], [-1, -1, 1, 2, 0, 4, -1], True),
}


def tree(name: str, seed: int = 0):
    """``(builder model, pinocchio model, from_pinocchio model)`` of a :data:`TREES` entry."""
    from torchcmtm import Model

    types, parents, floating = TREES[name]
    spec = random_spec(types, parents, seed=seed, floating=floating)
    pm = build_pin(spec)
    return build_torch(spec), pm, Model.from_pinocchio(pm)
