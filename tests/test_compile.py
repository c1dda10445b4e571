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
from robots import random_state, rel_err, tree

import torchcmtm as tc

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
    model, x = problem
    torch._dynamo.reset()
    fn = torch.compile(lambda *a: CASES[name](model, *a), backend="aot_eager", fullgraph=True)
    for got, want in zip(fn(*x), CASES[name](model, *x), strict=True):
        assert got.shape == want.shape
        assert rel_err(got, want) < 1e-13


def test_compiled_torque_jacobian_off_symmetric_inertias(problem):
    """A learnable inertia leaves the symmetric matrices after an optimiser step; its
    symmetric part is what the model uses (``Model.inertia_symmetric``), compiled as in
    eager: equal Jacobians, equal to the symmetrised model's, and equal, symmetric inertia
    gradients (the compiled row factors use ``M a`` for ``M^T a``, which needs this)."""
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
