"""pmjax.compile_cache: off unless asked; when on, compiled programs land in the folder and a
second process loads them (the jitted function is not compiled again)."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp
    from pmjax.compile_cache import enable_compile_cache
    jax.monitoring.register_event_listener(lambda name, **kw: print("event", name))
    assert enable_compile_cache(sys.argv[1], min_compile_s=0.0) == sys.argv[1]
    f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
    print(float(f(jnp.ones((8, 8)))))
""")


def _run(folder, env):
    return subprocess.run([sys.executable, "-c", SCRIPT, str(folder)], env=env,
                          capture_output=True, text=True, timeout=120)


def test_off_without_path_or_env(monkeypatch):
    from pmjax.compile_cache import ENV, enable_compile_cache

    monkeypatch.delenv(ENV, raising=False)
    assert enable_compile_cache() is None


def test_second_process_loads_the_cached_program(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    first = _run(tmp_path, env)
    assert first.returncode == 0, first.stderr
    entries = [p.name for p in tmp_path.iterdir()]
    assert any(n.startswith("jit__lambda") for n in entries), entries
    second = _run(tmp_path, env)
    assert second.returncode == 0, second.stderr
    hits = "event /jax/compilation_cache/cache_hits"
    assert hits not in first.stdout and hits in second.stdout, second.stdout
    assert first.stdout.splitlines()[-1] == second.stdout.splitlines()[-1]  # the same result
