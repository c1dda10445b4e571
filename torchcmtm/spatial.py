"""Spatial algebra of Sec. III.A: skew, A(p, R), [v.], [f.], M, and SO(3) maps.

Conventions (shared by the whole library):

* spatial vectors are ``[linear; angular]`` and expressed in a local frame: a twist is
  ``v = [v; w]`` (eq. 7), a wrench is ``f = [f; n]`` (eq. 12 with R^T, docs/equations.md sec. 1);
* a pose is stored as ``(R, p)``: ``R (*, 3, 3)`` and ``p (*, 3)`` of a frame in its parent
  frame; the 6x6 matrix of eq. 6 is only built where a caller needs it (:func:`A_matrix`);
* every function broadcasts over leading batch dimensions ``*``.

These are the unchecked primitives of the library's hot paths: they assume real
floating-point tensors of the stated shapes (the public functions of the other modules
check their inputs before calling them); only the dtype of the SO(3) series input and the
trailing shapes of :func:`inertia_matrix`, :func:`matrix_to_quat` (and so :func:`so3_log`)
and :func:`rotvec_to_quat` are checked.

Notation table (code name -> symbol -> equation):

==================  =====================  ========
``skew(x)``         [x x]                  (3)
``A_matrix``        A(p, R)                (6)
``motion_cross``    [v .]                  (8)
``force_cross``     [f .]                  (16)
``inertia_matrix``  M                      (11)
``D_matrix``        D = -([Mv .] + [v .]^T M)   (15, corrected: docs/equations.md sec. 1)
``so3_exp``         exp([q x])             Rodrigues
``so3_right_jacobian``  J_r(q)             docs/equations.md sec. 6
==================  =====================  ========
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from ._cache import SharedCache

# Coefficient series of the SO(3) maps are used for theta^2 below this value; above it the
# closed forms have no harmful cancellation.  14 terms make the series exact in float64 there.
_SERIES_THRESHOLD = 2.0
_SERIES_TERMS = 14


def _levi_civita() -> list[list[list[float]]]:
    """``E[k][i][j]``, the coefficient of ``x_k`` in ``[x x]_{ij}`` (eq. 3)."""
    E = [[[0.0] * 3 for _ in range(3)] for _ in range(3)]
    for k, i, j, sgn in ((0, 2, 1, 1), (0, 1, 2, -1), (1, 0, 2, 1), (1, 2, 0, -1),
                         (2, 1, 0, 1), (2, 0, 1, -1)):
        E[k][i][j] = float(sgn)
    return E


def _skew_blocks(n_rows: int, blocks: tuple[tuple[int, int, int, float], ...]
                 ) -> list[list[float]]:
    """(n_rows, 36) map of a vector x to a 6 x 6 matrix (row-major) with skew blocks: each
    ``(first, r0, c0, sign)`` of ``blocks`` puts ``sign [x[first:first+3] x]`` at rows
    ``r0:r0+3``, columns ``c0:c0+3``."""
    E, T = _levi_civita(), [[0.0] * 36 for _ in range(n_rows)]
    for first, r0, c0, sign in blocks:
        for k in range(3):
            for i in range(3):
                for j in range(3):
                    T[first + k][6 * (r0 + i) + c0 + j] = sign * E[k][i][j]
    return T


def _skew_table() -> list[list[float]]:
    """(3, 9): ``[x x]`` (row-major) ``= x @ table`` (eq. 3)."""
    return [[e for r in E_k for e in r] for E_k in _levi_civita()]


def _motion_table() -> list[list[float]]:
    """(6, 36): ``[v .]`` (row-major) ``= v @ table`` (eq. 8): ``[w x]`` on the diagonal,
    ``[v x]`` top right."""
    return _skew_blocks(6, ((3, 0, 0, 1.0), (3, 3, 3, 1.0), (0, 0, 3, 1.0)))


def _force_table() -> list[list[float]]:
    """(6, 36): ``[f .]`` (row-major) ``= f @ table`` (eq. 16): ``[f x]`` top right and bottom
    left, ``[n x]`` bottom right."""
    return _skew_blocks(6, ((0, 0, 3, 1.0), (0, 3, 0, 1.0), (3, 3, 3, 1.0)))


def _inertia_table() -> list[list[float]]:
    """(13, 36): ``M`` of eq. (11) (row-major) ``= [m, h, Ibar (row-major)] @ table``:
    ``[[m E, -[h x]], [[h x], Ibar]]``."""
    T = _skew_blocks(13, ((1, 0, 3, -1.0), (1, 3, 0, 1.0)))
    for i in range(3):
        T[0][7 * i] = 1.0                                          # m E
    for k in range(9):
        T[4 + k][6 * (3 + k // 3) + 3 + k % 3] = 1.0               # Ibar
    return T


_CONSTANTS = SharedCache(1024)


def _constant(build: Callable[..., list], like: Tensor, *args: int) -> Tensor:
    """The constant table ``build(*args)`` (nested lists of floats) as a tensor in the dtype
    and device of ``like``, cached (:class:`~torchcmtm._cache.SharedCache`).

    ``build`` computes the table from literals and module-level scalars, so that under
    ``torch.compile``, which traces it, the tensor is a constant of the graph on ``like``'s
    device, guarded by a few checks of the functions only: a module-level tensor would be an
    input of the graph, converted (on a GPU, copied from the host) in every call, and each
    entry of a module-level list would be guarded.
    """
    if not like.is_floating_point():
        raise TypeError(f"expected a floating-point tensor, got dtype {like.dtype} (integer "
                        "input would truncate the constants)")
    return _CONSTANTS.get((build, args, like.dtype, like.device),
                          lambda: torch.tensor(build(*args), dtype=like.dtype, device=like.device))


def _require_shape(name: str, x: Tensor, trailing: tuple[int, ...]) -> None:
    """ValueError unless ``x`` ends in the dimensions ``trailing`` (shape only)."""
    if tuple(x.shape[x.ndim - len(trailing):]) != trailing or x.ndim < len(trailing):
        want = ", ".join(map(str, trailing))
        raise ValueError(f"{name} must have shape (*, {want}), got {tuple(x.shape)}")


def mm(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` for batches of small matrices a (*, n, k), b (*, k, m), broadcasting.

    Eager: ``torch.matmul``.  Under ``torch.compile`` with ``k <= 3``: the k products
    broadcast and summed, which inductor fuses with the surrounding elementwise work (a
    batched matmul is an external kernel that does not fuse and is slow for 3x3 factors;
    for larger k the fused reductions would recompute their inputs, so matmul stays).
    """
    if torch.compiler.is_compiling() and a.shape[-1] <= 3:
        return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)
    return a @ b


def skew(x: Tensor) -> Tensor:
    """Skew-symmetric matrix ``[x x]`` of eq. (3): ``skew(x) @ y == cross(x, y)``.

    x: (*, 3) -> (*, 3, 3); one matrix product with a constant structure tensor.
    """
    return (x @ _constant(_skew_table, x)).unflatten(-1, (3, 3))


def A_matrix(R: Tensor, p: Tensor) -> Tensor:
    """6x6 transformation matrix ``A(p, R) = [[R, [p x] R], [O, R]]`` of eq. (6).

    R: (*, 3, 3), p: (*, 3) -> (*, 6, 6).  ``A @ v`` maps a twist from the child frame to the
    parent frame; ``A^{-T} @ f`` does the same for a wrench.
    """
    R, p = torch.broadcast_tensors(R, p[..., None].expand(p.shape + (3,)))
    p = p[..., 0]
    top = torch.cat((R, mm(skew(p), R)), dim=-1)
    bottom = torch.cat((torch.zeros_like(R), R), dim=-1)
    return torch.cat((top, bottom), dim=-2)


def motion_cross(v: Tensor) -> Tensor:
    """Motion cross operator ``[v .] = [[[w x], [v x]], [O, [w x]]]`` of eq. (8).

    v: (*, 6) -> (*, 6, 6); ``motion_cross(v1) @ v2`` is the product v1 . v2 (Lie bracket).
    """
    return (v @ _constant(_motion_table, v)).unflatten(-1, (6, 6))


def matmul_motion_cross(X: Tensor, v: Tensor) -> Tensor:
    """``X @ [v .]`` (eq. 8) for rows X (*, n, 6) and a twist v (*, 6).

    Eager: a batched matmul with the operator (on CPUs it uses the intra-op threads, the
    cross products below do not).  Under ``torch.compile``: with ``[v .] = [[W, V], [O, W]]``
    and ``x^T [w x] = (x x w)^T`` for each row x, the product is
    ``[X_a x w, X_a x v_lin + X_b x w]`` (row-wise cross products of the linear and angular
    halves ``X_a``, ``X_b``), elementwise work that inductor fuses.
    """
    if not torch.compiler.is_compiling():
        return X @ motion_cross(v)
    w, lin = v[..., None, 3:], v[..., None, :3]
    Xa, Xb = X[..., :3], X[..., 3:]
    return torch.cat((cross(Xa, w), cross(Xa, lin) + cross(Xb, w)), dim=-1)


def force_cross(f: Tensor) -> Tensor:
    """Force operator ``[f .] = [[O, [f x]], [[f x], [n x]]]`` of eq. (16).

    f: (*, 6) -> (*, 6, 6).  It satisfies ``[v .]^T f = +[f .] v`` (the identity of eq. 16 as
    corrected in docs/equations.md sec. 1).
    """
    return (f @ _constant(_force_table, f)).unflatten(-1, (6, 6))


def inertia_matrix(mass: Tensor, com: Tensor, inertia_com: Tensor) -> Tensor:
    """Spatial inertia ``M`` of eq. (11) about the frame origin, in the local frame.

    mass: (*,), com: (*, 3) centre of mass, inertia_com: (*, 3, 3) inertia tensor about the
    centre of mass (axes of the local frame) -> (*, 6, 6).  Equals
    ``pinocchio.Inertia(m, c, I_c).matrix()``.
    """
    _require_shape("com", com, (3,))
    _require_shape("inertia_com", inertia_com, (3, 3))
    m = mass[..., None, None]
    C = skew(com)
    eye = torch.eye(3, dtype=C.dtype, device=C.device)
    top = torch.cat((m * eye.expand_as(C), m * C.transpose(-1, -2)), dim=-1)
    bottom = torch.cat((m * C, inertia_com + m * mm(C, C.transpose(-1, -2))), dim=-1)
    return torch.cat((top, bottom), dim=-2)


def inertia_params(mass: Tensor, com: Tensor, inertia_com: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """Inertia about the frame origin as ``(m, h, Ibar)``: ``h = m c``, ``Ibar = I_c - m [c x]^2``.

    The 6x6 matrix of eq. (11) is ``[[m E, -[h x]], [[h x], Ibar]]``; in this form inertias
    of bodies expressed in one frame add.  mass (*,), com (*, 3), inertia_com (*, 3, 3).
    """
    C = skew(com)
    return mass, mass[..., None] * com, inertia_com - mass[..., None, None] * mm(C, C)


def inertia_apply(m: Tensor, h: Tensor, Ibar: Tensor, x: Tensor) -> Tensor:
    """``M @ x`` for twists x (*, 6) from the origin form: ``[m x - h x w; h x x + Ibar w]``."""
    xl, xa = x[..., :3], x[..., 3:]
    return torch.cat((m[..., None] * xl - cross(h, xa), cross(h, xl) + rot(Ibar, xa)), dim=-1)


def inertia_transform(R: Tensor, p: Tensor, m: Tensor, h: Tensor, Ibar: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Origin-form inertia of a body seen from the parent frame, ``A^{-T} M A^{-1}``.

    ``(R, p)`` is the body frame in the parent frame.  Returns ``(m, m p + R h,
    R Ibar R^T - m [p x]^2 - [p x][h' x] - [h' x][p x])`` with ``h' = R h`` (parallel axes),
    the last three terms formed by ``[a x][b x] = b a^T - (a . b) E``: ``- m p p^T - p h'^T
    - h' p^T + (m |p|^2 + 2 p . h') E``.
    """
    hr = rot(R, h)
    ph = p[..., :, None] * hr[..., None, :]
    d = m[..., None] * (p * p).sum(-1, keepdim=True) + 2 * (p * hr).sum(-1, keepdim=True)
    E = torch.eye(3, dtype=p.dtype, device=p.device)
    I = (mm(mm(R, Ibar), R.mT) - m[..., None, None] * (p[..., :, None] * p[..., None, :])
         - ph - ph.mT + d[..., None] * E)
    return m, m[..., None] * p + hr, I


def inertia_matrix_from_params(m: Tensor, h: Tensor, Ibar: Tensor) -> Tensor:
    """The 6x6 ``M`` of eq. (11) from the origin form ``(m, h, Ibar)``. -> (*, 6, 6)."""
    batch = torch.broadcast_shapes(m.shape, h.shape[:-1], Ibar.shape[:-2])
    packed = torch.cat((m.expand(batch)[..., None], h.expand(batch + (3,)),
                        Ibar.expand(batch + (3, 3)).flatten(-2)), dim=-1)
    return (packed @ _constant(_inertia_table, packed)).unflatten(-1, (6, 6))


def D_matrix(M: Tensor, v: Tensor) -> Tensor:
    """``D = -([(M v) .] + [v .]^T M)`` (eq. 15 as corrected in docs/equations.md sec. 1).

    With it the variation of the rigid-body equation (13) is ``df = M dvd + D dv`` (eq. 14,
    corrected).  ``[(M v) .]`` is the *force* operator of eq. (16).  M: (*, 6, 6), v: (*, 6)
    -> (*, 6, 6).
    """
    Mv = (M @ v[..., None])[..., 0]
    return -(force_cross(Mv) + motion_cross(v).transpose(-1, -2) @ M)


# --- transforms applied without forming A --------------------------------------------------


def apply_A(R: Tensor, p: Tensor, Y: Tensor) -> Tensor:
    """``A(p, R) @ Y`` for Y (*, 6, n): ``[R y + p x (R w); R w]``."""
    lin = mm(R, Y[..., :3, :])
    ang = mm(R, Y[..., 3:, :])
    return torch.cat((lin + mm(skew(p), ang), ang), dim=-2)


def apply_A_inv(R: Tensor, p: Tensor, Y: Tensor) -> Tensor:
    """``A(p, R)^{-1} @ Y`` for Y (*, 6, n): ``[R^T (y - p x w); R^T w]``."""
    Rt = R.mT
    lin = Y[..., :3, :] - mm(skew(p), Y[..., 3:, :])
    return torch.cat((mm(Rt, lin), mm(Rt, Y[..., 3:, :])), dim=-2)


def apply_A_invT(R: Tensor, p: Tensor, F: Tensor) -> Tensor:
    """``A(p, R)^{-T} @ F`` for wrenches F (*, 6, n): ``[R f; p x (R f) + R n]``.

    Maps a wrench from the child frame to the parent frame (eq. 38).
    """
    lin = mm(R, F[..., :3, :])
    ang = mm(R, F[..., 3:, :])
    return torch.cat((lin, ang + mm(skew(p), lin)), dim=-2)


def apply_A_T(R: Tensor, p: Tensor, F: Tensor) -> Tensor:
    """``A(p, R)^T @ F`` for wrenches F (*, 6, n): ``[R^T f; R^T (n - p x f)]``."""
    Rt = R.mT
    ang = F[..., 3:, :] - mm(skew(p), F[..., :3, :])
    return torch.cat((mm(Rt, F[..., :3, :]), mm(Rt, ang)), dim=-2)


def vec(fn, R: Tensor, p: Tensor, y: Tensor) -> Tensor:
    """Apply one of the ``apply_*`` maps to vectors y (*, 6) instead of matrices."""
    return fn(R, p, y[..., None])[..., 0]


def rot(R: Tensor, x: Tensor) -> Tensor:
    """``R @ x`` for 3-vectors x (*, 3)."""
    return mm(R, x[..., None])[..., 0]


def rot_T(R: Tensor, x: Tensor) -> Tensor:
    """``R^T @ x`` for 3-vectors x (*, 3)."""
    return mm(x[..., None, :], R)[..., 0, :]


def A_vec(R: Tensor, p: Tensor, x: Tensor) -> Tensor:
    """``A(p, R) @ x`` for twists x (*, 6): ``[R x + p x (R w); R w]`` (eq. 6)."""
    lin, ang = rot(R, x[..., :3]), rot(R, x[..., 3:])
    return torch.cat((lin + cross(p, ang), ang), dim=-1)


def A_inv_vec(R: Tensor, p: Tensor, x: Tensor) -> Tensor:
    """``A(p, R)^{-1} @ x`` for twists x (*, 6): ``[R^T (x - p x w); R^T w]``."""
    return torch.cat((rot_T(R, x[..., :3] - cross(p, x[..., 3:])), rot_T(R, x[..., 3:])), dim=-1)


def A_inv_rows(R: Tensor, p: Tensor, X: Tensor) -> Tensor:
    """``A(p, R)^{-1}`` applied to the k twists of X (*, k, 6) with one R (*, 3, 3), p (*, 3).

    Row-vector form ``x^T R`` of :func:`A_inv_vec`, so one matrix product serves all k rows.
    """
    lin = X[..., :3] - cross(p[..., None, :], X[..., 3:])
    return torch.cat((mm(lin, R), mm(X[..., 3:], R)), dim=-1)


def A_invT_vec(R: Tensor, p: Tensor, f: Tensor) -> Tensor:
    """``A(p, R)^{-T} @ f`` for wrenches f (*, 6): ``[R f; p x (R f) + R n]`` (eq. 38)."""
    lin = rot(R, f[..., :3])
    return torch.cat((lin, cross(p, lin) + rot(R, f[..., 3:])), dim=-1)


def force_cross_vec(f: Tensor, u: Tensor) -> Tensor:
    """``[f .] u`` for a wrench f and a twist u (*, 6) (eq. 16).

    Eager: the operator of :func:`force_cross` times u (on CPUs two batched products are
    about twice as fast as three cross products of 3-vector views); under ``torch.compile``:
    cross products of the halves, elementwise work that inductor fuses.
    """
    if not torch.compiler.is_compiling():
        return (force_cross(f) @ u[..., None])[..., 0]
    fl = f[..., :3]
    return torch.cat((cross(fl, u[..., 3:]), cross(fl, u[..., :3]) + cross(f[..., 3:], u[..., 3:])),
                     dim=-1)


# --- SO(3) exponential and right Jacobian with small-angle series ---------------------------


def _series_coefficients(deriv: int) -> list[list[float]]:
    """(terms, 3) Horner coefficients, highest power first, of ``d^deriv/ds^deriv sum_k
    (-1)^k s^k / (2k + first)!`` for ``first = 1, 2, 3`` (columns)."""
    rows = []
    for k in range(deriv, _SERIES_TERMS):
        scale = math.prod(range(k - deriv + 1, k + 1))
        rows.append([(-1) ** k / math.factorial(2 * k + first) * scale for first in (1, 2, 3)])
    return rows[::-1]


def _series_orders() -> list[float]:
    """The orders ``n = 1, 2, 3`` of the three functions of :func:`so3_coefficients`."""
    return [1.0, 2.0, 3.0]


def _series(s: Tensor, deriv: int) -> Tensor:
    """The three series of :func:`_series_coefficients` at s (*,) by Horner's rule, all at
    once: (3, *)."""
    C = _constant(_series_coefficients, s, deriv)
    C = C.reshape(C.shape + (1,) * s.ndim)                             # (terms, 3, 1...)
    out = C[0].expand((3,) + s.shape)
    for c in C[1:]:
        out = torch.addcmul(c, out, s)
    return out


def so3_coefficients(s: Tensor, deriv: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """Coefficients of the SO(3) maps as functions of ``s = theta^2`` and their s-derivatives.

    Returns ``(alpha, a, b)`` (or their ``deriv``-th derivatives w.r.t. s, deriv in 0..2) with
    ``alpha = sin(t)/t``, ``a = (1 - cos t)/t^2``, ``b = (t - sin t)/t^3``, ``t = sqrt(s)``.
    Small ``s`` uses the Taylor series; the discarded branch only ever sees a safe input, so
    no NaN reaches values or gradients (also at exactly ``s = 0``).

    The three functions are ``f_n = g_n / t^n`` (n = 1, 2, 3; ``g = (sin t, 1 - cos t,
    t - sin t)``), evaluated side by side along a leading axis: ``f_n' = g_n' / t^n -
    n g_n / t^(n+1)``, ``f_n'' = g_n'' / t^n - 2 n g_n' / t^(n+1) + n (n+1) g_n / t^(n+2)``,
    chained to s by ``d/ds = d/dt / (2t)``.
    """
    small = s < _SERIES_THRESHOLD
    s_small = torch.where(small, s, torch.zeros_like(s))
    s_big = torch.where(small, torch.full_like(s, _SERIES_THRESHOLD), s)
    t = torch.sqrt(s_big)
    sn, cs = torch.sin(t), torch.cos(t)
    it = 1 / t
    powers = [torch.stack((it, it * it, it * it * it))]                  # t^-n, (3, *)
    for _ in range(deriv):
        powers.append(powers[-1] * it)
    omc = 1 - cs
    g = [torch.stack((sn, omc, t - sn))]
    if deriv >= 1:
        g.append(torch.stack((cs, sn, omc)))
    if deriv == 2:
        g.append(torch.stack((-sn, cs, sn)))
    n = _constant(_series_orders, s).reshape((3,) + (1,) * s.ndim)
    if deriv == 0:
        big = g[0] * powers[0]
    elif deriv == 1:
        big = (g[1] * powers[0] - n * g[0] * powers[1]) * (0.5 * it)
    else:
        f_t = g[1] * powers[0] - n * g[0] * powers[1]
        f_tt = g[2] * powers[0] - 2 * n * g[1] * powers[1] + n * (n + 1) * g[0] * powers[2]
        big = (t * f_tt - f_t) * (0.25 * it * it * it)
    out = torch.where(small, _series(s_small, deriv), big)
    return out[0], out[1], out[2]


def so3_exp(q: Tensor) -> Tensor:
    """Rotation matrix ``exp([q x]) = E + alpha [q x] + a [q x]^2`` of a rotation vector.

    q: (*, 3) angle-axis vector -> (*, 3, 3).  Exact and differentiable at q = 0.
    """
    alpha, a, _ = so3_coefficients((q * q).sum(-1))
    Q = skew(q)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    return eye + alpha[..., None, None] * Q + a[..., None, None] * mm(Q, Q)


def so3_right_jacobian(q: Tensor) -> Tensor:
    """Right Jacobian ``J_r(q) = E - a [q x] + b [q x]^2`` (docs/equations.md sec. 6).

    ``exp([(q + dq) x]) = exp([q x]) exp([(J_r dq) x]) + O(dq^2)``, so the body angular
    velocity of R(t) = exp([q(t) x]) is ``psi = J_r(q) qdot``.  q: (*, 3) -> (*, 3, 3).
    """
    return so3_right_jacobian_jet(q, None, None)[0]


# Series of c(s) = 1/t^2 - cot(t/2)/(2t) = -sum_{n>=1} (-1)^n B_2n t^(2n-2) / (2n)!, t^2 = s
_JINV_SERIES_THRESHOLD = 0.25
_BERNOULLI = (1 / 6, -1 / 30, 1 / 42, -1 / 30, 5 / 66, -691 / 2730, 7 / 6)


def so3_right_jacobian_inv(q: Tensor) -> Tensor:
    """``J_r(q)^{-1} = E + [q x]/2 + (1/t^2 - cot(t/2)/(2t)) [q x]^2``, t = |q| < 2 pi.

    Closed form (no linear solve); Taylor series in ``t^2`` for small angles.  (*, 3) ->
    (*, 3, 3).
    """
    s = (q * q).sum(-1)
    small = s < _JINV_SERIES_THRESHOLD
    s_small = torch.where(small, s, torch.zeros_like(s))
    t = torch.sqrt(torch.where(small, torch.ones_like(s), s))
    big = 1 / t**2 - torch.cos(t / 2) / (2 * t * torch.sin(t / 2))
    series = torch.zeros_like(s)
    for n in range(len(_BERNOULLI), 0, -1):
        series = series * s_small - (-1) ** n * _BERNOULLI[n - 1] / math.factorial(2 * n)
    c = torch.where(small, series, big)[..., None, None]
    Q = skew(q)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    return eye + 0.5 * Q + c * mm(Q, Q)


def so3_right_jacobian_jet(
    q: Tensor, qd: Tensor | None, qdd: Tensor | None
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """``(J_r, dJ_r/dt, d^2J_r/dt^2)`` along q(t) with q(0)=q, q'(0)=qd, q''(0)=qdd.

    Equals ``jacfwd`` twice in t of ``so3_right_jacobian(q + qd t + qdd t^2 / 2)`` at t = 0
    (docs/equations.md sec. 6: J_r-dot and J_r-double-dot of the jet map).  q, qd, qdd: (*, 3);
    pass ``qd=None`` for J_r alone and ``qdd=None`` for ``(J_r, dJ_r/dt)``.  Returns
    (*, 3, 3) tensors (None where not requested).
    """
    if qd is None and qdd is not None:
        raise ValueError("so3_right_jacobian_jet: qdd needs qd (pass zeros for a jet at rest)")
    s = (q * q).sum(-1)
    _, a, b = (c[..., None, None] for c in so3_coefficients(s))
    Q = skew(q)
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    QQ = mm(Q, Q)
    J = eye - a * Q + b * QQ
    if qd is None:
        return J, None, None
    _, a1, b1 = (c[..., None, None] for c in so3_coefficients(s, 1))
    sd = (2 * (q * qd).sum(-1))[..., None, None]
    ad, bd = a1 * sd, b1 * sd
    Qd = skew(qd)
    QdQ = mm(Qd, Q) + mm(Q, Qd)
    Jd = -ad * Q - a * Qd + bd * QQ + b * QdQ
    if qdd is None:
        return J, Jd, None
    _, a2, b2 = (c[..., None, None] for c in so3_coefficients(s, 2))
    sdd = (2 * ((qd * qd).sum(-1) + (q * qdd).sum(-1)))[..., None, None]
    add, bdd = a2 * sd**2 + a1 * sdd, b2 * sd**2 + b1 * sdd
    Qdd = skew(qdd)
    Jdd = (
        -add * Q - 2 * ad * Qd - a * Qdd
        + bdd * QQ + 2 * bd * QdQ + b * (mm(Qdd, Q) + 2 * mm(Qd, Qd) + mm(Q, Qdd))
    )
    return J, Jd, Jdd


def so3_log(R: Tensor) -> Tensor:
    """Rotation vector q with ``so3_exp(q) == R``, |q| in [0, pi]. R: (*, 3, 3) -> (*, 3).

    Goes through the unit quaternion, which is accurate at every angle including near pi.
    """
    return quat_to_rotvec(matrix_to_quat(R))


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion ``(x, y, z, w)`` (Pinocchio's coefficient order) of a rotation matrix.

    R: (*, 3, 3) -> (*, 4) with w >= 0.  Shepperd's method: the largest of the four
    candidates is used, so it is accurate for every rotation.
    """
    _require_shape("R", R, (3, 3))
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack(
        (
            torch.stack((1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0],
                         m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]), -1),
            torch.stack((m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr,
                         m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]), -1),
            torch.stack((m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                         1 + 2 * m[..., 2, 2] - tr, m[..., 1, 0] - m[..., 0, 1]), -1),
            torch.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                         m[..., 1, 0] - m[..., 0, 1], 1 + tr), -1),
        ),
        dim=-2,
    )
    diag = torch.stack((cands[..., 0, 0], cands[..., 1, 1], cands[..., 2, 2], cands[..., 3, 3]), -1)
    best = diag.argmax(-1)
    quat = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4)))[..., 0, :]
    quat = quat / torch.linalg.norm(quat, dim=-1, keepdim=True)
    return torch.where(quat[..., 3:] < 0, -quat, quat)


def quat_to_rotvec(quat: Tensor) -> Tensor:
    """Rotation vector of a quaternion ``(x, y, z, w)`` (unit, or any non-zero multiple of
    one: the result does not depend on the scale). (*, 4) -> (*, 3), |q| <= pi.

    ``q = xyz * 2 atan2(s, w) / s`` with ``s = |xyz|``.  Where ``x = s^2 / w^2 < 1e-4``
    (angles below about 0.02 rad, a test relative to the scale) the factor is the series
    ``atan(sqrt(x)) / sqrt(x) = sum_k (-1)^k x^k / (2k + 1)`` (seven terms: exact in
    float64), times ``2 / w``, which keeps first and second derivatives exact and finite
    at the identity, where ``|xyz|`` has none.  Quaternions whose squares would overflow or
    underflow are first scaled by a power of two (exact), so any normal floating-point
    scale works.
    """
    quat = torch.where(quat[..., 3:] < 0, -quat, quat)
    info = torch.finfo(quat.dtype)
    m = quat.detach().abs().amax(-1, keepdim=True)
    safe = (m > 1e4 * math.sqrt(info.tiny)) & (m < math.sqrt(info.max) / 4)
    k = torch.where(safe | (m == 0), torch.zeros_like(m), torch.floor(torch.log2(m)))
    quat = quat * torch.pow(2.0, -k)
    xyz, w = quat[..., :3], quat[..., 3]
    s2 = (xyz * xyz).sum(-1)
    small = s2 < 1e-4 * (w * w)
    # the unselected branch of each where gets safe inputs, so that its gradient is 0, not NaN
    w_s = torch.where(small, w, torch.ones_like(w))
    x = torch.where(small, s2 / (w_s * w_s), torch.zeros_like(s2))
    series = torch.zeros_like(x)
    for k in range(6, -1, -1):
        series = series * x + (-1) ** k / (2 * k + 1)
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    scale = torch.where(small, 2 * series / w_s, 2 * torch.atan2(s, w) / s)
    return xyz * scale[..., None]


def rotvec_to_quat(q: Tensor) -> Tensor:
    """Unit quaternion ``(x, y, z, w)`` of a rotation vector. (*, 3) -> (*, 4)."""
    _require_shape("q", q, (3,))
    # with u = |q| / 2: sin(u) / |q| = alpha(u^2) / 2 and cos(u) = 1 - u^2 a(u^2)
    u2 = (q * q).sum(-1) / 4
    alpha, a, _ = so3_coefficients(u2)
    return torch.cat((q * (alpha / 2)[..., None], (1 - u2 * a)[..., None]), dim=-1)


def cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product of 3-vectors (*, 3) with broadcasting over any leading dimensions."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b)


def cross_motion(a: Tensor, b: Tensor) -> Tensor:
    """``[a .] b`` for twists a, b (*, 6) (eq. 8).

    Eager: :func:`motion_cross` of a times b (as :func:`force_cross_vec`); under
    ``torch.compile``: cross products of the halves, without the 6x6 matrix.
    """
    if not torch.compiler.is_compiling():
        return (motion_cross(a) @ b[..., None])[..., 0]
    wa = a[..., 3:]
    lin = cross(wa, b[..., :3]) + cross(a[..., :3], b[..., 3:])
    return torch.cat((lin, cross(wa, b[..., 3:])), dim=-1)


def cross_motion_T(v: Tensor, f: Tensor) -> Tensor:
    """``[v .]^T f = [f .] v`` for a twist v and a wrench f (*, 6) (eqs. 13, 16):
    :func:`force_cross_vec`."""
    return force_cross_vec(f, v)
