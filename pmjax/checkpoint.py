"""Orbax checkpoints of a Trainer: resume exactly, keep the best k by minADE6.

Layout under an absolute run directory:
    <dir>/last/<step>/   the latest checkpoints (every `ckpt_every_steps` and each epoch end)
    <dir>/best/<step>/   the best `keep_best` by validation minADE6 (lower is better)
Each holds `state` (params, optimizer state, BatchNorm stats, step: everything but the Frozen
LLM arrays) and `meta` (JSON: step, epoch, batch_in_epoch, data seed, rng seed, config,
llm_identity). The frozen block is recorded by identity only (sha256 of the weights file or
"random:<seed>"); restoring into a model whose block has another identity is refused.
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp
from flax import nnx

from pmcore.config import config_to_dict
from pmjax.layers import Frozen
from pmjax.train import replicate

__all__ = ["CheckpointError", "Checkpointer"]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be restored into this run."""


def _split(state):
    frozen, rest = nnx.split_state(state, Frozen, ...)
    return frozen, rest


class Checkpointer:
    """Saves and restores Trainer state under `directory` (made absolute)."""

    def __init__(self, directory: str | Path, keep_best: int = 10, keep_last: int = 2):
        self.directory = Path(directory).expanduser().resolve()
        # Synchronous: `save` returns once the checkpoint is on disk, which training waited for
        # anyway (an asynchronous save followed by wait_until_finished took as long, and orbax
        # then counted that wait against the next save and warned about it).
        self.last = ocp.CheckpointManager(
            self.directory / "last", options=ocp.CheckpointManagerOptions(
                max_to_keep=keep_last, create=True, enable_async_checkpointing=False))
        self.best = ocp.CheckpointManager(
            self.directory / "best", options=ocp.CheckpointManagerOptions(
                max_to_keep=keep_best, best_fn=lambda m: m["minADE6"], best_mode="min",
                create=True, enable_async_checkpointing=False))

    def _meta(self, trainer, step, epoch, batch_in_epoch, extra):
        model = nnx.merge(trainer.graphdef, trainer.state)[0]
        return {"step": int(step), "epoch": int(epoch), "batch_in_epoch": int(batch_in_epoch),
                "data_seed": int(trainer.cfg.train.seed), "config": config_to_dict(trainer.cfg),
                "llm_identity": model.llm_identity, **(extra or {})}

    def save(self, trainer, epoch: int, batch_in_epoch: int, metrics: dict | None = None,
             extra: dict | None = None, best: bool = False) -> int:
        """Writes a checkpoint at the trainer's step (to best/ with `metrics` when best)."""
        step = trainer.step_count
        _, rest = _split(trainer.state)
        tree = rest.to_pure_dict()
        if jax.process_count() == 1:
            # One host: the leaves as host arrays. Orbax writes the ~700 leaves of a train
            # state about twice as fast from NumPy as from jax.Arrays, whose per-array replica
            # bookkeeping dominates a small model's save (demo: ~2.0 -> ~0.95 s per save). The
            # files and their restore are the same. Several hosts keep the jax.Arrays, so that
            # each host writes its own shards.
            tree = jax.device_get(tree)
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(tree),
            meta=ocp.args.JsonSave(self._meta(trainer, step, epoch, batch_in_epoch, extra)))
        mngr = self.best if best else self.last
        if step in mngr.all_steps():  # e.g. a step checkpoint that is also the epoch end
            mngr.delete(step)
        mngr.save(step, args=args, metrics=dict(metrics) if best else None, force=True)
        mngr.wait_until_finished()
        return step

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def best_steps(self) -> list[int]:
        return list(self.best.all_steps())

    def read_meta(self, step: int | None = None, best: bool = False) -> dict:
        mngr = self.best if best else self.last
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{mngr.directory}: no checkpoint")
        return mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, trainer, step: int | None = None, best: bool = False) -> dict:
        """Loads a checkpoint into `trainer.state` (in place); returns its meta."""
        mngr = self.best if best else self.last
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{mngr.directory}: no checkpoint to restore")
        meta = self.read_meta(step, best)
        model = nnx.merge(trainer.graphdef, trainer.state)[0]
        if meta.get("llm_identity", "") != model.llm_identity:
            raise CheckpointError(
                f"{mngr.directory / str(step)}: trained with LLM block "
                f"{meta.get('llm_identity')!r}, this model has {model.llm_identity!r}")
        frozen, rest = _split(trainer.state)
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, rest.to_pure_dict())
        got = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target)))["state"]
        nnx.replace_by_pure_dict(rest, got)
        # re-split through the graph and placed as a fresh Trainer's state (train.replicate):
        # the same layout and placement, so the compiled train and eval steps are reused
        _, state = nnx.split(nnx.merge(trainer.graphdef, nnx.merge_state(frozen, rest)))
        trainer.state = replicate(state, trainer.mesh)
        return meta

    def close(self) -> None:
        self.last.close()
        self.best.close()
