"""Spatial algebra and SO(3) maps (torchcmtm.spatial) against Pinocchio, dense algebra,
autodiff definitions and a 100-digit mpmath reference (Sec. III.A, docs/equations.md secs. 1
and 6)."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pinocchio as pin
import pytest
import torch
from torch.func import jacfwd

from torchcmtm.spatial import (
    A_matrix,
    D_matrix,
    apply_A,
    apply_A_inv,
    apply_A_invT,
    apply_A_T,
    cross_motion,
    cross_motion_T,
    force_cross,
    inertia_matrix,
    inertia_matrix_from_params,
    inertia_params,
    inertia_transform,
    matrix_to_quat,
    motion_cross,
    quat_to_rotvec,
    rotvec_to_quat,
    skew,
    so3_exp,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_jet,
    vec,
)

# torch.func imports a torch-internal module that warns about torch.jit.script
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated")

F64 = torch.float64
BATCHES = [(), (5,), (3, 4)]
EYE3 = torch.eye(3, dtype=F64)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def randn(*shape, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=gen(seed), dtype=F64)


def rotvec(batch, seed: int = 0, max_angle: float = 3.0) -> torch.Tensor:
    d = randn(*batch, 3, seed=seed)
    ang = torch.rand(*batch, 1, generator=gen(seed + 1000), dtype=F64) * max_angle
    return d / torch.linalg.norm(d, dim=-1, keepdim=True) * ang


def pose(batch, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    return so3_exp(rotvec(batch, seed)), randn(*batch, 3, seed=seed + 1)


def close(a, b, tol: float) -> None:
    """``||a - b|| <= tol * max(1, ||b||)``, float64."""
    a, b = torch.as_tensor(a, dtype=F64), torch.as_tensor(b, dtype=F64)
    assert a.shape == b.shape, (a.shape, b.shape)
    err = float(torch.linalg.norm((a - b).flatten()))
    scale = max(1.0, float(torch.linalg.norm(b.flatten())))
    assert err <= tol * scale, f"error {err:.3e} > {tol:.1e} * {scale:.3e}"


# --- operators ----------------------------------------------------------------------------


@pytest.mark.parametrize("batch", BATCHES)
def test_skew_is_the_cross_product(batch):
    x, y = randn(*batch, 3, seed=1), randn(*batch, 3, seed=2)
    S = skew(x)
    assert S.shape == batch + (3, 3)
    close((S @ y[..., None])[..., 0], torch.linalg.cross(x, y), 1e-15)
    close(S.mT, -S, 0)


def test_A_matrix_is_the_adjoint_of_se3():
    R, p = pose((6,), seed=3)
    A = A_matrix(R, p)
    for k in range(6):
        ref = pin.SE3(R[k].numpy(), p[k].numpy()).action  # [lin; ang] ordering
        close(A[k], torch.from_numpy(np.array(ref)), 1e-15)
    # group homomorphism A(T1) A(T2) = A(T1 T2)
    R2, p2 = pose((6,), seed=4)
    close(A @ A_matrix(R2, p2), A_matrix(R @ R2, p + (R @ p2[..., None])[..., 0]), 1e-14)


def test_A_conjugates_motion_cross():
    """Eq. (10): A [v .] A^-1 = [(A v) .]."""
    R, p = pose((8,), seed=5)
    v = randn(8, 6, seed=6)
    A = A_matrix(R, p)
    lhs = A @ motion_cross(v) @ torch.linalg.inv(A)
    close(lhs, motion_cross((A @ v[..., None])[..., 0]), 1e-14)


def _se3_trajectory(t: torch.Tensor):
    """A smooth SE(3) trajectory (R(t), p(t)) with non-trivial rotation axis changes."""
    r = torch.tensor([0.3, -0.7, 1.1], dtype=F64) + t * torch.tensor([0.9, 0.4, -0.5], dtype=F64) \
        + t**2 * torch.tensor([-0.6, 1.3, 0.2], dtype=F64)
    p = torch.tensor([0.1, 0.2, -0.3], dtype=F64) + torch.sin(t * torch.tensor(
        [1.0, 2.0, -1.5], dtype=F64))
    return so3_exp(r), p


def test_A_dot_equals_A_motion_cross_by_central_differences():
    """Eq. (9): dA/dt = A [v .] with v = [R^T pdot; vee(R^T Rdot)] of the trajectory.

    dA/dt by a 5-point central difference (h = 1e-3, truncation ~1e-12); v from forward-mode
    derivatives of R(t), p(t).  Tolerance 1e-10 is the stencil's accuracy.
    """
    t0, h = torch.tensor(0.37, dtype=F64), 1e-3

    def A_of(t):
        return A_matrix(*_se3_trajectory(t))

    dA = (-A_of(t0 + 2 * h) + 8 * A_of(t0 + h) - 8 * A_of(t0 - h) + A_of(t0 - 2 * h)) / (12 * h)
    R, p = _se3_trajectory(t0)
    Rd = jacfwd(lambda t: _se3_trajectory(t)[0])(t0)
    pd = jacfwd(lambda t: _se3_trajectory(t)[1])(t0)
    W = R.mT @ Rd
    close(W, -W.mT, 1e-14)
    v = torch.cat((R.mT @ pd, torch.stack((W[2, 1], W[0, 2], W[1, 0]))))
    close(dA, A_of(t0) @ motion_cross(v), 1e-10)


def test_motion_and_force_cross():
    v, f, w = randn(10, 6, seed=7), randn(10, 6, seed=8), randn(10, 6, seed=9)
    # [v .] is ad_v of Pinocchio (Motion.action), and the force operator is its dual
    for k in range(10):
        close(motion_cross(v[k]), torch.from_numpy(np.array(pin.Motion(v[k].numpy()).action)),
              1e-15)
        # Pinocchio: v.cross(f) = ad*_v f = -[v .]^T f
        dual = -np.array(pin.Motion(v[k].numpy()).cross(pin.Force(f[k].numpy())).vector)
        close(motion_cross(v[k]).mT @ f[k], torch.from_numpy(dual), 1e-15)
    # eq. (16) as corrected: [v .]^T f = +[f .] v
    close(motion_cross(v).mT @ f[..., None], force_cross(f) @ v[..., None], 1e-15)
    assert float(torch.linalg.norm(force_cross(f) @ v[..., None])) > 1.0  # not trivially 0
    # matrix-free forms
    close(cross_motion(v, w), (motion_cross(v) @ w[..., None])[..., 0], 1e-15)
    close(cross_motion_T(v, f), (motion_cross(v).mT @ f[..., None])[..., 0], 1e-15)
    # broadcasting of the matrix-free forms
    close(cross_motion(v[:1], w), (motion_cross(v[:1]) @ w[..., None])[..., 0], 1e-15)


def test_inertia_matrix_equals_pinocchio():
    g = gen(10)
    for _ in range(5):
        m = float(torch.rand((), generator=g) * 3 + 0.1)
        c = torch.randn(3, generator=g, dtype=F64)
        B = torch.randn(3, 3, generator=g, dtype=F64)
        Ic = B @ B.T + 0.1 * EYE3
        ref = pin.Inertia(m, c.numpy(), Ic.numpy()).matrix()
        close(inertia_matrix(torch.tensor(m, dtype=F64), c, Ic), torch.from_numpy(ref), 1e-15)
    # batched
    ms = torch.rand(4, generator=g, dtype=F64) + 0.5
    cs = torch.randn(4, 3, generator=g, dtype=F64)
    Ics = EYE3.expand(4, 3, 3) * 0.2
    M = inertia_matrix(ms, cs, Ics)
    for k in range(4):
        ref = pin.Inertia(float(ms[k]), cs[k].numpy(), Ics[k].numpy()).matrix()
        close(M[k], torch.from_numpy(ref), 1e-15)


@pytest.mark.parametrize("batch", BATCHES)
def test_inertia_transform_equals_pinocchio_se3_action(batch):
    """The origin-form inertia seen from the parent frame is Pinocchio's ``se3Action``."""
    R, p = pose(batch, seed=3)
    m = torch.rand(batch, generator=gen(4), dtype=F64) + 0.2
    c = randn(*batch, 3, seed=5)
    Bm = randn(*batch, 3, 3, seed=6)
    Ic = Bm @ Bm.mT + 0.1 * EYE3
    got = inertia_matrix_from_params(*inertia_transform(R, p, *inertia_params(m, c, Ic)))
    for k in np.ndindex(*batch):
        ref = pin.Inertia(float(m[k]), c[k].numpy(), Ic[k].numpy()).se3Action(
            pin.SE3(R[k].numpy(), p[k].numpy())).matrix()
        close(got[k], torch.from_numpy(ref), 1e-14)


def test_D_matrix_is_the_variation_of_the_rigid_body_equation():
    """Eqs. (14)-(15) corrected: df = M dvd + D dv, with f(v, vd) = M vd - [v .]^T M v."""
    g = gen(11)
    for _ in range(4):
        B = torch.randn(6, 6, generator=g, dtype=F64)
        M = inertia_matrix(torch.rand((), generator=g, dtype=F64) + 0.5,
                           torch.randn(3, generator=g, dtype=F64),
                           (B[:3, :3] @ B[:3, :3].T) + 0.1 * EYE3)
        v, vd = torch.randn(6, generator=g, dtype=F64), torch.randn(6, generator=g, dtype=F64)

        def f(v, vd, M=M):
            return M @ vd - motion_cross(v).T @ (M @ v)

        dv, dvd = jacfwd(f, argnums=(0, 1))(v, vd)
        close(D_matrix(M, v), dv, 1e-14)
        close(dvd, M, 1e-15)


@pytest.mark.parametrize("batch", BATCHES)
def test_apply_A_family_equals_dense_products(batch):
    R, p = pose(batch, seed=12)
    Y = randn(*batch, 6, 4, seed=13)
    A = A_matrix(R, p)
    Ainv = torch.linalg.inv(A)
    close(apply_A(R, p, Y), A @ Y, 1e-14)
    close(apply_A_inv(R, p, Y), Ainv @ Y, 1e-14)
    close(apply_A_invT(R, p, Y), Ainv.mT @ Y, 1e-14)
    close(apply_A_T(R, p, Y), A.mT @ Y, 1e-14)
    y = Y[..., 0]
    close(vec(apply_A_inv, R, p, y), (Ainv @ y[..., None])[..., 0], 1e-14)
    # broadcasting a single pose against a batch of vectors
    close(apply_A(R[..., :1, :, :] if batch else R, p[..., :1, :] if batch else p, Y),
          (A[..., :1, :, :] if batch else A) @ Y, 1e-14)


# --- SO(3) maps -------------------------------------------------------------------------


def test_so3_exp_vs_pinocchio_and_matrix_exp():
    q = torch.cat((rotvec((20,), seed=14), torch.zeros(1, 3, dtype=F64)))
    R = so3_exp(q)
    close(R, torch.linalg.matrix_exp(skew(q)), 1e-14)
    for k in range(q.shape[0]):
        close(R[k], torch.from_numpy(np.array(pin.exp3(q[k].numpy()))), 1e-14)
    close(R.mT @ R, EYE3.expand_as(R), 1e-14)


def test_so3_right_jacobian_vs_pinocchio_and_definition():
    """J_r = Jexp3 and exp(q + dq) = exp(q) exp(J_r dq) + O(dq^2)."""
    q = rotvec((8,), seed=15)
    Jr = so3_right_jacobian(q)
    for k in range(8):
        close(Jr[k], torch.from_numpy(np.array(pin.Jexp3(q[k].numpy()))), 1e-14)

        def tangent(dq, qk=q[k]):
            return so3_log(so3_exp(qk).mT @ so3_exp(qk + dq))

        close(Jr[k], jacfwd(tangent)(torch.zeros(3, dtype=F64)), 1e-14)


def test_so3_right_jacobian_jet_vs_jacfwd_in_time():
    q, qd, qdd = rotvec((6,), seed=16), randn(6, 3, seed=17), randn(6, 3, seed=18)
    J, Jd, Jdd = so3_right_jacobian_jet(q, qd, qdd)

    def Jt(t):
        return so3_right_jacobian(q + qd * t + qdd * t**2 / 2)

    t0 = torch.zeros((), dtype=F64)
    close(J, Jt(t0), 0)
    close(Jd, jacfwd(Jt)(t0), 1e-14)
    close(Jdd, jacfwd(jacfwd(Jt))(t0), 1e-13)
    J1, none1, none2 = so3_right_jacobian_jet(q, None, None)
    assert none1 is None and none2 is None
    close(J1, J, 0)
    J2, Jd2, none3 = so3_right_jacobian_jet(q, qd, None)
    assert none3 is None
    close(J2, J, 0)
    close(Jd2, Jd, 0)


# --- 100-digit reference at special angles --------------------------------------------------

mp = mpmath.mp


def _mp_coeffs(q):
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3) of an mpmath 3-vector."""
    t = mpmath.sqrt(sum(x * x for x in q))
    if t == 0:
        return mpmath.mpf(1), mpmath.mpf(1) / 2, mpmath.mpf(1) / 6
    return mpmath.sin(t) / t, (1 - mpmath.cos(t)) / t**2, (t - mpmath.sin(t)) / t**3


def _mp_skew(q):
    return mpmath.matrix([[0, -q[2], q[1]], [q[2], 0, -q[0]], [-q[1], q[0], 0]])


def _mp_exp(q):
    al, a, _ = _mp_coeffs(q)
    Q = _mp_skew(q)
    return mpmath.eye(3) + al * Q + a * Q * Q


def _mp_jr(q):
    _, a, b = _mp_coeffs(q)
    Q = _mp_skew(q)
    return mpmath.eye(3) - a * Q + b * Q * Q


def _mp_quat(q):
    t = mpmath.sqrt(sum(x * x for x in q))
    s = mpmath.mpf(1) / 2 if t == 0 else mpmath.sin(t / 2) / t
    return [x * s for x in q] + [mpmath.cos(t / 2)]


def _to_torch(m) -> torch.Tensor:
    if isinstance(m, list):
        return torch.tensor([float(x) for x in m], dtype=F64)
    return torch.tensor([[float(m[i, j]) for j in range(m.cols)] for i in range(m.rows)],
                        dtype=F64)


def _mp_vec(q: torch.Tensor):
    return [mpmath.mpf(float(x)) for x in q]


def _mp_grad(fn, q: torch.Tensor, h: str = "1e-30") -> torch.Tensor:
    """d fn / d q_i (stacked last) by a central difference at 100 digits."""
    with mp.workdps(100):
        x, h = _mp_vec(q), mpmath.mpf(h)
        cols = []
        for i in range(3):
            xp, xm = list(x), list(x)
            xp[i] += h
            xm[i] -= h
            fp, fm = fn(xp), fn(xm)
            if isinstance(fp, list):
                cols.append(_to_torch([(a - b) / (2 * h) for a, b in zip(fp, fm)]))
            else:
                cols.append(_to_torch((fp - fm) / (2 * h)))
    return torch.stack(cols, dim=-1)


def _mp_value(fn, q: torch.Tensor) -> torch.Tensor:
    with mp.workdps(100):
        return _to_torch(fn(_mp_vec(q)))


def _mp_jet(q, qd, qdd, h: str = "1e-20"):
    """J_r and its first two time derivatives along q + qd t + qdd t^2/2 (100 digits)."""
    with mp.workdps(100):
        x, xd, xdd, h = _mp_vec(q), _mp_vec(qd), _mp_vec(qdd), mpmath.mpf(h)

        def at(t):
            return _mp_jr([a + b * t + c * t**2 / 2 for a, b, c in zip(x, xd, xdd)])

        J0, Jp, Jm = at(0), at(h), at(-h)
        return _to_torch(J0), _to_torch((Jp - Jm) / (2 * h)), _to_torch((Jp - 2 * J0 + Jm) / h**2)


SPECIAL = {
    "zero": 0.0,
    "1e-9": 1e-9,
    "1e-4": 1e-4,
    "below_series_threshold": math.sqrt(2) - 1e-6,
    "above_series_threshold": math.sqrt(2) + 1e-6,
    "one": 1.0,
    "near_pi": math.pi - 1e-6,
}
DIRECTION = torch.tensor([0.48, -0.6, 0.64], dtype=F64)  # unit vector


@pytest.mark.parametrize("angle", list(SPECIAL.values()), ids=list(SPECIAL))
def test_so3_values_at_special_angles(angle):
    q = DIRECTION * angle
    close(so3_exp(q), _mp_value(_mp_exp, q), 1e-14)
    close(so3_right_jacobian(q), _mp_value(_mp_jr, q), 1e-14)
    close(rotvec_to_quat(q), _mp_value(_mp_quat, q), 1e-14)
    qd, qdd = torch.tensor([0.3, 0.5, -0.2], dtype=F64), torch.tensor([-0.4, 0.1, 0.7], dtype=F64)
    J, Jd, Jdd = so3_right_jacobian_jet(q, qd, qdd)
    rJ, rJd, rJdd = _mp_jet(q, qd, qdd)
    close(J, rJ, 1e-14)
    close(Jd, rJd, 1e-14)
    close(Jdd, rJdd, 1e-14)


@pytest.mark.parametrize("angle", list(SPECIAL.values()), ids=list(SPECIAL))
@pytest.mark.parametrize("mode", ["reverse", "forward"])
def test_so3_gradients_at_special_angles(angle, mode):
    """Autograd derivatives of exp, J_r and the quaternion are finite and exact."""
    q = DIRECTION * angle

    def jac(fn):
        if mode == "forward":
            return jacfwd(fn)(q)
        return torch.autograd.functional.jacobian(fn, q)

    for fn, ref in ((so3_exp, _mp_exp), (so3_right_jacobian, _mp_jr),
                    (rotvec_to_quat, _mp_quat)):
        g = jac(fn)
        assert torch.isfinite(g).all()
        close(g, _mp_grad(ref, q), 1e-14)
    # log(exp(q)) = q for |q| < pi: its derivative is the identity
    g = jac(lambda x: so3_log(so3_exp(x)))
    assert torch.isfinite(g).all()
    close(g, EYE3, 1e-14)
    g = jac(lambda x: quat_to_rotvec(rotvec_to_quat(x)))
    assert torch.isfinite(g).all()
    close(g, EYE3, 1e-14)


# --- log and quaternions ------------------------------------------------------------------


def test_so3_log_vs_pinocchio_and_round_trip():
    q = rotvec((30,), seed=19, max_angle=math.pi * 0.999)
    R = so3_exp(q)
    close(so3_log(R), q, 1e-14)
    for k in range(30):
        # near pi the log is ill-conditioned: pin.log3 of the same R is off q by up to ~5e-13
        # here (exp(q) = R to 4e-16), ours by 4e-16, so Pinocchio only bounds the agreement
        ref = torch.from_numpy(np.array(pin.log3(R[k].numpy())))
        close(so3_log(R[k]), ref, 1e-12)
        assert (so3_log(R[k]) - q[k]).abs().max() <= (ref - q[k]).abs().max() + 1e-15


@pytest.mark.parametrize("gap", [1e-6, 1e-9, 1e-12, 0.0])
def test_so3_log_near_pi(gap):
    axes = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.48, -0.6, 0.64],
                         [-0.36, 0.48, 0.8]], dtype=F64)
    q = axes * (math.pi - gap)
    R = so3_exp(q)
    log = so3_log(R)
    assert torch.isfinite(log).all()
    close(so3_exp(log), R, 1e-14)
    close(torch.linalg.norm(log, dim=-1), torch.full((5,), math.pi - gap, dtype=F64), 1e-15)
    if gap >= 1e-9:  # the rotation vector itself is recovered (|q| < pi, unambiguous)
        close(log, q, 1e-15)
    else:  # at (or within rounding of) pi, +q and -q are the same rotation
        sign = torch.sign((log * q).sum(-1, keepdim=True))
        close(log * sign, q, 1e-15)


def test_quaternion_conventions_and_round_trips():
    q = torch.cat((rotvec((20,), seed=20, max_angle=math.pi * 0.999),
                   torch.zeros(1, 3, dtype=F64)))
    quat = rotvec_to_quat(q)
    close(torch.linalg.norm(quat, dim=-1), torch.ones(21, dtype=F64), 1e-15)
    for k in range(21):
        ref = np.array(pin.Quaternion(pin.exp3(q[k].numpy())).coeffs())  # (x, y, z, w)
        ref = ref if ref[3] >= 0 else -ref
        close(quat[k], torch.from_numpy(ref), 1e-14)
    close(quat_to_rotvec(quat), q, 1e-14)
    close(quat_to_rotvec(-quat), q, 1e-14)  # the sign of the quaternion does not matter
    mq = matrix_to_quat(so3_exp(q))
    assert (mq[..., 3] >= 0).all()
    close(mq, quat, 1e-14)


def test_so3_log_second_derivatives_at_and_near_the_identity():
    """log(exp(q)) = q has a zero Hessian.  Through |xyz| the double backward was NaN at the
    identity and the Hessian 8e-9 at angle 2e-8 (cancellation in atan2(s, w) / s); the
    series in s^2 / w^2 keeps it at rounding."""
    axis = torch.tensor([0.48, -0.6, 0.64], dtype=F64)

    def log_exp(q):
        return so3_log(so3_exp(q))

    for t in (0.0, 1e-12, 1e-9, 2e-8, 1e-7, 1e-5, 1e-3, 0.014, 0.015, 0.1, 1.0, 3.0):
        H = torch.func.jacfwd(torch.func.jacrev(log_exp))(axis * t)
        assert float(H.abs().max()) < 1e-14, (t, float(H.abs().max()))
    q = torch.zeros(3, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(log_exp(q).square().sum(), q, create_graph=True)
    (hv,) = torch.autograd.grad(g.sum(), q)
    close(hv, torch.full((3,), 2.0, dtype=F64), 1e-15)


def test_quat_to_rotvec_does_not_depend_on_the_scale():
    """The small-angle switch is relative to the scale: a quaternion times 1e-9 gave 1.78
    instead of 1.287 rad (and the small-s series had the wrong sign, 6e-6 relative for a
    non-unit quaternion with small w)."""
    quat = torch.tensor([0.288, -0.36, 0.384, 0.8], dtype=F64)
    want = 2 * math.atan2(float(quat[:3].norm()), float(quat[3]))
    for scale in (1e-170, 1e-12, 1e-9, 1.0, 1e3, 1e155, 1e300):   # squares over/underflow
        assert abs(float(quat_to_rotvec(quat * scale).norm()) - want) < 1e-15, scale
    for scale in (1e-30, 1e20):
        got = float(quat_to_rotvec((quat * scale).float()).norm())
        assert abs(got - want) < 1e-6, scale
    identity = torch.tensor([0.0, 0.0, 0.0, 0.01], dtype=torch.float16)
    assert torch.equal(quat_to_rotvec(identity), torch.zeros(3, dtype=torch.float16))
    tiny = torch.tensor([0.48 * 9e-9, -0.6 * 9e-9, 0.64 * 9e-9, 3e-6], dtype=F64)
    want = 2 * math.atan2(9e-9, 3e-6)
    assert abs(float(quat_to_rotvec(tiny).norm()) / want - 1) < 1e-15
    half = so3_log(so3_exp(torch.tensor([1e-6, 0.0, 0.0])).half())
    assert torch.isfinite(half).all()                   # 1e-8 rounded to 0 in float16: NaN


def test_matrix_to_quat_every_branch():
    """Rotations near pi about each axis pick each of Shepperd's four candidates."""
    q = torch.tensor([[3.1, 0, 0], [0, 3.1, 0], [0, 0, 3.1], [0.1, 0.2, 0.3]], dtype=F64)
    R = so3_exp(q)
    quat = matrix_to_quat(R)
    for k in range(4):
        ref = np.array(pin.Quaternion(R[k].numpy()).coeffs())
        ref = ref if ref[3] >= 0 else -ref
        close(quat[k], torch.from_numpy(ref), 1e-15)


@pytest.mark.parametrize("batch", BATCHES)
def test_batch_shapes_match_looping(batch):
    q, qd, qdd = rotvec(batch, seed=21), randn(*batch, 3, seed=22), randn(*batch, 3, seed=23)
    R = so3_exp(q)
    J, Jd, Jdd = so3_right_jacobian_jet(q, qd, qdd)
    log, quat = so3_log(R), rotvec_to_quat(q)
    v = randn(*batch, 6, seed=24)
    assert R.shape == J.shape == Jd.shape == Jdd.shape == batch + (3, 3)
    assert log.shape == batch + (3,) and quat.shape == batch + (4,)
    assert A_matrix(R, q).shape == motion_cross(v).shape == force_cross(v).shape == \
        batch + (6, 6)
    flat = [x.reshape((-1,) + x.shape[len(batch):]) for x in (q, qd, qdd, R, J, Jd, Jdd, log,
                                                              quat)]
    for k in range(flat[0].shape[0]):
        qk, qdk, qddk = flat[0][k], flat[1][k], flat[2][k]
        close(so3_exp(qk), flat[3][k], 1e-15)
        for got, ref in zip(so3_right_jacobian_jet(qk, qdk, qddk), flat[4:7]):
            close(got, ref[k], 1e-15)
        close(so3_log(flat[3][k]), flat[7][k], 1e-15)
        close(rotvec_to_quat(qk), flat[8][k], 1e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.3, 0.5 - 1e-6, 0.5 + 1e-6, 1.0, 2.0,
                                   math.pi - 1e-6, math.pi, 4.0, 6.0])
def test_so3_right_jacobian_inverse_closed_form(angle):
    from torchcmtm.spatial import so3_right_jacobian_inv

    axis = torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64)
    q = axis / axis.norm() * angle
    Jr = so3_right_jacobian(q)
    assert torch.allclose(so3_right_jacobian_inv(q), torch.linalg.inv(Jr), atol=1e-13,
                          rtol=1e-13)


def test_integer_rotation_vectors_are_refused():
    """The series constants took the input's dtype: integer rotation vectors truncated them
    and gave a wrong, non-orthogonal matrix."""
    from torchcmtm.spatial import so3_exp, so3_right_jacobian

    for fn in (so3_exp, so3_right_jacobian):
        with pytest.raises(TypeError, match="expected a floating-point tensor, got dtype "
                                            "torch.int64"):
            fn(torch.tensor([0, 0, 1]))


def test_shape_checks_of_the_conversions():
    """Wrong trailing shapes were taken silently: principal moments (3,) broadcast as a row
    of the inertia, a 4-vector gave a (5,) quaternion, a 3x4 matrix a rotation vector."""
    from torchcmtm.spatial import (
        inertia_matrix,
        matrix_to_quat,
        rotvec_to_quat,
        so3_log,
        so3_right_jacobian_jet,
    )

    f64 = dict(dtype=torch.float64)
    with pytest.raises(ValueError, match=r"inertia_com must have shape \(\*, 3, 3\), got \(3,\)"):
        inertia_matrix(torch.tensor(2.0, **f64), torch.zeros(3, **f64),
                       torch.tensor([1.0, 2.0, 3.0], **f64))
    with pytest.raises(ValueError, match=r"q must have shape \(\*, 3\), got \(4,\)"):
        rotvec_to_quat(torch.randn(4, **f64))
    for fn in (so3_log, matrix_to_quat):
        with pytest.raises(ValueError, match=r"R must have shape \(\*, 3, 3\), got \(3, 4\)"):
            fn(torch.randn(3, 4, **f64))
    with pytest.raises(ValueError, match="qdd needs qd"):
        so3_right_jacobian_jet(torch.randn(3, **f64), None, torch.randn(3, **f64))
