"""Where the CLI's scenes come from, and pmtorch's loader.

Scenes: pmcore.rundata (the same folders and rules as pmjax), with the processes of a torchrun
job in step. `--data DIR`: DIR/index.json (pmcore.preprocess output) is read as is; a raw AV2
folder (`DIR/<split>/<id>/scenario_<id>.parquet`) is preprocessed once into
`<out>/data/processed`, each scene's split taken from its folder. `--synthetic N`: N train and
max(1, N // 4) val and test scenes under `<out>/data`. Only rank 0 writes; the other ranks wait
at a barrier.

Loader: `TorchLoader` is a `torch.utils.data.DataLoader` (`num_workers` worker processes) over
pmcore.loader.RunBatches: a map-style dataset whose item g is the run's batch g (collated in
the worker), read in the order of `RunSampler`, a distributed sampler that yields this rank's
records from a start record on (the rank's shard is in the record numbering:
pmcore.batching.shard_indices). The batches are pmjax.data.GrainLoader's for the same seed.
Resume: `state()` / `restore(state)` hold the next record, saved in the checkpoint's side data.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

from pmcore.errors import DataError
from pmcore.loader import RunLoader
from pmcore.rundata import split_dataset

__all__ = ["DataError", "prepare_data", "split_dataset", "TorchLoader", "RunSampler",
           "make_loader"]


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


class _Records:
    """Map-style dataset: item g = the run's batch g as one uint8 tensor + layout (one block of
    shared memory per batch on its way from a worker; pmcore.batching.collate_flat)."""

    def __init__(self, batches):
        self.batches = batches

    def __len__(self):
        return 1 << 62  # records are numbered across epochs; RunSampler picks them

    def __getitem__(self, g):
        import torch

        buf, layout, meta = self.batches.flat_record(int(g))
        return torch.from_numpy(buf), layout, meta


def _keep(item):
    return item


class RunSampler:
    """Records start, start + 1, ..., stop - 1 (this rank's batches; pmcore.loader)."""

    def __init__(self, start: int, stop: int):
        self.start, self.stop = int(start), int(stop)

    def __iter__(self):
        return iter(range(self.start, self.stop))

    def __len__(self):
        return max(0, self.stop - self.start)


class TorchLoader(RunLoader):
    """The run's batches through torch's DataLoader (pmcore.loader.RunLoader); `epoch(e,
    start=0)` yields epoch e's batches from `start` (NumPy dicts, as pmcore.batching.collate)."""

    def _open(self, g0: int) -> None:
        """One DataLoader from record g0 to the end of the run: its workers live across
        epochs (a DataLoader per epoch would start them again every epoch)."""
        import torch
        import torch.utils.data as tud

        self.close()
        stop = max(self.batches.record_of(self.epochs), g0 + len(self.batches))
        # spawned workers: forked ones (torch's default on Linux) built batches 2-5x slower
        # here (AMD EPYC Zen 3, 2 vCPU, shared), spawned ones as fast as Grain's
        kw = {"prefetch_factor": self.prefetch, "multiprocessing_context": "spawn"} \
            if self.num_workers > 0 else {}
        # its own generator: creating the iterator draws the workers' base seed, which from
        # torch's default generator would shift the dropout masks of a run resumed mid-epoch
        # (the checkpoint's RNG state is restored before the loader opens again)
        gen = torch.Generator().manual_seed(self.batches.seed)
        loader = tud.DataLoader(_Records(self.batches), batch_size=None,
                                sampler=RunSampler(g0, stop), num_workers=self.num_workers,
                                collate_fn=_keep, generator=gen, **kw)
        self._it, self._next = iter(loader), g0

    def close(self) -> None:
        shutdown = getattr(self._it, "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()
        self._it = None

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        from pmcore.batching import batch_from_flat

        g = self.batches.record_of(epoch, start)
        if self._it is None or self._next != g:
            self._open(g)
        for _ in range(start, len(self.batches)):
            buf, layout, meta = next(self._it)
            self._next += 1
            yield batch_from_flat((buf.numpy(), layout, meta))
        if self._next >= self.batches.record_of(self.epochs):
            self.close()  # the run's last record: the workers have nothing left to read

    def state(self) -> dict:
        """JSON: the next record (the sampler's start on resume: `epoch(e, start)` opens the
        DataLoader at record e * per_epoch + start)."""
        return {"record": int(self._next), "per_epoch": len(self.batches),
                "seed": self.batches.seed, "world": self.batches.world}


def make_loader(dataset, cfg, batch_size: int | None = None, seed: int = 0,
                shuffle: bool = False, drop_last: bool = False, **kw) -> TorchLoader:
    """The CLI's loader (TorchLoader, this rank's shard)."""
    return TorchLoader(dataset, cfg, batch_size, seed, shuffle, drop_last, **kw)
