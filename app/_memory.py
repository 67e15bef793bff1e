"""Process memory settings for the long-running server.

Every browser tab that connects gets its own zstd compressor and message windows in
viser, about a megabyte of native memory that is freed when the tab goes. glibc's
allocator serves blocks that large with ``mmap`` at first, but after the first such block
is freed it raises its mmap threshold (up to 32 MiB) and serves the next ones from the
heap, where the holes they leave are rarely returned to the system. With tabs connecting
and reloading all day, the server's resident memory then creeps up although nothing
leaks. Fixing the threshold keeps large blocks on ``mmap``, so their memory goes back to
the system when a tab disconnects. ``benchmarks/soak.py`` and ``tests/test_load.py``
measure the effect (about half the growth under connection churn on the machine the
figures in the README come from).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["fix_mmap_threshold"]

_M_MMAP_THRESHOLD = -3  # from glibc's <malloc.h>
_THRESHOLD = 256 * 1024

_done: bool | None = None


def fix_mmap_threshold(threshold: int = _THRESHOLD) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes (once per process).

    Args:
        threshold: Blocks of at least this many bytes are mapped, and unmapped when freed.

    Returns:
        True when the setting is in effect; False off glibc (macOS, Windows, musl), where
        nothing is changed.
    """
    global _done
    if _done is not None:
        return _done
    _done = False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(_M_MMAP_THRESHOLD, int(threshold)))
    return _done
