"""Opt-in persistent XLA compilation cache: a re-run of the same program (the README demo, a
bench, the jax tests) loads its compiled executables instead of compiling again (a train step
compiles for minutes on 2 CPU cores; loading it takes seconds).

`enable_compile_cache(path=None)`: path, else $PMJAX_COMPILE_CACHE; nothing happens without
either. The CLI passes `--compile-cache DIR`. JAX's own $JAX_COMPILATION_CACHE_DIR works too
(pytest: `JAX_COMPILATION_CACHE_DIR=~/.cache/pmjax-xla pytest tests/test_jax_model.py`); this
function also caches the small programs (every entry compiled in >= 0.5 s). Entries are keyed
by the program, the XLA flags, the jax version and the device, so a stale entry is never used.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ENV", "enable_compile_cache"]

ENV = "PMJAX_COMPILE_CACHE"


def enable_compile_cache(path: str | os.PathLike | None = None,
                         min_compile_s: float = 0.5) -> str | None:
    """Turns the persistent cache on at `path` (or $PMJAX_COMPILE_CACHE) for programs that
    compiled in >= min_compile_s; returns the folder used, or None when neither is set.
    Call before the first compilation."""
    path = path or os.environ.get(ENV)
    if not path:
        return None
    import jax

    folder = Path(path).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(folder)
