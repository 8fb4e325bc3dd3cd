"""pmbench.batches: the scratch folders of the bench datasets are removed when the process exits
(a bench run leaves nothing behind in the temporary directory)."""

import os
import subprocess
import sys
from pathlib import Path

_PROBE = r"""
from pmbench.batches import synthetic_dataset
from pmcore.config import load_config
ds = synthetic_dataset(load_config("tiny"), 2)
assert len(ds) == 2, len(ds)
print(ds.path(0))
"""


def test_synthetic_bench_dataset_folder_removed_at_exit(tmp_path):
    env = dict(os.environ, TMPDIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                         check=True).stdout.strip().splitlines()[-1]
    scene = Path(out)
    root = next(p for p in scene.parents if p.name.startswith("pm_bench_"))
    assert root.parent == tmp_path                       # made where TMPDIR points
    assert not root.exists(), f"{root} left behind"
    assert list(tmp_path.iterdir()) == []
