"""Orbax checkpoints of a Trainer: resume exactly, keep the best k by minADE6.

Layout under an absolute run directory:
    <dir>/last/<step>/   the latest checkpoints (every `ckpt_every_steps` and each epoch end)
    <dir>/best/<step>/   the best `keep_best` by validation minADE6 (lower is better)
Each holds `state` (params, optimizer state, BatchNorm stats, step: everything but the Frozen
LLM arrays) and `meta` (JSON: step, epoch, batch_in_epoch, data seed, rng seed, config,
llm_identity). The frozen block is recorded by identity only (sha256 of the weights file or
"random:<seed>"); restoring into a model whose block has another identity is refused.

Faults: orbax writes a step into a temporary folder and renames it when complete; after each
save, `<dir>/manifests/<last|best>/<step>.json` records the sha256 of every file of the step.
`restore` checks those sums (a truncated, changed or deleted file is an error naming it), turns
any orbax error into a CheckpointError that names the step and, when the checkpoint's config
differs from the run's in the model or llm sections, the keys that differ, and refuses a state
holding NaN or infinity. `restore_newest` tries the steps newest first and restores the first
intact one, with a one-line warning for each damaged one skipped (a checkpoint of another
model, CheckpointMisfit, is an error at once).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from pmcore.config import config_to_dict
from pmcore.errors import UserError, first_nonfinite
from pmcore.llm_weights import file_sha256
from pmcore.rundir import write_atomic
from pmjax.layers import Frozen
from pmjax.train import replicate

__all__ = ["CheckpointError", "CheckpointMisfit", "Checkpointer", "has_checkpoint"]


class CheckpointError(UserError, RuntimeError):
    """A checkpoint that cannot be restored into this run."""


class CheckpointMisfit(CheckpointError):
    """An intact checkpoint of another model (config, LLM block): no other step is tried."""


def _split(state):
    frozen, rest = nnx.split_state(state, Frozen, ...)
    return frozen, rest


def _steps_in(d: Path) -> list[int]:
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()) \
        if d.is_dir() else []


def has_checkpoint(directory: str | Path) -> bool:
    """Whether `directory` holds a pmjax checkpoint (any step under last/ or best/), without
    creating anything."""
    d = Path(directory).expanduser()
    return bool(_steps_in(d / "last") or _steps_in(d / "best"))


def _shapes(tree) -> dict[str, list[int]]:
    return {jax.tree_util.keystr(p): [int(n) for n in getattr(v, "shape", np.shape(v))]
            for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _config_diff(saved: dict, cfg) -> list[str]:
    """`section.key (checkpoint A, this run B)` for the model / llm keys that differ."""
    now = config_to_dict(cfg)
    out = []
    for sec in ("model", "llm"):
        for k, v in now.get(sec, {}).items():
            old = saved.get(sec, {}).get(k, v)
            if old != v:
                out.append(f"{sec}.{k} (checkpoint {old!r}, this run {v!r})")
    return out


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

    def _manager(self, best: bool):
        return self.best if best else self.last

    def _manifest(self, best: bool, step: int) -> Path:
        return self.directory / "manifests" / ("best" if best else "last") / f"{step}.json"

    def _write_manifest(self, best: bool, step: int, shapes: dict) -> None:
        """The sha256 of every file of a saved step and the shape of every state array;
        manifests of deleted steps are removed."""
        root = Path(str(self._manager(best).directory)) / str(step)
        sums = {p.relative_to(root).as_posix(): file_sha256(p)
                for p in sorted(root.rglob("*")) if p.is_file()}
        path = self._manifest(best, step)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps({"step": step, "files": sums, "shapes": shapes},
                                      indent=0))
        keep = {str(s) for s in self._manager(best).all_steps()}
        for old in path.parent.glob("*.json"):
            if old.stem not in keep:
                old.unlink(missing_ok=True)

    def verify(self, step: int, best: bool = False) -> bool:
        """Checks a step's files against its manifest; False when it has none (not checked)."""
        root = Path(str(self._manager(best).directory)) / str(step)
        path = self._manifest(best, step)
        if not path.is_file():
            return False
        try:
            sums = json.loads(path.read_text())["files"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise CheckpointError(f"{path}: damaged checksum manifest of {root}") from None
        for rel, want in sums.items():
            f = root / rel
            if not f.is_file():
                raise CheckpointError(f"{root}: {rel} is missing")
            if file_sha256(f) != want:
                raise CheckpointError(f"{root}: {rel} is damaged (its sha256 differs from the "
                                      "one recorded at save)")
        return True

    def _saved_shapes(self, step: int, best: bool) -> dict | None:
        try:
            return json.loads(self._manifest(best, step).read_text()).get("shapes")
        except (OSError, json.JSONDecodeError, AttributeError):
            return None

    def _meta(self, trainer, step, epoch, batch_in_epoch, extra):
        model = nnx.merge(trainer.graphdef, trainer.state)[0]
        from pmcore.trainspec import ResumePoint

        point = ResumePoint(step, epoch, batch_in_epoch)
        return {**point.meta(trainer.cfg.train.seed, jax.process_count()),
                "config": config_to_dict(trainer.cfg),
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
        if jax.process_index() == 0:
            self._write_manifest(best, step, _shapes(tree))
        return step

    def latest_step(self) -> int | None:
        return self.last.latest_step()

    def best_steps(self) -> list[int]:
        return list(self.best.all_steps())

    def read_meta(self, step: int | None = None, best: bool = False) -> dict:
        mngr = self._manager(best)
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{mngr.directory}: no checkpoint")
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = meta["meta"]
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds
            raise CheckpointError(f"{mngr.directory / str(step)}: cannot read its meta "
                                  f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                                  ) from None
        if not isinstance(meta, dict) or "step" not in meta:
            raise CheckpointError(f"{mngr.directory / str(step)}: its meta is not a pmjax "
                                  "checkpoint's")
        return meta

    def candidates(self, prefer_best: bool = False) -> list[tuple[bool, int]]:
        """(best, step) of every checkpoint in restore order: newest first (last/ before best/
        at the same step), or with prefer_best the best by minADE6 first."""
        last = [(False, s) for s in self.last.all_steps()]
        best = [(True, s) for s in self.best.all_steps()]
        order = sorted(last + best, key=lambda c: (-c[1], c[0]))
        if prefer_best and best:
            top = (True, self.best.best_step())
            order = [top] + [c for c in order if c != top]
        return order

    def restore_newest(self, trainer, prefer_best: bool = False, warn=None) -> dict:
        """Restores the first intact checkpoint of `candidates` (module doc); each one skipped
        is reported through `warn` (default: one line on stderr). Raises the newest's error
        when none restores."""
        warn = warn or (lambda text: print(f"pmjax: warning: {text}", file=sys.stderr))
        order = self.candidates(prefer_best)
        if not order:
            raise CheckpointError(f"{self.directory}: no checkpoint to restore")
        first = None
        for n, (best, step) in enumerate(order):
            try:
                meta = self.restore(trainer, step, best=best)
            except CheckpointMisfit:
                raise
            except CheckpointError as e:
                first = first or e
                nxt = order[n + 1] if n + 1 < len(order) else None
                warn(f"{e}; " + (f"trying {self._manager(nxt[0]).directory / str(nxt[1])}"
                                 if nxt else "no other checkpoint to try"))
                continue
            meta["restored_from"] = str(self._manager(best).directory / str(step))
            return meta
        raise first

    def restore(self, trainer, step: int | None = None, best: bool = False) -> dict:
        """Loads a checkpoint into `trainer.state` (in place) after checking it (module doc);
        returns its meta."""
        mngr = self._manager(best)
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"{mngr.directory}: no checkpoint to restore")
        where = mngr.directory / str(step)
        self.verify(step, best)
        meta = self.read_meta(step, best)
        model = nnx.merge(trainer.graphdef, trainer.state)[0]
        if meta.get("llm_identity", "") != model.llm_identity:
            raise CheckpointMisfit(
                f"{where}: trained with LLM block "
                f"{meta.get('llm_identity')!r}, this model has {model.llm_identity!r} "
                "(pass the llm.weights it was trained with)")
        frozen, rest = _split(trainer.state)
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, rest.to_pure_dict())

        def misfit(detail: str) -> CheckpointError:
            diff = _config_diff(meta.get("config", {}), trainer.cfg)
            if diff:
                return CheckpointMisfit(
                    f"{where} does not fit this model: its config differs in "
                    f"{'; '.join(diff[:6])}{' ...' if len(diff) > 6 else ''}; pass the "
                    "--config (and --set) it was trained with")
            return CheckpointError(f"{where}: cannot restore its state ({detail})")

        saved = self._saved_shapes(step, best)
        if saved is not None:  # checked before orbax reads anything
            want = _shapes(target)
            bad = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
            if bad:
                raise misfit(f"{len(bad)} arrays differ, e.g. {bad[0]}: checkpoint "
                             f"{saved.get(bad[0])}, model {want.get(bad[0])}")
        try:
            got = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target)))["state"]
        except Exception as e:  # noqa: BLE001 - orbax / tensorstore raise many kinds
            text = str(e).splitlines()[0] if str(e) else ""
            if _config_diff(meta.get("config", {}), trainer.cfg):
                raise misfit(text) from None
            raise CheckpointError(f"{where}: cannot restore its state ({type(e).__name__}: "
                                  f"{text[:300]})") from None
        if jax.process_count() == 1:
            leaves = jax.tree_util.tree_flatten_with_path(got)[0]
            bad = first_nonfinite((jax.tree_util.keystr(p), np.asarray(v)) for p, v in leaves)
            if bad is not None:
                raise CheckpointError(f"{where}: tensor {bad[0]} is not finite ({bad[1]}); "
                                      "refusing to restore it")
        nnx.replace_by_pure_dict(rest, got)
        # re-split through the graph and placed as a fresh Trainer's state (train.replicate):
        # the same layout and placement, so the compiled train and eval steps are reused
        _, state = nnx.split(nnx.merge(trainer.graphdef, nnx.merge_state(frozen, rest)))
        trainer.state = replicate(state, trainer.mesh)
        return meta

    def close(self) -> None:
        self.last.close()
        self.best.close()
