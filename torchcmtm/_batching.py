"""Evaluation of batched functions in chunks of the flattened batch (CPU cache friendliness).

Large batches are split so that the per-link 6x6 intermediates of one chunk stay about 2 MB
per thread: on CPUs this keeps them in cache and avoids page-faulting fresh memory for every
op, which is faster than one pass over the whole batch, while each op still has enough
samples to amortise its dispatch; peak memory then scales with the output.
"""

from __future__ import annotations

import math
import operator
import reprlib
from collections.abc import Callable

import torch
from torch import Tensor

from .model import _PARAM_DIMS

# per-thread budget of elements in one (chunk, L, 6, 6) intermediate tensor (at batch 4096 and
# 2 threads, 2**16 made the torque Jacobian 15-35 % slower on panda, ur5 and solo12), and a
# floor on the chunk so that the Python work per tree level stays amortised for deep trees
_CHUNK_ELEMENTS = 2**18
_MIN_CHUNK = 128

def compile_options(device: torch.device | str = "cpu") -> dict[str, object]:
    """Inductor options for ``torch.compile(..., options=compile_options(device))`` of this
    library's functions.

    On CPUs: ``cpp.simdlen`` 128 and, where this torch has the option, floating-point
    contraction into fused multiply-adds (``cpp.enable_floating_point_contract_flag``;
    results then differ from eager in the last bits).  Inductor vectorises the innermost
    dimension, here mostly a 3-, 6- or 9-wide block, and its default vectors (4 doubles on
    AVX2, 8 on AVX-512) leave most lanes idle.  128 bits is NEON's width on ARM; x86 has no
    vector ISA of that width, so there inductor writes plain loops and the C++ compiler
    (``-O3 -march=native``) vectorises and contracts what it can.  Both make the compiled
    torque Jacobian faster (bench/throughput.py --compile-default).  On other devices: no
    options (inductor's defaults).
    """
    if torch.device(device).type != "cpu":
        return {}
    from torch._inductor import config

    options: dict[str, object] = {"cpp.simdlen": 128}
    contract = getattr(config.cpp, "enable_floating_point_contract_flag", None)
    if contract is not None:              # "off" / "on" / "fast"; a bool in older torch
        options["cpp.enable_floating_point_contract_flag"] = (
            "fast" if isinstance(contract, str) else True)
    return options


def under_func_transform() -> bool:
    """Whether a ``torch.func`` transform (vmap, jacfwd, jacrev, ...) is tracing the call."""
    return torch._C._functorch.peek_interpreter_stack() is not None


def forward_ad_active() -> bool:
    """Whether forward-mode AD may differentiate the call: inside ``torch.func.jvp`` /
    ``jacfwd`` / ``hessian`` (at any level of the transform stack) or a
    ``torch.autograd.forward_ad.dual_level``.  While ``torch.compile`` traces, only the dual
    level is read (dynamo cannot inspect the transform stack)."""
    from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters
    from torch.autograd import forward_ad

    if getattr(forward_ad, "_current_level", -1) >= 0:
        return True
    if torch.compiler.is_compiling():
        return False
    jvp = torch._C._functorch.TransformType.Jvp
    return any(i.key() == jvp for i in retrieve_all_functorch_interpreters())


def check_chunk_size(chunk_size, model=None) -> int | None:
    """``chunk_size`` as given (a positive int, or None for no chunking); with ``model``,
    the integer -1 (the functions' "pick one") is :func:`default_chunk`'s; TypeError or
    ValueError otherwise (-1.0 is not an integer)."""
    if chunk_size is None:
        return None
    if isinstance(chunk_size, bool) or not hasattr(type(chunk_size), "__index__"):
        raise TypeError("chunk_size must be a positive int, -1 or None, got "
                        f"{reprlib.repr(chunk_size)}")
    chunk_size = operator.index(chunk_size)
    if chunk_size == -1 and model is not None:
        return default_chunk(model)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, -1 or None, got {chunk_size}")
    return chunk_size


def default_chunk(model) -> int | None:
    """Samples per chunk: None (no chunking) off the CPU and under ``torch.compile``.

    The per-thread budget is multiplied by ``torch.get_num_threads()``: intra-op threads
    split each op, so every thread keeps a share of the size that suits one core.
    """
    if model.device.type != "cpu" or torch.compiler.is_compiling():
        return None
    per_thread = max(_MIN_CHUNK, _CHUNK_ELEMENTS // (36 * model.n_links))
    return per_thread * max(1, torch.get_num_threads())


def in_chunks(fn: Callable, model, inputs: dict[str, Tensor | None], dims: dict[str, int],
              batch: torch.Size, chunk: int | None, out_shape: tuple[int, ...] | None = None):
    """``fn(model, **inputs)`` evaluated over chunks of the flattened batch ``batch``.

    ``dims`` gives the number of trailing (non-batch) dimensions of each input.  ``fn``
    returns a tuple (or NamedTuple) of tensors with leading batch dims; the chunks are
    concatenated and reshaped back to ``batch``.  With ``out_shape``, ``fn`` instead fills
    ``out``, its (chunk, *out_shape) slice of one preallocated output, and the result is
    that output (*batch, *out_shape): no concatenation, and each chunk writes its part
    once.  Outputs written through ``out=`` arguments have no autograd history, so callers
    use it only when no gradient is needed.
    """
    n = math.prod(batch)
    if chunk is None or n <= chunk:
        if out_shape is None:
            return fn(model, **inputs)
        out = torch.empty(batch + out_shape, dtype=model.dtype, device=model.device)
        fn(model, **inputs, out=out)
        return out
    flat = {k: None if x is None else x.expand(batch + x.shape[x.dim() - dims[k]:])
            .reshape((n,) + x.shape[x.dim() - dims[k]:]) for k, x in inputs.items()}
    params = model.parameters()
    batched = {k: v.expand(batch + v.shape[v.dim() - _PARAM_DIMS[k]:])
               .reshape((n,) + v.shape[v.dim() - _PARAM_DIMS[k]:])
               for k, v in params.items() if v.dim() > _PARAM_DIMS[k]}
    out = None if out_shape is None else torch.empty((n,) + out_shape, dtype=model.dtype,
                                                     device=model.device)
    outs = []
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        m = model.replace(**{k: v[sl] for k, v in batched.items()}) if batched else model
        args = {k: None if x is None else x[sl] for k, x in flat.items()}
        if out is None:
            outs.append(fn(m, **args))
        else:
            fn(m, **args, out=out[sl])
    if out is not None:
        return out.reshape(batch + out_shape)
    parts = [torch.cat(xs, dim=0) for xs in zip(*outs)]
    parts = [x.reshape(batch + x.shape[1:]) for x in parts]
    return type(outs[0])(*parts) if hasattr(outs[0], "_fields") else tuple(parts)
