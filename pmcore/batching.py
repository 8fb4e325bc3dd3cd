"""Collation to bucketed (G, B, ...) batches, epoch order, sharding and a prefetching loader.

A batch is plain NumPy (contract.BATCH_FIELDS + META_FIELDS), so JAX takes it with jnp.asarray
and torch with torch.from_numpy; this module imports neither.
"""

from __future__ import annotations

import math
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Iterator, Sequence

import numpy as np

from .config import DataConfig
from .contract import BATCH_FIELDS, META_FIELDS, ContractError, validate_batch

__all__ = ["collate", "collate_flat", "batch_from_flat", "bucket", "epoch_order", "shard_indices", "batch_indices",
           "bucket_shapes", "BatchLoader", "PACK_BUCKETS", "PACK_MULTIPLE", "pack_sizes",
           "pack_size"]

# Which axis of a BATCH_FIELDS array (after dropping B) is N or M, for padding.
_PAD_AXIS = {}
for _k, (_letters, _) in BATCH_FIELDS.items():
    _ax = [a for a in _letters.split() if a != "B"]
    _PAD_AXIS[_k] = ("N", _ax.index("N")) if "N" in _ax else (("M", _ax.index("M"))
                                                               if "M" in _ax else None)


def _data_cfg(cfg) -> DataConfig:
    return getattr(cfg, "data", cfg)


def bucket(n: int, multiple: int) -> int:
    """n rounded up to a multiple of `multiple`, at least one multiple."""
    return max(1, -(-int(n) // multiple)) * multiple


# The LLM block's packed token rows (pmjax.packing, and pmtorch.packing where shapes must stay
# few): k / PACK_BUCKETS of the (B, S) grid, k = 1 .. PACK_BUCKETS, each rounded up to a multiple
# of PACK_MULTIPLE. Each size is one more compiled copy of the block in pmjax (4 keeps compile
# short); matrix units prefer multiples of 16 rows.
PACK_BUCKETS = 4
PACK_MULTIPLE = 16


def pack_sizes(total: int, buckets: int = PACK_BUCKETS, multiple: int = PACK_MULTIPLE) -> tuple[int, ...]:
    """Increasing packed sizes for a grid of `total` tokens; the last is `total`."""
    sizes = {min(total, -(-(total * k // buckets) // multiple) * multiple) for k in range(1, buckets + 1)}
    return tuple(sorted(sizes | {total}))


def pack_size(count: int, total: int) -> int:
    """The smallest of `pack_sizes(total)` that holds `count` rows (0 <= count <= total)."""
    if not 0 <= count <= total:
        raise ValueError(f"pack_size: {count} rows do not fit a grid of {total}")
    return next(t for t in pack_sizes(total) if t >= count)


def collate(samples: Sequence[dict], cfg) -> dict:
    """Samples (G, N_i, ...) -> batch (G, B, N, ...), N and M padded to their buckets.

    N = bucket(max N_i, data.agent_bucket), M = bucket(max M_i, data.lane_bucket); padding is
    0 / False. META_FIELDS become (B,) unicode arrays. The arrays are views of one buffer
    (`collate_flat`).
    """
    return batch_from_flat(collate_flat(samples, cfg))


def collate_flat(samples: Sequence[dict], cfg, pad_to: tuple[int, int] | None = None) -> tuple:
    """collate's batch as (buffer, layout, meta): every array in one zero-initialised uint8
    buffer (one allocation, and one shared-memory block when a worker process hands it over),
    layout ((name, dtype, shape, offset), ...), meta {META_FIELDS: [str] * B}. pad_to: (N, M)
    to pad to at least (data parallelism: the bucket of the global batch, so that every
    process's share has one shape)."""
    cfg = _data_cfg(cfg)
    if not samples:
        raise ValueError("collate: empty list of samples")
    keys = [k for k in BATCH_FIELDS if k in samples[0]]
    for i, s in enumerate(samples):
        got = [k for k in BATCH_FIELDS if k in s]
        if got != keys:
            raise ContractError(f"collate: sample {i} ({s.get('scenario_id')}) has fields "
                                f"{sorted(set(got) ^ set(keys))} unlike sample 0 (mixing splits"
                                " with and without targets?)")
    size = {"N": bucket(max(s["x_valid"].shape[1] for s in samples), cfg.agent_bucket),
            "M": bucket(max(s["lane_valid"].shape[1] for s in samples), cfg.lane_bucket)}
    if pad_to is not None:
        size = {"N": max(size["N"], int(pad_to[0])), "M": max(size["M"], int(pad_to[1]))}
    B = len(samples)
    layout, off = [], 0
    for k in keys:
        first = samples[0][k]
        pad = _PAD_AXIS[k]
        shape = list(first.shape)
        if pad is not None:
            shape[pad[1]] = size[pad[0]]
        shape = (shape[0], B, *shape[1:])                        # (G, B, ...)
        layout.append((k, first.dtype.str, shape, off))
        off += -(-first.dtype.itemsize * math.prod(shape) // 64) * 64
    buf = np.zeros(off, np.uint8)
    arrays = _views(buf, layout)
    for k in keys:
        arr, G = arrays[k], arrays[k].shape[0]
        for b, s in enumerate(samples):
            v = s[k]
            if v.shape[0] != G:
                raise ContractError(f"collate: {k} of sample {b} has G={v.shape[0]}, "
                                    f"sample 0 has G={G}")
            if v.ndim == 1:
                arr[:, b] = v
            elif v.ndim == 2:
                arr[:, b, :v.shape[1]] = v
            else:
                arr[(slice(None), b) + tuple(slice(0, n) for n in v.shape[1:])] = v
    meta = {m: [str(s[m]) for s in samples] for m in META_FIELDS}
    validate_batch({**arrays, **{m: np.array(v) for m, v in meta.items()}})
    return buf, tuple(layout), meta


def _views(buf: np.ndarray, layout) -> dict:
    return {k: buf[off:off + np.dtype(dt).itemsize * math.prod(shape)].view(dt).reshape(shape)
            for k, dt, shape, off in layout}


def batch_from_flat(flat: tuple) -> dict:
    """The batch dict of a collate_flat result (arrays are views of its buffer)."""
    buf, layout, meta = flat
    out = _views(np.asarray(buf), layout)
    for m in META_FIELDS:
        out[m] = np.array(meta[m])
    return out


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """(n,) int64: a permutation of range(n) fixed by (seed, epoch), or range(n) unshuffled."""
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n).astype(np.int64)


def shard_indices(order: np.ndarray, rank: int, world: int) -> np.ndarray:
    """Rank's share of `order`, DistributedSampler-style: pad by wrapping to a multiple of world,
    then take every world-th item from rank. Every rank gets ceil(n / world) items."""
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} not in 0..{world - 1}")
    order = np.asarray(order, np.int64)
    if len(order) == 0:
        return order
    total = -(-len(order) // world) * world
    padded = np.resize(order, total)  # wraps around, repeating as often as needed
    return padded[rank:total:world]


def batch_indices(indices: np.ndarray, batch_size: int, drop_last: bool) -> list[np.ndarray]:
    """Consecutive chunks of `indices` of batch_size (the last shorter unless drop_last)."""
    n = len(indices)
    stop = n - n % batch_size if drop_last else n
    return [indices[i:i + batch_size] for i in range(0, stop, batch_size)]


def bucket_shapes(sizes: np.ndarray, batches: Sequence[np.ndarray], cfg) -> set[tuple[int, int]]:
    """The set of padded (N, M) shapes that these batches produce, from per-item sizes (len, 2)."""
    cfg = _data_cfg(cfg)
    sizes = np.asarray(sizes)
    out = set()
    for idx in batches:
        n, m = sizes[np.asarray(idx)].max(0)
        out.add((bucket(n, cfg.agent_bucket), bucket(m, cfg.lane_bucket)))
    return out


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


_DONE = object()


class BatchLoader:
    """Iterates collated batches of a dataset, epoch by epoch, prefetched in a background thread.

    `loader.epoch(e, start)` yields the batches of epoch e from batch `start` on (order fixed by
    seed and e; this rank's shard of it; the batches before `start` are not built); `iter(loader)` uses the epoch set by `set_epoch`. num_workers > 0 builds samples in
    that many threads and keeps up to `prefetch` batches ready in a bounded queue; an exception
    in a worker is raised in the consumer. num_workers = 0 works in the caller's thread.
    """

    def __init__(self, dataset, cfg, batch_size: int | None = None, seed: int = 0,
                 shuffle: bool = False, drop_last: bool = False, rank: int = 0, world: int = 1,
                 num_workers: int | None = None, prefetch: int | None = None):
        self.dataset = dataset
        self.cfg = _data_cfg(cfg)
        self.batch_size = int(batch_size or self.cfg.batch_size)
        self.seed, self.shuffle, self.drop_last = seed, shuffle, drop_last
        self.rank, self.world = rank, world
        self.num_workers = self.cfg.num_workers if num_workers is None else num_workers
        self.prefetch = max(1, self.cfg.prefetch if prefetch is None else prefetch)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        shard_indices(np.zeros(0), rank, world)  # checks rank / world
        self._epoch = 0
        from .loader import RunBatches
        self._run = RunBatches(dataset, self.cfg, self.batch_size, seed, shuffle, drop_last,
                               rank, world)

    def set_epoch(self, epoch: int) -> None:
        self._epoch = int(epoch)

    def indices(self, epoch: int) -> list[np.ndarray]:
        """This rank's batches of dataset indices for an epoch (pmcore.loader.RunBatches)."""
        return self._run.indices(epoch)

    def __len__(self) -> int:
        per_rank = -(-len(self.dataset) // self.world)
        return per_rank // self.batch_size if self.drop_last else -(-per_rank // self.batch_size)

    def bucket_shapes(self, epoch: int, exact: bool = True) -> set[tuple[int, int]]:
        """Padded (N, M) shapes of an epoch (dataset.sizes(exact) per item)."""
        return bucket_shapes(self.dataset.sizes(exact=exact), self.indices(epoch), self.cfg)

    def __iter__(self) -> Iterator[dict]:
        return self.epoch(self._epoch)

    def _make(self, epoch: int, k: int, pool) -> dict:
        items = [int(i) for i in self.indices(epoch)[k]]
        samples = list(pool.map(self.dataset.__getitem__, items)) if pool else \
            [self.dataset[i] for i in items]
        return batch_from_flat(collate_flat(samples, self.cfg, self._run.pad_to(epoch, k)))

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        batches = range(start, len(self.indices(epoch)))
        if self.num_workers <= 0:
            for k in batches:
                yield self._make(epoch, k, None)
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    pass
            return False

        def produce():
            try:
                with ThreadPoolExecutor(self.num_workers) as pool:
                    for k in batches:
                        if stop.is_set() or not put(self._make(epoch, k, pool)):
                            return
                put(_DONE)
            except BaseException as e:  # handed to the consumer
                put(_Failure(e))

        thread = threading.Thread(target=produce, name="BatchLoader", daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is _DONE:
                    return
                if isinstance(item, _Failure):
                    raise item.exc
                yield item
        finally:
            stop.set()
            thread.join(timeout=10)
