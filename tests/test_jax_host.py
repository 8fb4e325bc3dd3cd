"""pmjax.host.tune_host: an XLA:CPU program's temporary buffer is reused from call to call
instead of being mapped and faulted in again (glibc unmaps big blocks on free)."""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt: Linux only")

_PROBE = r"""
import json, resource, sys
mode = sys.argv[1]
if mode == "late":   # a backend exists before tune_host: the dispatch setting cannot apply
    import jax.numpy as jnp
    jnp.zeros(1).block_until_ready()
status = {}
if mode != "untuned":
    from pmjax.host import tune_host
    status = tune_host()
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * x, axis=0)[::2].sum())   # 128 MB temp buffer
x = jnp.ones((2048, 8192), jnp.float32)
temp = f.lower(x).compile().memory_analysis().temp_size_in_bytes
f(x).block_until_ready()
per_call = []                # the heap may still grow once; the steady state is what counts
for _ in range(4):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x).block_until_ready()
    per_call.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps({"status": status, "faults": min(per_call), "per_call": per_call, "temp": temp}))
"""


def _probe(mode: str, env_extra=None) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", **(env_extra or {}))
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], env=env, capture_output=True,
                         text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_tuned_program_reuses_its_temp_buffer():
    untuned = _probe("untuned")
    pages = untuned["temp"] // 4096
    # glibc maps and unmaps the 128 MB buffer at every call: every page faulted again
    assert untuned["faults"] > 0.9 * pages, untuned
    tuned = _probe("tuned")
    if tuned["status"]["malloc"].startswith("skipped"):
        pytest.skip(tuned["status"]["malloc"])
    assert tuned["status"] == {"malloc": "tuned (M_MMAP_MAX=0, M_TRIM_THRESHOLD=never, M_TOP_PAD=256 MB)",
                               "cpu_async_dispatch": "off (tuned)"}
    assert tuned["faults"] < pages / 20, (tuned, pages)


def test_too_late_and_opt_out_leave_dispatch_alone():
    late = _probe("late")
    assert late["status"]["cpu_async_dispatch"].startswith("on (a JAX backend was initialised")
    assert late["faults"] > 0.9 * late["temp"] // 4096  # the worker thread's arena still maps it
    off = _probe("tuned", {"PM_MALLOC_TUNE": "0"})
    assert off["status"] == {"malloc": "off (PM_MALLOC_TUNE=0)", "cpu_async_dispatch": "on (PM_MALLOC_TUNE=0)"}
    assert off["faults"] > 0.9 * off["temp"] // 4096


def test_dispatch_stays_on_where_malloc_could_not_be_tuned(monkeypatch):
    """Off glibc (pmcore.malloc says "skipped") the calling thread's arena buys nothing, so
    tune_host leaves JAX's async dispatch alone; with malloc tuned it turns it off."""
    import jax

    import pmcore.malloc
    from pmjax import host

    updates = []
    monkeypatch.setattr(jax.config, "update", lambda *a: updates.append(a))
    monkeypatch.setattr(host, "_backends_initialized", lambda: False)
    for malloc, dispatch, calls in (
            ("skipped: not Linux (darwin)", "on (malloc tuning skipped)", []),
            ("tuned (M_MMAP_MAX=0)", "off (tuned)", [("jax_cpu_enable_async_dispatch", False)])):
        monkeypatch.setattr(host, "_status", None)
        monkeypatch.setattr(pmcore.malloc, "tune_malloc", lambda m=malloc: m)
        updates.clear()
        assert host.tune_host() == {"malloc": malloc, "cpu_async_dispatch": dispatch}
        assert updates == calls
