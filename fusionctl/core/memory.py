"""Give freed heap memory back to the operating system between the big steps of a stage.

glibc keeps freed blocks below its mmap threshold in the process's heap, and the threshold
rises with the first large free (up to 32 MB), so the 14 MB arrays of a one-hour recording
(1.8 M samples) end up there. Aligning such a recording left ~0.5-1 GB of freed memory
resident (docs/timing.md, "Memory"); ``malloc_trim(0)`` returns it. Without glibc this does
nothing. No file I/O.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from collections.abc import Callable

_TRIM: Callable[[int], int] | None = None
_LOADED = False


def _malloc_trim() -> Callable[[int], int] | None:
    global _TRIM, _LOADED
    if not _LOADED:
        _LOADED = True
        if sys.platform.startswith("linux"):
            try:
                _TRIM = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
            except (OSError, AttributeError):   # not glibc (musl has no malloc_trim)
                _TRIM = None
    return _TRIM


def release_free_memory() -> bool:
    """Return the heap's free pages to the OS (glibc ``malloc_trim(0)``); True if it could."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
