"""torch.compile: the batched functions trace as one graph and compile to the same values.

``fullgraph=True`` makes any graph break an error.  ``backend="aot_eager"`` traces through
dynamo and AOT autograd (so the code paths taken only under ``torch.compile`` run) without
inductor's code generation, which keeps these tests fast.
"""

from __future__ import annotations

import os
import shutil

import pytest
import torch
from robots import random_state, rel_err, tensors_in, tree

import torchcmtm as tc
from torchcmtm.jacobians import _force_block_map
from torchcmtm.spatial import _constant

pytestmark = pytest.mark.slow

CASES = {
    "torque_jacobian": lambda m, q, qd, qdd, w: tuple(
        tc.torque_jacobian(m, q, qd, qdd, chunk_size=None)),
    "torque_jacobian_rows": lambda m, q, qd, qdd, w: tuple(
        tc.torque_jacobian(m, q, qd, qdd, rows=[m.joint_names[-1], 0], chunk_size=None)),
    "torque_jacobian_q": lambda m, q, qd, qdd, w: tuple(
        tc.torque_jacobian(m, q, qd, qdd, coords="q", chunk_size=None)),
    "torque_vjp_q": lambda m, q, qd, qdd, w: tuple(
        tc.torque_vjp(m, q, qd, qdd, w, coords="q", chunk_size=None)),
    "joint_wrench_jacobian": lambda m, q, qd, qdd, w: tuple(
        tc.joint_wrench_jacobian(m, q, qd, qdd)),
    "link_motion_jacobian": lambda m, q, qd, qdd, w: tuple(
        tc.link_motion_jacobian(m, q, qd, qdd, coords="q")),
    "inverse_dynamics": lambda m, q, qd, qdd, w: (tc.inverse_dynamics(m, q, qd, qdd).tau,),
}


@pytest.fixture(scope="module", params=["floating_branched", "serial_spherical"])
def problem(request):
    """A tree with a free root (descendant pairs masked) and a chain (all pairs related)."""
    model = tree(request.param, seed=3)[0]
    q, qd, qdd = random_state(model, seed=4, batch=(5,))
    w = torch.randn(5, model.nv, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    return model, (q, qd, qdd, w)


@pytest.mark.parametrize("name", sorted(CASES))
def test_compiles_to_one_graph_equal_to_eager(problem, name):
    """One graph, equal to eager, whose tensor inputs are the arguments and the model's
    tensors only: the library's constant tables (skew, cross-product and inertia maps,
    series coefficients, the force-block map) are constants of the graph, built on the
    inputs' device, not module tensors that the graph would convert, or on a GPU copy from
    the host, in every call."""
    model, x = problem
    own = tensors_in(list(x)) + tensors_in(vars(model))
    foreign = []
    aot_eager = torch._dynamo.lookup_backend("aot_eager")

    def backend(gm, example_inputs):
        foreign.extend(tuple(t.shape) for t in example_inputs
                       if isinstance(t, torch.Tensor) and not any(t is o for o in own))
        return aot_eager(gm, example_inputs)

    torch._dynamo.reset()
    fn = torch.compile(lambda *a: CASES[name](model, *a), backend=backend, fullgraph=True)
    for got, want in zip(fn(*x), CASES[name](model, *x), strict=True):
        assert got.shape == want.shape
        assert rel_err(got, want) < 1e-13
    assert foreign == []


def test_a_constant_table_costs_a_few_guards_not_one_per_entry():
    """A compiled call runs every guard of its graph first: the (28, 54) force-block map
    (1512 entries) built while tracing must not be guarded entry by entry, as a
    module-level list would be (about 1550 guards here, against 29)."""
    x = torch.randn(2, 28, dtype=torch.float64)
    torch._dynamo.reset()
    explained = torch._dynamo.explain(lambda x: x @ _constant(_force_block_map, x))(x)
    assert explained.graph_count == 1
    assert len(explained.out_guards) < 100


def test_compiled_torque_jacobian_off_symmetric_inertias(problem):
    """An inertia off the symmetric matrices (set by hand) acts as its symmetric part
    (``Model.inertia_symmetric``), compiled as in eager: equal Jacobians, equal to the
    symmetrised model's, and equal, symmetric inertia gradients (the compiled row factors
    use ``M a`` for ``M^T a``, which needs this)."""
    model, (q, qd, qdd, _) = problem
    g = torch.Generator().manual_seed(5)
    inertia = model.inertia + 0.01 * torch.randn(model.inertia.shape, dtype=torch.float64,
                                                 generator=g)
    W = torch.randn(3, *q.shape, model.nv, dtype=torch.float64, generator=g)

    def loss(I):
        jac = tc.torque_jacobian(model.replace(inertia=I), q, qd, qdd, chunk_size=None)
        return sum((j * w).sum() for j, w in zip(jac, W))

    def value_and_grad(f):
        I = inertia.clone().requires_grad_(True)
        y = f(I)
        return y.detach(), torch.autograd.grad(y, I)[0]

    torch._dynamo.reset()
    compiled = torch.compile(loss, backend="aot_eager", fullgraph=True)
    (y, dI), (y_ref, dI_ref) = value_and_grad(compiled), value_and_grad(loss)
    assert rel_err(y, y_ref) < 1e-13 and rel_err(dI, dI_ref) < 1e-13
    assert rel_err(y_ref, loss(0.5 * (inertia + inertia.mT))) < 1e-14
    assert rel_err(dI_ref, dI_ref.mT) < 1e-15


@pytest.mark.parametrize("dim, index", [(-3, [1, 0, 1]), (1, [2]), (-1, [[3, 0], [1, 1]])],
                         ids=["link_axis", "one_of_one_level", "rotvec_groups"])
def test_compiled_selection_equals_index_select(dim, index):
    """The masked sum that ``select`` takes under compile where a gradient is needed gives
    ``index_select``'s values (NaN in an unselected entry stays out) and gradients."""
    from torchcmtm._indexing import select

    g = torch.Generator().manual_seed(6)
    x = torch.randn(2, 3, 3, 4, dtype=torch.float64, generator=g)
    index = torch.tensor(index)
    unselected = min(set(range(x.shape[dim])) - set(index.flatten().tolist()))
    x.select(dim, unselected)[0, 0] = float("nan")
    want = x.index_select(dim, index.flatten()).unflatten(dim, index.shape)
    w = torch.randn(want.shape, dtype=torch.float64, generator=g)
    torch._dynamo.reset()
    compiled = torch.compile(lambda x: select(x, dim, index), backend="aot_eager",
                             fullgraph=True)
    for fn in (compiled, lambda x: select(x, dim, index)):
        xg = x.clone().requires_grad_(True)
        got = fn(xg)
        assert torch.equal(got, want)
        grad = torch.autograd.grad((got * w).sum(), xg)[0]
        assert torch.equal(grad, torch.zeros_like(x).index_add_(
            dim % x.ndim, index.flatten(), w.flatten(dim % x.ndim, dim % x.ndim + index.ndim - 1)))


def test_penalties_with_tensor_operands_compile_to_one_graph():
    """Tensor targets, bounds and pairs on the CPU: the value checks (NaN, lower <= upper,
    pair range) are data-dependent guards under compile, so they are skipped there."""
    from torchcmtm import costs

    g = torch.Generator().manual_seed(4)
    x = torch.randn(10, 4, 3, dtype=torch.float64, generator=g)
    target = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    lo, hi = torch.full((3,), -0.5, dtype=torch.float64), torch.full((3,), 0.5, dtype=torch.float64)
    pairs = costs.nonadjacent_pairs(4)
    for fn in (lambda x: costs.waypoint_penalty(x, target, weight=torch.tensor(2.0, dtype=x.dtype)),
               lambda x: costs.limit_penalty(x, lo, hi),
               lambda x: costs.min_distance_penalty(x, pairs, 0.1)):
        torch._dynamo.reset()
        compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
        assert rel_err(compiled(x), fn(x)) < 1e-15


def test_compiled_motion_cross_product_equals_the_operator():
    """The cross-product form that ``matmul_motion_cross`` takes under compile is X @ [v .]."""
    from torchcmtm.spatial import matmul_motion_cross, motion_cross

    g = torch.Generator().manual_seed(2)
    X = torch.randn(4, 3, 5, 6, dtype=torch.float64, generator=g)
    v = torch.randn(4, 3, 6, dtype=torch.float64, generator=g)
    torch._dynamo.reset()
    compiled = torch.compile(matmul_motion_cross, backend="aot_eager", fullgraph=True)
    assert rel_err(compiled(X, v), X @ motion_cross(v)) < 1e-15


@pytest.mark.parametrize("name", ["cross_motion", "cross_motion_T", "force_cross_vec"])
def test_compiled_cross_products_equal_the_operators(name):
    """Eager, these are products with the 6x6 operators; under compile, cross products of the
    halves.  Both equal ``[a .] b``, ``[a .]^T b`` and ``[a .]_force b`` formed as matrices."""
    from torchcmtm import spatial

    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(2, 4, 3, 6, dtype=torch.float64, generator=g)
    want = {"cross_motion": spatial.motion_cross(a) @ b[..., None],
            "cross_motion_T": spatial.motion_cross(a).mT @ b[..., None],
            "force_cross_vec": spatial.force_cross(a) @ b[..., None]}[name][..., 0]
    fn = getattr(spatial, name)
    torch._dynamo.reset()
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
    assert rel_err(fn(a, b), want) < 1e-15
    assert rel_err(compiled(a, b), want) < 1e-15


# inductor compiles C++ with $CXX or g++ (README: a C++ compiler is a test prerequisite)
needs_cxx = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None,
                               reason="inductor's CPU code needs a C++ compiler (g++ or $CXX)")


@needs_cxx
@pytest.mark.parametrize("options", [None, tc.compile_options("cpu")], ids=["default", "cpu"])
def test_inductor_code_equals_eager(problem, options):
    """Inductor's generated C++ (its default options, and ``compile_options("cpu")``) gives
    the eager torque Jacobian."""
    model, (q, qd, qdd, _) = problem
    torch._dynamo.reset()
    fn = torch.compile(CASES["torque_jacobian"], dynamic=False, fullgraph=True, options=options)
    for got, want in zip(fn(model, q, qd, qdd, None), CASES["torque_jacobian"](
            model, q, qd, qdd, None), strict=True):
        assert rel_err(got, want) < 1e-13


@needs_cxx
def test_inductor_gradients_through_kinematics_equal_eager():
    """Autograd through the compiled pose and twist chains with inductor's default options
    (which vectorise), on a chain (spherical, revolute, spherical) whose levels hold one
    link each: with more than one thread the backward of ``index_select`` gave gradient
    errors of 0.5-2.8 (or corrupted the heap) without ``torchcmtm._indexing.select``."""
    b = tc.ModelBuilder()
    inertia = [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]
    b.add_root("base")
    b.add_joint("j1", "base", "l1", "spherical", p=(0, 0, 0.3), mass=1.0, inertia=inertia)
    b.add_joint("j2", "l1", "l2", "revolute", axis=(0, 1, 0), p=(0, 0, 0.3), mass=1.0,
                inertia=inertia)
    b.add_joint("j3", "l2", "l3", "spherical", p=(0, 0, 0.3), mass=1.0, inertia=inertia)
    b.add_frame("tip", "l3", p=(0, 0, 0.2))
    model = b.build()
    q, qd, qdd = random_state(model, seed=7, batch=(4,))
    frames = ["tip"]
    g = torch.Generator().manual_seed(8)

    def motion(q, qd, qdd):
        kin = tc.forward_kinematics(model, q, qd, qdd)
        fm = tc.frame_motion(model, kin, frames)
        return kin.p, kin.R, kin.v, kin.vd, fm.p, fm.vd

    weights = [torch.randn(x.shape, dtype=torch.float64, generator=g)
               for x in motion(q, qd, qdd)]

    def loss(q, qd, qdd):
        return sum((x * w).sum() for x, w in zip(motion(q, qd, qdd), weights, strict=True))

    def grads(f):
        x = [t.clone().requires_grad_(True) for t in (q, qd, qdd)]
        return torch.autograd.grad(f(*x), x)

    threads = torch.get_num_threads()
    torch.set_num_threads(2)              # one thread writes plain stores, not atomic adds
    try:
        torch._dynamo.reset()
        compiled = torch.compile(loss, dynamic=False)
        for got, want in zip(grads(compiled), grads(loss), strict=True):
            assert rel_err(got, want) < 1e-13
    finally:
        torch.set_num_threads(threads)


@needs_cxx
def test_inductor_cpp_wrapper_equals_eager():
    """With inductor's C++ wrapper, which README recommends for single states, the compiled
    torque Jacobian of one state equals eager (one tree: this compiles slowly)."""
    model = tree("floating_branched", seed=3)[0]
    q, qd, qdd = random_state(model, seed=6, batch=(1,))
    torch._dynamo.reset()
    fn = torch.compile(CASES["torque_jacobian"], dynamic=False, fullgraph=True,
                       options={**tc.compile_options("cpu"), "cpp_wrapper": True})
    for got, want in zip(fn(model, q, qd, qdd, None), CASES["torque_jacobian"](
            model, q, qd, qdd, None), strict=True):
        assert rel_err(got, want) < 1e-13


def test_compile_options_are_inductor_settings_of_this_torch():
    import torch._inductor.config as inductor_config

    cpu = tc.compile_options("cpu")
    assert cpu["cpp.simdlen"] == 128
    for key in cpu:                                   # each names an existing inductor option
        section, name = key.split(".")
        assert hasattr(getattr(inductor_config, section), name), key
    assert tc.compile_options(torch.device("meta")) == {}
    assert tc.compile_options("cuda") == {}
