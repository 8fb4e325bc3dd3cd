"""Where the CLI's scenes come from: pmcore.rundata (the same folders and rules as pmjax), with
the processes of a torchrun job in step.

`--data DIR`: DIR/index.json (pmcore.preprocess output) is read as is; a raw AV2 folder
(`DIR/<split>/<id>/scenario_<id>.parquet`) is preprocessed once into `<out>/data/processed`,
each scene's split taken from its folder. `--synthetic N`: N train and max(1, N // 4) val and
test scenes under `<out>/data`. Only rank 0 writes; the other ranks wait at a barrier.
"""

from __future__ import annotations

from pathlib import Path

from pmcore.errors import DataError
from pmcore.rundata import split_dataset

__all__ = ["DataError", "prepare_data", "split_dataset"]


def _barrier():
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def prepare_data(cfg, out: Path, data: str | None = None, synthetic: int = 0,
                 main: bool = True, progress: bool = True, prog: str = "pmtorch",
                 need=()) -> Path:
    """The folder holding index.json for these flags (rank 0 writes it; pmcore.rundata)."""
    from pmcore.rundata import prepare_data as prepare

    try:
        root = prepare(out, data, synthetic, cfg, progress=progress and main, prog=prog,
                       write=main, need=need)
    finally:
        _barrier()
    return root
