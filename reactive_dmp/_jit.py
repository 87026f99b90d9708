"""numba's ``njit`` for the project's compiled kernels, or plain Python where numba is missing (private).

Kernels are compiled on first use and cached next to their module (``cache=True``), and release the
GIL (``nogil=True``) so that the control loop thread and request threads run while one computes.
Without numba, or with ``NUMBA_DISABLE_JIT=1``, the same functions run interpreted: same numbers,
far slower.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

try:
    import numba as _numba

    HAVE_NUMBA = True
    prange = _numba.prange

    def jit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """``numba.njit(cache=True, nogil=True, **options)``."""
        return _numba.njit(cache=True, nogil=True, **options)

except ImportError:  # pragma: no cover - numba is a declared dependency
    HAVE_NUMBA = False
    prange = range

    def jit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:  # noqa: ARG001
        return lambda fn: fn


def enabled() -> bool:
    """Whether kernels run compiled (numba is installed and its JIT is not disabled)."""
    return HAVE_NUMBA and not _numba.config.DISABLE_JIT
