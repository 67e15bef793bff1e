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

:func:`limit_arenas` caps glibc's malloc arenas at two. glibc gives threads their own arenas
(up to eight per core), and the server has many threads: viser runs each synchronous
callback on one of 32 pool threads. Blocks freed in one arena serve only that arena, so under
hostile traffic the heaps grew with holes: in the 60-s load test the free space inside
the heaps went from 4 to 17 MB while the memory in use rose by 5 MB. With two arenas
(the well-known ``MALLOC_ARENA_MAX=2``) the same run grew by 14.5 MB instead of 17-20 MB.

:func:`freeze_startup_objects` keeps the garbage collector's full passes short. After the
imports (numpy, SciPy, CVXPY, viser, numba) the process tracks about 140 000 objects that live
as long as it does, and CPython's full (generation-2) collection walks all of them while
holding the GIL, which stops every thread: the loop, viser's event loop, the workers. Under
the load test these passes took 47-335 ms each (14 in 60 s) and were the longest frames.
``gc.freeze()`` moves the objects alive at start-up to a permanent generation that no
collection visits; cycles among newer objects are still collected.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys

__all__ = ["fix_mmap_threshold", "freeze_startup_objects", "limit_arenas"]

_M_MMAP_THRESHOLD = -3  # from glibc's <malloc.h>
_M_ARENA_MAX = -8
_THRESHOLD = 256 * 1024
_ARENAS = 2

_done: bool | None = None
_arenas_done: bool | None = None


def _mallopt(param: int, value: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(param, int(value)))


def fix_mmap_threshold(threshold: int = _THRESHOLD) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes (once per process).

    Args:
        threshold: Blocks of at least this many bytes are mapped, and unmapped when freed.

    Returns:
        True when the setting is in effect; False off glibc (macOS, Windows, musl), where
        nothing is changed.
    """
    global _done
    if _done is None:
        _done = _mallopt(_M_MMAP_THRESHOLD, threshold)
    return _done


def limit_arenas(arenas: int = _ARENAS) -> bool:
    """Let glibc create at most ``arenas`` malloc arenas (once per process).

    Arenas that exist already stay; threads started later share them.

    Args:
        arenas: Arenas at most (>= 1).

    Returns:
        True when the setting is in effect; False off glibc, where nothing is changed.
    """
    global _arenas_done
    if _arenas_done is None:
        _arenas_done = _mallopt(_M_ARENA_MAX, max(1, arenas))
    return _arenas_done


def freeze_startup_objects() -> int:
    """Exclude every object alive now from future garbage collections (``gc.freeze``).

    Call once the server is built. Objects frozen are never freed by the cycle collector
    (reference counting still frees them), so this is for what lives as long as the process.

    Returns:
        The number of objects now in the permanent generation.
    """
    gc.collect()  # what is garbage already should not become permanent
    gc.freeze()
    return gc.get_freeze_count()
