"""Test-wide settings, applied before any test module imports JAX.

XLA compile time dominates every JAX test on a 2-core CPU: unless XLA_FLAGS is already set, the
suite compiles with XLA:CPU's fast-compile options (no fusion emitters, optimisation level 0, no
expensive LLVM passes; about half the compile time, results within the tests' tolerances). The
same flags as `parity check --fast-compile` (parity.precision.FAST_COMPILE_FLAGS).

The suite runs in parallel (pytest-xdist, pyproject's addopts `-n auto --dist loadscope`): one
worker per usable CPU (at most MAX_WORKERS, and one per WORKER_MEMORY_GB of memory), each test
module on one worker (module fixtures and jit caches are shared within a module), the longest
modules handed out first (SLOW_MODULES). A serial run keeps one core busy and the other mostly
idle (XLA compiles on one thread), so two workers on two cores take about a third off the
suite's time. `-n 0` runs it serially in this process.
"""

import os

import pytest

from parity.precision import FAST_COMPILE_FLAGS as TEST_XLA_FLAGS  # no JAX, no NumPy

os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)

HEAVY = os.environ.get("PM_FULL") == "1" or os.environ.get("PM_PARITY_FULL") == "1"


# Modules of more than ~20 s on 2 CPUs (`--durations=0`, summed per module), longest first:
# scheduled before the rest, so that no long module starts last on a parallel run.
SLOW_MODULES = ("test_parity_check.py", "test_upstream_reference.py", "test_jax_sharded.py",
                "test_jax_train.py",
                "test_bench.py", "test_jax_model.py", "test_torch_train.py",
                "test_parity_presets.py", "test_bf16_metrics.py", "test_torch_cli.py",
                "test_parity_upstream.py", "test_resume_faults.py")
MAX_WORKERS = 4
WORKER_MEMORY_GB = 5   # a worker's peak RSS is ~4 GB (full-size models, DDP children)


def _memory_gb() -> float | None:
    """The machine's memory in GB, or the cgroup's limit (a container) when lower."""
    sizes = []
    try:
        with open("/proc/meminfo") as f:
            sizes.append(next(int(line.split()[1]) for line in f
                              if line.startswith("MemTotal:")) * 1024)
    except (OSError, StopIteration, ValueError):
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            sizes.append(int(f.read().strip()))           # "max" (no limit) -> ValueError
    except (OSError, ValueError):
        pass
    return min(sizes) / 2**30 if sizes else None


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: a worker per usable CPU, at most MAX_WORKERS and one per WORKER_MEMORY_GB."""
    from pmbench.cpu import cpu_info   # framework-free

    info = cpu_info()
    n = min(info["usable_cpus"] or info["logical_cpus"] or 1, MAX_WORKERS)
    mem = _memory_gb()
    if mem is not None:
        n = min(n, int(mem // WORKER_MEMORY_GB))
    return max(1, n)


def _module_rank(item) -> int:
    name = item.path.name if hasattr(item, "path") else ""
    return SLOW_MODULES.index(name) if name in SLOW_MODULES else len(SLOW_MODULES)


def pytest_collection_modifyitems(config, items):
    """The SLOW_MODULES first (each module's own order kept; with `--no-loadscope-reorder`
    xdist hands out modules in this order). Tests marked `heavy` (extra XLA compiles that
    re-prove what a cheaper test in the suite already shows) run only with PM_FULL=1 (or
    PM_PARITY_FULL=1): the suite stays within the CI time on 2 cores."""
    items[:] = sorted(items, key=_module_rank)   # stable: the order within a module is kept
    if HEAVY:
        return
    skip = pytest.mark.skip(reason="heavy (extra XLA compiles, minutes on 2 CPUs): set PM_FULL=1")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)
