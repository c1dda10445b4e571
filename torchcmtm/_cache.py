"""Caches of tensors shared by every call: structure tables, constants, converted sequences.

A cached tensor is built once and then read by calls in any autograd or transform context,
so it must be a plain tensor: it is built outside inference mode (an inference tensor could
not be saved for backward) and with ``torch.func`` transforms disabled (a tensor made inside
one would be wrapped at the transform's level, which it must not outlive).  The builds read
Python data and module constants only, so neither changes their values.  While
``torch.compile`` traces, or under a dispatch mode such as ``FakeTensorMode``, the cache is
neither read nor filled: the value is built afresh (a constant of the graph, a fake tensor).
A traced build that started from a module-level tensor would make it an input of the
graph, converted (on a GPU, copied from the host) in every call: ``spatial._constant``
builds its tables by functions from literals instead.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Callable, Hashable
from typing import Any

import torch


def _traced() -> bool:
    """Whether torch.compile traces the call or a dispatch mode (fake tensors) is active."""
    return torch.compiler.is_compiling() or torch._C._len_torch_dispatch_stack() > 0


class SharedCache:
    """A bounded map ``key -> value`` (the oldest entries evicted first) whose values are
    built by ``build()`` on a miss, as the module doc says.  Values are shared by all
    callers, who must not write into them."""

    def __init__(self, max_size: int):
        self.max_size = max_size
        self._entries: dict = {}
        self._lock = threading.Lock()
        _CACHES.add(self)

    def get(self, key: Hashable, build: Callable[[], Any]) -> Any:
        if _traced():
            return build()
        value = self._entries.get(key)
        if value is not None:
            return value
        with torch.inference_mode(False), torch._C._DisableFuncTorch():
            value = build()
        with self._lock:
            while len(self._entries) >= self.max_size:
                del self._entries[next(iter(self._entries))]
            self._entries[key] = value
        return value

    def __len__(self) -> int:
        return len(self._entries)

    def items(self) -> list:
        """The entries, oldest first."""
        return list(self._entries.items())


_CACHES: weakref.WeakSet[SharedCache] = weakref.WeakSet()      # every live cache


def _new_locks() -> None:
    """In a forked child: fresh locks, as one held by another thread of the parent at the
    fork would stay held there (a DataLoader worker would hang on its first miss)."""
    for cache in _CACHES:
        cache._lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_locks)
