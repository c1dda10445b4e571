"""Numerical edge cases and input validation (clear errors, documented NaN policy)."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import math
import os
import pkgutil
import signal

import numpy as np
import pytest
import torch
from robots import build_torch, random_spec, random_state, torch_model

import torchcmtm as tc
from torchcmtm._cache import SharedCache
from torchcmtm.spatial import so3_exp, so3_right_jacobian

torch_f64 = torch.float64


def spherical_chain(n=3, length=0.3):
    b = tc.ModelBuilder("chain")
    b.add_root("base")
    parent = "base"
    for j in range(n):
        b.add_joint(f"s{j}", parent, f"l{j}", "spherical", p=(0, 0, length if j else 0.0),
                    mass=1.0 + j, com=(0.01, -0.02, 0.1),
                    inertia=torch.diag(torch.tensor([0.02, 0.03, 0.04])))
        parent = f"l{j}"
    return b.build()


def mixed_tree():
    return build_torch(random_spec(["revolute", "spherical", "prismatic", "revolute"],
                                   [-1, 0, 1, 0], seed=11, floating=True, n_frames=0))


# --- angle-axis at and near 0 and pi ------------------------------------------------------


def _psi_from_rotvec_path(q, qdot, qddot):
    """Independent psi, psidot of R(t) = exp([q(t) x]) by differentiating in t."""
    def R(t):
        return torch.linalg.matrix_exp(_skew(q + qdot * t + qddot * t**2 / 2))

    def psi(t):
        Rt = R(t)
        W = Rt.mT @ torch.func.jacfwd(R)(t)
        return torch.stack((W[2, 1], W[0, 2], W[1, 0]))

    t0 = torch.zeros((), dtype=q.dtype)
    return psi(t0), torch.func.jacfwd(psi)(t0)


def _skew(x):
    z = torch.zeros((), dtype=x.dtype)
    return torch.stack((torch.stack((z, -x[2], x[1])), torch.stack((x[2], z, -x[0])),
                        torch.stack((-x[1], x[0], z))))


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 1.4142, 1.4143,
                                   math.pi - 1e-6, math.pi - 1e-3])
def test_rotvec_maps_values_and_gradients_near_zero_and_pi(angle):
    axis = torch.tensor([0.3, -0.5, 0.81], dtype=torch_f64)
    q = (axis / axis.norm() * angle).requires_grad_()
    R = so3_exp(q)
    ref = torch.linalg.matrix_exp(_skew(q.detach()))
    assert torch.allclose(R.detach(), ref, atol=1e-15)
    (R * torch.arange(9, dtype=torch_f64).reshape(3, 3)).sum().backward()
    assert torch.isfinite(q.grad).all()
    # gradient of exp equals the one of torch.linalg.matrix_exp
    q2 = q.detach().clone().requires_grad_()
    (torch.linalg.matrix_exp(_skew(q2)) * torch.arange(9, dtype=torch_f64).reshape(3, 3)
     ).sum().backward()
    assert torch.allclose(q.grad, q2.grad, atol=1e-12)
    Jr = so3_right_jacobian(q.detach())
    qdot = torch.tensor([0.2, 0.7, -0.4], dtype=torch_f64)
    qddot = torch.tensor([-0.3, 0.1, 0.5], dtype=torch_f64)
    psi, psid = _psi_from_rotvec_path(q.detach(), qdot, qddot)
    assert torch.allclose(Jr @ qdot, psi, atol=1e-12)
    model = spherical_chain(1)
    qd, qdd = tc.velocity_from_qdot(model, q.detach(), qdot, qddot)
    assert torch.allclose(qd, psi, atol=1e-12)
    assert torch.allclose(qdd, psid, atol=1e-9)


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5])
def test_jacobians_finite_and_exact_at_identity(scale):
    model = spherical_chain(3)
    q = torch.tensor([1.0, -2.0, 0.5] * 3, dtype=torch_f64) * scale
    qd = torch.linspace(-1, 1, 9, dtype=torch_f64)
    qdd = torch.linspace(2, -1, 9, dtype=torch_f64)
    for coords in ("tangent", "q"):
        jac = tc.torque_jacobian(model, q, qd, qdd, coords=coords)
        assert all(torch.isfinite(x).all() for x in jac)
    # exactly at q = 0 the q-coordinate Jacobian equals its limit from a tiny nonzero q
    if scale == 0.0:
        near = tc.torque_jacobian(model, q + 1e-10, qd, qdd, coords="q")
        at = tc.torque_jacobian(model, q, qd, qdd, coords="q")
        for a, b in zip(at, near):
            assert torch.allclose(a, b, atol=1e-8)


def test_autograd_through_inverse_dynamics_at_zero_rotation():
    model = spherical_chain(2)
    q = torch.zeros(6, dtype=torch_f64, requires_grad=True)
    qd = torch.ones(6, dtype=torch_f64)
    tau = tc.inverse_dynamics(model, q, qd, qd).tau
    (g,) = torch.autograd.grad(tau.sum(), q)
    assert torch.isfinite(g).all()
    ref = tc.torque_jacobian(model, q.detach(), qd, qd).dq.sum(0)
    assert torch.allclose(g, ref, atol=1e-12)  # d theta = dq at q = 0 (J_r(0) = E)


# --- extreme states, degenerate links ------------------------------------------------------


@pytest.mark.parametrize("speed", [1e-8, 1.0, 1e4])
def test_huge_and_tiny_velocities_scale_exactly(speed):
    """With gravity off, tau(q, s qd, s^2 qdd) = s^2 tau(q, qd, qdd)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, 2)
    base = tc.inverse_dynamics(model, q, qd, qdd, gravity=None).tau
    scaled = tc.inverse_dynamics(model, q, speed * qd, speed**2 * qdd, gravity=None).tau
    assert torch.allclose(scaled, speed**2 * base, rtol=1e-12, atol=1e-300)


def test_massless_and_zero_length_links():
    b = tc.ModelBuilder()
    b.add_root("base")
    b.add_joint("a", "base", "la", "revolute", axis=(0, 0, 1))                   # massless
    b.add_joint("b", "la", "lb", "spherical", p=(0, 0, 0))                      # zero length
    b.add_joint("c", "lb", "lc", "revolute", axis=(1, 0, 0), mass=2.0, com=(0, 0, 0.5),
                inertia=torch.eye(3, dtype=torch_f64) * 1e-2)
    model = b.build()
    q, qd, qdd = random_state(model, 4)
    jac = tc.torque_jacobian(model, q, qd, qdd)
    assert all(torch.isfinite(x).all() for x in jac)
    M = jac.dqdd
    assert torch.allclose(M, M.mT, atol=1e-13)
    assert torch.linalg.eigvalsh(M).min() > -1e-12   # PSD; massless joints make it singular


def test_float32_accuracy_bound():
    """float32 results agree with float64 to a relative 1e-4 (the documented bound)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, 7, batch=(16,))
    m32 = model.to(torch.float32)
    tau64 = tc.inverse_dynamics(model, q, qd, qdd).tau
    tau32 = tc.inverse_dynamics(m32, q.float(), qd.float(), qdd.float()).tau
    assert ((tau32.double() - tau64).norm() / tau64.norm()) < 1e-4
    j64 = tc.torque_jacobian(model, q, qd, qdd)
    j32 = tc.torque_jacobian(m32, q.float(), qd.float(), qdd.float())
    for a, b in zip(j32, j64):
        assert ((a.double() - b).norm() / b.norm()) < 1e-4


# --- NaN / Inf policy ---------------------------------------------------------------------


def test_nan_propagates_by_default_and_raises_under_check_finite():
    model = mixed_tree()
    q, qd, qdd = random_state(model, 1)
    q = q.clone()
    q[0] = float("nan")
    assert torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any()
    with tc.check_finite():
        with pytest.raises(ValueError, match="q contains NaN or Inf"):
            tc.inverse_dynamics(model, q, qd, qdd)
        with pytest.raises(ValueError, match="qd contains NaN or Inf"):
            tc.torque_jacobian(model, q.nan_to_num(), qd * float("inf"), qdd)
        v = torch.zeros(2, 6, dtype=torch_f64)
        with pytest.raises(ValueError, match="vd contains NaN or Inf"):
            tc.classical_acceleration(v, v / 0.0)
        with pytest.raises(ValueError, match="q contains NaN or Inf"):
            model.q_to_pinocchio(q)
        q_pin = model.q_to_pinocchio(q.nan_to_num())
        with pytest.raises(ValueError, match="q_pin contains NaN or Inf"):
            model.q_from_pinocchio(q_pin * float("nan"))
    # the flag is restored on exit
    assert torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any()
    assert torch.isnan(model.q_to_pinocchio(q)).any()


def test_check_finite_is_per_thread():
    """A context in one thread does not reach calls of another, and contexts that two
    threads enter and leave interleaved leave both off (before, one global switch: the
    other thread's calls raised, and the interleaving left it on)."""
    import threading

    model = mixed_tree()
    q, qd, qdd = random_state(model, 2)
    q = q.clone()
    q[0] = float("nan")
    inside, checked, left = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def a():
        with tc.check_finite():
            inside.set()
            checked.wait(10)
        left.set()

    def b():
        inside.wait(10)
        seen["b"] = bool(torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any())
        with tc.check_finite(False):
            checked.set()
            left.wait(10)
        seen["after"] = tc._checks.finite_checks()

    threads = [threading.Thread(target=f) for f in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert not any(t.is_alive() for t in threads)
    assert seen == {"b": True, "after": False}
    assert not tc._checks.finite_checks()
    assert torch.isnan(tc.inverse_dynamics(model, q, qd, qdd).tau).any()


def test_check_finite_covers_regressor_inputs_and_zero_total_mass():
    from torchcmtm.regressor import inertia_from_parameters, link_regressor

    v = torch.zeros(2, 6, dtype=torch_f64)
    bad = v.clone()
    bad[1, 3] = float("nan")
    pi = torch.ones(10, dtype=torch_f64)
    assert torch.isnan(link_regressor(bad, v)).any()
    with tc.check_finite():
        with pytest.raises(ValueError, match="v contains NaN or Inf"):
            link_regressor(bad, v)
        with pytest.raises(ValueError, match="vd contains NaN or Inf"):
            link_regressor(v, bad)
        with pytest.raises(ValueError, match="pi contains NaN or Inf"):
            inertia_from_parameters(pi * float("inf"))
    massless = tc.ModelBuilder("massless")
    massless.add_root("base")
    massless.add_joint("j", "base", "l", "revolute", axis=(0, 0, 1), p=(0.1, 0, 0))
    model = massless.build()
    q = torch.zeros(1, dtype=torch_f64)
    assert torch.isnan(tc.center_of_mass(model, q)).all()         # documented: NaN
    with tc.check_finite():
        for fn in (tc.center_of_mass, tc.centroidal_momentum, tc.com_jacobian,
                   tc.centroidal_derivatives):
            with pytest.raises(ValueError, match="the total mass of 'massless' must be "
                                                 "positive, found 0"):
                fn(model, q)
        tc.center_of_mass(mixed_tree(), torch.zeros(mixed_tree().nq, dtype=torch_f64))


# --- input validation ---------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    model = mixed_tree()
    q, qd, qdd = random_state(model, 1)
    with pytest.raises(ValueError, match=rf"q must have shape \(\*B, {model.nq}\)"):
        tc.inverse_dynamics(model, q[:-1], qd, qdd)
    with pytest.raises(ValueError, match=r"qdd must have shape"):
        tc.torque_jacobian(model, q, qd, qdd[..., :2])
    with pytest.raises(ValueError, match="do not broadcast"):
        tc.inverse_dynamics(model, q.expand(3, -1), qd.expand(2, -1), qdd)
    with pytest.raises(TypeError, match="q has dtype torch.int64"):
        tc.forward_kinematics(model, q.long())
    with pytest.raises(TypeError, match="qd has dtype torch.float32"):
        tc.inverse_dynamics(model, q, qd.float(), qdd)
    with pytest.raises(TypeError, match="q must be a torch.Tensor"):
        tc.inverse_dynamics(model, q.tolist())
    with pytest.raises(TypeError, match="is on meta"):
        tc.inverse_dynamics(model, q.to("meta"), qd, qdd)
    with pytest.raises(ValueError,
                       match=rf"f_ext must be a tensor of shape \(\*B, n_links, 6\) = "
                             rf"\(\*B, {model.n_links}, 6\)"):
        tc.inverse_dynamics(model, q, qd, qdd, f_ext=torch.zeros(model.n_links, 3,
                                                                 dtype=torch_f64))
    with pytest.raises(ValueError, match="gravity must have shape"):
        tc.inverse_dynamics(model, q, qd, qdd, gravity=(0.0, -9.81))
    with pytest.raises(ValueError, match="coords must be one of"):
        tc.torque_jacobian(model, q, qd, qdd, coords="angles")
    with pytest.raises(KeyError, match="not a moving joint"):
        tc.torque_jacobian(model, q, qd, qdd, rows=["no_such_joint"])
    with pytest.raises(KeyError, match="unknown frame names"):
        tc.frame_motion(model, tc.forward_kinematics(model, q), ["nope"])
    with pytest.raises(IndexError, match="out of range"):
        tc.joint_wrench_jacobian(model, q, qd, qdd, links=[model.n_links])
    # a tensor given as an option (a gravity vector as coords or reference) is named in a
    # few characters, not printed whole
    big = torch.zeros(100, 3, dtype=torch_f64)
    for call in (lambda: tc.torque_jacobian(model, q, qd, qdd, coords=big),
                 lambda: tc.frame_jacobian(model, next(iter(model.frames)), q, big),
                 lambda: tc.layers.InverseDynamics(model, coords=big)):
        with pytest.raises(ValueError, match=r"must be one of \(.*\), got tensor") as err:
            call()
        assert len(str(err.value)) < 120


OPTIONS = {"gravity", "f_ext", "coords", "rows", "links", "chunk_size", "tol", "generator",
           "n_samples", "return_wrenches", "analytical_grad", "centred", "inclusive",
           "learnable", "floating_base", "mimic", "check_inertia", "weight", "reduction",
           "min_gap", "device", "degree", "t0", "spacing", "derivative"}


def _public_callables() -> dict:
    """The functions, class constructors and alternative constructors (classmethods such
    as ``Model.from_urdf``) of ``tc.__all__`` and of the public modules' ``__all__``, by
    qualified name, except the input checkers (``check_loads(model, gravity, f_ext,
    batch)`` checks its data), ``compile_options(device)`` and the dataclasses (URDFTree's
    ``links`` are its data)."""
    found = {}
    for module in [tc] + [importlib.import_module(f"torchcmtm.{m.name}")
                          for m in pkgutil.iter_modules(tc.__path__) if m.name[0] != "_"]:
        for name in getattr(module, "__all__", ()):
            f = getattr(module, name)
            if name == "compile_options":             # its device is what it is about
                continue
            if inspect.isclass(f) and dataclasses.is_dataclass(f):   # records of data
                continue
            if inspect.isclass(f) and f.__module__.startswith("torchcmtm"):
                found[f"{f.__module__}.{name}"] = f.__init__
                for attr, raw in vars(f).items():
                    if isinstance(raw, classmethod) and attr[0] != "_":
                        found[f"{f.__module__}.{name}.{attr}"] = getattr(f, attr)
            elif inspect.isfunction(f) and not name.startswith("check_"):
                found[f"{f.__module__}.{name}"] = f
    return found


def test_the_signature_check_sees_the_loaders_and_the_costs():
    names = set(_public_callables())
    assert {"torchcmtm.model.Model.from_urdf", "torchcmtm.model.Model.from_pinocchio",
            "torchcmtm.model.ModelBuilder", "torchcmtm.urdf.read_urdf",
            "torchcmtm.costs.limit_penalty", "torchcmtm.trajectory.bspline_basis",
            "torchcmtm.layers.InverseDynamics"} <= names


@pytest.mark.parametrize("name", sorted(_public_callables()))
def test_options_after_the_state_are_keyword_only(name):
    """Loads and options (gravity, f_ext, coords, rows, centred, learnable, a loader's
    floating_base and check_inertia, a penalty's weight and reduction, a B-spline basis'
    degree, t0, spacing and derivative, ...) are keyword-only in every public function,
    constructor and loader, so that a gravity vector or an f_ext given in another
    function's positional order is refused instead of read as another option.
    (frame_jacobian's ``reference`` is not among them: it may be positional, as in
    Pinocchio's getFrameJacobian.)"""
    params = inspect.signature(_public_callables()[name]).parameters.values()
    positional = [p.name for p in params if p.name in OPTIONS
                  and p.kind is not inspect.Parameter.KEYWORD_ONLY]
    assert positional == []


def test_a_positional_gravity_is_refused():
    model = torch_model("ur5")
    q, qd, qdd = random_state(model, seed=8)
    moon = (0.0, 0.0, -1.62)
    for call in (lambda: tc.inverse_dynamics(model, q, qd, qdd, moon),
                 lambda: tc.torque_jacobian(model, q, qd, qdd, moon),
                 lambda: tc.forward_dynamics(model, q, qd, qdd, moon)):
        with pytest.raises(TypeError, match="positional argument"):
            call()


def _f64(*shape):
    return torch.randn(*shape, dtype=torch_f64, generator=torch.Generator().manual_seed(5))


@pytest.mark.parametrize("chunk_size, error, match", [
    (-5, ValueError, "chunk_size must be a positive int, -1 or None, got -5"),
    (0, ValueError, "chunk_size must be a positive int"),
    (2.5, TypeError, "chunk_size must be a positive int"),
    ("4", TypeError, "chunk_size must be a positive int"),
    (True, TypeError, "chunk_size must be a positive int"),
    (-1.0, TypeError, "chunk_size must be a positive int"),       # -1 is "pick one"; -1.0 not
])
def test_bad_chunk_sizes_are_refused(chunk_size, error, match):
    """A negative chunk size once returned the uninitialised output (its loop never ran)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=2, batch=(40,))
    with pytest.raises(error, match=match):
        tc.torque_jacobian(model, q, qd, qdd, chunk_size=chunk_size)
    with pytest.raises(error, match=match):
        tc.torque_vjp(model, q, qd, qdd, torch.ones_like(qd), chunk_size=chunk_size)
    ref = tc.torque_jacobian(model, q, qd, qdd, chunk_size=None)
    for ok in (1, 7, np.int64(16), 1000):
        got = tc.torque_jacobian(model, q, qd, qdd, chunk_size=ok)
        assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(got, ref))


def test_joint_and_link_indices_are_checked_and_normalised():
    model = mixed_tree()                               # 5 joints (free root first)
    q, qd, qdd = random_state(model, seed=3, batch=(2,))
    full = tc.torque_jacobian(model, q, qd, qdd)
    last = model.joint_dofs(model.n_links - 1)
    for rows in (-1, [-1], [model.n_links - 1], np.int64(-1), torch.tensor(-1),
                 torch.tensor([model.n_links - 1]), model.joint_names[-1]):
        got = tc.torque_jacobian(model, q, qd, qdd, rows=rows)
        assert torch.allclose(got.dq, full.dq[:, last.start:last.stop], rtol=0, atol=1e-12)
    links = tc.link_motion_jacobian(model, q, qd, qdd)
    for sel in (-1, [-1], (model.n_links - 1,), np.array([model.n_links - 1])):
        got = tc.link_motion_jacobian(model, q, qd, qdd, links=sel)
        assert torch.allclose(got.dq, links.dq[:, -1:], rtol=0, atol=1e-12), sel
    assert tc.torque_jacobian(model, q, qd, qdd, rows=[]).dq.shape == (2, 0, model.nv)
    for bad, error, match in [
        ([1.5], TypeError, r"rows\[0\] must be an integer index"),
        ([True], TypeError, r"rows\[0\] must be an integer index"),
        (True, TypeError, "rows must be an integer index"),
        ({0: 1}, TypeError, "rows must be an index, a name or an ordered sequence"),
        ({0, 1}, TypeError, "ordered sequence"),
        (1.0, TypeError, "rows must be an index, a name or an ordered sequence of them, got "
                         "float"),
        (torch.tensor(1.0), TypeError, "rows must be an integer index, got a tensor"),
        (99, IndexError, f"rows = 99 is out of range for {model.n_links} joints"),
        ([-model.n_links - 1], IndexError, rf"rows\[0\] = {-model.n_links - 1} is out of"),
        ([[0, 1]], TypeError, r"rows\[0\] must be an integer index"),
    ]:
        with pytest.raises(error, match=match):
            tc.torque_jacobian(model, q, qd, qdd, rows=bad)
        with pytest.raises(error, match=match.replace("rows", "links").replace(
                "joints", "links")):
            tc.joint_wrench_jacobian(model, q, qd, qdd, links=bad)
    with pytest.raises(IndexError, match="joint = 7 is out of range"):
        model.joint_dofs(7)
    with pytest.raises(IndexError, match="rows = 99 is out of range"):
        tc.layers.TorqueJacobian(model, rows=99)           # at construction, not forward
    with pytest.raises(KeyError, match="not a moving joint"):
        tc.layers.TorqueJacobian(model, rows="nope")
    layer = tc.layers.TorqueJacobian(model, rows=[-1, model.joint_names[0]])
    assert layer.rows == [model.n_links - 1, 0]


def test_frames_and_kinematics_arguments_are_checked():
    model = mixed_tree()
    other = spherical_chain()
    q, _, _ = random_state(model, seed=4, batch=(2,))
    kin = tc.forward_kinematics(model, q)
    name = sorted(model.frames)[0]
    one = tc.frame_motion(model, kin, name)             # a single name, as the layer takes
    assert torch.equal(one.p, tc.frame_motion(model, kin, [name]).p)
    for bad, error, match in [
        ([], ValueError, "frames must name at least one frame"),
        (None, TypeError, "frames must be a frame name or a sequence of them, got None"),
        (5, TypeError, "frames must be a frame name or a sequence"),
        (["nope"], KeyError, r"frames: unknown frame names \['nope'\]"),
    ]:
        with pytest.raises(error, match=match):
            tc.frame_motion(model, kin, bad)
        if bad is not None:                            # the layer's None: all links
            with pytest.raises(error, match=match):
                tc.layers.ForwardKinematics(model, bad)
    # kinematics of another model (it silently read the wrong links), or not kinematics
    q_other, _, _ = random_state(other, seed=4, batch=(2,))
    with pytest.raises(ValueError, match=rf"kin must be of model .*{model.n_links} links"):
        tc.frame_motion(model, tc.forward_kinematics(other, q_other), [name])
    with pytest.raises(ValueError, match="kin must be of model"):
        tc.composite_blocks(model, tc.forward_kinematics(model.to(torch.float32), q.float()))
    with pytest.raises(TypeError, match="kin must be the Kinematics of forward_kinematics"):
        tc.composite_blocks(model, None)


def test_model_argument_must_be_a_model():
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=6)
    module = tc.layers.ModelModule(model)
    kin = tc.forward_kinematics(model, q, qd, qdd)
    frame = next(iter(model.frames))
    for fn in (tc.forward_kinematics, tc.inverse_dynamics, tc.torque_jacobian,
               tc.mass_matrix, tc.center_of_mass,
               lambda m, q: tc.coordinate_jet(m, q, qd, qdd),
               # these read the model before their state checks (an AttributeError)
               lambda m, q: tc.frame_motion(m, kin, frame),
               lambda m, q: tc.frame_motion_jacobian(m, frame, q),
               lambda m, q: tc.classical_acceleration_jacobian(m, frame, q),
               lambda m, q: tc.composite_blocks(m, kin),
               lambda m, q: tc.forward_dynamics(m, q, qd, qdd),
               lambda m, q: tc.forward_dynamics_derivatives(m, q, qd, qdd),
               lambda m, q: tc.simulation.mass_matrix_from_kinematics(m, kin)):
        with pytest.raises(TypeError, match=r"got ModelModule; call module\.model\(\)"):
            fn(module, q)
        with pytest.raises(TypeError, match="model must be a torchcmtm.Model, got NoneType"):
            fn(None, q)
    with pytest.raises(TypeError, match="model must be a torchcmtm.Model, got str"):
        tc.layers.ModelModule("ur5")
    with pytest.raises(TypeError, match=r"got str; load a URDF with torchcmtm\.Model\.from_urdf"):
        tc.inverse_dynamics("ur5_robot.urdf", q)


def test_pinocchio_objects_get_conversion_hints():
    import pinocchio as pin

    model = mixed_tree()                      # a free root, a spherical joint: quaternions
    pm = pin.buildSampleModelManipulator()
    with pytest.raises(TypeError, match=r"got pinocchio\.\S*Model; convert a Pinocchio model "
                                        r"with torchcmtm\.Model\.from_pinocchio\(pm\)"):
        tc.inverse_dynamics(pm, torch.zeros(model.nq, dtype=torch_f64))
    q = random_state(model, seed=2)[0]
    q_pin = model.q_to_pinocchio(q)
    assert q_pin.shape[-1] != model.nq
    with pytest.raises(ValueError, match=r"size of Pinocchio's configuration .* "
                                         r"model\.q_from_pinocchio\(q\) converts it"):
        tc.inverse_dynamics(model, q_pin)
    torch.testing.assert_close(tc.inverse_dynamics(model, model.q_from_pinocchio(q_pin)).tau,
                               tc.inverse_dynamics(model, q).tau, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError) as info:                  # no hint for a velocity
        tc.inverse_dynamics(model, q, torch.zeros(q_pin.shape[-1], dtype=torch_f64))
    assert "Pinocchio" not in str(info.value)


@pytest.mark.parametrize("layer", ["InverseDynamics", "ForwardKinematics", "TorqueJacobian",
                                   "ForwardDynamics"])
def test_layers_name_their_own_conversion(layer):
    model = mixed_tree()
    q, qd, qdd = (x.float() for x in random_state(model, seed=3))
    module = getattr(tc, layer)(model)
    model.to(dtype=torch.float32)            # converting the caller's model does not help
    with pytest.raises(TypeError, match=r"q has dtype torch\.float32 on cpu, but the layer's "
                                        r"model has torch\.float64 on cpu; convert the layer "
                                        r"\(layer\.to\(torch\.float32\)\) or the inputs"):
        module(q, qd, qdd)
    module.to(torch.float32)
    module(q, qd, qdd)
    for bad in (None, 5, ["mass", 3]):
        with pytest.raises(TypeError, match="learnable must be a parameter name"):
            tc.layers.ModelModule(model, learnable=bad)


def test_option_flags_must_be_bools():
    """A truthy string such as "false" must not switch an option on."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=10)
    for call, name in [
        (lambda: tc.layers.InverseDynamics(model, analytical_grad="false"), "analytical_grad"),
        (lambda: tc.layers.InverseDynamics(model, return_wrenches=1), "return_wrenches"),
        (lambda: tc.inverse_dynamics_ad(model, q, qd, qdd, analytical_grad="no"),
         "analytical_grad"),
        (lambda: tc.inverse_dynamics_ad(model, q, qd, qdd, return_wrenches="yes"),
         "return_wrenches"),
        (lambda: tc.ForwardDynamics(model, analytical_grad=None), "analytical_grad"),
        (lambda: tc.forward_dynamics_ad(model, q, qd, qdd, analytical_grad=0), "analytical_grad"),
        (lambda: tc.rollout(model, q, qd, qdd[None], 0.01, analytical_grad="true"),
         "analytical_grad"),
    ]:
        with pytest.raises(TypeError, match=f"{name} must be a bool, got"):
            call()
    from torchcmtm.urdf import read_urdf

    with pytest.raises(TypeError, match="check_inertia must be a bool"):
        read_urdf("<robot name='r'><link name='a'/></robot>", check_inertia="no")


def test_coordinate_jet_checks_its_state():
    model = mixed_tree()                               # free root and a spherical joint
    q, qd, qdd = random_state(model, seed=7, batch=(3,))
    wide = torch.cat((qd, qd[..., :1]), -1)
    with pytest.raises(ValueError, match=rf"qd must have shape \(\*B, {model.nv}\)"):
        tc.coordinate_jet(model, q, wide, qdd)
    with pytest.raises(TypeError, match="q has dtype torch.float32"):
        tc.coordinate_jet(model, q.float(), qd, qdd)
    with pytest.raises(TypeError, match="q must be a torch.Tensor"):
        tc.coordinate_jet(model, q.tolist(), qd, qdd)
    with pytest.raises(ValueError, match="qdot must have shape"):
        tc.velocity_from_qdot(model, q, qd[..., :3], qdd)   # the caller's argument names
    q = q.clone()
    q[0, 0] = float("nan")
    with tc.check_finite(), pytest.raises(ValueError, match="q contains NaN"):
        tc.coordinate_jet(model, q, qd, qdd)


@pytest.mark.parametrize("multi_dof", [True, False])
def test_velocity_from_qdot_returns_new_tensors(multi_dof):
    """Without spherical or free joints nothing is converted: the results were the callers'
    rates themselves (broadcast views), so writing into them changed the caller's tensors."""
    model = mixed_tree() if multi_dof else torch_model("ur5")
    q, qdot, qddot = random_state(model, seed=8, batch=(3,))
    qdot_row, before = qdot[0], qdot.clone()                        # one row, broadcast
    qd, qdd = tc.velocity_from_qdot(model, q, qdot_row, qddot)
    assert qd.shape == qdd.shape == (3, model.nv)
    for out, given in ((qd, qdot), (qdd, qddot)):
        assert out.untyped_storage().data_ptr() != given.untyped_storage().data_ptr()
    qd.mul_(2)
    qdd.mul_(2)
    assert torch.equal(qdot, before)


def test_gravity_f_ext_and_grad_batches_are_checked():
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=8, batch=(4,))
    L = model.n_links
    for fn in (lambda **kw: tc.inverse_dynamics(model, q, qd, qdd, **kw),
               lambda **kw: tc.torque_jacobian(model, q, qd, qdd, **kw),
               lambda **kw: tc.joint_wrench_jacobian(model, q, qd, qdd, **kw),
               lambda **kw: tc.torque_vjp(model, q, qd, qdd, torch.ones_like(qd), **kw)):
        with pytest.raises(ValueError, match=r"f_ext has batch shape \(5,\), which does not "
                                             r"broadcast with the batch shape \(4,\)"):
            fn(f_ext=_f64(5, L, 6))
        with pytest.raises(ValueError, match=r"gravity has batch shape \(3,\)"):
            fn(gravity=_f64(3, 3))
        with pytest.raises(TypeError, match="gravity must be a tensor or a sequence of 3 "
                                            "numbers, got 'down'"):
            fn(gravity="down")
    for fn in (tc.link_motion_jacobian, tc.joint_torque_regressor, tc.joint_wrench_regressor):
        with pytest.raises(ValueError, match=r"gravity has batch shape \(5,\)"):
            fn(model, q, qd, qdd, gravity=_f64(5, 3))
    with pytest.raises(ValueError, match=r"^q, qd and the model's parameters have batch "
                                         r"shapes that do not broadcast: q \(4,\), qd \(3,\)"):
        tc.forward_kinematics(model, q, qd[:3])
    with pytest.raises(ValueError, match=r"grad has batch shape \(3,\)"):
        tc.torque_vjp(model, q, qd, qdd, _f64(3, model.nv))
    with pytest.raises(TypeError, match="grad must be a tensor or a sequence"):
        tc.torque_vjp(model, q, qd, qdd, None)
    with tc.check_finite(), pytest.raises(ValueError, match="f_ext contains NaN"):
        tc.inverse_dynamics(model, q, qd, qdd, f_ext=torch.full((L, 6), float("nan"),
                                                                 dtype=torch_f64))


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_external_wrenches_may_extend_the_state_batch(coords):
    """f_ext (2, 4, L, 6) with a (4, n) state: every function gives what the state expanded
    to (2, 4, n) gives (the Jacobians and the analytical backward once failed on it)."""
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=9, batch=(4,))
    f_ext = _f64(2, 4, model.n_links, 6)
    big = [x.expand(2, 4, -1) for x in (q, qd, qdd)]
    for fn in (tc.torque_jacobian, tc.joint_wrench_jacobian):
        got = fn(model, q, qd, qdd, coords=coords, f_ext=f_ext)
        ref = fn(model, *big, coords=coords, f_ext=f_ext)
        assert got.dq.shape[:2] == (2, 4)
        assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(got, ref))
    w = _f64(model.nv)
    got = tc.torque_vjp(model, q, qd, qdd, w, coords=coords, f_ext=f_ext)
    ref = tc.torque_vjp(model, *big, w, coords=coords, f_ext=f_ext)
    assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(got, ref))
    grads = []
    for analytical in (True, False):
        layer = tc.layers.InverseDynamics(model, coords=coords, analytical_grad=analytical)
        x = [t.clone().requires_grad_() for t in (q, qd, qdd)]
        tau = layer(*x, f_ext=f_ext)
        assert tau.shape == (2, 4, model.nv)
        grads.append(torch.autograd.grad((tau * _f64(*tau.shape)).sum(), x))
    assert all(torch.allclose(a, b, rtol=0, atol=1e-11) for a, b in zip(*grads))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_child_forked_while_a_cache_lock_is_held_does_not_hang():
    """A fork while another thread holds a cache's lock (it is inserting an entry) gives the
    child fresh locks, so its first cache miss (a new dtype's structure tables) does not
    wait forever on a lock no thread of its own will release."""
    from torchcmtm import model as model_module

    model = mixed_tree()
    lock = model_module._STRUCTURES._lock
    with lock:                                    # as a parent thread in the insert block
        pid = os.fork()
        if pid == 0:                              # child: exit code 0 if the miss returns
            signal.alarm(20)
            try:
                model_module._STRUCTURES._entries.clear()             # a miss for certain
                model.to(torch.float32)
                os._exit(0)
            except BaseException:
                os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_gravity_sequences_are_converted_once_and_match_tensors(monkeypatch):
    """A flat gravity sequence is converted once per dtype and device (cached, made outside
    inference mode); nested sequences (per-sample gravity) are converted each call.  All
    give the results of the equivalent tensor."""
    from torchcmtm import _checks

    monkeypatch.setattr(_checks, "_SEQUENCES", SharedCache(64))
    model = mixed_tree()
    q, qd, qdd = random_state(model, seed=31, batch=(2,))
    with torch.inference_mode():
        first = _checks.as_vector("gravity", (0.0, 0.0, -9.81), model, 3)
    again = _checks.as_vector("gravity", [0.0, 0.0, -9.81], model, 3)
    assert again is first and not again.is_inference()
    assert torch.equal(again, torch.tensor([0.0, 0.0, -9.81], dtype=torch_f64))
    assert _checks.as_vector("gravity", (0, 0, -9.81), model.to(torch.float32), 3).dtype \
        == torch.float32
    idx = _checks.constant_tensor([2, 0], torch.long, torch.device("cpu"))
    assert idx is _checks.constant_tensor((2, 0), torch.long, torch.device("cpu"))
    assert idx.tolist() == [2, 0] and idx.dtype == torch.long
    assert torch.equal(_checks.as_vector("gravity", np.array([0.0, 0.0, -9.81]), model, 3),
                       first)
    # keys tell -0.0 from 0.0; what torch.as_tensor refuses stays refused
    signed = _checks.as_vector("gravity", (-0.0, 0.0, -9.81), model, 3)
    assert torch.signbit(signed).tolist() == [True, False, True]
    assert not torch.signbit(_checks.as_vector("gravity", (0.0, 0.0, -9.81), model, 3)[0])
    for bad in ({0.0, 1.0, -9.81}, (1 + 0j, 0, 0)):
        with pytest.raises(TypeError):
            _checks.as_vector("gravity", bad, model, 3)
    per_sample = [[0.0, 0.0, -9.81], [0.5, 0.0, -9.0]]
    ref = tc.inverse_dynamics(model, q, qd, qdd, gravity=torch.tensor(per_sample,
                                                                      dtype=torch_f64)).tau
    assert torch.equal(tc.inverse_dynamics(model, q, qd, qdd, gravity=per_sample).tau, ref)
    q = q.requires_grad_(True)
    (g,) = torch.autograd.grad(tc.inverse_dynamics(model, q, qd, qdd, gravity=(0, 0, -9.81))
                               .tau.sum(), q)
    (g_ref,) = torch.autograd.grad(tc.inverse_dynamics(model, q, qd, qdd, gravity=torch.tensor(
        [0, 0, -9.81], dtype=torch_f64)).tau.sum(), q)
    assert torch.equal(g, g_ref)


def test_gravity_and_f_ext_batches_that_conflict_are_named():
    """With an unbatched state, gravity (3, 3) and f_ext (2, L, 6) gave torch's raw broadcast
    error; f_ext is now checked against the batch that gravity adds."""
    model = torch_model("ur5")
    q, qd, qdd = random_state(model, seed=5)
    gravity = torch.zeros(3, 3, dtype=torch.float64)
    f_ext = torch.zeros(2, model.n_links, 6, dtype=torch.float64)
    match = r"f_ext has batch shape \(2,\), which does not broadcast with the batch shape \(3,\)"
    for fn in (tc.inverse_dynamics, tc.torque_jacobian, tc.joint_wrench_jacobian):
        with pytest.raises(ValueError, match=match):
            fn(model, q, qd, qdd, gravity=gravity, f_ext=f_ext)


def test_selections_refuse_arrays_and_bytes_by_name():
    """NumPy arrays that are not integer scalars raised NumPy's own message, and bytes were
    read as a sequence of indices; a link name given as a joint names the link's joint."""
    model = torch_model("ur5")
    q, qd, qdd = random_state(model, seed=4)
    for bad, match in [(np.array([[0, 1]]), r"rows\[0\] must be an integer index, got an "
                                             r"array of shape \(2,\)"),
                       (np.array(1.5), r"rows must be an integer index, got an array of "
                                       r"shape \(\) and dtype float64"),
                       (b"\x00\x01", "rows must be an index, a name or an ordered sequence "
                                     "of them, got bytes"),
                       (memoryview(b"\x00"), "rows must be an index, a name or an ordered "
                                              "sequence of them, got memoryview")]:
        with pytest.raises(TypeError, match=match):
            tc.torque_jacobian(model, q, qd, qdd, rows=bad)
    got = tc.torque_jacobian(model, q, qd, qdd, rows=[np.int64(1), np.array(2)])
    ref = tc.torque_jacobian(model, q, qd, qdd, rows=[1, 2])
    assert all(torch.equal(a, b) for a, b in zip(got, ref))
    with pytest.raises(KeyError, match="'shoulder_link' is the link of joint "
                                       "'shoulder_pan_joint'"):
        tc.torque_jacobian(model, q, qd, qdd, rows="shoulder_link")
