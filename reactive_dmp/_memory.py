"""Keep freed memory in the process for reuse while training (private).

Training allocates and frees the same large numpy temporaries every epoch (the Gauss-Newton factors
of a 4,096-row chunk are several MB each). glibc hands blocks that large to ``mmap`` and gives them
back to the kernel when freed, so every epoch faults its working set in afresh: ~15,000 page faults
per normal-equations call for 30,000 rows, and the faults of the LM's two threads serialise on the
process's memory map. ``mallopt`` keeps such blocks on the heap and the heap untrimmed, so the
memory is reused instead (measured with ``bench/bench_training.py``'s normal-equations figure: see
BENCHMARKS.md). The numbers computed do not change; the process keeps its peak heap (a few hundred MB
for the largest trainings) until it exits, which suits the training worker processes and the CLI.
Elsewhere than glibc (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import threading

#: glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: blocks up to this size come from the heap (glibc's largest allowed threshold on 64-bit)
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
#: free memory at the top of the heap kept up to this size instead of being returned
TRIM_THRESHOLD_BYTES = 1024 * 1024 * 1024

_lock = threading.Lock()
_outcome: bool | None = None  # None: not tried yet in this process


def retain_freed_memory() -> bool:
    """Set the two malloc parameters, tried once per process; True where they were set (glibc)."""
    global _outcome
    with _lock:
        if _outcome is None:
            _outcome = _set_mallopt()
        return _outcome


def _set_mallopt() -> bool:
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own symbols: libc's, without a library search
    except (OSError, AttributeError):  # no mallopt (macOS, Windows)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # musl's mallopt is a stub that returns 0
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                  TRIM_THRESHOLD_BYTES))
