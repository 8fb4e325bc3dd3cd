"""Host settings for XLA:CPU runs: the program's temporary buffer is reused, not re-faulted.

XLA:CPU allocates a compiled program's whole temporary buffer (1.8 GB for the RealMotion
train step on the anchor batch, 2.3 GB for PanguMotion) with malloc at every call and frees it
at the end. glibc maps a block that large and unmaps it on free, so without these settings every
step faults its pages in again, zero-filled (docs/PERFORMANCE.md, "Host settings").

`tune_host()` changes two process-wide things, and only the `pmjax` CLI calls it (first, before
any JAX computation; `pmjax --help` states it under PM_MALLOC_TUNE, and `PM_MALLOC_TUNE=0`
turns both off). Library code (`pmjax.bench.run_bench`, `parity check`, the tests) never calls
it: a program that imports pmjax keeps JAX's and glibc's defaults unless it calls it itself.
1. `pmbench.malloc.tune_malloc()`: blocks of any size come from the heap, which is never
   trimmed, so a freed buffer stays mapped and the next call reuses its pages;
2. JAX's CPU async dispatch off (`jax_cpu_enable_async_dispatch`): a program runs on the
   calling thread, whose allocations use glibc's main arena (the other arenas still map blocks
   of more than 64 MB). The caller blocks until the step is done; the training loops read each
   step's loss anyway, and BatchLoader prefetches on its own thread. Programs over several
   devices are dispatched as before. It takes effect only before a JAX backend exists.
`host_status()` says what is in effect without changing anything (the bench report's keys).
Accelerator programs are unaffected (their buffers live on the device).
"""

from __future__ import annotations

import jax

from pmbench.cpu import warn_bf16

__all__ = ["tune_host", "host_status", "emulated_bf16_warning"]

_status: dict | None = None


def emulated_bf16_warning(platform: str, info: dict | None = None) -> str | None:
    """pmbench.cpu.warn_bf16 (once per process unless `info` is given) where the frozen block is
    to compute in bfloat16 on XLA:CPU: without native bfloat16 XLA converts the products, and
    the block runs slower than in float32 (AVX2-only AMD EPYC: 119 vs 46 ms at batch 1, 505 vs
    285 ms at B = 8). Returns the message, or None where there is nothing to say."""
    if platform != "cpu":
        return None
    return warn_bf16(info, stacklevel=2)   # the LLMStack being built


def tune_host() -> dict:
    """Applies the settings once per process; returns {"malloc": ..., "cpu_async_dispatch": ...}
    (what pmbench.malloc reported; "off (tuned)", "on (PM_MALLOC_TUNE=0)", "on (malloc tuning
    skipped)" where pmbench.malloc could not tune (not Linux / glibc: then sync dispatch would
    only cost overlap) or "on (a JAX backend was initialised before tune_host)")."""
    global _status
    if _status is None:
        from pmbench.malloc import OFF_STATUS, tune_malloc

        malloc = tune_malloc()
        if malloc == OFF_STATUS:
            dispatch = "on (PM_MALLOC_TUNE=0)"
        elif malloc.startswith("skipped"):   # not glibc: the calling thread's arena buys nothing
            dispatch = "on (malloc tuning skipped)"
        elif _backends_initialized():
            dispatch = "on (a JAX backend was initialised before tune_host)"
        else:
            jax.config.update("jax_cpu_enable_async_dispatch", False)
            dispatch = "off (tuned)"
        _status = {"malloc": malloc, "cpu_async_dispatch": dispatch}
    return dict(_status)


def host_status() -> dict:
    """{"malloc", "cpu_async_dispatch"}: what tune_host applied in this process, or that it was
    not called (JAX's and glibc's defaults)."""
    if _status is None:
        return {"malloc": "default (tune_host not called)", "cpu_async_dispatch": "on (default)"}
    return dict(_status)


def _backends_initialized() -> bool:
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):   # private API moved: assume the worst, change nothing
        return True
