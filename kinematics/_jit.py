"""`njit` with numba's on-disk cache when a cache directory is usable, and without it when not.

numba raises RuntimeError at decoration time if no cache locator can write (read-only tree and
no writable user cache): then we compile in memory instead, so nothing breaks, only the first
call of each process is slower.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])


def njit_cached(fn: F) -> F:
    """Compile `fn` with `@njit(cache=True)`, falling back to `@njit` if caching is impossible."""
    try:
        return cast(F, numba.njit(cache=True, nogil=True)(fn))   # a Dispatcher, called like fn
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        warnings.warn(f"numba cache unavailable ({exc}); compiling {fn.__name__} in memory", RuntimeWarning,
                      stacklevel=2)
        return cast(F, numba.njit(cache=False, nogil=True)(fn))
