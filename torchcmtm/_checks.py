"""Argument checks shared by the public functions (cheap, no host synchronisation).

Non-finite inputs (NaN, Inf) propagate to the outputs by default: checking them needs a host
synchronisation.  Inside ``with check_finite():`` every state passed to a public function is
checked and a ValueError names the offending argument.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import Tensor

from ._cache import SharedCache

_CHECK_FINITE = [False]


@contextlib.contextmanager
def check_finite(enabled: bool = True) -> Iterator[None]:
    """Within this context, non-finite q, qd, qdd (and gravity) raise ValueError."""
    previous = _CHECK_FINITE[0]
    _CHECK_FINITE[0] = enabled
    try:
        yield
    finally:
        _CHECK_FINITE[0] = previous


def as_state(model, q, qd=None, qdd=None) -> tuple[Tensor, Tensor, Tensor, torch.Size]:
    """Validate ``q (*B, nq)``, ``qd``, ``qdd (*B, nv)`` against ``model``.

    Missing ``qd``/``qdd`` are zeros.  Returns the tensors and the broadcast batch shape.
    Raises TypeError for non-tensors and wrong dtypes/devices, ValueError for wrong shapes.
    """
    q = _tensor("q", q, model, model.nq)
    qd = torch.zeros_like(q) if qd is None else _tensor("qd", qd, model, model.nv)
    qdd = torch.zeros_like(qd) if qdd is None else _tensor("qdd", qdd, model, model.nv)
    try:
        batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1], qdd.shape[:-1],
                                       model.R_off.shape[:-3], model.mass.shape[:-1])
    except RuntimeError:
        raise ValueError(
            "q, qd, qdd and the model's parameters have batch shapes that do not broadcast: "
            f"q {tuple(q.shape[:-1])}, qd {tuple(qd.shape[:-1])}, qdd {tuple(qdd.shape[:-1])}, "
            f"model {tuple(model.R_off.shape[:-3])}") from None
    return q, qd, qdd, batch


def _tensor(name: str, x, model, n: int) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (*B, {n}), got {type(x).__name__}")
    if x.dtype != model.dtype:
        raise TypeError(f"{name} has dtype {x.dtype}, but the model is {model.dtype}; "
                        f"convert one of them (model.to(dtype=...) or {name}.to(...))")
    if x.device != model.device:
        raise TypeError(f"{name} is on {x.device}, but the model is on {model.device}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have shape (*B, {n}) for model {model.name!r}, "
                         f"got {tuple(x.shape)}")
    if _CHECK_FINITE[0] and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf values (check_finite is enabled)")
    return x


def as_vector(name: str, x, model, n: int) -> Tensor:
    """A tensor ``(*, n)`` in the model's dtype/device from a tensor or a sequence."""
    if not isinstance(x, Tensor):
        x = constant_tensor(x, model.dtype, model.device)
    return _tensor(name, x, model, n)


_SEQUENCES = SharedCache(64)


def constant_tensor(x, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``torch.as_tensor(x, dtype=dtype, device=device)``; a list or tuple of Python ints,
    floats or bools (a default such as the gravity tuple, an index list) is converted once
    per dtype and device and cached (:class:`~torchcmtm._cache.SharedCache`): on a GPU every
    conversion is a host-to-device copy that synchronises.  The key holds each value's type
    and ``repr`` (so 0.0 and -0.0 differ).  The cached tensors are shared: callers must not
    write into them."""
    if not (isinstance(x, (list, tuple)) and all(type(v) in (int, float, bool) for v in x)):
        return torch.as_tensor(x, dtype=dtype, device=device)
    key = (tuple((type(v), repr(v)) for v in x), dtype, device)
    return _SEQUENCES.get(key, lambda: torch.tensor(x, dtype=dtype, device=device))
