"""glibc malloc settings for eager CPU training (pmtorch).

An eager torch train step allocates and frees hundreds of MB of short-lived tensors (a
PanguMotion step on the anchor batch: 52 M dropout-mask entries alone). glibc's defaults give
freed memory at the top of the heap back to the kernel (trim threshold at most 64 MB, top pad
128 KB), so the next step faults the same pages in again, zero-filled: about 6 s of system
time over a short pmtorch bench, and about 10 % of the step (docs/PERFORMANCE.md, item 9).

`tune_malloc()` raises the trim threshold and the top pad and fixes the mmap threshold at
its 32 MB maximum, through `mallopt`, so that freed memory stays in the process and is
reused. Process-wide and idempotent; the CLIs (`pmtorch train / eval / predict / bench`)
call it first. Peak RSS is unchanged (the memory is reused, not added); the process keeps
it until it exits. `PM_MALLOC_TUNE=0` turns it off. pmjax does not call it: XLA's CPU
buffers did not get faster with it (measured).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_malloc", "MALLOC_SETTINGS"]

# mallopt parameter numbers of glibc's malloc.h
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3

# (parameter, value, name): mmap at 32 MB (glibc's maximum for this parameter on 64-bit, so
# that blocks of up to 32 MB come from the heap), never trim below 1 GB of free top, grow the
# heap in 256 MB steps.
MALLOC_SETTINGS = ((_M_MMAP_THRESHOLD, 32 << 20, "M_MMAP_THRESHOLD"),
                   (_M_TRIM_THRESHOLD, 1 << 30, "M_TRIM_THRESHOLD"),
                   (_M_TOP_PAD, 256 << 20, "M_TOP_PAD"))

_status: str | None = None


def tune_malloc() -> str:
    """Applies MALLOC_SETTINGS once per process; returns what happened, one line: "tuned
    (...)", "off (PM_MALLOC_TUNE=0)", "skipped: <why>" (not Linux, no glibc mallopt) or
    "partial: ..." (a setting refused)."""
    global _status
    if _status is None:
        _status = _apply()
    return _status


def _apply() -> str:
    if os.environ.get("PM_MALLOC_TUNE", "1").strip() == "0":
        return "off (PM_MALLOC_TUNE=0)"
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
    refused = [name for param, value, name in MALLOC_SETTINGS if mallopt(param, value) != 1]
    if refused:
        return f"partial: mallopt refused {', '.join(refused)}"
    return "tuned (" + ", ".join(f"{name}={value >> 20} MB"
                                 for _, value, name in MALLOC_SETTINGS) + ")"
