"""Tests for torchcmtm.trajectory (uniform B-spline bases and BSplineTrajectory)."""

from __future__ import annotations

import pytest
import torch

from torchcmtm.trajectory import BSplineTrajectory, bspline_basis, bspline_support

# torch.func.jvp imports a torch-internal module that warns about torch.jit.script
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")

F64 = torch.float64
DEGREES = (2, 3, 4, 5)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _interior_times(n_seg: int, t0: float, h: float, per_seg: int = 3, seed: int = 0):
    """Times strictly inside knot segments (local parameter in [0.1, 0.9])."""
    u = 0.1 + 0.8 * torch.rand(n_seg, per_seg, generator=_gen(seed), dtype=F64)
    return (t0 + h * (torch.arange(n_seg, dtype=F64)[:, None] + u)).reshape(-1)


def _cox_de_boor(t: float, knots: list[float], i: int, p: int, r: int, last: int) -> float:
    """Independent reference: r-th derivative of B_{i,p} by the Cox-de Boor recursion.

    ``last`` is the index of the last supported knot segment, which is closed on the right.
    """
    if r > p:
        return 0.0
    if p == 0:
        if t == knots[last + 1]:
            return 1.0 if i == last else 0.0
        return 1.0 if knots[i] <= t < knots[i + 1] else 0.0
    left_den = knots[i + p] - knots[i]
    right_den = knots[i + p + 1] - knots[i + 1]
    if r == 0:
        left = (t - knots[i]) / left_den * _cox_de_boor(t, knots, i, p - 1, 0, last)
        right = (knots[i + p + 1] - t) / right_den * _cox_de_boor(t, knots, i + 1, p - 1, 0, last)
        return left + right
    return p * (
        _cox_de_boor(t, knots, i, p - 1, r - 1, last) / left_den
        - _cox_de_boor(t, knots, i + 1, p - 1, r - 1, last) / right_den
    )


# --------------------------------------------------------------------------- basis functions
def test_paper_setting_spans_two_seconds():
    assert bspline_support(24, degree=4, t0=0.0, spacing=0.1) == (0.0, 2.0)
    t = torch.linspace(0.0, 2.0, 201, dtype=F64)
    b = bspline_basis(t, 24, degree=4, t0=0.0, spacing=0.1)
    assert b.shape == (201, 24)
    torch.testing.assert_close(b.sum(1), torch.ones(201, dtype=F64), rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match=r"t must lie in the supported interval \[0.0, 2.0\]"):
        bspline_basis(torch.tensor([2.0 + 1e-6], dtype=F64), 24, degree=4, t0=0.0, spacing=0.1)


@pytest.mark.parametrize("degree", (1, 2, 3, 4, 5))
def test_partition_of_unity_and_support(degree):
    n, t0, h = degree + 6, -0.3, 0.37
    _, t_end = bspline_support(n, degree=degree, t0=t0, spacing=h)
    t = torch.cat([torch.tensor([t0, t_end], dtype=F64), _interior_times(6, t0, h)])
    b = bspline_basis(t, n, degree=degree, t0=t0, spacing=h)
    torch.testing.assert_close(b.sum(1), torch.ones(len(t), dtype=F64), rtol=0, atol=1e-14)
    assert (b >= -1e-15).all()
    assert ((b.abs() > 0).sum(1) <= degree + 1).all()
    for r in (1, 2, 3):  # derivatives of a partition of unity vanish
        d = bspline_basis(t, n, degree=degree, t0=t0, spacing=h, derivative=r)
        torch.testing.assert_close(d.sum(1), torch.zeros(len(t), dtype=F64), rtol=0, atol=1e-9)


@pytest.mark.parametrize("degree", (1, 2, 3, 4, 5))
def test_matches_cox_de_boor_including_knots(degree):
    n, t0, h = degree + 4, 0.0, 0.25  # binary-exact knots, so t at knots is unambiguous
    knots = [t0 + (j - degree) * h for j in range(n + degree + 1)]
    last = n - 1
    t = torch.cat([torch.arange(n - degree + 1, dtype=F64) * h, _interior_times(n - degree, t0, h)])
    for r in range(4):
        got = bspline_basis(t, n, degree=degree, t0=t0, spacing=h, derivative=r)
        ref = torch.tensor(
            [[_cox_de_boor(float(tk), knots, i, degree, r, last) for i in range(n)] for tk in t],
            dtype=F64,
        )
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-12 * h**-r)


@pytest.mark.parametrize("degree", DEGREES)
def test_derivatives_vs_central_differences(degree):
    n, t0, h = 9, 0.2, 0.1
    t = _interior_times(n - degree, t0, h)
    eps = 1e-6
    for r in (1, 2, 3):
        lo = bspline_basis(t - eps, n, degree=degree, t0=t0, spacing=h, derivative=r - 1)
        hi = bspline_basis(t + eps, n, degree=degree, t0=t0, spacing=h, derivative=r - 1)
        fd = (hi - lo) / (2 * eps)
        got = bspline_basis(t, n, degree=degree, t0=t0, spacing=h, derivative=r)
        # tolerance 1e-7 relative to the natural scale spacing**-r of the r-th derivative
        torch.testing.assert_close(got, fd, rtol=0, atol=1e-7 * h**-r)


@pytest.mark.parametrize("degree", DEGREES)
def test_derivatives_vs_autograd(degree):
    n, t0, h = 10, 0.0, 0.1
    _, t_end = bspline_support(n, degree=degree, t0=t0, spacing=h)
    t = torch.cat([torch.tensor([t0, t_end], dtype=F64), _interior_times(n - degree, t0, h, 2)])

    def basis(r):
        return lambda tt: bspline_basis(tt, n, degree=degree, t0=t0, spacing=h, derivative=r)

    # jacfwd of the value basis: each row depends only on its own time -> take the diagonal
    jac = torch.func.jacfwd(basis(0))(t)  # (T, n, T)
    d1 = torch.diagonal(jac, dim1=0, dim2=2).T
    torch.testing.assert_close(d1, basis(1)(t), rtol=0, atol=1e-12 * h**-1)
    # reverse mode with create_graph, up to the third derivative
    tt = t.clone().requires_grad_(True)
    cur = bspline_basis(tt, n, degree=degree, t0=t0, spacing=h)
    for r in (1, 2, 3):
        if cur.requires_grad:
            cols = [
                torch.autograd.grad(cur[:, i].sum(), tt, create_graph=True)[0] for i in range(n)
            ]
            cur = torch.stack(cols, 1)
        else:  # a piecewise-constant derivative (r - 1 == degree) is detached from t
            cur = torch.zeros_like(cur)
        torch.testing.assert_close(cur, basis(r)(t), rtol=0, atol=1e-12 * h**-r)


def test_derivative_above_degree_is_zero():
    t = torch.linspace(0.0, 0.4, 5, dtype=F64)
    assert torch.equal(bspline_basis(t, 5, degree=1, t0=0.0, spacing=0.1, derivative=2),
                       torch.zeros(5, 5, dtype=F64))


def test_float32_basis_and_list_input():
    t64 = torch.linspace(0.0, 2.0, 41, dtype=F64)
    b32 = bspline_basis(t64.float(), 24)
    assert b32.dtype == torch.float32
    torch.testing.assert_close(b32.double(), bspline_basis(t64, 24), rtol=0, atol=1e-5)
    b_list = bspline_basis([0.0, 1.0, 2.0], 24)
    assert b_list.dtype == F64
    torch.testing.assert_close(b_list, bspline_basis(t64[::20], 24), rtol=0, atol=0)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"t": torch.tensor([-0.01], dtype=F64)}, ValueError, r"t must lie in .*\[0.0, 2.0\]"),
        ({"t": torch.tensor([float("nan")], dtype=F64)}, ValueError, "t must lie in"),
        ({"t": torch.zeros(2, 2, dtype=F64)}, ValueError, r"shape \(T,\), got shape \(2, 2\)$"),
        ({"t": 0.3}, ValueError, r"shape \(T,\), got shape \(\) \(one time t is \[t\]\)"),
        ({"t": torch.zeros(3, dtype=torch.int64)}, TypeError, "t must be a floating"),
        ({"n_basis": 4}, ValueError, "n_basis must be > degree"),
        ({"degree": 0}, ValueError, "degree must be an int >= 1"),
        ({"spacing": 0.0}, ValueError, "spacing must be a finite float > 0"),
        ({"derivative": -1}, ValueError, "derivative must be an int >= 0"),
    ],
)
def test_basis_bad_inputs(kwargs, exc, match):
    args = {
        "t": torch.zeros(3, dtype=F64),
        "n_basis": 24,
        "degree": 4,
        "t0": 0.0,
        "spacing": 0.1,
        "derivative": 0,
    }
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        bspline_basis(**args)


# ------------------------------------------------------------------------ trajectory module
def _random_constraints(dim: int, t_end: float, seed: int = 1):
    g = _gen(seed)
    return [
        (0.0, 0, torch.randn(dim, generator=g, dtype=F64)),
        (0.0, 1, 0.0),
        (0.37 * t_end, 0, torch.randn(dim, generator=g, dtype=F64)),
        (0.81 * t_end, 1, torch.randn(dim, generator=g, dtype=F64)),
        (t_end, 2, 1.5),
        (t_end, 0, torch.randn(dim, generator=g, dtype=F64)),
    ]


def _check_constraints(traj: BSplineTrajectory, constraints, atol: float = 1e-12) -> None:
    """Independent check of q^(order)(t_c) = value.

    The tolerance is ``atol`` in the natural unit ``spacing**-order`` of the order-th derivative
    (float64 rounding of evaluating ``q^(order)`` itself grows like that).
    """
    a = traj.control_points.detach()
    for t_c, order, value in constraints:
        row = bspline_basis(
            torch.tensor([t_c], dtype=F64), traj.n_basis, degree=traj.degree, t0=traj.t0,
            spacing=traj.spacing, derivative=order
        )
        got = (row @ a.double())[..., 0, :]
        want = torch.as_tensor(value, dtype=F64).expand(traj.dim)
        tol = atol * max(1.0, traj.spacing**-order)
        torch.testing.assert_close(got, want.expand_as(got), rtol=0, atol=tol)


def test_layout_arguments_are_keyword_only():
    """``BSplineTrajectory(24, 5, 4)`` must not read 4 as ``t0`` (``bspline_support(24, 4)``
    reads it as the degree)."""
    with pytest.raises(TypeError, match="positional"):
        BSplineTrajectory(24, 5, 4)


@pytest.mark.parametrize("degree", DEGREES)
def test_module_derivatives_vs_autograd(degree):
    n, dim, h = 12, 3, 0.1
    traj = BSplineTrajectory(
        n,
        dim,
        t0=0.0,
        spacing=h,
        degree=degree,
        batch_shape=(3,),
        init=torch.randn(3, n, dim, generator=_gen(2), dtype=F64),
    )
    t = torch.cat(
        [torch.tensor([0.0, traj.t_end], dtype=F64), _interior_times(n - degree, 0.0, h, 2)]
    )
    q, qd, qdd = traj(t)
    assert q.shape == qd.shape == qdd.shape == (3, len(t), dim)
    ones = torch.ones_like(t)

    def pos(tt):
        return traj(tt)[0]

    def vel(tt):
        return torch.func.jvp(pos, (tt,), (ones,))[1]

    vel_ad = vel(t)
    acc_ad = torch.func.jvp(vel, (t,), (ones,))[1]
    torch.testing.assert_close(qd, vel_ad, rtol=0, atol=1e-12 * h**-1)
    torch.testing.assert_close(qdd, acc_ad, rtol=0, atol=1e-12 * h**-2)
    b0, b1, b2 = traj.basis_matrices(t)
    a = traj.control_points
    torch.testing.assert_close(q, b0 @ a, rtol=0, atol=0)


@pytest.mark.parametrize("degree", DEGREES)
def test_constraints_exact_after_updates_and_optimisation(degree):
    n, dim = 14, 4
    t_end = bspline_support(n, degree=degree, t0=0.0, spacing=0.1)[1]
    cons = _random_constraints(dim, t_end)
    traj = BSplineTrajectory(n, dim, spacing=0.1, degree=degree, batch_shape=(3,), constraints=cons)
    assert traj.n_free == n - len(cons)
    _check_constraints(traj, cons)
    g = _gen(3)
    with torch.no_grad():
        traj.z.copy_(10 * torch.randn(traj.z.shape, generator=g, dtype=F64))
    _check_constraints(traj, cons)
    assert traj.constraint_residual().abs().max() < 1e-12 * 0.1**-2  # highest order is 2
    t = torch.linspace(0.0, t_end, 30, dtype=F64)
    target = torch.randn(3, 30, dim, generator=g, dtype=F64)
    opt = torch.optim.Adam(traj.parameters(), lr=0.1)
    for _ in range(5):
        opt.zero_grad()
        q, qd, qdd = traj(t)
        loss = (q - target).square().sum() + 1e-3 * qdd.square().sum()
        loss.backward()
        opt.step()
    _check_constraints(traj, cons)


def test_with_rest_ends():
    traj = BSplineTrajectory.with_rest_ends(
        24, 7, init=torch.randn(24, 7, generator=_gen(4), dtype=F64)
    )
    assert traj.n_free == 20
    assert (traj.t0, traj.t_end) == (0.0, 2.0)
    t = torch.tensor([0.0, 1.0, 2.0], dtype=F64)
    with torch.no_grad():
        traj.z.add_(torch.randn(traj.z.shape, generator=_gen(5), dtype=F64))
    q, qd, qdd = traj(t)
    torch.testing.assert_close(qd[[0, 2]], torch.zeros(2, 7, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(qdd[[0, 2]], torch.zeros(2, 7, dtype=F64), rtol=0, atol=1e-11)
    assert q[[0, 2]].abs().min() > 0  # positions stay free
    assert qd[1].abs().max() > 0
    extra = BSplineTrajectory.with_rest_ends(8, 2, degree=3, constraints=[(0.0, 0, 1.0)])
    _check_constraints(extra, [(0.0, 0, 1.0), (extra.t_end, 1, 0.0)])


def test_init_projection_and_defaults():
    g = _gen(6)
    init = torch.randn(2, 10, 3, generator=g, dtype=F64)
    free = BSplineTrajectory(10, 3, batch_shape=(2,), init=init)
    torch.testing.assert_close(free.control_points, init, rtol=0, atol=1e-14)
    assert torch.equal(BSplineTrajectory(10, 3).control_points, torch.zeros(10, 3, dtype=F64))
    cons = [(0.0, 0, 0.5), (0.0, 1, 0.0)]
    proj = BSplineTrajectory(10, 3, batch_shape=(2,), init=init, constraints=cons)
    _check_constraints(proj, cons)
    # an init that already satisfies the constraints is reproduced exactly
    again = BSplineTrajectory(
        10, 3, batch_shape=(2,), init=proj.control_points.detach(), constraints=cons
    )
    torch.testing.assert_close(again.control_points, proj.control_points, rtol=0, atol=1e-14)


def test_fit_recovers_spline():
    cons = [(0.0, 1, 0.0), (0.6, 1, 0.0)]
    g = _gen(7)
    ref = BSplineTrajectory(
        10,
        2,
        batch_shape=(3,),
        constraints=cons,
        init=torch.randn(3, 10, 2, generator=g, dtype=F64),
    )
    t = torch.linspace(0.0, 0.6, 40, dtype=F64)
    samples = ref(t)[0].detach()
    fitted = BSplineTrajectory(10, 2, batch_shape=(3,), constraints=cons).fit(t, samples)
    torch.testing.assert_close(fitted.control_points, ref.control_points, rtol=0, atol=1e-10)
    shared = BSplineTrajectory(10, 2, batch_shape=(3,), constraints=cons).fit(t, samples[0])
    torch.testing.assert_close(shared.control_points[2], ref.control_points[0], rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match=r"q must have shape \(T, dim\) = \(40, 2\)"):
        fitted.fit(t, samples[..., :1])


def test_fit_recovers_a_spline_with_nonzero_constraint_values():
    """With constraint values that are not zero the particular solution a_p is not zero:
    samples of a spline that meets the constraints are fitted exactly and the constraints
    still hold, checked with basis rows of their own (not the module's stored system)."""
    cons = [(0.0, 0, torch.tensor([0.5, -1.0], dtype=F64)), (0.0, 1, 0.2), (0.6, 1, -0.3)]
    ref = BSplineTrajectory(10, 2, constraints=cons,
                            init=torch.randn(10, 2, generator=_gen(3), dtype=F64))
    assert ref.a_p.abs().max() > 0.1
    t = torch.linspace(0.0, 0.6, 40, dtype=F64)
    samples = ref(t)[0].detach()
    fitted = BSplineTrajectory(10, 2, constraints=cons).fit(t, samples)
    torch.testing.assert_close(fitted(t)[0].detach(), samples, rtol=0, atol=1e-10)
    torch.testing.assert_close(fitted.control_points.detach(), ref.control_points.detach(),
                               rtol=0, atol=1e-10)
    a = fitted.control_points.detach()
    for t_c, order, value in cons:
        row = bspline_basis([t_c], 10, degree=4, t0=0.0, spacing=0.1, derivative=order)
        want = torch.as_tensor(value, dtype=F64).expand(2)
        torch.testing.assert_close((row @ a)[0], want, rtol=0, atol=1e-10)


def test_batch_shape_independent_elements():
    init = torch.randn(3, 9, 2, generator=_gen(8), dtype=F64)
    batched = BSplineTrajectory(9, 2, degree=3, batch_shape=(3,), init=init)
    t = torch.linspace(0.0, 0.6, 11, dtype=F64)
    out = batched(t)
    for k in range(3):
        single = BSplineTrajectory(9, 2, degree=3, init=init[k])(t)
        for a, b in zip(out, single):
            torch.testing.assert_close(a[k], b, rtol=1e-13, atol=1e-13)


def test_degree_one_has_zero_acceleration():
    traj = BSplineTrajectory(5, 2, degree=1, init=torch.randn(5, 2, generator=_gen(9), dtype=F64))
    _, _, qdd = traj(torch.linspace(0.0, 0.4, 9, dtype=F64))
    assert torch.equal(qdd, torch.zeros_like(qdd))


def test_float32_module():
    """float32 tolerance: 1e-5 relative to the per-derivative scale (|a| * spacing**-r)."""
    cons = [(0.0, 1, 0.0), (2.0, 1, 0.0), (1.0, 0, 0.3)]
    init = torch.randn(2, 24, 7, generator=_gen(10), dtype=F64)
    ref = BSplineTrajectory(24, 7, batch_shape=(2,), init=init, constraints=cons)
    f32 = BSplineTrajectory(
        24, 7, batch_shape=(2,), init=init, constraints=cons, dtype=torch.float32
    )
    assert f32.z.dtype == f32.a_p.dtype == f32.null_basis.dtype == torch.float32
    t = torch.linspace(0.0, 2.0, 50, dtype=torch.float32)
    scale = float(init.abs().max())
    for r, (a, b) in enumerate(zip(f32(t), ref(t.double()))):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=0, atol=1e-5 * scale * 0.1**-r)
    _check_constraints(f32, cons, atol=1e-4)


def test_float32_module_takes_float64_times_at_their_precision():
    """Late sample times (t0 = 1000 s): the knot parameter of float64 times is computed in
    float64 and only the bases are rounded to float32, so q keeps float32's relative digits
    (before, the times were rounded first: 3.4e-4 relative on q, 8.8e-4 on qdd)."""
    init = torch.randn(24, 3, generator=_gen(12), dtype=F64)
    ref = BSplineTrajectory(24, 3, t0=1000.0, init=init)
    f32 = BSplineTrajectory(24, 3, t0=1000.0, init=init, dtype=torch.float32)
    t = torch.linspace(1000.0, ref.t_end - 0.02, 100, dtype=F64) + 0.0123
    for a, b in zip(f32(t), ref(t)):
        assert a.dtype == torch.float32
        # measured 1.3e-7, 1.1e-7, 1.0e-7 of the largest entry (before: 3e-4, 4e-4, 6e-4)
        b = b.detach()
        torch.testing.assert_close(a.detach().double(), b, rtol=0,
                                   atol=2e-6 * float(b.abs().max()))


def test_to_and_state_dict_round_trip():
    cons = [(0.0, 1, 0.0), (0.0, 0, 1.0)]
    init = torch.randn(12, 3, generator=_gen(11), dtype=F64)
    traj = BSplineTrajectory(12, 3, constraints=cons, init=init)
    t = torch.linspace(0.0, traj.t_end, 7, dtype=F64)
    out64 = traj(t)
    traj.to(torch.float32)
    assert all(p.dtype == torch.float32 for p in traj.parameters())
    assert all(b.dtype == torch.float32 for b in traj.buffers())
    out32 = traj(t)  # cached float64 bases must follow the module to float32
    for a, b in zip(out32, out64):
        assert a.dtype == torch.float32
        # float32 rounding relative to the largest entry (measured 1.5e-7, 8e-7, 2.7e-7)
        torch.testing.assert_close(a.double(), b.detach(), rtol=0,
                                   atol=4e-5 * float(b.detach().abs().max()))
    traj.to(F64)
    state = traj.state_dict()
    assert set(state) == {"z", "constraint_matrix", "constraint_values", "a_p", "null_basis",
                          "layout"}
    assert state["layout"].dtype == torch.int64 and state["layout"][:3].tolist() == [12, 3, 4]
    fresh = BSplineTrajectory(12, 3, constraints=cons)
    fresh.load_state_dict(state)
    for a, b in zip(fresh(t), traj(t)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # another layout with tensors of the same shapes: its C is not this module's basis
    other = BSplineTrajectory(12, 3, constraints=cons, spacing=0.2)
    z = other.z.detach().clone()
    with pytest.raises(ValueError, match=r"BSplineTrajectory.load_state_dict: the checkpoint "
                                         r"is of another layout: spacing: 0.1 \(module: 0.2\)"):
        other.load_state_dict(state)
    assert torch.equal(other.z, z)                    # refused before anything was copied
    del state["layout"]                               # saved before the layout was: unchecked
    fresh.load_state_dict(state)


def test_basis_cache_follows_tensor_identity_and_version():
    traj = BSplineTrajectory(8, 2, degree=3, init=torch.ones(8, 2, dtype=F64))
    t = torch.linspace(0.0, 0.5, 6, dtype=F64)
    first = traj.basis_matrices(t)
    assert all(a is b for a, b in zip(first, traj.basis_matrices(t)))
    t.mul_(0.5)  # in-place change bumps the version counter -> recomputed
    second = traj.basis_matrices(t)
    assert second[0] is not first[0]
    torch.testing.assert_close(second[0], bspline_basis(t, 8, degree=3, t0=0.0, spacing=0.1),
                               rtol=0, atol=0)
    t_grad = t.clone().requires_grad_(True)  # times with grad are never cached
    q = traj(t_grad)[0]
    assert torch.autograd.grad(q.sum(), t_grad)[0].shape == (6,)


def test_module_bad_inputs():
    with pytest.raises(ValueError, match="n_basis must be > degree"):
        BSplineTrajectory(4, 2, degree=4)
    with pytest.raises(ValueError, match=r"init must have shape \(n_basis, dim\) = \(10, 2\)"):
        BSplineTrajectory(10, 2, init=torch.zeros(10, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\*batch_shape, n_basis, dim\) = \(3, 10, 2\)"):
        BSplineTrajectory(10, 2, batch_shape=(3,), init=torch.zeros(2, 10, 2, dtype=F64))
    with pytest.raises(TypeError, match="dtype must be a floating"):
        BSplineTrajectory(10, 2, dtype=torch.int64)
    traj = BSplineTrajectory(10, 2)
    with pytest.raises(ValueError, match=r"t must lie in the supported interval \[0.0, 0.6"):
        traj(torch.tensor([0.0, 0.7], dtype=F64))
    # 6 position constraints on 6 bases: full rank, nothing left to optimise
    full = [(k * 0.05, 0, 0.0) for k in range(6)]
    with pytest.raises(ValueError, match="no free parameter"):
        BSplineTrajectory(6, 1, degree=3, spacing=0.1, constraints=full)
    with pytest.raises(ValueError, match="inconsistent"):
        BSplineTrajectory(10, 2, constraints=[(0.0, 0, 0.0), (0.0, 0, 1.0)])
    with pytest.raises(ValueError, match="inconsistent"):  # qdd of a linear spline is 0
        BSplineTrajectory(10, 2, degree=1, constraints=[(0.0, 2, 1.0)])
    with pytest.raises(ValueError, match=r"constraints\[0\] time t_c=0.9 outside"):
        BSplineTrajectory(10, 2, constraints=[(0.9, 0, 0.0)])
    with pytest.raises(ValueError, match=r"constraints\[1\] value must have shape \(dim,\)"):
        BSplineTrajectory(10, 2, constraints=[(0.0, 0, 0.0), (0.1, 1, [1.0, 2.0, 3.0])])
    with pytest.raises(ValueError, match=r"constraints\[0\] must be a"):
        BSplineTrajectory(10, 2, constraints=[(0.0, 0)])
    # redundant but consistent constraints are fine
    dup = BSplineTrajectory(10, 2, constraints=[(0.0, 0, 1.0), (0.0, 0, 1.0)])
    assert dup.n_free == 9


def test_inputs_not_mutated():
    t = torch.linspace(0.0, 0.6, 9, dtype=F64)
    init = torch.randn(10, 2, generator=_gen(12), dtype=F64)
    value = torch.tensor([0.4, -0.2], dtype=F64)
    copies = [x.clone() for x in (t, init, value)]
    traj = BSplineTrajectory(10, 2, init=init, constraints=[(0.0, 0, value)])
    with torch.no_grad():
        traj.z.add_(1.0)
    traj(t)
    samples = torch.randn(9, 2, generator=_gen(13), dtype=F64)
    s_copy = samples.clone()
    traj.fit(t, samples)
    bspline_basis(t, 10)
    for x, c in zip((t, init, value, samples), copies + [s_copy]):
        assert torch.equal(x, c)


def test_knot_layout():
    """Basis i is supported on [t0 + (i - p) h, t0 + (i + 1) h] and peaks at its centre."""
    n, p, h = 12, 4, 0.1
    centres = torch.tensor([(i - p / 2 + 0.5) * h for i in range(p, n - p)], dtype=F64)
    b = bspline_basis(centres, n, degree=p, t0=0.0, spacing=h)
    assert torch.equal(b.argmax(1), torch.arange(p, n - p))
    inside = bspline_basis(torch.tensor([0.25 * h], dtype=F64), n, degree=p, t0=0.0, spacing=h)[0]
    assert torch.equal(inside > 0, torch.arange(n) <= p)


def test_constraint_and_layout_values_are_checked():
    """None, strings, bools and non-finite values used to become NaN or 1.0 silently."""
    for value, error in [(None, TypeError), ("1.5", TypeError), (True, TypeError),
                         (float("nan"), ValueError), (float("inf"), ValueError)]:
        with pytest.raises(error, match=r"constraints\[0\] value must be"):
            BSplineTrajectory(10, 2, constraints=[(0.0, 0, value)])
    for t_c in (None, "a", True):
        with pytest.raises(TypeError, match=r"constraints\[0\] time must be a real number"):
            BSplineTrajectory(10, 2, constraints=[(t_c, 0, 0.0)])
    # a derivative above the degree is identically zero: 0 is accepted, anything else not
    BSplineTrajectory(10, 1, degree=1, constraints=[(0.0, 2, 0.0)])
    with pytest.raises(ValueError, match="derivative_order 2 exceeds the degree 1"):
        BSplineTrajectory(10, 1, degree=1, constraints=[(0.0, 2, 1.0)])
    for kw, error, match in [
        (dict(spacing="0.1"), TypeError, "spacing must be a real number"),
        (dict(spacing=True), TypeError, "spacing must be a real number"),
        (dict(t0=None), TypeError, "t0 must be a real number"),
        (dict(t0=1e308, spacing=1e308), ValueError, "overflows"),
        (dict(batch_shape=3), TypeError, "batch_shape must be a sequence"),
        (dict(constraints=None), TypeError, "constraints must be a sequence"),
    ]:
        with pytest.raises(error, match=match):
            BSplineTrajectory(10, 2, **kw)


def test_fit_refuses_non_finite_and_empty_samples():
    traj = BSplineTrajectory(10, 2)
    t = torch.linspace(0.0, 0.6, 5, dtype=torch.float64)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="fit: q must be finite"):
            traj.fit(t, torch.full((5, 2), bad, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least one sample"):
        traj.fit(torch.zeros(0, dtype=torch.float64), torch.zeros(0, 2, dtype=torch.float64))
    assert torch.isfinite(traj.z).all()


def test_basis_cache_follows_requires_grad_and_inference_mode():
    """A cached basis once hid the gradient of t after t.requires_grad_(), and one cached
    under inference mode could not be saved for backward."""
    traj = BSplineTrajectory(10, 2, init=torch.randn(10, 2, dtype=torch.float64))
    t = torch.linspace(0.1, 0.5, 4, dtype=torch.float64)
    traj(t)                                                  # cached (no grad)
    t.requires_grad_(True)
    q, _, _ = traj(t)
    (g,) = torch.autograd.grad(q.sum(), t)
    _, qd, _ = traj(t.detach())
    assert torch.allclose(g, qd.sum(-1), rtol=0, atol=1e-12)  # dq/dt = qd
    s = torch.linspace(0.1, 0.5, 4, dtype=torch.float64)
    with torch.inference_mode():
        traj(s)
    q, _, _ = traj(s)
    q.sum().backward()                                       # raised before
    assert traj.z.grad is not None


def test_times_on_the_meta_device_are_refused_by_name():
    traj = BSplineTrajectory(12, 3)
    for call in (lambda: traj(torch.tensor([0.8], device="meta")),
                 lambda: bspline_basis(torch.zeros(2, device="meta"), 12)):
        with pytest.raises(ValueError, match="t must be times with values .* meta device"):
            call()


def test_times_made_under_inference_mode():
    """Times made inside torch.inference_mode (a tensor, or a list converted there) have
    no version counter, which the basis cache keys on: they are evaluated uncached."""
    traj = BSplineTrajectory(10, 2, init=torch.randn(10, 2, dtype=torch.float64))
    want = traj(torch.linspace(0.0, 0.6, 5, dtype=torch.float64))
    with torch.inference_mode():
        got = traj(torch.linspace(0.0, 0.6, 5, dtype=torch.float64))   # raised before
        again = traj.basis_matrices([0.0, 0.15, 0.3, 0.45, 0.6])
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    assert torch.allclose(again[0] @ traj.control_points.detach(), want[0], rtol=0, atol=1e-14)


def test_float32_times_at_the_interval_end_on_a_float64_trajectory():
    """0.6 in float32 is 0.6000000238, beyond the float64 end 0.6 by less than float32's
    rounding: accepted (as bspline_basis accepts it), and equal to the float64 time's result."""
    traj = BSplineTrajectory(10, 1, init=torch.randn(10, 1, dtype=torch.float64))
    t32 = torch.tensor([0.0, 0.3, 0.6], dtype=torch.float32)
    got = traj(t32)
    want = traj(t32.double().clamp(traj.t0, traj.t_end))
    assert all(torch.allclose(a, b, rtol=0, atol=1e-12) for a, b in zip(got, want))
    with pytest.raises(ValueError, match="supported interval"):
        traj(torch.tensor([0.61], dtype=torch.float32))


@pytest.mark.parametrize("t0, spacing, n_basis", [(100.0, 0.01, 10), (3600.0, 0.05, 10),
                                                  (1.7e9, 0.1, 11)],
                         ids=["t0=100", "t0=3600", "unix_time"])
def test_interval_end_far_from_zero_is_accepted(t0, spacing, n_basis):
    """Far from 0 the end time carries the rounding of its own magnitude (4.8e-7 segments past
    the end at t0 = 1.7e9): accepted, and evaluated there; a clear outlier is still refused."""
    _, t_end = bspline_support(n_basis, degree=4, t0=t0, spacing=spacing)
    b = bspline_basis([t_end], n_basis, degree=4, t0=t0, spacing=spacing)
    assert abs(float(b.sum()) - 1.0) < 1e-12 and float(b.min()) >= 0.0
    traj = BSplineTrajectory.with_rest_ends(n_basis, 2, t0=t0, spacing=spacing)
    q, _, _ = traj(torch.linspace(t0, t_end, 7, dtype=F64))
    assert q.shape == (7, 2)
    with pytest.raises(ValueError, match="supported interval"):
        bspline_basis([t_end + 0.01 * spacing], n_basis, degree=4, t0=t0, spacing=spacing)


def test_float32_times_fit_and_keep_their_time_derivative():
    """fit takes the float32 times the forward takes (0.6f is past 0.6 by 2.4e-8), and at such
    rounded ends d q / d t is still qd (the end clamp applies to the values only)."""
    traj = BSplineTrajectory(10, 2, init=torch.randn(10, 2, generator=_gen(3), dtype=F64))
    t32 = torch.linspace(0.0, 0.6, 7, dtype=torch.float32)
    q_ref, _, _ = traj(t32)
    fitted = BSplineTrajectory(10, 2).fit(t32, q_ref)
    assert torch.allclose(fitted(t32)[0], q_ref, rtol=0, atol=1e-12)
    for t0 in (0.0, 0.7):
        traj = BSplineTrajectory(10, 1, t0=t0, init=torch.randn(10, 1, generator=_gen(4),
                                                               dtype=F64))
        t = torch.tensor([traj.t0, traj.t_end], dtype=torch.float32).requires_grad_(True)
        q, qd, _ = traj(t)
        (dq_dt,) = torch.autograd.grad(q.sum(), t)
        assert torch.allclose(dq_dt.double(), qd[:, 0], rtol=1e-5, atol=1e-5), (dq_dt, qd)


def test_numpy_float32_times_keep_their_precision():
    """A NumPy float32 array is checked at float32 precision, as the same torch tensor is."""
    np = pytest.importorskip("numpy")
    t = np.linspace(0.0, 0.6, 4, dtype=np.float32)
    traj = BSplineTrajectory(10, 1, init=torch.randn(10, 1, generator=_gen(5), dtype=F64))
    got, want = traj(t), traj(torch.from_numpy(t))
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    assert torch.equal(bspline_basis(t, 10), bspline_basis(torch.from_numpy(t), 10))
    with pytest.raises(TypeError, match="t must hold real sample times"):
        bspline_basis(np.array(["0.1"]), 10)
    t64 = np.linspace(0.0, 0.6, 4)                     # other widths and byte orders: float64
    for other in (t64.astype(np.longdouble), t64.astype(">f8")):
        assert torch.equal(bspline_basis(other, 10), bspline_basis(torch.from_numpy(t64), 10))
    whole = bspline_basis(np.array([0, 1, 3]), 10, spacing=0.5)            # integers too
    assert torch.equal(whole, bspline_basis(torch.tensor([0.0, 1.0, 3.0], dtype=F64), 10,
                                            spacing=0.5))
    with pytest.raises(TypeError, match="t must hold real sample times, got dtype object"):
        bspline_basis([0.1, None], 10)                 # was read as NaN


def test_coarse_time_dtypes_do_not_extrapolate_whole_segments():
    """The rounding allowance is at most half a segment: float16 t = 2.113 on [0, 2] (1.1
    segments out) is refused, where 64 float16 ulps of 20 segments would have allowed 1.25."""
    t = torch.tensor([2.113], dtype=torch.float16)
    with pytest.raises(ValueError, match="supported interval"):
        bspline_basis(t, 24, degree=4, t0=0.0, spacing=0.1)
    ok = bspline_basis(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float16), 24, degree=4,
                       t0=0.0, spacing=0.1)
    assert torch.allclose(ok.sum(-1).double(), torch.ones(3, dtype=F64), atol=1e-2)


@pytest.mark.parametrize("spacing", [0.01, 0.001])
def test_contradictory_derivative_constraints_are_refused_at_small_spacing(spacing):
    """qdd(0) = 1 and qdd(0) = 1.001 cannot both hold; at spacing 0.001 the equilibrated rows'
    residual (5e-10) was below the absolute threshold 1e-9 and the pair was accepted."""
    with pytest.raises(ValueError, match="inconsistent"):
        BSplineTrajectory(24, 1, spacing=spacing, constraints=[(0.0, 2, 1.0), (0.0, 2, 1.001)])
    traj = BSplineTrajectory.with_rest_ends(
        24, 1, spacing=spacing, constraints=[(0.0, 2, 0.0), (0.0, 0, 0.3), (0.0, 1, 0.0)])
    rows = traj.constraint_matrix.norm(dim=1, keepdim=True)     # like spacing**-order
    assert float((traj.constraint_residual().detach() / rows).abs().max()) < 1e-15  # repeats


def test_with_rest_ends_checks_its_constraints_argument():
    with pytest.raises(TypeError, match="constraints must be a sequence, got None"):
        BSplineTrajectory.with_rest_ends(10, 1, constraints=None)
