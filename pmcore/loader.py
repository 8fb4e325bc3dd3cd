"""The run's sequence of batches as a pure function of (seed, epoch, rank), for every loader.

Batch k of epoch e on rank r of w is `collate` of the dataset items
`batch_indices(shard_indices(epoch_order(n, seed, e, shuffle), r, w), B, drop_last)[k]`
(pmcore.batching). `RunBatches` numbers the batches of a run 0, 1, 2, ... (record
g = e * per_epoch + k), so that a loader is a map over record numbers: pmcore.batching.BatchLoader
(threads), pmjax.data (Grain worker processes) and pmtorch.data (torch DataLoader worker
processes) all read `RunBatches.record`, and the same seed gives both twins the same batches.
A loader's position is the next record; resuming at (epoch, batch) is record
`epoch * per_epoch + batch`, with no batch before it built.

A RunBatches holds only the dataset (paths and settings) and numbers, so it pickles to worker
processes (their own process's memory; nothing is written).
"""

from __future__ import annotations

import time

import numpy as np

from .batching import (batch_from_flat, batch_indices, bucket, collate_flat, epoch_order,
                       shard_indices)

__all__ = ["RunBatches", "RunLoader", "batches_per_epoch", "epoch_batches", "STAGES"]

# the per-stage seconds that RunBatches.record adds up when `timings` is on (pmbench.loader)
STAGES = ("read", "collate")


def batches_per_epoch(n: int, batch_size: int, world: int = 1, drop_last: bool = False) -> int:
    """Batches of one rank in an epoch of n items (each rank gets ceil(n / world) items)."""
    per_rank = -(-n // world)
    return per_rank // batch_size if drop_last else -(-per_rank // batch_size)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, shuffle: bool, rank: int = 0,
                  world: int = 1, drop_last: bool = False) -> list[np.ndarray]:
    """Rank's batches of dataset indices in an epoch (module doc)."""
    order = epoch_order(n, seed, epoch, shuffle)
    return batch_indices(shard_indices(order, rank, world), batch_size, drop_last)


class RunBatches:
    """The batches of a run, numbered across epochs; `record(g)` builds batch g.

    dataset: anything with __len__ and __getitem__ returning samples (pmcore.dataset
    .SceneDataset); cfg: Config or DataConfig (collate's buckets).
    """

    def __init__(self, dataset, cfg, batch_size: int, seed: int = 0, shuffle: bool = False,
                 drop_last: bool = False, rank: int = 0, world: int = 1):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        shard_indices(np.zeros(0), rank, world)  # checks rank / world
        self.dataset, self.cfg = dataset, getattr(cfg, "data", cfg)
        self.batch_size, self.seed, self.shuffle = int(batch_size), int(seed), bool(shuffle)
        self.drop_last, self.rank, self.world = bool(drop_last), int(rank), int(world)
        self.per_epoch = batches_per_epoch(len(dataset), self.batch_size, self.world,
                                           self.drop_last)
        self.timings: dict[str, float] | None = None
        self._cached: tuple[int, list[np.ndarray]] | None = None
        self._sizes: np.ndarray | None = None

    def __len__(self) -> int:
        return self.per_epoch

    def indices(self, epoch: int) -> list[np.ndarray]:
        """This rank's batches of dataset indices for an epoch (the last epoch's cached)."""
        if self._cached is None or self._cached[0] != epoch:
            self._cached = (epoch, epoch_batches(len(self.dataset), self.batch_size, self.seed,
                                                 epoch, self.shuffle, self.rank, self.world,
                                                 self.drop_last))
        return self._cached[1]

    def position(self, g: int) -> tuple[int, int]:
        """(epoch, batch in epoch) of record g."""
        return divmod(int(g), self.per_epoch) if self.per_epoch else (0, 0)

    def record_of(self, epoch: int, batch: int = 0) -> int:
        return int(epoch) * self.per_epoch + int(batch)

    def pad_to(self, epoch: int, k: int) -> tuple[int, int] | None:
        """With world > 1: the bucketed (N, M) of batch k over every rank's share (from the
        dataset's `sizes()`: the index's counts, no file read), so that the shares have one
        shape (pmjax assembles them into one global array); None on one process."""
        if self.world == 1 or not hasattr(self.dataset, "sizes"):
            return None
        if self._sizes is None:
            self._sizes = np.asarray(self.dataset.sizes())
        every = np.concatenate([epoch_batches(len(self.dataset), self.batch_size, self.seed,
                                              epoch, self.shuffle, r, self.world,
                                              self.drop_last)[k] for r in range(self.world)])
        n, m = self._sizes[every].max(0)
        return bucket(n, self.cfg.agent_bucket), bucket(m, self.cfg.lane_bucket)

    def flat(self, epoch: int, k: int) -> tuple:
        """Batch k of an epoch as pmcore.batching.collate_flat of its samples (what a worker
        process hands over: one buffer)."""
        idx = self.indices(epoch)[k]
        if self.timings is None:
            return collate_flat([self.dataset[int(i)] for i in idx], self.cfg,
                                self.pad_to(epoch, k))
        t0 = time.perf_counter()
        samples = [self.dataset[int(i)] for i in idx]
        t1 = time.perf_counter()
        out = collate_flat(samples, self.cfg, self.pad_to(epoch, k))
        self.timings["read"] += t1 - t0
        self.timings["collate"] += time.perf_counter() - t1
        return out

    def batch(self, epoch: int, k: int) -> dict:
        """Batch k of an epoch: pmcore.batching.collate of its samples."""
        return batch_from_flat(self.flat(epoch, k))

    def flat_record(self, g: int) -> tuple:
        return self.flat(*self.position(g))

    def record(self, g: int) -> dict:
        return self.batch(*self.position(g))

    def time_stages(self) -> None:
        """Adds up seconds per stage (STAGES) in `timings` from now on."""
        self.timings = dict.fromkeys(STAGES, 0.0)


class RunLoader:
    """What both ecosystem loaders (pmjax.data.GrainLoader, pmtorch.data.TorchLoader) hold:
    the run's RunBatches, the worker count and prefetch depth (data.num_workers / data.prefetch
    unless given), the epochs (train.epochs; 1 for a config without a train section), the
    next record `_next` and the open iterator `_it`. `cfg`: a Config or a DataConfig.
    A loader adds `epoch(e, start=0)` (epoch e's batches from `start`) and `state()`."""

    def __init__(self, dataset, cfg, batch_size: int | None = None, seed: int = 0,
                 shuffle: bool = False, drop_last: bool = False, rank: int = 0,
                 world: int = 1, num_workers: int | None = None, epochs: int | None = None,
                 prefetch: int | None = None):
        data = getattr(cfg, "data", cfg)
        self.batches = RunBatches(dataset, data, int(batch_size or data.batch_size), seed,
                                  shuffle, drop_last, rank, world)
        self.dataset, self.cfg = dataset, data
        self.num_workers = data.num_workers if num_workers is None else int(num_workers)
        self.prefetch = max(1, data.prefetch if prefetch is None else int(prefetch))
        train = getattr(cfg, "train", None)
        self.epochs = int(epochs if epochs is not None else (train.epochs if train else 1))
        self._it, self._next = None, 0

    def __len__(self) -> int:
        return len(self.batches)

    def indices(self, epoch: int):
        return self.batches.indices(epoch)

    def __iter__(self):
        return self.epoch(0)
