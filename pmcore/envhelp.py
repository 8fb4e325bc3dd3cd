"""The environment variables the CLIs read, for their `--help` epilogs (one text per variable)."""

from __future__ import annotations

__all__ = ["ENV_VARS", "environment_help"]

ENV_VARS = {
    "PM_MALLOC_TUNE": ("=0", "pmjax: leave glibc's malloc and JAX's CPU dispatch alone; default: "
                              "the CLI keeps freed memory in the process and runs CPU programs "
                              "on the calling thread, so XLA's buffer of each step is not faulted "
                              "in again (pmjax/host.py)"),
    "TORCH_DEVICE_BACKEND_AUTOLOAD": ("", "set to 0 by `import pmtorch` when torch-npu is "
                                          "installed, so that `import torch` works without "
                                          "Huawei's CANN"),
    "OMP_WAIT_POLICY": ("", "pmtorch train / eval / predict / stream set it to PASSIVE when unset "
                            "(waiting OpenMP threads sleep instead of spinning; "
                            "pmtorch.device.cpu_threads)"),
    "OMP_NUM_THREADS": ("=N", "pmtorch's intra-op threads when --threads is 0 (default: every "
                              "core of the process's CPU set)"),
    "XLA_FLAGS": ("", "passed to XLA as usual (`parity check --fast-compile` sets fast-compile "
                      "flags when it is unset)"),
    "PMJAX_COMPILE_CACHE": ("=DIR", "the persistent XLA compilation cache folder when "
                                    "--compile-cache is not given (pmjax/compile_cache.py)"),
    "PM_DEBUG": ("=1", "an error prints its Python traceback (as --debug does) instead of the "
                       "one-line message with exit status 2 (pmcore/errors.py)"),
    "JAX_COORDINATOR_ADDRESS": ("=HOST:PORT", "with JAX_NUM_PROCESSES and JAX_PROCESS_ID: "
                                              "`pmjax train` runs jax.distributed.initialize "
                                              "and trains data parallel over every host's "
                                              "devices (pmjax/train.py)"),
}


def environment_help(*names: str, width: int = 92) -> str:
    """An argparse epilog (RawDescriptionHelpFormatter) listing `names` from ENV_VARS."""
    import textwrap

    lines = ["environment variables:"]
    for name in names:
        value, text = ENV_VARS[name]
        lines.append(f"  {name}{value}")
        lines += textwrap.wrap(text, width, initial_indent=" " * 6, subsequent_indent=" " * 6)
    return "\n".join(lines)
