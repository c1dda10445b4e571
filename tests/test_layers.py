"""Tests for :mod:`torchcmtm.layers`: modules, the analytical-backward Function, torch.func."""

from __future__ import annotations

import copy
import warnings

import pytest
import robots as rb
import torch
import torch.autograd.forward_ad as fwAD
from torch import nn
from torch.autograd import gradcheck
from torch.func import functional_call, grad, hessian, jacfwd, jacrev, vmap

import torchcmtm as tc
from torchcmtm._cache import SharedCache
from torchcmtm.layers import (
    ForwardKinematics,
    InverseDynamics,
    ModelModule,
    TorqueJacobian,
    inverse_dynamics_ad,
)
from torchcmtm.spatial import so3_exp

F64 = torch.float64
COORDS = ("tangent", "q")


# --------------------------------------------------------------------------- models and states


def _build(specs, floating: bool, seed: int) -> tc.Model:
    """A ModelBuilder tree with random offsets and physical (positive definite, triangle
    inequality) inertias."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=F64)

    def body():                          # principal moments from second moments s
        s = 0.02 + 0.05 * torch.rand(3, generator=g, dtype=F64)
        Q = so3_exp(rnd(3))
        return dict(mass=1.0 + float(rnd(()).abs()), com=0.1 * rnd(3),
                    inertia=Q @ torch.diag(s.sum() - s) @ Q.T)

    b = tc.ModelBuilder()
    b.add_root("base", floating=floating, **body())
    for name, parent, child, kind in specs:
        b.add_joint(name, parent, child, kind, axis=rnd(3), p=0.3 * rnd(3), R=so3_exp(rnd(3)),
                    **body())
    b.add_frame("tool", specs[-1][2], p=(0.1, 0.0, 0.05))
    return b.build()


# free root, then revolute, spherical, prismatic joints on two branches: nv = 15
TREE = _build([("j1", "base", "l1", "revolute"), ("j2", "l1", "l2", "spherical"),
               ("j3", "base", "l3", "prismatic"), ("j4", "l3", "l4", "spherical"),
               ("j5", "l2", "l5", "revolute")], floating=True, seed=0)
CHAIN = _build([(f"s{i}", "base" if i == 0 else f"c{i - 1}", f"c{i}", "spherical")
                for i in range(5)], floating=False, seed=1)
MODELS = {"tree": TREE, "chain": CHAIN}


def randn(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


def state(model: tc.Model, batch=(), seed: int = 0, requires_grad: bool = False):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch + (model.nv,), generator=g, dtype=F64)
                 .requires_grad_(requires_grad) for _ in range(3))


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1.0))


def grads(module, inputs, extra=(), cotangent_seed: int = 1):
    """Gradients of a random linear functional of the outputs w.r.t. inputs (and ``extra``)."""
    out = module(*inputs)
    out = out if isinstance(out, tuple) else (out,)
    g = torch.Generator().manual_seed(cotangent_seed)
    loss = sum((torch.randn(o.shape, generator=g, dtype=F64).to(o) * o).sum() for o in out)
    return torch.autograd.grad(loss, [x for x in inputs if x.requires_grad] + list(extra))


# --------------------------------------------------------------------------- values


@pytest.mark.parametrize("coords", COORDS)
def test_inverse_dynamics_module_equals_functional(coords):
    q, qd, qdd = state(TREE, (3,))
    f_ext = randn(3, TREE.n_links, 6)
    v, a = (qd, qdd) if coords == "tangent" else tc.velocity_from_qdot(TREE, q, qd, qdd)
    ref = tc.inverse_dynamics(TREE, q, v, a, f_ext=f_ext)
    for analytical in (True, False):
        tau, f = InverseDynamics(TREE, coords=coords, analytical_grad=analytical,
                                 return_wrenches=True)(q, qd, qdd, f_ext)
        assert torch.equal(tau, ref.tau) and torch.equal(f, ref.f_joint)
        tau = InverseDynamics(TREE, coords=coords, analytical_grad=analytical)(q, qd, qdd, f_ext)
        assert torch.equal(tau, ref.tau)


def test_kinematics_and_jacobian_modules_equal_functional():
    q, qd, qdd = state(TREE, (2,))
    kin = tc.forward_kinematics(TREE, q, qd, qdd)
    assert all(torch.equal(a, b) for a, b in zip(ForwardKinematics(TREE)(q, qd, qdd), kin))
    fm = ForwardKinematics(TREE, ["tool"])
    ref = tc.frame_motion(TREE, kin, ["tool"])
    assert all(torch.equal(a, b) for a, b in zip(fm(q, qd, qdd), ref))
    assert torch.equal(fm.position(q), ref.p)
    J = TorqueJacobian(TREE, rows=["j2", "j5"])(q, qd, qdd)
    ref = tc.torque_jacobian(TREE, q, qd, qdd, rows=["j2", "j5"])
    assert all(torch.equal(a, b) for a, b in zip(J, ref))


def test_torque_jacobian_module_q_coords_is_the_jacobian_of_the_q_layer():
    q, qd, qdd = state(TREE, seed=3)
    J = TorqueJacobian(TREE, coords="q")(q, qd, qdd)
    ref = jacrev(InverseDynamics(TREE, coords="q", analytical_grad=False), argnums=(0, 1, 2))(
        q, qd, qdd)
    assert max(rel(a, b) for a, b in zip(J, ref)) < 1e-12


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("coords", COORDS)
def test_gradcheck(name, coords):
    model = MODELS[name]
    x = state(model, seed=4, requires_grad=True)
    assert gradcheck(lambda *s: inverse_dynamics_ad(model, *s, coords=coords), x)


def test_gradcheck_wrenches_parameters_fext_gravity():
    """Every input of the Function at once: state, gravity, f_ext and all model parameters."""
    q, qd, qdd = state(TREE, seed=5, requires_grad=True)
    f_ext = randn(TREE.n_links, 6).requires_grad_()
    gravity = torch.tensor([0.3, -0.2, -9.8], dtype=F64, requires_grad=True)
    params = [t.detach().clone().requires_grad_() for t in TREE.parameters().values()]

    def fn(q, qd, qdd, gravity, f_ext, *p):
        model = TREE.replace(**dict(zip(TREE.parameters(), p)))
        return inverse_dynamics_ad(model, q, qd, qdd, gravity=gravity, f_ext=f_ext, coords="q",
                                   return_wrenches=True)

    assert gradcheck(fn, (q, qd, qdd, gravity, f_ext, *params), fast_mode=True)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("coords", COORDS)
@pytest.mark.parametrize("wrenches", [False, True])
def test_analytical_backward_equals_autograd(name, coords, wrenches):
    model = MODELS[name]
    x = state(model, (4,), seed=6, requires_grad=True)
    out = InverseDynamics(model, coords=coords)(*x)
    assert type(out.grad_fn).__name__ == "InverseDynamicsFunctionBackward"
    ga, gp = (grads(InverseDynamics(model, coords=coords, return_wrenches=wrenches,
                                    analytical_grad=analytical), x) for analytical in (True, False))
    assert max(rel(a, b) for a, b in zip(ga, gp)) < 1e-12


@pytest.mark.parametrize("coords", COORDS)
def test_broadcast_batches_get_input_shaped_gradients(coords):
    q = randn(4, 1, TREE.nv, seed=1).requires_grad_()
    qd = randn(3, TREE.nv, seed=2).requires_grad_()
    qdd = randn(TREE.nv, seed=3).requires_grad_()
    ga, gp = (grads(InverseDynamics(TREE, coords=coords, analytical_grad=a), (q, qd, qdd))
              for a in (True, False))
    assert [g.shape for g in ga] == [q.shape, qd.shape, qdd.shape]
    assert max(rel(a, b) for a, b in zip(ga, gp)) < 1e-12


def test_batched_model_parameters():
    """Two robots (batched masses) at one state: gradients reduce to the inputs' shapes."""
    robot = ModelModule(TREE.replace(mass=TREE.mass * torch.tensor([[1.0], [2.0]], dtype=F64)),
                        learnable=("mass",))
    x = state(TREE, seed=16, requires_grad=True)
    ga, gp = (grads(InverseDynamics(robot, analytical_grad=a), x, [robot.mass])
              for a in (True, False))
    assert [g.shape for g in ga] == [x[0].shape] * 3 + [robot.mass.shape]
    assert max(rel(a, b) for a, b in zip(ga, gp)) < 1e-12


@pytest.mark.parametrize("coords", COORDS)
def test_learnable_parameters_and_fext_gradients_equal_autograd(coords):
    """Every parameter learnable, rotor inertias included (non-zero, on every DoF type)."""
    tree = TREE.replace(armature=torch.linspace(0.05, 0.5, TREE.nv, dtype=F64))
    robot = ModelModule(tree, learnable=("mass", "com", "inertia", "p_off", "R_off",
                                         "armature"))
    assert {n for n, _ in robot.named_parameters()} == set(TREE.parameters())
    x = state(TREE, (4,), seed=7, requires_grad=True)
    f_ext = randn(4, TREE.n_links, 6).requires_grad_()
    results = []
    for analytical in (True, False):
        robot.zero_grad()
        for wrenches in (False, True):
            layer = InverseDynamics(robot, coords=coords, return_wrenches=wrenches,
                                    analytical_grad=analytical)
            out = layer(*x, f_ext)
            tau, f = out if wrenches else (out, torch.zeros(()))
            (tau.square().sum() + f.square().sum()).backward()
        results.append([p.grad.clone() for p in [*robot.parameters(), *x, f_ext]])
        for t in (*x, f_ext):
            t.grad = None
    names = [n for n, _ in robot.named_parameters()]
    assert results[0][names.index("mass")].abs().min() > 0  # every mass gets a gradient
    assert results[0][names.index("armature")].abs().min() > 0
    assert max(rel(a, b) for a, b in zip(*results)) < 1e-12


@pytest.mark.parametrize("coords", COORDS)
def test_backward_from_saved_forward_state_equals_recomputed(coords):
    """The first-order backward starts from the poses (and jet) that the forward saved; with
    create_graph it recomputes them from the inputs, differentiably: the same numbers."""
    x = state(TREE, (3,), seed=11, requires_grad=True)
    layer = InverseDynamics(TREE, coords=coords)
    g1 = torch.autograd.grad(layer(*x).square().sum(), x)
    g2 = torch.autograd.grad(layer(*x).square().sum(), x, create_graph=True)
    assert all(torch.equal(a, b) for a, b in zip(g1, g2))
    assert all(b.requires_grad for b in g2) and not any(a.requires_grad for a in g1)


@pytest.mark.parametrize("coords", COORDS)
def test_double_backward_hessian_equals_autograd(coords):
    q, qd, qdd = state(CHAIN, seed=8)
    v = randn(CHAIN.nv)

    def hessian(analytical):
        layer = InverseDynamics(CHAIN, coords=coords, analytical_grad=analytical)
        H = jacrev(jacrev(lambda x: layer(x, qd, qdd).square().sum()))(q)
        x = q.clone().requires_grad_()
        g, = torch.autograd.grad(layer(x, qd, qdd).square().sum(), x, create_graph=True)
        Hv, = torch.autograd.grad(g @ v, x)
        return H, Hv

    (H, Hv), (H_ref, Hv_ref) = hessian(True), hessian(False)
    assert rel(H, H_ref) < 1e-12 and rel(Hv, Hv_ref) < 1e-12 and rel(H @ v, Hv_ref) < 1e-12


# --------------------------------------------------------------------------- torch.func


@pytest.mark.parametrize("coords", COORDS)
def test_vmap_and_jacrev(coords):
    q, qd, qdd = state(TREE, (3,), seed=9)
    layer = InverseDynamics(TREE, coords=coords)
    plain = InverseDynamics(TREE, coords=coords, analytical_grad=False)
    assert rel(vmap(layer)(q, qd, qdd), layer(q, qd, qdd)) < 1e-14
    jac = vmap(jacrev(layer, argnums=(0, 1, 2)))(q, qd, qdd)
    ref = vmap(jacrev(plain, argnums=(0, 1, 2)))(q, qd, qdd)
    assert max(rel(a, b) for a, b in zip(jac, ref)) < 1e-12
    one = jacrev(layer, argnums=(0, 1, 2))(q[0], qd[0], qdd[0])
    assert max(rel(a, b[0]) for a, b in zip(one, ref)) < 1e-12
    # forward mode, and forward over reverse, differentiate the plain forward
    assert rel(jacfwd(layer)(q[0].clone().requires_grad_(True), qd[0], qdd[0]),
               ref[0][0]) < 1e-12
    H = hessian(lambda x: layer(x, qd[0], qdd[0]).sum())(q[0])
    H_ref = hessian(lambda x: plain(x, qd[0], qdd[0]).sum())(q[0])
    assert H.abs().max() > 0.1 and rel(H, H_ref) < 1e-12


@pytest.mark.parametrize("coords", ["tangent", "q"])
def test_analytical_gradients_off_symmetric_inertias(coords):
    """Where a learnable inertia goes after a gradient step (off the symmetric matrices, the
    model using its symmetric part): the analytical state and inertia gradients of
    inverse and forward dynamics equal plain autograd's, and the inertia's is symmetric."""
    q, qd, qdd = state(TREE, (2,), seed=31)
    g = torch.Generator().manual_seed(32)
    inertia = TREE.inertia + 0.01 * torch.randn(TREE.inertia.shape, generator=g, dtype=F64)
    w = torch.randn(2, TREE.nv, generator=g, dtype=F64)
    for fn in (tc.inverse_dynamics_ad, tc.forward_dynamics_ad):
        grads = []
        for analytical in (True, False):
            xs = [x.clone().requires_grad_(True) for x in (q, qd, qdd, inertia)]
            y = fn(TREE.replace(inertia=xs[3]), *xs[:3], coords=coords,
                   analytical_grad=analytical)
            grads.append(torch.autograd.grad((w * y).sum(), xs))
        for a, b in zip(*grads):
            assert rel(a, b) < 1e-12, fn.__name__
        assert rel(grads[0][3], grads[0][3].mT) < 1e-15


def test_forward_mode_around_torch_compile_with_learnable_parameters():
    """A compiled layer whose model parameters require grad, called with dual numbers
    (dynamo's ``eager`` backend: AOT autograd's own compiled Function, under inductor or
    ``aot_eager``, has no jvp when an input requires grad, with either backward)."""
    q, qd, qdd = state(TREE, (), seed=33)
    t = torch.randn(q.shape, generator=torch.Generator().manual_seed(34), dtype=F64)
    layer = InverseDynamics(ModelModule(TREE, learnable=("mass",)))
    torch._dynamo.reset()
    compiled = torch.compile(lambda x: layer(x, qd, qdd), backend="eager")
    with fwAD.dual_level():
        got = fwAD.unpack_dual(compiled(fwAD.make_dual(q, t))).tangent
    with fwAD.dual_level():
        want = fwAD.unpack_dual(layer(fwAD.make_dual(q, t), qd, qdd)).tangent
    assert want.abs().max() > 0 and rel(got, want) < 1e-13


def test_forward_mode_with_learnable_parameters():
    """jacfwd, jvp and forward_ad dual numbers through layers whose model parameters require
    grad (so that the analytical backward's Function would apply) equal plain autograd."""
    q, qd, qdd = state(TREE, (), seed=29)
    robot = ModelModule(TREE, learnable=("mass", "com"))
    layer = InverseDynamics(robot, coords="q")
    plain = InverseDynamics(robot, coords="q", analytical_grad=False)
    fd, fd_plain = (tc.ForwardDynamics(robot, analytical_grad=ad) for ad in (True, False))
    for f, ref in ((layer, plain), (fd, fd_plain)):
        J, J_ref = (jacfwd(g, argnums=(0, 1, 2))(q, qd, qdd) for g in (f, ref))
        assert max(rel(a, b) for a, b in zip(J, J_ref)) < 1e-12
        t = torch.randn(q.shape, generator=torch.Generator().manual_seed(30), dtype=F64)
        _, u = torch.func.jvp(lambda x, f=f: f(x, qd, qdd), (q,), (t,))
        assert rel(u, J_ref[0] @ t) < 1e-12
        with fwAD.dual_level():
            u = fwAD.unpack_dual(f(fwAD.make_dual(q, t), qd, qdd)).tangent
        assert rel(u, J_ref[0] @ t) < 1e-12
    # reverse mode still reaches the learnable parameters
    layer(q, qd, qdd).sum().backward()
    assert robot.mass.grad is not None and robot.mass.grad.abs().max() > 0


def test_caches_first_filled_inside_transforms_keep_plain_tensors(monkeypatch):
    """A layer meeting a new dtype (or device) first inside ``vmap(grad)`` / ``vmap(jacrev)``
    must not cache tables made at the transform's level (wrapped tensors) for the
    Function's forward, which runs below it, or for later calls."""
    caches = {(tc.model, "_STRUCTURES"): 256, (tc._checks, "_SEQUENCES"): 64,
              (tc.spatial, "_CONSTANTS"): 1024}
    for (module, name), size in caches.items():
        monkeypatch.setattr(module, name, SharedCache(size))
    q, qd, qdd = (x.float() for x in state(TREE, (3,), seed=19))
    robot = ModelModule(TREE, learnable=("mass",)).to(torch.float32)
    layer, plain = InverseDynamics(robot), InverseDynamics(robot, analytical_grad=False)
    g, g_ref = (vmap(grad(lambda x, a, b, f=f: f(x, a, b).sum()))(q, qd, qdd)
                for f in (layer, plain))
    J, J_ref = (vmap(jacrev(f))(q, qd, qdd) for f in (layer, plain))
    assert rel(g, g_ref) < 1e-5 and rel(J, J_ref) < 1e-5
    # a forward-over-reverse transform first meeting a gravity value, then reverse mode
    moon, model = (0.0, 0.0, -1.62), robot.model()
    hessian(lambda x: tc.inverse_dynamics(model, x, qd[0], qdd[0], gravity=moon).tau.sum()
            )(q[0])
    g, g_ref = (vmap(grad(lambda x, a, b, ad=ad: tc.inverse_dynamics_ad(
        model, x, a, b, gravity=moon, analytical_grad=ad).sum()))(q, qd, qdd)
        for ad in (True, False))
    assert rel(g, g_ref) < 1e-5
    # the constants first needed inside the transforms were stored (and are plain)
    assert any(key[2] == torch.float32 for key, _ in tc.spatial._CONSTANTS.items())
    for (module, name) in caches:
        for key, value in getattr(module, name).items():
            leaves = value.values() if isinstance(value, dict) else [value]
            for t in torch.utils._pytree.tree_leaves(list(leaves)):
                if isinstance(t, torch.Tensor):
                    assert not torch._C._functorch.is_functorch_wrapped_tensor(t), key


def test_layer_gravity_buffers_are_their_own(monkeypatch):
    """Each layer's ``gravity`` buffer is a copy: loading another state into it (in place)
    leaves the default gravity of every other call alone."""
    q, qd, qdd = state(TREE, (2,), seed=21)
    before = tc.inverse_dynamics(TREE, q, qd, qdd).tau
    for make in (InverseDynamics, TorqueJacobian, tc.ForwardDynamics):
        layer, moon = make(TREE), make(TREE, gravity=(0.0, 0.0, -1.62))
        layer.load_state_dict(moon.state_dict())
        assert torch.equal(layer.gravity, moon.gravity)
    assert torch.equal(tc.inverse_dynamics(TREE, q, qd, qdd).tau, before)


def test_analytical_backwards_refuse_differentiated_axes():
    """The analytical backwards do not differentiate the joint axes: asking for it raises
    rather than dropping the gradient; plain autograd gives it."""
    model = TREE.rebuilt()
    model.axis = TREE.axis.clone().requires_grad_(True)
    q, qd, qdd = state(TREE, (2,), seed=22, requires_grad=True)
    with pytest.raises(ValueError, match="model.axis requires grad"):
        tc.inverse_dynamics_ad(model, q, qd, qdd)
    with pytest.raises(ValueError, match="model.axis requires grad"):
        tc.forward_dynamics_ad(model, q, qd, qdd)
    tau = tc.inverse_dynamics_ad(model, q, qd, qdd, analytical_grad=False)
    (g,) = torch.autograd.grad(tau.sum(), model.axis)
    assert g.abs().sum() > 0


def test_non_tensor_f_ext_is_refused_by_the_layer_path():
    q, qd, qdd = state(TREE, (2,), seed=20)
    with pytest.raises(TypeError, match="f_ext must be a tensor"):
        tc.inverse_dynamics_ad(TREE, q, qd, qdd, f_ext=[[0.0] * 6] * TREE.n_links)


def test_func_grad_over_parameters_and_vmap_over_masses():
    robot = ModelModule(TREE, learnable=("mass", "com"))
    q, qd, qdd = state(TREE, (2,), seed=10)
    layers = [InverseDynamics(robot, analytical_grad=a) for a in (True, False)]
    params = dict(layers[0].named_parameters())

    def loss(layer):
        return lambda p: functional_call(layer, p, (q, qd, qdd)).square().sum()

    ga, gp = (torch.func.grad(loss(layer))(params) for layer in layers)
    assert max(rel(ga[k], gp[k]) for k in params) < 1e-12
    masses = robot.mass.detach() * torch.linspace(0.5, 2.0, 3, dtype=F64)[:, None]

    def tau_sum(layer):
        return lambda m: functional_call(layer, {"robot.mass": m}, (q, qd, qdd)).sum()

    ga, gp = (vmap(torch.func.grad(tau_sum(layer)))(masses) for layer in layers)
    assert ga.shape == masses.shape and rel(ga, gp) < 1e-12


# --------------------------------------------------------------------------- module plumbing


def test_float32_matches_float64():
    layer = InverseDynamics(ModelModule(TREE, learnable=("mass",)))
    layer32 = copy.deepcopy(layer).to(torch.float32)
    assert all(t.dtype == torch.float32 for t in layer32.state_dict().values()
               if t.is_floating_point())                   # not the int64 structure
    assert layer32.robot.model().dtype == torch.float32
    x = state(TREE, (4,), seed=11, requires_grad=True)
    x32 = tuple(t.detach().float().requires_grad_() for t in x)
    assert rel(layer32(*x32).double(), layer(*x)) < 2e-6  # observed 2e-7
    g64, g32 = grads(layer, x), grads(layer32, x32)
    assert max(rel(a.double(), b) for a, b in zip(g32, g64)) < 2e-5  # observed 2e-6


def test_state_dict_round_trip():
    layer = InverseDynamics(ModelModule(TREE, learnable=("mass",)), gravity=(0.0, 0.0, -1.0))
    with torch.no_grad():
        layer.robot.mass.mul_(1.5)
        layer.robot.p_off.add_(0.1)
        layer.gravity.copy_(torch.tensor([0.5, 0.0, -9.0]))
    sd = layer.state_dict()
    assert {"robot.mass", "robot.p_off", "robot.axis", "robot.frame_R", "gravity"} <= set(sd)
    fresh = InverseDynamics(ModelModule(TREE, learnable=("mass",)))
    x = state(TREE, (2,), seed=12)
    assert not torch.allclose(fresh(*x), layer(*x))
    fresh.load_state_dict(sd)
    assert torch.equal(fresh(*x), layer(*x))


def test_state_dict_of_another_structure_is_refused():
    """The structure is a buffer of the modules: a checkpoint of another robot whose
    tensors have the same shapes (here: other parents and joint types) is refused before
    the module's tensors are copied, also through torch.load(weights_only=True); one saved
    without it (before it was saved) loads unchecked.  The state dict stays all-tensor
    (functional_call takes it)."""
    import io

    model = rb.torch_model("ur5")
    other = tc.Model(model.joint_names, model.link_names, (-1, 0, 1, 0, 3, 4),   # same shapes
                     (tc.JointType.PRISMATIC,) * 6, *[getattr(model, n) for n in (
                         "axis", "R_off", "p_off", "mass", "com", "inertia")], model.frames,
                     model.q_lower, model.q_upper, model.v_limit, model.tau_limit,
                     (False,) * 6, model.name, model.armature)
    layer, theirs = InverseDynamics(model), InverseDynamics(other)
    buf = io.BytesIO()
    torch.save(theirs.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    before = layer.robot.mass.clone()
    sd["robot.mass"] = sd["robot.mass"] * 2                    # would change the module
    with pytest.raises(ValueError, match=r"ModelModule.load_state_dict: the checkpoint is of "
                                         r"another layout: parents: \[-1, 0, 1, 0, 3, 4\]"):
        layer.load_state_dict(sd)
    assert torch.equal(layer.robot.mass, before)
    same = InverseDynamics(model.replace(mass=model.mass * 2)).state_dict()
    layer.load_state_dict(same)
    assert torch.equal(layer.robot.mass, model.mass * 2)
    del same["robot.structure"]
    layer.load_state_dict(same)
    x = state(TREE, (2,), seed=13)
    tree = InverseDynamics(TREE)
    assert torch.equal(functional_call(tree, tree.state_dict(), x), tree(*x))
    renamed = InverseDynamics(TREE.replace()).state_dict()
    renamed["robot.structure"] = renamed["robot.structure"].clone()
    renamed["robot.structure"][-1] += 1                        # as another digest of names
    with pytest.raises(ValueError, match="another layout: the joint, link or frame names"):
        tree.load_state_dict(renamed)
    # one URDF through both loaders: the same joints and links, other frames
    with pytest.warns(UserWarning, match="massless: world"):
        ur5 = tc.Model.from_urdf(str(rb.urdf_path("ur5")))
    urdf = tc.ModelModule(ur5, learnable=("mass",))
    pin = tc.ModelModule(rb.torch_model("ur5"), learnable=("mass",))
    assert urdf.model().joint_names == pin.model().joint_names
    with pytest.raises(ValueError, match="from_urdf and Model.from_pinocchio give one URDF"):
        pin.load_state_dict(urdf.state_dict())


def test_inputs_and_model_not_mutated():
    model = copy.deepcopy(TREE)
    before = {k: v.clone() for k, v in model.parameters().items()}
    robot = ModelModule(model, learnable=("mass", "p_off"))
    x = state(TREE, (2,), seed=13, requires_grad=True)
    f_ext = randn(2, TREE.n_links, 6)
    copies = [t.detach().clone() for t in (*x, f_ext)]
    for coords in COORDS:
        layer = InverseDynamics(robot, coords=coords, return_wrenches=True)
        tau, f = layer(*x, f_ext)
        (tau.sum() + f.sum()).backward()
    torch.optim.SGD(robot.parameters(), lr=0.1).step()
    assert all(torch.equal(a, b) for a, b in zip((*x, f_ext), copies))
    assert all(torch.equal(model.parameters()[k], v) for k, v in before.items())
    assert not torch.equal(robot.mass, before["mass"])


def test_forward_kinematics_position_gradcheck():
    fk = ForwardKinematics(TREE, "tool")
    q = state(TREE, seed=14, requires_grad=True)[0]
    assert gradcheck(fk.position, (q,))


def test_bad_arguments():
    with pytest.raises(ValueError, match="coords"):
        InverseDynamics(TREE, coords="euler")
    with pytest.raises(ValueError, match="coords"):
        TorqueJacobian(TREE, coords="euler")
    with pytest.raises(ValueError, match="coords"):
        inverse_dynamics_ad(TREE, torch.zeros(TREE.nq, dtype=F64), coords="euler")
    with pytest.raises(ValueError, match="learnable"):
        ModelModule(TREE, learnable=("masses",))
    with pytest.raises(TypeError, match="model"):
        InverseDynamics("panda.urdf")
    with pytest.raises(KeyError, match="frames"):
        ForwardKinematics(TREE, ["nope"])
    with pytest.raises(TypeError, match="dtype"):
        InverseDynamics(TREE)(torch.zeros(TREE.nq, dtype=torch.float32))


def test_torque_jacobian_layer_rows_in_both_coordinates():
    """TorqueJacobian(rows=...) gives those joints' rows of the Jacobian of the layer by
    plain autograd (jacrev), in q coordinates too."""
    q, qd, qdd = state(TREE, seed=36)
    rows = ["j1", "j4", "root_joint"]
    dofs = [d for name in rows for d in TREE.joint_dofs(name)]
    ref = jacrev(InverseDynamics(TREE, coords="q", analytical_grad=False),
                 argnums=(0, 1, 2))(q, qd, qdd)
    J = TorqueJacobian(TREE, coords="q", rows=rows)(q, qd, qdd)
    assert all(a.shape == (len(dofs), TREE.nv) for a in J)
    assert max(rel(a, b[dofs]) for a, b in zip(J, ref)) < 1e-12
    full = TorqueJacobian(TREE)(q, qd, qdd)
    assert max(rel(a, b[dofs])
               for a, b in zip(TorqueJacobian(TREE, rows=rows)(q, qd, qdd), full)) < 1e-14


@pytest.mark.parametrize("coords", COORDS)
def test_wrench_outputs_come_from_the_analytical_backward(coords):
    """With return_wrenches=True both outputs are those of the analytical-backward Function
    (the gradient tests compare it with plain autograd, so they could not tell if it were
    bypassed)."""
    x = state(TREE, (2,), seed=37, requires_grad=True)
    for analytical in (True, False):
        tau, f = InverseDynamics(TREE, coords=coords, return_wrenches=True,
                                 analytical_grad=analytical)(*x)
        names = {type(t.grad_fn).__name__ for t in (tau, f)}
        assert (names == {"InverseDynamicsFunctionBackward"}) == analytical, names


def test_q_coordinate_jacobians_near_angle_two_pi_stay_at_rounding():
    """At rotation angle 2 pi - 1e-4, where J_r is nearly singular, TorqueJacobian(coords="q")
    and the wrench backward chain through the jet of the given rates: they equal plain
    autograd to rounding (recovering qdot from psi instead lost digits: 5.6e-9 here)."""
    axis = torch.tensor([0.48, -0.6, 0.64], dtype=F64)
    q = torch.cat([(2 * torch.pi - 1e-4) * axis if i < 5 else torch.zeros(0, dtype=F64)
                   for i in range(5)])
    _, qd, qdd = state(CHAIN, seed=30)
    ref = jacrev(InverseDynamics(CHAIN, coords="q", analytical_grad=False),
                 argnums=(0, 1, 2))(q, qd, qdd)
    J = TorqueJacobian(CHAIN, coords="q")(q, qd, qdd)
    assert max(rel(a, b) for a, b in zip(J, ref)) < 1e-13
    x = tuple(t.clone().requires_grad_() for t in (q, qd, qdd))
    got, want = (grads(InverseDynamics(CHAIN, coords="q", return_wrenches=True,
                                       analytical_grad=a), x) for a in (True, False))
    assert max(rel(a, b) for a, b in zip(got, want)) < 1e-13


def test_q_coordinate_jacobians_with_batches_of_parameters_and_loads():
    """The layers' q-coordinate Jacobians expand the state to the batch that the model's
    parameters and f_ext add: per sample equal to the Jacobian of the plain layer; a
    conflicting batch is refused by name."""
    scale = torch.tensor([[1.0], [1.5]], dtype=F64)
    model = CHAIN.replace(mass=CHAIN.mass * scale)                        # batch (2,)
    q, qd, qdd = (x * 0.5 for x in state(CHAIN, seed=34))
    f_ext = randn(3, 1, CHAIN.n_links, 6, seed=35)                        # batch (3, 1)
    J = TorqueJacobian(model, coords="q")(q, qd, qdd, f_ext)
    assert J.dq.shape == (3, 2, CHAIN.nv, CHAIN.nv)
    x = tuple(t.clone().requires_grad_() for t in (q, qd, qdd))
    got, want = (grads(InverseDynamics(model, coords="q", return_wrenches=True,
                                       analytical_grad=a), x + (f_ext,)) for a in (True, False))
    assert max(rel(a, b) for a, b in zip(got, want)) < 1e-13
    for i in range(3):
        for j in range(2):
            plain = InverseDynamics(CHAIN.replace(mass=CHAIN.mass * scale[j]), coords="q",
                                    analytical_grad=False)
            ref = jacrev(plain, argnums=(0, 1, 2))(q, qd, qdd, f_ext[i, 0])
            assert max(rel(a[i, j], b) for a, b in zip(J, ref)) < 1e-13
    with pytest.raises(ValueError, match=r"f_ext has batch shape \(4,\), which does not "
                                         r"broadcast with the batch shape \(2,\)"):
        TorqueJacobian(model, coords="q")(q, qd, qdd, randn(4, CHAIN.n_links, 6))


def test_model_tensors_that_require_grad_but_are_not_learnable_warn():
    """ModelModule copies them detached (no gradient would reach the caller's tensor)."""
    model = TREE.replace(mass=TREE.mass.clone().requires_grad_())
    with pytest.warns(UserWarning, match=r"model\.mass requires grad but is copied as a "
                                         r"buffer.*learnable=") as record:
        layer = InverseDynamics(model)
    assert record[0].filename == __file__             # points at the caller, not the library
    assert not layer(*state(TREE, seed=31)).requires_grad
    with warnings.catch_warnings():
        warnings.simplefilter("error")                # named learnable: no warning, a gradient
        tau = InverseDynamics(ModelModule(model, learnable="mass"))(*state(TREE, seed=31))
    assert tau.requires_grad


def test_layer_dtype_messages_name_what_to_convert():
    """Converting the layer is suggested only when all tensor inputs agree on a floating dtype;
    otherwise the input that differs is named."""
    q, qd, qdd = state(TREE, seed=32)
    layer = InverseDynamics(TREE)
    with pytest.raises(TypeError, match=r"f_ext has dtype torch\.float32 .*; convert f_ext "
                                        r"to the model's dtype and device"):
        layer(q, qd, qdd, randn(TREE.n_links, 6).float())
    with pytest.raises(TypeError, match=r"q has dtype torch\.int64 .*; convert q to the "
                                        r"model's dtype"):
        layer(torch.zeros(TREE.nq, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"convert the layer \(layer\.to\(torch\.float32\)\) "
                                        r"or the inputs"):
        layer(q.float(), qd.float(), qdd.float())


def test_layer_sharing_a_converted_model_module_names_its_gravity_buffer():
    """Two layers share one ModelModule and only one is converted: the other's gravity buffer
    no longer matches, and the error says which conversion is missing."""
    robot = ModelModule(TREE)
    layers = [make(robot) for make in (InverseDynamics, TorqueJacobian, tc.ForwardDynamics)]
    layers[0].float()
    x = tuple(t.float() for t in state(TREE, seed=33))
    layers[0](*x)
    for layer in layers[1:]:
        with pytest.raises(TypeError, match=r"the layer's gravity has dtype "
                                            r"torch\.float64 .* convert this layer too"):
            layer(*x)
        layer.float()
        layer(*x)


@pytest.mark.parametrize("layer", ["InverseDynamics", "InverseDynamics_autograd",
                                   "ForwardDynamics", "TorqueJacobian"])
def test_a_gravity_parameter_is_learnable(layer):
    """Given an nn.Parameter, the layers keep it as their parameter ``gravity`` (a gravity
    that required grad was copied into a buffer without a word, so no gradient reached it):
    its gradient equals autograd's through the plain functions, and an optimiser moves it."""
    q, qd, qdd = state(TREE, (3,), seed=40)
    make, plain = {
        "InverseDynamics": (lambda g: InverseDynamics(TREE, gravity=g),
                            lambda g: tc.inverse_dynamics(TREE, q, qd, qdd, gravity=g).tau),
        "InverseDynamics_autograd": (
            lambda g: InverseDynamics(TREE, gravity=g, analytical_grad=False),
            lambda g: tc.inverse_dynamics(TREE, q, qd, qdd, gravity=g).tau),
        "ForwardDynamics": (lambda g: tc.ForwardDynamics(TREE, gravity=g),
                            lambda g: tc.forward_dynamics(TREE, q, qd, qdd, gravity=g)),
        "TorqueJacobian": (lambda g: TorqueJacobian(TREE, gravity=g),
                           lambda g: tc.torque_jacobian(TREE, q, qd, qdd, gravity=g).dq),
    }[layer]
    g0 = torch.tensor([0.3, -0.2, -9.81], dtype=F64)
    g = nn.Parameter(g0.clone())
    module = make(g)
    assert module.gravity is g and [n for n, _ in module.named_parameters()] == ["gravity"]
    out = module(q, qd, qdd)
    out = out.dq if layer == "TorqueJacobian" else out
    (got,) = torch.autograd.grad(out.square().sum(), g)
    ref_g = g0.clone().requires_grad_(True)
    (want,) = torch.autograd.grad(plain(ref_g).square().sum(), ref_g)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert got.abs().max() > 1.0
    opt = torch.optim.SGD(module.parameters(), lr=1e-3)
    out = module(q, qd, qdd)
    (out.dq if layer == "TorqueJacobian" else out).square().sum().backward()
    opt.step()
    assert not torch.equal(g.detach(), g0) and "gravity" in module.state_dict()


def test_a_gravity_that_requires_grad_is_copied_with_a_warning():
    g = torch.tensor([0.0, 0.0, -9.81], dtype=F64, requires_grad=True)
    for make in (InverseDynamics, TorqueJacobian, tc.ForwardDynamics):
        with pytest.warns(UserWarning, match=r"gravity requires grad but is copied as a "
                                             r"buffer.*nn\.Parameter"):
            layer = make(TREE, gravity=g)
        assert not layer.gravity.requires_grad and list(layer.parameters()) == []
    with pytest.raises(TypeError, match="gravity"):
        InverseDynamics(TREE, gravity=nn.Parameter(torch.zeros(3)))          # float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_to_cuda_matches_cpu():
    layer = InverseDynamics(TREE, return_wrenches=True)
    x = state(TREE, (4,), seed=17, requires_grad=True)
    xc = tuple(t.detach().cuda().requires_grad_() for t in x)
    gpu = copy.deepcopy(layer).to("cuda")
    assert all(rel(a.cpu(), b) < 1e-12 for a, b in zip(gpu(*xc), layer(*x)))
    assert max(rel(a.cpu(), b) for a, b in zip(grads(gpu, xc), grads(layer, x))) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("make", [lambda m: InverseDynamics(m, analytical_grad=False),
                                  lambda m: InverseDynamics(m),
                                  lambda m: InverseDynamics(m, coords="q", return_wrenches=True),
                                  lambda m: TorqueJacobian(m),
                                  lambda m: ForwardKinematics(m),
                                  lambda m: tc.ForwardDynamics(m),
                                  lambda m: tc.ForwardDynamics(m, coords="q")],
                         ids=["inverse_dynamics_autograd", "inverse_dynamics_analytical",
                              "inverse_dynamics_q_wrenches", "torque_jacobian", "kinematics",
                              "forward_dynamics", "forward_dynamics_q"])
@pytest.mark.parametrize("requires_grad", [False, True], ids=["values", "grad"])
def test_layers_compile_to_one_graph(make, requires_grad):
    """The layers rebuild their Model from the module's tensors in every forward; that build
    reads no tensor data, so dynamo traces the whole forward as one graph, with the analytical
    backward's Function where the inputs require grad and without it where they do not."""
    layer = make(TREE)
    x = state(TREE, (2,), seed=16, requires_grad=requires_grad)
    compiled = torch.compile(layer, backend="eager", fullgraph=True)
    outs = [torch.utils._pytree.tree_leaves(f(*x)) for f in (compiled, layer)]
    for a, b in zip(*outs):
        assert rel(a, b) < 1e-14                        # compile-path forms: rounding only
    if requires_grad:
        grads = [torch.autograd.grad(o[0].sum(), x, allow_unused=True) for o in outs]
        for a, b in zip(*grads):
            assert (a is None) == (b is None) and (a is None or rel(a, b) < 1e-13)


def test_model_chain_flag_matches_its_dof_tables():
    for model, chain in ((TREE, False), (CHAIN, True)):
        assert model.is_chain is chain
        assert chain == bool((model.anc_dof | model.desc_dof).all())


def test_constants_first_made_in_inference_mode_serve_autograd(monkeypatch):
    """A first call under ``torch.inference_mode()`` must not leave inference tensors in the
    structure-constant cache (float32: the cached copy is a new tensor) for later calls
    that autograd records."""
    monkeypatch.setattr(tc.spatial, "_CONSTANTS", SharedCache(1024))
    model = TREE.to(dtype=torch.float32)
    q, qd, qdd = (x.float() for x in state(TREE, (3,), seed=18))
    with torch.inference_mode():
        tc.inverse_dynamics(model, q, qd, qdd)
    q = q.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(tc.inverse_dynamics(model, q, qd, qdd).tau.sum(), q)
    q64 = q.detach().double().requires_grad_(True)
    (g64,) = torch.autograd.grad(tc.inverse_dynamics(TREE, q64, qd.double(),
                                                     qdd.double()).tau.sum(), q64)
    assert rel(g.double(), g64) < 1e-4


@pytest.mark.slow
def test_torch_compile_smoke():
    layer = InverseDynamics(TREE, coords="q")
    x = state(TREE, (2,), seed=15, requires_grad=True)
    compiled = torch.compile(layer, backend="eager")
    assert rel(compiled(*x), layer(*x)) < 1e-14        # compile-path forms: rounding only
    assert max(rel(a, b) for a, b in zip(grads(compiled, x), grads(layer, x))) < 1e-14
