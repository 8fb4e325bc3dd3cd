"""Where the CLI's scenes come from: a preprocessed folder, raw AV2 scenarios, or synthetic ones.

`--data DIR`: DIR/index.json (pmcore.preprocess output) is read as is; otherwise DIR is taken
as raw AV2 (`**/scenario_*.parquet`) and preprocessed once into `<out>/preprocessed`.
`--synthetic N`: N train and max(1, N // 4) val scenes written by pmcore.synthetic into
`<out>/synthetic`, then preprocessed. Only rank 0 writes; the other ranks wait at a barrier.
"""

from __future__ import annotations

from pathlib import Path

from pmcore.dataset import SceneDataset
from pmcore.errors import DataError

__all__ = ["DataError", "prepare_data", "split_dataset"]


def _barrier():
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def prepare_data(cfg, out: Path, data: str | None = None, synthetic: int = 0,
                 main: bool = True, progress: bool = True) -> Path:
    """The folder holding index.json for these flags (preprocessing on rank 0 when needed)."""
    from pmcore.preprocess import preprocess

    if data is None and not synthetic:
        raise DataError("give --data DIR (preprocessed or raw AV2) or --synthetic N")
    if data is not None:
        root = Path(data)
        if not root.is_dir():
            raise DataError(f"--data {root}: no such directory")
        if (root / "index.json").exists():
            return root
        pre = out / "preprocessed"
        if main:
            s = preprocess(root, pre, cfg=cfg.data, progress=progress)
            if s.total == 0:
                raise DataError(f"--data {root}: no index.json and no scenario_*.parquet under it")
            for f in s.failed:
                print(f"skipped scenario {f['id']}: {f['reason']}")
        _barrier()
        return pre
    raw, pre = out / "synthetic" / "raw", out / "synthetic" / "preprocessed"
    if main:
        from pmcore.synthetic import write_synthetic

        write_synthetic(raw, synthetic, seed=cfg.train.seed, split="train")
        write_synthetic(raw, max(1, synthetic // 4), seed=cfg.train.seed + 1, split="val")
        preprocess(raw, pre, cfg=cfg.data, progress=progress)
    _barrier()
    return pre


def split_dataset(root: Path, cfg, split: str, fallback: str | None = None) -> SceneDataset:
    """The scenes of one split; `fallback` is used when the index holds none of `split`."""
    ds = SceneDataset(root, cfg.data, split=split)
    if len(ds) == 0 and fallback is not None:
        ds = SceneDataset(root, cfg.data, split=fallback)
    if len(ds) == 0:
        raise DataError(f"{root}: no {split} scenes" + (f" and no {fallback} scenes"
                                                      if fallback else ""))
    return ds
