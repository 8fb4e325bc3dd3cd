"""pmcore.malloc: freed memory stays in the process, so a second round of the same
allocations faults no pages in, blocks larger than the heap's spare top too (glibc's defaults
give freed memory back to the kernel)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt: Linux only")

_PROBE = r"""
import resource, sys
import numpy as np
from pmcore.malloc import tune_malloc
np._core.multiarray._set_madvise_hugepage(False)   # count 4 KB pages
status = tune_malloc() if sys.argv[1] == "1" else "untouched"
big = sys.argv[2] == "big"
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def one_round():  # 12 blocks of 3 MB (or one of 384 MB), written, then all freed
    blocks = [np.ones(96 << 20, np.float32)] if big else [np.ones(3 << 18, np.float32) for _ in range(12)]
    del blocks
one_round()
per_round = []   # the steady state: the minimum over 3 more rounds (the heap may grow once)
for _ in range(3):
    f0 = faults()
    one_round()
    per_round.append(faults() - f0)
print(status); print(min(per_round))
"""


def _probe(tune: bool, env_extra=None, big: bool = False) -> tuple[str, int]:
    env = dict(os.environ, **(env_extra or {}))
    out = subprocess.run([sys.executable, "-c", _PROBE, "1" if tune else "0", "big" if big else "small"], env=env,
                         capture_output=True, text=True, check=True).stdout.split("\n")
    return out[0], int(out[1])


def test_tuned_heap_reuses_freed_pages():
    _, untuned = _probe(False)
    assert untuned > 2500, f"glibc's defaults were expected to trim the heap ({untuned} faults)"
    status, tuned = _probe(True)
    if status.startswith("skipped"):
        pytest.skip(status)
    assert status == "tuned (M_MMAP_MAX=0, M_TRIM_THRESHOLD=never, M_TOP_PAD=256 MB)", status
    # 36 MB = ~9000 pages per round without tuning; the tuned heap reuses every page
    assert tuned < untuned / 20, (tuned, untuned)


def test_tuned_heap_reuses_a_block_larger_than_its_spare_top():
    # 384 MB (an XLA:CPU program's temporary buffer is GBs): more than the 256 MB top pad, so
    # glibc maps it whenever mmap is allowed, and unmaps it on free: ~98000 pages per round
    _, untuned = _probe(False, big=True)
    assert untuned > 75_000, untuned
    status, tuned = _probe(True, big=True)
    if status.startswith("skipped"):
        pytest.skip(status)
    assert tuned < untuned / 100, (tuned, untuned)


def test_opt_out_leaves_glibc_defaults():
    status, faults = _probe(True, {"PM_MALLOC_TUNE": "0"})
    assert status == "off (PM_MALLOC_TUNE=0)"
    assert faults > 2500
