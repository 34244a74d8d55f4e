"""Keep the learner's freed memory for its next update (glibc malloc thresholds).

Every QMIX update allocates and frees the same large tensors again (Spread attention: about
40 MB per ``[agent-steps, rows, 128]`` float tensor, dozens per update). glibc serves blocks
above its mmap threshold (128 KiB at start, raised automatically to at most 32 MiB) with fresh
``mmap`` pages and hands free memory at the top of its heap back to the OS above its trim
threshold, so without this every update page-faults its working set in again and the kernel
zero-fills each page, a large part of a Spread attention update's time
(results/throughput/README.md, "Numbers behind design choices"). :func:`keep_freed_memory`
raises both thresholds to 1 GiB, so large blocks come from the heap and stay there between updates.

Trade-off: the process keeps its peak heap (the memory of its largest update) instead of
returning it between updates; the learner's peak memory is unchanged. It is a setting of the
whole process (here the process that holds the learner), made once; on a C library other than
glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["THRESHOLD_BYTES", "keep_freed_memory"]

#: The mmap and trim thresholds set (bytes).
THRESHOLD_BYTES = 1 << 30
# glibc's <malloc.h> parameter numbers.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Set glibc's mmap and trim thresholds to :data:`THRESHOLD_BYTES` (once per process).

    Returns True when glibc accepted both, False where there is no glibc ``mallopt``.
    """
    global _done
    if _done is None:
        _done = _set_thresholds()
    return _done


def _set_thresholds() -> bool:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        libc = None
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None or not hasattr(libc, "gnu_get_libc_version"):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success; the mmap threshold first, so no later block is mmapped. `&`,
    # not `and`: the trim threshold is set even if the first call fails.
    return bool(mallopt(_M_MMAP_THRESHOLD, THRESHOLD_BYTES)) & bool(mallopt(_M_TRIM_THRESHOLD, THRESHOLD_BYTES))
