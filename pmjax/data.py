"""pmjax's loader: Grain over pmcore.loader.RunBatches (batches built in worker processes).

`GrainLoader` numbers the run's batches across epochs (pmcore.loader: record
g = epoch * per_epoch + batch; order from the seed, this JAX process's shard of it) and reads
them through `grain.MapDataset.source(...)[g0:].map(record).to_iter_dataset()` with
`mp_prefetch` (`num_workers` processes, each building whole batches: reading samples and
collating them). The batches are pmcore.batching.collate's, so pmtorch.data.TorchLoader and
pmcore.batching.BatchLoader give the same ones for the same seed.

Resume: `state()` is {"record": the next record, "grain": the Grain iterator's own state
(`get_state()`) relative to the record it started at, "start": that record}; the orbax
checkpoint keeps it in its meta (pmjax.checkpoint), and `restore(state)` rebuilds the same
Grain pipeline and calls its `set_state`, so the next batch is the one an uninterrupted run
reads next. `epoch(e, start)` without a restored state starts a pipeline at record
e * per_epoch + start (no earlier batch is built).
"""

from __future__ import annotations

from typing import Iterator

from pmcore.loader import RunLoader

__all__ = ["GrainLoader", "make_loader", "grain_version"]


def grain_version() -> str:
    import grain

    return getattr(grain, "__version__", "?")


def _wait_for_shm_unlinks() -> None:
    """Waits until Grain has unlinked the shared-memory blocks of the batches freed so far
    (Grain unlinks them on one background thread; one queued after them has run when they
    have)."""
    from grain._src.python.ipc.shared_memory_array import SharedMemoryArray

    pool = getattr(SharedMemoryArray, "_del_thread_pool", None)
    if pool is not None:
        pool.apply(int)


class _Record:
    """Record number -> batch (module level so that Grain's workers can unpickle it)."""

    def __init__(self, batches):
        self.batches = batches

    def __call__(self, g):
        return self.batches.flat_record(int(g))


class GrainLoader(RunLoader):
    """The run's batches through Grain (pmcore.loader.RunLoader); `epoch(e, start=0)` yields
    epoch e's from `start`. rank / world default to this JAX process's."""

    def __init__(self, dataset, cfg, batch_size: int | None = None, seed: int = 0,
                 shuffle: bool = False, drop_last: bool = False, rank: int | None = None,
                 world: int | None = None, num_workers: int | None = None,
                 epochs: int | None = None, prefetch: int | None = None):
        if rank is None or world is None:
            import jax
            rank, world = jax.process_index(), jax.process_count()
        super().__init__(dataset, cfg, batch_size, seed, shuffle, drop_last, rank, world,
                         num_workers, epochs, prefetch)
        self._start, self._restored = 0, None

    # ------------------------------------------------------------------ the pipeline
    def _open(self, start: int, grain_state: dict | None = None) -> None:
        import grain

        self.close()
        total = max(self.epochs * len(self.batches), start)
        ds = grain.MapDataset.range(total)[start:].map(_Record(self.batches))
        ids = ds.to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))
        if self.num_workers > 0:
            ids = ids.mp_prefetch(grain.MultiprocessingOptions(
                num_workers=self.num_workers, per_worker_buffer_size=self.prefetch))
        self._it = iter(ids)
        if grain_state is not None:
            self._it.set_state(grain_state)
        self._start = start

    def close(self) -> None:
        """Stops the workers and releases the shared-memory blocks of the batches Grain still
        holds. Grain's prefetch thread ends on the StopIteration past the last record, and the
        exception's traceback keeps that thread's frame, with the last batch it read, in a
        reference cycle: the collection below frees it (its block is unlinked then) instead
        of leaving it to the resource tracker's "leaked shared_memory" clean-up at exit.
        Safe to call again: a later call (after the caller dropped the batches it kept) waits
        for their blocks too."""
        if self._it is not None and hasattr(self._it, "close"):
            self._it.close()
        self._it = None
        if self.num_workers > 0:
            import gc
            gc.collect()
            _wait_for_shm_unlinks()

    def __del__(self):
        # the workers only: no collection or waiting inside a finalizer (close() does those)
        try:
            if self._it is not None and hasattr(self._it, "close"):
                self._it.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def epoch(self, epoch: int, start: int = 0) -> Iterator[dict]:
        g = self.batches.record_of(epoch, start)
        if self._restored is not None:
            state, self._restored = self._restored, None
            if state["record"] == g:
                self._open(state["start"], state["grain"])
                self._next = g
        if self._it is None or self._next != g:
            self._open(g)
            self._next = g
        from pmcore.batching import batch_from_flat

        for _ in range(start, len(self.batches)):
            flat = next(self._it)
            self._next += 1
            yield batch_from_flat(flat)
        if self._next >= self.epochs * len(self.batches):
            self.close()  # the run's last record: the workers have nothing left to read

    # ------------------------------------------------------------------ resume
    def state(self) -> dict:
        """JSON: the next record and the Grain iterator state that reaches it (module doc)."""
        grain_state = self._it.get_state() if self._it is not None else None
        return {"record": int(self._next), "start": int(self._start), "grain": grain_state,
                "per_epoch": len(self.batches), "seed": self.batches.seed,
                "world": self.batches.world}

    def restore(self, state: dict | None) -> None:
        """Resumes from `state()` at the next `epoch(e, start)` whose record it names."""
        if state and state.get("grain") is not None and \
                state.get("per_epoch") == len(self.batches) and \
                state.get("seed") == self.batches.seed and state.get("world") == self.batches.world:
            self._restored = state


def make_loader(dataset, cfg, batch_size: int | None = None, seed: int = 0,
                shuffle: bool = False, drop_last: bool = False, **kw) -> GrainLoader:
    """The CLI's loader (GrainLoader, this JAX process's shard)."""
    return GrainLoader(dataset, cfg, batch_size, seed, shuffle, drop_last, **kw)
