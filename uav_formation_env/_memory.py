"""Keep freed heap memory for reuse (glibc), so large per-step temporaries are not mapped afresh.

NumPy allocates each array above glibc's mmap threshold (128 KiB by default, adapted upward
only after frees) with mmap, and every step then pays page faults to touch it again. Raising the
threshold and the trim threshold keeps those buffers on the heap: at B = 1024 the VecEnv step runs
about 1.5 times faster. Process-wide; a no-op where glibc's mallopt is not available.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_done = False


def keep_freed_memory(threshold: int = 1 << 30) -> bool:
    """Call glibc ``mallopt`` once (M_MMAP_THRESHOLD, M_TRIM_THRESHOLD); True if it applied."""
    global _done
    if _done:
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim, m_mmap = -1, -3
        _done = bool(libc.mallopt(m_mmap, threshold)) and bool(libc.mallopt(m_trim, 2 * threshold - 1))
    except (OSError, AttributeError):
        _done = False
    return _done
