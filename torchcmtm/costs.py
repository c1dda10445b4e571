"""Smooth penalty terms for penalty-function motion optimisation.

The paper's problem ``min c(Y) s.t. g_k(Y) <= 0`` (eq. (1)) is solved by minimising
``c(Y) + sum_k w_k * relu(g_k(Y))^2``.  The squared hinge is C^1, so the penalties below have
continuous gradients and are zero exactly when the constraint holds.

Every penalty returns a scalar (sum over all elements) with ``reduction="sum"`` (default) or the
unreduced per-element tensor with ``reduction="none"``.  For tensors on an accelerator no
function synchronises with the host: validations that need tensor values run only for Python
numbers and CPU tensors, and not under ``torch.compile`` (where they would be data-dependent
guards and graph breaks), and Python numbers enter the arithmetic as scalars.  Tensor operands
(bounds, targets, weights) are converted to the dtype and device of the value they act on
(``x``, ``p``, the distances): give them on that device to avoid a copy per call, and so
``pairs``, as an int64 tensor on the points' device.  NaN points and
values propagate as NaN; under :func:`~torchcmtm.check_finite` NaN or Inf in them raise
(``x``, ``p``, a tensor ``target``, ``points``), which reads their values.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Sequence

import torch
from torch import Tensor

from ._checks import check_choice, check_int, check_values
from ._indexing import select

__all__ = [
    "waypoint_penalty",
    "limit_penalty",
    "min_distance_penalty",
    "distances",
    "max_violation",
    "nonadjacent_pairs",
]

Bound = Tensor | float | None
Weight = Tensor | float
Pairs = Tensor | Sequence[Sequence[int]]


def _check_floating(name: str, x: object, min_ndim: int = 0) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.ndim < min_ndim:
        raise ValueError(
            f"{name} must have at least {min_ndim} dimension(s), got shape {tuple(x.shape)}"
        )
    return x


def _reads_values(value: Tensor) -> bool:
    """Whether a validation may read ``value``'s entries: a CPU tensor outside
    ``torch.compile`` (module doc)."""
    return value.device.type == "cpu" and not torch.compiler.is_compiling()


def _as_operand(
    name: str, value: Tensor | float, like: Tensor, shape: torch.Size
) -> Tensor | float:
    """``value`` as a float, or a tensor on ``like``'s device/dtype that broadcasts to ``shape``.

    Python numbers stay Python numbers (scalar kernels; no host-to-device copy).
    """
    if isinstance(value, bool) or not isinstance(value, (Tensor, int, float)):
        raise TypeError(f"{name} must be a float or a tensor, got {type(value).__name__}")
    if not isinstance(value, Tensor):
        if math.isnan(value):
            raise ValueError(f"{name} must be a number, got nan")
        return float(value)
    if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64)):
        raise TypeError(f"{name} must be a real tensor, got dtype {value.dtype}")
    if _reads_values(value) and value.is_floating_point() and bool(value.isnan().any()):
        raise ValueError(f"{name} must not contain NaN")
    try:
        ok = torch.broadcast_shapes(value.shape, shape) == shape
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(
            f"{name} must broadcast to shape {tuple(shape)}, got shape {tuple(value.shape)}"
        )
    return value.to(device=like.device, dtype=like.dtype)


def _check_nonnegative(name: str, value: Tensor | float) -> None:
    """Finite and ``>= 0``: checked for Python numbers and CPU tensors (module doc)."""
    if isinstance(value, Tensor):
        if _reads_values(value) and not bool((value.isfinite() & (value >= 0)).all()):
            raise ValueError(f"{name} must be finite and >= 0")
    elif not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value}")


def _check_reduction(reduction: str) -> None:
    check_choice("reduction", reduction, ("sum", "none"))


def _reduce(values: Tensor, reduction: str) -> Tensor:
    return values.sum() if reduction == "sum" else values


def waypoint_penalty(
    p: Tensor, target: Tensor, *, weight: Weight = 1.0, reduction: str = "sum"
) -> Tensor:
    """Squared distance to a target: ``weight * ||p - target||^2`` over the last dimension.

    Args:
        p: points ``(*, d)`` (e.g. ``(*, 3)`` end-effector positions).
        target: target ``(*, d)`` broadcastable to ``p``'s shape.
        weight: float or tensor broadcastable to ``p.shape[:-1]``.
        reduction: ``"sum"`` -> scalar; ``"none"`` -> ``(*)`` (``p.shape[:-1]``).
    """
    _check_reduction(reduction)
    p = _check_floating("p", p, 1)
    check_values("p", p)
    target = _as_operand("target", target, p, p.shape)
    if isinstance(target, Tensor):
        check_values("target", target)
    w = _as_operand("weight", weight, p, p.shape[:-1])
    _check_nonnegative("weight", weight)
    return _reduce(w * (p - target).square().sum(dim=-1), reduction)


def _bounds(x: Tensor, lower: Bound, upper: Bound) -> tuple[Bound, Bound]:
    if lower is None and upper is None:
        raise ValueError("at least one of lower, upper must be given")
    lo = None if lower is None else _as_operand("lower", lower, x, x.shape)
    hi = None if upper is None else _as_operand("upper", upper, x, x.shape)
    on_host = all(not isinstance(b, Tensor) or _reads_values(b) for b in (lower, upper))
    if lo is not None and hi is not None and on_host:
        lo64, hi64 = (torch.as_tensor(b, dtype=torch.float64) for b in (lower, upper))
        bad = lo64 > hi64
        if bool(bad.any()):
            raise ValueError(
                f"lower must be <= upper everywhere; violated at {int(bad.sum())} element(s)"
            )
    return lo, hi


def _violations(x: Tensor, lo: Bound, hi: Bound) -> tuple[Tensor, Tensor]:
    zero = x.new_zeros(())
    over = zero if hi is None else torch.relu(x - hi)
    under = zero if lo is None else torch.relu(lo - x)
    return over, under


def limit_penalty(
    x: Tensor,
    lower: Bound = None,
    upper: Bound = None,
    *,
    weight: Weight = 1.0,
    reduction: str = "sum",
) -> Tensor:
    """Two-sided squared hinge ``weight * (relu(x - upper)^2 + relu(lower - x)^2)``.

    Args:
        x: values of any shape ``(*)`` (e.g. joint positions ``(*, T, dof)``).
        lower, upper: floats or tensors broadcastable to ``x.shape``; ``None`` disables that
            side (at least one must be given).  ``lower > upper`` raises ``ValueError``
            (checked for floats and CPU tensors).
        weight: float or tensor broadcastable to ``x.shape``.
        reduction: ``"sum"`` -> scalar; ``"none"`` -> ``x.shape``.
    """
    _check_reduction(reduction)
    x = _check_floating("x", x)
    check_values("x", x)
    lo, hi = _bounds(x, lower, upper)
    w = _as_operand("weight", weight, x, x.shape)
    _check_nonnegative("weight", weight)
    over, under = _violations(x, lo, hi)
    return _reduce(w * (over.square() + under.square()), reduction)


def max_violation(x: Tensor, lower: Bound = None, upper: Bound = None) -> Tensor:
    """Worst bound violation ``max(relu(x - upper), relu(lower - x))`` as a 0-d tensor.

    Zero when every element satisfies its bounds (also for empty ``x``); meant for reporting
    optimisation progress.  Shapes and bounds as in :func:`limit_penalty`.
    """
    x = _check_floating("x", x)
    check_values("x", x)
    lo, hi = _bounds(x, lower, upper)
    over, under = _violations(x, lo, hi)
    worst = torch.maximum(over, under).reshape(-1)
    return torch.cat([worst, x.new_zeros(1)]).max()


def _as_pairs(pairs: Pairs, n_points: int, device: torch.device) -> Tensor:
    """Validated ``(n_pairs, 2)`` int64 index tensor on ``device``."""
    if isinstance(pairs, Tensor):
        idx = pairs
    else:
        try:
            idx = torch.as_tensor(pairs)
        except (TypeError, ValueError, RuntimeError) as err:
            raise TypeError(
                f"pairs must be an integer tensor or nested list, got {reprlib.repr(pairs)}"
            ) from err
        if idx.numel() == 0:
            idx = idx.reshape(0, 2).long()
    if idx.is_floating_point() or idx.is_complex() or idx.dtype == torch.bool:
        raise TypeError(f"pairs must hold integers, got dtype {idx.dtype}")
    if idx.ndim != 2 or idx.shape[1] != 2:
        raise ValueError(f"pairs must have shape (n_pairs, 2), got shape {tuple(idx.shape)}")
    if _reads_values(idx) and idx.numel() and bool(((idx < 0) | (idx >= n_points)).any()):
        raise ValueError(
            f"pairs entries must lie in [0, P) = [0, {n_points}), got values in "
            f"[{int(idx.min())}, {int(idx.max())}]"
        )
    if _reads_values(idx) and bool((idx[:, 0] == idx[:, 1]).any()):
        raise ValueError("pairs must join two different points, got a pair (a, a)")
    return idx.to(device=device, dtype=torch.int64)


def distances(points: Tensor, pairs: Pairs) -> Tensor:
    """Euclidean distances ``||p_a - p_b||`` for index pairs ``(a, b)``.

    Args:
        points: ``(*, P, D)`` points (typically ``D = 3`` link origins).
        pairs: integer tensor or nested list ``(n_pairs, 2)`` of indices into ``P`` (range
            checked for lists and CPU tensors).

    Returns:
        ``(*, n_pairs)``.  The gradient is finite everywhere: it is zero where two points
        coincide (safe norm by the ``where`` trick; the value stays exact).
    """
    points = _check_floating("points", points, 2)
    check_values("points", points)
    idx = _as_pairs(pairs, points.shape[-2], points.device)
    diff = select(points, -2, idx[:, 0]) - select(points, -2, idx[:, 1])
    sq = diff.square().sum(dim=-1)
    positive = sq > 0
    # where sq is 0 (coincident points) the value is sq itself, 0 with gradient 2 diff = 0;
    # a NaN sq stays NaN
    return torch.where(positive, torch.where(positive, sq, torch.ones_like(sq)).sqrt(), sq)


def min_distance_penalty(
    points: Tensor,
    pairs: Pairs,
    d_min: Weight,
    *,
    weight: Weight = 1.0,
    reduction: str = "sum",
) -> Tensor:
    """Squared hinge on pairwise distances: ``weight * relu(d_min - ||p_a - p_b||)^2``.

    Args:
        points: ``(*, P, D)`` points (typically ``D = 3``).
        pairs: integer tensor or nested list ``(n_pairs, 2)`` of point indices, e.g.
            :func:`nonadjacent_pairs` for self-collision between non-adjacent link origins.
        d_min: minimum allowed distance, float or tensor broadcastable to ``(*, n_pairs)``.
        weight: float or tensor broadcastable to ``(*, n_pairs)``.
        reduction: ``"sum"`` -> scalar; ``"none"`` -> ``(*, n_pairs)``.

    The gradient is finite (zero contribution from the direction) at coincident points.
    """
    _check_reduction(reduction)
    dist = distances(points, pairs)
    dm = _as_operand("d_min", d_min, dist, dist.shape)
    _check_nonnegative("d_min", d_min)
    w = _as_operand("weight", weight, dist, dist.shape)
    _check_nonnegative("weight", weight)
    return _reduce(w * torch.relu(dm - dist).square(), reduction)


def nonadjacent_pairs(
    n_points: int, *, min_gap: int = 2, device: torch.device | str | None = None
) -> Tensor:
    """All index pairs ``(k, l)`` with ``l - k >= min_gap``, shape ``(n_pairs, 2)`` int64.

    Ordered lexicographically, e.g. ``n_points=5, min_gap=2`` gives
    ``[[0, 2], [0, 3], [0, 4], [1, 3], [1, 4], [2, 4]]``.
    """
    n, gap = check_int("n_points", n_points, 0), check_int("min_gap", min_gap, 1)
    return torch.triu_indices(n, n, offset=gap, device=device).T.contiguous()
