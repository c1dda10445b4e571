"""Argument checks shared by the public functions (cheap, no host synchronisation).

Non-finite inputs (NaN, Inf) propagate to the outputs by default: checking them needs a host
synchronisation.  Inside ``with check_finite():`` every state passed to a public function is
checked and a ValueError names the offending argument.
"""

from __future__ import annotations

import contextlib
import hashlib
import numbers
import operator
import os
import reprlib
import struct
import sys
import threading
from collections.abc import Callable, Iterator

import numpy as np
import torch
from torch import Tensor

from ._cache import SharedCache

_FLAGS = threading.local()        # per-thread switches (torch.compile guards on them)


def finite_checks() -> bool:
    """Whether :func:`check_finite` is on in the calling thread."""
    return getattr(_FLAGS, "check_finite", False)


@contextlib.contextmanager
def check_finite(enabled: bool = True) -> Iterator[None]:
    """Within this context, non-finite states (q, qd, qdd, tau, ...), gravity and external
    wrenches passed to the public functions raise ValueError, and so does a model whose
    total mass is not positive in the centroidal functions, which divide by it.

    The switch is per thread: calls in other threads are not affected (a process forked
    inside the context starts with it on, as the forking thread has it), and contexts
    nest (``check_finite(False)`` turns it off inside an outer one)."""
    previous = finite_checks()
    _FLAGS.check_finite = enabled
    try:
        yield
    finally:
        _FLAGS.check_finite = previous


def as_state(model, q, qd=None, qdd=None, names: tuple[str, str, str] = ("q", "qd", "qdd"),
             expand: bool = False) -> tuple[Tensor, Tensor, Tensor, torch.Size]:
    """Validate ``q (*B, nq)``, ``qd``, ``qdd (*B, nv)`` against ``model``.

    Missing ``qd``/``qdd`` are zeros; ``names`` are the caller's argument names, used in the
    messages.  Returns the tensors (with ``expand``, views expanded to the batch shape) and
    the broadcast batch shape, which includes the model's parameter batch.  Raises TypeError for a
    ``model`` that is not a :class:`~torchcmtm.Model`, non-tensors and wrong dtypes/devices,
    ValueError for wrong shapes.
    """
    check_model(model)
    given = [names[0]] + [n for n, x in zip(names[1:], (qd, qdd)) if x is not None]
    q = _tensor(names[0], q, model, model.nq, configuration=True)
    qd = torch.zeros_like(q) if qd is None else _tensor(names[1], qd, model, model.nv)
    qdd = torch.zeros_like(qd) if qdd is None else _tensor(names[2], qdd, model, model.nv)
    try:
        batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1], qdd.shape[:-1],
                                       model.param_batch)
    except RuntimeError:
        shapes = dict(zip(names, (q, qd, qdd)))
        raise ValueError(
            f"{', '.join(given)} and the model's parameters have batch shapes that do not "
            "broadcast: " + ", ".join(f"{n} {tuple(shapes[n].shape[:-1])}" for n in given)
            + f", model {tuple(model.param_batch)}") from None
    if expand:
        q, qd, qdd = (x.expand(batch + x.shape[-1:]) for x in (q, qd, qdd))
    return q, qd, qdd, batch


_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__)) + os.sep


def caller_stacklevel() -> int:
    """The ``stacklevel`` for :func:`warnings.warn` that names the first caller outside this
    package, whatever path inside it led to the warning (call it from the warning
    function)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(
            _PACKAGE_DIR):
        frame, level = frame.f_back, level + 1
    return level


def check_choice(name: str, x, choices: tuple[str, ...]) -> str:
    """ValueError unless ``x`` is one of the strings ``choices``; returns ``x``."""
    if not isinstance(x, str) or x not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {reprlib.repr(x)}")
    return x


def check_flag(name: str, x) -> bool:
    """``x`` if it is a bool, else TypeError naming ``name`` (a truthy string such as
    ``"false"`` must not switch an option on)."""
    if not isinstance(x, bool):
        raise TypeError(f"{name} must be a bool, got {reprlib.repr(x)}")
    return x


def as_real(name: str, x, none: bool = False) -> float | None:
    """``x`` as a float: a Python or NumPy real number or a 0-d real tensor (not a bool or a
    string); with ``none``, None passes as None.  TypeError otherwise."""
    if x is None and none:
        return None
    kind = getattr(getattr(x, "dtype", None), "kind", None)              # NumPy
    if isinstance(x, Tensor):
        ok = x.ndim == 0 and not x.is_complex() and x.dtype != torch.bool
    elif kind is not None:
        ok = getattr(x, "ndim", None) == 0 and kind in "fiu"
    else:
        ok = isinstance(x, numbers.Real) and not isinstance(x, bool)
    if not ok:
        raise TypeError(f"{name} must be a real number{' or None' if none else ''}, "
                        f"got {reprlib.repr(x)}")
    return float(x)


def check_int(name: str, x, minimum: int) -> int:
    """``x`` as an int ``>= minimum``: a Python or NumPy integer (not a bool); TypeError or
    ValueError otherwise."""
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise TypeError(f"{name} must be an int >= {minimum}, got {type(x).__name__}")
    if x < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {x}")
    return int(x)


def check_model(model) -> None:
    """TypeError unless ``model`` is a :class:`~torchcmtm.Model` (a layer's
    :class:`~torchcmtm.layers.ModelModule` gives one by ``module.model()``)."""
    from .model import Model

    if not isinstance(model, Model):
        kind = type(model)
        module = getattr(kind, "__module__", None) or ""
        hint = ""
        if hasattr(model, "model"):
            hint = "; call module.model() for the Model it holds"
        elif module.split(".")[0] == "pinocchio":
            hint = "; convert a Pinocchio model with torchcmtm.Model.from_pinocchio(pm)"
        elif isinstance(model, (str, os.PathLike)):
            hint = "; load a URDF with torchcmtm.Model.from_urdf(path)"
        own = module in ("", "builtins") or module.startswith("torchcmtm")
        name = kind.__name__ if own else f"{module}.{kind.__qualname__}"
        raise TypeError(f"model must be a torchcmtm.Model, got {name}{hint}")


def as_index(name: str, x, n: int, of: str = "items") -> int:
    """An index into ``n`` items (``of`` names them in messages) from a Python or NumPy
    integer or a 0-d integer tensor; negative ones count from the end, as in Python.  Raises
    TypeError for anything else (bools and floats included) and IndexError outside
    ``[-n, n)``."""
    if isinstance(x, Tensor) and (x.ndim != 0 or x.is_floating_point() or x.is_complex()
                                  or x.dtype == torch.bool):
        raise TypeError(f"{name} must be an integer index, got a tensor of shape "
                        f"{tuple(x.shape)} and dtype {x.dtype}")
    kind = getattr(getattr(x, "dtype", None), "kind", None)           # NumPy arrays
    if kind is not None and (x.ndim != 0 or kind not in "iu"):
        raise TypeError(f"{name} must be an integer index, got an array of shape "
                        f"{tuple(x.shape)} and dtype {x.dtype}")
    if isinstance(x, bool) or (not isinstance(x, Tensor) and not hasattr(x, "__index__")):
        raise TypeError(f"{name} must be an integer index (or a name), got {reprlib.repr(x)}")
    i = operator.index(x) if not isinstance(x, Tensor) else int(x)
    if not -n <= i < n:
        raise IndexError(f"{name} = {i} is out of range for {n} {of}")
    return i % n


def _tensor(name: str, x, model, n: int, configuration: bool = False) -> Tensor:
    """``x`` checked as a (*B, n) tensor of the model's dtype and device; a
    ``configuration`` of Pinocchio's size gets a hint at ``Model.q_from_pinocchio``."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (*B, {n}), got {type(x).__name__}")
    if x.dtype != model.dtype:
        raise TypeError(f"{name} has dtype {x.dtype}, but the model is {model.dtype}; "
                        f"convert one of them (model.to(dtype=...) or {name}.to(...))")
    if x.device != model.device:
        raise TypeError(f"{name} is on {x.device}, but the model is on {model.device}")
    if x.ndim < 1 or x.shape[-1] != n:
        hint = ""
        if configuration and x.ndim and x.shape[-1] == model._nq_pinocchio():
            hint = ("; that is the size of Pinocchio's configuration (quaternions, cos/sin "
                    "of continuous joints): model.q_from_pinocchio(q) converts it to rotation "
                    "vectors and angles")
        raise ValueError(f"{name} must have shape (*B, {n}) for model {model.name!r}, "
                         f"got {tuple(x.shape)}{hint}")
    check_values(name, x)
    return x


def check_values(name: str, x: Tensor) -> None:
    """Under :func:`check_finite`, ValueError if ``x`` has NaN or Inf entries."""
    if finite_checks() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or Inf values (check_finite is enabled)")


def check_positive(name: str, x: Tensor) -> None:
    """Under :func:`check_finite`, ValueError if ``x`` has entries that are not positive."""
    if finite_checks() and not bool((x > 0).all()):
        raise ValueError(f"{name} must be positive, found {x.min().item():g} "
                         "(check_finite is enabled)")


def index_list(name: str, x, n: int, by_name: Callable[[str], int], of: str = "items"
               ) -> list[int]:
    """Indices in ``[0, n)`` from one index or name, or an ordered sequence of them (list,
    tuple, range, 1-d tensor or array); names are looked up by ``by_name``, integers go
    through :func:`as_index`."""
    def look_up(arg: str, v: str) -> int:
        try:
            return by_name(v)
        except KeyError as e:
            raise KeyError(f"{arg}: {e.args[0]}") from None

    if isinstance(x, Tensor) and x.device.type != "cpu":
        x = x.cpu()                # read on the host: one copy, not one sync per entry
    ndim = getattr(x, "ndim", None)
    if isinstance(x, str) or (ndim == 0 if ndim is not None else hasattr(type(x), "__index__")):
        return [look_up(name, x) if isinstance(x, str) else as_index(name, x, n, of)]
    if isinstance(x, (set, frozenset, dict, bytes, bytearray, memoryview)) \
            or not hasattr(x, "__iter__"):
        raise TypeError(f"{name} must be an index, a name or an ordered sequence of them, "
                        f"got {type(x).__name__}")
    return [look_up(f"{name}[{k}]", v) if isinstance(v, str)
            else as_index(f"{name}[{k}]", v, n, of) for k, v in enumerate(x)]


def check_floating(name: str, x, shape: str, last: int | None = None) -> None:
    """TypeError unless ``x`` is a real floating-point tensor, ValueError unless its last
    dimension is ``last`` (with None, a positive multiple of 10: inertial parameters);
    ``shape`` describes the expected shape in the messages."""
    if not isinstance(x, Tensor) or not x.is_floating_point():
        got = f"a {x.dtype} tensor" if isinstance(x, Tensor) else type(x).__name__
        raise TypeError(f"{name} must be a floating-point tensor of shape {shape}, got {got}")
    n = x.shape[-1] if x.ndim else -1
    if not (n == last if last is not None else n > 0 and n % 10 == 0):
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")


def as_vector(name: str, x, model, n: int) -> Tensor:
    """A tensor ``(*, n)`` in the model's dtype/device from a tensor or a sequence."""
    if not isinstance(x, Tensor):
        try:
            x = constant_tensor(x, model.dtype, model.device)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"{name} must be a tensor or a sequence of {n} numbers, "
                            f"got {reprlib.repr(x)}") from None
    return _tensor(name, x, model, n)


def check_given(name: str, x, shape: str) -> None:
    """TypeError for an argument ``x`` that is None where a tensor ``shape`` is required
    (``as_state`` would read a missing velocity as zeros)."""
    if x is None:
        raise TypeError(f"{name} must be a tensor {shape}, got None")


def check_broadcast(name: str, shape: torch.Size, batch: torch.Size) -> None:
    """ValueError unless the batch shape ``shape`` of argument ``name`` broadcasts with the
    state's batch shape ``batch`` (shapes only: no tensor data is read)."""
    try:
        torch.broadcast_shapes(shape, batch)
    except RuntimeError:
        raise ValueError(f"{name} has batch shape {tuple(shape)}, which does not broadcast "
                         f"with the batch shape {tuple(batch)} of the state, the model's "
                         "parameters and the inputs checked before it") from None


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


INERTIA_RTOL = 1e-6
"""Relative tolerance of the inertia's symmetry (times its largest entry) and triangle
inequality (times its largest principal moment): about 8 float32 roundings, so that valid
inertias stored in float32 (or printed from it) pass, e.g. a thin plate's ``Izz = Ixx +
Iyy``.  Neither slack can make a mass matrix indefinite (the symmetric part is used);
positive semi-definiteness is held to 1e-12, as a negative moment could."""


def inertia_problem(inertia) -> str | None:
    """Why the symmetric inertia ``(3, 3)`` (array-like) about the COM is physically
    inconsistent (a principal moment below ``-1e-12`` times the largest, or principal
    moments that violate the triangle inequality beyond :data:`INERTIA_RTOL`), None if it is
    not.  The rule of :func:`~torchcmtm.urdf.read_urdf`, :class:`~torchcmtm.ModelBuilder`
    and :meth:`~torchcmtm.Model.from_pinocchio`."""
    moments = np.linalg.eigvalsh(np.asarray(inertia, dtype=np.float64))
    scale = float(np.abs(moments).max())
    if moments[0] < -1e-12 * scale:
        return ("inertia matrix must be positive semi-definite, "
                f"found principal moments {moments.tolist()}")
    if moments[2] > moments[0] + moments[1] + INERTIA_RTOL * scale:
        return (f"principal moments of inertia {moments.tolist()} violate the triangle "
                "inequality (each must be <= the sum of the other two)")
    return None


def layout_tensor(parts: dict[str, list[int]]) -> Tensor:
    """The int64 CPU vector of the concatenated ``parts`` (a module's layout, saved in its
    state dict as a tensor, so that state dicts stay all-tensor)."""
    return torch.tensor([v for values in parts.values() for v in values], dtype=torch.int64)


def float_bits(x: float) -> int:
    """The IEEE float64 bits of ``x`` as a signed int64 (:func:`bits_float` inverts it)."""
    return struct.unpack("<q", struct.pack("<d", x))[0]


def bits_float(i: int) -> float:
    return struct.unpack("<d", struct.pack("<q", i))[0]


def name_digest(*names) -> list[int]:
    """Four int64 of the SHA-256 of ``names`` (their repr): a layout entry for text."""
    digest = hashlib.sha256(repr(names).encode()).digest()
    return list(struct.unpack("<4q", digest))


def check_layout(owner: str, parts: dict[str, list[int]], state_dict: dict, key: str,
                 show: Callable[[str, list[int]], str] = lambda name, v: str(v),
                 digests: dict[str, str] | None = None) -> None:
    """Take the layout entry ``key`` out of a checkpoint's ``state_dict`` (a module's own
    copy in ``_load_from_state_dict``) and raise ValueError unless it equals
    :func:`layout_tensor` of the module's ``parts``, naming the parts that differ (their
    values as ``show`` writes them; a part in ``digests``, a :func:`name_digest`, by its
    sentence there).  A checkpoint without the entry (saved before layouts were) is not
    checked."""
    saved = state_dict.pop(key, None)
    if saved is None:
        return
    mine = layout_tensor(parts)
    saved = saved.detach().cpu()
    if saved.shape == mine.shape and torch.equal(saved, mine):
        return
    if saved.shape != mine.shape:
        raise ValueError(f"{owner}.load_state_dict: the checkpoint is of another layout "
                         f"({saved.numel()} layout entries, the module has {mine.numel()})")
    differ, k = [], 0
    for name, values in parts.items():
        theirs = saved[k:k + len(values)].tolist()
        k += len(values)
        if theirs != values and digests and name in digests:
            differ.append(digests[name])
        elif theirs != values:
            differ.append(f"{name}: {show(name, theirs)} (module: {show(name, values)})")
    raise ValueError(f"{owner}.load_state_dict: the checkpoint is of another layout: "
                     + "; ".join(differ))
