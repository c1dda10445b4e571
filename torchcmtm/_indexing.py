"""Index selection that ``torch.compile`` differentiates correctly on CPUs.

The backward of ``index_select`` (and of ``x[..., index]``) is a scatter-add.  Inductor's
CPU vectoriser (torch 2.13, more than one thread) writes it with vector atomic adds that
go outside their output when the index is constant over the vector lanes: along a link
axis in front of its 3, 6 or 3x3 block on the one-link levels of a serial chain, and for
the coordinates of a lone free joint.  The compiled gradient is then wrong and the process
may abort with heap corruption (measured on ur5, panda and chains with spherical joints).
Inductor's default options vectorise; :func:`~torchcmtm.compile_options` (no vectors on
x86), one thread and eager mode are not affected.
"""

from __future__ import annotations

import torch
from torch import Tensor


def select(x: Tensor, dim: int, index: Tensor) -> Tensor:
    """The entries ``index`` of ``x`` along ``dim``: ``x.index_select(dim, index)`` for a
    1-D index; an index of more dimensions takes the place of ``dim`` in the result's shape
    (as ``x[..., index]`` for ``dim=-1``).

    Under ``torch.compile`` where ``x`` is to get a gradient, the same values by a masked sum
    over ``dim`` instead (one nonzero term per output, so exact up to the sign of a zero; NaN
    in an unselected entry stays out): its backward is a masked broadcast, with no scatter
    for inductor to miscompile (module doc).  It costs ``index.numel() * x.shape[dim]``
    terms per entry of the other dimensions, forward and backward.  index: long, at least
    1-D, entries in [0, x.shape[dim]).
    """
    if not (torch.compiler.is_compiling() and x.requires_grad and torch.is_grad_enabled()):
        if index.ndim == 1:
            return x.index_select(dim, index)
        return x.index_select(dim, index.flatten()).unflatten(dim, index.shape)
    d, k = dim % x.ndim, index.ndim
    xd = x.movedim(d, -1)                                             # (*pre, *post, n)
    hit = index[..., None] == torch.arange(xd.shape[-1], device=index.device)  # (*I, n)
    xd = xd.reshape(xd.shape[:-1] + (1,) * k + xd.shape[-1:])
    picked = torch.where(hit, xd, torch.zeros((), dtype=x.dtype, device=x.device)).sum(-1)
    return picked.movedim(tuple(range(-k, 0)), tuple(range(d, d + k)))  # (*pre, *I, *post)
