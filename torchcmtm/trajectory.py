"""Uniform B-spline joint trajectories with analytic time derivatives.

A trajectory is ``q(t) = sum_i B_i(t) a_i`` with uniform B-spline bases ``B_i`` and control
points ``a_i`` (paper: "Comprehensive Theory of Differential Kinematics and Dynamics for Motion
Optimization", Sec. II).  Because ``q``, ``qd`` and ``qdd`` are linear in the control points,
the gradient chain of a motion optimiser (eq. 2) needs ``dq/da = B0 (kron) I``, ``dqd/da =
B1 (kron) I`` and ``dqdd/da = B2 (kron) I``, i.e. just the basis matrices returned by
:func:`bspline_basis` (or :meth:`BSplineTrajectory.basis_matrices`).

Knot layout.  For ``n_basis`` bases of degree ``p`` with knot spacing ``h`` the knots are
``t0 + (j - p) h`` for ``j = 0 .. n_basis + p``, so basis ``i`` is supported on
``[t0 + (i - p) h, t0 + (i + 1) h]`` and the bases form a partition of unity exactly on the
supported interval ``[t0, t0 + (n_basis - p) h]``.  The paper's Sec. V setting -- 24 bases of
degree 4 spaced 0.1 s apart -- therefore spans exactly ``[0, 2]`` s.
"""

from __future__ import annotations

import math
import numbers
import reprlib
from collections.abc import Sequence
from fractions import Fraction
from functools import cache
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ._checks import as_real, bits_float, check_int, check_layout, float_bits, layout_tensor
from .spatial import _constant

__all__ = ["bspline_basis", "bspline_support", "BSplineTrajectory"]

ArrayLike = Tensor | np.ndarray | Sequence[float] | float
Times = Tensor | np.ndarray | Sequence[float]  # sample times (T,): one time is [t]
Constraint = tuple[float, int, ArrayLike]
_Mats = tuple[Tensor, Tensor, Tensor]


def _check_layout(n_basis: int, degree: int, t0: float, spacing: float) -> None:
    degree = check_int("degree", degree, 1)
    n_basis = check_int("n_basis", n_basis, 1)
    if n_basis <= degree:
        raise ValueError(f"n_basis must be > degree (= {degree}), got n_basis={n_basis}")
    t0, spacing = as_real("t0", t0), as_real("spacing", spacing)
    if not math.isfinite(t0):
        raise ValueError(f"t0 must be finite, got {t0}")
    if not (math.isfinite(spacing) and spacing > 0.0):
        raise ValueError(f"spacing must be a finite float > 0, got {spacing}")
    if not math.isfinite(t0 + (n_basis - degree) * spacing):
        raise ValueError(f"the interval end t0 + (n_basis - degree) * spacing overflows "
                         f"(t0={t0}, spacing={spacing})")


def bspline_support(
    n_basis: int, *, degree: int = 4, t0: float = 0.0, spacing: float = 0.1
) -> tuple[float, float]:
    """Supported interval ``(t0, t0 + (n_basis - degree) * spacing)`` of the uniform bases.

    The defaults with ``n_basis=24`` give the paper's Sec. V interval ``(0.0, 2.0)``.
    """
    _check_layout(n_basis, degree, t0, spacing)
    return float(t0), float(t0) + (n_basis - degree) * float(spacing)


@cache
def _local_coefficients(degree: int, derivative: int) -> tuple[tuple[float, ...], ...]:
    """Exact polynomial coefficients of the uniform basis pieces on one knot segment.

    On segment ``s`` with local parameter ``u in [0, 1]`` the non-zero bases are
    ``B_{s+j}(u) = N_p(u + p - j)``, ``j = 0 .. p``, where ``N_p`` is the cardinal B-spline
    ``N_p(x) = 1/p! sum_k (-1)^k C(p+1, k) (x - k)_+^p``.  Returns ``D`` with
    ``d^r/du^r B_{s+j}(u) = sum_e D[j][e] u^e`` (``e = 0 .. p - r``), computed in rational
    arithmetic and rounded once to float.
    """
    p, r = degree, derivative
    rows = []
    for j in range(p + 1):
        m = p - j
        coeffs = [
            sum(
                Fraction((-1) ** k * math.comb(p + 1, k) * math.comb(p, e) * (m - k) ** (p - e))
                for k in range(m + 1)
            )
            / math.factorial(p)
            for e in range(p + 1)
        ]
        rows.append(tuple(float(coeffs[e] * math.perm(e, r)) for e in range(r, p + 1)))
    return tuple(rows)


def _as_time_vector(t: Times) -> Tensor:
    """``t`` as a 1-d floating tensor: tensors as given, NumPy float16/32/64 arrays in their
    own dtype (copied, native byte order), other float widths, integer arrays and
    sequences of real numbers as float64."""
    if not isinstance(t, Tensor):
        arr = np.asarray(t)
        if arr.dtype.kind not in "iuOf" or (arr.dtype.kind == "O" and not all(
                isinstance(v, numbers.Real) and not isinstance(v, bool) for v in arr.flat)):
            raise TypeError(f"t must hold real sample times, got dtype {arr.dtype}"
                            + (f": {reprlib.repr(t)}" if arr.dtype.kind == "O" else ""))
        native = arr.dtype.newbyteorder("=")
        keep = arr.dtype.kind == "f" and native in (np.float16, np.float32, np.float64)
        t = torch.tensor(arr.astype(native if keep else np.float64))
    if not t.is_floating_point():
        raise TypeError(f"t must be a floating-point tensor, got dtype {t.dtype}")
    if t.ndim != 1:
        raise ValueError(f"t must have shape (T,), got shape {tuple(t.shape)}"
                         + (" (one time t is [t])" if t.ndim == 0 else ""))
    return t


def _interval_tolerance(eps: float, n_seg: int, t0: float, spacing: float) -> float:
    """Rounding allowed at the ends of ``[t0, t0 + n_seg * spacing]``, in segments: 64 ulps
    (``eps`` the dtype's machine epsilon) of the largest of the segment count and the
    interval's times measured in segments (``t`` far from 0 carries the rounding of its own
    magnitude), at most half a segment (dtypes too coarse to resolve the knots)."""
    t_end = t0 + n_seg * spacing
    scale = max(1.0, float(n_seg), max(abs(t0), abs(t_end)) / spacing)
    return min(64.0 * eps * scale, 0.5)


def _check_interval(t: Tensor, n_seg: int, t0: float, spacing: float) -> None:
    """ValueError unless every ``t`` lies in ``[t0, t0 + n_seg * spacing]`` up to the
    rounding of ``t``'s own dtype (:func:`_interval_tolerance`; one host sync on
    accelerators; times on the meta device, which have no values, are refused)."""
    if t.device.type == "meta":
        raise ValueError("t must be times with values (they are checked against the "
                         "supported interval), got a tensor on the meta device")
    t0, spacing = float(t0), float(spacing)
    xd = (t.detach() - t0) / spacing
    tol = _interval_tolerance(torch.finfo(t.dtype).eps, n_seg, t0, spacing)
    if bool(((xd < -tol) | (xd > n_seg + tol) | ~torch.isfinite(xd)).any()):
        t_end = t0 + n_seg * spacing
        raise ValueError(
            f"t must lie in the supported interval [{t0!r}, {t_end!r}] "
            f"(t0 + (n_basis - degree) * spacing) up to {tol:.2g} segments of rounding; got "
            f"values in [{t.detach().min().item()!r}, {t.detach().max().item()!r}] "
            f"({t.dtype})"
        )


def _basis(t: Tensor, n_basis: int, degree: int, t0: float, spacing: float, derivative: int
           ) -> Tensor:
    """Unchecked core of :func:`bspline_basis`.  Times within the rounding tolerance
    outside the interval are evaluated at its nearest end, with ``d/dt`` kept (the clamp is
    applied to the values only)."""
    n_seg = n_basis - degree
    x = (t - float(t0)) / float(spacing)
    x = x + (x.detach().clamp(0, n_seg) - x.detach())
    out = t.new_zeros(t.shape[0], n_basis)
    if derivative > degree:
        return out
    seg = torch.floor(x.detach()).clamp(0, n_seg - 1)
    u = x - seg
    n_pow = degree + 1 - derivative
    powers = [torch.ones_like(u)]
    for _ in range(n_pow - 1):
        powers.append(powers[-1] * u)
    coeff = _constant(_local_coefficients, t, degree, derivative)
    local = torch.stack(powers, dim=-1) @ coeff.T
    if derivative:
        local = local * float(spacing) ** (-derivative)
    cols = seg.long()[:, None] + torch.arange(degree + 1, device=t.device)
    return out.scatter(1, cols, local)


def bspline_basis(
    t: ArrayLike,
    n_basis: int,
    *,
    degree: int = 4,
    t0: float = 0.0,
    spacing: float = 0.1,
    derivative: int = 0,
) -> Tensor:
    """Values or time derivatives of uniform B-spline bases at the sample times ``t``.

    Args:
        t: sample times, shape ``(T,)`` (floating point; sequences become float64).  Every
            entry must lie in the supported interval ``[t0, t0 + (n_basis - degree) * spacing]``
            up to the rounding of ``t``'s dtype (64 ulps of the interval's times in segments,
            at most half a segment), and such rounded times are evaluated at the nearest end
            (with their time derivative kept); ``t = t_end`` belongs to the last segment.
        n_basis: number of bases (``> degree``).
        degree: polynomial degree ``p >= 1`` (4: quartic, C^3 trajectories).
        t0: start of the supported interval.
        spacing: knot spacing ``h > 0``.  With ``n_basis=24, degree=4, spacing=0.1`` the
            interval is exactly the paper's ``[0, 2]`` s.
        derivative: order ``r >= 0`` of the derivative w.r.t. ``t`` (zero for ``r > degree``).

    Returns:
        ``(T, n_basis)`` tensor, dtype and device of ``t``; row ``k`` holds
        ``d^r B_i / dt^r (t_k)``.  Computed from the exact piecewise polynomials (no finite
        differences) and differentiable w.r.t. ``t``.

    The interval check compares tensor values, so it costs one host sync on accelerators;
    :class:`BSplineTrajectory` caches its basis matrices so repeated forwards do not repeat it.
    """
    _check_layout(n_basis, degree, t0, spacing)
    derivative = check_int("derivative", derivative, 0)
    t = _as_time_vector(t)
    _check_interval(t, n_basis - degree, t0, spacing)
    return _basis(t, n_basis, degree, t0, spacing, derivative)


def _check_sequence(name: str, x: Any) -> list:
    """``x`` as a list; TypeError unless it is a sequence (not a string)."""
    if not isinstance(x, Sequence) or isinstance(x, str):
        raise TypeError(f"{name} must be a sequence, got {reprlib.repr(x)}")
    return list(x)


def _as_float64(name: str, value: ArrayLike) -> Tensor:
    """Detached float64 CPU copy of ``value`` (never aliases the caller's tensor)."""
    if isinstance(value, Tensor):
        if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64)):
            raise TypeError(f"{name} must be a real tensor, got dtype {value.dtype}")
        return value.detach().to(device="cpu", dtype=torch.float64, copy=True)
    try:
        return torch.as_tensor(np.array(value, dtype=np.float64))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a tensor or array of floats, "
                        f"got {reprlib.repr(value)}") from err


class BSplineTrajectory(nn.Module):
    """Batched uniform B-spline trajectory ``q(t) = sum_i B_i(t) a_i`` with exact constraints.

    The full control points ``a`` (shape ``(*batch_shape, n_basis, dim)``) are parametrised as
    ``a = a_p + Z z``: ``a_p`` (``(n_basis, dim)``) is the minimum-norm solution of the linear
    equality constraints ``C a = V`` and the orthonormal columns of ``Z`` (``(n_basis, n_free)``)
    span the null space of ``C``.  Only ``z`` (``(*batch_shape, n_free, dim)``) is an
    ``nn.Parameter``, so any optimiser step keeps every constraint satisfied exactly (to
    rounding of the chosen dtype).  ``a_p``, ``Z``, ``C`` and ``V`` are computed once in float64
    by SVD and stored as buffers.

    Args:
        n_basis: number of bases (``> degree``).
        dim: number of joints ``>= 1``.
        t0: start time of the supported interval.
        spacing: knot spacing in seconds (default 0.1, paper Sec. V).
        degree: spline degree ``>= 1`` (default 4).
        batch_shape: leading batch shape of independent trajectories.
        init: optional initial full control points ``(n_basis, dim)`` or
            ``(*batch_shape, n_basis, dim)``, projected onto the constraint set (least squares
            in ``z``).  Default: ``z = 0``, i.e. ``a = a_p``.
        constraints: sequence of ``(t_c, order, value)`` meaning ``q^{(order)}(t_c) = value``
            with ``value`` of shape ``(dim,)`` or a float broadcast to all joints.
        dtype: floating dtype of the parameter and buffers (float64 reference precision).
        device: device of the parameter and buffers.

    Attributes:
        n_basis, dim, degree, t0, spacing, batch_shape: the constructor arguments.
        t_end: end of the supported interval, ``t0 + (n_basis - degree) * spacing``.
        z: the free ``nn.Parameter``.  Buffers: ``constraint_matrix`` ``C`` ``(n_c, n_basis)``,
            ``constraint_values`` ``V`` ``(n_c, dim)``, ``a_p``, ``null_basis`` ``Z``.
            ``state_dict`` adds ``layout`` (int64: ``n_basis``, ``dim``, ``degree`` and the
            bits of ``t0`` and ``spacing``), so that ``load_state_dict`` refuses a
            checkpoint of another layout, whose ``C`` would not be this module's basis
            (ValueError naming what differs, raised before this module's tensors are
            copied).

    Raises:
        ValueError: inconsistent constraints, or constraints that leave no free parameter.
    """

    def __init__(
        self,
        n_basis: int,
        dim: int,
        *,
        t0: float = 0.0,
        spacing: float = 0.1,
        degree: int = 4,
        batch_shape: Sequence[int] = (),
        init: ArrayLike | None = None,
        constraints: Sequence[Constraint] = (),
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        _check_layout(n_basis, degree, t0, spacing)
        dim = check_int("dim", dim, 1)
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype}")
        _check_sequence("constraints", constraints)
        batch_shape = tuple(
            check_int(f"batch_shape[{k}]", b, 0)
            for k, b in enumerate(_check_sequence("batch_shape", batch_shape))
        )
        self.n_basis, self.dim, self.degree = int(n_basis), dim, int(degree)
        self.t0, self.spacing = float(t0), float(spacing)
        self.t_end = self.t0 + (self.n_basis - self.degree) * self.spacing
        self.batch_shape = batch_shape

        cmat, vals = self._constraint_system(constraints)
        a_p, null = self._null_space(cmat, vals)
        z = torch.zeros(*batch_shape, null.shape[1], dim, dtype=torch.float64)
        if init is not None:
            z = z + self._project(init, a_p, null)

        factory = {"dtype": dtype, "device": device}
        self.register_buffer("constraint_matrix", cmat.to(**factory))
        self.register_buffer("constraint_values", vals.to(**factory))
        self.register_buffer("a_p", a_p.to(**factory))
        self.register_buffer("null_basis", null.to(**factory))
        self.z = nn.Parameter(z.to(**factory))
        # (t, t._version, dtype, device, (B0, B1, B2)) of the last sample times without grad
        self._cache: tuple[Tensor, int, torch.dtype, torch.device, _Mats] | None = None

    @classmethod
    def with_rest_ends(
        cls,
        n_basis: int,
        dim: int,
        *,
        t0: float = 0.0,
        spacing: float = 0.1,
        degree: int = 4,
        **kwargs: Any,
    ) -> BSplineTrajectory:
        """Trajectory with ``qd = qdd = 0`` at ``t0`` and ``t_end`` (positions stay free).

        Extra ``constraints`` in ``kwargs`` are appended; other keyword arguments are passed to
        the constructor.
        """
        _t0, t_end = bspline_support(n_basis, degree=degree, t0=t0, spacing=spacing)
        rest = [(tc, order, 0.0) for tc in (_t0, t_end) for order in (1, 2)]
        extra = _check_sequence("constraints", kwargs.pop("constraints", ()))
        return cls(n_basis, dim, t0=t0, spacing=spacing, degree=degree,
                   constraints=rest + extra, **kwargs)

    # ----------------------------------------------------------------------------- set-up
    def _constraint_system(self, constraints: Sequence[Constraint]) -> tuple[Tensor, Tensor]:
        """Float64 constraint matrix ``C`` (n_c, n_basis) and right-hand side (n_c, dim)."""
        rows, vals = [], []
        for k, item in enumerate(constraints):
            name = f"constraints[{k}]"
            if not (isinstance(item, (tuple, list)) and len(item) == 3):
                raise ValueError(f"{name} must be a (t_c, derivative_order, value) triple")
            t_c, order, value = item
            order = check_int(f"{name} derivative_order", order, 0)
            t_c = as_real(f"{name} time", t_c)
            if value is None or isinstance(value, (str, bytes, bool)):
                raise TypeError(f"{name} value must be a float or an array of floats, "
                                f"got {reprlib.repr(value)}")
            n_seg = self.n_basis - self.degree
            tol = self.spacing * _interval_tolerance(np.finfo(np.float64).eps, n_seg, self.t0,
                                                     self.spacing)
            if not (self.t0 - tol <= t_c <= self.t_end + tol):
                raise ValueError(
                    f"{name} time t_c={t_c} outside the supported interval "
                    f"[{self.t0}, {self.t_end}]"
                )
            value = _as_float64(f"{name} value", value)
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} value must be finite, got {value.tolist()}")
            if order > self.degree and bool((value != 0).any()):
                raise ValueError(f"{name} is inconsistent: derivative_order {order} exceeds the "
                                 f"degree {self.degree}, so that derivative is identically "
                                 f"zero, not {value.tolist()}")
            if value.shape not in ((), (1,), (self.dim,)):
                raise ValueError(
                    f"{name} value must have shape (dim,) = ({self.dim},) or be a float, "
                    f"got shape {tuple(value.shape)}"
                )
            t_vec = torch.tensor([min(max(t_c, self.t0), self.t_end)], dtype=torch.float64)
            rows.append(_basis(t_vec, self.n_basis, self.degree, self.t0, self.spacing, order))
            vals.append(value.expand(self.dim)[None])
        if not rows:
            return (
                torch.zeros(0, self.n_basis, dtype=torch.float64),
                torch.zeros(0, self.dim, dtype=torch.float64),
            )
        return torch.cat(rows), torch.cat(vals)

    def _null_space(self, cmat: Tensor, vals: Tensor) -> tuple[Tensor, Tensor]:
        """Minimum-norm particular solution ``a_p`` and orthonormal null-space basis ``Z``."""
        n = self.n_basis
        if cmat.shape[0] == 0:
            return torch.zeros(n, self.dim, dtype=torch.float64), torch.eye(n, dtype=torch.float64)
        # Rows of different derivative orders scale like spacing**-order: equilibrate them
        # (this changes neither the solution set nor the null space).
        scale = cmat.norm(dim=1, keepdim=True)
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        cmat, vals = cmat / scale, vals / scale
        u, s, vh = torch.linalg.svd(cmat, full_matrices=True)
        tol = max(cmat.shape) * np.finfo(np.float64).eps * float(s[0])
        rank = int((s > tol).sum())
        if rank >= n:
            raise ValueError(
                f"constraints: {cmat.shape[0]} constraints of rank {rank} fix all n_basis={n} "
                f"control points; no free parameter is left (need rank < n_basis)"
            )
        a_p = vh[:rank].T @ ((u[:, :rank].T @ vals) / s[:rank, None])
        # relative to the magnitudes involved (unit rows: |C a_p| <= |a_p| column-wise), not
        # to 1: the equilibrated values of derivative constraints scale like spacing**order
        resid = float((cmat @ a_p - vals).abs().max())
        size = max(float(vals.abs().max()), float(a_p.norm(dim=0).max()))
        if resid > 1e-9 * size:
            raise ValueError(
                f"constraints are inconsistent (over-determined): least-squares residual "
                f"{resid:.3e} with {cmat.shape[0]} constraints of rank {rank}"
            )
        return a_p, vh[rank:].T.contiguous()

    def _project(self, init: ArrayLike, a_p: Tensor, null: Tensor) -> Tensor:
        """Least-squares free parameter ``z = Z^T (init - a_p)``, shape (*batch, n_free, dim)."""
        init64 = _as_float64("init", init)
        core = (self.n_basis, self.dim)
        if tuple(init64.shape) not in (core, self.batch_shape + core):
            raise ValueError(
                f"init must have shape (n_basis, dim) = {core} or (*batch_shape, n_basis, dim) "
                f"= {self.batch_shape + core}, got shape {tuple(init64.shape)}"
            )
        if not bool(torch.isfinite(init64).all()):
            raise ValueError("init must be finite")
        return null.T @ (init64 - a_p)

    # ------------------------------------------------------------------------- properties
    @property
    def n_free(self) -> int:
        """Number of free control points per joint (columns of ``Z``)."""
        return self.null_basis.shape[1]

    @property
    def control_points(self) -> Tensor:
        """Full control points ``a = a_p + Z z``, shape ``(*batch_shape, n_basis, dim)``."""
        return self.a_p + self.null_basis @ self.z

    # ---------------------------------------------------------------------- evaluation
    def basis_matrices(self, t: Times) -> tuple[Tensor, Tensor, Tensor]:
        """Basis matrices ``(B0, B1, B2)``, each ``(T, n_basis)``, at times ``t`` ``(T,)``.

        ``q = B0 a``, ``qd = B1 a``, ``qdd = B2 a``, so ``dvec(q)/dvec(a) = B0 (kron) I_dim``
        (row-major vectorisation), likewise for ``qd`` and ``qdd``.  Returned in the module's
        dtype/device.  For a tensor ``t`` that does not require grad the result is cached
        (keyed on the tensor object and its version counter), so repeated forwards with the
        same sample times neither recompute the bases nor sync with the host; do not modify
        the returned matrices in place.  Writes that bypass the version counter (through
        ``t.data``, or to a NumPy array that ``t`` shares memory with) leave stale bases:
        pass a new tensor instead.
        """
        t = _as_time_vector(t)
        dtype, device = self.a_p.dtype, self.a_p.device
        # an inference tensor (made under torch.inference_mode) has no version counter: its
        # bases are not cached
        key = None if t.is_inference() else (t._version, dtype, device)
        # t may have been set to require grad since it was cached: then the bases are recomputed
        cached = (key is not None and self._cache is not None and self._cache[0] is t
                  and self._cache[1:4] == key)
        if cached and not t.requires_grad:
            return self._cache[4]
        # checked at t's own precision: a float32 end time such as 0.6f (0.6000000238) is
        # an end time, not past it, on a float64 trajectory
        _check_interval(t, self.n_basis - self.degree, self.t0, self.spacing)
        # the knot parameter (t - t0) / spacing in the finer of the two precisions, on t's
        # device: float64 times keep their digits on a float32 trajectory (long or late
        # intervals), also where the module's device has no float64
        tt = t.to(dtype=torch.promote_types(t.dtype, dtype))
        mats = tuple(_basis(tt, self.n_basis, self.degree, self.t0, self.spacing, r).to(
            dtype=dtype, device=device) for r in range(3))
        # not stored from inference mode: inference tensors could not be saved for backward
        if key is not None and not t.requires_grad and not torch.is_inference_mode_enabled():
            self._cache = (t, *key, mats)
        return mats

    def forward(self, t: Times) -> tuple[Tensor, Tensor, Tensor]:
        """Positions, velocities, accelerations at times ``t`` ``(T,)``.

        Returns:
            ``(q, qd, qdd)``, each ``(*batch_shape, T, dim)``.
        """
        b0, b1, b2 = self.basis_matrices(t)
        a = self.control_points
        return b0 @ a, b1 @ a, b2 @ a

    def constraint_residual(self) -> Tensor:
        """``C a - V`` for the stored constraints, shape ``(*batch_shape, n_c, dim)``."""
        return self.constraint_matrix @ self.control_points - self.constraint_values

    @torch.no_grad()
    def fit(self, t: Times, q: ArrayLike) -> BSplineTrajectory:
        """Set ``z`` by least squares so that ``q(t)`` fits samples ``q`` (warm start).

        Args:
            t: sample times ``(T,)`` inside the supported interval.
            q: samples ``(T, dim)`` (shared by the batch) or ``(*batch_shape, T, dim)``.

        The constraints stay satisfied exactly; with fewer samples than free parameters the
        minimum-norm ``z`` is taken.  Returns ``self``.
        """
        t = _as_time_vector(t)
        _check_interval(t, self.n_basis - self.degree, self.t0, self.spacing)
        t64 = _as_float64("t", t)
        q64 = _as_float64("q", q)
        if t64.shape[0] == 0:
            raise ValueError("fit: t must hold at least one sample time")
        if not bool(torch.isfinite(q64).all()):
            raise ValueError("fit: q must be finite")
        core = (t64.shape[0], self.dim)
        if tuple(q64.shape) not in (core, self.batch_shape + core):
            raise ValueError(
                f"q must have shape (T, dim) = {core} or (*batch_shape, T, dim) = "
                f"{self.batch_shape + core}, got shape {tuple(q64.shape)}"
            )
        b0 = _basis(t64, self.n_basis, self.degree, self.t0, self.spacing, 0)
        a_p = self.a_p.detach().to(device="cpu", dtype=torch.float64)
        null = self.null_basis.detach().to(device="cpu", dtype=torch.float64)
        z = torch.linalg.pinv(b0 @ null) @ (q64 - b0 @ a_p)
        self.z.copy_(z.expand_as(self.z))
        return self

    def _layout_parts(self) -> dict[str, list[int]]:
        """The entries of the state dict's ``layout`` (a
        :func:`~torchcmtm._checks.layout_tensor`)."""
        return {"n_basis": [self.n_basis], "dim": [self.dim], "degree": [self.degree],
                "t0": [float_bits(self.t0)], "spacing": [float_bits(self.spacing)]}

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        destination[prefix + "layout"] = layout_tensor(self._layout_parts())

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        """The checkpoint's ``layout`` is checked (and taken out) before any tensor is
        copied; one saved before the layout was has none, and loads unchecked
        (``state_dict`` is ``load_state_dict``'s own copy)."""
        check_layout("BSplineTrajectory", self._layout_parts(), state_dict, prefix + "layout",
                     lambda name, v: repr(bits_float(v[0])) if name in ("t0", "spacing")
                     else str(v[0]))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def extra_repr(self) -> str:
        return (
            f"n_basis={self.n_basis}, dim={self.dim}, degree={self.degree}, t0={self.t0}, "
            f"spacing={self.spacing}, batch_shape={self.batch_shape}, n_free={self.n_free}, "
            f"n_constraints={self.constraint_matrix.shape[0]}"
        )
