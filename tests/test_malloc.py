"""pmcore.malloc: freed memory stays in the process, so a second round of the same
allocations faults no pages in (glibc's defaults give it back to the kernel)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt: Linux only")

_PROBE = r"""
import resource, sys
import numpy as np
from pmcore.malloc import tune_malloc
status = tune_malloc() if sys.argv[1] == "1" else "untouched"
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def one_round():  # 12 blocks of 3 MB, written, then all freed
    blocks = [np.ones(3 << 18, np.float32) for _ in range(12)]
    del blocks
one_round()
f0 = faults()
one_round(); one_round()
print(status); print(faults() - f0)
"""


def _probe(tune: bool, env_extra=None) -> tuple[str, int]:
    env = dict(os.environ, **(env_extra or {}))
    out = subprocess.run([sys.executable, "-c", _PROBE, "1" if tune else "0"], env=env,
                         capture_output=True, text=True, check=True).stdout.split("\n")
    return out[0], int(out[1])


def test_tuned_heap_reuses_freed_pages():
    _, untuned = _probe(False)
    assert untuned > 5000, f"glibc's defaults were expected to trim the heap ({untuned} faults)"
    status, tuned = _probe(True)
    if status.startswith("skipped"):
        pytest.skip(status)
    assert status.startswith("tuned (M_MMAP_THRESHOLD=32 MB"), status
    # 2 rounds x 36 MB = ~18000 pages without tuning; the tuned heap reuses every page
    assert tuned < untuned / 20, (tuned, untuned)


def test_opt_out_leaves_glibc_defaults():
    status, faults = _probe(True, {"PM_MALLOC_TUNE": "0"})
    assert status == "off (PM_MALLOC_TUNE=0)"
    assert faults > 5000
