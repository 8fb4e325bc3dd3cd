"""glibc malloc settings for CPU training: freed memory stays in the process.

An eager torch train step allocates and frees hundreds of MB of short-lived tensors, and an
XLA:CPU program allocates its whole temporary buffer (1.8 GB for the pmjax RealMotion train
step on the anchor batch, 2.3 GB for PanguMotion) at every call and frees it at the end.
glibc's defaults give such memory back to the kernel (blocks of 128 KB to 32 MB and more are
mmap'ed and unmapped on free, the heap top is trimmed), so the next step faults the same pages
in again, zero-filled (docs/PERFORMANCE.md, "Host settings", for what it costs).

`tune_malloc()` sets, through `mallopt`: no mmap'ed blocks in the main arena (M_MMAP_MAX 0:
every block comes from the heap, whatever its size), no trimming of the heap top
(M_TRIM_THRESHOLD -1) and heap growth in 256 MB steps, so that freed memory is reused by the
next step. Peak RSS is unchanged (the memory is reused, not added); the process keeps it
until it exits. Process-wide and idempotent; only the `pmjax` CLI calls it, through
`pmjax.host.tune_host()`, and `pmjax --help` says so under PM_MALLOC_TUNE (`=0` turns it
off). pmtorch does not: its eager steps gained less than 5 % from it (docs/PERFORMANCE.md).
`malloc_status()` reports without changing anything.

glibc's other arenas (those of threads other than the first) still map blocks of more than
64 MB and unmap them on free; XLA runs a program on a worker thread unless CPU async dispatch
is off, which `pmjax.host.tune_host()` does for that reason.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_malloc", "malloc_status", "MALLOC_SETTINGS", "OFF_STATUS"]

OFF_STATUS = "off (PM_MALLOC_TUNE=0)"   # what tune_malloc() returns when the user opted out

# mallopt parameter numbers of glibc's malloc.h
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX = -1, -2, -4

# (parameter, value, name, shown as): no mmap'ed blocks (the mmap threshold cannot go above
# 32 MB on 64-bit, and XLA's temporary buffers are GBs), never trim the heap top (-1 is
# glibc's "disable trimming"), grow the heap in 256 MB steps.
MALLOC_SETTINGS = ((_M_MMAP_MAX, 0, "M_MMAP_MAX", "0"),
                   (_M_TRIM_THRESHOLD, -1, "M_TRIM_THRESHOLD", "never"),
                   (_M_TOP_PAD, 256 << 20, "M_TOP_PAD", "256 MB"))

_status: str | None = None


def tune_malloc() -> str:
    """Applies MALLOC_SETTINGS once per process; returns what happened, one line: "tuned
    (...)", "off (PM_MALLOC_TUNE=0)", "skipped: <why>" (not Linux, no glibc mallopt) or
    "partial: ..." (a setting refused)."""
    global _status
    if _status is None:
        _status = _apply()
    return _status


def malloc_status() -> str:
    """What tune_malloc() applied in this process, or that it was not called (glibc's
    defaults); changes nothing."""
    return _status if _status is not None else "default (tune_malloc not called)"


def _apply() -> str:
    if os.environ.get("PM_MALLOC_TUNE", "1").strip() == "0":
        return OFF_STATUS
    if not sys.platform.startswith("linux"):
        return f"skipped: not Linux ({sys.platform})"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: musl's mallopt ignores these parameters
    except (OSError, AttributeError) as e:
        return f"skipped: no glibc mallopt ({e})"
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    refused = [name for param, value, name, _ in MALLOC_SETTINGS if mallopt(param, value) != 1]
    if refused:
        return f"partial: mallopt refused {', '.join(refused)}"
    return "tuned (" + ", ".join(f"{name}={shown}" for _, _, name, shown in MALLOC_SETTINGS) + ")"
